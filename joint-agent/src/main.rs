//! `joint-agent`: the per-joint controller process and its offline design command.

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use joint_agent::cli::{ParamArgs, resolve};
use joint_agent::report::DesignReport;
use joint_agent::{design_continuous, design_discrete};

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
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Design(args) => design(args),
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
