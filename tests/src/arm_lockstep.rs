//! The supervised arm in one process, deterministic: the plant (`sim_plant::Scenario`),
//! one [`joint_agent::AgentCore`] per actuated joint (the agents' real code, faults and
//! protective stop included) and a small scripted stand-in for the supervisor (the
//! transparent exercise: `tau_l^D = 0`, `tau_g` from the arm model at the measured
//! angles, every supervisor period; a protective stop to every joint as soon as any joint
//! reports its torque off; resets when the script says).
//!
//! The agents run their real-time rules on a simulated clock (`now = tick * period` at
//! the sample's arrival), so a network delay or a stall on one joint's link can be
//! scripted tick by tick: its samples and commands are held in queues for that many
//! ticks, exactly as a relay holds them, and the stale-sensor deadline, the torque-off
//! and the reset act as in the processes. With no delay the loop is the lockstep one
//! (sample at tick n, command held over the next period), as in [`crate::inprocess`].

use std::collections::VecDeque;

use joint_agent::{AgentCore, AgentMode, AgentParams};
use protocol::Pacing;
use protocol::{Command, JointId, Setpoint, SupervisorCommand, SystemConfig};
use sim_plant::{Scenario, ScenarioOptions};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum ArmRunError {
    #[error("configuration: {0}")]
    Config(#[from] protocol::ConfigError),
    #[error("plant: {0}")]
    Plant(#[from] sim_plant::PlantError),
    #[error("agent: {0}")]
    Agent(#[from] joint_agent::AgentError),
    #[error("joint: {0}")]
    Joint(#[from] protocol::JointIdError),
    #[error("{0}")]
    Unsupported(String),
}

/// What a joint's link (sensor to agent, agent to plant) does over a range of ticks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkFault {
    /// Actuated-joint index (command order: J1, J2, J3, J4 on the arm).
    pub joint: usize,
    pub from_tick: u64,
    /// Exclusive.
    pub until_tick: u64,
    /// Extra ticks a sample takes to reach the agent.
    pub sample_delay_ticks: u64,
    /// Extra ticks a command takes to reach the plant.
    pub command_delay_ticks: u64,
    /// Only samples of ticks that are multiples of this reach the agent, the others are
    /// lost (0 or 1: none lost).
    pub sample_every_ticks: u64,
}

/// A scripted run.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmRunSpec {
    pub scenario: String,
    pub duration_s: f64,
    pub period_s: f64,
    pub seed: u64,
    /// Loop delay per actuated joint for the whole run, periods (commands applied late).
    pub command_delay_periods: Vec<u64>,
    pub link_faults: Vec<LinkFault>,
    /// Ticks at which the operator resets every joint.
    pub reset_ticks: Vec<u64>,
    /// Overrides of the design inertia per actuated joint (`None`: the configuration's
    /// `design_jl_kg_m2`).
    pub design_jl_kg_m2: Vec<Option<f64>>,
    /// Overrides of the friction compensation per actuated joint (`None`: the
    /// scenario's choice, on the joints whose actuator has a friction model).
    pub friction_model: Vec<Option<bool>>,
    /// Supervisor period in plant ticks (the configured 4 ms at 1 kHz).
    pub supervisor_every_ticks: u64,
}

impl ArmRunSpec {
    pub fn new(scenario: &str, duration_s: f64) -> Self {
        Self {
            scenario: scenario.to_owned(),
            duration_s,
            period_s: 1e-3,
            seed: 1,
            command_delay_periods: Vec::new(),
            link_faults: Vec::new(),
            reset_ticks: Vec::new(),
            design_jl_kg_m2: Vec::new(),
            friction_model: Vec::new(),
            supervisor_every_ticks: 4,
        }
    }
}

/// One joint at one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmRow {
    pub tick: u64,
    pub tau_s_nm: f64,
    pub tau_g_nm: f64,
    pub tau_l_nm: f64,
    pub theta_l_rad: f64,
    pub theta_m_rad: f64,
    pub tau_m_applied_nm: f64,
    pub mode: AgentMode,
}

/// A finished run: `rows[joint][tick]`.
#[derive(Debug, Clone)]
pub struct ArmRun {
    pub joints: Vec<String>,
    pub rows: Vec<Vec<ArmRow>>,
    /// The first tick a joint's true `|tau_s|` reached its sensor range, if any.
    pub out_of_range_tick: Vec<Option<u64>>,
}

impl ArmRun {
    /// Peak-to-peak of `tau_s` of `joint` over ticks `[from, to)` (clipped to the run).
    pub fn tau_s_p2p_nm(&self, joint: usize, from: u64, to: u64) -> f64 {
        let rows = &self.rows[joint];
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for r in rows
            .iter()
            .filter(|r| r.tick >= from && r.tick < to && r.tau_m_applied_nm.is_finite())
        {
            lo = lo.min(r.tau_s_nm);
            hi = hi.max(r.tau_s_nm);
        }
        if hi >= lo { hi - lo } else { 0.0 }
    }
}

fn torque_off_mode(mode: AgentMode) -> bool {
    matches!(mode, AgentMode::TorqueOff)
}

/// Runs `spec` and records every joint on every tick.
pub fn run_arm(spec: &ArmRunSpec, config: &SystemConfig) -> Result<ArmRun, ArmRunError> {
    let options = ScenarioOptions {
        seed: spec.seed,
        ..ScenarioOptions::default()
    };
    let mut scenario = Scenario::build(&spec.scenario, config, &options)?;
    let model = scenario
        .plant
        .arm_model()
        .cloned()
        .ok_or_else(|| ArmRunError::Unsupported(format!("{} is not an arm", spec.scenario)))?;
    let chain: Vec<usize> = scenario.plant.actuated_joints().to_vec();
    let n = chain.len();
    let period_ns = (spec.period_s * 1e9).round() as u64;
    let mut agents = Vec::with_capacity(n);
    let mut ids = Vec::with_capacity(n);
    for (j, name) in scenario.joints.iter().enumerate() {
        let id: JointId = name.parse()?;
        let mut actuator = config.joint_design_actuator(name)?;
        if let Some(Some(jl)) = spec.design_jl_kg_m2.get(j) {
            actuator.jl_kg_m2 = *jl;
        }
        let params = AgentParams {
            friction_model: spec
                .friction_model
                .get(j)
                .copied()
                .flatten()
                .unwrap_or(scenario.controller.friction_model)
                && actuator.friction.is_some(),
            period_s: spec.period_s,
            timing: Pacing::RealTime,
            // The binary's defaults (`joint-agent run`).
            sensor_timeout_periods: 20,
            ..AgentParams::new(id)
        };
        agents.push(AgentCore::new(&actuator, params)?);
        ids.push(id);
    }
    let ticks = (spec.duration_s / spec.period_s).round() as u64;
    // In flight: (arrival tick, payload).
    let mut samples: Vec<VecDeque<(u64, protocol::SensorSample)>> = vec![VecDeque::new(); n];
    let mut commands: Vec<VecDeque<(u64, f64)>> = vec![VecDeque::new(); n];
    let mut applied = vec![0.0; n];
    let mut sensor_seq = 0u64;
    let mut setpoint_seq = 0u64;
    let mut command_seq = 0u64;
    let mut stopped = false;
    let mut rows: Vec<Vec<ArmRow>> = vec![Vec::with_capacity(ticks as usize); n];
    let mut out_of_range_tick = vec![None; n];
    let mut last_theta = vec![0.0; model.dof()];
    let ranges: Vec<f64> = scenario
        .joints
        .iter()
        .map(|name| config.joint_actuator(name).map(|a| a.sensor_range_nm))
        .collect::<Result<_, _>>()?;
    let fault_at = |j: usize, tick: u64| {
        spec.link_faults
            .iter()
            .find(|f| f.joint == j && tick >= f.from_tick && tick < f.until_tick)
            .copied()
    };
    let supervisor_command = |agents: &mut [AgentCore],
                              command: Command,
                              now_ns: u64,
                              seq: &mut u64|
     -> Vec<(usize, protocol::MotorCommand)> {
        *seq += 1;
        let cmd = SupervisorCommand {
            joint: None,
            seq: *seq,
            timestamp_ns: now_ns,
            command,
        };
        let mut zeros = Vec::new();
        for (j, agent) in agents.iter_mut().enumerate() {
            if let Ok(Some(zero)) = agent.on_command(&cmd, now_ns) {
                zeros.push((j, zero));
            }
        }
        zeros
    };
    for tick in 0..ticks {
        let now_ns = tick * period_ns;
        let sample = scenario.plant.sample().clone();
        for (j, &c) in chain.iter().enumerate() {
            let truth = sample.truth[c];
            rows[j].push(ArmRow {
                tick,
                tau_s_nm: truth.tau_s_nm,
                tau_g_nm: truth.tau_g_nm,
                tau_l_nm: truth.tau_l_nm,
                theta_l_rad: truth.theta_l_rad,
                theta_m_rad: truth.theta_m_rad,
                tau_m_applied_nm: applied[j],
                mode: agents[j].mode(),
            });
            if out_of_range_tick[j].is_none() && truth.tau_s_nm.abs() >= ranges[j] {
                out_of_range_tick[j] = Some(tick);
            }
        }
        for (i, t) in sample.truth.iter().enumerate() {
            last_theta[i] = t.theta_l_rad;
        }
        // Samples out; what has arrived in.
        for j in 0..n {
            sensor_seq += 1;
            let stamp = sim_plant::messages::Stamp {
                joint: ids[j],
                seq: sensor_seq,
                timestamp_ns: now_ns,
                tick,
            };
            let msg = sim_plant::messages::sensor_message(stamp, &sample.sensors[j]);
            let fault = fault_at(j, tick);
            let delay = fault.map_or(0, |f| f.sample_delay_ticks);
            let every = fault.map_or(1, |f| f.sample_every_ticks.max(1));
            if tick % every == 0 {
                samples[j].push_back((tick + delay, msg));
            }
            // The binary skips to the newest queued sample.
            let mut newest = None;
            while samples[j].front().is_some_and(|(at, _)| *at <= tick) {
                newest = samples[j].pop_front().map(|(_, s)| s);
            }
            if let Some(s) = newest
                && let Ok(cmd) = agents[j].on_sensor(&s, now_ns)
            {
                let base = spec.command_delay_periods.get(j).copied().unwrap_or(0);
                let extra = fault_at(j, tick).map_or(0, |f| f.command_delay_ticks);
                commands[j].push_back((tick + base + extra, cmd.tau_m_nm));
            }
            if let Some(zero) = agents[j].on_tick(now_ns) {
                let extra = fault_at(j, tick).map_or(0, |f| f.command_delay_ticks);
                commands[j].push_back((tick + extra, zero.tau_m_nm));
            }
        }
        // The supervisor.
        let mut zeros = Vec::new();
        if !stopped && agents.iter().any(|a| torque_off_mode(a.mode())) {
            stopped = true;
            zeros.extend(supervisor_command(
                &mut agents,
                Command::ProtectiveStop,
                now_ns,
                &mut command_seq,
            ));
        }
        if spec.reset_ticks.contains(&tick) {
            stopped = false;
            zeros.extend(supervisor_command(
                &mut agents,
                Command::Reset,
                now_ns,
                &mut command_seq,
            ));
        }
        for (j, zero) in zeros {
            commands[j].push_back((tick, zero.tau_m_nm));
        }
        if tick % spec.supervisor_every_ticks.max(1) == 0 {
            let tau_g = model.gravity_torques_nm(&last_theta);
            setpoint_seq += 1;
            for (j, agent) in agents.iter_mut().enumerate() {
                let sp = Setpoint {
                    joint: ids[j],
                    seq: setpoint_seq,
                    timestamp_ns: now_ns,
                    tau_l_d_nm: 0.0,
                    tau_g_nm: tau_g[chain[j]],
                    tau_s_d_dot_nm_per_s: None,
                };
                // A rejected setpoint is counted by the agent; nothing to do here.
                let _ = agent.on_setpoint(&sp, now_ns);
            }
        }
        // The plant applies the newest command that has arrived (zero-order hold).
        for j in 0..n {
            while commands[j].front().is_some_and(|(at, _)| *at <= tick) {
                if let Some((_, tau)) = commands[j].pop_front() {
                    applied[j] = tau;
                }
            }
        }
        scenario.plant.step(&applied, spec.period_s)?;
    }
    Ok(ArmRun {
        joints: scenario.joints.clone(),
        rows,
        out_of_range_tick,
    })
}
