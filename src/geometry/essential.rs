//! Calibrated two-view geometry: the essential matrix from the 5-point solver in RANSAC, its
//! decomposition into a relative pose with a cheirality check, and Levenberg-Marquardt refinement.
//!
//! Conventions: `p_2 = T_21 p_1` (frame 1 to frame 2), `E = [t]_x R`, and the epipolar constraint
//! `x_2^T E x_1 = 0` on homogeneous normalised coordinates. The translation has unit norm: two
//! views alone do not fix the scale.
//!
//! The minimal solver is Nister's (PAMI 2004) in its Groebner-basis form (Stewenius et al. 2006):
//! the correspondences give a 4-dimensional null space `E = x X + y Y + z Z + W`; the cubic
//! constraints `det E = 0` and `2 E E^T E - tr(E E^T) E = 0` give 10 equations in the 20
//! monomials of degree <= 3; Gauss-Jordan elimination of the first 10 monomials and Nister's row
//! combinations give a 3x3 polynomial matrix `B(z) [x y 1]^T = 0` whose determinant is of degree 10.
//! Unlike the 8-point algorithm, it is not degenerate for points on a plane (the road), which is
//! why the geometric front end uses it.
//!
//! Outliers are rejected on the Sampson distance in pixels (the first-order geometric error,
//! Hartley & Zisserman eq. 11.9), with the fundamental matrix `F = K^-T E K^-1`.

use nalgebra::{DMatrix, Matrix3, SMatrix, SVD, Vector2, Vector3};

use super::levenberg_marquardt::{LmSettings, minimise};
use super::ransac::{RansacConfig, RansacProblem, ransac};
use super::so3::hat;
use super::triangulation::{TriangulationMethod, triangulate_two_view};
use super::{Intrinsics, Se3, So3, poly};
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

/// Monomials of degree <= 3 in (x, y, z) in the order of Nister's elimination: the first ten are
/// eliminated, the last ten are `x * {z^2, z, 1}`, `y * {z^2, z, 1}`, `{z^3, z^2, z, 1}`.
const MONOMIALS: [(usize, usize, usize); 20] = [
    (3, 0, 0),
    (0, 3, 0),
    (2, 1, 0),
    (1, 2, 0),
    (2, 0, 1),
    (2, 0, 0),
    (0, 2, 1),
    (0, 2, 0),
    (1, 1, 1),
    (1, 1, 0),
    (1, 0, 2),
    (1, 0, 1),
    (1, 0, 0),
    (0, 1, 2),
    (0, 1, 1),
    (0, 1, 0),
    (0, 0, 3),
    (0, 0, 2),
    (0, 0, 1),
    (0, 0, 0),
];

/// A polynomial of degree <= 3 in (x, y, z), dense: coefficient of `x^i y^j z^k` at `16 i + 4 j + k`.
type Poly3 = [f64; 64];

fn pidx(i: usize, j: usize, k: usize) -> usize {
    16 * i + 4 * j + k
}

/// Product of polynomials of degrees `da` and `db` (`da + db <= 3`).
fn pmul(a: &Poly3, da: usize, b: &Poly3, db: usize) -> Poly3 {
    let mut out = [0.0; 64];
    for i in 0..=da {
        for j in 0..=da - i {
            for k in 0..=da - i - j {
                let ca = a[pidx(i, j, k)];
                if ca == 0.0 {
                    continue;
                }
                for p in 0..=db {
                    for q in 0..=db - p {
                        for r in 0..=db - p - q {
                            out[pidx(i + p, j + q, k + r)] += ca * b[pidx(p, q, r)];
                        }
                    }
                }
            }
        }
    }
    out
}

fn padd(a: &mut Poly3, s: f64, b: &Poly3) {
    for (x, y) in a.iter_mut().zip(b.iter()) {
        *x += s * y;
    }
}

// Matrix-index loops mirror the formulas (E_ik E_jk, sum over k) more readably than iterators.
#[allow(clippy::needless_range_loop)]
fn five_point_into(x1: &[Vector2<f64>], x2: &[Vector2<f64>], out: &mut Vec<Matrix3<f64>>) {
    // 1. Null space of the epipolar constraints: row i holds q2_a q1_b at 3a + b.
    let rows = x1.len().max(9);
    let mut q = DMatrix::<f64>::zeros(rows, 9);
    for (r, (a, b)) in x1.iter().zip(x2).enumerate() {
        let q1 = [a.x, a.y, 1.0];
        let q2 = [b.x, b.y, 1.0];
        for i in 0..3 {
            for j in 0..3 {
                q[(r, 3 * i + j)] = q2[i] * q1[j];
            }
        }
    }
    let Some(svd) = SVD::try_new(q, false, true, 1e-15, 500) else {
        return;
    };
    let Some(vt) = svd.v_t else { return };
    if vt.nrows() < 9 {
        return;
    }
    // E = x X + y Y + z Z + W, with X..W the right singular vectors of the 4 smallest values.
    let basis: [Matrix3<f64>; 4] = std::array::from_fn(|b| {
        let row = vt.row(5 + b);
        Matrix3::from_fn(|i, j| row[3 * i + j])
    });

    // 2. E's entries as linear polynomials.
    let mut e = [[[0.0; 64]; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            e[i][j][pidx(1, 0, 0)] = basis[0][(i, j)];
            e[i][j][pidx(0, 1, 0)] = basis[1][(i, j)];
            e[i][j][pidx(0, 0, 1)] = basis[2][(i, j)];
            e[i][j][pidx(0, 0, 0)] = basis[3][(i, j)];
        }
    }

    // 3. The ten cubic constraints.
    let mut eet = [[[0.0; 64]; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            for k in 0..3 {
                let p = pmul(&e[i][k], 1, &e[j][k], 1);
                padd(&mut eet[i][j], 1.0, &p);
            }
        }
    }
    let mut trace = [0.0; 64];
    for (i, row) in eet.iter().enumerate() {
        padd(&mut trace, 1.0, &row[i]);
    }
    let mut eqs: Vec<Poly3> = Vec::with_capacity(10);
    // det E by cofactor expansion along the first row.
    let mut det = [0.0; 64];
    for (c, sign) in [(0usize, 1.0), (1, -1.0), (2, 1.0)] {
        let (c1, c2) = match c {
            0 => (1, 2),
            1 => (0, 2),
            _ => (0, 1),
        };
        let mut minor = pmul(&e[1][c1], 1, &e[2][c2], 1);
        padd(&mut minor, -1.0, &pmul(&e[1][c2], 1, &e[2][c1], 1));
        padd(&mut det, sign, &pmul(&minor, 2, &e[0][c], 1));
    }
    eqs.push(det);
    for i in 0..3 {
        for j in 0..3 {
            let mut p = [0.0; 64];
            for k in 0..3 {
                padd(&mut p, 2.0, &pmul(&eet[i][k], 2, &e[k][j], 1));
            }
            padd(&mut p, -1.0, &pmul(&trace, 2, &e[i][j], 1));
            eqs.push(p);
        }
    }
    let mut a = SMatrix::<f64, 10, 10>::zeros();
    let mut b = SMatrix::<f64, 10, 10>::zeros();
    for (r, eq) in eqs.iter().enumerate() {
        for (c, &(i, j, k)) in MONOMIALS.iter().enumerate() {
            let v = eq[pidx(i, j, k)];
            if c < 10 {
                a[(r, c)] = v;
            } else {
                b[(r, c - 10)] = v;
            }
        }
    }

    // 4. Gauss-Jordan: row i now reads  m_i + sum_j g[i][j] b_j = 0.
    let Some(g) = a.full_piv_lu().solve(&b) else {
        return;
    };
    if !g.iter().all(|v| v.is_finite()) {
        return;
    }
    // Row polynomials in z of the x, y and 1 parts (ascending powers of z).
    let parts = |r: usize| -> [Vec<f64>; 3] {
        let c = |j: usize| g[(r, j)];
        [
            vec![c(2), c(1), c(0)],
            vec![c(5), c(4), c(3)],
            vec![c(9), c(8), c(7), c(6)],
        ]
    };
    // Nister's <k> = <e> - z <f> etc.: (x^2 z row) - z (x^2 row), (y^2 z) - z (y^2), (xyz) - z (xy).
    let bz: [[Vec<f64>; 3]; 3] = [(4usize, 5usize), (6, 7), (8, 9)].map(|(hi, lo)| {
        let ph = parts(hi);
        let pl = parts(lo);
        std::array::from_fn(|c| {
            let mut shifted = vec![0.0];
            shifted.extend_from_slice(&pl[c]);
            poly::add_scaled(&ph[c], -1.0, &shifted)
        })
    });

    // 5. det B(z), degree 10, and its real roots.
    let minor = |r1: usize, c1: usize, r2: usize, c2: usize| {
        poly::add_scaled(
            &poly::mul(&bz[r1][c1], &bz[r2][c2]),
            -1.0,
            &poly::mul(&bz[r1][c2], &bz[r2][c1]),
        )
    };
    let mut det_b = poly::mul(&bz[0][0], &minor(1, 1, 2, 2));
    det_b = poly::add_scaled(&det_b, -1.0, &poly::mul(&bz[0][1], &minor(1, 0, 2, 2)));
    det_b = poly::add_scaled(&det_b, 1.0, &poly::mul(&bz[0][2], &minor(1, 0, 2, 1)));

    for z in poly::real_roots(&det_b) {
        let bm = Matrix3::from_fn(|r, c| poly::eval_with_derivative(&bz[r][c], z).0);
        // [x y 1] is B(z)'s null vector: the cross product of its two most independent rows.
        let rows = [
            bm.row(0).transpose(),
            bm.row(1).transpose(),
            bm.row(2).transpose(),
        ];
        let v = [
            rows[0].cross(&rows[1]),
            rows[0].cross(&rows[2]),
            rows[1].cross(&rows[2]),
        ]
        .into_iter()
        .max_by(|p, q| p.norm_squared().total_cmp(&q.norm_squared()))
        .unwrap_or_else(Vector3::zeros);
        if v.z.abs() <= 1e-14 * v.norm() || !v.iter().all(|t| t.is_finite()) {
            continue;
        }
        let s = polish_solution(&eqs, [v.x / v.z, v.y / v.z, z]);
        let (x, y, z) = (s.x, s.y, s.z);
        let em = basis[0] * x + basis[1] * y + basis[2] * z + basis[3];
        let n = em.norm();
        if !(n > 0.0 && n.is_finite()) {
            continue;
        }
        let em = em / n;
        // Keep only (near-)essential matrices. A root kept from a complex pair with a tiny
        // imaginary part (poly.rs) satisfies the constraints to that order and is worth
        // scoring; degenerate data (coincident or collinear points) give rank-1 matrices with a
        // residual of order 1.
        let c = 2.0 * em * em.transpose() * em - (em * em.transpose()).trace() * em;
        if c.norm() < 1e-4 && em.determinant().abs() < 1e-4 {
            out.push(em);
        }
    }
}

/// Value and gradient of a cubic `Poly3` at `(x, y, z)`.
fn peval_grad(p: &Poly3, v: &[f64; 3]) -> (f64, [f64; 3]) {
    let pw = |b: f64| [1.0, b, b * b, b * b * b];
    let (px, py, pz) = (pw(v[0]), pw(v[1]), pw(v[2]));
    let mut val = 0.0;
    let mut g = [0.0; 3];
    for &(i, j, k) in &MONOMIALS {
        let c = p[pidx(i, j, k)];
        if c == 0.0 {
            continue;
        }
        val += c * px[i] * py[j] * pz[k];
        if i > 0 {
            g[0] += c * i as f64 * px[i - 1] * py[j] * pz[k];
        }
        if j > 0 {
            g[1] += c * j as f64 * px[i] * py[j - 1] * pz[k];
        }
        if k > 0 {
            g[2] += c * k as f64 * px[i] * py[j] * pz[k - 1];
        }
    }
    (val, g)
}

/// Gauss-Newton on the ten cubic constraints, from a root of det B(z). Forming det B(z) and
/// eliminating costs digits when roots cluster; a few steps on the original equations get them back.
fn polish_solution(eqs: &[Poly3], start: [f64; 3]) -> Vector3<f64> {
    let residual = |v: &[f64; 3]| -> f64 { eqs.iter().map(|p| peval_grad(p, v).0.powi(2)).sum() };
    let mut v = start;
    let mut cost = residual(&v);
    for _ in 0..5 {
        let mut jtj = Matrix3::<f64>::zeros();
        let mut jtr = Vector3::<f64>::zeros();
        for p in eqs {
            let (r, g) = peval_grad(p, &v);
            let g = Vector3::from(g);
            jtj += g * g.transpose();
            jtr += g * r;
        }
        let Some(chol) = jtj.cholesky() else { break };
        let step = chol.solve(&jtr);
        let cand = [v[0] - step[0], v[1] - step[1], v[2] - step[2]];
        let c = residual(&cand);
        if c.is_nan() || c >= cost {
            break;
        }
        v = cand;
        cost = c;
    }
    Vector3::from(v)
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
mod tests {
    use super::super::ransac::Pcg32;
    use super::super::triangulation::{TriangulationMethod, parallax_angle, triangulate_two_view};
    use super::*;

    fn kitti() -> Intrinsics {
        Intrinsics::new(707.0912, 707.0912, 601.8873, 183.1104, 1226, 370).expect("k")
    }

    fn normalised(k: &Intrinsics, p: &Vector2<f64>) -> Vector2<f64> {
        Vector2::new((p.x - k.cx) / k.fx, (p.y - k.cy) / k.fy)
    }

    fn rotation_error_deg(a: &So3, b: &So3) -> f64 {
        (*a * b.inverse()).angle().to_degrees()
    }

    fn direction_error_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
        a.cross(b).norm().atan2(a.dot(b)).to_degrees()
    }

    /// Fits the sign/scale of `e` to `truth` and returns the residual norm.
    fn essential_distance(e: &Matrix3<f64>, truth: &Matrix3<f64>) -> f64 {
        let t = truth / truth.norm();
        let e = e / e.norm();
        (e - t).norm().min((e + t).norm())
    }

    #[test]
    fn five_point_noise_free_contains_the_truth() {
        let mut rng = Pcg32::new(31);
        let (mut worst, mut total) = (0.0f64, 0usize);
        for trial in 0..100 {
            let w = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.3;
            let t = Vector3::new(rng.normal(), rng.normal(), rng.normal());
            let t_21 = Se3::new(So3::exp(&w), t);
            let truth = essential_from_pose(&t_21);
            let mut x1 = Vec::new();
            let mut x2 = Vec::new();
            while x1.len() < 5 {
                let p1 = Vector3::new(
                    rng.normal() * 3.0,
                    rng.normal() * 3.0,
                    4.0 + 10.0 * rng.next_f64(),
                );
                let p2 = t_21.transform_point(&p1);
                if p2.z > 0.5 {
                    x1.push(Vector2::new(p1.x / p1.z, p1.y / p1.z));
                    x2.push(Vector2::new(p2.x / p2.z, p2.y / p2.z));
                }
            }
            let es = five_point(&x1, &x2).expect("five point");
            assert!(
                !es.is_empty() && es.len() <= 10,
                "trial {trial}: {} solutions",
                es.len()
            );
            for e in &es {
                // Every solution is an essential matrix satisfying the five constraints.
                assert!(
                    e.determinant().abs() < 1e-10,
                    "trial {trial}: det {}",
                    e.determinant()
                );
                let c = 2.0 * e * e.transpose() * e - (e * e.transpose()).trace() * e;
                assert!(
                    c.norm() < 1e-10,
                    "trial {trial}: trace constraint {}",
                    c.norm()
                );
                for (a, b) in x1.iter().zip(&x2) {
                    let r = Vector3::new(b.x, b.y, 1.0).dot(&(e * Vector3::new(a.x, a.y, 1.0)));
                    assert!(r.abs() < 1e-10, "trial {trial}: epipolar residual {r}");
                }
            }
            let best = es
                .iter()
                .map(|e| essential_distance(e, &truth))
                .fold(f64::INFINITY, f64::min);
            assert!(best < 1e-6, "trial {trial}: best distance {best}");
            worst = worst.max(best);
            total += es.len();
        }
        println!(
            "5-point, 100 noise-free trials: worst distance of the best solution to the truth {worst:.2e}, {:.1} solutions on average",
            total as f64 / 100.0
        );
    }

    #[test]
    fn bad_input_gives_errors_not_poses() {
        let k = kitti();
        let cfg = EssentialConfig::default();
        let p: Vec<Vector2<f64>> = (0..20)
            .map(|i| Vector2::new(100.0 + 37.0 * i as f64, 50.0 + 13.0 * (i % 7) as f64))
            .collect();
        let q: Vec<Vector2<f64>> = p.iter().map(|v| v + Vector2::new(3.0, 1.0)).collect();
        for n in 0..5 {
            assert!(matches!(
                estimate_relative_pose(&p[..n], &q[..n], &k, &cfg),
                Err(Error::Degenerate { .. })
            ));
            assert!(matches!(
                five_point(&p[..n], &q[..n]),
                Err(Error::Degenerate { .. })
            ));
        }
        assert!(matches!(
            estimate_relative_pose(&p[..10], &q[..9], &k, &cfg),
            Err(Error::SizeMismatch { .. })
        ));
        let mut bad = q.clone();
        bad[3].y = f64::NAN;
        assert!(matches!(
            estimate_relative_pose(&p, &bad, &k, &cfg),
            Err(Error::InvalidInput { .. })
        ));
        assert!(matches!(
            estimate_relative_pose(
                &p,
                &q,
                &k,
                &EssentialConfig {
                    threshold_px: -1.0,
                    ..cfg
                }
            ),
            Err(Error::InvalidInput { .. })
        ));
        // Coincident correspondences: every E through one epipolar constraint fits them all.
        let same_p = vec![Vector2::new(400.0, 200.0); 30];
        let same_q = vec![Vector2::new(410.0, 203.0); 30];
        assert!(matches!(
            estimate_relative_pose(&same_p, &same_q, &k, &cfg),
            Err(Error::Degenerate { .. })
        ));
        // Points on one line in both images (a plane through both camera centres).
        let t_21 = Se3::new(
            So3::exp(&Vector3::new(0.0, 0.02, 0.0)),
            Vector3::new(-1.0, 0.0, 0.0),
        );
        let (mut lp, mut lq) = (Vec::new(), Vec::new());
        for i in 0..40 {
            let p1 = Vector3::new(-4.0 + 0.2 * i as f64, 0.0, 8.0 + 0.3 * i as f64);
            lp.push(k.project(&p1).expect("front"));
            lq.push(k.project(&t_21.transform_point(&p1)).expect("front"));
        }
        let r = estimate_relative_pose(&lp, &lq, &k, &cfg);
        assert!(matches!(r, Err(Error::Degenerate { .. })), "{r:?}");
    }

    #[test]
    fn decomposition_has_the_truth_and_cheirality_picks_it() {
        let mut rng = Pcg32::new(8);
        let t_21 = Se3::new(
            So3::exp(&Vector3::new(0.05, -0.2, 0.03)),
            Vector3::new(0.3, 0.1, -0.9).normalize(),
        );
        let e = essential_from_pose(&t_21) * -2.5; // any scale and sign
        let cands = decompose_essential(&e).expect("decompose");
        let found = cands.iter().any(|c| {
            rotation_error_deg(&c.rotation, &t_21.rotation) < 1e-9
                && (c.translation - t_21.translation).norm() < 1e-9
        });
        assert!(found);
        let (mut x1, mut x2) = (Vec::new(), Vec::new());
        for _ in 0..20 {
            let p1 = Vector3::new(rng.normal(), rng.normal(), 5.0 + rng.next_f64());
            let p2 = t_21.transform_point(&p1);
            x1.push(Vector2::new(p1.x / p1.z, p1.y / p1.z));
            x2.push(Vector2::new(p2.x / p2.z, p2.y / p2.z));
        }
        let (best, count) = choose_by_cheirality(&e, &x1, &x2, &[true; 20]).expect("choose");
        assert_eq!(count, 20);
        assert!(rotation_error_deg(&best.rotation, &t_21.rotation) < 1e-9);
        assert!((best.translation - t_21.translation).norm() < 1e-9);
        assert!(decompose_essential(&Matrix3::identity()).is_err());
        assert!(decompose_essential(&Matrix3::from_element(f64::NAN)).is_err());
    }

    #[test]
    fn sampson_gradient_and_pose_jacobian_match_finite_differences() {
        let k = kitti();
        let kinv = k_inverse(&k);
        let t_21 = Se3::new(
            So3::exp(&Vector3::new(0.02, 0.1, -0.04)),
            Vector3::new(0.2, -0.1, 1.0).normalize(),
        );
        let p1 = Vector2::new(400.0, 120.0);
        let p2 = Vector2::new(431.0, 140.0);
        let f = kinv.transpose() * essential_from_pose(&t_21) * kinv;
        let (_, g) = sampson_with_gradient(&f, &p1, &p2);
        let h = 1e-7 * f.norm();
        for i in 0..3 {
            for j in 0..3 {
                let mut fp = f;
                fp[(i, j)] += h;
                let mut fm = f;
                fm[(i, j)] -= h;
                let fd =
                    (sampson_distance(&fp, &p1, &p2) - sampson_distance(&fm, &p1, &p2)) / (2.0 * h);
                assert!(
                    (fd - g[(i, j)]).abs() < 1e-5 * (1.0 + g[(i, j)].abs()),
                    "dF {i}{j}: {} vs {fd}",
                    g[(i, j)]
                );
            }
        }
        let (_, jac) = residual_and_jacobian(&t_21, &kinv, &p1, &p2);
        let res = |t: &Se3| {
            let f = kinv.transpose() * essential_from_pose(t) * kinv;
            sampson_distance(&f, &p1, &p2)
        };
        let h = 1e-6;
        for d in 0..5 {
            let mut s = SMatrix::<f64, 5, 1>::zeros();
            s[d] = h;
            let rp = res(&apply_step(&t_21, &s));
            s[d] = -h;
            let rm = res(&apply_step(&t_21, &s));
            let fd = (rp - rm) / (2.0 * h);
            assert!(
                (fd - jac[d]).abs() < 1e-5 * (1.0 + jac[d].abs()),
                "param {d}: {} vs {fd}",
                jac[d]
            );
        }
    }

    /// A scene for the RANSAC tests: world points (in frame 1), the true relative pose, noise and
    /// outliers; returns the pixels and the truth mask.
    struct Scene {
        p1: Vec<Vector3<f64>>,
        px1: Vec<Vector2<f64>>,
        px2: Vec<Vector2<f64>>,
        inlier: Vec<bool>,
    }

    fn make_scene(
        rng: &mut Pcg32,
        k: &Intrinsics,
        t_21: &Se3,
        points: impl Fn(&mut Pcg32) -> Vector3<f64>,
        n: usize,
        noise_px: f64,
        outlier_ratio: f64,
    ) -> Scene {
        let in_image = |p: &Vector2<f64>| {
            p.x >= 0.0 && p.y >= 0.0 && p.x <= k.width as f64 - 1.0 && p.y <= k.height as f64 - 1.0
        };
        let mut s = Scene {
            p1: vec![],
            px1: vec![],
            px2: vec![],
            inlier: vec![],
        };
        while s.p1.len() < n {
            let p1 = points(rng);
            let (Some(a), Some(b)) = (k.project(&p1), k.project(&t_21.transform_point(&p1))) else {
                continue;
            };
            if !in_image(&a) || !in_image(&b) {
                continue;
            }
            let noise = |rng: &mut Pcg32| Vector2::new(rng.normal(), rng.normal()) * noise_px;
            s.p1.push(p1);
            s.px1.push(a + noise(rng));
            if rng.next_f64() < outlier_ratio {
                // A wrong match: a random pixel at least 10 px from the right one.
                loop {
                    let o = Vector2::new(
                        rng.next_f64() * (k.width as f64 - 1.0),
                        rng.next_f64() * (k.height as f64 - 1.0),
                    );
                    if (o - b).norm() > 10.0 {
                        s.px2.push(o);
                        break;
                    }
                }
                s.inlier.push(false);
            } else {
                s.px2.push(b + noise(rng));
                s.inlier.push(true);
            }
        }
        s
    }

    /// Runs the estimator on a scene and checks the figures, printing them.
    ///
    /// The depth check is over the inliers whose (estimated) parallax is at least
    /// `min_parallax_deg`: two views fix a point's depth only as well as its parallax allows
    /// (`dz / z ~ sigma / parallax`), so for forward motion the points near the epipole cannot meet
    /// 1% at 0.5 px whatever the solver; the all-inlier figures are printed beside.
    fn check_scene(
        name: &str,
        k: &Intrinsics,
        t_21: &Se3,
        scene: &Scene,
        seed: u64,
        min_parallax_deg: f64,
    ) {
        let config = EssentialConfig {
            seed,
            ..Default::default()
        };
        let start = std::time::Instant::now();
        let rel = estimate_relative_pose(&scene.px1, &scene.px2, k, &config).expect(name);
        let ms = start.elapsed().as_secs_f64() * 1e3;
        let dr = rotation_error_deg(&rel.t_21.rotation, &t_21.rotation);
        let dt = direction_error_deg(&rel.t_21.translation, &t_21.translation);
        // Depth on the inliers, with the (unobservable) scale taken from the true baseline.
        let scaled = Se3::new(
            rel.t_21.rotation,
            rel.t_21.translation * t_21.translation.norm(),
        );
        let mut all_err: Vec<f64> = Vec::new();
        let mut gated_err: Vec<f64> = Vec::new();
        let mut wrong = 0;
        for i in 0..scene.p1.len() {
            if !rel.inliers[i] {
                continue;
            }
            if !scene.inlier[i] {
                wrong += 1;
                continue;
            }
            let p = triangulate_two_view(
                &scaled,
                &normalised(k, &scene.px1[i]),
                &normalised(k, &scene.px2[i]),
                TriangulationMethod::Dlt,
            )
            .expect("triangulate");
            let err = (p.z - scene.p1[i].z).abs() / scene.p1[i].z;
            all_err.push(err);
            if parallax_angle(&[Se3::identity(), scaled], &p).to_degrees() >= min_parallax_deg {
                gated_err.push(err);
            }
        }
        let quantile = |v: &mut Vec<f64>, q: f64| {
            v.sort_by(f64::total_cmp);
            v[((v.len() - 1) as f64 * q).round() as usize]
        };
        let (all_med, all_p90) = (quantile(&mut all_err, 0.5), quantile(&mut all_err, 0.9));
        let (med, p90) = (quantile(&mut gated_err, 0.5), quantile(&mut gated_err, 0.9));
        let true_inliers = scene.inlier.iter().filter(|&&b| b).count();
        println!(
            "{name} (seed {seed}): rotation error {dr:.4} deg, translation direction error {dt:.4} deg, \
             inliers {}/{} (true {true_inliers}, {wrong} false), {} iterations, {ms:.1} ms; depth error: all inliers \
             median {:.2}% p90 {:.2}%, {} with parallax >= {min_parallax_deg} deg median {:.2}% p90 {:.2}%",
            rel.num_inliers,
            scene.p1.len(),
            rel.ransac_iterations,
            all_med * 100.0,
            all_p90 * 100.0,
            gated_err.len(),
            med * 100.0,
            p90 * 100.0,
        );
        assert!(dr < 0.1, "{name}: rotation error {dr} deg");
        assert!(dt < 1.0, "{name}: translation direction error {dt} deg");
        assert!(med < 0.01, "{name}: median depth error {med}");
        assert!(
            gated_err.len() >= 100,
            "{name}: too few points pass the parallax gate"
        );
        assert!(
            rel.num_inliers as f64 > 0.9 * true_inliers as f64,
            "{name}: inliers"
        );
        // A random match falls within 1 px of its epipolar line, in front of both views, with a
        // probability of about 0.3% in a 1226x370 image.
        let outliers = scene.p1.len() - true_inliers;
        assert!(
            wrong as f64 <= 0.02 * outliers as f64,
            "{name}: {wrong} of {outliers} outliers accepted"
        );
    }

    /// `T_21` of a camera that moves by `c2` (in frame 1) and turns by `yaw_deg` about its y axis.
    fn motion(c2: Vector3<f64>, yaw_deg: f64) -> Se3 {
        let r_21 = So3::exp(&Vector3::new(0.0, yaw_deg.to_radians(), 0.0)).inverse();
        Se3::new(r_21, -r_21.act(&c2))
    }

    #[test]
    fn relative_pose_general_rotations_of_5_degrees_and_more() {
        let k = kitti();
        for (seed, deg) in [(1u64, 5.0f64), (2, 10.0), (3, 15.0), (4, 20.0)] {
            let mut rng = Pcg32::new(seed);
            let axis = Vector3::new(rng.normal(), 3.0 * rng.normal(), rng.normal()).normalize();
            let r_21 = So3::exp(&(axis * deg.to_radians()));
            // A sideways-and-forward step of 2 m (a keyframe baseline at road speed).
            let c2 = Vector3::new(1.8, 0.1, 0.8);
            let t_21 = Se3::new(r_21, -r_21.act(&c2));
            let scene = make_scene(
                &mut rng,
                &k,
                &t_21,
                |r| {
                    let z = 4.0 + 16.0 * r.next_f64();
                    Vector3::new(
                        (r.next_f64() - 0.5) * 1.7 * z,
                        (r.next_f64() - 0.5) * 0.5 * z,
                        z,
                    )
                },
                1000,
                0.5,
                0.3,
            );
            check_scene(&format!("rotation {deg} deg"), &k, &t_21, &scene, seed, 3.0);
        }
    }

    #[test]
    fn relative_pose_forward_motion_epipole_in_image() {
        let k = kitti();
        for (seed, yaw) in [(11u64, 0.0f64), (12, 5.0), (13, -8.0)] {
            let mut rng = Pcg32::new(seed);
            let t_21 = motion(Vector3::new(0.05, 0.0, 2.0), yaw);
            // The epipole in image 1 is the projection of camera 2's centre: near the principal point.
            let epipole = k.project(&Vector3::new(0.05, 0.0, 2.0)).expect("ahead");
            assert!(epipole.x > 0.0 && epipole.x < 1225.0 && epipole.y > 0.0 && epipole.y < 369.0);
            // A street: facades 4-9 m either side, the road 1.65 m below the camera, 4-30 m ahead.
            let scene = make_scene(
                &mut rng,
                &k,
                &t_21,
                |r| {
                    let z = 4.0 + 26.0 * r.next_f64();
                    if r.next_f64() < 0.6 {
                        let side = if r.next_f64() < 0.5 { -1.0 } else { 1.0 };
                        Vector3::new(
                            side * (4.0 + 5.0 * r.next_f64()),
                            1.65 - 8.0 * r.next_f64(),
                            z,
                        )
                    } else {
                        Vector3::new((r.next_f64() - 0.5) * 8.0, 1.65, z)
                    }
                },
                1000,
                0.5,
                0.3,
            );
            check_scene(
                &format!("forward, yaw {yaw} deg"),
                &k,
                &t_21,
                &scene,
                seed,
                3.0,
            );
        }
    }

    #[test]
    fn relative_pose_road_plane_dominated() {
        let k = kitti();
        for (seed, yaw) in [(21u64, 5.0f64), (22, -5.0), (23, 10.0)] {
            let mut rng = Pcg32::new(seed);
            let t_21 = motion(Vector3::new(0.1, -0.02, 2.0), yaw);
            // 85% of the points on the road plane (y = 1.65 m, the 8-point solver's degenerate
            // case), the rest on a few poles and a facade.
            let scene = make_scene(
                &mut rng,
                &k,
                &t_21,
                |r| {
                    let z = 3.0 + 22.0 * r.next_f64();
                    if r.next_f64() < 0.85 {
                        Vector3::new((r.next_f64() - 0.5) * 14.0, 1.65, z)
                    } else {
                        Vector3::new(
                            -6.0 + 12.0 * (r.below(4) as f64 / 3.0),
                            1.65 - 4.0 * r.next_f64(),
                            z,
                        )
                    }
                },
                1000,
                0.5,
                0.3,
            );
            let on_plane = scene
                .p1
                .iter()
                .filter(|p| (p.y - 1.65).abs() < 1e-9)
                .count();
            assert!(on_plane as f64 > 0.8 * scene.p1.len() as f64);
            check_scene(
                &format!("road plane, yaw {yaw} deg"),
                &k,
                &t_21,
                &scene,
                seed,
                3.0,
            );
        }
    }
}
