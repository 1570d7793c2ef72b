//! Operator requests to the supervisor: the `supervisor` CLI's e-stop, reset and exercise
//! changes, sent as the payload of a Zenoh query on `<prefix>/supervisor/operator`. The
//! supervisor answers every query with one JSON reply (`{"ok": true, ...}` or
//! `{"ok": false, "error": "..."}`), so the operator always learns whether it was applied.
//!
//! Exercises live here, not in the agents: agents only ever see setpoints and
//! [`crate::SupervisorCommand`]s. Field order and variant order are part of the protocol
//! (see [`crate::wire`]).

use serde::{Deserialize, Serialize};

use crate::joint::JointId;
use crate::wire::{MessageKind, WireError, check_finite};

/// Whether a spring-damper pulls toward its reference or pushes away from it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Direction {
    /// Toward the reference: the exoskeleton helps the user follow it.
    Assist,
    /// Away from the reference: the user works against the spring to follow it. Its
    /// damping always opposes the motion, so a resist exercise never injects energy
    /// through the damper.
    Resist,
}

/// A joint-space reference: the pose the arm had when the exercise started, with one
/// joint (optionally) moving `amplitude_rad * sin(2 pi frequency_hz t)` about it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointReference {
    /// The joint that moves; `None` holds the start pose.
    pub joint: Option<JointId>,
    pub amplitude_rad: f64,
    pub frequency_hz: f64,
}

/// A handle-space reference: where the handle was when the exercise started, moving
/// `amplitude_m * sin(2 pi frequency_hz t)` along `axis` (base frame, normalised by the
/// supervisor; zero amplitude holds the start point).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HandleReference {
    pub axis: [f64; 3],
    pub amplitude_m: f64,
    pub frequency_hz: f64,
}

/// A point where the patient is strapped to the exoskeleton (a massless contact frame of
/// the URDF model).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ContactPoint {
    /// The hand handle (with its force sensor on the rig).
    Handle,
    /// The forearm cuff.
    ForearmCuff,
    /// The upper-arm cuff.
    UpperArmCuff,
}

impl ContactPoint {
    pub const ALL: [ContactPoint; 3] = [
        ContactPoint::Handle,
        ContactPoint::ForearmCuff,
        ContactPoint::UpperArmCuff,
    ];

    /// The URDF frame of the point.
    pub const fn frame(self) -> &'static str {
        match self {
            ContactPoint::Handle => "handle",
            ContactPoint::ForearmCuff => "forearm_cuff",
            ContactPoint::UpperArmCuff => "upper_arm_cuff",
        }
    }

    pub fn parse(name: &str) -> Option<ContactPoint> {
        let name = name.replace('-', "_");
        Self::ALL.into_iter().find(|p| p.frame() == name)
    }
}

/// The exercise that gives `tau_l^D`. The range-of-motion walls act in every exercise.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ExerciseSpec {
    /// No interaction torque: the user feels a weightless arm.
    Transparent,
    /// A spring-damper on every actuated joint.
    Joint {
        direction: Direction,
        stiffness_nm_per_rad: f64,
        damping_nms_per_rad: f64,
        reference: JointReference,
    },
    /// A spring-damper at the handle, mapped to joint torques by the Jacobian transpose.
    Handle {
        direction: Direction,
        stiffness_n_per_m: f64,
        damping_ns_per_m: f64,
        reference: HandleReference,
    },
    /// A spring-damper at any contact point, mapped to joint torques by that point's
    /// Jacobian transpose, within that point's force budget. (`Handle` is this at the
    /// handle; it keeps its own variant so older requests decode unchanged.)
    Point {
        point: ContactPoint,
        direction: Direction,
        stiffness_n_per_m: f64,
        damping_ns_per_m: f64,
        /// Where the point was at the start, moving along the axis.
        reference: HandleReference,
    },
}

impl ExerciseSpec {
    /// The contact point a Cartesian exercise acts at; `None` for joint space.
    pub const fn contact_point(&self) -> Option<ContactPoint> {
        match self {
            ExerciseSpec::Handle { .. } => Some(ContactPoint::Handle),
            ExerciseSpec::Point { point, .. } => Some(*point),
            _ => None,
        }
    }

    pub const fn name(&self) -> &'static str {
        match self {
            ExerciseSpec::Transparent => "transparent",
            ExerciseSpec::Joint { direction, .. } => match direction {
                Direction::Assist => "joint-assist",
                Direction::Resist => "joint-resist",
            },
            ExerciseSpec::Handle { direction, .. } => match direction {
                Direction::Assist => "handle-assist",
                Direction::Resist => "handle-resist",
            },
            ExerciseSpec::Point {
                point, direction, ..
            } => match (point, direction) {
                (ContactPoint::Handle, Direction::Assist) => "handle-assist",
                (ContactPoint::Handle, Direction::Resist) => "handle-resist",
                (ContactPoint::ForearmCuff, Direction::Assist) => "forearm-cuff-assist",
                (ContactPoint::ForearmCuff, Direction::Resist) => "forearm-cuff-resist",
                (ContactPoint::UpperArmCuff, Direction::Assist) => "upper-arm-cuff-assist",
                (ContactPoint::UpperArmCuff, Direction::Resist) => "upper-arm-cuff-resist",
            },
        }
    }
}

/// What the operator asks for.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OperatorAction {
    /// Every joint to torque-off at once.
    EStop,
    /// Clear latched faults (supervisor's and agents'); never restarts motion by itself:
    /// the exercise restarts from transparent through the start-up ramp.
    Reset,
    /// Switch to this exercise (bumpless, through the configured ramp).
    SetExercise(ExerciseSpec),
    /// Every joint to its protective stop.
    ProtectiveStop,
}

/// One operator request.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OperatorRequest {
    /// The operator tool's own counter (for its logs; the query/reply pairs requests).
    pub seq: u64,
    /// Operator tool's clock, nanoseconds.
    pub timestamp_ns: u64,
    pub action: OperatorAction,
}

impl OperatorRequest {
    pub(crate) fn validate_fields(&self) -> Result<(), WireError> {
        let kind = MessageKind::OperatorRequest;
        match self.action {
            OperatorAction::SetExercise(ExerciseSpec::Joint {
                stiffness_nm_per_rad,
                damping_nms_per_rad,
                reference,
                ..
            }) => check_finite(
                kind,
                &[
                    ("stiffness_nm_per_rad", stiffness_nm_per_rad),
                    ("damping_nms_per_rad", damping_nms_per_rad),
                    ("reference.amplitude_rad", reference.amplitude_rad),
                    ("reference.frequency_hz", reference.frequency_hz),
                ],
            ),
            OperatorAction::SetExercise(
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
                },
            ) => check_finite(
                kind,
                &[
                    ("stiffness_n_per_m", stiffness_n_per_m),
                    ("damping_ns_per_m", damping_ns_per_m),
                    ("reference.axis[0]", reference.axis[0]),
                    ("reference.axis[1]", reference.axis[1]),
                    ("reference.axis[2]", reference.axis[2]),
                    ("reference.amplitude_m", reference.amplitude_m),
                    ("reference.frequency_hz", reference.frequency_hz),
                ],
            ),
            _ => Ok(()),
        }
    }
}
