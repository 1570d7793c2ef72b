//! Simulated RehabExos: the truth every controller test is measured against.
//!
//! Physics, not a mirror of the controller's model: each actuated joint is the two-mass
//! flexible joint of docs/control.md section 1 with its *own* parameters (configurable
//! mismatch from the actuator configuration), motor-side friction, drive saturation, a
//! noisy, range-limited torque sensor with the hub's mechanical stop, and a quantising
//! motor encoder. The link side is either the paper's single-joint test rig (`Jl` = 0.7 kg m^2,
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
//!   torque profiles, a person's compliant grip, a push into a wall) and known contact
//!   forces.
//! - [`scenario`]: named scenarios (the rig's fig7, fig8, ...; the arm's arm-hold, arm-sweep, arm-wall)
//!   shared by exo-lab and the plant process.
//! - [`plant`]: the [`Plant`] itself, its RK4 integration under a zero-order hold, and the
//!   [`PlantSample`] of sensor readings and ground truth each step produces.
//! - [`rng`]: SplitMix64, xoshiro256** and Box-Muller.
//!
//! For the plant process (`sim-plant run`, the package `sim-plant/process`, a thin shell
//! over Zenoh):
//! - [`gate`]: the [`TickGate`] that collects each tick's motor commands, decides when a
//!   lockstep tick may step and counts misses, late, duplicate, ahead and foreign commands.
//! - [`supervisor_gate`]: the [`SupervisorGate`] that, with `--supervisor-every N`, holds
//!   every N-th lockstep tick until the supervisor acknowledges it (its outer loop inside
//!   the lockstep), and counts its misses.
//! - [`node`]: the plant process's logic as a sans-IO [`protocol::node::Node`],
//!   [`PlantNode`]: waiting for the agents, lockstep and real-time stepping, the
//!   samples, truth and status it sends; the process only drives it on Zenoh.
//! - [`messages`]: library samples to the wire's sensor and truth messages.
//! - [`latency`]: the fixed-bucket [`LatencyHistogram`] of loop latency (from `protocol`).
//! - [`pacing`]: run length.
//! - [`status`]: builds the JSON status, info answer and exit summary (typed in
//!   `protocol::status::plant`, re-exported here).
//! - [`trace`]: the per-tick CSV trace shared with in-process runs.
//! - [`error`]: the crate's error type, [`PlantError`].

pub mod error;
pub mod gate;
pub mod handle;
/// The histogram lives in `protocol` (the agents time their answers with it too).
pub use protocol::latency;
pub mod messages;
pub mod node;
pub mod pacing;
pub mod params;
pub mod plant;
pub mod rng;
pub mod scenario;
pub mod script;
pub mod status;
pub mod supervisor_gate;
pub mod trace;

pub use error::PlantError;
pub use gate::{DRIVE_WATCHDOG_TICKS, JointCounters, TickGate, Verdict, WatchdogChange};
pub use handle::{HANDLE_SENSOR_NOISE_NM, HandleSensor};
pub use latency::{LatencyHistogram, LatencySummary};
pub use node::{Notice, PlantNode, PlantSettings, RunError, START_SETTLE_MS};
pub use pacing::planned_ticks;
pub use params::{
    EncoderParams, FlexibleJointParams, FrictionParams, JointStopParams, ParamMismatch,
    PassiveJointParams, SmoothedCoulomb, TorqueSensorParams,
};
pub use plant::{
    JointDrive, Plant, PlantOptions, PlantSample, PlantState, SensorReading, TrueJointState,
};
pub use scenario::{ControllerSettings, SCENARIO_NAMES, Scenario, ScenarioOptions};
pub use script::{ContactForce, HumanGrip, Kinematics, LinkScript, Motion, Profile, RampGrip};
pub use status::{PlantInfo, PlantStatus, RunState, RunSummary, StopReason};
pub use supervisor_gate::{
    Liveness, SupervisorCounters, SupervisorGate, SupervisorReport, SupervisorVerdict,
};
pub use trace::{TRACE_CSV_HEADER, TraceRow, TraceWriter};
