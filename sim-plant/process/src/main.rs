//! `sim-plant run`: the simulated exoskeleton as a process on Zenoh, the hub the joint
//! agents connect to.
//!
//! A thin shell: the run's logic (waiting for the agents, lockstep and real-time stepping,
//! the samples, truth and status, the counters) is [`sim_plant::PlantNode`], a sans-IO
//! node; this file holds the CLI, builds the scenario, the trace file and the Zenoh
//! session, and runs the node on the Zenoh driver ([`zenoh_driver::runner`]). After each
//! input it writes the node's trace rows and console notices, and ends the run on the
//! node's error or on a sample or truth put zenoh refused.
//!
//! Keys (under `--prefix`, default `rehabexos`; [`sim_plant::node`] has the details):
//! publishes `<prefix>/<J>/sensor`, `<prefix>/plant/truth/<J>`, `<prefix>/<J>/interaction`
//! (rig scenarios) and `<prefix>/plant/status`; subscribes `<prefix>/*/command` and, with
//! `--supervisor-every`, `<prefix>/supervisor/tick`; watches `<prefix>/alive/*`; answers
//! `<prefix>/plant/info` and holds `<prefix>/alive/plant`.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use clap::{Args, Parser, Subcommand};
use protocol::node::{Node, PublicationId};
use protocol::{JointId, Pacing, SystemConfig};
use sim_plant::{PlantNode, PlantSettings, Scenario, ScenarioOptions, TraceWriter, planned_ticks};
use zenoh_driver::runner::{Delivery, HookError, RunOptions, RunReport, Spin, run_node_with};
use zenoh_driver::{Role, ZenohArgs};

/// Default of `--spin-max-us`. Measured on a 2-vCPU VM, 1 kHz, fig7 with a fake agent,
/// 10 s (CPU = the plant's user + sys over wall): 0 us: step-start lateness p50 80 us,
/// p99 110 us, 17% CPU; 200 us: p50 1 us, p99 12 us, 28% CPU; 400 us: no better on a
/// busy machine, 47% CPU.
const DEFAULT_SPIN_MAX_US: u64 = 200;

/// Messages the receive callbacks may queue ahead of the loop. Four joints at 1 kHz fill
/// it in a second: only a loop that has stopped reading gets there, and then the newest
/// are dropped and counted rather than blocking zenoh's receive thread.
const COMMAND_QUEUE_LEN: usize = 4096;

/// Bound on closing the zenoh session.
const CLOSE_TIMEOUT: Duration = Duration::from_secs(2);

type Trace = TraceWriter<BufWriter<File>>;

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

/// The wall clock in microseconds since the Unix epoch (0 if the clock is before it):
/// where this run's sensor sequence numbers start, so a restarted plant's samples come
/// after its predecessor's (the agents reject a number that is not newer as a replay).
fn sequence_base() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_micros()).unwrap_or(0))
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
    if args.timing == Pacing::RealTime && args.supervisor_every > 0 {
        eprintln!("sim-plant: --supervisor-every is ignored in real time");
    }
    let node = PlantNode::new(PlantSettings {
        keys,
        scenario,
        joints,
        pacing: args.timing,
        period_s: args.period_s,
        ticks_planned,
        limit,
        lockstep_timeout_ms: args.lockstep_timeout_ms,
        wait_for_agents_ms: args.wait_for_agents_ms,
        supervisor_every: args.supervisor_every,
        truth_every: args.truth_every,
        status_hz: args.status_hz,
        seed: args.seed,
        handle_sensor_noise_nm: args.handle_sensor_noise_nm,
        sequence_base: sequence_base(),
        wait_for_subscribers: true,
        trace: trace.is_some(),
    })?;
    let mut options = RunOptions::new(args.timing, stop);
    options.delivery = Delivery::Queued {
        depth: COMMAND_QUEUE_LEN,
    };
    options.spin = match args.spin_max_us {
        0 => Spin::Never,
        us => Spin::Adaptive {
            max: Duration::from_micros(us),
        },
    };
    let trace = Arc::new(Mutex::new(trace));
    let mut shell = Shell::new(&node, Arc::clone(&trace));
    let outcome = run_node_with(&session, node, &options, move |node, report| {
        shell.after_input(node, report)
    });
    zenoh_driver::session::close_within(session, CLOSE_TIMEOUT, "sim-plant");
    let (node, report) = outcome?;
    let trace_rows = match trace.lock().unwrap_or_else(PoisonError::into_inner).take() {
        Some(trace) => {
            let rows = trace.rows();
            trace.finish().context("flushing the trace")?;
            Some(rows)
        }
        None => None,
    };
    let summary = node.summary(report.ended_ns, trace_rows);
    eprintln!(
        "sim-plant: stopped ({:?}) after {} ticks, {:.3} s wall",
        summary.stop, summary.ticks, summary.wall_s
    );
    if args.summary {
        let line = serde_json::to_string(&summary).context("serialising the summary")?;
        let mut stdout = std::io::stdout().lock();
        writeln!(stdout, "{line}").context("writing the summary")?;
        stdout.flush().context("writing the summary")?;
    }
    Ok(())
}

/// What the process does after each of the node's inputs (module documentation).
struct Shell {
    trace: Arc<Mutex<Option<Trace>>>,
    /// Every publication's key, for errors.
    keys: Vec<String>,
    status: PublicationId,
    status_failures_seen: u64,
}

impl Shell {
    fn new(node: &PlantNode, trace: Arc<Mutex<Option<Trace>>>) -> Self {
        Self {
            trace,
            keys: node
                .declarations()
                .publications
                .into_iter()
                .map(|p| p.key)
                .collect(),
            status: node.publications().status,
            status_failures_seen: 0,
        }
    }

    fn after_input(&mut self, node: &mut PlantNode, report: &RunReport) -> Result<(), HookError> {
        node.set_queue_overflow(report.counters.queue_full);
        if let Some(error) = node.take_error() {
            return Err(Box::new(error));
        }
        for (index, &failed) in report.failed_puts.iter().enumerate() {
            let key = self.keys.get(index).map_or("?", String::as_str);
            if PublicationId(index) == self.status {
                // A status a monitor misses is only worth a warning.
                if failed > self.status_failures_seen {
                    self.status_failures_seen = failed;
                    eprintln!("sim-plant: warning: zenoh refused the status put on {key}");
                }
            } else if failed > 0 {
                return Err(anyhow!("zenoh refused a put on {key}").into());
            }
        }
        for notice in node.drain_notices() {
            let level = if notice.is_warning() { "warning: " } else { "" };
            eprintln!("sim-plant: {level}{notice}");
        }
        let mut trace = self.trace.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some(trace) = trace.as_mut()
            && let Some(rows) = node.take_trace_rows()
        {
            for row in rows {
                trace
                    .write_row(&row)
                    .map_err(|e| anyhow!("writing the trace: {e}"))?;
            }
        }
        Ok(())
    }
}
