//! `exo-lab bench-loop` end to end, briefly: the floor, both ping-pongs and a two-joint
//! system run of one second, as real processes on free loopback ports. Checks that the
//! report is complete (finite figures, samples counted), not how fast anything is: speed
//! is the benchmark's to report, not a test's to assert.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;
use std::time::{Duration, Instant};

use rehabexos_tests::procs::binary;

fn finite(value: &serde_json::Value, path: &str) -> f64 {
    let mut v = value;
    for key in path.split('.') {
        v = &v[key];
    }
    let x = v
        .as_f64()
        .unwrap_or_else(|| panic!("{path} is not a number: {v}"));
    assert!(x.is_finite(), "{path} = {x}");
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
    let report: serde_json::Value =
        serde_json::from_slice(&out.stdout).expect("the report is JSON");
    for figures in ["latency_us", "floor_us", "naive_us", "project_us"] {
        assert!(
            report[figures]["count"].as_u64().unwrap() > 0,
            "{figures}: no samples"
        );
        for p in ["p50", "p99", "p999", "max"] {
            let x = finite(&report, &format!("{figures}.{p}"));
            assert!(x > 0.0, "{figures}.{p} = {x}");
        }
    }
    finite(&report, "ratio_p99_vs_floor");
    finite(&report, "naive_ratio_p99_vs_floor");
    assert_eq!(report["joints"], 2);
    assert!(report["plant_ticks"].as_u64().unwrap() >= 900);
    for process in ["sim-plant", "J1", "J2"] {
        let cpu = finite(&report, &format!("cpu_s_per_s.{process}"));
        assert!(cpu >= 0.0);
        assert!(report["rss_kib"][process].as_u64().unwrap() > 0);
        assert!(report["hwm_kib"][process].as_u64().unwrap() > 0);
        assert!(report["agents"].get(process).is_some() || process == "sim-plant");
    }
    // Timed by the plant's own announcement, not by a status that may not get through.
    assert_eq!(report["measured_from"], "announcement");
    let window_s = finite(&report, "measured_wall_s");
    assert!(window_s > 0.3 && window_s <= 1.0, "window {window_s} s");
    for key in ["agents_total", "agent_mean", "total"] {
        finite(&report, &format!("cpu_s_per_s.{key}"));
    }
    for when in ["load_before", "load_after"] {
        finite(&report, &format!("{when}.one"));
    }
    for joint in ["J1", "J2"] {
        assert!(report["agents"][joint]["samples"].as_u64().unwrap() > 0);
    }
    // Counts are there, whatever their value on a loaded machine.
    for key in [
        "late_periods",
        "missed_periods",
        "plant_late_commands",
        "plant_overruns",
    ] {
        assert!(report[key].as_u64().is_some(), "{key}");
    }
}
