//! The agent's core: one joint's regulator wrapped in its local safety rules, driven by
//! events (a sensor sample, a setpoint, a supervisor command, a clock tick) with the time
//! passed in. No I/O and no clock of its own, so every fault path is a unit test; the
//! `joint-agent run` binary only feeds it what arrives and sends what it returns.
//!
//! # Clocks
//! - `now_ns` is the agent's monotonic wall clock. It judges staleness in real time and
//!   stamps what the agent sends.
//! - Plant time `t = tick * period` (from the sensor sample) drives everything that must
//!   be repeatable: local setpoint profiles, the protective-stop ramp and its torque-off
//!   timer. In lockstep it is simulated time, in real time it advances with the clock, so
//!   both modes run the same code.
//! - In lockstep, staleness is judged by gaps in the plant's ticks (deterministic), plus
//!   a generous wall-clock timeout that catches a plant or supervisor that stopped.
//!
//! # Modes and faults
//! The mode follows from the latched faults (see [`AgentMode`]):
//!
//! | fault | raised when | effect | cleared by a reset when |
//! |---|---|---|---|
//! | `StaleSensor` | a tick gap larger than `sensor_timeout_periods` between two samples (so also after the agent itself stalled while the plant ran on); in real time also no sample for that long on the wall clock (`on_tick`, and the step on the sample that ends the silence); in lockstep no sample for `lockstep_timeout_ms` | torque off | a fresh sample arrived |
//! | `SensorOutOfRange` | `|tau_s| >= sensor_range_nm` (the hub is on its stop) | torque off | the last sample is in range |
//! | `SensorNotFinite` | a sensor field is NaN or infinite (also when the wire decoder rejected a sample for it) | torque off | the last sample is finite |
//! | `EStop` | an `EStop` command | torque off at once | always (the operator's reset is the cause going away) |
//! | `StaleSetpoint` | no supervisor setpoint for `setpoint_timeout_periods` (after the first one) | protective stop | a fresh setpoint (or a local profile) |
//! | `ProtectiveStop` | a `ProtectiveStop` command; also active during a stale-setpoint stop | protective stop | always |
//! | `MotorTorqueLimited`, `TorqueRateLimited` | the regulator clamped the command this step | none (reported, counted) | not latched |
//! | `StaleInteractionSensor` | the shaping is `interaction-loop` and no handle-sensor sample is fresh (within `sensor_timeout_periods`, by ticks in lockstep, by the wall clock in real time) | `tau_s^D = tau_l^D + tau_g` this step (reported, counted) | not latched |
//!
//! A protective stop holds the last gravity term, ramps the interaction term linearly to
//! zero over `ramp_s`, and switches the torque off if it is still in force
//! `protective_torque_off_s` after it started. A stop that starts while the torque is
//! already off keeps it off. Nothing ever restarts by itself: only a `Reset` clears
//! latched faults, one by one, each only if its cause is gone.
//!
//! Every fault has a count of occurrences (rising edges of its condition). Replayed or
//! out-of-order sequence numbers and messages for another joint are rejected and counted.
//!
//! # Setpoint shaping
//! `tau_s^D` comes from the terms in force (`tau_l^D`, `tau_g`, from the supervisor, a
//! local profile or the stop's ramp) by the joint's [`Shaping`]: the paper's simple law,
//! the link-acceleration law (a [`LinkAccelerationEstimator`] on the link encoder runs on
//! every sample) or the interaction-torque loop on the handle sensor's
//! [`InteractionSample`]s, which the binary hands in before the sensor sample of the same
//! tick.

use protocol::FrictionConfig;
use protocol::status::agent::{
    AgentCoreSummary, AgentCounters, AgentInfo, AgentLimits, AgentSafety, AgentStatus, AgentTuning,
    DecodeErrors, DelayMargins, FallbackInfo, LateSampleStatus, SetpointSourceDoc,
};
use protocol::{
    ActuatorConfig, Command, Faults, GainScheduleConfig, InteractionSample, JointId, JointState,
    MotorCommand, Pacing, SensorSample, Setpoint, SupervisorCommand,
};
use serde::Serialize;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use thiserror::Error;

use crate::design::{DesignError, Law};
use crate::fallback::{FallbackRule, LateSampleMonitor, LawInForce, MonitorState};
use crate::model::{Filter, FrictionModel, JointModel, Measurement, SetpointGain, Tuning};
use crate::regulator::{LawGains, Regulator, StepInput, TorqueLimits};
use crate::retune::{self, Candidate, DesignInputs, FallbackLaw, TuneRules};
use crate::schedule::{GainSchedule, ScheduleError};
use crate::setpoint::SetpointProfile;
use crate::shaping::{self, LinkAccelerationEstimator, Shaping};
use crate::timing::TimingStats;
use protocol::validate::{self, ValueError};

#[cfg(test)]
mod model_tests;
mod snapshot;
pub use snapshot::{
    COUNTERS, CoreOutputs, CoreSnapshot, FAULT_COUNTS, HeldInteractionState, HeldSetpointState,
    StopState, counters_from_array, counters_to_array,
};

/// Which design the regulator runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DesignKind {
    /// The discrete-time LQG design for the loop period (default).
    Discrete,
    /// The paper's continuous gains run naively at the period, for comparison.
    Continuous,
}

impl DesignKind {
    pub const fn name(self) -> &'static str {
        match self {
            DesignKind::Discrete => "discrete",
            DesignKind::Continuous => "continuous",
        }
    }
}

impl std::fmt::Display for DesignKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for DesignKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "discrete" => Ok(DesignKind::Discrete),
            "continuous" => Ok(DesignKind::Continuous),
            other => Err(format!("design {other:?}: expected discrete or continuous")),
        }
    }
}

/// Where `tau_s^D` comes from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SetpointSource {
    /// The supervisor's [`Setpoint`] messages.
    Supervisor,
    /// A local profile of plant time (commissioning and tests). It is taken as the
    /// interaction term, with no gravity term.
    Local(SetpointProfile),
}

/// Everything that configures an agent besides its actuator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgentParams {
    pub joint: JointId,
    pub law: Law,
    pub design: DesignKind,
    /// Cancel the configured friction model (paper eq. 5).
    pub friction_model: bool,
    pub period_s: f64,
    pub timing: Pacing,
    pub setpoint: SetpointSource,
    pub sensor_timeout_periods: u32,
    pub lockstep_timeout_ms: u64,
    pub setpoint_timeout_periods: u32,
    pub ramp_s: f64,
    pub protective_torque_off_s: f64,
    /// Live tuning: the smallest delay margin (periods, free and clamped link) a new
    /// design must keep to be accepted.
    pub tune_min_delay_margin_periods: usize,
    /// Live tuning: how long the old law's torque takes to fade into the new one's after
    /// a swap, s (smoothstep; 0: switch the law at once, the rate limit only).
    pub retune_transfer_s: f64,
    /// How `tau_s^D` is set from `tau_l^D` and `tau_g` (the paper's three ways).
    pub shaping: Shaping,
    /// Bandwidth of the link-acceleration estimate the `acceleration` shaping uses, Hz.
    pub link_acceleration_bandwidth_hz: f64,
    /// The design's weights (`None`: the law's, from the actuator's configuration).
    pub tuning: Option<Tuning>,
    /// Fall back to the actuator's `late_sample_fallback` law while samples come late
    /// (where it has one).
    pub late_sample_fallback: bool,
    /// What the Kalman filter reads: the sensor alone (the paper's) or the encoders'
    /// deflection too.
    pub filter: Filter,
    /// The law's set-point gain: the design's (the paper's) or for a unit static ratio.
    pub setpoint_gain: SetpointGain,
    /// Schedule the design over the link inertia the supervisor's setpoints carry, with
    /// this table (None: the one design, the paper's way).
    pub gain_schedule: Option<GainScheduleConfig>,
}

impl AgentParams {
    /// The acceptance rules of a retune.
    pub fn tune_rules(&self) -> TuneRules {
        TuneRules {
            min_delay_margin_periods: self.tune_min_delay_margin_periods,
            ..TuneRules::default()
        }
    }

    /// The defaults of `joint-agent run` for `joint`.
    pub fn new(joint: JointId) -> Self {
        Self {
            joint,
            law: Law::Jtf1,
            design: DesignKind::Discrete,
            friction_model: false,
            period_s: 1e-3,
            timing: Pacing::RealTime,
            setpoint: SetpointSource::Supervisor,
            sensor_timeout_periods: 5,
            lockstep_timeout_ms: 2000,
            setpoint_timeout_periods: 20,
            ramp_s: 0.5,
            protective_torque_off_s: 2.0,
            tune_min_delay_margin_periods: 2,
            retune_transfer_s: 0.5,
            shaping: Shaping::Simple,
            link_acceleration_bandwidth_hz: shaping::DEFAULT_BANDWIDTH_HZ,
            tuning: None,
            late_sample_fallback: true,
            filter: Filter::Torque,
            setpoint_gain: SetpointGain::Design,
            gain_schedule: None,
        }
    }
}

/// Why an agent could not be built. The binary refuses to start on any of these.
#[derive(Debug, Error)]
pub enum AgentError {
    #[error(transparent)]
    Value(#[from] ValueError),
    #[error("--friction-model: the actuator of {joint} has no friction model in the configuration")]
    NoFrictionModel { joint: JointId },
    #[error("design rejected for {joint} ({law}, {design})")]
    Design {
        joint: JointId,
        law: &'static str,
        design: &'static str,
        #[source]
        source: DesignError,
    },
    #[error("late_sample_fallback: the fallback law (q1 {q1}) does not design for {joint}")]
    Fallback {
        joint: JointId,
        q1: f64,
        #[source]
        source: DesignError,
    },
    #[error("--gain-schedule for {joint}: {source}")]
    Schedule {
        joint: JointId,
        #[source]
        source: ScheduleError,
    },
}

/// Why a message was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum Rejection {
    #[error("message for joint {got}, this agent is {expected}")]
    WrongJoint { expected: JointId, got: JointId },
    #[error("sequence number {seq} is not after the last one seen ({last})")]
    Replayed { seq: u64, last: u64 },
    #[error("command addressed to another joint")]
    NotAddressed,
    #[error("setpoint ignored: this agent follows a local profile")]
    LocalProfile,
    #[error("setpoint has a non-finite value")]
    NotFinite,
    #[error("interaction sample ignored: this joint's shaping does not read a handle sensor")]
    NoInteractionLoop,
}

/// What the joint is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum AgentMode {
    /// No setpoint yet (or no sensor sample yet): torque off, not a fault.
    Idle,
    /// Following the setpoint.
    Running,
    /// Holding gravity while the interaction term ramps to zero.
    ProtectiveStop,
    /// Motor torque exactly zero until a reset.
    TorqueOff,
}

impl AgentMode {
    pub const fn name(self) -> &'static str {
        match self {
            AgentMode::Idle => "idle",
            AgentMode::Running => "running",
            AgentMode::ProtectiveStop => "protective-stop",
            AgentMode::TorqueOff => "torque-off",
        }
    }
}

/// Faults that switch the torque off.
pub const TORQUE_OFF_FAULTS: Faults = Faults::STALE_SENSOR
    .union(Faults::SENSOR_OUT_OF_RANGE)
    .union(Faults::SENSOR_NOT_FINITE)
    .union(Faults::E_STOP);
/// Faults that put the joint in its protective stop.
pub const STOP_FAULTS: Faults = Faults::STALE_SETPOINT.union(Faults::PROTECTIVE_STOP);
/// Conditions judged anew on every sample.
const PER_SAMPLE: Faults = Faults::SENSOR_OUT_OF_RANGE
    .union(Faults::SENSOR_NOT_FINITE)
    .union(Faults::MOTOR_TORQUE_LIMITED)
    .union(Faults::TORQUE_RATE_LIMITED)
    .union(Faults::STALE_INTERACTION_SENSOR);
/// Conditions that latch.
const LATCHING: Faults = TORQUE_OFF_FAULTS.union(STOP_FAULTS);

/// The supervisor setpoint in use.
#[derive(Debug, Clone, Copy, PartialEq)]
struct HeldSetpoint {
    seq: u64,
    tau_l_d_nm: f64,
    tau_g_nm: f64,
    tau_s_d_rate_nm_per_s: Option<f64>,
    received_ns: u64,
    /// Tick of the last sample when it arrived (lockstep staleness).
    received_tick: u64,
}

/// The handle sensor's latest sample.
#[derive(Debug, Clone, Copy, PartialEq)]
struct HeldInteraction {
    seq: u64,
    tick: u64,
    tau_l_nm: f64,
    received_ns: u64,
}

/// A protective stop in progress.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Stop {
    /// Plant time at which it started.
    start_s: f64,
    tau_l_d_start_nm: f64,
    tau_g_hold_nm: f64,
    /// The torque is off for the rest of the stop (timer expired, or it was off already).
    torque_off: bool,
}

/// The parts of the info fixed at start-up (the gains and the design report change with
/// a retune).
#[derive(Debug, Clone)]
struct InfoStatic {
    actuator: ActuatorConfig,
    friction_model: Option<FrictionConfig>,
    setpoint_source: SetpointSourceDoc,
    gains_in_force: Value,
    closed_loop_spectral_radius: f64,
    limits: AgentLimits,
    safety: AgentSafety,
    design_report: Value,
}

/// One joint's agent: regulator, setpoint handling and local safety.
#[derive(Debug, Clone)]
pub struct AgentCore {
    params: AgentParams,
    sensor_range_nm: f64,
    regulator: Regulator,
    /// What the regulator in force was designed from.
    inputs: DesignInputs,
    /// Its delay margins (None: it fails the retune rules, shown as null).
    margins: Option<retune::Margins>,
    retuned_count: u64,
    /// The last sample's tick when the last retune was installed (the new regulator ran
    /// from the next sample on).
    retuned_after_tick: Option<u64>,
    info_static: InfoStatic,
    last_sample: Option<SensorSample>,
    last_sample_ns: u64,
    setpoint: Option<HeldSetpoint>,
    last_command_seq: Option<u64>,
    stop: Option<Stop>,
    active: Faults,
    latched: Faults,
    fault_counts: [u64; Faults::NAMED.len()],
    counters: AgentCounters,
    timing: TimingStats,
    command_seq: u64,
    state_seq: u64,
    last_event_ns: u64,
    tau_m_nm: f64,
    tau_l_d_nm: f64,
    tau_g_nm: f64,
    /// The desired sensor torque of the last step (after shaping).
    tau_s_d_nm: f64,
    link_acceleration: LinkAccelerationEstimator,
    interaction: Option<HeldInteraction>,
    /// Simulation studies only: the states the next step uses instead of the filter's
    /// ([`AgentCore::use_exact_states`]).
    exact_states: Option<[f64; 4]>,
    /// The law of the design in force (the regulator runs it or the fallback's).
    nominal_gains: LawGains,
    /// The fallback law and the rule that puts it in force (None: no fallback).
    fallback: Option<(FallbackLaw, LateSampleMonitor)>,
    /// The designs over the link inertia (None: the one design).
    schedule: Option<GainSchedule>,
}

fn positive_periods(flag: &str, periods: u32) -> Result<u32, ValueError> {
    if periods == 0 {
        Err(ValueError::new(flag, 0.0, "must be at least 1"))
    } else {
        Ok(periods)
    }
}

impl AgentCore {
    /// Designs the regulator for `actuator` and checks the sampled closed loop (estimated
    /// states, no delay) is stable; any rejection is an error.
    pub fn new(actuator: &ActuatorConfig, params: AgentParams) -> Result<Self, AgentError> {
        validate::positive("--period", params.period_s)?;
        validate::positive("--ramp-s", params.ramp_s)?;
        validate::non_negative("--protective-torque-off-s", params.protective_torque_off_s)?;
        validate::non_negative("--retune-transfer-s", params.retune_transfer_s)?;
        positive_periods("--sensor-timeout-periods", params.sensor_timeout_periods)?;
        positive_periods(
            "--setpoint-timeout-periods",
            params.setpoint_timeout_periods,
        )?;
        if params.lockstep_timeout_ms == 0 {
            return Err(ValueError::new("--lockstep-timeout-ms", 0.0, "must be at least 1").into());
        }
        params.shaping.validate()?;
        let link_acceleration =
            LinkAccelerationEstimator::new(params.link_acceleration_bandwidth_hz)?;
        let joint = params.joint;
        let rejected = |source: DesignError| AgentError::Design {
            joint,
            law: params.law.name(),
            design: params.design.name(),
            source,
        };
        let model = JointModel::from_actuator(actuator).map_err(|e| rejected(e.into()))?;
        let tuning = match params.tuning {
            Some(tuning) => tuning,
            None => Tuning::for_law_and_filter(actuator, params.law, params.filter)
                .map_err(|e| rejected(e.into()))?,
        };
        let limits = TorqueLimits::new(
            actuator.motor_torque_max_nm,
            actuator.motor_torque_rate_max_nm_per_s,
        )?;
        let friction = if params.friction_model {
            let config = actuator
                .friction
                .as_ref()
                .ok_or(AgentError::NoFrictionModel { joint })?;
            Some(FrictionModel::from_config(config)?)
        } else {
            None
        };
        let inputs = DesignInputs {
            model,
            tuning,
            law: params.law,
            design: params.design,
            period_s: params.period_s,
            limits,
            friction,
            measurement: params.filter.measurement(actuator)?,
            setpoint_gain: params.setpoint_gain,
        };
        let built = retune::build(&inputs).map_err(rejected)?;
        let fallback = match (&actuator.late_sample_fallback, params.late_sample_fallback) {
            (Some(config), true) => {
                let mut rule = FallbackRule::from_config(config, params.sensor_timeout_periods)?;
                if inputs.measurement != Measurement::Torque {
                    // A filter that fuses the deflection falls back at any missed samples,
                    // regular or not: its fallback pair is the sensor-only filter and the
                    // slower law (the nominal law on the sensor-only filter swung J1
                    // 5.9 Nm at every 4th sample, the pair 2.5).
                    rule.enter_gap_change_per_sample = 0.0;
                    rule.leave_gap_change_per_sample = 0.0;
                }
                let law = retune::build_fallback(&inputs, built.regulator.gains(), config.q1)
                    .map_err(|source| AgentError::Fallback {
                        joint,
                        q1: config.q1,
                        source,
                    })?;
                Some((law, LateSampleMonitor::new(rule)))
            }
            _ => None,
        };
        let rules = params.tune_rules();
        let schedule = params
            .gain_schedule
            .map(|config| {
                GainSchedule::design(
                    &inputs,
                    &config,
                    fallback.as_ref().map(|(law, _)| law.tuning.q1),
                    &rules,
                )
            })
            .transpose()
            .map_err(|source| AgentError::Schedule { joint, source })?;
        // Shown, not enforced at start-up (the configured design is the commissioned one);
        // a retune must keep the configured minimum.
        let shown = TuneRules {
            min_delay_margin_periods: 0,
            ..rules
        };
        let margins = retune::check_margins(&built.regulator, &model, &shown).ok();
        let radius = built.closed_loop_radius;
        let setpoint_source = match params.setpoint {
            SetpointSource::Supervisor => SetpointSourceDoc::Supervisor,
            SetpointSource::Local(profile) => SetpointSourceDoc::Local(json!(profile)),
        };
        let info_static = InfoStatic {
            actuator: actuator.clone(),
            friction_model: friction.map(|f| FrictionConfig {
                coulomb_nm: f.coulomb_nm,
                velocity_scale_rad_per_s: f.velocity_scale_rad_per_s,
                onset: f.onset,
            }),
            setpoint_source,
            gains_in_force: built.gains,
            closed_loop_spectral_radius: radius,
            limits: AgentLimits {
                motor_torque_max_nm: limits.tau_max_nm,
                motor_torque_rate_max_nm_per_s: limits.rate_max_nm_per_s,
                sensor_range_nm: actuator.sensor_range_nm,
            },
            safety: AgentSafety {
                sensor_timeout_periods: params.sensor_timeout_periods,
                lockstep_timeout_ms: params.lockstep_timeout_ms,
                setpoint_timeout_periods: params.setpoint_timeout_periods,
                ramp_s: params.ramp_s,
                protective_torque_off_s: params.protective_torque_off_s,
            },
            design_report: built.design_report,
        };
        Ok(Self {
            params,
            sensor_range_nm: actuator.sensor_range_nm,
            nominal_gains: *built.regulator.gains(),
            fallback,
            schedule,
            regulator: built.regulator,
            inputs,
            margins,
            retuned_count: 0,
            retuned_after_tick: None,
            info_static,
            last_sample: None,
            last_sample_ns: 0,
            setpoint: None,
            last_command_seq: None,
            stop: None,
            active: Faults::NONE,
            latched: Faults::NONE,
            fault_counts: [0; Faults::NAMED.len()],
            counters: AgentCounters::default(),
            timing: TimingStats::new(params.period_s),
            command_seq: 0,
            state_seq: 0,
            last_event_ns: 0,
            tau_m_nm: 0.0,
            tau_l_d_nm: 0.0,
            tau_g_nm: 0.0,
            tau_s_d_nm: 0.0,
            link_acceleration,
            interaction: None,
            exact_states: None,
        })
    }

    /// Simulation studies only (the paper's Fig. 7 ignores measurement errors): the next
    /// sample's step feeds the law `x = [tau_s, tau_s', d, integral]` (the plant's true
    /// states) instead of the filter's estimate. A deployed agent never calls this.
    pub fn use_exact_states(&mut self, x: [f64; 4]) {
        self.exact_states = Some(x);
    }

    /// The last sample stepped.
    pub fn last_sample(&self) -> Option<&SensorSample> {
        self.last_sample.as_ref()
    }

    /// The desired sensor torque of the last step (after shaping), Nm.
    pub fn tau_s_d_nm(&self) -> f64 {
        self.tau_s_d_nm
    }

    /// The desired interaction torque of the last step, Nm.
    pub fn tau_l_d_nm(&self) -> f64 {
        self.tau_l_d_nm
    }

    pub fn params(&self) -> &AgentParams {
        &self.params
    }
    pub fn regulator(&self) -> &Regulator {
        &self.regulator
    }
    pub fn counters(&self) -> &AgentCounters {
        &self.counters
    }
    pub fn faults_active(&self) -> Faults {
        self.active
    }
    pub fn faults_latched(&self) -> Faults {
        self.latched
    }
    /// Occurrences of `fault` (a single named fault) since start.
    pub fn fault_count(&self, fault: Faults) -> u64 {
        Faults::NAMED
            .iter()
            .position(|(f, _)| *f == fault)
            .map_or(0, |i| self.fault_counts[i])
    }
    /// The motor torque last commanded.
    pub fn tau_m_nm(&self) -> f64 {
        self.tau_m_nm
    }
    pub fn timing(&self) -> protocol::LoopTiming {
        self.timing.snapshot()
    }

    fn period_ns(&self) -> u64 {
        (self.params.period_s * 1e9).round() as u64
    }

    fn periods_ns(&self, periods: u32) -> u64 {
        self.period_ns().saturating_mul(u64::from(periods))
    }

    /// The longest wall-clock silence between sensor samples before `StaleSensor`.
    fn sensor_silence_limit_ns(&self) -> u64 {
        match self.params.timing {
            Pacing::RealTime => self.periods_ns(self.params.sensor_timeout_periods),
            Pacing::Lockstep => self.lockstep_timeout_ns(),
        }
    }

    /// Whether [`Self::on_sensor`] would take this sample as the next one (this joint's,
    /// newer than the last), without taking it.
    pub fn is_next_sample(&self, sample: &SensorSample) -> bool {
        sample.joint == self.params.joint && self.last_sample.is_none_or(|l| sample.seq > l.seq)
    }

    fn lockstep_timeout_ns(&self) -> u64 {
        self.params.lockstep_timeout_ms.saturating_mul(1_000_000)
    }

    fn plant_time_s(&self) -> f64 {
        self.last_sample
            .map_or(0.0, |s| s.tick as f64 * self.params.period_s)
    }

    /// Raises a condition: counts it if it was not already present, latches it if it
    /// latches.
    fn raise(&mut self, faults: Faults) {
        for (i, (fault, _)) in Faults::NAMED.iter().enumerate() {
            if faults.contains(*fault) && !self.active.contains(*fault) {
                self.fault_counts[i] += 1;
            }
        }
        self.active.insert(faults);
        self.latched.insert(faults & LATCHING);
    }

    /// Raises per-sample conditions, counting those not present in `before`.
    fn raise_per_sample(&mut self, conditions: Faults, before: Faults) {
        let counted = self.active;
        // Pretend the ones present last sample are still there, so they are not counted.
        self.active.insert(before & conditions);
        self.raise(conditions);
        self.active = counted | conditions;
    }

    /// The mode the latched faults and the inputs put the joint in.
    pub fn mode(&self) -> AgentMode {
        if self.latched.intersects(TORQUE_OFF_FAULTS) {
            return AgentMode::TorqueOff;
        }
        if self.latched.intersects(STOP_FAULTS) {
            return match self.stop {
                Some(stop) if !stop.torque_off => AgentMode::ProtectiveStop,
                _ => AgentMode::TorqueOff,
            };
        }
        let have_setpoint = match self.params.setpoint {
            SetpointSource::Local(_) => true,
            SetpointSource::Supervisor => self.setpoint.is_some(),
        };
        if self.last_sample.is_some() && have_setpoint {
            AgentMode::Running
        } else {
            AgentMode::Idle
        }
    }

    /// Enters the protective stop from the current terms (no-op if already stopping).
    fn begin_stop(&mut self) {
        if self.stop.is_some() {
            return;
        }
        // A stop never switches the torque on: from idle or torque-off it stays off.
        let torque_was_on = matches!(self.mode_before_stop(), AgentMode::Running);
        self.stop = Some(Stop {
            start_s: self.plant_time_s(),
            tau_l_d_start_nm: self.tau_l_d_nm,
            tau_g_hold_nm: self.tau_g_nm,
            torque_off: !torque_was_on,
        });
    }

    /// The mode ignoring the stop faults (what the joint was doing when a stop begins).
    fn mode_before_stop(&self) -> AgentMode {
        if self.latched.intersects(TORQUE_OFF_FAULTS) {
            return AgentMode::TorqueOff;
        }
        match self.stop {
            Some(stop) if stop.torque_off => AgentMode::TorqueOff,
            Some(_) => AgentMode::ProtectiveStop,
            None => {
                let have_setpoint = match self.params.setpoint {
                    SetpointSource::Local(_) => true,
                    SetpointSource::Supervisor => self.setpoint.is_some(),
                };
                if self.last_sample.is_some() && have_setpoint {
                    AgentMode::Running
                } else {
                    AgentMode::Idle
                }
            }
        }
    }

    fn raise_stale_setpoint(&mut self) {
        if !self.active.contains(Faults::STALE_SETPOINT) {
            // The stop is counted as in force too, so the supervisor and the logs see why
            // the joint is ramping.
            // A stop the supervisor commanded stays latched as such.
            let commanded = self.latched.contains(Faults::PROTECTIVE_STOP);
            self.raise(Faults::STALE_SETPOINT | Faults::PROTECTIVE_STOP);
            if !commanded {
                self.latched.remove(Faults::PROTECTIVE_STOP);
            }
            self.latched.insert(Faults::STALE_SETPOINT);
            self.begin_stop();
        }
    }

    /// Whether the setpoint is too old; `tick` is the current sample's (lockstep), `None`
    /// between samples (then only the wall-clock timeout applies in lockstep).
    fn setpoint_stale(&self, now_ns: u64, tick: Option<u64>) -> bool {
        let Some(sp) = self.setpoint else {
            return false;
        };
        let wall_age_ns = now_ns.saturating_sub(sp.received_ns);
        match self.params.timing {
            Pacing::RealTime => wall_age_ns > self.periods_ns(self.params.setpoint_timeout_periods),
            Pacing::Lockstep => {
                let tick_age = tick.map_or(0, |t| t.saturating_sub(sp.received_tick));
                tick_age > u64::from(self.params.setpoint_timeout_periods)
                    || wall_age_ns > self.lockstep_timeout_ns()
            }
        }
    }

    fn check_setpoint_age(&mut self, now_ns: u64, tick: Option<u64>) {
        if self.setpoint_stale(now_ns, tick) {
            self.raise_stale_setpoint();
        }
    }

    /// Switches the torque off between samples: returns the zero command to send now
    /// (echoing the last sample) if the torque was not already zero.
    fn torque_off_now(&mut self, now_ns: u64) -> Option<MotorCommand> {
        self.regulator.set_torque_off();
        if self.tau_m_nm == 0.0 {
            return None;
        }
        self.tau_m_nm = 0.0;
        Some(self.command(now_ns))
    }

    fn command(&mut self, now_ns: u64) -> MotorCommand {
        self.command_seq += 1;
        let (sensor_seq, sensor_tick, sensor_timestamp_ns) = self
            .last_sample
            .map_or((0, 0, 0), |s| (s.seq, s.tick, s.timestamp_ns));
        MotorCommand {
            joint: self.params.joint,
            seq: self.command_seq,
            timestamp_ns: now_ns,
            tau_m_nm: self.tau_m_nm,
            sensor_seq,
            sensor_tick,
            sensor_timestamp_ns,
        }
    }

    /// One control step on a sensor sample: exactly one regulator step, and the command
    /// that answers the sample. Rejected samples (wrong joint, replayed) get no answer.
    pub fn on_sensor(
        &mut self,
        sample: &SensorSample,
        now_ns: u64,
    ) -> Result<MotorCommand, Rejection> {
        if sample.joint != self.params.joint {
            self.counters.sensor_wrong_joint += 1;
            return Err(Rejection::WrongJoint {
                expected: self.params.joint,
                got: sample.joint,
            });
        }
        let previous = self.last_sample;
        if let Some(last) = previous
            && sample.seq <= last.seq
        {
            self.counters.sensor_replayed += 1;
            return Err(Rejection::Replayed {
                seq: sample.seq,
                last: last.seq,
            });
        }
        self.last_event_ns = now_ns;
        self.counters.samples += 1;

        // Timing and sensor staleness.
        let mut tick_gap_stale = false;
        let mut wall_gap_stale = false;
        let mut missed_periods = 0u64;
        if let Some(last) = previous {
            let tick_gap = sample.tick.saturating_sub(last.tick);
            missed_periods = tick_gap.saturating_sub(1);
            self.timing.record_missed(tick_gap.saturating_sub(1));
            // Samples were lost: the estimate ran open for that long of plant time.
            tick_gap_stale = tick_gap > u64::from(self.params.sensor_timeout_periods);
            // Judged here in real time too: an agent that was itself stalled (descheduled,
            // stopped) while the plant ran on wakes to a backlog before `on_tick` can judge
            // the wall clock, and must not step on.
            if self.params.timing == Pacing::RealTime {
                let interval_ns = now_ns.saturating_sub(self.last_sample_ns);
                self.timing.record_interval(interval_ns);
                // And the wall clock's silence before this sample, which `on_tick` judges
                // only if it runs first: after a stall of the whole machine, the plant
                // included, the first sample may be stepped before it. A plant that then
                // catches up steps its missed ticks back to back, so the agent's answers
                // would land many plant ticks late, beyond what its design tolerates.
                wall_gap_stale = interval_ns > self.sensor_silence_limit_ns();
            }
        }
        if tick_gap_stale || wall_gap_stale {
            self.raise(Faults::STALE_SENSOR);
        } else {
            // A sample arrived in time: the condition is gone (the latch stays until a reset).
            self.active.remove(Faults::STALE_SENSOR);
        }

        // Sensor validity.
        let finite = sample.tau_s_nm.is_finite()
            && sample.theta_m_rad.is_finite()
            && sample.theta_m_dot_rad_per_s.is_finite()
            && sample.theta_l_rad.is_finite();
        let mut conditions = Faults::NONE;
        if !finite {
            conditions.insert(Faults::SENSOR_NOT_FINITE);
        } else if sample.tau_s_nm.abs() >= self.sensor_range_nm {
            conditions.insert(Faults::SENSOR_OUT_OF_RANGE);
        }
        if previous.is_none() && sample.tau_s_nm.is_finite() {
            // Start the estimate at the first measurement so nothing kicks.
            self.regulator.initialise(sample.tau_s_nm);
        }
        // On every sample, whatever the mode, so the estimate is settled when it is used
        // (a non-finite angle leaves it as it was).
        let link_acceleration = self
            .link_acceleration
            .update(sample.theta_l_rad, self.params.period_s);
        let tau_l_measured_nm = self.fresh_interaction_nm(sample.tick, now_ns);
        if self.params.shaping.needs_interaction_sensor() && tau_l_measured_nm.is_none() {
            conditions.insert(Faults::STALE_INTERACTION_SENSOR);
            self.counters.interaction_stale_steps += 1;
        }
        self.last_sample = Some(*sample);
        self.last_sample_ns = now_ns;

        // Setpoint staleness and the protective stop's timer, on plant time.
        if self.params.setpoint == SetpointSource::Supervisor {
            self.check_setpoint_age(now_ns, Some(sample.tick));
        }
        let t_s = sample.tick as f64 * self.params.period_s;
        // Half a period of slack, so a timer of a whole number of periods expires on the
        // tick it names despite rounding in `tick * period`.
        if let Some(stop) = &mut self.stop
            && !stop.torque_off
            && t_s - stop.start_s
                >= self.params.protective_torque_off_s - 0.5 * self.params.period_s
        {
            stop.torque_off = true;
        }

        // The per-sample conditions are judged anew: forget last sample's, raise this
        // sample's (counted only where they were not present on the last sample).
        let before = self.active;
        self.active.remove(PER_SAMPLE);
        self.raise_per_sample(conditions, before);

        // The plant held the last torque over the ticks whose samples never came; beyond
        // the sensor timeout the torque is off and the estimate starts over from the
        // measurements anyway.
        if missed_periods > 0 {
            let periods = missed_periods.min(u64::from(self.params.sensor_timeout_periods));
            self.regulator
                .predict_missed(u32::try_from(periods).unwrap_or(u32::MAX));
        }
        if previous.is_some() {
            self.observe_gaps(missed_periods, t_s);
        }
        let mode = self.mode();
        let exact_states = self.exact_states.take();
        let mut limited = Faults::NONE;
        match mode {
            AgentMode::Idle | AgentMode::TorqueOff => {
                self.regulator.step_torque_off(
                    sample.tau_s_nm,
                    Some(sample.theta_l_rad - sample.theta_m_rad),
                );
                self.tau_m_nm = 0.0;
                if mode == AgentMode::Idle {
                    self.tau_l_d_nm = 0.0;
                    self.tau_g_nm = 0.0;
                    self.tau_s_d_nm = 0.0;
                }
            }
            AgentMode::Running | AgentMode::ProtectiveStop => {
                let (tau_l_d, tau_g, rate) = if mode == AgentMode::Running {
                    self.running_terms(t_s)
                } else {
                    self.stop_terms(t_s)
                };
                self.tau_l_d_nm = tau_l_d;
                self.tau_g_nm = tau_g;
                self.tau_s_d_nm = shaping::tau_s_d_nm(
                    self.params.shaping,
                    tau_l_d,
                    tau_g,
                    link_acceleration,
                    tau_l_measured_nm.unwrap_or(f64::NAN),
                );
                let input = StepInput {
                    tau_s_measured_nm: sample.tau_s_nm,
                    motor_velocity_rad_per_s: sample.theta_m_dot_rad_per_s,
                    tau_s_d_nm: self.tau_s_d_nm,
                    tau_s_d_rate_nm_per_s: rate,
                    deflection_rad: Some(sample.theta_l_rad - sample.theta_m_rad),
                };
                let out = match exact_states {
                    Some(x) => self.regulator.step_exact(&x, &input),
                    None => self.regulator.step(&input),
                };
                self.tau_m_nm = out.tau_m_nm;
                if out.torque_limited {
                    limited.insert(Faults::MOTOR_TORQUE_LIMITED);
                    self.counters.torque_limited_steps += 1;
                }
                if out.rate_limited {
                    limited.insert(Faults::TORQUE_RATE_LIMITED);
                    self.counters.rate_limited_steps += 1;
                }
            }
        }
        self.raise_per_sample(limited, before);
        if self.latched.contains(Faults::PROTECTIVE_STOP) || self.stop.is_some() {
            self.active.insert(Faults::PROTECTIVE_STOP);
        }
        Ok(self.command(now_ns))
    }

    /// Feeds the fallback rule the gap before this sample and puts the law it asks for in
    /// force, bumplessly (the fade of a retune).
    fn observe_gaps(&mut self, missed_periods: u64, t_s: f64) {
        let Some((law, monitor)) = &mut self.fallback else {
            return;
        };
        let (in_force, switched) = monitor.observe(missed_periods, t_s);
        if switched {
            let gains = match in_force {
                LawInForce::Nominal => self.nominal_gains,
                LawInForce::Fallback => law.gains,
            };
            self.regulator
                .switch_law(gains, self.params.retune_transfer_s);
        }
        // A filter that fuses the deflection reads the sensor alone while samples are
        // missed, regular or not (docs/control.md, "The fallback law").
        self.regulator
            .set_sensor_only(monitor.state().samples_missed);
    }

    /// Which law is in force (nominal when the agent has no fallback).
    pub fn law_in_force(&self) -> LawInForce {
        self.fallback
            .as_ref()
            .map_or(LawInForce::Nominal, |(_, m)| m.state().law)
    }

    /// The fallback law and its rule's state, where the agent has one.
    pub fn fallback(&self) -> Option<(&FallbackLaw, MonitorState)> {
        self.fallback.as_ref().map(|(law, m)| (law, m.state()))
    }

    /// The `q1` of the fallback law (a retune designs the fallback again with it).
    pub fn fallback_q1(&self) -> Option<f64> {
        self.fallback.as_ref().map(|(law, _)| law.tuning.q1)
    }

    /// The handle sensor's reading if one is fresh for the sample of `tick`: within
    /// `sensor_timeout_periods` ticks of it in lockstep, received within that many
    /// periods of wall clock in real time (the sensor may be a device of its own).
    fn fresh_interaction_nm(&self, tick: u64, now_ns: u64) -> Option<f64> {
        let held = self.interaction?;
        let fresh = match self.params.timing {
            Pacing::Lockstep => {
                tick.saturating_sub(held.tick) <= u64::from(self.params.sensor_timeout_periods)
            }
            Pacing::RealTime => {
                now_ns.saturating_sub(held.received_ns)
                    <= self.periods_ns(self.params.sensor_timeout_periods)
            }
        };
        fresh.then_some(held.tau_l_nm)
    }

    /// A handle-sensor sample (the wire decoder has checked it is finite). Takes it only
    /// if this joint's shaping reads it; hand it in before the sensor sample of its tick.
    pub fn on_interaction(
        &mut self,
        sample: &InteractionSample,
        now_ns: u64,
    ) -> Result<(), Rejection> {
        if sample.joint != self.params.joint {
            self.counters.interaction_wrong_joint += 1;
            return Err(Rejection::WrongJoint {
                expected: self.params.joint,
                got: sample.joint,
            });
        }
        if let Some(last) = self.interaction
            && sample.seq <= last.seq
        {
            self.counters.interaction_replayed += 1;
            return Err(Rejection::Replayed {
                seq: sample.seq,
                last: last.seq,
            });
        }
        if !sample.tau_l_nm.is_finite() {
            return Err(Rejection::NotFinite);
        }
        if !self.params.shaping.needs_interaction_sensor() {
            self.counters.interaction_ignored += 1;
            return Err(Rejection::NoInteractionLoop);
        }
        self.counters.interactions += 1;
        self.interaction = Some(HeldInteraction {
            seq: sample.seq,
            tick: sample.tick,
            tau_l_nm: sample.tau_l_nm,
            received_ns: now_ns,
        });
        Ok(())
    }

    /// `(tau_l^D, tau_g, tau_s^D')` while running.
    fn running_terms(&self, t_s: f64) -> (f64, f64, f64) {
        match self.params.setpoint {
            SetpointSource::Local(profile) => {
                (profile.value_nm(t_s), 0.0, profile.rate_nm_per_s(t_s))
            }
            SetpointSource::Supervisor => self.setpoint.map_or((0.0, 0.0, 0.0), |sp| {
                (
                    sp.tau_l_d_nm,
                    sp.tau_g_nm,
                    sp.tau_s_d_rate_nm_per_s.unwrap_or(0.0),
                )
            }),
        }
    }

    /// `(tau_l^D, tau_g, tau_s^D')` during a protective stop: gravity held, interaction
    /// ramped linearly to zero.
    fn stop_terms(&self, t_s: f64) -> (f64, f64, f64) {
        let Some(stop) = self.stop else {
            return (0.0, self.tau_g_nm, 0.0);
        };
        let progress = ((t_s - stop.start_s) / self.params.ramp_s).clamp(0.0, 1.0);
        let tau_l_d = stop.tau_l_d_start_nm * (1.0 - progress);
        let rate = if progress < 1.0 {
            -stop.tau_l_d_start_nm / self.params.ramp_s
        } else {
            0.0
        };
        (tau_l_d, stop.tau_g_hold_nm, rate)
    }

    /// The agent is stopping: switch the torque off and return the zero command to send,
    /// so the plant's zero-order hold does not keep the last torque.
    pub fn on_exit(&mut self, now_ns: u64) -> Option<MotorCommand> {
        self.torque_off_now(now_ns)
    }

    /// A sample the wire decoder rejected because a field was not finite: the sensor is
    /// as bad as a NaN, so the same fault and the torque off.
    pub fn on_sensor_not_finite(&mut self, now_ns: u64) -> Option<MotorCommand> {
        self.counters.sensor_rejected_not_finite += 1;
        self.raise(Faults::SENSOR_NOT_FINITE);
        self.torque_off_now(now_ns)
    }

    /// A supervisor setpoint.
    pub fn on_setpoint(&mut self, setpoint: &Setpoint, now_ns: u64) -> Result<(), Rejection> {
        if setpoint.joint != self.params.joint {
            self.counters.setpoint_wrong_joint += 1;
            return Err(Rejection::WrongJoint {
                expected: self.params.joint,
                got: setpoint.joint,
            });
        }
        if let Some(last) = self.setpoint
            && setpoint.seq <= last.seq
        {
            self.counters.setpoint_replayed += 1;
            return Err(Rejection::Replayed {
                seq: setpoint.seq,
                last: last.seq,
            });
        }
        let finite = setpoint.tau_l_d_nm.is_finite()
            && setpoint.tau_g_nm.is_finite()
            && setpoint.tau_s_d_dot_nm_per_s.is_none_or(f64::is_finite);
        if !finite {
            self.counters.setpoint_not_finite += 1;
            return Err(Rejection::NotFinite);
        }
        if let SetpointSource::Local(_) = self.params.setpoint {
            self.counters.setpoint_ignored_local_profile += 1;
            return Err(Rejection::LocalProfile);
        }
        self.counters.setpoints += 1;
        self.setpoint = Some(HeldSetpoint {
            seq: setpoint.seq,
            tau_l_d_nm: setpoint.tau_l_d_nm,
            tau_g_nm: setpoint.tau_g_nm,
            tau_s_d_rate_nm_per_s: setpoint.tau_s_d_dot_nm_per_s,
            received_ns: now_ns,
            received_tick: self.last_sample.map_or(0, |s| s.tick),
        });
        // Fresh again: the condition is gone; a latched StaleSetpoint still needs a reset.
        self.active.remove(Faults::STALE_SETPOINT);
        if let Some(jl) = setpoint.link_inertia_kg_m2 {
            self.schedule_for(jl);
        }
        Ok(())
    }

    /// The supervisor reports the link inertia `jl_kg_m2`: the schedule's rule may put
    /// another of its designs in force, bumplessly (the fade of a retune), with the law
    /// (nominal or fallback) that is in force now.
    fn schedule_for(&mut self, jl_kg_m2: f64) {
        let tick = self.last_sample.map_or(0, |s| s.tick);
        let Some(schedule) = &mut self.schedule else {
            return;
        };
        // The inertia of the design in force (the configured one until a point engages).
        let from_kg_m2 = schedule
            .point_in_force()
            .map_or(self.inputs.model.jl_kg_m2(), |p| p.link_inertia_kg_m2);
        let Some(point) = schedule.select(jl_kg_m2, tick) else {
            return;
        };
        let Some(point) = schedule.points().get(point) else {
            return;
        };
        let mut regulator = point.regulator.clone();
        self.nominal_gains = point.nominal;
        if let Some((law, monitor)) = &mut self.fallback {
            if let Some(gains) = point.fallback {
                law.gains = gains;
            }
            if monitor.state().law == LawInForce::Fallback {
                regulator.set_gains(law.gains);
            }
            regulator.set_sensor_only(monitor.state().samples_missed);
        }
        regulator.take_over(&self.regulator, self.params.retune_transfer_s);
        regulator.rescale_link_inertia(point.link_inertia_kg_m2 / from_kg_m2);
        self.regulator = regulator;
    }

    /// The gain schedule, where the agent has one.
    pub fn schedule(&self) -> Option<&GainSchedule> {
        self.schedule.as_ref()
    }

    /// A supervisor command. An e-stop returns the zero command to send at once.
    pub fn on_command(
        &mut self,
        command: &SupervisorCommand,
        now_ns: u64,
    ) -> Result<Option<MotorCommand>, Rejection> {
        if !command.addresses(self.params.joint) {
            self.counters.command_not_addressed += 1;
            return Err(Rejection::NotAddressed);
        }
        if let Some(last) = self.last_command_seq
            && command.seq <= last
        {
            self.counters.command_replayed += 1;
            return Err(Rejection::Replayed {
                seq: command.seq,
                last,
            });
        }
        self.last_command_seq = Some(command.seq);
        self.counters.commands += 1;
        match command.command {
            Command::EStop => {
                self.raise(Faults::E_STOP);
                Ok(self.torque_off_now(now_ns))
            }
            Command::ProtectiveStop => {
                self.begin_stop();
                self.raise(Faults::PROTECTIVE_STOP);
                Ok(None)
            }
            Command::Reset => {
                self.reset(now_ns);
                Ok(None)
            }
        }
    }

    /// Clears each latched fault whose cause is gone.
    fn reset(&mut self, now_ns: u64) {
        let was_off = matches!(self.mode(), AgentMode::TorqueOff | AgentMode::Idle);
        let sensor_faults_were_latched = self.latched.intersects(
            Faults::STALE_SENSOR | Faults::SENSOR_OUT_OF_RANGE | Faults::SENSOR_NOT_FINITE,
        );
        let sensor_fresh = self.last_sample.is_some_and(|_| {
            let age = now_ns.saturating_sub(self.last_sample_ns);
            match self.params.timing {
                Pacing::RealTime => age <= self.periods_ns(self.params.sensor_timeout_periods),
                Pacing::Lockstep => age <= self.lockstep_timeout_ns(),
            }
        });
        let sample_good = self.last_sample.is_some_and(|s| {
            s.tau_s_nm.is_finite()
                && s.theta_m_rad.is_finite()
                && s.theta_m_dot_rad_per_s.is_finite()
                && s.theta_l_rad.is_finite()
        }) && !self.active.contains(Faults::SENSOR_NOT_FINITE);
        let in_range = sample_good
            && self
                .last_sample
                .is_some_and(|s| s.tau_s_nm.abs() < self.sensor_range_nm);
        let setpoint_fresh = match self.params.setpoint {
            SetpointSource::Local(_) => true,
            SetpointSource::Supervisor => {
                self.setpoint.is_some()
                    && !self.active.contains(Faults::STALE_SETPOINT)
                    && !self.setpoint_stale(now_ns, self.last_sample.map(|s| s.tick))
            }
        };
        let mut cleared = Faults::NONE;
        let gone = [
            (Faults::STALE_SENSOR, sensor_fresh),
            (Faults::SENSOR_NOT_FINITE, sample_good),
            (Faults::SENSOR_OUT_OF_RANGE, in_range),
            (Faults::STALE_SETPOINT, setpoint_fresh),
            (Faults::E_STOP, true),
            (Faults::PROTECTIVE_STOP, true),
        ];
        for (fault, cause_gone) in gone {
            if self.latched.contains(fault) && cause_gone {
                cleared.insert(fault);
            }
        }
        self.latched.remove(cleared);
        self.active
            .remove(cleared & (Faults::E_STOP | Faults::PROTECTIVE_STOP));
        if self.latched.is_empty() {
            self.counters.resets_accepted += 1;
        } else {
            self.counters.resets_refused += 1;
        }
        if !self.latched.intersects(STOP_FAULTS) && self.stop.take().is_some() {
            self.active.remove(Faults::PROTECTIVE_STOP);
        }
        let now_on = matches!(self.mode(), AgentMode::Running);
        if was_off && now_on {
            // Bumpless: the rate limit ramps from the zero actually applied. The observer
            // kept following a healthy sensor with the torque off, so its estimate is
            // current; after a sensor fault it may have been fed nothing or garbage, so it
            // starts again at the last (good) measurement.
            self.regulator.set_torque_off();
            if sensor_faults_were_latched && let Some(s) = self.last_sample {
                self.regulator.initialise(s.tau_s_nm);
            }
        }
    }

    /// Deadline checks between samples. Returns the zero command to send now if a fault
    /// switched the torque off.
    pub fn on_tick(&mut self, now_ns: u64) -> Option<MotorCommand> {
        // Nothing measured yet, nothing commanded: waiting for the plant is not a fault.
        self.last_sample?;
        let age_ns = now_ns.saturating_sub(self.last_sample_ns);
        if age_ns > self.sensor_silence_limit_ns() && !self.active.contains(Faults::STALE_SENSOR) {
            self.raise(Faults::STALE_SENSOR);
        }
        if self.params.setpoint == SetpointSource::Supervisor {
            // In lockstep only the wall-clock part applies here: ticks have not moved.
            self.check_setpoint_age(now_ns, None);
        }
        if self.mode() == AgentMode::TorqueOff {
            self.torque_off_now(now_ns)
        } else {
            None
        }
    }

    /// The sequence number of the setpoint in force, if any.
    pub fn setpoint_seq(&self) -> Option<u64> {
        self.setpoint.map(|s| s.seq)
    }

    /// The state as reported to the supervisor, without taking a report number.
    pub fn state(&self) -> JointState {
        let last = self.last_sample;
        JointState {
            joint: self.params.joint,
            seq: self.state_seq,
            timestamp_ns: self.last_event_ns,
            sensor_seq: last.map_or(0, |s| s.seq),
            sensor_tick: last.map_or(0, |s| s.tick),
            setpoint_seq: self.setpoint_seq(),
            theta_l_rad: finite_or_zero(last.map_or(0.0, |s| s.theta_l_rad)),
            tau_s_nm: finite_or_zero(last.map_or(0.0, |s| s.tau_s_nm)),
            tau_s_hat_nm: finite_or_zero(self.regulator.tau_s_hat_nm()),
            tau_s_dot_hat_nm_per_s: finite_or_zero(self.regulator.tau_s_rate_hat_nm_per_s()),
            tau_lg_hat_nm: finite_or_zero(self.regulator.disturbance_hat_nm()),
            tau_l_d_nm: self.tau_l_d_nm,
            tau_g_nm: self.tau_g_nm,
            tau_m_nm: self.tau_m_nm,
            faults_active: self.active,
            faults_latched: self.latched,
            timing: self.timing.snapshot(),
        }
    }

    /// The next state report (numbered).
    pub fn next_state_report(&mut self) -> JointState {
        self.state_seq += 1;
        self.state()
    }

    /// Fault counts by name.
    pub fn fault_counts(&self) -> BTreeMap<String, u64> {
        Faults::NAMED
            .iter()
            .zip(self.fault_counts)
            .map(|((_, name), count)| ((*name).to_owned(), count))
            .collect()
    }

    /// Human-readable status (the `.status` key and the `status` of `.info`). The core
    /// decodes nothing, so its `decode_errors` are zero: the node fills them in.
    pub fn status(&self) -> AgentStatus {
        let s = self.state();
        AgentStatus {
            joint: self.params.joint,
            status: self.mode().name().to_owned(),
            law: self.params.law.name().to_owned(),
            design: self.params.design.name().to_owned(),
            timing_mode: self.params.timing.as_str().to_owned(),
            sensor_seq: s.sensor_seq,
            sensor_tick: s.sensor_tick,
            plant_time_s: self.plant_time_s(),
            setpoint_seq: s.setpoint_seq,
            theta_l_rad: s.theta_l_rad,
            tau_s_nm: s.tau_s_nm,
            tau_s_hat_nm: s.tau_s_hat_nm,
            tau_s_dot_hat_nm_per_s: s.tau_s_dot_hat_nm_per_s,
            tau_lg_hat_nm: s.tau_lg_hat_nm,
            tau_l_d_nm: s.tau_l_d_nm,
            tau_g_nm: s.tau_g_nm,
            tau_s_d_nm: self.tau_s_d_nm,
            shaping: self.params.shaping.name().to_owned(),
            link_acceleration_rad_per_s2: finite_or_zero(
                self.link_acceleration.acceleration_rad_per_s2(),
            ),
            tau_l_measured_nm: self.interaction.map(|i| i.tau_l_nm),
            tau_m_nm: s.tau_m_nm,
            faults_active: s.faults_active,
            faults_latched: s.faults_latched,
            fault_counts: self.fault_counts(),
            counters: self.counters,
            loop_timing: s.timing,
            decode_errors: DecodeErrors::default(),
            links: None,
            late_samples: self.fallback.as_ref().map(|(_, monitor)| {
                let m = monitor.state();
                LateSampleStatus {
                    law: m.law.name().to_owned(),
                    missed_per_sample: m.missed_per_sample,
                    gap_change_per_sample: m.gap_change_per_sample,
                    samples_missed: m.samples_missed,
                    switches: m.switches,
                }
            }),
            gain_schedule: self.schedule.as_ref().map(GainSchedule::status),
        }
    }

    /// What the regulator in force was designed from (a retune starts from it).
    pub fn design_inputs(&self) -> &DesignInputs {
        &self.inputs
    }

    /// How many retunes were installed.
    pub fn retuned_count(&self) -> u64 {
        self.retuned_count
    }

    /// Installs a validated retune ([`retune::design_candidate`]) between two steps,
    /// bumplessly: the estimate, the torque applied and the rate limit's starting point
    /// carry over, the next command is the one the old law would have given, and the
    /// difference fades out over `retune_transfer_s` (see [`Regulator::take_over`]).
    /// Safety state (faults, stop, setpoint) is untouched.
    /// Call it only between steps (the binary does, from the control thread).
    pub fn install(&mut self, candidate: Candidate) {
        let Candidate {
            inputs,
            built,
            margins,
            fallback,
        } = candidate;
        let mut regulator = built.regulator;
        self.nominal_gains = *regulator.gains();
        if let (Some((law, monitor)), Some(new_law)) = (&mut self.fallback, fallback) {
            *law = new_law;
            if monitor.state().law == LawInForce::Fallback {
                // Retuned while falling back: the new fallback law takes over.
                regulator.set_gains(law.gains);
            }
            regulator.set_sensor_only(monitor.state().samples_missed);
        }
        regulator.take_over(&self.regulator, self.params.retune_transfer_s);
        self.regulator = regulator;
        self.inputs = inputs;
        self.margins = Some(margins);
        self.retuned_count += 1;
        self.retuned_after_tick = Some(self.last_sample.map_or(0, |s| s.tick));
        self.info_static.gains_in_force = built.gains;
        self.info_static.closed_loop_spectral_radius = built.closed_loop_radius;
        self.info_static.design_report = built.design_report;
    }

    /// The `tuning` of the info: weights, variances, V/W, margins, retunes.
    pub fn tuning(&self) -> AgentTuning {
        retune::tuning_document(
            &self.inputs.tuning,
            self.margins,
            &self.params.tune_rules(),
            self.retuned_count,
            self.retuned_after_tick,
        )
    }

    /// Parameters, gains in force, tuning, limits and `status` (the `.info` queryable).
    pub fn info(&self, status: AgentStatus) -> AgentInfo {
        let i = &self.info_static;
        AgentInfo {
            joint: self.params.joint,
            actuator: i.actuator.clone(),
            law: self.params.law.name().to_owned(),
            design: self.params.design.name().to_owned(),
            friction_model: i.friction_model,
            period_s: self.params.period_s,
            timing: self.params.timing.as_str().to_owned(),
            setpoint_source: i.setpoint_source.clone(),
            gains_in_force: i.gains_in_force.clone(),
            closed_loop_spectral_radius: i.closed_loop_spectral_radius,
            limits: i.limits,
            safety: i.safety,
            design_report: i.design_report.clone(),
            shaping: self.params.shaping,
            link_acceleration_bandwidth_hz: self.params.link_acceleration_bandwidth_hz,
            tuning: self.tuning(),
            retune_transfer_s: self.params.retune_transfer_s,
            gain_schedule: self.schedule.as_ref().map(GainSchedule::info),
            late_sample_fallback: self.fallback.as_ref().map(|(law, monitor)| FallbackInfo {
                q1: law.tuning.q1,
                gains: law.gains_doc.clone(),
                delay_margin_periods: law.margins.map(|m| DelayMargins {
                    free_link_periods: m.free_link_periods,
                    clamped_link_periods: m.clamped_link_periods,
                }),
                rule: {
                    let r = monitor.rule();
                    protocol::LateSampleFallbackConfig {
                        q1: law.tuning.q1,
                        enter_missed_per_sample: r.enter_missed_per_sample,
                        leave_missed_per_sample: r.leave_missed_per_sample,
                        hold_s: r.hold_s,
                        smoothing_samples: r.smoothing_samples,
                        enter_gap_change_per_sample: r.enter_gap_change_per_sample,
                        leave_gap_change_per_sample: r.leave_gap_change_per_sample,
                    }
                },
            }),
            status,
        }
    }

    /// The gains in force (`K`, `L`, `Kw`, `paper`), as the info shows them.
    pub fn gains_in_force(&self) -> &Value {
        &self.info_static.gains_in_force
    }

    /// The sampled closed loop's spectral radius of the regulator in force.
    pub fn closed_loop_spectral_radius(&self) -> f64 {
        self.info_static.closed_loop_spectral_radius
    }

    /// The core's part of the line `joint-agent run --summary` prints at exit (the
    /// process adds its own counters: `protocol::status::agent::AgentSummary`).
    pub fn summary(&self) -> AgentCoreSummary {
        AgentCoreSummary {
            counters: self.counters,
            faults: self.fault_counts(),
            faults_latched: self.latched,
            joint: self.params.joint,
            samples: self.counters.samples,
            status: self.mode().name().to_owned(),
            timing: self.timing.snapshot(),
        }
    }
}

fn finite_or_zero(v: f64) -> f64 {
    if v.is_finite() { v } else { 0.0 }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use protocol::SystemConfig;

    const MS: u64 = 1_000_000;

    fn j(name: &str) -> JointId {
        name.parse().unwrap()
    }

    fn core_with(edit: impl FnOnce(&mut AgentParams)) -> AgentCore {
        let cfg = SystemConfig::embedded().unwrap();
        let mut p = AgentParams::new(j("J1"));
        edit(&mut p);
        AgentCore::new(cfg.joint_actuator("J1").unwrap(), p).unwrap()
    }

    fn local(profile: &str) -> impl FnOnce(&mut AgentParams) {
        let profile: SetpointProfile = profile.parse().unwrap();
        move |p| p.setpoint = SetpointSource::Local(profile)
    }

    fn sample(tick: u64, tau_s_nm: f64) -> SensorSample {
        SensorSample {
            joint: j("J1"),
            seq: tick + 1,
            timestamp_ns: tick * MS,
            tick,
            tau_s_nm,
            theta_m_rad: 0.0,
            theta_m_dot_rad_per_s: 0.0,
            theta_l_rad: 0.1,
        }
    }

    fn setpoint(seq: u64, tau_l_d_nm: f64, tau_g_nm: f64) -> Setpoint {
        Setpoint {
            joint: j("J1"),
            seq,
            timestamp_ns: seq * MS,
            tau_l_d_nm,
            tau_g_nm,
            tau_s_d_dot_nm_per_s: None,
            link_inertia_kg_m2: None,
        }
    }

    fn command(seq: u64, command: Command) -> SupervisorCommand {
        SupervisorCommand {
            joint: None,
            seq,
            timestamp_ns: 0,
            command,
        }
    }

    /// Steps ticks `from..to` at 1 ms of wall clock each, measuring `tau_s`; returns the
    /// last command.
    fn run(core: &mut AgentCore, from: u64, to: u64, tau_s: f64) -> MotorCommand {
        let mut last = None;
        for tick in from..to {
            last = Some(core.on_sensor(&sample(tick, tau_s), tick * MS).unwrap());
        }
        last.unwrap()
    }

    fn interaction(tick: u64, tau_l_nm: f64) -> InteractionSample {
        InteractionSample {
            joint: j("J1"),
            seq: tick + 1,
            timestamp_ns: tick * MS,
            tick,
            tau_l_nm,
        }
    }

    /// The interaction loop reads the handle sensor of the sample's tick; without a fresh
    /// one it falls back to the simple law, says so (a counted, unlatched fault) and
    /// recovers when samples come back. Foreign and replayed samples are refused.
    #[test]
    fn interaction_loop_uses_fresh_handle_samples_and_falls_back_without_them() {
        let mut core = core_with(|p| {
            p.shaping = Shaping::InteractionLoop { k_tau_l: 2.0 };
            p.timing = Pacing::Lockstep;
        });
        // tau_l^D = 4, tau_g = 1, the handle reads 3: tau_s^D = 5 + 2 (4 - 3) = 7.
        for tick in 0..10 {
            core.on_setpoint(&setpoint(tick + 1, 4.0, 1.0), tick * MS)
                .unwrap();
            core.on_interaction(&interaction(tick, 3.0), tick * MS)
                .unwrap();
            core.on_sensor(&sample(tick, 5.0), tick * MS).unwrap();
        }
        assert_eq!(core.status().tau_s_d_nm, 7.0);
        assert!(core.faults_active().is_empty(), "{}", core.faults_active());
        assert_eq!(core.counters().interactions, 10);
        // The sensor goes quiet: within sensor_timeout_periods (20) ticks it still holds.
        let timeout = u64::from(core.params().sensor_timeout_periods);
        for tick in 10..10 + timeout {
            core.on_setpoint(&setpoint(tick + 1, 4.0, 1.0), tick * MS)
                .unwrap();
            core.on_sensor(&sample(tick, 5.0), tick * MS).unwrap();
        }
        assert_eq!(core.status().tau_s_d_nm, 7.0);
        let tick = 10 + timeout;
        core.on_setpoint(&setpoint(tick + 1, 4.0, 1.0), tick * MS)
            .unwrap();
        core.on_sensor(&sample(tick, 5.0), tick * MS).unwrap();
        assert_eq!(core.status().tau_s_d_nm, 5.0);
        assert!(
            core.faults_active()
                .contains(Faults::STALE_INTERACTION_SENSOR)
        );
        assert_eq!(
            core.mode(),
            AgentMode::Running,
            "not a stop: only a fallback"
        );
        assert_eq!(core.fault_count(Faults::STALE_INTERACTION_SENSOR), 1);
        // Refused: another joint's, a replayed one.
        let mut foreign = interaction(tick, 9.0);
        foreign.joint = j("J2");
        assert!(matches!(
            core.on_interaction(&foreign, tick * MS),
            Err(Rejection::WrongJoint { .. })
        ));
        assert!(matches!(
            core.on_interaction(&interaction(3, 9.0), tick * MS),
            Err(Rejection::Replayed { .. })
        ));
        assert_eq!(core.counters().interaction_wrong_joint, 1);
        assert_eq!(core.counters().interaction_replayed, 1);
        // Back: the loop acts again and the condition is gone (never latched).
        let tick = tick + 1;
        core.on_setpoint(&setpoint(tick + 1, 4.0, 1.0), tick * MS)
            .unwrap();
        core.on_interaction(&interaction(tick, 5.0), tick * MS)
            .unwrap();
        core.on_sensor(&sample(tick, 5.0), tick * MS).unwrap();
        assert_eq!(core.status().tau_s_d_nm, 3.0);
        assert!(
            !core
                .faults_active()
                .contains(Faults::STALE_INTERACTION_SENSOR)
        );
        assert!(core.faults_latched().is_empty());
    }

    /// A joint on the simple law takes no handle samples; the acceleration law subtracts
    /// `Jl thl''` from an estimate that is zero for a link at rest.
    #[test]
    fn simple_and_acceleration_laws_in_the_core() {
        let mut simple = core_with(|_| {});
        assert_eq!(
            simple.on_interaction(&interaction(0, 1.0), 0),
            Err(Rejection::NoInteractionLoop)
        );
        assert_eq!(simple.counters().interaction_ignored, 1);
        let mut acc = core_with(|p| p.shaping = Shaping::Acceleration { jl_kg_m2: 0.07 });
        run_with_setpoints(&mut acc, 0, 50, (2.0, 1.0));
        assert_eq!(acc.status().tau_s_d_nm, 3.0);
        // A link swinging +-0.5 rad at 0.5 Hz: the desired torque is the simple one
        // minus Jl times the estimator's output on the same encoder angles.
        let mut acc = core_with(|p| p.shaping = Shaping::Acceleration { jl_kg_m2: 0.07 });
        let mut estimator = LinkAccelerationEstimator::new(shaping::DEFAULT_BANDWIDTH_HZ).unwrap();
        let mut estimate = 0.0;
        for tick in 0..3000u64 {
            let t = tick as f64 * 1e-3;
            acc.on_setpoint(&setpoint(tick + 1, 2.0, 1.0), tick * MS)
                .unwrap();
            let mut s = sample(tick, 3.0);
            s.theta_l_rad = 0.5 * (std::f64::consts::PI * t).sin();
            estimate = estimator.update(s.theta_l_rad, 1e-3);
            acc.on_sensor(&s, tick * MS).unwrap();
        }
        let tau_s_d = acc.status().tau_s_d_nm;
        assert_eq!(tau_s_d, 3.0 - 0.07 * estimate);
        // The true acceleration at 3 s is 0 (the sine crosses zero) and changing at
        // 0.5 pi^3 = 15.5 rad/s^3; the filter lags by 3 / (2 pi 10 Hz) = 48 ms: 0.74.
        assert!(estimate.abs() < 0.8, "{estimate}");
        assert!(
            AgentCore::new(
                SystemConfig::embedded()
                    .unwrap()
                    .joint_actuator("J1")
                    .unwrap(),
                AgentParams {
                    shaping: Shaping::Acceleration { jl_kg_m2: -1.0 },
                    ..AgentParams::new(j("J1"))
                }
            )
            .is_err()
        );
    }

    /// Like [`run`] with a fresh supervisor setpoint before every sample.
    fn run_with_setpoints(core: &mut AgentCore, from: u64, to: u64, sp: (f64, f64)) {
        for tick in from..to {
            core.on_setpoint(&setpoint(tick + 1, sp.0, sp.1), tick * MS)
                .unwrap();
            core.on_sensor(&sample(tick, sp.0 + sp.1), tick * MS)
                .unwrap();
        }
    }

    #[test]
    fn idle_with_torque_off_until_the_first_setpoint() {
        let mut core = core_with(|_| {});
        let cmd = run(&mut core, 0, 20, 3.0);
        assert_eq!(cmd.tau_m_nm, 0.0);
        assert_eq!(core.mode(), AgentMode::Idle);
        assert_eq!(core.status().status, "idle");
        assert!(core.faults_latched().is_empty() && core.faults_active().is_empty());
        // Waiting for a supervisor that has not spoken yet is not a stale setpoint.
        assert_eq!(core.on_tick(20 * MS), None);
        core.on_setpoint(&setpoint(1, 10.0, 0.0), 20 * MS).unwrap();
        let cmd = core.on_sensor(&sample(20, 3.0), 20 * MS).unwrap();
        assert_eq!(core.mode(), AgentMode::Running);
        assert!(cmd.tau_m_nm != 0.0);
        assert_eq!(cmd.sensor_tick, 20);
        assert_eq!(cmd.sensor_seq, 21);
        assert_eq!(core.state().setpoint_seq, Some(1));
    }

    #[test]
    fn local_profile_follows_plant_time_not_the_wall_clock() {
        let mut a = core_with(local("sine:5:2"));
        let mut b = core_with(local("sine:5:2"));
        let profile: SetpointProfile = "sine:5:2".parse().unwrap();
        for tick in 0..300u64 {
            let s = sample(tick, (tick as f64 * 0.01).sin());
            // b's wall clock is irregular (but within the sensor timeout).
            let ca = a.on_sensor(&s, tick * MS).unwrap();
            let cb = b.on_sensor(&s, tick * MS + (tick % 3) * MS / 2).unwrap();
            assert_eq!(ca.tau_m_nm, cb.tau_m_nm, "tick {tick}");
            assert_eq!(a.state().tau_l_d_nm, profile.value_nm(tick as f64 * 1e-3));
        }
        assert_eq!(a.mode(), AgentMode::Running);
    }

    #[test]
    fn stale_sensor_in_real_time_switches_the_torque_off_and_latches() {
        let mut core = core_with(local("const:10"));
        let cmd = run(&mut core, 0, 10, 0.0);
        assert!(cmd.tau_m_nm != 0.0);
        // Last sample at 9 ms; the limit is 5 periods.
        assert_eq!(core.on_tick(14 * MS), None);
        let zero = core.on_tick(14 * MS + 1).unwrap();
        assert_eq!(zero.tau_m_nm, 0.0);
        assert_eq!(zero.sensor_tick, 9, "echoes the last sample");
        assert!(zero.seq > cmd.seq);
        assert!(core.faults_latched().contains(Faults::STALE_SENSOR));
        assert_eq!(core.mode(), AgentMode::TorqueOff);
        assert_eq!(core.regulator().state().tau_m_applied_nm, 0.0);
        assert_eq!(core.regulator().state().tau_m_observer_nm, 0.0);
        // Sent once, not every tick.
        assert_eq!(core.on_tick(15 * MS), None);
        // Samples coming back do not restart anything.
        let cmd = run(&mut core, 15, 30, 0.0);
        assert_eq!(cmd.tau_m_nm, 0.0);
        assert_eq!(core.mode(), AgentMode::TorqueOff);
        assert!(!core.faults_active().contains(Faults::STALE_SENSOR));
        assert_eq!(core.fault_count(Faults::STALE_SENSOR), 1);
    }

    /// A stalled agent (SIGSTOP) wakes to a backlog before its clock check runs: the first
    /// sample after the stall switches the torque off, judged by the plant's ticks it
    /// skipped, and nothing steps on the estimate that ran open meanwhile.
    #[test]
    fn stale_sensor_in_real_time_is_also_judged_by_the_sample_after_a_stall() {
        // The plant kept running (tick gap), the agent's clock says 1.6 s passed.
        let mut core = core_with(local("const:10"));
        let cmd = run(&mut core, 0, 10, 0.0);
        assert!(cmd.tau_m_nm != 0.0);
        let cmd = core.on_sensor(&sample(1610, 0.0), 1610 * MS).unwrap();
        assert_eq!(cmd.tau_m_nm, 0.0);
        assert!(core.faults_latched().contains(Faults::STALE_SENSOR));
        // The backlog's next samples keep it off (latched; the condition is gone).
        let cmd = core.on_sensor(&sample(1611, 0.0), 1610 * MS + 10).unwrap();
        assert_eq!(cmd.tau_m_nm, 0.0);
        assert!(!core.faults_active().contains(Faults::STALE_SENSOR));
        assert_eq!(core.fault_count(Faults::STALE_SENSOR), 1);

        // Plant ticks only: 5 skipped ticks are tolerated, 6 are not, however fast they came.
        let mut core = core_with(local("const:10"));
        run(&mut core, 0, 10, 0.0);
        let cmd = core.on_sensor(&sample(14, 0.0), 10 * MS).unwrap();
        assert!(cmd.tau_m_nm != 0.0);
        let cmd = core.on_sensor(&sample(20, 0.0), 11 * MS).unwrap();
        assert_eq!(cmd.tau_m_nm, 0.0);
        assert!(core.faults_latched().contains(Faults::STALE_SENSOR));

        // The whole machine stalled, the plant too (its next tick is the next one), and
        // the sample is stepped before `on_tick` runs: the wall clock's silence is judged
        // at the step, so the torque goes off all the same.
        let mut core = core_with(local("const:10"));
        run(&mut core, 0, 10, 0.0);
        let cmd = core.on_sensor(&sample(10, 0.0), 500 * MS).unwrap();
        assert_eq!(cmd.tau_m_nm, 0.0);
        assert!(core.faults_latched().contains(Faults::STALE_SENSOR));
        assert_eq!(core.mode(), AgentMode::TorqueOff);
        // Wall-clock silence: 5 periods are tolerated (as by `on_tick`), longer is not.
        let mut core = core_with(local("const:10"));
        run(&mut core, 0, 10, 0.0);
        let cmd = core.on_sensor(&sample(10, 0.0), 14 * MS).unwrap();
        assert!(cmd.tau_m_nm != 0.0);
        let cmd = core.on_sensor(&sample(11, 0.0), 19 * MS + 1).unwrap();
        assert_eq!(cmd.tau_m_nm, 0.0);
        assert!(core.faults_latched().contains(Faults::STALE_SENSOR));
        // In lockstep the wall clock between samples is not a fault (a slow machine).
        let mut core = core_with(|p| {
            p.timing = Pacing::Lockstep;
            p.setpoint = SetpointSource::Local(SetpointProfile::Constant { value_nm: 10.0 });
        });
        run(&mut core, 0, 10, 0.0);
        let cmd = core.on_sensor(&sample(10, 0.0), 500 * MS).unwrap();
        assert!(cmd.tau_m_nm != 0.0);
        assert!(core.faults_latched().is_empty());
    }

    #[test]
    fn stale_sensor_in_lockstep_is_a_tick_gap_or_a_long_wall_clock_wait() {
        let mut core = core_with(|p| {
            p.timing = Pacing::Lockstep;
            p.setpoint = SetpointSource::Local(SetpointProfile::Constant { value_nm: 10.0 });
        });
        run(&mut core, 0, 10, 0.0);
        // A slow machine: one second of wall clock between samples is fine in lockstep.
        core.on_sensor(&sample(10, 0.0), 1000 * MS).unwrap();
        assert_eq!(core.on_tick(1500 * MS), None);
        assert!(core.faults_latched().is_empty());
        // 5 periods without a sample are tolerated, 6 are not.
        let cmd = core.on_sensor(&sample(15, 0.0), 1501 * MS).unwrap();
        assert!(cmd.tau_m_nm != 0.0);
        let cmd = core.on_sensor(&sample(21, 0.0), 1502 * MS).unwrap();
        assert_eq!(cmd.tau_m_nm, 0.0);
        assert!(core.faults_latched().contains(Faults::STALE_SENSOR));
        assert_eq!(core.timing().missed_count, 4 + 5);

        let mut core = core_with(|p| {
            p.timing = Pacing::Lockstep;
            p.setpoint = SetpointSource::Local(SetpointProfile::Constant { value_nm: 10.0 });
        });
        run(&mut core, 0, 10, 0.0);
        assert_eq!(core.on_tick(9 * MS + 2000 * MS), None);
        let zero = core.on_tick(9 * MS + 2000 * MS + 1).unwrap();
        assert_eq!(zero.tau_m_nm, 0.0);
        assert!(core.faults_latched().contains(Faults::STALE_SENSOR));
    }

    #[test]
    fn sensor_at_its_range_means_the_hub_is_on_its_stop() {
        let mut core = core_with(local("const:10"));
        run(&mut core, 0, 5, 100.0);
        let cmd = core.on_sensor(&sample(5, -120.0), 5 * MS).unwrap();
        assert_eq!(cmd.tau_m_nm, 0.0);
        assert!(core.faults_latched().contains(Faults::SENSOR_OUT_OF_RANGE));
        assert!(core.faults_active().contains(Faults::SENSOR_OUT_OF_RANGE));
        // Back in range: the condition is gone, the latch stays.
        let cmd = core.on_sensor(&sample(6, 0.0), 6 * MS).unwrap();
        assert_eq!(cmd.tau_m_nm, 0.0);
        assert!(!core.faults_active().contains(Faults::SENSOR_OUT_OF_RANGE));
        assert_eq!(core.mode(), AgentMode::TorqueOff);
    }

    #[test]
    fn non_finite_sensor_values_switch_the_torque_off() {
        for bad in [f64::NAN, f64::INFINITY] {
            let mut core = core_with(local("const:10"));
            run(&mut core, 0, 5, 0.0);
            let mut s = sample(5, 0.0);
            s.theta_m_dot_rad_per_s = bad;
            let cmd = core.on_sensor(&s, 5 * MS).unwrap();
            assert_eq!(cmd.tau_m_nm, 0.0);
            assert!(core.faults_latched().contains(Faults::SENSOR_NOT_FINITE));
            let s = sample(6, bad);
            assert_eq!(core.on_sensor(&s, 6 * MS).unwrap().tau_m_nm, 0.0);
            let state = core.state();
            assert!(state.tau_s_hat_nm.is_finite() && state.tau_s_nm.is_finite());
            // The report still encodes (the wire rejects non-finite fields).
            assert!(protocol::encode(&state).is_ok());
        }
        // What the wire decoder rejected is the same fault.
        let mut core = core_with(local("const:10"));
        run(&mut core, 0, 5, 0.0);
        let zero = core.on_sensor_not_finite(5 * MS).unwrap();
        assert_eq!(zero.tau_m_nm, 0.0);
        assert!(core.faults_latched().contains(Faults::SENSOR_NOT_FINITE));
        assert_eq!(core.counters().sensor_rejected_not_finite, 1);
    }

    #[test]
    fn stale_setpoint_holds_gravity_and_ramps_the_interaction_term_to_zero() {
        let mut core = core_with(|_| {});
        run_with_setpoints(&mut core, 0, 50, (10.0, 5.0));
        assert_eq!(core.mode(), AgentMode::Running);
        // Last setpoint at 49 ms; stale after 20 periods.
        run(&mut core, 50, 70, 15.0);
        assert!(core.faults_latched().is_empty());
        run(&mut core, 70, 71, 15.0);
        assert!(core.faults_latched().contains(Faults::STALE_SETPOINT));
        assert!(core.faults_active().contains(Faults::PROTECTIVE_STOP));
        assert_eq!(core.mode(), AgentMode::ProtectiveStop);
        let start = 70u64;
        let mut tick = 71;
        // Halfway through the 0.5 s ramp.
        run(&mut core, tick, start + 250 + 1, 10.0);
        tick = start + 251;
        let s = core.state();
        assert_eq!(s.tau_g_nm, 5.0);
        assert!((s.tau_l_d_nm - 5.0).abs() < 1e-9, "{}", s.tau_l_d_nm);
        let cmd = run(&mut core, tick, start + 600, 5.0);
        tick = start + 600;
        let s = core.state();
        assert_eq!(s.tau_l_d_nm, 0.0);
        assert_eq!(s.tau_g_nm, 5.0);
        assert!(cmd.tau_m_nm != 0.0, "gravity is still held");
        // Still stopped 2 s after the start: torque off.
        run(&mut core, tick, start + 1999, 5.0);
        assert_eq!(core.mode(), AgentMode::ProtectiveStop);
        let cmd = run(&mut core, start + 1999, start + 2001, 5.0);
        assert_eq!(cmd.tau_m_nm, 0.0);
        assert_eq!(core.mode(), AgentMode::TorqueOff);
        assert_eq!(core.fault_count(Faults::STALE_SETPOINT), 1);
    }

    #[test]
    fn e_stop_switches_the_torque_off_in_the_same_call() {
        let mut core = core_with(local("const:10"));
        let cmd = run(&mut core, 0, 10, 0.0);
        assert!(cmd.tau_m_nm != 0.0);
        let zero = core
            .on_command(&command(1, Command::EStop), 9 * MS + 1)
            .unwrap()
            .unwrap();
        assert_eq!(zero.tau_m_nm, 0.0);
        assert_eq!(zero.sensor_tick, 9);
        assert_eq!(core.regulator().state().tau_m_applied_nm, 0.0);
        assert!(core.faults_latched().contains(Faults::E_STOP));
        assert_eq!(run(&mut core, 10, 20, 0.0).tau_m_nm, 0.0);
        assert_eq!(core.status().status, "torque-off");
    }

    #[test]
    fn protective_stop_holds_gravity_then_switches_the_torque_off() {
        let mut core = core_with(|_| {});
        run_with_setpoints(&mut core, 0, 50, (8.0, -4.0));
        core.on_command(&command(1, Command::ProtectiveStop), 50 * MS)
            .unwrap();
        assert_eq!(core.mode(), AgentMode::ProtectiveStop);
        // The supervisor keeps sending other setpoints: the stop's terms do not follow.
        run_with_setpoints(&mut core, 50, 550, (20.0, 9.0));
        let s = core.state();
        assert_eq!(s.tau_g_nm, -4.0);
        assert_eq!(s.tau_l_d_nm, 0.0);
        assert!(s.tau_m_nm != 0.0);
        run_with_setpoints(&mut core, 550, 2052, (20.0, 9.0));
        assert_eq!(core.mode(), AgentMode::TorqueOff);
        assert_eq!(core.state().tau_m_nm, 0.0);
        assert!(core.faults_latched().contains(Faults::PROTECTIVE_STOP));
        assert!(!core.faults_latched().contains(Faults::STALE_SETPOINT));
    }

    #[test]
    fn a_stop_never_switches_the_torque_on() {
        let mut core = core_with(|_| {});
        run(&mut core, 0, 10, 2.0);
        core.on_command(&command(1, Command::ProtectiveStop), 10 * MS)
            .unwrap();
        core.on_setpoint(&setpoint(1, 10.0, 5.0), 10 * MS).unwrap();
        assert_eq!(run(&mut core, 10, 20, 2.0).tau_m_nm, 0.0);
        assert_eq!(core.mode(), AgentMode::TorqueOff);
    }

    #[test]
    fn reset_clears_only_faults_whose_cause_is_gone_and_is_bumpless() {
        let mut core = core_with(local("const:30"));
        run(&mut core, 0, 200, 30.0);
        core.on_tick(199 * MS + 6 * MS).unwrap();
        assert!(core.faults_latched().contains(Faults::STALE_SENSOR));
        // Still no sample: refused.
        core.on_command(&command(1, Command::Reset), 300 * MS)
            .unwrap();
        assert!(core.faults_latched().contains(Faults::STALE_SENSOR));
        assert_eq!(core.counters().resets_refused, 1);
        // Samples again, torque still off until the reset.
        assert_eq!(run(&mut core, 300, 310, 30.0).tau_m_nm, 0.0);
        core.on_command(&command(2, Command::Reset), 309 * MS + 1)
            .unwrap();
        assert!(core.faults_latched().is_empty());
        assert_eq!(core.counters().resets_accepted, 1);
        assert_eq!(core.mode(), AgentMode::Running);
        // From zero, within the rate limit: no kick.
        let cmd = run(&mut core, 310, 311, 30.0);
        assert!(cmd.tau_m_nm.abs() <= 20000.0 * 1e-3 + 1e-9, "{cmd:?}");

        // Out of range: refused while the last sample is out of range.
        let mut core = core_with(local("const:10"));
        run(&mut core, 0, 5, 130.0);
        core.on_command(&command(1, Command::Reset), 5 * MS)
            .unwrap();
        assert_eq!(core.mode(), AgentMode::TorqueOff);
        run(&mut core, 5, 6, 10.0);
        core.on_command(&command(2, Command::Reset), 5 * MS)
            .unwrap();
        assert_eq!(core.mode(), AgentMode::Running);

        // Stale setpoint: refused until a fresh setpoint arrives.
        let mut core = core_with(|_| {});
        run_with_setpoints(&mut core, 0, 10, (5.0, 1.0));
        run(&mut core, 10, 40, 6.0);
        assert!(core.faults_latched().contains(Faults::STALE_SETPOINT));
        core.on_command(&command(1, Command::Reset), 40 * MS)
            .unwrap();
        assert!(core.faults_latched().contains(Faults::STALE_SETPOINT));
        core.on_setpoint(&setpoint(100, 5.0, 1.0), 40 * MS).unwrap();
        core.on_command(&command(2, Command::Reset), 40 * MS)
            .unwrap();
        assert!(core.faults_latched().is_empty());
        assert_eq!(core.mode(), AgentMode::Running);
        assert!(!core.faults_active().contains(Faults::PROTECTIVE_STOP));

        // E-stop: the operator's reset is enough.
        let mut core = core_with(local("const:10"));
        run(&mut core, 0, 5, 10.0);
        core.on_command(&command(1, Command::EStop), 5 * MS)
            .unwrap();
        core.on_command(&command(2, Command::Reset), 5 * MS)
            .unwrap();
        assert_eq!(core.mode(), AgentMode::Running);
    }

    #[test]
    fn replayed_and_out_of_order_sequence_numbers_are_rejected() {
        let mut core = core_with(|_| {});
        run(&mut core, 0, 3, 0.0);
        assert!(matches!(
            core.on_sensor(&sample(1, 0.0), 3 * MS),
            Err(Rejection::Replayed { seq: 2, last: 3 })
        ));
        core.on_setpoint(&setpoint(5, 1.0, 0.0), 0).unwrap();
        assert!(core.on_setpoint(&setpoint(5, 9.0, 0.0), 0).is_err());
        assert!(core.on_setpoint(&setpoint(4, 9.0, 0.0), 0).is_err());
        core.on_command(&command(7, Command::EStop), 0).unwrap();
        assert!(core.on_command(&command(7, Command::Reset), 0).is_err());
        assert!(core.on_command(&command(2, Command::Reset), 0).is_err());
        assert!(core.faults_latched().contains(Faults::E_STOP));
        let c = core.counters();
        assert_eq!(
            (c.sensor_replayed, c.setpoint_replayed, c.command_replayed),
            (1, 2, 2)
        );
        assert_eq!(core.state().setpoint_seq, Some(5));
    }

    #[test]
    fn messages_for_other_joints_are_rejected() {
        let mut core = core_with(|_| {});
        let mut s = sample(0, 0.0);
        s.joint = j("J2");
        assert!(matches!(
            core.on_sensor(&s, 0),
            Err(Rejection::WrongJoint { .. })
        ));
        let mut sp = setpoint(1, 1.0, 0.0);
        sp.joint = j("J2");
        assert!(core.on_setpoint(&sp, 0).is_err());
        let mut c = command(1, Command::EStop);
        c.joint = Some(j("J2"));
        assert_eq!(core.on_command(&c, 0), Err(Rejection::NotAddressed));
        assert!(core.faults_latched().is_empty());
        c.joint = Some(j("J1"));
        assert!(core.on_command(&c, 0).is_ok());
        let n = core.counters();
        assert_eq!(
            (
                n.sensor_wrong_joint,
                n.setpoint_wrong_joint,
                n.command_not_addressed
            ),
            (1, 1, 1)
        );
        assert_eq!(n.samples, 0);
    }

    #[test]
    fn torque_limits_are_reported_and_counted() {
        let mut core = core_with(local("const:1000"));
        run(&mut core, 0, 3, 0.0);
        assert!(core.faults_active().contains(Faults::TORQUE_RATE_LIMITED));
        run(&mut core, 3, 40, 0.0);
        assert!(core.faults_active().contains(Faults::MOTOR_TORQUE_LIMITED));
        assert_eq!(core.state().tau_m_nm.abs(), 200.0);
        assert!(core.counters().rate_limited_steps >= 3);
        assert_eq!(core.fault_count(Faults::MOTOR_TORQUE_LIMITED), 1);
        // Limits do not latch.
        assert!(core.faults_latched().is_empty());
    }

    #[test]
    fn designs_are_checked_at_start_up() {
        let cfg = SystemConfig::embedded().unwrap();
        let ag1 = cfg.joint_actuator("J1").unwrap();
        let mut p = AgentParams::new(j("J1"));
        p.design = DesignKind::Continuous;
        assert!(AgentCore::new(ag1, p).is_ok());
        p.period_s = 0.02;
        let err = AgentCore::new(ag1, p).unwrap_err();
        assert!(matches!(err, AgentError::Design { .. }), "{err}");
        p = AgentParams::new(j("J3"));
        p.friction_model = true;
        let ag2 = cfg.joint_actuator("J3").unwrap();
        assert!(matches!(
            AgentCore::new(ag2, p),
            Err(AgentError::NoFrictionModel { .. })
        ));
        p.joint = j("J1");
        assert!(AgentCore::new(ag1, p).is_ok());
        p.ramp_s = 0.0;
        assert!(matches!(AgentCore::new(ag1, p), Err(AgentError::Value(_))));
        for law in Law::ALL {
            let mut p = AgentParams::new(j("J1"));
            p.law = law;
            assert!(AgentCore::new(ag1, p).is_ok(), "{}", law.name());
        }
        // AG2 has no lqg_hi_tuning table: the agent refuses the law and says why.
        let mut p = AgentParams::new(j("J3"));
        p.law = Law::LqgHi;
        let err = AgentCore::new(ag2, p).unwrap_err();
        assert!(matches!(err, AgentError::Design { .. }), "{err}");
        assert!(
            format!("{err:#}").contains("lqg_hi_tuning") || {
                let mut src: Option<&dyn std::error::Error> = std::error::Error::source(&err);
                let mut found = false;
                while let Some(e) = src {
                    found |= e.to_string().contains("lqg_hi_tuning");
                    src = e.source();
                }
                found
            },
            "{err}"
        );
    }

    #[test]
    fn info_and_status_are_json_a_tool_can_read() {
        let mut core = core_with(local("paper"));
        run(&mut core, 0, 10, 0.0);
        // What a tool reads: the info's JSON parsed back into the typed document.
        let text = protocol::status::agent::json_text(&core.info(core.status())).unwrap();
        let info: AgentInfo = serde_json::from_str(&text).unwrap();
        assert_eq!(info.joint, j("J1"));
        assert_eq!(info.law, "jtf1");
        assert_eq!(info.design, "discrete");
        // The gains are a free-form document by design (their shape follows the law).
        for k in ["k1", "k2", "k3", "k4"] {
            assert!(info.gains_in_force["paper"][k].is_f64(), "{k}");
        }
        assert_eq!(info.gains_in_force["K"].as_array().unwrap().len(), 2);
        assert_eq!(info.gains_in_force["L"].as_array().unwrap().len(), 3);
        assert_eq!(info.limits.motor_torque_max_nm, 200.0);
        assert_eq!(info.actuator.k_nm_per_rad, 6300.0);
        assert_eq!(info.status.status, "running");
        assert_eq!(info.status.sensor_tick, 9);
        assert!(info.status.fault_counts.contains_key("StaleSensor"));
        assert!(info.status.faults_latched.is_empty());
        let summary = core.summary();
        assert_eq!(summary.samples, 10);
        assert_eq!(summary.counters.samples, 10);
        assert_eq!(summary.status, "running");
        assert_eq!(summary.faults, core.fault_counts());
        let first = core.next_state_report();
        assert_eq!(core.next_state_report().seq, first.seq + 1);
    }

    /// A sampled free-link joint (the design's own model, exact zero-order hold) in
    /// lockstep with an agent: returns the command of every step. `retune` is called
    /// between steps `at - 1` and `at`.
    fn lockstep(
        core: &mut AgentCore,
        steps: u64,
        at: u64,
        mut retune: impl FnMut(&mut AgentCore),
    ) -> Vec<f64> {
        let (ad, bd) = ag1_sampled_plant();
        let mut e = nalgebra::DVector::from_column_slice(&[0.0, 0.0]);
        let mut out = Vec::new();
        for tick in 0..steps {
            if tick == at {
                retune(core);
            }
            let cmd = core.on_sensor(&sample(tick, e[0]), tick * MS).unwrap();
            out.push(cmd.tau_m_nm);
            e = &ad * &e + &bd * cmd.tau_m_nm;
        }
        out
    }

    fn candidate(core: &AgentCore, q1: f64) -> Candidate {
        let change = retune::TuneChange {
            q1: Some(q1),
            ..retune::TuneChange::default()
        };
        retune::design_candidate(
            core.design_inputs(),
            &change,
            &core.params().tune_rules(),
            core.fallback_q1(),
        )
        .unwrap()
    }

    #[test]
    fn a_retune_swaps_in_bumplessly_at_a_step_boundary() {
        // The paper's setpoint, 20 sin(0.4 pi t) Nm; the swap at t = 2.5 s, where the
        // setpoint moves fastest.
        let steps = 4000;
        let at = 2500;
        let make = || {
            core_with(|p| {
                p.timing = Pacing::Lockstep;
                p.setpoint = SetpointSource::Local("paper".parse().unwrap());
            })
        };
        let old = lockstep(&mut make(), steps, at, |_| {});
        let mut info_before = None;
        let mut info_after = None;
        let new = lockstep(&mut make(), steps, at, |core| {
            info_before = Some(core.info(core.status()));
            let c = candidate(core, 2000.0);
            core.install(c);
            info_after = Some(core.info(core.status()));
        });
        let (info_before, info_after) = (info_before.unwrap(), info_after.unwrap());
        let naive = lockstep(&mut make(), steps, at, |core| {
            let c = candidate(core, 2000.0);
            core.params.retune_transfer_s = 0.0;
            core.install(c);
        });
        // The control case for take_over itself: the retuned regulator put in as built,
        // its estimate and last torque not carried over from the old one.
        let fresh = lockstep(&mut make(), steps, at, |core| {
            core.regulator = candidate(core, 2000.0).built.regulator;
        });
        let i = at as usize;
        // Identical up to the swap.
        assert_eq!(old[..i], new[..i]);
        let before = new[i - 1];
        let old_step = (old[i] - before).abs();
        let new_step = (new[i] - before).abs();
        let naive_step = (naive[i] - before).abs();
        let largest_old_step = old
            .windows(2)
            .skip(100)
            .map(|w| (w[1] - w[0]).abs())
            .fold(0.0, f64::max);
        eprintln!(
            "at the swap: last command {before:.4} Nm; next step of the old regulator {old_step:.4} Nm, \
             of the retuned one {new_step:.4} Nm (without the transfer {naive_step:.4} Nm); \
             largest step of the old regulator over the run {largest_old_step:.4} Nm"
        );
        // The first command after the swap is the old law's on the same estimate (here
        // the observer is the same, only q1 changed): it moves exactly as far as the old
        // regulator's own next step.
        assert!((new[i] - old[i]).abs() < 1e-9, "{} vs {}", new[i], old[i]);
        // The fade adds at most 1.5 |offset| / steps per step (smoothstep's steepest
        // slope) to the new loop's own steps; the offset is about the naive jump.
        let fade_steps = (0.5f64 / 1e-3).round();
        let fade_bound = 1.5 * naive_step / fade_steps;
        let transfer = &new[i - 1..i + 600];
        let largest_new_step = transfer
            .windows(2)
            .map(|w| (w[1] - w[0]).abs())
            .fold(0.0, f64::max);
        eprintln!(
            "largest step over the fade {largest_new_step:.4} Nm (the fade's own slope at most {fade_bound:.4} Nm per step)"
        );
        assert!(
            largest_new_step <= 2.0 * largest_old_step,
            "{largest_new_step} vs {largest_old_step}"
        );
        assert!(
            naive_step > 10.0 * largest_old_step,
            "the test would not show a bump"
        );
        let fresh_step = (fresh[i] - before).abs();
        let largest_gap = |a: &[f64], b: &[f64]| {
            a.iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f64::max)
        };
        let tail = i + 600;
        let after_fade_vs_naive = largest_gap(&new[tail..], &naive[tail..]);
        let after_fade_vs_old = largest_gap(&new[tail..], &old[tail..]);
        eprintln!(
            "without take_over the first step is {fresh_step:.4} Nm; after the fade the retuned \
             command is within {after_fade_vs_naive:.3e} Nm of the switched-at-once one and \
             {after_fade_vs_old:.4} Nm from the old regulator's"
        );
        // Without take_over the swap jumps as far as without the fade: it is the carried
        // estimate and torque that make the first command the old law's.
        assert!(
            fresh_step > 10.0 * largest_old_step,
            "a fresh regulator would not show a bump: {fresh_step}"
        );
        // Bumpless by never switching would pass the checks above: once the fade is over
        // the retuned law must be in force, the command the one switched in at once.
        assert!(
            after_fade_vs_naive < 1e-3 * after_fade_vs_old,
            "{after_fade_vs_naive} vs {after_fade_vs_old}"
        );
        // The info shows what is in force.
        assert_eq!(info_before.tuning.q1, 500.0);
        assert_eq!(info_before.tuning.retuned_count, 0);
        assert_eq!(info_after.tuning.q1, 2000.0);
        assert_eq!(info_after.tuning.retuned_count, 1);
        assert_eq!(info_after.tuning.retuned_after_tick, Some(at - 1));
        assert_ne!(info_before.gains_in_force, info_after.gains_in_force);
        assert!(
            info_after
                .tuning
                .delay_margin_periods
                .is_some_and(|m| m.clamped_link_periods >= 1)
        );
    }

    #[test]
    fn a_retune_with_the_torque_off_adds_no_transfer_and_keeps_the_faults() {
        let mut core = core_with(local("const:10"));
        run(&mut core, 0, 5, 0.0);
        core.on_command(&command(1, Command::EStop), 5 * MS)
            .unwrap();
        let c = candidate(&core, 2000.0);
        core.install(c);
        assert_eq!(core.mode(), AgentMode::TorqueOff);
        assert_eq!(run(&mut core, 5, 10, 0.0).tau_m_nm, 0.0);
        // Right after an install no offset is due in any mode (the first step works it
        // out), so the check is on what the torque-off steps left: no fade pending.
        assert_eq!(
            core.regulator().state().transfer,
            crate::regulator::Transfer::default()
        );
        // The control case: the same swap with the torque on is still fading five steps on.
        let mut on = core_with(local("const:10"));
        run(&mut on, 0, 5, 0.0);
        let c = candidate(&on, 2000.0);
        on.install(c);
        run(&mut on, 5, 10, 0.0);
        assert_ne!(on.regulator().transfer_nm(), 0.0);
        assert_eq!(core.retuned_count(), 1);
        assert_eq!(core.design_inputs().tuning.q1, 2000.0);
    }

    /// The paper's setpoint on the rig's model, real time, the plant stepping every tick
    /// with the last command held and the agent seeing only the ticks `seen` lets
    /// through: the commands it sent, by tick (NaN where it saw nothing).
    fn gappy(core: &mut AgentCore, steps: u64, seen: impl Fn(u64) -> bool) -> Vec<f64> {
        gappy_watched(core, steps, seen, |_, _, _| {})
    }

    /// [`gappy`], with `watch(core, tick, command)` called after each step the agent made.
    fn gappy_watched(
        core: &mut AgentCore,
        steps: u64,
        seen: impl Fn(u64) -> bool,
        mut watch: impl FnMut(&AgentCore, u64, f64),
    ) -> Vec<f64> {
        let (ad, bd) = ag1_sampled_plant();
        let mut e = nalgebra::DVector::from_column_slice(&[0.0, 0.0]);
        let mut tau_m = 0.0;
        let mut out = Vec::new();
        for tick in 0..steps {
            if seen(tick) {
                tau_m = core
                    .on_sensor(&sample(tick, e[0]), tick * MS)
                    .unwrap()
                    .tau_m_nm;
                watch(core, tick, tau_m);
                out.push(tau_m);
            } else {
                out.push(f64::NAN);
            }
            e = &ad * &e + &bd * tau_m;
        }
        out
    }

    /// Every shipped joint's design, as its agent builds it from the configuration (its
    /// design inertia, its tuning), keeps the margin a live retune must: 2 periods of
    /// delay against the free and against the clamped link. J3 and J4 on their actuators'
    /// tuning failed it (unstable against the clamp, spectral radius 1.011).
    #[test]
    fn every_shipped_joint_design_keeps_two_periods_against_the_free_and_the_clamped_link() {
        let cfg = SystemConfig::embedded().unwrap();
        for joint in ["J1", "J2", "J3", "J4"] {
            let params = AgentParams::new(j(joint));
            let rules = params.tune_rules();
            let actuator = cfg.joint_design_actuator(joint).unwrap();
            let core = AgentCore::new(&actuator, params).unwrap();
            let margins = core
                .info(core.status())
                .tuning
                .delay_margin_periods
                .unwrap_or_else(|| panic!("{joint}: unstable in one environment"));
            eprintln!(
                "{joint}: free link {} periods, clamped link {}",
                margins.free_link_periods, margins.clamped_link_periods
            );
            assert!(
                margins.free_link_periods >= rules.min_delay_margin_periods
                    && margins.clamped_link_periods >= rules.min_delay_margin_periods,
                "{joint}: {margins:?}"
            );
        }
    }

    fn paper_core(fallback: bool) -> AgentCore {
        core_with(|p| {
            p.setpoint = SetpointSource::Local("paper".parse().unwrap());
            p.late_sample_fallback = fallback;
        })
    }

    #[test]
    fn bunched_samples_switch_to_the_fallback_law_bumplessly_and_back_after_the_hold() {
        // Samples bunched from tick 1000 to 1600 (two seen, two lost: gaps of 0 and 2
        // periods in turn), then all of them again.
        let seen = |tick: u64| !(1000..1600).contains(&tick) || tick % 4 < 2;
        let mut core = paper_core(true);
        let nominal = *core.regulator().gains();
        let fallback_gains = core.fallback().unwrap().0.gains;
        assert_ne!(nominal, fallback_gains);
        let mut switches = Vec::new();
        let mut commands = Vec::new();
        let mut law = LawInForce::Nominal;
        gappy_watched(&mut core, 4000, seen, |core, tick, tau_m| {
            commands.push((tick, tau_m));
            if core.law_in_force() != law {
                law = core.law_in_force();
                switches.push((tick, law));
            }
        });
        eprintln!("switches: {switches:?}");
        assert_eq!(switches.len(), 2, "{switches:?}");
        let (entered, left) = (switches[0], switches[1]);
        assert_eq!(entered.1, LawInForce::Fallback);
        // About 17 samples of one missed period on average take the mean over 0.15.
        assert!(
            (1000 + 2 * 15..=1000 + 2 * 20).contains(&entered.0),
            "{switches:?}"
        );
        assert_eq!(left.1, LawInForce::Nominal);
        // Back once the mean is under 0.03 and a second has passed since the switch.
        assert!(left.0 >= entered.0 + 1000, "{switches:?}");
        assert!(left.0 < entered.0 + 1100, "{switches:?}");
        assert_eq!(*core.regulator().gains(), nominal);
        let status = core.status().late_samples.unwrap();
        assert_eq!((status.law.as_str(), status.switches), ("nominal", 2));

        // Up to the switch, and at the switch itself, the commands are those of the agent
        // without a fallback: the first step of the new law commands the old one's torque.
        let without = gappy(&mut paper_core(false), 4000, seen);
        for &(tick, cmd) in commands.iter().take_while(|(t, _)| *t <= entered.0) {
            assert_eq!(cmd, without[tick as usize], "tick {tick}");
        }
        // Then the fade: no step of the command larger than the largest one without gaps.
        let clean = gappy(&mut paper_core(true), 4000, |_| true);
        let largest_clean_step = clean
            .windows(2)
            .skip(100)
            .map(|w| (w[1] - w[0]).abs())
            .fold(0.0, f64::max);
        let largest_step = commands
            .windows(2)
            .filter(|w| w[0].0 > 1600 && w[1].0 == w[0].0 + 1)
            .map(|w| (w[1].1 - w[0].1).abs())
            .fold(0.0, f64::max);
        eprintln!(
            "largest command step after the gaps {largest_step:.4} Nm, without gaps {largest_clean_step:.4} Nm"
        );
        assert!(largest_step < 1.5 * largest_clean_step);
    }

    #[test]
    fn without_the_fallback_or_without_gaps_the_law_never_changes() {
        let lossy = |tick: u64| tick.is_multiple_of(2);
        let mut off = paper_core(false);
        gappy(&mut off, 3000, lossy);
        assert_eq!(off.law_in_force(), LawInForce::Nominal);
        assert!(off.status().late_samples.is_none());
        assert!(off.info(off.status()).late_sample_fallback.is_none());
        let mut clean = paper_core(true);
        gappy(&mut clean, 3000, |_| true);
        let status = clean.status().late_samples.unwrap();
        assert_eq!((status.law.as_str(), status.switches), ("nominal", 0));
        assert_eq!(status.missed_per_sample, 0.0);
        let info = clean.info(clean.status()).late_sample_fallback.unwrap();
        assert_eq!(info.q1, 50.0);
        assert!(info.delay_margin_periods.is_some());
    }

    #[test]
    fn a_retune_while_falling_back_puts_the_new_fallback_law_in_force() {
        let mut core = paper_core(true);
        gappy(&mut core, 1500, |tick| tick % 4 < 2);
        assert_eq!(core.law_in_force(), LawInForce::Fallback);
        let c = candidate(&core, 2000.0);
        let (new_nominal, new_fallback) = (
            *c.built.regulator.gains(),
            c.fallback.as_ref().unwrap().gains,
        );
        core.install(c);
        assert_eq!(core.design_inputs().tuning.q1, 2000.0);
        assert_eq!(core.fallback().unwrap().0.tuning.q1, 50.0);
        assert_eq!(*core.regulator().gains(), new_fallback);
        // Fresh samples: back to the new nominal law.
        for tick in 1500..4000 {
            core.on_sensor(&sample(tick, 0.0), tick * MS).unwrap();
        }
        assert_eq!(core.law_in_force(), LawInForce::Nominal);
        assert_eq!(*core.regulator().gains(), new_nominal);
    }

    /// The ag1 joint `e = [tau_s, tau_s']` sampled at 1 kHz: `e+ = ad e + bd tau_m`.
    fn ag1_sampled_plant() -> (nalgebra::DMatrix<f64>, nalgebra::DVector<f64>) {
        let model =
            JointModel::from_actuator(SystemConfig::embedded().unwrap().actuator("ag1").unwrap())
                .unwrap();
        let (ad, bd) = crate::design::zoh(&model.a(), &model.b(), 1e-3);
        (ad, bd.column(0).into_owned())
    }

    fn scheduled_core() -> AgentCore {
        let cfg = SystemConfig::embedded().unwrap();
        core_with(|p| p.gain_schedule = cfg.joints["J1"].gain_schedule)
    }

    /// Steps `core` on the ag1 joint model for `steps` ticks, a setpoint every 4th tick
    /// carrying `inertia(tick)`; returns the commands.
    fn scheduled_run(core: &mut AgentCore, steps: u64, inertia: impl Fn(u64) -> f64) -> Vec<f64> {
        let (ad, bd) = ag1_sampled_plant();
        let mut e = nalgebra::DVector::from_column_slice(&[0.0, 0.0]);
        let mut out = Vec::new();
        for tick in 0..steps {
            if tick.is_multiple_of(4) {
                let sp = Setpoint {
                    link_inertia_kg_m2: Some(inertia(tick)),
                    ..setpoint(tick / 4 + 1, 5.0, 0.0)
                };
                core.on_setpoint(&sp, tick * MS).unwrap();
            }
            let tau_m = core
                .on_sensor(&sample(tick, e[0]), tick * MS)
                .unwrap()
                .tau_m_nm;
            out.push(tau_m);
            e = &ad * &e + &bd * tau_m;
        }
        out
    }

    #[test]
    fn a_scheduled_agent_follows_the_reported_inertia_bumplessly_and_keeps_tracking() {
        let mut core = scheduled_core();
        let schedule = core.schedule().unwrap().clone();
        let points = schedule.points().len();
        // The inertia sweeps from below the table to its top and back over 4 s.
        let sweep = |tick: u64| {
            let u = (tick as f64 / 4000.0 * std::f64::consts::TAU).sin().abs();
            0.3 * (1.8_f64 / 0.3).powf(u)
        };
        let commands = scheduled_run(&mut core, 4000, sweep);
        let status = core.status().gain_schedule.unwrap();
        eprintln!("status {status:?}");
        // Up through every point and back down.
        assert!(status.switches >= 2 * (points as u64 - 1), "{status:?}");
        let gains_now = *core.regulator().gains();
        let point = core.schedule().unwrap().point_in_force().unwrap();
        assert_eq!(gains_now, point.nominal);
        // Bumpless: no command step larger than the largest of the unscheduled agent on
        // the same setpoints after its start (the sensor is noiseless here; the link
        // accelerates, so without re-expressing the disturbance estimate for the new
        // inertia each switch stepped the command by 3-7 Nm).
        let fixed = scheduled_run(&mut core_with(|_| ()), 4000, sweep);
        let largest = |c: &[f64]| {
            c.windows(2)
                .skip(200)
                .map(|w| (w[1] - w[0]).abs())
                .fold(0.0, f64::max)
        };
        eprintln!(
            "largest command step: scheduled {:.4} Nm, fixed {:.4} Nm",
            largest(&commands),
            largest(&fixed)
        );
        assert!(largest(&commands) < 1.5 * largest(&fixed).max(0.05));
        // And it tracks: the sensor torque (the state) settles on the setpoint's.
        let tail = &commands[3500..];
        let spread = tail.iter().fold(0.0_f64, |m, c| m.max((c - tail[0]).abs()));
        assert!(spread < 0.5, "commands vary by {spread} Nm at the end");
        // Where the supervisor sends no inertia, the schedule holds its point.
        let before = core.status().gain_schedule.unwrap();
        core.on_setpoint(&setpoint(5000, 5.0, 0.0), 4000 * MS)
            .unwrap();
        assert_eq!(core.status().gain_schedule.unwrap(), before);
        // Snapshot and restore bring back the point and its regulator.
        let snap = core.snapshot();
        let mut other = scheduled_core();
        other.restore(&snap);
        assert_eq!(
            other.schedule().unwrap().state(),
            core.schedule().unwrap().state()
        );
        assert_eq!(*other.regulator().gains(), *core.regulator().gains());
        assert_eq!(other.regulator().state(), core.regulator().state());
    }

    #[test]
    fn a_scheduled_agent_refuses_a_live_retune_and_shows_its_table() {
        let core = scheduled_core();
        let desk = crate::node::TuneDesk::new(&core);
        let request = protocol::TuneRequest {
            seq: 1,
            timestamp_ns: 0,
            joint: j("J1"),
            q1: Some(800.0),
            q2: None,
            v_over_w: None,
        };
        let err = desk
            .design(Some(&protocol::encode(&request).unwrap()))
            .unwrap_err();
        assert!(err.contains("--gain-schedule"), "{err}");
        let info = core.info(core.status());
        let table = info.gain_schedule.unwrap();
        assert_eq!(table.points.len(), 4);
        assert!(
            table
                .points
                .iter()
                .all(|p| p.closed_loop_spectral_radius < 1.0)
        );
        assert!(table.dwell_periods >= 1);
        // Without a table in the configuration, the flag's table is refused at once.
        let bad = protocol::GainScheduleConfig {
            link_inertia_min_kg_m2: 0.02,
            link_inertia_max_kg_m2: 50.0,
            points: 2,
            hysteresis: 0.2,
        };
        let cfg = SystemConfig::embedded().unwrap();
        let mut p = AgentParams::new(j("J1"));
        p.gain_schedule = Some(bad);
        let err = AgentCore::new(cfg.joint_actuator("J1").unwrap(), p).unwrap_err();
        assert!(err.to_string().contains("--gain-schedule for J1"), "{err}");
    }
}
