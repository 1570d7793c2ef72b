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
}
