//! Operator requests to one joint agent: live tuning. A [`TuneRequest`] is the payload of
//! a Zenoh query on `<prefix>/<joint>/tune`; the agent designs the new regulator off its
//! control thread, validates it, swaps it in at a period boundary, and answers the query
//! with one JSON reply (`{"accepted": true|false, "reason": ..., "gains_in_force": ...,
//! "tuning": ...}`), so the operator always learns what is in force.
//!
//! Only the knobs an operator may turn while the joint runs travel here: the LQ weights
//! `q1`, `q2` and the observer's bandwidth knob `V/W` (W, the sensor-noise variance, is
//! a measured property of the sensor and stays as configured). `None` keeps the value in
//! force. Field order is part of the protocol (see [`crate::wire`]).

use serde::{Deserialize, Serialize};

use crate::joint::JointId;
use crate::wire::{MessageKind, WireError};

/// "Retune this joint's regulator."
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TuneRequest {
    /// The operator tool's own counter (for its logs; the query/reply pairs requests).
    pub seq: u64,
    /// Operator tool's clock, nanoseconds.
    pub timestamp_ns: u64,
    /// The joint to retune (must be the agent's own).
    pub joint: JointId,
    /// New LQ weight on `(tau_s - tau_s^D)^2`.
    pub q1: Option<f64>,
    /// New LQ weight on `tau_s'^2`.
    pub q2: Option<f64>,
    /// New `V/W`, the observer's bandwidth knob, 1/s (V = v_over_w * W).
    pub v_over_w: Option<f64>,
}

impl TuneRequest {
    /// Whether it asks for any change at all.
    pub fn changes_anything(&self) -> bool {
        self.q1.is_some() || self.q2.is_some() || self.v_over_w.is_some()
    }

    pub(crate) fn validate_fields(&self) -> Result<(), WireError> {
        let kind = MessageKind::TuneRequest;
        for (field, value) in [
            ("q1", self.q1),
            ("q2", self.q2),
            ("v_over_w", self.v_over_w),
        ] {
            let Some(value) = value else { continue };
            if !value.is_finite() {
                return Err(WireError::NonFinite { kind, field, value });
            }
            // NaN is refused above, so this refuses everything not greater than zero.
            if value <= 0.0 {
                return Err(WireError::NotPositive { kind, field, value });
            }
        }
        Ok(())
    }
}
