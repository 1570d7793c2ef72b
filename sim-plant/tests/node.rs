#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The plant's node in memory: inputs in, a simulated clock, what it sends recorded
//! ([`protocol::node::Recorded`]). Each test drives the real `PlantNode` the process runs,
//! so the loop's decisions (when to step, what to count, what goes out and in what order)
//! are checked without Zenoh, threads or a wall clock.

use protocol::node::{Input, Node, PublicationId, QueryId, QueryableId, Recorded};
use protocol::status::plant::{PlantInfo, PlantStatus, RunState, StopReason};
use protocol::{
    InteractionSample, JointId, JointTruth, Keys, MotorCommand, Pacing, SensorSample,
    SupervisorTick,
};
use sim_plant::messages::{Stamp, sensor_message};
use sim_plant::node::{COMMANDS, INFO, SUPERVISOR_TICKS};
use sim_plant::{Notice, PlantNode, PlantSettings, RunError, Scenario, ScenarioOptions};

const MS: u64 = 1_000_000;

fn keys() -> Keys {
    Keys::new("rehabexos").unwrap()
}

fn scenario(name: &str) -> Scenario {
    let config = protocol::SystemConfig::embedded().unwrap();
    Scenario::build(name, &config, &ScenarioOptions::default()).unwrap()
}

fn settings(name: &str, pacing: Pacing, ticks: u64) -> PlantSettings {
    let scenario = scenario(name);
    let joints = scenario.joints.iter().map(|j| j.parse().unwrap()).collect();
    PlantSettings {
        keys: keys(),
        scenario,
        joints,
        pacing,
        period_s: 1e-3,
        ticks_planned: ticks,
        limit: StopReason::MaxTicks,
        lockstep_timeout_ms: 1000,
        drive_watchdog_ticks: sim_plant::DRIVE_WATCHDOG_TICKS,
        wait_for_agents_ms: 10_000,
        start_settle_ms: 0,
        supervisor_every: 0,
        truth_every: 1,
        status_hz: 0.0,
        seed: 1,
        handle_sensor_noise_nm: sim_plant::HANDLE_SENSOR_NOISE_NM,
        sequence_base: 1000,
        wait_for_subscribers: false,
        trace: false,
    }
}

/// A node with what it sent, driven at explicit times.
struct Harness {
    node: PlantNode,
    out: Recorded,
    keys: Keys,
}

impl Harness {
    fn new(settings: PlantSettings) -> Self {
        Self {
            node: PlantNode::new(settings).unwrap(),
            out: Recorded::default(),
            keys: keys(),
        }
    }

    fn joints(&self) -> Vec<JointId> {
        self.node.joints().to_vec()
    }

    fn token(&mut self, now_ns: u64, key: &str, alive: bool) {
        self.node
            .handle(now_ns, Input::Token { key, alive }, &mut self.out);
    }

    fn agents(&mut self, now_ns: u64, alive: bool) {
        for joint in self.joints() {
            let key = self.keys.alive_agent(joint);
            self.token(now_ns, &key, alive);
        }
    }

    fn wake(&mut self, now_ns: u64) {
        self.node.handle(now_ns, Input::Wake, &mut self.out);
    }

    /// Wakes the node whenever it asks, up to `until_ns`; returns the last wake time.
    fn wake_until(&mut self, until_ns: u64) -> u64 {
        let mut last = 0;
        while let Some(wake) = self.node.next_wake_ns() {
            if wake > until_ns {
                break;
            }
            self.wake(wake);
            last = wake;
        }
        last
    }

    fn command_bytes(joint: JointId, tick: u64, tau_m_nm: f64, sensor_ts: u64) -> Vec<u8> {
        protocol::encode(&MotorCommand {
            joint,
            seq: 10 + tick,
            timestamp_ns: 0,
            tau_m_nm,
            sensor_seq: 1000 + tick,
            sensor_tick: tick,
            sensor_timestamp_ns: sensor_ts,
        })
        .unwrap()
    }

    fn command(&mut self, now_ns: u64, joint: JointId, tick: u64, tau_m_nm: f64, sensor_ts: u64) {
        let key = self.keys.command(joint);
        let payload = Self::command_bytes(joint, tick, tau_m_nm, sensor_ts);
        self.node.handle(
            now_ns,
            Input::Message {
                subscription: COMMANDS,
                key: &key,
                payload: &payload,
            },
            &mut self.out,
        );
    }

    fn supervisor_tick(&mut self, now_ns: u64, tick: u64) {
        let key = self.keys.supervisor_tick();
        let payload = protocol::encode(&SupervisorTick {
            seq: tick,
            timestamp_ns: 0,
            tick,
        })
        .unwrap();
        self.node.handle(
            now_ns,
            Input::Message {
                subscription: SUPERVISOR_TICKS,
                key: &key,
                payload: &payload,
            },
            &mut self.out,
        );
    }

    fn take(&mut self) -> Vec<(PublicationId, Vec<u8>)> {
        std::mem::take(&mut self.out.published)
    }

    fn sensors(&self, sent: &[(PublicationId, Vec<u8>)]) -> Vec<SensorSample> {
        let ids = &self.node.publications().sensor;
        sent.iter()
            .filter(|(id, _)| ids.contains(id))
            .map(|(_, bytes)| protocol::decode::<SensorSample>(bytes).unwrap())
            .collect()
    }

    fn take_sensors(&mut self) -> Vec<SensorSample> {
        let sent = self.take();
        self.sensors(&sent)
    }

    fn take_statuses(&mut self) -> Vec<PlantStatus> {
        let sent = self.take();
        self.statuses(&sent)
    }

    fn statuses(&self, sent: &[(PublicationId, Vec<u8>)]) -> Vec<PlantStatus> {
        let id = self.node.publications().status;
        sent.iter()
            .filter(|(p, _)| *p == id)
            .map(|(_, bytes)| serde_json::from_slice::<PlantStatus>(bytes).unwrap())
            .collect()
    }
}

#[test]
fn declarations_name_every_key_with_its_traffic() {
    let mut s = settings("fig7", Pacing::Lockstep, 10);
    s.supervisor_every = 4;
    let node = PlantNode::new(s).unwrap();
    let d = node.declarations();
    let keys: Vec<&str> = d.publications.iter().map(|p| p.key.as_str()).collect();
    assert_eq!(
        keys,
        [
            "rehabexos/J1/sensor",
            "rehabexos/plant/truth/J1",
            "rehabexos/J1/interaction",
            "rehabexos/plant/status",
        ]
    );
    use protocol::node::{PayloadEncoding, Traffic};
    let traffic: Vec<Traffic> = d.publications.iter().map(|p| p.traffic).collect();
    assert_eq!(
        traffic,
        [
            Traffic::Control,
            Traffic::Truth,
            Traffic::Control,
            Traffic::Telemetry
        ]
    );
    assert_eq!(d.publications[3].encoding, PayloadEncoding::Json);
    let p = node.publications();
    assert_eq!(p.sensor, [PublicationId(0)]);
    assert_eq!(p.truth, [PublicationId(1)]);
    assert_eq!(p.interaction, [PublicationId(2)]);
    assert_eq!(p.status, PublicationId(3));
    assert_eq!(
        d.subscriptions,
        ["rehabexos/*/command", "rehabexos/supervisor/tick"]
    );
    assert_eq!(d.watched_tokens, ["rehabexos/alive/*"]);
    assert_eq!(d.token.as_deref(), Some("rehabexos/alive/plant"));
    assert_eq!(d.queryables, ["rehabexos/plant/info"]);

    // Real time never subscribes to the supervisor's ticks; the arm has no handle sensor.
    let mut s = settings("arm-hold", Pacing::RealTime, 10);
    s.supervisor_every = 4;
    let node = PlantNode::new(s).unwrap();
    let d = node.declarations();
    assert_eq!(d.subscriptions, ["rehabexos/*/command"]);
    assert_eq!(d.publications.len(), 4 * 2 + 1);
    assert!(node.publications().interaction.is_empty());
}

/// Lockstep: tick n's samples out, every joint's command in, one step, tick n+1's
/// samples, each the plant's own stepped with the commanded torques, bit for bit.
#[test]
fn lockstep_steps_when_every_command_is_in_and_matches_the_plant_bit_for_bit() {
    let mut h = Harness::new(settings("arm-hold", Pacing::Lockstep, 5));
    let mut reference = scenario("arm-hold");
    let joints = h.joints();
    assert_eq!(joints.len(), 4);
    h.wake(0);
    assert_eq!(h.node.state(), RunState::WaitingForAgents);
    h.agents(MS, true);
    assert_eq!(h.node.state(), RunState::Running);
    let mut now = MS;
    for tick in 0..5u64 {
        let sent = h.take();
        // Per tick: every joint's sensor sample, then every joint's truth.
        let p = h.node.publications().clone();
        let order: Vec<PublicationId> = sent.iter().map(|(id, _)| *id).collect();
        let expected: Vec<PublicationId> = p.sensor.iter().chain(&p.truth).copied().collect();
        assert_eq!(order, expected, "tick {tick}");
        let samples = h.sensors(&sent);
        for (i, sample) in samples.iter().enumerate() {
            assert_eq!(sample.tick, tick);
            assert_eq!(sample.joint, joints[i]);
            assert_eq!(sample.seq, 1000 + tick, "sequence numbers from the base");
            assert_eq!(sample.timestamp_ns, now);
            let stamp = Stamp {
                joint: joints[i],
                seq: sample.seq,
                timestamp_ns: now,
                tick,
            };
            let want = sensor_message(stamp, &reference.plant.sample().sensors[i]);
            assert_eq!(*sample, want, "tick {tick} joint {i}");
        }
        let truth_id = p.truth[0];
        let truth = sent.iter().find(|(id, _)| *id == truth_id).unwrap();
        assert_eq!(protocol::decode::<JointTruth>(&truth.1).unwrap().tick, tick);

        let torques: Vec<f64> = (0..4)
            .map(|i| (tick as f64 + 1.0) * (i as f64 - 1.5))
            .collect();
        for (i, &joint) in joints.iter().enumerate().take(3) {
            now += 10_000;
            h.command(now, joint, tick, torques[i], samples[i].timestamp_ns);
            assert_eq!(h.node.ticks_stepped(), tick, "3 of 4 answers: no step");
        }
        now += 10_000;
        h.command(now, joints[3], tick, torques[3], samples[3].timestamp_ns);
        assert_eq!(h.node.ticks_stepped(), tick + 1, "the last answer steps");
        reference.plant.step(&torques, 1e-3).unwrap();
        if tick < 4 {
            // The next samples are stamped after the step: at the wake asked for at once.
            assert!(h.take().is_empty(), "nothing sent between step and wake");
            assert_eq!(h.node.next_wake_ns(), Some(now));
            now += 5_000;
            h.wake(now);
        }
    }
    assert!(h.node.finished());
    assert_eq!(h.node.next_wake_ns(), None);
    assert!(h.take().is_empty(), "no samples after the last step");
    let summary = h.node.summary(now, None);
    assert_eq!(summary.ticks, 5);
    assert_eq!(summary.stop, StopReason::MaxTicks);
    for joint in &summary.joints {
        let c = joint.counters;
        assert_eq!((c.applied, c.misses, c.late), (5, 0, 0));
    }
    // Loop latency: receive time minus the echoed sample timestamp, one per command.
    assert_eq!(summary.loop_latency_us.count, 20);
    assert!(summary.loop_latency_us.p50_us.unwrap() > 0.0);
}

#[test]
fn lockstep_missing_command_steps_at_the_timeout_and_counts_a_miss() {
    let mut h = Harness::new(settings("fig7", Pacing::Lockstep, 3));
    let j1 = h.joints()[0];
    h.agents(0, true);
    assert_eq!(h.node.ticks_stepped(), 0);
    // The tick's deadline is the timeout after its samples; the info refreshes before it.
    let deadline = 1000 * MS;
    let mut refreshes = 0;
    while h.node.ticks_stepped() == 0 {
        let wake = h.node.next_wake_ns().unwrap();
        assert!(wake <= deadline);
        h.wake(wake);
        refreshes += 1;
    }
    assert!(refreshes > 5, "the info is refreshed while waiting");
    assert_eq!(h.node.gate().joint_counters(j1).unwrap().misses, 1);
    assert_eq!(h.node.next_wake_ns(), Some(deadline));
    h.take();
    h.wake(deadline);
    assert_eq!(h.take_sensors()[0].tick, 1);
    // The missed answer arriving after its tick was stepped is late and ignored.
    h.command(deadline + MS, j1, 0, 5.0, 0);
    let counters = *h.node.gate().joint_counters(j1).unwrap();
    assert_eq!((counters.late, counters.applied), (1, 0));
    assert_eq!(h.node.gate().held_nm().collect::<Vec<_>>(), [0.0]);
}

#[test]
fn lockstep_does_not_wait_for_an_agent_whose_token_is_gone_and_waits_again_when_back() {
    let mut h = Harness::new(settings("arm-hold", Pacing::Lockstep, 10));
    let joints = h.joints();
    h.agents(0, true);
    let gone = h.keys.alive_agent(joints[3]);
    h.token(MS, &gone, false);
    for &joint in &joints[..3] {
        h.command(2 * MS, joint, 0, 1.0, 0);
    }
    assert_eq!(h.node.ticks_stepped(), 1, "no wait for the gone agent");
    assert_eq!(h.node.gate().joint_counters(joints[3]).unwrap().misses, 1);
    h.wake(3 * MS);
    h.token(4 * MS, &gone, true);
    for &joint in &joints[..3] {
        h.command(5 * MS, joint, 1, 1.0, 0);
    }
    assert_eq!(
        h.node.ticks_stepped(),
        1,
        "back: its answer is awaited again"
    );
    h.command(6 * MS, joints[3], 1, 1.0, 0);
    assert_eq!(h.node.ticks_stepped(), 2);
    // Gone while the others have all answered: the tick steps on the token's going.
    h.wake(7 * MS);
    for &joint in &joints[..3] {
        h.command(8 * MS, joint, 2, 1.0, 0);
    }
    assert_eq!(h.node.ticks_stepped(), 2);
    h.token(9 * MS, &gone, false);
    assert_eq!(h.node.ticks_stepped(), 3);
}

#[test]
fn supervisor_gate_holds_every_nth_tick_until_its_tick_and_lets_go_when_it_is_gone() {
    let mut s = settings("fig7", Pacing::Lockstep, 12);
    s.supervisor_every = 4;
    let mut h = Harness::new(s);
    let j1 = h.joints()[0];
    h.agents(0, true);
    assert!(h.node.is_waiting(), "the supervisor's token is awaited too");
    let supervisor = h.keys.alive_supervisor();
    h.token(MS, &supervisor, true);
    assert!(h.node.is_running());
    let mut now = MS;
    for tick in 0..8u64 {
        now += MS;
        if tick == 3 {
            // An acknowledgement ahead of its tick is kept and used when the tick opens.
            h.supervisor_tick(now, 4);
        }
        h.command(now, j1, tick, 0.0, 0);
        if tick % 4 == 0 && tick != 4 {
            assert_eq!(
                h.node.ticks_stepped(),
                tick,
                "tick {tick} waits for the supervisor"
            );
            now += MS;
            h.supervisor_tick(now, tick);
        }
        assert_eq!(h.node.ticks_stepped(), tick + 1, "tick {tick}");
        now += MS;
        h.wake(now);
    }
    // Ticks 0 and 4 acknowledged; tick 8 is open.
    let counters = *h.node.supervisor_gate().counters();
    assert_eq!(
        (counters.gated_ticks, counters.acknowledged, counters.ahead),
        (3, 2, 1)
    );
    // Token gone at tick 8: no waiting, a miss counted, a warning said once.
    h.token(now, &supervisor, false);
    let notices: Vec<Notice> = h.node.drain_notices().collect();
    assert!(
        notices
            .iter()
            .any(|n| matches!(n, Notice::SupervisorGone { tick: 8, .. }) && n.is_warning()),
        "{notices:?}"
    );
    h.command(now + MS, j1, 8, 0.0, 0);
    assert_eq!(h.node.ticks_stepped(), 9);
    let report = h.node.supervisor_gate().report().unwrap();
    assert_eq!(report.counters.misses, 1);
    assert_eq!(report.lost_at_tick, Some(8));

    // Undecodable ticks are counted, and said once.
    let mut s = settings("fig7", Pacing::Lockstep, 12);
    s.supervisor_every = 4;
    let mut h = Harness::new(s);
    let key = h.keys.supervisor_tick();
    for _ in 0..2 {
        h.node.handle(
            0,
            Input::Message {
                subscription: SUPERVISOR_TICKS,
                key: &key,
                payload: &[9, 9, 9],
            },
            &mut h.out,
        );
    }
    assert_eq!(h.node.supervisor_gate().counters().malformed, 2);
    let said = h
        .node
        .drain_notices()
        .filter(|n| matches!(n, Notice::UndecodableSupervisorTick { .. }))
        .count();
    assert_eq!(said, 1);
}

#[test]
fn lockstep_supervisor_miss_at_the_timeout_is_counted_and_said_once() {
    let mut s = settings("fig7", Pacing::Lockstep, 12);
    s.supervisor_every = 4;
    s.lockstep_timeout_ms = 5;
    let mut h = Harness::new(s);
    let j1 = h.joints()[0];
    h.agents(0, true);
    h.token(0, &h.keys.alive_supervisor(), true);
    h.command(MS, j1, 0, 0.0, 0);
    assert_eq!(h.node.ticks_stepped(), 0);
    assert_eq!(h.node.next_wake_ns(), Some(5 * MS));
    h.wake(5 * MS);
    assert_eq!(h.node.ticks_stepped(), 1);
    assert_eq!(h.node.supervisor_gate().counters().misses, 1);
    let notices: Vec<Notice> = h.node.drain_notices().collect();
    assert!(notices.contains(&Notice::SupervisorMiss {
        tick: 0,
        timeout_ms: 5
    }));
}

/// Real time: a step at each deadline, `start + n * period`, with the torque each joint
/// holds (the latest command; a tick without an answer keeps the previous one).
#[test]
fn real_time_steps_at_deadlines_with_the_held_torque() {
    let mut s = settings("fig7", Pacing::RealTime, 4);
    s.trace = true;
    let mut h = Harness::new(s);
    let j1 = h.joints()[0];
    let start = 7 * MS;
    h.agents(start, true);
    let sent = h.take();
    // The handle sensor's reading goes before the tick's sensor sample.
    let p = h.node.publications().clone();
    let order: Vec<PublicationId> = sent.iter().map(|(id, _)| *id).collect();
    assert_eq!(order, [p.interaction[0], p.sensor[0], p.truth[0]]);
    let interaction = protocol::decode::<InteractionSample>(&sent[0].1).unwrap();
    assert_eq!((interaction.tick, interaction.timestamp_ns), (0, start));
    assert_eq!(h.node.next_wake_ns(), Some(start + MS));
    // A command before the deadline changes nothing until the step.
    h.command(start + 300_000, j1, 0, 2.0, start);
    assert_eq!(h.node.ticks_stepped(), 0);
    // A wake before the deadline does not step.
    h.wake(start + 500_000);
    assert_eq!(h.node.ticks_stepped(), 0);
    h.wake(start + MS + 20_000);
    assert_eq!(h.node.ticks_stepped(), 1);
    let rows: Vec<_> = h.node.take_trace_rows().unwrap().collect();
    assert_eq!((rows[0].tick, rows[0].tau_m_cmd_nm), (0, 2.0));
    assert!(h.node.take_trace_rows().is_none(), "rows handed out once");
    let due = h.node.next_wake_ns().unwrap();
    assert_eq!(
        due,
        start + MS + 20_000,
        "samples due at once after the step"
    );
    h.take();
    h.wake(due + 3_000);
    let samples = h.take_sensors();
    assert_eq!((samples[0].tick, samples[0].timestamp_ns), (1, due + 3_000));
    // No answer to tick 1: tick 2 is stepped holding 2.0, and tick 1 counts late.
    assert_eq!(h.node.next_wake_ns(), Some(start + 2 * MS));
    h.wake(start + 2 * MS);
    let rows: Vec<_> = h.node.take_trace_rows().unwrap().collect();
    assert_eq!((rows[0].tick, rows[0].tau_m_cmd_nm), (1, 2.0));
    assert_eq!(h.node.gate().joint_counters(j1).unwrap().late, 1);
    // A step more than a period late is an overrun.
    h.wake(start + 2 * MS);
    h.wake(start + 3 * MS + 1_500_000);
    assert_eq!(h.node.ticks_stepped(), 3);
    let status = h.node.status(start + 4 * MS);
    assert_eq!(status.overruns, 1);
    assert_eq!(status.tick_lateness_us.unwrap().count, 3);
    assert_eq!(status.mode, Pacing::RealTime);
    // The last tick: no samples after it, and the run ends at its planned ticks.
    h.wake(start + 5 * MS);
    h.take();
    h.wake(start + 5 * MS);
    h.wake(start + 5 * MS);
    assert_eq!(h.node.ticks_stepped(), 4);
    assert!(h.node.finished());
    assert!(h.take_sensors().is_empty());
}

#[test]
fn waiting_for_agents_counts_early_commands_and_starts_on_every_token_and_subscriber() {
    let mut s = settings("arm-hold", Pacing::Lockstep, 10);
    s.wait_for_subscribers = true;
    let mut h = Harness::new(s);
    let joints = h.joints();
    // A command before tick 0 answers nothing: counted as ahead.
    h.command(0, joints[0], 0, 1.0, 0);
    assert_eq!(h.node.gate().joint_counters(joints[0]).unwrap().ahead, 1);
    for &joint in &joints[..3] {
        h.token(MS, &h.keys.alive_agent(joint), true);
    }
    // Tokens of others (the plant itself, a tool) change nothing.
    h.token(MS, &h.keys.alive_plant(), true);
    assert!(h.node.is_waiting());
    h.token(2 * MS, &h.keys.alive_agent(joints[3]), true);
    assert!(h.node.is_waiting(), "no subscriber reported yet");
    for i in 0..4 {
        h.node.set_sensor_subscribed(3 * MS, i, i != 2, &mut h.out);
    }
    assert!(h.node.is_waiting());
    h.node.set_sensor_subscribed(4 * MS, 2, true, &mut h.out);
    assert!(h.node.is_running());
    let notices: Vec<Notice> = h.node.drain_notices().collect();
    let started = notices
        .iter()
        .find(|n| matches!(n, Notice::Started { .. }))
        .unwrap();
    assert_eq!(
        started.to_string(),
        "arm-hold in lockstep mode: 10 ticks of 0.001 s for J1, J2, J3, J4"
    );
}

#[test]
fn real_time_tick_0_waits_until_everyone_has_been_there_for_the_settle_time() {
    let mut s = settings("arm-hold", Pacing::RealTime, 10);
    s.start_settle_ms = 500;
    s.wait_for_agents_ms = 300;
    let mut h = Harness::new(s);
    let joints = h.joints();
    h.wake(0);
    h.agents(100 * MS, true);
    assert!(h.node.is_waiting());
    assert_eq!(h.node.state(), RunState::Settling);
    assert!(h.take_sensors().is_empty(), "no sample while settling");
    let notices: Vec<String> = h.node.drain_notices().map(|n| n.to_string()).collect();
    assert_eq!(
        notices,
        ["every joint's agent is here: tick 0 in 500 ms, once the processes' start-up has settled"]
    );
    // An agent that leaves while settling restarts the settle when it is back; the
    // wait for the agents (300 ms) does not fail a run whose agents are all there.
    h.token(200 * MS, &h.keys.alive_agent(joints[2]), false);
    assert_eq!(h.node.state(), RunState::WaitingForAgents);
    h.token(250 * MS, &h.keys.alive_agent(joints[2]), true);
    let last = h.wake_until(750 * MS - 1);
    assert!(h.node.is_waiting(), "woken last at {last}");
    assert!(h.node.take_error().is_none());
    assert!(h.take_sensors().is_empty());
    assert_eq!(h.node.next_wake_ns(), Some(750 * MS));
    h.wake(750 * MS);
    assert!(h.node.is_running());
    let samples = h.take_sensors();
    assert_eq!(samples.len(), joints.len());
    assert!(
        samples
            .iter()
            .all(|s| (s.tick, s.timestamp_ns) == (0, 750 * MS))
    );
}

#[test]
fn lockstep_ignores_the_start_settle() {
    let mut s = settings("arm-hold", Pacing::Lockstep, 10);
    s.start_settle_ms = 500;
    let mut h = Harness::new(s);
    h.agents(MS, true);
    assert!(h.node.is_running());
    assert_eq!(h.take_sensors().len(), 4);
}

#[test]
fn waiting_too_long_fails_naming_what_is_missing() {
    let mut s = settings("arm-hold", Pacing::Lockstep, 10);
    s.wait_for_agents_ms = 50;
    s.supervisor_every = 4;
    s.wait_for_subscribers = true;
    let mut h = Harness::new(s);
    let joints = h.joints();
    h.wake(0);
    h.token(MS, &h.keys.alive_agent(joints[1]), true);
    let last = h.wake_until(u64::MAX);
    assert_eq!(last, 50 * MS);
    assert!(h.node.finished());
    let error = h.node.take_error().unwrap();
    assert!(matches!(error, RunError::NoAgents { .. }));
    let text = error.to_string();
    assert!(
        text.starts_with("after waiting 50 ms for the agents and the supervisor: "),
        "{text}"
    );
    assert!(
        text.contains("rehabexos/alive/J1, rehabexos/alive/J3"),
        "{text}"
    );
    assert!(
        text.contains("nothing subscribes to rehabexos/J2/sensor"),
        "{text}"
    );
    assert!(text.contains("rehabexos/alive/supervisor"), "{text}");
}

#[test]
fn status_goes_out_at_its_period_and_the_info_answers_queries() {
    let mut s = settings("fig7", Pacing::Lockstep, 1000);
    s.status_hz = 10.0;
    let mut h = Harness::new(s);
    let j1 = h.joints()[0];
    h.wake(0);
    let first = h.take_statuses();
    assert_eq!(first.len(), 1, "one status at once");
    assert_eq!(first[0].state, RunState::WaitingForAgents);
    assert_eq!(h.node.next_wake_ns(), Some(100 * MS));
    h.agents(50 * MS, true);
    // Answered at once, every tick, for 1 s of simulated time: 10 statuses.
    let mut now = 50 * MS;
    let mut statuses = Vec::new();
    while now < 1050 * MS {
        now += 500_000;
        h.command(now, j1, h.node.ticks_stepped(), 0.0, 0);
        now += 500_000;
        h.wake(now);
        statuses.extend(h.take_statuses());
    }
    assert_eq!(statuses.len(), 10, "10 Hz");
    assert!(statuses.iter().all(|s| s.state == RunState::Running));
    assert!(statuses.windows(2).all(|w| w[1].tick > w[0].tick));
    // The info answer is the latest refresh's.
    h.node.handle(
        now,
        Input::Query {
            queryable: QueryableId(0),
            id: QueryId(7),
            payload: &[],
        },
        &mut h.out,
    );
    let (id, json) = h.out.replies.pop().unwrap();
    assert_eq!(id, QueryId(7));
    let info: PlantInfo = serde_json::from_slice(&json).unwrap();
    assert_eq!(info.scenario, "fig7");
    assert_eq!(info.mode, Pacing::Lockstep);
    assert_eq!(info.ticks_planned, 1000);
    assert_eq!(info.status.tick, statuses.last().unwrap().tick);
    assert_eq!(h.node.info_json().as_bytes(), json.as_slice());

    // With the status off, nothing goes out on its key but the info still refreshes.
    let mut h = Harness::new(settings("fig7", Pacing::Lockstep, 10));
    h.wake(0);
    let before = h.out.answers.len();
    h.wake(100 * MS);
    assert!(h.take_statuses().is_empty());
    assert_eq!(h.out.answers.len(), before + 1);
    let (queryable, json) = h.out.answers.last().unwrap();
    assert_eq!(*queryable, INFO);
    assert_eq!(h.node.info_json().as_bytes(), json.as_slice());
}

#[test]
fn the_run_ends_at_its_planned_ticks_with_a_final_status_and_summary() {
    let mut s = settings("fig7", Pacing::Lockstep, 3);
    s.status_hz = 10.0;
    s.limit = StopReason::Duration;
    let mut h = Harness::new(s);
    let j1 = h.joints()[0];
    h.agents(0, true);
    for tick in 0..3 {
        h.command(MS * (2 * tick + 1), j1, tick, 0.0, 0);
        h.wake_until(MS * (2 * tick + 2));
    }
    assert!(h.node.finished());
    assert_eq!(h.node.stop_reason(), StopReason::Duration);
    h.take();
    h.node.finish(10 * MS, &mut h.out);
    let last = h.take_statuses();
    assert_eq!(last.len(), 1);
    assert_eq!(last[0].state, RunState::Finished);
    assert_eq!(last[0].tick, 3);
    let summary = h.node.summary(10 * MS, Some(3));
    assert_eq!(
        (summary.ticks, summary.stop, summary.trace_rows),
        (3, StopReason::Duration, Some(3))
    );
    assert!((summary.wall_s - 0.01).abs() < 1e-12);

    // Stopped by the driver before the end: a signal.
    let mut h = Harness::new(settings("fig7", Pacing::Lockstep, 3));
    h.agents(0, true);
    h.node.finish(MS, &mut h.out);
    assert_eq!(h.node.summary(MS, None).stop, StopReason::Signal);
}

#[test]
fn bad_commands_are_counted_not_applied() {
    let mut h = Harness::new(settings("fig7", Pacing::Lockstep, 10));
    let j1 = h.joints()[0];
    h.agents(0, true);
    let key = h.keys.command(j1);
    let wrong_key = h.keys.command("J2".parse().unwrap());
    let good = Harness::command_bytes(j1, 0, 1.0, 0);
    let supervisor = h.keys.supervisor_command();
    for (key, payload) in [
        (key.as_str(), &[1u8, 2, 3][..]),
        (key.as_str(), &[1u8, 2, 3][..]),
        (wrong_key.as_str(), &good[..]),
        // The supervisor's e-stop matches `*/command`: skipped, not counted.
        (supervisor.as_str(), &[1u8][..]),
    ] {
        h.node.handle(
            MS,
            Input::Message {
                subscription: COMMANDS,
                key,
                payload,
            },
            &mut h.out,
        );
    }
    let status = h.node.status(MS);
    assert_eq!(
        (status.input.undecodable, status.input.key_mismatch),
        (2, 1)
    );
    assert_eq!(h.node.ticks_stepped(), 0);
    let said = h
        .node
        .drain_notices()
        .filter(|n| matches!(n, Notice::UndecodableCommand(_)))
        .count();
    assert_eq!(said, 1, "said once, counted always");
}

/// The drive's watchdog in lockstep: an agent whose token goes stops being waited for,
/// and its joint holds its last torque for the watchdog's ticks, then zero, said once.
#[test]
fn lockstep_a_dead_agents_joint_is_zeroed_by_the_drive_watchdog() {
    let mut s = settings("arm-hold", Pacing::Lockstep, 40);
    s.trace = true;
    s.drive_watchdog_ticks = 10;
    let mut h = Harness::new(s);
    let joints = h.joints();
    let victim = joints[3];
    h.agents(0, true);
    let mut now = MS;
    let mut held = Vec::new();
    for tick in 0..40u64 {
        for &joint in &joints {
            if joint != victim || tick < 5 {
                h.command(now, joint, tick, 3.0, 0);
            }
        }
        if tick == 5 {
            let gone = h.keys.alive_agent(victim);
            h.token(now, &gone, false);
        }
        now += MS;
        h.wake_until(now);
        for row in h.node.take_trace_rows().unwrap() {
            if row.joint == victim {
                held.push((row.tick, row.tau_m_cmd_nm));
            }
        }
    }
    // Its last answer is tick 4's: held over ticks 4..=13, zero from tick 14.
    for &(tick, tau_m_cmd_nm) in &held {
        let expected = if tick <= 13 { 3.0 } else { 0.0 };
        assert_eq!(tau_m_cmd_nm, expected, "tick {tick}: {held:?}");
    }
    assert_eq!(held.len(), 40);
    let notices: Vec<Notice> = h.node.drain_notices().collect();
    let trips: Vec<&Notice> = notices
        .iter()
        .filter(|n| matches!(n, Notice::WatchdogTripped { .. }))
        .collect();
    assert_eq!(
        trips,
        [&Notice::WatchdogTripped {
            joint: victim,
            tick: 14,
            quiet_ticks: 10,
            unsaid_trips: 0,
        }]
    );
    assert!(trips[0].is_warning());
    let status = h.node.status(now);
    let report = status.joints.iter().find(|j| j.joint == "J4").unwrap();
    assert!(report.watchdog_tripped);
    assert_eq!(report.counters.watchdog_trips, 1);
    assert!(status.joints[..3].iter().all(|j| !j.watchdog_tripped));
    let info: PlantInfo = serde_json::from_str(h.node.info_json()).unwrap();
    assert_eq!(info.drive_watchdog_ticks, 10);
}

/// The drive's watchdog in real time: a stalled agent (its token still there) leaves its
/// joint at zero torque from the watchdog's tick; its next command re-arms the drive.
#[test]
fn real_time_a_stalled_agents_joint_is_zeroed_and_rearmed_by_its_next_command() {
    let mut s = settings("fig7", Pacing::RealTime, 30);
    s.trace = true;
    s.drive_watchdog_ticks = 4;
    let mut h = Harness::new(s);
    let j1 = h.joints()[0];
    let start = 3 * MS;
    h.agents(start, true);
    let mut held = Vec::new();
    for tick in 0..30u64 {
        // Answers ticks 0..=2, stalls, answers again from tick 20 on.
        if !(3..20).contains(&tick) {
            h.command(start + tick * MS + 200_000, j1, tick, -2.0, start);
        }
        h.wake_until(start + (tick + 1) * MS);
        for row in h.node.take_trace_rows().unwrap() {
            held.push((row.tick, row.tau_m_cmd_nm));
        }
    }
    for &(tick, tau_m_cmd_nm) in &held {
        let expected = if (6..20).contains(&tick) { 0.0 } else { -2.0 };
        assert_eq!(tau_m_cmd_nm, expected, "tick {tick}: {held:?}");
    }
    let notices: Vec<Notice> = h.node.drain_notices().collect();
    assert!(notices.contains(&Notice::WatchdogTripped {
        joint: j1,
        tick: 6,
        quiet_ticks: 4,
        unsaid_trips: 0,
    }));
    assert!(notices.contains(&Notice::WatchdogRearmed {
        joint: j1,
        tick: 20,
        quiet_ticks: 17
    }));
    assert!(!h.node.status(start + 30 * MS).joints[0].watchdog_tripped);
}

/// A drive tripping again and again (an agent starved in bursts) is said on the console
/// at most once a second of plant time, with the trips in between counted in the line
/// and every trip in the status.
#[test]
fn real_time_repeated_watchdog_trips_are_said_once_a_second_and_all_counted() {
    let ticks = 1100u64;
    let mut s = settings("fig7", Pacing::RealTime, ticks);
    s.drive_watchdog_ticks = 4;
    let mut h = Harness::new(s);
    let j1 = h.joints()[0];
    let start = 3 * MS;
    h.agents(start, true);
    let mut notices = Vec::new();
    for tick in 0..ticks {
        // Answers 4 ticks of every 10, then is quiet for 6: a trip every 10 ticks.
        if tick % 10 < 4 {
            h.command(start + tick * MS + 200_000, j1, tick, -2.0, start);
        }
        h.wake_until(start + (tick + 1) * MS);
        notices.extend(h.node.drain_notices());
    }
    let trips = h.node.status(start + ticks * MS).joints[0]
        .counters
        .watchdog_trips;
    assert!(trips >= 100, "{trips} trips");
    let said: Vec<(u64, u64)> = notices
        .iter()
        .filter_map(|n| match n {
            Notice::WatchdogTripped {
                tick, unsaid_trips, ..
            } => Some((*tick, *unsaid_trips)),
            _ => None,
        })
        .collect();
    assert_eq!(said.len(), 2, "{said:?}");
    assert_eq!(said[0].1, 0);
    assert!(said[1].0 - said[0].0 >= 1000, "{said:?}");
    // Every trip is either said or counted in the next line said (the last ones after
    // it are in the status only).
    let after_last = (ticks - said[1].0) / 10;
    assert!(
        (trips - 2 - said[1].1).abs_diff(after_last) <= 1,
        "{trips} trips, said {said:?}"
    );
    let rearms = notices
        .iter()
        .filter(|n| matches!(n, Notice::WatchdogRearmed { .. }))
        .count();
    assert_eq!(
        rearms, 2,
        "a re-arm is said only after a trip that was said"
    );
}
