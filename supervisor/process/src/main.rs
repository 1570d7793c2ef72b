//! `supervisor`: the outer-loop process (`run`), the model check (`gravity`) and the
//! operator's commands (`status`, `watch`, `estop`, `reset`, `protective-stop`,
//! `exercise`), which talk to a running supervisor over Zenoh.
//!
//! This file holds the command line's top level and its dispatch: the flags are in
//! [`cli`], `run` (the [`supervisor::SupervisorNode`] on the Zenoh driver) in [`run`],
//! the arm's model and `gravity` in [`model`], the operator's commands in [`tools`].

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use cli::{ClientArgs, ExerciseArgs, GravityArgs, RunArgs, WatchArgs};
use model::gravity;
use protocol::OperatorAction;
use tools::{exercise, operator, status, watch};

mod cli;
mod model;
mod run;
mod tools;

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

fn main() -> ExitCode {
    zenoh_driver::init_zenoh_log();
    // `--deployment FILE --node NAME`: the flags the deployment gives this process.
    let argv = match zenoh_driver::deployment::expand_args(
        std::env::args_os(),
        zenoh_driver::deployment::Program::Supervisor,
    ) {
        Ok(argv) => argv,
        Err(error) => {
            eprintln!("supervisor: {error}");
            return ExitCode::FAILURE;
        }
    };
    let cli = Cli::parse_from(argv);
    let result = match &cli.command {
        Command::Run(args) => run::run(args),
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
