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

use protocol::Pacing;

/// Whether the state is due after a stepped sample: `tick` is the sample's plant tick,
/// `stepped_since_report` the samples stepped since the last report, this one included.
/// `state_every` 0 is taken as 1 (the CLI refuses 0).
pub fn state_report_due(
    timing: Pacing,
    state_every: u32,
    tick: u64,
    stepped_since_report: u32,
) -> bool {
    let every = state_every.max(1);
    match timing {
        Pacing::Lockstep => tick.is_multiple_of(u64::from(every)),
        Pacing::RealTime => stepped_since_report >= every,
    }
}

/// The count [`state_report_due`] needs, kept between samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StateCadence {
    timing: Pacing,
    state_every: u32,
    stepped_since_report: u32,
}

impl StateCadence {
    pub fn new(timing: Pacing, state_every: u32) -> Self {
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

/// Lockstep with the supervisor in the loop: the sample after a state report waits for the
/// supervisor's setpoint answering that report.
///
/// The supervisor answers a tick's reports with setpoints (straight to each agent) and
/// then with its tick (to the plant, which only then publishes the next sample). The two
/// travel different links, so without a wait the next sample sometimes arrives first and
/// is stepped on the older setpoint: two runs of the same lockstep spec then differ, most
/// at start-up, where it moves a joint's first torque step by a tick. The wait is only
/// kept up while the supervisor answers: a report left unanswered (the supervisor gone,
/// or withholding this agent's setpoints until a reset) stops the waiting until a report
/// is answered again, so a missing supervisor costs one bounded wait, not one per report.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SetpointAnswer {
    enabled: bool,
    /// The setpoint held when the last report went out, until the next step.
    pending: Option<Option<u64>>,
    answering: bool,
}

impl SetpointAnswer {
    /// `enabled`: lockstep, setpoints from the supervisor.
    pub fn new(enabled: bool) -> Self {
        Self {
            enabled,
            pending: None,
            answering: true,
        }
    }

    /// Whether it applies at all (lockstep, setpoints from the supervisor).
    pub fn is_enabled(&self) -> bool {
        self.enabled
    }

    /// A state report went out while the setpoint `setpoint_seq` was held.
    pub fn on_report(&mut self, setpoint_seq: Option<u64>) {
        if self.enabled {
            self.pending = Some(setpoint_seq);
        }
    }

    /// Before stepping a sample: whether to wait for a newer setpoint than `setpoint_seq`.
    pub fn should_wait(&self, setpoint_seq: Option<u64>) -> bool {
        self.enabled && self.answering && self.pending == Some(setpoint_seq)
    }

    /// The sample is being stepped with `setpoint_seq` (after any wait): whether the
    /// report was answered decides whether the next one is waited for.
    pub fn on_step(&mut self, setpoint_seq: Option<u64>) {
        if let Some(at_report) = self.pending.take() {
            self.answering = setpoint_seq != at_report;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sample_after_a_report_waits_while_the_supervisor_answers() {
        let mut answer = SetpointAnswer::new(true);
        // Start-up: nothing reported yet, nothing to wait for.
        assert!(!answer.should_wait(None));
        answer.on_step(None);
        answer.on_report(None);
        // The answer has not come: wait. It comes: step.
        assert!(answer.should_wait(None));
        assert!(!answer.should_wait(Some(1)));
        answer.on_step(Some(1));
        // Samples between reports never wait.
        assert!(!answer.should_wait(Some(1)));
        answer.on_step(Some(1));
        // A report left unanswered (the wait timed out): the next one is not waited for...
        answer.on_report(Some(1));
        assert!(answer.should_wait(Some(1)));
        answer.on_step(Some(1));
        answer.on_report(Some(1));
        assert!(!answer.should_wait(Some(1)));
        answer.on_step(Some(1));
        // ...until a report is answered again, without waiting.
        answer.on_report(Some(1));
        answer.on_step(Some(2));
        answer.on_report(Some(2));
        assert!(answer.should_wait(Some(2)));
        // Real time, or local setpoints: never.
        let mut off = SetpointAnswer::new(false);
        off.on_report(None);
        assert!(!off.should_wait(None));
    }

    fn due_ticks(cadence: &mut StateCadence, ticks: impl IntoIterator<Item = u64>) -> Vec<u64> {
        ticks
            .into_iter()
            .filter(|&t| cadence.on_stepped(t))
            .collect()
    }

    #[test]
    fn lockstep_reports_on_plant_ticks_that_are_multiples_of_state_every() {
        let mut cadence = StateCadence::new(Pacing::Lockstep, 4);
        assert_eq!(due_ticks(&mut cadence, 0..13), [0, 4, 8, 12]);
        // An agent that starts late (its first sample is tick 5) reports the same ticks
        // as the others, not its 4th sample (tick 8 here by chance, 9 below).
        let mut late = StateCadence::new(Pacing::Lockstep, 4);
        assert_eq!(due_ticks(&mut late, 5..17), [8, 12, 16]);
        let mut late = StateCadence::new(Pacing::Lockstep, 4);
        assert_eq!(due_ticks(&mut late, 6..18), [8, 12, 16]);
        // A skipped sample does not shift the cadence.
        let mut gappy = StateCadence::new(Pacing::Lockstep, 4);
        assert_eq!(due_ticks(&mut gappy, [0, 1, 2, 3, 5, 6, 7, 8, 9]), [0, 8]);
    }

    #[test]
    fn real_time_counts_stepped_samples_from_the_start() {
        let mut cadence = StateCadence::new(Pacing::RealTime, 4);
        // The 4th, 8th, ... sample, whatever its tick.
        assert_eq!(due_ticks(&mut cadence, 5..17), [8, 12, 16]);
        let mut cadence = StateCadence::new(Pacing::RealTime, 4);
        assert_eq!(due_ticks(&mut cadence, 6..18), [9, 13, 17]);
        let mut every = StateCadence::new(Pacing::RealTime, 1);
        assert_eq!(due_ticks(&mut every, [3, 9, 10]), [3, 9, 10]);
    }

    #[test]
    fn the_decision_itself() {
        assert!(state_report_due(Pacing::Lockstep, 4, 8, 1));
        assert!(!state_report_due(Pacing::Lockstep, 4, 9, 4));
        assert!(state_report_due(Pacing::RealTime, 4, 9, 4));
        assert!(!state_report_due(Pacing::RealTime, 4, 8, 3));
        // 0 would divide by zero: taken as every sample.
        assert!(state_report_due(Pacing::Lockstep, 0, 7, 1));
    }
}
