//! The plant process's logic as a sans-IO node ([`protocol::node::Node`]): the run of a
//! scenario's [`Plant`] against the joint agents, fed the agents' commands, the
//! supervisor's ticks, liveliness tokens and its clock's wake-ups, writing the samples,
//! truth and status it sends into an [`Outbox`]. No thread, socket, clock, file or zenoh:
//! `sim-plant run` (`sim-plant/process`) drives it on Zenoh, tests drive it in memory
//! (`tests/node.rs`).
//!
//! A run: waiting for every joint's agent (its token `<prefix>/alive/<J>`, and, when the
//! driver reports them, a subscriber on its sensor key) and, with the supervisor in the
//! gate, the supervisor's token, for at most `wait_for_agents_ms`; in real time, until
//! they have all been there for `start_settle_ms` (their own start-up, links and first
//! routes finishes before the first tick rather than starving it); then tick by tick:
//! publish each joint's samples of tick `n`, collect the commands answering it in the
//! [`TickGate`] (and the supervisor's [`SupervisorGate`]), step to `n + 1` with the torque
//! each joint holds. Lockstep steps once every living joint has answered (and the
//! supervisor, on its gated ticks), or at the tick's timeout counting misses; real time
//! steps at each period's deadline, `start + n * period`, with whatever has arrived.
//!
//! The samples after a step are published on the next [`Input::Wake`], which the node
//! asks for at once ([`Node::next_wake_ns`] is the step's time): their timestamp must be
//! read after the step (up to about 90 us on the arm), since the loop latency is measured
//! from it. Within a tick the order is today's process's: the handle sensor's
//! interaction samples, every joint's sensor sample, then the truth.
//!
//! The status goes out at its period (in lockstep and while waiting on a wake of its
//! own, in real time after a step, as the process always did); the info answer is set
//! as the standing answer of [`INFO`] ([`Outbox::set_answer`]) with each refresh, so a
//! driver can answer queries off its loop.
//! Things worth a line on the console come out as [`Notice`]s.

use std::fmt;

use protocol::keys::SUPERVISOR_PROCESS;
use protocol::node::{
    Declarations, Input, Node, Outbox, PayloadEncoding, Publication, PublicationId, QueryableId,
    SubscriptionId, Traffic,
};
use protocol::status::LinkSecurity;
use protocol::status::plant::{InputCounters, PlantInfo, PlantStatus, RunState, RunSummary};
use protocol::{Encoder, JointId, JointLeaf, Keys, MotorCommand, Pacing, SupervisorTick};
use protocol::{InteractionSample, WireError};
use thiserror::Error;

use crate::error::PlantError;
use crate::gate::{TickGate, WatchdogChange};
use crate::handle::HandleSensor;
use crate::latency::LatencyHistogram;
use crate::messages::{Stamp, sensor_message, truth_message};
use crate::plant::PlantSample;
use crate::scenario::Scenario;
use crate::status::{StatusInputs, StopReason, build_status};
use crate::supervisor_gate::{Liveness, SupervisorGate};
use crate::trace::{self, TraceRow};

/// Real time: how long every agent (and the supervisor) must have been there before
/// tick 0, by default. Measured on a 2-core machine, a secured start's links, routes and
/// handshakes starved the plant's first ticks for up to 0.1 s after the last token; 250
/// ms was enough there (docs/findings.md), this leaves room for a slower machine.
pub const START_SETTLE_MS: u64 = 500;

/// How often the info answer is refreshed when the status is not published.
const INFO_REFRESH_NS: u64 = 100_000_000;

/// The subscription of every joint's motor command (`<prefix>/*/command`).
pub const COMMANDS: SubscriptionId = SubscriptionId(0);
/// The subscription of the supervisor's lockstep ticks, with the supervisor in the gate.
pub const SUPERVISOR_TICKS: SubscriptionId = SubscriptionId(1);
/// The info queryable, `<prefix>/plant/info`.
pub const INFO: QueryableId = QueryableId(0);

/// What a run is: the scenario, the joints, the pacing and the flags of `sim-plant run`.
#[derive(Debug)]
pub struct PlantSettings {
    pub keys: Keys,
    pub scenario: Scenario,
    /// The scenario's joints, in the plant's command order.
    pub joints: Vec<JointId>,
    pub pacing: Pacing,
    pub period_s: f64,
    /// Steps to take ([`crate::planned_ticks`]) and which limit that is.
    pub ticks_planned: u64,
    pub limit: StopReason,
    /// Lockstep: how long a tick waits for its commands (and the supervisor's tick).
    pub lockstep_timeout_ms: u64,
    /// The drive's watchdog: ticks without a fresh command after which a joint's torque
    /// is zero ([`crate::gate`], default [`crate::DRIVE_WATCHDOG_TICKS`]; at least 1).
    pub drive_watchdog_ticks: u64,
    /// How long to wait for the agents (and the supervisor) before tick 0.
    pub wait_for_agents_ms: u64,
    /// Real time: how long every agent (and the supervisor) must have been there before
    /// tick 0 ([`crate::START_SETTLE_MS`] in the process; 0: at once). Lockstep: ignored,
    /// its ticks wait for every command anyway.
    pub start_settle_ms: u64,
    /// `--supervisor-every` (lockstep only; ignored in real time).
    pub supervisor_every: u64,
    /// Ground truth every N ticks (0: never).
    pub truth_every: u64,
    /// Status rate (0: none published; the info answer is still refreshed).
    pub status_hz: f64,
    /// The plant's noise seed (the handle sensors' streams derive from it).
    pub seed: u64,
    pub handle_sensor_noise_nm: f64,
    /// Where the sensor sequence numbers start (the process takes the wall clock, so a
    /// restarted plant's samples are newer than its predecessor's).
    pub sequence_base: u64,
    /// Whether to wait, before tick 0, for the driver to report a subscriber on every
    /// sensor key ([`PlantNode::set_sensor_subscribed`]): over Zenoh an agent may declare
    /// its token before its subscriber, and a tick-0 sample sent in between is lost.
    pub wait_for_subscribers: bool,
    /// Keep each step's [`TraceRow`]s for the driver ([`PlantNode::take_trace_rows`]).
    pub trace: bool,
}

/// Why a run failed: the node is then finished and sends nothing more.
#[derive(Debug, Error)]
pub enum RunError {
    #[error("after waiting {waited_ms} ms for {subject}: {problems}")]
    NoAgents {
        waited_ms: u64,
        subject: &'static str,
        problems: String,
    },
    #[error("encoding {joint}'s {what} at tick {tick}")]
    Encode {
        what: &'static str,
        joint: JointId,
        tick: u64,
        #[source]
        source: WireError,
    },
    #[error("stepping the plant")]
    Step(#[source] PlantError),
    #[error("serialising the {what}")]
    Json {
        what: &'static str,
        #[source]
        source: serde_json::Error,
    },
}

/// Something the process says on its console (with `warning: ` when
/// [`Notice::is_warning`]).
#[derive(Debug, Clone, PartialEq)]
pub enum Notice {
    /// Every agent (and the supervisor) is there: tick 0 follows after the start settle.
    Settling { settle_ms: u64 },
    /// Every agent is there: tick 0 is out.
    Started {
        scenario: &'static str,
        mode: Pacing,
        ticks_planned: u64,
        period_s: f64,
        joints: String,
        supervisor_every: u64,
    },
    /// The first undecodable motor command (the rest are only counted).
    UndecodableCommand(WireError),
    /// The first undecodable supervisor tick (the rest are only counted).
    UndecodableSupervisorTick { key: String, error: WireError },
    /// The first gated tick stepped on the timeout without the supervisor's tick.
    SupervisorMiss { tick: u64, timeout_ms: u64 },
    /// The supervisor's token went for the first time while the run still needs it.
    SupervisorGone { tick: u64, key: String },
    /// The supervisor's token went after the run's last gated tick (`--until-tick`).
    SupervisorLeft { tick: u64 },
    /// The supervisor's token came back after a loss.
    SupervisorBack { tick: u64 },
    /// The drive's watchdog zeroed a joint's torque: no fresh command for its ticks.
    /// Said at most once a second of plant time per joint (a starved agent trips its
    /// drive again and again, and a console line each would flood the log); the trips
    /// in between are counted in `unsaid_trips` and in the status.
    WatchdogTripped {
        joint: JointId,
        tick: u64,
        quiet_ticks: u64,
        /// Trips of this joint since the last one said.
        unsaid_trips: u64,
    },
    /// A fresh command re-armed a joint's drive after a trip that was said.
    WatchdogRearmed {
        joint: JointId,
        tick: u64,
        quiet_ticks: u64,
    },
}

/// The console's record of one joint's watchdog trips ([`Notice::WatchdogTripped`]).
#[derive(Debug, Clone, Copy, Default)]
struct WatchdogSaid {
    /// The tick of the last trip said.
    last_tick: Option<u64>,
    /// Trips since then, not said.
    unsaid_trips: u64,
    /// The latest trip was said (so its re-arm is said too).
    trip_said: bool,
}

impl Notice {
    pub fn is_warning(&self) -> bool {
        !matches!(
            self,
            Notice::Started { .. }
                | Notice::Settling { .. }
                | Notice::SupervisorLeft { .. }
                | Notice::SupervisorBack { .. }
                | Notice::WatchdogRearmed { .. }
        )
    }
}

impl fmt::Display for Notice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Notice::Settling { settle_ms } => write!(
                f,
                "every joint's agent is here: tick 0 in {settle_ms} ms, once the processes' \
                 start-up has settled"
            ),
            Notice::Started {
                scenario,
                mode,
                ticks_planned,
                period_s,
                joints,
                supervisor_every,
            } => {
                write!(
                    f,
                    "{scenario} in {mode} mode: {ticks_planned} ticks of {period_s} s for {joints}"
                )?;
                if *supervisor_every > 0 {
                    write!(
                        f,
                        ", waiting for the supervisor every {supervisor_every} ticks"
                    )?;
                }
                Ok(())
            }
            Notice::UndecodableCommand(error) => write!(
                f,
                "undecodable motor command (counted; further ones silently): {error}"
            ),
            Notice::UndecodableSupervisorTick { key, error } => write!(
                f,
                "undecodable SupervisorTick on {key} (counted; further ones silently): {error}"
            ),
            Notice::SupervisorMiss { tick, timeout_ms } => write!(
                f,
                "no SupervisorTick for tick {tick} within {timeout_ms} ms: stepped without it \
                 (a supervisor miss; further ones are counted silently)"
            ),
            Notice::SupervisorGone { tick, key } => write!(
                f,
                "the supervisor's liveliness token {key} is gone at tick {tick}: no longer \
                 waiting for its ticks while it is (they count as supervisor misses)"
            ),
            Notice::SupervisorLeft { tick } => write!(
                f,
                "the supervisor's liveliness token is gone at tick {tick}, after the run's \
                 last tick it gates"
            ),
            Notice::SupervisorBack { tick } => write!(
                f,
                "the supervisor's liveliness token is back at tick {tick}: waiting for its \
                 ticks again"
            ),
            Notice::WatchdogTripped {
                joint,
                tick,
                quiet_ticks,
                unsaid_trips,
            } => {
                write!(
                    f,
                    "drive watchdog: no fresh command for {joint} in {quiet_ticks} ticks: its \
                     torque is zero from tick {tick}"
                )?;
                if *unsaid_trips > 0 {
                    write!(f, " ({unsaid_trips} more trips since the last said)")?;
                }
                Ok(())
            }
            Notice::WatchdogRearmed {
                joint,
                tick,
                quiet_ticks,
            } => write!(
                f,
                "drive watchdog: {joint}'s commands are back at tick {tick} after \
                 {quiet_ticks} quiet ticks: applied again"
            ),
        }
    }
}

/// Where each of the node's publications is in [`Declarations::publications`]: per joint
/// its sensor then its truth, then the handle sensors' interaction keys, then the status
/// (the order the process has always declared them in).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlantPublications {
    pub sensor: Vec<PublicationId>,
    pub truth: Vec<PublicationId>,
    /// Empty unless the scenario has a handle sensor.
    pub interaction: Vec<PublicationId>,
    pub status: PublicationId,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// Nothing handled yet: the first input starts the wait for the agents.
    Created,
    Waiting {
        deadline_ns: u64,
    },
    Running,
    /// Every planned tick stepped.
    Completed,
    /// A [`RunError`]; see [`PlantNode::take_error`].
    Failed,
    /// [`PlantNode::finish`] was called.
    Finished,
}

/// The plant process's node (module documentation).
#[derive(Debug)]
pub struct PlantNode {
    keys: Keys,
    supervisor_command_key: String,
    scenario: Scenario,
    joints: Vec<JointId>,
    actuated: Vec<usize>,
    mode: Pacing,
    period_s: f64,
    period_ns: u64,
    ticks_planned: u64,
    limit: StopReason,
    lockstep_timeout_ms: u64,
    wait_for_agents_ms: u64,
    /// Real time: how long everyone must be there before tick 0 (0 in lockstep).
    start_settle_ns: u64,
    /// Since when every agent (and the supervisor) has been there, while waiting.
    present_since_ns: Option<u64>,
    truth_every: u64,
    publish_status: bool,
    refresh_every_ns: u64,
    seed: u64,
    publications: PlantPublications,

    gate: TickGate,
    supervisor: SupervisorGate,
    handle_sensors: Vec<HandleSensor>,
    /// Agents holding their token, by [`JointId::index`].
    alive: Vec<bool>,
    /// Per joint (by index): what the console was last told of its drive's watchdog.
    watchdog_said: Vec<WatchdogSaid>,
    /// Per joint: something subscribes to its sensor key (as the driver last said).
    subscribed: Vec<bool>,
    /// Tick 0 waits for a subscriber on every sensor key ([`Input::Matching`]).
    wait_for_subscribers: bool,
    latency: LatencyHistogram,
    lateness: LatencyHistogram,
    overruns: u64,
    input: InputCounters,
    warned_undecodable: bool,
    warned_malformed_tick: bool,
    warned_supervisor_miss: bool,
    sensor_seq: Vec<u64>,
    truth_seq: Vec<u64>,
    interaction_seq: Vec<u64>,
    encoder: Encoder,

    trace: bool,
    /// The sample of the tick being stepped, kept for the trace row.
    before: PlantSample,
    trace_pending: bool,

    phase: Phase,
    /// Every planned tick was stepped (kept through [`PlantNode::finish`]).
    completed: bool,
    state: RunState,
    /// Steps taken: the open tick, or the next one to open.
    stepped: u64,
    run_start_ns: Option<u64>,
    next_refresh_ns: u64,
    /// Lockstep: when the open tick steps without its answers.
    tick_deadline_ns: u64,
    /// Set by a step: the next tick's samples go out on the next wake.
    samples_due_ns: Option<u64>,

    status_json: Vec<u8>,
    info_json: String,
    /// How the driver's links are protected, for the status.
    links: Option<LinkSecurity>,
    notices: Vec<Notice>,
    error: Option<RunError>,
}

impl PlantNode {
    /// A node for one run; it starts waiting for the agents on its first input.
    pub fn new(settings: PlantSettings) -> Result<Self, PlantError> {
        let PlantSettings {
            keys,
            scenario,
            joints,
            pacing,
            period_s,
            ticks_planned,
            limit,
            lockstep_timeout_ms,
            drive_watchdog_ticks,
            wait_for_agents_ms,
            start_settle_ms,
            supervisor_every,
            truth_every,
            status_hz,
            seed,
            handle_sensor_noise_nm,
            sequence_base,
            wait_for_subscribers,
            trace,
        } = settings;
        let n = joints.len();
        // The rig's handle sensor, one per joint, each with its own noise stream (the rig
        // has one joint, whose stream is the one the studies' runs use).
        let handle_sensors = if scenario.handle_sensor {
            (0..n)
                .map(|i| HandleSensor::new(handle_sensor_noise_nm, seed.wrapping_add(i as u64)))
                .collect::<Result<Vec<_>, _>>()
                .map_err(|e| PlantError::value("--handle-sensor-noise-nm", e))?
        } else {
            Vec::new()
        };
        let publications = PlantPublications {
            sensor: (0..n).map(|i| PublicationId(2 * i)).collect(),
            truth: (0..n).map(|i| PublicationId(2 * i + 1)).collect(),
            interaction: (0..handle_sensors.len())
                .map(|i| PublicationId(2 * n + i))
                .collect(),
            status: PublicationId(2 * n + handle_sensors.len()),
        };
        let publish_status = status_hz > 0.0;
        let refresh_every_ns = if publish_status {
            duration_ns(1.0 / status_hz)
        } else {
            INFO_REFRESH_NS
        };
        // The supervisor joins the gate in lockstep only; real time never waits.
        let supervisor_every = match pacing {
            Pacing::Lockstep => supervisor_every,
            Pacing::RealTime => 0,
        };
        Ok(Self {
            supervisor_command_key: keys.supervisor_command(),
            keys,
            actuated: scenario.plant.actuated_joints().to_vec(),
            before: scenario.plant.sample().clone(),
            gate: TickGate::new(pacing, &joints).with_watchdog(drive_watchdog_ticks),
            supervisor: SupervisorGate::new(supervisor_every),
            scenario,
            mode: pacing,
            period_s,
            period_ns: duration_ns(period_s),
            ticks_planned,
            limit,
            lockstep_timeout_ms,
            wait_for_agents_ms,
            start_settle_ns: match pacing {
                Pacing::RealTime => ms_to_ns(start_settle_ms),
                Pacing::Lockstep => 0,
            },
            present_since_ns: None,
            truth_every,
            publish_status,
            refresh_every_ns,
            seed,
            publications,
            handle_sensors,
            alive: vec![false; usize::from(JointId::MAX)],
            watchdog_said: vec![WatchdogSaid::default(); usize::from(JointId::MAX)],
            subscribed: vec![!wait_for_subscribers; n],
            wait_for_subscribers,
            latency: LatencyHistogram::new(),
            lateness: LatencyHistogram::new(),
            overruns: 0,
            input: InputCounters::default(),
            warned_undecodable: false,
            warned_malformed_tick: false,
            warned_supervisor_miss: false,
            sensor_seq: vec![sequence_base; n],
            truth_seq: vec![0; n],
            interaction_seq: vec![0; n],
            encoder: Encoder::new(),
            trace,
            trace_pending: false,
            phase: Phase::Created,
            completed: false,
            state: RunState::WaitingForAgents,
            stepped: 0,
            run_start_ns: None,
            next_refresh_ns: 0,
            tick_deadline_ns: 0,
            samples_due_ns: None,
            status_json: Vec::with_capacity(4096),
            links: None,
            info_json: String::from("{}"),
            notices: Vec::with_capacity(8),
            error: None,
            joints,
        })
    }

    pub fn publications(&self) -> &PlantPublications {
        &self.publications
    }

    pub fn joints(&self) -> &[JointId] {
        &self.joints
    }

    pub fn mode(&self) -> Pacing {
        self.mode
    }

    pub fn state(&self) -> RunState {
        self.state
    }

    /// Whether the node still waits for its agents (before tick 0).
    pub fn is_waiting(&self) -> bool {
        matches!(self.phase, Phase::Created | Phase::Waiting { .. })
    }

    /// Whether the ticks are being stepped (the driver paces real-time wakes closely).
    pub fn is_running(&self) -> bool {
        self.phase == Phase::Running
    }

    /// Steps taken so far.
    pub fn ticks_stepped(&self) -> u64 {
        self.stepped
    }

    pub fn ticks_planned(&self) -> u64 {
        self.ticks_planned
    }

    pub fn gate(&self) -> &TickGate {
        &self.gate
    }

    pub fn supervisor_gate(&self) -> &SupervisorGate {
        &self.supervisor
    }

    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// Why the run ends (or would end now): its limit once every planned tick is
    /// stepped, otherwise a signal (the driver stopped it).
    pub fn stop_reason(&self) -> StopReason {
        if self.completed() {
            self.limit
        } else {
            StopReason::Signal
        }
    }

    fn completed(&self) -> bool {
        self.completed
    }

    /// The error that ended the run, once.
    pub fn take_error(&mut self) -> Option<RunError> {
        self.error.take()
    }

    /// The latest info answer (JSON), refreshed with the status.
    pub fn info_json(&self) -> &str {
        &self.info_json
    }

    /// What to say on the console since the last call.
    pub fn drain_notices(&mut self) -> std::vec::Drain<'_, Notice> {
        self.notices.drain(..)
    }

    /// The driver's count of inputs it dropped because its queue was full (reported in
    /// the status as `queue_overflow`).
    pub fn set_queue_overflow(&mut self, dropped: u64) {
        self.input.queue_overflow = dropped;
    }

    /// The trace rows of the step just taken, once (with [`PlantSettings::trace`]):
    /// take them before the next input, which may step again.
    pub fn take_trace_rows(&mut self) -> Option<impl Iterator<Item = TraceRow> + '_> {
        if !std::mem::take(&mut self.trace_pending) {
            return None;
        }
        Some(trace::rows(
            self.period_s,
            &self.joints,
            &self.actuated,
            &self.before,
            self.scenario.plant.sample(),
        ))
    }

    /// Whether something subscribes to joint `index`'s sensor key (the driver asks its
    /// transport; only waited for with [`PlantSettings::wait_for_subscribers`]).
    pub fn set_sensor_subscribed(
        &mut self,
        now_ns: u64,
        index: usize,
        subscribed: bool,
        out: &mut dyn Outbox,
    ) {
        self.begin_if_new(now_ns, out);
        if let Some(flag) = self.subscribed.get_mut(index) {
            *flag = subscribed;
        }
        if self.is_waiting() {
            self.try_start(now_ns, out);
        }
    }

    /// The run is over (its ticks done, or the driver stops it): publishes the final
    /// status (`state: finished`) and refreshes the info answer.
    pub fn finish(&mut self, now_ns: u64, out: &mut dyn Outbox) {
        if matches!(self.phase, Phase::Failed | Phase::Finished) {
            return;
        }
        self.phase = Phase::Finished;
        self.state = RunState::Finished;
        self.refresh(now_ns, out);
    }

    /// The run's summary at `now_ns`, with the rows the driver wrote to its trace.
    pub fn summary(&self, now_ns: u64, trace_rows: Option<u64>) -> RunSummary {
        RunSummary::from_status(
            self.status(now_ns),
            self.seed,
            self.stop_reason(),
            trace_rows,
        )
    }

    /// How the driver's links are protected: said in every status from now on.
    pub fn set_links(&mut self, links: LinkSecurity) {
        self.links = Some(links);
    }

    /// The status document at `now_ns`.
    pub fn status(&self, now_ns: u64) -> PlantStatus {
        let status = build_status(&StatusInputs {
            state: self.state,
            scenario: self.scenario.name,
            period_s: self.period_s,
            ticks_planned: self.ticks_planned,
            wall_s: self
                .run_start_ns
                .map_or(0.0, |start| now_ns.saturating_sub(start) as f64 / 1e9),
            gate: &self.gate,
            sample: self.scenario.plant.sample(),
            actuated: &self.actuated,
            input: self.input,
            latency: &self.latency,
            lateness: Some(&self.lateness),
            overruns: self.overruns,
            supervisor: self.supervisor.report(),
        });
        PlantStatus {
            links: self.links,
            ..status
        }
    }

    fn is_alive(&self, joint: JointId) -> bool {
        self.alive.get(joint.index()).copied().unwrap_or(false)
    }

    fn fail(&mut self, error: RunError) {
        self.error = Some(error);
        self.phase = Phase::Failed;
        self.samples_due_ns = None;
    }

    fn begin_if_new(&mut self, now_ns: u64, out: &mut dyn Outbox) {
        if self.phase == Phase::Created {
            self.phase = Phase::Waiting {
                deadline_ns: now_ns.saturating_add(ms_to_ns(self.wait_for_agents_ms)),
            };
            self.refresh(now_ns, out);
        }
    }

    /// A motor command on `key`, received at `now_ns`.
    fn on_command(&mut self, now_ns: u64, key: &str, payload: &[u8]) {
        // `<prefix>/*/command` also matches the supervisor's `<prefix>/supervisor/command`
        // (its e-stop and reset, for the agents): not a motor command, and not bad input.
        if key == self.supervisor_command_key {
            return;
        }
        let command = match protocol::decode::<MotorCommand>(payload) {
            Ok(command) => command,
            Err(error) => {
                self.input.undecodable += 1;
                if !self.warned_undecodable {
                    self.warned_undecodable = true;
                    self.notices.push(Notice::UndecodableCommand(error));
                }
                return;
            }
        };
        if self.keys.joint_of(key) != Some(command.joint) {
            self.input.key_mismatch += 1;
            return;
        }
        let verdict = self.gate.offer(&command);
        // Only our own samples' timestamps are on our clock.
        if verdict.answers_our_sample() && command.sensor_timestamp_ns <= now_ns {
            self.latency.record_ns(now_ns - command.sensor_timestamp_ns);
        }
    }

    fn on_supervisor_tick(&mut self, payload: &[u8]) {
        match protocol::decode::<SupervisorTick>(payload) {
            // Late, duplicate and ahead answers are counted by the gate.
            Ok(ack) => {
                self.supervisor.offer(&ack);
            }
            Err(error) => {
                self.supervisor.count_malformed();
                if !self.warned_malformed_tick {
                    self.warned_malformed_tick = true;
                    self.notices.push(Notice::UndecodableSupervisorTick {
                        key: self.keys.supervisor_tick(),
                        error,
                    });
                }
            }
        }
    }

    fn on_token(&mut self, key: &str, alive: bool) {
        if let Some(joint) = self.keys.joint_of(key) {
            if let Some(flag) = self.alive.get_mut(joint.index()) {
                *flag = alive;
            }
        } else if self.keys.parse_alive(key) == Some(SUPERVISOR_PROCESS)
            && self.supervisor.is_enabled()
        {
            let tick = self.scenario.plant.sample().step_index;
            match self.supervisor.set_alive(alive) {
                // A supervisor run to the plant's last gated tick (`--until-tick`) leaves.
                Some(Liveness::Lost { first: true })
                    if !self.supervisor.awaits_more_before(self.ticks_planned) =>
                {
                    self.notices.push(Notice::SupervisorLeft { tick });
                }
                Some(Liveness::Lost { first: true }) => {
                    self.notices.push(Notice::SupervisorGone {
                        tick,
                        key: self.keys.alive_supervisor(),
                    });
                }
                Some(Liveness::Returned) => self.notices.push(Notice::SupervisorBack { tick }),
                Some(Liveness::Appeared | Liveness::Lost { first: false }) | None => {}
            }
        }
    }

    /// After a message or a token: what the phase makes of it.
    fn after_input(&mut self, now_ns: u64, out: &mut dyn Outbox) {
        match self.phase {
            Phase::Waiting { .. } => {
                self.maybe_refresh(now_ns, out);
                self.try_start(now_ns, out);
            }
            Phase::Running if self.mode == Pacing::Lockstep => {
                self.maybe_refresh(now_ns, out);
                if self.lockstep_ready() {
                    self.step(now_ns, out);
                }
            }
            _ => {}
        }
    }

    fn on_wake(&mut self, now_ns: u64, out: &mut dyn Outbox) {
        match self.phase {
            Phase::Waiting { deadline_ns } => {
                self.try_start(now_ns, out);
                if self.is_waiting() && self.present_since_ns.is_none() && now_ns >= deadline_ns {
                    let error = self.no_agents_error();
                    self.fail(error);
                } else if self.is_waiting() {
                    self.maybe_refresh(now_ns, out);
                }
            }
            Phase::Running => {
                if self.samples_due_ns.is_some_and(|due| now_ns >= due) {
                    self.samples_due_ns = None;
                    self.open_tick(now_ns, out);
                    return;
                }
                match self.mode {
                    Pacing::Lockstep => {
                        if self.lockstep_ready() {
                            self.step(now_ns, out);
                        } else if self.gate.open_tick().is_some() && now_ns >= self.tick_deadline_ns
                        {
                            if self.supervisor.is_waiting() && !self.warned_supervisor_miss {
                                self.warned_supervisor_miss = true;
                                self.notices.push(Notice::SupervisorMiss {
                                    tick: self.stepped,
                                    timeout_ms: self.lockstep_timeout_ms,
                                });
                            }
                            self.step(now_ns, out);
                        } else {
                            self.maybe_refresh(now_ns, out);
                        }
                    }
                    Pacing::RealTime => {
                        let deadline_ns = self.real_time_deadline_ns(self.stepped + 1);
                        if now_ns >= deadline_ns {
                            let late_ns = now_ns - deadline_ns;
                            self.lateness.record_ns(late_ns);
                            if late_ns > self.period_ns {
                                self.overruns += 1;
                            }
                            self.step(now_ns, out);
                        }
                    }
                }
            }
            Phase::Created | Phase::Completed | Phase::Failed | Phase::Finished => {}
        }
    }

    fn try_start(&mut self, now_ns: u64, out: &mut dyn Outbox) {
        let tokens = self.joints.iter().all(|&joint| self.is_alive(joint));
        let subscribers = self.subscribed.iter().all(|&s| s);
        let no_supervisor = self.supervisor.is_enabled() && !self.supervisor.is_alive();
        if !(tokens && subscribers && !no_supervisor) {
            // Someone left while settling: the settle starts again when all are back.
            if self.present_since_ns.take().is_some() {
                self.state = RunState::WaitingForAgents;
            }
            return;
        }
        let since_ns = match self.present_since_ns {
            Some(since_ns) => since_ns,
            None => {
                self.present_since_ns = Some(now_ns);
                if self.start_settle_ns > 0 {
                    self.state = RunState::Settling;
                    self.notices.push(Notice::Settling {
                        settle_ms: self.start_settle_ns / 1_000_000,
                    });
                }
                now_ns
            }
        };
        if now_ns < since_ns.saturating_add(self.start_settle_ns) {
            return;
        }
        self.phase = Phase::Running;
        self.state = RunState::Running;
        let names: Vec<String> = self.joints.iter().map(JointId::to_string).collect();
        self.notices.push(Notice::Started {
            scenario: self.scenario.name,
            mode: self.mode,
            ticks_planned: self.ticks_planned,
            period_s: self.period_s,
            joints: names.join(", "),
            supervisor_every: self.supervisor.every_ticks(),
        });
        self.run_start_ns = Some(now_ns);
        if self.ticks_planned == 0 {
            self.phase = Phase::Completed;
            self.completed = true;
            return;
        }
        self.open_tick(now_ns, out);
    }

    fn no_agents_error(&self) -> RunError {
        let mut no_token = Vec::new();
        let mut no_subscriber = Vec::new();
        for (i, &joint) in self.joints.iter().enumerate() {
            if !self.is_alive(joint) {
                no_token.push(joint);
            } else if !self.subscribed.get(i).copied().unwrap_or(false) {
                no_subscriber.push(joint);
            }
        }
        let mut problems = Vec::new();
        if !no_token.is_empty() {
            let names: Vec<String> = no_token.iter().map(JointId::to_string).collect();
            let tokens: Vec<String> = no_token.iter().map(|&j| self.keys.alive_agent(j)).collect();
            problems.push(format!(
                "no agent for joint(s) {} (liveliness token(s) {} not seen; start \
                 `joint-agent run --joint {}` against this plant's endpoint)",
                names.join(", "),
                tokens.join(", "),
                names.join("`, `joint-agent run --joint "),
            ));
        }
        if !no_subscriber.is_empty() {
            let keys: Vec<String> = no_subscriber.iter().map(|&j| self.keys.sensor(j)).collect();
            problems.push(format!(
                "agent token present but nothing subscribes to {}",
                keys.join(", ")
            ));
        }
        if self.supervisor.is_enabled() && !self.supervisor.is_alive() {
            problems.push(format!(
                "no supervisor (liveliness token {} not seen; start the supervisor \
                 against this plant's endpoint, or run without --supervisor-every)",
                self.keys.alive_supervisor()
            ));
        }
        RunError::NoAgents {
            waited_ms: self.wait_for_agents_ms,
            subject: if self.supervisor.is_enabled() {
                "the agents and the supervisor"
            } else {
                "the agents"
            },
            problems: problems.join("; "),
        }
    }

    /// Tick `stepped`'s samples go out and its answers are collected from now on.
    fn open_tick(&mut self, now_ns: u64, out: &mut dyn Outbox) {
        if let Err(error) = self.publish_samples(now_ns, out) {
            self.fail(error);
            return;
        }
        let tick = self.stepped;
        self.gate.open(tick);
        match self.mode {
            Pacing::Lockstep => {
                self.supervisor.open(tick);
                self.tick_deadline_ns = now_ns.saturating_add(ms_to_ns(self.lockstep_timeout_ms));
                // An agent (or a supervisor) whose token is gone will not answer: do not
                // wait the timeout for it every tick (its misses are still counted).
                if self.lockstep_ready() {
                    self.step(now_ns, out);
                }
            }
            // Real time refreshes after each step's samples (tick 0 has had no step).
            Pacing::RealTime if tick > 0 => self.maybe_refresh(now_ns, out),
            Pacing::RealTime => {}
        }
    }

    /// Lockstep: the open tick may step (every living joint has answered, and the
    /// supervisor, if it gates this tick and is there).
    fn lockstep_ready(&self) -> bool {
        if self.gate.open_tick().is_none() {
            return false;
        }
        let commands_in =
            self.gate.is_complete() || self.gate.missing().all(|joint| !self.is_alive(joint));
        commands_in && !self.supervisor.is_waiting()
    }

    /// When real-time step `tick` is due: from the start, not from the previous
    /// deadline, so errors do not accumulate.
    fn real_time_deadline_ns(&self, tick: u64) -> u64 {
        let start_ns = self.run_start_ns.unwrap_or(0);
        start_ns.saturating_add(duration_ns(tick as f64 * self.period_s))
    }

    /// Closes the open tick and steps the plant with the held torques.
    fn step(&mut self, now_ns: u64, out: &mut dyn Outbox) {
        if self.trace {
            // clone_from reuses the buffers: no allocation per tick.
            self.before.clone_from(self.scenario.plant.sample());
        }
        self.supervisor.close();
        let tick = self.stepped;
        let held = self.gate.close();
        if let Err(error) = self.scenario.plant.step(held, self.period_s) {
            self.fail(RunError::Step(error));
            return;
        }
        for (joint, change) in self.gate.watchdog_changes() {
            let Some(said) = self.watchdog_said.get_mut(joint.index()) else {
                continue;
            };
            match change {
                WatchdogChange::Tripped { quiet_ticks } => {
                    // Only on a trip: nothing is computed on a step without one.
                    let ticks_per_second = (1.0 / self.period_s).round().max(1.0) as u64;
                    if said
                        .last_tick
                        .is_none_or(|last| tick.saturating_sub(last) >= ticks_per_second)
                    {
                        self.notices.push(Notice::WatchdogTripped {
                            joint,
                            tick,
                            quiet_ticks,
                            unsaid_trips: said.unsaid_trips,
                        });
                        *said = WatchdogSaid {
                            last_tick: Some(tick),
                            unsaid_trips: 0,
                            trip_said: true,
                        };
                    } else {
                        said.unsaid_trips += 1;
                        said.trip_said = false;
                    }
                }
                WatchdogChange::Rearmed { quiet_ticks } => {
                    if std::mem::take(&mut said.trip_said) {
                        self.notices.push(Notice::WatchdogRearmed {
                            joint,
                            tick,
                            quiet_ticks,
                        });
                    }
                }
            }
        }
        self.stepped += 1;
        self.trace_pending = self.trace;
        let last = self.stepped >= self.ticks_planned;
        if self.mode == Pacing::Lockstep || last {
            self.maybe_refresh(now_ns, out);
        }
        if self.phase != Phase::Running {
            return;
        }
        if last {
            self.phase = Phase::Completed;
            self.completed = true;
        } else {
            self.samples_due_ns = Some(now_ns);
        }
    }

    /// Publishes every joint's sensor sample of the current state (and its truth).
    fn publish_samples(&mut self, now_ns: u64, out: &mut dyn Outbox) -> Result<(), RunError> {
        let sample = self.scenario.plant.sample();
        let tick = sample.step_index;
        let with_truth = self.truth_every > 0 && tick.is_multiple_of(self.truth_every);
        // The handle sensor's reading first: the agent steps on the sensor sample and
        // must already have this tick's.
        for (i, sensor) in self.handle_sensors.iter_mut().enumerate() {
            let (Some(&joint), Some(truth), Some(&id)) = (
                self.joints.get(i),
                self.actuated
                    .get(i)
                    .and_then(|&chain| sample.truth.get(chain)),
                self.publications.interaction.get(i),
            ) else {
                continue;
            };
            let message = InteractionSample {
                joint,
                seq: self.interaction_seq[i],
                timestamp_ns: now_ns,
                tick,
                tau_l_nm: sensor.measure(truth.tau_l_nm),
            };
            let bytes = self
                .encoder
                .encode(&message)
                .map_err(|source| encode_error("handle sensor", joint, tick, source))?;
            out.publish(id, bytes);
            self.interaction_seq[i] += 1;
        }
        for (i, &joint) in self.joints.iter().enumerate() {
            let Some(sensor) = sample.sensors.get(i) else {
                continue;
            };
            let stamp = Stamp {
                joint,
                seq: self.sensor_seq[i],
                timestamp_ns: now_ns,
                tick,
            };
            let bytes = self
                .encoder
                .encode(&sensor_message(stamp, sensor))
                .map_err(|source| encode_error("sensor sample", joint, tick, source))?;
            out.publish(self.publications.sensor[i], bytes);
            self.sensor_seq[i] += 1;
        }
        if with_truth {
            for (i, &joint) in self.joints.iter().enumerate() {
                let Some(truth) = self
                    .actuated
                    .get(i)
                    .and_then(|&chain| sample.truth.get(chain))
                else {
                    continue;
                };
                let stamp = Stamp {
                    joint,
                    seq: self.truth_seq[i],
                    timestamp_ns: now_ns,
                    tick,
                };
                let bytes = self
                    .encoder
                    .encode(&truth_message(stamp, truth))
                    .map_err(|source| encode_error("truth", joint, tick, source))?;
                out.publish(self.publications.truth[i], bytes);
                self.truth_seq[i] += 1;
            }
        }
        Ok(())
    }

    fn maybe_refresh(&mut self, now_ns: u64, out: &mut dyn Outbox) {
        if now_ns >= self.next_refresh_ns {
            self.refresh(now_ns, out);
        }
    }

    /// Publishes the status (unless the status rate is 0) and updates the info answer.
    fn refresh(&mut self, now_ns: u64, out: &mut dyn Outbox) {
        self.next_refresh_ns = now_ns.saturating_add(self.refresh_every_ns);
        let status = self.status(now_ns);
        if self.publish_status {
            self.status_json.clear();
            if let Err(source) = serde_json::to_writer(&mut self.status_json, &status) {
                self.fail(RunError::Json {
                    what: "status",
                    source,
                });
                return;
            }
            out.publish(self.publications.status, &self.status_json);
        }
        let info = PlantInfo {
            scenario: self.scenario.name.to_owned(),
            description: self.scenario.description.to_owned(),
            joints: self.joints.iter().map(JointId::to_string).collect(),
            actuators: self.scenario.actuators.clone(),
            controller: self.scenario.controller.info(),
            period_s: self.period_s,
            mode: self.mode,
            seed: self.seed,
            duration_s: self.ticks_planned as f64 * self.period_s,
            ticks_planned: self.ticks_planned,
            drive_watchdog_ticks: self.gate.watchdog_ticks(),
            status,
        };
        match serde_json::to_string(&info) {
            Ok(json) => {
                self.info_json = json;
                out.set_answer(INFO, self.info_json.as_bytes());
            }
            Err(source) => self.fail(RunError::Json {
                what: "info",
                source,
            }),
        }
    }
}

impl Node for PlantNode {
    fn declarations(&self) -> Declarations {
        let wire = |key: String, traffic: Traffic| Publication {
            key,
            traffic,
            encoding: PayloadEncoding::Wire,
        };
        let mut publications = Vec::new();
        for &joint in &self.joints {
            publications.push(wire(self.keys.sensor(joint), Traffic::Control));
            publications.push(wire(self.keys.plant_truth(joint), Traffic::Truth));
        }
        for &joint in self.joints.iter().take(self.handle_sensors.len()) {
            publications.push(wire(self.keys.interaction(joint), Traffic::Control));
        }
        publications.push(Publication {
            key: self.keys.plant_status(),
            traffic: Traffic::Telemetry,
            encoding: PayloadEncoding::Json,
        });
        let mut subscriptions = vec![self.keys.every_joint(JointLeaf::Command)];
        if self.supervisor.is_enabled() {
            subscriptions.push(self.keys.supervisor_tick());
        }
        Declarations {
            publications,
            subscriptions,
            watched_tokens: vec![self.keys.alive_all()],
            token: Some(self.keys.alive_plant()),
            queryables: vec![self.keys.plant_info()],
            watch_matching: if self.wait_for_subscribers {
                self.publications.sensor.clone()
            } else {
                Vec::new()
            },
            // The hub announces itself at once: the members wait for its token.
            announce_after: Vec::new(),
        }
    }

    fn handle(&mut self, now_ns: u64, input: Input<'_>, out: &mut dyn Outbox) {
        if let Input::Query { id, .. } = input {
            out.reply(id, self.info_json.as_bytes());
            return;
        }
        if let Input::Matching {
            publication,
            matching,
        } = input
        {
            if let Some(index) = self
                .publications
                .sensor
                .iter()
                .position(|&p| p == publication)
            {
                self.set_sensor_subscribed(now_ns, index, matching, out);
            }
            return;
        }
        self.begin_if_new(now_ns, out);
        if matches!(
            self.phase,
            Phase::Completed | Phase::Failed | Phase::Finished
        ) {
            return;
        }
        match input {
            Input::Message {
                subscription,
                key,
                payload,
            } => {
                if subscription == COMMANDS {
                    self.on_command(now_ns, key, payload);
                } else if subscription == SUPERVISOR_TICKS && self.supervisor.is_enabled() {
                    self.on_supervisor_tick(payload);
                }
                self.after_input(now_ns, out);
            }
            Input::Token { key, alive } => {
                self.on_token(key, alive);
                self.after_input(now_ns, out);
            }
            Input::Wake => self.on_wake(now_ns, out),
            Input::Query { .. } | Input::Matching { .. } => {}
        }
    }

    fn stop(&mut self, now_ns: u64, out: &mut dyn Outbox) {
        self.finish(now_ns, out);
    }

    fn next_wake_ns(&self) -> Option<u64> {
        match self.phase {
            Phase::Created => Some(0),
            // While settling the wait's deadline no longer applies (a past one would
            // ask for a wake-up at once, again and again).
            Phase::Waiting { deadline_ns } => Some(match self.present_since_ns {
                Some(since_ns) => self
                    .next_refresh_ns
                    .min(since_ns.saturating_add(self.start_settle_ns)),
                None => deadline_ns.min(self.next_refresh_ns),
            }),
            Phase::Running => self.samples_due_ns.or(Some(match self.mode {
                Pacing::Lockstep => self.tick_deadline_ns.min(self.next_refresh_ns),
                Pacing::RealTime => self.real_time_deadline_ns(self.stepped + 1),
            })),
            Phase::Completed | Phase::Failed | Phase::Finished => None,
        }
    }

    fn finished(&self) -> bool {
        matches!(
            self.phase,
            Phase::Completed | Phase::Failed | Phase::Finished
        )
    }
}

fn encode_error(what: &'static str, joint: JointId, tick: u64, source: WireError) -> RunError {
    RunError::Encode {
        what,
        joint,
        tick,
        source,
    }
}

fn ms_to_ns(ms: u64) -> u64 {
    ms.saturating_mul(1_000_000)
}

/// Whole nanoseconds of `seconds`, rounded as [`std::time::Duration::from_secs_f64`]
/// rounds them (the process always timed with Durations); out of range saturates.
fn duration_ns(seconds: f64) -> u64 {
    std::time::Duration::try_from_secs_f64(seconds).map_or(u64::MAX, |d| {
        u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
    })
}
