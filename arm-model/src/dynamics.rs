//! The rigid-body algorithms, on a snapshot of the chain in the base frame.
//!
//! Everything is computed in base (world) coordinates: with five joints the cost of
//! rotating each body's inertia into the base frame is negligible, and one frame for all
//! vectors keeps the recursions short enough to check by eye.
//!
//! - [`rnea`]: recursive Newton-Euler inverse dynamics, `tau = M qdd + C qd + dU/dq`
//!   when the base is given the acceleration `-g` (the usual trick that makes gravity
//!   act on every body).
//! - [`crba`]: composite rigid bodies, the mass matrix column by column.
//! - [`kinetic_energy_j`]: from body velocities, independently of `M`, so tests can
//!   compare the two.

use nalgebra::{DMatrix, DVector, Isometry3, Matrix3, Vector3};

use crate::load::Body;

/// One body at one configuration, all in base coordinates.
#[derive(Debug, Clone, Copy)]
pub(crate) struct WorldBody {
    /// Origin of the body frame: a point on the joint axis.
    pub origin_m: Vector3<f64>,
    /// Unit joint axis.
    pub axis: Vector3<f64>,
    pub com_m: Vector3<f64>,
    pub inertia_com_kg_m2: Matrix3<f64>,
    pub mass_kg: f64,
}

/// `base_from_body` of every body for joint angles `q_rad` (length = number of bodies).
pub(crate) fn body_poses(bodies: &[Body], q_rad: &[f64]) -> Vec<Isometry3<f64>> {
    let mut poses = Vec::with_capacity(bodies.len());
    let mut base_from_parent = Isometry3::identity();
    for (body, &q) in bodies.iter().zip(q_rad) {
        let joint_rotation = nalgebra::UnitQuaternion::from_axis_angle(&body.axis, q);
        let base_from_body = base_from_parent
            * body.parent_from_body_at_zero
            * Isometry3::from_parts(nalgebra::Translation3::identity(), joint_rotation);
        poses.push(base_from_body);
        base_from_parent = base_from_body;
    }
    poses
}

pub(crate) fn world_bodies(bodies: &[Body], poses: &[Isometry3<f64>]) -> Vec<WorldBody> {
    bodies
        .iter()
        .zip(poses)
        .map(|(body, base_from_body)| {
            let rotation = base_from_body.rotation.to_rotation_matrix();
            let r = rotation.matrix();
            WorldBody {
                origin_m: base_from_body.translation.vector,
                axis: r * body.axis.into_inner(),
                com_m: base_from_body.transform_point(&body.com_m.into()).coords,
                inertia_com_kg_m2: r * body.inertia_com_kg_m2 * r.transpose(),
                mass_kg: body.mass_kg,
            }
        })
        .collect()
}

/// Inverse dynamics: the joint torques that produce `qdd` at velocity `qd` while the
/// base accelerates linearly at `base_accel_m_s2`. With `base_accel = -g` this is
/// `M qdd + C qd + dU/dq`; with zero base acceleration and `qdd = 0` it is `C qd`.
pub(crate) fn rnea(
    wb: &[WorldBody],
    qd: &[f64],
    qdd: &[f64],
    base_accel_m_s2: Vector3<f64>,
) -> DVector<f64> {
    let n = wb.len();
    let mut force = vec![Vector3::zeros(); n];
    let mut moment_com = vec![Vector3::zeros(); n];

    // Outward: velocities and accelerations of each body (the base is still).
    let mut omega = Vector3::zeros();
    let mut omega_dot = Vector3::zeros();
    let mut accel_origin = base_accel_m_s2;
    let mut previous_origin = wb.first().map_or_else(Vector3::zeros, |b| b.origin_m);
    for i in 0..n {
        let b = &wb[i];
        // The new origin is a point of the parent body: rigid-body acceleration transfer.
        let r = b.origin_m - previous_origin;
        accel_origin += omega_dot.cross(&r) + omega.cross(&omega.cross(&r));
        let axis_qd = b.axis * qd[i];
        omega_dot += b.axis * qdd[i] + omega.cross(&axis_qd);
        omega += axis_qd;
        let rc = b.com_m - b.origin_m;
        let accel_com = accel_origin + omega_dot.cross(&rc) + omega.cross(&omega.cross(&rc));
        force[i] = accel_com * b.mass_kg;
        let inertia = &b.inertia_com_kg_m2;
        moment_com[i] = inertia * omega_dot + omega.cross(&(inertia * omega));
        previous_origin = b.origin_m;
    }

    // Inward: the wrench each joint transmits, as force and moment about its origin.
    let mut tau = DVector::zeros(n);
    let mut transmitted_force = Vector3::zeros();
    let mut transmitted_moment = Vector3::zeros();
    for i in (0..n).rev() {
        let b = &wb[i];
        let moment_from_child = match wb.get(i + 1) {
            Some(child) => {
                transmitted_moment + (child.origin_m - b.origin_m).cross(&transmitted_force)
            }
            None => Vector3::zeros(),
        };
        transmitted_moment =
            moment_com[i] + (b.com_m - b.origin_m).cross(&force[i]) + moment_from_child;
        transmitted_force += force[i];
        tau[i] = b.axis.dot(&transmitted_moment);
    }
    tau
}

/// Composite-rigid-body mass matrix. For each joint j the bodies j..n move as one rigid
/// composite; accelerating it at unit `qdd_j` from rest needs a wrench whose projection
/// on every joint axis i <= j is `M[i][j]`. The composite's spatial inertia is kept about
/// the base origin so that the suffix sums are plain additions.
pub(crate) fn crba(wb: &[WorldBody]) -> DMatrix<f64> {
    let n = wb.len();
    let mut m = DMatrix::zeros(n, n);
    let mut mass_kg = 0.0;
    let mut first_moment_kg_m = Vector3::zeros();
    let mut inertia_origin_kg_m2 = Matrix3::zeros();
    for j in (0..n).rev() {
        let b = &wb[j];
        mass_kg += b.mass_kg;
        first_moment_kg_m += b.com_m * b.mass_kg;
        inertia_origin_kg_m2 +=
            b.inertia_com_kg_m2 + crate::load::parallel_axis(b.mass_kg, &b.com_m);

        let omega_dot = b.axis;
        // Acceleration of the composite's point that is at the base origin.
        let accel_at_origin = b.origin_m.cross(&b.axis);
        let force = accel_at_origin * mass_kg + omega_dot.cross(&first_moment_kg_m);
        let moment_at_origin =
            inertia_origin_kg_m2 * omega_dot + first_moment_kg_m.cross(&accel_at_origin);
        for i in 0..=j {
            let moment_at_joint = moment_at_origin - wb[i].origin_m.cross(&force);
            let mij = wb[i].axis.dot(&moment_at_joint);
            m[(i, j)] = mij;
            m[(j, i)] = mij;
        }
    }
    m
}

/// `sum 0.5 m |v_com|^2 + 0.5 w . I w` from an outward velocity pass.
pub(crate) fn kinetic_energy_j(wb: &[WorldBody], qd: &[f64]) -> f64 {
    let mut omega = Vector3::zeros();
    let mut velocity_origin = Vector3::zeros();
    let mut previous_origin = wb.first().map_or_else(Vector3::zeros, |b| b.origin_m);
    let mut energy_j = 0.0;
    for (b, &qdi) in wb.iter().zip(qd) {
        velocity_origin += omega.cross(&(b.origin_m - previous_origin));
        omega += b.axis * qdi;
        let velocity_com = velocity_origin + omega.cross(&(b.com_m - b.origin_m));
        energy_j += 0.5 * b.mass_kg * velocity_com.norm_squared()
            + 0.5 * omega.dot(&(b.inertia_com_kg_m2 * omega));
        previous_origin = b.origin_m;
    }
    energy_j
}

/// `U = -sum m g . c`, zero with every centre of mass at the base origin's height.
pub(crate) fn potential_energy_j(wb: &[WorldBody], gravity_m_s2: &Vector3<f64>) -> f64 {
    wb.iter()
        .map(|b| -b.mass_kg * gravity_m_s2.dot(&b.com_m))
        .sum()
}
