//! Everything the rehabexos-control processes share: the typed configuration files, the
//! wire format of every message, the key expressions and the pacing. Pure: no zenoh,
//! clap, tokio or libc (the Zenoh session, QoS and real-time scheduling live in
//! `zenoh-driver`).
//!
//! Layout:
//! - [`config`]: the TOML configuration, parsed into typed structs that reject unknown
//!   fields, with units in every field name and validation that names the bad field.
//! - [`validate`]: the small checks (finite, positive, ...) shared by every loader, so that
//!   an error message always has the same shape: `field = value: reason`.
//! - [`joint`]: [`JointId`], `J1` .. `J32`.
//! - Wire types, one module per direction: [`plant_to_agent`], [`agent_to_plant`],
//!   [`supervisor_to_agent`], [`agent_to_supervisor`], [`supervisor_to_plant`] (the
//!   lockstep tick), [`operator`] (operator requests to the supervisor),
//!   [`operator_to_agent`] (live tuning of one agent) and
//!   [`plant_truth`] (ground truth for evaluation). [`faults`] holds the fault bitset the agents report.
//! - [`wire`]: the one encode and the one decode of all of them (postcard in a versioned
//!   envelope). Field order is part of the protocol; `tests/wire_format.rs` pins the bytes.
//! - [`keys`]: every key expression, built from one prefix.
//! - [`node`]: the contract between a node (a role's logic, sans-IO) and its driver.
//! - [`status`]: the typed JSON documents (status, info, replies) of every role.
//! - [`pacing`]: [`Pacing`], real time or lockstep, the one type every role uses.
//! - [`latency`]: a fixed-bucket latency histogram (the plant's loop latency, the agents'
//!   answer time).

pub mod agent_to_plant;
pub mod agent_to_supervisor;
pub mod config;
pub mod faults;
pub mod joint;
pub mod keys;
pub mod latency;
pub mod node;
pub mod operator;
pub mod operator_to_agent;
pub mod pacing;
pub mod plant_to_agent;
pub mod plant_truth;
pub mod status;
pub mod supervisor_to_agent;
pub mod supervisor_to_plant;
pub mod validate;
pub mod wire;

pub use agent_to_plant::MotorCommand;
pub use agent_to_supervisor::{JointState, LoopTiming};
pub use config::{
    ActuatorConfig, ArmSide, ConfigError, EnvelopeConfig, ExoskeletonConfig, FrictionConfig,
    GainScheduleConfig, JointConfig, LateSampleFallbackConfig, Provenance, Shaping,
    SupervisorConfig, SystemConfig, TuningConfig,
};
pub use faults::Faults;
pub use joint::{JointId, JointIdError};
pub use keys::{DEFAULT_PREFIX, JointKeys, JointLeaf, KeyError, Keys};
pub use operator::{
    ContactPoint, Direction, ExerciseSpec, HandleReference, JointReference, OperatorAction,
    OperatorRequest,
};
pub use operator_to_agent::TuneRequest;
pub use pacing::{Pacing, PacingError};
pub use plant_to_agent::{InteractionSample, SensorSample};
pub use plant_truth::JointTruth;
pub use supervisor_to_agent::{Command, Setpoint, SupervisorCommand};
pub use supervisor_to_plant::SupervisorTick;
pub use validate::ValueError;
pub use wire::{
    AnyMessage, Encoder, MAX_ENCODED_LEN, MessageKind, WireError, WireMessage, decode, decode_any,
    encode, encode_into, encode_to_vec,
};
