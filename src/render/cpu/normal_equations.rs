//! The pose normal equations `J^T W J` (Gauss-Newton / Levenberg-Marquardt tracking): forward-
//! mode derivatives of every output pixel and channel with respect to the twist, accumulated
//! into a 6x6 matrix per band.
//!
//! Per Gaussian the rows `d(u, v, A, B, C, z)/dtau` come from the projection backward applied
//! to unit splat gradients. Per pixel, walking the list backwards as the backward does,
//! `d out / d tau = sum_k (d out / d a_k) (d a_k / d tau) + [out = depth] a_k T_k dz_k / dtau`
//! with `d a_k / d tau = a_k (d power / d(u, v, A, B, C)) . rows_k` (zero where `a_k` is
//! clamped) and `d out / d a_k` the per-channel terms whose upstream-weighted sum is the
//! backward's `dL/da_k`. Then `H += sum_channels w J J^T` per pixel, in `f64`.

use rayon::prelude::*;

use super::backward::PixelInputs;
use super::binning::{Band, PoseRows, Sym6, key_index};
use super::composite::{RasterParams, Rule, splat_at};
use super::float::Float;
use super::projection::{
    CameraF, G_CONIC, G_DEPTH, G_MEAN_X, G_MEAN_Y, GeomParams, SPLAT_GRAD_LEN, project_backward,
};
use crate::render::TILE_SIZE;

/// Number of output channels: r, g, b, depth, opacity.
const CHANNELS: usize = 5;

/// The per-Gaussian rows for every visible Gaussian (others: zeros).
pub(crate) fn pose_rows<F: Float>(
    cam: &CameraF<F>,
    raster: &[RasterParams<F>],
    geom: &[GeomParams<F>],
    visible: &[bool],
    out: &mut Vec<PoseRows<F>>,
) {
    out.resize(raster.len(), [[F::ZERO; 6]; 6]);
    out.par_iter_mut()
        .enumerate()
        .with_min_len(256)
        .for_each(|(i, rows)| {
            if !visible[i] {
                *rows = [[F::ZERO; 6]; 6];
                return;
            }
            let picks = [
                G_MEAN_X,
                G_MEAN_Y,
                G_CONIC,
                G_CONIC + 1,
                G_CONIC + 2,
                G_DEPTH,
            ];
            for (row, pick) in rows.iter_mut().zip(picks) {
                let mut unit = [F::ZERO; SPLAT_GRAD_LEN];
                unit[pick] = F::ONE;
                // The twist gradient of `L = quantity` is the quantity's row.
                *row = project_backward::<F, false>(cam, &raster[i], &geom[i], &unit).1;
            }
        });
}

/// Per-pixel weights, whole images (read-only); colour planar.
#[derive(Clone, Copy)]
pub(crate) struct WeightInputs<'a, F> {
    pub color: [Option<&'a [F]>; 3],
    pub depth: Option<&'a [F]>,
    pub opacity: Option<&'a [F]>,
}

impl<F: Float> Band<F> {
    /// `J^T W J` over the band's pixels, into `self.hessian`.
    pub fn normal_equations(
        &mut self,
        cam: &CameraF<F>,
        raster: &[RasterParams<F>],
        rows: &[PoseRows<F>],
        background: [F; 3],
        input: &PixelInputs<'_, F>,
        weights: &WeightInputs<'_, F>,
    ) {
        let rule = Rule::new();
        let zero = F::ZERO;
        let tile = TILE_SIZE as usize;
        let width = cam.width;
        let yb = self.row * tile;
        let ye = (yb + tile).min(cam.height);
        self.hessian = [0.0; 21];
        let npix = tile * tile;
        self.ne_jac.resize(npix, [[zero; 6]; CHANNELS]);
        self.ne_w.resize(npix, [zero; CHANNELS]);
        self.pix.ensure();
        let pick = |img: Option<&[F]>, i: usize| img.map_or(zero, |p| p[i]);
        for tx in 0..self.tiles() {
            let range = self.gather(tx, raster);
            self.ne_rows.clear();
            self.ne_rows
                .extend(self.keys[range].iter().map(|&k| rows[key_index(k)]));
            let xb = tx * tile;
            let xe = (xb + tile).min(width);
            let pix = &mut self.pix;
            pix.n.fill(0);
            let mut max_n = 0;
            for py in yb..ye {
                for px in xb..xe {
                    let li = (py - yb) * tile + (px - xb);
                    let i = py * width + px;
                    let w = [
                        pick(weights.color[0], i),
                        pick(weights.color[1], i),
                        pick(weights.color[2], i),
                        pick(weights.depth, i),
                        pick(weights.opacity, i),
                    ];
                    let n = if w.iter().any(|v| *v != zero) {
                        input.n_contrib[i]
                    } else {
                        0
                    };
                    max_n = max_n.max(n as usize);
                    pix.n[li] = n;
                    self.ne_w[li] = w;
                    self.ne_jac[li] = [[zero; 6]; CHANNELS];
                    pix.t_final[li] = input.final_t[i];
                    pix.t[li] = input.final_t[i];
                    for c in &mut pix.c {
                        c[li] = zero;
                    }
                    pix.d[li] = zero;
                }
            }
            for k in (0..max_n).rev() {
                let e = &self.entries[k];
                let r = &self.ne_rows[k];
                let [x0, x1, y0, y1] = e.window(xb, xe, yb, ye);
                let [ca, cb, cc] = e.conic;
                for py in y0..y1 {
                    let pyf = F::from_f64(py as f64);
                    let dy = e.mean[1] - pyf;
                    let cyy = cc * dy * dy;
                    for px in x0..x1 {
                        let li = (py - yb) * tile + (px - xb);
                        if k as u32 >= pix.n[li] {
                            continue;
                        }
                        let dx = e.mean[0] - F::from_f64(px as f64);
                        let sp = splat_at(&rule, e, dx, dy, cyy);
                        if !sp.passes {
                            continue;
                        }
                        let alpha = sp.alpha;
                        let inv = F::ONE / (F::ONE - alpha);
                        let t = pix.t[li] * inv;
                        pix.t[li] = t;
                        let w = alpha * t;
                        let tf = pix.t_final[li];
                        let d_out = [
                            e.color[0] * t - (pix.c[0][li] + tf * background[0]) * inv,
                            e.color[1] * t - (pix.c[1][li] + tf * background[1]) * inv,
                            e.color[2] * t - (pix.c[2][li] + tf * background[2]) * inv,
                            e.depth * t - pix.d[li] * inv,
                            tf * inv,
                        ];
                        for ch in 0..3 {
                            pix.c[ch][li] += e.color[ch] * w;
                        }
                        pix.d[li] += e.depth * w;
                        let jac = &mut self.ne_jac[li];
                        if sp.unclamped {
                            // d power / d(u, v, A, B, C), times alpha.
                            let coef = [
                                -(ca * dx + cb * dy) * alpha,
                                -(cc * dy + cb * dx) * alpha,
                                -rule.half * dx * dx * alpha,
                                -(dx * dy) * alpha,
                                -rule.half * dy * dy * alpha,
                            ];
                            let mut da = [zero; 6];
                            for (q, cf) in coef.iter().enumerate() {
                                for j in 0..6 {
                                    da[j] += *cf * r[q][j];
                                }
                            }
                            for ch in 0..CHANNELS {
                                for j in 0..6 {
                                    jac[ch][j] += d_out[ch] * da[j];
                                }
                            }
                        }
                        // The depth output's direct dependence on z.
                        for j in 0..6 {
                            jac[3][j] += w * r[5][j];
                        }
                    }
                }
            }
            for py in yb..ye {
                for px in xb..xe {
                    let li = (py - yb) * tile + (px - xb);
                    let (jac, w) = (&self.ne_jac[li], &self.ne_w[li]);
                    for ch in 0..CHANNELS {
                        let wc = w[ch].to_f64();
                        if wc == 0.0 {
                            continue;
                        }
                        let j = jac[ch].map(|v| v.to_f64());
                        let mut idx = 0;
                        for a in 0..6 {
                            let wa = wc * j[a];
                            for b in a..6 {
                                self.hessian[idx] += wa * j[b];
                                idx += 1;
                            }
                        }
                    }
                }
            }
        }
    }
}

/// The full symmetric matrix of an upper triangle.
pub(crate) fn symmetric(upper: &Sym6) -> nalgebra::Matrix6<f64> {
    let mut m = nalgebra::Matrix6::zeros();
    let mut idx = 0;
    for a in 0..6 {
        for b in a..6 {
            m[(a, b)] = upper[idx];
            m[(b, a)] = upper[idx];
            idx += 1;
        }
    }
    m
}
