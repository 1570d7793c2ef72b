//! Fixtures and proptest strategies shared by the protocol tests.
#![allow(clippy::unwrap_used, clippy::expect_used)]
#![allow(dead_code)]

use proptest::prelude::*;
use protocol::{
    Command, ContactPoint, Direction, ExerciseSpec, Faults, HandleReference, InteractionSample,
    JointId, JointReference, JointState, JointTruth, LoopTiming, MotorCommand, OperatorAction,
    OperatorRequest, SensorSample, Setpoint, SupervisorCommand, SupervisorTick, TuneRequest,
};

pub fn j(n: u8) -> JointId {
    JointId::new(n).unwrap()
}

pub fn sensor_sample() -> SensorSample {
    SensorSample {
        joint: j(3),
        seq: 300,
        timestamp_ns: 1_000_000_000,
        tick: 1000,
        tau_s_nm: 1.5,
        theta_m_rad: -0.25,
        theta_m_dot_rad_per_s: 2.0,
        theta_l_rad: 0.125,
    }
}

pub fn interaction_sample() -> InteractionSample {
    InteractionSample {
        joint: j(1),
        seq: 300,
        timestamp_ns: 1_000_000_000,
        tick: 1000,
        tau_l_nm: -2.5,
    }
}

pub fn motor_command() -> MotorCommand {
    MotorCommand {
        joint: j(3),
        seq: 299,
        timestamp_ns: 1_000_250_000,
        tau_m_nm: -12.5,
        sensor_seq: 300,
        sensor_tick: 1000,
        sensor_timestamp_ns: 1_000_000_000,
    }
}

pub fn setpoint() -> Setpoint {
    Setpoint {
        joint: j(1),
        seq: 7,
        timestamp_ns: 4_000_000,
        tau_l_d_nm: 20.0,
        tau_g_nm: -3.0,
        tau_s_d_dot_nm_per_s: Some(0.5),
        link_inertia_kg_m2: Some(1.5),
    }
}

pub fn setpoint_without_derivative() -> Setpoint {
    Setpoint {
        tau_s_d_dot_nm_per_s: None,
        link_inertia_kg_m2: None,
        ..setpoint()
    }
}

pub fn supervisor_command() -> SupervisorCommand {
    SupervisorCommand {
        joint: None,
        seq: 1,
        timestamp_ns: 5,
        command: Command::EStop,
    }
}

pub fn supervisor_command_to_joint() -> SupervisorCommand {
    SupervisorCommand {
        joint: Some(j(4)),
        seq: 2,
        timestamp_ns: 6,
        command: Command::ProtectiveStop,
    }
}

pub fn joint_state() -> JointState {
    JointState {
        joint: j(2),
        seq: 10,
        timestamp_ns: 20,
        sensor_seq: 30,
        sensor_tick: 40,
        setpoint_seq: Some(5),
        theta_l_rad: 0.5,
        tau_s_nm: 1.0,
        tau_s_hat_nm: 1.25,
        tau_s_dot_hat_nm_per_s: -2.0,
        tau_lg_hat_nm: 4.0,
        tau_l_d_nm: 8.0,
        tau_g_nm: -1.0,
        tau_m_nm: 16.0,
        faults_active: Faults::MOTOR_TORQUE_LIMITED,
        faults_latched: Faults::STALE_SENSOR | Faults::E_STOP,
        timing: LoopTiming {
            period_jitter_p99_us: 50.0,
            period_jitter_max_us: 250.0,
            late_count: 3,
            missed_count: 1,
        },
    }
}

pub fn joint_truth() -> JointTruth {
    JointTruth {
        joint: j(4),
        seq: 1,
        timestamp_ns: 2,
        tick: 3,
        tau_s_nm: 1.0,
        theta_l_rad: 2.0,
        theta_l_dot_rad_per_s: 0.5,
        theta_m_rad: 1.5,
        theta_m_dot_rad_per_s: -0.5,
        tau_m_nm: 10.0,
        tau_d_nm: -0.25,
        tau_l_nm: 3.0,
        tau_g_nm: 0.0,
    }
}

// ---- proptest strategies ----

pub fn any_joint() -> impl Strategy<Value = JointId> {
    (1..=JointId::MAX).prop_map(j)
}

/// Finite floats of every magnitude, including -0.0, subnormals and the extremes.
pub fn finite() -> impl Strategy<Value = f64> {
    prop_oneof![
        proptest::num::f64::NORMAL
            | proptest::num::f64::SUBNORMAL
            | proptest::num::f64::ZERO
            | proptest::num::f64::NEGATIVE
            | proptest::num::f64::POSITIVE,
        Just(f64::MAX),
        Just(f64::MIN),
        Just(-0.0),
    ]
}

pub fn any_faults() -> impl Strategy<Value = Faults> {
    (0..=Faults::ALL.bits()).prop_map(|bits| Faults::from_bits(bits).unwrap())
}

pub fn any_sensor_sample() -> impl Strategy<Value = SensorSample> {
    (
        any_joint(),
        any::<u64>(),
        any::<u64>(),
        any::<u64>(),
        [finite(), finite(), finite(), finite()],
    )
        .prop_map(|(joint, seq, timestamp_ns, tick, f)| SensorSample {
            joint,
            seq,
            timestamp_ns,
            tick,
            tau_s_nm: f[0],
            theta_m_rad: f[1],
            theta_m_dot_rad_per_s: f[2],
            theta_l_rad: f[3],
        })
}

pub fn any_interaction_sample() -> impl Strategy<Value = InteractionSample> {
    (
        any_joint(),
        any::<u64>(),
        any::<u64>(),
        any::<u64>(),
        finite(),
    )
        .prop_map(
            |(joint, seq, timestamp_ns, tick, tau_l_nm)| InteractionSample {
                joint,
                seq,
                timestamp_ns,
                tick,
                tau_l_nm,
            },
        )
}

pub fn any_motor_command() -> impl Strategy<Value = MotorCommand> {
    (
        any_joint(),
        [
            any::<u64>(),
            any::<u64>(),
            any::<u64>(),
            any::<u64>(),
            any::<u64>(),
        ],
        finite(),
    )
        .prop_map(|(joint, u, tau_m_nm)| MotorCommand {
            joint,
            seq: u[0],
            timestamp_ns: u[1],
            tau_m_nm,
            sensor_seq: u[2],
            sensor_tick: u[3],
            sensor_timestamp_ns: u[4],
        })
}

pub fn any_setpoint() -> impl Strategy<Value = Setpoint> {
    (
        any_joint(),
        any::<u64>(),
        any::<u64>(),
        finite(),
        finite(),
        proptest::option::of(finite()),
        proptest::option::of(1e-6..1e3f64),
    )
        .prop_map(
            |(
                joint,
                seq,
                timestamp_ns,
                tau_l_d_nm,
                tau_g_nm,
                tau_s_d_dot_nm_per_s,
                link_inertia_kg_m2,
            )| Setpoint {
                joint,
                seq,
                timestamp_ns,
                tau_l_d_nm,
                tau_g_nm,
                tau_s_d_dot_nm_per_s,
                link_inertia_kg_m2,
            },
        )
}

pub fn any_command() -> impl Strategy<Value = Command> {
    prop_oneof![
        Just(Command::EStop),
        Just(Command::Reset),
        Just(Command::ProtectiveStop)
    ]
}

pub fn any_supervisor_command() -> impl Strategy<Value = SupervisorCommand> {
    (
        proptest::option::of(any_joint()),
        any::<u64>(),
        any::<u64>(),
        any_command(),
    )
        .prop_map(|(joint, seq, timestamp_ns, command)| SupervisorCommand {
            joint,
            seq,
            timestamp_ns,
            command,
        })
}

pub fn any_joint_state() -> impl Strategy<Value = JointState> {
    (
        any_joint(),
        [any::<u64>(), any::<u64>(), any::<u64>(), any::<u64>()],
        proptest::option::of(any::<u64>()),
        proptest::collection::vec(finite(), 10),
        any_faults(),
        any_faults(),
        any::<u64>(),
        any::<u64>(),
    )
        .prop_map(
            |(joint, u, setpoint_seq, f, faults_active, faults_latched, late, missed)| JointState {
                joint,
                seq: u[0],
                timestamp_ns: u[1],
                sensor_seq: u[2],
                sensor_tick: u[3],
                setpoint_seq,
                theta_l_rad: f[0],
                tau_s_nm: f[1],
                tau_s_hat_nm: f[2],
                tau_s_dot_hat_nm_per_s: f[3],
                tau_lg_hat_nm: f[4],
                tau_l_d_nm: f[5],
                tau_g_nm: f[6],
                tau_m_nm: f[7],
                faults_active,
                faults_latched,
                timing: LoopTiming {
                    period_jitter_p99_us: f[8],
                    period_jitter_max_us: f[9],
                    late_count: late,
                    missed_count: missed,
                },
            },
        )
}

pub fn any_joint_truth() -> impl Strategy<Value = JointTruth> {
    (
        any_joint(),
        [any::<u64>(), any::<u64>(), any::<u64>()],
        proptest::collection::vec(finite(), 9),
    )
        .prop_map(|(joint, u, f)| JointTruth {
            joint,
            seq: u[0],
            timestamp_ns: u[1],
            tick: u[2],
            tau_s_nm: f[0],
            theta_l_rad: f[1],
            theta_l_dot_rad_per_s: f[2],
            theta_m_rad: f[3],
            theta_m_dot_rad_per_s: f[4],
            tau_m_nm: f[5],
            tau_d_nm: f[6],
            tau_l_nm: f[7],
            tau_g_nm: f[8],
        })
}

pub fn supervisor_tick() -> SupervisorTick {
    SupervisorTick {
        seq: 3,
        timestamp_ns: 7,
        tick: 300,
    }
}

pub fn operator_estop() -> OperatorRequest {
    OperatorRequest {
        seq: 1,
        timestamp_ns: 2,
        action: OperatorAction::EStop,
    }
}

pub fn operator_joint_assist() -> OperatorRequest {
    OperatorRequest {
        seq: 4,
        timestamp_ns: 5,
        action: OperatorAction::SetExercise(ExerciseSpec::Joint {
            direction: Direction::Resist,
            stiffness_nm_per_rad: 1.5,
            damping_nms_per_rad: 2.0,
            reference: JointReference {
                joint: Some(j(2)),
                amplitude_rad: 0.125,
                frequency_hz: -0.25,
            },
        }),
    }
}

pub fn any_supervisor_tick() -> impl Strategy<Value = SupervisorTick> {
    (any::<u64>(), any::<u64>(), any::<u64>()).prop_map(|(seq, timestamp_ns, tick)| {
        SupervisorTick {
            seq,
            timestamp_ns,
            tick,
        }
    })
}

pub fn any_direction() -> impl Strategy<Value = Direction> {
    prop_oneof![Just(Direction::Assist), Just(Direction::Resist)]
}

pub fn any_exercise() -> impl Strategy<Value = ExerciseSpec> {
    prop_oneof![
        Just(ExerciseSpec::Transparent),
        (
            any_direction(),
            finite(),
            finite(),
            proptest::option::of(any_joint()),
            finite(),
            finite()
        )
            .prop_map(|(direction, k, c, joint, a, f)| ExerciseSpec::Joint {
                direction,
                stiffness_nm_per_rad: k,
                damping_nms_per_rad: c,
                reference: JointReference {
                    joint,
                    amplitude_rad: a,
                    frequency_hz: f,
                },
            }),
        (
            any_direction(),
            finite(),
            finite(),
            [finite(), finite(), finite()],
            finite(),
            finite()
        )
            .prop_map(|(direction, k, c, axis, a, f)| ExerciseSpec::Handle {
                direction,
                stiffness_n_per_m: k,
                damping_ns_per_m: c,
                reference: HandleReference {
                    axis,
                    amplitude_m: a,
                    frequency_hz: f,
                },
            }),
        (
            proptest::sample::select(ContactPoint::ALL.to_vec()),
            any_direction(),
            finite(),
            finite(),
            [finite(), finite(), finite()],
            finite(),
            finite()
        )
            .prop_map(|(point, direction, k, c, axis, a, f)| ExerciseSpec::Point {
                point,
                direction,
                stiffness_n_per_m: k,
                damping_ns_per_m: c,
                reference: HandleReference {
                    axis,
                    amplitude_m: a,
                    frequency_hz: f,
                },
            }),
    ]
}

pub fn any_operator_request() -> impl Strategy<Value = OperatorRequest> {
    (
        any::<u64>(),
        any::<u64>(),
        prop_oneof![
            Just(OperatorAction::EStop),
            Just(OperatorAction::Reset),
            Just(OperatorAction::ProtectiveStop),
            any_exercise().prop_map(OperatorAction::SetExercise),
        ],
    )
        .prop_map(|(seq, timestamp_ns, action)| OperatorRequest {
            seq,
            timestamp_ns,
            action,
        })
}

pub fn tune_request() -> TuneRequest {
    TuneRequest {
        seq: 3,
        timestamp_ns: 1_000_000_000,
        joint: j(1),
        q1: Some(2000.0),
        q2: None,
        v_over_w: Some(0.125),
    }
}

/// Positive finite values (what a tune request may carry).
pub fn positive() -> impl Strategy<Value = f64> {
    prop_oneof![
        proptest::num::f64::POSITIVE | proptest::num::f64::NORMAL,
        Just(f64::MAX),
        Just(f64::MIN_POSITIVE),
        Just(5e-324),
    ]
    .prop_filter("positive and finite", |v| v.is_finite() && *v > 0.0)
}

pub fn any_tune_request() -> impl Strategy<Value = TuneRequest> {
    (
        any::<u64>(),
        any::<u64>(),
        any_joint(),
        proptest::option::of(positive()),
        proptest::option::of(positive()),
        proptest::option::of(positive()),
    )
        .prop_map(|(seq, timestamp_ns, joint, q1, q2, v_over_w)| TuneRequest {
            seq,
            timestamp_ns,
            joint,
            q1,
            q2,
            v_over_w,
        })
}
