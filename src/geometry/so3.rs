//! SO(3): rotations as orthonormal 3x3 matrices, with exp/log maps and the left Jacobian.
//!
//! `exp` is Rodrigues' formula `R = I + a(t) K + b(t) K^2` (K = hat(omega), t = |omega|);
//! `log` is stable over the whole range, including angles near pi, where the usual
//! `(R - R^T) / (2 sin t)` formula loses all precision (there the axis is taken from the
//! symmetric part `R + R^T`).
//!
//! # Numerics
//! Every coefficient is evaluated to ~1e-15 relative accuracy at every angle, without
//! catastrophic cancellation: `(1 - cos t) / t^2` as `sinc(t/2)^2 / 2` (no subtraction at all),
//! `(t - sin t) / t^3` by its Taylor series below `SERIES_ANGLE` (1 rad), and the other coefficients
//! (here and in SE(3)) rewritten in terms of these two.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::error::{Error, Result};

/// Below this angle (radians) the removable singularities of `sin(t) / t` and
/// `t / sin(t)` are evaluated by their Taylor series.
pub(crate) const SMALL_ANGLE: f64 = 1e-5;

/// Below this angle (radians) `(t - sin t) / t^3`, whose closed form subtracts nearly equal
/// numbers (relative error ~ 6 eps / t^2), is summed as its Taylor series.
pub(crate) const SERIES_ANGLE: f64 = 1.0;

/// How far (max abs entry of `R^T R - I`, and `|det R - 1|`) a matrix may be from a rotation and
/// still be accepted by [`So3::from_matrix`]. Loose enough for poses printed with 6-7 significant
/// digits (KITTI, TUM files), tight enough to reject a scaled matrix or a reflection.
pub const ROTATION_TOLERANCE: f64 = 1e-3;

/// The skew-symmetric ("hat") matrix of `v`: `hat(v) * w = v x w`.
pub fn hat(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// The inverse of [`hat`]: the vector of a skew-symmetric matrix (of its antisymmetric part, when
/// `m` is not exactly skew-symmetric).
pub fn vee(m: &Matrix3<f64>) -> Vector3<f64> {
    Vector3::new(
        m[(2, 1)] - m[(1, 2)],
        m[(0, 2)] - m[(2, 0)],
        m[(1, 0)] - m[(0, 1)],
    ) * 0.5
}

/// `sin(t) / t`, exact to rounding for every `t` (Taylor series near 0).
pub(crate) fn sinc(t: f64) -> f64 {
    if t.abs() < SMALL_ANGLE {
        // The next term, t^4 / 120, is < 1e-22.
        1.0 - t * t / 6.0
    } else {
        t.sin() / t
    }
}

/// `(1 - cos t) / t^2`, computed as `2 sin^2(t/2) / t^2 = sinc(t/2)^2 / 2`, which never subtracts.
pub(crate) fn one_minus_cos_over_t2(t: f64) -> f64 {
    let s = sinc(0.5 * t);
    0.5 * s * s
}

/// `(t - sin t) / t^3`.
pub(crate) fn t_minus_sin_over_t3(t: f64) -> f64 {
    if t.abs() < SERIES_ANGLE {
        // sum_n (-1)^n t^(2n) / (2n + 3)!, n = 0..=9; the first omitted term is < 1/23! < 4e-23.
        let t2 = t * t;
        let mut sum = 0.0;
        let mut term = 1.0 / 6.0;
        for n in 0..10u32 {
            sum += term;
            term *= -t2 / f64::from((2 * n + 4) * (2 * n + 5));
        }
        sum
    } else {
        (t - t.sin()) / (t * t * t)
    }
}

/// `(1 - (t/2) cot(t/2)) / t^2`, the `K^2` coefficient of the inverse left Jacobian.
///
/// With `x = t/2`: `1 - x cot x = (sin x - x cos x) / sin x` and
/// `sin x - x cos x = x (1 - cos x) - (x - sin x) = x^3 [(1 - cos x)/x^2 - (x - sin x)/x^3]`, so
/// the coefficient is `[(1 - cos x)/x^2 - (x - sin x)/x^3] / (4 sinc x)`: a difference of two
/// accurate terms near 1/2 and 1/6, which never cancels.
fn inverse_jacobian_coeff(t: f64) -> f64 {
    let x = 0.5 * t;
    (one_minus_cos_over_t2(x) - t_minus_sin_over_t3(x)) / (4.0 * sinc(x))
}

/// A 3D rotation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct So3 {
    matrix: Matrix3<f64>,
}

impl Default for So3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl So3 {
    /// The identity rotation.
    pub fn identity() -> Self {
        Self {
            matrix: Matrix3::identity(),
        }
    }

    /// Wraps a rotation matrix, projecting it onto the nearest rotation (Frobenius norm).
    ///
    /// Errors if the matrix is not finite or is far from a rotation (`|det - 1|` or any entry of
    /// `R^T R - I` beyond `ROTATION_TOLERANCE`), since silently "fixing" a reflection or a
    /// scaled matrix would hide a caller's convention bug.
    pub fn from_matrix(m: &Matrix3<f64>) -> Result<Self> {
        if !m.iter().all(|x| x.is_finite()) {
            return Err(Error::invalid(
                "rotation matrix",
                "contains NaN or infinity",
            ));
        }
        let det = m.determinant();
        let ortho_err = (m.transpose() * m - Matrix3::identity()).abs().max();
        if (det - 1.0).abs() > ROTATION_TOLERANCE || ortho_err > ROTATION_TOLERANCE {
            return Err(Error::invalid(
                "rotation matrix",
                format!("not a rotation (det {det:.6}, max |R^T R - I| {ortho_err:.2e})"),
            ));
        }
        Ok(Self::from_matrix_unchecked(m))
    }

    /// Wraps a matrix known to be (close to) a rotation, projecting it onto SO(3): the rotation
    /// nearest to `m` in the Frobenius norm (the orthogonal polar factor), by Newton's iteration
    /// for the polar decomposition (`X <- (X + X^-T) / 2`, or its inverse-free Newton-Schulz form
    /// `X <- X (3I - X^T X) / 2` once close). No checks: a matrix with `det <= 0` has no rotation
    /// as polar factor and gets the (proper) rotation of a normalised quaternion extraction
    /// instead; a non-finite matrix gives NaNs.
    pub fn from_matrix_unchecked(m: &Matrix3<f64>) -> Self {
        let quaternion_rotation = |x: &Matrix3<f64>| {
            // Shepperd's extraction does not normalise for a non-rotation input; do it here (a
            // zero quaternion, e.g. from the zero matrix, gives the identity).
            let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*x))
                .into_inner();
            let n = q.norm();
            if !n.is_finite() {
                Matrix3::from_element(f64::NAN)
            } else if n == 0.0 {
                Matrix3::identity()
            } else {
                UnitQuaternion::from_quaternion(q)
                    .to_rotation_matrix()
                    .into_inner()
            }
        };
        let det = m.determinant();
        if det.is_nan() || det <= 0.0 {
            return Self {
                matrix: quaternion_rotation(m),
            };
        }
        let mut x = *m;
        let mut prev_err = f64::INFINITY;
        // Quadratic convergence: ~4 iterations from an orthogonality error of 1e-3; the cap only
        // matters for badly conditioned input (each unscaled Newton step gains ~1 bit there).
        for _ in 0..64 {
            let e = Matrix3::identity() - x.transpose() * x;
            let err = e.abs().max();
            // Done at the rounding floor, or once rounding stops the error from shrinking.
            if err <= 2.0 * f64::EPSILON || (err < 1e-12 && err >= prev_err) {
                return Self { matrix: x };
            }
            prev_err = err;
            x = if err < 0.1 {
                x * (Matrix3::identity() + e * 0.5)
            } else {
                match x.try_inverse() {
                    Some(inv) => (x + inv.transpose()) * 0.5,
                    None => break,
                }
            };
        }
        Self {
            matrix: quaternion_rotation(&x),
        }
    }

    /// From a Hamilton quaternion in (w, x, y, z) order; it is normalised. Errors on a zero or
    /// non-finite quaternion.
    pub fn from_quaternion_wxyz(q: [f64; 4]) -> Result<Self> {
        let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
        if !n.is_finite() || n < 1e-12 {
            return Err(Error::invalid(
                "quaternion (w, x, y, z)",
                format!("degenerate (norm {n})"),
            ));
        }
        let uq = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
        Ok(Self {
            matrix: uq.to_rotation_matrix().into_inner(),
        })
    }

    /// The Hamilton quaternion in (w, x, y, z) order, unit norm, with `w >= 0`.
    pub fn quaternion_wxyz(&self) -> [f64; 4] {
        let rot = Rotation3::from_matrix_unchecked(self.matrix);
        let q = UnitQuaternion::from_rotation_matrix(&rot);
        let s = if q.w < 0.0 { -1.0 } else { 1.0 };
        [s * q.w, s * q.i, s * q.j, s * q.k]
    }

    /// The rotation matrix.
    pub fn matrix(&self) -> &Matrix3<f64> {
        &self.matrix
    }

    /// Exponential map: rotation by `|omega|` radians about `omega / |omega|` (Rodrigues).
    /// A non-finite `omega` gives a NaN matrix.
    pub fn exp(omega: &Vector3<f64>) -> Self {
        let theta = omega.norm();
        let k = hat(omega);
        let a = sinc(theta);
        let b = one_minus_cos_over_t2(theta);
        Self {
            matrix: Matrix3::identity() + k * a + k * k * b,
        }
    }

    /// Logarithm map: the rotation vector `omega` with `|omega|` in [0, pi]. At exactly pi both
    /// signs of the axis are valid; one is returned.
    pub fn log(&self) -> Vector3<f64> {
        let r = &self.matrix;
        let cos_theta = ((r.trace() - 1.0) * 0.5).clamp(-1.0, 1.0);
        let axis_sin = vee(r); // = sin(theta) * axis
        let sin_theta = axis_sin.norm();
        // atan2 of both parts is accurate everywhere, unlike acos near 0 and pi.
        let theta = sin_theta.atan2(cos_theta);
        if cos_theta > -0.7 {
            // theta < ~2.35: sin(theta) >= 0.7 or theta small; theta / sin(theta) is well
            // conditioned (its singularity at 0 is removable: 1 / sinc).
            return axis_sin / sinc(theta);
        }
        // Near pi: (R + R^T)/2 - cos(t) I = (1 - cos t) a a^T. Take the best-conditioned column
        // of a a^T (largest diagonal entry a_i^2 >= 1/3) for the axis, then fix the sign from the
        // antisymmetric part, which still carries sin(t) a with full relative precision.
        let sym = (r + r.transpose()) * 0.5 - Matrix3::identity() * cos_theta;
        let diag = Vector3::new(sym[(0, 0)], sym[(1, 1)], sym[(2, 2)]);
        let i = diag.imax();
        let mut axis = Vector3::new(sym[(0, i)], sym[(1, i)], sym[(2, i)]);
        axis /= axis.norm();
        if axis.dot(&axis_sin) < 0.0 {
            axis = -axis;
        }
        axis * theta
    }

    /// The inverse rotation.
    pub fn inverse(&self) -> Self {
        Self {
            matrix: self.matrix.transpose(),
        }
    }

    /// Rotates a vector.
    pub fn act(&self, v: &Vector3<f64>) -> Vector3<f64> {
        self.matrix * v
    }

    /// Rotation angle in radians, in [0, pi], computed stably from the quaternion
    /// (`2 atan2(|v|, |w|)`), not from `acos` of the trace.
    pub fn angle(&self) -> f64 {
        let q = self.quaternion_wxyz();
        let v = (q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
        2.0 * v.atan2(q[0].abs())
    }
}

impl std::ops::Mul for So3 {
    type Output = So3;
    fn mul(self, rhs: So3) -> So3 {
        So3 {
            matrix: self.matrix * rhs.matrix,
        }
    }
}

/// The left Jacobian of SO(3), `J_l(omega) = I + (1 - cos t)/t^2 K + (t - sin t)/t^3 K^2`:
/// `Exp(omega + d) ~ Exp(J_l(omega) d) Exp(omega)` to first order in `d`.
/// It is also the `V` matrix of the SE(3) exponential (`t = J_l(theta) rho`).
pub fn left_jacobian(omega: &Vector3<f64>) -> Matrix3<f64> {
    let theta = omega.norm();
    let k = hat(omega);
    Matrix3::identity() + k * one_minus_cos_over_t2(theta) + k * k * t_minus_sin_over_t3(theta)
}

/// The inverse of [`left_jacobian`], in closed form:
/// `I - K/2 + (1 - (t/2) cot(t/2))/t^2 K^2`. Singular at `t = 2 pi`; finite for `t <= pi`.
pub fn left_jacobian_inverse(omega: &Vector3<f64>) -> Matrix3<f64> {
    let theta = omega.norm();
    let k = hat(omega);
    Matrix3::identity() - k * 0.5 + k * k * inverse_jacobian_coeff(theta)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::test_support::expm;
    use crate::rng::SplitMix64;
    use std::f64::consts::PI;

    /// The rotation angles every round-trip test visits, including both ends of the branches.
    const ANGLES: [f64; 11] = [
        0.0,
        1e-12,
        1e-9,
        1e-6,
        1e-3,
        0.1,
        1.0,
        3.0,
        PI - 1e-3,
        PI - 1e-6,
        PI,
    ];

    fn max_abs(m: &Matrix3<f64>) -> f64 {
        m.abs().max()
    }

    #[test]
    fn hat_vee_cross_product() {
        let v = Vector3::new(0.3, -1.2, 2.5);
        let w = Vector3::new(-0.7, 0.4, 1.1);
        assert!((hat(&v) * w - v.cross(&w)).norm() < 1e-15);
        assert_eq!(vee(&hat(&v)), v);
    }

    #[test]
    fn exp_matches_matrix_exponential() {
        let mut rng = SplitMix64::new(1);
        for &t in &ANGLES {
            for _ in 0..5 {
                let omega = rng.unit3() * t;
                let reference = expm(&hat(&omega));
                let err = max_abs(&(So3::exp(&omega).matrix() - reference));
                assert!(err < 4e-15, "theta {t}: |Exp - expm| = {err:e}");
            }
        }
    }

    #[test]
    fn log_exp_round_trip_over_all_angles() {
        let mut rng = SplitMix64::new(2);
        let mut worst = 0.0f64;
        for &t in &ANGLES {
            for _ in 0..20 {
                let omega = rng.unit3() * t;
                let r = So3::exp(&omega);
                let back = r.log();
                // At exactly pi, -omega is an equally valid logarithm.
                let err = if t == PI {
                    (back - omega).norm().min((back + omega).norm())
                } else {
                    (back - omega).norm()
                };
                worst = worst.max(err);
                assert!(err < 1e-14, "theta {t}: |log(exp(w)) - w| = {err:e}");
                assert!(back.norm() <= PI + 1e-15);
                // exp(log(R)) = R.
                let err_r = max_abs(&(So3::exp(&back).matrix() - r.matrix()));
                assert!(err_r < 1e-15, "theta {t}: |exp(log(R)) - R| = {err_r:e}");
            }
        }
        eprintln!("so3 log/exp worst round-trip error {worst:.2e}");
    }

    #[test]
    fn log_near_pi_recovers_axis_and_angle() {
        // A case where the antisymmetric part is ~1e-9: the naive formula would lose ~7 digits.
        let axis = Vector3::new(1.0, 2.0, -2.0) / 3.0;
        let omega = axis * (PI - 1e-9);
        let back = So3::exp(&omega).log();
        assert!((back - omega).norm() < 1e-14, "{}", (back - omega).norm());
    }

    #[test]
    fn angle_is_the_norm_of_the_log() {
        let mut rng = SplitMix64::new(3);
        for &t in &ANGLES {
            let r = So3::exp(&(rng.unit3() * t));
            assert!((r.angle() - t).abs() < 1e-15, "{t}: {}", r.angle());
        }
    }

    #[test]
    fn quaternion_order_is_w_x_y_z() {
        // 90 degrees about z: q = (cos 45, 0, 0, sin 45), R maps x to y.
        let r = So3::exp(&Vector3::new(0.0, 0.0, PI / 2.0));
        let q = r.quaternion_wxyz();
        let h = std::f64::consts::FRAC_1_SQRT_2;
        for (a, b) in q.iter().zip([h, 0.0, 0.0, h]) {
            assert!((a - b).abs() < 1e-15, "{q:?}");
        }
        let from_q = So3::from_quaternion_wxyz([h, 0.0, 0.0, h]).unwrap();
        assert!(max_abs(&(from_q.matrix() - r.matrix())) < 1e-15);
        assert!((from_q.act(&Vector3::x()) - Vector3::y()).norm() < 1e-15);
    }

    #[test]
    fn quaternion_round_trips_and_normalises() {
        let mut rng = SplitMix64::new(4);
        for &t in &ANGLES {
            let r = So3::exp(&(rng.unit3() * t));
            let q = r.quaternion_wxyz();
            assert!(q[0] >= 0.0);
            let n: f64 = q.iter().map(|x| x * x).sum();
            assert!((n - 1.0).abs() < 1e-15);
            let back = So3::from_quaternion_wxyz(q).unwrap();
            assert!(max_abs(&(back.matrix() - r.matrix())) < 1e-15, "theta {t}");
            // A scaled, sign-flipped quaternion is the same rotation.
            let scaled = So3::from_quaternion_wxyz(q.map(|x| -3.0 * x)).unwrap();
            assert!(max_abs(&(scaled.matrix() - r.matrix())) < 1e-15);
        }
        assert!(So3::from_quaternion_wxyz([0.0; 4]).is_err());
        assert!(So3::from_quaternion_wxyz([f64::NAN, 0.0, 0.0, 1.0]).is_err());
        assert!(So3::from_quaternion_wxyz([f64::INFINITY, 0.0, 0.0, 1.0]).is_err());
    }

    #[test]
    fn from_matrix_rejects_non_rotations() {
        let r = So3::exp(&Vector3::new(0.3, -0.2, 0.9));
        assert!(So3::from_matrix(r.matrix()).is_ok());
        let reflection = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0)) * r.matrix();
        assert!(So3::from_matrix(&reflection).is_err());
        assert!(So3::from_matrix(&(r.matrix() * 1.01)).is_err());
        assert!(So3::from_matrix(&(r.matrix() * -1.0)).is_err());
        let mut nan = *r.matrix();
        nan[(1, 2)] = f64::NAN;
        assert!(So3::from_matrix(&nan).is_err());
        let mut inf = *r.matrix();
        inf[(0, 0)] = f64::INFINITY;
        assert!(So3::from_matrix(&inf).is_err());
        assert!(So3::from_matrix(&Matrix3::zeros()).is_err());
    }

    #[test]
    fn from_matrix_projects_to_the_nearest_rotation() {
        // R (I + S) with S symmetric: the polar factor is exactly R, so the projection must remove
        // the first-order perturbation, not just renormalise it.
        let r = So3::exp(&Vector3::new(-1.1, 0.4, 2.0));
        let s = Matrix3::new(1.0, 0.3, -0.2, 0.3, -0.5, 0.1, -0.2, 0.1, 0.7) * 2e-4;
        let m = r.matrix() * (Matrix3::identity() + s);
        let p = So3::from_matrix(&m).unwrap();
        let err = max_abs(&(p.matrix() - r.matrix()));
        assert!(err < 1e-14, "projection error {err:e}");
        let ortho = max_abs(&(p.matrix().transpose() * p.matrix() - Matrix3::identity()));
        assert!(ortho < 1e-15);
    }

    #[test]
    fn from_matrix_unchecked_always_gives_a_rotation() {
        let r = So3::exp(&Vector3::new(0.5, -0.1, 0.2));
        // An exact rotation is kept as is.
        assert!(max_abs(&(So3::from_matrix_unchecked(r.matrix()).matrix() - r.matrix())) < 1e-16);
        // Scaled: the polar factor is the rotation itself.
        let scaled = So3::from_matrix_unchecked(&(r.matrix() * 3.0));
        assert!(max_abs(&(scaled.matrix() - r.matrix())) < 1e-15);
        // A reflection or a singular matrix has no rotation as polar factor; the fallback is
        // still a proper rotation.
        let reflection = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0)) * r.matrix();
        for m in [reflection, Matrix3::zeros()] {
            let p = So3::from_matrix_unchecked(&m);
            assert!((p.matrix().determinant() - 1.0).abs() < 1e-14);
            assert!(max_abs(&(p.matrix().transpose() * p.matrix() - Matrix3::identity())) < 1e-14);
        }
        // NaN in, NaN out (and no endless loop).
        let nan = So3::from_matrix_unchecked(&Matrix3::from_element(f64::NAN));
        assert!(nan.matrix()[(0, 0)].is_nan());
    }

    #[test]
    fn left_jacobian_by_finite_differences() {
        // Exp(omega + h e_i) Exp(omega)^-1 = Exp(h J_l e_i + O(h^2)); central differences of the
        // log cancel the O(h^2) term.
        let mut rng = SplitMix64::new(5);
        let h = 1e-6;
        for &t in &[0.0, 1e-9, 1e-4, 0.05, 0.5, 2.0, 3.0, PI - 1e-3] {
            let omega = rng.unit3() * t;
            let inv = So3::exp(&omega).inverse();
            let mut fd = Matrix3::zeros();
            for i in 0..3 {
                let mut d = Vector3::zeros();
                d[i] = h;
                let plus = (So3::exp(&(omega + d)) * inv).log();
                let minus = (So3::exp(&(omega - d)) * inv).log();
                fd.set_column(i, &((plus - minus) / (2.0 * h)));
            }
            let err = max_abs(&(fd - left_jacobian(&omega)));
            assert!(err < 1e-8, "theta {t}: |J_l - FD| = {err:e}");
        }
    }

    #[test]
    fn left_jacobian_matches_its_series_definition() {
        // J_l = sum_n K^n / (n + 1)!, summed directly (independent of the closed form and its
        // branches), checked on both sides of SERIES_ANGLE and SMALL_ANGLE.
        let mut rng = SplitMix64::new(6);
        for &t in &[
            1e-6,
            SMALL_ANGLE * 0.99,
            SMALL_ANGLE * 1.01,
            0.099,
            0.101,
            1.0,
        ] {
            let omega = rng.unit3() * t;
            let k = hat(&omega);
            let mut term = Matrix3::identity();
            let mut sum = Matrix3::identity();
            for n in 1..40 {
                term = term * k / (n as f64 + 1.0);
                sum += term;
            }
            let err = max_abs(&(sum - left_jacobian(&omega)));
            assert!(err < 3e-16, "theta {t}: {err:e}");
        }
    }

    #[test]
    fn left_jacobian_inverse_is_the_inverse() {
        let mut rng = SplitMix64::new(7);
        for &t in &ANGLES {
            let omega = rng.unit3() * t;
            let prod = left_jacobian_inverse(&omega) * left_jacobian(&omega);
            let err = max_abs(&(prod - Matrix3::identity()));
            assert!(err < 1e-14, "theta {t}: {err:e}");
        }
    }

    #[test]
    fn coefficients_match_their_closed_forms() {
        // Where the closed forms are well conditioned (t >= 1: relative error ~ 1e-15), the
        // series and the rewritten forms must agree with them.
        for &t in &[SERIES_ANGLE, 1.5, 2.5, PI] {
            let series = t_minus_sin_over_t3(t * (1.0 - 1e-15));
            let closed = (t - t.sin()) / t.powi(3);
            assert!(
                (series - closed).abs() < 3e-15 * closed,
                "t {t}: {series} vs {closed}"
            );
            let inv = inverse_jacobian_coeff(t);
            let half = 0.5 * t;
            let closed = (1.0 - half / half.tan()) / (t * t);
            assert!(
                (inv - closed).abs() < 3e-15 * closed,
                "t {t}: {inv} vs {closed}"
            );
            let h = one_minus_cos_over_t2(t);
            assert!((h - (1.0 - t.cos()) / (t * t)).abs() < 3e-16);
        }
        // Limits at 0.
        assert!((t_minus_sin_over_t3(0.0) - 1.0 / 6.0).abs() < 1e-16);
        assert!((inverse_jacobian_coeff(0.0) - 1.0 / 12.0).abs() < 1e-16);
        assert!((one_minus_cos_over_t2(0.0) - 0.5).abs() < 1e-16);
    }

    #[test]
    fn composition_and_inverse() {
        let a = So3::exp(&Vector3::new(0.2, 0.5, -0.3));
        let b = So3::exp(&Vector3::new(-1.0, 0.1, 0.8));
        let v = Vector3::new(1.0, -2.0, 0.5);
        assert!(((a * b).act(&v) - a.act(&b.act(&v))).norm() < 1e-15);
        assert!(max_abs(&((a * a.inverse()).matrix() - Matrix3::identity())) < 1e-15);
    }
}
