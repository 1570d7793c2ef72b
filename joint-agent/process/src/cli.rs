//! Command-line pieces of the agent binary that are worth testing without a process:
//! turning `--actuator` plus per-parameter overrides into a validated model and tuning
//! (`design`), and the flags of `run` into [`AgentParams`].

use std::path::PathBuf;

use clap::Args;
use protocol::SystemConfig;

use clap::builder::TypedValueParser;
use joint_agent::agent::{AgentParams, DesignKind, SetpointSource};
use joint_agent::design::{Law, PaperGains, parse_law};
use joint_agent::model::{JointModel, Tuning};
use joint_agent::setpoint::SetpointProfile;
use joint_agent::shaping::Shaping;
use protocol::Pacing;
use protocol::status::agent::json_text;
use serde::Deserialize;

/// `--design`: discrete or continuous.
fn design_kind_parser() -> impl clap::builder::TypedValueParser<Value = DesignKind> {
    clap::builder::PossibleValuesParser::new(["discrete", "continuous"])
        .try_map(|s| s.parse::<DesignKind>())
}

/// The actuator and every parameter override (SI units at the output shaft, as in
/// docs/control.md section 1).
#[derive(Debug, Clone, Args)]
pub struct ParamArgs {
    /// Configuration file (default: the embedded config/rehabexos.toml).
    #[arg(long, value_name = "PATH")]
    pub config: Option<PathBuf>,
    /// Actuation group from the configuration.
    #[arg(long, default_value = "ag1")]
    pub actuator: String,
    /// Motor-side inertia, kg m^2.
    #[arg(long, allow_hyphen_values = true)]
    pub jm: Option<f64>,
    /// Link-side inertia, kg m^2.
    #[arg(long, allow_hyphen_values = true)]
    pub jl: Option<f64>,
    /// Joint stiffness, Nm/rad.
    #[arg(long, allow_hyphen_values = true)]
    pub k: Option<f64>,
    /// Joint damping, Nm s/rad.
    #[arg(long, allow_hyphen_values = true)]
    pub c: Option<f64>,
    /// LQ weight on (tau_s - tau_s^D)^2.
    #[arg(long, allow_hyphen_values = true)]
    pub q1: Option<f64>,
    /// LQ weight on tau_s'^2.
    #[arg(long, allow_hyphen_values = true)]
    pub q2: Option<f64>,
    /// Sensor-noise variance W, Nm^2.
    #[arg(long, allow_hyphen_values = true)]
    pub w: Option<f64>,
    /// Disturbance process-noise variance V.
    #[arg(long, allow_hyphen_values = true)]
    pub v: Option<f64>,
    /// Control period, s.
    #[arg(long, default_value_t = 1e-3, allow_hyphen_values = true)]
    pub period: f64,
    /// Control law: jtf1 (the paper's), jtf2, jtf3, jtf1-rate, lqg-hi.
    #[arg(long, default_value = "jtf1", value_parser = parse_law)]
    pub law: Law,
}

/// The resolved inputs of a design.
#[derive(Debug, Clone)]
pub struct Resolved {
    pub model: JointModel,
    pub tuning: Tuning,
}

/// Loads the actuator, applies the overrides and validates each value under the name of
/// the flag that set it (so `--jm -1` is reported as `jm`, not as a config key).
pub fn resolve(args: &ParamArgs) -> anyhow::Result<Resolved> {
    use anyhow::Context;
    let config = SystemConfig::load(args.config.as_deref()).context("loading configuration")?;
    let actuator = config.actuator(&args.actuator)?.clone();
    let pick = |flag: &str, over: Option<f64>, base: f64| -> anyhow::Result<f64> {
        match over {
            Some(v) => Ok(protocol::validate::finite(&format!("--{flag}"), v)?),
            None => Ok(base),
        }
    };
    let jm = pick("jm", args.jm, actuator.jm_kg_m2)?;
    let jl = pick("jl", args.jl, actuator.jl_kg_m2)?;
    let k = pick("k", args.k, actuator.k_nm_per_rad)?;
    let c = pick("c", args.c, actuator.c_nms_per_rad)?;
    let base = match args.law {
        Law::LqgHi => actuator.lqg_hi_tuning.ok_or_else(|| {
            anyhow::anyhow!(
                "actuator {}: law lqg-hi needs an [actuators.{}.lqg_hi_tuning] table",
                args.actuator,
                args.actuator
            )
        })?,
        _ => actuator.tuning,
    };
    let q1 = pick("q1", args.q1, base.q1)?;
    let q2 = pick("q2", args.q2, base.q2)?;
    let w = pick("w", args.w, actuator.sensor_noise_variance_nm2)?;
    let v = pick("v", args.v, base.disturbance_variance_nm2_per_s)?;
    let named = |field: &str, e: protocol::ValueError| {
        let flag = match field {
            "jm_kg_m2" => "jm",
            "jl_kg_m2" => "jl",
            "k_nm_per_rad" => "k",
            "c_nms_per_rad" => "c",
            "w" => "w",
            other => other,
        };
        protocol::ValueError::new(format!("--{flag}"), e.value, e.reason)
    };
    let model = JointModel::new(jm, jl, k, c).map_err(|e| named(&e.field.clone(), e))?;
    let tuning = Tuning::new(q1, q2, w, v).map_err(|e| named(&e.field.clone(), e))?;
    protocol::validate::positive("--period", args.period)?;
    Ok(Resolved { model, tuning })
}

/// `joint-agent run`: one joint's control process.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// The joint this agent controls (J1 .. J4 in the shipped configuration).
    #[arg(long)]
    pub joint: protocol::JointId,
    /// Configuration file (default: the embedded config/rehabexos.toml).
    #[arg(long, value_name = "PATH")]
    pub config: Option<PathBuf>,
    /// Control law: jtf1 (the paper's), jtf2, jtf3, jtf1-rate, lqg-hi. Default: the
    /// joint's `law` in the configuration, else jtf1.
    #[arg(long, value_parser = parse_law)]
    pub law: Option<Law>,
    /// Regulator design: discrete (for the period) or the paper's continuous gains.
    #[arg(long, default_value_t = DesignKind::Discrete, value_parser = design_kind_parser())]
    pub design: DesignKind,
    /// Cancel the configured friction model (paper eq. 5).
    #[arg(long)]
    pub friction_model: bool,
    /// Link inertia the regulator is designed for, kg m^2. Default: the joint's
    /// `design_jl_kg_m2` in the configuration (its smallest inertia in the arm), else its
    /// actuator's `jl_kg_m2` (the test rig's link). The rig scenarios pass the rig's.
    #[arg(long = "jl", value_name = "KG_M2", allow_hyphen_values = true)]
    pub design_jl_kg_m2: Option<f64>,
    /// Control period, s (the plant's period).
    #[arg(long, default_value_t = 1e-3, allow_hyphen_values = true)]
    pub period: f64,
    /// How the plant is paced: realtime or lockstep.
    #[arg(long, default_value_t = Pacing::RealTime, value_parser = zenoh_driver::flags::pacing_parser())]
    pub timing: Pacing,
    /// Which thread steps the loop on a sensor sample: receive-thread (inside zenoh's
    /// receive callback, one thread wake-up fewer per sample; real time only),
    /// control-thread (zenoh's receive thread queues the sample for the agent's control
    /// thread), or auto: receive-thread in real time, control-thread in lockstep.
    #[arg(long, value_enum, default_value_t = StepOn::Auto)]
    pub step_on: StepOn,
    /// Local setpoint profile instead of the supervisor's setpoints: paper, const:V,
    /// sine:A:F[:OFFSET], step:V:T (Nm, Hz, s; as a function of plant time).
    #[arg(long, value_name = "PROFILE", allow_hyphen_values = true)]
    pub setpoint: Option<SetpointProfile>,
    /// Sensor stale after this many periods without a sample (real time; in lockstep a
    /// tick gap of this size). 20 ms at 1 kHz: on a loaded 2-core VM the sample arrival
    /// jitter's p99 reached 6-8 ms, so 5 periods latched torque-off on healthy runs.
    #[arg(long, default_value_t = 20)]
    pub sensor_timeout_periods: u32,
    /// Lockstep: sensor or setpoint stale after this long without one on the wall clock.
    #[arg(long, default_value_t = 2000)]
    pub lockstep_timeout_ms: u64,
    /// Setpoint stale after this many periods without one.
    #[arg(long, default_value_t = 20)]
    pub setpoint_timeout_periods: u32,
    /// Protective stop: ramp time of the interaction term to zero, s.
    #[arg(long, default_value_t = 0.5, allow_hyphen_values = true)]
    pub ramp_s: f64,
    /// Protective stop: torque off if still in force after this long, s.
    #[arg(long, default_value_t = 2.0, allow_hyphen_values = true)]
    pub protective_torque_off_s: f64,
    /// Live tuning: refuse a new design whose delay margin (periods, against the free and
    /// the clamped link) is below this. 2 by default: with a margin of exactly one a
    /// stiffly held link and a 1 ms delay leave a barely damped ring (exo-lab reproduce).
    #[arg(long, default_value_t = 2)]
    pub tune_min_delay_margin_periods: usize,
    /// Live tuning: how long, s, the old law's torque takes to fade into the new one's
    /// after a swap (smoothstep; 0: switch at once, bounded by the rate limit only).
    #[arg(long, default_value_t = 0.5, allow_hyphen_values = true)]
    pub retune_transfer_s: f64,
    /// How tau_s^D is set (the paper's section III): simple (tau_l^D + tau_g),
    /// acceleration:JL (minus JL kg m^2 times the estimated link acceleration) or
    /// interaction-loop:K (plus K (tau_l^D - tau_l) on the handle sensor's tau_l, read
    /// from <prefix>/<joint>/interaction). Default: the joint's `shaping` in the
    /// configuration, else simple.
    #[arg(long, value_name = "LAW", value_parser = parse_shaping)]
    pub shaping: Option<Shaping>,
    /// Bandwidth of the link-acceleration estimate the acceleration shaping uses, Hz.
    #[arg(long, default_value_t = joint_agent::shaping::DEFAULT_BANDWIDTH_HZ, allow_hyphen_values = true)]
    pub link_acceleration_bandwidth_hz: f64,
    /// Run the design in force whatever the sample gaps, ignoring the actuator's
    /// `late_sample_fallback` law (docs/control.md, "The fallback law").
    #[arg(long)]
    pub no_late_sample_fallback: bool,
    /// What the Kalman filter reads: torque (the sensor alone, the paper's) or
    /// deflection (the sensor and the encoders' deflection through the stiffness; the
    /// link encoder is the actuator's `link_encoder_counts_per_rev`, ASSUMED; see
    /// docs/control.md, "The deflection filter").
    #[arg(long, default_value = "torque", value_parser = parse_filter)]
    pub filter: joint_agent::Filter,
    /// The law's set-point gain: design (the LQ feed-forward, the paper's) or
    /// unit-static (scaled so that at rest tau_s is tau_s^D on the model; a feed-forward
    /// gain, the loop's margins stay; docs/control.md).
    #[arg(long, default_value = "design", value_parser = parse_setpoint_gain)]
    pub setpoint_gain: joint_agent::SetpointGain,
    /// Schedule the design over the link inertia the supervisor sends with each setpoint
    /// (`M_ii(q)`), with the joint's `gain_schedule` table of the configuration: designs
    /// checked at start-up, switched bumplessly (docs/control.md, "Gain scheduling on
    /// the pose"). Live retunes are then refused.
    #[arg(long)]
    pub gain_schedule: bool,
    /// Publish the binary JointState every N samples (real time, counted from the start);
    /// in lockstep after every sample whose plant tick is a multiple of N, so every agent
    /// reports the ticks the supervisor waits for.
    #[arg(long, default_value_t = 4)]
    pub state_every: u32,
    /// Rate of the JSON status, Hz.
    #[arg(long, default_value_t = 10.0, allow_hyphen_values = true)]
    pub status_hz: f64,
    /// Stop after this many seconds.
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Stop after this many sensor samples (for tests).
    #[arg(long, value_name = "N")]
    pub max_samples: Option<u64>,
    /// Print a one-line JSON summary on stdout at exit.
    #[arg(long)]
    pub summary: bool,
    /// The black box (`--blackbox-s`, `--blackbox-dir`, `--blackbox-max-dumps`).
    #[command(flatten)]
    pub blackbox: crate::blackbox_writer::BlackboxArgs,
    #[command(flatten)]
    pub realtime: zenoh_driver::realtime::RealtimeArgs,
    #[command(flatten)]
    pub zenoh: zenoh_driver::ZenohArgs,
}

impl RunArgs {
    /// The joint's core from the configuration and the flags, with its start-up line on
    /// stderr (actuator, design, gains, timing, the stepping thread). Also returns the
    /// actuator the design used (the black box records it).
    pub fn build_core(
        &self,
        step_on: StepOn,
    ) -> anyhow::Result<(joint_agent::AgentCore, protocol::ActuatorConfig)> {
        use anyhow::Context;
        use joint_agent::AgentCore;
        let joint = self.joint;
        let config = SystemConfig::load(self.config.as_deref()).context("loading configuration")?;
        let joint_name = joint.to_string();
        let mut actuator = config.joint_design_actuator(&joint_name)?;
        if let Some(jl) = self.design_jl_kg_m2 {
            actuator.jl_kg_m2 = protocol::validate::positive("--jl", jl)?;
        }
        let actuator = &actuator;
        let actuator_name = config
            .joints
            .get(&joint_name)
            .map_or("?", |j| j.actuator.as_str());
        let configured_law = match config
            .joints
            .get(&joint_name)
            .and_then(|j| j.law.as_deref())
        {
            Some(name) => Some(
                joint_agent::design::parse_law(name)
                    .map_err(|e| anyhow::anyhow!("configuration: joints.{joint_name}.law: {e}"))?,
            ),
            None => None,
        };
        let configured_shaping = config.joints.get(&joint_name).and_then(|j| j.shaping);
        let mut params = self.params(configured_law, configured_shaping);
        if self.gain_schedule {
            params.gain_schedule = Some(
                config
                    .joints
                    .get(&joint_name)
                    .and_then(|j| j.gain_schedule)
                    .ok_or_else(|| {
                        anyhow::anyhow!(
                            "--gain-schedule: the configuration has no joints.{joint_name}.gain_schedule table"
                        )
                    })?,
            );
        }
        let core = AgentCore::new(actuator, params)?;
        let info = core.info(core.status());
        let gains = GainsShown::of(&info.gains_in_force)
            .context("the design's gains_in_force (a bug in the design code)")?;
        // The setpoint source and the shaping as the info shows them (keys sorted).
        let setpoint_source = json_text(&info.setpoint_source)?;
        let shaping = json_text(&info.shaping)?;
        eprintln!(
            "joint-agent {joint}: actuator {actuator_name} ({}), designed for a {} kg m^2 link, law {}, {} design at {:.0} Hz{}, \
             K = {}, L = {}, k1..k4 = {:.3} {:.3} {:.3} {:.3}, closed-loop spectral radius {:.6}; \
             setpoint {}, shaping {}, timing {}, stepping on the {} thread",
            format!("{:?}", actuator.provenance).to_lowercase(),
            actuator.jl_kg_m2,
            params.law.name(),
            params.design.name(),
            1.0 / params.period_s,
            if params.friction_model {
                " with friction compensation"
            } else {
                ""
            },
            json_text(&gains.k)?,
            json_text(&gains.l)?,
            gains.paper.k1,
            gains.paper.k2,
            gains.paper.k3,
            gains.paper.k4,
            info.closed_loop_spectral_radius,
            setpoint_source,
            shaping,
            params.timing.as_str(),
            match step_on {
                StepOn::ReceiveThread => "receive",
                StepOn::ControlThread | StepOn::Auto => "control",
            },
        );
        if let Some(schedule) = &info.gain_schedule {
            let points: Vec<String> = schedule
                .points
                .iter()
                .map(|p| {
                    format!(
                        "{:.3} kg m^2 (radius {:.4}, delay margin {}/{} periods, {}/{} at its neighbours)",
                        p.link_inertia_kg_m2,
                        p.closed_loop_spectral_radius,
                        p.delay_margin_periods.free_link_periods,
                        p.delay_margin_periods.clamped_link_periods,
                        p.neighbour_delay_margin_periods.free_link_periods,
                        p.neighbour_delay_margin_periods.clamped_link_periods,
                    )
                })
                .collect();
            eprintln!(
                "joint-agent {joint}: gain schedule over the link inertia, {} designs, dwell {} periods: {}",
                points.len(),
                schedule.dwell_periods,
                points.join(", ")
            );
        }
        Ok((core, actuator.clone()))
    }
}

/// The parts of the info's `gains_in_force` the agent's log lines show. The field is a
/// JSON value in [`protocol::status::agent::AgentInfo`] (its shape is the design code's,
/// `joint_agent::retune::build`): read here as the struct that code writes.
#[derive(Debug, Deserialize)]
pub(crate) struct GainsShown {
    #[serde(rename = "K")]
    pub k: Vec<f64>,
    #[serde(rename = "L")]
    pub l: Vec<f64>,
    pub paper: PaperGains,
}

impl GainsShown {
    pub fn of(gains_in_force: &serde_json::Value) -> Result<Self, serde_json::Error> {
        Self::deserialize(gains_in_force)
    }
}

/// Parses `--shaping`: `simple`, `acceleration:JL_KG_M2`, `interaction-loop:K`.
pub fn parse_shaping(s: &str) -> Result<Shaping, String> {
    let (name, value) = match s.split_once(':') {
        Some((name, value)) => (name, Some(value)),
        None => (s, None),
    };
    let number = |what: &str| -> Result<f64, String> {
        let text = value.ok_or_else(|| format!("{name} needs its {what}: {name}:VALUE"))?;
        text.parse::<f64>()
            .map_err(|e| format!("{name}: {what} {text:?}: {e}"))
    };
    let shaping = match name {
        "simple" if value.is_none() => Shaping::Simple,
        "simple" => return Err(String::from("simple takes no value")),
        "acceleration" => Shaping::Acceleration {
            jl_kg_m2: number("link inertia (kg m^2)")?,
        },
        "interaction-loop" => Shaping::InteractionLoop {
            k_tau_l: number("gain k_tau_l")?,
        },
        other => {
            return Err(format!(
                "unknown shaping {other:?} (known: simple, acceleration:JL_KG_M2, interaction-loop:K)"
            ));
        }
    };
    shaping.validate().map_err(|e| e.to_string())?;
    Ok(shaping)
}

/// Which thread steps the control loop when a sensor sample arrives (`--step-on`).
///
/// Measured with `exo-lab bench-loop` (4 joints, 1 kHz, 30 s, four alternated pairs on
/// a quiet machine): stepping on the receive thread gave loop p99 421-463 us against
/// 476-500 us, and no missed sample in any run against 0-30; hence the real-time default.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum StepOn {
    /// ReceiveThread in real time, ControlThread in lockstep.
    Auto,
    /// The agent's own control thread, woken through a queue.
    ControlThread,
    /// Zenoh's receive thread, inside the subscriber's callback. The control thread then
    /// only keeps time (deadlines, status, retunes) once a period. Real time only: a
    /// lockstep put waits when the transport's queue is full, and on the receive thread
    /// that would stall the very link that drains it.
    ReceiveThread,
}

impl StepOn {
    /// The thread that steps for this timing; an error for receive-thread in lockstep.
    pub fn resolve(self, timing: Pacing) -> Result<StepOn, &'static str> {
        match (self, timing) {
            (StepOn::Auto, Pacing::RealTime) => Ok(StepOn::ReceiveThread),
            (StepOn::Auto, Pacing::Lockstep) => Ok(StepOn::ControlThread),
            (StepOn::ReceiveThread, Pacing::Lockstep) => {
                Err("--step-on receive-thread is for --timing realtime only")
            }
            (chosen, _) => Ok(chosen),
        }
    }
}

impl RunArgs {
    /// The agent's parameters from the flags; `configured_law` and `configured_shaping`
    /// are the joint's in the configuration, used when `--law` / `--shaping` are not given.
    pub fn params(
        &self,
        configured_law: Option<Law>,
        configured_shaping: Option<Shaping>,
    ) -> AgentParams {
        AgentParams {
            joint: self.joint,
            law: self.law.or(configured_law).unwrap_or(Law::Jtf1),
            design: self.design,
            friction_model: self.friction_model,
            period_s: self.period,
            timing: self.timing,
            setpoint: match self.setpoint {
                Some(profile) => SetpointSource::Local(profile),
                None => SetpointSource::Supervisor,
            },
            sensor_timeout_periods: self.sensor_timeout_periods,
            lockstep_timeout_ms: self.lockstep_timeout_ms,
            setpoint_timeout_periods: self.setpoint_timeout_periods,
            ramp_s: self.ramp_s,
            protective_torque_off_s: self.protective_torque_off_s,
            tune_min_delay_margin_periods: self.tune_min_delay_margin_periods,
            retune_transfer_s: self.retune_transfer_s,
            shaping: self
                .shaping
                .or(configured_shaping)
                .unwrap_or(Shaping::Simple),
            link_acceleration_bandwidth_hz: self.link_acceleration_bandwidth_hz,
            tuning: None,
            late_sample_fallback: !self.no_late_sample_fallback,
            filter: self.filter,
            setpoint_gain: self.setpoint_gain,
            gain_schedule: None,
        }
    }

    /// Checks the flags the agent core does not see.
    pub fn validate_shell(&self) -> Result<(), protocol::ValueError> {
        protocol::validate::positive("--status-hz", self.status_hz)?;
        if self.state_every == 0 {
            return Err(protocol::ValueError::new(
                "--state-every",
                0.0,
                "must be at least 1",
            ));
        }
        if let Some(d) = self.duration {
            protocol::validate::positive("--duration", d)?;
        }
        Ok(())
    }
}

fn parse_setpoint_gain(name: &str) -> Result<joint_agent::SetpointGain, String> {
    joint_agent::SetpointGain::parse(name)
        .ok_or_else(|| format!("unknown set-point gain {name:?}: design or unit-static"))
}

fn parse_filter(name: &str) -> Result<joint_agent::Filter, String> {
    joint_agent::Filter::parse(name)
        .ok_or_else(|| format!("unknown filter {name:?}: torque or deflection"))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn step_on_auto_is_the_receive_thread_in_real_time_only() {
        use Pacing::{Lockstep, RealTime};
        assert_eq!(StepOn::Auto.resolve(RealTime), Ok(StepOn::ReceiveThread));
        assert_eq!(StepOn::Auto.resolve(Lockstep), Ok(StepOn::ControlThread));
        assert_eq!(
            StepOn::ControlThread.resolve(RealTime),
            Ok(StepOn::ControlThread)
        );
        assert_eq!(
            StepOn::ReceiveThread.resolve(RealTime),
            Ok(StepOn::ReceiveThread)
        );
        assert!(StepOn::ReceiveThread.resolve(Lockstep).is_err());
    }

    #[test]
    fn shaping_flags_parse_and_bad_ones_say_why() {
        assert_eq!(parse_shaping("simple"), Ok(Shaping::Simple));
        assert_eq!(
            parse_shaping("acceleration:0.07"),
            Ok(Shaping::Acceleration { jl_kg_m2: 0.07 })
        );
        assert_eq!(
            parse_shaping("interaction-loop:3"),
            Ok(Shaping::InteractionLoop { k_tau_l: 3.0 })
        );
        for (bad, says) in [
            ("interaction-loop", "needs its gain"),
            ("acceleration:-1", "jl_kg_m2"),
            ("acceleration:NaN", "jl_kg_m2"),
            ("interaction-loop:x", "\"x\""),
            ("simple:1", "no value"),
            ("feedforward", "unknown shaping"),
        ] {
            let err = parse_shaping(bad).unwrap_err();
            assert!(err.contains(says), "{bad}: {err}");
        }
    }
}
