//! The GPU rasterizer against the CPU reference on the available wgpu adapter (lavapipe in CI):
//! forward outputs, touch counts and statistics, gradients per parameter group (twist and
//! background included), determinism, residency, GPU stage timing and the typed errors.
//!
//! Scenes are small (70x50 pixels, a few hundred Gaussians) so the whole file runs in seconds on
//! lavapipe. Every test holds `prereq::gpu_lock()`; the adapter comes from [`context`], which
//! skips without one (fails under `CI=true`).
//!
//! Tolerances: the GPU evaluates the same f32 formulas as the CPU with the CPU's own `exp`
//! polynomial for the splat, but a shader compiler may contract multiply-adds, and divisions and
//! square roots may differ in the last ulp. So a pixel's values agree to ~1e-5 except where a
//! threshold decision (alpha >= 1/255, the transmittance stop, a touch, a depth tie) flips by an
//! ulp; such flips are rare and bounded, and the tests state both bounds.

use std::time::{Duration, Instant};

use nalgebra::{Vector3, Vector6};

use opengs_slam::Error;
use opengs_slam::gaussians::{Gaussian, GaussianMap};
use opengs_slam::geometry::{Intrinsics, Se3};
use opengs_slam::imgproc::ImageF32;
use opengs_slam::render::CpuRasterizer;
use opengs_slam::render::gpu::{
    BackendChoice, BackendSelection, GpuCall, GpuContext, GpuRasterOptions, GpuRasterizer,
    GpuStageTimings, MapResidency, SelectedBackend, select_backend, stage,
};
use opengs_slam::render::{
    Camera, GradientRequest, Gradients, OutputGradients, OutputWeights, Rasterizer, RenderOptions,
    RenderOutput,
};

use crate::prereq;

fn context() -> Option<GpuContext> {
    let adapter = match select_backend(BackendChoice::Gpu) {
        Ok(BackendSelection {
            backend: SelectedBackend::Gpu(adapter),
            ..
        }) => adapter,
        Ok(_) => return prereq::missing("wgpu adapter"),
        Err(e) => return prereq::missing(&format!("wgpu adapter ({e})")),
    };
    match GpuContext::new(&adapter) {
        Ok(ctx) => Some(ctx),
        Err(e) => prereq::missing(&format!("wgpu adapter (device creation failed: {e})")),
    }
}

fn rasterizer(ctx: &GpuContext, deterministic: bool) -> GpuRasterizer {
    with_options(
        ctx,
        GpuRasterOptions {
            deterministic,
            ..Default::default()
        },
    )
}

fn with_options(ctx: &GpuContext, options: GpuRasterOptions) -> GpuRasterizer {
    GpuRasterizer::new(ctx, options).expect("GPU rasterizer")
}

/// The backward variants: deterministic, fast with the adapter's atomics, fast with CAS.
fn variants() -> [(&'static str, GpuRasterOptions); 3] {
    let base = GpuRasterOptions::default();
    [
        (
            "deterministic",
            GpuRasterOptions {
                deterministic: true,
                ..base
            },
        ),
        ("fast", base),
        (
            "fast, CAS atomics",
            GpuRasterOptions {
                force_cas_atomics: true,
                ..base
            },
        ),
    ]
}

/// SplitMix64.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }
}

struct Scene {
    map: GaussianMap,
    camera: Camera,
    options: RenderOptions,
}

const WIDTH: u32 = 70;
const HEIGHT: u32 = 50;

/// `count` Gaussians seen by a randomly posed camera: most in view at depths 1..6 with screen
/// sigmas of 0.7..6 px, some beyond the image edge (tangent clamp), a few behind the near
/// plane, some with a negative colour channel (rgb clamp) and some nearly opaque.
fn random_scene(seed: u64, count: usize) -> Scene {
    scene_with(seed, count, false)
}

/// Like [`random_scene`]; `dense` keeps every Gaussian in view, larger (2..10 px) and mostly
/// opaque, so tile lists exceed one 256-entry batch and most pixels stop at the transmittance
/// threshold.
fn scene_with(seed: u64, count: usize, dense: bool) -> Scene {
    let mut rng = Rng(seed);
    let f = rng.range(45.0, 60.0);
    let (cx, cy) = (rng.range(32.0, 38.0), rng.range(22.0, 28.0));
    let intrinsics =
        Intrinsics::new(f, f * rng.range(0.95, 1.05), cx, cy, WIDTH, HEIGHT).expect("intrinsics");
    let tau = Vector6::from_fn(|_, _| rng.range(-0.3, 0.3));
    let t_cw = Se3::exp(&tau);
    let t_wc = t_cw.inverse();
    let camera = Camera::new(t_cw, intrinsics);
    let options = RenderOptions {
        background: [
            rng.uniform() as f32,
            rng.uniform() as f32,
            rng.uniform() as f32,
        ],
        near: 0.2,
        fov_clamp_margin: if seed.is_multiple_of(3) {
            None
        } else {
            Some(0.3)
        },
    };
    let mut map = GaussianMap::new();
    for k in 0..count {
        let z = if k % 50 == 7 {
            rng.range(0.05, 0.3)
        } else {
            rng.range(1.0, 6.0)
        };
        let margin = if dense { 0.0 } else { 20.0 };
        let u = rng.range(-margin, f64::from(WIDTH) + margin);
        let v = rng.range(-margin, f64::from(HEIGHT) + margin);
        let p_c = Vector3::new((u - cx) * z / f, (v - cy) * z / f, z);
        let p_w = t_wc.transform_point(&p_c);
        let sigma_px = if dense {
            rng.range(2.0, 10.0)
        } else {
            rng.range(0.7, 6.0)
        };
        let sigma = sigma_px * z / f;
        let log_scale = [0; 3].map(|_| (sigma * rng.range(0.4, 2.0)).ln() as f32);
        let q = [0; 4].map(|_| rng.range(-1.0, 1.0) as f32);
        let logit = if dense {
            rng.range(0.0, 6.0)
        } else if k % 11 == 3 {
            rng.range(4.0, 8.0)
        } else {
            rng.range(-2.0, 3.0)
        };
        let mut color = [0; 3].map(|_| rng.range(0.0, 1.0) as f32);
        if k % 13 == 5 {
            color[1] = -0.2;
        }
        map.push(
            Gaussian {
                mean: [p_w.x as f32, p_w.y as f32, p_w.z as f32],
                rotation_wxyz: q,
                log_scale,
                opacity_logit: logit as f32,
                color,
            },
            0,
        )
        .expect("valid Gaussian");
    }
    Scene {
        map,
        camera,
        options,
    }
}

struct Upstream {
    color: ImageF32,
    depth: ImageF32,
    opacity: ImageF32,
}

impl Upstream {
    fn random(seed: u64) -> Self {
        let mut rng = Rng(seed ^ 0xabcdef);
        let (w, h) = (WIDTH as usize, HEIGHT as usize);
        let mut plane = |c: usize, scale: f64| {
            let data = (0..w * h * c)
                .map(|_| (rng.range(-1.0, 1.0) * scale) as f32)
                .collect();
            ImageF32::from_planar(w, h, c, data).expect("upstream image")
        };
        Upstream {
            color: plane(3, 1.0),
            depth: plane(1, 0.3),
            opacity: plane(1, 1.0),
        }
    }

    fn grads(&self) -> OutputGradients<'_> {
        OutputGradients {
            color: Some(&self.color),
            depth: Some(&self.depth),
            opacity: Some(&self.opacity),
        }
    }
}

/// Norm-relative difference |a - b| / |b| of two flattened vectors.
fn rel(a: impl Iterator<Item = f64>, b: impl Iterator<Item = f64>) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for (x, y) in a.zip(b) {
        num += (x - y) * (x - y);
        den += y * y;
    }
    (num / den.max(1e-300)).sqrt()
}

fn flat<const N: usize>(v: &[[f32; N]]) -> impl Iterator<Item = f64> + '_ {
    v.iter().flat_map(|a| a.iter().map(|&x| f64::from(x)))
}

fn flat1(v: &[f32]) -> impl Iterator<Item = f64> + '_ {
    v.iter().map(|&x| f64::from(x))
}

/// Per output plane: (largest difference, fraction of values differing by more than 1e-4).
fn plane_diff(a: &ImageF32, b: &ImageF32) -> (f64, f64) {
    let mut worst = 0.0f64;
    let mut off = 0usize;
    for (x, y) in a.data().iter().zip(b.data()) {
        let d = f64::from((x - y).abs());
        worst = worst.max(d);
        if d > 1e-4 {
            off += 1;
        }
    }
    (worst, off as f64 / a.data().len() as f64)
}

fn render_both(
    gpu: &mut GpuRasterizer,
    scene: &Scene,
) -> (RenderOutput, RenderOutput, CpuRasterizer) {
    let mut cpu = CpuRasterizer::new();
    let want = cpu
        .render(&scene.map, &scene.camera, &scene.options)
        .expect("CPU forward");
    let got = gpu
        .render(&scene.map, &scene.camera, &scene.options)
        .expect("GPU forward");
    (got, want, cpu)
}

#[test]
fn forward_matches_the_cpu_rasterizer_on_random_scenes() {
    let _lock = prereq::gpu_lock();
    let Some(ctx) = context() else { return };
    let mut gpu = rasterizer(&ctx, false);
    let (mut worst_max, mut worst_frac) = ([0.0f64; 3], [0.0f64; 3]);
    let (mut touched_off, mut touched_total, mut radii_off) = (0usize, 0usize, 0usize);
    for seed in 1..=6 {
        let scene = random_scene(seed, 400);
        let (got, want, _) = render_both(&mut gpu, &scene);
        assert_eq!(got.stats, want.stats, "seed {seed}: statistics");
        assert!(want.stats.visible > 200, "seed {seed}: {:?}", want.stats);
        for (k, (a, b)) in [
            (&got.color, &want.color),
            (&got.depth, &want.depth),
            (&got.opacity, &want.opacity),
        ]
        .into_iter()
        .enumerate()
        {
            let (m, f) = plane_diff(a, b);
            worst_max[k] = worst_max[k].max(m);
            worst_frac[k] = worst_frac[k].max(f);
        }
        radii_off += got
            .radii
            .iter()
            .zip(&want.radii)
            .filter(|(a, b)| a != b)
            .count();
        for (a, b) in got.touched.iter().zip(&want.touched) {
            assert!(a.abs_diff(*b) <= 1, "seed {seed}: touched {a} vs {b}");
            touched_off += usize::from(a != b);
        }
        touched_total += got.touched.len();
    }
    println!(
        "forward parity: max |diff| colour {:.2e} depth {:.2e} opacity {:.2e}; \
         worst fraction > 1e-4: {:.2e} {:.2e} {:.2e}; touched differ {touched_off}/{touched_total}; \
         radii differ {radii_off}",
        worst_max[0], worst_max[1], worst_max[2], worst_frac[0], worst_frac[1], worst_frac[2]
    );
    // A flipped threshold moves a pixel by at most one splat's alpha T (colour <= 1, depth <= 6
    // scene units); almost all pixels agree to 1e-4.
    assert!(worst_max[0] < 0.1 && worst_max[2] < 0.1, "{worst_max:?}");
    assert!(worst_max[1] < 0.6, "{worst_max:?}");
    assert!(worst_frac.iter().all(|&f| f < 2e-3), "{worst_frac:?}");
    assert!(
        touched_off * 1000 <= touched_total,
        "{touched_off} of {touched_total} touch counts differ"
    );
    assert_eq!(radii_off, 0);
}

/// Gradients of both rasterizers for the same scene and upstream.
fn gradients_both(gpu: &mut GpuRasterizer, scene: &Scene, seed: u64) -> (Gradients, Gradients) {
    let (_, _, mut cpu) = render_both(gpu, scene);
    let up = Upstream::random(seed);
    let mut want = Gradients::default();
    cpu.backward(&up.grads(), GradientRequest::All, &mut want)
        .expect("CPU backward");
    let mut got = Gradients::default();
    gpu.backward(&up.grads(), GradientRequest::All, &mut got)
        .expect("GPU backward");
    (got, want)
}

/// Norm-relative errors: means, rotations, log-scales, opacity logits, colours, NDC norms,
/// twist, background.
fn group_errors(got: &Gradients, want: &Gradients) -> [f64; 8] {
    [
        rel(flat(&got.means), flat(&want.means)),
        rel(flat(&got.rotations), flat(&want.rotations)),
        rel(flat(&got.log_scales), flat(&want.log_scales)),
        rel(flat1(&got.opacity_logits), flat1(&want.opacity_logits)),
        rel(flat(&got.colors), flat(&want.colors)),
        rel(flat1(&got.mean2d_ndc_norm), flat1(&want.mean2d_ndc_norm)),
        rel(got.pose.iter().copied(), want.pose.iter().copied()),
        rel(
            got.background.iter().copied(),
            want.background.iter().copied(),
        ),
    ]
}

#[test]
fn backward_matches_the_cpu_rasterizer_per_parameter_group() {
    let _lock = prereq::gpu_lock();
    let Some(ctx) = context() else { return };
    let names = [
        "means",
        "rotations",
        "log_scales",
        "opacity_logits",
        "colors",
        "mean2d_ndc_norm",
        "pose",
        "background",
    ];
    for (variant, options) in variants() {
        let mut gpu = with_options(&ctx, options);
        let mut worst = [0.0f64; 8];
        for seed in 1..=4 {
            let scene = random_scene(seed + 10, 300);
            let (got, want) = gradients_both(&mut gpu, &scene, seed);
            assert_eq!(got.means.len(), scene.map.len());
            for (w, e) in worst.iter_mut().zip(group_errors(&got, &want)) {
                *w = w.max(e);
            }
        }
        println!(
            "backward parity ({variant}, native f32 atomics {}): norm-relative errors",
            gpu.native_float_atomics()
        );
        for (name, e) in names.iter().zip(worst) {
            println!("  {name:>16}: {e:.2e}");
        }
        for (name, e) in names.iter().zip(worst) {
            assert!(e < 2e-3, "{name}: norm-relative error {e:.2e}");
        }
    }
}

#[test]
fn dense_scenes_with_long_tile_lists_and_early_stops_match() {
    let _lock = prereq::gpu_lock();
    let Some(ctx) = context() else { return };
    for (variant, options) in variants() {
        let mut gpu = with_options(&ctx, options);
        let scene = scene_with(71, 2500, true);
        let (got, want, mut cpu) = render_both(&mut gpu, &scene);
        assert_eq!(got.stats, want.stats);
        let tiles = WIDTH.div_ceil(16) * HEIGHT.div_ceil(16);
        // More than one 256-entry batch per tile on average.
        assert!(
            want.stats.intersections > 300 * tiles as usize,
            "{:?}",
            want.stats
        );
        // Most pixels stopped at the transmittance threshold.
        let opaque = want.opacity.data().iter().filter(|&&o| o > 0.999).count();
        assert!(
            opaque * 2 > want.opacity.data().len(),
            "{opaque} opaque pixels"
        );
        let mut worst = [0.0f64; 3];
        for (k, (a, b)) in [
            (&got.color, &want.color),
            (&got.depth, &want.depth),
            (&got.opacity, &want.opacity),
        ]
        .into_iter()
        .enumerate()
        {
            let (m, f) = plane_diff(a, b);
            worst[k] = m;
            assert!(
                f < 2e-3,
                "plane {k}: {f:.2e} of the values differ by > 1e-4"
            );
        }
        let touched_off = got
            .touched
            .iter()
            .zip(&want.touched)
            .filter(|(a, b)| a != b)
            .count();
        assert!(touched_off * 1000 <= got.touched.len(), "{touched_off}");
        let up = Upstream::random(71);
        let mut g = Gradients::default();
        gpu.backward(&up.grads(), GradientRequest::All, &mut g)
            .expect("GPU backward");
        let mut w = Gradients::default();
        cpu.backward(&up.grads(), GradientRequest::All, &mut w)
            .expect("CPU backward");
        let e = group_errors(&g, &w);
        println!(
            "dense scene ({variant}, {} intersections): max |diff| colour \
             {:.2e} depth {:.2e} opacity {:.2e}; gradient errors {:?}",
            want.stats.intersections,
            worst[0],
            worst[1],
            worst[2],
            e.map(|x| format!("{x:.1e}"))
        );
        assert!(e.iter().all(|&x| x < 2e-3), "{e:?}");
    }
}

#[test]
fn pose_request_gives_the_full_requests_twist() {
    let _lock = prereq::gpu_lock();
    let Some(ctx) = context() else { return };
    let mut gpu = rasterizer(&ctx, false);
    let scene = random_scene(21, 300);
    let up = Upstream::random(21);
    gpu.render(&scene.map, &scene.camera, &scene.options)
        .expect("forward");
    let mut full = Gradients::default();
    gpu.backward(&up.grads(), GradientRequest::All, &mut full)
        .expect("full backward");
    let mut pose = Gradients::default();
    gpu.backward(&up.grads(), GradientRequest::Pose, &mut pose)
        .expect("pose backward");
    assert!(pose.means.is_empty() && pose.colors.is_empty());
    let e = rel(pose.pose.iter().copied(), full.pose.iter().copied());
    assert!(e < 1e-5, "twist differs by {e:.2e}");
    assert!(full.pose.norm() > 0.0);
    let mut cpu = CpuRasterizer::new();
    cpu.render(&scene.map, &scene.camera, &scene.options)
        .expect("CPU forward");
    let mut want = Gradients::default();
    cpu.backward(&up.grads(), GradientRequest::Pose, &mut want)
        .expect("CPU pose backward");
    let e = rel(pose.pose.iter().copied(), want.pose.iter().copied());
    println!("pose-only twist vs CPU: norm-relative {e:.2e}");
    assert!(e < 2e-3, "twist vs CPU {e:.2e}");
}

#[test]
fn pose_normal_equations_match_the_cpu_rasterizer() {
    let _lock = prereq::gpu_lock();
    let Some(ctx) = context() else { return };
    let mut gpu = rasterizer(&ctx, false);
    let mut worst = [0.0f64; 2];
    for seed in 1..=3 {
        let scene = random_scene(80 + seed, 300);
        let (_, _, mut cpu) = render_both(&mut gpu, &scene);
        let up = Upstream::random(80 + seed);
        // Positive weights: squares of the random upstream images, plus a constant.
        let square = |img: &ImageF32| {
            let data = img.data().iter().map(|v| v * v + 0.1).collect();
            ImageF32::from_planar(img.width(), img.height(), img.channels(), data).expect("weights")
        };
        let (wc, wd, wo) = (square(&up.color), square(&up.depth), square(&up.opacity));
        let weights = OutputWeights {
            color: Some(&wc),
            depth: Some(&wd),
            opacity: Some(&wo),
        };
        let mut want = Gradients::default();
        cpu.backward(
            &up.grads(),
            GradientRequest::PoseNormalEquations(weights),
            &mut want,
        )
        .expect("CPU normal equations");
        let mut got = Gradients::default();
        gpu.backward(
            &up.grads(),
            GradientRequest::PoseNormalEquations(weights),
            &mut got,
        )
        .expect("GPU normal equations");
        let (Some(h_got), Some(h_want)) = (got.pose_hessian, want.pose_hessian) else {
            panic!("no J^T W J returned");
        };
        assert!(h_want.norm() > 0.0);
        worst[0] = worst[0].max(rel(h_got.iter().copied(), h_want.iter().copied()));
        worst[1] = worst[1].max(rel(got.pose.iter().copied(), want.pose.iter().copied()));
        assert!(got.means.is_empty());
    }
    println!(
        "normal equations vs CPU: J^T W J norm-relative {:.2e}, twist {:.2e}",
        worst[0], worst[1]
    );
    assert!(worst[0] < 2e-3 && worst[1] < 2e-3, "{worst:?}");
}

#[test]
fn deterministic_backward_repeats_bit_for_bit() {
    let _lock = prereq::gpu_lock();
    let Some(ctx) = context() else { return };
    let mut gpu = rasterizer(&ctx, true);
    let scene = random_scene(31, 400);
    let up = Upstream::random(31);
    let mut runs = Vec::new();
    for _ in 0..3 {
        let out = gpu
            .render(&scene.map, &scene.camera, &scene.options)
            .expect("forward");
        let mut g = Gradients::default();
        gpu.backward(&up.grads(), GradientRequest::All, &mut g)
            .expect("backward");
        runs.push((out, g));
    }
    for (out, g) in &runs[1..] {
        assert_eq!(out, &runs[0].0, "forward differs between runs");
        assert_eq!(g, &runs[0].1, "gradients differ between runs");
    }
}

#[test]
fn invalid_gaussians_are_culled_and_counted_like_the_cpu() {
    let _lock = prereq::gpu_lock();
    let Some(ctx) = context() else { return };
    let mut gpu = rasterizer(&ctx, true);
    let mut scene = random_scene(41, 120);
    scene.map.means[3][1] = f32::NAN;
    scene.map.log_scales[8][0] = f32::NEG_INFINITY;
    scene.map.rotations[12] = [1e-13, 0.0, 0.0, 0.0];
    scene.map.colors[20][2] = f32::INFINITY;
    scene.map.log_scales[25] = [-60.0; 3];
    scene.map.opacity_logits[30] = 100.0;
    scene.map.opacity_logits[31] = -100.0;
    let (got, want, mut cpu) = render_both(&mut gpu, &scene);
    assert_eq!(got.stats, want.stats);
    assert_eq!(got.stats.culled_invalid, 4);
    assert!(got.color.data().iter().all(|v| v.is_finite()));
    let (m, _) = plane_diff(&got.color, &want.color);
    assert!(m < 0.1, "colour differs by {m}");
    let up = Upstream::random(41);
    let mut g = Gradients::default();
    gpu.backward(&up.grads(), GradientRequest::All, &mut g)
        .expect("GPU backward");
    let mut w = Gradients::default();
    cpu.backward(&up.grads(), GradientRequest::All, &mut w)
        .expect("CPU backward");
    for i in [3usize, 8, 12, 20] {
        assert_eq!(g.means[i], [0.0; 3], "Gaussian {i}");
        assert_eq!(g.opacity_logits[i], 0.0, "Gaussian {i}");
    }
    assert!(g.means.iter().flatten().all(|v| v.is_finite()));
    let e = group_errors(&g, &w);
    assert!(e.iter().all(|&x| x < 2e-3), "{e:?}");
}

#[test]
fn explicit_residency_renders_the_uploaded_changes() {
    let _lock = prereq::gpu_lock();
    let Some(ctx) = context() else { return };
    let mut scene = random_scene(51, 200);
    let mut resident = rasterizer(&ctx, true);
    resident.set_residency(MapResidency::Explicit);
    // Nothing uploaded yet: a typed error, not a stale render.
    assert!(matches!(
        resident.render(&scene.map, &scene.camera, &scene.options),
        Err(Error::InvalidState(_))
    ));
    resident.upload_map(&scene.map).expect("upload");
    let first = resident
        .render(&scene.map, &scene.camera, &scene.options)
        .expect("forward");
    // Change a range, append Gaussians, upload only what changed.
    for i in 40..60 {
        scene.map.colors[i] = [0.9, 0.1, 0.4];
        scene.map.means[i][2] += 0.1;
    }
    let extra = random_scene(52, 30);
    for i in 0..extra.map.len() {
        let g = extra.map.get(i).expect("Gaussian");
        scene.map.push(g, 1).expect("push");
    }
    assert!(matches!(
        resident.render(&scene.map, &scene.camera, &scene.options),
        Err(Error::InvalidState(_))
    ));
    assert!(resident.update_gaussians(&scene.map, 40..200).is_err());
    resident
        .update_gaussians(&scene.map, 40..scene.map.len())
        .expect("update");
    let updated = resident
        .render(&scene.map, &scene.camera, &scene.options)
        .expect("forward");
    let mut fresh = rasterizer(&ctx, true);
    let want = fresh
        .render(&scene.map, &scene.camera, &scene.options)
        .expect("forward");
    assert_eq!(updated, want);
    assert_ne!(updated.color, first.color);
}

#[test]
fn steady_state_reallocates_nothing() {
    let _lock = prereq::gpu_lock();
    let Some(ctx) = context() else { return };
    let mut gpu = rasterizer(&ctx, true);
    let scene = random_scene(91, 300);
    let up = Upstream::random(91);
    let mut out = RenderOutput::new(WIDTH as usize, HEIGHT as usize).expect("output");
    let mut g = Gradients::default();
    let mut frame = |gpu: &mut GpuRasterizer| {
        gpu.forward(&scene.map, &scene.camera, &scene.options, &mut out)
            .expect("forward");
        gpu.backward(&up.grads(), GradientRequest::All, &mut g)
            .expect("backward");
        gpu.backward(&up.grads(), GradientRequest::Pose, &mut g)
            .expect("pose backward");
    };
    frame(&mut gpu);
    let (grown, bytes) = (gpu.buffer_reallocations(), gpu.gpu_bytes());
    for _ in 0..3 {
        frame(&mut gpu);
    }
    assert_eq!(gpu.buffer_reallocations(), grown);
    assert_eq!(gpu.gpu_bytes(), bytes);
    println!("steady state: {grown} reallocations during warm-up, {bytes} bytes held");
}

#[test]
fn typed_errors_and_empty_maps() {
    let _lock = prereq::gpu_lock();
    let Some(ctx) = context() else { return };
    let mut gpu = rasterizer(&ctx, false);
    let scene = random_scene(61, 50);
    let up = Upstream::random(61);
    let mut g = Gradients::default();
    assert!(matches!(
        gpu.backward(&up.grads(), GradientRequest::Pose, &mut g),
        Err(Error::InvalidState(_))
    ));
    gpu.render(&scene.map, &scene.camera, &scene.options)
        .expect("forward");
    let small_w = ImageF32::zeros(10, 10, 1).expect("image");
    let weights = OutputWeights {
        depth: Some(&small_w),
        ..Default::default()
    };
    assert!(matches!(
        gpu.backward(
            &up.grads(),
            GradientRequest::PoseNormalEquations(weights),
            &mut g
        ),
        Err(Error::SizeMismatch { .. })
    ));
    let small = ImageF32::zeros(10, 10, 3).expect("image");
    let bad = OutputGradients {
        color: Some(&small),
        ..Default::default()
    };
    assert!(gpu.backward(&bad, GradientRequest::Pose, &mut g).is_err());

    let empty = GaussianMap::new();
    let out = gpu
        .render(&empty, &scene.camera, &scene.options)
        .expect("empty forward");
    let bg = scene.options.background;
    let npix = out.depth.data().len();
    for (plane, &b) in out.color.data().chunks(npix).zip(&bg) {
        assert!(plane.iter().all(|&v| v == b));
    }
    assert!(out.opacity.data().iter().all(|&v| v == 0.0));
    gpu.backward(&up.grads(), GradientRequest::All, &mut g)
        .expect("empty backward");
    assert!(g.means.is_empty());
    assert_eq!(g.pose, Vector6::zeros());
    // dL/dbackground = sum of dL/dC where nothing covers the image.
    let want: f64 = up.color.data()[..npix].iter().map(|&v| f64::from(v)).sum();
    assert!((g.background[0] - want).abs() < 1e-3 * want.abs().max(1.0));
}

/// One forward, a full backward and a normal-equation backward; with profiling on, each call's
/// GPU timings with the wall time measured around it.
struct ProfiledFrame {
    out: RenderOutput,
    all: Gradients,
    normal: Gradients,
    timings: Vec<(GpuStageTimings, Duration)>,
}

fn profiled_frame(gpu: &mut GpuRasterizer, scene: &Scene, up: &Upstream) -> ProfiledFrame {
    let (w, h) = (WIDTH as usize, HEIGHT as usize);
    let ones = |c: usize| ImageF32::from_planar(w, h, c, vec![1.0; w * h * c]).expect("weights");
    let (wc, wo) = (ones(3), ones(1));
    let weights = OutputWeights {
        color: Some(&wc),
        depth: None,
        opacity: Some(&wo),
    };
    let mut out = RenderOutput::new(WIDTH as usize, HEIGHT as usize).expect("output");
    let (mut all, mut normal) = (Gradients::default(), Gradients::default());
    let mut timings = Vec::new();
    let mut timed = |gpu: &mut GpuRasterizer, call: &mut dyn FnMut(&mut GpuRasterizer)| {
        let start = Instant::now();
        call(gpu);
        let wall = start.elapsed();
        if let Some(t) = gpu.last_gpu_timings() {
            timings.push((t.clone(), wall));
        }
    };
    timed(gpu, &mut |gpu| {
        gpu.forward(&scene.map, &scene.camera, &scene.options, &mut out)
            .expect("forward")
    });
    timed(gpu, &mut |gpu| {
        gpu.backward(&up.grads(), GradientRequest::All, &mut all)
            .expect("backward")
    });
    timed(gpu, &mut |gpu| {
        gpu.backward(
            &up.grads(),
            GradientRequest::PoseNormalEquations(weights),
            &mut normal,
        )
        .expect("normal-equation backward")
    });
    ProfiledFrame {
        out,
        all,
        normal,
        timings,
    }
}

#[test]
fn gpu_profiling_times_every_stage_and_changes_no_output() {
    let _lock = prereq::gpu_lock();
    let Some(ctx) = context() else { return };
    let adapter = ctx.capabilities().adapter_name.clone();
    // Deterministic, so the profiled and unprofiled gradients can be compared bit for bit.
    let mut gpu = rasterizer(&ctx, true);
    let scene = random_scene(41, 300);
    let up = Upstream::random(41);
    let plain = profiled_frame(&mut gpu, &scene, &up);
    assert!(plain.timings.is_empty(), "timings without profiling");
    assert!(!gpu.gpu_profiling());
    if !ctx.capabilities().timestamp_queries {
        assert!(matches!(
            gpu.set_gpu_profiling(true),
            Err(Error::Unsupported(_))
        ));
        assert!(!gpu.gpu_profiling());
        println!("GPU timestamps: not supported by {adapter}");
        return;
    }
    gpu.set_gpu_profiling(true).expect("profiling on");
    assert!(gpu.gpu_profiling());
    let reallocations = gpu.buffer_reallocations();
    let mut profiled = profiled_frame(&mut gpu, &scene, &up);
    // A second profiled frame reuses the query set and changes nothing either.
    let again = profiled_frame(&mut gpu, &scene, &up);
    assert_eq!(gpu.buffer_reallocations(), reallocations);

    let bits = |img: &ImageF32| img.data().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    for frame in [&profiled, &again] {
        assert_eq!(frame.out, plain.out, "profiling changed the forward");
        for (a, b) in [
            (&frame.out.color, &plain.out.color),
            (&frame.out.depth, &plain.out.depth),
            (&frame.out.opacity, &plain.out.opacity),
        ] {
            assert!(
                bits(a) == bits(b),
                "profiling changed an output plane's bits"
            );
        }
        assert_eq!(frame.all, plain.all, "profiling changed the gradients");
        assert_eq!(
            frame.normal, plain.normal,
            "profiling changed the normal equations"
        );
        assert_eq!(frame.timings.len(), 3, "a call kept no timings");
    }
    let expected: [(GpuCall, &[&str]); 3] = [
        (
            GpuCall::Forward,
            &[
                stage::PROJECT,
                stage::PREFIX_SUM,
                stage::KEYS,
                stage::SORT,
                stage::RANGES,
                stage::RASTERIZE,
            ],
        ),
        (
            GpuCall::Backward,
            &[
                stage::BACKWARD,
                stage::PROJECTION_BACKWARD,
                stage::REDUCTIONS,
            ],
        ),
        (
            GpuCall::Backward,
            &[
                stage::BACKWARD,
                stage::PROJECTION_BACKWARD,
                stage::NORMAL_EQUATIONS,
                stage::REDUCTIONS,
            ],
        ),
    ];
    for ((timings, wall), (call, stages)) in profiled.timings.iter().zip(expected) {
        let names: Vec<&str> = timings.stages.iter().map(|s| s.name).collect();
        assert_eq!(timings.call, call);
        assert_eq!(names, stages, "{call:?} stages");
        assert!(timings.ns_per_tick > 0.0);
        for s in &timings.stages {
            let ms =
                s.ms.unwrap_or_else(|| panic!("{call:?} {} unmeasured", s.name));
            assert!(ms.is_finite() && ms >= 0.0, "{call:?} {}: {ms} ms", s.name);
        }
        // Two sorts; emission and tile keys are separate submissions.
        if call == GpuCall::Forward {
            assert_eq!(timings.stages[2].passes, 2);
            assert_eq!(timings.stages[3].passes, 2);
        }
        let wall_ms = wall.as_secs_f64() * 1e3;
        assert!(timings.complete());
        assert!(
            timings.total_ms > 0.0,
            "{call:?}: total {}",
            timings.total_ms
        );
        // The passes run inside the call; the slack covers two clocks' rounding.
        assert!(
            timings.total_ms <= wall_ms * 1.01 + 0.1,
            "{call:?}: GPU {} ms > wall {wall_ms} ms",
            timings.total_ms
        );
        let sum: f64 = timings.stages.iter().filter_map(|s| s.ms).sum();
        assert!((sum - timings.total_ms).abs() <= 1e-12 * sum.max(1.0));
        println!(
            "{adapter} {call:?}: GPU {:.3} ms of {wall_ms:.3} ms wall; {}",
            timings.total_ms,
            timings
                .stages
                .iter()
                .map(|s| format!("{} {:.3}", s.name, s.ms.unwrap_or(f64::NAN)))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    profiled.timings.clear();

    gpu.set_gpu_profiling(false).expect("profiling off");
    assert!(gpu.last_gpu_timings().is_none());
    let off = profiled_frame(&mut gpu, &scene, &up);
    assert!(off.timings.is_empty());
    assert_eq!(off.out, plain.out);
    assert_eq!(off.all, plain.all);
}
