//! The plant's status and info documents: the status `sim-plant` publishes on
//! `<prefix>/plant/status`, the answer of its `<prefix>/plant/info` queryable and the
//! one-line summary it prints at exit with `--summary`. Serialize and Deserialize, so a
//! tool reads them as structs; field names and order are the JSON's (docs/monitoring.md
//! lists them), so a change here is an interface change. `sim_plant::status` builds them
//! from the run's bookkeeping.
//!
//! A joint's readings are NaN before its first sample (or in a diverged run); JSON has
//! no NaN, so `serde_json` writes them as `null`, and [`f64_or_nan`] reads that `null`
//! back as NaN, so a tool's typed read of a status does not fail on it.

use serde::{Deserialize, Deserializer, Serialize};

use crate::Pacing;
use crate::latency::LatencySummary;

/// Where the run is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RunState {
    WaitingForAgents,
    /// Real time: every agent (and the supervisor) is there; tick 0 follows once they
    /// have been for the plant's start settle time.
    Settling,
    Running,
    Finished,
}

/// Why the run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StopReason {
    /// `--duration` (or the scenario's) reached.
    Duration,
    /// `--max-ticks` reached.
    MaxTicks,
    /// SIGINT or SIGTERM.
    Signal,
}

/// Per-joint counts of the plant's command bookkeeping (`sim_plant::TickGate`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct JointCounters {
    /// Every command for this joint that was offered, whatever the verdict.
    pub commands: u64,
    /// Commands that became the held torque (accepted, or stale and applied).
    pub applied: u64,
    /// Lockstep: ticks stepped on the timeout without this joint's answer.
    pub misses: u64,
    /// Lockstep: answers that arrived after their tick was stepped (ignored).
    /// Real time: ticks whose answer had not arrived by the next deadline.
    pub late: u64,
    /// Answers that arrived after their tick was stepped, in either mode.
    pub stale: u64,
    pub duplicates: u64,
    pub ahead: u64,
    /// Newer answers to the held tick that replaced the held torque.
    pub revised: u64,
    /// Times the drive's watchdog zeroed the joint's torque (no fresh command for its
    /// ticks).
    #[serde(default)]
    pub watchdog_trips: u64,
}

impl JointCounters {
    /// Commands refused for this joint: duplicates and ahead-of-tick.
    pub const fn rejected(&self) -> u64 {
        self.duplicates + self.ahead
    }
}

/// Counts of the supervisor's part of the lockstep gate (`sim_plant::SupervisorGate`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct SupervisorCounters {
    /// Gated ticks opened.
    pub gated_ticks: u64,
    /// Gated ticks stepped with their acknowledgement.
    pub acknowledged: u64,
    /// Gated ticks stepped without it (timeout, or the supervisor gone).
    pub misses: u64,
    pub late: u64,
    pub duplicates: u64,
    pub ahead: u64,
    /// Ahead acknowledgements dropped because the gate kept as many as it holds.
    pub ahead_dropped: u64,
    pub ungated: u64,
    /// Payloads on the tick key the wire decoder refused.
    pub malformed: u64,
}

/// The supervisor gate in the plant's status and summary.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SupervisorReport {
    /// `--supervisor-every`.
    pub every_ticks: u64,
    /// Whether the supervisor's liveliness token is present now.
    pub alive: bool,
    /// The tick at which its token was first lost (the plant stopped waiting for it).
    pub lost_at_tick: Option<u64>,
    #[serde(flatten)]
    pub counters: SupervisorCounters,
}

/// Counts of commands that never reached a joint's slot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct InputCounters {
    /// Payloads the wire decode refused (bad version, joint, non-finite value, ...).
    pub undecodable: u64,
    /// Commands whose key names another joint than the message (a misrouted publisher).
    pub key_mismatch: u64,
    /// Commands dropped because the receive queue was full (the loop fell behind).
    pub queue_overflow: u64,
}

/// Reads a number, or `null` as NaN: the inverse of `serde_json` writing NaN as `null`
/// (for `#[serde(deserialize_with = "f64_or_nan")]` on a reading that may be NaN).
pub fn f64_or_nan<'de, D: Deserializer<'de>>(deserializer: D) -> Result<f64, D::Error> {
    Option::<f64>::deserialize(deserializer).map(|v| v.unwrap_or(f64::NAN))
}

/// One joint in the status and summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointReport {
    pub joint: String,
    /// Measured torque-sensor reading of the latest sample (NaN, `null` in JSON: no
    /// sample of this joint yet).
    #[serde(deserialize_with = "f64_or_nan")]
    pub tau_s_nm: f64,
    /// True link angle of the latest sample.
    #[serde(deserialize_with = "f64_or_nan")]
    pub theta_l_rad: f64,
    /// Motor torque applied over the last step (after saturation).
    #[serde(deserialize_with = "f64_or_nan")]
    pub tau_m_applied_nm: f64,
    #[serde(flatten)]
    pub counters: JointCounters,
    /// `duplicates + ahead`.
    pub rejected: u64,
    /// The drive's watchdog holds the joint's torque at zero now.
    #[serde(default)]
    pub watchdog_tripped: bool,
}

/// The published status (and the `status` part of the info answer).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlantStatus {
    pub state: RunState,
    pub scenario: String,
    pub mode: Pacing,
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
    /// How the process's links are protected (`None`: not said, e.g. in memory).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub links: Option<crate::status::LinkSecurity>,
}

/// The controller settings that are part of a scenario's definition, in the info answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControllerInfo {
    /// Local setpoint profile in the agent's text form; `None`: the agents follow the
    /// supervisor's setpoints.
    pub setpoint: Option<String>,
    /// Whether the controllers use the friction model.
    pub friction_model: bool,
    /// The link inertia the agents design for; `None`: each joint's configured one.
    pub design_jl_kg_m2: Option<f64>,
}

/// The answer of the `<prefix>/plant/info` queryable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlantInfo {
    pub scenario: String,
    pub description: String,
    pub joints: Vec<String>,
    pub actuators: Vec<String>,
    pub controller: ControllerInfo,
    pub period_s: f64,
    pub mode: Pacing,
    pub seed: u64,
    pub duration_s: f64,
    pub ticks_planned: u64,
    /// The drive's watchdog: ticks without a fresh command after which a joint's torque
    /// is zero.
    #[serde(default)]
    pub drive_watchdog_ticks: u64,
    pub status: PlantStatus,
}

/// The one line printed at exit with `--summary`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    pub scenario: String,
    pub mode: Pacing,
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
    /// Transit times by subscription key expression, publisher's put to this process's
    /// arrival, us (`--stamp-transit`; absent without it).
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub transit_us: std::collections::BTreeMap<String, LatencySummary>,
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
            transit_us: std::collections::BTreeMap::new(),
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn status() -> PlantStatus {
        PlantStatus {
            state: RunState::Running,
            scenario: String::from("fig7"),
            mode: Pacing::RealTime,
            period_s: 0.001,
            time_s: 0.5,
            tick: 500,
            ticks_planned: 1000,
            wall_s: 0.25,
            ticks_per_s: Some(2000.0),
            joints: vec![JointReport {
                joint: String::from("J1"),
                tau_s_nm: 1.5,
                theta_l_rad: -0.25,
                tau_m_applied_nm: 2.0,
                counters: JointCounters {
                    commands: 500,
                    applied: 499,
                    misses: 0,
                    late: 1,
                    stale: 1,
                    duplicates: 2,
                    ahead: 3,
                    revised: 4,
                    watchdog_trips: 11,
                },
                rejected: 5,
                watchdog_tripped: true,
            }],
            foreign_commands: 6,
            input: InputCounters {
                undecodable: 7,
                key_mismatch: 8,
                queue_overflow: 9,
            },
            loop_latency_us: LatencySummary {
                count: 499,
                mean_us: Some(120.5),
                p50_us: Some(110.0),
                p99_us: Some(300.0),
                p999_us: Some(900.0),
                max_us: Some(1200.25),
            },
            tick_lateness_us: Some(LatencySummary {
                count: 0,
                mean_us: None,
                p50_us: None,
                p99_us: None,
                p999_us: None,
                max_us: None,
            }),
            overruns: 10,
            supervisor: Some(SupervisorReport {
                every_ticks: 4,
                alive: true,
                lost_at_tick: None,
                counters: SupervisorCounters {
                    gated_ticks: 125,
                    acknowledged: 124,
                    misses: 1,
                    late: 2,
                    duplicates: 3,
                    ahead: 4,
                    ahead_dropped: 5,
                    ungated: 6,
                    malformed: 7,
                },
            }),
            links: Some(crate::status::LinkSecurity::Secured),
        }
    }

    /// The exact JSON of today's status, field order included: tools and tests read it,
    /// docs/monitoring.md documents it. A failing pin is an interface change.
    const STATUS_JSON: &str = concat!(
        r#"{"state":"running","scenario":"fig7","mode":"realtime","period_s":0.001,"#,
        r#""time_s":0.5,"tick":500,"ticks_planned":1000,"wall_s":0.25,"ticks_per_s":2000.0,"#,
        r#""joints":[{"joint":"J1","tau_s_nm":1.5,"theta_l_rad":-0.25,"tau_m_applied_nm":2.0,"#,
        r#""commands":500,"applied":499,"misses":0,"late":1,"stale":1,"duplicates":2,"#,
        r#""ahead":3,"revised":4,"watchdog_trips":11,"rejected":5,"watchdog_tripped":true}],"#,
        r#""foreign_commands":6,"undecodable":7,"#,
        r#""key_mismatch":8,"queue_overflow":9,"loop_latency_us":{"count":499,"#,
        r#""mean_us":120.5,"p50_us":110.0,"p99_us":300.0,"p999_us":900.0,"max_us":1200.25},"#,
        r#""tick_lateness_us":{"count":0,"mean_us":null,"p50_us":null,"p99_us":null,"#,
        r#""p999_us":null,"max_us":null},"overruns":10,"supervisor":{"every_ticks":4,"#,
        r#""alive":true,"lost_at_tick":null,"gated_ticks":125,"acknowledged":124,"#,
        r#""misses":1,"late":2,"duplicates":3,"ahead":4,"ahead_dropped":5,"ungated":6,"#,
        r#""malformed":7},"links":"secured"}"#
    );

    #[test]
    fn status_json_is_pinned_and_reads_back() {
        let status = status();
        let json = serde_json::to_string(&status).unwrap();
        assert_eq!(json, STATUS_JSON);
        let back: PlantStatus = serde_json::from_str(&json).unwrap();
        assert_eq!(back, status);

        let mut lockstep = status.clone();
        lockstep.mode = Pacing::Lockstep;
        lockstep.tick_lateness_us = None;
        lockstep.supervisor = None;
        lockstep.ticks_per_s = None;
        lockstep.links = None;
        let json = serde_json::to_string(&lockstep).unwrap();
        assert!(json.contains(r#""mode":"lockstep""#), "{json}");
        assert!(json.contains(r#""ticks_per_s":null"#), "{json}");
        assert!(json.contains(r#""tick_lateness_us":null"#), "{json}");
        assert!(
            json.ends_with(r#""overruns":10,"supervisor":null}"#),
            "{json}"
        );
        assert_eq!(
            serde_json::from_str::<PlantStatus>(&json).unwrap(),
            lockstep
        );
    }

    /// A joint with no sample yet reports NaN, written `null`: the status still reads,
    /// with NaN back.
    #[test]
    fn a_nan_reading_is_written_null_and_read_back_as_nan() {
        let mut status = status();
        status.joints[0].tau_s_nm = f64::NAN;
        let json = serde_json::to_string(&status).unwrap();
        assert!(json.contains(r#""tau_s_nm":null"#), "{json}");
        let back: PlantStatus = serde_json::from_str(&json).unwrap();
        assert!(back.joints[0].tau_s_nm.is_nan());
        assert_eq!(back.joints[0].theta_l_rad, -0.25);
        let text = json.replace(r#""tau_s_nm":null"#, r#""tau_s_nm":"x""#);
        assert!(serde_json::from_str::<PlantStatus>(&text).is_err());
    }

    #[test]
    fn info_and_summary_json_are_pinned_and_read_back() {
        let info = PlantInfo {
            scenario: String::from("fig7"),
            description: String::from("the rig"),
            joints: vec![String::from("J1")],
            actuators: vec![String::from("ag1")],
            controller: ControllerInfo {
                setpoint: Some(String::from("paper")),
                friction_model: false,
                design_jl_kg_m2: Some(0.7),
            },
            period_s: 0.001,
            mode: Pacing::Lockstep,
            seed: 1,
            duration_s: 1.0,
            ticks_planned: 1000,
            drive_watchdog_ticks: 10,
            status: status(),
        };
        let json = serde_json::to_string(&info).unwrap();
        let head = concat!(
            r#"{"scenario":"fig7","description":"the rig","joints":["J1"],"#,
            r#""actuators":["ag1"],"controller":{"setpoint":"paper","friction_model":false,"#,
            r#""design_jl_kg_m2":0.7},"period_s":0.001,"mode":"lockstep","seed":1,"#,
            r#""duration_s":1.0,"ticks_planned":1000,"drive_watchdog_ticks":10,"status":"#
        );
        assert_eq!(json, format!("{head}{STATUS_JSON}}}"));
        assert_eq!(serde_json::from_str::<PlantInfo>(&json).unwrap(), info);

        let summary = RunSummary::from_status(status(), 3, StopReason::MaxTicks, Some(500));
        let json = serde_json::to_string(&summary).unwrap();
        let expected = concat!(
            r#"{"scenario":"fig7","mode":"realtime","seed":3,"period_s":0.001,"#,
            r#""stop":"max-ticks","ticks":500,"duration_s":0.5,"wall_s":0.25,"#,
            r#""ticks_per_s":2000.0,"joints":[{"joint":"J1","tau_s_nm":1.5,"#,
            r#""theta_l_rad":-0.25,"tau_m_applied_nm":2.0,"commands":500,"applied":499,"#,
            r#""misses":0,"late":1,"stale":1,"duplicates":2,"ahead":3,"revised":4,"#,
            r#""watchdog_trips":11,"rejected":5,"watchdog_tripped":true}],"#,
            r#""foreign_commands":6,"undecodable":7,"key_mismatch":8,"#,
            r#""queue_overflow":9,"loop_latency_us":{"count":499,"mean_us":120.5,"#,
            r#""p50_us":110.0,"p99_us":300.0,"p999_us":900.0,"max_us":1200.25},"#,
            r#""tick_lateness_us":{"count":0,"mean_us":null,"p50_us":null,"p99_us":null,"#,
            r#""p999_us":null,"max_us":null},"overruns":10,"supervisor":{"every_ticks":4,"#,
            r#""alive":true,"lost_at_tick":null,"gated_ticks":125,"acknowledged":124,"#,
            r#""misses":1,"late":2,"duplicates":3,"ahead":4,"ahead_dropped":5,"ungated":6,"#,
            r#""malformed":7},"trace_rows":500}"#
        );
        assert_eq!(json, expected);
        assert_eq!(serde_json::from_str::<RunSummary>(&json).unwrap(), summary);
        for (stop, name) in [
            (StopReason::Duration, "duration"),
            (StopReason::MaxTicks, "max-ticks"),
            (StopReason::Signal, "signal"),
        ] {
            assert_eq!(serde_json::to_value(stop).unwrap(), name);
        }
        for (state, name) in [
            (RunState::WaitingForAgents, "waiting-for-agents"),
            (RunState::Settling, "settling"),
            (RunState::Running, "running"),
            (RunState::Finished, "finished"),
        ] {
            assert_eq!(serde_json::to_value(state).unwrap(), name);
        }
    }
}
