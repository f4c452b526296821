//! The isotropic regulariser of the local-window bundle adjustment (paper eq. 11-12).
//!
//! `L_iso = 1 / (3 N) sum_i sum_j |s_ij - mean_k(s_ik)|` with `s_ij = exp(log_scale_ij)` the
//! standard deviations of Gaussian `i` (scene units). It pulls every Gaussian towards a sphere,
//! which keeps the needle-like splats a monocular map otherwise grows from a few views.
//!
//! **Mean, not sum.** The paper writes a sum over Gaussians; the reference code (and MonoGS)
//! takes the mean over Gaussians *and axes* (`torch.abs(s - s.mean(1)).mean()` in its mapping
//! loss) and weights it by 10. We use the code's
//! mean: with a sum the term would grow with the map and swamp the photometric loss, whose
//! per-view L1 is itself a mean over pixels. The weight (10 reference units) comes from
//! [`SceneScale::isotropic_weight`](crate::gaussians::SceneScale::isotropic_weight).
//!
//! # Gradient
//! With `m_i = (s_i0 + s_i1 + s_i2) / 3` and `g_ij = sign(s_ij - m_i)`:
//! `dL/ds_ij = (g_ij - mean_k g_ik) / (3 N)` and, through `s = exp(l)`,
//! `dL/dl_ij = s_ij dL/ds_ij`. `sign(0) = 0` (the subgradient torch uses), so an exactly
//! isotropic Gaussian gets no gradient.

use crate::error::{Error, Result};

/// Value of `weight x L_iso` over `log_scales`, with its gradient with respect to each log-scale
/// *added* to `grad` (same length as `log_scales`, Gaussian-major `[f32; 3]` rows). An empty map
/// costs 0. Computed in f64.
///
/// # Errors
/// [`Error::SizeMismatch`] if `grad` has another length; nothing is written then.
pub fn add_isotropic_loss(
    log_scales: &[[f32; 3]],
    weight: f32,
    grad: &mut [[f32; 3]],
) -> Result<f64> {
    if grad.len() != log_scales.len() {
        return Err(Error::size_mismatch(
            "isotropic loss gradient",
            log_scales.len(),
            grad.len(),
        ));
    }
    let n = log_scales.len();
    if n == 0 {
        return Ok(0.0);
    }
    let mut sum = 0.0f64;
    let w = f64::from(weight);
    let per_element = w / (3.0 * n as f64);
    for (ls, g) in log_scales.iter().zip(grad.iter_mut()) {
        let l = ls.map(f64::from);
        let (value, d) = isotropic_term(&l);
        sum += value;
        for j in 0..3 {
            g[j] += (per_element * d[j]) as f32;
        }
    }
    Ok(w * sum / (3.0 * n as f64))
}

/// One Gaussian's `sum_j |s_j - mean(s)|` and its gradient with respect to the log-scales.
fn isotropic_term(log_scale: &[f64; 3]) -> (f64, [f64; 3]) {
    let s = log_scale.map(f64::exp);
    let m = (s[0] + s[1] + s[2]) / 3.0;
    let sign = s.map(|v| {
        let d = v - m;
        if d > 0.0 {
            1.0
        } else if d < 0.0 {
            -1.0
        } else {
            0.0
        }
    });
    let mean_sign = (sign[0] + sign[1] + sign[2]) / 3.0;
    let value = s.iter().map(|v| (v - m).abs()).sum();
    let grad = [0, 1, 2].map(|j| s[j] * (sign[j] - mean_sign));
    (value, grad)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Pcg32;

    /// The loss in f64 for a finite-difference reference.
    fn loss_f64(l: &[[f64; 3]], w: f64) -> f64 {
        let n = l.len() as f64;
        w * l.iter().map(|r| isotropic_term(r).0).sum::<f64>() / (3.0 * n)
    }

    #[test]
    fn gradient_matches_central_differences() {
        let mut rng = Pcg32::new(11);
        let n = 40;
        let log_scales: Vec<[f32; 3]> = (0..n)
            .map(|_| std::array::from_fn(|_| (-4.0 + 3.0 * rng.next_f64()) as f32))
            .collect();
        let weight = 10.0f32;
        let mut grad = vec![[0.0f32; 3]; n];
        let value = add_isotropic_loss(&log_scales, weight, &mut grad).unwrap();
        let l64: Vec<[f64; 3]> = log_scales.iter().map(|r| r.map(f64::from)).collect();
        assert!((value - loss_f64(&l64, 10.0)).abs() < 1e-12 * value.max(1.0));
        let h = 1e-6;
        let mut worst = 0.0f64;
        for i in 0..n {
            for j in 0..3 {
                let mut p = l64.clone();
                p[i][j] += h;
                let mut m = l64.clone();
                m[i][j] -= h;
                let fd = (loss_f64(&p, 10.0) - loss_f64(&m, 10.0)) / (2.0 * h);
                let err = (f64::from(grad[i][j]) - fd).abs();
                worst = worst.max(err / fd.abs().max(1e-6));
                assert!(
                    err <= 1e-4 * fd.abs() + 1e-9,
                    "[{i}][{j}] {} vs {fd}",
                    grad[i][j]
                );
            }
        }
        eprintln!("isotropic gradient: worst relative error {worst:.2e} over {n} Gaussians");
    }

    #[test]
    fn isotropic_gaussians_cost_nothing_and_gradient_accumulates() {
        let log_scales = vec![[-2.0f32; 3], [-1.0, -1.0, -1.0]];
        let mut grad = vec![[0.5f32; 3]; 2];
        let value = add_isotropic_loss(&log_scales, 10.0, &mut grad).unwrap();
        assert_eq!(value, 0.0);
        assert_eq!(grad, vec![[0.5f32; 3]; 2]);
        // A needle: one long axis. s = (e, 1, 1), m = (e + 2) / 3; the long axis is pushed down.
        let mut g = vec![[0.0f32; 3]];
        let v = add_isotropic_loss(&[[1.0, 0.0, 0.0]], 1.0, &mut g).unwrap();
        let e = std::f64::consts::E;
        let m = (e + 2.0) / 3.0;
        let expected = ((e - m) + 2.0 * (m - 1.0)) / 3.0;
        assert!((v - expected).abs() < 1e-6);
        assert!(g[0][0] > 0.0 && g[0][1] < 0.0 && g[0][2] < 0.0);
        assert_eq!(add_isotropic_loss(&[], 10.0, &mut []).unwrap(), 0.0);
        assert!(add_isotropic_loss(&log_scales, 1.0, &mut [[0.0; 3]]).is_err());
    }
}
