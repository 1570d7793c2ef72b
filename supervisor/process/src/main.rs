//! `supervisor`: the outer-loop process (`run`), the model check (`gravity`) and the
//! operator's commands (`status`, `watch`, `estop`, `reset`, `protective-stop`,
//! `exercise`), which talk to a running supervisor over Zenoh.
//!
//! `run` is a thin shell around [`supervisor::SupervisorNode`]: one thread drains what
//! arrived (liveliness changes, operator and info queries, joint states) into the node,
//! with the time, then wakes it; the node decides what goes out (safety commands at
//! once, setpoints every period in real time or on every complete set of joint states
//! in lockstep, with the tick that lets the plant go on, the status) and this thread
//! publishes it over Zenoh.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow, bail};
use clap::{Args, Parser, Subcommand, ValueEnum};
use protocol::Pacing;
use protocol::status::supervisor::{OperatorReply, SupervisorStatus};
use protocol::{
    ContactPoint, Direction, ExerciseSpec, HandleReference, JointId, JointReference,
    OperatorAction, OperatorRequest, SystemConfig,
};
use serde_json::{Value, json};
use supervisor::node::{NodeSettings, SupervisorNode};
use supervisor::{ExoModel, Settings, SupervisorCore};
use zenoh::Wait;
use zenoh::handlers::FifoChannel;
use zenoh_driver::runner::{Delivery, HookError, RunOptions, RunReport, run_node_with};
use zenoh_driver::{Role, ZenohArgs, ZenohContext};

mod model;
mod tools;

use model::{gravity, load};
use tools::{exercise, operator, status, watch};

#[derive(Debug, Parser)]
#[command(
    name = "supervisor",
    version,
    about = "RehabExos supervisor: gravity, exercises, safety envelope, operator commands"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the supervisor process.
    Run(Box<RunArgs>),
    /// Print the gravity torques tau_g(q) of the model at a pose.
    Gravity(GravityArgs),
    /// Print the running supervisor's status once.
    Status(ClientArgs),
    /// Show the running supervisor's status live (Ctrl-C to leave).
    Watch(WatchArgs),
    /// E-stop: every joint to torque-off at once.
    Estop(ClientArgs),
    /// Clear latched faults; motion restarts from the transparent exercise via a ramp.
    Reset(ClientArgs),
    /// Every joint to its protective stop (hold gravity, ramp down, torque off).
    ProtectiveStop(ClientArgs),
    /// Change the exercise (bumpless, through the configured ramp).
    Exercise(ExerciseArgs),
}

#[derive(Debug, Args)]
struct ModelArgs {
    /// Configuration file (TOML). Default: the embedded config/rehabexos.toml.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// URDF of exoskeleton plus arm. Default: the embedded config/rehabexos_right_arm.urdf.
    #[arg(long, value_name = "FILE")]
    urdf: Option<PathBuf>,
}

#[derive(Debug, Args)]
struct RunArgs {
    /// The exercise the first start-up ramps into instead of transparent, as the JSON of
    /// an exercise, e.g. '{"point":{"point":"handle","direction":"assist",
    /// "stiffness_n_per_m":800,"damping_ns_per_m":60,"reference":{"axis":[0,0,1],
    /// "amplitude_m":0,"frequency_hz":0}}}'. Checked against the operator limits.
    #[arg(long, value_name = "JSON", value_parser = parse_exercise_json)]
    start_exercise: Option<ExerciseSpec>,
    /// Contact point of the patient-force estimate in the status: handle, forearm-cuff,
    /// upper-arm-cuff.
    #[arg(long, default_value = "handle", value_parser = parse_point)]
    force_point: ContactPoint,
    #[command(flatten)]
    model: ModelArgs,
    /// How the plant is paced: realtime (own clock, default) or lockstep (the plant
    /// waits for this supervisor's tick; start the plant with --supervisor-every 4).
    #[arg(long, default_value_t = Pacing::RealTime, value_parser = zenoh_driver::flags::pacing_parser())]
    timing: Pacing,
    /// The plant's and agents' period; joint states carry its ticks.
    #[arg(long = "plant-period", value_name = "S", default_value_t = 1e-3)]
    plant_period_s: f64,
    /// Lockstep: wall-clock silence of an agent before it counts as lost.
    #[arg(long, value_name = "MS", default_value_t = 2000)]
    lockstep_timeout_ms: u64,
    /// Rate of the JSON status on <prefix>/supervisor/status.
    #[arg(long, value_name = "HZ", default_value_t = 10.0)]
    status_hz: f64,
    /// Stop after this many seconds of wall-clock time.
    #[arg(long, value_name = "S")]
    duration: Option<f64>,
    /// Lockstep: exit after stepping on the joint states of this plant tick (a run of
    /// the plant's `--duration` ends at its last tick).
    #[arg(long, value_name = "TICK")]
    until_tick: Option<u64>,
    /// Print a JSON summary line on exit.
    #[arg(long)]
    summary: bool,
    #[command(flatten)]
    realtime: zenoh_driver::realtime::RealtimeArgs,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

#[derive(Debug, Args)]
struct GravityArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Joint angles, rad: J1=0.3,J2=0.4,J3=0.2,J4=0.9 (every actuated joint; J5 may be
    /// given too, else the configured passive angle).
    #[arg(long, value_name = "J=RAD,...")]
    q: String,
    /// Print JSON ({"J1": Nm, ...}) instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
struct ClientArgs {
    /// How long to wait for the supervisor's answer.
    #[arg(long, value_name = "MS", default_value_t = 2000)]
    timeout_ms: u64,
    /// Print the raw JSON answer.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

#[derive(Debug, Args)]
struct WatchArgs {
    /// Leave after this many seconds.
    #[arg(long, value_name = "S")]
    duration: Option<f64>,
    /// Print each table below the last instead of redrawing the screen.
    #[arg(long)]
    plain: bool,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum ExerciseKind {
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
struct ExerciseArgs {
    kind: ExerciseKind,
    /// Point exercises: handle, forearm-cuff or upper-arm-cuff.
    #[arg(long, default_value = "handle", value_parser = parse_point)]
    point: ContactPoint,
    /// Spring stiffness: Nm/rad (joint) or N/m (handle).
    #[arg(long, default_value_t = 0.0)]
    stiffness: f64,
    /// Damping: Nm s/rad (joint) or N s/m (handle).
    #[arg(long, default_value_t = 0.0)]
    damping: f64,
    /// Joint exercises: the joint whose reference moves (none: hold the start pose).
    #[arg(long)]
    joint: Option<JointId>,
    /// Handle exercises: direction of the reference's motion, base frame: X,Y,Z.
    #[arg(long, default_value = "0,0,1")]
    axis: String,
    /// Reference amplitude: rad (joint) or m (handle); 0 holds the start pose.
    #[arg(long, default_value_t = 0.0)]
    amplitude: f64,
    /// Reference frequency, Hz.
    #[arg(long, default_value_t = 0.0)]
    frequency: f64,
    #[command(flatten)]
    client: ClientArgs,
}

fn parse_exercise_json(s: &str) -> Result<ExerciseSpec, String> {
    serde_json::from_str(s).map_err(|e| format!("not an exercise: {e}"))
}

fn parse_point(s: &str) -> Result<ContactPoint, String> {
    ContactPoint::parse(s).ok_or_else(|| {
        format!("unknown contact point {s:?} (known: handle, forearm-cuff, upper-arm-cuff)")
    })
}

fn log_events(node: &mut SupervisorNode, _: &RunReport) -> Result<(), HookError> {
    for event in node.take_events() {
        eprintln!("supervisor: {event}");
    }
    Ok(())
}

fn run(args: &RunArgs) -> anyhow::Result<()> {
    if !(args.status_hz.is_finite() && args.status_hz > 0.0) {
        bail!("--status-hz = {}: must be finite and > 0", args.status_hz);
    }
    let (config, model, envelopes) = load(&args.model)?;
    let sup = config
        .supervisor
        .clone()
        .ok_or(supervisor::SetupError::NoSupervisorConfig)?;
    let pacing = args.timing;
    let core = SupervisorCore::new(
        model,
        Settings {
            config: sup.clone(),
            envelopes,
            pacing,
            plant_period_s: args.plant_period_s,
            lockstep_timeout_ns: args.lockstep_timeout_ms.saturating_mul(1_000_000),
            initial_exercise: args.start_exercise.unwrap_or(ExerciseSpec::Transparent),
            force_point: args.force_point,
        },
    )?
    // Sequence numbers from the wall clock (microseconds): a restarted supervisor's
    // setpoints and commands then come after its predecessor's, which the agents
    // require (they reject a number that is not newer as a replay).
    .with_sequence_base(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| u64::try_from(d.as_micros()).unwrap_or(0)),
    );
    eprintln!(
        "supervisor: joints {}, {} at {:.0} Hz, liveness timeout {} periods ({:.0} ms), exercise ramp {} s, handle force budget {} N",
        core.joints()
            .iter()
            .map(JointId::to_string)
            .collect::<Vec<_>>()
            .join(" "),
        match pacing {
            Pacing::RealTime => "real time",
            Pacing::Lockstep => "lockstep",
        },
        1.0 / sup.period_s,
        sup.liveness_timeout_periods,
        f64::from(sup.liveness_timeout_periods) * sup.period_s * 1e3,
        sup.exercise_ramp_s,
        sup.handle_force_max_n,
    );

    let keys = args.zenoh.keys()?;
    let node = SupervisorNode::new(
        core,
        NodeSettings {
            keys: keys.clone(),
            start_ns: 0,
            status_interval_ns: u64::try_from(
                Duration::from_secs_f64(1.0 / args.status_hz).as_nanos(),
            )
            .unwrap_or(u64::MAX),
            until_tick: args.until_tick,
        },
    );
    args.realtime
        .apply_for("supervisor")
        .context("--rt-priority")?;
    let session = args
        .zenoh
        .open(Role::Member)
        .context("opening the zenoh session")?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = Arc::clone(&stop);
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("installing the SIGINT/SIGTERM handler")?;
    }
    let mut options = RunOptions::new(pacing, stop);
    // One thread handles everything, in both pacings: safety commands are blocking puts,
    // which must not run on zenoh's receive thread.
    options.delivery = Delivery::Queued { depth: 2048 };
    options.duration = args.duration.map(Duration::from_secs_f64);
    // The token stays until the gated plant has ended: going at once, it overtook the
    // last tick once in CI, a supervisor miss.
    options.linger = Some((
        keys.alive_plant(),
        Duration::from_millis(args.lockstep_timeout_ms),
    ));
    let (node, driver) = run_node_with(&session, node, &options, log_events)?;
    let _ = session.close().wait();
    if args.summary {
        let mut line = serde_json::to_value(node.status())?;
        if let Some(map) = line.as_object_mut() {
            let counters = node.counters();
            map.insert(
                "shell".to_owned(),
                json!({
                    "put_errors": driver.counters.send_failures + counters.encode_errors,
                    "state_decode_errors": counters.state_decode_errors,
                }),
            );
        }
        println!("{line}");
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Run(args) => run(args),
        Command::Gravity(args) => gravity(args),
        Command::Status(args) => status(args),
        Command::Watch(args) => watch(args),
        Command::Estop(args) => operator(args, OperatorAction::EStop),
        Command::Reset(args) => operator(args, OperatorAction::Reset),
        Command::ProtectiveStop(args) => operator(args, OperatorAction::ProtectiveStop),
        Command::Exercise(args) => exercise(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("supervisor: {err:#}");
            ExitCode::FAILURE
        }
    }
}
