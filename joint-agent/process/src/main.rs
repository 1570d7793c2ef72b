//! `joint-agent`: the per-joint controller process (`run`), its offline design command
//! (`design`) and the operator's clients (`tune`, `dump`, `blackbox`: [`tools`]).
//!
//! `run` drives the agent's node ([`joint_agent::node::AgentNode`], all of the loop's
//! logic) over Zenoh: it opens the session, declares the node's keys, and runs one named
//! control thread that hands the node what arrives (sensor samples, setpoints, supervisor
//! commands, the clock) and publishes what it sends ([`zenoh_io::ZenohOutbox`]). Nothing
//! in the loop waits on the network beyond the sensor receive timeout (one period at
//! most); a failed put is counted, not fatal.
//!
//! In real time (`--step-on auto`, the default, or `receive-thread`) the step runs inside
//! zenoh's receive callback instead, which saves the wake-up of a second thread per
//! sample (measured: see [`cli::StepOn`]); the control thread then only keeps time once a
//! period. The node sheds late samples there ([`joint_agent::freshness`]). The two share
//! the node under one mutex, which the callback finds free except during that visit.
//!
//! Live tuning: a named designer thread answers the `<joint>/tune` queryable
//! ([`designer`]); the control thread installs what it designed between two steps.

use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::sync_channel;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow};
use clap::{Parser, Subcommand};
use cli::{ParamArgs, RunArgs, StepOn, resolve};
use control::{Control, LoopEnd, finish_loop, keep_time_beside_callback, nanos};
use joint_agent::node::{AgentNode, End, NodeConfig, TuneDesk};
use joint_agent::report::DesignReport;
use joint_agent::retune::Candidate;
use joint_agent::{design_continuous, design_discrete};
use protocol::status::agent::AgentInfo;
use zenoh::Wait;
use zenoh::handlers::FifoChannel;
use zenoh_driver::Role;
use zenoh_driver::qos::json_encoding;
use zenoh_io::{SensorQueue, ZenohOutbox};

mod blackbox_writer;
mod cli;
mod control;
mod designer;
mod replay;
mod tools;
mod zenoh_io;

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

/// Zenoh errors are boxed trait objects; give them the context anyhow would.
fn zenoh_ctx<T>(result: zenoh::Result<T>, what: &str) -> anyhow::Result<T> {
    result.map_err(|e| anyhow!("{what}: {e}"))
}

/// Depth of the setpoint and supervisor-command queues (drained every period).
const CONTROL_QUEUE_DEPTH: usize = 64;

fn run(args: &RunArgs) -> anyhow::Result<()> {
    args.validate_shell()?;
    let step_on = args.step_on.resolve(args.timing).map_err(|e| anyhow!(e))?;
    let joint = args.joint;
    let (core, actuator) = args.build_core(step_on)?;
    let params = *core.params();
    let keys = args.zenoh.keys()?;
    let jk = keys.joint(joint);
    let pacing = params.timing;
    args.realtime
        .apply_for(&format!("joint-agent {joint}"))
        .context("--rt-priority")?;
    let session = args
        .zenoh
        .open(Role::Member)
        .context("opening the zenoh session")?;
    let subscribe = |key: String, what: &str| {
        zenoh_ctx(
            session
                .declare_subscriber(key)
                .with(FifoChannel::new(CONTROL_QUEUE_DEPTH))
                .wait(),
            what,
        )
    };
    // Declared before the sensor subscriber and the liveliness token, so a plant that
    // starts on seeing the agent already sends it the handle sensor's first sample.
    let interactions = if params.shaping.needs_interaction_sensor() {
        Some(subscribe(
            jk.interaction.clone(),
            "subscribing to the handle sensor",
        )?)
    } else {
        None
    };
    let sensors = match step_on {
        StepOn::ControlThread | StepOn::Auto => Some(zenoh_ctx(
            SensorQueue::declare(&session, &keys, joint, pacing),
            "declaring the sensor subscriber",
        )?),
        // Its sensor subscriber is declared once the loop exists, below.
        StepOn::ReceiveThread => None,
    };
    let setpoints = subscribe(jk.setpoint.clone(), "subscribing to setpoints")?;
    let commands = subscribe(
        keys.supervisor_command(),
        "subscribing to supervisor commands",
    )?;
    let control_done = Arc::new(AtomicBool::new(false));
    let (recorder, blackbox, bb_threads) = match blackbox_writer::start_with_query(
        args,
        &session,
        &keys,
        joint,
        &actuator,
        &params,
        &control_done,
    )? {
        Some((recorder, shell, threads)) => (Some(recorder), Some(shell), Some(threads)),
        None => (None, None, None),
    };
    let node = AgentNode::new(
        core,
        NodeConfig {
            keys: keys.clone(),
            state_every: args.state_every,
            status_interval_ns: nanos(Duration::from_secs_f64(1.0 / args.status_hz)),
            duration_ns: args.duration.map(|s| nanos(Duration::from_secs_f64(s))),
            max_samples: args.max_samples,
            shed_late_samples: step_on == StepOn::ReceiveThread,
            recorder,
        },
    );
    let out = zenoh_ctx(
        ZenohOutbox::declare(&session, &protocol::node::Node::declarations(&node), pacing),
        "declaring the command, state and status publishers",
    )?;
    let info_text = Arc::new(Mutex::new(node.info_text().to_owned()));
    let queryable = {
        let info_text = Arc::clone(&info_text);
        let reply_key = jk.info.clone();
        zenoh_ctx(
            session
                .declare_queryable(jk.info.clone())
                .callback(move |query| {
                    let text = info_text.lock().map(|t| t.clone()).unwrap_or_default();
                    // Reply on the concrete key so replies of several agents stay apart.
                    // A failed reply only affects the tool that asked.
                    let _ = query
                        .reply(reply_key.clone(), text)
                        .encoding(json_encoding())
                        .wait();
                })
                .wait(),
            "declaring the info queryable",
        )?
    };
    let tune_queryable = zenoh_ctx(
        session
            .declare_queryable(jk.tune.clone())
            .with(FifoChannel::new(16))
            .wait(),
        "declaring the tune queryable",
    )?;
    let (candidate_tx, candidate_rx) = sync_channel::<Candidate>(1);
    let (installed_tx, installed_rx) = sync_channel::<AgentInfo>(1);
    let mut designer = designer::Designer {
        joint,
        reply_key: jk.tune.clone(),
        desk: TuneDesk::new(node.core()),
        candidates: candidate_tx,
        installed: installed_rx,
        done: Arc::clone(&control_done),
    };
    let designer = std::thread::Builder::new()
        .name(format!("designer-{joint}"))
        .spawn(move || designer.run(&tune_queryable))
        .context("starting the designer thread")?;

    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = Arc::clone(&stop);
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("installing the SIGINT/SIGTERM handler")?;
    }
    // A lockstep run that ends at its last sample keeps its token until the plant has
    // ended (`zenoh_driver::session::token_gone_within`), so the last command is not taken
    // for a miss.
    let plant_alive = if pacing == protocol::Pacing::Lockstep && args.max_samples.is_some() {
        Some(zenoh_ctx(
            session
                .liveliness()
                .declare_subscriber(keys.alive_plant())
                .with(FifoChannel::new(16))
                .wait(),
            "subscribing to the plant's liveliness",
        )?)
    } else {
        None
    };
    let stop_linger = Arc::clone(&stop);

    let control = Control {
        node,
        out,
        sensors,
        setpoints,
        commands,
        interactions,
        info: info_text,
        stop,
        start: Instant::now(),
        candidates: candidate_rx,
        installed: installed_tx,
        blackbox,
        answer: protocol::latency::LatencyHistogram::new(),
    };
    // One period at most, so deadlines are checked every period even with no samples.
    let receive_timeout = Duration::from_secs_f64(params.period_s.clamp(1e-4, 1e-2));
    let thread = std::thread::Builder::new().name(format!("control-{joint}"));
    let declare_token = || {
        zenoh_ctx(
            session.liveliness().declare_token(jk.alive.clone()).wait(),
            "declaring the liveliness token",
        )
    };
    let (spawned, token) = match step_on {
        StepOn::ControlThread | StepOn::Auto => {
            let mut control = control;
            // Announce ourselves only once every subscriber is in place: the plant starts
            // its lockstep ticks when it sees the token, and must not publish tick 0 into
            // the void.
            let token = declare_token()?;
            let spawned = thread.spawn(move || {
                let result = control.run(receive_timeout);
                finish_loop(&mut control, joint, result)
            });
            (spawned, token)
        }
        StepOn::ReceiveThread => {
            let shared = Arc::new(Mutex::new(control));
            let sensor = {
                let shared = Arc::clone(&shared);
                zenoh_ctx(
                    zenoh_io::declare_sensor_callback(&session, &keys, joint, move |s| {
                        // Poisoned: the time-keeping thread reports it and ends the loop.
                        if let Ok(mut control) = shared.lock() {
                            control.on_received(&s);
                        }
                    }),
                    "declaring the sensor subscriber",
                )?
            };
            let token = declare_token()?;
            let period = Duration::from_secs_f64(params.period_s);
            let spawned = thread.spawn(move || {
                let result = keep_time_beside_callback(&shared, period);
                // No step after this: the exit's zero command is the last one.
                let _ = sensor.undeclare().wait();
                let mut control = match shared.lock() {
                    Ok(control) => control,
                    Err(poisoned) => poisoned.into_inner(),
                };
                finish_loop(&mut control, joint, result)
            });
            (spawned, token)
        }
    };
    let handle = spawned.context("starting the control thread")?;
    let joined = handle.join();
    control_done.store(true, Ordering::Relaxed);
    let (result, line) = joined.map_err(|_| anyhow!("the control thread panicked"))?;
    if let (Ok(LoopEnd::Node(End::MaxSamples)), Some(alive)) = (&result, &plant_alive) {
        let linger = Duration::from_millis(args.lockstep_timeout_ms);
        if !zenoh_driver::session::token_gone_within(
            alive,
            &keys.alive_plant(),
            linger,
            &stop_linger,
        ) {
            eprintln!(
                "joint-agent {joint}: the plant's token was still there {} ms after the last sample",
                args.lockstep_timeout_ms
            );
        }
    }
    if designer.join().is_err() {
        eprintln!("joint-agent {joint}: the designer thread panicked");
    }
    if let Some(w) = bb_threads {
        // The control thread dropped its sender: the writer finishes the last file.
        if w.writer.thread.join().is_err() {
            eprintln!("joint-agent {joint}: the black-box writer thread panicked");
        }
        if w.query_thread.join().is_err() {
            eprintln!("joint-agent {joint}: the black-box query thread panicked");
        }
    }
    // The token goes first, so the supervisor sees this agent gone at once.
    let _ = token.undeclare().wait();
    let _ = queryable.undeclare().wait();
    let _ = session.close().wait();
    if args.summary {
        println!("{line}");
    }
    result.map(|_| ())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Design(args) => design(args),
        Command::Run(args) => run(args),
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
