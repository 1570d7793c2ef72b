//! The design as JSON: what `joint-agent design` prints and what the agent's queryable
//! answers. Field names are part of the command-line interface.

use serde::{Deserialize, Serialize};

use crate::design::{ContinuousDesign, DiscreteDesign, ExogenousGains};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DiscreteReport {
    pub period_s: f64,
    #[serde(rename = "K")]
    pub k: [f64; 2],
    /// Gains on the exogenous inputs named in `exogenous`, same order.
    #[serde(rename = "Kw")]
    pub kw: Vec<f64>,
    pub exogenous: Vec<String>,
    /// Measurement-update Kalman gain of the current estimator.
    #[serde(rename = "L")]
    pub l: Vec<f64>,
    pub closed_loop_poles: Vec<[f64; 2]>,
    pub observer_poles: Vec<[f64; 2]>,
    pub closed_loop_spectral_radius: f64,
    pub observer_spectral_radius: f64,
    pub lq_relative_residual: f64,
    pub kalman_relative_residual: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DesignReport {
    pub law: String,
    pub jm_kg_m2: f64,
    pub jl_kg_m2: f64,
    pub k_nm_per_rad: f64,
    pub c_nms_per_rad: f64,
    pub q1: f64,
    pub q2: f64,
    pub w: f64,
    pub v: f64,
    pub natural_frequency_hz: f64,
    pub k1: f64,
    pub k2: f64,
    pub k3: f64,
    pub k4: f64,
    /// Setpoint-derivative feed-forward gain (zero unless the law uses it).
    pub k5: f64,
    /// Disturbance-rate feed-forward gain (zero unless the observer has a rate state).
    pub k3_rate: f64,
    #[serde(rename = "L")]
    pub l: Vec<f64>,
    pub closed_loop_poles: Vec<[f64; 2]>,
    pub observer_poles: Vec<[f64; 2]>,
    pub lq_relative_residual: f64,
    pub kalman_relative_residual: f64,
    pub discrete: DiscreteReport,
}

fn active_exogenous(
    kw: &ExogenousGains,
    spec: &crate::design::LawSpec,
) -> (Vec<f64>, Vec<&'static str>) {
    let mut gains = vec![kw.disturbance];
    let mut names = vec![ExogenousGains::NAMES[0]];
    if spec.disturbance_rate {
        gains.push(kw.disturbance_rate);
        names.push(ExogenousGains::NAMES[1]);
    }
    gains.push(kw.setpoint);
    names.push(ExogenousGains::NAMES[2]);
    if spec.setpoint_rate {
        gains.push(kw.setpoint_rate);
        names.push(ExogenousGains::NAMES[3]);
    }
    (gains, names)
}

impl DesignReport {
    pub fn new(law: &str, c: &ContinuousDesign, d: &DiscreteDesign) -> Self {
        let g = c.paper_gains();
        let (kw, exogenous) = active_exogenous(&d.kw, &d.spec);
        Self {
            law: law.to_owned(),
            jm_kg_m2: c.model.jm_kg_m2(),
            jl_kg_m2: c.model.jl_kg_m2(),
            k_nm_per_rad: c.model.k_nm_per_rad(),
            c_nms_per_rad: c.model.c_nms_per_rad(),
            q1: c.tuning.q1,
            q2: c.tuning.q2,
            w: c.tuning.w_nm2,
            v: c.tuning.v,
            natural_frequency_hz: c.model.natural_frequency_hz(),
            k1: g.k1,
            k2: g.k2,
            k3: g.k3,
            k4: g.k4,
            k5: g.k5,
            k3_rate: g.k3_rate,
            l: c.l.clone(),
            closed_loop_poles: c.closed_loop_poles.clone(),
            observer_poles: c.observer_poles.clone(),
            lq_relative_residual: c.lq_residual,
            kalman_relative_residual: c.kalman_residual,
            discrete: DiscreteReport {
                period_s: d.period_s,
                k: d.k,
                kw,
                exogenous: exogenous.into_iter().map(str::to_owned).collect(),
                l: d.m.clone(),
                closed_loop_poles: d.closed_loop_poles.clone(),
                observer_poles: d.observer_poles.clone(),
                closed_loop_spectral_radius: d.closed_loop_radius,
                observer_spectral_radius: d.observer_radius,
                lq_relative_residual: d.lq_residual,
                kalman_relative_residual: d.kalman_residual,
            },
        }
    }
}
