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
