//! The flexible joint as the controller believes it (docs/control.md sections 1, 2 and
//! 4): validated physical parameters, the LQG tuning, the identified friction model, and
//! the state-space matrices the designs are built from.

use nalgebra::DMatrix;
use protocol::validate::{self, ValueError};
use protocol::{ActuatorConfig, FrictionConfig};
use serde::{Deserialize, Serialize};

/// Two inertias joined by a spring-damper, reduced to the output shaft.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct JointModel {
    jm_kg_m2: f64,
    jl_kg_m2: f64,
    k_nm_per_rad: f64,
    c_nms_per_rad: f64,
}

impl JointModel {
    /// Rejects non-physical values, naming the parameter.
    pub fn new(
        jm_kg_m2: f64,
        jl_kg_m2: f64,
        k_nm_per_rad: f64,
        c_nms_per_rad: f64,
    ) -> Result<Self, ValueError> {
        Ok(Self {
            jm_kg_m2: validate::positive("jm_kg_m2", jm_kg_m2)?,
            jl_kg_m2: validate::positive("jl_kg_m2", jl_kg_m2)?,
            k_nm_per_rad: validate::positive("k_nm_per_rad", k_nm_per_rad)?,
            c_nms_per_rad: validate::non_negative("c_nms_per_rad", c_nms_per_rad)?,
        })
    }

    pub fn from_actuator(a: &ActuatorConfig) -> Result<Self, ValueError> {
        Self::new(a.jm_kg_m2, a.jl_kg_m2, a.k_nm_per_rad, a.c_nms_per_rad)
    }

    pub fn jm_kg_m2(&self) -> f64 {
        self.jm_kg_m2
    }
    pub fn jl_kg_m2(&self) -> f64 {
        self.jl_kg_m2
    }
    pub fn k_nm_per_rad(&self) -> f64 {
        self.k_nm_per_rad
    }
    pub fn c_nms_per_rad(&self) -> f64 {
        self.c_nms_per_rad
    }

    /// `J = Jm Jl / (Jm + Jl)`, the inertia of the free-free torsion mode.
    pub fn j_eff_kg_m2(&self) -> f64 {
        self.jm_kg_m2 * self.jl_kg_m2 / (self.jm_kg_m2 + self.jl_kg_m2)
    }

    /// `sqrt(k/J) / 2 pi`: 17.1 Hz for AG1.
    pub fn natural_frequency_hz(&self) -> f64 {
        (self.k_nm_per_rad / self.j_eff_kg_m2()).sqrt() / (2.0 * std::f64::consts::PI)
    }

    /// `c / (2 sqrt(k J))`.
    pub fn damping_ratio(&self) -> f64 {
        self.c_nms_per_rad / (2.0 * (self.k_nm_per_rad * self.j_eff_kg_m2()).sqrt())
    }

    /// A of eq. 3 for `e = [tau_s, tau_s']`.
    pub fn a(&self) -> DMatrix<f64> {
        let j = self.j_eff_kg_m2();
        DMatrix::from_row_slice(
            2,
            2,
            &[0.0, 1.0, -self.k_nm_per_rad / j, -self.c_nms_per_rad / j],
        )
    }

    /// B of eq. 3: how the motor torque drives `tau_s''`.
    pub fn b(&self) -> DMatrix<f64> {
        DMatrix::from_row_slice(2, 1, &[0.0, -self.k_nm_per_rad / self.jm_kg_m2])
    }

    /// How the lumped disturbance `tau_lgd` drives `tau_s''`.
    pub fn disturbance_gain(&self) -> f64 {
        self.k_nm_per_rad / self.jl_kg_m2
    }
}

/// What the Kalman filter reads (docs/control.md, "The deflection filter"). The joint's
/// torque sensor is its spring, so the motor and link encoders read the same `tau_s` a
/// second way, `k (theta_l - theta_m)`, with their quantisation as the noise; the filter
/// then takes the variance-weighted mean of the two readings, which is the optimal update
/// for two independent readings of one state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Measurement {
    /// The torque sensor alone: the paper's filter.
    Torque,
    /// The torque sensor and the deflection the encoders read.
    TorqueAndDeflection {
        /// The stiffness the deflection is read through (identified on the rig).
        stiffness_nm_per_rad: f64,
        /// Variance of the deflection reading, Nm^2: `k^2 (q_m^2 + q_l^2) / 12` for
        /// encoder steps `q_m` (motor, at the output) and `q_l` (link).
        variance_nm2: f64,
    },
}

impl Measurement {
    /// The deflection reading through `stiffness_nm_per_rad` of encoders whose counts
    /// are `motor_step_rad` and `link_step_rad` at the output.
    pub fn deflection(
        stiffness_nm_per_rad: f64,
        motor_step_rad: f64,
        link_step_rad: f64,
    ) -> Result<Self, ValueError> {
        let k = validate::positive("deflection stiffness_nm_per_rad", stiffness_nm_per_rad)?;
        let qm = validate::positive("motor encoder step", motor_step_rad)?;
        let ql = validate::positive("link encoder step", link_step_rad)?;
        Ok(Self::TorqueAndDeflection {
            stiffness_nm_per_rad: k,
            variance_nm2: k * k * (qm * qm + ql * ql) / 12.0,
        })
    }

    /// The variance of the reading the filter takes, for a torque sensor of variance
    /// `w_nm2`: `W`, or with the deflection `1 / (1/W + 1/W_d)`.
    pub fn filter_variance_nm2(&self, w_nm2: f64) -> f64 {
        match *self {
            Self::Torque => w_nm2,
            Self::TorqueAndDeflection { variance_nm2, .. } => {
                w_nm2 * variance_nm2 / (w_nm2 + variance_nm2)
            }
        }
    }

    /// Weight of the deflection in the fused reading, `W / (W + W_d)` (0: torque only).
    pub fn deflection_weight(&self, w_nm2: f64) -> f64 {
        match *self {
            Self::Torque => 0.0,
            Self::TorqueAndDeflection { variance_nm2, .. } => w_nm2 / (w_nm2 + variance_nm2),
        }
    }

    /// The short name `--filter` takes and the info shows.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Torque => "torque",
            Self::TorqueAndDeflection { .. } => "deflection",
        }
    }
}

/// How the law's set-point gain is chosen (`joint-agent run --setpoint-gain`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SetpointGain {
    /// The design's own (the paper's): the LQ feed-forward, which at rest tracks slightly
    /// under `tau_s^D` (`kw_sp / (1 - k1 - kw_d)`, 0.991 for the rig's design).
    #[default]
    Design,
    /// Scaled for a unit static ratio, `kw_sp = 1 - k1 - kw_d`: at rest `tau_s` is
    /// `tau_s^D` on the model. A feed-forward gain: the loop's poles and margins stay.
    UnitStatic,
}

impl SetpointGain {
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "design" => Some(Self::Design),
            "unit-static" => Some(Self::UnitStatic),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Design => "design",
            Self::UnitStatic => "unit-static",
        }
    }
}

/// The least weight the deflection may have in the fused reading. Below it the reading
/// is nearly the sensor's, and the deflection filter's `V`, chosen for a quiet reading,
/// makes a filter too slow for it: with a link encoder of 16 384 counts/rev (weight 0.20)
/// Fig. 7 left the sensor's range although the linear checks passed.
pub const MIN_DEFLECTION_WEIGHT: f64 = 0.9;

/// Which filter an agent runs (`joint-agent run --filter`); the actuator's configuration
/// gives the numbers ([`Filter::measurement`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Filter {
    /// The torque sensor alone (the paper's; the default).
    #[default]
    Torque,
    /// The torque sensor and the encoders' deflection.
    Deflection,
}

impl Filter {
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "torque" => Some(Self::Torque),
            "deflection" => Some(Self::Deflection),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Torque => "torque",
            Self::Deflection => "deflection",
        }
    }

    /// The measurement on actuator `a`: the deflection through its `k_nm_per_rad`, read
    /// by its motor encoder and its (ASSUMED) link encoder. Refused, naming the link
    /// encoder, where the deflection would weigh less than [`MIN_DEFLECTION_WEIGHT`].
    pub fn measurement(self, a: &ActuatorConfig) -> Result<Measurement, ValueError> {
        match self {
            Self::Torque => Ok(Measurement::Torque),
            Self::Deflection => {
                let m = Measurement::deflection(
                    a.k_nm_per_rad,
                    a.motor_encoder_step_rad(),
                    a.link_encoder_step_rad(),
                )?;
                let weight = m.deflection_weight(a.sensor_noise_variance_nm2);
                if weight < MIN_DEFLECTION_WEIGHT {
                    return Err(ValueError::new(
                        "link_encoder_counts_per_rev",
                        f64::from(a.link_encoder_counts()),
                        "is too coarse for the deflection filter: the deflection would \
                         weigh under 0.9 against the torque sensor; \
                         use --filter torque",
                    ));
                }
                Ok(m)
            }
        }
    }
}

/// The two LQ weights and the two Kalman variances (docs/control.md sections 3-4).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Tuning {
    /// Weight on `(tau_s - tau_s^D)^2`.
    pub q1: f64,
    /// Weight on `tau_s'^2`.
    pub q2: f64,
    /// `W`: sensor-noise variance, Nm^2.
    pub w_nm2: f64,
    /// `V`: variance of the disturbance's driving white noise.
    pub v: f64,
}

impl Tuning {
    pub fn new(q1: f64, q2: f64, w_nm2: f64, v: f64) -> Result<Self, ValueError> {
        Ok(Self {
            q1: validate::positive("q1", q1)?,
            q2: validate::positive("q2", q2)?,
            w_nm2: validate::positive("w", w_nm2)?,
            v: validate::positive("v", v)?,
        })
    }

    pub fn from_actuator(a: &ActuatorConfig) -> Result<Self, ValueError> {
        Self::from_config(a, &a.tuning)
    }

    /// The tuning `law` runs with on actuator `a`: its `lqg_hi_tuning` for
    /// [`Law::LqgHi`](crate::Law::LqgHi) (an error naming the missing table if the actuator
    /// has none), its `tuning` for every other law.
    pub fn for_law(a: &ActuatorConfig, law: crate::Law) -> Result<Self, ValueError> {
        match law {
            crate::Law::LqgHi => {
                let hi = a.lqg_hi_tuning.as_ref().ok_or_else(|| {
                    ValueError::new(
                        "lqg_hi_tuning",
                        f64::NAN,
                        "law lqg-hi needs an [actuators.<name>.lqg_hi_tuning] table",
                    )
                })?;
                Self::from_config(a, hi)
            }
            _ => Self::from_actuator(a),
        }
    }

    fn from_config(a: &ActuatorConfig, t: &protocol::TuningConfig) -> Result<Self, ValueError> {
        Self::new(
            t.q1,
            t.q2,
            a.sensor_noise_variance_nm2,
            t.disturbance_variance_nm2_per_s,
        )
    }

    /// [`Tuning::for_law`] for a filter that reads as `filter` says: with the deflection,
    /// the table's `deflection_disturbance_variance_nm2_per_s` where it has one.
    pub fn for_law_and_filter(
        a: &ActuatorConfig,
        law: crate::Law,
        filter: Filter,
    ) -> Result<Self, ValueError> {
        let tuning = Self::for_law(a, law)?;
        let table = match law {
            crate::Law::LqgHi => a.lqg_hi_tuning.as_ref(),
            _ => Some(&a.tuning),
        };
        match (
            filter,
            table.and_then(|t| t.deflection_disturbance_variance_nm2_per_s),
        ) {
            (Filter::Deflection, Some(v)) => Self::new(tuning.q1, tuning.q2, tuning.w_nm2, v),
            _ => Ok(tuning),
        }
    }
}

/// Smoothed Coulomb friction on the motor side (paper eq. 5):
/// `tau_d^ = -coulomb * sign(w) * (1 + tanh(|w| / scale - onset)) / 2`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FrictionModel {
    pub coulomb_nm: f64,
    pub velocity_scale_rad_per_s: f64,
    pub onset: f64,
}

impl FrictionModel {
    pub fn from_config(f: &FrictionConfig) -> Result<Self, ValueError> {
        f.validate()?;
        Ok(Self {
            coulomb_nm: f.coulomb_nm,
            velocity_scale_rad_per_s: f.velocity_scale_rad_per_s,
            onset: f.onset,
        })
    }

    /// Friction torque on the motor side at this motor velocity (opposes the motion).
    pub fn torque_nm(&self, motor_velocity_rad_per_s: f64) -> f64 {
        let w = motor_velocity_rad_per_s;
        if w == 0.0 || !w.is_finite() {
            return 0.0;
        }
        -self.coulomb_nm
            * w.signum()
            * (1.0 + (w.abs() / self.velocity_scale_rad_per_s - self.onset).tanh())
            * 0.5
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use protocol::SystemConfig;

    /// AG1's encoders (5000 pulses behind 100:1, the link encoder at the same resolution
    /// at the output) read the deflection to 0.079 Nm a count, a variance of 1.04e-3 Nm^2
    /// for the pair: the fused reading weighs it 0.991 against the sensor's 0.12 Nm^2.
    #[test]
    fn the_deflection_reading_is_the_pair_of_encoders_quantisation_through_k() {
        let cfg = SystemConfig::embedded().unwrap();
        let a = cfg.actuator("ag1").unwrap();
        assert_eq!(Filter::Torque.measurement(a).unwrap(), Measurement::Torque);
        let m = Filter::Deflection.measurement(a).unwrap();
        let q = std::f64::consts::TAU / 500_000.0;
        let want = 6300.0f64.powi(2) * 2.0 * q * q / 12.0;
        let Measurement::TorqueAndDeflection {
            stiffness_nm_per_rad,
            variance_nm2,
        } = m
        else {
            panic!("{m:?}")
        };
        assert_eq!(stiffness_nm_per_rad, 6300.0);
        assert!((variance_nm2 / want - 1.0).abs() < 1e-12, "{variance_nm2}");
        assert!((variance_nm2 - 1.044e-3).abs() < 1e-6, "{variance_nm2}");
        let w = a.sensor_noise_variance_nm2;
        let fused = m.filter_variance_nm2(w);
        assert!((1.0 / fused - (1.0 / w + 1.0 / variance_nm2)).abs() < 1e-9);
        assert!((m.deflection_weight(w) - w / (w + variance_nm2)).abs() < 1e-15);
        assert!(m.deflection_weight(w) > 0.99);
        assert_eq!(Measurement::Torque.filter_variance_nm2(w), w);
        assert_eq!(Measurement::Torque.deflection_weight(w), 0.0);
        // A coarser link encoder weighs less; too coarse, it is refused by name.
        let mut coarse = a.clone();
        coarse.link_encoder_counts_per_rev = Some(131_072);
        let c = Filter::Deflection.measurement(&coarse).unwrap();
        assert!(c.deflection_weight(w) < m.deflection_weight(w));
        coarse.link_encoder_counts_per_rev = Some(65_536);
        let err = Filter::Deflection
            .measurement(&coarse)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("link_encoder_counts_per_rev") && err.contains("too coarse"),
            "{err}"
        );
        assert!(Measurement::deflection(0.0, q, q).is_err());
        assert!(Measurement::deflection(6300.0, f64::NAN, q).is_err());
        assert_eq!(Filter::parse("deflection"), Some(Filter::Deflection));
        assert_eq!(Filter::parse("torque"), Some(Filter::Torque));
        assert_eq!(Filter::parse("encoders"), None);
    }

    /// With the deflection filter, a table's own `V` replaces the law's; without one, or
    /// on the sensor alone, the law's `V` stays.
    #[test]
    fn the_deflection_filter_takes_its_own_disturbance_variance_where_configured() {
        let cfg = SystemConfig::embedded().unwrap();
        let a = cfg.actuator("ag1").unwrap();
        let hi = |f| Tuning::for_law_and_filter(a, crate::Law::LqgHi, f).unwrap();
        assert_eq!(hi(Filter::Torque).v, 1.0e4);
        assert_eq!(hi(Filter::Deflection).v, 1.0e3);
        assert_eq!(hi(Filter::Deflection).q1, hi(Filter::Torque).q1);
        let jtf1 = |f| Tuning::for_law_and_filter(a, crate::Law::Jtf1, f).unwrap();
        assert_eq!(jtf1(Filter::Deflection), jtf1(Filter::Torque));
    }

    #[test]
    fn ag1_natural_frequency_is_17_1_hz() {
        let cfg = SystemConfig::embedded().unwrap();
        let m = JointModel::from_actuator(cfg.actuator("ag1").unwrap()).unwrap();
        assert!(
            (m.natural_frequency_hz() - 17.1).abs() < 0.05,
            "{}",
            m.natural_frequency_hz()
        );
    }

    #[test]
    fn bad_parameters_are_named() {
        assert_eq!(
            JointModel::new(2.5, -0.7, 6300.0, 11.8).unwrap_err().field,
            "jl_kg_m2"
        );
        assert_eq!(
            JointModel::new(2.5, 0.7, f64::NAN, 11.8).unwrap_err().field,
            "k_nm_per_rad"
        );
        assert!(JointModel::new(2.5, 0.7, 6300.0, 0.0).is_ok());
        assert_eq!(Tuning::new(500.0, 0.1, 0.0, 1e4).unwrap_err().field, "w");
    }

    #[test]
    fn friction_opposes_motion_and_reaches_the_coulomb_level() {
        let f = FrictionModel {
            coulomb_nm: 13.7,
            velocity_scale_rad_per_s: 2.0_f64.to_radians(),
            onset: 4.0,
        };
        assert_eq!(f.torque_nm(0.0), 0.0);
        assert!(f.torque_nm(0.1) < 0.0 && f.torque_nm(-0.1) > 0.0);
        // Above about 8 deg/s the smoothed Coulomb level is reached.
        assert!((f.torque_nm(20.0_f64.to_radians()) + 13.7).abs() < 0.01);
        assert!(f.torque_nm(1.0_f64.to_radians()).abs() < 0.1);
    }
}
