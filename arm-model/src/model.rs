//! [`ArmModel`]: the public face of the crate.

use std::collections::HashMap;
use std::path::Path;

use nalgebra::{DMatrix, DVector, Isometry3, Matrix3xX, Vector3};

use crate::dynamics::{self, WorldBody};
use crate::load::{self, Body, Frame};
use crate::{ArmModelError, EXOSKELETON_JOINT_NAMES, JointLimits, RIGHT_ARM_URDF, TEST_RIG_URDF};

/// Which of the patient's arms the exoskeleton is on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    /// The shipped URDF's arm.
    #[default]
    Right,
    /// Its mirror image ([`ArmModel::mirrored`]).
    Left,
}

/// Standard gravity, m/s^2.
pub const STANDARD_GRAVITY_M_S2: f64 = 9.806_65;

/// A serial chain of rigid bodies on revolute joints, fixed at its base, with named
/// frames (every URDF link) and contact points.
///
/// Joint-space slices (`q_rad`, `qd_rad_per_s`, torques) are in chain order
/// ([`ArmModel::joint_names`]) and must have length [`ArmModel::dof`]. The methods that
/// return `DVector`/`DMatrix`/`f64` sit in the plant's inner loop, so they do not return
/// `Result`: a wrong length trips a `debug_assert` in debug builds, and in release builds
/// the result is all NaN (never a panic), which downstream NaN checks catch. Validate
/// once with [`ArmModel::check_len`] where the length is not known statically.
#[derive(Debug, Clone)]
pub struct ArmModel {
    bodies: Vec<Body>,
    joint_names: Vec<String>,
    frames: HashMap<String, Frame>,
    contact_points: Vec<String>,
    gravity_m_s2: Vector3<f64>,
}

impl ArmModel {
    /// Loads the RehabExos chain: its revolute joints must be exactly `J1`..`J5` in order
    /// from the base ([`EXOSKELETON_JOINT_NAMES`]).
    pub fn from_urdf_str(text: &str) -> Result<Self, ArmModelError> {
        Self::from_urdf_str_with_joints(text, &EXOSKELETON_JOINT_NAMES)
    }

    /// [`ArmModel::from_urdf_str`] reading a file; errors name the file.
    pub fn from_urdf_file(path: &Path) -> Result<Self, ArmModelError> {
        Self::from_urdf_file_with_joints(path, &EXOSKELETON_JOINT_NAMES)
    }

    /// The shipped right-arm model, `config/rehabexos_right_arm.urdf`, compiled in.
    pub fn embedded_right_arm() -> Result<Self, ArmModelError> {
        Self::from_urdf_str(RIGHT_ARM_URDF)
    }

    /// The shipped model for `side`: the right-arm file as it is, or mirrored
    /// ([`ArmModel::mirrored`]) for the left arm.
    pub fn embedded(side: Side) -> Result<Self, ArmModelError> {
        let right = Self::embedded_right_arm()?;
        Ok(match side {
            Side::Right => right,
            Side::Left => right.mirrored(),
        })
    }

    /// The mirror image of this chain in the base frame's sagittal (x-z) plane: every
    /// position, centre of mass and frame reflected (`y -> -y`), every joint axis mapped
    /// as the pseudo-vector it is (`a -> -M a`, so the J1 abduction and J3 rotation axes
    /// flip and the flexion axes stay), inertias reflected (`M I M`). A joint angle then
    /// means the same anatomical motion on both sides: the mirrored chain at `q` is the
    /// mirror image of this one at `q`, its gravity torques are equal to this one's
    /// (gravity lies in the mirror plane), and its point Jacobians are `M J`. Joint
    /// limits and contact points carry over unchanged.
    pub fn mirrored(&self) -> Self {
        let m = nalgebra::Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, 1.0));
        let reflect_iso = |iso: &Isometry3<f64>| -> Isometry3<f64> {
            // M R M for a rotation R is the rotation about -M axis (a pseudo-vector) by
            // the same angle: with quaternion (w, v), that is (w, -M v).
            let q = iso.rotation.quaternion();
            let v = -(m * q.vector());
            let rotation = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                q.w, v.x, v.y, v.z,
            ));
            Isometry3::from_parts(
                nalgebra::Translation3::from(m * iso.translation.vector),
                rotation,
            )
        };
        let bodies = self
            .bodies
            .iter()
            .map(|b| Body {
                parent_from_body_at_zero: reflect_iso(&b.parent_from_body_at_zero),
                axis: nalgebra::Unit::new_normalize(-(m * b.axis.into_inner())),
                com_m: m * b.com_m,
                inertia_com_kg_m2: m * b.inertia_com_kg_m2 * m,
                ..b.clone()
            })
            .collect();
        let frames = self
            .frames
            .iter()
            .map(|(name, f)| {
                (
                    name.clone(),
                    Frame {
                        body: f.body,
                        body_from_frame: reflect_iso(&f.body_from_frame),
                    },
                )
            })
            .collect();
        Self {
            bodies,
            joint_names: self.joint_names.clone(),
            frames,
            contact_points: self.contact_points.clone(),
            gravity_m_s2: m * self.gravity_m_s2,
        }
    }

    /// The shipped single-joint AG1 test rig, `config/test_rig.urdf` (one joint, `J1`,
    /// vertical axis, 0.7 kg m^2), compiled in.
    pub fn embedded_test_rig() -> Result<Self, ArmModelError> {
        Self::from_urdf_str_with_joints(TEST_RIG_URDF, &["J1"])
    }

    /// Loads any serial chain whose revolute joints are exactly `joints`, in order from
    /// the base (test rigs, other exoskeletons, hand-checkable models in tests).
    pub fn from_urdf_str_with_joints(text: &str, joints: &[&str]) -> Result<Self, ArmModelError> {
        Self::from_text(text, "<string>", joints)
    }

    /// [`ArmModel::from_urdf_str_with_joints`] reading a file; errors name the file.
    pub fn from_urdf_file_with_joints(path: &Path, joints: &[&str]) -> Result<Self, ArmModelError> {
        let text = std::fs::read_to_string(path).map_err(|source| ArmModelError::ReadFile {
            path: path.to_owned(),
            source,
        })?;
        Self::from_text(&text, &path.display().to_string(), joints)
    }

    fn from_text(text: &str, origin: &str, joints: &[&str]) -> Result<Self, ArmModelError> {
        let robot = urdf_rs::read_from_string(text).map_err(|source| ArmModelError::Parse {
            origin: origin.to_owned(),
            source,
        })?;
        let chain = load::build_chain(&robot, joints)?;
        Ok(Self {
            joint_names: chain.bodies.iter().map(|b| b.joint_name.clone()).collect(),
            bodies: chain.bodies,
            frames: chain.frames,
            contact_points: chain.contact_points,
            gravity_m_s2: Vector3::new(0.0, 0.0, -STANDARD_GRAVITY_M_S2),
        })
    }

    /// The same model under another gravity vector (base frame), e.g. zero for a
    /// gravity-free design study. The default is `-9.80665 z`.
    #[must_use]
    pub fn with_gravity_m_s2(mut self, gravity_m_s2: Vector3<f64>) -> Self {
        self.gravity_m_s2 = gravity_m_s2;
        self
    }

    pub fn gravity_m_s2(&self) -> Vector3<f64> {
        self.gravity_m_s2
    }

    /// Number of revolute joints in the chain.
    pub fn dof(&self) -> usize {
        self.bodies.len()
    }

    /// Joint names in chain order, base first.
    pub fn joint_names(&self) -> &[String] {
        &self.joint_names
    }

    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joint_names.iter().position(|n| n == name)
    }

    /// Limits of joint `i` (chain order). An index `>= dof` is a bug: it trips a
    /// `debug_assert`, and in release returns the safest limits, a locked joint with zero
    /// range, speed and effort.
    pub fn joint_limits(&self, i: usize) -> JointLimits {
        debug_assert!(i < self.dof(), "joint index {i} >= dof {}", self.dof());
        self.bodies.get(i).map_or(
            JointLimits {
                lower_rad: 0.0,
                upper_rad: 0.0,
                velocity_rad_per_s: 0.0,
                effort_nm: 0.0,
            },
            |b| b.limits,
        )
    }

    /// Massless leaf frames on fixed joints (where a person or the environment touches
    /// the chain), in chain order.
    pub fn contact_points(&self) -> &[String] {
        &self.contact_points
    }

    /// Whether `frame` names a link of the model.
    pub fn has_frame(&self, frame: &str) -> bool {
        self.frames.contains_key(frame)
    }

    /// Total mass moved by the joints (the base excluded), kg.
    pub fn moving_mass_kg(&self) -> f64 {
        self.bodies.iter().map(|b| b.mass_kg).sum()
    }

    /// `Ok` if `values` has one entry per joint; `what` names the slice in the error.
    pub fn check_len(&self, what: &'static str, values: &[f64]) -> Result<(), ArmModelError> {
        if values.len() == self.dof() {
            Ok(())
        } else {
            Err(ArmModelError::WrongLength {
                what,
                expected: self.dof(),
                found: values.len(),
            })
        }
    }

    fn lengths_ok(&self, slices: &[&[f64]]) -> bool {
        let ok = slices.iter().all(|s| s.len() == self.dof());
        debug_assert!(
            ok,
            "joint-space slices must have length dof = {}: got {:?}",
            self.dof(),
            slices.iter().map(|s| s.len()).collect::<Vec<_>>()
        );
        ok
    }

    fn nan_vector(&self) -> DVector<f64> {
        DVector::from_element(self.dof(), f64::NAN)
    }

    fn world(&self, q_rad: &[f64]) -> Vec<WorldBody> {
        dynamics::world_bodies(&self.bodies, &dynamics::body_poses(&self.bodies, q_rad))
    }

    /// Torque that gravity exerts on each joint's link, in the paper's convention
    /// (docs/control.md section 8: Jl*thl'' = tau_l + tau_g - T): tau_g = -dU/dq. Holding
    /// the arm still takes tau_s = tau_g.
    pub fn gravity_torques_nm(&self, q_rad: &[f64]) -> DVector<f64> {
        if !self.lengths_ok(&[q_rad]) {
            return self.nan_vector();
        }
        let zeros = vec![0.0; self.dof()];
        // RNEA at rest with the base accelerating at -g gives dU/dq.
        -dynamics::rnea(&self.world(q_rad), &zeros, &zeros, -self.gravity_m_s2)
    }

    /// Joint-space mass matrix M(q) (symmetric positive definite).
    pub fn mass_matrix(&self, q_rad: &[f64]) -> DMatrix<f64> {
        if !self.lengths_ok(&[q_rad]) {
            return DMatrix::from_element(self.dof(), self.dof(), f64::NAN);
        }
        dynamics::crba(&self.world(q_rad))
    }

    /// Coriolis and centrifugal torques C(q, qd) qd (no gravity).
    pub fn coriolis_torques_nm(&self, q_rad: &[f64], qd_rad_per_s: &[f64]) -> DVector<f64> {
        if !self.lengths_ok(&[q_rad, qd_rad_per_s]) {
            return self.nan_vector();
        }
        let zeros = vec![0.0; self.dof()];
        dynamics::rnea(&self.world(q_rad), qd_rad_per_s, &zeros, Vector3::zeros())
    }

    /// Joint accelerations of the free multibody M(q) qdd + C(q,qd) qd = tau_applied + tau_g(q).
    ///
    /// All NaN if M is not positive definite, which a model accepted by the loader cannot
    /// produce for finite inputs.
    pub fn forward_dynamics(&self, q: &[f64], qd: &[f64], tau_applied_nm: &[f64]) -> DVector<f64> {
        if !self.lengths_ok(&[q, qd, tau_applied_nm]) {
            return self.nan_vector();
        }
        let world = self.world(q);
        let zeros = vec![0.0; self.dof()];
        // One RNEA pass gives the whole bias C qd - tau_g.
        let bias = dynamics::rnea(&world, qd, &zeros, -self.gravity_m_s2);
        let rhs = DVector::from_column_slice(tau_applied_nm) - bias;
        match dynamics::crba(&world).cholesky() {
            Some(cholesky) => cholesky.solve(&rhs),
            None => self.nan_vector(),
        }
    }

    /// Pose of a link or contact frame in the base frame (`base_from_frame`).
    pub fn frame_pose(&self, q_rad: &[f64], frame: &str) -> Result<Isometry3<f64>, ArmModelError> {
        self.check_len("q_rad", q_rad)?;
        let f = self.frame(frame)?;
        let poses = dynamics::body_poses(&self.bodies[..f.body], &q_rad[..f.body]);
        let base_from_body = poses.last().copied().unwrap_or_else(Isometry3::identity);
        Ok(base_from_body * f.body_from_frame)
    }

    /// 3 x dof linear-velocity Jacobian of the origin of `frame` in the base frame.
    pub fn point_jacobian(
        &self,
        q_rad: &[f64],
        frame: &str,
    ) -> Result<Matrix3xX<f64>, ArmModelError> {
        self.check_len("q_rad", q_rad)?;
        let f = self.frame(frame)?;
        let point_m = self.frame_pose(q_rad, frame)?.translation.vector;
        let world = self.world(q_rad);
        let mut jacobian = Matrix3xX::zeros(self.dof());
        // Only the joints between the base and the frame's body move the point.
        for (i, b) in world.iter().enumerate().take(f.body) {
            jacobian.set_column(i, &b.axis.cross(&(point_m - b.origin_m)));
        }
        Ok(jacobian)
    }

    /// Gravitational potential energy `-sum m g . c` of the moving bodies, zero with every
    /// centre of mass at the height of the base origin.
    pub fn potential_energy_j(&self, q_rad: &[f64]) -> f64 {
        if !self.lengths_ok(&[q_rad]) {
            return f64::NAN;
        }
        dynamics::potential_energy_j(&self.world(q_rad), &self.gravity_m_s2)
    }

    /// Kinetic energy of the moving bodies, computed from body velocities (not from M).
    pub fn kinetic_energy_j(&self, q_rad: &[f64], qd_rad_per_s: &[f64]) -> f64 {
        if !self.lengths_ok(&[q_rad, qd_rad_per_s]) {
            return f64::NAN;
        }
        dynamics::kinetic_energy_j(&self.world(q_rad), qd_rad_per_s)
    }

    fn frame(&self, frame: &str) -> Result<&Frame, ArmModelError> {
        self.frames
            .get(frame)
            .ok_or_else(|| ArmModelError::UnknownFrame {
                frame: frame.to_owned(),
            })
    }
}
