//! Gain scheduling on the link inertia: a table of designs over the inertia range the
//! joint meets in the arm's poses, and the rule that picks one from the `M_ii(q)` the
//! supervisor sends with each setpoint (`docs/control.md`, "Gain scheduling on the pose").
//!
//! [`GainSchedule::design`] builds the table at start-up: the agent's design repeated at
//! `points` link inertias spaced evenly in `log(J_l)`, each with the checks a live retune
//! passes (a stable sampled loop, the delay margin of [`TuneRules`] against the free and
//! the clamped link), at its own inertia and at both neighbours' (so a design still holds
//! where the next one takes over, and one point past). Then it certifies the switches:
//! for every pair of neighbours and every plant inertia between them, both closed loops
//! contract in one fixed norm over any stretch of `N` to `2N - 1` periods, so any switching
//! between them that dwells at least `N` periods on each design is stable (any longer
//! stretch splits into such blocks). The largest such `N` is the schedule's dwell.
//!
//! [`GainSchedule::select`] is pure: given the inertia and the plant tick, it keeps the
//! point in force unless the inertia has left its cell by more than the hysteresis and
//! the point has held for the dwell. The agent installs the new point bumplessly, as a
//! retune (see [`crate::regulator::Regulator::take_over`]).

use nalgebra::DMatrix;
use protocol::GainScheduleConfig;
use protocol::status::agent::{
    DelayMargins, GainScheduleInfo, GainScheduleStatus, SchedulePointInfo,
};
use protocol::validate::ValueError;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::analysis::{StateSource, closed_loop_matrix};
use crate::design::DesignError;
use crate::model::JointModel;
use crate::regulator::{LawGains, Regulator};
use crate::retune::{self, DesignInputs, Margins, TuneRejection, TuneRules};

/// The longest dwell a schedule may need, periods: beyond it the switches are not
/// certified and the schedule is refused.
pub const MAX_DWELL_PERIODS: usize = 1000;

/// Why a schedule could not be built; each names the point and the inertia.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ScheduleError {
    #[error("gain_schedule: {0}")]
    Value(#[from] ValueError),
    #[error(
        "gain_schedule: the design for {link_inertia_kg_m2:.4} kg m^2 (point {point}) failed: {source}"
    )]
    Design {
        point: usize,
        link_inertia_kg_m2: f64,
        source: DesignError,
    },
    #[error(
        "gain_schedule: the design for {link_inertia_kg_m2:.4} kg m^2 (point {point}) on a {plant_kg_m2:.4} kg m^2 link: {source}"
    )]
    Check {
        point: usize,
        link_inertia_kg_m2: f64,
        plant_kg_m2: f64,
        source: TuneRejection,
    },
    #[error(
        "gain_schedule: switching between {low_kg_m2:.4} and {high_kg_m2:.4} kg m^2 is not certified within {MAX_DWELL_PERIODS} periods of dwell"
    )]
    Dwell { low_kg_m2: f64, high_kg_m2: f64 },
}

/// One design of the table.
#[derive(Debug, Clone)]
pub struct SchedulePoint {
    pub link_inertia_kg_m2: f64,
    /// The regulator of this point, its nominal law in force.
    pub regulator: Regulator,
    pub nominal: LawGains,
    /// The fallback law designed at this point (None: the agent has none).
    pub fallback: Option<LawGains>,
    pub closed_loop_radius: f64,
    /// Delay margins at its own inertia.
    pub margins: Margins,
    /// The smaller delay margins at the neighbours' inertias.
    pub neighbour_margins: Margins,
}

/// What evolves in a schedule (a black-box checkpoint carries it).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ScheduleState {
    /// Whether a point is in force (false until the first setpoint with an inertia: the
    /// configured design runs until then).
    pub engaged: bool,
    pub point: u32,
    /// The plant tick of the last switch.
    pub switched_at_tick: u64,
    pub switches: u64,
    /// The last inertia the supervisor sent, kg m^2 (0 before the first).
    pub link_inertia_kg_m2: f64,
}

/// The table and the selection rule.
#[derive(Debug, Clone)]
pub struct GainSchedule {
    config: GainScheduleConfig,
    points: Vec<SchedulePoint>,
    /// `ln J` of the cell boundaries (midway between neighbours), `points - 1` of them.
    log_edges: Vec<f64>,
    /// The hysteresis in `ln J`.
    hysteresis_log: f64,
    dwell_periods: u32,
    state: ScheduleState,
}

/// The point inertias: `points` values evenly spaced in `ln J` from min to max.
pub fn point_inertias_kg_m2(config: &GainScheduleConfig) -> Vec<f64> {
    let (lo, hi) = (
        config.link_inertia_min_kg_m2.ln(),
        config.link_inertia_max_kg_m2.ln(),
    );
    let n = config.points.max(2);
    (0..n)
        .map(|i| (lo + (hi - lo) * f64::from(i) / f64::from(n - 1)).exp())
        .collect()
}

fn with_inertia(model: &JointModel, jl_kg_m2: f64) -> Result<JointModel, ValueError> {
    JointModel::new(
        model.jm_kg_m2(),
        jl_kg_m2,
        model.k_nm_per_rad(),
        model.c_nms_per_rad(),
    )
}

/// `||D A D^-1||_F` powers: the Frobenius norm of `A^n` in coordinates where every
/// rate is divided by the plant's torsion frequency (so torques and rates weigh alike),
/// for n = 1..=max_n.
fn scaled_power_norms(a: &DMatrix<f64>, omega_rad_per_s: f64, max_n: usize) -> Vec<f64> {
    // z = [tau_s, tau_s', x_hat (4: tau_s, tau_s', d, d'), applied torque].
    let n = a.nrows();
    let scale = |i: usize| {
        if i == 1 || i == 3 || i == 5 {
            1.0 / omega_rad_per_s
        } else {
            1.0
        }
    };
    let scaled = DMatrix::from_fn(n, n, |i, j| a[(i, j)] * scale(i) / scale(j));
    let mut power = scaled.clone();
    let mut norms = Vec::with_capacity(max_n);
    for _ in 0..max_n {
        norms.push(power.norm());
        power = &scaled * &power;
    }
    norms
}

/// The fewest periods `N` such that every norm in `norms` (index n - 1 for `A^n`) is
/// below 1 from `N` on, if that leaves room for a block of `2N - 1`.
fn contracting_from(norms: &[f64]) -> Option<usize> {
    let last_at_least_one = norms.iter().rposition(|&c| c >= 1.0 || c.is_nan());
    let first = last_at_least_one.map_or(1, |i| i + 2);
    (2 * first - 1 <= norms.len()).then_some(first)
}

impl GainSchedule {
    /// Designs and checks the table for `base` (the agent's design inputs: only the link
    /// inertia changes from point to point), with a fallback law of `q1` at each point
    /// when `fallback_q1` is given.
    pub fn design(
        base: &DesignInputs,
        config: &GainScheduleConfig,
        fallback_q1: Option<f64>,
        rules: &TuneRules,
    ) -> Result<Self, ScheduleError> {
        config.validate()?;
        let inertias = point_inertias_kg_m2(config);
        let mut points = Vec::with_capacity(inertias.len());
        for (i, &jl) in inertias.iter().enumerate() {
            let design_err = |source: DesignError| ScheduleError::Design {
                point: i,
                link_inertia_kg_m2: jl,
                source,
            };
            let model = with_inertia(&base.model, jl)?;
            let inputs = DesignInputs { model, ..*base };
            let built = retune::build(&inputs).map_err(design_err)?;
            let check = |plant_kg_m2: f64| {
                let plant = with_inertia(&base.model, plant_kg_m2)?;
                retune::check_margins(&built.regulator, &plant, rules).map_err(|source| {
                    ScheduleError::Check {
                        point: i,
                        link_inertia_kg_m2: jl,
                        plant_kg_m2,
                        source,
                    }
                })
            };
            let margins = check(jl)?;
            let mut neighbour_margins = margins;
            for neighbour in [i.checked_sub(1), Some(i + 1)]
                .into_iter()
                .flatten()
                .filter_map(|k| inertias.get(k))
            {
                let m = check(*neighbour)?;
                neighbour_margins.free_link_periods =
                    neighbour_margins.free_link_periods.min(m.free_link_periods);
                neighbour_margins.clamped_link_periods = neighbour_margins
                    .clamped_link_periods
                    .min(m.clamped_link_periods);
            }
            let nominal = *built.regulator.gains();
            let fallback = fallback_q1
                .map(|q1| retune::build_fallback(&inputs, &nominal, q1).map(|f| f.gains))
                .transpose()
                .map_err(design_err)?;
            points.push(SchedulePoint {
                link_inertia_kg_m2: jl,
                regulator: built.regulator,
                nominal,
                fallback,
                closed_loop_radius: built.closed_loop_radius,
                margins,
                neighbour_margins,
            });
        }
        let dwell = Self::certify_dwell(&points, &base.model)?;
        let log_edges = inertias
            .windows(2)
            .map(|w| 0.5 * (w[0].ln() + w[1].ln()))
            .collect();
        let spacing_log = (config.link_inertia_max_kg_m2.ln() - config.link_inertia_min_kg_m2.ln())
            / f64::from(config.points - 1);
        Ok(Self {
            config: *config,
            points,
            log_edges,
            hysteresis_log: config.hysteresis * spacing_log,
            // At most MAX_DWELL_PERIODS (checked by certify_dwell).
            dwell_periods: dwell as u32,
            state: ScheduleState::default(),
        })
    }

    /// The dwell that makes every switch between neighbours stable: for each pair and
    /// each plant between them (both inertias and the cell boundary), both loops'
    /// contraction from `N` periods on; the largest `N` over all of them.
    fn certify_dwell(points: &[SchedulePoint], model: &JointModel) -> Result<usize, ScheduleError> {
        let mut dwell = 1;
        for pair in points.windows(2) {
            let (low, high) = (&pair[0], &pair[1]);
            let boundary = (low.link_inertia_kg_m2 * high.link_inertia_kg_m2).sqrt();
            for plant_kg_m2 in [low.link_inertia_kg_m2, boundary, high.link_inertia_kg_m2] {
                let plant = with_inertia(model, plant_kg_m2)?;
                let omega = 2.0 * std::f64::consts::PI * plant.natural_frequency_hz();
                for point in [low, high] {
                    let a = closed_loop_matrix(&point.regulator, &plant, 0, StateSource::Estimated);
                    let norms = scaled_power_norms(&a, omega, 2 * MAX_DWELL_PERIODS);
                    let n = contracting_from(&norms)
                        .filter(|&n| n <= MAX_DWELL_PERIODS)
                        .ok_or(ScheduleError::Dwell {
                            low_kg_m2: low.link_inertia_kg_m2,
                            high_kg_m2: high.link_inertia_kg_m2,
                        })?;
                    dwell = dwell.max(n);
                }
            }
        }
        Ok(dwell)
    }

    pub fn points(&self) -> &[SchedulePoint] {
        &self.points
    }

    pub fn state(&self) -> ScheduleState {
        self.state
    }

    pub fn restore(&mut self, state: ScheduleState) {
        self.state = state;
    }

    pub fn dwell_periods(&self) -> u32 {
        self.dwell_periods
    }

    /// The point in force, if one is.
    pub fn point_in_force(&self) -> Option<&SchedulePoint> {
        self.state
            .engaged
            .then(|| self.points.get(self.state.point as usize))
            .flatten()
    }

    /// The cell `ln J` falls in, without hysteresis.
    fn cell(&self, log_jl: f64) -> usize {
        self.log_edges
            .iter()
            .take_while(|&&edge| log_jl > edge)
            .count()
    }

    /// The supervisor reports `jl_kg_m2` at plant tick `tick`: the point to switch to,
    /// if the rule says switch (the caller installs it), or None to keep the one in
    /// force. A non-finite or non-positive inertia is ignored.
    pub fn select(&mut self, jl_kg_m2: f64, tick: u64) -> Option<usize> {
        if !(jl_kg_m2.is_finite() && jl_kg_m2 > 0.0) {
            return None;
        }
        self.state.link_inertia_kg_m2 = jl_kg_m2;
        let log_jl = jl_kg_m2.ln();
        let target = self.cell(log_jl);
        let s = &mut self.state;
        if !s.engaged {
            *s = ScheduleState {
                engaged: true,
                point: target as u32,
                switched_at_tick: tick,
                switches: s.switches,
                link_inertia_kg_m2: jl_kg_m2,
            };
            return Some(target);
        }
        let current = s.point as usize;
        if target == current
            || tick.saturating_sub(s.switched_at_tick) < u64::from(self.dwell_periods)
        {
            return None;
        }
        // Out of the current cell by more than the hysteresis?
        let below = current
            .checked_sub(1)
            .and_then(|k| self.log_edges.get(k))
            .is_some_and(|&edge| log_jl < edge - self.hysteresis_log);
        let above = self
            .log_edges
            .get(current)
            .is_some_and(|&edge| log_jl > edge + self.hysteresis_log);
        if !(below || above) {
            return None;
        }
        s.point = target as u32;
        s.switched_at_tick = tick;
        s.switches += 1;
        Some(target)
    }

    /// The table as the info shows it.
    pub fn info(&self) -> GainScheduleInfo {
        let margins = |m: &Margins| DelayMargins {
            free_link_periods: m.free_link_periods,
            clamped_link_periods: m.clamped_link_periods,
        };
        GainScheduleInfo {
            config: self.config,
            dwell_periods: self.dwell_periods,
            points: self
                .points
                .iter()
                .map(|p| SchedulePointInfo {
                    link_inertia_kg_m2: p.link_inertia_kg_m2,
                    k: p.nominal.k,
                    closed_loop_spectral_radius: p.closed_loop_radius,
                    delay_margin_periods: margins(&p.margins),
                    neighbour_delay_margin_periods: margins(&p.neighbour_margins),
                })
                .collect(),
        }
    }

    /// The state as the status shows it.
    pub fn status(&self) -> GainScheduleStatus {
        let s = self.state;
        GainScheduleStatus {
            point: s.engaged.then_some(s.point),
            design_link_inertia_kg_m2: self.point_in_force().map(|p| p.link_inertia_kg_m2),
            reported_link_inertia_kg_m2: (s.link_inertia_kg_m2 > 0.0)
                .then_some(s.link_inertia_kg_m2),
            switches: s.switches,
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
pub(crate) mod tests_support {
    use super::*;
    use crate::agent::DesignKind;
    use crate::design::Law;
    use crate::model::{Measurement, SetpointGain, Tuning};
    use crate::regulator::TorqueLimits;
    use protocol::SystemConfig;

    pub fn inputs(joint: &str) -> DesignInputs {
        let config = SystemConfig::embedded().unwrap();
        let actuator = config.joint_design_actuator(joint).unwrap();
        DesignInputs {
            model: JointModel::from_actuator(&actuator).unwrap(),
            tuning: Tuning::for_law_and_filter(&actuator, Law::Jtf1, crate::model::Filter::Torque)
                .unwrap(),
            law: Law::Jtf1,
            design: DesignKind::Discrete,
            period_s: 1e-3,
            limits: TorqueLimits::new(
                actuator.motor_torque_max_nm,
                actuator.motor_torque_rate_max_nm_per_s,
            )
            .unwrap(),
            friction: None,
            measurement: Measurement::Torque,
            setpoint_gain: SetpointGain::Design,
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::tests_support::inputs;
    use super::*;
    use protocol::SystemConfig;

    fn j1_config() -> GainScheduleConfig {
        SystemConfig::embedded().unwrap().joints["J1"]
            .gain_schedule
            .unwrap()
    }

    #[test]
    fn the_points_span_the_range_evenly_in_log() {
        let p = point_inertias_kg_m2(&j1_config());
        assert_eq!(p.len(), 4);
        assert!((p[0] - 0.5).abs() < 1e-12 && (p[3] - 1.71).abs() < 1e-12);
        let ratios: Vec<f64> = p.windows(2).map(|w| w[1] / w[0]).collect();
        assert!(
            ratios.iter().all(|r| (r - ratios[0]).abs() < 1e-9),
            "{ratios:?}"
        );
    }

    #[test]
    fn every_shipped_schedule_designs_and_passes_the_retune_checks() {
        let config = SystemConfig::embedded().unwrap();
        for joint in ["J1", "J2"] {
            let spec = config.joints[joint].gain_schedule.unwrap();
            let s = GainSchedule::design(&inputs(joint), &spec, Some(50.0), &TuneRules::default())
                .unwrap();
            assert_eq!(s.points().len(), spec.points as usize);
            for p in s.points() {
                assert!(p.closed_loop_radius < 1.0, "{joint}: {p:?}");
                assert!(p.neighbour_margins.free_link_periods >= 1, "{joint}: {p:?}");
                assert!(
                    p.neighbour_margins.clamped_link_periods >= 1,
                    "{joint}: {p:?}"
                );
                assert!(p.fallback.is_some());
            }
            assert!(s.dwell_periods() >= 1 && s.dwell_periods() as usize <= MAX_DWELL_PERIODS);
            // The gains do change over the range.
            let first = s.points()[0].nominal.k[0];
            let last = s.points().last().unwrap().nominal.k[0];
            assert!(
                (first - last).abs() > 1e-3 * first.abs(),
                "{joint}: {first} {last}"
            );
        }
    }

    #[test]
    fn a_schedule_whose_neighbours_are_too_far_apart_is_refused_naming_the_point() {
        // Two points over 0.05..50 kg m^2: each design must hold at the other's inertia.
        let spec = GainScheduleConfig {
            link_inertia_min_kg_m2: 0.02,
            link_inertia_max_kg_m2: 50.0,
            points: 2,
            hysteresis: 0.2,
        };
        let err =
            GainSchedule::design(&inputs("J1"), &spec, None, &TuneRules::default()).unwrap_err();
        assert!(matches!(err, ScheduleError::Check { .. }), "{err}");
        assert!(err.to_string().contains("kg m^2 link"), "{err}");
        let bad = GainScheduleConfig { points: 1, ..spec };
        let err =
            GainSchedule::design(&inputs("J1"), &bad, None, &TuneRules::default()).unwrap_err();
        assert!(err.to_string().contains("points"), "{err}");
    }

    #[test]
    fn selection_engages_at_once_then_waits_for_the_hysteresis_and_the_dwell() {
        let spec = j1_config();
        let mut s =
            GainSchedule::design(&inputs("J1"), &spec, None, &TuneRules::default()).unwrap();
        let p = point_inertias_kg_m2(&spec);
        let dwell = u64::from(s.dwell_periods());
        // First report: the nearest point at once.
        assert_eq!(s.select(p[1] * 1.01, 100), Some(1));
        assert!(s.state().engaged);
        // Past the boundary but inside the hysteresis: stays.
        let boundary = (p[1] * p[2]).sqrt();
        assert_eq!(s.select(boundary * 1.02, 100 + dwell + 1), None);
        // Far past it, but before the dwell: stays; after the dwell: switches.
        assert_eq!(s.select(p[2], 100 + dwell - 1), None);
        assert_eq!(s.select(p[2], 100 + dwell), Some(2));
        assert_eq!(s.state().switches, 1);
        // A jump over several cells goes straight to the right one; below the table,
        // its lowest design.
        assert_eq!(s.select(p[0] * 0.3, 100 + 3 * dwell), Some(0));
        // Nonsense is ignored.
        assert_eq!(s.select(f64::NAN, 100 + 9 * dwell), None);
        assert_eq!(s.select(-1.0, 100 + 9 * dwell), None);
        assert_eq!(s.state().point, 0);
    }

    #[test]
    fn the_dwell_certificate_finds_where_the_norm_stays_below_one() {
        assert_eq!(contracting_from(&[0.5, 0.4, 0.3]), Some(1));
        assert_eq!(
            contracting_from(&[2.0, 1.5, 0.9, 0.8, 0.7, 0.6, 0.5]),
            Some(3)
        );
        // Below one, then above again: from after the last excursion.
        assert_eq!(contracting_from(&[0.9, 1.1, 0.9, 0.8]), None);
        assert_eq!(contracting_from(&[0.9, 1.1, 0.9, 0.8, 0.7, 0.6]), Some(3));
        // A NaN counts as not contracting.
        assert_eq!(contracting_from(&[f64::NAN, 0.5, 0.5]), Some(2));
        assert_eq!(contracting_from(&[0.5, f64::NAN, 0.5]), None);
    }
}
