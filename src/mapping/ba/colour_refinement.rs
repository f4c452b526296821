//! Final colour refinement: after the last frame, the whole map is optimised against every stored
//! keyframe with the poses held (the reference's `BackEnd.color_refinement`, which OpenGS-SLAM
//! runs before its reported metrics although the paper never mentions it; MonoGS does the same).
//!
//! # What an iteration does
//! One keyframe is rendered at its (final, fixed) pose and exposure; the loss is
//! `(1 - lambda) L1 + lambda (1 - SSIM)` with `lambda = 0.2` (the reference's
//! `opt_params.lambda_dssim`, used only here), the L1 the bundle adjustment's masked mean
//! ([`super::view_loss`], sky term included) and SSIM the 11x11 Gaussian-window SSIM of the
//! exposed render against the observation over the whole image, its gradient masked like the
//! L1's (the caller's mask still removes what it marks); plus the isotropic term. Every
//! Gaussian the view sees steps (visible-only Adam, as in the bundle adjustment).
//!
//! # Detail densification (optional, [`RefinementDensifyConfig`])
//! The map a SLAM run leaves is as dense as its insertion made it: the bundle adjustment's
//! densification fires every 150 iterations and its prune removes every Gaussian under 0.7
//! opacity, so detail the images show (edges, texture) is drawn by too few, too large
//! Gaussians. With `densify` set, the refinement accumulates 3DGS's statistic (the mean
//! screen-space gradient over the views that saw a Gaussian) and every `every` iterations, in
//! the first `until_fraction` of its iterations (and of its time budget, when it has one),
//! clones and splits by 3DGS's rule and prunes what
//! is nearly transparent (`min_opacity`, 3DGS's 0.005) or too large in the world
//! ([`super::super::densify::densify_and_prune`], with no screen-radius prune: 3DGS only prunes
//! by screen size after its opacity resets). Growth goes through the map's [`BudgetGate`],
//! further capped at `max_growth` times the map's size when the refinement began: the map
//! never exceeds its budget, and a refinement never turns a small map into one the machine
//! cannot render in time. Clones and splits inherit their parent's keyframe and observation
//! count. The densification renumbers the Gaussians, so the bundle adjustment's own statistics
//! are reset afterwards (mapping that continues starts a fresh accumulation).
//!
//! # How it differs from the bundle adjustment
//! - No pose, exposure or background moves: the trajectory a caller already read stays valid.
//! - Without `densify`, no densification or pruning: the map's size does not change.
//! - The keyframes are visited in a shuffled order that covers each once before any repeats
//!   (the reference draws each iteration at random, so some views are never visited in short
//!   runs); the shuffle is seeded, so a run is deterministic.
//! - The means' rate is the schedule's at step 20,000 or at the adjuster's counter, whichever is
//!   later: the reference freezes it at its step-20,000 value. The counter itself does not move,
//!   nor (without `densify`) the densification statistics, so mapping can continue afterwards
//!   as if no refinement had run (apart from the better map).
//! - A time budget bounds it besides its iteration count; a run the budget cut is reported, and
//!   only then depends on the machine's speed.

use std::time::Instant;

use crate::error::{Error, Result};
use crate::gaussians::{BudgetGate, GaussianMap};
use crate::imgproc::ImageF32;
use crate::imgproc::ssim::Ssim;
use crate::render::{Camera, GradientRequest, OutputGradients, Rasterizer, RenderOptions};
use crate::rng::Pcg32;

use super::super::densify::{DensifyConfig, DensifyStats, densify_and_prune};
use super::{BaView, LocalBundleAdjuster, ViewState};
use crate::gaussians::map::ParamGroup;

/// The step of the means' schedule the reference freezes the refinement's rate at.
const FROZEN_POSITION_STEP: u64 = 20_000;

/// How long the refinement runs (`mapping.final_refinement_*` in the TOML).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColourRefinementConfig {
    /// Iterations (one keyframe each); 0 = off. The reference: 26,000.
    pub iterations: usize,
    /// Wall-time budget in seconds; 0 = none (iterations alone bound it).
    pub max_seconds: f64,
    /// `lambda` of the D-SSIM term (0.2).
    pub ssim_weight: f32,
    /// Seed of the visiting order.
    pub seed: u64,
    /// Detail densification during the refinement (module docs); `None` keeps the map's size.
    pub densify: Option<RefinementDensifyConfig>,
}

/// The refinement's densification (module docs; `mapping.final_refinement_densify_*`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefinementDensifyConfig {
    /// Densify after every this many iterations (3DGS: 100).
    pub every: usize,
    /// Densify only in this leading fraction of the iterations (and of the time budget, when
    /// there is one), so that what it adds is optimised afterwards (3DGS: 15,000 of 30,000,
    /// 0.5).
    pub until_fraction: f64,
    /// Prune opacity below this at each densification (3DGS: 0.005).
    pub min_opacity: f32,
    /// The map may grow to at most this many times its size when the refinement began (and
    /// never past its budget).
    pub max_growth: f64,
}

impl Default for RefinementDensifyConfig {
    /// 3DGS's interval, window and opacity threshold; at most 4x growth.
    fn default() -> Self {
        Self {
            every: 100,
            until_fraction: 0.5,
            min_opacity: 0.005,
            max_growth: 4.0,
        }
    }
}

impl ColourRefinementConfig {
    /// Checks every field (errors name it, prefixed `mapping.final_refinement_`).
    pub fn validate(&self) -> Result<()> {
        if !(self.max_seconds.is_finite() && self.max_seconds >= 0.0) {
            return Err(Error::invalid(
                "mapping.final_refinement_max_s",
                format!("must be finite and >= 0, got {}", self.max_seconds),
            ));
        }
        if !(0.0..=1.0).contains(&self.ssim_weight) {
            return Err(Error::invalid(
                "mapping.final_refinement_ssim_weight",
                format!("must be in [0, 1], got {}", self.ssim_weight),
            ));
        }
        if let Some(d) = &self.densify {
            if d.every == 0 {
                return Err(Error::invalid(
                    "mapping.final_refinement_densify_every",
                    "must be > 0 (0 in the TOML turns the densification off)",
                ));
            }
            if !(0.0..=1.0).contains(&d.until_fraction) {
                return Err(Error::invalid(
                    "mapping.final_refinement_densify_until",
                    format!("must be in [0, 1], got {}", d.until_fraction),
                ));
            }
            if !(0.0..1.0).contains(&d.min_opacity) {
                return Err(Error::invalid(
                    "mapping.final_refinement_densify_min_opacity",
                    format!("must be in [0, 1), got {}", d.min_opacity),
                ));
            }
            if !(d.max_growth.is_finite() && d.max_growth >= 1.0) {
                return Err(Error::invalid(
                    "mapping.final_refinement_densify_max_growth",
                    format!("must be finite and >= 1, got {}", d.max_growth),
                ));
            }
        }
        Ok(())
    }
}

/// What a refinement did (`metrics.json` `final_refinement`).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct ColourRefinementReport {
    /// Iterations run.
    pub iterations: usize,
    /// Keyframes it drew from.
    pub keyframes: usize,
    /// The time budget ended it before its iterations.
    pub stopped_by_time: bool,
    /// Mean loss per iteration over the first pass through the keyframes (before their steps).
    pub first_pass_loss: f64,
    /// Mean loss per iteration over the last pass (before their steps).
    pub last_pass_loss: f64,
    /// Wall time, seconds.
    pub seconds: f64,
    /// Gaussians when it began.
    pub gaussians_start: usize,
    /// Gaussians when it ended.
    pub gaussians_end: usize,
    /// Densifications run (0 without `densify`).
    pub densifications: usize,
    /// Clones its densification added.
    pub cloned: usize,
    /// Gaussians its densification split.
    pub split: usize,
    /// Gaussians its densification pruned.
    pub pruned: usize,
    /// Clones and splits the budget (or the growth cap) refused.
    pub refused: usize,
}

impl LocalBundleAdjuster {
    /// Runs the final colour refinement over `views` at `states` (module docs); `map` must be
    /// the map this adjuster optimises (appended Gaussians get fresh optimiser state); `gate`
    /// bounds the densification's growth.
    ///
    /// # Errors
    /// [`Error::SizeMismatch`] when states and views disagree, the views' own validation errors
    /// (nothing changes then); rasterizer and optimiser errors, with the map as far as the
    /// iterations so far left it (every step checks its gradients before writing).
    pub fn refine_colours(
        &mut self,
        raster: &mut dyn Rasterizer,
        map: &mut GaussianMap,
        views: &[BaView<'_>],
        states: &[ViewState],
        gate: &BudgetGate,
        config: &ColourRefinementConfig,
    ) -> Result<ColourRefinementReport> {
        config.validate()?;
        if views.len() != states.len() {
            return Err(Error::size_mismatch(
                "colour refinement states",
                views.len(),
                states.len(),
            ));
        }
        for (i, v) in views.iter().enumerate() {
            v.validate(i)?;
        }
        let started = Instant::now();
        let mut report = ColourRefinementReport {
            keyframes: views.len(),
            gaussians_start: map.len(),
            gaussians_end: map.len(),
            ..Default::default()
        };
        if views.is_empty() || config.iterations == 0 || map.len() == 0 {
            return Ok(report);
        }
        self.sync(map)?;
        // The growth cap, within the map's own budget.
        let detail = config.densify.map(|d| {
            let cap = (map.len() as f64 * d.max_growth).floor() as usize;
            let densify = DensifyConfig {
                min_opacity: d.min_opacity,
                max_screen_radius_px: None,
                ..self.config.densify
            };
            let last = (config.iterations as f64 * d.until_fraction).floor() as usize;
            (d.every, last, densify, gate.capped(cap.max(map.len())))
        });
        let until_s = config.max_seconds * config.densify.map_or(0.0, |d| d.until_fraction);
        let mut stats = DensifyStats::new(if detail.is_some() { map.len() } else { 0 });
        let step = self.iteration.max(FROZEN_POSITION_STEP);
        self.adam
            .set_lr(ParamGroup::Means, self.config.position_schedule.lr(step))?;
        let options = RenderOptions {
            background: self.background.color(),
            ..self.config.render
        };
        let mut rng = Pcg32::new(config.seed ^ 0xc0f0_2e11_9e37_79b9);
        let mut order: Vec<usize> = Vec::with_capacity(views.len());
        let mut ssim = Ssim::new();
        let mut exposed = ImageF32::zeros(1, 1, 3)?;
        let mut ssim_grad = ImageF32::zeros(1, 1, 3)?;
        let (mut pass_loss, mut pass_len) = (0.0f64, 0usize);
        let mut first_pass: Option<f64> = None;
        let lambda = config.ssim_weight;
        for it in 0..config.iterations {
            if config.max_seconds > 0.0 && started.elapsed().as_secs_f64() >= config.max_seconds {
                report.stopped_by_time = true;
                break;
            }
            if order.is_empty() {
                if it > 0 {
                    let mean = pass_loss / pass_len as f64;
                    first_pass.get_or_insert(mean);
                    report.last_pass_loss = mean;
                    (pass_loss, pass_len) = (0.0, 0);
                }
                order.extend(0..views.len());
                shuffle(&mut order, &mut rng);
            }
            let slot = order.pop().unwrap_or(0);
            let (view, state) = (&views[slot], &states[slot]);
            let camera = Camera::new(state.t_cw, view.intrinsics);
            raster.forward(map, &camera, &options, &mut self.scratch.out)?;
            let (w, h) = (camera.width(), camera.height());
            self.scratch.ensure_image(w, h)?;
            let n = map.len();
            self.scratch.reset_sums(n);
            let (l1, _, _) = self.view_loss(view, state)?;
            let mut loss = f64::from(1.0 - lambda) * l1;
            if lambda > 0.0 {
                if (exposed.width(), exposed.height()) != (w, h) {
                    exposed = ImageF32::zeros(w, h, 3)?;
                    ssim_grad = ImageF32::zeros(w, h, 3)?;
                }
                let gain = state.exposure.log_gain.exp() as f32;
                let bias = state.exposure.bias as f32;
                for c in 0..3 {
                    let src = self.scratch.out.color.plane(c);
                    for (e, &v) in exposed.plane_mut(c).iter_mut().zip(src) {
                        *e = gain * v + bias;
                    }
                }
                let s = ssim.ssim_with_grad(&exposed, view.image, &mut ssim_grad)?;
                loss += f64::from(lambda) * (1.0 - s);
                let mask = self.scratch.loss_mask.data();
                for c in 0..3 {
                    let g = ssim_grad.plane(c);
                    let up = self.scratch.up_color.plane_mut(c);
                    for p in 0..up.len() {
                        // d/dI of lambda (1 - SSIM(gain I + b)) = -lambda gain dSSIM/dI'.
                        up[p] = (1.0 - lambda) * up[p] - lambda * gain * mask[p] * g[p];
                    }
                }
            }
            let up = OutputGradients {
                color: Some(&self.scratch.up_color),
                opacity: Some(&self.scratch.up_opacity),
                depth: None,
            };
            raster.backward(&up, GradientRequest::All, &mut self.scratch.grads)?;
            self.accumulate_gradients()?;
            loss += self.add_isotropic_term(map)?;
            self.step_visible_gaussians(map)?;
            pass_loss += loss;
            pass_len += 1;
            report.iterations += 1;
            if let Some((every, last, densify, capped)) = &detail {
                let g = &self.scratch.grads;
                stats.accumulate(&g.mean2d_ndc_norm, &self.scratch.out.radii)?;
                // The window is the leading fraction of the iterations and, under a time
                // budget, of the seconds too: what is added must have time to be optimised.
                let in_time =
                    config.max_seconds == 0.0 || started.elapsed().as_secs_f64() < until_s;
                if report.iterations % every == 0 && report.iterations <= *last && in_time {
                    let seed = config.seed ^ (report.iterations as u64).wrapping_mul(0x2545_f491);
                    let d =
                        densify_and_prune(map, &mut self.adam, &mut stats, densify, capped, seed)?;
                    report.densifications += 1;
                    report.cloned += d.cloned;
                    report.split += d.split;
                    report.pruned += d.pruned;
                    report.refused += d.refused;
                    // The bundle adjustment's statistics no longer match the renumbered map.
                    self.stats = DensifyStats::new(map.len());
                }
            }
        }
        report.gaussians_end = map.len();
        if pass_len > 0 {
            let mean = pass_loss / pass_len as f64;
            first_pass.get_or_insert(mean);
            report.last_pass_loss = mean;
        }
        report.first_pass_loss = first_pass.unwrap_or(0.0);
        // The bundle adjustment sets its own rate at every step; restore it anyway so that a
        // reader of the optimiser sees the schedule's value.
        self.adam.set_lr(
            ParamGroup::Means,
            self.config.position_schedule.lr(self.iteration),
        )?;
        report.seconds = started.elapsed().as_secs_f64();
        tracing::info!(
            iterations = report.iterations,
            keyframes = report.keyframes,
            first_pass_loss = report.first_pass_loss,
            last_pass_loss = report.last_pass_loss,
            seconds = report.seconds,
            stopped_by_time = report.stopped_by_time,
            gaussians_start = report.gaussians_start,
            gaussians_end = report.gaussians_end,
            cloned = report.cloned,
            split = report.split,
            pruned = report.pruned,
            "final colour refinement"
        );
        Ok(report)
    }
}

/// Fisher-Yates with the seeded generator.
fn shuffle(items: &mut [usize], rng: &mut Pcg32) {
    for i in (1..items.len()).rev() {
        let j = rng.below((i + 1) as u32) as usize;
        items.swap(i, j);
    }
}
