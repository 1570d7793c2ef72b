//! Real zenoh sessions in one process, on free loopback ports with scouting off, built
//! through `ZenohArgs` exactly as the binaries build them. Every wait has a deadline.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::{Duration, Instant};

use protocol::Pacing;
use protocol::{JointId, Keys, SensorSample, decode, encode};
use zenoh::Wait;
use zenoh_driver::qos::{Traffic, declare_publisher, wire_encoding};
use zenoh_driver::{Role, ZenohArgs};

const DEADLINE: Duration = Duration::from_secs(15);

/// A loopback port that was free a moment ago (zenoh's listen port cannot be read back
/// through the stable API, so the test picks it).
fn free_port() -> u16 {
    // Below the ephemeral range: see zenoh_driver::free_loopback_port.
    zenoh_driver::free_loopback_port().unwrap()
}

/// A prefix no other test or running system uses.
fn unique_prefix(test: &str) -> String {
    format!("test-{}-{test}/rehabexos", std::process::id())
}

fn hub_args(port: u16, prefix: &str) -> ZenohArgs {
    ZenohArgs {
        listen: vec![format!("tcp/127.0.0.1:{port}")],
        prefix: prefix.to_owned(),
        ..ZenohArgs::default()
    }
}

fn member_args(port: u16, prefix: &str) -> ZenohArgs {
    ZenohArgs {
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        prefix: prefix.to_owned(),
        ..ZenohArgs::default()
    }
}

fn sample(seq: u64) -> SensorSample {
    SensorSample {
        joint: JointId::new(1).unwrap(),
        seq,
        timestamp_ns: 1_000 * seq,
        tick: seq,
        tau_s_nm: 1.5,
        theta_m_rad: -0.25,
        theta_m_dot_rad_per_s: 2.0,
        theta_l_rad: 0.125,
    }
}

/// Publishes numbered samples from `from` every 20 ms until `to` receives one (the
/// sessions need a moment to connect and propagate the subscription), or the deadline.
fn pass_one_sample(from: &zenoh::Session, to: &zenoh::Session, keys: &Keys) -> SensorSample {
    let joint = JointId::new(1).unwrap();
    let subscriber = to.declare_subscriber(keys.sensor(joint)).wait().unwrap();
    let publisher = declare_publisher(
        from,
        keys.sensor(joint),
        Traffic::Control,
        Pacing::RealTime,
        wire_encoding(),
    )
    .unwrap();
    let start = Instant::now();
    let mut seq = 0;
    while start.elapsed() < DEADLINE {
        seq += 1;
        publisher.put(encode(&sample(seq)).unwrap()).wait().unwrap();
        if let Some(received) = subscriber.recv_timeout(Duration::from_millis(20)).unwrap() {
            assert_eq!(received.key_expr().as_str(), keys.sensor(joint));
            assert_eq!(received.encoding(), &wire_encoding());
            let msg: SensorSample = decode(&received.payload().to_bytes()).unwrap();
            assert!(msg.seq >= 1 && msg.seq <= seq);
            return msg;
        }
    }
    panic!("no sample arrived within {DEADLINE:?}");
}

#[test]
fn a_sensor_sample_crosses_from_hub_to_member() {
    let prefix = unique_prefix("hub-member");
    let port = free_port();
    let hub = hub_args(port, &prefix).open(Role::Hub).unwrap();
    let member = member_args(port, &prefix).open(Role::Member).unwrap();
    let keys = hub_args(port, &prefix).keys().unwrap();
    let msg = pass_one_sample(&hub, &member, &keys);
    assert_eq!(msg, sample(msg.seq));
}

/// The documented topology: two members that only know the hub still hear each other,
/// because both listen and gossip through the hub builds a direct link.
#[test]
fn two_members_of_one_hub_hear_each_other() {
    let prefix = unique_prefix("member-member");
    let port = free_port();
    let _hub = hub_args(port, &prefix).open(Role::Hub).unwrap();
    let a = member_args(port, &prefix).open(Role::Member).unwrap();
    let b = member_args(port, &prefix).open(Role::Member).unwrap();
    let keys = member_args(port, &prefix).keys().unwrap();
    let msg = pass_one_sample(&a, &b, &keys);
    assert_eq!(msg, sample(msg.seq));
}

/// A liveliness token under `<prefix>/alive/` is found by a query for `<prefix>/**`
/// (it would not be if the chunk started with '@').
#[test]
fn liveliness_tokens_are_found_under_the_prefix_wildcard() {
    let prefix = unique_prefix("alive");
    let port = free_port();
    let hub = hub_args(port, &prefix).open(Role::Hub).unwrap();
    let member = member_args(port, &prefix).open(Role::Member).unwrap();
    let keys = hub_args(port, &prefix).keys().unwrap();
    let joint = JointId::new(2).unwrap();
    let _token = member
        .liveliness()
        .declare_token(keys.alive_agent(joint))
        .wait()
        .unwrap();

    let start = Instant::now();
    while start.elapsed() < DEADLINE {
        let replies = hub
            .liveliness()
            .get(keys.everything())
            .timeout(Duration::from_millis(500))
            .wait()
            .unwrap();
        let mut found = Vec::new();
        // The query's own timeout ends the reply stream; recv_timeout bounds each wait.
        while let Ok(Some(reply)) = replies.recv_timeout(Duration::from_secs(2)) {
            if let Ok(sample) = reply.result() {
                found.push(sample.key_expr().as_str().to_owned());
            }
        }
        if found.contains(&keys.alive_agent(joint)) {
            assert_eq!(keys.parse_alive(&found[0]), Some("J2"));
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!("liveliness token not found within {DEADLINE:?}");
}

/// Sends `rounds` of one stop then three control messages from `from` to `to` with the
/// QoS of `pacing`; returns what arrived, in order: `(is_stop, round)`.
fn stop_then_control(
    from: &zenoh::Session,
    to: &zenoh::Session,
    keys: &Keys,
    pacing: Pacing,
    rounds: u64,
) -> Vec<(bool, u64)> {
    use std::sync::{Arc, Mutex};
    let joint = JointId::new(1).unwrap();
    let arrived = Arc::new(Mutex::new(Vec::new()));
    let sink = Arc::clone(&arrived);
    let stop_key = keys.supervisor_command();
    let _subscriber = to
        .declare_subscriber(keys.everything())
        .callback(move |s| {
            let is_stop = s.key_expr().as_str() == stop_key;
            let msg: SensorSample = decode(&s.payload().to_bytes()).unwrap();
            sink.lock().unwrap().push((is_stop, msg.seq));
        })
        .wait()
        .unwrap();
    let publish = |key, traffic| declare_publisher(from, key, traffic, pacing, wire_encoding());
    let stop = publish(keys.supervisor_command(), Traffic::SafetyCommand).unwrap();
    let control = publish(keys.setpoint(joint), Traffic::Control).unwrap();
    // Wait for the route: round 0 until both kinds arrive.
    let start = Instant::now();
    loop {
        stop.put(encode(&sample(0)).unwrap()).wait().unwrap();
        control.put(encode(&sample(0)).unwrap()).wait().unwrap();
        std::thread::sleep(Duration::from_millis(20));
        let got = arrived.lock().unwrap().clone();
        if got.iter().any(|a| a.0) && got.iter().any(|a| !a.0) {
            break;
        }
        assert!(start.elapsed() < DEADLINE, "no route within {DEADLINE:?}");
    }
    std::thread::sleep(Duration::from_millis(100));
    arrived.lock().unwrap().clear();
    for round in 1..=rounds {
        stop.put(encode(&sample(round)).unwrap()).wait().unwrap();
        for _ in 0..3 {
            control.put(encode(&sample(round)).unwrap()).wait().unwrap();
        }
    }
    let start = Instant::now();
    while arrived.lock().unwrap().len() < 4 * rounds as usize && start.elapsed() < DEADLINE {
        std::thread::sleep(Duration::from_millis(10));
    }
    arrived.lock().unwrap().clone()
}

/// In lockstep a supervisor's stop and the setpoints it sends after it reach an agent in
/// that order (zenoh orders messages only within one priority), so the stop takes effect
/// at a known tick however loaded the machine.
#[test]
fn in_lockstep_a_stop_is_never_overtaken_by_the_control_traffic_after_it() {
    let prefix = unique_prefix("stop-order");
    let port = free_port();
    let hub = hub_args(port, &prefix).open(Role::Hub).unwrap();
    let member = member_args(port, &prefix).open(Role::Member).unwrap();
    let keys = hub_args(port, &prefix).keys().unwrap();
    let rounds = 2000;
    let got = stop_then_control(&hub, &member, &keys, Pacing::Lockstep, rounds);
    assert_eq!(got.len(), 4 * rounds as usize, "lockstep loses nothing");
    let expected: Vec<(bool, u64)> = (1..=rounds)
        .flat_map(|r| [(true, r), (false, r), (false, r), (false, r)])
        .collect();
    let first_out_of_order = got.iter().zip(&expected).position(|(a, b)| a != b);
    assert_eq!(first_out_of_order, None, "{:?}", &got[..got.len().min(40)]);
}
