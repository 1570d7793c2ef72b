//! `exo-lab`: the project's laboratory. `exo-lab scenario NAME ...` steps the real
//! regulator against the real plant in one process, with no network; `exo-lab launch`
//! starts the real processes over Zenoh; `exo-lab bench-loop` measures the distributed
//! loop against a raw-UDP floor and a plain zenoh ping-pong (with the hidden helpers
//! `udp-echo` and `zenoh-echo`, started as its child processes).

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use joint_agent::Law;
use protocol::SystemConfig;
use rehabexos_tests::inprocess::{DesignKind, RunSpec, States, TraceRow, run};

mod bench_cmd;
mod launch_cmd;

#[derive(Debug, Parser)]
#[command(
    name = "exo-lab",
    version,
    about = "In-process experiments with the RehabExos controller"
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
    /// Control law: jtf1, jtf2, jtf3, jtf1-rate.
    #[arg(long, default_value = "jtf1", value_parser = joint_agent::cli::parse_law)]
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
    /// Run one scenario in process and print its tracking figures.
    Scenario(ScenarioArgs),
    /// Start sim-plant and the scenario's joint-agents as real processes over Zenoh on
    /// this machine, show them live, stop them and summarise.
    Launch(launch_cmd::LaunchArgs),
    /// Measure the distributed loop (sim-plant and N joint-agents in real time): loop
    /// latency, jitter, CPU and memory, against a raw-UDP floor and a plain zenoh
    /// ping-pong measured just before.
    BenchLoop(bench_cmd::BenchArgs),
    /// bench-loop's floor: answer UDP pings (started by bench-loop).
    #[command(hide = true)]
    UdpEcho(bench_cmd::UdpEchoArgs),
    /// bench-loop's baselines: answer zenoh pings (started by bench-loop).
    #[command(hide = true)]
    ZenohEcho(bench_cmd::ZenohEchoArgs),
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
        let out = serde_json::json!({
            "scenario": args.name,
            "law": args.law.name(),
            "spec": spec,
            "max_abs_error_nm": m.max_abs_error_nm,
            "rms_error_nm": m.rms_error_nm,
            "peak_motor_torque_nm": m.peak_motor_torque_nm,
            "rms_motor_torque_nm": m.rms_motor_torque_nm,
            "max_abs_tau_l_estimate_error_nm": m.max_abs_tau_l_estimate_error_nm,
            "rms_tau_l_estimate_error_nm": m.rms_tau_l_estimate_error_nm,
            "diverged": m.diverged,
            "ticks": m.ticks,
        });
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
        Command::BenchLoop(args) => bench_cmd::bench_loop(args),
        Command::UdpEcho(args) => bench_cmd::udp_echo(args),
        Command::ZenohEcho(args) => bench_cmd::zenoh_echo(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("exo-lab: {err:#}");
            ExitCode::FAILURE
        }
    }
}
