//! Perspective-n-Point: the camera pose `T_cw` from 3D world points and their pixels, with known
//! intrinsics.
//!
//! [`solve_pnp_ransac`] runs the minimal [`p3p`] solver inside [`ransac`](super::ransac) on pixel
//! reprojection error, then refines the pose on the inliers with Levenberg-Marquardt
//! ([`refine_pose`]) over the left perturbation `T_cw <- Exp(tau) T_cw`, `tau = [rho; theta]`,
//! re-selects the inliers with the refined pose and repeats until the inlier set is stable.
//!
//! The P3P solver is Grunert's (1841) in the formulation reviewed by Haralick et al. (IJCV 1994):
//! with the distances along the rays written `s2 = u s1`, `s3 = v s1`, the law of cosines in the
//! three triangles at the camera centre gives `u` as a rational function of `v` and a quartic in
//! `v`. The quartic's coefficients are formed here by polynomial arithmetic from that
//! substitution rather than typed in, so there is no transcription to get wrong.

use nalgebra::{Matrix2x3, Matrix3, Matrix6, SVD, Vector2, Vector3, Vector6};

use super::levenberg_marquardt::{LmSettings, minimise};
use super::poly;
use super::ransac::{RansacConfig, RansacProblem, ransac};
use super::{Intrinsics, Se3, So3};
use crate::error::{Error, Result};

/// Settings of [`solve_pnp_ransac`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PnpConfig {
    /// Inlier threshold on the reprojection error, in pixels.
    pub threshold_px: f64,
    /// RANSAC confidence, in (0, 1).
    pub confidence: f64,
    /// Cap on RANSAC samples.
    pub max_iterations: usize,
    /// Levenberg-Marquardt iterations per refinement round (0 disables the refinement).
    pub refine_iterations: usize,
    /// Seed of the RANSAC sampler.
    pub seed: u64,
}

impl Default for PnpConfig {
    fn default() -> Self {
        Self {
            threshold_px: 2.0,
            confidence: 0.999,
            max_iterations: 1000,
            refine_iterations: 10,
            seed: 0x9e37_79b9,
        }
    }
}

/// The result of [`solve_pnp_ransac`].
#[derive(Debug, Clone)]
pub struct PnpSolution {
    /// Camera-from-world pose.
    pub t_cw: Se3,
    /// `inliers[i]`: correspondence `i` reprojects within the threshold under `t_cw`.
    pub inliers: Vec<bool>,
    /// Number of inliers.
    pub num_inliers: usize,
    /// RMS reprojection error over the inliers, in pixels.
    pub rms_px: f64,
    /// RANSAC samples drawn.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub ransac_iterations: usize,
}

/// Refinement / re-classification rounds at most.
const MAX_REFINE_ROUNDS: usize = 8;

/// Minimum number of correspondences: P3P's three plus one to choose among its solutions.
pub const PNP_MIN_POINTS: usize = 4;

/// Robust PnP: P3P in RANSAC, then Levenberg-Marquardt on the inliers.
///
/// `points_w[i]` projects to `pixels[i]`. Errors (never a pose): mismatched lengths
/// (`size_mismatch`); fewer than [`PNP_MIN_POINTS`], coincident or collinear points, or an inlier
/// set that is (`degenerate`); non-finite input or invalid intrinsics/config (`invalid`).
pub fn solve_pnp_ransac(
    points_w: &[Vector3<f64>],
    pixels: &[Vector2<f64>],
    k: &Intrinsics,
    config: &PnpConfig,
) -> Result<PnpSolution> {
    validate_input(points_w, pixels, k)?;
    if !(config.threshold_px.is_finite() && config.threshold_px > 0.0) {
        return Err(Error::invalid(
            "pnp.threshold_px",
            format!("{} is not a finite value > 0", config.threshold_px),
        ));
    }
    check_not_collinear(points_w.iter(), "pnp points")?;

    let bearings: Vec<Vector3<f64>> = pixels.iter().map(|p| bearing(k, p)).collect();
    let problem = PnpProblem {
        points_w,
        pixels,
        bearings: &bearings,
        k,
    };
    let ransac_config = RansacConfig {
        threshold: config.threshold_px,
        confidence: config.confidence,
        max_iterations: config.max_iterations,
        min_iterations: 0,
        seed: config.seed,
    };
    let out = ransac(&problem, &ransac_config)?;
    let mut t_cw = out.model;
    let mut inliers = out.inliers;
    if config.refine_iterations > 0 {
        // Refine and re-classify until the inlier set is stable: the refined pose usually gains
        // the inliers the minimal sample's noise lost, which in turn sharpen the pose.
        for _ in 0..MAX_REFINE_ROUNDS {
            let idx: Vec<usize> = (0..inliers.len()).filter(|&i| inliers[i]).collect();
            t_cw = refine_pose(points_w, pixels, &idx, k, &t_cw, config.refine_iterations)?;
            let next: Vec<bool> = (0..points_w.len())
                .map(|i| problem.residual(&t_cw, i) < config.threshold_px)
                .collect();
            let stable = next == inliers;
            inliers = next;
            if stable || inliers.iter().filter(|&&b| b).count() < PNP_MIN_POINTS {
                break;
            }
        }
    }
    let idx: Vec<usize> = (0..inliers.len()).filter(|&i| inliers[i]).collect();
    if idx.len() < PNP_MIN_POINTS {
        return Err(Error::degenerate(
            "pnp",
            format!("{} inliers, fewer than {PNP_MIN_POINTS}", idx.len()),
        ));
    }
    check_not_collinear(idx.iter().map(|&i| &points_w[i]), "pnp inliers")?;
    let sq: f64 = idx
        .iter()
        .map(|&i| {
            let r = problem.residual(&t_cw, i);
            r * r
        })
        .sum();
    Ok(PnpSolution {
        t_cw,
        num_inliers: idx.len(),
        inliers,
        rms_px: (sq / idx.len() as f64).sqrt(),
        ransac_iterations: out.iterations,
    })
}

/// Unit bearing of a pixel through the pinhole `k`.
fn bearing(k: &Intrinsics, px: &Vector2<f64>) -> Vector3<f64> {
    Vector3::new((px.x - k.cx) / k.fx, (px.y - k.cy) / k.fy, 1.0).normalize()
}

fn validate_input(
    points_w: &[Vector3<f64>],
    pixels: &[Vector2<f64>],
    k: &Intrinsics,
) -> Result<()> {
    k.validate()?;
    if points_w.len() != pixels.len() {
        return Err(Error::size_mismatch(
            "pnp pixels (one per 3D point)",
            points_w.len(),
            pixels.len(),
        ));
    }
    if points_w.len() < PNP_MIN_POINTS {
        return Err(Error::degenerate(
            "pnp",
            format!(
                "{} correspondences, at least {PNP_MIN_POINTS} needed",
                points_w.len()
            ),
        ));
    }
    if let Some(i) = points_w
        .iter()
        .position(|p| !p.iter().all(|v| v.is_finite()))
    {
        return Err(Error::invalid(format!("pnp point {i}"), "not finite"));
    }
    if let Some(i) = pixels.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        return Err(Error::invalid(format!("pnp pixel {i}"), "not finite"));
    }
    Ok(())
}

/// Errors when the points are coincident or lie on one line: the pose is then not determined (a
/// rotation about the line leaves every projection unchanged).
fn check_not_collinear<'a>(
    points: impl Iterator<Item = &'a Vector3<f64>> + Clone,
    what: &str,
) -> Result<()> {
    let n = points.clone().count();
    if n == 0 {
        return Err(Error::degenerate(what, "no points"));
    }
    let mean = points.clone().fold(Vector3::zeros(), |a, p| a + p) / n as f64;
    let cov = points.fold(Matrix3::zeros(), |a, p| {
        let d = p - mean;
        a + d * d.transpose()
    });
    let eig = cov.symmetric_eigenvalues();
    let mut ev = [eig[0], eig[1], eig[2]];
    ev.sort_by(|a, b| b.total_cmp(a));
    let extent = mean.norm().max(ev[0].sqrt()).max(1e-300);
    if ev[0].sqrt() <= 1e-9 * extent {
        return Err(Error::degenerate(what, "all points coincide"));
    }
    // Spread across the line, relative to the spread along it (both as standard deviations).
    if ev[1].max(0.0).sqrt() <= 1e-6 * ev[0].sqrt() {
        return Err(Error::degenerate(what, "points are collinear"));
    }
    Ok(())
}

/// Minimal P3P: the up to four poses `T_cw` under which the unit `bearings` (camera frame) point
/// at `points_w`.
///
/// Errors: non-unit or non-finite bearings, non-finite points, coincident or collinear points
/// (`invalid` / `degenerate`). An empty list means the data admit no pose (e.g. outliers).
#[allow(dead_code, reason = "only the unit tests use it")]
pub fn p3p(bearings: &[Vector3<f64>; 3], points_w: &[Vector3<f64>; 3]) -> Result<Vec<Se3>> {
    for (i, f) in bearings.iter().enumerate() {
        if !f.iter().all(|v| v.is_finite()) || (f.norm() - 1.0).abs() > 1e-6 {
            return Err(Error::invalid(
                format!("p3p bearing {i}"),
                "must be a finite unit vector",
            ));
        }
    }
    if points_w.iter().any(|p| !p.iter().all(|v| v.is_finite())) {
        return Err(Error::invalid("p3p points", "not finite"));
    }
    if !triangle_is_proper(points_w) {
        return Err(Error::degenerate(
            "p3p",
            "the three points are coincident or collinear",
        ));
    }
    let mut out = Vec::with_capacity(4);
    p3p_into(bearings, points_w, &mut out);
    Ok(out)
}

/// True when the triangle's area is not negligible against its longest side squared.
fn triangle_is_proper(p: &[Vector3<f64>; 3]) -> bool {
    let e1 = p[1] - p[0];
    let e2 = p[2] - p[0];
    let e3 = p[2] - p[1];
    let longest2 = e1
        .norm_squared()
        .max(e2.norm_squared())
        .max(e3.norm_squared());
    longest2 > 0.0 && e1.cross(&e2).norm() > 1e-6 * longest2
}

/// Grunert's P3P, appending the solutions to `out` (no validation).
fn p3p_into(f: &[Vector3<f64>; 3], pw: &[Vector3<f64>; 3], out: &mut Vec<Se3>) {
    // Cosines of the angles at the camera centre, and the squared sides opposite them.
    let cos_a = f[1].dot(&f[2]);
    let cos_b = f[0].dot(&f[2]);
    let cos_g = f[0].dot(&f[1]);
    let a2 = (pw[1] - pw[2]).norm_squared();
    let b2 = (pw[0] - pw[2]).norm_squared();
    let c2 = (pw[0] - pw[1]).norm_squared();
    // With s2 = u s1, s3 = v s1 the three laws of cosines read
    //   s1^2 (u^2 + v^2 - 2 u v cos_a) = a2,  s1^2 (1 + v^2 - 2 v cos_b) = b2,
    //   s1^2 (1 + u^2 - 2 u cos_g) = c2.
    // Eliminating s1 and u^2 gives u = N(v) / D(v), and the third equation times D^2 the quartic
    //   D^2 + N^2 - 2 cos_g N D - (c2 / b2) (1 + v^2 - 2 v cos_b) D^2 = 0.
    let kk = (a2 - c2) / b2;
    let n_poly = [1.0 + kk, -2.0 * kk * cos_b, kk - 1.0];
    let d_poly = [2.0 * cos_g, -2.0 * cos_a];
    let dd = poly::mul(&d_poly, &d_poly);
    let nn = poly::mul(&n_poly, &n_poly);
    let nd = poly::mul(&n_poly, &d_poly);
    let side = poly::mul(&[1.0, -2.0 * cos_b, 1.0], &dd);
    let quartic = poly::add_scaled(
        &poly::add_scaled(&poly::add_scaled(&dd, 1.0, &nn), -2.0 * cos_g, &nd),
        -c2 / b2,
        &side,
    );
    for v in poly::real_roots(&quartic) {
        if v <= 0.0 {
            continue;
        }
        let d = d_poly[0] + d_poly[1] * v;
        if d.abs() < 1e-12 {
            continue;
        }
        let u = (n_poly[0] + v * (n_poly[1] + v * n_poly[2])) / d;
        if u <= 0.0 {
            continue;
        }
        let denom = 1.0 + v * v - 2.0 * v * cos_b;
        if denom <= 0.0 {
            continue;
        }
        let s1 = (b2 / denom).sqrt();
        let pc = [f[0] * s1, f[1] * (u * s1), f[2] * (v * s1)];
        if let Some(t) = rigid_from_three(pw, &pc) {
            out.push(t);
        }
    }
}

/// The rotation and translation with `pc[i] = R pw[i] + t` (Kabsch/Horn on three points; exact for
/// consistent data, least squares otherwise).
fn rigid_from_three(pw: &[Vector3<f64>; 3], pc: &[Vector3<f64>; 3]) -> Option<Se3> {
    let mw = (pw[0] + pw[1] + pw[2]) / 3.0;
    let mc = (pc[0] + pc[1] + pc[2]) / 3.0;
    let mut h = Matrix3::zeros();
    for i in 0..3 {
        h += (pc[i] - mc) * (pw[i] - mw).transpose();
    }
    let svd = SVD::try_new(h, true, true, 1e-15, 200)?;
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut s = Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        s[(2, 2)] = -1.0;
    }
    let r = u * s * vt;
    if !r.iter().all(|x| x.is_finite()) {
        return None;
    }
    let rot = So3::from_matrix_unchecked(&r);
    let t = mc - rot.act(&mw);
    Some(Se3::new(rot, t))
}

/// The RANSAC view of PnP.
struct PnpProblem<'a> {
    points_w: &'a [Vector3<f64>],
    pixels: &'a [Vector2<f64>],
    bearings: &'a [Vector3<f64>],
    k: &'a Intrinsics,
}

impl RansacProblem for PnpProblem<'_> {
    type Model = Se3;

    fn num_data(&self) -> usize {
        self.points_w.len()
    }

    fn sample_size(&self) -> usize {
        3
    }

    fn sample_is_valid(&self, s: &[usize]) -> bool {
        triangle_is_proper(&[
            self.points_w[s[0]],
            self.points_w[s[1]],
            self.points_w[s[2]],
        ])
    }

    fn fit(&self, s: &[usize], models: &mut Vec<Se3>) {
        let f = [
            self.bearings[s[0]],
            self.bearings[s[1]],
            self.bearings[s[2]],
        ];
        let p = [
            self.points_w[s[0]],
            self.points_w[s[1]],
            self.points_w[s[2]],
        ];
        p3p_into(&f, &p, models);
    }

    fn residual(&self, t_cw: &Se3, i: usize) -> f64 {
        match self.k.project(&t_cw.transform_point(&self.points_w[i])) {
            Some(uv) => (uv - self.pixels[i]).norm(),
            None => f64::INFINITY,
        }
    }
}

/// Reprojection residual `pi(K (R p_w + t)) - pixel` of one point and its Jacobian with respect to
/// the left perturbation `tau = [rho; theta]` of `T_cw` at `tau = 0`.
///
/// `None` when the point is not in front of the camera.
pub fn reprojection_residual_jacobian(
    k: &Intrinsics,
    t_cw: &Se3,
    point_w: &Vector3<f64>,
    pixel: &Vector2<f64>,
) -> Option<(Vector2<f64>, Matrix2x3<f64>, Matrix2x3<f64>)> {
    let pc = t_cw.transform_point(point_w);
    if pc.z <= 0.0 {
        return None;
    }
    let inv_z = 1.0 / pc.z;
    let r = Vector2::new(
        k.fx * pc.x * inv_z + k.cx - pixel.x,
        k.fy * pc.y * inv_z + k.cy - pixel.y,
    );
    // d pi / d p_c.
    let j_proj = Matrix2x3::new(
        k.fx * inv_z,
        0.0,
        -k.fx * pc.x * inv_z * inv_z,
        0.0,
        k.fy * inv_z,
        -k.fy * pc.y * inv_z * inv_z,
    );
    // Exp(tau) p_c = p_c + rho + theta x p_c + O(|tau|^2): d p_c / d rho = I,
    // d p_c / d theta = -[p_c]_x.
    let j_theta = -j_proj * super::so3::hat(&pc);
    Some((r, j_proj, j_theta))
}

/// Levenberg-Marquardt on the summed squared pixel reprojection error of the correspondences
/// `indices`, starting from `t_cw`, over `T_cw <- Exp(tau) T_cw`.
///
/// Stops after `iterations` accepted or rejected steps or when the step is below 1e-10.
/// Errors: fewer than 3 usable points, or an index out of range.
pub fn refine_pose(
    points_w: &[Vector3<f64>],
    pixels: &[Vector2<f64>],
    indices: &[usize],
    k: &Intrinsics,
    t_cw: &Se3,
    iterations: usize,
) -> Result<Se3> {
    if points_w.len() != pixels.len() {
        return Err(Error::size_mismatch(
            "pose refinement pixels",
            points_w.len(),
            pixels.len(),
        ));
    }
    if let Some(&i) = indices.iter().find(|&&i| i >= points_w.len()) {
        return Err(Error::invalid(
            "pose refinement index",
            format!("{i} out of range for {} points", points_w.len()),
        ));
    }
    if indices.len() < 3 {
        return Err(Error::degenerate(
            "pose refinement",
            format!("{} points, at least 3 needed", indices.len()),
        ));
    }
    let cost_of = |t: &Se3| -> f64 {
        indices
            .iter()
            .map(|&i| {
                reprojection_residual_jacobian(k, t, &points_w[i], &pixels[i])
                    .map_or(f64::INFINITY, |(r, _, _)| r.norm_squared())
            })
            .sum()
    };
    if !cost_of(t_cw).is_finite() {
        return Err(Error::degenerate(
            "pose refinement",
            "a point is behind the initial camera",
        ));
    }
    let settings = LmSettings {
        iterations,
        initial_lambda: 1e-4,
        min_step_norm: 1e-10,
    };
    let normal_equations = |pose: &Se3| {
        let mut h = Matrix6::<f64>::zeros();
        let mut g = Vector6::<f64>::zeros();
        for &i in indices {
            let Some((r, jr, jt)) =
                reprojection_residual_jacobian(k, pose, &points_w[i], &pixels[i])
            else {
                continue;
            };
            let mut j = nalgebra::Matrix2x6::<f64>::zeros();
            j.fixed_view_mut::<2, 3>(0, 0).copy_from(&jr);
            j.fixed_view_mut::<2, 3>(0, 3).copy_from(&jt);
            h += j.transpose() * j;
            g += j.transpose() * r;
        }
        (h, g)
    };
    // Left update, the crate's convention: T_cw <- Exp(tau) T_cw.
    let pose = minimise(*t_cw, &settings, cost_of, normal_equations, |t, step| {
        Se3::exp(step) * *t
    });
    Ok(pose)
}

#[cfg(test)]
mod tests;
