//! The black-box file: a versioned header, the checkpoints, then fixed-size records,
//! all little-endian, described field by field in `docs/blackbox.md`. [`encode_dump`]
//! writes a [`super::Dump`] (on the writer thread, never the control thread);
//! [`decode`] reads a file back and rejects a wrong magic, an unknown version, a
//! truncated file, trailing bytes and any field out of its domain, naming what is wrong.

use protocol::{ActuatorConfig, Faults, JointId, SensorSample};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::{Checkpoint, Dump, Kind, Record, mode_of};
use crate::agent::{
    AgentParams, COUNTERS, CoreSnapshot, DesignKind, FAULT_COUNTS, HeldInteractionState,
    HeldSetpointState, SetpointSource, StopState, counters_from_array, counters_to_array,
};
use crate::design::{ExogenousGains, Law};
use crate::fallback::{LawInForce, MonitorState};
use crate::model::Tuning;
use crate::regulator::{LawGains, RegulatorState, Transfer};
use crate::schedule::ScheduleState;
use crate::setpoint::SetpointProfile;
use protocol::Pacing;

/// The first 8 bytes of every black-box file.
pub const MAGIC: [u8; 8] = *b"RXBLKBOX";
/// The format version this code writes and reads.
pub const VERSION: u16 = 4;
/// Bytes of one record.
pub const RECORD_SIZE: usize = 152;
/// Bytes of one checkpoint.
pub const CHECKPOINT_SIZE: usize = 790;
/// Bytes of the fixed part of the header (before the identity JSON).
pub const FIXED_HEADER_SIZE: usize = 44;

/// Why a file was not read.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum FormatError {
    #[error("not a black-box file: the first 8 bytes are {found:02x?}, expected \"RXBLKBOX\"")]
    BadMagic { found: Vec<u8> },
    #[error(
        "black-box format version {found} is not supported (this build reads version {VERSION})"
    )]
    UnsupportedVersion { found: u16 },
    #[error("{what}: size {found} bytes, format version {VERSION} has {expected}")]
    WrongSize {
        what: &'static str,
        found: usize,
        expected: usize,
    },
    #[error(
        "truncated file: {what} needs {needed} more bytes at offset {offset}, {available} left"
    )]
    Truncated {
        what: &'static str,
        offset: usize,
        needed: usize,
        available: usize,
    },
    #[error("{count} trailing bytes after the last record (offset {offset})")]
    TrailingBytes { offset: usize, count: usize },
    #[error("bad identity JSON in the header: {0}")]
    Identity(String),
    #[error("{what} {index}: {field} = {value} is not valid")]
    BadField {
        what: &'static str,
        index: u64,
        field: &'static str,
        value: u64,
    },
    #[error(
        "record {position} has index {found}, expected {expected} (records must be consecutive)"
    )]
    NotConsecutive {
        position: usize,
        found: u64,
        expected: u64,
    },
    #[error("header: {0}")]
    Inconsistent(String),
}

/// The agent parameters a replay rebuilds the core from (every field of
/// [`AgentParams`], by name).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplayParams {
    pub law: Law,
    /// `discrete` or `continuous`.
    pub design: String,
    pub friction_model: bool,
    pub period_s: f64,
    /// `realtime` or `lockstep`.
    pub timing: String,
    /// The local profile, or `None` for the supervisor's setpoints.
    pub setpoint_profile: Option<SetpointProfile>,
    pub sensor_timeout_periods: u32,
    pub lockstep_timeout_ms: u64,
    pub setpoint_timeout_periods: u32,
    pub ramp_s: f64,
    pub protective_torque_off_s: f64,
    pub tune_min_delay_margin_periods: usize,
    pub retune_transfer_s: f64,
    /// How `tau_s^D` is shaped (`{"kind": "simple"}`, ...).
    pub shaping: crate::shaping::Shaping,
    pub link_acceleration_bandwidth_hz: f64,
    /// The design's weights where they are not the law's configured ones.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tuning: Option<crate::Tuning>,
    /// Whether the actuator's late-sample fallback was used.
    pub late_sample_fallback: bool,
    /// What the filter read (files from before the deflection filter: the sensor alone).
    #[serde(default)]
    pub filter: crate::Filter,
    /// The set-point gain (older files: the design's).
    #[serde(default)]
    pub setpoint_gain: crate::SetpointGain,
    /// The gain schedule's table (None: one design).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gain_schedule: Option<protocol::GainScheduleConfig>,
}

impl ReplayParams {
    pub fn of(p: &AgentParams) -> Self {
        Self {
            law: p.law,
            design: p.design.name().to_owned(),
            friction_model: p.friction_model,
            period_s: p.period_s,
            timing: p.timing.as_str().to_owned(),
            setpoint_profile: match p.setpoint {
                SetpointSource::Supervisor => None,
                SetpointSource::Local(profile) => Some(profile),
            },
            sensor_timeout_periods: p.sensor_timeout_periods,
            lockstep_timeout_ms: p.lockstep_timeout_ms,
            setpoint_timeout_periods: p.setpoint_timeout_periods,
            ramp_s: p.ramp_s,
            protective_torque_off_s: p.protective_torque_off_s,
            tune_min_delay_margin_periods: p.tune_min_delay_margin_periods,
            retune_transfer_s: p.retune_transfer_s,
            shaping: p.shaping,
            link_acceleration_bandwidth_hz: p.link_acceleration_bandwidth_hz,
            tuning: p.tuning,
            late_sample_fallback: p.late_sample_fallback,
            filter: p.filter,
            setpoint_gain: p.setpoint_gain,
            gain_schedule: p.gain_schedule,
        }
    }

    pub fn to_params(&self, joint: JointId) -> Result<AgentParams, FormatError> {
        let design = match self.design.as_str() {
            "discrete" => DesignKind::Discrete,
            "continuous" => DesignKind::Continuous,
            other => {
                return Err(FormatError::Identity(format!(
                    "params.design {other:?} is not discrete or continuous"
                )));
            }
        };
        let timing = match self.timing.as_str() {
            "realtime" => Pacing::RealTime,
            "lockstep" => Pacing::Lockstep,
            other => {
                return Err(FormatError::Identity(format!(
                    "params.timing {other:?} is not realtime or lockstep"
                )));
            }
        };
        Ok(AgentParams {
            joint,
            law: self.law,
            design,
            friction_model: self.friction_model,
            period_s: self.period_s,
            timing,
            setpoint: self
                .setpoint_profile
                .map_or(SetpointSource::Supervisor, SetpointSource::Local),
            sensor_timeout_periods: self.sensor_timeout_periods,
            lockstep_timeout_ms: self.lockstep_timeout_ms,
            setpoint_timeout_periods: self.setpoint_timeout_periods,
            ramp_s: self.ramp_s,
            protective_torque_off_s: self.protective_torque_off_s,
            tune_min_delay_margin_periods: self.tune_min_delay_margin_periods,
            retune_transfer_s: self.retune_transfer_s,
            shaping: self.shaping,
            link_acceleration_bandwidth_hz: self.link_acceleration_bandwidth_hz,
            tuning: self.tuning,
            late_sample_fallback: self.late_sample_fallback,
            filter: self.filter,
            setpoint_gain: self.setpoint_gain,
            gain_schedule: self.gain_schedule,
        })
    }
}

/// What the agent was (the header's JSON part): enough to rebuild the same core.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Identity {
    pub joint: JointId,
    /// The joint-agent version that wrote the file.
    pub agent_version: String,
    /// The actuator the regulator was designed for (after `--jl`).
    pub actuator: ActuatorConfig,
    pub params: ReplayParams,
    /// The ring's size in records.
    pub capacity_records: u64,
    /// The faults whose latching triggered the dump (empty for a request).
    pub trigger_faults: Vec<String>,
}

/// A decoded file.
#[derive(Debug, Clone, PartialEq)]
pub struct BlackBoxFile {
    pub joint: JointId,
    /// 1: a fault episode began; 2: an operator asked.
    pub reason_code: u8,
    pub period_ns: u64,
    /// Wall clock (Unix time) when the dump was written, ns.
    pub dumped_at_unix_ns: u64,
    /// The record at which the dump was triggered.
    pub trigger_index: u64,
    pub identity: Identity,
    pub checkpoints: Vec<Checkpoint>,
    pub records: Vec<Record>,
}

impl BlackBoxFile {
    pub fn reason_name(&self) -> &'static str {
        match self.reason_code {
            1 => "fault",
            2 => "request",
            _ => "unknown",
        }
    }
}

// ---------------------------------------------------------------------------------------
// Writing

struct Out(Vec<u8>);

impl Out {
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn u16(&mut self, v: u16) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.0.extend_from_slice(&v.to_bits().to_le_bytes());
    }
    fn opt_u64(&mut self, v: Option<u64>) {
        self.u8(u8::from(v.is_some()));
        self.u64(v.unwrap_or(0));
    }
}

/// The 152 bytes of a record.
pub fn encode_record(r: &Record) -> Vec<u8> {
    let mut out = Out(Vec::with_capacity(RECORD_SIZE));
    put_record(&mut out, r);
    out.0
}

fn put_record(out: &mut Out, r: &Record) {
    out.u8(r.kind as u8);
    out.u8(r.flags);
    out.u8(r.mode);
    out.u8(r.joint);
    out.u32(r.code);
    out.u64(r.index);
    out.u64(r.now_ns);
    out.u64(r.seq);
    out.u64(r.timestamp_ns);
    out.u64(r.tick);
    for v in r.values {
        out.f64(v);
    }
    out.f64(r.tau_m_nm);
    out.u64(r.command_seq);
    for v in r.x_hat {
        out.f64(v);
    }
    out.f64(r.tau_l_d_nm);
    out.f64(r.tau_g_nm);
    out.u32(r.faults_active);
    out.u32(r.faults_latched);
}

/// The 790 bytes of a checkpoint.
pub fn encode_checkpoint(c: &Checkpoint) -> Vec<u8> {
    let mut out = Out(Vec::with_capacity(CHECKPOINT_SIZE));
    put_checkpoint(&mut out, c);
    out.0
}

fn put_checkpoint(out: &mut Out, c: &Checkpoint) {
    let s = &c.snapshot;
    out.u64(c.before_index);
    let r = &s.regulator;
    for v in r.x_hat {
        out.f64(v);
    }
    out.f64(r.tau_m_applied_nm);
    out.f64(r.tau_m_observer_nm);
    out.f64(r.tau_d_hat_nm);
    let g = r.transfer.old_gains;
    out.u8(u8::from(g.is_some()));
    let g = g.unwrap_or(LawGains {
        k: [0.0; 2],
        kw: ExogenousGains {
            disturbance: 0.0,
            disturbance_rate: 0.0,
            setpoint: 0.0,
            setpoint_rate: 0.0,
        },
    });
    for v in [
        g.k[0],
        g.k[1],
        g.kw.disturbance,
        g.kw.disturbance_rate,
        g.kw.setpoint,
        g.kw.setpoint_rate,
    ] {
        out.f64(v);
    }
    out.f64(r.transfer.carried_nm);
    out.f64(r.transfer.offset_nm);
    out.u32(r.transfer.step);
    out.u32(r.transfer.steps);
    for v in [s.tuning.q1, s.tuning.q2, s.tuning.w_nm2, s.tuning.v] {
        out.f64(v);
    }
    out.u64(s.retuned_count);
    out.opt_u64(s.retuned_after_tick);
    out.u8(u8::from(s.last_sample.is_some()));
    let ls = s.last_sample;
    out.u8(ls.map_or(0, |x| x.joint.number()));
    out.u64(ls.map_or(0, |x| x.seq));
    out.u64(ls.map_or(0, |x| x.timestamp_ns));
    out.u64(ls.map_or(0, |x| x.tick));
    out.f64(ls.map_or(0.0, |x| x.tau_s_nm));
    out.f64(ls.map_or(0.0, |x| x.theta_m_rad));
    out.f64(ls.map_or(0.0, |x| x.theta_m_dot_rad_per_s));
    out.f64(ls.map_or(0.0, |x| x.theta_l_rad));
    out.u64(s.last_sample_ns);
    let sp = s.setpoint;
    out.u8(u8::from(sp.is_some()));
    out.u64(sp.map_or(0, |x| x.seq));
    out.f64(sp.map_or(0.0, |x| x.tau_l_d_nm));
    out.f64(sp.map_or(0.0, |x| x.tau_g_nm));
    let rate = sp.and_then(|x| x.tau_s_d_rate_nm_per_s);
    out.u8(u8::from(rate.is_some()));
    out.f64(rate.unwrap_or(0.0));
    out.u64(sp.map_or(0, |x| x.received_ns));
    out.u64(sp.map_or(0, |x| x.received_tick));
    out.opt_u64(s.last_command_seq);
    let st = s.stop;
    out.u8(u8::from(st.is_some()));
    out.f64(st.map_or(0.0, |x| x.start_s));
    out.f64(st.map_or(0.0, |x| x.tau_l_d_start_nm));
    out.f64(st.map_or(0.0, |x| x.tau_g_hold_nm));
    out.u8(u8::from(st.is_some_and(|x| x.torque_off)));
    out.u32(s.active.bits());
    out.u32(s.latched.bits());
    for v in s.fault_counts {
        out.u64(v);
    }
    for v in counters_to_array(&s.counters) {
        out.u64(v);
    }
    out.u64(s.command_seq);
    out.u64(s.state_seq);
    out.u64(s.last_event_ns);
    out.f64(s.tau_m_nm);
    out.f64(s.tau_l_d_nm);
    out.f64(s.tau_g_nm);
    out.f64(s.tau_s_d_nm);
    let (angle, velocity, acceleration, initialised) = s.link_acceleration;
    out.f64(angle);
    out.f64(velocity);
    out.f64(acceleration);
    out.u8(u8::from(initialised));
    let hi = s.interaction;
    out.u8(u8::from(hi.is_some()));
    out.u64(hi.map_or(0, |x| x.seq));
    out.u64(hi.map_or(0, |x| x.tick));
    out.f64(hi.map_or(0.0, |x| x.tau_l_nm));
    out.u64(hi.map_or(0, |x| x.received_ns));
    let late = &s.late_samples;
    out.u8(match late.law {
        LawInForce::Nominal => 0,
        LawInForce::Fallback => 1,
    });
    out.f64(late.missed_per_sample);
    out.f64(late.gap_change_per_sample);
    out.u32(late.last_missed_periods);
    out.u8(u8::from(late.samples_missed));
    out.f64(late.switched_at_s);
    out.u64(late.switches);
    let schedule = &s.schedule;
    out.u8(u8::from(schedule.engaged));
    out.u32(schedule.point);
    out.u64(schedule.switched_at_tick);
    out.u64(schedule.switches);
    out.f64(schedule.link_inertia_kg_m2);
}

/// The header fields a writer gives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeaderFields {
    pub joint: JointId,
    pub reason_code: u8,
    pub period_ns: u64,
    pub dumped_at_unix_ns: u64,
    pub trigger_index: u64,
}

fn encode_parts<'a>(
    header: &HeaderFields,
    identity: &Identity,
    checkpoints: impl ExactSizeIterator<Item = &'a Checkpoint>,
    records: impl ExactSizeIterator<Item = &'a Record>,
) -> Result<Vec<u8>, FormatError> {
    let json = serde_json::to_vec(identity).map_err(|e| FormatError::Identity(e.to_string()))?;
    let too_many = |what: &str, n: usize| {
        FormatError::Inconsistent(format!("{n} {what} do not fit a u32 count"))
    };
    let json_len = u32::try_from(json.len()).map_err(|_| too_many("identity bytes", json.len()))?;
    let checkpoint_count =
        u32::try_from(checkpoints.len()).map_err(|_| too_many("checkpoints", checkpoints.len()))?;
    let record_count =
        u32::try_from(records.len()).map_err(|_| too_many("records", records.len()))?;
    let mut out = Out(Vec::with_capacity(
        FIXED_HEADER_SIZE
            + json.len()
            + 8
            + checkpoints.len() * CHECKPOINT_SIZE
            + records.len() * RECORD_SIZE,
    ));
    out.0.extend_from_slice(&MAGIC);
    out.u16(VERSION);
    // Sizes fit u16 (constants).
    out.u16(RECORD_SIZE as u16);
    out.u16(CHECKPOINT_SIZE as u16);
    out.u8(header.joint.number());
    out.u8(header.reason_code);
    out.u64(header.period_ns);
    out.u64(header.dumped_at_unix_ns);
    out.u64(header.trigger_index);
    out.u32(json_len);
    out.0.extend_from_slice(&json);
    out.u32(checkpoint_count);
    for c in checkpoints {
        put_checkpoint(&mut out, c);
    }
    out.u32(record_count);
    for r in records {
        put_record(&mut out, r);
    }
    Ok(out.0)
}

/// The file for a dump (on the writer thread).
pub fn encode_dump(
    dump: &Dump,
    identity: &Identity,
    dumped_at_unix_ns: u64,
) -> Result<Vec<u8>, FormatError> {
    let header = HeaderFields {
        joint: identity.joint,
        reason_code: dump.reason.code(),
        period_ns: (identity.params.period_s * 1e9).round() as u64,
        dumped_at_unix_ns,
        trigger_index: dump.trigger_index,
    };
    let records: Vec<&Record> = dump.records().collect();
    encode_parts(
        &header,
        identity,
        dump.checkpoints().iter(),
        records.into_iter(),
    )
}

/// The bytes of a decoded file (the inverse of [`decode`]).
pub fn encode(file: &BlackBoxFile) -> Result<Vec<u8>, FormatError> {
    encode_parts(
        &HeaderFields {
            joint: file.joint,
            reason_code: file.reason_code,
            period_ns: file.period_ns,
            dumped_at_unix_ns: file.dumped_at_unix_ns,
            trigger_index: file.trigger_index,
        },
        &file.identity,
        file.checkpoints.iter(),
        file.records.iter(),
    )
}

// ---------------------------------------------------------------------------------------
// Reading

struct In<'a> {
    bytes: &'a [u8],
    offset: usize,
}

impl<'a> In<'a> {
    fn take(&mut self, n: usize, what: &'static str) -> Result<&'a [u8], FormatError> {
        let available = self.bytes.len() - self.offset;
        if available < n {
            return Err(FormatError::Truncated {
                what,
                offset: self.offset,
                needed: n,
                available,
            });
        }
        let out = &self.bytes[self.offset..self.offset + n];
        self.offset += n;
        Ok(out)
    }
    fn array<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], FormatError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N, what)?);
        Ok(a)
    }
    fn u8(&mut self, what: &'static str) -> Result<u8, FormatError> {
        Ok(self.array::<1>(what)?[0])
    }
    fn u16(&mut self, what: &'static str) -> Result<u16, FormatError> {
        Ok(u16::from_le_bytes(self.array(what)?))
    }
    fn u32(&mut self, what: &'static str) -> Result<u32, FormatError> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }
    fn u64(&mut self, what: &'static str) -> Result<u64, FormatError> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }
    fn f64(&mut self, what: &'static str) -> Result<f64, FormatError> {
        Ok(f64::from_bits(self.u64(what)?))
    }
}

/// Reads a fixed-size block, then parses it (so a short block is one clear error).
fn block<'a>(input: &mut In<'a>, size: usize, what: &'static str) -> Result<In<'a>, FormatError> {
    Ok(In {
        bytes: input.take(size, what)?,
        offset: 0,
    })
}

fn bad(what: &'static str, index: u64, field: &'static str, value: u64) -> FormatError {
    FormatError::BadField {
        what,
        index,
        field,
        value,
    }
}

fn flag(b: u8, what: &'static str, index: u64, field: &'static str) -> Result<bool, FormatError> {
    match b {
        0 => Ok(false),
        1 => Ok(true),
        v => Err(bad(what, index, field, u64::from(v))),
    }
}

fn faults(
    bits: u32,
    what: &'static str,
    index: u64,
    field: &'static str,
) -> Result<Faults, FormatError> {
    Faults::from_bits(bits).ok_or_else(|| bad(what, index, field, u64::from(bits)))
}

/// Decodes one record (152 bytes).
pub fn decode_record(bytes: &[u8]) -> Result<Record, FormatError> {
    if bytes.len() != RECORD_SIZE {
        return Err(FormatError::WrongSize {
            what: "record",
            found: bytes.len(),
            expected: RECORD_SIZE,
        });
    }
    let mut b = In { bytes, offset: 0 };
    get_record(&mut b, 0)
}

fn get_record(b: &mut In<'_>, position: u64) -> Result<Record, FormatError> {
    const W: &str = "record";
    let kind_code = b.u8(W)?;
    let kind =
        Kind::from_code(kind_code).ok_or_else(|| bad(W, position, "kind", u64::from(kind_code)))?;
    let flags = b.u8(W)?;
    if flags & !0b1_1111 != 0 {
        return Err(bad(W, position, "flags", u64::from(flags)));
    }
    let mode = b.u8(W)?;
    if mode_of(mode).is_none() {
        return Err(bad(W, position, "mode", u64::from(mode)));
    }
    let joint = b.u8(W)?;
    if joint > JointId::MAX {
        return Err(bad(W, position, "joint", u64::from(joint)));
    }
    let code = b.u32(W)?;
    if code > 3 || (code != 0) != (kind == Kind::Command) {
        return Err(bad(W, position, "code", u64::from(code)));
    }
    let index = b.u64(W)?;
    let now_ns = b.u64(W)?;
    let seq = b.u64(W)?;
    let timestamp_ns = b.u64(W)?;
    let tick = b.u64(W)?;
    let mut values = [0.0; 4];
    for v in &mut values {
        *v = b.f64(W)?;
    }
    let tau_m_nm = b.f64(W)?;
    let command_seq = b.u64(W)?;
    let mut x_hat = [0.0; 4];
    for v in &mut x_hat {
        *v = b.f64(W)?;
    }
    let tau_l_d_nm = b.f64(W)?;
    let tau_g_nm = b.f64(W)?;
    let faults_active = faults(b.u32(W)?, W, index, "faults_active")?.bits();
    let faults_latched = faults(b.u32(W)?, W, index, "faults_latched")?.bits();
    Ok(Record {
        kind,
        flags,
        mode,
        joint,
        code,
        index,
        now_ns,
        seq,
        timestamp_ns,
        tick,
        values,
        tau_m_nm,
        command_seq,
        x_hat,
        tau_l_d_nm,
        tau_g_nm,
        faults_active,
        faults_latched,
    })
}

fn opt_u64(b: &mut In<'_>, index: u64, field: &'static str) -> Result<Option<u64>, FormatError> {
    let present = flag(b.u8("checkpoint")?, "checkpoint", index, field)?;
    let v = b.u64("checkpoint")?;
    Ok(present.then_some(v))
}

/// Decodes one checkpoint (790 bytes).
pub fn decode_checkpoint(bytes: &[u8]) -> Result<Checkpoint, FormatError> {
    if bytes.len() != CHECKPOINT_SIZE {
        return Err(FormatError::WrongSize {
            what: "checkpoint",
            found: bytes.len(),
            expected: CHECKPOINT_SIZE,
        });
    }
    get_checkpoint(&mut In { bytes, offset: 0 })
}

fn get_checkpoint(b: &mut In<'_>) -> Result<Checkpoint, FormatError> {
    const W: &str = "checkpoint";
    let before_index = b.u64(W)?;
    let i = before_index;
    let mut x_hat = [0.0; 4];
    for v in &mut x_hat {
        *v = b.f64(W)?;
    }
    let tau_m_applied_nm = b.f64(W)?;
    let tau_m_observer_nm = b.f64(W)?;
    let tau_d_hat_nm = b.f64(W)?;
    let gains_present = flag(b.u8(W)?, W, i, "old_gains_present")?;
    let mut g = [0.0; 6];
    for v in &mut g {
        *v = b.f64(W)?;
    }
    let old_gains = gains_present.then_some(LawGains {
        k: [g[0], g[1]],
        kw: ExogenousGains {
            disturbance: g[2],
            disturbance_rate: g[3],
            setpoint: g[4],
            setpoint_rate: g[5],
        },
    });
    let carried_nm = b.f64(W)?;
    let offset_nm = b.f64(W)?;
    let step = b.u32(W)?;
    let steps = b.u32(W)?;
    let tuning = Tuning {
        q1: b.f64(W)?,
        q2: b.f64(W)?,
        w_nm2: b.f64(W)?,
        v: b.f64(W)?,
    };
    let retuned_count = b.u64(W)?;
    let retuned_after_tick = opt_u64(b, i, "retuned_after_tick_present")?;
    let sample_present = flag(b.u8(W)?, W, i, "last_sample_present")?;
    let joint_number = b.u8(W)?;
    let seq = b.u64(W)?;
    let timestamp_ns = b.u64(W)?;
    let tick = b.u64(W)?;
    let tau_s_nm = b.f64(W)?;
    let theta_m_rad = b.f64(W)?;
    let theta_m_dot_rad_per_s = b.f64(W)?;
    let theta_l_rad = b.f64(W)?;
    let last_sample = if sample_present {
        let joint = JointId::new(joint_number)
            .map_err(|_| bad(W, i, "last_sample_joint", u64::from(joint_number)))?;
        Some(SensorSample {
            joint,
            seq,
            timestamp_ns,
            tick,
            tau_s_nm,
            theta_m_rad,
            theta_m_dot_rad_per_s,
            theta_l_rad,
        })
    } else {
        None
    };
    let last_sample_ns = b.u64(W)?;
    let sp_present = flag(b.u8(W)?, W, i, "setpoint_present")?;
    let sp_seq = b.u64(W)?;
    let sp_tau_l_d = b.f64(W)?;
    let sp_tau_g = b.f64(W)?;
    let rate_present = flag(b.u8(W)?, W, i, "setpoint_rate_present")?;
    let rate = b.f64(W)?;
    let received_ns = b.u64(W)?;
    let received_tick = b.u64(W)?;
    let setpoint = sp_present.then_some(HeldSetpointState {
        seq: sp_seq,
        tau_l_d_nm: sp_tau_l_d,
        tau_g_nm: sp_tau_g,
        tau_s_d_rate_nm_per_s: rate_present.then_some(rate),
        received_ns,
        received_tick,
    });
    let last_command_seq = opt_u64(b, i, "last_command_seq_present")?;
    let stop_present = flag(b.u8(W)?, W, i, "stop_present")?;
    let start_s = b.f64(W)?;
    let tau_l_d_start_nm = b.f64(W)?;
    let tau_g_hold_nm = b.f64(W)?;
    let torque_off = flag(b.u8(W)?, W, i, "stop_torque_off")?;
    let stop = stop_present.then_some(StopState {
        start_s,
        tau_l_d_start_nm,
        tau_g_hold_nm,
        torque_off,
    });
    let active = faults(b.u32(W)?, W, i, "faults_active")?;
    let latched = faults(b.u32(W)?, W, i, "faults_latched")?;
    let mut fault_counts = [0u64; FAULT_COUNTS];
    for v in &mut fault_counts {
        *v = b.u64(W)?;
    }
    let mut counters = [0u64; COUNTERS];
    for v in &mut counters {
        *v = b.u64(W)?;
    }
    Ok(Checkpoint {
        before_index,
        snapshot: CoreSnapshot {
            regulator: RegulatorState {
                x_hat,
                tau_m_applied_nm,
                tau_m_observer_nm,
                tau_d_hat_nm,
                transfer: Transfer {
                    old_gains,
                    carried_nm,
                    offset_nm,
                    step,
                    steps,
                },
            },
            tuning,
            retuned_count,
            retuned_after_tick,
            last_sample,
            last_sample_ns,
            setpoint,
            last_command_seq,
            stop,
            active,
            latched,
            fault_counts,
            counters: counters_from_array(counters),
            command_seq: b.u64(W)?,
            state_seq: b.u64(W)?,
            last_event_ns: b.u64(W)?,
            tau_m_nm: b.f64(W)?,
            tau_l_d_nm: b.f64(W)?,
            tau_g_nm: b.f64(W)?,
            tau_s_d_nm: b.f64(W)?,
            link_acceleration: (
                b.f64(W)?,
                b.f64(W)?,
                b.f64(W)?,
                flag(b.u8(W)?, W, i, "link_acceleration_initialised")?,
            ),
            interaction: {
                let present = flag(b.u8(W)?, W, i, "interaction_present")?;
                let held = HeldInteractionState {
                    seq: b.u64(W)?,
                    tick: b.u64(W)?,
                    tau_l_nm: b.f64(W)?,
                    received_ns: b.u64(W)?,
                };
                present.then_some(held)
            },
            late_samples: {
                let code = b.u8(W)?;
                let law = match code {
                    0 => LawInForce::Nominal,
                    1 => LawInForce::Fallback,
                    _ => return Err(bad(W, i, "late_samples_law", u64::from(code))),
                };
                MonitorState {
                    law,
                    missed_per_sample: b.f64(W)?,
                    gap_change_per_sample: b.f64(W)?,
                    last_missed_periods: b.u32(W)?,
                    samples_missed: flag(b.u8(W)?, W, i, "late_samples_missed")?,
                    switched_at_s: b.f64(W)?,
                    switches: b.u64(W)?,
                }
            },
            schedule: ScheduleState {
                engaged: flag(b.u8(W)?, W, i, "schedule_engaged")?,
                point: b.u32(W)?,
                switched_at_tick: b.u64(W)?,
                switches: b.u64(W)?,
                link_inertia_kg_m2: b.f64(W)?,
            },
        },
    })
}

/// Reads a whole file.
pub fn decode(bytes: &[u8]) -> Result<BlackBoxFile, FormatError> {
    let mut b = In { bytes, offset: 0 };
    let magic: [u8; 8] = match b.array::<8>("magic") {
        Ok(m) => m,
        Err(_) => {
            return Err(FormatError::BadMagic {
                found: bytes[..bytes.len().min(8)].to_vec(),
            });
        }
    };
    if magic != MAGIC {
        return Err(FormatError::BadMagic {
            found: magic.to_vec(),
        });
    }
    let version = b.u16("header")?;
    if version != VERSION {
        return Err(FormatError::UnsupportedVersion { found: version });
    }
    let record_size = usize::from(b.u16("header")?);
    if record_size != RECORD_SIZE {
        return Err(FormatError::WrongSize {
            what: "record size in the header",
            found: record_size,
            expected: RECORD_SIZE,
        });
    }
    let checkpoint_size = usize::from(b.u16("header")?);
    if checkpoint_size != CHECKPOINT_SIZE {
        return Err(FormatError::WrongSize {
            what: "checkpoint size in the header",
            found: checkpoint_size,
            expected: CHECKPOINT_SIZE,
        });
    }
    let joint_number = b.u8("header")?;
    let joint = JointId::new(joint_number)
        .map_err(|_| bad("header", 0, "joint", u64::from(joint_number)))?;
    let reason_code = b.u8("header")?;
    if !(1..=2).contains(&reason_code) {
        return Err(bad("header", 0, "reason", u64::from(reason_code)));
    }
    let period_ns = b.u64("header")?;
    let dumped_at_unix_ns = b.u64("header")?;
    let trigger_index = b.u64("header")?;
    let json_len = b.u32("header")? as usize;
    let json = b.take(json_len, "identity JSON")?;
    let identity: Identity =
        serde_json::from_slice(json).map_err(|e| FormatError::Identity(e.to_string()))?;
    if identity.joint != joint {
        return Err(FormatError::Inconsistent(format!(
            "joint {joint} in the fixed header, {} in the identity",
            identity.joint
        )));
    }
    let checkpoint_count = b.u32("checkpoint count")? as usize;
    let mut checkpoints = Vec::with_capacity(checkpoint_count.min(1 << 16));
    for _ in 0..checkpoint_count {
        checkpoints.push(get_checkpoint(&mut block(
            &mut b,
            CHECKPOINT_SIZE,
            "checkpoint",
        )?)?);
    }
    let record_count = b.u32("record count")? as usize;
    let mut records = Vec::with_capacity(record_count.min(1 << 24));
    for position in 0..record_count {
        let r = get_record(&mut block(&mut b, RECORD_SIZE, "record")?, position as u64)?;
        if let Some(first) = records.first().map(|f: &Record| f.index) {
            let expected = first + position as u64;
            if r.index != expected {
                return Err(FormatError::NotConsecutive {
                    position,
                    found: r.index,
                    expected,
                });
            }
        }
        records.push(r);
    }
    if b.offset != bytes.len() {
        return Err(FormatError::TrailingBytes {
            offset: b.offset,
            count: bytes.len() - b.offset,
        });
    }
    Ok(BlackBoxFile {
        joint,
        reason_code,
        period_ns,
        dumped_at_unix_ns,
        trigger_index,
        identity,
        checkpoints,
        records,
    })
}
