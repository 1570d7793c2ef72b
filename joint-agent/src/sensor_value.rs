//! What each of the joint's sensors adds to the Kalman estimate: the steady-state spread
//! (a-posteriori standard deviation) of `tau_s`, `tau_s'` and the disturbance, for the
//! torque sensor alone and with the motor encoder, the link encoder, or both.
//!
//! The torque sensor alone sees the joint through the three-state model the agent's
//! filter runs (docs/control.md eq. 7-8), its lumped disturbance driven by both sides'.
//! An encoder makes the absolute motion observable, so with one the joint is modelled
//! whole: `[thm, thm', thl, thl', tau_lg, tau_d]`, the motor side's own disturbance
//! (friction and ripple) a random walk of its own beside the link side's, and the motor
//! encoder reads the motor side's dynamics under the commanded torque. Angles are kept
//! as `k theta` (Nm) so the covariance is well scaled. Readings are per-sample variances
//! (the sensor's `W`, an encoder's quantum squared over 12), as the rig delivers them;
//! the process noise is the filter's own disturbance model. The agent's design reads `W`
//! as an intensity (`W / T` per sample, `design::design_discrete`); scaling every
//! variance by one factor leaves the gains alone, so its filter is the one here with
//! `V T` for `V`, and the spreads are then what that filter achieves on the rig's
//! per-sample noise.

use nalgebra::DMatrix;
use thiserror::Error;

use protocol::validate::ValueError;

use crate::design::{ObserverModel, sampled_process_noise, zoh};
use crate::model::JointModel;
use crate::riccati::{RiccatiError, solve_dare};

/// The readings the filter takes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sensors {
    /// Counts per revolution of the motor encoder at the output (the rig's: 5000 pulses
    /// per motor revolution behind the 100:1 gear), if read.
    pub motor_counts_per_rev: Option<f64>,
    /// Counts per revolution of a link encoder, if read (ASSUMED: the paper names none).
    pub link_counts_per_rev: Option<f64>,
}

impl Sensors {
    pub const TORQUE_ONLY: Sensors = Sensors {
        motor_counts_per_rev: None,
        link_counts_per_rev: None,
    };
}

/// The disturbance model and noise the spread is computed for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoiseModel {
    /// Per-sample variance of the torque sensor, Nm^2 (the measured `W`).
    pub sensor_variance_nm2: f64,
    /// Intensity of the link side's disturbance random walk, Nm^2/s (the filter's `V`).
    pub link_disturbance_nm2_per_s: f64,
    /// Intensity of the motor side's disturbance random walk, Nm^2/s (what the friction
    /// model leaves; ASSUMED).
    pub motor_disturbance_nm2_per_s: f64,
    pub period_s: f64,
}

/// Steady-state standard deviations of the estimate after a reading.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EstimateSpread {
    pub tau_s_nm: f64,
    pub tau_s_rate_nm_per_s: f64,
    /// The lumped disturbance `tau_lg - (Jl/Jm) tau_d` that law (4) compensates.
    pub lumped_disturbance_nm: f64,
    /// The link side's `tau_lg` alone, where the sensors tell it from the motor side's
    /// (`None` with the torque sensor alone).
    pub link_disturbance_nm: Option<f64>,
}

#[derive(Debug, Error)]
pub enum SpreadError {
    #[error(transparent)]
    Value(#[from] ValueError),
    #[error("the steady-state filter: {0}")]
    Riccati(#[from] RiccatiError),
    #[error("the steady-state filter's covariance gives a variance of {variance}")]
    NotACovariance { variance: f64 },
}

/// The steady-state spread of the estimate with `sensors` (docs/control.md, "The motor
/// side's dynamics").
pub fn estimate_spread(
    model: &JointModel,
    noise: &NoiseModel,
    sensors: &Sensors,
) -> Result<EstimateSpread, SpreadError> {
    use protocol::validate::{non_negative, positive};
    positive("sensor variance", noise.sensor_variance_nm2)?;
    non_negative(
        "link disturbance intensity",
        noise.link_disturbance_nm2_per_s,
    )?;
    non_negative(
        "motor disturbance intensity",
        noise.motor_disturbance_nm2_per_s,
    )?;
    positive("period", noise.period_s)?;
    for counts in [sensors.motor_counts_per_rev, sensors.link_counts_per_rev]
        .into_iter()
        .flatten()
    {
        positive("encoder counts per revolution", counts)?;
    }
    if sensors.motor_counts_per_rev.is_none() && sensors.link_counts_per_rev.is_none() {
        torque_only(model, noise)
    } else {
        with_encoders(model, noise, sensors)
    }
}

/// The posterior covariance of the steady-state filter for `x+ = phi x + w` (covariance
/// `qd`), read `y = c x + v` (covariance `r`).
fn posterior(
    phi: &DMatrix<f64>,
    qd: &DMatrix<f64>,
    c: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<DMatrix<f64>, SpreadError> {
    let prior = solve_dare(&phi.transpose(), &c.transpose(), qd, r)?.p;
    let innovation = c * &prior * c.transpose() + r;
    let gain = innovation
        .clone()
        .try_inverse()
        .map(|inv| &prior * c.transpose() * inv)
        .ok_or(RiccatiError::Singular {
            equation: "innovation covariance",
        })?;
    Ok(&prior - gain * c * &prior)
}

/// Standard deviation of `row x` under covariance `p`. Rounding may leave a variance a
/// hair below zero; more than that is a covariance that is not one.
fn spread_of(p: &DMatrix<f64>, row: &[f64]) -> Result<f64, SpreadError> {
    let v = DMatrix::from_row_slice(1, row.len(), row);
    let variance = (&v * p * v.transpose())[(0, 0)];
    let scale = p.amax() * v.norm_squared();
    if variance.is_finite() && variance >= -1e-12 * scale {
        Ok(variance.max(0.0).sqrt())
    } else {
        Err(SpreadError::NotACovariance { variance })
    }
}

fn torque_only(model: &JointModel, noise: &NoiseModel) -> Result<EstimateSpread, SpreadError> {
    let obs = ObserverModel::new(model, false);
    let (phi, _) = zoh(&obs.a, &obs.b, noise.period_s);
    // The sensor sees `tau_lg - (Jl/Jm) tau_d` only, so the two walks add.
    let ratio = model.jl_kg_m2() / model.jm_kg_m2();
    let v = noise.link_disturbance_nm2_per_s + ratio * ratio * noise.motor_disturbance_nm2_per_s;
    let qd = sampled_process_noise(&obs.a, &(&obs.g * v * obs.g.transpose()), noise.period_s);
    let r = DMatrix::from_element(1, 1, noise.sensor_variance_nm2);
    let p = posterior(&phi, &qd, &obs.c, &r)?;
    Ok(EstimateSpread {
        tau_s_nm: spread_of(&p, &[1.0, 0.0, 0.0])?,
        tau_s_rate_nm_per_s: spread_of(&p, &[0.0, 1.0, 0.0])?,
        lumped_disturbance_nm: spread_of(&p, &[0.0, 0.0, 1.0])?,
        link_disturbance_nm: None,
    })
}

fn with_encoders(
    model: &JointModel,
    noise: &NoiseModel,
    sensors: &Sensors,
) -> Result<EstimateSpread, SpreadError> {
    let (jm, jl) = (model.jm_kg_m2(), model.jl_kg_m2());
    let (k, c) = (model.k_nm_per_rad(), model.c_nms_per_rad());
    // x = [k thm, k thm', k thl, k thl', tau_lg, tau_d]; T = k (thl - thm) + c (thl' - thm')
    // acts on the motor side with +, on the link side with - (docs/control.md eq. 1).
    let mut a = DMatrix::zeros(6, 6);
    a[(0, 1)] = 1.0;
    a[(2, 3)] = 1.0;
    let coupling = [-k, -c, k, c];
    for (j, &g) in coupling.iter().enumerate() {
        a[(1, j)] = g / jm;
        a[(3, j)] = -g / jl;
    }
    a[(1, 5)] = k / jm;
    a[(3, 4)] = k / jl;
    let mut b = DMatrix::zeros(6, 1);
    b[(1, 0)] = k / jm;
    let mut qn = DMatrix::zeros(6, 6);
    qn[(4, 4)] = noise.link_disturbance_nm2_per_s;
    qn[(5, 5)] = noise.motor_disturbance_nm2_per_s;
    let (phi, _) = zoh(&a, &b, noise.period_s);
    let qd = sampled_process_noise(&a, &qn, noise.period_s);

    let mut rows: Vec<[f64; 6]> = vec![[-1.0, 0.0, 1.0, 0.0, 0.0, 0.0]];
    let mut variances = vec![noise.sensor_variance_nm2];
    let quantum_nm = |counts: f64| k * std::f64::consts::TAU / counts;
    if let Some(counts) = sensors.motor_counts_per_rev {
        rows.push([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        variances.push(quantum_nm(counts).powi(2) / 12.0);
    }
    if let Some(counts) = sensors.link_counts_per_rev {
        rows.push([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
        variances.push(quantum_nm(counts).powi(2) / 12.0);
    }
    let cm = DMatrix::from_fn(rows.len(), 6, |i, j| rows[i][j]);
    let r = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(variances));
    let p = posterior(&phi, &qd, &cm, &r)?;
    Ok(EstimateSpread {
        tau_s_nm: spread_of(&p, &[-1.0, 0.0, 1.0, 0.0, 0.0, 0.0])?,
        tau_s_rate_nm_per_s: spread_of(&p, &[0.0, -1.0, 0.0, 1.0, 0.0, 0.0])?,
        lumped_disturbance_nm: spread_of(&p, &[0.0, 0.0, 0.0, 0.0, 1.0, -jl / jm])?,
        link_disturbance_nm: Some(spread_of(&p, &[0.0, 0.0, 0.0, 0.0, 1.0, 0.0])?),
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    const RIG_COUNTS: f64 = 5000.0 * 100.0;

    /// The rig's joint and sensor; `v` on the link side, `vd` on the motor side.
    fn rig(v: f64, vd: f64) -> (JointModel, NoiseModel) {
        (
            JointModel::new(2.5, 0.7, 6300.0, 11.8).unwrap(),
            NoiseModel {
                sensor_variance_nm2: 0.12,
                link_disturbance_nm2_per_s: v,
                motor_disturbance_nm2_per_s: vd,
                period_s: 1e-3,
            },
        )
    }

    /// The agent's filter (its `V` 1e4 read as the design reads `W`: `V T` here) and the
    /// same `V` read per sample.
    const AGENT_V: f64 = 1e4 * 1e-3;
    const PER_SAMPLE_V: f64 = 1e4;
    /// Encoders that tell nothing: one count is 18 degrees, 2000 Nm through `k`.
    const COARSE: f64 = 20.0;

    fn spread(v: f64, vd: f64, motor: Option<f64>, link: Option<f64>) -> EstimateSpread {
        let (model, noise) = rig(v, vd);
        estimate_spread(
            &model,
            &noise,
            &Sensors {
                motor_counts_per_rev: motor,
                link_counts_per_rev: link,
            },
        )
        .unwrap()
    }

    #[test]
    fn the_whole_joint_read_coarsely_is_the_torque_only_filter() {
        // Encoders too coarse to tell anything: the six-state model's estimate must come
        // back to the three-state filter's (two models, one joint), including where the
        // motor side's walk dominates the lumped disturbance ((Jl/Jm)^2 V_d against V).
        for (v, vd) in [
            (AGENT_V, 1.0),
            (PER_SAMPLE_V, 1.0),
            (AGENT_V, 1e3),
            (PER_SAMPLE_V, 1e6),
        ] {
            let alone = spread(v, vd, None, None);
            let coarse = spread(v, vd, Some(COARSE), Some(COARSE));
            eprintln!("V {v} V_d {vd}: {alone:?}\n{coarse:?}");
            for (a, b) in [
                (alone.tau_s_nm, coarse.tau_s_nm),
                (alone.tau_s_rate_nm_per_s, coarse.tau_s_rate_nm_per_s),
                (alone.lumped_disturbance_nm, coarse.lumped_disturbance_nm),
            ] {
                assert!((b / a - 1.0).abs() < 1e-6, "V {v} V_d {vd}: {a} vs {b}");
            }
        }
        // And the motor side's walk does reach the three-state model.
        assert!(
            spread(AGENT_V, 1e3, None, None).tau_s_nm
                > 1.2 * spread(AGENT_V, 1.0, None, None).tau_s_nm
        );
    }

    #[test]
    fn the_rig_motor_encoder_adds_little_and_a_link_encoder_much() {
        for (v, at_most) in [(AGENT_V, 0.10), (PER_SAMPLE_V, 0.02)] {
            let alone = spread(v, 1.0, None, None);
            let motor = spread(v, 1.0, Some(RIG_COUNTS), None);
            let perfect_motor = spread(v, 1.0, Some(RIG_COUNTS * 1e6), None);
            let both = spread(v, 1.0, Some(RIG_COUNTS), Some(RIG_COUNTS));
            eprintln!(
                "V {v}: alone {alone:?}\nmotor {motor:?}\nperfect {perfect_motor:?}\nboth {both:?}"
            );
            // The motor side moves too little at the filter's bandwidth for the rig's
            // encoder to see much of it.
            assert!(motor.tau_s_nm <= alone.tau_s_nm);
            assert!(motor.tau_s_nm > (1.0 - at_most) * alone.tau_s_nm, "V {v}");
            // The model does see the motor side's dynamics: a fine enough encoder would.
            assert!(perfect_motor.tau_s_nm < 0.7 * alone.tau_s_nm, "V {v}");
            // Both encoders read the deflection: tau_s to a fraction (the deflection filter).
            assert!(both.tau_s_nm < 0.2 * alone.tau_s_nm, "V {v}");
        }
    }

    #[test]
    fn bad_inputs_are_named() {
        let (model, mut noise) = rig(AGENT_V, 1.0);
        noise.sensor_variance_nm2 = f64::NAN;
        let e = estimate_spread(&model, &noise, &Sensors::TORQUE_ONLY).unwrap_err();
        assert!(e.to_string().contains("sensor variance"), "{e}");
        let (_, noise) = rig(AGENT_V, 1.0);
        let sensors = Sensors {
            motor_counts_per_rev: Some(0.0),
            link_counts_per_rev: None,
        };
        let e = estimate_spread(&model, &noise, &sensors).unwrap_err();
        assert!(e.to_string().contains("encoder counts"), "{e}");
    }
}
