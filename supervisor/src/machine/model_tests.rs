//! Model-based tests of the supervisor's state machine: random sequences of what the
//! supervisor can see (agents' reports, tokens going and coming back, hung agents, the
//! plant lost and back, every operator request, faults latched and cleared, time
//! passing) run against the real [`SupervisorCore`] and a simulated arm of four agents
//! that obey its commands as the real ones do. The safety invariants are checked after
//! every event; proptest shrinks a failing sequence and keeps it in
//! `proptest-regressions/` (committed, replayed first on every run).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::LazyLock;

use proptest::prelude::*;
use protocol::{
    Command, Direction, ExerciseSpec, Faults, JointId, JointReference, JointState, LoopTiming,
    OperatorAction, SupervisorCommand,
};

use super::{Cause, SupervisorCore, SupervisorMode};
use protocol::Pacing;

const JOINTS: usize = 4;
/// Plant ticks per supervisor period (1 kHz plant, 250 Hz supervisor).
const TICKS_PER_PERIOD: u64 = 4;
const Q_RAD: [f64; JOINTS] = [0.3, 0.4, 0.2, 0.9];

/// A real-time core for the four joints, built once (the URDF is parsed once) and cloned
/// for every sequence.
static CORE: LazyLock<SupervisorCore> = LazyLock::new(|| super::tests::core(Pacing::RealTime));

/// The faults an agent latches by itself (the supervisor's own `EStop` and
/// `ProtectiveStop` reach it only as commands).
const AGENT_FAULTS: [Faults; 4] = [
    Faults::STALE_SENSOR,
    Faults::SENSOR_OUT_OF_RANGE,
    Faults::SENSOR_NOT_FINITE,
    Faults::STALE_SETPOINT,
];

/// Situations the random sequences must reach, counted over a run so a property that
/// holds only because the situation never arose cannot pass.
#[derive(Debug, Clone, Copy)]
enum Reached {
    OperatorProtectiveStopWhileRunning,
    EStopDuringProtectiveStop,
    EStopDuringReset,
    ProtectiveStopDuringReset,
    AgentLostDuringReset,
    PlantLostDuringReset,
    SecondCauseDuringStop,
    AgentRejoinedDuringEStop,
    ResetRefusedWithPlantDown,
    ResetRefusedWithAgentDown,
    ResetRefusedByLatchedFault,
    ResetCompleted,
    DeafAgentToldAgain,
}

const REACHED: [Reached; 13] = [
    Reached::OperatorProtectiveStopWhileRunning,
    Reached::EStopDuringProtectiveStop,
    Reached::EStopDuringReset,
    Reached::ProtectiveStopDuringReset,
    Reached::AgentLostDuringReset,
    Reached::PlantLostDuringReset,
    Reached::SecondCauseDuringStop,
    Reached::AgentRejoinedDuringEStop,
    Reached::ResetRefusedWithPlantDown,
    Reached::ResetRefusedWithAgentDown,
    Reached::ResetRefusedByLatchedFault,
    Reached::ResetCompleted,
    Reached::DeafAgentToldAgain,
];

#[derive(Debug, Clone)]
enum Event {
    /// Supervisor periods pass: every live, responsive agent reports once per period,
    /// then the deadlines are checked and the outer loop steps.
    Advance {
        periods: u32,
    },
    /// One agent reports out of turn.
    Report {
        joint: usize,
    },
    /// The agent's process exits: its token goes, it reports and hears nothing.
    Killed {
        joint: usize,
    },
    /// A new process for the joint: token back, no latched fault, idle.
    Restarted {
        joint: usize,
    },
    /// The process hangs (token stays: Zenoh's lease is seconds): silent and deaf.
    Hangs {
        joint: usize,
    },
    Wakes {
        joint: usize,
    },
    /// The agent latches one of its own faults.
    Latches {
        joint: usize,
        fault: usize,
    },
    /// The fault's cause goes away (a reset may now clear it).
    CauseGone {
        joint: usize,
    },
    PlantLost,
    PlantBack,
    EStop,
    ProtectiveStop,
    Reset,
    Exercise {
        joint_exercise: bool,
    },
}

fn event() -> impl Strategy<Value = Event> {
    let joint = 0..JOINTS;
    prop_oneof![
        6 => (1u32..5).prop_map(|periods| Event::Advance { periods }),
        2 => joint.clone().prop_map(|joint| Event::Report { joint }),
        1 => joint.clone().prop_map(|joint| Event::Killed { joint }),
        1 => joint.clone().prop_map(|joint| Event::Restarted { joint }),
        1 => joint.clone().prop_map(|joint| Event::Hangs { joint }),
        1 => joint.clone().prop_map(|joint| Event::Wakes { joint }),
        1 => (joint.clone(), 0..AGENT_FAULTS.len())
            .prop_map(|(joint, fault)| Event::Latches { joint, fault }),
        1 => joint.prop_map(|joint| Event::CauseGone { joint }),
        1 => Just(Event::PlantLost),
        1 => Just(Event::PlantBack),
        2 => Just(Event::EStop),
        2 => Just(Event::ProtectiveStop),
        4 => Just(Event::Reset),
        1 => any::<bool>().prop_map(|joint_exercise| Event::Exercise { joint_exercise }),
    ]
}

/// One simulated joint agent: what the real agent does with the supervisor's commands,
/// reduced to its latched faults (an e-stop and a protective stop latch, a reset clears
/// each fault whose cause is gone).
#[derive(Debug, Clone, Default)]
struct SimAgent {
    alive: bool,
    hung: bool,
    latched: Faults,
    /// Own faults whose cause is still there (a reset leaves them latched).
    cause_present: Faults,
    tick: u64,
    seq: u64,
    /// It reported with nothing latched since the core last sent a reset.
    confirmed_reset: bool,
    last_report_ns: Option<u64>,
}

impl SimAgent {
    fn responsive(&self) -> bool {
        self.alive && !self.hung
    }

    fn hear(&mut self, command: &SupervisorCommand, joint: JointId) {
        if !self.responsive() || !command.addresses(joint) {
            return;
        }
        match command.command {
            Command::EStop => self.latched.insert(Faults::E_STOP),
            Command::ProtectiveStop => self.latched.insert(Faults::PROTECTIVE_STOP),
            Command::Reset => self.latched = self.latched & self.cause_present,
        }
    }
}

struct Sim {
    core: SupervisorCore,
    agents: [SimAgent; JOINTS],
    plant_alive: bool,
    now_ns: u64,
    period_ns: u64,
    timeout_ns: u64,
    /// An operator reset was accepted and no stop has come since.
    reset_requested: bool,
    /// Every command the core emitted during the current event.
    emitted: Vec<SupervisorCommand>,
    /// The commands of the core's last call, and the mode before it.
    call: Vec<SupervisorCommand>,
    /// Periods in a row each agent reported in the same stop.
    stop_periods: [u32; JOINTS],
    /// How often each [`Reached`] situation came up.
    reached: [u32; REACHED.len()],
    mode: SupervisorMode,
    log: Vec<String>,
}

impl Sim {
    fn new() -> Self {
        let core = CORE.clone();
        let period_ns = core.period_ns();
        let timeout_ns = u64::from(core.settings.config.liveness_timeout_periods) * period_ns;
        let mut sim = Self {
            core,
            agents: Default::default(),
            plant_alive: true,
            now_ns: 1_000_000,
            period_ns,
            timeout_ns,
            reset_requested: false,
            emitted: Vec::new(),
            call: Vec::new(),
            stop_periods: [0; JOINTS],
            reached: [0; REACHED.len()],
            mode: SupervisorMode::Waiting,
            log: Vec::new(),
        };
        // The system as it starts: every process up, the first reports in, running.
        sim.core.on_plant_liveliness(true, sim.now_ns);
        for j in 0..JOINTS {
            sim.agents[j].alive = true;
            sim.core
                .on_agent_liveliness(JointId::from_index(j).unwrap(), true, sim.now_ns);
        }
        sim.period();
        sim.emitted.clear();
        assert_eq!(sim.core.mode(), SupervisorMode::Running);
        sim
    }

    fn joint(j: usize) -> JointId {
        JointId::from_index(j).unwrap()
    }

    /// Hands the commands of the core's last call to the agents (in order, at once) and
    /// checks the mode it left the core in against them.
    fn deliver(&mut self) {
        let commands: Vec<SupervisorCommand> = self.core.take_commands().collect();
        if Self::sent(&commands, Command::Reset) {
            // Whether or not an agent hears it: one that missed the stop as well reports
            // clean, and that is all the core can know.
            for agent in &mut self.agents {
                agent.confirmed_reset = false;
            }
        }
        for command in &commands {
            for (j, agent) in self.agents.iter_mut().enumerate() {
                agent.hear(command, Self::joint(j));
            }
        }
        let before = self.mode;
        self.mode = self.core.mode();
        self.call = commands;
        self.check_invariants(before);
        self.emitted.append(&mut self.call);
    }

    fn report(&mut self, j: usize) {
        if !self.agents[j].responsive() {
            return;
        }
        let agent = &mut self.agents[j];
        agent.tick += TICKS_PER_PERIOD;
        agent.seq += 1;
        agent.last_report_ns = Some(self.now_ns);
        if agent.latched.is_empty() {
            agent.confirmed_reset = true;
        }
        let g = 10.0 * (j as f64 + 1.0);
        let state = JointState {
            joint: Self::joint(j),
            seq: agent.seq,
            timestamp_ns: self.now_ns,
            sensor_seq: agent.tick,
            sensor_tick: agent.tick,
            setpoint_seq: None,
            theta_l_rad: Q_RAD[j],
            tau_s_nm: g,
            tau_s_hat_nm: g,
            tau_s_dot_hat_nm_per_s: 0.0,
            tau_lg_hat_nm: g,
            tau_l_d_nm: 0.0,
            tau_g_nm: g,
            tau_m_nm: g,
            faults_active: agent.latched,
            faults_latched: agent.latched,
            timing: LoopTiming::default(),
        };
        self.core.on_state(&state, self.now_ns);
        self.deliver();
    }

    fn period(&mut self) {
        self.now_ns += self.period_ns;
        let mode_at_start = self.core.mode();
        for j in 0..JOINTS {
            self.report(j);
        }

        self.core.check_deadlines(self.now_ns);
        self.deliver();
        self.core.step(self.now_ns);
        self.deliver();
        self.check_silence();
        self.check_stop_reached_everyone(mode_at_start);
    }

    /// A stop is never dropped: an agent that reports without it (deaf when it went out)
    /// has it by the end of its second period of reports in the stop.
    fn check_stop_reached_everyone(&mut self, mode_at_start: SupervisorMode) {
        let stop = match self.core.mode() {
            SupervisorMode::EStop => Faults::E_STOP,
            SupervisorMode::ProtectiveStop => Faults::E_STOP | Faults::PROTECTIVE_STOP,
            _ => Faults::NONE,
        };
        for (j, agent) in self.agents.iter().enumerate() {
            let reported = agent.last_report_ns == Some(self.now_ns);
            if stop.is_empty() || self.core.mode() != mode_at_start || !reported {
                self.stop_periods[j] = 0;
                continue;
            }
            self.stop_periods[j] += 1;
            assert!(
                self.stop_periods[j] < 2 || agent.latched.intersects(stop),
                "{:?} reported {} periods in {mode_at_start:?} and is not stopped ({agent:?})\n{}",
                Self::joint(j),
                self.stop_periods[j],
                self.log.join("\n")
            );
        }
    }

    /// Whether `command` went to every joint during this event.
    fn broadcast(&self, command: Command) -> bool {
        Self::sent(&self.emitted, command) || Self::sent(&self.call, command)
    }

    fn sent(commands: &[SupervisorCommand], command: Command) -> bool {
        commands
            .iter()
            .any(|c| c.joint.is_none() && c.command == command)
    }

    /// The command of the stop the core is in, to every joint, during this event.
    fn stop_command_emitted(&self) -> bool {
        match self.core.mode() {
            SupervisorMode::EStop => self.broadcast(Command::EStop),
            SupervisorMode::ProtectiveStop => self.broadcast(Command::ProtectiveStop),
            _ => false,
        }
    }

    /// The command of the stop the core is in, to every joint, in its last call.
    fn stop_command_in_call(&self) -> bool {
        match self.core.mode() {
            SupervisorMode::EStop => Self::sent(&self.call, Command::EStop),
            SupervisorMode::ProtectiveStop => Self::sent(&self.call, Command::ProtectiveStop),
            _ => false,
        }
    }

    /// A responsive-looking agent that is silent past the liveness timeout is not counted
    /// alive, and the arm is neither running nor resetting with it (any mode but waiting).
    fn check_silence(&self) {
        let mode = self.core.mode();
        if mode == SupervisorMode::Waiting {
            return;
        }
        let status = self.core.status();
        for (j, agent) in self.agents.iter().enumerate() {
            let Some(last) = agent.last_report_ns else {
                continue;
            };
            if agent.alive && self.now_ns.saturating_sub(last) > self.timeout_ns + self.period_ns {
                let name = Self::joint(j).to_string();
                assert!(
                    !status.joints[&name].alive,
                    "{name} silent for {} ms is still counted alive\n{}",
                    (self.now_ns - last) / 1_000_000,
                    self.log.join("\n")
                );
                assert!(
                    !matches!(mode, SupervisorMode::Running | SupervisorMode::Resetting),
                    "{name} silent and the supervisor is {mode:?}\n{}",
                    self.log.join("\n")
                );
            }
        }
    }

    fn reach(&mut self, situation: Reached) {
        self.reached[situation as usize] += 1;
    }

    fn apply(&mut self, event: &Event) {
        self.emitted.clear();
        self.log.push(format!("{event:?}"));
        let before = self.core.mode();
        let detections_before = self.core.detections().len();
        let causes_before = self.core.causes().len();
        let resent_before = self.core.counters().stops_resent;
        let stopped = matches!(
            before,
            SupervisorMode::ProtectiveStop | SupervisorMode::EStop
        );
        match (event, before) {
            (Event::ProtectiveStop, SupervisorMode::Running) => {
                self.reach(Reached::OperatorProtectiveStopWhileRunning);
            }
            (Event::EStop, SupervisorMode::ProtectiveStop) => {
                self.reach(Reached::EStopDuringProtectiveStop)
            }
            (Event::EStop, SupervisorMode::Resetting) => self.reach(Reached::EStopDuringReset),
            (Event::ProtectiveStop, SupervisorMode::Resetting) => {
                self.reach(Reached::ProtectiveStopDuringReset);
            }
            (Event::Killed { joint } | Event::Hangs { joint }, SupervisorMode::Resetting)
                if self.agents[*joint].responsive() =>
            {
                self.reach(Reached::AgentLostDuringReset);
            }
            (Event::PlantLost, SupervisorMode::Resetting) if self.plant_alive => {
                self.reach(Reached::PlantLostDuringReset);
            }
            (Event::Restarted { joint }, SupervisorMode::EStop) if !self.agents[*joint].alive => {
                self.reach(Reached::AgentRejoinedDuringEStop);
            }
            (Event::Reset, SupervisorMode::ProtectiveStop | SupervisorMode::EStop)
                if !self.plant_alive =>
            {
                self.reach(Reached::ResetRefusedWithPlantDown);
            }
            (Event::Reset, SupervisorMode::ProtectiveStop | SupervisorMode::EStop)
                if self.agents.iter().any(|a| !a.alive) =>
            {
                self.reach(Reached::ResetRefusedWithAgentDown);
            }
            _ => {}
        }
        match *event {
            Event::Advance { periods } => {
                for _ in 0..periods {
                    self.period();
                }
            }
            Event::Report { joint } => self.report(joint),
            Event::Killed { joint } => {
                let was = self.agents[joint].alive;
                self.agents[joint].alive = false;
                self.core
                    .on_agent_liveliness(Self::joint(joint), false, self.now_ns);
                self.deliver();
                if was {
                    // A loss in any mode is detected and stops the arm in that call.
                    assert!(
                        self.core.detections().len() > detections_before,
                        "{:?}'s token went in {before:?}: no detection\n{}",
                        Self::joint(joint),
                        self.log.join("\n")
                    );
                    self.assert_stopped_with_command("a token went");
                }
            }
            Event::Restarted { joint } => {
                if !self.agents[joint].alive {
                    self.agents[joint] = SimAgent {
                        alive: true,
                        // Its report numbers start again; the plant's ticks go on.
                        tick: self.agents[joint].tick,
                        ..SimAgent::default()
                    };
                    self.core
                        .on_agent_liveliness(Self::joint(joint), true, self.now_ns);
                    self.deliver();
                }
            }
            Event::Hangs { joint } => self.agents[joint].hung = true,
            Event::Wakes { joint } => self.agents[joint].hung = false,
            Event::Latches { joint, fault } => {
                let agent = &mut self.agents[joint];
                if agent.responsive() {
                    agent.latched.insert(AGENT_FAULTS[fault]);
                    agent.cause_present.insert(AGENT_FAULTS[fault]);
                    self.report(joint);
                }
            }
            Event::CauseGone { joint } => self.agents[joint].cause_present = Faults::NONE,
            Event::PlantLost => {
                let was = self.plant_alive;
                self.plant_alive = false;
                self.core.on_plant_liveliness(false, self.now_ns);
                self.deliver();
                if was {
                    self.assert_stopped_with_command("the plant was lost");
                }
            }
            Event::PlantBack => {
                self.plant_alive = true;
                self.core.on_plant_liveliness(true, self.now_ns);
                self.deliver();
            }
            Event::EStop => {
                let reply = self.core.on_operator(&OperatorAction::EStop, self.now_ns);
                self.deliver();
                assert!(reply.is_ok(), "e-stop refused: {reply:?}");
                assert_eq!(
                    self.core.mode(),
                    SupervisorMode::EStop,
                    "e-stop requested in {before:?}\n{}",
                    self.log.join("\n")
                );
                assert!(
                    self.broadcast(Command::EStop),
                    "e-stop requested in {before:?}: no EStop went out ({:?})\n{}",
                    self.emitted,
                    self.log.join("\n")
                );
            }
            Event::ProtectiveStop => {
                let reply = self
                    .core
                    .on_operator(&OperatorAction::ProtectiveStop, self.now_ns);
                self.deliver();
                assert!(reply.is_ok(), "protective stop refused: {reply:?}");
                self.assert_stopped_with_command("the operator's protective stop");
            }
            Event::Reset => {
                let reply = self.core.on_operator(&OperatorAction::Reset, self.now_ns);
                self.deliver();
                let stopped = matches!(
                    before,
                    SupervisorMode::ProtectiveStop | SupervisorMode::EStop
                );
                if let Ok(done) = &reply
                    && stopped
                {
                    self.reset_requested = true;
                    assert!(done.done.contains("reset"), "{done:?}");
                }
                let process_down = self.agents.iter().any(|a| !a.alive) || !self.plant_alive;
                if reply.is_err() {
                    let status = self.core.status();
                    let counted_lost =
                        (0..JOINTS).any(|j| !status.joints[&Self::joint(j).to_string()].alive);
                    assert!(
                        process_down || counted_lost,
                        "reset refused with every process up: {reply:?}\n{}",
                        self.log.join("\n")
                    );
                    assert_eq!(self.core.mode(), before, "a refused reset changed the mode");
                } else if stopped {
                    assert!(
                        !process_down,
                        "reset accepted with a process down\n{}",
                        self.log.join("\n")
                    );
                }
            }
            Event::Exercise { joint_exercise } => {
                let spec = if joint_exercise {
                    ExerciseSpec::Joint {
                        direction: Direction::Assist,
                        stiffness_nm_per_rad: 50.0,
                        damping_nms_per_rad: 0.0,
                        reference: JointReference {
                            joint: Some(Self::joint(1)),
                            amplitude_rad: 0.1,
                            frequency_hz: 0.5,
                        },
                    }
                } else {
                    ExerciseSpec::Transparent
                };
                let reply = self
                    .core
                    .on_operator(&OperatorAction::SetExercise(spec), self.now_ns);
                self.deliver();
                assert_eq!(
                    reply.is_ok(),
                    before == SupervisorMode::Running,
                    "exercise in {before:?}: {reply:?}"
                );
                assert_eq!(self.core.mode(), before);
            }
        }
        if stopped && self.core.causes().len() > causes_before {
            self.reach(Reached::SecondCauseDuringStop);
        }
        if self.core.counters().stops_resent > resent_before {
            self.reach(Reached::DeafAgentToldAgain);
        }
    }

    fn assert_stopped_with_command(&self, what: &str) {
        let mode = self.core.mode();
        assert!(
            matches!(mode, SupervisorMode::ProtectiveStop | SupervisorMode::EStop),
            "{what}: the supervisor is {mode:?}\n{}",
            self.log.join("\n")
        );
        assert!(
            self.stop_command_emitted(),
            "{what}: in {mode:?} and no {mode:?} command went out ({:?})\n{}",
            self.emitted,
            self.log.join("\n")
        );
    }

    /// After every call into the core: `before` is the mode before the call, the
    /// commands it made are in `self.call`.
    fn check_invariants(&mut self, before: SupervisorMode) {
        let mode = self.core.mode();
        if mode != before {
            self.stop_periods = [0; JOINTS];
        }
        if before == SupervisorMode::Resetting && mode == SupervisorMode::Running {
            self.reach(Reached::ResetCompleted);
        }
        if before == SupervisorMode::Resetting
            && matches!(mode, SupervisorMode::ProtectiveStop | SupervisorMode::EStop)
            && self.core.detections().last().is_some_and(|d| {
                matches!(&d.cause, Cause::JointFault { faults, .. } if faults.contains("reset refused"))
            })
        {
            self.reach(Reached::ResetRefusedByLatchedFault);
        }
        let log = || self.log.join("\n");
        // A stop (entered, or asserted again) needs a reset of its own.
        if matches!(mode, SupervisorMode::ProtectiveStop | SupervisorMode::EStop)
            && (mode != before || self.stop_command_in_call())
        {
            self.reset_requested = false;
        }
        // Entering a stop (from any other mode, a refused reset included) tells every
        // joint in the same call.
        if matches!(mode, SupervisorMode::ProtectiveStop | SupervisorMode::EStop) && mode != before
        {
            assert!(
                self.stop_command_in_call(),
                "{before:?} -> {mode:?} without a {mode:?} command ({:?})\n{}",
                self.emitted,
                log()
            );
        }
        if mode == SupervisorMode::Running {
            for (j, agent) in self.agents.iter().enumerate() {
                assert!(
                    agent.alive || self.core.tracks[j].token != Some(false),
                    "running while {:?}'s token is gone\n{}",
                    Self::joint(j),
                    log()
                );
            }
            assert!(
                self.core.plant_token != Some(false),
                "running while the plant is lost\n{}",
                log()
            );
            assert!(
                self.core.causes().is_empty(),
                "running with causes {:?}\n{}",
                self.core.causes(),
                log()
            );
            // Every agent's last report to reach the core shows nothing latched.
            for (j, track) in self.core.tracks.iter().enumerate() {
                let latched = track.state.map(|s| s.faults_latched);
                assert!(
                    latched.is_none_or(|f| f.is_empty()),
                    "running while {:?} reports {latched:?} latched\n{}",
                    Self::joint(j),
                    log()
                );
            }
        }
        if mode == SupervisorMode::Running && before != SupervisorMode::Running {
            assert!(
                matches!(before, SupervisorMode::Waiting | SupervisorMode::Resetting),
                "{before:?} -> running without a reset\n{}",
                log()
            );
            if before == SupervisorMode::Resetting {
                assert!(
                    self.reset_requested,
                    "running again with no reset since the stop\n{}",
                    log()
                );
                for (j, agent) in self.agents.iter().enumerate() {
                    assert!(
                        agent.confirmed_reset,
                        "running again before {:?} confirmed the reset ({agent:?})\n{}",
                        Self::joint(j),
                        log()
                    );
                }
            }
        }
        if mode == SupervisorMode::Resetting && before != SupervisorMode::Resetting {
            assert!(
                Self::sent(&self.call, Command::Reset),
                "resetting without a Reset command\n{}",
                log()
            );
        }
    }
}

/// 10 000 random sequences (`PROPTEST_CASES` sets more), each situation of
/// [`Reached`] met at least once per 1000 of them.
#[test]
fn safety_invariants_hold_for_every_sequence_of_events() {
    use proptest::test_runner::{Config, TestRunner};
    use std::cell::Cell;
    let config = Config {
        cases: Config::default().cases.max(10_000),
        max_shrink_iters: 20_000,
        source_file: Some(file!()),
        test_name: Some(concat!(
            module_path!(),
            "::safety_invariants_hold_for_every_sequence_of_events"
        )),
        ..Config::default()
    };
    let cases = config.cases;
    let reached: [Cell<u32>; REACHED.len()] = Default::default();
    let mut runner = TestRunner::new(config);
    let result = runner.run(&proptest::collection::vec(event(), 1..40), |events| {
        let mut sim = Sim::new();
        for event in &events {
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

/// The sequence found on the running system: an e-stop, a reset, and at once a second
/// e-stop. The second must go out, and the clean reports that follow must not bring the
/// arm back.
#[test]
fn a_second_e_stop_during_the_reset_is_sent_and_holds() {
    let mut sim = Sim::new();
    sim.apply(&Event::EStop);
    sim.apply(&Event::Advance { periods: 250 });
    sim.apply(&Event::Reset);
    assert_eq!(sim.core.mode(), SupervisorMode::Resetting);
    sim.apply(&Event::EStop);
    assert!(sim.broadcast(Command::EStop), "{:?}", sim.emitted);
    sim.apply(&Event::Advance { periods: 250 });
    assert_eq!(sim.core.mode(), SupervisorMode::EStop);
    assert!(sim.core.causes().contains(&Cause::EStop));
}

/// An agent lost, restarted and lost again while the others have been reset is caught,
/// and the arm stops (its first loss is still a recorded cause then).
#[test]
fn an_agent_lost_again_during_the_reset_stops_the_arm() {
    for lose in [Event::Killed { joint: 2 }, Event::Hangs { joint: 2 }] {
        let mut sim = Sim::new();
        sim.apply(&Event::Killed { joint: 2 });
        sim.apply(&Event::Restarted { joint: 2 });
        sim.apply(&Event::Advance { periods: 3 });
        // The restarted agent's setpoints resume first; the reset goes out two periods on.
        sim.apply(&Event::Reset);
        sim.apply(&Event::Advance { periods: 2 });
        assert_eq!(sim.core.mode(), SupervisorMode::Resetting, "{:?}", sim.log);
        sim.apply(&lose);
        let mut sent = sim.emitted.clone();
        sim.apply(&Event::Advance { periods: 20 });
        sent.extend(sim.emitted.iter().copied());
        assert_eq!(sim.core.mode(), SupervisorMode::ProtectiveStop, "{lose:?}");
        assert!(
            Sim::sent(&sent, Command::ProtectiveStop),
            "{lose:?}: {sent:?}"
        );
        let status = sim.core.status();
        assert!(!status.joints["J3"].alive, "{lose:?}");
    }
}
