//! Property tests: every message survives encode/decode unchanged, with no bytes left
//! over, through every encoding path; bit-exact for floats (including -0.0 and
//! subnormals), because lockstep runs must be bit-for-bit repeatable.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use proptest::prelude::*;
use protocol::wire::MAX_ENCODED_LEN;
use protocol::{AnyMessage, Encoder, WireMessage, decode, decode_any, encode, encode_into};

fn round_trip<T: WireMessage + PartialEq + std::fmt::Debug + Clone>(msg: &T) -> T {
    let bytes = encode(msg).unwrap();
    assert!(bytes.len() <= MAX_ENCODED_LEN);
    let mut buf = [0u8; MAX_ENCODED_LEN];
    assert_eq!(encode_into(msg, &mut buf).unwrap(), &bytes[..]);
    let mut encoder = Encoder::new();
    assert_eq!(encoder.encode(msg).unwrap(), &bytes[..]);
    let back: T = decode(&bytes).unwrap();
    // Re-encoding gives the same bytes: floats are compared bit for bit this way.
    assert_eq!(encode(&back).unwrap(), bytes);
    back
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn round_trip_sensor_sample(msg in any_sensor_sample()) {
        prop_assert_eq!(round_trip(&msg), msg);
        let any = decode_any(&encode(&msg).unwrap()).unwrap();
        prop_assert_eq!(any, AnyMessage::SensorSample(msg));
    }

    #[test]
    fn round_trip_interaction_sample(msg in any_interaction_sample()) {
        prop_assert_eq!(round_trip(&msg), msg);
        let any = decode_any(&encode(&msg).unwrap()).unwrap();
        prop_assert_eq!(any, AnyMessage::InteractionSample(msg));
    }

    #[test]
    fn round_trip_motor_command(msg in any_motor_command()) {
        prop_assert_eq!(round_trip(&msg), msg);
        let any = decode_any(&encode(&msg).unwrap()).unwrap();
        prop_assert_eq!(any, AnyMessage::MotorCommand(msg));
    }

    #[test]
    fn round_trip_setpoint(msg in any_setpoint()) {
        prop_assert_eq!(round_trip(&msg), msg);
        let any = decode_any(&encode(&msg).unwrap()).unwrap();
        prop_assert_eq!(any, AnyMessage::Setpoint(msg));
    }

    #[test]
    fn round_trip_supervisor_command(msg in any_supervisor_command()) {
        prop_assert_eq!(round_trip(&msg), msg);
        let any = decode_any(&encode(&msg).unwrap()).unwrap();
        prop_assert_eq!(any, AnyMessage::SupervisorCommand(msg));
    }

    #[test]
    fn round_trip_supervisor_tick(msg in any_supervisor_tick()) {
        prop_assert_eq!(round_trip(&msg), msg);
        let any = decode_any(&encode(&msg).unwrap()).unwrap();
        prop_assert_eq!(any, AnyMessage::SupervisorTick(msg));
    }

    #[test]
    fn round_trip_operator_request(msg in any_operator_request()) {
        prop_assert_eq!(round_trip(&msg), msg);
        let any = decode_any(&encode(&msg).unwrap()).unwrap();
        prop_assert_eq!(any, AnyMessage::OperatorRequest(msg));
    }

    #[test]
    fn round_trip_tune_request(msg in any_tune_request()) {
        prop_assert_eq!(round_trip(&msg), msg);
        let any = decode_any(&encode(&msg).unwrap()).unwrap();
        prop_assert_eq!(any, AnyMessage::TuneRequest(msg));
    }

    #[test]
    fn round_trip_joint_state(msg in any_joint_state()) {
        prop_assert_eq!(round_trip(&msg), msg);
        let any = decode_any(&encode(&msg).unwrap()).unwrap();
        prop_assert_eq!(any, AnyMessage::JointState(msg));
    }

    #[test]
    fn round_trip_joint_truth(msg in any_joint_truth()) {
        prop_assert_eq!(round_trip(&msg), msg);
        let any = decode_any(&encode(&msg).unwrap()).unwrap();
        prop_assert_eq!(any, AnyMessage::JointTruth(msg));
    }

    /// JSON (for status and tools) round-trips too, with joint and fault names.
    #[test]
    fn joint_state_json(msg in any_joint_state()) {
        let json = serde_json::to_string(&msg).unwrap();
        prop_assert!(json.contains(&format!("\"joint\":\"{}\"", msg.joint)), "{}", json);
        let back: protocol::JointState = serde_json::from_str(&json).unwrap();
        prop_assert_eq!(back.faults_active, msg.faults_active);
        prop_assert_eq!(back.joint, msg.joint);
    }
}

#[test]
fn negative_zero_survives_bit_for_bit() {
    let msg = protocol::SensorSample {
        tau_s_nm: -0.0,
        ..sensor_sample()
    };
    let back = round_trip(&msg);
    assert!(back.tau_s_nm.is_sign_negative());
}

#[test]
fn any_message_to_json_names_the_joint() {
    let json = decode_any(&encode(&joint_state()).unwrap())
        .unwrap()
        .to_json()
        .unwrap();
    assert!(json.contains(r#""joint":"J2""#), "{json}");
    assert!(
        json.contains(r#""faults_latched":["StaleSensor","EStop"]"#),
        "{json}"
    );
}
