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

use protocol::{JointId, MotorCommand, Pacing};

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
}

impl TickGate {
    /// A gate for `joints` (in the plant's command order), each holding 0 Nm until its
    /// first command.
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
        }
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
        match tick {
            _ if tick == next_tick && is_open => {
                if slot.answered && command.seq > slot.held_seq {
                    slot.held_nm = command.tau_m_nm;
                    slot.held_seq = command.seq;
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
                slot.counters.revised += 1;
                Verdict::Revised
            }
            _ if tick < next_tick => {
                slot.counters.stale += 1;
                let newer = slot.held_tick.is_none_or(|held| tick > held);
                match mode {
                    Pacing::Lockstep => {
                        slot.counters.late += 1;
                        Verdict::Stale { applied: false }
                    }
                    Pacing::RealTime if newer => {
                        slot.held_nm = command.tau_m_nm;
                        slot.held_tick = Some(tick);
                        slot.held_seq = command.seq;
                        slot.counters.applied += 1;
                        Verdict::Stale { applied: true }
                    }
                    // An answer to an older tick than the one held: the held one is the
                    // latest information, so this one is dropped like a duplicate.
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
    /// (real time) for every joint that has not answered, and returns the torque each
    /// joint holds, in joint order. From now on an answer to the closed tick is stale.
    /// Closing with no tick open changes no count.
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
        for (held, slot) in self.held_nm.iter_mut().zip(&self.slots) {
            *held = slot.held_nm;
        }
        &self.held_nm
    }

    /// The torque each joint holds now, in joint order.
    pub fn held_nm(&self) -> impl Iterator<Item = f64> + '_ {
        self.slots.iter().map(|slot| slot.held_nm)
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
}
