//! The real nodes wired in memory, as the processes are wired over Zenoh: the rig (the
//! plant's node and J1's agent node with a local setpoint profile) and the supervised arm
//! (the plant's node, the four agents' nodes and the supervisor's node), in lockstep on
//! the in-memory driver. Tests and tools build on these instead of starting processes.

use joint_agent::node::{AgentNode, NodeConfig};
use joint_agent::setpoint::SetpointProfile;
use joint_agent::shaping::Shaping;
use joint_agent::{AgentCore, AgentError, AgentParams, Law, SetpointSource};
use protocol::status::plant::PlantStatus;
use protocol::{ConfigError, JointId, JointIdError, Keys, Pacing, SystemConfig};
use sim_plant::node::{PlantNode, PlantSettings};
use sim_plant::{PlantError, Scenario, ScenarioOptions, TraceRow};
use supervisor::node::{NodeSettings as SupervisorNodeSettings, SupervisorNode};
use thiserror::Error;

use crate::in_memory::{InMemoryDriver, NodeIndex};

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

/// J1's agent node on the rig, as `distributed.rs` starts the process: a local setpoint
/// profile, designed for the rig's link (`--jl`), lockstep, `samples` steps.
fn rig_agent(
    config: &SystemConfig,
    keys: &Keys,
    friction_model: bool,
    shaping: Shaping,
    samples: u64,
) -> Result<AgentNode, NodesError> {
    let joint = JointId::new(1)?;
    let mut actuator = config.joint_design_actuator("J1")?;
    actuator.jl_kg_m2 = config.actuator("ag1")?.jl_kg_m2;
    let profile = "paper"
        .parse::<SetpointProfile>()
        .map_err(NodesError::Setup)?;
    let params = AgentParams {
        law: Law::Jtf1,
        friction_model,
        period_s: PERIOD_S,
        timing: Pacing::Lockstep,
        setpoint: SetpointSource::Local(profile),
        shaping,
        ..AgentParams::new(joint)
    };
    Ok(AgentNode::new(
        AgentCore::new(&actuator, params)?,
        node_config(keys, samples),
    ))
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

/// The plant's node of `scenario` in lockstep (`supervisor_every`: 0, or the gate).
fn plant_node(
    keys: &Keys,
    scenario: Scenario,
    seed: u64,
    duration_s: f64,
    supervisor_every: u64,
    trace: bool,
) -> Result<PlantNode, NodesError> {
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
        pacing: Pacing::Lockstep,
        period_s: PERIOD_S,
        ticks_planned,
        limit,
        lockstep_timeout_ms: 5000,
        wait_for_agents_ms: 30_000,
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

/// A rig scenario (fig7, fig8, ...) with J1's agent, in lockstep on the in-memory
/// driver, for `duration_s`: the plant's trace, one row per tick.
pub fn rig_trace(
    config: &SystemConfig,
    name: &str,
    friction_model: bool,
    seed: u64,
    shaping: Shaping,
    duration_s: f64,
) -> Result<Vec<TraceRow>, NodesError> {
    let keys = Keys::new(protocol::DEFAULT_PREFIX).map_err(|e| NodesError::Setup(e.to_string()))?;
    let samples = (duration_s / PERIOD_S).round() as u64;
    let mut driver = InMemoryDriver::new(seed);
    let plant = plant_node(
        &keys,
        scenario(config, name, seed)?,
        seed,
        duration_s,
        0,
        true,
    )?;
    let plant = driver.add("sim-plant", Box::new(plant));
    let agent = rig_agent(config, &keys, friction_model, shaping, samples)?;
    driver.add("joint-agent J1", Box::new(agent));
    let mut rows = Vec::with_capacity(samples as usize);
    let mut events = 0u64;
    // One event at a time, so each step's trace rows are read before the next step.
    while let Some(handled) = driver.step(u64::MAX) {
        events += 1;
        if events > 1000 * samples.max(1) {
            return Err(NodesError::Runaway { events });
        }
        if handled == plant
            && let Some(new) = driver
                .node_mut::<PlantNode>(plant)
                .and_then(PlantNode::take_trace_rows)
        {
            rows.extend(new);
        }
        if !driver.is_running(plant) {
            return Ok(rows);
        }
    }
    Err(NodesError::Stalled {
        tick: rows.len() as u64,
    })
}

/// The supervised arm: the plant's node (a scenario of the arm, lockstep, gated every
/// 4th tick by the supervisor), the agents' nodes and the supervisor's node, wired as
/// `exo-lab launch` wires the processes in lockstep.
pub struct Arm {
    pub driver: InMemoryDriver,
    pub plant: NodeIndex,
    pub agents: Vec<NodeIndex>,
    pub supervisor: NodeIndex,
}

impl std::fmt::Debug for Arm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Arm")
            .field("driver", &self.driver)
            .finish_non_exhaustive()
    }
}

impl Arm {
    /// `name` (arm-hold, arm-wall) for `duration_s`, seed `seed`, the agents with the
    /// friction model where their actuator has one (as `exo-lab launch` starts them).
    pub fn new(
        config: &SystemConfig,
        name: &str,
        seed: u64,
        duration_s: f64,
    ) -> Result<Arm, NodesError> {
        let keys =
            Keys::new(protocol::DEFAULT_PREFIX).map_err(|e| NodesError::Setup(e.to_string()))?;
        let scenario = scenario(config, name, seed)?;
        let joints = scenario
            .joints
            .iter()
            .map(|n| n.parse::<JointId>())
            .collect::<Result<Vec<_>, _>>()?;
        let ticks = (duration_s / PERIOD_S).round() as u64;
        let friction_model = scenario.controller.friction_model;
        let plant = plant_node(&keys, scenario, seed, duration_s, 4, false)?;
        let mut driver = InMemoryDriver::new(seed);
        let plant = driver.add("sim-plant", Box::new(plant));
        let mut agents = Vec::with_capacity(joints.len());
        for &joint in &joints {
            let name = joint.to_string();
            let actuator = config.joint_design_actuator(&name)?;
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
                friction_model: friction_model && actuator.friction.is_some(),
                period_s: PERIOD_S,
                timing: Pacing::Lockstep,
                setpoint: SetpointSource::Supervisor,
                lockstep_timeout_ms: 5000,
                ..AgentParams::new(joint)
            };
            let node = AgentNode::new(
                AgentCore::new(&actuator, params)?,
                node_config(&keys, ticks),
            );
            agents.push(driver.add(&format!("joint-agent {name}"), Box::new(node)));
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
                pacing: Pacing::Lockstep,
                plant_period_s: PERIOD_S,
                lockstep_timeout_ns: 5_000_000_000,
                initial_exercise: protocol::ExerciseSpec::Transparent,
                force_point: protocol::ContactPoint::Handle,
            },
        )
        .map_err(|e| NodesError::Supervisor(e.to_string()))?;
        let last_tick = (ticks.saturating_sub(1) / 4) * 4;
        let supervisor = driver.add(
            "supervisor",
            Box::new(SupervisorNode::new(
                core,
                SupervisorNodeSettings {
                    keys,
                    start_ns: 0,
                    status_interval_ns: 100_000_000,
                    until_tick: Some(last_tick),
                },
            )),
        );
        Ok(Arm {
            driver,
            plant,
            agents,
            supervisor,
        })
    }

    /// Runs until the plant has taken `ticks` steps or finished.
    pub fn run_to_tick(&mut self, ticks: u64) -> Result<(), NodesError> {
        let mut events = 0u64;
        loop {
            let tick = self.plant_status().map_or(0, |s| s.tick);
            if tick >= ticks || !self.driver.is_running(self.plant) {
                return Ok(());
            }
            if self.driver.step(u64::MAX).is_none() {
                return Err(NodesError::Stalled { tick });
            }
            events += 1;
            if events > 10_000 * ticks.max(1) {
                return Err(NodesError::Runaway { events });
            }
        }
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
