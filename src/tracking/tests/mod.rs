//! Tracking on the synthetic street with a map from neighbouring frames' ground-truth depth: the
//! whole tracker on frames in the turn, on the slope and at a speed change; the refinement from a
//! perturbed start with both solvers; a finite-difference check of the L1 gradient the Adam
//! solver uses; the tracker's handling of bad input and of a failing prior.
//!
//! This module builds the shared fixtures (the street, its fitted maps, the prepared frames);
//! the scenarios live beside it: [`street`] (the tracker and both solvers on the street's turn,
//! slope and speed-change frames, the per-frame deadline), [`refinement`] (the gradient check,
//! an empty map, invalid configurations) and [`tracker_input`] (bad input, a failing prior).

use std::sync::OnceLock;
use std::time::Instant;

use nalgebra::{Vector3, Vector6};

use super::photometric::{LevelData, level_masks};
use super::*;
use crate::dataset::synthetic::{SyntheticConfig, SyntheticStreet};
use crate::gaussians::{Gaussian, GaussianMap, SceneScale};
use crate::geometry::{Se3, So3};
use crate::imgproc::ImageF32;
use crate::imgproc::frame::{FrameConfig, FramePreparer, PreparedFrame};
use crate::render::Rasterizer;
use crate::render::cpu::CpuRasterizer;

mod misleading_prior;
mod refinement;
mod street;
mod tracker_input;

/// A pointmap source that returns the same scripted pair every call (the tracker's input fixed
/// by hand: none at all, or correspondences that mislead).
struct Scripted(crate::pointmap::PairPointmap);

impl crate::pointmap::PointmapSource for Scripted {
    fn pair(
        &mut self,
        _a: &crate::pointmap::PointmapFrame<'_>,
        _b: &crate::pointmap::PointmapFrame<'_>,
    ) -> crate::Result<crate::pointmap::PairPointmap> {
        Ok(self.0.clone())
    }
    fn name(&self) -> &str {
        "scripted"
    }
}

const WIDTH: u32 = 320;
const HEIGHT: u32 = 192;
/// Back-projection grid stride, pixels.
const STRIDE: usize = 2;
/// Gaussian standard deviation as a fraction of the grid spacing's footprint at its depth.
const SIGMA_PER_SPACING: f64 = 0.5;
/// Initial opacity of every Gaussian (the full fit then adjusts it): high enough that the
/// render saturates between splat centres, so the PnP prior lifts at its default 0.95.
const OPACITY: f32 = 0.99;
/// Colour-fitting iterations and step (a warm start for the full fit).
const COLOUR_FIT_ITERATIONS: usize = 30;
const COLOUR_FIT_STEP: f32 = 0.25;
/// Iterations of the full photometric fit ([`fit_all`]), each one forward and backward per view.
const FULL_FIT_ITERATIONS: usize = 40;
/// Its Adam learning rates. Means in map units (median depth 1, where a pixel is about 1/190):
/// 2e-4 is about 0.04 px per step, at most 1.5 px over the fit: enough to move a splat to where
/// the views agree, too little to drift.
const FIT_LRS: crate::optim::GaussianLrs = crate::optim::GaussianLrs {
    means: 2e-4,
    rotations: 1e-3,
    log_scales: 5e-3,
    opacity_logits: 5e-2,
    colors: 5e-3,
};

/// A map from the ground-truth depth of the frames `views`, in units where the median depth of
/// `views[0]` is 1; returns it with that median depth (metres). `views[0]` is sampled on the
/// whole grid; every further view only where the map built so far renders with opacity < 0.5
/// from it (the gaps: disocclusions and the edges of the view), as mapping inserts. Then the
/// colours are fitted ([`fit_colours`]) and every parameter ([`fit_all`]) to all the views with
/// their true poses, as mapping does with its keyframes.
///
/// The full fit is what makes the map's photometric optimum the true pose. The splats as
/// initialised (round-ish surfels on a 2-px grid from the centre-ray depth, colours fitted
/// alone) do not reproduce the images: the tent-filtered, supersampled synthetic renders are not
/// a sum of such splats, and front-to-back compositing of overlapping splats shifts the render
/// towards nearer surfaces. Measured at frame `k` (never in the map), refining from the *true*
/// pose with exposure held at 0 the level-0 cost still falls towards a pose 0.1-0.33 % of the
/// median depth away (turn / slope / speed change: LM 2..0 ends 0.27 / 0.31 / 0.35 %, Adam 0.10 /
/// 0.33 / 0.27 %), and LM's closed-form exposure absorbs the contrast mismatch (gain exp(a) =
/// 0.74-0.97 where the truth is 1). After the full fit the cost at the true pose halves
/// (0.0123 / 0.0195 / 0.0181 -> 0.0070 / 0.0090 / 0.0086), the level-0 optimum lies within
/// 0.05 % of the truth, and refining from the truth ends 0.04 / 0.08 / 0.09 % away (LM 2..0) and
/// 0.02 / 0.06 / 0.06 % (Adam). Neither a pixel-centre mismatch (the synthetic renderer, the
/// rasterizer and `back_project` all put pixel `x`'s centre at `x`, the renderer's strata and
/// tent filter are symmetric about it) nor more colour-only iterations (100: unchanged) nor
/// opacity 0.99 alone (unchanged) explained the bias.
fn map_from_depths(street: &SyntheticStreet, views: &[usize]) -> (GaussianMap, f64) {
    let renders: Vec<_> = views
        .iter()
        .map(|&i| street.render(i).expect("render"))
        .collect();
    let mut finite: Vec<f32> = renders[0]
        .depth_m
        .iter()
        .copied()
        .filter(|d| d.is_finite())
        .collect();
    finite.sort_by(f32::total_cmp);
    let median = f64::from(finite[finite.len() / 2]);
    let k = street.intrinsics();
    let (w, h) = (WIDTH as usize, HEIGHT as usize);
    let opts = PhotometricConfig::default().render;
    let mut raster = CpuRasterizer::new();
    let mut map = GaussianMap::new();
    let mut images = Vec::new();
    let mut poses = Vec::new();
    for (v, (&i, frame)) in views.iter().zip(&renders).enumerate() {
        let rgb = ImageF32::from_rgb8(&frame.rgb);
        let t_wc = street.t_wc(i).expect("pose");
        let t_cw = scaled_t_cw(street, i, median);
        let coverage = if v == 0 {
            None
        } else {
            let out = raster
                .render(&map, &crate::render::Camera::new(t_cw, k), &opts)
                .expect("render");
            Some(out.opacity)
        };
        let mut gaussians = Vec::new();
        for y in (0..h).step_by(STRIDE) {
            for x in (0..w).step_by(STRIDE) {
                let d = f64::from(frame.depth_m[y * w + x]);
                if !d.is_finite() || coverage.as_ref().is_some_and(|o| o.get(x, y, 0) >= 0.5) {
                    continue;
                }
                let Some(p_w) = back_project(frame, &k, &t_wc, x, y) else {
                    continue;
                };
                let (rotation_wxyz, log_scale) = surfel(frame, &k, &t_wc, x, y, &p_w);
                let p_w = p_w / median;
                let log_scale = log_scale.map(|l| l - median.ln() as f32);
                gaussians.push(Gaussian {
                    mean: [p_w.x as f32, p_w.y as f32, p_w.z as f32],
                    rotation_wxyz,
                    log_scale,
                    opacity_logit: (OPACITY / (1.0 - OPACITY)).ln(),
                    color: [rgb.get(x, y, 0), rgb.get(x, y, 1), rgb.get(x, y, 2)],
                });
            }
        }
        map.extend_from_slice(&gaussians, v as u32).expect("map");
        images.push(rgb);
        poses.push(t_cw);
    }
    fit_colours(&mut map, &poses, &images, &k);
    fit_all(&mut map, &poses, &images, &k);
    (map, median)
}

/// The world point (metres) of pixel `(x, y)`'s ground-truth depth, if finite.
fn back_project(
    frame: &crate::dataset::synthetic::SyntheticFrame,
    k: &crate::geometry::Intrinsics,
    t_wc: &Se3,
    x: usize,
    y: usize,
) -> Option<Vector3<f64>> {
    let d = f64::from(*frame.depth_m.get(y * WIDTH as usize + x)?);
    d.is_finite().then(|| {
        t_wc.transform_point(&Vector3::new(
            (x as f64 - k.cx) / k.fx * d,
            (y as f64 - k.cy) / k.fy * d,
            d,
        ))
    })
}

/// A surfel covering the pixel's share of the surface: covariance
/// `s^2 (a a^T + b b^T) + (0.05 s min(|a|, |b|))^2 n n^T` with `a`, `b` the world steps to the
/// next sample right and down (`s = SIGMA_PER_SPACING`) and `n` their normal, so that a road seen
/// at a grazing angle renders as thin horizontal ellipses instead of round blobs smeared over the
/// rows above. Isotropic (the grid spacing's footprint) where a neighbour is missing or lies
/// across a depth discontinuity. Returns the quaternion and the log-scales, metres.
fn surfel(
    frame: &crate::dataset::synthetic::SyntheticFrame,
    k: &crate::geometry::Intrinsics,
    t_wc: &Se3,
    x: usize,
    y: usize,
    p: &Vector3<f64>,
) -> ([f32; 4], [f32; 3]) {
    let dist = (p - t_wc.translation).norm();
    let iso = (SIGMA_PER_SPACING * STRIDE as f64 * dist / k.fx).ln() as f32;
    let isotropic = ([1.0, 0.0, 0.0, 0.0], [iso; 3]);
    let step = |dx: usize, dy: usize| {
        let q = back_project(frame, k, t_wc, x + dx, y + dy)?;
        let dq = (q - t_wc.translation).norm();
        ((dq / dist - 1.0).abs() < 0.1).then_some((q - p) * SIGMA_PER_SPACING)
    };
    let (Some(a), Some(b)) = (step(STRIDE, 0), step(0, STRIDE)) else {
        return isotropic;
    };
    let n = a.cross(&b);
    if n.norm() < 1e-12 {
        return isotropic;
    }
    let n = n.normalize() * (0.05 * a.norm().min(b.norm()));
    let cov = a * a.transpose() + b * b.transpose() + n * n.transpose();
    let eig = cov.symmetric_eigen();
    let mut r = eig.eigenvectors;
    if r.determinant() < 0.0 {
        r.column_mut(2).neg_mut();
    }
    let Ok(rot) = So3::from_matrix(&r) else {
        return isotropic;
    };
    let q = rot.quaternion_wxyz().map(|v| v as f32);
    let ls = eig.eigenvalues.map(|e| (0.5 * e.max(1e-30).ln()) as f32);
    (q, [ls[0], ls[1], ls[2]])
}

/// Fits the colours (only) to the images they came from by Jacobi-like gradient steps on
/// `0.5 |render - image|^2` summed over the views: a cheap warm start for [`fit_all`] (colours
/// alone leave the map's optimum 0.1-0.33 % off the truth, see [`map_from_depths`]).
fn fit_colours(
    map: &mut GaussianMap,
    poses: &[Se3],
    images: &[ImageF32],
    k: &crate::geometry::Intrinsics,
) {
    use crate::render::{Camera, GradientRequest, Gradients, OutputGradients, RenderOutput};
    let lr = COLOUR_FIT_STEP / poses.len() as f32;
    let opts = PhotometricConfig::default().render;
    let mut raster = CpuRasterizer::new();
    let (w, h) = (k.width as usize, k.height as usize);
    let mut out = RenderOutput::new(w, h).expect("out");
    let mut up = ImageF32::zeros(w, h, 3).expect("up");
    let mut g = Gradients::default();
    let mut sum = vec![[0.0f32; 3]; map.len()];
    for _ in 0..COLOUR_FIT_ITERATIONS {
        sum.iter_mut().for_each(|s| *s = [0.0; 3]);
        for (t_cw, image) in poses.iter().zip(images) {
            raster
                .forward(map, &Camera::new(*t_cw, *k), &opts, &mut out)
                .expect("forward");
            for ((u, r), o) in up
                .data_mut()
                .iter_mut()
                .zip(out.color.data())
                .zip(image.data())
            {
                *u = r - o;
            }
            let upstream = OutputGradients {
                color: Some(&up),
                ..Default::default()
            };
            raster
                .backward(&upstream, GradientRequest::All, &mut g)
                .expect("backward");
            for (s, gc) in sum.iter_mut().zip(&g.colors) {
                for j in 0..3 {
                    s[j] += gc[j];
                }
            }
        }
        for (c, s) in map.colors.iter_mut().zip(&sum) {
            for j in 0..3 {
                c[j] = (c[j] - lr * s[j]).clamp(0.0, 1.5);
            }
        }
    }
}

/// A short photometric fit of every parameter (means, rotations, scales, opacities, colours) to
/// the views with their true poses: dense Adam on `0.5 |render - image|^2` summed over the views
/// (one step per pass over all of them), as mapping does with its keyframes.
fn fit_all(
    map: &mut GaussianMap,
    poses: &[Se3],
    images: &[ImageF32],
    k: &crate::geometry::Intrinsics,
) {
    use crate::optim::{AdamHyper, AdamMode, GaussianAdam, GaussianAdamConfig, GaussianGrads};
    use crate::render::{Camera, GradientRequest, Gradients, OutputGradients, RenderOutput};
    let mut adam = GaussianAdam::new(
        GaussianAdamConfig {
            lrs: FIT_LRS,
            hyper: AdamHyper::GAUSSIANS,
            mode: AdamMode::Dense,
        },
        map.len(),
    )
    .expect("adam");
    let opts = PhotometricConfig::default().render;
    let mut raster = CpuRasterizer::new();
    let (w, h) = (k.width as usize, k.height as usize);
    let mut out = RenderOutput::new(w, h).expect("out");
    let mut up = ImageF32::zeros(w, h, 3).expect("up");
    let mut g = Gradients::default();
    let n = map.len();
    let mut acc: [Vec<f32>; 5] = [
        vec![0.0; 3 * n],
        vec![0.0; 4 * n],
        vec![0.0; 3 * n],
        vec![0.0; n],
        vec![0.0; 3 * n],
    ];
    for _ in 0..FULL_FIT_ITERATIONS {
        acc.iter_mut().for_each(|a| a.fill(0.0));
        for (t_cw, image) in poses.iter().zip(images) {
            raster
                .forward(map, &Camera::new(*t_cw, *k), &opts, &mut out)
                .expect("forward");
            for ((u, r), o) in up
                .data_mut()
                .iter_mut()
                .zip(out.color.data())
                .zip(image.data())
            {
                *u = r - o;
            }
            let upstream = OutputGradients {
                color: Some(&up),
                ..Default::default()
            };
            raster
                .backward(&upstream, GradientRequest::All, &mut g)
                .expect("backward");
            let parts: [&[f32]; 5] = [
                g.means.as_flattened(),
                g.rotations.as_flattened(),
                g.log_scales.as_flattened(),
                &g.opacity_logits,
                g.colors.as_flattened(),
            ];
            for (a, p) in acc.iter_mut().zip(parts) {
                a.iter_mut().zip(p).for_each(|(a, p)| *a += p);
            }
        }
        let grads = GaussianGrads {
            means: &acc[0],
            rotations: &acc[1],
            log_scales: &acc[2],
            opacity_logits: &acc[3],
            colors: &acc[4],
        };
        adam.step(map, &grads, &[]).expect("step");
    }
}

fn scaled_t_cw(street: &SyntheticStreet, i: usize, median: f64) -> Se3 {
    let t = street.t_cw(i).expect("pose");
    Se3::new(t.rotation, t.translation / median)
}

fn prepare(street: &SyntheticStreet, i: usize, levels: usize) -> PreparedFrame {
    let cfg = FrameConfig {
        pyramid_levels: levels,
        ..FrameConfig::default()
    };
    let preparer = FramePreparer::new(&street.intrinsics(), None, &cfg).expect("preparer");
    preparer
        .prepare(&street.render(i).expect("render").rgb)
        .expect("prepare")
}

fn errors(t: &Se3, truth: &Se3) -> (f64, f64) {
    let trans = (t.camera_centre() - truth.camera_centre()).norm();
    let rot = (t.rotation * truth.rotation.inverse()).angle().to_degrees();
    (trans, rot)
}

fn street(frames: usize) -> SyntheticStreet {
    SyntheticStreet::new(SyntheticConfig {
        width: WIDTH,
        height: HEIGHT,
        frames,
        ..SyntheticConfig::default()
    })
    .expect("street")
}

/// The frames in 5..60 with the sharpest turn, the steepest grade change and the largest speed
/// change, named.
fn interesting_frames(street: &SyntheticStreet) -> Vec<(&'static str, usize)> {
    let states: Vec<_> = (0..street.len())
        .map(|i| street.road_state(i).expect("state"))
        .collect();
    let pick = |f: &dyn Fn(usize) -> f64| {
        (5..60usize)
            .max_by(|&a, &b| f(a).total_cmp(&f(b)))
            .expect("frames")
    };
    let turn = pick(&|i| states[i].curvature_per_m.abs());
    let slope = pick(&|i| states[i].pitch_rate_per_m.abs());
    let speed = pick(&|i| (states[i + 1].speed_mps - states[i - 1].speed_mps).abs());
    vec![("turn", turn), ("slope", slope), ("speed change", speed)]
}

/// One test frame of the street with its map (built once, shared by the tests).
struct Scene {
    name: &'static str,
    /// The tracked frame `k` (the map is built from `k-2, k-1, k+1, k+2`, never `k`).
    k: usize,
    map: GaussianMap,
    /// Median depth of frame `k-1`, metres (1 map unit).
    median: f64,
}

const STREET_FRAMES: usize = 62;

fn scenes() -> &'static (SyntheticStreet, Vec<Scene>) {
    static SCENES: OnceLock<(SyntheticStreet, Vec<Scene>)> = OnceLock::new();
    SCENES.get_or_init(|| {
        let street = street(STREET_FRAMES);
        let scenes = interesting_frames(&street)
            .into_iter()
            .map(|(name, k)| {
                let (map, median) = map_from_depths(&street, &[k - 1, k - 2, k + 1, k + 2]);
                Scene {
                    name,
                    k,
                    map,
                    median,
                }
            })
            .collect();
        (street, scenes)
    })
}

fn describe(street: &SyntheticStreet, scene: &Scene) -> String {
    let s = street.road_state(scene.k).expect("state");
    format!(
        "{} (frame {}: curvature {:.4}/m, pitch rate {:.5}/m, speed {:.2} -> {:.2} m/s; median \
         depth {:.2} m, {} Gaussians)",
        scene.name,
        scene.k,
        s.curvature_per_m,
        s.pitch_rate_per_m,
        street.road_state(scene.k - 1).expect("state").speed_mps,
        s.speed_mps,
        scene.median,
        scene.map.len()
    )
}

/// The geometric front end with corners on a finer grid than its KITTI-sized default (these
/// images are 320x192).
fn geometric_config() -> crate::pointmap::GeometricConfig {
    let mut c = crate::pointmap::GeometricConfig::default();
    c.corners.cell_size = 10;
    c.corners.min_distance = 4.0;
    c
}
fn textured_frame(w: usize, h: usize) -> PreparedFrame {
    let mut img = ImageF32::zeros(w, h, 3).expect("image");
    for c in 0..3 {
        for y in 0..h {
            for x in 0..w {
                let v = 0.5 + 0.4 * ((x as f32 * 0.7 + c as f32).sin() * (y as f32 * 0.45).cos());
                img.set(x, y, c, v);
            }
        }
    }
    let k = crate::geometry::Intrinsics::new(30.0, 30.0, 15.5, 11.5, w as u32, h as u32)
        .expect("intrinsics");
    let cfg = FrameConfig {
        pyramid_levels: 2,
        ..FrameConfig::default()
    };
    FramePreparer::new(&k, None, &cfg)
        .expect("preparer")
        .prepare_image(img)
        .expect("prepare")
}
