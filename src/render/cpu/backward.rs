//! Backward compositing of one band: per pixel in reverse order, the gradient with respect to
//! every composited splat's screen-space parameters.
//!
//! With `C = sum_k c_k a_k T_k + T_N bg`, `D = sum_k z_k a_k T_k`, `O = 1 - T_N` and
//! `T_k = prod_{j<k} (1 - a_j)`:
//! `dC/da_k = c_k T_k - (S_k + T_N bg) / (1 - a_k)` with `S_k = sum_{j>k} c_j a_j T_j`, likewise
//! for the depth, and `dO/da_k = T_N / (1 - a_k)`. Walking the list backwards from `T_N` gives
//! `T_k = T_{k+1} / (1 - a_k)` and `S_k` as running sums (3DGS's scheme). Then
//! `a = o G`, `G = exp(power)`: `da/do = G`, `da/dpower = a` (both zero where `a` is clamped).

use rayon::prelude::*;

use super::binning::{Band, PixelScratch, TileWork, key_index, tile_range};
use super::composite::{LANES, RasterParams, Rule, TileEntry, lane_aligned, splat_at};
use super::float::Float;
use super::kernel::CpuKernel;
use super::projection::{CameraF, GeomParams, SPLAT_GRAD_LEN, project_backward};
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

/// Pixels per tile row.
const ROW: usize = TILE_SIZE as usize;

/// Backward of entry `e` (list position `k`) over one row segment of `len` pixels (a multiple
/// of [`LANES`], see `composite::SEGMENT`) starting at scratch index `a` (pixel `(x0, py)`): updates the per-pixel
/// running state and adds each pixel's contribution to the splat gradient into `lanes` (lane
/// `j % LANES` for the `j`-th pixel). Branch-free so that it vectorises; the decisions are the
/// forward's ([`splat_at`]); skipped pixels, and pixels at or past their last contributor, take
/// `alpha = 0`: their state is kept exactly and they contribute zeros.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn backward_row<F: Float>(
    rule: &Rule<F>,
    e: &TileEntry<F>,
    k: u32,
    x0: usize,
    pyf: F,
    bg: [F; 3],
    pix: &mut PixelScratch<F>,
    a: usize,
    len: usize,
    rows: &mut [[F; ROW]; SPLAT_GRAD_LEN],
    lanes: &mut [[F; LANES]; SPLAT_GRAD_LEN],
) {
    let b = a + len;
    let t = &mut pix.t[a..b];
    let [s0, s1, s2] = &mut pix.c;
    let (s0, s1, s2) = (&mut s0[a..b], &mut s1[a..b], &mut s2[a..b]);
    let sd = &mut pix.d[a..b];
    let n = &pix.n[a..b];
    let [g0, g1, g2] = &pix.gc;
    let (g0, g1, g2) = (&g0[a..b], &g1[a..b], &g2[a..b]);
    let (gd, go, tf) = (&pix.gd[a..b], &pix.go[a..b], &pix.t_final[a..b]);
    let dy = e.mean[1] - pyf;
    let cyy = e.conic[2] * dy * dy;
    let [ca, cb, cc] = e.conic;
    let x0f = F::from_f64(x0 as f64);
    let [r_mx, r_my, r_ca, r_cb, r_cc, r_op, r_c0, r_c1, r_c2, r_z] = rows;
    // Every slice the loop indexes cut to `len`, so that the compiler can prove `j` in bounds
    // for all of them: a bounds check it cannot remove keeps the loop scalar (the per-lane
    // operations, and so the results, are the same either way).
    let (t, s0, s1, s2, sd, n) = (
        &mut t[..len],
        &mut s0[..len],
        &mut s1[..len],
        &mut s2[..len],
        &mut sd[..len],
        &n[..len],
    );
    let (g0, g1, g2, gd, go, tf) = (
        &g0[..len],
        &g1[..len],
        &g2[..len],
        &gd[..len],
        &go[..len],
        &tf[..len],
    );
    let (r_mx, r_my, r_ca, r_cb, r_cc) = (
        &mut r_mx[..len],
        &mut r_my[..len],
        &mut r_ca[..len],
        &mut r_cb[..len],
        &mut r_cc[..len],
    );
    let (r_op, r_c0, r_c1, r_c2, r_z) = (
        &mut r_op[..len],
        &mut r_c0[..len],
        &mut r_c1[..len],
        &mut r_c2[..len],
        &mut r_z[..len],
    );
    for j in 0..len {
        {
            let dx = e.mean[0] - (x0f + F::from_i32(j as i32));
            let sp = splat_at(rule, e, dx, dy, cyy);
            let (g, alpha, unclamped) = (sp.g, sp.alpha, sp.unclamped);
            let active = (k < n[j]) & sp.passes;
            let a_eff = if active { alpha } else { F::ZERO };
            let inv = F::ONE / (F::ONE - a_eff);
            let tj = t[j] * inv;
            t[j] = tj;
            let w = a_eff * tj;
            let tfj = tf[j];
            let (gc0, gc1, gc2, gdj) = (g0[j], g1[j], g2[j], gd[j]);
            let d_alpha = gc0 * (e.color[0] * tj - (s0[j] + tfj * bg[0]) * inv)
                + gc1 * (e.color[1] * tj - (s1[j] + tfj * bg[1]) * inv)
                + gc2 * (e.color[2] * tj - (s2[j] + tfj * bg[2]) * inv)
                + gdj * (e.depth * tj - sd[j] * inv)
                + go[j] * tfj * inv;
            s0[j] += e.color[0] * w;
            s1[j] += e.color[1] * w;
            s2[j] += e.color[2] * w;
            sd[j] += e.depth * w;
            r_c0[j] = gc0 * w;
            r_c1[j] = gc1 * w;
            r_c2[j] = gc2 * w;
            r_z[j] = gdj * w;
            let dl = if active & unclamped { d_alpha } else { F::ZERO };
            r_op[j] = dl * g;
            let dp = dl * alpha;
            r_mx[j] = -(dp * (ca * dx + cb * dy));
            r_my[j] = -(dp * (cc * dy + cb * dx));
            r_ca[j] = -(dp * rule.half * dx * dx);
            r_cb[j] = -(dp * dx * dy);
            r_cc[j] = -(dp * rule.half * dy * dy);
        }
    }
    // Lane j % LANES of each quantity takes pixel j (fixed-width adds: they vectorise).
    for base in (0..len).step_by(LANES) {
        for (lane, row) in lanes.iter_mut().zip(rows.iter()) {
            for l in 0..LANES {
                lane[l] += row[base + l];
            }
        }
    }
}

/// Backward of tile `tx` of band `row` (its sorted list `keys`): each entry's splat gradient
/// from the tile's pixels into `work.acc`, the pairs visited into `work.pairs`. One tile, whole:
/// the unit the kernels compile and the threads share.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward_tile<F: Float>(
    work: &mut TileWork<F>,
    keys: &[u64],
    row: usize,
    tx: usize,
    cam: &CameraF<F>,
    raster: &[RasterParams<F>],
    background: [F; 3],
    input: &PixelInputs<'_, F>,
) {
    let rule = Rule::new();
    let zero = F::ZERO;
    let tile = TILE_SIZE as usize;
    let width = cam.width;
    let yb = row * tile;
    let ye = (yb + tile).min(cam.height);
    let xb = tx * tile;
    let xe = (xb + tile).min(width);
    work.gather(keys, raster);
    let pick = |img: Option<&[F]>, i: usize| img.map_or(zero, |p| p[i]);
    let pix = &mut work.pix;
    pix.ensure();
    let mut max_n = 0;
    let mut pairs = 0u64;
    // Scratch slots outside the image (edge tiles) stay inert: no contributor, zero
    // upstream, unit transmittance (the padded row loops read them).
    pix.n.fill(0);
    pix.t.fill(F::ONE);
    pix.t_final.fill(F::ONE);
    for v in pix.gc.iter_mut().chain([&mut pix.gd, &mut pix.go]) {
        v.fill(zero);
    }
    for py in yb..ye {
        for px in xb..xe {
            let li = (py - yb) * tile + (px - xb);
            let i = py * width + px;
            let gc = [
                pick(input.color[0], i),
                pick(input.color[1], i),
                pick(input.color[2], i),
            ];
            let gd = pick(input.depth, i);
            let go = pick(input.opacity, i);
            let t_final = input.final_t[i];
            let live = gc.iter().any(|v| *v != zero) || gd != zero || go != zero;
            let n = if live { input.n_contrib[i] } else { 0 };
            max_n = max_n.max(n as usize);
            pairs += u64::from(n);
            pix.n[li] = n;
            for ch in 0..3 {
                pix.gc[ch][li] = gc[ch];
                pix.c[ch][li] = zero;
            }
            pix.gd[li] = gd;
            pix.go[li] = go;
            pix.t_final[li] = t_final;
            pix.t[li] = t_final;
            pix.d[li] = zero;
        }
    }
    work.pairs = pairs;
    work.acc.clear();
    work.acc.resize(keys.len(), [zero; SPLAT_GRAD_LEN]);
    for k in (0..max_n).rev() {
        let e = &work.entries[k];
        let [x0, x1, y0, y1] = e.window(xb, xe, yb, ye);
        let (x0, x1) = lane_aligned(x0, x1, xb);
        // Per-lane partial sums over the window (row-major within each lane), then
        // the lanes pairwise: a fixed order.
        let mut lanes = [[zero; LANES]; SPLAT_GRAD_LEN];
        let mut rows = [[zero; ROW]; SPLAT_GRAD_LEN];
        for py in y0..y1 {
            let a = (py - yb) * tile + (x0 - xb);
            backward_row(
                &rule,
                e,
                k as u32,
                x0,
                F::from_f64(py as f64),
                background,
                pix,
                a,
                x1 - x0,
                &mut rows,
                &mut lanes,
            );
        }
        let mut acc = [zero; SPLAT_GRAD_LEN];
        for (dst, l) in acc.iter_mut().zip(&lanes) {
            *dst = (l[0] + l[1]) + (l[2] + l[3]);
        }
        work.acc[k] = acc;
    }
}

impl<F: Float> Band<F> {
    /// Backward over every pixel of the band. Like the forward it runs Gaussian-major (here back
    /// to front) over each Gaussian's footprint, the band's tiles in parallel (with `kernel`);
    /// per pixel the operations are those of a reverse per-pixel loop, and each splat's gradient
    /// sums its pixels in row-major order. The sums over tiles (the background's, the twist's)
    /// run afterwards in tile order. Returns the pixel-Gaussian pairs a reverse per-pixel loop
    /// visits (the contributor counts of the pixels with a non-zero upstream, summed once per
    /// pixel outside the row loops).
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &mut self,
        kernel: CpuKernel,
        cam: &CameraF<F>,
        raster: &[RasterParams<F>],
        geom: &[GeomParams<F>],
        background: [F; 3],
        input: &PixelInputs<'_, F>,
        mode: BandMode,
    ) -> u64 {
        let zero = F::ZERO;
        let tile = TILE_SIZE as usize;
        let width = cam.width;
        let yb = self.row * tile;
        let ye = (yb + tile).min(cam.height);
        let tiles = self.tiles();
        self.ensure_work();
        {
            let (keys, tile_start, row) = (&self.keys, &self.tile_start, self.row);
            self.work[..tiles]
                .par_iter_mut()
                .enumerate()
                .for_each(|(tx, work)| {
                    let keys = &keys[tile_range(tile_start, tx)];
                    kernel.backward_tile(work, keys, row, tx, cam, raster, background, input);
                });
        }
        self.pose = [0.0; 6];
        self.background = [0.0; 3];
        if mode == BandMode::Full {
            self.entry_grads.clear();
            self.entry_grads
                .resize(self.keys.len(), [zero; SPLAT_GRAD_LEN]);
        }
        let pick = |img: Option<&[F]>, i: usize| img.map_or(zero, |p| p[i]);
        let mut pairs = 0u64;
        for tx in 0..tiles {
            let range = self.tile_range(tx);
            let work = &self.work[tx];
            pairs += work.pairs;
            let xb = tx * tile;
            let xe = (xb + tile).min(width);
            for py in yb..ye {
                for px in xb..xe {
                    let i = py * width + px;
                    let t_final = input.final_t[i];
                    for ch in 0..3 {
                        self.background[ch] += (pick(input.color[ch], i) * t_final).to_f64();
                    }
                }
            }
            match mode {
                BandMode::Full => {
                    self.entry_grads[range].copy_from_slice(&work.acc);
                }
                BandMode::Pose => {
                    for (&key, g) in self.keys[range].iter().zip(&work.acc) {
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
        pairs
    }
}
