//! The flags of every `supervisor` subcommand: `run` ([`RunArgs`]), `gravity`
//! ([`GravityArgs`], with the model's files, [`ModelArgs`], which `run` shares), the
//! operator's commands ([`ClientArgs`], [`WatchArgs`], [`ExerciseArgs`]), and the parsers
//! of the values clap cannot read by itself. `main.rs` holds the command line's top level
//! around them.

use std::path::PathBuf;

use clap::{Args, ValueEnum};
use protocol::{ContactPoint, ExerciseSpec, JointId, Pacing};
use zenoh_driver::ZenohArgs;

#[derive(Debug, Args)]
pub(crate) struct ModelArgs {
    /// Configuration file (TOML). Default: the embedded config/rehabexos.toml.
    #[arg(long, value_name = "FILE")]
    pub(crate) config: Option<PathBuf>,
    /// URDF of exoskeleton plus arm. Default: the embedded config/rehabexos_right_arm.urdf.
    #[arg(long, value_name = "FILE")]
    pub(crate) urdf: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub(crate) struct RunArgs {
    /// The exercise the first start-up ramps into instead of transparent, as the JSON of
    /// an exercise, e.g. '{"point":{"point":"handle","direction":"assist",
    /// "stiffness_n_per_m":800,"damping_ns_per_m":60,"reference":{"axis":[0,0,1],
    /// "amplitude_m":0,"frequency_hz":0}}}'. Checked against the operator limits.
    #[arg(long, value_name = "JSON", value_parser = parse_exercise_json)]
    pub(crate) start_exercise: Option<ExerciseSpec>,
    /// Contact point of the patient-force estimate in the status: handle, forearm-cuff,
    /// upper-arm-cuff.
    #[arg(long, default_value = "handle", value_parser = parse_point)]
    pub(crate) force_point: ContactPoint,
    #[command(flatten)]
    pub(crate) model: ModelArgs,
    /// How the plant is paced: realtime (own clock, default) or lockstep (the plant
    /// waits for this supervisor's tick; start the plant with --supervisor-every 4).
    #[arg(long, default_value_t = Pacing::RealTime, value_parser = zenoh_driver::flags::pacing_parser())]
    pub(crate) timing: Pacing,
    /// The plant's and agents' period; joint states carry its ticks.
    #[arg(long = "plant-period", value_name = "S", default_value_t = 1e-3)]
    pub(crate) plant_period_s: f64,
    /// Lockstep: wall-clock silence of an agent before it counts as lost.
    #[arg(long, value_name = "MS", default_value_t = 2000)]
    pub(crate) lockstep_timeout_ms: u64,
    /// Rate of the JSON status on <prefix>/supervisor/status.
    #[arg(long, value_name = "HZ", default_value_t = 10.0)]
    pub(crate) status_hz: f64,
    /// Stop after this many seconds of wall-clock time.
    #[arg(long, value_name = "S")]
    pub(crate) duration: Option<f64>,
    /// Lockstep: exit after stepping on the joint states of this plant tick (a run of
    /// the plant's `--duration` ends at its last tick).
    #[arg(long, value_name = "TICK")]
    pub(crate) until_tick: Option<u64>,
    /// Print a JSON summary line on exit.
    #[arg(long)]
    pub(crate) summary: bool,
    #[command(flatten)]
    pub(crate) realtime: zenoh_driver::realtime::RealtimeArgs,
    #[command(flatten)]
    pub(crate) zenoh: ZenohArgs,
}

#[derive(Debug, Args)]
pub(crate) struct GravityArgs {
    #[command(flatten)]
    pub(crate) model: ModelArgs,
    /// Joint angles, rad: J1=0.3,J2=0.4,J3=0.2,J4=0.9 (every actuated joint; J5 may be
    /// given too, else the configured passive angle).
    #[arg(long, value_name = "J=RAD,...")]
    pub(crate) q: String,
    /// Print JSON ({"J1": Nm, ...}) instead of a table.
    #[arg(long)]
    pub(crate) json: bool,
}

#[derive(Debug, Args)]
pub(crate) struct ClientArgs {
    /// How long to wait for the supervisor's answer.
    #[arg(long, value_name = "MS", default_value_t = 2000)]
    pub(crate) timeout_ms: u64,
    /// Print the raw JSON answer.
    #[arg(long)]
    pub(crate) json: bool,
    #[command(flatten)]
    pub(crate) zenoh: ZenohArgs,
}

#[derive(Debug, Args)]
pub(crate) struct WatchArgs {
    /// Leave after this many seconds.
    #[arg(long, value_name = "S")]
    pub(crate) duration: Option<f64>,
    /// Print each table below the last instead of redrawing the screen.
    #[arg(long)]
    pub(crate) plain: bool,
    #[command(flatten)]
    pub(crate) zenoh: ZenohArgs,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub(crate) enum ExerciseKind {
    Transparent,
    JointAssist,
    JointResist,
    HandleAssist,
    HandleResist,
    /// A spring-damper at the contact point `--point` (its own force budget).
    PointAssist,
    PointResist,
}

#[derive(Debug, Args)]
pub(crate) struct ExerciseArgs {
    pub(crate) kind: ExerciseKind,
    /// Point exercises: handle, forearm-cuff or upper-arm-cuff.
    #[arg(long, default_value = "handle", value_parser = parse_point)]
    pub(crate) point: ContactPoint,
    /// Spring stiffness: Nm/rad (joint) or N/m (handle).
    #[arg(long, default_value_t = 0.0)]
    pub(crate) stiffness: f64,
    /// Damping: Nm s/rad (joint) or N s/m (handle).
    #[arg(long, default_value_t = 0.0)]
    pub(crate) damping: f64,
    /// Joint exercises: the joint whose reference moves (none: hold the start pose).
    #[arg(long)]
    pub(crate) joint: Option<JointId>,
    /// Handle exercises: direction of the reference's motion, base frame: X,Y,Z.
    #[arg(long, default_value = "0,0,1")]
    pub(crate) axis: String,
    /// Reference amplitude: rad (joint) or m (handle); 0 holds the start pose.
    #[arg(long, default_value_t = 0.0)]
    pub(crate) amplitude: f64,
    /// Reference frequency, Hz.
    #[arg(long, default_value_t = 0.0)]
    pub(crate) frequency: f64,
    #[command(flatten)]
    pub(crate) client: ClientArgs,
}

fn parse_exercise_json(s: &str) -> Result<ExerciseSpec, String> {
    serde_json::from_str(s).map_err(|e| format!("not an exercise: {e}"))
}

fn parse_point(s: &str) -> Result<ContactPoint, String> {
    ContactPoint::parse(s).ok_or_else(|| {
        format!("unknown contact point {s:?} (known: handle, forearm-cuff, upper-arm-cuff)")
    })
}
