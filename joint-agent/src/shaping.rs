//! The paper's three ways to set a joint's desired sensor torque (section III), as pure
//! functions of the setpoint terms and the measurements:
//!
//! - `simple`: `tau_s^D = tau_l^D + tau_g`, enough for rehabilitation's slow motions;
//! - `acceleration`: `tau_s^D = tau_l^D + tau_g - Jl thl''`, which also cancels the link's
//!   own inertia (the user no longer feels it), with `thl''` estimated from the link
//!   encoder by [`LinkAccelerationEstimator`];
//! - `interaction-loop`: `tau_s^D = tau_l^D + tau_g + k_tau_l (tau_l^D - tau_l)`, an outer
//!   loop on a measured interaction torque (a handle force sensor, which the test rig has).
//!
//! From the link equation `Jl thl'' = tau_l + tau_g - T` with `T ~ tau_s`: the user feels
//! `tau_l = tau_s - tau_g + Jl thl''`, so with `simple` the interaction torque is off by
//! the link's inertial torque `Jl thl''`; `acceleration` removes it as well as `thl''` is
//! known; the loop removes what the sensor sees, to the extent of its gain.

use protocol::validate::{self, ValueError};

/// Which of the three a joint uses (configured per joint: `[joints.J1] shaping`).
pub use protocol::config::Shaping;

/// `tau_s^D` from the setpoint terms and what the measurements say; a measurement the
/// shaping needs that is not finite (or not there: pass NaN) falls back to `simple` for
/// this step, so the setpoint never becomes NaN.
pub fn tau_s_d_nm(
    shaping: Shaping,
    tau_l_d_nm: f64,
    tau_g_nm: f64,
    link_acceleration_rad_per_s2: f64,
    tau_l_measured_nm: f64,
) -> f64 {
    let simple = tau_l_d_nm + tau_g_nm;
    match shaping {
        Shaping::Simple => simple,
        Shaping::Acceleration { jl_kg_m2 } if link_acceleration_rad_per_s2.is_finite() => {
            simple - jl_kg_m2 * link_acceleration_rad_per_s2
        }
        Shaping::InteractionLoop { k_tau_l } if tau_l_measured_nm.is_finite() => {
            simple + k_tau_l * (tau_l_d_nm - tau_l_measured_nm)
        }
        _ => simple,
    }
}

/// The estimator's default bandwidth: at 20 Hz the 12.6 urad quantisation already
/// dominates a 0.15 Hz, +-1 rad motion's acceleration error (test below); 10 Hz keeps the
/// lag of a person's motion (below 2 Hz) small.
pub const DEFAULT_BANDWIDTH_HZ: f64 = 10.0;

/// Link acceleration from a quantised link angle sampled every period: a critically
/// damped second-order tracking filter (a "state variable filter") whose states are the
/// angle, velocity and acceleration estimates. Double differencing a 12.6 urad encoder at
/// 1 kHz would give +-25 rad/s^2 of quantisation noise; the filter's bandwidth trades that
/// for lag. Allocation-free; the time step is passed in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkAccelerationEstimator {
    bandwidth_rad_per_s: f64,
    angle_rad: f64,
    velocity_rad_per_s: f64,
    acceleration_rad_per_s2: f64,
    initialised: bool,
}

impl LinkAccelerationEstimator {
    pub fn new(bandwidth_hz: f64) -> Result<Self, ValueError> {
        let b = validate::positive("bandwidth_hz", bandwidth_hz)?;
        Ok(Self {
            bandwidth_rad_per_s: std::f64::consts::TAU * b,
            angle_rad: 0.0,
            velocity_rad_per_s: 0.0,
            acceleration_rad_per_s2: 0.0,
            initialised: false,
        })
    }

    /// One sample; returns the acceleration estimate.
    pub fn update(&mut self, theta_l_rad: f64, period_s: f64) -> f64 {
        if !(theta_l_rad.is_finite() && period_s.is_finite() && period_s > 0.0) {
            return self.acceleration_rad_per_s2;
        }
        if !self.initialised {
            self.angle_rad = theta_l_rad;
            self.initialised = true;
            return 0.0;
        }
        // Third-order tracking loop with all poles at -w: e = theta - angle,
        // acc' = w^3 e, vel' = acc + 3 w^2 e, angle' = vel + 3 w e (semi-implicit Euler,
        // sub-stepped so w h stays small).
        let w = self.bandwidth_rad_per_s;
        let steps = ((w * period_s / 0.05).ceil() as usize).clamp(1, 64);
        let h = period_s / steps as f64;
        for _ in 0..steps {
            let e = theta_l_rad - self.angle_rad;
            self.acceleration_rad_per_s2 += h * w * w * w * e;
            self.velocity_rad_per_s += h * (self.acceleration_rad_per_s2 + 3.0 * w * w * e);
            self.angle_rad += h * (self.velocity_rad_per_s + 3.0 * w * e);
        }
        self.acceleration_rad_per_s2
    }

    pub fn acceleration_rad_per_s2(&self) -> f64 {
        self.acceleration_rad_per_s2
    }

    /// The filter's state `(angle, velocity, acceleration, initialised)`, for the black
    /// box's checkpoints.
    pub fn state(&self) -> (f64, f64, f64, bool) {
        (
            self.angle_rad,
            self.velocity_rad_per_s,
            self.acceleration_rad_per_s2,
            self.initialised,
        )
    }

    /// Puts a [`LinkAccelerationEstimator::state`] back (the bandwidth stays).
    pub fn restore(&mut self, state: (f64, f64, f64, bool)) {
        (
            self.angle_rad,
            self.velocity_rad_per_s,
            self.acceleration_rad_per_s2,
            self.initialised,
        ) = state;
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_three_ways_differ_only_by_their_corrections() {
        let s = tau_s_d_nm(Shaping::Simple, 2.0, 5.0, 3.0, 1.0);
        assert_eq!(s, 7.0);
        let acc = Shaping::Acceleration { jl_kg_m2: 0.7 };
        let a = tau_s_d_nm(acc, 2.0, 5.0, 3.0, 1.0);
        assert!((a - (7.0 - 2.1)).abs() < 1e-12);
        let lp = Shaping::InteractionLoop { k_tau_l: 0.5 };
        let l = tau_s_d_nm(lp, 2.0, 5.0, 3.0, 1.0);
        assert!((l - 7.5).abs() < 1e-12);
        // A missing measurement falls back to the simple law, never to NaN.
        assert_eq!(tau_s_d_nm(acc, 2.0, 5.0, f64::NAN, 1.0), 7.0);
        assert_eq!(tau_s_d_nm(lp, 2.0, 5.0, 3.0, f64::NAN), 7.0);
        assert!(Shaping::Acceleration { jl_kg_m2: -1.0 }.validate().is_err());
        assert!(
            Shaping::InteractionLoop { k_tau_l: f64::NAN }
                .validate()
                .is_err()
        );
    }

    /// On a quantised sine at 0.15 Hz over +-1 rad (the Fig. 8 user), the estimate
    /// follows the true acceleration within a few percent of its amplitude.
    #[test]
    fn link_acceleration_follows_a_quantised_sine() {
        let step = std::f64::consts::TAU / 500_000.0;
        let (a, f) = (1.0, 0.15);
        let w = std::f64::consts::TAU * f;
        let mut est = LinkAccelerationEstimator::new(DEFAULT_BANDWIDTH_HZ).unwrap();
        let mut worst: f64 = 0.0;
        for n in 0..20_000 {
            let t = n as f64 * 1e-3;
            let theta = (a * (w * t).sin() / step).floor() * step;
            let got = est.update(theta, 1e-3);
            if t > 2.0 {
                let want = -a * w * w * (w * t).sin();
                worst = worst.max((got - want).abs());
            }
        }
        assert!(worst < 0.1 * a * w * w + 0.05, "worst {worst} rad/s^2");
    }
}
