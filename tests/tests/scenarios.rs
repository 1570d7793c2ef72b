//! In-process scenarios: the real regulator against the real plant, no network.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use joint_agent::analysis::{StateSource, closed_loop_radius};
use joint_agent::{JointModel, Law};
use protocol::SystemConfig;
use rehabexos_tests::inprocess::{DesignKind, RunSpec, States, run};

fn config() -> SystemConfig {
    SystemConfig::embedded().unwrap()
}

#[test]
fn fig7_jtf1_beats_jtf2_and_jtf3_with_exact_and_estimated_states() {
    let config = config();
    for states in [States::Exact, States::Estimated] {
        let max_error = |law: Law| {
            let mut spec = RunSpec::new("fig7", law);
            spec.states = states;
            let m = run(&spec, &config).unwrap().metrics;
            assert!(!m.diverged, "{law:?} {states:?} diverged");
            m.max_abs_error_nm
        };
        let (e1, e2, e3) = (
            max_error(Law::Jtf1),
            max_error(Law::Jtf2),
            max_error(Law::Jtf3),
        );
        eprintln!("fig7 {states:?}: JTF1 {e1:.3}, JTF2 {e2:.3}, JTF3 {e3:.3} Nm");
        assert!(
            e1 < e2 && e1 < e3,
            "{states:?}: JTF1 {e1}, JTF2 {e2}, JTF3 {e3}"
        );
    }
}

/// The smallest and largest inertia each AG1 joint's link presents over a grid of poses
/// within the URDF's limits (the diagonal of M(q)).
fn ag1_link_inertia_range() -> (f64, f64) {
    let arm = arm_model::ArmModel::embedded_right_arm().unwrap();
    let n = arm.dof();
    let limits: Vec<_> = (0..n).map(|i| arm.joint_limits(i)).collect();
    let steps: usize = 5;
    let mut lo = f64::INFINITY;
    let mut hi: f64 = 0.0;
    let mut q = vec![0.0; n];
    let total = steps.pow(4);
    for idx in 0..total {
        let mut rem = idx;
        for (j, qj) in q.iter_mut().enumerate().take(4) {
            let s = rem % steps;
            rem /= steps;
            let l = &limits[j];
            *qj = l.lower_rad + (l.upper_rad - l.lower_rad) * s as f64 / (steps - 1) as f64;
        }
        let m = arm.mass_matrix(&q);
        for name in ["J1", "J2", "J4"] {
            let i = arm.joint_index(name).unwrap();
            lo = lo.min(m[(i, i)]);
            hi = hi.max(m[(i, i)]);
        }
    }
    (lo, hi)
}

#[test]
fn kalman_loop_stays_stable_across_the_arms_link_inertia() {
    let config = config();
    let (lo, hi) = ag1_link_inertia_range();
    eprintln!("AG1 link inertia over the arm's poses: {lo:.3} .. {hi:.3} kg m^2");
    assert!(lo < 0.7 && hi > 0.7);
    let actuator = config.actuator("ag1").unwrap();
    let spec = RunSpec::new("rig-pulse", Law::Jtf1);
    let regulator = rehabexos_tests::inprocess::build_regulator(&spec, actuator, false).unwrap();
    // Linear analysis over a fine sweep, both designs' observers fed the sensor.
    for i in 0..=40 {
        let jl = lo + (hi - lo) * i as f64 / 40.0;
        let plant = JointModel::new(
            actuator.jm_kg_m2,
            jl,
            actuator.k_nm_per_rad,
            actuator.c_nms_per_rad,
        )
        .unwrap();
        let r = closed_loop_radius(&regulator, &plant, 0, StateSource::Estimated);
        assert!(r < 1.0, "Jl = {jl}: spectral radius {r}");
    }
    // And the nonlinear plant (friction, noise, saturation) at both extremes.
    for jl in [lo, hi] {
        let mut spec = RunSpec::new("rig-pulse", Law::Jtf1);
        spec.jl_scale = jl / actuator.jl_kg_m2;
        let m = run(&spec, &config).unwrap().metrics;
        assert!(!m.diverged && m.max_abs_error_nm < 1.0, "Jl = {jl}: {m:?}");
    }
}

#[test]
fn runs_are_deterministic_bit_for_bit() {
    let config = config();
    let mut spec = RunSpec::new("fig8", Law::Jtf1);
    spec.duration_s = Some(3.0);
    spec.seed = 7;
    let a = run(&spec, &config).unwrap();
    let b = run(&spec, &config).unwrap();
    assert_eq!(a.trace.len(), b.trace.len());
    for (x, y) in a.trace.iter().zip(&b.trace) {
        assert_eq!(x.tau_s_nm.to_bits(), y.tau_s_nm.to_bits());
        assert_eq!(x.tau_m_nm.to_bits(), y.tau_m_nm.to_bits());
        assert_eq!(x.tau_s_measured_nm.to_bits(), y.tau_s_measured_nm.to_bits());
    }
    spec.seed = 8;
    let c = run(&spec, &config).unwrap();
    assert_ne!(
        a.trace[100].tau_s_measured_nm,
        c.trace[100].tau_s_measured_nm
    );
}

#[test]
fn fig8_tracks_within_the_sensor_noise_and_estimates_the_users_torque() {
    let config = config();
    let m = run(&RunSpec::new("fig8", Law::Jtf1), &config)
        .unwrap()
        .metrics;
    eprintln!("fig8: {m:?}");
    assert!(!m.diverged);
    // W = 0.12 Nm^2: three standard deviations of the sensor noise is 1.04 Nm.
    assert!(m.max_abs_error_nm < 3.0 * 0.12f64.sqrt(), "{m:?}");
    assert!(m.max_abs_tau_l_estimate_error_nm.is_finite());
    assert!(m.peak_motor_torque_nm < 200.0);
}

#[test]
fn the_continuous_design_run_naively_is_available_for_comparison() {
    let config = config();
    let mut spec = RunSpec::new("fig7", Law::Jtf1);
    spec.design = DesignKind::Continuous;
    let m = run(&spec, &config).unwrap().metrics;
    assert!(!m.diverged);
}

#[test]
fn exo_lab_prints_json_metrics_and_a_csv_trace() {
    let dir = std::env::temp_dir().join(format!("exo-lab-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let csv = dir.join("trace.csv");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_exo-lab"))
        .args([
            "scenario", "fig7", "--law", "jtf2", "--states", "exact", "--json", "--csv",
        ])
        .arg(&csv)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in [
        "max_abs_error_nm",
        "rms_error_nm",
        "peak_motor_torque_nm",
        "max_abs_tau_l_estimate_error_nm",
    ] {
        assert!(v[key].as_f64().unwrap().is_finite(), "{key}");
    }
    let text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(text.lines().count(), 10_001);
    assert!(text.starts_with("time_s,tau_s_d_nm,"));
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_exo-lab"))
        .args(["scenario", "fig9"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("fig9"));
    std::fs::remove_dir_all(&dir).ok();
}
