//! The identification study: a chirp on the motor torque of the simulated test rig (free
//! link, friction, sensor noise), the response estimated from the samples, compared with
//! the plant's true natural frequency, damping and stiffness.

use std::f64::consts::TAU;

use protocol::SystemConfig;
use serde::Serialize;
use sim_plant::{JointDrive, ParamMismatch, Plant, PlantOptions};

use crate::ident::{Chirp, FrfPoint, Identification, Recording, identify_recording};

/// The chirp of the study: 10 Nm from 3 to 40 Hz over 60 s at 1 kHz. 10 Nm keeps the
/// motor well above the friction's smoothing band most of the time and the link's drift
/// small; the resonance gives about 11 Nm of sensor torque, thirty times the noise.
pub const STUDY_CHIRP: Chirp = Chirp {
    amplitude_nm: 10.0,
    f0_hz: 3.0,
    f1_hz: 40.0,
    duration_s: 60.0,
    fade_s: 1.0,
};

/// The band analysed around the resonance.
pub const BAND_HZ: (f64, f64) = (5.0, 35.0);

/// The plant's own figures, for comparison.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TrueJoint {
    pub natural_frequency_hz: f64,
    pub damping_ratio: f64,
    pub c_nms_per_rad: f64,
    pub k_nm_per_rad: f64,
    pub j_eff_kg_m2: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct IdentificationStudy {
    pub estimate: Identification,
    pub truth: TrueJoint,
    pub frequency_error_pct: f64,
    pub damping_error_pct: f64,
    pub stiffness_error_pct: f64,
    #[serde(skip)]
    pub frf: Vec<FrfPoint>,
    #[serde(skip)]
    pub recording: Recording,
}

/// `|tau_s / tau_m|` of the nominal model (free link): `(k/Jm) / |k/J - w^2 + i w c/J|`.
pub fn model_magnitude(t: &TrueJoint, jm_kg_m2: f64, frequency_hz: f64) -> f64 {
    let w = TAU * frequency_hz;
    let (k, c, j) = (t.k_nm_per_rad, t.c_nms_per_rad, t.j_eff_kg_m2);
    (k / jm_kg_m2) / ((k / j - w * w).hypot(w * c / j))
}

/// Runs the chirp on the simulated rig (seeded noise) and records `tau_m`, `tau_s`.
pub fn simulate(
    config: &SystemConfig,
    seed: u64,
    chirp: &Chirp,
    period_s: f64,
) -> Result<(Recording, TrueJoint, f64), sim_plant::PlantError> {
    let ag1 = config
        .actuator("ag1")
        .map_err(|e| sim_plant::PlantError::Value {
            context: String::from("identification"),
            source: protocol::ValueError::new(
                format!("actuator ag1: {e}"),
                f64::NAN,
                "must be configured",
            ),
        })?;
    let options = PlantOptions {
        seed,
        ..PlantOptions::default()
    };
    let mut plant = Plant::rig_from_actuator(ag1, &ParamMismatch::default(), options)?;
    let (k, c, jm) = match plant.drive(0)? {
        JointDrive::Flexible(p) => (p.k_nm_per_rad, p.c_nms_per_rad, p.jm_kg_m2),
        JointDrive::Passive(_) => (f64::NAN, f64::NAN, f64::NAN),
    };
    let jl = ag1.jl_kg_m2;
    let j = jm * jl / (jm + jl);
    let truth = TrueJoint {
        natural_frequency_hz: (k / j).sqrt() / TAU,
        damping_ratio: c / (2.0 * (k * j).sqrt()),
        c_nms_per_rad: c,
        k_nm_per_rad: k,
        j_eff_kg_m2: j,
    };
    let ticks = (chirp.duration_s / period_s).round() as usize;
    let mut tau_m = Vec::with_capacity(ticks);
    let mut tau_s = Vec::with_capacity(ticks);
    for n in 0..ticks {
        let u = chirp.value_nm(n as f64 * period_s);
        tau_s.push(plant.sample().sensors[0].tau_s_nm);
        tau_m.push(u);
        plant.step(&[u], period_s)?;
    }
    Ok((
        Recording {
            period_s,
            tau_m_nm: tau_m,
            tau_s_nm: tau_s,
        },
        truth,
        jm,
    ))
}

fn pct(got: f64, truth: f64) -> f64 {
    100.0 * (got - truth) / truth
}

/// The whole study on the simulated rig.
pub fn run(config: &SystemConfig, seed: u64) -> anyhow::Result<(IdentificationStudy, f64)> {
    let (recording, truth, jm) = simulate(config, seed, &STUDY_CHIRP, 1e-3)?;
    // The analysis uses the inertias a user would know (the configured Jm and Jl), not
    // the plant's: here they are the same.
    let (frf, estimate) = identify_recording(&recording, truth.j_eff_kg_m2, BAND_HZ.0, BAND_HZ.1)?;
    Ok((
        IdentificationStudy {
            frequency_error_pct: pct(estimate.natural_frequency_hz, truth.natural_frequency_hz),
            damping_error_pct: pct(estimate.c_nms_per_rad, truth.c_nms_per_rad),
            stiffness_error_pct: pct(estimate.k_nm_per_rad, truth.k_nm_per_rad),
            estimate,
            truth,
            frf,
            recording,
        },
        jm,
    ))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// The acceptance figure: within 2% of the true frequency and 10% of the true
    /// damping, on the noisy simulated rig with its friction, for several noise seeds.
    #[test]
    fn identification_of_the_simulated_rig_is_within_two_and_ten_percent() {
        let config = SystemConfig::embedded().unwrap();
        for seed in [1, 2, 3] {
            let (s, _) = run(&config, seed).unwrap();
            assert!(
                s.frequency_error_pct.abs() < 2.0,
                "seed {seed}: frequency {:.3} Hz vs {:.3} Hz",
                s.estimate.natural_frequency_hz,
                s.truth.natural_frequency_hz
            );
            assert!(
                s.damping_error_pct.abs() < 10.0,
                "seed {seed}: c {:.3} vs {:.3} Nm s/rad",
                s.estimate.c_nms_per_rad,
                s.truth.c_nms_per_rad
            );
        }
    }
}
