//! Loop timing statistics of the agent: how regularly sensor samples arrive, on the
//! agent's own clock, as reported in [`protocol::LoopTiming`].
//!
//! Jitter is `|arrival interval - nominal period|`. Its distribution is kept in two
//! fixed-size histograms of [`WINDOW_SAMPLES`] intervals each (the current window and the
//! one before), so the reported p99 and max cover the last 1 to 2 windows, and recording
//! an interval never allocates. Bins are 1 us wide up to 1 ms and 100 us wide up to
//! 100 ms; anything longer lands in an overflow bin (whose exact maximum is still kept).

use protocol::LoopTiming;

/// Intervals per histogram window (1 s at 1 kHz).
pub const WINDOW_SAMPLES: u32 = 1000;

const FINE_BINS: usize = 1000; // 0 .. 1000 us, 1 us each
const COARSE_WIDTH_US: f64 = 100.0;
const COARSE_BINS: usize = 990; // 1000 .. 100_000 us, 100 us each
const BINS: usize = FINE_BINS + COARSE_BINS + 1; // + overflow

fn bin_of(jitter_us: f64) -> usize {
    if jitter_us < FINE_BINS as f64 {
        // jitter_us >= 0 and finite here, so the cast truncates as intended.
        jitter_us as usize
    } else {
        let coarse = ((jitter_us - FINE_BINS as f64) / COARSE_WIDTH_US) as usize;
        FINE_BINS + coarse.min(COARSE_BINS)
    }
}

/// Upper edge of a bin, us (the value reported for a percentile falling in it, so the
/// report never understates the jitter).
fn upper_edge_us(bin: usize) -> f64 {
    if bin < FINE_BINS {
        (bin + 1) as f64
    } else {
        FINE_BINS as f64 + (bin - FINE_BINS + 1) as f64 * COARSE_WIDTH_US
    }
}

#[derive(Debug, Clone)]
struct Window {
    counts: [u32; BINS],
    total: u32,
    max_us: f64,
}

impl Window {
    const fn new() -> Self {
        Self {
            counts: [0; BINS],
            total: 0,
            max_us: 0.0,
        }
    }

    fn clear(&mut self) {
        self.counts = [0; BINS];
        self.total = 0;
        self.max_us = 0.0;
    }
}

/// Arrival statistics of the sensor samples.
#[derive(Debug, Clone)]
pub struct TimingStats {
    period_ns: u64,
    windows: [Window; 2],
    current: usize,
    late_count: u64,
    missed_count: u64,
}

impl TimingStats {
    pub fn new(period_s: f64) -> Self {
        Self {
            period_ns: (period_s * 1e9).round() as u64,
            windows: [Window::new(), Window::new()],
            current: 0,
            late_count: 0,
            missed_count: 0,
        }
    }

    /// Records the wall-clock interval between two consecutive sample arrivals. An
    /// interval longer than 1.5 periods counts as late.
    pub fn record_interval(&mut self, interval_ns: u64) {
        if interval_ns.saturating_mul(2) > self.period_ns.saturating_mul(3) {
            self.late_count += 1;
        }
        let jitter_us = interval_ns.abs_diff(self.period_ns) as f64 * 1e-3;
        let window = &mut self.windows[self.current];
        if window.total >= WINDOW_SAMPLES {
            // Start a new window; the one just finished stays in the report.
            self.current ^= 1;
            self.windows[self.current].clear();
        }
        let window = &mut self.windows[self.current];
        window.counts[bin_of(jitter_us)] += 1;
        window.total += 1;
        if jitter_us > window.max_us {
            window.max_us = jitter_us;
        }
    }

    /// Records samples that never arrived (a gap in the plant's ticks).
    pub fn record_missed(&mut self, count: u64) {
        self.missed_count += count;
    }

    pub fn late_count(&self) -> u64 {
        self.late_count
    }

    pub fn missed_count(&self) -> u64 {
        self.missed_count
    }

    /// The statistics as the wire reports them.
    pub fn snapshot(&self) -> LoopTiming {
        let total: u32 = self.windows.iter().map(|w| w.total).sum();
        let max_us = self.windows.iter().map(|w| w.max_us).fold(0.0, f64::max);
        let p99_us = if total == 0 {
            0.0
        } else {
            // The smallest bin edge below which at least 99 % of the intervals lie.
            let needed = (u64::from(total) * 99).div_ceil(100);
            let mut seen = 0u64;
            let mut edge = 0.0;
            for bin in 0..BINS {
                seen +=
                    u64::from(self.windows[0].counts[bin]) + u64::from(self.windows[1].counts[bin]);
                if seen >= needed {
                    edge = upper_edge_us(bin);
                    break;
                }
            }
            // The overflow bin's edge means nothing; the exact maximum bounds it.
            edge.min(max_us.max(0.0)).max(0.0)
        };
        LoopTiming {
            period_jitter_p99_us: p99_us,
            period_jitter_max_us: max_us,
            late_count: self.late_count,
            missed_count: self.missed_count,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perfect_arrivals_have_no_jitter() {
        let mut t = TimingStats::new(1e-3);
        for _ in 0..50 {
            t.record_interval(1_000_000);
        }
        let s = t.snapshot();
        assert_eq!(s.period_jitter_max_us, 0.0);
        assert_eq!(s.period_jitter_p99_us, 0.0);
        assert_eq!(s.late_count, 0);
    }

    #[test]
    fn p99_ignores_the_rare_outlier_and_max_keeps_it() {
        let mut t = TimingStats::new(1e-3);
        for i in 0..1000u64 {
            // 10 us of jitter, one 5 ms outlier.
            let interval = if i == 500 { 6_000_000 } else { 1_010_000 };
            t.record_interval(interval);
        }
        let s = t.snapshot();
        assert!((s.period_jitter_max_us - 5000.0).abs() < 1e-6, "{s:?}");
        assert!(
            s.period_jitter_p99_us > 9.0 && s.period_jitter_p99_us <= 11.0,
            "{s:?}"
        );
        assert_eq!(s.late_count, 1);
    }

    #[test]
    fn old_windows_slide_out() {
        let mut t = TimingStats::new(1e-3);
        t.record_interval(50_000_000);
        for _ in 0..(2 * WINDOW_SAMPLES) {
            t.record_interval(1_000_000);
        }
        assert_eq!(t.snapshot().period_jitter_max_us, 0.0);
        // Late and missed are counts since start, not per window.
        t.record_missed(3);
        assert_eq!(t.snapshot().late_count, 1);
        assert_eq!(t.snapshot().missed_count, 3);
    }

    #[test]
    fn bins_cover_the_range_monotonically() {
        let mut last = 0;
        for us in [0.0, 0.5, 999.9, 1000.0, 1099.0, 1100.0, 99_999.0, 1e9] {
            let b = bin_of(us);
            assert!(b >= last && b < BINS);
            last = b;
        }
        assert_eq!(bin_of(1e9), BINS - 1);
    }
}
