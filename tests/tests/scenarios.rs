//! The paper's scenarios as studies run them: the real plant and agent nodes on the
//! in-memory driver (`rehabexos_tests::study`), no network.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use joint_agent::DesignKind;
use joint_agent::analysis::{StateSource, closed_loop_radius};
use joint_agent::{JointModel, Law};
use protocol::SystemConfig;
use rehabexos_tests::study::{RunSpec, ScenarioFigures, States, TraceRow, measure, run};
use sim_plant::scenario::FIG8_UNMODELLED_FRICTION;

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
    let regulator = rehabexos_tests::study::regulator(&spec, actuator, false).unwrap();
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
    let actuator = config.actuator("ag1").unwrap();
    let spec = RunSpec::new("fig8", Law::Jtf1);
    let result = run(&spec, &config).unwrap();
    let m = result.metrics;
    eprintln!("fig8: {m:?}");
    assert!(!m.diverged);
    // W = 0.12 Nm^2: three standard deviations of the sensor noise is 1.04 Nm.
    let three_sigma_nm = 3.0 * actuator.sensor_noise_variance_nm2.sqrt();
    assert!(m.max_abs_error_nm < three_sigma_nm, "{m:?}");

    // d^ lumps in the friction error the controller's model makes, times Jl/Jm (at worst
    // the unmodelled Coulomb fraction and viscous term at the run's peak speed), and
    // may carry the three sigma of sensor noise the tracking is held to.
    let (friction_scale, extra_viscous_nms_per_rad) = FIG8_UNMODELLED_FRICTION;
    let coulomb_nm = actuator.friction.as_ref().unwrap().coulomb_nm;
    let peak_speed_rad_per_s = result
        .trace
        .windows(2)
        .map(|w| ((w[1].theta_l_rad - w[0].theta_l_rad) / spec.period_s).abs())
        .fold(0.0, f64::max);
    let friction_error_nm = actuator.jl_kg_m2 / actuator.jm_kg_m2
        * ((friction_scale - 1.0) * coulomb_nm + extra_viscous_nms_per_rad * peak_speed_rad_per_s);
    let bound_nm = friction_error_nm + three_sigma_nm;
    let peak_user_nm = result
        .trace
        .iter()
        .map(|r| r.tau_lg_nm.abs())
        .fold(0.0, f64::max);
    eprintln!(
        "fig8 estimate: error {:.3} Nm against {bound_nm:.3} Nm ({friction_error_nm:.3} friction \
         at {peak_speed_rad_per_s:.3} rad/s); the user's peak {peak_user_nm:.2} Nm",
        m.max_abs_tau_l_estimate_error_nm
    );
    // A zero estimate must fail the bound, or the bound says nothing about d^.
    assert!(
        peak_user_nm > bound_nm,
        "the user hardly pushed: {peak_user_nm} Nm"
    );
    assert!(m.max_abs_tau_l_estimate_error_nm < bound_nm, "{m:?}");

    // Below the limit: the drive never saturated, so the tracking above is the law's.
    assert!(
        m.peak_motor_torque_nm < actuator.motor_torque_max_nm,
        "{m:?}"
    );
}

#[test]
fn the_continuous_design_run_naively_is_available_for_comparison() {
    let config = config();
    let mut spec = RunSpec::new("fig7", Law::Jtf1);
    spec.design = DesignKind::Continuous;
    let m = run(&spec, &config).unwrap().metrics;
    assert!(!m.diverged);
    // The naive regulator really is the one that ran, not the discrete design again.
    let discrete = run(&RunSpec::new("fig7", Law::Jtf1), &config)
        .unwrap()
        .metrics;
    eprintln!(
        "fig7 JTF1 max |e|: continuous gains {:.4} Nm, discrete design {:.4} Nm",
        m.max_abs_error_nm, discrete.max_abs_error_nm
    );
    assert_ne!(m.max_abs_error_nm, discrete.max_abs_error_nm);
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
    let v: ScenarioFigures = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "the output does not read as the scenario's figures: {e}\n{}",
            String::from_utf8_lossy(&out.stdout)
        )
    });
    let text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(text.lines().count(), 10_001);
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some(TraceRow::CSV_HEADER));
    let rows: Vec<TraceRow> = lines.map(parse_trace_row).collect();

    // The figures printed are those of the run the flags ask for, and of the trace
    // written: the same run in this process, and the metrics recomputed from the CSV, agree.
    let mut spec = RunSpec::new("fig7", Law::Jtf2);
    spec.states = States::Exact;
    let config = config();
    let direct = run(&spec, &config).unwrap().metrics;
    let from_csv = measure(&rows, spec.metrics_from_s, false);
    let default = run(&RunSpec::new("fig7", Law::Jtf1), &config)
        .unwrap()
        .metrics;
    assert_ne!(direct.max_abs_error_nm, default.max_abs_error_nm);
    for (key, printed, expected) in [
        (
            "max_abs_error_nm",
            v.max_abs_error_nm,
            direct.max_abs_error_nm,
        ),
        ("rms_error_nm", v.rms_error_nm, direct.rms_error_nm),
        (
            "peak_motor_torque_nm",
            v.peak_motor_torque_nm,
            direct.peak_motor_torque_nm,
        ),
        (
            "max_abs_tau_l_estimate_error_nm",
            v.max_abs_tau_l_estimate_error_nm,
            direct.max_abs_tau_l_estimate_error_nm,
        ),
    ] {
        // serde_json's default float parsing may land one unit in the last place off.
        let ulps = 4.0 * f64::EPSILON * expected.abs();
        assert!(
            (printed - expected).abs() <= ulps,
            "{key}: {printed} vs {expected}"
        );
    }
    assert_eq!(v.ticks, direct.ticks);
    assert!(!v.diverged);
    assert_eq!(from_csv, direct);
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_exo-lab"))
        .args(["scenario", "fig9"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("fig9"));
    std::fs::remove_dir_all(&dir).ok();
}

/// One line of `exo-lab scenario --csv`, in [`TraceRow::CSV_HEADER`] order.
fn parse_trace_row(line: &str) -> TraceRow {
    let f: Vec<f64> = line.split(',').map(|x| x.parse().unwrap()).collect();
    assert_eq!(f.len(), 12, "{line}");
    TraceRow {
        time_s: f[0],
        tau_s_d_nm: f[1],
        tau_s_nm: f[2],
        tau_s_measured_nm: f[3],
        tau_s_hat_nm: f[4],
        disturbance_hat_nm: f[5],
        tau_lg_nm: f[6],
        tau_m_nm: f[7],
        theta_l_rad: f[8],
        error_nm: f[9],
        tau_l_d_nm: f[10],
        tau_l_nm: f[11],
    }
}
