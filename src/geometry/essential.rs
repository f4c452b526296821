//! Calibrated two-view geometry: the essential matrix from the 5-point solver in RANSAC, its
//! decomposition into a relative pose with a cheirality check, and Levenberg-Marquardt refinement.
//!
//! Conventions: `p_2 = T_21 p_1` (frame 1 to frame 2), `E = [t]_x R`, and the epipolar constraint
//! `x_2^T E x_1 = 0` on homogeneous normalised coordinates. The translation has unit norm: two
//! views alone do not fix the scale.
//!
//! The minimal solver is Nister's (PAMI 2004) in its Groebner-basis form (Stewenius et al. 2006),
//! in `five_point.rs` beside this file. Unlike the 8-point algorithm, it is not degenerate for
//! points on a plane (the road), which is why the geometric front end uses it.
//!
//! Outliers are rejected on the Sampson distance in pixels (the first-order geometric error,
//! Hartley & Zisserman eq. 11.9), with the fundamental matrix `F = K^-T E K^-1`.

mod five_point;

use nalgebra::{DMatrix, Matrix3, SMatrix, SVD, Vector2, Vector3};

use self::five_point::five_point_into;
use super::levenberg_marquardt::{LmSettings, minimise};
use super::ransac::{RansacConfig, RansacProblem, ransac};
use super::so3::hat;
use super::triangulation::{TriangulationMethod, triangulate_two_view};
use super::{Intrinsics, Se3, So3};
use crate::error::{Error, Result};

/// Settings of [`estimate_relative_pose`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EssentialConfig {
    /// Inlier threshold on the Sampson distance, in pixels.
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

impl Default for EssentialConfig {
    fn default() -> Self {
        Self {
            threshold_px: 1.0,
            confidence: 0.999,
            max_iterations: 1000,
            refine_iterations: 10,
            seed: 0x5_9017,
        }
    }
}

/// The result of [`estimate_relative_pose`].
#[derive(Debug, Clone)]
pub struct RelativePose {
    /// Frame-2-from-frame-1 pose with `|t| = 1`.
    pub t_21: Se3,
    /// The essential matrix `[t]_x R` of `t_21` ([`essential_from_pose`]; Frobenius norm
    /// `sqrt 2` since `|t| = 1`).
    pub essential: Matrix3<f64>,
    /// `inliers[i]`: Sampson distance below the threshold and triangulated in front of both views.
    pub inliers: Vec<bool>,
    /// Number of inliers.
    pub num_inliers: usize,
    /// RANSAC samples drawn.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub ransac_iterations: usize,
}

/// Refinement / re-classification rounds at most (see [`estimate_relative_pose`]).
const MAX_REFINE_ROUNDS: usize = 8;

/// Minimum number of correspondences for the 5-point solver.
pub const ESSENTIAL_MIN_POINTS: usize = 5;

/// `E = [t]_x R` of a relative pose `T_21`.
pub fn essential_from_pose(t_21: &Se3) -> Matrix3<f64> {
    hat(&t_21.translation) * t_21.rotation.matrix()
}

/// Robust relative pose of two views of one camera `k`: 5-point RANSAC on the Sampson distance,
/// decomposition with cheirality, then Levenberg-Marquardt on the inliers' Sampson distances.
///
/// `pixels1[i]` and `pixels2[i]` are one point seen in frames 1 and 2. Errors (never a pose):
/// mismatched lengths (`size_mismatch`); fewer than [`ESSENTIAL_MIN_POINTS`] correspondences, or
/// no model with enough inliers in front of both views (`degenerate`); non-finite input or an
/// invalid config (`invalid`). A pure rotation gives an arbitrary translation direction: check the
/// inliers' parallax ([`super::triangulation::parallax_angle`]) before trusting it.
pub fn estimate_relative_pose(
    pixels1: &[Vector2<f64>],
    pixels2: &[Vector2<f64>],
    k: &Intrinsics,
    config: &EssentialConfig,
) -> Result<RelativePose> {
    k.validate()?;
    validate_pairs(pixels1, pixels2, "relative pose")?;
    if !(config.threshold_px.is_finite() && config.threshold_px > 0.0) {
        return Err(Error::invalid(
            "essential.threshold_px",
            format!("{} is not a finite value > 0", config.threshold_px),
        ));
    }
    let kinv = k_inverse(k);
    let norm = |p: &Vector2<f64>| Vector2::new((p.x - k.cx) / k.fx, (p.y - k.cy) / k.fy);
    let x1: Vec<Vector2<f64>> = pixels1.iter().map(norm).collect();
    let x2: Vec<Vector2<f64>> = pixels2.iter().map(norm).collect();
    let problem = EssentialProblem {
        pixels1,
        pixels2,
        x1: &x1,
        x2: &x2,
        kinv,
    };
    let ransac_config = RansacConfig {
        threshold: config.threshold_px,
        confidence: config.confidence,
        max_iterations: config.max_iterations,
        min_iterations: 0,
        seed: config.seed,
    };
    let out = ransac(&problem, &ransac_config)?;
    let mut inliers = out.inliers;
    let (mut t_21, count) = choose_by_cheirality(&out.model.e, &x1, &x2, &inliers)
        .map_err(|e| Error::degenerate("relative pose", format!("best model unusable: {e}")))?;
    if count < ESSENTIAL_MIN_POINTS {
        return Err(Error::degenerate(
            "relative pose",
            format!("only {count} inliers triangulate in front of both views"),
        ));
    }
    inliers = classify(&problem, &t_21, config.threshold_px);
    if config.refine_iterations > 0 {
        // Refine and re-classify until the inlier set is stable: in the narrow valley of the
        // rotation/translation (bas-relief) ambiguity a slightly wrong pose rejects exactly the
        // true inliers that would correct it, so one refinement on the first set is not enough.
        for _ in 0..MAX_REFINE_ROUNDS {
            t_21 = refine_relative_pose(
                pixels1,
                pixels2,
                &inliers,
                k,
                &t_21,
                config.refine_iterations,
            )?;
            let next = classify(&problem, &t_21, config.threshold_px);
            let stable = next == inliers;
            inliers = next;
            if stable || inliers.iter().filter(|&&b| b).count() < ESSENTIAL_MIN_POINTS {
                break;
            }
        }
    }
    let num_inliers = inliers.iter().filter(|&&b| b).count();
    if num_inliers < ESSENTIAL_MIN_POINTS {
        return Err(Error::degenerate(
            "relative pose",
            format!("{num_inliers} inliers, fewer than {ESSENTIAL_MIN_POINTS}"),
        ));
    }
    check_constrains_essential(&x1, &x2, &inliers)?;
    Ok(RelativePose {
        essential: essential_from_pose(&t_21),
        t_21,
        inliers,
        num_inliers,
        ransac_iterations: out.iterations,
    })
}

fn validate_pairs(a: &[Vector2<f64>], b: &[Vector2<f64>], what: &str) -> Result<()> {
    if a.len() != b.len() {
        return Err(Error::size_mismatch(
            format!("{what} correspondences (frame 2 against frame 1)"),
            a.len(),
            b.len(),
        ));
    }
    if a.len() < ESSENTIAL_MIN_POINTS {
        return Err(Error::degenerate(
            what,
            format!(
                "{} correspondences, at least {ESSENTIAL_MIN_POINTS} needed",
                a.len()
            ),
        ));
    }
    for (name, pts) in [("frame 1", a), ("frame 2", b)] {
        if let Some(i) = pts.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
            return Err(Error::invalid(
                format!("{what} point {i} in {name}"),
                "not finite",
            ));
        }
    }
    Ok(())
}

/// Errors unless the masked correspondences constrain E in at least five independent directions:
/// coincident points, or points on one line in both images (a plane through a camera centre),
/// leave a family of essential matrices that fit them all, so a "pose" would be arbitrary.
fn check_constrains_essential(
    x1: &[Vector2<f64>],
    x2: &[Vector2<f64>],
    mask: &[bool],
) -> Result<()> {
    let idx: Vec<usize> = (0..x1.len()).filter(|&i| mask[i]).collect();
    let mut q = DMatrix::<f64>::zeros(idx.len().max(9), 9);
    for (r, &i) in idx.iter().enumerate() {
        let (a, b) = (&x1[i], &x2[i]);
        let (q1, q2) = ([a.x, a.y, 1.0], [b.x, b.y, 1.0]);
        for u in 0..3 {
            for v in 0..3 {
                q[(r, 3 * u + v)] = q2[u] * q1[v];
            }
        }
    }
    let sv = q.singular_values();
    let mut sv: Vec<f64> = sv.iter().copied().collect();
    sv.sort_by(|a, b| b.total_cmp(a));
    if sv.len() < 5 || sv[4] <= 1e-9 * sv[0] {
        return Err(Error::degenerate(
            "relative pose",
            "the inlier correspondences do not determine an essential matrix (coincident points, \
             or points on one line in both images)",
        ));
    }
    Ok(())
}

fn k_inverse(k: &Intrinsics) -> Matrix3<f64> {
    Matrix3::new(
        1.0 / k.fx,
        0.0,
        -k.cx / k.fx,
        0.0,
        1.0 / k.fy,
        -k.cy / k.fy,
        0.0,
        0.0,
        1.0,
    )
}

/// Inlier mask of a pose: Sampson distance below the threshold and in front of both views.
fn classify(problem: &EssentialProblem<'_>, t_21: &Se3, threshold: f64) -> Vec<bool> {
    let model = problem.model(essential_from_pose(t_21));
    (0..problem.num_data())
        .map(|i| {
            problem.residual(&model, i) < threshold
                && in_front_of_both(t_21, &problem.x1[i], &problem.x2[i])
        })
        .collect()
}

fn in_front_of_both(t_21: &Se3, x1: &Vector2<f64>, x2: &Vector2<f64>) -> bool {
    match triangulate_two_view(t_21, x1, x2, TriangulationMethod::Dlt) {
        Ok(p1) => p1.z > 0.0 && t_21.transform_point(&p1).z > 0.0,
        Err(_) => false,
    }
}

/// The four `(R, t)` of an essential matrix (Hartley & Zisserman, result 9.19), `|t| = 1`.
///
/// Errors: non-finite input, or a matrix whose two largest singular values are not close to
/// equal with the third near zero, i.e. not an essential matrix (`invalid`).
pub fn decompose_essential(e: &Matrix3<f64>) -> Result<[Se3; 4]> {
    if !e.iter().all(|v| v.is_finite()) {
        return Err(Error::invalid("essential matrix", "not finite"));
    }
    let svd = SVD::try_new(*e, true, true, 1e-15, 500)
        .ok_or_else(|| Error::degenerate("essential decomposition", "SVD did not converge"))?;
    let (Some(mut u), Some(mut vt)) = (svd.u, svd.v_t) else {
        return Err(Error::degenerate(
            "essential decomposition",
            "SVD without U, V",
        ));
    };
    let s = svd.singular_values;
    if s[0].is_nan() || s[0] <= 0.0 || s[1] < 0.5 * s[0] || s[2] > 0.1 * s[0] {
        return Err(Error::invalid(
            "essential matrix",
            format!(
                "singular values {:.3e} {:.3e} {:.3e} are not (s, s, 0)",
                s[0], s[1], s[2]
            ),
        ));
    }
    // E is defined up to sign, so U and V may be flipped to proper rotations.
    if u.determinant() < 0.0 {
        u = -u;
    }
    if vt.determinant() < 0.0 {
        vt = -vt;
    }
    let w = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    let ra = So3::from_matrix_unchecked(&(u * w * vt));
    let rb = So3::from_matrix_unchecked(&(u * w.transpose() * vt));
    let t: Vector3<f64> = u.column(2).into_owned();
    Ok([
        Se3::new(ra, t),
        Se3::new(ra, -t),
        Se3::new(rb, t),
        Se3::new(rb, -t),
    ])
}

/// The decomposition of `e` with the most `mask`ed correspondences in front of both views, and
/// that count.
fn choose_by_cheirality(
    e: &Matrix3<f64>,
    x1: &[Vector2<f64>],
    x2: &[Vector2<f64>],
    mask: &[bool],
) -> Result<(Se3, usize)> {
    let candidates = decompose_essential(e)?;
    let mut best = (candidates[0], 0usize);
    for cand in candidates {
        let count = (0..x1.len())
            .filter(|&i| mask[i] && in_front_of_both(&cand, &x1[i], &x2[i]))
            .count();
        if count > best.1 {
            best = (cand, count);
        }
    }
    Ok(best)
}

/// The essential matrices (up to 10, unit Frobenius norm) consistent with five or more normalised
/// correspondences `x2[i]^T E x1[i] = 0`; with more than five, the null space is the least-squares
/// one.
///
/// Errors: mismatched lengths, fewer than five points, non-finite input. An empty list means the
/// configuration admits no real solution.
#[allow(dead_code, reason = "only the unit tests use it")]
pub fn five_point(x1: &[Vector2<f64>], x2: &[Vector2<f64>]) -> Result<Vec<Matrix3<f64>>> {
    validate_pairs(x1, x2, "5-point solver")?;
    let mut out = Vec::with_capacity(10);
    five_point_into(x1, x2, &mut out);
    Ok(out)
}

/// A candidate essential matrix with the fundamental matrix used to score it in pixels.
#[derive(Debug, Clone, Copy)]
struct EssentialModel {
    e: Matrix3<f64>,
    f: Matrix3<f64>,
}

struct EssentialProblem<'a> {
    pixels1: &'a [Vector2<f64>],
    pixels2: &'a [Vector2<f64>],
    x1: &'a [Vector2<f64>],
    x2: &'a [Vector2<f64>],
    kinv: Matrix3<f64>,
}

impl EssentialProblem<'_> {
    fn model(&self, e: Matrix3<f64>) -> EssentialModel {
        EssentialModel {
            e,
            f: self.kinv.transpose() * e * self.kinv,
        }
    }
}

impl RansacProblem for EssentialProblem<'_> {
    type Model = EssentialModel;

    fn num_data(&self) -> usize {
        self.x1.len()
    }

    fn sample_size(&self) -> usize {
        ESSENTIAL_MIN_POINTS
    }

    fn fit(&self, s: &[usize], models: &mut Vec<EssentialModel>) {
        let a: [Vector2<f64>; 5] = std::array::from_fn(|i| self.x1[s[i]]);
        let b: [Vector2<f64>; 5] = std::array::from_fn(|i| self.x2[s[i]]);
        let mut es = Vec::with_capacity(10);
        five_point_into(&a, &b, &mut es);
        models.extend(es.into_iter().map(|e| self.model(e)));
    }

    fn residual(&self, m: &EssentialModel, i: usize) -> f64 {
        sampson_distance(&m.f, &self.pixels1[i], &self.pixels2[i]).abs()
    }
}

/// Signed Sampson distance of a correspondence under `f` (`x2^T F x1 = 0`), in the units of the
/// points: `x2^T F x1 / sqrt((F x1)_0^2 + (F x1)_1^2 + (F^T x2)_0^2 + (F^T x2)_1^2)`.
pub fn sampson_distance(f: &Matrix3<f64>, p1: &Vector2<f64>, p2: &Vector2<f64>) -> f64 {
    sampson_with_gradient(f, p1, p2).0
}

/// The signed Sampson distance and its gradient with respect to the entries of `f`.
fn sampson_with_gradient(
    f: &Matrix3<f64>,
    p1: &Vector2<f64>,
    p2: &Vector2<f64>,
) -> (f64, Matrix3<f64>) {
    let h1 = Vector3::new(p1.x, p1.y, 1.0);
    let h2 = Vector3::new(p2.x, p2.y, 1.0);
    let l2 = f * h1;
    let l1 = f.transpose() * h2;
    let e = h2.dot(&l2);
    let s = l2.x * l2.x + l2.y * l2.y + l1.x * l1.x + l1.y * l1.y;
    if s.is_nan() || s <= 0.0 {
        return (f64::INFINITY, Matrix3::zeros());
    }
    let inv = 1.0 / s.sqrt();
    let r = e * inv;
    // d e / d F_ij = h2_i h1_j;  d s / d F_ij = 2 l2_i h1_j [i < 2] + 2 h2_i l1_j [j < 2].
    let mut grad = h2 * h1.transpose() * inv;
    let c = -0.5 * e * inv * inv * inv;
    for i in 0..3 {
        for j in 0..3 {
            let mut ds = 0.0;
            if i < 2 {
                ds += 2.0 * l2[i] * h1[j];
            }
            if j < 2 {
                ds += 2.0 * h2[i] * l1[j];
            }
            grad[(i, j)] += c * ds;
        }
    }
    (r, grad)
}

/// Two unit vectors spanning the tangent plane of the unit sphere at `t`.
fn tangent_basis(t: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let a = if t.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let b1 = t.cross(&a).normalize();
    let b2 = t.cross(&b1).normalize();
    (b1, b2)
}

/// Applies the 5-vector `[omega; alpha]`: `R <- Exp(omega) R`, `t <- normalise(t + B alpha)`.
fn apply_step(t_21: &Se3, step: &SMatrix<f64, 5, 1>) -> Se3 {
    let (b1, b2) = tangent_basis(&t_21.translation);
    let w = Vector3::new(step[0], step[1], step[2]);
    let t = (t_21.translation + b1 * step[3] + b2 * step[4]).normalize();
    Se3::new(So3::exp(&w) * t_21.rotation, t)
}

/// Sampson residual (pixels) of one correspondence and its Jacobian with respect to the 5-vector of
/// [`apply_step`] at zero.
fn residual_and_jacobian(
    t_21: &Se3,
    kinv: &Matrix3<f64>,
    p1: &Vector2<f64>,
    p2: &Vector2<f64>,
) -> (f64, SMatrix<f64, 1, 5>) {
    let r = t_21.rotation.matrix();
    let t = t_21.translation;
    let e = hat(&t) * r;
    let f = kinv.transpose() * e * kinv;
    let (res, g) = sampson_with_gradient(&f, p1, p2);
    // <G, Kinv^T dE Kinv> = <Kinv G Kinv^T, dE>.
    let ge = kinv * g * kinv.transpose();
    let (b1, b2) = tangent_basis(&t);
    let mut j = SMatrix::<f64, 1, 5>::zeros();
    for (k, axis) in [Vector3::x(), Vector3::y(), Vector3::z()]
        .iter()
        .enumerate()
    {
        // d/d omega_k of [t]_x Exp(omega) R at 0 is [t]_x [e_k]_x R.
        j[k] = ge.dot(&(hat(&t) * hat(axis) * r));
    }
    j[3] = ge.dot(&(hat(&b1) * r));
    j[4] = ge.dot(&(hat(&b2) * r));
    (res, j)
}

/// Levenberg-Marquardt on the summed squared Sampson distances (pixels) of the `mask`ed
/// correspondences, over `R <- Exp(omega) R` and `t` on the unit sphere.
///
/// Errors: mismatched lengths, fewer than five masked correspondences.
pub fn refine_relative_pose(
    pixels1: &[Vector2<f64>],
    pixels2: &[Vector2<f64>],
    mask: &[bool],
    k: &Intrinsics,
    t_21: &Se3,
    iterations: usize,
) -> Result<Se3> {
    validate_pairs(pixels1, pixels2, "relative pose refinement")?;
    if mask.len() != pixels1.len() {
        return Err(Error::size_mismatch(
            "relative pose refinement mask",
            pixels1.len(),
            mask.len(),
        ));
    }
    let n_used = mask.iter().filter(|&&b| b).count();
    if n_used < ESSENTIAL_MIN_POINTS {
        return Err(Error::degenerate(
            "relative pose refinement",
            format!("{n_used} correspondences, at least {ESSENTIAL_MIN_POINTS} needed"),
        ));
    }
    let kinv = k_inverse(k);
    let cost_of = |t: &Se3| -> f64 {
        let f = kinv.transpose() * essential_from_pose(t) * kinv;
        (0..pixels1.len())
            .filter(|&i| mask[i])
            .map(|i| sampson_distance(&f, &pixels1[i], &pixels2[i]).powi(2))
            .sum()
    };
    let start = Se3::new(t_21.rotation, t_21.translation.normalize());
    let settings = LmSettings {
        iterations,
        initial_lambda: 1e-3,
        min_step_norm: 1e-12,
    };
    let normal_equations = |pose: &Se3| {
        let mut h = SMatrix::<f64, 5, 5>::zeros();
        let mut g = SMatrix::<f64, 5, 1>::zeros();
        for i in (0..pixels1.len()).filter(|&i| mask[i]) {
            let (r, j) = residual_and_jacobian(pose, &kinv, &pixels1[i], &pixels2[i]);
            if r.is_finite() {
                h += j.transpose() * j;
                g += j.transpose() * r;
            }
        }
        (h, g)
    };
    let pose = minimise(start, &settings, cost_of, normal_equations, apply_step);
    Ok(pose)
}

#[cfg(test)]
mod tests;
