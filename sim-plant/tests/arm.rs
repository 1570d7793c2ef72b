//! The URDF arm with its four flexible joints and the passive wrist.

// Tests fail loudly on a broken fixture; that is what unwrap is for here.
#![allow(clippy::unwrap_used)]

use arm_model::ArmModel;
use protocol::SystemConfig;
use sim_plant::{
    ContactForce, FlexibleJointParams, JointDrive, LinkScript, Motion, ParamMismatch,
    PassiveJointParams, Plant, PlantOptions, PlantSample, Profile,
};

const PERIOD_S: f64 = 1e-3;
const POSE_RAD: [f64; 5] = [0.3, 0.4, 0.2, 1.0, 0.1];

fn exoskeleton(options: PlantOptions) -> Plant {
    Plant::exoskeleton(
        ArmModel::embedded_right_arm().unwrap(),
        &SystemConfig::embedded().unwrap(),
        &ParamMismatch::default(),
        PassiveJointParams::default(),
        options,
    )
    .unwrap()
}

/// The arm with lossless joints: no damping, no friction, no noise, no end stops.
fn lossless_arm() -> Plant {
    let config = SystemConfig::embedded().unwrap();
    let model = ArmModel::embedded_right_arm().unwrap();
    let mut drives = Vec::new();
    for name in model.joint_names() {
        drives.push(match config.joint_actuator(name) {
            Ok(actuator) => {
                let mut p = FlexibleJointParams::from_actuator(actuator, &ParamMismatch::default())
                    .unwrap()
                    .without_friction()
                    .without_noise();
                p.c_nms_per_rad = 0.0;
                JointDrive::Flexible(p)
            }
            Err(_) => JointDrive::Passive(PassiveJointParams {
                damping_nms_per_rad: 0.0,
                ..PassiveJointParams::default()
            }),
        });
    }
    let options = PlantOptions {
        joint_stops: None,
        ..PlantOptions::default()
    };
    Plant::arm(model, drives, options).unwrap()
}

fn flexible(plant: &Plant, joint: usize) -> FlexibleJointParams {
    match plant.drive(joint).unwrap() {
        JointDrive::Flexible(p) => *p,
        JointDrive::Passive(_) => panic!("joint {joint} is passive"),
    }
}

#[test]
fn exoskeleton_maps_configured_joints_to_actuators_and_j5_to_passive() {
    let plant = exoskeleton(PlantOptions::default());
    assert_eq!(plant.dof(), 5);
    assert_eq!(plant.actuated_joints(), &[0, 1, 2, 3]);
    assert_eq!(flexible(&plant, 0).k_nm_per_rad, 6300.0);
    assert_eq!(flexible(&plant, 2).k_nm_per_rad, 3500.0);
    assert!(matches!(plant.drive(4).unwrap(), JointDrive::Passive(_)));
    assert_eq!(plant.sample().sensors.len(), 4);
    assert_eq!(plant.sample().truth.len(), 5);
}

#[test]
fn motors_holding_the_settled_pose_keep_the_arm_at_rest() {
    let mut plant = exoskeleton(PlantOptions::default());
    // The passive wrist cannot be held by a motor: clamp it at the pose.
    plant
        .set_script(
            4,
            LinkScript::Clamped {
                theta_l_rad: POSE_RAD[4],
            },
        )
        .unwrap();
    let holding = plant.settle_at(&POSE_RAD).unwrap();
    let tau_g = plant.arm_model().unwrap().gravity_torques_nm(&POSE_RAD);
    for (i, &j) in plant.actuated_joints().iter().enumerate() {
        // Holding still takes tau_s = tau_g, so tau_m = -tau_g.
        approx::assert_relative_eq!(holding[i], -tau_g[j], epsilon = 1e-9);
        approx::assert_relative_eq!(plant.sample().truth[j].tau_s_nm, tau_g[j], epsilon = 1e-9);
    }
    assert!(tau_g.iter().take(4).any(|g| g.abs() > 1.0), "{tau_g}");
    let e0 = plant.energy_j().unwrap();
    for _ in 0..2000 {
        plant.step(&holding, PERIOD_S).unwrap();
    }
    let s = plant.sample();
    for (j, truth) in s.truth.iter().enumerate() {
        assert!(
            (truth.theta_l_rad - POSE_RAD[j]).abs() < 1e-9,
            "joint {j}: {truth:?}"
        );
        assert!(truth.omega_l_rad_per_s.abs() < 1e-9, "joint {j}: {truth:?}");
    }
    assert!((plant.energy_j().unwrap() - e0).abs() < 1e-9);
    // The sensors read gravity through the noise.
    for (i, &j) in plant.actuated_joints().iter().enumerate() {
        assert!((s.sensors[i].tau_s_nm - tau_g[j]).abs() < 2.0);
    }
}

#[test]
fn lossless_arm_conserves_energy_while_it_falls() {
    let mut plant = lossless_arm();
    plant.settle_at(&POSE_RAD).unwrap();
    let e0 = plant.energy_j().unwrap();
    let mut max_drift = 0.0f64;
    let mut max_kinetic = 0.0f64;
    for _ in 0..1000 {
        let s = plant.step(&[0.0; 4], PERIOD_S).unwrap();
        let speed = s
            .truth
            .iter()
            .map(|t| t.omega_l_rad_per_s.abs())
            .fold(0.0, f64::max);
        max_kinetic = max_kinetic.max(speed);
        max_drift = max_drift.max((plant.energy_j().unwrap() - e0).abs());
    }
    let state = plant.state();
    println!(
        "lossless fall: max energy drift {max_drift:.3e} J, final q {:?}",
        state.theta_l_rad
    );
    // It really fell (joints moved by tenths of a radian) and the energy held.
    assert!(max_kinetic > 0.5, "{max_kinetic}");
    assert!(max_drift < 1e-6, "{max_drift}");
}

#[test]
fn damping_and_friction_only_ever_remove_energy() {
    let options = PlantOptions::default();
    let mut plant = exoskeleton(options);
    plant.settle_at(&POSE_RAD).unwrap();
    let mut energy = plant.energy_j().unwrap();
    for _ in 0..1500 {
        plant.step(&[0.0; 4], PERIOD_S).unwrap();
        let e = plant.energy_j().unwrap();
        assert!(
            e <= energy + 1e-9,
            "energy rose from {energy} to {e} at {}",
            plant.time_s()
        );
        energy = e;
    }
}

/// `M qdd + C qd - (tau_l + tau_g + tau_stop - T)` for every joint of a sample.
fn residuals(plant: &Plant, s: &PlantSample) -> Vec<f64> {
    let model = plant.arm_model().unwrap();
    let q: Vec<f64> = s.truth.iter().map(|t| t.theta_l_rad).collect();
    let qd: Vec<f64> = s.truth.iter().map(|t| t.omega_l_rad_per_s).collect();
    let qdd: Vec<f64> = s.truth.iter().map(|t| t.alpha_l_rad_per_s2).collect();
    let m = model.mass_matrix(&q);
    let cqd = model.coriolis_torques_nm(&q, &qd);
    let tau_g = model.gravity_torques_nm(&q);
    (0..q.len())
        .map(|i| {
            let t = &s.truth[i];
            (0..q.len()).map(|j| m[(i, j)] * qdd[j]).sum::<f64>() + cqd[i]
                - (t.tau_l_nm + tau_g[i] + t.tau_stop_nm - t.tau_joint_nm)
        })
        .collect()
}

#[test]
fn prescribed_joint_and_contact_force_keep_every_link_equation_closed() {
    let mut plant = exoskeleton(PlantOptions::default());
    let holding = plant.settle_at(&POSE_RAD).unwrap();
    let motion = Motion::Sine {
        amplitude_rad: 0.2,
        frequency_hz: 0.5,
        offset_rad: POSE_RAD[1],
    };
    plant.set_script(1, LinkScript::Prescribed(motion)).unwrap();
    let force = [5.0, -3.0, -20.0];
    plant
        .set_contact_forces(vec![ContactForce {
            frame: String::from("handle"),
            force_world_n: force,
            scale: Profile::Constant { value: 1.0 },
        }])
        .unwrap();
    for _ in 0..1500 {
        let s = plant.step(&holding, PERIOD_S).unwrap().clone();
        assert_eq!(s.truth[1].theta_l_rad, motion.at(s.time_s).theta_rad);
        for (j, r) in residuals(&plant, &s).iter().enumerate() {
            assert!(r.abs() < 1e-8, "joint {j} residual {r} at {}", s.time_s);
        }
        // On the free joints the interaction torque is exactly J^T F.
        let q: Vec<f64> = s.truth.iter().map(|t| t.theta_l_rad).collect();
        let jacobian = plant
            .arm_model()
            .unwrap()
            .point_jacobian(&q, "handle")
            .unwrap();
        for j in [0, 2, 3, 4] {
            let expected: f64 = (0..3).map(|r| jacobian[(r, j)] * force[r]).sum();
            assert!((s.truth[j].tau_l_nm - expected).abs() < 1e-9, "joint {j}");
        }
    }
    let err = plant
        .set_contact_forces(vec![ContactForce {
            frame: String::from("no_such_frame"),
            force_world_n: force,
            scale: Profile::Zero,
        }])
        .unwrap_err()
        .to_string();
    assert!(err.contains("no_such_frame"), "{err}");
}

/// Free-free resonance of J1 with the other links clamped, around the settled pose.
fn j1_resonance_hz(pose: [f64; 5]) -> (f64, f64) {
    let mut plant = exoskeleton(PlantOptions {
        joint_stops: None,
        ..PlantOptions::default()
    });
    let p = FlexibleJointParams::from_actuator(
        SystemConfig::embedded().unwrap().actuator("ag1").unwrap(),
        &ParamMismatch::default(),
    )
    .unwrap()
    .without_friction()
    .without_noise();
    // Ideal J1 so the measurement sees only the two-mass mode; J2..J5 clamped.
    let model = ArmModel::embedded_right_arm().unwrap();
    let mut drives: Vec<JointDrive> = (0..5).map(|j| *plant.drive(j).unwrap()).collect();
    drives[0] = JointDrive::Flexible(p);
    plant = Plant::arm(model, drives, *plant.options()).unwrap();
    for (j, &theta) in pose.iter().enumerate().skip(1) {
        plant
            .set_script(j, LinkScript::Clamped { theta_l_rad: theta })
            .unwrap();
    }
    let holding = plant.settle_at(&pose).unwrap();
    let jl = plant.arm_model().unwrap().mass_matrix(&pose)[(0, 0)];
    // Released with 20 Nm of extra deflection.
    plant
        .set_link_state(0, pose[0] + 20.0 / 6300.0, 0.0)
        .unwrap();
    let mut t = Vec::new();
    let mut y = Vec::new();
    for _ in 0..500 {
        let s = plant.step(&holding, PERIOD_S).unwrap();
        t.push(s.time_s);
        y.push(s.truth[0].tau_s_nm + holding[0]);
    }
    let crossings: Vec<f64> = (1..y.len())
        .filter(|&i| (y[i - 1] < 0.0) != (y[i] < 0.0))
        .map(|i| t[i - 1] + (t[i] - t[i - 1]) * y[i - 1] / (y[i - 1] - y[i]))
        .collect();
    let damped_hz =
        (crossings.len() - 1) as f64 / (2.0 * (crossings[crossings.len() - 1] - crossings[0]));
    let zeta = p.damping_ratio(jl);
    (
        damped_hz,
        p.natural_frequency_hz(jl) * (1.0 - zeta * zeta).sqrt(),
    )
}

#[test]
fn link_inertia_and_so_the_resonance_follow_the_pose() {
    let extended = j1_resonance_hz([0.3, 0.4, 0.2, 0.1, 0.0]);
    let flexed = j1_resonance_hz([0.3, 0.4, 0.2, 2.2, 0.0]);
    println!(
        "J1 resonance: elbow extended {extended:?} Hz, flexed {flexed:?} Hz (measured, two-mass)"
    );
    for (measured, analytic) in [extended, flexed] {
        assert!(
            (measured / analytic - 1.0).abs() < 0.01,
            "{measured} vs {analytic}"
        );
    }
    assert!((flexed.0 / extended.0 - 1.0).abs() > 0.02);
}

#[test]
fn arm_trace_is_deterministic_bit_for_bit() {
    let trace = || {
        let mut plant = exoskeleton(PlantOptions {
            seed: 99,
            ..PlantOptions::default()
        });
        let holding = plant.settle_at(&POSE_RAD).unwrap();
        plant
            .set_script(3, LinkScript::Grip(sim_plant::HumanGrip::fig8()))
            .unwrap();
        let mut out = Vec::new();
        for i in 0..500 {
            let wobble = 5.0 * (i as f64 * 0.01).sin();
            let cmd: Vec<f64> = holding.iter().map(|h| h + wobble).collect();
            let s = plant.step(&cmd, PERIOD_S).unwrap();
            for x in &s.sensors {
                out.extend([
                    x.tau_s_nm.to_bits(),
                    x.encoder_count as u64,
                    x.theta_l_rad.to_bits(),
                ]);
            }
            for x in &s.truth {
                out.extend(
                    [x.theta_l_rad, x.tau_l_nm, x.tau_g_nm, x.tau_joint_nm].map(f64::to_bits),
                );
            }
        }
        out
    };
    assert_eq!(trace(), trace());
}

#[test]
fn arm_rejects_wrong_drive_and_command_counts() {
    let model = ArmModel::embedded_right_arm().unwrap();
    let err = Plant::arm(model, vec![], PlantOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("0 joint drives") && err.contains("5 joints"),
        "{err}"
    );
    let mut plant = exoskeleton(PlantOptions::default());
    let err = plant.step(&[0.0; 5], PERIOD_S).unwrap_err().to_string();
    assert!(err.contains("4 actuated"), "{err}");
    let err = plant.set_motor_state(4, 0.0, 0.0).unwrap_err().to_string();
    assert!(err.contains("passive"), "{err}");
}
