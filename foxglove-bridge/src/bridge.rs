//! The bridge node: what one sample of the system becomes in a record or a live view.
//! Sans-IO: it takes each sample (key, payload, receive time) and each liveliness
//! change, and returns the messages to log (the sample as JSON on its channel, the arm's
//! transforms, events); the drivers in [`crate::run`] feed it from Zenoh and hand its
//! output to the MCAP writer and the WebSocket server.
//!
//! It also keeps the record's tally: messages and bytes per channel, and the samples a
//! channel lost, counted by the gaps in each wire message's sequence number.

use std::collections::{BTreeMap, HashMap};

use protocol::status::agent::AgentStatus;
use protocol::status::supervisor::{SupervisorMode, SupervisorStatus};
use protocol::wire::AnyMessage;
use serde::{Deserialize, Serialize};

use crate::catalog::{self, ChannelSpec};
use crate::pose::{ArmPose, LinkTransform};

/// Topic of the arm's frame transforms (`foxglove.FrameTransforms`).
pub const TF_TOPIC: &str = "/tf";
/// Topic of the URDF text (`foxglove.RobotDescription`-like JSON `{ "data": urdf }`).
pub const URDF_TOPIC: &str = "/robot_description";
/// Topic of the events: faults, modes, processes joining and leaving (`foxglove.Log`).
pub const EVENTS_TOPIC: &str = "/events";

/// Prefix of the per-joint tracking topics (`/tracking/J1`).
pub const TRACKING_TOPIC_PREFIX: &str = "/tracking/";

/// One joint's tracking at one state report, derived from it: what a plot of the
/// controller wants side by side (`tau_s^D` and the error are not fields of the report).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Tracking {
    /// The plant tick of the sample the report follows.
    pub sensor_tick: u64,
    /// Measured sensor torque.
    pub tau_s_nm: f64,
    /// Desired sensor torque, `tau_l^D + tau_g`.
    pub tau_s_d_nm: f64,
    /// `tau_s^D - tau_s`.
    pub error_nm: f64,
    /// Commanded motor torque.
    pub tau_m_nm: f64,
    /// Estimated sensor torque.
    pub tau_s_hat_nm: f64,
    /// Estimated lumped disturbance torque.
    pub tau_lg_hat_nm: f64,
    /// Measured link angle.
    pub theta_l_rad: f64,
}

/// How serious an event is (`foxglove.Log` levels).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Level {
    Info,
    Warning,
    Error,
}

/// One event: a fault latched or cleared, a mode changed, a process came or went, an
/// e-stop or reset seen on the wire.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Event {
    pub time_ns: u64,
    pub level: Level,
    /// Who it is about: `J1`, `supervisor`, `plant`.
    pub source: String,
    pub text: String,
}

/// What the bridge asks its driver to log.
#[derive(Debug, Clone, PartialEq)]
pub enum Output {
    /// A sample, as JSON, on its channel.
    Message {
        topic: String,
        /// The channel's description, with the first message on it.
        new_channel: Option<Box<ChannelSpec>>,
        log_time_ns: u64,
        json: Vec<u8>,
    },
    /// The arm's transforms at the angles last measured.
    Transforms {
        transforms: Vec<LinkTransform>,
        log_time_ns: u64,
    },
    Event(Event),
    /// A joint's tracking, derived from its state report.
    Tracking {
        joint: String,
        tracking: Tracking,
        log_time_ns: u64,
    },
}

/// One channel's counts.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChannelTally {
    pub messages: u64,
    pub bytes: u64,
    /// Samples missing between two received ones, by sequence number.
    pub lost: u64,
    /// Samples whose sequence number did not move forward (duplicates, reordering).
    pub out_of_order: u64,
    /// Times the sequence number restarted lower (a publisher restarted).
    pub restarts: u64,
    #[serde(skip)]
    last_seq: Option<u64>,
}

impl ChannelTally {
    fn count(&mut self, bytes: usize, seq: Option<u64>) {
        self.messages += 1;
        self.bytes += bytes as u64;
        let Some(seq) = seq else { return };
        match self.last_seq {
            Some(last) if last.checked_add(1) == Some(seq) => {}
            Some(last) if seq > last => self.lost += seq - last - 1,
            // A drop far below: the publisher started again from its beginning.
            Some(last) if seq.saturating_add(1000) < last => self.restarts += 1,
            Some(_) => {
                self.out_of_order += 1;
                return;
            }
            None => {}
        }
        self.last_seq = Some(seq);
    }
}

/// Samples that were neither a wire message nor JSON, per key.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Unreadable {
    pub count: u64,
    /// The last one's error, naming what was wrong.
    pub last_error: String,
}

/// The bridge's counts.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Tally {
    /// By topic.
    pub channels: BTreeMap<String, ChannelTally>,
    /// By key.
    pub unreadable: BTreeMap<String, Unreadable>,
    pub events: u64,
    pub transforms: u64,
}

impl Tally {
    pub fn messages(&self) -> u64 {
        self.channels.values().map(|c| c.messages).sum()
    }

    pub fn lost(&self) -> u64 {
        self.channels.values().map(|c| c.lost).sum()
    }
}

/// How far back the clock must step for the bridge to follow it (smaller steps are
/// inputs stamped out of order, [`Bridge::log_time`]).
pub const CLOCK_STEP_NS: u64 = 1_000_000_000;

/// The bridge node.
#[derive(Debug)]
pub struct Bridge {
    arm: Option<ArmPose>,
    angles_rad: BTreeMap<String, f64>,
    angles_changed: bool,
    tf_every_ns: u64,
    last_tf_ns: Option<u64>,
    /// The latest log time handed out ([`Bridge::log_time`]).
    last_log_ns: Option<u64>,
    faults_latched: BTreeMap<String, Vec<String>>,
    agent_mode: BTreeMap<String, String>,
    supervisor_mode: Option<String>,
    tally: Tally,
    /// Keys seen, with their topics.
    topics: HashMap<String, String>,
}

impl Bridge {
    /// A bridge drawing `arm` (if any), its transforms at most every `tf_every_ns`.
    pub fn new(arm: Option<ArmPose>, tf_every_ns: u64) -> Self {
        Self {
            arm,
            angles_rad: BTreeMap::new(),
            angles_changed: false,
            tf_every_ns,
            last_tf_ns: None,
            last_log_ns: None,
            faults_latched: BTreeMap::new(),
            agent_mode: BTreeMap::new(),
            supervisor_mode: None,
            tally: Tally::default(),
            topics: HashMap::new(),
        }
    }

    pub fn tally(&self) -> &Tally {
        &self.tally
    }

    /// The log time of what an input at `now_ns` gives: never before the last one. Two
    /// of Zenoh's threads can stamp samples microseconds apart and hand them over in the
    /// other order, and a transform or an event drawn from the second would go back in
    /// time on its channel. A clock stepped back by more than [`CLOCK_STEP_NS`] (NTP) is
    /// taken as the new time.
    fn log_time(&mut self, now_ns: u64) -> u64 {
        let t = match self.last_log_ns {
            Some(last) if now_ns < last && last - now_ns < CLOCK_STEP_NS => last,
            _ => now_ns,
        };
        self.last_log_ns = Some(t);
        t
    }

    /// One sample received at `now_ns` (Unix time).
    pub fn on_sample(&mut self, key: &str, payload: &[u8], now_ns: u64, out: &mut Vec<Output>) {
        let now_ns = self.log_time(now_ns);
        let converted = match catalog::convert(key, payload) {
            Ok(c) => c,
            Err(e) => {
                let entry = self.tally.unreadable.entry(key.to_owned()).or_default();
                entry.count += 1;
                entry.last_error = e.to_string();
                return;
            }
        };
        let seq = converted.message.as_ref().and_then(catalog::seq_of);
        let (topic, new_channel) = match self.topics.get(key) {
            Some(topic) => (topic.clone(), None),
            None => {
                let spec = catalog::spec_of(key, converted.kind);
                self.topics.insert(key.to_owned(), spec.topic.clone());
                (spec.topic.clone(), Some(Box::new(spec)))
            }
        };
        match self.tally.channels.get_mut(&topic) {
            Some(c) => c.count(converted.json.len(), seq),
            None => {
                let mut c = ChannelTally::default();
                c.count(converted.json.len(), seq);
                self.tally.channels.insert(topic.clone(), c);
            }
        }
        match &converted.message {
            Some(message) => self.watch_message(message, now_ns, out),
            None => self.watch_document(key, &converted.json, now_ns, out),
        }
        out.push(Output::Message {
            topic,
            new_channel,
            log_time_ns: now_ns,
            json: converted.json,
        });
        self.maybe_transforms(now_ns, out);
    }

    /// A liveliness token appeared (`alive`) or went at `now_ns`.
    pub fn on_liveliness(&mut self, key: &str, alive: bool, now_ns: u64, out: &mut Vec<Output>) {
        let now_ns = self.log_time(now_ns);
        let process = key.rsplit('/').next().unwrap_or(key).to_owned();
        let (level, text) = if alive {
            (Level::Info, format!("{process} is up"))
        } else {
            (
                Level::Warning,
                format!("{process} is gone (its liveliness token left)"),
            )
        };
        self.event(now_ns, level, process, text, out);
    }

    fn event(
        &mut self,
        time_ns: u64,
        level: Level,
        source: String,
        text: String,
        out: &mut Vec<Output>,
    ) {
        self.tally.events += 1;
        out.push(Output::Event(Event {
            time_ns,
            level,
            source,
            text,
        }));
    }

    fn watch_message(&mut self, message: &AnyMessage, now_ns: u64, out: &mut Vec<Output>) {
        match message {
            AnyMessage::JointState(s) => {
                let joint = s.joint.to_string();
                let tau_s_d_nm = s.tau_l_d_nm + s.tau_g_nm;
                out.push(Output::Tracking {
                    joint: joint.clone(),
                    tracking: Tracking {
                        sensor_tick: s.sensor_tick,
                        tau_s_nm: s.tau_s_nm,
                        tau_s_d_nm,
                        error_nm: tau_s_d_nm - s.tau_s_nm,
                        tau_m_nm: s.tau_m_nm,
                        tau_s_hat_nm: s.tau_s_hat_nm,
                        tau_lg_hat_nm: s.tau_lg_hat_nm,
                        theta_l_rad: s.theta_l_rad,
                    },
                    log_time_ns: now_ns,
                });
                if s.theta_l_rad.is_finite() {
                    self.angles_rad.insert(joint.clone(), s.theta_l_rad);
                    self.angles_changed = true;
                }
                let latched: Vec<String> = s.faults_latched.names().map(str::to_owned).collect();
                let before = self.faults_latched.get(&joint).cloned().unwrap_or_default();
                if latched != before {
                    let raised: Vec<&str> = latched
                        .iter()
                        .filter(|f| !before.contains(f))
                        .map(String::as_str)
                        .collect();
                    let cleared: Vec<&str> = before
                        .iter()
                        .filter(|f| !latched.contains(f))
                        .map(String::as_str)
                        .collect();
                    if !raised.is_empty() {
                        let text = format!("{joint} latched {}", raised.join(", "));
                        self.event(now_ns, Level::Error, joint.clone(), text, out);
                    }
                    if !cleared.is_empty() {
                        let text = format!("{joint} cleared {}", cleared.join(", "));
                        self.event(now_ns, Level::Info, joint.clone(), text, out);
                    }
                    self.faults_latched.insert(joint, latched);
                }
            }
            AnyMessage::SupervisorCommand(c) => {
                let whom = c
                    .joint
                    .map_or_else(|| "every joint".to_owned(), |j| j.to_string());
                let text = format!(
                    "supervisor command {:?} to {whom} (seq {})",
                    c.command, c.seq
                );
                self.event(now_ns, Level::Warning, "supervisor".to_owned(), text, out);
            }
            _ => {}
        }
    }

    fn watch_document(&mut self, key: &str, json: &[u8], now_ns: u64, out: &mut Vec<Output>) {
        if key.ends_with("/supervisor/status") {
            if let Ok(status) = serde_json::from_slice::<SupervisorStatus>(json) {
                let mode = status.mode.name();
                if self.supervisor_mode.as_deref() != Some(mode) {
                    let causes = if status.causes.is_empty() {
                        String::new()
                    } else {
                        format!(" ({})", status.causes.join("; "))
                    };
                    let level = match status.mode {
                        SupervisorMode::Waiting | SupervisorMode::Running => Level::Info,
                        SupervisorMode::ProtectiveStop
                        | SupervisorMode::EStop
                        | SupervisorMode::Resetting => Level::Warning,
                    };
                    let text = format!("supervisor mode {mode}{causes}");
                    self.supervisor_mode = Some(mode.to_owned());
                    self.event(now_ns, level, "supervisor".to_owned(), text, out);
                }
            }
        } else if key.ends_with("/status")
            && let Ok(status) = serde_json::from_slice::<AgentStatus>(json)
        {
            let joint = status.joint.to_string();
            if self.agent_mode.get(&joint) != Some(&status.status) {
                let level = if status.status == "running" || status.status == "idle" {
                    Level::Info
                } else {
                    Level::Warning
                };
                let text = format!("{joint} is {}", status.status);
                self.agent_mode.insert(joint.clone(), status.status);
                self.event(now_ns, level, joint, text, out);
            }
        }
    }

    fn maybe_transforms(&mut self, now_ns: u64, out: &mut Vec<Output>) {
        let Some(arm) = &self.arm else { return };
        if !self.angles_changed {
            return;
        }
        // A clock stepped back (NTP) starts the rate limit again rather than stop it.
        if self
            .last_tf_ns
            .is_some_and(|last| now_ns >= last && now_ns < last.saturating_add(self.tf_every_ns))
        {
            return;
        }
        self.last_tf_ns = Some(now_ns);
        self.angles_changed = false;
        self.tally.transforms += 1;
        out.push(Output::Transforms {
            transforms: arm.transforms(&self.angles_rad),
            log_time_ns: now_ns,
        });
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests;
