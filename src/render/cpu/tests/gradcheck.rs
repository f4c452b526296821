//! Every analytic gradient against central finite differences in `f64`.
//!
//! Discontinuities (the 1/255 skip, the 0.99 clamp, the 1e-4 stop, the near plane, the tile
//! rectangle / radius, the tangent and colour clamps, the depth order) are handled by
//! *rejection*, not smoothing: a finite difference counts only when both perturbed forwards have
//! the same structure (every discrete decision, see `Engine::structure`) as the unperturbed
//! one. Rejected coordinates are counted, and the test fails if more than a few are rejected,
//! so it cannot pass by rejecting everything.

use nalgebra::Vector6;

use super::{
    COLOR_CLAMPED_GAUSSIAN, FOV_CLAMPED_GAUSSIAN, LinearLoss, NEAR_GAUSSIAN, OPAQUE_GAUSSIAN,
    PARAMS_PER_GAUSSIAN, Rng, Scene, backward64, forward64, random_scene,
};
use crate::geometry::Se3;
use crate::render::RenderOptions;
use crate::render::cpu::Engine;
use crate::render::cpu::Request;
use crate::render::cpu::projection::{FLAG_CLAMP_X, FLAG_COLOR_CLAMPED};

const H: f64 = 1e-6;

/// Running comparison of analytic and numeric values for one parameter group.
#[derive(Default)]
struct Group {
    checked: usize,
    rejected: usize,
    max_abs_err: f64,
    max_scaled_err: f64,
    sum_sq_err: f64,
    sum_sq_fd: f64,
}

impl Group {
    fn add(&mut self, analytic: f64, fd: Option<f64>) {
        let Some(fd) = fd else {
            self.rejected += 1;
            return;
        };
        self.checked += 1;
        let e = (analytic - fd).abs();
        self.max_abs_err = self.max_abs_err.max(e);
        self.max_scaled_err = self.max_scaled_err.max(e / (1.0 + fd.abs()));
        self.sum_sq_err += e * e;
        self.sum_sq_fd += fd * fd;
    }
    fn rel(&self) -> f64 {
        (self.sum_sq_err / self.sum_sq_fd.max(1e-300)).sqrt()
    }
}

/// The loss at a perturbed scene, or `None` when its structure differs from `reference`.
fn loss_if_same(
    engine: &mut Engine<f64>,
    scene: &Scene,
    map: &super::MapF64,
    t_cw: Se3,
    opts: &RenderOptions,
    loss: &LinearLoss,
    reference: &[u64],
) -> Option<f64> {
    let mut cam = scene.cam;
    cam.t_cw = t_cw;
    let frame = forward64(engine, map, &cam, opts);
    (engine.structure() == reference).then(|| loss.eval(&frame))
}

const NAMES: [&str; 8] = [
    "mean",
    "rotation",
    "log_scale",
    "opacity_logit",
    "color",
    "pose rho",
    "pose theta",
    "background",
];

fn check_seed(seed: u64, groups: &mut [Group; 8]) {
    let scene = random_scene(seed);
    let npix = scene.cam.width() * scene.cam.height();
    let mut rng = Rng::new(seed.wrapping_mul(7919));
    let loss = LinearLoss::random(&mut rng, npix);
    let mut engine = Engine::<f64>::default();
    forward64(&mut engine, &scene.map, &scene.cam, &scene.opts);
    let reference = engine.structure();

    // The special cases are really present.
    let st = &engine.status;
    for i in [
        NEAR_GAUSSIAN,
        FOV_CLAMPED_GAUSSIAN,
        COLOR_CLAMPED_GAUSSIAN,
        OPAQUE_GAUSSIAN,
    ] {
        assert_eq!(
            st[i],
            crate::render::cpu::VISIBLE,
            "seed {seed}: special {i} not visible"
        );
    }
    assert!(engine.geom[FOV_CLAMPED_GAUSSIAN].flags & FLAG_CLAMP_X != 0);
    assert!(engine.geom[COLOR_CLAMPED_GAUSSIAN].flags & (FLAG_COLOR_CLAMPED << 1) != 0);
    // Its mean is 0.25 px from a pixel centre, where o G > 0.99: alpha is clamped there.
    assert!(engine.raster[OPAQUE_GAUSSIAN].opacity > 0.99);

    let all = backward64(&mut engine, &loss, Request::All);
    let pose_only = backward64(&mut engine, &loss, Request::Pose);
    let diff = (all.pose - pose_only.pose).norm() / all.pose.norm().max(1e-300);
    assert!(
        diff < 1e-10,
        "seed {seed}: pose-only vs full twist differ by {diff:e}"
    );
    assert_eq!(all.background, pose_only.background);
    // The clamped colour channel gets exactly zero.
    assert_eq!(all.colors[COLOR_CLAMPED_GAUSSIAN][1], 0.0);
    // The quaternion gradient is orthogonal to the (raw) quaternion: only its direction counts.
    for (q, g) in scene.map.rotations.iter().zip(&all.rotations) {
        let dot: f64 = q.iter().zip(g).map(|(a, b)| a * b).sum();
        let norm = |v: &[f64; 4]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        assert!(
            dot.abs() <= 1e-12 * (norm(q) * norm(g) + 1e-12),
            "seed {seed}: q . dL/dq = {dot}"
        );
    }

    let t_cw = scene.cam.t_cw;
    let opts = scene.opts;
    let mut map = scene.map.clone();
    for i in 0..map.means.len() {
        for k in 0..PARAMS_PER_GAUSSIAN {
            let x0 = *map.param_mut(i, k);
            *map.param_mut(i, k) = x0 + H;
            let lp = loss_if_same(&mut engine, &scene, &map, t_cw, &opts, &loss, &reference);
            *map.param_mut(i, k) = x0 - H;
            let lm = loss_if_same(&mut engine, &scene, &map, t_cw, &opts, &loss, &reference);
            *map.param_mut(i, k) = x0;
            let fd = lp.zip(lm).map(|(p, m)| (p - m) / (2.0 * H));
            let (group, analytic) = match k {
                0..=2 => (0, all.means[i][k]),
                3..=6 => (1, all.rotations[i][k - 3]),
                7..=9 => (2, all.log_scales[i][k - 7]),
                10 => (3, all.opacity_logits[i]),
                _ => (4, all.colors[i][k - 11]),
            };
            groups[group].add(analytic, fd);
        }
    }
    for j in 0..6 {
        let mut e = Vector6::zeros();
        e[j] = H;
        let lp = loss_if_same(
            &mut engine,
            &scene,
            &map,
            Se3::exp(&e) * t_cw,
            &opts,
            &loss,
            &reference,
        );
        let lm = loss_if_same(
            &mut engine,
            &scene,
            &map,
            Se3::exp(&-e) * t_cw,
            &opts,
            &loss,
            &reference,
        );
        let fd = lp.zip(lm).map(|(p, m)| (p - m) / (2.0 * H));
        groups[if j < 3 { 5 } else { 6 }].add(all.pose[j], fd);
    }
    for c in 0..3 {
        // The background is an f32 option: perturb by an f32-representable step.
        let h = 1.0 / 1024.0;
        let mut o = opts;
        o.background[c] += h;
        let lp = loss_if_same(&mut engine, &scene, &map, t_cw, &o, &loss, &reference);
        o.background[c] -= 2.0 * h;
        let lm = loss_if_same(&mut engine, &scene, &map, t_cw, &o, &loss, &reference);
        let fd = lp.zip(lm).map(|(p, m)| (p - m) / (2.0 * f64::from(h)));
        groups[7].add(all.background[c], fd);
    }
}

#[test]
fn analytic_gradients_match_central_differences() {
    let mut groups: [Group; 8] = Default::default();
    for seed in 1..=8 {
        check_seed(seed, &mut groups);
    }
    for (name, g) in NAMES.iter().zip(&groups) {
        eprintln!(
            "{name:>14}: checked {:4} rejected {:3}  max|err| {:.2e}  max err/(1+|fd|) {:.2e}  \
             norm-rel {:.2e}",
            g.checked,
            g.rejected,
            g.max_abs_err,
            g.max_scaled_err,
            g.rel()
        );
    }
    for (name, g) in NAMES.iter().zip(&groups) {
        assert!(g.checked > 0, "{name}: nothing checked");
        assert!(
            g.rejected * 20 <= g.checked + g.rejected,
            "{name}: {} of {} rejected",
            g.rejected,
            g.checked + g.rejected
        );
        assert!(
            g.max_scaled_err < 1e-6,
            "{name}: max error {:.3e} (norm-relative {:.3e})",
            g.max_scaled_err,
            g.rel()
        );
        assert!(
            g.rel() < 1e-6,
            "{name}: norm-relative error {:.3e}",
            g.rel()
        );
    }
}

#[test]
fn structure_sees_every_discontinuity_it_guards() {
    let scene = random_scene(1);
    let mut engine = Engine::<f64>::default();
    forward64(&mut engine, &scene.map, &scene.cam, &scene.opts);
    let reference = engine.structure();
    let mut differs = |map: &super::MapF64, opts: &RenderOptions| {
        forward64(&mut engine, map, &scene.cam, opts);
        engine.structure() != reference
    };
    assert!(
        !differs(&scene.map, &scene.opts),
        "structure is not repeatable"
    );
    // Near plane: the near Gaussian is 0.06 in front of it.
    let mut o = scene.opts;
    o.near = 0.27;
    assert!(differs(&scene.map, &o), "near plane");
    // Tangent clamp.
    let mut o = scene.opts;
    o.fov_clamp_margin = None;
    assert!(differs(&scene.map, &o), "tangent clamp");
    // Colour clamp.
    let mut m = scene.map.clone();
    m.colors[COLOR_CLAMPED_GAUSSIAN][1] = 0.1;
    assert!(differs(&m, &scene.opts), "colour clamp");
    // Alpha clamp at 0.99 (the opaque Gaussian drops to o = 0.98).
    let mut m = scene.map.clone();
    m.opacity_logits[OPAQUE_GAUSSIAN] = (0.98f64 / 0.02).ln();
    assert!(differs(&m, &scene.opts), "alpha clamp");
    // The 1/255 skip: a faint Gaussian fades a little further.
    let mut m = scene.map.clone();
    for l in &mut m.opacity_logits {
        *l -= 0.05;
    }
    assert!(differs(&m, &scene.opts), "alpha skip");
    // Radius / tile rectangle.
    let mut m = scene.map.clone();
    for s in &mut m.log_scales {
        *s = s.map(|v| v + 0.7);
    }
    assert!(differs(&m, &scene.opts), "tile rectangle");
    // Depth order: bring the deepest visible Gaussian to the front.
    let mut m = scene.map.clone();
    m.means.swap(NEAR_GAUSSIAN, OPAQUE_GAUSSIAN);
    assert!(differs(&m, &scene.opts), "order");
}

/// `J^T W J` of the normal-equations request against `J` from central differences of every
/// output pixel and channel, and `J^T W r` against the same `J`.
#[test]
fn pose_normal_equations_match_finite_difference_jacobians() {
    for seed in 1..=3 {
        let scene = random_scene(seed);
        let npix = scene.cam.width() * scene.cam.height();
        let mut rng = Rng::new(seed + 500);
        // Non-negative weights with some exact zeros; the "upstream" is W r.
        let weight = |rng: &mut Rng| {
            let u = rng.uniform();
            if u < 0.2 { 0.0 } else { u }
        };
        let w = super::LinearLoss {
            color: (0..3 * npix).map(|_| weight(&mut rng)).collect(),
            depth: (0..npix).map(|_| weight(&mut rng)).collect(),
            opacity: (0..npix).map(|_| weight(&mut rng)).collect(),
        };
        let r = LinearLoss::random(&mut rng, npix);
        let wr = super::LinearLoss {
            color: w.color.iter().zip(&r.color).map(|(a, b)| a * b).collect(),
            depth: w.depth.iter().zip(&r.depth).map(|(a, b)| a * b).collect(),
            opacity: w
                .opacity
                .iter()
                .zip(&r.opacity)
                .map(|(a, b)| a * b)
                .collect(),
        };
        let mut engine = Engine::<f64>::default();
        forward64(&mut engine, &scene.map, &scene.cam, &scene.opts);
        let reference = engine.structure();
        let g = backward64(&mut engine, &wr, Request::PoseNormalEquations(w.upstream()));
        let h = g.pose_hessian.expect("hessian requested");

        // Finite-difference rows of d(output)/d(tau_j), output = [colour; depth; opacity].
        let mut jac: Vec<Vec<f64>> = Vec::new();
        for j in 0..6 {
            let mut e = Vector6::zeros();
            e[j] = H;
            let mut frames = Vec::new();
            for sign in [1.0, -1.0] {
                let mut cam = scene.cam;
                cam.t_cw = Se3::exp(&(e * sign)) * scene.cam.t_cw;
                let f = forward64(&mut engine, &scene.map, &cam, &scene.opts);
                assert_eq!(
                    engine.structure(),
                    reference,
                    "seed {seed}: structure changed"
                );
                frames.push([f.color, f.depth, f.opacity].concat());
            }
            jac.push(
                frames[0]
                    .iter()
                    .zip(&frames[1])
                    .map(|(p, m)| (p - m) / (2.0 * H))
                    .collect(),
            );
        }
        let weights = [w.color.clone(), w.depth.clone(), w.opacity.clone()].concat();
        let wr_all = [wr.color.clone(), wr.depth.clone(), wr.opacity.clone()].concat();
        let mut h_fd = nalgebra::Matrix6::<f64>::zeros();
        let mut b_fd = Vector6::<f64>::zeros();
        for a in 0..6 {
            b_fd[a] = jac[a].iter().zip(&wr_all).map(|(j, g)| j * g).sum();
            for b in 0..6 {
                h_fd[(a, b)] = (0..weights.len())
                    .map(|i| weights[i] * jac[a][i] * jac[b][i])
                    .sum();
            }
        }
        let h_err = (h - h_fd).norm() / h_fd.norm();
        let b_err = (g.pose - b_fd).norm() / b_fd.norm();
        eprintln!("seed {seed}: J^T W J norm-relative error {h_err:.2e}, J^T W r {b_err:.2e}");
        assert!(h_err < 1e-6, "seed {seed}: J^T W J error {h_err:e}");
        assert!(b_err < 1e-6, "seed {seed}: J^T W r error {b_err:e}");
        assert!((h - h.transpose()).norm() == 0.0);
        assert!(h.symmetric_eigenvalues().min() > -1e-9 * h.norm());
    }
}
