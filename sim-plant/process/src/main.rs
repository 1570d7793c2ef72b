//! `sim-plant run`: the simulated exoskeleton as a process on Zenoh, the hub the joint
//! agents connect to.
//!
//! A thin shell: the physics is [`sim_plant::Plant`], the command bookkeeping
//! [`sim_plant::TickGate`], the reports [`sim_plant::status`] and the trace
//! [`sim_plant::trace`]; this file wires them to a clock, the CLI and Zenoh.
//!
//! Per tick `n` (the plant's step index): publish each joint's sensor sample of the state
//! at `n` (and its ground truth every `--truth-every` ticks), collect the agents' motor
//! commands answering tick `n`, then step to `n + 1` with the torque each joint holds
//! (zero-order hold). Lockstep steps once every joint has answered tick `n` (or at
//! `--lockstep-timeout-ms`, counting a miss); real time steps at each period's deadline on
//! the monotonic clock with whatever has arrived.
//!
//! With `--supervisor-every N` (lockstep only), every tick `n` with `n % N == 0` also
//! waits for the supervisor's `SupervisorTick { tick: n }` (its setpoints from the joint
//! states of tick `n` are out), under the same timeout, counting a supervisor miss;
//! [`sim_plant::SupervisorGate`] decides. The plant then also waits for the supervisor's
//! liveliness token at start, and stops waiting for its ticks while the token is gone.
//!
//! Keys (under `--prefix`, default `rehabexos`):
//! - publishes `<prefix>/<J>/sensor` (postcard SensorSample, control QoS),
//!   `<prefix>/plant/truth/<J>` (postcard JointTruth), `<prefix>/plant/status` (JSON);
//! - subscribes `<prefix>/*/command` (postcard MotorCommand), the liveliness tokens
//!   `<prefix>/alive/*` and, with `--supervisor-every`, `<prefix>/supervisor/tick`
//!   (postcard SupervisorTick);
//! - answers `<prefix>/plant/info` (JSON) and holds the token `<prefix>/alive/plant`.
//!
//! Threads: the main thread runs the loop; zenoh's own threads run the callbacks, which
//! only decode, timestamp and hand over through a bounded channel (never blocking), so the
//! loop owns all state and needs no locks beyond the info snapshot.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender, TryRecvError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use clap::{Args, Parser, Subcommand};
use protocol::keys::SUPERVISOR_PROCESS;
use protocol::{
    Encoder, JointId, JointLeaf, Keys, MotorCommand, Pacing, SupervisorTick, SystemConfig,
};
use sim_plant::messages::{Stamp, sensor_message, truth_message};
use sim_plant::status::{InputCounters, StatusInputs};
use sim_plant::{
    HandleSensor, LatencyHistogram, Liveness, PlantInfo, PlantSample, PlantStatus, RunState,
    RunSummary, Scenario, ScenarioOptions, SpinMargin, StopReason, SupervisorGate, TickGate,
    TraceWriter, planned_ticks,
};
use zenoh::Wait;
use zenoh::pubsub::Publisher;
use zenoh::sample::{Sample, SampleKind};
use zenoh_driver::qos::{declare_publisher, json_encoding, wire_encoding};
use zenoh_driver::{Role, Traffic, ZenohArgs, publisher_qos};

/// Commands the receive callbacks may queue ahead of the loop. Four joints at 1 kHz fill
/// it in a second: only a loop that has stopped reading gets there, and then the newest
/// are dropped and counted rather than blocking zenoh's receive thread.
const COMMAND_QUEUE_LEN: usize = 4096;

/// Longest single wait of the lockstep loop, so that a signal or a status refresh is
/// never held up by a long `--lockstep-timeout-ms`.
const WAIT_SLICE: Duration = Duration::from_millis(50);

/// How often the info snapshot is refreshed when `--status-hz 0` turns publishing off.
const INFO_REFRESH: Duration = Duration::from_millis(100);

/// Default of `--spin-max-us`. Measured on a 2-vCPU VM, 1 kHz, fig7 with a fake agent,
/// 10 s (CPU = the plant's user + sys over wall): 0 us: step-start lateness p50 80 us,
/// p99 110 us, 17% CPU; 200 us: p50 1 us, p99 12 us, 28% CPU; 400 us: no better on a
/// busy machine, 47% CPU.
const DEFAULT_SPIN_MAX_US: u64 = 200;

/// Bound on closing the zenoh session (close can hang under packet loss, zenoh #2675).
const CLOSE_TIMEOUT: Duration = Duration::from_secs(2);

#[derive(Debug, Parser)]
#[command(
    name = "sim-plant",
    version,
    about = "The simulated RehabExos plant process"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

// Parsed once at start-up: the size of the larger variant costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Subcommand)]
enum Command {
    /// Run a scenario's plant on Zenoh for the joint agents.
    Run(RunArgs),
}

#[derive(Debug, Args)]
struct RunArgs {
    /// Scenario (fig7, fig8, rig-clamped, rig-free, rig-pulse, arm-hold, arm-wall).
    #[arg(long)]
    scenario: String,
    /// System configuration (TOML); default: the embedded config/rehabexos.toml.
    #[arg(long, value_name = "PATH")]
    config: Option<PathBuf>,
    /// Seed of the plant's sensor noise.
    #[arg(long, default_value_t = ScenarioOptions::default().seed)]
    seed: u64,
    /// Noise of the rig's handle force sensor as a joint torque, Nm rms (ASSUMED; the
    /// rig scenarios publish its reading on <prefix>/<joint>/interaction).
    #[arg(long, default_value_t = sim_plant::HANDLE_SENSOR_NOISE_NM, allow_hyphen_values = true)]
    handle_sensor_noise_nm: f64,
    /// Plant period, seconds.
    #[arg(long = "period", value_name = "S", default_value_t = 1e-3)]
    period_s: f64,
    #[arg(long, default_value_t = Pacing::Lockstep, value_parser = zenoh_driver::flags::pacing_parser())]
    timing: Pacing,
    /// Plant time to simulate, seconds; default: the scenario's.
    #[arg(long = "duration", value_name = "S")]
    duration_s: Option<f64>,
    /// Stop after this many steps (whichever of this and --duration comes first).
    #[arg(long, value_name = "N")]
    max_ticks: Option<u64>,
    /// Lockstep: how long to wait for every joint's command before stepping anyway.
    #[arg(
        long = "lockstep-timeout-ms",
        value_name = "MS",
        default_value_t = 1000
    )]
    lockstep_timeout_ms: u64,
    /// How long to wait for every joint's agent liveliness token (and, with
    /// --supervisor-every, the supervisor's) before tick 0.
    #[arg(
        long = "wait-for-agents-ms",
        value_name = "MS",
        default_value_t = 10_000
    )]
    wait_for_agents_ms: u64,
    /// Lockstep: put the supervisor's outer loop in the gate. The plant steps past a tick
    /// n with n % N == 0 only after the supervisor's SupervisorTick { tick: n } on
    /// <prefix>/supervisor/tick (or at --lockstep-timeout-ms, counting a supervisor
    /// miss), so it never runs ahead of the supervisor; use the agents' --state-every.
    /// The plant waits for the token <prefix>/alive/supervisor at start (the supervisor
    /// declares it once it subscribes to the states) and stops waiting for the ticks
    /// while that token is gone. 0: no supervisor in the gate. Real time: accepted and
    /// ignored.
    #[arg(long, value_name = "N", default_value_t = 0)]
    supervisor_every: u64,
    /// Publish ground truth every N ticks (0: never).
    #[arg(long, value_name = "N", default_value_t = 1)]
    truth_every: u64,
    /// JSON status rate on <prefix>/plant/status (0: off).
    #[arg(long = "status-hz", value_name = "HZ", default_value_t = 10.0)]
    status_hz: f64,
    /// Write the per-tick, per-joint trace here (CSV; header documented in sim_plant::trace).
    #[arg(long, value_name = "PATH")]
    trace_csv: Option<PathBuf>,
    /// Real time: the most the loop spins before a deadline, microseconds (it sleeps
    /// until then; the margin adapts to the sleep overshoot seen, up to this). 0: never
    /// spin (least CPU, wake-up jitter of the machine on every step).
    #[arg(long = "spin-max-us", value_name = "US", default_value_t = DEFAULT_SPIN_MAX_US)]
    spin_max_us: u64,
    /// Print one line of JSON with the run's figures on stdout at exit.
    #[arg(long)]
    summary: bool,
    #[command(flatten)]
    realtime: zenoh_driver::realtime::RealtimeArgs,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Run(args) => run(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("sim-plant: error: {error:#}");
            ExitCode::FAILURE
        }
    }
}

/// The process's clock: nanoseconds since start on the monotonic clock. Every timestamp
/// the plant sends is on it, and agents echo it back, so latency needs no clock sync.
#[derive(Debug, Clone, Copy)]
struct Clock {
    epoch: Instant,
}

impl Clock {
    fn ns_at(&self, instant: Instant) -> u64 {
        u64::try_from(instant.saturating_duration_since(self.epoch).as_nanos()).unwrap_or(u64::MAX)
    }

    fn now_ns(&self) -> u64 {
        self.ns_at(Instant::now())
    }
}

/// What the receive callbacks hand to the loop, through one channel so that one wait
/// covers both.
#[derive(Debug)]
enum Incoming {
    Command {
        received_ns: u64,
        /// The joint named by the key it arrived on.
        key_joint: Option<JointId>,
        command: Result<MotorCommand, protocol::WireError>,
    },
    SupervisorTick(Result<SupervisorTick, protocol::WireError>),
}

/// The wall clock in microseconds since the Unix epoch (0 if the clock is before it):
/// where this run's sensor sequence numbers start.
fn sequence_base() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_micros()).unwrap_or(0))
}

/// Which agents (and whether the supervisor) hold a liveliness token, updated by zenoh's
/// liveliness callback.
#[derive(Debug)]
struct AliveSet {
    by_joint: Vec<AtomicBool>,
    supervisor: AtomicBool,
}

impl AliveSet {
    fn new() -> Self {
        Self {
            by_joint: (0..JointId::MAX).map(|_| AtomicBool::new(false)).collect(),
            supervisor: AtomicBool::new(false),
        }
    }

    fn set_supervisor(&self, alive: bool) {
        self.supervisor.store(alive, Ordering::Relaxed);
    }

    fn is_supervisor_alive(&self) -> bool {
        self.supervisor.load(Ordering::Relaxed)
    }

    fn set(&self, joint: JointId, alive: bool) {
        if let Some(flag) = self.by_joint.get(joint.index()) {
            flag.store(alive, Ordering::Relaxed);
        }
    }

    fn is_alive(&self, joint: JointId) -> bool {
        self.by_joint
            .get(joint.index())
            .is_some_and(|flag| flag.load(Ordering::Relaxed))
    }
}

fn run(args: &RunArgs) -> Result<()> {
    let config = SystemConfig::load(args.config.as_deref()).context("loading the configuration")?;
    let options = ScenarioOptions {
        seed: args.seed,
        ..ScenarioOptions::default()
    };
    let scenario = Scenario::build(&args.scenario, &config, &options)
        .with_context(|| format!("building scenario {:?}", args.scenario))?;
    let duration_s = args.duration_s.unwrap_or(scenario.duration_s);
    let (ticks_planned, limit) = planned_ticks(duration_s, args.period_s, args.max_ticks)?;
    if !(args.status_hz.is_finite() && args.status_hz >= 0.0) {
        bail!("--status-hz {}: must be finite and >= 0", args.status_hz);
    }
    let joints = scenario
        .joints
        .iter()
        .map(|name| {
            name.parse::<JointId>()
                .with_context(|| format!("scenario joint name {name:?}"))
        })
        .collect::<Result<Vec<_>>>()?;
    let keys = args.zenoh.keys().context("--prefix")?;
    let trace = match &args.trace_csv {
        Some(path) => {
            let file = File::create(path)
                .with_context(|| format!("creating the trace {}", path.display()))?;
            Some(
                TraceWriter::new(BufWriter::with_capacity(1 << 16, file))
                    .with_context(|| format!("writing the trace {}", path.display()))?,
            )
        }
        None => None,
    };

    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = Arc::clone(&stop);
        ctrlc::set_handler(move || {
            // A second signal while stopping means the clean stop is stuck: leave now.
            if stop.swap(true, Ordering::SeqCst) {
                std::process::exit(130);
            }
        })
        .context("installing the SIGINT/SIGTERM handler")?;
    }

    args.realtime
        .apply_for("sim-plant")
        .context("--rt-priority")?;
    let session = args
        .zenoh
        .open(Role::Hub)
        .context("opening the zenoh session (is another plant already listening there?)")?;
    let clock = Clock {
        epoch: Instant::now(),
    };
    let outcome = Runner::new(
        args,
        &session,
        keys,
        clock,
        scenario,
        joints,
        ticks_planned,
        trace,
        Arc::clone(&stop),
    )
    .and_then(|mut runner| {
        let stopped = runner.run(limit)?;
        runner.finish(stopped)
    });
    close_session(session);
    let summary = outcome?;
    if args.summary {
        let line = serde_json::to_string(&summary).context("serialising the summary")?;
        let mut stdout = std::io::stdout().lock();
        writeln!(stdout, "{line}").context("writing the summary")?;
        stdout.flush().context("writing the summary")?;
    }
    Ok(())
}

/// Closes the session with a bound: close runs on a thread that we stop waiting for after
/// [`CLOSE_TIMEOUT`], in case it hangs (zenoh #2675; zenoh's own close timeout, 10 s, is
/// only settable with its unstable features). Returning from `main` then ends the process.
fn close_session(session: zenoh::Session) {
    let (done_tx, done_rx) = mpsc::sync_channel(1);
    let spawned = std::thread::Builder::new()
        .name(String::from("zenoh-close"))
        .spawn(move || {
            let result = session.close().wait();
            // The receiver may have given up already; nothing to do then.
            let _ = done_tx.send(result.map_err(|e| e.to_string()));
        });
    match spawned {
        Ok(_) => match done_rx.recv_timeout(CLOSE_TIMEOUT) {
            Ok(Ok(())) => {}
            Ok(Err(e)) => eprintln!("sim-plant: warning: closing the zenoh session: {e}"),
            Err(_) => eprintln!("sim-plant: warning: the zenoh session did not close in time"),
        },
        Err(e) => eprintln!("sim-plant: warning: cannot start the close thread: {e}"),
    }
}

/// Everything the loop owns.
struct Runner<'a> {
    args: &'a RunArgs,
    keys: Keys,
    clock: Clock,
    scenario: Scenario,
    joints: Vec<JointId>,
    actuated: Vec<usize>,
    ticks_planned: u64,
    gate: TickGate,
    supervisor: SupervisorGate,
    warned_supervisor_miss: bool,
    warned_malformed_tick: bool,
    latency: LatencyHistogram,
    lateness: LatencyHistogram,
    overruns: u64,
    input: InputCounters,
    warned_undecodable: bool,
    commands: Receiver<Incoming>,
    queue_overflow: Arc<AtomicU64>,
    alive: Arc<AliveSet>,
    stop: Arc<AtomicBool>,
    sensor_publishers: Vec<Publisher<'static>>,
    /// Per joint, the handle sensor and its publisher, if the scenario has one.
    handle_sensors: Vec<(HandleSensor, Publisher<'static>)>,
    interaction_seq: Vec<u64>,
    truth_publishers: Vec<Publisher<'static>>,
    status_publisher: Publisher<'static>,
    sensor_seq: Vec<u64>,
    truth_seq: Vec<u64>,
    encoder: Encoder,
    trace: Option<TraceWriter<BufWriter<File>>>,
    /// The sample of the tick being stepped, kept for the trace row.
    before: PlantSample,
    info: Arc<Mutex<String>>,
    state: RunState,
    run_start: Option<Instant>,
    next_refresh: Instant,
    refresh_every: Duration,
    // Held so that zenoh keeps them declared for the whole run.
    _token: zenoh::liveliness::LivelinessToken,
    _command_subscriber: zenoh::pubsub::Subscriber<()>,
    _tick_subscriber: Option<zenoh::pubsub::Subscriber<()>>,
    _alive_subscriber: zenoh::pubsub::Subscriber<()>,
    _info_queryable: zenoh::query::Queryable<()>,
}

impl<'a> Runner<'a> {
    #[allow(clippy::too_many_arguments)] // one call site; a struct would only rename them
    fn new(
        args: &'a RunArgs,
        session: &zenoh::Session,
        keys: Keys,
        clock: Clock,
        scenario: Scenario,
        joints: Vec<JointId>,
        ticks_planned: u64,
        trace: Option<TraceWriter<BufWriter<File>>>,
        stop: Arc<AtomicBool>,
    ) -> Result<Self> {
        let pacing = args.timing;
        let mode = args.timing;
        let zenoh_err = |what: String| move |e: zenoh::Error| anyhow!("{what}: {e}");

        let mut sensor_publishers = Vec::with_capacity(joints.len());
        let mut truth_publishers = Vec::with_capacity(joints.len());
        for &joint in &joints {
            let key = keys.sensor(joint);
            sensor_publishers.push(
                declare_publisher(
                    session,
                    key.clone(),
                    publisher_qos(Traffic::Control, pacing),
                    wire_encoding(),
                )
                .map_err(zenoh_err(format!("declaring the publisher {key}")))?,
            );
            let key = keys.plant_truth(joint);
            truth_publishers.push(
                declare_publisher(
                    session,
                    key.clone(),
                    publisher_qos(Traffic::Truth, pacing),
                    wire_encoding(),
                )
                .map_err(zenoh_err(format!("declaring the publisher {key}")))?,
            );
        }
        // The rig's handle sensor, one per joint, each with its own noise stream (the rig
        // has one joint, whose stream is the in-process runs' one).
        let mut handle_sensors = Vec::new();
        if scenario.handle_sensor {
            for (i, &joint) in joints.iter().enumerate() {
                let key = keys.interaction(joint);
                let sensor = HandleSensor::new(
                    args.handle_sensor_noise_nm,
                    args.seed.wrapping_add(i as u64),
                )
                .context("--handle-sensor-noise-nm")?;
                let publisher = declare_publisher(
                    session,
                    key.clone(),
                    publisher_qos(Traffic::Control, pacing),
                    wire_encoding(),
                )
                .map_err(zenoh_err(format!("declaring the publisher {key}")))?;
                handle_sensors.push((sensor, publisher));
            }
        }
        let status_key = keys.plant_status();
        let status_publisher = declare_publisher(
            session,
            status_key.clone(),
            publisher_qos(Traffic::Telemetry, pacing),
            json_encoding(),
        )
        .map_err(zenoh_err(format!("declaring the publisher {status_key}")))?;

        let (tx, commands) = mpsc::sync_channel(COMMAND_QUEUE_LEN);
        let queue_overflow = Arc::new(AtomicU64::new(0));
        let command_key = keys.every_joint(JointLeaf::Command);
        // The supervisor joins the gate in lockstep only; real time never waits.
        let supervisor_every = match mode {
            Pacing::Lockstep => args.supervisor_every,
            Pacing::RealTime => 0,
        };
        if mode == Pacing::RealTime && args.supervisor_every > 0 {
            eprintln!("sim-plant: --supervisor-every is ignored in real time");
        }
        let tick_subscriber = if supervisor_every > 0 {
            let tick_key = keys.supervisor_tick();
            let tx = tx.clone();
            let overflow = Arc::clone(&queue_overflow);
            Some(
                session
                    .declare_subscriber(tick_key.clone())
                    .callback(move |sample: Sample| {
                        let ack = protocol::decode::<SupervisorTick>(&sample.payload().to_bytes());
                        if tx.try_send(Incoming::SupervisorTick(ack)).is_err() {
                            overflow.fetch_add(1, Ordering::Relaxed);
                        }
                    })
                    .wait()
                    .map_err(zenoh_err(format!("subscribing {tick_key}")))?,
            )
        } else {
            None
        };
        let command_subscriber = session
            .declare_subscriber(command_key.clone())
            .callback(command_callback(
                keys.clone(),
                clock,
                tx,
                Arc::clone(&queue_overflow),
            ))
            .wait()
            .map_err(zenoh_err(format!("subscribing {command_key}")))?;

        let alive = Arc::new(AliveSet::new());
        let alive_key = keys.alive_all();
        let alive_subscriber = {
            let alive = Arc::clone(&alive);
            let keys = keys.clone();
            session
                .liveliness()
                .declare_subscriber(alive_key.clone())
                // Tokens declared before this subscriber are reported too.
                .history(true)
                .callback(move |sample: Sample| {
                    let key = sample.key_expr().as_str();
                    let present = sample.kind() == SampleKind::Put;
                    if let Some(joint) = keys.joint_of(key) {
                        alive.set(joint, present);
                    } else if keys.parse_alive(key) == Some(SUPERVISOR_PROCESS) {
                        alive.set_supervisor(present);
                    }
                })
                .wait()
                .map_err(zenoh_err(format!("subscribing to liveliness {alive_key}")))?
        };

        let info = Arc::new(Mutex::new(String::from("{}")));
        let info_key = keys.plant_info();
        let info_queryable = {
            let info = Arc::clone(&info);
            let reply_key = info_key.clone();
            session
                .declare_queryable(info_key.clone())
                .callback(move |query| {
                    let json = info.lock().map(|s| s.clone()).unwrap_or_default();
                    // Reply on the concrete key, not on the query's wildcard (replies on
                    // the wildcard would collapse with other queryables' into one), with
                    // JSON encoding so the REST plugin shows text.
                    if let Err(e) = query
                        .reply(reply_key.as_str(), json)
                        .encoding(json_encoding())
                        .wait()
                    {
                        eprintln!("sim-plant: warning: answering {reply_key}: {e}");
                    }
                })
                .wait()
                .map_err(zenoh_err(format!("declaring the queryable {info_key}")))?
        };
        let alive_plant = keys.alive_plant();
        let token = session
            .liveliness()
            .declare_token(alive_plant.clone())
            .wait()
            .map_err(zenoh_err(format!(
                "declaring the liveliness token {alive_plant}"
            )))?;

        let refresh_every = if args.status_hz > 0.0 {
            Duration::from_secs_f64(1.0 / args.status_hz)
        } else {
            INFO_REFRESH
        };
        let actuated = scenario.plant.actuated_joints().to_vec();
        let n = joints.len();
        let mut runner = Self {
            args,
            keys,
            clock,
            gate: TickGate::new(mode, &joints),
            supervisor: SupervisorGate::new(supervisor_every),
            warned_supervisor_miss: false,
            warned_malformed_tick: false,
            before: scenario.plant.sample().clone(),
            scenario,
            joints,
            actuated,
            ticks_planned,
            latency: LatencyHistogram::new(),
            lateness: LatencyHistogram::new(),
            overruns: 0,
            input: InputCounters::default(),
            warned_undecodable: false,
            commands,
            queue_overflow,
            alive,
            stop,
            sensor_publishers,
            handle_sensors,
            interaction_seq: vec![0; n],
            truth_publishers,
            status_publisher,
            // Sensor sequence numbers from the wall clock (microseconds), so a restarted
            // plant's samples come after its predecessor's: the agents reject a number
            // that is not newer as a replay, and would never step again on a plant that
            // counted from 0. Ticks still start at 0.
            sensor_seq: vec![sequence_base(); n],
            truth_seq: vec![0; n],
            encoder: Encoder::new(),
            trace,
            info,
            state: RunState::WaitingForAgents,
            run_start: None,
            next_refresh: Instant::now(),
            refresh_every,
            _token: token,
            _command_subscriber: command_subscriber,
            _tick_subscriber: tick_subscriber,
            _alive_subscriber: alive_subscriber,
            _info_queryable: info_queryable,
        };
        runner.refresh(Instant::now())?;
        Ok(runner)
    }

    fn stopping(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }

    /// Runs to the end; returns why it stopped.
    fn run(&mut self, limit: StopReason) -> Result<StopReason> {
        if !self.wait_for_agents()? {
            return Ok(StopReason::Signal);
        }
        self.state = RunState::Running;
        let supervised = if self.supervisor.is_enabled() {
            format!(
                ", waiting for the supervisor every {} ticks",
                self.supervisor.every_ticks()
            )
        } else {
            String::new()
        };
        eprintln!(
            "sim-plant: {} in {} mode: {} ticks of {} s for {}{supervised}",
            self.scenario.name,
            self.gate.mode().as_str(),
            self.ticks_planned,
            self.args.period_s,
            self.joint_names(),
        );
        let completed = match self.gate.mode() {
            Pacing::Lockstep => self.run_lockstep()?,
            Pacing::RealTime => self.run_real_time()?,
        };
        Ok(if completed { limit } else { StopReason::Signal })
    }

    fn joint_names(&self) -> String {
        let names: Vec<String> = self.joints.iter().map(JointId::to_string).collect();
        names.join(", ")
    }

    /// Waits until every joint's agent holds its token and something subscribes to the
    /// joint's sensor key; `false` on a signal. The second condition matters because an
    /// agent may declare its token before its subscriber: a tick-0 sample sent in between
    /// would be lost, and lockstep would start with a miss.
    fn wait_for_agents(&mut self) -> Result<bool> {
        let deadline = Instant::now() + Duration::from_millis(self.args.wait_for_agents_ms);
        loop {
            let mut no_token = Vec::new();
            let mut no_subscriber = Vec::new();
            for (i, &joint) in self.joints.iter().enumerate() {
                if !self.alive.is_alive(joint) {
                    no_token.push(joint);
                } else if !self.sensor_publishers[i]
                    .matching_status()
                    .wait()
                    .map_err(|e| anyhow!("matching status of {}: {e}", self.keys.sensor(joint)))?
                    .matching()
                {
                    no_subscriber.push(joint);
                }
            }
            self.poll_supervisor_liveness();
            let no_supervisor = self.supervisor.is_enabled() && !self.supervisor.is_alive();
            if no_token.is_empty() && no_subscriber.is_empty() && !no_supervisor {
                return Ok(true);
            }
            if self.stopping() {
                return Ok(false);
            }
            let now = Instant::now();
            if now >= deadline {
                let mut problems = Vec::new();
                if !no_token.is_empty() {
                    let names: Vec<String> = no_token.iter().map(JointId::to_string).collect();
                    let tokens: Vec<String> =
                        no_token.iter().map(|&j| self.keys.alive_agent(j)).collect();
                    problems.push(format!(
                        "no agent for joint(s) {} (liveliness token(s) {} not seen; start \
                         `joint-agent run --joint {}` against this plant's endpoint)",
                        names.join(", "),
                        tokens.join(", "),
                        names.join("`, `joint-agent run --joint "),
                    ));
                }
                if !no_subscriber.is_empty() {
                    let keys: Vec<String> =
                        no_subscriber.iter().map(|&j| self.keys.sensor(j)).collect();
                    problems.push(format!(
                        "agent token present but nothing subscribes to {}",
                        keys.join(", ")
                    ));
                }
                if no_supervisor {
                    problems.push(format!(
                        "no supervisor (liveliness token {} not seen; start the supervisor \
                         against this plant's endpoint, or run without --supervisor-every)",
                        self.keys.alive_supervisor()
                    ));
                }
                bail!(
                    "after waiting {} ms for the agents{}: {}",
                    self.args.wait_for_agents_ms,
                    if self.supervisor.is_enabled() {
                        " and the supervisor"
                    } else {
                        ""
                    },
                    problems.join("; ")
                );
            }
            // Commands before tick 0 answer nothing; drain them so they are counted.
            match self.commands.recv_timeout(WAIT_SLICE.min(deadline - now)) {
                Ok(incoming) => self.handle(incoming),
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => bail!("the command subscriber closed"),
            }
            self.maybe_refresh(Instant::now())?;
        }
    }

    /// Lockstep: `true` when every planned tick was stepped, `false` on a signal.
    fn run_lockstep(&mut self) -> Result<bool> {
        let timeout = Duration::from_millis(self.args.lockstep_timeout_ms);
        self.run_start = Some(Instant::now());
        for tick in 0..self.ticks_planned {
            if self.stopping() {
                return Ok(false);
            }
            self.publish_samples(Instant::now())?;
            self.gate.open(tick);
            self.supervisor.open(tick);
            let deadline = Instant::now() + timeout;
            loop {
                if self.stopping() {
                    return Ok(false);
                }
                // An agent (or a supervisor) whose token is gone will not answer: do not
                // wait the timeout for it every tick (its misses are still counted).
                self.poll_supervisor_liveness();
                let commands_in =
                    self.gate.is_complete() || self.gate.missing().all(|j| !self.alive.is_alive(j));
                if commands_in && !self.supervisor.is_waiting() {
                    break;
                }
                let now = Instant::now();
                if now >= deadline {
                    if self.supervisor.is_waiting() && !self.warned_supervisor_miss {
                        self.warned_supervisor_miss = true;
                        eprintln!(
                            "sim-plant: warning: no SupervisorTick for tick {tick} within \
                             {} ms: stepped without it (a supervisor miss; further ones are \
                             counted silently)",
                            self.args.lockstep_timeout_ms
                        );
                    }
                    break;
                }
                match self.commands.recv_timeout(WAIT_SLICE.min(deadline - now)) {
                    Ok(incoming) => self.handle(incoming),
                    Err(RecvTimeoutError::Timeout) => {}
                    Err(RecvTimeoutError::Disconnected) => bail!("the command subscriber closed"),
                }
                self.maybe_refresh(Instant::now())?;
            }
            self.step()?;
            self.maybe_refresh(Instant::now())?;
        }
        Ok(true)
    }

    /// Real time: `true` when every planned tick was stepped, `false` on a signal.
    fn run_real_time(&mut self) -> Result<bool> {
        let start = Instant::now();
        self.run_start = Some(start);
        let max_ns = self.args.spin_max_us.saturating_mul(1_000);
        let mut spin = SpinMargin::with_max_ns(max_ns);
        let period = Duration::from_secs_f64(self.args.period_s);
        if self.ticks_planned == 0 {
            return Ok(true);
        }
        self.publish_samples(start)?;
        self.gate.open(0);
        for tick in 1..=self.ticks_planned {
            if self.stopping() {
                return Ok(false);
            }
            // From the start, not from the previous deadline, so errors do not accumulate.
            let deadline = start + Duration::from_secs_f64(tick as f64 * self.args.period_s);
            self.wait_until(deadline, &mut spin)?;
            let now = Instant::now();
            let late = now.saturating_duration_since(deadline);
            self.lateness
                .record_ns(u64::try_from(late.as_nanos()).unwrap_or(u64::MAX));
            if late > period {
                self.overruns += 1;
            }
            self.drain()?;
            self.step()?;
            if tick < self.ticks_planned {
                self.publish_samples(Instant::now())?;
                self.gate.open(tick);
            }
            self.maybe_refresh(Instant::now())?;
        }
        Ok(true)
    }

    /// Sleeps (while taking in commands) until `margin` before `deadline`, then spins.
    fn wait_until(&mut self, deadline: Instant, spin: &mut SpinMargin) -> Result<()> {
        loop {
            let now = Instant::now();
            if now >= deadline {
                return Ok(());
            }
            let remaining = deadline - now;
            let margin = Duration::from_nanos(spin.margin_ns());
            if remaining > margin {
                let wake = now + (remaining - margin);
                match self.commands.recv_timeout(remaining - margin) {
                    Ok(incoming) => self.handle(incoming),
                    Err(RecvTimeoutError::Timeout) => {
                        let overshoot = Instant::now().saturating_duration_since(wake);
                        spin.record_overshoot_ns(
                            u64::try_from(overshoot.as_nanos()).unwrap_or(u64::MAX),
                        );
                    }
                    Err(RecvTimeoutError::Disconnected) => bail!("the command subscriber closed"),
                }
            } else {
                while Instant::now() < deadline {
                    match self.commands.try_recv() {
                        Ok(incoming) => self.handle(incoming),
                        Err(TryRecvError::Empty) => std::hint::spin_loop(),
                        Err(TryRecvError::Disconnected) => {
                            bail!("the command subscriber closed")
                        }
                    }
                }
                return Ok(());
            }
        }
    }

    /// Takes in every command already queued.
    fn drain(&mut self) -> Result<()> {
        loop {
            match self.commands.try_recv() {
                Ok(incoming) => self.handle(incoming),
                Err(TryRecvError::Empty) => return Ok(()),
                Err(TryRecvError::Disconnected) => bail!("the command subscriber closed"),
            }
        }
    }

    /// Brings the supervisor gate's view of the supervisor's token up to date, and says
    /// so once when it is first lost (and when it returns).
    fn poll_supervisor_liveness(&mut self) {
        if !self.supervisor.is_enabled() {
            return;
        }
        let tick = self.scenario.plant.sample().step_index;
        match self.supervisor.set_alive(self.alive.is_supervisor_alive()) {
            Some(Liveness::Lost { first: true })
                if !self.supervisor.awaits_more_before(self.ticks_planned) =>
            {
                // A supervisor run to the plant's last gated tick (`--until-tick`) leaves.
                eprintln!(
                    "sim-plant: the supervisor's liveliness token is gone at tick {tick}, \
                     after the run's last tick it gates"
                );
            }
            Some(Liveness::Lost { first: true }) => eprintln!(
                "sim-plant: warning: the supervisor's liveliness token {} is gone at tick \
                 {tick}: no longer waiting for its ticks while it is (they count as \
                 supervisor misses)",
                self.keys.alive_supervisor()
            ),
            Some(Liveness::Returned) => eprintln!(
                "sim-plant: the supervisor's liveliness token is back at tick {tick}: \
                 waiting for its ticks again"
            ),
            Some(Liveness::Appeared | Liveness::Lost { first: false }) | None => {}
        }
    }

    fn handle(&mut self, incoming: Incoming) {
        let (received_ns, key_joint, command) = match incoming {
            Incoming::Command {
                received_ns,
                key_joint,
                command,
            } => (received_ns, key_joint, command),
            Incoming::SupervisorTick(Ok(ack)) => {
                // Late, duplicate and ahead answers are counted by the gate.
                self.supervisor.offer(&ack);
                return;
            }
            Incoming::SupervisorTick(Err(error)) => {
                self.supervisor.count_malformed();
                if !self.warned_malformed_tick {
                    self.warned_malformed_tick = true;
                    eprintln!(
                        "sim-plant: warning: undecodable SupervisorTick on {} (counted; \
                         further ones silently): {error}",
                        self.keys.supervisor_tick()
                    );
                }
                return;
            }
        };
        let command = match command {
            Ok(command) => command,
            Err(error) => {
                self.input.undecodable += 1;
                if !self.warned_undecodable {
                    self.warned_undecodable = true;
                    eprintln!(
                        "sim-plant: warning: undecodable motor command (counted; further ones silently): {error}"
                    );
                }
                return;
            }
        };
        if key_joint != Some(command.joint) {
            self.input.key_mismatch += 1;
            return;
        }
        let verdict = self.gate.offer(&command);
        // Only our own samples' timestamps are on our clock.
        if verdict.answers_our_sample() && command.sensor_timestamp_ns <= received_ns {
            self.latency
                .record_ns(received_ns - command.sensor_timestamp_ns);
        }
    }

    /// Publishes every joint's sensor sample of the current state (and its truth).
    fn publish_samples(&mut self, at: Instant) -> Result<()> {
        let timestamp_ns = self.clock.ns_at(at);
        let sample = self.scenario.plant.sample();
        let tick = sample.step_index;
        let with_truth = self.args.truth_every > 0 && tick.is_multiple_of(self.args.truth_every);
        // The handle sensor's reading first: the agent steps on the sensor sample and
        // must already have this tick's.
        for (i, (sensor, publisher)) in self.handle_sensors.iter_mut().enumerate() {
            let (Some(&joint), Some(truth)) = (
                self.joints.get(i),
                self.actuated
                    .get(i)
                    .and_then(|&chain| sample.truth.get(chain)),
            ) else {
                continue;
            };
            let message = protocol::InteractionSample {
                joint,
                seq: self.interaction_seq[i],
                timestamp_ns,
                tick,
                tau_l_nm: sensor.measure(truth.tau_l_nm),
            };
            let bytes = self
                .encoder
                .encode(&message)
                .with_context(|| format!("encoding {joint}'s handle sensor at tick {tick}"))?;
            publisher
                .put(bytes)
                .wait()
                .map_err(|e| anyhow!("publishing {joint}'s handle sensor: {e}"))?;
            self.interaction_seq[i] += 1;
        }
        for (i, &joint) in self.joints.iter().enumerate() {
            let Some(sensor) = sample.sensors.get(i) else {
                continue;
            };
            let stamp = Stamp {
                joint,
                seq: self.sensor_seq[i],
                timestamp_ns,
                tick,
            };
            let bytes = self
                .encoder
                .encode(&sensor_message(stamp, sensor))
                .with_context(|| format!("encoding {joint}'s sensor sample at tick {tick}"))?;
            self.sensor_publishers[i]
                .put(bytes)
                .wait()
                .map_err(|e| anyhow!("publishing {joint}'s sensor sample: {e}"))?;
            self.sensor_seq[i] += 1;
        }
        if with_truth {
            for (i, &joint) in self.joints.iter().enumerate() {
                let Some(truth) = self
                    .actuated
                    .get(i)
                    .and_then(|&chain| sample.truth.get(chain))
                else {
                    continue;
                };
                let stamp = Stamp {
                    joint,
                    seq: self.truth_seq[i],
                    timestamp_ns,
                    tick,
                };
                let bytes = self
                    .encoder
                    .encode(&truth_message(stamp, truth))
                    .with_context(|| format!("encoding {joint}'s truth at tick {tick}"))?;
                self.truth_publishers[i]
                    .put(bytes)
                    .wait()
                    .map_err(|e| anyhow!("publishing {joint}'s truth: {e}"))?;
                self.truth_seq[i] += 1;
            }
        }
        Ok(())
    }

    /// Closes the open tick and steps the plant with the held torques.
    fn step(&mut self) -> Result<()> {
        if self.trace.is_some() {
            // clone_from reuses the buffers: no allocation per tick.
            self.before.clone_from(self.scenario.plant.sample());
        }
        self.supervisor.close();
        let held = self.gate.close();
        let after = self
            .scenario
            .plant
            .step(held, self.args.period_s)
            .context("stepping the plant")?;
        if let Some(trace) = &mut self.trace {
            for row in sim_plant::trace::rows(
                self.args.period_s,
                &self.joints,
                &self.actuated,
                &self.before,
                after,
            ) {
                trace.write_row(&row).context("writing the trace")?;
            }
        }
        Ok(())
    }

    fn status(&self) -> PlantStatus {
        let mut input = self.input;
        input.queue_overflow = self.queue_overflow.load(Ordering::Relaxed);
        PlantStatus::build(&StatusInputs {
            state: self.state,
            scenario: self.scenario.name,
            period_s: self.args.period_s,
            ticks_planned: self.ticks_planned,
            wall_s: self.run_start.map_or(0.0, |t| t.elapsed().as_secs_f64()),
            gate: &self.gate,
            sample: self.scenario.plant.sample(),
            actuated: &self.actuated,
            input,
            latency: &self.latency,
            lateness: Some(&self.lateness),
            overruns: self.overruns,
            supervisor: self.supervisor.report(),
        })
    }

    fn maybe_refresh(&mut self, now: Instant) -> Result<()> {
        if now >= self.next_refresh {
            self.refresh(now)?;
        }
        Ok(())
    }

    /// Publishes the status (unless `--status-hz 0`) and updates the info answer.
    fn refresh(&mut self, now: Instant) -> Result<()> {
        self.next_refresh = now + self.refresh_every;
        let status = self.status();
        if self.args.status_hz > 0.0 {
            let json = serde_json::to_string(&status).context("serialising the status")?;
            // Telemetry is best effort: a failed put is not worth stopping the plant.
            if let Err(e) = self.status_publisher.put(json).wait() {
                eprintln!("sim-plant: warning: publishing the status: {e}");
            }
        }
        let info = PlantInfo {
            scenario: self.scenario.name.to_owned(),
            description: self.scenario.description.to_owned(),
            joints: self.joints.iter().map(JointId::to_string).collect(),
            actuators: self.scenario.actuators.clone(),
            controller: self.scenario.controller.clone(),
            period_s: self.args.period_s,
            mode: self.gate.mode().as_str(),
            seed: self.args.seed,
            duration_s: self.ticks_planned as f64 * self.args.period_s,
            ticks_planned: self.ticks_planned,
            status,
        };
        let json = serde_json::to_string(&info).context("serialising the info")?;
        if let Ok(mut shared) = self.info.lock() {
            *shared = json;
        }
        Ok(())
    }

    /// The final status and the summary; flushes the trace.
    fn finish(mut self, stop: StopReason) -> Result<RunSummary> {
        self.state = RunState::Finished;
        self.refresh(Instant::now())?;
        let trace_rows = match self.trace.take() {
            Some(trace) => {
                let rows = trace.rows();
                trace.finish().context("flushing the trace")?;
                Some(rows)
            }
            None => None,
        };
        let status = self.status();
        eprintln!(
            "sim-plant: stopped ({stop:?}) after {} ticks, {:.3} s wall",
            status.tick, status.wall_s
        );
        Ok(RunSummary::from_status(
            status,
            self.args.seed,
            stop,
            trace_rows,
        ))
    }
}

/// The command subscriber's callback: decode and timestamp on zenoh's receive thread,
/// hand over without blocking it.
fn command_callback(
    keys: Keys,
    clock: Clock,
    tx: SyncSender<Incoming>,
    overflow: Arc<AtomicU64>,
) -> impl Fn(Sample) + Send + Sync + 'static {
    move |sample: Sample| {
        let received_ns = clock.now_ns();
        let key = sample.key_expr().as_str();
        // `<prefix>/*/command` also matches the supervisor's `<prefix>/supervisor/command`
        // (its e-stop and reset, for the agents): not a motor command, and not bad input.
        if key == keys.supervisor_command() {
            return;
        }
        let key_joint = keys.joint_of(key);
        let command = protocol::decode::<MotorCommand>(&sample.payload().to_bytes());
        let incoming = Incoming::Command {
            received_ns,
            key_joint,
            command,
        };
        if tx.try_send(incoming).is_err() {
            overflow.fetch_add(1, Ordering::Relaxed);
        }
    }
}
