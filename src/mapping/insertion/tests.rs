//! Tests of the insertion policy, the map-budget scenario (insertion under a byte budget with
//! coarsening) and the far field, on data the
//! tests make themselves (the synthetic street's exact depth and poses).

use std::collections::BTreeMap;

use nalgebra::Vector3;

use super::*;
use crate::dataset::synthetic::{SyntheticConfig, SyntheticStreet};
use crate::eval::image_metrics::{PsnrOptions, psnr};
use crate::gaussians::MapBudget;
use crate::geometry::{Intrinsics, So3};
use crate::imgproc::ImageF32;
use crate::mapping::sky::{SkyConfig, SkyMask, heuristic_sky_mask, insert_sky};
use crate::optim::GaussianAdam;
use crate::render::cpu::CpuRasterizer;
use crate::render::{Rasterizer, RenderOptions};

fn k_small() -> Intrinsics {
    Intrinsics::new(100.0, 100.0, 63.5, 47.5, 128, 96).unwrap()
}

fn pose(yaw: f64, centre: [f64; 3]) -> Se3 {
    let r = So3::exp(&Vector3::new(0.0, yaw, 0.0));
    Se3::new(r, -r.act(&Vector3::from(centre)))
}

/// A fronto-parallel grid of points at depth `z` in the camera frame.
fn wall(z: f32, n: usize) -> (Vec<[f32; 3]>, Vec<[f32; 3]>, Vec<f32>) {
    let mut p = Vec::new();
    for i in 0..n {
        for j in 0..n {
            p.push([
                (i as f32 / n as f32 - 0.5) * z,
                (j as f32 / n as f32 - 0.5) * z * 0.7,
                z,
            ]);
        }
    }
    let c = vec![[0.8, 0.4, 0.2]; p.len()];
    let conf = vec![1.0; p.len()];
    (p, c, conf)
}

fn render_at(map: &GaussianMap, camera: &Camera, near: f32) -> RenderOutput {
    let mut r = CpuRasterizer::new();
    r.render(
        map,
        camera,
        &RenderOptions {
            near,
            ..RenderOptions::default()
        },
    )
    .unwrap()
}

fn gate_unlimited() -> BudgetGate {
    BudgetGate::new(MapBudget::UNLIMITED)
}

#[test]
fn points_are_placed_with_the_pose_of_their_own_frame() {
    // DUSt3R's pair (current 2, previous 1) with the previous frame as reference: the points are
    // in frame 1's camera. The API takes the frame id, never a pose, so they land where frame 1
    // sees them, not one inter-frame motion off (the reference places them with the current
    // keyframe's pose whichever camera they are in).
    let k = k_small();
    let poses: BTreeMap<u64, Se3> = [
        (1, pose(0.0, [0.0, 0.0, 0.0])),
        (2, pose(0.05, [0.3, 0.0, 1.2])),
    ]
    .into_iter()
    .collect();
    let scale = SceneScale::monocular();
    let gate = gate_unlimited();
    let (p, c, conf) = wall(2.0, 30);
    let points = FramePoints {
        frame_id: 1,
        points_c: &p,
        colors: &c,
        confidences: &conf,
    };
    let mut map = GaussianMap::new();
    let cam1 = Camera::new(poses[&1], k);
    let render1 = render_at(&map, &cam1, scale.near_plane());
    let ctx = InsertionContext {
        poses: &poses,
        scale: &scale,
        gate: &gate,
        coarsen_inputs: CoarsenInputs {
            window_centres_w: &[],
            distance_scale: 1.0,
        },
        keyframe: 7,
    };
    let view1 = MapView::new(1, cam1, &render1).unwrap();
    let report =
        insert_points(&mut map, &points, &view1, &ctx, &InsertionConfig::default()).unwrap();
    assert!(!report.inserted.is_empty());
    // Every new Gaussian lies on the wall as frame 1 sees it (z = 2 in frame 1) and not where
    // frame 2's pose would have put it.
    let t1 = poses[&1];
    let t2 = poses[&2];
    for i in report.inserted.clone() {
        let m = Vector3::from(map.means[i].map(f64::from));
        assert!((t1.transform_point(&m).z - 2.0).abs() < 1e-4);
        assert!((t2.transform_point(&m).z - 2.0).abs() > 0.5);
        assert_eq!(map.created_by_keyframe[i], 7);
    }
    // A view of the other frame, or of a stale pose, is refused; so is a frame without a pose.
    let cam2 = Camera::new(poses[&2], k);
    let render2 = render_at(&map, &cam2, scale.near_plane());
    let view2 = MapView::new(2, cam2, &render2).unwrap();
    let before = map.clone();
    let err = insert_points(&mut map, &points, &view2, &ctx, &InsertionConfig::default());
    assert!(err.unwrap_err().to_string().contains("frame 1's camera"));
    let stale = MapView::new(1, cam2, &render2).unwrap();
    let err = insert_points(&mut map, &points, &stale, &ctx, &InsertionConfig::default());
    assert!(err.unwrap_err().to_string().contains("current pose"));
    let orphan = FramePoints {
        frame_id: 3,
        ..points
    };
    assert!(insert_points(&mut map, &orphan, &view1, &ctx, &InsertionConfig::default()).is_err());
    assert_eq!(map, before);
    // A closure works as a pose store.
    let lookup = |id: u64| (id == 1).then_some(t1);
    let ctx2 = InsertionContext {
        poses: &lookup,
        scale: &scale,
        gate: &gate,
        coarsen_inputs: ctx.coarsen_inputs,
        keyframe: 7,
    };
    let render1 = render_at(&map, &cam1, scale.near_plane());
    let view1 = MapView::new(1, cam1, &render1).unwrap();
    insert_points(
        &mut map,
        &points,
        &view1,
        &ctx2,
        &InsertionConfig::default(),
    )
    .unwrap();
}

#[test]
fn explained_pixels_are_skipped_and_disagreeing_depth_is_not() {
    let k = k_small();
    let poses: BTreeMap<u64, Se3> = [(1, Se3::identity())].into_iter().collect();
    let scale = SceneScale::monocular();
    let gate = gate_unlimited();
    let ctx = InsertionContext {
        poses: &poses,
        scale: &scale,
        gate: &gate,
        coarsen_inputs: CoarsenInputs {
            window_centres_w: &[],
            distance_scale: 1.0,
        },
        keyframe: 0,
    };
    let cam = Camera::new(Se3::identity(), k);
    let cfg = InsertionConfig::default();
    let (p, c, conf) = wall(2.0, 60);
    let pts = FramePoints {
        frame_id: 1,
        points_c: &p,
        colors: &c,
        confidences: &conf,
    };
    let mut map = GaussianMap::new();
    let r0 = render_at(&map, &cam, scale.near_plane());
    let first = insert_points(
        &mut map,
        &pts,
        &MapView::new(1, cam, &r0).unwrap(),
        &ctx,
        &cfg,
    )
    .unwrap();
    assert_eq!(first.explained, 0);
    // The same wall again: the fresh map (opacity 0.5 per Gaussian) already explains most of it.
    let r1 = render_at(&map, &cam, scale.near_plane());
    let again = insert_points(
        &mut map,
        &pts,
        &MapView::new(1, cam, &r1).unwrap(),
        &ctx,
        &cfg,
    )
    .unwrap();
    let frac = again.explained as f64 / again.candidates as f64;
    println!(
        "first insertion {} Gaussians; same points again: {:.1}% explained, {} inserted",
        first.inserted.len(),
        100.0 * frac,
        again.inserted.len()
    );
    assert!(frac > 0.9, "{frac}");
    assert!(again.inserted.len() * 2 < first.inserted.len());
    // A wall 40% nearer disagrees in depth: inserted.
    let (p2, c2, conf2) = wall(1.2, 60);
    let nearer = FramePoints {
        frame_id: 1,
        points_c: &p2,
        colors: &c2,
        confidences: &conf2,
    };
    let r2 = render_at(&map, &cam, scale.near_plane());
    let rep = insert_points(
        &mut map,
        &nearer,
        &MapView::new(1, cam, &r2).unwrap(),
        &ctx,
        &cfg,
    )
    .unwrap();
    assert!(rep.explained < rep.candidates / 20, "{rep:?}");
    assert!(rep.inserted.len() >= 40, "{rep:?}");
}

#[test]
fn bad_and_unconfident_points_are_dropped() {
    let k = k_small();
    let poses: BTreeMap<u64, Se3> = [(1, Se3::identity())].into_iter().collect();
    let scale = SceneScale::monocular();
    let gate = gate_unlimited();
    let ctx = InsertionContext {
        poses: &poses,
        scale: &scale,
        gate: &gate,
        coarsen_inputs: CoarsenInputs {
            window_centres_w: &[],
            distance_scale: 1.0,
        },
        keyframe: 0,
    };
    let cam = Camera::new(Se3::identity(), k);
    let p = vec![
        [0.0, 0.0, 2.0],
        [f32::NAN, 0.0, 2.0],
        [0.1, 0.0, 2.0],
        [0.0, 0.0, 0.1],
        [0.0, 0.0, 500.0],
        [0.2, 0.0, 2.0],
    ];
    let c = vec![[0.5; 3]; 6];
    let conf = vec![1.0, 1.0, 0.2, 1.0, 1.0, f32::NAN];
    let pts = FramePoints {
        frame_id: 1,
        points_c: &p,
        colors: &c,
        confidences: &conf,
    };
    let mut map = GaussianMap::new();
    let r = render_at(&map, &cam, scale.near_plane());
    let view = MapView::new(1, cam, &r).unwrap();
    let rep = insert_points(&mut map, &pts, &view, &ctx, &InsertionConfig::default()).unwrap();
    assert_eq!(
        (
            rep.invalid,
            rep.low_confidence,
            rep.out_of_range,
            rep.inserted.len()
        ),
        (2, 1, 2, 1)
    );
    let short = FramePoints {
        confidences: &conf[..3],
        ..pts
    };
    assert!(matches!(
        insert_points(&mut map, &short, &view, &ctx, &InsertionConfig::default()),
        Err(Error::SizeMismatch { .. })
    ));
    let bad = InsertionConfig {
        max_batch_fraction: 1.5,
        ..InsertionConfig::default()
    };
    assert!(insert_points(&mut map, &pts, &view, &ctx, &bad).is_err());
}

// ---- The synthetic street scenario ------------------------------------------------------------

struct Street {
    street: SyntheticStreet,
    images: Vec<ImageF32>,
    depth: Vec<Vec<f32>>,
    sky: Vec<Vec<bool>>,
}

fn street(frames: usize) -> Street {
    let street = SyntheticStreet::new(SyntheticConfig {
        width: 160,
        height: 96,
        frames,
        ..SyntheticConfig::default()
    })
    .unwrap();
    let mut images = Vec::new();
    let mut depth = Vec::new();
    let mut sky = Vec::new();
    for i in 0..frames {
        let f = street.render(i).unwrap();
        images.push(ImageF32::from_rgb8(&f.rgb));
        sky.push(f.sky_mask());
        depth.push(f.depth_m);
    }
    Street {
        street,
        images,
        depth,
        sky,
    }
}

/// Every non-sky pixel of frame `i` as a camera-frame point with its colour (exact depth).
fn frame_points(s: &Street, i: usize) -> (Vec<[f32; 3]>, Vec<[f32; 3]>, Vec<f32>) {
    let k = s.street.intrinsics();
    let (w, h) = (k.width as usize, k.height as usize);
    let img = &s.images[i];
    let (mut p, mut c) = (Vec::new(), Vec::new());
    for y in 0..h {
        for x in 0..w {
            let z = s.depth[i][y * w + x];
            if !z.is_finite() {
                continue;
            }
            let q = k.unproject(&nalgebra::Vector2::new(x as f64, y as f64), f64::from(z));
            p.push([q.x as f32, q.y as f32, q.z as f32]);
            c.push([img.get(x, y, 0), img.get(x, y, 1), img.get(x, y, 2)]);
        }
    }
    let conf = vec![1.0; p.len()];
    (p, c, conf)
}

struct RunResult {
    max_len: usize,
    max_bytes: u64,
    final_len: usize,
    coarsened: usize,
    merged: usize,
    psnr_non_sky: f64,
    psnr_full: f64,
    per_keyframe: Vec<usize>,
}

/// Keyframes every second frame; per keyframe: insertion from exact depth, then a
/// densification-like bulk addition (a split-like clone of every fifth Gaussian), both through
/// the gate. PSNR (no optimisation) over every frame 0..frames, keyframes and the frames between.
fn scripted_run(s: &Street, gate: &BudgetGate, config: &InsertionConfig) -> RunResult {
    let k = s.street.intrinsics();
    let frames = s.images.len();
    let median0 = {
        let mut d: Vec<f32> = s.depth[0]
            .iter()
            .copied()
            .filter(|d| d.is_finite())
            .collect();
        d.sort_by(f32::total_cmp);
        d[d.len() / 2]
    };
    let scale = SceneScale::metric(median0).unwrap();
    let near = scale.near_plane();
    let poses: BTreeMap<u64, Se3> = (0..frames)
        .map(|i| (i as u64, s.street.t_cw(i).unwrap()))
        .collect();
    let mut map = GaussianMap::new();
    let mut raster = CpuRasterizer::new();
    let options = RenderOptions {
        near,
        ..RenderOptions::default()
    };
    let mut out = RenderOutput::new(k.width as usize, k.height as usize).unwrap();
    let mut result = RunResult {
        max_len: 0,
        max_bytes: 0,
        final_len: 0,
        coarsened: 0,
        merged: 0,
        psnr_non_sky: 0.0,
        psnr_full: 0.0,
        per_keyframe: Vec::new(),
    };
    let mut centres: Vec<[f64; 3]> = Vec::new();
    let track = |map: &GaussianMap, r: &mut RunResult| {
        r.max_len = r.max_len.max(map.len());
        r.max_bytes = r.max_bytes.max(gate.bytes_used(map));
        assert!(map.len() <= gate.max_gaussians());
        assert!(gate.bytes_used(map) <= gate.budget().max_bytes);
    };
    for kf in (0..frames).step_by(2) {
        let cam = Camera::new(poses[&(kf as u64)], k);
        raster.forward(&map, &cam, &options, &mut out).unwrap();
        // Observation counts as the mapper keeps them: keyframes that touched each Gaussian.
        for (o, &t) in map.observation_count.iter_mut().zip(&out.touched) {
            *o += u32::from(t > 0);
        }
        let c = cam.t_cw.inverse().translation;
        centres.push([c.x, c.y, c.z]);
        let window = &centres[centres.len().saturating_sub(3)..];
        let ctx = InsertionContext {
            poses: &poses,
            scale: &scale,
            gate,
            coarsen_inputs: CoarsenInputs {
                window_centres_w: window,
                distance_scale: scale.scene_extent(),
            },
            keyframe: kf as u32,
        };
        let (p, col, conf) = frame_points(s, kf);
        let pts = FramePoints {
            frame_id: kf as u64,
            points_c: &p,
            colors: &col,
            confidences: &conf,
        };
        let view = MapView::new(kf as u64, cam, &out).unwrap();
        let rep = insert_points(&mut map, &pts, &view, &ctx, config).unwrap();
        result.coarsened += rep.coarsen.removed;
        result.merged += rep.coarsen.merged_away;
        track(&map, &mut result);
        // Densification-like bulk addition: split every fifth Gaussian of this keyframe's batch
        // into a shrunken, displaced copy (3DGS's split: scale / 1.6, offset within the Gaussian).
        let clones: Vec<Gaussian> = rep
            .inserted
            .clone()
            .step_by(5)
            .filter_map(|i| map.get(i))
            .map(|mut g| {
                let sigma = g.log_scale[0].exp();
                g.mean[0] += 0.5 * sigma;
                g.log_scale = g.log_scale.map(|l| l - 1.6f32.ln());
                g
            })
            .collect();
        let cr = coarsen_to_fit(
            &mut map,
            gate,
            clones.len(),
            &ctx.coarsen_inputs,
            &config.coarsen,
        )
        .unwrap();
        result.coarsened += cr.removed;
        result.merged += cr.merged_away;
        gate.insert(&mut map, &clones, kf as u32).unwrap();
        track(&map, &mut result);
        result.per_keyframe.push(map.len());
    }
    result.final_len = map.len();
    let (mut sum_ns, mut sum_full) = (0.0, 0.0);
    for i in 0..frames {
        let cam = Camera::new(poses[&(i as u64)], k);
        raster.forward(&map, &cam, &options, &mut out).unwrap();
        let non_sky: Vec<bool> = s.sky[i].iter().map(|b| !b).collect();
        sum_ns += psnr(
            &out.color,
            &s.images[i],
            &PsnrOptions {
                pixel_mask: Some(&non_sky),
                ..PsnrOptions::default()
            },
        )
        .unwrap();
        sum_full += psnr(&out.color, &s.images[i], &PsnrOptions::default()).unwrap();
    }
    result.psnr_non_sky = sum_ns / frames as f64;
    result.psnr_full = sum_full / frames as f64;
    result
}

#[test]
fn budget_at_half_never_exceeded_and_psnr_within_two_db() {
    let s = street(11);
    let config = InsertionConfig::default();
    let extra = GaussianAdam::BYTES_PER_GAUSSIAN + 2 * GaussianMap::BYTES_PER_GAUSSIAN;
    let t = std::time::Instant::now();
    let free = scripted_run(
        &s,
        &BudgetGate::new(MapBudget::UNLIMITED).with_extra_bytes(extra),
        &config,
    );
    let t_free = t.elapsed();
    assert_eq!(free.coarsened, 0);
    // Half the unbudgeted final count; the byte limit (Adam state + two GPU mirrors counted) is
    // a little tighter still, so both limits are exercised.
    let half = free.final_len / 2;
    let bpg = GaussianMap::BYTES_PER_GAUSSIAN + extra;
    let gate = BudgetGate::new(MapBudget::new(half, (half as u64 * 49 / 50) * bpg))
        .with_extra_bytes(extra);
    let t = std::time::Instant::now();
    let tight = scripted_run(&s, &gate, &config);
    let t_tight = t.elapsed();
    println!(
        "unbudgeted: final {} Gaussians (per keyframe {:?}), PSNR non-sky {:.2} dB, full {:.2} dB, {:.2} s",
        free.final_len,
        free.per_keyframe,
        free.psnr_non_sky,
        free.psnr_full,
        t_free.as_secs_f64()
    );
    println!(
        "budget {} Gaussians / {} bytes (limit {} Gaussians): max {} Gaussians / {} bytes, final {} \
         (per keyframe {:?}), coarsened {} ({} by merging), PSNR non-sky {:.2} dB, full {:.2} dB, {:.2} s",
        half,
        gate.budget().max_bytes,
        gate.max_gaussians(),
        tight.max_len,
        tight.max_bytes,
        tight.final_len,
        tight.per_keyframe,
        tight.coarsened,
        tight.merged,
        tight.psnr_non_sky,
        tight.psnr_full,
        t_tight.as_secs_f64()
    );
    assert!(tight.max_len <= gate.max_gaussians());
    assert!(tight.max_bytes <= gate.budget().max_bytes);
    assert!(tight.coarsened > 0 && tight.merged > 0);
    assert!(tight.psnr_non_sky > free.psnr_non_sky - 2.0);
    assert!(tight.psnr_full > free.psnr_full - 2.0);
    // Not vacuous: the unoptimised render does resemble the images.
    assert!(free.psnr_non_sky > 15.0);
}

#[test]
fn half_cell_covers_better_than_the_reference_rule() {
    let s = street(3);
    let gate = BudgetGate::new(MapBudget::UNLIMITED);
    let half = scripted_run(&s, &gate, &InsertionConfig::default());
    let knn = scripted_run(
        &s,
        &gate,
        &InsertionConfig {
            initial_scale: InitialScale::ReferenceKnn { factor: 0.1 },
            ..InsertionConfig::default()
        },
    );
    println!(
        "unoptimised PSNR non-sky: half cell {:.2} dB ({} Gaussians), 0.1 x RMS 3-NN {:.2} dB ({} Gaussians)",
        half.psnr_non_sky, half.final_len, knn.psnr_non_sky, knn.final_len
    );
    assert!(half.psnr_non_sky > knn.psnr_non_sky + 1.0);
}

#[test]
fn far_field_fills_the_sky() {
    let s = street(1);
    let k = s.street.intrinsics();
    let t_cw = s.street.t_cw(0).unwrap();
    let poses: BTreeMap<u64, Se3> = [(0, t_cw)].into_iter().collect();
    let mut d: Vec<f32> = s.depth[0]
        .iter()
        .copied()
        .filter(|d| d.is_finite())
        .collect();
    d.sort_by(f32::total_cmp);
    let scale = SceneScale::metric(d[d.len() / 2]).unwrap();
    let gate = gate_unlimited();
    let inputs = CoarsenInputs {
        window_centres_w: &[],
        distance_scale: 1.0,
    };
    let ctx = InsertionContext {
        poses: &poses,
        scale: &scale,
        gate: &gate,
        coarsen_inputs: inputs,
        keyframe: 0,
    };
    let cam = Camera::new(t_cw, k);
    let mut map = GaussianMap::new();
    let (p, c, conf) = frame_points(&s, 0);
    let pts = FramePoints {
        frame_id: 0,
        points_c: &p,
        colors: &c,
        confidences: &conf,
    };
    let r0 = render_at(&map, &cam, scale.near_plane());
    insert_points(
        &mut map,
        &pts,
        &MapView::new(0, cam, &r0).unwrap(),
        &ctx,
        &InsertionConfig::default(),
    )
    .unwrap();
    let r1 = render_at(&map, &cam, scale.near_plane());
    let view = MapView::new(0, cam, &r1).unwrap();
    let sky = &s.sky[0];
    let cfg = SkyConfig::default();
    // The heuristic mask against the exact one.
    let h = heuristic_sky_mask(&s.images[0], &view, &cfg).unwrap();
    let tp = h.iter().zip(sky).filter(|(a, b)| **a && **b).count();
    let fp = h.iter().zip(sky).filter(|(a, b)| **a && !**b).count();
    let fneg = h.iter().zip(sky).filter(|(a, b)| !**a && **b).count();
    let precision = tp as f64 / (tp + fp).max(1) as f64;
    let recall = tp as f64 / (tp + fneg).max(1) as f64;
    let sky_psnr = |out: &RenderOutput| {
        psnr(
            &out.color,
            &s.images[0],
            &PsnrOptions {
                pixel_mask: Some(sky),
                ..PsnrOptions::default()
            },
        )
        .unwrap()
    };
    let before = sky_psnr(&r1);
    let mut results = Vec::new();
    for (name, mask) in [
        ("given", SkyMask::Given(sky)),
        ("heuristic", SkyMask::Heuristic),
    ] {
        let mut m = map.clone();
        let rep = insert_sky(
            &mut m,
            &gate,
            &s.images[0],
            &view,
            mask,
            None,
            &inputs,
            0,
            &cfg,
        )
        .unwrap();
        let after = render_at(&m, &cam, scale.near_plane());
        // The far field sits far beyond the median depth, in sky pixels only.
        let median = median_rendered_depth(&r1).unwrap();
        for i in rep.inserted.clone() {
            let z = t_cw
                .transform_point(&Vector3::from(m.means[i].map(f64::from)))
                .z;
            assert!(z > 10.0 * f64::from(median));
        }
        results.push((name, rep.inserted.len(), sky_psnr(&after)));
    }
    println!(
        "sky ({} px): heuristic mask precision {:.3}, recall {:.3}; sky PSNR without far field {:.2} dB, \
         with {:?}",
        sky.iter().filter(|b| **b).count(),
        precision,
        recall,
        before,
        results
    );
    // Misses are sky pixels under the skirts of the unoptimised foreground Gaussians (opacity
    // >= 0.5 there), which the mask then leaves to the foreground.
    assert!(precision > 0.95 && recall > 0.7);
    for (_, n, after) in &results {
        assert!(*n > 0);
        assert!(*after > before + 6.0);
    }
}
