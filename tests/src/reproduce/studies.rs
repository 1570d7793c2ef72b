//! The studies of the reproduction report, each a function from the configuration to
//! serialisable figures (and the traces its plots need). Every figure comes from runs of
//! the real regulator against the real plant ([`crate::study`]) or from the real
//! design and closed-loop analysis (`joint_agent`); nothing here is typed in except the
//! paper's own quoted figures, which are labelled as the paper's.

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use joint_agent::analysis::{StateSource, closed_loop_radius, delay_margin_periods};
use joint_agent::{DesignKind, Filter, JointModel, Law, Tuning, design_discrete};
use protocol::SystemConfig;
use serde::Serialize;

use crate::study::{Metrics, RunError, RunResult, RunSpec, States, regulator, run};

/// The laws the figures compare: the paper's three and the improved one.
pub const LAWS: [Law; 4] = [Law::Jtf1, Law::Jtf2, Law::Jtf3, Law::LqgHi];

/// Runs `specs` on up to two threads (this machine has two cores); results in order.
/// Traces are dropped unless `keep_trace(i)` says otherwise, to bound memory.
pub fn run_many(
    specs: &[RunSpec],
    config: &SystemConfig,
    keep_trace: &(dyn Fn(usize) -> bool + Sync),
) -> Vec<Result<RunResult, RunError>> {
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<RunResult, RunError>>>> =
        Mutex::new((0..specs.len()).map(|_| None).collect());
    let workers = std::thread::available_parallelism()
        .map_or(1, usize::from)
        .clamp(1, 2);
    std::thread::scope(|s| {
        for _ in 0..workers {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(spec) = specs.get(i) else { break };
                    let mut r = run(spec, config);
                    if let Ok(res) = &mut r
                        && !keep_trace(i)
                    {
                        res.trace = Vec::new();
                    }
                    if let Ok(mut slots) = results.lock() {
                        slots[i] = Some(r);
                    }
                }
            });
        }
    });
    results
        .into_inner()
        .unwrap_or_else(|p| p.into_inner())
        .into_iter()
        .map(|r| r.unwrap_or_else(|| Err(RunError::Unsupported("run did not finish".into()))))
        .collect()
}

fn spec(scenario: &str, law: Law, states: States) -> RunSpec {
    let mut s = RunSpec::new(scenario, law);
    s.states = states;
    s
}

fn ok(results: Vec<Result<RunResult, RunError>>) -> anyhow::Result<Vec<RunResult>> {
    results
        .into_iter()
        .map(|r| r.map_err(anyhow::Error::from))
        .collect()
}

/// A law's figures with exact and with estimated states.
#[derive(Debug, Clone, Serialize)]
pub struct ExactEstimated {
    pub exact: Metrics,
    pub estimated: Metrics,
}

/// Fig. 7: the paper's simulation, each law with exact and with estimated states.
pub struct Fig7 {
    pub laws: Vec<(Law, ExactEstimated)>,
    /// Traces for the plots: (law, states, result).
    pub runs: Vec<(Law, States, RunResult)>,
}

pub fn fig7(config: &SystemConfig) -> anyhow::Result<Fig7> {
    let mut specs = Vec::new();
    for law in LAWS {
        for states in [States::Exact, States::Estimated] {
            specs.push(spec("fig7", law, states));
        }
    }
    let results = ok(run_many(&specs, config, &|_| true))?;
    let mut laws = Vec::new();
    let mut runs = Vec::new();
    for (i, law) in LAWS.into_iter().enumerate() {
        laws.push((
            law,
            ExactEstimated {
                exact: results[2 * i].metrics,
                estimated: results[2 * i + 1].metrics,
            },
        ));
    }
    for (s, r) in specs.iter().zip(results) {
        runs.push((s.law, s.states, r));
    }
    Ok(Fig7 { laws, runs })
}

/// Fig. 8: the experiment-like scenario (law 5 with the friction model, noise, a person
/// moving the handle), estimated states as on the rig.
pub struct Fig8 {
    pub laws: Vec<(Law, Metrics)>,
    pub runs: Vec<(Law, RunResult)>,
}

/// What the paper quotes for its Fig. 8 experiment (labelled as the paper's figures).
pub const FIG8_PAPER: Fig8Paper = Fig8Paper {
    error_band_nm: 0.5,
    tau_l_estimate_band_nm: 3.0,
    motor_torque_band_nm: 40.0,
};

#[derive(Debug, Clone, Copy, Serialize)]
pub struct Fig8Paper {
    pub error_band_nm: f64,
    pub tau_l_estimate_band_nm: f64,
    pub motor_torque_band_nm: f64,
}

pub fn fig8(config: &SystemConfig) -> anyhow::Result<Fig8> {
    let specs: Vec<RunSpec> = LAWS
        .iter()
        .map(|&l| spec("fig8", l, States::Estimated))
        .collect();
    let results = ok(run_many(&specs, config, &|_| true))?;
    Ok(Fig8 {
        laws: LAWS
            .iter()
            .zip(&results)
            .map(|(&l, r)| (l, r.metrics))
            .collect(),
        runs: LAWS.iter().copied().zip(results).collect(),
    })
}

/// One point of a sweep.
#[derive(Debug, Clone, Serialize)]
pub struct SweepPoint {
    pub value: f64,
    pub max_abs_error_nm: f64,
    pub rms_error_nm: f64,
    pub peak_motor_torque_nm: f64,
    pub rms_motor_torque_nm: f64,
    pub diverged: bool,
    /// Extra figures of the sweep (named in the report).
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

impl SweepPoint {
    fn new(value: f64, m: &Metrics) -> Self {
        Self {
            value,
            max_abs_error_nm: m.max_abs_error_nm,
            rms_error_nm: m.rms_error_nm,
            peak_motor_torque_nm: m.peak_motor_torque_nm,
            rms_motor_torque_nm: m.rms_motor_torque_nm,
            diverged: m.diverged,
            extra: serde_json::Map::new(),
        }
    }

    fn with(mut self, key: &str, v: f64) -> Self {
        self.extra.insert(key.to_owned(), serde_json::json!(v));
        self
    }
}

/// Smallest damping ratio of discrete poles `z` (as continuous poles `ln z / T`).
pub fn min_damping_ratio(poles_z: &[[f64; 2]], period_s: f64) -> f64 {
    poles_z
        .iter()
        .map(|&[re, im]| {
            let (mag, arg) = (re.hypot(im), im.atan2(re));
            let (sr, si) = (mag.ln() / period_s, arg / period_s);
            -sr / sr.hypot(si)
        })
        .fold(f64::INFINITY, f64::min)
}

/// The tuning sweeps of the paper's claims.
#[derive(Debug, Clone, Serialize)]
pub struct Tuning3 {
    /// q1 with q2 = 0.1, on Fig. 7 (exact and estimated states).
    pub q1_exact: Vec<SweepPoint>,
    pub q1_estimated: Vec<SweepPoint>,
    /// q2/q1 with q1 = 500, on Fig. 7 (estimated), with the closed loop's damping.
    pub q2_over_q1: Vec<SweepPoint>,
    /// V/W, on Fig. 8, with the observer's time constant and estimate noise.
    pub v_over_w: Vec<SweepPoint>,
}

pub const Q1_SWEEP: [f64; 8] = [
    100.0, 200.0, 500.0, 1000.0, 2000.0, 5000.0, 10000.0, 20000.0,
];
pub const Q2_OVER_Q1_SWEEP: [f64; 6] = [1e-5, 1e-4, 2e-4, 1e-3, 3e-3, 1e-2];
pub const V_SWEEP: [f64; 6] = [1e2, 1e3, 1e4, 3e4, 1e5, 1e6];

pub fn tuning(config: &SystemConfig) -> anyhow::Result<Tuning3> {
    let ag1 = config.actuator("ag1")?;
    let base = Tuning::from_actuator(ag1)?;
    let model = JointModel::from_actuator(ag1)?;
    let mut specs = Vec::new();
    for &q1 in &Q1_SWEEP {
        for states in [States::Exact, States::Estimated] {
            let mut s = spec("fig7", Law::Jtf1, states);
            s.q1 = Some(q1);
            specs.push(s);
        }
    }
    let n_q1 = specs.len();
    for &r in &Q2_OVER_Q1_SWEEP {
        let mut s = spec("fig7", Law::Jtf1, States::Estimated);
        s.q2 = Some(r * base.q1);
        specs.push(s);
    }
    let n_q2 = specs.len();
    for &v in &V_SWEEP {
        let mut s = spec("fig8", Law::Jtf1, States::Estimated);
        s.v = Some(v);
        specs.push(s);
    }
    // The V/W sweep needs its traces for the estimate-noise figure.
    let results = ok(run_many(&specs, config, &|i| i >= n_q2))?;
    let mut q1_exact = Vec::new();
    let mut q1_estimated = Vec::new();
    for (i, &q1) in Q1_SWEEP.iter().enumerate() {
        q1_exact.push(SweepPoint::new(q1, &results[2 * i].metrics));
        q1_estimated.push(SweepPoint::new(q1, &results[2 * i + 1].metrics));
    }
    let period = 1e-3;
    let mut q2_over_q1 = Vec::new();
    for (r, res) in Q2_OVER_Q1_SWEEP.iter().zip(&results[n_q1..n_q2]) {
        let t = Tuning::new(base.q1, r * base.q1, base.w_nm2, base.v)?;
        let d = design_discrete(&model, &t, &Law::Jtf1.spec(), period)?;
        let mut s = specs[n_q1].clone();
        s.q2 = Some(r * base.q1);
        let reg = regulator(&s, ag1, false)?;
        let margin = robust_delay_margin(&reg, &model, StateSource::Estimated, 10)?;
        q2_over_q1.push(
            SweepPoint::new(*r, &res.metrics)
                .with(
                    "closed_loop_min_damping_ratio",
                    min_damping_ratio(&d.closed_loop_poles, period),
                )
                .with("closed_loop_radius", d.closed_loop_radius)
                .with("delay_margin_periods", margin.map_or(-1.0, |m| m as f64)),
        );
    }
    let mut v_over_w = Vec::new();
    for (v, res) in V_SWEEP.iter().zip(&results[n_q2..]) {
        let t = Tuning::new(base.q1, base.q2, base.w_nm2, *v)?;
        let d = design_discrete(&model, &t, &Law::Jtf1.spec(), period)?;
        let tau_ms = -period / d.observer_radius.ln() * 1e3;
        let from = res.trace.iter().filter(|r| r.time_s >= 2.0);
        let (mut s2, mut n) = (0.0, 0usize);
        for r in from {
            let e = r.tau_s_hat_nm - r.tau_s_nm;
            s2 += e * e;
            n += 1;
        }
        let noise = if n > 0 {
            (s2 / n as f64).sqrt()
        } else {
            f64::NAN
        };
        v_over_w.push(
            SweepPoint::new(v / base.w_nm2, &res.metrics)
                .with("observer_time_constant_ms", tau_ms)
                .with("rms_tau_s_estimate_error_nm", noise)
                .with(
                    "rms_tau_l_estimate_error_nm",
                    res.metrics.rms_tau_l_estimate_error_nm,
                ),
        );
    }
    Ok(Tuning3 {
        q1_exact,
        q1_estimated,
        q2_over_q1,
        v_over_w,
    })
}

/// The free and clamped link of the closed-loop analysis (now in
/// [`joint_agent::analysis::environments`], which the agent's live tuning uses too).
pub fn environments(nominal: &JointModel) -> anyhow::Result<[(&'static str, JointModel); 2]> {
    Ok(joint_agent::analysis::environments(nominal)?)
}

/// The delay margin over both environments (the smaller), or `None` if either loop is
/// unstable without delay ([`joint_agent::analysis::robust_delay_margin`]).
pub fn robust_delay_margin(
    reg: &joint_agent::Regulator,
    nominal: &JointModel,
    source: StateSource,
    max_periods: usize,
) -> anyhow::Result<Option<usize>> {
    Ok(joint_agent::analysis::robust_delay_margin(
        reg,
        nominal,
        source,
        max_periods,
    )?)
}

/// One design's delay margin and its tracking against injected delay.
#[derive(Debug, Clone, Serialize)]
pub struct DelayMargin {
    pub law: &'static str,
    /// Largest stable delay, estimated states (the loop as it runs), in periods at 1 kHz,
    /// the smaller of the free- and clamped-link loops.
    pub periods: Option<usize>,
    pub ms: Option<f64>,
    pub free_link_periods: Option<usize>,
    pub clamped_link_periods: Option<usize>,
    /// The same with exact states (both environments).
    pub exact_periods: Option<usize>,
    /// Spectral radius of the sampled loop at 0..=4 periods of delay, free / clamped link.
    pub radius_by_delay_free: Vec<f64>,
    pub radius_by_delay_clamped: Vec<f64>,
    /// Fig. 7 (estimated) and Fig. 8 max |e| at 0..=3 periods of injected delay.
    pub fig7_max_error_by_delay_nm: Vec<f64>,
    pub fig8_max_error_by_delay_nm: Vec<f64>,
}

pub const DELAYS: [usize; 4] = [0, 1, 2, 3];

pub fn delay_margins(config: &SystemConfig) -> anyhow::Result<Vec<DelayMargin>> {
    let ag1 = config.actuator("ag1")?;
    let model = JointModel::from_actuator(ag1)?;
    let laws = [Law::Jtf1, Law::Jtf2, Law::Jtf3, Law::Jtf1Rate, Law::LqgHi];
    let mut specs = Vec::new();
    for law in laws {
        for sc in ["fig7", "fig8"] {
            for d in DELAYS {
                let mut s = spec(sc, law, States::Estimated);
                s.delay_periods = d;
                specs.push(s);
            }
        }
    }
    let results = ok(run_many(&specs, config, &|_| false))?;
    let mut out = Vec::new();
    for (li, law) in laws.into_iter().enumerate() {
        let s = spec("fig7", law, States::Estimated);
        let reg = regulator(&s, ag1, false)?;
        let [(_, free), (_, clamped)] = environments(&model)?;
        let periods = robust_delay_margin(&reg, &model, StateSource::Estimated, 20)?;
        let exact_periods = robust_delay_margin(&reg, &model, StateSource::Exact, 20)?;
        let radii = |plant: &JointModel| -> Vec<f64> {
            (0..=4)
                .map(|d| closed_loop_radius(&reg, plant, d, StateSource::Estimated))
                .collect()
        };
        let base = li * 2 * DELAYS.len();
        let err = |off: usize| -> Vec<f64> {
            (0..DELAYS.len())
                .map(|k| {
                    let m = &results[base + off + k].metrics;
                    if m.diverged {
                        f64::INFINITY
                    } else {
                        m.max_abs_error_nm
                    }
                })
                .collect()
        };
        out.push(DelayMargin {
            law: law.name(),
            periods,
            ms: periods.map(|p| p as f64 * s.period_s * 1e3),
            free_link_periods: delay_margin_periods(&reg, &free, StateSource::Estimated, 20),
            clamped_link_periods: delay_margin_periods(&reg, &clamped, StateSource::Estimated, 20),
            exact_periods,
            radius_by_delay_free: radii(&free),
            radius_by_delay_clamped: radii(&clamped),
            fig7_max_error_by_delay_nm: err(0),
            fig8_max_error_by_delay_nm: err(DELAYS.len()),
        });
    }
    Ok(out)
}

/// Error and stability against plant mismatch, on Fig. 8.
#[derive(Debug, Clone, Serialize)]
pub struct Robustness {
    pub law: &'static str,
    pub jl_scale: Vec<SweepPoint>,
    pub k_scale: Vec<SweepPoint>,
}

pub const JL_SCALES: [f64; 6] = [0.5, 0.7, 1.0, 1.5, 2.0, 3.0];
pub const K_SCALES: [f64; 5] = [0.7, 0.85, 1.0, 1.15, 1.3];

pub fn robustness(config: &SystemConfig) -> anyhow::Result<Vec<Robustness>> {
    let ag1 = config.actuator("ag1")?;
    let laws = [Law::Jtf1, Law::LqgHi];
    let mut specs = Vec::new();
    for law in laws {
        for &j in &JL_SCALES {
            let mut s = spec("fig8", law, States::Estimated);
            s.jl_scale = j;
            specs.push(s);
        }
        for &k in &K_SCALES {
            let mut s = spec("fig8", law, States::Estimated);
            s.k_scale = k;
            specs.push(s);
        }
    }
    let results = ok(run_many(&specs, config, &|_| false))?;
    let per = JL_SCALES.len() + K_SCALES.len();
    let mut out = Vec::new();
    for (li, law) in laws.into_iter().enumerate() {
        let reg = regulator(&spec("fig8", law, States::Estimated), ag1, false)?;
        let nominal = JointModel::from_actuator(ag1)?;
        let radius = |jl: f64, k: f64| -> anyhow::Result<f64> {
            let plant = JointModel::new(
                nominal.jm_kg_m2(),
                nominal.jl_kg_m2() * jl,
                nominal.k_nm_per_rad() * k,
                nominal.c_nms_per_rad(),
            )?;
            Ok(closed_loop_radius(&reg, &plant, 0, StateSource::Estimated))
        };
        let mut jl_scale = Vec::new();
        for (i, &j) in JL_SCALES.iter().enumerate() {
            let m = &results[li * per + i].metrics;
            jl_scale.push(SweepPoint::new(j, m).with("closed_loop_radius", radius(j, 1.0)?));
        }
        let mut k_scale = Vec::new();
        for (i, &k) in K_SCALES.iter().enumerate() {
            let m = &results[li * per + JL_SCALES.len() + i].metrics;
            k_scale.push(SweepPoint::new(k, m).with("closed_loop_radius", radius(1.0, k)?));
        }
        out.push(Robustness {
            law: law.name(),
            jl_scale,
            k_scale,
        });
    }
    Ok(out)
}

/// A candidate of the improved-design search.
#[derive(Debug, Clone, Serialize)]
pub struct Candidate {
    pub q1: f64,
    pub q2: f64,
    pub v: f64,
    pub fig7_max_error_nm: f64,
    pub fig8_max_error_nm: f64,
    pub fig7_peak_motor_torque_nm: f64,
    pub fig8_peak_motor_torque_nm: f64,
    /// JTF1's max error over this one's (the goal is 2 on both).
    pub fig7_factor: f64,
    pub fig8_factor: f64,
    pub fig7_peak_ratio: f64,
    pub fig8_peak_ratio: f64,
    pub delay_margin_periods: Option<usize>,
    /// Within 10% more peak motor torque on both, and a delay margin of at least
    /// [`SEARCH_MARGIN_PERIODS`] in both environments.
    pub feasible: bool,
}

/// The beyond-the-paper study.
#[derive(Debug, Clone, Serialize)]
pub struct Beyond {
    /// Fig. 7, exact states: the paper's claim `|e| <= 0.3 Nm` for JTF1.
    pub paper_claim_nm: f64,
    /// The paper's continuous gains applied at 1 kHz (what the paper ran), Fig. 7.
    pub paper_gains_fig7_exact_nm: f64,
    pub paper_gains_fig7_estimated_nm: f64,
    /// The discrete design for 1 kHz with the paper's weights.
    pub discrete_fig7_exact_nm: f64,
    /// Smallest q1 (q2 = 0.1, discrete design) for which Fig. 7 with exact states stays
    /// within the claim, by bisection; and the same with estimated states if any q1 up
    /// to 1e5 reaches it.
    pub q1_for_claim_exact: Option<f64>,
    pub q1_for_claim_estimated: Option<f64>,
    pub jtf1_rate_fig7_exact_nm: f64,
    /// JTF1 (the paper's weights) figures the improvement is measured against.
    pub jtf1_fig7_estimated_nm: f64,
    pub jtf1_fig7_exact_nm: f64,
    pub jtf1_fig8_nm: f64,
    /// The configured `lqg-hi` design.
    pub improved: Candidate,
    pub improved_fig7_exact_nm: f64,
    /// Fig. 8 with exact states: what the law would do with a perfect estimate.
    pub jtf1_fig8_exact_nm: f64,
    pub improved_fig8_exact_nm: f64,
    /// Fig. 8 with exact states, JTF1's structure at q1 = [`HIGH_Q1`], q2 = 0.1.
    pub high_q1_fig8_exact_nm: f64,
    /// How much better a link encoder sees the link-side disturbance than the torque
    /// sensor does: `sigma_sensor / (k * encoder_step / sqrt(12))` (both turned into the
    /// disturbance's units through their double-integrator gains `k/Jl` and `1/Jl`).
    pub link_encoder_snr_gain: f64,
    /// The search over the LQG weights, best first (feasible ones by the geometric mean
    /// of their two factors).
    pub search: Vec<Candidate>,
    /// The design goals (2x better than JTF1 on Fig. 7 and Fig. 8, peak torque within
    /// 10 %), measured.
    pub goal_fig7_factor_2: bool,
    pub goal_fig8_factor_2: bool,
    pub goal_peak_within_10pct: bool,
    pub goal_stable_with_one_period_delay: bool,
}

/// The delay margin the search demands: one period more than the goal's one period of
/// delay, because a design with a margin of exactly one rings with a spectral radius
/// near 1 when a stiff environment holds the link and a 1 ms delay is present (see the
/// delay-margin table), which is no design to hand a patient.
pub const SEARCH_MARGIN_PERIODS: usize = 2;

/// The stiffest weight of the search, used to show what perfect states would allow.
pub const HIGH_Q1: f64 = 20000.0;

pub const SEARCH_Q1: [f64; 5] = [1000.0, 2000.0, 5000.0, 10000.0, 20000.0];
pub const SEARCH_Q2: [f64; 4] = [0.1, 0.3, 1.0, 2.0];
pub const SEARCH_V: [f64; 3] = [5e3, 1e4, 2e4];

fn max_error(r: &RunResult) -> f64 {
    if r.metrics.diverged {
        f64::INFINITY
    } else {
        r.metrics.max_abs_error_nm
    }
}

pub fn beyond(config: &SystemConfig) -> anyhow::Result<Beyond> {
    let ag1 = config.actuator("ag1")?;
    let model = JointModel::from_actuator(ag1)?;
    let claim = 0.3;
    let one = |s: RunSpec| -> anyhow::Result<RunResult> { Ok(run(&s, config)?) };
    let mut paper = spec("fig7", Law::Jtf1, States::Exact);
    paper.design = DesignKind::Continuous;
    let paper_exact = max_error(&one(paper.clone())?);
    paper.states = States::Estimated;
    let paper_est = max_error(&one(paper)?);

    let fig7_q1 = |q1: f64, states: States| -> anyhow::Result<f64> {
        let mut s = spec("fig7", Law::Jtf1, states);
        s.q1 = Some(q1);
        Ok(max_error(&one(s)?))
    };
    let bisect = |states: States| -> anyhow::Result<Option<f64>> {
        let (mut lo, mut hi) = (500f64, 1e5f64);
        if fig7_q1(hi, states)? > claim {
            return Ok(None);
        }
        if fig7_q1(lo, states)? <= claim {
            return Ok(Some(lo));
        }
        for _ in 0..14 {
            let mid = (lo * hi).sqrt();
            if fig7_q1(mid, states)? <= claim {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        Ok(Some(hi))
    };
    let (q1_for_claim_exact, q1_for_claim_estimated) = std::thread::scope(|sc| {
        let exact = sc.spawn(|| bisect(States::Exact));
        let estimated = bisect(States::Estimated);
        let exact = exact
            .join()
            .unwrap_or_else(|_| Err(anyhow::anyhow!("the bisection thread panicked")));
        (exact, estimated)
    });
    let (q1_for_claim_exact, q1_for_claim_estimated) =
        (q1_for_claim_exact?, q1_for_claim_estimated?);

    let base_specs = vec![
        spec("fig7", Law::Jtf1, States::Estimated),
        spec("fig8", Law::Jtf1, States::Estimated),
        spec("fig7", Law::Jtf1, States::Exact),
        spec("fig7", Law::Jtf1Rate, States::Exact),
        spec("fig7", Law::LqgHi, States::Estimated),
        spec("fig8", Law::LqgHi, States::Estimated),
        spec("fig7", Law::LqgHi, States::Exact),
        spec("fig8", Law::Jtf1, States::Exact),
        spec("fig8", Law::LqgHi, States::Exact),
        {
            let mut s = spec("fig8", Law::Jtf1, States::Exact);
            s.q1 = Some(HIGH_Q1);
            s
        },
    ];
    let base = ok(run_many(&base_specs, config, &|_| false))?;
    let (j7, j8) = (&base[0], &base[1]);
    let candidate = |q1: f64, q2: f64, v: f64, r7: &RunResult, r8: &RunResult, law: Law| {
        let mut s = spec("fig7", law, States::Estimated);
        if law == Law::Jtf1 {
            s.q1 = Some(q1);
            s.q2 = Some(q2);
            s.v = Some(v);
        }
        let margin = regulator(&s, ag1, false).ok().and_then(|reg| {
            robust_delay_margin(&reg, &model, StateSource::Estimated, 20)
                .ok()
                .flatten()
        });
        let c = Candidate {
            q1,
            q2,
            v,
            fig7_max_error_nm: max_error(r7),
            fig8_max_error_nm: max_error(r8),
            fig7_peak_motor_torque_nm: r7.metrics.peak_motor_torque_nm,
            fig8_peak_motor_torque_nm: r8.metrics.peak_motor_torque_nm,
            fig7_factor: max_error(j7) / max_error(r7),
            fig8_factor: max_error(j8) / max_error(r8),
            fig7_peak_ratio: r7.metrics.peak_motor_torque_nm / j7.metrics.peak_motor_torque_nm,
            fig8_peak_ratio: r8.metrics.peak_motor_torque_nm / j8.metrics.peak_motor_torque_nm,
            delay_margin_periods: margin,
            feasible: false,
        };
        Candidate {
            feasible: c.fig7_peak_ratio <= 1.1
                && c.fig8_peak_ratio <= 1.1
                && margin.is_some_and(|m| m >= SEARCH_MARGIN_PERIODS),
            ..c
        }
    };
    let hi = Tuning::for_law(ag1, Law::LqgHi)?;
    let improved = candidate(hi.q1, hi.q2, hi.v, &base[4], &base[5], Law::LqgHi);

    let mut grid = Vec::new();
    let mut specs = Vec::new();
    for &q1 in &SEARCH_Q1 {
        for &q2 in &SEARCH_Q2 {
            for &v in &SEARCH_V {
                grid.push((q1, q2, v));
                for sc in ["fig7", "fig8"] {
                    let mut s = spec(sc, Law::Jtf1, States::Estimated);
                    s.q1 = Some(q1);
                    s.q2 = Some(q2);
                    s.v = Some(v);
                    specs.push(s);
                }
            }
        }
    }
    let results = run_many(&specs, config, &|_| false);
    let mut search = Vec::new();
    for (i, &(q1, q2, v)) in grid.iter().enumerate() {
        // A design the agent would reject (unstable) is left out of the search.
        if let (Ok(r7), Ok(r8)) = (&results[2 * i], &results[2 * i + 1]) {
            search.push(candidate(q1, q2, v, r7, r8, Law::Jtf1));
        }
    }
    // Feasible first, then by the geometric mean of the two factors: the goal is a gain
    // on both, and the worse factor alone cannot tell 1.39 x 1.19 from 1.80 x 1.18.
    search.sort_by(|a, b| {
        let key = |c: &Candidate| (!c.feasible, -(c.fig7_factor * c.fig8_factor).sqrt());
        let (ka, kb) = (key(a), key(b));
        ka.0.cmp(&kb.0).then(ka.1.total_cmp(&kb.1))
    });
    Ok(Beyond {
        paper_claim_nm: claim,
        paper_gains_fig7_exact_nm: paper_exact,
        paper_gains_fig7_estimated_nm: paper_est,
        discrete_fig7_exact_nm: max_error(&base[2]),
        q1_for_claim_exact,
        q1_for_claim_estimated,
        jtf1_rate_fig7_exact_nm: max_error(&base[3]),
        jtf1_fig7_estimated_nm: max_error(j7),
        jtf1_fig7_exact_nm: max_error(&base[2]),
        jtf1_fig8_nm: max_error(j8),
        goal_fig7_factor_2: improved.fig7_factor >= 2.0,
        goal_fig8_factor_2: improved.fig8_factor >= 2.0,
        goal_peak_within_10pct: improved.fig7_peak_ratio <= 1.1 && improved.fig8_peak_ratio <= 1.1,
        goal_stable_with_one_period_delay: improved.delay_margin_periods.is_some_and(|m| m >= 1),
        improved_fig7_exact_nm: max_error(&base[6]),
        jtf1_fig8_exact_nm: max_error(&base[7]),
        improved_fig8_exact_nm: max_error(&base[8]),
        high_q1_fig8_exact_nm: max_error(&base[9]),
        link_encoder_snr_gain: ag1.sensor_noise_variance_nm2.sqrt()
            / (ag1.k_nm_per_rad * std::f64::consts::TAU
                / (f64::from(ag1.encoder_pulses_per_rev) * ag1.gear_ratio)
                / 12f64.sqrt()),
        improved,
        search,
    })
}

/// The paper's three ways to set `tau_s^D` (section III), on Fig. 8: what each buys in
/// the interaction torque the user feels, `tau_l - tau_l^D`.
#[derive(Debug, Clone, Serialize)]
pub struct ThreeWays {
    pub shaping: String,
    pub metrics: Metrics,
}

/// Gains of the interaction loop shown.
pub const K_TAU_L: [f64; 2] = [1.0, 3.0];

pub fn three_ways(config: &SystemConfig) -> anyhow::Result<Vec<ThreeWays>> {
    use joint_agent::shaping::Shaping;
    let ag1 = config.actuator("ag1")?;
    // The paper's full `Jl`, and a tenth of it (partial inertia compensation).
    let mut shapings = vec![
        Shaping::Simple,
        Shaping::Acceleration {
            jl_kg_m2: ag1.jl_kg_m2,
        },
        Shaping::Acceleration {
            jl_kg_m2: 0.1 * ag1.jl_kg_m2,
        },
    ];
    shapings.extend(
        K_TAU_L
            .iter()
            .map(|&k| Shaping::InteractionLoop { k_tau_l: k }),
    );
    let specs: Vec<RunSpec> = shapings
        .iter()
        .map(|&sh| {
            let mut s = spec("fig8", Law::Jtf1, States::Estimated);
            s.shaping = sh;
            s
        })
        .collect();
    let results = ok(run_many(&specs, config, &|_| false))?;
    Ok(shapings
        .iter()
        .zip(results)
        .map(|(sh, r)| ThreeWays {
            shaping: match sh {
                Shaping::InteractionLoop { k_tau_l } => format!("interaction-loop k = {k_tau_l}"),
                Shaping::Acceleration { jl_kg_m2 } => {
                    format!("acceleration Jl = {jl_kg_m2:.3} kg m^2")
                }
                other => other.name().to_owned(),
            },
            metrics: r.metrics,
        })
        .collect())
}

/// The link encoder's resolutions the deflection study sweeps (ASSUMED sensor).
pub const LINK_ENCODER_COUNTS: [u32; 5] = [4_000_000, 500_000, 131_072, 65_536, 16_384];

/// The plant's stiffness against the configuration's, swept by the deflection study.
pub const STIFFNESS_SCALES: [f64; 5] = [0.95, 0.98, 1.0, 1.02, 1.05];

/// One case of the deflection study on one figure.
#[derive(Debug, Clone, Serialize)]
pub struct FilterCase {
    pub name: &'static str,
    pub law: &'static str,
    pub filter: &'static str,
    pub delay_periods: usize,
    /// The link angle derived from the motor encoder and the sensor (no link encoder).
    pub derived_link_angle: bool,
    pub fig7: Metrics,
    pub fig8: Metrics,
}

/// One link-encoder resolution: the deflection's weight in the fused reading and Fig. 8,
/// or why the agent refuses it.
#[derive(Debug, Clone, Serialize)]
pub struct LinkEncoderPoint {
    pub counts_per_rev: u32,
    pub deflection_weight: Option<f64>,
    pub fig8: Option<Metrics>,
    pub refused: Option<String>,
}

/// One set of readings and the steady-state spread of the estimate it gives (AG1 on the
/// rig's link and the rig's per-sample noise): with the agent's filter (its tuning's `V`
/// read as its design reads `W`, `V T` per sample) and with that `V` per sample (a
/// faster filter).
#[derive(Debug, Clone, Serialize)]
pub struct SensorValuePoint {
    pub sensors: String,
    pub motor_counts_per_rev: Option<f64>,
    pub link_counts_per_rev: Option<f64>,
    /// The motor side's disturbance intensity assumed, Nm^2/s.
    pub motor_disturbance_nm2_per_s: f64,
    pub agent_filter: joint_agent::sensor_value::EstimateSpread,
    pub per_sample_v: joint_agent::sensor_value::EstimateSpread,
    /// The torque sensor alone under the same disturbances, each way (the baseline of
    /// this row's ratio).
    pub alone_agent_filter: joint_agent::sensor_value::EstimateSpread,
    pub alone_per_sample_v: joint_agent::sensor_value::EstimateSpread,
}

/// The motor side's disturbance intensities the sensor-value table is shown for: what
/// the friction model leaves is not measured, so a span (ASSUMED).
pub const MOTOR_DISTURBANCE_NM2_PER_S: [f64; 3] = [0.01, 1.0, 100.0];

/// The sensor-value table: the torque sensor alone; with the rig's motor encoder (the
/// motor side's dynamics under the commanded torque) over the motor side's disturbance
/// and over finer encoders; with an ASSUMED link encoder; with both (the deflection).
pub fn sensor_value(ag1: &protocol::ActuatorConfig) -> anyhow::Result<Vec<SensorValuePoint>> {
    use joint_agent::sensor_value::{NoiseModel, Sensors, estimate_spread};
    let model = JointModel::from_actuator(ag1)?;
    let rig_counts = f64::from(ag1.encoder_pulses_per_rev) * ag1.gear_ratio;
    let link_counts = f64::from(ag1.link_encoder_counts());
    let mut cases: Vec<(String, Option<f64>, Option<f64>, f64)> = vec![(
        String::from("torque sensor alone (the paper's)"),
        None,
        None,
        1.0,
    )];
    for vd in MOTOR_DISTURBANCE_NM2_PER_S {
        cases.push((
            String::from("+ motor encoder (the rig's)"),
            Some(rig_counts),
            None,
            vd,
        ));
    }
    for finer in [10.0, 100.0, 1000.0] {
        cases.push((
            format!("+ motor encoder {finer}x finer (ASSUMED)"),
            Some(rig_counts * finer),
            None,
            1.0,
        ));
    }
    cases.push((
        String::from("+ both encoders (the deflection; link encoder ASSUMED)"),
        Some(rig_counts),
        Some(link_counts),
        1.0,
    ));
    cases
        .into_iter()
        .map(|(sensors, motor, link, vd)| {
            let period_s = 1e-3;
            let readings = Sensors {
                motor_counts_per_rev: motor,
                link_counts_per_rev: link,
            };
            let with_v = |v: f64, readings: &Sensors| {
                let noise = NoiseModel {
                    sensor_variance_nm2: ag1.sensor_noise_variance_nm2,
                    link_disturbance_nm2_per_s: v,
                    motor_disturbance_nm2_per_s: vd,
                    period_s,
                };
                estimate_spread(&model, &noise, readings)
            };
            let v = ag1.tuning.disturbance_variance_nm2_per_s;
            Ok(SensorValuePoint {
                sensors,
                motor_counts_per_rev: motor,
                link_counts_per_rev: link,
                motor_disturbance_nm2_per_s: vd,
                agent_filter: with_v(v * period_s, &readings)?,
                per_sample_v: with_v(v, &readings)?,
                alone_agent_filter: with_v(v * period_s, &Sensors::TORQUE_ONLY)?,
                alone_per_sample_v: with_v(v, &Sensors::TORQUE_ONLY)?,
            })
        })
        .collect()
}

/// The stiffness identified from the sensor and the encoders on a plant `k_scale` off the
/// configuration, and Fig. 7 with the configured and with the identified stiffness.
#[derive(Debug, Clone, Serialize)]
pub struct StiffnessIdentification {
    pub k_scale: f64,
    pub k_true_nm_per_rad: f64,
    pub k_identified_nm_per_rad: f64,
    pub error_pct: f64,
    pub fig7_configured_k: Metrics,
    pub fig7_identified_k: Metrics,
}

/// The deflection filter (docs/control.md, "The deflection filter"): `lqg-hi` reading
/// the encoders' deflection beside the sensor, against the paper's JTF1 on the sensor.
#[derive(Debug, Clone, Serialize)]
pub struct DeflectionStudy {
    pub cases: Vec<FilterCase>,
    /// `lqg-hi` on the deflection filter against JTF1 on the sensor, `max |e|`.
    pub fig7_factor: f64,
    pub fig8_factor: f64,
    pub fig7_peak_ratio: f64,
    pub fig8_peak_ratio: f64,
    /// Its delay margins, free and clamped link, periods.
    pub delay_margins_periods: Option<[usize; 2]>,
    /// Fig. 7 with the plant's stiffness scaled (value: the scale).
    pub stiffness: Vec<SweepPoint>,
    pub identification: StiffnessIdentification,
    pub link_encoder: Vec<LinkEncoderPoint>,
    /// What each reading adds to the estimate (`joint_agent::sensor_value`).
    pub sensor_value: Vec<SensorValuePoint>,
    /// Fig. 7 error traces of JTF1 on the sensor and `lqg-hi` on the deflection filter.
    #[serde(skip)]
    pub traces: Vec<(&'static str, RunResult)>,
}

/// Records `tau_s` and the encoders' deflection for 5 s on Fig. 8's plant (a person on
/// the handle) with its stiffness `k_scale` off the configuration, the motor driven by a
/// 20 Nm sine at 0.2 Hz, and fits the stiffness as the rig would. Returns the identified
/// and the plant's stiffness.
pub fn identify_stiffness(config: &SystemConfig, k_scale: f64) -> anyhow::Result<(f64, f64)> {
    let options = sim_plant::ScenarioOptions {
        k_scale,
        ..sim_plant::ScenarioOptions::default()
    };
    let mut scenario = sim_plant::Scenario::build("fig8", config, &options)?;
    let (mut tau_s, mut deflection) = (Vec::new(), Vec::new());
    for i in 0..5000 {
        let t_s = i as f64 * 1e-3;
        let tau_m_nm = 20.0 * (0.4 * std::f64::consts::PI * t_s).sin();
        let step = scenario.plant.step(&[tau_m_nm], 1e-3)?;
        let s = step
            .sensors
            .first()
            .ok_or_else(|| anyhow::anyhow!("fig8 has no sensor"))?;
        tau_s.push(s.tau_s_nm);
        deflection.push(s.theta_l_rad - s.theta_m_rad);
    }
    let k = crate::ident::stiffness_from_deflection(&tau_s, &deflection)?;
    let truth = k_scale * config.actuator("ag1")?.k_nm_per_rad;
    Ok((k, truth))
}

pub fn deflection(config: &SystemConfig) -> anyhow::Result<DeflectionStudy> {
    let ag1 = config.actuator("ag1")?;
    let case = |law: Law, filter: Filter, delay: usize, derived: bool| {
        ["fig7", "fig8"].map(|scenario| {
            let mut s = RunSpec::new(scenario, law);
            s.filter = filter;
            s.delay_periods = delay;
            s.derived_link_angle = derived;
            s
        })
    };
    let kinds: [(&'static str, Law, Filter, usize, bool); 5] = [
        ("the paper's", Law::Jtf1, Filter::Torque, 0, false),
        ("lqg-hi on the sensor", Law::LqgHi, Filter::Torque, 0, false),
        (
            "lqg-hi on the deflection filter",
            Law::LqgHi,
            Filter::Deflection,
            0,
            false,
        ),
        (
            "the same, one period of delay",
            Law::LqgHi,
            Filter::Deflection,
            1,
            false,
        ),
        (
            "the same, the link angle derived as theta_m + tau_s/k (no link encoder)",
            Law::LqgHi,
            Filter::Deflection,
            0,
            true,
        ),
    ];
    let mut specs: Vec<RunSpec> = kinds
        .iter()
        .flat_map(|&(_, law, filter, delay, derived)| case(law, filter, delay, derived))
        .collect();
    let stiffness_from = specs.len();
    for k_scale in STIFFNESS_SCALES {
        let mut s = RunSpec::new("fig7", Law::LqgHi);
        s.filter = Filter::Deflection;
        s.k_scale = k_scale;
        specs.push(s);
    }
    let results = ok(run_many(&specs, config, &|i| i == 0 || i == 4))?;
    let cases: Vec<FilterCase> = kinds
        .iter()
        .enumerate()
        .map(|(i, &(name, law, filter, delay, derived))| FilterCase {
            name,
            law: law.name(),
            filter: filter.name(),
            delay_periods: delay,
            derived_link_angle: derived,
            fig7: results[2 * i].metrics,
            fig8: results[2 * i + 1].metrics,
        })
        .collect();
    let (paper, better) = (&cases[0], &cases[2]);
    let stiffness = STIFFNESS_SCALES
        .iter()
        .zip(&results[stiffness_from..])
        .map(|(&k, r)| SweepPoint::new(k, &r.metrics))
        .collect();
    let mut spec = RunSpec::new("fig7", Law::LqgHi);
    spec.filter = Filter::Deflection;
    let reg = regulator(&spec, ag1, false)?;
    let model = JointModel::from_actuator(ag1)?;
    let rules = joint_agent::retune::TuneRules {
        min_delay_margin_periods: 0,
        ..joint_agent::retune::TuneRules::default()
    };
    let delay_margins_periods = joint_agent::retune::check_margins(&reg, &model, &rules)
        .ok()
        .map(|m| [m.free_link_periods, m.clamped_link_periods]);

    let k_scale = 1.05;
    let (k, truth) = identify_stiffness(config, k_scale)?;
    let mut identified = config.clone();
    if let Some(a) = identified.actuators.get_mut("ag1") {
        a.k_nm_per_rad = k;
    }
    let mut on_plant = spec.clone();
    on_plant.k_scale = k_scale;
    let configured_k = run(&on_plant, config)?.metrics;
    on_plant.k_scale = truth / k;
    let identified_k = run(&on_plant, &identified)?.metrics;

    let mut link_encoder = Vec::new();
    for counts in LINK_ENCODER_COUNTS {
        let mut actuator = ag1.clone();
        actuator.link_encoder_counts_per_rev = Some(counts);
        let mut s = RunSpec::new("fig8", Law::LqgHi);
        s.filter = Filter::Deflection;
        s.link_encoder_counts_per_rev = Some(counts);
        link_encoder.push(match regulator(&s, &actuator, true) {
            Ok(reg) => LinkEncoderPoint {
                counts_per_rev: counts,
                deflection_weight: Some(reg.deflection_weight()),
                fig8: Some(run(&s, config)?.metrics),
                refused: None,
            },
            Err(e) => LinkEncoderPoint {
                counts_per_rev: counts,
                deflection_weight: None,
                fig8: None,
                refused: Some(e.to_string()),
            },
        });
    }
    let mut traces = Vec::new();
    let mut results = results;
    traces.push(("lqg-hi, deflection filter", results.swap_remove(4)));
    traces.push(("JTF1, torque sensor (the paper's)", results.swap_remove(0)));
    Ok(DeflectionStudy {
        fig7_factor: paper.fig7.max_abs_error_nm / better.fig7.max_abs_error_nm,
        fig8_factor: paper.fig8.max_abs_error_nm / better.fig8.max_abs_error_nm,
        fig7_peak_ratio: better.fig7.peak_motor_torque_nm / paper.fig7.peak_motor_torque_nm,
        fig8_peak_ratio: better.fig8.peak_motor_torque_nm / paper.fig8.peak_motor_torque_nm,
        cases,
        delay_margins_periods,
        stiffness,
        identification: StiffnessIdentification {
            k_scale,
            k_true_nm_per_rad: truth,
            k_identified_nm_per_rad: k,
            error_pct: 100.0 * (k / truth - 1.0),
            fig7_configured_k: configured_k,
            fig7_identified_k: identified_k,
        },
        link_encoder,
        sensor_value: sensor_value(ag1)?,
        traces,
    })
}

/// One joint's user torque on the arm: the mean, rms and largest true `tau_l` from 2 s on,
/// and the mean gravity it carries.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct JointTransparency {
    pub mean_tau_l_nm: f64,
    pub rms_tau_l_nm: f64,
    pub max_tau_l_nm: f64,
    pub mean_tau_g_nm: f64,
    /// The rms of `tau_l - tau_l^D`, the exercise's desired interaction torque (the same
    /// as `rms_tau_l_nm` where the arm is to be transparent).
    pub rms_error_nm: f64,
}

/// Every joint's [`JointTransparency`] on `scenario` (arm-hold, arm-wall), lockstep, for
/// 6 s, each joint's filter as `filter` lists (command order J1..J4) and every agent on
/// `setpoint_gain`.
pub fn arm_transparency(
    config: &SystemConfig,
    scenario: &str,
    filter: Vec<Option<Filter>>,
    setpoint_gain: joint_agent::SetpointGain,
) -> anyhow::Result<Vec<JointTransparency>> {
    use crate::nodes::{Arm, ArmOptions};
    let ticks = 6000;
    let options = ArmOptions {
        record: true,
        filter,
        setpoint_gain,
        ..ArmOptions::lockstep()
    };
    let mut arm = Arm::with_options(config, scenario, 1, ticks as f64 / 1000.0, &options)?;
    arm.run_to_tick(ticks)?;
    let record = arm
        .record()
        .ok_or_else(|| anyhow::anyhow!("the arm kept no record"))?;
    Ok(record
        .rows
        .iter()
        .map(|rows| {
            let rows: Vec<_> = rows.iter().filter(|r| r.tick >= 2000).collect();
            let n = rows.len().max(1) as f64;
            JointTransparency {
                mean_tau_l_nm: rows.iter().map(|r| r.tau_l_nm).sum::<f64>() / n,
                rms_tau_l_nm: (rows.iter().map(|r| r.tau_l_nm.powi(2)).sum::<f64>() / n).sqrt(),
                max_tau_l_nm: rows.iter().fold(0.0f64, |m, r| m.max(r.tau_l_nm.abs())),
                mean_tau_g_nm: rows.iter().map(|r| r.tau_g_nm).sum::<f64>() / n,
                rms_error_nm: (rows
                    .iter()
                    .map(|r| (r.tau_l_nm - r.tau_l_d_nm).powi(2))
                    .sum::<f64>()
                    / n)
                    .sqrt(),
            }
        })
        .collect())
}

/// The arm's transparency with today's designs, the unit-static set-point gain, and that
/// gain with the deflection filter on every joint.
#[derive(Debug, Clone, Serialize)]
pub struct TransparencyStudy {
    /// (scenario, design name, per joint).
    pub runs: Vec<(String, &'static str, Vec<JointTransparency>)>,
}

pub const TRANSPARENCY_DESIGNS: [&str; 3] = [
    "today's designs",
    "unit-static set-point gain",
    "unit-static and the deflection filter",
];

pub fn transparency(config: &SystemConfig) -> anyhow::Result<TransparencyStudy> {
    use joint_agent::SetpointGain;
    let d = Some(Filter::Deflection);
    let mut runs = Vec::new();
    for scenario in ["arm-hold", "arm-wall"] {
        for (name, filter, gain) in [
            (TRANSPARENCY_DESIGNS[0], Vec::new(), SetpointGain::Design),
            (
                TRANSPARENCY_DESIGNS[1],
                Vec::new(),
                SetpointGain::UnitStatic,
            ),
            (
                TRANSPARENCY_DESIGNS[2],
                vec![d; 4],
                SetpointGain::UnitStatic,
            ),
        ] {
            runs.push((
                scenario.to_owned(),
                name,
                arm_transparency(config, scenario, filter, gain)?,
            ));
        }
    }
    Ok(TransparencyStudy { runs })
}

/// One joint on the moving arm: the user's true `tau_l` from 2 s on, the inertia range
/// it met, and what its schedule did.
#[derive(Debug, Clone, Serialize)]
pub struct JointScheduleRun {
    pub rms_tau_l_nm: f64,
    pub max_tau_l_nm: f64,
    /// Smallest and largest `M_ii(q)` over the run, kg m^2.
    pub inertia_range_kg_m2: (f64, f64),
    pub switches: u64,
    /// The design inertias the schedule put in force, in the order first seen.
    pub points_used_kg_m2: Vec<f64>,
    pub torque_limited_steps: u64,
    pub out_of_range: bool,
    /// Faults latched at the end (names).
    pub faults_latched: Vec<String>,
}

/// A run of `arm-sweep`, and J1's trace every 10 ms: (time s, `M_11(q)`, the design
/// inertia in force (0: the fixed design), true `tau_l`).
#[derive(Debug, Clone, Serialize)]
pub struct ScheduleRun {
    pub joints: Vec<JointScheduleRun>,
    #[serde(skip)]
    pub j1_trace: Vec<(f64, f64, f64, f64)>,
}

/// Ticks of an `arm-sweep` run, and where its figures start (after the ramp-in).
pub const SCHEDULE_TICKS: u64 = 12_000;
pub const SCHEDULE_FROM_TICK: u64 = 2000;

/// `arm-sweep` (the user swings every joint through its range) for 12 s, in `pacing`
/// with `delay_periods` of loop delay on every joint, the agents with a table scheduling
/// over it when `scheduled`.
pub fn schedule_run(
    config: &SystemConfig,
    pacing: protocol::Pacing,
    scheduled: bool,
    delay_periods: u64,
) -> anyhow::Result<ScheduleRun> {
    use crate::nodes::{Arm, ArmOptions};
    use anyhow::Context;
    let options = ArmOptions {
        pacing,
        record: true,
        gain_schedule: scheduled,
        ..ArmOptions::lockstep()
    };
    let mut arm = Arm::with_options(
        config,
        "arm-sweep",
        3,
        SCHEDULE_TICKS as f64 / 1000.0,
        &options,
    )?;
    let joints = 4;
    if delay_periods > 0 {
        for joint in 0..joints {
            arm.delay_commands(joint, delay_periods)?;
        }
    }
    let design_in_force = |arm: &Arm, joint: usize| {
        arm.agent(joint)
            .and_then(|a| a.core().status().gain_schedule)
            .and_then(|s| s.design_link_inertia_kg_m2)
    };
    let mut points: Vec<Vec<f64>> = vec![Vec::new(); joints];
    let mut j1_design = Vec::new();
    for chunk in 1..=SCHEDULE_TICKS / 10 {
        arm.run_to_tick(chunk * 10)?;
        for (joint, seen) in points.iter_mut().enumerate() {
            if let Some(jl) = design_in_force(&arm, joint)
                && !seen.contains(&jl)
            {
                seen.push(jl);
            }
        }
        j1_design.push(design_in_force(&arm, 0).unwrap_or(0.0));
    }
    let ids: Vec<protocol::JointId> = ["J1", "J2", "J3", "J4"]
        .iter()
        .map(|j| j.parse())
        .collect::<Result<_, _>>()?;
    let passive = config
        .supervisor
        .as_ref()
        .map(|s| s.passive_joint_angles_rad.clone())
        .context("the configuration has no [supervisor]")?;
    let model = supervisor::ExoModel::load_side(None, config.exoskeleton.side, &ids, &passive)
        .map_err(|e| anyhow::anyhow!("the arm model: {e}"))?;
    let record = arm.record().context("the arm kept no record")?;
    let n_ticks = record.rows.iter().map(Vec::len).min().unwrap_or(0);
    let mut inertia = vec![(f64::INFINITY, 0.0_f64); joints];
    let mut j1_trace = Vec::new();
    for tick in (0..n_ticks).step_by(10) {
        let q: Vec<f64> = record.rows.iter().map(|r| r[tick].theta_l_rad).collect();
        let m = model
            .link_inertias_kg_m2(&q)
            .map_err(|e| anyhow::anyhow!("M(q): {e}"))?;
        if tick as u64 >= SCHEDULE_FROM_TICK {
            for (range, mi) in inertia.iter_mut().zip(&m) {
                *range = (range.0.min(*mi), range.1.max(*mi));
            }
        }
        j1_trace.push((
            tick as f64 * 1e-3,
            m[0],
            j1_design.get(tick / 10).copied().unwrap_or(0.0),
            record.rows[0][tick].tau_l_nm,
        ));
    }
    let joints = (0..joints)
        .map(|j| {
            let rows: Vec<_> = record.rows[j]
                .iter()
                .filter(|r| r.tick >= SCHEDULE_FROM_TICK)
                .collect();
            let n = rows.len().max(1) as f64;
            let core = arm.agent(j).context("an agent")?.core();
            Ok(JointScheduleRun {
                rms_tau_l_nm: (rows.iter().map(|r| r.tau_l_nm.powi(2)).sum::<f64>() / n).sqrt(),
                max_tau_l_nm: rows.iter().fold(0.0, |m, r| m.max(r.tau_l_nm.abs())),
                inertia_range_kg_m2: inertia[j],
                switches: core.status().gain_schedule.map_or(0, |s| s.switches),
                points_used_kg_m2: points[j].clone(),
                torque_limited_steps: core.counters().torque_limited_steps,
                out_of_range: record.out_of_range_tick[j].is_some(),
                faults_latched: core.faults_latched().names().map(str::to_owned).collect(),
            })
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    Ok(ScheduleRun { joints, j1_trace })
}

/// The moving arm with the fixed designs and scheduled: lockstep, and real time with one
/// period of loop delay.
#[derive(Debug, Clone, Serialize)]
pub struct GainScheduleStudy {
    /// (case, fixed designs, scheduled).
    pub runs: Vec<(String, ScheduleRun, ScheduleRun)>,
}

pub fn gain_schedule(config: &SystemConfig) -> anyhow::Result<GainScheduleStudy> {
    use protocol::Pacing;
    let mut runs = Vec::new();
    for (name, pacing, delay) in [
        ("lockstep", Pacing::Lockstep, 0),
        ("real time, 1 period of delay", Pacing::RealTime, 1),
    ] {
        runs.push((
            name.to_owned(),
            schedule_run(config, pacing, false, delay)?,
            schedule_run(config, pacing, true, delay)?,
        ));
    }
    Ok(GainScheduleStudy { runs })
}
