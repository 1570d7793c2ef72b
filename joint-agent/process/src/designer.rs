//! The designer thread: answers the `<p>/<J>/tune` queries the driver hands it. It designs
//! and validates the requested regulator with the pure [`TuneDesk`], off the node's loop,
//! and hands an accepted one over a channel; the process installs it between two inputs
//! without blocking ([`joint_agent::node::AgentNode::install`]) and sends the info back,
//! and the designer answers the query.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::time::{Duration, Instant};

use joint_agent::node::TuneDesk;
use joint_agent::retune::Candidate;
use protocol::JointId;
use protocol::status::agent::{AgentInfo, TuneReply, json_text};
use serde::Serialize;
use zenoh::Wait;
use zenoh::query::Query;
use zenoh_driver::qos::json_encoding;

use crate::cli::GainsShown;

/// How long the designer waits for the process to install a candidate: it picks one up
/// after every input (at least once a period), so this only runs out if the loop has
/// stopped.
const INSTALL_TIMEOUT: Duration = Duration::from_secs(2);

/// The designer thread's state.
pub struct Designer {
    pub joint: JointId,
    pub reply_key: String,
    pub desk: TuneDesk,
    pub candidates: SyncSender<Candidate>,
    pub installed: Receiver<AgentInfo>,
    pub done: Arc<AtomicBool>,
}

impl Designer {
    pub fn run(&mut self, queries: &Receiver<Query>) {
        while !self.done.load(Ordering::Relaxed) {
            match queries.recv_timeout(Duration::from_millis(100)) {
                Ok(query) => {
                    let answer = self.answer(&query);
                    // A failed reply only affects the tool that asked.
                    if let Ok(text) = json_text(&answer) {
                        let _ = query
                            .reply(self.reply_key.clone(), text)
                            .encoding(json_encoding())
                            .wait();
                    }
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => return,
            }
        }
    }

    fn refused(&self, reason: String) -> TuneReply {
        eprintln!("joint-agent {}: retune refused: {reason}", self.joint);
        self.desk.refused(reason)
    }

    fn answer(&mut self, query: &Query) -> TuneReply {
        let payload = query.payload().map(|p| p.to_bytes());
        let started = Instant::now();
        let candidate = match self.desk.design(payload.as_deref()) {
            Ok(c) => c,
            Err(reason) => return self.refused(reason),
        };
        let design_us = started.elapsed().as_secs_f64() * 1e6;
        let inputs = candidate.inputs;
        match self.candidates.try_send(candidate) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                return self.refused("another retune is being installed".into());
            }
            Err(TrySendError::Disconnected(_)) => {
                return self.refused("the control loop has stopped".into());
            }
        }
        match self.installed.recv_timeout(INSTALL_TIMEOUT) {
            Ok(info) => {
                let reply = self.desk.installed(inputs, &info, design_us);
                let tuning = &reply.tuning;
                // The paper's gains as the reply shows them (keys sorted); the log line
                // is no reason to refuse a retune already installed.
                let paper = GainsShown::of(&reply.gains_in_force)
                    .and_then(|g| json_text(&g.paper))
                    .unwrap_or_else(|e| format!("? ({e})"));
                eprintln!(
                    "joint-agent {}: retuned (q1 {}, q2 {}, V/W {}) after tick {}, k1..k4 = {paper}, designed in {design_us:.0} us",
                    self.joint,
                    shown(&tuning.q1),
                    shown(&tuning.q2),
                    shown(&tuning.v_over_w_per_s),
                    shown(&tuning.retuned_after_tick),
                );
                reply
            }
            Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => {
                self.refused("the control loop did not pick the design up (is it stopping?)".into())
            }
        }
    }
}

/// A number (or `null`) as JSON writes it, for the log line: `500.0`, `null`.
fn shown<T: Serialize>(value: &T) -> String {
    serde_json::to_string(value).unwrap_or_else(|e| format!("? ({e})"))
}
