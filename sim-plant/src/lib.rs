//! Simulated RehabExos: the truth every controller test is measured against.
//!
//! Physics, not a mirror of the controller's model: each actuated joint is the two-mass
//! flexible joint of model.md section 1 with its *own* parameters (configurable mismatch
//! from the actuator configuration), motor-side friction, drive saturation, a noisy,
//! range-limited torque sensor with the hub's mechanical stop, and a quantising motor
//! encoder. The link side is either the paper's single-joint test rig (`Jl` = 0.7 kg m^2,
//! vertical axis) or the URDF arm from `arm-model`, with pose-dependent inertia, Coriolis
//! and gravity on every joint. The environment and the user are scripted per joint.
//!
//! Pure and deterministic: no I/O, no clock. Time advances only through
//! [`Plant::step`], which takes the motor commands and the period; the sensor noise comes
//! from a seeded generator written out in [`rng`], so the same seed, set-up calls and
//! inputs give the same samples bit for bit.
//!
//! ```
//! use sim_plant::{LinkScript, Motion, ParamMismatch, Plant, PlantOptions};
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let config = protocol::SystemConfig::embedded()?;
//! let mut rig = Plant::rig_from_actuator(
//!     config.actuator("ag1")?,
//!     &ParamMismatch::default(),
//!     PlantOptions { seed: 42, ..PlantOptions::default() },
//! )?;
//! rig.set_script(0, LinkScript::Prescribed(Motion::fig7()))?;
//! let sample = rig.step(&[0.0], 1e-3)?;
//! let measured_nm = sample.sensors[0].tau_s_nm; // what the controller sees
//! let true_nm = sample.truth[0].tau_s_nm; // what it is measured against
//! assert!((measured_nm - true_nm).abs() < 2.0);
//! # Ok(())
//! # }
//! ```
//!
//! Layout:
//! - [`params`]: per-joint physical parameters ([`FlexibleJointParams`], friction, sensor,
//!   encoder, passive joints, end stops) and [`ParamMismatch`] against the configuration.
//! - [`script`]: what acts on each link ([`LinkScript`]: free, clamped, prescribed motion,
//!   torque profiles, a person's compliant grip) and known contact forces.
//! - [`plant`]: the [`Plant`] itself, its RK4 integration under a zero-order hold, and the
//!   [`PlantSample`] of sensor readings and ground truth each step produces.
//! - [`rng`]: SplitMix64, xoshiro256** and Box-Muller.
//! - [`error`]: the crate's error type, [`PlantError`].

pub mod error;
pub mod params;
pub mod plant;
pub mod rng;
pub mod script;

pub use error::PlantError;
pub use params::{
    EncoderParams, FlexibleJointParams, FrictionParams, JointStopParams, ParamMismatch,
    PassiveJointParams, SmoothedCoulomb, TorqueSensorParams,
};
pub use plant::{
    JointDrive, JointTruth, Plant, PlantOptions, PlantSample, PlantState, SensorSample,
};
pub use script::{ContactForce, HumanGrip, Kinematics, LinkScript, Motion, Profile};
