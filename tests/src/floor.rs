//! The "topology floor" of `exo-lab bench-loop`: the distributed loop's own shape in raw
//! UDP on loopback, so the zenoh loop can be judged against a floor with the same
//! processes, fan-out and message sizes, not only against one ping-pong. A plant-like
//! side (the calling process) sends one sensor datagram to each of N agent-like echoes
//! per period and takes their replies; a supervisor-like process sends setpoints to
//! every echo at its own rate and receives their states.
//!
//! This module holds the pure parts: the datagram format ([`Datagram`]), the encoded
//! sizes of the real protocol messages ([`topology_payload_bytes`]), the per-tick tally
//! of N replies with late and missed counting ([`ReplyTally`]), the echoes' logic
//! ([`AgentEcho`], [`SupervisorEcho`]), the documents the children print at exit
//! ([`AgentFloorReport`], [`SupervisorFloorReport`]) and the result ([`TopologyFloor`]).
//! Time is passed in as nanoseconds; the sockets, clocks and processes are in the binary
//! (`tests/src/bin/exo-lab/floor_cmd.rs`).

use protocol::{Faults, JointId, JointState, LoopTiming, Setpoint};
use serde::{Deserialize, Serialize};
use sim_plant::{LatencyHistogram, LatencySummary};
use thiserror::Error;

use crate::bench::{Figures, loop_payload_bytes};

/// What can go wrong in the pure parts.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum FloorError {
    #[error("datagram of {len} bytes is shorter than the {HEADER_BYTES}-byte header")]
    Short { len: usize },
    #[error("datagram does not start with the floor's magic bytes")]
    Magic,
    #[error("datagram of unknown kind {0}")]
    Kind(u8),
    #[error("datagram with unknown flags {0:#04x}")]
    Flags(u8),
    #[error("a datagram of {needed_bytes} bytes does not fit a {capacity_bytes}-byte buffer")]
    BufferTooSmall {
        needed_bytes: usize,
        capacity_bytes: usize,
    },
    #[error("{0} joints: must be 1 ..= {max}", max = JointId::MAX)]
    Joints(usize),
    #[error("{joints} joints x {ticks} ticks is more than the tally holds ({MAX_TALLY_SLOTS})")]
    TooManySlots { joints: usize, ticks: u64 },
    #[error("encoding a reference message: {0}")]
    Encode(String),
}

/// The first bytes of every floor datagram: anything else on the port is rejected.
pub const MAGIC: [u8; 2] = *b"TF";

/// The fixed header: magic (2), kind (1), flags (1), joint index (2, little endian),
/// sequence number (8, little endian), send stamp in nanoseconds (8, little endian).
pub const HEADER_BYTES: usize = 22;

/// The largest datagram the floor sends or reads (the protocol's messages are far below).
pub const MAX_DATAGRAM_BYTES: usize = 2048;

/// Flag: the datagram belongs to the warm-up, not to the measurement.
const FLAG_WARMUP: u8 = 1;

/// The padding after the header (a recognisable pattern in a capture).
const PAD_BYTE: u8 = 0xA5;

/// What a datagram is, after the message of the real system it stands for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// Plant to agent (`SensorSample`); `seq` is the plant's tick.
    Sensor = 1,
    /// Agent to plant (`MotorCommand`); echoes the sensor's `seq` and stamp.
    Command = 2,
    /// Supervisor to agent (`Setpoint`); the stamp is the sender's UNIX time, ns.
    Setpoint = 3,
    /// Agent to supervisor (`JointState`); the stamp is the sender's UNIX time, ns.
    State = 4,
    /// Plant to the echoes: exit now.
    Stop = 5,
}

impl Kind {
    fn from_tag(tag: u8) -> Result<Self, FloorError> {
        Ok(match tag {
            1 => Kind::Sensor,
            2 => Kind::Command,
            3 => Kind::Setpoint,
            4 => Kind::State,
            5 => Kind::Stop,
            other => return Err(FloorError::Kind(other)),
        })
    }
}

/// One floor datagram's header (the rest of the datagram is padding to the size of the
/// message it stands for).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Datagram {
    pub kind: Kind,
    /// Sent during the warm-up: not measured.
    pub warmup: bool,
    /// Joint index, 0-based.
    pub joint: u16,
    pub seq: u64,
    /// Sensor and command: the plant's clock; setpoint and state: UNIX time, ns.
    pub stamp_ns: u64,
}

impl Datagram {
    pub fn new(kind: Kind, joint: u16, seq: u64, stamp_ns: u64) -> Self {
        Self {
            kind,
            warmup: false,
            joint,
            seq,
            stamp_ns,
        }
    }

    pub fn stop() -> Self {
        Self::new(Kind::Stop, 0, 0, 0)
    }

    /// Bytes the datagram takes for a message of `size_bytes`: the size, or the header
    /// when the size is smaller.
    pub fn len_for(size_bytes: usize) -> usize {
        size_bytes.max(HEADER_BYTES)
    }

    /// Writes the datagram, padded to [`Datagram::len_for`]`(size_bytes)`, at the start of
    /// `buf`; returns its length. No allocation.
    pub fn write(&self, size_bytes: usize, buf: &mut [u8]) -> Result<usize, FloorError> {
        let len = Self::len_for(size_bytes);
        let capacity_bytes = buf.len();
        let out = buf.get_mut(..len).ok_or(FloorError::BufferTooSmall {
            needed_bytes: len,
            capacity_bytes,
        })?;
        let (header, pad) = out.split_at_mut(HEADER_BYTES);
        header[..2].copy_from_slice(&MAGIC);
        header[2] = self.kind as u8;
        header[3] = if self.warmup { FLAG_WARMUP } else { 0 };
        header[4..6].copy_from_slice(&self.joint.to_le_bytes());
        header[6..14].copy_from_slice(&self.seq.to_le_bytes());
        header[14..22].copy_from_slice(&self.stamp_ns.to_le_bytes());
        pad.fill(PAD_BYTE);
        Ok(len)
    }

    /// Reads a datagram's header; short, foreign or unknown datagrams are errors.
    pub fn parse(bytes: &[u8]) -> Result<Self, FloorError> {
        let short = FloorError::Short { len: bytes.len() };
        let header: &[u8; HEADER_BYTES] = bytes
            .get(..HEADER_BYTES)
            .and_then(|h| h.try_into().ok())
            .ok_or(short)?;
        if header[..2] != MAGIC {
            return Err(FloorError::Magic);
        }
        let kind = Kind::from_tag(header[2])?;
        let flags = header[3];
        if flags & !FLAG_WARMUP != 0 {
            return Err(FloorError::Flags(flags));
        }
        let u64_at = |at: usize| {
            let mut b = [0u8; 8];
            b.copy_from_slice(&header[at..at + 8]);
            u64::from_le_bytes(b)
        };
        Ok(Self {
            kind,
            warmup: flags & FLAG_WARMUP != 0,
            joint: u16::from_le_bytes([header[4], header[5]]),
            seq: u64_at(6),
            stamp_ns: u64_at(14),
        })
    }
}

/// Encoded sizes of the four messages of the loop's topology, with representative values
/// (postcard varints grow with the values: a few seconds into a run).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TopologyBytes {
    /// `SensorSample`, plant to agent, every tick.
    pub sensor: usize,
    /// `MotorCommand`, agent to plant, every tick.
    pub command: usize,
    /// `Setpoint`, supervisor to agent, at the supervisor's rate.
    pub setpoint: usize,
    /// `JointState`, agent to supervisor, every few sensor samples.
    pub state: usize,
}

pub fn topology_payload_bytes() -> Result<TopologyBytes, FloorError> {
    let encode_error = |e: &dyn std::fmt::Display| FloorError::Encode(e.to_string());
    let loop_bytes = loop_payload_bytes().map_err(|e| encode_error(&e))?;
    let joint = JointId::new(1).map_err(|e| encode_error(&e))?;
    // 5 s into a run: the supervisor at 250 Hz, the agent reporting every 4th of 5000
    // samples at 1 kHz; the supervisor sends no derivative (supervisor/src/machine.rs).
    let setpoint = Setpoint {
        joint,
        seq: 1_250,
        timestamp_ns: 5_000_345_678,
        tau_l_d_nm: 1.5,
        tau_g_nm: -7.25,
        tau_s_d_dot_nm_per_s: None,
        link_inertia_kg_m2: None,
    };
    let state = JointState {
        joint,
        seq: 1_250,
        timestamp_ns: 5_000_456_789,
        sensor_seq: 5_000,
        sensor_tick: 5_000,
        setpoint_seq: Some(1_250),
        theta_l_rad: 0.1,
        tau_s_nm: 12.345,
        tau_s_hat_nm: 12.3,
        tau_s_dot_hat_nm_per_s: 4.5,
        tau_lg_hat_nm: -6.8,
        tau_l_d_nm: 1.5,
        tau_g_nm: -7.25,
        tau_m_nm: -23.4,
        faults_active: Faults::NONE,
        faults_latched: Faults::NONE,
        timing: LoopTiming {
            period_jitter_p99_us: 35.0,
            period_jitter_max_us: 120.0,
            late_count: 2,
            missed_count: 0,
        },
    };
    let len = |r: Result<Vec<u8>, protocol::WireError>| r.map(|v| v.len());
    Ok(TopologyBytes {
        sensor: loop_bytes.sensor,
        command: loop_bytes.command,
        setpoint: len(protocol::encode(&setpoint)).map_err(|e| encode_error(&e))?,
        state: len(protocol::encode(&state)).map_err(|e| encode_error(&e))?,
    })
}

/// The most (joint, tick) slots a [`ReplyTally`] takes: 8 bytes each, 512 MiB at most
/// (32 joints at 1 kHz for 35 minutes).
pub const MAX_TALLY_SLOTS: u64 = 1 << 26;

/// A slot whose sensor was not sent (yet).
const UNSENT: u64 = u64::MAX;
/// A slot whose reply arrived.
const ANSWERED: u64 = u64::MAX - 1;

/// What a reply was, to the tally.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplyOutcome {
    /// The first reply to a sensor sent: its latency was recorded.
    Measured { latency_ns: u64 },
    /// A second reply to the same sensor.
    Duplicate,
    /// A reply to no sensor sent (unknown joint, tick out of range or never sent).
    Stray,
}

/// The plant-like side's bookkeeping: the send instant of every joint's sensor of every
/// tick, the replies' latencies, and the late and missed counts. Preallocated; nothing
/// allocates per tick.
///
/// Late follows the plant's definition of a late command: at each tick's deadline, one
/// late per joint whose reply to the previous tick has not arrived (the plant would hold
/// the previous command). Missed: replies that never arrived by [`ReplyTally::finish`].
/// The caller calls [`ReplyTally::deadline`] for ticks `0 ..= ticks` (the last one a
/// period after the last send, so the last tick is judged like the others); every missed
/// reply is then also late.
#[derive(Debug, Clone)]
pub struct ReplyTally {
    joints: usize,
    ticks: u64,
    /// Tick-major: slot `tick * joints + joint` holds the send instant, ns, or
    /// [`UNSENT`] / [`ANSWERED`].
    slots: Vec<u64>,
    histogram: LatencyHistogram,
    replies: u64,
    late: u64,
    duplicates: u64,
    strays: u64,
    last_deadline: Option<u64>,
}

/// The tally's figures at the end.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TallyFigures {
    pub joints: usize,
    pub ticks: u64,
    pub latency: LatencySummary,
    pub replies: u64,
    pub late: u64,
    pub missed: u64,
    pub duplicates: u64,
    pub strays: u64,
}

impl ReplyTally {
    pub fn new(joints: usize, ticks: u64) -> Result<Self, FloorError> {
        if joints == 0 || joints > usize::from(JointId::MAX) {
            return Err(FloorError::Joints(joints));
        }
        let too_many = FloorError::TooManySlots { joints, ticks };
        let slots = u64::try_from(joints)
            .ok()
            .and_then(|j| j.checked_mul(ticks))
            .filter(|&n| n <= MAX_TALLY_SLOTS)
            .and_then(|n| usize::try_from(n).ok())
            .ok_or(too_many)?;
        Ok(Self {
            joints,
            ticks,
            slots: vec![UNSENT; slots],
            histogram: LatencyHistogram::new(),
            replies: 0,
            late: 0,
            duplicates: 0,
            strays: 0,
            last_deadline: None,
        })
    }

    fn index(&self, joint: usize, tick: u64) -> Option<usize> {
        if joint >= self.joints || tick >= self.ticks {
            return None;
        }
        usize::try_from(tick)
            .ok()?
            .checked_mul(self.joints)?
            .checked_add(joint)
    }

    /// Tick `tick`'s deadline has come (before its sensors are sent): counts one late per
    /// joint whose reply to tick `tick - 1` has not arrived; returns how many. A deadline
    /// at or before one already seen counts nothing.
    pub fn deadline(&mut self, tick: u64) -> u64 {
        if self.last_deadline.is_some_and(|last| tick <= last) {
            return 0;
        }
        self.last_deadline = Some(tick);
        let Some(previous) = tick.checked_sub(1) else {
            return 0;
        };
        let Some(first) = self.index(0, previous) else {
            return 0;
        };
        let late = self.slots[first..first + self.joints]
            .iter()
            .filter(|&&s| s != ANSWERED)
            .count() as u64;
        self.late += late;
        late
    }

    /// `joint`'s sensor of `tick` was sent at `at_ns`; `false` when out of range or already
    /// sent.
    pub fn sent(&mut self, joint: usize, tick: u64, at_ns: u64) -> bool {
        match self.index(joint, tick) {
            Some(i) if self.slots[i] == UNSENT => {
                self.slots[i] = at_ns.min(ANSWERED - 1);
                true
            }
            _ => false,
        }
    }

    /// `joint`'s reply to `tick` arrived at `at_ns`.
    pub fn reply(&mut self, joint: usize, tick: u64, at_ns: u64) -> ReplyOutcome {
        let Some(i) = self.index(joint, tick) else {
            self.strays += 1;
            return ReplyOutcome::Stray;
        };
        match self.slots[i] {
            UNSENT => {
                self.strays += 1;
                ReplyOutcome::Stray
            }
            ANSWERED => {
                self.duplicates += 1;
                ReplyOutcome::Duplicate
            }
            sent_ns => {
                let latency_ns = at_ns.saturating_sub(sent_ns);
                self.histogram.record_ns(latency_ns);
                self.slots[i] = ANSWERED;
                self.replies += 1;
                ReplyOutcome::Measured { latency_ns }
            }
        }
    }

    /// The figures so far; replies not arrived are missed.
    pub fn finish(&self) -> TallyFigures {
        let missed = self.slots.iter().filter(|&&s| s != ANSWERED).count() as u64;
        TallyFigures {
            joints: self.joints,
            ticks: self.ticks,
            latency: self.histogram.summary(),
            replies: self.replies,
            late: self.late,
            missed,
            duplicates: self.duplicates,
            strays: self.strays,
        }
    }
}

/// One-way latency from a sender's UNIX-time stamp to the receiver's (one machine, one
/// clock); a stamp in the future reads as zero.
pub fn one_way_ns(sent_unix_ns: u64, now_unix_ns: u64) -> u64 {
    now_unix_ns.saturating_sub(sent_unix_ns)
}

/// What an agent-like echo printed at exit (`exo-lab udp-agent`, one JSON line).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentFloorReport {
    /// Joint index, 0-based.
    pub joint: u16,
    pub pid: u32,
    /// Sensor datagrams answered, warm-up included.
    pub sensors: u64,
    /// Command datagrams sent (one per sensor).
    pub commands: u64,
    /// State datagrams sent to the supervisor-like process.
    pub states: u64,
    /// Setpoint datagrams received, warm-up included.
    pub setpoints: u64,
    /// One-way latency of the setpoints received after the first measured sensor.
    pub setpoint_latency_us: LatencySummary,
    /// Datagrams that were not the floor's, or not for this joint.
    pub rejected: u64,
    pub send_failures: u64,
    /// Ended by a stop datagram (`false`: by its timeout).
    pub stopped: bool,
}

/// What an agent-like echo does with a datagram.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AgentEvent {
    /// Send `command` to the sender at once, then `state` (its stamp still to be set)
    /// to the supervisor-like process.
    Answer {
        command: Datagram,
        state: Option<Datagram>,
    },
    Setpoint,
    Stop,
    Rejected,
}

/// The agent-like echo's logic: answers sensors, counts and times setpoints.
#[derive(Debug, Clone)]
pub struct AgentEcho {
    joint: u16,
    state_every: u32,
    has_supervisor: bool,
    /// A measured (non-warm-up) sensor has arrived: setpoints are timed from here on.
    measuring: bool,
    setpoint_latency: LatencyHistogram,
    report: AgentFloorReport,
}

impl AgentEcho {
    /// `state_every`: a state after every `state_every`-th sensor (0 reads as 1).
    pub fn new(joint: u16, state_every: u32, has_supervisor: bool, pid: u32) -> Self {
        Self {
            joint,
            state_every: state_every.max(1),
            has_supervisor,
            measuring: false,
            setpoint_latency: LatencyHistogram::new(),
            report: AgentFloorReport {
                joint,
                pid,
                sensors: 0,
                commands: 0,
                states: 0,
                setpoints: 0,
                setpoint_latency_us: LatencyHistogram::new().summary(),
                rejected: 0,
                send_failures: 0,
                stopped: false,
            },
        }
    }

    /// A datagram received at `now_unix_ns`.
    pub fn on_datagram(&mut self, bytes: &[u8], now_unix_ns: u64) -> AgentEvent {
        let Ok(d) = Datagram::parse(bytes) else {
            self.report.rejected += 1;
            return AgentEvent::Rejected;
        };
        match d.kind {
            Kind::Sensor if d.joint == self.joint => {
                self.measuring |= !d.warmup;
                self.report.sensors += 1;
                self.report.commands += 1;
                let command = Datagram {
                    kind: Kind::Command,
                    ..d
                };
                let state = (self.has_supervisor
                    && self
                        .report
                        .sensors
                        .is_multiple_of(u64::from(self.state_every)))
                .then(|| {
                    let seq = self.report.states;
                    self.report.states += 1;
                    Datagram {
                        warmup: d.warmup,
                        ..Datagram::new(Kind::State, self.joint, seq, 0)
                    }
                });
                AgentEvent::Answer { command, state }
            }
            Kind::Setpoint if d.joint == self.joint => {
                self.report.setpoints += 1;
                if self.measuring {
                    self.setpoint_latency
                        .record_ns(one_way_ns(d.stamp_ns, now_unix_ns));
                }
                AgentEvent::Setpoint
            }
            Kind::Stop => {
                self.report.stopped = true;
                AgentEvent::Stop
            }
            _ => {
                self.report.rejected += 1;
                AgentEvent::Rejected
            }
        }
    }

    /// A datagram could not be sent.
    pub fn note_send_failure(&mut self) {
        self.report.send_failures += 1;
    }

    pub fn report(&self) -> AgentFloorReport {
        AgentFloorReport {
            setpoint_latency_us: self.setpoint_latency.summary(),
            ..self.report
        }
    }
}

/// What the supervisor-like process printed at exit (`exo-lab udp-supervisor`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SupervisorFloorReport {
    pub pid: u32,
    /// Setpoint datagrams sent, over every agent.
    pub setpoints: u64,
    /// Deadlines skipped because the process fell more than a period behind.
    pub skipped_deadlines: u64,
    /// State datagrams received, warm-up included.
    pub states: u64,
    /// One-way latency of the measured (non-warm-up) states.
    pub state_latency_us: LatencySummary,
    pub rejected: u64,
    pub send_failures: u64,
    pub stopped: bool,
}

/// What the supervisor-like process does with a datagram.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SupervisorEvent {
    State,
    Stop,
    Rejected,
}

/// The supervisor-like process's sending side (its own thread): what it sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SetpointCounts {
    pub setpoints: u64,
    pub skipped_deadlines: u64,
    pub send_failures: u64,
}

/// The round to send after `sent_round`, `elapsed_ns` after the first deadline, and the
/// rounds skipped: the next one, unless the sender is more than a period behind, when it
/// skips to the latest deadline passed (it does not send a burst to catch up).
pub fn next_round(sent_round: u64, elapsed_ns: u64, period_ns: u64) -> (u64, u64) {
    let next = sent_round.saturating_add(1);
    let current = elapsed_ns / period_ns.max(1);
    if current > next {
        (current, current - next)
    } else {
        (next, 0)
    }
}

/// The supervisor-like process's receiving side: times the states.
#[derive(Debug, Clone)]
pub struct SupervisorEcho {
    joints: usize,
    state_latency: LatencyHistogram,
    report: SupervisorFloorReport,
}

impl SupervisorEcho {
    pub fn new(joints: usize, pid: u32) -> Self {
        Self {
            joints,
            state_latency: LatencyHistogram::new(),
            report: SupervisorFloorReport {
                pid,
                setpoints: 0,
                skipped_deadlines: 0,
                states: 0,
                state_latency_us: LatencyHistogram::new().summary(),
                rejected: 0,
                send_failures: 0,
                stopped: false,
            },
        }
    }

    /// A datagram received at `now_unix_ns`.
    pub fn on_datagram(&mut self, bytes: &[u8], now_unix_ns: u64) -> SupervisorEvent {
        let Ok(d) = Datagram::parse(bytes) else {
            self.report.rejected += 1;
            return SupervisorEvent::Rejected;
        };
        match d.kind {
            Kind::State if usize::from(d.joint) < self.joints => {
                self.report.states += 1;
                if !d.warmup {
                    self.state_latency
                        .record_ns(one_way_ns(d.stamp_ns, now_unix_ns));
                }
                SupervisorEvent::State
            }
            Kind::Stop => {
                self.report.stopped = true;
                SupervisorEvent::Stop
            }
            _ => {
                self.report.rejected += 1;
                SupervisorEvent::Rejected
            }
        }
    }

    /// The document, with what the sending side sent.
    pub fn report(&self, sent: SetpointCounts) -> SupervisorFloorReport {
        SupervisorFloorReport {
            setpoints: sent.setpoints,
            skipped_deadlines: sent.skipped_deadlines,
            send_failures: sent.send_failures,
            state_latency_us: self.state_latency.summary(),
            ..self.report
        }
    }
}

/// Summaries of several histograms as one: counts summed, mean weighted by count, each
/// percentile and the maximum the worst of them. A percentile of the pooled records is
/// never above the largest of the parts' percentiles, so this bounds it from above
/// (never flattering, like the histogram's own bucket edges).
pub fn worst_of(summaries: impl IntoIterator<Item = LatencySummary>) -> LatencySummary {
    let worst = |a: Option<f64>, b: Option<f64>| match (a, b) {
        (Some(a), Some(b)) => Some(a.max(b)),
        (a, b) => a.or(b),
    };
    let mut out = LatencyHistogram::new().summary();
    let mut weighted_sum_us = 0.0;
    for s in summaries {
        out.count += s.count;
        if let Some(mean) = s.mean_us {
            weighted_sum_us += mean * s.count as f64;
        }
        out.p50_us = worst(out.p50_us, s.p50_us);
        out.p99_us = worst(out.p99_us, s.p99_us);
        out.p999_us = worst(out.p999_us, s.p999_us);
        out.max_us = worst(out.max_us, s.max_us);
    }
    out.mean_us = (out.count > 0).then(|| weighted_sum_us / out.count as f64);
    out
}

/// Everything [`TopologyFloor::build`] reads.
#[derive(Debug, Clone)]
pub struct FloorInputs {
    pub period_ns: u64,
    pub state_every: u32,
    /// `None`: the run had no supervisor-like process.
    pub supervisor_hz: Option<f64>,
    pub sizes: TopologyBytes,
    pub tally: TallyFigures,
    /// Datagrams the plant-like side received that were no reply of the run.
    pub plant_rejected: u64,
    pub plant_send_failures: u64,
    pub agents: Vec<AgentFloorReport>,
    pub supervisor: Option<SupervisorFloorReport>,
}

/// The topology floor (`exo-lab topology-floor --json`); latencies in microseconds, in
/// the shape of the bench report's figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TopologyFloor {
    pub joints: usize,
    pub period_us: f64,
    /// Measured ticks (the warm-up not counted).
    pub ticks: u64,
    pub sizes_bytes: TopologyBytes,
    /// Sensor sent to its reply received, every joint, every measured tick.
    pub latency_us: Figures,
    /// First replies to the measured sensors (`replies + missed = joints * ticks`).
    pub replies: u64,
    /// Sum over the joints: ticks whose reply had not arrived by the next deadline.
    pub late: u64,
    /// Sum over the joints: replies that never arrived.
    pub missed: u64,
    pub duplicate_replies: u64,
    /// Datagrams at the plant-like side that were no reply to a measured sensor (late
    /// warm-up replies excepted).
    pub stray_datagrams: u64,
    /// Datagrams the plant-like side could not send.
    pub send_failures: u64,
    /// An agent-like echo sends a state after every `state_every`-th sensor.
    pub state_every: u32,
    /// `None`: no supervisor-like process in the run.
    pub supervisor_hz: Option<f64>,
    /// One-way, agent-like to supervisor-like, measured states (`None`: no supervisor).
    pub state_latency_us: Option<Figures>,
    /// Sum over the agents: states sent, warm-up included.
    pub states_sent: u64,
    /// States the supervisor-like process received, warm-up included.
    pub states_received: Option<u64>,
    /// One-way, supervisor-like to agent-like, after each agent's first measured sensor:
    /// counts summed, percentiles the worst agent's ([`worst_of`]).
    pub setpoint_latency_us: Option<Figures>,
    /// Setpoints the supervisor-like process sent, over every agent.
    pub setpoints_sent: Option<u64>,
    /// Sum over the agents: setpoints received, warm-up included.
    pub setpoints_received: u64,
    /// Every agent-like echo's own document, by joint.
    pub agents: Vec<AgentFloorReport>,
    pub supervisor: Option<SupervisorFloorReport>,
}

impl TopologyFloor {
    pub fn build(inputs: FloorInputs) -> Self {
        let FloorInputs {
            period_ns,
            state_every,
            supervisor_hz,
            sizes,
            tally,
            plant_rejected,
            plant_send_failures,
            mut agents,
            supervisor,
        } = inputs;
        agents.sort_by_key(|a| a.joint);
        let has_supervisor = supervisor_hz.is_some() || supervisor.is_some();
        Self {
            joints: tally.joints,
            period_us: period_ns as f64 / 1e3,
            ticks: tally.ticks,
            sizes_bytes: sizes,
            latency_us: Figures::from(tally.latency),
            replies: tally.replies,
            late: tally.late,
            missed: tally.missed,
            duplicate_replies: tally.duplicates,
            stray_datagrams: tally.strays + plant_rejected,
            send_failures: plant_send_failures,
            state_every,
            supervisor_hz,
            state_latency_us: supervisor.map(|s| Figures::from(s.state_latency_us)),
            states_sent: agents.iter().map(|a| a.states).sum(),
            states_received: supervisor.map(|s| s.states),
            setpoint_latency_us: has_supervisor
                .then(|| Figures::from(worst_of(agents.iter().map(|a| a.setpoint_latency_us)))),
            setpoints_sent: supervisor.map(|s| s.setpoints),
            setpoints_received: agents.iter().map(|a| a.setpoints).sum(),
            agents,
            supervisor,
        }
    }

    /// The human-readable summary.
    pub fn lines(&self) -> Vec<String> {
        let s = &self.sizes_bytes;
        let mut lines = vec![
            format!(
                "{} joints, period {} us, {} ticks; sizes sensor {} / command {} / setpoint {} / state {} bytes",
                self.joints, self.period_us, self.ticks, s.sensor, s.command, s.setpoint, s.state
            ),
            format!("loop (raw UDP, N echoes): {}", self.latency_us.line()),
            format!(
                "replies {}, late {}, missed {}, duplicates {}, strays {}, send failures {}",
                self.replies,
                self.late,
                self.missed,
                self.duplicate_replies,
                self.stray_datagrams,
                self.send_failures
            ),
        ];
        match (&self.state_latency_us, &self.setpoint_latency_us) {
            (Some(state), Some(setpoint)) => {
                lines.push(format!("state one-way:    {}", state.line()));
                lines.push(format!(
                    "setpoint one-way: {} (worst agent)",
                    setpoint.line()
                ));
                lines.push(format!(
                    "states sent {} received {}; setpoints sent {} received {}",
                    self.states_sent,
                    self.states_received.unwrap_or(0),
                    self.setpoints_sent.unwrap_or(0),
                    self.setpoints_received
                ));
            }
            _ => lines.push(String::from("no supervisor-like process")),
        }
        lines
    }
}

/// The CPU list in `taskset -c -p PID`'s answer (`pid 42's current affinity list: 0,1`).
pub fn parse_taskset_list(text: &str) -> Option<&str> {
    let (_, list) = text.trim().rsplit_once(": ")?;
    let list = list.trim();
    (!list.is_empty()
        && list
            .chars()
            .all(|c| c.is_ascii_digit() || c == ',' || c == '-'))
    .then_some(list)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// A deterministic stream of numbers (xorshift), for the randomised checks.
    struct Xorshift(u64);

    impl Xorshift {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0
        }
    }

    #[test]
    fn datagrams_round_trip_padded_to_their_size() {
        let sizes = topology_payload_bytes().unwrap();
        let mut buf = [0u8; MAX_DATAGRAM_BYTES];
        let kinds = [
            (Kind::Sensor, sizes.sensor),
            (Kind::Command, sizes.command),
            (Kind::Setpoint, sizes.setpoint),
            (Kind::State, sizes.state),
            (Kind::Stop, 0),
        ];
        for (i, (kind, size)) in kinds.into_iter().enumerate() {
            for warmup in [false, true] {
                let d = Datagram {
                    warmup,
                    ..Datagram::new(kind, 31, u64::MAX - i as u64, 1 << 60)
                };
                let len = d.write(size, &mut buf).unwrap();
                assert_eq!(len, size.max(HEADER_BYTES));
                assert!(buf[HEADER_BYTES..len].iter().all(|&b| b == PAD_BYTE));
                assert_eq!(Datagram::parse(&buf[..len]).unwrap(), d);
            }
        }
        // The protocol's messages are all larger than the header: no size is inflated.
        for size in [sizes.sensor, sizes.command, sizes.setpoint, sizes.state] {
            assert!(size > HEADER_BYTES, "{sizes:?}");
        }
        assert!(sizes.state > sizes.setpoint);
    }

    #[test]
    fn bad_and_short_datagrams_are_rejected() {
        let mut buf = [0u8; 64];
        let len = Datagram::new(Kind::Sensor, 2, 7, 9)
            .write(40, &mut buf)
            .unwrap();
        for short in 0..HEADER_BYTES {
            assert_eq!(
                Datagram::parse(&buf[..short]),
                Err(FloorError::Short { len: short })
            );
        }
        let mut bad = buf;
        bad[0] = b'X';
        assert_eq!(Datagram::parse(&bad[..len]), Err(FloorError::Magic));
        let mut bad = buf;
        bad[2] = 0;
        assert_eq!(Datagram::parse(&bad[..len]), Err(FloorError::Kind(0)));
        bad[2] = 6;
        assert_eq!(Datagram::parse(&bad[..len]), Err(FloorError::Kind(6)));
        let mut bad = buf;
        bad[3] = 0x82;
        assert_eq!(Datagram::parse(&bad[..len]), Err(FloorError::Flags(0x82)));
        // A buffer too small to write into.
        assert_eq!(
            Datagram::stop().write(100, &mut buf),
            Err(FloorError::BufferTooSmall {
                needed_bytes: 100,
                capacity_bytes: 64
            })
        );
        // Random bytes, with and without the magic, never panic.
        let mut rng = Xorshift(0x5EED);
        for round in 0..5_000 {
            let len = (rng.next() % 40) as usize;
            let mut bytes = [0u8; 40];
            for b in bytes.iter_mut() {
                *b = rng.next() as u8;
            }
            if round % 2 == 0 {
                bytes[..2].copy_from_slice(&MAGIC);
            }
            if let Ok(d) = Datagram::parse(&bytes[..len]) {
                assert!(len >= HEADER_BYTES);
                let mut again = [0u8; 40];
                let n = d.write(len, &mut again).unwrap();
                assert_eq!(again[..HEADER_BYTES], bytes[..HEADER_BYTES]);
                assert_eq!(n, len);
            }
        }
    }

    const PERIOD_NS: u64 = 1_000_000;

    #[test]
    fn tally_of_replies_all_on_time() {
        let mut tally = ReplyTally::new(2, 3).unwrap();
        for tick in 0..=3 {
            assert_eq!(tally.deadline(tick), 0);
            if tick == 3 {
                break;
            }
            for joint in 0..2 {
                let sent = tick * PERIOD_NS + joint as u64 * 10_000;
                assert!(tally.sent(joint, tick, sent));
                assert_eq!(
                    tally.reply(joint, tick, sent + 50_500),
                    ReplyOutcome::Measured { latency_ns: 50_500 }
                );
            }
        }
        let f = tally.finish();
        assert_eq!((f.replies, f.late, f.missed), (6, 0, 0));
        assert_eq!((f.duplicates, f.strays), (0, 0));
        assert_eq!(f.latency.count, 6);
        assert_eq!(f.latency.p50_us, Some(50.5));
        assert_eq!(f.latency.max_us, Some(50.5));
    }

    #[test]
    fn tally_counts_late_and_missed_as_the_plant_does() {
        // 2 joints, 3 ticks. Joint 1's reply to tick 0 comes after tick 1's deadline
        // (late, still measured); joint 1's reply to tick 1 never comes (late, missed);
        // joint 0's reply to tick 2 never comes (late at the final deadline, missed).
        let mut tally = ReplyTally::new(2, 3).unwrap();
        tally.deadline(0);
        tally.sent(0, 0, 0);
        tally.sent(1, 0, 1_000);
        assert!(!tally.sent(1, 0, 2_000), "sent twice");
        assert_eq!(
            tally.reply(0, 0, 100_000),
            ReplyOutcome::Measured {
                latency_ns: 100_000
            }
        );
        assert_eq!(tally.deadline(1), 1);
        // A repeated deadline counts nothing more.
        assert_eq!(tally.deadline(1), 0);
        assert_eq!(
            tally.reply(1, 0, PERIOD_NS + 201_000),
            ReplyOutcome::Measured {
                latency_ns: PERIOD_NS + 200_000
            }
        );
        tally.sent(0, 1, PERIOD_NS + 1);
        tally.sent(1, 1, PERIOD_NS + 2);
        tally.reply(0, 1, PERIOD_NS + 60_001);
        assert_eq!(
            tally.reply(0, 1, PERIOD_NS + 70_000),
            ReplyOutcome::Duplicate
        );
        assert_eq!(tally.deadline(2), 1);
        tally.sent(0, 2, 2 * PERIOD_NS);
        tally.sent(1, 2, 2 * PERIOD_NS);
        tally.reply(1, 2, 2 * PERIOD_NS + 40_000);
        // Replies to nothing sent: a joint out of range, a tick out of range.
        assert_eq!(tally.reply(2, 0, 0), ReplyOutcome::Stray);
        assert_eq!(tally.reply(0, 3, 0), ReplyOutcome::Stray);
        assert_eq!(tally.deadline(3), 1);
        // Past the ticks, deadlines count nothing.
        assert_eq!(tally.deadline(4), 0);
        let f = tally.finish();
        assert_eq!(f.replies, 4);
        assert_eq!(f.late, 3);
        assert_eq!(f.missed, 2);
        assert_eq!(f.duplicates, 1);
        assert_eq!(f.strays, 2);
        assert_eq!(f.replies + f.missed, 2 * 3);
        assert_eq!(f.latency.count, 4);
        assert_eq!(f.latency.max_us, Some(1_200.0));
    }

    #[test]
    fn tally_matches_a_direct_count_over_random_schedules() {
        let mut rng = Xorshift(42);
        for _ in 0..200 {
            let joints = 1 + (rng.next() % 5) as usize;
            let ticks = 1 + rng.next() % 20;
            // Per (tick, joint): arrival delay in ns, or never.
            let delays: Vec<Option<u64>> = (0..ticks as usize * joints)
                .map(|_| match rng.next() % 10 {
                    0 => None,
                    1 | 2 => Some(PERIOD_NS + rng.next() % (3 * PERIOD_NS)),
                    _ => Some(rng.next() % PERIOD_NS),
                })
                .collect();
            // Events in time order: sends at the deadlines, replies at their arrival.
            let mut events: Vec<(u64, u8, u64, usize)> = Vec::new();
            for tick in 0..ticks {
                for joint in 0..joints {
                    let sent = tick * PERIOD_NS;
                    events.push((sent, 1, tick, joint));
                    if let Some(d) = delays[tick as usize * joints + joint] {
                        // A reply exactly at a deadline comes after it.
                        events.push((sent + d.max(1), 2, tick, joint));
                    }
                }
            }
            for tick in 0..=ticks {
                events.push((tick * PERIOD_NS, 0, tick, 0));
            }
            events.sort();
            let mut tally = ReplyTally::new(joints, ticks).unwrap();
            for (at, what, tick, joint) in events {
                match what {
                    0 => {
                        tally.deadline(tick);
                    }
                    1 => {
                        tally.sent(joint, tick, at);
                    }
                    _ => {
                        tally.reply(joint, tick, at);
                    }
                }
            }
            let f = tally.finish();
            let missed = delays.iter().filter(|d| d.is_none()).count() as u64;
            // Late: not arrived by the next deadline, a period after the send.
            let late = delays
                .iter()
                .filter(|d| d.is_none_or(|d| d.max(1) >= PERIOD_NS))
                .count() as u64;
            assert_eq!(f.missed, missed);
            assert_eq!(f.late, late);
            assert_eq!(f.replies + f.missed, joints as u64 * ticks);
            assert_eq!(f.latency.count, f.replies);
            assert!(f.late >= f.missed);
        }
    }

    #[test]
    fn tally_bounds() {
        assert_eq!(ReplyTally::new(0, 10).err(), Some(FloorError::Joints(0)));
        assert_eq!(ReplyTally::new(33, 10).err(), Some(FloorError::Joints(33)));
        assert!(matches!(
            ReplyTally::new(32, u64::MAX),
            Err(FloorError::TooManySlots { .. })
        ));
        assert!(matches!(
            ReplyTally::new(2, MAX_TALLY_SLOTS),
            Err(FloorError::TooManySlots { .. })
        ));
        // No ticks at all: nothing late, nothing missed.
        let mut tally = ReplyTally::new(3, 0).unwrap();
        assert_eq!(tally.deadline(0), 0);
        assert_eq!(tally.deadline(1), 0);
        let f = tally.finish();
        assert_eq!((f.replies, f.late, f.missed), (0, 0, 0));
    }

    #[test]
    fn agent_echo_answers_sends_states_and_times_setpoints() {
        let mut echo = AgentEcho::new(3, 4, true, 77);
        let mut buf = [0u8; 128];
        let sensor = |seq: u64, warmup: bool, buf: &mut [u8; 128]| {
            let d = Datagram {
                warmup,
                ..Datagram::new(Kind::Sensor, 3, seq, seq * 10)
            };
            let len = d.write(40, buf).unwrap();
            buf[..len].to_vec()
        };
        let setpoint = |stamp_ns: u64| {
            let mut b = [0u8; 64];
            let len = Datagram::new(Kind::Setpoint, 3, 1, stamp_ns)
                .write(30, &mut b)
                .unwrap();
            b[..len].to_vec()
        };
        // Warm-up: setpoints counted, not timed.
        assert_eq!(
            echo.on_datagram(&setpoint(1_000), 5_000),
            AgentEvent::Setpoint
        );
        let mut states = Vec::new();
        for seq in 0..8u64 {
            let bytes = sensor(seq, seq < 2, &mut buf);
            let AgentEvent::Answer { command, state } = echo.on_datagram(&bytes, 0) else {
                panic!("no answer to sensor {seq}");
            };
            assert_eq!(command.kind, Kind::Command);
            assert_eq!((command.joint, command.seq), (3, seq));
            assert_eq!(command.stamp_ns, seq * 10);
            assert_eq!(command.warmup, seq < 2);
            states.extend(state);
        }
        // Every 4th sensor: after the 4th and the 8th.
        assert_eq!(states.len(), 2);
        assert_eq!(states[0].kind, Kind::State);
        assert_eq!((states[0].seq, states[1].seq), (0, 1));
        assert!(!states[0].warmup);
        assert_eq!(
            echo.on_datagram(&setpoint(1_000), 31_000),
            AgentEvent::Setpoint
        );
        // A stamp in the future reads as zero.
        assert_eq!(
            echo.on_datagram(&setpoint(9_000), 8_000),
            AgentEvent::Setpoint
        );
        // Another joint's sensor, garbage, a command: rejected.
        let mut other = [0u8; 64];
        let len = Datagram::new(Kind::Sensor, 1, 0, 0)
            .write(40, &mut other)
            .unwrap();
        assert_eq!(echo.on_datagram(&other[..len], 0), AgentEvent::Rejected);
        assert_eq!(echo.on_datagram(b"hello", 0), AgentEvent::Rejected);
        let len = Datagram::new(Kind::Command, 3, 0, 0)
            .write(40, &mut other)
            .unwrap();
        assert_eq!(echo.on_datagram(&other[..len], 0), AgentEvent::Rejected);
        echo.note_send_failure();
        let len = Datagram::stop().write(0, &mut other).unwrap();
        assert_eq!(echo.on_datagram(&other[..len], 0), AgentEvent::Stop);
        let r = echo.report();
        assert_eq!((r.joint, r.pid), (3, 77));
        assert_eq!((r.sensors, r.commands, r.states), (8, 8, 2));
        assert_eq!(r.setpoints, 3);
        assert_eq!(r.setpoint_latency_us.count, 2);
        assert_eq!(r.setpoint_latency_us.max_us, Some(30.0));
        assert_eq!((r.rejected, r.send_failures), (3, 1));
        assert!(r.stopped);
        // The document reads back.
        let json = serde_json::to_string(&r).unwrap();
        assert_eq!(serde_json::from_str::<AgentFloorReport>(&json).unwrap(), r);
        // Without a supervisor: no states.
        let mut alone = AgentEcho::new(0, 1, false, 1);
        let len = Datagram::new(Kind::Sensor, 0, 0, 0)
            .write(40, &mut other)
            .unwrap();
        assert!(matches!(
            alone.on_datagram(&other[..len], 0),
            AgentEvent::Answer { state: None, .. }
        ));
    }

    #[test]
    fn supervisor_echo_times_measured_states() {
        let mut sup = SupervisorEcho::new(2, 9);
        let mut buf = [0u8; 128];
        let mut state = |joint: u16, warmup: bool, stamp_ns: u64| {
            let len = Datagram {
                warmup,
                ..Datagram::new(Kind::State, joint, 0, stamp_ns)
            }
            .write(100, &mut buf)
            .unwrap();
            buf[..len].to_vec()
        };
        let (warm, measured, foreign) = (
            state(0, true, 1_000),
            state(1, false, 1_000),
            state(2, false, 1_000),
        );
        assert_eq!(sup.on_datagram(&warm, 500_000), SupervisorEvent::State);
        assert_eq!(sup.on_datagram(&measured, 41_000), SupervisorEvent::State);
        assert_eq!(sup.on_datagram(&foreign, 41_000), SupervisorEvent::Rejected);
        assert_eq!(sup.on_datagram(&[], 0), SupervisorEvent::Rejected);
        let len = Datagram::stop().write(0, &mut buf).unwrap();
        assert_eq!(sup.on_datagram(&buf[..len], 0), SupervisorEvent::Stop);
        let r = sup.report(SetpointCounts {
            setpoints: 2,
            skipped_deadlines: 2,
            send_failures: 0,
        });
        assert_eq!((r.setpoints, r.states, r.rejected), (2, 2, 2));
        assert_eq!(r.state_latency_us.count, 1);
        assert_eq!(r.state_latency_us.max_us, Some(40.0));
        assert_eq!(r.skipped_deadlines, 2);
        assert!(r.stopped);
        let json = serde_json::to_string(&r).unwrap();
        assert_eq!(
            serde_json::from_str::<SupervisorFloorReport>(&json).unwrap(),
            r
        );
    }

    #[test]
    fn setpoint_rounds_follow_the_clock_without_bursts() {
        const P: u64 = 4_000_000;
        // On time, or less than a period late: the next round.
        assert_eq!(next_round(0, 100, P), (1, 0));
        assert_eq!(next_round(4, 5 * P + P / 2, P), (5, 0));
        // Three periods behind: the latest deadline passed, two rounds skipped.
        assert_eq!(next_round(4, 8 * P + 1, P), (8, 3));
        assert_eq!(next_round(u64::MAX, 0, P), (u64::MAX, 0));
        assert_eq!(next_round(0, 10, 0), (10, 9));
    }

    fn summary_of(values_us: &[u64]) -> LatencySummary {
        let mut h = LatencyHistogram::new();
        for &v in values_us {
            h.record_ns(v * 1_000 + 500);
        }
        h.summary()
    }

    #[test]
    fn worst_of_bounds_the_pooled_percentiles() {
        let a: Vec<u64> = (1..=100).collect();
        let b: Vec<u64> = (1..=300).map(|v| v * 3).collect();
        let pooled: Vec<u64> = a.iter().chain(&b).copied().collect();
        let w = worst_of([summary_of(&a), summary_of(&b), summary_of(&[])]);
        let p = summary_of(&pooled);
        assert_eq!(w.count, p.count);
        assert!((w.mean_us.unwrap() - p.mean_us.unwrap()).abs() < 1e-9);
        assert_eq!(w.max_us, p.max_us);
        for (worst, pooled) in [(w.p50_us, p.p50_us), (w.p99_us, p.p99_us)] {
            assert!(worst.unwrap() >= pooled.unwrap());
        }
        let none = worst_of([]);
        assert_eq!((none.count, none.mean_us, none.p99_us), (0, None, None));
    }

    fn agent(joint: u16, states: u64, setpoints: u64, latency_us: &[u64]) -> AgentFloorReport {
        AgentFloorReport {
            joint,
            pid: 100 + u32::from(joint),
            sensors: 10,
            commands: 10,
            states,
            setpoints,
            setpoint_latency_us: summary_of(latency_us),
            rejected: 0,
            send_failures: 0,
            stopped: true,
        }
    }

    #[test]
    fn floor_sums_the_processes_and_reads_back() {
        let mut tally = ReplyTally::new(2, 2).unwrap();
        for tick in 0..=2 {
            tally.deadline(tick);
            if tick < 2 {
                tally.sent(0, tick, tick * PERIOD_NS);
                tally.sent(1, tick, tick * PERIOD_NS);
                tally.reply(0, tick, tick * PERIOD_NS + 60_500);
            }
        }
        let supervisor = SupervisorFloorReport {
            pid: 99,
            setpoints: 40,
            skipped_deadlines: 0,
            states: 5,
            state_latency_us: summary_of(&[20, 30]),
            rejected: 0,
            send_failures: 0,
            stopped: true,
        };
        let floor = TopologyFloor::build(FloorInputs {
            period_ns: PERIOD_NS,
            state_every: 4,
            supervisor_hz: Some(250.0),
            sizes: topology_payload_bytes().unwrap(),
            tally: tally.finish(),
            plant_rejected: 1,
            plant_send_failures: 0,
            agents: vec![agent(1, 3, 19, &[50]), agent(0, 2, 20, &[10, 90])],
            supervisor: Some(supervisor),
        });
        assert_eq!((floor.joints, floor.ticks), (2, 2));
        assert_eq!(floor.period_us, 1_000.0);
        assert_eq!((floor.replies, floor.late, floor.missed), (2, 2, 2));
        assert_eq!(floor.latency_us.count, 2);
        assert_eq!(floor.latency_us.p99, Some(60.5));
        assert_eq!(floor.stray_datagrams, 1);
        assert_eq!(floor.states_sent, 5);
        assert_eq!(floor.states_received, Some(5));
        assert_eq!(floor.setpoints_sent, Some(40));
        assert_eq!(floor.setpoints_received, 39);
        let setpoint = floor.setpoint_latency_us.unwrap();
        assert_eq!(setpoint.count, 3);
        assert_eq!(setpoint.max, Some(90.5));
        assert_eq!(floor.state_latency_us.unwrap().count, 2);
        assert_eq!(floor.agents[0].joint, 0, "sorted by joint");
        let json = serde_json::to_string_pretty(&floor).unwrap();
        let back: TopologyFloor = serde_json::from_str(&json).unwrap();
        assert_eq!(back, floor);
        assert!(floor.lines().iter().any(|l| l.contains("state one-way")));
        // Without a supervisor: no supervisor figures.
        let alone = TopologyFloor::build(FloorInputs {
            supervisor_hz: None,
            supervisor: None,
            agents: vec![agent(0, 0, 0, &[]), agent(1, 0, 0, &[])],
            period_ns: PERIOD_NS,
            state_every: 4,
            sizes: topology_payload_bytes().unwrap(),
            tally: tally.finish(),
            plant_rejected: 0,
            plant_send_failures: 0,
        });
        assert_eq!(alone.state_latency_us, None);
        assert_eq!(alone.setpoint_latency_us, None);
        assert_eq!(alone.states_received, None);
        assert!(alone.lines().iter().any(|l| l.contains("no supervisor")));
    }

    #[test]
    fn taskset_lists() {
        assert_eq!(
            parse_taskset_list("pid 4242's current affinity list: 0,1\n"),
            Some("0,1")
        );
        assert_eq!(
            parse_taskset_list("pid 1's current affinity list: 0-3,6"),
            Some("0-3,6")
        );
        assert_eq!(parse_taskset_list("taskset: failed"), None);
        assert_eq!(
            parse_taskset_list("pid 1's current affinity mask: ff"),
            None
        );
    }
}
