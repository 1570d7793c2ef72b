//! One scenario run in one process: the plant (`sim_plant::Scenario`) and the regulator
//! (`joint_agent::Regulator`) stepped in lockstep, exactly as the distributed loop steps
//! them (sample at tick n, one regulator step, the command held over the next period),
//! so the two can be compared number for number.

use joint_agent::setpoint::SetpointProfile;
use joint_agent::shaping::{LinkAccelerationEstimator, Shaping};
use joint_agent::{
    DesignKind, FrictionModel, JointModel, Law, Regulator, StepInput, TorqueLimits, Tuning,
    design_continuous, design_discrete,
};
use protocol::SystemConfig;
use serde::Serialize;
use sim_plant::{JointDrive, Scenario, ScenarioOptions};
use thiserror::Error;

/// How the controller gets its states.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum States {
    /// The Kalman filter, fed the measured sensor torque.
    Estimated,
    /// The plant's true `tau_s`, `tau_s'` and lumped disturbance (Fig. 7 ignores
    /// measurement errors).
    Exact,
}

/// Everything that defines a run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunSpec {
    pub scenario: String,
    pub law: Law,
    pub states: States,
    pub design: DesignKind,
    pub period_s: f64,
    pub seed: u64,
    /// Use the friction model (law 5); `None`: the scenario's choice.
    pub friction_model: Option<bool>,
    /// Setpoint profile; `None`: the scenario's.
    pub setpoint: Option<String>,
    /// Overrides of the design's tuning (`None`: the actuator configuration's).
    pub q1: Option<f64>,
    pub q2: Option<f64>,
    pub v: Option<f64>,
    /// Plant mismatch for robustness studies.
    pub jl_scale: f64,
    pub k_scale: f64,
    /// Pure transport delay between the sample and the applied torque, in periods.
    pub delay_periods: usize,
    /// Override the scenario's duration.
    pub duration_s: Option<f64>,
    /// Start of the window the error metrics cover (the paper's transient is excluded).
    pub metrics_from_s: f64,
    /// How `tau_s^D` is set from `tau_l^D` (the profile minus gravity) and `tau_g`:
    /// the paper's three ways (section III).
    pub shaping: Shaping,
    /// Noise of the handle's force sensor as an interaction torque, Nm rms (ASSUMED;
    /// the interaction loop reads it).
    pub handle_sensor_noise_nm: f64,
}

pub use sim_plant::HANDLE_SENSOR_NOISE_NM;

impl RunSpec {
    pub fn new(scenario: &str, law: Law) -> Self {
        Self {
            scenario: scenario.to_owned(),
            law,
            states: States::Estimated,
            design: DesignKind::Discrete,
            period_s: 1e-3,
            seed: 1,
            friction_model: None,
            setpoint: None,
            q1: None,
            q2: None,
            v: None,
            jl_scale: 1.0,
            k_scale: 1.0,
            delay_periods: 0,
            duration_s: None,
            metrics_from_s: 2.0,
            shaping: Shaping::Simple,
            handle_sensor_noise_nm: HANDLE_SENSOR_NOISE_NM,
        }
    }
}

/// One tick of a run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TraceRow {
    pub time_s: f64,
    pub tau_s_d_nm: f64,
    pub tau_s_nm: f64,
    pub tau_s_measured_nm: f64,
    pub tau_s_hat_nm: f64,
    pub disturbance_hat_nm: f64,
    /// `tau_l + tau_g`: what the disturbance estimate is compared with.
    pub tau_lg_nm: f64,
    pub tau_m_nm: f64,
    pub theta_l_rad: f64,
    pub error_nm: f64,
    /// The desired interaction torque `tau_l^D` and the true one, `tau_l`.
    pub tau_l_d_nm: f64,
    pub tau_l_nm: f64,
}

impl TraceRow {
    pub const CSV_HEADER: &'static str = "time_s,tau_s_d_nm,tau_s_nm,tau_s_measured_nm,tau_s_hat_nm,disturbance_hat_nm,tau_lg_nm,tau_m_nm,theta_l_rad,error_nm,tau_l_d_nm,tau_l_nm";

    pub fn csv(&self) -> String {
        format!(
            "{},{},{},{},{},{},{},{},{},{},{},{}",
            self.time_s,
            self.tau_s_d_nm,
            self.tau_s_nm,
            self.tau_s_measured_nm,
            self.tau_s_hat_nm,
            self.disturbance_hat_nm,
            self.tau_lg_nm,
            self.tau_m_nm,
            self.theta_l_rad,
            self.error_nm,
            self.tau_l_d_nm,
            self.tau_l_nm
        )
    }
}

/// The figures a run is judged by (over `t >= metrics_from_s`, except the peaks of the
/// motor torque, which cover the whole run).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Metrics {
    /// `max |tau_s - tau_s^D|`.
    pub max_abs_error_nm: f64,
    pub rms_error_nm: f64,
    pub peak_motor_torque_nm: f64,
    pub rms_motor_torque_nm: f64,
    /// `max |d^ - (tau_l + tau_g)|`: the interaction-torque estimate's error.
    pub max_abs_tau_l_estimate_error_nm: f64,
    pub rms_tau_l_estimate_error_nm: f64,
    /// `max |tau_l - tau_l^D|`: what the user feels against what the exercise asks.
    pub max_abs_interaction_error_nm: f64,
    pub rms_interaction_error_nm: f64,
    /// A non-finite value or a sensor on its stop: the loop did not hold.
    pub diverged: bool,
    pub ticks: u64,
}

#[derive(Debug, Error)]
pub enum RunError {
    #[error("configuration: {0}")]
    Config(#[from] protocol::ConfigError),
    #[error("plant: {0}")]
    Plant(#[from] sim_plant::PlantError),
    #[error("design: {0}")]
    Design(#[from] joint_agent::DesignError),
    #[error("invalid value: {0}")]
    Value(#[from] protocol::ValueError),
    #[error("{0}")]
    Setpoint(String),
    #[error("{0}")]
    Unsupported(String),
}

/// A finished run.
#[derive(Debug, Clone)]
pub struct RunResult {
    pub metrics: Metrics,
    pub trace: Vec<TraceRow>,
}

/// Builds the regulator an agent would run for this spec and actuator.
pub fn build_regulator(
    spec: &RunSpec,
    actuator: &protocol::ActuatorConfig,
    friction_model: bool,
) -> Result<Regulator, RunError> {
    let model = JointModel::from_actuator(actuator)?;
    let base = Tuning::for_law(actuator, spec.law)?;
    let tuning = Tuning::new(
        spec.q1.unwrap_or(base.q1),
        spec.q2.unwrap_or(base.q2),
        base.w_nm2,
        spec.v.unwrap_or(base.v),
    )?;
    let limits = TorqueLimits::new(
        actuator.motor_torque_max_nm,
        actuator.motor_torque_rate_max_nm_per_s,
    )?;
    let friction = match (&actuator.friction, friction_model) {
        (Some(f), true) => Some(FrictionModel::from_config(f)?),
        _ => None,
    };
    let law = spec.law.spec();
    Ok(match spec.design {
        DesignKind::Discrete => {
            let d = design_discrete(&model, &tuning, &law, spec.period_s)?;
            Regulator::from_discrete(&d, limits, friction)
        }
        DesignKind::Continuous => {
            let c = design_continuous(&model, &tuning, &law)?;
            Regulator::from_continuous_naive(&c, spec.period_s, limits, friction)?
        }
    })
}

/// Runs a scenario in lockstep and measures it.
pub fn run(spec: &RunSpec, config: &SystemConfig) -> Result<RunResult, RunError> {
    protocol::validate::positive("period", spec.period_s)?;
    let options = ScenarioOptions {
        seed: spec.seed,
        jl_scale: spec.jl_scale,
        k_scale: spec.k_scale,
        ..ScenarioOptions::default()
    };
    let mut scenario = Scenario::build(&spec.scenario, config, &options)?;
    if scenario.joints.len() != 1 {
        return Err(RunError::Unsupported(format!(
            "scenario {} has {} joints and takes its setpoints from the supervisor; the \
             in-process runner steps one joint with a local profile (run the plant, the \
             agents and the supervisor as processes instead)",
            scenario.name,
            scenario.joints.len()
        )));
    }
    let actuator = config.actuator(&scenario.actuators[0])?.clone();
    let friction_model = spec
        .friction_model
        .unwrap_or(scenario.controller.friction_model);
    let profile: SetpointProfile = spec
        .setpoint
        .as_deref()
        .or(scenario.controller.setpoint)
        .ok_or_else(|| {
            RunError::Setpoint(format!(
                "scenario {} has no local setpoint profile: pass one",
                scenario.name
            ))
        })?
        .parse()
        .map_err(RunError::Setpoint)?;
    let mut regulator = build_regulator(spec, &actuator, friction_model)?;
    let (k_true, jm_true) = match scenario.plant.drive(0)? {
        JointDrive::Flexible(p) => (p.k_nm_per_rad, p.jm_kg_m2),
        JointDrive::Passive(_) => (0.0, 1.0),
    };
    // The disturbance the controller's model lumps: tau_l + tau_g - tau_d Jl/Jm, with the
    // true link inertia (prescribed motion and the rig have one).
    let jl_true = actuator.jl_kg_m2 * spec.jl_scale;
    let duration_s = spec.duration_s.unwrap_or(scenario.duration_s);
    let ticks = (duration_s / spec.period_s).round() as u64;
    let mut trace = Vec::with_capacity(ticks as usize);
    let mut in_flight = std::collections::VecDeque::from(vec![0.0; spec.delay_periods]);
    let mut diverged = false;

    spec.shaping.validate()?;
    let mut link_acceleration =
        LinkAccelerationEstimator::new(joint_agent::shaping::DEFAULT_BANDWIDTH_HZ)?;
    // The same handle sensor `sim-plant run` publishes for the rig.
    let mut handle_sensor = sim_plant::HandleSensor::new(spec.handle_sensor_noise_nm, spec.seed)?;
    let first = scenario.plant.sample().sensors[0].tau_s_nm;
    regulator.initialise(first);
    let sensor_range = actuator.sensor_range_nm;
    for tick in 0..ticks {
        let time_s = tick as f64 * spec.period_s;
        let sample = scenario.plant.sample();
        let sensor = sample.sensors[0];
        let truth = sample.truth[0];
        // The profile is the simple law's tau_l^D + tau_g.
        let tau_l_d_nm = profile.value_nm(time_s) - truth.tau_g_nm;
        let acceleration = link_acceleration.update(sensor.theta_l_rad, spec.period_s);
        let handle_sensor_nm = handle_sensor.measure(truth.tau_l_nm);
        let tau_s_d_nm = joint_agent::shaping::tau_s_d_nm(
            spec.shaping,
            tau_l_d_nm,
            truth.tau_g_nm,
            acceleration,
            handle_sensor_nm,
        );
        let input = StepInput {
            tau_s_measured_nm: sensor.tau_s_nm,
            motor_velocity_rad_per_s: sensor.omega_m_rad_per_s,
            tau_s_d_nm,
            tau_s_d_rate_nm_per_s: profile.rate_nm_per_s(time_s),
        };
        let tau_lg = truth.tau_l_nm + truth.tau_g_nm;
        let out = match spec.states {
            States::Estimated => regulator.step(&input),
            States::Exact => {
                let tau_d_hat = regulator
                    .friction()
                    .map_or(0.0, |f| f.torque_nm(truth.omega_m_rad_per_s));
                let d = tau_lg - (truth.tau_d_nm - tau_d_hat) * jl_true / jm_true;
                let x = [
                    truth.tau_s_nm,
                    k_true * (truth.omega_l_rad_per_s - truth.omega_m_rad_per_s),
                    d,
                    0.0,
                ];
                regulator.step_exact(&x, &input)
            }
        };
        let applied = if spec.delay_periods == 0 {
            out.tau_m_nm
        } else {
            in_flight.push_back(out.tau_m_nm);
            in_flight.pop_front().unwrap_or(0.0)
        };
        let error_nm = truth.tau_s_nm - tau_s_d_nm;
        trace.push(TraceRow {
            time_s,
            tau_s_d_nm,
            tau_s_nm: truth.tau_s_nm,
            tau_s_measured_nm: sensor.tau_s_nm,
            tau_s_hat_nm: regulator.tau_s_hat_nm(),
            disturbance_hat_nm: regulator.disturbance_hat_nm(),
            tau_lg_nm: tau_lg,
            tau_m_nm: out.tau_m_nm,
            theta_l_rad: truth.theta_l_rad,
            error_nm,
            tau_l_d_nm,
            tau_l_nm: truth.tau_l_nm,
        });
        if !error_nm.is_finite() || truth.tau_s_nm.abs() >= sensor_range {
            diverged = true;
            break;
        }
        scenario.plant.step(&[applied], spec.period_s)?;
    }
    let metrics = measure(&trace, spec.metrics_from_s, diverged);
    Ok(RunResult { metrics, trace })
}

/// The metrics of a trace.
pub fn measure(trace: &[TraceRow], from_s: f64, diverged: bool) -> Metrics {
    let mut max_e: f64 = 0.0;
    let mut sum_e2 = 0.0;
    let mut max_l: f64 = 0.0;
    let mut sum_l2 = 0.0;
    let mut n = 0usize;
    let mut peak_m: f64 = 0.0;
    let mut sum_m2 = 0.0;
    let mut max_i: f64 = 0.0;
    let mut sum_i2 = 0.0;
    for row in trace {
        peak_m = peak_m.max(row.tau_m_nm.abs());
        sum_m2 += row.tau_m_nm * row.tau_m_nm;
        if row.time_s >= from_s {
            n += 1;
            max_e = max_e.max(row.error_nm.abs());
            sum_e2 += row.error_nm * row.error_nm;
            let le = row.disturbance_hat_nm - row.tau_lg_nm;
            max_l = max_l.max(le.abs());
            sum_l2 += le * le;
            let ie = row.tau_l_nm - row.tau_l_d_nm;
            max_i = max_i.max(ie.abs());
            sum_i2 += ie * ie;
        }
    }
    let rms = |s: f64, n: usize| {
        if n > 0 {
            (s / n as f64).sqrt()
        } else {
            f64::NAN
        }
    };
    Metrics {
        max_abs_error_nm: if n > 0 { max_e } else { f64::NAN },
        rms_error_nm: rms(sum_e2, n),
        peak_motor_torque_nm: peak_m,
        rms_motor_torque_nm: rms(sum_m2, trace.len()),
        max_abs_tau_l_estimate_error_nm: if n > 0 { max_l } else { f64::NAN },
        rms_tau_l_estimate_error_nm: rms(sum_l2, n),
        max_abs_interaction_error_nm: if n > 0 { max_i } else { f64::NAN },
        rms_interaction_error_nm: rms(sum_i2, n),
        diverged,
        ticks: trace.len() as u64,
    }
}
