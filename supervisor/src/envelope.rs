//! The per-joint safety envelope: range-of-motion walls and the limits every setpoint
//! passes through before it leaves the supervisor. Pure: angles, speeds and torques in,
//! the clamped setpoint and the limits that acted out.
//!
//! Order, per joint, each step on the result of the one before:
//! 1. walls: past `angle_min + margin` or `angle_max - margin` a stiff spring-damper
//!    pushes back (the damper only against motion into the wall);
//! 2. angle: past the angle limits, no exercise torque may push the joint further out;
//! 3. velocity: beyond the speed limit, no exercise torque may push it faster;
//! 4. magnitude of `tau_s^D = tau_l^D + tau_g`;
//! 5. rate of `tau_s^D` against the previous setpoint.
//!
//! The gravity term is never changed: only the interaction term gives way, except when
//! steps 4-5 must cut into gravity itself (reported as such).

use protocol::EnvelopeConfig;
use serde::Serialize;

/// Which limits acted on one joint's setpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct Limited {
    /// In a range-of-motion wall (the wall torque is acting): information, not a fault.
    pub wall: bool,
    /// Past an angle limit.
    pub angle: bool,
    /// Over the speed limit.
    pub velocity: bool,
    /// `|tau_s^D|` clamped.
    pub torque: bool,
    /// The rate of `tau_s^D` clamped.
    pub rate: bool,
}

impl Limited {
    /// Whether a limit (not just a wall) acted.
    pub fn any_limit(&self) -> bool {
        self.angle || self.velocity || self.torque || self.rate
    }

    /// Names of what acted, for logs and the status view.
    pub fn names(&self) -> Vec<&'static str> {
        let mut names = Vec::new();
        for (on, name) in [
            (self.wall, "wall"),
            (self.angle, "angle"),
            (self.velocity, "velocity"),
            (self.torque, "torque"),
            (self.rate, "rate"),
        ] {
            if on {
                names.push(name);
            }
        }
        names
    }
}

/// The setpoint terms that leave the supervisor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Clamped {
    pub tau_l_d_nm: f64,
    pub tau_g_nm: f64,
    pub limited: Limited,
}

impl Clamped {
    pub fn tau_s_d_nm(&self) -> f64 {
        self.tau_l_d_nm + self.tau_g_nm
    }
}

/// The wall's `tau_l^D` at `q`, `qd` (zero inside the free range).
pub fn wall_torque_nm(envelope: &EnvelopeConfig, q_rad: f64, qd_rad_per_s: f64) -> f64 {
    let upper = envelope.angle_max_rad - envelope.wall_margin_rad;
    let lower = envelope.angle_min_rad + envelope.wall_margin_rad;
    let k = envelope.wall_stiffness_nm_per_rad;
    let c = envelope.wall_damping_nms_per_rad;
    // tau_l^D > 0 makes the exoskeleton push the link toward negative angles.
    if q_rad > upper {
        k * (q_rad - upper) + c * qd_rad_per_s.max(0.0)
    } else if q_rad < lower {
        -(k * (lower - q_rad) + c * (-qd_rad_per_s).max(0.0))
    } else {
        0.0
    }
}

/// Passes one joint's terms through the envelope. `exercise_nm` is the exercise's
/// `tau_l^D` (walls not included), `previous_tau_s_d_nm` the setpoint sent last (`None`
/// for the first), `dt_s` the time since.
pub fn clamp(
    envelope: &EnvelopeConfig,
    exercise_nm: f64,
    tau_g_nm: f64,
    q_rad: f64,
    qd_rad_per_s: f64,
    previous_tau_s_d_nm: Option<f64>,
    dt_s: f64,
) -> Clamped {
    let mut limited = Limited::default();
    let wall = wall_torque_nm(envelope, q_rad, qd_rad_per_s);
    limited.wall = wall != 0.0;
    let mut tau_l = exercise_nm + wall;
    // The exoskeleton's push is -tau_l: past the upper limit it may only push down
    // (tau_l >= 0), past the lower only up.
    if q_rad > envelope.angle_max_rad {
        limited.angle = true;
        tau_l = tau_l.max(0.0);
    } else if q_rad < envelope.angle_min_rad {
        limited.angle = true;
        tau_l = tau_l.min(0.0);
    }
    if qd_rad_per_s > envelope.velocity_max_rad_per_s {
        limited.velocity = true;
        tau_l = tau_l.max(0.0);
    } else if qd_rad_per_s < -envelope.velocity_max_rad_per_s {
        limited.velocity = true;
        tau_l = tau_l.min(0.0);
    }
    let max = envelope.tau_s_d_max_nm;
    let mut tau_s = tau_l + tau_g_nm;
    if tau_s.abs() > max {
        limited.torque = true;
        tau_s = tau_s.clamp(-max, max);
    }
    if let Some(previous) = previous_tau_s_d_nm {
        let step = envelope.tau_s_d_rate_max_nm_per_s * dt_s.max(0.0);
        if (tau_s - previous).abs() > step {
            limited.rate = true;
            tau_s = tau_s.clamp(previous - step, previous + step);
        }
    }
    Clamped {
        tau_l_d_nm: tau_s - tau_g_nm,
        tau_g_nm,
        limited,
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn envelope() -> EnvelopeConfig {
        EnvelopeConfig {
            tau_s_d_max_nm: 80.0,
            tau_s_d_rate_max_nm_per_s: 500.0,
            angle_min_rad: 0.0,
            angle_max_rad: 2.0,
            velocity_max_rad_per_s: 1.0,
            wall_margin_rad: 0.1,
            wall_stiffness_nm_per_rad: 1000.0,
            wall_damping_nms_per_rad: 20.0,
        }
    }

    #[test]
    fn free_range_passes_untouched() {
        let c = clamp(&envelope(), 3.0, 10.0, 1.0, 0.2, Some(13.0), 0.004);
        assert_eq!(c.tau_l_d_nm, 3.0);
        assert_eq!(c.tau_g_nm, 10.0);
        assert_eq!(c.limited, Limited::default());
    }

    #[test]
    fn walls_push_back_and_damp_only_inward_motion() {
        let e = envelope();
        // 0.05 rad into the upper wall, moving in: spring + damper, pushing down.
        let w = wall_torque_nm(&e, 1.95, 0.5);
        assert!((w - (1000.0 * 0.05 + 20.0 * 0.5)).abs() < 1e-9);
        // Moving back out: spring only.
        assert!((wall_torque_nm(&e, 1.95, -0.5) - 50.0).abs() < 1e-9);
        let w = wall_torque_nm(&e, 0.05, -0.5);
        assert!((w + (1000.0 * 0.05 + 20.0 * 0.5)).abs() < 1e-9);
        assert_eq!(wall_torque_nm(&e, 1.0, 5.0), 0.0);
        let c = clamp(&e, 0.0, 0.0, 1.95, 0.0, None, 0.004);
        assert!(c.limited.wall && !c.limited.any_limit());
    }

    #[test]
    fn past_the_limit_nothing_pushes_further_out() {
        let e = envelope();
        // An exercise asking to push up (tau_l^D < 0) beyond the upper limit.
        let c = clamp(&e, -500.0, 5.0, 2.05, 0.0, None, 0.004);
        assert!(c.limited.angle);
        assert!(c.tau_l_d_nm >= 0.0);
        let c = clamp(&e, 500.0, 5.0, -0.05, 0.0, None, 0.004);
        assert!(c.limited.angle && c.tau_l_d_nm <= 0.0);
    }

    #[test]
    fn overspeed_forbids_pushing_faster() {
        let e = envelope();
        let c = clamp(&e, -20.0, 0.0, 1.0, 1.5, None, 0.004);
        assert!(c.limited.velocity && c.tau_l_d_nm == 0.0);
        // Braking is allowed.
        let c = clamp(&e, 20.0, 0.0, 1.0, 1.5, None, 0.004);
        assert!(c.limited.velocity && c.tau_l_d_nm == 20.0);
    }

    #[test]
    fn magnitude_and_rate_clamp_the_sum() {
        let e = envelope();
        let c = clamp(&e, 100.0, 10.0, 1.0, 0.0, None, 0.004);
        assert!(c.limited.torque && c.tau_s_d_nm() == 80.0 && c.tau_g_nm == 10.0);
        let c = clamp(&e, 10.0, 10.0, 1.0, 0.0, Some(0.0), 0.004);
        assert!(c.limited.rate);
        assert!((c.tau_s_d_nm() - 2.0).abs() < 1e-12);
    }

    proptest! {
        /// Whatever the exercise asks, the setpoint stays inside the magnitude and rate
        /// limits and the gravity term is passed on unchanged.
        #[test]
        fn output_always_inside_the_envelope(
            exercise in -1e4f64..1e4,
            tau_g in -70.0f64..70.0,
            q in -1.0f64..3.0,
            qd in -3.0f64..3.0,
            previous in -80.0f64..80.0,
        ) {
            let e = envelope();
            let c = clamp(&e, exercise, tau_g, q, qd, Some(previous), 0.004);
            prop_assert!(c.tau_s_d_nm().abs() <= e.tau_s_d_max_nm + 1e-9);
            prop_assert!((c.tau_s_d_nm() - previous).abs() <= 500.0 * 0.004 + 1e-9);
            prop_assert_eq!(c.tau_g_nm, tau_g);
        }
    }
}
