use super::*;
use crate::geometry::test_support::expm;
use crate::rng::SplitMix64;
use std::f64::consts::PI;

const ANGLES: [f64; 9] = [0.0, 1e-9, 1e-6, 1e-3, 0.4, 1.0, 3.0, PI - 1e-6, PI];
const SIGMAS: [f64; 9] = [0.0, 1e-12, 1e-8, -1e-5, 1e-3, 0.3, -0.45, 1.3, -2.5];

fn tangent(rho: Vector3<f64>, theta: Vector3<f64>, sigma: f64) -> Vector7 {
    let mut v = Vector7::zeros();
    v.fixed_rows_mut::<3>(0).copy_from(&rho);
    v.fixed_rows_mut::<3>(3).copy_from(&theta);
    v[6] = sigma;
    v
}

/// The Lie-algebra matrix `[[K + sigma I, rho], [0, 0]]`.
fn algebra(tau: &Vector7) -> Matrix4<f64> {
    let mut m = Matrix4::zeros();
    let theta = Vector3::new(tau[3], tau[4], tau[5]);
    m.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(hat(&theta) + Matrix3::identity() * tau[6]));
    m.fixed_view_mut::<3, 1>(0, 3)
        .copy_from(&Vector3::new(tau[0], tau[1], tau[2]));
    m
}

fn max_abs4(m: &Matrix4<f64>) -> f64 {
    m.abs().max()
}

#[test]
fn exp_matches_matrix_exponential() {
    let mut rng = SplitMix64::new(21);
    let mut worst = 0.0f64;
    for &t in &ANGLES {
        for &sigma in &SIGMAS {
            let tau = tangent(rng.cube3() * 2.0, rng.unit3() * t, sigma);
            let reference = expm(&algebra(&tau));
            let err = max_abs4(&(Sim3::exp(&tau).matrix() - reference)) / reference.abs().max();
            worst = worst.max(err);
            assert!(err < 6e-15, "theta {t} sigma {sigma}: relative {err:e}");
        }
    }
    eprintln!("sim3 exp vs expm worst relative error {worst:.2e}");
}

#[test]
fn series_and_closed_form_agree_at_the_switch() {
    // On the circle r = SERIES_RADIUS (t >= 0), both evaluations must agree to rounding.
    let mut worst = 0.0f64;
    for i in 0..=16 {
        let phi = PI * f64::from(i) / 16.0 - PI / 2.0;
        let (t, sigma) = (
            SERIES_RADIUS * phi.cos().max(0.0),
            SERIES_RADIUS * phi.sin(),
        );
        let (a0, b0, c0) = v_series(t, sigma);
        let (a1, b1, c1) = v_closed(t, sigma);
        for (x, y) in [(a0, a1), (b0, b1), (c0, c1)] {
            let rel = (x - y).abs() / x.abs();
            worst = worst.max(rel);
            assert!(rel < 2e-14, "t {t} sigma {sigma}: {x} vs {y}");
        }
    }
    eprintln!("sim3 V coefficients: series vs closed form at r = 0.5, worst relative {worst:.2e}");
    // sigma = 0 reduces to SO(3)'s left Jacobian coefficients, t = 0 to the scalar integrals.
    for &t in &[0.0, 0.3, 1.0, 3.0] {
        let (a, b, c) = v_coefficients(t, 0.0);
        assert_eq!(a, 1.0);
        assert!((b - one_minus_cos_over_t2(t)).abs() < 1e-15);
        assert!((c - crate::geometry::so3::t_minus_sin_over_t3(t)).abs() < 1e-15);
    }
    // (Only |sigma| >= 1: the textbook t = 0 forms are this test's reference and cancel
    // for small sigma.)
    for &sigma in &[-2.0f64, -1.0, 1.5, 3.0] {
        let s = sigma.exp();
        let (a, b, c) = v_coefficients(0.0, sigma);
        assert!((a - (s - 1.0) / sigma).abs() < 1e-14);
        assert!((b - ((sigma - 1.0) * s + 1.0) / (sigma * sigma)).abs() < 1e-14);
        let c_ref = (s * (sigma * sigma - 2.0 * sigma + 2.0) - 2.0) / (2.0 * sigma.powi(3));
        assert!((c - c_ref).abs() < 1e-14, "sigma {sigma}: {c} vs {c_ref}");
    }
}

#[test]
fn log_exp_round_trips() {
    let mut rng = SplitMix64::new(22);
    let mut worst = 0.0f64;
    for &t in &ANGLES {
        for &sigma in &SIGMAS {
            let tau = tangent(rng.cube3() * 3.0, rng.unit3() * t, sigma);
            let g = Sim3::exp(&tau);
            let back = g.log();
            if t < PI {
                let err = (back - tau).norm();
                worst = worst.max(err);
                assert!(err < 1e-13, "theta {t} sigma {sigma}: {err:e}");
            }
            let again = Sim3::exp(&back);
            let err = max_abs4(&(again.matrix() - g.matrix())) / g.matrix().abs().max();
            assert!(err < 1e-14, "theta {t} sigma {sigma}: exp(log(T)) {err:e}");
            assert!((again.scale - g.scale).abs() <= 1e-15 * g.scale);
        }
    }
    eprintln!("sim3 log(exp(tau)) worst error {worst:.2e}");
}

#[test]
fn composition_and_inverse_identities() {
    let mut rng = SplitMix64::new(23);
    let a = Sim3::exp(&tangent(rng.cube3() * 4.0, rng.unit3() * 2.0, 1.3));
    let b = Sim3::exp(&tangent(rng.cube3() * 4.0, rng.unit3() * 3.0, -0.7));
    let p = rng.cube3() * 10.0;
    let ab = a * b;
    assert!((ab.transform_point(&p) - a.transform_point(&b.transform_point(&p))).norm() < 1e-12);
    assert!(max_abs4(&(ab.matrix() - a.matrix() * b.matrix())) < 1e-13);
    for id in [a * a.inverse(), a.inverse() * a] {
        assert!(max_abs4(&(id.matrix() - Matrix4::identity())) < 1e-14);
    }
    assert!((a.inverse().transform_point(&a.transform_point(&p)) - p).norm() < 1e-13);
    let inv = (a * b).inverse() * (b.inverse() * a.inverse()).inverse();
    assert!(max_abs4(&(inv.matrix() - Matrix4::identity())) < 1e-13);
    // Scale multiplies distances.
    let q = rng.cube3();
    let d = (a.transform_point(&p) - a.transform_point(&q)).norm();
    assert!((d - a.scale * (p - q).norm()).abs() < 1e-12);
}

#[test]
fn from_se3_is_the_same_rigid_transform() {
    let mut rng = SplitMix64::new(24);
    let tau = nalgebra::Vector6::new(1.0, -2.0, 0.5, 0.3, -1.1, 0.6);
    let se3 = Se3::exp(&tau);
    let sim: Sim3 = se3.into();
    let p = rng.cube3();
    assert!((sim.transform_point(&p) - se3.transform_point(&p)).norm() < 1e-15);
    assert!(max_abs4(&(sim.matrix() - se3.matrix())) < 1e-15);
    // With sigma = 0, Sim(3) exp/log reduce to SE(3)'s.
    let log = sim.log();
    for i in 0..6 {
        assert!((log[i] - tau[i]).abs() < 1e-14);
    }
    assert_eq!(log[6], 0.0);
}

#[test]
fn adjoint_moves_a_tangent_through_the_group() {
    let mut rng = SplitMix64::new(25);
    for &(t, sigma) in &[(0.0, 0.0), (0.8, 0.9), (3.0, -1.5)] {
        let g = Sim3::exp(&tangent(rng.cube3() * 3.0, rng.unit3() * t, sigma));
        let tau = tangent(rng.cube3(), rng.unit3() * 1.2, 0.4);
        let lhs = g * Sim3::exp(&tau) * g.inverse();
        let rhs = Sim3::exp(&(g.adjoint() * tau));
        let err = max_abs4(&(lhs.matrix() - rhs.matrix()));
        assert!(err < 1e-12, "angle {t} sigma {sigma}: {err:e}");
    }
}

/// The 7x7 adjoint of the algebra: `[[K + sigma I, hat(rho), -rho], [0, K, 0], [0, 0, 0]]`.
fn algebra_adjoint(tau: &Vector7) -> Matrix7 {
    let (rho, theta, sigma) = split(tau);
    let mut ad = Matrix7::zeros();
    ad.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(hat(&theta) + Matrix3::identity() * sigma));
    ad.fixed_view_mut::<3, 3>(0, 3).copy_from(&hat(&rho));
    ad.fixed_view_mut::<3, 1>(0, 6).copy_from(&(-rho));
    ad.fixed_view_mut::<3, 3>(3, 3).copy_from(&hat(&theta));
    ad
}

/// `J_l = phi(ad) = sum ad^n / (n+1)!`, read from `expm([[ad, I], [0, 0]]) = [[e^ad, phi(ad)],
/// [0, I]]`: an independent reference through the generic matrix exponential.
fn left_jacobian_by_expm(tau: &Vector7) -> Matrix7 {
    let mut big = nalgebra::SMatrix::<f64, 14, 14>::zeros();
    big.fixed_view_mut::<7, 7>(0, 0)
        .copy_from(&algebra_adjoint(tau));
    big.fixed_view_mut::<7, 7>(0, 7)
        .copy_from(&Matrix7::identity());
    expm(&big).fixed_view::<7, 7>(0, 7).into_owned()
}

/// Tangents for the Jacobian tests: near-zero and moderate theta and sigma, and near pi.
fn jacobian_cases() -> Vec<Vector7> {
    let mut rng = SplitMix64::new(26);
    let mut cases = Vec::new();
    for &t in &[0.0, 1e-8, 1e-4, 0.3, 1.5, 3.0, PI - 1e-6, PI] {
        for &sigma in &[0.0, 1e-9, -1e-4, 0.6, -1.7, 2.5] {
            cases.push(tangent(rng.cube3() * 2.0, rng.unit3() * t, sigma));
        }
    }
    cases
}

#[test]
fn left_jacobian_by_finite_differences() {
    // Exp(tau + h e_i) Exp(tau)^-1 = Exp(h J_l e_i + O(h^2)); central differences of the log.
    let h = 1e-6;
    let mut worst = 0.0f64;
    for tau in jacobian_cases() {
        let inv = Sim3::exp(&tau).inverse();
        let mut fd = Matrix7::zeros();
        for i in 0..7 {
            let mut d = Vector7::zeros();
            d[i] = h;
            let plus = (Sim3::exp(&(tau + d)) * inv).log();
            let minus = (Sim3::exp(&(tau - d)) * inv).log();
            fd.set_column(i, &((plus - minus) / (2.0 * h)));
        }
        let j = Sim3::left_jacobian(&tau);
        let err = (fd - j).abs().max() / j.abs().max();
        worst = worst.max(err);
        assert!(err < 2e-8, "tau {tau:?}: relative |J_l - FD| = {err:e}");
    }
    eprintln!("sim3 left jacobian vs finite differences: worst relative {worst:.2e}");
}

#[test]
fn left_jacobian_matches_the_series_of_the_adjoint() {
    let mut worst = 0.0f64;
    for tau in jacobian_cases() {
        let j = Sim3::left_jacobian(&tau);
        let reference = left_jacobian_by_expm(&tau);
        let err = (j - reference).abs().max() / reference.abs().max();
        worst = worst.max(err);
        assert!(err < 1e-13, "tau {tau:?}: relative {err:e}");
    }
    // Far outside the usual range (large rotation, scale e^+-6) the quadrature adds panels.
    let mut rng = SplitMix64::new(27);
    for &(t, sigma) in &[(6.0, 0.0), (2.0, 6.0), (3.0, -6.0)] {
        let tau = tangent(rng.cube3() * 3.0, rng.unit3() * t, sigma);
        let reference = left_jacobian_by_expm(&tau);
        let err = (Sim3::left_jacobian(&tau) - reference).abs().max() / reference.abs().max();
        worst = worst.max(err);
        assert!(err < 1e-12, "theta {t} sigma {sigma}: relative {err:e}");
    }
    eprintln!("sim3 left jacobian vs expm of the adjoint: worst relative {worst:.2e}");
}

#[test]
fn left_jacobian_inverse_is_the_inverse() {
    let mut worst = 0.0f64;
    for tau in jacobian_cases() {
        let prod = Sim3::left_jacobian_inverse(&tau).unwrap() * Sim3::left_jacobian(&tau);
        let err = (prod - Matrix7::identity()).abs().max();
        worst = worst.max(err);
        assert!(err < 1e-12, "tau {tau:?}: {err:e}");
    }
    eprintln!("sim3 J_l^-1 J_l - I worst {worst:.2e}");
    // sigma = 0, |theta| = 2 pi: V (and J_l(theta)) singular -> an error, not NaN; a little
    // scale makes it regular again.
    let axis = Vector3::new(0.0, 0.6, 0.8);
    let tau = tangent(Vector3::new(1.0, 0.0, 0.0), axis * (2.0 * PI), 0.0);
    assert!(Sim3::left_jacobian_inverse(&tau).is_err());
    let tau = tangent(Vector3::new(1.0, 0.0, 0.0), axis * (2.0 * PI), 0.05);
    assert!(Sim3::left_jacobian_inverse(&tau).is_ok());
    // The singular-value formula against an SVD (a lower bound for |z| < 1).
    let mut rng = SplitMix64::new(29);
    for &(t, sigma) in &[(0.0, 0.0), (0.5, -0.3), (2.0, 1.0), (3.0, -2.0), (6.0, 0.1)] {
        let v = v_matrix(&(rng.unit3() * t), sigma);
        let svd_min = v.singular_values().min();
        let ours = v_smallest_singular_value(t, sigma);
        if sigma * sigma + t * t >= 1.0 {
            assert!(
                (svd_min - ours).abs() < 1e-14,
                "t {t} sigma {sigma}: {svd_min} vs {ours}"
            );
        } else {
            assert!(svd_min >= ours, "t {t} sigma {sigma}: {svd_min} vs {ours}");
        }
    }
    let nan = tangent(Vector3::zeros(), Vector3::new(f64::NAN, 0.0, 0.0), 0.0);
    assert!(Sim3::left_jacobian_inverse(&nan).is_err());
}

#[test]
fn left_jacobian_reduces_to_se3_and_so3_at_zero_sigma() {
    let mut rng = SplitMix64::new(28);
    for &t in &[0.0, 1e-6, 0.4, 1.0, 2.5, PI] {
        let rho = rng.cube3() * 2.0;
        let theta = rng.unit3() * t;
        let tau = tangent(rho, theta, 0.0);
        let j = Sim3::left_jacobian(&tau);
        let tau6 = nalgebra::Vector6::new(rho.x, rho.y, rho.z, theta.x, theta.y, theta.z);
        let se3 = Se3::left_jacobian(&tau6);
        let err = (j.fixed_view::<6, 6>(0, 0) - se3).abs().max();
        assert!(
            err < 1e-14,
            "theta {t}: |Sim3 [rho; theta] block - Se3| = {err:e}"
        );
        let so3 = left_jacobian(&theta);
        assert!((j.fixed_view::<3, 3>(0, 0) - so3).abs().max() < 1e-15);
        assert!((j.fixed_view::<3, 3>(3, 3) - so3).abs().max() < 1e-15);
        // The sigma column couples: -W(theta, 0) rho with
        // W(theta, 0) = I/2 + (t - sin t)/t^3 K + (t^2/2 + cos t - 1)/t^4 K^2 (not zero).
        if t > 0.3 {
            let k = hat(&theta);
            let w = Matrix3::identity() * 0.5
                + k * ((t - t.sin()) / t.powi(3))
                + k * k * ((0.5 * t * t + t.cos() - 1.0) / t.powi(4));
            let col: Vector3<f64> = j.fixed_view::<3, 1>(0, 6).into_owned();
            assert!(
                (col + w * rho).norm() < 1e-14 * rho.norm().max(1.0),
                "theta {t}"
            );
            assert!(col.norm() > 0.1 * rho.norm());
        }
        assert_eq!(
            j.fixed_view::<4, 1>(3, 6),
            nalgebra::Vector4::new(0.0, 0.0, 0.0, 1.0)
        );
    }
}

#[test]
fn gauss_legendre_rule_is_exact_to_rounding() {
    let rule = gauss_legendre_unit();
    let total: f64 = rule.iter().map(|&(_, w)| w).sum();
    assert!((total - 1.0).abs() < 1e-15);
    for degree in [1, 7, 20, 31] {
        let integral: f64 = rule.iter().map(|&(x, w)| w * x.powi(degree)).sum();
        let exact = 1.0 / f64::from(degree + 1);
        assert!(
            (integral - exact).abs() < 1e-15,
            "degree {degree}: {integral}"
        );
    }
    // The panel bound: an integrand e^(r u) with r = PANEL_EXPONENT and one with frequency r.
    let exp_rule: f64 = rule
        .iter()
        .map(|&(x, w)| w * (PANEL_EXPONENT * x).exp())
        .sum();
    let exact = PANEL_EXPONENT.exp_m1() / PANEL_EXPONENT;
    assert!(
        (exp_rule - exact).abs() < 1e-15 * exact,
        "{exp_rule} vs {exact}"
    );
    let cos_rule: f64 = rule
        .iter()
        .map(|&(x, w)| w * (PANEL_EXPONENT * x).cos())
        .sum();
    let exact = PANEL_EXPONENT.sin() / PANEL_EXPONENT;
    assert!((cos_rule - exact).abs() < 1e-16, "{cos_rule} vs {exact}");
    // Nodes strictly inside (0, 1), increasing.
    assert!(rule[0].0 > 0.0 && rule[GAUSS_NODES - 1].0 < 1.0);
    assert!(rule.windows(2).all(|p| p[0].0 < p[1].0));
}

#[test]
fn new_rejects_invalid_scale() {
    let r = So3::identity();
    let t = Vector3::zeros();
    assert!(Sim3::new(r, t, 2.0).is_ok());
    for s in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        assert!(Sim3::new(r, t, s).is_err(), "scale {s}");
    }
    assert!(Sim3::new(r, Vector3::new(f64::NAN, 0.0, 0.0), 1.0).is_err());
}
