//! The real nodes on the in-memory driver: the plant's node and a joint agent's node
//! wired as the processes are (the same keys, the same declarations), on one simulated
//! clock, in lockstep. Their trajectory equals the in-process runner's (and so the
//! distributed one's, `distributed.rs`) bit for bit, for the paper's scenarios and its
//! three setpoint laws, with no process and no network.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use joint_agent::node::{AgentNode, NodeConfig};
use joint_agent::setpoint::SetpointProfile;
use joint_agent::shaping::Shaping;
use joint_agent::{AgentCore, AgentMode, AgentParams, Law, SetpointSource};
use protocol::status::supervisor::SupervisorMode;
use protocol::{JointId, Keys, Pacing, SystemConfig};
use rehabexos_tests::in_memory::{InMemoryDriver, NodeIndex};
use rehabexos_tests::inprocess::{RunSpec, run};
use sim_plant::node::{PlantNode, PlantSettings};
use sim_plant::status::StopReason;
use sim_plant::{Scenario, ScenarioOptions, TraceRow};
use supervisor::node::{NodeSettings as SupervisorNodeSettings, SupervisorNode};

const PERIOD_S: f64 = 1e-3;

fn agent(
    config: &SystemConfig,
    keys: &Keys,
    friction_model: bool,
    shaping: Shaping,
    samples: u64,
) -> AgentNode {
    let joint = JointId::new(1).unwrap();
    let mut actuator = config.joint_design_actuator("J1").unwrap();
    // The rig's link, as the in-process run believes (distributed.rs passes --jl).
    actuator.jl_kg_m2 = config.actuator("ag1").unwrap().jl_kg_m2;
    let params = AgentParams {
        law: Law::Jtf1,
        friction_model,
        period_s: PERIOD_S,
        timing: Pacing::Lockstep,
        setpoint: SetpointSource::Local("paper".parse::<SetpointProfile>().unwrap()),
        shaping,
        ..AgentParams::new(joint)
    };
    let core = AgentCore::new(&actuator, params).unwrap();
    AgentNode::new(
        core,
        NodeConfig {
            keys: keys.clone(),
            state_every: 4,
            status_interval_ns: 100_000_000,
            duration_ns: None,
            // As distributed.rs's agent: --max-samples, the run's ticks.
            max_samples: Some(samples),
            shed_late_samples: false,
            recorder: None,
        },
    )
}

fn plant(
    config: &SystemConfig,
    keys: &Keys,
    scenario: &str,
    seed: u64,
    duration_s: f64,
) -> PlantNode {
    let scenario = Scenario::build(
        scenario,
        config,
        &ScenarioOptions {
            seed,
            ..ScenarioOptions::default()
        },
    )
    .unwrap();
    let joints = scenario
        .joints
        .iter()
        .map(|n| n.parse::<JointId>().unwrap())
        .collect();
    let (ticks_planned, limit) = sim_plant::planned_ticks(duration_s, PERIOD_S, None).unwrap();
    assert_eq!(limit, StopReason::Duration);
    PlantNode::new(PlantSettings {
        keys: keys.clone(),
        scenario,
        joints,
        pacing: Pacing::Lockstep,
        period_s: PERIOD_S,
        ticks_planned,
        limit,
        lockstep_timeout_ms: 5000,
        wait_for_agents_ms: 5000,
        supervisor_every: 0,
        truth_every: 1,
        status_hz: 10.0,
        seed,
        handle_sensor_noise_nm: sim_plant::HANDLE_SENSOR_NOISE_NM,
        sequence_base: 0,
        wait_for_subscribers: false,
        trace: true,
    })
    .unwrap()
}

/// Runs the scenario's plant and J1's agent on the in-memory driver; the plant's trace.
fn in_memory(
    scenario: &str,
    friction_model: bool,
    seed: u64,
    shaping: Shaping,
    duration_s: f64,
) -> Vec<TraceRow> {
    let config = SystemConfig::embedded().unwrap();
    let keys = Keys::new("rehabexos").unwrap();
    let mut driver = InMemoryDriver::new(seed);
    let plant_index = driver.add(
        "sim-plant",
        Box::new(plant(&config, &keys, scenario, seed, duration_s)),
    );
    let agent_index = driver.add(
        "joint-agent J1",
        Box::new(agent(
            &config,
            &keys,
            friction_model,
            shaping,
            (duration_s / PERIOD_S).round() as u64,
        )),
    );
    let mut rows = Vec::new();
    // One event at a time, so each step's trace rows are read before the next step.
    let mut events = 0u64;
    while let Some(handled) = driver.step(u64::MAX) {
        events += 1;
        assert!(events < 1_000_000, "the run should end by itself");
        if handled == plant_index
            && let Some(new) = driver
                .node_mut::<PlantNode>(plant_index)
                .unwrap()
                .take_trace_rows()
        {
            rows.extend(new);
        }
        if !driver.is_running(plant_index) {
            break;
        }
    }
    assert!(
        !driver.is_running(plant_index),
        "the plant finished its run"
    );
    let status = driver
        .node::<PlantNode>(plant_index)
        .unwrap()
        .status(driver.now_ns());
    assert_eq!(status.joints[0].counters.misses, 0, "{status:?}");
    let agent = driver.node::<AgentNode>(agent_index).unwrap();
    assert_eq!(agent.counters().decode_errors, Default::default());
    rows
}

/// The in-memory run against `exo-lab scenario`'s in-process runner, bit for bit.
fn equals_in_process(scenario: &str, friction_model: bool, seed: u64, shaping: Shaping) {
    let duration_s = 3.0;
    let rows = in_memory(scenario, friction_model, seed, shaping, duration_s);
    let mut spec = RunSpec::new(scenario, Law::Jtf1);
    spec.seed = seed;
    spec.duration_s = Some(duration_s);
    spec.friction_model = Some(friction_model);
    spec.shaping = shaping;
    let local = run(&spec, &SystemConfig::embedded().unwrap()).unwrap();
    assert_eq!(rows.len(), local.trace.len());
    for (i, (r, l)) in rows.iter().zip(&local.trace).enumerate() {
        assert_eq!(r.tick, i as u64);
        assert_eq!(
            r.tau_s_true_nm.to_bits(),
            l.tau_s_nm.to_bits(),
            "tick {i}: tau_s {} (in memory) vs {} (in process)",
            r.tau_s_true_nm,
            l.tau_s_nm
        );
        assert_eq!(
            r.tau_m_cmd_nm.to_bits(),
            l.tau_m_nm.to_bits(),
            "tick {i}: tau_m"
        );
    }
}

#[test]
fn fig7_on_the_in_memory_driver_equals_in_process() {
    equals_in_process("fig7", false, 1, Shaping::Simple);
}

#[test]
fn fig8_on_the_in_memory_driver_equals_in_process() {
    equals_in_process("fig8", true, 5, Shaping::Simple);
}

#[test]
fn fig8_interaction_loop_on_the_in_memory_driver_equals_in_process() {
    equals_in_process("fig8", true, 5, Shaping::InteractionLoop { k_tau_l: 3.0 });
}

#[test]
fn fig8_acceleration_law_on_the_in_memory_driver_equals_in_process() {
    equals_in_process("fig8", true, 5, Shaping::Acceleration { jl_kg_m2: 0.07 });
}

/// The supervised arm: the plant's node (arm-hold, lockstep, gated every 4th tick by the
/// supervisor), the four agents' nodes and the supervisor's node, wired as the processes
/// are by `exo-lab launch` in lockstep.
struct Arm {
    driver: InMemoryDriver,
    plant: NodeIndex,
    agents: Vec<NodeIndex>,
    supervisor: NodeIndex,
}

fn arm(duration_s: f64) -> Arm {
    let config = SystemConfig::embedded().unwrap();
    let keys = Keys::new("rehabexos").unwrap();
    let seed = 1;
    let scenario = Scenario::build(
        "arm-hold",
        &config,
        &ScenarioOptions {
            seed,
            ..ScenarioOptions::default()
        },
    )
    .unwrap();
    let joints: Vec<JointId> = scenario.joints.iter().map(|n| n.parse().unwrap()).collect();
    let ticks = (duration_s / PERIOD_S).round() as u64;
    let (ticks_planned, limit) = sim_plant::planned_ticks(duration_s, PERIOD_S, None).unwrap();
    let friction_model = scenario.controller.friction_model;
    let plant = PlantNode::new(PlantSettings {
        keys: keys.clone(),
        scenario,
        joints: joints.clone(),
        pacing: Pacing::Lockstep,
        period_s: PERIOD_S,
        ticks_planned,
        limit,
        lockstep_timeout_ms: 5000,
        wait_for_agents_ms: 30_000,
        supervisor_every: 4,
        truth_every: 1,
        status_hz: 10.0,
        seed,
        handle_sensor_noise_nm: sim_plant::HANDLE_SENSOR_NOISE_NM,
        sequence_base: 0,
        wait_for_subscribers: false,
        trace: false,
    })
    .unwrap();
    let mut driver = InMemoryDriver::new(seed);
    let plant = driver.add("sim-plant", Box::new(plant));
    let mut agents = Vec::new();
    for &joint in &joints {
        let name = joint.to_string();
        let actuator = config.joint_design_actuator(&name).unwrap();
        let configured = config.joints.get(&name);
        let params = AgentParams {
            law: configured
                .and_then(|j| j.law.as_deref())
                .map_or(Law::Jtf1, |l| joint_agent::design::parse_law(l).unwrap()),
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
            AgentCore::new(&actuator, params).unwrap(),
            NodeConfig {
                keys: keys.clone(),
                state_every: 4,
                status_interval_ns: 100_000_000,
                duration_ns: None,
                max_samples: Some(ticks),
                shed_late_samples: false,
                recorder: None,
            },
        );
        agents.push(driver.add(&format!("joint-agent {name}"), Box::new(node)));
    }
    let (model, envelopes) = {
        let sup = config.supervisor.as_ref().unwrap();
        let envelopes: Vec<_> = joints
            .iter()
            .map(|j| config.joints[&j.to_string()].envelope.unwrap())
            .collect();
        let model = supervisor::ExoModel::load_side(
            None,
            config.exoskeleton.side,
            &joints,
            &sup.passive_joint_angles_rad,
        )
        .unwrap();
        (model, envelopes)
    };
    let core = supervisor::SupervisorCore::new(
        model,
        supervisor::Settings {
            config: config.supervisor.clone().unwrap(),
            envelopes,
            pacing: Pacing::Lockstep,
            plant_period_s: PERIOD_S,
            lockstep_timeout_ns: 5_000_000_000,
            initial_exercise: protocol::ExerciseSpec::Transparent,
            force_point: protocol::ContactPoint::Handle,
        },
    )
    .unwrap();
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
    Arm {
        driver,
        plant,
        agents,
        supervisor,
    }
}

impl Arm {
    /// Runs until the plant has taken `ticks` steps (or finished).
    fn run_to_tick(&mut self, ticks: u64) {
        let mut events = 0u64;
        while self.plant_status().tick < ticks && self.driver.is_running(self.plant) {
            assert!(
                self.driver.step(u64::MAX).is_some(),
                "the system stalled at tick {}",
                self.plant_status().tick
            );
            events += 1;
            assert!(events < 10_000_000, "the run should end by itself");
        }
    }

    fn plant_status(&self) -> protocol::status::plant::PlantStatus {
        let now = self.driver.now_ns();
        self.driver
            .node::<PlantNode>(self.plant)
            .unwrap()
            .status(now)
    }

    fn agent(&self, i: usize) -> &AgentNode {
        self.driver.node::<AgentNode>(self.agents[i]).unwrap()
    }

    fn supervisor(&self) -> &SupervisorNode {
        self.driver.node::<SupervisorNode>(self.supervisor).unwrap()
    }
}

#[test]
fn the_supervised_arm_runs_in_lockstep_on_the_in_memory_driver() {
    let mut arm = arm(3.0);
    arm.run_to_tick(3000);
    let plant = arm.plant_status();
    assert_eq!(plant.tick, 3000, "{plant:?}");
    for joint in &plant.joints {
        assert_eq!(joint.counters.misses, 0, "{joint:?}");
        assert!(joint.counters.commands >= 3000, "{joint:?}");
    }
    let gate = plant.supervisor.unwrap();
    assert_eq!(gate.counters.misses, 0, "{gate:?}");
    assert!(gate.counters.acknowledged >= 700, "{gate:?}");
    let status = arm.supervisor().status();
    assert_eq!(status.mode, SupervisorMode::Running, "{:?}", status.causes);
    assert!(status.detections.is_empty(), "{:?}", status.detections);
    for i in 0..arm.agents.len() {
        let agent = arm.agent(i);
        assert_eq!(agent.core().mode(), AgentMode::Running, "agent {i}");
        assert!(agent.core().faults_latched().is_empty(), "agent {i}");
    }
}

#[test]
fn an_e_stop_on_the_in_memory_arm_switches_every_joint_off_at_once() {
    let mut arm = arm(3.0);
    arm.run_to_tick(1500);
    let holding = arm
        .plant_status()
        .joints
        .iter()
        .filter(|j| j.tau_m_applied_nm.abs() > 0.5)
        .count();
    assert!(holding >= 2, "the arm's gravity is held before the e-stop");
    let request = protocol::encode(&protocol::OperatorRequest {
        seq: 1,
        timestamp_ns: 0,
        action: protocol::OperatorAction::EStop,
    })
    .unwrap();
    let key = Keys::new("rehabexos").unwrap().supervisor_operator();
    let replies = arm.driver.query(arm.supervisor, &key, &request);
    let reply: protocol::status::supervisor::OperatorReply =
        serde_json::from_slice(&replies[0]).unwrap();
    assert!(reply.ok, "{reply:?}");
    // The e-stop reaches every agent before the next tick's samples.
    arm.run_to_tick(1510);
    for i in 0..arm.agents.len() {
        let agent = arm.agent(i);
        assert_eq!(agent.core().mode(), AgentMode::TorqueOff, "agent {i}");
        assert!(
            agent
                .core()
                .faults_latched()
                .contains(protocol::Faults::E_STOP)
        );
    }
    let plant = arm.plant_status();
    for joint in &plant.joints {
        assert_eq!(joint.tau_m_applied_nm, 0.0, "{joint:?}");
    }
    assert_eq!(arm.supervisor().status().mode, SupervisorMode::EStop);
}
