//! Sim(3): similarity transforms `x' = s R x + t` (rotation, translation, positive scale).
//!
//! Used where a trajectory or a point set lives in an arbitrary scale (monocular SLAM, evo's
//! `--align --correct_scale`). Tangent vectors are `[rho; theta; sigma]` (translation, rotation,
//! log-scale), extending the crate's SE(3) order; `scale = exp(sigma)`.
//!
//! # The exponential
//! The Lie-algebra element is the 4x4 matrix `X = [[K + sigma I, rho], [0, 0]]` (`K =
//! hat(theta)`), so `Exp = [[e^sigma Exp(theta), V rho], [0, 1]]` with
//!
//! ```text
//! V = sum_n (K + sigma I)^n / (n + 1)! = integral_0^1 e^(sigma u) Exp(u theta) du
//!   = A I + B K + C K^2,
//! A = (e^sigma - 1) / sigma,
//! B = integral_0^1 e^(sigma u) sin(t u) / t du,        C = integral_0^1 e^(sigma u) (1 - cos(t u)) / t^2 du
//! ```
//!
//! (`t = |theta|`). Closed forms of `B`, `C` follow from `integral e^((sigma + i t) u) du`; they
//! cancel catastrophically when `r^2 = sigma^2 + t^2` is small, so below `r = 0.5` the double
//! Taylor series of the integrals is summed instead.
//!
//! # The left Jacobian
//! The algebra's adjoint on `[rho; theta; sigma]` is
//! `ad_tau = [[K + sigma I, hat(rho), -rho], [0, K, 0], [0, 0, 0]]`, and
//! `J_l(tau) = sum_n ad_tau^n / (n + 1)! = integral_0^1 Ad(Exp(u tau)) du`. Both forms are block
//! upper triangular, so
//!
//! ```text
//! J_l = [[V(theta, sigma), Q, -W rho], [0, J_l(theta), 0], [0, 0, 1]],
//! Q = integral_0^1 hat(t(u)) Exp(u theta) du,      W rho = integral_0^1 t(u) du,
//! t(u) = V(u theta, u sigma) u rho                 (the translation of Exp(u tau)),
//! W = sum_n (K + sigma I)^n / (n + 2)! = integral_0^1 (1 - u) e^(sigma u) Exp(u theta) du.
//! ```
//!
//! The diagonal blocks are closed forms we already have. `Q` and `W rho` also have closed forms,
//! but `Q` expands into nine products `K^a hat(rho) K^b` with double-integral coefficients, each
//! needing its own series near `r = 0`; instead the (entire, smooth) integrands are integrated by
//! composite Gauss-Legendre quadrature, with enough panels that the quadrature error stays below
//! rounding (see `coupling_blocks`): 16 evaluations of `V` and `Exp` while
//! `|sigma| + 2 |theta| <= 6` (about 8 us per Jacobian on the shared dev machine), 16 more for each
//! further 6. Not meant for per-pixel loops.

use std::sync::OnceLock;

use nalgebra::{Matrix3, Matrix4, Vector3};

use super::se3::Se3;
use super::so3::{So3, hat, left_jacobian, left_jacobian_inverse, one_minus_cos_over_t2, sinc};
use crate::error::{Error, Result};

/// A Sim(3) tangent vector `[rho; theta; sigma]`.
pub type Vector7 = nalgebra::SVector<f64, 7>;

/// A 7x7 matrix acting on [`Vector7`] tangents.
pub type Matrix7 = nalgebra::SMatrix<f64, 7, 7>;

/// A similarity transform acting as `x' = scale * rotation * x + translation`.
///
/// `scale` must be finite and > 0 ([`Sim3::new`] checks it; code that writes the public field
/// directly takes that on itself: [`Sim3::log`] of a non-positive scale is NaN).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sim3 {
    /// Rotation part.
    pub rotation: So3,
    /// Translation part (applied after scaling and rotating).
    pub translation: Vector3<f64>,
    /// Scale factor, > 0.
    pub scale: f64,
}

impl Default for Sim3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl From<Se3> for Sim3 {
    fn from(t: Se3) -> Self {
        Self::from_se3(&t)
    }
}

impl Sim3 {
    /// The identity transform.
    pub fn identity() -> Self {
        Self {
            rotation: So3::identity(),
            translation: Vector3::zeros(),
            scale: 1.0,
        }
    }

    /// From its parts; errors unless `scale` is finite and > 0 and `translation` is finite.
    pub fn new(rotation: So3, translation: Vector3<f64>, scale: f64) -> Result<Self> {
        if !(scale.is_finite() && scale > 0.0) {
            return Err(Error::invalid("sim3 scale", format!("{scale} is not > 0")));
        }
        if !translation.iter().all(|x| x.is_finite()) {
            return Err(Error::invalid("sim3 translation", "not finite"));
        }
        Ok(Self {
            rotation,
            translation,
            scale,
        })
    }

    /// The rigid transform `t` with scale 1.
    pub fn from_se3(t: &Se3) -> Self {
        Self {
            rotation: t.rotation,
            translation: t.translation,
            scale: 1.0,
        }
    }

    /// Applies the transform to a point: `s R p + t`.
    pub fn transform_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation.act(p) * self.scale + self.translation
    }

    /// The inverse transform: `(1/s, R^T, -R^T t / s)`.
    pub fn inverse(&self) -> Self {
        let r_inv = self.rotation.inverse();
        let s_inv = 1.0 / self.scale;
        Self {
            rotation: r_inv,
            translation: -r_inv.act(&self.translation) * s_inv,
            scale: s_inv,
        }
    }

    /// The homogeneous 4x4 matrix `[[s R, t], [0, 1]]`.
    pub fn matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(self.rotation.matrix() * self.scale));
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }

    /// Exponential map of `[rho; theta; sigma]`: rotation `Exp(theta)`, scale `e^sigma`,
    /// translation `V(theta, sigma) rho` (module docs).
    pub fn exp(tau: &Vector7) -> Self {
        let rho = Vector3::new(tau[0], tau[1], tau[2]);
        let theta = Vector3::new(tau[3], tau[4], tau[5]);
        let sigma = tau[6];
        Self {
            rotation: So3::exp(&theta),
            translation: v_matrix(&theta, sigma) * rho,
            scale: sigma.exp(),
        }
    }

    /// Logarithm map: `[rho; theta; sigma]` with `|theta|` in [0, pi] and `sigma = ln(scale)`.
    pub fn log(&self) -> Vector7 {
        let theta = self.rotation.log();
        let sigma = self.scale.ln();
        // V is invertible whenever |theta| < 2 pi (its eigenvalues are A > 0 and
        // (e^(sigma +- i t) - 1) / (sigma +- i t), zero only at sigma = 0, t = 2 pi k, k != 0);
        // for |theta| <= pi it is well conditioned. Only non-finite input makes this fail.
        let rho = v_matrix(&theta, sigma)
            .try_inverse()
            .map_or(Vector3::from_element(f64::NAN), |v_inv| {
                v_inv * self.translation
            });
        let mut out = Vector7::zeros();
        out.fixed_rows_mut::<3>(0).copy_from(&rho);
        out.fixed_rows_mut::<3>(3).copy_from(&theta);
        out[6] = sigma;
        out
    }

    /// The adjoint acting on `[rho; theta; sigma]`: `T Exp(tau) T^-1 = Exp(Ad_T tau)`, with
    /// `Ad_T = [[s R, hat(t) R, -t], [0, R, 0], [0, 0, 1]]`.
    pub fn adjoint(&self) -> Matrix7 {
        let r = self.rotation.matrix();
        let mut ad = Matrix7::zeros();
        ad.fixed_view_mut::<3, 3>(0, 0).copy_from(&(r * self.scale));
        ad.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(hat(&self.translation) * r));
        ad.fixed_view_mut::<3, 1>(0, 6)
            .copy_from(&(-self.translation));
        ad.fixed_view_mut::<3, 3>(3, 3).copy_from(r);
        ad[(6, 6)] = 1.0;
        ad
    }

    /// The left Jacobian of Sim(3) for `tau = [rho; theta; sigma]`:
    /// `Exp(tau + d) ~ Exp(J_l(tau) d) Exp(tau)` to first order in `d` (module docs).
    ///
    /// With `sigma = 0` its `[rho; theta]` block is exactly [`Se3::left_jacobian`]; its sigma
    /// column `[-W rho; 0; 1]` is not zero even then (changing the scale moves the translation).
    pub fn left_jacobian(tau: &Vector7) -> Matrix7 {
        let (rho, theta, sigma) = split(tau);
        let (q, w_rho) = coupling_blocks(&rho, &theta, sigma);
        let mut out = Matrix7::zeros();
        out.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&v_matrix(&theta, sigma));
        out.fixed_view_mut::<3, 3>(0, 3).copy_from(&q);
        out.fixed_view_mut::<3, 1>(0, 6).copy_from(&(-w_rho));
        out.fixed_view_mut::<3, 3>(3, 3)
            .copy_from(&left_jacobian(&theta));
        out[(6, 6)] = 1.0;
        out
    }

    /// The inverse of [`Sim3::left_jacobian`], by its block structure:
    /// `[[V^-1, -V^-1 Q J^-1, V^-1 W rho], [0, J^-1, 0], [0, 0, 1]]`.
    ///
    /// Errors (`Degenerate`) for non-finite input and where `V` is numerically singular (its
    /// smallest singular value below `SINGULAR_V`), which happens only near `sigma = 0,
    /// |theta| = 2 pi k` (`k != 0`), where `J_l(theta)^-1` is singular too.
    pub fn left_jacobian_inverse(tau: &Vector7) -> Result<Matrix7> {
        let (rho, theta, sigma) = split(tau);
        let t = theta.norm();
        let smallest = v_smallest_singular_value(t, sigma);
        if !tau.iter().all(|x| x.is_finite()) || smallest.is_nan() || smallest < SINGULAR_V {
            return Err(Error::degenerate(
                "sim3 left jacobian inverse",
                format!(
                    "V(theta, sigma) is singular at |theta| {t}, sigma {sigma} \
                     (smallest singular value {smallest:e})"
                ),
            ));
        }
        let v_inv = v_matrix(&theta, sigma).try_inverse().ok_or_else(|| {
            Error::degenerate(
                "sim3 left jacobian inverse",
                "V(theta, sigma) is not invertible",
            )
        })?;
        let j_inv = left_jacobian_inverse(&theta);
        let (q, w_rho) = coupling_blocks(&rho, &theta, sigma);
        let mut out = Matrix7::zeros();
        out.fixed_view_mut::<3, 3>(0, 0).copy_from(&v_inv);
        out.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(-v_inv * q * j_inv));
        out.fixed_view_mut::<3, 1>(0, 6).copy_from(&(v_inv * w_rho));
        out.fixed_view_mut::<3, 3>(3, 3).copy_from(&j_inv);
        out[(6, 6)] = 1.0;
        Ok(out)
    }
}

/// Below this smallest singular value of `V` the Sim(3) left Jacobian counts as singular.
pub const SINGULAR_V: f64 = 1e-9;

/// The smallest singular value of `V(theta, sigma)`, or a lower bound of it that exceeds
/// [`SINGULAR_V`] by far.
///
/// `V` is a polynomial in the skew (hence normal) `K`, so its singular values are the moduli of
/// its eigenvalues: `A` (along `theta`) and `|(e^z - 1) / z|` with `z = sigma + i t`, where
/// `|e^z - 1|^2 = e^(2 sigma) - 2 e^sigma cos t + 1`. For `|z| < 1` the series
/// `(e^z - 1)/z = sum z^n / (n + 1)!` bounds that modulus below by `1 - (e - 2) = 3 - e`, so the
/// formula (0/0 at `z = 0`) is only used for `|z| >= 1`.
fn v_smallest_singular_value(t: f64, sigma: f64) -> f64 {
    let (a, _, _) = v_coefficients(t, sigma);
    let r2 = sigma * sigma + t * t;
    if r2 < 1.0 {
        return a.min(3.0 - std::f64::consts::E);
    }
    let s = sigma.exp();
    let modulus = ((s * s - 2.0 * s * t.cos() + 1.0).max(0.0) / r2).sqrt();
    a.min(modulus)
}

fn split(tau: &Vector7) -> (Vector3<f64>, Vector3<f64>, f64) {
    (
        Vector3::new(tau[0], tau[1], tau[2]),
        Vector3::new(tau[3], tau[4], tau[5]),
        tau[6],
    )
}

/// Gauss-Legendre nodes per quadrature panel.
const GAUSS_NODES: usize = 16;

/// Largest `(|sigma| + 2 |theta|) * panel width` allowed in [`coupling_blocks`].
const PANEL_EXPONENT: f64 = 6.0;

/// The `n = 16` Gauss-Legendre rule on [0, 1]: (node, weight) pairs, computed once.
///
/// The nodes are the roots of the Legendre polynomial `P_16`, found by Newton's method from
/// Chebyshev-like starting points; the weights are `2 / ((1 - x^2) P_16'(x)^2)`, halved for [0, 1].
fn gauss_legendre_unit() -> &'static [(f64, f64); GAUSS_NODES] {
    static RULE: OnceLock<[(f64, f64); GAUSS_NODES]> = OnceLock::new();
    RULE.get_or_init(|| {
        let n = GAUSS_NODES;
        let mut rule = [(0.0, 0.0); GAUSS_NODES];
        for i in 0..n.div_ceil(2) {
            let mut x = (std::f64::consts::PI * (i as f64 + 0.75) / (n as f64 + 0.5)).cos();
            let mut derivative = 1.0;
            for _ in 0..100 {
                // Three-term recurrence for P_n(x) and, from it, P_n'(x).
                let (mut p0, mut p1) = (1.0, x);
                for k in 2..=n {
                    let k = k as f64;
                    let p2 = ((2.0 * k - 1.0) * x * p1 - (k - 1.0) * p0) / k;
                    p0 = p1;
                    p1 = p2;
                }
                derivative = n as f64 * (x * p1 - p0) / (x * x - 1.0);
                let step = p1 / derivative;
                x -= step;
                if step.abs() < 1e-16 {
                    break;
                }
            }
            let weight = 2.0 / ((1.0 - x * x) * derivative * derivative);
            // Map [-1, 1] to [0, 1]; the rule is symmetric.
            rule[i] = (0.5 * (1.0 - x), 0.5 * weight);
            rule[n - 1 - i] = (0.5 * (1.0 + x), 0.5 * weight);
        }
        rule
    })
}

/// The coupling blocks of the left Jacobian (module docs):
/// `Q = integral_0^1 hat(t(u)) Exp(u theta) du` and `W rho = integral_0^1 t(u) du`.
///
/// The integrands are sums of `u^k e^(lambda u)` with `|Re lambda| <= |sigma|`,
/// `|Im lambda| <= 2 |theta|`. An `n`-node Gauss rule on a panel of width `h` errs by
/// `h^(2n+1) (n!)^4 / ((2n+1) ((2n)!)^3) max |f^(2n)|`, about `3e-55 (h r)^32` relative for
/// `n = 16` and `r = |sigma| + 2|theta|`; keeping `h r <= 6` bounds it by ~3e-30, far below
/// rounding. Tangents with `|theta| <= pi`, `|sigma| <= 1` need at most two panels.
fn coupling_blocks(
    rho: &Vector3<f64>,
    theta: &Vector3<f64>,
    sigma: f64,
) -> (Matrix3<f64>, Vector3<f64>) {
    let rate = sigma.abs() + 2.0 * theta.norm();
    // A non-finite rate gives NaN blocks (as the rest of the maps do for non-finite input), with a
    // single panel rather than an unbounded loop.
    let panels = if rate.is_finite() {
        ((rate / PANEL_EXPONENT).ceil() as usize).max(1)
    } else {
        1
    };
    let width = 1.0 / panels as f64;
    let mut q = Matrix3::zeros();
    let mut w_rho = Vector3::zeros();
    for panel in 0..panels {
        let start = panel as f64 * width;
        for &(node, weight) in gauss_legendre_unit() {
            let u = start + node * width;
            let translation = v_matrix(&(theta * u), sigma * u) * (rho * u);
            let rotation = So3::exp(&(theta * u));
            q += hat(&translation) * rotation.matrix() * (weight * width);
            w_rho += translation * (weight * width);
        }
    }
    (q, w_rho)
}

impl std::ops::Mul for Sim3 {
    type Output = Sim3;
    /// `(a * b)(x) = a(b(x))`.
    fn mul(self, rhs: Sim3) -> Sim3 {
        Sim3 {
            rotation: self.rotation * rhs.rotation,
            translation: self.rotation.act(&rhs.translation) * self.scale + self.translation,
            scale: self.scale * rhs.scale,
        }
    }
}

/// `V(theta, sigma) = A I + B K + C K^2` of the module docs.
fn v_matrix(theta: &Vector3<f64>, sigma: f64) -> Matrix3<f64> {
    let (a, b, c) = v_coefficients(theta.norm(), sigma);
    let k = hat(theta);
    Matrix3::identity() * a + k * b + k * k * c
}

/// Below this `r = sqrt(sigma^2 + t^2)` the coefficients of `V` are summed as series.
const SERIES_RADIUS: f64 = 0.5;

/// Total degree (in sigma and t) at which the series are truncated: the omitted terms are bounded
/// by `(|sigma| + t)^17 / 17! < 1e-17` for `r < 0.5`.
const SERIES_DEGREE: usize = 16;

/// `(A, B, C)` of `V` for rotation angle `t >= 0` and log-scale `sigma`.
fn v_coefficients(t: f64, sigma: f64) -> (f64, f64, f64) {
    if sigma * sigma + t * t < SERIES_RADIUS * SERIES_RADIUS {
        v_series(t, sigma)
    } else {
        v_closed(t, sigma)
    }
}

/// The closed forms of `A`, `B`, `C`; accurate for `r >= SERIES_RADIUS`.
fn v_closed(t: f64, sigma: f64) -> (f64, f64, f64) {
    let r2 = sigma * sigma + t * t;
    let s = sigma.exp();
    // A = (e^sigma - 1)/sigma through expm1 (no cancellation); A -> 1 as sigma -> 0.
    let a = if sigma.abs() < 1e-5 {
        1.0 + sigma * (0.5 + sigma / 6.0)
    } else {
        sigma.exp_m1() / sigma
    };
    let cos_t = t.cos();
    // B = [s sigma sinc(t) + 1 - s cos t] / r^2, C = [s sigma (1 - cos t)/t^2 + A - s sinc(t)] / r^2,
    // both from Re/Im of (e^(sigma + i t) - 1) / (sigma + i t), with the 1/t and 1/t^2 divisions
    // folded into sinc and (1 - cos t)/t^2 so that t = 0 needs no branch. Here r >= 0.5, so the
    // numerators (of order r^2 at least) are far from cancelling.
    let sinc_t = sinc(t);
    let b = (s * sigma * sinc_t + 1.0 - s * cos_t) / r2;
    let c = (s * sigma * one_minus_cos_over_t2(t) + a - s * sinc_t) / r2;
    (a, b, c)
}

/// The double Taylor series of `A`, `B`, `C` (module docs), summed over total degree
/// `m + 2k <= SERIES_DEGREE` of `sigma^m t^(2k)`:
/// `B = sum sigma^m / m! (-1)^k t^(2k) / (2k + 1)! / (m + 2k + 2)`,
/// `C = sum sigma^m / m! (-1)^k t^(2k) / (2k + 2)! / (m + 2k + 3)`,
/// `A = sum sigma^m / (m + 1)!`.
fn v_series(t: f64, sigma: f64) -> (f64, f64, f64) {
    let t2 = t * t;
    let (mut a, mut b, mut c) = (0.0, 0.0, 0.0);
    let mut sigma_term = 1.0; // sigma^m / m!
    for m in 0..=SERIES_DEGREE {
        a += sigma_term / (m as f64 + 1.0);
        // k-series for this m: t_term = (-1)^k t^(2k) / (2k + 1)!, with (2k + 2)! = (2k + 1)! (2k + 2).
        let mut t_term = 1.0;
        let mut k = 0;
        while m + 2 * k <= SERIES_DEGREE {
            let deg = (m + 2 * k) as f64;
            b += sigma_term * t_term / (deg + 2.0);
            c += sigma_term * t_term / (2.0 * k as f64 + 2.0) / (deg + 3.0);
            t_term *= -t2 / ((2.0 * k as f64 + 2.0) * (2.0 * k as f64 + 3.0));
            k += 1;
        }
        sigma_term *= sigma / (m as f64 + 1.0);
    }
    (a, b, c)
}

#[cfg(test)]
mod tests;
