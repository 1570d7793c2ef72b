//! Exercises: what gives each joint's desired interaction torque `tau_l^D`.
//!
//! Sign convention (docs/control.md section 8: `Jl thl'' = tau_l + tau_g - T` with
//! `T = tau_l^D + tau_g`): the link feels `tau_l - tau_l^D`, so `tau_l^D` is the torque the
//! user must supply to hold the link still, and the exoskeleton's own push on the link
//! (beyond holding gravity) is `-tau_l^D`. An assist spring that pulls the link toward its
//! reference `r` therefore has `tau_l^D = -K (r - q) - D (r' - q')`.
//!
//! - transparent: `tau_l^D = 0`, a weightless arm;
//! - joint assist / resist: a spring-damper on every joint toward / away from the
//!   reference (resist damping always opposes the motion, so it never injects energy);
//! - handle assist / resist: the same at the handle, `F` limited to the force budget,
//!   mapped through the Jacobian transpose: `tau_l^D = -J^T F`.
//!
//! The reference starts where the arm is when the exercise starts, so entering an
//! exercise never pulls the arm somewhere else; [`Crossfade`] makes the switch bumpless.

use std::f64::consts::TAU;

use nalgebra::{DVector, Vector3};
use protocol::{ContactPoint, Direction, ExerciseSpec, JointId, SupervisorConfig};
use thiserror::Error;

use crate::model::{ExoModel, HANDLE_FRAME, ModelError};

#[derive(Debug, Error, PartialEq)]
pub enum ExerciseError {
    #[error("{field} = {value}: {reason}")]
    Value {
        field: &'static str,
        value: f64,
        reason: String,
    },
    #[error("reference joint {joint} is not driven by this supervisor (joints: {known})")]
    UnknownJoint { joint: JointId, known: String },
    #[error("reference.axis is zero: a handle reference needs a direction")]
    ZeroAxis,
    #[error(
        "no force budget for contact point {point}: add it to [supervisor] contact_force_max_n"
    )]
    NoForceBudget { point: &'static str },
}

fn within(field: &'static str, value: f64, max: f64, max_key: &str) -> Result<(), ExerciseError> {
    if value.is_finite() && (0.0..=max).contains(&value) {
        Ok(())
    } else {
        Err(ExerciseError::Value {
            field,
            value,
            reason: format!("must be in [0, {max}] ([supervisor] {max_key})"),
        })
    }
}

/// Checks an operator's exercise against the configured limits.
pub fn validate(
    spec: &ExerciseSpec,
    config: &SupervisorConfig,
    joints: &[JointId],
) -> Result<(), ExerciseError> {
    match *spec {
        ExerciseSpec::Transparent => Ok(()),
        ExerciseSpec::Joint {
            stiffness_nm_per_rad,
            damping_nms_per_rad,
            reference,
            ..
        } => {
            within(
                "stiffness_nm_per_rad",
                stiffness_nm_per_rad,
                config.joint_stiffness_max_nm_per_rad,
                "joint_stiffness_max_nm_per_rad",
            )?;
            within(
                "damping_nms_per_rad",
                damping_nms_per_rad,
                config.joint_damping_max_nms_per_rad,
                "joint_damping_max_nms_per_rad",
            )?;
            within(
                "reference.amplitude_rad",
                reference.amplitude_rad,
                config.reference_amplitude_max_rad,
                "reference_amplitude_max_rad",
            )?;
            within(
                "reference.frequency_hz",
                reference.frequency_hz,
                config.reference_frequency_max_hz,
                "reference_frequency_max_hz",
            )?;
            if let Some(joint) = reference.joint
                && !joints.contains(&joint)
            {
                return Err(ExerciseError::UnknownJoint {
                    joint,
                    known: joints
                        .iter()
                        .map(JointId::to_string)
                        .collect::<Vec<_>>()
                        .join(", "),
                });
            }
            Ok(())
        }
        ExerciseSpec::Handle {
            stiffness_n_per_m,
            damping_ns_per_m,
            reference,
            ..
        }
        | ExerciseSpec::Point {
            stiffness_n_per_m,
            damping_ns_per_m,
            reference,
            ..
        } => {
            if let Some(point) = spec.contact_point() {
                force_budget_n(config, point)?;
            }
            within(
                "stiffness_n_per_m",
                stiffness_n_per_m,
                config.handle_stiffness_max_n_per_m,
                "handle_stiffness_max_n_per_m",
            )?;
            within(
                "damping_ns_per_m",
                damping_ns_per_m,
                config.handle_damping_max_ns_per_m,
                "handle_damping_max_ns_per_m",
            )?;
            within(
                "reference.amplitude_m",
                reference.amplitude_m,
                config.reference_amplitude_max_m,
                "reference_amplitude_max_m",
            )?;
            within(
                "reference.frequency_hz",
                reference.frequency_hz,
                config.reference_frequency_max_hz,
                "reference_frequency_max_hz",
            )?;
            let axis = Vector3::from(reference.axis);
            if axis.norm().is_nan() || axis.norm() <= 1e-9 {
                return Err(ExerciseError::ZeroAxis);
            }
            Ok(())
        }
    }
}

/// The force budget of a Cartesian exercise at `point`: the paper's handle budget at the
/// handle, the configured `contact_force_max_n` elsewhere (an error if there is none).
pub fn force_budget_n(
    config: &SupervisorConfig,
    point: ContactPoint,
) -> Result<f64, ExerciseError> {
    match point {
        ContactPoint::Handle => Ok(config.handle_force_max_n),
        other => config
            .contact_force_max_n
            .get(other.frame())
            .copied()
            .ok_or(ExerciseError::NoForceBudget {
                point: other.frame(),
            }),
    }
}

/// A running exercise: the spec and where the arm was when it started.
#[derive(Debug, Clone)]
pub struct Exercise {
    spec: ExerciseSpec,
    start_s: f64,
    q0_rad: Vec<f64>,
    /// Where the exercise's contact point was at the start (the handle's for
    /// joint-space exercises, unused there).
    point0_m: Vector3<f64>,
    /// The force budget at that point, N.
    force_max_n: f64,
    /// Index of the reference joint, if the reference moves one.
    moving_joint: Option<usize>,
}

/// What an exercise produced besides the torques.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ExerciseReport {
    /// The contact point's force before the budget, N (0 for joint-space exercises).
    pub handle_force_n: f64,
    /// The budget scaled the force down.
    pub force_limited: bool,
}

impl Exercise {
    /// Starts `spec` (already validated) at time `t_s` with the arm at `q_rad`.
    pub fn start(
        spec: ExerciseSpec,
        t_s: f64,
        q_rad: &[f64],
        model: &ExoModel,
        force_max_n: f64,
    ) -> Result<Self, ModelError> {
        let frame = spec
            .contact_point()
            .map_or(HANDLE_FRAME, ContactPoint::frame);
        let point0_m = model.point_m(q_rad, frame)?;
        let moving_joint = match spec {
            ExerciseSpec::Joint { reference, .. } => reference
                .joint
                .and_then(|j| model.joints().iter().position(|&k| k == j)),
            _ => None,
        };
        Ok(Self {
            spec,
            start_s: t_s,
            q0_rad: q_rad.to_vec(),
            point0_m,
            force_max_n,
            moving_joint,
        })
    }

    pub fn spec(&self) -> &ExerciseSpec {
        &self.spec
    }

    /// `(offset, rate)` of a sine reference `a sin(2 pi f (t - t0))`.
    fn sine(&self, t_s: f64, amplitude: f64, frequency_hz: f64) -> (f64, f64) {
        let w = TAU * frequency_hz;
        let (s, c) = (w * (t_s - self.start_s)).sin_cos();
        (amplitude * s, amplitude * w * c)
    }

    /// `tau_l^D` of every joint into `out`.
    pub fn torques(
        &self,
        t_s: f64,
        q_rad: &[f64],
        qd_rad_per_s: &[f64],
        model: &ExoModel,
        out: &mut [f64],
    ) -> Result<ExerciseReport, ModelError> {
        out.iter_mut().for_each(|v| *v = 0.0);
        match self.spec {
            ExerciseSpec::Transparent => Ok(ExerciseReport::default()),
            ExerciseSpec::Joint {
                direction,
                stiffness_nm_per_rad: k,
                damping_nms_per_rad: d,
                reference,
            } => {
                let (offset, rate) =
                    self.sine(t_s, reference.amplitude_rad, reference.frequency_hz);
                for (i, tau) in out.iter_mut().enumerate() {
                    let (r, rd) = if Some(i) == self.moving_joint {
                        (self.q0_rad[i] + offset, rate)
                    } else {
                        (self.q0_rad[i], 0.0)
                    };
                    let (q, qd) = (q_rad[i], qd_rad_per_s[i]);
                    *tau = match direction {
                        Direction::Assist => -k * (r - q) - d * (rd - qd),
                        Direction::Resist => k * (r - q) + d * qd,
                    };
                }
                Ok(ExerciseReport::default())
            }
            ExerciseSpec::Handle {
                direction,
                stiffness_n_per_m: k,
                damping_ns_per_m: d,
                reference,
            }
            | ExerciseSpec::Point {
                direction,
                stiffness_n_per_m: k,
                damping_ns_per_m: d,
                reference,
                ..
            } => {
                let frame = self
                    .spec
                    .contact_point()
                    .map_or(HANDLE_FRAME, ContactPoint::frame);
                let handle_force_max_n = self.force_max_n;
                let axis = Vector3::from(reference.axis).normalize();
                let (offset, rate) = self.sine(t_s, reference.amplitude_m, reference.frequency_hz);
                let p_ref = self.point0_m + axis * offset;
                let v_ref = axis * rate;
                let p = model.point_m(q_rad, frame)?;
                let jacobian = model.point_jacobian(q_rad, frame)?;
                let v = &jacobian * DVector::from_column_slice(qd_rad_per_s);
                let mut force = match direction {
                    Direction::Assist => k * (p_ref - p) + d * (v_ref - v),
                    Direction::Resist => -k * (p_ref - p) - d * v,
                };
                let magnitude = force.norm();
                let force_limited = magnitude > handle_force_max_n;
                if force_limited {
                    force *= handle_force_max_n / magnitude;
                }
                let tau = jacobian.transpose() * force;
                for (o, t) in out.iter_mut().zip(tau.iter()) {
                    *o = -t;
                }
                Ok(ExerciseReport {
                    handle_force_n: magnitude,
                    force_limited,
                })
            }
        }
    }
}

/// A bumpless switch: the output goes from the old source to the new one along a
/// smoothstep over `duration_s`, so neither the value nor its rate jumps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Crossfade {
    start_s: f64,
    duration_s: f64,
}

impl Crossfade {
    pub fn new(start_s: f64, duration_s: f64) -> Self {
        Self {
            start_s,
            duration_s,
        }
    }

    /// Weight of the new source at `t_s`, from 0 to 1.
    pub fn weight(&self, t_s: f64) -> f64 {
        if self.duration_s <= 0.0 {
            return 1.0;
        }
        let s = ((t_s - self.start_s) / self.duration_s).clamp(0.0, 1.0);
        s * s * (3.0 - 2.0 * s)
    }

    pub fn done(&self, t_s: f64) -> bool {
        t_s - self.start_s >= self.duration_s
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use protocol::{HandleReference, JointReference, SystemConfig};
    use std::collections::BTreeMap;

    fn setup() -> (ExoModel, SupervisorConfig) {
        let config = SystemConfig::embedded().unwrap();
        let joints: Vec<JointId> = ["J1", "J2", "J3", "J4"]
            .iter()
            .map(|n| n.parse().unwrap())
            .collect();
        let model =
            ExoModel::load(None, &joints, &BTreeMap::from([(String::from("J5"), 0.0)])).unwrap();
        (model, config.supervisor.unwrap())
    }

    const Q: [f64; 4] = [0.3, 0.4, 0.2, 0.9];

    fn joint_spring(direction: Direction, k: f64) -> ExerciseSpec {
        ExerciseSpec::Joint {
            direction,
            stiffness_nm_per_rad: k,
            damping_nms_per_rad: 0.0,
            reference: JointReference {
                joint: None,
                amplitude_rad: 0.0,
                frequency_hz: 0.0,
            },
        }
    }

    #[test]
    fn transparent_asks_for_nothing() {
        let (model, cfg) = setup();
        let ex = Exercise::start(
            ExerciseSpec::Transparent,
            0.0,
            &Q,
            &model,
            cfg.handle_force_max_n,
        )
        .unwrap();
        let mut out = [1.0; 4];
        ex.torques(1.0, &[0.5; 4], &[1.0; 4], &model, &mut out)
            .unwrap();
        assert_eq!(out, [0.0; 4]);
    }

    /// Displaced above its reference, an assist spring pushes the link back down
    /// (exoskeleton torque -tau_l^D < 0); a resist spring pushes it further up.
    #[test]
    fn assist_pulls_back_and_resist_pushes_away() {
        let (model, cfg) = setup();
        let mut out = [0.0; 4];
        let mut q = Q;
        q[1] += 0.1;
        let assist = Exercise::start(
            joint_spring(Direction::Assist, 100.0),
            0.0,
            &Q,
            &model,
            cfg.handle_force_max_n,
        )
        .unwrap();
        assist
            .torques(0.5, &q, &[0.0; 4], &model, &mut out)
            .unwrap();
        assert!((out[1] - 10.0).abs() < 1e-12 && out[0] == 0.0, "{out:?}");
        let resist = Exercise::start(
            joint_spring(Direction::Resist, 100.0),
            0.0,
            &Q,
            &model,
            cfg.handle_force_max_n,
        )
        .unwrap();
        resist
            .torques(0.5, &q, &[0.0; 4], &model, &mut out)
            .unwrap();
        assert!((out[1] + 10.0).abs() < 1e-12, "{out:?}");
    }

    #[test]
    fn resist_damping_always_dissipates() {
        let (model, cfg) = setup();
        let spec = ExerciseSpec::Joint {
            direction: Direction::Resist,
            stiffness_nm_per_rad: 0.0,
            damping_nms_per_rad: 10.0,
            reference: JointReference {
                joint: Some("J2".parse().unwrap()),
                amplitude_rad: 0.3,
                frequency_hz: 0.2,
            },
        };
        let ex = Exercise::start(spec, 0.0, &Q, &model, cfg.handle_force_max_n).unwrap();
        let mut out = [0.0; 4];
        for (t, qd) in [(0.1, 0.5), (1.3, -0.7), (2.2, 0.2)] {
            let qd = [qd; 4];
            ex.torques(t, &Q, &qd, &model, &mut out).unwrap();
            for i in 0..4 {
                // Power delivered by the exoskeleton: (-tau_l^D) qd <= 0.
                assert!(-out[i] * qd[i] <= 0.0, "t {t} joint {i}");
            }
        }
    }

    #[test]
    fn handle_spring_goes_through_the_jacobian_and_respects_the_budget() {
        let (model, cfg) = setup();
        let spec = ExerciseSpec::Handle {
            direction: Direction::Assist,
            stiffness_n_per_m: 1000.0,
            damping_ns_per_m: 0.0,
            reference: HandleReference {
                axis: [0.0, 0.0, 1.0],
                amplitude_m: 0.0,
                frequency_hz: 0.0,
            },
        };
        let ex = Exercise::start(spec, 0.0, &Q, &model, cfg.handle_force_max_n).unwrap();
        let mut q = Q;
        q[3] += 0.02;
        let mut out = [0.0; 4];
        let report = ex.torques(0.0, &q, &[0.0; 4], &model, &mut out).unwrap();
        let p0 = model.point_m(&Q, HANDLE_FRAME).unwrap();
        let p = model.point_m(&q, HANDLE_FRAME).unwrap();
        let force = 1000.0 * (p0 - p);
        assert!(!report.force_limited);
        let jac = model.point_jacobian(&q, HANDLE_FRAME).unwrap();
        let want = -(jac.transpose() * force);
        for i in 0..4 {
            assert!((out[i] - want[i]).abs() < 1e-9);
        }
        // Far away: the force is scaled to the budget.
        q[3] += 0.5;
        let report = ex.torques(0.0, &q, &[0.0; 4], &model, &mut out).unwrap();
        assert!(report.force_limited && report.handle_force_n > 100.0);
        let jac = model.point_jacobian(&q, HANDLE_FRAME).unwrap();
        // The joint torques are those of a force of exactly the budget's size.
        let f = (&jac * jac.transpose())
            .try_inverse()
            .map(|inv| inv * (&jac * DVector::from_column_slice(&out)))
            .unwrap();
        assert!((f.norm() - 100.0).abs() < 1e-6, "{}", f.norm());
    }

    #[test]
    fn operator_limits_are_enforced_by_name() {
        let (model, cfg) = setup();
        let err =
            validate(&joint_spring(Direction::Assist, 1e4), &cfg, model.joints()).unwrap_err();
        assert!(
            err.to_string().contains("stiffness_nm_per_rad = 10000"),
            "{err}"
        );
        assert!(
            err.to_string().contains("joint_stiffness_max_nm_per_rad"),
            "{err}"
        );
        let spec = ExerciseSpec::Joint {
            direction: Direction::Assist,
            stiffness_nm_per_rad: 10.0,
            damping_nms_per_rad: 1.0,
            reference: JointReference {
                joint: Some("J7".parse().unwrap()),
                amplitude_rad: 0.1,
                frequency_hz: 0.1,
            },
        };
        let err = validate(&spec, &cfg, model.joints()).unwrap_err();
        assert!(err.to_string().contains("J7"), "{err}");
        let spec = ExerciseSpec::Handle {
            direction: Direction::Assist,
            stiffness_n_per_m: 10.0,
            damping_ns_per_m: 1.0,
            reference: HandleReference {
                axis: [0.0; 3],
                amplitude_m: 0.1,
                frequency_hz: 0.1,
            },
        };
        assert_eq!(
            validate(&spec, &cfg, model.joints()),
            Err(ExerciseError::ZeroAxis)
        );
        assert!(validate(&joint_spring(Direction::Resist, -1.0), &cfg, model.joints()).is_err());
    }

    #[test]
    fn crossfade_is_smooth_and_bounded() {
        let fade = Crossfade::new(1.0, 2.0);
        assert_eq!(fade.weight(0.0), 0.0);
        assert_eq!(fade.weight(1.0), 0.0);
        assert!((fade.weight(2.0) - 0.5).abs() < 1e-12);
        assert_eq!(fade.weight(3.0), 1.0);
        assert!(fade.done(3.0) && !fade.done(2.9));
        let mut last = 0.0;
        for i in 0..=300 {
            let w = fade.weight(1.0 + i as f64 * 0.01);
            // Largest slope of the smoothstep is 1.5 / duration.
            assert!(w >= last && w - last <= 1.5 / 2.0 * 0.01 + 1e-12);
            last = w;
        }
    }

    /// A spring at the forearm cuff acts through the cuff's own Jacobian, within the
    /// cuff's configured budget (not the handle's); a point without a budget is refused.
    #[test]
    fn cuff_spring_uses_the_cuffs_jacobian_and_budget() {
        let (model, mut cfg) = setup();
        let spec = ExerciseSpec::Point {
            point: ContactPoint::ForearmCuff,
            direction: Direction::Assist,
            stiffness_n_per_m: 1000.0,
            damping_ns_per_m: 0.0,
            reference: HandleReference {
                axis: [0.0, 0.0, 1.0],
                amplitude_m: 0.0,
                frequency_hz: 0.0,
            },
        };
        let joints = model.joints().to_vec();
        validate(&spec, &cfg, &joints).unwrap();
        let budget = force_budget_n(&cfg, ContactPoint::ForearmCuff).unwrap();
        assert_eq!(budget, cfg.contact_force_max_n["forearm_cuff"]);
        assert!(budget < cfg.handle_force_max_n);
        let ex = Exercise::start(spec, 0.0, &Q, &model, budget).unwrap();
        let mut q = Q;
        q[3] += 0.02;
        let mut out = [0.0; 4];
        let report = ex.torques(0.0, &q, &[0.0; 4], &model, &mut out).unwrap();
        assert!(!report.force_limited);
        let p0 = model.point_m(&Q, "forearm_cuff").unwrap();
        let p = model.point_m(&q, "forearm_cuff").unwrap();
        let jac = model.point_jacobian(&q, "forearm_cuff").unwrap();
        let want = -(jac.transpose() * (1000.0 * (p0 - p)));
        for i in 0..4 {
            assert!((out[i] - want[i]).abs() < 1e-9, "{out:?} vs {want:?}");
        }
        // The forearm cuff is beyond the elbow: moving J4 moves it, unlike the upper-arm
        // cuff, whose Jacobian has no J4 column.
        let jac_upper = model.point_jacobian(&q, "upper_arm_cuff").unwrap();
        assert!(jac_upper.column(3).norm() < 1e-12);
        assert!(jac.column(3).norm() > 0.05);
        q[3] += 0.6;
        let report = ex.torques(0.0, &q, &[0.0; 4], &model, &mut out).unwrap();
        assert!(report.force_limited && report.handle_force_n > budget);
        cfg.contact_force_max_n.remove("forearm_cuff");
        let err = validate(&spec, &cfg, &joints).unwrap_err();
        assert!(err.to_string().contains("forearm_cuff"), "{err}");
    }
}
