//! What the plant process reports about itself, as JSON: the status it publishes at a low
//! rate on `<prefix>/plant/status`, the answer of its `<prefix>/plant/info` queryable and
//! the one-line summary it prints at exit. Pure: built from the run's bookkeeping
//! ([`TickGate`], [`LatencyHistogram`], the latest [`PlantSample`]), serialised by the
//! caller. Field names carry their units; tracking figures are absent on purpose (the
//! plant does not know the agents' setpoints).

use serde::Serialize;

use crate::gate::{JointCounters, TickGate};
use crate::latency::{LatencyHistogram, LatencySummary};
use crate::plant::PlantSample;
use crate::scenario::ControllerSettings;
use crate::supervisor_gate::SupervisorReport;
use protocol::Pacing;

/// Where the run is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum RunState {
    WaitingForAgents,
    Running,
    Finished,
}

/// Why the run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum StopReason {
    /// `--duration` (or the scenario's) reached.
    Duration,
    /// `--max-ticks` reached.
    MaxTicks,
    /// SIGINT or SIGTERM.
    Signal,
}

/// Counts of commands that never reached a joint's slot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct InputCounters {
    /// Payloads the wire decode refused (bad version, joint, non-finite value, ...).
    pub undecodable: u64,
    /// Commands whose key names another joint than the message (a misrouted publisher).
    pub key_mismatch: u64,
    /// Commands dropped because the receive queue was full (the loop fell behind).
    pub queue_overflow: u64,
}

/// One joint in the status and summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct JointReport {
    pub joint: String,
    /// Measured torque-sensor reading of the latest sample.
    pub tau_s_nm: f64,
    /// True link angle of the latest sample.
    pub theta_l_rad: f64,
    /// Motor torque applied over the last step (after saturation).
    pub tau_m_applied_nm: f64,
    #[serde(flatten)]
    pub counters: JointCounters,
    /// `duplicates + ahead`.
    pub rejected: u64,
}

/// The published status (and the `status` part of the info answer).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlantStatus {
    pub state: RunState,
    pub scenario: String,
    pub mode: &'static str,
    pub period_s: f64,
    /// Plant time of the latest sample.
    pub time_s: f64,
    /// Plant tick of the latest sample (= steps taken).
    pub tick: u64,
    pub ticks_planned: u64,
    /// Wall-clock time since tick 0.
    pub wall_s: f64,
    pub ticks_per_s: Option<f64>,
    pub joints: Vec<JointReport>,
    /// Commands for joints this plant does not have.
    pub foreign_commands: u64,
    #[serde(flatten)]
    pub input: InputCounters,
    /// Receive time minus the echoed sample timestamp, over every command that answered
    /// one of this plant's samples.
    pub loop_latency_us: LatencySummary,
    /// Real time only: how far after its deadline each step started.
    pub tick_lateness_us: Option<LatencySummary>,
    /// Real time only: steps that started more than one period late.
    pub overruns: u64,
    /// Lockstep with `--supervisor-every N > 0` only: the supervisor's acknowledgements.
    pub supervisor: Option<SupervisorReport>,
}

/// What [`PlantStatus::build`] reads.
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

impl PlantStatus {
    pub fn build(inputs: &StatusInputs<'_>) -> Self {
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
                }
            })
            .collect();
        let ticks = sample.step_index;
        Self {
            state: inputs.state,
            scenario: inputs.scenario.to_owned(),
            mode: inputs.gate.mode().as_str(),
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
        }
    }
}

/// The answer of the `<prefix>/plant/info` queryable.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlantInfo {
    pub scenario: String,
    pub description: String,
    pub joints: Vec<String>,
    pub actuators: Vec<String>,
    pub controller: ControllerSettings,
    pub period_s: f64,
    pub mode: &'static str,
    pub seed: u64,
    pub duration_s: f64,
    pub ticks_planned: u64,
    pub status: PlantStatus,
}

/// The one line printed at exit with `--summary`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunSummary {
    pub scenario: String,
    pub mode: &'static str,
    pub seed: u64,
    pub period_s: f64,
    pub stop: StopReason,
    /// Steps taken.
    pub ticks: u64,
    /// Plant time simulated, `ticks * period`.
    pub duration_s: f64,
    pub wall_s: f64,
    pub ticks_per_s: Option<f64>,
    pub joints: Vec<JointReport>,
    pub foreign_commands: u64,
    #[serde(flatten)]
    pub input: InputCounters,
    pub loop_latency_us: LatencySummary,
    pub tick_lateness_us: Option<LatencySummary>,
    pub overruns: u64,
    pub supervisor: Option<SupervisorReport>,
    /// Rows written to `--trace-csv` (header not counted).
    pub trace_rows: Option<u64>,
}

impl RunSummary {
    /// The summary of a finished run, from its final status.
    pub fn from_status(
        status: PlantStatus,
        seed: u64,
        stop: StopReason,
        trace_rows: Option<u64>,
    ) -> Self {
        Self {
            scenario: status.scenario,
            mode: status.mode,
            seed,
            period_s: status.period_s,
            stop,
            ticks: status.tick,
            duration_s: status.tick as f64 * status.period_s,
            wall_s: status.wall_s,
            ticks_per_s: status.ticks_per_s,
            joints: status.joints,
            foreign_commands: status.foreign_commands,
            input: status.input,
            loop_latency_us: status.loop_latency_us,
            tick_lateness_us: status.tick_lateness_us,
            overruns: status.overruns,
            supervisor: status.supervisor,
            trace_rows,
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
        let status = PlantStatus::build(&StatusInputs {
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
        let status = PlantStatus::build(&StatusInputs {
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
