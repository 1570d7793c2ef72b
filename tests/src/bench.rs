//! `exo-lab bench-loop`: the pure parts of the loop benchmark. Parsing what `/proc` says
//! about a process (CPU time, resident memory) and the machine (load average), the
//! configuration with N joints the benchmark runs, the echo payloads of the floor and
//! baseline round trips, and the report. The processes, clocks and sockets are in the
//! binary (`tests/src/bin/exo-lab/bench_cmd.rs`).

use std::collections::BTreeMap;

use protocol::status::agent::AgentSummary;
use protocol::status::plant::RunSummary;
use protocol::{JointConfig, JointId, LoopTiming, MotorCommand, SensorSample, SystemConfig};
use serde::{Deserialize, Serialize};
use sim_plant::LatencySummary;
use thiserror::Error;

use crate::floor::TopologyFloor;

/// What can go wrong in the pure parts.
#[derive(Debug, Error, PartialEq)]
pub enum BenchError {
    #[error("cannot parse {what}: {reason}")]
    Parse { what: &'static str, reason: String },
    #[error("--joints {0}: must be 1 ..= {max}", max = JointId::MAX)]
    Joints(usize),
    #[error("the configuration has no actuator {0:?} for the benchmark's joints")]
    NoActuator(String),
    #[error("encoding a reference message: {0}")]
    Encode(String),
}

fn parse_error(what: &'static str, reason: impl Into<String>) -> BenchError {
    BenchError::Parse {
        what,
        reason: reason.into(),
    }
}

/// CPU time a process has used, in clock ticks (`/proc/PID/stat` fields 14 and 15).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct CpuTicks {
    pub user_ticks: u64,
    pub system_ticks: u64,
}

impl CpuTicks {
    pub fn total_ticks(self) -> u64 {
        self.user_ticks + self.system_ticks
    }
}

/// Parses `/proc/PID/stat`. The command name (field 2) is in parentheses and may hold
/// spaces and parentheses itself, so the fields are counted from the last `)`.
pub fn parse_proc_stat(text: &str) -> Result<CpuTicks, BenchError> {
    const WHAT: &str = "/proc/PID/stat";
    let close = text
        .rfind(')')
        .ok_or_else(|| parse_error(WHAT, "no ')' after the command name"))?;
    // After ") ": field 3 (state) is index 0, so field 14 (utime) is index 11.
    let fields: Vec<&str> = text[close + 1..].split_whitespace().collect();
    let field = |index: usize, name: &str| -> Result<u64, BenchError> {
        fields
            .get(index)
            .ok_or_else(|| parse_error(WHAT, format!("no {name} field")))?
            .parse::<u64>()
            .map_err(|e| parse_error(WHAT, format!("{name}: {e}")))
    };
    Ok(CpuTicks {
        user_ticks: field(11, "utime")?,
        system_ticks: field(12, "stime")?,
    })
}

/// Resident memory of a process, KiB (`/proc/PID/status`: `VmRSS` now, `VmHWM` its peak).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct Memory {
    pub rss_kib: u64,
    pub hwm_kib: u64,
}

/// Parses `VmRSS` and `VmHWM` out of `/proc/PID/status` (`VmRSS:\t  1234 kB`).
pub fn parse_proc_status_memory(text: &str) -> Result<Memory, BenchError> {
    const WHAT: &str = "/proc/PID/status";
    let value = |key: &str| -> Result<u64, BenchError> {
        let line = text
            .lines()
            .find_map(|l| l.strip_prefix(key)?.strip_prefix(':'))
            .ok_or_else(|| parse_error(WHAT, format!("no {key} line")))?;
        let mut parts = line.split_whitespace();
        let number = parts
            .next()
            .ok_or_else(|| parse_error(WHAT, format!("{key} has no value")))?
            .parse::<u64>()
            .map_err(|e| parse_error(WHAT, format!("{key}: {e}")))?;
        match parts.next() {
            Some("kB") => Ok(number),
            other => Err(parse_error(
                WHAT,
                format!("{key}: unit {other:?}, expected kB"),
            )),
        }
    };
    Ok(Memory {
        rss_kib: value("VmRSS")?,
        hwm_kib: value("VmHWM")?,
    })
}

/// The machine's load average (`/proc/loadavg`): runnable tasks over 1, 5 and 15 minutes.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LoadAverage {
    pub one: f64,
    pub five: f64,
    pub fifteen: f64,
}

pub fn parse_loadavg(text: &str) -> Result<LoadAverage, BenchError> {
    const WHAT: &str = "/proc/loadavg";
    let mut fields = text.split_whitespace().map(|f| {
        f.parse::<f64>()
            .map_err(|e| parse_error(WHAT, format!("{f:?}: {e}")))
    });
    let mut next = || {
        fields
            .next()
            .unwrap_or_else(|| Err(parse_error(WHAT, "too short")))
    };
    Ok(LoadAverage {
        one: next()?,
        five: next()?,
        fifteen: next()?,
    })
}

/// CPU seconds per second of wall time between two readings of one process.
pub fn cpu_s_per_s(start: CpuTicks, end: CpuTicks, ticks_per_s: u64, wall_s: f64) -> Option<f64> {
    if ticks_per_s == 0 || wall_s.is_nan() || wall_s <= 0.0 {
        return None;
    }
    let used_ticks = end.total_ticks().checked_sub(start.total_ticks())?;
    Some(used_ticks as f64 / ticks_per_s as f64 / wall_s)
}

/// The actuator every benchmark joint uses (joints beyond the arm's four are copies of AG1).
pub const BENCH_ACTUATOR: &str = "ag1";

/// `base` with exactly the joints `J1 .. J<joints>`, every one on [`BENCH_ACTUATOR`] with
/// no design override (the `bench` scenario clamps the links, so the design inertia is
/// the actuator's rig link) and no envelope (no supervisor in the benchmark).
pub fn bench_config(base: &SystemConfig, joints: usize) -> Result<SystemConfig, BenchError> {
    if joints == 0 || joints > usize::from(JointId::MAX) {
        return Err(BenchError::Joints(joints));
    }
    if base.actuator(BENCH_ACTUATOR).is_err() {
        return Err(BenchError::NoActuator(BENCH_ACTUATOR.to_owned()));
    }
    let mut config = base.clone();
    config.joints = (0..joints)
        .filter_map(|i| JointId::from_index(i).ok())
        .map(|id| {
            (
                id.to_string(),
                JointConfig {
                    actuator: BENCH_ACTUATOR.to_owned(),
                    design_jl_kg_m2: None,
                    tuning: None,
                    envelope: None,
                    law: None,
                    shaping: None,
                    gain_schedule: None,
                },
            )
        })
        .collect();
    Ok(config)
}

/// Encoded sizes of the loop's two messages as they travel in a run (postcard varints
/// grow with the values, so representative values: a few seconds into a run at 1 kHz).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct PayloadBytes {
    pub sensor: usize,
    pub command: usize,
}

pub fn loop_payload_bytes() -> Result<PayloadBytes, BenchError> {
    let joint = JointId::new(1).map_err(|e| BenchError::Encode(e.to_string()))?;
    let sensor = SensorSample {
        joint,
        seq: 5_000,
        timestamp_ns: 5_000_123_456,
        tick: 5_000,
        tau_s_nm: 12.345,
        theta_m_rad: 0.1234,
        theta_m_dot_rad_per_s: 0.5,
        theta_l_rad: 0.1,
    };
    let command = MotorCommand {
        joint,
        seq: 5_000,
        timestamp_ns: 5_000_234_567,
        tau_m_nm: -23.4,
        sensor_seq: 5_000,
        sensor_tick: 5_000,
        sensor_timestamp_ns: 5_000_123_456,
    };
    let encode_len = |r: Result<Vec<u8>, protocol::WireError>| {
        r.map(|v| v.len())
            .map_err(|e| BenchError::Encode(e.to_string()))
    };
    Ok(PayloadBytes {
        sensor: encode_len(protocol::encode(&sensor))?,
        command: encode_len(protocol::encode(&command))?,
    })
}

/// Bytes that identify an echo message: its sequence number, little endian.
pub const ECHO_SEQ_BYTES: usize = 8;

/// Writes an echo message of `len` bytes (at least [`ECHO_SEQ_BYTES`]) carrying `seq`.
pub fn echo_message(seq: u64, len: usize, out: &mut Vec<u8>) {
    out.clear();
    out.extend_from_slice(&seq.to_le_bytes());
    out.resize(len.max(ECHO_SEQ_BYTES), 0xA5);
}

/// The sequence number an echo message carries.
pub fn echo_seq(bytes: &[u8]) -> Option<u64> {
    let head: [u8; ECHO_SEQ_BYTES] = bytes.get(..ECHO_SEQ_BYTES)?.try_into().ok()?;
    Some(u64::from_le_bytes(head))
}

/// The sequence number that tells an echo process to exit.
pub const ECHO_STOP_SEQ: u64 = u64::MAX;

/// Unicast transports a process's zenoh opened, and how many in low-latency mode (from
/// its debug log: zenoh reports the mode nowhere else).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TransportsOpened {
    pub opened: u64,
    pub lowlatency: u64,
}

/// The deployment's own figures (`exo-lab bench-loop --deployment`): on the exoskeleton
/// each agent reads its drive locally and Zenoh carries the setpoints, states and safety
/// commands between nodes. Measured in a run of the supervised arm of its own, every
/// process with `--stamp-transit`, then e-stops, then an agent killed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeploymentFigures {
    pub period_ms: f64,
    /// Supervisor's put to the agent's arrival, by joint (the agents' `transit_us`).
    pub setpoint_to_agent_us: BTreeMap<String, LatencySummary>,
    /// Agents' put to the supervisor's arrival, every joint (the supervisor's).
    pub state_to_supervisor_us: Option<LatencySummary>,
    /// Plant's sensor put to the agent's arrival, by joint.
    pub sensor_to_agent_us: BTreeMap<String, LatencySummary>,
    /// Agent's command put to the plant's arrival, every joint.
    pub command_to_plant_us: Option<LatencySummary>,
    /// Each e-stop trial: the operator's request sent to the moment every joint's
    /// applied motor torque (the plant's truth) read zero, ms; `None`: a joint still had
    /// torque after [`ESTOP_TIMEOUT_MS`].
    pub estop_to_torque_off_ms: Vec<Option<f64>>,
    pub estop_ms: TrialFigures,
    /// An agent killed (SIGKILL) to its liveliness token's going seen here (zenoh's
    /// detection of the dead process), ms.
    pub kill_to_token_gone_ms: Option<f64>,
    /// An agent killed (SIGKILL) to the supervisor's protective-stop command on the wire,
    /// ms; `None`: none within [`KILL_TIMEOUT_MS`].
    pub kill_to_stop_command_ms: Option<f64>,
    /// The agent killed to every other joint's state reporting its protective stop
    /// latched, ms (states come every 4 periods: an upper bound by up to that).
    pub kill_to_joints_stopped_ms: Option<f64>,
    /// [`Self::kill_to_joints_stopped_ms`] in control periods.
    pub kill_to_joints_stopped_periods: Option<f64>,
    /// The joint killed.
    pub killed: String,
}

impl DeploymentFigures {
    /// The human-readable summary.
    pub fn lines(&self) -> Vec<String> {
        let ms = |v: Option<f64>| v.map_or_else(|| String::from("-"), |v| format!("{v:.2}"));
        let fig = |f: &LatencySummary| Figures::from(*f).line();
        let mut lines = Vec::new();
        for (joint, f) in &self.setpoint_to_agent_us {
            lines.push(format!("deployment: setpoint to agent {joint}: {}", fig(f)));
        }
        if let Some(f) = &self.state_to_supervisor_us {
            lines.push(format!("deployment: state to supervisor: {}", fig(f)));
        }
        for (joint, f) in &self.sensor_to_agent_us {
            lines.push(format!("deployment: sensor to agent {joint}: {}", fig(f)));
        }
        if let Some(f) = &self.command_to_plant_us {
            lines.push(format!("deployment: command to plant: {}", fig(f)));
        }
        lines.push(format!(
            "deployment: e-stop to torque off on every joint: p50 {} / p99 {} / max {} ms over {} trials ({} timed out)",
            ms(self.estop_ms.p50),
            ms(self.estop_ms.p99),
            ms(self.estop_ms.max),
            self.estop_ms.trials,
            self.estop_ms.timed_out
        ));
        lines.push(format!(
            "deployment: {} killed to its token gone {} ms, to the supervisor's protective stop {} ms, to every other joint stopped {} ms ({} periods)",
            self.killed,
            ms(self.kill_to_token_gone_ms),
            ms(self.kill_to_stop_command_ms),
            ms(self.kill_to_joints_stopped_ms),
            ms(self.kill_to_joints_stopped_periods)
        ));
        lines
    }
}

/// The longest an e-stop trial waits for every joint's torque to read zero.
pub const ESTOP_TIMEOUT_MS: u64 = 1000;
/// The longest the kill trial waits for the protective stop.
pub const KILL_TIMEOUT_MS: u64 = 2000;

/// Figures over trials, ms (nearest rank; `None` without a measured trial).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct TrialFigures {
    pub trials: usize,
    /// Trials whose outcome did not come within their timeout.
    pub timed_out: usize,
    pub p50: Option<f64>,
    pub p99: Option<f64>,
    pub max: Option<f64>,
}

impl TrialFigures {
    pub fn of(trials: &[Option<f64>]) -> Self {
        let mut done: Vec<f64> = trials.iter().flatten().copied().collect();
        done.sort_by(f64::total_cmp);
        let rank = |q: f64| -> Option<f64> {
            if done.is_empty() {
                return None;
            }
            let index = ((q * done.len() as f64).ceil() as usize).clamp(1, done.len()) - 1;
            done.get(index).copied()
        };
        Self {
            trials: trials.len(),
            timed_out: trials.iter().filter(|t| t.is_none()).count(),
            p50: rank(0.5),
            p99: rank(0.99),
            max: done.last().copied(),
        }
    }
}

/// When every one of `joints` has shown an event matching `done` at or after
/// `from_ns`: the latest of their first matches (`None` while one has not). Events are
/// (arrival ns, joint, whether it matches), in any order.
pub fn every_joint_by(
    joints: &[JointId],
    events: &[(u64, JointId, bool)],
    from_ns: u64,
) -> Option<u64> {
    joints
        .iter()
        .map(|&joint| {
            events
                .iter()
                .filter(|(at, j, matches)| *j == joint && *matches && *at >= from_ns)
                .map(|(at, _, _)| *at)
                .min()
        })
        .try_fold(0u64, |latest, first| first.map(|f| latest.max(f)))
}

/// Latency figures in the report, microseconds (`None`: nothing was measured).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Figures {
    pub count: u64,
    pub mean: Option<f64>,
    pub p50: Option<f64>,
    pub p99: Option<f64>,
    pub p999: Option<f64>,
    pub max: Option<f64>,
}

impl Figures {
    /// `p50 ... / p99 ... / p99.9 ... / max ... us (N samples)`, `-` for what is not known.
    pub fn line(&self) -> String {
        let us = |v: Option<f64>| v.map_or_else(|| String::from("-"), |v| format!("{v:.0}"));
        format!(
            "p50 {} / p99 {} / p99.9 {} / max {} us ({} samples)",
            us(self.p50),
            us(self.p99),
            us(self.p999),
            us(self.max),
            self.count
        )
    }
}

impl From<LatencySummary> for Figures {
    fn from(s: LatencySummary) -> Self {
        Self {
            count: s.count,
            mean: s.mean_us,
            p50: s.p50_us,
            p99: s.p99_us,
            p999: s.p999_us,
            max: s.max_us,
        }
    }
}

/// `a / b` when both are known and `b` is positive.
pub fn ratio(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    match (a, b) {
        (Some(a), Some(b)) if b > 0.0 && a.is_finite() && b.is_finite() => Some(a / b),
        _ => None,
    }
}

/// One agent's figures at the end of the run, from its summary line and its status
/// reports during the run.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct AgentFigures {
    pub samples: u64,
    /// Arrival intervals over 1.5 periods, over the run.
    pub late_periods: u64,
    /// Samples that never arrived (gaps in the plant's ticks), over the run.
    pub missed_periods: u64,
    /// The worst of the agent's 1-2 s windows of arrival jitter seen during the run.
    pub jitter_p99_us: f64,
    pub jitter_max_us: f64,
    /// The agent's answer time (sample first seen to its command's put returned), from
    /// its summary's `answer_us`.
    pub answer_p50_us: Option<f64>,
    pub answer_p99_us: Option<f64>,
    pub answer_max_us: Option<f64>,
}

impl AgentFigures {
    /// Takes the `loop_timing` of an agent's status or the `timing` of its summary.
    pub fn take_timing(&mut self, timing: &LoopTiming) {
        let finite = |v: f64| if v.is_finite() { v } else { 0.0 };
        self.jitter_p99_us = self.jitter_p99_us.max(finite(timing.period_jitter_p99_us));
        self.jitter_max_us = self.jitter_max_us.max(finite(timing.period_jitter_max_us));
        self.late_periods = self.late_periods.max(timing.late_count);
        self.missed_periods = self.missed_periods.max(timing.missed_count);
    }

    /// Takes an agent's summary line (`joint-agent run --summary`).
    pub fn take_summary(&mut self, summary: &AgentSummary) {
        self.take_timing(&summary.core.timing);
        self.samples = self.samples.max(summary.core.samples);
        self.answer_p50_us = summary.answer_us.p50_us;
        self.answer_p99_us = summary.answer_us.p99_us;
        self.answer_max_us = summary.answer_us.max_us;
    }
}

/// What one process used over the measured window.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ProcessUse {
    pub cpu_s_per_s: Option<f64>,
    pub rss_kib: Option<u64>,
    pub hwm_kib: Option<u64>,
}

/// Everything [`BenchReport::build`] reads.
#[derive(Debug, Clone)]
pub struct ReportInputs {
    pub joints: usize,
    pub rate_hz: f64,
    pub duration_s: f64,
    pub baseline_duration_s: f64,
    pub payload: PayloadBytes,
    /// The plant's summary line (`sim-plant run --summary`).
    pub plant_summary: RunSummary,
    pub agents: BTreeMap<String, AgentFigures>,
    /// By process name: `sim-plant`, `J1`, ...
    pub processes: BTreeMap<String, ProcessUse>,
    pub measured_wall_s: f64,
    /// What opened the measured window (see [`BenchReport::measured_from`]).
    pub measured_from: String,
    pub topology: Option<TopologyFloor>,
    pub floor: LatencySummary,
    pub naive: LatencySummary,
    pub project: Option<LatencySummary>,
    pub load_before: LoadAverage,
    pub load_after: LoadAverage,
    pub settings: BTreeMap<String, String>,
    /// By process name.
    pub transports: BTreeMap<String, TransportsOpened>,
}

/// The benchmark's report (`exo-lab bench-loop --json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchReport {
    pub joints: usize,
    pub rate_hz: f64,
    pub period_us: f64,
    pub duration_s: f64,
    pub baseline_duration_s: f64,
    /// How the three measurements were placed: one after the other, never concurrently.
    pub order: String,
    pub payload_bytes: PayloadBytes,
    /// The plant's loop latency: sensor sample published to the command answering it
    /// received, every joint, every tick.
    pub latency_us: Figures,
    /// The topology floor: the system's shape (a plant-like process, one echo process
    /// per joint, a supervisor-like one when the system has a supervisor) in raw UDP on
    /// loopback, same payloads and pacing; `None` without baselines.
    pub topology_floor: Option<TopologyFloor>,
    /// Loop latency over the topology floor's, at p50, p99 and p99.9.
    pub ratio_p50_vs_topology: Option<f64>,
    pub ratio_p99_vs_topology: Option<f64>,
    pub ratio_p999_vs_topology: Option<f64>,
    /// Late commands per 1000 joint-ticks: the plant's, and the topology floor's late
    /// replies (the same rule: not there by the next deadline).
    pub late_per_mille: f64,
    pub topology_late_per_mille: Option<f64>,
    /// `late_per_mille` over the topology floor's.
    pub late_vs_topology: Option<f64>,
    /// Raw UDP round trip between two processes, same payloads and pacing.
    pub floor_us: Figures,
    /// Plain zenoh ping-pong, default settings, same payloads and pacing.
    pub naive_us: Figures,
    /// The same ping-pong with the project's session settings and control QoS.
    pub project_us: Option<Figures>,
    pub ratio_p99_vs_floor: Option<f64>,
    pub ratio_p999_vs_floor: Option<f64>,
    pub naive_ratio_p99_vs_floor: Option<f64>,
    /// Sum over the agents: sample intervals over 1.5 periods.
    pub late_periods: u64,
    /// Sum over the agents: samples that never arrived.
    pub missed_periods: u64,
    /// Sum over the plant's joints: ticks whose command had not arrived by the next
    /// deadline (the plant held the previous one).
    pub plant_late_commands: u64,
    /// Plant steps that started more than one period late.
    pub plant_overruns: u64,
    pub plant_tick_lateness_us: Option<Figures>,
    pub plant_ticks: u64,
    /// The worst agent's jitter of sample arrival (1-2 s windows), us.
    pub jitter_p99_us: f64,
    pub jitter_max_us: f64,
    /// The worst agent's answer time (sample first seen to its command's put returned):
    /// how much of the loop latency is the agent's own work, us.
    pub agent_answer_p50_us: Option<f64>,
    pub agent_answer_p99_us: Option<f64>,
    pub agent_answer_max_us: Option<f64>,
    pub agents: BTreeMap<String, AgentFigures>,
    /// CPU seconds per second of the measured window, per process and summed.
    pub cpu_s_per_s: BTreeMap<String, Option<f64>>,
    pub rss_kib: BTreeMap<String, Option<u64>>,
    pub hwm_kib: BTreeMap<String, Option<u64>>,
    pub measured_wall_s: f64,
    /// `announcement`: the plant's line on stderr just before its first tick (the window
    /// is then `--duration` long from it); `status`: its `running` status over Zenoh, where
    /// the announcement was not seen; empty: neither (no CPU figures).
    pub measured_from: String,
    pub load_before: LoadAverage,
    pub load_after: LoadAverage,
    pub settings: BTreeMap<String, String>,
    /// Unicast transports each process of the system run opened, and how many in
    /// zenoh's low-latency mode (`--zenoh-lowlatency`; a transport to a process without it
    /// silently opens in the default mode).
    pub transports: BTreeMap<String, TransportsOpened>,
    /// With `--deployment`.
    pub deployment: Option<DeploymentFigures>,
}

/// The largest of the values present; `None` when none is.
fn worst(values: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    values.flatten().filter(|v| v.is_finite()).reduce(f64::max)
}

/// Name of the summed CPU entries in [`BenchReport::cpu_s_per_s`].
pub const ALL_AGENTS: &str = "agents_total";
pub const PER_AGENT_MEAN: &str = "agent_mean";
pub const ALL_PROCESSES: &str = "total";

impl BenchReport {
    pub fn build(inputs: ReportInputs) -> Self {
        let plant = &inputs.plant_summary;
        let latency: Figures = plant.loop_latency_us.into();
        let floor: Figures = inputs.floor.into();
        let naive: Figures = inputs.naive.into();
        let plant_late_commands: u64 = plant.joints.iter().map(|j| j.counters.late).sum();
        let joint_ticks = plant.ticks.saturating_mul(plant.joints.len() as u64);
        let late_per_mille = if joint_ticks > 0 {
            1000.0 * plant_late_commands as f64 / joint_ticks as f64
        } else {
            0.0
        };
        let topology = inputs.topology;
        let topology_late_per_mille = topology.as_ref().and_then(|t| {
            let joint_ticks = t.ticks.saturating_mul(t.joints as u64);
            (joint_ticks > 0).then(|| 1000.0 * t.late as f64 / joint_ticks as f64)
        });
        let vs_topology = |pick: fn(&Figures) -> Option<f64>| {
            topology
                .as_ref()
                .and_then(|t| ratio(pick(&latency), pick(&t.latency_us)))
        };
        let agents = inputs.agents;
        let mut cpu_s_per_s: BTreeMap<String, Option<f64>> = inputs
            .processes
            .iter()
            .map(|(name, p)| (name.clone(), p.cpu_s_per_s))
            .collect();
        let agent_cpu: Vec<f64> = inputs
            .processes
            .iter()
            .filter(|(name, _)| agents.contains_key(*name))
            .filter_map(|(_, p)| p.cpu_s_per_s)
            .collect();
        let all_known = inputs.processes.values().all(|p| p.cpu_s_per_s.is_some());
        let agents_total = (!agent_cpu.is_empty()).then(|| agent_cpu.iter().sum::<f64>());
        cpu_s_per_s.insert(ALL_AGENTS.to_owned(), agents_total);
        cpu_s_per_s.insert(
            PER_AGENT_MEAN.to_owned(),
            agents_total.map(|t| t / agent_cpu.len() as f64),
        );
        cpu_s_per_s.insert(
            ALL_PROCESSES.to_owned(),
            all_known.then(|| {
                inputs
                    .processes
                    .values()
                    .filter_map(|p| p.cpu_s_per_s)
                    .sum()
            }),
        );
        Self {
            joints: inputs.joints,
            rate_hz: inputs.rate_hz,
            period_us: 1e6 / inputs.rate_hz,
            duration_s: inputs.duration_s,
            baseline_duration_s: inputs.baseline_duration_s,
            order: "floor (UDP), then naive zenoh, then the project's zenoh ping-pong, then the system run; one after the other".to_owned(),
            payload_bytes: inputs.payload,
            ratio_p50_vs_topology: vs_topology(|f| f.p50),
            ratio_p99_vs_topology: vs_topology(|f| f.p99),
            ratio_p999_vs_topology: vs_topology(|f| f.p999),
            late_per_mille,
            topology_late_per_mille,
            late_vs_topology: ratio(Some(late_per_mille), topology_late_per_mille),
            topology_floor: topology,
            ratio_p99_vs_floor: ratio(latency.p99, floor.p99),
            ratio_p999_vs_floor: ratio(latency.p999, floor.p999),
            naive_ratio_p99_vs_floor: ratio(naive.p99, floor.p99),
            latency_us: latency,
            floor_us: floor,
            naive_us: naive,
            project_us: inputs.project.map(Figures::from),
            late_periods: agents.values().map(|a| a.late_periods).sum(),
            missed_periods: agents.values().map(|a| a.missed_periods).sum(),
            plant_late_commands,
            plant_overruns: plant.overruns,
            plant_tick_lateness_us: plant.tick_lateness_us.map(Figures::from),
            plant_ticks: plant.ticks,
            jitter_p99_us: agents.values().map(|a| a.jitter_p99_us).fold(0.0, f64::max),
            jitter_max_us: agents.values().map(|a| a.jitter_max_us).fold(0.0, f64::max),
            agent_answer_p50_us: worst(agents.values().map(|a| a.answer_p50_us)),
            agent_answer_p99_us: worst(agents.values().map(|a| a.answer_p99_us)),
            agent_answer_max_us: worst(agents.values().map(|a| a.answer_max_us)),
            agents,
            cpu_s_per_s,
            rss_kib: inputs
                .processes
                .iter()
                .map(|(n, p)| (n.clone(), p.rss_kib))
                .collect(),
            hwm_kib: inputs
                .processes
                .iter()
                .map(|(n, p)| (n.clone(), p.hwm_kib))
                .collect(),
            measured_wall_s: inputs.measured_wall_s,
            measured_from: inputs.measured_from,
            load_before: inputs.load_before,
            load_after: inputs.load_after,
            settings: inputs.settings,
            transports: inputs.transports,
            deployment: None,
        }
    }

    /// The human-readable summary.
    pub fn lines(&self) -> Vec<String> {
        let us = |v: Option<f64>| v.map_or_else(|| String::from("-"), |v| format!("{v:.0}"));
        let x = |v: Option<f64>| v.map_or_else(|| String::from("-"), |v| format!("{v:.2}x"));
        let cpu = |k: &str| {
            self.cpu_s_per_s
                .get(k)
                .copied()
                .flatten()
                .map_or_else(|| String::from("-"), |v| format!("{:.1}%", v * 100.0))
        };
        let mut lines = vec![
            format!(
                "{} joints at {} Hz, {} s (baselines {} s each, before the system run); payloads {} / {} bytes",
                self.joints,
                self.rate_hz,
                self.duration_s,
                self.baseline_duration_s,
                self.payload_bytes.sensor,
                self.payload_bytes.command
            ),
            format!("loop latency (plant): {}", self.latency_us.line()),
        ];
        if let Some(t) = &self.topology_floor {
            lines.push(format!("topology floor (UDP): {}", t.latency_us.line()));
        }
        lines.extend([
            format!("floor (raw UDP):      {}", self.floor_us.line()),
            format!("naive zenoh:          {}", self.naive_us.line()),
        ]);
        if let Some(p) = &self.project_us {
            lines.push(format!("project zenoh:        {}", p.line()));
        }
        if let Some(t) = &self.topology_floor {
            lines.push(format!(
                "ratio to the topology floor: p50 {}, p99 {}, p99.9 {}; late commands {:.2} per mille against the floor's {:.2} ({}; floor {} of {} joint-ticks)",
                x(self.ratio_p50_vs_topology),
                x(self.ratio_p99_vs_topology),
                x(self.ratio_p999_vs_topology),
                self.late_per_mille,
                self.topology_late_per_mille.unwrap_or(f64::NAN),
                x(self.late_vs_topology),
                t.late,
                t.ticks.saturating_mul(t.joints as u64),
            ));
        }
        lines.push(format!(
            "ratio to the two-process floor: loop p99 {}, p99.9 {}; naive p99 {}",
            x(self.ratio_p99_vs_floor),
            x(self.ratio_p999_vs_floor),
            x(self.naive_ratio_p99_vs_floor)
        ));
        lines.push(format!(
            "agents: late {} missed {}; jitter p99 {:.0} us, max {:.0} us (worst agent); plant: late commands {}, overruns {}, {} ticks",
            self.late_periods,
            self.missed_periods,
            self.jitter_p99_us,
            self.jitter_max_us,
            self.plant_late_commands,
            self.plant_overruns,
            self.plant_ticks
        ));
        lines.push(format!(
            "agents' answer (sample seen to command put): p50 {} / p99 {} / max {} us (worst agent)",
            us(self.agent_answer_p50_us),
            us(self.agent_answer_p99_us),
            us(self.agent_answer_max_us)
        ));
        lines.push(format!(
            "CPU per second of run: plant {}, agents {} (mean {} each), all {}; RSS plant {} KiB, agent J1 {} KiB",
            cpu("sim-plant"),
            cpu(ALL_AGENTS),
            cpu(PER_AGENT_MEAN),
            cpu(ALL_PROCESSES),
            self.rss_kib
                .get("sim-plant")
                .copied()
                .flatten()
                .map_or_else(|| String::from("-"), |v| v.to_string()),
            self.rss_kib
                .get("J1")
                .copied()
                .flatten()
                .map_or_else(|| String::from("-"), |v| v.to_string()),
        ));
        let opened: u64 = self.transports.values().map(|t| t.opened).sum();
        let lowlatency: u64 = self.transports.values().map(|t| t.lowlatency).sum();
        lines.push(format!(
            "transports opened by the system's processes: {opened}, of which low-latency {lowlatency}"
        ));
        if let Some(d) = &self.deployment {
            lines.extend(d.lines());
        }
        lines.push(format!(
            "load average before {:.2} {:.2} {:.2}, after {:.2} {:.2} {:.2}",
            self.load_before.one,
            self.load_before.five,
            self.load_before.fifteen,
            self.load_after.one,
            self.load_after.five,
            self.load_after.fifteen
        ));
        lines
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use protocol::status::agent::{AgentCoreSummary, AgentCounters, ShellCounters};
    use protocol::status::plant::{InputCounters, JointCounters, JointReport, StopReason};
    use sim_plant::LatencyHistogram;

    #[test]
    fn proc_stat_fields_count_from_the_last_parenthesis() {
        // A command name with spaces and a ')' of its own.
        let text = "4242 (exo lab) x) S 1 4242 4242 0 -1 4194304 120 0 0 0 731 52 0 0 20 0 9 0 100 1000 200 18446744073709551615";
        let cpu = parse_proc_stat(text).unwrap();
        assert_eq!(
            cpu,
            CpuTicks {
                user_ticks: 731,
                system_ticks: 52
            }
        );
        assert_eq!(cpu.total_ticks(), 783);
        assert!(parse_proc_stat("4242 (exo S 1").is_err());
        assert!(parse_proc_stat("4242 (exo) S 1 2").is_err());
        assert!(parse_proc_stat("1 (a) S 1 1 1 0 -1 0 0 0 0 0 x 5").is_err());
    }

    #[test]
    fn proc_status_memory_in_kib() {
        let text = "Name:\tsim-plant\nVmPeak:\t  900000 kB\nVmHWM:\t   23456 kB\nVmRSS:\t   20480 kB\nThreads:\t9\n";
        assert_eq!(
            parse_proc_status_memory(text).unwrap(),
            Memory {
                rss_kib: 20480,
                hwm_kib: 23456
            }
        );
        assert!(parse_proc_status_memory("Name:\tx\nVmRSS:\t1 kB\n").is_err());
        assert!(parse_proc_status_memory("VmRSS:\t1 MB\nVmHWM:\t1 kB\n").is_err());
        // A zombie has no Vm lines.
        assert!(parse_proc_status_memory("Name:\tx\nState:\tZ (zombie)\n").is_err());
    }

    #[test]
    fn loadavg_and_cpu_rate() {
        let load = parse_loadavg("0.34 1.51 2.12 1/234 5678\n").unwrap();
        assert_eq!(load.one, 0.34);
        assert_eq!(load.fifteen, 2.12);
        assert!(parse_loadavg("0.3").is_err());
        let start = CpuTicks {
            user_ticks: 100,
            system_ticks: 20,
        };
        let end = CpuTicks {
            user_ticks: 160,
            system_ticks: 40,
        };
        // 80 ticks at 100 Hz over 4 s: 0.2 CPU seconds per second.
        let rate = cpu_s_per_s(start, end, 100, 4.0).unwrap();
        assert!((rate - 0.2).abs() < 1e-12);
        assert_eq!(cpu_s_per_s(end, start, 100, 4.0), None);
        assert_eq!(cpu_s_per_s(start, end, 100, 0.0), None);
    }

    #[test]
    fn bench_config_has_n_ag1_joints_and_survives_toml() {
        let base = SystemConfig::embedded().unwrap();
        let config = bench_config(&base, 12).unwrap();
        assert_eq!(config.joints.len(), 12);
        assert!(config.joints.values().all(|j| j.actuator == "ag1"));
        assert!(config.joints.contains_key("J12"));
        let text = toml::to_string(&config).unwrap();
        let back = SystemConfig::from_toml_str(&text, "bench").unwrap();
        assert_eq!(back, config);
        assert!(matches!(bench_config(&base, 0), Err(BenchError::Joints(0))));
        assert!(bench_config(&base, 33).is_err());
        assert!(bench_config(&base, 32).is_ok());
    }

    #[test]
    fn every_joint_by_takes_the_latest_first_match_after_the_start() {
        let j = |n| JointId::new(n).unwrap();
        let joints = [j(1), j(2)];
        let events = [
            (5, j(1), true), // before the start: not counted
            (12, j(1), false),
            (15, j(2), true),
            (20, j(1), true),
            (30, j(1), true),
            (40, j(2), true),
        ];
        assert_eq!(every_joint_by(&joints, &events, 10), Some(20));
        assert_eq!(every_joint_by(&joints, &events, 16), Some(40));
        // A joint with no match after the start: not yet.
        assert_eq!(every_joint_by(&joints, &events, 35), None);
        assert_eq!(every_joint_by(&[j(3)], &events, 0), None);
        assert_eq!(every_joint_by(&[], &events, 0), Some(0));
    }

    #[test]
    fn trial_figures_by_nearest_rank_count_the_timeouts() {
        let t = TrialFigures::of(&[Some(3.0), None, Some(1.0), Some(2.0)]);
        assert_eq!((t.trials, t.timed_out), (4, 1));
        assert_eq!((t.p50, t.p99, t.max), (Some(2.0), Some(3.0), Some(3.0)));
        let none = TrialFigures::of(&[None]);
        assert_eq!((none.p50, none.max, none.timed_out), (None, None, 1));
        assert_eq!(TrialFigures::of(&[]).trials, 0);
    }

    #[test]
    fn echo_messages_carry_their_sequence_number() {
        let payload = loop_payload_bytes().unwrap();
        assert!(payload.sensor > ECHO_SEQ_BYTES && payload.command > ECHO_SEQ_BYTES);
        let mut buf = Vec::new();
        echo_message(77, payload.sensor, &mut buf);
        assert_eq!(buf.len(), payload.sensor);
        assert_eq!(echo_seq(&buf), Some(77));
        echo_message(ECHO_STOP_SEQ, 2, &mut buf);
        assert_eq!(buf.len(), ECHO_SEQ_BYTES);
        assert_eq!(echo_seq(&buf), Some(ECHO_STOP_SEQ));
        assert_eq!(echo_seq(&[1, 2, 3]), None);
    }

    fn summary_of(values_us: &[u64]) -> LatencySummary {
        let mut h = LatencyHistogram::new();
        for &v in values_us {
            h.record_ns(v * 1_000 + 500);
        }
        h.summary()
    }

    #[test]
    fn report_sums_agents_and_processes_and_takes_ratios() {
        let floor = summary_of(&[50; 100]);
        let naive = summary_of(&[300; 100]);
        let figures = |count, mean_us, p50_us, p99_us, p999_us, max_us| LatencySummary {
            count,
            mean_us: Some(mean_us),
            p50_us: Some(p50_us),
            p99_us: Some(p99_us),
            p999_us: Some(p999_us),
            max_us: Some(max_us),
        };
        let joint = |name: &str, late| JointReport {
            joint: name.to_owned(),
            // No sample of this joint yet: NaN, and the report is still built.
            tau_s_nm: f64::NAN,
            theta_l_rad: 0.0,
            tau_m_applied_nm: 0.0,
            counters: JointCounters {
                late,
                ..JointCounters::default()
            },
            rejected: 0,
            watchdog_tripped: false,
        };
        let plant = RunSummary {
            scenario: "bench".to_owned(),
            mode: protocol::Pacing::RealTime,
            seed: 1,
            period_s: 1e-3,
            stop: StopReason::Duration,
            ticks: 1000,
            duration_s: 1.0,
            wall_s: 1.0,
            ticks_per_s: Some(1000.0),
            joints: vec![joint("J1", 2), joint("J2", 3)],
            foreign_commands: 0,
            input: InputCounters::default(),
            loop_latency_us: figures(2000, 90.0, 80.0, 102.0, 300.0, 400.0),
            tick_lateness_us: Some(figures(1000, 2.0, 1.0, 12.0, 40.0, 90.0)),
            overruns: 1,
            supervisor: None,
            trace_rows: None,
            transit_us: BTreeMap::new(),
        };
        let mut agents = BTreeMap::new();
        for (name, late, jitter, answer) in [("J1", 1, 30.0, 9.0), ("J2", 4, 55.0, 7.0)] {
            let mut a = AgentFigures::default();
            a.take_timing(&LoopTiming {
                period_jitter_p99_us: jitter,
                period_jitter_max_us: 2.0 * jitter,
                late_count: late,
                missed_count: 1,
            });
            // A later, smaller window does not lower the worst seen.
            a.take_summary(&AgentSummary {
                core: AgentCoreSummary {
                    counters: AgentCounters::default(),
                    faults: BTreeMap::new(),
                    faults_latched: protocol::Faults::NONE,
                    joint: name.parse().unwrap(),
                    samples: 1000,
                    status: "running".to_owned(),
                    timing: LoopTiming {
                        period_jitter_p99_us: 1.0,
                        period_jitter_max_us: 0.0,
                        late_count: late,
                        missed_count: 1,
                    },
                },
                answer_us: LatencySummary {
                    count: 1000,
                    mean_us: None,
                    p50_us: Some(answer),
                    p99_us: Some(2.0 * answer),
                    p999_us: None,
                    max_us: Some(10.0 * answer),
                },
                blackbox: None,
                shell: ShellCounters::default(),
                transit_us: BTreeMap::new(),
            });
            agents.insert(name.to_owned(), a);
        }
        let process = |cpu: f64| ProcessUse {
            cpu_s_per_s: Some(cpu),
            rss_kib: Some(20_000),
            hwm_kib: Some(21_000),
        };
        let processes: BTreeMap<String, ProcessUse> = [
            ("sim-plant".to_owned(), process(0.3)),
            ("J1".to_owned(), process(0.1)),
            ("J2".to_owned(), process(0.2)),
        ]
        .into();
        let report = BenchReport::build(ReportInputs {
            joints: 2,
            rate_hz: 1000.0,
            duration_s: 1.0,
            baseline_duration_s: 1.0,
            payload: loop_payload_bytes().unwrap(),
            plant_summary: plant,
            agents,
            processes,
            measured_wall_s: 0.8,
            measured_from: "announcement".to_owned(),
            topology: None,
            floor,
            naive,
            project: None,
            load_before: LoadAverage::default(),
            load_after: LoadAverage::default(),
            settings: BTreeMap::new(),
            transports: [(
                "J1".to_owned(),
                TransportsOpened {
                    opened: 3,
                    lowlatency: 2,
                },
            )]
            .into(),
        });
        assert_eq!(report.latency_us.p99, Some(102.0));
        assert_eq!(report.floor_us.p99, Some(50.5));
        assert!((report.ratio_p99_vs_floor.unwrap() - 102.0 / 50.5).abs() < 1e-12);
        assert!((report.naive_ratio_p99_vs_floor.unwrap() - 300.5 / 50.5).abs() < 1e-12);
        assert_eq!(report.late_periods, 5);
        assert_eq!(report.missed_periods, 2);
        assert_eq!(report.plant_late_commands, 5);
        assert_eq!(report.jitter_p99_us, 55.0);
        assert_eq!(report.jitter_max_us, 110.0);
        assert_eq!(report.agent_answer_p50_us, Some(9.0));
        assert_eq!(report.agent_answer_p99_us, Some(18.0));
        assert_eq!(report.agent_answer_max_us, Some(90.0));
        assert_eq!(worst([None, Some(f64::NAN)].into_iter()), None);
        let cpu = |k: &str| report.cpu_s_per_s[k].unwrap();
        assert!((cpu(ALL_AGENTS) - 0.3).abs() < 1e-12);
        assert!((cpu(PER_AGENT_MEAN) - 0.15).abs() < 1e-12);
        assert!((cpu(ALL_PROCESSES) - 0.6).abs() < 1e-12);
        // The report reads back as its document (what `bench_loop.rs` reads).
        let json = serde_json::to_string(&report).unwrap();
        let back: BenchReport = serde_json::from_str(&json).unwrap();
        assert_eq!(back.latency_us.p999, Some(300.0));
        assert_eq!(back.rss_kib["sim-plant"], Some(20_000));
        assert_eq!(back.agents, report.agents);
        assert_eq!(back.plant_late_commands, 5);
        assert_eq!(back.order, report.order);
        assert!(report.lines().len() >= 8);
        assert!(
            report
                .lines()
                .iter()
                .any(|l| l.contains("opened by the system's processes: 3, of which low-latency 2"))
        );
        assert!(
            report
                .lines()
                .iter()
                .any(|l| l.contains("answer") && l.contains("p99 18"))
        );
        assert_eq!(ratio(Some(1.0), Some(0.0)), None);
        assert_eq!(ratio(None, Some(1.0)), None);
    }
}
