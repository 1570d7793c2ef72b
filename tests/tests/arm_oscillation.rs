//! J1's growing 19 Hz oscillation after a reset on the supervised arm (first seen in a
//! relayed multi-process run, docs/findings.md), reproduced with the real nodes (plant,
//! four agents, supervisor) in real time on the in-memory driver's simulated clock,
//! deterministically (`rehabexos_tests::nodes::Arm`), and the design that removes it.
//!
//! Cause: J1 was designed for its lightest link inertia (0.17 kg m^2), but in arm-hold's
//! pose it sees about 1.08 (M11; 0.70 with every other joint free). Against that the
//! light design's loop is barely damped at 18.6 Hz (spectral radius 0.995), and a loop
//! delay of 2 periods with friction compensation (the motor velocity sits in the steep
//! part of the friction curve while the user pushes) makes it grow; the reset's kick
//! gets it there quickly. Neither J4's torque-off nor the reset alone does it.
//!
//! The timeline is the relay run's, with the real supervisor: J1's torque-off (its
//! stale-sensor deadline) stops every joint, the operator's reset (sent to the
//! supervisor, which resets the agents and ramps the setpoints back from what the
//! sensors read over `exercise_ramp_s`) brings them back, J4's stall stops them again.
//! The reset's kick is J1's torque coming back from zero; with that ramp it is smaller
//! than a jump straight to gravity would be (first 100 ms after the reset, J1's shipped
//! design: 5.5 Nm peak to peak against 24 Nm), and the light design takes longer to
//! leave its range after it.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use joint_agent::AgentMode;
use protocol::status::supervisor::{StopCause, SupervisorMode};
use protocol::{Faults, JointId, OperatorAction, SystemConfig};
use rehabexos_tests::nodes::{Arm, ArmOptions, ArmRecord, JointLinkFault, on_actuator_tuning};

fn config() -> SystemConfig {
    SystemConfig::embedded().unwrap()
}

fn report(name: &str, run: &ArmRecord, from: u64, to: u64) {
    let mut line = format!("{name}: J1 p2p tau_s per 100 ms from {from}:");
    let mut t = from;
    while t < to {
        line.push_str(&format!(" {:.1}", run.tau_s_p2p_nm(0, t, t + 100)));
        t += 100;
    }
    eprintln!("{line}; out of range: {:?}", run.out_of_range_tick);
}

const J1: usize = 0;
const J4: usize = 3;
/// The operator's reset in the relay run.
const RESET_TICK: u64 = 5532;

/// One run of the relay run's timeline (or part of it) on arm-hold.
#[derive(Debug, Clone)]
struct Timeline {
    duration_s: f64,
    /// J1's link 30 ms late each way from 5.10 s (J1 torque off), the delay lifted at
    /// 5.45 s, the operator's reset at 5.532 s.
    j1_off: bool,
    /// J4's samples stall from 5.56 s (J4 torque off at about 5.58 s, protective stop).
    j4_off: bool,
    /// J1's loop delay for the whole run, periods.
    delay_periods: u64,
    /// J1's design inertia (`None`: the shipped one).
    design_jl_kg_m2: Option<f64>,
    /// J1's friction compensation (`None`: the scenario's, on).
    friction_model: Option<bool>,
    /// Every joint on its actuator's tuning, as when the finding was made (J3 and J4
    /// have their own since).
    actuator_tuning: bool,
}

impl Timeline {
    fn new(duration_s: f64) -> Self {
        Self {
            duration_s,
            j1_off: false,
            j4_off: false,
            delay_periods: 0,
            design_jl_kg_m2: None,
            friction_model: None,
            actuator_tuning: false,
        }
    }

    fn arm(&self) -> Arm {
        let options = ArmOptions {
            design_jl_kg_m2: vec![self.design_jl_kg_m2, None, None, None],
            friction_model: vec![self.friction_model, None, None, None],
            record: true,
            ..ArmOptions::real_time()
        };
        let config = if self.actuator_tuning {
            on_actuator_tuning(&config())
        } else {
            config()
        };
        let mut arm =
            Arm::with_options(&config, "arm-hold", 1, self.duration_s, &options).expect("the arm");
        arm.delay_commands(J1, self.delay_periods).unwrap();
        if self.j1_off {
            arm.fault_link(&JointLinkFault {
                joint: J1,
                from_tick: 5100,
                until_tick: 5450,
                sample_delay_ticks: 30,
                sample_jitter_ns: 0,
                command_delay_ticks: 30,
                command_jitter_ns: 0,
                sample_every_ticks: 1,
            })
            .unwrap();
        }
        if self.j4_off {
            arm.fault_link(&JointLinkFault {
                joint: J4,
                from_tick: 5560,
                until_tick: 8000,
                sample_delay_ticks: 10_000,
                sample_jitter_ns: 0,
                command_delay_ticks: 0,
                command_jitter_ns: 0,
                sample_every_ticks: 1,
            })
            .unwrap();
        }
        arm
    }

    fn ticks(&self) -> u64 {
        (self.duration_s * 1000.0).round() as u64
    }

    /// Runs to the end, with the operator's reset at [`RESET_TICK`] when J1 went off.
    fn run(&self) -> Arm {
        let mut arm = self.arm();
        if self.j1_off && self.ticks() > RESET_TICK {
            arm.run_to_tick(RESET_TICK).unwrap();
            let reply = arm.operator(OperatorAction::Reset).unwrap();
            assert!(reply.ok, "the reset: {reply:?}");
        }
        arm.run_to_tick(self.ticks()).unwrap();
        arm
    }
}

fn env_f64(name: &str) -> Option<f64> {
    std::env::var(name).ok().and_then(|v| v.parse().ok())
}

/// `CASE=name J1OFF=1 J4OFF=1 DELAY=n FRICTION=0 DESIGN_JL=x DURATION=s`.
#[test]
#[ignore]
fn explore() {
    let flag = |n: &str| std::env::var(n).is_ok_and(|v| v == "1");
    let timeline = Timeline {
        j1_off: flag("J1OFF"),
        j4_off: flag("J4OFF"),
        delay_periods: env_f64("DELAY").unwrap_or(0.0) as u64,
        design_jl_kg_m2: env_f64("DESIGN_JL"),
        friction_model: env_f64("FRICTION").map(|v| v != 0.0),
        ..Timeline::new(env_f64("DURATION").unwrap_or(7.5))
    };
    let arm = timeline.run();
    let run = arm.record().unwrap();
    let name = std::env::var("CASE").unwrap_or_default();
    report(&name, run, 4500, timeline.ticks());
    eprintln!(
        "supervisor: {:?}",
        arm.supervisor().unwrap().status().detections
    );
    if let Ok(path) = std::env::var("CSV") {
        let mut out = String::from("tick,joint,tau_s,tau_g,tau_l,theta_l,theta_m,tau_m,mode\n");
        for (j, rows) in run.rows.iter().enumerate() {
            for r in rows {
                out.push_str(&format!(
                    "{},{},{},{},{},{},{},{},{:?}\n",
                    r.tick,
                    j,
                    r.tau_s_nm,
                    r.tau_g_nm,
                    r.tau_l_nm,
                    r.theta_l_rad,
                    r.theta_m_rad,
                    r.tau_m_applied_nm,
                    r.mode
                ));
            }
        }
        std::fs::write(path, out).unwrap();
    }
}

/// The relay run's conditions with a loop delay on J1.
fn delayed_relay_run(design_jl_kg_m2: Option<f64>, delay_periods: u64) -> Arm {
    delayed_relay_timeline(design_jl_kg_m2, delay_periods).run()
}

fn delayed_relay_timeline(design_jl_kg_m2: Option<f64>, delay_periods: u64) -> Timeline {
    Timeline {
        j1_off: true,
        j4_off: true,
        delay_periods,
        design_jl_kg_m2,
        ..Timeline::new(7.5)
    }
}

/// The tick of the first detection of `joint` whose cause `matches`.
fn detected(arm: &Arm, joint: &str, matches: impl Fn(&StopCause) -> bool) -> Option<u64> {
    let joint: JointId = joint.parse().unwrap();
    arm.supervisor()
        .unwrap()
        .status()
        .detections
        .iter()
        .find(|d| match &d.cause {
            StopCause::JointFault { joint: j, .. } | StopCause::JointLost { joint: j, .. } => {
                *j == joint && matches(&d.cause)
            }
            _ => false,
        })
        .map(|d| d.tick)
}

/// The finding was made with every joint on its actuator's tuning; with J3 and J4 on
/// their own (a faster disturbance estimate, stable against a clamped link) the same
/// light J1 design, delay and reset stay in range: part of the growth went through the
/// arm's coupling to the light joints' weaker loops.
#[test]
fn j1_light_design_grows_out_of_range_after_the_reset_with_a_loop_delay() {
    // The delay alone grows too, more slowly: without the faults and the reset J1 is
    // still inside its range at the end of the run.
    let quiet = Timeline {
        delay_periods: 2,
        design_jl_kg_m2: Some(0.17),
        actuator_tuning: true,
        ..Timeline::new(7.5)
    }
    .run();
    let quiet = quiet.record().unwrap();
    report("design 0.17, delay 2, no fault", quiet, 5500, 7500);
    assert_eq!(quiet.out_of_range_tick, vec![None; 4]);
    // The finding, reproduced: designed for 0.17 kg m^2, J1 leaves its sensor range
    // after the reset, within the 7.5 s in which the same delay without the reset stays
    // inside it (above). The real supervisor ramps the setpoints back over its
    // exercise ramp, a third of the kick of a jump, so it takes longer than in the relay
    // run (1.3 s): 1.48 s (tick 7013) here.
    let arm = Timeline {
        actuator_tuning: true,
        ..delayed_relay_timeline(Some(0.17), 2)
    }
    .run();
    let run = arm.record().unwrap();
    report("design 0.17, delay 2", run, 5500, 7500);
    let tick = run.out_of_range_tick[J1].expect("J1 should have grown out of range");
    assert!(
        (5600..7500).contains(&tick),
        "J1 out of range at tick {tick}, {:.2} s after the reset",
        (tick - RESET_TICK) as f64 * 1e-3
    );
    // With the shipped J3 and J4 tuning the same run stays in range and decays.
    let shipped = delayed_relay_run(Some(0.17), 2);
    let run = shipped.record().unwrap();
    report("design 0.17, delay 2, shipped J3 and J4", run, 5500, 7500);
    assert_eq!(run.out_of_range_tick, vec![None; 4]);
    let early = run.tau_s_p2p_nm(J1, 5600, 5700);
    let late = run.tau_s_p2p_nm(J1, 7400, 7500);
    assert!(
        late < 0.5 * early,
        "J1 {early:.1} -> {late:.1} Nm peak to peak"
    );
}

#[test]
fn j1_shipped_design_settles_after_the_reset_with_a_loop_delay() {
    for delay in [2, 3] {
        let timeline = Timeline {
            j1_off: true,
            j4_off: true,
            delay_periods: delay,
            ..Timeline::new(7.5)
        };
        let mut arm = timeline.arm();
        // J1's link goes 30 ms late: its stale-sensor deadline (20 periods) switches its
        // torque off, and the supervisor stops every joint on J1's fault.
        arm.run_to_tick(5400).unwrap();
        let j1 = arm.agent(J1).unwrap().core();
        assert_eq!(j1.mode(), AgentMode::TorqueOff, "delay {delay}");
        assert!(j1.faults_latched().contains(Faults::STALE_SENSOR));
        let stale_at = detected(
            &arm,
            "J1",
            |c| matches!(c, StopCause::JointFault { faults, .. } if faults.contains("StaleSensor")),
        );
        assert!(
            stale_at.is_some_and(|t| (5100..5160).contains(&t)),
            "delay {delay}: J1's stale sensor detected at {stale_at:?}: {:?}",
            arm.supervisor().unwrap().status().detections
        );
        for i in 1..4 {
            assert_eq!(
                arm.agent(i).unwrap().core().mode(),
                AgentMode::ProtectiveStop,
                "delay {delay}: agent {i}"
            );
        }
        // The operator's reset, once the delay is lifted, brings every joint back.
        arm.run_to_tick(RESET_TICK).unwrap();
        let reply = arm.operator(OperatorAction::Reset).unwrap();
        assert!(reply.ok, "delay {delay}: {reply:?}");
        arm.run_to_tick(5555).unwrap();
        for i in 0..4 {
            let agent = arm.agent(i).unwrap().core();
            assert_eq!(agent.mode(), AgentMode::Running, "delay {delay}: agent {i}");
            assert!(agent.faults_latched().is_empty(), "agent {i}");
        }
        let status = arm.supervisor().unwrap().status();
        assert_eq!(status.mode, SupervisorMode::Running, "{:?}", status.causes);
        // J4's samples stall: its deadline switches its torque off, the others stop.
        arm.run_to_tick(timeline.ticks()).unwrap();
        let j4 = arm.agent(J4).unwrap().core();
        assert_eq!(j4.mode(), AgentMode::TorqueOff, "delay {delay}");
        assert!(j4.faults_latched().contains(Faults::STALE_SENSOR));
        let j4_at = detected(&arm, "J4", |_| true);
        assert!(
            j4_at.is_some_and(|t| (5560..5620).contains(&t)),
            "delay {delay}: J4 detected at {j4_at:?}"
        );
        for i in 0..3 {
            assert_eq!(
                arm.agent(i).unwrap().core().mode(),
                AgentMode::ProtectiveStop,
                "delay {delay}: agent {i}"
            );
        }
        let run = arm.record().unwrap();
        report(&format!("shipped design, delay {delay}"), run, 5500, 7500);
        assert_eq!(run.out_of_range_tick, vec![None; 4], "delay {delay}");
        // Settled: the last half second is as quiet as before the faults.
        let late = run.tau_s_p2p_nm(J1, 7000, 7500);
        assert!(
            late < 3.0,
            "delay {delay}: J1 p2p {late:.1} Nm in the last 0.5 s"
        );
    }
}

#[test]
fn j1_shipped_design_is_stable_over_its_inertia_range_with_delay() {
    use joint_agent::analysis::{StateSource, closed_loop_radius};
    use joint_agent::{AgentCore, AgentParams, JointModel};
    let cfg = config();
    let regulator_for = |jl: Option<f64>| {
        let mut actuator = cfg.joint_design_actuator("J1").unwrap();
        if let Some(jl) = jl {
            actuator.jl_kg_m2 = jl;
        }
        let params = AgentParams {
            friction_model: true,
            ..AgentParams::new("J1".parse().unwrap())
        };
        (AgentCore::new(&actuator, params).unwrap(), actuator)
    };
    let (shipped, actuator) = regulator_for(None);
    let (light, _) = regulator_for(Some(0.17));
    // J1's M11 over the arm's range (config comment): 0.170 .. 1.710 kg m^2.
    let mut worst: f64 = 0.0;
    for i in 0..=20 {
        let jl = 0.17 + (1.71 - 0.17) * f64::from(i) / 20.0;
        let plant = JointModel::new(
            actuator.jm_kg_m2,
            jl,
            actuator.k_nm_per_rad,
            actuator.c_nms_per_rad,
        )
        .unwrap();
        for d in 0..=3 {
            let r = closed_loop_radius(shipped.regulator(), &plant, d, StateSource::Estimated);
            worst = worst.max(r);
            assert!(
                r < 0.985,
                "shipped design: Jl {jl:.3}, delay {d}: radius {r:.4}"
            );
        }
    }
    eprintln!("shipped J1 design: worst radius {worst:.4} over 0.17..1.71 kg m^2, 0..3 periods");
    let nominal = JointModel::from_actuator(&actuator).unwrap();
    for (name, plant) in joint_agent::analysis::environments(&nominal).unwrap() {
        let margin = joint_agent::analysis::delay_margin_periods(
            shipped.regulator(),
            &plant,
            StateSource::Estimated,
            10,
        );
        eprintln!("shipped J1 design against the {name}: delay margin {margin:?} periods");
        assert!(margin.is_some_and(|m| m >= 2), "{name}: {margin:?}");
    }
    let heavy = JointModel::new(
        actuator.jm_kg_m2,
        1.71,
        actuator.k_nm_per_rad,
        actuator.c_nms_per_rad,
    )
    .unwrap();
    let r = closed_loop_radius(light.regulator(), &heavy, 0, StateSource::Estimated);
    assert!(r > 1.0, "the light design at 1.71 kg m^2: radius {r:.4}");
}
