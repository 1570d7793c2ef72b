//! The supervisor of rehabexos-control: the outer loop of the paper's section III. For
//! each joint it commands `tau_s^D = tau_l^D + tau_g(theta)`, sending the two terms
//! separately, and it is the one place that sees the whole arm.
//!
//! - [`model`]: the URDF arm model restricted to the actuated joints: gravity, handle
//!   position and Jacobian.
//! - [`exercise`]: transparent, joint and handle assist/resist, the bumpless crossfade.
//! - [`envelope`]: range-of-motion walls and the per-joint limits on `tau_s^D`, its rate,
//!   the angle and the speed.
//! - [`machine`]: the state machine (waiting, running, protective stop, e-stop, reset),
//!   liveness of every agent and of the plant, operator requests.
//! - [`node`]: the run loop without its I/O ([`node::SupervisorNode`], a
//!   [`protocol::node::Node`]): joint states, liveliness and operator queries in;
//!   setpoints, safety commands, lockstep ticks, the status and the replies out.
//! - [`view`]: the terminal status view.
//!
//! All of it is pure; the `supervisor` binary (`supervisor/process`) runs the node over
//! Zenoh with a clock and a CLI.

pub mod envelope;
pub mod exercise;
pub mod force;
pub mod machine;
pub mod model;
pub mod node;
pub mod view;

pub use crate::machine::{
    Cause, OperatorError, Settings, SetupError, SupervisorCore, SupervisorMode,
};
pub use model::{ExoModel, HANDLE_FRAME, ModelError};
pub use node::{NodeSettings, SupervisorNode};
