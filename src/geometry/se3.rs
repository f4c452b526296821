//! SE(3): rigid transforms. Stored as (R, t) acting as `x' = R x + t`.
//!
//! Tangent vectors are `tau = [rho; theta]` (translation part first), and the crate's pose update
//! is the left update `T <- Exp(tau) * T`.
//!
//! # The derivative every pose optimiser uses
//! For a camera-frame point `p_c = T_cw p_w`, perturbing the pose on the left gives
//! `Exp(tau) T_cw p_w = p_c + rho + theta x p_c + O(|tau|^2)`, so
//!
//! ```text
//! d(Exp(tau) T_cw p_w) / d tau |_(tau = 0) = [ I_3 | -hat(p_c) ]      (3 x 6, columns rho, theta)
//! ```
//!
//! ([`left_update_point_jacobian`]). The rasterizer chains its image-space gradients through this
//! matrix to get the pose gradient; it depends only on the transformed point, not on `T_cw`.

use nalgebra::{Matrix3, Matrix3x6, Matrix4, Matrix6, Vector3, Vector6};

use super::so3::{
    So3, hat, left_jacobian, left_jacobian_inverse, one_minus_cos_over_t2, sinc,
    t_minus_sin_over_t3,
};
use crate::error::{Error, Result};

/// A rigid transform. As a camera pose the crate stores `T_cw` (camera-from-world).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Se3 {
    /// Rotation part.
    pub rotation: So3,
    /// Translation part.
    pub translation: Vector3<f64>,
}

impl Se3 {
    /// The identity transform.
    pub fn identity() -> Self {
        Self {
            rotation: So3::identity(),
            translation: Vector3::zeros(),
        }
    }

    /// From a rotation and translation.
    pub fn new(rotation: So3, translation: Vector3<f64>) -> Self {
        Self {
            rotation,
            translation,
        }
    }

    /// Exponential map of `tau = [rho; theta]`: `R = Exp(theta)`, `t = J_l(theta) rho`.
    pub fn exp(tau: &Vector6<f64>) -> Self {
        let rho = Vector3::new(tau[0], tau[1], tau[2]);
        let theta = Vector3::new(tau[3], tau[4], tau[5]);
        Self {
            rotation: So3::exp(&theta),
            translation: left_jacobian(&theta) * rho,
        }
    }

    /// Logarithm map: `tau = [rho; theta]` with `|theta|` in [0, pi].
    pub fn log(&self) -> Vector6<f64> {
        let theta = self.rotation.log();
        let rho = left_jacobian_inverse(&theta) * self.translation;
        Vector6::new(rho.x, rho.y, rho.z, theta.x, theta.y, theta.z)
    }

    /// The inverse transform.
    pub fn inverse(&self) -> Self {
        let r_inv = self.rotation.inverse();
        Self {
            rotation: r_inv,
            translation: -(r_inv.act(&self.translation)),
        }
    }

    /// For a camera-from-world pose `T_cw`: the camera centre in world coordinates, `-R^T t`
    /// (the translation of `T_wc`).
    pub fn camera_centre(&self) -> Vector3<f64> {
        -(self.rotation.inverse().act(&self.translation))
    }

    /// Applies the transform to a point.
    pub fn transform_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation.act(p) + self.translation
    }

    /// The homogeneous 4x4 matrix.
    pub fn matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(self.rotation.matrix());
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }

    /// From a homogeneous 4x4 matrix; errors when the last row is not (0 0 0 1) or the rotation
    /// block is not a rotation.
    pub fn from_matrix(m: &Matrix4<f64>) -> Result<Self> {
        let last = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
        if last
            .iter()
            .zip([0.0, 0.0, 0.0, 1.0])
            .any(|(a, b)| a.is_nan() || (a - b).abs() > 1e-9)
        {
            return Err(Error::invalid(
                "4x4 transform",
                format!("last row is {last:?}"),
            ));
        }
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let t: Vector3<f64> = m.fixed_view::<3, 1>(0, 3).into_owned();
        if !t.iter().all(|x| x.is_finite()) {
            return Err(Error::invalid("4x4 transform", "translation is not finite"));
        }
        Ok(Self {
            rotation: So3::from_matrix(&r)?,
            translation: t,
        })
    }

    /// From the 12 numbers of a row-major 3x4 matrix `[R | t]` (the KITTI pose-file layout);
    /// errors as [`Se3::from_matrix`].
    pub fn from_rows_3x4(v: &[f64; 12]) -> Result<Self> {
        let m = Matrix4::new(
            v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8], v[9], v[10], v[11], 0.0, 0.0,
            0.0, 1.0,
        );
        Self::from_matrix(&m)
    }

    /// The 12 numbers of the row-major 3x4 matrix `[R | t]`.
    pub fn to_rows_3x4(&self) -> [f64; 12] {
        let m = self.matrix();
        let mut out = [0.0; 12];
        for r in 0..3 {
            for c in 0..4 {
                out[r * 4 + c] = m[(r, c)];
            }
        }
        out
    }

    /// The adjoint `Ad_T` acting on `[rho; theta]`: `T Exp(tau) T^-1 = Exp(Ad_T tau)`.
    pub fn adjoint(&self) -> Matrix6<f64> {
        let r = self.rotation.matrix();
        let mut ad = Matrix6::zeros();
        ad.fixed_view_mut::<3, 3>(0, 0).copy_from(r);
        ad.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(hat(&self.translation) * r));
        ad.fixed_view_mut::<3, 3>(3, 3).copy_from(r);
        ad
    }

    /// The left update used everywhere in the crate: `Exp(tau) * self`.
    pub fn left_update(&self, tau: &Vector6<f64>) -> Self {
        Se3::exp(tau) * *self
    }

    /// The left Jacobian of SE(3) for `tau = [rho; theta]`:
    /// `Exp(tau + d) ~ Exp(J_l(tau) d) Exp(tau)` to first order in `d`.
    ///
    /// `J_l = [[J_l(theta), Q], [0, J_l(theta)]]` with `Q(rho, theta)` of Barfoot and Furgale
    /// ("Associating uncertainty with three-dimensional poses for use in estimation problems",
    /// T-RO 2014; their `xi = [rho; phi]` is ordered as ours). Verified by finite differences in
    /// the tests.
    pub fn left_jacobian(tau: &Vector6<f64>) -> Matrix6<f64> {
        let (rho, theta) = split(tau);
        let j = left_jacobian(&theta);
        let mut out = Matrix6::zeros();
        out.fixed_view_mut::<3, 3>(0, 0).copy_from(&j);
        out.fixed_view_mut::<3, 3>(3, 3).copy_from(&j);
        out.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&q_matrix(&rho, &theta));
        out
    }

    /// The inverse of [`Se3::left_jacobian`], by its block structure:
    /// `[[J^-1, -J^-1 Q J^-1], [0, J^-1]]`. Finite for `|theta| < 2 pi`.
    pub fn left_jacobian_inverse(tau: &Vector6<f64>) -> Matrix6<f64> {
        let (rho, theta) = split(tau);
        let j_inv = left_jacobian_inverse(&theta);
        let q = q_matrix(&rho, &theta);
        let mut out = Matrix6::zeros();
        out.fixed_view_mut::<3, 3>(0, 0).copy_from(&j_inv);
        out.fixed_view_mut::<3, 3>(3, 3).copy_from(&j_inv);
        out.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(-j_inv * q * j_inv));
        out
    }
}

/// `d(Exp(tau) p) / d tau` at `tau = 0`: `[I_3 | -hat(p)]` (see the module docs). Pass the point
/// already transformed by the pose being perturbed (`p_c = T_cw p_w`).
#[allow(dead_code, reason = "only the unit tests use it")]
pub fn left_update_point_jacobian(p: &Vector3<f64>) -> Matrix3x6<f64> {
    let mut j = Matrix3x6::zeros();
    j.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&Matrix3::identity());
    j.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-hat(p)));
    j
}

fn split(tau: &Vector6<f64>) -> (Vector3<f64>, Vector3<f64>) {
    (
        Vector3::new(tau[0], tau[1], tau[2]),
        Vector3::new(tau[3], tau[4], tau[5]),
    )
}

/// `(t^2 + 2 cos t - 2) / (2 t^4)`. With `x = t/2` the numerator is
/// `2 (x^2 - sin^2 x) = 2 (x - sin x)(x + sin x)`, so the coefficient is
/// `(x - sin x)/x^3 * (1 + sinc x) / 8`: no cancellation at any angle.
fn q_coeff_2(t: f64) -> f64 {
    let x = 0.5 * t;
    t_minus_sin_over_t3(x) * (1.0 + sinc(x)) / 8.0
}

/// Below this angle [`q_coeff_3`] uses its series.
const Q3_SERIES_ANGLE: f64 = 2.0;

/// `(2t - 3 sin t + t cos t) / (2 t^5) = (3 (t - sin t)/t^3 - (1 - cos t)/t^2) / (2 t^2)`. The
/// difference cancels as t -> 0 (to 0 at t = 0), so below [`Q3_SERIES_ANGLE`] the series
/// `sum_(n >= 2) (-1)^n (n - 1) / (2n + 1)! t^(2n - 4)` is summed instead (n <= 14: the first
/// omitted term is < 1e-25 at t = 2).
fn q_coeff_3(t: f64) -> f64 {
    if t.abs() < Q3_SERIES_ANGLE {
        let t2 = t * t;
        let mut sum = 0.0;
        let mut power = 1.0; // t^(2n - 4)
        let mut fact = 120.0; // (2n + 1)!
        for n in 2..=14u32 {
            let sign = if n % 2 == 0 { 1.0 } else { -1.0 };
            sum += sign * f64::from(n - 1) / fact * power;
            power *= t2;
            fact *= f64::from((2 * n + 2) * (2 * n + 3));
        }
        sum
    } else {
        (3.0 * t_minus_sin_over_t3(t) - one_minus_cos_over_t2(t)) / (2.0 * t * t)
    }
}

/// Barfoot and Furgale's `Q(rho, theta)`, the translation-rotation block of the SE(3) left
/// Jacobian.
fn q_matrix(rho: &Vector3<f64>, theta: &Vector3<f64>) -> Matrix3<f64> {
    let t = theta.norm();
    let p = hat(theta);
    let r = hat(rho);
    let pr = p * r;
    let rp = r * p;
    let prp = pr * p;
    let pp = p * p;
    r * 0.5
        + (pr + rp + prp) * t_minus_sin_over_t3(t)
        + (pp * r + rp * p - prp * 3.0) * q_coeff_2(t)
        + (prp * p + p * prp) * q_coeff_3(t)
}

impl std::ops::Mul for Se3 {
    type Output = Se3;
    fn mul(self, rhs: Se3) -> Se3 {
        Se3 {
            rotation: self.rotation * rhs.rotation,
            translation: self.rotation.act(&rhs.translation) + self.translation,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::test_support::expm;
    use crate::rng::SplitMix64;
    use std::f64::consts::PI;

    const ANGLES: [f64; 10] = [
        0.0,
        1e-9,
        1e-6,
        1e-3,
        0.3,
        1.0,
        3.0,
        PI - 1e-3,
        PI - 1e-6,
        PI,
    ];

    fn tau_of(rho: Vector3<f64>, theta: Vector3<f64>) -> Vector6<f64> {
        Vector6::new(rho.x, rho.y, rho.z, theta.x, theta.y, theta.z)
    }

    fn random_pose(rng: &mut SplitMix64, angle: f64) -> Se3 {
        Se3::exp(&tau_of(rng.cube3() * 5.0, rng.unit3() * angle))
    }

    fn max_abs4(m: &Matrix4<f64>) -> f64 {
        m.abs().max()
    }

    /// The 4x4 twist matrix `[[hat(theta), rho], [0, 0]]`.
    fn twist(tau: &Vector6<f64>) -> Matrix4<f64> {
        let (rho, theta) = split(tau);
        let mut m = Matrix4::zeros();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&hat(&theta));
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&rho);
        m
    }

    #[test]
    fn camera_centre_is_the_point_the_pose_maps_to_the_origin() {
        let mut rng = SplitMix64::new(11);
        for &angle in &ANGLES {
            let t_cw = random_pose(&mut rng, angle);
            let c = t_cw.camera_centre();
            assert!(t_cw.transform_point(&c).norm() < 1e-12, "angle {angle}");
            assert!((c - t_cw.inverse().translation).norm() < 1e-12);
        }
    }

    #[test]
    fn exp_matches_matrix_exponential() {
        let mut rng = SplitMix64::new(11);
        for &t in &ANGLES {
            let tau = tau_of(rng.cube3() * 3.0, rng.unit3() * t);
            let err = max_abs4(&(Se3::exp(&tau).matrix() - expm(&twist(&tau))));
            assert!(err < 1e-14, "theta {t}: {err:e}");
        }
    }

    #[test]
    fn log_exp_round_trips() {
        let mut rng = SplitMix64::new(12);
        let mut worst_tau = 0.0f64;
        let mut worst_t = 0.0f64;
        for &t in &ANGLES {
            for _ in 0..20 {
                let tau = tau_of(rng.cube3() * 3.0, rng.unit3() * t);
                let pose = Se3::exp(&tau);
                let back = pose.log();
                if t < PI {
                    let err = (back - tau).norm();
                    worst_tau = worst_tau.max(err);
                    assert!(err < 1e-13, "theta {t}: |log(exp(tau)) - tau| = {err:e}");
                }
                // exp(log(T)) = T holds at pi too (where log picks one of the two axes).
                let err = max_abs4(&(Se3::exp(&back).matrix() - pose.matrix()));
                worst_t = worst_t.max(err);
                assert!(err < 1e-14, "theta {t}: |exp(log(T)) - T| = {err:e}");
            }
        }
        eprintln!("se3 round trip worst: tau {worst_tau:.2e}, T {worst_t:.2e}");
    }

    #[test]
    fn composition_inverse_and_matrices_agree() {
        let mut rng = SplitMix64::new(13);
        let a = random_pose(&mut rng, 2.0);
        let b = random_pose(&mut rng, 3.1);
        let p = rng.cube3() * 10.0;
        assert!(max_abs4(&((a * b).matrix() - a.matrix() * b.matrix())) < 1e-14);
        assert!(
            ((a * b).transform_point(&p) - a.transform_point(&b.transform_point(&p))).norm()
                < 1e-13
        );
        assert!(max_abs4(&((a * a.inverse()).matrix() - Matrix4::identity())) < 1e-14);
        assert!(max_abs4(&((a.inverse() * a).matrix() - Matrix4::identity())) < 1e-14);
        let a_inv = a.matrix().try_inverse().unwrap();
        assert!(max_abs4(&(a.inverse().matrix() - a_inv)) < 1e-14);
        // left_update is Exp(tau) * T.
        let tau = tau_of(rng.cube3(), rng.cube3());
        let lu = a.left_update(&tau);
        assert!(max_abs4(&(lu.matrix() - Se3::exp(&tau).matrix() * a.matrix())) < 1e-14);
    }

    #[test]
    fn adjoint_moves_a_tangent_through_the_group() {
        let mut rng = SplitMix64::new(14);
        for &t in &[0.0, 0.7, 3.0] {
            let pose = random_pose(&mut rng, t);
            let tau = tau_of(rng.cube3(), rng.unit3() * 1.3);
            let lhs = pose * Se3::exp(&tau) * pose.inverse();
            let rhs = Se3::exp(&(pose.adjoint() * tau));
            assert!(
                max_abs4(&(lhs.matrix() - rhs.matrix())) < 1e-13,
                "angle {t}"
            );
        }
    }

    #[test]
    fn left_jacobian_by_finite_differences() {
        // Exp(tau + h e_i) Exp(tau)^-1 = Exp(h J_l e_i + O(h^2)); central differences.
        let mut rng = SplitMix64::new(15);
        let h = 1e-6;
        for &t in &[0.0, 1e-7, 0.05, 0.3, 0.7, 2.0, 3.0] {
            let tau = tau_of(rng.cube3() * 2.0, rng.unit3() * t);
            let inv = Se3::exp(&tau).inverse();
            let mut fd = Matrix6::zeros();
            for i in 0..6 {
                let mut d = Vector6::zeros();
                d[i] = h;
                let plus = (Se3::exp(&(tau + d)) * inv).log();
                let minus = (Se3::exp(&(tau - d)) * inv).log();
                fd.set_column(i, &((plus - minus) / (2.0 * h)));
            }
            let err = (fd - Se3::left_jacobian(&tau)).abs().max();
            assert!(err < 1e-8, "theta {t}: |J_l - FD| = {err:e}");
            let prod = Se3::left_jacobian_inverse(&tau) * Se3::left_jacobian(&tau);
            let err_inv = (prod - Matrix6::identity()).abs().max();
            assert!(err_inv < 1e-13, "theta {t}: {err_inv:e}");
        }
    }

    #[test]
    fn q_coefficients_match_their_closed_forms() {
        // Where the textbook forms are well conditioned, the rewritten ones must agree.
        for &t in &[1.0, Q3_SERIES_ANGLE, 2.5, PI] {
            let c2 = (t * t + 2.0 * t.cos() - 2.0) / (2.0 * t.powi(4));
            assert!((q_coeff_2(t) - c2).abs() < 1e-14 * c2, "t {t}");
        }
        for &t in &[Q3_SERIES_ANGLE, 2.5, PI] {
            let series = q_coeff_3(t * (1.0 - 1e-15));
            let c3 = (2.0 * t - 3.0 * t.sin() + t * t.cos()) / (2.0 * t.powi(5));
            assert!((series - c3).abs() < 1e-14 * c3, "t {t}: {series} vs {c3}");
        }
        assert_eq!(q_coeff_2(0.0), 1.0 / 24.0);
        assert_eq!(q_coeff_3(0.0), 1.0 / 120.0);
    }

    #[test]
    fn point_left_update_derivative_by_finite_differences() {
        // d(Exp(tau) T p_w)/d tau at 0 = [I, -hat(T p_w)].
        let mut rng = SplitMix64::new(16);
        let h = 1e-6;
        for _ in 0..5 {
            let pose = random_pose(&mut rng, 2.5);
            let p_w = rng.cube3() * 20.0;
            let p_c = pose.transform_point(&p_w);
            let mut fd = Matrix3x6::zeros();
            for i in 0..6 {
                let mut d = Vector6::zeros();
                d[i] = h;
                let plus = pose.left_update(&d).transform_point(&p_w);
                let minus = pose.left_update(&(-d)).transform_point(&p_w);
                fd.set_column(i, &((plus - minus) / (2.0 * h)));
            }
            let err = (fd - left_update_point_jacobian(&p_c)).abs().max();
            assert!(err < 1e-7, "{err:e}");
        }
    }

    #[test]
    fn matrix_and_row_layouts_round_trip() {
        let mut rng = SplitMix64::new(17);
        let pose = random_pose(&mut rng, 1.9);
        let rows = pose.to_rows_3x4();
        assert_eq!(rows[3], pose.translation.x);
        assert_eq!(rows[7], pose.translation.y);
        assert_eq!(rows[4], pose.rotation.matrix()[(1, 0)]);
        let back = Se3::from_rows_3x4(&rows).unwrap();
        assert!(max_abs4(&(back.matrix() - pose.matrix())) < 1e-15);
        let back = Se3::from_matrix(&pose.matrix()).unwrap();
        assert!(max_abs4(&(back.matrix() - pose.matrix())) < 1e-15);
    }

    #[test]
    fn from_matrix_rejects_bad_matrices() {
        let mut rng = SplitMix64::new(18);
        let good = random_pose(&mut rng, 1.0).matrix();
        let mut m = good;
        m[(3, 3)] = f64::NAN;
        assert!(Se3::from_matrix(&m).is_err(), "NaN in the last row");
        let mut m = good;
        m[(3, 0)] = 0.5;
        assert!(Se3::from_matrix(&m).is_err(), "projective last row");
        let mut m = good;
        m[(1, 3)] = f64::INFINITY;
        assert!(Se3::from_matrix(&m).is_err(), "infinite translation");
        let mut m = good;
        m.fixed_view_mut::<3, 3>(0, 0).scale_mut(2.0);
        assert!(Se3::from_matrix(&m).is_err(), "scaled rotation");
        let mut m = good;
        m.fixed_view_mut::<3, 1>(0, 2).neg_mut();
        assert!(Se3::from_matrix(&m).is_err(), "reflection");
        let mut rows = [0.0; 12];
        rows[0] = 1.0;
        rows[5] = 1.0;
        rows[10] = -1.0;
        assert!(Se3::from_rows_3x4(&rows).is_err(), "reflection in 3x4 rows");
    }
}
