//! Freezing and restoring an [`AgentCore`]'s evolving state, for the black-box recorder's
//! checkpoints and its replay (`crate::blackbox`).
//!
//! A [`CoreSnapshot`] is a plain `Copy` value (no heap), so taking one on the control
//! thread costs a copy of a few hundred bytes and never allocates. It holds everything
//! that decides the agent's future outputs: the regulator's state, the held sample and
//! setpoint, the protective stop, the faults and their counts, the counters and sequence
//! numbers, the terms in force and the tuning in force. Left out, because no output
//! depends on them: the loop-timing histograms (telemetry) and the JSON info.

use protocol::{Faults, SensorSample};

use super::{AgentCore, HeldInteraction, HeldSetpoint, Stop};
use crate::fallback::{LawInForce, MonitorState};
use crate::model::Tuning;
use crate::regulator::RegulatorState;
use crate::schedule::{GainSchedule, ScheduleState};
use protocol::status::agent::AgentCounters;

/// The number of named faults whose occurrences are counted.
pub const FAULT_COUNTS: usize = Faults::NAMED.len();
/// The number of [`AgentCounters`].
pub const COUNTERS: usize = 21;

/// The supervisor setpoint in use, as held by the core.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeldSetpointState {
    pub seq: u64,
    pub tau_l_d_nm: f64,
    pub tau_g_nm: f64,
    pub tau_s_d_rate_nm_per_s: Option<f64>,
    /// Agent clock when it arrived.
    pub received_ns: u64,
    /// Tick of the last sample when it arrived.
    pub received_tick: u64,
}

/// The handle sensor's latest sample, as held by the core.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeldInteractionState {
    pub seq: u64,
    pub tick: u64,
    pub tau_l_nm: f64,
    pub received_ns: u64,
}

/// A protective stop in progress.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StopState {
    /// Plant time at which it started, s.
    pub start_s: f64,
    pub tau_l_d_start_nm: f64,
    pub tau_g_hold_nm: f64,
    pub torque_off: bool,
}

/// Everything of an [`AgentCore`] that evolves and decides its outputs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoreSnapshot {
    pub regulator: RegulatorState,
    pub tuning: Tuning,
    pub retuned_count: u64,
    pub retuned_after_tick: Option<u64>,
    pub last_sample: Option<SensorSample>,
    pub last_sample_ns: u64,
    pub setpoint: Option<HeldSetpointState>,
    pub last_command_seq: Option<u64>,
    pub stop: Option<StopState>,
    pub active: Faults,
    pub latched: Faults,
    pub fault_counts: [u64; FAULT_COUNTS],
    pub counters: AgentCounters,
    pub command_seq: u64,
    pub state_seq: u64,
    pub last_event_ns: u64,
    pub tau_m_nm: f64,
    pub tau_l_d_nm: f64,
    pub tau_g_nm: f64,
    /// The shaped `tau_s^D` of the last step.
    pub tau_s_d_nm: f64,
    /// The link-acceleration filter: angle, velocity, acceleration, initialised.
    pub link_acceleration: (f64, f64, f64, bool),
    pub interaction: Option<HeldInteractionState>,
    /// The late-sample rule and the law it put in force (default: nominal, no gaps seen;
    /// also for an agent without a fallback).
    pub late_samples: MonitorState,
    /// The gain schedule's point and switches (default: none engaged; also for an agent
    /// without a schedule).
    pub schedule: ScheduleState,
}

impl AgentCore {
    /// The evolving state, for a checkpoint (no allocation).
    pub fn snapshot(&self) -> CoreSnapshot {
        CoreSnapshot {
            regulator: self.regulator.state(),
            tuning: self.inputs.tuning,
            retuned_count: self.retuned_count,
            retuned_after_tick: self.retuned_after_tick,
            last_sample: self.last_sample,
            last_sample_ns: self.last_sample_ns,
            setpoint: self.setpoint.map(|s| HeldSetpointState {
                seq: s.seq,
                tau_l_d_nm: s.tau_l_d_nm,
                tau_g_nm: s.tau_g_nm,
                tau_s_d_rate_nm_per_s: s.tau_s_d_rate_nm_per_s,
                received_ns: s.received_ns,
                received_tick: s.received_tick,
            }),
            last_command_seq: self.last_command_seq,
            stop: self.stop.map(|s| StopState {
                start_s: s.start_s,
                tau_l_d_start_nm: s.tau_l_d_start_nm,
                tau_g_hold_nm: s.tau_g_hold_nm,
                torque_off: s.torque_off,
            }),
            active: self.active,
            latched: self.latched,
            fault_counts: self.fault_counts,
            counters: self.counters,
            command_seq: self.command_seq,
            state_seq: self.state_seq,
            last_event_ns: self.last_event_ns,
            tau_m_nm: self.tau_m_nm,
            tau_l_d_nm: self.tau_l_d_nm,
            tau_g_nm: self.tau_g_nm,
            tau_s_d_nm: self.tau_s_d_nm,
            link_acceleration: self.link_acceleration.state(),
            interaction: self.interaction.map(|i| HeldInteractionState {
                seq: i.seq,
                tick: i.tick,
                tau_l_nm: i.tau_l_nm,
                received_ns: i.received_ns,
            }),
            late_samples: self
                .fallback
                .as_ref()
                .map_or_else(MonitorState::default, |(_, m)| m.state()),
            schedule: self
                .schedule
                .as_ref()
                .map_or_else(ScheduleState::default, GainSchedule::state),
        }
    }

    /// Puts the evolving state back. The regulator in force must have been designed from
    /// `snapshot.tuning` (the replay installs that design first; see
    /// `crate::blackbox::replay`): only its state is restored here, and which of its two
    /// laws (nominal, fallback) is in force.
    pub fn restore(&mut self, snapshot: &CoreSnapshot) {
        // The schedule's point in force first: its regulator (filter and law) is the one
        // whose state comes back.
        if let Some(schedule) = &mut self.schedule {
            schedule.restore(snapshot.schedule);
            if let Some(point) = schedule.point_in_force() {
                self.regulator = point.regulator.clone();
                self.nominal_gains = point.nominal;
                if let (Some((law, _)), Some(gains)) = (&mut self.fallback, point.fallback) {
                    law.gains = gains;
                }
            }
        }
        self.regulator.restore(snapshot.regulator);
        if let Some((law, monitor)) = &mut self.fallback {
            monitor.restore(snapshot.late_samples);
            self.regulator.set_gains(match snapshot.late_samples.law {
                LawInForce::Nominal => self.nominal_gains,
                LawInForce::Fallback => law.gains,
            });
            self.regulator
                .set_sensor_only(snapshot.late_samples.samples_missed);
        }
        self.retuned_count = snapshot.retuned_count;
        self.retuned_after_tick = snapshot.retuned_after_tick;
        self.last_sample = snapshot.last_sample;
        self.last_sample_ns = snapshot.last_sample_ns;
        self.setpoint = snapshot.setpoint.map(|s| HeldSetpoint {
            seq: s.seq,
            tau_l_d_nm: s.tau_l_d_nm,
            tau_g_nm: s.tau_g_nm,
            tau_s_d_rate_nm_per_s: s.tau_s_d_rate_nm_per_s,
            received_ns: s.received_ns,
            received_tick: s.received_tick,
        });
        self.last_command_seq = snapshot.last_command_seq;
        self.stop = snapshot.stop.map(|s| Stop {
            start_s: s.start_s,
            tau_l_d_start_nm: s.tau_l_d_start_nm,
            tau_g_hold_nm: s.tau_g_hold_nm,
            torque_off: s.torque_off,
        });
        self.active = snapshot.active;
        self.latched = snapshot.latched;
        self.fault_counts = snapshot.fault_counts;
        self.counters = snapshot.counters;
        self.command_seq = snapshot.command_seq;
        self.state_seq = snapshot.state_seq;
        self.last_event_ns = snapshot.last_event_ns;
        self.tau_m_nm = snapshot.tau_m_nm;
        self.tau_l_d_nm = snapshot.tau_l_d_nm;
        self.tau_g_nm = snapshot.tau_g_nm;
        self.tau_s_d_nm = snapshot.tau_s_d_nm;
        self.link_acceleration.restore(snapshot.link_acceleration);
        self.interaction = snapshot.interaction.map(|i| HeldInteraction {
            seq: i.seq,
            tick: i.tick,
            tau_l_nm: i.tau_l_nm,
            received_ns: i.received_ns,
        });
    }
}

/// What the core produced, as the black box records it after every event (no
/// allocation; unlike [`AgentCore::state`] it does not summarise the timing histograms).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoreOutputs {
    pub mode: super::AgentMode,
    pub tau_m_nm: f64,
    pub command_seq: u64,
    /// The estimate `[tau_s, tau_s', d, d']`.
    pub x_hat: [f64; 4],
    pub tau_l_d_nm: f64,
    pub tau_g_nm: f64,
    pub active: Faults,
    pub latched: Faults,
    /// The law in force after the event.
    pub law: LawInForce,
}

impl AgentCore {
    /// The outputs the black box records.
    pub fn outputs(&self) -> CoreOutputs {
        CoreOutputs {
            mode: self.mode(),
            tau_m_nm: self.tau_m_nm,
            command_seq: self.command_seq,
            x_hat: self.regulator.state().x_hat,
            tau_l_d_nm: self.tau_l_d_nm,
            tau_g_nm: self.tau_g_nm,
            active: self.active,
            latched: self.latched,
            law: self.law_in_force(),
        }
    }
}

/// The counters in a fixed order (the black-box file's order, `docs/blackbox.md`).
pub fn counters_to_array(c: &AgentCounters) -> [u64; COUNTERS] {
    [
        c.samples,
        c.setpoints,
        c.commands,
        c.sensor_wrong_joint,
        c.sensor_replayed,
        c.sensor_rejected_not_finite,
        c.setpoint_wrong_joint,
        c.setpoint_replayed,
        c.setpoint_not_finite,
        c.setpoint_ignored_local_profile,
        c.command_replayed,
        c.command_not_addressed,
        c.resets_accepted,
        c.resets_refused,
        c.torque_limited_steps,
        c.rate_limited_steps,
        c.interactions,
        c.interaction_wrong_joint,
        c.interaction_replayed,
        c.interaction_ignored,
        c.interaction_stale_steps,
    ]
}

/// The inverse of [`counters_to_array`].
pub fn counters_from_array(a: [u64; COUNTERS]) -> AgentCounters {
    AgentCounters {
        samples: a[0],
        setpoints: a[1],
        commands: a[2],
        sensor_wrong_joint: a[3],
        sensor_replayed: a[4],
        sensor_rejected_not_finite: a[5],
        setpoint_wrong_joint: a[6],
        setpoint_replayed: a[7],
        setpoint_not_finite: a[8],
        setpoint_ignored_local_profile: a[9],
        command_replayed: a[10],
        command_not_addressed: a[11],
        resets_accepted: a[12],
        resets_refused: a[13],
        torque_limited_steps: a[14],
        rate_limited_steps: a[15],
        interactions: a[16],
        interaction_wrong_joint: a[17],
        interaction_replayed: a[18],
        interaction_ignored: a[19],
        interaction_stale_steps: a[20],
    }
}
