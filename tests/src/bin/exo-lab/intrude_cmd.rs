//! `exo-lab intrude` (hidden, for the network-namespace test): a stranger on the
//! exoskeleton's network putting setpoints and e-stops onto a running system, and asking
//! its operator queryable for an e-stop, for a while. Prints one JSON line of what it
//! sent and what answered; a secured deployment must let none of it arrive.

use std::time::{Duration, Instant};

use anyhow::Context;
use protocol::{Command, JointId, Setpoint, SupervisorCommand};
use serde::Serialize;
use zenoh::Wait;
use zenoh_driver::{Role, ZenohArgs};

#[derive(Debug, clap::Args)]
pub struct IntrudeArgs {
    /// How long to keep trying, seconds.
    #[arg(long, value_name = "S", default_value_t = 2.0)]
    duration: f64,
    /// Rounds a second (each round: a setpoint for every joint and one e-stop).
    #[arg(long, value_name = "HZ", default_value_t = 50.0)]
    rate_hz: f64,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

/// What the intruder did.
#[derive(Debug, Serialize)]
struct Intrusion {
    session: Option<String>,
    setpoints_put: u64,
    estops_put: u64,
    put_errors: u64,
    /// Replies to the operator e-stop request (from anyone).
    operator_replies: u64,
}

pub fn intrude(args: &IntrudeArgs) -> anyhow::Result<()> {
    let keys = args.zenoh.keys()?;
    let mut report = Intrusion {
        session: None,
        setpoints_put: 0,
        estops_put: 0,
        put_errors: 0,
        operator_replies: 0,
    };
    let session = match args.zenoh.open(Role::Member) {
        Ok(session) => session,
        Err(e) => {
            report.session = Some(e.to_string());
            println!("{}", serde_json::to_string(&report)?);
            return Ok(());
        }
    };
    let joints: Vec<JointId> = (1..=4).filter_map(|n| JointId::new(n).ok()).collect();
    let until = Instant::now() + Duration::from_secs_f64(args.duration);
    let period = Duration::from_secs_f64(1.0 / args.rate_hz.max(1.0));
    // Sequence numbers far ahead of the supervisor's: were any accepted, every later
    // message of the real supervisor would be refused as a replay.
    let mut seq = u64::MAX / 2;
    while Instant::now() < until {
        for &joint in &joints {
            let setpoint = Setpoint {
                joint,
                seq,
                timestamp_ns: 0,
                tau_l_d_nm: 40.0,
                tau_g_nm: 0.0,
                tau_s_d_dot_nm_per_s: None,
                link_inertia_kg_m2: None,
            };
            let bytes = protocol::encode(&setpoint).context("encoding a setpoint")?;
            match session.put(keys.setpoint(joint), bytes).wait() {
                Ok(()) => report.setpoints_put += 1,
                Err(_) => report.put_errors += 1,
            }
        }
        let estop = SupervisorCommand {
            joint: None,
            seq,
            timestamp_ns: 0,
            command: Command::EStop,
        };
        let bytes = protocol::encode(&estop).context("encoding an e-stop")?;
        match session.put(keys.supervisor_command(), bytes).wait() {
            Ok(()) => report.estops_put += 1,
            Err(_) => report.put_errors += 1,
        }
        seq += 1;
        std::thread::sleep(period);
    }
    let request = protocol::encode(&protocol::OperatorRequest {
        seq: 1,
        timestamp_ns: 0,
        action: protocol::OperatorAction::EStop,
    })
    .context("encoding an operator request")?;
    if let Ok(replies) = session
        .get(keys.supervisor_operator())
        .payload(request)
        .timeout(Duration::from_millis(500))
        .wait()
    {
        while let Ok(reply) = replies.recv() {
            if reply.result().is_ok() {
                report.operator_replies += 1;
            }
        }
    }
    println!("{}", serde_json::to_string(&report)?);
    zenoh_driver::session::close_within(session, Duration::from_secs(2), "exo-lab intrude");
    Ok(())
}
