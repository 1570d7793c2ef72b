//! The environment and the user, scripted per joint: what acts on each link, evaluated at
//! time `t` with the link's current state.
//!
//! A script either applies a torque `tau_l` to the link ([`LinkScript::Free`],
//! [`LinkScript::Torque`], [`LinkScript::Grip`], [`LinkScript::RampGrip`]) or imposes the link's motion
//! ([`LinkScript::Clamped`], [`LinkScript::Prescribed`]); then the plant computes the
//! `tau_l` the environment must supply from the link equation, so the motor side still
//! sees the spring.

use protocol::validate::{self, ValueError};
use serde::{Deserialize, Serialize};
use std::f64::consts::TAU;

/// A scalar function of time. Its unit is that of where it is used (Nm for a link
/// torque, a dimensionless scale for a contact force).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "snake_case")]
pub enum Profile {
    Zero,
    Constant {
        value: f64,
    },
    /// `before` until `time_s`, `after` from then on.
    Step {
        time_s: f64,
        before: f64,
        after: f64,
    },
    /// `amplitude` on `[start_s, start_s + duration_s)`, zero elsewhere.
    Pulse {
        start_s: f64,
        duration_s: f64,
        amplitude: f64,
    },
    /// `offset + amplitude * sin(2 pi frequency_hz t + phase_rad)`.
    Sine {
        amplitude: f64,
        frequency_hz: f64,
        phase_rad: f64,
        offset: f64,
    },
}

impl Profile {
    pub fn value_at(&self, time_s: f64) -> f64 {
        match *self {
            Profile::Zero => 0.0,
            Profile::Constant { value } => value,
            Profile::Step {
                time_s: step_s,
                before,
                after,
            } => {
                if time_s < step_s {
                    before
                } else {
                    after
                }
            }
            Profile::Pulse {
                start_s,
                duration_s,
                amplitude,
            } => {
                if time_s >= start_s && time_s < start_s + duration_s {
                    amplitude
                } else {
                    0.0
                }
            }
            Profile::Sine {
                amplitude,
                frequency_hz,
                phase_rad,
                offset,
            } => offset + amplitude * (TAU * frequency_hz * time_s + phase_rad).sin(),
        }
    }

    pub fn validate(&self) -> Result<(), ValueError> {
        match *self {
            Profile::Zero => Ok(()),
            Profile::Constant { value } => validate::finite("profile.value", value).map(drop),
            Profile::Step {
                time_s,
                before,
                after,
            } => {
                validate::finite("profile.time_s", time_s)?;
                validate::finite("profile.before", before)?;
                validate::finite("profile.after", after).map(drop)
            }
            Profile::Pulse {
                start_s,
                duration_s,
                amplitude,
            } => {
                validate::finite("profile.start_s", start_s)?;
                validate::non_negative("profile.duration_s", duration_s)?;
                validate::finite("profile.amplitude", amplitude).map(drop)
            }
            Profile::Sine {
                amplitude,
                frequency_hz,
                phase_rad,
                offset,
            } => {
                validate::finite("profile.amplitude", amplitude)?;
                validate::non_negative("profile.frequency_hz", frequency_hz)?;
                validate::finite("profile.phase_rad", phase_rad)?;
                validate::finite("profile.offset", offset).map(drop)
            }
        }
    }
}

/// A link angle imposed as a function of time, with its exact derivatives.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "snake_case")]
pub enum Motion {
    /// `offset_rad + amplitude_rad * sin(2 pi frequency_hz t)`.
    Sine {
        amplitude_rad: f64,
        frequency_hz: f64,
        offset_rad: f64,
    },
}

/// Angle, velocity and acceleration of an imposed or reference motion at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Kinematics {
    pub theta_rad: f64,
    pub omega_rad_per_s: f64,
    pub alpha_rad_per_s2: f64,
}

impl Motion {
    /// The paper's Fig. 7 motion: `thl = 20 sin(2 pi t)` deg.
    pub fn fig7() -> Self {
        Motion::Sine {
            amplitude_rad: 20f64.to_radians(),
            frequency_hz: 1.0,
            offset_rad: 0.0,
        }
    }

    pub fn at(&self, time_s: f64) -> Kinematics {
        match *self {
            Motion::Sine {
                amplitude_rad,
                frequency_hz,
                offset_rad,
            } => {
                let w = TAU * frequency_hz;
                let (s, c) = (w * time_s).sin_cos();
                Kinematics {
                    theta_rad: offset_rad + amplitude_rad * s,
                    omega_rad_per_s: amplitude_rad * w * c,
                    alpha_rad_per_s2: -amplitude_rad * w * w * s,
                }
            }
        }
    }

    pub fn validate(&self) -> Result<(), ValueError> {
        match *self {
            Motion::Sine {
                amplitude_rad,
                frequency_hz,
                offset_rad,
            } => {
                validate::finite("motion.amplitude_rad", amplitude_rad)?;
                validate::non_negative("motion.frequency_hz", frequency_hz)?;
                validate::finite("motion.offset_rad", offset_rad).map(drop)
            }
        }
    }
}

/// A person holding the handle and moving it along a reference, through the compliance
/// of their grip and arm: `tau_l = k (theta_ref - thl) + c (theta_ref' - thl')`.
///
/// The reference is `offset + A e(t) sin(2 pi f t)`, with `e` a smoothstep from 0 to 1
/// over `ramp_s` so the hand starts from rest instead of with a velocity jump.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HumanGrip {
    pub amplitude_rad: f64,
    pub frequency_hz: f64,
    pub offset_rad: f64,
    pub ramp_s: f64,
    pub stiffness_nm_per_rad: f64,
    pub damping_nms_per_rad: f64,
}

impl HumanGrip {
    /// The Fig. 8-like user. ALL ASSUMED, the paper gives none of them:
    /// - +-60 deg, as in the paper;
    /// - 0.15 Hz: the paper gives no rate; at 0.15 Hz the peak hand speed (0.99 rad/s)
    ///   stays just under AG1's 10 rpm (1.05 rad/s) output speed limit, which 0.2 Hz
    ///   (1.32 rad/s) would exceed;
    /// - 2 s ramp-in;
    /// - grip stiffness 300 Nm/rad and damping 10 Nm s/rad: a firm hold, mid-range of the
    ///   200-500 Nm/rad human-grip figure; damping ratio about 0.34 on the 0.7 kg m^2 rig.
    pub fn fig8() -> Self {
        Self {
            amplitude_rad: 60f64.to_radians(),
            frequency_hz: 0.15,
            offset_rad: 0.0,
            ramp_s: 2.0,
            stiffness_nm_per_rad: 300.0,
            damping_nms_per_rad: 10.0,
        }
    }

    /// The hand's reference angle and velocity (acceleration included for completeness).
    pub fn reference_at(&self, time_s: f64) -> Kinematics {
        let (e, de, dde) = smoothstep(time_s, self.ramp_s);
        let w = TAU * self.frequency_hz;
        let (s, c) = (w * time_s).sin_cos();
        let a = self.amplitude_rad;
        Kinematics {
            theta_rad: self.offset_rad + a * e * s,
            omega_rad_per_s: a * (de * s + e * w * c),
            alpha_rad_per_s2: a * (dde * s + 2.0 * de * w * c - e * w * w * s),
        }
    }

    /// The torque the hand applies to a link at `theta_l_rad`, `omega_l_rad_per_s`.
    pub fn torque_nm(&self, time_s: f64, theta_l_rad: f64, omega_l_rad_per_s: f64) -> f64 {
        grip_torque_nm(
            self.stiffness_nm_per_rad,
            self.damping_nms_per_rad,
            &self.reference_at(time_s),
            theta_l_rad,
            omega_l_rad_per_s,
        )
    }

    pub fn validate(&self) -> Result<(), ValueError> {
        validate::finite("grip.amplitude_rad", self.amplitude_rad)?;
        validate::non_negative("grip.frequency_hz", self.frequency_hz)?;
        validate::finite("grip.offset_rad", self.offset_rad)?;
        validate::non_negative("grip.ramp_s", self.ramp_s)?;
        validate::non_negative("grip.stiffness_nm_per_rad", self.stiffness_nm_per_rad)?;
        validate::non_negative("grip.damping_nms_per_rad", self.damping_nms_per_rad)?;
        Ok(())
    }
}

/// A person pushing the link from one angle to another through the same compliant grip
/// as [`HumanGrip`], then holding it there: the reference rests at `from_rad` until
/// `start_s`, moves to `to_rad` along a smoothstep over `ramp_s` (starting and ending at
/// rest), and stays at `to_rad`. Used to push a joint into its range-of-motion wall.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RampGrip {
    pub from_rad: f64,
    pub to_rad: f64,
    pub start_s: f64,
    pub ramp_s: f64,
    pub stiffness_nm_per_rad: f64,
    pub damping_nms_per_rad: f64,
}

impl RampGrip {
    /// The hand's reference angle, velocity and acceleration.
    pub fn reference_at(&self, time_s: f64) -> Kinematics {
        let span_rad = self.to_rad - self.from_rad;
        let (e, de, dde) = if time_s < self.start_s {
            (0.0, 0.0, 0.0)
        } else {
            smoothstep(time_s - self.start_s, self.ramp_s)
        };
        Kinematics {
            theta_rad: self.from_rad + span_rad * e,
            omega_rad_per_s: span_rad * de,
            alpha_rad_per_s2: span_rad * dde,
        }
    }

    /// The torque the hand applies to a link at `theta_l_rad`, `omega_l_rad_per_s`.
    pub fn torque_nm(&self, time_s: f64, theta_l_rad: f64, omega_l_rad_per_s: f64) -> f64 {
        grip_torque_nm(
            self.stiffness_nm_per_rad,
            self.damping_nms_per_rad,
            &self.reference_at(time_s),
            theta_l_rad,
            omega_l_rad_per_s,
        )
    }

    pub fn validate(&self) -> Result<(), ValueError> {
        validate::finite("ramp_grip.from_rad", self.from_rad)?;
        validate::finite("ramp_grip.to_rad", self.to_rad)?;
        validate::finite("ramp_grip.start_s", self.start_s)?;
        validate::non_negative("ramp_grip.ramp_s", self.ramp_s)?;
        validate::non_negative("ramp_grip.stiffness_nm_per_rad", self.stiffness_nm_per_rad)?;
        validate::non_negative("ramp_grip.damping_nms_per_rad", self.damping_nms_per_rad)?;
        Ok(())
    }
}

/// A compliant grip's torque towards its reference: `k (ref - thl) + c (ref' - thl')`.
fn grip_torque_nm(
    stiffness_nm_per_rad: f64,
    damping_nms_per_rad: f64,
    reference: &Kinematics,
    theta_l_rad: f64,
    omega_l_rad_per_s: f64,
) -> f64 {
    stiffness_nm_per_rad * (reference.theta_rad - theta_l_rad)
        + damping_nms_per_rad * (reference.omega_rad_per_s - omega_l_rad_per_s)
}

/// `3s^2 - 2s^3` of `s = t / ramp` clamped to [0, 1], with its first two time derivatives.
fn smoothstep(time_s: f64, ramp_s: f64) -> (f64, f64, f64) {
    if ramp_s <= 0.0 || time_s >= ramp_s {
        return (1.0, 0.0, 0.0);
    }
    if time_s <= 0.0 {
        return (0.0, 0.0, 0.0);
    }
    let s = time_s / ramp_s;
    (
        s * s * (3.0 - 2.0 * s),
        6.0 * s * (1.0 - s) / ramp_s,
        (6.0 - 12.0 * s) / (ramp_s * ramp_s),
    )
}

/// What acts on one link.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "snake_case")]
pub enum LinkScript {
    /// Nothing touches the link: `tau_l = 0`.
    #[default]
    Free,
    /// The link is held at `theta_l_rad`; the clamp supplies whatever torque that takes.
    Clamped { theta_l_rad: f64 },
    /// The link follows `motion` exactly (angle, velocity and acceleration imposed); the
    /// environment supplies whatever torque that takes.
    Prescribed(Motion),
    /// A torque on the link, in Nm, as a function of time.
    Torque(Profile),
    /// A person moving the link through a compliant grip.
    Grip(HumanGrip),
    /// A person pushing the link from one angle to another through a compliant grip.
    RampGrip(RampGrip),
}

/// What a script asks of the plant at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum LinkAction {
    Torque(f64),
    Impose(Kinematics),
}

impl LinkScript {
    pub(crate) fn action(
        &self,
        time_s: f64,
        theta_l_rad: f64,
        omega_l_rad_per_s: f64,
    ) -> LinkAction {
        match self {
            LinkScript::Free => LinkAction::Torque(0.0),
            LinkScript::Clamped { theta_l_rad } => LinkAction::Impose(Kinematics {
                theta_rad: *theta_l_rad,
                omega_rad_per_s: 0.0,
                alpha_rad_per_s2: 0.0,
            }),
            LinkScript::Prescribed(motion) => LinkAction::Impose(motion.at(time_s)),
            LinkScript::Torque(profile) => LinkAction::Torque(profile.value_at(time_s)),
            LinkScript::Grip(grip) => {
                LinkAction::Torque(grip.torque_nm(time_s, theta_l_rad, omega_l_rad_per_s))
            }
            LinkScript::RampGrip(grip) => {
                LinkAction::Torque(grip.torque_nm(time_s, theta_l_rad, omega_l_rad_per_s))
            }
        }
    }

    /// The imposed motion at `time_s`, if this script imposes one.
    pub fn imposed_at(&self, time_s: f64) -> Option<Kinematics> {
        match self.action(time_s, 0.0, 0.0) {
            LinkAction::Impose(k) => Some(k),
            LinkAction::Torque(_) => None,
        }
    }

    pub fn validate(&self) -> Result<(), ValueError> {
        match self {
            LinkScript::Free => Ok(()),
            LinkScript::Clamped { theta_l_rad } => {
                validate::finite("clamped.theta_l_rad", *theta_l_rad).map(drop)
            }
            LinkScript::Prescribed(motion) => motion.validate(),
            LinkScript::Torque(profile) => profile.validate(),
            LinkScript::Grip(grip) => grip.validate(),
            LinkScript::RampGrip(grip) => grip.validate(),
        }
    }
}

/// A known force on the arm at a contact frame ("handle", "forearm_cuff",
/// "upper_arm_cuff"), applied to the links as `tau_l = J^T F`. The force is
/// `force_world_n * scale(t)`, in the arm model's base frame, on the frame's origin.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ContactForce {
    pub frame: String,
    pub force_world_n: [f64; 3],
    pub scale: Profile,
}

impl ContactForce {
    pub fn validate(&self) -> Result<(), ValueError> {
        for (axis, value) in ["x", "y", "z"].iter().zip(self.force_world_n) {
            validate::finite(&format!("contact.force_world_n.{axis}"), value)?;
        }
        self.scale.validate()
    }
}

#[cfg(test)]
// Tests fail loudly on a broken fixture; that is what unwrap is for there.
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn profiles_switch_where_they_say() {
        let step = Profile::Step {
            time_s: 1.0,
            before: 2.0,
            after: -3.0,
        };
        assert_eq!(step.value_at(0.999), 2.0);
        assert_eq!(step.value_at(1.0), -3.0);
        let pulse = Profile::Pulse {
            start_s: 0.5,
            duration_s: 0.1,
            amplitude: 7.0,
        };
        assert_eq!(pulse.value_at(0.49), 0.0);
        assert_eq!(pulse.value_at(0.55), 7.0);
        assert_eq!(pulse.value_at(0.6), 0.0);
    }

    #[test]
    fn motion_derivatives_are_consistent() {
        let m = Motion::fig7();
        let h = 1e-6;
        for t in [0.0, 0.13, 0.5, 0.77] {
            let k = m.at(t);
            let num_w = (m.at(t + h).theta_rad - m.at(t - h).theta_rad) / (2.0 * h);
            let num_a = (m.at(t + h).omega_rad_per_s - m.at(t - h).omega_rad_per_s) / (2.0 * h);
            approx::assert_relative_eq!(k.omega_rad_per_s, num_w, epsilon = 1e-6);
            approx::assert_relative_eq!(k.alpha_rad_per_s2, num_a, epsilon = 1e-4);
        }
        approx::assert_relative_eq!(m.at(0.25).theta_rad, 20f64.to_radians());
    }

    #[test]
    fn grip_reference_starts_at_rest_and_reaches_sixty_degrees() {
        let g = HumanGrip::fig8();
        let start = g.reference_at(0.0);
        assert_eq!(start.theta_rad, 0.0);
        assert_eq!(start.omega_rad_per_s, 0.0);
        let h = 1e-6;
        for t in [0.3, 1.0, 1.9, 2.5, 4.0] {
            let k = g.reference_at(t);
            let num =
                (g.reference_at(t + h).theta_rad - g.reference_at(t - h).theta_rad) / (2.0 * h);
            approx::assert_relative_eq!(k.omega_rad_per_s, num, epsilon = 1e-6);
        }
        let peak = (0..20_000)
            .map(|i| g.reference_at(i as f64 * 1e-3).theta_rad.abs())
            .fold(0.0, f64::max);
        approx::assert_relative_eq!(peak, 60f64.to_radians(), max_relative = 1e-4);
        // The user pulls towards the reference and brakes relative motion.
        assert!(g.torque_nm(3.0, g.reference_at(3.0).theta_rad - 0.1, 0.0) > 0.0);
    }

    #[test]
    fn ramp_grip_rests_moves_smoothly_and_holds_the_target() {
        let g = RampGrip {
            from_rad: 0.9,
            to_rad: 2.4,
            start_s: 1.0,
            ramp_s: 4.0,
            stiffness_nm_per_rad: 300.0,
            damping_nms_per_rad: 10.0,
        };
        // At rest at the start angle before and at start_s, at the target from the end on.
        for t in [0.0, 0.5, 1.0] {
            let k = g.reference_at(t);
            assert_eq!((k.theta_rad, k.omega_rad_per_s), (0.9, 0.0), "t = {t}");
        }
        for t in [5.0, 6.0, 100.0] {
            let k = g.reference_at(t);
            assert_eq!((k.theta_rad, k.omega_rad_per_s), (2.4, 0.0), "t = {t}");
        }
        approx::assert_relative_eq!(g.reference_at(3.0).theta_rad, 1.65, epsilon = 1e-12);
        // Velocity and acceleration are the derivatives, and the reference is monotonic
        // with the smoothstep's peak speed 1.5 (to - from) / ramp in the middle.
        let h = 1e-6;
        for t in [1.3, 2.0, 3.0, 4.4] {
            let k = g.reference_at(t);
            let num_w =
                (g.reference_at(t + h).theta_rad - g.reference_at(t - h).theta_rad) / (2.0 * h);
            let num_a = (g.reference_at(t + h).omega_rad_per_s
                - g.reference_at(t - h).omega_rad_per_s)
                / (2.0 * h);
            approx::assert_relative_eq!(k.omega_rad_per_s, num_w, epsilon = 1e-6);
            approx::assert_relative_eq!(k.alpha_rad_per_s2, num_a, epsilon = 1e-4);
            assert!(k.omega_rad_per_s > 0.0);
        }
        approx::assert_relative_eq!(
            g.reference_at(3.0).omega_rad_per_s,
            1.5 * 1.5 / 4.0,
            epsilon = 1e-12
        );
        // It pushes the link towards the target: on the link at the target, no torque.
        assert!(g.torque_nm(3.0, 1.0, 0.0) > 0.0);
        assert_eq!(g.torque_nm(6.0, 2.4, 0.0), 0.0);
        assert!(g.torque_nm(6.0, 2.3, 0.0) > 0.0);
        let script = LinkScript::RampGrip(g);
        assert!(script.validate().is_ok());
        assert_eq!(script.imposed_at(2.0), None);
        let bad = LinkScript::RampGrip(RampGrip { ramp_s: -1.0, ..g });
        assert!(bad.validate().is_err());
    }
}
