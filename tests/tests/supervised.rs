//! The supervised system as real processes: sim-plant with the four-joint arm, four
//! joint-agents (J1, J2, J4 on AG1; J3 on AG2) and the supervisor, over Zenoh on a free
//! loopback port, in lockstep (the plant waits for every agent's command and for the
//! supervisor's tick, so the figures do not depend on how loaded the machine is).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use protocol::status::plant::RunSummary;
use protocol::status::supervisor::{StopCause, SupervisorMode, SupervisorSummary};
use protocol::{ContactPoint, Direction, ExerciseSpec, Faults, HandleReference, Pacing};
use rehabexos_tests::faults::{Probe, check_drive_watchdog};
use rehabexos_tests::system::{
    PlantRow, StatusWatch, System, SystemSpec, Transparency, agent_summary, by_joint, finish,
    read_trace, reset_until_running, typed,
};

fn temp_csv(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("rehabexos-sup-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join("plant.csv")
}

/// Runs the whole system to the end; returns the trace and the summaries.
fn run_to_end(
    spec: &SystemSpec,
) -> (
    Vec<PlantRow>,
    serde_json::Value,
    serde_json::Value,
    Vec<serde_json::Value>,
) {
    let mut system = System::start(spec);
    let timeout = Duration::from_secs(240);
    let (plant, plant_err) = finish(system.plant.take().unwrap(), timeout);
    let (sup, sup_err) = finish(system.supervisor.take().unwrap(), Duration::from_secs(30));
    let agents = system
        .agents
        .iter_mut()
        .map(|(_, p)| finish(p.take().unwrap(), Duration::from_secs(30)).0)
        .collect();
    eprintln!("plant: {plant_err}\nsupervisor: {sup_err}");
    let trace = read_trace(spec.trace_csv.as_ref().unwrap()).unwrap();
    (trace, plant, sup, agents)
}

/// Transparency: the scripted user holds the arm at a pose through a compliant grip and
/// pushes it slowly about it; with the transparent exercise the exoskeleton carries the
/// arm's weight (`tau_s^D = tau_g(q)`), so the torque the user exerts on each joint,
/// the plant's true `tau_l`, stays near zero while gravity torques are tens of Nm.
#[test]
fn transparent_arm_is_weightless_under_a_pushing_user() {
    let mut spec = SystemSpec::new("arm-hold", Pacing::Lockstep, 6.0);
    spec.trace_csv = Some(temp_csv("hold"));
    let (trace, plant, sup, agents) = run_to_end(&spec);
    let run: RunSummary = typed("the plant's summary", &plant);
    assert_eq!(run.ticks, spec.ticks(), "{plant}");
    let status = typed::<SupervisorSummary>("the supervisor's summary", &sup).status;
    assert_eq!(status.mode, SupervisorMode::Running, "{sup}");
    for agent in &agents {
        assert_eq!(
            agent_summary(agent).core.faults_latched,
            Faults::NONE,
            "{agent}"
        );
    }
    // After the supervisor's 1 s start-up ramp and the user's ramp-in.
    let from_tick = 2000;
    let mut report = Vec::new();
    for (joint, rows) in by_joint(&trace) {
        let t = Transparency::of(&rows, from_tick).unwrap();
        report.push(format!("{joint}: {t}"));
        t.assert_transparent(&joint);
    }
    eprintln!("{}", report.join("\n"));
    std::fs::remove_dir_all(spec.trace_csv.unwrap().parent().unwrap()).ok();
}

/// The left arm: one configuration switch (`[exoskeleton] side = "left"`) mirrors the
/// plant's arm and the supervisor's model together; the same joint-space exercise then
/// behaves as on the right arm (gravity is mirror-symmetric, so the joint torques at the
/// same anatomical pose are equal), and the user still carries nothing.
#[test]
fn left_arm_is_as_transparent_as_the_right() {
    let csv = temp_csv("left");
    let config = csv.with_file_name("left.toml");
    let text =
        protocol::config::EMBEDDED_CONFIG_TOML.replace(r#"side = "right""#, r#"side = "left""#);
    assert!(text.contains(r#"side = "left""#));
    std::fs::write(&config, text).unwrap();
    let mut spec = SystemSpec::new("arm-hold", Pacing::Lockstep, 6.0);
    spec.trace_csv = Some(csv);
    spec.config = Some(config);
    let (trace, plant, sup, agents) = run_to_end(&spec);
    let run: RunSummary = typed("the plant's summary", &plant);
    assert_eq!(run.ticks, spec.ticks(), "{plant}");
    let status = typed::<SupervisorSummary>("the supervisor's summary", &sup).status;
    assert_eq!(status.mode, SupervisorMode::Running, "{sup}");
    for agent in &agents {
        assert_eq!(
            agent_summary(agent).core.faults_latched,
            Faults::NONE,
            "{agent}"
        );
    }
    let arm = arm_model::ArmModel::embedded(arm_model::Side::Left).unwrap();
    let right = arm_model::ArmModel::embedded_right_arm().unwrap();
    for (joint, rows) in by_joint(&trace) {
        let t = Transparency::of(&rows, 2000).unwrap();
        eprintln!("left {joint}: {t}");
        t.assert_transparent(&joint);
    }
    // The plant really is the mirrored arm: the same joint angles put the handle on the
    // other side of the sagittal plane.
    let q = sim_plant::scenario::ARM_START_POSE_RAD;
    let yl = arm.frame_pose(&q, "handle").unwrap().translation.y;
    let yr = right.frame_pose(&q, "handle").unwrap().translation.y;
    assert!((yl + yr).abs() < 1e-12 && yl.abs() > 0.01, "{yl} {yr}");
    std::fs::remove_dir_all(spec.trace_csv.unwrap().parent().unwrap()).ok();
}

/// The patient's force, estimated: the scripted patient pushes the handle with a known
/// force (sim-plant `arm-force`, 20.8 N from 4 s) while a handle spring holds the arm;
/// the supervisor's estimate from the agents' `tau_lg^` minus modelled gravity, through
/// the handle Jacobian, matches the applied force.
///
/// The bound: at rest the friction model and the plant's friction are both zero, so
/// what is left is (a) sensor noise through the Kalman filter, measured here as the
/// spread of the (0.1 s filtered) estimates, of which the mean's 3-sigma counts with
/// one independent sample per two filter time constants, and (b) model error:
/// the supervisor takes the passive wrist J5 at 0 rad, but the push turns it against the
/// patient's 20 Nm/rad wrist hold, which moves the handle's lever arms by about 2% of
/// their length (0.5 N at 20.8 N). Together: 3 sigma/sqrt(n) + 0.05 |F| + 0.2 N.
#[test]
fn patient_force_at_the_handle_is_estimated_from_the_joint_torques() {
    let mut spec = SystemSpec::new("arm-force", Pacing::Lockstep, 9.0);
    spec.trace_csv = Some(temp_csv("force"));
    spec.supervisor_args = vec![
        "--start-exercise".into(),
        serde_json::to_string(&ExerciseSpec::Point {
            point: ContactPoint::Handle,
            direction: Direction::Assist,
            stiffness_n_per_m: 800.0,
            damping_ns_per_m: 60.0,
            reference: HandleReference {
                axis: [0.0, 0.0, 1.0],
                amplitude_m: 0.0,
                frequency_hz: 0.0,
            },
        })
        .unwrap(),
    ];
    let mut system = System::start(&spec);
    let watch = StatusWatch::open(&system).unwrap();
    let mut samples: Vec<[f64; 3]> = Vec::new();
    let mut last_t = 0.0;
    while last_t < spec.duration_s - 0.3 {
        let Some(status) = watch.wait_for(Duration::from_secs(120), |s| s.time_s > last_t + 0.02)
        else {
            break;
        };
        last_t = status.time_s;
        if last_t >= 6.5
            && let Some(force_n) = status.patient_force.and_then(|f| f.force_n)
        {
            samples.push(force_n);
        }
    }
    watch.close();
    let (plant, _) = finish(system.plant.take().unwrap(), Duration::from_secs(240));
    let (sup, sup_err) = finish(system.supervisor.take().unwrap(), Duration::from_secs(30));
    for (_, p) in system.agents.iter_mut() {
        finish(p.take().unwrap(), Duration::from_secs(30));
    }
    let run: RunSummary = typed("the plant's summary", &plant);
    assert_eq!(run.ticks, spec.ticks(), "{plant}");
    let status = typed::<SupervisorSummary>("the supervisor's summary", &sup).status;
    assert_eq!(status.mode, SupervisorMode::Running, "{sup}\n{sup_err}");
    assert!(samples.len() >= 5, "only {} force samples", samples.len());
    let n = samples.len() as f64;
    let span_s = last_t - 6.5;
    let n_eff = n
        .min(span_s / (2.0 * supervisor::machine::FORCE_FILTER_S))
        .max(1.0);
    let applied = sim_plant::scenario::ARM_FORCE_N;
    let magnitude = applied.iter().map(|v| v * v).sum::<f64>().sqrt();
    let mut report = Vec::new();
    for k in 0..3 {
        let mean = samples.iter().map(|s| s[k]).sum::<f64>() / n;
        let var = samples.iter().map(|s| (s[k] - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
        let bound = 3.0 * var.sqrt() / n_eff.sqrt() + 0.05 * magnitude + 0.2;
        report.push(format!(
            "axis {k}: applied {:+.2} N, estimated {mean:+.2} N (sd {:.2} N over {n} samples), error {:+.2} N, bound {bound:.2} N",
            applied[k],
            var.sqrt(),
            mean - applied[k]
        ));
        assert!((mean - applied[k]).abs() <= bound, "{}", report.join("\n"));
    }
    eprintln!("{}", report.join("\n"));
    std::fs::remove_dir_all(spec.trace_csv.unwrap().parent().unwrap()).ok();
}

/// A range-of-motion wall: the user pushes the elbow (J4) past the wall at 2.15 rad
/// (`angle_max_rad` 2.25 minus `wall_margin_rad` 0.1); the configured wall stops it
/// short of the angle limit, near where the user's grip (300 Nm/rad toward 2.4 rad)
/// and the wall balance.
#[test]
fn elbow_stops_at_its_wall() {
    let mut spec = SystemSpec::new("arm-wall", Pacing::Lockstep, 8.0);
    spec.trace_csv = Some(temp_csv("wall"));
    let (trace, plant, sup, _) = run_to_end(&spec);
    let run: RunSummary = typed("the plant's summary", &plant);
    assert_eq!(run.ticks, spec.ticks(), "{plant}");
    let status = typed::<SupervisorSummary>("the supervisor's summary", &sup).status;
    assert_eq!(status.mode, SupervisorMode::Running, "{sup}");
    let j4 = &by_joint(&trace)["J4"];
    let max_angle = j4.iter().map(|r| r.theta_l_rad).fold(f64::MIN, f64::max);
    let last = j4.last().unwrap();
    let config = protocol::SystemConfig::embedded().unwrap();
    let envelope = config.joints["J4"].envelope.unwrap();
    let wall = envelope.angle_max_rad - envelope.wall_margin_rad;
    // The scenario's user: a 300 Nm/rad grip toward 2.4 rad (sim-plant arm-wall).
    let (k_user, target) = (
        sim_plant::scenario::ARM_GRIP_STIFFNESS_NM_PER_RAD,
        sim_plant::scenario::ARM_WALL_TARGET_RAD,
    );
    let k_wall = envelope.wall_stiffness_nm_per_rad;
    let balance = wall + k_user * (target - wall) / (k_user + k_wall);
    eprintln!(
        "J4: max {max_angle:.4} rad, final {:.4} rad, static balance {balance:.4} rad, user torque {:.2} Nm",
        last.theta_l_rad, last.tau_l_nm
    );
    assert!(
        max_angle < envelope.angle_max_rad,
        "J4 passed its angle limit: {max_angle}"
    );
    assert!(
        max_angle > wall,
        "the user never reached the wall: {max_angle}"
    );
    assert!(
        (last.theta_l_rad - balance).abs() < 0.03,
        "J4 settles at {} rad, the wall and the user balance at {balance}",
        last.theta_l_rad
    );
    // The user is pushing hard against it (without the wall J4 would go to 2.4 rad).
    assert!(last.tau_l_nm > 40.0, "user torque {}", last.tau_l_nm);
    std::fs::remove_dir_all(spec.trace_csv.unwrap().parent().unwrap()).ok();
}

/// Killing one agent: the supervisor sees its liveliness token go and puts the other
/// three joints into the protective stop; counted in plant ticks, within the configured
/// detection time (`liveness_timeout_periods` = 10 supervisor periods = 40 ticks).
/// An agent killed in lockstep: the supervisor stops the others, and the drive's
/// watchdog zeroes the dead joint's torque.
#[test]
fn killing_an_agent_stops_the_other_joints() {
    kill_j3(Pacing::Lockstep, 5.0);
}

/// The same in real time: the plant steps on its clock, and the dead joint's drive still
/// zeroes its torque within the watchdog's ticks.
#[test]
fn killing_an_agent_in_real_time_zeroes_its_joint_within_the_watchdog() {
    kill_j3(Pacing::RealTime, 4.0);
}

fn kill_j3(pacing: Pacing, duration_s: f64) {
    let mut spec = SystemSpec::new("arm-hold", pacing, duration_s);
    spec.trace_csv = Some(temp_csv(&format!("kill-{pacing}")));
    let mut system = System::start(&spec);
    // The agents' state reports: when each survivor's protective stop reached it.
    let probe = Probe::open(&system).unwrap();
    // Let it run past the start-up ramp, well before the end.
    let watch = StatusWatch::open(&system).unwrap();
    let status = watch
        .wait_for(Duration::from_secs(120), |s| s.time_s > 1.5)
        .expect("the system never got going");
    // In real time on a loaded machine the arm may already have stopped on a timing
    // fault (J3 then possibly torque-off, with nothing for its drive to zero): the
    // operator's reset brings it back first. It may stop again before the kill; J3's
    // agent then still commands its stop's torque, which its drive must zero.
    // The plant tick from which the arm ran into the kill: a stop before a reset is not
    // the one this test judges (the supervisor's detections and the agents' reports
    // keep it).
    let mut running_from_tick = 0;
    if pacing == Pacing::Lockstep {
        assert_eq!(status.mode, SupervisorMode::Running, "{status:?}");
    } else if status.mode != SupervisorMode::Running {
        eprintln!("stopped before the kill ({:?}): reset", status.causes);
        let running = reset_until_running(&system, &watch, "before the kill");
        running_from_tick = (running.time_s * 1000.0).floor() as u64;
    }
    watch.close();
    let j3 = system.agents.iter_mut().find(|(j, _)| j == "J3").unwrap();
    j3.1.as_mut().unwrap().kill();

    let (plant, _) = finish(system.plant.take().unwrap(), Duration::from_secs(240));
    let (sup, sup_err) = finish(system.supervisor.take().unwrap(), Duration::from_secs(30));
    let run: RunSummary = typed("the plant's summary", &plant);
    assert_eq!(run.ticks, spec.ticks(), "{plant}");
    let status = typed::<SupervisorSummary>("the supervisor's summary", &sup).status;
    assert_eq!(
        status.mode,
        SupervisorMode::ProtectiveStop,
        "{sup}\n{sup_err}"
    );
    // The stop starts at the first detection; in real time on a busy machine that may
    // be a timing fault of a survivor, so there J3's loss need only be among them.
    let first = status
        .detections
        .iter()
        .find(|d| d.tick >= running_from_tick)
        .unwrap_or_else(|| panic!("no detection from tick {running_from_tick}: {sup}"));
    let detection = status
        .detections
        .iter()
        .find(
            |d| d.tick >= running_from_tick && matches!(&d.cause, StopCause::JointLost { joint, .. } if joint.to_string() == "J3"),
        )
        .unwrap_or_else(|| panic!("J3's loss not detected: {sup}"));
    if pacing == Pacing::Lockstep {
        assert_eq!(
            first, detection,
            "the first detection is not J3 lost: {sup}"
        );
    }
    let stopped = first.tick;
    let trace = read_trace(spec.trace_csv.as_ref().unwrap()).unwrap();
    let joints = by_joint(&trace);
    // The last tick J3 answered; its drive holds that command for less than the
    // watchdog's ticks, then zero to the end of the run.
    let detected = detection.tick;
    let watchdog = sim_plant::DRIVE_WATCHDOG_TICKS;
    let last_answer = check_drive_watchdog(&joints["J3"], u64::MAX, u64::MAX, watchdog)
        .unwrap_or_else(|e| panic!("J3's drive ({pacing}): {e}"));
    let j3_report = run.joints.iter().find(|j| j.joint == "J3").unwrap();
    assert!(j3_report.watchdog_tripped, "{plant}");
    // In real time a stall of the loaded machine may trip J3's drive before the kill too.
    let trips = j3_report.counters.watchdog_trips;
    match pacing {
        Pacing::Lockstep => assert_eq!(trips, 1, "{plant}"),
        Pacing::RealTime => assert!(trips >= 1, "{plant}"),
    }
    eprintln!(
        "J3 last answered tick {last_answer}, torque zero from tick {}, stop sent at tick \
         {detected} ({} ticks), silence {:?} ms",
        last_answer + watchdog,
        detected.saturating_sub(last_answer),
        detection.silence_ms
    );
    if pacing == Pacing::Lockstep {
        // In real time the plant runs on while the token's going takes zenoh's time.
        assert!(
            detected <= last_answer + 40,
            "detected at tick {detected}, J3's last answer at {last_answer}"
        );
    }
    let events = probe.events();
    probe.close();
    for (name, p) in system.agents.iter_mut().filter(|(j, _)| j != "J3") {
        let (summary, _) = finish(p.take().unwrap(), Duration::from_secs(30));
        let counts = agent_summary(&summary).core.faults;
        assert!(
            counts.get("ProtectiveStop").copied().unwrap_or(0) >= 1,
            "{name}: {summary}"
        );
        // Gravity held, then the torque off: the agent's own 2 s timer, from when the stop
        // reached it (on a loaded machine well after the supervisor sent it at
        // `stopped`): its first state report with the stop latched, at most
        // `state_every` samples after.
        let joint: protocol::JointId = name.parse().unwrap();
        let stop_seen = rehabexos_tests::faults::states(&events, joint)
            .into_iter()
            .find(|(_, s)| {
                s.sensor_tick >= running_from_tick
                    && s.faults_latched.contains(Faults::PROTECTIVE_STOP)
            })
            .map(|(_, s)| s.sensor_tick)
            .unwrap_or_else(|| panic!("{name} never reported its protective stop"));
        let rows = &joints[name.as_str()];
        let off_from = stop_seen.max(stopped) + 2000 + 2 * u64::from(spec.state_every) + 10;
        for r in rows.iter().filter(|r| r.tick > off_from) {
            assert_eq!(r.tau_m_cmd_nm, 0.0, "{name} tick {}", r.tick);
        }
        // In real time a survivor's drive may rightly trip on a stall of the machine.
        let report = run.joints.iter().find(|j| &j.joint == name).unwrap();
        if pacing == Pacing::Lockstep {
            assert_eq!(report.counters.watchdog_trips, 0, "{name}: {plant}");
        }
    }
    std::fs::remove_dir_all(spec.trace_csv.unwrap().parent().unwrap()).ok();
}

/// The operator's e-stop reaches every joint within one supervisor period (4 ticks, plus
/// one for the command to overtake the next sample), and a reset brings the supervisor
/// back to running only once every agent is clear.
#[test]
fn estop_switches_every_joint_off_and_reset_needs_the_operator() {
    // Long enough for three operator commands (each a process that opens a Zenoh
    // session) and the reset while the lockstep plant races on.
    let mut spec = SystemSpec::new("arm-hold", Pacing::Lockstep, 12.0);
    spec.trace_csv = Some(temp_csv("estop"));
    let mut system = System::start(&spec);
    let watch = StatusWatch::open(&system).unwrap();
    watch
        .wait_for(Duration::from_secs(120), |s| s.time_s > 1.5)
        .expect("the system never got going");
    let (ok, out, err) = system.operator(&["estop"]);
    assert!(ok, "{out} {err}");
    assert!(out.contains("e-stop"), "{out}");
    // Exercises are refused while stopped, with the reason.
    let (ok, _, err) = system.operator(&["exercise", "transparent"]);
    assert!(!ok && err.contains("e-stop"), "{err}");
    std::thread::sleep(Duration::from_millis(300));
    let (ok, out, err) = system.operator(&["reset"]);
    assert!(ok, "{out} {err}");
    let running_again = watch
        .wait_for(Duration::from_secs(60), |s| {
            s.mode == SupervisorMode::Running || s.time_s > spec.duration_s - 0.2
        })
        .is_some_and(|s| s.mode == SupervisorMode::Running);
    watch.close();
    let (plant, plant_err) = finish(system.plant.take().unwrap(), Duration::from_secs(240));
    let (sup, _) = finish(system.supervisor.take().unwrap(), Duration::from_secs(30));
    let run: RunSummary = typed("the plant's summary", &plant);
    assert_eq!(run.ticks, spec.ticks(), "{plant}");
    // The supervisor's e-stop travels on <prefix>/supervisor/command, which the plant's
    // <prefix>/*/command subscription also matches: it must not count as bad input.
    assert!(
        !plant_err.contains("SupervisorCommand"),
        "the plant took the e-stop for a motor command: {plant_err}"
    );
    assert!(
        running_again,
        "the reset did not bring the system back: {sup}"
    );
    let status = typed::<SupervisorSummary>("the supervisor's summary", &sup).status;
    let estop = status
        .detections
        .iter()
        .find(|d| d.cause == StopCause::EStop)
        .unwrap();
    let at = estop.tick;
    let trace = read_trace(spec.trace_csv.as_ref().unwrap()).unwrap();
    for (joint, rows) in by_joint(&trace) {
        // From one supervisor period (plus one tick) after the e-stop left, zero torque
        // until the reset.
        let first_zero = rows
            .iter()
            .find(|r| r.tick > at && r.tau_m_cmd_nm == 0.0)
            .map(|r| r.tick)
            .unwrap();
        eprintln!("{joint}: e-stop sent at tick {at}, torque zero from tick {first_zero}");
        assert!(
            first_zero <= at + u64::from(spec.state_every) + 1,
            "{joint}: zero from tick {first_zero}, e-stop at {at}"
        );
    }
    for (_, p) in system.agents.iter_mut() {
        let (summary, _) = finish(p.take().unwrap(), Duration::from_secs(30));
        assert!(
            agent_summary(&summary)
                .core
                .faults
                .get("EStop")
                .copied()
                .unwrap_or(0)
                >= 1,
            "{summary}"
        );
    }
    std::fs::remove_dir_all(spec.trace_csv.unwrap().parent().unwrap()).ok();
}

/// The same system in real time at 1 kHz, as a user runs it. Only what a loaded two-core
/// machine can honestly hold is asserted (no deadlines: those are benchmarks): every
/// process comes up, the supervisor runs the arm, and the plant runs its planned ticks.
/// A machine busy with other tests can starve a process past a deadline (a state report
/// 40 ms late, a sensor sample 20 ms late); then the supervisor must have stopped the arm
/// for exactly such a timing cause, never for anything else, and the test says so.
#[test]
fn realtime_system_runs_and_stops_only_for_timing() {
    let spec = SystemSpec::new("arm-hold", Pacing::RealTime, 5.0);
    let mut system = System::start(&spec);
    // One subscriber in this process: starting an operator CLI every poll would load the
    // machine the test is about.
    let watch = StatusWatch::open(&system).unwrap();
    let seen = watch.wait_for(Duration::from_secs(60), |s| s.time_s > 3.0);
    watch.close();
    let status = seen.expect("the real-time system never reached 3 s of plant time");
    let causes = &status.causes;
    if causes.is_empty() {
        assert_eq!(status.mode, SupervisorMode::Running, "{status:?}");
    } else {
        eprintln!(
            "the loaded machine missed a deadline; the supervisor stopped the arm: {causes:?}"
        );
        assert_eq!(status.mode, SupervisorMode::ProtectiveStop, "{status:?}");
        for cause in causes {
            let timing = cause.contains("(no state report)")
                || cause.contains("StaleSensor")
                || cause.contains("StaleSetpoint");
            assert!(timing, "a stop for something other than timing: {cause}");
        }
    }
    for (joint, j) in &status.joints {
        eprintln!(
            "{joint}: error {:?} Nm, jitter p99 {:?} us, late {:?}, missed {:?}",
            j.error_nm, j.jitter_p99_us, j.late, j.missed
        );
    }
    let (plant, _) = finish(system.plant.take().unwrap(), Duration::from_secs(60));
    let run: RunSummary = typed("the plant's summary", &plant);
    assert_eq!(run.ticks, spec.ticks(), "{plant}");
    eprintln!("plant loop latency: {:?}", run.loop_latency_us);
}

/// An operator switches the running system from transparent to a joint-space assist
/// exercise on J2: the switch is bumpless (the sensor torque never jumps), and once the
/// crossfade is done the exoskeleton pulls J2 along its moving reference while the
/// scripted user holds the pose, so the user's torque on J2 grows toward the spring's
/// `stiffness x amplitude`.
#[test]
fn exercise_switch_is_bumpless_and_acts() {
    let mut spec = SystemSpec::new("arm-hold", Pacing::Lockstep, 10.0);
    spec.trace_csv = Some(temp_csv("exercise"));
    let mut system = System::start(&spec);
    let watch = StatusWatch::open(&system).unwrap();
    let switched_at = watch
        .wait_for(Duration::from_secs(120), |s| s.time_s > 2.0 && !s.ramping)
        .map(|s| s.time_s)
        .expect("the system never got going");
    watch.close();
    let (ok, out, err) = system.operator(&[
        "exercise",
        "joint-assist",
        "--stiffness",
        "50",
        "--damping",
        "2",
        "--joint",
        "J2",
        "--amplitude",
        "0.2",
        "--frequency",
        "0.25",
    ]);
    assert!(ok, "{out} {err}");
    assert!(out.contains("joint-assist"), "{out}");
    // Out of the configured limits: refused with the field and the limit named.
    let (ok, _, err) = system.operator(&["exercise", "joint-assist", "--stiffness", "5000"]);
    assert!(!ok, "a 5000 Nm/rad spring was accepted");
    assert!(
        err.contains("stiffness_nm_per_rad") && err.contains("200"),
        "{err}"
    );

    let (plant, _) = finish(system.plant.take().unwrap(), Duration::from_secs(240));
    let (sup, _) = finish(system.supervisor.take().unwrap(), Duration::from_secs(30));
    let run: RunSummary = typed("the plant's summary", &plant);
    assert_eq!(run.ticks, spec.ticks(), "{plant}");
    let status = typed::<SupervisorSummary>("the supervisor's summary", &sup).status;
    assert_eq!(status.mode, SupervisorMode::Running, "{sup}");
    assert_eq!(status.exercise.as_deref(), Some("joint-assist"), "{sup}");
    assert_eq!(status.counters.exercise_changes, 1, "{sup}");
    let trace = read_trace(spec.trace_csv.as_ref().unwrap()).unwrap();
    let joints = by_joint(&trace);
    let from = (switched_at * 1000.0) as u64;
    for (joint, rows) in &joints {
        let largest_step = rows
            .windows(2)
            .filter(|w| w[0].tick >= from.saturating_sub(500))
            .map(|w| (w[1].tau_s_true_nm - w[0].tau_s_true_nm).abs())
            .fold(0.0, f64::max);
        eprintln!("{joint}: largest tau_s change per tick after the switch {largest_step:.3} Nm");
        // 50 Nm/rad x 0.2 rad x 2 pi 0.25 Hz = 15.7 Nm/s plus the crossfade: far under
        // 0.5 Nm per 1 ms tick. A jump would be the whole 10 Nm.
        assert!(
            largest_step < 0.5,
            "{joint}: tau_s stepped {largest_step} Nm"
        );
    }
    // From 3 s after the status that preceded the request (the request itself is a
    // process starting, and the crossfade lasts 1 s), two springs act on each joint: the user's grip (300 Nm/rad
    // toward the user's moving reference) and the exercise's (50 Nm/rad toward the pose
    // at the switch, J2's moving 0.2 rad). The user then carries
    // k_u k_e / (k_u + k_e) = 42.9 Nm/rad times the distance between the references:
    // at most (the user's offset at the switch + the user's amplitude + the exercise's).
    let (k_user, k_ex) = (sim_plant::scenario::ARM_GRIP_STIFFNESS_NM_PER_RAD, 50.0);
    let series = k_user * k_ex / (k_user + k_ex);
    for (i, joint) in ["J1", "J2", "J3", "J4"].iter().enumerate() {
        let user_amplitude = sim_plant::scenario::ARM_HOLD_PUSHES[i].0;
        let exercise_amplitude = if *joint == "J2" { 0.2 } else { 0.0 };
        let bound = series * (2.0 * user_amplitude + exercise_amplitude);
        let peak = joints[*joint]
            .iter()
            .filter(|r| r.tick > from + 3000)
            .map(|r| r.tau_l_nm.abs())
            .fold(0.0, f64::max);
        eprintln!("{joint}: user torque up to {peak:.2} Nm (two-spring bound {bound:.2} Nm)");
        // 1 Nm for what the static bound leaves out (inertia, dampers, torque loop).
        assert!(
            peak < bound + 1.0,
            "{joint}: {peak} Nm over the bound {bound}"
        );
        if *joint == "J2" {
            // Transparent, it was under 1 Nm: the exercise is acting.
            assert!(
                peak > 0.3 * bound,
                "J2: the exercise does not act ({peak} Nm)"
            );
        }
    }
    for (_, p) in system.agents.iter_mut() {
        let (summary, _) = finish(p.take().unwrap(), Duration::from_secs(30));
        assert_eq!(
            agent_summary(&summary).core.faults_latched,
            Faults::NONE,
            "{summary}"
        );
    }
    std::fs::remove_dir_all(spec.trace_csv.unwrap().parent().unwrap()).ok();
}
