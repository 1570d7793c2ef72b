//! The supervisor's status and info documents and its answer to an operator request.
//!
//! - [`SupervisorStatus`]: published on `<p>/supervisor/status` (10 Hz) and answered on
//!   `<p>/supervisor/info` ([`SupervisorInfo`] is the same document).
//! - [`OperatorReply`]: the answer on `<p>/supervisor/operator`.
//! - [`SupervisorSummary`]: the line `supervisor run --summary` prints at exit, the last
//!   status with the process's counters ([`SupervisorShellCounters`]) under `"shell"`.
//!
//! Field names and values are part of the interface (docs/monitoring.md, `supervisor
//! watch`, the system tests). The supervisor writes these documents through a
//! `serde_json::Value`, whose keys are sorted, so the text is the same whatever the field
//! order here; the order below is the reading order.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::joint::JointId;
use crate::pacing::Pacing;

/// The supervisor's mode (docs/architecture.md has the state machine).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SupervisorMode {
    Waiting,
    Running,
    ProtectiveStop,
    EStop,
    Resetting,
}

impl SupervisorMode {
    /// The name in every document and log line (the serde name).
    pub const fn name(self) -> &'static str {
        match self {
            SupervisorMode::Waiting => "waiting",
            SupervisorMode::Running => "running",
            SupervisorMode::ProtectiveStop => "protective-stop",
            SupervisorMode::EStop => "e-stop",
            SupervisorMode::Resetting => "resetting",
        }
    }
}

/// What the supervisor counted since it started.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SupervisorCounters {
    pub steps: u64,
    pub states: u64,
    pub states_replayed: u64,
    pub states_unknown_joint: u64,
    pub setpoints: u64,
    pub commands: u64,
    pub limit_events: u64,
    pub exercise_changes: u64,
    pub operator_refused: u64,
    /// Stops sent again to a joint whose report did not show it.
    pub stops_resent: u64,
}

/// Why the supervisor stopped the arm, as the documents carry it (`"cause"` names the
/// kind; the other fields are the kind's).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "cause", rename_all = "kebab-case")]
pub enum StopCause {
    JointLost { joint: JointId, how: String },
    PlantLost,
    JointFault { joint: JointId, faults: String },
    Operator,
    EStop,
}

/// One detection: a stop's cause, when it was seen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectionRecord {
    #[serde(flatten)]
    pub cause: StopCause,
    /// Wall-clock time from the lost party's last report to the stop command, ms.
    pub silence_ms: Option<f64>,
    /// Plant tick of the newest joint state when the stop was sent.
    pub tick: u64,
}

/// The patient's force at the contact point (from the agents' `tau_lg^`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PatientForce {
    /// The contact frame (`handle`, `forearm_cuff`, `upper_arm_cuff`).
    pub point: String,
    /// The estimate low-passed over `filter_s`, base frame.
    pub force_n: Option<[f64; 3]>,
    pub magnitude_n: Option<f64>,
    pub filter_s: f64,
    /// This step's least-squares estimate, unfiltered.
    pub force_raw_n: [f64; 3],
    /// How many of the three directions the joints can feel.
    pub observable_directions: usize,
    pub min_singular_value_m: f64,
    /// `|J^T F - tau_l^|`: what no force at this point explains.
    pub residual_nm: f64,
    /// The direction the joints cannot feel, when `observable_directions < 3`.
    pub unobservable_direction: Option<[f64; 3]>,
}

/// One joint as the supervisor sees it: its last report and the last setpoint sent.
/// `None` (JSON `null`) until the joint has reported or been sent a setpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointView {
    /// Neither its token gone nor silent.
    pub alive: bool,
    pub theta_l_rad: Option<f64>,
    /// The supervisor's low-passed difference of the reported angles.
    pub theta_l_dot_rad_per_s: f64,
    pub tau_s_nm: Option<f64>,
    pub tau_s_hat_nm: Option<f64>,
    pub tau_lg_hat_nm: Option<f64>,
    /// `tau_lg^ - tau_g(q)`: the patient's torque on this joint.
    pub tau_l_hat_nm: Option<f64>,
    pub tau_m_nm: Option<f64>,
    /// The last setpoint sent, as a sum and its interaction and gravity terms.
    pub tau_s_d_nm: Option<f64>,
    pub tau_l_d_nm: Option<f64>,
    pub tau_g_nm: Option<f64>,
    /// `tau_s^ - tau_s^D`.
    pub error_nm: Option<f64>,
    /// The envelope limits acting on the last setpoint (`wall`, `angle`, ...).
    pub limited: Vec<String>,
    pub limit_events: u64,
    pub faults_active: Option<String>,
    pub faults_latched: Option<String>,
    pub sensor_tick: Option<u64>,
    pub jitter_p99_us: Option<f64>,
    pub late: Option<u64>,
    pub missed: Option<u64>,
}

/// The supervisor's status, on `<p>/supervisor/status` and `<p>/supervisor/info`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SupervisorStatus {
    pub mode: SupervisorMode,
    pub pacing: Pacing,
    /// Plant time of the newest joint state.
    pub time_s: f64,
    /// The exercise's name (`transparent`, `joint-assist`, ...); `None` when stopped.
    pub exercise: Option<String>,
    /// A crossfade between exercises (or the start-up ramp) is in progress.
    pub ramping: bool,
    pub handle_force_limited: bool,
    /// `None` until every joint has reported.
    pub patient_force: Option<PatientForce>,
    /// The causes of the stop in force, as sentences; empty while running.
    pub causes: Vec<String>,
    /// Every detection since the start.
    pub detections: Vec<DetectionRecord>,
    pub plant_alive: bool,
    /// By joint name.
    pub joints: BTreeMap<String, JointView>,
    pub counters: SupervisorCounters,
    /// How the process's links are protected (`None`: not said, e.g. in memory).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub links: Option<crate::status::LinkSecurity>,
}

/// The answer on `<p>/supervisor/info`: the status document.
pub type SupervisorInfo = SupervisorStatus;

/// What the supervisor process (the shell around the node) counted: what it could not
/// send and the joint states it could not read.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SupervisorShellCounters {
    /// Puts zenoh refused plus messages or documents that could not be encoded.
    pub put_errors: u64,
    /// Joint states on `<p>/<J>/state` that did not decode.
    pub state_decode_errors: u64,
}

/// The one line `supervisor run --summary` prints at exit: the last status, its fields at
/// the top level, and the process's counters under `"shell"`. Written through a
/// `serde_json::Value` (keys sorted at every level), as the status is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SupervisorSummary {
    #[serde(flatten)]
    pub status: SupervisorStatus,
    pub shell: SupervisorShellCounters,
    /// Transit times by subscription key expression, publisher's put to this process's
    /// arrival, us (`--stamp-transit`; absent without it).
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub transit_us: std::collections::BTreeMap<String, crate::latency::LatencySummary>,
}

/// What an accepted operator request did.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct OperatorDone {
    /// A sentence for the operator.
    pub done: String,
    /// The mode after the request.
    pub mode: SupervisorMode,
}

/// The answer to an operator request: `{"ok": true, "result": {...}}` or
/// `{"ok": false, "error": "..."}`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct OperatorReply {
    pub ok: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub result: Option<OperatorDone>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

impl OperatorReply {
    /// The request was carried out.
    pub fn done(result: OperatorDone) -> Self {
        Self {
            ok: true,
            result: Some(result),
            error: None,
        }
    }

    /// The request was refused (or could not be read), for `error`.
    pub fn refused(error: String) -> Self {
        Self {
            ok: false,
            result: None,
            error: Some(error),
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use serde_json::{Value, json};

    fn j(name: &str) -> JointId {
        name.parse().unwrap()
    }

    fn sample_status() -> SupervisorStatus {
        let view = JointView {
            alive: true,
            theta_l_rad: Some(0.5),
            theta_l_dot_rad_per_s: 0.25,
            tau_s_nm: Some(10.0),
            tau_s_hat_nm: Some(10.25),
            tau_lg_hat_nm: Some(9.5),
            tau_l_hat_nm: Some(-1.0),
            tau_m_nm: Some(12.0),
            tau_s_d_nm: Some(10.5),
            tau_l_d_nm: Some(0.0),
            tau_g_nm: Some(10.5),
            error_nm: Some(-0.25),
            limited: vec!["wall".to_owned()],
            limit_events: 1,
            faults_active: Some("none".to_owned()),
            faults_latched: Some("ProtectiveStop".to_owned()),
            sensor_tick: Some(1500),
            jitter_p99_us: Some(40.0),
            late: Some(1),
            missed: Some(0),
        };
        let silent = JointView {
            alive: false,
            theta_l_rad: None,
            theta_l_dot_rad_per_s: 0.0,
            tau_s_nm: None,
            tau_s_hat_nm: None,
            tau_lg_hat_nm: None,
            tau_l_hat_nm: None,
            tau_m_nm: None,
            tau_s_d_nm: None,
            tau_l_d_nm: None,
            tau_g_nm: Some(0.0),
            error_nm: None,
            limited: Vec::new(),
            limit_events: 0,
            faults_active: None,
            faults_latched: None,
            sensor_tick: None,
            jitter_p99_us: None,
            late: None,
            missed: None,
        };
        SupervisorStatus {
            mode: SupervisorMode::ProtectiveStop,
            pacing: Pacing::RealTime,
            time_s: 1.5,
            exercise: None,
            ramping: false,
            handle_force_limited: false,
            patient_force: Some(PatientForce {
                point: "upper_arm_cuff".to_owned(),
                force_n: Some([1.0, -2.5, 0.0]),
                magnitude_n: Some(2.5),
                filter_s: 0.1,
                force_raw_n: [1.5, -2.0, 0.0],
                observable_directions: 2,
                min_singular_value_m: 0.0,
                residual_nm: 0.125,
                unobservable_direction: Some([0.0, 0.0, 1.0]),
            }),
            causes: vec!["joint agent J3 lost (liveliness token gone)".to_owned()],
            detections: vec![
                DetectionRecord {
                    cause: StopCause::JointLost {
                        joint: j("J3"),
                        how: "liveliness token gone".to_owned(),
                    },
                    silence_ms: Some(4.0),
                    tick: 1496,
                },
                DetectionRecord {
                    cause: StopCause::EStop,
                    silence_ms: None,
                    tick: 1500,
                },
            ],
            plant_alive: true,
            joints: BTreeMap::from([("J1".to_owned(), view), ("J3".to_owned(), silent)]),
            counters: SupervisorCounters {
                steps: 375,
                states: 1500,
                setpoints: 1500,
                commands: 2,
                ..SupervisorCounters::default()
            },
            links: None,
        }
    }

    /// The documented field names and shapes (docs/monitoring.md); a change here is an
    /// interface change, not a vector to update.
    #[test]
    fn the_status_document_has_the_documented_fields() {
        let got = serde_json::to_value(sample_status()).unwrap();
        let want = json!({
            "mode": "protective-stop", "pacing": "realtime", "time_s": 1.5,
            "exercise": null, "ramping": false, "handle_force_limited": false,
            "patient_force": {
                "point": "upper_arm_cuff", "force_n": [1.0, -2.5, 0.0], "magnitude_n": 2.5,
                "filter_s": 0.1, "force_raw_n": [1.5, -2.0, 0.0], "observable_directions": 2,
                "min_singular_value_m": 0.0, "residual_nm": 0.125,
                "unobservable_direction": [0.0, 0.0, 1.0]
            },
            "causes": ["joint agent J3 lost (liveliness token gone)"],
            "detections": [
                {"cause": "joint-lost", "joint": "J3", "how": "liveliness token gone",
                 "silence_ms": 4.0, "tick": 1496},
                {"cause": "e-stop", "silence_ms": null, "tick": 1500}
            ],
            "plant_alive": true,
            "joints": {
                "J1": {"alive": true, "theta_l_rad": 0.5, "theta_l_dot_rad_per_s": 0.25,
                       "tau_s_nm": 10.0, "tau_s_hat_nm": 10.25, "tau_lg_hat_nm": 9.5,
                       "tau_l_hat_nm": -1.0, "tau_m_nm": 12.0, "tau_s_d_nm": 10.5,
                       "tau_l_d_nm": 0.0, "tau_g_nm": 10.5, "error_nm": -0.25,
                       "limited": ["wall"], "limit_events": 1, "faults_active": "none",
                       "faults_latched": "ProtectiveStop", "sensor_tick": 1500,
                       "jitter_p99_us": 40.0, "late": 1, "missed": 0},
                "J3": {"alive": false, "theta_l_rad": null, "theta_l_dot_rad_per_s": 0.0,
                       "tau_s_nm": null, "tau_s_hat_nm": null, "tau_lg_hat_nm": null,
                       "tau_l_hat_nm": null, "tau_m_nm": null, "tau_s_d_nm": null,
                       "tau_l_d_nm": null, "tau_g_nm": 0.0, "error_nm": null,
                       "limited": [], "limit_events": 0, "faults_active": null,
                       "faults_latched": null, "sensor_tick": null, "jitter_p99_us": null,
                       "late": null, "missed": null}
            },
            "counters": {"steps": 375, "states": 1500, "states_replayed": 0,
                         "states_unknown_joint": 0, "setpoints": 1500, "commands": 2,
                         "limit_events": 0, "exercise_changes": 0, "operator_refused": 0,
                         "stops_resent": 0}
        });
        assert_eq!(got, want);
    }

    #[test]
    fn the_status_reads_back_as_written() {
        let status = sample_status();
        let text = serde_json::to_value(&status).unwrap().to_string();
        let back: SupervisorStatus = serde_json::from_str(&text).unwrap();
        assert_eq!(back, status);
    }

    /// The summary line's exact text: the status's fields at the top level and `"shell"`
    /// among them in key order, as `supervisor run --summary` has always printed it (the
    /// system tests and `exo-lab launch` read it).
    #[test]
    fn the_summary_line_is_the_status_with_the_shell_counters() {
        let summary = SupervisorSummary {
            status: sample_status(),
            shell: SupervisorShellCounters {
                put_errors: 3,
                state_decode_errors: 1,
            },
            transit_us: BTreeMap::new(),
        };
        let got = serde_json::to_value(&summary).unwrap();
        let mut want = serde_json::to_value(sample_status()).unwrap();
        want.as_object_mut().unwrap().insert(
            "shell".to_owned(),
            json!({"put_errors": 3, "state_decode_errors": 1}),
        );
        assert_eq!(got.to_string(), want.to_string());
        assert!(
            got.to_string().contains(
                r#""ramping":false,"shell":{"put_errors":3,"state_decode_errors":1},"time_s":1.5}"#
            ),
            "{got}"
        );
        let back: SupervisorSummary = serde_json::from_str(&got.to_string()).unwrap();
        assert_eq!(back, summary);
    }

    #[test]
    fn every_mode_has_its_documented_name() {
        for mode in [
            SupervisorMode::Waiting,
            SupervisorMode::Running,
            SupervisorMode::ProtectiveStop,
            SupervisorMode::EStop,
            SupervisorMode::Resetting,
        ] {
            assert_eq!(serde_json::to_value(mode).unwrap(), json!(mode.name()));
            let back: SupervisorMode = serde_json::from_value(json!(mode.name())).unwrap();
            assert_eq!(back, mode);
        }
    }

    /// The exact text tools parse (`supervisor estop` reads `ok`, `result.done`,
    /// `result.mode`, `error`); keys sorted, as the supervisor writes them.
    #[test]
    fn operator_replies_are_pinned() {
        let done = OperatorReply::done(OperatorDone {
            done: "e-stop sent to every joint".to_owned(),
            mode: SupervisorMode::EStop,
        });
        let text = serde_json::to_value(&done).unwrap().to_string();
        assert_eq!(
            text,
            r#"{"ok":true,"result":{"done":"e-stop sent to every joint","mode":"e-stop"}}"#
        );
        assert_eq!(serde_json::from_str::<OperatorReply>(&text).unwrap(), done);
        let refused = OperatorReply::refused("reset refused: the plant is not running".into());
        let text = serde_json::to_value(&refused).unwrap().to_string();
        assert_eq!(
            text,
            r#"{"error":"reset refused: the plant is not running","ok":false}"#
        );
        let back: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(back["ok"], json!(false));
        assert_eq!(
            serde_json::from_str::<OperatorReply>(&text).unwrap(),
            refused
        );
    }
}
