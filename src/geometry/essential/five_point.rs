//! Nister's five-point solver (PAMI 2004) in its Groebner-basis form (Stewenius et al. 2006): from
//! five or more normalised correspondences, the essential matrices consistent with them.
//!
//! The correspondences give a 4-dimensional null space `E = x X + y Y + z Z + W`; the cubic
//! constraints `det E = 0` and `2 E E^T E - tr(E E^T) E = 0` give 10 equations in the 20
//! monomials of degree <= 3; Gauss-Jordan elimination of the first 10 monomials and Nister's row
//! combinations give a 3x3 polynomial matrix `B(z) [x y 1]^T = 0` whose determinant is of degree 10.
//! Its real roots, polished by Gauss-Newton on the original equations, are the solutions. Kept
//! apart from the RANSAC, decomposition and refinement around it because it is self-contained
//! polynomial algebra with no notion of pixels, inliers or poses.

use nalgebra::{DMatrix, Matrix3, SMatrix, SVD, Vector2, Vector3};

use super::super::poly;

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
pub(super) fn five_point_into(
    x1: &[Vector2<f64>],
    x2: &[Vector2<f64>],
    out: &mut Vec<Matrix3<f64>>,
) {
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
