//! `sim-plant run`: the simulated exoskeleton as a process on Zenoh, the hub the joint
//! agents connect to.
//!
//! A thin shell: the run's logic (waiting for the agents, lockstep and real-time stepping,
//! the samples, truth and status, the counters) is [`sim_plant::PlantNode`], a sans-IO
//! node. This file holds the command line's top level; [`cli`] has the flags of `run`;
//! [`run`] builds the scenario, the trace file and the Zenoh session and runs the node on
//! the Zenoh driver ([`zenoh_driver::runner`]); after each input, [`shell`] writes the
//! node's trace rows and console notices, and ends the run on the node's error or on a
//! sample or truth put zenoh refused.
//!
//! Keys (under `--prefix`, default `rehabexos`; [`sim_plant::node`] has the details):
//! publishes `<prefix>/<J>/sensor`, `<prefix>/plant/truth/<J>`, `<prefix>/<J>/interaction`
//! (rig scenarios) and `<prefix>/plant/status`; subscribes `<prefix>/*/command` and, with
//! `--supervisor-every`, `<prefix>/supervisor/tick`; watches `<prefix>/alive/*`; answers
//! `<prefix>/plant/info` and holds `<prefix>/alive/plant`.

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use cli::RunArgs;

mod cli;
mod run;
mod shell;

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

fn main() -> ExitCode {
    zenoh_driver::init_zenoh_log();
    // `--deployment FILE --node NAME`: the flags the deployment gives this process.
    let argv = match zenoh_driver::deployment::expand_args(
        std::env::args_os(),
        zenoh_driver::deployment::Program::SimPlant,
    ) {
        Ok(argv) => argv,
        Err(error) => {
            eprintln!("sim-plant: {error}");
            return ExitCode::FAILURE;
        }
    };
    let cli = Cli::parse_from(argv);
    let result = match cli.command {
        Command::Run(args) => run::run(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("sim-plant: error: {error:#}");
            ExitCode::FAILURE
        }
    }
}
