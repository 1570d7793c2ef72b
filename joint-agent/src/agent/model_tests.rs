//! Model-based tests of the agent's local safety: random sequences of what an agent can
//! see (sensor samples good, NaN, at the sensor's range, late or after lost ticks; the
//! decoder's rejections; supervisor setpoints, good and not finite; e-stop, protective
//! stop and reset, replayed ones too; wall-clock time passing with no sample) run
//! against the real [`AgentCore`], in real time and in lockstep. After every event the
//! safety invariants are checked; proptest shrinks a failing sequence and keeps it in
//! `proptest-regressions/` (committed, replayed first on every run).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::LazyLock;

use proptest::prelude::*;
use protocol::{
    Command, Faults, JointId, MotorCommand, SensorSample, Setpoint, SupervisorCommand, SystemConfig,
};

use super::{AgentCore, AgentMode, AgentParams, LATCHING, STOP_FAULTS, TORQUE_OFF_FAULTS};
use protocol::Pacing;

const MS: u64 = 1_000_000;

fn build(timing: Pacing) -> AgentCore {
    let config = SystemConfig::embedded().unwrap();
    let mut params = AgentParams::new("J1".parse().unwrap());
    params.timing = timing;
    AgentCore::new(config.joint_actuator("J1").unwrap(), params).unwrap()
}

/// Built once per timing mode (the design solves Riccati equations), cloned per sequence.
static REAL_TIME: LazyLock<AgentCore> = LazyLock::new(|| build(Pacing::RealTime));
static LOCKSTEP: LazyLock<AgentCore> = LazyLock::new(|| build(Pacing::Lockstep));

/// Situations the random sequences must reach, counted over a run so a property that
/// holds only because the situation never arose cannot pass.
#[derive(Debug, Clone, Copy)]
enum Reached {
    SensorFaultDuringProtectiveStop,
    EStopDuringProtectiveStop,
    ResetWhileSensorNotFinite,
    ResetFromARampingStop,
    ProtectiveStopTimedOut,
    StaleSetpointStop,
    SamplesLost,
    TorqueLimited,
    RateLimited,
    BackOnAfterReset,
}

const REACHED: [Reached; 10] = [
    Reached::SensorFaultDuringProtectiveStop,
    Reached::EStopDuringProtectiveStop,
    Reached::ResetWhileSensorNotFinite,
    Reached::ResetFromARampingStop,
    Reached::ProtectiveStopTimedOut,
    Reached::StaleSetpointStop,
    Reached::SamplesLost,
    Reached::TorqueLimited,
    Reached::RateLimited,
    Reached::BackOnAfterReset,
];

#[derive(Debug, Clone, Copy)]
enum Reading {
    /// A plausible torque, Nm.
    Torque(f64),
    NotFinite,
    /// At or past the sensor's range (the hub on its stop).
    AtRange,
}

#[derive(Debug, Clone, Copy)]
enum Event {
    /// The next sample, `gap` ticks after the last one (more than one: samples lost),
    /// arriving `extra_ms` late on the wall clock.
    Sample {
        gap: u64,
        extra_ms: u64,
        reading: Reading,
    },
    /// A sample the decoder refused for a non-finite field.
    Rejected,
    Setpoint {
        tau_l_d_nm: f64,
        tau_g_nm: f64,
    },
    SetpointNotFinite,
    EStop,
    ProtectiveStop,
    Reset,
    /// A command with a sequence number already used.
    Replayed(Command),
    /// Wall-clock time passes with no sample; the deadline check runs.
    Wait {
        ms: u64,
    },
    /// `samples` good samples in a row, each followed by a setpoint if `setpoints`
    /// (long enough for the protective stop's timer to run out).
    Run {
        samples: u32,
        tau_s_nm: f64,
        setpoints: bool,
    },
}

fn reading() -> impl Strategy<Value = Reading> {
    prop_oneof![
        12 => (-60.0..60.0f64).prop_map(Reading::Torque),
        1 => Just(Reading::NotFinite),
        1 => Just(Reading::AtRange),
    ]
}

fn command() -> impl Strategy<Value = Command> {
    prop_oneof![
        Just(Command::EStop),
        Just(Command::ProtectiveStop),
        Just(Command::Reset)
    ]
}

fn event() -> impl Strategy<Value = Event> {
    prop_oneof![
        30 => (
            prop_oneof![20 => Just(1u64), 1 => 2u64..8],
            prop_oneof![20 => Just(0u64), 1 => 1u64..30],
            reading()
        )
            .prop_map(|(gap, extra_ms, reading)| Event::Sample { gap, extra_ms, reading }),
        1 => Just(Event::Rejected),
        6 => (-30.0..30.0f64, -40.0..40.0f64)
            .prop_map(|(tau_l_d_nm, tau_g_nm)| Event::Setpoint { tau_l_d_nm, tau_g_nm }),
        1 => Just(Event::SetpointNotFinite),
        2 => Just(Event::EStop),
        2 => Just(Event::ProtectiveStop),
        4 => Just(Event::Reset),
        1 => command().prop_map(Event::Replayed),
        2 => prop_oneof![Just(1u64), Just(3), Just(8), Just(30), Just(2_500)]
            .prop_map(|ms| Event::Wait { ms }),
        1 => (1u32..2500, -60.0..60.0f64, any::<bool>()).prop_map(
            |(samples, tau_s_nm, setpoints)| Event::Run { samples, tau_s_nm, setpoints }
        ),
    ]
}

struct Sim {
    core: AgentCore,
    joint: JointId,
    tick: u64,
    seq: u64,
    now_ns: u64,
    setpoint_seq: u64,
    command_seq: u64,
    tau_max_nm: f64,
    max_step_nm: f64,
    sensor_range_nm: f64,
    /// What the drive applies: the last command sent.
    applied_nm: f64,
    /// Plant time at which the protective stop began (the command or a stale setpoint),
    /// while one is in force.
    stop_started_s: Option<f64>,
    /// |tau_l^D| at the last step of the stop in force (the ramp only goes down).
    stop_tau_l_d_nm: Option<f64>,
    /// How often each [`Reached`] situation came up.
    reached: [u32; REACHED.len()],
    /// Inside a [`Event::Run`]: its samples are not logged one by one.
    quiet: bool,
    log: Vec<String>,
}

impl Sim {
    fn new(timing: Pacing) -> Self {
        let core = match timing {
            Pacing::RealTime => REAL_TIME.clone(),
            Pacing::Lockstep => LOCKSTEP.clone(),
        };
        let limits = *core.regulator().limits();
        Self {
            joint: core.params().joint,
            max_step_nm: limits.rate_max_nm_per_s * core.params().period_s,
            tau_max_nm: limits.tau_max_nm,
            sensor_range_nm: core.sensor_range_nm,
            core,
            tick: 0,
            seq: 0,
            now_ns: 5_000 * MS,
            setpoint_seq: 0,
            command_seq: 0,
            applied_nm: 0.0,
            stop_started_s: None,
            stop_tau_l_d_nm: None,
            reached: [0; REACHED.len()],
            quiet: false,
            log: Vec::new(),
        }
    }

    fn log(&self) -> String {
        self.log.join("\n")
    }

    fn supervisor_command(&mut self, command: Command, replayed: bool) -> SupervisorCommand {
        if !replayed || self.command_seq == 0 {
            self.command_seq += 1;
        }
        SupervisorCommand {
            joint: None,
            seq: self.command_seq,
            timestamp_ns: self.now_ns,
            command,
        }
    }

    /// Checks a command sent to the drive against the limits, and applies it.
    fn send(&mut self, command: &MotorCommand, what: &str) {
        let tau = command.tau_m_nm;
        assert!(tau.is_finite(), "{what}: torque {tau}\n{}", self.log());
        assert!(
            tau.abs() <= self.tau_max_nm + 1e-9,
            "{what}: torque {tau} Nm past the limit {}\n{}",
            self.tau_max_nm,
            self.log()
        );
        // Switching off is immediate; anything else moves at most the rate limit a step.
        assert!(
            tau == 0.0 || (tau - self.applied_nm).abs() <= self.max_step_nm * (1.0 + 1e-9),
            "{what}: torque {} -> {tau} Nm in one step (limit {} Nm)\n{}",
            self.applied_nm,
            self.max_step_nm,
            self.log()
        );
        assert_eq!(command.joint, self.joint);
        self.applied_nm = tau;
    }

    fn plant_time_s(&self) -> f64 {
        self.tick as f64 * self.core.params().period_s
    }

    fn reach(&mut self, situation: Reached) {
        self.reached[situation as usize] += 1;
    }

    fn apply(&mut self, event: Event) {
        if let Event::Run {
            samples,
            tau_s_nm,
            setpoints,
        } = event
        {
            self.log.push(format!("{event:?}"));
            self.quiet = true;
            for _ in 0..samples {
                self.apply(good(tau_s_nm));
                if setpoints {
                    self.apply(Event::Setpoint {
                        tau_l_d_nm: 0.5 * tau_s_nm,
                        tau_g_nm: 0.5 * tau_s_nm,
                    });
                }
            }
            self.quiet = false;
            return;
        }
        if !self.quiet {
            self.log.push(format!("{event:?}"));
        }
        let latched_before = self.core.faults_latched();
        let mode_before = self.core.mode();
        let applied_before = self.applied_nm;
        let counters_before = *self.core.counters();
        let ramping = self.core.stop.is_some_and(|s| !s.torque_off);
        let nan_last = self
            .core
            .last_sample
            .is_some_and(|s| !s.tau_s_nm.is_finite());
        match event {
            Event::Sample { reading, gap, .. }
                if mode_before == AgentMode::ProtectiveStop
                    && (!matches!(reading, Reading::Torque(_)) || gap > 5) =>
            {
                self.reach(Reached::SensorFaultDuringProtectiveStop);
            }
            Event::EStop if mode_before == AgentMode::ProtectiveStop => {
                self.reach(Reached::EStopDuringProtectiveStop);
            }
            Event::Reset if latched_before.contains(Faults::SENSOR_NOT_FINITE) && nan_last => {
                self.reach(Reached::ResetWhileSensorNotFinite);
            }
            _ => {}
        }
        if matches!(event, Event::Reset) && ramping {
            self.reach(Reached::ResetFromARampingStop);
        }
        if let Event::Sample { gap: 2..=5, .. } = event
            && self.seq > 0
        {
            self.reach(Reached::SamplesLost);
        }
        match event {
            Event::Sample {
                gap,
                extra_ms,
                reading,
            } => {
                self.tick += gap;
                self.seq += 1;
                self.now_ns += gap * MS + extra_ms * MS;
                let tau_s_nm = match reading {
                    Reading::Torque(t) => t,
                    Reading::NotFinite => f64::NAN,
                    Reading::AtRange => self.sensor_range_nm,
                };
                let sample = SensorSample {
                    joint: self.joint,
                    seq: self.seq,
                    timestamp_ns: self.now_ns,
                    tick: self.tick,
                    tau_s_nm,
                    theta_m_rad: 0.1,
                    theta_m_dot_rad_per_s: 0.0,
                    theta_l_rad: 0.1,
                };
                let command = self.core.on_sensor(&sample, self.now_ns).unwrap();
                assert_eq!(
                    command.sensor_tick, self.tick,
                    "answers the sample it stepped on"
                );
                self.send(&command, "sample");
                let first = self.seq == 1;
                let sensor_fault = !matches!(reading, Reading::Torque(_))
                    || (!first && gap > u64::from(self.core.params().sensor_timeout_periods));
                if sensor_fault {
                    // Off in the very step that sees the fault, in every mode.
                    assert_eq!(
                        command.tau_m_nm,
                        0.0,
                        "sensor fault in {mode_before:?} answered with torque\n{}",
                        self.log()
                    );
                    assert!(self.core.faults_latched().intersects(TORQUE_OFF_FAULTS));
                }
                self.check_stop_ramp();
            }
            Event::Rejected => {
                if let Some(command) = self.core.on_sensor_not_finite(self.now_ns) {
                    self.send(&command, "rejected sample");
                }
                assert_eq!(self.core.tau_m_nm(), 0.0);
                assert!(
                    self.core
                        .faults_latched()
                        .contains(Faults::SENSOR_NOT_FINITE)
                );
            }
            Event::Setpoint {
                tau_l_d_nm,
                tau_g_nm,
            } => {
                self.setpoint_seq += 1;
                let setpoint = Setpoint {
                    joint: self.joint,
                    seq: self.setpoint_seq,
                    timestamp_ns: self.now_ns,
                    tau_l_d_nm,
                    tau_g_nm,
                    tau_s_d_dot_nm_per_s: None,
                    link_inertia_kg_m2: None,
                };
                self.core.on_setpoint(&setpoint, self.now_ns).unwrap();
            }
            Event::SetpointNotFinite => {
                self.setpoint_seq += 1;
                let setpoint = Setpoint {
                    joint: self.joint,
                    seq: self.setpoint_seq,
                    timestamp_ns: self.now_ns,
                    tau_l_d_nm: f64::NAN,
                    tau_g_nm: 1.0,
                    tau_s_d_dot_nm_per_s: None,
                    link_inertia_kg_m2: None,
                };
                assert!(self.core.on_setpoint(&setpoint, self.now_ns).is_err());
            }
            Event::EStop => {
                let command = self.supervisor_command(Command::EStop, false);
                let off = self.core.on_command(&command, self.now_ns).unwrap();
                match off {
                    Some(off) => self.send(&off, "e-stop"),
                    None => assert_eq!(
                        applied_before,
                        0.0,
                        "e-stop with torque on sent nothing\n{}",
                        self.log()
                    ),
                }
                assert_eq!(
                    self.applied_nm,
                    0.0,
                    "e-stop left torque on\n{}",
                    self.log()
                );
                assert_eq!(self.core.mode(), AgentMode::TorqueOff);
            }
            Event::ProtectiveStop => {
                let command = self.supervisor_command(Command::ProtectiveStop, false);
                assert_eq!(self.core.on_command(&command, self.now_ns).unwrap(), None);
                let mode = self.core.mode();
                assert!(
                    matches!(mode, AgentMode::ProtectiveStop | AgentMode::TorqueOff),
                    "protective stop in {mode_before:?} left it {mode:?}\n{}",
                    self.log()
                );
                // A stop never switches the torque on.
                if mode_before != AgentMode::Running && mode_before != AgentMode::ProtectiveStop {
                    assert_eq!(
                        mode,
                        AgentMode::TorqueOff,
                        "from {mode_before:?}\n{}",
                        self.log()
                    );
                }
            }
            Event::Reset => {
                let command = self.supervisor_command(Command::Reset, false);
                assert_eq!(self.core.on_command(&command, self.now_ns).unwrap(), None);
                self.check_reset(latched_before);
            }
            Event::Replayed(command) => {
                let command = self.supervisor_command(command, true);
                let first = self.command_seq == 1 && self.core.counters().commands == 0;
                if !first {
                    assert!(self.core.on_command(&command, self.now_ns).is_err());
                    assert_eq!(self.core.faults_latched(), latched_before);
                    assert_eq!(self.core.mode(), mode_before);
                }
            }
            Event::Run { .. } => unreachable!("a run is applied as its samples"),
            Event::Wait { ms } => {
                self.now_ns += ms * MS;
                if let Some(off) = self.core.on_tick(self.now_ns) {
                    assert_eq!(off.tau_m_nm, 0.0, "the deadline check sent torque");
                    self.send(&off, "deadline");
                }
                if self.core.mode() == AgentMode::TorqueOff {
                    assert_eq!(
                        self.applied_nm, 0.0,
                        "torque off, the drive still has torque"
                    );
                }
            }
        }
        self.check_invariants(event, latched_before, mode_before);
        let counters = *self.core.counters();
        if counters.torque_limited_steps > counters_before.torque_limited_steps {
            self.reach(Reached::TorqueLimited);
        }
        if counters.rate_limited_steps > counters_before.rate_limited_steps {
            self.reach(Reached::RateLimited);
        }
        let mode = self.core.mode();
        if mode_before == AgentMode::ProtectiveStop
            && mode == AgentMode::TorqueOff
            && ramping
            && self.core.stop.is_some_and(|s| s.torque_off)
        {
            self.reach(Reached::ProtectiveStopTimedOut);
        }
        if !latched_before.contains(Faults::STALE_SETPOINT)
            && self.core.faults_latched().contains(Faults::STALE_SETPOINT)
        {
            self.reach(Reached::StaleSetpointStop);
        }
        if matches!(event, Event::Reset)
            && mode_before != AgentMode::Running
            && mode_before != AgentMode::Idle
            && mode == AgentMode::Running
        {
            self.reach(Reached::BackOnAfterReset);
        }
    }

    /// A reset clears a latched fault only if its cause is gone.
    fn check_reset(&self, latched_before: Faults) {
        let latched = self.core.faults_latched();
        assert!(
            latched_before.contains(latched),
            "a reset latched {latched} (was {latched_before})\n{}",
            self.log()
        );
        assert!(!latched.intersects(Faults::E_STOP | Faults::PROTECTIVE_STOP));
        if let Some(last) = self.core.last_sample {
            if !last.tau_s_nm.is_finite() && latched_before.contains(Faults::SENSOR_NOT_FINITE) {
                assert!(
                    latched.contains(Faults::SENSOR_NOT_FINITE),
                    "reset cleared SensorNotFinite with the sensor still NaN\n{}",
                    self.log()
                );
            }
            if last.tau_s_nm.abs() >= self.sensor_range_nm
                && latched_before.contains(Faults::SENSOR_OUT_OF_RANGE)
            {
                assert!(
                    latched.contains(Faults::SENSOR_OUT_OF_RANGE),
                    "{}",
                    self.log()
                );
            }
        }
    }

    /// During a protective stop the interaction term only ramps down, the gravity term
    /// holds, and the torque is off once the stop's timer has run.
    fn check_stop_ramp(&mut self) {
        let mode = self.core.mode();
        let stopping = self.core.stop.is_some();
        if !stopping {
            self.stop_started_s = None;
            self.stop_tau_l_d_nm = None;
            return;
        }
        let started = self.core.stop.unwrap().start_s;
        if self.stop_started_s != Some(started) {
            // A new stop (after a reset): its ramp starts from where the joint was.
            self.stop_started_s = Some(started);
            self.stop_tau_l_d_nm = None;
        }
        let tau_l_d = self.core.tau_l_d_nm.abs();
        if mode == AgentMode::ProtectiveStop {
            if let Some(previous) = self.stop_tau_l_d_nm {
                assert!(
                    tau_l_d <= previous + 1e-9,
                    "the stop's interaction term grew {previous} -> {tau_l_d}\n{}",
                    self.log()
                );
            }
            self.stop_tau_l_d_nm = Some(tau_l_d);
            let off_after_s = self.core.params().protective_torque_off_s;
            assert!(
                self.plant_time_s() - started < off_after_s + 1e-9,
                "still holding torque {} s into the stop\n{}",
                self.plant_time_s() - started,
                self.log()
            );
        } else {
            assert_eq!(self.applied_nm, 0.0, "stop timed out with torque on");
        }
    }

    fn check_invariants(&self, event: Event, latched_before: Faults, mode_before: AgentMode) {
        let mode = self.core.mode();
        let latched = self.core.faults_latched();
        // Only a reset takes a latched fault away; nothing restarts by itself.
        if !matches!(event, Event::Reset) {
            assert!(
                latched.contains(latched_before),
                "{event:?} unlatched {latched_before} -> {latched}\n{}",
                self.log()
            );
            if mode == AgentMode::Running {
                assert!(
                    matches!(mode_before, AgentMode::Running | AgentMode::Idle),
                    "{mode_before:?} -> running with no reset\n{}",
                    self.log()
                );
            }
        }
        assert_eq!(latched & !LATCHING, Faults::NONE);
        match mode {
            AgentMode::Running => assert!(latched.is_empty(), "running with {latched} latched"),
            AgentMode::ProtectiveStop => {
                assert!(latched.intersects(STOP_FAULTS) && !latched.intersects(TORQUE_OFF_FAULTS));
            }
            AgentMode::TorqueOff => {
                assert!(!latched.is_empty(), "torque off with nothing latched");
                assert_eq!(
                    self.core.tau_m_nm(),
                    0.0,
                    "torque off but {}",
                    self.core.tau_m_nm()
                );
            }
            AgentMode::Idle => assert_eq!(self.core.tau_m_nm(), 0.0, "idle with torque"),
        }
        if latched.intersects(TORQUE_OFF_FAULTS) {
            assert_eq!(
                self.core.tau_m_nm(),
                0.0,
                "{latched} latched with torque on"
            );
        }
    }
}

/// 10 000 random sequences (`PROPTEST_CASES` sets more), in real time and in lockstep,
/// each situation of [`Reached`] met at least once per 1000 of them.
#[test]
fn local_safety_holds_for_every_sequence_of_events() {
    use proptest::test_runner::{Config, TestRunner};
    use std::cell::Cell;
    let config = Config {
        cases: Config::default().cases.max(10_000),
        max_shrink_iters: 20_000,
        source_file: Some(file!()),
        test_name: Some(concat!(
            module_path!(),
            "::local_safety_holds_for_every_sequence_of_events"
        )),
        ..Config::default()
    };
    let cases = config.cases;
    let reached: [Cell<u32>; REACHED.len()] = Default::default();
    let mut runner = TestRunner::new(config);
    let sequences = (any::<bool>(), proptest::collection::vec(event(), 1..80));
    let result = runner.run(&sequences, |(lockstep, events)| {
        let timing = if lockstep {
            Pacing::Lockstep
        } else {
            Pacing::RealTime
        };
        let mut sim = Sim::new(timing);
        for event in events {
            sim.apply(event);
        }
        for (total, n) in reached.iter().zip(sim.reached) {
            total.set(total.get() + n);
        }
        Ok(())
    });
    if let Err(e) = result {
        panic!("{e}");
    }
    let need = (cases / 1000).max(1);
    for (situation, count) in REACHED.iter().zip(&reached) {
        eprintln!("{situation:?}: {}", count.get());
        assert!(
            count.get() >= need,
            "{situation:?} reached {} times in {cases} sequences",
            count.get()
        );
    }
}

/// The next sample, on time.
fn next(reading: Reading) -> Event {
    Event::Sample {
        gap: 1,
        extra_ms: 0,
        reading,
    }
}

fn good(tau_s_nm: f64) -> Event {
    next(Reading::Torque(tau_s_nm))
}

/// The supervisor's setpoint in the unit tests below.
const SETPOINT: Event = Event::Setpoint {
    tau_l_d_nm: 8.0,
    tau_g_nm: 12.0,
};

/// `samples` good samples, each followed by the setpoint.
fn hold(sim: &mut Sim, samples: u32) {
    for _ in 0..samples {
        sim.apply(good(20.0));
        sim.apply(SETPOINT);
    }
}

fn running(timing: Pacing) -> Sim {
    let mut sim = Sim::new(timing);
    sim.apply(good(20.0));
    sim.apply(SETPOINT);
    hold(&mut sim, 300);
    assert_eq!(sim.core.mode(), AgentMode::Running);
    assert!(sim.applied_nm != 0.0);
    sim
}

/// A sensor fault in the middle of a protective stop switches the torque off at once.
#[test]
fn a_sensor_fault_during_a_protective_stop_switches_the_torque_off() {
    for reading in [Reading::NotFinite, Reading::AtRange] {
        let mut sim = running(Pacing::RealTime);
        sim.apply(Event::ProtectiveStop);
        sim.apply(good(20.0));
        assert_eq!(sim.core.mode(), AgentMode::ProtectiveStop);
        assert!(sim.applied_nm != 0.0, "holding gravity");
        sim.apply(next(reading));
        assert_eq!(sim.applied_nm, 0.0, "{reading:?}");
        assert_eq!(sim.core.mode(), AgentMode::TorqueOff);
    }
}

/// A reset while the sensor still reads NaN clears the e-stop but not the sensor fault:
/// the torque stays off.
#[test]
fn a_reset_while_the_sensor_is_still_nan_keeps_the_torque_off() {
    let mut sim = running(Pacing::RealTime);
    sim.apply(Event::EStop);
    sim.apply(next(Reading::NotFinite));
    sim.apply(SETPOINT);
    sim.apply(Event::Reset);
    assert_eq!(sim.core.faults_latched(), Faults::SENSOR_NOT_FINITE);
    assert_eq!(sim.core.mode(), AgentMode::TorqueOff);
    sim.apply(next(Reading::NotFinite));
    assert_eq!(sim.applied_nm, 0.0);
    // A good sample, then a reset: back on, through the rate limit from zero.
    sim.apply(good(20.0));
    sim.apply(Event::Reset);
    assert_eq!(sim.core.mode(), AgentMode::Running);
    sim.apply(good(20.0));
    assert!(sim.applied_nm.abs() <= sim.max_step_nm);
}

/// A reset while the stop is still ramping the interaction term down takes the joint back
/// to its setpoint without a jump in torque.
#[test]
fn a_reset_from_a_stop_still_ramping_is_bumpless() {
    let mut sim = running(Pacing::Lockstep);
    sim.apply(Event::ProtectiveStop);
    hold(&mut sim, 100);
    assert_eq!(sim.core.mode(), AgentMode::ProtectiveStop);
    let ramp = sim.core.tau_l_d_nm;
    assert!(ramp > 0.5 && ramp < 8.0, "mid-ramp: {ramp}");
    sim.apply(Event::Reset);
    assert_eq!(sim.core.mode(), AgentMode::Running);
    hold(&mut sim, 50);
    assert_eq!(sim.core.mode(), AgentMode::Running);
    assert_eq!(sim.core.tau_l_d_nm, 8.0);
}
