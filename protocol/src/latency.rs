//! A fixed-bucket latency histogram: constant memory, O(1) to record (the plant feeds it
//! once per motor command, an agent once per step, at 1 kHz per joint), percentiles on
//! demand for the status and summary.
//!
//! Buckets are 1 us wide below 1 ms, 10 us wide to 10 ms and 100 us wide to 100 ms, with
//! one overflow bucket above: the resolution stays at about 1% of the value where loop
//! latencies live (hundreds of microseconds: a Zenoh round trip on loopback alone takes
//! a few hundred) and the tail to 100 ms is still resolved. A percentile is reported as
//! the upper edge of its bucket (never flattering), capped at the largest value recorded;
//! the maximum is exact.

use serde::{Deserialize, Serialize};

const FINE_LIMIT_US: u64 = 1_000;
const MEDIUM_LIMIT_US: u64 = 10_000;
const COARSE_LIMIT_US: u64 = 100_000;
const MEDIUM_WIDTH_US: u64 = 10;
const COARSE_WIDTH_US: u64 = 100;
const FINE_BUCKETS: usize = FINE_LIMIT_US as usize;
const MEDIUM_BUCKETS: usize = ((MEDIUM_LIMIT_US - FINE_LIMIT_US) / MEDIUM_WIDTH_US) as usize;
const COARSE_BUCKETS: usize = ((COARSE_LIMIT_US - MEDIUM_LIMIT_US) / COARSE_WIDTH_US) as usize;
/// Every bucket, the overflow one last.
const BUCKETS: usize = FINE_BUCKETS + MEDIUM_BUCKETS + COARSE_BUCKETS + 1;

/// Bucket of a value in nanoseconds.
fn bucket_of(value_ns: u64) -> usize {
    let us = value_ns / 1_000;
    if us < FINE_LIMIT_US {
        us as usize
    } else if us < MEDIUM_LIMIT_US {
        FINE_BUCKETS + ((us - FINE_LIMIT_US) / MEDIUM_WIDTH_US) as usize
    } else if us < COARSE_LIMIT_US {
        FINE_BUCKETS + MEDIUM_BUCKETS + ((us - MEDIUM_LIMIT_US) / COARSE_WIDTH_US) as usize
    } else {
        BUCKETS - 1
    }
}

/// Upper edge of a bucket in microseconds (`None` for the overflow bucket).
fn bucket_upper_us(bucket: usize) -> Option<u64> {
    let b = bucket as u64;
    if bucket < FINE_BUCKETS {
        Some(b + 1)
    } else if bucket < FINE_BUCKETS + MEDIUM_BUCKETS {
        Some(FINE_LIMIT_US + (b - FINE_BUCKETS as u64 + 1) * MEDIUM_WIDTH_US)
    } else if bucket < BUCKETS - 1 {
        Some(MEDIUM_LIMIT_US + (b - (FINE_BUCKETS + MEDIUM_BUCKETS) as u64 + 1) * COARSE_WIDTH_US)
    } else {
        None
    }
}

/// The histogram (module documentation).
#[derive(Debug, Clone)]
pub struct LatencyHistogram {
    counts: Box<[u64]>,
    count: u64,
    sum_ns: u128,
    max_ns: u64,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self::new()
    }
}

/// Percentiles of a histogram, microseconds; `None` when nothing was recorded.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LatencySummary {
    pub count: u64,
    pub mean_us: Option<f64>,
    pub p50_us: Option<f64>,
    pub p99_us: Option<f64>,
    pub p999_us: Option<f64>,
    pub max_us: Option<f64>,
}

impl LatencyHistogram {
    pub fn new() -> Self {
        Self {
            counts: vec![0; BUCKETS].into_boxed_slice(),
            count: 0,
            sum_ns: 0,
            max_ns: 0,
        }
    }

    pub fn record_ns(&mut self, value_ns: u64) {
        self.counts[bucket_of(value_ns)] += 1;
        self.count += 1;
        self.sum_ns += u128::from(value_ns);
        self.max_ns = self.max_ns.max(value_ns);
    }

    pub fn count(&self) -> u64 {
        self.count
    }

    pub fn max_us(&self) -> Option<f64> {
        (self.count > 0).then(|| self.max_ns as f64 / 1e3)
    }

    pub fn mean_us(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum_ns as f64 / self.count as f64 / 1e3)
    }

    /// The value at or below which a fraction `quantile` (0..=1) of the records lie:
    /// the upper edge of the bucket holding the `ceil(quantile * count)`-th smallest
    /// record, capped at the maximum (the maximum itself in the overflow bucket).
    pub fn percentile_us(&self, quantile: f64) -> Option<f64> {
        if self.count == 0 || !(0.0..=1.0).contains(&quantile) {
            return None;
        }
        // At least the first record, so p0 is the smallest bucket, not "nothing"; the
        // small slack keeps `0.999 * 1000` (which may round up past 999) at rank 999.
        let rank = ((quantile * self.count as f64 - 1e-9).ceil() as u64).clamp(1, self.count);
        let mut seen = 0;
        let max_us = self.max_ns as f64 / 1e3;
        for (bucket, &n) in self.counts.iter().enumerate() {
            seen += n;
            if seen >= rank {
                return Some(match bucket_upper_us(bucket) {
                    Some(upper_us) => (upper_us as f64).min(max_us),
                    None => max_us,
                });
            }
        }
        Some(max_us)
    }

    pub fn summary(&self) -> LatencySummary {
        LatencySummary {
            count: self.count,
            mean_us: self.mean_us(),
            p50_us: self.percentile_us(0.50),
            p99_us: self.percentile_us(0.99),
            p999_us: self.percentile_us(0.999),
            max_us: self.max_us(),
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn empty_histogram_has_no_percentiles() {
        let h = LatencyHistogram::new();
        assert_eq!(h.percentile_us(0.5), None);
        assert_eq!(h.summary().max_us, None);
        assert_eq!(h.summary().count, 0);
    }

    #[test]
    fn percentiles_of_a_uniform_ramp() {
        // 1000 records at 1, 2, ..., 1000 us (+ 0.5 us, inside each 1 us bucket).
        let mut h = LatencyHistogram::new();
        for us in 1..=1000u64 {
            h.record_ns(us * 1_000 + 500);
        }
        // The 500th record is 500.5 us, in bucket [500, 501): reported as 501.
        assert_eq!(h.percentile_us(0.5), Some(501.0));
        assert_eq!(h.percentile_us(0.99), Some(991.0));
        // The 999th record, 999.5 us, sits in the fine bucket [999, 1000).
        assert_eq!(h.percentile_us(0.999), Some(1000.0));
        // The top record (1000.5 us) is in the 10 us bucket [1000, 1010): capped at max.
        assert_eq!(h.percentile_us(1.0), Some(1000.5));
        assert_eq!(h.max_us(), Some(1000.5));
        let mean = h.mean_us().unwrap();
        assert!((mean - 501.0).abs() < 1e-9, "{mean}");
    }

    #[test]
    fn percentiles_are_monotonic_and_bound_the_tail() {
        let mut h = LatencyHistogram::new();
        // 990 fast records, 9 slow ones, one very slow (overflow).
        for _ in 0..990 {
            h.record_ns(200_000);
        }
        for _ in 0..9 {
            h.record_ns(5_432_000);
        }
        h.record_ns(250_000_000);
        let s = h.summary();
        assert_eq!(s.p50_us, Some(201.0));
        assert_eq!(s.p99_us, Some(201.0));
        // 5432 us lies in the 10 us bucket [5430, 5440).
        assert_eq!(s.p999_us, Some(5440.0));
        assert_eq!(s.max_us, Some(250_000.0));
        assert_eq!(h.percentile_us(1.0), Some(250_000.0));
        assert!(s.p50_us <= s.p99_us && s.p99_us <= s.p999_us && s.p999_us <= s.max_us);
    }

    #[test]
    fn bucket_edges_cover_the_range_without_gaps() {
        let mut previous = 0;
        for bucket in 0..BUCKETS - 1 {
            let upper = bucket_upper_us(bucket).unwrap();
            assert!(upper > previous);
            // A value just below the edge is in this bucket, the edge itself in the next.
            assert_eq!(bucket_of(upper * 1_000 - 1), bucket);
            assert_eq!(bucket_of(upper * 1_000), bucket + 1);
            previous = upper;
        }
        assert_eq!(previous, COARSE_LIMIT_US);
        assert_eq!(bucket_upper_us(BUCKETS - 1), None);
    }
}
