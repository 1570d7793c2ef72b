//! In-memory runs of [`super::AgentNode`]: inputs in, a simulated clock, what it sends
//! read back from a [`Recorded`] outbox.

#![allow(clippy::unwrap_used)]

use protocol::node::{Input, Node, QueryId, Recorded, key_matches};
use protocol::status::agent::{AgentInfo, AgentStatus, TuneReply};
use protocol::{
    Command, Faults, InteractionSample, JointId, JointState, Keys, MotorCommand, Pacing,
    SensorSample, Setpoint, Shaping, SupervisorCommand, SystemConfig, TuneRequest, WireMessage,
};

use super::*;
use crate::agent::{AgentCore, AgentParams};

const MS: u64 = 1_000_000;

fn j1() -> JointId {
    "J1".parse().unwrap()
}

fn config() -> NodeConfig {
    NodeConfig {
        keys: Keys::new("rehabexos").unwrap(),
        state_every: 4,
        status_interval_ns: 100 * MS,
        duration_ns: None,
        max_samples: None,
        shed_late_samples: false,
        recorder: None,
    }
}

fn node_with(
    edit_params: impl FnOnce(&mut AgentParams),
    edit_config: impl FnOnce(&mut NodeConfig),
) -> AgentNode {
    let cfg = SystemConfig::embedded().unwrap();
    let mut params = AgentParams::new(j1());
    edit_params(&mut params);
    let mut config = config();
    edit_config(&mut config);
    AgentNode::new(
        AgentCore::new(cfg.joint_actuator("J1").unwrap(), params).unwrap(),
        config,
    )
}

fn node() -> AgentNode {
    node_with(|_| {}, |_| {})
}

fn lockstep(p: &mut AgentParams) {
    p.timing = Pacing::Lockstep;
}

fn sample(tick: u64) -> SensorSample {
    SensorSample {
        joint: j1(),
        seq: tick + 1,
        timestamp_ns: tick * MS,
        tick,
        tau_s_nm: 0.0,
        theta_m_rad: 0.0,
        theta_m_dot_rad_per_s: 0.0,
        theta_l_rad: 0.1,
    }
}

fn setpoint(seq: u64, tau_l_d_nm: f64) -> Setpoint {
    Setpoint {
        joint: j1(),
        seq,
        timestamp_ns: seq * MS,
        tau_l_d_nm,
        tau_g_nm: 0.0,
        tau_s_d_dot_nm_per_s: None,
        link_inertia_kg_m2: None,
    }
}

fn bytes<T: WireMessage>(message: &T) -> Vec<u8> {
    protocol::encode(message).unwrap()
}

/// Delivers `payload` on `subscription` as a driver would, with its declared key.
fn deliver(
    node: &mut AgentNode,
    now_ns: u64,
    subscription: SubscriptionId,
    payload: &[u8],
    out: &mut Recorded,
) {
    let key = node.declarations().subscriptions[subscription.0].clone();
    node.handle(
        now_ns,
        Input::Message {
            subscription,
            key: &key,
            payload,
        },
        out,
    );
}

fn on(publication: PublicationId, out: &Recorded) -> Vec<Vec<u8>> {
    out.published
        .iter()
        .filter(|(p, _)| *p == publication)
        .map(|(_, b)| b.clone())
        .collect()
}

fn commands(out: &Recorded) -> Vec<MotorCommand> {
    on(COMMAND, out)
        .iter()
        .map(|b| protocol::decode(b).unwrap())
        .collect()
}

fn statuses(out: &Recorded) -> Vec<AgentStatus> {
    on(STATUS, out)
        .iter()
        .map(|b| serde_json::from_slice(b).unwrap())
        .collect()
}

/// A running joint: a setpoint, then `ticks` samples at 1 ms each.
fn run_ticks(node: &mut AgentNode, ticks: std::ops::Range<u64>, out: &mut Recorded) {
    for tick in ticks {
        deliver(node, tick * MS, SENSOR, &bytes(&sample(tick)), out);
    }
}

#[test]
fn declarations_name_the_agents_keys_with_their_traffic() {
    let d = node().declarations();
    let keys: Vec<(&str, Traffic, PayloadEncoding)> = d
        .publications
        .iter()
        .map(|p| (p.key.as_str(), p.traffic, p.encoding))
        .collect();
    assert_eq!(
        keys,
        [
            (
                "rehabexos/J1/command",
                Traffic::Control,
                PayloadEncoding::Wire
            ),
            (
                "rehabexos/J1/state",
                Traffic::Telemetry,
                PayloadEncoding::Wire
            ),
            (
                "rehabexos/J1/status",
                Traffic::Telemetry,
                PayloadEncoding::Json
            ),
        ]
    );
    assert_eq!(
        d.subscriptions,
        [
            "rehabexos/J1/sensor",
            "rehabexos/J1/setpoint",
            "rehabexos/supervisor/command"
        ]
    );
    assert_eq!(d.token.as_deref(), Some("rehabexos/alive/J1"));
    assert_eq!(d.watched_tokens, ["rehabexos/alive/plant"]);
    assert_eq!(d.queryables, ["rehabexos/J1/info", "rehabexos/J1/tune"]);
    assert!(key_matches(
        &d.subscriptions[SENSOR.0],
        "rehabexos/J1/sensor"
    ));

    // The handle sensor and the black box only when the joint has them, last, so the
    // other indices stay.
    let full = node_with(
        |p| p.shaping = Shaping::InteractionLoop { k_tau_l: 0.5 },
        |c| c.recorder = Some(Recorder::with_capacity(64, 1)),
    )
    .declarations();
    assert_eq!(
        full.subscriptions[INTERACTION.0],
        "rehabexos/J1/interaction"
    );
    assert_eq!(full.queryables[BLACKBOX.0], "rehabexos/J1/blackbox");
    assert_eq!(full.publications, d.publications);

    // Announced once the supervisor hears its state reports, in lockstep only (the
    // plant starts on the token, and the supervisor waits for each report), and only
    // when the setpoints come from the supervisor.
    assert!(d.announce_after.is_empty());
    assert_eq!(
        node_with(lockstep, |_| {}).declarations().announce_after,
        [STATE]
    );
    let local = node_with(
        |p| {
            lockstep(p);
            p.setpoint =
                crate::agent::SetpointSource::Local(crate::setpoint::SetpointProfile::Constant {
                    value_nm: 1.0,
                });
        },
        |_| {},
    );
    assert!(local.declarations().announce_after.is_empty());
}

#[test]
fn a_sensor_sample_is_answered_by_a_command_that_echoes_it() {
    let mut node = node();
    let mut out = Recorded::default();
    deliver(&mut node, MS, SETPOINT, &bytes(&setpoint(1, 5.0)), &mut out);
    assert!(out.published.is_empty(), "a setpoint is not answered");
    deliver(&mut node, 2 * MS, SENSOR, &bytes(&sample(7)), &mut out);
    let sent = commands(&out);
    assert_eq!(sent.len(), 1);
    assert_eq!(out.published[0].0, COMMAND, "the command goes first");
    let command = sent[0];
    assert_eq!(command.joint, j1());
    assert_eq!(
        (
            command.sensor_seq,
            command.sensor_tick,
            command.sensor_timestamp_ns
        ),
        (8, 7, 7 * MS)
    );
    assert!(
        command.tau_m_nm != 0.0,
        "following tau_l^D = 5 Nm: {command:?}"
    );
    assert_eq!(node.core().counters().samples, 1);
    // The typed path says it was answered at once (the driver's answer time).
    assert!(node.on_sensor(3 * MS, Ok(sample(8)), &mut out));
    // A replayed sample is rejected, not answered.
    assert!(!node.on_sensor(4 * MS, Ok(sample(8)), &mut out));
    assert_eq!(commands(&out).len(), 2);
    assert_eq!(node.core().counters().sensor_replayed, 1);
}

#[test]
fn setpoints_are_taken_and_shown_in_the_status() {
    let mut node = node();
    let mut out = Recorded::default();
    run_ticks(&mut node, 0..2, &mut out);
    assert_eq!(node.status().status, "idle", "no setpoint yet");
    deliver(
        &mut node,
        2 * MS,
        SETPOINT,
        &bytes(&setpoint(1, 3.0)),
        &mut out,
    );
    // Another joint's setpoint and a replay are rejected and counted by the core.
    let other = Setpoint {
        joint: "J2".parse().unwrap(),
        ..setpoint(2, 9.0)
    };
    deliver(&mut node, 2 * MS, SETPOINT, &bytes(&other), &mut out);
    deliver(
        &mut node,
        2 * MS,
        SETPOINT,
        &bytes(&setpoint(1, 9.0)),
        &mut out,
    );
    run_ticks(&mut node, 2..3, &mut out);
    let status = node.status();
    assert_eq!(status.status, "running");
    assert_eq!(status.setpoint_seq, Some(1));
    assert_eq!(status.tau_l_d_nm, 3.0);
    assert_eq!(status.tau_s_d_nm, 3.0);
    assert_eq!(status.counters.setpoints, 1);
    assert_eq!(status.counters.setpoint_wrong_joint, 1);
    assert_eq!(status.counters.setpoint_replayed, 1);
}

#[test]
fn an_e_stop_is_answered_with_a_zero_command_at_once() {
    let mut node = node();
    let mut out = Recorded::default();
    deliver(&mut node, 0, SETPOINT, &bytes(&setpoint(1, 5.0)), &mut out);
    run_ticks(&mut node, 0..3, &mut out);
    assert!(commands(&out).last().unwrap().tau_m_nm != 0.0);
    let estop = SupervisorCommand {
        joint: None,
        seq: 1,
        timestamp_ns: 0,
        command: Command::EStop,
    };
    deliver(
        &mut node,
        3 * MS,
        SUPERVISOR_COMMAND,
        &bytes(&estop),
        &mut out,
    );
    let sent = commands(&out);
    assert_eq!(sent.len(), 4);
    assert_eq!(sent[3].tau_m_nm, 0.0);
    assert!(node.status().faults_latched.contains(Faults::E_STOP));
}

#[test]
fn real_time_state_reports_go_every_fourth_stepped_sample_after_its_command() {
    let mut node = node();
    let mut out = Recorded::default();
    run_ticks(&mut node, 5..13, &mut out);
    let order: Vec<PublicationId> = out.published.iter().map(|(p, _)| *p).collect();
    let mut expected = Vec::new();
    for n in 1..=8 {
        expected.push(COMMAND);
        if n % 4 == 0 {
            expected.push(STATE);
        }
    }
    assert_eq!(order, expected);
    let states: Vec<JointState> = on(STATE, &out)
        .iter()
        .map(|b| protocol::decode(b).unwrap())
        .collect();
    assert_eq!(
        states
            .iter()
            .map(|s| (s.seq, s.sensor_tick))
            .collect::<Vec<_>>(),
        [(1, 8), (2, 12)]
    );
}

#[test]
fn lockstep_state_reports_go_on_plant_ticks_that_are_multiples_of_state_every() {
    let mut node = node_with(lockstep, |_| {});
    let mut out = Recorded::default();
    run_ticks(&mut node, 5..17, &mut out);
    let ticks: Vec<u64> = on(STATE, &out)
        .iter()
        .map(|b| protocol::decode::<JointState>(b).unwrap().sensor_tick)
        .collect();
    assert_eq!(ticks, [8, 12, 16]);
}

#[test]
fn a_stale_sensor_in_real_time_latches_and_is_reported_at_once() {
    let mut node = node();
    let mut out = Recorded::default();
    deliver(&mut node, 0, SETPOINT, &bytes(&setpoint(1, 5.0)), &mut out);
    run_ticks(&mut node, 0..2, &mut out);
    // Setpoints keep coming, samples stop: after 5 periods the sensor is stale.
    let before = out.published.len();
    node.handle(3 * MS, Input::Wake, &mut out);
    assert_eq!(out.published.len(), before, "3 ms is not stale yet");
    node.handle(7 * MS, Input::Wake, &mut out);
    let after: Vec<PublicationId> = out.published[before..].iter().map(|(p, _)| *p).collect();
    // The zero command, then the state naming the cause (no sample to carry it).
    assert_eq!(after, [COMMAND, STATE]);
    assert_eq!(commands(&out).last().unwrap().tau_m_nm, 0.0);
    let state: JointState = protocol::decode(&on(STATE, &out)[0]).unwrap();
    assert!(state.faults_latched.contains(Faults::STALE_SENSOR));
    assert_eq!(node.status().status, "torque-off");
}

#[test]
fn a_stale_sensor_in_lockstep_is_not_reported_between_ticks() {
    let mut node = node_with(lockstep, |_| {});
    let mut out = Recorded::default();
    deliver(&mut node, 0, SETPOINT, &bytes(&setpoint(1, 5.0)), &mut out);
    run_ticks(&mut node, 1..3, &mut out);
    let before = on(STATE, &out).len();
    // Past the lockstep wall-clock timeout (2 s).
    node.handle(2_100 * MS, Input::Wake, &mut out);
    assert!(node.status().faults_latched.contains(Faults::STALE_SENSOR));
    assert_eq!(on(STATE, &out).len(), before);
}

#[test]
fn the_status_goes_at_its_period_and_refreshes_the_info() {
    let mut node = node();
    let mut out = Recorded::default();
    node.handle(0, Input::Wake, &mut out);
    assert_eq!(out.answers.len(), 1, "the info at start");
    assert_eq!(out.answers[0].0, INFO);
    node.handle(0, Input::Wake, &mut out);
    assert_eq!(out.answers.len(), 1, "not set again unless refreshed");
    for ms in 0..=1000 {
        if ms == 50 {
            deliver(&mut node, ms * MS, SENSOR, &bytes(&sample(0)), &mut out);
        }
        node.handle(ms * MS, Input::Wake, &mut out);
        assert!(node.next_wake_ns().unwrap() <= ms * MS + MS);
    }
    let published = statuses(&out);
    // At 100, 200, ..., 1000 ms.
    assert_eq!(published.len(), 10);
    assert_eq!(published[0].joint, j1());
    assert_eq!(published[0].sensor_seq, 1);
    assert_eq!(published[9].sensor_seq, 1);
    // With each status, the standing answer is the fresh info.
    assert_eq!(out.answers.len(), 1 + published.len());
    let (queryable, text) = out.answers.last().unwrap();
    assert_eq!(*queryable, INFO);
    let info: AgentInfo = serde_json::from_slice(text).unwrap();
    assert_eq!(info.status, node.status());
    // The info queryable answers with it.
    node.handle(
        1000 * MS,
        Input::Query {
            queryable: INFO,
            id: QueryId(7),
            payload: &[],
        },
        &mut out,
    );
    assert_eq!(
        out.replies,
        [(QueryId(7), node.info_text().as_bytes().to_vec())]
    );
}

#[test]
fn garbage_on_each_key_is_counted_and_shown_in_the_status() {
    let mut node = node_with(
        |p| p.shaping = Shaping::InteractionLoop { k_tau_l: 0.5 },
        |_| {},
    );
    let mut out = Recorded::default();
    let garbage = [1u8, 99, 3, 4];
    deliver(&mut node, 0, SENSOR, &garbage, &mut out);
    for _ in 0..2 {
        deliver(&mut node, 0, SETPOINT, &garbage, &mut out);
    }
    for _ in 0..3 {
        deliver(&mut node, 0, SUPERVISOR_COMMAND, &[], &mut out);
    }
    for _ in 0..4 {
        deliver(&mut node, 0, INTERACTION, &garbage[..1], &mut out);
    }
    // A good handle sample is taken, not counted.
    let interaction = InteractionSample {
        joint: j1(),
        seq: 1,
        timestamp_ns: 0,
        tick: 0,
        tau_l_nm: 1.0,
    };
    deliver(&mut node, 0, INTERACTION, &bytes(&interaction), &mut out);
    assert!(out.published.is_empty());
    node.handle(100 * MS, Input::Wake, &mut out);
    let status = statuses(&out).pop().unwrap();
    let errors = status.decode_errors;
    assert_eq!(
        (
            errors.sensor,
            errors.setpoint,
            errors.command,
            errors.interaction
        ),
        (1, 2, 3, 4)
    );
    assert_eq!(status.counters.interactions, 1);
    assert_eq!(node.counters().decode_errors, errors);
    let text = String::from_utf8(on(STATUS, &out).pop().unwrap()).unwrap();
    assert!(
        text.contains(r#""decode_errors":{"command":3,"interaction":4,"sensor":1,"setpoint":2}"#),
        "{text}"
    );
}

#[test]
fn a_non_finite_sample_switches_the_torque_off() {
    let mut node = node();
    let mut out = Recorded::default();
    deliver(&mut node, 0, SETPOINT, &bytes(&setpoint(1, 5.0)), &mut out);
    run_ticks(&mut node, 0..3, &mut out);
    // The encoder refuses a NaN, so patch one into a good sample's bytes.
    let marked = SensorSample {
        tau_s_nm: 1.2345,
        ..sample(3)
    };
    let mut payload = bytes(&marked);
    let at = payload
        .windows(8)
        .position(|w| w == 1.2345f64.to_le_bytes())
        .unwrap();
    payload[at..at + 8].copy_from_slice(&f64::NAN.to_le_bytes());
    deliver(&mut node, 3 * MS, SENSOR, &payload, &mut out);
    assert_eq!(commands(&out).last().unwrap().tau_m_nm, 0.0);
    let status = node.status();
    assert!(status.faults_latched.contains(Faults::SENSOR_NOT_FINITE));
    assert_eq!(status.decode_errors.sensor, 1);
    assert_eq!(status.counters.sensor_rejected_not_finite, 1);
}

#[test]
fn on_the_receive_thread_a_late_sample_waits_for_the_visit_and_a_newer_one_replaces_it() {
    let mut node = node_with(|_| {}, |c| c.shed_late_samples = true);
    let mut out = Recorded::default();
    let transit = 100_000;
    for tick in 0..50 {
        assert!(node.on_sensor_payload(tick * MS + transit, &bytes(&sample(tick)), &mut out));
    }
    // A 5 ms stall: ticks 50..=54 arrive together, each more than a period late...
    let released = 55 * MS;
    for tick in 50..54 {
        assert!(!node.on_sensor_payload(released, &bytes(&sample(tick)), &mut out));
    }
    assert!(node.holds_late_sample());
    assert_eq!(commands(&out).len(), 50, "held, not stepped");
    assert_eq!(node.counters().sensor_skipped_late, 3);
    // ...and the visit steps the newest, not answering on arrival.
    node.handle(released, Input::Wake, &mut out);
    assert!(!node.holds_late_sample());
    assert_eq!(node.counters().sensor_stepped_late, 1);
    let sent = commands(&out);
    assert_eq!(sent.len(), 51);
    assert_eq!(sent[50].sensor_tick, 53);
    // On time again: stepped at once.
    assert!(node.on_sensor_payload(55 * MS + transit, &bytes(&sample(55)), &mut out));
}

#[test]
fn the_control_thread_path_steps_every_delivered_sample() {
    // Without shedding (the control thread skips to the newest queued sample itself),
    // a late sample is stepped on arrival.
    let mut node = node();
    let mut out = Recorded::default();
    for tick in 0..50 {
        node.on_sensor(tick * MS, Ok(sample(tick)), &mut out);
    }
    assert!(node.on_sensor(60 * MS, Ok(sample(50)), &mut out));
    assert!(!node.holds_late_sample());
}

#[test]
fn in_lockstep_a_sample_waiting_for_the_answer_is_held_and_stepped_with_it() {
    let mut node = node_with(lockstep, |_| {});
    let mut out = Recorded::default();
    deliver(&mut node, 0, SETPOINT, &bytes(&setpoint(1, 1.0)), &mut out);
    run_ticks(&mut node, 0..1, &mut out);
    assert_eq!(commands(&out).len(), 1);
    // Sample 1 comes before the supervisor's answer to tick 0's report: held.
    run_ticks(&mut node, 1..2, &mut out);
    assert!(node.holds_sample_for_answer());
    assert_eq!(commands(&out).len(), 1, "no step before the answer");
    assert!(node.next_wake_ns().unwrap() <= MS + SETPOINT_ANSWER_WAIT_NS);
    // The answer steps it at once, with the new setpoint in force.
    deliver(
        &mut node,
        2 * MS,
        SETPOINT,
        &bytes(&setpoint(2, 3.0)),
        &mut out,
    );
    assert!(!node.holds_sample_for_answer());
    let stepped = commands(&out);
    assert_eq!(stepped.len(), 2);
    assert_eq!(stepped[1].sensor_seq, sample(1).seq);
    assert_eq!(node.core().setpoint_seq(), Some(2));

    // An answer that never comes: the sample is stepped when the wait runs out.
    run_ticks(&mut node, 2..5, &mut out);
    assert_eq!(commands(&out).len(), 5);
    run_ticks(&mut node, 5..6, &mut out);
    assert!(node.holds_sample_for_answer());
    let until = 5 * MS + SETPOINT_ANSWER_WAIT_NS;
    node.handle(until - 1, Input::Wake, &mut out);
    assert_eq!(commands(&out).len(), 5, "still waiting");
    node.handle(until, Input::Wake, &mut out);
    assert!(!node.holds_sample_for_answer());
    assert_eq!(commands(&out).len(), 6);
    assert_eq!(commands(&out)[5].sensor_seq, sample(5).seq);
}

#[test]
fn in_lockstep_the_sample_after_a_report_awaits_the_supervisors_answer() {
    let mut node = node_with(lockstep, |_| {});
    let mut out = Recorded::default();
    deliver(&mut node, 0, SETPOINT, &bytes(&setpoint(1, 1.0)), &mut out);
    // Tick 0 reports the state: the next sample waits for the setpoint answering it.
    run_ticks(&mut node, 0..1, &mut out);
    assert_eq!(on(STATE, &out).len(), 1);
    assert!(node.awaits_setpoint_answer(&sample(1)));
    // Not for a sample the core would not take.
    assert!(!node.awaits_setpoint_answer(&sample(0)));
    deliver(&mut node, MS, SETPOINT, &bytes(&setpoint(2, 1.0)), &mut out);
    assert!(!node.awaits_setpoint_answer(&sample(1)));
    // Samples between reports never wait.
    run_ticks(&mut node, 1..4, &mut out);
    assert!(!node.awaits_setpoint_answer(&sample(4)));
    // Tick 4 reports; its answer never comes: the wait is given up once...
    run_ticks(&mut node, 4..5, &mut out);
    assert!(node.awaits_setpoint_answer(&sample(5)));
    run_ticks(&mut node, 5..9, &mut out);
    // ...and the next report is not waited for.
    assert!(!node.awaits_setpoint_answer(&sample(9)));

    // Real time never waits.
    let mut rt = node_with(|_| {}, |_| {});
    run_ticks(&mut rt, 0..4, &mut out);
    assert!(!rt.awaits_setpoint_answer(&sample(4)));
}

#[test]
fn max_samples_ends_the_run_and_later_samples_are_ignored() {
    let mut node = node_with(|_| {}, |c| c.max_samples = Some(3));
    let mut out = Recorded::default();
    run_ticks(&mut node, 0..5, &mut out);
    assert!(node.finished());
    assert_eq!(node.end(), Some(End::MaxSamples));
    assert_eq!(commands(&out).len(), 3);
    assert_eq!(node.next_wake_ns(), None);
}

#[test]
fn the_run_ends_at_its_duration() {
    let mut node = node_with(|_| {}, |c| c.duration_ns = Some(250 * MS));
    let mut out = Recorded::default();
    assert_eq!(node.check_end(249 * MS), None);
    assert!(node.next_wake_ns().unwrap() <= 250 * MS);
    node.handle(250 * MS, Input::Wake, &mut out);
    assert!(node.finished());
    assert_eq!(node.end(), Some(End::Duration));
    // At exit the last status still goes, with zero torque left behind.
    node.on_exit(251 * MS, &mut out);
    node.publish_status(&mut out);
    assert_eq!(statuses(&out).len(), 1, "no status from the ending wake");
}

#[test]
fn at_exit_a_running_joint_is_left_with_zero_torque() {
    let mut node = node();
    let mut out = Recorded::default();
    deliver(&mut node, 0, SETPOINT, &bytes(&setpoint(1, 5.0)), &mut out);
    run_ticks(&mut node, 0..3, &mut out);
    node.on_exit(3 * MS, &mut out);
    assert_eq!(commands(&out).last().unwrap().tau_m_nm, 0.0);
}

#[test]
fn a_retune_designed_off_the_step_is_installed_and_answered() {
    let mut node = node();
    let mut out = Recorded::default();
    run_ticks(&mut node, 0..3, &mut out);
    out.answers.clear();
    let mut desk = TuneDesk::new(node.core());
    let request = TuneRequest {
        seq: 1,
        timestamp_ns: 0,
        joint: j1(),
        q1: Some(2000.0),
        q2: None,
        v_over_w: None,
    };
    // The desk refuses what it cannot use, with the gains in force.
    let other = TuneRequest {
        joint: "J2".parse().unwrap(),
        ..request
    };
    assert!(desk.design(Some(&bytes(&other))).is_err());
    assert!(desk.design(None).is_err());
    let refused = desk.refused("nothing".into());
    assert!(!refused.accepted);
    assert_eq!(&refused.gains_in_force, node.core().gains_in_force());

    let candidate = desk.design(Some(&bytes(&request))).unwrap();
    let inputs = candidate.inputs;
    let info = node.install(3 * MS, candidate);
    assert_eq!(info.tuning.q1, 2000.0);
    assert_eq!(info.tuning.retuned_count, 1);
    assert_eq!(info.tuning.retuned_after_tick, Some(2));
    // The info's standing answer shows the new gains from the next input on.
    assert!(out.answers.is_empty());
    node.handle(3 * MS, Input::Wake, &mut out);
    let (_, text) = out.answers.last().unwrap();
    let shown: AgentInfo = serde_json::from_slice(text).unwrap();
    assert_eq!(shown.tuning, info.tuning);
    let reply = desk.installed(inputs, &info, 850.0);
    assert!(reply.accepted);
    assert_eq!(reply.tuning.q1, 2000.0);
    assert_eq!(reply.design_us, Some(850.0));
    assert_eq!(
        reply.closed_loop_spectral_radius,
        Some(node.core().closed_loop_spectral_radius())
    );
    // The next retune starts from the one installed.
    let q2 = TuneRequest {
        q1: None,
        q2: Some(0.2),
        ..request
    };
    let next = desk.design(Some(&bytes(&q2))).unwrap();
    assert_eq!(
        (next.inputs.tuning.q1, next.inputs.tuning.q2),
        (2000.0, 0.2)
    );
    // The loop goes on, on the new gains.
    run_ticks(&mut node, 3..5, &mut out);
    assert_eq!(node.core().counters().samples, 5);
}

#[test]
fn a_tune_query_handed_to_the_node_is_refused_not_designed_on_the_step() {
    let mut node = node();
    let mut out = Recorded::default();
    let request = TuneRequest {
        seq: 1,
        timestamp_ns: 0,
        joint: j1(),
        q1: Some(2000.0),
        q2: None,
        v_over_w: None,
    };
    node.handle(
        0,
        Input::Query {
            queryable: TUNE,
            id: QueryId(1),
            payload: &bytes(&request),
        },
        &mut out,
    );
    let reply: TuneReply = serde_json::from_slice(&out.replies[0].1).unwrap();
    assert!(!reply.accepted);
    assert!(reply.reason.unwrap().contains("off the control step"));
    assert_eq!(node.core().retuned_count(), 0);
}

#[test]
fn the_black_box_records_every_event_and_takes_a_requested_dump() {
    let mut node = node_with(
        |_| {},
        |c| c.recorder = Some(Recorder::with_capacity(256, 1)),
    );
    let mut out = Recorded::default();
    deliver(&mut node, 0, SETPOINT, &bytes(&setpoint(1, 5.0)), &mut out);
    run_ticks(&mut node, 0..10, &mut out);
    assert_eq!(node.recorder().unwrap().counters().records, 11);
    node.handle(
        10 * MS,
        Input::Query {
            queryable: BLACKBOX,
            id: QueryId(3),
            payload: &[],
        },
        &mut out,
    );
    assert!(out.replies.is_empty(), "the driver's writer answers");
    let recorder = node.recorder_mut().unwrap();
    assert!(recorder.busy());
    let dump = recorder.poll().unwrap();
    assert_eq!(dump.records().count(), 11);
}

#[test]
fn the_plants_token_is_tracked() {
    let mut node = node();
    let mut out = Recorded::default();
    assert_eq!(node.plant_alive(), None);
    node.handle(
        0,
        Input::Token {
            key: "rehabexos/alive/plant",
            alive: true,
        },
        &mut out,
    );
    assert_eq!(node.plant_alive(), Some(true));
    node.handle(
        0,
        Input::Token {
            key: "rehabexos/alive/supervisor",
            alive: false,
        },
        &mut out,
    );
    assert_eq!(node.plant_alive(), Some(true));
}

/// The same inputs give the same bytes out: what the lockstep runs rely on.
#[test]
fn a_lockstep_run_is_repeatable_bit_for_bit() {
    let run = || {
        let mut node = node_with(lockstep, |c| {
            c.recorder = Some(Recorder::with_capacity(4096, 1));
        });
        let mut out = Recorded::default();
        for tick in 0..400u64 {
            if tick % 4 == 1 {
                let sp = setpoint(tick / 4 + 1, (tick as f64 * 0.01).sin() * 5.0);
                deliver(&mut node, tick * MS, SETPOINT, &bytes(&sp), &mut out);
            }
            let s = SensorSample {
                tau_s_nm: (tick as f64 * 0.02).cos(),
                ..sample(tick)
            };
            deliver(&mut node, tick * MS, SENSOR, &bytes(&s), &mut out);
            node.handle(tick * MS, Input::Wake, &mut out);
        }
        out
    };
    let (a, b) = (run(), run());
    assert_eq!(a, b);
    assert_eq!(commands(&a).len(), 400);
}
