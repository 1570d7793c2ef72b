//! One flexible joint's LQG torque controller (the control heart of rehabexos-control).
//!
//! Pure library code: every function takes its inputs (and time, where it matters) as
//! arguments and does no I/O, so the same code runs in the agent process, in the
//! scenarios on the in-memory driver and in the reports.
//!
//! - [`model`]: the joint as the controller believes it, its tuning and friction model.
//! - [`riccati`]: CARE/DARE/Lyapunov/Sylvester solvers with residual checks (no LAPACK).
//! - [`design`]: continuous (paper) and discrete (run-time) LQ + Kalman designs, the laws
//!   JTF1..JTF3 and their variants, reported in the paper's k1..k4, L convention.
//! - [`regulator`]: the allocation-free step run once per control period.
//! - [`analysis`]: the sampled closed loop's spectral radius and delay margin (free and
//!   clamped link).
//! - [`retune`]: live tuning, pure: a requested q1/q2/V-W change to a validated candidate
//!   regulator or the reason it is refused.
//! - [`setpoint`]: local setpoint profiles (commissioning, scenarios).
//! - [`shaping`]: the paper's three ways to set `tau_s^D` (simple, with the link
//!   acceleration, with an outer interaction-torque loop).
//! - [`report`]: the design as the JSON that `joint-agent design` prints.
//! - [`agent`]: the agent's core: the regulator inside its local safety rules (stale
//!   sensor and setpoint, range, NaN, e-stop, protective stop, latched faults, reset),
//!   driven by events with the time passed in.
//! - [`fallback`]: when the agent falls back to a slower law (its samples come late and
//!   bunched) and when it returns.
//! - [`schedule`]: gain scheduling on the link inertia: a checked table of designs over
//!   the joint's inertia range and the rule that picks one from the supervisor's `M_ii(q)`.
//! - [`sensor_value`]: what each of the joint's sensors (torque sensor, motor and link
//!   encoders) adds to the Kalman estimate, as its steady-state spread.
//! - [`cadence`]: when the agent publishes its state (every N samples in real time, on
//!   plant ticks that are multiples of N in lockstep).
//! - [`timing`]: loop timing statistics (jitter histogram, late and missed samples).
//! - [`freshness`]: how late a sample arrives against the quickest recent one, without
//!   synchronised clocks (a receive-thread agent sheds its backlog with it).
//! - [`io`]: the joint I/O trait, the seam between the loop and the hardware.
//! - [`node`]: the agent as a sans-IO node (`protocol::node::Node`): the core with its
//!   loop's logic (cadence, status, black box, late samples, retune install, end).
//! - [`blackbox`]: the black-box recorder (the last seconds in a ring, dumped on a fault
//!   or on request), its file format and its replay (record == replay).

pub mod agent;
pub mod analysis;
pub mod blackbox;
pub mod cadence;
pub mod design;
pub mod fallback;
pub mod freshness;
pub mod io;
pub mod model;
pub mod node;
pub mod regulator;
pub mod report;
pub mod retune;
pub mod riccati;
pub mod schedule;
pub mod sensor_value;
pub mod setpoint;
pub mod shaping;
pub mod timing;

pub use agent::{
    AgentCore, AgentError, AgentMode, AgentParams, DesignKind, Rejection, SetpointSource,
};
pub use design::{
    ContinuousDesign, DesignError, DiscreteDesign, ExogenousGains, FeedForward, Law, LawSpec,
    PaperGains, design_continuous, design_discrete,
};
pub use fallback::LawInForce;
pub use io::{IoError, JointIo};
pub use model::{Filter, FrictionModel, JointModel, Measurement, SetpointGain, Tuning};
pub use regulator::{Regulator, RegulatorState, StepInput, StepOutput, TorqueLimits};
