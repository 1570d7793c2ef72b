//! The joint agent's JSON documents: its status ([`AgentStatus`], on `<p>/<J>/status` at
//! 10 Hz and inside the info), its info ([`AgentInfo`], the answer on `<p>/<J>/info`), its
//! answer to a retune ([`TuneReply`], on `<p>/<J>/tune`), the outcome of a black-box dump
//! ([`DumpOutcome`], the answer on `<p>/<J>/blackbox`) and the line `joint-agent run
//! --summary` prints at exit ([`AgentSummary`]).
//!
//! Field names are the interface (docs/monitoring.md lists them; tools and tests read
//! them). The sub-documents the controller's design produces (gains, design report) stay
//! [`Value`]s: their shape belongs to `joint-agent`'s design code, not to the wire.
//! [`json_text`] writes a document with its keys sorted, as the `json!` documents these
//! replaced were written, so the text on the wire is unchanged.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::agent_to_supervisor::LoopTiming;
use crate::config::{ActuatorConfig, FrictionConfig, Shaping};
use crate::faults::Faults;
use crate::joint::JointId;
use crate::latency::LatencySummary;

/// A document as JSON text, keys sorted at every level (the order the `json!` documents
/// had, since `serde_json` keeps object keys in a sorted map).
pub fn json_text<T: Serialize>(document: &T) -> Result<String, serde_json::Error> {
    serde_json::to_value(document).map(|value| value.to_string())
}

/// Counts of the agent core's events that are not faults.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct AgentCounters {
    /// Sensor samples the regulator stepped on.
    pub samples: u64,
    pub setpoints: u64,
    pub commands: u64,
    pub sensor_wrong_joint: u64,
    pub sensor_replayed: u64,
    /// Samples the wire decoder rejected for a non-finite field.
    pub sensor_rejected_not_finite: u64,
    pub setpoint_wrong_joint: u64,
    pub setpoint_replayed: u64,
    pub setpoint_not_finite: u64,
    pub setpoint_ignored_local_profile: u64,
    pub command_replayed: u64,
    /// Commands addressed to other joints (normal traffic, ignored).
    pub command_not_addressed: u64,
    pub resets_accepted: u64,
    /// Resets that left some fault latched because its cause was still there.
    pub resets_refused: u64,
    /// Steps the regulator clamped the torque at its limit.
    pub torque_limited_steps: u64,
    /// Steps the regulator clamped the torque rate.
    pub rate_limited_steps: u64,
    /// Handle-sensor samples taken.
    pub interactions: u64,
    pub interaction_wrong_joint: u64,
    pub interaction_replayed: u64,
    /// Handle-sensor samples for a joint whose shaping does not read them.
    pub interaction_ignored: u64,
    /// Steps the interaction loop fell back to the simple law for want of a fresh sample.
    pub interaction_stale_steps: u64,
}

impl AgentCounters {
    /// All zero (a `const` for the recorder's pre-allocated slots).
    pub const ZERO: AgentCounters = AgentCounters {
        samples: 0,
        setpoints: 0,
        commands: 0,
        sensor_wrong_joint: 0,
        sensor_replayed: 0,
        sensor_rejected_not_finite: 0,
        setpoint_wrong_joint: 0,
        setpoint_replayed: 0,
        setpoint_not_finite: 0,
        setpoint_ignored_local_profile: 0,
        command_replayed: 0,
        command_not_addressed: 0,
        resets_accepted: 0,
        resets_refused: 0,
        torque_limited_steps: 0,
        rate_limited_steps: 0,
        interactions: 0,
        interaction_wrong_joint: 0,
        interaction_replayed: 0,
        interaction_ignored: 0,
        interaction_stale_steps: 0,
    };
}

/// Messages on the agent's keys that did not decode (garbage, another wire version), one
/// count per key.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DecodeErrors {
    /// `<p>/<J>/sensor` (non-finite samples included: they are also a sensor fault).
    pub sensor: u64,
    /// `<p>/<J>/setpoint`.
    pub setpoint: u64,
    /// `<p>/supervisor/command`.
    pub command: u64,
    /// `<p>/<J>/interaction` (the handle sensor).
    pub interaction: u64,
}

/// The agent's status, on `<p>/<J>/status` at `--status-hz` and once at exit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentStatus {
    pub joint: JointId,
    /// The mode: `idle`, `running`, `protective-stop`, `torque-off`.
    pub status: String,
    pub law: String,
    pub design: String,
    /// `realtime` or `lockstep`.
    pub timing_mode: String,
    pub sensor_seq: u64,
    pub sensor_tick: u64,
    /// The last sample's tick times the period.
    pub plant_time_s: f64,
    pub setpoint_seq: Option<u64>,
    pub theta_l_rad: f64,
    pub tau_s_nm: f64,
    pub tau_s_hat_nm: f64,
    pub tau_s_dot_hat_nm_per_s: f64,
    pub tau_lg_hat_nm: f64,
    pub tau_l_d_nm: f64,
    pub tau_g_nm: f64,
    /// The desired sensor torque of the last step, after shaping.
    pub tau_s_d_nm: f64,
    /// The shaping's name (`simple`, `acceleration`, `interaction-loop`).
    pub shaping: String,
    pub link_acceleration_rad_per_s2: f64,
    /// The handle sensor's last reading (null: none).
    pub tau_l_measured_nm: Option<f64>,
    pub tau_m_nm: f64,
    pub faults_active: Faults,
    pub faults_latched: Faults,
    /// How often each fault was raised, by name.
    pub fault_counts: BTreeMap<String, u64>,
    pub counters: AgentCounters,
    pub loop_timing: LoopTiming,
    /// Garbage on the agent's keys, per key.
    pub decode_errors: DecodeErrors,
    /// How the process's links are protected (`None`: not said, e.g. in memory).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub links: Option<crate::status::LinkSecurity>,
    /// The late-sample fallback (`None`: the agent has none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub late_samples: Option<LateSampleStatus>,
    /// The gain schedule (`None`: the agent runs one design).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gain_schedule: Option<GainScheduleStatus>,
}

/// The gain schedule's state, in the status.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GainScheduleStatus {
    /// The point in force (`None`: none yet, the configured design runs until the first
    /// setpoint that carries an inertia).
    pub point: Option<u32>,
    /// The link inertia the point in force is designed for, kg m^2.
    pub design_link_inertia_kg_m2: Option<f64>,
    /// The last inertia the supervisor sent, kg m^2.
    pub reported_link_inertia_kg_m2: Option<f64>,
    /// Switches between points so far.
    pub switches: u64,
}

/// One design of the gain schedule, in the info.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SchedulePointInfo {
    pub link_inertia_kg_m2: f64,
    /// `K` of the point's nominal law.
    pub k: [f64; 2],
    pub closed_loop_spectral_radius: f64,
    /// Its delay margins at its own inertia, periods.
    pub delay_margin_periods: DelayMargins,
    /// The smaller delay margins at its neighbours' inertias, periods.
    pub neighbour_delay_margin_periods: DelayMargins,
}

/// The gain schedule of the info.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GainScheduleInfo {
    pub config: crate::config::GainScheduleConfig,
    /// The certified dwell: the fewest periods a point holds before the next switch.
    pub dwell_periods: u32,
    pub points: Vec<SchedulePointInfo>,
}

/// The late-sample fallback's state, in the status.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LateSampleStatus {
    /// The law in force: `nominal` or `fallback`.
    pub law: String,
    /// The mean number of periods missed before a stepped sample (what the rule judges).
    pub missed_per_sample: f64,
    /// The mean change of the gap from one stepped sample to the next, periods: the
    /// fallback law needs the gaps to vary as well.
    pub gap_change_per_sample: f64,
    /// Samples are being missed (a filter that fuses the deflection reads the sensor
    /// alone).
    pub samples_missed: bool,
    /// Switches so far, either way.
    pub switches: u64,
}

/// The fallback law of the info.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FallbackInfo {
    /// Its weight on `(tau_s - tau_s^D)^2` (the rest of the tuning is the one in force).
    pub q1: f64,
    /// Its `K` and `Kw` (the filter, `L`, is the nominal design's).
    pub gains: Value,
    /// Its delay margins (null: unstable against one of the links).
    pub delay_margin_periods: Option<DelayMargins>,
    /// The switching rule, as configured.
    pub rule: crate::config::LateSampleFallbackConfig,
}

/// Where the agent's `tau_s^D` comes from: `"supervisor"`, or `{"local": <profile>}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SetpointSourceDoc {
    Supervisor,
    /// The local profile (as `joint_agent::setpoint::SetpointProfile` serializes).
    Local(Value),
}

/// The command limits of the info.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AgentLimits {
    pub motor_torque_max_nm: f64,
    pub motor_torque_rate_max_nm_per_s: f64,
    pub sensor_range_nm: f64,
}

/// The local safety parameters of the info.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AgentSafety {
    pub sensor_timeout_periods: u32,
    pub lockstep_timeout_ms: u64,
    pub setpoint_timeout_periods: u32,
    pub ramp_s: f64,
    pub protective_torque_off_s: f64,
}

/// Delay margins of the regulator in force, in periods.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct DelayMargins {
    pub free_link_periods: usize,
    pub clamped_link_periods: usize,
}

/// The `tuning` of the info and of a retune's answer: the weights and variances in
/// force, `V/W`, and how often and when the regulator was retuned.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AgentTuning {
    pub q1: f64,
    pub q2: f64,
    pub v_nm2_per_s: f64,
    pub w_nm2: f64,
    pub v_over_w_per_s: f64,
    /// Null when the regulator fails the retune rules.
    pub delay_margin_periods: Option<DelayMargins>,
    pub min_delay_margin_periods: usize,
    pub retuned_count: u64,
    /// The last sample's tick when the last retune was installed (null: never retuned).
    pub retuned_after_tick: Option<u64>,
}

/// The agent's info, the answer on `<p>/<J>/info` (refreshed with each status).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentInfo {
    pub joint: JointId,
    pub actuator: ActuatorConfig,
    pub law: String,
    pub design: String,
    /// The friction model compensated (null: `--friction-model` off).
    pub friction_model: Option<FrictionConfig>,
    pub period_s: f64,
    /// `realtime` or `lockstep`.
    pub timing: String,
    pub setpoint_source: SetpointSourceDoc,
    /// `K`, `L`, `Kw` and `paper` (`k1`..`k4`) of the regulator in force.
    pub gains_in_force: Value,
    pub closed_loop_spectral_radius: f64,
    pub limits: AgentLimits,
    pub safety: AgentSafety,
    pub design_report: Value,
    pub shaping: Shaping,
    pub link_acceleration_bandwidth_hz: f64,
    pub tuning: AgentTuning,
    pub retune_transfer_s: f64,
    /// The law it falls back to while samples come late (`None`: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub late_sample_fallback: Option<FallbackInfo>,
    /// The designs it schedules over the link inertia (`None`: one design).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gain_schedule: Option<GainScheduleInfo>,
    pub status: AgentStatus,
}

/// The answer to a retune (`joint-agent tune`): accepted with the gains now in force, or
/// refused with the reason and the gains still in force.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TuneReply {
    pub accepted: bool,
    pub reason: Option<String>,
    pub joint: JointId,
    pub gains_in_force: Value,
    pub tuning: AgentTuning,
    /// Accepted only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub closed_loop_spectral_radius: Option<f64>,
    /// How long the design took, us (accepted only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub design_us: Option<f64>,
}

/// The outcome of one black-box dump: the answer on `<p>/<J>/blackbox` (which `joint-agent
/// dump` prints) and the agent's log line for every dump. Either the file written, or why
/// none was. Written with [`json_text`] (keys sorted, as the `json!` answer was).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum DumpOutcome {
    Written(DumpWritten),
    Failed(DumpFailed),
}

impl DumpOutcome {
    /// No dump was written, for `error` (no joint or reason: none was attempted).
    pub fn failed(error: String) -> Self {
        DumpOutcome::Failed(DumpFailed {
            error,
            joint: None,
            reason: None,
        })
    }

    /// Why no dump was written; `None` when one was.
    pub fn error(&self) -> Option<&str> {
        match self {
            DumpOutcome::Written(_) => None,
            DumpOutcome::Failed(f) => Some(&f.error),
        }
    }
}

/// A dump written to its file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DumpWritten {
    pub joint: JointId,
    /// The `.rxbb` file written.
    pub file: PathBuf,
    /// `request` or `fault`.
    pub reason: String,
    /// The faults whose latching triggered the dump (empty for a request).
    pub trigger_faults: Vec<String>,
    /// Records in the file.
    pub records: u64,
    /// The absolute index of the file's first record.
    pub first_index: u64,
    /// The absolute index of the record at which the dump was triggered.
    pub trigger_index: u64,
    /// Checkpoints in the file.
    pub checkpoints: u64,
    /// The file's size.
    pub bytes: u64,
    /// How long encoding and writing the file took, ms.
    pub write_ms: f64,
}

/// A dump that was not written, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DumpFailed {
    pub error: String,
    /// The joint whose dump failed; absent when none was attempted (the writer did not
    /// answer in time, or has stopped).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub joint: Option<JointId>,
    /// `request` or `fault`; absent with `joint`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

/// The agent core's part of the summary line (`joint_agent::AgentCore::summary`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentCoreSummary {
    /// The agent's counters at exit.
    pub counters: AgentCounters,
    /// How often each fault was raised, by name.
    pub faults: BTreeMap<String, u64>,
    pub faults_latched: Faults,
    pub joint: JointId,
    /// Sensor samples the regulator stepped on (`counters.samples`).
    pub samples: u64,
    /// The mode at exit: `idle`, `running`, `protective-stop`, `torque-off`.
    pub status: String,
    pub timing: LoopTiming,
}

/// Counts of what the agent process (the shell around the core) saw: puts that failed,
/// messages that did not decode, samples skipped or stepped late.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShellCounters {
    /// Motor commands Zenoh took.
    pub commands_put: u64,
    /// State reports Zenoh took.
    pub states_put: u64,
    /// Motor commands whose put (or encoding) failed.
    pub command_put_errors: u64,
    pub state_put_errors: u64,
    pub status_put_errors: u64,
    pub sensor_decode_errors: u64,
    pub interaction_decode_errors: u64,
    pub setpoint_decode_errors: u64,
    pub command_decode_errors: u64,
    /// Messages dropped because the queue to the driver's thread was full.
    pub queue_full: u64,
    pub sensor_skipped_late: u64,
    pub sensor_stepped_late: u64,
}

/// Counts of what the black-box recorder did (`joint_agent::blackbox::RecorderCounters`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct BlackboxCounters {
    pub records: u64,
    pub ticks_skipped: u64,
    pub checkpoints: u64,
    pub dumps_fault: u64,
    pub dumps_request: u64,
    /// Fault episodes past the cap (not dumped).
    pub dumps_suppressed: u64,
    /// Records a dump could not copy in time (overwritten first).
    pub records_lost_in_copy: u64,
}

/// The one line `joint-agent run --summary` prints at exit: the core's summary, with the
/// process's counters, its answer times and, with a black box, the recorder's counters.
/// Written with [`json_text`] (keys sorted at every level).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentSummary {
    #[serde(flatten)]
    pub core: AgentCoreSummary,
    /// Sample first seen to its command's put returned, us.
    pub answer_us: LatencySummary,
    /// Absent without a black box (`--blackbox-s 0`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub blackbox: Option<BlackboxCounters>,
    pub shell: ShellCounters,
    /// Transit times by subscription key expression, publisher's put to this process's
    /// arrival, us (`--stamp-transit`; absent without it).
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub transit_us: std::collections::BTreeMap<String, LatencySummary>,
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::SystemConfig;

    fn keys(value: &Value) -> Vec<&str> {
        value
            .as_object()
            .unwrap()
            .keys()
            .map(String::as_str)
            .collect()
    }

    fn status() -> AgentStatus {
        AgentStatus {
            joint: "J1".parse().unwrap(),
            status: "running".into(),
            law: "JTF1".into(),
            design: "discrete".into(),
            timing_mode: "realtime".into(),
            sensor_seq: 20,
            sensor_tick: 19,
            plant_time_s: 0.019,
            setpoint_seq: Some(1),
            theta_l_rad: 0.1,
            tau_s_nm: 0.3,
            tau_s_hat_nm: 0.29,
            tau_s_dot_hat_nm_per_s: 1.5,
            tau_lg_hat_nm: -0.5,
            tau_l_d_nm: 1.5,
            tau_g_nm: -2.25,
            tau_s_d_nm: -0.75,
            shaping: "simple".into(),
            link_acceleration_rad_per_s2: 0.0,
            tau_l_measured_nm: None,
            tau_m_nm: 3.0,
            faults_active: Faults::MOTOR_TORQUE_LIMITED,
            faults_latched: Faults::NONE,
            fault_counts: Faults::NAMED
                .iter()
                .map(|(_, name)| ((*name).to_owned(), 0))
                .collect(),
            counters: AgentCounters {
                samples: 20,
                ..AgentCounters::default()
            },
            loop_timing: LoopTiming::default(),
            decode_errors: DecodeErrors {
                sensor: 1,
                setpoint: 2,
                command: 3,
                interaction: 4,
            },
            links: None,
            late_samples: Some(LateSampleStatus {
                law: "nominal".into(),
                missed_per_sample: 0.01,
                gap_change_per_sample: 0.02,
                samples_missed: false,
                switches: 0,
            }),
            gain_schedule: Some(GainScheduleStatus {
                point: Some(2),
                design_link_inertia_kg_m2: Some(0.5),
                reported_link_inertia_kg_m2: Some(0.55),
                switches: 3,
            }),
        }
    }

    fn tuning() -> AgentTuning {
        AgentTuning {
            q1: 500.0,
            q2: 0.1,
            v_nm2_per_s: 10000.0,
            w_nm2: 0.12,
            v_over_w_per_s: 10000.0 / 0.12,
            delay_margin_periods: Some(DelayMargins {
                free_link_periods: 7,
                clamped_link_periods: 5,
            }),
            min_delay_margin_periods: 2,
            retuned_count: 0,
            retuned_after_tick: None,
        }
    }

    /// The field names of the status as `joint-agent` published it before it was typed
    /// (`AgentCore::status_json`), plus `decode_errors`, the one field added.
    #[test]
    fn the_status_has_the_documented_fields() {
        let value = serde_json::to_value(status()).unwrap();
        assert_eq!(
            keys(&value),
            [
                "counters",
                "decode_errors",
                "design",
                "fault_counts",
                "faults_active",
                "faults_latched",
                "gain_schedule",
                "joint",
                "late_samples",
                "law",
                "link_acceleration_rad_per_s2",
                "loop_timing",
                "plant_time_s",
                "sensor_seq",
                "sensor_tick",
                "setpoint_seq",
                "shaping",
                "status",
                "tau_g_nm",
                "tau_l_d_nm",
                "tau_l_measured_nm",
                "tau_lg_hat_nm",
                "tau_m_nm",
                "tau_s_d_nm",
                "tau_s_dot_hat_nm_per_s",
                "tau_s_hat_nm",
                "tau_s_nm",
                "theta_l_rad",
                "timing_mode",
            ]
        );
        assert_eq!(
            keys(&value["late_samples"]),
            [
                "gap_change_per_sample",
                "law",
                "missed_per_sample",
                "samples_missed",
                "switches"
            ]
        );
        assert_eq!(
            keys(&value["counters"]),
            [
                "command_not_addressed",
                "command_replayed",
                "commands",
                "interaction_ignored",
                "interaction_replayed",
                "interaction_stale_steps",
                "interaction_wrong_joint",
                "interactions",
                "rate_limited_steps",
                "resets_accepted",
                "resets_refused",
                "samples",
                "sensor_rejected_not_finite",
                "sensor_replayed",
                "sensor_wrong_joint",
                "setpoint_ignored_local_profile",
                "setpoint_not_finite",
                "setpoint_replayed",
                "setpoint_wrong_joint",
                "setpoints",
                "torque_limited_steps",
            ]
        );
        assert_eq!(
            keys(&value["decode_errors"]),
            ["command", "interaction", "sensor", "setpoint"]
        );
        assert_eq!(
            keys(&value["loop_timing"]),
            [
                "late_count",
                "missed_count",
                "period_jitter_max_us",
                "period_jitter_p99_us"
            ]
        );
        assert_eq!(value["status"], "running");
        assert_eq!(
            value["faults_active"],
            serde_json::json!(["MotorTorqueLimited"])
        );
        assert_eq!(value["setpoint_seq"], 1);
        assert_eq!(value["tau_l_measured_nm"], Value::Null);
        assert_eq!(value["fault_counts"]["StaleSensor"], 0);
        let back: AgentStatus = serde_json::from_value(value).unwrap();
        assert_eq!(back, status());
    }

    /// The info's fields as `joint-agent` answered before it was typed
    /// (`AgentCore::info_json`).
    #[test]
    fn the_info_has_the_documented_fields() {
        let cfg = SystemConfig::embedded().unwrap();
        let actuator = cfg.joint_actuator("J1").unwrap().clone();
        let info = AgentInfo {
            joint: "J1".parse().unwrap(),
            friction_model: actuator.friction,
            actuator,
            law: "JTF1".into(),
            design: "discrete".into(),
            period_s: 1e-3,
            timing: "realtime".into(),
            setpoint_source: SetpointSourceDoc::Local(
                serde_json::json!({"constant": {"value_nm": 1.0}}),
            ),
            gains_in_force: serde_json::json!({"K": [1.0], "L": [2.0], "Kw": [3.0], "paper": {}}),
            closed_loop_spectral_radius: 0.95,
            limits: AgentLimits {
                motor_torque_max_nm: 200.0,
                motor_torque_rate_max_nm_per_s: 20000.0,
                sensor_range_nm: 120.0,
            },
            safety: AgentSafety {
                sensor_timeout_periods: 5,
                lockstep_timeout_ms: 2000,
                setpoint_timeout_periods: 20,
                ramp_s: 0.5,
                protective_torque_off_s: 2.0,
            },
            design_report: serde_json::json!({}),
            shaping: Shaping::Simple,
            link_acceleration_bandwidth_hz: 10.0,
            tuning: tuning(),
            retune_transfer_s: 0.5,
            late_sample_fallback: Some(FallbackInfo {
                q1: 50.0,
                gains: serde_json::json!({"K": [1.0], "Kw": [3.0]}),
                delay_margin_periods: Some(DelayMargins {
                    free_link_periods: 6,
                    clamped_link_periods: 9,
                }),
                rule: crate::config::LateSampleFallbackConfig::with_q1(50.0),
            }),
            gain_schedule: Some(GainScheduleInfo {
                config: crate::config::GainScheduleConfig {
                    link_inertia_min_kg_m2: 0.17,
                    link_inertia_max_kg_m2: 1.71,
                    points: 7,
                    hysteresis: 0.2,
                },
                dwell_periods: 40,
                points: vec![SchedulePointInfo {
                    link_inertia_kg_m2: 0.17,
                    k: [-4.0, -0.2],
                    closed_loop_spectral_radius: 0.92,
                    delay_margin_periods: DelayMargins {
                        free_link_periods: 6,
                        clamped_link_periods: 9,
                    },
                    neighbour_delay_margin_periods: DelayMargins {
                        free_link_periods: 5,
                        clamped_link_periods: 8,
                    },
                }],
            }),
            status: status(),
        };
        let value = serde_json::to_value(&info).unwrap();
        assert_eq!(
            keys(&value),
            [
                "actuator",
                "closed_loop_spectral_radius",
                "design",
                "design_report",
                "friction_model",
                "gain_schedule",
                "gains_in_force",
                "joint",
                "late_sample_fallback",
                "law",
                "limits",
                "link_acceleration_bandwidth_hz",
                "period_s",
                "retune_transfer_s",
                "safety",
                "setpoint_source",
                "shaping",
                "status",
                "timing",
                "tuning",
            ]
        );
        assert_eq!(
            keys(&value["limits"]),
            [
                "motor_torque_max_nm",
                "motor_torque_rate_max_nm_per_s",
                "sensor_range_nm"
            ]
        );
        assert_eq!(
            keys(&value["safety"]),
            [
                "lockstep_timeout_ms",
                "protective_torque_off_s",
                "ramp_s",
                "sensor_timeout_periods",
                "setpoint_timeout_periods",
            ]
        );
        assert_eq!(
            keys(&value["tuning"]),
            [
                "delay_margin_periods",
                "min_delay_margin_periods",
                "q1",
                "q2",
                "retuned_after_tick",
                "retuned_count",
                "v_nm2_per_s",
                "v_over_w_per_s",
                "w_nm2",
            ]
        );
        assert_eq!(
            keys(&value["tuning"]["delay_margin_periods"]),
            ["clamped_link_periods", "free_link_periods"]
        );
        assert_eq!(
            keys(&value["friction_model"]),
            ["coulomb_nm", "onset", "velocity_scale_rad_per_s"]
        );
        assert_eq!(
            value["setpoint_source"]["local"]["constant"]["value_nm"],
            1.0
        );
        assert_eq!(value["shaping"]["kind"], "simple");
        let back: AgentInfo = serde_json::from_value(value).unwrap();
        assert_eq!(back, info);
        let supervisor = serde_json::to_value(SetpointSourceDoc::Supervisor).unwrap();
        assert_eq!(supervisor, "supervisor");
    }

    /// A refused retune's answer has no spectral radius and no design time; an accepted
    /// one has both.
    #[test]
    fn the_tune_reply_has_the_documented_fields() {
        let refused = TuneReply {
            accepted: false,
            reason: Some("nothing to change".into()),
            joint: "J2".parse().unwrap(),
            gains_in_force: serde_json::json!({"K": [1.0]}),
            tuning: tuning(),
            closed_loop_spectral_radius: None,
            design_us: None,
        };
        let value = serde_json::to_value(&refused).unwrap();
        assert_eq!(
            keys(&value),
            ["accepted", "gains_in_force", "joint", "reason", "tuning"]
        );
        assert_eq!(serde_json::from_value::<TuneReply>(value).unwrap(), refused);
        let accepted = TuneReply {
            accepted: true,
            reason: None,
            closed_loop_spectral_radius: Some(0.9),
            design_us: Some(850.0),
            ..refused
        };
        let value = serde_json::to_value(&accepted).unwrap();
        assert_eq!(
            keys(&value),
            [
                "accepted",
                "closed_loop_spectral_radius",
                "design_us",
                "gains_in_force",
                "joint",
                "reason",
                "tuning"
            ]
        );
        assert_eq!(value["reason"], Value::Null);
        assert_eq!(
            serde_json::from_value::<TuneReply>(value).unwrap(),
            accepted
        );
    }

    fn agent_summary() -> AgentSummary {
        AgentSummary {
            core: AgentCoreSummary {
                counters: AgentCounters {
                    samples: 1000,
                    commands: 999,
                    ..AgentCounters::default()
                },
                faults: [("EStop".to_owned(), 1), ("StaleSensor".to_owned(), 0)].into(),
                faults_latched: Faults::E_STOP,
                joint: "J2".parse().unwrap(),
                samples: 1000,
                status: "protective-stop".into(),
                timing: LoopTiming {
                    period_jitter_p99_us: 12.5,
                    period_jitter_max_us: 40.0,
                    late_count: 2,
                    missed_count: 3,
                },
            },
            answer_us: LatencySummary {
                count: 999,
                mean_us: Some(8.5),
                p50_us: Some(7.0),
                p99_us: Some(20.0),
                p999_us: Some(31.0),
                max_us: Some(55.25),
            },
            blackbox: Some(BlackboxCounters {
                records: 1000,
                checkpoints: 4,
                dumps_fault: 1,
                ..BlackboxCounters::default()
            }),
            shell: ShellCounters {
                sensor_decode_errors: 1,
                sensor_stepped_late: 2,
                ..ShellCounters::default()
            },
            transit_us: [(
                "rehabexos/J2/setpoint".to_owned(),
                LatencySummary {
                    count: 250,
                    mean_us: Some(90.0),
                    p50_us: Some(85.0),
                    p99_us: Some(210.0),
                    p999_us: Some(400.0),
                    max_us: Some(410.5),
                },
            )]
            .into(),
        }
    }

    #[test]
    fn the_agent_summary_reads_back_as_written() {
        let summary = agent_summary();
        let text = json_text(&summary).unwrap();
        assert_eq!(
            serde_json::from_str::<AgentSummary>(&text).unwrap(),
            summary
        );
        // Without a black box the key is absent, and reads back as `None`.
        assert!(
            text.contains("\"transit_us\":{\"rehabexos/J2/setpoint\""),
            "{text}"
        );
        // Without a black box or transit stamps the keys are absent, and read back empty.
        let bare = AgentSummary {
            blackbox: None,
            transit_us: BTreeMap::new(),
            ..summary
        };
        let text = json_text(&bare).unwrap();
        assert!(!text.contains("blackbox"), "{text}");
        assert!(!text.contains("transit_us"), "{text}");
        assert_eq!(serde_json::from_str::<AgentSummary>(&text).unwrap(), bare);
        // Nothing recorded: the answer times are null, and still read.
        let empty = AgentSummary {
            answer_us: LatencySummary {
                count: 0,
                mean_us: None,
                p50_us: None,
                p99_us: None,
                p999_us: None,
                max_us: None,
            },
            ..bare
        };
        let text = json_text(&empty).unwrap();
        assert!(
            text.contains(r#""answer_us":{"count":0,"max_us":null,"#),
            "{text}"
        );
        assert_eq!(serde_json::from_str::<AgentSummary>(&text).unwrap(), empty);
    }

    /// The summary line as `AgentCore::summary_json` and the process wrote it before it
    /// was typed: the same keys, sorted at every level.
    #[test]
    fn the_agent_summary_line_is_pinned() {
        // Without `--stamp-transit` (the line's only new key, absent then).
        let unstamped = AgentSummary {
            transit_us: BTreeMap::new(),
            ..agent_summary()
        };
        let text = json_text(&unstamped).unwrap();
        let expected = concat!(
            r#"{"answer_us":{"count":999,"max_us":55.25,"mean_us":8.5,"p50_us":7.0,"#,
            r#""p999_us":31.0,"p99_us":20.0},"#,
            r#""blackbox":{"checkpoints":4,"dumps_fault":1,"dumps_request":0,"#,
            r#""dumps_suppressed":0,"records":1000,"records_lost_in_copy":0,"#,
            r#""ticks_skipped":0},"#,
            r#""counters":{"command_not_addressed":0,"command_replayed":0,"commands":999,"#,
            r#""interaction_ignored":0,"interaction_replayed":0,"#,
            r#""interaction_stale_steps":0,"interaction_wrong_joint":0,"interactions":0,"#,
            r#""rate_limited_steps":0,"resets_accepted":0,"resets_refused":0,"#,
            r#""samples":1000,"sensor_rejected_not_finite":0,"sensor_replayed":0,"#,
            r#""sensor_wrong_joint":0,"setpoint_ignored_local_profile":0,"#,
            r#""setpoint_not_finite":0,"setpoint_replayed":0,"setpoint_wrong_joint":0,"#,
            r#""setpoints":0,"torque_limited_steps":0},"#,
            r#""faults":{"EStop":1,"StaleSensor":0},"faults_latched":["EStop"],"#,
            r#""joint":"J2","samples":1000,"#,
            r#""shell":{"command_decode_errors":0,"command_put_errors":0,"commands_put":0,"#,
            r#""interaction_decode_errors":0,"queue_full":0,"sensor_decode_errors":1,"#,
            r#""sensor_skipped_late":0,"#,
            r#""sensor_stepped_late":2,"setpoint_decode_errors":0,"#,
            r#""state_put_errors":0,"states_put":0,"status_put_errors":0},"#,
            r#""status":"protective-stop","#,
            r#""timing":{"late_count":2,"missed_count":3,"period_jitter_max_us":40.0,"#,
            r#""period_jitter_p99_us":12.5}}"#
        );
        assert_eq!(text, expected);
    }

    /// The dump outcomes as the agent answered them when they were `json!` values: the
    /// same keys, sorted, and each shape reads back as itself.
    #[test]
    fn the_dump_outcomes_are_pinned() {
        let written = DumpOutcome::Written(DumpWritten {
            joint: "J1".parse().unwrap(),
            file: "/tmp/bb/blackbox-J1-1700000000000-001-fault.rxbb".into(),
            reason: "fault".into(),
            trigger_faults: vec!["StaleSensor".into()],
            records: 6000,
            first_index: 120,
            trigger_index: 6100,
            checkpoints: 3,
            bytes: 480_512,
            write_ms: 2.5,
        });
        let text = json_text(&written).unwrap();
        assert_eq!(
            text,
            concat!(
                r#"{"bytes":480512,"checkpoints":3,"#,
                r#""file":"/tmp/bb/blackbox-J1-1700000000000-001-fault.rxbb","#,
                r#""first_index":120,"joint":"J1","reason":"fault","records":6000,"#,
                r#""trigger_faults":["StaleSensor"],"trigger_index":6100,"write_ms":2.5}"#
            )
        );
        let back: DumpOutcome = serde_json::from_str(&text).unwrap();
        assert_eq!(back, written);
        assert_eq!(back.error(), None);

        let failed = DumpOutcome::Failed(DumpFailed {
            error: "writing /tmp/bb/x.rxbb: No space left on device".into(),
            joint: Some("J2".parse().unwrap()),
            reason: Some("request".into()),
        });
        let text = json_text(&failed).unwrap();
        assert_eq!(
            text,
            r#"{"error":"writing /tmp/bb/x.rxbb: No space left on device","joint":"J2","reason":"request"}"#
        );
        let back: DumpOutcome = serde_json::from_str(&text).unwrap();
        assert_eq!(back, failed);
        assert_eq!(
            back.error(),
            Some("writing /tmp/bb/x.rxbb: No space left on device")
        );

        let none = DumpOutcome::failed("no dump written within 5000 ms".into());
        let text = json_text(&none).unwrap();
        assert_eq!(text, r#"{"error":"no dump written within 5000 ms"}"#);
        assert_eq!(serde_json::from_str::<DumpOutcome>(&text).unwrap(), none);
    }

    #[test]
    fn json_text_sorts_keys_as_the_json_documents_did() {
        let text = json_text(&DecodeErrors::default()).unwrap();
        assert_eq!(
            text,
            r#"{"command":0,"interaction":0,"sensor":0,"setpoint":0}"#
        );
    }
}
