//! The real nodes on the in-memory driver: the plant's node and a joint agent's node
//! wired as the processes are (the same keys, the same declarations), on one simulated
//! clock, in lockstep. Their trajectory equals the in-process runner's (and so the
//! distributed one's, `distributed.rs`) bit for bit, for the paper's scenarios and its
//! three setpoint laws, with no process and no network.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use joint_agent::node::{AgentNode, NodeConfig};
use joint_agent::setpoint::SetpointProfile;
use joint_agent::shaping::Shaping;
use joint_agent::{AgentCore, AgentParams, Law, SetpointSource};
use protocol::{JointId, Keys, Pacing, SystemConfig};
use rehabexos_tests::in_memory::InMemoryDriver;
use rehabexos_tests::inprocess::{RunSpec, run};
use sim_plant::node::{PlantNode, PlantSettings};
use sim_plant::status::StopReason;
use sim_plant::{Scenario, ScenarioOptions, TraceRow};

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
