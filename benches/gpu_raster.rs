//! GPU rasterizer benchmark: forward, forward + pose-only backward and forward + full backward
//! for 10k / 100k / 300k Gaussians at 640x384 and 1226x370 on the adapter the `gpu` backend
//! choice takes, next to the CPU rasterizer on the same scenes in the same run. Prints a table
//! with the adapter's name; asserts nothing.
//!
//! `cargo bench --no-default-features --features gpu --bench gpu_raster`. Environment:
//! `RASTER_BENCH_REPS` (default 3; the median is printed), `RASTER_BENCH_ONLY=N` (one map size),
//! `RASTER_BENCH_SKIP_CPU=1` (GPU only), `RASTER_BENCH_REQUIRE_HW=1` (exit with status 3 at once
//! if the adapter is a CPU-type one such as lavapipe: `scripts/gpu_bench.sh` sets it).
//!
//! GPU times are wall clock per call including every read-back the call does (the forward's
//! images, radii and touch counts; the backward's twist, or all parameter gradients), with the
//! map resident on the GPU (`MapResidency::Explicit`, uploaded once), the fast (atomic)
//! backward and the deterministic one. Scenes: as `benches/rasterizer.rs` (Gaussians over the
//! frustum at depths 2-40, screen sigmas log-uniform in 0.7-8 px).
//!
//! Where the adapter has timestamp queries, the fast rasterizer then runs the same forward +
//! full backward with GPU profiling on (`GpuRasterizer::set_gpu_profiling`), and the table adds
//! the median device time inside its compute passes ("ts fwd", "ts +full"); the wall-clock
//! columns are measured with profiling off. The per-stage breakdown of the last (largest) case
//! follows the table.

use std::time::Instant;

use nalgebra::Vector3;
use opengs_slam::gaussians::GaussianMap;
use opengs_slam::geometry::{Intrinsics, Se3, So3};
use opengs_slam::imgproc::ImageF32;
use opengs_slam::render::CpuRasterizer;
use opengs_slam::render::gpu::{
    BackendChoice, GpuContext, GpuRasterOptions, GpuRasterizer, GpuStageTimings, MapResidency,
    SelectedBackend, select_backend,
};
use opengs_slam::render::{
    Camera, GradientRequest, Gradients, OutputGradients, Rasterizer, RenderOptions, RenderOutput,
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

/// Median wall times (ms) of forward, forward + pose backward, forward + full backward.
fn time_all(
    r: &mut dyn Rasterizer,
    map: &GaussianMap,
    cam: &Camera,
    up: &OutputGradients<'_>,
    reps: usize,
) -> opengs_slam::Result<[f64; 3]> {
    let opts = RenderOptions::default();
    let (w, h) = (cam.width(), cam.height());
    let mut out = RenderOutput::new(w, h)?;
    let mut g = Gradients::default();
    // Warm-up: grows every buffer (and JIT-compiles the pipelines on lavapipe).
    r.forward(map, cam, &opts, &mut out)?;
    r.backward(up, GradientRequest::All, &mut g)?;
    let mut result = [0.0; 3];
    for (slot, request) in [
        None,
        Some(GradientRequest::Pose),
        Some(GradientRequest::All),
    ]
    .into_iter()
    .enumerate()
    {
        let mut times = Vec::with_capacity(reps);
        for _ in 0..reps {
            let t0 = Instant::now();
            r.forward(map, cam, &opts, &mut out)?;
            if let Some(req) = request {
                r.backward(up, req, &mut g)?;
            }
            times.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        result[slot] = median(times);
    }
    Ok(result)
}

/// With GPU profiling on: median device milliseconds of a forward and of a forward + full
/// backward, and the timings of the last forward and backward.
fn time_gpu_stages(
    r: &mut GpuRasterizer,
    map: &GaussianMap,
    cam: &Camera,
    up: &OutputGradients<'_>,
    reps: usize,
) -> opengs_slam::Result<([f64; 2], [GpuStageTimings; 2])> {
    let opts = RenderOptions::default();
    let mut out = RenderOutput::new(cam.width(), cam.height())?;
    let mut g = Gradients::default();
    r.set_gpu_profiling(true)?;
    let (mut fwd, mut full, mut last) = (Vec::new(), Vec::new(), None);
    for _ in 0..reps {
        r.forward(map, cam, &opts, &mut out)?;
        let f = r.last_gpu_timings().cloned();
        r.backward(up, GradientRequest::All, &mut g)?;
        let b = r.last_gpu_timings().cloned();
        let (Some(f), Some(b)) = (f, b) else {
            r.set_gpu_profiling(false)?;
            return Err(opengs_slam::Error::Gpu(
                "a profiled call kept no GPU timings".into(),
            ));
        };
        fwd.push(f.total_ms);
        full.push(f.total_ms + b.total_ms);
        last = Some([f, b]);
    }
    r.set_gpu_profiling(false)?;
    let last = last.ok_or_else(|| opengs_slam::Error::Gpu("no profiled run".into()))?;
    Ok(([median(fwd), median(full)], last))
}

fn env_flag(name: &str) -> bool {
    std::env::var(name).is_ok_and(|v| v == "1")
}

fn main() {
    if let Err(e) = run() {
        eprintln!("gpu_raster bench failed: {e}");
        std::process::exit(1);
    }
}

fn run() -> opengs_slam::Result<()> {
    let reps: usize = std::env::var("RASTER_BENCH_REPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3)
        .max(1);
    let only: Option<usize> = std::env::var("RASTER_BENCH_ONLY")
        .ok()
        .and_then(|s| s.parse().ok());
    let skip_cpu = env_flag("RASTER_BENCH_SKIP_CPU");
    let selection = select_backend(BackendChoice::Gpu)?;
    let SelectedBackend::Gpu(adapter) = selection.backend else {
        return Err(opengs_slam::Error::Unsupported("no wgpu adapter".into()));
    };
    let ctx = GpuContext::new(&adapter)?;
    let caps = ctx.capabilities().clone();
    println!(
        "adapter: {} ({:?}, {:?}, driver {}), subgroups {:?}, f32 atomics {}",
        caps.adapter_name,
        caps.device_type,
        caps.backend,
        caps.driver,
        caps.subgroups,
        caps.float32_atomics
    );
    if env_flag("RASTER_BENCH_REQUIRE_HW") && caps.device_type == wgpu::DeviceType::Cpu {
        eprintln!(
            "adapter '{}' is a CPU-type adapter; RASTER_BENCH_REQUIRE_HW=1 asks for a real GPU",
            caps.adapter_name
        );
        std::process::exit(3);
    }
    println!(
        "CPU rasterizer: {} rayon threads. Median of {reps} runs, wall ms incl. read-back",
        rayon::current_num_threads()
    );
    if !caps.timestamp_queries {
        println!("GPU timestamps: not supported by {}", caps.adapter_name);
    }
    println!(
        "{:>7} {:>9} {:>9} | {:>8} {:>8} {:>8} {:>9} | {:>8} {:>8} | {:>8} {:>8} {:>8}",
        "N",
        "image",
        "isects",
        "gpu fwd",
        "+pose",
        "+full",
        "+full det",
        "ts fwd",
        "ts +full",
        "cpu fwd",
        "+pose",
        "+full"
    );
    let mut fast = GpuRasterizer::new(
        &ctx,
        GpuRasterOptions {
            deterministic: false,
            residency: MapResidency::Explicit,
            ..Default::default()
        },
    )?;
    let mut det = GpuRasterizer::new(
        &ctx,
        GpuRasterOptions {
            deterministic: true,
            residency: MapResidency::Explicit,
            ..Default::default()
        },
    )?;
    let mut breakdown = None;
    for &(w, h) in &[(640u32, 384u32), (1226, 370)] {
        for &n in &[10_000usize, 100_000, 300_000] {
            if only.is_some_and(|o| o != n) {
                continue;
            }
            let (map, cam) = scene(n, w, h, 42 + n as u64);
            let (wu, hu) = (w as usize, h as usize);
            let mut rng = Rng(7);
            let mut mk = |c: usize| {
                let data = (0..wu * hu * c)
                    .map(|_| rng.range(-1e-4, 1e-4) as f32)
                    .collect();
                ImageF32::from_planar(wu, hu, c, data)
            };
            let (gc, gd, go) = (mk(3)?, mk(1)?, mk(1)?);
            let up = OutputGradients {
                color: Some(&gc),
                depth: Some(&gd),
                opacity: Some(&go),
            };
            fast.upload_map(&map)?;
            det.upload_map(&map)?;
            let gpu = time_all(&mut fast, &map, &cam, &up, reps)?;
            let gpu_det = time_all(&mut det, &map, &cam, &up, reps)?;
            let stamps = if caps.timestamp_queries {
                let (totals, last) = time_gpu_stages(&mut fast, &map, &cam, &up, reps)?;
                breakdown = Some((n, w, h, last));
                totals
            } else {
                [f64::NAN; 2]
            };
            let cpu = if skip_cpu {
                [f64::NAN; 3]
            } else {
                time_all(&mut CpuRasterizer::new(), &map, &cam, &up, reps)?
            };
            let isects = {
                let mut out = RenderOutput::new(wu, hu)?;
                fast.forward(&map, &cam, &RenderOptions::default(), &mut out)?;
                out.stats.intersections
            };
            println!(
                "{:>7} {:>9} {:>9} | {:>8.2} {:>8.2} {:>8.2} {:>9.2} | {:>8.2} {:>8.2} | {:>8.1} {:>8.1} {:>8.1}",
                n,
                format!("{w}x{h}"),
                isects,
                gpu[0],
                gpu[1],
                gpu[2],
                gpu_det[2],
                stamps[0],
                stamps[1],
                cpu[0],
                cpu[1],
                cpu[2]
            );
        }
    }
    if let Some((n, w, h, timings)) = breakdown {
        println!("GPU timestamps per stage, N {n} at {w}x{h} (fast backward), device ms:");
        for t in &timings {
            let stages: Vec<String> = t
                .stages
                .iter()
                .map(|s| match s.ms {
                    Some(ms) => format!("{} {ms:.3}", s.name),
                    None => format!("{} n/a", s.name),
                })
                .collect();
            println!(
                "  {:?}: total {:.3} = {}",
                t.call,
                t.total_ms,
                stages.join(", ")
            );
        }
    }
    Ok(())
}
