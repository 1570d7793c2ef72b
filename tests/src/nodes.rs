//! The supervised arm wired in memory as the processes are wired over Zenoh: the plant's
//! node, the four agents' nodes and the supervisor's node, in lockstep or in real time on
//! the simulated clock, with scripted link faults and operator requests, on the
//! in-memory driver. Tests build on it instead of starting processes (the one-joint rig
//! of the studies is [`crate::study`]).

use joint_agent::node::{AgentNode, NodeConfig};
use joint_agent::shaping::Shaping;
use joint_agent::{
    AgentCore, AgentError, AgentMode, AgentParams, Filter, Law, SetpointGain, SetpointSource,
};
use protocol::node::Traffic;
use protocol::status::plant::PlantStatus;
use protocol::status::supervisor::OperatorReply;
use protocol::{
    ConfigError, JointId, JointIdError, Keys, OperatorAction, OperatorRequest, Pacing, SystemConfig,
};
use sim_plant::node::{PlantNode, PlantSettings};
use sim_plant::{PlantError, Scenario, ScenarioOptions, TraceRow};
use supervisor::node::{NodeSettings as SupervisorNodeSettings, SupervisorNode};
use thiserror::Error;

use crate::in_memory::{InMemoryDriver, LinkBehaviour, LinkFault, NodeIndex};

/// The period of every node here, s.
pub const PERIOD_S: f64 = 1e-3;

/// Why a system could not be built or did not run to its end.
#[derive(Debug, Error)]
pub enum NodesError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Plant(#[from] PlantError),
    #[error(transparent)]
    Agent(#[from] AgentError),
    #[error(transparent)]
    Joint(#[from] JointIdError),
    #[error("the supervisor: {0}")]
    Supervisor(String),
    #[error("{0}")]
    Setup(String),
    #[error("the run stalled at plant tick {tick}: no event left before its end")]
    Stalled { tick: u64 },
    #[error("the run did not end within {events} events")]
    Runaway { events: u64 },
}

fn node_config(keys: &Keys, samples: u64) -> NodeConfig {
    NodeConfig {
        keys: keys.clone(),
        state_every: 4,
        status_interval_ns: 100_000_000,
        duration_ns: None,
        max_samples: Some(samples),
        shed_late_samples: false,
        recorder: None,
    }
}

/// How the plant is paced, and (lockstep) how often the supervisor gates it (0: never).
#[derive(Debug, Clone, Copy)]
struct PlantPacing {
    pacing: Pacing,
    supervisor_every: u64,
}

/// The plant's node of `scenario`.
fn plant_node(
    keys: &Keys,
    scenario: Scenario,
    seed: u64,
    duration_s: f64,
    pacing: PlantPacing,
    trace: bool,
) -> Result<PlantNode, NodesError> {
    let PlantPacing {
        pacing,
        supervisor_every,
    } = pacing;
    let joints = scenario
        .joints
        .iter()
        .map(|n| n.parse::<JointId>())
        .collect::<Result<Vec<_>, _>>()?;
    let (ticks_planned, limit) = sim_plant::planned_ticks(duration_s, PERIOD_S, None)?;
    Ok(PlantNode::new(PlantSettings {
        keys: keys.clone(),
        scenario,
        joints,
        pacing,
        period_s: PERIOD_S,
        ticks_planned,
        limit,
        lockstep_timeout_ms: 5000,
        drive_watchdog_ticks: sim_plant::DRIVE_WATCHDOG_TICKS,
        wait_for_agents_ms: 30_000,
        // In memory nothing starts up beside the first ticks.
        start_settle_ms: 0,
        supervisor_every,
        truth_every: 1,
        status_hz: 10.0,
        seed,
        handle_sensor_noise_nm: sim_plant::HANDLE_SENSOR_NOISE_NM,
        sequence_base: 0,
        wait_for_subscribers: false,
        trace,
    })?)
}

fn scenario(config: &SystemConfig, name: &str, seed: u64) -> Result<Scenario, NodesError> {
    Ok(Scenario::build(
        name,
        config,
        &ScenarioOptions {
            seed,
            ..ScenarioOptions::default()
        },
    )?)
}

/// How the supervised arm runs ([`Arm::with_options`]).
#[derive(Debug, Clone, PartialEq)]
pub struct ArmOptions {
    /// Lockstep (the plant gated every 4th tick by the supervisor, as `exo-lab launch`
    /// runs the processes in lockstep) or real time (each node on its period's deadlines
    /// with whatever has arrived, as the processes run by default, on the simulated
    /// clock).
    pub pacing: Pacing,
    /// Per actuated joint (command order: J1 .. J4 on the arm), the link inertia its
    /// regulator is designed for (`None`, or a joint not listed: the configuration's
    /// `design_jl_kg_m2`).
    pub design_jl_kg_m2: Vec<Option<f64>>,
    /// Per actuated joint, the friction compensation (`None`, or a joint not listed: the
    /// scenario's choice; only on the joints whose actuator has a friction model).
    pub friction_model: Vec<Option<bool>>,
    /// Per actuated joint, what its Kalman filter reads (`None`, or a joint not listed:
    /// the sensor alone, `joint-agent run`'s default).
    pub filter: Vec<Option<Filter>>,
    /// Every agent's set-point gain (`joint-agent run`'s default: the design's).
    pub setpoint_gain: SetpointGain,
    /// Every agent with a `gain_schedule` table in the configuration schedules its
    /// design over the supervisor's `M_ii(q)` (`joint-agent run --gain-schedule`).
    pub gain_schedule: bool,
    /// Keep every joint's row on every tick ([`Arm::record`]).
    pub record: bool,
}

impl ArmOptions {
    pub fn lockstep() -> Self {
        Self {
            pacing: Pacing::Lockstep,
            design_jl_kg_m2: Vec::new(),
            friction_model: Vec::new(),
            filter: Vec::new(),
            setpoint_gain: SetpointGain::Design,
            gain_schedule: false,
            record: false,
        }
    }

    pub fn real_time() -> Self {
        Self {
            pacing: Pacing::RealTime,
            ..Self::lockstep()
        }
    }
}

impl Default for ArmOptions {
    fn default() -> Self {
        Self::lockstep()
    }
}

/// In real time, how long an agent's command takes to reach the plant: a loopback's
/// order of magnitude. Anything above zero and below a period gives the same loop (the
/// command is applied from the step after the sample it answers); above zero, a delay of
/// whole periods added on top lands just after a step rather than on it, so which of the
/// two comes first does not hang on the order of events at one instant.
pub const REAL_TIME_COMMAND_LATENCY_NS: u64 = 100_000;

/// What a joint's links do over a range of plant ticks ([`Arm::fault_link`]): its sensor
/// link (the plant's samples to its agent) and its command link (the agent's commands to
/// the plant), as a relay in between would. Judged at the tick a message is sent; a link
/// stays in order, so when the delay is lifted the held messages come out together.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JointLinkFault {
    /// Actuated-joint index (command order: J1, J2, J3, J4 on the arm).
    pub joint: usize,
    pub from_tick: u64,
    /// Exclusive.
    pub until_tick: u64,
    /// Extra ticks a sample takes to reach the agent.
    pub sample_delay_ticks: u64,
    /// A further delay per sample, drawn uniformly from `[0, sample_jitter_ns]` (seeded):
    /// a loaded relay; the link stays in order, so late samples come out together.
    pub sample_jitter_ns: u64,
    /// Extra ticks a command takes to reach the plant.
    pub command_delay_ticks: u64,
    /// A further delay per command, drawn as [`JointLinkFault::sample_jitter_ns`].
    pub command_jitter_ns: u64,
    /// Of the samples sent in the range, only every n-th reaches the agent (the first,
    /// the `n + 1`-th, ...), the others are lost (0 or 1: none lost).
    pub sample_every_ticks: u64,
}

/// One joint at one tick, from the plant's trace and the agent's mode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmRow {
    pub tick: u64,
    /// The true `tau_s` (what an ideal sensor reads).
    pub tau_s_nm: f64,
    pub tau_g_nm: f64,
    pub tau_l_nm: f64,
    pub theta_l_rad: f64,
    pub theta_m_rad: f64,
    /// The motor torque commanded over the step from this tick (the newest command
    /// that had arrived), and the same after the drive's saturation.
    pub tau_m_cmd_nm: f64,
    pub tau_m_applied_nm: f64,
    /// The agent's mode when the plant stepped from this tick.
    pub mode: AgentMode,
    /// The interaction torque the exercise asked of the joint at the agent's last step
    /// (`tau_l^D`: zero where the arm is to be transparent, a wall's push at a wall).
    pub tau_l_d_nm: f64,
}

/// Every joint on every tick of a recorded run ([`ArmOptions::record`]).
#[derive(Debug, Clone, Default)]
pub struct ArmRecord {
    pub joints: Vec<String>,
    /// `rows[joint][tick]`.
    pub rows: Vec<Vec<ArmRow>>,
    /// The first tick a joint's true `|tau_s|` reached its sensor range, if any.
    pub out_of_range_tick: Vec<Option<u64>>,
    sensor_range_nm: Vec<f64>,
}

impl ArmRecord {
    /// Peak-to-peak of `tau_s` of `joint` over ticks `[from, to)` (clipped to the run).
    pub fn tau_s_p2p_nm(&self, joint: usize, from: u64, to: u64) -> f64 {
        let Some(rows) = self.rows.get(joint) else {
            return 0.0;
        };
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for r in rows.iter().filter(|r| r.tick >= from && r.tick < to) {
            lo = lo.min(r.tau_s_nm);
            hi = hi.max(r.tau_s_nm);
        }
        if hi >= lo { hi - lo } else { 0.0 }
    }

    fn push(&mut self, row: &TraceRow, joint: usize, mode: AgentMode, tau_l_d_nm: f64) {
        let (Some(rows), Some(first), Some(&range)) = (
            self.rows.get_mut(joint),
            self.out_of_range_tick.get_mut(joint),
            self.sensor_range_nm.get(joint),
        ) else {
            return;
        };
        rows.push(ArmRow {
            tick: row.tick,
            tau_s_nm: row.tau_s_true_nm,
            tau_g_nm: row.tau_g_nm,
            tau_l_nm: row.tau_l_nm,
            theta_l_rad: row.theta_l_rad,
            theta_m_rad: row.theta_m_rad,
            tau_m_cmd_nm: row.tau_m_cmd_nm,
            tau_m_applied_nm: row.tau_m_applied_nm,
            mode,
            tau_l_d_nm,
        });
        if first.is_none() && row.tau_s_true_nm.abs() >= range {
            *first = Some(row.tick);
        }
    }
}

/// `config` with every joint on its actuator's tuning (no joint's own `tuning` table):
/// the designs the earlier findings were made on, before J3 and J4 took their own tuning
/// for the clamped link (docs/findings.md, "The light joints against a clamp").
pub fn on_actuator_tuning(config: &SystemConfig) -> SystemConfig {
    let mut config = config.clone();
    for joint in config.joints.values_mut() {
        joint.tuning = None;
    }
    config
}

/// The supervised arm: the plant's node (a scenario of the arm), the agents' nodes and
/// the supervisor's node, wired as `exo-lab launch` wires the processes: in lockstep (the
/// plant gated every 4th tick by the supervisor) or in real time on the simulated clock.
/// A joint's links can be delayed or made lossy tick by tick ([`Arm::fault_link`],
/// [`Arm::delay_commands`]) and the operator's requests sent at any tick
/// ([`Arm::operator`]).
pub struct Arm {
    pub driver: InMemoryDriver,
    pub plant: NodeIndex,
    pub agents: Vec<NodeIndex>,
    pub supervisor: NodeIndex,
    keys: Keys,
    joints: Vec<JointId>,
    pacing: Pacing,
    record: Option<ArmRecord>,
    operator_seq: u64,
}

impl std::fmt::Debug for Arm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Arm")
            .field("driver", &self.driver)
            .field("pacing", &self.pacing)
            .finish_non_exhaustive()
    }
}

/// Whole ticks as nanoseconds of the simulated clock (the plant's tick 0 is at 0: the
/// driver announces every token at its start, so the plant starts at once).
fn ticks_ns(ticks: u64) -> u64 {
    ticks.saturating_mul((PERIOD_S * 1e9).round() as u64)
}

impl Arm {
    /// `name` (arm-hold, arm-sweep, arm-wall) for `duration_s`, seed `seed`, in lockstep, the agents
    /// with the friction model where their actuator has one (as `exo-lab launch` starts
    /// them).
    pub fn new(
        config: &SystemConfig,
        name: &str,
        seed: u64,
        duration_s: f64,
    ) -> Result<Arm, NodesError> {
        Self::with_options(config, name, seed, duration_s, &ArmOptions::lockstep())
    }

    /// As [`Arm::new`], with `options`. The agents take `joint-agent run`'s defaults
    /// (sensor and setpoint timeouts of 20 periods); in real time they step on arrival
    /// and shed late samples (`--step-on receive-thread`, the default in real time), and
    /// every command reaches the plant after [`REAL_TIME_COMMAND_LATENCY_NS`].
    pub fn with_options(
        config: &SystemConfig,
        name: &str,
        seed: u64,
        duration_s: f64,
        options: &ArmOptions,
    ) -> Result<Arm, NodesError> {
        let keys =
            Keys::new(protocol::DEFAULT_PREFIX).map_err(|e| NodesError::Setup(e.to_string()))?;
        let scenario = scenario(config, name, seed)?;
        let joints = scenario
            .joints
            .iter()
            .map(|n| n.parse::<JointId>())
            .collect::<Result<Vec<_>, _>>()?;
        let record = options
            .record
            .then(|| {
                let sensor_range_nm = scenario
                    .joints
                    .iter()
                    .map(|n| config.joint_actuator(n).map(|a| a.sensor_range_nm))
                    .collect::<Result<Vec<_>, _>>()?;
                Ok::<_, NodesError>(ArmRecord {
                    joints: scenario.joints.clone(),
                    rows: vec![Vec::new(); joints.len()],
                    out_of_range_tick: vec![None; joints.len()],
                    sensor_range_nm,
                })
            })
            .transpose()?;
        let ticks = (duration_s / PERIOD_S).round() as u64;
        let pacing = options.pacing;
        let friction_model = scenario.controller.friction_model;
        let gate_every = match pacing {
            Pacing::Lockstep => 4,
            Pacing::RealTime => 0,
        };
        let plant = plant_node(
            &keys,
            scenario,
            seed,
            duration_s,
            PlantPacing {
                pacing,
                supervisor_every: gate_every,
            },
            options.record,
        )?;
        let mut driver = InMemoryDriver::new(seed);
        let plant = driver.add("sim-plant", Box::new(plant));
        let mut agents = Vec::with_capacity(joints.len());
        for (i, &joint) in joints.iter().enumerate() {
            let name = joint.to_string();
            let mut actuator = config.joint_design_actuator(&name)?;
            if let Some(Some(jl)) = options.design_jl_kg_m2.get(i) {
                actuator.jl_kg_m2 = *jl;
            }
            let friction = options
                .friction_model
                .get(i)
                .copied()
                .flatten()
                .unwrap_or(friction_model);
            let configured = config.joints.get(&name);
            let law = match configured.and_then(|j| j.law.as_deref()) {
                Some(law) => joint_agent::design::parse_law(law).map_err(NodesError::Setup)?,
                None => Law::Jtf1,
            };
            let params = AgentParams {
                law,
                shaping: configured
                    .and_then(|j| j.shaping)
                    .unwrap_or(Shaping::Simple),
                friction_model: friction && actuator.friction.is_some(),
                period_s: PERIOD_S,
                timing: pacing,
                setpoint: SetpointSource::Supervisor,
                // `joint-agent run`'s defaults.
                sensor_timeout_periods: 20,
                setpoint_timeout_periods: 20,
                lockstep_timeout_ms: 5000,
                filter: options.filter.get(i).copied().flatten().unwrap_or_default(),
                setpoint_gain: options.setpoint_gain,
                gain_schedule: configured
                    .and_then(|j| j.gain_schedule)
                    .filter(|_| options.gain_schedule),
                ..AgentParams::new(joint)
            };
            let node_config = match pacing {
                Pacing::Lockstep => node_config(&keys, ticks),
                // As `exo-lab launch` starts them in real time: `--duration` 2 s past
                // the plant's, stepped on arrival with late samples shed.
                Pacing::RealTime => NodeConfig {
                    duration_ns: Some(ticks_ns(ticks) + 2_000_000_000),
                    max_samples: None,
                    shed_late_samples: true,
                    ..node_config(&keys, ticks)
                },
            };
            let node = AgentNode::new(AgentCore::new(&actuator, params)?, node_config);
            let agent = driver.add(&format!("joint-agent {name}"), Box::new(node));
            if pacing == Pacing::RealTime {
                driver.set_link(
                    Some(agent),
                    Some(plant),
                    Traffic::Control,
                    LinkBehaviour {
                        latency_ns: REAL_TIME_COMMAND_LATENCY_NS,
                        loss: 0.0,
                    },
                );
            }
            agents.push(agent);
        }
        let sup = config
            .supervisor
            .clone()
            .ok_or_else(|| NodesError::Setup("the configuration has no [supervisor]".into()))?;
        let envelopes = joints
            .iter()
            .map(|j| {
                config
                    .joints
                    .get(&j.to_string())
                    .and_then(|c| c.envelope)
                    .ok_or_else(|| NodesError::Setup(format!("{j} has no envelope")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let model = supervisor::ExoModel::load_side(
            None,
            config.exoskeleton.side,
            &joints,
            &sup.passive_joint_angles_rad,
        )
        .map_err(|e| NodesError::Supervisor(e.to_string()))?;
        let core = supervisor::SupervisorCore::new(
            model,
            supervisor::Settings {
                config: sup,
                envelopes,
                pacing,
                plant_period_s: PERIOD_S,
                lockstep_timeout_ns: 5_000_000_000,
                initial_exercise: protocol::ExerciseSpec::Transparent,
                force_point: protocol::ContactPoint::Handle,
            },
        )
        .map_err(|e| NodesError::Supervisor(e.to_string()))?;
        // Lockstep: to the plant's last gated tick (`--until-tick`); real time: for as
        // long as the run goes.
        let until_tick = (pacing == Pacing::Lockstep).then(|| (ticks.saturating_sub(1) / 4) * 4);
        let supervisor = driver.add(
            "supervisor",
            Box::new(SupervisorNode::new(
                core,
                SupervisorNodeSettings {
                    keys: keys.clone(),
                    start_ns: 0,
                    status_interval_ns: 100_000_000,
                    until_tick,
                },
            )),
        );
        Ok(Arm {
            driver,
            plant,
            agents,
            supervisor,
            keys,
            joints,
            pacing,
            record,
            operator_seq: 0,
        })
    }

    fn agent_index(&self, joint: usize) -> Result<(JointId, NodeIndex), NodesError> {
        match (self.joints.get(joint), self.agents.get(joint)) {
            (Some(&id), Some(&agent)) => Ok((id, agent)),
            _ => Err(NodesError::Setup(format!(
                "joint index {joint}: the arm has {} actuated joints",
                self.joints.len()
            ))),
        }
    }

    /// Real time: a loop delay of `periods` on `joint` (actuated-joint index) for the
    /// whole run: each of its commands is applied `periods` steps after the one it would
    /// have been (its command link's latency; set it before the run).
    pub fn delay_commands(&mut self, joint: usize, periods: u64) -> Result<(), NodesError> {
        if self.pacing != Pacing::RealTime {
            return Err(NodesError::Setup(
                "a loop delay needs the arm in real time (lockstep waits for every command)".into(),
            ));
        }
        let (_, agent) = self.agent_index(joint)?;
        self.driver.set_link(
            Some(agent),
            Some(self.plant),
            Traffic::Control,
            LinkBehaviour {
                latency_ns: REAL_TIME_COMMAND_LATENCY_NS + ticks_ns(periods),
                loss: 0.0,
            },
        );
        Ok(())
    }

    /// Scripts `fault` on its joint's sensor and command links (real time: in lockstep
    /// the plant would only wait for what the links hold back). Several faults add up.
    pub fn fault_link(&mut self, fault: &JointLinkFault) -> Result<(), NodesError> {
        if self.pacing != Pacing::RealTime {
            return Err(NodesError::Setup(
                "link faults need the arm in real time (lockstep waits for every command)".into(),
            ));
        }
        let (joint, agent) = self.agent_index(fault.joint)?;
        let window = |extra_latency_ns, jitter_ns, deliver_every| LinkFault {
            from_ns: ticks_ns(fault.from_tick),
            until_ns: ticks_ns(fault.until_tick),
            extra_latency_ns,
            jitter_ns,
            deliver_every,
        };
        if fault.sample_delay_ticks > 0
            || fault.sample_jitter_ns > 0
            || fault.sample_every_ticks > 1
        {
            self.driver.fault_link(
                self.plant,
                agent,
                &self.keys.sensor(joint),
                window(
                    ticks_ns(fault.sample_delay_ticks),
                    fault.sample_jitter_ns,
                    fault.sample_every_ticks,
                ),
            );
        }
        if fault.command_delay_ticks > 0 || fault.command_jitter_ns > 0 {
            self.driver.fault_link(
                agent,
                self.plant,
                &self.keys.command(joint),
                window(
                    ticks_ns(fault.command_delay_ticks),
                    fault.command_jitter_ns,
                    0,
                ),
            );
        }
        Ok(())
    }

    /// Sends the operator's `action` to the supervisor now (as `supervisor operator`
    /// does, on its queryable) and returns its reply.
    pub fn operator(&mut self, action: OperatorAction) -> Result<OperatorReply, NodesError> {
        self.operator_seq += 1;
        let request = protocol::encode(&OperatorRequest {
            seq: self.operator_seq,
            timestamp_ns: self.driver.now_ns(),
            action,
        })
        .map_err(|e| NodesError::Setup(format!("encoding the operator request: {e}")))?;
        let key = self.keys.supervisor_operator();
        let replies = self.driver.query(self.supervisor, &key, &request);
        let reply = replies
            .first()
            .ok_or_else(|| NodesError::Supervisor(format!("no reply on {key}")))?;
        serde_json::from_slice(reply)
            .map_err(|e| NodesError::Supervisor(format!("its operator reply: {e}")))
    }

    /// Runs until the plant has taken `ticks` steps or finished.
    pub fn run_to_tick(&mut self, ticks: u64) -> Result<(), NodesError> {
        let mut events = 0u64;
        loop {
            let tick = self.plant_status().map_or(0, |s| s.tick);
            if tick >= ticks || !self.driver.is_running(self.plant) {
                return Ok(());
            }
            let Some(handled) = self.driver.step(u64::MAX) else {
                return Err(NodesError::Stalled { tick });
            };
            if handled == self.plant && self.record.is_some() {
                self.take_rows();
            }
            events += 1;
            if events > 10_000 * ticks.max(1) {
                return Err(NodesError::Runaway { events });
            }
        }
    }

    /// The trace rows of the step the plant just took, with each agent's mode and desired
    /// interaction torque.
    fn take_rows(&mut self) {
        let rows: Vec<TraceRow> = match self
            .driver
            .node_mut::<PlantNode>(self.plant)
            .and_then(PlantNode::take_trace_rows)
        {
            Some(rows) => rows.collect(),
            None => return,
        };
        let agents: Vec<(AgentMode, f64)> = (0..self.agents.len())
            .map(|i| {
                self.agent(i).map_or((AgentMode::Idle, 0.0), |a| {
                    (a.core().mode(), a.core().tau_l_d_nm())
                })
            })
            .collect();
        if let Some(record) = &mut self.record {
            for (i, row) in rows.iter().enumerate() {
                let (mode, tau_l_d_nm) = agents.get(i).copied().unwrap_or((AgentMode::Idle, 0.0));
                record.push(row, i, mode, tau_l_d_nm);
            }
        }
    }

    /// What was recorded so far (with [`ArmOptions::record`]).
    pub fn record(&self) -> Option<&ArmRecord> {
        self.record.as_ref()
    }

    pub fn plant_status(&self) -> Option<PlantStatus> {
        let now = self.driver.now_ns();
        self.driver
            .node::<PlantNode>(self.plant)
            .map(|p| p.status(now))
    }

    pub fn agent(&self, i: usize) -> Option<&AgentNode> {
        self.driver.node::<AgentNode>(*self.agents.get(i)?)
    }

    pub fn supervisor(&self) -> Option<&SupervisorNode> {
        self.driver.node::<SupervisorNode>(self.supervisor)
    }
}
