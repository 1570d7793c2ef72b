//! The topology floor of `exo-lab bench-loop`, briefly, as real processes: three
//! agent-like UDP echoes and a supervisor-like process on free loopback ports, half a
//! second at 1 kHz (`exo-lab topology-floor`). Checks that the result is complete (every
//! figure present, the counts adding up, every child exited on its stop datagram), not
//! how fast anything is: speed is the benchmark's to report, not a test's to assert.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

use rehabexos_tests::bench::Figures;
use rehabexos_tests::floor::{TopologyFloor, topology_payload_bytes};

/// Every figure of `f` there and finite, over at least one sample.
fn complete(name: &str, f: &Figures) {
    assert!(f.count > 0, "{name}: no samples");
    for (p, x) in [
        ("mean", f.mean),
        ("p50", f.p50),
        ("p99", f.p99),
        ("p999", f.p999),
        ("max", f.max),
    ] {
        let x = x.unwrap_or_else(|| panic!("{name}.{p}: none"));
        assert!(x.is_finite() && x >= 0.0, "{name}.{p} = {x}");
    }
}

#[test]
fn topology_floor_reports_every_figure_and_reaps_its_children() {
    let out = Command::new(env!("CARGO_BIN_EXE_exo-lab"))
        .args(["topology-floor", "--joints", "3", "--rate", "1000"])
        .args(["--duration", "0.5", "--json"])
        .output()
        .expect("running exo-lab topology-floor");
    let stderr = String::from_utf8_lossy(&out.stderr);
    eprintln!("{stderr}");
    assert!(out.status.success(), "topology-floor failed: {stderr}");
    let floor: TopologyFloor = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "the result does not read as a TopologyFloor: {e}\n{}",
            String::from_utf8_lossy(&out.stdout)
        )
    });

    assert_eq!(floor.joints, 3);
    assert_eq!(floor.ticks, 500);
    assert_eq!(floor.period_us, 1_000.0);
    assert_eq!(floor.sizes_bytes, topology_payload_bytes().unwrap());
    assert_eq!(floor.state_every, 4);
    assert_eq!(floor.supervisor_hz, Some(250.0));

    // The loop: every sensor answered or missed, every miss also late.
    assert_eq!(floor.replies + floor.missed, 3 * 500);
    assert!(floor.late >= floor.missed);
    assert!(floor.replies > 0);
    assert_eq!(floor.latency_us.count, floor.replies);
    complete("latency_us", &floor.latency_us);

    // The supervisor's side of the topology.
    let state = floor.state_latency_us.expect("no state_latency_us");
    let setpoint = floor.setpoint_latency_us.expect("no setpoint_latency_us");
    complete("state_latency_us", &state);
    complete("setpoint_latency_us", &setpoint);
    let states_received = floor.states_received.expect("no states_received");
    let setpoints_sent = floor.setpoints_sent.expect("no setpoints_sent");
    assert!(states_received <= floor.states_sent);
    assert!(state.count <= states_received);
    assert!(floor.setpoints_received <= setpoints_sent);
    assert!(setpoint.count <= floor.setpoints_received);

    // Every child printed its document at a stop datagram, not at its timeout, and is
    // gone: exo-lab reaped it.
    assert_eq!(floor.agents.len(), 3);
    for (joint, agent) in floor.agents.iter().enumerate() {
        assert_eq!(usize::from(agent.joint), joint);
        assert!(agent.stopped, "agent {joint} ended by its timeout");
        assert_eq!(agent.sensors, agent.commands);
        // Measured sensors and the warm-up's, which come first.
        assert!(
            agent.sensors >= 500,
            "agent {joint}: {} sensors",
            agent.sensors
        );
        assert!(agent.states > 0);
    }
    let supervisor = floor.supervisor.expect("no supervisor document");
    assert!(supervisor.stopped, "the supervisor ended by its timeout");
    assert_eq!(supervisor.setpoints, setpoints_sent);
    let pids = floor
        .agents
        .iter()
        .map(|a| a.pid)
        .chain(std::iter::once(supervisor.pid));
    for pid in pids {
        assert!(
            !std::path::Path::new(&format!("/proc/{pid}")).exists(),
            "child {pid} is still there"
        );
    }
}
