//! Fault injection on the supervised arm: each kind of process killed with SIGKILL at a
//! random point and restarted. What every survivor must do, and is checked:
//!
//! - **an agent killed**: the supervisor sees its liveliness token go and stops every
//!   joint (within `liveness_timeout_periods`); the other agents hold gravity, ramp the
//!   interaction to zero and switch their torque off 2 s later. The restarted agent joins
//!   and is kept idle, torque off (the supervisor sends no setpoint to it and tells it of
//!   the stop) until the operator's reset, which brings the whole arm back.
//! - **the supervisor killed** (lockstep: the plant stops waiting for its ticks when its
//!   token goes): every agent's setpoint goes stale after `setpoint_timeout_periods` and
//!   it enters its own protective stop. The restarted supervisor finds the agents latched
//!   and stays in its protective stop; a reset brings the arm back.
//! - **the plant killed** (real time: a restarted plant counts its ticks from 0, which a
//!   lockstep supervisor would wait for for ever): the supervisor sees the plant's token
//!   go and stops the arm; every agent's sensor goes stale after
//!   `sensor_timeout_periods` and it switches its torque off. The restarted plant's
//!   samples are accepted but nothing moves (every agent latched `StaleSensor`) until the
//!   reset, which brings the arm back. This run is in real time, and its processes run
//!   under SCHED_FIFO where the machine permits it, as a deployment runs them.
//!
//! In every run the motor torque stays within its limits over the whole trace (and the
//! rate limit, except the immediate switch to zero). Kill points come from a seeded
//! generator; the seed is printed (`REHABEXOS_FAULT_SEED=N` repeats a run). Detection
//! times are printed in ticks (lockstep) or milliseconds (real time, measured by a probe
//! in this process from the kill to the first message that shows the detection).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;
use std::time::{Duration, Instant};

use protocol::Pacing;
use protocol::status::plant::RunSummary;
use protocol::status::supervisor::{StopCause, SupervisorMode, SupervisorSummary};
use protocol::{Command, Faults, JointId, SystemConfig};
use rehabexos_tests::faults::{
    MotorLimits, Probe, SeededRng, check_command_steps, check_commands, check_drive_watchdog,
    check_motor_limits, motor_commands, ms_between, states, supervisor_commands,
};
use rehabexos_tests::procs::Proc;
use rehabexos_tests::system::{
    PlantRow, StatusWatch, System, SystemSpec, agent_command, by_joint, finish, plant_command,
    read_trace, supervisor_command, typed,
};

/// The real-time priority of the real-time kill test's processes, where SCHED_FIFO is
/// permitted.
const RT_PRIORITY: u8 = 5;

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rehabexos-faults-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn joint(name: &str) -> JointId {
    name.parse().unwrap()
}

/// The seed of this test, printed so a failure can be repeated.
fn rng(test: &str) -> SeededRng {
    let seed = SeededRng::seed_from_env();
    eprintln!("{test}: seed {seed} (repeat with REHABEXOS_FAULT_SEED={seed})");
    SeededRng::new(seed)
}

/// Every joint's motor torque within its limits over the whole trace.
fn assert_limits(trace: &[PlantRow], period_s: f64) {
    let config = SystemConfig::embedded().unwrap();
    for (j, rows) in by_joint(trace) {
        let limits = MotorLimits::of(&config, &j, period_s).unwrap();
        let breaches = check_motor_limits(&rows, limits, 1e-6);
        let peak = rows
            .iter()
            .map(|r| r.tau_m_cmd_nm.abs())
            .fold(0.0, f64::max);
        eprintln!(
            "{j}: peak |tau_m| {peak:.1} Nm over {} ticks (limit {} Nm, {} Nm per tick)",
            rows.len(),
            limits.torque_max_nm,
            limits.step_max_nm
        );
        assert!(breaches.is_empty(), "{j}: {breaches:?}");
    }
}

/// `joint-agent run`'s default `--setpoint-timeout-periods` (the systems here use it).
const SETPOINT_TIMEOUT_PERIODS: u64 = 20;
/// `joint-agent run`'s default `--sensor-timeout-periods`, at 1 kHz in ms.
const SENSOR_TIMEOUT_MS: f64 = 20.0;

/// The supervisor's period in plant ticks and its liveness deadline in ticks.
fn liveness_ticks(spec: &SystemSpec) -> u64 {
    let config = SystemConfig::embedded().unwrap();
    let sup = config.supervisor.unwrap();
    u64::from(sup.liveness_timeout_periods) * u64::from(spec.state_every)
}

/// An agent killed at a random tick and restarted: the others stop within the liveness
/// deadline; the restarted agent stays idle with its torque off until the operator's
/// reset; the reset brings every joint back; limits hold throughout.
#[test]
fn an_agent_killed_and_restarted_stays_stopped_until_reset() {
    let mut rng = rng("agent kill");
    let dir = temp_dir("agent");
    let mut spec = SystemSpec::new("arm-hold", Pacing::Lockstep, 20.0);
    spec.trace_csv = Some(dir.join("plant.csv"));
    let victim = spec.joints[rng.index(spec.joints.len())].clone();
    let kill_at_s = rng.uniform(1.5, 3.0);
    eprintln!("killing {victim}'s agent at about {kill_at_s:.3} s of plant time");
    let mut system = System::start(&spec);
    let probe = Probe::open(&system).unwrap();
    let watch = StatusWatch::open(&system).unwrap();
    let status = watch
        .wait_for(Duration::from_secs(120), |s| s.time_s > kill_at_s)
        .expect("the system never got going");
    assert_eq!(status.mode, SupervisorMode::Running, "{status:?}");
    let slot = system
        .agents
        .iter_mut()
        .find(|(j, _)| *j == victim)
        .unwrap();
    // Stamped before the kill: `kill` also reaps the process, which can take longer than
    // the supervisor takes to see its token go and send the stop (2-5 ms).
    let killed = Instant::now();
    slot.1.as_mut().unwrap().kill();

    // The supervisor stops everything.
    let stopped = watch
        .wait_for(Duration::from_secs(60), |s| {
            s.mode == SupervisorMode::ProtectiveStop
        })
        .expect("no protective stop after the kill");
    eprintln!("supervisor: {:?}", stopped.causes);
    // Restart the agent once the stop is in force (its token gone and back).
    std::thread::sleep(Duration::from_millis(300));
    let restarted_at = Instant::now();
    let restart = agent_command(&spec, &system.placement, &victim);
    slot_restart(&mut system, &victim, restart);
    // Let it join and run stopped for a while: nothing may restart it.
    let v = joint(&victim);
    probe
        .wait_for(Duration::from_secs(60), |e| {
            e.at > restarted_at
                && matches!(e.seen, rehabexos_tests::faults::Seen::State(s) if s.joint == v)
        })
        .expect("the restarted agent never reported");
    // Past the survivors' torque-off timer (2 s of plant time after the stop), so the
    // whole protective stop is seen before the reset.
    let stop_s = stopped.time_s;
    let before_reset = watch
        .wait_for(Duration::from_secs(60), |s| s.time_s > stop_s + 2.5)
        .expect("the plant did not run on after the stop");
    assert_eq!(
        before_reset.mode,
        SupervisorMode::ProtectiveStop,
        "the arm left its stop without a reset: {before_reset:?}"
    );
    let reset_sent = Instant::now();
    let (ok, out, err) = system.operator(&["reset"]);
    assert!(ok, "reset refused: {out} {err}");
    let running = watch.wait_for(Duration::from_secs(60), |s| {
        s.mode == SupervisorMode::Running
    });
    let last = watch.wait_for(Duration::from_secs(5), |_| true);
    watch.close();
    let (plant, plant_err) = finish(system.plant.take().unwrap(), Duration::from_secs(240));
    let (sup, sup_err) = finish(system.supervisor.take().unwrap(), Duration::from_secs(30));
    assert!(
        running.is_some(),
        "the reset did not bring the arm back: {last:?}\nplant: {plant}\n{plant_err}\nsupervisor: {sup}\n{sup_err}"
    );
    let events = probe.events();
    probe.close();
    let run: RunSummary = typed("the plant's summary", &plant);
    assert_eq!(run.ticks, spec.ticks(), "{plant}\n{plant_err}");
    let status = typed::<SupervisorSummary>("the supervisor's summary", &sup).status;
    assert_eq!(status.mode, SupervisorMode::Running, "{sup}\n{sup_err}");
    let (detection, lost) = status
        .detections
        .iter()
        .find_map(|d| match &d.cause {
            StopCause::JointLost { joint, .. } => Some((d, joint)),
            _ => None,
        })
        .unwrap_or_else(|| panic!("no joint-lost detection: {sup}"));
    assert_eq!(lost.to_string(), victim, "{sup}");
    let detected = detection.tick;

    let trace = read_trace(spec.trace_csv.as_ref().unwrap()).unwrap();
    let joints = by_joint(&trace);
    // The victim's last answer before the kill (the last torque on before the reset:
    // the restarted agent sends zeros until then): its drive holds it for less than the
    // watchdog's ticks, then zero until the reset.
    let victim_rows = &joints[victim.as_str()];
    // The supervisor's plant time before the reset was sent: the reset's tick is later.
    let reset_tick = (before_reset.time_s / 1e-3).floor() as u64;
    let watchdog = sim_plant::DRIVE_WATCHDOG_TICKS;
    let last_answer = check_drive_watchdog(victim_rows, reset_tick, reset_tick, watchdog)
        .unwrap_or_else(|e| panic!("{victim}'s drive: {e}"));
    let deadline = liveness_ticks(&spec);
    eprintln!(
        "DETECTION agent {victim} killed: last answer at tick {last_answer}, stop sent at tick \
         {detected}: {} ticks (deadline {deadline}); silence {:?} ms",
        detected.saturating_sub(last_answer),
        detection.silence_ms
    );
    assert!(detected <= last_answer + deadline, "{sup}");

    // The restarted agent: every state before the reset shows it idle, torque off.
    let reports = states(&events, v);
    let restarted: Vec<_> = reports
        .iter()
        .filter(|(at, _)| *at > restarted_at && *at < reset_sent)
        .collect();
    assert!(!restarted.is_empty(), "no state from the restarted agent");
    for (_, s) in &restarted {
        assert_eq!(
            s.tau_m_nm, 0.0,
            "the restarted {victim} applied torque before the reset: {s:?}"
        );
    }
    // The survivors: in their stop from the detection, torque off 2 s (of plant time)
    // later and until the reset.
    let stop_cmd = supervisor_commands(&events)
        .into_iter()
        .find(|(at, c)| *at > killed && c.command == Command::ProtectiveStop && c.joint.is_none())
        .expect("the probe saw no protective stop");
    eprintln!(
        "the probe saw the protective stop {:.1} ms after the kill (wall clock, lockstep)",
        ms_between(killed, stop_cmd.0)
    );
    let off_from = detected + 2000 + 2 * u64::from(spec.state_every) + 10;
    for j in spec.joints.iter().filter(|j| **j != victim) {
        let jid = joint(j);
        let survivor = states(&events, jid);
        let off: Vec<_> = survivor
            .iter()
            .filter(|(at, s)| s.sensor_tick > off_from && *at < reset_sent)
            .collect();
        for (_, s) in &off {
            assert_eq!(s.tau_m_nm, 0.0, "{j} not off before the reset: {s:?}");
            // In its stop: the supervisor's, or its own for a setpoint gone stale (seen
            // once here when the supervisor's setpoints fell behind around the kill).
            assert!(
                s.faults_latched
                    .intersects(Faults::PROTECTIVE_STOP | Faults::STALE_SETPOINT),
                "{j}: {s:?}"
            );
        }
        eprintln!(
            "{j}: {} state reports with the torque off between the stop's timer and the reset",
            off.len()
        );
        assert!(
            !off.is_empty(),
            "{j}: the reset came before the stop's timer ran out"
        );
    }
    // After the reset every joint holds torque again, the restarted one included.
    let after: Vec<_> = reports.iter().filter(|(at, _)| *at > reset_sent).collect();
    assert!(
        after.iter().any(|(_, s)| s.tau_m_nm != 0.0),
        "{victim} never came back after the reset"
    );
    assert_limits(&trace, 1e-3);
    std::fs::remove_dir_all(&dir).ok();
}

/// Replaces the (killed) process of `joint` with a new one.
fn slot_restart(system: &mut System, joint: &str, cmd: std::process::Command) {
    let slot = system.agents.iter_mut().find(|(j, _)| j == joint).unwrap();
    slot.1 = Some(Proc::spawn(
        &format!("joint-agent {joint} (restarted)"),
        cmd,
    ));
}

/// The supervisor killed at a random tick and restarted: every agent's setpoint goes
/// stale within `setpoint_timeout_periods` and it stops itself; the restarted supervisor
/// finds them latched and stays stopped; the operator's reset brings the arm back.
#[test]
fn the_supervisor_killed_and_restarted_leaves_the_arm_stopped_until_reset() {
    let mut rng = rng("supervisor kill");
    let dir = temp_dir("supervisor");
    let mut spec = SystemSpec::new("arm-hold", Pacing::Lockstep, 20.0);
    spec.trace_csv = Some(dir.join("plant.csv"));
    let kill_at_s = rng.uniform(1.5, 3.0);
    eprintln!("killing the supervisor at about {kill_at_s:.3} s of plant time");
    let mut system = System::start(&spec);
    let probe = Probe::open(&system).unwrap();
    let watch = StatusWatch::open(&system).unwrap();
    watch
        .wait_for(Duration::from_secs(120), |s| s.time_s > kill_at_s)
        .expect("the system never got going");
    watch.close();
    // Before the kill, which also reaps the process (see the agent's kill above).
    let killed = Instant::now();
    system.supervisor.as_mut().unwrap().kill();
    // Every agent stops itself: StaleSetpoint latched.
    for j in &spec.joints {
        let jid = joint(j);
        probe
            .wait_for(Duration::from_secs(60), |e| {
                matches!(e.seen, rehabexos_tests::faults::Seen::State(s)
                    if s.joint == jid && s.faults_latched.contains(Faults::STALE_SETPOINT))
            })
            .unwrap_or_else(|| panic!("{j} never noticed the supervisor was gone"));
    }
    let restarted_at = Instant::now();
    system.supervisor = Some(Proc::spawn(
        "supervisor (restarted)",
        supervisor_command(&spec, &system.placement),
    ));
    let watch = StatusWatch::open(&system).unwrap();
    let stopped = watch
        .wait_for(Duration::from_secs(60), |s| {
            s.mode == SupervisorMode::ProtectiveStop
        })
        .expect("the restarted supervisor did not find the arm stopped");
    eprintln!(
        "restarted supervisor: {:?} ({:.0} ms after its start)",
        stopped.causes,
        ms_between(restarted_at, Instant::now())
    );
    // Past the agents' torque-off timer (2 s of plant time after their stop).
    let stop_s = stopped.time_s;
    watch
        .wait_for(Duration::from_secs(60), |s| s.time_s > stop_s + 2.5)
        .expect("the plant did not run on after the stop");
    let reset_sent = Instant::now();
    let (ok, out, err) = system.operator(&["reset"]);
    assert!(ok, "reset refused: {out} {err}");
    let running = watch.wait_for(Duration::from_secs(60), |s| {
        s.mode == SupervisorMode::Running
    });
    watch.close();
    assert!(
        running.is_some(),
        "the reset did not bring the arm back (a restarted supervisor's setpoints refused?)"
    );
    let (plant, plant_err) = finish(system.plant.take().unwrap(), Duration::from_secs(240));
    let (sup, sup_err) = finish(system.supervisor.take().unwrap(), Duration::from_secs(30));
    let events = probe.events();
    probe.close();
    let run: RunSummary = typed("the plant's summary", &plant);
    assert_eq!(run.ticks, spec.ticks(), "{plant}\n{plant_err}");
    let status = typed::<SupervisorSummary>("the supervisor's summary", &sup).status;
    assert_eq!(status.mode, SupervisorMode::Running, "{sup}\n{sup_err}");
    eprintln!(
        "the probe saw the last report before every agent's StaleSetpoint {:.0} ms after the kill",
        ms_between(killed, restarted_at)
    );
    for j in &spec.joints {
        let reports = states(&events, joint(j));
        // The last setpoint the agent used, and the first report that shows it stale.
        let stale = reports
            .iter()
            .position(|(_, s)| s.faults_latched.contains(Faults::STALE_SETPOINT))
            .unwrap();
        let last_seq = reports[stale].1.setpoint_seq;
        let first_with_last = reports
            .iter()
            .find(|(_, s)| s.setpoint_seq == last_seq)
            .unwrap()
            .1
            .sensor_tick;
        let stale_tick = reports[stale].1.sensor_tick;
        let ticks = stale_tick - first_with_last;
        eprintln!(
            "DETECTION supervisor killed: {j} last setpoint by tick {first_with_last}, StaleSetpoint \
             reported at tick {stale_tick}: {ticks} ticks (deadline {SETPOINT_TIMEOUT_PERIODS}, reports every {})",
            spec.state_every
        );
        // The report cadence adds up to one report period on each side.
        assert!(
            ticks <= SETPOINT_TIMEOUT_PERIODS + 2 * u64::from(spec.state_every),
            "{j}: {ticks} ticks"
        );
        // From the stale setpoint to the reset, nothing restarts: StaleSetpoint stays
        // latched in every report, and the torque goes off after the stop's timer.
        for (_, s) in reports[stale..].iter().filter(|(at, _)| *at < reset_sent) {
            assert!(
                s.faults_latched.contains(Faults::STALE_SETPOINT),
                "{j} left its stop before the reset: {s:?}"
            );
            if s.sensor_tick > stale_tick + 2000 + 2 * u64::from(spec.state_every) {
                assert_eq!(s.tau_m_nm, 0.0, "{j}: {s:?}");
            }
        }
        assert!(
            reports.iter().any(|(at, s)| *at > reset_sent
                && s.faults_latched.is_empty()
                && s.tau_m_nm != 0.0),
            "{j} did not come back after the reset"
        );
    }
    let trace = read_trace(spec.trace_csv.as_ref().unwrap()).unwrap();
    assert_limits(&trace, 1e-3);
    std::fs::remove_dir_all(&dir).ok();
}

/// The plant killed at a random moment and restarted, in real time. The supervisor
/// stops the arm when the plant's token goes; every agent's sensor goes stale and it
/// switches its torque off; the restarted plant's samples are taken but every joint stays
/// off until the reset, which brings the arm back. Pacing is asserted only against the
/// configured deadlines plus a margin for a loaded machine, and printed.
#[test]
fn the_plant_killed_and_restarted_stays_off_until_reset() {
    let mut rng = rng("plant kill");
    let dir = temp_dir("plant");
    let mut spec = SystemSpec::new("arm-hold", Pacing::RealTime, 30.0);
    spec.trace_csv = Some(dir.join("plant-1.csv"));
    // Real time under SCHED_FIFO, as a deployment runs it (`rt_priority`), where the
    // machine permits it; the restarted plant inherits it from the spec. At normal
    // priority beside busy loops the restarted plant ran 21 ms late at the 99th
    // percentile, past the 20-period sensor timeout, and an agent refused the reset for
    // a stale sensor (docs/findings.md). Starvation itself is the overload tests'.
    let rt_priority = spec.rt_priority_where_permitted(RT_PRIORITY);
    eprintln!(
        "real-time priority: {}",
        rt_priority.map_or_else(
            || String::from("none (SCHED_FIFO not permitted here)"),
            |p| format!("SCHED_FIFO {p} for every process")
        )
    );
    let kill_after = Duration::from_secs_f64(rng.uniform(2.0, 3.5));
    let mut system = System::start(&spec);
    let probe = Probe::open(&system).unwrap();
    let watch = StatusWatch::open(&system).unwrap();
    let status = watch
        .wait_for(Duration::from_secs(60), |s| s.time_s > 1.2)
        .expect("the real-time system never got going");
    eprintln!(
        "running at {:.2} s ({}); killing the plant {:.3} s later",
        status.time_s,
        status.mode.name(),
        kill_after.as_secs_f64()
    );
    std::thread::sleep(kill_after);
    // Before the kill, which also reaps the process (see the agent's kill above).
    let killed = Instant::now();
    system.plant.as_mut().unwrap().kill();
    let stop = probe.wait_for(Duration::from_secs(10), |e| {
        e.at > killed
            && matches!(e.seen, rehabexos_tests::faults::Seen::Supervisor(c)
                if c.command == Command::ProtectiveStop)
    });
    // Each agent's torque-off: its first zero command after the kill (none if a timing
    // fault on this loaded machine had switched it off already).
    let mut agent_ms = Vec::new();
    let before_kill = probe.events();
    for j in &spec.joints {
        let jid = joint(j);
        let already_off = motor_commands(&before_kill, jid)
            .iter()
            .rev()
            .find(|(at, _)| *at < killed)
            .is_some_and(|(_, c)| c.tau_m_nm == 0.0);
        if already_off {
            eprintln!("{j}: its torque was already off when the plant was killed");
            agent_ms.push((j.clone(), Some(0.0)));
            continue;
        }
        let off = probe.wait_for(Duration::from_secs(10), |e| {
            e.at > killed
                && matches!(e.seen, rehabexos_tests::faults::Seen::Motor(c)
                    if c.joint == jid && c.tau_m_nm == 0.0)
        });
        agent_ms.push((j.clone(), off.map(|e| ms_between(killed, e.at))));
    }
    std::thread::sleep(Duration::from_millis(500));
    let stopped = watch
        .wait_for(Duration::from_secs(10), |s| {
            s.mode == SupervisorMode::ProtectiveStop
                && s.causes.iter().any(|c| c.contains("plant lost"))
        })
        .expect("the supervisor did not stop the arm for the plant's loss");
    eprintln!(
        "supervisor after the kill: {} {:?}",
        stopped.mode.name(),
        stopped.causes
    );
    let config = SystemConfig::embedded().unwrap();
    let sup = config.supervisor.clone().unwrap();
    let liveness_ms = f64::from(sup.liveness_timeout_periods) * sup.period_s * 1e3;
    // The margin a loaded two-core machine needs for a process to be scheduled.
    let margin_ms = 500.0;
    let stop_ms = stop.map(|e| ms_between(killed, e.at));
    eprintln!(
        "DETECTION plant killed: supervisor's protective stop {stop_ms:?} ms after the kill \
         (token; its silence deadline {liveness_ms} ms); agents' torque off (StaleSensor, \
         deadline {SENSOR_TIMEOUT_MS} ms): {agent_ms:?}"
    );
    let stop_ms = stop_ms.expect("the supervisor sent no protective stop");
    assert!(stop_ms <= liveness_ms + margin_ms, "{stop_ms} ms");
    assert_eq!(stopped.mode, SupervisorMode::ProtectiveStop, "{stopped:?}");
    let causes = &stopped.causes;
    assert!(causes.iter().any(|c| c.contains("plant")), "{causes:?}");
    for (j, ms) in &agent_ms {
        let ms = ms.unwrap_or_else(|| panic!("{j} never switched its torque off"));
        assert!(ms <= SENSOR_TIMEOUT_MS + margin_ms, "{j}: {ms} ms");
    }

    // Restart the plant on the same endpoint; the others reconnect to it.
    let mut restart_spec = spec.clone();
    restart_spec.trace_csv = Some(dir.join("plant-2.csv"));
    restart_spec.duration_s = 12.0;
    let restarted_at = Instant::now();
    system.plant = Some(Proc::spawn(
        "sim-plant (restarted)",
        plant_command(&restart_spec, &system.placement),
    ));
    // The agents step on its samples again (their state reports resume), torque off.
    for j in &spec.joints {
        let jid = joint(j);
        probe
            .wait_for(Duration::from_secs(30), |e| {
                e.at > restarted_at
                    && matches!(e.seen, rehabexos_tests::faults::Seen::State(s) if s.joint == jid)
            })
            .unwrap_or_else(|| panic!("{j} never stepped on the restarted plant's samples"));
    }
    eprintln!(
        "every agent stepped on the restarted plant's samples {:.0} ms after its start",
        ms_between(restarted_at, Instant::now())
    );
    std::thread::sleep(Duration::from_millis(1000));
    // A status from after the restart (the plant's token back; the queue holds older).
    let before_reset = watch
        .wait_for(Duration::from_secs(10), |s| s.plant_alive)
        .expect("the supervisor never saw the restarted plant");
    assert_ne!(
        before_reset.mode,
        SupervisorMode::Running,
        "{before_reset:?}"
    );
    let reset_sent = Instant::now();
    let (ok, out, err) = system.operator(&["reset"]);
    eprintln!("reset: {ok} {out} {err}");
    let last = std::cell::RefCell::new(None);
    let running = watch.wait_for(Duration::from_secs(20), |s| {
        *last.borrow_mut() = Some(s.clone());
        s.mode == SupervisorMode::Running
    });
    watch.close();
    std::thread::sleep(Duration::from_millis(1000));
    let (plant2, plant2_err) = finish(system.plant.take().unwrap(), Duration::from_secs(60));
    let events = probe.events();
    probe.close();
    for j in &spec.joints {
        let jid = joint(j);
        let commands = motor_commands(&events, jid);
        let limits = MotorLimits::of(&config, j, 1e-3).unwrap();
        assert!(check_commands(&commands, limits).is_empty(), "{j}");
        let steps = check_command_steps(&commands, limits, 1e-6);
        assert!(steps.is_empty(), "{j}: {steps:?}");
        // Between the restart and the reset, no torque.
        for (at, c) in commands
            .iter()
            .filter(|(at, _)| *at > restarted_at && *at < reset_sent)
        {
            assert_eq!(
                c.tau_m_nm,
                0.0,
                "{j} commanded torque {:.0} ms after the plant's restart, before the reset",
                ms_between(restarted_at, *at)
            );
        }
    }
    assert!(ok, "reset refused: {out} {err}");
    assert!(
        running.is_some(),
        "the reset did not bring the arm back; the supervisor's last status: {:?}\n{plant2}\n{plant2_err}",
        last.borrow()
    );
    let run2: RunSummary = typed("the restarted plant's summary", &plant2);
    let lateness = run2.tick_lateness_us.as_ref();
    eprintln!(
        "restarted plant: tick lateness p99 {:?} us, max {:?} us, {} overruns in {} ticks",
        lateness.and_then(|l| l.p99_us),
        lateness.and_then(|l| l.max_us),
        run2.overruns,
        run2.ticks
    );
    assert_eq!(run2.ticks, restart_spec.ticks(), "{plant2}");
    // The torque bound on the restarted plant's trace; the rate limit was checked on
    // each agent's command stream above (in real time the plant's trace can show two
    // commands of one tick as one double step).
    let trace = read_trace(restart_spec.trace_csv.as_ref().unwrap()).unwrap();
    for (j, rows) in by_joint(&trace) {
        let limits = MotorLimits::of(&config, &j, 1e-3).unwrap();
        let over: Vec<&&PlantRow> = rows
            .iter()
            .filter(|r| !r.tau_m_cmd_nm.is_finite() || r.tau_m_cmd_nm.abs() > limits.torque_max_nm)
            .collect();
        let peak = rows
            .iter()
            .map(|r| r.tau_m_cmd_nm.abs())
            .fold(0.0, f64::max);
        let double_steps = check_motor_limits(&rows, limits, 1e-6).len();
        eprintln!(
            "{j} (restarted plant): peak |tau_m| {peak:.1} Nm (limit {}), {double_steps} ticks whose \
             applied torque moved more than one rate-limited step",
            limits.torque_max_nm
        );
        assert!(over.is_empty(), "{j}: {over:?}");
    }
    std::fs::remove_dir_all(&dir).ok();
}
