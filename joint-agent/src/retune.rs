//! Live tuning, the pure part: from the design inputs in force and an operator's
//! requested changes (q1, q2, V/W) to a validated candidate regulator, or a rejection
//! that says why. No I/O and no clock; the agent binary runs [`design_candidate`] on a
//! designer thread (a design takes about 150 us, far too long for the 1 kHz control
//! thread) and the control thread installs the result between two steps with
//! [`AgentCore::install`](crate::AgentCore::install).
//!
//! A candidate is accepted only if
//! - the design itself succeeds (its Riccati equations solve; its discrete closed loop
//!   and its discrete observer are stable, which `design_discrete` checks), and
//! - the sampled loop the agent would run (this regulator, estimated states) is stable
//!   and keeps a delay margin of at least [`TuneRules::min_delay_margin_periods`] both
//!   against the free link the design assumes and against a clamped link
//!   ([`analysis::environments`](crate::analysis::environments)): a stiffly held link
//!   closes a loop through the observer's disturbance estimate that the free-link
//!   analysis does not see, and a design that passes only the free-link check can ring
//!   or diverge when a patient holds the handle firmly.

use protocol::status::agent::{AgentTuning, DelayMargins};
use protocol::validate::ValueError;
use serde::Serialize;
use serde_json::{Value, json};
use thiserror::Error;

use crate::agent::DesignKind;
use crate::analysis::{StateSource, closed_loop_radius, delay_margin_periods, environments};
use crate::design::{DesignError, Law, design_continuous, design_discrete};
use crate::model::{FrictionModel, JointModel, Measurement, SetpointGain, Tuning};
use crate::regulator::{LawGains, Regulator, TorqueLimits};
use crate::report::DesignReport;

/// Everything a regulator is designed from (what a retune keeps, and the tuning it
/// changes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DesignInputs {
    pub model: JointModel,
    pub tuning: Tuning,
    pub law: Law,
    pub design: DesignKind,
    pub period_s: f64,
    pub limits: TorqueLimits,
    pub friction: Option<FrictionModel>,
    /// What the filter reads: the sensor alone, or the deflection too.
    pub measurement: Measurement,
    /// The set-point gain: the design's, or scaled for a unit static ratio.
    pub setpoint_gain: SetpointGain,
}

/// A regulator built from [`DesignInputs`], with what the agent shows about it.
#[derive(Debug, Clone)]
pub struct Built {
    pub regulator: Regulator,
    /// The gains in force: `paper` (k1..k4), `K`, `Kw`, `L` (the `gains_in_force` of the
    /// agent's info).
    pub gains: Value,
    /// Spectral radius of the sampled loop against the free link, no delay.
    pub closed_loop_radius: f64,
    /// `joint-agent design`'s report of both designs (null if one of them failed).
    pub design_report: Value,
}

/// Designs the regulator `inputs` name and checks the sampled loop it will run (estimated
/// states, no delay, free link) is stable: the naive continuous gains can be unstable at a
/// long period although each design on its own passed.
pub fn build(inputs: &DesignInputs) -> Result<Built, DesignError> {
    let spec = inputs.law.spec();
    // The filter reading the deflection too is the paper's filter on the fused reading,
    // whose variance is smaller than the sensor's; the LQ law does not see W.
    let w_nm2 = inputs.tuning.w_nm2;
    let filter_tuning = Tuning {
        w_nm2: inputs.measurement.filter_variance_nm2(w_nm2),
        ..inputs.tuning
    };
    let continuous = design_continuous(&inputs.model, &filter_tuning, &spec);
    let discrete = design_discrete(&inputs.model, &filter_tuning, &spec, inputs.period_s);
    let (regulator, gains) = match inputs.design {
        DesignKind::Discrete => {
            let d = discrete.as_ref().map_err(Clone::clone)?;
            let gains = json!({
                "paper": d.paper_gains(),
                "K": d.k,
                "Kw": d.kw,
                "L": d.m,
            });
            let mut regulator = Regulator::from_discrete(d, inputs.limits, inputs.friction)
                .with_measurement(&inputs.measurement, w_nm2);
            if inputs.measurement != Measurement::Torque {
                // The same model's sensor-only filter, for the fallback law.
                let sensor_only =
                    design_discrete(&inputs.model, &inputs.tuning, &spec, inputs.period_s)?;
                regulator = regulator.with_sensor_only_filter(&Regulator::from_discrete(
                    &sensor_only,
                    inputs.limits,
                    inputs.friction,
                ));
            }
            (regulator, gains)
        }
        DesignKind::Continuous => {
            let c = continuous.as_ref().map_err(Clone::clone)?;
            let reg = Regulator::from_continuous_naive(
                c,
                inputs.period_s,
                inputs.limits,
                inputs.friction,
            )?
            .with_measurement(&inputs.measurement, w_nm2);
            let gains = json!({
                "paper": c.paper_gains(),
                "K": c.k,
                "Kw": c.kw,
                "L": c.l,
            });
            (reg, gains)
        }
    };
    let mut regulator = regulator;
    let mut gains = gains;
    if inputs.setpoint_gain == SetpointGain::UnitStatic {
        let mut law = *regulator.gains();
        law.kw.setpoint = 1.0 - law.k[0] - law.kw.disturbance;
        if !law.kw.setpoint.is_finite() {
            return Err(DesignError::NotFinite {
                what: "unit-static set-point gain",
            });
        }
        regulator.set_gains(law);
        gains["Kw"] = json!(law.kw);
        gains["paper"] = json!(crate::design::PaperGains::from_gains(law.k, law.kw));
    }
    gains["setpoint_gain"] = json!(inputs.setpoint_gain);
    gains["filter"] = json!({
        "measurement": inputs.measurement,
        "deflection_weight": regulator.deflection_weight(),
    });
    let radius = closed_loop_radius(&regulator, &inputs.model, 0, StateSource::Estimated);
    // Written so that a NaN radius is rejected too.
    if radius.is_nan() || radius >= 1.0 {
        return Err(DesignError::Unstable {
            what: "sampled closed loop of the regulator in force",
            measure: "spectral radius",
            value: radius,
        });
    }
    let design_report = match (&continuous, &discrete) {
        (Ok(c), Ok(d)) => {
            serde_json::to_value(DesignReport::new(inputs.law.name(), c, d)).unwrap_or(Value::Null)
        }
        _ => Value::Null,
    };
    Ok(Built {
        regulator,
        gains,
        closed_loop_radius: radius,
        design_report,
    })
}

/// What an operator asks to change; `None` keeps the value in force.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct TuneChange {
    pub q1: Option<f64>,
    pub q2: Option<f64>,
    /// `V/W`, 1/s: the observer's bandwidth knob. W (the sensor's noise) stays.
    pub v_over_w: Option<f64>,
}

impl TuneChange {
    pub fn from_request(request: &protocol::TuneRequest) -> Self {
        Self {
            q1: request.q1,
            q2: request.q2,
            v_over_w: request.v_over_w,
        }
    }

    /// The tuning in force with these changes applied, validated (errors name `q1`, `q2`
    /// or `v_over_w`).
    pub fn apply(&self, tuning: &Tuning) -> Result<Tuning, ValueError> {
        let v = match self.v_over_w {
            Some(r) => {
                protocol::validate::positive("v_over_w", r)?;
                r * tuning.w_nm2
            }
            None => tuning.v,
        };
        Tuning::new(
            self.q1.unwrap_or(tuning.q1),
            self.q2.unwrap_or(tuning.q2),
            tuning.w_nm2,
            v,
        )
        .map_err(|e| match e.field.as_str() {
            "v" => ValueError::new("v_over_w", e.value / tuning.w_nm2, e.reason),
            _ => e,
        })
    }
}

/// The acceptance rules of a retune.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct TuneRules {
    /// Smallest delay margin, in periods, accepted in each environment. One period is
    /// the real-time loop's own worst case (sample to applied torque within a period).
    pub min_delay_margin_periods: usize,
    /// How far the margin is searched (the reported margin saturates here).
    pub max_analysed_periods: usize,
}

impl Default for TuneRules {
    fn default() -> Self {
        Self {
            min_delay_margin_periods: 1,
            max_analysed_periods: 20,
        }
    }
}

/// Why a retune was refused; the design in force stays.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum TuneRejection {
    #[error("the request changes nothing (give q1, q2 or v_over_w)")]
    NothingToChange,
    #[error("invalid value: {0}")]
    Value(#[from] ValueError),
    #[error("design failed: {0}")]
    Design(#[from] DesignError),
    #[error("the fallback law's design failed with this tuning: {0}")]
    Fallback(DesignError),
    #[error(
        "the loop against the {environment} is unstable without delay (spectral radius {radius:.6})"
    )]
    Unstable {
        environment: &'static str,
        radius: f64,
    },
    #[error(
        "delay margin against the {environment} is {periods} period(s), below the required {required}"
    )]
    DelayMargin {
        environment: &'static str,
        periods: usize,
        required: usize,
    },
}

/// Delay margins of a regulator in the two environments, in periods.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Margins {
    pub free_link_periods: usize,
    pub clamped_link_periods: usize,
}

/// The delay margins of `regulator` against the free and the clamped link, or the
/// reason it fails `rules`.
pub fn check_margins(
    regulator: &Regulator,
    model: &JointModel,
    rules: &TuneRules,
) -> Result<Margins, TuneRejection> {
    let mut found = [0usize; 2];
    for (slot, (environment, plant)) in found.iter_mut().zip(environments(model)?) {
        let margin = delay_margin_periods(
            regulator,
            &plant,
            StateSource::Estimated,
            rules.max_analysed_periods,
        );
        let Some(periods) = margin else {
            return Err(TuneRejection::Unstable {
                environment,
                radius: closed_loop_radius(regulator, &plant, 0, StateSource::Estimated),
            });
        };
        if periods < rules.min_delay_margin_periods {
            return Err(TuneRejection::DelayMargin {
                environment,
                periods,
                required: rules.min_delay_margin_periods,
            });
        }
        *slot = periods;
    }
    Ok(Margins {
        free_link_periods: found[0],
        clamped_link_periods: found[1],
    })
}

/// `tau_s / tau_s^D` at rest under a law: the motor holds the sensor's torque
/// (`u = -tau_s`), the filter's disturbance settles to `tau_s` (the link at rest carries
/// it) and the rates to zero, so `-tau_s = -(k1 + kw_d) tau_s - kw_sp tau_s^D`. 1 is
/// exact; the paper's JTF1 at `q1` 500 holds 0.991.
pub fn static_tracking_ratio(gains: &LawGains) -> f64 {
    gains.kw.setpoint / (1.0 - gains.k[0] - gains.kw.disturbance)
}

/// The law the agent falls back to while its samples come late
/// ([`crate::fallback`]): the design of the same inputs with `q1` replaced, so its
/// filter is the nominal one's and only the law's gains differ.
#[derive(Debug, Clone)]
pub struct FallbackLaw {
    pub gains: LawGains,
    /// The tuning it was designed with (the nominal one's, `q1` replaced).
    pub tuning: Tuning,
    /// `K` and `Kw`, as the info shows them.
    pub gains_doc: Value,
    /// Its delay margins against the free and the clamped link (None: unstable in one
    /// of them, shown as null).
    pub margins: Option<Margins>,
}

/// Designs the fallback law of `inputs` with `q1`. Its sampled loop must be stable
/// against the free link, as the nominal design's must; its margins are shown.
///
/// Its set-point gain is then chosen so that it holds the nominal law's static accuracy
/// ([`static_tracking_ratio`]): the LQ law trades a static error against motor torque,
/// a smaller `q1` a larger one (arm-hold: about 10x at `q1` 50), and a law that falls
/// back only for bandwidth should not also give that up. A retune keeps the two matched.
pub fn build_fallback(
    inputs: &DesignInputs,
    nominal: &LawGains,
    q1: f64,
) -> Result<FallbackLaw, DesignError> {
    let tuning = Tuning::new(q1, inputs.tuning.q2, inputs.tuning.w_nm2, inputs.tuning.v)?;
    let fallback_inputs = DesignInputs { tuning, ..*inputs };
    let built = build(&fallback_inputs)?;
    let mut gains = *built.regulator.gains();
    let ratio = static_tracking_ratio(nominal);
    gains.kw.setpoint = ratio * (1.0 - gains.k[0] - gains.kw.disturbance);
    if !gains.kw.setpoint.is_finite() {
        return Err(DesignError::NotFinite {
            what: "fallback set-point gain",
        });
    }
    let mut regulator = built.regulator;
    regulator.set_gains(gains);
    let shown = TuneRules {
        min_delay_margin_periods: 0,
        ..TuneRules::default()
    };
    let margins = check_margins(&regulator, &inputs.model, &shown).ok();
    Ok(FallbackLaw {
        gains,
        tuning,
        gains_doc: json!({ "K": gains.k, "Kw": gains.kw }),
        margins,
    })
}

/// A validated design, ready to be installed.
#[derive(Debug, Clone)]
pub struct Candidate {
    pub inputs: DesignInputs,
    pub built: Built,
    pub margins: Margins,
    /// The fallback law designed beside it (None: the agent has none).
    pub fallback: Option<FallbackLaw>,
}

/// Designs and validates the regulator for `current` with `change` applied, and beside
/// it the fallback law with `fallback_q1` (a retune changes the nominal law; the
/// fallback keeps its `q1` and follows the filter's `V/W`). Pure: the caller decides
/// where it runs (never on the control thread) and what to do with it.
pub fn design_candidate(
    current: &DesignInputs,
    change: &TuneChange,
    rules: &TuneRules,
    fallback_q1: Option<f64>,
) -> Result<Candidate, TuneRejection> {
    if change.q1.is_none() && change.q2.is_none() && change.v_over_w.is_none() {
        return Err(TuneRejection::NothingToChange);
    }
    let tuning = change.apply(&current.tuning)?;
    let inputs = DesignInputs { tuning, ..*current };
    let built = build(&inputs)?;
    let margins = check_margins(&built.regulator, &inputs.model, rules)?;
    let fallback = fallback_q1
        .map(|q1| build_fallback(&inputs, built.regulator.gains(), q1))
        .transpose()
        .map_err(TuneRejection::Fallback)?;
    Ok(Candidate {
        inputs,
        built,
        margins,
        fallback,
    })
}

/// The `tuning` of the agent's info: the weights and variances in force, `V/W`, and how
/// often and when the regulator was retuned.
pub fn tuning_document(
    tuning: &Tuning,
    margins: Option<Margins>,
    rules: &TuneRules,
    retuned_count: u64,
    retuned_after_tick: Option<u64>,
) -> AgentTuning {
    AgentTuning {
        q1: tuning.q1,
        q2: tuning.q2,
        v_nm2_per_s: tuning.v,
        w_nm2: tuning.w_nm2,
        v_over_w_per_s: tuning.v / tuning.w_nm2,
        delay_margin_periods: margins.map(|m| DelayMargins {
            free_link_periods: m.free_link_periods,
            clamped_link_periods: m.clamped_link_periods,
        }),
        min_delay_margin_periods: rules.min_delay_margin_periods,
        retuned_count,
        retuned_after_tick,
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use protocol::SystemConfig;

    fn inputs() -> DesignInputs {
        let cfg = SystemConfig::embedded().unwrap();
        let a = cfg.actuator("ag1").unwrap();
        DesignInputs {
            model: JointModel::from_actuator(a).unwrap(),
            tuning: Tuning::from_actuator(a).unwrap(),
            law: Law::Jtf1,
            design: DesignKind::Discrete,
            period_s: 1e-3,
            limits: TorqueLimits::new(200.0, 20000.0).unwrap(),
            friction: None,
            measurement: Measurement::Torque,
            setpoint_gain: SetpointGain::Design,
        }
    }

    #[test]
    fn a_stiffer_q1_is_accepted_and_changes_only_the_tuning() {
        let current = inputs();
        let change = TuneChange {
            q1: Some(2000.0),
            ..TuneChange::default()
        };
        let c = design_candidate(&current, &change, &TuneRules::default(), None).unwrap();
        assert_eq!(c.inputs.tuning.q1, 2000.0);
        assert_eq!(c.inputs.tuning.q2, current.tuning.q2);
        assert_eq!(c.inputs.tuning.v, current.tuning.v);
        assert_eq!(c.inputs.model, current.model);
        let old = build(&current).unwrap();
        // A stiffer weight on the error: a larger |k1|.
        let k1 = |b: &Built| b.gains["paper"]["k1"].as_f64().unwrap();
        assert!(
            k1(&c.built).abs() > k1(&old).abs(),
            "{} {}",
            k1(&c.built),
            k1(&old)
        );
        assert!(c.margins.free_link_periods >= 1 && c.margins.clamped_link_periods >= 1);
        // What is built is what the agent builds from the same inputs.
        assert_eq!(c.built.gains, build(&c.inputs).unwrap().gains);
    }

    /// The unit-static set-point gain tracks `tau_s^D` exactly at rest on the model and,
    /// a feed-forward gain, leaves the loop's spectral radius and delay margins as they
    /// were; the fallback law designed beside it holds the same unit ratio.
    #[test]
    fn the_unit_static_gain_tracks_exactly_at_rest_and_keeps_the_margins() {
        let design = inputs();
        let unit = DesignInputs {
            setpoint_gain: SetpointGain::UnitStatic,
            ..design
        };
        let (a, b) = (build(&design).unwrap(), build(&unit).unwrap());
        let ratio = |built: &Built| static_tracking_ratio(built.regulator.gains());
        assert!(ratio(&a) < 0.995, "{}", ratio(&a));
        assert!((ratio(&b) - 1.0).abs() < 1e-12, "{}", ratio(&b));
        assert_eq!(a.closed_loop_radius, b.closed_loop_radius);
        assert_eq!(a.regulator.gains().k, b.regulator.gains().k);
        let rules = TuneRules::default();
        assert_eq!(
            check_margins(&a.regulator, &design.model, &rules).unwrap(),
            check_margins(&b.regulator, &unit.model, &rules).unwrap()
        );
        assert_eq!(b.gains["setpoint_gain"], "unit-static");
        assert_eq!(
            b.gains["Kw"]["setpoint"].as_f64(),
            Some(b.regulator.gains().kw.setpoint)
        );
        let fallback = build_fallback(&unit, b.regulator.gains(), 50.0).unwrap();
        assert!((static_tracking_ratio(&fallback.gains) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn the_fallback_law_holds_the_nominal_static_accuracy() {
        let current = inputs();
        let nominal = build(&current).unwrap();
        let nominal_gains = *nominal.regulator.gains();
        let ratio = static_tracking_ratio(&nominal_gains);
        // The paper's JTF1 at q1 500 (docs/control.md): k1 -18.3, k3 -2.81, k4 3.62.
        assert!((ratio - 0.991).abs() < 0.002, "{ratio}");
        let fallback = build_fallback(&current, &nominal_gains, 50.0).unwrap();
        assert!(
            (static_tracking_ratio(&fallback.gains) - ratio).abs() < 1e-12,
            "{} vs {ratio}",
            static_tracking_ratio(&fallback.gains)
        );
        // The LQ design at q1 50 alone would hold about ten times the static error.
        let tuning = Tuning::new(
            50.0,
            current.tuning.q2,
            current.tuning.w_nm2,
            current.tuning.v,
        );
        let slow = build(&DesignInputs {
            tuning: tuning.unwrap(),
            ..current
        })
        .unwrap();
        let slow_error = 1.0 - static_tracking_ratio(slow.regulator.gains());
        assert!(
            slow_error > 5.0 * (1.0 - ratio),
            "{slow_error} vs {}",
            1.0 - ratio
        );
        // Only the set-point gain differs from that design.
        assert_eq!(fallback.gains.k, slow.regulator.gains().k);
        assert_eq!(
            fallback.gains.kw.disturbance,
            slow.regulator.gains().kw.disturbance
        );
    }

    #[test]
    fn v_over_w_moves_v_and_keeps_the_sensor_noise() {
        let current = inputs();
        let change = TuneChange {
            v_over_w: Some(5e4),
            ..TuneChange::default()
        };
        let c = design_candidate(&current, &change, &TuneRules::default(), None).unwrap();
        assert_eq!(c.inputs.tuning.w_nm2, current.tuning.w_nm2);
        assert!((c.inputs.tuning.v - 5e4 * current.tuning.w_nm2).abs() < 1e-9);
    }

    #[test]
    fn rejections_say_why() {
        let current = inputs();
        let rules = TuneRules::default();
        assert_eq!(
            design_candidate(&current, &TuneChange::default(), &rules, None).unwrap_err(),
            TuneRejection::NothingToChange
        );
        let bad = TuneChange {
            q2: Some(-1.0),
            ..TuneChange::default()
        };
        let err = design_candidate(&current, &bad, &rules, None).unwrap_err();
        assert!(
            matches!(&err, TuneRejection::Value(v) if v.field == "q2"),
            "{err}"
        );
        let bad = TuneChange {
            v_over_w: Some(f64::NAN),
            ..TuneChange::default()
        };
        let err = design_candidate(&current, &bad, &rules, None).unwrap_err();
        assert!(
            matches!(&err, TuneRejection::Value(v) if v.field == "v_over_w"),
            "{err}"
        );
        // A very fast observer keeps one period against the free link but none against
        // the clamped one: the rule that catches what the free-link analysis misses.
        let fast = TuneChange {
            v_over_w: Some(1e9),
            ..TuneChange::default()
        };
        let err = design_candidate(&current, &fast, &rules, None).unwrap_err();
        eprintln!("V/W = 1e9: {err}");
        assert_eq!(
            err,
            TuneRejection::DelayMargin {
                environment: "clamped link",
                periods: 0,
                required: 1
            }
        );
        // A slow one (ten times below the paper's, where Fig. 8 loses stability) is
        // stable on the free link and unstable on the clamped one even without delay; its
        // design alone (discrete loop and observer) is fine, so only this check refuses it.
        let slow = TuneChange {
            v_over_w: Some(1e4),
            ..TuneChange::default()
        };
        let err = design_candidate(&current, &slow, &rules, None).unwrap_err();
        eprintln!("V/W = 1e4: {err}");
        assert!(
            matches!(err, TuneRejection::Unstable { environment: "clamped link", radius } if radius > 1.0),
            "{err}"
        );
        let inputs = DesignInputs {
            tuning: slow.apply(&current.tuning).unwrap(),
            ..current
        };
        let built = build(&inputs).unwrap();
        assert!(built.closed_loop_radius < 1.0);
    }

    /// The discrete LQ design keeps its margins however stiff q1 gets or however small
    /// q2: the observer's bandwidth (V/W) is what costs delay margin.
    #[test]
    fn stiff_weights_alone_keep_the_margins() {
        let current = inputs();
        for (q1, q2) in [
            (1e4, 0.1),
            (1e6, 0.1),
            (1e9, 0.1),
            (500.0, 1e-12),
            (1e9, 1e-12),
        ] {
            let change = TuneChange {
                q1: Some(q1),
                q2: Some(q2),
                v_over_w: None,
            };
            let c = design_candidate(&current, &change, &TuneRules::default(), None).unwrap();
            assert!(
                c.margins.free_link_periods >= 3 && c.margins.clamped_link_periods >= 1,
                "q1 {q1} q2 {q2}: {:?}",
                c.margins
            );
        }
    }

    #[test]
    fn the_required_margin_is_a_rule_of_its_own() {
        let current = inputs();
        let change = TuneChange {
            q1: Some(2000.0),
            ..TuneChange::default()
        };
        let accepted = design_candidate(&current, &change, &TuneRules::default(), None).unwrap();
        let worst = accepted
            .margins
            .free_link_periods
            .min(accepted.margins.clamped_link_periods);
        let strict = TuneRules {
            min_delay_margin_periods: worst + 1,
            ..TuneRules::default()
        };
        let err = design_candidate(&current, &change, &strict, None).unwrap_err();
        assert!(
            matches!(err, TuneRejection::DelayMargin { periods, required, .. } if periods == worst && required == worst + 1),
            "{err}"
        );
    }
}
