//! Invariants of the model: gravity is -dU/dq, M is the Hessian of the kinetic energy,
//! C qd satisfies the Christoffel and passivity identities, the free chain conserves
//! energy, Jacobians are derivatives of poses; hand-derived formulas on small chains;
//! the shipped URDF's structure and orders of magnitude; bad URDFs give errors that name
//! the problem.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::f64::consts::FRAC_PI_2;

use approx::assert_relative_eq;
use nalgebra::{DMatrix, DVector, Rotation3, Vector3};
use proptest::prelude::*;

use crate::{
    ArmModel, ArmModelError, EXOSKELETON_JOINT_NAMES, RIGHT_ARM_URDF, STANDARD_GRAVITY_M_S2,
};

const G: f64 = STANDARD_GRAVITY_M_S2;

fn arm() -> ArmModel {
    ArmModel::embedded_right_arm().expect("shipped URDF loads")
}

/// A pose inside the joint limits, from fractions in [0, 1].
fn pose_in_limits(model: &ArmModel, fractions: &[f64]) -> Vec<f64> {
    (0..model.dof())
        .map(|i| {
            let l = model.joint_limits(i);
            l.lower_rad + fractions[i] * (l.upper_rad - l.lower_rad)
        })
        .collect()
}

/// Deterministic pseudo-random numbers in [0, 1) (64-bit LCG), for the non-proptest
/// tests that need a few reproducible random states.
struct Lcg(u64);
impl Lcg {
    fn next_unit(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Two links along +x at zero, both on axes parallel to y, so positive angles turn the
/// links downward and tau_g = m g l cos(angle) is positive.
#[allow(clippy::too_many_arguments)]
fn two_link_urdf(m1: f64, l1c: f64, len1: f64, i1: f64, m2: f64, l2c: f64, i2: f64) -> String {
    format!(
        r#"<robot name="two_link">
  <link name="base"/>
  <joint name="a" type="revolute">
    <parent link="base"/><child link="link1"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" velocity="1" effort="100"/>
  </joint>
  <link name="link1">
    <inertial><origin xyz="{l1c} 0 0"/><mass value="{m1}"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="{i1}" iyz="0" izz="{i1}"/></inertial>
  </link>
  <joint name="b" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="{len1} 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" velocity="1" effort="100"/>
  </joint>
  <link name="link2">
    <inertial><origin xyz="{l2c} 0 0"/><mass value="{m2}"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="{i2}" iyz="0" izz="{i2}"/></inertial>
  </link>
  <joint name="tip_mount" type="fixed">
    <parent link="link2"/><child link="tip"/>
    <origin xyz="0.4 0 0"/>
  </joint>
  <link name="tip"/>
</robot>"#
    )
}

fn numeric_gradient(f: impl Fn(&[f64]) -> f64, q: &[f64], h: f64) -> DVector<f64> {
    DVector::from_iterator(
        q.len(),
        (0..q.len()).map(|i| {
            let mut plus = q.to_vec();
            let mut minus = q.to_vec();
            plus[i] += h;
            minus[i] -= h;
            (f(&plus) - f(&minus)) / (2.0 * h)
        }),
    )
}

/// dM/dq_k by central differences.
fn mass_matrix_derivative(model: &ArmModel, q: &[f64], k: usize, h: f64) -> DMatrix<f64> {
    let mut plus = q.to_vec();
    let mut minus = q.to_vec();
    plus[k] += h;
    minus[k] -= h;
    (model.mass_matrix(&plus) - model.mass_matrix(&minus)) / (2.0 * h)
}

fn fractions() -> impl Strategy<Value = Vec<f64>> {
    prop::collection::vec(0.0..1.0f64, 5)
}

fn velocities() -> impl Strategy<Value = Vec<f64>> {
    prop::collection::vec(-1.5..1.5f64, 5)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn gravity_is_minus_gradient_of_potential(f in fractions()) {
        let model = arm();
        let q = pose_in_limits(&model, &f);
        let numeric = -numeric_gradient(|q| model.potential_energy_j(q), &q, 1e-6);
        let analytic = model.gravity_torques_nm(&q);
        prop_assert!((analytic - &numeric).amax() < 1e-6 * (1.0 + numeric.amax()));
    }

    #[test]
    fn mass_matrix_is_symmetric_positive_definite(f in fractions()) {
        let model = arm();
        let m = model.mass_matrix(&pose_in_limits(&model, &f));
        prop_assert!((&m - m.transpose()).amax() < 1e-12);
        let eigen = m.clone().symmetric_eigen();
        prop_assert!(eigen.eigenvalues.min() > 0.0, "eigenvalues {}", eigen.eigenvalues);
        prop_assert!(m.cholesky().is_some());
    }

    /// KE is quadratic in qd, so polarisation gives M exactly:
    /// M_ij = KE(e_i + e_j) - KE(e_i) - KE(e_j). KE comes from body velocities, M from the
    /// CRBA: two independent computations.
    #[test]
    fn mass_matrix_is_hessian_of_kinetic_energy(f in fractions(), qd in velocities()) {
        let model = arm();
        let q = pose_in_limits(&model, &f);
        let m = model.mass_matrix(&q);
        let n = model.dof();
        let unit = |i: usize| { let mut e = vec![0.0; n]; e[i] = 1.0; e };
        for i in 0..n {
            for j in 0..n {
                let mut both = unit(i);
                both[j] += 1.0;
                let hessian_ij = if i == j {
                    2.0 * model.kinetic_energy_j(&q, &unit(i))
                } else {
                    model.kinetic_energy_j(&q, &both)
                        - model.kinetic_energy_j(&q, &unit(i))
                        - model.kinetic_energy_j(&q, &unit(j))
                };
                prop_assert!((m[(i, j)] - hessian_ij).abs() < 1e-12, "M[{i}][{j}]");
            }
        }
        let qd_vec = DVector::from_column_slice(&qd);
        let quadratic = 0.5 * qd_vec.dot(&(&m * &qd_vec));
        prop_assert!((model.kinetic_energy_j(&q, &qd) - quadratic).abs() < 1e-12);
    }

    /// C(q, qd) qd from the RNEA equals the Christoffel form
    /// c_i = sum_jk (dM_ij/dq_k - 0.5 dM_jk/dq_i) qd_j qd_k, with dM/dq by differences;
    /// and the passivity identity qd^T (Mdot - 2C) qd = 0 follows.
    #[test]
    fn coriolis_matches_christoffel_symbols(f in fractions(), qd in velocities()) {
        let model = arm();
        let q = pose_in_limits(&model, &f);
        let n = model.dof();
        let dm: Vec<DMatrix<f64>> = (0..n).map(|k| mass_matrix_derivative(&model, &q, k, 1e-6)).collect();
        let qd_vec = DVector::from_column_slice(&qd);
        let mut christoffel = DVector::zeros(n);
        for i in 0..n {
            for j in 0..n {
                for k in 0..n {
                    christoffel[i] += (dm[k][(i, j)] - 0.5 * dm[i][(j, k)]) * qd[j] * qd[k];
                }
            }
        }
        let coriolis = model.coriolis_torques_nm(&q, &qd);
        prop_assert!((&coriolis - &christoffel).amax() < 1e-6, "{coriolis} vs {christoffel}");

        // Passivity, with Mdot along qd by differences of M along the motion.
        let h = 1e-6;
        let plus: Vec<f64> = q.iter().zip(&qd).map(|(a, b)| a + h * b).collect();
        let minus: Vec<f64> = q.iter().zip(&qd).map(|(a, b)| a - h * b).collect();
        let m_dot = (model.mass_matrix(&plus) - model.mass_matrix(&minus)) / (2.0 * h);
        let residual = qd_vec.dot(&(&m_dot * &qd_vec)) - 2.0 * qd_vec.dot(&coriolis);
        prop_assert!(residual.abs() < 1e-6, "qd^T (Mdot - 2C) qd = {residual}");
    }

    #[test]
    fn jacobian_is_derivative_of_frame_position(f in fractions(), frame in 0usize..4) {
        let model = arm();
        let q = pose_in_limits(&model, &f);
        let name = ["handle", "forearm_cuff", "upper_arm_cuff", "shoulder_flexion_link"][frame];
        let jacobian = model.point_jacobian(&q, name).unwrap();
        let h = 1e-6;
        for i in 0..model.dof() {
            let mut plus = q.clone();
            let mut minus = q.clone();
            plus[i] += h;
            minus[i] -= h;
            let column = (model.frame_pose(&plus, name).unwrap().translation.vector
                - model.frame_pose(&minus, name).unwrap().translation.vector)
                / (2.0 * h);
            prop_assert!((jacobian.column(i) - column).amax() < 1e-8, "{name} column {i}");
        }
    }

    #[test]
    fn forward_dynamics_solves_equation_of_motion(f in fractions(), qd in velocities(), tau in prop::collection::vec(-50.0..50.0f64, 5)) {
        let model = arm();
        let q = pose_in_limits(&model, &f);
        let qdd = model.forward_dynamics(&q, &qd, &tau);
        let lhs = model.mass_matrix(&q) * &qdd + model.coriolis_torques_nm(&q, &qd);
        let rhs = DVector::from_column_slice(&tau) + model.gravity_torques_nm(&q);
        prop_assert!((lhs - rhs).amax() < 1e-9);
    }
}

/// Hand-derived two-link pendulum: tau_g and M against the textbook formulas.
#[test]
fn two_link_gravity_and_mass_matrix_match_formulas() {
    let (m1, l1c, len1, i1, m2, l2c, i2) = (2.0, 0.15, 0.3, 0.02, 1.5, 0.12, 0.01);
    let model = ArmModel::from_urdf_str_with_joints(
        &two_link_urdf(m1, l1c, len1, i1, m2, l2c, i2),
        &["a", "b"],
    )
    .unwrap();
    assert_eq!(model.contact_points(), ["tip"]);
    for (q1, q2) in [(0.0, 0.0), (0.4, -0.3), (-1.2, 2.0), (FRAC_PI_2, 0.0)] {
        let q = [q1, q2];
        let g = model.gravity_torques_nm(&q);
        let expected_g2 = m2 * G * l2c * (q1 + q2).cos();
        let expected_g1 = (m1 * l1c + m2 * len1) * G * q1.cos() + expected_g2;
        assert_relative_eq!(g[0], expected_g1, epsilon = 1e-12);
        assert_relative_eq!(g[1], expected_g2, epsilon = 1e-12);

        let m = model.mass_matrix(&q);
        let m11 = i1
            + i2
            + m1 * l1c.powi(2)
            + m2 * (len1.powi(2) + l2c.powi(2) + 2.0 * len1 * l2c * q2.cos());
        let m12 = i2 + m2 * (l2c.powi(2) + len1 * l2c * q2.cos());
        let m22 = i2 + m2 * l2c.powi(2);
        assert_relative_eq!(m[(0, 0)], m11, epsilon = 1e-12);
        assert_relative_eq!(m[(0, 1)], m12, epsilon = 1e-12);
        assert_relative_eq!(m[(1, 0)], m12, epsilon = 1e-12);
        assert_relative_eq!(m[(1, 1)], m22, epsilon = 1e-12);

        // Textbook Coriolis terms: h = m2 len1 l2c sin(q2).
        let qd = [0.7, -1.1];
        let h = m2 * len1 * l2c * q2.sin();
        let c = model.coriolis_torques_nm(&q, &qd);
        assert_relative_eq!(
            c[0],
            -h * (2.0 * qd[0] * qd[1] + qd[1].powi(2)),
            epsilon = 1e-12
        );
        assert_relative_eq!(c[1], h * qd[0].powi(2), epsilon = 1e-12);

        // The tip, 0.4 m along link 2, in the x-z plane.
        let tip = model.frame_pose(&q, "tip").unwrap().translation.vector;
        let expected_tip = Vector3::new(
            len1 * q1.cos() + 0.4 * (q1 + q2).cos(),
            0.0,
            -len1 * q1.sin() - 0.4 * (q1 + q2).sin(),
        );
        assert_relative_eq!(tip, expected_tip, epsilon = 1e-12);
    }
}

/// A joint frame turned by `rpy` with its axis and inertial written in the turned frame
/// is the same mechanism as the unturned one: gravity, M and frames agree.
#[test]
fn origin_and_inertial_rpy_are_applied() {
    let plain = two_link_urdf(2.0, 0.15, 0.3, 0.02, 1.5, 0.12, 0.01);
    // Link 1's frame turned +90 deg about z: child x = base y, child y = -base x. The
    // same axis (base y) is child x; the same com (base +x) is child -y; the inertia
    // about base y is about child x; inertias written in an inertial frame turned back
    // by -90 deg about z land on the original axes.
    let turned = plain
        .replacen(
            r#"<axis xyz="0 1 0"/>"#,
            r#"<origin xyz="0 0 0" rpy="0 0 1.5707963267948966"/><axis xyz="1 0 0"/>"#,
            1,
        )
        .replace(
            r#"<origin xyz="0.15 0 0"/>"#,
            r#"<origin xyz="0 -0.15 0" rpy="0 0 -1.5707963267948966"/>"#,
        )
        .replace(
            r#"<origin xyz="0.3 0 0"/>"#,
            r#"<origin xyz="0 -0.3 0" rpy="0 0 -1.5707963267948966"/>"#,
        );
    assert_ne!(plain, turned);
    let a = ArmModel::from_urdf_str_with_joints(&plain, &["a", "b"]).unwrap();
    let b = ArmModel::from_urdf_str_with_joints(&turned, &["a", "b"]).unwrap();
    for q in [[0.0, 0.0], [0.3, -0.8], [-1.0, 1.7]] {
        assert_relative_eq!(
            a.gravity_torques_nm(&q),
            b.gravity_torques_nm(&q),
            epsilon = 1e-12
        );
        assert_relative_eq!(a.mass_matrix(&q), b.mass_matrix(&q), epsilon = 1e-12);
        let tip_a = a.frame_pose(&q, "tip").unwrap();
        let tip_b = b.frame_pose(&q, "tip").unwrap();
        assert_relative_eq!(
            tip_a.translation.vector,
            tip_b.translation.vector,
            epsilon = 1e-12
        );
    }
}

/// URDF rpy is fixed-axis roll, pitch, yaw: R = Rz(yaw) Ry(pitch) Rx(roll).
#[test]
fn fixed_frame_rpy_convention() {
    let (roll, pitch, yaw) = (0.3, -0.5, 1.1);
    let urdf = two_link_urdf(2.0, 0.15, 0.3, 0.02, 1.5, 0.12, 0.01).replace(
        r#"<origin xyz="0.4 0 0"/>"#,
        &format!(r#"<origin xyz="0.4 0 0" rpy="{roll} {pitch} {yaw}"/>"#),
    );
    let model = ArmModel::from_urdf_str_with_joints(&urdf, &["a", "b"]).unwrap();
    let pose = model.frame_pose(&[0.0, 0.0], "tip").unwrap();
    let expected = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw)
        * Rotation3::from_axis_angle(&Vector3::y_axis(), pitch)
        * Rotation3::from_axis_angle(&Vector3::x_axis(), roll);
    assert_relative_eq!(
        pose.rotation.to_rotation_matrix(),
        expected,
        epsilon = 1e-12
    );
}

/// Free motion (tau = 0) from random states, RK4 at 0.5 ms for 2 s: the total energy
/// stays constant.
#[test]
fn free_motion_conserves_energy() {
    let model = arm();
    let n = model.dof();
    let mut rng = Lcg(0x5eed);
    let zero_tau = vec![0.0; n];
    let dt_s = 5e-4;
    for _ in 0..3 {
        let fr: Vec<f64> = (0..n).map(|_| rng.next_unit()).collect();
        let mut q = DVector::from_vec(pose_in_limits(&model, &fr));
        let mut qd = DVector::from_iterator(n, (0..n).map(|_| 2.0 * rng.next_unit() - 1.0));
        let energy = |q: &DVector<f64>, qd: &DVector<f64>| {
            model.kinetic_energy_j(q.as_slice(), qd.as_slice())
                + model.potential_energy_j(q.as_slice())
        };
        let accel = |q: &DVector<f64>, qd: &DVector<f64>| {
            model.forward_dynamics(q.as_slice(), qd.as_slice(), &zero_tau)
        };
        let e0 = energy(&q, &qd);
        let mut max_kinetic_j: f64 = 0.0;
        let mut max_drift_j: f64 = 0.0;
        for _ in 0..(2.0 / dt_s) as usize {
            let (k1q, k1v) = (qd.clone(), accel(&q, &qd));
            let (q2, v2) = (&q + &k1q * (dt_s / 2.0), &qd + &k1v * (dt_s / 2.0));
            let (k2q, k2v) = (v2.clone(), accel(&q2, &v2));
            let (q3, v3) = (&q + &k2q * (dt_s / 2.0), &qd + &k2v * (dt_s / 2.0));
            let (k3q, k3v) = (v3.clone(), accel(&q3, &v3));
            let (q4, v4) = (&q + &k3q * dt_s, &qd + &k3v * dt_s);
            let (k4q, k4v) = (v4.clone(), accel(&q4, &v4));
            q += (k1q + &k2q * 2.0 + &k3q * 2.0 + k4q) * (dt_s / 6.0);
            qd += (k1v + &k2v * 2.0 + &k3v * 2.0 + k4v) * (dt_s / 6.0);
            max_kinetic_j = max_kinetic_j.max(model.kinetic_energy_j(q.as_slice(), qd.as_slice()));
            max_drift_j = max_drift_j.max((energy(&q, &qd) - e0).abs());
        }
        // Relative to the energy that sloshes between kinetic and potential.
        let relative = max_drift_j / max_kinetic_j.max(e0.abs());
        println!(
            "energy: E0 = {e0:.4} J, max KE = {max_kinetic_j:.3} J, max drift = {max_drift_j:.3e} J (relative {relative:.2e})"
        );
        assert!(relative < 1e-6, "relative energy drift {relative:.3e}");
    }
}

#[test]
fn shipped_urdf_has_the_exoskeleton_structure() {
    let model = arm();
    assert_eq!(model.dof(), 5);
    assert_eq!(model.joint_names(), EXOSKELETON_JOINT_NAMES);
    assert_eq!(model.joint_index("J4"), Some(3));
    assert_eq!(model.joint_index("J6"), None);
    assert_eq!(
        model.contact_points(),
        ["upper_arm_cuff", "forearm_cuff", "handle"]
    );
    for i in 0..model.dof() {
        let l = model.joint_limits(i);
        assert!(l.lower_rad < 0.0 + 1e-12 && l.upper_rad > 0.0, "{l:?}");
        assert!(l.velocity_rad_per_s > 0.0 && l.effort_nm >= 0.0);
    }
    // J5 is passive.
    assert_eq!(model.joint_limits(4).effort_nm, 0.0);
    // Zero pose: arm hanging straight down, handle 0.30 + 0.27 + 0.08 m below the shoulder.
    let handle = model
        .frame_pose(&[0.0; 5], "handle")
        .unwrap()
        .translation
        .vector;
    assert_relative_eq!(handle, Vector3::new(0.0, 0.0, -0.65), epsilon = 1e-12);
    // Positive J1 abducts (hand out to the right, -y), positive J2 flexes (hand forward).
    let abducted = model
        .frame_pose(&[0.5, 0.0, 0.0, 0.0, 0.0], "handle")
        .unwrap();
    assert!(abducted.translation.y < -0.1);
    let flexed = model
        .frame_pose(&[0.0, 0.5, 0.0, 0.0, 0.0], "handle")
        .unwrap();
    assert!(flexed.translation.x > 0.1);
    let elbow = model
        .frame_pose(&[0.0, 0.0, 0.0, 1.0, 0.0], "handle")
        .unwrap();
    assert!(elbow.translation.x > 0.1);
    let total = model.moving_mass_kg();
    assert!((15.0..25.0).contains(&total), "moving mass {total} kg");
}

/// Orders of magnitude the controller depends on: the inertia each AG1 joint sees (the
/// diagonal of M, i.e. with the other joints held) over a grid of poses in the limits,
/// and the gravity torques of typical poses. Run with `--nocapture` to read the table.
#[test]
fn shipped_urdf_inertia_and_gravity_ranges() {
    let model = arm();
    let steps = 7;
    let mut ranges = [(f64::INFINITY, f64::NEG_INFINITY); 5];
    let mut max_gravity = [0.0f64; 5];
    for a in 0..steps {
        for b in 0..steps {
            for c in 0..steps {
                for d in 0..steps {
                    let s = |k: usize| k as f64 / (steps - 1) as f64;
                    let q = pose_in_limits(&model, &[s(a), s(b), s(c), s(d), 0.5]);
                    let m = model.mass_matrix(&q);
                    let g = model.gravity_torques_nm(&q);
                    for i in 0..5 {
                        ranges[i].0 = ranges[i].0.min(m[(i, i)]);
                        ranges[i].1 = ranges[i].1.max(m[(i, i)]);
                        max_gravity[i] = max_gravity[i].max(g[i].abs());
                    }
                }
            }
        }
    }
    println!(
        "inertia seen by each joint (M_ii) over {} poses in the limits:",
        steps.pow(4)
    );
    for (name, (lo, hi)) in model.joint_names().iter().zip(ranges) {
        println!("  {name}: {lo:.3} .. {hi:.3} kg m^2");
    }
    println!("largest |tau_g| over the grid: {max_gravity:.1?} Nm");
    let typical = [
        ("hanging", [0.0, 0.0, 0.0, 0.0, 0.0]),
        ("elbow 90 deg", [0.0, 0.0, 0.0, FRAC_PI_2, 0.0]),
        ("flexed 45, elbow 90", [0.0, 0.785, 0.0, FRAC_PI_2, 0.0]),
        ("abducted 45, elbow 90", [0.785, 0.0, 0.0, FRAC_PI_2, 0.0]),
        ("reach forward 80, elbow 30", [0.2, 1.4, 0.0, 0.52, 0.0]),
        (
            "arm horizontal forward, straight",
            [0.0, 1.45, 0.0, 0.0, 0.0],
        ),
    ];
    for (label, q) in typical {
        let g = model.gravity_torques_nm(&q);
        let m = model.mass_matrix(&q);
        println!(
            "  {label:34} tau_g = [{:6.1} {:6.1} {:6.1} {:6.1} {:6.2}] Nm, M_ii(J1,J2,J4) = [{:.2} {:.2} {:.2}]",
            g[0],
            g[1],
            g[2],
            g[3],
            g[4],
            m[(0, 0)],
            m[(1, 1)],
            m[(3, 3)]
        );
    }
    // J1 and J2 carry the whole arm: about the 0.3-1.5 kg m^2 the controller was tuned
    // around (0.7 kg m^2 on the rig). J4 carries only forearm and hand: a real arm gives
    // ~0.2 kg m^2, below that band (reported, not forced).
    assert!(ranges[0].0 < 0.4 && ranges[0].1 > 1.2, "J1 {:?}", ranges[0]);
    assert!(ranges[1].0 < 1.0 && ranges[1].1 > 1.2, "J2 {:?}", ranges[1]);
    assert!(ranges[3].0 > 0.1 && ranges[3].1 < 0.4, "J4 {:?}", ranges[3]);
    // Gravity well inside AG1's 150 Nm everywhere in the limits.
    assert!(max_gravity.iter().all(|&g| g < 60.0), "{max_gravity:?}");
    let g = model.gravity_torques_nm(&[0.0, 0.785, 0.0, FRAC_PI_2, 0.0]);
    assert!((5.0..35.0).contains(&g[1].abs()), "J2 {}", g[1]);
}

#[test]
fn test_rig_is_a_vertical_axis_with_paper_inertia() {
    let rig = ArmModel::embedded_test_rig().unwrap();
    assert_eq!(rig.joint_names(), ["J1"]);
    assert_eq!(rig.contact_points(), ["handle"]);
    for q in [-1.0, 0.0, 0.7] {
        assert_relative_eq!(rig.mass_matrix(&[q])[(0, 0)], 0.7, epsilon = 1e-12);
        assert_relative_eq!(rig.gravity_torques_nm(&[q])[0], 0.0, epsilon = 1e-12);
    }
}

#[test]
fn gravity_can_be_changed() {
    let model = arm().with_gravity_m_s2(Vector3::zeros());
    assert_eq!(
        model.gravity_torques_nm(&[0.3, 0.2, 0.1, 1.0, 0.0]).amax(),
        0.0
    );
}

#[test]
fn urdf_file_loads_and_missing_file_names_the_path() {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/rehabexos_right_arm.urdf");
    let from_file = ArmModel::from_urdf_file(&path).unwrap();
    let q = [0.2, 0.4, -0.3, 1.0, 0.5];
    assert_eq!(
        from_file.gravity_torques_nm(&q),
        arm().gravity_torques_nm(&q)
    );

    let missing = std::path::Path::new("/nonexistent/arm.urdf");
    let err = ArmModel::from_urdf_file(missing).unwrap_err();
    assert!(matches!(err, ArmModelError::ReadFile { .. }));
    assert!(err.to_string().contains("/nonexistent/arm.urdf"), "{err}");
}

#[test]
fn queries_validate_lengths_and_frames() {
    let model = arm();
    let err = model.frame_pose(&[0.0; 4], "handle").unwrap_err();
    assert!(
        matches!(
            err,
            ArmModelError::WrongLength {
                expected: 5,
                found: 4,
                ..
            }
        ),
        "{err}"
    );
    let err = model.point_jacobian(&[0.0; 5], "elbow").unwrap_err();
    assert!(err.to_string().contains("\"elbow\""), "{err}");
    assert!(model.check_len("qd_rad_per_s", &[0.0; 6]).is_err());
    assert!(model.check_len("qd_rad_per_s", &[0.0; 5]).is_ok());
    // The base frame does not move.
    assert_eq!(model.point_jacobian(&[0.1; 5], "base").unwrap().amax(), 0.0);
}

/// Loads `text` as the exoskeleton and returns the error message.
fn load_error(text: &str) -> (ArmModelError, String) {
    let err = ArmModel::from_urdf_str(text).expect_err("must be rejected");
    let message = err.to_string();
    println!("rejected: {message}");
    (err, message)
}

#[test]
fn bad_urdfs_are_rejected_with_errors_naming_the_problem() {
    let (err, msg) = load_error("<robot name=\"x\"><link name=\"a\"></robot>");
    assert!(matches!(err, ArmModelError::Parse { .. }), "{msg}");
    assert!(msg.contains("<string>"), "{msg}");

    let (err, msg) =
        load_error(&RIGHT_ARM_URDF.replace(r#"joint name="J3""#, r#"joint name="J3b""#));
    assert!(matches!(err, ArmModelError::JointSet { .. }), "{msg}");
    assert!(msg.contains("J3b") && msg.contains("\"J3\""), "{msg}");

    let (err, msg) =
        load_error(&RIGHT_ARM_URDF.replacen(r#"type="revolute""#, r#"type="prismatic""#, 1));
    assert!(
        matches!(err, ArmModelError::UnsupportedJointType { .. }),
        "{msg}"
    );
    assert!(msg.contains("J1") && msg.contains("prismatic"), "{msg}");

    let (err, msg) =
        load_error(&RIGHT_ARM_URDF.replace(r#"<mass value="1.4"/>"#, r#"<mass value="-1.4"/>"#));
    assert!(
        matches!(err, ArmModelError::NonPositiveMass { .. }),
        "{msg}"
    );
    assert!(msg.contains("upper_arm") && msg.contains("-1.4"), "{msg}");

    // A revolute body with no mass at all (the J1 link emptied).
    let (err, msg) =
        load_error(&RIGHT_ARM_URDF.replace(r#"<mass value="4.2"/>"#, r#"<mass value="0"/>"#));
    assert!(
        matches!(err, ArmModelError::NonPositiveMass { .. }),
        "{msg}"
    );
    assert!(msg.contains("shoulder_abduction_link"), "{msg}");

    let (err, msg) = load_error(
        &RIGHT_ARM_URDF.replace(r#"<child link="forearm"/>"#, r#"<child link="forarm"/>"#),
    );
    assert!(matches!(err, ArmModelError::UnknownLink { .. }), "{msg}");
    assert!(msg.contains("J4") && msg.contains("forarm"), "{msg}");

    let (err, msg) = load_error(&RIGHT_ARM_URDF.replacen(
        r#"<axis xyz="-1 0 0"/>"#,
        r#"<axis xyz="0 0 0"/>"#,
        1,
    ));
    assert!(
        matches!(err, ArmModelError::InvalidField { field: "axis", .. }),
        "{msg}"
    );
    assert!(msg.contains("J1"), "{msg}");

    let (err, msg) = load_error(
        &RIGHT_ARM_URDF.replace(r#"lower="0.0" upper="2.3""#, r#"lower="2.3" upper="0.0""#),
    );
    assert!(matches!(err, ArmModelError::InvalidField { .. }), "{msg}");
    assert!(msg.contains("J4") && msg.contains("limit"), "{msg}");

    let (err, msg) = load_error(&RIGHT_ARM_URDF.replace(
        r#"ixx="0.013" ixy="0" ixz="0" iyy="0.013" iyz="0" izz="0.004""#,
        r#"ixx="0.013" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.004""#,
    ));
    assert!(matches!(err, ArmModelError::InvalidInertia { .. }), "{msg}");
    assert!(msg.contains("forearm") && msg.contains("triangle"), "{msg}");

    // J2 moved to hang off the base too: two revolute joints from one body.
    let (err, msg) = load_error(&RIGHT_ARM_URDF.replace(
        r#"<parent link="shoulder_abduction_link"/>"#,
        r#"<parent link="base"/>"#,
    ));
    assert!(matches!(err, ArmModelError::Branching { .. }), "{msg}");
    assert!(
        msg.contains("J1") && msg.contains("J2") && msg.contains("base"),
        "{msg}"
    );

    // J4 and J5 swapped in name: the order is checked, not only the set.
    let swapped = RIGHT_ARM_URDF
        .replace(r#"joint name="J4""#, r#"joint name="TMP""#)
        .replace(r#"joint name="J5""#, r#"joint name="J4""#)
        .replace(r#"joint name="TMP""#, r#"joint name="J5""#);
    let (err, msg) = load_error(&swapped);
    assert!(matches!(err, ArmModelError::JointSet { .. }), "{msg}");

    let (err, msg) = load_error(&RIGHT_ARM_URDF.replace(
        "<link name=\"base\"/>",
        "<link name=\"base\"/><link name=\"stray\"/>",
    ));
    assert!(matches!(err, ArmModelError::RootCount { .. }), "{msg}");
    assert!(msg.contains("stray"), "{msg}");

    let (err, msg) = load_error(&RIGHT_ARM_URDF.replace(
        "<link name=\"handle\"/>",
        "<link name=\"handle\"/><link name=\"handle\"/>",
    ));
    assert!(matches!(err, ArmModelError::DuplicateLink { .. }), "{msg}");
    assert!(msg.contains("handle"), "{msg}");

    let (err, msg) = load_error(&RIGHT_ARM_URDF.replacen(
        r#"<origin xyz="0 0 -0.20" rpy="0 0 0"/>"#,
        r#"<origin xyz="0 0 NaN" rpy="0 0 0"/>"#,
        1,
    ));
    assert!(
        matches!(
            err,
            ArmModelError::InvalidField {
                field: "origin.xyz",
                ..
            }
        ),
        "{msg}"
    );
    assert!(msg.contains("J4"), "{msg}");

    // A revolute joint without <limit>.
    let (err, msg) = load_error(&RIGHT_ARM_URDF.replace(
        r#"<limit lower="-1.4" upper="1.4" velocity="3.0" effort="0"/>"#,
        "",
    ));
    assert!(matches!(err, ArmModelError::InvalidField { .. }), "{msg}");
    assert!(msg.contains("J5") && msg.contains("<limit>"), "{msg}");
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// The left arm is the right one's mirror image: at the same joint angles (the same
    /// anatomical pose) every contact point is reflected in the sagittal plane, the point
    /// Jacobians are reflected (`M J`), and gravity, mass matrix and kinetic energy are
    /// equal, since gravity lies in the mirror plane.
    #[test]
    fn left_arm_mirrors_the_right_one(
        fractions in proptest::collection::vec(0.0f64..1.0, 5),
        qd in proptest::collection::vec(-1.0f64..1.0, 5),
    ) {
        let right = arm();
        let left = crate::ArmModel::embedded(crate::Side::Left).unwrap();
        let q = pose_in_limits(&right, &fractions);
        let m = nalgebra::Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, 1.0));
        for point in right.contact_points() {
            let pr = right.frame_pose(&q, point).unwrap().translation.vector;
            let pl = left.frame_pose(&q, point).unwrap().translation.vector;
            prop_assert!((pl - m * pr).norm() < 1e-12, "{point}: {pl:?} vs {pr:?}");
            let jr = right.point_jacobian(&q, point).unwrap();
            let jl = left.point_jacobian(&q, point).unwrap();
            prop_assert!((jl - m * jr).norm() < 1e-12, "{point}");
        }
        let (gr, gl) = (right.gravity_torques_nm(&q), left.gravity_torques_nm(&q));
        prop_assert!((gr - gl).norm() < 1e-9);
        prop_assert!((right.mass_matrix(&q) - left.mass_matrix(&q)).norm() < 1e-9);
        prop_assert!((right.kinetic_energy_j(&q, &qd) - left.kinetic_energy_j(&q, &qd)).abs() < 1e-9);
    }
}

/// The mirror flips exactly the axes the URDF's header says a left arm flips: J1
/// (abduction, about the anterior axis) and J3 (rotation about the arm), and it is an
/// involution (mirroring twice gives the right arm back).
#[test]
fn mirroring_flips_the_abduction_and_rotation_axes_and_is_an_involution() {
    let right = arm();
    let left = right.mirrored();
    let back = left.mirrored();
    let q = vec![0.4, 0.3, 0.2, 0.9, 0.1];
    // Moving J1 positively takes the right hand towards -y (out to the right), the left
    // hand towards +y (out to the left).
    let mut q1 = q.clone();
    q1[0] += 0.01;
    let dy = |m: &ArmModel| {
        m.frame_pose(&q1, "handle").unwrap().translation.y
            - m.frame_pose(&q, "handle").unwrap().translation.y
    };
    assert!(dy(&right) * dy(&left) < 0.0);
    assert_relative_eq!(dy(&right), -dy(&left), epsilon = 1e-12);
    for point in right.contact_points() {
        let a = right.frame_pose(&q, point).unwrap();
        let b = back.frame_pose(&q, point).unwrap();
        assert!((a.translation.vector - b.translation.vector).norm() < 1e-12);
        assert!(a.rotation.angle_to(&b.rotation) < 1e-12);
    }
}
