//! The plant's own physical parameters, per joint.
//!
//! They start from the actuator configuration the controller also reads, then a
//! [`ParamMismatch`] can move them away from it: the plant is the truth, the
//! configuration only the controller's belief.

use protocol::validate::{self, ValueError};
use protocol::{ActuatorConfig, FrictionConfig};
use serde::{Deserialize, Serialize};

use crate::error::PlantError;

/// The paper's identified motor-side friction shape (eq. 5), a Coulomb level reached
/// smoothly: `coulomb_nm * (1 + tanh(|w| / velocity_scale_rad_per_s - onset)) / 2`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SmoothedCoulomb {
    pub coulomb_nm: f64,
    pub velocity_scale_rad_per_s: f64,
    pub onset: f64,
}

impl From<&FrictionConfig> for SmoothedCoulomb {
    fn from(config: &FrictionConfig) -> Self {
        Self {
            coulomb_nm: config.coulomb_nm,
            velocity_scale_rad_per_s: config.velocity_scale_rad_per_s,
            onset: config.onset,
        }
    }
}

/// Motor-side friction `tau_d(w)`, `w` the motor velocity reduced to the output. It
/// always opposes `w` and is exactly zero at `w = 0`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrictionParams {
    /// The identified smoothed-Coulomb curve, if the joint has it.
    pub identified: Option<SmoothedCoulomb>,
    /// A further plain Coulomb level (friction the identification missed).
    pub extra_coulomb_nm: f64,
    /// A further viscous term.
    pub extra_viscous_nms_per_rad: f64,
    /// Half-width of the band around zero velocity in which the sign of the Coulomb
    /// terms is blended by `tanh(w / band)`. A true `sign(w)` makes RK4 chatter around
    /// zero; the blend is a steep viscous slope `coulomb / band` there instead, so a joint
    /// held below the Coulomb level creeps at under `band` rather than sticking. The
    /// default (1e-3 rad/s at the output, 0.06 deg/s) keeps that slope integrable at
    /// 10 kHz sub-steps for Coulomb levels up to about 50 Nm on AG1's 2.5 kg m^2.
    pub zero_velocity_band_rad_per_s: f64,
}

impl FrictionParams {
    pub const DEFAULT_ZERO_VELOCITY_BAND_RAD_PER_S: f64 = 1e-3;

    /// No friction at all.
    pub fn none() -> Self {
        Self {
            identified: None,
            extra_coulomb_nm: 0.0,
            extra_viscous_nms_per_rad: 0.0,
            zero_velocity_band_rad_per_s: Self::DEFAULT_ZERO_VELOCITY_BAND_RAD_PER_S,
        }
    }

    pub fn validate(&self) -> Result<(), ValueError> {
        if let Some(curve) = &self.identified {
            validate::non_negative("friction.identified.coulomb_nm", curve.coulomb_nm)?;
            validate::positive(
                "friction.identified.velocity_scale_rad_per_s",
                curve.velocity_scale_rad_per_s,
            )?;
            validate::finite("friction.identified.onset", curve.onset)?;
        }
        validate::non_negative("friction.extra_coulomb_nm", self.extra_coulomb_nm)?;
        validate::non_negative(
            "friction.extra_viscous_nms_per_rad",
            self.extra_viscous_nms_per_rad,
        )?;
        validate::positive(
            "friction.zero_velocity_band_rad_per_s",
            self.zero_velocity_band_rad_per_s,
        )?;
        Ok(())
    }

    /// The friction torque on the motor side at motor velocity `omega_m_rad_per_s`
    /// (output-reduced), signed as it enters `Jm thm'' = tau_m + tau_d + T`.
    pub fn torque_nm(&self, omega_m_rad_per_s: f64) -> f64 {
        let w = omega_m_rad_per_s;
        // Odd and smooth through zero: replaces sign(w) (see zero_velocity_band_rad_per_s).
        let direction = (w / self.zero_velocity_band_rad_per_s).tanh();
        let mut level_nm = self.extra_coulomb_nm;
        if let Some(curve) = &self.identified {
            level_nm += curve.coulomb_nm
                * (1.0 + (w.abs() / curve.velocity_scale_rad_per_s - curve.onset).tanh())
                / 2.0;
        }
        -level_nm * direction - self.extra_viscous_nms_per_rad * w
    }
}

/// The torque sensor between the Harmonic Drive and the link.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TorqueSensorParams {
    /// Variance `W` of the additive Gaussian noise on each reading (0: noiseless).
    pub noise_variance_nm2: f64,
    /// Symmetric measuring range: readings saturate here, and at the deflection that
    /// gives this torque the hub meets its mechanical stop.
    pub range_nm: f64,
    /// Stiffness past the stop as a multiple of `k` (flexure and stop in parallel).
    pub hard_stop_stiffness_factor: f64,
}

impl TorqueSensorParams {
    /// Assumed: the paper says only that "mechanical stops limit the hub".
    pub const DEFAULT_HARD_STOP_STIFFNESS_FACTOR: f64 = 20.0;

    pub fn validate(&self) -> Result<(), ValueError> {
        validate::non_negative("sensor.noise_variance_nm2", self.noise_variance_nm2)?;
        validate::positive("sensor.range_nm", self.range_nm)?;
        validate::positive(
            "sensor.hard_stop_stiffness_factor",
            self.hard_stop_stiffness_factor,
        )?;
        Ok(())
    }
}

/// The motor encoder and the link-angle measurement.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderParams {
    /// Pulses per motor revolution (each pulse counted once: no quadrature multiplication).
    pub motor_pulses_per_rev: u32,
    /// Motor revolutions per output revolution.
    pub gear_ratio: f64,
    /// Counts per revolution of the link-angle measurement at the output. ASSUMED: the
    /// paper names no link encoder; the default gives it the motor encoder's resolution
    /// at the output.
    pub link_counts_per_rev: u32,
}

impl EncoderParams {
    pub fn validate(&self) -> Result<(), ValueError> {
        if self.motor_pulses_per_rev == 0 {
            return Err(ValueError::new(
                "encoder.motor_pulses_per_rev",
                0.0,
                "must be at least 1",
            ));
        }
        if self.link_counts_per_rev == 0 {
            return Err(ValueError::new(
                "encoder.link_counts_per_rev",
                0.0,
                "must be at least 1",
            ));
        }
        validate::positive("encoder.gear_ratio", self.gear_ratio)?;
        Ok(())
    }

    /// One motor-encoder count as an output angle: `2 pi / (pulses * gear)`.
    pub fn motor_step_rad(&self) -> f64 {
        std::f64::consts::TAU / (f64::from(self.motor_pulses_per_rev) * self.gear_ratio)
    }

    /// One count of the link-angle measurement.
    pub fn link_step_rad(&self) -> f64 {
        std::f64::consts::TAU / f64::from(self.link_counts_per_rev)
    }
}

/// One actuated flexible joint (docs/control.md section 1), everything reduced to the
/// output.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlexibleJointParams {
    /// Motor-side inertia `Jm` (rotor, gear, sensor hub).
    pub jm_kg_m2: f64,
    /// Torsional stiffness `k`.
    pub k_nm_per_rad: f64,
    /// Joint damping `c`.
    pub c_nms_per_rad: f64,
    /// The drive's torque limit at the output: commands are clamped to +-this.
    pub motor_torque_max_nm: f64,
    pub friction: FrictionParams,
    pub sensor: TorqueSensorParams,
    pub encoder: EncoderParams,
}

/// How far the plant is from the configuration. Scales multiply, extras add; the
/// default changes nothing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ParamMismatch {
    pub jm_scale: f64,
    pub k_scale: f64,
    pub c_scale: f64,
    /// Scales the test rig's link inertia (unused by the arm, whose inertia is the URDF's).
    pub jl_scale: f64,
    /// Scales the identified friction curve's Coulomb level.
    pub identified_friction_scale: f64,
    pub extra_coulomb_nm: f64,
    pub extra_viscous_nms_per_rad: f64,
    pub noise_variance_scale: f64,
}

impl Default for ParamMismatch {
    fn default() -> Self {
        Self {
            jm_scale: 1.0,
            k_scale: 1.0,
            c_scale: 1.0,
            jl_scale: 1.0,
            identified_friction_scale: 1.0,
            extra_coulomb_nm: 0.0,
            extra_viscous_nms_per_rad: 0.0,
            noise_variance_scale: 1.0,
        }
    }
}

impl ParamMismatch {
    pub fn validate(&self) -> Result<(), ValueError> {
        validate::positive("mismatch.jm_scale", self.jm_scale)?;
        validate::positive("mismatch.k_scale", self.k_scale)?;
        validate::non_negative("mismatch.c_scale", self.c_scale)?;
        validate::positive("mismatch.jl_scale", self.jl_scale)?;
        validate::non_negative(
            "mismatch.identified_friction_scale",
            self.identified_friction_scale,
        )?;
        validate::non_negative("mismatch.extra_coulomb_nm", self.extra_coulomb_nm)?;
        validate::non_negative(
            "mismatch.extra_viscous_nms_per_rad",
            self.extra_viscous_nms_per_rad,
        )?;
        validate::non_negative("mismatch.noise_variance_scale", self.noise_variance_scale)?;
        Ok(())
    }
}

impl FlexibleJointParams {
    /// The joint an actuator configuration describes, moved by `mismatch`. The link
    /// encoder gets the motor encoder's output resolution (see [`EncoderParams`]).
    pub fn from_actuator(
        config: &ActuatorConfig,
        mismatch: &ParamMismatch,
    ) -> Result<Self, PlantError> {
        config.validate().map_err(|source| PlantError::Value {
            context: String::from("actuator configuration"),
            source,
        })?;
        mismatch.validate().map_err(|source| PlantError::Value {
            context: String::from("parameter mismatch"),
            source,
        })?;
        let identified = config.friction.as_ref().map(|f| {
            let mut curve = SmoothedCoulomb::from(f);
            curve.coulomb_nm *= mismatch.identified_friction_scale;
            curve
        });
        // The configured (ASSUMED) link encoder, or the motor's counts at the output.
        let link_counts = config.link_encoder_counts();
        let params = Self {
            jm_kg_m2: config.jm_kg_m2 * mismatch.jm_scale,
            k_nm_per_rad: config.k_nm_per_rad * mismatch.k_scale,
            c_nms_per_rad: config.c_nms_per_rad * mismatch.c_scale,
            motor_torque_max_nm: config.motor_torque_max_nm,
            friction: FrictionParams {
                identified,
                extra_coulomb_nm: mismatch.extra_coulomb_nm,
                extra_viscous_nms_per_rad: mismatch.extra_viscous_nms_per_rad,
                zero_velocity_band_rad_per_s: FrictionParams::DEFAULT_ZERO_VELOCITY_BAND_RAD_PER_S,
            },
            sensor: TorqueSensorParams {
                noise_variance_nm2: config.sensor_noise_variance_nm2
                    * mismatch.noise_variance_scale,
                range_nm: config.sensor_range_nm,
                hard_stop_stiffness_factor: TorqueSensorParams::DEFAULT_HARD_STOP_STIFFNESS_FACTOR,
            },
            encoder: EncoderParams {
                motor_pulses_per_rev: config.encoder_pulses_per_rev,
                gear_ratio: config.gear_ratio,
                link_counts_per_rev: link_counts,
            },
        };
        params.validate().map_err(|source| PlantError::Value {
            context: String::from("flexible joint parameters"),
            source,
        })?;
        Ok(params)
    }

    /// Every field checked; the first bad one is named.
    pub fn validate(&self) -> Result<(), ValueError> {
        validate::positive("jm_kg_m2", self.jm_kg_m2)?;
        validate::positive("k_nm_per_rad", self.k_nm_per_rad)?;
        validate::non_negative("c_nms_per_rad", self.c_nms_per_rad)?;
        validate::positive("motor_torque_max_nm", self.motor_torque_max_nm)?;
        self.friction.validate()?;
        self.sensor.validate()?;
        self.encoder.validate()?;
        Ok(())
    }

    /// The same joint with no friction of any kind.
    pub fn without_friction(mut self) -> Self {
        self.friction = FrictionParams::none();
        self
    }

    /// The same joint with a noiseless torque sensor.
    pub fn without_noise(mut self) -> Self {
        self.sensor.noise_variance_nm2 = 0.0;
        self
    }

    /// Deflection `thl - thm` at which the hub meets its stop.
    pub fn stop_deflection_rad(&self) -> f64 {
        self.sensor.range_nm / self.k_nm_per_rad
    }

    /// Elastic torque of the joint at deflection `thl - thm`: `k` up to the stop,
    /// `hard_stop_stiffness_factor * k` beyond it, continuous at the stop.
    pub fn spring_torque_nm(&self, deflection_rad: f64) -> f64 {
        let stop = self.stop_deflection_rad();
        let magnitude = deflection_rad.abs();
        if magnitude <= stop {
            self.k_nm_per_rad * deflection_rad
        } else {
            let beyond = magnitude - stop;
            let torque = self.sensor.range_nm
                + self.sensor.hard_stop_stiffness_factor * self.k_nm_per_rad * beyond;
            torque.copysign(deflection_rad)
        }
    }

    /// Deflection at which the elastic torque is `torque_nm` (inverse of
    /// [`Self::spring_torque_nm`]).
    pub fn deflection_for_torque_rad(&self, torque_nm: f64) -> f64 {
        let magnitude = torque_nm.abs();
        if magnitude <= self.sensor.range_nm {
            torque_nm / self.k_nm_per_rad
        } else {
            let beyond = (magnitude - self.sensor.range_nm)
                / (self.sensor.hard_stop_stiffness_factor * self.k_nm_per_rad);
            (self.stop_deflection_rad() + beyond).copysign(torque_nm)
        }
    }

    /// Elastic energy stored at deflection `thl - thm` (integral of the spring torque).
    pub fn spring_energy_j(&self, deflection_rad: f64) -> f64 {
        let stop = self.stop_deflection_rad();
        let magnitude = deflection_rad.abs();
        if magnitude <= stop {
            0.5 * self.k_nm_per_rad * magnitude * magnitude
        } else {
            let beyond = magnitude - stop;
            0.5 * self.k_nm_per_rad * stop * stop
                + self.sensor.range_nm * beyond
                + 0.5 * self.sensor.hard_stop_stiffness_factor * self.k_nm_per_rad * beyond * beyond
        }
    }

    /// Reduced inertia `J = Jm Jl / (Jm + Jl)` of the two-mass system on link `jl_kg_m2`.
    pub fn reduced_inertia_kg_m2(&self, jl_kg_m2: f64) -> f64 {
        self.jm_kg_m2 * jl_kg_m2 / (self.jm_kg_m2 + jl_kg_m2)
    }

    /// Undamped natural frequency `sqrt(k/J) / (2 pi)` of the free-free two-mass system.
    pub fn natural_frequency_hz(&self, jl_kg_m2: f64) -> f64 {
        (self.k_nm_per_rad / self.reduced_inertia_kg_m2(jl_kg_m2)).sqrt() / std::f64::consts::TAU
    }

    /// Damping ratio `c / (2 sqrt(k J))` of that mode.
    pub fn damping_ratio(&self, jl_kg_m2: f64) -> f64 {
        self.c_nms_per_rad
            / (2.0 * (self.k_nm_per_rad * self.reduced_inertia_kg_m2(jl_kg_m2)).sqrt())
    }
}

/// A joint with no motor (J5, passive wrist pronation/supination): the link meets only
/// its bearing's damping and an optional centring spring. ASSUMED values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PassiveJointParams {
    pub damping_nms_per_rad: f64,
    pub stiffness_nm_per_rad: f64,
    /// Angle at which the centring spring is relaxed.
    pub rest_rad: f64,
}

impl Default for PassiveJointParams {
    /// A light bearing drag and no spring.
    fn default() -> Self {
        Self {
            damping_nms_per_rad: 0.2,
            stiffness_nm_per_rad: 0.0,
            rest_rad: 0.0,
        }
    }
}

impl PassiveJointParams {
    pub fn validate(&self) -> Result<(), ValueError> {
        validate::non_negative("passive.damping_nms_per_rad", self.damping_nms_per_rad)?;
        validate::non_negative("passive.stiffness_nm_per_rad", self.stiffness_nm_per_rad)?;
        validate::finite("passive.rest_rad", self.rest_rad)?;
        Ok(())
    }
}

/// The link-side end stops at the URDF joint limits: a stiff spring-damper that acts
/// only while a joint is past a limit. ASSUMED values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointStopParams {
    pub stiffness_nm_per_rad: f64,
    pub damping_nms_per_rad: f64,
}

impl Default for JointStopParams {
    fn default() -> Self {
        Self {
            stiffness_nm_per_rad: 2000.0,
            damping_nms_per_rad: 5.0,
        }
    }
}

impl JointStopParams {
    pub fn validate(&self) -> Result<(), ValueError> {
        validate::non_negative("joint_stop.stiffness_nm_per_rad", self.stiffness_nm_per_rad)?;
        validate::non_negative("joint_stop.damping_nms_per_rad", self.damping_nms_per_rad)?;
        Ok(())
    }
}

#[cfg(test)]
// Tests fail loudly on a broken fixture; that is what unwrap is for there.
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use protocol::SystemConfig;

    fn ag1() -> ActuatorConfig {
        SystemConfig::embedded()
            .unwrap()
            .actuator("ag1")
            .unwrap()
            .clone()
    }

    #[test]
    fn ag1_gives_the_papers_numbers() {
        let p = FlexibleJointParams::from_actuator(&ag1(), &ParamMismatch::default()).unwrap();
        assert_eq!(p.jm_kg_m2, 2.5);
        assert_eq!(p.k_nm_per_rad, 6300.0);
        assert_eq!(p.c_nms_per_rad, 11.8);
        assert_eq!(p.motor_torque_max_nm, 200.0);
        assert_eq!(p.sensor.range_nm, 120.0);
        assert_eq!(p.encoder.link_counts_per_rev, 500_000);
        assert!((p.natural_frequency_hz(0.7) - 17.1).abs() < 0.05);
        approx::assert_relative_eq!(
            p.encoder.motor_step_rad(),
            std::f64::consts::TAU / 500_000.0
        );
    }

    #[test]
    fn mismatch_scales_and_adds() {
        let m = ParamMismatch {
            k_scale: 1.1,
            jm_scale: 0.9,
            c_scale: 2.0,
            extra_coulomb_nm: 3.0,
            identified_friction_scale: 0.5,
            ..ParamMismatch::default()
        };
        let p = FlexibleJointParams::from_actuator(&ag1(), &m).unwrap();
        approx::assert_relative_eq!(p.k_nm_per_rad, 6930.0);
        approx::assert_relative_eq!(p.jm_kg_m2, 2.25);
        approx::assert_relative_eq!(p.c_nms_per_rad, 23.6);
        assert_eq!(p.friction.extra_coulomb_nm, 3.0);
        approx::assert_relative_eq!(p.friction.identified.unwrap().coulomb_nm, 6.85);
    }

    #[test]
    fn bad_values_are_named() {
        let m = ParamMismatch {
            k_scale: -1.0,
            ..ParamMismatch::default()
        };
        let err = FlexibleJointParams::from_actuator(&ag1(), &m)
            .unwrap_err()
            .to_string();
        assert!(err.contains("mismatch.k_scale = -1"), "{err}");

        let mut cfg = ag1();
        cfg.jm_kg_m2 = f64::NAN;
        let err = FlexibleJointParams::from_actuator(&cfg, &ParamMismatch::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("jm_kg_m2 = NaN"), "{err}");

        let mut p = FlexibleJointParams::from_actuator(&ag1(), &ParamMismatch::default()).unwrap();
        p.friction.zero_velocity_band_rad_per_s = 0.0;
        let err = p.validate().unwrap_err().to_string();
        assert!(err.contains("zero_velocity_band_rad_per_s = 0"), "{err}");
    }

    #[test]
    fn friction_opposes_motion_and_vanishes_at_rest() {
        let p = FlexibleJointParams::from_actuator(
            &ag1(),
            &ParamMismatch {
                extra_coulomb_nm: 1.0,
                extra_viscous_nms_per_rad: 2.0,
                ..ParamMismatch::default()
            },
        )
        .unwrap();
        assert_eq!(p.friction.torque_nm(0.0), 0.0);
        for w in [1e-6, 1e-3, 0.01, 0.1, 0.5, 1.0] {
            assert!(p.friction.torque_nm(w) < 0.0, "w = {w}");
            assert_eq!(p.friction.torque_nm(-w), -p.friction.torque_nm(w));
        }
        // Well above the onset (8 deg/s) the identified level is reached in full.
        let fast = p.friction.torque_nm(0.5);
        approx::assert_relative_eq!(fast, -(13.7 + 1.0 + 2.0 * 0.5), max_relative = 1e-6);
        // The paper's curve: half its level at |w| = onset * scale = 8 deg/s.
        let only_paper = FlexibleJointParams::from_actuator(&ag1(), &ParamMismatch::default())
            .unwrap()
            .friction;
        approx::assert_relative_eq!(
            only_paper.torque_nm(8f64.to_radians()),
            -13.7 / 2.0,
            max_relative = 1e-9
        );
    }

    #[test]
    fn spring_with_stop_is_continuous_and_invertible() {
        let p = FlexibleJointParams::from_actuator(&ag1(), &ParamMismatch::default()).unwrap();
        let stop = p.stop_deflection_rad();
        approx::assert_relative_eq!(p.spring_torque_nm(stop), 120.0);
        approx::assert_relative_eq!(
            p.spring_torque_nm(stop * (1.0 + 1e-12)),
            120.0,
            epsilon = 1e-6
        );
        // Past the stop the joint is 20 times stiffer.
        let slope = (p.spring_torque_nm(stop + 2e-4) - p.spring_torque_nm(stop + 1e-4)) / 1e-4;
        approx::assert_relative_eq!(slope, 20.0 * 6300.0, max_relative = 1e-6);
        for torque in [-300.0, -120.0, -50.0, 0.0, 1.0, 119.0, 150.0] {
            let d = p.deflection_for_torque_rad(torque);
            approx::assert_relative_eq!(p.spring_torque_nm(d), torque, epsilon = 1e-9);
        }
        // Energy is the integral of torque: check by a midpoint sum.
        let n = 20_000;
        let d_end = -1.5 * stop;
        let h = d_end / n as f64;
        let integral: f64 = (0..n)
            .map(|i| p.spring_torque_nm((i as f64 + 0.5) * h) * h)
            .sum();
        approx::assert_relative_eq!(p.spring_energy_j(d_end), integral, max_relative = 1e-6);
    }
}
