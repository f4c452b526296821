//! The footprint binning against 3DGS's 3-sigma binning: the same bits out of every request
//! (images, per-pixel state, radii, touch counts, every gradient, the normal equations), in
//! `f32` and `f64`, on scenes built to stress the footprint (opacities down to below 1/255,
//! very anisotropic, sub-pixel and huge splats, means far off screen, an image size that is no
//! multiple of the tile), with fewer intersections.

use nalgebra::Vector3;

use super::{MapF64, Rng, camera, gaussian_at, random_pose, random_quaternion};
use crate::render::cpu::binning::BinningRule;
use crate::render::cpu::float::Float;
use crate::render::cpu::source::GaussianSource;
use crate::render::cpu::{CpuKernel, Engine, Planes, Request, UpstreamPlanes};
use crate::render::{Camera, Gradients, RenderOptions};

/// A stress scene of `100 x 72` pixels (7 x 5 tiles, partial edge tiles).
pub(super) fn stress_scene(seed: u64) -> (MapF64, Camera, RenderOptions) {
    let mut rng = Rng::new(seed);
    let (w, h) = (100u32, 72u32);
    let f = rng.range(60.0, 90.0);
    let (cx, cy) = (rng.range(45.0, 55.0), rng.range(32.0, 40.0));
    let t_cw = random_pose(&mut rng);
    let cam = camera(t_cw, f, cx, cy, w, h);
    let opts = RenderOptions {
        background: [0.2, 0.5, 0.1],
        near: 0.2,
        fov_clamp_margin: Some(0.3),
    };
    let mut map = MapF64::default();
    for k in 0..90 {
        // Means up to 60 px beyond the border, a few far beyond it.
        let margin = if k % 11 == 0 { 400.0 } else { 60.0 };
        let u = rng.range(-margin, f64::from(w) + margin);
        let v = rng.range(-margin, f64::from(h) + margin);
        let z = rng.range(0.5, 8.0);
        // sigma 0.1 .. 150 px, per axis up to 100:1 (the 0.3 px^2 dilation bounds the ratio
        // on screen for the thin ones).
        let sigma_px = 0.1 * 1500f64.powf(rng.uniform());
        let s = sigma_px * z / f;
        let aniso = 100f64.powf(rng.uniform());
        let log_scale = [
            (s * aniso.sqrt()).ln(),
            (s / aniso.sqrt()).ln(),
            (s * rng.range(0.3, 3.0)).ln(),
        ];
        // Opacities from ~0.0003 (below 1/255: composited nowhere) to ~0.9997.
        let logit = rng.range(-8.0, 8.0);
        let color = [0; 3].map(|_| rng.range(-0.1, 1.0));
        let q = random_quaternion(&mut rng);
        let p_c = Vector3::new((u - cx) * z / f, (v - cy) * z / f, z);
        map.push(gaussian_at(&t_cw, p_c, q, log_scale, logit, color));
    }
    (map, cam, opts)
}

/// Bit patterns of a slice (exact: `f32 -> f64` is exact and injective on non-NaN values).
fn bits<F: Float>(v: &[F]) -> Vec<u64> {
    v.iter().map(|x| x.to_f64().to_bits()).collect()
}

fn bits_n<F: Float, const N: usize>(v: &[[F; N]]) -> Vec<u64> {
    v.iter()
        .flat_map(|a| a.iter().map(|x| x.to_f64().to_bits()))
        .collect()
}

/// Everything one rule produces for a scene, as bits, and its intersection count.
pub(super) fn run<F: Float, S: GaussianSource<F>>(
    src: &S,
    cam: &Camera,
    opts: &RenderOptions,
    upstream: &[Vec<F>; 3],
    rule: BinningRule,
    kernel: CpuKernel,
) -> (Vec<Vec<u64>>, usize) {
    let npix = cam.width() * cam.height();
    let mut engine = Engine::<F> {
        binning: rule,
        kernel: kernel.checked().expect("kernel"),
        ..Default::default()
    };
    let (mut color, mut depth, mut opacity) = (
        vec![F::ZERO; 3 * npix],
        vec![F::ZERO; npix],
        vec![F::ZERO; npix],
    );
    let stats = engine
        .forward(
            src,
            cam,
            opts,
            Planes {
                color: &mut color,
                depth: &mut depth,
                opacity: &mut opacity,
            },
        )
        .expect("forward");
    let mut touched = Vec::new();
    engine.touched_into(&mut touched);
    let mut out = vec![
        bits(&color),
        bits(&depth),
        bits(&opacity),
        bits(&engine.final_t),
        engine.radii().iter().map(|&r| u64::from(r)).collect(),
        touched.iter().map(|&t| u64::from(t)).collect(),
        vec![
            stats.gaussians as u64,
            stats.visible as u64,
            stats.culled_invalid as u64,
        ],
    ];
    let up = UpstreamPlanes {
        color: Some(&upstream[0][..]),
        depth: Some(&upstream[1][..]),
        opacity: Some(&upstream[2][..]),
    };
    let mut g = Gradients::<F>::default();
    engine.backward(up, Request::All, &mut g).expect("full");
    out.extend([
        bits_n(&g.means),
        bits_n(&g.rotations),
        bits_n(&g.log_scales),
        bits(&g.opacity_logits),
        bits_n(&g.colors),
        bits(&g.mean2d_ndc_norm),
        g.pose.iter().map(|v| v.to_bits()).collect(),
        g.background.iter().map(|v| v.to_bits()).collect(),
    ]);
    engine.backward(up, Request::Pose, &mut g).expect("pose");
    out.push(g.pose.iter().map(|v| v.to_bits()).collect());
    let weights = UpstreamPlanes {
        color: Some(&upstream[0][..]),
        depth: None,
        opacity: Some(&upstream[2][..]),
    };
    engine
        .backward(up, Request::PoseNormalEquations(weights), &mut g)
        .expect("normal equations");
    let h = g.pose_hessian.expect("hessian");
    out.push(h.iter().map(|v| v.to_bits()).collect());
    out.push(g.pose.iter().map(|v| v.to_bits()).collect());
    (out, stats.intersections)
}

pub(super) fn upstream<F: Float>(rng: &mut Rng, npix: usize) -> [Vec<F>; 3] {
    // Squared so that some weights of the normal equations are positive and none negative.
    let mut v = |n: usize, s: f64, sq: bool| -> Vec<F> {
        (0..n)
            .map(|_| {
                let x = rng.range(-1.0, 1.0) * s;
                F::from_f64(if sq { x * x } else { x })
            })
            .collect()
    };
    [
        v(3 * npix, 1.0, true),
        v(npix, 0.3, false),
        v(npix, 1.0, true),
    ]
}

#[test]
fn footprint_binning_changes_no_bit_of_any_output() {
    let (mut old_total, mut new_total) = (0usize, 0usize);
    for seed in 1..=12u64 {
        let (map64, cam, opts) = stress_scene(seed);
        let map32 = map64.to_f32();
        let npix = cam.width() * cam.height();
        let mut rng = Rng::new(seed + 1000);
        let up32 = upstream::<f32>(&mut rng, npix);
        let up64 = upstream::<f64>(&mut rng, npix);
        let (old, n_old) = run(
            &map32,
            &cam,
            &opts,
            &up32,
            BinningRule::ThreeSigma,
            CpuKernel::Portable,
        );
        let (new, n_new) = run(
            &map32,
            &cam,
            &opts,
            &up32,
            BinningRule::Footprint,
            CpuKernel::Portable,
        );
        for (k, (a, b)) in old.iter().zip(&new).enumerate() {
            assert!(a == b, "seed {seed}, f32: output {k} differs");
        }
        assert!(
            n_new <= n_old,
            "seed {seed}: {n_new} > {n_old} intersections"
        );
        old_total += n_old;
        new_total += n_new;
        let (old, n_old) = run(
            &map64,
            &cam,
            &opts,
            &up64,
            BinningRule::ThreeSigma,
            CpuKernel::Portable,
        );
        let (new, n_new) = run(
            &map64,
            &cam,
            &opts,
            &up64,
            BinningRule::Footprint,
            CpuKernel::Portable,
        );
        for (k, (a, b)) in old.iter().zip(&new).enumerate() {
            assert!(a == b, "seed {seed}, f64: output {k} differs");
        }
        assert!(
            n_new <= n_old,
            "seed {seed}: {n_new} > {n_old} intersections (f64)"
        );
    }
    // The scenes must exercise the rule: a fair share of the 3-sigma tiles goes.
    assert!(
        (new_total as f64) < 0.8 * old_total as f64,
        "footprint binning kept {new_total} of {old_total} intersections"
    );
}
