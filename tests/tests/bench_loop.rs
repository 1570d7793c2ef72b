//! `exo-lab bench-loop` end to end, briefly: the floor, both ping-pongs and a two-joint
//! system run of one second, as real processes on free loopback ports. Checks that the
//! report is complete (finite figures, samples counted), not how fast anything is: speed
//! is the benchmark's to report, not a test's to assert.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;
use std::time::{Duration, Instant};

use rehabexos_tests::bench::{ALL_AGENTS, ALL_PROCESSES, BenchReport, Figures, PER_AGENT_MEAN};
use rehabexos_tests::procs::binary;

/// `x`, which must be there and finite.
fn finite(what: &str, x: Option<f64>) -> f64 {
    let x = x.unwrap_or_else(|| panic!("{what}: none"));
    assert!(x.is_finite(), "{what} = {x}");
    x
}

#[test]
fn bench_loop_reports_every_figure() {
    // The children are built first (bench-loop would build them too, but untimed here).
    binary("sim-plant");
    binary("joint-agent");
    let start = Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_exo-lab"))
        .args(["bench-loop", "--joints", "2", "--rate", "1000"])
        .args(["--duration", "1", "--baseline-duration", "0.5", "--json"])
        .output()
        .expect("running exo-lab bench-loop");
    let stderr = String::from_utf8_lossy(&out.stderr);
    eprintln!("{stderr}");
    assert!(out.status.success(), "bench-loop failed: {stderr}");
    assert!(start.elapsed() < Duration::from_secs(180));
    let report: BenchReport = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "the report does not read as a BenchReport: {e}\n{}",
            String::from_utf8_lossy(&out.stdout)
        )
    });
    let project = report.project_us.expect("no project_us figures");
    let all: [(&str, &Figures); 4] = [
        ("latency_us", &report.latency_us),
        ("floor_us", &report.floor_us),
        ("naive_us", &report.naive_us),
        ("project_us", &project),
    ];
    for (name, figures) in all {
        assert!(figures.count > 0, "{name}: no samples");
        for (p, x) in [
            ("p50", figures.p50),
            ("p99", figures.p99),
            ("p999", figures.p999),
            ("max", figures.max),
        ] {
            let x = finite(&format!("{name}.{p}"), x);
            assert!(x > 0.0, "{name}.{p} = {x}");
        }
    }
    finite("ratio_p99_vs_floor", report.ratio_p99_vs_floor);
    finite("naive_ratio_p99_vs_floor", report.naive_ratio_p99_vs_floor);
    assert_eq!(report.joints, 2);
    assert!(report.plant_ticks >= 900, "{} ticks", report.plant_ticks);
    let cpu = |key: &str| {
        finite(
            &format!("cpu_s_per_s.{key}"),
            report.cpu_s_per_s.get(key).copied().flatten(),
        )
    };
    for process in ["sim-plant", "J1", "J2"] {
        assert!(cpu(process) >= 0.0);
        assert!(
            report.rss_kib.get(process).copied().flatten().unwrap_or(0) > 0,
            "rss {process}"
        );
        assert!(
            report.hwm_kib.get(process).copied().flatten().unwrap_or(0) > 0,
            "hwm {process}"
        );
        assert!(report.agents.contains_key(process) || process == "sim-plant");
    }
    // Timed by the plant's own announcement, not by a status that may not get through.
    assert_eq!(report.measured_from, "announcement");
    let window_s = finite("measured_wall_s", Some(report.measured_wall_s));
    assert!(window_s > 0.3 && window_s <= 1.0, "window {window_s} s");
    for key in [ALL_AGENTS, PER_AGENT_MEAN, ALL_PROCESSES] {
        cpu(key);
    }
    finite("load_before.one", Some(report.load_before.one));
    finite("load_after.one", Some(report.load_after.one));
    for joint in ["J1", "J2"] {
        assert!(report.agents[joint].samples > 0, "{joint}: no samples");
    }
    // The counts (late_periods, missed_periods, plant_late_commands, plant_overruns) are
    // there, whatever their value on a loaded machine: the typed read proves it.

    // The topology floor: two echoes, no supervisor-like process (the rig has none).
    let floor = report.topology_floor.expect("no topology floor");
    assert_eq!(floor.joints, 2);
    assert!(floor.supervisor_hz.is_none() && floor.supervisor.is_none());
    assert_eq!(floor.replies + floor.missed, 2 * floor.ticks, "{floor:?}");
    finite("topology latency p99", floor.latency_us.p99);
    finite("ratio_p99_vs_topology", report.ratio_p99_vs_topology);
    finite("late_per_mille", Some(report.late_per_mille));
    finite("topology_late_per_mille", report.topology_late_per_mille);
    // Every process logged the transports it opened (zenoh's debug line, read by name).
    for process in ["sim-plant", "J1", "J2"] {
        assert!(
            report.transports[process].opened > 0,
            "{:?}",
            report.transports
        );
        assert_eq!(report.transports[process].lowlatency, 0);
    }
    assert!(report.deployment.is_none());
}

/// `--supervised --deployment`, briefly: the six processes of the arm, the topology floor
/// with its supervisor-like process, and the deployment's run (transit per key, two
/// e-stops with their resets, J4 killed). Checks that every figure is there.
#[test]
fn bench_loop_supervised_reports_the_deployment_figures() {
    binary("sim-plant");
    binary("joint-agent");
    binary("supervisor");
    let out = Command::new(env!("CARGO_BIN_EXE_exo-lab"))
        .args([
            "bench-loop",
            "--joints",
            "4",
            "--supervised",
            "--deployment",
        ])
        .args([
            "--estops",
            "2",
            "--duration",
            "1",
            "--baseline-duration",
            "0.5",
        ])
        .arg("--json")
        .output()
        .expect("running exo-lab bench-loop");
    let stderr = String::from_utf8_lossy(&out.stderr);
    eprintln!("{stderr}");
    assert!(out.status.success(), "bench-loop failed: {stderr}");
    let report: BenchReport = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report.settings["supervised"], "true");
    let floor = report.topology_floor.expect("no topology floor");
    assert_eq!(floor.joints, 4);
    assert_eq!(floor.supervisor_hz, Some(250.0));
    let states = floor
        .states_received
        .expect("the supervisor-like process's states");
    assert!(states > 0 && floor.setpoints_received > 0, "{floor:?}");
    finite(
        "state one-way p99",
        floor.state_latency_us.and_then(|f| f.p99),
    );
    assert!(report.transports.contains_key("supervisor"));
    let d = report.deployment.expect("no deployment figures");
    assert_eq!(d.killed, "J4");
    // The killed agent prints no summary; the three others time their setpoints.
    for joint in ["J1", "J2", "J3"] {
        let f = d.setpoint_to_agent_us[joint];
        assert!(f.count > 0, "{joint}: {f:?}");
        finite("setpoint p99", f.p99_us);
        finite("sensor p99", d.sensor_to_agent_us[joint].p99_us);
    }
    finite(
        "state to supervisor p99",
        d.state_to_supervisor_us.and_then(|f| f.p99_us),
    );
    finite(
        "command to plant p99",
        d.command_to_plant_us.and_then(|f| f.p99_us),
    );
    assert_eq!(d.estop_to_torque_off_ms.len(), 2);
    assert_eq!(d.estop_ms.timed_out, 0, "{d:?}");
    let estop = finite("e-stop p99", d.estop_ms.p99);
    assert!(estop > 0.0 && estop < 1000.0);
    finite("kill to token gone", d.kill_to_token_gone_ms);
    let kill = finite("kill to stop command", d.kill_to_stop_command_ms);
    assert!(kill > 0.0);
    finite("kill to joints stopped", d.kill_to_joints_stopped_periods);
}
