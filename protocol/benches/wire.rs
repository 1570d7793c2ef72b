//! Costs of the wire format on the control path: encoding and decoding the loop's two
//! messages (the plant's sensor sample, the agent's motor command) and the agent's state
//! report, as each process does once per period per joint. `cargo bench -p protocol`.

// A benchmark that cannot set up has nothing to measure: failing loudly is right.
#![allow(clippy::expect_used)]

use divan::black_box;
use protocol::agent_to_supervisor::JointState;
use protocol::{Encoder, Faults, JointId, LoopTiming, MotorCommand, SensorSample};

fn main() {
    divan::main();
}

fn joint() -> JointId {
    JointId::new(1).expect("J1")
}

fn sensor(i: u64) -> SensorSample {
    SensorSample {
        joint: joint(),
        seq: 5_000 + i,
        timestamp_ns: 5_000_123_456 + i * 1_000_000,
        tick: 5_000 + i,
        tau_s_nm: 12.345 + (i % 100) as f64 * 0.01,
        theta_m_rad: 0.1234,
        theta_m_dot_rad_per_s: 0.5,
        theta_l_rad: 0.1,
    }
}

fn command(i: u64) -> MotorCommand {
    MotorCommand {
        joint: joint(),
        seq: 5_000 + i,
        timestamp_ns: 5_000_234_567 + i * 1_000_000,
        tau_m_nm: -23.4 + (i % 100) as f64 * 0.01,
        sensor_seq: 5_000 + i,
        sensor_tick: 5_000 + i,
        sensor_timestamp_ns: 5_000_123_456 + i * 1_000_000,
    }
}

fn state(i: u64) -> JointState {
    JointState {
        joint: joint(),
        seq: i,
        timestamp_ns: 5_000_234_567,
        sensor_seq: 5_000 + i,
        sensor_tick: 5_000 + i,
        setpoint_seq: Some(1_250),
        theta_l_rad: 0.1,
        tau_s_nm: 12.3,
        tau_s_hat_nm: 12.2,
        tau_s_dot_hat_nm_per_s: 3.0,
        tau_lg_hat_nm: -1.5,
        tau_l_d_nm: 0.0,
        tau_g_nm: 12.0,
        tau_m_nm: -23.4,
        faults_active: Faults::NONE,
        faults_latched: Faults::NONE,
        timing: LoopTiming::default(),
    }
}

/// Encoding into the loop's reusable buffer (no allocation), as the processes do.
#[divan::bench]
fn encode_sensor_sample(bencher: divan::Bencher) {
    let mut encoder = Encoder::new();
    let mut i = 0u64;
    bencher.bench_local(move || {
        i = i.wrapping_add(1);
        black_box(encoder.encode(black_box(&sensor(i))).map(|b| b.len()))
    });
}

#[divan::bench]
fn decode_sensor_sample(bencher: divan::Bencher) {
    let bytes = protocol::encode(&sensor(1)).expect("encode");
    bencher.bench_local(|| black_box(protocol::decode::<SensorSample>(black_box(&bytes))));
}

#[divan::bench]
fn encode_motor_command(bencher: divan::Bencher) {
    let mut encoder = Encoder::new();
    let mut i = 0u64;
    bencher.bench_local(move || {
        i = i.wrapping_add(1);
        black_box(encoder.encode(black_box(&command(i))).map(|b| b.len()))
    });
}

#[divan::bench]
fn decode_motor_command(bencher: divan::Bencher) {
    let bytes = protocol::encode(&command(1)).expect("encode");
    bencher.bench_local(|| black_box(protocol::decode::<MotorCommand>(black_box(&bytes))));
}

#[divan::bench]
fn encode_joint_state(bencher: divan::Bencher) {
    let mut encoder = Encoder::new();
    let mut i = 0u64;
    bencher.bench_local(move || {
        i = i.wrapping_add(1);
        black_box(encoder.encode(black_box(&state(i))).map(|b| b.len()))
    });
}

#[divan::bench]
fn decode_joint_state(bencher: divan::Bencher) {
    let bytes = protocol::encode(&state(1)).expect("encode");
    bencher.bench_local(|| black_box(protocol::decode::<JointState>(black_box(&bytes))));
}
