//! The flags of `sim-plant run` ([`RunArgs`]): the scenario and its configuration, the
//! pacing and its timeouts, the publication rates, the trace, the real-time scheduling
//! and the Zenoh session. `main.rs` holds the command line's top level around them.

use std::path::PathBuf;

use clap::Args;
use protocol::Pacing;
use sim_plant::ScenarioOptions;
use zenoh_driver::ZenohArgs;

/// Default of `--spin-max-us`. Measured on a 2-vCPU VM, 1 kHz, fig7 with a fake agent,
/// 10 s (CPU = the plant's user + sys over wall): 0 us: step-start lateness p50 80 us,
/// p99 110 us, 17% CPU; 200 us: p50 1 us, p99 12 us, 28% CPU; 400 us: no better on a
/// busy machine, 47% CPU.
const DEFAULT_SPIN_MAX_US: u64 = 200;

/// `--command-delivery`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum CommandDelivery {
    Auto,
    Queued,
    InCallback,
}

/// The flags of `sim-plant run`.
#[derive(Debug, Args)]
pub(crate) struct RunArgs {
    /// Scenario (fig7, fig8, rig-clamped, rig-free, rig-pulse, arm-hold, arm-sweep, arm-wall,
    /// arm-force, bench).
    #[arg(long)]
    pub(crate) scenario: String,
    /// System configuration (TOML); default: the embedded config/rehabexos.toml.
    #[arg(long, value_name = "PATH")]
    pub(crate) config: Option<PathBuf>,
    /// Seed of the plant's sensor noise.
    #[arg(long, default_value_t = ScenarioOptions::default().seed)]
    pub(crate) seed: u64,
    /// Noise of the rig's handle force sensor as a joint torque, Nm rms (ASSUMED; the
    /// rig scenarios publish its reading on <prefix>/<joint>/interaction).
    #[arg(long, default_value_t = sim_plant::HANDLE_SENSOR_NOISE_NM, allow_hyphen_values = true)]
    pub(crate) handle_sensor_noise_nm: f64,
    /// Plant period, seconds.
    #[arg(long = "period", value_name = "S", default_value_t = 1e-3)]
    pub(crate) period_s: f64,
    #[arg(long, default_value_t = Pacing::Lockstep, value_parser = zenoh_driver::flags::pacing_parser())]
    pub(crate) timing: Pacing,
    /// Plant time to simulate, seconds; default: the scenario's.
    #[arg(long = "duration", value_name = "S")]
    pub(crate) duration_s: Option<f64>,
    /// Stop after this many steps (whichever of this and --duration comes first).
    #[arg(long, value_name = "N")]
    pub(crate) max_ticks: Option<u64>,
    /// Lockstep: how long to wait for every joint's command before stepping anyway.
    #[arg(
        long = "lockstep-timeout-ms",
        value_name = "MS",
        default_value_t = 1000
    )]
    pub(crate) lockstep_timeout_ms: u64,
    /// The drive's watchdog, as a servo drive's command timeout: a joint with no fresh
    /// motor command for N periods (by ticks, in both pacings) gets zero torque until its
    /// commands come back, and the plant reports it.
    #[arg(
        long = "drive-watchdog-periods",
        value_name = "N",
        default_value_t = sim_plant::DRIVE_WATCHDOG_TICKS,
        value_parser = clap::value_parser!(u64).range(1..)
    )]
    pub(crate) drive_watchdog_ticks: u64,
    /// How long to wait for every joint's agent liveliness token (and, with
    /// --supervisor-every, the supervisor's) before tick 0.
    #[arg(
        long = "wait-for-agents-ms",
        value_name = "MS",
        default_value_t = 10_000
    )]
    pub(crate) wait_for_agents_ms: u64,
    /// Real time: how long every joint's agent (and the supervisor) must have been there
    /// before tick 0, so that the processes' own start-up (links, routes, TLS handshakes)
    /// is over before the first tick instead of starving it. Lockstep: ignored.
    #[arg(
        long = "start-settle-ms",
        value_name = "MS",
        default_value_t = sim_plant::START_SETTLE_MS
    )]
    pub(crate) start_settle_ms: u64,
    /// Lockstep: put the supervisor's outer loop in the gate. The plant steps past a tick
    /// n with n % N == 0 only after the supervisor's SupervisorTick { tick: n } on
    /// <prefix>/supervisor/tick (or at --lockstep-timeout-ms, counting a supervisor
    /// miss), so it never runs ahead of the supervisor; use the agents' --state-every.
    /// The plant waits for the token <prefix>/alive/supervisor at start (the supervisor
    /// declares it once it subscribes to the states) and stops waiting for the ticks
    /// while that token is gone. 0: no supervisor in the gate. Real time: accepted and
    /// ignored.
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub(crate) supervisor_every: u64,
    /// Publish ground truth every N ticks (0: never).
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub(crate) truth_every: u64,
    /// JSON status rate on <prefix>/plant/status (0: off).
    #[arg(long = "status-hz", value_name = "HZ", default_value_t = 10.0)]
    pub(crate) status_hz: f64,
    /// Write the per-tick, per-joint trace here (CSV; header documented in sim_plant::trace).
    #[arg(long, value_name = "PATH")]
    pub(crate) trace_csv: Option<PathBuf>,
    /// Real time: the most the loop spins before a deadline, microseconds (it sleeps
    /// until then; the margin adapts to the sleep overshoot seen, up to this). 0: never
    /// spin (least CPU, wake-up jitter of the machine on every step).
    #[arg(long = "spin-max-us", value_name = "US", default_value_t = DEFAULT_SPIN_MAX_US)]
    pub(crate) spin_max_us: u64,
    /// Where the agents' commands are handled. `in-callback`: at once in zenoh's receive
    /// callback, under the node's lock, with no wake-up of the loop's thread per command
    /// (real time only); `queued`: the callback queues each for the loop's thread, which
    /// wakes to take it; `auto`: in-callback in real time, queued in lockstep (where a
    /// waiting put must not stall zenoh's receive thread).
    #[arg(long, value_enum, value_name = "WHERE", default_value_t = CommandDelivery::Auto)]
    pub(crate) command_delivery: CommandDelivery,
    /// Print one line of JSON with the run's figures on stdout at exit.
    #[arg(long)]
    pub(crate) summary: bool,
    #[command(flatten)]
    pub(crate) realtime: zenoh_driver::realtime::RealtimeArgs,
    #[command(flatten)]
    pub(crate) zenoh: ZenohArgs,
}
