//! The test rig's handle force sensor, as the interaction torque about the joint's axis:
//! the true `tau_l` plus the sensor's own noise, from its own random stream (apart from
//! the plant's, so adding the sensor changes nothing else in a run). It is what the
//! paper's outer interaction-torque loop reads; `sim-plant run` publishes it on
//! `<prefix>/<joint>/interaction` for the rig scenarios, over Zenoh or in memory alike,
//! so the two stay bit-identical in lockstep.

use protocol::validate::{self, ValueError};

use crate::rng::Gaussian;

/// ASSUMED: the handle force/torque sensor's noise as a joint torque (about 0.5 N rms
/// at a 0.3 m lever arm; the paper quotes none).
pub const HANDLE_SENSOR_NOISE_NM: f64 = 0.15;

/// Mixed into the run's seed so the sensor's noise is its own stream ("HANDLE").
const SEED_SALT: u64 = 0x4841_4e44_4c45;

/// One joint's handle sensor.
#[derive(Debug, Clone)]
pub struct HandleSensor {
    noise_nm: f64,
    noise: Gaussian,
}

impl HandleSensor {
    /// A sensor with `noise_nm` rms noise, its stream derived from the run's `seed`.
    pub fn new(noise_nm: f64, seed: u64) -> Result<Self, ValueError> {
        Ok(Self {
            noise_nm: validate::non_negative("handle_sensor_noise_nm", noise_nm)?,
            noise: Gaussian::new(seed ^ SEED_SALT),
        })
    }

    /// The reading for a true interaction torque (one call per sample).
    pub fn measure(&mut self, tau_l_nm: f64) -> f64 {
        tau_l_nm + self.noise_nm * self.noise.next_standard()
    }

    pub fn noise_nm(&self) -> f64 {
        self.noise_nm
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn readings_scatter_around_the_truth_by_the_stated_noise() {
        let mut sensor = HandleSensor::new(HANDLE_SENSOR_NOISE_NM, 7).unwrap();
        let n = 20_000;
        let errors: Vec<f64> = (0..n).map(|_| sensor.measure(3.0) - 3.0).collect();
        let mean = errors.iter().sum::<f64>() / n as f64;
        let rms = (errors.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt();
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!(
            (rms / HANDLE_SENSOR_NOISE_NM - 1.0).abs() < 0.03,
            "rms {rms}"
        );
        // Same seed, same stream.
        let mut a = HandleSensor::new(0.15, 3).unwrap();
        let mut b = HandleSensor::new(0.15, 3).unwrap();
        assert_eq!(a.measure(1.0).to_bits(), b.measure(1.0).to_bits());
        assert!(HandleSensor::new(-0.1, 1).is_err());
        assert_eq!(HandleSensor::new(0.0, 1).unwrap().measure(2.5), 2.5);
    }
}
