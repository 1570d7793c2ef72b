//! `sim-plant run` ([`run`]): checks the flags, builds the scenario, the trace file and the
//! Zenoh session, runs the [`PlantNode`] on the Zenoh driver ([`zenoh_driver::runner`])
//! with the [`Shell`] after each input, and at the end flushes the trace and prints the
//! summary.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use protocol::{JointId, Pacing, SystemConfig};
use sim_plant::{PlantNode, PlantSettings, Scenario, ScenarioOptions, TraceWriter, planned_ticks};
use zenoh_driver::Role;
use zenoh_driver::runner::{Delivery, RunOptions, Spin, run_node_with};

use crate::cli::{CommandDelivery, RunArgs};
use crate::shell::Shell;

/// Messages the receive callbacks may queue ahead of the loop. Four joints at 1 kHz fill
/// it in a second: only a loop that has stopped reading gets there, and then the newest
/// are dropped and counted rather than blocking zenoh's receive thread.
const COMMAND_QUEUE_LEN: usize = 4096;

/// Bound on closing the zenoh session.
const CLOSE_TIMEOUT: Duration = Duration::from_secs(2);

/// The wall clock in microseconds since the Unix epoch (0 if the clock is before it):
/// where this run's sensor sequence numbers start, so a restarted plant's samples come
/// after its predecessor's (the agents reject a number that is not newer as a replay).
fn sequence_base() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_micros()).unwrap_or(0))
}

/// Runs the plant until its planned ticks are done, a signal stops it or the node or a
/// refused put ends it.
pub(crate) fn run(args: &RunArgs) -> Result<()> {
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
    let (session, links) = args
        .zenoh
        .open_reporting(Role::Hub, "sim-plant")
        .context("opening the zenoh session (is another plant already listening there?)")?;
    if args.timing == Pacing::RealTime && args.supervisor_every > 0 {
        eprintln!("sim-plant: --supervisor-every is ignored in real time");
    }
    let mut node = PlantNode::new(PlantSettings {
        keys,
        scenario,
        joints,
        pacing: args.timing,
        period_s: args.period_s,
        ticks_planned,
        limit,
        lockstep_timeout_ms: args.lockstep_timeout_ms,
        drive_watchdog_ticks: args.drive_watchdog_ticks,
        wait_for_agents_ms: args.wait_for_agents_ms,
        start_settle_ms: args.start_settle_ms,
        supervisor_every: args.supervisor_every,
        truth_every: args.truth_every,
        status_hz: args.status_hz,
        seed: args.seed,
        handle_sensor_noise_nm: args.handle_sensor_noise_nm,
        sequence_base: sequence_base(),
        wait_for_subscribers: true,
        trace: trace.is_some(),
    })?;
    node.set_links(links);
    let mut options = RunOptions::new(args.timing, stop);
    options.stamp_transit = args.zenoh.stamp_transit;
    options.delivery = match (args.command_delivery, args.timing) {
        (CommandDelivery::InCallback | CommandDelivery::Auto, Pacing::RealTime) => {
            Delivery::InCallback
        }
        (CommandDelivery::InCallback, Pacing::Lockstep) => {
            bail!(
                "--command-delivery in-callback is for real time only: in lockstep a waiting put would stall zenoh's receive thread"
            )
        }
        (CommandDelivery::Queued, _) | (CommandDelivery::Auto, Pacing::Lockstep) => {
            Delivery::Queued {
                depth: COMMAND_QUEUE_LEN,
            }
        }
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
    let mut summary = node.summary(report.ended_ns, trace_rows);
    summary.transit_us = report.transit_us();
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
