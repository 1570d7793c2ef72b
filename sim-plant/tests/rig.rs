//! The single-joint test rig against the analytic two-mass model (docs/control.md
//! section 1).

// Tests fail loudly on a broken fixture; that is what unwrap is for here.
#![allow(clippy::unwrap_used)]

use protocol::{ActuatorConfig, SystemConfig};
use sim_plant::{
    FlexibleJointParams, HumanGrip, LinkScript, Motion, ParamMismatch, Plant, PlantOptions,
    PlantSample, Profile,
};

const PERIOD_S: f64 = 1e-3;
const JL_KG_M2: f64 = 0.7;

fn ag1() -> ActuatorConfig {
    SystemConfig::embedded()
        .unwrap()
        .actuator("ag1")
        .unwrap()
        .clone()
}

fn ag1_params() -> FlexibleJointParams {
    FlexibleJointParams::from_actuator(&ag1(), &ParamMismatch::default()).unwrap()
}

fn ideal_rig(options: PlantOptions) -> Plant {
    Plant::rig(
        ag1_params().without_friction().without_noise(),
        JL_KG_M2,
        options,
    )
    .unwrap()
}

fn run(plant: &mut Plant, steps: usize, tau_m: impl Fn(f64) -> f64) -> Vec<PlantSample> {
    (0..steps)
        .map(|_| {
            let t = plant.time_s();
            plant.step(&[tau_m(t)], PERIOD_S).unwrap().clone()
        })
        .collect()
}

/// Zero-crossing times (either direction), linearly interpolated.
fn zero_crossings(t: &[f64], y: &[f64]) -> Vec<f64> {
    (1..y.len())
        .filter(|&i| (y[i - 1] < 0.0) != (y[i] < 0.0))
        .map(|i| t[i - 1] + (t[i] - t[i - 1]) * y[i - 1] / (y[i - 1] - y[i]))
        .collect()
}

/// Local maxima of `y`, refined by a parabola through the three samples around each.
fn peaks(t: &[f64], y: &[f64]) -> Vec<(f64, f64)> {
    (1..y.len() - 1)
        .filter(|&i| y[i] > y[i - 1] && y[i] >= y[i + 1] && y[i] > 0.0)
        .map(|i| {
            let (a, b, c) = (y[i - 1], y[i], y[i + 1]);
            let offset = 0.5 * (a - c) / (a - 2.0 * b + c);
            let h = t[i] - t[i - 1];
            (t[i] + offset * h, b - 0.25 * (a - c) * offset)
        })
        .collect()
}

#[test]
fn free_response_matches_the_two_mass_resonance_and_decay() {
    let mut plant = ideal_rig(PlantOptions::default());
    let params = ag1_params();
    // Released from a 50 Nm deflection, motor side at rest, no torque on either side.
    plant
        .set_link_state(0, 50.0 / params.k_nm_per_rad, 0.0)
        .unwrap();
    let samples = run(&mut plant, 600, |_| 0.0);
    let t: Vec<f64> = samples.iter().map(|s| s.time_s).collect();
    let tau_s: Vec<f64> = samples.iter().map(|s| s.truth[0].tau_s_nm).collect();

    let crossings = zero_crossings(&t, &tau_s);
    assert!(crossings.len() > 12, "{} crossings", crossings.len());
    let half_periods = (crossings.len() - 1) as f64;
    let damped_hz = half_periods / (2.0 * (crossings[crossings.len() - 1] - crossings[0]));

    // Log decrement over the first eight cycles (later ones approach rounding).
    let maxima = peaks(&t, &tau_s);
    let cycles = 8;
    let delta = (maxima[0].1 / maxima[cycles].1).ln() / cycles as f64;
    let zeta = delta / (4.0 * std::f64::consts::PI.powi(2) + delta * delta).sqrt();
    let natural_hz = damped_hz / (1.0 - zeta * zeta).sqrt();

    let analytic_natural_hz = params.natural_frequency_hz(JL_KG_M2);
    let analytic_zeta = params.damping_ratio(JL_KG_M2);
    let analytic_damped_hz = analytic_natural_hz * (1.0 - analytic_zeta.powi(2)).sqrt();
    println!(
        "free response: damped {damped_hz:.5} Hz (analytic {analytic_damped_hz:.5}, rel {:+.2e}), \
         natural {natural_hz:.5} Hz (analytic {analytic_natural_hz:.5}, rel {:+.2e}), \
         zeta {zeta:.6} (analytic {analytic_zeta:.6}, rel {:+.2e})",
        damped_hz / analytic_damped_hz - 1.0,
        natural_hz / analytic_natural_hz - 1.0,
        zeta / analytic_zeta - 1.0,
    );
    assert!((analytic_natural_hz - 17.1).abs() < 0.05);
    assert!((damped_hz / analytic_damped_hz - 1.0).abs() < 0.01);
    assert!((natural_hz / analytic_natural_hz - 1.0).abs() < 0.01);
    assert!((zeta / analytic_zeta - 1.0).abs() < 0.05);

    // No external torque: the total angular momentum stays zero.
    for s in &samples {
        let momentum = params.jm_kg_m2 * s.truth[0].omega_m_rad_per_s
            + JL_KG_M2 * s.truth[0].omega_l_rad_per_s;
        assert!(momentum.abs() < 1e-9, "momentum {momentum}");
    }
}

#[test]
fn clamped_link_under_constant_motor_torque_settles_at_minus_tau_m() {
    let mut plant = ideal_rig(PlantOptions::default());
    plant
        .set_script(0, LinkScript::Clamped { theta_l_rad: 0.0 })
        .unwrap();
    let tau_m = 30.0;
    let samples = run(&mut plant, 6000, |_| tau_m);
    let last = samples.last().unwrap();
    // Motor at rest: 0 = tau_m + T, so the sensor reads -tau_m ...
    assert!((last.truth[0].tau_s_nm + tau_m).abs() < 1e-3, "{last:?}");
    assert!((last.sensors[0].tau_s_nm + tau_m).abs() < 1e-3);
    // ... and the clamp supplies tau_l = T to hold the link (Jl thl'' = tau_l - T = 0).
    assert!((last.truth[0].tau_l_nm + tau_m).abs() < 1e-3);
    assert_eq!(last.truth[0].theta_l_rad, 0.0);
    // The motor sits ahead of the link by tau_m / k.
    assert!((last.truth[0].theta_m_rad - tau_m / 6300.0).abs() < 1e-7);
}

#[test]
fn free_link_under_constant_motor_torque_gives_the_jtf2_ratio() {
    let mut plant = ideal_rig(PlantOptions::default());
    let tau_m = 20.0;
    let samples = run(&mut plant, 2000, |_| tau_m);
    let last = samples.last().unwrap();
    // Both masses accelerate together: tau_s = -tau_m Jl / (Jm + Jl), the static
    // feed-forward JTF2 inverts with k4 = 1 + Jm/Jl.
    let expected = -tau_m * JL_KG_M2 / (2.5 + JL_KG_M2);
    assert!(
        (last.truth[0].tau_s_nm - expected).abs() < 1e-3,
        "{} vs {expected}",
        last.truth[0].tau_s_nm
    );
    let alpha = tau_m / (2.5 + JL_KG_M2);
    assert!((last.truth[0].alpha_l_rad_per_s2 - alpha).abs() < 1e-3);
}

#[test]
fn prescribed_motion_is_met_exactly_and_the_motor_still_sees_the_spring() {
    let mut plant = ideal_rig(PlantOptions::default());
    let motion = Motion::fig7();
    plant.set_script(0, LinkScript::Prescribed(motion)).unwrap();
    let samples = run(&mut plant, 5000, |_| 0.0);
    let params = ag1_params();
    for s in &samples {
        let k = motion.at(s.time_s);
        let truth = &s.truth[0];
        assert_eq!(truth.theta_l_rad, k.theta_rad);
        assert_eq!(truth.omega_l_rad_per_s, k.omega_rad_per_s);
        assert_eq!(truth.alpha_l_rad_per_s2, k.alpha_rad_per_s2);
        // The environment's torque closes the link equation: Jl thl'' = tau_l - T.
        let residual = JL_KG_M2 * truth.alpha_l_rad_per_s2 - (truth.tau_l_nm - truth.tau_joint_nm);
        assert!(residual.abs() < 1e-9, "residual {residual}");
        // The link-angle measurement is the truth to within one count.
        let step = params.encoder.link_step_rad();
        assert!((s.sensors[0].theta_l_rad - k.theta_rad).abs() <= step);
    }
    // Steady state (start-up transient decays at c / 2Jm = 2.4/s): the motor is a mass on
    // the joint's spring-damper, so tau_s / thl = k Jm s^2 / (Jm s^2 + c s + k) at 1 Hz.
    let w = std::f64::consts::TAU;
    let (k, c, jm) = (params.k_nm_per_rad, params.c_nms_per_rad, params.jm_kg_m2);
    let denominator = ((k - jm * w * w).powi(2) + (c * w).powi(2)).sqrt();
    let expected_amplitude = k * jm * w * w * 20f64.to_radians() / denominator;
    let measured_amplitude = samples[4000..]
        .iter()
        .map(|s| s.truth[0].tau_s_nm.abs())
        .fold(0.0, f64::max);
    println!(
        "prescribed: tau_s amplitude {measured_amplitude:.4} Nm, analytic {expected_amplitude:.4}"
    );
    assert!((measured_amplitude / expected_amplitude - 1.0).abs() < 0.005);
}

#[test]
fn sensor_saturates_at_its_range_and_the_hub_meets_its_stop() {
    let mut plant = Plant::rig(
        ag1_params().without_friction(),
        JL_KG_M2,
        PlantOptions::default(),
    )
    .unwrap();
    plant
        .set_script(0, LinkScript::Clamped { theta_l_rad: 0.0 })
        .unwrap();
    let tau_m = 150.0;
    let samples = run(&mut plant, 6000, |_| tau_m);
    let last = samples.last().unwrap();
    let truth = &last.truth[0];
    assert!((truth.tau_joint_nm + tau_m).abs() < 1e-3, "{truth:?}");
    // The flexure deflects a little past the stop: 120 Nm plus 30 Nm over 20 k.
    let deflection = truth.theta_l_rad - truth.theta_m_rad;
    let expected = -(120.0 / 6300.0 + 30.0 / (20.0 * 6300.0));
    assert!(
        (deflection - expected).abs() < 1e-8,
        "{deflection} vs {expected}"
    );
    assert!(deflection.abs() < tau_m / 6300.0);
    assert!((truth.tau_s_nm + 121.5).abs() < 1e-3);
    // Readings saturate at the range (noise included: the truth is far past it).
    for s in &samples[5000..] {
        assert_eq!(s.sensors[0].tau_s_nm, -120.0);
    }
}

#[test]
fn motor_command_is_clamped_to_the_drive_limit() {
    let mut plant = ideal_rig(PlantOptions::default());
    plant
        .set_script(0, LinkScript::Clamped { theta_l_rad: 0.0 })
        .unwrap();
    let s = plant.step(&[-500.0], PERIOD_S).unwrap();
    assert_eq!(s.truth[0].tau_m_cmd_nm, -500.0);
    assert_eq!(s.truth[0].tau_m_nm, -200.0);
}

#[test]
fn encoder_reports_whole_counts_and_a_difference_velocity() {
    let mut plant = ideal_rig(PlantOptions::default());
    let params = ag1_params();
    let count_rad = std::f64::consts::TAU / (5000.0 * 100.0);
    assert_eq!(params.encoder.motor_step_rad(), count_rad);
    for theta in [0.0, 1e-7, count_rad, 0.1234567, -0.1234567, -1e-9, 2.5] {
        plant.set_link_state(0, theta, 0.0).unwrap();
        plant.set_motor_state(0, theta, 0.0).unwrap();
        let s = plant.sample().sensors[0];
        assert_eq!(s.theta_m_rad, s.encoder_count as f64 * count_rad);
        assert!(
            s.theta_m_rad <= theta && theta - s.theta_m_rad < count_rad,
            "{theta}"
        );
        assert_eq!(s.omega_m_rad_per_s, 0.0);
    }
    // Uniform rotation with no deflection: no force acts, both sides turn at 0.5 rad/s.
    let omega = 0.5;
    plant.set_link_state(0, 0.0, omega).unwrap();
    plant.set_motor_state(0, 0.0, omega).unwrap();
    let samples = run(&mut plant, 200, |_| 0.0);
    let mut sum = 0.0;
    for s in &samples {
        let estimate = s.sensors[0].omega_m_rad_per_s;
        // One count of quantisation at each end of the difference.
        assert!(
            (estimate - omega).abs() <= count_rad / PERIOD_S + 1e-12,
            "{estimate}"
        );
        sum += estimate;
    }
    // The difference telescopes: the mean is off by at most one count over the span.
    assert!((sum / samples.len() as f64 - omega).abs() <= count_rad / (200.0 * PERIOD_S));
}

#[test]
fn friction_opposes_motion_dissipates_energy_and_stops_the_joint() {
    // The paper's curve plus 1 Nm of plain Coulomb friction: the identified curve alone
    // fades out below its onset (~4 deg/s), so it would never bring the joint to rest.
    let mismatch = ParamMismatch {
        extra_coulomb_nm: 1.0,
        noise_variance_scale: 0.0,
        ..ParamMismatch::default()
    };
    let mut plant = Plant::rig_from_actuator(&ag1(), &mismatch, PlantOptions::default()).unwrap();
    plant.set_link_state(0, 0.0, 0.5).unwrap();
    plant.set_motor_state(0, 0.0, 0.5).unwrap();
    let mut energy = plant.energy_j().unwrap();
    let mut samples = Vec::new();
    for _ in 0..3000 {
        let s = plant.step(&[0.0], PERIOD_S).unwrap().clone();
        let truth = &s.truth[0];
        assert!(truth.tau_d_nm * truth.omega_m_rad_per_s <= 0.0, "{truth:?}");
        let e = plant.energy_j().unwrap();
        assert!(e <= energy + 1e-9, "energy rose from {energy} to {e}");
        energy = e;
        samples.push(s);
    }
    // While fast, the paper's full 13.7 Nm level acts (plus the extra 1 Nm).
    assert!((samples[0].truth[0].tau_d_nm + 14.7).abs() < 0.1);
    // 0.5 rad/s of 3.2 kg m^2 against ~14 Nm stops in ~0.12 s; at 3 s it is at rest.
    let last = samples.last().unwrap().truth[0];
    assert!(last.omega_m_rad_per_s.abs() < 1e-6, "{last:?}");
    assert!(last.omega_l_rad_per_s.abs() < 1e-6, "{last:?}");
}

#[test]
fn identified_friction_alone_fades_below_its_onset() {
    let mut plant = Plant::rig(
        ag1_params().without_noise(),
        JL_KG_M2,
        PlantOptions::default(),
    )
    .unwrap();
    plant.set_link_state(0, 0.0, 0.5).unwrap();
    plant.set_motor_state(0, 0.0, 0.5).unwrap();
    let samples = run(&mut plant, 3000, |_| 0.0);
    let last = samples.last().unwrap().truth[0];
    // Slowed to below the onset speed (4 * 2 deg/s = 8 deg/s), then nearly coasting.
    assert!(last.omega_m_rad_per_s > 0.0 && last.omega_m_rad_per_s < 8f64.to_radians());
    assert!(last.tau_d_nm < 0.0 && last.tau_d_nm > -0.1, "{last:?}");
}

#[test]
fn friction_at_rest_is_zero_and_a_sub_coulomb_torque_only_creeps_without_chatter() {
    // Exactly at rest with no input nothing moves, bit for bit.
    let mut plant = Plant::rig(
        ag1_params().without_noise(),
        JL_KG_M2,
        PlantOptions::default(),
    )
    .unwrap();
    for s in run(&mut plant, 500, |_| 0.0) {
        assert_eq!(s.truth[0].omega_m_rad_per_s, 0.0);
        assert_eq!(s.truth[0].tau_d_nm, 0.0);
    }
    // 3 Nm against a 5 Nm Coulomb level (the paper's curve adds ~0 at these speeds).
    let mismatch = ParamMismatch {
        extra_coulomb_nm: 5.0,
        noise_variance_scale: 0.0,
        ..ParamMismatch::default()
    };
    let mut plant = Plant::rig_from_actuator(&ag1(), &mismatch, PlantOptions::default()).unwrap();
    let band = plant_band(&plant);
    let samples = run(&mut plant, 3000, |_| 3.0);
    for s in &samples[200..] {
        let w = s.truth[0].omega_m_rad_per_s;
        // Creep below the smoothing band, always forward: no sign flips.
        assert!(w > 0.0 && w < band, "w = {w}");
    }
    // Creeping steadily, friction balances the command.
    let last = samples.last().unwrap().truth[0];
    assert!((last.tau_d_nm + 3.0).abs() < 1e-3, "{last:?}");
}

fn plant_band(plant: &Plant) -> f64 {
    match plant.drive(0).unwrap() {
        sim_plant::JointDrive::Flexible(p) => p.friction.zero_velocity_band_rad_per_s,
        sim_plant::JointDrive::Passive(_) => unreachable!(),
    }
}

#[test]
fn sensor_noise_has_the_configured_variance() {
    let mut plant = Plant::rig(ag1_params(), JL_KG_M2, PlantOptions::default()).unwrap();
    plant
        .set_script(0, LinkScript::Clamped { theta_l_rad: 0.0 })
        .unwrap();
    let samples = run(&mut plant, 20_000, |_| 0.0);
    let errors: Vec<f64> = samples
        .iter()
        .map(|s| s.sensors[0].tau_s_nm - s.truth[0].tau_s_nm)
        .collect();
    let mean = errors.iter().sum::<f64>() / errors.len() as f64;
    let variance = errors.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / errors.len() as f64;
    assert!(mean.abs() < 0.01, "mean {mean}");
    assert!((variance / 0.12 - 1.0).abs() < 0.03, "variance {variance}");
}

/// A closed loop on the noisy readings with friction and a user: every bit of every
/// sample must repeat.
fn closed_loop_trace(seed: u64, substeps: usize) -> Vec<PlantSample> {
    let options = PlantOptions {
        seed,
        substeps_per_period: substeps,
        ..PlantOptions::default()
    };
    let mut plant = Plant::rig_from_actuator(&ag1(), &ParamMismatch::default(), options).unwrap();
    plant
        .set_script(0, LinkScript::Grip(HumanGrip::fig8()))
        .unwrap();
    let mut out = Vec::new();
    let mut reading = plant.sample().sensors[0].tau_s_nm;
    for i in 0..3000 {
        let t = i as f64 * PERIOD_S;
        let desired = 20.0 * (0.4 * std::f64::consts::PI * t).sin();
        let s = plant
            .step(&[-(desired + 0.5 * (reading - desired))], PERIOD_S)
            .unwrap();
        reading = s.sensors[0].tau_s_nm;
        out.push(s.clone());
    }
    out
}

fn bits(samples: &[PlantSample]) -> Vec<u64> {
    let mut out = Vec::new();
    for s in samples {
        out.push(s.time_s.to_bits());
        out.push(s.step_index);
        for x in &s.sensors {
            out.extend([
                x.tau_s_nm.to_bits(),
                x.encoder_count as u64,
                x.theta_m_rad.to_bits(),
                x.omega_m_rad_per_s.to_bits(),
                x.theta_l_rad.to_bits(),
            ]);
        }
        for x in &s.truth {
            out.extend(
                [
                    x.theta_l_rad,
                    x.omega_l_rad_per_s,
                    x.alpha_l_rad_per_s2,
                    x.theta_m_rad,
                    x.omega_m_rad_per_s,
                    x.tau_s_nm,
                    x.tau_joint_nm,
                    x.tau_m_cmd_nm,
                    x.tau_m_nm,
                    x.tau_d_nm,
                    x.tau_l_nm,
                    x.tau_g_nm,
                    x.tau_stop_nm,
                ]
                .map(f64::to_bits),
            );
        }
    }
    out
}

#[test]
fn same_seed_same_trace_bit_for_bit() {
    let a = closed_loop_trace(7, 10);
    let b = closed_loop_trace(7, 10);
    assert_eq!(bits(&a), bits(&b));
    let c = closed_loop_trace(8, 10);
    assert_ne!(bits(&a), bits(&c));
}

#[test]
fn noise_never_leaks_into_the_physics() {
    // Open loop: the seed changes only the readings, never the truth.
    let trace = |seed| {
        let options = PlantOptions {
            seed,
            ..PlantOptions::default()
        };
        let mut plant =
            Plant::rig_from_actuator(&ag1(), &ParamMismatch::default(), options).unwrap();
        plant
            .set_script(0, LinkScript::Grip(HumanGrip::fig8()))
            .unwrap();
        run(&mut plant, 1000, |t| 10.0 * (3.0 * t).sin())
    };
    let (a, b) = (trace(1), trace(2));
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.truth, y.truth);
    }
    assert_ne!(a[10].sensors, b[10].sensors);
}

#[test]
fn ten_and_forty_substeps_agree() {
    let trace = |substeps| {
        let options = PlantOptions {
            substeps_per_period: substeps,
            ..PlantOptions::default()
        };
        let mut plant = Plant::rig(ag1_params().without_noise(), JL_KG_M2, options).unwrap();
        plant
            .set_script(0, LinkScript::Grip(HumanGrip::fig8()))
            .unwrap();
        // A command with content near the resonance, so the stiff mode is exercised.
        run(&mut plant, 3000, |t| {
            20.0 * (0.4 * std::f64::consts::PI * t).sin()
                + 15.0 * (std::f64::consts::TAU * 17.0 * t).sin()
        })
    };
    let (coarse, fine) = (trace(10), trace(40));
    let max_diff = coarse
        .iter()
        .zip(&fine)
        .map(|(a, b)| (a.truth[0].tau_s_nm - b.truth[0].tau_s_nm).abs())
        .fold(0.0, f64::max);
    let max_tau = fine
        .iter()
        .map(|s| s.truth[0].tau_s_nm.abs())
        .fold(0.0, f64::max);
    println!("substeps 10 vs 40: max |tau_s difference| {max_diff:.3e} Nm of {max_tau:.1} Nm");
    assert!(max_diff < 1e-6 * max_tau, "{max_diff}");
}

#[test]
fn torque_pulse_on_the_link_moves_it_and_the_sensor_sees_it() {
    let mut plant = ideal_rig(PlantOptions::default());
    plant
        .set_script(
            0,
            LinkScript::Torque(Profile::Pulse {
                start_s: 0.1,
                duration_s: 0.05,
                amplitude: 10.0,
            }),
        )
        .unwrap();
    let samples = run(&mut plant, 400, |_| 0.0);
    assert_eq!(samples[50].truth[0].tau_l_nm, 0.0);
    assert_eq!(samples[120].truth[0].tau_l_nm, 10.0);
    assert_eq!(samples[300].truth[0].tau_l_nm, 0.0);
    // Pushing the link positive stretches the joint: tau_s = k (thl - thm) > 0 during it.
    assert!(samples[140].truth[0].tau_s_nm > 0.0);
    // Momentum balance: the 0.5 Nm s impulse ends up in both masses.
    let last = samples.last().unwrap().truth[0];
    let momentum = 2.5 * last.omega_m_rad_per_s + JL_KG_M2 * last.omega_l_rad_per_s;
    assert!((momentum - 0.5).abs() < 1e-9, "{momentum}");
}

#[test]
fn bad_inputs_are_rejected_by_name() {
    let mut plant = ideal_rig(PlantOptions::default());
    let err = plant.step(&[0.0, 1.0], PERIOD_S).unwrap_err().to_string();
    assert!(
        err.contains("2 entries") && err.contains("1 actuated"),
        "{err}"
    );
    let err = plant.step(&[f64::NAN], PERIOD_S).unwrap_err().to_string();
    assert!(err.contains("tau_m_cmd_nm[0] = NaN"), "{err}");
    let err = plant.step(&[0.0], 0.0).unwrap_err().to_string();
    assert!(err.contains("period_s = 0"), "{err}");
    let err = plant.set_link_state(3, 0.0, 0.0).unwrap_err().to_string();
    assert!(err.contains("joint index 3"), "{err}");
    let err = plant
        .set_script(
            0,
            LinkScript::Clamped {
                theta_l_rad: f64::INFINITY,
            },
        )
        .unwrap_err()
        .to_string();
    assert!(err.contains("clamped.theta_l_rad = inf"), "{err}");
    let err = Plant::rig(ag1_params(), -0.7, PlantOptions::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("jl_kg_m2 = -0.7"), "{err}");
    let options = PlantOptions {
        substeps_per_period: 0,
        ..PlantOptions::default()
    };
    let err = Plant::rig(ag1_params(), 0.7, options)
        .unwrap_err()
        .to_string();
    assert!(err.contains("substeps_per_period"), "{err}");
}
