//! Named scenarios: a plant, its scripts and the controller settings that belong with
//! them, defined once so the in-memory `exo-lab scenario` runs and the distributed
//! `sim-plant run --scenario` runs are the same experiment.
//!
//! The paper's single-joint test rig (joint J1 on AG1, a local setpoint profile):
//! - `fig7`: the paper's simulation (docs/control.md section 9): the test rig with
//!   `tau_d = tau_g = W = 0`, the link moved along `thl = 20 sin(2 pi t)` deg,
//!   `tau_s^D = 20 sin(0.4 pi t)` Nm, 10 s.
//! - `fig8`: the experiment-like run: vertical axis, the rig's friction (with an assumed
//!   unmodelled part, so the controller's friction model is not exact), sensor noise W,
//!   law (5) with the friction model, a person moving the handle over +-60 deg.
//! - `rig-clamped`, `rig-free`: the rig's link held, or free, with the paper's setpoint.
//! - `rig-pulse`: free link hit by torque pulses (a disturbance-rejection check).
//!
//! The URDF arm (J1, J2, J4 on AG1, J3 on AG2, J5 passive and unmeasured), whose
//! setpoints come from the supervisor ([`ControllerSettings::setpoint`] is `None`). Both
//! start at rest at [`ARM_START_POSE_RAD`] with every flexible joint pre-deflected to
//! carry gravity ([`Plant::settle_at`]), so nothing jumps at `t = 0`, and a scripted user
//! holds every joint through a compliant joint-space grip ([`HumanGrip`], 300 Nm/rad and
//! 10 Nm s/rad, reference at the start pose; on the wrist a lighter one, see
//! [`ARM_WRIST_GRIP_STIFFNESS_NM_PER_RAD`]):
//! - `arm-hold`, the **transparency test**, 10 s: the user pushes every actuated joint
//!   slowly about the pose (0.10-0.20 rad at 0.10-0.18 Hz, different per joint, after a
//!   2 s ramp-in) and holds J5 at 0. Under the supervisor's transparent exercise
//!   (`tau_l^D = 0`, `tau_s^D = tau_g(q)`) the true interaction torque (truth `tau_l_nm`)
//!   on every joint should stay near zero: the user moves the arm without carrying it.
//! - `arm-sweep`, the **moving-arm test**, 12 s: as `arm-hold`, but the user swings
//!   every actuated joint through a large part of its range (0.4-0.6 rad at
//!   0.07-0.13 Hz, [`ARM_SWEEP_SWINGS`]), so the inertia each joint sees, `M_ii(q)`,
//!   changes as it would in an exercise (J1's by about 2x): the test of gain scheduling.
//! - `arm-wall`, the **range-of-motion wall test**, 8 s: the same start, the other joints
//!   held, and the user pushes J4 (elbow) from 0.9 rad to 2.4 rad along a smooth 4 s ramp
//!   starting at 1 s ([`RampGrip`]), then holds. The supervisor's J4 envelope ends at
//!   2.25 rad with a 0.1 rad wall margin, so its wall begins at 2.15 rad; the target is
//!   past it (and past the URDF's 2.3 rad hard limit, where the plant's end stop acts), so
//!   the wall must resist the push.
//!
//! For the loop benchmark (`exo-lab bench-loop`), which needs any number of joints:
//! - `bench`: one test rig per joint of the configuration (`[joints.*]`, in joint-number
//!   order), each with its joint's actuator, link clamped, the paper's setpoint. N joints
//!   are a configuration with N joints; `exo-lab bench-loop` writes one with every joint
//!   on AG1.

use arm_model::ArmModel;
use protocol::SystemConfig;
use serde::Serialize;

use crate::error::PlantError;
use crate::params::{ParamMismatch, PassiveJointParams};
use crate::plant::{Plant, PlantOptions};
use crate::script::{HumanGrip, LinkScript, Motion, Profile, RampGrip};

/// Names accepted by [`Scenario::build`].
pub const SCENARIO_NAMES: [&str; 10] = [
    "fig7",
    "fig8",
    "rig-clamped",
    "rig-free",
    "rig-pulse",
    "arm-hold",
    "arm-sweep",
    "arm-wall",
    "arm-force",
    "bench",
];

/// `arm-force`: the known force the scripted patient applies at the handle (base frame,
/// N) from [`ARM_FORCE_START_S`] on; the arm is otherwise free (no grip on J1..J4), so
/// the whole interaction is this force. ASSUMED values: a moderate push forward, inward
/// and up, 20.8 N in all, a fifth of the paper's 100 N budget.
pub const ARM_FORCE_N: [f64; 3] = [12.0, -8.0, 15.0];
pub const ARM_FORCE_START_S: f64 = 4.0;

/// The arm scenarios' start pose, J1..J5, rad: mid-range on every joint, inside each
/// joint's envelope, elbow bent 0.9 rad. J5 (passive) nominally at 0, where the
/// supervisor assumes it; the plant starts it where the user's wrist grip balances
/// gravity, a millirad or so from 0 (see [`ARM_WRIST_GRIP_STIFFNESS_NM_PER_RAD`]).
pub const ARM_START_POSE_RAD: [f64; 5] = [0.3, 0.4, 0.2, 0.9, 0.0];

/// The user's grip on each actuated arm joint, as on the rig in fig8 (ASSUMED: a firm
/// hold, mid-range of the 200-500 Nm/rad human-grip figure).
pub const ARM_GRIP_STIFFNESS_NM_PER_RAD: f64 = 300.0;
pub const ARM_GRIP_DAMPING_NMS_PER_RAD: f64 = 10.0;

/// The user's hold on the passive forearm rotation J5. ASSUMED, and lighter than the arm
/// grip on purpose: J5 carries only 0.00086 kg m^2, so 10 Nm s/rad would be an 11.6 kHz
/// pole (at the edge of what the plant's 10 kHz RK4 sub-steps integrate) that no human
/// wrist has. 20 Nm/rad with 0.2 Nm s/rad (plus the bearing's 0.2) is a damping ratio of
/// about 1.5; gravity's 0.03 Nm on J5 then deflects it by about 1.4 mrad.
pub const ARM_WRIST_GRIP_STIFFNESS_NM_PER_RAD: f64 = 20.0;
pub const ARM_WRIST_GRIP_DAMPING_NMS_PER_RAD: f64 = 0.2;

/// `arm-hold`'s pushes on J1..J4: (amplitude rad, frequency Hz) about the start pose,
/// different per joint so the joints' motions are not in phase.
pub const ARM_HOLD_PUSHES: [(f64, f64); 4] =
    [(0.15, 0.15), (0.10, 0.12), (0.20, 0.18), (0.15, 0.10)];

/// `arm-sweep`'s swings of J1..J4: (amplitude rad, frequency Hz) about the start pose.
/// ASSUMED: a therapist moving the arm through a large part of every joint's envelope,
/// inside each joint's angle limits and under each joint's speed limit (the fastest, J2,
/// peaks at 0.31 rad/s).
pub const ARM_SWEEP_SWINGS: [(f64, f64); 4] = [(0.4, 0.07), (0.5, 0.1), (0.5, 0.13), (0.6, 0.09)];

/// `arm-hold`'s ramp-in of the pushes, s (the hand starts from rest).
pub const ARM_HOLD_RAMP_S: f64 = 2.0;

/// `arm-wall`'s push of J4 (elbow): from the start angle to this target, past the
/// supervisor's wall at 2.15 rad (envelope `angle_max_rad` 2.25 minus `wall_margin_rad`
/// 0.1), along a smoothstep of [`ARM_WALL_RAMP_S`] from [`ARM_WALL_START_S`]. Peak hand
/// speed `1.5 x 1.5 rad / 4 s` = 0.56 rad/s, under J4's 1 rad/s envelope limit.
pub const ARM_WALL_TARGET_RAD: f64 = 2.4;
pub const ARM_WALL_START_S: f64 = 1.0;
pub const ARM_WALL_RAMP_S: f64 = 4.0;

/// Index of J4 (the elbow) in the arm's chain.
const ARM_ELBOW: usize = 3;

/// Controller settings that are part of a scenario's definition.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ControllerSettings {
    /// Local setpoint profile in the agent's text form (`paper` = `20 sin(0.4 pi t)` Nm);
    /// `None`: the agents follow the supervisor's setpoints (no `--setpoint` flag).
    pub setpoint: Option<&'static str>,
    /// Whether the controllers use the friction model (paper eq. 5), on the joints whose
    /// actuator has one in the configuration (AG2's is not known).
    pub friction_model: bool,
    /// The link inertia the agents design for (`joint-agent run --jl`): the rig's link
    /// in the rig scenarios; `None` on the arm, where each joint's configured
    /// `design_jl_kg_m2` applies.
    pub design_jl_kg_m2: Option<f64>,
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
    /// Whether the plant has a handle force sensor on its joints (the test rig has one,
    /// as in the paper's Fig. 8; the arm model does not): `sim-plant run` publishes its
    /// reading ([`crate::handle::HandleSensor`]) for the interaction-torque loop.
    pub handle_sensor: bool,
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
        let plant_options = PlantOptions {
            seed: options.seed,
            substeps_per_period: options.substeps_per_period,
            ..PlantOptions::default()
        };
        // The rig scenarios' agents design for the rig's link (the actuator's jl).
        let rig_jl_kg_m2 = config.actuator("ag1").ok().map(|a| a.jl_kg_m2);
        let mismatch = ParamMismatch {
            jl_scale: options.jl_scale,
            k_scale: options.k_scale,
            ..ParamMismatch::default()
        };
        let paper = ControllerSettings {
            setpoint: Some("paper"),
            friction_model: false,
            design_jl_kg_m2: rig_jl_kg_m2,
        };
        let rig = |m: &ParamMismatch, quiet: bool| -> Result<Plant, PlantError> {
            let ag1 = config.actuator("ag1").map_err(|e| PlantError::Value {
                context: format!("scenario {name}: {e}"),
                source: protocol::ValueError::new("actuator", f64::NAN, "ag1 must be configured"),
            })?;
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
        let rig_layout = || Layout {
            joints: vec![String::from("J1")],
            actuators: vec![String::from("ag1")],
        };
        // The arm's agents follow the supervisor. No friction model: it is one flag for
        // every agent, and J3's AG2 has none in the configuration (an agent refuses
        // `--friction-model` then); the disturbance estimate carries AG1's friction.
        let supervised = ControllerSettings {
            setpoint: None,
            friction_model: true,
            design_jl_kg_m2: None,
        };
        let (name, description, plant, layout, duration_s, controller) = match name {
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
                    rig_layout(),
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
                    rig_layout(),
                    20.0,
                    ControllerSettings {
                        setpoint: Some("paper"),
                        friction_model: true,
                        design_jl_kg_m2: rig_jl_kg_m2,
                    },
                )
            }
            "rig-clamped" => {
                let mut plant = rig(&mismatch, false)?;
                plant.set_script(0, LinkScript::Clamped { theta_l_rad: 0.0 })?;
                (
                    "rig-clamped",
                    "test rig, link clamped",
                    plant,
                    rig_layout(),
                    10.0,
                    paper,
                )
            }
            "rig-free" => {
                let plant = rig(&mismatch, false)?;
                (
                    "rig-free",
                    "test rig, link free",
                    plant,
                    rig_layout(),
                    10.0,
                    ControllerSettings {
                        setpoint: Some("const:0"),
                        friction_model: true,
                        design_jl_kg_m2: rig_jl_kg_m2,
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
                    rig_layout(),
                    4.0,
                    ControllerSettings {
                        setpoint: Some("const:0"),
                        friction_model: true,
                        design_jl_kg_m2: rig_jl_kg_m2,
                    },
                )
            }
            "arm-hold" => {
                let scripts = arm_pushed_scripts(&ARM_HOLD_PUSHES);
                let (plant, layout) = arm(config, &mismatch, plant_options, scripts)?;
                (
                    "arm-hold",
                    "arm transparency test: at rest at a mid-range pose, a user holds every joint (300 Nm/rad grip) and pushes J1..J4 slowly by 0.10-0.20 rad; under the transparent exercise (tau_l^D = 0, tau_s^D = tau_g) the true interaction torque should stay near zero",
                    plant,
                    layout,
                    10.0,
                    supervised,
                )
            }
            "arm-sweep" => {
                let scripts = arm_pushed_scripts(&ARM_SWEEP_SWINGS);
                let (plant, layout) = arm(config, &mismatch, plant_options, scripts)?;
                (
                    "arm-sweep",
                    "moving-arm test: from the mid-range pose a user holds every joint (300 Nm/rad grip) and swings J1..J4 by 0.4-0.6 rad at 0.07-0.13 Hz, so each joint's link inertia M_ii(q) changes along the way; under the transparent exercise the true interaction torque should stay near zero",
                    plant,
                    layout,
                    12.0,
                    supervised,
                )
            }
            "arm-force" => {
                let mut scripts = arm_hold_scripts();
                for script in scripts.iter_mut().take(ARM_ELBOW + 1) {
                    *script = LinkScript::Free;
                }
                let (mut plant, layout) = arm(config, &mismatch, plant_options, scripts)?;
                plant.set_contact_forces(vec![crate::script::ContactForce {
                    frame: String::from("handle"),
                    force_world_n: ARM_FORCE_N,
                    scale: Profile::Step {
                        time_s: ARM_FORCE_START_S,
                        before: 0.0,
                        after: 1.0,
                    },
                }])?;
                (
                    "arm-force",
                    "patient-force test: the arm free but for the wrist, at rest at the mid-range pose; from 4 s the patient pushes the handle with a known 20.8 N force (ARM_FORCE_N); run the supervisor with a handle spring (--start-exercise) to hold the arm against it and compare its force estimate",
                    plant,
                    layout,
                    9.0,
                    supervised,
                )
            }
            "arm-wall" => {
                let mut scripts = arm_hold_scripts();
                scripts[ARM_ELBOW] = LinkScript::RampGrip(RampGrip {
                    from_rad: ARM_START_POSE_RAD[ARM_ELBOW],
                    to_rad: ARM_WALL_TARGET_RAD,
                    start_s: ARM_WALL_START_S,
                    ramp_s: ARM_WALL_RAMP_S,
                    stiffness_nm_per_rad: ARM_GRIP_STIFFNESS_NM_PER_RAD,
                    damping_nms_per_rad: ARM_GRIP_DAMPING_NMS_PER_RAD,
                });
                let (plant, layout) = arm(config, &mismatch, plant_options, scripts)?;
                (
                    "arm-wall",
                    "arm range-of-motion wall test: from the mid-range pose a user pushes J4 (elbow) from 0.9 rad to 2.4 rad over 4 s, past the envelope's wall at 2.15 rad, and holds; the other joints held",
                    plant,
                    layout,
                    8.0,
                    supervised,
                )
            }
            "bench" => {
                let (plant, layout) = rig_bank(config, &mismatch, plant_options)?;
                (
                    "bench",
                    "loop benchmark: one clamped test rig per configured joint, each with its joint's actuator, the paper's setpoint",
                    plant,
                    layout,
                    10.0,
                    ControllerSettings {
                        setpoint: Some("paper"),
                        friction_model: true,
                        // Each joint's configured design (the link is clamped: its
                        // inertia does not enter the loop).
                        design_jl_kg_m2: None,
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
            joints: layout.joints,
            actuators: layout.actuators,
            duration_s,
            controller,
            handle_sensor: matches!(
                name,
                "fig7" | "fig8" | "rig-clamped" | "rig-free" | "rig-pulse"
            ),
        })
    }
}

/// The actuated joints of a scenario's plant and their actuators, in command order.
struct Layout {
    joints: Vec<String>,
    actuators: Vec<String>,
}

/// One clamped rig per configured joint, in joint-number order, each with its joint's
/// actuator (moved by `mismatch`).
fn rig_bank(
    config: &SystemConfig,
    mismatch: &ParamMismatch,
    options: PlantOptions,
) -> Result<(Plant, Layout), PlantError> {
    let mut named: Vec<(protocol::JointId, &str)> = Vec::with_capacity(config.joints.len());
    for (name, joint) in &config.joints {
        let id = name
            .parse::<protocol::JointId>()
            .map_err(|e| PlantError::Value {
                context: format!("scenario bench: joint {name}: {e}"),
                source: protocol::ValueError::new("joint", f64::NAN, "must be J1 .. J32"),
            })?;
        named.push((id, joint.actuator.as_str()));
    }
    named.sort_by_key(|(id, _)| *id);
    let mut rigs = Vec::with_capacity(named.len());
    for (id, _) in &named {
        let actuator = config
            .joint_actuator(&id.to_string())
            .map_err(|e| PlantError::Config(Box::new(e)))?;
        rigs.push((
            crate::params::FlexibleJointParams::from_actuator(actuator, mismatch)?,
            actuator.jl_kg_m2 * mismatch.jl_scale,
        ));
    }
    let mut plant = Plant::rig_bank(rigs, options)?;
    for j in 0..named.len() {
        plant.set_script(j, LinkScript::Clamped { theta_l_rad: 0.0 })?;
    }
    let layout = Layout {
        joints: named.iter().map(|(id, _)| id.to_string()).collect(),
        actuators: named.iter().map(|(_, a)| (*a).to_owned()).collect(),
    };
    Ok((plant, layout))
}

/// The user holding every arm joint still at [`ARM_START_POSE_RAD`]: a grip with no
/// motion (amplitude 0) on J1..J4, the lighter wrist hold on J5.
fn arm_hold_scripts() -> [LinkScript; 5] {
    let hold = |offset_rad: f64, stiffness_nm_per_rad: f64, damping_nms_per_rad: f64| {
        LinkScript::Grip(HumanGrip {
            amplitude_rad: 0.0,
            frequency_hz: 0.0,
            offset_rad,
            ramp_s: 0.0,
            stiffness_nm_per_rad,
            damping_nms_per_rad,
        })
    };
    let arm = |j: usize| {
        hold(
            ARM_START_POSE_RAD[j],
            ARM_GRIP_STIFFNESS_NM_PER_RAD,
            ARM_GRIP_DAMPING_NMS_PER_RAD,
        )
    };
    [
        arm(0),
        arm(1),
        arm(2),
        arm(3),
        hold(
            ARM_START_POSE_RAD[4],
            ARM_WRIST_GRIP_STIFFNESS_NM_PER_RAD,
            ARM_WRIST_GRIP_DAMPING_NMS_PER_RAD,
        ),
    ]
}

/// [`arm_hold_scripts`] with the user pushing J1..J4 about the pose by `pushes`
/// ((amplitude rad, frequency Hz) per joint), ramped in over [`ARM_HOLD_RAMP_S`].
fn arm_pushed_scripts(pushes: &[(f64, f64); 4]) -> [LinkScript; 5] {
    let mut scripts = arm_hold_scripts();
    for (script, &(amplitude_rad, frequency_hz)) in scripts.iter_mut().zip(pushes) {
        if let LinkScript::Grip(grip) = script {
            grip.amplitude_rad = amplitude_rad;
            grip.frequency_hz = frequency_hz;
            grip.ramp_s = ARM_HOLD_RAMP_S;
        }
    }
    scripts
}

/// The exoskeleton on the URDF arm with `scripts` on its joints, at rest at the start
/// pose: every flexible joint carries its static link torque in its spring, and every
/// passive joint sits where its script's grip balances gravity.
fn arm(
    config: &SystemConfig,
    mismatch: &ParamMismatch,
    options: PlantOptions,
    scripts: [LinkScript; 5],
) -> Result<(Plant, Layout), PlantError> {
    let model = match config.exoskeleton.side {
        protocol::ArmSide::Right => ArmModel::embedded_right_arm()?,
        protocol::ArmSide::Left => ArmModel::embedded_right_arm()?.mirrored(),
    };
    // What `Plant::exoskeleton` makes flexible: the model's joints the configuration names.
    let (joints, actuators): (Vec<String>, Vec<String>) = model
        .joint_names()
        .iter()
        .filter_map(|name| {
            config
                .joints
                .get(name)
                .map(|joint| (name.clone(), joint.actuator.clone()))
        })
        .unzip();
    let passive = PassiveJointParams::default();
    let mut plant = Plant::exoskeleton(model, config, mismatch, passive, options)?;
    if plant.dof() != scripts.len() {
        return Err(PlantError::DriveCount {
            got: scripts.len(),
            dof: plant.dof(),
        });
    }
    for (j, script) in scripts.iter().enumerate() {
        plant.set_script(j, *script)?;
    }
    let mut pose_rad = ARM_START_POSE_RAD;
    let actuated = plant.actuated_joints().to_vec();
    if let Some(model) = plant.arm_model() {
        // A passive joint at rest balances its grip, its centring spring and gravity:
        // `k_g (offset - q) + k_p (rest - q) + tau_g(q) = 0`. Gravity hardly changes over
        // the millirad this moves the joint, so a few fixed-point passes converge.
        for _ in 0..4 {
            let tau_g_nm = model.gravity_torques_nm(&pose_rad);
            for (j, script) in scripts.iter().enumerate() {
                if actuated.contains(&j) {
                    continue;
                }
                if let LinkScript::Grip(grip) = script {
                    let k_sum = grip.stiffness_nm_per_rad + passive.stiffness_nm_per_rad;
                    if k_sum > 0.0 {
                        pose_rad[j] = (grip.stiffness_nm_per_rad * grip.offset_rad
                            + passive.stiffness_nm_per_rad * passive.rest_rad
                            + tau_g_nm[j])
                            / k_sum;
                    }
                }
            }
        }
    }
    plant.settle_at(&pose_rad)?;
    Ok((plant, Layout { joints, actuators }))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn bench_has_one_rig_per_configured_joint_in_number_order() {
        let mut config = SystemConfig::embedded().unwrap();
        let s = Scenario::build("bench", &config, &ScenarioOptions::default()).unwrap();
        assert_eq!(s.joints, ["J1", "J2", "J3", "J4"]);
        assert_eq!(s.actuators, ["ag1", "ag1", "ag2", "ag1"]);
        assert_eq!(s.controller.setpoint, Some("paper"));
        // Twelve joints: J10..J12 sort after J9, not after J1.
        let j2 = config.joints["J2"].clone();
        for n in 5..=12 {
            config.joints.insert(format!("J{n}"), j2.clone());
        }
        let mut s = Scenario::build("bench", &config, &ScenarioOptions::default()).unwrap();
        let expected: Vec<String> = (1..=12).map(|n| format!("J{n}")).collect();
        assert_eq!(s.joints, expected);
        assert_eq!(s.plant.actuated_joints().len(), 12);
        let sample = s.plant.step(&[1.0; 12], 1e-3).unwrap();
        // Clamped links: they stay where the script holds them.
        assert!(sample.truth.iter().all(|t| t.theta_l_rad == 0.0));
    }

    #[test]
    fn every_named_scenario_builds_and_steps() {
        let config = SystemConfig::embedded().unwrap();
        for name in SCENARIO_NAMES {
            let mut s = Scenario::build(name, &config, &ScenarioOptions::default()).unwrap();
            assert_eq!(s.joints.len(), s.plant.actuated_joints().len());
            let zero = vec![0.0; s.joints.len()];
            s.plant.step(&zero, 1e-3).unwrap();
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

    #[test]
    fn arm_scenarios_run_the_four_actuated_joints_under_the_supervisor() {
        let config = SystemConfig::embedded().unwrap();
        for name in ["arm-hold", "arm-sweep", "arm-wall"] {
            let s = Scenario::build(name, &config, &ScenarioOptions::default()).unwrap();
            assert_eq!(s.joints, ["J1", "J2", "J3", "J4"], "{name}");
            assert_eq!(s.actuators, ["ag1", "ag1", "ag2", "ag1"], "{name}");
            assert_eq!(s.plant.actuated_joints(), &[0, 1, 2, 3], "{name}");
            assert_eq!(s.plant.dof(), 5, "{name}");
            assert_eq!(s.controller.setpoint, None, "{name}");
            assert!(s.plant.arm_model().is_some());
        }
        // The rig scenarios keep their local profiles.
        for (name, setpoint) in [("fig7", "paper"), ("rig-free", "const:0")] {
            let s = Scenario::build(name, &config, &ScenarioOptions::default()).unwrap();
            assert_eq!(s.controller.setpoint, Some(setpoint));
            assert_eq!(s.joints, ["J1"]);
        }
    }

    #[test]
    fn arm_hold_starts_settled_springs_carrying_gravity() {
        let config = SystemConfig::embedded().unwrap();
        let s = Scenario::build("arm-hold", &config, &ScenarioOptions::default()).unwrap();
        let sample = s.plant.sample();
        let q: Vec<f64> = sample.truth.iter().map(|t| t.theta_l_rad).collect();
        for j in 0..4 {
            assert_eq!(q[j], ARM_START_POSE_RAD[j], "joint {j}");
        }
        // J5 sits where the wrist grip balances gravity: near 0, not at it.
        assert!(q[4] != 0.0 && q[4].abs() < 5e-3, "{}", q[4]);
        let tau_g = s.plant.arm_model().unwrap().gravity_torques_nm(&q);
        assert!(tau_g.iter().take(4).all(|g| g.abs() > 0.1), "{tau_g}");
        for (j, truth) in sample.truth.iter().enumerate() {
            approx::assert_relative_eq!(truth.tau_g_nm, tau_g[j], epsilon = 1e-12);
            assert_eq!(truth.omega_l_rad_per_s, 0.0);
            // The link at rest: its net torque is zero, nothing accelerates (J5's
            // fixed point leaves ~1e-11 Nm on its 0.00086 kg m^2).
            assert!(
                truth.alpha_l_rad_per_s2.abs() < 1e-6,
                "joint {j}: {truth:?}"
            );
            if j < 4 {
                // The user's grip is relaxed and the spring carries gravity.
                assert!(truth.tau_l_nm.abs() < 1e-12, "joint {j}: {truth:?}");
                approx::assert_relative_eq!(truth.tau_s_nm, tau_g[j], epsilon = 1e-9);
            } else {
                approx::assert_relative_eq!(truth.tau_l_nm, -tau_g[j], epsilon = 1e-9);
            }
        }
    }

    #[test]
    fn arm_hold_motors_at_the_settled_spring_torques_do_not_jump() {
        let config = SystemConfig::embedded().unwrap();
        let mut s = Scenario::build("arm-hold", &config, &ScenarioOptions::default()).unwrap();
        let start = s.plant.sample().clone();
        // What a transparent controller at t = 0 applies: the motor balances the spring.
        let tau_m: Vec<f64> = s
            .plant
            .actuated_joints()
            .iter()
            .map(|&j| -start.truth[j].tau_joint_nm)
            .collect();
        for _ in 0..20 {
            s.plant.step(&tau_m, 1e-3).unwrap();
        }
        let after = s.plant.sample();
        for (j, (a, b)) in start.truth.iter().zip(&after.truth).enumerate() {
            // The pushes ramp in from rest: after 20 ms their reference has moved ~1 urad.
            assert!(
                (a.theta_l_rad - b.theta_l_rad).abs() < 1e-5,
                "joint {j}: {b:?}"
            );
            assert!(b.omega_l_rad_per_s.abs() < 1e-3, "joint {j}: {b:?}");
            assert!((a.tau_s_nm - b.tau_s_nm).abs() < 1e-2, "joint {j}: {b:?}");
        }
        // Without the settling, the same motors would let the arm fall: a test that
        // can fail. Motor sides at the link angles carry nothing.
        let mut unsettled =
            Scenario::build("arm-hold", &config, &ScenarioOptions::default()).unwrap();
        for j in 0..4 {
            let q = unsettled.plant.sample().truth[j].theta_l_rad;
            unsettled.plant.set_motor_state(j, q, 0.0).unwrap();
        }
        for _ in 0..20 {
            unsettled.plant.step(&tau_m, 1e-3).unwrap();
        }
        let moved = (0..4)
            .map(|j| {
                (unsettled.plant.sample().truth[j].theta_l_rad - start.truth[j].theta_l_rad).abs()
            })
            .fold(0.0, f64::max);
        assert!(moved > 1e-3, "{moved}");
    }

    #[test]
    fn arm_hold_pushes_every_joint_and_arm_wall_pushes_j4_past_the_wall() {
        let config = SystemConfig::embedded().unwrap();
        let hold = Scenario::build("arm-hold", &config, &ScenarioOptions::default()).unwrap();
        for (j, &pose_rad) in ARM_START_POSE_RAD.iter().enumerate().take(4) {
            let LinkScript::Grip(grip) = *hold.plant.script(j).unwrap() else {
                panic!("joint {j} is not gripped");
            };
            assert_eq!(grip.offset_rad, pose_rad);
            assert_eq!(grip.stiffness_nm_per_rad, 300.0);
            assert!((0.1..=0.2).contains(&grip.amplitude_rad), "{grip:?}");
            assert!((0.1..=0.2).contains(&grip.frequency_hz), "{grip:?}");
            assert_eq!(grip.reference_at(0.0).theta_rad, pose_rad);
        }
        let LinkScript::Grip(wrist) = *hold.plant.script(4).unwrap() else {
            panic!("J5 is not held");
        };
        assert_eq!((wrist.offset_rad, wrist.amplitude_rad), (0.0, 0.0));

        let wall = Scenario::build("arm-wall", &config, &ScenarioOptions::default()).unwrap();
        let LinkScript::RampGrip(push) = *wall.plant.script(ARM_ELBOW).unwrap() else {
            panic!("J4 is not pushed");
        };
        let envelope = config.joints["J4"].envelope.as_ref().unwrap();
        let wall_start_rad = envelope.angle_max_rad - envelope.wall_margin_rad;
        assert_eq!(
            push.reference_at(0.0).theta_rad,
            ARM_START_POSE_RAD[ARM_ELBOW]
        );
        assert!(push.reference_at(wall.duration_s).theta_rad > wall_start_rad + 0.2);
        // The target is reached and held for the last 3 s of the run.
        assert_eq!(
            push.reference_at(wall.duration_s - 3.0).theta_rad,
            ARM_WALL_TARGET_RAD
        );
        for j in [0, 1, 2] {
            let LinkScript::Grip(grip) = *wall.plant.script(j).unwrap() else {
                panic!("joint {j} is not held");
            };
            assert_eq!(grip.amplitude_rad, 0.0);
        }
    }
}
