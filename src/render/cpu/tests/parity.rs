//! The `f32` production path against the `f64` path; determinism across thread counts; buffer
//! reuse across frames of different sizes.

use super::{MapF64, Rng, backward64, forward64, random_scene};
use crate::gaussians::GaussianMap;
use crate::imgproc::ImageF32;
use crate::render::cpu::{CpuRasterizer, Engine};
use crate::render::{
    Camera, GradientRequest, Gradients, OutputGradients, Rasterizer, RenderOptions, RenderOutput,
};

/// Norm-relative difference of two flattened vectors.
fn rel(a: impl Iterator<Item = f64>, b: impl Iterator<Item = f64>) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for (x, y) in a.zip(b) {
        num += (x - y) * (x - y);
        den += y * y;
    }
    (num / den.max(1e-300)).sqrt()
}

fn flat<const N: usize, T: Copy + Into<f64>>(v: &[[T; N]]) -> impl Iterator<Item = f64> + '_ {
    v.iter().flat_map(|a| a.iter().map(|&x| x.into()))
}

struct Upstream32 {
    color: ImageF32,
    depth: ImageF32,
    opacity: ImageF32,
}

impl Upstream32 {
    fn random(rng: &mut Rng, w: usize, h: usize) -> Self {
        let mut gen_img = |c: usize, scale: f64| {
            let data = (0..w * h * c)
                .map(|_| (rng.range(-1.0, 1.0) * scale) as f32)
                .collect();
            ImageF32::from_planar(w, h, c, data).expect("upstream image")
        };
        Self {
            color: gen_img(3, 1.0),
            depth: gen_img(1, 0.3),
            opacity: gen_img(1, 1.0),
        }
    }
    fn grads(&self) -> OutputGradients<'_> {
        OutputGradients {
            color: Some(&self.color),
            depth: Some(&self.depth),
            opacity: Some(&self.opacity),
        }
    }
    fn as_loss(&self) -> super::LinearLoss {
        let f = |i: &ImageF32| i.data().iter().map(|&v| f64::from(v)).collect();
        super::LinearLoss {
            color: f(&self.color),
            depth: f(&self.depth),
            opacity: f(&self.opacity),
        }
    }
}

#[test]
fn f32_path_agrees_with_f64_path() {
    let mut worst = [0.0f64; 3];
    let mut worst_grad = [0.0f64; 8];
    for seed in 1..=6 {
        let scene = random_scene(seed);
        let map32 = scene.map.to_f32();
        let map64 = MapF64::from_f32(&map32);
        let (w, h) = (scene.cam.width(), scene.cam.height());
        let mut rng = Rng::new(seed + 100);
        let up = Upstream32::random(&mut rng, w, h);

        let mut r32 = CpuRasterizer::new();
        let mut out = RenderOutput::new(w, h).expect("output");
        r32.forward(&map32, &scene.cam, &scene.opts, &mut out)
            .expect("f32 forward");
        let mut e64 = Engine::<f64>::default();
        let f64_frame = forward64(&mut e64, &map64, &scene.cam, &scene.opts);
        assert_eq!(
            r32.engine.structure(),
            e64.structure(),
            "seed {seed}: f32 and f64 took different decisions"
        );
        let max_diff = |a: &[f32], b: &[f64]| {
            a.iter()
                .zip(b)
                .map(|(x, y)| (f64::from(*x) - y).abs())
                .fold(0.0, f64::max)
        };
        worst[0] = worst[0].max(max_diff(out.color.data(), &f64_frame.color));
        worst[1] = worst[1].max(max_diff(out.depth.data(), &f64_frame.depth));
        worst[2] = worst[2].max(max_diff(out.opacity.data(), &f64_frame.opacity));

        let mut g32 = Gradients::default();
        r32.backward(&up.grads(), GradientRequest::All, &mut g32)
            .expect("f32 backward");
        let g64 = backward64(&mut e64, &up.as_loss(), crate::render::cpu::Request::All);
        let errs = [
            rel(flat(&g32.means), flat(&g64.means)),
            rel(flat(&g32.rotations), flat(&g64.rotations)),
            rel(flat(&g32.log_scales), flat(&g64.log_scales)),
            rel(
                g32.opacity_logits.iter().map(|&v| f64::from(v)),
                g64.opacity_logits.iter().copied(),
            ),
            rel(flat(&g32.colors), flat(&g64.colors)),
            rel(g32.pose.iter().copied(), g64.pose.iter().copied()),
            rel(
                g32.background.iter().copied(),
                g64.background.iter().copied(),
            ),
        ];
        for (w, e) in worst_grad.iter_mut().zip(errs) {
            *w = w.max(e);
        }
        // The normal equations agree too.
        let weights = crate::render::OutputWeights {
            color: Some(&up.color),
            depth: Some(&up.depth),
            opacity: Some(&up.opacity),
        };
        let mut gn = Gradients::default();
        r32.backward(
            &up.grads(),
            GradientRequest::PoseNormalEquations(weights),
            &mut gn,
        )
        .expect("normal equations");
        let loss = up.as_loss();
        let gn64 = backward64(
            &mut e64,
            &loss,
            crate::render::cpu::Request::PoseNormalEquations(loss.upstream()),
        );
        let (h32, h64) = (
            gn.pose_hessian.expect("hessian"),
            gn64.pose_hessian.expect("hessian"),
        );
        let dh = (h32 - h64).norm() / h64.norm();
        worst_grad[7] = worst_grad[7].max(dh);
        // The cheap pose-only path gives the same twist.
        let mut gp = Gradients::default();
        r32.backward(&up.grads(), GradientRequest::Pose, &mut gp)
            .expect("pose backward");
        let d = rel(gp.pose.iter().copied(), g32.pose.iter().copied());
        assert!(d < 1e-5, "seed {seed}: pose-only vs full twist (f32) {d:e}");
        assert!(gp.means.is_empty());
    }
    eprintln!(
        "f32 vs f64 forward max |diff|: colour {:.2e} depth {:.2e} opacity {:.2e}",
        worst[0], worst[1], worst[2]
    );
    eprintln!(
        "f32 vs f64 gradients norm-relative: mean {:.2e} rotation {:.2e} log_scale {:.2e} \
         opacity {:.2e} colour {:.2e} pose {:.2e} background {:.2e} J^T W J {:.2e}",
        worst_grad[0],
        worst_grad[1],
        worst_grad[2],
        worst_grad[3],
        worst_grad[4],
        worst_grad[5],
        worst_grad[6],
        worst_grad[7]
    );
    assert!(
        worst[0] < 5e-6 && worst[2] < 5e-6,
        "colour/opacity {worst:?}"
    );
    assert!(worst[1] < 2e-5, "depth {}", worst[1]);
    for e in worst_grad {
        assert!(e < 2e-5, "gradients {worst_grad:?}");
    }
}

/// A larger scene for the parallel paths: `n` Gaussians spread over a `w x h` view.
pub(crate) fn wide_scene(seed: u64, n: usize, w: u32, h: u32) -> (GaussianMap, Camera) {
    let mut rng = Rng::new(seed);
    let f = f64::from(w) * 0.8;
    let (cx, cy) = (f64::from(w) / 2.0 - 0.3, f64::from(h) / 2.0 + 0.2);
    let t_cw = super::random_pose(&mut rng);
    let cam = super::camera(t_cw, f, cx, cy, w, h);
    let mut map = MapF64::default();
    for _ in 0..n {
        let u = rng.range(-10.0, f64::from(w) + 10.0);
        let v = rng.range(-10.0, f64::from(h) + 10.0);
        let z = rng.range(1.0, 8.0);
        let p_c = nalgebra::Vector3::new((u - cx) * z / f, (v - cy) * z / f, z);
        let s = rng.range(0.5, 8.0) * z / f;
        let log_scale = [0; 3].map(|_| (s * rng.range(0.5, 2.0)).ln());
        let color = [0; 3].map(|_| rng.range(0.0, 1.0));
        let q = super::random_quaternion(&mut rng);
        map.push(super::gaussian_at(
            &t_cw,
            p_c,
            q,
            log_scale,
            rng.range(-2.0, 3.0),
            color,
        ));
    }
    (map.to_f32(), cam)
}

fn render_and_grads(
    r: &mut CpuRasterizer,
    map: &GaussianMap,
    cam: &Camera,
    up: &Upstream32,
) -> (RenderOutput, Gradients, Gradients) {
    let opts = RenderOptions::default();
    let out = r.render(map, cam, &opts).expect("forward");
    let mut all = Gradients::default();
    r.backward(&up.grads(), GradientRequest::All, &mut all)
        .expect("backward");
    let mut pose = Gradients::default();
    r.backward(&up.grads(), GradientRequest::Pose, &mut pose)
        .expect("backward");
    (out, all, pose)
}

#[test]
fn results_are_bit_identical_for_any_thread_count() {
    let (map, cam) = wide_scene(11, 600, 160, 120);
    let up = Upstream32::random(&mut Rng::new(12), 160, 120);
    let weights = crate::render::OutputWeights {
        color: Some(&up.color),
        depth: Some(&up.depth),
        opacity: Some(&up.opacity),
    };
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("thread pool");
        pool.install(|| {
            let mut r = CpuRasterizer::new();
            let grads = render_and_grads(&mut r, &map, &cam, &up);
            let mut ne = Gradients::default();
            r.backward(
                &up.grads(),
                GradientRequest::PoseNormalEquations(weights),
                &mut ne,
            )
            .expect("normal equations");
            (grads, ne)
        })
    };
    let (a, ne_a) = run(1);
    let (b, ne_b) = run(4);
    assert_eq!(ne_a, ne_b);
    assert!(a.0.stats.intersections > 1000);
    assert_eq!(a.0, b.0);
    assert_eq!(a.1, b.1);
    assert_eq!(a.2, b.2);
}

#[test]
fn reused_instance_matches_a_fresh_one() {
    let (map_a, cam_a) = wide_scene(21, 300, 96, 64);
    let (map_b, cam_b) = wide_scene(22, 700, 130, 45);
    let up_a = Upstream32::random(&mut Rng::new(23), 96, 64);
    let up_b = Upstream32::random(&mut Rng::new(24), 130, 45);
    let fresh_a = render_and_grads(&mut CpuRasterizer::new(), &map_a, &cam_a, &up_a);
    let fresh_b = render_and_grads(&mut CpuRasterizer::new(), &map_b, &cam_b, &up_b);
    let mut r = CpuRasterizer::new();
    for _ in 0..2 {
        let a = render_and_grads(&mut r, &map_a, &cam_a, &up_a);
        assert_eq!(a.0, fresh_a.0);
        assert_eq!(a.1, fresh_a.1);
        assert_eq!(a.2, fresh_a.2);
        let b = render_and_grads(&mut r, &map_b, &cam_b, &up_b);
        assert_eq!(b.0, fresh_b.0);
        assert_eq!(b.1, fresh_b.1);
    }
    // Touch counts are per frame, not accumulated.
    assert!(fresh_a.0.touched.iter().any(|&t| t > 0));
}
