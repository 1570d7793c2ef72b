//! What the plant process reports about itself, as JSON: the status it publishes at a low
//! rate on `<prefix>/plant/status`, the answer of its `<prefix>/plant/info` queryable and
//! the one-line summary it prints at exit. Pure: built from the run's bookkeeping
//! ([`TickGate`], [`LatencyHistogram`], the latest [`PlantSample`]), serialised by the
//! caller. Field names carry their units; tracking figures are absent on purpose (the
//! plant does not know the agents' setpoints).

use crate::gate::TickGate;
use crate::latency::LatencyHistogram;
use crate::plant::PlantSample;
use crate::scenario::ControllerSettings;
use crate::supervisor_gate::SupervisorReport;
use protocol::Pacing;
use protocol::status::plant::ControllerInfo;

/// The documents themselves are typed in `protocol` (Serialize and Deserialize, so tools
/// parse them); re-exported here, where they are built.
pub use protocol::status::plant::{
    InputCounters, JointReport, PlantInfo, PlantStatus, RunState, RunSummary, StopReason,
};

/// What [`build_status`] reads.
#[derive(Debug, Clone, Copy)]
pub struct StatusInputs<'a> {
    pub state: RunState,
    pub scenario: &'a str,
    pub period_s: f64,
    pub ticks_planned: u64,
    pub wall_s: f64,
    pub gate: &'a TickGate,
    /// The latest sample and the chain index of each actuated joint.
    pub sample: &'a PlantSample,
    pub actuated: &'a [usize],
    pub input: InputCounters,
    pub latency: &'a LatencyHistogram,
    pub lateness: Option<&'a LatencyHistogram>,
    pub overruns: u64,
    /// The supervisor gate's report, if the gate is on.
    pub supervisor: Option<SupervisorReport>,
}

/// The status of a run from its bookkeeping.
pub fn build_status(inputs: &StatusInputs<'_>) -> PlantStatus {
    let sample = inputs.sample;
    let joints = inputs
        .gate
        .counters()
        .zip(inputs.actuated)
        .enumerate()
        .map(|(i, ((joint, counters), &chain))| {
            let truth = sample.truth.get(chain).copied().unwrap_or_default();
            JointReport {
                joint: joint.to_string(),
                tau_s_nm: sample.sensors.get(i).map_or(f64::NAN, |s| s.tau_s_nm),
                theta_l_rad: truth.theta_l_rad,
                tau_m_applied_nm: truth.tau_m_nm,
                counters: *counters,
                rejected: counters.rejected(),
                watchdog_tripped: inputs.gate.watchdog_tripped(joint),
            }
        })
        .collect();
    let ticks = sample.step_index;
    PlantStatus {
        state: inputs.state,
        scenario: inputs.scenario.to_owned(),
        mode: inputs.gate.mode(),
        period_s: inputs.period_s,
        time_s: sample.time_s,
        tick: ticks,
        ticks_planned: inputs.ticks_planned,
        wall_s: inputs.wall_s,
        ticks_per_s: (inputs.wall_s > 0.0).then(|| ticks as f64 / inputs.wall_s),
        joints,
        foreign_commands: inputs.gate.foreign(),
        input: inputs.input,
        loop_latency_us: inputs.latency.summary(),
        tick_lateness_us: match inputs.gate.mode() {
            Pacing::RealTime => inputs.lateness.map(LatencyHistogram::summary),
            Pacing::Lockstep => None,
        },
        overruns: inputs.overruns,
        supervisor: inputs.supervisor,
        links: None,
    }
}

impl ControllerSettings {
    /// The settings as the info answer shows them.
    pub fn info(&self) -> ControllerInfo {
        ControllerInfo {
            setpoint: self.setpoint.map(str::to_owned),
            friction_model: self.friction_model,
            design_jl_kg_m2: self.design_jl_kg_m2,
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::{Scenario, ScenarioOptions};
    use protocol::{JointId, MotorCommand};

    #[test]
    fn status_json_has_the_documented_fields() {
        let config = protocol::SystemConfig::embedded().unwrap();
        let mut s = Scenario::build("rig-clamped", &config, &ScenarioOptions::default()).unwrap();
        let j1: JointId = "J1".parse().unwrap();
        let mut gate = TickGate::new(Pacing::Lockstep, &[j1]);
        let mut latency = LatencyHistogram::new();
        gate.open(0);
        let verdict = gate.offer(&MotorCommand {
            joint: j1,
            seq: 0,
            timestamp_ns: 0,
            tau_m_nm: 2.0,
            sensor_seq: 0,
            sensor_tick: 0,
            sensor_timestamp_ns: 0,
        });
        assert!(verdict.answers_our_sample());
        latency.record_ns(250_000);
        let held = gate.close().to_vec();
        s.plant.step(&held, 1e-3).unwrap();
        let status = build_status(&StatusInputs {
            state: RunState::Running,
            scenario: s.name,
            period_s: 1e-3,
            ticks_planned: 10,
            wall_s: 0.5,
            gate: &gate,
            sample: s.plant.sample(),
            actuated: s.plant.actuated_joints(),
            input: InputCounters::default(),
            latency: &latency,
            lateness: None,
            overruns: 0,
            supervisor: None,
        });
        let json: serde_json::Value = serde_json::to_value(&status).unwrap();
        assert_eq!(json["state"], "running");
        assert_eq!(json["mode"], "lockstep");
        assert_eq!(json["tick"], 1);
        assert_eq!(json["ticks_per_s"], 2.0);
        assert_eq!(json["joints"][0]["joint"], "J1");
        assert_eq!(json["joints"][0]["tau_m_applied_nm"], 2.0);
        assert_eq!(json["joints"][0]["commands"], 1);
        assert_eq!(json["joints"][0]["misses"], 0);
        assert_eq!(json["joints"][0]["rejected"], 0);
        assert_eq!(json["loop_latency_us"]["p50_us"], 250.0);
        assert!(json["tick_lateness_us"].is_null());
        assert!(json["supervisor"].is_null(), "no supervisor in the gate");

        let summary = RunSummary::from_status(status, 1, StopReason::MaxTicks, Some(1));
        let json: serde_json::Value = serde_json::to_value(&summary).unwrap();
        assert_eq!(json["stop"], "max-ticks");
        assert_eq!(json["ticks"], 1);
        assert_eq!(json["trace_rows"], 1);
        assert_eq!(json["undecodable"], 0);

        // With the supervisor in the gate, its counts are in both.
        let mut supervisor = crate::SupervisorGate::new(4);
        supervisor.set_alive(true);
        supervisor.open(0);
        supervisor.close();
        let status = build_status(&StatusInputs {
            state: RunState::Running,
            scenario: s.name,
            period_s: 1e-3,
            ticks_planned: 10,
            wall_s: 0.5,
            gate: &gate,
            sample: s.plant.sample(),
            actuated: s.plant.actuated_joints(),
            input: InputCounters::default(),
            latency: &latency,
            lateness: None,
            overruns: 0,
            supervisor: supervisor.report(),
        });
        let json: serde_json::Value = serde_json::to_value(&status).unwrap();
        assert_eq!(json["supervisor"]["every_ticks"], 4);
        assert_eq!(json["supervisor"]["misses"], 1);
        let summary = RunSummary::from_status(status, 1, StopReason::MaxTicks, None);
        let json: serde_json::Value = serde_json::to_value(&summary).unwrap();
        assert_eq!(json["supervisor"]["misses"], 1);
        assert!(json["supervisor"]["lost_at_tick"].is_null());
    }
}
