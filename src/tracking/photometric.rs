//! Photometric pose refinement: the pose of a frame is refined by minimising the masked,
//! opacity-weighted L1 difference between the map's render and the observed image (OpenGS-SLAM
//! section III-B; the reference code's loop is `tracking` in OpenGS-SLAM's `utils/slam_frontend.py`:
//! Adam on the pose twist and exposure, the exposure reset to zero per frame).
//!
//! # Cost
//! Per pixel `p` and channel `c`, with the render `I`, its opacity `o`, the observation `O`, the
//! mask `m = rgb_mask x edge_mask` of the observed frame and the per-frame exposure `(a, b)`:
//!
//! `L = 1 / (3 H W) sum_p sum_c m_p o_p |exp(a) I_pc + b - O_pc|`
//!
//! (the mean over all `3 H W` samples, as the reference's `torch.mean`). The exposure is reset to
//! `(0, 0)` for every frame. On a coarser pyramid level the mask is the 2x2 box mean of the finer
//! one (a soft weight in [0, 1]), so each level's cost approximates the full-resolution one.
//!
//! # Solvers
//! - [`Solver::Adam`]: the paper's. Adam over `[rho, theta, a, b]` with the exact gradient of `L`
//!   (through the colour *and* the opacity), each step applied as `T_cw <- Exp(tau) T_cw`;
//!   stops when `|rho|` and `|theta|` of a step are both below their thresholds.
//! - [`Solver::LevenbergMarquardt`]: Gauss-Newton on the 6-DoF pose with the rasterizer's
//!   normal equations. The L1 cost is approached by iteratively reweighted least squares: the
//!   weights are `m o` times the Huber weight of the current residual (`min(1, delta / |r|)`;
//!   [`LmConfig::huber_delta`] `None` gives plain L2), frozen for the iteration (opacity
//!   included: the opacity is treated as a weight, not differentiated). With the exposure gain
//!   `s = exp(a)` the residual's Jacobian is `s dI/dtau`, so the weights passed are `w s^2` and
//!   the upstream `w s r` (render module docs). The exposure is either fitted in closed form at
//!   every evaluated pose (weighted linear least squares for `(s, b)`,
//!   [`ExposureMode::ClosedForm`], the default) or held at `(0, 0)` ([`ExposureMode::Fixed`]).
//!   Damping `H + lambda diag(H)`; a step is accepted only if it lowers the true masked L1 cost
//!   (the exposure refitted at the candidate), otherwise `lambda` grows and the step is retried.
//!
//! Coarse-to-fine: the levels from [`PhotometricConfig::coarsest_level`] down to level 0 are
//! processed in turn, each with the solver's full iteration budget; the single full-resolution
//! level (the paper) is `coarsest_level = 0`.

use std::time::Instant;

use nalgebra::{Matrix2, Vector2, Vector6};

use crate::error::{Error, Result};
use crate::exposure::Exposure;
use crate::gaussians::{GaussianMap, SceneScale};
use crate::geometry::{Intrinsics, Se3};
use crate::imgproc::ImageF32;
use crate::imgproc::frame::PreparedFrame;
use crate::imgproc::resample::downsample_2x;
use crate::optim::small_adam::{EXPOSURE_A, EXPOSURE_B, REFERENCE_CAMERA_ROTATION_LR};
use crate::optim::{AdamHyper, PoseExposureAdam, reference_pose_exposure_lrs};
use crate::render::{
    Camera, GradientRequest, Gradients, OutputGradients, Rasterizer, RenderOptions, RenderOutput,
};

mod lm;

use lm::lm_level;

/// Which optimiser refines the pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Solver {
    /// Adam on `[rho, theta, a, b]` (the paper and the reference code).
    Adam,
    /// Gauss-Newton / Levenberg-Marquardt on the pose via the rasterizer's normal equations.
    LevenbergMarquardt,
}

/// How [`Solver::LevenbergMarquardt`] treats the exposure `(a, b)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExposureMode {
    /// Fitted in closed form (weighted least squares for gain and offset) at every evaluated pose.
    ClosedForm,
    /// Held at `(0, 0)`: the render is compared as it is.
    Fixed,
}

/// Settings of the Adam solver (reference values in [`AdamConfig::reference`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    /// Learning rate of the twist's translation `rho`, scene units.
    pub lr_rho: f64,
    /// Learning rate of the twist's rotation `theta`, radians.
    pub lr_theta: f64,
    /// Learning rate of the exposure `a` and `b`.
    pub lr_exposure: f64,
    /// Most iterations per pyramid level.
    pub max_iterations: usize,
    /// Converged when a step's `|rho|` is below this (scene units) ...
    pub convergence_rho: f64,
    /// ... and its `|theta|` below this (radians).
    pub convergence_theta: f64,
}

impl AdamConfig {
    /// The reference values: lr 1e-3 (rho, scene units), 3e-3 (theta), 1e-2 (a, b), 100
    /// iterations, stop at `|tau| < 1e-4` (split into its length and angle parts, the first in
    /// scene units as [`SceneScale::tracking_convergence_translation`]).
    pub fn reference(scale: &SceneScale) -> Self {
        let lrs = reference_pose_exposure_lrs(scale);
        Self {
            lr_rho: lrs[0],
            lr_theta: REFERENCE_CAMERA_ROTATION_LR,
            lr_exposure: lrs[EXPOSURE_A],
            max_iterations: 100,
            convergence_rho: f64::from(scale.tracking_convergence_translation()),
            convergence_theta: f64::from(
                crate::gaussians::scene_scale::TRACKING_CONVERGENCE_ROTATION_RAD,
            ),
        }
    }
}

/// Settings of the Levenberg-Marquardt solver.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LmConfig {
    /// Most accepted-or-rejected iterations per pyramid level (each one backward pass).
    pub max_iterations: usize,
    /// Most damping increases per iteration before giving up on the level.
    pub max_rejections: usize,
    /// Initial damping `lambda` of `H + lambda diag(H)`.
    pub initial_lambda: f64,
    /// Huber threshold on a residual (image intensity units); `None` for plain L2.
    pub huber_delta: Option<f64>,
    /// Exposure handling.
    pub exposure: ExposureMode,
    /// Converged when an accepted step's `|rho|` is below this (scene units) ...
    pub convergence_rho: f64,
    /// ... and its `|theta|` below this (radians).
    pub convergence_theta: f64,
}

impl LmConfig {
    /// 8 iterations, up to 6 damping increases, `lambda = 1e-3`, Huber at 0.05, closed-form
    /// exposure, convergence at a tenth of Adam's reference thresholds (LM steps are exact,
    /// not learning-rate sized).
    pub fn reference(scale: &SceneScale) -> Self {
        Self {
            max_iterations: 8,
            max_rejections: 6,
            initial_lambda: 1e-3,
            huber_delta: Some(0.05),
            exposure: ExposureMode::ClosedForm,
            convergence_rho: 0.1 * f64::from(scale.tracking_convergence_translation()),
            convergence_theta: 0.1
                * f64::from(crate::gaussians::scene_scale::TRACKING_CONVERGENCE_ROTATION_RAD),
        }
    }
}

/// Settings of `refine`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhotometricConfig {
    /// The solver.
    pub solver: Solver,
    /// Coarsest pyramid level used (0: the full-resolution level only, as the paper); clamped to
    /// the frame's pyramid.
    pub coarsest_level: usize,
    /// Adam settings.
    pub adam: AdamConfig,
    /// Levenberg-Marquardt settings.
    pub lm: LmConfig,
    /// Rendering options (background, near plane from the scene scale, tangent clamp).
    pub render: RenderOptions,
}

impl PhotometricConfig {
    /// The reference configuration for a map of scale `scale`: Adam at full resolution only,
    /// the near plane from [`SceneScale::near_plane`].
    pub fn reference(scale: &SceneScale) -> Self {
        Self {
            solver: Solver::Adam,
            coarsest_level: 0,
            adam: AdamConfig::reference(scale),
            lm: LmConfig::reference(scale),
            render: RenderOptions {
                near: scale.near_plane(),
                ..RenderOptions::default()
            },
        }
    }

    /// Levenberg-Marquardt coarse to fine over three levels (2, 1, 0), the rest as
    /// [`PhotometricConfig::reference`]. On the synthetic street it reaches Adam's accuracy in
    /// about a third of the time; on the full-resolution level alone its basin is too narrow
    /// for a 2 % / 2 degree start.
    pub fn gauss_newton(scale: &SceneScale) -> Self {
        Self {
            solver: Solver::LevenbergMarquardt,
            coarsest_level: 2,
            ..Self::reference(scale)
        }
    }

    /// Checks every value (errors name the field).
    pub fn validate(&self) -> Result<()> {
        self.render.validate()?;
        let a = &self.adam;
        for (name, v) in [
            ("photometric.adam.lr_rho", a.lr_rho),
            ("photometric.adam.lr_theta", a.lr_theta),
            ("photometric.adam.lr_exposure", a.lr_exposure),
            ("photometric.adam.convergence_rho", a.convergence_rho),
            ("photometric.adam.convergence_theta", a.convergence_theta),
            ("photometric.lm.convergence_rho", self.lm.convergence_rho),
            (
                "photometric.lm.convergence_theta",
                self.lm.convergence_theta,
            ),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::invalid(name, format!("{v} is not finite and >= 0")));
            }
        }
        if !(self.lm.initial_lambda.is_finite() && self.lm.initial_lambda > 0.0) {
            return Err(Error::invalid(
                "photometric.lm.initial_lambda",
                format!("{} is not finite and > 0", self.lm.initial_lambda),
            ));
        }
        if let Some(d) = self.lm.huber_delta
            && !(d.is_finite() && d > 0.0)
        {
            return Err(Error::invalid(
                "photometric.lm.huber_delta",
                format!("{d} is not finite and > 0"),
            ));
        }
        Ok(())
    }
}

impl Default for PhotometricConfig {
    /// [`PhotometricConfig::reference`] for a normalised monocular map.
    fn default() -> Self {
        Self::reference(&SceneScale::monocular())
    }
}

/// What one pyramid level did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LevelReport {
    /// Pyramid level (0 = full resolution).
    pub level: usize,
    /// Iterations (Adam steps, or LM backward passes).
    pub iterations: usize,
    /// Forward passes.
    pub forwards: usize,
    /// Cost at the level's start pose with the exposure it started with.
    pub initial_cost: f64,
    /// Cost at the level's end pose and exposure.
    pub final_cost: f64,
    /// Whether the convergence test stopped the level before its iteration budget.
    pub converged: bool,
    /// Wall time of the level, seconds.
    pub seconds: f64,
}

/// The outcome of [`refine`].
#[derive(Debug, Clone, PartialEq)]
pub struct RefineResult {
    /// The refined camera-from-world pose.
    pub t_cw: Se3,
    /// The fitted exposure `(a, b)`: the render compares as `exp(a) I + b`.
    pub exposure: Exposure,
    /// Iterations over all levels.
    pub iterations: usize,
    /// Full-resolution cost at the prior with the exposure reset to `(0, 0)`.
    pub initial_cost: f64,
    /// Full-resolution cost at [`RefineResult::t_cw`] with [`RefineResult::exposure`].
    pub final_cost: f64,
    /// Fraction of the full-resolution mask weight where the final render's opacity exceeds 0.5
    /// (how much of the observed frame the map explains).
    pub coverage: f64,
    /// Per level that ran, coarsest first (a level skipped by the deadline has none).
    pub levels: Vec<LevelReport>,
    /// The deadline of [`refine_until`] stopped the iterations before their convergence test or
    /// iteration cap did (the pose is the best reached by then; the gate judges it as any other).
    pub budget_exhausted: bool,
}

/// What a solver reports for one level ([`refine`] adds the level, forwards and time).
struct SolverOutcome {
    iterations: usize,
    initial_cost: f64,
    final_cost: f64,
    converged: bool,
    budget_exhausted: bool,
}

/// One level's solver ([`adam_level`], [`lm_level`]): updates the pose and exposure in place.
type LevelSolver = fn(
    &mut LevelData<'_>,
    &GaussianMap,
    &mut dyn Rasterizer,
    &PhotometricConfig,
    &mut Se3,
    &mut Exposure,
    Option<Instant>,
) -> Result<SolverOutcome>;

/// Whether `deadline` has passed.
fn past(deadline: Option<Instant>) -> bool {
    deadline.is_some_and(|d| Instant::now() >= d)
}

/// One level's observation, mask and scratch buffers.
pub(super) struct LevelData<'a> {
    observed: &'a ImageF32,
    intrinsics: Intrinsics,
    mask: ImageF32,
    out: RenderOutput,
    upstream_color: ImageF32,
    upstream_opacity: ImageF32,
    weights: ImageF32,
    grads: Gradients,
    forwards: usize,
}

impl<'a> LevelData<'a> {
    pub(super) fn new(
        observed: &'a ImageF32,
        intrinsics: Intrinsics,
        mask: ImageF32,
    ) -> Result<Self> {
        let (w, h) = (observed.width(), observed.height());
        if (mask.width(), mask.height()) != (w, h) || observed.channels() != 3 {
            return Err(Error::size_mismatch(
                "photometric level mask",
                format!("{w}x{h} (and a 3-channel image)"),
                format!("{}x{}", mask.width(), mask.height()),
            ));
        }
        Ok(Self {
            observed,
            intrinsics,
            mask,
            out: RenderOutput::new(w, h)?,
            upstream_color: ImageF32::zeros(w, h, 3)?,
            upstream_opacity: ImageF32::zeros(w, h, 1)?,
            weights: ImageF32::zeros(w, h, 3)?,
            grads: Gradients::default(),
            forwards: 0,
        })
    }

    fn samples(&self) -> f64 {
        (3 * self.mask.width() * self.mask.height()) as f64
    }

    pub(super) fn render(
        &mut self,
        raster: &mut dyn Rasterizer,
        map: &GaussianMap,
        t_cw: &Se3,
        options: &RenderOptions,
    ) -> Result<()> {
        self.forwards += 1;
        raster.forward(
            map,
            &Camera::new(*t_cw, self.intrinsics),
            options,
            &mut self.out,
        )
    }

    /// The masked L1 cost of the latest render at exposure `(a, b)`.
    pub(super) fn cost(&self, a: f64, b: f64) -> f64 {
        let s = a.exp() as f32;
        let b = b as f32;
        let m = self.mask.data();
        let o = self.out.opacity.data();
        let mut sum = 0.0f64;
        for c in 0..3 {
            let r = self.out.color.plane(c);
            let obs = self.observed.plane(c);
            let mut part = 0.0f32;
            for i in 0..m.len() {
                part += m[i] * o[i] * (s * r[i] + b - obs[i]).abs();
            }
            sum += f64::from(part);
        }
        sum / self.samples()
    }

    /// The gradient `[dL/dtau, dL/da, dL/db]` of [`LevelData::cost`] at the latest render:
    /// `dL/dI = (1/N) m o sign(r) s`, `dL/do = (1/N) m sum_c |r|`, `dL/da = sum dL/dI' s I`,
    /// `dL/db = sum dL/dI'` (render module docs on exposure), the twist part from the backward.
    pub(super) fn l1_gradient(
        &mut self,
        raster: &mut dyn Rasterizer,
        a: f64,
        b: f64,
    ) -> Result<[f64; 8]> {
        let s = a.exp() as f32;
        let bf = b as f32;
        let inv_n = (1.0 / self.samples()) as f32;
        let (mut ga, mut gb) = (0.0f64, 0.0f64);
        let m = self.mask.data();
        let o = self.out.opacity.data();
        let go = self.upstream_opacity.data_mut();
        go.fill(0.0);
        for ch in 0..3 {
            let img = self.out.color.plane(ch);
            let obs = self.observed.plane(ch);
            let gc = self.upstream_color.plane_mut(ch);
            let (mut pa, mut pb) = (0.0f32, 0.0f32);
            for i in 0..m.len() {
                let res = s * img[i] + bf - obs[i];
                let d_out = inv_n * m[i] * o[i] * sign(res);
                gc[i] = d_out * s;
                pa += d_out * s * img[i];
                pb += d_out;
                go[i] += inv_n * m[i] * res.abs();
            }
            ga += f64::from(pa);
            gb += f64::from(pb);
        }
        let up = OutputGradients {
            color: Some(&self.upstream_color),
            opacity: Some(&self.upstream_opacity),
            ..Default::default()
        };
        raster.backward(&up, GradientRequest::Pose, &mut self.grads)?;
        let mut grad = [0.0; 8];
        grad[..6].copy_from_slice(self.grads.pose.as_slice());
        grad[EXPOSURE_A] = ga;
        grad[EXPOSURE_B] = gb;
        Ok(grad)
    }

    /// Weighted least-squares gain and offset of the latest render against the observation with
    /// weights `m o` (times the Huber weight at the exposure `(a0, b0)`); `None` when the fit is
    /// degenerate (no weight or a flat render) or the gain is not positive.
    fn fit_exposure(&self, huber: Option<f64>, a0: f64, b0: f64) -> Option<Exposure> {
        let s0 = a0.exp();
        let m = self.mask.data();
        let o = self.out.opacity.data();
        let (mut sw, mut si, mut sii, mut so, mut sio) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for c in 0..3 {
            let r = self.out.color.plane(c);
            let obs = self.observed.plane(c);
            for i in 0..m.len() {
                let base = f64::from(m[i] * o[i]);
                if base <= 0.0 {
                    continue;
                }
                let (iv, ov) = (f64::from(r[i]), f64::from(obs[i]));
                let w = base * huber_weight(s0 * iv + b0 - ov, huber);
                sw += w;
                si += w * iv;
                sii += w * iv * iv;
                so += w * ov;
                sio += w * iv * ov;
            }
        }
        let n = Matrix2::new(sii, si, si, sw);
        let sol = n.try_inverse()? * Vector2::new(sio, so);
        (sol[0] > 1e-6 && sol.iter().all(|v| v.is_finite()))
            .then(|| Exposure::new(sol[0].ln(), sol[1]))
    }
}

/// `min(1, delta / |r|)`, or 1 without a threshold.
fn huber_weight(r: f64, delta: Option<f64>) -> f64 {
    match delta {
        Some(d) if r.abs() > d => d / r.abs(),
        _ => 1.0,
    }
}

/// The combined `rgb_mask x edge_mask` of level 0 and its 2x2 box means for the coarser levels.
pub(super) fn level_masks(frame: &PreparedFrame, levels: usize) -> Result<Vec<ImageF32>> {
    let rgb = frame.rgb_mask();
    let edge = frame.edge_mask();
    if (rgb.width(), rgb.height()) != (edge.width(), edge.height()) {
        return Err(Error::size_mismatch(
            "prepared frame edge mask (vs rgb mask)",
            format!("{}x{}", rgb.width(), rgb.height()),
            format!("{}x{}", edge.width(), edge.height()),
        ));
    }
    let mut m0 = rgb.clone();
    for (v, e) in m0.data_mut().iter_mut().zip(edge.data()) {
        *v *= e;
    }
    let mut masks = vec![m0];
    for l in 1..levels {
        let next = downsample_2x(&masks[l - 1])?;
        masks.push(next);
    }
    Ok(masks)
}

/// Whether a twist step is below both convergence thresholds.
fn step_small(step: &Vector6<f64>, rho: f64, theta: f64) -> bool {
    step.fixed_rows::<3>(0).norm() < rho && step.fixed_rows::<3>(3).norm() < theta
}

/// Refines `prior_t_cw` of `frame` against `map` (module docs); the exposure starts at `(0, 0)`.
///
/// # Errors
/// An invalid configuration, a frame whose masks do not match its pyramid, or a rasterizer error
/// (invalid map or camera). A degenerate cost (no pixel passes the mask, or the map covers none)
/// is not an error: the prior comes back with zero cost and coverage, for the gate to judge.
#[allow(dead_code, reason = "only the unit tests use it")]
pub fn refine(
    map: &GaussianMap,
    prior_t_cw: &Se3,
    frame: &PreparedFrame,
    raster: &mut dyn Rasterizer,
    config: &PhotometricConfig,
) -> Result<RefineResult> {
    refine_until(map, prior_t_cw, frame, raster, config, None)
}

/// [`refine`] with a deadline (the tracker's per-frame time budget): once it has passed, every
/// solver loop stops at its next iteration boundary (coarser levels end early, finer ones run no
/// iteration) and [`RefineResult::budget_exhausted`] is set. The full-resolution costs at the
/// prior and at the result are still evaluated, so the gate can judge the pose: the deadline
/// can be overrun by one solver iteration plus those two renders.
pub fn refine_until(
    map: &GaussianMap,
    prior_t_cw: &Se3,
    frame: &PreparedFrame,
    raster: &mut dyn Rasterizer,
    config: &PhotometricConfig,
    deadline: Option<Instant>,
) -> Result<RefineResult> {
    config.validate()?;
    let available = frame.levels().len();
    let coarsest = config.coarsest_level.min(available.saturating_sub(1));
    if coarsest < config.coarsest_level {
        tracing::debug!(
            requested = config.coarsest_level,
            available,
            "photometric refinement: fewer pyramid levels than configured"
        );
    }
    let masks = level_masks(frame, coarsest + 1)?;
    let mut t_cw = *prior_t_cw;
    let mut exposure = Exposure::IDENTITY;
    let mut reports = Vec::with_capacity(coarsest + 1);
    let mut iterations = 0;
    let mut initial_cost = None;
    let mut final_cost = 0.0;
    let mut coverage = 0.0;
    let mut budget_exhausted = false;
    for (l, mask) in masks.into_iter().enumerate().rev() {
        let level = frame
            .level(l)
            .ok_or_else(|| Error::invalid("prepared frame pyramid", format!("no level {l}")))?;
        let mut data = LevelData::new(&level.image, level.intrinsics, mask)?;
        let started = Instant::now();
        if l == 0 {
            data.render(raster, map, prior_t_cw, &config.render)?;
            initial_cost = Some(data.cost(0.0, 0.0));
        }
        // A level that starts past the deadline runs no solver at all (not even its first
        // evaluation); the costs at level 0 are still rendered below for the gate.
        if past(deadline) {
            budget_exhausted = true;
        } else {
            let solve: LevelSolver = match config.solver {
                Solver::Adam => adam_level,
                Solver::LevenbergMarquardt => lm_level,
            };
            let outcome = solve(
                &mut data,
                map,
                raster,
                config,
                &mut t_cw,
                &mut exposure,
                deadline,
            )?;
            budget_exhausted |= outcome.budget_exhausted;
            let report = LevelReport {
                level: l,
                iterations: outcome.iterations,
                forwards: data.forwards,
                initial_cost: outcome.initial_cost,
                final_cost: outcome.final_cost,
                converged: outcome.converged,
                seconds: started.elapsed().as_secs_f64(),
            };
            tracing::debug!(?report, solver = ?config.solver, "photometric level done");
            iterations += report.iterations;
            reports.push(report);
        }
        if l == 0 {
            data.render(raster, map, &t_cw, &config.render)?;
            final_cost = data.cost(exposure.log_gain, exposure.bias);
            coverage = coverage_of(&data);
        }
    }
    Ok(RefineResult {
        t_cw,
        exposure,
        iterations,
        initial_cost: initial_cost.unwrap_or(final_cost),
        final_cost,
        coverage,
        levels: reports,
        budget_exhausted,
    })
}

/// Fraction of the mask weight where the latest render's opacity exceeds 0.5.
fn coverage_of(data: &LevelData<'_>) -> f64 {
    let m = data.mask.data();
    let o = data.out.opacity.data();
    let (mut total, mut covered) = (0.0f64, 0.0f64);
    for (mv, ov) in m.iter().zip(o) {
        total += f64::from(*mv);
        if *ov > 0.5 {
            covered += f64::from(*mv);
        }
    }
    if total > 0.0 { covered / total } else { 0.0 }
}

/// Adam on one level (module docs); `t_cw` and `exposure` are updated in place.
fn adam_level(
    data: &mut LevelData<'_>,
    map: &GaussianMap,
    raster: &mut dyn Rasterizer,
    config: &PhotometricConfig,
    t_cw: &mut Se3,
    exposure: &mut Exposure,
    deadline: Option<Instant>,
) -> Result<SolverOutcome> {
    let c = &config.adam;
    let (r, t, e) = (c.lr_rho, c.lr_theta, c.lr_exposure);
    let mut adam = PoseExposureAdam::new([r, r, r, t, t, t, e, e], AdamHyper::TORCH_DEFAULT)?;
    let mut initial_cost = None;
    let mut cost = 0.0;
    let mut iterations = 0;
    let mut converged = false;
    let mut budget_exhausted = false;
    while iterations < c.max_iterations {
        data.render(raster, map, t_cw, &config.render)?;
        let (a, b) = (exposure.log_gain, exposure.bias);
        cost = data.cost(a, b);
        initial_cost.get_or_insert(cost);
        // Checked after the cost so that the level still reports the cost it ends at.
        if past(deadline) {
            budget_exhausted = true;
            break;
        }
        let grad = data.l1_gradient(raster, a, b)?;
        let delta = adam.step(&grad)?;
        let tau = Vector6::from_column_slice(&delta[..6]);
        *t_cw = t_cw.left_update(&tau);
        exposure.log_gain += delta[EXPOSURE_A];
        exposure.bias += delta[EXPOSURE_B];
        iterations += 1;
        if step_small(&tau, c.convergence_rho, c.convergence_theta) {
            converged = true;
            break;
        }
    }
    Ok(SolverOutcome {
        iterations,
        initial_cost: initial_cost.unwrap_or(cost),
        final_cost: cost,
        converged,
        budget_exhausted,
    })
}

/// The L1 subgradient: 0 at 0 (a pixel that matches exactly pulls nowhere).
fn sign(v: f32) -> f32 {
    if v > 0.0 {
        1.0
    } else if v < 0.0 {
        -1.0
    } else {
        0.0
    }
}
