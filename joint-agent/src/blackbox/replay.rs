//! Record == replay: rebuild the agent's core from a file's identity, restore it from
//! the window's first checkpoint, feed it every recorded event at its recorded agent
//! clock, and compare what it produces with what was recorded, bit for bit. Pure and
//! deterministic (no Zenoh, no clock): `joint-agent blackbox replay FILE` and the tests call it.

use protocol::{Command, InteractionSample, JointId, SensorSample, Setpoint, SupervisorCommand};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::format::BlackBoxFile;
use super::{Event, FLAG_INERTIA_PRESENT, FLAG_RATE_PRESENT, Kind, Record};
use crate::agent::{AgentCore, AgentError};
use crate::model::Tuning;
use crate::retune::{self, Candidate};

/// Why a replay could not run (a divergence is not an error: see [`ReplayReport`]).
#[derive(Debug, Error)]
pub enum ReplayError {
    #[error("the file's identity does not rebuild an agent")]
    Agent(#[from] AgentError),
    #[error(transparent)]
    Format(#[from] super::format::FormatError),
    #[error(
        "no checkpoint inside the window (records {first}..{end}): the state at its start is unknown"
    )]
    NoCheckpoint { first: u64, end: u64 },
    #[error("record {index}: {what}")]
    BadEvent { index: u64, what: String },
    #[error("record {index}: the retune to {tuning:?} does not design again: {reason}")]
    Retune {
        index: u64,
        tuning: Tuning,
        reason: String,
    },
}

/// The first field where replay and record differ.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Divergence {
    pub index: u64,
    pub kind: String,
    pub field: String,
    pub recorded: String,
    pub replayed: String,
}

/// What a replay found (`joint-agent blackbox replay` prints it as JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplayReport {
    pub joint: JointId,
    pub records_in_file: usize,
    /// The checkpoint the replay started from (the index of the first replayed record).
    pub started_at_index: u64,
    pub records_replayed: usize,
    pub sensor_samples_replayed: usize,
    pub ticks: Option<(u64, u64)>,
    pub divergence: Option<Divergence>,
}

impl ReplayReport {
    pub fn identical(&self) -> bool {
        self.divergence.is_none()
    }
}

fn joint(index: u64, number: u8) -> Result<JointId, ReplayError> {
    JointId::new(number).map_err(|e| ReplayError::BadEvent {
        index,
        what: format!("joint {number}: {e}"),
    })
}

/// The event a record holds.
pub fn event_of(r: &Record) -> Result<Event, ReplayError> {
    Ok(match r.kind {
        Kind::Sensor => Event::Sensor(SensorSample {
            joint: joint(r.index, r.joint)?,
            seq: r.seq,
            timestamp_ns: r.timestamp_ns,
            tick: r.tick,
            tau_s_nm: r.values[0],
            theta_m_rad: r.values[1],
            theta_m_dot_rad_per_s: r.values[2],
            theta_l_rad: r.values[3],
        }),
        Kind::SensorNotFinite => Event::SensorNotFinite,
        Kind::Setpoint => Event::Setpoint(Setpoint {
            joint: joint(r.index, r.joint)?,
            seq: r.seq,
            timestamp_ns: r.timestamp_ns,
            tau_l_d_nm: r.values[0],
            tau_g_nm: r.values[1],
            tau_s_d_dot_nm_per_s: (r.flags & FLAG_RATE_PRESENT != 0).then_some(r.values[2]),
            link_inertia_kg_m2: (r.flags & FLAG_INERTIA_PRESENT != 0).then_some(r.values[3]),
        }),
        Kind::Command => Event::Command(SupervisorCommand {
            joint: if r.joint == 0 {
                None
            } else {
                Some(joint(r.index, r.joint)?)
            },
            seq: r.seq,
            timestamp_ns: r.timestamp_ns,
            command: match r.code {
                1 => Command::EStop,
                2 => Command::Reset,
                3 => Command::ProtectiveStop,
                c => {
                    return Err(ReplayError::BadEvent {
                        index: r.index,
                        what: format!("command code {c}"),
                    });
                }
            },
        }),
        Kind::Tick => Event::Tick,
        Kind::Retune => Event::Retune(Tuning {
            q1: r.values[0],
            q2: r.values[1],
            w_nm2: r.values[2],
            v: r.values[3],
        }),
        Kind::Exit => Event::Exit,
        Kind::Interaction => Event::Interaction(InteractionSample {
            joint: joint(r.index, r.joint)?,
            seq: r.seq,
            timestamp_ns: r.timestamp_ns,
            tick: r.tick,
            tau_l_nm: r.values[0],
        }),
    })
}

/// The design with `tuning` for the core's inputs, validated as the agent validated it.
fn candidate(core: &AgentCore, tuning: Tuning) -> Result<Candidate, String> {
    let inputs = retune::DesignInputs {
        tuning,
        ..*core.design_inputs()
    };
    let built = retune::build(&inputs).map_err(|e| e.to_string())?;
    let margins =
        retune::check_margins(&built.regulator, &inputs.model, &core.params().tune_rules())
            .map_err(|e| e.to_string())?;
    let fallback = core
        .fallback_q1()
        .map(|q1| retune::build_fallback(&inputs, built.regulator.gains(), q1))
        .transpose()
        .map_err(|e| format!("the fallback law: {e}"))?;
    Ok(Candidate {
        inputs,
        built,
        margins,
        fallback,
    })
}

/// What handling `event` did: (accepted, answered). The agent's shell follows the same
/// rules when it records (see `joint-agent`'s `main.rs`).
pub fn apply(core: &mut AgentCore, event: &Event, now_ns: u64) -> (bool, bool) {
    match event {
        Event::Sensor(s) => {
            let ok = core.on_sensor(s, now_ns).is_ok();
            (ok, ok)
        }
        Event::SensorNotFinite => (true, core.on_sensor_not_finite(now_ns).is_some()),
        Event::Setpoint(sp) => (core.on_setpoint(sp, now_ns).is_ok(), false),
        Event::Command(c) => match core.on_command(c, now_ns) {
            Ok(zero) => (true, zero.is_some()),
            Err(_) => (false, false),
        },
        Event::Tick => (true, core.on_tick(now_ns).is_some()),
        // Retunes are applied by the caller (they need a design); nothing answers them.
        Event::Retune(_) => (true, false),
        Event::Exit => (true, core.on_exit(now_ns).is_some()),
        Event::Interaction(i) => (core.on_interaction(i, now_ns).is_ok(), false),
    }
}

fn bits(v: f64) -> String {
    format!("{v:e} (0x{:016x})", v.to_bits())
}

/// The first field where `a` (recorded) and `b` (replayed) differ.
pub fn first_difference(a: &Record, b: &Record) -> Option<Divergence> {
    let d = |field: &'static str, recorded: String, replayed: String| {
        Some(Divergence {
            index: a.index,
            kind: a.kind.name().to_owned(),
            field: field.to_owned(),
            recorded,
            replayed,
        })
    };
    let f = |x: f64, y: f64| x.to_bits() == y.to_bits();
    if a.flags != b.flags {
        return d("flags", a.flags.to_string(), b.flags.to_string());
    }
    if a.mode != b.mode {
        return d("mode", a.mode.to_string(), b.mode.to_string());
    }
    if !f(a.tau_m_nm, b.tau_m_nm) {
        return d("tau_m_nm", bits(a.tau_m_nm), bits(b.tau_m_nm));
    }
    if a.command_seq != b.command_seq {
        return d(
            "command_seq",
            a.command_seq.to_string(),
            b.command_seq.to_string(),
        );
    }
    const X: [&str; 4] = [
        "tau_s_hat_nm",
        "tau_s_dot_hat_nm_per_s",
        "disturbance_hat_nm",
        "disturbance_rate_hat_nm_per_s",
    ];
    for (i, name) in X.iter().enumerate() {
        if !f(a.x_hat[i], b.x_hat[i]) {
            return d(name, bits(a.x_hat[i]), bits(b.x_hat[i]));
        }
    }
    if !f(a.tau_l_d_nm, b.tau_l_d_nm) {
        return d("tau_l_d_nm", bits(a.tau_l_d_nm), bits(b.tau_l_d_nm));
    }
    if !f(a.tau_g_nm, b.tau_g_nm) {
        return d("tau_g_nm", bits(a.tau_g_nm), bits(b.tau_g_nm));
    }
    let names = |bits: u32| {
        protocol::Faults::from_bits_retain(bits)
            .names()
            .collect::<Vec<_>>()
            .join("|")
    };
    if a.faults_active != b.faults_active {
        return d(
            "faults_active",
            names(a.faults_active),
            names(b.faults_active),
        );
    }
    if a.faults_latched != b.faults_latched {
        return d(
            "faults_latched",
            names(a.faults_latched),
            names(b.faults_latched),
        );
    }
    // Inputs are copied from the record, so they match by construction; compare anyway.
    if a.kind != b.kind || a.seq != b.seq || a.tick != b.tick || a.now_ns != b.now_ns {
        return d("input", format!("{a:?}"), format!("{b:?}"));
    }
    None
}

/// Replays a file: record == replay, or the first divergence.
pub fn replay(file: &BlackBoxFile) -> Result<ReplayReport, ReplayError> {
    let params = file.identity.params.to_params(file.joint)?;
    let mut core = AgentCore::new(&file.identity.actuator, params)?;
    let first = file.records.first().map_or(0, |r| r.index);
    let end = file.records.last().map_or(0, |r| r.index + 1);
    let checkpoint = file
        .checkpoints
        .iter()
        .filter(|c| (first..end).contains(&c.before_index))
        .min_by_key(|c| c.before_index)
        .ok_or(ReplayError::NoCheckpoint { first, end })?;
    let start = checkpoint.before_index;
    if checkpoint.snapshot.tuning != core.design_inputs().tuning {
        // Retuned before the window: the regulator in force then.
        let tuning = checkpoint.snapshot.tuning;
        let c = candidate(&core, tuning).map_err(|reason| ReplayError::Retune {
            index: start,
            tuning,
            reason,
        })?;
        core.install(c);
    }
    core.restore(&checkpoint.snapshot);
    let mut report = ReplayReport {
        joint: file.joint,
        records_in_file: file.records.len(),
        started_at_index: start,
        records_replayed: 0,
        sensor_samples_replayed: 0,
        ticks: None,
        divergence: None,
    };
    // Indices are consecutive (checked by the decoder).
    let skip = usize::try_from(start - first).unwrap_or(usize::MAX);
    for recorded in file.records.iter().skip(skip) {
        let event = event_of(recorded)?;
        let (accepted, answered) = match event {
            Event::Retune(tuning) => {
                let c = candidate(&core, tuning).map_err(|reason| ReplayError::Retune {
                    index: recorded.index,
                    tuning,
                    reason,
                })?;
                core.install(c);
                (true, false)
            }
            _ => apply(&mut core, &event, recorded.now_ns),
        };
        let replayed = Record::capture(
            &core,
            recorded.index,
            recorded.now_ns,
            &event,
            accepted,
            answered,
        );
        report.records_replayed += 1;
        if let Event::Sensor(s) = event {
            report.sensor_samples_replayed += 1;
            report.ticks = Some(report.ticks.map_or((s.tick, s.tick), |(a, _)| (a, s.tick)));
        }
        if let Some(d) = first_difference(recorded, &replayed) {
            report.divergence = Some(d);
            break;
        }
    }
    Ok(report)
}
