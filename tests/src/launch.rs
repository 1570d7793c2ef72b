//! `exo-lab launch`: starts sim-plant and the joint-agents of a scenario as real processes
//! on this machine (peer mode on loopback, no router), shows what they do while they run,
//! stops them, and summarises. The pure parts live here (tracking statistics from the
//! agents' state reports, the status line, the `--json` report [`LaunchReport`]); the
//! process handling is in the binary.

use std::collections::BTreeMap;

use protocol::JointId;
use protocol::agent_to_supervisor::JointState;
use protocol::status::agent::AgentSummary;
use protocol::status::plant::RunSummary;
use protocol::status::supervisor::SupervisorStatus;
use serde::{Deserialize, Serialize};

/// Tracking figures of one joint, from its agent's state reports.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct JointTracking {
    pub reports: u64,
    /// Reports counted in the error figures (after the warm-up, while running).
    pub counted: u64,
    pub max_abs_error_nm: f64,
    sum_error2: f64,
    pub peak_motor_torque_nm: f64,
    pub last: Option<LastState>,
    /// Names of every fault seen latched.
    pub faults_seen: Vec<String>,
    pub worst_jitter_p99_us: f64,
    pub late: u64,
    pub missed: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LastState {
    pub tick: u64,
    pub tau_s_nm: f64,
    pub tau_s_d_nm: f64,
    pub tau_m_nm: f64,
    pub theta_l_rad: f64,
    pub tau_lg_hat_nm: f64,
}

impl JointTracking {
    /// The rms tracking error over the counted reports; `None` until one is counted (the
    /// warm-up, or a run that faulted from the start).
    pub fn rms_error_nm(&self) -> Option<f64> {
        (self.counted > 0).then(|| (self.sum_error2 / self.counted as f64).sqrt())
    }
}

/// `value` with `precision` decimals, or `-` while there is none, right-aligned in
/// `width` so the live columns stay put.
pub fn figure(value: Option<f64>, width: usize, precision: usize) -> String {
    match value {
        Some(v) if v.is_finite() => format!("{v:>width$.precision$}"),
        _ => format!("{:>width$}", "-"),
    }
}

/// Per-joint tracking over a run.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Tracking {
    pub period_s: f64,
    pub warmup_s: f64,
    pub joints: BTreeMap<String, JointTracking>,
}

impl Tracking {
    pub fn new(period_s: f64, warmup_s: f64, joints: &[JointId]) -> Self {
        Self {
            period_s,
            warmup_s,
            joints: joints
                .iter()
                .map(|j| (j.to_string(), JointTracking::default()))
                .collect(),
        }
    }

    /// Takes one state report. The error is the measured sensor torque against the
    /// setpoint in use; reports during a fault or before the warm-up are not counted.
    pub fn add(&mut self, state: &JointState) {
        let Some(t) = self.joints.get_mut(&state.joint.to_string()) else {
            return;
        };
        t.reports += 1;
        let tau_s_d = state.tau_l_d_nm + state.tau_g_nm;
        t.last = Some(LastState {
            tick: state.sensor_tick,
            tau_s_nm: state.tau_s_nm,
            tau_s_d_nm: tau_s_d,
            tau_m_nm: state.tau_m_nm,
            theta_l_rad: state.theta_l_rad,
            tau_lg_hat_nm: state.tau_lg_hat_nm,
        });
        for name in state.faults_latched.names() {
            if !t.faults_seen.iter().any(|n| n == name) {
                t.faults_seen.push(name.to_owned());
            }
        }
        t.peak_motor_torque_nm = t.peak_motor_torque_nm.max(state.tau_m_nm.abs());
        t.worst_jitter_p99_us = t.worst_jitter_p99_us.max(state.timing.period_jitter_p99_us);
        t.late = t.late.max(state.timing.late_count);
        t.missed = t.missed.max(state.timing.missed_count);
        let time_s = state.sensor_tick as f64 * self.period_s;
        if time_s >= self.warmup_s && state.faults_latched.is_empty() {
            let e = state.tau_s_nm - tau_s_d;
            t.counted += 1;
            t.max_abs_error_nm = t.max_abs_error_nm.max(e.abs());
            t.sum_error2 += e * e;
        }
    }

    /// One line per joint for the live view.
    pub fn lines(&self) -> Vec<String> {
        self.joints
            .iter()
            .map(|(name, t)| match t.last {
                Some(l) => format!(
                    "{name}  t {:7.2} s  tau_s {:8.2}  tau_s^D {:8.2}  err {:+7.3}  tau_m {:8.2}  theta_l {:+7.1} deg  tau_lg^ {:+7.2}  rms err {}  faults [{}]  jitter p99 {:.0} us",
                    l.tick as f64 * self.period_s,
                    l.tau_s_nm,
                    l.tau_s_d_nm,
                    l.tau_s_nm - l.tau_s_d_nm,
                    l.tau_m_nm,
                    l.theta_l_rad.to_degrees(),
                    l.tau_lg_hat_nm,
                    figure(t.rms_error_nm(), 6, 3),
                    t.faults_seen.join(","),
                    t.worst_jitter_p99_us,
                ),
                None => format!("{name}  (no state yet)"),
            })
            .collect()
    }
}

/// One line of the supervisor's status: mode, exercise, causes, limits in force.
pub fn supervisor_line(status: &SupervisorStatus) -> String {
    let limited: Vec<String> = status
        .joints
        .iter()
        .filter(|(_, j)| !j.limited.is_empty())
        .map(|(name, j)| format!("{name} {}", j.limited.join("+")))
        .collect();
    format!(
        "supervisor: {} | exercise {} | t {:.2} s | limits [{}]{}",
        status.mode.name(),
        status.exercise.as_deref().unwrap_or("-"),
        status.time_s,
        limited.join(", "),
        if status.causes.is_empty() {
            String::new()
        } else {
            format!(" | stopped: {}", status.causes.join("; "))
        }
    )
}

/// The plant's summary as a table a person reads (`--json` keeps the whole document).
pub fn plant_summary_lines(plant: &RunSummary) -> Vec<String> {
    let latency = &plant.loop_latency_us;
    let mut lines = vec![
        format!(
            "sim-plant: {} {}, {} ticks ({:.1} s simulated) in {:.1} s, stopped by {:?}",
            plant.scenario, plant.mode, plant.ticks, plant.duration_s, plant.wall_s, plant.stop
        ),
        format!(
            "sim-plant: loop latency p50 {} p99 {} p99.9 {} max {} us over {} commands; {} overruns",
            figure(latency.p50_us, 0, 0),
            figure(latency.p99_us, 0, 0),
            figure(latency.p999_us, 0, 0),
            figure(latency.max_us, 0, 0),
            latency.count,
            plant.overruns
        ),
        "sim-plant: joint  commands  applied  late  misses  stale  rejected  watchdog".to_owned(),
    ];
    for j in &plant.joints {
        lines.push(format!(
            "sim-plant: {:<5}  {:>8}  {:>7}  {:>4}  {:>6}  {:>5}  {:>8}  {:>8}",
            j.joint,
            j.counters.commands,
            j.counters.applied,
            j.counters.late,
            j.counters.misses,
            j.counters.stale,
            j.rejected,
            j.counters.watchdog_trips
        ));
    }
    lines
}

/// Each process's `--summary` line in the `--json` report, as its document: `None`
/// (`null`) when the process printed none that reads.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LaunchSummaries {
    #[serde(rename = "sim-plant")]
    pub plant: Option<RunSummary>,
    pub supervisor: Option<SupervisorStatus>,
    /// By joint name (`J1`, ...).
    #[serde(flatten)]
    pub agents: BTreeMap<String, Option<AgentSummary>>,
}

/// `exo-lab launch --json`: the run's tracking, every process's summary and why the run
/// failed, if it did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LaunchReport {
    pub scenario: String,
    pub duration_s: f64,
    pub tracking: Tracking,
    pub summaries: LaunchSummaries,
    pub failure: Option<String>,
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use protocol::Faults;
    use protocol::agent_to_supervisor::LoopTiming;
    use protocol::latency::LatencySummary;
    use protocol::status::plant::{InputCounters, JointCounters, JointReport, StopReason};

    fn state(tick: u64, tau_s: f64, setpoint: f64, faults: Faults) -> JointState {
        JointState {
            joint: JointId::new(1).unwrap(),
            seq: tick,
            timestamp_ns: 0,
            sensor_seq: tick,
            sensor_tick: tick,
            setpoint_seq: None,
            theta_l_rad: 0.0,
            tau_s_nm: tau_s,
            tau_s_hat_nm: tau_s,
            tau_s_dot_hat_nm_per_s: 0.0,
            tau_lg_hat_nm: 0.0,
            tau_l_d_nm: setpoint,
            tau_g_nm: 0.0,
            tau_m_nm: -setpoint,
            faults_active: faults,
            faults_latched: faults,
            timing: LoopTiming::default(),
        }
    }

    fn joint_report(name: &str, tau_s_nm: f64) -> JointReport {
        JointReport {
            joint: name.to_owned(),
            tau_s_nm,
            theta_l_rad: 0.0,
            tau_m_applied_nm: 0.0,
            counters: JointCounters::default(),
            rejected: 0,
            watchdog_tripped: false,
        }
    }

    fn loop_latency() -> LatencySummary {
        LatencySummary {
            count: 4,
            mean_us: Some(400.0),
            p50_us: Some(310.0),
            p99_us: Some(1200.0),
            p999_us: None,
            max_us: Some(3100.0),
        }
    }

    /// A real-time run of 4 ticks of 0.5 s, with no joints.
    fn plant_summary() -> RunSummary {
        RunSummary {
            scenario: "arm-hold".to_owned(),
            mode: protocol::Pacing::RealTime,
            seed: 1,
            period_s: 0.5,
            stop: StopReason::Duration,
            ticks: 4,
            duration_s: 2.0,
            wall_s: 2.0,
            ticks_per_s: Some(2.0),
            joints: Vec::new(),
            foreign_commands: 0,
            input: InputCounters::default(),
            loop_latency_us: loop_latency(),
            tick_lateness_us: None,
            overruns: 0,
            supervisor: None,
            trace_rows: None,
            transit_us: std::collections::BTreeMap::new(),
        }
    }

    #[test]
    fn the_plants_summary_is_a_table_with_a_dash_for_what_was_not_measured() {
        let joint = |name: &str, commands: u64| JointReport {
            counters: JointCounters {
                commands,
                applied: commands,
                late: 2,
                stale: 1,
                watchdog_trips: u64::from(name == "J2"),
                ..JointCounters::default()
            },
            ..joint_report(name, 0.0)
        };
        let summary = RunSummary {
            ticks: 10000,
            duration_s: 10.0,
            wall_s: 10.02,
            ticks_per_s: Some(998.0),
            joints: vec![joint("J1", 9990), joint("J2", 9985)],
            loop_latency_us: LatencySummary {
                count: 19975,
                ..loop_latency()
            },
            overruns: 3,
            ..plant_summary()
        };
        let lines = plant_summary_lines(&summary);
        assert_eq!(
            lines[1],
            "sim-plant: loop latency p50 310 p99 1200 p99.9 - max 3100 us over 19975 commands; 3 overruns"
        );
        assert_eq!(
            lines.len(),
            3 + 2,
            "two lines, the header, one row per joint"
        );
        assert_eq!(
            lines[3],
            "sim-plant: J1         9990     9990     2       0      1         0         0"
        );
        assert!(lines[4].ends_with("         1"), "{}", lines[4]);
        assert!(
            lines.iter().all(|l| !l.contains('{')),
            "no JSON: {lines:#?}"
        );
    }

    #[test]
    fn a_figure_that_does_not_exist_yet_shows_as_a_dash() {
        let j1 = JointId::new(1).unwrap();
        let mut t = Tracking::new(1e-3, 1.0, &[j1]);
        assert_eq!(t.lines(), vec!["J1  (no state yet)".to_owned()]);
        t.add(&state(10, 5.0, 0.0, Faults::NONE)); // warm-up: no error figure yet
        assert_eq!(t.joints["J1"].rms_error_nm(), None);
        let line = &t.lines()[0];
        assert!(line.contains("rms err      -  "), "{line}");
        assert!(!line.contains("NaN"), "{line}");
        t.add(&state(1500, 1.5, 1.0, Faults::NONE));
        let line = &t.lines()[0];
        assert!(line.contains("rms err  0.500  "), "{line}");
        assert_eq!(figure(Some(f64::NAN), 4, 1), "   -");
    }

    #[test]
    fn counts_errors_after_warmup_and_outside_faults() {
        let j1 = JointId::new(1).unwrap();
        let mut t = Tracking::new(1e-3, 1.0, &[j1]);
        t.add(&state(10, 5.0, 0.0, Faults::NONE)); // warm-up: not counted
        t.add(&state(1500, 1.5, 1.0, Faults::NONE));
        t.add(&state(1600, 0.5, 1.0, Faults::NONE));
        t.add(&state(1700, 50.0, 1.0, Faults::E_STOP)); // fault: not counted
        let j = &t.joints["J1"];
        assert_eq!(j.reports, 4);
        assert_eq!(j.counted, 2);
        assert!((j.max_abs_error_nm - 0.5).abs() < 1e-12);
        assert!((j.rms_error_nm().unwrap() - 0.5).abs() < 1e-12);
        assert_eq!(j.faults_seen, vec!["EStop".to_owned()]);
        assert_eq!(t.lines().len(), 1);
    }

    /// `exo-lab launch --json` reads back as its report, a process without a summary
    /// included (`null`).
    #[test]
    fn the_launch_report_reads_back() {
        let j1 = JointId::new(1).unwrap();
        let mut tracking = Tracking::new(1e-3, 1.0, &[j1]);
        tracking.add(&state(1500, 1.5, 1.0, Faults::NONE));
        // J1 has no sample: its reading is NaN, `null` in the JSON.
        let plant = RunSummary {
            joints: vec![JointReport {
                counters: JointCounters {
                    commands: 4,
                    applied: 4,
                    ..JointCounters::default()
                },
                ..joint_report("J1", f64::NAN)
            }],
            ..plant_summary()
        };
        let report = LaunchReport {
            scenario: "arm-hold".to_owned(),
            duration_s: 2.0,
            tracking,
            summaries: LaunchSummaries {
                plant: Some(plant),
                supervisor: None,
                agents: [("J1".to_owned(), None)].into(),
            },
            failure: None,
        };
        let text = serde_json::to_value(&report).unwrap().to_string();
        assert!(
            text.contains(r#""summaries":{"J1":null,"sim-plant":{"#),
            "{text}"
        );
        let back: LaunchReport = serde_json::from_str(&text).unwrap();
        // The plant's NaN reading (no sample) reads back as NaN, which is not equal to
        // itself: compared apart.
        let nan = |r: &LaunchReport| r.summaries.plant.as_ref().map(|p| p.joints[0].tau_s_nm);
        assert!(nan(&back).is_some_and(f64::is_nan));
        let without_nan = |mut r: LaunchReport| {
            if let Some(p) = r.summaries.plant.as_mut() {
                p.joints[0].tau_s_nm = 0.0;
            }
            r
        };
        assert_eq!(without_nan(back), without_nan(report));
    }
}
