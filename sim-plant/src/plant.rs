//! The plant: link-side rigid-body dynamics (the single-joint rig, a bank of independent
//! rigs, or the URDF arm), one flexible motor side per actuated joint, the scripted
//! environment, and the sensors; integrated by RK4 sub-steps under a zero-order hold of
//! the motor command.
//!
//! Equations (docs/control.md section 1, extended to the multibody link side of section 8):
//!
//! ```text
//! M(q) q'' + C(q, q') q' = tau_g(q) + tau_l + tau_stop - T        (all joints)
//! Jm_i thm_i''           = sat(tau_m_i) + tau_d_i(thm_i') + T_i    (actuated joints)
//! T_i = spring_i(q_i - thm_i) + c_i (q_i' - thm_i')               (flexible joint)
//! T_i = k_p (q_i - rest) + c_p q_i'                               (passive joint)
//! ```
//!
//! Joints whose script imposes the motion (clamped, prescribed) are not integrated on the
//! link side: their angle, velocity and acceleration come from the script, the remaining
//! joints' accelerations are solved with those imposed, and the torque the environment
//! supplies is what closes the imposed joints' link equations.

use arm_model::ArmModel;
use nalgebra::DMatrix;
use protocol::validate::{self, ValueError};
use protocol::{ActuatorConfig, SystemConfig};

use crate::error::PlantError;
use crate::params::{FlexibleJointParams, JointStopParams, ParamMismatch, PassiveJointParams};
use crate::rng::{Gaussian, SplitMix64};
use crate::script::{ContactForce, LinkAction, LinkScript};

/// What drives one joint of the link-side chain.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum JointDrive {
    /// An actuation group: motor side, flexible coupling, torque sensor, encoder.
    Flexible(FlexibleJointParams),
    /// No motor: the link sees only [`PassiveJointParams`].
    Passive(PassiveJointParams),
}

impl JointDrive {
    fn validate(&self) -> Result<(), ValueError> {
        match self {
            JointDrive::Flexible(p) => p.validate(),
            JointDrive::Passive(p) => p.validate(),
        }
    }
}

/// How the plant integrates and where its randomness comes from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantOptions {
    /// RK4 sub-steps per call of [`Plant::step`]. With the default 10 at a 1 kHz period
    /// (h = 0.1 ms), the stiffest mode (AG1 on its hard stop, ~700 rad/s) has
    /// `omega h` = 0.07, far inside RK4's stability limit of 2.8.
    pub substeps_per_period: usize,
    /// Seed of every noise stream (one independent stream per actuated joint).
    pub seed: u64,
    /// Link-side end stops at the arm model's joint limits; `None`: no stops. Unused by
    /// the single-joint rig, which has no limits.
    pub joint_stops: Option<JointStopParams>,
}

impl Default for PlantOptions {
    fn default() -> Self {
        Self {
            substeps_per_period: 10,
            seed: 0,
            joint_stops: Some(JointStopParams::default()),
        }
    }
}

/// One actuated joint's measurements, as its drive would report them.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SensorReading {
    /// Torque-sensor reading: `k (thl - thm)` plus noise, saturated at the range.
    pub tau_s_nm: f64,
    /// Motor encoder count (floor of the output angle over one count).
    pub encoder_count: i64,
    /// The encoder angle at the output: `encoder_count * 2 pi / (pulses * gear)`.
    pub theta_m_rad: f64,
    /// Difference of the last two encoder angles over the period (0 after a reset).
    pub omega_m_rad_per_s: f64,
    /// Link angle, quantised at the link encoder's resolution.
    pub theta_l_rad: f64,
}

/// The exact state and forces of one joint at the sample instant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TrueJointState {
    pub theta_l_rad: f64,
    pub omega_l_rad_per_s: f64,
    pub alpha_l_rad_per_s2: f64,
    /// Motor-side angle and velocity at the output (0 on a passive joint).
    pub theta_m_rad: f64,
    pub omega_m_rad_per_s: f64,
    /// `k (thl - thm)`: what an ideal, unbounded sensor would read (0 on a passive joint).
    pub tau_s_nm: f64,
    /// `T`: everything the coupling transmits (spring with the hub stop, plus damper).
    pub tau_joint_nm: f64,
    /// The command as received, and as applied after the drive's saturation.
    pub tau_m_cmd_nm: f64,
    pub tau_m_nm: f64,
    /// Motor-side friction `tau_d`.
    pub tau_d_nm: f64,
    /// Interaction torque on the link: the script's, plus contact forces, plus whatever a
    /// clamp or prescribed motion supplies.
    pub tau_l_nm: f64,
    /// Gravity on the link (`-dU/dq`; 0 on the vertical-axis rig).
    pub tau_g_nm: f64,
    /// Link-side end-stop torque (0 inside the joint limits).
    pub tau_stop_nm: f64,
}

/// Everything one step produces.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PlantSample {
    /// Time at the end of the step.
    pub time_s: f64,
    /// Steps taken since construction.
    pub step_index: u64,
    /// One per actuated joint, in [`Plant::actuated_joints`] order.
    pub sensors: Vec<SensorReading>,
    /// One per joint of the chain.
    pub truth: Vec<TrueJointState>,
}

/// A snapshot of the integrated state.
#[derive(Debug, Clone, PartialEq)]
pub struct PlantState {
    pub time_s: f64,
    pub theta_l_rad: Vec<f64>,
    pub omega_l_rad_per_s: Vec<f64>,
    pub theta_m_rad: Vec<f64>,
    pub omega_m_rad_per_s: Vec<f64>,
}

enum LinkModel {
    /// The paper's test rig: links of fixed inertia on vertical axes, one per joint,
    /// independent of each other (one for the rig itself; several for a bank of rigs, as
    /// the loop benchmark runs). The mass matrix is diagonal.
    Rig { jl_kg_m2: Vec<f64> },
    /// The URDF chain, with each joint's (lower, upper) limit.
    Arm {
        model: Box<ArmModel>,
        limits_rad: Vec<(f64, f64)>,
    },
}

/// The fixed part: what the plant is.
struct Model {
    link: LinkModel,
    drives: Vec<JointDrive>,
    scripts: Vec<LinkScript>,
    contacts: Vec<ContactForce>,
    joint_stops: Option<JointStopParams>,
}

/// Buffers one evaluation of the dynamics fills; allocated once.
struct Workspace {
    q: Vec<f64>,
    qd: Vec<f64>,
    qdd: Vec<f64>,
    imposed: Vec<bool>,
    tau_l: Vec<f64>,
    tau_g: Vec<f64>,
    cqd: Vec<f64>,
    tau_stop: Vec<f64>,
    tau_joint: Vec<f64>,
    tau_s: Vec<f64>,
    tau_d: Vec<f64>,
    tau_m: Vec<f64>,
    tau_m_cmd: Vec<f64>,
    wm_dot: Vec<f64>,
    rhs: Vec<f64>,
    free: Vec<usize>,
    m: DMatrix<f64>,
    chol: DMatrix<f64>,
    b: Vec<f64>,
}

impl Workspace {
    fn new(n: usize) -> Self {
        let v = || vec![0.0; n];
        Self {
            q: v(),
            qd: v(),
            qdd: v(),
            imposed: vec![false; n],
            tau_l: v(),
            tau_g: v(),
            cqd: v(),
            tau_stop: v(),
            tau_joint: v(),
            tau_s: v(),
            tau_d: v(),
            tau_m: v(),
            tau_m_cmd: v(),
            wm_dot: v(),
            rhs: v(),
            free: Vec::with_capacity(n),
            m: DMatrix::zeros(n, n),
            chol: DMatrix::zeros(n, n),
            b: v(),
        }
    }
}

/// The simulated exoskeleton (or test rig). Pure: time and inputs come in as arguments;
/// the same seed, set-up calls and inputs give the same samples bit for bit.
pub struct Plant {
    model: Model,
    ws: Workspace,
    options: PlantOptions,
    /// Chain index of each actuated joint, in command order.
    actuated: Vec<usize>,
    time_s: f64,
    step_index: u64,
    /// `[q (n), q' (n), thm (n), thm' (n)]`; motor entries of passive joints stay 0.
    x: Vec<f64>,
    x_stage: Vec<f64>,
    k: [Vec<f64>; 4],
    noise: Vec<Gaussian>,
    encoder_previous: Vec<i64>,
    sample: PlantSample,
}

impl std::fmt::Debug for Plant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Plant")
            .field("dof", &self.dof())
            .field("actuated", &self.actuated)
            .field("time_s", &self.time_s)
            .field("step_index", &self.step_index)
            .finish_non_exhaustive()
    }
}

impl Plant {
    /// The paper's single-joint test rig: one flexible joint driving a link of inertia
    /// `jl_kg_m2` on a vertical axis (`tau_g = 0`), no end stops.
    pub fn rig(
        joint: FlexibleJointParams,
        jl_kg_m2: f64,
        options: PlantOptions,
    ) -> Result<Self, PlantError> {
        Self::rig_bank(vec![(joint, jl_kg_m2)], options)
    }

    /// A bank of independent test rigs, one per `(joint, link inertia)`, in command
    /// order: each behaves exactly as [`Plant::rig`] with that joint would, except for
    /// its sensor noise, which is drawn from the bank's own independent streams. For
    /// benchmarks with more joints than the arm has.
    pub fn rig_bank(
        rigs: Vec<(FlexibleJointParams, f64)>,
        options: PlantOptions,
    ) -> Result<Self, PlantError> {
        if rigs.is_empty() {
            return Err(PlantError::value(
                "rig bank",
                ValueError::new("rigs", 0.0, "must hold at least one rig"),
            ));
        }
        let mut jl_kg_m2 = Vec::with_capacity(rigs.len());
        let mut drives = Vec::with_capacity(rigs.len());
        for (joint, jl) in rigs {
            validate::positive("jl_kg_m2", jl)
                .map_err(|e| PlantError::value("rig link inertia", e))?;
            jl_kg_m2.push(jl);
            drives.push(JointDrive::Flexible(joint));
        }
        Self::build(LinkModel::Rig { jl_kg_m2 }, drives, options)
    }

    /// The test rig as an actuator configuration describes it (its `jl_kg_m2` is the
    /// rig's link), moved by `mismatch`.
    pub fn rig_from_actuator(
        config: &ActuatorConfig,
        mismatch: &ParamMismatch,
        options: PlantOptions,
    ) -> Result<Self, PlantError> {
        let joint = FlexibleJointParams::from_actuator(config, mismatch)?;
        Self::rig(joint, config.jl_kg_m2 * mismatch.jl_scale, options)
    }

    /// The arm: `drives[i]` drives the model's joint `i`.
    pub fn arm(
        model: ArmModel,
        drives: Vec<JointDrive>,
        options: PlantOptions,
    ) -> Result<Self, PlantError> {
        let dof = model.dof();
        if drives.len() != dof {
            return Err(PlantError::DriveCount {
                got: drives.len(),
                dof,
            });
        }
        let limits_rad = (0..dof)
            .map(|i| {
                let l = model.joint_limits(i);
                (l.lower_rad, l.upper_rad)
            })
            .collect();
        Self::build(
            LinkModel::Arm {
                model: Box::new(model),
                limits_rad,
            },
            drives,
            options,
        )
    }

    /// The exoskeleton: every model joint named in `config.joints` gets its actuator
    /// (moved by `mismatch`), every other joint is passive with `passive`.
    pub fn exoskeleton(
        model: ArmModel,
        config: &SystemConfig,
        mismatch: &ParamMismatch,
        passive: PassiveJointParams,
        options: PlantOptions,
    ) -> Result<Self, PlantError> {
        let mut drives = Vec::with_capacity(model.dof());
        for name in model.joint_names() {
            if config.joints.contains_key(name) {
                let actuator = config
                    .joint_actuator(name)
                    .map_err(|e| PlantError::Config(Box::new(e)))?;
                drives.push(JointDrive::Flexible(FlexibleJointParams::from_actuator(
                    actuator, mismatch,
                )?));
            } else {
                drives.push(JointDrive::Passive(passive));
            }
        }
        Self::arm(model, drives, options)
    }

    fn build(
        link: LinkModel,
        drives: Vec<JointDrive>,
        options: PlantOptions,
    ) -> Result<Self, PlantError> {
        if options.substeps_per_period == 0 {
            return Err(PlantError::value(
                "plant options",
                ValueError::new("substeps_per_period", 0.0, "must be at least 1"),
            ));
        }
        if let Some(stops) = &options.joint_stops {
            stops
                .validate()
                .map_err(|e| PlantError::value("plant options", e))?;
        }
        for (i, drive) in drives.iter().enumerate() {
            drive
                .validate()
                .map_err(|e| PlantError::value(format!("joint {i}"), e))?;
        }
        let n = drives.len();
        let actuated: Vec<usize> = drives
            .iter()
            .enumerate()
            .filter_map(|(i, d)| matches!(d, JointDrive::Flexible(_)).then_some(i))
            .collect();
        // Independent noise streams per joint: each seeded from one SplitMix64 draw, so
        // joint j's noise does not change when another joint's variance does.
        let mut seeder = SplitMix64::new(options.seed);
        let noise = actuated
            .iter()
            .map(|_| Gaussian::new(seeder.next_u64()))
            .collect();
        let mut plant = Self {
            model: Model {
                link,
                drives,
                scripts: vec![LinkScript::Free; n],
                contacts: Vec::new(),
                joint_stops: options.joint_stops,
            },
            ws: Workspace::new(n),
            options,
            encoder_previous: vec![0; actuated.len()],
            sample: PlantSample {
                time_s: 0.0,
                step_index: 0,
                sensors: vec![SensorReading::default(); actuated.len()],
                truth: vec![TrueJointState::default(); n],
            },
            actuated,
            time_s: 0.0,
            step_index: 0,
            x: vec![0.0; 4 * n],
            x_stage: vec![0.0; 4 * n],
            k: [
                vec![0.0; 4 * n],
                vec![0.0; 4 * n],
                vec![0.0; 4 * n],
                vec![0.0; 4 * n],
            ],
            noise,
        };
        plant.remeasure()?;
        Ok(plant)
    }

    /// Joints in the chain.
    pub fn dof(&self) -> usize {
        self.model.drives.len()
    }

    /// Chain index of each actuated joint, in the order of commands and sensor samples.
    pub fn actuated_joints(&self) -> &[usize] {
        &self.actuated
    }

    pub fn drive(&self, joint: usize) -> Result<&JointDrive, PlantError> {
        self.check_joint(joint)?;
        Ok(&self.model.drives[joint])
    }

    pub fn script(&self, joint: usize) -> Result<&LinkScript, PlantError> {
        self.check_joint(joint)?;
        Ok(&self.model.scripts[joint])
    }

    /// The arm model, if this plant is the arm.
    pub fn arm_model(&self) -> Option<&ArmModel> {
        match &self.model.link {
            LinkModel::Arm { model, .. } => Some(model),
            LinkModel::Rig { .. } => None,
        }
    }

    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    pub fn options(&self) -> &PlantOptions {
        &self.options
    }

    /// The latest sample (from the last step, or from the last set-up call).
    pub fn sample(&self) -> &PlantSample {
        &self.sample
    }

    pub fn state(&self) -> PlantState {
        let n = self.dof();
        PlantState {
            time_s: self.time_s,
            theta_l_rad: self.x[..n].to_vec(),
            omega_l_rad_per_s: self.x[n..2 * n].to_vec(),
            theta_m_rad: self.x[2 * n..3 * n].to_vec(),
            omega_m_rad_per_s: self.x[3 * n..].to_vec(),
        }
    }

    fn check_joint(&self, joint: usize) -> Result<(), PlantError> {
        if joint < self.dof() {
            Ok(())
        } else {
            Err(PlantError::NoSuchJoint {
                index: joint,
                dof: self.dof(),
            })
        }
    }

    /// Sets what acts on one link. A script that imposes the motion also moves the link
    /// onto it at once, so the state is consistent from the first step.
    pub fn set_script(&mut self, joint: usize, script: LinkScript) -> Result<(), PlantError> {
        self.check_joint(joint)?;
        script
            .validate()
            .map_err(|e| PlantError::value(format!("script of joint {joint}"), e))?;
        self.model.scripts[joint] = script;
        self.apply_imposed(self.time_s);
        self.remeasure()
    }

    /// Sets the known contact forces (arm only; each frame is checked against the model).
    pub fn set_contact_forces(&mut self, contacts: Vec<ContactForce>) -> Result<(), PlantError> {
        let LinkModel::Arm { model, .. } = &self.model.link else {
            if contacts.is_empty() {
                return Ok(());
            }
            return Err(PlantError::NoContactFrames);
        };
        let n = self.dof();
        for (i, contact) in contacts.iter().enumerate() {
            contact
                .validate()
                .map_err(|e| PlantError::value(format!("contact force {i}"), e))?;
            model.point_jacobian(&self.x[..n], &contact.frame)?;
        }
        self.model.contacts = contacts;
        self.remeasure()
    }

    /// Places one link (ignored for the duration of an imposing script, which wins).
    pub fn set_link_state(
        &mut self,
        joint: usize,
        theta_l_rad: f64,
        omega_l_rad_per_s: f64,
    ) -> Result<(), PlantError> {
        self.check_joint(joint)?;
        let field = |name: &str| format!("joint {joint} {name}");
        validate::finite(&field("theta_l_rad"), theta_l_rad)
            .map_err(|e| PlantError::value("link state", e))?;
        validate::finite(&field("omega_l_rad_per_s"), omega_l_rad_per_s)
            .map_err(|e| PlantError::value("link state", e))?;
        let n = self.dof();
        self.x[joint] = theta_l_rad;
        self.x[n + joint] = omega_l_rad_per_s;
        self.apply_imposed(self.time_s);
        self.remeasure()
    }

    /// Places one motor side.
    pub fn set_motor_state(
        &mut self,
        joint: usize,
        theta_m_rad: f64,
        omega_m_rad_per_s: f64,
    ) -> Result<(), PlantError> {
        self.check_joint(joint)?;
        if matches!(self.model.drives[joint], JointDrive::Passive(_)) {
            return Err(PlantError::PassiveJoint { index: joint });
        }
        let field = |name: &str| format!("joint {joint} {name}");
        validate::finite(&field("theta_m_rad"), theta_m_rad)
            .map_err(|e| PlantError::value("motor state", e))?;
        validate::finite(&field("omega_m_rad_per_s"), omega_m_rad_per_s)
            .map_err(|e| PlantError::value("motor state", e))?;
        let n = self.dof();
        self.x[2 * n + joint] = theta_m_rad;
        self.x[3 * n + joint] = omega_m_rad_per_s;
        self.remeasure()
    }

    /// Puts the chain at rest at `theta_l_rad` with every flexible joint pre-deflected to
    /// carry the static link torque (gravity, the scripts' torques at rest, end stops),
    /// and returns the motor torques that hold that equilibrium, per actuated joint
    /// (`tau_m = -T`: friction is zero at rest). Passive joints are placed but not held.
    pub fn settle_at(&mut self, theta_l_rad: &[f64]) -> Result<Vec<f64>, PlantError> {
        let n = self.dof();
        if theta_l_rad.len() != n {
            return Err(PlantError::Length {
                what: "theta_l_rad",
                got: theta_l_rad.len(),
                expected: n,
            });
        }
        for (j, &theta) in theta_l_rad.iter().enumerate() {
            validate::finite(&format!("theta_l_rad[{j}]"), theta)
                .map_err(|e| PlantError::value("settle_at", e))?;
        }
        self.x.fill(0.0);
        self.x[..n].copy_from_slice(theta_l_rad);
        self.apply_imposed(self.time_s);
        // Motor sides at the link angles (no deflection) first: the static link torques
        // do not depend on the motor sides once the velocities are zero.
        self.x.copy_within(0..n, 2 * n);
        for j in 0..n {
            if matches!(self.model.drives[j], JointDrive::Passive(_)) {
                self.x[2 * n + j] = 0.0;
            }
        }
        self.model
            .evaluate(&mut self.ws, self.time_s, &self.x, None)?;
        let mut holding = Vec::with_capacity(self.actuated.len());
        for &j in &self.actuated {
            let JointDrive::Flexible(p) = &self.model.drives[j] else {
                continue;
            };
            // Link at rest: 0 = tau_l + tau_g + tau_stop - T, so T carries the rest.
            let joint_torque_nm = self.ws.tau_l[j] + self.ws.tau_g[j] + self.ws.tau_stop[j];
            self.x[2 * n + j] = self.x[j] - p.deflection_for_torque_rad(joint_torque_nm);
            holding.push(-joint_torque_nm);
        }
        self.remeasure()?;
        Ok(holding)
    }

    /// Total mechanical energy: link kinetic and gravitational, motor kinetic, and the
    /// elastic energy of the couplings, passive springs and end stops. Without damping,
    /// friction and inputs it is conserved; tests use that.
    pub fn energy_j(&self) -> Result<f64, PlantError> {
        let n = self.dof();
        let (q, qd) = (&self.x[..n], &self.x[n..2 * n]);
        let mut energy_j = match &self.model.link {
            LinkModel::Rig { jl_kg_m2 } => jl_kg_m2
                .iter()
                .zip(qd)
                .map(|(jl, w)| 0.5 * jl * w * w)
                .sum(),
            LinkModel::Arm { model, limits_rad } => {
                let mut e = model.kinetic_energy_j(q, qd) + model.potential_energy_j(q);
                if let Some(stops) = &self.model.joint_stops {
                    for (j, &(lower, upper)) in limits_rad.iter().enumerate() {
                        let past = (q[j] - upper).max(0.0) + (lower - q[j]).max(0.0);
                        e += 0.5 * stops.stiffness_nm_per_rad * past * past;
                    }
                }
                e
            }
        };
        for (j, drive) in self.model.drives.iter().enumerate() {
            match drive {
                JointDrive::Flexible(p) => {
                    let wm = self.x[3 * n + j];
                    energy_j +=
                        0.5 * p.jm_kg_m2 * wm * wm + p.spring_energy_j(q[j] - self.x[2 * n + j]);
                }
                JointDrive::Passive(p) => {
                    let d = q[j] - p.rest_rad;
                    energy_j += 0.5 * p.stiffness_nm_per_rad * d * d;
                }
            }
        }
        Ok(energy_j)
    }

    /// Advances one control period with the motor commands held constant (zero-order
    /// hold), each clamped to its drive's torque limit, in
    /// [`PlantOptions::substeps_per_period`] RK4 sub-steps; then samples the sensors.
    ///
    /// `tau_m_cmd_nm` has one entry per actuated joint, in [`Plant::actuated_joints`] order.
    pub fn step(
        &mut self,
        tau_m_cmd_nm: &[f64],
        period_s: f64,
    ) -> Result<&PlantSample, PlantError> {
        if tau_m_cmd_nm.len() != self.actuated.len() {
            return Err(PlantError::CommandLength {
                got: tau_m_cmd_nm.len(),
                expected: self.actuated.len(),
            });
        }
        validate::positive("period_s", period_s).map_err(|e| PlantError::value("step", e))?;
        for (i, (&cmd, &j)) in tau_m_cmd_nm.iter().zip(&self.actuated).enumerate() {
            if !cmd.is_finite() {
                return Err(PlantError::value(
                    "step",
                    ValueError::new(format!("tau_m_cmd_nm[{i}]"), cmd, "must be finite"),
                ));
            }
            let limit_nm = match &self.model.drives[j] {
                JointDrive::Flexible(p) => p.motor_torque_max_nm,
                JointDrive::Passive(_) => 0.0,
            };
            self.ws.tau_m_cmd[j] = cmd;
            self.ws.tau_m[j] = cmd.clamp(-limit_nm, limit_nm);
        }

        let substeps = self.options.substeps_per_period;
        let h = period_s / substeps as f64;
        let t0 = self.time_s;
        for s in 0..substeps {
            // Times from the step's start, so the last sub-step ends exactly at t0 + period.
            let t_start = t0 + period_s * (s as f64 / substeps as f64);
            let t_end = t0 + period_s * ((s + 1) as f64 / substeps as f64);
            self.rk4_substep(t_start, h, t_end)?;
        }
        self.time_s = t0 + period_s;
        self.step_index += 1;
        self.measure(Some(period_s))?;
        Ok(&self.sample)
    }

    fn rk4_substep(&mut self, t: f64, h: f64, t_end: f64) -> Result<(), PlantError> {
        let [k1, k2, k3, k4] = &mut self.k;
        let (model, ws, x, xs) = (&self.model, &mut self.ws, &mut self.x, &mut self.x_stage);
        model.derivatives(ws, t, x, k1)?;
        stage(xs, x, 0.5 * h, k1);
        model.derivatives(ws, t + 0.5 * h, xs, k2)?;
        stage(xs, x, 0.5 * h, k2);
        model.derivatives(ws, t + 0.5 * h, xs, k3)?;
        stage(xs, x, h, k3);
        model.derivatives(ws, t + h, xs, k4)?;
        for i in 0..x.len() {
            x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
        self.apply_imposed(t_end);
        let n = self.dof();
        if let Some(bad) = self.x.iter().position(|v| !v.is_finite()) {
            return Err(PlantError::NonFinite {
                time_s: t_end,
                joint: bad % n,
            });
        }
        Ok(())
    }

    /// Overwrites imposed joints' link state with the script's exact values at `time_s`,
    /// so a prescribed angle is met exactly rather than to RK4's truncation error.
    fn apply_imposed(&mut self, time_s: f64) {
        let n = self.dof();
        for (j, script) in self.model.scripts.iter().enumerate() {
            if let Some(k) = script.imposed_at(time_s) {
                self.x[j] = k.theta_rad;
                self.x[n + j] = k.omega_rad_per_s;
            }
        }
    }

    /// A fresh sample of the current state with the encoder history reset (velocity 0):
    /// used after every set-up call.
    fn remeasure(&mut self) -> Result<(), PlantError> {
        self.measure(None)
    }

    fn measure(&mut self, period_s: Option<f64>) -> Result<(), PlantError> {
        let n = self.dof();
        self.model
            .evaluate(&mut self.ws, self.time_s, &self.x, None)?;
        let ws = &self.ws;
        self.sample.time_s = self.time_s;
        self.sample.step_index = self.step_index;
        for j in 0..n {
            self.sample.truth[j] = TrueJointState {
                theta_l_rad: ws.q[j],
                omega_l_rad_per_s: ws.qd[j],
                alpha_l_rad_per_s2: ws.qdd[j],
                theta_m_rad: self.x[2 * n + j],
                omega_m_rad_per_s: self.x[3 * n + j],
                tau_s_nm: ws.tau_s[j],
                tau_joint_nm: ws.tau_joint[j],
                tau_m_cmd_nm: ws.tau_m_cmd[j],
                tau_m_nm: ws.tau_m[j],
                tau_d_nm: ws.tau_d[j],
                tau_l_nm: ws.tau_l[j],
                tau_g_nm: ws.tau_g[j],
                tau_stop_nm: ws.tau_stop[j],
            };
        }
        for (i, &j) in self.actuated.iter().enumerate() {
            let JointDrive::Flexible(p) = &self.model.drives[j] else {
                continue;
            };
            let noise_nm = if p.sensor.noise_variance_nm2 > 0.0 {
                p.sensor.noise_variance_nm2.sqrt() * self.noise[i].next_standard()
            } else {
                0.0
            };
            let range = p.sensor.range_nm;
            let step_m = p.encoder.motor_step_rad();
            let step_l = p.encoder.link_step_rad();
            // Floor, as a counter does: the count changes when an edge is crossed.
            let count = (self.x[2 * n + j] / step_m).floor() as i64;
            let omega = match period_s {
                Some(period) => (count - self.encoder_previous[i]) as f64 * step_m / period,
                None => 0.0,
            };
            self.encoder_previous[i] = count;
            self.sample.sensors[i] = SensorReading {
                tau_s_nm: (ws.tau_s[j] + noise_nm).clamp(-range, range),
                encoder_count: count,
                theta_m_rad: count as f64 * step_m,
                omega_m_rad_per_s: omega,
                theta_l_rad: (ws.q[j] / step_l).floor() * step_l,
            };
        }
        Ok(())
    }
}

/// `xs = x + a * k`.
fn stage(xs: &mut [f64], x: &[f64], a: f64, k: &[f64]) {
    for ((s, &x), &k) in xs.iter_mut().zip(x).zip(k) {
        *s = x + a * k;
    }
}

impl Model {
    /// `dx = f(t, x)` under the motor torques held in `ws.tau_m`.
    fn derivatives(
        &self,
        ws: &mut Workspace,
        time_s: f64,
        x: &[f64],
        dx: &mut [f64],
    ) -> Result<(), PlantError> {
        self.evaluate(ws, time_s, x, Some(dx))
    }

    /// Evaluates every force and acceleration at `(time_s, x)` into `ws`, and the state
    /// derivative into `dx` if given.
    fn evaluate(
        &self,
        ws: &mut Workspace,
        time_s: f64,
        x: &[f64],
        dx: Option<&mut [f64]>,
    ) -> Result<(), PlantError> {
        let n = self.drives.len();
        let (q_x, rest) = x.split_at(n);
        let (qd_x, rest) = rest.split_at(n);
        let (thm, wm) = rest.split_at(n);

        // The environment: a torque, or an imposed motion.
        for j in 0..n {
            match self.scripts[j].action(time_s, q_x[j], qd_x[j]) {
                LinkAction::Torque(tau_nm) => {
                    ws.q[j] = q_x[j];
                    ws.qd[j] = qd_x[j];
                    ws.imposed[j] = false;
                    ws.tau_l[j] = tau_nm;
                }
                LinkAction::Impose(k) => {
                    ws.q[j] = k.theta_rad;
                    ws.qd[j] = k.omega_rad_per_s;
                    ws.qdd[j] = k.alpha_rad_per_s2;
                    ws.imposed[j] = true;
                    ws.tau_l[j] = 0.0;
                }
            }
        }

        // Rigid-body terms of the link side.
        match &self.link {
            LinkModel::Rig { jl_kg_m2 } => {
                for (j, &jl) in jl_kg_m2.iter().enumerate() {
                    ws.m[(j, j)] = jl;
                    ws.cqd[j] = 0.0;
                    ws.tau_g[j] = 0.0;
                    ws.tau_stop[j] = 0.0;
                }
            }
            LinkModel::Arm { model, limits_rad } => {
                // ArmModel returns fresh vectors; copied into the preallocated buffers.
                ws.m.copy_from(&model.mass_matrix(&ws.q));
                ws.cqd
                    .copy_from_slice(model.coriolis_torques_nm(&ws.q, &ws.qd).as_slice());
                ws.tau_g
                    .copy_from_slice(model.gravity_torques_nm(&ws.q).as_slice());
                for contact in &self.contacts {
                    let scale = contact.scale.value_at(time_s);
                    if scale == 0.0 {
                        continue;
                    }
                    let jacobian = model.point_jacobian(&ws.q, &contact.frame)?;
                    for j in 0..n {
                        let mut tau = 0.0;
                        for (r, &f) in contact.force_world_n.iter().enumerate() {
                            tau += jacobian[(r, j)] * f * scale;
                        }
                        ws.tau_l[j] += tau;
                    }
                }
                for (j, &limits) in limits_rad.iter().enumerate() {
                    ws.tau_stop[j] = match &self.joint_stops {
                        Some(stops) => stop_torque_nm(stops, limits, ws.q[j], ws.qd[j]),
                        None => 0.0,
                    };
                }
            }
        }

        // The couplings and the motor sides.
        for j in 0..n {
            match &self.drives[j] {
                JointDrive::Flexible(p) => {
                    let deflection = ws.q[j] - thm[j];
                    ws.tau_s[j] = p.k_nm_per_rad * deflection;
                    ws.tau_joint[j] =
                        p.spring_torque_nm(deflection) + p.c_nms_per_rad * (ws.qd[j] - wm[j]);
                    ws.tau_d[j] = p.friction.torque_nm(wm[j]);
                    ws.wm_dot[j] = (ws.tau_m[j] + ws.tau_d[j] + ws.tau_joint[j]) / p.jm_kg_m2;
                }
                JointDrive::Passive(p) => {
                    ws.tau_s[j] = 0.0;
                    ws.tau_joint[j] = p.stiffness_nm_per_rad * (ws.q[j] - p.rest_rad)
                        + p.damping_nms_per_rad * ws.qd[j];
                    ws.tau_d[j] = 0.0;
                    ws.wm_dot[j] = 0.0;
                }
            }
            ws.rhs[j] = ws.tau_l[j] + ws.tau_g[j] + ws.tau_stop[j] - ws.tau_joint[j] - ws.cqd[j];
        }

        if matches!(self.link, LinkModel::Rig { .. }) {
            // Independent rigs: a diagonal mass matrix, solved link by link in O(n). The
            // same arithmetic as the Cholesky solve below on a diagonal matrix (divide
            // twice by the root), so one rig gives the same numbers bit for bit.
            for j in 0..n {
                let m_jj = ws.m[(j, j)];
                if ws.imposed[j] {
                    ws.tau_l[j] += m_jj * ws.qdd[j] - ws.rhs[j];
                } else {
                    let d = m_jj.sqrt();
                    if !(d > 0.0 && d.is_finite()) {
                        return Err(PlantError::MassMatrix { time_s });
                    }
                    ws.qdd[j] = ws.rhs[j] / d / d;
                }
            }
        } else {
            // Free joints' accelerations with the imposed ones known:
            // M_ff qdd_f = rhs_f - M_fi qdd_i.
            ws.free.clear();
            ws.free.extend((0..n).filter(|&j| !ws.imposed[j]));
            let nf = ws.free.len();
            for (a, &fa) in ws.free.iter().enumerate() {
                let mut b = ws.rhs[fa];
                for j in 0..n {
                    if ws.imposed[j] {
                        b -= ws.m[(fa, j)] * ws.qdd[j];
                    }
                }
                ws.b[a] = b;
                for (c, &fc) in ws.free.iter().enumerate() {
                    ws.chol[(a, c)] = ws.m[(fa, fc)];
                }
            }
            if !cholesky_solve_in_place(&mut ws.chol, nf, &mut ws.b[..nf]) {
                return Err(PlantError::MassMatrix { time_s });
            }
            for (a, &fa) in ws.free.iter().enumerate() {
                ws.qdd[fa] = ws.b[a];
            }
            // The torque an imposing environment supplies closes that joint's equation.
            for j in 0..n {
                if ws.imposed[j] {
                    let mut m_qdd = 0.0;
                    for c in 0..n {
                        m_qdd += ws.m[(j, c)] * ws.qdd[c];
                    }
                    ws.tau_l[j] += m_qdd - ws.rhs[j];
                }
            }
        }

        if let Some(dx) = dx {
            let (dq, rest) = dx.split_at_mut(n);
            let (dqd, rest) = rest.split_at_mut(n);
            let (dthm, dwm) = rest.split_at_mut(n);
            dq.copy_from_slice(&ws.qd);
            dqd.copy_from_slice(&ws.qdd);
            dthm.copy_from_slice(wm);
            dwm.copy_from_slice(&ws.wm_dot);
        }
        Ok(())
    }
}

/// Link-side end stop: a spring-damper past a limit that can push the link back but
/// never pull it in (the damper alone would stick it to the stop as it leaves).
fn stop_torque_nm(stops: &JointStopParams, (lower, upper): (f64, f64), q: f64, qd: f64) -> f64 {
    if q > upper {
        (-stops.stiffness_nm_per_rad * (q - upper) - stops.damping_nms_per_rad * qd).min(0.0)
    } else if q < lower {
        (-stops.stiffness_nm_per_rad * (q - lower) - stops.damping_nms_per_rad * qd).max(0.0)
    } else {
        0.0
    }
}

/// Solves `A y = b` for the symmetric positive-definite top-left `n x n` block of `a`,
/// overwriting that block with its Cholesky factor and `b` with `y`. False if `A` is not
/// positive definite. Written out because nalgebra's decompositions take the matrix by
/// value, and the step must not allocate.
fn cholesky_solve_in_place(a: &mut DMatrix<f64>, n: usize, b: &mut [f64]) -> bool {
    for j in 0..n {
        let mut d = a[(j, j)];
        for k in 0..j {
            d -= a[(j, k)] * a[(j, k)];
        }
        if d <= 0.0 || !d.is_finite() {
            return false;
        }
        let d = d.sqrt();
        a[(j, j)] = d;
        for i in j + 1..n {
            let mut s = a[(i, j)];
            for k in 0..j {
                s -= a[(i, k)] * a[(j, k)];
            }
            a[(i, j)] = s / d;
        }
    }
    // L z = b, then L^T y = z.
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= a[(i, k)] * b[k];
        }
        b[i] = s / a[(i, i)];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= a[(k, i)] * b[k];
        }
        b[i] = s / a[(i, i)];
    }
    true
}

#[cfg(test)]
// Tests fail loudly on a broken fixture; that is what unwrap is for there.
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn cholesky_solves_a_spd_block() {
        let m = DMatrix::from_row_slice(3, 3, &[4.0, 1.0, 0.5, 1.0, 3.0, 0.2, 0.5, 0.2, 2.0]);
        let mut a = DMatrix::zeros(4, 4);
        a.view_mut((0, 0), (3, 3)).copy_from(&m);
        let y = [1.0, -2.0, 0.5];
        let mut b: Vec<f64> = (0..3)
            .map(|i| (0..3).map(|k| m[(i, k)] * y[k]).sum())
            .collect();
        assert!(cholesky_solve_in_place(&mut a, 3, &mut b));
        for i in 0..3 {
            approx::assert_relative_eq!(b[i], y[i], epsilon = 1e-12);
        }
        let mut not_pd = DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0]);
        assert!(!cholesky_solve_in_place(&mut not_pd, 2, &mut [1.0, 1.0]));
    }

    #[test]
    fn a_rig_bank_is_independent_rigs_bit_for_bit() {
        let config = SystemConfig::embedded().unwrap();
        let ag1 = FlexibleJointParams::from_actuator(
            config.actuator("ag1").unwrap(),
            &ParamMismatch::default(),
        )
        .unwrap();
        let options = PlantOptions::default();
        // Three noiseless rigs (noise streams are the bank's own), one clamped, with
        // different inertias.
        let rigs = [
            (ag1.without_noise(), 0.7, LinkScript::Free),
            (ag1.without_noise(), 0.3, LinkScript::Free),
            (
                ag1.without_noise(),
                0.5,
                LinkScript::Clamped { theta_l_rad: 0.1 },
            ),
        ];
        let mut bank =
            Plant::rig_bank(rigs.iter().map(|&(p, jl, _)| (p, jl)).collect(), options).unwrap();
        let mut singles: Vec<Plant> = rigs
            .iter()
            .map(|&(p, jl, _)| Plant::rig(p, jl, options).unwrap())
            .collect();
        for (j, &(_, _, script)) in rigs.iter().enumerate() {
            bank.set_script(j, script).unwrap();
            singles[j].set_script(0, script).unwrap();
        }
        for tick in 0..500 {
            let t = f64::from(tick) * 1e-3;
            let commands = [20.0 * t.sin(), -15.0 * (3.0 * t).cos(), 40.0 * t];
            let sample = bank.step(&commands, 1e-3).unwrap().clone();
            for (j, single) in singles.iter_mut().enumerate() {
                let one = single.step(&commands[j..=j], 1e-3).unwrap();
                assert_eq!(sample.sensors[j], one.sensors[0], "tick {tick} joint {j}");
                assert_eq!(sample.truth[j], one.truth[0], "tick {tick} joint {j}");
            }
        }
        let energy: f64 = singles.iter().map(|p| p.energy_j().unwrap()).sum();
        approx::assert_relative_eq!(bank.energy_j().unwrap(), energy, max_relative = 1e-12);
        assert!(Plant::rig_bank(Vec::new(), options).is_err());
    }

    #[test]
    fn end_stop_pushes_back_but_never_pulls() {
        let stops = JointStopParams::default();
        let limits = (-1.0, 1.0);
        assert_eq!(stop_torque_nm(&stops, limits, 0.5, 10.0), 0.0);
        assert!(stop_torque_nm(&stops, limits, 1.01, 0.0) < 0.0);
        assert!(stop_torque_nm(&stops, limits, -1.01, 0.0) > 0.0);
        // Leaving the upper stop fast: the damper would pull inwards; clipped to 0.
        assert_eq!(stop_torque_nm(&stops, limits, 1.001, -10.0), 0.0);
    }
}
