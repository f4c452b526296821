//! Tracking on the synthetic street with a map from neighbouring frames' ground-truth depth: the
//! whole tracker on frames in the turn, on the slope and at a speed change; the refinement from a
//! perturbed start with both solvers; a finite-difference check of the L1 gradient the Adam
//! solver uses; the tracker's handling of bad input and of a failing prior.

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
    let trans = (gate::centre(t) - gate::centre(truth)).norm();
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

/// Issue 5: frames inside the turn, on the slope and at a speed change are tracked to within
/// 0.2 % of the median depth and 0.2 degrees with the map PnP prior on and the constant-velocity
/// fallback off (the tracker is seeded at `k-1` with its true pose, the geometric front end
/// supplies the correspondences).
#[test]
fn the_tracker_tracks_turn_slope_and_speed_change_frames() {
    let (street, scenes) = scenes();
    let mut failures: Vec<String> = Vec::new();
    for scene in scenes {
        eprintln!("{}", describe(street, scene));
        let k = scene.k;
        let truth = scaled_t_cw(street, k, scene.median);
        let config = TrackerConfig {
            motion_fallback: false,
            ..TrackerConfig::default()
        };
        // The prior lifts at the default (the issue's) min_opacity 0.95: the fitted map saturates
        // between splat centres (39-68 points lift). The map as it was before the full fit
        // (opacity 0.95, colours only) saturated to 0.84-0.9 there and needed 0.8.
        assert_eq!(config.prior.min_opacity, 0.95);
        let mut tracker = Tracker::new(config).expect("tracker");
        tracker
            .seed(
                &prepare(street, k - 1, 3),
                (k - 1) as u64,
                street.timestamp(k - 1).expect("ts"),
                scaled_t_cw(street, k - 1, scene.median),
            )
            .expect("seed");
        let mut source = crate::pointmap::Geometric::new(geometric_config()).expect("source");
        let mut raster = CpuRasterizer::new();
        let out = tracker
            .track(
                &prepare(street, k, 3),
                k as u64,
                street.timestamp(k).expect("ts"),
                &scene.map,
                &mut raster,
                &mut source,
                None,
            )
            .expect("track");
        let (pt, pr) = errors(&out.prior_t_cw, &truth);
        let (et, er) = errors(&out.t_cw, &truth);
        let pnp = out.pnp.as_ref();
        let t = &out.timings;
        eprintln!(
            "  prior {:?}: {:.3}% / {pr:.3} deg ({} correspondences, {} lifted, {:?} inliers, dropped {:?}); \
             tracked {:?}: {:.3}% / {er:.3} deg; median depth {:?}; {:.2} s (front end {:.3}, \
             prior render {:.3}, pnp {:.3}, refine {:.2} {:?})",
            out.prior_source,
            100.0 * pt,
            out.pointmap.as_ref().map_or(0, |p| p.correspondences.len()),
            out.lifted.as_ref().map_or(0, |l| l.points_w.len()),
            pnp.map(|p| p.num_inliers),
            out.lifted.as_ref().map(|l| (
                l.rejected_confidence,
                l.rejected_outside,
                l.rejected_opacity,
                l.rejected_discontinuity
            )),
            out.state,
            100.0 * et,
            out.median_depth,
            t.total_s,
            t.front_end_s,
            t.prior_render_s,
            t.pnp_s,
            t.refine_s,
            t.refine_levels_s
        );
        if out.prior_source != PriorSource::MapPnp {
            failures.push(format!("{}: prior {:?}", scene.name, out.prior_source));
        }
        // Weak is allowed: when the refinement cannot lower the cost below the PnP prior's (the
        // coarse levels move off an already accurate prior), the gate keeps the prior.
        if out.state == TrackingState::Lost {
            failures.push(format!(
                "{}: state {:?} ({:?})",
                scene.name, out.state, out.gate
            ));
        }
        // The 0.2 % / 0.2 deg. Achieved (seed 0), turn / slope / speed change: PnP
        // prior 0.39 / 0.39 / 0.61 % (0.09 / 0.09 / 0.16 deg), tracked 0.042 / 0.083 / 0.092 %
        // (0.038 / 0.033 / 0.058 deg). With the map before the full fit (colours only, see
        // `map_from_depths`) the tracked error was 0.14 / 0.31 / 0.35 %, the map's own bias.
        if !(et < 0.002 && er < 0.2) {
            failures.push(format!(
                "{}: {:.3}% / {er:.3} deg is not within 0.2% / 0.2 deg",
                scene.name,
                100.0 * et
            ));
        }
        if out.touched.len() != scene.map.len() || !out.touched.iter().any(|&c| c > 0) {
            failures.push(format!("{}: no touched counts", scene.name));
        }
        // The median rendered depth of a map normalised to frame k-1's median depth.
        if !out.median_depth.is_some_and(|d| (0.7..1.3).contains(&d)) {
            failures.push(format!(
                "{}: median depth {:?}",
                scene.name, out.median_depth
            ));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// Issue 5: from a start perturbed by 2 % of the median depth and 2 degrees, both solvers
/// converge back. The gate's trust region (2 degrees around the prior) rejects such a large
/// correction by design, so the refinement is tested here and the gate in `gate.rs`.
#[test]
fn both_solvers_converge_back_from_a_perturbed_start_on_the_synthetic_street() {
    let (street, scenes) = scenes();
    let dir = Vector3::new(0.6, -0.48, 0.64).normalize();
    let axis = Vector3::new(-0.3, 0.8, 0.52).normalize();
    let mut failures: Vec<String> = Vec::new();
    for scene in scenes {
        let k = scene.k;
        let truth = scaled_t_cw(street, k, scene.median);
        let frame = prepare(street, k, 3);
        // 2 % of the median depth (1 in these units) and 2 degrees.
        let r0 = So3::exp(&(axis * 2f64.to_radians())) * truth.rotation;
        let c0 = gate::centre(&truth) + dir * 0.02;
        let prior = Se3::new(r0, -(r0.act(&c0)));
        let (pt, pr) = errors(&prior, &truth);
        eprintln!(
            "{}: prior error {:.3}% / {pr:.3} deg",
            describe(street, scene),
            100.0 * pt
        );
        let scale = SceneScale::monocular();
        let cases = [
            ("adam, level 0", PhotometricConfig::reference(&scale)),
            ("LM, levels 2..0", PhotometricConfig::gauss_newton(&scale)),
        ];
        // The cost at the true pose (full resolution, closed-form exposure): where a solver
        // ends below it, the map's optimum is not at the truth.
        let mut at_truth = PhotometricConfig::gauss_newton(&scale);
        at_truth.coarsest_level = 0;
        at_truth.lm.max_iterations = 0;
        let truth_cost = refine(
            &scene.map,
            &truth,
            &frame,
            &mut CpuRasterizer::new(),
            &at_truth,
        )
        .expect("refine")
        .final_cost;
        eprintln!("  cost at the true pose {truth_cost:.5}");
        for (label, cfg) in cases {
            let mut raster = CpuRasterizer::new();
            let started = Instant::now();
            let res = refine(&scene.map, &prior, &frame, &mut raster, &cfg).expect("refine");
            let secs = started.elapsed().as_secs_f64();
            let (et, er) = errors(&res.t_cw, &truth);
            let forwards: usize = res.levels.iter().map(|l| l.forwards).sum();
            eprintln!(
                "  {label}: error {:.3}% / {er:.3} deg; cost {:.5} -> {:.5}, exposure ({:.4}, \
                 {:.4}), {} iterations, {forwards} forwards, coverage {:.2}, {secs:.2} s",
                100.0 * et,
                res.initial_cost,
                res.final_cost,
                res.exposure.0,
                res.exposure.1,
                res.iterations,
                res.coverage
            );
            if res.final_cost.is_nan() || res.final_cost >= res.initial_cost {
                failures.push(format!("{} {label}: cost did not drop", scene.name));
            }
            // The 0.2 % / 0.2 deg. Achieved (seed 0), turn / slope / speed change: Adam
            // 0.045 / 0.059 / 0.070 % (0.015 / 0.016 / 0.034 deg), LM 0.034 / 0.083 / 0.092 %
            // (0.035 / 0.033 / 0.058 deg). With the map before the full fit (colours only): Adam
            // 0.09 / 0.35 / 0.26 %, LM 0.29-0.31 %, and Adam ended well below the cost at the true
            // pose (0.0193 vs 0.0195 on the slope: the map's optimum was off the truth). Adam
            // still ends slightly below it (0.0089 vs 0.0090): that cost uses LM's closed-form
            // (least-squares) exposure, not the L1-optimal one Adam fits, so it is no longer a
            // sign of a biased optimum.
            if !(et < 0.002 && er < 0.2) {
                failures.push(format!(
                    "{} {label}: {:.3}% / {er:.3} deg is not within 0.2% / 0.2 deg",
                    scene.name,
                    100.0 * et
                ));
            }
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
fn the_l1_gradient_matches_finite_differences() {
    let street = street(12);
    let (map, median) = map_from_depths(&street, &[9]);
    let truth = scaled_t_cw(&street, 10, median);
    let frame = prepare(&street, 10, 2);
    // A generic point off the optimum: a small pose offset and exposure (0.05, 0.02).
    let start = truth.left_update(&Vector6::new(0.004, -0.003, 0.005, 0.002, -0.003, 0.001));
    let (a, b) = (0.05, 0.02);
    let masks = level_masks(&frame, 2).expect("masks");
    let level = frame.level(1).expect("level");
    let mut data = LevelData::new(&level.image, level.intrinsics, masks[1].clone()).expect("data");
    let mut raster = CpuRasterizer::new();
    let opts = PhotometricConfig::default().render;
    data.render(&mut raster, &map, &start, &opts)
        .expect("forward");
    let grad = data.l1_gradient(&mut raster, a, b).expect("gradient");
    let mut cost_at = |t: &Se3, a: f64, b: f64| {
        data.render(&mut raster, &map, t, &opts).expect("forward");
        data.cost(a, b)
    };
    // The rasterizer's gradient is exact for a piecewise-smooth forward; the forward's cut-offs
    // (the 3-sigma footprint, alpha < 1/255, early termination) add small jumps that a
    // difference sees and no derivative does, worth a few per cent here. So each component is
    // held to 8 % (plus 1 % of the norm) and the whole vector's direction to cos > 0.995.
    let mut fd = Vector6::zeros();
    for j in 0..6 {
        let h = 2e-4;
        let mut e = Vector6::zeros();
        e[j] = h;
        fd[j] = (cost_at(&start.left_update(&e), a, b) - cost_at(&start.left_update(&-e), a, b))
            / (2.0 * h);
        eprintln!(
            "dL/dtau[{j}]: analytic {:.5e}, central difference {:.5e}",
            grad[j], fd[j]
        );
    }
    let analytic = Vector6::from_column_slice(&grad[..6]);
    for j in 0..6 {
        assert!(
            (grad[j] - fd[j]).abs() <= 0.08 * fd[j].abs() + 0.01 * fd.norm(),
            "tau[{j}]: {} vs {}",
            grad[j],
            fd[j]
        );
    }
    let cos = analytic.dot(&fd) / (analytic.norm() * fd.norm());
    assert!(cos > 0.995, "direction cosine {cos}");
    let h = 1e-4;
    let fa = (cost_at(&start, a + h, b) - cost_at(&start, a - h, b)) / (2.0 * h);
    let fb = (cost_at(&start, a, b + h) - cost_at(&start, a, b - h)) / (2.0 * h);
    eprintln!(
        "dL/da {:.5e} vs {fa:.5e}; dL/db {:.5e} vs {fb:.5e}",
        grad[6], grad[7]
    );
    assert!((grad[6] - fa).abs() <= 0.02 * fa.abs() + 1e-6);
    assert!((grad[7] - fb).abs() <= 0.02 * fb.abs() + 1e-6);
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

#[test]
fn an_empty_map_returns_the_prior_and_the_gate_calls_it_lost() {
    let frame = textured_frame(32, 24);
    let prior = Se3::new(
        So3::exp(&Vector3::new(0.1, 0.0, 0.0)),
        Vector3::new(0.0, 0.0, 1.0),
    );
    let map = GaussianMap::new();
    for cfg in [
        PhotometricConfig::default(),
        PhotometricConfig::gauss_newton(&SceneScale::monocular()),
    ] {
        let res = refine(&map, &prior, &frame, &mut CpuRasterizer::new(), &cfg).expect("refine");
        assert_eq!(res.coverage, 0.0);
        assert_eq!(res.final_cost, 0.0);
        let d = gate(&prior, &prior, &res, &GateConfig::default());
        assert_eq!(d.state, TrackingState::Lost);
        assert_eq!(d.t_cw, prior);
    }
}

#[test]
fn invalid_configurations_are_errors() {
    let frame = textured_frame(32, 24);
    let map = GaussianMap::new();
    let mut bad = PhotometricConfig::default();
    bad.adam.lr_rho = -1.0;
    assert!(
        refine(
            &map,
            &Se3::identity(),
            &frame,
            &mut CpuRasterizer::new(),
            &bad
        )
        .is_err()
    );
    let mut bad = PhotometricConfig::default();
    bad.lm.huber_delta = Some(0.0);
    assert!(bad.validate().is_err());
    let mut bad = PhotometricConfig::default();
    bad.render.near = f32::NAN;
    assert!(bad.validate().is_err());
    // More levels than the frame has are clamped, not an error.
    let deep = PhotometricConfig {
        coarsest_level: 7,
        ..PhotometricConfig::default()
    };
    let res = refine(
        &map,
        &Se3::identity(),
        &frame,
        &mut CpuRasterizer::new(),
        &deep,
    )
    .expect("clamped");
    assert_eq!(res.levels.len(), 2);
}

/// A source that returns the same scripted pair every call.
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

fn ts(ms: i64) -> crate::Timestamp {
    crate::Timestamp::from_nanos(ms * 1_000_000)
}

#[test]
fn bad_input_is_an_error_and_leaves_the_tracker_unchanged() {
    let frame = textured_frame(32, 24);
    let other_size = textured_frame(34, 24);
    let map = GaussianMap::new();
    let mut raster = CpuRasterizer::new();
    let mut source = Scripted(Default::default());
    let config = TrackerConfig {
        prior_mode: PriorMode::MotionOnly,
        ..TrackerConfig::default()
    };
    let mut tracker = Tracker::new(config).expect("tracker");
    // Not seeded.
    assert!(matches!(
        tracker.track(&frame, 1, ts(100), &map, &mut raster, &mut source, None),
        Err(crate::Error::InvalidState(_))
    ));
    let seed = Se3::new(So3::identity(), Vector3::new(0.0, 0.0, 1.0));
    tracker.seed(&frame, 0, ts(100), seed).expect("seed");
    let before = tracker.previous_pose();
    assert!(matches!(
        tracker.track(
            &other_size,
            1,
            ts(200),
            &map,
            &mut raster,
            &mut source,
            None
        ),
        Err(crate::Error::SizeMismatch { .. })
    ));
    for t in [ts(100), ts(50)] {
        assert!(matches!(
            tracker.track(&frame, 1, t, &map, &mut raster, &mut source, None),
            Err(crate::Error::InvalidInput { .. })
        ));
    }
    assert!(
        tracker
            .track(&frame, 0, ts(200), &map, &mut raster, &mut source, None)
            .is_err()
    );
    assert_eq!(tracker.previous_pose(), before);
    // Pointmap mode without (or with a bad) scale.
    let mut pm = Tracker::new(TrackerConfig {
        prior_mode: PriorMode::Pointmap,
        ..TrackerConfig::default()
    })
    .expect("tracker");
    pm.seed(&frame, 0, ts(100), seed).expect("seed");
    assert!(matches!(
        pm.track(&frame, 1, ts(200), &map, &mut raster, &mut source, None),
        Err(crate::Error::InvalidInput { .. })
    ));
    for scale in [0.0, f64::INFINITY, f64::NAN] {
        let mut fixed = FixedScale(scale);
        assert!(matches!(
            pm.track(
                &frame,
                1,
                ts(200),
                &map,
                &mut raster,
                &mut source,
                Some(&mut fixed)
            ),
            Err(crate::Error::InvalidInput { .. })
        ));
    }
    assert_eq!(pm.previous_pose(), Some(seed));
    // Invalid configurations name their field.
    let mut bad = TrackerConfig::default();
    bad.gate.max_rotation_deg = f64::NAN;
    let msg = Tracker::new(bad).expect_err("invalid").to_string();
    assert!(msg.contains("gate.max_rotation_deg"), "{msg}");
    let mut bad = TrackerConfig::default();
    bad.prior.min_opacity = 1.5;
    let msg = Tracker::new(bad).expect_err("invalid").to_string();
    assert!(msg.contains("prior.min_opacity"), "{msg}");
    // A valid frame still tracks after all that (an empty map: the prior is kept, lost).
    let out = tracker
        .track(&frame, 1, ts(200), &map, &mut raster, &mut source, None)
        .expect("track");
    assert_eq!(out.prior_source, PriorSource::ConstantPosition);
    assert_eq!(out.state, TrackingState::Lost);
    assert_eq!(out.t_cw, seed);
    assert_eq!(out.median_depth, None);
}

#[test]
fn a_failed_prior_falls_back_to_the_motion_model_only_when_enabled() {
    let frame = textured_frame(32, 24);
    let map = GaussianMap::new();
    let mut raster = CpuRasterizer::new();
    // No correspondences at all: PnP cannot run.
    let mut source = Scripted(Default::default());
    let p0 = Se3::new(So3::identity(), Vector3::new(0.0, 0.0, 0.0));
    let p1 = Se3::new(So3::identity(), Vector3::new(0.0, 0.0, -0.1));
    for fallback in [true, false] {
        let mut tracker = Tracker::new(TrackerConfig {
            motion_fallback: fallback,
            ..TrackerConfig::default()
        })
        .expect("tracker");
        tracker.seed(&frame, 0, ts(0), p0).expect("seed");
        let out = tracker
            .track(&frame, 1, ts(100), &map, &mut raster, &mut source, None)
            .expect("track");
        // One pose only: no velocity either way.
        assert_eq!(out.prior_source, PriorSource::ConstantPosition);
        assert!(out.pnp.is_none() && out.pnp_failure.is_some());
        // Mapping corrects frame 1's pose; the velocity follows the correction.
        tracker.set_previous_pose(p1).expect("correct");
        let out = tracker
            .track(&frame, 2, ts(150), &map, &mut raster, &mut source, None)
            .expect("track");
        if fallback {
            assert_eq!(out.prior_source, PriorSource::ConstantVelocity);
            // Half the interval: half the step.
            let expected = Vector3::new(0.0, 0.0, -0.15);
            assert!((out.prior_t_cw.translation - expected).norm() < 1e-12);
        } else {
            assert_eq!(out.prior_source, PriorSource::ConstantPosition);
            assert_eq!(out.prior_t_cw, p1);
        }
        tracker.reset();
        assert!(tracker.previous_pose().is_none());
        assert!(tracker.set_previous_pose(p1).is_err());
    }
}

/// The per-frame time budget: a deadline that has already passed stops both solvers before
/// their first iteration (the prior comes back, both costs evaluated, `budget_exhausted` set);
/// a generous one changes nothing, bit for bit.
#[test]
fn a_passed_deadline_stops_the_refinement_and_a_far_one_changes_nothing() {
    let (street, scenes) = scenes();
    let scene = &scenes[0];
    let truth = scaled_t_cw(street, scene.k, scene.median);
    let frame = prepare(street, scene.k, 3);
    let r0 = So3::exp(&Vector3::new(0.0, 0.3f64.to_radians(), 0.0)) * truth.rotation;
    let c0 = gate::centre(&truth) + Vector3::new(0.004, 0.0, 0.003);
    let prior = Se3::new(r0, -(r0.act(&c0)));
    let scale = SceneScale::monocular();
    for cfg in [
        PhotometricConfig::reference(&scale),
        PhotometricConfig::gauss_newton(&scale),
    ] {
        let mut raster = CpuRasterizer::new();
        let free = refine(&scene.map, &prior, &frame, &mut raster, &cfg).expect("refine");
        assert!(!free.budget_exhausted && free.iterations > 0);
        let far = refine_until(
            &scene.map,
            &prior,
            &frame,
            &mut raster,
            &cfg,
            Some(Instant::now() + std::time::Duration::from_secs(3600)),
        )
        .expect("refine");
        // Identical but for the levels' wall times.
        let untimed = |mut r: RefineResult| {
            r.levels.iter_mut().for_each(|l| l.seconds = 0.0);
            r
        };
        assert_eq!(untimed(far), untimed(free), "{:?}", cfg.solver);
        let cut = refine_until(
            &scene.map,
            &prior,
            &frame,
            &mut raster,
            &cfg,
            Some(Instant::now()),
        )
        .expect("refine");
        assert!(cut.budget_exhausted, "{:?}", cfg.solver);
        assert_eq!(cut.iterations, 0);
        assert!(cut.levels.is_empty());
        assert_eq!(cut.t_cw, prior);
        // Both full-resolution costs are real evaluations at the prior, for the gate.
        assert!(cut.initial_cost > 0.0 && cut.initial_cost == cut.final_cost);
        assert!(cut.coverage > 0.5, "coverage {}", cut.coverage);
        let decision = gate(&prior, &prior, &cut, &GateConfig::default());
        assert_eq!(decision.reason, GateReason::NoImprovement);
        assert_eq!(decision.t_cw, prior);
    }
}
