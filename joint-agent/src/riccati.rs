//! Algebraic Riccati, Lyapunov and Sylvester solvers on nalgebra, for the small systems of a
//! joint regulator (2 to 8 states). Pure Rust: no LAPACK.
//!
//! - CARE `A^T P + P A - P B R^-1 B^T P + Q = 0`: the matrix sign function of the
//!   Hamiltonian (with determinant scaling), then Newton-Kleinman refinement steps.
//! - DARE `P = A^T P A - A^T P B (R + B^T P B)^-1 B^T P A + Q`: the structure-preserving
//!   doubling algorithm, which converges quadratically and needs no initial stabilising gain.
//!
//! Every solution is checked before it is returned: finite, symmetric, positive
//! semi-definite, stabilising, and with a small relative residual. A solver that cannot
//! meet these returns an error; it never hands on a NaN.

use nalgebra::DMatrix;
use thiserror::Error;

/// Largest relative residual accepted for a Riccati solution.
pub const RESIDUAL_TOLERANCE: f64 = 1e-9;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum RiccatiError {
    #[error("{equation}: matrix dimensions do not agree ({detail})")]
    Dimensions {
        equation: &'static str,
        detail: String,
    },
    #[error("{equation}: input contains a non-finite value")]
    NotFinite { equation: &'static str },
    #[error("{equation}: R is not positive definite")]
    RNotPositiveDefinite { equation: &'static str },
    #[error(
        "{equation}: no stabilising solution (the system is not stabilisable/detectable or has modes on the stability boundary): {detail}"
    )]
    NoSolution {
        equation: &'static str,
        detail: String,
    },
    #[error(
        "{equation}: the solution does not stabilise the closed loop (largest {measure} = {value:.6})"
    )]
    NotStabilising {
        equation: &'static str,
        measure: &'static str,
        value: f64,
    },
    #[error(
        "{equation}: solution not accurate enough (relative residual {residual:.3e} > {tolerance:.1e})"
    )]
    Inaccurate {
        equation: &'static str,
        residual: f64,
        tolerance: f64,
    },
    #[error("{equation}: singular linear system")]
    Singular { equation: &'static str },
}

/// A Riccati solution with the figures that show it can be trusted.
#[derive(Debug, Clone)]
pub struct RiccatiSolution {
    pub p: DMatrix<f64>,
    /// `||residual||_F / (sum of the Frobenius norms of the equation's terms)`.
    pub relative_residual: f64,
    pub iterations: usize,
}

fn check_finite(equation: &'static str, ms: &[&DMatrix<f64>]) -> Result<(), RiccatiError> {
    if ms.iter().all(|m| m.iter().all(|v| v.is_finite())) {
        Ok(())
    } else {
        Err(RiccatiError::NotFinite { equation })
    }
}

fn check_dims(
    equation: &'static str,
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<(), RiccatiError> {
    let n = a.nrows();
    let m = b.ncols();
    let ok = a.is_square()
        && b.nrows() == n
        && q.shape() == (n, n)
        && r.shape() == (m, m)
        && n > 0
        && m > 0;
    if ok {
        Ok(())
    } else {
        Err(RiccatiError::Dimensions {
            equation,
            detail: format!(
                "A {:?}, B {:?}, Q {:?}, R {:?}",
                a.shape(),
                b.shape(),
                q.shape(),
                r.shape()
            ),
        })
    }
}

fn symmetrise(p: &DMatrix<f64>) -> DMatrix<f64> {
    (p + p.transpose()) * 0.5
}

fn inverse_spd(equation: &'static str, r: &DMatrix<f64>) -> Result<DMatrix<f64>, RiccatiError> {
    let chol = r
        .clone()
        .cholesky()
        .ok_or(RiccatiError::RNotPositiveDefinite { equation })?;
    Ok(chol.inverse())
}

/// Largest real part of the eigenvalues (continuous-time stability margin).
pub fn spectral_abscissa(m: &DMatrix<f64>) -> f64 {
    m.complex_eigenvalues()
        .iter()
        .map(|z| z.re)
        .fold(f64::NEG_INFINITY, f64::max)
}

/// Largest eigenvalue modulus (discrete-time stability margin).
pub fn spectral_radius(m: &DMatrix<f64>) -> f64 {
    m.complex_eigenvalues()
        .iter()
        .map(|z| z.norm())
        .fold(0.0, f64::max)
}

/// Solves the linear system `M x = y` by LU, failing on a singular `M`.
fn solve(
    equation: &'static str,
    m: DMatrix<f64>,
    y: &DMatrix<f64>,
) -> Result<DMatrix<f64>, RiccatiError> {
    let x = m.lu().solve(y).ok_or(RiccatiError::Singular { equation })?;
    if x.iter().all(|v| v.is_finite()) {
        Ok(x)
    } else {
        Err(RiccatiError::Singular { equation })
    }
}

/// `vec` (column stacking) of a matrix.
fn vec_of(m: &DMatrix<f64>) -> DMatrix<f64> {
    DMatrix::from_column_slice(m.len(), 1, m.as_slice())
}

fn unvec(v: &DMatrix<f64>, rows: usize, cols: usize) -> DMatrix<f64> {
    DMatrix::from_column_slice(rows, cols, v.as_slice())
}

/// Continuous Sylvester equation `A X + X S + C = 0` (A n x n, S m x m, C n x m), by the
/// Kronecker form; sized for the few states of a joint regulator.
pub fn solve_sylvester_continuous(
    a: &DMatrix<f64>,
    s: &DMatrix<f64>,
    c: &DMatrix<f64>,
) -> Result<DMatrix<f64>, RiccatiError> {
    const EQ: &str = "Sylvester";
    let (n, m) = (a.nrows(), s.nrows());
    if !a.is_square() || !s.is_square() || c.shape() != (n, m) {
        return Err(RiccatiError::Dimensions {
            equation: EQ,
            detail: format!("A {:?}, S {:?}, C {:?}", a.shape(), s.shape(), c.shape()),
        });
    }
    // vec(A X) = (I_m (x) A) vec X ; vec(X S) = (S^T (x) I_n) vec X
    let big = DMatrix::<f64>::identity(m, m).kronecker(a)
        + s.transpose().kronecker(&DMatrix::<f64>::identity(n, n));
    let x = solve(EQ, big, &(-vec_of(c)))?;
    Ok(unvec(&x, n, m))
}

/// Discrete Stein equation `X - A X S = C` (A n x n, S m x m, C n x m).
pub fn solve_stein(
    a: &DMatrix<f64>,
    s: &DMatrix<f64>,
    c: &DMatrix<f64>,
) -> Result<DMatrix<f64>, RiccatiError> {
    const EQ: &str = "Stein";
    let (n, m) = (a.nrows(), s.nrows());
    if !a.is_square() || !s.is_square() || c.shape() != (n, m) {
        return Err(RiccatiError::Dimensions {
            equation: EQ,
            detail: format!("A {:?}, S {:?}, C {:?}", a.shape(), s.shape(), c.shape()),
        });
    }
    // vec(A X S) = (S^T (x) A) vec X
    let big = DMatrix::<f64>::identity(n * m, n * m) - s.transpose().kronecker(a);
    let x = solve(EQ, big, &vec_of(c))?;
    Ok(unvec(&x, n, m))
}

/// Continuous Lyapunov equation `A^T X + X A + Q = 0`.
pub fn solve_lyapunov_continuous(
    a: &DMatrix<f64>,
    q: &DMatrix<f64>,
) -> Result<DMatrix<f64>, RiccatiError> {
    let x = solve_sylvester_continuous(&a.transpose(), a, q)?;
    Ok(symmetrise(&x))
}

fn care_residual(a: &DMatrix<f64>, g: &DMatrix<f64>, q: &DMatrix<f64>, p: &DMatrix<f64>) -> f64 {
    let atp = a.transpose() * p;
    let pgp = p * g * p;
    let res = &atp + atp.transpose() - &pgp + q;
    relative(res.norm(), 2.0 * atp.norm() + pgp.norm() + q.norm())
}

/// A residual's norm over the sum of the norms of the equation's terms.
fn relative(residual: f64, scale: f64) -> f64 {
    if scale > 0.0 {
        residual / scale
    } else {
        residual
    }
}

/// Stabilising solution of the continuous algebraic Riccati equation
/// `A^T P + P A - P B R^-1 B^T P + Q = 0`.
pub fn solve_care(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<RiccatiSolution, RiccatiError> {
    const EQ: &str = "CARE";
    check_dims(EQ, a, b, q, r)?;
    check_finite(EQ, &[a, b, q, r])?;
    let n = a.nrows();
    let r_inv = inverse_spd(EQ, r)?;
    let g = b * &r_inv * b.transpose();
    let q = symmetrise(q);

    // Hamiltonian H = [[A, -G], [-Q, -A^T]]; its stable invariant subspace is span [I; P],
    // where sign(H) = -I, so (sign(H) + I) [I; P] = 0.
    let mut h = DMatrix::<f64>::zeros(2 * n, 2 * n);
    h.view_mut((0, 0), (n, n)).copy_from(a);
    h.view_mut((0, n), (n, n)).copy_from(&(-&g));
    h.view_mut((n, 0), (n, n)).copy_from(&(-&q));
    h.view_mut((n, n), (n, n)).copy_from(&(-a.transpose()));

    let mut z = h;
    let mut iterations = 0;
    let mut converged = false;
    for _ in 0..100 {
        iterations += 1;
        let lu = z.clone().lu();
        let det = lu.determinant();
        let z_inv = lu.try_inverse().ok_or_else(|| RiccatiError::NoSolution {
            equation: EQ,
            detail: String::from("the Hamiltonian has an eigenvalue on the imaginary axis"),
        })?;
        // Determinant scaling speeds the early iterations up by orders of magnitude.
        let c = if det.is_finite() && det != 0.0 {
            det.abs().powf(-1.0 / (2 * n) as f64)
        } else {
            1.0
        };
        let next = (&z * c + z_inv / c) * 0.5;
        let change = (&next - &z).norm() / next.norm().max(f64::MIN_POSITIVE);
        z = next;
        if !z.iter().all(|v| v.is_finite()) {
            break;
        }
        if change < 1e-13 {
            converged = true;
            break;
        }
    }
    if !converged {
        return Err(RiccatiError::NoSolution {
            equation: EQ,
            detail: format!("the sign iteration did not converge in {iterations} steps"),
        });
    }
    let eye = DMatrix::<f64>::identity(n, n);
    let mut lhs = DMatrix::<f64>::zeros(2 * n, n);
    lhs.view_mut((0, 0), (n, n))
        .copy_from(&z.view((0, n), (n, n)));
    lhs.view_mut((n, 0), (n, n))
        .copy_from(&(z.view((n, n), (n, n)) + &eye));
    let mut rhs = DMatrix::<f64>::zeros(2 * n, n);
    rhs.view_mut((0, 0), (n, n))
        .copy_from(&(-(z.view((0, 0), (n, n)) + &eye)));
    rhs.view_mut((n, 0), (n, n))
        .copy_from(&(-z.view((n, 0), (n, n))));
    let svd = lhs.svd(true, true);
    let mut p = svd
        .solve(&rhs, 1e-14)
        .map_err(|detail| RiccatiError::NoSolution {
            equation: EQ,
            detail: detail.to_owned(),
        })?;
    p = symmetrise(&p);

    // Newton-Kleinman: each step solves a Lyapunov equation and squares the error, so a
    // couple of steps take the sign-function solution to machine accuracy.
    for _ in 0..4 {
        let k = &r_inv * b.transpose() * &p;
        let acl = a - b * &k;
        if spectral_abscissa(&acl) >= 0.0 {
            break;
        }
        let qk = &q + k.transpose() * r * &k;
        let next = solve_lyapunov_continuous(&acl, &qk)?;
        let better = care_residual(a, &g, &q, &next) <= care_residual(a, &g, &q, &p);
        if better {
            p = next;
        } else {
            break;
        }
    }
    finish_care(EQ, a, b, &g, &q, &r_inv, p, iterations)
}

#[allow(clippy::too_many_arguments)]
fn finish_care(
    equation: &'static str,
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    g: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r_inv: &DMatrix<f64>,
    p: DMatrix<f64>,
    iterations: usize,
) -> Result<RiccatiSolution, RiccatiError> {
    if !p.iter().all(|v| v.is_finite()) {
        return Err(RiccatiError::NoSolution {
            equation,
            detail: String::from("the solution is not finite"),
        });
    }
    let acl = a - b * r_inv * b.transpose() * &p;
    let abscissa = spectral_abscissa(&acl);
    if abscissa >= 0.0 || !abscissa.is_finite() {
        return Err(RiccatiError::NotStabilising {
            equation,
            measure: "closed-loop real part",
            value: abscissa,
        });
    }
    let relative_residual = care_residual(a, g, q, &p);
    if relative_residual.is_nan() || relative_residual > RESIDUAL_TOLERANCE {
        return Err(RiccatiError::Inaccurate {
            equation,
            residual: relative_residual,
            tolerance: RESIDUAL_TOLERANCE,
        });
    }
    check_psd(equation, &p)?;
    Ok(RiccatiSolution {
        p,
        relative_residual,
        iterations,
    })
}

fn check_psd(equation: &'static str, p: &DMatrix<f64>) -> Result<(), RiccatiError> {
    let min_eig = p
        .clone()
        .symmetric_eigenvalues()
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min);
    // Allow rounding-level negative eigenvalues on singular (semi-definite) solutions.
    if min_eig < -1e-9 * p.norm().max(1.0) {
        return Err(RiccatiError::NoSolution {
            equation,
            detail: format!(
                "the solution is not positive semi-definite (min eigenvalue {min_eig:.3e})"
            ),
        });
    }
    Ok(())
}

fn dare_residual(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
    p: &DMatrix<f64>,
) -> Option<f64> {
    let s = r + b.transpose() * p * b;
    let atpb = a.transpose() * p * b;
    let term = &atpb * s.lu().solve(&atpb.transpose())?;
    let atpa = a.transpose() * p * a;
    let res = &atpa - &term + q - p;
    Some(relative(
        res.norm(),
        atpa.norm() + term.norm() + q.norm() + p.norm(),
    ))
}

/// Stabilising solution of the discrete algebraic Riccati equation
/// `P = A^T P A - A^T P B (R + B^T P B)^-1 B^T P A + Q`.
pub fn solve_dare(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<RiccatiSolution, RiccatiError> {
    const EQ: &str = "DARE";
    check_dims(EQ, a, b, q, r)?;
    check_finite(EQ, &[a, b, q, r])?;
    let n = a.nrows();
    let r_inv = inverse_spd(EQ, r)?;
    let q = symmetrise(q);
    let eye = DMatrix::<f64>::identity(n, n);

    // Structure-preserving doubling: A_k -> 0, G_k -> controllability Gramian-like term,
    // H_k -> P, each step doubling the horizon.
    let mut ak = a.clone();
    let mut gk = b * &r_inv * b.transpose();
    let mut hk = q.clone();
    let mut iterations = 0;
    let mut converged = false;
    for _ in 0..100 {
        iterations += 1;
        let w = &eye + &gk * &hk;
        let w_lu = w.lu();
        let w_inv_a = w_lu.solve(&ak).ok_or_else(|| RiccatiError::NoSolution {
            equation: EQ,
            detail: String::from("singular I + G H in the doubling iteration"),
        })?;
        let w_inv_g = w_lu.solve(&gk).ok_or_else(|| RiccatiError::NoSolution {
            equation: EQ,
            detail: String::from("singular I + G H in the doubling iteration"),
        })?;
        let a_next = &ak * &w_inv_a;
        let g_next = &gk + &ak * &w_inv_g * ak.transpose();
        let h_next = &hk + ak.transpose() * &hk * &w_inv_a;
        let change = (&h_next - &hk).norm() / h_next.norm().max(f64::MIN_POSITIVE);
        ak = a_next;
        gk = symmetrise(&g_next);
        hk = symmetrise(&h_next);
        if !hk.iter().all(|v| v.is_finite()) {
            break;
        }
        if change < 1e-14 || (change < 1e-12 && ak.norm() < 1e-12) {
            converged = true;
            break;
        }
    }
    if !converged || !hk.iter().all(|v| v.is_finite()) {
        return Err(RiccatiError::NoSolution {
            equation: EQ,
            detail: format!("the doubling iteration did not converge in {iterations} steps"),
        });
    }
    let p = hk;
    let s = r + b.transpose() * &p * b;
    let k = s
        .lu()
        .solve(&(b.transpose() * &p * a))
        .ok_or(RiccatiError::Singular { equation: EQ })?;
    let radius = spectral_radius(&(a - b * &k));
    if radius >= 1.0 || !radius.is_finite() {
        return Err(RiccatiError::NotStabilising {
            equation: EQ,
            measure: "closed-loop eigenvalue modulus",
            value: radius,
        });
    }
    let relative_residual =
        dare_residual(a, b, &q, r, &p).ok_or(RiccatiError::Singular { equation: EQ })?;
    if relative_residual.is_nan() || relative_residual > RESIDUAL_TOLERANCE {
        return Err(RiccatiError::Inaccurate {
            equation: EQ,
            residual: relative_residual,
            tolerance: RESIDUAL_TOLERANCE,
        });
    }
    check_psd(EQ, &p)?;
    Ok(RiccatiSolution {
        p,
        relative_residual,
        iterations,
    })
}

/// Relative CARE residual of a candidate `P` (for tests and reports).
pub fn care_relative_residual(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
    p: &DMatrix<f64>,
) -> Option<f64> {
    let r_inv = r.clone().try_inverse()?;
    Some(care_residual(a, &(b * r_inv * b.transpose()), q, p))
}

/// Relative DARE residual of a candidate `P` (for tests and reports).
pub fn dare_relative_residual(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
    p: &DMatrix<f64>,
) -> Option<f64> {
    dare_residual(a, b, q, r, p)
}

/// Column vector helper used by the design code.
pub fn column(values: &[f64]) -> DMatrix<f64> {
    DMatrix::from_column_slice(values.len(), 1, values)
}

/// The eigenvalues of `m` as `[re, im]` pairs, sorted by real part then imaginary part.
pub fn eigenvalue_pairs(m: &DMatrix<f64>) -> Vec<[f64; 2]> {
    let mut v: Vec<[f64; 2]> = m
        .complex_eigenvalues()
        .iter()
        .map(|z| [z.re, z.im])
        .collect();
    v.sort_by(|x, y| x[0].total_cmp(&y[0]).then(x[1].total_cmp(&y[1])));
    v
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn m(rows: usize, cols: usize, v: &[f64]) -> DMatrix<f64> {
        DMatrix::from_row_slice(rows, cols, v)
    }

    #[test]
    fn care_scalar_matches_closed_form() {
        // a = 1, b = 1, q = 3, r = 1: p^2 - 2p - 3 = 0 -> p = 3.
        let sol = solve_care(
            &m(1, 1, &[1.0]),
            &m(1, 1, &[1.0]),
            &m(1, 1, &[3.0]),
            &m(1, 1, &[1.0]),
        )
        .unwrap();
        approx::assert_relative_eq!(sol.p[(0, 0)], 3.0, epsilon = 1e-12);
    }

    #[test]
    fn dare_scalar_matches_closed_form() {
        // a = 2, b = 1, q = 1, r = 1: p = 4p - 4p^2/(1+p) + 1 -> p^2 - 4p - 1 = 0.
        let sol = solve_dare(
            &m(1, 1, &[2.0]),
            &m(1, 1, &[1.0]),
            &m(1, 1, &[1.0]),
            &m(1, 1, &[1.0]),
        )
        .unwrap();
        approx::assert_relative_eq!(sol.p[(0, 0)], 2.0 + 5.0_f64.sqrt(), epsilon = 1e-12);
    }

    #[test]
    fn uncontrollable_unstable_mode_is_an_error_not_a_nan() {
        // Unstable mode (a = 1) that B cannot reach.
        let a = m(2, 2, &[1.0, 0.0, 0.0, -1.0]);
        let b = m(2, 1, &[0.0, 1.0]);
        let q = DMatrix::identity(2, 2);
        let r = DMatrix::identity(1, 1);
        assert!(solve_care(&a, &b, &q, &r).is_err());
        let ad = m(2, 2, &[1.5, 0.0, 0.0, 0.5]);
        assert!(solve_dare(&ad, &b, &q, &r).is_err());
    }

    #[test]
    fn nan_and_bad_shapes_are_rejected() {
        let a = m(1, 1, &[f64::NAN]);
        let one = m(1, 1, &[1.0]);
        assert_eq!(
            solve_care(&a, &one, &one, &one).unwrap_err(),
            RiccatiError::NotFinite { equation: "CARE" }
        );
        let b = m(2, 1, &[1.0, 0.0]);
        assert!(matches!(
            solve_dare(&one, &b, &one, &one),
            Err(RiccatiError::Dimensions { .. })
        ));
        assert!(matches!(
            solve_care(&one, &one, &one, &m(1, 1, &[-1.0])),
            Err(RiccatiError::RNotPositiveDefinite { .. })
        ));
    }

    #[test]
    fn sylvester_and_stein_solutions_satisfy_their_equations() {
        let a = m(2, 2, &[-1.0, 2.0, 0.0, -3.0]);
        let s = m(2, 2, &[0.0, 1.0, 0.0, 0.0]);
        let c = m(2, 2, &[1.0, 2.0, 3.0, 4.0]);
        let x = solve_sylvester_continuous(&a, &s, &c).unwrap();
        assert!((&a * &x + &x * &s + &c).norm() < 1e-12);
        let ad = m(2, 2, &[0.5, 0.1, 0.0, 0.3]);
        let x = solve_stein(&ad, &s, &c).unwrap();
        assert!((&x - &ad * &x * &s - &c).norm() < 1e-12);
    }

    fn random_system(n: usize, seed: &[f64]) -> (DMatrix<f64>, DMatrix<f64>) {
        let a = DMatrix::from_fn(n, n, |i, j| seed[(i * n + j) % seed.len()]);
        let b = DMatrix::from_fn(n, 1, |i, _| seed[(i * 7 + 3) % seed.len()] + 0.5);
        (a, b)
    }

    /// Distance of `(A, B)` from losing stabilisability, relative to the larger of
    /// `||A||` and `||B||`: the smallest singular value of the PBH matrix `[A - s I, B]`
    /// over the eigenvalues `s` of `A` that feedback must move (`unstable`); infinite
    /// when `A` is already stable.
    fn stabilisability_margin(
        a: &DMatrix<f64>,
        b: &DMatrix<f64>,
        unstable: fn(nalgebra::Complex<f64>) -> bool,
    ) -> f64 {
        let n = a.nrows();
        let scale = a.norm().max(b.norm());
        a.complex_eigenvalues()
            .iter()
            .filter(|&&s| unstable(s))
            .map(|&s| {
                let pbh = DMatrix::from_fn(n, n + b.ncols(), |i, j| {
                    if j >= n {
                        nalgebra::Complex::from(b[(i, j - n)])
                    } else if i == j {
                        nalgebra::Complex::from(a[(i, j)]) - s
                    } else {
                        nalgebra::Complex::from(a[(i, j)])
                    }
                });
                pbh.singular_values().min() / scale
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// Random systems at least this far from losing stabilisability must solve (with Q
    /// positive definite a stabilising solution then exists). Nearer, the solution is so
    /// ill-conditioned that the residual check may fairly refuse it: every refusal seen
    /// in 20 000 cases of each property below was `Inaccurate`, at a margin under 5e-3.
    const WELL_STABILISABLE: f64 = 5e-2;

    /// [`solve_care`] or [`solve_dare`].
    type Solver = fn(
        &DMatrix<f64>,
        &DMatrix<f64>,
        &DMatrix<f64>,
        &DMatrix<f64>,
    ) -> Result<RiccatiSolution, RiccatiError>;

    /// Runs `check` on the solution for random `n`-state, one-input systems with entries
    /// in `+-range` and `Q = qd I`, `R = 1`. Where the system is well stabilisable the
    /// solver must succeed; nearer the edge it may refuse, but only as an unsolvable or
    /// inaccurate problem. At least three cases in four (about nine in ten with these
    /// ranges) must be of the first kind, so the property is not checked on a handful.
    fn random_systems_solve(
        range: f64,
        unstable: fn(nalgebra::Complex<f64>) -> bool,
        solve: Solver,
        check: impl Fn(
            &DMatrix<f64>,
            &DMatrix<f64>,
            &DMatrix<f64>,
            &RiccatiSolution,
        ) -> Result<(), TestCaseError>,
    ) {
        use proptest::test_runner::{Config, TestRunner};
        let config = Config {
            source_file: Some(file!()),
            ..Config::default()
        };
        let cases = config.cases;
        let mut runner = TestRunner::new(config);
        let must_solve = std::cell::Cell::new(0u32);
        let systems = (
            proptest::collection::vec(-range..range, 16),
            1usize..=4,
            0.1f64..100.0,
        );
        let result = runner.run(&systems, |(seed, n, qd)| {
            let (a, b) = random_system(n, &seed);
            let q = DMatrix::identity(n, n) * qd;
            let r = DMatrix::identity(1, 1);
            let margin = stabilisability_margin(&a, &b, unstable);
            match solve(&a, &b, &q, &r) {
                Ok(sol) => check(&a, &b, &r, &sol)?,
                Err(e) => {
                    prop_assert!(margin < WELL_STABILISABLE, "margin {margin:.3e}: {e}");
                    prop_assert!(
                        matches!(
                            e,
                            RiccatiError::NoSolution { .. }
                                | RiccatiError::NotStabilising { .. }
                                | RiccatiError::Inaccurate { .. }
                        ),
                        "margin {margin:.3e}: {e}"
                    );
                }
            }
            if margin >= WELL_STABILISABLE {
                must_solve.set(must_solve.get() + 1);
            }
            Ok(())
        });
        if let Err(e) = result {
            panic!("{e}");
        }
        // A run that passed shrank nothing, so each case was counted once.
        let exercised = must_solve.get();
        eprintln!("{exercised} of {cases} random systems were well stabilisable");
        assert!(
            4 * exercised >= 3 * cases,
            "only {exercised} of {cases} random systems were well stabilisable"
        );
    }

    #[test]
    fn care_residual_small_and_closed_loop_stable() {
        random_systems_solve(
            3.0,
            |s| s.re >= 0.0,
            solve_care,
            |a, b, _, sol| {
                prop_assert!(sol.relative_residual < RESIDUAL_TOLERANCE);
                let acl = a - b * b.transpose() * &sol.p;
                prop_assert!(spectral_abscissa(&acl) < 0.0);
                prop_assert!((&sol.p - sol.p.transpose()).norm() <= 1e-9 * sol.p.norm().max(1.0));
                let min_eig = sol.p.clone().symmetric_eigenvalues().min();
                prop_assert!(min_eig > -1e-9 * sol.p.norm().max(1.0));
                Ok(())
            },
        );
    }

    #[test]
    fn dare_residual_small_and_closed_loop_stable() {
        random_systems_solve(
            1.5,
            |s| s.norm() >= 1.0,
            solve_dare,
            |a, b, r, sol| {
                prop_assert!(sol.relative_residual < RESIDUAL_TOLERANCE);
                let s = r + b.transpose() * &sol.p * b;
                let k = s.lu().solve(&(b.transpose() * &sol.p * a)).unwrap();
                prop_assert!(spectral_radius(&(a - b * k)) < 1.0);
                let min_eig = sol.p.clone().symmetric_eigenvalues().min();
                prop_assert!(min_eig > -1e-9 * sol.p.norm().max(1.0));
                Ok(())
            },
        );
    }

    proptest! {
        #[test]
        fn controllable_systems_always_solve(
            a0 in -50.0f64..50.0, a1 in -5.0f64..5.0, q1 in 0.01f64..1e4, q2 in 1e-3f64..10.0,
        ) {
            // Companion form is always controllable from the last input.
            let a = m(2, 2, &[0.0, 1.0, a0, a1]);
            let b = m(2, 1, &[0.0, 1.0]);
            let q = m(2, 2, &[q1, 0.0, 0.0, q2]);
            let r = DMatrix::identity(1, 1);
            let sol = solve_care(&a, &b, &q, &r).unwrap();
            prop_assert!(sol.relative_residual < RESIDUAL_TOLERANCE);
            let ad = (&a * 1e-3).exp();
            let bd = m(2, 1, &[0.0, 1e-3]);
            let sol = solve_dare(&ad, &bd, &(q * 1e-3), &(r * 1e-3)).unwrap();
            prop_assert!(sol.relative_residual < RESIDUAL_TOLERANCE);
        }
    }
}
