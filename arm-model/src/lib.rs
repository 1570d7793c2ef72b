//! Rigid-body model of the RehabExos exoskeleton plus the user's arm, loaded from URDF.
//!
//! Two consumers share this one model so that they cannot disagree about the arm:
//! sim-plant integrates its multibody dynamics ([`ArmModel::forward_dynamics`]) and the
//! supervisor computes the gravity term of every joint's setpoint
//! ([`ArmModel::gravity_torques_nm`], docs/control.md section 8) and handle Jacobians. The
//! paper gives no masses or lengths: they live, marked as assumptions, in
//! `config/rehabexos_right_arm.urdf`, which is compiled in ([`RIGHT_ARM_URDF`]). No
//! right-arm constant is in the Rust code; the left arm is the right one mirrored
//! ([`ArmModel::mirrored`], [`Side`]).
//!
//! Layout:
//! - [`model`]: the public API, [`ArmModel`] (loading, kinematics, dynamics, energies).
//! - `load`: URDF -> serial chain. Links on fixed joints are lumped into the body of the
//!   nearest revolute joint; everything that is not a single chain of revolute joints
//!   with positive masses is rejected with an error naming the joint, link or field.
//! - `dynamics`: recursive Newton-Euler (gravity, Coriolis, bias), composite rigid bodies
//!   (mass matrix), energies, all in base-frame coordinates.
//! - [`error`]: the error type, [`ArmModelError`], re-exported at the root.
//!
//! Conventions: SI units and radians, units in names; base frame fixed at the shoulder,
//! gravity `-z`; gravity torque in the paper's sign convention, `tau_g = -dU/dq` (the
//! torque gravity exerts on the link, so holding still takes `tau_s = tau_g`); the
//! equation of motion is `M(q) qdd + C(q, qd) qd = tau_applied + tau_g(q)`.

mod dynamics;
pub mod error;
mod load;
pub mod model;

#[cfg(test)]
mod tests;

pub use error::ArmModelError;
pub use model::{ArmModel, STANDARD_GRAVITY_M_S2, Side};

/// The RehabExos joints, in chain order from the shoulder: J1-J3 shoulder (active),
/// J4 elbow (active), J5 wrist pronation/supination (passive). Left and right arms share
/// these names.
pub const EXOSKELETON_JOINT_NAMES: [&str; 5] = ["J1", "J2", "J3", "J4", "J5"];

/// `config/rehabexos_right_arm.urdf`, compiled in so that every binary has the same
/// default model.
pub const RIGHT_ARM_URDF: &str = include_str!("../../config/rehabexos_right_arm.urdf");

/// `config/test_rig.urdf`: the paper's single-joint AG1 rig (vertical axis, 0.7 kg m^2).
pub const TEST_RIG_URDF: &str = include_str!("../../config/test_rig.urdf");

/// Limits of one revolute joint, from the URDF `<limit>` element.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimits {
    pub lower_rad: f64,
    pub upper_rad: f64,
    pub velocity_rad_per_s: f64,
    /// Zero for a passive joint.
    pub effort_nm: f64,
}
