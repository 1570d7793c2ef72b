//! The joint's I/O as the control loop sees it: receive the next sensor sample (with a
//! timeout), send a motor command. [`JointIo`] is the seam between the loop and the
//! hardware (ros2_control's hardware interface): the agent binary implements it over
//! Zenoh for sim-plant; a drive implementation goes beside it without touching the loop.
//!
//! What the loop requires of the drive behind this seam: a **command timeout of its
//! own**. A drive that receives no fresh motor command for its watchdog time (sim-plant's
//! default: 10 periods, `--drive-watchdog-periods`) puts the joint's torque to zero and
//! says so, whatever the agent does, and only a command answering a sample taken after
//! that brings torque back; a dead or stalled agent must never leave its last torque, or
//! put one computed before its stall, on the patient's arm. sim-plant's `TickGate` is the reference behaviour.

use std::time::Duration;

use protocol::{MotorCommand, SensorSample, WireError};
use thiserror::Error;

/// A failure of the joint's I/O. The loop counts these; none is fatal by itself.
#[derive(Debug, Error)]
pub enum IoError {
    /// Bytes arrived that are not a valid sensor sample.
    #[error("sensor sample rejected: {0}")]
    Decode(#[from] WireError),
    /// The transport is gone (session closed).
    #[error("sensor channel closed: {0}")]
    Closed(String),
    /// A command could not be sent.
    #[error("motor command not sent: {0}")]
    Send(String),
}

impl IoError {
    /// Whether the rejected sample had a NaN or infinite field (a sensor fault, not only a
    /// transport one).
    pub fn is_not_finite_sample(&self) -> bool {
        matches!(self, IoError::Decode(WireError::NonFinite { .. }))
    }
}

/// One joint's sensor input and motor output.
pub trait JointIo {
    /// The next sensor sample, waiting at most `timeout`; `Ok(None)` on timeout.
    fn recv_sensor(&mut self, timeout: Duration) -> Result<Option<SensorSample>, IoError>;
    /// Sends a motor command without waiting on the network beyond the transport's queue.
    fn send_command(&mut self, command: &MotorCommand) -> Result<(), IoError>;
}
