//! The exoskeleton-plus-arm model as the supervisor sees it: the URDF rigid-body model
//! (shared with sim-plant, so both compute the same physics), restricted to the joints
//! that have an agent. Every other joint of the model is passive and unmeasured (J5, the
//! forearm pronation): it is taken at the angle the configuration gives, which is an
//! assumption the README states.
//!
//! `tau_g` is in the paper's convention (docs/control.md section 8:
//! `Jl thl'' = tau_l + tau_g - T`): the torque gravity exerts on each joint's link, so
//! holding the arm still takes `tau_s = tau_g`.

use std::collections::BTreeMap;
use std::path::Path;

use arm_model::{ArmModel, ArmModelError};
use nalgebra::{Matrix3xX, Vector3};
use protocol::JointId;
use thiserror::Error;

/// The contact frame of the hand handle in the shipped URDF.
pub const HANDLE_FRAME: &str = "handle";

#[derive(Debug, Error)]
pub enum ModelError {
    #[error(transparent)]
    Arm(#[from] ArmModelError),
    #[error(
        "joint {joint} has an agent but the model has no joint of that name (model joints: {known})"
    )]
    UnknownJoint { joint: JointId, known: String },
    #[error(
        "model joint {joint:?} has no agent and no angle in [supervisor] passive_joint_angles_rad"
    )]
    PassiveAngleMissing { joint: String },
    #[error("[supervisor] passive_joint_angles_rad names {joint:?}, which {reason}")]
    PassiveAngleUnused { joint: String, reason: &'static str },
    #[error("the model has no contact frame {frame:?} (contact frames: {known})")]
    NoFrame { frame: String, known: String },
    #[error("{what} has {got} values, the supervisor drives {expected} joints")]
    WrongLength {
        what: &'static str,
        got: usize,
        expected: usize,
    },
}

/// The arm model with the actuated joints picked out.
#[derive(Debug, Clone)]
pub struct ExoModel {
    arm: ArmModel,
    joints: Vec<JointId>,
    /// Model (chain) index of each actuated joint, in `joints` order.
    model_index: Vec<usize>,
    /// The full configuration with the passive joints at their configured angles.
    q_full_rad: Vec<f64>,
}

impl ExoModel {
    /// `joints` are the actuated joints in the order the supervisor uses everywhere;
    /// `passive_angles_rad` must give every other model joint.
    pub fn new(
        arm: ArmModel,
        joints: &[JointId],
        passive_angles_rad: &BTreeMap<String, f64>,
    ) -> Result<Self, ModelError> {
        let known = arm.joint_names().join(", ");
        let mut model_index = Vec::with_capacity(joints.len());
        for &joint in joints {
            let name = joint.to_string();
            let index = arm
                .joint_index(&name)
                .ok_or_else(|| ModelError::UnknownJoint {
                    joint,
                    known: known.clone(),
                })?;
            model_index.push(index);
        }
        let mut q_full_rad = vec![0.0; arm.dof()];
        for (i, name) in arm.joint_names().iter().enumerate() {
            if model_index.contains(&i) {
                continue;
            }
            q_full_rad[i] =
                *passive_angles_rad
                    .get(name)
                    .ok_or_else(|| ModelError::PassiveAngleMissing {
                        joint: name.clone(),
                    })?;
        }
        for name in passive_angles_rad.keys() {
            match arm.joint_index(name) {
                None => {
                    return Err(ModelError::PassiveAngleUnused {
                        joint: name.clone(),
                        reason: "is not a joint of the model",
                    });
                }
                Some(i) if model_index.contains(&i) => {
                    return Err(ModelError::PassiveAngleUnused {
                        joint: name.clone(),
                        reason: "has an agent (its angle is measured)",
                    });
                }
                Some(_) => {}
            }
        }
        Ok(Self {
            arm,
            joints: joints.to_vec(),
            model_index,
            q_full_rad,
        })
    }

    /// The shipped right-arm URDF, or the file at `urdf`.
    pub fn load(
        urdf: Option<&Path>,
        joints: &[JointId],
        passive_angles_rad: &BTreeMap<String, f64>,
    ) -> Result<Self, ModelError> {
        Self::load_side(urdf, protocol::ArmSide::Right, joints, passive_angles_rad)
    }

    /// The shipped URDF (or the file at `urdf`, a right arm), mirrored for the left arm.
    pub fn load_side(
        urdf: Option<&Path>,
        side: protocol::ArmSide,
        joints: &[JointId],
        passive_angles_rad: &BTreeMap<String, f64>,
    ) -> Result<Self, ModelError> {
        let right = match urdf {
            Some(path) => ArmModel::from_urdf_file(path)?,
            None => ArmModel::embedded_right_arm()?,
        };
        let arm = match side {
            protocol::ArmSide::Right => right,
            protocol::ArmSide::Left => right.mirrored(),
        };
        Self::new(arm, joints, passive_angles_rad)
    }

    pub fn joints(&self) -> &[JointId] {
        &self.joints
    }

    pub fn arm(&self) -> &ArmModel {
        &self.arm
    }

    /// The hard limits of actuated joint `i` (from the URDF).
    pub fn limits_rad(&self, i: usize) -> (f64, f64) {
        let l = self.arm.joint_limits(self.model_index[i]);
        (l.lower_rad, l.upper_rad)
    }

    fn check(&self, what: &'static str, values: &[f64]) -> Result<(), ModelError> {
        if values.len() == self.joints.len() {
            Ok(())
        } else {
            Err(ModelError::WrongLength {
                what,
                got: values.len(),
                expected: self.joints.len(),
            })
        }
    }

    /// The model's full configuration for the actuated angles `q_rad`.
    pub fn full_configuration(&self, q_rad: &[f64]) -> Result<Vec<f64>, ModelError> {
        self.check("q_rad", q_rad)?;
        let mut q = self.q_full_rad.clone();
        for (&index, &angle) in self.model_index.iter().zip(q_rad) {
            q[index] = angle;
        }
        Ok(q)
    }

    /// `tau_g` on each actuated joint, in `joints` order.
    pub fn gravity_torques_nm(&self, q_rad: &[f64]) -> Result<Vec<f64>, ModelError> {
        let q = self.full_configuration(q_rad)?;
        let tau = self.arm.gravity_torques_nm(&q);
        Ok(self.model_index.iter().map(|&i| tau[i]).collect())
    }

    /// `M_ii(q)` of each actuated joint, in `joints` order: the link inertia it drives in
    /// this pose with every other joint held, kg m^2 (an agent's gain schedule designs
    /// for it).
    pub fn link_inertias_kg_m2(&self, q_rad: &[f64]) -> Result<Vec<f64>, ModelError> {
        let q = self.full_configuration(q_rad)?;
        let m = self.arm.mass_matrix(&q);
        Ok(self.model_index.iter().map(|&i| m[(i, i)]).collect())
    }

    /// Position of a contact frame's origin in the base frame, m.
    pub fn point_m(&self, q_rad: &[f64], frame: &str) -> Result<Vector3<f64>, ModelError> {
        let q = self.full_configuration(q_rad)?;
        self.check_frame(frame)?;
        Ok(self.arm.frame_pose(&q, frame)?.translation.vector)
    }

    /// 3 x n linear Jacobian of a contact frame's origin with respect to the actuated
    /// joints (the passive joints held).
    pub fn point_jacobian(&self, q_rad: &[f64], frame: &str) -> Result<Matrix3xX<f64>, ModelError> {
        let q = self.full_configuration(q_rad)?;
        self.check_frame(frame)?;
        let full = self.arm.point_jacobian(&q, frame)?;
        let mut jacobian = Matrix3xX::zeros(self.joints.len());
        for (column, &index) in self.model_index.iter().enumerate() {
            jacobian.set_column(column, &full.column(index));
        }
        Ok(jacobian)
    }

    fn check_frame(&self, frame: &str) -> Result<(), ModelError> {
        if self.arm.has_frame(frame) {
            Ok(())
        } else {
            Err(ModelError::NoFrame {
                frame: frame.to_owned(),
                known: self.arm.contact_points().join(", "),
            })
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn joints() -> Vec<JointId> {
        ["J1", "J2", "J3", "J4"]
            .iter()
            .map(|n| n.parse().unwrap())
            .collect()
    }

    fn passive() -> BTreeMap<String, f64> {
        BTreeMap::from([(String::from("J5"), 0.0)])
    }

    fn model() -> ExoModel {
        ExoModel::load(None, &joints(), &passive()).unwrap()
    }

    #[test]
    fn gravity_is_minus_the_gradient_of_potential_energy() {
        let m = model();
        let poses = [
            [0.0, 0.0, 0.0, 0.5],
            [0.3, 0.4, 0.2, 0.9],
            [1.2, -0.5, 0.8, 2.0],
            [-0.3, 1.3, -0.9, 0.1],
        ];
        let h = 1e-6;
        for q in poses {
            let tau = m.gravity_torques_nm(&q).unwrap();
            for i in 0..4 {
                let mut plus = q;
                let mut minus = q;
                plus[i] += h;
                minus[i] -= h;
                let u = |q: &[f64]| {
                    m.arm()
                        .potential_energy_j(&m.full_configuration(q).unwrap())
                };
                let du = (u(&plus) - u(&minus)) / (2.0 * h);
                assert!(
                    (tau[i] + du).abs() < 1e-5 * (1.0 + du.abs()),
                    "pose {q:?} joint {i}: tau_g {} vs -dU/dq {}",
                    tau[i],
                    -du
                );
            }
        }
    }

    /// A hand-derived case: a point mass m at distance r from a horizontal axis, at angle
    /// q from hanging straight down, feels tau_g = -m g r sin(q) (it swings back down).
    #[test]
    fn pendulum_matches_hand_derivation() {
        let urdf = r#"<robot name="pendulum">
  <link name="base"/>
  <joint name="J1" type="revolute">
    <parent link="base"/><child link="bob"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-3" upper="3" velocity="1" effort="100"/>
  </joint>
  <link name="bob">
    <inertial><origin xyz="0 0 -0.5" rpy="0 0 0"/><mass value="2.0"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial>
  </link>
  <joint name="handle_mount" type="fixed">
    <parent link="bob"/><child link="handle"/><origin xyz="0 0 -0.5" rpy="0 0 0"/>
  </joint>
  <link name="handle"/>
</robot>"#;
        let arm = ArmModel::from_urdf_str_with_joints(urdf, &["J1"]).unwrap();
        let g = arm.gravity_m_s2().norm();
        let j1: JointId = "J1".parse().unwrap();
        let m = ExoModel::new(arm, &[j1], &BTreeMap::new()).unwrap();
        for q in [0.0, 0.3, 1.0, -2.0] {
            let tau = m.gravity_torques_nm(&[q]).unwrap()[0];
            let want = -2.0 * g * 0.5 * f64::sin(q);
            assert!((tau - want).abs() < 1e-9, "q {q}: {tau} vs {want}");
            // The handle at the end: velocity r q' tangent to the circle.
            let jac = m.point_jacobian(&[q], "handle").unwrap();
            assert!((jac.column(0).norm() - 0.5).abs() < 1e-12);
        }
    }

    #[test]
    fn jacobian_matches_finite_differences_of_the_handle_position() {
        let m = model();
        let q = [0.3, 0.4, 0.2, 0.9];
        let jac = m.point_jacobian(&q, HANDLE_FRAME).unwrap();
        let h = 1e-7;
        for i in 0..4 {
            let mut plus = q;
            let mut minus = q;
            plus[i] += h;
            minus[i] -= h;
            let d = (m.point_m(&plus, HANDLE_FRAME).unwrap()
                - m.point_m(&minus, HANDLE_FRAME).unwrap())
                / (2.0 * h);
            assert!((d - jac.column(i)).norm() < 1e-6, "joint {i}");
        }
    }

    #[test]
    fn configuration_errors_name_the_joint() {
        let arm = ArmModel::embedded_right_arm().unwrap();
        let err = ExoModel::new(arm.clone(), &joints(), &BTreeMap::new()).unwrap_err();
        assert!(err.to_string().contains("J5"), "{err}");
        let extra = BTreeMap::from([(String::from("J5"), 0.0), (String::from("J4"), 0.0)]);
        let err = ExoModel::new(arm.clone(), &joints(), &extra).unwrap_err();
        assert!(err.to_string().contains("J4"), "{err}");
        let j9: JointId = "J9".parse().unwrap();
        let err = ExoModel::new(arm, &[j9], &passive()).unwrap_err();
        assert!(err.to_string().contains("J9"), "{err}");
        let m = model();
        assert!(m.gravity_torques_nm(&[0.0; 3]).is_err());
        let err = m.point_jacobian(&[0.0; 4], "elbow").unwrap_err();
        assert!(err.to_string().contains("handle"), "{err}");
    }
}
