//! Local setpoint profiles: `tau_s^D(t)` and its derivative as functions of time, for
//! commissioning a joint without a supervisor and for the paper's scenarios
//! (`20 sin(0.4 pi t)` Nm). Parsed from a short text form so the same profile can be given
//! to the agent process and to the scenarios' agents.

use std::f64::consts::PI;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// A desired sensor torque as a function of time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum SetpointProfile {
    /// `tau_s^D = value`.
    Constant { value_nm: f64 },
    /// `tau_s^D = offset + amplitude sin(2 pi f t)`.
    Sine {
        amplitude_nm: f64,
        frequency_hz: f64,
        offset_nm: f64,
    },
    /// `tau_s^D = 0` before `at_s`, `value` after.
    Step { value_nm: f64, at_s: f64 },
}

impl SetpointProfile {
    /// The paper's Fig. 7 and Fig. 8 setpoint: `20 sin(0.4 pi t)` Nm.
    pub const PAPER: SetpointProfile = SetpointProfile::Sine {
        amplitude_nm: 20.0,
        frequency_hz: 0.2,
        offset_nm: 0.0,
    };

    pub fn value_nm(&self, time_s: f64) -> f64 {
        match *self {
            SetpointProfile::Constant { value_nm } => value_nm,
            SetpointProfile::Sine {
                amplitude_nm,
                frequency_hz,
                offset_nm,
            } => offset_nm + amplitude_nm * (2.0 * PI * frequency_hz * time_s).sin(),
            SetpointProfile::Step { value_nm, at_s } => {
                if time_s >= at_s {
                    value_nm
                } else {
                    0.0
                }
            }
        }
    }

    /// The derivative, where the profile is smooth (zero at a step).
    pub fn rate_nm_per_s(&self, time_s: f64) -> f64 {
        match *self {
            SetpointProfile::Constant { .. } | SetpointProfile::Step { .. } => 0.0,
            SetpointProfile::Sine {
                amplitude_nm,
                frequency_hz,
                ..
            } => {
                let w = 2.0 * PI * frequency_hz;
                amplitude_nm * w * (w * time_s).cos()
            }
        }
    }
}

/// Text form: `const:VALUE`, `sine:AMPLITUDE:FREQ_HZ[:OFFSET]`, `step:VALUE:AT_S`, or
/// `paper` for `sine:20:0.2`.
impl FromStr for SetpointProfile {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let parts: Vec<&str> = s.split(':').collect();
        let num = |i: usize, what: &str| -> Result<f64, String> {
            let text = parts
                .get(i)
                .ok_or_else(|| format!("setpoint {s:?}: missing {what}"))?;
            let v: f64 = text
                .parse()
                .map_err(|_| format!("setpoint {s:?}: {what} {text:?} is not a number"))?;
            if v.is_finite() {
                Ok(v)
            } else {
                Err(format!("setpoint {s:?}: {what} must be finite"))
            }
        };
        let expect_len = |n: std::ops::RangeInclusive<usize>| {
            if n.contains(&parts.len()) {
                Ok(())
            } else {
                Err(format!("setpoint {s:?}: wrong number of fields"))
            }
        };
        match parts[0] {
            "paper" => {
                expect_len(1..=1)?;
                Ok(Self::PAPER)
            }
            "const" => {
                expect_len(2..=2)?;
                Ok(Self::Constant {
                    value_nm: num(1, "value")?,
                })
            }
            "sine" => {
                expect_len(3..=4)?;
                let frequency_hz = num(2, "frequency")?;
                if frequency_hz < 0.0 {
                    return Err(format!("setpoint {s:?}: frequency must be >= 0"));
                }
                Ok(Self::Sine {
                    amplitude_nm: num(1, "amplitude")?,
                    frequency_hz,
                    offset_nm: if parts.len() == 4 {
                        num(3, "offset")?
                    } else {
                        0.0
                    },
                })
            }
            "step" => {
                expect_len(3..=3)?;
                Ok(Self::Step {
                    value_nm: num(1, "value")?,
                    at_s: num(2, "time")?,
                })
            }
            other => Err(format!(
                "setpoint {s:?}: unknown profile {other:?} (known: paper, const, sine, step)"
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_text_forms() {
        assert_eq!(
            "paper".parse::<SetpointProfile>(),
            Ok(SetpointProfile::PAPER)
        );
        assert_eq!(
            "sine:20:0.2".parse::<SetpointProfile>(),
            Ok(SetpointProfile::PAPER)
        );
        assert_eq!(
            "const:-3.5".parse::<SetpointProfile>(),
            Ok(SetpointProfile::Constant { value_nm: -3.5 })
        );
        assert!("step:5:1".parse::<SetpointProfile>().is_ok());
        for bad in [
            "",
            "sine",
            "sine:1",
            "sine:a:1",
            "const:nan",
            "ramp:1",
            "const:1:2",
            "sine:1:-2",
        ] {
            assert!(bad.parse::<SetpointProfile>().is_err(), "{bad}");
        }
    }

    #[test]
    fn rate_is_the_derivative() {
        let p = SetpointProfile::PAPER;
        for t in [0.0, 0.3, 1.7, 4.2] {
            let h = 1e-6;
            let fd = (p.value_nm(t + h) - p.value_nm(t - h)) / (2.0 * h);
            assert!((fd - p.rate_nm_per_s(t)).abs() < 1e-5);
        }
    }
}
