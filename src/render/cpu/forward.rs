//! Forward compositing of one band: front to back per pixel, 3DGS's rule (see `composite`).

use std::sync::atomic::{AtomicU32, Ordering};

use super::binning::{Band, key_index};
use super::composite::{Rule, eval};
use super::float::Float;
use super::projection::{CameraF, RasterParams};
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

impl<F: Float> Band<F> {
    /// Composites every pixel of the band and adds its touch counts to `touched`.
    pub fn forward(
        &mut self,
        cam: &CameraF<F>,
        raster: &[RasterParams<F>],
        background: [F; 3],
        touched: &[AtomicU32],
        out: BandPixels<'_, F>,
    ) {
        let rule = Rule::new();
        let tile = TILE_SIZE as usize;
        let width = cam.width;
        let y_begin = self.row * tile;
        let y_end = (y_begin + tile).min(cam.height);
        for tx in 0..self.tiles() {
            let range = self.gather(tx, raster);
            self.touched.clear();
            self.touched.resize(range.len(), 0);
            let x_begin = tx * tile;
            let x_end = (x_begin + tile).min(width);
            for py in y_begin..y_end {
                let pyf = F::from_f64(py as f64);
                for px in x_begin..x_end {
                    let pxf = F::from_f64(px as f64);
                    let mut t = F::ONE;
                    let mut c = [F::ZERO; 3];
                    let mut d = F::ZERO;
                    let mut last = 0u32;
                    for (k, e) in self.entries.iter().enumerate() {
                        let Some(hit) = eval(&rule, e, pxf, pyf) else {
                            continue;
                        };
                        let test_t = t * (F::ONE - hit.alpha);
                        if test_t < rule.t_min {
                            break;
                        }
                        let w = hit.alpha * t;
                        c[0] += e.color[0] * w;
                        c[1] += e.color[1] * w;
                        c[2] += e.color[2] * w;
                        d += e.depth * w;
                        if test_t > rule.t_touch {
                            self.touched[k] += 1;
                        }
                        t = test_t;
                        last = k as u32 + 1;
                    }
                    let li = (py - y_begin) * width + px;
                    for ch in 0..3 {
                        out.color[ch][li] = c[ch] + t * background[ch];
                    }
                    out.depth[li] = d;
                    out.opacity[li] = F::ONE - t;
                    out.final_t[li] = t;
                    out.n_contrib[li] = last;
                }
            }
            for (&key, &n) in self.keys[range].iter().zip(&self.touched) {
                if n > 0 {
                    touched[key_index(key)].fetch_add(n, Ordering::Relaxed);
                }
            }
        }
    }
}
