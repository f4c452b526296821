//! Rendering one frame: stratified supersampling with a tent filter for colour, one exact
//! centre ray for depth.
//!
//! Colour: every pixel is split into `n x n` strata with one ray each, jittered inside its
//! stratum by a hash of (pixel, stratum, seed) - deterministic, and the same pattern in every
//! frame, as a sensor's pixel layout is. For odd `n` the middle stratum is not jittered: its ray
//! goes through the pixel centre and also gives the depth. A pixel's colour is the tent-weighted
//! mean (weight `(1 - |dx|)(1 - |dy|)`, pixel units, radius 1) of the samples of its own and
//! its eight neighbours' strata: a smoother reconstruction than the pixel box, closer to a real
//! lens' blur, so that edges resample well under sub-pixel motion (the multi-view test).
//!
//! Depth: the z-depth (along the camera's optical axis) of the ray through the pixel centre,
//! exactly as ray-cast; +inf where that ray sees the sky.
//!
//! Rows are rendered in parallel; every value is a pure function of its coordinates, so the
//! output does not depend on the thread count.

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use super::appearance::{Appearance, sky};
use super::raycast::Ray;
use super::texture::{hash3, unit};
use super::traffic::FrameScene;
use crate::geometry::{Intrinsics, Se3};

/// Incidence cosines below this are clamped when widening the footprint on slanted surfaces.
const MIN_INCIDENCE_COS: f64 = 0.05;

/// A rendered frame's raw buffers: interleaved RGB8 rows and row-major depth.
pub(crate) struct Buffers {
    pub rgb: Vec<u8>,
    pub depth_m: Vec<f32>,
}

/// What a frame's rays share.
struct View<'a> {
    world: &'a FrameScene<'a>,
    appearance: &'a Appearance<'a>,
    k: &'a Intrinsics,
    r_wc: Matrix3<f64>,
    origin: Vector3<f64>,
}

/// The sub-pixel offset (in pixels, in [-0.5, 0.5)) of sample (i, j) of pixel (x, y).
fn offset(seed: u64, n: u32, x: usize, y: usize, i: u32, j: u32) -> (f64, f64) {
    if n % 2 == 1 && i == n / 2 && j == n / 2 {
        return (0.0, 0.0);
    }
    let stratum = i64::from(j * n + i);
    let hx = hash3(seed, x as i64, y as i64, 2 * stratum);
    let hy = hash3(seed, x as i64, y as i64, 2 * stratum + 1);
    (
        (f64::from(i) + unit(hx)) / f64::from(n) - 0.5,
        (f64::from(j) + unit(hy)) / f64::from(n) - 0.5,
    )
}

/// Renders the view of camera `t_wc` (camera-to-world) with `n x n` samples per pixel.
pub(crate) fn render(
    world: &FrameScene<'_>,
    appearance: &Appearance<'_>,
    k: &Intrinsics,
    t_wc: &Se3,
    n: u32,
    jitter_seed: u64,
) -> Buffers {
    let (w, h) = (k.width as usize, k.height as usize);
    let nn = (n * n) as usize;
    let view = View {
        world,
        appearance,
        k,
        r_wc: *t_wc.rotation.matrix(),
        origin: t_wc.translation,
    };
    // Pass 1: every sample's colour (pixel-major, strata row-major) and the centre depths.
    let mut samples = vec![[0f32; 3]; w * h * nn];
    let mut depth_m = vec![0f32; w * h];
    samples
        .par_chunks_mut(w * nn)
        .zip(depth_m.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, (sample_row, depth_row))| {
            for x in 0..w {
                let mut depth = None;
                for j in 0..n {
                    for i in 0..n {
                        let (dx, dy) = offset(jitter_seed, n, x, y, i, j);
                        let (c, z) = view.sample(x as f64 + dx, y as f64 + dy);
                        if dx == 0.0 && dy == 0.0 {
                            depth = Some(z);
                        }
                        sample_row[x * nn + (j * n + i) as usize] = c;
                    }
                }
                depth_row[x] = match depth {
                    Some(z) => z,
                    None => view.sample(x as f64, y as f64).1,
                };
            }
        });
    // Pass 2: tent reconstruction over the 3 x 3 pixel neighbourhood.
    let mut rgb = vec![0u8; w * h * 3];
    rgb.par_chunks_mut(w * 3).enumerate().for_each(|(y, row)| {
        for x in 0..w {
            let mut acc = [0f64; 3];
            let mut wsum = 0f64;
            for py in y.saturating_sub(1)..(y + 2).min(h) {
                for px in x.saturating_sub(1)..(x + 2).min(w) {
                    for j in 0..n {
                        for i in 0..n {
                            let (ox, oy) = offset(jitter_seed, n, px, py, i, j);
                            let dx = (px as f64 + ox - x as f64).abs();
                            let dy = (py as f64 + oy - y as f64).abs();
                            let wt = (1.0 - dx).max(0.0) * (1.0 - dy).max(0.0);
                            if wt > 0.0 {
                                let c = samples[(py * w + px) * nn + (j * n + i) as usize];
                                for (a, ci) in acc.iter_mut().zip(c) {
                                    *a += wt * f64::from(ci);
                                }
                                wsum += wt;
                            }
                        }
                    }
                }
            }
            for (c, a) in acc.iter().enumerate() {
                row[3 * x + c] = ((a / wsum).clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
    });
    Buffers { rgb, depth_m }
}

/// Row-major mask of the pixels whose centre ray ends on a moving vehicle (the test of the
/// dynamic depth).
#[cfg(test)]
pub(crate) fn dynamic_mask(world: &FrameScene<'_>, k: &Intrinsics, t_wc: &Se3) -> Vec<bool> {
    let r_wc = *t_wc.rotation.matrix();
    let mut mask = Vec::with_capacity(k.width as usize * k.height as usize);
    for y in 0..k.height {
        for x in 0..k.width {
            let dc = Vector3::new(
                (f64::from(x) - k.cx) / k.fx,
                (f64::from(y) - k.cy) / k.fy,
                1.0,
            );
            let ray = Ray {
                origin: t_wc.translation,
                dir: r_wc * dc.normalize(),
            };
            mask.push(world.trace(&ray).is_some_and(|h| h.dynamic));
        }
    }
    mask
}

impl View<'_> {
    /// Colour of the ray through pixel coordinates (u, v), and its z-depth (+inf for sky).
    fn sample(&self, u: f64, v: f64) -> ([f32; 3], f32) {
        let k = self.k;
        // Camera-frame direction with unit z: the z-depth of a hit at distance t is t / |d|.
        let dc = Vector3::new((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0);
        let len = dc.norm();
        let dir = self.r_wc * (dc / len);
        let ray = Ray {
            origin: self.origin,
            dir,
        };
        let (c, z) = match self.world.trace(&ray) {
            None => (sky(&dir), f32::INFINITY),
            Some(hit) => {
                let hit = hit.surface;
                // One pixel's angular size is about 1 / (f |d|) radians off-axis; on the surface
                // it stretches by 1 / cos(incidence) in one direction: the geometric mean
                // (1 / sqrt) keeps far road detail without aliasing it.
                let cos = hit.normal.dot(&dir).abs().max(MIN_INCIDENCE_COS);
                let fw = hit.t / (k.fx.min(k.fy) * len) / cos.sqrt();
                (self.appearance.shade(&hit, fw), (hit.t / len) as f32)
            }
        };
        ([c[0] as f32, c[1] as f32, c[2] as f32], z)
    }
}
