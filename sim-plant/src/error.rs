//! Why a plant could not be built or stepped. Each variant names the bad field, joint or
//! value, so a caller can report it once without adding context.

use protocol::ValueError;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum PlantError {
    #[error("unknown scenario {name:?} (known: {known})")]
    UnknownScenario { name: String, known: String },
    /// A physical parameter, option or input that failed validation.
    #[error("{context}: {source}")]
    Value {
        context: String,
        #[source]
        source: ValueError,
    },
    #[error("tau_m_cmd_nm has {got} entries; the plant has {expected} actuated joints")]
    CommandLength { got: usize, expected: usize },
    #[error("joint index {index} is out of range: the plant has {dof} joints")]
    NoSuchJoint { index: usize, dof: usize },
    #[error("joint {index} is passive: it has no motor side")]
    PassiveJoint { index: usize },
    #[error("{got} joint drives given for an arm with {dof} joints")]
    DriveCount { got: usize, dof: usize },
    #[error("{what} has {got} entries; the plant has {expected} joints")]
    Length {
        what: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("contact forces need the arm model; the single-joint rig has no contact frames")]
    NoContactFrames,
    #[error("configuration: {0}")]
    Config(Box<protocol::ConfigError>),
    #[error("arm model: {0}")]
    Arm(#[from] arm_model::ArmModelError),
    #[error("link mass matrix is not positive definite at t = {time_s} s")]
    MassMatrix { time_s: f64 },
    #[error("the plant state became non-finite at t = {time_s} s (joint {joint})")]
    NonFinite { time_s: f64, joint: usize },
}

impl PlantError {
    pub(crate) fn value(context: impl Into<String>, source: ValueError) -> Self {
        Self::Value {
            context: context.into(),
            source,
        }
    }
}
