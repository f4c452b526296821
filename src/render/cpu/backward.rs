//! Backward compositing of one band: per pixel in reverse order, the gradient with respect to
//! every composited splat's screen-space parameters.
//!
//! With `C = sum_k c_k a_k T_k + T_N bg`, `D = sum_k z_k a_k T_k`, `O = 1 - T_N` and
//! `T_k = prod_{j<k} (1 - a_j)`:
//! `dC/da_k = c_k T_k - (S_k + T_N bg) / (1 - a_k)` with `S_k = sum_{j>k} c_j a_j T_j`, likewise
//! for the depth, and `dO/da_k = T_N / (1 - a_k)`. Walking the list backwards from `T_N` gives
//! `T_k = T_{k+1} / (1 - a_k)` and `S_k` as running sums (3DGS's scheme). Then
//! `a = o G`, `G = exp(power)`: `da/do = G`, `da/dpower = a` (both zero where `a` is clamped).

use super::binning::{Band, key_index};
use super::composite::{Rule, eval};
use super::float::Float;
use super::projection::{
    CameraF, G_COLOR, G_CONIC, G_DEPTH, G_MEAN_X, G_MEAN_Y, G_OPACITY, GeomParams, RasterParams,
    SPLAT_GRAD_LEN, project_backward,
};
use crate::render::TILE_SIZE;

/// The upstream gradients and the forward's per-pixel state, whole images (read-only).
#[derive(Clone, Copy)]
pub(crate) struct PixelInputs<'a, F> {
    pub color: [Option<&'a [F]>; 3],
    pub depth: Option<&'a [F]>,
    pub opacity: Option<&'a [F]>,
    pub final_t: &'a [F],
    pub n_contrib: &'a [u32],
}

/// What a band's backward leaves behind.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum BandMode {
    /// Chain each tile's splat gradients to the twist at once and keep only the 6-vector.
    Pose,
    /// Store each tile's splat gradients (`entry_grads`) for the per-Gaussian reduction.
    Full,
}

impl<F: Float> Band<F> {
    /// Backward over every pixel of the band.
    pub fn backward(
        &mut self,
        cam: &CameraF<F>,
        raster: &[RasterParams<F>],
        geom: &[GeomParams<F>],
        background: [F; 3],
        input: &PixelInputs<'_, F>,
        mode: BandMode,
    ) {
        let rule = Rule::new();
        let zero = F::ZERO;
        let tile = TILE_SIZE as usize;
        let width = cam.width;
        let y_begin = self.row * tile;
        let y_end = (y_begin + tile).min(cam.height);
        self.pose = [0.0; 6];
        self.background = [0.0; 3];
        if mode == BandMode::Full {
            self.entry_grads.clear();
            self.entry_grads
                .resize(self.keys.len(), [zero; SPLAT_GRAD_LEN]);
        }
        let pick = |img: Option<&[F]>, i: usize| img.map_or(zero, |p| p[i]);
        for tx in 0..self.tiles() {
            let range = self.gather(tx, raster);
            if range.is_empty() && mode == BandMode::Pose && input.color.iter().all(Option::is_none)
            {
                continue;
            }
            self.acc.clear();
            self.acc.resize(range.len(), [zero; SPLAT_GRAD_LEN]);
            let x_begin = tx * tile;
            let x_end = (x_begin + tile).min(width);
            for py in y_begin..y_end {
                let pyf = F::from_f64(py as f64);
                for px in x_begin..x_end {
                    let i = py * width + px;
                    let gc = [
                        pick(input.color[0], i),
                        pick(input.color[1], i),
                        pick(input.color[2], i),
                    ];
                    let gd = pick(input.depth, i);
                    let go = pick(input.opacity, i);
                    if gc[0] == zero && gc[1] == zero && gc[2] == zero && gd == zero && go == zero {
                        continue;
                    }
                    let t_final = input.final_t[i];
                    for ch in 0..3 {
                        self.background[ch] += (gc[ch] * t_final).to_f64();
                    }
                    let n = input.n_contrib[i] as usize;
                    let bg_t = [
                        t_final * background[0],
                        t_final * background[1],
                        t_final * background[2],
                    ];
                    let pxf = F::from_f64(px as f64);
                    let mut t = t_final;
                    let mut s = [zero; 3];
                    let mut sd = zero;
                    for k in (0..n).rev() {
                        let e = &self.entries[k];
                        let Some(hit) = eval(&rule, e, pxf, pyf) else {
                            continue;
                        };
                        let inv = F::ONE / (F::ONE - hit.alpha);
                        t *= inv;
                        let w = hit.alpha * t;
                        let d_alpha = gc[0] * (e.color[0] * t - (s[0] + bg_t[0]) * inv)
                            + gc[1] * (e.color[1] * t - (s[1] + bg_t[1]) * inv)
                            + gc[2] * (e.color[2] * t - (s[2] + bg_t[2]) * inv)
                            + gd * (e.depth * t - sd * inv)
                            + go * t_final * inv;
                        s[0] += e.color[0] * w;
                        s[1] += e.color[1] * w;
                        s[2] += e.color[2] * w;
                        sd += e.depth * w;
                        let a = &mut self.acc[k];
                        a[G_COLOR] += gc[0] * w;
                        a[G_COLOR + 1] += gc[1] * w;
                        a[G_COLOR + 2] += gc[2] * w;
                        a[G_DEPTH] += gd * w;
                        if !hit.clamped {
                            a[G_OPACITY] += d_alpha * hit.g;
                            let dp = d_alpha * hit.alpha;
                            let (dx, dy) = (hit.dx, hit.dy);
                            let [ca, cb, cc] = e.conic;
                            a[G_MEAN_X] -= dp * (ca * dx + cb * dy);
                            a[G_MEAN_Y] -= dp * (cc * dy + cb * dx);
                            a[G_CONIC] -= dp * rule.half * dx * dx;
                            a[G_CONIC + 1] -= dp * dx * dy;
                            a[G_CONIC + 2] -= dp * rule.half * dy * dy;
                        }
                    }
                }
            }
            match mode {
                BandMode::Full => {
                    self.entry_grads[range].copy_from_slice(&self.acc);
                }
                BandMode::Pose => {
                    for (&key, g) in self.keys[range].iter().zip(&self.acc) {
                        if g.iter().all(|v| *v == zero) {
                            continue;
                        }
                        let gi = key_index(key);
                        let (_, pose) =
                            project_backward::<F, false>(cam, &raster[gi], &geom[gi], g);
                        for (dst, v) in self.pose.iter_mut().zip(pose) {
                            *dst += v.to_f64();
                        }
                    }
                }
            }
        }
    }
}
