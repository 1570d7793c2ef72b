//! Command-line pieces of the agent binary that are worth testing without a process:
//! turning `--actuator` plus per-parameter overrides into a validated model and tuning.

use std::path::PathBuf;

use clap::Args;
use protocol::{ActuatorConfig, SystemConfig};

use crate::design::Law;
use crate::model::{JointModel, Tuning};

/// The actuator and every parameter override (SI units, as in model.md).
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
    /// Control law: jtf1 (the paper's), jtf2, jtf3, jtf1-rate.
    #[arg(long, default_value = "jtf1", value_parser = parse_law)]
    pub law: Law,
}

pub fn parse_law(s: &str) -> Result<Law, String> {
    Law::parse(s).ok_or_else(|| {
        let names: Vec<&str> = Law::ALL.iter().map(|l| l.name()).collect();
        format!("unknown law {s:?} (known: {})", names.join(", "))
    })
}

/// The resolved inputs of a design.
#[derive(Debug, Clone)]
pub struct Resolved {
    pub actuator: ActuatorConfig,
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
    let q1 = pick("q1", args.q1, actuator.tuning.q1)?;
    let q2 = pick("q2", args.q2, actuator.tuning.q2)?;
    let w = pick("w", args.w, actuator.sensor_noise_variance_nm2)?;
    let v = pick("v", args.v, actuator.tuning.disturbance_variance_nm2_per_s)?;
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
    Ok(Resolved {
        actuator,
        model,
        tuning,
    })
}
