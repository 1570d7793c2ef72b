//! Overload: message floods on a joint's control keys from a foreign Zenoh session, and
//! CPU starvation by competing busy processes, beside the supervised arm.
//!
//! - In **lockstep** a flood of garbage, replayed (so out-of-order) and wrong-joint
//!   messages on J1's sensor, setpoint and command keys and on the supervisor's command
//!   key changes nothing: every agent counts and rejects what is not for it, no fault is
//!   raised, the arm stays transparent, the motor limits hold.
//! - In **real time**, busy processes on both cores and the same flood: the loop may miss
//!   deadlines (the machine is starved), and then the faults it raises must be timing
//!   faults, the supervisor must have stopped the arm for them, nothing restarts, and no
//!   motor torque is ever beyond its limits; the figures are printed.
//!
//! - In **real time**, every control process (agents and supervisor) stopped for 1.5 s
//!   with SIGSTOP while the plant, the physics, runs on: a stall of the control computers.
//!   Each agent wakes to a backlog of samples before its own clock check runs; the first
//!   command it sends after the stall must already be torque off (`StaleSensor`, by the
//!   plant's ticks it skipped), never a step on the estimate that ran open meanwhile.
//!
//! A sequence number from the future (a forged message) is not tried: telling it from a
//! real one needs authenticity, the access-control work.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

use protocol::status::plant::RunSummary;
use protocol::status::supervisor::{SupervisorMode, SupervisorSummary};
use protocol::{Faults, Pacing};
use protocol::{JointId, MotorCommand, SystemConfig};
use rehabexos_tests::faults::{
    Flooder, MotorLimits, Probe, check_command_steps, check_commands, check_drive_watchdog,
    check_motor_limits, check_torque_magnitude, motor_commands,
};
use rehabexos_tests::procs::Proc;
use rehabexos_tests::system::{
    StatusWatch, System, SystemSpec, Transparency, agent_summary, by_joint, finish, read_trace,
    typed,
};

fn temp_dir(name: &str) -> PathBuf {
    let dir =
        std::env::temp_dir().join(format!("rehabexos-overload-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn joint(name: &str) -> JointId {
    name.parse().unwrap()
}

#[test]
fn a_flood_on_a_joints_keys_is_rejected_and_changes_nothing_in_lockstep() {
    let dir = temp_dir("flood");
    let mut spec = SystemSpec::new("arm-hold", Pacing::Lockstep, 6.0);
    spec.trace_csv = Some(dir.join("plant.csv"));
    let mut system = System::start(&spec);
    let watch = StatusWatch::open(&system).unwrap();
    watch
        .wait_for(Duration::from_secs(120), |s| s.time_s > 1.0)
        .expect("the system never got going");
    watch.close();
    // 500 rounds a second of nine messages: 4500 foreign messages a second, a few times
    // the joint's own traffic.
    let flood = Flooder::start(
        &system,
        joint("J1"),
        joint("J2"),
        500.0,
        Duration::from_secs(3),
    )
    .unwrap();
    let sent = flood.finish().unwrap();
    eprintln!("flooded J1: {}", serde_json::to_string(&sent).unwrap());

    let (plant, plant_err) = finish(system.plant.take().unwrap(), Duration::from_secs(240));
    let (sup, sup_err) = finish(system.supervisor.take().unwrap(), Duration::from_secs(30));
    let mut agents = Vec::new();
    for (j, p) in system.agents.iter_mut() {
        let (summary, err) = finish(p.take().unwrap(), Duration::from_secs(30));
        agents.push((j.clone(), summary, err));
    }
    let run: RunSummary = typed("the plant's summary", &plant);
    assert_eq!(run.ticks, spec.ticks(), "{plant}\n{plant_err}");
    let status = typed::<SupervisorSummary>("the supervisor's summary", &sup).status;
    assert_eq!(status.mode, SupervisorMode::Running, "{sup}\n{sup_err}");
    for (j, a, err) in &agents {
        let summary = agent_summary(a);
        assert_eq!(summary.core.faults_latched, Faults::NONE, "{j}: {a}\n{err}");
        // The supervisor's command key is every agent's: its garbage reaches them all.
        assert!(summary.shell.command_decode_errors > 0, "{j}: {a}");
    }
    let j1 = &agents.iter().find(|(j, _, _)| j == "J1").unwrap().1;
    let j1_summary = agent_summary(j1);
    let c = &j1_summary.core.counters;
    let shell = &j1_summary.shell;
    let counted = [
        (
            "sensor garbage",
            shell.sensor_decode_errors,
            sent.sensor_garbage,
        ),
        ("sensor replayed", c.sensor_replayed, sent.sensor_replayed),
        (
            "sensor wrong joint",
            c.sensor_wrong_joint,
            sent.sensor_wrong_joint,
        ),
        (
            "setpoint garbage",
            shell.setpoint_decode_errors,
            sent.setpoint_garbage,
        ),
        (
            "setpoint replayed",
            c.setpoint_replayed,
            sent.setpoint_replayed,
        ),
        (
            "setpoint wrong joint",
            c.setpoint_wrong_joint,
            sent.setpoint_wrong_joint,
        ),
    ];
    for (what, got, sent) in counted {
        eprintln!("J1 rejected {got} of {sent} {what}");
        assert!(sent > 0, "the flooder sent no {what}");
        assert!(
            got > 0 && got <= sent,
            "{what}: {got} rejected of {sent} sent\n{j1}"
        );
    }
    eprintln!(
        "plant: {} undecodable commands (flooded {} garbage), J1 rejected {:?} (duplicate or ahead), late {:?}",
        run.input.undecodable,
        sent.command_garbage,
        run.joints.first().map(|r| r.rejected),
        run.joints.first().map(|r| r.counters.late)
    );
    assert!(run.input.undecodable > 0, "{plant}");
    // Nothing else changed: J1 stepped on every tick and the arm stayed transparent.
    assert_eq!(j1_summary.core.samples, spec.ticks(), "{j1}");
    let trace = read_trace(spec.trace_csv.as_ref().unwrap()).unwrap();
    let config = SystemConfig::embedded().unwrap();
    for (j, rows) in by_joint(&trace) {
        let t = Transparency::of(&rows, 2000).unwrap();
        eprintln!("{j}: {t}");
        t.assert_transparent(&j);
        let limits = MotorLimits::of(&config, &j, 1e-3).unwrap();
        let breaches = check_motor_limits(&rows, limits, 1e-6);
        assert!(breaches.is_empty(), "{j}: {breaches:?}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// A real-time run's processes, ended: each summary line with its stderr.
struct Ended {
    plant: serde_json::Value,
    plant_err: String,
    sup: serde_json::Value,
    sup_err: String,
    /// `(joint, summary, stderr)`.
    agents: Vec<(String, serde_json::Value, String)>,
}

/// Waits for the plant, the supervisor and every agent of a real-time run to end.
fn finish_real_time(system: &mut System) -> Ended {
    let (plant, plant_err) = finish(system.plant.take().unwrap(), Duration::from_secs(60));
    let (sup, sup_err) = finish(system.supervisor.take().unwrap(), Duration::from_secs(30));
    let mut agents = Vec::new();
    for (j, p) in system.agents.iter_mut() {
        let (summary, err) = finish(p.take().unwrap(), Duration::from_secs(30));
        agents.push((j.clone(), summary, err));
    }
    Ended {
        plant,
        plant_err,
        sup,
        sup_err,
        agents,
    }
}

/// The faults an agent's summary shows latched.
fn latched_faults(summary: &serde_json::Value) -> Vec<&'static str> {
    agent_summary(summary).core.faults_latched.names().collect()
}

/// Under load or a stall only timing faults may latch (and the stop they bring).
fn assert_only_timing_faults(j: &str, latched: &[&str], summary: &serde_json::Value, err: &str) {
    for f in latched {
        assert!(
            ["StaleSensor", "StaleSetpoint", "ProtectiveStop"].contains(f),
            "{j} latched {f}: {summary}\n{err}"
        );
    }
}

/// A busy process: a shell spinning in a builtin loop (no child of its own, so killing
/// it ends it; [`Proc`] kills it when dropped, also if the test panics).
fn busy() -> Proc {
    let mut cmd = Command::new("sh");
    cmd.args(["-c", "while :; do :; done"]);
    Proc::spawn("busy loop", cmd)
}

#[test]
fn starved_and_flooded_in_real_time_the_arm_stays_within_its_limits() {
    let dir = temp_dir("starve");
    let mut spec = SystemSpec::new("arm-hold", Pacing::RealTime, 8.0);
    spec.trace_csv = Some(dir.join("plant.csv"));
    let mut system = System::start(&spec);
    let probe = Probe::open(&system).unwrap();
    let watch = StatusWatch::open(&system).unwrap();
    let before = watch
        .wait_for(Duration::from_secs(60), |s| s.time_s > 1.5)
        .expect("the real-time system never got going");
    eprintln!(
        "before the load: {} {:?}",
        before.mode.name(),
        before.causes
    );
    // One busy process per core, for 3 s, and a flood on J1 in the middle of it.
    let started = Instant::now();
    let mut hogs: Vec<Proc> = (0..2).map(|_| busy()).collect();
    std::thread::sleep(Duration::from_millis(500));
    let flood = Flooder::start(
        &system,
        joint("J1"),
        joint("J2"),
        300.0,
        Duration::from_secs(2),
    )
    .unwrap();
    let sent = flood.finish().unwrap();
    std::thread::sleep(Duration::from_secs(3).saturating_sub(started.elapsed()));
    for h in &mut hogs {
        h.kill();
    }
    let loaded_for = started.elapsed();
    // A status from after the load (the queue holds older ones).
    let until_s = before.time_s + loaded_for.as_secs_f64();
    let after = watch
        .wait_for(Duration::from_secs(10), |s| s.time_s >= until_s)
        .expect("no supervisor status after the load");
    watch.close();
    eprintln!(
        "after {:.1} s of load: supervisor {} {:?}; flooded J1: {}",
        loaded_for.as_secs_f64(),
        after.mode.name(),
        after.causes,
        serde_json::to_string(&sent).unwrap()
    );
    for (j, s) in &after.joints {
        eprintln!(
            "{j}: faults {:?} jitter p99 {:?} us late {:?} missed {:?}",
            s.faults_latched, s.jitter_p99_us, s.late, s.missed
        );
    }
    let Ended {
        plant,
        plant_err,
        sup,
        sup_err,
        agents,
    } = finish_real_time(&mut system);
    let events = probe.events();
    probe.close();
    let run: RunSummary = typed("the plant's summary", &plant);
    eprintln!(
        "plant: {} ticks, loop latency {:?}, overruns {}",
        run.ticks, run.loop_latency_us, run.overruns
    );
    assert_eq!(run.ticks, spec.ticks(), "{plant}\n{plant_err}");
    // Faults raised under load are timing faults, and the supervisor stopped for them
    // (its status right after the load: at the end the plant's exit is a cause too).
    for cause in &after.causes {
        let timing = cause.contains("(no state report)")
            || cause.contains("StaleSensor")
            || cause.contains("StaleSetpoint");
        assert!(
            timing,
            "a stop for something other than timing: {cause}\n{sup_err}"
        );
    }
    let config = SystemConfig::embedded().unwrap();
    let trace = read_trace(spec.trace_csv.as_ref().unwrap()).unwrap();
    let joints = by_joint(&trace);
    let sup_mode = typed::<SupervisorSummary>("the supervisor's summary", &sup)
        .status
        .mode;
    for (j, a, err) in &agents {
        let latched = latched_faults(a);
        let summary = agent_summary(a);
        eprintln!(
            "{j}: {} samples, latched {latched:?}, fault counts {:?}, timing {:?}",
            summary.core.samples, summary.core.faults, summary.core.timing
        );
        assert_only_timing_faults(j, &latched, a, err);
        if !latched.is_empty() {
            assert_eq!(
                sup_mode,
                SupervisorMode::ProtectiveStop,
                "{j} latched {latched:?}: {sup}"
            );
        }
        let limits = MotorLimits::of(&config, j, 1e-3).unwrap();
        // Starved, an agent may answer two samples within one plant tick and the plant
        // applies the newer: the rate limit holds per agent step, not per plant tick.
        let breaches = check_torque_magnitude(&joints[j.as_str()], limits, 1e-6);
        assert!(breaches.is_empty(), "{j}: {breaches:?}");
        let commands = motor_commands(&events, joint(j));
        assert!(check_commands(&commands, limits).is_empty(), "{j}");
        let steps = check_command_steps(&commands, limits, 1e-6);
        assert!(steps.is_empty(), "{j}: {steps:?}");
        // Torque off for a sensor fault is for good (there is no reset in this run):
        // once the plant applies zero after the first report that shows StaleSensor
        // latched, it holds zero. (Starved, the zero command itself may reach the plant
        // some ticks late: the plant holds the previous one until then.)
        let first_stale = rehabexos_tests::faults::states(&events, joint(j))
            .into_iter()
            .find(|(_, s)| s.faults_latched.contains(protocol::Faults::STALE_SENSOR));
        if let Some((_, s)) = first_stale {
            let rows = &joints[j.as_str()];
            let off_from = rows
                .iter()
                .find(|r| r.tick > s.sensor_tick && r.tau_m_cmd_nm == 0.0)
                .map_or(u64::MAX, |r| r.tick);
            let on_after: Vec<u64> = rows
                .iter()
                .filter(|r| r.tick > off_from && r.tau_m_cmd_nm != 0.0)
                .map(|r| r.tick)
                .collect();
            eprintln!(
                "{j}: StaleSensor latched by tick {}, zero applied from tick {off_from}",
                s.sensor_tick
            );
            // The zero does arrive (unless the run ended first).
            assert!(
                off_from < u64::MAX || rows.last().is_none_or(|r| r.tick <= s.sensor_tick),
                "{j}: the plant never applied zero after StaleSensor"
            );
            assert!(
                on_after.is_empty(),
                "{j} torque back on after StaleSensor at ticks {:?}",
                &on_after[..on_after.len().min(10)]
            );
        }
    }
    let j1 = &agents.iter().find(|(j, _, _)| j == "J1").unwrap().1;
    let j1_summary = agent_summary(j1);
    eprintln!(
        "J1 counters under the flood: {:?} shell {:?}",
        j1_summary.core.counters, j1_summary.shell
    );
    assert!(
        j1_summary.core.counters.sensor_replayed + j1_summary.core.counters.sensor_wrong_joint > 0
            || j1_summary.shell.sensor_skipped_late > 0
            || j1_summary.shell.queue_full > 0,
        "J1 saw none of the flood: {j1}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Sends `signal` (`-STOP`, `-CONT`) to the processes.
fn signal(signal: &str, pids: &[u32]) {
    let mut cmd = Command::new("kill");
    cmd.arg(signal).args(pids.iter().map(u32::to_string));
    let status = cmd.status().expect("running kill");
    assert!(status.success(), "kill {signal} {pids:?}: {status}");
}

#[test]
fn control_processes_stalled_while_the_plant_runs_switch_the_torque_off_at_once() {
    let dir = temp_dir("stall");
    let mut spec = SystemSpec::new("arm-hold", Pacing::RealTime, 6.0);
    spec.trace_csv = Some(dir.join("plant.csv"));
    let mut system = System::start(&spec);
    let probe = Probe::open(&system).unwrap();
    let watch = StatusWatch::open(&system).unwrap();
    watch
        .wait_for(Duration::from_secs(60), |s| s.time_s > 1.5)
        .expect("the real-time system never got going");
    watch.close();
    let mut pids: Vec<u32> = system.supervisor.iter().filter_map(Proc::id).collect();
    pids.extend(system.agents.iter().filter_map(|(_, p)| p.as_ref()?.id()));
    assert_eq!(pids.len(), 1 + system.agents.len());
    signal("-STOP", &pids);
    let stopped = Instant::now();
    std::thread::sleep(Duration::from_millis(1500));
    let resumed = Instant::now();
    signal("-CONT", &pids);

    let Ended {
        plant,
        plant_err,
        sup,
        sup_err,
        agents,
    } = finish_real_time(&mut system);
    let events = probe.events();
    probe.close();
    let run: RunSummary = typed("the plant's summary", &plant);
    assert_eq!(run.ticks, spec.ticks(), "{plant}\n{plant_err}");
    let status = typed::<SupervisorSummary>("the supervisor's summary", &sup).status;
    assert_eq!(
        status.mode,
        SupervisorMode::ProtectiveStop,
        "{sup}\n{sup_err}"
    );
    let config = SystemConfig::embedded().unwrap();
    let trace = read_trace(spec.trace_csv.as_ref().unwrap()).unwrap();
    let joints = by_joint(&trace);
    for (j, a, err) in &agents {
        let latched = latched_faults(a);
        eprintln!(
            "{j}: latched {latched:?}, fault counts {:?}",
            agent_summary(a).core.faults
        );
        assert!(latched.contains(&"StaleSensor"), "{j}: {a}\n{err}");
        assert_only_timing_faults(j, &latched, a, err);
        // A command computed before the stop may still be in zenoh's queue of the stopped
        // process and arrive after the resume, so which sample a command answers tells
        // when it was computed: nothing was computed from 100 ms after the last sample
        // answered before the stop until the resume, 1.5 s later.
        let commands = motor_commands(&events, joint(j));
        let last_before = commands
            .iter()
            .filter(|(at, _)| *at < stopped)
            .map(|(_, c)| c.sensor_tick)
            .max()
            .unwrap_or_else(|| panic!("{j}: no command before the stall"));
        let after: Vec<&MotorCommand> = commands
            .iter()
            .filter(|(at, c)| *at >= resumed && c.sensor_tick > last_before + 100)
            .map(|(_, c)| c)
            .collect();
        eprintln!(
            "{j}: last sample answered before the stall: tick {last_before}; {} commands on \
             samples after it",
            after.len()
        );
        assert!(
            last_before > 1000,
            "{j}: the loop was not running before the stall"
        );
        assert!(!after.is_empty(), "{j} answered no sample after the stall");
        let on: Vec<(u64, f64)> = after
            .iter()
            .filter(|c| c.tau_m_nm != 0.0)
            .map(|c| (c.sensor_tick, c.tau_m_nm))
            .collect();
        assert!(
            on.is_empty(),
            "{j} stepped on after the stall: (sensor tick, torque) {:?}",
            &on[..on.len().min(10)]
        );
        let limits = MotorLimits::of(&config, j, 1e-3).unwrap();
        let breaches = check_torque_magnitude(&joints[j.as_str()], limits, 1e-6);
        assert!(breaches.is_empty(), "{j}: {breaches:?}");
        // The plant ran on through the stall: the drive's watchdog zeroed the joint's
        // torque within its ticks of the last command, and nothing brought it back.
        let last_answer = check_drive_watchdog(
            &joints[j.as_str()],
            u64::MAX,
            u64::MAX,
            sim_plant::DRIVE_WATCHDOG_TICKS,
        )
        .unwrap_or_else(|e| panic!("{j}'s drive: {e}"));
        assert!(
            last_answer <= last_before + 100,
            "{j}: torque applied at tick {last_answer}, after the stall's (tick {last_before})"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}
