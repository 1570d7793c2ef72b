//! The supervisor's part of the lockstep gate: with `--supervisor-every N`, the plant
//! steps past a tick `n` with `n % N == 0` only once the supervisor has said, with a
//! [`SupervisorTick`] `{ tick: n }`, that its setpoints computed from the joint states of
//! tick `n` are out. This keeps the supervisor's outer loop inside the lockstep: the
//! plant never runs ahead of it. Pure like [`crate::TickGate`]: the binary feeds it
//! decoded ticks, the supervisor's liveliness and the ticks it opens and closes.
//!
//! - An acknowledgement of the open (gated) tick **satisfies** it.
//! - One for a later tick is **ahead**: kept (up to [`AHEAD_CAPACITY`]) and used when that
//!   tick opens.
//! - One for a tick already stepped is **late** and ignored (the plant stepped on the
//!   timeout), as is a second one for the same tick (**duplicate**) and one for a tick
//!   the plant never gates (**ungated**: `tick % N != 0`).
//! - A gated tick stepped without its acknowledgement is a **miss**: on the timeout, or
//!   at once while the supervisor's liveliness token is absent (the gate does not wait for
//!   a supervisor that is gone, as it does not for a dead agent, but still counts).
//! - Payloads the decoder refuses are counted as **malformed** by the binary.

use std::collections::BTreeSet;

use protocol::SupervisorTick;

/// Most acknowledgements of future ticks kept. A supervisor cannot legitimately be ahead
/// of the plant in lockstep (it answers states the plant's samples caused), so ahead
/// ticks come from another run on the same prefix; a few are kept, the rest dropped.
pub const AHEAD_CAPACITY: usize = 16;

/// What [`SupervisorGate::offer`] did with an acknowledgement.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SupervisorVerdict {
    /// It answers the open, gated tick: the plant may step (commands permitting).
    Satisfied,
    /// For a later tick: kept for when that tick opens.
    Ahead,
    /// For a tick already stepped: ignored.
    Late,
    /// A second answer to the open tick, or to a later one already kept: ignored.
    Duplicate,
    /// For a tick the plant does not gate (`tick % N != 0`), or with the gate off.
    Ungated,
}

/// A change of the supervisor's liveliness, for the binary to log.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Liveness {
    /// The token appeared (the first time: the wait at start-up is over).
    Appeared,
    /// The token is gone; `first` on the first loss of the run (log that one).
    Lost { first: bool },
    /// The token came back after a loss: the gate waits for the ticks again.
    Returned,
}

/// Counts and the report in the status and the summary (typed status documents, so they
/// live in `protocol`).
pub use protocol::status::plant::{SupervisorCounters, SupervisorReport};

/// The supervisor's slot in the lockstep gate (module documentation).
#[derive(Debug, Clone)]
pub struct SupervisorGate {
    /// `N` of `--supervisor-every`; 0: the gate is off and never waits.
    every_ticks: u64,
    /// The first tick not stepped yet: the open one while `is_open`.
    next_tick: u64,
    is_open: bool,
    /// The open tick is gated and its acknowledgement has arrived.
    satisfied: bool,
    ahead: BTreeSet<u64>,
    alive: bool,
    /// The tick open (or next) when the token was first lost.
    lost_at_tick: Option<u64>,
    seen: bool,
    counters: SupervisorCounters,
}

impl SupervisorGate {
    /// A gate for every `every_ticks`-th tick (0: off). The supervisor counts as absent
    /// until [`SupervisorGate::set_alive`] reports its token.
    pub fn new(every_ticks: u64) -> Self {
        Self {
            every_ticks,
            next_tick: 0,
            is_open: false,
            satisfied: false,
            ahead: BTreeSet::new(),
            alive: false,
            lost_at_tick: None,
            seen: false,
            counters: SupervisorCounters::default(),
        }
    }

    /// Whether the gate is on at all.
    pub fn is_enabled(&self) -> bool {
        self.every_ticks > 0
    }

    pub fn every_ticks(&self) -> u64 {
        self.every_ticks
    }

    /// Whether tick `tick` needs the supervisor's acknowledgement.
    pub fn gates(&self, tick: u64) -> bool {
        self.every_ticks > 0 && tick.is_multiple_of(self.every_ticks)
    }

    /// Whether any tick in `from..to` needs the supervisor's acknowledgement (so that a
    /// supervisor leaving after the run's last gated tick is no cause for alarm).
    pub fn gates_any_in(&self, from: u64, to: u64) -> bool {
        if self.every_ticks == 0 || from >= to {
            return false;
        }
        // The first multiple of N at or after `from`.
        from.div_ceil(self.every_ticks)
            .checked_mul(self.every_ticks)
            .is_some_and(|first| first < to)
    }

    /// Whether some tick before `end_tick` still needs an acknowledgement: the open one,
    /// if gated and unanswered, or a gated tick after it.
    pub fn awaits_more_before(&self, end_tick: u64) -> bool {
        if self.open_is_gated() && !self.satisfied {
            return true;
        }
        let after = if self.is_open {
            self.next_tick.saturating_add(1)
        } else {
            self.next_tick
        };
        self.gates_any_in(after, end_tick)
    }

    fn open_is_gated(&self) -> bool {
        self.is_open && self.gates(self.next_tick)
    }

    /// Tick `tick`'s samples are out (ticks open in increasing order, each closed before
    /// the next). An acknowledgement kept for it satisfies it at once.
    pub fn open(&mut self, tick: u64) {
        self.next_tick = tick;
        self.is_open = true;
        // Kept ticks below this one can no longer be used.
        self.ahead = self.ahead.split_off(&tick);
        self.satisfied = self.ahead.remove(&tick);
        if self.gates(tick) {
            self.counters.gated_ticks += 1;
        }
    }

    /// Books one decoded acknowledgement.
    pub fn offer(&mut self, ack: &SupervisorTick) -> SupervisorVerdict {
        let tick = ack.tick;
        if !self.gates(tick) {
            self.counters.ungated += 1;
            return SupervisorVerdict::Ungated;
        }
        if self.is_open && tick == self.next_tick {
            if self.satisfied {
                self.counters.duplicates += 1;
                SupervisorVerdict::Duplicate
            } else {
                self.satisfied = true;
                SupervisorVerdict::Satisfied
            }
        } else if tick < self.next_tick {
            self.counters.late += 1;
            SupervisorVerdict::Late
        } else {
            // Not opened yet (also `next_tick` itself between a close and the next open).
            self.keep_ahead(tick)
        }
    }

    fn keep_ahead(&mut self, tick: u64) -> SupervisorVerdict {
        if self.ahead.contains(&tick) {
            self.counters.duplicates += 1;
            return SupervisorVerdict::Duplicate;
        }
        self.counters.ahead += 1;
        if self.ahead.len() >= AHEAD_CAPACITY {
            self.counters.ahead_dropped += 1;
        } else {
            self.ahead.insert(tick);
        }
        SupervisorVerdict::Ahead
    }

    /// A payload on the tick key that did not decode.
    pub fn count_malformed(&mut self) {
        self.counters.malformed += 1;
    }

    /// Whether the plant must keep waiting for the supervisor before stepping the open
    /// tick: it is gated, unanswered, and the supervisor's token is present.
    pub fn is_waiting(&self) -> bool {
        self.open_is_gated() && !self.satisfied && self.alive
    }

    /// The plant steps from the open tick: a gated tick without its acknowledgement
    /// counts a miss. Closing with no tick open changes nothing.
    pub fn close(&mut self) {
        if !self.is_open {
            return;
        }
        if self.open_is_gated() {
            if self.satisfied {
                self.counters.acknowledged += 1;
            } else {
                self.counters.misses += 1;
            }
        }
        self.is_open = false;
        self.satisfied = false;
        self.next_tick = self.next_tick.saturating_add(1);
    }

    /// The supervisor's liveliness token as last reported; returns the change, if any.
    pub fn set_alive(&mut self, alive: bool) -> Option<Liveness> {
        if alive == self.alive {
            return None;
        }
        self.alive = alive;
        if alive {
            let change = if self.seen {
                Liveness::Returned
            } else {
                Liveness::Appeared
            };
            self.seen = true;
            Some(change)
        } else {
            let first = self.lost_at_tick.is_none();
            if first {
                self.lost_at_tick = Some(self.next_tick);
            }
            Some(Liveness::Lost { first })
        }
    }

    pub fn is_alive(&self) -> bool {
        self.alive
    }

    pub fn counters(&self) -> &SupervisorCounters {
        &self.counters
    }

    /// The report for the status and the summary; `None` with the gate off.
    pub fn report(&self) -> Option<SupervisorReport> {
        self.is_enabled().then_some(SupervisorReport {
            every_ticks: self.every_ticks,
            alive: self.alive,
            lost_at_tick: self.lost_at_tick,
            counters: self.counters,
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn ack(tick: u64) -> SupervisorTick {
        SupervisorTick {
            seq: tick,
            timestamp_ns: 0,
            tick,
        }
    }

    fn live_gate(every: u64) -> SupervisorGate {
        let mut gate = SupervisorGate::new(every);
        assert_eq!(gate.set_alive(true), Some(Liveness::Appeared));
        gate
    }

    #[test]
    fn waits_on_every_nth_tick_until_its_acknowledgement() {
        let mut gate = live_gate(4);
        for tick in 0..9 {
            gate.open(tick);
            assert_eq!(gate.is_waiting(), tick % 4 == 0, "tick {tick}");
            if tick % 4 == 0 {
                assert_eq!(gate.offer(&ack(tick)), SupervisorVerdict::Satisfied);
                assert!(!gate.is_waiting());
            }
            gate.close();
        }
        let c = gate.counters();
        assert_eq!((c.gated_ticks, c.acknowledged, c.misses), (3, 3, 0));
        assert!(gate.gates(0) && gate.gates(8) && !gate.gates(5));
    }

    #[test]
    fn knows_whether_a_gated_tick_is_left() {
        let gate = SupervisorGate::new(4);
        assert!(gate.gates_any_in(0, 1));
        assert!(gate.gates_any_in(9993, 10_000), "9996");
        assert!(!gate.gates_any_in(9997, 10_000));
        assert!(!gate.gates_any_in(5, 5));
        assert!(!SupervisorGate::new(0).gates_any_in(0, 100));
        assert!(!gate.gates_any_in(u64::MAX - 1, u64::MAX));

        // The last gated tick of a 10000-tick run is 9996: open and unanswered, it is
        // awaited; answered (or stepped), nothing is left.
        let mut gate = live_gate(4);
        gate.open(9996);
        assert!(gate.awaits_more_before(10_000));
        gate.offer(&ack(9996));
        assert!(!gate.awaits_more_before(10_000));
        gate.close();
        assert!(!gate.awaits_more_before(10_000));
        assert!(gate.awaits_more_before(10_001));
        gate.open(9997);
        assert!(!gate.awaits_more_before(10_000));
    }

    #[test]
    fn off_never_waits_and_ignores_acknowledgements() {
        let mut gate = live_gate(0);
        assert!(!gate.is_enabled());
        gate.open(0);
        assert!(!gate.is_waiting());
        assert_eq!(gate.offer(&ack(0)), SupervisorVerdict::Ungated);
        gate.close();
        assert_eq!(gate.counters().misses, 0);
        assert_eq!(gate.report(), None);
    }

    #[test]
    fn timeout_counts_a_miss_and_the_late_answer_is_ignored() {
        let mut gate = live_gate(2);
        gate.open(0);
        assert!(gate.is_waiting());
        // The binary's timeout: step without the answer.
        gate.close();
        gate.open(1);
        assert_eq!(gate.offer(&ack(0)), SupervisorVerdict::Late);
        gate.close();
        gate.open(2);
        assert!(gate.is_waiting(), "a late answer for 0 does not release 2");
        assert_eq!(gate.offer(&ack(2)), SupervisorVerdict::Satisfied);
        assert_eq!(gate.offer(&ack(2)), SupervisorVerdict::Duplicate);
        assert_eq!(gate.offer(&ack(3)), SupervisorVerdict::Ungated);
        gate.close();
        let c = *gate.counters();
        assert_eq!(
            (
                c.gated_ticks,
                c.acknowledged,
                c.misses,
                c.late,
                c.duplicates,
                c.ungated
            ),
            (2, 1, 1, 1, 1, 1)
        );
    }

    #[test]
    fn an_answer_for_a_later_tick_is_kept_for_it() {
        let mut gate = live_gate(4);
        gate.open(0);
        assert_eq!(gate.offer(&ack(8)), SupervisorVerdict::Ahead);
        assert_eq!(gate.offer(&ack(8)), SupervisorVerdict::Duplicate);
        assert!(gate.is_waiting(), "an answer for 8 does not release 0");
        assert_eq!(gate.offer(&ack(0)), SupervisorVerdict::Satisfied);
        gate.close();
        // Between close and the next open, an answer for the next gated tick is ahead.
        assert_eq!(gate.offer(&ack(4)), SupervisorVerdict::Ahead);
        for tick in 1..=8 {
            gate.open(tick);
            assert!(
                !gate.is_waiting(),
                "tick {tick}: kept answers release 4 and 8"
            );
            gate.close();
        }
        let c = *gate.counters();
        assert_eq!((c.acknowledged, c.misses, c.ahead), (3, 0, 2));
        // Kept answers are bounded.
        let mut gate = live_gate(1);
        gate.open(0);
        for tick in 1..=(AHEAD_CAPACITY as u64 + 3) {
            assert_eq!(gate.offer(&ack(tick)), SupervisorVerdict::Ahead);
        }
        assert_eq!(gate.counters().ahead_dropped, 3);
    }

    #[test]
    fn a_lost_supervisor_is_not_waited_for_but_its_ticks_count_as_misses() {
        let mut gate = live_gate(1);
        gate.open(0);
        gate.offer(&ack(0));
        gate.close();
        gate.open(1);
        assert!(gate.is_waiting());
        assert_eq!(gate.set_alive(false), Some(Liveness::Lost { first: true }));
        assert_eq!(gate.set_alive(false), None, "reported once");
        assert!(!gate.is_waiting());
        gate.close();
        gate.open(2);
        assert!(!gate.is_waiting());
        gate.close();
        assert_eq!(gate.set_alive(true), Some(Liveness::Returned));
        gate.open(3);
        assert!(gate.is_waiting(), "back: waited for again");
        assert_eq!(gate.set_alive(false), Some(Liveness::Lost { first: false }));
        gate.close();
        let report = gate.report().unwrap();
        assert_eq!(report.lost_at_tick, Some(1));
        assert!(!report.alive);
        assert_eq!(
            (report.counters.acknowledged, report.counters.misses),
            (1, 3)
        );
        let json = serde_json::to_value(report).unwrap();
        assert_eq!(json["misses"], 3);
        assert_eq!(json["lost_at_tick"], 1);
        assert_eq!(json["every_ticks"], 1);
    }

    #[test]
    fn before_its_token_appears_the_supervisor_is_not_waited_for() {
        let mut gate = SupervisorGate::new(1);
        gate.open(0);
        assert!(!gate.is_waiting());
        gate.count_malformed();
        assert_eq!(gate.counters().malformed, 1);
    }
}
