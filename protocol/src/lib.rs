//! Everything the rehabexos-control processes share: the typed configuration files
//! (actuators, joints) and, in later modules, the wire format and the key expressions.
//!
//! Layout:
//! - [`config`]: the TOML configuration, parsed into typed structs that reject unknown
//!   fields, with units in every field name and validation that names the bad field.
//! - [`validate`]: the small checks (finite, positive, ...) shared by every loader, so that
//!   an error message always has the same shape: `field = value: reason`.

pub mod config;
pub mod validate;

pub use config::{
    ActuatorConfig, ConfigError, FrictionConfig, JointConfig, Provenance, SystemConfig,
    TuningConfig,
};
pub use validate::ValueError;
