//! The supervisor's state machine: joint states and liveliness in, setpoints and safety
//! commands out. Pure: the binary passes the clock (`now_ns`, its monotonic wall clock)
//! and the decoded messages; nothing here does I/O.
//!
//! Life of a run:
//! - `waiting`: until every joint agent has reported. No setpoint is sent (the agents
//!   stay idle, torque off).
//! - `running`: every period, for each joint, `tau_g(q)` from the model and `tau_l^D`
//!   from the exercise, through the envelope, sent as a [`Setpoint`]. Entering running
//!   starts a ramp from what each joint's sensor reads to the exercise's setpoint, so
//!   the setpoint never jumps.
//! - `protective-stop`: a joint agent or the plant was lost, an agent latched a fault,
//!   or the operator asked. Every joint is sent [`Command::ProtectiveStop`] (hold
//!   gravity, ramp the interaction to zero, then torque off: the agents' own timers);
//!   setpoints keep flowing with `tau_l^D = 0`, except to an agent whose process went
//!   (its liveliness token gone): from then no setpoint goes to it (a restarted process could hear them before the supervisor sees
//!   its token, and would start its torque loop). An agent that comes back (a restarted
//!   process) missed the stop: it is sent the stop again, addressed to it. An operator
//!   reset first resumes the setpoints to such agents and sends the reset two periods
//!   later, so their stale-setpoint fault has a fresh setpoint to clear against.
//! - `e-stop`: the operator's e-stop; every joint is sent [`Command::EStop`] at once.
//! - `resetting`: after an operator reset, until every agent reports no latched fault
//!   (then running, from transparent, through the start-up ramp) or the reset is refused
//!   (back to the stop it came from, with the reason, and its command sent again).
//!   Nothing restarts by itself.
//!
//! Every stop request is acted on in every mode, resetting included (the agents have
//! been reset by then and hold the arm with torque on): an operator e-stop, a token
//! gone, the plant lost, a silent agent, an operator protective stop each send their
//! command at once and are recorded. In e-stop mode every stop sends `EStop` again. A
//! joint's latched fault, repeated by each of its reports, counts once per fault set; in
//! a stop it is recorded only (the joint has stopped itself).
//! While waiting, a report with any latched fault stops the arm before it starts.
//!
//! Lost means: a liveliness token seen and then gone (a process that exits or is killed
//! loses it at once), or no state report for `liveness_timeout_periods` supervisor
//! periods (a hung process or a partition, which Zenoh's seconds-long lease would take
//! far too long to notice). In lockstep the wall-clock silence allowed is the lockstep
//! timeout instead, since a lockstep run may be slow without anything being wrong.

use std::collections::BTreeMap;

use protocol::status::supervisor::{
    DetectionRecord, JointView, OperatorDone, PatientForce, StopCause, SupervisorStatus,
};
pub use protocol::status::supervisor::{SupervisorCounters as Counters, SupervisorMode};
use protocol::{
    Command, ContactPoint, EnvelopeConfig, ExerciseSpec, Faults, JointId, JointState,
    OperatorAction, Pacing, Setpoint, SupervisorCommand, SupervisorConfig,
};
use serde::Serialize;
use thiserror::Error;

use crate::envelope::{self, Limited};
use crate::exercise::{self, Crossfade, Exercise, ExerciseError};
use crate::force::{ForceEstimate, MIN_SINGULAR_VALUE_M};
use crate::model::{ExoModel, ModelError};

/// Agent faults the supervisor itself causes (not a reason to stop the others).
const SUPERVISOR_CAUSED: Faults = Faults::E_STOP.union(Faults::PROTECTIVE_STOP);
/// State reports a joint may send after a reset while still showing latched faults
/// before the reset is refused (the first may predate the reset).
const RESET_GRACE_REPORTS: u32 = 5;
/// Lockstep, while waiting for every agent: how long a tick waits for the joints that
/// have not reported yet.
pub const STARTUP_GRACE_NS: u64 = 500_000_000;

#[derive(Debug, Error)]
pub enum SetupError {
    #[error("the configuration has no [supervisor] section")]
    NoSupervisorConfig,
    #[error("[joints.{joint}] has no envelope table: the supervisor needs one for every joint")]
    NoEnvelope { joint: JointId },
    #[error(
        "[joints.{joint}.envelope] angle range [{min}, {max}] rad is not inside the model's hard limits [{lower}, {upper}] rad"
    )]
    EnvelopeOutsideModel {
        joint: JointId,
        min: f64,
        max: f64,
        lower: f64,
        upper: f64,
    },
    #[error("plant period {0} s must be finite and > 0")]
    PlantPeriod(f64),
    #[error("start exercise refused: {0}")]
    InitialExercise(#[from] ExerciseError),
    #[error("the model has no contact frame {0:?} for the force estimate")]
    NoContactFrame(&'static str),
}

/// Why an operator request was refused.
#[derive(Debug, Error)]
pub enum OperatorError {
    #[error("exercise refused: {0}")]
    Exercise(#[from] ExerciseError),
    #[error("exercise refused: the supervisor is {mode}; exercises can change only while running")]
    NotRunning { mode: &'static str },
    #[error("reset refused: {0}")]
    Reset(String),
    #[error("model: {0}")]
    Model(#[from] ModelError),
}

/// Why the supervisor stopped the arm.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(tag = "cause", rename_all = "kebab-case")]
pub enum Cause {
    JointLost { joint: JointId, how: &'static str },
    PlantLost,
    JointFault { joint: JointId, faults: String },
    Operator,
    EStop,
}

impl std::fmt::Display for Cause {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Cause::JointLost { joint, how } => write!(f, "joint agent {joint} lost ({how})"),
            Cause::PlantLost => write!(f, "plant lost (liveliness token gone)"),
            Cause::JointFault { joint, faults } => write!(f, "{joint} latched {faults}"),
            Cause::Operator => write!(f, "operator protective stop"),
            Cause::EStop => write!(f, "operator e-stop"),
        }
    }
}

/// Everything the core needs besides the model.
#[derive(Debug, Clone)]
pub struct Settings {
    pub config: SupervisorConfig,
    pub envelopes: Vec<EnvelopeConfig>,
    pub pacing: Pacing,
    /// The plant's (and agents') period: joint states carry ticks of it.
    pub plant_period_s: f64,
    /// Lockstep: wall-clock silence allowed before a joint counts as lost.
    pub lockstep_timeout_ns: u64,
    /// The exercise the first start-up ramps into (transparent unless the operator
    /// started the supervisor with one); after a reset it is always transparent.
    pub initial_exercise: ExerciseSpec,
    /// Where the patient's force is estimated.
    pub force_point: ContactPoint,
}

impl Cause {
    /// The cause as the status document carries it.
    pub fn stop_cause(&self) -> StopCause {
        match self {
            Cause::JointLost { joint, how } => StopCause::JointLost {
                joint: *joint,
                how: (*how).to_owned(),
            },
            Cause::PlantLost => StopCause::PlantLost,
            Cause::JointFault { joint, faults } => StopCause::JointFault {
                joint: *joint,
                faults: faults.clone(),
            },
            Cause::Operator => StopCause::Operator,
            Cause::EStop => StopCause::EStop,
        }
    }
}

/// A detection the supervisor made, for the status and the run's summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Detection {
    #[serde(flatten)]
    pub cause: Cause,
    /// Wall-clock time from the lost party's last report to the stop command, ms.
    pub silence_ms: Option<f64>,
    /// Plant tick of the newest joint state when the stop was sent.
    pub tick: u64,
}

impl Detection {
    /// The detection as the status document carries it.
    pub fn record(&self) -> DetectionRecord {
        DetectionRecord {
            cause: self.cause.stop_cause(),
            silence_ms: self.silence_ms,
            tick: self.tick,
        }
    }
}

#[derive(Debug, Clone)]
struct JointTrack {
    state: Option<JointState>,
    last_state_ns: u64,
    /// Liveliness token: None = never seen.
    token: Option<bool>,
    lost: bool,
    velocity_rad_per_s: f64,
    previous_sent_tau_s_d_nm: Option<f64>,
    last_clamped: Option<envelope::Clamped>,
    limit_events: u64,
    reports_since_reset: u32,
    seq: u64,
    /// The step count when the stop was last sent again to this joint alone, because its
    /// report did not show it (a command lost, or the agent deaf while it went out).
    stop_resent_at_step: Option<u64>,
    /// The agent's token went (or it came back while the arm was stopped): it gets no setpoint
    /// (so a restarted process stays idle, torque off) until an operator reset.
    rejoined_while_stopped: bool,
}

/// The exercise output blended in during a switch.
#[derive(Debug, Clone)]
enum Source {
    /// Start-up: what the sensors read minus gravity, decaying to the exercise.
    Offset(Vec<f64>),
    Exercise(Exercise),
}

#[derive(Debug, Clone)]
pub struct SupervisorCore {
    model: ExoModel,
    settings: Settings,
    joints: Vec<JointId>,
    tracks: Vec<JointTrack>,
    plant_token: Option<bool>,
    /// An operator reset waiting for the lost agents' setpoints to be out: sent at the
    /// start of this step.
    deferred_reset_at_step: Option<u64>,
    mode: SupervisorMode,
    /// The stop mode a reset returns to if refused.
    stopped_mode: SupervisorMode,
    causes: Vec<Cause>,
    detections: Vec<Detection>,
    exercise: Option<Exercise>,
    fade: Option<(Source, Crossfade)>,
    pending: Vec<SupervisorCommand>,
    setpoints: Vec<Setpoint>,
    command_seq: u64,
    last_step_tick: Option<u64>,
    /// Lockstep, waiting: the tick held back for missing joints, and since when.
    waiting_since: Option<(u64, u64)>,
    counters: Counters,
    // Per-step scratch, allocated once.
    q: Vec<f64>,
    qd: Vec<f64>,
    tau_new: Vec<f64>,
    tau_old: Vec<f64>,
    last_tau_g: Vec<f64>,
    /// The exercise's blended `tau_l^D` of the last step (walls not included).
    last_exercise: Vec<f64>,
    force_limited: bool,
    /// The first start has happened (later starts, after a reset, are transparent).
    started_once: bool,
    /// `tau_lg^ - tau_g(q)` per joint, and the patient's force from it.
    tau_l_hat: Vec<f64>,
    force_estimate: Option<ForceEstimate>,
    /// The estimate low-passed over [`FORCE_FILTER_S`] (what the view shows).
    force_filtered_n: Option<[f64; 3]>,
}

/// Time constant of the patient-force display filter: the raw estimate carries the
/// torque sensors' noise through the filters and the Jacobian (several N rms per 4 ms
/// step at the handle); 0.1 s takes most of it out and still follows a person's push.
pub const FORCE_FILTER_S: f64 = 0.1;

impl SupervisorCore {
    pub fn new(model: ExoModel, settings: Settings) -> Result<Self, SetupError> {
        if !(settings.plant_period_s.is_finite() && settings.plant_period_s > 0.0) {
            return Err(SetupError::PlantPeriod(settings.plant_period_s));
        }
        let joints = model.joints().to_vec();
        exercise::validate(&settings.initial_exercise, &settings.config, &joints)?;
        if !model.arm().has_frame(settings.force_point.frame()) {
            return Err(SetupError::NoContactFrame(settings.force_point.frame()));
        }
        for (i, (&joint, e)) in joints.iter().zip(&settings.envelopes).enumerate() {
            let (lower, upper) = model.limits_rad(i);
            if e.angle_min_rad < lower || e.angle_max_rad > upper {
                return Err(SetupError::EnvelopeOutsideModel {
                    joint,
                    min: e.angle_min_rad,
                    max: e.angle_max_rad,
                    lower,
                    upper,
                });
            }
        }
        let n = joints.len();
        let track = JointTrack {
            state: None,
            last_state_ns: 0,
            token: None,
            lost: false,
            velocity_rad_per_s: 0.0,
            previous_sent_tau_s_d_nm: None,
            last_clamped: None,
            limit_events: 0,
            reports_since_reset: 0,
            seq: 0,
            stop_resent_at_step: None,
            rejoined_while_stopped: false,
        };
        Ok(Self {
            model,
            settings,
            tracks: vec![track; n],
            joints,
            plant_token: None,
            deferred_reset_at_step: None,
            mode: SupervisorMode::Waiting,
            stopped_mode: SupervisorMode::ProtectiveStop,
            causes: Vec::new(),
            detections: Vec::new(),
            exercise: None,
            fade: None,
            pending: Vec::with_capacity(4),
            setpoints: Vec::with_capacity(n),
            command_seq: 0,
            last_step_tick: None,
            waiting_since: None,
            counters: Counters::default(),
            q: vec![0.0; n],
            qd: vec![0.0; n],
            tau_new: vec![0.0; n],
            tau_old: vec![0.0; n],
            last_tau_g: vec![0.0; n],
            last_exercise: vec![0.0; n],
            force_limited: false,
            started_once: false,
            tau_l_hat: vec![0.0; n],
            force_estimate: None,
            force_filtered_n: None,
        })
    }

    pub fn joints(&self) -> &[JointId] {
        &self.joints
    }

    pub fn mode(&self) -> SupervisorMode {
        self.mode
    }

    pub fn causes(&self) -> &[Cause] {
        &self.causes
    }

    pub fn detections(&self) -> &[Detection] {
        &self.detections
    }

    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    pub fn model(&self) -> &ExoModel {
        &self.model
    }

    /// Real time or lockstep.
    pub fn pacing(&self) -> Pacing {
        self.settings.pacing
    }

    /// The supervisor period in nanoseconds.
    pub fn period_ns(&self) -> u64 {
        (self.settings.config.period_s * 1e9).round() as u64
    }

    fn timeout_ns(&self) -> u64 {
        match self.settings.pacing {
            Pacing::RealTime => {
                u64::from(self.settings.config.liveness_timeout_periods) * self.period_ns()
            }
            Pacing::Lockstep => self.settings.lockstep_timeout_ns,
        }
    }

    /// Commands to publish now (safety commands go out at once, not at the next period).
    pub fn take_commands(&mut self) -> std::vec::Drain<'_, SupervisorCommand> {
        self.pending.drain(..)
    }

    fn command(&mut self, command: Command, now_ns: u64) {
        self.command_to(None, command, now_ns);
    }

    /// A command to one joint (`Some`) or every joint.
    fn command_to(&mut self, joint: Option<JointId>, command: Command, now_ns: u64) {
        self.command_seq += 1;
        self.counters.commands += 1;
        self.pending.push(SupervisorCommand {
            joint,
            seq: self.command_seq,
            timestamp_ns: now_ns,
            command,
        });
    }

    fn newest_tick(&self) -> u64 {
        self.tracks
            .iter()
            .filter_map(|t| t.state.map(|s| s.sensor_tick))
            .max()
            .unwrap_or(0)
    }

    /// Plant time of the newest joint state.
    pub fn time_s(&self) -> f64 {
        self.newest_tick() as f64 * self.settings.plant_period_s
    }

    /// Sends the reset and waits for every agent to report no latched fault.
    fn begin_reset(&mut self, now_ns: u64) {
        self.command(Command::Reset, now_ns);
        for t in &mut self.tracks {
            t.reports_since_reset = 0;
        }
        self.mode = SupervisorMode::Resetting;
    }

    /// The command that puts every joint in `mode` (a stop mode).
    fn stop_command(mode: SupervisorMode) -> Command {
        if mode == SupervisorMode::EStop {
            Command::EStop
        } else {
            Command::ProtectiveStop
        }
    }

    /// Stops everything for `cause`, in every mode, and sends the stop at once: an e-stop,
    /// or in e-stop mode anything, sends `EStop`; any other cause `ProtectiveStop`. The
    /// cause stays recorded until a reset completes. Every request is acted on, even for a
    /// cause already recorded: during a reset the agents have already been reset and hold
    /// the arm with torque on, so a repeated e-stop or loss is a new stop. Only a joint's
    /// latched fault, which every report of it repeats, counts once until it changes, and
    /// in a stop it is recorded without another command.
    fn stop(&mut self, cause: Cause, silence_ms: Option<f64>, now_ns: u64) {
        let repeated = self.causes.contains(&cause);
        let joint_fault = matches!(cause, Cause::JointFault { .. });
        if repeated && joint_fault {
            return;
        }
        let estop = cause == Cause::EStop || self.mode == SupervisorMode::EStop;
        // Already stopped, and the joint stopped itself: only recorded, so the status says
        // why it is off (a joint whose reports do not show the stop is told again anyway,
        // `resend_stop_if_missed`).
        let record_only = joint_fault
            && matches!(
                self.mode,
                SupervisorMode::ProtectiveStop | SupervisorMode::EStop
            );
        self.detections.push(Detection {
            cause: cause.clone(),
            silence_ms,
            tick: self.newest_tick(),
        });
        if !repeated {
            self.causes.push(cause);
        }
        if record_only {
            return;
        }
        self.mode = if estop {
            SupervisorMode::EStop
        } else {
            SupervisorMode::ProtectiveStop
        };
        self.stopped_mode = self.mode;
        self.command(Self::stop_command(self.mode), now_ns);
        // Reports until the next step may have left before this stop arrived.
        let step = self.counters.steps;
        for track in &mut self.tracks {
            track.stop_resent_at_step = Some(step);
        }
        // A reset the operator asked for before this stop no longer applies.
        self.deferred_reset_at_step = None;
        self.fade = None;
        self.exercise = None;
    }

    /// A joint agent's state report.
    pub fn on_state(&mut self, state: &JointState, now_ns: u64) {
        let Some(i) = self.joints.iter().position(|&j| j == state.joint) else {
            self.counters.states_unknown_joint += 1;
            return;
        };
        let track = &mut self.tracks[i];
        if let Some(previous) = track.state {
            if state.sensor_tick <= previous.sensor_tick && state.seq <= previous.seq {
                self.counters.states_replayed += 1;
                return;
            }
            let dticks = state.sensor_tick.saturating_sub(previous.sensor_tick);
            if dticks > 0 {
                let dt_s = dticks as f64 * self.settings.plant_period_s;
                let raw = (state.theta_l_rad - previous.theta_l_rad) / dt_s;
                // First-order low-pass, 2 ms: it takes the edge off the encoder's
                // quantisation, and no more, since the walls' dampers act on this and a
                // 10 ms lag made a 1000 Nm/rad elbow wall limit-cycle (README).
                let alpha = dt_s / (0.002 + dt_s);
                track.velocity_rad_per_s += alpha * (raw - track.velocity_rad_per_s);
            }
        }
        track.state = Some(*state);
        track.last_state_ns = now_ns;
        // A lost agent that reports again with its token back (restarted) is back; its
        // loss stays a latched cause until the operator's reset. A report still in flight
        // from an agent whose token is gone does not bring it back.
        if track.token != Some(false) {
            track.lost = false;
        }
        track.reports_since_reset = track.reports_since_reset.saturating_add(1);
        self.counters.states += 1;
        let mut faults = state.faults_latched;
        // While waiting this supervisor has sent nothing: every latched fault is the
        // agent's own or a predecessor's (a restarted supervisor finds the agents
        // stopped), and the arm must not start over it.
        if self.mode != SupervisorMode::Waiting {
            faults.remove(SUPERVISOR_CAUSED);
        }
        match self.mode {
            SupervisorMode::Waiting
            | SupervisorMode::Running
            | SupervisorMode::ProtectiveStop
            | SupervisorMode::EStop
                if !faults.is_empty() =>
            {
                let joint = state.joint;
                self.stop(
                    Cause::JointFault {
                        joint,
                        faults: faults.to_string(),
                    },
                    None,
                    now_ns,
                );
            }
            SupervisorMode::Waiting
                if self.tracks.iter().all(|t| t.state.is_some()) && self.causes.is_empty() =>
            {
                self.begin_running();
            }
            SupervisorMode::Resetting => self.check_reset(now_ns),
            _ => {}
        }
        self.resend_stop_if_missed(i, state.faults_latched, now_ns);
    }

    /// In a stop, a report that does not show the stop latched means the agent never got
    /// it: send it again, to that joint alone, at most once a period and not in the
    /// period the stop went out (a report may have left before the command arrived; a
    /// second copy would be harmless, only noise).
    fn resend_stop_if_missed(&mut self, i: usize, latched: Faults, now_ns: u64) {
        let shows_stop = match self.mode {
            SupervisorMode::EStop => latched.contains(Faults::E_STOP),
            SupervisorMode::ProtectiveStop => latched.intersects(SUPERVISOR_CAUSED),
            _ => return,
        };
        let step = self.counters.steps;
        if shows_stop || self.tracks[i].stop_resent_at_step == Some(step) {
            return;
        }
        self.tracks[i].stop_resent_at_step = Some(step);
        self.counters.stops_resent += 1;
        let joint = self.joints[i];
        self.command_to(Some(joint), Self::stop_command(self.mode), now_ns);
    }

    /// A liveliness token of a joint agent appeared (`alive`) or went away.
    pub fn on_agent_liveliness(&mut self, joint: JointId, alive: bool, now_ns: u64) {
        let Some(i) = self.joints.iter().position(|&j| j == joint) else {
            return;
        };
        let was = self.tracks[i].token;
        self.tracks[i].token = Some(alive);
        if !alive && was == Some(true) {
            let silence = now_ns.saturating_sub(self.tracks[i].last_state_ns) as f64 / 1e6;
            // The process is gone: a restarted one could hear this joint's setpoints
            // before its token is seen here, so none goes out until a reset.
            self.tracks[i].rejoined_while_stopped = true;
            self.lose(i, "liveliness token gone", Some(silence), now_ns);
        }
        // An agent that comes back (restarted) while the arm is stopped missed the stop
        // command: without it, the stop's gravity-only setpoints would start its torque
        // loop again with no reset. Tell it, addressed to it alone.
        if alive && was == Some(false) {
            let command = match self.mode {
                SupervisorMode::EStop => Some(Command::EStop),
                SupervisorMode::ProtectiveStop | SupervisorMode::Resetting => {
                    Some(Command::ProtectiveStop)
                }
                SupervisorMode::Waiting | SupervisorMode::Running => None,
            };
            if let Some(command) = command {
                self.tracks[i].rejoined_while_stopped = true;
                self.command_to(Some(joint), command, now_ns);
            }
        }
    }

    /// Starts the sequence numbers of setpoints and commands at `base` (the binary passes
    /// its wall clock in microseconds), so a restarted supervisor's messages come after
    /// the ones its predecessor sent: the agents reject a number that is not after the
    /// last one they saw as a replay, and would refuse every setpoint of a supervisor
    /// that counted from 1 again, and with them any reset.
    #[must_use]
    pub fn with_sequence_base(mut self, base: u64) -> Self {
        self.command_seq = base;
        for track in &mut self.tracks {
            track.seq = base;
        }
        self
    }

    /// The plant's liveliness token appeared or went away.
    pub fn on_plant_liveliness(&mut self, alive: bool, now_ns: u64) {
        let was = self.plant_token;
        self.plant_token = Some(alive);
        if !alive && was == Some(true) {
            self.stop(Cause::PlantLost, None, now_ns);
        }
    }

    fn lose(&mut self, i: usize, how: &'static str, silence_ms: Option<f64>, now_ns: u64) {
        self.tracks[i].lost = true;
        let joint = self.joints[i];
        self.stop(Cause::JointLost { joint, how }, silence_ms, now_ns);
    }

    /// Deadline checks; call at least once per period.
    pub fn check_deadlines(&mut self, now_ns: u64) {
        if self.mode == SupervisorMode::Waiting {
            return;
        }
        let timeout = self.timeout_ns();
        for i in 0..self.tracks.len() {
            let t = &self.tracks[i];
            if t.lost || t.state.is_none() {
                continue;
            }
            let silence = now_ns.saturating_sub(t.last_state_ns);
            if silence > timeout {
                self.lose(i, "no state report", Some(silence as f64 / 1e6), now_ns);
            }
        }
    }

    /// Lockstep: the tick to step on now, if any: the newest tick every joint not lost
    /// has reported and no step has used yet. While some joint has never reported
    /// (waiting, or a stop that came first), a joint whose states cannot reach the
    /// supervisor yet (Zenoh's peers learn of each other over a few milliseconds) must
    /// not hold the plant back for good: a tick some joint has reported is released
    /// after [`STARTUP_GRACE_NS`] without the others (no setpoint is sent while waiting,
    /// and a stop's setpoints hold gravity only).
    pub fn lockstep_tick_ready(&mut self, now_ns: u64) -> Option<u64> {
        let unused = |tick: u64| self.last_step_tick.is_none_or(|last| tick > last);
        let mut complete: Option<u64> = None;
        let mut all = true;
        for t in self.tracks.iter().filter(|t| !t.lost) {
            match t.state {
                Some(s) => {
                    complete = Some(complete.map_or(s.sensor_tick, |m| m.min(s.sensor_tick)));
                }
                None => all = false,
            }
        }
        if all {
            self.waiting_since = None;
            return complete.filter(|&t| unused(t));
        }
        let newest = self.newest_tick();
        if !self.tracks.iter().any(|t| t.state.is_some()) || !unused(newest) {
            return None;
        }
        let since = match self.waiting_since {
            Some((tick, since)) if tick == newest => since,
            _ => {
                self.waiting_since = Some((newest, now_ns));
                now_ns
            }
        };
        (now_ns.saturating_sub(since) > STARTUP_GRACE_NS).then(|| {
            self.waiting_since = None;
            newest
        })
    }

    fn begin_running(&mut self) {
        self.load_measurements();
        let t = self.time_s();
        let offsets = match self.model.gravity_torques_nm(&self.q) {
            Ok(tau_g) => self
                .tracks
                .iter()
                .zip(tau_g)
                .map(|(tr, g)| tr.state.map_or(0.0, |s| s.tau_s_nm) - g)
                .collect(),
            Err(_) => vec![0.0; self.joints.len()],
        };
        let spec = if self.started_once {
            ExerciseSpec::Transparent
        } else {
            self.settings.initial_exercise
        };
        self.started_once = true;
        let budget = spec
            .contact_point()
            .and_then(|p| exercise::force_budget_n(&self.settings.config, p).ok())
            .unwrap_or(self.settings.config.handle_force_max_n);
        self.exercise = Exercise::start(spec, t, &self.q, &self.model, budget).ok();
        self.fade = Some((
            Source::Offset(offsets),
            Crossfade::new(t, self.settings.config.exercise_ramp_s),
        ));
        for tr in &mut self.tracks {
            tr.previous_sent_tau_s_d_nm = None;
            tr.rejoined_while_stopped = false;
        }
        self.mode = SupervisorMode::Running;
    }

    /// The patient's force at the configured point from the agents' `tau_lg^` (needs
    /// every joint's state; none until then).
    fn estimate_force(&mut self) {
        let mut complete = true;
        for (i, tr) in self.tracks.iter().enumerate() {
            match tr.state {
                Some(s) => self.tau_l_hat[i] = s.tau_lg_hat_nm - self.last_tau_g[i],
                None => complete = false,
            }
        }
        self.force_estimate = if complete {
            self.model
                .point_jacobian(&self.q, self.settings.force_point.frame())
                .ok()
                .and_then(|j| crate::force::estimate(&j, &self.tau_l_hat, MIN_SINGULAR_VALUE_M))
        } else {
            None
        };
        let alpha = (self.settings.config.period_s / FORCE_FILTER_S).min(1.0);
        self.force_filtered_n = match (self.force_estimate, self.force_filtered_n) {
            (Some(e), Some(f)) => Some([0, 1, 2].map(|k| f[k] + alpha * (e.force_n[k] - f[k]))),
            (Some(e), None) => Some(e.force_n),
            (None, _) => None,
        };
    }

    /// The patient's force low-passed over [`FORCE_FILTER_S`].
    pub fn force_filtered_n(&self) -> Option<[f64; 3]> {
        self.force_filtered_n
    }

    /// The latest estimate of the patient's force (see [`crate::force`]).
    pub fn force_estimate(&self) -> Option<&ForceEstimate> {
        self.force_estimate.as_ref()
    }

    fn load_measurements(&mut self) {
        for (i, tr) in self.tracks.iter().enumerate() {
            self.q[i] = tr.state.map_or(0.0, |s| s.theta_l_rad);
            self.qd[i] = tr.velocity_rad_per_s;
        }
    }

    /// One period of the outer loop: the setpoints to publish (none while waiting).
    pub fn step(&mut self, now_ns: u64) -> &[Setpoint] {
        self.setpoints.clear();
        self.last_step_tick = Some(self.newest_tick());
        if self.mode == SupervisorMode::Waiting {
            return &self.setpoints;
        }
        self.counters.steps += 1;
        if let Some(at) = self.deferred_reset_at_step
            && self.counters.steps >= at
        {
            self.deferred_reset_at_step = None;
            if matches!(
                self.mode,
                SupervisorMode::ProtectiveStop | SupervisorMode::EStop
            ) {
                self.begin_reset(now_ns);
            }
        }
        self.load_measurements();
        let t = self.time_s();
        let Ok(tau_g) = self.model.gravity_torques_nm(&self.q) else {
            return &self.setpoints;
        };
        self.last_tau_g.copy_from_slice(&tau_g);
        // The pose's inertias ride on the setpoints; without them a scheduling agent
        // keeps the design it has.
        let link_inertias = self.model.link_inertias_kg_m2(&self.q).ok();
        self.estimate_force();
        // The exercise's tau_l^D, blended with what it replaces.
        self.tau_new.iter_mut().for_each(|v| *v = 0.0);
        self.force_limited = false;
        if self.mode == SupervisorMode::Running {
            if let Some(ex) = &self.exercise
                && let Ok(report) = ex.torques(t, &self.q, &self.qd, &self.model, &mut self.tau_new)
            {
                self.force_limited = report.force_limited;
            }
            let mut fade_done = false;
            if let Some((source, fade)) = &self.fade {
                match source {
                    Source::Offset(offsets) => self.tau_old.copy_from_slice(offsets),
                    Source::Exercise(old) => {
                        let _ = old.torques(t, &self.q, &self.qd, &self.model, &mut self.tau_old);
                    }
                }
                let w = fade.weight(t);
                for (new, old) in self.tau_new.iter_mut().zip(&self.tau_old) {
                    *new = w * *new + (1.0 - w) * old;
                }
                fade_done = fade.done(t);
            }
            if fade_done {
                self.fade = None;
            }
        }
        self.last_exercise.copy_from_slice(&self.tau_new);
        let dt_s = self.settings.config.period_s;
        let stopped = self.mode != SupervisorMode::Running;
        // Several parallel per-joint arrays: an index reads clearer than a zip of five.
        #[allow(clippy::needless_range_loop)]
        for i in 0..self.joints.len() {
            let envelope = self.settings.envelopes[i];
            let track = &mut self.tracks[i];
            if track.rejoined_while_stopped {
                continue;
            }
            let clamped = if stopped {
                // Gravity only: the agents hold it while they ramp down.
                envelope::clamp(
                    &envelope,
                    0.0,
                    tau_g[i],
                    self.q[i],
                    0.0,
                    track.previous_sent_tau_s_d_nm,
                    dt_s,
                )
            } else {
                envelope::clamp(
                    &envelope,
                    self.tau_new[i],
                    tau_g[i],
                    self.q[i],
                    self.qd[i],
                    track.previous_sent_tau_s_d_nm,
                    dt_s,
                )
            };
            if clamped.limited.any_limit() {
                let was = track.last_clamped.is_some_and(|c| c.limited.any_limit());
                if !was {
                    track.limit_events += 1;
                    self.counters.limit_events += 1;
                }
            }
            track.previous_sent_tau_s_d_nm = Some(clamped.tau_s_d_nm());
            track.last_clamped = Some(clamped);
            track.seq += 1;
            self.setpoints.push(Setpoint {
                joint: self.joints[i],
                seq: track.seq,
                timestamp_ns: now_ns,
                tau_l_d_nm: clamped.tau_l_d_nm,
                tau_g_nm: clamped.tau_g_nm,
                tau_s_d_dot_nm_per_s: None,
                link_inertia_kg_m2: link_inertias
                    .as_ref()
                    .and_then(|m| m.get(i).copied())
                    .filter(|m| m.is_finite() && *m > 0.0),
            });
        }
        self.counters.setpoints += self.setpoints.len() as u64;
        &self.setpoints
    }

    /// An operator request; `Ok` carries what was done, for the reply.
    pub fn on_operator(
        &mut self,
        action: &OperatorAction,
        now_ns: u64,
    ) -> Result<OperatorDone, OperatorError> {
        let result = self.operator(action, now_ns);
        if result.is_err() {
            self.counters.operator_refused += 1;
        }
        result
    }

    fn operator(
        &mut self,
        action: &OperatorAction,
        now_ns: u64,
    ) -> Result<OperatorDone, OperatorError> {
        match action {
            OperatorAction::EStop => {
                self.stop(Cause::EStop, None, now_ns);
                Ok(self.done("e-stop sent to every joint"))
            }
            OperatorAction::ProtectiveStop => {
                self.stop(Cause::Operator, None, now_ns);
                Ok(self.done("protective stop sent to every joint"))
            }
            OperatorAction::Reset => {
                if let Some(i) = self
                    .tracks
                    .iter()
                    .position(|t| t.lost || t.token == Some(false))
                {
                    return Err(OperatorError::Reset(format!(
                        "joint agent {} is not running",
                        self.joints[i]
                    )));
                }
                if self.plant_token == Some(false) {
                    return Err(OperatorError::Reset(String::from(
                        "the plant is not running",
                    )));
                }
                if matches!(self.mode, SupervisorMode::Running | SupervisorMode::Waiting) {
                    return Ok(self.done("nothing to reset"));
                }
                if self.tracks.iter().any(|t| t.rejoined_while_stopped) {
                    // Their setpoints first: the reset follows two periods later.
                    for t in &mut self.tracks {
                        t.rejoined_while_stopped = false;
                    }
                    self.deferred_reset_at_step = Some(self.counters.steps + 2);
                    return Ok(self.done(
                        "setpoints resumed to the agents that were lost; reset sent in two periods, running again once every agent reports no latched fault",
                    ));
                }
                self.begin_reset(now_ns);
                Ok(
                    self.done(
                        "reset sent; running again once every agent reports no latched fault",
                    ),
                )
            }
            OperatorAction::SetExercise(spec) => {
                if self.mode != SupervisorMode::Running {
                    return Err(OperatorError::NotRunning {
                        mode: self.mode.name(),
                    });
                }
                exercise::validate(spec, &self.settings.config, &self.joints)?;
                let budget = match spec.contact_point() {
                    Some(point) => exercise::force_budget_n(&self.settings.config, point)?,
                    None => self.settings.config.handle_force_max_n,
                };
                self.load_measurements();
                let t = self.time_s();
                let new = Exercise::start(*spec, t, &self.q, &self.model, budget)?;
                // Crossfade from what is being sent now: the old exercise, or the blend
                // in progress frozen at its current output (as an offset).
                let old = match (self.fade.take(), self.exercise.take()) {
                    (None, Some(old)) => Source::Exercise(old),
                    _ => Source::Offset(self.last_exercise.clone()),
                };
                self.fade = Some((old, Crossfade::new(t, self.settings.config.exercise_ramp_s)));
                self.exercise = Some(new);
                self.counters.exercise_changes += 1;
                Ok(self.done(&format!(
                    "exercise {} starting (ramp {} s)",
                    spec.name(),
                    self.settings.config.exercise_ramp_s
                )))
            }
        }
    }

    /// What a request did, in the mode it left.
    fn done(&self, done: &str) -> OperatorDone {
        OperatorDone {
            done: done.to_owned(),
            mode: self.mode,
        }
    }

    fn check_reset(&mut self, now_ns: u64) {
        let mut all_clear = true;
        for (i, t) in self.tracks.iter().enumerate() {
            let Some(s) = t.state else {
                all_clear = false;
                continue;
            };
            if t.reports_since_reset == 0 || !s.faults_latched.is_empty() {
                all_clear = false;
                if t.reports_since_reset > RESET_GRACE_REPORTS {
                    let joint = self.joints[i];
                    let faults = s.faults_latched.to_string();
                    self.detections.push(Detection {
                        cause: Cause::JointFault {
                            joint,
                            faults: format!("{faults} (reset refused)"),
                        },
                        silence_ms: None,
                        tick: self.newest_tick(),
                    });
                    // The agents that took the reset hold the arm with torque on: stop
                    // them again.
                    self.mode = self.stopped_mode;
                    self.command(Self::stop_command(self.mode), now_ns);
                    return;
                }
            }
        }
        if all_clear {
            self.causes.clear();
            self.begin_running();
        }
    }

    /// The status document: mode, causes, exercise, and per joint what the status view
    /// shows (also the answer on the info queryable).
    pub fn status(&self) -> SupervisorStatus {
        let mut joints = BTreeMap::new();
        for (i, (joint, t)) in self.joints.iter().zip(&self.tracks).enumerate() {
            let s = t.state;
            let c = t.last_clamped;
            let tau_s_d = c.map(|c| c.tau_s_d_nm());
            joints.insert(
                joint.to_string(),
                JointView {
                    alive: !t.lost && t.token != Some(false),
                    theta_l_rad: s.map(|s| s.theta_l_rad),
                    theta_l_dot_rad_per_s: t.velocity_rad_per_s,
                    tau_s_nm: s.map(|s| s.tau_s_nm),
                    tau_s_hat_nm: s.map(|s| s.tau_s_hat_nm),
                    tau_lg_hat_nm: s.map(|s| s.tau_lg_hat_nm),
                    tau_l_hat_nm: s.map(|_| self.tau_l_hat[i]),
                    tau_m_nm: s.map(|s| s.tau_m_nm),
                    tau_s_d_nm: tau_s_d,
                    tau_l_d_nm: c.map(|c| c.tau_l_d_nm),
                    tau_g_nm: self.last_tau_g.get(i).copied(),
                    error_nm: s.zip(tau_s_d).map(|(s, d)| s.tau_s_hat_nm - d),
                    limited: c.map_or_else(Vec::new, |c| {
                        c.limited.names().into_iter().map(String::from).collect()
                    }),
                    limit_events: t.limit_events,
                    faults_active: s.map(|s| s.faults_active.to_string()),
                    faults_latched: s.map(|s| s.faults_latched.to_string()),
                    sensor_tick: s.map(|s| s.sensor_tick),
                    jitter_p99_us: s.map(|s| s.timing.period_jitter_p99_us),
                    late: s.map(|s| s.timing.late_count),
                    missed: s.map(|s| s.timing.missed_count),
                },
            );
        }
        SupervisorStatus {
            mode: self.mode,
            pacing: self.settings.pacing,
            time_s: self.time_s(),
            exercise: self.exercise.as_ref().map(|e| e.spec().name().to_owned()),
            ramping: self.fade.is_some(),
            handle_force_limited: self.force_limited,
            patient_force: self.force_estimate.map(|e| PatientForce {
                point: self.settings.force_point.frame().to_owned(),
                force_n: self.force_filtered_n,
                magnitude_n: self
                    .force_filtered_n
                    .map(|f| f.iter().map(|v| v * v).sum::<f64>().sqrt()),
                filter_s: FORCE_FILTER_S,
                force_raw_n: e.force_n,
                observable_directions: e.observable_directions,
                min_singular_value_m: e.min_singular_value_m,
                residual_nm: e.residual_nm,
                unobservable_direction: (e.observable_directions < 3)
                    .then_some(e.weakest_direction),
            }),
            causes: self.causes.iter().map(ToString::to_string).collect(),
            detections: self.detections.iter().map(Detection::record).collect(),
            plant_alive: self.plant_token != Some(false),
            joints,
            counters: self.counters,
            links: None,
        }
    }

    /// The last clamped setpoint of joint `i` (tests and the summary).
    pub fn last_limited(&self, i: usize) -> Option<Limited> {
        self.tracks.get(i)?.last_clamped.map(|c| c.limited)
    }
}

#[cfg(test)]
mod model_tests;

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::needless_range_loop)]
mod tests {
    use super::*;
    use protocol::{Direction, JointReference, LoopTiming, SystemConfig};

    const PERIOD_NS: u64 = 4_000_000;
    const Q: [f64; 4] = [0.3, 0.4, 0.2, 0.9];

    /// The four-joint core of the embedded configuration.
    pub(super) fn core(pacing: Pacing) -> SupervisorCore {
        let config = SystemConfig::embedded().unwrap();
        let joints: Vec<JointId> = ["J1", "J2", "J3", "J4"]
            .iter()
            .map(|n| n.parse().unwrap())
            .collect();
        let sup = config.supervisor.clone().unwrap();
        let model = ExoModel::load(None, &joints, &sup.passive_joint_angles_rad).unwrap();
        let envelopes = joints
            .iter()
            .map(|j| config.joints[&j.to_string()].envelope.unwrap())
            .collect();
        SupervisorCore::new(
            model,
            Settings {
                config: sup,
                envelopes,
                pacing,
                plant_period_s: 1e-3,
                lockstep_timeout_ns: 2_000_000_000,
                initial_exercise: ExerciseSpec::Transparent,
                force_point: ContactPoint::Handle,
            },
        )
        .unwrap()
    }

    fn state(joint: usize, tick: u64, q: f64, tau_s: f64, latched: Faults) -> JointState {
        JointState {
            joint: JointId::from_index(joint).unwrap(),
            seq: tick,
            timestamp_ns: 0,
            sensor_seq: tick,
            sensor_tick: tick,
            setpoint_seq: None,
            theta_l_rad: q,
            tau_s_nm: tau_s,
            tau_s_hat_nm: tau_s,
            tau_s_dot_hat_nm_per_s: 0.0,
            tau_lg_hat_nm: tau_s,
            tau_l_d_nm: 0.0,
            tau_g_nm: 0.0,
            tau_m_nm: tau_s,
            faults_active: Faults::NONE,
            faults_latched: latched,
            timing: LoopTiming::default(),
        }
    }

    /// Every joint reports at `tick` with the arm at Q and each sensor reading `tau_s`.
    fn report_all(c: &mut SupervisorCore, tick: u64, tau_s: &[f64], now_ns: u64) {
        for i in 0..4 {
            c.on_state(&state(i, tick, Q[i], tau_s[i], Faults::NONE), now_ns);
        }
    }

    fn gravity() -> Vec<f64> {
        core(Pacing::RealTime)
            .model()
            .gravity_torques_nm(&Q)
            .unwrap()
    }

    fn commands(c: &mut SupervisorCore) -> Vec<Command> {
        c.take_commands().map(|c| c.command).collect()
    }

    #[test]
    fn starts_bumpless_from_the_sensor_and_ramps_to_gravity() {
        let mut c = core(Pacing::RealTime);
        assert!(
            c.step(0).is_empty(),
            "no setpoint before every joint reports"
        );
        for i in 0..3 {
            c.on_state(&state(i, 0, Q[i], 0.0, Faults::NONE), 0);
        }
        assert_eq!(c.mode(), SupervisorMode::Waiting);
        let g = gravity();
        let read: Vec<f64> = g.iter().map(|g| g - 3.0).collect();
        report_all(&mut c, 1, &read, 0);
        assert_eq!(c.mode(), SupervisorMode::Running);
        let first = c.step(0).to_vec();
        for (sp, want) in first.iter().zip(&read) {
            assert!((sp.tau_s_d_nm() - want).abs() < 1e-9, "{sp:?}");
            assert!((sp.tau_g_nm - g[sp.joint.index()]).abs() < 1e-12);
        }
        // Through the 1 s ramp, never a jump, then exactly gravity (transparent).
        let mut last = first;
        for k in 1..=300u64 {
            report_all(&mut c, 4 * k, &read, k * PERIOD_NS);
            let now = c.step(k * PERIOD_NS).to_vec();
            for (a, b) in now.iter().zip(&last) {
                assert!((a.tau_s_d_nm() - b.tau_s_d_nm()).abs() < 0.05, "step {k}");
                assert_eq!(a.seq, b.seq + 1);
            }
            last = now;
        }
        for sp in &last {
            assert!(sp.tau_l_d_nm.abs() < 1e-12, "{sp:?}");
        }
        assert!(commands(&mut c).is_empty());
    }

    fn running() -> SupervisorCore {
        let mut c = core(Pacing::RealTime);
        report_all(&mut c, 0, &gravity(), 0);
        for i in 0..4 {
            c.on_agent_liveliness(JointId::from_index(i).unwrap(), true, 0);
        }
        c.on_plant_liveliness(true, 0);
        c.step(0);
        c
    }

    #[test]
    fn a_lost_token_stops_every_joint_at_once() {
        let mut c = running();
        c.on_agent_liveliness("J3".parse().unwrap(), false, 1_000_000);
        assert_eq!(c.mode(), SupervisorMode::ProtectiveStop);
        assert_eq!(commands(&mut c), vec![Command::ProtectiveStop]);
        assert!(c.causes()[0].to_string().contains("J3"));
        // Setpoints keep flowing, gravity only.
        let g = gravity();
        for sp in c.step(PERIOD_NS) {
            assert!((sp.tau_g_nm - g[sp.joint.index()]).abs() < 1e-12);
            assert!(sp.tau_l_d_nm.abs() < 1e-9);
        }
        // Not twice for the same cause.
        c.on_agent_liveliness("J3".parse().unwrap(), false, 2_000_000);
        assert!(commands(&mut c).is_empty());
        let err = c
            .on_operator(&OperatorAction::Reset, 3_000_000)
            .unwrap_err();
        assert!(err.to_string().contains("J3"), "{err}");
    }

    #[test]
    fn a_restarted_agent_can_be_reset_but_nothing_restarts_by_itself() {
        let mut c = running();
        let j3: JointId = "J3".parse().unwrap();
        c.on_agent_liveliness(j3, false, 10);
        assert_eq!(c.mode(), SupervisorMode::ProtectiveStop);
        assert_eq!(commands(&mut c), vec![Command::ProtectiveStop]);
        // The agent comes back: still stopped, and the restarted agent, which missed the
        // stop, is told (it alone), so the gravity-only setpoints do not start it.
        c.on_agent_liveliness(j3, true, 20);
        let told: Vec<SupervisorCommand> = c.take_commands().collect();
        assert_eq!(told.len(), 1, "{told:?}");
        assert_eq!(told[0].command, Command::ProtectiveStop);
        assert_eq!(told[0].joint, Some(j3));
        // Nor does it get a setpoint while the arm is stopped; the others do.
        let sent: Vec<JointId> = c.step(25).iter().map(|sp| sp.joint).collect();
        assert_eq!(sent.len(), 3);
        assert!(!sent.contains(&j3), "{sent:?}");
        let g = gravity();
        c.on_state(&state(2, 8, Q[2], g[2], Faults::NONE), 21);
        assert_eq!(c.mode(), SupervisorMode::ProtectiveStop);
        // Its report does not show the stop (as if the command were lost): sent again.
        let again: Vec<SupervisorCommand> = c.take_commands().collect();
        assert_eq!(again.len(), 1, "{again:?}");
        assert_eq!(
            (again[0].joint, again[0].command),
            (Some(j3), Command::ProtectiveStop)
        );
        c.on_operator(&OperatorAction::Reset, 30).unwrap();
        // The lost agent's setpoints resume first (its stale-setpoint fault needs a fresh
        // one to clear), the reset follows two periods later.
        assert!(commands(&mut c).is_empty());
        assert_eq!(c.step(31).len(), 4, "J3 has its setpoint again");
        assert!(commands(&mut c).is_empty());
        c.step(32);
        assert_eq!(commands(&mut c), vec![Command::Reset]);
        report_all(&mut c, 12, &g, 33);
        assert_eq!(c.mode(), SupervisorMode::Running);
        assert_eq!(
            c.step(40).len(),
            4,
            "every joint runs again after the reset"
        );
    }

    #[test]
    fn sequence_numbers_start_at_the_base_so_a_restart_counts_on() {
        let base = 1_765_000_000_000_000;
        let mut c = core(Pacing::RealTime).with_sequence_base(base);
        report_all(&mut c, 0, &gravity(), 0);
        c.on_plant_liveliness(true, 0);
        for sp in c.step(0) {
            assert_eq!(sp.seq, base + 1, "{sp:?}");
        }
        c.on_plant_liveliness(false, 1);
        let stop: Vec<SupervisorCommand> = c.take_commands().collect();
        assert_eq!(stop[0].seq, base + 1);
    }

    #[test]
    fn silence_is_detected_after_the_configured_periods_not_before() {
        let mut c = running();
        let timeout = 10 * PERIOD_NS;
        for i in [0, 1, 3] {
            c.on_state(&state(i, 40, Q[i], gravity()[i], Faults::NONE), timeout);
        }
        c.check_deadlines(timeout);
        assert_eq!(c.mode(), SupervisorMode::Running);
        c.check_deadlines(timeout + 1);
        assert_eq!(c.mode(), SupervisorMode::ProtectiveStop);
        let d = &c.detections()[0];
        assert_eq!(
            d.cause,
            Cause::JointLost {
                joint: "J3".parse().unwrap(),
                how: "no state report"
            }
        );
        assert!((d.silence_ms.unwrap() - 40.0).abs() < 1e-3);
    }

    #[test]
    fn plant_loss_and_agent_faults_stop_everything() {
        let mut c = running();
        c.on_plant_liveliness(false, 1);
        assert_eq!(c.mode(), SupervisorMode::ProtectiveStop);
        assert_eq!(c.causes(), &[Cause::PlantLost]);

        let mut c = running();
        c.on_state(&state(1, 4, Q[1], 0.0, Faults::STALE_SENSOR), 1);
        assert_eq!(c.mode(), SupervisorMode::ProtectiveStop);
        assert!(c.causes()[0].to_string().contains("J2 latched StaleSensor"));
        // The stop the supervisor itself caused is not a new fault.
        let mut c = running();
        c.on_state(&state(1, 4, Q[1], 0.0, Faults::PROTECTIVE_STOP), 1);
        assert_eq!(c.mode(), SupervisorMode::Running);
    }

    #[test]
    fn estop_then_reset_needs_every_agent_clear() {
        let mut c = running();
        c.on_operator(&OperatorAction::EStop, 10).unwrap();
        assert_eq!(c.mode(), SupervisorMode::EStop);
        assert_eq!(commands(&mut c), vec![Command::EStop]);
        let err = c
            .on_operator(&OperatorAction::SetExercise(ExerciseSpec::Transparent), 11)
            .unwrap_err();
        assert!(err.to_string().contains("e-stop"), "{err}");
        c.on_operator(&OperatorAction::Reset, 12).unwrap();
        assert_eq!(commands(&mut c), vec![Command::Reset]);
        assert_eq!(c.mode(), SupervisorMode::Resetting);
        // One joint still latched: waits, then gives up and says why.
        let g = gravity();
        for k in 1..=10 {
            for i in 0..4 {
                let f = if i == 2 { Faults::E_STOP } else { Faults::NONE };
                c.on_state(&state(i, 4 * k, Q[i], g[i], f), 12 + k);
            }
        }
        assert_eq!(c.mode(), SupervisorMode::EStop);
        assert!(
            c.detections()
                .last()
                .unwrap()
                .cause
                .to_string()
                .contains("reset refused")
        );
        // A clean reset: running again, from transparent, through the start-up ramp.
        c.on_operator(&OperatorAction::Reset, 100).unwrap();
        report_all(&mut c, 100, &g, 101);
        assert_eq!(c.mode(), SupervisorMode::Running);
        assert!(c.causes().is_empty());
    }

    #[test]
    fn exercise_switch_is_bumpless() {
        let mut c = running();
        let g = gravity();
        let mut clock = (0u64, 0u64);
        let advance = |c: &mut SupervisorCore, q: &[f64; 4], clock: &mut (u64, u64)| {
            clock.0 += 4;
            clock.1 += PERIOD_NS;
            for i in 0..4 {
                c.on_state(&state(i, clock.0, q[i], g[i], Faults::NONE), clock.1);
            }
            c.step(clock.1).to_vec()
        };
        for _ in 0..300 {
            advance(&mut c, &Q, &mut clock);
        }
        let spec = ExerciseSpec::Joint {
            direction: Direction::Assist,
            stiffness_nm_per_rad: 100.0,
            damping_nms_per_rad: 0.0,
            reference: JointReference {
                joint: Some("J2".parse().unwrap()),
                amplitude_rad: 0.2,
                frequency_hz: 0.5,
            },
        };
        c.on_operator(&OperatorAction::SetExercise(spec), clock.1)
            .unwrap();
        let mut last = advance(&mut c, &Q, &mut clock);
        let mut largest: f64 = 0.0;
        let mut j2_peak: f64 = 0.0;
        for k in 0..500 {
            let sp = advance(&mut c, &Q, &mut clock);
            for (a, b) in sp.iter().zip(&last) {
                largest = largest.max((a.tau_s_d_nm() - b.tau_s_d_nm()).abs());
            }
            if k > 250 {
                j2_peak = j2_peak.max(sp[1].tau_l_d_nm.abs());
            }
            last = sp;
        }
        // d(w x)/dt <= w' |x| + |x'|: the crossfade's 1.5/ramp of the 20 Nm amplitude
        // (30 Nm/s) plus the spring's 100 Nm/rad x 0.2 rad x pi rad/s (62.8 Nm/s), at most
        // 0.37 Nm per 4 ms period. A jump would be the whole 20 Nm.
        assert!(largest < 0.38, "largest step {largest}");
        // After the ramp the exercise acts: J2's reference moves, the arm stays at Q.
        // 100 Nm/rad x 0.2 rad.
        assert!((j2_peak - 20.0).abs() < 0.1, "{j2_peak}");
        assert!(
            last[0].tau_l_d_nm.abs() < 1e-9,
            "J1's reference holds still"
        );
        let refused = ExerciseSpec::Joint {
            direction: Direction::Assist,
            stiffness_nm_per_rad: 1e6,
            damping_nms_per_rad: 0.0,
            reference: JointReference {
                joint: None,
                amplitude_rad: 0.0,
                frequency_hz: 0.0,
            },
        };
        assert!(
            c.on_operator(&OperatorAction::SetExercise(refused), clock.1)
                .is_err()
        );
        assert_eq!(c.counters().operator_refused, 1);
    }

    #[test]
    fn lockstep_steps_once_per_complete_tick() {
        let mut c = core(Pacing::Lockstep);
        assert_eq!(c.lockstep_tick_ready(0), None);
        report_all(&mut c, 0, &gravity(), 0);
        assert_eq!(c.lockstep_tick_ready(0), Some(0));
        c.step(0);
        assert_eq!(c.lockstep_tick_ready(0), None);
        for i in 0..3 {
            c.on_state(&state(i, 4, Q[i], 0.0, Faults::NONE), 1);
        }
        // Running: a joint's state is waited for (until the liveness timeout).
        assert_eq!(c.lockstep_tick_ready(1), None, "J4 has not reported tick 4");
        assert_eq!(c.lockstep_tick_ready(STARTUP_GRACE_NS * 2), None);
        c.on_state(&state(3, 4, Q[3], 0.0, Faults::NONE), 1);
        assert_eq!(c.lockstep_tick_ready(1), Some(4));
        // A lost joint is not waited for.
        c.on_agent_liveliness("J4".parse().unwrap(), true, 1);
        c.step(1);
        for i in 0..3 {
            c.on_state(&state(i, 8, Q[i], 0.0, Faults::NONE), 2);
        }
        c.on_agent_liveliness("J4".parse().unwrap(), false, 2);
        assert_eq!(c.lockstep_tick_ready(2), Some(8));
    }

    #[test]
    fn lockstep_start_up_does_not_wait_for_ever_for_a_silent_joint() {
        let mut c = core(Pacing::Lockstep);
        for i in 0..3 {
            c.on_state(&state(i, 0, Q[i], 0.0, Faults::NONE), 0);
        }
        assert_eq!(c.lockstep_tick_ready(0), None);
        assert_eq!(c.lockstep_tick_ready(STARTUP_GRACE_NS), None);
        assert_eq!(c.lockstep_tick_ready(STARTUP_GRACE_NS + 1), Some(0));
        assert!(
            c.step(STARTUP_GRACE_NS + 1).is_empty(),
            "no setpoints while waiting"
        );
        assert_eq!(c.mode(), SupervisorMode::Waiting);
    }

    /// A restarted supervisor that finds the agents stopped (by its predecessor, or by
    /// their own faults) does not start the arm over them: it stops, says why, and waits
    /// for the operator's reset.
    #[test]
    fn a_latched_fault_while_waiting_stops_the_arm_before_it_starts() {
        for latched in [
            Faults::PROTECTIVE_STOP,
            Faults::E_STOP,
            Faults::STALE_SETPOINT,
        ] {
            let mut c = core(Pacing::RealTime);
            let g = gravity();
            c.on_state(&state(0, 0, Q[0], g[0], latched), 0);
            assert_eq!(c.mode(), SupervisorMode::ProtectiveStop, "{latched}");
            assert_eq!(commands(&mut c), vec![Command::ProtectiveStop]);
            for i in 1..4 {
                c.on_state(&state(i, 0, Q[i], g[i], Faults::NONE), 0);
            }
            // The others' reports do not show the stop: after the period it went out in,
            // it goes to each of them.
            assert!(commands(&mut c).is_empty());
            c.step(1);
            for i in 1..4 {
                c.on_state(&state(i, 4, Q[i], g[i], Faults::NONE), 1);
            }
            let told: Vec<(Option<JointId>, Command)> =
                c.take_commands().map(|c| (c.joint, c.command)).collect();
            let others: Vec<_> = (1..4)
                .map(|i| (JointId::from_index(i).ok(), Command::ProtectiveStop))
                .collect();
            assert_eq!(told, others);
            assert_eq!(c.mode(), SupervisorMode::ProtectiveStop, "{latched}");
            assert!(c.causes()[0].to_string().contains("J1 latched"));
            c.on_operator(&OperatorAction::Reset, 1).unwrap();
            assert_eq!(commands(&mut c), vec![Command::Reset]);
            report_all(&mut c, 8, &g, 2);
            assert_eq!(c.mode(), SupervisorMode::Running, "{latched}");
        }
    }

    /// A stop that comes before every joint has reported must not hold a lockstep plant
    /// for good: the start-up grace still releases the ticks.
    #[test]
    fn lockstep_start_up_grace_holds_through_a_stop_before_every_joint_reported() {
        let mut c = core(Pacing::Lockstep);
        for i in 0..3 {
            c.on_state(&state(i, 0, Q[i], 0.0, Faults::NONE), 0);
        }
        c.on_operator(&OperatorAction::EStop, 0).unwrap();
        assert_eq!(c.mode(), SupervisorMode::EStop);
        assert_eq!(c.lockstep_tick_ready(0), None);
        assert_eq!(c.lockstep_tick_ready(STARTUP_GRACE_NS), None);
        assert_eq!(c.lockstep_tick_ready(STARTUP_GRACE_NS + 1), Some(0));
    }

    /// The status as it was built before the typed document, with `json!`, kept to pin
    /// that the document carries exactly the same fields and values.
    fn status_json_as_before(c: &SupervisorCore) -> serde_json::Value {
        use serde_json::json;
        let mut joints = BTreeMap::new();
        for (i, (joint, t)) in c.joints.iter().zip(&c.tracks).enumerate() {
            let s = t.state;
            let cl = t.last_clamped;
            let tau_s_d = cl.map(|c| c.tau_s_d_nm());
            joints.insert(
                joint.to_string(),
                json!({
                    "alive": !t.lost && t.token != Some(false),
                    "theta_l_rad": s.map(|s| s.theta_l_rad),
                    "theta_l_dot_rad_per_s": t.velocity_rad_per_s,
                    "tau_s_nm": s.map(|s| s.tau_s_nm),
                    "tau_s_hat_nm": s.map(|s| s.tau_s_hat_nm),
                    "tau_lg_hat_nm": s.map(|s| s.tau_lg_hat_nm),
                    "tau_l_hat_nm": s.map(|_| c.tau_l_hat[i]),
                    "tau_m_nm": s.map(|s| s.tau_m_nm),
                    "tau_s_d_nm": tau_s_d,
                    "tau_l_d_nm": cl.map(|c| c.tau_l_d_nm),
                    "tau_g_nm": c.last_tau_g.get(i).copied(),
                    "error_nm": s.zip(tau_s_d).map(|(s, d)| s.tau_s_hat_nm - d),
                    "limited": cl.map_or_else(Vec::new, |c| c.limited.names()),
                    "limit_events": t.limit_events,
                    "faults_active": s.map(|s| s.faults_active.to_string()),
                    "faults_latched": s.map(|s| s.faults_latched.to_string()),
                    "sensor_tick": s.map(|s| s.sensor_tick),
                    "jitter_p99_us": s.map(|s| s.timing.period_jitter_p99_us),
                    "late": s.map(|s| s.timing.late_count),
                    "missed": s.map(|s| s.timing.missed_count),
                }),
            );
        }
        json!({
            "mode": c.mode.name(),
            "pacing": c.settings.pacing,
            "time_s": c.time_s(),
            "exercise": c.exercise.as_ref().map(|e| e.spec().name()),
            "ramping": c.fade.is_some(),
            "handle_force_limited": c.force_limited,
            "patient_force": c.force_estimate.map(|e| json!({
                "point": c.settings.force_point.frame(),
                "force_n": c.force_filtered_n,
                "magnitude_n": c.force_filtered_n.map(|f| f.iter().map(|v| v * v).sum::<f64>().sqrt()),
                "filter_s": FORCE_FILTER_S,
                "force_raw_n": e.force_n,
                "observable_directions": e.observable_directions,
                "min_singular_value_m": e.min_singular_value_m,
                "residual_nm": e.residual_nm,
                "unobservable_direction": (e.observable_directions < 3).then_some(e.weakest_direction),
            })),
            "causes": c.causes.iter().map(ToString::to_string).collect::<Vec<_>>(),
            "detections": c.detections,
            "plant_alive": c.plant_token != Some(false),
            "joints": joints,
            "counters": c.counters,
        })
    }

    fn assert_status_as_before(c: &SupervisorCore) {
        let typed = serde_json::to_value(c.status()).unwrap();
        let before = status_json_as_before(c);
        assert_eq!(typed, before);
        // Keys are sorted either way: the text is byte for byte the same.
        assert_eq!(typed.to_string(), before.to_string());
    }

    #[test]
    fn the_status_document_is_the_json_of_before() {
        // Waiting, nothing reported.
        let mut c = core(Pacing::RealTime);
        assert_status_as_before(&c);
        // Running through the ramp, with a force estimate, limits and an exercise.
        let g = gravity();
        report_all(&mut c, 0, &g, 0);
        for i in 0..4 {
            c.on_agent_liveliness(JointId::from_index(i).unwrap(), true, 0);
        }
        c.on_plant_liveliness(true, 0);
        for k in 0..10u64 {
            report_all(&mut c, 4 * k, &g, k * PERIOD_NS);
            c.step(k * PERIOD_NS);
        }
        assert!(c.force_estimate().is_some());
        assert_status_as_before(&c);
        // Stopped: a token gone, a fault, detections with and without silence.
        c.on_agent_liveliness("J3".parse().unwrap(), false, 50 * PERIOD_NS);
        c.on_state(
            &state(1, 48, Q[1], g[1], Faults::STALE_SENSOR),
            51 * PERIOD_NS,
        );
        c.step(52 * PERIOD_NS);
        c.on_operator(&OperatorAction::EStop, 53 * PERIOD_NS)
            .unwrap();
        assert!(c.detections().len() >= 3);
        assert_status_as_before(&c);
    }

    #[test]
    fn operator_results_say_what_was_done_and_the_mode() {
        let mut c = running();
        let done = c.on_operator(&OperatorAction::ProtectiveStop, 1).unwrap();
        assert_eq!(done.done, "protective stop sent to every joint");
        assert_eq!(done.mode, SupervisorMode::ProtectiveStop);
        let done = c.on_operator(&OperatorAction::Reset, 2).unwrap();
        assert_eq!(
            done.done,
            "reset sent; running again once every agent reports no latched fault"
        );
        assert_eq!(done.mode, SupervisorMode::Resetting);
    }

    #[test]
    fn envelope_outside_the_model_is_refused() {
        let config = SystemConfig::embedded().unwrap();
        let joints: Vec<JointId> = vec!["J4".parse().unwrap()];
        let sup = config.supervisor.clone().unwrap();
        let model = ExoModel::load(
            None,
            &joints,
            &BTreeMap::from([
                (String::from("J1"), 0.0),
                (String::from("J2"), 0.0),
                (String::from("J3"), 0.0),
                (String::from("J5"), 0.0),
            ]),
        )
        .unwrap();
        let mut e = config.joints["J4"].envelope.unwrap();
        e.angle_max_rad = 3.0;
        let err = SupervisorCore::new(
            model,
            Settings {
                config: sup,
                envelopes: vec![e],
                pacing: Pacing::RealTime,
                plant_period_s: 1e-3,
                lockstep_timeout_ns: 1,
                initial_exercise: ExerciseSpec::Transparent,
                force_point: ContactPoint::Handle,
            },
        )
        .unwrap_err();
        assert!(
            err.to_string().contains("J4") && err.to_string().contains("2.3"),
            "{err}"
        );
    }
}
