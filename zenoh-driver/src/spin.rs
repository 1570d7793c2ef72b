//! How a real-time driver waits for a deadline: it sleeps until `margin` before it, then
//! spins. A sleep on a virtual machine overshoots by tens to hundreds of microseconds, so
//! the margin follows the overshoot actually seen ([`SpinMargin`]): a decaying maximum
//! plus a small guard, bounded so that a quiet machine spins little (CPU stays
//! reasonable) and a noisy one spins enough to start each step on time. Pure arithmetic:
//! the clock is the driver's.

/// The adaptive sleep margin of the real-time loop (module documentation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpinMargin {
    /// Decaying maximum of the sleep overshoot seen, nanoseconds.
    overshoot_ns: f64,
    min_ns: u64,
    max_ns: u64,
    guard_ns: u64,
    decay_per_sample: f64,
}

impl Default for SpinMargin {
    /// 50 us to 200 us with a 20 us guard, forgetting an outlier with a time constant of
    /// about 2000 sleeps (2 s at 1 kHz), so one bad wake-up does not make the loop spin
    /// for long, while a machine that is noisy keeps its margin.
    fn default() -> Self {
        Self::new(50_000, 200_000, 20_000, 2000.0)
    }
}

impl SpinMargin {
    /// The default margin with its upper bound at `max_ns` (the lower bound follows it
    /// down, so `0` never spins).
    pub fn with_max_ns(max_ns: u64) -> Self {
        let default = Self::default();
        Self::new(default.min_ns.min(max_ns), max_ns, default.guard_ns, 2000.0)
    }

    /// A margin between `min_ns` and `max_ns`, `guard_ns` above the decaying maximum of
    /// the overshoot, which decays by `1 - 1/time_constant_samples` per sample.
    pub fn new(min_ns: u64, max_ns: u64, guard_ns: u64, time_constant_samples: f64) -> Self {
        Self {
            overshoot_ns: 0.0,
            min_ns: min_ns.min(max_ns),
            max_ns,
            guard_ns,
            decay_per_sample: 1.0 - 1.0 / time_constant_samples.max(1.0),
        }
    }

    /// How long before a deadline to stop sleeping.
    pub fn margin_ns(&self) -> u64 {
        let wanted = self.overshoot_ns as u64 + self.guard_ns;
        wanted.clamp(self.min_ns, self.max_ns)
    }

    /// One sleep's overshoot: how long after the requested wake-up time it returned.
    pub fn record_overshoot_ns(&mut self, overshoot_ns: u64) {
        self.overshoot_ns = (self.overshoot_ns * self.decay_per_sample).max(overshoot_ns as f64);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn margin_tracks_overshoot_within_bounds_and_decays() {
        let mut m = SpinMargin::new(50_000, 400_000, 20_000, 10.0);
        assert_eq!(m.margin_ns(), 50_000);
        m.record_overshoot_ns(100_000);
        assert_eq!(m.margin_ns(), 120_000);
        m.record_overshoot_ns(10_000_000);
        assert_eq!(m.margin_ns(), 400_000);
        for _ in 0..200 {
            m.record_overshoot_ns(5_000);
        }
        assert_eq!(m.margin_ns(), 50_000);
        let mut never = SpinMargin::with_max_ns(0);
        never.record_overshoot_ns(1_000_000);
        assert_eq!(never.margin_ns(), 0);
    }
}
