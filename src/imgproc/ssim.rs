//! SSIM as the 3D Gaussian Splatting papers compute it, and its exact gradient (for D-SSIM).
//!
//! Per channel, with `G` the 11x11 Gaussian window (sigma 1.5, normalised) applied as a "same"
//! convolution with zero padding (PyTorch's `F.conv2d(x, G, padding=5)`):
//! `mu_x = G*x`, `sigma_x^2 = G*(x^2) - mu_x^2`, `sigma_xy = G*(xy) - mu_x mu_y`, and
//! `SSIM(p) = (2 mu_x mu_y + C1)(2 sigma_xy + C2) / ((mu_x^2 + mu_y^2 + C1)(sigma_x^2 + sigma_y^2 + C2))`
//! with `C1 = 0.01^2`, `C2 = 0.03^2` (images in [0, 1]); the score is the mean of `SSIM(p)` over
//! all pixels and channels. Zero padding means border pixels see darker, higher-variance windows,
//! exactly as in the papers' evaluation code.
//!
//! The gradient with respect to the first image follows from the chain rule through the three
//! filtered moments (`mu_x`, `G*(x^2)`, `G*(xy)`); the adjoint of a zero-padded correlation with
//! a symmetric kernel is the same correlation, so the backward costs three more filterings.
//!
//! Arithmetic is f64 throughout (inputs and the gradient are f32): `G*(x^2) - mu_x^2` cancels
//! catastrophically in f32 next to `C2 = 9e-4`. The Gaussian is separable, so each filtering is
//! a horizontal and a vertical 11-tap pass. [`Ssim`] keeps its buffers between calls, so repeated
//! calls at one image size do not allocate.

use crate::error::{Error, Result};

use super::image::ImageF32;

/// Side of the Gaussian window, in pixels.
pub const SSIM_WINDOW: usize = 11;
/// Standard deviation of the Gaussian window, in pixels.
pub const SSIM_SIGMA: f64 = 1.5;
/// `C1 = (0.01 L)^2` for the dynamic range `L = 1`.
pub const SSIM_C1: f64 = 0.01 * 0.01;
/// `C2 = (0.03 L)^2` for the dynamic range `L = 1`.
pub const SSIM_C2: f64 = 0.03 * 0.03;

const RADIUS: usize = SSIM_WINDOW / 2;

/// The normalised 1D Gaussian taps (the 2D window is their outer product).
pub fn gaussian_taps() -> [f64; SSIM_WINDOW] {
    let mut g = [0.0; SSIM_WINDOW];
    for (k, v) in g.iter_mut().enumerate() {
        let d = k as f64 - RADIUS as f64;
        *v = (-d * d / (2.0 * SSIM_SIGMA * SSIM_SIGMA)).exp();
    }
    let sum: f64 = g.iter().sum();
    g.iter_mut().for_each(|v| *v /= sum);
    g
}

/// SSIM of two images of equal size (see the module docs). A convenience over [`Ssim`].
#[allow(dead_code, reason = "only the unit tests use it")]
pub fn ssim(a: &ImageF32, b: &ImageF32) -> Result<f64> {
    Ssim::new().ssim(a, b)
}

/// An SSIM evaluator that keeps its working buffers between calls.
#[derive(Debug, Clone)]
pub struct Ssim {
    taps: [f64; SSIM_WINDOW],
    ws: Workspace,
}

#[derive(Debug, Clone, Default)]
struct Workspace {
    x: Vec<f64>,
    y: Vec<f64>,
    tmp: Vec<f64>,
    prod: Vec<f64>,
    mu_x: Vec<f64>,
    mu_y: Vec<f64>,
    e_xx: Vec<f64>,
    e_yy: Vec<f64>,
    e_xy: Vec<f64>,
    grad: Vec<f64>,
}

impl Default for Ssim {
    fn default() -> Self {
        Self::new()
    }
}

impl Ssim {
    /// A new evaluator (buffers grow on first use).
    pub fn new() -> Self {
        Self {
            taps: gaussian_taps(),
            ws: Workspace::default(),
        }
    }

    /// SSIM of `a` and `b` (equal size).
    pub fn ssim(&mut self, a: &ImageF32, b: &ImageF32) -> Result<f64> {
        check_same_size(a, b, "SSIM images")?;
        Ok(self.run(a, b, None))
    }

    /// SSIM of `a` and `b`, and its gradient `dSSIM/da` written to `grad_a` (same size as `a`).
    /// The D-SSIM loss `(1 - SSIM) / 2` has gradient `-grad_a / 2`.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn ssim_with_grad(
        &mut self,
        a: &ImageF32,
        b: &ImageF32,
        grad_a: &mut ImageF32,
    ) -> Result<f64> {
        check_same_size(a, b, "SSIM images")?;
        check_same_size(a, grad_a, "SSIM gradient image")?;
        Ok(self.run(a, b, Some(grad_a)))
    }

    fn run(&mut self, a: &ImageF32, b: &ImageF32, mut grad: Option<&mut ImageF32>) -> f64 {
        let (w, h, c) = (a.width(), a.height(), a.channels());
        let inv_count = 1.0 / (w * h * c) as f64;
        let mut total = 0.0;
        for ch in 0..c {
            let ws = &mut self.ws;
            load(&mut ws.x, a.plane(ch));
            load(&mut ws.y, b.plane(ch));
            let want_grad = grad.is_some();
            total += channel(&self.taps, ws, w, h, inv_count, want_grad);
            if let Some(g) = grad.as_deref_mut() {
                for (o, v) in g.plane_mut(ch).iter_mut().zip(&self.ws.grad) {
                    *o = *v as f32;
                }
            }
        }
        total * inv_count
    }
}

fn check_same_size(a: &ImageF32, b: &ImageF32, what: &str) -> Result<()> {
    let dims = |i: &ImageF32| format!("{}x{}x{}", i.width(), i.height(), i.channels());
    if (a.width(), a.height(), a.channels()) != (b.width(), b.height(), b.channels()) {
        return Err(Error::size_mismatch(what, dims(a), dims(b)));
    }
    Ok(())
}

fn load(dst: &mut Vec<f64>, src: &[f32]) {
    dst.clear();
    dst.extend(src.iter().map(|&v| f64::from(v)));
}

/// One channel: returns the *sum* of the SSIM map over its pixels, and, when `want_grad`,
/// leaves `d(mean SSIM)/dx` (with the mean over all `1 / inv_count` samples) in `ws.grad`.
/// `ws.x` and `ws.y` hold the channel's planes.
fn channel(
    taps: &[f64; SSIM_WINDOW],
    ws: &mut Workspace,
    w: usize,
    h: usize,
    inv_count: f64,
    want_grad: bool,
) -> f64 {
    let n = w * h;
    for buf in [
        &mut ws.mu_x,
        &mut ws.mu_y,
        &mut ws.e_xx,
        &mut ws.e_yy,
        &mut ws.e_xy,
        &mut ws.prod,
        &mut ws.tmp,
        &mut ws.grad,
    ] {
        buf.resize(n, 0.0);
    }
    filter(taps, &ws.x, &mut ws.mu_x, &mut ws.tmp, w, h);
    filter(taps, &ws.y, &mut ws.mu_y, &mut ws.tmp, w, h);
    for (p, x) in ws.prod.iter_mut().zip(&ws.x) {
        *p = x * x;
    }
    filter(taps, &ws.prod, &mut ws.e_xx, &mut ws.tmp, w, h);
    for (p, y) in ws.prod.iter_mut().zip(&ws.y) {
        *p = y * y;
    }
    filter(taps, &ws.prod, &mut ws.e_yy, &mut ws.tmp, w, h);
    for ((p, x), y) in ws.prod.iter_mut().zip(&ws.x).zip(&ws.y) {
        *p = x * y;
    }
    filter(taps, &ws.prod, &mut ws.e_xy, &mut ws.tmp, w, h);

    let mut sum = 0.0;
    for i in 0..n {
        let (mx, my) = (ws.mu_x[i], ws.mu_y[i]);
        let sxx = ws.e_xx[i] - mx * mx;
        let syy = ws.e_yy[i] - my * my;
        let sxy = ws.e_xy[i] - mx * my;
        let a1 = 2.0 * mx * my + SSIM_C1;
        let a2 = 2.0 * sxy + SSIM_C2;
        let b1 = mx * mx + my * my + SSIM_C1;
        let b2 = sxx + syy + SSIM_C2;
        let s = a1 * a2 / (b1 * b2);
        sum += s;
        if want_grad {
            // Partial derivatives of SSIM(p) with respect to the three raw filtered moments of
            // x (mu_x, G*(x^2), G*(xy)); mu_y, G*(y^2) are constants. Stored in place of the
            // moments, which are no longer needed at pixel i.
            let d_mu = 2.0 * my * (a2 - a1) / (b1 * b2) - 2.0 * mx * s * (1.0 / b1 - 1.0 / b2);
            let d_exx = -s / b2;
            let d_exy = 2.0 * a1 / (b1 * b2);
            ws.mu_x[i] = d_mu * inv_count;
            ws.e_xx[i] = d_exx * inv_count;
            ws.e_xy[i] = d_exy * inv_count;
        }
    }
    if want_grad {
        // Adjoint filtering (the same filter: symmetric kernel, zero padding), then
        // dL/dx = G^T dmu + 2 x G^T dexx + y G^T dexy.
        filter(taps, &ws.mu_x, &mut ws.grad, &mut ws.tmp, w, h);
        filter(taps, &ws.e_xx, &mut ws.mu_y, &mut ws.tmp, w, h);
        filter(taps, &ws.e_xy, &mut ws.e_yy, &mut ws.tmp, w, h);
        for i in 0..n {
            ws.grad[i] += 2.0 * ws.x[i] * ws.mu_y[i] + ws.y[i] * ws.e_yy[i];
        }
    }
    sum
}

/// `out = G * input` ("same" size, zero padding), separably: rows into `tmp`, then columns.
fn filter(
    taps: &[f64; SSIM_WINDOW],
    input: &[f64],
    out: &mut [f64],
    tmp: &mut [f64],
    w: usize,
    h: usize,
) {
    for (src, dst) in input.chunks_exact(w).zip(tmp.chunks_exact_mut(w)) {
        filter_row(taps, src, dst);
    }
    // Vertical pass, row by row of the output so that memory is walked contiguously.
    for y in 0..h {
        let dst = &mut out[y * w..(y + 1) * w];
        dst.fill(0.0);
        let k_lo = RADIUS.saturating_sub(y);
        let k_hi = (RADIUS + h - y).min(SSIM_WINDOW); // exclusive: rows y + k - RADIUS < h
        for (k, &g) in taps.iter().enumerate().take(k_hi).skip(k_lo) {
            let sy = y + k - RADIUS;
            let src = &tmp[sy * w..(sy + 1) * w];
            for (d, s) in dst.iter_mut().zip(src) {
                *d += g * s;
            }
        }
    }
}

/// One row of the horizontal pass with zero padding, tap by tap over the valid range (so the
/// inner loop is a contiguous multiply-add that vectorises; each output still sums its taps in
/// ascending order).
fn filter_row(taps: &[f64; SSIM_WINDOW], src: &[f64], dst: &mut [f64]) {
    let w = src.len();
    dst.fill(0.0);
    for (k, &g) in taps.iter().enumerate() {
        // Output x reads src[x + k - RADIUS], valid for x in [RADIUS - k, w + RADIUS - k).
        let x_lo = RADIUS.saturating_sub(k);
        let x_hi = (w + RADIUS).saturating_sub(k).min(w);
        if x_lo >= x_hi {
            continue;
        }
        let s_lo = x_lo + k - RADIUS;
        let s_hi = x_hi + k - RADIUS;
        for (d, v) in dst[x_lo..x_hi].iter_mut().zip(&src[s_lo..s_hi]) {
            *d += g * v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Lcg64;

    fn random_image(w: usize, h: usize, c: usize, seed: u64) -> ImageF32 {
        let mut rng = Lcg64::from_state(seed);
        let data = (0..w * h * c).map(|_| rng.uniform_f32()).collect();
        ImageF32::from_planar(w, h, c, data).unwrap()
    }

    /// Independent reference: direct 2D window sums (no separability), zero padding, f64.
    fn naive_ssim(a: &[f64], b: &[f64], w: usize, h: usize, c: usize) -> f64 {
        let g = gaussian_taps();
        let r = RADIUS as isize;
        let at = |img: &[f64], ch: usize, x: isize, y: isize| {
            if x < 0 || y < 0 || x >= w as isize || y >= h as isize {
                0.0
            } else {
                img[ch * w * h + y as usize * w + x as usize]
            }
        };
        let mut total = 0.0;
        for ch in 0..c {
            for y in 0..h as isize {
                for x in 0..w as isize {
                    let (mut mx, mut my, mut xx, mut yy, mut xy) = (0.0, 0.0, 0.0, 0.0, 0.0);
                    for dy in -r..=r {
                        for dx in -r..=r {
                            let wt = g[(dy + r) as usize] * g[(dx + r) as usize];
                            let va = at(a, ch, x + dx, y + dy);
                            let vb = at(b, ch, x + dx, y + dy);
                            mx += wt * va;
                            my += wt * vb;
                            xx += wt * va * va;
                            yy += wt * vb * vb;
                            xy += wt * va * vb;
                        }
                    }
                    let (sxx, syy, sxy) = (xx - mx * mx, yy - my * my, xy - mx * my);
                    total += (2.0 * mx * my + SSIM_C1) * (2.0 * sxy + SSIM_C2)
                        / ((mx * mx + my * my + SSIM_C1) * (sxx + syy + SSIM_C2));
                }
            }
        }
        total / (w * h * c) as f64
    }

    /// The f64 core on f64 planes (for finite differences without f32 rounding).
    fn ssim_f64(
        a: &[f64],
        b: &[f64],
        w: usize,
        h: usize,
        c: usize,
        grad: Option<&mut [f64]>,
    ) -> f64 {
        let taps = gaussian_taps();
        let mut ws = Workspace::default();
        let n = w * h;
        let inv = 1.0 / (n * c) as f64;
        let mut total = 0.0;
        let mut grad = grad;
        for ch in 0..c {
            ws.x = a[ch * n..(ch + 1) * n].to_vec();
            ws.y = b[ch * n..(ch + 1) * n].to_vec();
            total += channel(&taps, &mut ws, w, h, inv, grad.is_some());
            if let Some(g) = grad.as_deref_mut() {
                g[ch * n..(ch + 1) * n].copy_from_slice(&ws.grad);
            }
        }
        total * inv
    }

    fn to_f64(img: &ImageF32) -> Vec<f64> {
        img.data().iter().map(|&v| f64::from(v)).collect()
    }

    #[test]
    fn taps_are_the_normalised_gaussian() {
        let g = gaussian_taps();
        assert!((g.iter().sum::<f64>() - 1.0).abs() < 1e-15);
        // Ratio of neighbouring taps is exp((2k + 1) / (2 sigma^2)) by construction.
        assert!((g[5] / g[4] - (1.0f64 / 4.5).exp()).abs() < 1e-12);
        assert!((g[0] - g[10]).abs() < 1e-18);
    }

    #[test]
    fn identical_images_score_one() {
        let a = random_image(37, 23, 3, 1);
        let s = ssim(&a, &a).unwrap();
        assert!((s - 1.0).abs() < 1e-12, "{s}");
    }

    #[test]
    fn matches_direct_window_sums() {
        // Sizes above and below the window side, so every padding case is hit.
        for (w, h, c, seed) in [(29, 17, 3, 2), (4, 3, 1, 3), (11, 12, 2, 4), (1, 1, 1, 5)] {
            let a = random_image(w, h, c, seed);
            let mut b = random_image(w, h, c, seed + 100);
            // Make b correlated with a, so the score is far from 0.
            for (vb, va) in b.data_mut().iter_mut().zip(a.data()) {
                *vb = 0.7 * va + 0.3 * *vb;
            }
            let fast = ssim(&a, &b).unwrap();
            let naive = naive_ssim(&to_f64(&a), &to_f64(&b), w, h, c);
            assert!(
                (fast - naive).abs() < 1e-12,
                "{w}x{h}x{c}: {fast} vs {naive}"
            );
        }
    }

    #[test]
    fn gradient_matches_central_differences_f64() {
        let (w, h, c) = (13, 9, 2);
        let a = to_f64(&random_image(w, h, c, 7));
        let b: Vec<f64> = to_f64(&random_image(w, h, c, 8))
            .iter()
            .zip(&a)
            .map(|(vb, va)| 0.5 * va + 0.5 * vb)
            .collect();
        let mut grad = vec![0.0; a.len()];
        ssim_f64(&a, &b, w, h, c, Some(&mut grad));
        let eps = 1e-6;
        let mut worst = 0.0f64;
        let scale = grad.iter().fold(0.0f64, |m, g| m.max(g.abs()));
        let mut ap = a.clone();
        for i in 0..a.len() {
            ap[i] = a[i] + eps;
            let plus = ssim_f64(&ap, &b, w, h, c, None);
            ap[i] = a[i] - eps;
            let minus = ssim_f64(&ap, &b, w, h, c, None);
            ap[i] = a[i];
            let fd = (plus - minus) / (2.0 * eps);
            worst = worst.max((fd - grad[i]).abs());
        }
        eprintln!("SSIM gradient vs central differences: worst {worst:e}, max |grad| {scale:e}");
        // Central differences: truncation ~eps^2, rounding ~1e-16 / eps ~ 1e-10 here.
        assert!(
            worst < 1e-6 * scale.max(1e-3),
            "worst {worst:e}, max |grad| {scale:e}"
        );
        assert!(scale > 1e-4, "gradient unexpectedly tiny: {scale:e}");
    }

    #[test]
    fn f32_api_gradient_equals_f64_core() {
        let (w, h, c) = (16, 10, 3);
        let a = random_image(w, h, c, 9);
        let b = random_image(w, h, c, 10);
        let mut eval = Ssim::new();
        let mut grad = ImageF32::zeros(w, h, c).unwrap();
        let s = eval.ssim_with_grad(&a, &b, &mut grad).unwrap();
        let mut g64 = vec![0.0; w * h * c];
        let s64 = ssim_f64(&to_f64(&a), &to_f64(&b), w, h, c, Some(&mut g64));
        assert!((s - s64).abs() < 1e-15);
        for (g, r) in grad.data().iter().zip(&g64) {
            assert!((f64::from(*g) - r).abs() <= 1e-7 * r.abs() + 1e-12);
        }
        // Reusing the evaluator at the same size gives the same result.
        assert_eq!(eval.ssim(&a, &b).unwrap(), s);
    }

    #[test]
    fn size_mismatch_is_an_error() {
        let a = random_image(8, 8, 3, 1);
        let b = random_image(8, 7, 3, 1);
        assert!(matches!(ssim(&a, &b), Err(Error::SizeMismatch { .. })));
        let mut g = ImageF32::zeros(8, 8, 1).unwrap();
        assert!(Ssim::new().ssim_with_grad(&a, &a, &mut g).is_err());
    }
}
