//! The supervisor as a node ([`protocol::node::Node`]): everything of the supervisor's
//! run loop that is not I/O. It decodes the joint states and operator requests, feeds
//! them with the liveliness changes to the [`SupervisorCore`], and writes what goes out
//! into an [`Outbox`]: each joint's setpoint, the safety commands (at once, in the input
//! that caused them), the lockstep tick, the status, the replies. A driver (the
//! `supervisor` binary over Zenoh, or a test in memory) owns the clock and the network.
//!
//! Timing, as the binary has always run it:
//! - real time: [`Input::Wake`] steps the core when its period is due (after a stall it
//!   does not burst to catch up); an early wake is harmless (it checks the deadlines, as
//!   every pass of the loop did, and steps only when due);
//! - lockstep: the core steps on the joint state that completes a tick and the tick goes
//!   out after its setpoints; wakes every [`LOCKSTEP_POLL_NS`] check the deadlines and
//!   the start-up grace, which are on the clock;
//! - the status goes out on the first input after each status interval.

use protocol::node::{
    Declarations, Input, Node, Outbox, PayloadEncoding, Publication, PublicationId, QueryId,
    QueryableId, SubscriptionId, Traffic,
};
use protocol::status::LinkSecurity;
use protocol::status::supervisor::{OperatorReply, SupervisorStatus};
use protocol::{
    Command, Encoder, JointId, JointLeaf, JointState, Keys, OperatorAction, OperatorRequest,
    Pacing, SupervisorTick,
};
use serde::Serialize;

use crate::machine::{SupervisorCore, SupervisorMode};

/// The subscription to every joint's state.
pub const STATES: SubscriptionId = SubscriptionId(0);
/// The operator queryable (`<p>/supervisor/operator`).
pub const OPERATOR: QueryableId = QueryableId(0);
/// The info queryable (`<p>/supervisor/info`).
pub const INFO: QueryableId = QueryableId(1);
/// Lockstep: how often the node wants a wake for its clock-based checks (the loop's
/// slice when no state arrives).
pub const LOCKSTEP_POLL_NS: u64 = 1_000_000;
/// Malformed joint states reported as events; the rest are only counted.
const REJECTED_STATES_REPORTED: u64 = 5;
/// Events kept until the driver takes them; more are counted, not kept.
const EVENTS_MAX: usize = 256;

/// What the node needs besides its core.
#[derive(Debug, Clone)]
pub struct NodeSettings {
    pub keys: Keys,
    /// The driver's clock when the run starts: the first step is due then, the first
    /// status one interval later.
    pub start_ns: u64,
    /// Interval of the JSON status.
    pub status_interval_ns: u64,
    /// Lockstep: finish after stepping on the joint states of this plant tick.
    pub until_tick: Option<u64>,
}

/// What the node counted that the core does not (the run summary's `shell` part, with
/// the driver's own publish errors).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NodeCounters {
    /// Messages or documents that could not be encoded (none is expected).
    pub encode_errors: u64,
    /// Joint states that did not decode.
    pub state_decode_errors: u64,
    /// Events dropped because the driver did not take them.
    pub events_dropped: u64,
}

/// Something worth a line in the log; [`std::fmt::Display`] gives the line.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// A safety command went out (`None`: to every joint).
    CommandSent {
        joint: Option<JointId>,
        command: Command,
    },
    /// A liveliness token went.
    TokenGone { key: String },
    /// An operator request was carried out.
    OperatorDone {
        action: OperatorAction,
        done: String,
    },
    /// An operator request was refused (`error` is the reply's).
    OperatorRefused {
        action: OperatorAction,
        error: String,
    },
    /// A joint state did not decode (the first few only).
    StateRejected { key: String, error: String },
    /// The mode changed; `causes` are the causes in force, joined.
    ModeChanged {
        from: SupervisorMode,
        to: SupervisorMode,
        causes: String,
    },
}

impl std::fmt::Display for Event {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Event::CommandSent { joint, command } => match joint {
                Some(joint) => write!(f, "sending {command:?} to {joint}"),
                None => write!(f, "sending {command:?} to every joint"),
            },
            Event::TokenGone { key } => write!(f, "liveliness token gone: {key}"),
            Event::OperatorDone { action, done } => write!(f, "operator {action:?}: {done:?}"),
            Event::OperatorRefused { action, error } => {
                write!(f, "operator {action:?} refused: {error}")
            }
            Event::StateRejected { key, error } => write!(f, "rejected a state on {key}: {error}"),
            Event::ModeChanged { from, to, causes } => {
                write!(f, "{} -> {}", from.name(), to.name())?;
                if causes.is_empty() {
                    Ok(())
                } else {
                    write!(f, " ({causes})")
                }
            }
        }
    }
}

/// The supervisor's run loop without its I/O; see the module documentation.
#[derive(Debug)]
pub struct SupervisorNode {
    core: SupervisorCore,
    /// How the driver's links are protected, for the status.
    links: Option<LinkSecurity>,
    keys: Keys,
    /// The core's joints; setpoint publication `i` is joint `i`'s.
    joints: Vec<JointId>,
    encoder: Encoder,
    pacing: Pacing,
    period_ns: u64,
    status_interval_ns: u64,
    until_tick: Option<u64>,
    next_step_ns: u64,
    last_status_ns: u64,
    last_now_ns: u64,
    tick_seq: u64,
    finished: bool,
    last_mode: SupervisorMode,
    counters: NodeCounters,
    events: Vec<Event>,
}

impl SupervisorNode {
    pub fn new(core: SupervisorCore, settings: NodeSettings) -> Self {
        Self {
            links: None,
            keys: settings.keys,
            joints: core.joints().to_vec(),
            encoder: Encoder::new(),
            pacing: core.pacing(),
            period_ns: core.period_ns(),
            status_interval_ns: settings.status_interval_ns,
            until_tick: settings.until_tick,
            next_step_ns: settings.start_ns,
            last_status_ns: settings.start_ns,
            last_now_ns: settings.start_ns,
            tick_seq: 0,
            finished: false,
            last_mode: core.mode(),
            counters: NodeCounters::default(),
            events: Vec::with_capacity(EVENTS_MAX),
            core,
        }
    }

    pub fn core(&self) -> &SupervisorCore {
        &self.core
    }

    pub fn counters(&self) -> NodeCounters {
        self.counters
    }

    /// The log lines since the last call (the driver prints them).
    pub fn take_events(&mut self) -> std::vec::Drain<'_, Event> {
        self.events.drain(..)
    }

    /// The status document (also the info answer).
    pub fn status(&self) -> SupervisorStatus {
        SupervisorStatus {
            links: self.links,
            ..self.core.status()
        }
    }

    /// How the driver's links are protected: said in every status from now on.
    pub fn set_links(&mut self, links: LinkSecurity) {
        self.links = Some(links);
    }

    /// The setpoint publication of `joint`.
    pub fn setpoint_publication(&self, joint: JointId) -> Option<PublicationId> {
        self.joints
            .iter()
            .position(|&j| j == joint)
            .map(PublicationId)
    }

    /// The supervisor command publication (e-stop, reset, protective stop).
    pub fn command_publication(&self) -> PublicationId {
        PublicationId(self.joints.len())
    }

    /// The lockstep tick publication.
    pub fn tick_publication(&self) -> PublicationId {
        PublicationId(self.joints.len() + 1)
    }

    /// The JSON status publication.
    pub fn status_publication(&self) -> PublicationId {
        PublicationId(self.joints.len() + 2)
    }

    /// A joint state arrived on `key`.
    pub fn on_state_message(
        &mut self,
        now_ns: u64,
        key: &str,
        payload: &[u8],
        out: &mut dyn Outbox,
    ) {
        match protocol::decode::<JointState>(payload) {
            Ok(state) => self.core.on_state(&state, now_ns),
            Err(e) => {
                self.counters.state_decode_errors += 1;
                if self.counters.state_decode_errors <= REJECTED_STATES_REPORTED {
                    self.event(Event::StateRejected {
                        key: key.to_owned(),
                        error: e.to_string(),
                    });
                }
            }
        }
        match self.pacing {
            // The step waits for the period.
            Pacing::RealTime => self.flush_commands(out),
            // A complete tick's states: step now, so the plant goes on.
            Pacing::Lockstep => self.service(now_ns, out),
        }
    }

    /// A liveliness token on `key` appeared or went: the plant's, an agent's, or another
    /// process's (only logged).
    pub fn on_token(&mut self, now_ns: u64, key: &str, alive: bool, out: &mut dyn Outbox) {
        match self.keys.parse_alive(key) {
            Some(protocol::keys::PLANT_PROCESS) => self.core.on_plant_liveliness(alive, now_ns),
            Some(name) => {
                if let Ok(joint) = name.parse::<JointId>() {
                    self.core.on_agent_liveliness(joint, alive, now_ns);
                }
            }
            None => {}
        }
        if !alive {
            self.event(Event::TokenGone {
                key: key.to_owned(),
            });
        }
        // A lost agent must stop the others before anything else.
        self.flush_commands(out);
    }

    /// An operator request (`payload`: an encoded [`OperatorRequest`]); the commands it
    /// causes go out before the reply.
    pub fn on_operator_query(
        &mut self,
        now_ns: u64,
        id: QueryId,
        payload: &[u8],
        out: &mut dyn Outbox,
    ) {
        let reply = if payload.is_empty() {
            OperatorReply::refused("the query carries no OperatorRequest payload".to_owned())
        } else {
            match protocol::decode::<OperatorRequest>(payload) {
                Err(e) => OperatorReply::refused(format!("malformed request: {e}")),
                Ok(request) => match self.core.on_operator(&request.action, now_ns) {
                    Ok(done) => {
                        self.event(Event::OperatorDone {
                            action: request.action,
                            done: done.done.clone(),
                        });
                        OperatorReply::done(done)
                    }
                    Err(e) => {
                        let error = e.to_string();
                        self.event(Event::OperatorRefused {
                            action: request.action,
                            error: error.clone(),
                        });
                        OperatorReply::refused(error)
                    }
                },
            }
        };
        self.flush_commands(out);
        if let Some(bytes) = self.json(&reply) {
            out.reply(id, &bytes);
        }
    }

    /// An info query: the status.
    pub fn on_info_query(&mut self, id: QueryId, out: &mut dyn Outbox) {
        if let Some(bytes) = self.json(&self.status()) {
            out.reply(id, &bytes);
        }
    }

    /// The clock: deadlines, the step when due, the status when due.
    pub fn on_wake(&mut self, now_ns: u64, out: &mut dyn Outbox) {
        self.service(now_ns, out);
    }

    /// Publishes the status now (the last one, when the run ends).
    pub fn publish_status(&mut self, out: &mut dyn Outbox) {
        if let Some(bytes) = self.json(&self.status()) {
            out.publish(self.status_publication(), &bytes);
        }
    }

    /// What every pass of the loop does after its inputs: the deadlines, the commands
    /// they cause, the step(s) due, the status when due.
    fn service(&mut self, now_ns: u64, out: &mut dyn Outbox) {
        self.core.check_deadlines(now_ns);
        self.flush_commands(out);
        match self.pacing {
            Pacing::RealTime => {
                if now_ns >= self.next_step_ns {
                    self.publish_setpoints(now_ns, out);
                    self.next_step_ns += self.period_ns;
                    // After a stall, do not burst to catch up.
                    if self.next_step_ns < now_ns {
                        self.next_step_ns = now_ns + self.period_ns;
                    }
                }
            }
            Pacing::Lockstep => {
                let tick_publication = self.tick_publication();
                while let Some(tick) = self.core.lockstep_tick_ready(now_ns) {
                    self.publish_setpoints(now_ns, out);
                    self.tick_seq += 1;
                    let msg = SupervisorTick {
                        seq: self.tick_seq,
                        timestamp_ns: now_ns,
                        tick,
                    };
                    match self.encoder.encode(&msg) {
                        Ok(bytes) => out.publish(tick_publication, bytes),
                        Err(_) => self.counters.encode_errors += 1,
                    }
                    if self.until_tick.is_some_and(|until| tick >= until) {
                        self.finished = true;
                        break;
                    }
                }
            }
        }
        // A step may have sent a deferred reset; it follows the step's setpoints (and
        // tick), as it always did.
        self.flush_commands(out);
        self.note_mode();
        if now_ns.saturating_sub(self.last_status_ns) >= self.status_interval_ns {
            self.last_status_ns = now_ns;
            self.publish_status(out);
        }
    }

    fn publish_setpoints(&mut self, now_ns: u64, out: &mut dyn Outbox) {
        for sp in self.core.step(now_ns) {
            let publication = self.joints.iter().position(|&j| j == sp.joint);
            match (publication, self.encoder.encode(sp)) {
                (Some(i), Ok(bytes)) => out.publish(PublicationId(i), bytes),
                _ => self.counters.encode_errors += 1,
            }
        }
    }

    /// Publishes the commands the core asks for, at once.
    fn flush_commands(&mut self, out: &mut dyn Outbox) {
        let publication = self.command_publication();
        for command in self.core.take_commands() {
            let event = Event::CommandSent {
                joint: command.joint,
                command: command.command,
            };
            if self.events.len() < EVENTS_MAX {
                self.events.push(event);
            } else {
                self.counters.events_dropped += 1;
            }
            match self.encoder.encode(&command) {
                Ok(bytes) => out.publish(publication, bytes),
                Err(_) => self.counters.encode_errors += 1,
            }
        }
        self.note_mode();
    }

    fn note_mode(&mut self) {
        let mode = self.core.mode();
        if mode != self.last_mode {
            let causes = self
                .core
                .causes()
                .iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>()
                .join("; ");
            self.event(Event::ModeChanged {
                from: self.last_mode,
                to: mode,
                causes,
            });
            self.last_mode = mode;
        }
    }

    fn event(&mut self, event: Event) {
        if self.events.len() < EVENTS_MAX {
            self.events.push(event);
        } else {
            self.counters.events_dropped += 1;
        }
    }

    /// A document as JSON text. Through a `Value`, whose keys are sorted: the text the
    /// supervisor has always sent, whatever the order of the struct's fields.
    fn json<T: Serialize>(&mut self, doc: &T) -> Option<Vec<u8>> {
        match serde_json::to_value(doc) {
            Ok(value) => Some(value.to_string().into_bytes()),
            Err(_) => {
                self.counters.encode_errors += 1;
                None
            }
        }
    }
}

impl Node for SupervisorNode {
    fn declarations(&self) -> Declarations {
        let wire = |key: String, traffic| Publication {
            key,
            traffic,
            encoding: PayloadEncoding::Wire,
        };
        let mut publications: Vec<Publication> = self
            .joints
            .iter()
            .map(|&joint| wire(self.keys.setpoint(joint), Traffic::Control))
            .collect();
        publications.push(wire(self.keys.supervisor_command(), Traffic::SafetyCommand));
        publications.push(wire(self.keys.supervisor_tick(), Traffic::Control));
        publications.push(Publication {
            key: self.keys.supervisor_status(),
            traffic: Traffic::Telemetry,
            encoding: PayloadEncoding::Json,
        });
        Declarations {
            publications,
            subscriptions: vec![self.keys.every_joint(JointLeaf::State)],
            watched_tokens: vec![self.keys.alive_all()],
            token: Some(self.keys.alive_supervisor()),
            queryables: vec![self.keys.supervisor_operator(), self.keys.supervisor_info()],
            watch_matching: Vec::new(),
            // In lockstep the plant starts on the tokens, and a setpoint or a tick sent
            // before its route exists is lost, stalling the loop until its timeout.
            announce_after: match self.pacing {
                Pacing::Lockstep => (0..self.joints.len())
                    .map(PublicationId)
                    .chain([self.tick_publication()])
                    .collect(),
                Pacing::RealTime => Vec::new(),
            },
        }
    }

    fn handle(&mut self, now_ns: u64, input: Input<'_>, out: &mut dyn Outbox) {
        // Past `until_tick` nothing more is stepped or sent (the driver then publishes
        // the last status and ends).
        if self.finished {
            return;
        }
        self.last_now_ns = now_ns;
        match input {
            Input::Message {
                subscription,
                key,
                payload,
            } => {
                if subscription == STATES {
                    self.on_state_message(now_ns, key, payload, out);
                }
            }
            Input::Token { key, alive } => self.on_token(now_ns, key, alive, out),
            Input::Query {
                queryable,
                id,
                payload,
            } => {
                if queryable == OPERATOR {
                    self.on_operator_query(now_ns, id, payload, out);
                } else if queryable == INFO {
                    self.on_info_query(id, out);
                }
            }
            Input::Wake => self.on_wake(now_ns, out),
            Input::Matching { .. } => {}
        }
    }

    fn next_wake_ns(&self) -> Option<u64> {
        if self.finished {
            return None;
        }
        Some(match self.pacing {
            Pacing::RealTime => self.next_step_ns,
            Pacing::Lockstep => self.last_now_ns.saturating_add(LOCKSTEP_POLL_NS),
        })
    }

    fn finished(&self) -> bool {
        self.finished
    }

    /// The final status, so a watcher sees how the run ended.
    fn stop(&mut self, _now_ns: u64, out: &mut dyn Outbox) {
        self.publish_status(out);
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests;
