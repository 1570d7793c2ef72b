//! Pinned bytes of every message. A failing pin means the wire format changed: that is a
//! protocol change (bump `FORMAT_VERSION` and say so), not a vector to update.
//!
//! Reading aid: byte 0 is the version, byte 1 the kind; integers are LEB128 varints
//! (300 = ac 02, 1_000_000_000 = 80 94 eb dc 03); f64 are 8 little-endian bytes
//! (1.5 = 00 00 00 00 00 00 f8 3f); `Option` is 00 (None) or 01 then the value.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use protocol::wire::{FORMAT_VERSION, MAX_ENCODED_LEN};
use protocol::{WireMessage, decode, encode, encode_into, encode_to_vec};

/// Encodes and decodes `msg` and compares against `expected`.
fn check_pin<T: WireMessage + PartialEq + std::fmt::Debug>(msg: &T, expected: &[u8]) {
    let bytes = encode(msg).unwrap();
    assert_eq!(
        bytes,
        expected,
        "wire bytes of {:?} changed: this is a protocol change",
        T::KIND
    );
    assert_eq!(&decode::<T>(expected).unwrap(), msg);
    // The allocation-free paths produce the same bytes.
    let mut buf = [0u8; MAX_ENCODED_LEN];
    assert_eq!(encode_into(msg, &mut buf).unwrap(), expected);
    let mut reused = vec![0xff; 3];
    encode_to_vec(msg, &mut reused).unwrap();
    assert_eq!(reused, expected);
}

#[test]
fn version_is_two() {
    assert_eq!(FORMAT_VERSION, 2);
}

#[test]
fn sensor_sample_bytes() {
    #[rustfmt::skip]
    let expected = [
        0x02, 0x01,                                     // version 2, SensorSample
        0x03,                                           // joint J3
        0xac, 0x02,                                     // seq 300
        0x80, 0x94, 0xeb, 0xdc, 0x03,                   // timestamp_ns 1e9
        0xe8, 0x07,                                     // tick 1000
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xf8, 0x3f, // tau_s_nm 1.5
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xd0, 0xbf, // theta_m_rad -0.25
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x40, // theta_m_dot_rad_per_s 2.0
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xc0, 0x3f, // theta_l_rad 0.125
    ];
    check_pin(&sensor_sample(), &expected);
}

#[test]
fn interaction_sample_bytes() {
    #[rustfmt::skip]
    let expected = [
        0x02, 0x0a,                                     // version 2, InteractionSample
        0x01,                                           // joint J1
        0xac, 0x02,                                     // seq 300
        0x80, 0x94, 0xeb, 0xdc, 0x03,                   // timestamp_ns 1e9
        0xe8, 0x07,                                     // tick 1000
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x04, 0xc0, // tau_l_nm -2.5
    ];
    check_pin(&interaction_sample(), &expected);
}

#[test]
fn motor_command_bytes() {
    #[rustfmt::skip]
    let expected = [
        0x02, 0x02,                                     // version 2, MotorCommand
        0x03,                                           // joint J3
        0xab, 0x02,                                     // seq 299
        0x90, 0xb5, 0xfa, 0xdc, 0x03,                   // timestamp_ns 1_000_250_000
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x29, 0xc0, // tau_m_nm -12.5
        0xac, 0x02,                                     // sensor_seq 300
        0xe8, 0x07,                                     // sensor_tick 1000
        0x80, 0x94, 0xeb, 0xdc, 0x03,                   // sensor_timestamp_ns 1e9
    ];
    check_pin(&motor_command(), &expected);
}

#[test]
fn setpoint_bytes() {
    #[rustfmt::skip]
    let expected = [
        0x02, 0x03,                                     // version 2, Setpoint
        0x01,                                           // joint J1
        0x07,                                           // seq 7
        0x80, 0x92, 0xf4, 0x01,                         // timestamp_ns 4_000_000
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x34, 0x40, // tau_l_d_nm 20.0
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x08, 0xc0, // tau_g_nm -3.0
        0x01,                                           // tau_s_d_dot_nm_per_s: Some
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xe0, 0x3f, //   0.5
        0x01,                                           // link_inertia_kg_m2: Some
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xf8, 0x3f, //   1.5
    ];
    check_pin(&setpoint(), &expected);

    #[rustfmt::skip]
    let expected_none = [
        0x02, 0x03, 0x01, 0x07, 0x80, 0x92, 0xf4, 0x01,
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x34, 0x40,
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x08, 0xc0,
        0x00,                                           // tau_s_d_dot_nm_per_s: None
        0x00,                                           // link_inertia_kg_m2: None
    ];
    check_pin(&setpoint_without_derivative(), &expected_none);
}

#[test]
fn supervisor_command_bytes() {
    #[rustfmt::skip]
    let all_joints_estop = [
        0x02, 0x04, // version 2, SupervisorCommand
        0x00,       // joint: None (every joint)
        0x01,       // seq 1
        0x05,       // timestamp_ns 5
        0x00,       // Command::EStop
    ];
    check_pin(&supervisor_command(), &all_joints_estop);

    #[rustfmt::skip]
    let j4_protective_stop = [
        0x02, 0x04,
        0x01, 0x04, // joint: Some(J4)
        0x02,       // seq 2
        0x06,       // timestamp_ns 6
        0x02,       // Command::ProtectiveStop
    ];
    check_pin(&supervisor_command_to_joint(), &j4_protective_stop);

    // Variant indices: EStop 0, Reset 1, ProtectiveStop 2.
    let reset = protocol::SupervisorCommand {
        command: protocol::Command::Reset,
        ..supervisor_command()
    };
    check_pin(&reset, &[0x02, 0x04, 0x00, 0x01, 0x05, 0x01]);
}

#[test]
fn joint_state_bytes() {
    #[rustfmt::skip]
    let expected = [
        0x02, 0x05,                                     // version 2, JointState
        0x02,                                           // joint J2
        0x0a,                                           // seq 10
        0x14,                                           // timestamp_ns 20
        0x1e,                                           // sensor_seq 30
        0x28,                                           // sensor_tick 40
        0x01, 0x05,                                     // setpoint_seq Some(5)
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xe0, 0x3f, // theta_l_rad 0.5
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xf0, 0x3f, // tau_s_nm 1.0
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xf4, 0x3f, // tau_s_hat_nm 1.25
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xc0, // tau_s_dot_hat_nm_per_s -2.0
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x10, 0x40, // tau_lg_hat_nm 4.0
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x20, 0x40, // tau_l_d_nm 8.0
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xf0, 0xbf, // tau_g_nm -1.0
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x30, 0x40, // tau_m_nm 16.0
        0x10,                                           // faults_active MotorTorqueLimited (bit 4)
        0x41,                                           // faults_latched StaleSensor|EStop (bits 0, 6)
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x49, 0x40, // timing.period_jitter_p99_us 50.0
        0x00, 0x00, 0x00, 0x00, 0x00, 0x40, 0x6f, 0x40, // timing.period_jitter_max_us 250.0
        0x03,                                           // timing.late_count 3
        0x01,                                           // timing.missed_count 1
    ];
    check_pin(&joint_state(), &expected);
}

#[test]
fn joint_truth_bytes() {
    #[rustfmt::skip]
    let expected = [
        0x02, 0x06,                                     // version 2, JointTruth
        0x04,                                           // joint J4
        0x01,                                           // seq 1
        0x02,                                           // timestamp_ns 2
        0x03,                                           // tick 3
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xf0, 0x3f, // tau_s_nm 1.0
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x40, // theta_l_rad 2.0
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xe0, 0x3f, // theta_l_dot_rad_per_s 0.5
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xf8, 0x3f, // theta_m_rad 1.5
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xe0, 0xbf, // theta_m_dot_rad_per_s -0.5
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x24, 0x40, // tau_m_nm 10.0
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xd0, 0xbf, // tau_d_nm -0.25
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x08, 0x40, // tau_l_nm 3.0
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, // tau_g_nm 0.0
    ];
    check_pin(&joint_truth(), &expected);
}

#[test]
fn supervisor_tick_bytes() {
    #[rustfmt::skip]
    let expected = [
        0x02, 0x07, // version 2, SupervisorTick
        0x03,       // seq 3
        0x07,       // timestamp_ns 7
        0xac, 0x02, // tick 300
    ];
    check_pin(&supervisor_tick(), &expected);
}

#[test]
fn operator_request_bytes() {
    #[rustfmt::skip]
    let estop = [
        0x02, 0x08, // version 2, OperatorRequest
        0x01,       // seq 1
        0x02,       // timestamp_ns 2
        0x00,       // OperatorAction::EStop
    ];
    check_pin(&operator_estop(), &estop);

    #[rustfmt::skip]
    let joint_resist = [
        0x02, 0x08,
        0x04,       // seq 4
        0x05,       // timestamp_ns 5
        0x02,       // OperatorAction::SetExercise
        0x01,       // ExerciseSpec::Joint
        0x01,       // Direction::Resist
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xf8, 0x3f, // stiffness 1.5
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x40, // damping 2.0
        0x01, 0x02, // reference.joint: Some(J2)
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xc0, 0x3f, // amplitude 0.125
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xd0, 0xbf, // frequency -0.25
    ];
    check_pin(&operator_joint_assist(), &joint_resist);

    #[rustfmt::skip]
    let cuff = [
        0x02, 0x08,
        0x06,       // seq 6
        0x07,       // timestamp_ns 7
        0x02,       // OperatorAction::SetExercise
        0x03,       // ExerciseSpec::Point (appended after Handle)
        0x01,       // ContactPoint::ForearmCuff
        0x00,       // Direction::Assist
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x69, 0x40, // stiffness 200
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x24, 0x40, // damping 10
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, // axis x 0
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, // axis y 0
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xf0, 0x3f, // axis z 1
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, // amplitude 0
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, // frequency 0
    ];
    let request = protocol::OperatorRequest {
        seq: 6,
        timestamp_ns: 7,
        action: protocol::OperatorAction::SetExercise(protocol::ExerciseSpec::Point {
            point: protocol::ContactPoint::ForearmCuff,
            direction: protocol::Direction::Assist,
            stiffness_n_per_m: 200.0,
            damping_ns_per_m: 10.0,
            reference: protocol::HandleReference {
                axis: [0.0, 0.0, 1.0],
                amplitude_m: 0.0,
                frequency_hz: 0.0,
            },
        }),
    };
    check_pin(&request, &cuff);
}

#[test]
fn tune_request_bytes() {
    #[rustfmt::skip]
    let expected = [
        0x02, 0x09,                                     // version 2, TuneRequest
        0x03,                                           // seq 3
        0x80, 0x94, 0xeb, 0xdc, 0x03,                   // timestamp_ns 1e9
        0x01,                                           // joint J1
        0x01,                                           // q1: Some
        0x00, 0x00, 0x00, 0x00, 0x00, 0x40, 0x9f, 0x40, // 2000.0
        0x00,                                           // q2: None
        0x01,                                           // v_over_w: Some
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xc0, 0x3f, // 0.125
    ];
    check_pin(&tune_request(), &expected);
}

/// Every message at its largest (maximal varints, every option present, every fault
/// set) fits in MAX_ENCODED_LEN.
#[test]
fn largest_messages_fit_the_fixed_buffer() {
    let big = u64::MAX;
    let j32 = j(32);
    let lens = [
        encode(&protocol::SensorSample {
            joint: j32,
            seq: big,
            timestamp_ns: big,
            tick: big,
            ..sensor_sample()
        })
        .unwrap()
        .len(),
        encode(&protocol::MotorCommand {
            joint: j32,
            seq: big,
            timestamp_ns: big,
            sensor_seq: big,
            sensor_tick: big,
            sensor_timestamp_ns: big,
            ..motor_command()
        })
        .unwrap()
        .len(),
        encode(&protocol::Setpoint {
            seq: big,
            timestamp_ns: big,
            ..setpoint()
        })
        .unwrap()
        .len(),
        encode(&protocol::SupervisorCommand {
            joint: Some(j32),
            seq: big,
            timestamp_ns: big,
            command: protocol::Command::ProtectiveStop,
        })
        .unwrap()
        .len(),
        encode(&protocol::JointState {
            seq: big,
            timestamp_ns: big,
            sensor_seq: big,
            sensor_tick: big,
            setpoint_seq: Some(big),
            faults_active: protocol::Faults::ALL,
            faults_latched: protocol::Faults::ALL,
            timing: protocol::LoopTiming {
                late_count: big,
                missed_count: big,
                ..joint_state().timing
            },
            ..joint_state()
        })
        .unwrap()
        .len(),
        encode(&protocol::JointTruth {
            seq: big,
            timestamp_ns: big,
            tick: big,
            ..joint_truth()
        })
        .unwrap()
        .len(),
        encode(&protocol::SupervisorTick {
            seq: big,
            timestamp_ns: big,
            tick: big,
        })
        .unwrap()
        .len(),
        encode(&protocol::OperatorRequest {
            seq: big,
            timestamp_ns: big,
            action: protocol::OperatorAction::SetExercise(protocol::ExerciseSpec::Handle {
                direction: protocol::Direction::Resist,
                stiffness_n_per_m: 1.0,
                damping_ns_per_m: 1.0,
                reference: protocol::HandleReference {
                    axis: [1.0; 3],
                    amplitude_m: 1.0,
                    frequency_hz: 1.0,
                },
            }),
        })
        .unwrap()
        .len(),
        encode(&protocol::TuneRequest {
            seq: big,
            timestamp_ns: big,
            joint: j32,
            q1: Some(1.0),
            q2: Some(1.0),
            v_over_w: Some(1.0),
        })
        .unwrap()
        .len(),
    ];
    for len in lens {
        assert!(len <= MAX_ENCODED_LEN, "{len} > {MAX_ENCODED_LEN}");
    }
    // The largest today is JointState; keep the bound honest but not loose.
    assert_eq!(lens.iter().max(), Some(&158));
}
