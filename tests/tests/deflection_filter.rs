//! The Kalman filter that reads the encoders' deflection beside the torque sensor
//! (`--filter deflection`, docs/control.md "The deflection filter"), on the paper's
//! figures: the real plant and agent nodes on the in-memory driver. The link encoder is
//! ASSUMED (the paper names none): by default it has the motor encoder's resolution at
//! the output, and its resolution is swept here.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use joint_agent::retune::{TuneRules, check_margins};
use joint_agent::{Filter, JointModel, Law};
use protocol::SystemConfig;
use rehabexos_tests::reproduce::studies::identify_stiffness;
use rehabexos_tests::study::{Metrics, RunSpec, regulator, run};

fn config() -> SystemConfig {
    SystemConfig::embedded().unwrap()
}

fn figures(scenario: &str, law: Law, filter: Filter, tweak: impl Fn(&mut RunSpec)) -> Metrics {
    let mut spec = RunSpec::new(scenario, law);
    spec.filter = filter;
    tweak(&mut spec);
    run(&spec, &config()).unwrap().metrics
}

/// `lqg-hi` on the deflection filter against the paper's JTF1 on the torque sensor, with
/// estimated states: at least 2x smaller `max |e|` on Fig. 7 and on Fig. 8, at most 10 %
/// more peak motor torque, a delay margin of at least one period against the free and
/// the clamped link, and the same figures with one period of transport delay.
#[test]
fn the_deflection_filter_halves_jtf1s_error_on_fig7_and_fig8() {
    let config = config();
    let ag1 = config.actuator("ag1").unwrap();
    for scenario in ["fig7", "fig8"] {
        let paper = figures(scenario, Law::Jtf1, Filter::Torque, |_| {});
        let better = figures(scenario, Law::LqgHi, Filter::Deflection, |_| {});
        let delayed = figures(scenario, Law::LqgHi, Filter::Deflection, |s| {
            s.delay_periods = 1;
        });
        let ratio = paper.max_abs_error_nm / better.max_abs_error_nm;
        let torque = better.peak_motor_torque_nm / paper.peak_motor_torque_nm;
        eprintln!(
            "{scenario}: JTF1 torque-only {:.3} Nm, lqg-hi deflection {:.3} Nm ({ratio:.2}x), \
             one period of delay {:.3} Nm; peak tau_m {:.1} against {:.1} Nm ({torque:.3})",
            paper.max_abs_error_nm,
            better.max_abs_error_nm,
            delayed.max_abs_error_nm,
            better.peak_motor_torque_nm,
            paper.peak_motor_torque_nm,
        );
        assert!(!better.diverged && !delayed.diverged, "{scenario}");
        assert!(
            ratio >= 2.0,
            "{scenario}: only {ratio:.2}x better than JTF1"
        );
        assert!(torque <= 1.10, "{scenario}: peak motor torque x{torque:.3}");
        assert!(
            paper.max_abs_error_nm / delayed.max_abs_error_nm >= 2.0,
            "{scenario} with one period of delay: {:.3} Nm",
            delayed.max_abs_error_nm
        );
    }
    let mut spec = RunSpec::new("fig7", Law::LqgHi);
    spec.filter = Filter::Deflection;
    let reg = regulator(&spec, ag1, false).unwrap();
    assert!(reg.deflection_weight() > 0.9, "{}", reg.deflection_weight());
    let rules = TuneRules {
        min_delay_margin_periods: 1,
        ..TuneRules::default()
    };
    let model = JointModel::from_actuator(ag1).unwrap();
    let margins = check_margins(&reg, &model, &rules).unwrap();
    eprintln!("delay margins: {margins:?}");
}

/// The deflection is read through the stiffness the agent believes, so a stiffness
/// error biases the estimate by that fraction of `tau_s`: at 5 % the deflection filter
/// is no better than the torque sensor alone on Fig. 7 (the stiffness must be
/// identified on the rig first, `exo-lab identify`), and the loop stays stable.
#[test]
fn a_five_percent_stiffness_error_costs_the_deflection_filter_its_advantage() {
    let paper = figures("fig7", Law::Jtf1, Filter::Torque, |_| {});
    let exact = figures("fig7", Law::LqgHi, Filter::Deflection, |_| {});
    for k_scale in [0.95, 0.98, 1.02, 1.05] {
        let m = figures("fig7", Law::LqgHi, Filter::Deflection, |s| {
            s.k_scale = k_scale
        });
        eprintln!(
            "fig7, plant stiffness x{k_scale}: {:.3} Nm (exact stiffness {:.3}, JTF1 torque-only {:.3})",
            m.max_abs_error_nm, exact.max_abs_error_nm, paper.max_abs_error_nm
        );
        assert!(!m.diverged, "k x{k_scale}");
        // The bias grows with the error: any stiffness error costs accuracy.
        assert!(m.max_abs_error_nm > exact.max_abs_error_nm, "k x{k_scale}");
        if (k_scale - 1.0f64).abs() > 0.04 {
            assert!(
                m.max_abs_error_nm > 0.9 * paper.max_abs_error_nm,
                "k x{k_scale}: {:.3} Nm, JTF1 {:.3}",
                m.max_abs_error_nm,
                paper.max_abs_error_nm
            );
        }
    }
}

/// The link encoder is ASSUMED: swept over its resolution, the deflection filter's gain
/// follows the encoders' quantisation; one too coarse for it (the deflection would weigh
/// under 0.9) is refused by name, by the agent as by a study.
#[test]
fn the_link_encoders_resolution_sets_what_the_deflection_buys() {
    let config = config();
    let ag1 = config.actuator("ag1").unwrap();
    let spec = |counts| {
        let mut spec = RunSpec::new("fig8", Law::LqgHi);
        spec.filter = Filter::Deflection;
        spec.link_encoder_counts_per_rev = Some(counts);
        spec
    };
    let mut weights = Vec::new();
    for counts in [4_000_000u32, 500_000, 131_072] {
        let mut actuator = ag1.clone();
        actuator.link_encoder_counts_per_rev = Some(counts);
        let weight = regulator(&spec(counts), &actuator, true)
            .unwrap()
            .deflection_weight();
        let m = run(&spec(counts), &config).unwrap().metrics;
        eprintln!(
            "link encoder {counts} counts/rev: deflection weight {weight:.4}, fig8 max |e| {:.3} Nm, rms {:.3} Nm",
            m.max_abs_error_nm, m.rms_error_nm
        );
        assert!(!m.diverged, "{counts}");
        weights.push(weight);
    }
    assert!(
        weights.windows(2).all(|w| w[0] > w[1]),
        "a coarser encoder must weigh less: {weights:?}"
    );
    for counts in [65_536u32, 16_384] {
        let err = run(&spec(counts), &config).unwrap_err().to_string();
        eprintln!("link encoder {counts} counts/rev: {err}");
        assert!(
            err.contains("link_encoder_counts_per_rev") && err.contains("too coarse"),
            "{err}"
        );
    }
}

/// Identified as the rig would, from the sensor and the encoders (Fig. 8's plant, a
/// person on the handle, the motor driven by a 0.2 Hz sine, its stiffness 5 % above the
/// configuration's), the stiffness comes within 0.1 %; designed with it, the deflection
/// filter wins its accuracy back on that plant.
#[test]
fn the_stiffness_identified_from_the_encoders_gives_the_accuracy_back() {
    let config = config();
    let (k, truth) = identify_stiffness(&config, 1.05).unwrap();
    eprintln!(
        "identified k {k:.1} Nm/rad, the plant's {truth:.1} ({:+.4} %)",
        100.0 * (k / truth - 1.0)
    );
    assert!((k / truth - 1.0).abs() < 1e-3, "{k} against {truth}");

    let mut identified = config.clone();
    identified.actuators.get_mut("ag1").unwrap().k_nm_per_rad = k;
    let on_plant = |config: &SystemConfig, k_scale: f64| {
        let mut spec = RunSpec::new("fig7", Law::LqgHi);
        spec.filter = Filter::Deflection;
        spec.k_scale = k_scale;
        run(&spec, config).unwrap().metrics
    };
    let before = on_plant(&config, 1.05);
    // The same plant (k_scale is relative to the configuration's stiffness).
    let after = on_plant(&identified, truth / k);
    let nominal = figures("fig7", Law::LqgHi, Filter::Deflection, |_| {});
    eprintln!(
        "fig7 on the stiffer plant: {:.3} Nm with the configured k, {:.3} Nm with the \
         identified one ({:.3} Nm when the configuration is right)",
        before.max_abs_error_nm, after.max_abs_error_nm, nominal.max_abs_error_nm
    );
    assert!(!after.diverged);
    assert!(after.max_abs_error_nm < 0.5 * before.max_abs_error_nm);
    assert!(after.max_abs_error_nm < 1.2 * nominal.max_abs_error_nm);
}

/// The arm's transparency (arm-hold and arm-wall, lockstep, from 2 s on): the rms of the
/// user's true torque against what the exercise asks, `tau_l - tau_l^D` (zero asked on
/// the held arm; J4's wall pushes back at the wall). Today's designs (the sensor alone,
/// the design's set-point gain) against the deflection filter with the unit-static
/// set-point gain on every joint: at least 1.5x lower on every joint of both.
#[test]
fn on_the_arm_the_deflection_filter_and_a_unit_static_gain_lower_what_the_user_feels() {
    use joint_agent::SetpointGain;
    use rehabexos_tests::reproduce::studies::arm_transparency;
    let config = config();
    let d = Some(Filter::Deflection);
    for scenario in ["arm-hold", "arm-wall"] {
        let run = |filter, gain| arm_transparency(&config, scenario, filter, gain).unwrap();
        let today = run(Vec::new(), SetpointGain::Design);
        let unit = run(Vec::new(), SetpointGain::UnitStatic);
        let better = run(vec![d; 4], SetpointGain::UnitStatic);
        for j in 0..4 {
            let line = |t: &rehabexos_tests::reproduce::studies::JointTransparency| {
                format!(
                    "{:.3}/{:.3}/{:.3}",
                    t.mean_tau_l_nm, t.rms_tau_l_nm, t.max_tau_l_nm
                )
            };
            let ratio = today[j].rms_error_nm / better[j].rms_error_nm;
            eprintln!(
                "{scenario} J{} (tau_g {:.2} Nm): tau_l mean/rms/max today {}, unit-static {}, \
                 deflection and unit-static {} Nm; rms tau_l - tau_l^D {:.3} / {:.3} / {:.3} \
                 Nm: {ratio:.2}x lower",
                j + 1,
                today[j].mean_tau_g_nm,
                line(&today[j]),
                line(&unit[j]),
                line(&better[j]),
                today[j].rms_error_nm,
                unit[j].rms_error_nm,
                better[j].rms_error_nm,
            );
            assert!(ratio >= 1.5, "{scenario} J{}: only {ratio:.2}x", j + 1);
            if scenario == "arm-hold" {
                // Nothing asked: the error is what the user feels.
                for t in [&today[j], &unit[j], &better[j]] {
                    assert_eq!(t.rms_error_nm, t.rms_tau_l_nm, "{scenario} J{}", j + 1);
                }
            }
        }
    }
}
