//! `joint-agent`: the per-joint controller process (`run`: the agent's node on the Zenoh
//! driver, [`run`]), its offline design command (`design`) and the operator's clients
//! (`tune`, `dump`, `blackbox`: [`tools`]).

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use cli::{ParamArgs, RunArgs, resolve};
use joint_agent::report::DesignReport;
use joint_agent::{design_continuous, design_discrete};

mod blackbox_writer;
mod cli;
mod designer;
mod replay;
mod run;
mod tools;

#[derive(Debug, Parser)]
#[command(
    name = "joint-agent",
    version,
    about = "LQG torque control of one RehabExos joint"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Print the regulator design (continuous, paper convention, and discrete) as JSON.
    Design(ParamArgs),
    /// Run the joint's control process over Zenoh.
    Run(Box<RunArgs>),
    /// Retune a running agent's regulator (q1, q2, V/W) and print its answer.
    Tune(tools::TuneArgs),
    /// Ask a running agent to dump its black box now; prints where it wrote the file.
    Dump(tools::DumpArgs),
    /// Read black-box files.
    #[command(subcommand)]
    Blackbox(tools::BlackboxCommand),
}

fn design(args: &ParamArgs) -> anyhow::Result<()> {
    let r = resolve(args)?;
    let spec = args.law.spec();
    let c = design_continuous(&r.model, &r.tuning, &spec)?;
    let d = design_discrete(&r.model, &r.tuning, &spec, args.period)?;
    let report = DesignReport::new(args.law.name(), &c, &d);
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

fn main() -> ExitCode {
    zenoh_driver::init_zenoh_log();
    // `--deployment FILE --node NAME`: the flags the deployment gives this process.
    let argv = match zenoh_driver::deployment::expand_args(
        std::env::args_os(),
        zenoh_driver::deployment::Program::JointAgent,
    ) {
        Ok(argv) => argv,
        Err(error) => {
            eprintln!("joint-agent: {error}");
            return ExitCode::FAILURE;
        }
    };
    let cli = Cli::parse_from(argv);
    let result = match &cli.command {
        Command::Design(args) => design(args),
        Command::Run(args) => run::run(args),
        Command::Tune(args) => tools::tune(args),
        Command::Dump(args) => tools::dump(args),
        Command::Blackbox(tools::BlackboxCommand::Show { file, format }) => {
            tools::show(file, format)
        }
        Command::Blackbox(tools::BlackboxCommand::Replay { file }) => replay::run(file),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            // One line: what went wrong and why, for scripts and people alike.
            eprintln!("joint-agent: {err:#}");
            ExitCode::FAILURE
        }
    }
}
