//! Tracking benchmark: per-frame time of each stage (front end, prior render, PnP, refinement per
//! pyramid level, final render) per solver, with the CPU rasterizer, at KITTI's full
//! (1226x370) and half (613x185) resolution. Prints figures; asserts nothing.
//!
//! `cargo bench --no-default-features --bench tracking`.
//!
//! Two parts:
//! 1. **Whole tracker, synthetic street at KITTI size** (KITTI 06's intrinsics). There is no
//!    KITTI map without mapping, so the map is built from the street's ground-truth depth: frame
//!    `k-1` sampled on a 2-pixel grid, plus frames `k-2` and `k+1` where the map so far leaves
//!    gaps (opacity < 0.5), isotropic Gaussians of 0.7 grid spacings, colours from the images
//!    (not fitted). The tracker is seeded with `k-1`'s true pose and tracks `k` with the
//!    geometric front end and the map PnP prior; errors are against the true pose, in % of the
//!    median depth (1 map unit).
//! 2. **Front end and PnP on real KITTI 06** (`../shared/data/kitti_odometry`, or the folder in
//!    `TRACKING_BENCH_KITTI`; skipped when absent): the geometric source on consecutive frames and
//!    the pointmap-mode PnP prior with the ground-truth step length as the scale (the source's
//!    points have `|t| = 1`), against the ground-truth pose.

use std::path::PathBuf;
use std::time::Instant;

use nalgebra::Vector3;
use opengs_slam::bench_api::imgproc::{FrameConfig, FramePreparer, WorkingSize};
use opengs_slam::bench_api::tracking::{PhotometricConfig, PriorConfig, Tracker, TrackerConfig};
use opengs_slam::bench_api::tracking::{estimate_prior, lift_from_pointmap};
use opengs_slam::dataset::synthetic::{CameraModel, SyntheticConfig, SyntheticStreet};
use opengs_slam::dataset::{KittiCamera, Sequence, open_kitti};
use opengs_slam::gaussians::{Gaussian, GaussianMap, SceneScale};
use opengs_slam::geometry::{Intrinsics, Se3};
use opengs_slam::imgproc::ImageF32;
use opengs_slam::pointmap::{Geometric, GeometricConfig, PointmapFrame, PointmapSource};
use opengs_slam::render::CpuRasterizer;
use opengs_slam::render::{Camera, Rasterizer};

const KITTI_FULL: (u32, u32) = (1226, 370);
/// The tracked frame of the street (inside its first turn).
const FRAME: usize = 30;

fn kitti06_intrinsics(w: u32, h: u32) -> Intrinsics {
    let s = f64::from(w) / f64::from(KITTI_FULL.0);
    Intrinsics::new(718.856 * s, 718.856 * s, 607.1928 * s, 185.2157 * s, w, h).expect("intrinsics")
}

fn errors(t: &Se3, truth: &Se3) -> (f64, f64) {
    let c = |p: &Se3| p.inverse().translation;
    (
        (c(t) - c(truth)).norm(),
        (t.rotation * truth.rotation.inverse()).angle().to_degrees(),
    )
}

fn scaled(t: Se3, median: f64) -> Se3 {
    Se3::new(t.rotation, t.translation / median)
}

/// The map described in the module docs, in units of frame `FRAME-1`'s median depth.
fn street_map(street: &SyntheticStreet) -> (GaussianMap, f64) {
    let k = street.intrinsics();
    let views = [FRAME - 1, FRAME - 2, FRAME + 1];
    let first = street.render(views[0]).expect("render");
    let mut finite: Vec<f32> = first
        .depth_m
        .iter()
        .copied()
        .filter(|d| d.is_finite())
        .collect();
    finite.sort_by(f32::total_cmp);
    let median = f64::from(finite[finite.len() / 2]);
    let (w, h) = (k.width as usize, k.height as usize);
    let opts = PhotometricConfig::default().render;
    let mut raster = CpuRasterizer::new();
    let mut map = GaussianMap::new();
    for (v, &i) in views.iter().enumerate() {
        let frame = street.render(i).expect("render");
        let rgb = ImageF32::from_rgb8(&frame.rgb);
        let t_wc = street.t_wc(i).expect("pose");
        let coverage = (v > 0).then(|| {
            raster
                .render(
                    &map,
                    &Camera::new(scaled(street.t_cw(i).expect("pose"), median), k),
                    &opts,
                )
                .expect("render")
                .opacity
        });
        let mut gaussians = Vec::new();
        for y in (0..h).step_by(2) {
            for x in (0..w).step_by(2) {
                let d = f64::from(frame.depth_m[y * w + x]);
                if !d.is_finite() || coverage.as_ref().is_some_and(|o| o.get(x, y, 0) >= 0.5) {
                    continue;
                }
                let p = t_wc.transform_point(&Vector3::new(
                    (x as f64 - k.cx) / k.fx * d,
                    (y as f64 - k.cy) / k.fy * d,
                    d,
                )) / median;
                let ls = (0.7 * 2.0 * d / k.fx / median).ln() as f32;
                gaussians.push(Gaussian {
                    mean: [p.x as f32, p.y as f32, p.z as f32],
                    rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
                    log_scale: [ls; 3],
                    opacity_logit: (0.99f32 / 0.01).ln(),
                    color: [rgb.get(x, y, 0), rgb.get(x, y, 1), rgb.get(x, y, 2)],
                });
            }
        }
        map.extend_from_slice(&gaussians, v as u32).expect("map");
    }
    (map, median)
}

fn synthetic_part(w: u32, h: u32) {
    let street = SyntheticStreet::new(SyntheticConfig {
        width: w,
        height: h,
        frames: FRAME + 3,
        camera: CameraModel::Explicit(kitti06_intrinsics(w, h)),
        ..SyntheticConfig::default()
    })
    .expect("street");
    let started = Instant::now();
    let (map, median) = street_map(&street);
    println!(
        "\n== synthetic street at {w}x{h} (KITTI 06 intrinsics), frame {FRAME}: {} Gaussians, \
         median depth {median:.2} m, map built in {:.1} s",
        map.len(),
        started.elapsed().as_secs_f64()
    );
    let preparer = FramePreparer::new(
        &street.intrinsics(),
        None,
        &FrameConfig {
            pyramid_levels: 3,
            ..FrameConfig::default()
        },
    )
    .expect("preparer");
    let prev = preparer
        .prepare(&street.render(FRAME - 1).expect("render").rgb)
        .expect("prepare");
    let cur = preparer
        .prepare(&street.render(FRAME).expect("render").rgb)
        .expect("prepare");
    let truth = scaled(street.t_cw(FRAME).expect("pose"), median);
    let scale = SceneScale::monocular();
    let mut lm_single = PhotometricConfig::gauss_newton(&scale);
    lm_single.coarsest_level = 0;
    let mut adam_pyramid = PhotometricConfig::reference(&scale);
    adam_pyramid.coarsest_level = 2;
    let solvers = [
        (
            "LM, levels 2..0 (default)",
            PhotometricConfig::gauss_newton(&scale),
        ),
        ("LM, level 0", lm_single),
        (
            "Adam, level 0 (paper)",
            PhotometricConfig::reference(&scale),
        ),
        ("Adam, levels 2..0", adam_pyramid),
    ];
    println!(
        "{:<26} {:>8} {:>8} {:>7} {:>8} {:>28} {:>7} {:>8} {:>6} {:>16} {:>16}",
        "solver",
        "front s",
        "render s",
        "pnp s",
        "refine s",
        "per level (2, 1, 0) s",
        "final s",
        "total s",
        "iters",
        "prior err %/deg",
        "tracked %/deg"
    );
    for (label, photometric) in solvers {
        let mut tracker = Tracker::new(TrackerConfig {
            photometric,
            motion_fallback: false,
            ..TrackerConfig::for_scale(&scale)
        })
        .expect("tracker");
        tracker
            .seed(
                &prev,
                (FRAME - 1) as u64,
                street.timestamp(FRAME - 1).expect("ts"),
                scaled(street.t_cw(FRAME - 1).expect("pose"), median),
            )
            .expect("seed");
        let mut source = Geometric::new(GeometricConfig::default()).expect("source");
        let mut raster = CpuRasterizer::new();
        let out = match tracker.track(
            &cur,
            FRAME as u64,
            street.timestamp(FRAME).expect("ts"),
            &map,
            &mut raster,
            &mut source,
            None,
        ) {
            Ok(out) => out,
            Err(e) => {
                println!("{label:<26} failed: {e}");
                continue;
            }
        };
        let t = &out.timings;
        let levels: Vec<String> = t
            .refine_levels_s
            .iter()
            .map(|(_, s)| format!("{s:.3}"))
            .collect();
        let (pt, pr) = errors(&out.prior_t_cw, &truth);
        let (et, er) = errors(&out.t_cw, &truth);
        println!(
            "{label:<26} {:>8.3} {:>8.3} {:>7.4} {:>8.3} {:>28} {:>7.3} {:>8.3} {:>6} {:>9.3}/{:<6.3} \
             {:>9.3}/{:<6.3} {:?} ({:?}, {:?}, {} corr., {:?} inliers)",
            t.front_end_s,
            t.prior_render_s,
            t.pnp_s,
            t.refine_s,
            levels.join(", "),
            t.final_render_s,
            t.total_s,
            out.refine.iterations,
            100.0 * pt,
            pr,
            100.0 * et,
            er,
            out.state,
            out.prior_source,
            out.gate.reason,
            out.pointmap.as_ref().map_or(0, |p| p.correspondences.len()),
            out.pnp.as_ref().map(|p| p.num_inliers),
        );
    }
}

fn kitti_part(root: &std::path::Path, working: WorkingSize, label: &str) {
    let seq = match open_kitti(&root.join("sequences/06"), KittiCamera::Grey0) {
        Ok(s) => s,
        Err(e) => {
            println!("KITTI 06 not readable ({e}); skipped");
            return;
        }
    };
    let preparer = FramePreparer::new(
        &seq.intrinsics(),
        None,
        &FrameConfig {
            working_size: working,
            ..FrameConfig::default()
        },
    )
    .expect("preparer");
    let k = *preparer.level_intrinsics().first().expect("level 0");
    let frames = seq.len().min(11);
    println!(
        "\n== KITTI 06 at {}x{} ({label}): geometric front end and pointmap-mode PnP (scale = \
         true step), frames 0..{frames}",
        k.width, k.height
    );
    let mut source = Geometric::new(GeometricConfig::default()).expect("source");
    let mut prev: Option<(ImageF32, Se3)> = None;
    let (mut front, mut pnp_s, mut n) = (Vec::new(), Vec::new(), 0usize);
    for i in 0..frames {
        let f = seq.frame(i).expect("frame");
        let prepared = preparer.prepare(&f.image).expect("prepare");
        let img = prepared.color().clone();
        let Some(truth) = f.ground_truth_t_cw else {
            println!("frame {i}: no ground truth; stopped");
            return;
        };
        if let Some((pimg, ptruth)) = &prev {
            let a = PointmapFrame {
                id: (i - 1) as u64,
                image: pimg,
                intrinsics: k,
            };
            let b = PointmapFrame {
                id: i as u64,
                image: &img,
                intrinsics: k,
            };
            let t = Instant::now();
            let pair = source.pair(&a, &b).expect("pair");
            front.push(t.elapsed().as_secs_f64());
            let step = (truth * ptruth.inverse()).translation.norm();
            let t = Instant::now();
            let config = PriorConfig::default();
            let result =
                lift_from_pointmap(&pair.correspondences, &ptruth.inverse(), step, &config)
                    .and_then(|l| estimate_prior(&l, &k, &config));
            pnp_s.push(t.elapsed().as_secs_f64());
            match result {
                Ok(p) => {
                    let (et, er) = errors(&p.t_cw, &truth);
                    println!(
                        "  pair {}-{i}: {} corr., {} inliers, step {step:.3} m, prior error \
                         {:.1} cm / {er:.3} deg",
                        i - 1,
                        pair.correspondences.len(),
                        p.num_inliers,
                        100.0 * et
                    );
                }
                Err(e) => println!("  pair {}-{i}: no prior ({e})", i - 1),
            }
            n += 1;
        }
        prev = Some((img, truth));
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    println!(
        "  {n} pairs: front end {:.3} s/frame, lift + PnP {:.4} s/frame (means)",
        mean(&front),
        mean(&pnp_s)
    );
}

fn main() {
    synthetic_part(KITTI_FULL.0, KITTI_FULL.1);
    synthetic_part(KITTI_FULL.0 / 2, KITTI_FULL.1 / 2);
    let root = std::env::var_os("TRACKING_BENCH_KITTI")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/kitti_odometry")
        });
    if root.is_dir() {
        kitti_part(&root, WorkingSize::Native, "full");
        kitti_part(&root, WorkingSize::Scale(0.5), "half");
    } else {
        println!("\nKITTI 06 not found at {}; skipped", root.display());
    }
}
