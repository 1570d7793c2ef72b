//! The plant process's bookkeeping of motor commands: which joint has answered which
//! tick, what torque each joint holds, and every command that arrives late, twice, ahead
//! of its tick or for a joint the plant does not have. Pure: the binary feeds it decoded
//! commands and tells it when a tick opens and when the plant steps; no clock, no I/O.
//!
//! One tick's life: [`TickGate::open`] when tick `n`'s sensor samples go out;
//! [`TickGate::offer`] for each command that arrives; [`TickGate::close`] when the plant
//! steps from `n` to `n + 1`, which returns the torque each joint holds (zero-order hold).
//!
//! - Lockstep: the binary steps as soon as [`TickGate::is_complete`] (every joint has
//!   answered tick `n`), or at its timeout. A joint without an answer at `close` counts a
//!   **miss** and keeps its previous torque. A command for a tick already stepped is
//!   **late** and ignored, so the run stays deterministic.
//! - Real time: the binary steps at the clock's deadline whatever has arrived. A joint
//!   whose command for tick `n` has not arrived by then counts **late** (the plant went on
//!   with the previous torque). When that command does arrive it is still newer than what
//!   the joint holds, so it is applied from the next step on (latest wins), and counted as
//!   **stale**.
//!
//! In both modes a second command for the same tick is a **duplicate** (the first one
//! wins), a command for a tick not yet opened is **ahead** (it cannot answer a sample
//! this plant sent: another plant, or an agent left over from an earlier run), and a
//! command for a joint the scenario does not have is **foreign**. All three are rejected.
//!
//! **The drive's watchdog** (a servo drive's command timeout): once a joint has held a
//! command, every close without a fresh one (accepted, applied late, or revised) counts a
//! quiet tick; at [`TickGate::with_watchdog`]'s count the joint's torque is zero from that
//! step on, and it stays zero until a fresh command arrives. A dead or stalled agent's
//! joint therefore holds its last torque for at most that many periods, by ticks in both
//! modes. The first fresh command that answers a sample sent after the trip re-arms the
//! drive: the agent's own rules already make its first command after a gap a torque-off
//! (`StaleSensor`), so the drive does not need a reset of its own. A command the agent
//! computed before the trip (queued behind its stall) does not re-arm it: it would bring
//! back the torque of a loop that has since been open.

use protocol::{JointId, MotorCommand, Pacing};

/// Default of the drive's watchdog: the quiet ticks after which a joint's torque is zero.
pub const DRIVE_WATCHDOG_TICKS: u64 = 10;

/// What the watchdog did to one joint at the last [`TickGate::close`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WatchdogChange {
    /// No fresh command for the watchdog's ticks: the torque is zero from this step.
    Tripped { quiet_ticks: u64 },
    /// A fresh command after a trip: applied from this step.
    Rearmed { quiet_ticks: u64 },
}

/// What [`TickGate::offer`] did with a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// The joint's answer to the open tick; it now holds this torque.
    Accepted,
    /// For a tick already stepped. `applied` only in real time, when it is newer than
    /// what the joint held.
    Stale { applied: bool },
    /// A newer answer (higher `seq`) to the tick whose torque the joint holds: it
    /// replaces the held torque (the agent switched the torque off between samples).
    Revised,
    /// A second answer to a tick this joint has already answered; ignored.
    Duplicate,
    /// For a tick not opened yet; ignored.
    Ahead,
    /// For a joint the plant does not have; ignored.
    Foreign,
}

impl Verdict {
    /// Whether the command answers a sample this plant sent, so that its echoed
    /// `sensor_timestamp_ns` is on this process's clock and gives a loop latency.
    pub const fn answers_our_sample(self) -> bool {
        matches!(self, Verdict::Accepted | Verdict::Stale { .. })
    }
}

/// Per-joint counts, reported in the status and the summary (a typed status document,
/// so it lives in `protocol`).
pub use protocol::status::plant::JointCounters;

/// One joint's slot.
#[derive(Debug, Clone, Copy, Default)]
struct Slot {
    held_nm: f64,
    /// `sensor_tick` of the command held; `None` before the first.
    held_tick: Option<u64>,
    /// `seq` of the command held: an agent may revise its answer to a tick (it sends a
    /// zero torque with a newer `seq` when it switches the torque off between samples),
    /// and that revision must win.
    held_seq: u64,
    /// Answered the open tick.
    answered: bool,
    /// A command became the held torque since the last close (the watchdog's feed).
    fresh: bool,
    /// Closes in a row without a fresh command, once the joint has held one.
    quiet_ticks: u64,
    /// The watchdog holds the joint's torque at zero.
    tripped: bool,
    /// While tripped: the first tick whose sample went out after the trip. Only an
    /// answer to it or a later one re-arms the drive.
    rearm_from_tick: u64,
    /// What the watchdog did at the last close.
    change: Option<WatchdogChange>,
    counters: JointCounters,
}

/// The command bookkeeping of one plant run (module documentation).
#[derive(Debug, Clone)]
pub struct TickGate {
    mode: Pacing,
    joints: Vec<JointId>,
    slots: Vec<Slot>,
    /// `slot_of[joint.index()]`: where each joint's slot is, if the plant has the joint.
    slot_of: Vec<Option<usize>>,
    /// Torques handed out by `close`, in joint order (kept to avoid an allocation).
    held_nm: Vec<f64>,
    /// The first tick not stepped yet: the open one while `is_open`.
    next_tick: u64,
    is_open: bool,
    /// Joints that have not answered the open tick.
    pending: usize,
    foreign: u64,
    /// Quiet ticks after which the drive's watchdog zeroes a joint's torque.
    watchdog_ticks: u64,
}

impl TickGate {
    /// A gate for `joints` (in the plant's command order), each holding 0 Nm until its
    /// first command, with the drive's watchdog at [`DRIVE_WATCHDOG_TICKS`].
    pub fn new(mode: Pacing, joints: &[JointId]) -> Self {
        let mut slot_of = vec![None; usize::from(JointId::MAX)];
        for (i, joint) in joints.iter().enumerate() {
            if let Some(entry) = slot_of.get_mut(joint.index()) {
                *entry = Some(i);
            }
        }
        Self {
            mode,
            joints: joints.to_vec(),
            slots: vec![Slot::default(); joints.len()],
            slot_of,
            held_nm: vec![0.0; joints.len()],
            next_tick: 0,
            is_open: false,
            pending: 0,
            foreign: 0,
            watchdog_ticks: DRIVE_WATCHDOG_TICKS,
        }
    }

    /// The drive's watchdog trips after `ticks` quiet ticks (at least 1); in real time an
    /// answer to a sample more than `ticks` old is not applied either.
    pub fn with_watchdog(mut self, ticks: u64) -> Self {
        self.watchdog_ticks = ticks.max(1);
        self
    }

    pub fn watchdog_ticks(&self) -> u64 {
        self.watchdog_ticks
    }

    pub fn mode(&self) -> Pacing {
        self.mode
    }

    pub fn joints(&self) -> &[JointId] {
        &self.joints
    }

    /// The tick whose answers are being collected.
    pub fn open_tick(&self) -> Option<u64> {
        self.is_open.then_some(self.next_tick)
    }

    fn slot_index(&self, joint: JointId) -> Option<usize> {
        self.slot_of.get(joint.index()).copied().flatten()
    }

    /// Tick `tick`'s samples are out: start collecting its answers. The binary opens
    /// ticks in increasing order and closes each before opening the next; opening over an
    /// open tick only moves the window (no count).
    pub fn open(&mut self, tick: u64) {
        self.next_tick = tick;
        self.is_open = true;
        for slot in &mut self.slots {
            slot.answered = false;
        }
        self.pending = self.slots.len();
    }

    /// Books one decoded command.
    pub fn offer(&mut self, command: &MotorCommand) -> Verdict {
        let Some(i) = self.slot_index(command.joint) else {
            self.foreign += 1;
            return Verdict::Foreign;
        };
        let (next_tick, is_open) = (self.next_tick, self.is_open);
        let mode = self.mode;
        let slot = &mut self.slots[i];
        slot.counters.commands += 1;
        let tick = command.sensor_tick;
        if slot.tripped && tick < slot.rearm_from_tick {
            // Computed before the trip: the watchdog keeps the torque at zero.
            slot.counters.stale += 1;
            if mode == Pacing::Lockstep {
                slot.counters.late += 1;
            }
            return Verdict::Stale { applied: false };
        }
        match tick {
            _ if tick == next_tick && is_open => {
                if slot.answered && command.seq > slot.held_seq {
                    slot.held_nm = command.tau_m_nm;
                    slot.held_seq = command.seq;
                    slot.fresh = true;
                    slot.counters.revised += 1;
                    Verdict::Revised
                } else if slot.answered {
                    slot.counters.duplicates += 1;
                    Verdict::Duplicate
                } else {
                    slot.answered = true;
                    self.pending -= 1;
                    slot.held_nm = command.tau_m_nm;
                    slot.held_tick = Some(tick);
                    slot.held_seq = command.seq;
                    slot.fresh = true;
                    slot.counters.applied += 1;
                    Verdict::Accepted
                }
            }
            _ if tick < next_tick
                && slot.held_tick == Some(tick)
                && command.seq > slot.held_seq =>
            {
                // A revision of the held answer (e.g. the agent's torque-off): it wins in
                // both modes, since it is the agent's latest word for this period.
                slot.held_nm = command.tau_m_nm;
                slot.held_seq = command.seq;
                slot.fresh = true;
                slot.counters.revised += 1;
                Verdict::Revised
            }
            _ if tick < next_tick => {
                slot.counters.stale += 1;
                // An answer to a sample older than the watchdog's window is not fresh: a
                // stalled agent's queued commands must not bring its old torque back.
                let recent = next_tick - tick <= self.watchdog_ticks;
                let newer = recent && slot.held_tick.is_none_or(|held| tick > held);
                match mode {
                    Pacing::Lockstep => {
                        slot.counters.late += 1;
                        Verdict::Stale { applied: false }
                    }
                    Pacing::RealTime if newer => {
                        slot.held_nm = command.tau_m_nm;
                        slot.held_tick = Some(tick);
                        slot.held_seq = command.seq;
                        slot.fresh = true;
                        slot.counters.applied += 1;
                        Verdict::Stale { applied: true }
                    }
                    // An answer to an older tick than the one held (the held one is the
                    // latest information), or one older than the watchdog's window:
                    // dropped like a duplicate.
                    Pacing::RealTime => Verdict::Stale { applied: false },
                }
            }
            _ => {
                slot.counters.ahead += 1;
                Verdict::Ahead
            }
        }
    }

    /// Every joint has answered the open tick (lockstep may step).
    pub fn is_complete(&self) -> bool {
        self.is_open && self.pending == 0
    }

    /// Joints that have not answered the open tick.
    pub fn missing(&self) -> impl Iterator<Item = JointId> + '_ {
        self.joints
            .iter()
            .zip(&self.slots)
            .filter(|(_, slot)| !slot.answered)
            .map(|(joint, _)| *joint)
    }

    /// The plant steps from the open tick: counts a miss (lockstep) or a late answer
    /// (real time) for every joint that has not answered, feeds the drive's watchdog,
    /// and returns the torque each joint's drive applies, in joint order (zero where the
    /// watchdog has tripped). From now on an answer to the closed tick is stale. Closing
    /// with no tick open changes no count.
    pub fn close(&mut self) -> &[f64] {
        if self.is_open {
            for slot in &mut self.slots {
                if !slot.answered {
                    match self.mode {
                        Pacing::Lockstep => slot.counters.misses += 1,
                        Pacing::RealTime => slot.counters.late += 1,
                    }
                }
            }
            self.is_open = false;
            self.next_tick = self.next_tick.saturating_add(1);
        }
        let watchdog_ticks = self.watchdog_ticks;
        for (held, slot) in self.held_nm.iter_mut().zip(&mut self.slots) {
            slot.change = None;
            if slot.fresh {
                if slot.tripped {
                    slot.tripped = false;
                    slot.change = Some(WatchdogChange::Rearmed {
                        quiet_ticks: slot.quiet_ticks,
                    });
                }
                slot.fresh = false;
                slot.quiet_ticks = 0;
            } else if slot.held_tick.is_some() {
                slot.quiet_ticks = slot.quiet_ticks.saturating_add(1);
                if !slot.tripped && slot.quiet_ticks >= watchdog_ticks {
                    slot.tripped = true;
                    slot.rearm_from_tick = self.next_tick;
                    slot.counters.watchdog_trips += 1;
                    slot.change = Some(WatchdogChange::Tripped {
                        quiet_ticks: slot.quiet_ticks,
                    });
                }
            }
            *held = if slot.tripped { 0.0 } else { slot.held_nm };
        }
        &self.held_nm
    }

    /// What the drive's watchdog did at the last close, per joint that changed.
    pub fn watchdog_changes(&self) -> impl Iterator<Item = (JointId, WatchdogChange)> + '_ {
        self.joints
            .iter()
            .zip(&self.slots)
            .filter_map(|(&joint, slot)| Some((joint, slot.change?)))
    }

    /// Whether the drive's watchdog holds `joint`'s torque at zero now.
    pub fn watchdog_tripped(&self, joint: JointId) -> bool {
        self.slot_index(joint)
            .is_some_and(|i| self.slots[i].tripped)
    }

    /// The torque each joint's drive applies now, in joint order.
    pub fn held_nm(&self) -> impl Iterator<Item = f64> + '_ {
        self.slots
            .iter()
            .map(|slot| if slot.tripped { 0.0 } else { slot.held_nm })
    }

    pub fn counters(&self) -> impl Iterator<Item = (JointId, &JointCounters)> + '_ {
        self.joints
            .iter()
            .copied()
            .zip(self.slots.iter().map(|slot| &slot.counters))
    }

    pub fn joint_counters(&self, joint: JointId) -> Option<&JointCounters> {
        self.slot_index(joint).map(|i| &self.slots[i].counters)
    }

    /// Commands for joints the plant does not have.
    pub fn foreign(&self) -> u64 {
        self.foreign
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn joint(name: &str) -> JointId {
        name.parse().unwrap()
    }

    fn command(joint_name: &str, tick: u64, tau_m_nm: f64) -> MotorCommand {
        MotorCommand {
            joint: joint(joint_name),
            seq: tick,
            timestamp_ns: 0,
            tau_m_nm,
            sensor_seq: tick,
            sensor_tick: tick,
            sensor_timestamp_ns: 0,
        }
    }

    fn two_joints(mode: Pacing) -> TickGate {
        TickGate::new(mode, &[joint("J1"), joint("J3")])
    }

    #[test]
    fn steps_when_every_joint_has_answered() {
        let mut gate = two_joints(Pacing::Lockstep);
        assert!(!gate.is_complete(), "nothing open yet");
        gate.open(0);
        assert!(!gate.is_complete());
        assert_eq!(gate.offer(&command("J3", 0, -1.0)), Verdict::Accepted);
        assert!(!gate.is_complete());
        assert_eq!(gate.missing().collect::<Vec<_>>(), [joint("J1")]);
        assert_eq!(gate.offer(&command("J1", 0, 2.0)), Verdict::Accepted);
        assert!(gate.is_complete());
        assert_eq!(gate.close(), [2.0, -1.0]);
        assert_eq!(gate.open_tick(), None);
        gate.open(1);
        assert_eq!(gate.open_tick(), Some(1));
        assert!(!gate.is_complete(), "a new tick needs new answers");
        for (_, c) in gate.counters() {
            assert_eq!(
                (c.commands, c.applied, c.misses, c.late, c.rejected()),
                (1, 1, 0, 0, 0)
            );
        }
    }

    #[test]
    fn timeout_counts_a_miss_and_holds_the_previous_torque() {
        let mut gate = two_joints(Pacing::Lockstep);
        gate.open(0);
        gate.offer(&command("J1", 0, 2.0));
        gate.offer(&command("J3", 0, -1.0));
        gate.close();
        gate.open(1);
        gate.offer(&command("J1", 1, 4.0));
        // J3 never answers tick 1: the binary's timeout closes the tick anyway.
        assert!(!gate.is_complete());
        assert_eq!(gate.close(), [4.0, -1.0]);
        let j3 = gate.joint_counters(joint("J3")).unwrap();
        assert_eq!((j3.misses, j3.late), (1, 0));
        assert_eq!(gate.joint_counters(joint("J1")).unwrap().misses, 0);
        // Before its first command a joint holds zero torque.
        let mut fresh = two_joints(Pacing::Lockstep);
        fresh.open(0);
        assert_eq!(fresh.close(), [0.0, 0.0]);
        assert_eq!(fresh.joint_counters(joint("J1")).unwrap().misses, 1);
    }

    #[test]
    fn lockstep_ignores_late_duplicate_ahead_and_foreign_commands() {
        let mut gate = two_joints(Pacing::Lockstep);
        gate.open(0);
        gate.offer(&command("J1", 0, 2.0));
        gate.close(); // J3 missed tick 0
        gate.open(1);
        // J3's answer to tick 0 arrives now: late, ignored (the run stays deterministic).
        assert_eq!(
            gate.offer(&command("J3", 0, 9.0)),
            Verdict::Stale { applied: false }
        );
        assert_eq!(gate.offer(&command("J1", 1, 3.0)), Verdict::Accepted);
        assert_eq!(gate.offer(&command("J1", 1, 30.0)), Verdict::Duplicate);
        assert_eq!(gate.offer(&command("J1", 2, 40.0)), Verdict::Ahead);
        assert_eq!(gate.offer(&command("J2", 1, 50.0)), Verdict::Foreign);
        assert_eq!(gate.offer(&command("J3", 1, -1.0)), Verdict::Accepted);
        assert!(gate.is_complete());
        assert_eq!(gate.close(), [3.0, -1.0]);
        // An answer to the tick just closed, before the next opens, is late too.
        assert_eq!(
            gate.offer(&command("J1", 1, 7.0)),
            Verdict::Stale { applied: false }
        );
        // And one for the next tick before it opens is ahead: no sample for it exists.
        assert_eq!(gate.offer(&command("J1", 2, 7.0)), Verdict::Ahead);
        let j1 = *gate.joint_counters(joint("J1")).unwrap();
        let j3 = *gate.joint_counters(joint("J3")).unwrap();
        assert_eq!(
            (
                j1.commands,
                j1.applied,
                j1.duplicates,
                j1.ahead,
                j1.late,
                j1.rejected()
            ),
            (6, 2, 1, 2, 1, 3)
        );
        assert_eq!((j3.commands, j3.applied, j3.misses, j3.late), (2, 1, 1, 1));
        assert_eq!(gate.foreign(), 1);
        assert!(!Verdict::Foreign.answers_our_sample());
        assert!(!Verdict::Ahead.answers_our_sample());
        assert!(Verdict::Stale { applied: false }.answers_our_sample());
    }

    #[test]
    fn real_time_counts_late_and_applies_the_latest_answer() {
        let mut gate = two_joints(Pacing::RealTime);
        gate.open(0);
        gate.offer(&command("J1", 0, 1.0));
        // J3's answer to tick 0 misses the deadline: late, the plant holds 0 Nm.
        assert_eq!(gate.close(), [1.0, 0.0]);
        gate.open(1);
        // It arrives during tick 1: newer than what J3 holds, so applied from now on.
        assert_eq!(
            gate.offer(&command("J3", 0, 5.0)),
            Verdict::Stale { applied: true }
        );
        gate.offer(&command("J1", 1, 2.0));
        assert_eq!(gate.close(), [2.0, 5.0]);
        gate.open(2);
        gate.offer(&command("J3", 2, 6.0));
        // An answer older than the held one changes nothing.
        assert_eq!(
            gate.offer(&command("J3", 1, 7.0)),
            Verdict::Stale { applied: false }
        );
        assert_eq!(gate.close(), [2.0, 6.0]);
        let j1 = *gate.joint_counters(joint("J1")).unwrap();
        let j3 = *gate.joint_counters(joint("J3")).unwrap();
        // Real time never waits, so it never misses; J1 skipped tick 2, J3 ticks 0 and 1.
        assert_eq!((j1.misses, j1.late, j1.stale), (0, 1, 0));
        assert_eq!((j3.misses, j3.late, j3.stale, j3.applied), (0, 2, 2, 2));
    }

    #[test]
    fn a_revised_answer_to_the_held_tick_replaces_the_torque_in_both_modes() {
        for mode in [Pacing::Lockstep, Pacing::RealTime] {
            let j1 = JointId::new(1).unwrap();
            let mut gate = TickGate::new(mode, &[j1]);
            gate.open(0);
            let mut cmd = MotorCommand {
                joint: j1,
                seq: 1,
                timestamp_ns: 0,
                tau_m_nm: 30.0,
                sensor_seq: 0,
                sensor_tick: 0,
                sensor_timestamp_ns: 0,
            };
            assert_eq!(gate.offer(&cmd), Verdict::Accepted);
            // Torque off before the tick closes...
            cmd.seq = 2;
            cmd.tau_m_nm = 0.0;
            assert_eq!(gate.offer(&cmd), Verdict::Revised);
            assert_eq!(gate.close(), &[0.0]);
            // ... and after it closed.
            gate.open(1);
            cmd.seq = 3;
            cmd.tau_m_nm = 10.0;
            cmd.sensor_tick = 1;
            assert_eq!(gate.offer(&cmd), Verdict::Accepted);
            gate.close();
            cmd.seq = 4;
            cmd.tau_m_nm = 0.0;
            assert_eq!(gate.offer(&cmd), Verdict::Revised);
            gate.open(2);
            assert_eq!(gate.close(), &[0.0], "{mode:?}");
            // An old seq never wins.
            cmd.seq = 3;
            cmd.tau_m_nm = 99.0;
            assert_ne!(gate.offer(&cmd), Verdict::Revised);
        }
    }

    /// Closes `ticks` ticks in a row with no command for J3 and J1 answering each.
    fn run_quiet_j3(gate: &mut TickGate, from_tick: u64, ticks: u64) -> Vec<Vec<f64>> {
        (from_tick..from_tick + ticks)
            .map(|tick| {
                gate.open(tick);
                gate.offer(&command("J1", tick, 1.0));
                gate.close().to_vec()
            })
            .collect()
    }

    #[test]
    fn the_drive_watchdog_zeroes_a_quiet_joint_and_a_fresh_command_rearms_it() {
        for mode in [Pacing::Lockstep, Pacing::RealTime] {
            let mut gate = two_joints(mode).with_watchdog(3);
            assert_eq!(gate.watchdog_ticks(), 3);
            // Never commanded: holds zero, and the watchdog is not armed (nothing to say).
            let held = run_quiet_j3(&mut gate, 0, 5);
            assert!(held.iter().all(|h| h[1] == 0.0));
            assert_eq!(gate.watchdog_changes().count(), 0);
            gate.open(5);
            gate.offer(&command("J1", 5, 1.0));
            gate.offer(&command("J3", 5, 20.0));
            assert_eq!(gate.close(), [1.0, 20.0]);
            // J3 goes quiet: held for two more steps, zero from the third quiet close.
            let held = run_quiet_j3(&mut gate, 6, 2);
            assert_eq!(held, [vec![1.0, 20.0], vec![1.0, 20.0]], "{mode:?}");
            assert!(!gate.watchdog_tripped(joint("J3")));
            assert_eq!(run_quiet_j3(&mut gate, 8, 1), [vec![1.0, 0.0]]);
            assert!(gate.watchdog_tripped(joint("J3")));
            assert!(!gate.watchdog_tripped(joint("J1")));
            assert_eq!(
                gate.watchdog_changes().collect::<Vec<_>>(),
                [(joint("J3"), WatchdogChange::Tripped { quiet_ticks: 3 })]
            );
            assert_eq!(gate.held_nm().collect::<Vec<_>>(), [1.0, 0.0]);
            // It stays off, said once.
            assert_eq!(run_quiet_j3(&mut gate, 9, 4)[3], [1.0, 0.0]);
            assert_eq!(gate.watchdog_changes().count(), 0);
            let trips = gate.joint_counters(joint("J3")).unwrap().watchdog_trips;
            assert_eq!(trips, 1);
            // A duplicate or a late answer in lockstep is not fresh; a new answer is.
            gate.open(13);
            gate.offer(&command("J1", 13, 1.0));
            gate.offer(&command("J3", 5, 30.0));
            assert_eq!(
                gate.close()[1],
                0.0,
                "an old answer does not re-arm the drive"
            );
            gate.open(14);
            gate.offer(&command("J1", 14, 1.0));
            gate.offer(&command("J3", 14, 7.0));
            assert_eq!(gate.close(), [1.0, 7.0]);
            assert_eq!(
                gate.watchdog_changes().collect::<Vec<_>>(),
                [(joint("J3"), WatchdogChange::Rearmed { quiet_ticks: 8 })]
            );
            assert!(!gate.watchdog_tripped(joint("J3")));
            // J1 answered every tick: never tripped.
            assert_eq!(gate.joint_counters(joint("J1")).unwrap().watchdog_trips, 0);
        }
    }

    #[test]
    fn an_answer_computed_before_the_trip_does_not_rearm_the_drive() {
        let mut gate = two_joints(Pacing::RealTime).with_watchdog(3);
        gate.open(0);
        gate.offer(&command("J1", 0, 1.0));
        gate.offer(&command("J3", 0, 20.0));
        gate.close();
        // J3's agent stalls: its answers to ticks 1 and 2 are queued somewhere.
        for tick in 1..4 {
            gate.open(tick);
            gate.offer(&command("J1", tick, 1.0));
            gate.close();
        }
        assert!(
            gate.watchdog_tripped(joint("J3")),
            "tripped at tick 3's close"
        );
        // They arrive after the trip, within the stale window, newer than the held one.
        gate.open(4);
        for tick in [1, 2] {
            assert_eq!(
                gate.offer(&command("J3", tick, 25.0)),
                Verdict::Stale { applied: false },
                "tick {tick}"
            );
        }
        gate.offer(&command("J1", 4, 1.0));
        assert_eq!(
            gate.close(),
            [1.0, 0.0],
            "the old torque does not come back"
        );
        assert!(gate.watchdog_tripped(joint("J3")));
        // An answer to a sample sent after the trip re-arms it, even a late one.
        gate.open(5);
        assert_eq!(
            gate.offer(&command("J3", 4, 0.0)),
            Verdict::Stale { applied: true }
        );
        gate.offer(&command("J1", 5, 1.0));
        assert_eq!(gate.close(), [1.0, 0.0]);
        assert!(!gate.watchdog_tripped(joint("J3")));
        let counters = gate.joint_counters(joint("J3")).unwrap();
        assert_eq!((counters.stale, counters.watchdog_trips), (3, 1));
    }

    #[test]
    fn a_late_answer_applied_in_real_time_feeds_the_watchdog() {
        let mut gate = two_joints(Pacing::RealTime).with_watchdog(2);
        gate.open(0);
        gate.offer(&command("J1", 0, 1.0));
        gate.close();
        // J3 answers every tick one tick late: each answer is applied, the drive is fed.
        for tick in 1..10 {
            gate.open(tick);
            gate.offer(&command("J1", tick, 1.0));
            gate.offer(&command("J3", tick - 1, 4.0 + tick as f64));
            assert_eq!(gate.close()[1], 4.0 + tick as f64);
        }
        assert_eq!(gate.joint_counters(joint("J3")).unwrap().watchdog_trips, 0);
        // A stalled agent's queued answers, older than the watchdog's window, are not
        // applied: the joint stays at zero.
        for tick in 10..15 {
            gate.open(tick);
            gate.offer(&command("J1", tick, 1.0));
            gate.close();
        }
        assert!(gate.watchdog_tripped(joint("J3")));
        gate.open(15);
        assert_eq!(
            gate.offer(&command("J3", 12, 50.0)),
            Verdict::Stale { applied: false }
        );
        assert_eq!(gate.close()[1], 0.0);
        gate.open(16);
        assert_eq!(
            gate.offer(&command("J3", 14, 50.0)),
            Verdict::Stale { applied: true },
            "two ticks old: within the window"
        );
        assert_eq!(gate.close()[1], 50.0);
        // The default is ten ticks, and a watchdog of zero ticks is one.
        assert_eq!(
            two_joints(Pacing::Lockstep).watchdog_ticks(),
            DRIVE_WATCHDOG_TICKS
        );
        assert_eq!(
            two_joints(Pacing::Lockstep)
                .with_watchdog(0)
                .watchdog_ticks(),
            1
        );
    }
}
