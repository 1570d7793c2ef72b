//! Linear closed-loop analysis of a regulator against a sampled joint: the loop's one-period
//! map, its spectral radius, and the largest transport delay it tolerates. Used by the
//! design checks, the tests and the delay-margin study.
//!
//! The loop is probed rather than assembled by hand: the regulator's own step is linear
//! while no limit is active, so applying it to unit states yields the columns of the exact
//! closed-loop matrix, whatever observer structure the regulator has.

use nalgebra::{DMatrix, Vector4};

use protocol::validate::ValueError;

use crate::design::zoh;
use crate::model::JointModel;
use crate::regulator::{Regulator, RegulatorState, StepInput};
use crate::riccati::spectral_radius;

/// How the controller sees the joint in the analysis.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StateSource {
    /// Through its Kalman filter, fed the sensor torque.
    Estimated,
    /// The true `[tau_s, tau_s']` (the paper's Fig. 7 assumption).
    Exact,
}

/// The one-period map of `regulator` closing the loop on `plant` (sampled exactly with a
/// zero-order hold) with `delay_periods` of pure transport delay between the sample and
/// the applied torque. Exogenous inputs are zero; limits are assumed inactive.
pub fn closed_loop_matrix(
    regulator: &Regulator,
    plant: &JointModel,
    delay_periods: usize,
    source: StateSource,
) -> DMatrix<f64> {
    let period_s = regulator.period_s();
    let (ad, bd) = zoh(&plant.a(), &plant.b(), period_s);
    // z = [plant (2), estimate (4), last applied/observer torque (1), in-flight (delay)]
    let n = 2 + 4 + 1 + delay_periods;
    let mut reg = regulator.clone();
    reg.set_unlimited();
    let mut out = DMatrix::zeros(n, n);
    for col in 0..n {
        let mut z = vec![0.0; n];
        z[col] = 1.0;
        let x_hat = [z[2], z[3], z[4], z[5]];
        reg.restore(RegulatorState {
            x_hat,
            tau_m_applied_nm: z[6],
            tau_m_observer_nm: z[6],
            tau_d_hat_nm: 0.0,
            ..RegulatorState::default()
        });
        let input = StepInput {
            tau_s_measured_nm: z[0],
            ..StepInput::default()
        };
        let cmd = match source {
            StateSource::Estimated => reg.step(&input).tau_m_nm,
            StateSource::Exact => reg.step_exact(&[z[0], z[1], 0.0, 0.0], &input).tau_m_nm,
        };
        // The oldest in-flight command reaches the motor now; the new one joins the queue.
        let applied = if delay_periods == 0 { cmd } else { z[7] };
        let x_next = &ad * nalgebra::DVector::from_column_slice(&z[0..2]) + &bd * applied;
        let mut next = vec![0.0; n];
        next[0] = x_next[0];
        next[1] = x_next[1];
        let xh = Vector4::from(reg.state().x_hat);
        next[2..6].copy_from_slice(xh.as_slice());
        next[6] = reg.state().tau_m_applied_nm;
        if delay_periods > 0 {
            next[7..7 + delay_periods - 1].copy_from_slice(&z[8..8 + delay_periods - 1]);
            next[7 + delay_periods - 1] = cmd;
        }
        for (row, v) in next.iter().enumerate() {
            out[(row, col)] = *v;
        }
    }
    out
}

/// Spectral radius of [`closed_loop_matrix`] (< 1 is stable). The exact-state loop has
/// unused estimate coordinates, which are dropped so they do not mask the result.
pub fn closed_loop_radius(
    regulator: &Regulator,
    plant: &JointModel,
    delay_periods: usize,
    source: StateSource,
) -> f64 {
    let m = closed_loop_matrix(regulator, plant, delay_periods, source);
    match source {
        StateSource::Estimated => spectral_radius(&m),
        StateSource::Exact => {
            let keep: Vec<usize> = [0, 1].into_iter().chain(7..7 + delay_periods).collect();
            let reduced = DMatrix::from_fn(keep.len(), keep.len(), |i, j| m[(keep[i], keep[j])]);
            spectral_radius(&reduced)
        }
    }
}

/// The largest delay (in periods, up to `max_periods`) for which the loop is stable, or
/// `None` if it is unstable even without delay.
pub fn delay_margin_periods(
    regulator: &Regulator,
    plant: &JointModel,
    source: StateSource,
    max_periods: usize,
) -> Option<usize> {
    let mut margin = None;
    for d in 0..=max_periods {
        if closed_loop_radius(regulator, plant, d, source) < 1.0 {
            margin = Some(d);
        } else {
            break;
        }
    }
    margin
}

/// The joint's two extreme environments for the closed-loop analysis: the free link the
/// design assumes, and the link held by a stiff environment (a clamp, a prescribed
/// motion as in Fig. 7, a firm grip), modelled by a link inertia a million times larger.
/// The observer lumps the difference into its disturbance estimate, which closes a loop
/// through the environment that the free-link analysis does not see.
pub fn environments(nominal: &JointModel) -> Result<[(&'static str, JointModel); 2], ValueError> {
    Ok([
        ("free link", *nominal),
        (
            "clamped link",
            JointModel::new(
                nominal.jm_kg_m2(),
                nominal.jl_kg_m2() * 1e6,
                nominal.k_nm_per_rad(),
                nominal.c_nms_per_rad(),
            )?,
        ),
    ])
}

/// The delay margin over both [`environments`] (the smaller), or `None` if either loop is
/// unstable without delay.
pub fn robust_delay_margin(
    reg: &Regulator,
    nominal: &JointModel,
    source: StateSource,
    max_periods: usize,
) -> Result<Option<usize>, ValueError> {
    let mut worst: Option<usize> = Some(max_periods);
    for (_, plant) in environments(nominal)? {
        let m = delay_margin_periods(reg, &plant, source, max_periods);
        worst = match (worst, m) {
            (Some(a), Some(b)) => Some(a.min(b)),
            _ => None,
        };
    }
    Ok(worst)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::design::{Law, design_continuous, design_discrete};
    use crate::model::Tuning;
    use crate::regulator::TorqueLimits;
    use protocol::SystemConfig;

    fn ag1() -> (JointModel, Tuning) {
        let cfg = SystemConfig::embedded().unwrap();
        let a = cfg.actuator("ag1").unwrap();
        (
            JointModel::from_actuator(a).unwrap(),
            Tuning::from_actuator(a).unwrap(),
        )
    }

    fn limits() -> TorqueLimits {
        TorqueLimits::new(200.0, 20000.0).unwrap()
    }

    /// The exact-state loop with `delay_periods` of transport delay, assembled here from
    /// the plant and the LQ gain alone (not by probing a regulator): the state is
    /// `[tau_s, tau_s', u(k-d), .., u(k-1)]`, the oldest queued command is the one applied,
    /// and `u(k) = -K x(k)` joins the queue.
    fn delayed_loop_by_hand(
        model: &JointModel,
        k: [f64; 2],
        period_s: f64,
        delay_periods: usize,
    ) -> DMatrix<f64> {
        let (a, b) = (model.a(), model.b());
        let ad = (&a * period_s).exp();
        // A is invertible (k > 0), so the held input integrates to A^-1 (Ad - I) B.
        let bd = a.clone().try_inverse().unwrap() * (&ad - DMatrix::identity(2, 2)) * &b;
        let gain = DMatrix::from_row_slice(1, 2, &k);
        if delay_periods == 0 {
            return &ad - &bd * &gain;
        }
        let n = 2 + delay_periods;
        let mut m = DMatrix::zeros(n, n);
        m.view_mut((0, 0), (2, 2)).copy_from(&ad);
        m.view_mut((0, 2), (2, 1)).copy_from(&bd);
        for i in 0..delay_periods - 1 {
            m[(2 + i, 3 + i)] = 1.0;
        }
        m.view_mut((n - 1, 0), (1, 2)).copy_from(&(-gain));
        m
    }

    #[test]
    fn sampling_and_delay_radii_match_the_loop_built_by_hand() {
        // Continuous LQ gains through a ZOH, exact states: the delay study's loop.
        let (model, tuning) = ag1();
        for q1 in [500.0, 2000.0, 5000.0] {
            for period_s in [1e-3, 5e-4] {
                let t = Tuning { q1, ..tuning };
                let c = design_continuous(&model, &t, &Law::Jtf1.spec()).unwrap();
                let reg = Regulator::from_continuous_naive(&c, period_s, limits(), None).unwrap();
                for d in 0..=2 {
                    let got = closed_loop_radius(&reg, &model, d, StateSource::Exact);
                    let want = delayed_loop_by_hand(&model, c.k, period_s, d)
                        .complex_eigenvalues()
                        .iter()
                        .map(|z| z.norm())
                        .fold(0.0, f64::max);
                    eprintln!("q1 {q1}, T {period_s}, d {d}: {got:.6} (by hand {want:.6})");
                    assert!(
                        (got - want).abs() < 1e-9 * want,
                        "q1 {q1}, T {period_s}, d {d}: {got} vs {want} by hand"
                    );
                }
            }
        }
    }

    /// Distance from each pole in `got` to the nearest in `want` (z-plane), the worst one.
    fn worst_pole_miss(got: &[[f64; 2]], want: &[[f64; 2]]) -> f64 {
        got.iter()
            .map(|g| {
                want.iter()
                    .map(|w| ((g[0] - w[0]).powi(2) + (g[1] - w[1]).powi(2)).sqrt())
                    .fold(f64::INFINITY, f64::min)
            })
            .fold(0.0, f64::max)
    }

    #[test]
    fn naive_discretisation_misses_the_designed_poles_and_the_discrete_design_does_not() {
        // The continuous design's fast pole is near 124 Hz (-779 rad/s): at 1 kHz,
        // applying its gains to samples moves the loop's poles far from e^{sT}; the
        // discrete design puts them where the continuous design meant them to be.
        let (model, tuning) = ag1();
        let spec = Law::Jtf1.spec();
        let c = design_continuous(&model, &tuning, &spec).unwrap();
        let d = design_discrete(&model, &tuning, &spec, 1e-3).unwrap();
        let mut intended = crate::design::map_poles_to_z(&c.closed_loop_poles, 1e-3);
        intended.extend(crate::design::map_poles_to_z(&c.observer_poles, 1e-3));
        let nonzero = |m: DMatrix<f64>| -> Vec<[f64; 2]> {
            crate::riccati::eigenvalue_pairs(&m)
                .into_iter()
                .filter(|p| p[0].hypot(p[1]) > 1e-9)
                .collect()
        };
        let naive = Regulator::from_continuous_naive(&c, 1e-3, limits(), None).unwrap();
        let disc = Regulator::from_discrete(&d, limits(), None);
        let naive_poles = nonzero(closed_loop_matrix(
            &naive,
            &model,
            0,
            StateSource::Estimated,
        ));
        let disc_poles = nonzero(closed_loop_matrix(&disc, &model, 0, StateSource::Estimated));
        let naive_miss = worst_pole_miss(&naive_poles, &intended);
        let disc_miss = worst_pole_miss(&disc_poles, &intended);
        eprintln!("intended {intended:?}\nnaive {naive_poles:?}\ndiscrete {disc_poles:?}");
        assert!(disc_miss < 0.015, "discrete design misses by {disc_miss}");
        assert!(naive_miss > 0.15, "naive misses by only {naive_miss}");
        // The loop's poles are the designed controller and observer poles (separation).
        let mut designed = d.closed_loop_poles.clone();
        designed.extend(d.observer_poles.iter().copied());
        assert!(worst_pole_miss(&disc_poles, &designed) < 1e-6);
    }

    #[test]
    fn delay_margin_of_the_paper_gains_is_one_period_at_1_khz() {
        let (model, tuning) = ag1();
        let c = design_continuous(&model, &tuning, &Law::Jtf1.spec()).unwrap();
        let naive = Regulator::from_continuous_naive(&c, 1e-3, limits(), None).unwrap();
        assert_eq!(
            delay_margin_periods(&naive, &model, StateSource::Exact, 5),
            Some(1)
        );
    }
}
