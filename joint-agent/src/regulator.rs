//! The run-time LQG step: one call per control period, no I/O, no clock, no allocation.
//!
//! The observer keeps the estimate `x = [tau_s, tau_s', d, (d')]` (padded to four states so
//! one fixed-size type serves every law). Each step
//! 1. predicts from the last estimate and the torque the motor actually produced,
//! 2. corrects with the measured sensor torque,
//! 3. evaluates the law, cancels the modelled friction if asked (paper eq. 5),
//! 4. saturates the command in magnitude and rate, and remembers the saturated value, so
//!    the observer is fed what was applied and the disturbance estimate does not wind up.
//!
//! The general update `x+ = Phi x + Gamma u + M (y - C (Phi x + Gamma u)) + Lx (y - C x)`
//! covers both the discrete current estimator (`Lx = 0`) and a naive forward-Euler
//! integration of the continuous observer (`Phi = I + A T`, `Gamma = B T`, `M = 0`,
//! `Lx = L T`), kept for comparison with the paper's continuous design.

use nalgebra::{Matrix4, Vector4};
use protocol::validate::{self, ValueError};
use serde::{Deserialize, Serialize};

use crate::design::{ContinuousDesign, DiscreteDesign, ExogenousGains, ObserverModel};
use crate::model::{FrictionModel, Measurement};

/// Motor-torque limits enforced inside the step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TorqueLimits {
    pub tau_max_nm: f64,
    pub rate_max_nm_per_s: f64,
}

impl TorqueLimits {
    pub fn new(tau_max_nm: f64, rate_max_nm_per_s: f64) -> Result<Self, ValueError> {
        Ok(Self {
            tau_max_nm: validate::positive("motor_torque_max_nm", tau_max_nm)?,
            rate_max_nm_per_s: validate::positive(
                "motor_torque_rate_max_nm_per_s",
                rate_max_nm_per_s,
            )?,
        })
    }
}

/// What one step needs.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepInput {
    /// Measured sensor torque.
    pub tau_s_measured_nm: f64,
    /// Motor velocity at the output (for the friction model).
    pub motor_velocity_rad_per_s: f64,
    /// Desired sensor torque `tau_s^D`.
    pub tau_s_d_nm: f64,
    /// Its derivative, where known (zero otherwise).
    pub tau_s_d_rate_nm_per_s: f64,
    /// The joint's deflection `theta_l - theta_m` the encoders read, where known (a
    /// regulator with the deflection filter fuses it with the sensor).
    pub deflection_rad: Option<f64>,
}

/// What one step produced.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepOutput {
    /// The motor torque to apply (already limited).
    pub tau_m_nm: f64,
    /// The law's unlimited value.
    pub tau_m_unlimited_nm: f64,
    pub torque_limited: bool,
    pub rate_limited: bool,
}

/// Everything that evolves, so a regulator can be frozen and restored (replay, bumpless
/// restart).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct RegulatorState {
    /// Current estimate `[tau_s, tau_s', d, d']`.
    pub x_hat: [f64; 4],
    /// Torque applied over the last period (after limits).
    pub tau_m_applied_nm: f64,
    /// Motor-side torque the observer believes acted (applied + modelled friction).
    pub tau_m_observer_nm: f64,
    /// Friction estimate of the last step.
    pub tau_d_hat_nm: f64,
    /// A bumpless transfer after a retune, in progress or pending (see
    /// [`Regulator::take_over`]).
    #[serde(default)]
    pub transfer: Transfer,
}

/// The fade from the old law's torque to the new one's after a retune: `offset_nm`
/// (the old law minus the new on the first step after the swap) is added to the new
/// law's output, scaled by `1 - smoothstep(step / steps)`, so the torque's rate has no
/// kink at either end.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Transfer {
    /// The old law, until the first step after the swap has evaluated it.
    pub old_gains: Option<LawGains>,
    /// The old regulator's own transfer offset still to be carried (two quick retunes).
    pub carried_nm: f64,
    pub offset_nm: f64,
    /// Steps of the fade done, and in all (0: none in progress).
    pub step: u32,
    pub steps: u32,
}

impl Transfer {
    /// The offset to add this step.
    fn current_nm(&self) -> f64 {
        if self.steps == 0 || self.step >= self.steps {
            return 0.0;
        }
        let u = f64::from(self.step) / f64::from(self.steps);
        self.offset_nm * (1.0 - u * u * (3.0 - 2.0 * u))
    }
}

/// Gains of a law in the form the step evaluates.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LawGains {
    pub k: [f64; 2],
    pub kw: ExogenousGains,
}

/// How a regulator with the deflection filter fuses the encoders' reading with the
/// sensor's: `y = (1 - weight) tau_s,measured + weight k (theta_l - theta_m)`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct DeflectionFusion {
    stiffness_nm_per_rad: f64,
    weight: f64,
}

/// A ready-to-run LQG regulator.
#[derive(Debug, Clone)]
pub struct Regulator {
    gains: LawGains,
    /// Whether the estimate's fourth state is the disturbance's rate (else unused).
    disturbance_rate: bool,
    /// The gain of the sensor-only filter of the same model, for a regulator that fuses
    /// the deflection: its fallback law reads the sensor alone while samples are lost.
    sensor_only_m: Option<Vector4<f64>>,
    /// Reading the sensor alone through `sensor_only_m` (the fallback law is in force).
    sensor_only: bool,
    deflection: Option<DeflectionFusion>,
    phi: Matrix4<f64>,
    gamma: Vector4<f64>,
    m: Vector4<f64>,
    lx: Vector4<f64>,
    period_s: f64,
    limits: TorqueLimits,
    friction: Option<FrictionModel>,
    state: RegulatorState,
}

#[inline]
fn law(g: &LawGains, x: &[f64; 4], tau_s_d_nm: f64, tau_s_d_rate_nm_per_s: f64) -> f64 {
    -(g.k[0] * x[0]
        + g.k[1] * x[1]
        + g.kw.disturbance * x[2]
        + g.kw.disturbance_rate * x[3]
        + g.kw.setpoint * tau_s_d_nm
        + g.kw.setpoint_rate * tau_s_d_rate_nm_per_s)
}

fn pad_matrix(m: &nalgebra::DMatrix<f64>) -> Matrix4<f64> {
    let mut out = Matrix4::zeros();
    for i in 0..m.nrows().min(4) {
        for j in 0..m.ncols().min(4) {
            out[(i, j)] = m[(i, j)];
        }
    }
    out
}

fn pad_vector(v: &[f64]) -> Vector4<f64> {
    let mut out = Vector4::zeros();
    for (o, x) in out.iter_mut().zip(v) {
        *o = *x;
    }
    out
}

impl Regulator {
    /// The default run-time regulator: the discrete design.
    pub fn from_discrete(
        design: &DiscreteDesign,
        limits: TorqueLimits,
        friction: Option<FrictionModel>,
    ) -> Self {
        Self {
            gains: LawGains {
                k: design.k,
                kw: design.kw,
            },
            phi: pad_matrix(&design.phi),
            gamma: pad_vector(design.gamma.as_slice()),
            m: pad_vector(&design.m),
            lx: Vector4::zeros(),
            disturbance_rate: design.phi.nrows() > 3,
            sensor_only_m: None,
            sensor_only: false,
            deflection: None,
            period_s: design.period_s,
            limits,
            friction,
            state: RegulatorState::default(),
        }
    }

    /// The paper's continuous gains run naively at `period_s`: the observer integrated by
    /// forward Euler and the continuous gains applied to the sampled estimate.
    pub fn from_continuous_naive(
        design: &ContinuousDesign,
        period_s: f64,
        limits: TorqueLimits,
        friction: Option<FrictionModel>,
    ) -> Result<Self, ValueError> {
        let period_s = validate::positive("period", period_s)?;
        let obs = ObserverModel::new(&design.model, design.spec.disturbance_rate);
        let n = obs.states();
        let phi = nalgebra::DMatrix::<f64>::identity(n, n) + &obs.a * period_s;
        let gamma = &obs.b * period_s;
        let lx: Vec<f64> = design.l.iter().map(|l| l * period_s).collect();
        Ok(Self {
            gains: LawGains {
                k: design.k,
                kw: design.kw,
            },
            phi: pad_matrix(&phi),
            gamma: pad_vector(gamma.as_slice()),
            m: Vector4::zeros(),
            lx: pad_vector(&lx),
            disturbance_rate: n > 3,
            sensor_only_m: None,
            sensor_only: false,
            deflection: None,
            period_s,
            limits,
            friction,
            state: RegulatorState::default(),
        })
    }

    pub fn period_s(&self) -> f64 {
        self.period_s
    }

    /// Reads the deflection too, as `measurement` says, with a torque sensor of variance
    /// `w_nm2` (the filter's gain must come from a design for the fused variance,
    /// [`Measurement::filter_variance_nm2`]).
    pub fn with_measurement(mut self, measurement: &Measurement, w_nm2: f64) -> Self {
        self.deflection = match *measurement {
            Measurement::Torque => None,
            Measurement::TorqueAndDeflection {
                stiffness_nm_per_rad,
                ..
            } => Some(DeflectionFusion {
                stiffness_nm_per_rad,
                weight: measurement.deflection_weight(w_nm2),
            }),
        };
        self
    }

    /// The weight of the deflection in the fused reading (0: the sensor alone).
    pub fn deflection_weight(&self) -> f64 {
        if self.sensor_only {
            return 0.0;
        }
        self.deflection.map_or(0.0, |d| d.weight)
    }

    /// Gives a regulator that fuses the deflection the filter gain of `sensor_only`, the
    /// same model's sensor-only design, to read the sensor alone through while its
    /// fallback law is in force ([`Regulator::set_sensor_only`]): with the deflection
    /// weighed 100x the sensor, a filter fed one sample in four swung the held arm's
    /// joints 16-18 Nm peak to peak.
    pub fn with_sensor_only_filter(mut self, sensor_only: &Regulator) -> Self {
        if self.deflection.is_some() {
            self.sensor_only_m = Some(sensor_only.m);
        }
        self
    }

    /// Reads the sensor alone (`true`) or as designed; without a sensor-only filter
    /// (the sensor alone is the design) nothing changes. The estimate carries over: both
    /// filters are of the same model.
    pub fn set_sensor_only(&mut self, on: bool) {
        self.sensor_only = on && self.sensor_only_m.is_some();
    }

    /// Whether the filter reads the sensor alone in place of its fused design.
    pub fn is_sensor_only(&self) -> bool {
        self.sensor_only
    }

    /// The reading the filter takes: the sensor's, or its fusion with the deflection (the
    /// sensor alone when the deflection is missing or not finite).
    #[inline]
    fn reading_nm(&self, tau_s_measured_nm: f64, deflection_rad: Option<f64>) -> f64 {
        if self.sensor_only {
            return tau_s_measured_nm;
        }
        match (self.deflection, deflection_rad) {
            (Some(d), Some(delta)) if delta.is_finite() => {
                (1.0 - d.weight) * tau_s_measured_nm + d.weight * d.stiffness_nm_per_rad * delta
            }
            _ => tau_s_measured_nm,
        }
    }
    pub fn gains(&self) -> &LawGains {
        &self.gains
    }
    pub fn limits(&self) -> &TorqueLimits {
        &self.limits
    }
    pub fn friction(&self) -> Option<&FrictionModel> {
        self.friction.as_ref()
    }

    /// Starts the estimate at a known sensor torque (e.g. the first sample), with no
    /// motion and the disturbance that balances it (link at rest: `Jl thl'' = tau_lg -
    /// tau_s = 0`, so `d = tau_s`), so the first command does not kick. Starting `d` at
    /// zero instead made an arm joint holding 18 Nm of gravity kick its motor to 180 Nm
    /// while the estimate caught up.
    pub fn initialise(&mut self, tau_s_nm: f64) {
        self.state = RegulatorState {
            x_hat: [tau_s_nm, 0.0, tau_s_nm, 0.0],
            ..RegulatorState::default()
        };
    }

    /// Removes the torque limits (for linear analysis only).
    pub fn set_unlimited(&mut self) {
        self.limits = TorqueLimits {
            tau_max_nm: f64::INFINITY,
            rate_max_nm_per_s: f64::INFINITY,
        };
    }

    pub fn state(&self) -> RegulatorState {
        self.state
    }

    /// Takes over from `old` between two steps, bumplessly (live tuning). The estimate,
    /// the torque applied over the last period (so the rate limit ramps from it) and what
    /// the observer was told carry over unchanged: the observer states mean the same in
    /// every design of one law and model. The two laws differ on the same estimate,
    /// though, and a step change of gains would step the torque (17 Nm measured for q1
    /// 500 to 2000 while tracking the paper's setpoint). So the first step after the swap
    /// evaluates both laws on its estimate and setpoint and commands the old law's torque;
    /// the difference then fades out along a smoothstep over `transfer_s` (zero: switch at
    /// once, bounded by the rate limit only). The loop is the new one's from the first
    /// step; the fading offset is an input it absorbs. A torque-off step cancels the fade
    /// (the torque comes back through the rate limit from zero).
    pub fn take_over(&mut self, old: &Regulator, transfer_s: f64) {
        self.state = old.state;
        self.state.transfer = self.transfer_from(&old.gains, &old.state.transfer, transfer_s);
    }

    /// Changes the law to `gains` between two steps, bumplessly as in
    /// [`Regulator::take_over`]: for the fallback law, which shares this regulator's
    /// filter. A torque-off step cancels the fade as it does a retune's.
    pub fn switch_law(&mut self, gains: LawGains, transfer_s: f64) {
        self.state.transfer = self.transfer_from(&self.gains, &self.state.transfer, transfer_s);
        self.gains = gains;
    }

    /// Re-expresses the estimate for a model whose link inertia is `ratio` times the
    /// old one's (a gain schedule's switch, after [`Regulator::take_over`]). The filter
    /// sees the link through `(k / J_l) (d - tau_s)` in `tau_s''` (docs/control.md
    /// eq. 3), so the same physical state has `d - tau_s` scaled by `ratio` (and its
    /// rate likewise): without it the new filter's first prediction differs from the old
    /// one's wherever the link accelerates, and the command steps by a few Nm.
    pub fn rescale_link_inertia(&mut self, ratio: f64) {
        if !(ratio.is_finite() && ratio > 0.0) {
            return;
        }
        let x = &mut self.state.x_hat;
        x[2] = x[0] + ratio * (x[2] - x[0]);
        if self.disturbance_rate {
            x[3] = x[1] + ratio * (x[3] - x[1]);
        }
        // The fade's old law, written for the new coordinates, so that it still gives
        // the old law's torque: with `d_old = tau_s + (d - tau_s) / ratio`,
        // `k1 tau_s + kd d_old = (k1 + kd (1 - 1/ratio)) tau_s + (kd / ratio) d`.
        if let Some(old) = &mut self.state.transfer.old_gains {
            let inverse = 1.0 / ratio;
            old.k[0] += old.kw.disturbance * (1.0 - inverse);
            old.kw.disturbance *= inverse;
            if self.disturbance_rate {
                old.k[1] += old.kw.disturbance_rate * (1.0 - inverse);
                old.kw.disturbance_rate *= inverse;
            }
        }
    }

    /// Puts a law in force with no transfer (a replay restoring a checkpoint whose own
    /// transfer state it also restores).
    pub fn set_gains(&mut self, gains: LawGains) {
        self.gains = gains;
    }

    /// The fade from `old_gains` (with its own fade `old_transfer` still to carry) to this
    /// regulator's law over `transfer_s`.
    fn transfer_from(
        &self,
        old_gains: &LawGains,
        old_transfer: &Transfer,
        transfer_s: f64,
    ) -> Transfer {
        let steps = if transfer_s.is_finite() && transfer_s > 0.0 {
            (transfer_s / self.period_s)
                .round()
                .clamp(1.0, f64::from(u32::MAX))
        } else {
            0.0
        };
        Transfer {
            old_gains: (steps > 0.0).then_some(*old_gains),
            carried_nm: old_transfer.current_nm(),
            offset_nm: 0.0,
            step: 0,
            // Whole steps, at most u32::MAX (clamped above).
            steps: steps as u32,
        }
    }

    /// The bumpless-transfer offset the next step adds (zero when none is in progress).
    pub fn transfer_nm(&self) -> f64 {
        self.state.transfer.current_nm()
    }

    pub fn restore(&mut self, state: RegulatorState) {
        self.state = state;
    }

    pub fn tau_s_hat_nm(&self) -> f64 {
        self.state.x_hat[0]
    }
    pub fn tau_s_rate_hat_nm_per_s(&self) -> f64 {
        self.state.x_hat[1]
    }
    /// `tau_lgd^`, or `tau_lg^` when the friction model is used.
    pub fn disturbance_hat_nm(&self) -> f64 {
        self.state.x_hat[2]
    }

    /// The law on given states (the exact-state studies of Fig. 7 bypass the observer).
    #[inline]
    pub fn law_nm(&self, x: &[f64; 4], tau_s_d_nm: f64, tau_s_d_rate_nm_per_s: f64) -> f64 {
        law(&self.gains, x, tau_s_d_nm, tau_s_d_rate_nm_per_s)
    }

    #[inline]
    fn limit(&self, tau_cmd_nm: f64) -> StepOutput {
        let max_step = self.limits.rate_max_nm_per_s * self.period_s;
        let prev = self.state.tau_m_applied_nm;
        let mut tau = tau_cmd_nm;
        // A non-finite command never leaves the step: hold the last applied torque.
        if !tau.is_finite() {
            tau = prev;
        }
        let mut rate_limited = false;
        if tau > prev + max_step {
            tau = prev + max_step;
            rate_limited = true;
        } else if tau < prev - max_step {
            tau = prev - max_step;
            rate_limited = true;
        }
        let mut torque_limited = false;
        if tau > self.limits.tau_max_nm {
            tau = self.limits.tau_max_nm;
            torque_limited = true;
        } else if tau < -self.limits.tau_max_nm {
            tau = -self.limits.tau_max_nm;
            torque_limited = true;
        }
        StepOutput {
            tau_m_nm: tau,
            tau_m_unlimited_nm: tau_cmd_nm,
            torque_limited,
            rate_limited,
        }
    }

    /// Applies the law to a state (estimated or exact), friction compensation and limits,
    /// and records what the observer must be told.
    #[inline]
    fn act(&mut self, x: &[f64; 4], input: &StepInput) -> StepOutput {
        let tau_law = self.law_nm(x, input.tau_s_d_nm, input.tau_s_d_rate_nm_per_s);
        let tau_d_hat = match &self.friction {
            Some(f) => f.torque_nm(input.motor_velocity_rad_per_s),
            None => 0.0,
        };
        let transfer = &mut self.state.transfer;
        if let Some(old) = transfer.old_gains.take() {
            // The first step after a retune: start the fade from the old law's torque.
            let old_law = law(&old, x, input.tau_s_d_nm, input.tau_s_d_rate_nm_per_s);
            let offset = old_law + transfer.carried_nm - tau_law;
            transfer.offset_nm = if offset.is_finite() { offset } else { 0.0 };
            transfer.step = 0;
        }
        let offset = transfer.current_nm();
        if transfer.step < transfer.steps {
            transfer.step += 1;
        }
        let out = self.limit(tau_law + offset - tau_d_hat);
        self.state.tau_m_applied_nm = out.tau_m_nm;
        self.state.tau_m_observer_nm = out.tau_m_nm + tau_d_hat;
        self.state.tau_d_hat_nm = tau_d_hat;
        out
    }

    /// One control period with the Kalman filter.
    #[inline]
    pub fn step(&mut self, input: &StepInput) -> StepOutput {
        self.observe(self.reading_nm(input.tau_s_measured_nm, input.deflection_rad));
        let xh = self.state.x_hat;
        self.act(&xh, input)
    }

    /// One control period with the motor torque off: the observer still follows the
    /// sensor (so the estimate is current when the torque comes back), and it is told that
    /// exactly zero was applied, which is what the drive does with the torque off.
    #[inline]
    pub fn step_torque_off(&mut self, tau_s_measured_nm: f64, deflection_rad: Option<f64>) {
        self.observe(self.reading_nm(tau_s_measured_nm, deflection_rad));
        self.set_torque_off();
    }

    /// Records that the motor torque was switched off between steps (e-stop, stale
    /// sensor): the next prediction uses zero, and the rate limit ramps up from zero.
    #[inline]
    pub fn set_torque_off(&mut self) {
        self.state.tau_m_applied_nm = 0.0;
        self.state.tau_m_observer_nm = 0.0;
        self.state.tau_d_hat_nm = 0.0;
        // The torque comes back through the rate limit from zero: no transfer to finish.
        self.state.transfer = Transfer::default();
    }

    /// Runs the estimate open through `periods` plant periods whose samples never came
    /// (lost, or skipped to a newer one): the drive held the last torque over them, so the
    /// model is predicted with it, and the step on the sample after the gap then
    /// corrects from the right instant. Without it the filter takes a gap of `k` periods
    /// for one, and its rate and disturbance estimates come out `k` times wrong.
    #[inline]
    pub fn predict_missed(&mut self, periods: u32) {
        let mut x = Vector4::from(self.state.x_hat);
        for _ in 0..periods {
            let next = self.phi * x + self.gamma * self.state.tau_m_observer_nm;
            if !next.iter().all(|v| v.is_finite()) {
                break;
            }
            x = next;
        }
        self.state.x_hat = [x[0], x[1], x[2], x[3]];
    }

    /// Predict with the torque that acted over the last period, correct with `y`.
    #[inline]
    fn observe(&mut self, y: f64) {
        let x = Vector4::from(self.state.x_hat);
        let x_prior = self.phi * x + self.gamma * self.state.tau_m_observer_nm;
        let m = match (self.sensor_only, self.sensor_only_m) {
            (true, Some(m)) => m,
            _ => self.m,
        };
        let x_post = x_prior + m * (y - x_prior[0]) + self.lx * (y - x[0]);
        // A non-finite measurement must not poison the estimate: keep the prediction.
        let x_new = if x_post.iter().all(|v| v.is_finite()) {
            x_post
        } else if x_prior.iter().all(|v| v.is_finite()) {
            x_prior
        } else {
            x
        };
        self.state.x_hat = [x_new[0], x_new[1], x_new[2], x_new[3]];
    }

    /// One control period on exact states `[tau_s, tau_s', d, d']`, bypassing the observer
    /// (which is still advanced so a later switch to estimates is bumpless).
    #[inline]
    pub fn step_exact(&mut self, x_true: &[f64; 4], input: &StepInput) -> StepOutput {
        self.state.x_hat = *x_true;
        self.act(x_true, input)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::design::{Law, design_continuous, design_discrete};
    use crate::model::{JointModel, Tuning};
    use protocol::SystemConfig;

    fn ag1_regulator() -> (Regulator, JointModel) {
        let cfg = SystemConfig::embedded().unwrap();
        let a = cfg.actuator("ag1").unwrap();
        let model = JointModel::from_actuator(a).unwrap();
        let tuning = Tuning::from_actuator(a).unwrap();
        let d = design_discrete(&model, &tuning, &Law::Jtf1.spec(), 1e-3).unwrap();
        let limits = TorqueLimits::new(200.0, 20000.0).unwrap();
        (Regulator::from_discrete(&d, limits, None), model)
    }

    /// With the deflection filter the estimate takes the weighted mean of the sensor and
    /// `k (theta_l - theta_m)`; without the deflection (or with a non-finite one), the
    /// sensor alone; on the sensor-only filter the deflection is ignored.
    #[test]
    fn the_deflection_filter_fuses_the_encoders_reading_with_the_sensors() {
        let (plain, _) = ag1_regulator();
        let w = 0.12;
        let m = Measurement::deflection(6300.0, 1e-5, 1e-5).unwrap();
        let fused = plain.clone().with_measurement(&m, w);
        let weight = m.deflection_weight(w);
        assert_eq!(fused.deflection_weight(), weight);
        assert_eq!(plain.deflection_weight(), 0.0);
        let delta = 2.0 / 6300.0;
        let read = fused.reading_nm(3.0, Some(delta));
        assert!((read - ((1.0 - weight) * 3.0 + weight * 2.0)).abs() < 1e-12);
        assert_eq!(fused.reading_nm(3.0, None), 3.0);
        assert_eq!(fused.reading_nm(3.0, Some(f64::NAN)), 3.0);
        assert_eq!(plain.reading_nm(3.0, Some(delta)), 3.0);
        // Stepped on it, the estimate moves towards the fused reading, not the sensor's.
        let step = |mut reg: Regulator| {
            reg.initialise(0.0);
            reg.step(&StepInput {
                tau_s_measured_nm: 3.0,
                deflection_rad: Some(delta),
                ..StepInput::default()
            });
            reg.tau_s_hat_nm()
        };
        let (on_fused, on_plain) = (step(fused), step(plain));
        assert!(on_fused < on_plain, "{on_fused} {on_plain}");
    }

    /// On a trajectory of the observer's own model (the torque held at 10 Nm, the sensor
    /// torque swinging), seen only every third period: predicted through the gaps, the
    /// estimate stays on the true state; taking each gap for one period, it leaves it.
    #[test]
    fn predicting_through_lost_samples_keeps_the_estimate_on_the_trajectory() {
        let run = |predict: bool| {
            let (mut reg, _) = ag1_regulator();
            let mut x = Vector4::new(5.0, 300.0, 2.0, 0.0);
            reg.restore(RegulatorState {
                x_hat: [x[0], x[1], x[2], x[3]],
                tau_m_applied_nm: 10.0,
                tau_m_observer_nm: 10.0,
                ..RegulatorState::default()
            });
            let mut worst = 0.0f64;
            for tick in 1..=300u32 {
                x = reg.phi * x + reg.gamma * 10.0;
                if tick % 3 != 0 {
                    continue;
                }
                if predict {
                    reg.predict_missed(2);
                }
                // The filter's own correction, without a new command (so the torque the
                // model holds stays 10 Nm).
                reg.observe(x[0]);
                let e = reg.state().x_hat;
                worst = worst
                    .max((e[0] - x[0]).abs())
                    .max((e[1] - x[1]).abs() * 1e-3);
            }
            worst
        };
        let predicted = run(true);
        let naive = run(false);
        assert!(
            predicted < 1e-9,
            "predicted through the gaps: off by {predicted}"
        );
        assert!(naive > 0.1, "one period per sample: off by only {naive}");
        // Nothing to predict through is nothing done.
        let (mut reg, _) = ag1_regulator();
        reg.initialise(5.0);
        let before = reg.state();
        reg.predict_missed(0);
        assert_eq!(reg.state(), before);
    }

    #[test]
    fn torque_and_rate_limits_hold_and_observer_sees_applied_torque() {
        let (mut reg, _) = ag1_regulator();
        let input = StepInput {
            tau_s_measured_nm: 0.0,
            tau_s_d_nm: 1e6,
            ..StepInput::default()
        };
        let out = reg.step(&input);
        assert!(out.rate_limited);
        assert!((out.tau_m_nm.abs() - 20.0).abs() < 1e-9, "{out:?}");
        assert_eq!(reg.state().tau_m_observer_nm, out.tau_m_nm);
        for _ in 0..100 {
            let out = reg.step(&input);
            assert!(out.tau_m_nm.abs() <= 200.0);
        }
        assert!(reg.step(&input).torque_limited);
    }

    #[test]
    fn nan_measurement_never_reaches_the_estimate_or_the_command() {
        let (mut reg, _) = ag1_regulator();
        reg.initialise(5.0);
        let out = reg.step(&StepInput {
            tau_s_measured_nm: f64::NAN,
            tau_s_d_nm: 5.0,
            ..StepInput::default()
        });
        assert!(out.tau_m_nm.is_finite());
        assert!(reg.state().x_hat.iter().all(|v| v.is_finite()));
        let held = reg.step(&StepInput {
            tau_s_measured_nm: 5.0,
            tau_s_d_nm: 5.0,
            ..StepInput::default()
        });
        let out = reg.step(&StepInput {
            tau_s_measured_nm: 5.0,
            tau_s_d_nm: f64::INFINITY,
            ..StepInput::default()
        });
        // Not just some finite number: the drive keeps the torque it was last given.
        assert_eq!(out.tau_m_nm, held.tau_m_nm);
        assert!(held.tau_m_nm != 0.0, "a zero would not show the hold");
        assert!(reg.state().x_hat.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn state_save_and_restore_reproduces_the_trajectory() {
        let (mut a, _) = ag1_regulator();
        let inputs: Vec<StepInput> = (0..50)
            .map(|i| StepInput {
                tau_s_measured_nm: (i as f64 * 0.1).sin() * 3.0,
                tau_s_d_nm: 2.0,
                ..StepInput::default()
            })
            .collect();
        for i in &inputs[..20] {
            a.step(i);
        }
        let saved = a.state();
        let mut b = a.clone();
        b.restore(RegulatorState::default());
        b.restore(saved);
        for i in &inputs[20..] {
            assert_eq!(a.step(i), b.step(i));
        }
    }

    #[test]
    fn friction_compensation_adds_the_modelled_friction() {
        let (reg, _) = ag1_regulator();
        let friction = FrictionModel {
            coulomb_nm: 13.7,
            velocity_scale_rad_per_s: 2.0_f64.to_radians(),
            onset: 4.0,
        };
        let mut with = reg.clone();
        with.friction = Some(friction);
        let mut without = reg;
        let input = StepInput {
            tau_s_measured_nm: 0.0,
            motor_velocity_rad_per_s: 0.5,
            tau_s_d_nm: 0.0,
            ..StepInput::default()
        };
        let a = with.step(&input);
        let b = without.step(&input);
        assert!((a.tau_m_nm - b.tau_m_nm - 13.7).abs() < 1e-6, "{a:?} {b:?}");
        // The observer is told the torque the law meant (applied plus modelled friction).
        assert!((with.state().tau_m_observer_nm - b.tau_m_nm).abs() < 1e-6);
    }

    #[test]
    fn naive_continuous_regulator_builds() {
        let cfg = SystemConfig::embedded().unwrap();
        let a = cfg.actuator("ag1").unwrap();
        let model = JointModel::from_actuator(a).unwrap();
        let tuning = Tuning::from_actuator(a).unwrap();
        let c = design_continuous(&model, &tuning, &Law::Jtf1.spec()).unwrap();
        let limits = TorqueLimits::new(200.0, 20000.0).unwrap();
        let reg = Regulator::from_continuous_naive(&c, 1e-3, limits, None).unwrap();
        assert_eq!(reg.gains().k, c.k);
        assert!(Regulator::from_continuous_naive(&c, -1.0, limits, None).is_err());
    }

    #[test]
    fn the_sensor_only_filter_reads_the_sensor_alone_and_only_where_the_design_fuses() {
        let (plain, _) = ag1_regulator();
        let mut torque_only = plain.clone().with_sensor_only_filter(&plain);
        torque_only.set_sensor_only(true);
        assert!(
            !torque_only.is_sensor_only(),
            "a sensor-only design has nothing to switch"
        );
        let measurement = Measurement::TorqueAndDeflection {
            stiffness_nm_per_rad: 10_000.0,
            variance_nm2: 1e-3,
        };
        let mut fused = plain
            .clone()
            .with_measurement(&measurement, 0.12)
            .with_sensor_only_filter(&plain);
        assert!(fused.deflection_weight() > 0.9);
        let mut reference = plain.clone();
        fused.set_sensor_only(true);
        assert!(fused.is_sensor_only());
        assert_eq!(fused.deflection_weight(), 0.0);
        // Sensor-only, the fused regulator steps as the sensor-only design does, whatever
        // the deflection says.
        for i in 0..50 {
            let input = StepInput {
                tau_s_measured_nm: (i as f64 * 0.1).sin(),
                deflection_rad: Some(0.01),
                tau_s_d_nm: 2.0,
                ..StepInput::default()
            };
            assert_eq!(fused.step(&input), reference.step(&input));
        }
        fused.set_sensor_only(false);
        assert!(!fused.is_sensor_only());
    }
}
