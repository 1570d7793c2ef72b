//! `supervisor run`: a thin shell around [`supervisor::SupervisorNode`]. One thread
//! drains what arrived (liveliness changes, operator and info queries, joint states) into
//! the node, with the time, then wakes it; the node decides what goes out (safety commands
//! at once, setpoints every period in real time or on every complete set of joint states
//! in lockstep, with the tick that lets the plant go on, the status) and this thread
//! publishes it over Zenoh. At exit, `--summary` prints the last status with the
//! process's counters ([`SupervisorSummary`]).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, bail};
use protocol::status::supervisor::{SupervisorShellCounters, SupervisorSummary};
use protocol::{ExerciseSpec, JointId, Pacing};
use supervisor::node::{NodeSettings, SupervisorNode};
use supervisor::{Settings, SupervisorCore};
use zenoh::Wait;
use zenoh_driver::Role;
use zenoh_driver::runner::{Delivery, HookError, RunOptions, RunReport, run_node_with};

use crate::cli::RunArgs;
use crate::model::load;

/// After each input: the node's events (safety commands sent, tokens gone, operator
/// requests done or refused, states rejected, mode changes), one line each on stderr;
/// after the first, how the token's wait went, if worth a line.
fn log_events() -> impl FnMut(&mut SupervisorNode, &RunReport) -> Result<(), HookError> {
    let mut announce_told = false;
    move |node, report| {
        if !announce_told {
            announce_told = true;
            if let Some(line) = report.announce_notice() {
                eprintln!("supervisor: {line}");
            }
        }
        for event in node.take_events() {
            eprintln!("supervisor: {event}");
        }
        Ok(())
    }
}

/// Runs the supervisor until `--duration`, `--until-tick` or a signal ends it.
pub(crate) fn run(args: &RunArgs) -> anyhow::Result<()> {
    if !(args.status_hz.is_finite() && args.status_hz > 0.0) {
        bail!("--status-hz = {}: must be finite and > 0", args.status_hz);
    }
    let (config, model, envelopes) = load(&args.model)?;
    let sup = config
        .supervisor
        .clone()
        .ok_or(supervisor::SetupError::NoSupervisorConfig)?;
    let pacing = args.timing;
    let core = SupervisorCore::new(
        model,
        Settings {
            config: sup.clone(),
            envelopes,
            pacing,
            plant_period_s: args.plant_period_s,
            lockstep_timeout_ns: args.lockstep_timeout_ms.saturating_mul(1_000_000),
            initial_exercise: args.start_exercise.unwrap_or(ExerciseSpec::Transparent),
            force_point: args.force_point,
        },
    )?
    // Sequence numbers from the wall clock (microseconds): a restarted supervisor's
    // setpoints and commands then come after its predecessor's, which the agents
    // require (they reject a number that is not newer as a replay).
    .with_sequence_base(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| u64::try_from(d.as_micros()).unwrap_or(0)),
    );
    eprintln!(
        "supervisor: joints {}, {} at {:.0} Hz, liveness timeout {} periods ({:.0} ms), exercise ramp {} s, handle force budget {} N",
        core.joints()
            .iter()
            .map(JointId::to_string)
            .collect::<Vec<_>>()
            .join(" "),
        match pacing {
            Pacing::RealTime => "real time",
            Pacing::Lockstep => "lockstep",
        },
        1.0 / sup.period_s,
        sup.liveness_timeout_periods,
        f64::from(sup.liveness_timeout_periods) * sup.period_s * 1e3,
        sup.exercise_ramp_s,
        sup.handle_force_max_n,
    );

    let keys = args.zenoh.keys()?;
    let mut node = SupervisorNode::new(
        core,
        NodeSettings {
            keys: keys.clone(),
            start_ns: 0,
            status_interval_ns: u64::try_from(
                Duration::from_secs_f64(1.0 / args.status_hz).as_nanos(),
            )
            .unwrap_or(u64::MAX),
            until_tick: args.until_tick,
        },
    );
    args.realtime
        .apply_for("supervisor")
        .context("--rt-priority")?;
    let (session, links) = args
        .zenoh
        .open_reporting(Role::Member, "supervisor")
        .context("opening the zenoh session")?;
    node.set_links(links);
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = Arc::clone(&stop);
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("installing the SIGINT/SIGTERM handler")?;
    }
    let mut options = RunOptions::new(pacing, stop);
    // One thread handles everything, in both pacings: safety commands are blocking puts,
    // which must not run on zenoh's receive thread.
    options.delivery = Delivery::Queued { depth: 2048 };
    options.duration = args.duration.map(Duration::from_secs_f64);
    options.stamp_transit = args.zenoh.stamp_transit;
    // The token stays until the gated plant has ended: going at once, it overtook the
    // last tick once in CI, a supervisor miss.
    options.linger = Some((
        keys.alive_plant(),
        Duration::from_millis(args.lockstep_timeout_ms),
    ));
    let (node, driver) = run_node_with(&session, node, &options, log_events())?;
    let _ = session.close().wait();
    if args.summary {
        let counters = node.counters();
        let summary = SupervisorSummary {
            status: node.status(),
            shell: SupervisorShellCounters {
                put_errors: driver.counters.send_failures + counters.encode_errors,
                state_decode_errors: counters.state_decode_errors,
            },
            transit_us: driver.transit_us(),
        };
        // Through a `Value`, whose keys are sorted: the text the status documents have.
        let line = serde_json::to_value(&summary)?;
        println!("{line}");
    }
    Ok(())
}
