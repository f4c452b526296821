//! Tests of the CPU rasterizer: closed forms, finite-difference gradient checks (f64), f32/f64
//! parity and determinism, optimisation recoveries, bad input.
//!
//! Shared here: a seeded RNG, an `f64` Gaussian map, random scenes, and the "structure" of a
//! forward (every discrete decision it took) used to reject finite differences that straddle a
//! discontinuity.

mod bad_input;
mod binning;
mod closed_form;
mod counters;
mod gradcheck;
mod kernel;
mod optimise;
mod parity;
mod reference;

use nalgebra::Vector3;

use super::Request;
use super::binning::key_index;
use super::composite::{Rule, TileEntry, eval};
use super::source::{GaussianParams, GaussianSource};
use super::{Engine, Planes, UpstreamPlanes};
use crate::gaussians::GaussianMap;
use crate::geometry::{Intrinsics, Se3, So3};
use crate::render::{Camera, Gradients, RenderOptions, TILE_SIZE};
use crate::rng::SplitMix64;

/// The render tests' generator: [`SplitMix64`] seeded with `seed ^ GAMMA`, with the floored
/// Box-Muller form as its normal deviate (the streams the tests' thresholds were set on).
pub(crate) struct Rng(SplitMix64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(SplitMix64::from_seed_xor_gamma(seed))
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        self.0.uniform()
    }
    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        self.0.range(lo, hi)
    }
    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        self.0.normal_floored()
    }
}

/// An `f64` Gaussian map (the tests' finite-difference source).
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct MapF64 {
    pub means: Vec<[f64; 3]>,
    pub rotations: Vec<[f64; 4]>,
    pub log_scales: Vec<[f64; 3]>,
    pub opacity_logits: Vec<f64>,
    pub colors: Vec<[f64; 3]>,
}

impl MapF64 {
    pub fn push(&mut self, p: GaussianParams<f64>) {
        self.means.push(p.mean);
        self.rotations.push(p.rotation);
        self.log_scales.push(p.log_scale);
        self.opacity_logits.push(p.opacity_logit);
        self.colors.push(p.color);
    }

    /// The `f32` map with these parameters rounded.
    pub fn to_f32(&self) -> GaussianMap {
        let f = |v: f64| v as f32;
        GaussianMap {
            means: self.means.iter().map(|m| m.map(f)).collect(),
            rotations: self.rotations.iter().map(|m| m.map(f)).collect(),
            log_scales: self.log_scales.iter().map(|m| m.map(f)).collect(),
            opacity_logits: self.opacity_logits.iter().map(|&v| f(v)).collect(),
            colors: self.colors.iter().map(|m| m.map(f)).collect(),
            created_by_keyframe: vec![0; self.means.len()],
            observation_count: vec![0; self.means.len()],
        }
    }

    /// The `f64` map of an `f32` map (exact).
    pub fn from_f32(map: &GaussianMap) -> Self {
        let mut out = Self::default();
        for i in 0..map.len() {
            out.push(GaussianSource::<f64>::params(map, i));
        }
        out
    }

    /// Mutable access to parameter `k` of Gaussian `i`, in the order mean(3), rotation(4),
    /// log-scale(3), opacity logit(1), colour(3).
    pub fn param_mut(&mut self, i: usize, k: usize) -> &mut f64 {
        match k {
            0..=2 => &mut self.means[i][k],
            3..=6 => &mut self.rotations[i][k - 3],
            7..=9 => &mut self.log_scales[i][k - 7],
            10 => &mut self.opacity_logits[i],
            _ => &mut self.colors[i][k - 11],
        }
    }
}

/// Number of parameters per Gaussian in [`MapF64::param_mut`] order.
pub(crate) const PARAMS_PER_GAUSSIAN: usize = 14;

impl GaussianSource<f64> for MapF64 {
    fn len(&self) -> usize {
        self.means.len()
    }
    fn params(&self, i: usize) -> GaussianParams<f64> {
        GaussianParams {
            mean: self.means[i],
            rotation: self.rotations[i],
            log_scale: self.log_scales[i],
            opacity_logit: self.opacity_logits[i],
            color: self.colors[i],
        }
    }
}

/// A pinhole camera of `w x h` with focal `f` and principal point `(cx, cy)`.
pub(crate) fn camera(t_cw: Se3, f: f64, cx: f64, cy: f64, w: u32, h: u32) -> Camera {
    Camera::new(
        t_cw,
        Intrinsics::new(f, f, cx, cy, w, h).expect("valid test intrinsics"),
    )
}

/// A random unit-ish quaternion scaled by a random norm in [0.5, 2] (the map stores it raw).
pub(crate) fn random_quaternion(rng: &mut Rng) -> [f64; 4] {
    let q = [rng.normal(), rng.normal(), rng.normal(), rng.normal()];
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-9);
    let s = rng.range(0.5, 2.0) / n;
    q.map(|v| v * s)
}

/// A Gaussian whose mean is at camera-frame point `p_c` for pose `t_cw`.
pub(crate) fn gaussian_at(
    t_cw: &Se3,
    p_c: Vector3<f64>,
    rotation: [f64; 4],
    log_scale: [f64; 3],
    opacity_logit: f64,
    color: [f64; 3],
) -> GaussianParams<f64> {
    let p_w = t_cw.inverse().transform_point(&p_c);
    GaussianParams {
        mean: [p_w.x, p_w.y, p_w.z],
        rotation,
        log_scale,
        opacity_logit,
        color,
    }
}

/// A random pose: rotation up to ~0.3 rad, translation up to ~0.3.
pub(crate) fn random_pose(rng: &mut Rng) -> Se3 {
    let w = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.15;
    let t = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.15;
    Se3::new(So3::exp(&w), t)
}

/// The result of an `f64` forward in plain vectors.
pub(crate) struct Frame64 {
    pub color: Vec<f64>,
    pub depth: Vec<f64>,
    pub opacity: Vec<f64>,
}

/// Runs an `f64` forward.
pub(crate) fn forward64(
    engine: &mut Engine<f64>,
    map: &MapF64,
    cam: &Camera,
    opts: &RenderOptions,
) -> Frame64 {
    let n = cam.width() * cam.height();
    let mut f = Frame64 {
        color: vec![0.0; 3 * n],
        depth: vec![0.0; n],
        opacity: vec![0.0; n],
    };
    engine
        .forward(
            map,
            cam,
            opts,
            Planes {
                color: &mut f.color,
                depth: &mut f.depth,
                opacity: &mut f.opacity,
            },
        )
        .expect("test forward");
    f
}

/// A random linear functional of the outputs: `L = <wc, C> + <wd, D> + <wo, O>`.
pub(crate) struct LinearLoss {
    pub color: Vec<f64>,
    pub depth: Vec<f64>,
    pub opacity: Vec<f64>,
}

impl LinearLoss {
    pub fn random(rng: &mut Rng, npix: usize) -> Self {
        Self {
            color: (0..3 * npix).map(|_| rng.range(-1.0, 1.0)).collect(),
            depth: (0..npix).map(|_| rng.range(-0.3, 0.3)).collect(),
            opacity: (0..npix).map(|_| rng.range(-1.0, 1.0)).collect(),
        }
    }

    pub fn eval(&self, f: &Frame64) -> f64 {
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        dot(&self.color, &f.color) + dot(&self.depth, &f.depth) + dot(&self.opacity, &f.opacity)
    }

    pub fn upstream(&self) -> UpstreamPlanes<'_, f64> {
        UpstreamPlanes {
            color: Some(&self.color),
            depth: Some(&self.depth),
            opacity: Some(&self.opacity),
        }
    }
}

/// Runs an `f64` backward.
pub(crate) fn backward64(
    engine: &mut Engine<f64>,
    loss: &LinearLoss,
    request: Request<'_, f64>,
) -> Gradients<f64> {
    let mut g = Gradients::default();
    engine
        .backward(loss.upstream(), request, &mut g)
        .expect("test backward");
    g
}

impl<F: super::float::Float> Engine<F> {
    /// Every discrete decision of the latest forward: per Gaussian its status, tile rectangle
    /// and clamp flags; per tile its sorted list; per pixel its contributor count and, for each
    /// entry up to it, whether the entry was skipped, clamped or composited. Two forwards with
    /// equal structure are the same smooth function of the parameters in between (for the
    /// small steps of a finite difference).
    pub(crate) fn structure(&self) -> Vec<u64> {
        let mut s = Vec::new();
        for i in 0..self.status.len() {
            let r = self.rects[i];
            s.push(u64::from(self.status[i]));
            s.push(
                u64::from(r.x0)
                    | u64::from(r.x1) << 16
                    | u64::from(r.y0) << 32
                    | u64::from(r.y1) << 48,
            );
            if self.status[i] == super::VISIBLE {
                s.push(u64::from(self.geom[i].flags));
            }
        }
        let Some(cam) = self.cam else { return s };
        let rule = Rule::<F>::new();
        let tile = TILE_SIZE as usize;
        for band in &self.bands {
            for tx in 0..band.tiles() {
                let range = band.tile_range(tx);
                let entries: Vec<TileEntry<F>> = band.keys[range.clone()]
                    .iter()
                    .map(|&k| TileEntry::new(&self.raster[key_index(k)]))
                    .collect();
                s.extend(band.keys[range].iter().map(|&k| key_index(k) as u64));
                let (yb, xb) = (band.row * tile, tx * tile);
                let (ye, xe) = ((yb + tile).min(cam.height), (xb + tile).min(cam.width));
                let windows: Vec<[usize; 4]> =
                    entries.iter().map(|e| e.window(xb, xe, yb, ye)).collect();
                for py in yb..ye {
                    for px in xb..xe {
                        let n = self.n_contrib[py * cam.width + px] as usize;
                        s.push(n as u64);
                        let (pxf, pyf) = (F::from_f64(px as f64), F::from_f64(py as f64));
                        // One more than the contributors: the entry that stopped compositing.
                        for (e, w) in entries.iter().zip(&windows).take(n + 1) {
                            let inside = (w[0]..w[1]).contains(&px) && (w[2]..w[3]).contains(&py);
                            s.push(match eval(&rule, e, pxf, pyf).filter(|_| inside) {
                                None => 0,
                                Some((_, true)) => 1,
                                Some((_, false)) => 2,
                            });
                        }
                    }
                }
            }
        }
        s
    }
}

/// A random gradient-check scene: 48x40 pixels (3x3 tiles), ~20 Gaussians with anisotropic
/// random rotations (unnormalised quaternions), overlapping, some across the image border, plus
/// the special cases: one just in front of the near plane, one whose tangent is clamped in `J`,
/// one with a clamped (negative) colour channel, one opaque enough for the 0.99 alpha clamp.
pub(crate) struct Scene {
    pub map: MapF64,
    pub cam: Camera,
    pub opts: RenderOptions,
}

/// Index of the special Gaussians in a [`Scene`]'s map.
pub(crate) const NEAR_GAUSSIAN: usize = 0;
pub(crate) const FOV_CLAMPED_GAUSSIAN: usize = 1;
pub(crate) const COLOR_CLAMPED_GAUSSIAN: usize = 2;
pub(crate) const OPAQUE_GAUSSIAN: usize = 3;

pub(crate) fn random_scene(seed: u64) -> Scene {
    let mut rng = Rng::new(seed);
    let (w, h) = (48u32, 40u32);
    let f = rng.range(36.0, 44.0);
    let (cx, cy) = (rng.range(22.0, 26.0), rng.range(18.0, 22.0));
    let t_cw = random_pose(&mut rng);
    let cam = camera(t_cw, f, cx, cy, w, h);
    let opts = RenderOptions {
        background: [
            rng.uniform() as f32,
            rng.uniform() as f32,
            rng.uniform() as f32,
        ],
        near: 0.2,
        fov_clamp_margin: Some(0.3),
    };
    let mut map = MapF64::default();
    let add =
        |map: &mut MapF64, rng: &mut Rng, u: f64, v: f64, z: f64, sigma_px: f64, logit: f64| {
            let p_c = Vector3::new((u - cx) * z / f, (v - cy) * z / f, z);
            let s = sigma_px * z / f;
            let log_scale = [0; 3].map(|_| (s * rng.range(0.6, 1.6)).ln());
            let color = [0; 3].map(|_| rng.range(0.05, 0.95));
            let q = random_quaternion(rng);
            map.push(gaussian_at(&t_cw, p_c, q, log_scale, logit, color));
        };
    // NEAR_GAUSSIAN: 0.06 in front of the near plane.
    add(&mut map, &mut rng, 20.4, 17.7, 0.26, 3.0, 0.5);
    // FOV_CLAMPED_GAUSSIAN: x/z beyond the clamp limit (1.3 x the half-width), large enough to
    // reach into the image.
    let lim = (f64::from(w) - 0.5 - cx) / f + 0.3 * f64::from(w) / (2.0 * f);
    add(
        &mut map,
        &mut rng,
        f * (lim + 0.12) + cx,
        20.3,
        2.0,
        9.0,
        1.5,
    );
    // COLOR_CLAMPED_GAUSSIAN and OPAQUE_GAUSSIAN, then the rest. (Special positions are off
    // the pixel grid: a mean on a pixel centre with an integer radius puts its tile rectangle
    // exactly on a tile boundary, a discontinuity.)
    add(&mut map, &mut rng, 30.45, 12.3, 3.0, 3.0, 1.0);
    map.colors[COLOR_CLAMPED_GAUSSIAN][1] = -0.3;
    // 0.25 px from a pixel centre: o G > 0.99 there for any of its sigmas (>= 2.4 px).
    add(&mut map, &mut rng, 12.2, 28.15, 2.5, 4.0, 9.0);
    for _ in 0..16 {
        let u = rng.range(-6.0, f64::from(w) + 6.0);
        let v = rng.range(-6.0, f64::from(h) + 6.0);
        let z = rng.range(1.5, 5.0);
        let sigma = rng.range(1.0, 5.0);
        let logit = rng.range(-1.5, 2.5);
        add(&mut map, &mut rng, u, v, z, sigma, logit);
    }
    Scene { map, cam, opts }
}
