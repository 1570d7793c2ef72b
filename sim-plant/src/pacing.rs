//! How long a run is: the duration in whole periods, and which limit ends it.

use crate::error::PlantError;
use crate::status::StopReason;

/// Steps to take: the duration rounded to whole periods, capped by `max_ticks`; and
/// which of the two limits ends the run.
pub fn planned_ticks(
    duration_s: f64,
    period_s: f64,
    max_ticks: Option<u64>,
) -> Result<(u64, StopReason), PlantError> {
    protocol::validate::positive("period_s", period_s)
        .map_err(|e| PlantError::value("--period", e))?;
    if !(duration_s.is_finite() && duration_s >= 0.0) {
        return Err(PlantError::value(
            "--duration",
            protocol::ValueError::new("duration_s", duration_s, "must be finite and >= 0"),
        ));
    }
    let ratio = duration_s / period_s;
    // Beyond u64 ticks the duration cannot be meant literally; refuse it rather than wrap.
    if ratio >= u64::MAX as f64 {
        return Err(PlantError::value(
            "--duration",
            protocol::ValueError::new("duration_s", duration_s, "is too many periods"),
        ));
    }
    let by_duration = ratio.round() as u64;
    Ok(match max_ticks {
        Some(max) if max < by_duration => (max, StopReason::MaxTicks),
        _ => (by_duration, StopReason::Duration),
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn ticks_follow_duration_or_max_ticks() {
        assert_eq!(
            planned_ticks(10.0, 1e-3, None).unwrap(),
            (10_000, StopReason::Duration)
        );
        // 0.3 / 0.1 is 2.9999999999999996 in floating point: rounded, not truncated.
        assert_eq!(
            planned_ticks(0.3, 0.1, None).unwrap(),
            (3, StopReason::Duration)
        );
        assert_eq!(
            planned_ticks(10.0, 1e-3, Some(200)).unwrap(),
            (200, StopReason::MaxTicks)
        );
        assert_eq!(
            planned_ticks(0.1, 1e-3, Some(200)).unwrap(),
            (100, StopReason::Duration)
        );
        assert!(planned_ticks(1.0, 0.0, None).is_err());
        assert!(planned_ticks(f64::NAN, 1e-3, None).is_err());
        assert!(planned_ticks(-1.0, 1e-3, None).is_err());
    }
}
