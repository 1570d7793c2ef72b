//! Fault injection for the multi-process tests (`tests/tests/faults.rs`): a seeded random
//! source for kill points (the seed is printed, so a failing run can be repeated), a
//! [`Probe`] that records every motor command, supervisor command and joint state on the
//! system's keys with the instant it arrived (detection times are measured from it), a
//! [`Flooder`] that publishes garbage and replayed or misaddressed messages on the
//! control keys from a foreign session, and the motor-torque limit check over a trace.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use protocol::{JointId, JointState, MotorCommand, SupervisorCommand, SystemConfig};
use zenoh::Wait;

use crate::system::{PlantRow, System};

/// A small seeded generator (splitmix64): enough to pick kill points reproducibly.
#[derive(Debug, Clone)]
pub struct SeededRng {
    state: u64,
}

impl SeededRng {
    pub fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    /// The seed for a test run: `REHABEXOS_FAULT_SEED` if set (to repeat a run), else
    /// from the clock.
    pub fn seed_from_env() -> u64 {
        std::env::var("REHABEXOS_FAULT_SEED")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(|| {
                std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(1, |d| d.as_nanos() as u64)
            })
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `[lo, hi)`.
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        let unit = (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        lo + (hi - lo) * unit
    }

    /// Uniform index below `n` (`n > 0`).
    pub fn index(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }
}

/// What the probe saw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Seen {
    Motor(MotorCommand),
    Supervisor(SupervisorCommand),
    State(JointState),
}

/// One message and when it arrived at the probe.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Event {
    pub at: Instant,
    pub seen: Seen,
}

/// A Zenoh peer of the test process recording the system's control traffic: motor
/// commands and supervisor commands (`<prefix>/*/command`) and joint states. It listens
/// on loopback like every member, so it keeps its direct links to the agents and the
/// supervisor when the plant (the hub) is killed.
pub struct Probe {
    session: zenoh::Session,
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    events: Arc<Mutex<Vec<Event>>>,
}

impl std::fmt::Debug for Probe {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Probe").finish_non_exhaustive()
    }
}

impl Probe {
    pub fn open(system: &System) -> Result<Probe, String> {
        let (keys, session) = system.open_session()?;
        let events = Arc::new(Mutex::new(Vec::with_capacity(1 << 16)));
        let supervisor_command = keys.supervisor_command();
        let record = |events: &Arc<Mutex<Vec<Event>>>, seen: Seen| {
            if let Ok(mut e) = events.lock() {
                e.push(Event {
                    at: Instant::now(),
                    seen,
                });
            }
        };
        let commands = {
            let events = Arc::clone(&events);
            session
                .declare_subscriber(keys.every_joint(protocol::JointLeaf::Command))
                .callback(move |sample| {
                    let bytes = sample.payload().to_bytes();
                    let seen = if sample.key_expr().as_str() == supervisor_command {
                        protocol::decode::<SupervisorCommand>(&bytes)
                            .ok()
                            .map(Seen::Supervisor)
                    } else {
                        protocol::decode::<MotorCommand>(&bytes)
                            .ok()
                            .map(Seen::Motor)
                    };
                    if let Some(seen) = seen {
                        record(&events, seen);
                    }
                })
                .wait()
                .map_err(|e| e.to_string())?
        };
        let states = {
            let events = Arc::clone(&events);
            session
                .declare_subscriber(keys.every_joint(protocol::JointLeaf::State))
                .callback(move |sample| {
                    if let Ok(state) = protocol::decode::<JointState>(&sample.payload().to_bytes())
                    {
                        record(&events, Seen::State(state));
                    }
                })
                .wait()
                .map_err(|e| e.to_string())?
        };
        Ok(Probe {
            session,
            subscribers: vec![commands, states],
            events,
        })
    }

    /// Everything recorded so far, in arrival order.
    pub fn events(&self) -> Vec<Event> {
        self.events.lock().map(|e| e.clone()).unwrap_or_default()
    }

    /// Waits (at most `timeout`) for an event for which `done` holds; returns it.
    pub fn wait_for(&self, timeout: Duration, done: impl Fn(&Event) -> bool) -> Option<Event> {
        let give_up = Instant::now() + timeout;
        let mut from = 0;
        while Instant::now() < give_up {
            let events = self.events();
            if let Some(e) = events[from..].iter().find(|e| done(e)) {
                return Some(*e);
            }
            from = events.len();
            std::thread::sleep(Duration::from_millis(5));
        }
        None
    }

    pub fn close(self) {
        drop(self.subscribers);
        let _ = self.session.close().wait();
    }
}

/// The motor commands of `joint` in `events`, with their arrival.
pub fn motor_commands(events: &[Event], joint: JointId) -> Vec<(Instant, MotorCommand)> {
    events
        .iter()
        .filter_map(|e| match e.seen {
            Seen::Motor(c) if c.joint == joint => Some((e.at, c)),
            _ => None,
        })
        .collect()
}

/// The state reports of `joint` in `events`, with their arrival.
pub fn states(events: &[Event], joint: JointId) -> Vec<(Instant, JointState)> {
    events
        .iter()
        .filter_map(|e| match e.seen {
            Seen::State(s) if s.joint == joint => Some((e.at, s)),
            _ => None,
        })
        .collect()
}

/// The supervisor commands in `events`, with their arrival.
pub fn supervisor_commands(events: &[Event]) -> Vec<(Instant, SupervisorCommand)> {
    events
        .iter()
        .filter_map(|e| match e.seen {
            Seen::Supervisor(c) => Some((e.at, c)),
            _ => None,
        })
        .collect()
}

/// A motor-torque limit broken somewhere in a trace or a command stream.
#[derive(Debug, Clone, PartialEq)]
pub struct LimitBreach {
    pub joint: String,
    pub tick: u64,
    pub what: String,
}

/// One joint's motor limits from the configuration: the torque bound and the largest
/// change per period the rate limit allows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorLimits {
    pub torque_max_nm: f64,
    pub step_max_nm: f64,
}

impl MotorLimits {
    /// The limits of `joint`'s actuator at `period_s`.
    pub fn of(config: &SystemConfig, joint: &str, period_s: f64) -> Option<MotorLimits> {
        let a = config.joint_actuator(joint).ok()?;
        Some(MotorLimits {
            torque_max_nm: a.motor_torque_max_nm,
            step_max_nm: a.motor_torque_rate_max_nm_per_s * period_s,
        })
    }
}

/// Checks every row of a plant trace against its joint's motor limits: the commanded
/// torque finite and within `torque_max_nm`, and every change within the rate limit
/// except a switch to exactly zero (torque off is immediate by design). A change is
/// allowed one rate-limited step per tick since the value last changed: in real time a
/// late command leaves the plant holding the previous torque for a tick, and the next
/// one is then two of the agent's steps ahead (in lockstep every tick changes). A tick
/// gap (a restart, rows missing) is not a step. `slack_nm` allows for rounding.
pub fn check_motor_limits(
    rows: &[&PlantRow],
    limits: MotorLimits,
    slack_nm: f64,
) -> Vec<LimitBreach> {
    let mut breaches = check_torque_magnitude(rows, limits, slack_nm);
    check_trace_steps(rows, limits, slack_nm, &mut breaches);
    breaches
}

/// The magnitude half of [`check_motor_limits`]: every applied torque finite and within
/// `torque_max_nm`. For a starved real-time run, whose agents may answer two samples
/// within one plant tick (the plant applies the newer: two of the agent's rate-limited
/// steps in one tick), the rate is checked on the agents' command stream instead
/// ([`check_command_steps`]).
pub fn check_torque_magnitude(
    rows: &[&PlantRow],
    limits: MotorLimits,
    slack_nm: f64,
) -> Vec<LimitBreach> {
    let mut breaches = Vec::new();
    for r in rows {
        if !r.tau_m_cmd_nm.is_finite() || r.tau_m_cmd_nm.abs() > limits.torque_max_nm + slack_nm {
            breaches.push(LimitBreach {
                joint: r.joint.clone(),
                tick: r.tick,
                what: format!(
                    "tau_m {} Nm beyond +-{} Nm",
                    r.tau_m_cmd_nm, limits.torque_max_nm
                ),
            });
        }
    }
    breaches
}

/// The drive's watchdog on one joint whose agent went quiet (killed or stalled) by tick
/// `quiet_by`, from the plant's trace: the agent's last answer is the last tick at or
/// before `quiet_by` whose command changed to a non-zero torque; the drive holds it for
/// less than `watchdog_ticks` ticks, and from `last answer + watchdog_ticks` to `until`
/// (exclusive) the torque is zero. Returns the last answer's tick, or what is wrong.
pub fn check_drive_watchdog(
    rows: &[&PlantRow],
    quiet_by: u64,
    until: u64,
    watchdog_ticks: u64,
) -> Result<u64, String> {
    let (last_answer, held_nm) = rows
        .windows(2)
        .filter(|w| {
            w[1].tick <= quiet_by
                && w[1].tau_m_cmd_nm != w[0].tau_m_cmd_nm
                && w[1].tau_m_cmd_nm != 0.0
        })
        .map(|w| (w[1].tick, w[1].tau_m_cmd_nm))
        .next_back()
        .ok_or_else(|| format!("no answer with torque on by tick {quiet_by}"))?;
    let zero_from = last_answer + watchdog_ticks;
    let mut zeros = 0;
    for r in rows
        .iter()
        .filter(|r| r.tick > last_answer && r.tick < until)
    {
        if r.tick < zero_from && r.tau_m_cmd_nm != held_nm {
            return Err(format!(
                "tick {}: {} Nm, not the last answer's {held_nm} Nm (tick {last_answer}) \
                 before the watchdog's {watchdog_ticks} ticks",
                r.tick, r.tau_m_cmd_nm
            ));
        }
        if r.tick >= zero_from {
            if r.tau_m_cmd_nm != 0.0 {
                return Err(format!(
                    "tick {}: {} Nm held, {} ticks after the last answer (tick {last_answer}); \
                     the watchdog zeroes it after {watchdog_ticks}",
                    r.tick,
                    r.tau_m_cmd_nm,
                    r.tick - last_answer
                ));
            }
            zeros += 1;
        }
    }
    if zeros == 0 {
        return Err(format!(
            "no tick traced from {zero_from} to {until}: nothing shows the watchdog"
        ));
    }
    Ok(last_answer)
}

fn check_trace_steps(
    rows: &[&PlantRow],
    limits: MotorLimits,
    slack_nm: f64,
    breaches: &mut Vec<LimitBreach>,
) {
    let mut changed_at = rows.first().map_or(0, |r| r.tick);
    for w in rows.windows(2) {
        let (a, b) = (w[0], w[1]);
        if b.tick != a.tick + 1 {
            changed_at = b.tick;
            continue;
        }
        if b.tau_m_cmd_nm == a.tau_m_cmd_nm {
            continue;
        }
        let steps = (b.tick - changed_at).max(1) as f64;
        changed_at = b.tick;
        if b.tau_m_cmd_nm == 0.0 {
            continue;
        }
        let step = (b.tau_m_cmd_nm - a.tau_m_cmd_nm).abs();
        if step > steps * limits.step_max_nm + slack_nm {
            breaches.push(LimitBreach {
                joint: b.joint.clone(),
                tick: b.tick,
                what: format!(
                    "tau_m stepped {step:.3} Nm in one tick ({} -> {}), rate limit {} Nm per tick",
                    a.tau_m_cmd_nm, b.tau_m_cmd_nm, limits.step_max_nm
                ),
            });
        }
    }
}

/// The same torque bound on the commands a probe saw (the plant's trace does not exist
/// for a plant that was killed).
pub fn check_commands(
    commands: &[(Instant, MotorCommand)],
    limits: MotorLimits,
) -> Vec<LimitBreach> {
    commands
        .iter()
        .filter(|(_, c)| !c.tau_m_nm.is_finite() || c.tau_m_nm.abs() > limits.torque_max_nm)
        .map(|(_, c)| LimitBreach {
            joint: c.joint.to_string(),
            tick: c.sensor_tick,
            what: format!("command tau_m {} Nm", c.tau_m_nm),
        })
        .collect()
}

/// What a [`Flooder`] sent, by kind.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct FloodCounts {
    /// Random bytes on the joint's sensor key.
    pub sensor_garbage: u64,
    /// The joint's own samples again, at least `replay_age` after they were sent.
    pub sensor_replayed: u64,
    /// Another joint's samples on this joint's sensor key.
    pub sensor_wrong_joint: u64,
    pub setpoint_garbage: u64,
    pub setpoint_replayed: u64,
    pub setpoint_wrong_joint: u64,
    /// Random bytes on the joint's command key (the plant's input).
    pub command_garbage: u64,
    /// The joint's own motor commands again (old ticks).
    pub command_replayed: u64,
    /// Random bytes on the supervisor's command key (every agent's input).
    pub supervisor_command_garbage: u64,
}

/// Floods one joint's control keys from a foreign Zenoh session of the test process:
/// garbage, and valid messages captured from the running system and sent again later
/// (replayed, so out of order), or on the wrong joint's key. Bounded: `rounds_per_s`
/// rounds a second (each round one message of every kind), for `duration`.
pub struct Flooder {
    stop: Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<Result<FloodCounts, String>>>,
}

impl std::fmt::Debug for Flooder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Flooder").finish_non_exhaustive()
    }
}

/// Captured payloads of one key, with when they were captured.
type Captured = Arc<Mutex<std::collections::VecDeque<(Instant, Vec<u8>)>>>;

impl Flooder {
    /// Starts flooding `target`'s keys (`other` is the joint whose messages are sent as
    /// the wrong joint's).
    pub fn start(
        system: &System,
        target: JointId,
        other: JointId,
        rounds_per_s: f64,
        duration: Duration,
    ) -> Result<Flooder, String> {
        let (keys, session) = system.open_session()?;
        // Only messages that decode as what the key carries, for the joint expected: the
        // flooder's own puts on the target's keys come back to its subscribers too.
        let capture = |key: String,
                       keep: fn(&[u8], JointId) -> bool,
                       joint: JointId|
         -> Result<(Captured, zenoh::pubsub::Subscriber<()>), String> {
            let store: Captured = Arc::new(Mutex::new(std::collections::VecDeque::new()));
            let sink = Arc::clone(&store);
            let sub = session
                .declare_subscriber(key)
                .callback(move |sample| {
                    let bytes = sample.payload().to_bytes();
                    if !keep(&bytes, joint) {
                        return;
                    }
                    if let Ok(mut q) = sink.lock() {
                        q.push_back((Instant::now(), bytes.into_owned()));
                        // A second of history at most.
                        while q.len() > 1000 {
                            q.pop_front();
                        }
                    }
                })
                .wait()
                .map_err(|e| e.to_string())?;
            Ok((store, sub))
        };
        let sensor: fn(&[u8], JointId) -> bool =
            |b, j| protocol::decode::<protocol::SensorSample>(b).is_ok_and(|m| m.joint == j);
        let setpoint: fn(&[u8], JointId) -> bool =
            |b, j| protocol::decode::<protocol::Setpoint>(b).is_ok_and(|m| m.joint == j);
        let command: fn(&[u8], JointId) -> bool =
            |b, j| protocol::decode::<MotorCommand>(b).is_ok_and(|m| m.joint == j);
        let (own_sensor, s1) = capture(keys.sensor(target), sensor, target)?;
        let (other_sensor, s2) = capture(keys.sensor(other), sensor, other)?;
        let (own_setpoint, s3) = capture(keys.setpoint(target), setpoint, target)?;
        let (other_setpoint, s4) = capture(keys.setpoint(other), setpoint, other)?;
        let (own_command, s5) = capture(keys.command(target), command, target)?;
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        let (sensor_key, setpoint_key, command_key, sup_key) = (
            keys.sensor(target),
            keys.setpoint(target),
            keys.command(target),
            keys.supervisor_command(),
        );
        let thread = std::thread::Builder::new()
            .name("flooder".into())
            .spawn(move || {
                let subscribers = [s1, s2, s3, s4, s5];
                let mut counts = FloodCounts::default();
                let mut rng = SeededRng::new(0x5eed);
                let period = Duration::from_secs_f64(1.0 / rounds_per_s.max(1.0));
                let replay_age = Duration::from_millis(50);
                let start = Instant::now();
                let mut next = start;
                let put = |key: &str, bytes: Vec<u8>| session.put(key, bytes).wait().is_ok();
                // The oldest capture at least `replay_age` old, or for the wrong joint the
                // newest (its sequence number may well be ahead of the target's: it must
                // be rejected for its joint, not for its age).
                let old = |q: &Captured| -> Option<Vec<u8>> {
                    let q = q.lock().ok()?;
                    let now = Instant::now();
                    // From the middle of the history: old enough, and not always the
                    // same message.
                    let idx = q.len() / 2;
                    q.iter()
                        .skip(idx)
                        .find(|(at, _)| now.duration_since(*at) >= replay_age)
                        .or_else(|| {
                            q.iter()
                                .find(|(at, _)| now.duration_since(*at) >= replay_age)
                        })
                        .map(|(_, b)| b.clone())
                };
                let newest = |q: &Captured| -> Option<Vec<u8>> {
                    q.lock().ok()?.back().map(|(_, b)| b.clone())
                };
                while start.elapsed() < duration && !flag.load(std::sync::atomic::Ordering::Relaxed)
                {
                    // Random bytes that never carry the wire format's version byte: a
                    // random body behind a valid envelope could, rarely, decode as a
                    // plausible message with a sequence number from the future, which
                    // is forgery (the access-control work), not garbage.
                    let garbage = |rng: &mut SeededRng| -> Vec<u8> {
                        let len = 1 + rng.index(64);
                        let mut bytes: Vec<u8> = (0..len).map(|_| rng.next_u64() as u8).collect();
                        if bytes[0] == protocol::wire::FORMAT_VERSION {
                            bytes[0] ^= 0x80;
                        }
                        bytes
                    };
                    if put(&sensor_key, garbage(&mut rng)) {
                        counts.sensor_garbage += 1;
                    }
                    if let Some(b) = old(&own_sensor)
                        && put(&sensor_key, b)
                    {
                        counts.sensor_replayed += 1;
                    }
                    if let Some(b) = newest(&other_sensor)
                        && put(&sensor_key, b)
                    {
                        counts.sensor_wrong_joint += 1;
                    }
                    if put(&setpoint_key, garbage(&mut rng)) {
                        counts.setpoint_garbage += 1;
                    }
                    if let Some(b) = old(&own_setpoint)
                        && put(&setpoint_key, b)
                    {
                        counts.setpoint_replayed += 1;
                    }
                    if let Some(b) = newest(&other_setpoint)
                        && put(&setpoint_key, b)
                    {
                        counts.setpoint_wrong_joint += 1;
                    }
                    if put(&command_key, garbage(&mut rng)) {
                        counts.command_garbage += 1;
                    }
                    if let Some(b) = old(&own_command)
                        && put(&command_key, b)
                    {
                        counts.command_replayed += 1;
                    }
                    if put(&sup_key, garbage(&mut rng)) {
                        counts.supervisor_command_garbage += 1;
                    }
                    next += period;
                    let now = Instant::now();
                    if next > now {
                        std::thread::sleep(next - now);
                    } else {
                        // Behind (a loaded machine): do not burst to catch up.
                        next = now;
                    }
                }
                drop(subscribers);
                let _ = session.close().wait();
                Ok(counts)
            })
            .map_err(|e| e.to_string())?;
        Ok(Flooder {
            stop,
            thread: Some(thread),
        })
    }

    /// Waits for the flood to end and returns what it sent.
    pub fn finish(mut self) -> Result<FloodCounts, String> {
        let Some(thread) = self.thread.take() else {
            return Err("already finished".into());
        };
        thread
            .join()
            .map_err(|_| String::from("the flooder panicked"))?
    }
}

impl Drop for Flooder {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// The rate limit on an agent's own command stream: between two consecutive commands
/// (by `seq`) at most one rate-limited step, except a switch to exactly zero. In real
/// time this is the check that belongs to the agent: the plant applies the latest
/// command at each tick, so two commands of one tick show as one double step there.
pub fn check_command_steps(
    commands: &[(Instant, MotorCommand)],
    limits: MotorLimits,
    slack_nm: f64,
) -> Vec<LimitBreach> {
    let mut sorted: Vec<&MotorCommand> = commands.iter().map(|(_, c)| c).collect();
    sorted.sort_by_key(|c| c.seq);
    sorted
        .windows(2)
        .filter(|w| w[1].seq == w[0].seq + 1 && w[1].tau_m_nm != 0.0)
        .filter(|w| (w[1].tau_m_nm - w[0].tau_m_nm).abs() > limits.step_max_nm + slack_nm)
        .map(|w| LimitBreach {
            joint: w[1].joint.to_string(),
            tick: w[1].sensor_tick,
            what: format!(
                "command stepped {} -> {} Nm (seq {})",
                w[0].tau_m_nm, w[1].tau_m_nm, w[1].seq
            ),
        })
        .collect()
}

/// Milliseconds from `from` to `to` (negative if `to` is earlier).
pub fn ms_between(from: Instant, to: Instant) -> f64 {
    if to >= from {
        (to - from).as_secs_f64() * 1e3
    } else {
        -((from - to).as_secs_f64() * 1e3)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn row(tick: u64, tau_m: f64) -> PlantRow {
        PlantRow {
            tick,
            joint: "J1".into(),
            tau_s_true_nm: 0.0,
            theta_l_rad: 0.0,
            tau_m_cmd_nm: tau_m,
            tau_l_nm: 0.0,
            tau_g_nm: 0.0,
        }
    }

    #[test]
    fn the_seeded_rng_repeats_and_stays_in_range() {
        let mut a = SeededRng::new(42);
        let mut b = SeededRng::new(42);
        for _ in 0..1000 {
            let x = a.uniform(1.5, 3.0);
            assert_eq!(x, b.uniform(1.5, 3.0));
            assert!((1.5..3.0).contains(&x));
            assert!(a.index(4) < 4);
            b.index(4);
        }
        assert_ne!(SeededRng::new(1).next_u64(), SeededRng::new(2).next_u64());
    }

    #[test]
    fn limits_catch_a_torque_and_a_rate_breach_but_not_torque_off() {
        let limits = MotorLimits {
            torque_max_nm: 200.0,
            step_max_nm: 20.0,
        };
        let rows = [
            row(0, 10.0),
            row(1, 25.0),
            row(2, 0.0),
            row(3, 19.0),
            row(5, 150.0),
            row(6, 171.0),
            row(7, 190.0),
            row(8, 201.0),
            // Held for a tick (a late command), then two steps at once: allowed.
            row(9, 185.0),
            row(10, 185.0),
            row(11, 145.0),
            row(12, 105.0),
        ];
        let refs: Vec<&PlantRow> = rows.iter().collect();
        let b = check_motor_limits(&refs, limits, 1e-9);
        let ticks: Vec<u64> = b.iter().map(|b| b.tick).collect();
        // 8: over 200 Nm; 6: a 21 Nm step; 12: 40 Nm in one tick. Not 2 (off), not 5
        // (after a gap), not 11 (40 Nm two ticks after the last change).
        assert_eq!(ticks, vec![8, 6, 12], "{b:?}");
    }
}
