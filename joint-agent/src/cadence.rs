//! When `joint-agent run` publishes its [`protocol::JointState`], decided per stepped
//! sample (after its motor command is sent: the command goes first, for latency).
//!
//! - Real time: every `state_every`-th stepped sample, counted from the agent's start.
//!   The supervisor runs on its own clock and takes the latest state of each joint.
//! - Lockstep: after every sample whose plant tick is a multiple of `state_every`. The
//!   supervisor waits for every joint's state of such a tick `n` before computing (and
//!   the plant, with `--supervisor-every`, for the supervisor before stepping past `n`),
//!   so all agents must report the same ticks, whenever each of them started and
//!   whatever samples it skipped.

use crate::agent::TimingMode;

/// Whether the state is due after a stepped sample: `tick` is the sample's plant tick,
/// `stepped_since_report` the samples stepped since the last report, this one included.
/// `state_every` 0 is taken as 1 (the CLI refuses 0).
pub fn state_report_due(
    timing: TimingMode,
    state_every: u32,
    tick: u64,
    stepped_since_report: u32,
) -> bool {
    let every = state_every.max(1);
    match timing {
        TimingMode::Lockstep => tick.is_multiple_of(u64::from(every)),
        TimingMode::Realtime => stepped_since_report >= every,
    }
}

/// The count [`state_report_due`] needs, kept between samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StateCadence {
    timing: TimingMode,
    state_every: u32,
    stepped_since_report: u32,
}

impl StateCadence {
    pub fn new(timing: TimingMode, state_every: u32) -> Self {
        Self {
            timing,
            state_every,
            stepped_since_report: 0,
        }
    }

    /// A sample at plant tick `tick` was stepped (its command sent): whether to publish
    /// the state now.
    pub fn on_stepped(&mut self, tick: u64) -> bool {
        self.stepped_since_report = self.stepped_since_report.saturating_add(1);
        let due = state_report_due(
            self.timing,
            self.state_every,
            tick,
            self.stepped_since_report,
        );
        if due {
            self.stepped_since_report = 0;
        }
        due
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn due_ticks(cadence: &mut StateCadence, ticks: impl IntoIterator<Item = u64>) -> Vec<u64> {
        ticks
            .into_iter()
            .filter(|&t| cadence.on_stepped(t))
            .collect()
    }

    #[test]
    fn lockstep_reports_on_plant_ticks_that_are_multiples_of_state_every() {
        let mut cadence = StateCadence::new(TimingMode::Lockstep, 4);
        assert_eq!(due_ticks(&mut cadence, 0..13), [0, 4, 8, 12]);
        // An agent that starts late (its first sample is tick 5) reports the same ticks
        // as the others, not its 4th sample (tick 8 here by chance, 9 below).
        let mut late = StateCadence::new(TimingMode::Lockstep, 4);
        assert_eq!(due_ticks(&mut late, 5..17), [8, 12, 16]);
        let mut late = StateCadence::new(TimingMode::Lockstep, 4);
        assert_eq!(due_ticks(&mut late, 6..18), [8, 12, 16]);
        // A skipped sample does not shift the cadence.
        let mut gappy = StateCadence::new(TimingMode::Lockstep, 4);
        assert_eq!(due_ticks(&mut gappy, [0, 1, 2, 3, 5, 6, 7, 8, 9]), [0, 8]);
    }

    #[test]
    fn real_time_counts_stepped_samples_from_the_start() {
        let mut cadence = StateCadence::new(TimingMode::Realtime, 4);
        // The 4th, 8th, ... sample, whatever its tick.
        assert_eq!(due_ticks(&mut cadence, 5..17), [8, 12, 16]);
        let mut cadence = StateCadence::new(TimingMode::Realtime, 4);
        assert_eq!(due_ticks(&mut cadence, 6..18), [9, 13, 17]);
        let mut every = StateCadence::new(TimingMode::Realtime, 1);
        assert_eq!(due_ticks(&mut every, [3, 9, 10]), [3, 9, 10]);
    }

    #[test]
    fn the_decision_itself() {
        assert!(state_report_due(TimingMode::Lockstep, 4, 8, 1));
        assert!(!state_report_due(TimingMode::Lockstep, 4, 9, 4));
        assert!(state_report_due(TimingMode::Realtime, 4, 9, 4));
        assert!(!state_report_due(TimingMode::Realtime, 4, 8, 3));
        // 0 would divide by zero: taken as every sample.
        assert!(state_report_due(TimingMode::Lockstep, 0, 7, 1));
    }
}
