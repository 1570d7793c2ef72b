//! `exo-lab reproduce` as a user runs it: every file written, the metrics under their
//! stable names, and the report's figures equal to an independent run of the same
//! scenario (the report is computed, never typed in).

#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;
use std::process::Command;

use joint_agent::Law;
use protocol::SystemConfig;
use rehabexos_tests::study::{RunSpec, States, run};
use serde::Deserialize;

// The parts of `metrics.json` this test reads. The file is written by
// `rehabexos_tests::reproduce::metrics` as a JSON value (no typed document to share), so
// its shape is stated here, by field.

/// `identification` (and `exo-lab identify --json`): the estimate and its errors.
#[derive(Debug, Deserialize)]
struct IdentificationFigures {
    natural_frequency_hz: f64,
    c_nms_per_rad: f64,
    #[serde(default)]
    k_nm_per_rad: Option<f64>,
    #[serde(default)]
    frequency_error_pct: Option<f64>,
    #[serde(default)]
    damping_error_pct: Option<f64>,
}

/// One run's error figures.
#[derive(Debug, Deserialize)]
struct RunFigures {
    max_abs_error_nm: f64,
    rms_error_nm: f64,
}

#[derive(Debug, Deserialize)]
struct ExactEstimated {
    exact: RunFigures,
    estimated: RunFigures,
}

#[derive(Debug, Deserialize)]
struct Fig8 {
    jtf1: RunFigures,
}

#[derive(Debug, Deserialize)]
struct Improved {
    q1: f64,
    v: f64,
}

#[derive(Debug, Deserialize)]
struct Beyond {
    improved: Improved,
    goal_fig7_factor_2: bool,
    goal_fig8_factor_2: bool,
    goal_peak_within_10pct: bool,
    goal_stable_with_one_period_delay: bool,
}

#[derive(Debug, Deserialize)]
struct InteractionFigures {
    max_abs_interaction_error_nm: f64,
}

#[derive(Debug, Deserialize)]
struct Way {
    shaping: String,
    metrics: InteractionFigures,
}

#[derive(Debug, Deserialize)]
struct FilterCase {
    law: String,
    filter: String,
    delay_periods: usize,
    derived_link_angle: bool,
    fig7: RunFigures,
}

#[derive(Debug, Deserialize)]
struct SensorValuePoint {
    motor_counts_per_rev: Option<f64>,
    link_counts_per_rev: Option<f64>,
    agent_filter: joint_agent::sensor_value::EstimateSpread,
    per_sample_v: joint_agent::sensor_value::EstimateSpread,
    alone_agent_filter: joint_agent::sensor_value::EstimateSpread,
    alone_per_sample_v: joint_agent::sensor_value::EstimateSpread,
}

#[derive(Debug, Deserialize)]
struct Deflection {
    cases: Vec<FilterCase>,
    fig7_factor: f64,
    fig8_factor: f64,
    sensor_value: Vec<SensorValuePoint>,
}

#[derive(Debug, Deserialize)]
struct Metrics {
    deflection: Deflection,
    /// The library's own document (it reads back as what it wrote).
    lost_samples: rehabexos_tests::reproduce::lossy::LostSamplesStudy,
    identification: IdentificationFigures,
    /// By law name.
    fig7: BTreeMap<String, ExactEstimated>,
    fig8: Fig8,
    beyond: Beyond,
    three_ways: Vec<Way>,
}

#[test]
fn reproduce_writes_the_report_and_its_figures_come_from_the_runs() {
    let dir = std::env::temp_dir().join(format!("rehabexos-reproduce-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = Command::new(env!("CARGO_BIN_EXE_exo-lab"))
        .args(["reproduce", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    for study in [
        "identification",
        "fig7",
        "fig8",
        "tuning",
        "delay-margin",
        "robustness",
        "beyond",
        "deflection",
        "transparency",
        "gain-schedule",
        "lost-samples",
    ] {
        assert!(
            stderr.contains(&format!("{study}: done")),
            "no progress line for {study}: {stderr}"
        );
    }
    for png in [
        "identification_bode.png",
        "fig7_error_exact.png",
        "fig7_error_estimated.png",
        "fig8_tau_s.png",
        "fig8_tau_l.png",
        "fig8_error.png",
        "fig8_tau_m.png",
        "tuning_q1.png",
        "tuning_q2_over_q1.png",
        "tuning_v_over_w.png",
        "delay_fig7.png",
        "delay_fig8.png",
        "robustness_jl.png",
        "robustness_k.png",
        "deflection_fig7_error.png",
        "deflection_stiffness.png",
        "schedule_j1_inertia.png",
        "schedule_j1_tau_l.png",
        "lost_samples_j4.png",
    ] {
        let bytes = std::fs::read(dir.join(png)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{png}");
    }
    let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
    let text = std::fs::read_to_string(dir.join("metrics.json")).unwrap();
    let m: Metrics = serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("metrics.json does not read as its figures: {e}\n{text}"));
    let id = &m.identification;
    for (key, v) in [
        ("natural_frequency_hz", Some(id.natural_frequency_hz)),
        ("c_nms_per_rad", Some(id.c_nms_per_rad)),
        ("k_nm_per_rad", id.k_nm_per_rad),
    ] {
        let v = v.unwrap_or_else(|| panic!("no {key}"));
        assert!(v.is_finite() && v > 0.0, "{key}: {v}");
    }
    assert!(id.frequency_error_pct.unwrap().abs() < 2.0);
    assert!(id.damping_error_pct.unwrap().abs() < 10.0);

    // The same runs, made here independently, give the report's numbers.
    let config = SystemConfig::embedded().unwrap();
    for law in [Law::Jtf1, Law::Jtf2, Law::Jtf3, Law::LqgHi] {
        for (states, name) in [(States::Exact, "exact"), (States::Estimated, "estimated")] {
            let mut spec = RunSpec::new("fig7", law);
            spec.states = states;
            let r = run(&spec, &config).unwrap();
            let both = &m.fig7[law.name()];
            let figures = if states == States::Exact {
                &both.exact
            } else {
                &both.estimated
            };
            let got = figures.max_abs_error_nm;
            assert_eq!(
                got,
                r.metrics.max_abs_error_nm,
                "fig7 {} {name}",
                law.name()
            );
            assert_eq!(figures.rms_error_nm, r.metrics.rms_error_nm);
            assert!(
                report.contains(&format!("{:.3}", r.metrics.max_abs_error_nm)),
                "report lacks fig7 {} {name} = {:.3}",
                law.name(),
                r.metrics.max_abs_error_nm
            );
        }
    }
    // The deflection filter's section: its case is this run, and its factors are
    // computed from its cases.
    let mut spec = RunSpec::new("fig7", Law::LqgHi);
    spec.filter = joint_agent::Filter::Deflection;
    let r = run(&spec, &config).unwrap();
    let d = &m.deflection;
    let case = d
        .cases
        .iter()
        .find(|c| {
            c.law == "lqg-hi"
                && c.filter == "deflection"
                && c.delay_periods == 0
                && !c.derived_link_angle
        })
        .unwrap();
    assert_eq!(case.fig7.max_abs_error_nm, r.metrics.max_abs_error_nm);
    let jtf1 = d.cases.iter().find(|c| c.law == "jtf1").unwrap();
    assert_eq!(
        d.fig7_factor,
        jtf1.fig7.max_abs_error_nm / case.fig7.max_abs_error_nm
    );
    assert!(d.fig7_factor >= 2.0 && d.fig8_factor >= 2.0, "{d:?}");
    assert!(report.contains("## The deflection filter"));
    // What each reading adds: the rig's motor encoder alone narrows the agent's torque
    // estimate by under 10 % at every motor-side disturbance shown (a faster filter's by
    // under 2 %); with the link encoder beside it (the deflection) by more than 5x.
    let ag1 = config.actuator("ag1").unwrap();
    let rig_counts = f64::from(ag1.encoder_pulses_per_rev) * ag1.gear_ratio;
    let rig_motor: Vec<_> = d
        .sensor_value
        .iter()
        .filter(|p| p.motor_counts_per_rev == Some(rig_counts) && p.link_counts_per_rev.is_none())
        .collect();
    assert_eq!(rig_motor.len(), 3, "{:?}", d.sensor_value);
    for p in &rig_motor {
        let agent = p.agent_filter.tau_s_nm / p.alone_agent_filter.tau_s_nm;
        let faster = p.per_sample_v.tau_s_nm / p.alone_per_sample_v.tau_s_nm;
        assert!((0.90..=1.0).contains(&agent), "{p:?}");
        assert!((0.98..=1.0).contains(&faster), "{p:?}");
    }
    let both = d
        .sensor_value
        .iter()
        .find(|p| p.link_counts_per_rev.is_some())
        .unwrap();
    assert!(
        both.agent_filter.tau_s_nm < 0.2 * both.alone_agent_filter.tau_s_nm,
        "{both:?}"
    );
    assert!(
        both.per_sample_v.tau_s_nm < 0.2 * both.alone_per_sample_v.tau_s_nm,
        "{both:?}"
    );
    assert!(report.contains("**What each reading adds to the estimate**"));
    assert!(report.contains("## The arm's transparency"));
    // The lost samples' section: no joint leaves its range or reaches its torque limit
    // at any k, with the fallback or with the design alone (on the actuators' tuning the
    // design alone left its range at every 5th sample; J3's and J4's own tuning holds it).
    assert!(report.contains("## Lost samples and delay"));
    let lossy = &m.lost_samples.cases;
    assert_eq!(lossy.len(), 5);
    for case in lossy {
        for j in case.with_fallback.iter().chain(&case.design_alone) {
            assert!(
                j.out_of_range_tick.is_none() && j.torque_limited_steps == 0,
                "{case:?}"
            );
        }
    }
    // The gain schedule's section: its scheduled lockstep run is this one.
    assert!(report.contains("## Gain scheduling on the pose"));
    let scheduled = rehabexos_tests::reproduce::studies::schedule_run(
        &config,
        protocol::Pacing::Lockstep,
        true,
        0,
    )
    .unwrap();
    let j1 = format!("{:.3}", scheduled.joints[0].rms_tau_l_nm);
    assert!(
        report.contains(&format!("| lockstep | scheduled | {j1} |")),
        "report lacks the scheduled J1 rms tau_l {j1}"
    );
    let r = run(&RunSpec::new("fig8", Law::Jtf1), &config).unwrap();
    assert_eq!(m.fig8.jtf1.max_abs_error_nm, r.metrics.max_abs_error_nm);
    // The improved design the report judges is the configured one.
    let hi = config.actuator("ag1").unwrap().lqg_hi_tuning.unwrap();
    assert_eq!(m.beyond.improved.q1, hi.q1);
    assert_eq!(m.beyond.improved.v, hi.disturbance_variance_nm2_per_s);
    // The goals are judged (the typed read needs each of them).
    let b = &m.beyond;
    eprintln!(
        "goals: fig7 x2 {}, fig8 x2 {}, peak 10% {}, one period of delay {}",
        b.goal_fig7_factor_2,
        b.goal_fig8_factor_2,
        b.goal_peak_within_10pct,
        b.goal_stable_with_one_period_delay
    );
    // The paper's refinement with a handle force sensor: its outer loop reduces the
    // interaction-torque error the simple law leaves (the link's inertia, friction).
    let ways = &m.three_ways;
    let err = |name: &str| {
        ways.iter()
            .find(|w| w.shaping.starts_with(name))
            .unwrap()
            .metrics
            .max_abs_interaction_error_nm
    };
    assert!(
        err("interaction-loop k = 3") < 0.5 * err("simple"),
        "{ways:?}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn identify_reads_a_recording_and_refuses_a_broken_one() {
    let dir = std::env::temp_dir().join(format!("rehabexos-identify-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // A recording of the simulated rig, written as a user's CSV.
    let config = SystemConfig::embedded().unwrap();
    let (rec, truth, _) = rehabexos_tests::reproduce::identification::simulate(
        &config,
        7,
        &rehabexos_tests::reproduce::identification::STUDY_CHIRP,
        1e-3,
    )
    .unwrap();
    let mut csv = String::from("time_s,tau_m_nm,tau_s_nm\n");
    for (i, (u, y)) in rec.tau_m_nm.iter().zip(&rec.tau_s_nm).enumerate() {
        csv.push_str(&format!("{},{u},{y}\n", i as f64 * 1e-3));
    }
    let path = dir.join("rig.csv");
    std::fs::write(&path, csv).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_exo-lab"))
        .args(["identify", "--json", "--csv"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: IdentificationFigures = serde_json::from_slice(&out.stdout).unwrap();
    let f = v.natural_frequency_hz;
    assert!(
        (f - truth.natural_frequency_hz).abs() / truth.natural_frequency_hz < 0.02,
        "{f}"
    );
    let c = v.c_nms_per_rad;
    assert!(
        (c - truth.c_nms_per_rad).abs() / truth.c_nms_per_rad < 0.10,
        "{c}"
    );

    let bad = dir.join("bad.csv");
    std::fs::write(&bad, "time_s,tau_m_nm,tau_s_nm\n0,1,2\n0.001,1,oops\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_exo-lab"))
        .args(["identify", "--csv"])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("line 3") && err.contains("tau_s_nm"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
