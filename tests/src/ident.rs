//! Identification of the flexible joint from a chirp (the paper's Fig. 5): the frequency
//! response `tau_s / tau_m` estimated from sampled data, its resonance, the damping by the
//! half-power bandwidth and the stiffness from the frequency.
//!
//! Pure functions over sample vectors, so the same code runs on the simulated joint and on
//! a recording from hardware (a CSV of `tau_m`, `tau_s`, see [`read_csv`]). The estimator is
//! Welch's H1 (`sum Y U* / sum |U|^2` over Hann-windowed, half-overlapping segments), which
//! is unbiased by noise on the output; the DFT is evaluated directly at the requested
//! frequencies, so the grid can be as fine around the resonance as the record allows.

use std::f64::consts::{PI, TAU};

use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum IdentError {
    #[error("identification needs at least {needed} samples, got {got}")]
    TooShort { needed: usize, got: usize },
    #[error("the input and output records differ in length ({u} and {y} samples)")]
    LengthMismatch { u: usize, y: usize },
    #[error("{what} must be positive and finite, got {value}")]
    NotPositive { what: &'static str, value: f64 },
    #[error("sample {index}: {what} is not finite")]
    NotFinite { index: usize, what: &'static str },
    #[error("no resonance peak inside {lo_hz}-{hi_hz} Hz (the maximum is at an edge)")]
    NoPeak { lo_hz: f64, hi_hz: f64 },
    #[error("the half-power points of the peak at {peak_hz:.2} Hz are outside the analysed band")]
    NoHalfPower { peak_hz: f64 },
    #[error("CSV line {line}: {reason}")]
    Csv { line: usize, reason: String },
}

/// A linear chirp `amplitude * sin(2 pi (f0 t + (f1 - f0) t^2 / (2 T)))` from `f0_hz` to
/// `f1_hz` over `duration_s`, with a raised-cosine fade of `fade_s` at both ends so the
/// drive is not kicked.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Chirp {
    pub amplitude_nm: f64,
    pub f0_hz: f64,
    pub f1_hz: f64,
    pub duration_s: f64,
    pub fade_s: f64,
}

impl Chirp {
    pub fn value_nm(&self, time_s: f64) -> f64 {
        if !(0.0..=self.duration_s).contains(&time_s) {
            return 0.0;
        }
        let phase = TAU
            * (self.f0_hz * time_s
                + (self.f1_hz - self.f0_hz) * time_s * time_s / (2.0 * self.duration_s));
        let edge = time_s.min(self.duration_s - time_s);
        let fade = if self.fade_s > 0.0 && edge < self.fade_s {
            0.5 * (1.0 - (PI * edge / self.fade_s).cos())
        } else {
            1.0
        };
        self.amplitude_nm * fade * phase.sin()
    }
}

/// One point of an estimated frequency response.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FrfPoint {
    pub frequency_hz: f64,
    pub magnitude: f64,
    pub phase_rad: f64,
    /// Magnitude-squared coherence (1: the output is all explained by the input).
    pub coherence: f64,
}

/// The window applied to each segment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Window {
    /// For segments cut out of a longer excitation.
    Hann,
    /// For one segment holding a whole transient experiment (a chirp that starts and ends
    /// at rest): no leakage to correct, and no resolution lost.
    Rectangular,
}

/// Welch H1 estimate of `y / u` at `frequencies_hz`, with segments of `segment_len`
/// samples (50% overlap).
pub fn frf_h1(
    u: &[f64],
    y: &[f64],
    period_s: f64,
    frequencies_hz: &[f64],
    segment_len: usize,
    window: Window,
) -> Result<Vec<FrfPoint>, IdentError> {
    if u.len() != y.len() {
        return Err(IdentError::LengthMismatch {
            u: u.len(),
            y: y.len(),
        });
    }
    if !(period_s.is_finite() && period_s > 0.0) {
        return Err(IdentError::NotPositive {
            what: "sample period",
            value: period_s,
        });
    }
    let seg = segment_len.max(16);
    if u.len() < seg {
        return Err(IdentError::TooShort {
            needed: seg,
            got: u.len(),
        });
    }
    for (i, (a, b)) in u.iter().zip(y).enumerate() {
        if !a.is_finite() {
            return Err(IdentError::NotFinite {
                index: i,
                what: "tau_m",
            });
        }
        if !b.is_finite() {
            return Err(IdentError::NotFinite {
                index: i,
                what: "tau_s",
            });
        }
    }
    let window: Vec<f64> = (0..seg)
        .map(|n| match window {
            Window::Hann => 0.5 * (1.0 - (TAU * n as f64 / seg as f64).cos()),
            Window::Rectangular => 1.0,
        })
        .collect();
    let hop = seg / 2;
    let starts: Vec<usize> = (0..)
        .map(|k| k * hop)
        .take_while(|s| s + seg <= u.len())
        .collect();
    let mut out = Vec::with_capacity(frequencies_hz.len());
    for &f in frequencies_hz {
        let w = TAU * f * period_s;
        let (mut suy_re, mut suy_im, mut suu, mut syy) = (0.0, 0.0, 0.0, 0.0);
        for &s in &starts {
            // DFT of the windowed segment at one frequency, by a rotating phasor.
            let (mut ur, mut ui, mut yr, mut yi) = (0.0, 0.0, 0.0, 0.0);
            let (step_c, step_s) = (w.cos(), -w.sin());
            let (mut c, mut sn) = (1.0, 0.0);
            for n in 0..seg {
                let wu = window[n] * u[s + n];
                let wy = window[n] * y[s + n];
                ur += wu * c;
                ui += wu * sn;
                yr += wy * c;
                yi += wy * sn;
                let c2 = c * step_c - sn * step_s;
                sn = c * step_s + sn * step_c;
                c = c2;
            }
            // Y U*
            suy_re += yr * ur + yi * ui;
            suy_im += yi * ur - yr * ui;
            suu += ur * ur + ui * ui;
            syy += yr * yr + yi * yi;
        }
        let (h_re, h_im) = if suu > 0.0 {
            (suy_re / suu, suy_im / suu)
        } else {
            (f64::NAN, f64::NAN)
        };
        let coherence = if suu > 0.0 && syy > 0.0 {
            (suy_re * suy_re + suy_im * suy_im) / (suu * syy)
        } else {
            0.0
        };
        out.push(FrfPoint {
            frequency_hz: f,
            magnitude: h_re.hypot(h_im),
            phase_rad: h_im.atan2(h_re),
            coherence,
        });
    }
    Ok(out)
}

/// `n` frequencies evenly spaced over `[lo_hz, hi_hz]`.
pub fn linear_grid(lo_hz: f64, hi_hz: f64, n: usize) -> Vec<f64> {
    let n = n.max(2);
    (0..n)
        .map(|i| lo_hz + (hi_hz - lo_hz) * i as f64 / (n - 1) as f64)
        .collect()
}

/// What the resonance of `tau_s / tau_m` tells about the joint.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Identification {
    /// Frequency of the magnitude peak.
    pub peak_frequency_hz: f64,
    /// Width between the two half-power (-3 dB) points.
    pub half_power_bandwidth_hz: f64,
    pub damping_ratio: f64,
    /// Undamped natural frequency, `f_peak / sqrt(1 - 2 zeta^2)`.
    pub natural_frequency_hz: f64,
    /// `c = J * 2 pi * bandwidth` (the half-power width of `s^2 + (c/J) s + k/J` is `c/J`).
    pub c_nms_per_rad: f64,
    /// `k = J (2 pi f_n)^2`.
    pub k_nm_per_rad: f64,
    /// The effective inertia `Jm Jl / (Jm + Jl)` the two figures were scaled by.
    pub j_eff_kg_m2: f64,
}

/// Crossing of `level` between two grid points, linearly interpolated.
fn crossing(a: &FrfPoint, b: &FrfPoint, level: f64) -> f64 {
    let t = (level - a.magnitude) / (b.magnitude - a.magnitude);
    a.frequency_hz + t * (b.frequency_hz - a.frequency_hz)
}

/// Resonance, half-power damping and stiffness from a response estimated on a fine grid.
pub fn identify(frf: &[FrfPoint], j_eff_kg_m2: f64) -> Result<Identification, IdentError> {
    if !(j_eff_kg_m2.is_finite() && j_eff_kg_m2 > 0.0) {
        return Err(IdentError::NotPositive {
            what: "effective inertia",
            value: j_eff_kg_m2,
        });
    }
    if frf.len() < 5 {
        return Err(IdentError::TooShort {
            needed: 5,
            got: frf.len(),
        });
    }
    let (lo_hz, hi_hz) = (frf[0].frequency_hz, frf[frf.len() - 1].frequency_hz);
    let (ipk, _) = frf
        .iter()
        .enumerate()
        .filter(|(_, p)| p.magnitude.is_finite())
        .max_by(|a, b| a.1.magnitude.total_cmp(&b.1.magnitude))
        .ok_or(IdentError::NoPeak { lo_hz, hi_hz })?;
    if ipk == 0 || ipk == frf.len() - 1 {
        return Err(IdentError::NoPeak { lo_hz, hi_hz });
    }
    // Parabolic refinement of the peak on the three points around it.
    let (p0, p1, p2) = (&frf[ipk - 1], &frf[ipk], &frf[ipk + 1]);
    let denom = p0.magnitude - 2.0 * p1.magnitude + p2.magnitude;
    let offset = if denom.abs() > 0.0 {
        0.5 * (p0.magnitude - p2.magnitude) / denom
    } else {
        0.0
    };
    let df = p2.frequency_hz - p1.frequency_hz;
    let peak_hz = p1.frequency_hz + offset * df;
    let peak_mag = p1.magnitude - 0.25 * (p0.magnitude - p2.magnitude) * offset;
    let level = peak_mag / 2f64.sqrt();
    let lower = (1..=ipk)
        .rev()
        .find(|&i| frf[i - 1].magnitude < level)
        .map(|i| crossing(&frf[i - 1], &frf[i], level))
        .ok_or(IdentError::NoHalfPower { peak_hz })?;
    let upper = (ipk..frf.len() - 1)
        .find(|&i| frf[i + 1].magnitude < level)
        .map(|i| crossing(&frf[i], &frf[i + 1], level))
        .ok_or(IdentError::NoHalfPower { peak_hz })?;
    let bandwidth_hz = upper - lower;
    // For the light damping of a joint, bandwidth = 2 zeta f_n to first order.
    let zeta_guess = bandwidth_hz / (2.0 * peak_hz);
    let natural_hz = peak_hz / (1.0 - 2.0 * zeta_guess * zeta_guess).max(1e-6).sqrt();
    let damping_ratio = bandwidth_hz / (2.0 * natural_hz);
    Ok(Identification {
        peak_frequency_hz: peak_hz,
        half_power_bandwidth_hz: bandwidth_hz,
        damping_ratio,
        natural_frequency_hz: natural_hz,
        c_nms_per_rad: j_eff_kg_m2 * TAU * bandwidth_hz,
        k_nm_per_rad: j_eff_kg_m2 * (TAU * natural_hz).powi(2),
        j_eff_kg_m2,
    })
}

/// A recording: the commanded motor torque and the measured sensor torque.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    pub period_s: f64,
    pub tau_m_nm: Vec<f64>,
    pub tau_s_nm: Vec<f64>,
}

/// Reads a CSV with a header naming `tau_m_nm` and `tau_s_nm` columns (any order, other
/// columns ignored) and either a `time_s` column (the period is its mean step) or the
/// period given by the caller.
pub fn read_csv(text: &str, period_s: Option<f64>) -> Result<Recording, IdentError> {
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let (_, header) = lines.next().ok_or(IdentError::Csv {
        line: 1,
        reason: "empty file".into(),
    })?;
    let names: Vec<&str> = header.split(',').map(str::trim).collect();
    let col = |name: &str| names.iter().position(|n| *n == name);
    let missing = |name: &str| IdentError::Csv {
        line: 1,
        reason: format!("no `{name}` column in the header {header:?}"),
    };
    let im = col("tau_m_nm").ok_or_else(|| missing("tau_m_nm"))?;
    let is = col("tau_s_nm").ok_or_else(|| missing("tau_s_nm"))?;
    let it = col("time_s");
    if it.is_none() && period_s.is_none() {
        return Err(missing("time_s (or pass the period)"));
    }
    let (mut tau_m, mut tau_s, mut time) = (Vec::new(), Vec::new(), Vec::new());
    for (n, line) in lines {
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let get = |i: usize, what: &str| -> Result<f64, IdentError> {
            let raw = fields.get(i).ok_or_else(|| IdentError::Csv {
                line: n + 1,
                reason: format!("missing the `{what}` field"),
            })?;
            let v: f64 = raw.parse().map_err(|_| IdentError::Csv {
                line: n + 1,
                reason: format!("`{what}` is not a number: {raw:?}"),
            })?;
            if v.is_finite() {
                Ok(v)
            } else {
                Err(IdentError::Csv {
                    line: n + 1,
                    reason: format!("`{what}` is not finite"),
                })
            }
        };
        tau_m.push(get(im, "tau_m_nm")?);
        tau_s.push(get(is, "tau_s_nm")?);
        if let Some(i) = it {
            time.push(get(i, "time_s")?);
        }
    }
    let period_s = match period_s {
        Some(p) => p,
        None => {
            if time.len() < 2 {
                return Err(IdentError::TooShort {
                    needed: 2,
                    got: time.len(),
                });
            }
            (time[time.len() - 1] - time[0]) / (time.len() - 1) as f64
        }
    };
    if !(period_s.is_finite() && period_s > 0.0) {
        return Err(IdentError::NotPositive {
            what: "sample period",
            value: period_s,
        });
    }
    Ok(Recording {
        period_s,
        tau_m_nm: tau_m,
        tau_s_nm: tau_s,
    })
}

/// The response and identification of a recording over `[lo_hz, hi_hz]`.
pub fn identify_recording(
    rec: &Recording,
    j_eff_kg_m2: f64,
    lo_hz: f64,
    hi_hz: f64,
) -> Result<(Vec<FrfPoint>, Identification), IdentError> {
    // The whole record as one segment: a chirp sweeps through the resonance in a few
    // seconds, so short Welch segments each see a slice of the sweep plus the ringing of
    // the previous one, which narrows the measured peak (about 10% on a known system);
    // over the whole record Y/U is exact for a linear joint, and the noise averages out
    // over the record's length. Then the magnitude is smoothed over +-0.1 Hz.
    let seg = rec.tau_m_nm.len();
    let grid = linear_grid(lo_hz, hi_hz, ((hi_hz - lo_hz) / 0.02).round() as usize + 1);
    let raw = frf_h1(
        &rec.tau_m_nm,
        &rec.tau_s_nm,
        rec.period_s,
        &grid,
        seg,
        Window::Rectangular,
    )?;
    let half = 5;
    let frf: Vec<FrfPoint> = (0..raw.len())
        .map(|i| {
            let (a, b) = (i.saturating_sub(half), (i + half + 1).min(raw.len()));
            let m = raw[a..b].iter().map(|p| p.magnitude).sum::<f64>() / (b - a) as f64;
            FrfPoint {
                magnitude: m,
                ..raw[i]
            }
        })
        .collect();
    let id = identify(&frf, j_eff_kg_m2)?;
    Ok((frf, id))
}

/// The stiffness the deflection filter reads the encoders through, identified as the rig
/// would: the least-squares slope of the torque sensor on the encoders' deflection
/// `theta_l - theta_m`, through the origin (the sensor is zeroed with the joint
/// unloaded). The sensor's noise averages out; its calibration sets the scale, as it does
/// for the sensor's own reading.
pub fn stiffness_from_deflection(
    tau_s_nm: &[f64],
    deflection_rad: &[f64],
) -> Result<f64, IdentError> {
    const NEEDED: usize = 100;
    if tau_s_nm.len() != deflection_rad.len() {
        return Err(IdentError::LengthMismatch {
            u: deflection_rad.len(),
            y: tau_s_nm.len(),
        });
    }
    if tau_s_nm.len() < NEEDED {
        return Err(IdentError::TooShort {
            needed: NEEDED,
            got: tau_s_nm.len(),
        });
    }
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (index, (&y, &x)) in tau_s_nm.iter().zip(deflection_rad).enumerate() {
        if !y.is_finite() {
            return Err(IdentError::NotFinite {
                index,
                what: "tau_s_nm",
            });
        }
        if !x.is_finite() {
            return Err(IdentError::NotFinite {
                index,
                what: "deflection_rad",
            });
        }
        sxy += x * y;
        sxx += x * x;
    }
    let k = sxy / sxx;
    if !(k.is_finite() && k > 0.0) {
        return Err(IdentError::NotPositive {
            what: "the stiffness fitted to the deflection (is the joint loaded?)",
            value: k,
        });
    }
    Ok(k)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// A sampled second-order system `y'' + 2 zeta wn y' + wn^2 y = g wn^2 u`, integrated
    /// finely; its true parameters are known.
    fn second_order(u: &[f64], period_s: f64, wn: f64, zeta: f64) -> Vec<f64> {
        let sub = 20;
        let h = period_s / sub as f64;
        let (mut y, mut v) = (0.0, 0.0);
        u.iter()
            .map(|&uk| {
                let out = y;
                for _ in 0..sub {
                    let a = wn * wn * (uk - y) - 2.0 * zeta * wn * v;
                    v += a * h;
                    y += v * h;
                }
                out
            })
            .collect()
    }

    #[test]
    fn half_power_identification_of_a_known_resonance() {
        let period = 1e-3;
        let chirp = Chirp {
            amplitude_nm: 1.0,
            f0_hz: 2.0,
            f1_hz: 40.0,
            duration_s: 60.0,
            fade_s: 0.5,
        };
        let u: Vec<f64> = (0..60_000)
            .map(|i| chirp.value_nm(i as f64 * period))
            .collect();
        let (fn_hz, zeta) = (17.0, 0.1);
        let y = second_order(&u, period, TAU * fn_hz, zeta);
        let rec = Recording {
            period_s: period,
            tau_m_nm: u,
            tau_s_nm: y,
        };
        let (frf, id) = identify_recording(&rec, 1.0, 5.0, 35.0).unwrap();
        assert!(frf.iter().all(|p| p.magnitude.is_finite()));
        assert!(
            (id.natural_frequency_hz - fn_hz).abs() / fn_hz < 0.01,
            "{id:?}"
        );
        assert!((id.damping_ratio - zeta).abs() / zeta < 0.05, "{id:?}");
        assert!(
            (id.k_nm_per_rad - (TAU * fn_hz).powi(2)).abs() / (TAU * fn_hz).powi(2) < 0.02,
            "{id:?}"
        );
    }

    #[test]
    fn chirp_fades_in_and_out_and_is_zero_outside() {
        let c = Chirp {
            amplitude_nm: 2.0,
            f0_hz: 1.0,
            f1_hz: 10.0,
            duration_s: 10.0,
            fade_s: 1.0,
        };
        assert_eq!(c.value_nm(-0.1), 0.0);
        assert_eq!(c.value_nm(10.1), 0.0);
        assert!(c.value_nm(0.0).abs() < 1e-12);
        assert!((0..10_000).all(|i| c.value_nm(i as f64 * 1e-3).abs() <= 2.0));
    }

    #[test]
    fn csv_reader_takes_columns_by_name_and_names_what_is_wrong() {
        let text = "time_s,tau_s_nm,other,tau_m_nm\n0,1.0,x,2.0\n0.001,1.5,y,2.5\n0.002,2,z,3\n";
        let rec = read_csv(text, None).unwrap();
        assert_eq!(rec.tau_m_nm, vec![2.0, 2.5, 3.0]);
        assert_eq!(rec.tau_s_nm, vec![1.0, 1.5, 2.0]);
        assert!((rec.period_s - 1e-3).abs() < 1e-12);
        let err = read_csv("time_s,tau_s_nm\n0,1\n", None).unwrap_err();
        assert!(err.to_string().contains("tau_m_nm"), "{err}");
        let err = read_csv("tau_m_nm,tau_s_nm\n1,2\n", None).unwrap_err();
        assert!(err.to_string().contains("time_s"), "{err}");
        let err = read_csv("tau_m_nm,tau_s_nm\n1,NaN\n", Some(1e-3)).unwrap_err();
        assert!(err.to_string().contains("line 2"), "{err}");
        let err = read_csv("tau_m_nm,tau_s_nm\n1,abc\n", Some(1e-3)).unwrap_err();
        assert!(err.to_string().contains("not a number"), "{err}");
    }

    #[test]
    fn mismatched_or_non_finite_records_are_refused() {
        let e = frf_h1(&[0.0; 100], &[0.0; 99], 1e-3, &[1.0], 32, Window::Hann).unwrap_err();
        assert!(matches!(e, IdentError::LengthMismatch { .. }));
        let mut y = vec![0.0; 100];
        y[7] = f64::INFINITY;
        let e = frf_h1(&[0.0; 100], &y, 1e-3, &[1.0], 32, Window::Hann).unwrap_err();
        assert_eq!(
            e,
            IdentError::NotFinite {
                index: 7,
                what: "tau_s"
            }
        );
    }

    /// The slope through the origin of the sensor on the deflection; refused, by name,
    /// for records it cannot fit.
    #[test]
    fn the_stiffness_is_the_sensors_slope_on_the_deflection() {
        let deflection: Vec<f64> = (0..200).map(|i| 1e-3 * (i as f64 * 0.1).sin()).collect();
        let noise = |i: usize| if i.is_multiple_of(2) { 0.3 } else { -0.3 };
        let tau: Vec<f64> = deflection
            .iter()
            .enumerate()
            .map(|(i, d)| 6615.0 * d + noise(i))
            .collect();
        let k = stiffness_from_deflection(&tau, &deflection).unwrap();
        assert!((k / 6615.0 - 1.0).abs() < 1e-2, "{k}");
        let exact: Vec<f64> = deflection.iter().map(|d| 6300.0 * d).collect();
        let k = stiffness_from_deflection(&exact, &deflection).unwrap();
        assert!((k - 6300.0).abs() < 1e-9, "{k}");
        assert!(matches!(
            stiffness_from_deflection(&tau[..50], &deflection[..50]),
            Err(IdentError::TooShort { .. })
        ));
        assert!(matches!(
            stiffness_from_deflection(&tau, &deflection[..150]),
            Err(IdentError::LengthMismatch { .. })
        ));
        let mut bad = deflection.clone();
        bad[7] = f64::NAN;
        assert_eq!(
            stiffness_from_deflection(&tau, &bad),
            Err(IdentError::NotFinite {
                index: 7,
                what: "deflection_rad"
            })
        );
        let unloaded = vec![0.0; 200];
        let err = stiffness_from_deflection(&tau, &unloaded).unwrap_err();
        assert!(err.to_string().contains("is the joint loaded"), "{err}");
    }
}
