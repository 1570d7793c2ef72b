//! A black-box file as text a person or a tool reads without this code: a header
//! summary (JSON, the typed [`FileSummary`]), every record as CSV (one row per record,
//! named columns, floats in Rust's shortest exact form) or everything as JSON (the typed
//! [`FileView`]). `joint-agent blackbox show` prints these; the documents read back.

use std::fmt::Write as _;

use protocol::{ActuatorConfig, Faults, JointId};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::format::{BlackBoxFile, ReplayParams};
use super::{
    FLAG_ACCEPTED, FLAG_ANSWERED, FLAG_FALLBACK_LAW, FLAG_INERTIA_PRESENT, FLAG_RATE_PRESENT, Kind,
    Record, mode_of,
};

/// The CSV header of [`csv`].
pub const CSV_COLUMNS: &str = "index,kind,accepted,answered,mode,input_joint,command,now_ns,seq,\
timestamp_ns,tick,in0,in1,in2,in3,tau_m_nm,command_seq,tau_s_hat_nm,tau_s_dot_hat_nm_per_s,\
disturbance_hat_nm,disturbance_rate_hat_nm_per_s,tau_l_d_nm,tau_g_nm,faults_active,faults_latched,law";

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
        "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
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
        if r.kind == Kind::Setpoint && r.flags & FLAG_INERTIA_PRESENT == 0 {
            String::new()
        } else {
            r.values[3].to_string()
        },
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
        if r.flags & FLAG_FALLBACK_LAW != 0 {
            "fallback"
        } else {
            "nominal"
        },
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

/// One record of `joint-agent blackbox show --format json`: named fields, the inputs by
/// kind. Fields in the order printed (sorted).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordView {
    pub accepted: bool,
    pub answered: bool,
    pub command_seq: u64,
    /// Names joined by `|`, empty for none.
    pub faults_active: String,
    pub faults_latched: String,
    pub index: u64,
    /// The joint the input was addressed to (`J1`..), empty for inputs without one.
    pub input_joint: String,
    pub inputs: RecordInputs,
    /// `sensor`, `sensor-not-finite`, `setpoint`, `command`, `tick`, `retune`, `exit`,
    /// `interaction`.
    pub kind: String,
    /// The agent's mode after the input (`?` for a code this version does not know).
    pub mode: String,
    pub now_ns: u64,
    pub seq: u64,
    pub tau_g_nm: f64,
    pub tau_l_d_nm: f64,
    pub tau_m_nm: f64,
    pub tick: u64,
    pub timestamp_ns: u64,
    /// The estimate after the input: `tau_s^`, its rate, the disturbance, its rate.
    pub x_hat: [f64; 4],
}

/// What a record's input carried, by its kind. A value that was not finite (a rejected
/// setpoint's) is printed as `null` and read back as NaN.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum RecordInputs {
    Sensor(SensorInputs),
    Setpoint(SetpointInputs),
    Retune(RetuneInputs),
    Command(CommandInputs),
    Interaction(InteractionInputs),
    /// `sensor-not-finite`, `tick`, `exit`: nothing kept.
    None(NoInputs),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorInputs {
    #[serde(with = "nan_as_null")]
    pub tau_s_nm: f64,
    #[serde(with = "nan_as_null")]
    pub theta_l_rad: f64,
    #[serde(with = "nan_as_null")]
    pub theta_m_dot_rad_per_s: f64,
    #[serde(with = "nan_as_null")]
    pub theta_m_rad: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SetpointInputs {
    #[serde(with = "nan_as_null")]
    pub tau_g_nm: f64,
    #[serde(with = "nan_as_null")]
    pub tau_l_d_nm: f64,
    /// Present when the setpoint carried the rate.
    pub tau_s_d_dot_nm_per_s: Option<f64>,
    /// Present when the setpoint carried the pose's link inertia.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub link_inertia_kg_m2: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RetuneInputs {
    pub q1: f64,
    pub q2: f64,
    pub v: f64,
    pub w_nm2: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommandInputs {
    /// `e-stop`, `reset`, `protective-stop` (empty for a code this version does not know).
    pub command: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InteractionInputs {
    #[serde(with = "nan_as_null")]
    pub tau_l_nm: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoInputs {}

/// JSON has no NaN: serde_json writes a non-finite `f64` as `null`; this reads it back.
mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(value: &f64, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_f64(*value)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(deserializer: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(deserializer)?.unwrap_or(f64::NAN))
    }
}

/// One record as its [`RecordView`].
pub fn record_view(r: &Record) -> RecordView {
    let [v0, v1, v2, v3] = r.values;
    let inputs = match r.kind {
        Kind::Sensor => RecordInputs::Sensor(SensorInputs {
            tau_s_nm: v0,
            theta_m_rad: v1,
            theta_m_dot_rad_per_s: v2,
            theta_l_rad: v3,
        }),
        Kind::Setpoint => RecordInputs::Setpoint(SetpointInputs {
            tau_l_d_nm: v0,
            tau_g_nm: v1,
            tau_s_d_dot_nm_per_s: (r.flags & FLAG_RATE_PRESENT != 0).then_some(v2),
            link_inertia_kg_m2: (r.flags & FLAG_INERTIA_PRESENT != 0).then_some(v3),
        }),
        Kind::Command => RecordInputs::Command(CommandInputs {
            command: command_name(r.code).to_owned(),
        }),
        Kind::Retune => RecordInputs::Retune(RetuneInputs {
            q1: v0,
            q2: v1,
            w_nm2: v2,
            v: v3,
        }),
        Kind::Interaction => RecordInputs::Interaction(InteractionInputs { tau_l_nm: v0 }),
        Kind::SensorNotFinite | Kind::Tick | Kind::Exit => RecordInputs::None(NoInputs {}),
    };
    RecordView {
        index: r.index,
        kind: r.kind.name().to_owned(),
        accepted: r.flags & FLAG_ACCEPTED != 0,
        answered: r.flags & FLAG_ANSWERED != 0,
        now_ns: r.now_ns,
        input_joint: joint_name(r.joint),
        seq: r.seq,
        timestamp_ns: r.timestamp_ns,
        tick: r.tick,
        inputs,
        mode: mode_of(r.mode).map_or("?", |m| m.name()).to_owned(),
        tau_m_nm: r.tau_m_nm,
        command_seq: r.command_seq,
        x_hat: r.x_hat,
        tau_l_d_nm: r.tau_l_d_nm,
        tau_g_nm: r.tau_g_nm,
        faults_active: names(r.faults_active),
        faults_latched: names(r.faults_latched),
    }
}

/// `joint-agent blackbox show --format json`: the header and every record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileView {
    pub header: FileSummary,
    pub records: Vec<RecordView>,
}

/// The header and every record as one document.
pub fn view(file: &BlackBoxFile) -> FileView {
    FileView {
        header: header(file),
        records: file.records.iter().map(record_view).collect(),
    }
}

/// [`view`] as JSON, keys sorted (as printed).
pub fn json(file: &BlackBoxFile) -> Value {
    serde_json::to_value(view(file)).unwrap_or(Value::Null)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    fn record(kind: Kind, values: [f64; 4]) -> Record {
        Record {
            kind,
            flags: FLAG_ACCEPTED,
            mode: 1,
            joint: 1,
            code: 0,
            index: 7,
            now_ns: 1_000,
            seq: 3,
            timestamp_ns: 900,
            tick: 5,
            values,
            tau_m_nm: 1.5,
            command_seq: 2,
            x_hat: [0.5, -1.0, 0.25, 0.0],
            tau_l_d_nm: 2.0,
            tau_g_nm: -3.0,
            faults_active: 0,
            faults_latched: Faults::E_STOP.bits(),
        }
    }

    #[test]
    fn every_kind_of_record_prints_as_pinned_and_reads_back() {
        let sensor = record(Kind::Sensor, [1.0, 2.0, 3.0, 4.0]);
        assert_eq!(
            serde_json::to_value(record_view(&sensor))
                .unwrap()
                .to_string(),
            concat!(
                r#"{"accepted":true,"answered":false,"command_seq":2,"faults_active":"","#,
                r#""faults_latched":"EStop","index":7,"input_joint":"J1","#,
                r#""inputs":{"tau_s_nm":1.0,"theta_l_rad":4.0,"theta_m_dot_rad_per_s":3.0,"theta_m_rad":2.0},"#,
                r#""kind":"sensor","mode":"running","now_ns":1000,"seq":3,"tau_g_nm":-3.0,"#,
                r#""tau_l_d_nm":2.0,"tau_m_nm":1.5,"tick":5,"timestamp_ns":900,"#,
                r#""x_hat":[0.5,-1.0,0.25,0.0]}"#
            )
        );
        let mut with_rate = record(Kind::Setpoint, [10.0, -2.0, 0.5, 0.0]);
        with_rate.flags |= FLAG_RATE_PRESENT;
        let mut command = record(Kind::Command, [0.0; 4]);
        command.code = 1;
        let cases = [
            (
                sensor,
                r#"{"tau_s_nm":1.0,"theta_l_rad":4.0,"theta_m_dot_rad_per_s":3.0,"theta_m_rad":2.0}"#,
            ),
            (
                with_rate,
                r#"{"tau_g_nm":-2.0,"tau_l_d_nm":10.0,"tau_s_d_dot_nm_per_s":0.5}"#,
            ),
            (
                record(Kind::Setpoint, [10.0, -2.0, 0.0, 0.0]),
                r#"{"tau_g_nm":-2.0,"tau_l_d_nm":10.0,"tau_s_d_dot_nm_per_s":null}"#,
            ),
            (command, r#"{"command":"e-stop"}"#),
            (
                record(Kind::Retune, [1.0, 2.0, 3.0, 4.0]),
                r#"{"q1":1.0,"q2":2.0,"v":4.0,"w_nm2":3.0}"#,
            ),
            (
                record(Kind::Interaction, [6.5, 0.0, 0.0, 0.0]),
                r#"{"tau_l_nm":6.5}"#,
            ),
            (record(Kind::Tick, [0.0; 4]), "{}"),
            (record(Kind::SensorNotFinite, [f64::NAN; 4]), "{}"),
            (record(Kind::Exit, [0.0; 4]), "{}"),
        ];
        for (r, inputs) in cases {
            let view = record_view(&r);
            let value = serde_json::to_value(&view).unwrap();
            assert_eq!(value["inputs"].to_string(), inputs, "{:?}", r.kind);
            let back: RecordView = serde_json::from_str(&value.to_string()).unwrap();
            assert_eq!(back, view, "{:?}", r.kind);
        }
    }

    #[test]
    fn a_value_that_was_not_finite_prints_as_null_and_reads_back_as_nan() {
        let view = record_view(&record(Kind::Setpoint, [f64::NAN, -2.0, 0.0, 0.0]));
        let text = serde_json::to_value(&view).unwrap().to_string();
        assert!(
            text.contains(r#""inputs":{"tau_g_nm":-2.0,"tau_l_d_nm":null"#),
            "{text}"
        );
        let back: RecordView = serde_json::from_str(&text).unwrap();
        let RecordInputs::Setpoint(inputs) = back.inputs else {
            panic!("{back:?}");
        };
        assert!(inputs.tau_l_d_nm.is_nan());
        assert_eq!(inputs.tau_g_nm, -2.0);
    }
}
