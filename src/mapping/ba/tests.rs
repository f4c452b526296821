//! The bundle adjustment on the synthetic street: a map from ground-truth depth, a window whose
//! newest poses are perturbed, and the background on a street whose sky the map leaves empty.

use std::time::Instant;

use nalgebra::Vector3;

use super::*;
use crate::dataset::synthetic::{SyntheticConfig, SyntheticStreet};
use crate::gaussians::{Gaussian, MapBudget};
use crate::geometry::So3;
use crate::render::cpu::CpuRasterizer;

const WIDTH: u32 = 160;
const HEIGHT: u32 = 96;
/// Back-projection grid stride, pixels.
const STRIDE: usize = 3;

struct Scene {
    street: SyntheticStreet,
    images: Vec<ImageF32>,
    skies: Vec<ImageF32>,
    /// Median depth of frame 0, metres: the unit of the map.
    median: f64,
}

fn scene(frames: usize) -> Scene {
    let street = SyntheticStreet::new(SyntheticConfig {
        width: WIDTH,
        height: HEIGHT,
        frames,
        ..SyntheticConfig::default()
    })
    .expect("street");
    let mut images = Vec::new();
    let mut skies = Vec::new();
    let mut median = 0.0;
    for i in 0..frames {
        let f = street.render(i).expect("render");
        if i == 0 {
            let mut d: Vec<f32> = f
                .depth_m
                .iter()
                .copied()
                .filter(|d| d.is_finite())
                .collect();
            d.sort_by(f32::total_cmp);
            median = f64::from(d[d.len() / 2]);
        }
        images.push(ImageF32::from_rgb8(&f.rgb));
        let sky: Vec<f32> = f
            .sky_mask()
            .iter()
            .map(|&s| if s { 1.0 } else { 0.0 })
            .collect();
        skies.push(
            ImageF32::from_planar(WIDTH as usize, HEIGHT as usize, 1, sky).expect("sky mask"),
        );
    }
    Scene {
        street,
        images,
        skies,
        median,
    }
}

impl Scene {
    fn t_cw(&self, i: usize) -> Se3 {
        let t = self.street.t_cw(i).expect("pose");
        Se3::new(t.rotation, t.translation / self.median)
    }

    /// Gaussians on a grid of frame `i`'s ground-truth depth, coloured by its image.
    fn add_gaussians(&self, map: &mut GaussianMap, i: usize) {
        let f = self.street.render(i).expect("render");
        let k = self.street.intrinsics();
        let t_wc = self.street.t_wc(i).expect("pose");
        let img = &self.images[i];
        let (w, h) = (WIDTH as usize, HEIGHT as usize);
        let mut gs = Vec::new();
        for y in (1..h).step_by(STRIDE) {
            for x in (1..w).step_by(STRIDE) {
                let d = f64::from(f.depth_m[y * w + x]);
                if !d.is_finite() {
                    continue;
                }
                let p_c = Vector3::new(
                    (x as f64 - k.cx) / k.fx * d,
                    (y as f64 - k.cy) / k.fy * d,
                    d,
                );
                let p = t_wc.transform_point(&p_c) / self.median;
                let sigma = 0.6 * STRIDE as f64 * d / k.fx / self.median;
                gs.push(Gaussian {
                    mean: [p.x as f32, p.y as f32, p.z as f32],
                    rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
                    log_scale: [sigma.ln() as f32; 3],
                    opacity_logit: 3.0,
                    color: [img.get(x, y, 0), img.get(x, y, 1), img.get(x, y, 2)],
                });
            }
        }
        map.extend_from_slice(&gs, i as u32).expect("gaussians");
    }

    fn view(&self, i: usize, sky: bool) -> BaView<'_> {
        BaView {
            keyframe_id: i as u32,
            image: &self.images[i],
            mask: None,
            sky: sky.then(|| &self.skies[i]),
            intrinsics: self.street.intrinsics(),
        }
    }
}

/// Translation (map units) and rotation (degrees) error of `t` against `truth`, both expressed
/// relative to the fixed keyframe (the gauge): `T T_0^-1` against `T_true T_0,true^-1`.
fn error(t: &Se3, truth: &Se3, fixed: &Se3, fixed_truth: &Se3) -> (f64, f64) {
    let rel = *t * fixed.inverse();
    let rel_true = *truth * fixed_truth.inverse();
    let dt = (rel.camera_centre() - rel_true.camera_centre()).norm();
    let dr = (rel.rotation * rel_true.rotation.inverse())
        .angle()
        .to_degrees();
    (dt, dr)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Moves the three newest poses by 3 % of the median depth and 1 degree, random directions.
fn perturb_newest_three(states: &mut [ViewState], rng: &mut Pcg32) {
    for s in states.iter_mut().take(3) {
        let dir = Vector3::new(rng.normal(), rng.normal(), rng.normal()).normalize();
        let axis = Vector3::new(rng.normal(), rng.normal(), rng.normal()).normalize();
        let r = So3::exp(&(axis * 1f64.to_radians())) * s.t_cw.rotation;
        let c = s.t_cw.camera_centre() + dir * 0.03;
        s.t_cw = Se3::new(r, -(r.act(&c)));
    }
}

#[test]
fn ba_recovers_perturbed_window_poses_and_leaves_the_others_alone() {
    let sc = scene(9);
    let window_frames = [8usize, 6, 4, 2, 0];
    let older_frames = [1usize, 3];
    let mut map = GaussianMap::new();
    for i in [0, 4, 8] {
        sc.add_gaussians(&mut map, i);
    }
    let truth: Vec<Se3> = window_frames.iter().map(|&i| sc.t_cw(i)).collect();
    let window: Vec<BaView> = window_frames.iter().map(|&i| sc.view(i, false)).collect();
    let older: Vec<BaView> = older_frames.iter().map(|&i| sc.view(i, false)).collect();
    let older_states: Vec<ViewState> = older_frames
        .iter()
        .map(|&i| ViewState::new(sc.t_cw(i)))
        .collect();
    let scale = SceneScale::monocular();
    let gate = BudgetGate::new(MapBudget::UNLIMITED);
    let mut ratios_t = Vec::new();
    let mut ratios_r = Vec::new();
    for seed in 0..3u64 {
        let mut rng = Pcg32::new(100 + seed);
        let mut states: Vec<ViewState> = truth.iter().map(|t| ViewState::new(*t)).collect();
        perturb_newest_three(&mut states, &mut rng);
        let before = states.clone();
        let fixed = states[4].t_cw;
        let err = |st: &[ViewState]| -> (f64, f64) {
            let e: Vec<(f64, f64)> = (0..3)
                .map(|k| error(&st[k].t_cw, &truth[k], &st[4].t_cw, &truth[4]))
                .collect();
            (
                e.iter().map(|x| x.0).sum::<f64>() / 3.0,
                e.iter().map(|x| x.1).sum::<f64>() / 3.0,
            )
        };
        let (t0, r0) = err(&states);
        let config = BaConfig {
            seed,
            ..BaConfig::reference(&scale)
        };
        let mut ba = LocalBundleAdjuster::new(config, map.len()).expect("adjuster");
        let mut m = map.clone();
        let mut raster = CpuRasterizer::new();
        // 100 of the reference's 150 iterations keep the test CI-sized (the 150 of the reference
        // reach ratios of 0.12 / 0.04 for seeds 0..3).
        let run = BaRun {
            iterations: 100,
            ..BaRun::per_keyframe(&config, Some(0))
        };
        let started = Instant::now();
        let report = ba
            .run(
                &mut raster,
                &mut m,
                &gate,
                &window,
                &mut states,
                &older,
                &older_states,
                &run,
            )
            .expect("ba");
        let secs = started.elapsed().as_secs_f64();
        let (t1, r1) = err(&states);
        eprintln!(
            "seed {seed}: free-pose error {:.4} -> {:.4} (median-depth units), {r0:.3} -> {r1:.3} \
             deg; loss {:.5} -> {:.5}; {} iterations x {} views, {:.1} ms/iteration (render {:.1}, \
             loss {:.1}, backward {:.1}, step {:.1}, densify {:.1}); map {} -> {} ({:?})",
            t0,
            t1,
            report.initial_loss,
            report.final_loss,
            report.iterations,
            report.views_per_iteration,
            1e3 * secs / report.iterations as f64,
            1e3 * report.times.render / report.iterations as f64,
            1e3 * report.times.loss / report.iterations as f64,
            1e3 * report.times.backward / report.iterations as f64,
            1e3 * report.times.step / report.iterations as f64,
            1e3 * report.times.densify / report.iterations as f64,
            map.len(),
            report.map_size,
            report.densify,
        );
        assert_eq!(report.free_poses, 3);
        assert!(report.final_loss < report.initial_loss);
        // Outside the pose window nothing moved: the fixed keyframe (pose and exposure) and the
        // two older window poses.
        assert_eq!(states[4], before[4]);
        assert_eq!(states[4].t_cw, fixed);
        for k in 3..5 {
            assert_eq!(states[k].t_cw, before[k].t_cw, "window entry {k}");
        }
        ratios_t.push(t1 / t0);
        ratios_r.push(r1 / r0);
    }
    let (mt, mr) = (median(ratios_t.clone()), median(ratios_r.clone()));
    eprintln!("median error ratios: translation {mt:.3}, rotation {mr:.3}");
    assert!(mt <= 0.5, "translation error ratios {ratios_t:?}");
    assert!(mr <= 0.5, "rotation error ratios {ratios_r:?}");
}

#[test]
fn the_background_converges_to_the_sky() {
    let sc = scene(3);
    let mut map = GaussianMap::new();
    sc.add_gaussians(&mut map, 0);
    let frames = [2usize, 0];
    let window: Vec<BaView> = frames.iter().map(|&i| sc.view(i, true)).collect();
    let mut states: Vec<ViewState> = frames.iter().map(|&i| ViewState::new(sc.t_cw(i))).collect();
    let scale = SceneScale::monocular();
    let config = BaConfig::reference(&scale);
    let mut ba = LocalBundleAdjuster::new(config, map.len()).expect("adjuster");
    assert_eq!(ba.background().color(), [0.0; 3]);
    // The L1 optimum of a constant background is the per-channel median of the sky pixels.
    let mut target = [0.0f32; 3];
    for (c, t) in target.iter_mut().enumerate() {
        let mut v: Vec<f64> = frames
            .iter()
            .flat_map(|&i| {
                let img = &sc.images[i];
                let sky = &sc.skies[i];
                img.plane(c)
                    .iter()
                    .zip(sky.data())
                    .filter(|(_, s)| **s > 0.5)
                    .map(|(v, _)| f64::from(*v))
                    .collect::<Vec<_>>()
            })
            .collect();
        assert!(v.len() > 500, "the street must show sky");
        *t = median(std::mem::take(&mut v)) as f32;
    }
    let run = BaRun {
        iterations: 150,
        pose_window: 0,
        fixed_keyframe: Some(0),
        covisibility_prune: CovisibilityPrune::Off,
    };
    let gate = BudgetGate::new(MapBudget::UNLIMITED);
    let mut raster = CpuRasterizer::new();
    let report = ba
        .run(
            &mut raster,
            &mut map,
            &gate,
            &window,
            &mut states,
            &[],
            &[],
            &run,
        )
        .expect("ba");
    let c = ba.background().color();
    eprintln!(
        "background {c:?} vs median sky colour {target:?}; loss {:.5} -> {:.5}",
        report.initial_loss, report.final_loss
    );
    for k in 0..3 {
        assert!(
            (c[k] - target[k]).abs() < 0.03,
            "channel {k}: {c:?} vs {target:?}"
        );
    }
    // A render now shows sky where the map is empty.
    let out = raster
        .render(
            &map,
            &Camera::new(states[0].t_cw, sc.street.intrinsics()),
            &RenderOptions {
                background: c,
                ..config.render
            },
        )
        .expect("render");
    let sky = &sc.skies[2];
    let img = &sc.images[2];
    let (mut err_bg, mut err_black, mut n) = (0.0f64, 0.0f64, 0usize);
    for p in 0..sky.data().len() {
        if sky.data()[p] > 0.5 {
            for ch in 0..3 {
                err_bg += f64::from((out.color.plane(ch)[p] - img.plane(ch)[p]).abs());
                err_black += f64::from(img.plane(ch)[p]);
            }
            n += 1;
        }
    }
    eprintln!(
        "sky L1: {:.4} with the background, {:.4} on black",
        err_bg / (3 * n) as f64,
        err_black / (3 * n) as f64
    );
    assert!(err_bg < 0.25 * err_black);
}

#[test]
fn invalid_inputs_are_errors_and_change_nothing() {
    let img = ImageF32::filled(16, 8, 3, 0.5).expect("image");
    let small = ImageF32::zeros(8, 8, 1).expect("mask");
    let k = Intrinsics::new(10.0, 10.0, 7.5, 3.5, 16, 8).expect("intrinsics");
    let view = BaView {
        keyframe_id: 0,
        image: &img,
        mask: None,
        sky: None,
        intrinsics: k,
    };
    let scale = SceneScale::monocular();
    let config = BaConfig::reference(&scale);
    let mut ba = LocalBundleAdjuster::new(config, 0).expect("adjuster");
    let mut map = GaussianMap::new();
    let gate = BudgetGate::new(MapBudget::UNLIMITED);
    let mut raster = CpuRasterizer::new();
    let run = BaRun::per_keyframe(&config, Some(0));
    let mut states = vec![ViewState::new(Se3::identity())];
    assert!(
        ba.run(&mut raster, &mut map, &gate, &[], &mut [], &[], &[], &run)
            .is_err()
    );
    assert!(
        ba.run(
            &mut raster,
            &mut map,
            &gate,
            &[view],
            &mut [],
            &[],
            &[],
            &run
        )
        .is_err()
    );
    let bad = BaView {
        mask: Some(&small),
        ..view
    };
    assert!(
        ba.run(
            &mut raster,
            &mut map,
            &gate,
            &[bad],
            &mut states,
            &[],
            &[],
            &run
        )
        .is_err()
    );
    assert_eq!(ba.iteration_count(), 0);
    // An empty map runs (nothing to render) and moves no pose.
    let r = ba
        .run(
            &mut raster,
            &mut map,
            &gate,
            &[view],
            &mut states,
            &[],
            &[],
            &BaRun {
                iterations: 3,
                ..run
            },
        )
        .expect("empty map");
    assert_eq!(r.iterations, 3);
    assert_eq!(states[0].t_cw, Se3::identity());
    let mut bad = config;
    bad.pose_lr_factor = f64::NAN;
    assert!(LocalBundleAdjuster::new(bad, 0).is_err());
}

#[test]
fn densification_inside_the_ba_never_exceeds_the_budget() {
    let sc = scene(3);
    let mut map = GaussianMap::new();
    sc.add_gaussians(&mut map, 0);
    let frames = [2usize, 0];
    let window: Vec<BaView> = frames.iter().map(|&i| sc.view(i, false)).collect();
    let mut states: Vec<ViewState> = frames.iter().map(|&i| ViewState::new(sc.t_cw(i))).collect();
    let config = BaConfig::reference(&SceneScale::monocular());
    let mut ba = LocalBundleAdjuster::new(config, map.len()).expect("adjuster");
    // Room for 20 more Gaussians, counting the optimiser's bytes.
    let bytes = (map.len() as u64 + 20)
        * (GaussianMap::BYTES_PER_GAUSSIAN + GaussianAdam::BYTES_PER_GAUSSIAN);
    let gate = BudgetGate::new(MapBudget::new(usize::MAX, bytes))
        .with_extra_bytes(GaussianAdam::BYTES_PER_GAUSSIAN);
    let run = BaRun {
        iterations: 50,
        pose_window: 0,
        fixed_keyframe: Some(0),
        covisibility_prune: CovisibilityPrune::Off,
    };
    let before = map.len();
    let mut raster = CpuRasterizer::new();
    let r = ba
        .run(
            &mut raster,
            &mut map,
            &gate,
            &window,
            &mut states,
            &[],
            &[],
            &run,
        )
        .expect("ba");
    eprintln!(
        "budget {}: map {before} -> {}, {:?}",
        gate.max_gaussians(),
        map.len(),
        r.densify
    );
    // Iteration 50 densified: some candidates fitted, the rest were refused.
    assert!(r.densify.cloned + r.densify.split > 0);
    assert!(r.densify.refused > 0);
    assert!(map.len() <= gate.max_gaussians());
    assert!(gate.bytes_used(&map) <= bytes);
    assert_eq!(ba.optimiser().len(), map.len());
}

/// One-iteration calls over a 4-view window (no older views): the cumulative view renders at
/// which the map densified, the renders in all, and the counter at the end.
fn densify_points(views_per_iteration: usize, calls: usize) -> (Vec<usize>, usize, u64) {
    let sc = scene(4);
    let mut map = GaussianMap::new();
    sc.add_gaussians(&mut map, 0);
    let frames = [3usize, 2, 1, 0];
    let window: Vec<BaView> = frames.iter().map(|&i| sc.view(i, false)).collect();
    let mut states: Vec<ViewState> = frames.iter().map(|&i| ViewState::new(sc.t_cw(i))).collect();
    let config = BaConfig {
        views_per_iteration,
        ..BaConfig::reference(&SceneScale::monocular())
    };
    let mut ba = LocalBundleAdjuster::new(config, map.len()).expect("adjuster");
    let gate = BudgetGate::new(MapBudget::new(usize::MAX, u64::MAX));
    let run = BaRun {
        iterations: 1,
        pose_window: 0,
        fixed_keyframe: Some(0),
        covisibility_prune: CovisibilityPrune::Off,
    };
    let mut raster = CpuRasterizer::new();
    let (mut renders, mut points) = (0, Vec::new());
    for _ in 0..calls {
        let r = ba
            .run(
                &mut raster,
                &mut map,
                &gate,
                &window,
                &mut states,
                &[],
                &[],
                &run,
            )
            .expect("ba");
        renders += r.view_renders;
        if r.densify != DensifyReport::default() {
            points.push(renders);
        }
    }
    (points, renders, ba.iteration_count())
}

/// Sampling 2 of 4 views advances the densify counter by half an iteration per iteration, so
/// twice the iterations densify at the same rendered-view count as the full schedule.
#[test]
fn sampled_and_full_schedules_densify_at_the_same_view_counts() {
    let (full, full_renders, full_count) = densify_points(0, 60);
    let (sampled, sampled_renders, sampled_count) = densify_points(2, 120);
    eprintln!("densified after {full:?} (full) and {sampled:?} (sampled) view renders");
    // Counter 50 (% 150 == 50): 50 iterations x 4 views.
    assert_eq!(full, vec![200]);
    assert_eq!(sampled, full);
    assert_eq!((full_renders, full_count), (240, 60));
    assert_eq!((sampled_renders, sampled_count), (240, 60));
}

/// With one view per iteration only the newest keyframe is rendered: the other free poses and
/// exposures have no observation, so their optimiser never steps and they stay exactly put.
#[test]
fn unsampled_window_views_do_not_step() {
    let sc = scene(4);
    let mut map = GaussianMap::new();
    for i in 0..4 {
        sc.add_gaussians(&mut map, i);
    }
    let frames = [3usize, 2, 1, 0];
    let window: Vec<BaView> = frames.iter().map(|&i| sc.view(i, false)).collect();
    let perturb = Se3::exp(&nalgebra::Vector6::new(
        0.01, -0.01, 0.005, 0.002, 0.0, -0.002,
    ));
    let mut states: Vec<ViewState> = frames
        .iter()
        .map(|&i| ViewState::new(perturb * sc.t_cw(i)))
        .collect();
    let before = states.clone();
    let config = BaConfig {
        views_per_iteration: 1,
        ..BaConfig::reference(&SceneScale::monocular())
    };
    let mut ba = LocalBundleAdjuster::new(config, map.len()).expect("adjuster");
    let gate = BudgetGate::new(MapBudget::new(usize::MAX, u64::MAX));
    let run = BaRun {
        iterations: 10,
        pose_window: 3,
        fixed_keyframe: Some(0),
        covisibility_prune: CovisibilityPrune::Off,
    };
    let mut raster = CpuRasterizer::new();
    let r = ba
        .run(
            &mut raster,
            &mut map,
            &gate,
            &window,
            &mut states,
            &[],
            &[],
            &run,
        )
        .expect("ba");
    assert_eq!(
        (r.iterations, r.view_renders, r.views_per_iteration),
        (10, 10, 1)
    );
    // 1 of 4 views per iteration: the counter advances 2 in 10 iterations (0.25 each).
    assert_eq!(r.schedule_steps, 2);
    assert_ne!(states[0], before[0], "the newest keyframe moves");
    assert_eq!(&states[1..], &before[1..], "the unrendered views stay");
}

#[test]
fn anchored_poses_move_towards_the_truth_but_never_leave_their_trust_region() {
    // The newest three poses start 3 % of the median depth and 1 degree off, each anchored at
    // its start with a third of that: the BA pulls them towards the truth, the projection stops
    // them at the region's edge, and the unanchored run of the same seed goes further.
    let sc = scene(9);
    let window_frames = [8usize, 6, 4, 2, 0];
    let mut map = GaussianMap::new();
    for i in [0, 4, 8] {
        sc.add_gaussians(&mut map, i);
    }
    let truth: Vec<Se3> = window_frames.iter().map(|&i| sc.t_cw(i)).collect();
    let window: Vec<BaView> = window_frames.iter().map(|&i| sc.view(i, false)).collect();
    let scale = SceneScale::monocular();
    let gate = BudgetGate::new(MapBudget::UNLIMITED);
    let mut rng = Pcg32::new(100);
    let mut start: Vec<ViewState> = truth.iter().map(|t| ViewState::new(*t)).collect();
    perturb_newest_three(&mut start, &mut rng);
    let anchors: Vec<PoseAnchor> = start
        .iter()
        .map(|s| PoseAnchor {
            t_cw: s.t_cw,
            max_translation: 0.01,
            max_rotation_rad: (1.0f64 / 3.0).to_radians(),
        })
        .collect();
    let run_ba = |anchored: bool| -> Vec<ViewState> {
        let mut states = start.clone();
        if anchored {
            for (s, a) in states.iter_mut().zip(&anchors).take(3) {
                s.anchor = Some(*a);
            }
        }
        let config = BaConfig::reference(&scale);
        let mut ba = LocalBundleAdjuster::new(config, map.len()).expect("adjuster");
        let mut m = map.clone();
        let run = BaRun {
            iterations: 60,
            ..BaRun::per_keyframe(&config, Some(0))
        };
        ba.run(
            &mut CpuRasterizer::new(),
            &mut m,
            &gate,
            &window,
            &mut states,
            &[],
            &[],
            &run,
        )
        .expect("ba");
        states
    };
    let anchored = run_ba(true);
    let free = run_ba(false);
    for k in 0..3 {
        let a = &anchors[k];
        let moved = (anchored[k].t_cw.camera_centre() - a.t_cw.camera_centre()).norm();
        let e_start = (start[k].t_cw.camera_centre() - truth[k].camera_centre()).norm();
        let e_anchored = (anchored[k].t_cw.camera_centre() - truth[k].camera_centre()).norm();
        let e_free = (free[k].t_cw.camera_centre() - truth[k].camera_centre()).norm();
        eprintln!(
            "pose {k}: moved {moved:.4} of {:.4}; centre error {e_start:.4} -> anchored \
             {e_anchored:.4}, free {e_free:.4}",
            a.max_translation
        );
        assert!(
            a.contains(&anchored[k].t_cw, 1e-9),
            "pose {k} left its region"
        );
        assert!(
            moved > 0.5 * a.max_translation,
            "pose {k} barely moved: {moved}"
        );
        assert!(e_anchored < e_start, "pose {k}: {e_start} -> {e_anchored}");
        assert!(
            e_free < e_anchored,
            "pose {k}: free {e_free}, anchored {e_anchored}"
        );
    }
}

/// PSNR of `map` rendered at `t_cw` against `observed`, dB.
fn psnr_at(map: &GaussianMap, sc: &Scene, i: usize) -> f64 {
    let mut raster = CpuRasterizer::new();
    let camera = Camera::new(sc.t_cw(i), sc.street.intrinsics());
    let out = raster
        .render(map, &camera, &RenderOptions::default())
        .expect("render");
    crate::eval::psnr(
        &out.color,
        &sc.images[i],
        &crate::eval::PsnrOptions::default(),
    )
    .expect("psnr")
}

#[test]
fn colour_refinement_sharpens_the_map_without_moving_poses_or_growing_it() {
    let sc = scene(3);
    let mut map = GaussianMap::new();
    sc.add_gaussians(&mut map, 0);
    // Washed-out colours: what a young map looks like before its colours converge.
    for c in map.colors.iter_mut() {
        for v in c.iter_mut() {
            *v = 0.8 * *v + 0.1;
        }
    }
    let frames = [0usize, 1, 2];
    let views: Vec<BaView> = frames.iter().map(|&i| sc.view(i, false)).collect();
    let states: Vec<ViewState> = frames.iter().map(|&i| ViewState::new(sc.t_cw(i))).collect();
    let config = ColourRefinementConfig {
        iterations: 150,
        max_seconds: 0.0,
        ssim_weight: 0.2,
        seed: 3,
        densify: None,
    };
    let refine = |map: &mut GaussianMap| {
        let mut ba =
            LocalBundleAdjuster::new(BaConfig::reference(&SceneScale::monocular()), map.len())
                .expect("adjuster");
        let mut raster = CpuRasterizer::new();
        let report = ba
            .refine_colours(&mut raster, map, &views, &states, &unlimited(), &config)
            .expect("refinement");
        (report, ba.iteration_count())
    };
    let before = psnr_at(&map, &sc, 1);
    let (len, mut again) = (map.len(), map.clone());
    let (report, counter) = refine(&mut map);
    let after = psnr_at(&map, &sc, 1);
    eprintln!("refinement {report:?}: frame 1 PSNR {before:.2} -> {after:.2} dB");
    assert_eq!(report.iterations, 150);
    assert_eq!(report.keyframes, 3);
    assert!(!report.stopped_by_time);
    assert!(
        report.last_pass_loss < 0.8 * report.first_pass_loss,
        "{report:?}"
    );
    assert!(after > before + 1.0, "{before} -> {after}");
    // No densification, no pruning, and the schedule counter does not move.
    assert_eq!(map.len(), len);
    assert_eq!(counter, 0);
    // Deterministic: the same inputs give the same map, bit for bit.
    refine(&mut again);
    assert_eq!(again.colors, map.colors);
    assert_eq!(again.means, map.means);
}

#[test]
fn colour_refinement_stops_at_its_time_budget_and_rejects_bad_settings() {
    let sc = scene(2);
    let mut map = GaussianMap::new();
    sc.add_gaussians(&mut map, 0);
    let views: Vec<BaView> = (0..2).map(|i| sc.view(i, false)).collect();
    let states: Vec<ViewState> = (0..2).map(|i| ViewState::new(sc.t_cw(i))).collect();
    let mut ba = LocalBundleAdjuster::new(BaConfig::reference(&SceneScale::monocular()), map.len())
        .expect("adjuster");
    let mut raster = CpuRasterizer::new();
    let budget = ColourRefinementConfig {
        iterations: 1_000_000,
        max_seconds: 0.05,
        ssim_weight: 0.2,
        seed: 0,
        densify: None,
    };
    let gate = unlimited();
    let r = ba
        .refine_colours(&mut raster, &mut map, &views, &states, &gate, &budget)
        .expect("refinement");
    assert!(r.stopped_by_time);
    assert!(r.iterations < 1_000_000);
    let original = map.clone();
    for bad in [
        ColourRefinementConfig {
            max_seconds: f64::NAN,
            ..budget
        },
        ColourRefinementConfig {
            ssim_weight: 1.5,
            ..budget
        },
        ColourRefinementConfig {
            densify: Some(RefinementDensifyConfig {
                every: 0,
                ..Default::default()
            }),
            ..budget
        },
        ColourRefinementConfig {
            densify: Some(RefinementDensifyConfig {
                max_growth: 0.5,
                ..Default::default()
            }),
            ..budget
        },
        ColourRefinementConfig {
            densify: Some(RefinementDensifyConfig {
                until_fraction: f64::NAN,
                ..Default::default()
            }),
            ..budget
        },
    ] {
        let e = ba
            .refine_colours(&mut raster, &mut map, &views, &states, &gate, &bad)
            .expect_err("invalid");
        assert!(e.to_string().contains("final_refinement"), "{e}");
    }
    let e = ba
        .refine_colours(&mut raster, &mut map, &views, &states[..1], &gate, &budget)
        .expect_err("states");
    assert!(e.to_string().contains("colour refinement states"), "{e}");
    assert_eq!(map.colors, original.colors);
}

fn unlimited() -> BudgetGate {
    BudgetGate::new(MapBudget::UNLIMITED)
}

#[test]
fn refinement_densification_adds_detail_within_its_cap_and_the_budget() {
    let sc = scene(3);
    let mut full = GaussianMap::new();
    sc.add_gaussians(&mut full, 0);
    // A sparse, blurry map: every 9th Gaussian of the dense one, three times as large (what a
    // map looks like where insertion was coarse and detail is missing).
    let mut sparse = GaussianMap::new();
    for i in (0..full.len()).step_by(9) {
        let mut g = full.get(i).expect("gaussian");
        for s in g.log_scale.iter_mut() {
            *s += 3.0f32.ln();
        }
        sparse.push(g, 0).expect("push");
    }
    let frames = [0usize, 1, 2];
    let views: Vec<BaView> = frames.iter().map(|&i| sc.view(i, false)).collect();
    let states: Vec<ViewState> = frames.iter().map(|&i| ViewState::new(sc.t_cw(i))).collect();
    let plain = ColourRefinementConfig {
        iterations: 300,
        max_seconds: 0.0,
        ssim_weight: 0.2,
        seed: 5,
        densify: None,
    };
    let detail = ColourRefinementConfig {
        densify: Some(RefinementDensifyConfig {
            every: 30,
            until_fraction: 0.5,
            min_opacity: 0.005,
            max_growth: 4.0,
        }),
        ..plain
    };
    let refine = |map: &mut GaussianMap, config: &ColourRefinementConfig, gate: &BudgetGate| {
        let mut ba =
            LocalBundleAdjuster::new(BaConfig::reference(&SceneScale::monocular()), map.len())
                .expect("adjuster");
        let mut raster = CpuRasterizer::new();
        ba.refine_colours(&mut raster, map, &views, &states, gate, config)
            .expect("refinement")
    };
    let n0 = sparse.len();
    let before = psnr_at(&sparse, &sc, 1);
    let mut without = sparse.clone();
    let r_plain = refine(&mut without, &plain, &unlimited());
    let mut with = sparse.clone();
    let r_detail = refine(&mut with, &detail, &unlimited());
    let (p_plain, p_detail) = (psnr_at(&without, &sc, 1), psnr_at(&with, &sc, 1));
    eprintln!(
        "{n0} Gaussians, PSNR {before:.2} dB; refined {p_plain:.2} dB ({} Gaussians), with \
         densification {p_detail:.2} dB ({} Gaussians; {r_detail:?})",
        without.len(),
        with.len()
    );
    assert_eq!(r_plain.gaussians_end, n0);
    assert_eq!(without.len(), n0);
    assert_eq!(r_detail.densifications, 5);
    assert!(r_detail.cloned + r_detail.split > n0 / 4, "{r_detail:?}");
    assert_eq!(r_detail.gaussians_end, with.len());
    assert!(
        with.len() > n0 && with.len() <= 4 * n0,
        "{} of {n0}",
        with.len()
    );
    assert!(p_detail > p_plain + 0.5, "{p_plain} -> {p_detail}");
    // Deterministic.
    let mut again = sparse.clone();
    refine(&mut again, &detail, &unlimited());
    assert_eq!(again.means, with.means);
    assert_eq!(again.colors, with.colors);
    // A tight budget: the map ends at or under it, and the refusals are counted.
    let limit = n0 + 20;
    let tight = BudgetGate::new(MapBudget::new(limit, u64::MAX));
    let mut capped = sparse.clone();
    let r_tight = refine(&mut capped, &detail, &tight);
    assert!(capped.len() <= limit, "{} > {limit}", capped.len());
    assert!(r_tight.refused > 0, "{r_tight:?}");
}
