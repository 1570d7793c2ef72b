//! Network faults on the control link, on this machine: the project's fault-injecting
//! relay (`rehabexos_tests::relay`) between J1's agent and the plant, on loopback (J1's
//! agent connects to the relay instead of the hub, so J1's sensor samples and motor
//! commands, and nothing else of the mesh, go through it). Real time, in phases, each
//! checked against the configured deadlines:
//!
//! 1. **small delay** (0.25 ms each way + 0.25 ms jitter, inside the free-link delay
//!    margin of J1's design): the loop keeps running; J1's tracking error is printed
//!    beside the clean phase's.
//! 2. **delay beyond the deadline** (30 ms each way, more than the 20 ms sensor
//!    timeout): the onset is a 30 ms gap in J1's samples, so J1 latches `StaleSensor`
//!    and switches its torque off, and the supervisor stops the arm. Cleared and reset.
//! 3. **partition** (the relay forwards nothing): J1's sensor goes stale, torque off,
//!    within the deadline plus a stated margin.
//!
//! No torque beyond the limits at any time (the plant's trace and J1's command stream).
//! The network-namespace version of this test is `netns_faults.rs` (root only).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::{Duration, Instant};

use protocol::Pacing;
use protocol::status::supervisor::{SupervisorMode, SupervisorStatus};
use protocol::{Faults, JointId, SystemConfig};
use rehabexos_tests::faults::{
    MotorLimits, Probe, Seen, check_command_steps, check_commands, motor_commands, ms_between,
};
use rehabexos_tests::relay::{Impairment, Relay};
use rehabexos_tests::system::{
    Node, Placement, StatusWatch, System, SystemSpec, by_joint, read_trace, reset_until_running,
};

/// J1's latched faults as the supervisor's status shows them ("" before any report).
fn j1_latched(s: &SupervisorStatus) -> &str {
    s.joints
        .get("J1")
        .and_then(|j| j.faults_latched.as_deref())
        .unwrap_or("")
}

/// `joint-agent run`'s default `--sensor-timeout-periods`, at 1 kHz in ms.
const SENSOR_TIMEOUT_MS: f64 = 20.0;
/// What a loaded two-core machine needs on top of a deadline to schedule a process.
const MARGIN_MS: f64 = 500.0;

/// The first zero command of `joint` after `since`, as the probe saw it.
fn torque_off_after(probe: &Probe, joint: JointId, since: Instant) -> Option<Instant> {
    probe
        .wait_for(Duration::from_secs(10), |e| {
            e.at > since
                && matches!(e.seen, Seen::Motor(c) if c.joint == joint && c.tau_m_nm == 0.0)
        })
        .map(|e| e.at)
}

/// Puts `impairment` on J1's link at a moment when J1 is commanding torque, and returns
/// that moment. A loaded machine can stall J1 past its sensor deadline by itself; J1 then
/// latches a timing fault, zeroes its torque once (only the transition is sent) and sends
/// nothing more, so an impairment applied after that could show no zero of its own. Such
/// an attempt is healed, the system reset, and the impairment applied again (3 attempts).
fn impair_while_j1_commands(
    relay: &Relay,
    impairment: Impairment,
    probe: &Probe,
    system: &System,
    watch: &StatusWatch,
    phase: &str,
) -> Instant {
    let j1: JointId = "J1".parse().unwrap();
    for attempt in 1..=3 {
        let at = Instant::now();
        relay.set(impairment);
        // What J1 sent before `at` reaches the probe directly, not through the relay.
        std::thread::sleep(Duration::from_millis(5));
        let commanding = motor_commands(&probe.events(), j1)
            .iter()
            .rev()
            .find(|(seen_at, _)| *seen_at <= at)
            .is_some_and(|(_, c)| c.tau_m_nm != 0.0);
        if commanding {
            return at;
        }
        relay.set(Impairment::default());
        eprintln!("{phase}: J1's torque was already off (attempt {attempt}): reset, again");
        std::thread::sleep(Duration::from_millis(300));
        reset_until_running(system, watch, phase);
        std::thread::sleep(Duration::from_millis(500));
    }
    panic!("{phase}: J1's torque was off before each of 3 attempts");
}

#[test]
fn delay_and_partition_on_the_control_link_raise_faults_and_keep_the_torque_safe() {
    let j1: JointId = "J1".parse().unwrap();
    let dir = std::env::temp_dir().join(format!("rehabexos-relay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut spec = SystemSpec::new("arm-hold", Pacing::RealTime, 30.0);
    spec.trace_csv = Some(dir.join("plant.csv"));
    let mut placement = Placement::loopback();
    let upstream = placement.hub.strip_prefix("tcp/").unwrap().parse().unwrap();
    let relay = Relay::start("127.0.0.1:0".parse().unwrap(), upstream, 1).unwrap();
    placement.agents.insert(
        "J1".into(),
        Node {
            connect: Some(format!("tcp/{}", relay.listen)),
            ..Node::default()
        },
    );
    let mut system = System::start_at(&spec, placement);
    let probe = Probe::open(&system).unwrap();
    let watch = StatusWatch::open(&system).unwrap();
    let up = watch
        .wait_for(Duration::from_secs(60), |s| s.time_s > 2.0)
        .expect("the system never got going");
    eprintln!("clean: {} {:?}", up.mode.name(), up.causes);
    if up.mode != SupervisorMode::Running {
        reset_until_running(&system, &watch, "start");
    }
    let stats = relay.stats();
    assert!(
        stats.connections >= 1 && stats.chunks > 100,
        "J1 does not use the relay: {stats:?}"
    );

    // 1. Small delay.
    relay.set(Impairment {
        delay: Duration::from_micros(250),
        jitter: Duration::from_micros(250),
        ..Impairment::default()
    });
    std::thread::sleep(Duration::from_secs(3));
    let s = watch
        .wait_for(Duration::from_secs(10), |s| s.time_s > up.time_s + 3.0)
        .unwrap();
    let small = s.joints.get("J1");
    eprintln!(
        "small delay for 3 s: supervisor {} {:?}, J1 error {:?} Nm, latched {:?}, jitter p99 {:?} us",
        s.mode.name(),
        s.causes,
        small.and_then(|j| j.error_nm),
        small.and_then(|j| j.faults_latched.as_deref()),
        small.and_then(|j| j.jitter_p99_us)
    );
    relay.set(Impairment::default());
    if s.mode != SupervisorMode::Running {
        // A loaded machine may miss a deadline anyway: that must be a timing fault.
        let causes = &s.causes;
        assert!(
            causes.iter().any(|c| c.contains("StaleSensor")
                || c.contains("StaleSetpoint")
                || c.contains("no state report")),
            "the small delay stopped the arm for {causes:?}"
        );
        std::thread::sleep(Duration::from_millis(300));
        reset_until_running(&system, &watch, "small delay");
    }

    // 2. Delay beyond the sensor deadline.
    let late_at = impair_while_j1_commands(
        &relay,
        Impairment {
            delay: Duration::from_millis(30),
            ..Impairment::default()
        },
        &probe,
        &system,
        &watch,
        "delay",
    );
    let off = torque_off_after(&probe, j1, late_at);
    let stopped = watch.wait_for(Duration::from_secs(10), |s| {
        j1_latched(s).contains("StaleSensor")
    });
    let late_ms = off.map(|t| ms_between(late_at, t));
    eprintln!(
        "DETECTION 30 ms one-way delay: J1 torque off {late_ms:?} ms after the delay began \
         (sensor deadline {SENSOR_TIMEOUT_MS} ms); supervisor {:?}",
        stopped.as_ref().map(|s| (s.mode.name(), s.causes.clone()))
    );
    let stopped = stopped.expect("30 ms of delay raised no StaleSensor on J1");
    assert_eq!(stopped.mode, SupervisorMode::ProtectiveStop, "{stopped:?}");
    let late_ms = late_ms.expect("J1 never switched its torque off");
    assert!(late_ms <= SENSOR_TIMEOUT_MS + MARGIN_MS, "{late_ms} ms");
    relay.set(Impairment::default());
    std::thread::sleep(Duration::from_millis(300));
    reset_until_running(&system, &watch, "delay");

    // 3. Partition.
    std::thread::sleep(Duration::from_millis(500));
    let cut_at = impair_while_j1_commands(
        &relay,
        Impairment {
            partitioned: true,
            ..Impairment::default()
        },
        &probe,
        &system,
        &watch,
        "partition",
    );
    let off = torque_off_after(&probe, j1, cut_at);
    let cut = watch.wait_for(Duration::from_secs(10), |s| {
        j1_latched(s).contains("StaleSensor")
    });
    relay.set(Impairment::default());
    let cut_ms = off.map(|t| ms_between(cut_at, t));
    eprintln!(
        "DETECTION partition of J1's control link: J1 torque off {cut_ms:?} ms after it \
         (deadline {SENSOR_TIMEOUT_MS} ms); supervisor {:?}",
        cut.as_ref().map(|s| (s.mode.name(), s.causes.clone()))
    );
    let cut = cut.expect("the partition raised no StaleSensor on J1");
    assert_eq!(cut.mode, SupervisorMode::ProtectiveStop, "{cut:?}");
    let cut_ms = cut_ms.expect("J1 never switched its torque off");
    assert!(cut_ms <= SENSOR_TIMEOUT_MS + MARGIN_MS, "{cut_ms} ms");
    watch.close();
    eprintln!("relay: {:?}", relay.stats());

    let events = probe.events();
    probe.close();
    // Stop the plant now (its trace is complete up to here).
    drop(system.plant.take());
    let config = SystemConfig::embedded().unwrap();
    for j in &spec.joints {
        let jid: JointId = j.parse().unwrap();
        let limits = MotorLimits::of(&config, j, 1e-3).unwrap();
        let commands = motor_commands(&events, jid);
        assert!(check_commands(&commands, limits).is_empty(), "{j}");
        let steps = check_command_steps(&commands, limits, 1e-6);
        assert!(steps.is_empty(), "{j}: {steps:?}");
    }
    // J1's states show StaleSensor latched at the end: nothing restarted it.
    let last = events.iter().rev().find_map(|e| match e.seen {
        Seen::State(s) if s.joint == j1 => Some(s),
        _ => None,
    });
    assert!(
        last.is_some_and(|s| s.faults_latched.contains(Faults::STALE_SENSOR)),
        "{last:?}"
    );
    // The plant was killed, so its trace may end mid-row or be unflushed; the command
    // stream above is the complete record.
    if let Ok(trace) = read_trace(spec.trace_csv.as_ref().unwrap()) {
        for (j, rows) in by_joint(&trace) {
            let limits = MotorLimits::of(&config, &j, 1e-3).unwrap();
            let peak = rows
                .iter()
                .map(|r| r.tau_m_cmd_nm.abs())
                .fold(0.0, f64::max);
            eprintln!(
                "{j}: peak |tau_m| {peak:.1} Nm (limit {})",
                limits.torque_max_nm
            );
            assert!(peak <= limits.torque_max_nm, "{j}: {peak}");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}
