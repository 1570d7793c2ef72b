//! Decoding rejects every malformed input with a specific error and never panics.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use proptest::prelude::*;
use protocol::wire::{FORMAT_VERSION, HEADER_LEN, peek_kind};
use protocol::{
    JointState, JointTruth, MessageKind, MotorCommand, SensorSample, Setpoint, SupervisorCommand,
    WireError, WireMessage, decode, decode_any, encode, encode_into,
};

/// Runs every decoder on `bytes`; none may panic, and at most the one the kind byte
/// names may succeed.
fn decode_with_all(bytes: &[u8]) -> usize {
    let ok = [
        decode::<SensorSample>(bytes).is_ok(),
        decode::<MotorCommand>(bytes).is_ok(),
        decode::<Setpoint>(bytes).is_ok(),
        decode::<SupervisorCommand>(bytes).is_ok(),
        decode::<JointState>(bytes).is_ok(),
        decode::<JointTruth>(bytes).is_ok(),
        decode::<protocol::SupervisorTick>(bytes).is_ok(),
        decode::<protocol::OperatorRequest>(bytes).is_ok(),
        decode::<protocol::TuneRequest>(bytes).is_ok(),
        decode::<protocol::InteractionSample>(bytes).is_ok(),
    ];
    let _ = decode_any(bytes);
    let _ = peek_kind(bytes);
    ok.iter().filter(|ok| **ok).count()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2048))]

    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
        prop_assert!(decode_with_all(&bytes) <= 1);
    }

    /// Random bodies behind a valid envelope reach the body parser of each kind.
    #[test]
    fn random_bodies_never_panic(
        tag in 1u8..=10,
        body in proptest::collection::vec(any::<u8>(), 0..200),
    ) {
        let mut bytes = vec![FORMAT_VERSION, tag];
        bytes.extend_from_slice(&body);
        prop_assert!(decode_with_all(&bytes) <= 1);
    }

    /// Every strict prefix of a valid message is reported as truncated.
    #[test]
    fn every_prefix_is_truncated(msg in any_joint_state(), sp in any_setpoint()) {
        check_prefixes(&msg);
        check_prefixes(&sp);
    }
}

fn check_prefixes<T: WireMessage + std::fmt::Debug>(msg: &T) {
    let bytes = encode(msg).unwrap();
    for len in 0..bytes.len() {
        let err = decode::<T>(&bytes[..len]).unwrap_err();
        let expected_kind = if len < HEADER_LEN {
            matches!(err, WireError::TruncatedHeader { len: l } if l == len)
        } else {
            matches!(err, WireError::Truncated { kind, len: l } if kind == T::KIND && l == len)
        };
        assert!(expected_kind, "prefix of {len} bytes: {err:?}");
    }
}

fn all_fixtures() -> Vec<(MessageKind, Vec<u8>)> {
    vec![
        (MessageKind::SensorSample, encode(&sensor_sample()).unwrap()),
        (MessageKind::MotorCommand, encode(&motor_command()).unwrap()),
        (MessageKind::Setpoint, encode(&setpoint()).unwrap()),
        (
            MessageKind::SupervisorCommand,
            encode(&supervisor_command()).unwrap(),
        ),
        (MessageKind::JointState, encode(&joint_state()).unwrap()),
        (MessageKind::JointTruth, encode(&joint_truth()).unwrap()),
        (
            MessageKind::SupervisorTick,
            encode(&supervisor_tick()).unwrap(),
        ),
        (
            MessageKind::OperatorRequest,
            encode(&operator_joint_assist()).unwrap(),
        ),
        (MessageKind::TuneRequest, encode(&tune_request()).unwrap()),
        (
            MessageKind::InteractionSample,
            encode(&interaction_sample()).unwrap(),
        ),
    ]
}

fn decode_as(kind: MessageKind, bytes: &[u8]) -> Result<(), WireError> {
    match kind {
        MessageKind::SensorSample => decode::<SensorSample>(bytes).map(drop),
        MessageKind::MotorCommand => decode::<MotorCommand>(bytes).map(drop),
        MessageKind::Setpoint => decode::<Setpoint>(bytes).map(drop),
        MessageKind::SupervisorCommand => decode::<SupervisorCommand>(bytes).map(drop),
        MessageKind::JointState => decode::<JointState>(bytes).map(drop),
        MessageKind::JointTruth => decode::<JointTruth>(bytes).map(drop),
        MessageKind::SupervisorTick => decode::<protocol::SupervisorTick>(bytes).map(drop),
        MessageKind::OperatorRequest => decode::<protocol::OperatorRequest>(bytes).map(drop),
        MessageKind::TuneRequest => decode::<protocol::TuneRequest>(bytes).map(drop),
        MessageKind::InteractionSample => decode::<protocol::InteractionSample>(bytes).map(drop),
    }
}

#[test]
fn empty_and_short_input() {
    for kind in MessageKind::ALL {
        assert_eq!(
            decode_as(kind, &[]),
            Err(WireError::TruncatedHeader { len: 0 })
        );
        assert_eq!(
            decode_as(kind, &[FORMAT_VERSION]),
            Err(WireError::TruncatedHeader { len: 1 })
        );
        assert_eq!(
            decode_as(kind, &[FORMAT_VERSION, kind.tag()]),
            Err(WireError::Truncated { kind, len: 2 })
        );
    }
}

#[test]
fn trailing_bytes_are_rejected() {
    for (kind, mut bytes) in all_fixtures() {
        assert_eq!(decode_as(kind, &bytes), Ok(()));
        bytes.push(0);
        assert_eq!(
            decode_as(kind, &bytes),
            Err(WireError::TrailingBytes { kind, count: 1 })
        );
        bytes.extend_from_slice(&[1, 2]);
        assert_eq!(
            decode_as(kind, &bytes),
            Err(WireError::TrailingBytes { kind, count: 3 })
        );
    }
}

#[test]
fn other_versions_are_rejected_by_number() {
    for (kind, mut bytes) in all_fixtures() {
        for version in [0u8, 1, 3, 255] {
            bytes[0] = version;
            let err = decode_as(kind, &bytes).unwrap_err();
            assert_eq!(
                err,
                WireError::UnsupportedVersion {
                    got: version,
                    expected: 2
                }
            );
            assert!(err.to_string().contains(&format!("version {version}")));
            // Even a lone version byte is judged by its version.
            assert_eq!(decode_as(kind, &bytes[..1]).unwrap_err(), err);
        }
    }
}

#[test]
fn wrong_kind_is_rejected() {
    for (kind, bytes) in all_fixtures() {
        for other in MessageKind::ALL.into_iter().filter(|k| *k != kind) {
            assert_eq!(
                decode_as(other, &bytes),
                Err(WireError::WrongKind {
                    expected: other,
                    got: kind.tag()
                })
            );
        }
        let mut unknown = bytes.clone();
        unknown[1] = 0;
        assert!(matches!(
            decode_as(kind, &unknown),
            Err(WireError::WrongKind { got: 0, .. })
        ));
        assert_eq!(decode_any(&unknown), Err(WireError::UnknownKind(0)));
        assert_eq!(peek_kind(&bytes), Ok(kind));
    }
}

/// Replaces the first occurrence of `marker`'s bytes in `bytes` by `value`'s.
fn patch_f64(bytes: &mut [u8], marker: f64, value: f64) {
    let needle = marker.to_le_bytes();
    let at = bytes
        .windows(8)
        .position(|w| w == needle)
        .expect("marker not found");
    bytes[at..at + 8].copy_from_slice(&value.to_le_bytes());
}

/// A float field's name and a function that sets it.
type FieldSetter<T> = (&'static str, fn(&mut T, f64));

/// For each float field (set through `setters`), a non-finite value is refused by
/// `encode` and, patched into valid bytes, by `decode`, both naming the field.
fn check_non_finite<T: WireMessage + Clone + std::fmt::Debug>(base: T, setters: &[FieldSetter<T>]) {
    const MARKER: f64 = 12345.678;
    for (field, set) in setters {
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let mut msg = base.clone();
            set(&mut msg, bad);
            let mut buf = [0u8; protocol::MAX_ENCODED_LEN];
            match encode_into(&msg, &mut buf) {
                Err(WireError::NonFinite { kind, field: f, .. }) => {
                    assert_eq!((kind, f), (T::KIND, *field));
                }
                other => panic!("encode of {field} = {bad}: {other:?}"),
            }

            let mut msg = base.clone();
            set(&mut msg, MARKER);
            let mut bytes = encode(&msg).unwrap();
            patch_f64(&mut bytes, MARKER, bad);
            match decode::<T>(&bytes) {
                Err(WireError::NonFinite {
                    kind,
                    field: f,
                    value,
                }) => {
                    assert_eq!((kind, f), (T::KIND, *field));
                    assert_eq!(value.to_bits(), bad.to_bits());
                }
                other => panic!("decode of {field} = {bad}: {other:?}"),
            }
        }
    }
}

#[test]
fn non_finite_floats_are_rejected_by_field() {
    check_non_finite(
        sensor_sample(),
        &[
            ("tau_s_nm", |m, v| m.tau_s_nm = v),
            ("theta_m_rad", |m, v| m.theta_m_rad = v),
            ("theta_m_dot_rad_per_s", |m, v| m.theta_m_dot_rad_per_s = v),
            ("theta_l_rad", |m, v| m.theta_l_rad = v),
        ],
    );
    check_non_finite(interaction_sample(), &[("tau_l_nm", |m, v| m.tau_l_nm = v)]);
    check_non_finite(motor_command(), &[("tau_m_nm", |m, v| m.tau_m_nm = v)]);
    check_non_finite(
        setpoint(),
        &[
            ("tau_l_d_nm", |m, v| m.tau_l_d_nm = v),
            ("tau_g_nm", |m, v| m.tau_g_nm = v),
            ("tau_s_d_dot_nm_per_s", |m, v| {
                m.tau_s_d_dot_nm_per_s = Some(v)
            }),
            ("link_inertia_kg_m2", |m, v| m.link_inertia_kg_m2 = Some(v)),
        ],
    );
    check_non_finite(
        joint_state(),
        &[
            ("theta_l_rad", |m, v| m.theta_l_rad = v),
            ("tau_s_nm", |m, v| m.tau_s_nm = v),
            ("tau_s_hat_nm", |m, v| m.tau_s_hat_nm = v),
            ("tau_s_dot_hat_nm_per_s", |m, v| {
                m.tau_s_dot_hat_nm_per_s = v
            }),
            ("tau_lg_hat_nm", |m, v| m.tau_lg_hat_nm = v),
            ("tau_l_d_nm", |m, v| m.tau_l_d_nm = v),
            ("tau_g_nm", |m, v| m.tau_g_nm = v),
            ("tau_m_nm", |m, v| m.tau_m_nm = v),
            ("timing.period_jitter_p99_us", |m, v| {
                m.timing.period_jitter_p99_us = v
            }),
            ("timing.period_jitter_max_us", |m, v| {
                m.timing.period_jitter_max_us = v
            }),
        ],
    );
    check_non_finite(
        joint_truth(),
        &[
            ("tau_s_nm", |m, v| m.tau_s_nm = v),
            ("theta_l_rad", |m, v| m.theta_l_rad = v),
            ("theta_l_dot_rad_per_s", |m, v| m.theta_l_dot_rad_per_s = v),
            ("theta_m_rad", |m, v| m.theta_m_rad = v),
            ("theta_m_dot_rad_per_s", |m, v| m.theta_m_dot_rad_per_s = v),
            ("tau_m_nm", |m, v| m.tau_m_nm = v),
            ("tau_d_nm", |m, v| m.tau_d_nm = v),
            ("tau_l_nm", |m, v| m.tau_l_nm = v),
            ("tau_g_nm", |m, v| m.tau_g_nm = v),
        ],
    );
}

#[test]
fn nan_error_message_names_message_and_field() {
    let mut bytes = encode(&sensor_sample()).unwrap();
    patch_f64(&mut bytes, 1.5, f64::NAN);
    let err = decode::<SensorSample>(&bytes).unwrap_err();
    assert_eq!(
        err.to_string(),
        "SensorSample.tau_s_nm = NaN: must be finite"
    );
}

#[test]
fn unknown_fault_bits_are_rejected() {
    // JointState fixture: faults_active is the byte 0x10, faults_latched 0x41.
    let mut bytes = encode(&joint_state()).unwrap();
    let at = bytes.windows(2).position(|w| w == [0x10, 0x41]).unwrap();
    bytes[at + 1] = 0x7f; // bits 0..=6: all named
    assert!(decode::<JointState>(&bytes).is_ok());
    // Bit 12 has no name: varint 0x80 0x20, one byte longer.
    let mut unknown = bytes.clone();
    unknown.splice(at..at + 1, [0x80, 0x20]);
    assert_eq!(
        decode::<JointState>(&unknown),
        Err(WireError::UnknownFaultBits {
            kind: MessageKind::JointState,
            field: "faults_active",
            bits: 1 << 12
        })
    );
    // And the encoder refuses to send them.
    let msg = JointState {
        faults_latched: protocol::Faults::from_bits_retain(1 << 31),
        ..joint_state()
    };
    assert!(matches!(
        encode(&msg),
        Err(WireError::UnknownFaultBits {
            field: "faults_latched",
            ..
        })
    ));
}

#[test]
fn bad_joint_ids_are_malformed() {
    let bytes = encode(&sensor_sample()).unwrap();
    for bad in [0u8, 33, 255] {
        let mut b = bytes.clone();
        b[2] = bad;
        assert!(
            matches!(
                decode::<SensorSample>(&b),
                Err(WireError::Malformed {
                    kind: MessageKind::SensorSample,
                    ..
                })
            ),
            "joint byte {bad}"
        );
    }
}

#[test]
fn unknown_enum_variants_and_option_tags_are_malformed() {
    // Command variant 3 does not exist.
    let bytes = [FORMAT_VERSION, 4, 0x00, 0x01, 0x05, 0x03];
    assert!(matches!(
        decode::<SupervisorCommand>(&bytes),
        Err(WireError::Malformed { .. })
    ));
    // Option tag 2 is neither None nor Some.
    let bytes = [FORMAT_VERSION, 4, 0x02, 0x01, 0x01, 0x05, 0x00];
    assert!(matches!(
        decode::<SupervisorCommand>(&bytes),
        Err(WireError::Malformed { .. })
    ));
    // A varint longer than a u64 allows.
    let mut bytes = vec![FORMAT_VERSION, 4, 0x00];
    bytes.extend_from_slice(&[0xff; 11]);
    bytes.extend_from_slice(&[0x01, 0x05, 0x00]);
    assert!(matches!(
        decode::<SupervisorCommand>(&bytes),
        Err(WireError::Malformed { .. })
    ));
}

#[test]
fn small_buffers_are_refused_not_overrun() {
    let msg = joint_state();
    let len = encode(&msg).unwrap().len();
    for size in [0, 1, 2, len - 1] {
        let mut buf = vec![0u8; size];
        assert_eq!(
            encode_into(&msg, &mut buf),
            Err(WireError::BufferTooSmall {
                kind: MessageKind::JointState,
                capacity: size
            })
        );
    }
    let mut exact = vec![0u8; len];
    assert_eq!(encode_into(&msg, &mut exact).unwrap().len(), len);
}

#[test]
fn operator_request_with_non_finite_stiffness_is_rejected_by_name() {
    let mut msg = operator_joint_assist();
    if let protocol::OperatorAction::SetExercise(protocol::ExerciseSpec::Joint {
        stiffness_nm_per_rad,
        ..
    }) = &mut msg.action
    {
        *stiffness_nm_per_rad = f64::NAN;
    }
    let err = encode(&msg).unwrap_err().to_string();
    assert!(err.contains("stiffness_nm_per_rad"), "{err}");
}

/// A setpoint's link inertia must be greater than zero (NaN and infinities are refused
/// as for every float, above); absent, it is valid.
#[test]
fn setpoint_with_a_non_positive_inertia_is_rejected_by_field() {
    let good = encode(&setpoint()).unwrap();
    for bad in [0.0, -0.0, -0.5] {
        let mut bytes = good.clone();
        patch_f64(&mut bytes, 1.5, bad);
        let err = decode::<Setpoint>(&bytes).unwrap_err();
        assert!(
            matches!(
                err,
                WireError::NotPositive {
                    kind: MessageKind::Setpoint,
                    field: "link_inertia_kg_m2",
                    ..
                }
            ),
            "{bad}: {err:?}"
        );
        let msg = Setpoint {
            link_inertia_kg_m2: Some(bad),
            ..setpoint()
        };
        assert_eq!(encode(&msg).unwrap_err().to_string(), err.to_string());
    }
    assert_eq!(
        decode::<Setpoint>(&encode(&setpoint_without_derivative()).unwrap()),
        Ok(setpoint_without_derivative())
    );
}

/// A tune request carries weights and a bandwidth: NaN, infinite, zero and negative
/// values are refused by the decoder (and the encoder), each naming its field.
#[test]
fn tune_request_with_bad_values_is_rejected_by_field() {
    let base = protocol::TuneRequest {
        q1: Some(2000.0),
        q2: Some(0.5),
        v_over_w: Some(0.125),
        ..tune_request()
    };
    let good = encode(&base).unwrap();
    for (field, marker) in [("q1", 2000.0), ("q2", 0.5), ("v_over_w", 0.125)] {
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 0.0, -0.0, -1.0] {
            let mut bytes = good.clone();
            patch_f64(&mut bytes, marker, bad);
            let err = decode::<protocol::TuneRequest>(&bytes).unwrap_err();
            let expected = if bad.is_finite() {
                matches!(err, WireError::NotPositive { kind: MessageKind::TuneRequest, field: f, .. } if f == field)
            } else {
                matches!(err, WireError::NonFinite { kind: MessageKind::TuneRequest, field: f, .. } if f == field)
            };
            assert!(expected, "{field} = {bad}: {err:?}");
            assert!(
                err.to_string().contains(&format!("TuneRequest.{field}")),
                "{err}"
            );
            let mut msg = base;
            match field {
                "q1" => msg.q1 = Some(bad),
                "q2" => msg.q2 = Some(bad),
                _ => msg.v_over_w = Some(bad),
            }
            // (Compared as text: a NaN value is not equal to itself.)
            assert_eq!(encode(&msg).unwrap_err().to_string(), err.to_string());
        }
    }
    assert_eq!(
        WireError::NotPositive {
            kind: MessageKind::TuneRequest,
            field: "q2",
            value: -1.0
        }
        .to_string(),
        "TuneRequest.q2 = -1: must be greater than zero"
    );
    // Absent values are no change, and valid.
    let none = protocol::TuneRequest {
        q1: None,
        q2: None,
        v_over_w: None,
        ..tune_request()
    };
    assert!(!none.changes_anything());
    assert_eq!(
        decode::<protocol::TuneRequest>(&encode(&none).unwrap()),
        Ok(none)
    );
}
