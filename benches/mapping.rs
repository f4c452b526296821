//! Local-window bundle adjustment benchmark with the CPU rasterizer: time per mapping iteration
//! by stage (render, loss, backward, step, densify) and the map size, on the synthetic street at
//! mapping resolutions with a full window of 8 keyframes plus 2 random older ones per iteration.
//! Prints a table; asserts nothing.
//!
//! `cargo bench --no-default-features --bench mapping` (iterations per case: the env var
//! `MAPPING_BENCH_ITERS`, default 20). The map is a grid of Gaussians on the ground-truth depth of
//! every second keyframe (stride 2 px), a stand-in for an inserted map.

use std::time::Instant;

use nalgebra::Vector3;
use opengs_slam::bench_api::mapping::{BaConfig, BaRun, BaView, LocalBundleAdjuster, ViewState};
use opengs_slam::dataset::synthetic::{SyntheticConfig, SyntheticStreet};
use opengs_slam::gaussians::{BudgetGate, Gaussian, GaussianMap, MapBudget, SceneScale};
use opengs_slam::geometry::Se3;
use opengs_slam::imgproc::ImageF32;
use opengs_slam::render::CpuRasterizer;

fn case(width: u32, height: u32, iterations: usize) {
    let frames = 22;
    let street = SyntheticStreet::new(SyntheticConfig {
        width,
        height,
        frames,
        ..SyntheticConfig::default()
    })
    .expect("street");
    let k = street.intrinsics();
    let rendered: Vec<_> = (0..frames)
        .map(|i| street.render(i).expect("render"))
        .collect();
    let images: Vec<ImageF32> = rendered
        .iter()
        .map(|f| ImageF32::from_rgb8(&f.rgb))
        .collect();
    let mut d0: Vec<f32> = rendered[0]
        .depth_m
        .iter()
        .copied()
        .filter(|d| d.is_finite())
        .collect();
    d0.sort_by(f32::total_cmp);
    let median = f64::from(d0[d0.len() / 2]);
    // Keyframes every 2 frames; the window is the 8 newest, the older ones are drawn from.
    let keyframes: Vec<usize> = (0..frames).step_by(2).collect();
    let (w, h) = (width as usize, height as usize);
    let mut map = GaussianMap::new();
    for &i in keyframes.iter().step_by(2) {
        let t_wc = street.t_wc(i).expect("pose");
        let mut gs = Vec::new();
        for y in (0..h).step_by(2) {
            for x in (0..w).step_by(2) {
                let d = f64::from(rendered[i].depth_m[y * w + x]);
                if !d.is_finite() {
                    continue;
                }
                let p = t_wc.transform_point(&Vector3::new(
                    (x as f64 - k.cx) / k.fx * d,
                    (y as f64 - k.cy) / k.fy * d,
                    d,
                )) / median;
                let sigma = 1.2 * d / k.fx / median;
                let img = &images[i];
                gs.push(Gaussian {
                    mean: [p.x as f32, p.y as f32, p.z as f32],
                    rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
                    log_scale: [sigma.ln() as f32; 3],
                    opacity_logit: 2.0,
                    color: [img.get(x, y, 0), img.get(x, y, 1), img.get(x, y, 2)],
                });
            }
        }
        map.extend_from_slice(&gs, i as u32).expect("map");
    }
    let view = |i: usize| BaView {
        keyframe_id: i as u32,
        image: &images[i],
        mask: None,
        sky: None,
        intrinsics: k,
    };
    let state = |i: usize| {
        let t = street.t_cw(i).expect("pose");
        ViewState::new(Se3::new(t.rotation, t.translation / median))
    };
    let split = keyframes.len() - 8;
    let window: Vec<BaView> = keyframes[split..].iter().rev().map(|&i| view(i)).collect();
    let mut states: Vec<ViewState> = keyframes[split..].iter().rev().map(|&i| state(i)).collect();
    let older: Vec<BaView> = keyframes[..split].iter().map(|&i| view(i)).collect();
    let older_states: Vec<ViewState> = keyframes[..split].iter().map(|&i| state(i)).collect();

    let scale = SceneScale::monocular();
    let config = BaConfig::reference(&scale);
    let gate = BudgetGate::new(MapBudget::UNLIMITED);
    let mut ba = LocalBundleAdjuster::new(config, map.len()).expect("adjuster");
    let mut raster = CpuRasterizer::new();
    let run = BaRun {
        iterations,
        ..BaRun::per_keyframe(&config, Some(0))
    };
    let n0 = map.len();
    let started = Instant::now();
    let r = ba
        .run(
            &mut raster,
            &mut map,
            &gate,
            &window,
            &mut states,
            &older,
            &older_states,
            &run,
        )
        .expect("ba");
    let total = started.elapsed().as_secs_f64();
    let per = |s: f64| 1e3 * s / r.iterations as f64;
    println!(
        "{width:>5}x{height:<4} {n0:>8} -> {:<8} {:>3} views {:>9.1} {:>8.1} {:>7.1} {:>9.1} {:>6.1} {:>8.1} {:>8.1}",
        r.map_size,
        r.views_per_iteration,
        per(total),
        per(r.times.render),
        per(r.times.loss),
        per(r.times.backward),
        per(r.times.step),
        per(r.times.densify),
        1e3 * r.times.covisibility,
    );
}

fn main() {
    let iterations: usize = std::env::var("MAPPING_BENCH_ITERS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20);
    println!(
        "local-window BA, CPU rasterizer, {} threads, {iterations} iterations per case (ms per \
         iteration; covisibility pass: ms once)",
        rayon::current_num_threads()
    );
    println!(
        "{:<10} {:>8}    {:<8} {:>9} {:>9} {:>8} {:>7} {:>9} {:>6} {:>8} {:>8}",
        "size",
        "map",
        "after",
        "",
        "total",
        "render",
        "loss",
        "backward",
        "step",
        "densify",
        "covis"
    );
    for (w, h) in [(320, 192), (640, 384)] {
        case(w, h, iterations);
    }
}
