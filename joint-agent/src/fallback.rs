//! When to fall back to a slower law: a rule on the sample gaps the agent sees.
//!
//! The shipped designs keep a margin of 4-6 periods against a constant delay, but a joint
//! whose samples come late and bunched (a loaded machine, a relay) steps on some and
//! skips others, and its commands are held over a varying number of ticks; under that
//! the shipped gains can build an oscillation at the joint's torsion mode until the
//! sensor leaves its range. A slower law (a smaller `q1`, the same filter) holds there,
//! at a cost in tracking, so the agent runs it only while the samples come late
//! (`docs/control.md`, "The fallback law").
//!
//! [`LateSampleMonitor`] keeps the mean number of periods missed before each stepped
//! sample and the mean change of that gap from one sample to the next (exponential
//! averages over about [`FallbackRule::smoothing_samples`] samples). Missed samples (the
//! first mean above [`FallbackRule::enter_missed_per_sample`], until it is back below
//! [`FallbackRule::leave_missed_per_sample`]) are reported, and a filter that fuses the
//! deflection reads the sensor alone through them. The fallback law needs the gaps to
//! vary as well (the second mean above [`FallbackRule::enter_gap_change_per_sample`]):
//! regular gaps, every `k`-th sample, the design holds better than the slower law does.
//! It is left when either mean is back below its leave threshold, and not before it has
//! run [`FallbackRule::hold_s`] of plant time. Pure: the tick gap and the plant time are
//! arguments, so the same samples give the same switches in a replay, in lockstep and in
//! real time.

use protocol::LateSampleFallbackConfig;
use protocol::validate::ValueError;
use serde::{Deserialize, Serialize};

/// The switching rule (validated).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FallbackRule {
    pub enter_missed_per_sample: f64,
    pub leave_missed_per_sample: f64,
    pub hold_s: f64,
    pub smoothing_samples: u32,
    /// A single gap counts at most this many periods, so one long gap (which the sensor
    /// timeout judges) does not stand for many late samples.
    pub max_counted_periods: u32,
    /// The fallback law needs the gaps to vary too: the mean change between one gap and
    /// the next above this (regular gaps, every `k`-th sample, are what the design
    /// holds best; bunched samples vary).
    pub enter_gap_change_per_sample: f64,
    /// And it is left when that mean falls below this (or the gaps end).
    pub leave_gap_change_per_sample: f64,
}

impl FallbackRule {
    /// The rule of an actuator's `late_sample_fallback` table; a gap counts at most
    /// `sensor_timeout_periods` periods.
    pub fn from_config(
        config: &LateSampleFallbackConfig,
        sensor_timeout_periods: u32,
    ) -> Result<Self, ValueError> {
        config.validate()?;
        Ok(Self {
            enter_missed_per_sample: config.enter_missed_per_sample,
            leave_missed_per_sample: config.leave_missed_per_sample,
            hold_s: config.hold_s,
            smoothing_samples: config.smoothing_samples,
            max_counted_periods: sensor_timeout_periods.max(1),
            enter_gap_change_per_sample: config.enter_gap_change_per_sample,
            leave_gap_change_per_sample: config.leave_gap_change_per_sample,
        })
    }
}

/// Which of the two laws is in force.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LawInForce {
    /// The configured (or retuned) design.
    #[default]
    Nominal,
    /// The slower law of `late_sample_fallback`.
    Fallback,
}

impl LawInForce {
    pub const fn name(self) -> &'static str {
        match self {
            LawInForce::Nominal => "nominal",
            LawInForce::Fallback => "fallback",
        }
    }
}

/// What evolves in a [`LateSampleMonitor`] (a black-box checkpoint carries it).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct MonitorState {
    pub law: LawInForce,
    /// The mean periods missed before a stepped sample.
    pub missed_per_sample: f64,
    /// The mean change of the gap from one stepped sample to the next, periods.
    pub gap_change_per_sample: f64,
    /// The last gap counted, periods.
    pub last_missed_periods: u32,
    /// Samples are being missed (the mean above the rule's enter threshold, back below
    /// its leave threshold): a filter that fuses the deflection reads the sensor alone.
    pub samples_missed: bool,
    /// Plant time of the last switch, s.
    pub switched_at_s: f64,
    /// Switches so far, either way.
    pub switches: u64,
}

/// The rule and its state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LateSampleMonitor {
    rule: FallbackRule,
    state: MonitorState,
}

impl LateSampleMonitor {
    pub fn new(rule: FallbackRule) -> Self {
        Self {
            rule,
            state: MonitorState::default(),
        }
    }

    pub fn rule(&self) -> &FallbackRule {
        &self.rule
    }

    pub fn state(&self) -> MonitorState {
        self.state
    }

    pub fn restore(&mut self, state: MonitorState) {
        self.state = state;
    }

    /// A sample stepped at plant time `t_s`, `missed_periods` ticks after the one
    /// before it was due: the law now in force, and whether it just changed.
    pub fn observe(&mut self, missed_periods: u64, t_s: f64) -> (LawInForce, bool) {
        let rule = &self.rule;
        // At most `max_counted_periods` (a u32), so the cast is exact.
        let counted = missed_periods.min(u64::from(rule.max_counted_periods)) as u32;
        let alpha = 1.0 / f64::from(rule.smoothing_samples.max(1));
        let s = &mut self.state;
        s.missed_per_sample += alpha * (f64::from(counted) - s.missed_per_sample);
        let change = f64::from(counted.abs_diff(s.last_missed_periods));
        s.last_missed_periods = counted;
        s.gap_change_per_sample += alpha * (change - s.gap_change_per_sample);
        if s.missed_per_sample > rule.enter_missed_per_sample {
            s.samples_missed = true;
        } else if s.missed_per_sample < rule.leave_missed_per_sample {
            s.samples_missed = false;
        }
        let next = match s.law {
            LawInForce::Nominal
                if s.missed_per_sample > rule.enter_missed_per_sample
                    && s.gap_change_per_sample > rule.enter_gap_change_per_sample =>
            {
                LawInForce::Fallback
            }
            // A leave threshold of 0 never ends it on the gaps' regularity.
            LawInForce::Fallback
                if (s.missed_per_sample < rule.leave_missed_per_sample
                    || s.gap_change_per_sample < rule.leave_gap_change_per_sample)
                    && t_s - s.switched_at_s >= rule.hold_s =>
            {
                LawInForce::Nominal
            }
            law => law,
        };
        let switched = next != s.law;
        if switched {
            s.law = next;
            s.switched_at_s = t_s;
            s.switches += 1;
        }
        (next, switched)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn rule() -> FallbackRule {
        FallbackRule::from_config(&LateSampleFallbackConfig::with_q1(50.0), 5).unwrap()
    }

    /// Steps `n` samples of gap pattern `missed` from tick `tick`, returning the switches
    /// as (tick, law).
    fn feed(
        m: &mut LateSampleMonitor,
        tick: &mut u64,
        n: usize,
        missed: impl Fn(usize) -> u64,
    ) -> Vec<(u64, LawInForce)> {
        let mut switches = Vec::new();
        for i in 0..n {
            let gap = missed(i);
            *tick += gap + 1;
            let (law, switched) = m.observe(gap, *tick as f64 * 1e-3);
            if switched {
                switches.push((*tick, law));
            }
        }
        switches
    }

    #[test]
    fn fresh_samples_never_switch() {
        let mut m = LateSampleMonitor::new(rule());
        let mut tick = 0;
        assert!(feed(&mut m, &mut tick, 100_000, |_| 0).is_empty());
        assert_eq!(m.state().missed_per_sample, 0.0);
    }

    /// Bunched samples: gaps of 0 and 2 periods in turn (1 missed per sample on
    /// average, the gap changing by 2 each time).
    fn bunched(i: usize) -> u64 {
        if i.is_multiple_of(2) { 0 } else { 2 }
    }

    #[test]
    fn bunched_samples_enter_the_fallback_and_fresh_ones_leave_it_after_the_hold() {
        let mut m = LateSampleMonitor::new(rule());
        let mut tick = 1000;
        let entered = feed(&mut m, &mut tick, 2000, bunched);
        assert_eq!(entered.len(), 1);
        let (at, law) = entered[0];
        assert_eq!(law, LawInForce::Fallback);
        // 0.15 of 1.0 in an average over 100 samples: after about 17 samples (2 ticks a
        // sample), the gap change's mean past 0.15 long before.
        assert!(
            (1000 + 2 * 15..=1000 + 2 * 20).contains(&at),
            "entered at tick {at}"
        );
        let s = m.state();
        assert!((s.missed_per_sample - 1.0).abs() < 0.02, "{s:?}");
        assert!((s.gap_change_per_sample - 2.0).abs() < 0.02, "{s:?}");
        assert!(s.samples_missed);
        // Fresh again: the mean falls under 0.03 within about 350 samples, but the law
        // stays at least a second after it was entered; it was entered about 4 s ago.
        let left = feed(&mut m, &mut tick, 2000, |_| 0);
        assert_eq!(left.len(), 1);
        assert_eq!(left[0].1, LawInForce::Nominal);
        assert!((5000 + 330..=5000 + 370).contains(&left[0].0), "{left:?}");
        assert_eq!(m.state().switches, 2);
        assert!(!m.state().samples_missed);
    }

    /// Regular gaps (every `k`-th sample) are missed samples, which the state says, but
    /// not a reason for the fallback law: the design holds them better.
    #[test]
    fn regular_gaps_mark_samples_missed_but_never_fall_back() {
        for k in 2..=5u64 {
            let mut m = LateSampleMonitor::new(rule());
            let mut tick = 0;
            assert!(feed(&mut m, &mut tick, 5000, |_| k - 1).is_empty(), "k {k}");
            let s = m.state();
            assert!(s.samples_missed, "k {k}: {s:?}");
            assert!((s.missed_per_sample - (k - 1) as f64).abs() < 1e-6);
            assert!(s.gap_change_per_sample < 1e-6, "k {k}: {s:?}");
            assert!(feed(&mut m, &mut tick, 2000, |_| 0).is_empty());
            assert!(!m.state().samples_missed);
        }
    }

    /// With both gap-change thresholds at 0 (the deflection filter's rule) any missed
    /// samples fall back, regular or not, and only fresh ones return.
    #[test]
    fn zero_gap_change_thresholds_fall_back_on_regular_gaps_too() {
        let mut r = rule();
        r.enter_gap_change_per_sample = 0.0;
        r.leave_gap_change_per_sample = 0.0;
        let mut m = LateSampleMonitor::new(r);
        let mut tick = 0;
        let entered = feed(&mut m, &mut tick, 2000, |_| 3);
        assert_eq!(entered.len(), 1);
        assert_eq!(entered[0].1, LawInForce::Fallback);
        let left = feed(&mut m, &mut tick, 3000, |_| 0);
        assert_eq!(left.len(), 1);
        assert_eq!(left[0].1, LawInForce::Nominal);
    }

    #[test]
    fn the_fallback_is_held_for_hold_s_even_when_the_gaps_end_at_once() {
        let mut m = LateSampleMonitor::new(rule());
        let mut tick = 0;
        // A burst of long, varying gaps (counted up to 5 each): in quickly.
        let entered = feed(&mut m, &mut tick, 6, |i| if i % 2 == 0 { 40 } else { 1 });
        assert_eq!(entered.len(), 1, "{entered:?}");
        let t_in = entered[0].0;
        let left = feed(&mut m, &mut tick, 3000, |_| 0);
        assert_eq!(left.len(), 1);
        assert!(
            left[0].0 >= t_in + 1000,
            "left at {} after entering at {t_in}",
            left[0].0
        );
    }

    proptest! {
        /// Whatever the gaps: the mean stays within [0, max counted], the switches
        /// alternate, and the fallback is never left within `hold_s` of entering it.
        #[test]
        fn switches_alternate_and_respect_the_hold(gaps in prop::collection::vec(0u64..12, 1..3000)) {
            let mut m = LateSampleMonitor::new(rule());
            let mut tick = 0u64;
            let mut last: Option<(u64, LawInForce)> = None;
            for gap in gaps {
                tick += gap + 1;
                let (law, switched) = m.observe(gap, tick as f64 * 1e-3);
                let s = m.state();
                prop_assert!((0.0..=5.0).contains(&s.missed_per_sample));
                prop_assert_eq!(s.law, law);
                if switched {
                    if let Some((at, was)) = last {
                        prop_assert_ne!(was, law);
                        if law == LawInForce::Nominal {
                            prop_assert!(tick - at >= 1000);
                        }
                    } else {
                        prop_assert_eq!(law, LawInForce::Fallback);
                    }
                    last = Some((tick, law));
                }
            }
        }
    }
}
