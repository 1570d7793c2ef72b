//! One scenario run for the studies (`exo-lab scenario`, the reproduction report, the
//! scenario tests): the real plant node and the real agent node of the scenario's joint
//! on the in-memory driver, in lockstep (the sample of tick n, one agent step, its
//! command held over the next period), with what a study varies around them: the
//! plant's mismatch (`jl_scale`, `k_scale`), a transport delay on the command, the
//! design's weights, and the plant's true states in place of the filter's (the paper's
//! Fig. 7). Lockstep over Zenoh gives the same trajectory bit for bit
//! (`tests/tests/distributed.rs`).

use std::collections::VecDeque;

use joint_agent::node::{AgentNode, COMMAND, NodeConfig, SENSOR};
use joint_agent::setpoint::SetpointProfile;
use joint_agent::shaping::Shaping;
use joint_agent::{
    AgentCore, AgentError, AgentParams, DesignKind, Filter, Law, Regulator, SetpointGain,
    SetpointSource, Tuning,
};
use protocol::node::{
    Declarations, Input, Node, Outbox, PublicationId, QueryId, QueryableId, SubscriptionId,
};
use protocol::{JointId, JointTruth, Keys, MotorCommand, Pacing, SensorSample, SystemConfig};
use serde::{Deserialize, Serialize};
use sim_plant::node::{PlantNode, PlantSettings};
use sim_plant::{JointDrive, Scenario, ScenarioOptions};
use thiserror::Error;

use crate::in_memory::InMemoryDriver;

/// How the controller gets its states.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum States {
    /// The Kalman filter, fed the measured sensor torque.
    Estimated,
    /// The plant's true `tau_s`, `tau_s'` and lumped disturbance (Fig. 7 ignores
    /// measurement errors).
    Exact,
}

/// Everything that defines a run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunSpec {
    pub scenario: String,
    pub law: Law,
    pub states: States,
    pub design: DesignKind,
    pub period_s: f64,
    pub seed: u64,
    /// Use the friction model (law 5); `None`: the scenario's choice.
    pub friction_model: Option<bool>,
    /// Setpoint profile; `None`: the scenario's.
    pub setpoint: Option<String>,
    /// Overrides of the design's tuning (`None`: the actuator configuration's).
    pub q1: Option<f64>,
    pub q2: Option<f64>,
    pub v: Option<f64>,
    /// Plant mismatch for robustness studies.
    pub jl_scale: f64,
    pub k_scale: f64,
    /// Pure transport delay between the sample and the applied torque, in periods.
    pub delay_periods: usize,
    /// Override the scenario's duration.
    pub duration_s: Option<f64>,
    /// Start of the window the error metrics cover (the paper's transient is excluded).
    pub metrics_from_s: f64,
    /// How `tau_s^D` is set from `tau_l^D` (the profile minus gravity) and `tau_g`:
    /// the paper's three ways (section III).
    pub shaping: Shaping,
    /// Noise of the handle's force sensor as an interaction torque, Nm rms (ASSUMED;
    /// the interaction loop reads it).
    pub handle_sensor_noise_nm: f64,
    /// What the agent's filter reads: the sensor alone or the deflection too.
    pub filter: Filter,
    /// The link encoder's counts per revolution, for the plant and the agent alike
    /// (ASSUMED; `None`: the actuator's configuration).
    pub link_encoder_counts_per_rev: Option<u32>,
    /// The law's set-point gain.
    pub setpoint_gain: SetpointGain,
    /// The link angle the agent reads is derived as `theta_m + tau_s / k` from the motor
    /// encoder and the torque sensor (no link encoder), as a drive without one would
    /// report it; `false`: the (ASSUMED) link encoder's.
    pub derived_link_angle: bool,
}

pub use sim_plant::HANDLE_SENSOR_NOISE_NM;

impl RunSpec {
    pub fn new(scenario: &str, law: Law) -> Self {
        Self {
            scenario: scenario.to_owned(),
            law,
            states: States::Estimated,
            design: DesignKind::Discrete,
            period_s: 1e-3,
            seed: 1,
            friction_model: None,
            setpoint: None,
            q1: None,
            q2: None,
            v: None,
            jl_scale: 1.0,
            k_scale: 1.0,
            delay_periods: 0,
            duration_s: None,
            metrics_from_s: 2.0,
            shaping: Shaping::Simple,
            handle_sensor_noise_nm: HANDLE_SENSOR_NOISE_NM,
            filter: Filter::Torque,
            link_encoder_counts_per_rev: None,
            setpoint_gain: SetpointGain::Design,
            derived_link_angle: false,
        }
    }
}

/// One tick of a run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TraceRow {
    pub time_s: f64,
    pub tau_s_d_nm: f64,
    pub tau_s_nm: f64,
    pub tau_s_measured_nm: f64,
    pub tau_s_hat_nm: f64,
    pub disturbance_hat_nm: f64,
    /// `tau_l + tau_g`: what the disturbance estimate is compared with.
    pub tau_lg_nm: f64,
    pub tau_m_nm: f64,
    pub theta_l_rad: f64,
    pub error_nm: f64,
    /// The desired interaction torque `tau_l^D` and the true one, `tau_l`.
    pub tau_l_d_nm: f64,
    pub tau_l_nm: f64,
}

impl TraceRow {
    pub const CSV_HEADER: &'static str = "time_s,tau_s_d_nm,tau_s_nm,tau_s_measured_nm,tau_s_hat_nm,disturbance_hat_nm,tau_lg_nm,tau_m_nm,theta_l_rad,error_nm,tau_l_d_nm,tau_l_nm";

    pub fn csv(&self) -> String {
        format!(
            "{},{},{},{},{},{},{},{},{},{},{},{}",
            self.time_s,
            self.tau_s_d_nm,
            self.tau_s_nm,
            self.tau_s_measured_nm,
            self.tau_s_hat_nm,
            self.disturbance_hat_nm,
            self.tau_lg_nm,
            self.tau_m_nm,
            self.theta_l_rad,
            self.error_nm,
            self.tau_l_d_nm,
            self.tau_l_nm
        )
    }
}

/// The figures a run is judged by (over `t >= metrics_from_s`, except the peaks of the
/// motor torque, which cover the whole run).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Metrics {
    /// `max |tau_s - tau_s^D|`.
    pub max_abs_error_nm: f64,
    pub rms_error_nm: f64,
    pub peak_motor_torque_nm: f64,
    pub rms_motor_torque_nm: f64,
    /// `max |d^ - (tau_l + tau_g)|`: the interaction-torque estimate's error.
    pub max_abs_tau_l_estimate_error_nm: f64,
    pub rms_tau_l_estimate_error_nm: f64,
    /// `max |tau_l - tau_l^D|`: what the user feels against what the exercise asks.
    pub max_abs_interaction_error_nm: f64,
    pub rms_interaction_error_nm: f64,
    /// A non-finite value or a sensor on its stop: the loop did not hold.
    pub diverged: bool,
    pub ticks: u64,
}

/// The figures `exo-lab scenario --json` prints, beside what was run
/// ([`ScenarioReport`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScenarioFigures {
    pub max_abs_error_nm: f64,
    pub rms_error_nm: f64,
    pub peak_motor_torque_nm: f64,
    pub rms_motor_torque_nm: f64,
    pub max_abs_tau_l_estimate_error_nm: f64,
    pub rms_tau_l_estimate_error_nm: f64,
    pub diverged: bool,
    pub ticks: u64,
}

impl From<&Metrics> for ScenarioFigures {
    fn from(m: &Metrics) -> Self {
        Self {
            max_abs_error_nm: m.max_abs_error_nm,
            rms_error_nm: m.rms_error_nm,
            peak_motor_torque_nm: m.peak_motor_torque_nm,
            rms_motor_torque_nm: m.rms_motor_torque_nm,
            max_abs_tau_l_estimate_error_nm: m.max_abs_tau_l_estimate_error_nm,
            rms_tau_l_estimate_error_nm: m.rms_tau_l_estimate_error_nm,
            diverged: m.diverged,
            ticks: m.ticks,
        }
    }
}

/// `exo-lab scenario --json`: the scenario, the law, the whole spec and the figures.
#[derive(Debug, Clone, Serialize)]
pub struct ScenarioReport<'a> {
    pub scenario: &'a str,
    pub law: &'static str,
    pub spec: &'a RunSpec,
    #[serde(flatten)]
    pub figures: ScenarioFigures,
}

#[derive(Debug, Error)]
pub enum RunError {
    #[error("configuration: {0}")]
    Config(#[from] protocol::ConfigError),
    #[error("plant: {0}")]
    Plant(#[from] sim_plant::PlantError),
    #[error(transparent)]
    Agent(#[from] AgentError),
    #[error("joint: {0}")]
    Joint(#[from] protocol::JointIdError),
    #[error("keys: {0}")]
    Keys(#[from] protocol::KeyError),
    #[error("the in-memory run: {0}")]
    Driver(String),
    #[error("invalid value: {0}")]
    Value(#[from] protocol::ValueError),
    #[error("{0}")]
    Setpoint(String),
    #[error("{0}")]
    Unsupported(String),
}

/// A finished run.
#[derive(Debug, Clone)]
pub struct RunResult {
    pub metrics: Metrics,
    pub trace: Vec<TraceRow>,
}

/// The weights of the design `spec` asks for (`None`: the law's configured ones).
fn tuning(spec: &RunSpec, actuator: &protocol::ActuatorConfig) -> Result<Option<Tuning>, RunError> {
    if spec.q1.is_none() && spec.q2.is_none() && spec.v.is_none() {
        return Ok(None);
    }
    let base = Tuning::for_law_and_filter(actuator, spec.law, spec.filter)?;
    Ok(Some(Tuning::new(
        spec.q1.unwrap_or(base.q1),
        spec.q2.unwrap_or(base.q2),
        base.w_nm2,
        spec.v.unwrap_or(base.v),
    )?))
}

/// The parameters of the agent `spec` runs: lockstep, following `setpoint`.
fn agent_params(
    spec: &RunSpec,
    actuator: &protocol::ActuatorConfig,
    joint: JointId,
    friction_model: bool,
    setpoint: SetpointSource,
) -> Result<AgentParams, RunError> {
    Ok(AgentParams {
        law: spec.law,
        design: spec.design,
        friction_model,
        period_s: spec.period_s,
        timing: Pacing::Lockstep,
        setpoint,
        shaping: spec.shaping,
        tuning: tuning(spec, actuator)?,
        filter: spec.filter,
        setpoint_gain: spec.setpoint_gain,
        ..AgentParams::new(joint)
    })
}

/// The regulator the agent of `spec` runs on `actuator`, built as the agent builds it
/// (so a design the agent would refuse is refused here too).
pub fn regulator(
    spec: &RunSpec,
    actuator: &protocol::ActuatorConfig,
    friction_model: bool,
) -> Result<Regulator, RunError> {
    // The joint's id does not enter the design.
    let joint = JointId::new(1)?;
    let params = agent_params(
        spec,
        actuator,
        joint,
        friction_model,
        SetpointSource::Supervisor,
    )?;
    Ok(AgentCore::new(actuator, params)?.regulator().clone())
}

/// The plant's true parameters the exact states are computed with.
#[derive(Debug, Clone, Copy)]
struct TrueParameters {
    k_nm_per_rad: f64,
    jm_kg_m2: f64,
    jl_kg_m2: f64,
}

/// What one agent step left, for the trace.
#[derive(Debug, Clone, Copy)]
struct AgentStep {
    tick: u64,
    tau_s_d_nm: f64,
    tau_l_d_nm: f64,
    tau_m_nm: f64,
    tau_s_hat_nm: f64,
    disturbance_hat_nm: f64,
}

/// The agent's node with what a study puts around it: with exact states, each sensor
/// sample waits for the plant's truth of its tick (published right after it, at the same
/// instant), which sets the states the step uses; with a delay, each command leaves with
/// the torque computed `delay` periods before (zero at first), as a transport delay
/// would apply it. Each step's figures are kept for the trace.
struct StudyAgent {
    agent: AgentNode,
    /// With [`RunSpec::derived_link_angle`]: the stiffness the link angle is derived
    /// through (the agent's configured one).
    derive_link_angle_k: Option<f64>,
    exact: Option<(TrueParameters, SubscriptionId)>,
    truth_key: String,
    held_sensor: Option<(String, Vec<u8>)>,
    in_flight: Option<VecDeque<f64>>,
    steps: VecDeque<AgentStep>,
    last_tick: Option<u64>,
    error: Option<String>,
}

impl StudyAgent {
    fn new(
        agent: AgentNode,
        exact: Option<TrueParameters>,
        truth_key: String,
        delay_periods: usize,
        derive_link_angle_k: Option<f64>,
    ) -> Self {
        let truth_subscription = SubscriptionId(agent.declarations().subscriptions.len());
        Self {
            agent,
            derive_link_angle_k,
            exact: exact.map(|p| (p, truth_subscription)),
            truth_key,
            held_sensor: None,
            in_flight: (delay_periods > 0).then(|| VecDeque::from(vec![0.0; delay_periods])),
            steps: VecDeque::new(),
            last_tick: None,
            error: None,
        }
    }

    /// The true states `[tau_s, tau_s', d, 0]` of the plant's `truth`: `d` is the
    /// disturbance the controller's model lumps, `tau_l + tau_g - (tau_d - tau_d^) Jl/Jm`.
    fn exact_states(&self, p: &TrueParameters, truth: &JointTruth) -> [f64; 4] {
        let tau_d_hat = self
            .agent
            .core()
            .regulator()
            .friction()
            .map_or(0.0, |f| f.torque_nm(truth.theta_m_dot_rad_per_s));
        let tau_lg = truth.tau_l_nm + truth.tau_g_nm;
        let d = tau_lg - (truth.tau_d_nm - tau_d_hat) * p.jl_kg_m2 / p.jm_kg_m2;
        [
            truth.tau_s_nm,
            p.k_nm_per_rad * (truth.theta_l_dot_rad_per_s - truth.theta_m_dot_rad_per_s),
            d,
            0.0,
        ]
    }

    /// With [`RunSpec::derived_link_angle`], a sensor sample re-encoded with its link
    /// angle derived from the motor encoder and the sensor; `None`: deliver it as it is.
    fn derived_sample(&mut self, payload: &[u8]) -> Option<Vec<u8>> {
        let k = self.derive_link_angle_k?;
        let rewritten = protocol::decode::<SensorSample>(payload).and_then(|mut s| {
            s.theta_l_rad = s.theta_m_rad + s.tau_s_nm / k;
            protocol::encode(&s)
        });
        rewritten
            .map_err(|e| {
                self.error
                    .get_or_insert_with(|| format!("deriving the link angle: {e}"));
            })
            .ok()
    }

    fn deliver(&mut self, now_ns: u64, input: Input<'_>, out: &mut dyn Outbox) {
        let derived = match input {
            Input::Message {
                subscription: SENSOR,
                payload,
                ..
            } => self.derived_sample(payload),
            _ => None,
        };
        let input = match (input, &derived) {
            (
                Input::Message {
                    subscription, key, ..
                },
                Some(bytes),
            ) => Input::Message {
                subscription,
                key,
                payload: bytes,
            },
            (input, _) => input,
        };
        let mut delayed = DelayedOutbox {
            out,
            in_flight: self.in_flight.as_mut(),
            error: &mut self.error,
        };
        self.agent.handle(now_ns, input, &mut delayed);
        self.note_step();
    }

    fn note_step(&mut self) {
        let core = self.agent.core();
        let Some(tick) = core.last_sample().map(|s| s.tick) else {
            return;
        };
        if self.last_tick == Some(tick) {
            return;
        }
        self.last_tick = Some(tick);
        self.steps.push_back(AgentStep {
            tick,
            tau_s_d_nm: core.tau_s_d_nm(),
            tau_l_d_nm: core.tau_l_d_nm(),
            tau_m_nm: core.tau_m_nm(),
            tau_s_hat_nm: core.regulator().tau_s_hat_nm(),
            disturbance_hat_nm: core.regulator().disturbance_hat_nm(),
        });
    }
}

/// The agent's outbox with the transport delay on its commands.
struct DelayedOutbox<'a> {
    out: &'a mut dyn Outbox,
    in_flight: Option<&'a mut VecDeque<f64>>,
    error: &'a mut Option<String>,
}

impl Outbox for DelayedOutbox<'_> {
    fn publish(&mut self, publication: PublicationId, payload: &[u8]) {
        let Some(in_flight) = self.in_flight.as_deref_mut() else {
            self.out.publish(publication, payload);
            return;
        };
        if publication != COMMAND {
            self.out.publish(publication, payload);
            return;
        }
        let delayed = protocol::decode::<MotorCommand>(payload).and_then(|mut command| {
            in_flight.push_back(command.tau_m_nm);
            command.tau_m_nm = in_flight.pop_front().unwrap_or(0.0);
            protocol::encode(&command)
        });
        match delayed {
            Ok(bytes) => self.out.publish(publication, &bytes),
            Err(e) => {
                self.error
                    .get_or_insert_with(|| format!("delaying a motor command: {e}"));
                self.out.publish(publication, payload);
            }
        }
    }

    fn reply(&mut self, query: QueryId, payload: &[u8]) {
        self.out.reply(query, payload);
    }

    fn set_answer(&mut self, queryable: QueryableId, payload: &[u8]) {
        self.out.set_answer(queryable, payload);
    }
}

impl Node for StudyAgent {
    fn declarations(&self) -> Declarations {
        let mut declarations = self.agent.declarations();
        if self.exact.is_some() {
            declarations.subscriptions.push(self.truth_key.clone());
        }
        declarations
    }

    fn handle(&mut self, now_ns: u64, input: Input<'_>, out: &mut dyn Outbox) {
        match (input, self.exact) {
            (
                Input::Message {
                    subscription: SENSOR,
                    key,
                    payload,
                },
                Some(_),
            ) => {
                self.held_sensor = Some((key.to_owned(), payload.to_vec()));
            }
            (
                Input::Message {
                    subscription,
                    payload,
                    ..
                },
                Some((parameters, truth_subscription)),
            ) if subscription == truth_subscription => {
                match protocol::decode::<JointTruth>(payload) {
                    Ok(truth) => {
                        let x = self.exact_states(&parameters, &truth);
                        self.agent.core_mut().use_exact_states(x);
                    }
                    Err(e) => {
                        self.error
                            .get_or_insert_with(|| format!("the plant's truth: {e}"));
                    }
                }
                if let Some((key, payload)) = self.held_sensor.take() {
                    let input = Input::Message {
                        subscription: SENSOR,
                        key: &key,
                        payload: &payload,
                    };
                    self.deliver(now_ns, input, out);
                }
            }
            (input, _) => self.deliver(now_ns, input, out),
        }
    }

    fn next_wake_ns(&self) -> Option<u64> {
        self.agent.next_wake_ns()
    }

    fn finished(&self) -> bool {
        self.agent.finished()
    }

    fn stop(&mut self, now_ns: u64, out: &mut dyn Outbox) {
        let mut delayed = DelayedOutbox {
            out,
            in_flight: self.in_flight.as_mut(),
            error: &mut self.error,
        };
        self.agent.stop(now_ns, &mut delayed);
    }
}

/// Runs a scenario in lockstep on the real nodes and measures it.
pub fn run(spec: &RunSpec, config: &SystemConfig) -> Result<RunResult, RunError> {
    protocol::validate::positive("period", spec.period_s)?;
    let with_link_encoder;
    let config = match spec.link_encoder_counts_per_rev {
        None => config,
        Some(counts) => {
            let mut changed = config.clone();
            for actuator in changed.actuators.values_mut() {
                actuator.link_encoder_counts_per_rev = Some(counts);
                actuator.validate()?;
            }
            with_link_encoder = changed;
            &with_link_encoder
        }
    };
    spec.shaping.validate()?;
    let options = ScenarioOptions {
        seed: spec.seed,
        jl_scale: spec.jl_scale,
        k_scale: spec.k_scale,
        ..ScenarioOptions::default()
    };
    let scenario = Scenario::build(&spec.scenario, config, &options)?;
    if scenario.joints.len() != 1 {
        return Err(RunError::Unsupported(format!(
            "scenario {} has {} joints and takes its setpoints from the supervisor; a \
             study steps one joint with a local profile (run the plant, the agents and \
             the supervisor: `exo-lab launch`)",
            scenario.name,
            scenario.joints.len()
        )));
    }
    let joint: JointId = scenario.joints[0].parse()?;
    let actuator = config.actuator(&scenario.actuators[0])?.clone();
    let friction_model = spec
        .friction_model
        .unwrap_or(scenario.controller.friction_model);
    let profile: SetpointProfile = spec
        .setpoint
        .as_deref()
        .or(scenario.controller.setpoint)
        .ok_or_else(|| {
            RunError::Setpoint(format!(
                "scenario {} has no local setpoint profile: pass one",
                scenario.name
            ))
        })?
        .parse()
        .map_err(RunError::Setpoint)?;
    let exact = match spec.states {
        States::Estimated => None,
        States::Exact => {
            let (k_nm_per_rad, jm_kg_m2) = match scenario.plant.drive(0)? {
                JointDrive::Flexible(p) => (p.k_nm_per_rad, p.jm_kg_m2),
                JointDrive::Passive(_) => (0.0, 1.0),
            };
            Some(TrueParameters {
                k_nm_per_rad,
                jm_kg_m2,
                // Prescribed motion and the rig have one link inertia.
                jl_kg_m2: actuator.jl_kg_m2 * spec.jl_scale,
            })
        }
    };
    let duration_s = spec.duration_s.unwrap_or(scenario.duration_s);
    let ticks = (duration_s / spec.period_s).round() as u64;
    let (ticks_planned, limit) = sim_plant::planned_ticks(duration_s, spec.period_s, None)?;
    let keys = Keys::new(protocol::DEFAULT_PREFIX)?;
    let truth_key = keys.plant_truth(joint);
    let plant = PlantNode::new(PlantSettings {
        keys: keys.clone(),
        scenario,
        joints: vec![joint],
        pacing: Pacing::Lockstep,
        period_s: spec.period_s,
        ticks_planned,
        limit,
        lockstep_timeout_ms: 5000,
        drive_watchdog_ticks: sim_plant::DRIVE_WATCHDOG_TICKS,
        wait_for_agents_ms: 30_000,
        // In memory nothing starts up beside the first ticks.
        start_settle_ms: 0,
        supervisor_every: 0,
        truth_every: u64::from(exact.is_some()),
        status_hz: 10.0,
        seed: spec.seed,
        handle_sensor_noise_nm: spec.handle_sensor_noise_nm,
        sequence_base: 0,
        wait_for_subscribers: false,
        trace: true,
    })?;
    let params = agent_params(
        spec,
        &actuator,
        joint,
        friction_model,
        SetpointSource::Local(profile),
    )?;
    let agent = AgentNode::new(
        AgentCore::new(&actuator, params)?,
        NodeConfig {
            keys,
            state_every: 4,
            status_interval_ns: 100_000_000,
            duration_ns: None,
            max_samples: Some(ticks),
            shed_late_samples: false,
            recorder: None,
        },
    );
    let mut driver = InMemoryDriver::new(spec.seed);
    let plant = driver.add("sim-plant", Box::new(plant));
    let agent = driver.add(
        &format!("joint-agent {joint}"),
        Box::new(StudyAgent::new(
            agent,
            exact,
            truth_key,
            spec.delay_periods,
            spec.derived_link_angle.then_some(actuator.k_nm_per_rad),
        )),
    );
    let sensor_range = actuator.sensor_range_nm;
    let mut trace = Vec::with_capacity(ticks as usize);
    let mut diverged = false;
    let mut events = 0u64;
    let mut rows = Vec::with_capacity(1);
    // One event at a time, so each step's trace rows are read before the next step.
    'run: while let Some(handled) = driver.step(u64::MAX) {
        events += 1;
        if events > 1000 * ticks.max(1) {
            return Err(RunError::Driver(format!(
                "the run did not end within {events} events"
            )));
        }
        let stepped = handled == plant
            && driver
                .node_mut::<PlantNode>(plant)
                .and_then(PlantNode::take_trace_rows)
                .map(|new| {
                    rows.clear();
                    rows.extend(new);
                })
                .is_some();
        if stepped {
            let study = driver
                .node_mut::<StudyAgent>(agent)
                .ok_or_else(|| RunError::Driver("the agent's node is gone".into()))?;
            if let Some(e) = study.error.take() {
                return Err(RunError::Driver(e));
            }
            for row in &rows {
                while study.steps.front().is_some_and(|s| s.tick < row.tick) {
                    study.steps.pop_front();
                }
                let step = study
                    .steps
                    .pop_front()
                    .filter(|s| s.tick == row.tick)
                    .ok_or_else(|| {
                        RunError::Driver(format!(
                            "the plant stepped tick {} without the agent's step of it",
                            row.tick
                        ))
                    })?;
                let error_nm = row.tau_s_true_nm - step.tau_s_d_nm;
                trace.push(TraceRow {
                    time_s: row.time_s,
                    tau_s_d_nm: step.tau_s_d_nm,
                    tau_s_nm: row.tau_s_true_nm,
                    tau_s_measured_nm: row.tau_s_measured_nm,
                    tau_s_hat_nm: step.tau_s_hat_nm,
                    disturbance_hat_nm: step.disturbance_hat_nm,
                    tau_lg_nm: row.tau_l_nm + row.tau_g_nm,
                    tau_m_nm: step.tau_m_nm,
                    theta_l_rad: row.theta_l_rad,
                    error_nm,
                    // The local profile is `tau_l^D + tau_g`.
                    tau_l_d_nm: step.tau_l_d_nm - row.tau_g_nm,
                    tau_l_nm: row.tau_l_nm,
                });
                if !error_nm.is_finite() || row.tau_s_true_nm.abs() >= sensor_range {
                    diverged = true;
                    break 'run;
                }
            }
        }
        if !driver.is_running(plant) {
            break;
        }
    }
    if !diverged && (trace.len() as u64) < ticks {
        return Err(RunError::Driver(format!(
            "the run stalled after {} of {ticks} ticks",
            trace.len()
        )));
    }
    let metrics = measure(&trace, spec.metrics_from_s, diverged);
    Ok(RunResult { metrics, trace })
}

/// The metrics of a trace.
pub fn measure(trace: &[TraceRow], from_s: f64, diverged: bool) -> Metrics {
    let mut max_e: f64 = 0.0;
    let mut sum_e2 = 0.0;
    let mut max_l: f64 = 0.0;
    let mut sum_l2 = 0.0;
    let mut n = 0usize;
    let mut peak_m: f64 = 0.0;
    let mut sum_m2 = 0.0;
    let mut max_i: f64 = 0.0;
    let mut sum_i2 = 0.0;
    for row in trace {
        peak_m = peak_m.max(row.tau_m_nm.abs());
        sum_m2 += row.tau_m_nm * row.tau_m_nm;
        if row.time_s >= from_s {
            n += 1;
            max_e = max_e.max(row.error_nm.abs());
            sum_e2 += row.error_nm * row.error_nm;
            let le = row.disturbance_hat_nm - row.tau_lg_nm;
            max_l = max_l.max(le.abs());
            sum_l2 += le * le;
            let ie = row.tau_l_nm - row.tau_l_d_nm;
            max_i = max_i.max(ie.abs());
            sum_i2 += ie * ie;
        }
    }
    let rms = |s: f64, n: usize| {
        if n > 0 {
            (s / n as f64).sqrt()
        } else {
            f64::NAN
        }
    };
    Metrics {
        max_abs_error_nm: if n > 0 { max_e } else { f64::NAN },
        rms_error_nm: rms(sum_e2, n),
        peak_motor_torque_nm: peak_m,
        rms_motor_torque_nm: rms(sum_m2, trace.len()),
        max_abs_tau_l_estimate_error_nm: if n > 0 { max_l } else { f64::NAN },
        rms_tau_l_estimate_error_nm: rms(sum_l2, n),
        max_abs_interaction_error_nm: if n > 0 { max_i } else { f64::NAN },
        rms_interaction_error_nm: rms(sum_i2, n),
        diverged,
        ticks: trace.len() as u64,
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use protocol::node::Recorded;

    fn command(seq: u64, tau_m_nm: f64) -> Vec<u8> {
        protocol::encode(&MotorCommand {
            joint: JointId::new(1).unwrap(),
            seq,
            timestamp_ns: seq,
            tau_m_nm,
            sensor_seq: seq,
            sensor_tick: seq,
            sensor_timestamp_ns: seq,
        })
        .unwrap()
    }

    /// Each command leaves with the torque of the one `delay` before it (zero at first),
    /// its own sequence numbers kept; other publications pass untouched.
    #[test]
    fn the_delay_line_applies_each_torque_that_many_commands_later() {
        let mut recorded = Recorded::default();
        let mut in_flight = VecDeque::from(vec![0.0; 2]);
        let mut error = None;
        let mut out = DelayedOutbox {
            out: &mut recorded,
            in_flight: Some(&mut in_flight),
            error: &mut error,
        };
        for (seq, tau) in [(1, 1.5), (2, -2.0), (3, 4.25), (4, 8.0)] {
            out.publish(COMMAND, &command(seq, tau));
        }
        out.publish(PublicationId(7), b"status");
        assert!(error.is_none(), "{error:?}");
        let sent: Vec<(u64, f64)> = recorded.published[..4]
            .iter()
            .map(|(id, bytes)| {
                assert_eq!(*id, COMMAND);
                let c: MotorCommand = protocol::decode(bytes).unwrap();
                (c.seq, c.tau_m_nm)
            })
            .collect();
        assert_eq!(sent, [(1, 0.0), (2, 0.0), (3, 1.5), (4, -2.0)]);
        assert_eq!(
            recorded.published[4],
            (PublicationId(7), b"status".to_vec())
        );
    }

    /// With exact states every step's law sees the plant's true `tau_s` of its own tick
    /// (the truth comes after the sample and the sample waits for it): the estimate the
    /// agent reports is the true torque, bit for bit, on every row.
    #[test]
    fn exact_states_are_the_plants_truth_of_the_same_tick() {
        let config = SystemConfig::embedded().unwrap();
        let mut spec = RunSpec::new("fig7", Law::Jtf1);
        spec.states = States::Exact;
        spec.duration_s = Some(1.0);
        let exact = run(&spec, &config).unwrap();
        assert_eq!(exact.trace.len(), 1000);
        for row in &exact.trace {
            assert_eq!(
                row.tau_s_hat_nm.to_bits(),
                row.tau_s_nm.to_bits(),
                "t = {} s",
                row.time_s
            );
        }
        spec.states = States::Estimated;
        let estimated = run(&spec, &config).unwrap();
        assert!(estimated.trace.iter().any(|r| r.tau_s_hat_nm != r.tau_s_nm));
    }

    /// A design the agent would refuse is refused by name, not run.
    #[test]
    fn an_unstable_design_is_refused_as_the_agent_refuses_it() {
        let config = SystemConfig::embedded().unwrap();
        let mut spec = RunSpec::new("fig8", Law::Jtf1);
        spec.design = DesignKind::Continuous;
        spec.period_s = 5e-3;
        let err = run(&spec, &config).unwrap_err().to_string();
        assert!(err.contains("design rejected for J1"), "{err}");
    }
}
