//! Optimisation through the production (`f32`) path with a tiny in-test Adam: colours from grey,
//! and a perturbed camera pose.

use nalgebra::{Vector3, Vector6};

use super::{MapF64, Rng, camera, gaussian_at, random_quaternion};
use crate::gaussians::GaussianMap;
use crate::geometry::{Se3, So3};
use crate::imgproc::ImageF32;
use crate::render::cpu::CpuRasterizer;
use crate::render::{
    Camera, GradientRequest, Gradients, OutputGradients, Rasterizer, RenderOptions, RenderOutput,
};

/// Adam over a flat parameter vector, with a per-step learning rate.
struct Adam {
    m: Vec<f64>,
    v: Vec<f64>,
    t: i32,
}

impl Adam {
    fn new(n: usize) -> Self {
        Self {
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
        }
    }
    /// The step to *subtract* for gradient `g` with learning rates `lr`.
    fn step(&mut self, g: &[f64], lr: &[f64]) -> Vec<f64> {
        let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-12);
        self.t += 1;
        let (c1, c2) = (1.0 - b1.powi(self.t), 1.0 - b2.powi(self.t));
        (0..g.len())
            .map(|i| {
                self.m[i] = b1 * self.m[i] + (1.0 - b1) * g[i];
                self.v[i] = b2 * self.v[i] + (1.0 - b2) * g[i] * g[i];
                lr[i] * (self.m[i] / c1) / ((self.v[i] / c2).sqrt() + eps)
            })
            .collect()
    }
}

/// `dL/dC` of `L = 0.5 sum (C - target)^2`, and `L`.
fn l2_upstream(out: &RenderOutput, target: &ImageF32, grad: &mut ImageF32) -> f64 {
    let mut loss = 0.0;
    for ((g, &c), &t) in grad
        .data_mut()
        .iter_mut()
        .zip(out.color.data())
        .zip(target.data())
    {
        let r = c - t;
        *g = r;
        loss += 0.5 * f64::from(r) * f64::from(r);
    }
    loss
}

/// Exponential decay from `a` to `b` over `n` steps.
fn decay(a: f64, b: f64, i: usize, n: usize) -> f64 {
    a * (b / a).powf(i as f64 / n as f64)
}

#[test]
fn colours_are_recovered_from_grey() {
    let (w, h) = (80u32, 60u32);
    let f = 70.0;
    let cam = camera(Se3::identity(), f, 39.7, 30.2, w, h);
    let mut rng = Rng::new(5);
    // A grid of overlapping Gaussians, 10 px apart, sigma ~3 px, each dominating its centre.
    let mut map = MapF64::default();
    for gy in 0..6 {
        for gx in 0..8 {
            let (u, v) = (5.0 + 10.0 * f64::from(gx), 5.0 + 10.0 * f64::from(gy));
            let z = rng.range(2.0, 4.0);
            let p_c = Vector3::new((u - 39.7) * z / f, (v - 30.2) * z / f, z);
            let s = rng.range(2.5, 3.5) * z / f;
            let log_scale = [0; 3].map(|_| (s * rng.range(0.8, 1.25)).ln());
            let color = [0; 3].map(|_| rng.range(0.1, 0.9));
            let logit = rng.range(0.3, 1.4);
            let q = random_quaternion(&mut rng);
            map.push(gaussian_at(
                &Se3::identity(),
                p_c,
                q,
                log_scale,
                logit,
                color,
            ));
        }
    }
    let truth: GaussianMap = map.to_f32();
    let opts = RenderOptions {
        background: [0.2, 0.3, 0.4],
        ..RenderOptions::default()
    };
    let mut r = CpuRasterizer::new();
    let target = r.render(&truth, &cam, &opts).expect("target").color;

    let mut est = truth.clone();
    for c in &mut est.colors {
        *c = [0.5; 3];
    }
    let n = est.len() * 3;
    let mut adam = Adam::new(n);
    let mut out = RenderOutput::new(w as usize, h as usize).expect("output");
    let mut grad = ImageF32::zeros(w as usize, h as usize, 3).expect("grad");
    let mut g = Gradients::default();
    let iters = 600;
    for it in 0..iters {
        r.forward(&est, &cam, &opts, &mut out).expect("forward");
        l2_upstream(&out, &target, &mut grad);
        let up = OutputGradients {
            color: Some(&grad),
            ..Default::default()
        };
        r.backward(&up, GradientRequest::All, &mut g)
            .expect("backward");
        let flat: Vec<f64> = g.colors.iter().flatten().map(|&v| f64::from(v)).collect();
        let lr = vec![decay(0.02, 2e-5, it, iters); n];
        let step = adam.step(&flat, &lr);
        for (c, s) in est.colors.iter_mut().flatten().zip(step) {
            *c -= s as f32;
        }
    }
    let sq: f64 = est
        .colors
        .iter()
        .flatten()
        .zip(truth.colors.iter().flatten())
        .map(|(a, b)| f64::from(a - b).powi(2))
        .sum();
    let rms = (sq / n as f64).sqrt();
    eprintln!("colour recovery: RMS error {rms:.2e} after {iters} Adam steps");
    assert!(rms < 1e-3, "colour RMS error {rms:e}");
}

/// A map of large overlapping Gaussians in front of `t_cw`, and its median camera depth.
fn textured_map(rng: &mut Rng, t_cw: &Se3, cam: &Camera, n: usize) -> (GaussianMap, f64) {
    let k = cam.intrinsics;
    let mut map = MapF64::default();
    let mut depths = Vec::new();
    for _ in 0..n {
        let u = rng.range(-10.0, f64::from(k.width) + 10.0);
        let v = rng.range(-10.0, f64::from(k.height) + 10.0);
        let z = rng.range(3.0, 6.0);
        depths.push(z);
        let p_c = Vector3::new((u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z);
        let s = rng.range(4.0, 10.0) * z / k.fx;
        let log_scale = [0; 3].map(|_| (s * rng.range(0.6, 1.6)).ln());
        let color = [0; 3].map(|_| rng.range(0.0, 1.0));
        let q = random_quaternion(rng);
        map.push(gaussian_at(
            t_cw,
            p_c,
            q,
            log_scale,
            rng.range(0.0, 2.0),
            color,
        ));
    }
    depths.sort_by(f64::total_cmp);
    (map.to_f32(), depths[depths.len() / 2])
}

/// Loss and twist gradient (in the scaled coordinates `x = tau / scale`) at `t_cw`.
struct PoseProblem<'a> {
    r: CpuRasterizer,
    map: &'a GaussianMap,
    cam: Camera,
    opts: RenderOptions,
    target: ImageF32,
    out: RenderOutput,
    grad: ImageF32,
    g: Gradients,
    scale: Vector6<f64>,
    forwards: usize,
}

impl PoseProblem<'_> {
    fn loss(&mut self, t_cw: &Se3) -> f64 {
        let cam = Camera::new(*t_cw, self.cam.intrinsics);
        self.r
            .forward(self.map, &cam, &self.opts, &mut self.out)
            .expect("forward");
        self.forwards += 1;
        l2_upstream(&self.out, &self.target, &mut self.grad)
    }
    /// The gradient at the pose of the latest `loss` call.
    fn gradient(&mut self) -> Vector6<f64> {
        let up = OutputGradients {
            color: Some(&self.grad),
            ..Default::default()
        };
        self.r
            .backward(&up, GradientRequest::Pose, &mut self.g)
            .expect("backward");
        self.g.pose.component_mul(&self.scale)
    }
    fn retract(&self, t_cw: &Se3, x: &Vector6<f64>) -> Se3 {
        t_cw.left_update(&x.component_mul(&self.scale))
    }
}

#[test]
fn perturbed_pose_is_recovered() {
    let mut rng = Rng::new(17);
    let t_true = Se3::new(
        So3::exp(&Vector3::new(0.05, -0.1, 0.02)),
        Vector3::new(0.3, -0.1, 0.2),
    );
    let cam_true = camera(t_true, 80.0, 47.6, 36.3, 96, 72);
    let (map, median_depth) = textured_map(&mut rng, &t_true, &cam_true, 160);
    let opts = RenderOptions {
        background: [0.5, 0.5, 0.5],
        ..RenderOptions::default()
    };
    let mut r = CpuRasterizer::new();
    let target = r.render(&map, &cam_true, &opts).expect("target").color;

    // Perturb: camera centre by 1% of the median depth, orientation by 1 degree.
    let dir = Vector3::new(0.6, -0.48, 0.64).normalize();
    let axis = Vector3::new(-0.3, 0.8, 0.52).normalize();
    let r_true = t_true.rotation;
    let c_true = -(r_true.inverse().act(&t_true.translation));
    let r0 = So3::exp(&(axis * 1f64.to_radians())) * r_true;
    let c0 = c_true + dir * (0.01 * median_depth);
    let mut t_est = Se3::new(r0, -(r0.act(&c0)));

    // BFGS with Armijo backtracking on the twist, re-linearised at each accepted pose (the
    // steps are small enough that the tangent spaces need no transport). Translation is scaled
    // by the median depth so both halves of x have comparable units.
    let d = median_depth;
    let mut p = PoseProblem {
        r,
        map: &map,
        cam: cam_true,
        opts,
        target,
        out: RenderOutput::new(96, 72).expect("output"),
        grad: ImageF32::zeros(96, 72, 3).expect("grad"),
        g: Gradients::default(),
        scale: Vector6::new(d, d, d, 1.0, 1.0, 1.0),
        forwards: 0,
    };
    let mut loss = p.loss(&t_est);
    let loss0 = loss;
    let mut g = p.gradient();
    let h0 = 1e-3 / g.norm();
    let mut h_inv = nalgebra::Matrix6::<f64>::identity() * h0;
    let mut iters = 0;
    for _ in 0..80 {
        iters += 1;
        let mut dir = -(h_inv * g);
        if g.dot(&dir) >= 0.0 {
            h_inv = nalgebra::Matrix6::identity() * h0;
            dir = -(g * h0);
        }
        let slope = g.dot(&dir);
        let mut alpha = 1.0;
        let accepted = loop {
            let t_new = p.retract(&t_est, &(dir * alpha));
            let l_new = p.loss(&t_new);
            if l_new <= loss + 1e-4 * alpha * slope {
                break Some((t_new, l_new));
            }
            alpha *= 0.5;
            if alpha < 1e-6 {
                break None;
            }
        };
        let Some((t_new, l_new)) = accepted else {
            break;
        };
        let g_new = p.gradient();
        let s = dir * alpha;
        let y = g_new - g;
        let sy = s.dot(&y);
        if sy > 1e-12 * s.norm() * y.norm() {
            let rho = 1.0 / sy;
            let i6 = nalgebra::Matrix6::<f64>::identity();
            h_inv = (i6 - s * y.transpose() * rho) * h_inv * (i6 - y * s.transpose() * rho)
                + s * s.transpose() * rho;
        }
        t_est = t_new;
        loss = l_new;
        g = g_new;
        if s.norm() < 1e-9 {
            break;
        }
    }
    let c_est = t_est.camera_centre();
    let trans_err = (c_est - c_true).norm() / median_depth;
    let rot_err = (t_est.rotation * r_true.inverse()).angle().to_degrees();
    eprintln!(
        "pose recovery: centre error {trans_err:.2e} x median depth ({median_depth:.2}), \
         rotation error {rot_err:.2e} deg (start 1e-2 / 1 deg); loss {loss0:.3e} -> {loss:.3e}, \
         {iters} BFGS iterations, {} forwards",
        p.forwards
    );
    assert!(
        trans_err < 5e-4,
        "translation error {:.4}%",
        100.0 * trans_err
    );
    assert!(rot_err < 0.02, "rotation error {rot_err} deg");
}

#[test]
fn gauss_newton_on_the_normal_equations_recovers_the_pose() {
    let mut rng = Rng::new(17);
    let t_true = Se3::new(
        So3::exp(&Vector3::new(0.05, -0.1, 0.02)),
        Vector3::new(0.3, -0.1, 0.2),
    );
    let cam_true = camera(t_true, 80.0, 47.6, 36.3, 96, 72);
    let (map, median_depth) = textured_map(&mut rng, &t_true, &cam_true, 160);
    let opts = RenderOptions {
        background: [0.5, 0.5, 0.5],
        ..RenderOptions::default()
    };
    let mut r = CpuRasterizer::new();
    let target = r.render(&map, &cam_true, &opts).expect("target").color;
    let dir = Vector3::new(0.6, -0.48, 0.64).normalize();
    let axis = Vector3::new(-0.3, 0.8, 0.52).normalize();
    let r_true = t_true.rotation;
    let c_true = -(r_true.inverse().act(&t_true.translation));
    let r0 = So3::exp(&(axis * 1f64.to_radians())) * r_true;
    let c0 = c_true + dir * (0.01 * median_depth);
    let mut t_est = Se3::new(r0, -(r0.act(&c0)));

    // L = 0.5 |C - target|^2: weights 1, upstream = the residual; step -H^-1 b.
    let ones = ImageF32::filled(96, 72, 3, 1.0).expect("weights");
    let mut out = RenderOutput::new(96, 72).expect("output");
    let mut resid = ImageF32::zeros(96, 72, 3).expect("residual");
    let mut g = Gradients::default();
    let errors = |t: &Se3| {
        let c = t.camera_centre();
        let rot = (t.rotation * r_true.inverse()).angle().to_degrees();
        ((c - c_true).norm() / median_depth, rot)
    };
    let mut iters = 0;
    let mut first_within = None;
    for _ in 0..10 {
        iters += 1;
        r.forward(
            &map,
            &Camera::new(t_est, cam_true.intrinsics),
            &opts,
            &mut out,
        )
        .expect("forward");
        l2_upstream(&out, &target, &mut resid);
        let up = OutputGradients {
            color: Some(&resid),
            ..Default::default()
        };
        let weights = crate::render::OutputWeights {
            color: Some(&ones),
            ..Default::default()
        };
        r.backward(&up, GradientRequest::PoseNormalEquations(weights), &mut g)
            .expect("normal equations");
        let h = g.pose_hessian.expect("hessian");
        let Some(step) = h.cholesky().map(|c| c.solve(&g.pose)) else {
            panic!("J^T J not positive definite");
        };
        t_est = t_est.left_update(&-step);
        let (te, re) = errors(&t_est);
        if first_within.is_none() && te < 5e-4 && re < 0.02 {
            first_within = Some(iters);
        }
        if step.norm() < 1e-7 {
            break;
        }
    }
    let (trans_err, rot_err) = errors(&t_est);
    eprintln!(
        "Gauss-Newton pose recovery: centre error {trans_err:.2e} x median depth, rotation \
         error {rot_err:.2e} deg after {iters} iterations, within 5e-4 / 0.02 deg after \
         {first_within:?} (start 1e-2 / 1 deg)"
    );
    assert!(
        trans_err < 5e-4,
        "translation error {:.4}%",
        100.0 * trans_err
    );
    assert!(rot_err < 0.02, "rotation error {rot_err} deg");
}
