//! The supervised arm's real nodes on the in-memory driver (`rehabexos_tests::nodes`):
//! the plant, four agents and the supervisor wired as the processes are (the same keys,
//! the same declarations), on one simulated clock. It runs and stops as the processes
//! do, in lockstep and in real time on the simulated clock, where a joint's links can be
//! delayed tick by tick (`lost_samples.rs` and `arm_oscillation.rs` build on that). The
//! one-joint rig on the same driver (`rehabexos_tests::study`) equals the processes over
//! Zenoh bit for bit: `distributed.rs`.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use joint_agent::AgentMode;
use protocol::status::supervisor::SupervisorMode;
use protocol::{Keys, SystemConfig};
use rehabexos_tests::nodes::{Arm, ArmOptions, JointLinkFault, PERIOD_S};

#[test]
fn the_supervised_arm_runs_in_lockstep_on_the_in_memory_driver() {
    let mut arm = Arm::new(&SystemConfig::embedded().unwrap(), "arm-hold", 1, 3.0).unwrap();
    arm.run_to_tick(3000).unwrap();
    let plant = arm.plant_status().unwrap();
    assert_eq!(plant.tick, 3000, "{plant:?}");
    for joint in &plant.joints {
        assert_eq!(joint.counters.misses, 0, "{joint:?}");
        assert!(joint.counters.commands >= 3000, "{joint:?}");
    }
    let gate = plant.supervisor.unwrap();
    assert_eq!(gate.counters.misses, 0, "{gate:?}");
    assert!(gate.counters.acknowledged >= 700, "{gate:?}");
    let status = arm.supervisor().unwrap().status();
    assert_eq!(status.mode, SupervisorMode::Running, "{:?}", status.causes);
    assert!(status.detections.is_empty(), "{:?}", status.detections);
    for i in 0..arm.agents.len() {
        let agent = arm.agent(i).unwrap();
        assert_eq!(agent.core().mode(), AgentMode::Running, "agent {i}");
        assert!(agent.core().faults_latched().is_empty(), "agent {i}");
    }
}

#[test]
fn an_e_stop_on_the_in_memory_arm_switches_every_joint_off_at_once() {
    let mut arm = Arm::new(&SystemConfig::embedded().unwrap(), "arm-hold", 1, 3.0).unwrap();
    arm.run_to_tick(1500).unwrap();
    let holding = arm
        .plant_status()
        .unwrap()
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
    arm.run_to_tick(1510).unwrap();
    for i in 0..arm.agents.len() {
        let agent = arm.agent(i).unwrap();
        assert_eq!(agent.core().mode(), AgentMode::TorqueOff, "agent {i}");
        assert!(
            agent
                .core()
                .faults_latched()
                .contains(protocol::Faults::E_STOP)
        );
    }
    let plant = arm.plant_status().unwrap();
    for joint in &plant.joints {
        assert_eq!(joint.tau_m_applied_nm, 0.0, "{joint:?}");
    }
    assert_eq!(
        arm.supervisor().unwrap().status().mode,
        SupervisorMode::EStop
    );
}

#[test]
fn the_supervised_arm_runs_in_real_time_on_the_in_memory_driver() {
    let config = SystemConfig::embedded().unwrap();
    let mut arm = Arm::with_options(&config, "arm-hold", 1, 3.0, &ArmOptions::real_time()).unwrap();
    arm.run_to_tick(3000).unwrap();
    let plant = arm.plant_status().unwrap();
    assert_eq!(plant.tick, 3000, "{plant:?}");
    // Tick n is stepped at n periods of the simulated clock (faults are scripted so).
    let period_ns = (PERIOD_S * 1e9).round() as u64;
    assert_eq!(arm.driver.now_ns(), 3000 * period_ns);
    assert_eq!(plant.overruns, 0);
    for joint in &plant.joints {
        // Every tick answered before its deadline: none late, none stale.
        assert_eq!(joint.counters.late, 0, "{joint:?}");
        assert_eq!(joint.counters.stale, 0, "{joint:?}");
        assert!(joint.counters.applied >= 2999, "{joint:?}");
    }
    let status = arm.supervisor().unwrap().status();
    assert_eq!(status.mode, SupervisorMode::Running, "{:?}", status.causes);
    assert!(status.detections.is_empty(), "{:?}", status.detections);
    for i in 0..arm.agents.len() {
        let agent = arm.agent(i).unwrap();
        assert_eq!(agent.core().mode(), AgentMode::Running, "agent {i}");
        assert!(agent.core().faults_latched().is_empty(), "agent {i}");
    }
}

#[test]
fn a_loop_delay_and_a_delayed_sensor_link_hold_each_command_back_that_many_ticks() {
    let config = SystemConfig::embedded().unwrap();
    let options = ArmOptions {
        record: true,
        ..ArmOptions::real_time()
    };
    let mut arm = Arm::with_options(&config, "arm-hold", 1, 2.5, &options).unwrap();
    // J1: 2 periods of loop delay for the whole run, its samples 3 ticks late over
    // [1000, 2000).
    arm.delay_commands(0, 2).unwrap();
    arm.fault_link(&JointLinkFault {
        joint: 0,
        from_tick: 1000,
        until_tick: 2000,
        sample_delay_ticks: 3,
        sample_jitter_ns: 0,
        command_delay_ticks: 0,
        command_jitter_ns: 0,
        sample_every_ticks: 1,
    })
    .unwrap();
    let key = Keys::new("rehabexos")
        .unwrap()
        .command("J1".parse().unwrap());
    arm.driver.observe(&key);
    arm.run_to_tick(2500).unwrap();
    // J1's command answering each sample tick, as the agent sent it.
    let mut answered = std::collections::BTreeMap::new();
    for seen in arm.driver.observed(&key) {
        let command: protocol::MotorCommand = protocol::decode(&seen.payload).unwrap();
        answered.insert(command.sensor_tick, command.tau_m_nm);
    }
    let rows = &arm.record().unwrap().rows[0];
    // The torque the plant held over each step is the answer to the sample 2 ticks
    // before it, 5 while the samples are 3 ticks late (once the agent has taken the
    // slower link as its reference: its first late samples wait for its next period),
    // and 2 again once the held samples are out.
    let delay_at = |tick: u64| match tick {
        1030..2000 => Some(5),
        100..1000 | 2010..2500 => Some(2),
        _ => None,
    };
    let mut checked = 0;
    for row in rows {
        let Some(delay) = delay_at(row.tick) else {
            continue;
        };
        let expected = answered.get(&(row.tick - delay)).copied();
        assert_eq!(
            Some(row.tau_m_cmd_nm),
            expected,
            "tick {}: held {} Nm, the answer to tick {} was {expected:?}",
            row.tick,
            row.tau_m_cmd_nm,
            row.tick - delay
        );
        checked += 1;
    }
    assert_eq!(checked, 900 + 970 + 490);
    // A stall of 3 ticks is well inside the sensor timeout: nothing tripped.
    assert!(arm.agent(0).unwrap().core().faults_latched().is_empty());
    assert!(arm.supervisor().unwrap().status().detections.is_empty());
}
