//! `joint-agent run`: the joint's node ([`AgentNode`], all of the loop's logic) on the
//! Zenoh driver ([`zenoh_driver::runner`]), with the two things that stay off the node's
//! loop on threads of their own: the designer, which answers `<p>/<J>/tune` ([`designer`])
//! and hands an accepted regulator to the node between two inputs, and the black box's
//! writer, which writes the dumps the node's recorder hands over and answers
//! `<p>/<J>/blackbox` ([`blackbox_writer`]).
//!
//! Delivery: in real time (`--step-on auto`, the default, or `receive-thread`) the step
//! runs inside zenoh's receive callback, which saves the wake-up of a second thread per
//! sample, and the node sheds late samples ([`joint_agent::freshness`]); with
//! `--step-on control-thread`, and in lockstep, the driver's thread steps from a queue.
//! Nothing in the step waits on the network; a failed put is counted, not fatal.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use anyhow::{Context, anyhow};
use joint_agent::node::{
    AgentNode, BLACKBOX, COMMAND, End, NodeConfig, SENSOR, STATE, STATUS, TUNE, TuneDesk,
};
use joint_agent::retune::Candidate;
use protocol::latency::LatencyHistogram;
use protocol::status::agent::{AgentInfo, AgentSummary, BlackboxCounters, ShellCounters};
use protocol::{JointId, Pacing};
use zenoh::query::Query;
use zenoh_driver::Role;
use zenoh_driver::runner::{
    Delivery, HookError, QueryHandler, RunOptions, RunReport, run_node_with,
};

use crate::blackbox_writer;
use crate::cli::{RunArgs, StepOn};
use crate::designer::Designer;

/// Depth of the queue to the driver's thread (`--step-on control-thread`, lockstep).
const QUEUE_DEPTH: usize = 256;

/// Bound on closing the zenoh session.
const CLOSE_TIMEOUT: Duration = Duration::from_secs(2);

fn nanos(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

/// Hands a delegated query to a thread's queue without blocking zenoh's thread; when the
/// queue is full the query is dropped, and the asker is told there is no reply.
fn queue_queries(joint: JointId, what: &'static str, tx: SyncSender<Query>) -> QueryHandler {
    QueryHandler(Arc::new(move |query| {
        if tx.try_send(query).is_err() {
            eprintln!("joint-agent {joint}: {what} query dropped: too many waiting");
        }
    }))
}

pub fn run(args: &RunArgs) -> anyhow::Result<()> {
    args.validate_shell()?;
    let step_on = args.step_on.resolve(args.timing).map_err(|e| anyhow!(e))?;
    let joint = args.joint;
    let (core, actuator) = args.build_core(step_on)?;
    let params = *core.params();
    let keys = args.zenoh.keys()?;
    let pacing = params.timing;
    // Before any thread starts: they take the scheduling policy from this one.
    args.realtime
        .apply_for(&format!("joint-agent {joint}"))
        .context("--rt-priority")?;
    let (session, links) = args
        .zenoh
        .open_reporting(Role::Member, &format!("joint-agent {joint}"))
        .context("opening the zenoh session")?;
    let done = Arc::new(AtomicBool::new(false));
    let blackbox =
        blackbox_writer::start_with_query(args, &keys, joint, &actuator, &params, &done)?;
    let (recorder, bb_shell, bb_threads, bb_queries) = match blackbox {
        Some((recorder, shell, threads, queries)) => {
            (Some(recorder), Some(shell), Some(threads), Some(queries))
        }
        None => (None, None, None, None),
    };
    let mut node = AgentNode::new(
        core,
        NodeConfig {
            keys: keys.clone(),
            state_every: args.state_every,
            status_interval_ns: nanos(Duration::from_secs_f64(1.0 / args.status_hz)),
            duration_ns: args.duration.map(|s| nanos(Duration::from_secs_f64(s))),
            max_samples: args.max_samples,
            // Without the real-time queue's skip to the newest sample, the node sheds.
            shed_late_samples: pacing == Pacing::RealTime,
            recorder,
        },
    );
    node.set_links(links);

    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = Arc::clone(&stop);
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("installing the SIGINT/SIGTERM handler")?;
    }
    let mut options = RunOptions::new(pacing, Arc::clone(&stop));
    options.delivery = match step_on {
        StepOn::ReceiveThread => Delivery::InCallback,
        StepOn::ControlThread | StepOn::Auto => Delivery::Queued { depth: QUEUE_DEPTH },
    };
    options.answer_time = Some((SENSOR, COMMAND));
    options.stamp_transit = args.zenoh.stamp_transit;
    // A lockstep run that ends at its last sample keeps its token until the plant has
    // ended, so the last command is not taken for a miss.
    if pacing == Pacing::Lockstep && args.max_samples.is_some() {
        options.linger = Some((
            keys.alive_plant(),
            Duration::from_millis(args.lockstep_timeout_ms),
        ));
    }

    // Live tuning: the designer thread answers the tune queries.
    let (tune_tx, tune_rx) = sync_channel::<Query>(16);
    options
        .delegate
        .push((TUNE, queue_queries(joint, "tune", tune_tx)));
    if let Some(queries) = bb_queries {
        options.delegate.push((BLACKBOX, queries));
    }
    let (candidate_tx, candidate_rx) = sync_channel::<Candidate>(1);
    let (installed_tx, installed_rx) = sync_channel::<AgentInfo>(1);
    let mut designer = Designer {
        joint,
        reply_key: keys.joint(joint).tune,
        desk: TuneDesk::new(node.core()),
        candidates: candidate_tx,
        installed: installed_rx,
        done: Arc::clone(&done),
    };
    let designer = std::thread::Builder::new()
        .name(format!("designer-{joint}"))
        .spawn(move || designer.run(&tune_rx))
        .context("starting the designer thread")?;

    let bb_shell = Arc::new(Mutex::new(bb_shell));
    let mut hand_off = HandOff {
        joint,
        announce_told: false,
        candidates: candidate_rx,
        installed: installed_tx,
        blackbox: Arc::clone(&bb_shell),
    };
    let outcome = run_node_with(&session, node, &options, move |node, report| {
        hand_off.after_input(node, report)
    });
    done.store(true, Ordering::Relaxed);
    let outcome = outcome.map(|(mut node, report)| {
        let samples = node.core().counters().samples;
        let why = match node.end() {
            Some(End::Duration) => "at the end of --duration",
            Some(End::MaxSamples) => "at --max-samples",
            None if stop.load(Ordering::Relaxed) => "on a signal",
            None => "with the run",
        };
        eprintln!("joint-agent {joint}: control loop ended {why} after {samples} samples");
        let mut shell = bb_shell.lock().unwrap_or_else(PoisonError::into_inner);
        if let (Some(bb), Some(recorder)) = (shell.as_mut(), node.recorder_mut()) {
            // A dump triggered just before the end is still written.
            bb.finish(recorder, Duration::from_secs(2));
        }
        // The writer finishes the last file once its sender is gone.
        shell.take();
        summary(&node, &report)
    });
    if designer.join().is_err() {
        eprintln!("joint-agent {joint}: the designer thread panicked");
    }
    if let Some(threads) = bb_threads {
        if threads.writer.thread.join().is_err() {
            eprintln!("joint-agent {joint}: the black-box writer thread panicked");
        }
        if threads.query_thread.join().is_err() {
            eprintln!("joint-agent {joint}: the black-box query thread panicked");
        }
    }
    zenoh_driver::session::close_within(session, CLOSE_TIMEOUT, &format!("joint-agent {joint}"));
    let line = outcome.context("running the control loop")?;
    if args.summary {
        let text = protocol::status::agent::json_text(&line).context("writing the summary")?;
        println!("{text}");
    }
    Ok(())
}

/// What the process hands the node between two inputs (module documentation).
struct HandOff {
    joint: JointId,
    /// Whether the token's wait was looked at yet (the first input).
    announce_told: bool,
    candidates: Receiver<Candidate>,
    installed: SyncSender<AgentInfo>,
    blackbox: Arc<Mutex<Option<blackbox_writer::Shell>>>,
}

impl HandOff {
    fn after_input(&mut self, node: &mut AgentNode, report: &RunReport) -> Result<(), HookError> {
        if !self.announce_told {
            self.announce_told = true;
            if let Some(line) = report.announce_notice() {
                eprintln!("joint-agent {}: {line}", self.joint);
            }
        }
        if let Ok(candidate) = self.candidates.try_recv() {
            let info = node.install(report.last_input_ns, candidate);
            // The designer waits for this to answer; if it gave up, nobody is told.
            let _ = self.installed.try_send(info);
        }
        // Never waits: the writer thread holds this lock only at the end of the run.
        if let Ok(mut shell) = self.blackbox.try_lock()
            && let (Some(bb), Some(recorder)) = (shell.as_mut(), node.recorder_mut())
        {
            bb.service(recorder);
        }
        Ok(())
    }
}

/// The summary line of `--summary`.
fn summary(node: &AgentNode, report: &RunReport) -> AgentSummary {
    let counters = node.counters();
    let failed = |publication: protocol::node::PublicationId| {
        report.failed_puts.get(publication.0).copied().unwrap_or(0)
    };
    let puts = |publication: protocol::node::PublicationId| {
        report.puts.get(publication.0).copied().unwrap_or(0)
    };
    let shell = ShellCounters {
        commands_put: puts(COMMAND),
        states_put: puts(STATE),
        command_put_errors: failed(COMMAND) + counters.command_encode_errors,
        state_put_errors: failed(STATE) + counters.state_encode_errors,
        status_put_errors: failed(STATUS) + counters.status_encode_errors,
        sensor_decode_errors: counters.decode_errors.sensor,
        interaction_decode_errors: counters.decode_errors.interaction,
        setpoint_decode_errors: counters.decode_errors.setpoint,
        command_decode_errors: counters.decode_errors.command,
        queue_full: report.counters.queue_full,
        sensor_skipped_late: counters.sensor_skipped_late,
        sensor_stepped_late: counters.sensor_stepped_late,
    };
    let blackbox = node.recorder().map(|recorder| {
        let c = recorder.counters();
        BlackboxCounters {
            records: c.records,
            ticks_skipped: c.ticks_skipped,
            checkpoints: c.checkpoints,
            dumps_fault: c.dumps_fault,
            dumps_request: c.dumps_request,
            dumps_suppressed: c.dumps_suppressed,
            records_lost_in_copy: c.records_lost_in_copy,
        }
    });
    AgentSummary {
        core: node.core().summary(),
        answer_us: report.answer.as_ref().map_or_else(
            || LatencyHistogram::new().summary(),
            LatencyHistogram::summary,
        ),
        blackbox,
        shell,
        transit_us: report.transit_us(),
    }
}
