//! A black-box file as text a person or a tool reads without this code: a header
//! summary (JSON, the typed [`FileSummary`]), every record as CSV (one row per record, named columns, floats in
//! Rust's shortest exact form) or everything as JSON. `joint-agent blackbox show` prints
//! these.

use std::fmt::Write as _;

use protocol::{ActuatorConfig, Faults, JointId};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use super::format::{BlackBoxFile, ReplayParams};
use super::{FLAG_ACCEPTED, FLAG_ANSWERED, FLAG_RATE_PRESENT, Kind, Record, mode_of};

/// The CSV header of [`csv`].
pub const CSV_COLUMNS: &str = "index,kind,accepted,answered,mode,input_joint,command,now_ns,seq,\
timestamp_ns,tick,in0,in1,in2,in3,tau_m_nm,command_seq,tau_s_hat_nm,tau_s_dot_hat_nm_per_s,\
disturbance_hat_nm,disturbance_rate_hat_nm_per_s,tau_l_d_nm,tau_g_nm,faults_active,faults_latched";

fn names(bits: u32) -> String {
    Faults::from_bits_retain(bits)
        .names()
        .collect::<Vec<_>>()
        .join("|")
}

fn command_name(code: u32) -> &'static str {
    match code {
        1 => "e-stop",
        2 => "reset",
        3 => "protective-stop",
        _ => "",
    }
}

fn joint_name(number: u8) -> String {
    if number == 0 {
        String::new()
    } else {
        format!("J{number}")
    }
}

/// `joint-agent blackbox show --format header`: the header and what the file holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileSummary {
    pub format_version: u16,
    pub joint: JointId,
    /// `fault` (a fault episode began), `request` (an operator asked) or `unknown`.
    pub reason: String,
    pub trigger_faults: Vec<String>,
    pub dumped_at_unix_ns: u64,
    pub period_s: f64,
    pub rate_hz: f64,
    pub agent_version: String,
    pub capacity_records: u64,
    pub trigger_index: u64,
    pub records: u64,
    pub first_index: Option<u64>,
    pub last_index: Option<u64>,
    pub sensor_samples: u64,
    pub first_tick: Option<u64>,
    pub last_tick: Option<u64>,
    pub checkpoints_before_index: Vec<u64>,
    pub params: ReplayParams,
    pub actuator: ActuatorConfig,
}

/// The header and what the file holds.
pub fn header(file: &BlackBoxFile) -> FileSummary {
    let mut sensor_ticks = file
        .records
        .iter()
        .filter(|r| r.kind == Kind::Sensor)
        .map(|r| r.tick);
    let first_tick = sensor_ticks.next();
    let (mut sensor_samples, mut last_tick) = (u64::from(first_tick.is_some()), first_tick);
    for tick in sensor_ticks {
        sensor_samples += 1;
        last_tick = Some(tick);
    }
    FileSummary {
        format_version: super::format::VERSION,
        joint: file.joint,
        reason: file.reason_name().to_owned(),
        trigger_faults: file.identity.trigger_faults.clone(),
        dumped_at_unix_ns: file.dumped_at_unix_ns,
        period_s: file.period_ns as f64 * 1e-9,
        rate_hz: if file.period_ns > 0 {
            1e9 / file.period_ns as f64
        } else {
            0.0
        },
        agent_version: file.identity.agent_version.clone(),
        capacity_records: file.identity.capacity_records,
        trigger_index: file.trigger_index,
        records: file.records.len() as u64,
        first_index: file.records.first().map(|r| r.index),
        last_index: file.records.last().map(|r| r.index),
        sensor_samples,
        first_tick,
        last_tick,
        checkpoints_before_index: file.checkpoints.iter().map(|c| c.before_index).collect(),
        params: file.identity.params.clone(),
        actuator: file.identity.actuator.clone(),
    }
}

/// [`header`] as JSON, keys sorted (as printed).
pub fn header_json(file: &BlackBoxFile) -> Value {
    serde_json::to_value(header(file)).unwrap_or(Value::Null)
}

fn csv_row(out: &mut String, r: &Record) {
    let mode = mode_of(r.mode).map_or("?", |m| m.name());
    let _ = writeln!(
        out,
        "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
        r.index,
        r.kind.name(),
        u8::from(r.flags & FLAG_ACCEPTED != 0),
        u8::from(r.flags & FLAG_ANSWERED != 0),
        mode,
        joint_name(r.joint),
        command_name(r.code),
        r.now_ns,
        r.seq,
        r.timestamp_ns,
        r.tick,
        r.values[0],
        r.values[1],
        if r.kind == Kind::Setpoint && r.flags & FLAG_RATE_PRESENT == 0 {
            String::new()
        } else {
            r.values[2].to_string()
        },
        r.values[3],
        r.tau_m_nm,
        r.command_seq,
        r.x_hat[0],
        r.x_hat[1],
        r.x_hat[2],
        r.x_hat[3],
        r.tau_l_d_nm,
        r.tau_g_nm,
        names(r.faults_active),
        names(r.faults_latched),
    );
}

/// Every record as CSV, with [`CSV_COLUMNS`] as its first line.
pub fn csv(file: &BlackBoxFile) -> String {
    let mut out = String::with_capacity(64 + file.records.len() * 200);
    out.push_str(CSV_COLUMNS);
    out.push('\n');
    for r in &file.records {
        csv_row(&mut out, r);
    }
    out
}

/// One record as JSON (named fields, inputs by kind).
pub fn record_json(r: &Record) -> Value {
    let inputs = match r.kind {
        Kind::Sensor => json!({
            "tau_s_nm": r.values[0], "theta_m_rad": r.values[1],
            "theta_m_dot_rad_per_s": r.values[2], "theta_l_rad": r.values[3],
        }),
        Kind::Setpoint => json!({
            "tau_l_d_nm": r.values[0], "tau_g_nm": r.values[1],
            "tau_s_d_dot_nm_per_s": (r.flags & FLAG_RATE_PRESENT != 0).then_some(r.values[2]),
        }),
        Kind::Command => json!({ "command": command_name(r.code) }),
        Kind::Retune => json!({
            "q1": r.values[0], "q2": r.values[1], "w_nm2": r.values[2], "v": r.values[3],
        }),
        Kind::Interaction => json!({ "tau_l_nm": r.values[0] }),
        Kind::SensorNotFinite | Kind::Tick | Kind::Exit => json!({}),
    };
    json!({
        "index": r.index,
        "kind": r.kind.name(),
        "accepted": r.flags & FLAG_ACCEPTED != 0,
        "answered": r.flags & FLAG_ANSWERED != 0,
        "now_ns": r.now_ns,
        "input_joint": joint_name(r.joint),
        "seq": r.seq,
        "timestamp_ns": r.timestamp_ns,
        "tick": r.tick,
        "inputs": inputs,
        "mode": mode_of(r.mode).map_or("?", |m| m.name()),
        "tau_m_nm": r.tau_m_nm,
        "command_seq": r.command_seq,
        "x_hat": r.x_hat,
        "tau_l_d_nm": r.tau_l_d_nm,
        "tau_g_nm": r.tau_g_nm,
        "faults_active": names(r.faults_active),
        "faults_latched": names(r.faults_latched),
    })
}

/// The header and every record as one JSON document.
pub fn json(file: &BlackBoxFile) -> Value {
    json!({
        "header": header_json(file),
        "records": file.records.iter().map(record_json).collect::<Vec<_>>(),
    })
}
