//! The configuration file of the system (`config/rehabexos.toml`): actuation groups and the
//! joints that use them. Typed, `deny_unknown_fields` everywhere (a typo is an error, not a
//! silent default), SI units with the unit in each field name, and validated on load so an
//! error names the table, the field and the value.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::validate::{self, ValueError};

/// Where a set of parameter values comes from. The paper gives AG1; anything else is an
/// assumption and is reported as such wherever it is used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Provenance {
    /// Identified on the RehabExos test rig and published in the paper.
    Paper,
    /// Not published: a plausible value chosen for this project.
    Assumed,
}

/// LQG tuning knobs (docs/control.md sections 3-4).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TuningConfig {
    /// Weight on `(tau_s - tau_s^D)^2` in the LQ cost, 1/(Nm)^2 relative to `tau_m^2`.
    pub q1: f64,
    /// Weight on `tau_s'^2` in the LQ cost.
    pub q2: f64,
    /// Variance `V` of the Wiener-process model of the lumped disturbance, Nm^2/s.
    pub disturbance_variance_nm2_per_s: f64,
    /// `V` when the filter reads the encoders' deflection too (`--filter deflection`);
    /// absent: `disturbance_variance_nm2_per_s`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deflection_disturbance_variance_nm2_per_s: Option<f64>,
}

/// Smoothed Coulomb friction on the motor side, the shape identified on the rig (eq. 5):
/// `tau_d = -coulomb_nm * sign(w) * (1 + tanh(|w| / velocity_scale_rad_per_s - onset)) / 2`,
/// `w` the motor velocity reduced to the output.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrictionConfig {
    pub coulomb_nm: f64,
    pub velocity_scale_rad_per_s: f64,
    pub onset: f64,
}

/// One actuation group (motor, Harmonic Drive, torque sensor), reduced to the output shaft.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActuatorConfig {
    pub provenance: Provenance,
    /// Motor-side inertia (rotor, gear, sensor hub) reduced to the output.
    pub jm_kg_m2: f64,
    /// Link-side inertia the controller is designed for (the test rig's link by default).
    pub jl_kg_m2: f64,
    /// Torsional stiffness of the joint (sensor plus gear).
    pub k_nm_per_rad: f64,
    /// Joint damping.
    pub c_nms_per_rad: f64,
    /// Variance `W` of the torque-sensor noise (motor driver on).
    pub sensor_noise_variance_nm2: f64,
    /// Torque-sensor measuring range, symmetric; the hub meets its mechanical stop beyond it.
    pub sensor_range_nm: f64,
    pub gear_ratio: f64,
    /// Largest motor torque at the output (stall torque times the gear ratio).
    pub motor_torque_max_nm: f64,
    /// Largest rate of change of the commanded motor torque.
    pub motor_torque_rate_max_nm_per_s: f64,
    /// Largest motor speed at the output.
    pub motor_speed_max_rad_per_s: f64,
    /// Encoder resolution on the motor side.
    pub encoder_pulses_per_rev: u32,
    /// Counts per output revolution of the link-angle encoder. ASSUMED wherever it is
    /// used: the paper names no link encoder. Absent: the motor encoder's counts at the
    /// output (`encoder_pulses_per_rev * gear_ratio`).
    #[serde(default)]
    pub link_encoder_counts_per_rev: Option<u32>,
    pub tuning: TuningConfig,
    /// The tuning of the `lqg-hi` law (the paper's law with weights chosen by
    /// `exo-lab reproduce`'s study); absent: the actuator cannot run `lqg-hi`.
    #[serde(default)]
    pub lqg_hi_tuning: Option<TuningConfig>,
    /// Friction model the controller may cancel (law 5); absent: none is known.
    pub friction: Option<FrictionConfig>,
    /// The slower law the agent falls back to while its samples come late; absent: the
    /// agent runs its design whatever the gaps.
    #[serde(default)]
    pub late_sample_fallback: Option<LateSampleFallbackConfig>,
}

/// The law an agent falls back to while its sensor samples come late and bunched, and
/// when (`docs/control.md`, "The fallback law"). The fallback law is the design in force
/// with `q1` replaced: the same filter, so the switch keeps the estimate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LateSampleFallbackConfig {
    /// The fallback law's weight on `(tau_s - tau_s^D)^2`.
    pub q1: f64,
    /// Fall back when the mean number of periods missed before a stepped sample rises
    /// above this.
    #[serde(default = "LateSampleFallbackConfig::default_enter")]
    pub enter_missed_per_sample: f64,
    /// Return when it falls below this (and the fallback has run `hold_s`).
    #[serde(default = "LateSampleFallbackConfig::default_leave")]
    pub leave_missed_per_sample: f64,
    /// The shortest time the fallback law stays in force, s of plant time.
    #[serde(default = "LateSampleFallbackConfig::default_hold_s")]
    pub hold_s: f64,
    /// The mean is an exponential average over about this many samples.
    #[serde(default = "LateSampleFallbackConfig::default_smoothing")]
    pub smoothing_samples: u32,
    /// Fall back only while the gaps also vary: the mean change from one gap to the next
    /// above this, periods (regular gaps, every `k`-th sample, the design holds better
    /// than the fallback law does).
    #[serde(default = "LateSampleFallbackConfig::default_enter")]
    pub enter_gap_change_per_sample: f64,
    /// Return when that mean falls below this (and the fallback has run `hold_s`).
    #[serde(default = "LateSampleFallbackConfig::default_leave")]
    pub leave_gap_change_per_sample: f64,
}

impl LateSampleFallbackConfig {
    const fn default_enter() -> f64 {
        0.15
    }
    const fn default_leave() -> f64 {
        0.03
    }
    const fn default_hold_s() -> f64 {
        1.0
    }
    const fn default_smoothing() -> u32 {
        100
    }

    /// The default rule with the fallback law's `q1`.
    pub const fn with_q1(q1: f64) -> Self {
        Self {
            q1,
            enter_missed_per_sample: Self::default_enter(),
            leave_missed_per_sample: Self::default_leave(),
            hold_s: Self::default_hold_s(),
            smoothing_samples: Self::default_smoothing(),
            enter_gap_change_per_sample: Self::default_enter(),
            leave_gap_change_per_sample: Self::default_leave(),
        }
    }

    /// Every field checked, named under `late_sample_fallback`.
    pub fn validate(&self) -> Result<(), ValueError> {
        validate::positive("late_sample_fallback.q1", self.q1)?;
        validate::positive(
            "late_sample_fallback.enter_missed_per_sample",
            self.enter_missed_per_sample,
        )?;
        validate::non_negative(
            "late_sample_fallback.leave_missed_per_sample",
            self.leave_missed_per_sample,
        )?;
        if self.leave_missed_per_sample >= self.enter_missed_per_sample {
            return Err(ValueError::new(
                "late_sample_fallback.leave_missed_per_sample",
                self.leave_missed_per_sample,
                "must be below enter_missed_per_sample",
            ));
        }
        validate::non_negative(
            "late_sample_fallback.enter_gap_change_per_sample",
            self.enter_gap_change_per_sample,
        )?;
        validate::non_negative(
            "late_sample_fallback.leave_gap_change_per_sample",
            self.leave_gap_change_per_sample,
        )?;
        if self.leave_gap_change_per_sample > self.enter_gap_change_per_sample {
            return Err(ValueError::new(
                "late_sample_fallback.leave_gap_change_per_sample",
                self.leave_gap_change_per_sample,
                "must not be above enter_gap_change_per_sample",
            ));
        }
        validate::non_negative("late_sample_fallback.hold_s", self.hold_s)?;
        if self.smoothing_samples == 0 {
            return Err(ValueError::new(
                "late_sample_fallback.smoothing_samples",
                0.0,
                "must be at least 1",
            ));
        }
        Ok(())
    }
}

/// The supervisor's safety envelope of one joint. The angle limits must lie inside the
/// kinematic model's hard limits (checked by the supervisor, which has the model); the
/// range-of-motion walls are stiff springs that start `wall_margin_rad` inside them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvelopeConfig {
    /// Largest `|tau_s^D|` the supervisor sends.
    pub tau_s_d_max_nm: f64,
    /// Largest rate of change of `tau_s^D`.
    pub tau_s_d_rate_max_nm_per_s: f64,
    /// Range of motion allowed to the exercise.
    pub angle_min_rad: f64,
    pub angle_max_rad: f64,
    /// Largest joint speed; beyond it no exercise torque may push the joint faster.
    pub velocity_max_rad_per_s: f64,
    /// Distance inside the angle limits where the soft wall starts.
    pub wall_margin_rad: f64,
    pub wall_stiffness_nm_per_rad: f64,
    pub wall_damping_nms_per_rad: f64,
}

/// One actuated joint of the exoskeleton.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointConfig {
    /// Key into [`SystemConfig::actuators`].
    pub actuator: String,
    /// Link inertia this joint's controller is designed for, overriding the actuator's
    /// `jl_kg_m2` (the rig's). In the arm a joint sees a pose-dependent inertia; a design
    /// for the smallest is robust to larger ones, the reverse is not (docs/findings.md).
    pub design_jl_kg_m2: Option<f64>,
    /// This joint's LQG tuning, replacing its actuator's `tuning` table (the design
    /// inertia differs per joint, and the tuning that keeps the loop stable against both
    /// the free and the clamped link differs with it: `docs/control.md`, "Delay
    /// margins").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tuning: Option<TuningConfig>,
    /// Required by the supervisor for every joint it drives; agents do not read it.
    pub envelope: Option<EnvelopeConfig>,
    /// The control law this joint's agent runs unless `--law` says otherwise
    /// (`jtf1` when absent). Checked by the agent, which knows the laws.
    #[serde(default)]
    pub law: Option<String>,
    /// How this joint's agent sets `tau_s^D` unless `--shaping` says otherwise (`simple`
    /// when absent), e.g. `shaping = { kind = "interaction-loop", k_tau_l = 1.0 }`.
    #[serde(default)]
    pub shaping: Option<Shaping>,
    /// The table of designs this joint's agent schedules over the link inertia the
    /// supervisor reports, when it runs with `--gain-schedule` (`docs/control.md`, "Gain
    /// scheduling on the pose").
    #[serde(default)]
    pub gain_schedule: Option<GainScheduleConfig>,
}

/// A joint's gain schedule: designs at `points` link inertias spaced evenly in
/// `log(J_l)` from `link_inertia_min_kg_m2` to `link_inertia_max_kg_m2` (the range
/// `M_ii(q)` spans over the joint's poses), each checked as a live retune is.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
#[serde(deny_unknown_fields)]
pub struct GainScheduleConfig {
    pub link_inertia_min_kg_m2: f64,
    pub link_inertia_max_kg_m2: f64,
    /// At least 2.
    pub points: u32,
    /// How far past the midpoint between two points the inertia must go before the
    /// next point takes over, as a fraction of the spacing in `log(J_l)` (0 to 0.5).
    #[serde(default = "GainScheduleConfig::default_hysteresis")]
    pub hysteresis: f64,
}

impl GainScheduleConfig {
    const fn default_hysteresis() -> f64 {
        0.2
    }

    pub fn validate(&self) -> Result<(), ValueError> {
        validate::positive("link_inertia_min_kg_m2", self.link_inertia_min_kg_m2)?;
        validate::positive("link_inertia_max_kg_m2", self.link_inertia_max_kg_m2)?;
        if self.link_inertia_max_kg_m2 <= self.link_inertia_min_kg_m2 {
            return Err(ValueError::new(
                "link_inertia_max_kg_m2",
                self.link_inertia_max_kg_m2,
                "must be greater than link_inertia_min_kg_m2",
            ));
        }
        if !(2..=64).contains(&self.points) {
            return Err(ValueError::new(
                "points",
                f64::from(self.points),
                "must be 2 to 64",
            ));
        }
        if !(0.0..0.5).contains(&self.hysteresis) {
            return Err(ValueError::new(
                "hysteresis",
                self.hysteresis,
                "must be at least 0 and less than 0.5",
            ));
        }
        Ok(())
    }
}

/// The paper's three ways to set a joint's desired sensor torque (section III); the law
/// itself is `joint_agent::shaping::tau_s_d_nm`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Shaping {
    /// `tau_s^D = tau_l^D + tau_g`.
    Simple,
    /// `tau_s^D = tau_l^D + tau_g - Jl thl''`, with the link inertia the correction uses.
    Acceleration { jl_kg_m2: f64 },
    /// `tau_s^D = tau_l^D + tau_g + k_tau_l (tau_l^D - tau_l)` on a handle force sensor's
    /// `tau_l`, with the outer loop's (dimensionless) gain.
    InteractionLoop { k_tau_l: f64 },
}

impl Shaping {
    pub fn name(&self) -> &'static str {
        match self {
            Shaping::Simple => "simple",
            Shaping::Acceleration { .. } => "acceleration",
            Shaping::InteractionLoop { .. } => "interaction-loop",
        }
    }

    /// Whether the law reads a handle force sensor.
    pub fn needs_interaction_sensor(&self) -> bool {
        matches!(self, Shaping::InteractionLoop { .. })
    }

    pub fn validate(&self) -> Result<(), ValueError> {
        match *self {
            Shaping::Simple => Ok(()),
            Shaping::Acceleration { jl_kg_m2 } => {
                validate::positive("jl_kg_m2", jl_kg_m2).map(|_| ())
            }
            Shaping::InteractionLoop { k_tau_l } => {
                validate::non_negative("k_tau_l", k_tau_l).map(|_| ())
            }
        }
    }
}

/// The supervisor's outer loop and the limits that are not per joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SupervisorConfig {
    /// Period of the outer loop in real time; in lockstep the supervisor runs on the
    /// agents' state reports instead (every `agent_state_every` plant ticks).
    pub period_s: f64,
    /// A joint agent or the plant silent for this many supervisor periods is lost, and
    /// every joint goes to its protective stop.
    pub liveness_timeout_periods: u32,
    /// Duration of the bumpless crossfade between exercises (and at start-up).
    pub exercise_ramp_s: f64,
    /// Force budget at the handle (the paper's 100 N).
    pub handle_force_max_n: f64,
    /// Force budgets at the other contact points, by URDF frame (`forearm_cuff`,
    /// `upper_arm_cuff`), N; a Cartesian exercise at a point without one is refused.
    #[serde(default)]
    pub contact_force_max_n: BTreeMap<String, f64>,
    /// Largest joint-space exercise stiffness and damping an operator may ask for.
    pub joint_stiffness_max_nm_per_rad: f64,
    pub joint_damping_max_nms_per_rad: f64,
    /// Largest handle-space exercise stiffness and damping.
    pub handle_stiffness_max_n_per_m: f64,
    pub handle_damping_max_ns_per_m: f64,
    /// Largest reference amplitude and frequency of an exercise.
    pub reference_amplitude_max_rad: f64,
    pub reference_amplitude_max_m: f64,
    pub reference_frequency_max_hz: f64,
    /// Angle assumed for each unactuated, unmeasured joint of the model (J5), for the
    /// gravity and Jacobian computations.
    pub passive_joint_angles_rad: BTreeMap<String, f64>,
}

/// The whole configuration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SystemConfig {
    pub actuators: BTreeMap<String, ActuatorConfig>,
    pub joints: BTreeMap<String, JointConfig>,
    /// Required by the supervisor; agents and the plant do not read it.
    pub supervisor: Option<SupervisorConfig>,
    /// Which arm the exoskeleton is on (the supervisor's model and the simulated arm
    /// follow it); absent: the right arm, as the shipped URDF.
    #[serde(default)]
    pub exoskeleton: ExoskeletonConfig,
}

/// The exoskeleton as a whole.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExoskeletonConfig {
    /// `right` (the shipped URDF) or `left` (its mirror image in the sagittal plane).
    #[serde(default)]
    pub side: ArmSide,
}

/// Which of the patient's arms the exoskeleton is on.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ArmSide {
    #[default]
    Right,
    Left,
}

impl ArmSide {
    pub fn name(self) -> &'static str {
        match self {
            ArmSide::Right => "right",
            ArmSide::Left => "left",
        }
    }
}

/// Why a configuration could not be used.
#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("cannot read configuration {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("configuration {origin} is not valid TOML for this schema: {message}")]
    Parse { origin: String, message: String },
    #[error("configuration {origin}: {context}: {source}")]
    Value {
        origin: String,
        context: String,
        #[source]
        source: ValueError,
    },
    #[error(
        "configuration {origin}: joint {joint} names actuator {actuator:?}, which is not defined (defined: {defined})"
    )]
    UnknownActuator {
        origin: String,
        joint: String,
        actuator: String,
        defined: String,
    },
    #[error("configuration {origin}: no actuator named {name:?} (defined: {defined})")]
    NoSuchActuator {
        origin: String,
        name: String,
        defined: String,
    },
    #[error("configuration {origin}: no joint named {name:?} (defined: {defined})")]
    NoSuchJoint {
        origin: String,
        name: String,
        defined: String,
    },
}

/// The configuration shipped in the repository, compiled in so every binary has working
/// defaults wherever it is started from.
pub const EMBEDDED_CONFIG_TOML: &str = include_str!("../../config/rehabexos.toml");

/// Name used in errors for the embedded configuration.
pub const EMBEDDED_ORIGIN: &str = "<embedded config/rehabexos.toml>";

impl TuningConfig {
    pub fn validate(&self) -> Result<(), ValueError> {
        self.validate_as("tuning")
    }

    /// Validates, naming the fields under `table` (`tuning`, `lqg_hi_tuning`).
    pub fn validate_as(&self, table: &str) -> Result<(), ValueError> {
        validate::positive(&format!("{table}.q1"), self.q1)?;
        validate::positive(&format!("{table}.q2"), self.q2)?;
        validate::positive(
            &format!("{table}.disturbance_variance_nm2_per_s"),
            self.disturbance_variance_nm2_per_s,
        )?;
        if let Some(v) = self.deflection_disturbance_variance_nm2_per_s {
            validate::positive(
                &format!("{table}.deflection_disturbance_variance_nm2_per_s"),
                v,
            )?;
        }
        Ok(())
    }
}

impl FrictionConfig {
    pub fn validate(&self) -> Result<(), ValueError> {
        validate::non_negative("friction.coulomb_nm", self.coulomb_nm)?;
        validate::positive(
            "friction.velocity_scale_rad_per_s",
            self.velocity_scale_rad_per_s,
        )?;
        validate::finite("friction.onset", self.onset)?;
        Ok(())
    }
}

impl ActuatorConfig {
    /// One motor-encoder count as an output angle: `2 pi / (pulses * gear)`.
    pub fn motor_encoder_step_rad(&self) -> f64 {
        std::f64::consts::TAU / (f64::from(self.encoder_pulses_per_rev) * self.gear_ratio)
    }

    /// Counts per output revolution of the link encoder (the configured, ASSUMED, one, or
    /// the motor encoder's at the output; saturating rather than wrapping for absurd gear
    /// ratios).
    pub fn link_encoder_counts(&self) -> u32 {
        self.link_encoder_counts_per_rev.unwrap_or_else(|| {
            (f64::from(self.encoder_pulses_per_rev) * self.gear_ratio)
                .round()
                .clamp(1.0, f64::from(u32::MAX)) as u32
        })
    }

    /// One link-encoder count.
    pub fn link_encoder_step_rad(&self) -> f64 {
        std::f64::consts::TAU / f64::from(self.link_encoder_counts())
    }

    /// Every field checked; the first bad one is reported by its key.
    pub fn validate(&self) -> Result<(), ValueError> {
        validate::positive("jm_kg_m2", self.jm_kg_m2)?;
        validate::positive("jl_kg_m2", self.jl_kg_m2)?;
        validate::positive("k_nm_per_rad", self.k_nm_per_rad)?;
        validate::non_negative("c_nms_per_rad", self.c_nms_per_rad)?;
        validate::positive("sensor_noise_variance_nm2", self.sensor_noise_variance_nm2)?;
        validate::positive("sensor_range_nm", self.sensor_range_nm)?;
        validate::positive("gear_ratio", self.gear_ratio)?;
        validate::positive("motor_torque_max_nm", self.motor_torque_max_nm)?;
        validate::positive(
            "motor_torque_rate_max_nm_per_s",
            self.motor_torque_rate_max_nm_per_s,
        )?;
        validate::positive("motor_speed_max_rad_per_s", self.motor_speed_max_rad_per_s)?;
        if self.encoder_pulses_per_rev == 0 {
            return Err(ValueError::new(
                "encoder_pulses_per_rev",
                0.0,
                "must be at least 1",
            ));
        }
        if self.link_encoder_counts_per_rev == Some(0) {
            return Err(ValueError::new(
                "link_encoder_counts_per_rev",
                0.0,
                "must be at least 1",
            ));
        }
        self.tuning.validate()?;
        if let Some(hi) = &self.lqg_hi_tuning {
            hi.validate_as("lqg_hi_tuning")?;
        }
        if let Some(friction) = &self.friction {
            friction.validate()?;
        }
        if let Some(fallback) = &self.late_sample_fallback {
            fallback.validate()?;
        }
        Ok(())
    }
}

impl EnvelopeConfig {
    pub fn validate(&self) -> Result<(), ValueError> {
        validate::positive("envelope.tau_s_d_max_nm", self.tau_s_d_max_nm)?;
        validate::positive(
            "envelope.tau_s_d_rate_max_nm_per_s",
            self.tau_s_d_rate_max_nm_per_s,
        )?;
        validate::finite("envelope.angle_min_rad", self.angle_min_rad)?;
        validate::finite("envelope.angle_max_rad", self.angle_max_rad)?;
        validate::positive(
            "envelope.velocity_max_rad_per_s",
            self.velocity_max_rad_per_s,
        )?;
        validate::non_negative("envelope.wall_margin_rad", self.wall_margin_rad)?;
        validate::positive(
            "envelope.wall_stiffness_nm_per_rad",
            self.wall_stiffness_nm_per_rad,
        )?;
        validate::non_negative(
            "envelope.wall_damping_nms_per_rad",
            self.wall_damping_nms_per_rad,
        )?;
        if 2.0 * self.wall_margin_rad >= self.angle_max_rad - self.angle_min_rad {
            return Err(ValueError::new(
                "envelope.angle_max_rad",
                self.angle_max_rad,
                "must exceed angle_min_rad by more than twice wall_margin_rad",
            ));
        }
        Ok(())
    }
}

impl SupervisorConfig {
    pub fn validate(&self) -> Result<(), ValueError> {
        validate::positive("supervisor.period_s", self.period_s)?;
        if self.liveness_timeout_periods == 0 {
            return Err(ValueError::new(
                "supervisor.liveness_timeout_periods",
                0.0,
                "must be at least 1",
            ));
        }
        validate::positive("supervisor.exercise_ramp_s", self.exercise_ramp_s)?;
        let positives = [
            ("supervisor.handle_force_max_n", self.handle_force_max_n),
            (
                "supervisor.joint_stiffness_max_nm_per_rad",
                self.joint_stiffness_max_nm_per_rad,
            ),
            (
                "supervisor.joint_damping_max_nms_per_rad",
                self.joint_damping_max_nms_per_rad,
            ),
            (
                "supervisor.handle_stiffness_max_n_per_m",
                self.handle_stiffness_max_n_per_m,
            ),
            (
                "supervisor.handle_damping_max_ns_per_m",
                self.handle_damping_max_ns_per_m,
            ),
            (
                "supervisor.reference_amplitude_max_rad",
                self.reference_amplitude_max_rad,
            ),
            (
                "supervisor.reference_amplitude_max_m",
                self.reference_amplitude_max_m,
            ),
            (
                "supervisor.reference_frequency_max_hz",
                self.reference_frequency_max_hz,
            ),
        ];
        for (field, value) in positives {
            validate::positive(field, value)?;
        }
        for (point, value) in &self.contact_force_max_n {
            validate::positive(&format!("supervisor.contact_force_max_n.{point}"), *value)?;
        }
        for (joint, angle) in &self.passive_joint_angles_rad {
            validate::finite(
                &format!("supervisor.passive_joint_angles_rad.{joint}"),
                *angle,
            )?;
        }
        Ok(())
    }
}

impl SystemConfig {
    /// Parses and validates a configuration held in memory; `origin` names it in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let config: SystemConfig = toml::from_str(text).map_err(|e| ConfigError::Parse {
            origin: origin.to_owned(),
            message: e.to_string(),
        })?;
        config.validate(origin)?;
        Ok(config)
    }

    /// Reads, parses and validates a configuration file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// The configuration shipped with the repository.
    pub fn embedded() -> Result<Self, ConfigError> {
        Self::from_toml_str(EMBEDDED_CONFIG_TOML, EMBEDDED_ORIGIN)
    }

    /// A file if given, else the embedded defaults.
    pub fn load(path: Option<&Path>) -> Result<Self, ConfigError> {
        match path {
            Some(path) => Self::from_file(path),
            None => Self::embedded(),
        }
    }

    fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        for (name, actuator) in &self.actuators {
            actuator.validate().map_err(|source| ConfigError::Value {
                origin: origin.to_owned(),
                context: format!("[actuators.{name}]"),
                source,
            })?;
        }
        for (joint, config) in &self.joints {
            if let Some(jl) = config.design_jl_kg_m2 {
                validate::positive("design_jl_kg_m2", jl).map_err(|source| ConfigError::Value {
                    origin: origin.to_owned(),
                    context: format!("[joints.{joint}]"),
                    source,
                })?;
            }
            if let Some(tuning) = &config.tuning {
                tuning.validate().map_err(|source| ConfigError::Value {
                    origin: origin.to_owned(),
                    context: format!("[joints.{joint}]"),
                    source,
                })?;
            }
            if let Some(schedule) = &config.gain_schedule {
                schedule.validate().map_err(|source| ConfigError::Value {
                    origin: origin.to_owned(),
                    context: format!("[joints.{joint}].gain_schedule"),
                    source,
                })?;
            }
            if let Some(shaping) = &config.shaping {
                shaping.validate().map_err(|source| ConfigError::Value {
                    origin: origin.to_owned(),
                    context: format!("[joints.{joint}].shaping"),
                    source,
                })?;
            }
            if let Some(envelope) = &config.envelope {
                envelope.validate().map_err(|source| ConfigError::Value {
                    origin: origin.to_owned(),
                    context: format!("[joints.{joint}]"),
                    source,
                })?;
            }
            if !self.actuators.contains_key(&config.actuator) {
                return Err(ConfigError::UnknownActuator {
                    origin: origin.to_owned(),
                    joint: joint.clone(),
                    actuator: config.actuator.clone(),
                    defined: self.actuator_names(),
                });
            }
        }
        if let Some(supervisor) = &self.supervisor {
            supervisor.validate().map_err(|source| ConfigError::Value {
                origin: origin.to_owned(),
                context: String::from("[supervisor]"),
                source,
            })?;
        }
        Ok(())
    }

    fn actuator_names(&self) -> String {
        self.actuators
            .keys()
            .cloned()
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// The actuator with this name.
    pub fn actuator(&self, name: &str) -> Result<&ActuatorConfig, ConfigError> {
        self.actuators
            .get(name)
            .ok_or_else(|| ConfigError::NoSuchActuator {
                origin: String::from("(loaded)"),
                name: name.to_owned(),
                defined: self.actuator_names(),
            })
    }

    /// The actuator of this joint as its controller is designed: the actuator's values
    /// with the joint's `design_jl_kg_m2` and `tuning`, where it has them.
    pub fn joint_design_actuator(&self, joint: &str) -> Result<ActuatorConfig, ConfigError> {
        let mut actuator = self.joint_actuator(joint)?.clone();
        if let Some(config) = self.joints.get(joint) {
            if let Some(jl) = config.design_jl_kg_m2 {
                actuator.jl_kg_m2 = jl;
            }
            if let Some(tuning) = config.tuning {
                actuator.tuning = tuning;
            }
        }
        Ok(actuator)
    }

    /// The actuator that drives this joint.
    pub fn joint_actuator(&self, joint: &str) -> Result<&ActuatorConfig, ConfigError> {
        let config = self
            .joints
            .get(joint)
            .ok_or_else(|| ConfigError::NoSuchJoint {
                origin: String::from("(loaded)"),
                name: joint.to_owned(),
                defined: self.joints.keys().cloned().collect::<Vec<_>>().join(", "),
            })?;
        self.actuator(&config.actuator)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn embedded_config_loads_with_paper_ag1_and_assumed_ag2() {
        let config = SystemConfig::embedded().unwrap();
        let ag1 = config.actuator("ag1").unwrap();
        assert_eq!(ag1.provenance, Provenance::Paper);
        assert_eq!(ag1.jm_kg_m2, 2.5);
        assert_eq!(ag1.jl_kg_m2, 0.7);
        assert_eq!(ag1.k_nm_per_rad, 6300.0);
        assert_eq!(ag1.c_nms_per_rad, 11.8);
        assert_eq!(ag1.sensor_noise_variance_nm2, 0.12);
        assert_eq!(ag1.tuning.q1, 500.0);
        assert_eq!(ag1.tuning.q2, 0.1);
        assert_eq!(ag1.tuning.disturbance_variance_nm2_per_s, 1e4);
        assert_eq!(
            config.actuator("ag2").unwrap().provenance,
            Provenance::Assumed
        );
        for joint in ["J1", "J2", "J4"] {
            assert_eq!(config.joints[joint].actuator, "ag1");
        }
        assert_eq!(config.joints["J3"].actuator, "ag2");
        assert!(config.joint_actuator("J3").is_ok());
        // The elbow's controller is designed for the elbow's link, not the rig's.
        let j4 = config.joint_design_actuator("J4").unwrap();
        assert_eq!(j4.jl_kg_m2, 0.186);
        assert_eq!(j4.k_nm_per_rad, ag1.k_nm_per_rad);
        assert_eq!(config.joint_design_actuator("J2").unwrap().jl_kg_m2, 0.7);
        // J3 and J4 carry their own tuning; the others take their actuator's.
        assert_eq!(j4.tuning.disturbance_variance_nm2_per_s, 3e4);
        assert_eq!(j4.tuning.q1, 500.0);
        assert_eq!(
            config.joint_design_actuator("J2").unwrap().tuning,
            ag1.tuning
        );
    }

    /// A joint's own tuning table is validated like an actuator's, named by joint, and
    /// refuses unknown fields.
    #[test]
    fn a_joints_tuning_is_validated_and_named() {
        let line = "tuning = { q1 = 500.0, q2 = 0.1, disturbance_variance_nm2_per_s = 3.0e4, \
                    deflection_disturbance_variance_nm2_per_s = 1.0e4 }";
        let text = |replacement: &str| {
            let text = EMBEDDED_CONFIG_TOML.replacen(line, replacement, 1);
            assert_ne!(text, EMBEDDED_CONFIG_TOML, "fixture did not apply");
            SystemConfig::from_toml_str(&text, "test")
        };
        let err =
            text("tuning = { q1 = 500.0, q2 = -0.1, disturbance_variance_nm2_per_s = 3.0e4 }")
                .unwrap_err()
                .to_string();
        assert!(
            err.contains("[joints.J3]") && err.contains("tuning.q2"),
            "{err}"
        );
        let err = text("tuning = { q1 = 500.0, q2 = 0.1, disturbance_variance = 3.0e4 }")
            .unwrap_err()
            .to_string();
        assert!(err.contains("disturbance_variance"), "{err}");
    }

    #[test]
    fn unknown_field_is_rejected_by_name() {
        let text = EMBEDDED_CONFIG_TOML.replace("jm_kg_m2 = 2.5", "jm_kgm2 = 2.5");
        let err = SystemConfig::from_toml_str(&text, "test").unwrap_err();
        assert!(err.to_string().contains("jm_kgm2"), "{err}");
    }

    #[test]
    fn bad_value_names_table_field_and_value() {
        let text = EMBEDDED_CONFIG_TOML.replace("k_nm_per_rad = 6300.0", "k_nm_per_rad = -6300.0");
        let err = SystemConfig::from_toml_str(&text, "test")
            .unwrap_err()
            .to_string();
        assert!(err.contains("[actuators.ag1]"), "{err}");
        assert!(err.contains("k_nm_per_rad = -6300"), "{err}");
    }

    /// The deflection filter's settings are checked like the rest: a link encoder of no
    /// counts and a negative `V` are refused by name; absent, the link encoder is the
    /// motor's at the output.
    #[test]
    fn the_deflection_filters_settings_are_validated() {
        let config = SystemConfig::embedded().unwrap();
        let ag1 = config.actuator("ag1").unwrap();
        assert_eq!(ag1.link_encoder_counts_per_rev, None);
        assert_eq!(ag1.link_encoder_counts(), 500_000);
        let with_counts = EMBEDDED_CONFIG_TOML.replacen(
            "encoder_pulses_per_rev = 5000",
            "encoder_pulses_per_rev = 5000\nlink_encoder_counts_per_rev = 0",
            1,
        );
        let err = SystemConfig::from_toml_str(&with_counts, "test")
            .unwrap_err()
            .to_string();
        assert!(err.contains("link_encoder_counts_per_rev"), "{err}");
        let negative = EMBEDDED_CONFIG_TOML.replace(
            "deflection_disturbance_variance_nm2_per_s = 1.0e3",
            "deflection_disturbance_variance_nm2_per_s = -1.0",
        );
        let err = SystemConfig::from_toml_str(&negative, "test")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("lqg_hi_tuning.deflection_disturbance_variance_nm2_per_s"),
            "{err}"
        );
    }

    #[test]
    fn joint_with_undefined_actuator_is_rejected() {
        let text = EMBEDDED_CONFIG_TOML.replace("actuator = \"ag2\"", "actuator = \"ag9\"");
        let err = SystemConfig::from_toml_str(&text, "test")
            .unwrap_err()
            .to_string();
        assert!(err.contains("ag9") && err.contains("J3"), "{err}");
    }

    #[test]
    fn a_joint_may_choose_its_setpoint_shaping() {
        let with = |line: &str| {
            let text = EMBEDDED_CONFIG_TOML.replace(
                "[joints.J2]\nactuator = \"ag1\"",
                &format!("[joints.J2]\nactuator = \"ag1\"\n{line}"),
            );
            assert_ne!(text, EMBEDDED_CONFIG_TOML, "fixture did not apply");
            SystemConfig::from_toml_str(&text, "test")
        };
        let config = with("shaping = { kind = \"interaction-loop\", k_tau_l = 1.5 }").unwrap();
        assert_eq!(
            config.joints["J2"].shaping,
            Some(Shaping::InteractionLoop { k_tau_l: 1.5 })
        );
        let config = with("shaping = { kind = \"acceleration\", jl_kg_m2 = 0.07 }").unwrap();
        assert_eq!(
            config.joints["J2"].shaping,
            Some(Shaping::Acceleration { jl_kg_m2: 0.07 })
        );
        assert_eq!(SystemConfig::embedded().unwrap().joints["J2"].shaping, None);
        let err = with("shaping = { kind = \"interaction-loop\", k_tau_l = -1.0 }")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("[joints.J2].shaping") && err.contains("k_tau_l"),
            "{err}"
        );
        let err = with("shaping = { kind = \"telepathy\" }")
            .unwrap_err()
            .to_string();
        assert!(err.contains("telepathy"), "{err}");
        let err = with("shaping = { kind = \"acceleration\", jl = 0.1 }")
            .unwrap_err()
            .to_string();
        assert!(err.contains("jl"), "{err}");
    }

    #[test]
    fn lookups_of_missing_names_list_what_exists() {
        let config = SystemConfig::embedded().unwrap();
        let err = config.actuator("ag7").unwrap_err().to_string();
        assert!(err.contains("ag1, ag2"), "{err}");
        assert!(config.joint_actuator("J9").is_err());
    }
}
