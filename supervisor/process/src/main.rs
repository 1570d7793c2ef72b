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
use protocol::node::{Input, Node, Outbox, PayloadEncoding, PublicationId, QueryId, QueryableId};
use protocol::status::supervisor::{OperatorReply, SupervisorStatus};
use protocol::{
    ContactPoint, Direction, ExerciseSpec, HandleReference, JointId, JointReference,
    OperatorAction, OperatorRequest, SystemConfig,
};
use serde_json::{Value, json};
use supervisor::node::{INFO, NodeSettings, OPERATOR, STATES, SupervisorNode};
use supervisor::{ExoModel, Settings, SupervisorCore};
use zenoh::Wait;
use zenoh::handlers::FifoChannel;
use zenoh::pubsub::Publisher;
use zenoh::query::Query;
use zenoh::sample::SampleKind;
use zenoh_driver::qos::{declare_publisher, json_encoding, wire_encoding};
use zenoh_driver::{Role, ZenohArgs, publisher_qos};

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

/// Zenoh errors are boxed trait objects; give them the context anyhow would.
fn zenoh_ctx<T>(result: zenoh::Result<T>, what: &str) -> anyhow::Result<T> {
    result.map_err(|e| anyhow!("{what}: {e}"))
}

/// Loads the configuration, the model and the envelopes of every configured joint.
fn load(
    args: &ModelArgs,
) -> anyhow::Result<(SystemConfig, ExoModel, Vec<protocol::EnvelopeConfig>)> {
    let config = SystemConfig::load(args.config.as_deref()).context("loading configuration")?;
    let sup = config
        .supervisor
        .as_ref()
        .ok_or(supervisor::SetupError::NoSupervisorConfig)?;
    let mut joints = Vec::new();
    let mut envelopes = Vec::new();
    for (name, joint) in &config.joints {
        let id: JointId = name
            .parse()
            .with_context(|| format!("[joints.{name}] is not a joint name"))?;
        let envelope = joint
            .envelope
            .ok_or(supervisor::SetupError::NoEnvelope { joint: id })?;
        joints.push(id);
        envelopes.push(envelope);
    }
    let side = config.exoskeleton.side;
    let model = ExoModel::load_side(
        args.urdf.as_deref(),
        side,
        &joints,
        &sup.passive_joint_angles_rad,
    )
    .with_context(|| format!("loading the {} arm's model", side.name()))?;
    Ok((config, model, envelopes))
}

/// `J1=0.3,J2=0.4` into a map; every name must be a joint of the model.
fn parse_pose(text: &str) -> anyhow::Result<BTreeMap<String, f64>> {
    let mut pose = BTreeMap::new();
    for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let (name, value) = part
            .split_once('=')
            .ok_or_else(|| anyhow!("--q: {part:?} is not JOINT=RAD"))?;
        let angle: f64 = value
            .trim()
            .parse()
            .with_context(|| format!("--q: {name}={value}: not a number"))?;
        if !angle.is_finite() {
            bail!("--q: {name} = {angle}: must be finite");
        }
        if pose.insert(name.trim().to_owned(), angle).is_some() {
            bail!("--q: {name} given twice");
        }
    }
    Ok(pose)
}

fn gravity(args: &GravityArgs) -> anyhow::Result<()> {
    let (config, model, _) = load(&args.model)?;
    let mut pose = parse_pose(&args.q)?;
    let mut passive = config
        .supervisor
        .map(|s| s.passive_joint_angles_rad)
        .unwrap_or_default();
    for name in model.arm().joint_names() {
        if passive.contains_key(name)
            && let Some(angle) = pose.remove(name)
        {
            passive.insert(name.clone(), angle);
        }
    }
    let model = ExoModel::new(model.arm().clone(), model.joints(), &passive)?;
    let mut q = Vec::with_capacity(model.joints().len());
    for joint in model.joints() {
        let name = joint.to_string();
        q.push(
            pose.remove(&name)
                .ok_or_else(|| anyhow!("--q: no angle for {name} (need every actuated joint)"))?,
        );
    }
    if let Some(extra) = pose.keys().next() {
        bail!(
            "--q: {extra} is not a joint of the model (joints: {})",
            model.arm().joint_names().join(", ")
        );
    }
    let tau = model.gravity_torques_nm(&q)?;
    if args.json {
        let map: BTreeMap<String, f64> = model
            .joints()
            .iter()
            .map(JointId::to_string)
            .zip(tau.iter().copied())
            .collect();
        println!("{}", serde_json::to_string(&map)?);
    } else {
        println!("joint  q_rad     tau_g_Nm");
        for ((joint, q), t) in model.joints().iter().zip(&q).zip(&tau) {
            println!("{:<6} {q:>8.4}  {t:>9.4}", joint.to_string());
        }
    }
    Ok(())
}

fn now_ns(start: Instant) -> u64 {
    u64::try_from(start.elapsed().as_nanos()).unwrap_or(u64::MAX)
}

/// The node's publications over Zenoh, and the queries being answered.
struct ZenohOutbox {
    /// In the order of the node's declarations.
    publishers: Vec<Publisher<'static>>,
    /// The query the node is handling, with the key its reply goes on.
    query: Option<(QueryId, Query, String)>,
    put_errors: u64,
}

impl Outbox for ZenohOutbox {
    fn publish(&mut self, publication: PublicationId, payload: &[u8]) {
        let ok = self
            .publishers
            .get(publication.0)
            .is_some_and(|p| p.put(payload.to_vec()).wait().is_ok());
        if !ok {
            self.put_errors += 1;
        }
    }

    fn reply(&mut self, id: QueryId, payload: &[u8]) {
        if let Some((held, query, key)) = &self.query
            && *held == id
        {
            let _ = query
                .reply(key.as_str(), payload.to_vec())
                .encoding(json_encoding())
                .wait();
        }
    }
}

/// Hands a query to the node, which answers it through the outbox.
fn answer(
    node: &mut SupervisorNode,
    out: &mut ZenohOutbox,
    now: u64,
    queryable: QueryableId,
    key: &str,
    query: Query,
    number: &mut u64,
) {
    *number += 1;
    let id = QueryId(*number);
    // No payload reads as empty: the node answers that it carries no request.
    let payload = query
        .payload()
        .map(|p| p.to_bytes().into_owned())
        .unwrap_or_default();
    out.query = Some((id, query, key.to_owned()));
    node.handle(
        now,
        Input::Query {
            queryable,
            id,
            payload: &payload,
        },
        out,
    );
    out.query = None;
}

fn log_events(node: &mut SupervisorNode) {
    for event in node.take_events() {
        eprintln!("supervisor: {event}");
    }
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
    let mut node = SupervisorNode::new(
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
    let decl = node.declarations();
    args.realtime
        .apply_for("supervisor")
        .context("--rt-priority")?;
    let session = args
        .zenoh
        .open(Role::Member)
        .context("opening the zenoh session")?;
    let mut publishers = Vec::with_capacity(decl.publications.len());
    for publication in &decl.publications {
        let encoding = match publication.encoding {
            PayloadEncoding::Wire => wire_encoding(),
            PayloadEncoding::Json => json_encoding(),
        };
        publishers.push(zenoh_ctx(
            declare_publisher(
                &session,
                publication.key.clone(),
                publisher_qos(publication.traffic, pacing),
                encoding,
            ),
            &format!("declaring the publisher on {}", publication.key),
        )?);
    }
    let states = zenoh_ctx(
        session
            .declare_subscriber(decl.subscriptions[STATES.0].as_str())
            .with(FifoChannel::new(1024))
            .wait(),
        "subscribing to joint states",
    )?;
    let alive = zenoh_ctx(
        session
            .liveliness()
            .declare_subscriber(decl.watched_tokens[0].as_str())
            .history(true)
            .with(FifoChannel::new(256))
            .wait(),
        "subscribing to liveliness",
    )?;
    let operator_key = decl.queryables[OPERATOR.0].clone();
    let info_key = decl.queryables[INFO.0].clone();
    let operator = zenoh_ctx(
        session
            .declare_queryable(operator_key.as_str())
            .with(FifoChannel::new(64))
            .wait(),
        "declaring the operator queryable",
    )?;
    let info = zenoh_ctx(
        session
            .declare_queryable(info_key.as_str())
            .with(FifoChannel::new(64))
            .wait(),
        "declaring the info queryable",
    )?;
    let token = zenoh_ctx(
        session
            .liveliness()
            .declare_token(keys.alive_supervisor())
            .wait(),
        "declaring the liveliness token",
    )?;

    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = Arc::clone(&stop);
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("installing the SIGINT/SIGTERM handler")?;
    }
    let start = Instant::now();
    let deadline = args.duration.map(|s| start + Duration::from_secs_f64(s));
    let mut out = ZenohOutbox {
        publishers,
        query: None,
        put_errors: 0,
    };
    let mut queries = 0u64;

    while !node.finished()
        && !stop.load(Ordering::Relaxed)
        && deadline.is_none_or(|d| Instant::now() < d)
    {
        // Liveliness first: a lost agent must stop the others before anything else.
        while let Ok(Some(sample)) = alive.try_recv() {
            let input = Input::Token {
                key: sample.key_expr().as_str(),
                alive: sample.kind() == SampleKind::Put,
            };
            node.handle(now_ns(start), input, &mut out);
        }
        log_events(&mut node);
        while let Ok(Some(query)) = operator.try_recv() {
            let now = now_ns(start);
            answer(
                &mut node,
                &mut out,
                now,
                OPERATOR,
                &operator_key,
                query,
                &mut queries,
            );
            log_events(&mut node);
        }
        while let Ok(Some(query)) = info.try_recv() {
            let now = now_ns(start);
            answer(
                &mut node,
                &mut out,
                now,
                INFO,
                &info_key,
                query,
                &mut queries,
            );
        }
        // States: wait for them up to the node's next wake (at most a short slice), so
        // the loop sleeps when nothing happens.
        let now = now_ns(start);
        let wait = Duration::from_nanos(
            node.next_wake_ns()
                .map_or(u64::MAX, |w| w.saturating_sub(now)),
        )
        .min(Duration::from_millis(5));
        let mut first = states.recv_timeout(wait).ok().flatten();
        while let Some(sample) = first
            .take()
            .or_else(|| states.try_recv().ok().flatten())
            .filter(|_| !node.finished())
        {
            let input = Input::Message {
                subscription: STATES,
                key: sample.key_expr().as_str(),
                payload: &sample.payload().to_bytes(),
            };
            node.handle(now_ns(start), input, &mut out);
        }
        node.handle(now_ns(start), Input::Wake, &mut out);
        log_events(&mut node);
    }
    node.publish_status(&mut out);
    if node.finished() {
        // The token stays until the gated plant has ended (`token_gone_within`): going
        // at once, it overtook the last tick once in CI, a supervisor miss.
        let linger = Duration::from_millis(args.lockstep_timeout_ms);
        if !zenoh_driver::session::token_gone_within(&alive, &keys.alive_plant(), linger, &stop) {
            eprintln!(
                "supervisor: the plant's token was still there {} ms after the last tick",
                args.lockstep_timeout_ms
            );
        }
    }
    let _ = token.undeclare().wait();
    let _ = session.close().wait();
    if args.summary {
        let mut line = serde_json::to_value(node.status())?;
        if let Some(map) = line.as_object_mut() {
            let counters = node.counters();
            map.insert(
                "shell".to_owned(),
                json!({
                    "put_errors": out.put_errors + counters.encode_errors,
                    "state_decode_errors": counters.state_decode_errors,
                }),
            );
        }
        println!("{line}");
    }
    Ok(())
}

/// Sends one query to the running supervisor and returns its JSON answer.
fn ask(args: &ClientArgs, key: &str, payload: Option<Vec<u8>>) -> anyhow::Result<Value> {
    let session = args
        .zenoh
        .open(Role::Tool)
        .context("opening the zenoh session")?;
    let timeout = Duration::from_millis(args.timeout_ms);
    // The first reply is the supervisor's (one supervisor per prefix).
    let answer = zenoh_driver::session::ask_json(
        &session,
        key,
        payload.as_deref(),
        timeout,
        Duration::from_millis(500),
        "supervisor",
    );
    let _ = session.close().wait();
    answer.map_err(|e| match e {
        zenoh_driver::session::AskError::NoAnswer { .. } => {
            anyhow!("{e}: is `supervisor run` running, with the same --prefix and endpoints?")
        }
        e => e.into(),
    })
}

fn operator(args: &ClientArgs, action: OperatorAction) -> anyhow::Result<()> {
    let keys = args.zenoh.keys()?;
    let request = OperatorRequest {
        seq: 1,
        timestamp_ns: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)),
        action,
    };
    let bytes = protocol::encode(&request).context("encoding the request")?;
    let answer = ask(args, &keys.supervisor_operator(), Some(bytes))?;
    if args.json {
        println!("{answer}");
    }
    let reply: OperatorReply =
        serde_json::from_value(answer).context("the supervisor's answer is not a reply")?;
    match (reply.ok, reply.result) {
        (true, Some(result)) => {
            if !args.json {
                println!("{} (supervisor now {})", result.done, result.mode.name());
            }
            Ok(())
        }
        (true, None) => Ok(()),
        (false, _) => bail!(
            "{}",
            reply.error.as_deref().unwrap_or("the supervisor refused")
        ),
    }
}

fn exercise(args: &ExerciseArgs) -> anyhow::Result<()> {
    let axis: Vec<f64> = args
        .axis
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("--axis {:?}: expected X,Y,Z", args.axis))?;
    let axis: [f64; 3] = axis
        .try_into()
        .map_err(|_| anyhow!("--axis {:?}: expected three numbers X,Y,Z", args.axis))?;
    let joint = |direction| ExerciseSpec::Joint {
        direction,
        stiffness_nm_per_rad: args.stiffness,
        damping_nms_per_rad: args.damping,
        reference: JointReference {
            joint: args.joint,
            amplitude_rad: args.amplitude,
            frequency_hz: args.frequency,
        },
    };
    let handle = |direction| ExerciseSpec::Handle {
        direction,
        stiffness_n_per_m: args.stiffness,
        damping_ns_per_m: args.damping,
        reference: HandleReference {
            axis,
            amplitude_m: args.amplitude,
            frequency_hz: args.frequency,
        },
    };
    let spec = match args.kind {
        ExerciseKind::Transparent => ExerciseSpec::Transparent,
        ExerciseKind::JointAssist => joint(Direction::Assist),
        ExerciseKind::JointResist => joint(Direction::Resist),
        ExerciseKind::HandleAssist => handle(Direction::Assist),
        ExerciseKind::HandleResist => handle(Direction::Resist),
        ExerciseKind::PointAssist | ExerciseKind::PointResist => ExerciseSpec::Point {
            point: args.point,
            direction: if args.kind == ExerciseKind::PointAssist {
                Direction::Assist
            } else {
                Direction::Resist
            },
            stiffness_n_per_m: args.stiffness,
            damping_ns_per_m: args.damping,
            reference: HandleReference {
                axis,
                amplitude_m: args.amplitude,
                frequency_hz: args.frequency,
            },
        },
    };
    operator(&args.client, OperatorAction::SetExercise(spec))
}

fn status(args: &ClientArgs) -> anyhow::Result<()> {
    let keys = args.zenoh.keys()?;
    let answer = ask(args, &keys.supervisor_info(), None)?;
    if args.json {
        println!("{answer}");
    } else {
        let status: SupervisorStatus =
            serde_json::from_value(answer).context("the supervisor's answer is not its status")?;
        print!("{}", supervisor::view::render(&status));
    }
    Ok(())
}

fn watch(args: &WatchArgs) -> anyhow::Result<()> {
    let keys = args.zenoh.keys()?;
    let session = args
        .zenoh
        .open(Role::Tool)
        .context("opening the zenoh session")?;
    let subscriber = zenoh_ctx(
        session
            .declare_subscriber(keys.supervisor_status())
            .with(FifoChannel::new(16))
            .wait(),
        "subscribing to the supervisor status",
    )?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = Arc::clone(&stop);
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("installing the SIGINT handler")?;
    }
    let start = Instant::now();
    let mut last_seen = Instant::now();
    let mut warned = false;
    while !stop.load(Ordering::Relaxed)
        && args
            .duration
            .is_none_or(|d| start.elapsed().as_secs_f64() < d)
    {
        match subscriber.recv_timeout(Duration::from_millis(200)) {
            Ok(Some(sample)) => {
                last_seen = Instant::now();
                warned = false;
                let text = sample.payload().try_to_string().unwrap_or_default();
                let status = match serde_json::from_str::<SupervisorStatus>(&text) {
                    Ok(status) => status,
                    Err(e) => {
                        eprintln!(
                            "supervisor watch: a status that is not a supervisor status on {}: {e}",
                            sample.key_expr()
                        );
                        continue;
                    }
                };
                if !args.plain {
                    // Clear the screen and go home: a redrawn table, not a scroll.
                    print!("\x1b[2J\x1b[H");
                }
                println!("{}", supervisor::view::render(&status));
            }
            _ => {
                if !warned && last_seen.elapsed() > Duration::from_secs(2) {
                    eprintln!(
                        "supervisor watch: no status on {} for 2 s: is `supervisor run` running, with the same --prefix and endpoints?",
                        keys.supervisor_status()
                    );
                    warned = true;
                }
            }
        }
    }
    let _ = session.close().wait();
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
