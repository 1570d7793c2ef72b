use super::*;
use protocol::agent_to_supervisor::{JointState, LoopTiming};
use protocol::faults::Faults;
use protocol::supervisor_to_agent::{Command, SupervisorCommand};
use protocol::wire;

const ARM: &str = r#"<robot name="t">
  <link name="base"/><link name="upper"/>
  <joint name="J1" type="revolute"><parent link="base"/><child link="upper"/>
    <origin xyz="0 0 0.5" rpy="0 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="-1" upper="1" effort="10" velocity="1"/></joint>
</robot>"#;

fn state(seq: u64, theta_l_rad: f64, latched: Faults) -> Vec<u8> {
    wire::encode(&JointState {
        joint: "J1".parse().unwrap(),
        seq,
        timestamp_ns: seq,
        sensor_seq: seq,
        sensor_tick: seq,
        setpoint_seq: None,
        theta_l_rad,
        tau_s_nm: 0.0,
        tau_s_hat_nm: 0.0,
        tau_s_dot_hat_nm_per_s: 0.0,
        tau_lg_hat_nm: 0.0,
        tau_l_d_nm: 0.0,
        tau_g_nm: 0.0,
        tau_m_nm: 0.0,
        faults_active: Faults::NONE,
        faults_latched: latched,
        timing: LoopTiming::default(),
    })
    .unwrap()
}

fn events(out: &[Output]) -> Vec<(Level, String)> {
    out.iter()
        .filter_map(|o| match o {
            Output::Event(e) => Some((e.level, e.text.clone())),
            _ => None,
        })
        .collect()
}

#[test]
fn lost_samples_are_counted_by_sequence_number() {
    let mut b = Bridge::new(None, 0);
    let mut out = Vec::new();
    for seq in [10, 11, 12, 15, 16, 14, 16, 17, 3, 4] {
        b.on_sample(
            "rehabexos/J1/state",
            &state(seq, 0.0, Faults::NONE),
            seq,
            &mut out,
        );
    }
    let c = &b.tally().channels["/rehabexos/J1/state"];
    assert_eq!(c.messages, 10);
    assert_eq!(c.lost, 2, "13 and 14 were missing when 15 came");
    assert_eq!(c.out_of_order, 4, "14 late, 16 twice, then 3 and 4");
    assert_eq!(
        c.restarts, 0,
        "3 after 17 is not far enough below to be a restart"
    );
    // A publisher that starts again from its beginning.
    let mut b = Bridge::new(None, 0);
    for seq in [5000, 5001, 0, 1] {
        b.on_sample(
            "rehabexos/J1/state",
            &state(seq, 0.0, Faults::NONE),
            seq,
            &mut out,
        );
    }
    let c = &b.tally().channels["/rehabexos/J1/state"];
    assert_eq!((c.lost, c.out_of_order, c.restarts), (0, 0, 1));
}

#[test]
fn a_channel_is_described_once_with_its_first_message() {
    let mut b = Bridge::new(None, 0);
    let mut out = Vec::new();
    b.on_sample(
        "rehabexos/J1/state",
        &state(1, 0.0, Faults::NONE),
        1,
        &mut out,
    );
    b.on_sample(
        "rehabexos/J1/state",
        &state(2, 0.0, Faults::NONE),
        2,
        &mut out,
    );
    b.on_sample("rehabexos/J1/status", br#"{"x":1}"#, 3, &mut out);
    let described: Vec<(String, bool)> = out
        .iter()
        .filter_map(|o| match o {
            Output::Message {
                topic, new_channel, ..
            } => Some((topic.clone(), new_channel.is_some())),
            _ => None,
        })
        .collect();
    assert_eq!(
        described,
        [
            ("/rehabexos/J1/state".to_owned(), true),
            ("/rehabexos/J1/state".to_owned(), false),
            ("/rehabexos/J1/status".to_owned(), true)
        ]
    );
}

#[test]
fn unreadable_samples_are_counted_per_key_with_what_was_wrong() {
    let mut b = Bridge::new(None, 0);
    let mut out = Vec::new();
    b.on_sample("rehabexos/J2/sensor", b"\x07garbage", 1, &mut out);
    b.on_sample("rehabexos/J2/sensor", b"\x07garbage", 2, &mut out);
    assert!(out.is_empty());
    let u = &b.tally().unreadable["rehabexos/J2/sensor"];
    assert_eq!(u.count, 2);
    assert!(
        u.last_error.contains("rehabexos/J2/sensor"),
        "{}",
        u.last_error
    );
    assert!(b.tally().channels.is_empty());
}

#[test]
fn faults_latched_and_cleared_and_commands_become_events() {
    let mut b = Bridge::new(None, 0);
    let mut out = Vec::new();
    b.on_sample(
        "rehabexos/J1/state",
        &state(1, 0.0, Faults::NONE),
        1,
        &mut out,
    );
    b.on_sample(
        "rehabexos/J1/state",
        &state(2, 0.0, Faults::STALE_SENSOR),
        2,
        &mut out,
    );
    b.on_sample(
        "rehabexos/J1/state",
        &state(3, 0.0, Faults::STALE_SENSOR),
        3,
        &mut out,
    );
    b.on_sample(
        "rehabexos/J1/state",
        &state(4, 0.0, Faults::NONE),
        4,
        &mut out,
    );
    let estop = wire::encode(&SupervisorCommand {
        joint: None,
        seq: 9,
        timestamp_ns: 5,
        command: Command::EStop,
    })
    .unwrap();
    b.on_sample("rehabexos/supervisor/command", &estop, 5, &mut out);
    b.on_liveliness("rehabexos/alive/plant", true, 6, &mut out);
    b.on_liveliness("rehabexos/alive/plant", false, 7, &mut out);
    assert_eq!(
        events(&out),
        [
            (Level::Error, "J1 latched StaleSensor".to_owned()),
            (Level::Info, "J1 cleared StaleSensor".to_owned()),
            (
                Level::Warning,
                "supervisor command EStop to every joint (seq 9)".to_owned()
            ),
            (Level::Info, "plant is up".to_owned()),
            (
                Level::Warning,
                "plant is gone (its liveliness token left)".to_owned()
            ),
        ]
    );
    assert_eq!(b.tally().events, 5);
}

#[test]
fn transforms_follow_the_measured_angle_at_most_at_their_rate() {
    let arm = crate::pose::ArmPose::from_urdf_str(ARM).unwrap();
    let mut b = Bridge::new(Some(arm), 20_000_000);
    let mut out = Vec::new();
    // 1 kHz of states for 100 ms: one transform per 20 ms.
    for i in 0..100u64 {
        let q = i as f64 * 0.01;
        b.on_sample(
            "rehabexos/J1/state",
            &state(i + 1, q, Faults::NONE),
            1_000_000_000 + i * 1_000_000,
            &mut out,
        );
    }
    let transforms: Vec<&Vec<crate::pose::LinkTransform>> = out
        .iter()
        .filter_map(|o| match o {
            Output::Transforms { transforms, .. } => Some(transforms),
            _ => None,
        })
        .collect();
    assert_eq!(transforms.len(), 5);
    assert_eq!(b.tally().transforms, 5);
    // The last one drawn at sample 80: q = 0.80 rad about -y.
    let last = transforms[4][0].rotation;
    approx::assert_relative_eq!(last.angle(), 0.80, epsilon = 1e-12);
    // Without a URDF there are none.
    let mut b = Bridge::new(None, 0);
    let mut out = Vec::new();
    b.on_sample(
        "rehabexos/J1/state",
        &state(1, 0.3, Faults::NONE),
        1,
        &mut out,
    );
    assert!(!out.iter().any(|o| matches!(o, Output::Transforms { .. })));
}

/// Every log time an output carries.
fn log_times(out: &[Output]) -> Vec<u64> {
    out.iter()
        .map(|o| match o {
            Output::Message { log_time_ns, .. }
            | Output::Transforms { log_time_ns, .. }
            | Output::Tracking { log_time_ns, .. } => *log_time_ns,
            Output::Event(e) => e.time_ns,
        })
        .collect()
}

#[test]
fn log_times_never_go_back_unless_the_clock_stepped() {
    let arm = crate::pose::ArmPose::from_urdf_str(ARM).unwrap();
    let mut b = Bridge::new(Some(arm), 0);
    let mut out = Vec::new();
    let t0 = 5_000_000_000;
    b.on_sample(
        "rehabexos/J1/state",
        &state(1, 0.1, Faults::NONE),
        t0,
        &mut out,
    );
    // Stamped 3 us earlier on another thread, handed over later: a transform, a
    // message and a fault event, none before t0.
    let latched = Faults::STALE_SENSOR;
    b.on_sample(
        "rehabexos/J1/state",
        &state(2, 0.2, latched),
        t0 - 3_000,
        &mut out,
    );
    b.on_liveliness("rehabexos/alive/J2", false, t0 - 1_000, &mut out);
    let times = log_times(&out);
    assert!(times.len() >= 5, "{out:?}");
    assert!(times.windows(2).all(|w| w[0] <= w[1]), "{times:?}");
    assert!(times.iter().all(|&t| t == t0), "{times:?}");
    assert!(out.iter().any(|o| matches!(o, Output::Transforms { .. })));
    // A clock stepped back 2 s is followed (and new transforms are drawn at once).
    out.clear();
    let stepped = t0 - 2_000_000_000;
    b.on_sample(
        "rehabexos/J1/state",
        &state(3, 0.3, latched),
        stepped,
        &mut out,
    );
    assert_eq!(log_times(&out).first(), Some(&stepped));
    assert!(log_times(&out).iter().all(|&t| t == stepped));
    assert!(out.iter().any(|o| matches!(o, Output::Transforms { .. })));
}

#[test]
fn a_state_report_gives_its_joint_tracking() {
    let mut b = Bridge::new(None, 0);
    let mut out = Vec::new();
    let mut bytes = state(1, 0.2, Faults::NONE);
    let mut s: JointState = wire::decode(&bytes).unwrap();
    s.tau_s_nm = 1.0;
    s.tau_l_d_nm = 0.5;
    s.tau_g_nm = 2.0;
    s.tau_m_nm = 7.0;
    bytes = wire::encode(&s).unwrap();
    b.on_sample("rehabexos/J1/state", &bytes, 1, &mut out);
    let tracking: Vec<(&str, &Tracking)> = out
        .iter()
        .filter_map(|o| match o {
            Output::Tracking {
                joint, tracking, ..
            } => Some((joint.as_str(), tracking)),
            _ => None,
        })
        .collect();
    assert_eq!(tracking.len(), 1);
    let (joint, t) = tracking[0];
    assert_eq!(joint, "J1");
    assert_eq!(
        (t.tau_s_d_nm, t.error_nm, t.tau_m_nm, t.theta_l_rad),
        (2.5, 1.5, 7.0, 0.2)
    );
}

#[test]
fn sequence_numbers_at_the_top_of_the_range_do_not_overflow() {
    let mut b = Bridge::new(None, 0);
    let mut out = Vec::new();
    for seq in [u64::MAX - 2, u64::MAX, 0] {
        b.on_sample(
            "rehabexos/J1/state",
            &state(seq, 0.0, Faults::NONE),
            1,
            &mut out,
        );
    }
    let c = &b.tally().channels["/rehabexos/J1/state"];
    assert_eq!((c.messages, c.lost, c.restarts), (3, 1, 1));
}

#[test]
fn supervisor_and_agent_modes_become_events_once_per_change() {
    let mut b = Bridge::new(None, 0);
    let mut out = Vec::new();
    let supervisor = |mode: &str| {
        let mut doc: serde_json::Value =
            serde_json::from_str(include_str!("tests/supervisor_status.json")).unwrap();
        doc["mode"] = mode.into();
        serde_json::to_vec(&doc).unwrap()
    };
    for mode in ["running", "running", "protective-stop"] {
        b.on_sample(
            "rehabexos/supervisor/status",
            &supervisor(mode),
            1,
            &mut out,
        );
    }
    let texts: Vec<(Level, String)> = events(&out);
    assert_eq!(texts.len(), 2, "{texts:?}");
    assert_eq!(
        texts[0],
        (Level::Info, "supervisor mode running".to_owned())
    );
    assert_eq!(texts[1].0, Level::Warning);
    assert!(
        texts[1].1.starts_with("supervisor mode protective-stop"),
        "{:?}",
        texts[1]
    );
}
