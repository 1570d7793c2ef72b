//! The black-box recorder: the last seconds of one agent at full rate, kept in a
//! pre-allocated ring on the control path, handed off for writing on any fault and on
//! request, in the documented format of `docs/blackbox.md`, and replayable bit for bit
//! through the same [`AgentCore`].
//!
//! # What is recorded
//! One fixed-size [`Record`] per event the core handled: every sensor sample, every
//! supervisor setpoint and command (also those the core rejected), every retune, the
//! agent's exit, and every clock tick that changed something (a tick that changed
//! nothing, the usual case, leaves the core exactly as it was, so it is not needed to
//! replay; the replay checks that). Each record holds the event's inputs as received,
//! the agent's clock when it was handled, and the outputs after it: mode, motor torque,
//! command sequence number, the estimate, the setpoint terms in force, the active and
//! latched faults. Every [`CHECKPOINT_EVERY`] records a full [`CoreSnapshot`] of the
//! core's evolving state is kept beside the ring, so a window that starts anywhere can be
//! replayed from its first checkpoint.
//!
//! # On the control path
//! [`Recorder::record`] writes one slot of the pre-allocated ring (and now and then a
//! checkpoint slot): no allocation, no lock, no I/O. A dump is a chunked copy into a
//! second, equally pre-allocated buffer ([`COPY_CHUNK`] records per [`Recorder::poll`],
//! far ahead of the 1-2 records a period overwrites), so no single step copies the whole
//! ring; when the copy has caught up, `poll` returns the [`Dump`] and the shell hands it
//! (a move of two boxes) to a writer thread, which encodes it ([`format`]) and gives the
//! buffer back ([`Recorder::give_back`]). Without a buffer to copy into (the writer is
//! still busy), a trigger waits.
//!
//! # Triggers
//! A fault episode starts when the latched faults go from none to some (stale sensor or
//! setpoint, sensor out of range or not finite, e-stop, protective stop) and ends when a
//! reset clears them all: one dump per episode, at most `max_fault_dumps` per run.
//! Operator requests ([`Recorder::request`]) always dump (one at a time).
//!
//! Submodules: [`format`] (the file: encode, decode, errors), [`replay`] (record ==
//! replay).

pub mod format;
pub mod replay;
pub mod show;

use protocol::{Command, Faults, InteractionSample, SensorSample, Setpoint, SupervisorCommand};

use crate::agent::{AgentCore, AgentMode, CoreSnapshot};
use crate::model::Tuning;
use crate::regulator::RegulatorState;

/// A full-state checkpoint is kept every this many records.
pub const CHECKPOINT_EVERY: u64 = 500;
/// Records a dump copies per [`Recorder::poll`].
pub const COPY_CHUNK: u64 = 1024;
/// Default length of the window, s.
pub const DEFAULT_WINDOW_S: f64 = 10.0;
/// Records per control period the ring is sized for: a sample and one other event (the
/// supervisor sends a setpoint every 4 samples, commands are rare).
pub const RECORDS_PER_PERIOD: f64 = 2.0;

/// What happened (the input of one record).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    /// `AgentCore::on_sensor`.
    Sensor(SensorSample),
    /// `AgentCore::on_sensor_not_finite` (the wire decoder rejected a sample).
    SensorNotFinite,
    /// `AgentCore::on_setpoint`.
    Setpoint(Setpoint),
    /// `AgentCore::on_command`.
    Command(SupervisorCommand),
    /// `AgentCore::on_tick`.
    Tick,
    /// `AgentCore::install` of a design with this tuning.
    Retune(Tuning),
    /// `AgentCore::on_exit`.
    Exit,
    /// `AgentCore::on_interaction` (the handle sensor).
    Interaction(InteractionSample),
}

/// The kind byte of a record (see `docs/blackbox.md`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Kind {
    Sensor = 1,
    SensorNotFinite = 2,
    Setpoint = 3,
    Command = 4,
    Tick = 5,
    Retune = 6,
    Exit = 7,
    Interaction = 8,
}

impl Kind {
    pub const fn name(self) -> &'static str {
        match self {
            Kind::Sensor => "sensor",
            Kind::SensorNotFinite => "sensor-not-finite",
            Kind::Setpoint => "setpoint",
            Kind::Command => "command",
            Kind::Tick => "tick",
            Kind::Retune => "retune",
            Kind::Exit => "exit",
            Kind::Interaction => "interaction",
        }
    }

    pub const fn from_code(code: u8) -> Option<Kind> {
        Some(match code {
            1 => Kind::Sensor,
            2 => Kind::SensorNotFinite,
            3 => Kind::Setpoint,
            4 => Kind::Command,
            5 => Kind::Tick,
            6 => Kind::Retune,
            7 => Kind::Exit,
            8 => Kind::Interaction,
            _ => return None,
        })
    }
}

/// Record flag: the core used the event (`Ok`); clear when it rejected it.
pub const FLAG_ACCEPTED: u8 = 1;
/// Record flag: a motor command was sent in answer.
pub const FLAG_ANSWERED: u8 = 2;
/// Record flag: a setpoint carried `tau_s^D'` (in `values[2]`).
pub const FLAG_RATE_PRESENT: u8 = 4;
/// Record flag: the fallback law was in force after the event (`crate::fallback`).
pub const FLAG_FALLBACK_LAW: u8 = 8;
/// Record flag: a setpoint carried the link inertia (in `values[3]`).
pub const FLAG_INERTIA_PRESENT: u8 = 16;

/// Mode codes of a record.
pub const fn mode_code(mode: AgentMode) -> u8 {
    match mode {
        AgentMode::Idle => 0,
        AgentMode::Running => 1,
        AgentMode::ProtectiveStop => 2,
        AgentMode::TorqueOff => 3,
    }
}

/// The mode of a code.
pub const fn mode_of(code: u8) -> Option<AgentMode> {
    Some(match code {
        0 => AgentMode::Idle,
        1 => AgentMode::Running,
        2 => AgentMode::ProtectiveStop,
        3 => AgentMode::TorqueOff,
        _ => return None,
    })
}

/// Command codes of a record's `code` field.
pub const fn command_code(command: Command) -> u32 {
    match command {
        Command::EStop => 1,
        Command::Reset => 2,
        Command::ProtectiveStop => 3,
    }
}

/// One event and the core's outputs after it (fixed layout in the file: 152 bytes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Record {
    pub kind: Kind,
    /// [`FLAG_ACCEPTED`] | [`FLAG_ANSWERED`] | [`FLAG_RATE_PRESENT`] | [`FLAG_INERTIA_PRESENT`].
    pub flags: u8,
    /// Mode after the event ([`mode_code`]).
    pub mode: u8,
    /// Joint number of the input (0: none, or a command for every joint).
    pub joint: u8,
    /// Command code ([`command_code`]) for a command, 0 otherwise.
    pub code: u32,
    /// Record number since the agent started.
    pub index: u64,
    /// Agent clock when the event was handled, ns.
    pub now_ns: u64,
    /// Input sequence number (sample, setpoint or command).
    pub seq: u64,
    /// Input timestamp (sender's clock), ns.
    pub timestamp_ns: u64,
    /// Sample's plant tick.
    pub tick: u64,
    /// Sample: tau_s, theta_m, theta_m', theta_l. Setpoint: tau_l^D, tau_g, tau_s^D' (or
    /// 0), 0. Retune: q1, q2, W, V. Otherwise 0.
    pub values: [f64; 4],
    pub tau_m_nm: f64,
    pub command_seq: u64,
    pub x_hat: [f64; 4],
    pub tau_l_d_nm: f64,
    pub tau_g_nm: f64,
    pub faults_active: u32,
    pub faults_latched: u32,
}

impl Record {
    /// The record of `event`, handled at `now_ns`, with the core's outputs after it.
    pub fn capture(
        core: &AgentCore,
        index: u64,
        now_ns: u64,
        event: &Event,
        accepted: bool,
        answered: bool,
    ) -> Record {
        let out = core.outputs();
        let mut flags = 0;
        if accepted {
            flags |= FLAG_ACCEPTED;
        }
        if answered {
            flags |= FLAG_ANSWERED;
        }
        if out.law == crate::fallback::LawInForce::Fallback {
            flags |= FLAG_FALLBACK_LAW;
        }
        let (kind, joint, code, seq, timestamp_ns, tick, values) = match *event {
            Event::Sensor(s) => (
                Kind::Sensor,
                s.joint.number(),
                0,
                s.seq,
                s.timestamp_ns,
                s.tick,
                [
                    s.tau_s_nm,
                    s.theta_m_rad,
                    s.theta_m_dot_rad_per_s,
                    s.theta_l_rad,
                ],
            ),
            Event::SensorNotFinite => (Kind::SensorNotFinite, 0, 0, 0, 0, 0, [0.0; 4]),
            Event::Setpoint(sp) => {
                if sp.tau_s_d_dot_nm_per_s.is_some() {
                    flags |= FLAG_RATE_PRESENT;
                }
                if sp.link_inertia_kg_m2.is_some() {
                    flags |= FLAG_INERTIA_PRESENT;
                }
                (
                    Kind::Setpoint,
                    sp.joint.number(),
                    0,
                    sp.seq,
                    sp.timestamp_ns,
                    0,
                    [
                        sp.tau_l_d_nm,
                        sp.tau_g_nm,
                        sp.tau_s_d_dot_nm_per_s.unwrap_or(0.0),
                        sp.link_inertia_kg_m2.unwrap_or(0.0),
                    ],
                )
            }
            Event::Command(c) => (
                Kind::Command,
                c.joint.map_or(0, |j| j.number()),
                command_code(c.command),
                c.seq,
                c.timestamp_ns,
                0,
                [0.0; 4],
            ),
            Event::Tick => (Kind::Tick, 0, 0, 0, 0, 0, [0.0; 4]),
            Event::Retune(t) => (Kind::Retune, 0, 0, 0, 0, 0, [t.q1, t.q2, t.w_nm2, t.v]),
            Event::Exit => (Kind::Exit, 0, 0, 0, 0, 0, [0.0; 4]),
            Event::Interaction(i) => (
                Kind::Interaction,
                i.joint.number(),
                0,
                i.seq,
                i.timestamp_ns,
                i.tick,
                [i.tau_l_nm, 0.0, 0.0, 0.0],
            ),
        };
        Record {
            kind,
            flags,
            mode: mode_code(out.mode),
            joint,
            code,
            index,
            now_ns,
            seq,
            timestamp_ns,
            tick,
            values,
            tau_m_nm: out.tau_m_nm,
            command_seq: out.command_seq,
            x_hat: out.x_hat,
            tau_l_d_nm: out.tau_l_d_nm,
            tau_g_nm: out.tau_g_nm,
            faults_active: out.active.bits(),
            faults_latched: out.latched.bits(),
        }
    }

    const EMPTY: Record = Record {
        kind: Kind::Tick,
        flags: 0,
        mode: 0,
        joint: 0,
        code: 0,
        index: 0,
        now_ns: 0,
        seq: 0,
        timestamp_ns: 0,
        tick: 0,
        values: [0.0; 4],
        tau_m_nm: 0.0,
        command_seq: 0,
        x_hat: [0.0; 4],
        tau_l_d_nm: 0.0,
        tau_g_nm: 0.0,
        faults_active: 0,
        faults_latched: 0,
    };
}

/// The core's state before record `before_index`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Checkpoint {
    pub before_index: u64,
    pub snapshot: CoreSnapshot,
}

/// Why a dump was written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DumpReason {
    /// A fault episode began (the latched faults went from none to these).
    Fault(Faults),
    /// An operator asked.
    Request,
}

impl DumpReason {
    pub const fn code(self) -> u8 {
        match self {
            DumpReason::Fault(_) => 1,
            DumpReason::Request => 2,
        }
    }
    pub const fn name(self) -> &'static str {
        match self {
            DumpReason::Fault(_) => "fault",
            DumpReason::Request => "request",
        }
    }
}

/// The two pre-allocated arrays a dump is copied into (they travel to the writer and
/// back, so nothing is allocated after start-up).
#[derive(Debug)]
pub struct DumpBuffer {
    records: Box<[Record]>,
    checkpoints: Box<[Checkpoint]>,
}

/// A finished copy of the window, ready to be written.
#[derive(Debug)]
pub struct Dump {
    pub reason: DumpReason,
    /// The record at which it was triggered (the last one recorded then).
    pub trigger_index: u64,
    /// Records `start..end` (absolute indices).
    pub start: u64,
    pub end: u64,
    checkpoint_count: usize,
    buffer: DumpBuffer,
}

impl Dump {
    /// The records in order.
    pub fn records(&self) -> impl Iterator<Item = &Record> {
        let cap = self.buffer.records.len() as u64;
        (self.start..self.end).map(move |i| &self.buffer.records[(i % cap) as usize])
    }
    /// The checkpoints in the window, oldest first.
    pub fn checkpoints(&self) -> &[Checkpoint] {
        &self.buffer.checkpoints[..self.checkpoint_count]
    }
    /// The buffer, to give back to the recorder once written.
    pub fn into_buffer(self) -> DumpBuffer {
        self.buffer
    }
}

#[derive(Debug, Clone, Copy)]
struct Copying {
    reason: DumpReason,
    trigger_index: u64,
    start: u64,
    next: u64,
}

/// Counts of what the recorder did (shown in the agent's status).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct RecorderCounters {
    pub records: u64,
    pub ticks_skipped: u64,
    pub checkpoints: u64,
    pub dumps_fault: u64,
    pub dumps_request: u64,
    /// Fault episodes past the cap (not dumped).
    pub dumps_suppressed: u64,
    /// Records a dump could not copy in time (overwritten first); never seen so far.
    pub records_lost_in_copy: u64,
}

/// The ring, its checkpoints and the dump state machine. Pure: no I/O, no clock.
#[derive(Debug)]
pub struct Recorder {
    ring: Box<[Record]>,
    checkpoints: Box<[Checkpoint]>,
    /// Index of the next record.
    head: u64,
    /// Checkpoints taken (the next goes to slot `checkpoints_taken % len`).
    checkpoints_taken: u64,
    spare: Option<DumpBuffer>,
    copying: Option<Copying>,
    /// A trigger waiting for a buffer.
    waiting: Option<(DumpReason, u64)>,
    request_waiting: bool,
    in_episode: bool,
    max_fault_dumps: u32,
    last_regulator: Option<RegulatorState>,
    last_record: Option<Record>,
    counters: RecorderCounters,
}

/// A record the ring holds no more, or a bad size.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum RecorderError {
    #[error(
        "--blackbox-s {window_s} at {rate_hz} Hz gives {records} records; allowed 16..=10000000"
    )]
    Size {
        window_s: f64,
        rate_hz: f64,
        records: f64,
    },
}

impl Recorder {
    /// A ring for `window_s` seconds at `rate_hz` ([`RECORDS_PER_PERIOD`] records per
    /// period), with one spare dump buffer. Allocates everything it will ever use.
    pub fn new(window_s: f64, rate_hz: f64, max_fault_dumps: u32) -> Result<Self, RecorderError> {
        let records = (window_s * rate_hz * RECORDS_PER_PERIOD).ceil();
        if !(16.0..=1e7).contains(&records) {
            return Err(RecorderError::Size {
                window_s,
                rate_hz,
                records,
            });
        }
        // In range above, so the cast is exact.
        let capacity = records as usize;
        Ok(Self::with_capacity(capacity, max_fault_dumps))
    }

    /// A ring of exactly `capacity` records (at least 16).
    pub fn with_capacity(capacity: usize, max_fault_dumps: u32) -> Self {
        let capacity = capacity.max(16);
        let slots = capacity / CHECKPOINT_EVERY as usize + 4;
        Self {
            ring: vec![Record::EMPTY; capacity].into_boxed_slice(),
            checkpoints: Self::checkpoint_array(slots),
            head: 0,
            checkpoints_taken: 0,
            spare: Some(DumpBuffer {
                records: vec![Record::EMPTY; capacity].into_boxed_slice(),
                checkpoints: Self::checkpoint_array(slots),
            }),
            copying: None,
            waiting: None,
            request_waiting: false,
            in_episode: false,
            max_fault_dumps,
            last_regulator: None,
            last_record: None,
            counters: RecorderCounters::default(),
        }
    }

    fn checkpoint_array(slots: usize) -> Box<[Checkpoint]> {
        vec![
            Checkpoint {
                before_index: u64::MAX,
                snapshot: EMPTY_SNAPSHOT,
            };
            slots
        ]
        .into_boxed_slice()
    }

    pub fn capacity(&self) -> usize {
        self.ring.len()
    }

    /// Bytes the recorder holds (ring, checkpoints and the spare buffer).
    pub fn memory_bytes(&self) -> usize {
        2 * (self.ring.len() * std::mem::size_of::<Record>()
            + self.checkpoints.len() * std::mem::size_of::<Checkpoint>())
    }

    pub fn counters(&self) -> &RecorderCounters {
        &self.counters
    }

    /// Records `event`, which the core has just handled at `now_ns` (`accepted`: it
    /// returned `Ok`; `answered`: a motor command was sent for it), then looks for a
    /// fault episode's start. On the control thread: no allocation.
    pub fn record(
        &mut self,
        core: &AgentCore,
        now_ns: u64,
        event: Event,
        accepted: bool,
        answered: bool,
    ) {
        let record = Record::capture(core, self.head, now_ns, &event, accepted, answered);
        let regulator = core.regulator().state();
        if matches!(event, Event::Tick) && !answered && self.unchanged(&record, &regulator) {
            self.counters.ticks_skipped += 1;
            return;
        }
        let cap = self.ring.len() as u64;
        self.ring[(self.head % cap) as usize] = record;
        self.head += 1;
        self.counters.records += 1;
        self.last_record = Some(record);
        self.last_regulator = Some(regulator);
        if self.head.is_multiple_of(CHECKPOINT_EVERY) {
            let slots = self.checkpoints.len() as u64;
            self.checkpoints[(self.checkpoints_taken % slots) as usize] = Checkpoint {
                before_index: self.head,
                snapshot: core.snapshot(),
            };
            self.checkpoints_taken += 1;
            self.counters.checkpoints += 1;
        }
        let latched = core.faults_latched();
        if latched.is_empty() {
            self.in_episode = false;
        } else if !self.in_episode {
            self.in_episode = true;
            if self.counters.dumps_fault + self.pending_fault_dumps()
                < u64::from(self.max_fault_dumps)
            {
                if self.waiting.is_none() {
                    self.waiting = Some((DumpReason::Fault(latched), self.head - 1));
                }
            } else {
                self.counters.dumps_suppressed += 1;
            }
        }
    }

    fn pending_fault_dumps(&self) -> u64 {
        let copying = self
            .copying
            .is_some_and(|c| matches!(c.reason, DumpReason::Fault(_)));
        let waiting = self
            .waiting
            .is_some_and(|(r, _)| matches!(r, DumpReason::Fault(_)));
        u64::from(copying) + u64::from(waiting)
    }

    /// Whether a record leaves the outputs and the regulator as the last record did (a
    /// tick that changed nothing).
    fn unchanged(&self, record: &Record, regulator: &RegulatorState) -> bool {
        let Some(last) = self.last_record else {
            return false;
        };
        let same_f64 = |a: f64, b: f64| a.to_bits() == b.to_bits();
        last.mode == record.mode
            && same_f64(last.tau_m_nm, record.tau_m_nm)
            && last.command_seq == record.command_seq
            && last
                .x_hat
                .iter()
                .zip(record.x_hat)
                .all(|(a, b)| same_f64(*a, b))
            && same_f64(last.tau_l_d_nm, record.tau_l_d_nm)
            && same_f64(last.tau_g_nm, record.tau_g_nm)
            && last.faults_active == record.faults_active
            && last.faults_latched == record.faults_latched
            && self.last_regulator.as_ref().is_some_and(|r| {
                r.x_hat
                    .iter()
                    .zip(regulator.x_hat)
                    .all(|(a, b)| same_f64(*a, b))
                    && same_f64(r.tau_m_applied_nm, regulator.tau_m_applied_nm)
                    && same_f64(r.tau_m_observer_nm, regulator.tau_m_observer_nm)
                    && same_f64(r.tau_d_hat_nm, regulator.tau_d_hat_nm)
                    && r.transfer == regulator.transfer
            })
    }

    /// Whether a dump is waiting or being copied.
    pub fn busy(&self) -> bool {
        self.copying.is_some() || self.waiting.is_some() || self.request_waiting
    }

    /// An operator asks for a dump (served once any dump in progress is written).
    pub fn request(&mut self) {
        self.request_waiting = true;
    }

    /// Gives a written dump's buffer back.
    pub fn give_back(&mut self, buffer: DumpBuffer) {
        self.spare = Some(buffer);
    }

    /// Progresses a dump: starts a waiting one if a buffer is free, copies the next
    /// chunk, and returns the dump once the copy has caught up with the ring. Call it once
    /// per loop on the control thread (no allocation; at most [`COPY_CHUNK`] records
    /// copied).
    pub fn poll(&mut self) -> Option<Dump> {
        if self.copying.is_none() && self.spare.is_some() && self.head > 0 {
            let trigger = self.waiting.take().or_else(|| {
                std::mem::take(&mut self.request_waiting)
                    .then_some((DumpReason::Request, self.head - 1))
            });
            if let Some((reason, trigger_index)) = trigger {
                let cap = self.ring.len() as u64;
                // Room for what arrives before the first chunks are copied.
                let slack = (cap / 8).min(256);
                let start = self.head.saturating_sub(cap - slack);
                self.copying = Some(Copying {
                    reason,
                    trigger_index,
                    start,
                    next: start,
                });
            }
        }
        let mut copying = self.copying?;
        let cap = self.ring.len() as u64;
        let oldest = self.head.saturating_sub(cap);
        if copying.next < oldest {
            // Overwritten before it was copied: start the window later.
            self.counters.records_lost_in_copy += oldest - copying.next;
            copying.start = oldest;
            copying.next = oldest;
        }
        let buffer = self.spare.as_mut()?;
        let until = self.head.min(copying.next + COPY_CHUNK);
        for i in copying.next..until {
            let slot = (i % cap) as usize;
            buffer.records[slot] = self.ring[slot];
        }
        copying.next = until;
        if copying.next < self.head {
            self.copying = Some(copying);
            return None;
        }
        self.copying = None;
        let mut buffer = self.spare.take()?;
        // The checkpoints inside the window, oldest first.
        let slots = self.checkpoints.len() as u64;
        let first_taken = self.checkpoints_taken.saturating_sub(slots);
        let mut count = 0;
        for taken in first_taken..self.checkpoints_taken {
            let c = self.checkpoints[(taken % slots) as usize];
            if (copying.start..copying.next).contains(&c.before_index) {
                buffer.checkpoints[count] = c;
                count += 1;
            }
        }
        match copying.reason {
            DumpReason::Fault(_) => self.counters.dumps_fault += 1,
            DumpReason::Request => self.counters.dumps_request += 1,
        }
        Some(Dump {
            reason: copying.reason,
            trigger_index: copying.trigger_index,
            start: copying.start,
            end: copying.next,
            checkpoint_count: count,
            buffer,
        })
    }
}

/// A placeholder for unused checkpoint slots (never in a dump: its index is `u64::MAX`).
const EMPTY_SNAPSHOT: CoreSnapshot = CoreSnapshot {
    regulator: RegulatorState {
        x_hat: [0.0; 4],
        tau_m_applied_nm: 0.0,
        tau_m_observer_nm: 0.0,
        tau_d_hat_nm: 0.0,
        transfer: crate::regulator::Transfer {
            old_gains: None,
            carried_nm: 0.0,
            offset_nm: 0.0,
            step: 0,
            steps: 0,
        },
    },
    tuning: Tuning {
        q1: 0.0,
        q2: 0.0,
        w_nm2: 0.0,
        v: 0.0,
    },
    retuned_count: 0,
    retuned_after_tick: None,
    last_sample: None,
    last_sample_ns: 0,
    setpoint: None,
    last_command_seq: None,
    stop: None,
    active: Faults::NONE,
    latched: Faults::NONE,
    fault_counts: [0; crate::agent::FAULT_COUNTS],
    counters: protocol::status::agent::AgentCounters::ZERO,
    command_seq: 0,
    state_seq: 0,
    last_event_ns: 0,
    tau_m_nm: 0.0,
    tau_l_d_nm: 0.0,
    tau_g_nm: 0.0,
    tau_s_d_nm: 0.0,
    link_acceleration: (0.0, 0.0, 0.0, false),
    interaction: None,
    late_samples: crate::fallback::MonitorState {
        law: crate::fallback::LawInForce::Nominal,
        missed_per_sample: 0.0,
        gap_change_per_sample: 0.0,
        last_missed_periods: 0,
        samples_missed: false,
        switched_at_s: 0.0,
        switches: 0,
    },
    schedule: crate::schedule::ScheduleState {
        engaged: false,
        point: 0,
        switched_at_tick: 0,
        switches: 0,
        link_inertia_kg_m2: 0.0,
    },
};
