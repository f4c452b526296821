//! CPU rasterizer benchmark: forward, forward + pose-only backward, forward + pose normal
//! equations (`J^T W J`, which includes the pose-only backward) and forward + full backward for
//! 10k / 100k / 300k Gaussians at 640x384 and 1226x370. Prints a table; asserts nothing.
//!
//! `cargo bench --no-default-features --bench rasterizer` (repetitions per figure: the env var
//! `RASTER_BENCH_REPS`, default 3; the median is printed). The scenes are synthetic: Gaussians
//! spread over the view frustum at depths 2-40 with screen sizes log-uniform in 0.7-8 px (sigma),
//! a rough stand-in for a street map; "ns/isect" divides the time by the Gaussian-tile
//! intersections. Each case runs twice on the same scene, with 3DGS's 3-sigma binning ("3sig")
//! and with the footprint binning the rasterizer uses ("foot"); their outputs are the same bits.

use std::time::Instant;

use nalgebra::Vector3;
use opengs_slam::bench_api::render::BinningRule;
use opengs_slam::gaussians::GaussianMap;
use opengs_slam::geometry::{Intrinsics, Se3, So3};
use opengs_slam::imgproc::ImageF32;
use opengs_slam::render::CpuRasterizer;
use opengs_slam::render::{
    Camera, GradientRequest, Gradients, OutputGradients, OutputWeights, Rasterizer, RenderOptions,
    RenderOutput,
};

struct Rng(u64);

impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }
}

fn scene(n: usize, w: u32, h: u32, seed: u64) -> (GaussianMap, Camera) {
    let mut rng = Rng(seed);
    let f = 0.9 * f64::from(w.max(h)) * 0.6;
    let (cx, cy) = (f64::from(w) / 2.0, f64::from(h) / 2.0);
    let k = Intrinsics::new(f, f, cx, cy, w, h).expect("intrinsics");
    let t_cw = Se3::new(So3::exp(&Vector3::new(0.02, 0.1, 0.0)), Vector3::zeros());
    let t_wc = t_cw.inverse();
    let mut map = GaussianMap::new();
    for _ in 0..n {
        let z = 2.0 * 20f64.powf(rng.uniform());
        let u = rng.range(-20.0, f64::from(w) + 20.0);
        let v = rng.range(-20.0, f64::from(h) + 20.0);
        let p = t_wc.transform_point(&Vector3::new((u - cx) * z / f, (v - cy) * z / f, z));
        let sigma_px = 0.7 * (8.0f64 / 0.7).powf(rng.uniform());
        let s = sigma_px * z / f;
        let q = [
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
            1.0,
        ];
        map.means.push([p.x as f32, p.y as f32, p.z as f32]);
        map.rotations.push(q.map(|v| v as f32));
        map.log_scales
            .push([0; 3].map(|_| (s * rng.range(0.5, 2.0)).ln() as f32));
        map.opacity_logits.push(rng.range(-2.0, 3.0) as f32);
        map.colors.push([0; 3].map(|_| rng.uniform() as f32));
        map.created_by_keyframe.push(0);
        map.observation_count.push(0);
    }
    (map, Camera::new(t_cw, k))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let reps: usize = std::env::var("RASTER_BENCH_REPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3)
        .max(1);
    // Optional filter for profiling one case: RASTER_BENCH_ONLY=N.
    let only: Option<usize> = std::env::var("RASTER_BENCH_ONLY")
        .ok()
        .and_then(|s| s.parse().ok());
    let threads = rayon::current_num_threads();
    println!("CPU rasterizer, {threads} rayon threads, median of {reps} runs, times in ms");
    println!(
        "{:>7} {:>9} {:>5} {:>9} {:>8} {:>8} {:>8} {:>9} {:>9} {:>8} {:>8}",
        "N",
        "image",
        "bins",
        "isects",
        "fwd",
        "fwd+pose",
        "fwd+NE",
        "fwd+full",
        "ns/isect",
        "(pose)",
        "(full)"
    );
    let opts = RenderOptions::default();
    for &(w, h) in &[(640u32, 384u32), (1226, 370)] {
        for &n in &[10_000usize, 100_000, 300_000] {
            if only.is_some_and(|o| o != n) {
                continue;
            }
            let (map, cam) = scene(n, w, h, 42 + n as u64);
            let (wu, hu) = (w as usize, h as usize);
            for (rule, rule_name) in [
                (BinningRule::ThreeSigma, "3sig"),
                (BinningRule::Footprint, "foot"),
            ] {
                let mut r = CpuRasterizer::new();
                r.set_binning_rule(rule);
                let mut out = RenderOutput::new(wu, hu).expect("output");
                let mut g = Gradients::default();
                let mut rng = Rng(7);
                let mk = |c: usize, rng: &mut Rng| {
                    let data = (0..wu * hu * c)
                        .map(|_| rng.range(-1e-4, 1e-4) as f32)
                        .collect();
                    ImageF32::from_planar(wu, hu, c, data).expect("image")
                };
                let (gc, gd, go) = (mk(3, &mut rng), mk(1, &mut rng), mk(1, &mut rng));
                let up = OutputGradients {
                    color: Some(&gc),
                    depth: Some(&gd),
                    opacity: Some(&go),
                };
                // Warm-up: grows every buffer.
                r.forward(&map, &cam, &opts, &mut out).expect("forward");
                r.backward(&up, GradientRequest::All, &mut g)
                    .expect("backward");
                let mut time = |request: Option<GradientRequest>| {
                    median(
                        (0..reps)
                            .map(|_| {
                                let t0 = Instant::now();
                                r.forward(&map, &cam, &opts, &mut out).expect("forward");
                                if let Some(req) = request {
                                    r.backward(&up, req, &mut g).expect("backward");
                                }
                                t0.elapsed().as_secs_f64() * 1e3
                            })
                            .collect(),
                    )
                };
                let fwd = time(None);
                let pose = time(Some(GradientRequest::Pose));
                let ones = ImageF32::filled(wu, hu, 3, 1.0).expect("weights");
                let ne = time(Some(GradientRequest::PoseNormalEquations(OutputWeights {
                    color: Some(&ones),
                    ..Default::default()
                })));
                let full = time(Some(GradientRequest::All));
                let isects = out.stats.intersections as f64;
                println!(
                    "{:>7} {:>9} {:>5} {:>9} {:>8.1} {:>8.1} {:>8.1} {:>9.1} {:>9.1} {:>8.1} {:>8.1}",
                    n,
                    format!("{w}x{h}"),
                    rule_name,
                    out.stats.intersections,
                    fwd,
                    pose,
                    ne,
                    full,
                    fwd * 1e6 / isects,
                    pose * 1e6 / isects,
                    full * 1e6 / isects
                );
            }
        }
    }
}
