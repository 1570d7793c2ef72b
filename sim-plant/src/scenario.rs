//! Named scenarios: a plant, its scripts and the controller settings that belong with
//! them, defined once so the in-process `exo-lab scenario` runs and the distributed
//! `sim-plant run --scenario` runs are the same experiment.
//!
//! - `fig7`: the paper's simulation (model.md section 6): the test rig with
//!   `tau_d = tau_g = W = 0`, the link moved along `thl = 20 sin(2 pi t)` deg,
//!   `tau_s^D = 20 sin(0.4 pi t)` Nm, 10 s.
//! - `fig8`: the experiment-like run: vertical axis, the rig's friction (with an assumed
//!   unmodelled part, so the controller's friction model is not exact), sensor noise W,
//!   law (5) with the friction model, a person moving the handle over +-60 deg.
//! - `rig-clamped`, `rig-free`: the rig's link held, or free, with the paper's setpoint.
//! - `rig-pulse`: free link hit by torque pulses (a disturbance-rejection check).

use protocol::SystemConfig;
use serde::Serialize;

use crate::error::PlantError;
use crate::params::ParamMismatch;
use crate::plant::{Plant, PlantOptions};
use crate::script::{HumanGrip, LinkScript, Motion, Profile};

/// Names accepted by [`Scenario::build`].
pub const SCENARIO_NAMES: [&str; 5] = ["fig7", "fig8", "rig-clamped", "rig-free", "rig-pulse"];

/// Controller settings that are part of a scenario's definition.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ControllerSettings {
    /// Setpoint profile in the agent's text form (`paper` = `20 sin(0.4 pi t)` Nm).
    pub setpoint: &'static str,
    /// Whether the controller uses the friction model (paper eq. 5).
    pub friction_model: bool,
}

/// Options that vary a scenario without changing what it is.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioOptions {
    pub seed: u64,
    /// Scales the rig's link inertia (robustness studies).
    pub jl_scale: f64,
    /// Scales the joint stiffness (robustness studies).
    pub k_scale: f64,
    pub substeps_per_period: usize,
}

impl Default for ScenarioOptions {
    fn default() -> Self {
        Self {
            seed: 1,
            jl_scale: 1.0,
            k_scale: 1.0,
            substeps_per_period: PlantOptions::default().substeps_per_period,
        }
    }
}

/// A ready plant with what belongs to it.
#[derive(Debug)]
pub struct Scenario {
    pub name: &'static str,
    pub description: &'static str,
    pub plant: Plant,
    /// Names of the actuated joints, in the plant's command order.
    pub joints: Vec<String>,
    /// The actuator configuration name of each actuated joint.
    pub actuators: Vec<String>,
    pub duration_s: f64,
    pub controller: ControllerSettings,
}

/// The friction fig8's rig has beyond the identified curve. ASSUMED (the paper only says
/// the friction model's error shows as about +-3 Nm in `tau_l^`): the identified level is
/// 10% low and there is an unmodelled viscous part.
pub const FIG8_UNMODELLED_FRICTION: (f64, f64) = (1.10, 2.0);

impl Scenario {
    pub fn build(
        name: &str,
        config: &SystemConfig,
        options: &ScenarioOptions,
    ) -> Result<Scenario, PlantError> {
        let ag1 = config.actuator("ag1").map_err(|e| PlantError::Value {
            context: format!("scenario {name}: {e}"),
            source: protocol::ValueError::new("actuator", f64::NAN, "ag1 must be configured"),
        })?;
        let plant_options = PlantOptions {
            seed: options.seed,
            substeps_per_period: options.substeps_per_period,
            ..PlantOptions::default()
        };
        let mismatch = ParamMismatch {
            jl_scale: options.jl_scale,
            k_scale: options.k_scale,
            ..ParamMismatch::default()
        };
        let paper = ControllerSettings {
            setpoint: "paper",
            friction_model: false,
        };
        let rig = |m: &ParamMismatch, quiet: bool| -> Result<Plant, PlantError> {
            if quiet {
                // Fig. 7's `tau_d = W = 0`: the same rig with friction and noise removed.
                let joint = crate::params::FlexibleJointParams::from_actuator(ag1, m)?
                    .without_friction()
                    .without_noise();
                Plant::rig(joint, ag1.jl_kg_m2 * m.jl_scale, plant_options)
            } else {
                Plant::rig_from_actuator(ag1, m, plant_options)
            }
        };
        let (name, description, plant, duration_s, controller) = match name {
            "fig7" => {
                let mut plant = rig(&mismatch, true)?;
                let motion = Motion::fig7();
                plant.set_script(0, LinkScript::Prescribed(motion))?;
                // The motion starts at full speed (20 deg x 2 pi/s = 2.19 rad/s); a motor at
                // rest would need ~500 Nm to catch up, beyond the drive. Start the motor
                // moving with the link, as in a run already under way (the metrics skip
                // the first 2 s anyway).
                plant.set_motor_state(0, 0.0, motion.at(0.0).omega_rad_per_s)?;
                (
                    "fig7",
                    "paper Fig. 7: prescribed link motion 20 sin(2 pi t) deg, no friction, gravity or noise",
                    plant,
                    10.0,
                    paper,
                )
            }
            "fig8" => {
                let (scale, viscous) = FIG8_UNMODELLED_FRICTION;
                let m = ParamMismatch {
                    identified_friction_scale: scale,
                    extra_viscous_nms_per_rad: viscous,
                    ..mismatch
                };
                let mut plant = rig(&m, false)?;
                plant.set_script(0, LinkScript::Grip(HumanGrip::fig8()))?;
                (
                    "fig8",
                    "paper Fig. 8-like: vertical axis, friction, sensor noise, a person moving the handle over +-60 deg",
                    plant,
                    20.0,
                    ControllerSettings {
                        setpoint: "paper",
                        friction_model: true,
                    },
                )
            }
            "rig-clamped" => {
                let mut plant = rig(&mismatch, false)?;
                plant.set_script(0, LinkScript::Clamped { theta_l_rad: 0.0 })?;
                ("rig-clamped", "test rig, link clamped", plant, 10.0, paper)
            }
            "rig-free" => {
                let plant = rig(&mismatch, false)?;
                (
                    "rig-free",
                    "test rig, link free",
                    plant,
                    10.0,
                    ControllerSettings {
                        setpoint: "const:0",
                        friction_model: true,
                    },
                )
            }
            "rig-pulse" => {
                let mut plant = rig(&mismatch, false)?;
                plant.set_script(
                    0,
                    LinkScript::Torque(Profile::Pulse {
                        start_s: 1.0,
                        duration_s: 0.2,
                        amplitude: 15.0,
                    }),
                )?;
                (
                    "rig-pulse",
                    "test rig, free link hit by a 15 Nm, 0.2 s torque pulse",
                    plant,
                    4.0,
                    ControllerSettings {
                        setpoint: "const:0",
                        friction_model: true,
                    },
                )
            }
            other => {
                return Err(PlantError::UnknownScenario {
                    name: other.to_owned(),
                    known: SCENARIO_NAMES.join(", "),
                });
            }
        };
        Ok(Scenario {
            name,
            description,
            plant,
            joints: vec![String::from("J1")],
            actuators: vec![String::from("ag1")],
            duration_s,
            controller,
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn every_named_scenario_builds_and_steps() {
        let config = SystemConfig::embedded().unwrap();
        for name in SCENARIO_NAMES {
            let mut s = Scenario::build(name, &config, &ScenarioOptions::default()).unwrap();
            assert_eq!(s.joints.len(), s.plant.actuated_joints().len());
            s.plant.step(&[0.0], 1e-3).unwrap();
        }
        let err = Scenario::build("fig9", &config, &ScenarioOptions::default()).unwrap_err();
        assert!(err.to_string().contains("fig9") && err.to_string().contains("fig7"));
    }

    #[test]
    fn fig7_is_noise_free_and_prescribed() {
        let config = SystemConfig::embedded().unwrap();
        let mut s = Scenario::build("fig7", &config, &ScenarioOptions::default()).unwrap();
        let sample = s.plant.step(&[0.0], 1e-3).unwrap().clone();
        assert_eq!(sample.sensors[0].tau_s_nm, sample.truth[0].tau_s_nm);
        let want = 20f64.to_radians() * (2.0 * std::f64::consts::PI * 1e-3).sin();
        assert!((sample.truth[0].theta_l_rad - want).abs() < 1e-12);
    }
}
