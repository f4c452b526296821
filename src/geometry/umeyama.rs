//! Umeyama alignment: the least-squares similarity (or rigid) transform between two point sets.
//!
//! Finds `s, R, t` minimising `sum_i |dst_i - (s R src_i + t)|^2` (Umeyama, "Least-squares
//! estimation of transformation parameters between two point patterns", PAMI 1991, eqs. 34-43):
//! with the centred points and the cross-covariance `Sigma = 1/n sum (dst_i - mu_d)(src_i - mu_s)^T
//! = U D V^T`, `R = U S V^T` where `S = diag(1, 1, -1)` when `det(U) det(V) < 0` (the least-squares
//! *rotation*, never a reflection), `s = tr(D S) / sigma_s^2` with the population variance
//! `sigma_s^2 = 1/n sum |src_i - mu_s|^2` (as evo computes it), and `t = mu_d - s R mu_s`.
//!
//! The problem has no unique rotation when either set is (numerically) collinear or coincident;
//! that is reported as [`Error::Degenerate`] instead of returning an arbitrary rotation or NaN.

use nalgebra::{Matrix3, Vector3};

use super::so3::So3;
use crate::error::{Error, Result};

/// The second singular value of the cross-covariance below this fraction of the first means
/// the points are collinear (the rotation about the line is then undetermined).
const COLLINEAR_REL_TOL: f64 = 1e-10;
/// A set whose spread is below this fraction of its distance from the origin is coincident.
const COINCIDENT_REL_TOL: f64 = 1e-12;

/// `p -> scale * rotation * p + translation`: the result of an alignment (scale 1 for SE(3)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimilarityTransform {
    /// The rotation `R` (always proper: det +1).
    pub rotation: So3,
    /// The translation `t`, in the destination frame's units.
    pub translation: Vector3<f64>,
    /// The scale `s` (> 0; exactly 1 for a rigid alignment).
    pub scale: f64,
}

impl SimilarityTransform {
    /// The identity transform.
    pub fn identity() -> Self {
        Self {
            rotation: So3::identity(),
            translation: Vector3::zeros(),
            scale: 1.0,
        }
    }

    /// Applies the transform to a point: `s R p + t`.
    pub fn transform_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation.act(p) * self.scale + self.translation
    }
}

/// The rigid (SE(3), scale fixed to 1) least-squares alignment `dst ~ R src + t`.
///
/// Errors (never NaN) for fewer than 3 points, differing lengths, non-finite coordinates, or
/// coincident or collinear points.
pub fn align_se3(src: &[Vector3<f64>], dst: &[Vector3<f64>]) -> Result<SimilarityTransform> {
    umeyama(src, dst, false)
}

/// The similarity (Sim(3)) least-squares alignment `dst ~ s R src + t`.
///
/// Errors as [`align_se3`].
pub fn align_sim3(src: &[Vector3<f64>], dst: &[Vector3<f64>]) -> Result<SimilarityTransform> {
    umeyama(src, dst, true)
}

fn umeyama(
    src: &[Vector3<f64>],
    dst: &[Vector3<f64>],
    with_scale: bool,
) -> Result<SimilarityTransform> {
    const WHAT: &str = "umeyama alignment";
    if src.len() != dst.len() {
        return Err(Error::size_mismatch(
            "umeyama alignment point sets (source vs destination)",
            src.len(),
            dst.len(),
        ));
    }
    let n = src.len();
    if n < 3 {
        return Err(Error::degenerate(
            WHAT,
            format!("{n} point pairs, at least 3 are needed"),
        ));
    }
    if let Some(i) = src
        .iter()
        .chain(dst)
        .position(|p| !p.iter().all(|x| x.is_finite()))
    {
        let (set, idx) = if i < n {
            ("source", i)
        } else {
            ("destination", i - n)
        };
        return Err(Error::invalid(
            "umeyama alignment points",
            format!("{set} point {idx} is not finite"),
        ));
    }

    let inv_n = 1.0 / n as f64;
    let mean_src = src.iter().sum::<Vector3<f64>>() * inv_n;
    let mean_dst = dst.iter().sum::<Vector3<f64>>() * inv_n;

    let mut var_src = 0.0;
    let mut var_dst = 0.0;
    let mut cov = Matrix3::zeros();
    for (s, d) in src.iter().zip(dst) {
        let sc = s - mean_src;
        let dc = d - mean_dst;
        var_src += sc.norm_squared();
        var_dst += dc.norm_squared();
        cov += dc * sc.transpose();
    }
    var_src *= inv_n;
    var_dst *= inv_n;
    cov *= inv_n;

    for (name, var, mean) in [
        ("source", var_src, mean_src),
        ("destination", var_dst, mean_dst),
    ] {
        if var <= (COINCIDENT_REL_TOL * COINCIDENT_REL_TOL) * mean.norm_squared() {
            return Err(Error::degenerate(
                WHAT,
                format!("{name} points are coincident (variance {var:.3e})"),
            ));
        }
    }

    let svd = cov.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(Error::degenerate(
            WHAT,
            "SVD of the cross-covariance failed",
        ));
    };
    // nalgebra does not promise an ordering of the singular values: sort them (descending) to
    // test the rank, while keeping the pairing with U's and V's columns for the sign fix below.
    let d = svd.singular_values;
    let mut sorted = [d[0], d[1], d[2]];
    sorted.sort_by(|a, b| b.total_cmp(a));
    if sorted[1] <= COLLINEAR_REL_TOL * sorted[0] {
        return Err(Error::degenerate(
            WHAT,
            format!(
                "points are collinear (cross-covariance singular values {:.3e}, {:.3e}, {:.3e})",
                sorted[0], sorted[1], sorted[2]
            ),
        ));
    }

    // Reflection fix: flip the direction paired with the smallest singular value, so that the
    // result is the best proper rotation (Umeyama eq. 39-40).
    let mut sign = Vector3::new(1.0, 1.0, 1.0);
    if u.determinant() * v_t.determinant() < 0.0 {
        sign[d.imin()] = -1.0;
    }
    let r = u * Matrix3::from_diagonal(&sign) * v_t;
    let rotation = So3::from_matrix(&r)
        .map_err(|e| Error::degenerate(WHAT, format!("SVD did not yield a rotation ({e})")))?;

    let scale = if with_scale {
        d.component_mul(&sign).sum() / var_src
    } else {
        1.0
    };
    if !(scale.is_finite() && scale > 0.0) {
        return Err(Error::degenerate(
            WHAT,
            format!("estimated scale {scale} is not positive"),
        ));
    }
    let translation = mean_dst - rotation.act(&mean_src) * scale;
    Ok(SimilarityTransform {
        rotation,
        translation,
        scale,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    /// Uniform in [-1, 1).
    fn sym(rng: &mut SplitMix64) -> f64 {
        2.0 * rng.uniform() - 1.0
    }

    /// Uniform in the cube [-half_extent, half_extent)^3.
    fn vec(rng: &mut SplitMix64, half_extent: f64) -> Vector3<f64> {
        Vector3::new(sym(rng), sym(rng), sym(rng)) * half_extent
    }

    fn rotation_error_deg(a: &So3, b: &So3) -> f64 {
        (a.inverse() * *b).angle().to_degrees()
    }

    #[test]
    fn recovers_known_sim3_from_noisy_points() {
        let mut rng = SplitMix64::from_state(7);
        let axis = Vector3::new(0.3, -0.8, 0.5).normalize();
        let rot = So3::exp(&(axis * 50f64.to_radians()));
        assert!(rot.angle().to_degrees() > 30.0);
        let scale = 3.7;
        let trans = Vector3::new(1.5, -2.0, 0.7);
        let src: Vec<_> = (0..200).map(|_| vec(&mut rng, 5.0)).collect();
        // Noise of 1 cm on coordinates spread over +-18 m (after scaling).
        let dst: Vec<_> = src
            .iter()
            .map(|p| rot.act(p) * scale + trans + vec(&mut rng, 0.01))
            .collect();
        let est = align_sim3(&src, &dst).unwrap();
        let rot_err = rotation_error_deg(&est.rotation, &rot);
        let scale_err = (est.scale - scale).abs();
        let trans_err = (est.translation - trans).norm();
        eprintln!(
            "noisy Sim(3): rotation {rot_err:.2e} deg, scale {scale_err:.2e}, t {trans_err:.2e}"
        );
        assert!(rot_err < 0.01, "rotation error {rot_err} deg");
        assert!(scale_err < 1e-3, "scale error {scale_err}");
        assert!(trans_err < 5e-3, "translation error {trans_err}");

        // Without noise the recovery is exact to rounding.
        let dst_exact: Vec<_> = src.iter().map(|p| rot.act(p) * scale + trans).collect();
        let est = align_sim3(&src, &dst_exact).unwrap();
        assert!(rotation_error_deg(&est.rotation, &rot) < 1e-9);
        assert!((est.scale - scale).abs() < 1e-12);
        assert!((est.translation - trans).norm() < 1e-11);
    }

    #[test]
    fn se3_keeps_unit_scale_and_recovers_rigid_motion() {
        let mut rng = SplitMix64::from_state(11);
        let rot = So3::exp(&Vector3::new(-1.2, 0.4, 2.0));
        let trans = Vector3::new(-3.0, 0.2, 9.0);
        let src: Vec<_> = (0..50).map(|_| vec(&mut rng, 2.0)).collect();
        let dst: Vec<_> = src.iter().map(|p| rot.act(p) + trans).collect();
        let est = align_se3(&src, &dst).unwrap();
        assert_eq!(est.scale, 1.0);
        assert!(rotation_error_deg(&est.rotation, &rot) < 1e-9);
        assert!((est.translation - trans).norm() < 1e-11);
    }

    #[test]
    fn population_variance_scale_matches_closed_form() {
        // dst = 2 src exactly: the scale is tr(D)/var_src with 1/n normalisation in both, so it
        // is exactly 2; a sample-variance (1/(n-1)) denominator would give 2 (n-1)/n instead.
        let src = [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(0.0, 1.0, 0.0),
            Vector3::new(0.0, 0.0, 1.0),
        ];
        let dst: Vec<_> = src.iter().map(|p| p * 2.0).collect();
        let est = align_sim3(&src, &dst).unwrap();
        assert!((est.scale - 2.0).abs() < 1e-14, "scale {}", est.scale);
    }

    #[test]
    fn mirrored_points_give_a_proper_rotation() {
        // dst is the mirror image of src (z -> -z). The cross-covariance is M C with
        // M = diag(1, 1, -1), so the naive U V^T is the reflection M (det -1). The best proper
        // rotation for a src covariance diag(a, b, c) with a > b > c is the identity (flipping
        // the least-spread axis costs least), and the scale is (a + b - c) / (a + b + c).
        let src: Vec<Vector3<f64>> = [
            (3.0, 0.0, 0.0),
            (-3.0, 0.0, 0.0),
            (0.0, 2.0, 0.0),
            (0.0, -2.0, 0.0),
            (0.0, 0.0, 1.0),
            (0.0, 0.0, -1.0),
        ]
        .iter()
        .map(|&(x, y, z)| Vector3::new(x, y, z))
        .collect();
        let mirror = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        let dst: Vec<_> = src.iter().map(|p| mirror * p).collect();

        // The naive solution is indeed a reflection here.
        let mut cov = Matrix3::zeros();
        for (s, d) in src.iter().zip(&dst) {
            cov += d * s.transpose();
        }
        let svd = cov.svd(true, true);
        let naive = svd.u.unwrap() * svd.v_t.unwrap();
        assert!((naive.determinant() + 1.0).abs() < 1e-12);

        let est = align_sim3(&src, &dst).unwrap();
        let r = est.rotation.matrix();
        assert!((r.determinant() - 1.0).abs() < 1e-12);
        assert!((r - Matrix3::identity()).abs().max() < 1e-12, "R = {r}");
        let (a, b, c) = (18.0, 8.0, 2.0); // n * variances along x, y, z
        assert!((est.scale - (a + b - c) / (a + b + c)).abs() < 1e-12);
    }

    #[test]
    fn coplanar_points_are_not_degenerate() {
        // Rank-2 covariance: the rotation is still unique thanks to the sign fix.
        let mut rng = SplitMix64::from_state(3);
        let rot = So3::exp(&Vector3::new(0.5, 1.0, -0.3));
        let src: Vec<_> = (0..30)
            .map(|_| Vector3::new(sym(&mut rng), sym(&mut rng), 0.0) * 4.0)
            .collect();
        let dst: Vec<_> = src.iter().map(|p| rot.act(p) * 0.5).collect();
        let est = align_sim3(&src, &dst).unwrap();
        assert!(rotation_error_deg(&est.rotation, &rot) < 1e-8);
        assert!((est.scale - 0.5).abs() < 1e-12);
    }

    #[test]
    fn errors_instead_of_nan() {
        let p = |x: f64, y: f64, z: f64| Vector3::new(x, y, z);
        let two = [p(0.0, 0.0, 0.0), p(1.0, 0.0, 0.0)];
        assert!(matches!(
            align_sim3(&two, &two),
            Err(Error::Degenerate { .. })
        ));
        assert!(matches!(align_se3(&[], &[]), Err(Error::Degenerate { .. })));

        let collinear: Vec<_> = (0..10).map(|i| p(1.0, 2.0, 3.0) * i as f64).collect();
        let moved: Vec<_> = collinear.iter().map(|q| q + p(0.0, 5.0, 0.0)).collect();
        assert!(matches!(
            align_sim3(&collinear, &moved),
            Err(Error::Degenerate { .. })
        ));
        assert!(matches!(
            align_se3(&collinear, &moved),
            Err(Error::Degenerate { .. })
        ));

        let coincident = vec![p(4.0, 4.0, 4.0); 5];
        let spread: Vec<_> = (0..5).map(|i| p(i as f64, (i * i) as f64, 1.0)).collect();
        assert!(matches!(
            align_sim3(&coincident, &spread),
            Err(Error::Degenerate { .. })
        ));
        assert!(matches!(
            align_sim3(&spread, &coincident),
            Err(Error::Degenerate { .. })
        ));

        assert!(matches!(
            align_sim3(&spread, &spread[..4]),
            Err(Error::SizeMismatch { .. })
        ));
        let mut bad = spread.clone();
        bad[2].y = f64::NAN;
        assert!(matches!(
            align_sim3(&spread, &bad),
            Err(Error::InvalidInput { .. })
        ));
    }
}
