//! [`AgentNode`]: the joint agent as a sans-IO node ([`protocol::node::Node`]): the
//! [`AgentCore`] with everything of the agent's loop that is not I/O around it. It
//! decodes what arrives on its keys (counting garbage per key), steps the core, publishes
//! the motor command, the state report at its cadence ([`StateCadence`]) and the status
//! at its period, keeps the black box ([`Recorder`]), sheds late samples when it steps
//! on the receive thread ([`LateGate`]), tracks the lockstep setpoint answer
//! ([`SetpointAnswer`]), installs accepted retunes, and knows when its run has ended.
//!
//! The `joint-agent` process runs it on the Zenoh driver and the tests on the in-memory
//! one, through [`Node::handle`]. In lockstep with the supervisor's setpoints, the sample
//! after a state report is held until the supervisor's answer to that report arrives (at
//! most [`SETPOINT_ANSWER_WAIT_NS`]), so each step uses the answer to the report before it
//! whatever the transport's timing.
//! The info is the standing answer of [`INFO`] ([`Outbox::set_answer`]), refreshed with
//! each status and retune. Two things need I/O or heavy work and stay with the process:
//! designing a retune ([`TuneDesk`], on a thread of its own, hands a [`Candidate`] to
//! [`AgentNode::install`]) and writing the black box's files (the process polls the
//! recorder: [`AgentNode::recorder_mut`]).
//!
//! Publications are by fixed index ([`COMMAND`], [`STATE`], [`STATUS`]), so the control
//! step publishes without allocating; only the 10 Hz status and info allocate.

mod tune_desk;

#[cfg(test)]
mod tests;

pub use tune_desk::TuneDesk;

use protocol::node::{
    Declarations, Input, Node, Outbox, PayloadEncoding, Publication, PublicationId, QueryId,
    QueryableId, SubscriptionId, Traffic,
};
use protocol::status::LinkSecurity;
use protocol::status::agent::{AgentInfo, AgentStatus, DecodeErrors, TuneReply, json_text};
use protocol::{
    Encoder, InteractionSample, JointKeys, Keys, MotorCommand, Pacing, SensorSample, Setpoint,
    SupervisorCommand, WireError,
};

use crate::agent::{AgentCore, SetpointSource};
use crate::blackbox::{Event as BbEvent, Recorder};
use crate::cadence::{SetpointAnswer, StateCadence};
use crate::freshness::{Arrival, LateGate};
use crate::retune::Candidate;

/// The motor command, on `<p>/<J>/command`.
pub const COMMAND: PublicationId = PublicationId(0);
/// The state report, on `<p>/<J>/state`.
pub const STATE: PublicationId = PublicationId(1);
/// The JSON status, on `<p>/<J>/status`.
pub const STATUS: PublicationId = PublicationId(2);

/// Sensor samples, `<p>/<J>/sensor`.
pub const SENSOR: SubscriptionId = SubscriptionId(0);
/// Setpoints, `<p>/<J>/setpoint`.
pub const SETPOINT: SubscriptionId = SubscriptionId(1);
/// Supervisor commands, `<p>/supervisor/command`.
pub const SUPERVISOR_COMMAND: SubscriptionId = SubscriptionId(2);
/// The handle sensor, `<p>/<J>/interaction`: declared only when the shaping reads it
/// (the last subscription, so the others keep their index).
pub const INTERACTION: SubscriptionId = SubscriptionId(3);

/// The info, `<p>/<J>/info`.
pub const INFO: QueryableId = QueryableId(0);
/// Live tuning, `<p>/<J>/tune`.
pub const TUNE: QueryableId = QueryableId(1);
/// A black-box dump now, `<p>/<J>/blackbox`: declared only with a black box.
pub const BLACKBOX: QueryableId = QueryableId(2);

/// Samples over which a receive-thread agent takes the quickest arrival as its latency
/// reference ([`LateGate`]): about a second at 1 kHz.
pub const FRESHNESS_WINDOW_SAMPLES: u32 = 1000;

/// Lockstep: how long the sample after a state report waits for the supervisor's
/// setpoint answering it ([`SetpointAnswer`]); half the plant's default
/// `--lockstep-timeout-ms`, so a supervisor that does not answer costs no miss.
pub const SETPOINT_ANSWER_WAIT_NS: u64 = 500_000_000;

/// A sample waiting for the supervisor's answer to the last state report.
#[derive(Debug, Clone, Copy)]
struct HeldForAnswer {
    sample: SensorSample,
    /// Stepped anyway at this time.
    until_ns: u64,
    /// The setpoint in force when it was held: a newer one is the answer.
    setpoint_seq: Option<u64>,
}

/// Why the node's run ended by itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum End {
    /// `--duration` passed.
    Duration,
    /// `--max-samples` samples were stepped.
    MaxSamples,
}

/// How the node runs, besides the core's parameters.
#[derive(Debug)]
pub struct NodeConfig {
    /// The key prefix.
    pub keys: Keys,
    /// State report cadence (`--state-every`).
    pub state_every: u32,
    /// Time between two statuses, ns (`--status-hz`).
    pub status_interval_ns: u64,
    /// The run ends this long after the node's time 0 (`--duration`).
    pub duration_ns: Option<u64>,
    /// The run ends after this many stepped samples (`--max-samples`).
    pub max_samples: Option<u64>,
    /// The node is stepped on arrival (zenoh's receive thread), with no queue to skip to
    /// the newest sample: late samples are held for [`AgentNode::step_late_held`].
    pub shed_late_samples: bool,
    /// The black box (None: `--blackbox-s 0`).
    pub recorder: Option<Recorder>,
}

/// What the node could not do itself, counted (the driver counts its failed puts).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NodeCounters {
    /// Garbage on the agent's keys, per key (also in the status).
    pub decode_errors: DecodeErrors,
    /// Shed late samples that a newer one replaced before they were stepped.
    pub sensor_skipped_late: u64,
    /// Shed late samples nothing replaced, stepped by the time-keeping visit (not on
    /// arrival, so not in the answer times).
    pub sensor_stepped_late: u64,
    /// Commands, state reports and statuses that could not be encoded (so not sent).
    pub command_encode_errors: u64,
    pub state_encode_errors: u64,
    pub status_encode_errors: u64,
}

/// The joint agent as a node; see the module documentation.
#[derive(Debug)]
pub struct AgentNode {
    core: AgentCore,
    /// How the driver's links are protected, for the status.
    links: Option<LinkSecurity>,
    keys: JointKeys,
    supervisor_command_key: String,
    alive_plant_key: String,
    encoder: Encoder,
    counters: NodeCounters,
    state_cadence: StateCadence,
    setpoint_answer: SetpointAnswer,
    period_ns: u64,
    status_interval_ns: u64,
    next_status_ns: u64,
    last_keep_ns: u64,
    deadline_ns: Option<u64>,
    max_samples: Option<u64>,
    ended: Option<End>,
    late_gate: Option<LateGate<SensorSample>>,
    held_for_answer: Option<HeldForAnswer>,
    recorder: Option<Recorder>,
    /// The info as JSON text (the answer on `<p>/<J>/info`), refreshed with each status
    /// and each retune.
    info_text: String,
    info_refreshed: bool,
    plant_alive: Option<bool>,
}

impl AgentNode {
    /// The node around `core`; its time 0 is the driver's clock when it starts feeding it.
    pub fn new(core: AgentCore, config: NodeConfig) -> Self {
        let params = *core.params();
        let joint = params.joint;
        let period_ns = (params.period_s * 1e9).round() as u64;
        let mut node = Self {
            links: None,
            keys: config.keys.joint(joint),
            supervisor_command_key: config.keys.supervisor_command(),
            alive_plant_key: config.keys.alive_plant(),
            encoder: Encoder::new(),
            counters: NodeCounters::default(),
            state_cadence: StateCadence::new(params.timing, config.state_every),
            setpoint_answer: SetpointAnswer::new(
                params.timing == Pacing::Lockstep && params.setpoint == SetpointSource::Supervisor,
            ),
            period_ns,
            status_interval_ns: config.status_interval_ns,
            next_status_ns: config.status_interval_ns,
            last_keep_ns: 0,
            deadline_ns: config.duration_ns,
            max_samples: config.max_samples,
            ended: None,
            late_gate: config
                .shed_late_samples
                .then(|| LateGate::new(FRESHNESS_WINDOW_SAMPLES, period_ns)),
            held_for_answer: None,
            recorder: config.recorder,
            info_text: String::new(),
            info_refreshed: false,
            plant_alive: None,
            core,
        };
        node.refresh_info();
        node
    }

    pub fn core(&self) -> &AgentCore {
        &self.core
    }

    /// The core, for simulation studies ([`AgentCore::use_exact_states`]).
    pub fn core_mut(&mut self) -> &mut AgentCore {
        &mut self.core
    }

    pub fn counters(&self) -> &NodeCounters {
        &self.counters
    }

    /// Why the run ended, if it has.
    pub fn end(&self) -> Option<End> {
        self.ended
    }

    /// The black box, for the driver's writer (None: no black box).
    pub fn recorder(&self) -> Option<&Recorder> {
        self.recorder.as_ref()
    }

    /// The black box, for the driver to hand dumps to its writer and take buffers back.
    pub fn recorder_mut(&mut self) -> Option<&mut Recorder> {
        self.recorder.as_mut()
    }

    /// Whether the plant's liveliness token was last seen (None: never seen either way).
    pub fn plant_alive(&self) -> Option<bool> {
        self.plant_alive
    }

    /// The status as published (the core's, with the node's decode errors).
    pub fn status(&self) -> AgentStatus {
        AgentStatus {
            decode_errors: self.counters.decode_errors,
            links: self.links,
            ..self.core.status()
        }
    }

    /// How the driver's links are protected: said in every status from now on.
    pub fn set_links(&mut self, links: LinkSecurity) {
        self.links = Some(links);
        self.refresh_info();
    }

    /// The info as answered on `<p>/<J>/info`.
    pub fn info(&self) -> AgentInfo {
        self.core.info(self.status())
    }

    /// The info's JSON text, as last refreshed.
    pub fn info_text(&self) -> &str {
        &self.info_text
    }

    /// Makes a refreshed info the standing answer of [`INFO`].
    fn flush_info(&mut self, out: &mut dyn Outbox) {
        if std::mem::take(&mut self.info_refreshed) {
            out.set_answer(INFO, self.info_text.as_bytes());
        }
    }

    fn refresh_info(&mut self) {
        // An info that cannot be written keeps the last one.
        if let Ok(text) = json_text(&self.info()) {
            self.info_text = text;
            self.info_refreshed = true;
        }
    }

    /// Black-box hook: records an event the core has just handled.
    fn note(&mut self, now_ns: u64, event: BbEvent, accepted: bool, answered: bool) {
        if let Some(recorder) = &mut self.recorder {
            recorder.record(&self.core, now_ns, event, accepted, answered);
        }
    }

    fn send(&mut self, command: &MotorCommand, out: &mut dyn Outbox) {
        match self.encoder.encode(command) {
            Ok(bytes) => out.publish(COMMAND, bytes),
            Err(_) => self.counters.command_encode_errors += 1,
        }
    }

    fn publish_state(&mut self, out: &mut dyn Outbox) {
        let state = self.core.next_state_report();
        match self.encoder.encode(&state) {
            Ok(bytes) => out.publish(STATE, bytes),
            Err(_) => self.counters.state_encode_errors += 1,
        }
    }

    /// Publishes the status and refreshes the info (at the status period, and at exit).
    pub fn publish_status(&mut self, out: &mut dyn Outbox) {
        match json_text(&self.status()) {
            Ok(text) => out.publish(STATUS, text.as_bytes()),
            Err(_) => self.counters.status_encode_errors += 1,
        }
        self.refresh_info();
    }

    /// A supervisor command (an e-stop answers with a zero command at once).
    pub fn on_command(&mut self, now_ns: u64, command: &SupervisorCommand, out: &mut dyn Outbox) {
        let result = self.core.on_command(command, now_ns);
        if let Ok(Some(zero)) = &result {
            self.send(zero, out);
        }
        let answered = matches!(result, Ok(Some(_)));
        self.note(now_ns, BbEvent::Command(*command), result.is_ok(), answered);
    }

    /// A supervisor setpoint, used from the next step; the answer to the last state
    /// report steps the sample held for it.
    pub fn on_setpoint(&mut self, now_ns: u64, setpoint: &Setpoint, out: &mut dyn Outbox) {
        // Rejections are counted by the core.
        let accepted = self.core.on_setpoint(setpoint, now_ns).is_ok();
        self.note(now_ns, BbEvent::Setpoint(*setpoint), accepted, false);
        if self
            .held_for_answer
            .is_some_and(|held| held.setpoint_seq != self.core.setpoint_seq())
        {
            self.step_held_for_answer(now_ns, out);
        }
    }

    /// Steps the sample held for the supervisor's answer, if one is.
    fn step_held_for_answer(&mut self, now_ns: u64, out: &mut dyn Outbox) {
        if let Some(held) = self.held_for_answer.take() {
            self.step(now_ns, Ok(held.sample), out);
        }
    }

    /// Whether a sample waits for the supervisor's answer to the last state report.
    pub fn holds_sample_for_answer(&self) -> bool {
        self.held_for_answer.is_some()
    }

    /// A handle-sensor sample (the plant publishes a tick's before its sensor sample).
    pub fn on_interaction(&mut self, now_ns: u64, interaction: &InteractionSample) {
        // Rejections are counted by the core.
        let accepted = self.core.on_interaction(interaction, now_ns).is_ok();
        self.note(now_ns, BbEvent::Interaction(*interaction), accepted, false);
    }

    /// The bytes of a supervisor command (garbage is counted).
    pub fn on_command_payload(&mut self, now_ns: u64, payload: &[u8], out: &mut dyn Outbox) {
        match protocol::decode::<SupervisorCommand>(payload) {
            Ok(command) => self.on_command(now_ns, &command, out),
            Err(_) => self.counters.decode_errors.command += 1,
        }
    }

    /// The bytes of a setpoint (garbage is counted).
    pub fn on_setpoint_payload(&mut self, now_ns: u64, payload: &[u8], out: &mut dyn Outbox) {
        match protocol::decode::<Setpoint>(payload) {
            Ok(setpoint) => self.on_setpoint(now_ns, &setpoint, out),
            Err(_) => self.counters.decode_errors.setpoint += 1,
        }
    }

    /// The bytes of a handle-sensor sample (garbage is counted).
    pub fn on_interaction_payload(&mut self, now_ns: u64, payload: &[u8]) {
        match protocol::decode::<InteractionSample>(payload) {
            Ok(interaction) => self.on_interaction(now_ns, &interaction),
            Err(_) => self.counters.decode_errors.interaction += 1,
        }
    }

    /// Lockstep, setpoints from the supervisor: whether `sample`, about to be stepped,
    /// should first wait for the supervisor's answer to the last state report
    /// ([`SetpointAnswer`]): it is then held until [`Self::setpoint_seq`] changes.
    pub fn awaits_setpoint_answer(&self, sample: &SensorSample) -> bool {
        self.setpoint_answer.is_enabled()
            && self.core.is_next_sample(sample)
            && self.setpoint_answer.should_wait(self.core.setpoint_seq())
    }

    /// The supervisor setpoint in force.
    pub fn setpoint_seq(&self) -> Option<u64> {
        self.core.setpoint_seq()
    }

    /// The bytes of a sensor sample; see [`Self::on_sensor`].
    pub fn on_sensor_payload(&mut self, now_ns: u64, payload: &[u8], out: &mut dyn Outbox) -> bool {
        let delivered = protocol::decode::<SensorSample>(payload);
        self.on_sensor(now_ns, delivered, out)
    }

    /// A sensor sample as delivered (or the decoder's reason for rejecting it): the
    /// control step. Returns whether it was stepped at once and answered with a motor
    /// command (the first thing published), for the driver's answer time. A node that
    /// sheds late samples holds a late one instead (see [`NodeConfig::shed_late_samples`]).
    /// Ignored once the run has ended.
    pub fn on_sensor(
        &mut self,
        now_ns: u64,
        delivered: Result<SensorSample, WireError>,
        out: &mut dyn Outbox,
    ) -> bool {
        if self.ended.is_some() {
            return false;
        }
        // A newer sample ends the wait of one held for the supervisor's answer.
        self.step_held_for_answer(now_ns, out);
        if self.ended.is_some() {
            return false;
        }
        if let Ok(sample) = &delivered
            && self.awaits_setpoint_answer(sample)
        {
            self.held_for_answer = Some(HeldForAnswer {
                sample: *sample,
                until_ns: now_ns.saturating_add(SETPOINT_ANSWER_WAIT_NS),
                setpoint_seq: self.core.setpoint_seq(),
            });
            return false;
        }
        // Only samples the core would take go through the gate (and move its latency
        // reference): a foreign or replayed one must not.
        if let Ok(sample) = &delivered
            && self.core.is_next_sample(sample)
            && let Some(gate) = &mut self.late_gate
        {
            let (arrival, to_step) = gate.arrive(now_ns, sample.timestamp_ns, *sample);
            let (Arrival::StepNow { replaced } | Arrival::Held { replaced }) = arrival;
            if replaced {
                self.counters.sensor_skipped_late += 1;
            }
            return match to_step {
                Some(sample) => self.step(now_ns, Ok(sample), out),
                None => false,
            };
        }
        self.step(now_ns, delivered, out)
    }

    /// Whether a late sample is held for the next time-keeping visit (the driver hands
    /// in what is queued before it is stepped).
    pub fn holds_late_sample(&self) -> bool {
        self.late_gate.as_ref().is_some_and(LateGate::holds)
    }

    /// The time-keeping visit steps a late sample that nothing newer has replaced.
    pub fn step_late_held(&mut self, now_ns: u64, out: &mut dyn Outbox) {
        if self.ended.is_some() {
            return;
        }
        if let Some(sample) = self.late_gate.as_mut().and_then(LateGate::visit) {
            self.counters.sensor_stepped_late += 1;
            self.step(now_ns, Ok(sample), out);
        }
    }

    fn step(
        &mut self,
        now_ns: u64,
        delivered: Result<SensorSample, WireError>,
        out: &mut dyn Outbox,
    ) -> bool {
        match delivered {
            Ok(sample) => {
                if self.setpoint_answer.is_enabled() && self.core.is_next_sample(&sample) {
                    // Whether the last report was answered decides whether the next is
                    // waited for.
                    self.setpoint_answer.on_step(self.core.setpoint_seq());
                }
                let stepped = self.core.on_sensor(&sample, now_ns);
                if let Ok(command) = &stepped {
                    // The command first (latency), then the state of this sample.
                    self.send(command, out);
                }
                let ok = stepped.is_ok();
                self.note(now_ns, BbEvent::Sensor(sample), ok, ok);
                if ok && self.state_cadence.on_stepped(sample.tick) {
                    self.publish_state(out);
                    self.setpoint_answer.on_report(self.core.setpoint_seq());
                }
                if self
                    .max_samples
                    .is_some_and(|max| self.core.counters().samples >= max)
                {
                    self.ended = Some(End::MaxSamples);
                }
                ok
            }
            Err(e) => {
                self.counters.decode_errors.sensor += 1;
                if matches!(e, WireError::NonFinite { .. }) {
                    let zero = self.core.on_sensor_not_finite(now_ns);
                    if let Some(zero) = &zero {
                        self.send(zero, out);
                    }
                    self.note(now_ns, BbEvent::SensorNotFinite, true, zero.is_some());
                }
                false
            }
        }
    }

    /// The end of `--duration`, checked at `now_ns` (the driver checks before each pass
    /// of its loop).
    pub fn check_end(&mut self, now_ns: u64) -> Option<End> {
        if self.ended.is_none() && self.deadline_ns.is_some_and(|d| now_ns >= d) {
            self.ended = Some(End::Duration);
        }
        self.ended
    }

    /// The clock's part: the core's deadlines (stale sensor and setpoints, timeouts), an
    /// immediate report of a fault latched without a sample, and the status when due.
    pub fn keep_time(&mut self, now_ns: u64, out: &mut dyn Outbox) {
        self.last_keep_ns = now_ns;
        let latched_before = self.core.faults_latched();
        let zero = self.core.on_tick(now_ns);
        if let Some(zero) = &zero {
            self.send(zero, out);
        }
        self.note(now_ns, BbEvent::Tick, true, zero.is_some());
        // State reports normally follow samples. A fault latched with no sample (the
        // sensor link gone while the supervisor's is up) is reported at once, so the
        // supervisor says why the joint stopped rather than only that it went quiet. Not
        // in lockstep, whose supervisor gate counts one report per tick.
        if self.core.faults_latched() != latched_before
            && self.core.params().timing == Pacing::RealTime
        {
            self.publish_state(out);
        }
        if now_ns >= self.next_status_ns {
            self.next_status_ns = now_ns.saturating_add(self.status_interval_ns);
            self.publish_status(out);
        }
    }

    /// Installs an accepted retune between two steps (bumpless, see
    /// [`AgentCore::install`]); returns the info with the new gains (the designer answers
    /// the query with it).
    pub fn install(&mut self, now_ns: u64, candidate: Candidate) -> AgentInfo {
        self.core.install(candidate);
        let tuning = self.core.design_inputs().tuning;
        self.note(now_ns, BbEvent::Retune(tuning), true, false);
        // The info queryable shows the new gains at once.
        let info = self.info();
        if let Ok(text) = json_text(&info) {
            self.info_text = text;
            self.info_refreshed = true;
        }
        info
    }

    /// At exit: leave the plant with zero torque, not the last command held. The driver
    /// then finishes the black box's last dump and publishes the last status
    /// ([`Self::publish_status`]).
    pub fn on_exit(&mut self, now_ns: u64, out: &mut dyn Outbox) {
        let zero = self.core.on_exit(now_ns);
        if let Some(zero) = &zero {
            self.send(zero, out);
        }
        self.note(now_ns, BbEvent::Exit, true, zero.is_some());
    }

    /// A tune query handled by the node itself: designing is too heavy for the control
    /// step, so it is refused here; a driver hands tune queries to a [`TuneDesk`] on a
    /// thread of its own.
    fn refuse_tune_here(&self, payload: &[u8]) -> TuneReply {
        let reason = match protocol::decode::<protocol::TuneRequest>(payload) {
            Err(e) => format!("malformed request: {e}"),
            Ok(_) => {
                "retunes are designed off the control step: this driver has no designer".to_owned()
            }
        };
        TuneDesk::new(&self.core).refused(reason)
    }
}

impl Node for AgentNode {
    fn declarations(&self) -> Declarations {
        let publication = |key: &str, traffic, encoding| Publication {
            key: key.to_owned(),
            traffic,
            encoding,
        };
        let mut subscriptions = vec![
            self.keys.sensor.clone(),
            self.keys.setpoint.clone(),
            self.supervisor_command_key.clone(),
        ];
        if self.core.params().shaping.needs_interaction_sensor() {
            subscriptions.push(self.keys.interaction.clone());
        }
        let mut queryables = vec![self.keys.info.clone(), self.keys.tune.clone()];
        if self.recorder.is_some() {
            queryables.push(self.keys.blackbox.clone());
        }
        Declarations {
            publications: vec![
                publication(&self.keys.command, Traffic::Control, PayloadEncoding::Wire),
                publication(&self.keys.state, Traffic::Telemetry, PayloadEncoding::Wire),
                publication(&self.keys.status, Traffic::Telemetry, PayloadEncoding::Json),
            ],
            subscriptions,
            watched_tokens: vec![self.alive_plant_key.clone()],
            token: Some(self.keys.alive.clone()),
            queryables,
            watch_matching: Vec::new(),
            // In lockstep the plant starts on the tokens, and a state report sent before
            // the supervisor's route exists is lost: the supervisor then waits for it,
            // and the plant for the supervisor, until their timeouts.
            announce_after: if self.core.params().timing == Pacing::Lockstep
                && self.core.params().setpoint == SetpointSource::Supervisor
            {
                vec![STATE]
            } else {
                Vec::new()
            },
        }
    }

    fn handle(&mut self, now_ns: u64, input: Input<'_>, out: &mut dyn Outbox) {
        match input {
            Input::Message {
                subscription,
                payload,
                ..
            } => match subscription {
                SENSOR => {
                    self.on_sensor_payload(now_ns, payload, out);
                }
                SETPOINT => self.on_setpoint_payload(now_ns, payload, out),
                SUPERVISOR_COMMAND => self.on_command_payload(now_ns, payload, out),
                INTERACTION => self.on_interaction_payload(now_ns, payload),
                _ => {}
            },
            Input::Token { key, alive } => {
                if key == self.alive_plant_key {
                    self.plant_alive = Some(alive);
                }
            }
            Input::Query {
                queryable,
                id,
                payload,
            } => self.answer_query(queryable, id, payload, out),
            Input::Wake => {
                if self.check_end(now_ns).is_some() {
                    return;
                }
                if self
                    .held_for_answer
                    .is_some_and(|held| now_ns >= held.until_ns)
                {
                    self.step_held_for_answer(now_ns, out);
                }
                self.step_late_held(now_ns, out);
                self.keep_time(now_ns, out);
            }
            Input::Matching { .. } => {}
        }
        self.flush_info(out);
    }

    fn next_wake_ns(&self) -> Option<u64> {
        if self.ended.is_some() {
            return None;
        }
        // Stale checks once a period, the status when due, the end of the run, the end
        // of a wait for the supervisor's answer.
        let next = (self.last_keep_ns.saturating_add(self.period_ns)).min(self.next_status_ns);
        let next = self.deadline_ns.map_or(next, |d| next.min(d));
        Some(self.held_for_answer.map_or(next, |h| next.min(h.until_ns)))
    }

    /// The end of the run: zero torque, the last status.
    fn stop(&mut self, now_ns: u64, out: &mut dyn Outbox) {
        self.on_exit(now_ns, out);
        self.publish_status(out);
        self.flush_info(out);
    }

    fn finished(&self) -> bool {
        self.ended.is_some()
    }
}

impl AgentNode {
    fn answer_query(
        &mut self,
        queryable: QueryableId,
        id: QueryId,
        payload: &[u8],
        out: &mut dyn Outbox,
    ) {
        match queryable {
            INFO => out.reply(id, self.info_text.as_bytes()),
            TUNE => {
                if let Ok(text) = json_text(&self.refuse_tune_here(payload)) {
                    out.reply(id, text.as_bytes());
                }
            }
            // The dump is taken here; the file, and so the answer, is the driver's
            // writer's (it answers with where it wrote it).
            BLACKBOX => {
                if let Some(recorder) = &mut self.recorder {
                    recorder.request();
                }
            }
            _ => {}
        }
    }
}
