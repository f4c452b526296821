//! Real roots of univariate polynomials, for the minimal solvers (P3P's quartic, the 5-point
//! solver's degree-10 polynomial).
//!
//! Coefficients are stored in ascending order: `c[0] + c[1] x + ... + c[n] x^n`.
//!
//! Roots come from the eigenvalues of the (balanced) companion matrix, then are polished by Newton's
//! method on the polynomial itself. A root whose imaginary part is small against its modulus is
//! taken as real: under noise, a double real root (the generic case at the edge of a solver's
//! feasible region) splits into a complex pair with a tiny imaginary part, and discarding it would
//! throw away the right solution.

use nalgebra::DMatrix;

/// Relative size of an imaginary part below which a root is treated as real.
const IMAG_TOLERANCE: f64 = 1e-6;

/// Evaluates the polynomial and its derivative at `x` (Horner).
pub(crate) fn eval_with_derivative(c: &[f64], x: f64) -> (f64, f64) {
    let mut p = 0.0;
    let mut dp = 0.0;
    for &a in c.iter().rev() {
        dp = dp * x + p;
        p = p * x + a;
    }
    (p, dp)
}

/// Product of two polynomials (ascending coefficients).
pub(crate) fn mul(a: &[f64], b: &[f64]) -> Vec<f64> {
    if a.is_empty() || b.is_empty() {
        return Vec::new();
    }
    let mut out = vec![0.0; a.len() + b.len() - 1];
    for (i, &ai) in a.iter().enumerate() {
        for (j, &bj) in b.iter().enumerate() {
            out[i + j] += ai * bj;
        }
    }
    out
}

/// `a + s * b` for polynomials of any lengths.
pub(crate) fn add_scaled(a: &[f64], s: f64, b: &[f64]) -> Vec<f64> {
    let n = a.len().max(b.len());
    (0..n)
        .map(|i| a.get(i).copied().unwrap_or(0.0) + s * b.get(i).copied().unwrap_or(0.0))
        .collect()
}

/// The real roots of `c` (ascending coefficients), sorted ascending, each polished by Newton.
///
/// Leading coefficients that are negligible against the largest one are dropped first (a quartic
/// whose x^4 term vanished is a cubic). Returns an empty list for a constant or non-finite input.
pub(crate) fn real_roots(c: &[f64]) -> Vec<f64> {
    if c.iter().any(|v| !v.is_finite()) {
        return Vec::new();
    }
    let scale = c.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if scale == 0.0 {
        return Vec::new();
    }
    let mut deg = c.len() - 1;
    while deg > 0 && c[deg].abs() <= 1e-14 * scale {
        deg -= 1;
    }
    let c = &c[..=deg];
    let mut roots = match deg {
        0 => Vec::new(),
        1 => vec![-c[0] / c[1]],
        2 => quadratic_roots(c[2], c[1], c[0]),
        _ => companion_roots(c),
    };
    for r in roots.iter_mut() {
        *r = polish(c, *r);
    }
    roots.retain(|r| r.is_finite());
    roots.sort_by(f64::total_cmp);
    roots
}

/// Real roots of `a x^2 + b x + c` with the cancellation-free formula.
fn quadratic_roots(a: f64, b: f64, c: f64) -> Vec<f64> {
    let disc = b * b - 4.0 * a * c;
    let scale = (b * b).max((4.0 * a * c).abs());
    if disc < 0.0 {
        // A slightly negative discriminant is a double root perturbed by rounding or noise.
        if disc >= -IMAG_TOLERANCE * scale {
            return vec![-b / (2.0 * a)];
        }
        return Vec::new();
    }
    let q = -0.5 * (b + b.signum() * disc.sqrt());
    if q == 0.0 {
        return vec![0.0, 0.0];
    }
    vec![q / a, c / q]
}

/// Roots from the eigenvalues of the companion matrix of the monic polynomial.
fn companion_roots(c: &[f64]) -> Vec<f64> {
    let n = c.len() - 1;
    let lead = c[n];
    let mut m = DMatrix::<f64>::zeros(n, n);
    for i in 1..n {
        m[(i, i - 1)] = 1.0;
    }
    for i in 0..n {
        m[(i, n - 1)] = -c[i] / lead;
    }
    // Balancing is a diagonal similarity: the eigenvalues are unchanged, their accuracy is not.
    nalgebra::linalg::balancing::balance_parlett_reinsch(&mut m);
    let Some(schur) = nalgebra::linalg::Schur::try_new(m, f64::EPSILON, 10_000) else {
        tracing::debug!(
            degree = n,
            "companion matrix Schur decomposition did not converge"
        );
        return Vec::new();
    };
    schur
        .complex_eigenvalues()
        .iter()
        .filter(|z| z.im.abs() <= IMAG_TOLERANCE * z.re.abs().max(1.0))
        .map(|z| z.re)
        .collect()
}

/// A few Newton steps, keeping the best point found (Newton can overshoot near a double root).
fn polish(c: &[f64], x0: f64) -> f64 {
    let mut best = x0;
    let mut best_abs = eval_with_derivative(c, x0).0.abs();
    let mut x = x0;
    for _ in 0..8 {
        let (p, dp) = eval_with_derivative(c, x);
        if dp == 0.0 || !dp.is_finite() {
            break;
        }
        x -= p / dp;
        let v = eval_with_derivative(c, x).0.abs();
        if v.is_nan() || v >= best_abs {
            break;
        }
        best = x;
        best_abs = v;
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    fn from_roots(roots: &[f64], lead: f64) -> Vec<f64> {
        roots.iter().fold(vec![lead], |p, &r| mul(&p, &[-r, 1.0]))
    }

    #[test]
    fn recovers_known_real_roots_of_degree_10() {
        let truth = [-3.5, -2.0, -0.7, -0.1, 0.05, 0.3, 1.1, 2.5, 4.0, 7.25];
        let c = from_roots(&truth, 0.37);
        let roots = real_roots(&c);
        assert_eq!(roots.len(), truth.len(), "{roots:?}");
        for (r, t) in roots.iter().zip(truth.iter()) {
            assert!((r - t).abs() < 1e-9, "{r} vs {t}");
        }
    }

    #[test]
    fn complex_pairs_are_dropped() {
        // (x^2 + 1)(x - 2)(x + 0.5): only 2 and -0.5 are real.
        let c = mul(&[1.0, 0.0, 1.0], &from_roots(&[2.0, -0.5], 1.0));
        let roots = real_roots(&c);
        assert_eq!(roots.len(), 2, "{roots:?}");
        assert!((roots[0] + 0.5).abs() < 1e-12 && (roots[1] - 2.0).abs() < 1e-12);
    }

    #[test]
    fn near_double_root_is_kept() {
        // (x - 1)^2 - 1e-14 has two real roots 1 +- 1e-7; perturbed to +1e-14 it has a complex
        // pair 1 +- 1e-7 i which must still be reported (the real-root handling).
        let c = add_scaled(&mul(&[-1.0, 1.0], &[-1.0, 1.0]), 1.0, &[1e-14]);
        let c = mul(&c, &[3.0, 1.0]); // a cubic, so the companion path is used
        let roots = real_roots(&c);
        assert!(roots.iter().any(|r| (r - 1.0).abs() < 1e-6), "{roots:?}");
        assert!(roots.iter().any(|r| (r + 3.0).abs() < 1e-12), "{roots:?}");
    }

    #[test]
    fn degenerate_inputs() {
        assert!(real_roots(&[]).is_empty());
        assert!(real_roots(&[0.0, 0.0]).is_empty());
        assert!(real_roots(&[1.0, f64::NAN]).is_empty());
        // Vanishing leading coefficient: a "quartic" that is really linear.
        let r = real_roots(&[2.0, -1.0, 0.0, 0.0, 1e-30]);
        assert_eq!(r.len(), 1);
        assert!((r[0] - 2.0).abs() < 1e-12);
    }
}
