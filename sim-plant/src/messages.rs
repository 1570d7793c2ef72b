//! From the plant library's samples to the wire messages the plant process publishes:
//! [`protocol::SensorSample`] for each joint's agent and [`protocol::JointTruth`] for
//! evaluation. Pure field mapping; the caller supplies the identity (joint, sequence
//! number, timestamp, tick).

use protocol::JointId;

use crate::plant;

/// Who a message is from and when: the fields every wire message carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stamp {
    pub joint: JointId,
    /// Per-joint, per-key sequence number, +1 per message.
    pub seq: u64,
    /// The plant process's monotonic clock, nanoseconds since its start: the agent echoes
    /// it, so the plant measures loop latency on one clock.
    pub timestamp_ns: u64,
    /// Plant step index of the sample instant.
    pub tick: u64,
}

/// The agent's view of one joint: `theta_m_dot_rad_per_s` is the encoder velocity
/// (difference of the last two encoder angles over the period), `theta_l_rad` the link
/// encoder's quantised angle.
pub fn sensor_message(stamp: Stamp, sensor: &plant::SensorReading) -> protocol::SensorSample {
    protocol::SensorSample {
        joint: stamp.joint,
        seq: stamp.seq,
        timestamp_ns: stamp.timestamp_ns,
        tick: stamp.tick,
        tau_s_nm: sensor.tau_s_nm,
        theta_m_rad: sensor.theta_m_rad,
        theta_m_dot_rad_per_s: sensor.omega_m_rad_per_s,
        theta_l_rad: sensor.theta_l_rad,
    }
}

/// The exact state of one joint; `tau_m_nm` is the torque applied over the step that
/// ended at this instant (after saturation).
pub fn truth_message(stamp: Stamp, truth: &plant::TrueJointState) -> protocol::JointTruth {
    protocol::JointTruth {
        joint: stamp.joint,
        seq: stamp.seq,
        timestamp_ns: stamp.timestamp_ns,
        tick: stamp.tick,
        tau_s_nm: truth.tau_s_nm,
        theta_l_rad: truth.theta_l_rad,
        theta_l_dot_rad_per_s: truth.omega_l_rad_per_s,
        theta_m_rad: truth.theta_m_rad,
        theta_m_dot_rad_per_s: truth.omega_m_rad_per_s,
        tau_m_nm: truth.tau_m_nm,
        tau_d_nm: truth.tau_d_nm,
        tau_l_nm: truth.tau_l_nm,
        tau_g_nm: truth.tau_g_nm,
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::{Scenario, ScenarioOptions};

    #[test]
    fn messages_carry_the_library_sample_and_encode() {
        let config = protocol::SystemConfig::embedded().unwrap();
        let mut s = Scenario::build("fig8", &config, &ScenarioOptions::default()).unwrap();
        let sample = s.plant.step(&[3.0], 1e-3).unwrap().clone();
        let joint: JointId = "J1".parse().unwrap();
        let stamp = Stamp {
            joint,
            seq: 7,
            timestamp_ns: 123,
            tick: sample.step_index,
        };
        let wire = sensor_message(stamp, &sample.sensors[0]);
        assert_eq!(wire.tau_s_nm, sample.sensors[0].tau_s_nm);
        assert_eq!(
            wire.theta_m_dot_rad_per_s,
            sample.sensors[0].omega_m_rad_per_s
        );
        assert_eq!((wire.seq, wire.tick, wire.timestamp_ns), (7, 1, 123));
        let bytes = protocol::encode(&wire).unwrap();
        assert_eq!(
            protocol::decode::<protocol::SensorSample>(&bytes).unwrap(),
            wire
        );

        let chain = s.plant.actuated_joints()[0];
        let truth = truth_message(stamp, &sample.truth[chain]);
        assert_eq!(truth.tau_m_nm, 3.0);
        assert_eq!(
            truth.theta_l_dot_rad_per_s,
            sample.truth[chain].omega_l_rad_per_s
        );
        let bytes = protocol::encode(&truth).unwrap();
        assert_eq!(
            protocol::decode::<protocol::JointTruth>(&bytes).unwrap(),
            truth
        );
    }
}
