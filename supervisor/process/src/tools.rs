//! The operator's commands (`status`, `watch`, `estop`, `reset`, `protective-stop`,
//! `exercise`): one query each to the running supervisor, as a zenoh client of the hub.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow, bail};
use protocol::status::supervisor::{OperatorReply, SupervisorStatus};
use protocol::{
    Direction, ExerciseSpec, HandleReference, JointReference, OperatorAction, OperatorRequest,
};
use serde_json::Value;
use zenoh::Wait;
use zenoh::handlers::FifoChannel;
use zenoh_driver::{Role, ZenohContext};

use crate::cli::{ClientArgs, ExerciseArgs, ExerciseKind, WatchArgs};

/// Sends one query to the running supervisor and returns its JSON answer.
pub(crate) fn ask(args: &ClientArgs, key: &str, payload: Option<Vec<u8>>) -> anyhow::Result<Value> {
    let session = args
        .zenoh
        .open(Role::Tool)
        .context("opening the zenoh session")?;
    let timeout = Duration::from_millis(args.timeout_ms);
    // The first reply is the supervisor's (one supervisor per prefix).
    let answer = zenoh_driver::session::ask_json(
        &session,
        key,
        payload.as_deref(),
        timeout,
        Duration::from_millis(500),
        "supervisor",
    );
    let _ = session.close().wait();
    answer.map_err(|e| match e {
        zenoh_driver::session::AskError::NoAnswer { .. } => {
            anyhow!("{e}: is `supervisor run` running, with the same --prefix and endpoints?")
        }
        e => e.into(),
    })
}

pub(crate) fn operator(args: &ClientArgs, action: OperatorAction) -> anyhow::Result<()> {
    let keys = args.zenoh.keys()?;
    let request = OperatorRequest {
        seq: 1,
        timestamp_ns: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)),
        action,
    };
    let bytes = protocol::encode(&request).context("encoding the request")?;
    let answer = ask(args, &keys.supervisor_operator(), Some(bytes))?;
    if args.json {
        println!("{answer}");
    }
    let reply: OperatorReply =
        serde_json::from_value(answer).context("the supervisor's answer is not a reply")?;
    match (reply.ok, reply.result) {
        (true, Some(result)) => {
            if !args.json {
                println!("{} (supervisor now {})", result.done, result.mode.name());
            }
            Ok(())
        }
        (true, None) => Ok(()),
        (false, _) => bail!(
            "{}",
            reply.error.as_deref().unwrap_or("the supervisor refused")
        ),
    }
}

pub(crate) fn exercise(args: &ExerciseArgs) -> anyhow::Result<()> {
    let axis: Vec<f64> = args
        .axis
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("--axis {:?}: expected X,Y,Z", args.axis))?;
    let axis: [f64; 3] = axis
        .try_into()
        .map_err(|_| anyhow!("--axis {:?}: expected three numbers X,Y,Z", args.axis))?;
    let joint = |direction| ExerciseSpec::Joint {
        direction,
        stiffness_nm_per_rad: args.stiffness,
        damping_nms_per_rad: args.damping,
        reference: JointReference {
            joint: args.joint,
            amplitude_rad: args.amplitude,
            frequency_hz: args.frequency,
        },
    };
    let handle = |direction| ExerciseSpec::Handle {
        direction,
        stiffness_n_per_m: args.stiffness,
        damping_ns_per_m: args.damping,
        reference: HandleReference {
            axis,
            amplitude_m: args.amplitude,
            frequency_hz: args.frequency,
        },
    };
    let spec = match args.kind {
        ExerciseKind::Transparent => ExerciseSpec::Transparent,
        ExerciseKind::JointAssist => joint(Direction::Assist),
        ExerciseKind::JointResist => joint(Direction::Resist),
        ExerciseKind::HandleAssist => handle(Direction::Assist),
        ExerciseKind::HandleResist => handle(Direction::Resist),
        ExerciseKind::PointAssist | ExerciseKind::PointResist => ExerciseSpec::Point {
            point: args.point,
            direction: if args.kind == ExerciseKind::PointAssist {
                Direction::Assist
            } else {
                Direction::Resist
            },
            stiffness_n_per_m: args.stiffness,
            damping_ns_per_m: args.damping,
            reference: HandleReference {
                axis,
                amplitude_m: args.amplitude,
                frequency_hz: args.frequency,
            },
        },
    };
    operator(&args.client, OperatorAction::SetExercise(spec))
}

pub(crate) fn status(args: &ClientArgs) -> anyhow::Result<()> {
    let keys = args.zenoh.keys()?;
    let answer = ask(args, &keys.supervisor_info(), None)?;
    if args.json {
        println!("{answer}");
    } else {
        let status: SupervisorStatus =
            serde_json::from_value(answer).context("the supervisor's answer is not its status")?;
        print!("{}", supervisor::view::render(&status));
    }
    Ok(())
}

pub(crate) fn watch(args: &WatchArgs) -> anyhow::Result<()> {
    let keys = args.zenoh.keys()?;
    let session = args
        .zenoh
        .open(Role::Tool)
        .context("opening the zenoh session")?;
    let subscriber = session
        .declare_subscriber(keys.supervisor_status())
        .with(FifoChannel::new(16))
        .wait()
        .context_zenoh("subscribing to the supervisor status")?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = Arc::clone(&stop);
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("installing the SIGINT handler")?;
    }
    let start = Instant::now();
    let mut last_seen = Instant::now();
    let mut warned = false;
    while !stop.load(Ordering::Relaxed)
        && args
            .duration
            .is_none_or(|d| start.elapsed().as_secs_f64() < d)
    {
        match subscriber.recv_timeout(Duration::from_millis(200)) {
            Ok(Some(sample)) => {
                last_seen = Instant::now();
                warned = false;
                let text = sample.payload().try_to_string().unwrap_or_default();
                let status = match serde_json::from_str::<SupervisorStatus>(&text) {
                    Ok(status) => status,
                    Err(e) => {
                        eprintln!(
                            "supervisor watch: a status that is not a supervisor status on {}: {e}",
                            sample.key_expr()
                        );
                        continue;
                    }
                };
                if !args.plain {
                    // Clear the screen and go home: a redrawn table, not a scroll.
                    print!("\x1b[2J\x1b[H");
                }
                println!("{}", supervisor::view::render(&status));
            }
            _ => {
                if !warned && last_seen.elapsed() > Duration::from_secs(2) {
                    eprintln!(
                        "supervisor watch: no status on {} for 2 s: is `supervisor run` running, with the same --prefix and endpoints?",
                        keys.supervisor_status()
                    );
                    warned = true;
                }
            }
        }
    }
    let _ = session.close().wait();
    Ok(())
}
