//! `exo-lab`: the project's laboratory. `exo-lab scenario NAME ...` runs the real plant
//! and agent nodes on the in-memory driver in one process, with no network; `exo-lab launch`
//! starts the real processes over Zenoh; `exo-lab reproduce` writes the reproduction
//! report; `exo-lab identify` identifies a recorded joint; `exo-lab bench-loop` measures
//! the distributed loop against a raw-UDP floor and a plain zenoh ping-pong (with the
//! hidden helpers `udp-echo` and `zenoh-echo`, started as its child processes), and its
//! topology floor runs alone as the hidden `exo-lab topology-floor` (with the hidden
//! helpers `udp-agent` and `udp-supervisor`); `exo-lab relay` is the fault-injecting TCP
//! relay of the network-fault tests; `exo-lab record`, `view`, `play` and `export`
//! bring a running system into MCAP files and Foxglove.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use joint_agent::DesignKind;
use joint_agent::Law;
use protocol::SystemConfig;
use rehabexos_tests::study::{RunSpec, ScenarioFigures, ScenarioReport, States, TraceRow, run};

mod bench_cmd;
mod deploy_cmd;
mod deployment_cmd;
mod floor_cmd;
mod foxglove_cmd;
mod intrude_cmd;
mod launch_cmd;
mod relay_cmd;
mod soak_cmd;

#[derive(Debug, Parser)]
#[command(
    name = "exo-lab",
    version,
    about = "Experiments with the RehabExos controller: scenarios, reports, launches"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum StatesArg {
    Exact,
    Estimated,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum DesignArg {
    Continuous,
    Discrete,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum OnOff {
    On,
    Off,
}

#[derive(Debug, clap::Args)]
struct ScenarioArgs {
    /// Scenario: fig7, fig8, rig-clamped, rig-free, rig-pulse.
    name: String,
    /// Control law: jtf1, jtf2, jtf3, jtf1-rate, lqg-hi.
    #[arg(long, default_value = "jtf1", value_parser = joint_agent::design::parse_law)]
    law: Law,
    #[arg(long, value_enum, default_value = "estimated")]
    states: StatesArg,
    #[arg(long, value_enum, default_value = "discrete")]
    design: DesignArg,
    /// Control period, s.
    #[arg(long, default_value_t = 1e-3)]
    period: f64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Friction model (law 5): default is the scenario's.
    #[arg(long, value_enum)]
    friction_model: Option<OnOff>,
    /// Setpoint profile (paper, const:V, sine:A:F[:OFF], step:V:T): default is the scenario's.
    #[arg(long)]
    setpoint: Option<String>,
    #[arg(long)]
    q1: Option<f64>,
    #[arg(long)]
    q2: Option<f64>,
    #[arg(long)]
    v: Option<f64>,
    /// Scale of the plant's link inertia against the controller's belief.
    #[arg(long, default_value_t = 1.0)]
    jl_scale: f64,
    /// Scale of the plant's stiffness against the controller's belief.
    #[arg(long, default_value_t = 1.0)]
    k_scale: f64,
    /// What the agent's Kalman filter reads: torque (the paper's) or deflection (the
    /// encoders' deflection too).
    #[arg(long, default_value = "torque", value_parser = parse_filter)]
    filter: joint_agent::Filter,
    /// Counts per revolution of the link encoder, plant and agent (ASSUMED; default: the
    /// actuator's configuration).
    #[arg(long)]
    link_encoder_counts: Option<u32>,
    /// The law's set-point gain: design (the paper's) or unit-static.
    #[arg(long, default_value = "design", value_parser = parse_setpoint_gain)]
    setpoint_gain: joint_agent::SetpointGain,
    /// Transport delay, in periods.
    #[arg(long, default_value_t = 0)]
    delay: usize,
    /// Duration, s (default: the scenario's).
    #[arg(long)]
    duration: Option<f64>,
    /// Configuration file (default: the embedded one).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print the metrics as JSON.
    #[arg(long)]
    json: bool,
    /// Write the per-tick trace as CSV.
    #[arg(long, value_name = "PATH")]
    csv: Option<PathBuf>,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run one scenario on the real nodes in memory and print its tracking figures.
    Scenario(ScenarioArgs),
    /// Start sim-plant and the scenario's joint-agents as real processes over Zenoh on
    /// this machine, show them live, stop them and summarise.
    Launch(launch_cmd::LaunchArgs),
    /// Reproduce the paper (identification, Fig. 7, Fig. 8), sweep its tuning, measure
    /// the delay margin and robustness, search for a better design; write report.md,
    /// metrics.json and PNG plots into DIR.
    Reproduce(ReproduceArgs),
    /// Identify the joint's resonance, damping and stiffness from a recording (CSV with
    /// columns tau_m_nm, tau_s_nm and time_s): the same code as the report's Fig. 5 study.
    Identify(IdentifyArgs),
    /// Measure the distributed loop (sim-plant and N joint-agents in real time): loop
    /// latency, jitter, CPU and memory, against a raw-UDP floor and a plain zenoh
    /// ping-pong measured just before.
    BenchLoop(bench_cmd::BenchArgs),
    /// A fault-injecting TCP relay (delay, jitter, loss as stalls, partition), controlled
    /// by lines on stdin; for the network-fault tests.
    Relay(relay_cmd::RelayArgs),
    /// Run the multi-process test families N times beside K busy loops and print each
    /// test's pass rate.
    Soak(soak_cmd::SoakArgs),
    /// A deployment file: check it and the files it names, show each process's command
    /// line, write systemd units, make the certificates.
    #[command(subcommand)]
    Deploy(deploy_cmd::DeployCommand),
    /// Record a running system into one MCAP file (Foxglove, Lichtblick and the mcap
    /// tools open it): every key under the prefix, the arm's transforms and URDF, events.
    Record(foxglove_cmd::RecordArgs),
    /// Serve a running system as a Foxglove live view (Foxglove WebSocket protocol).
    View(foxglove_cmd::ViewArgs),
    /// Play an MCAP record back onto Zenoh at its own pace (never onto a live system).
    Play(foxglove_cmd::PlayArgs),
    /// Convert an MCAP record to CSV (states.csv, truth.csv).
    Export(foxglove_cmd::ExportArgs),
    /// bench-loop's floor: answer UDP pings (started by bench-loop).
    #[command(hide = true)]
    UdpEcho(bench_cmd::UdpEchoArgs),
    /// bench-loop's baselines: answer zenoh pings (started by bench-loop).
    #[command(hide = true)]
    ZenohEcho(bench_cmd::ZenohEchoArgs),
    /// bench-loop's topology floor alone: the loop's shape (N echoes, a supervisor) in
    /// raw UDP on loopback.
    #[command(hide = true)]
    TopologyFloor(floor_cmd::TopologyFloorArgs),
    /// The topology floor's agent-like echo (started by topology-floor).
    #[command(hide = true)]
    UdpAgent(floor_cmd::UdpAgentArgs),
    /// The topology floor's supervisor-like process (started by topology-floor).
    #[command(hide = true)]
    UdpSupervisor(floor_cmd::UdpSupervisorArgs),
    /// A stranger putting setpoints and e-stops onto a system (the network-namespace
    /// test's intruder).
    #[command(hide = true)]
    Intrude(intrude_cmd::IntrudeArgs),
}

#[derive(Debug, clap::Args)]
struct ReproduceArgs {
    /// Directory for report.md, metrics.json and the plots (created if missing).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Configuration file (default: the embedded one).
    #[arg(long)]
    config: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
struct IdentifyArgs {
    /// The recording.
    #[arg(long, value_name = "PATH")]
    csv: PathBuf,
    /// Sample period, s, when the CSV has no time_s column.
    #[arg(long)]
    period: Option<f64>,
    /// Actuator whose jm_kg_m2 and jl_kg_m2 scale the figures (J = Jm Jl / (Jm + Jl)).
    #[arg(long, default_value = "ag1")]
    actuator: String,
    /// Band searched for the resonance, Hz.
    #[arg(long, num_args = 2, value_names = ["LO", "HI"], default_values_t = [5.0, 35.0])]
    band: Vec<f64>,
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

fn reproduce(args: &ReproduceArgs) -> anyhow::Result<()> {
    let config = SystemConfig::load(args.config.as_deref()).context("loading configuration")?;
    let t0 = std::time::Instant::now();
    let mut progress = |line: &str| eprintln!("exo-lab reproduce: {line}");
    let report = rehabexos_tests::reproduce::write(&config, &args.out, &mut progress)?;
    let b = &report.beyond;
    println!(
        "wrote {} (report.md, metrics.json, plots) in {:.1} s; identification {:+.2}% frequency, {:+.1}% damping; \
         lqg-hi vs jtf1: Fig. 7 {:.2}x, Fig. 8 {:.2}x",
        args.out.display(),
        t0.elapsed().as_secs_f64(),
        report.identification.frequency_error_pct,
        report.identification.damping_error_pct,
        b.improved.fig7_factor,
        b.improved.fig8_factor
    );
    Ok(())
}

fn identify(args: &IdentifyArgs) -> anyhow::Result<()> {
    use rehabexos_tests::ident;
    let config = SystemConfig::load(args.config.as_deref()).context("loading configuration")?;
    let a = config.actuator(&args.actuator)?;
    let text = std::fs::read_to_string(&args.csv)
        .with_context(|| format!("reading {}", args.csv.display()))?;
    let rec = ident::read_csv(&text, args.period)
        .with_context(|| format!("parsing {}", args.csv.display()))?;
    let j = a.jm_kg_m2 * a.jl_kg_m2 / (a.jm_kg_m2 + a.jl_kg_m2);
    let (lo, hi) = (args.band[0], args.band[1]);
    if !(lo > 0.0 && hi > lo) {
        anyhow::bail!("--band {lo} {hi}: need 0 < LO < HI");
    }
    let (_, id) = ident::identify_recording(&rec, j, lo, hi)
        .with_context(|| format!("identifying {}", args.csv.display()))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&id)?);
    } else {
        println!(
            "{}: {} samples at {} s; peak {:.3} Hz, natural frequency {:.3} Hz, half-power width {:.3} Hz, \
             damping ratio {:.4}, c {:.2} Nm s/rad, k {:.0} Nm/rad (J = {:.4} kg m^2 from {})",
            args.csv.display(),
            rec.tau_m_nm.len(),
            rec.period_s,
            id.peak_frequency_hz,
            id.natural_frequency_hz,
            id.half_power_bandwidth_hz,
            id.damping_ratio,
            id.c_nms_per_rad,
            id.k_nm_per_rad,
            j,
            args.actuator
        );
    }
    Ok(())
}

fn scenario(args: &ScenarioArgs) -> anyhow::Result<()> {
    let config = SystemConfig::load(args.config.as_deref()).context("loading configuration")?;
    let mut spec = RunSpec::new(&args.name, args.law);
    spec.states = match args.states {
        StatesArg::Exact => States::Exact,
        StatesArg::Estimated => States::Estimated,
    };
    spec.design = match args.design {
        DesignArg::Continuous => DesignKind::Continuous,
        DesignArg::Discrete => DesignKind::Discrete,
    };
    spec.period_s = args.period;
    spec.seed = args.seed;
    spec.friction_model = args.friction_model.map(|f| matches!(f, OnOff::On));
    spec.setpoint = args.setpoint.clone();
    spec.q1 = args.q1;
    spec.q2 = args.q2;
    spec.v = args.v;
    spec.jl_scale = args.jl_scale;
    spec.k_scale = args.k_scale;
    spec.filter = args.filter;
    spec.link_encoder_counts_per_rev = args.link_encoder_counts;
    spec.setpoint_gain = args.setpoint_gain;
    spec.delay_periods = args.delay;
    spec.duration_s = args.duration;
    let result = run(&spec, &config).with_context(|| format!("scenario {}", args.name))?;
    if let Some(path) = &args.csv {
        let file =
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut w = std::io::BufWriter::new(file);
        writeln!(w, "{}", TraceRow::CSV_HEADER)?;
        for row in &result.trace {
            writeln!(w, "{}", row.csv())?;
        }
        w.flush()?;
    }
    let m = &result.metrics;
    if args.json {
        let out = ScenarioReport {
            scenario: &args.name,
            law: args.law.name(),
            spec: &spec,
            figures: ScenarioFigures::from(m),
        };
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "{} {} ({:?} states, {:?} design, {} s period): max |e| {:.4} Nm, rms e {:.4} Nm, peak tau_m {:.2} Nm, max |tau_l^ err| {:.3} Nm{}",
            args.name,
            args.law.name(),
            spec.states,
            spec.design,
            spec.period_s,
            m.max_abs_error_nm,
            m.rms_error_nm,
            m.peak_motor_torque_nm,
            m.max_abs_tau_l_estimate_error_nm,
            if m.diverged { ", DIVERGED" } else { "" }
        );
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Scenario(args) => scenario(args),
        Command::Launch(args) => launch_cmd::launch(args),
        Command::Reproduce(args) => reproduce(args),
        Command::Identify(args) => identify(args),
        Command::BenchLoop(args) => bench_cmd::bench_loop(args),
        Command::Relay(args) => relay_cmd::relay(args),
        Command::Deploy(command) => deploy_cmd::deploy(command),
        Command::Soak(args) => soak_cmd::soak(args),
        Command::Record(args) => foxglove_cmd::record(args),
        Command::View(args) => foxglove_cmd::view(args),
        Command::Play(args) => foxglove_cmd::play(args),
        Command::Export(args) => foxglove_cmd::export(args),
        Command::UdpEcho(args) => bench_cmd::udp_echo(args),
        Command::ZenohEcho(args) => bench_cmd::zenoh_echo(args),
        Command::TopologyFloor(args) => floor_cmd::topology_floor_cmd(args),
        Command::UdpAgent(args) => floor_cmd::udp_agent(args),
        Command::UdpSupervisor(args) => floor_cmd::udp_supervisor(args),
        Command::Intrude(args) => intrude_cmd::intrude(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("exo-lab: {err:#}");
            ExitCode::FAILURE
        }
    }
}

fn parse_filter(name: &str) -> Result<joint_agent::Filter, String> {
    joint_agent::Filter::parse(name)
        .ok_or_else(|| format!("unknown filter {name:?}: torque or deflection"))
}

fn parse_setpoint_gain(name: &str) -> Result<joint_agent::SetpointGain, String> {
    joint_agent::SetpointGain::parse(name)
        .ok_or_else(|| format!("unknown set-point gain {name:?}: design or unit-static"))
}
