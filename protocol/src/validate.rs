//! Checks on physical values shared by every loader and constructor, so every rejection
//! reads the same way: the field, the value and what was expected.

use thiserror::Error;

/// A physical value that was rejected, with the field it came from.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("{field} = {value}: {reason}")]
pub struct ValueError {
    /// Name of the field as the user wrote it (config key or CLI flag).
    pub field: String,
    /// The rejected value.
    pub value: f64,
    /// What was expected instead.
    pub reason: &'static str,
}

impl ValueError {
    pub fn new(field: impl Into<String>, value: f64, reason: &'static str) -> Self {
        Self {
            field: field.into(),
            value,
            reason,
        }
    }
}

/// Finite and strictly positive (inertias, stiffness, variances, weights, periods).
pub fn positive(field: &str, value: f64) -> Result<f64, ValueError> {
    if value.is_finite() && value > 0.0 {
        Ok(value)
    } else {
        Err(ValueError::new(field, value, "must be finite and > 0"))
    }
}

/// Finite and not negative (damping, friction levels).
pub fn non_negative(field: &str, value: f64) -> Result<f64, ValueError> {
    if value.is_finite() && value >= 0.0 {
        Ok(value)
    } else {
        Err(ValueError::new(field, value, "must be finite and >= 0"))
    }
}

/// Finite, any sign.
pub fn finite(field: &str, value: f64) -> Result<f64, ValueError> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(ValueError::new(field, value, "must be finite"))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn rejections_name_field_and_value() {
        let e = positive("jm_kg_m2", -2.5).unwrap_err();
        assert_eq!(e.to_string(), "jm_kg_m2 = -2.5: must be finite and > 0");
        assert!(positive("k", f64::NAN).is_err());
        assert!(positive("k", f64::INFINITY).is_err());
        assert!(positive("k", 0.0).is_err());
        assert_eq!(non_negative("c", 0.0), Ok(0.0));
        assert!(non_negative("c", -1e-9).is_err());
        assert!(finite("x", f64::NEG_INFINITY).is_err());
        assert_eq!(finite("x", -3.0), Ok(-3.0));
    }
}
