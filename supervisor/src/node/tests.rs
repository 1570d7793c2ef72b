//! In-memory runs of the [`SupervisorNode`]: inputs with a simulated clock, what it
//! publishes and answers recorded ([`Recorded`]), as the Zenoh driver would send them.

use protocol::node::{Input, Node, PayloadEncoding, PublicationId, QueryId, Recorded, Traffic};
use protocol::status::supervisor::{OperatorReply, SupervisorMode, SupervisorStatus};
use protocol::{
    Command, ContactPoint, ExerciseSpec, Faults, JointId, JointState, Keys, LoopTiming,
    OperatorAction, OperatorRequest, Pacing, Setpoint, SupervisorCommand, SupervisorTick,
    SystemConfig,
};

use super::*;
use crate::machine::Settings;
use crate::model::ExoModel;

const PERIOD_NS: u64 = 4_000_000;
const STATUS_INTERVAL_NS: u64 = 100_000_000;
const Q: [f64; 4] = [0.3, 0.4, 0.2, 0.9];

fn joint(i: usize) -> JointId {
    JointId::from_index(i).unwrap()
}

/// The four-joint node of the embedded configuration.
fn node(pacing: Pacing, until_tick: Option<u64>) -> SupervisorNode {
    let config = SystemConfig::embedded().unwrap();
    let joints: Vec<JointId> = (0..4).map(joint).collect();
    let sup = config.supervisor.clone().unwrap();
    let model = ExoModel::load(None, &joints, &sup.passive_joint_angles_rad).unwrap();
    let envelopes = joints
        .iter()
        .map(|j| config.joints[&j.to_string()].envelope.unwrap())
        .collect();
    let core = SupervisorCore::new(
        model,
        Settings {
            config: sup,
            envelopes,
            pacing,
            plant_period_s: 1e-3,
            lockstep_timeout_ns: 2_000_000_000,
            initial_exercise: ExerciseSpec::Transparent,
            force_point: ContactPoint::Handle,
        },
    )
    .unwrap();
    SupervisorNode::new(
        core,
        NodeSettings {
            keys: Keys::default(),
            start_ns: 0,
            status_interval_ns: STATUS_INTERVAL_NS,
            until_tick,
        },
    )
}

fn gravity(node: &SupervisorNode) -> Vec<f64> {
    node.core().model().gravity_torques_nm(&Q).unwrap()
}

fn state_bytes(i: usize, tick: u64, tau_s: f64, latched: Faults) -> Vec<u8> {
    protocol::encode(&JointState {
        joint: joint(i),
        seq: tick + 1,
        timestamp_ns: 0,
        sensor_seq: tick,
        sensor_tick: tick,
        setpoint_seq: None,
        theta_l_rad: Q[i],
        tau_s_nm: tau_s,
        tau_s_hat_nm: tau_s,
        tau_s_dot_hat_nm_per_s: 0.0,
        tau_lg_hat_nm: tau_s,
        tau_l_d_nm: 0.0,
        tau_g_nm: 0.0,
        tau_m_nm: tau_s,
        faults_active: Faults::NONE,
        faults_latched: latched,
        timing: LoopTiming::default(),
    })
    .unwrap()
}

fn send_state(n: &mut SupervisorNode, now: u64, i: usize, tick: u64, out: &mut Recorded) {
    let tau_s = gravity(n)[i];
    let bytes = state_bytes(i, tick, tau_s, Faults::NONE);
    let key = Keys::default().state(joint(i));
    n.handle(
        now,
        Input::Message {
            subscription: STATES,
            key: &key,
            payload: &bytes,
        },
        out,
    );
}

fn send_token(n: &mut SupervisorNode, now: u64, process: &str, alive: bool, out: &mut Recorded) {
    let key = Keys::default().alive(process).unwrap();
    n.handle(now, Input::Token { key: &key, alive }, out);
}

fn operator(n: &mut SupervisorNode, now: u64, id: u64, action: OperatorAction, out: &mut Recorded) {
    let request = OperatorRequest {
        seq: id,
        timestamp_ns: 0,
        action,
    };
    let bytes = protocol::encode(&request).unwrap();
    n.handle(
        now,
        Input::Query {
            queryable: OPERATOR,
            id: QueryId(id),
            payload: &bytes,
        },
        out,
    );
}

/// Every process announced, every joint reported tick 0: running.
fn running(pacing: Pacing) -> (SupervisorNode, Recorded) {
    let mut n = node(pacing, None);
    let mut out = Recorded::default();
    for i in 0..4 {
        send_token(&mut n, 0, &joint(i).to_string(), true, &mut out);
    }
    send_token(&mut n, 0, "plant", true, &mut out);
    for i in 0..4 {
        send_state(&mut n, 0, i, 0, &mut out);
    }
    assert_eq!(n.core().mode(), SupervisorMode::Running);
    (n, out)
}

fn setpoints(n: &SupervisorNode, out: &Recorded) -> Vec<Setpoint> {
    out.published
        .iter()
        .filter(|(p, _)| p.0 < 4)
        .map(|(p, bytes)| {
            let sp: Setpoint = protocol::decode(bytes).unwrap();
            assert_eq!(
                n.setpoint_publication(sp.joint),
                Some(*p),
                "{sp:?} on {p:?}"
            );
            sp
        })
        .collect()
}

fn commands(n: &SupervisorNode, out: &Recorded) -> Vec<SupervisorCommand> {
    out.published
        .iter()
        .filter(|(p, _)| *p == n.command_publication())
        .map(|(_, bytes)| protocol::decode(bytes).unwrap())
        .collect()
}

fn statuses(n: &SupervisorNode, out: &Recorded) -> Vec<SupervisorStatus> {
    out.published
        .iter()
        .filter(|(p, _)| *p == n.status_publication())
        .map(|(_, bytes)| serde_json::from_slice(bytes).unwrap())
        .collect()
}

fn reply(out: &Recorded, id: u64) -> OperatorReply {
    let replies: Vec<&Vec<u8>> = out
        .replies
        .iter()
        .filter(|(q, _)| *q == QueryId(id))
        .map(|(_, bytes)| bytes)
        .collect();
    assert_eq!(replies.len(), 1, "one reply to query {id}");
    serde_json::from_slice(replies[0]).unwrap()
}

#[test]
fn declarations_are_the_supervisors_keys_and_traffic() {
    let n = node(Pacing::RealTime, None);
    let d = n.declarations();
    let keys: Vec<(&str, Traffic, PayloadEncoding)> = d
        .publications
        .iter()
        .map(|p| (p.key.as_str(), p.traffic, p.encoding))
        .collect();
    assert_eq!(
        keys,
        vec![
            (
                "rehabexos/J1/setpoint",
                Traffic::Control,
                PayloadEncoding::Wire
            ),
            (
                "rehabexos/J2/setpoint",
                Traffic::Control,
                PayloadEncoding::Wire
            ),
            (
                "rehabexos/J3/setpoint",
                Traffic::Control,
                PayloadEncoding::Wire
            ),
            (
                "rehabexos/J4/setpoint",
                Traffic::Control,
                PayloadEncoding::Wire
            ),
            (
                "rehabexos/supervisor/command",
                Traffic::SafetyCommand,
                PayloadEncoding::Wire
            ),
            (
                "rehabexos/supervisor/tick",
                Traffic::Control,
                PayloadEncoding::Wire
            ),
            (
                "rehabexos/supervisor/status",
                Traffic::Telemetry,
                PayloadEncoding::Json
            ),
        ]
    );
    assert_eq!(n.command_publication(), PublicationId(4));
    assert_eq!(n.tick_publication(), PublicationId(5));
    assert_eq!(n.status_publication(), PublicationId(6));
    assert_eq!(d.subscriptions, vec!["rehabexos/*/state"]);
    assert_eq!(d.watched_tokens, vec!["rehabexos/alive/*"]);
    assert_eq!(d.token.as_deref(), Some("rehabexos/alive/supervisor"));
    assert_eq!(
        d.queryables,
        vec!["rehabexos/supervisor/operator", "rehabexos/supervisor/info"]
    );
    // Announced at once in real time; in lockstep once every agent's setpoint and the
    // plant's tick have their subscriber (the plant starts on the token).
    assert!(d.announce_after.is_empty());
    let lockstep = node(Pacing::Lockstep, None).declarations();
    let after: Vec<&str> = lockstep
        .announce_after
        .iter()
        .map(|id| lockstep.publications[id.0].key.as_str())
        .collect();
    assert_eq!(
        after,
        [
            "rehabexos/J1/setpoint",
            "rehabexos/J2/setpoint",
            "rehabexos/J3/setpoint",
            "rehabexos/J4/setpoint",
            "rehabexos/supervisor/tick"
        ]
    );
}

/// Real time: joint states in, one setpoint per joint out on each period's wake (gravity
/// at the start of the ramp, since the sensors read gravity), none before the period.
#[test]
fn joint_states_in_setpoints_out_every_period() {
    let (mut n, mut out) = running(Pacing::RealTime);
    assert!(out.published.is_empty(), "nothing before the first wake");
    assert_eq!(n.next_wake_ns(), Some(0));
    n.handle(0, Input::Wake, &mut out);
    let g = gravity(&n);
    let first = setpoints(&n, &out);
    assert_eq!(first.len(), 4);
    for (i, sp) in first.iter().enumerate() {
        assert_eq!(sp.joint, joint(i));
        assert!((sp.tau_s_d_nm() - g[i]).abs() < 1e-9, "{sp:?}");
        assert!((sp.tau_g_nm - g[i]).abs() < 1e-12, "{sp:?}");
    }
    assert_eq!(n.next_wake_ns(), Some(PERIOD_NS));
    // An early wake (the loop passes often) checks deadlines but does not step.
    out = Recorded::default();
    n.handle(PERIOD_NS - 1, Input::Wake, &mut out);
    assert!(out.published.is_empty(), "{out:?}");
    for k in 1..=3u64 {
        out = Recorded::default();
        for i in 0..4 {
            send_state(&mut n, k * PERIOD_NS - 100, i, 4 * k, &mut out);
        }
        n.handle(k * PERIOD_NS, Input::Wake, &mut out);
        let sp = setpoints(&n, &out);
        assert_eq!(sp.len(), 4);
        for (a, b) in sp.iter().zip(&first) {
            assert_eq!(a.seq, b.seq + k, "one setpoint per joint per period");
            assert_eq!(a.timestamp_ns, k * PERIOD_NS);
        }
        assert_eq!(n.next_wake_ns(), Some((k + 1) * PERIOD_NS));
    }
    // After a stall the next step is a period from now, not a burst to catch up.
    out = Recorded::default();
    n.handle(100 * PERIOD_NS + 5, Input::Wake, &mut out);
    assert_eq!(setpoints(&n, &out).len(), 4);
    assert_eq!(n.next_wake_ns(), Some(101 * PERIOD_NS + 5));
    assert!(!n.finished());
}

/// An agent's token going stops every joint in the same input, before the next period.
#[test]
fn an_agent_token_going_sends_the_protective_stop_at_once() {
    let (mut n, mut out) = running(Pacing::RealTime);
    n.handle(0, Input::Wake, &mut out);
    n.take_events().for_each(drop);
    out = Recorded::default();
    send_token(&mut n, 1_000, "J3", false, &mut out);
    let sent = commands(&n, &out);
    assert_eq!(out.published.len(), 1, "only the command: {out:?}");
    assert_eq!(sent.len(), 1);
    assert_eq!(
        (sent[0].joint, sent[0].command),
        (None, Command::ProtectiveStop)
    );
    assert_eq!(sent[0].timestamp_ns, 1_000);
    assert_eq!(n.core().mode(), SupervisorMode::ProtectiveStop);
    let lines: Vec<String> = n.take_events().map(|e| e.to_string()).collect();
    assert_eq!(
        lines,
        vec![
            "liveliness token gone: rehabexos/alive/J3".to_owned(),
            "sending ProtectiveStop to every joint".to_owned(),
            "running -> protective-stop (joint agent J3 lost (liveliness token gone))".to_owned(),
        ]
    );
    // The stop's setpoints hold gravity only, and none goes to the lost agent.
    out = Recorded::default();
    n.handle(PERIOD_NS, Input::Wake, &mut out);
    let sp = setpoints(&n, &out);
    assert_eq!(
        sp.iter().map(|s| s.joint).collect::<Vec<_>>(),
        vec![joint(0), joint(1), joint(3)]
    );
    assert!(sp.iter().all(|s| s.tau_l_d_nm.abs() < 1e-9), "{sp:?}");
    // Another process's token is only logged.
    out = Recorded::default();
    send_token(&mut n, 2_000, "some-tool", false, &mut out);
    assert!(out.published.is_empty());
}

/// An operator e-stop: `EStop` to every joint, then the reply, in the same input.
#[test]
fn an_operator_estop_query_sends_the_estop_then_replies() {
    let (mut n, mut out) = running(Pacing::RealTime);
    n.handle(0, Input::Wake, &mut out);
    out = Recorded::default();
    operator(&mut n, 10, 7, OperatorAction::EStop, &mut out);
    let sent = commands(&n, &out);
    assert_eq!(sent.len(), 1);
    assert_eq!((sent[0].joint, sent[0].command), (None, Command::EStop));
    assert_eq!(n.core().mode(), SupervisorMode::EStop);
    assert_eq!(out.replies.len(), 1);
    // The exact text `supervisor estop` reads (keys sorted, as always).
    assert_eq!(
        String::from_utf8(out.replies[0].1.clone()).unwrap(),
        r#"{"ok":true,"result":{"done":"e-stop sent to every joint","mode":"e-stop"}}"#
    );
    let events: Vec<String> = n.take_events().map(|e| e.to_string()).collect();
    assert!(
        events.contains(&r#"operator EStop: "e-stop sent to every joint""#.to_owned()),
        "{events:?}"
    );
    // A request the supervisor refuses gets the reason and sends nothing.
    out = Recorded::default();
    operator(
        &mut n,
        11,
        8,
        OperatorAction::SetExercise(ExerciseSpec::Transparent),
        &mut out,
    );
    assert!(commands(&n, &out).is_empty());
    let refused = reply(&out, 8);
    assert!(!refused.ok);
    assert!(refused.error.unwrap().contains("e-stop"));
    // Empty and malformed requests are answered, not acted on.
    out = Recorded::default();
    for (id, payload) in [(9, &[][..]), (10, &[1, 2, 3][..])] {
        n.handle(
            12,
            Input::Query {
                queryable: OPERATOR,
                id: QueryId(id),
                payload,
            },
            &mut out,
        );
    }
    assert!(out.published.is_empty());
    assert_eq!(
        reply(&out, 9).error.as_deref(),
        Some("the query carries no OperatorRequest payload")
    );
    assert!(
        reply(&out, 10)
            .error
            .unwrap()
            .starts_with("malformed request: ")
    );
    assert_eq!(n.core().counters().operator_refused, 1);
}

/// After a stop, the operator's reset sends `Reset`; clean reports bring the arm back.
#[test]
fn a_reset_sends_reset_and_clean_reports_run_again() {
    let (mut n, mut out) = running(Pacing::RealTime);
    n.handle(0, Input::Wake, &mut out);
    operator(&mut n, 10, 1, OperatorAction::ProtectiveStop, &mut out);
    assert_eq!(n.core().mode(), SupervisorMode::ProtectiveStop);
    out = Recorded::default();
    operator(&mut n, 20, 2, OperatorAction::Reset, &mut out);
    let sent = commands(&n, &out);
    assert_eq!(sent.len(), 1);
    assert_eq!((sent[0].joint, sent[0].command), (None, Command::Reset));
    let answer = reply(&out, 2);
    assert!(answer.ok);
    assert_eq!(answer.result.unwrap().mode, SupervisorMode::Resetting);
    out = Recorded::default();
    for i in 0..4 {
        send_state(&mut n, 30, i, 8, &mut out);
    }
    assert_eq!(n.core().mode(), SupervisorMode::Running);
    assert!(commands(&n, &out).is_empty());
    n.handle(PERIOD_NS, Input::Wake, &mut out);
    assert_eq!(setpoints(&n, &out).len(), 4);
}

/// Lockstep: the state that completes a tick gets the setpoints, then the tick, in that
/// input; `until_tick` ends the run after its tick.
#[test]
fn lockstep_answers_each_complete_tick_with_setpoints_then_the_tick() {
    let mut n = node(Pacing::Lockstep, Some(4));
    let mut out = Recorded::default();
    for i in 0..4 {
        send_token(&mut n, 0, &joint(i).to_string(), true, &mut out);
    }
    send_token(&mut n, 0, "plant", true, &mut out);
    for i in 0..3 {
        send_state(&mut n, 10, i, 0, &mut out);
    }
    assert!(out.published.is_empty(), "J4 has not reported tick 0");
    send_state(&mut n, 11, 3, 0, &mut out);
    let kinds: Vec<usize> = out.published.iter().map(|(p, _)| p.0).collect();
    assert_eq!(kinds, vec![0, 1, 2, 3, 5], "four setpoints, then the tick");
    let tick: SupervisorTick = protocol::decode(&out.published[4].1).unwrap();
    assert_eq!((tick.seq, tick.tick, tick.timestamp_ns), (1, 0, 11));
    assert!(!n.finished());
    // A wake with nothing new steps nothing; it asks for the next poll.
    out = Recorded::default();
    n.handle(20, Input::Wake, &mut out);
    assert!(out.published.is_empty());
    assert_eq!(n.next_wake_ns(), Some(20 + LOCKSTEP_POLL_NS));
    for i in 0..4 {
        send_state(&mut n, 30, i, 4, &mut out);
    }
    let tick: SupervisorTick = protocol::decode(&out.published.last().unwrap().1).unwrap();
    assert_eq!((tick.seq, tick.tick), (2, 4));
    assert_eq!(setpoints(&n, &out).len(), 4);
    assert!(n.finished(), "until_tick 4 reached");
    assert_eq!(n.next_wake_ns(), None);
    // Past its last tick the node steps and sends nothing more.
    out = Recorded::default();
    for i in 0..4 {
        send_state(&mut n, 40, i, 8, &mut out);
    }
    n.handle(50, Input::Wake, &mut out);
    assert!(out.published.is_empty(), "{out:?}");
}

/// The status goes out once per interval (10 Hz), on the wakes; info answers it.
#[test]
fn the_status_goes_out_once_per_interval_and_info_answers_it() {
    let (mut n, mut out) = running(Pacing::RealTime);
    let mut now = 0;
    let mut tick = 0;
    while now <= 1_000_000_000 {
        for i in 0..4 {
            send_state(&mut n, now, i, tick, &mut out);
        }
        tick += 4;
        n.handle(now, Input::Wake, &mut out);
        now += PERIOD_NS;
    }
    let docs = statuses(&n, &out);
    assert_eq!(docs.len(), 10, "one status per 100 ms over 1 s");
    assert!(docs.iter().all(|d| d.mode == SupervisorMode::Running));
    assert_eq!(
        docs[0].counters.steps, 26,
        "the first at 100 ms, after 26 steps"
    );
    out = Recorded::default();
    n.handle(
        now,
        Input::Query {
            queryable: INFO,
            id: QueryId(3),
            payload: &[],
        },
        &mut out,
    );
    assert!(out.published.is_empty());
    assert_eq!(out.replies.len(), 1);
    let info: SupervisorStatus = serde_json::from_slice(&out.replies[0].1).unwrap();
    assert_eq!(info, n.status());
    assert_eq!(info.joints.len(), 4);
}

#[test]
fn a_malformed_state_is_counted_and_reported_a_few_times() {
    let mut n = node(Pacing::RealTime, None);
    let mut out = Recorded::default();
    for _ in 0..7 {
        n.handle(
            0,
            Input::Message {
                subscription: STATES,
                key: "rehabexos/J1/state",
                payload: &[9, 9],
            },
            &mut out,
        );
    }
    assert_eq!(n.counters().state_decode_errors, 7);
    let rejected = n
        .take_events()
        .filter(|e| matches!(e, Event::StateRejected { .. }))
        .count();
    assert_eq!(rejected, 5);
    assert!(out.published.is_empty());
}
