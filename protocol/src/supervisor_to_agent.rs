//! Messages from the supervisor to the joint agents: a [`Setpoint`] per joint at the
//! supervisor's rate on `<prefix>/<joint>/setpoint`, and operator or safety
//! [`SupervisorCommand`]s on `<prefix>/supervisor/command`.
//!
//! Field order and the order of [`Command`]'s variants are part of the protocol (see
//! [`crate::wire`]).

use serde::{Deserialize, Serialize};

use crate::joint::JointId;
use crate::wire::{MessageKind, WireError, check_finite};

/// The desired sensor torque of one joint, in its two terms: `tau_s^D = tau_l^D + tau_g`.
/// They travel separately so an agent that loses the supervisor can keep holding the
/// last gravity term while it ramps the interaction term to zero.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
#[serde(deny_unknown_fields)]
pub struct Setpoint {
    pub joint: JointId,
    /// Per-joint sequence number of the supervisor's setpoints.
    pub seq: u64,
    /// Supervisor's clock when the setpoint was computed, nanoseconds.
    pub timestamp_ns: u64,
    /// Desired interaction torque `tau_l^D` (from the exercise, clamped to the envelope).
    pub tau_l_d_nm: f64,
    /// Gravity compensation `tau_g(theta)` from the exoskeleton model.
    pub tau_g_nm: f64,
    /// Known derivative of `tau_s^D`, fed forward by the regulator variant that uses it;
    /// `None` when the supervisor does not know it.
    pub tau_s_d_dot_nm_per_s: Option<f64>,
    /// The link inertia the joint sees in the arm's present pose, `M_ii(q)` of the
    /// supervisor's mass model, kg m^2 (an agent with a gain schedule designs for it);
    /// `None` when the supervisor has no model of it.
    pub link_inertia_kg_m2: Option<f64>,
}

impl Setpoint {
    /// `tau_s^D = tau_l^D + tau_g`.
    pub fn tau_s_d_nm(&self) -> f64 {
        self.tau_l_d_nm + self.tau_g_nm
    }

    pub(crate) fn validate_fields(&self) -> Result<(), WireError> {
        check_finite(
            MessageKind::Setpoint,
            &[
                ("tau_l_d_nm", self.tau_l_d_nm),
                ("tau_g_nm", self.tau_g_nm),
                (
                    "tau_s_d_dot_nm_per_s",
                    self.tau_s_d_dot_nm_per_s.unwrap_or(0.0),
                ),
                ("link_inertia_kg_m2", self.link_inertia_kg_m2.unwrap_or(1.0)),
            ],
        )?;
        match self.link_inertia_kg_m2 {
            Some(value) if value <= 0.0 => Err(WireError::NotPositive {
                kind: MessageKind::Setpoint,
                field: "link_inertia_kg_m2",
                value,
            }),
            _ => Ok(()),
        }
    }
}

/// An operator or safety command. Exercise and mode changes stay inside the supervisor:
/// agents only ever see setpoints and these.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub enum Command {
    /// Operator emergency stop: the agent latches [`crate::Faults::E_STOP`] and brings
    /// the motor torque to zero.
    EStop,
    /// Clears latched faults, if their causes are gone; never restarts motion by itself.
    Reset,
    /// A stop the supervisor decided (one joint's fault stops all joints): latched as
    /// [`crate::Faults::PROTECTIVE_STOP`].
    ProtectiveStop,
}

/// A [`Command`] addressed to one joint or to all of them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
#[serde(deny_unknown_fields)]
pub struct SupervisorCommand {
    /// The addressed joint; `None` addresses every joint.
    pub joint: Option<JointId>,
    /// Sequence number of the supervisor's commands.
    pub seq: u64,
    /// Supervisor's clock when the command was issued, nanoseconds.
    pub timestamp_ns: u64,
    pub command: Command,
}

impl SupervisorCommand {
    /// Whether this command applies to `joint`.
    pub fn addresses(&self, joint: JointId) -> bool {
        self.joint.is_none_or(|target| target == joint)
    }

    pub(crate) fn validate_fields(&self) -> Result<(), WireError> {
        Ok(())
    }
}
