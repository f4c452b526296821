//! Forward compositing of one band, its tiles in parallel: each tile's Gaussians in front-to-back order,
//! each over the pixels of its footprint, with per-pixel state (3DGS's rule, see `composite`).
//! Per pixel this performs exactly the operations, in exactly the order, of a per-pixel loop
//! over the list; iterating Gaussian-major only lets each visit the pixels it can reach.

use std::sync::atomic::{AtomicU32, Ordering};

use rayon::prelude::*;

use super::binning::{Band, TileWork, key_index, tile_range};
use super::composite::RasterParams;
use super::composite::{Rule, TileEntry, lane_aligned, splat_at};
use super::float::Float;
use super::kernel::CpuKernel;
use super::projection::CameraF;
use crate::render::TILE_SIZE;

/// The band's rows of every per-pixel output (row-major, `width` per row).
pub(crate) struct BandPixels<'a, F> {
    pub color: [&'a mut [F]; 3],
    pub depth: &'a mut [F],
    pub opacity: &'a mut [F],
    /// Transmittance after the last composited Gaussian (kept for the backward).
    pub final_t: &'a mut [F],
    /// Number of list entries up to and including the last composited one.
    pub n_contrib: &'a mut [u32],
}

/// Composites entry `e` (list position `k1 - 1`) over one row segment starting at pixel
/// `(x0, py)`; returns (touches, stops). Branch-free so that it vectorises: where it does not
/// composite it multiplies by exactly 1 and adds exact zeros. A test checks it bit for bit
/// against a per-pixel loop over `composite::eval`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn composite_row<F: Float>(
    rule: &Rule<F>,
    e: &TileEntry<F>,
    k1: u32,
    x0: usize,
    pyf: F,
    t: &mut [F],
    [c0, c1, c2]: [&mut [F]; 3],
    d: &mut [F],
    n: &mut [u32],
    done: &mut [u32],
) -> (u32, u32) {
    let len = t.len();
    let (c0, c1, c2, d, n, done) = (
        &mut c0[..len],
        &mut c1[..len],
        &mut c2[..len],
        &mut d[..len],
        &mut n[..len],
        &mut done[..len],
    );
    let dy = e.mean[1] - pyf;
    let cyy = e.conic[2] * dy * dy;
    let (mut touches, mut stops) = (0u32, 0u32);
    let x0f = F::from_f64(x0 as f64);
    for j in 0..len {
        // x0 + j exactly (integers below 2^24), as an integer induction: it vectorises.
        let dx = e.mean[0] - (x0f + F::from_i32(j as i32));
        let sp = splat_at(rule, e, dx, dy, cyy);
        let alpha = sp.alpha;
        let pass = (done[j] == 0) & sp.passes;
        let tj = t[j];
        let test_t = tj * (F::ONE - alpha);
        let stop = pass & (test_t < rule.t_min);
        let comp = pass & !stop;
        let a_eff = if comp { alpha } else { F::ZERO };
        let w = a_eff * tj;
        c0[j] += e.color[0] * w;
        c1[j] += e.color[1] * w;
        c2[j] += e.color[2] * w;
        d[j] += e.depth * w;
        touches += u32::from(comp & (test_t > rule.t_touch));
        stops += u32::from(stop);
        done[j] |= u32::from(stop);
        t[j] = tj * (F::ONE - a_eff);
        let mask = 0u32.wrapping_sub(u32::from(comp));
        n[j] ^= (n[j] ^ k1) & mask;
    }
    (touches, stops)
}

/// Composites tile `tx` of band `row` (its sorted list `keys`) into `work.pix` and adds its
/// touch counts to `touched`. One tile, whole: the unit the kernels compile and the threads share.
#[inline(always)]
pub(crate) fn composite_tile<F: Float>(
    work: &mut TileWork<F>,
    keys: &[u64],
    row: usize,
    tx: usize,
    cam: &CameraF<F>,
    raster: &[RasterParams<F>],
    touched: &[AtomicU32],
) {
    let rule = Rule::new();
    let tile = TILE_SIZE as usize;
    let yb = row * tile;
    let ye = (yb + tile).min(cam.height);
    let xb = tx * tile;
    let xe = (xb + tile).min(cam.width);
    work.gather(keys, raster);
    let npix = ((xe - xb) * (ye - yb)) as u32;
    let pix = &mut work.pix;
    pix.ensure();
    pix.t.fill(F::ONE);
    for c in &mut pix.c {
        c.fill(F::ZERO);
    }
    pix.d.fill(F::ZERO);
    pix.n.fill(0);
    // Scratch slots outside the image (edge tiles) never composite.
    pix.done.fill(1);
    for py in yb..ye {
        let a = (py - yb) * tile;
        pix.done[a..a + (xe - xb)].fill(0);
    }
    let mut n_done = 0u32;
    for (k, e) in work.entries.iter().enumerate() {
        if n_done == npix {
            break;
        }
        let [x0, x1, y0, y1] = e.window(xb, xe, yb, ye);
        let (x0, x1) = lane_aligned(x0, x1, xb);
        let mut touches = 0u32;
        for py in y0..y1 {
            let a = (py - yb) * tile + (x0 - xb);
            let b = a + (x1 - x0);
            let [c0, c1, c2] = &mut pix.c;
            let (tc, sc) = composite_row(
                &rule,
                e,
                k as u32 + 1,
                x0,
                F::from_f64(py as f64),
                &mut pix.t[a..b],
                [&mut c0[a..b], &mut c1[a..b], &mut c2[a..b]],
                &mut pix.d[a..b],
                &mut pix.n[a..b],
                &mut pix.done[a..b],
            );
            touches += tc;
            n_done += sc;
        }
        if touches > 0 {
            touched[key_index(keys[k])].fetch_add(touches, Ordering::Relaxed);
        }
    }
}

impl<F: Float> Band<F> {
    /// Composites every pixel of the band (its tiles in parallel, with `kernel`) and adds its
    /// touch counts to `touched`; returns the pixel-Gaussian pairs a per-pixel loop visits (each
    /// pixel's contributor count summed, counted where the outputs are written: nothing is added
    /// inside the compositing loop).
    pub fn forward(
        &mut self,
        kernel: CpuKernel,
        cam: &CameraF<F>,
        raster: &[RasterParams<F>],
        background: [F; 3],
        touched: &[AtomicU32],
        out: BandPixels<'_, F>,
    ) -> u64 {
        let tile = TILE_SIZE as usize;
        let width = cam.width;
        let yb = self.row * tile;
        let ye = (yb + tile).min(cam.height);
        let tiles = self.tiles();
        self.ensure_work();
        let (keys, tile_start, row) = (&self.keys, &self.tile_start, self.row);
        self.work[..tiles]
            .par_iter_mut()
            .enumerate()
            .for_each(|(tx, work)| {
                let keys = &keys[tile_range(tile_start, tx)];
                kernel.composite_tile(work, keys, row, tx, cam, raster, touched);
            });
        let mut pairs = 0u64;
        for (tx, work) in self.work[..tiles].iter().enumerate() {
            let pix = &work.pix;
            let xb = tx * tile;
            let xe = (xb + tile).min(width);
            for py in yb..ye {
                for px in xb..xe {
                    let li = (py - yb) * tile + (px - xb);
                    let oi = (py - yb) * width + px;
                    let t = pix.t[li];
                    for ch in 0..3 {
                        out.color[ch][oi] = pix.c[ch][li] + t * background[ch];
                    }
                    out.depth[oi] = pix.d[li];
                    out.opacity[oi] = F::ONE - t;
                    out.final_t[oi] = t;
                    out.n_contrib[oi] = pix.n[li];
                    pairs += u64::from(pix.n[li]);
                }
            }
        }
        pairs
    }
}
