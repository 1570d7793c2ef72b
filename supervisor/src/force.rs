//! The force the patient applies at a contact point, estimated from the agents' joint
//! estimates: each agent's Kalman filter estimates `tau_lg^ = tau_l + tau_g` on its joint
//! from the torque sensor alone; minus the modelled gravity that leaves the interaction
//! torque `tau_l^`, and `tau_l = J^T F` for a force `F` at the point (the point's
//! Jacobian `J`, 3 x joints). `F` is the least-squares solution through the singular
//! value decomposition of `J`, keeping only the directions the joints can feel: a
//! direction whose singular value is below `min_singular_value_m` (near a singular pose,
//! or along the upper arm, which no joint torque resists) is reported as unobservable
//! instead of being amplified into noise.

use nalgebra::{DVector, Matrix3xX, Vector3};
use serde::Serialize;

/// Directions with a smaller singular value (m of point motion per rad) are dropped:
/// at 0.02 m/rad, 0.1 Nm of torque error would already be 5 N of force error.
pub const MIN_SINGULAR_VALUE_M: f64 = 0.02;

/// One estimate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ForceEstimate {
    /// Least-squares force in the observable directions, base frame, N.
    pub force_n: [f64; 3],
    pub magnitude_n: f64,
    /// How many of the three directions the joints can feel (3: all).
    pub observable_directions: usize,
    /// Smallest and largest singular values of `J`, m/rad.
    pub min_singular_value_m: f64,
    pub max_singular_value_m: f64,
    /// `|J^T F - tau_l^|`: the part of the joint torques no force at this point explains
    /// (other contacts, model error, noise), Nm.
    pub residual_nm: f64,
    /// Unit vector of the least observable direction (the one dropped first).
    pub weakest_direction: [f64; 3],
}

/// Least-squares `F` with `J^T F = tau_l`, over the directions whose singular value is
/// at least `min_singular_value_m`. `None` if a value is not finite or the sizes differ.
pub fn estimate(
    jacobian: &Matrix3xX<f64>,
    tau_l_nm: &[f64],
    min_singular_value_m: f64,
) -> Option<ForceEstimate> {
    if jacobian.ncols() != tau_l_nm.len()
        || tau_l_nm.iter().any(|t| !t.is_finite())
        || jacobian.iter().any(|v| !v.is_finite())
    {
        return None;
    }
    let tau = DVector::from_column_slice(tau_l_nm);
    // J^T = U S V^T with J^T (joints x 3): F = V S^-1 U^T tau over the kept values.
    let jt = jacobian.transpose();
    let svd = jt.clone().svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut force = Vector3::zeros();
    let mut kept = 0;
    let (mut smin, mut smax) = (f64::INFINITY, 0.0f64);
    let mut weakest = Vector3::zeros();
    for (i, &s) in svd.singular_values.iter().enumerate() {
        let direction = v_t.row(i).transpose();
        if s < smin {
            smin = s;
            weakest = Vector3::new(direction[0], direction[1], direction[2]);
        }
        smax = smax.max(s);
        if s >= min_singular_value_m {
            let coeff = u.column(i).dot(&tau) / s;
            force += Vector3::new(direction[0], direction[1], direction[2]) * coeff;
            kept += 1;
        }
    }
    // A 3-column J^T has at most three values; fewer joints than three leave the rest 0.
    if svd.singular_values.len() < 3 {
        smin = 0.0;
    }
    let residual = (&jt * force - &tau).norm();
    Some(ForceEstimate {
        force_n: [force.x, force.y, force.z],
        magnitude_n: force.norm(),
        observable_directions: kept,
        min_singular_value_m: smin,
        max_singular_value_m: smax,
        residual_nm: residual,
        weakest_direction: [weakest.x, weakest.y, weakest.z],
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    use crate::model::{ExoModel, HANDLE_FRAME};
    use protocol::JointId;

    fn model() -> ExoModel {
        let joints: Vec<JointId> = ["J1", "J2", "J3", "J4"]
            .iter()
            .map(|j| j.parse().unwrap())
            .collect();
        ExoModel::load(None, &joints, &BTreeMap::from([(String::from("J5"), 0.0)])).unwrap()
    }

    #[test]
    fn a_force_at_the_handle_is_recovered_from_its_joint_torques() {
        let m = model();
        let q = [0.3, 0.4, 0.2, 0.9];
        let j = m.point_jacobian(&q, HANDLE_FRAME).unwrap();
        let f = Vector3::new(12.0, -8.0, 15.0);
        let tau = j.transpose() * f;
        let e = estimate(&j, tau.as_slice(), MIN_SINGULAR_VALUE_M).unwrap();
        assert_eq!(e.observable_directions, 3);
        for k in 0..3 {
            assert!((e.force_n[k] - f[k]).abs() < 1e-9, "{e:?}");
        }
        assert!(e.residual_nm < 1e-9);
        // Torque noise maps to force error through 1/sigma: bounded by the smallest value.
        let noisy: Vec<f64> = tau
            .iter()
            .enumerate()
            .map(|(i, t)| t + 0.1 * (i as f64 - 1.5))
            .collect();
        let e2 = estimate(&j, &noisy, MIN_SINGULAR_VALUE_M).unwrap();
        let err = (Vector3::from(e2.force_n) - f).norm();
        let tau_err = (DVector::from_vec(noisy) - tau).norm();
        assert!(err <= tau_err / e2.min_singular_value_m + 1e-9, "{err}");
    }

    /// The upper-arm cuff sits on J3's axis and above J4: a push along the upper arm
    /// produces no joint torque, so that direction is reported unobservable rather than
    /// invented, and the other two are still recovered.
    #[test]
    fn the_upper_arm_cuff_cannot_feel_a_push_along_the_arm() {
        let m = model();
        let q = [0.3, 0.4, 0.2, 0.9];
        let j = m.point_jacobian(&q, "upper_arm_cuff").unwrap();
        let e0 = estimate(&j, &[0.0; 4], MIN_SINGULAR_VALUE_M).unwrap();
        assert_eq!(e0.observable_directions, 2, "{e0:?}");
        let along = Vector3::from(e0.weakest_direction);
        let across = along.cross(&Vector3::z()).normalize() * 20.0;
        let f = across + along * 30.0;
        let tau = j.transpose() * f;
        let e = estimate(&j, tau.as_slice(), MIN_SINGULAR_VALUE_M).unwrap();
        let got = Vector3::from(e.force_n);
        assert!((got - across).norm() < 1e-6, "{got:?} vs {across:?}");
    }

    #[test]
    fn bad_inputs_give_no_estimate() {
        let m = model();
        let j = m
            .point_jacobian(&[0.3, 0.4, 0.2, 0.9], HANDLE_FRAME)
            .unwrap();
        assert!(estimate(&j, &[0.0; 3], MIN_SINGULAR_VALUE_M).is_none());
        assert!(estimate(&j, &[0.0, f64::NAN, 0.0, 0.0], MIN_SINGULAR_VALUE_M).is_none());
    }
}
