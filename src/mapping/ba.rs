//! Local-window bundle adjustment: per keyframe, the Gaussians, the newest window poses and the
//! window exposures are optimised jointly against the window's keyframes (OpenGS-SLAM section
//! III-D, eq. 11-12; the reference loop is `map` in OpenGS-SLAM's `utils/slam_backend.py`, as
//! in MonoGS, with the hyperparameters of its `configs/mono/waymo/base_config.yaml`).
//!
//! # Loss (one iteration)
//! Over the window views `W` and `random_older_views` (2) distinct keyframes drawn from outside
//! the window with a seeded RNG:
//!
//! `L = sum_{v in W u R} L1_v + lambda_iso L_iso + sum_v w_sky mean_p(sky_vp o_vp)`
//!
//! - `L1_v = 1 / (3 H W) sum_{p,c} M_p |exp(a_v) I_vpc + b_v - O_vpc|`, the reference's
//!   `get_loss_mapping_rgb`: the mean over all samples, `M` = the RGB-boundary mask
//!   (`R + G + B > 0.01` of the observation) times the view's optional mask. Unlike tracking,
//!   mapping does not weight by the rendered opacity (as the reference). The views are summed,
//!   not averaged, as the reference.
//! - `L_iso` is the mean over Gaussians and axes ([`super::iso`]; the paper writes a sum, the
//!   code a mean, we use the mean); `lambda_iso` = 10 reference units.
//! - The sky term (ours; [`super::background`]) only where a view carries a sky mask.
//!
//! # What moves
//! - Every Gaussian seen in the iteration (visible-only Adam, the default: a Gaussian no view
//!   of the iteration sees does not step, so it also ignores its isotropic gradient; dense Adam
//!   for reference parity), the means' rate from the log-linear schedule at the persistent
//!   iteration counter (which the adaptive learning rate may move back,
//!   [`LocalBundleAdjuster::set_iteration_count`]).
//! - The poses of the first `pose_window` window entries (newest first: 3 per keyframe, 7 in the
//!   initial BA) with the tracking rates x 0.5, updated as `T_cw <- Exp(tau) T_cw` every
//!   iteration; the exposures `(a, b)` of every window view. With `pose_trust` (ours, off in the
//!   paper's schedule) a free pose is projected back into the trust region around its tracked
//!   pose after every step ([`pose_anchor`]). The fixed keyframe (the first
//!   keyframe) moves in neither pose nor exposure, which fixes the gauge (and the brightness
//!   gauge). Pose and exposure Adam state is created per call, as the reference's
//!   per-keyframe optimiser; the random older views use their exposures read-only.
//! - The learnable background colour.
//!
//! # Schedule
//! The counter increments at the top of each iteration; when
//! [`DensifyConfig::is_due`](super::densify::DensifyConfig::is_due) (`% 150 == 50`) the map is
//! densified and pruned through the [`BudgetGate`] before the step, and the Gaussians do not step
//! that iteration (in the reference, the rebuilt parameter tensors have no gradient). After the
//! iterations, the covisibility prune (a forward over the window, counting the keyframes whose
//! render touched each Gaussian) runs when the window is full.
//!
//! Beyond the paper, an iteration may render a sample of the window, the counter then advancing
//! by the fraction of the views rendered, and a call may stop once its loss is flat
//! ([`schedule`]); both are off in the paper's schedule.
//!
//! # Deviations from the reference (bugs fixed)
//! - Gradient leak: the reference's prune pass runs a backward and never clears the gradients, which
//!   leak into the next mapping step; here the covisibility pass is forward-only.
//! - The covisibility counts are written to `GaussianMap::observation_count`.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use crate::error::{Error, Result};
use crate::exposure::Exposure;
use crate::gaussians::map::ParamGroup;
use crate::gaussians::{BudgetGate, GaussianMap, SceneScale};
use crate::geometry::{Intrinsics, Se3};
use crate::imgproc::ImageF32;
use crate::imgproc::masks::RGB_BOUNDARY_THRESHOLD;
use crate::optim::small_adam::{EXPOSURE_A, EXPOSURE_B};
use crate::optim::{
    AdamHyper, ExponLr, GaussianAdam, GaussianAdamConfig, GaussianGrads, PoseExposureAdam,
    reference_pose_exposure_lrs, visible_indices,
};
use crate::render::{
    Camera, GradientRequest, Gradients, OutputGradients, Rasterizer, RenderOptions, RenderOutput,
};
use crate::rng::Pcg32;

use super::background::{Background, BackgroundConfig, check_mask};
use super::densify::{
    CovisibilityScope, DensifyConfig, DensifyReport, DensifyStats, densify_and_prune,
    prune_by_covisibility,
};
use super::iso::add_isotropic_loss;
pub use colour_refinement::{
    ColourRefinementConfig, ColourRefinementReport, RefinementDensifyConfig,
};
pub use pose_anchor::{PoseAnchor, PoseTrustConfig};
pub use schedule::EarlyStopConfig;
use schedule::{EarlyStop, ScheduleClock, sample_window_views};

/// One keyframe as the bundle adjustment sees it (read-only inputs).
#[derive(Debug, Clone, Copy)]
pub struct BaView<'a> {
    /// The keyframe's id (the tag `GaussianMap::created_by_keyframe` uses).
    pub keyframe_id: u32,
    /// The observed image at the mapping resolution, linear RGB, 3 planes.
    pub image: &'a ImageF32,
    /// Optional per-pixel weight in [0, 1] (1 plane), multiplied into the RGB-boundary mask
    /// (e.g. to drop dynamic objects).
    pub mask: Option<&'a ImageF32>,
    /// Optional sky mask (1 plane, 1 = sky) for the background model.
    pub sky: Option<&'a ImageF32>,
    /// Intrinsics at the image's size.
    pub intrinsics: Intrinsics,
}

impl BaView<'_> {
    fn validate(&self, index: usize) -> Result<()> {
        let what = format!(
            "bundle adjustment view {index} (keyframe {})",
            self.keyframe_id
        );
        self.intrinsics.validate()?;
        let (w, h) = (
            self.intrinsics.width as usize,
            self.intrinsics.height as usize,
        );
        if (self.image.width(), self.image.height()) != (w, h) || self.image.channels() != 3 {
            return Err(Error::size_mismatch(
                format!("{what} image"),
                format!("{w}x{h}x3 (the intrinsics' size)"),
                format!(
                    "{}x{}x{}",
                    self.image.width(),
                    self.image.height(),
                    self.image.channels()
                ),
            ));
        }
        if let Some(m) = self.mask {
            check_mask(self.image, m, &format!("{what} mask"))?;
        }
        if let Some(s) = self.sky {
            check_mask(self.image, s, &format!("{what} sky mask"))?;
        }
        Ok(())
    }
}

/// A keyframe's optimised state: the camera-from-world pose and the exposure `(a, b)` of the
/// affine brightness model `exp(a) I + b` applied to its render.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewState {
    /// Camera-from-world pose.
    pub t_cw: Se3,
    /// `(a, b)`.
    pub exposure: Exposure,
    /// The trust region a free pose is projected back into after every step
    /// ([`pose_anchor`]); `None` leaves it free (the paper).
    pub anchor: Option<PoseAnchor>,
}

impl ViewState {
    /// A state at `t_cw` with neutral exposure.
    pub fn new(t_cw: Se3) -> Self {
        Self {
            t_cw,
            exposure: Exposure::IDENTITY,
            anchor: None,
        }
    }
}

/// When the covisibility prune runs after a call's iterations.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CovisibilityPrune {
    /// Never.
    Off,
    /// With a full window: Gaussians created by the newest keyframes (the reference after
    /// initialisation).
    RecentKeyframes,
    /// With a full window: every Gaussian (the reference before initialisation).
    All,
}

/// One call's schedule.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BaRun {
    /// Iterations.
    pub iterations: usize,
    /// How many of the newest window entries have a free pose (the fixed keyframe never does).
    pub pose_window: usize,
    /// The keyframe whose pose and exposure never move (the first keyframe).
    pub fixed_keyframe: Option<u32>,
    /// The prune pass after the iterations.
    pub covisibility_prune: CovisibilityPrune,
}

impl BaRun {
    /// A new keyframe's mapping: 150 iterations, 3 free poses, covisibility prune of recent
    /// Gaussians.
    pub fn per_keyframe(config: &BaConfig, fixed_keyframe: Option<u32>) -> Self {
        Self {
            iterations: config.iterations_per_keyframe,
            pose_window: config.pose_window,
            fixed_keyframe,
            covisibility_prune: CovisibilityPrune::RecentKeyframes,
        }
    }

    /// The initial BA when the window first fills: 300 iterations, 7 free poses, covisibility
    /// prune over every Gaussian.
    pub fn initial(config: &BaConfig, fixed_keyframe: Option<u32>) -> Self {
        Self {
            iterations: config.initial_iterations,
            pose_window: config.initial_pose_window,
            fixed_keyframe,
            covisibility_prune: CovisibilityPrune::All,
        }
    }

    /// Idle iterations between keyframes (the reference maps one iteration at a time while no
    /// keyframe waits): the keyframe's pose window, no prune.
    pub fn idle(config: &BaConfig, iterations: usize, fixed_keyframe: Option<u32>) -> Self {
        Self {
            iterations,
            pose_window: config.pose_window,
            fixed_keyframe,
            covisibility_prune: CovisibilityPrune::Off,
        }
    }
}

/// Settings of the bundle adjustment (reference values in [`BaConfig::reference`]; the paper's
/// schedule renders every view in every iteration and runs every iteration: `views_per_iteration
/// = 0`, `early_stop = None`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaConfig {
    /// Iterations per keyframe (150; MonoGS: 10).
    pub iterations_per_keyframe: usize,
    /// Iterations of the initial BA (300).
    pub initial_iterations: usize,
    /// Free poses per keyframe (3).
    pub pose_window: usize,
    /// Free poses in the initial BA (7 = window - 1).
    pub initial_pose_window: usize,
    /// The window size at which the covisibility prune applies (8).
    pub window_size: usize,
    /// Keyframes from outside the window added per iteration (2).
    pub random_older_views: usize,
    /// Tracking learning rates `[rho(3), theta(3), a, b]`; the pose part is multiplied by
    /// [`BaConfig::pose_lr_factor`].
    pub pose_exposure_lrs: [f64; 8],
    /// Factor on the pose rates in mapping (0.5).
    pub pose_lr_factor: f64,
    /// `lambda_iso` (10 reference units, [`SceneScale::isotropic_weight`]).
    pub isotropic_weight: f32,
    /// The RGB-boundary threshold of the loss mask (0.01).
    pub rgb_boundary_threshold: f32,
    /// Densification and pruning.
    pub densify: DensifyConfig,
    /// The covisibility prune removes Gaussians seen by at most this many window keyframes (3).
    pub covisibility_max_observations: u32,
    /// ... created by one of this many newest window keyframes (3: ids `>=` the third newest).
    pub covisibility_newest: usize,
    /// The Gaussians' optimiser.
    pub gaussian_adam: GaussianAdamConfig,
    /// The means' learning-rate schedule over the iteration counter.
    pub position_schedule: ExponLr,
    /// The background model.
    pub background: BackgroundConfig,
    /// Rendering options (the background field is overwritten by the background model).
    pub render: RenderOptions,
    /// Seed of the random older views and of the split positions.
    pub seed: u64,
    /// Window views rendered per iteration, the newest keyframe included; 0 renders all (the
    /// paper). The random older views come on top ([`schedule`], "View sampling").
    pub views_per_iteration: usize,
    /// Stop a call once its loss stops falling ([`schedule`], "Convergence stop"); `None` runs
    /// every iteration (the paper).
    pub early_stop: Option<EarlyStopConfig>,
    /// Keep every free keyframe pose within the tracker's trust region of its tracked pose
    /// ([`pose_anchor`]); `None` leaves the poses free (the paper).
    pub pose_trust: Option<PoseTrustConfig>,
}

impl BaConfig {
    /// The reference values in the units of `scale`.
    pub fn reference(scale: &SceneScale) -> Self {
        Self {
            iterations_per_keyframe: 150,
            initial_iterations: 300,
            pose_window: 3,
            initial_pose_window: 7,
            window_size: 8,
            random_older_views: 2,
            pose_exposure_lrs: reference_pose_exposure_lrs(scale),
            pose_lr_factor: 0.5,
            isotropic_weight: scale.isotropic_weight(),
            rgb_boundary_threshold: RGB_BOUNDARY_THRESHOLD,
            densify: DensifyConfig::reference(scale),
            covisibility_max_observations: 3,
            covisibility_newest: 3,
            gaussian_adam: GaussianAdamConfig::reference(scale),
            position_schedule: ExponLr::for_positions(scale),
            background: BackgroundConfig::default(),
            render: RenderOptions {
                near: scale.near_plane(),
                ..RenderOptions::default()
            },
            seed: 0,
            views_per_iteration: 0,
            early_stop: None,
            pose_trust: None,
        }
    }

    /// Checks every field (errors name it).
    pub fn validate(&self) -> Result<()> {
        self.densify.validate()?;
        self.background.validate()?;
        self.render.validate()?;
        for (i, lr) in self.pose_exposure_lrs.iter().enumerate() {
            if !(lr.is_finite() && *lr >= 0.0) {
                return Err(Error::invalid(
                    format!("ba.pose_exposure_lrs[{i}]"),
                    format!("{lr} is not finite and >= 0"),
                ));
            }
        }
        for (name, v) in [
            ("ba.pose_lr_factor", self.pose_lr_factor),
            ("ba.isotropic_weight", f64::from(self.isotropic_weight)),
            (
                "ba.rgb_boundary_threshold",
                f64::from(self.rgb_boundary_threshold),
            ),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::invalid(name, format!("{v} is not finite and >= 0")));
            }
        }
        if self.covisibility_newest == 0 {
            return Err(Error::invalid("ba.covisibility_newest", "must be > 0"));
        }
        if let Some(e) = &self.early_stop {
            e.validate()?;
        }
        if let Some(t) = &self.pose_trust {
            t.validate()?;
        }
        Ok(())
    }
}

/// Wall time per stage, seconds.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimes {
    /// Forward passes.
    pub render: f64,
    /// Residuals, loss and upstream gradients (incl. the isotropic term).
    pub loss: f64,
    /// Backward passes and the gradient accumulation.
    pub backward: f64,
    /// Optimiser steps (Gaussians, poses, exposures, background).
    pub step: f64,
    /// Densify and prune.
    pub densify: f64,
    /// The covisibility pass and prune.
    pub covisibility: f64,
}

impl StageTimes {
    /// The sum of the stages.
    pub fn total(&self) -> f64 {
        self.render + self.loss + self.backward + self.step + self.densify + self.covisibility
    }
}

/// What one call did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaReport {
    /// Iterations run.
    pub iterations: usize,
    /// Views rendered per iteration (window plus random older views; with view sampling the
    /// mean over the call's iterations, rounded).
    pub views_per_iteration: usize,
    /// Forward renders of the call's iterations (the covisibility pass not included).
    pub view_renders: usize,
    /// How far the call advanced the iteration counter (= `iterations` for the paper's
    /// schedule; fewer with view sampling, [`schedule`], "View-iteration counting").
    pub schedule_steps: u64,
    /// Whether the convergence stop ended the call before `iterations` of the run.
    pub stopped_early: bool,
    /// Free poses.
    pub free_poses: usize,
    /// Total loss of the first iteration (before its step).
    pub initial_loss: f64,
    /// Total loss of the last iteration (before its step).
    pub final_loss: f64,
    /// Time per stage.
    pub times: StageTimes,
    /// Densification totals over the call.
    pub densify: DensifyReport,
    /// Gaussians removed by the covisibility prune.
    pub covisibility_pruned: usize,
    /// Map size at the end.
    pub map_size: usize,
    /// The iteration counter at the end.
    pub iteration_count: u64,
}

/// Reused per-view buffers.
#[derive(Debug)]
struct Scratch {
    out: RenderOutput,
    up_color: ImageF32,
    up_opacity: ImageF32,
    loss_mask: ImageF32,
    grads: Gradients,
    sums: [Vec<f32>; 5],
    vis_radii: Vec<u32>,
    visible: Vec<u32>,
    observations: Vec<u32>,
}

impl Scratch {
    fn new() -> Result<Self> {
        Ok(Self {
            out: RenderOutput::new(1, 1)?,
            up_color: ImageF32::zeros(1, 1, 3)?,
            up_opacity: ImageF32::zeros(1, 1, 1)?,
            loss_mask: ImageF32::zeros(1, 1, 1)?,
            grads: Gradients::default(),
            sums: Default::default(),
            vis_radii: Vec::new(),
            visible: Vec::new(),
            observations: Vec::new(),
        })
    }

    fn ensure_image(&mut self, w: usize, h: usize) -> Result<()> {
        if (self.up_color.width(), self.up_color.height()) != (w, h) {
            self.up_color = ImageF32::zeros(w, h, 3)?;
            self.up_opacity = ImageF32::zeros(w, h, 1)?;
            self.loss_mask = ImageF32::zeros(w, h, 1)?;
        }
        Ok(())
    }

    fn reset_sums(&mut self, n: usize) {
        for g in ParamGroup::ALL {
            let s = &mut self.sums[g.index()];
            s.clear();
            s.resize(n * g.width(), 0.0);
        }
        self.vis_radii.clear();
        self.vis_radii.resize(n, 0);
    }
}

/// The mapper's optimiser of the map: Gaussian Adam state, densification statistics, the
/// background and the iteration counter persist across keyframes.
#[derive(Debug)]
pub struct LocalBundleAdjuster {
    config: BaConfig,
    adam: GaussianAdam,
    stats: DensifyStats,
    background: Background,
    iteration: u64,
    rng: Pcg32,
    scratch: Scratch,
    /// The view sampler's generator (apart from `rng`, so the older views' draws do not depend
    /// on the sampling).
    view_rng: Pcg32,
    clock: ScheduleClock,
    /// View-iterations per window keyframe id (the sampler's weights).
    view_iterations: BTreeMap<u32, u64>,
    /// Set by another thread to end a call at its next iteration ([`Self::cut_short_flag`]).
    cut_short: Arc<AtomicBool>,
}

impl LocalBundleAdjuster {
    /// An adjuster for a map of `map_len` Gaussians.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for an invalid configuration.
    pub fn new(config: BaConfig, map_len: usize) -> Result<Self> {
        config.validate()?;
        Ok(Self {
            adam: GaussianAdam::new(config.gaussian_adam, map_len)?,
            stats: DensifyStats::new(map_len),
            background: Background::new(config.background)?,
            iteration: 0,
            rng: Pcg32::new(config.seed),
            scratch: Scratch::new()?,
            view_rng: Pcg32::new(config.seed ^ 0x5ba3_71e5_0f7e_a5d1),
            clock: ScheduleClock::default(),
            view_iterations: BTreeMap::new(),
            cut_short: Arc::new(AtomicBool::new(false)),
            config,
        })
    }

    /// A flag that, while set, ends [`Self::run`] before its next iteration (the map and poses
    /// as the iterations so far left them, `stopped_early` in the report): how a stopping
    /// process bounds the wait for the keyframe being mapped. Never set in normal runs.
    pub fn cut_short_flag(&self) -> Arc<AtomicBool> {
        Arc::clone(&self.cut_short)
    }

    /// The configuration.
    pub fn config(&self) -> &BaConfig {
        &self.config
    }

    /// The background model (its colour goes into every render of the map).
    pub fn background(&self) -> &Background {
        &self.background
    }

    /// The map moved into a gauge `scale` times larger: `config` is the configuration for the
    /// new units (its lengths and length rates scaled), and the means' Adam moments follow
    /// ([`GaussianAdam::rescale_moments`]). The counters, the background, the densification
    /// statistics (screen-space) and the generators are unchanged.
    ///
    /// # Errors
    /// The config's validation errors; nothing changes then.
    pub fn change_gauge(&mut self, scale: f64, config: BaConfig) -> Result<()> {
        config.validate()?;
        self.adam.set_lrs(config.gaussian_adam.lrs)?;
        self.adam
            .rescale_moments(crate::gaussians::ParamGroup::Means, scale as f32);
        self.config = config;
        Ok(())
    }

    /// Mutable access to the background (e.g. [`Background::initialise_from_sky`]).
    pub fn background_mut(&mut self) -> &mut Background {
        &mut self.background
    }

    /// The Gaussians' optimiser state (its bytes per Gaussian go into the budget).
    pub fn optimiser(&self) -> &GaussianAdam {
        &self.adam
    }

    /// The iteration counter that drives the position schedule and the densify schedule.
    pub fn iteration_count(&self) -> u64 {
        self.iteration
    }

    /// Sets the iteration counter (the adaptive learning rate, paper eq. 10, moves it back).
    pub fn set_iteration_count(&mut self, iteration: u64) {
        self.iteration = iteration;
    }

    /// Tells the adjuster that the map was compacted with `keep` outside it (e.g. coarsening
    /// under the budget), so its per-Gaussian state follows. Appends need no call: Gaussians
    /// appended at the end of the map get zero state at the next [`LocalBundleAdjuster::run`]
    /// (or here, when a mask covers them first).
    ///
    /// # Errors
    /// [`Error::SizeMismatch`] for a mask shorter than the state; nothing changes then.
    pub fn retain(&mut self, keep: &[bool]) -> Result<()> {
        if keep.len() < self.adam.len() || keep.len() < self.stats.len() {
            return Err(Error::size_mismatch(
                "LocalBundleAdjuster::retain mask",
                self.adam.len(),
                keep.len(),
            ));
        }
        // Gaussians added since the last run (every Gaussian of a map restored from a session)
        // have no optimiser state yet: they get the fresh state `sync` would give them.
        self.adam.append(keep.len() - self.adam.len());
        self.stats.resize(keep.len());
        self.adam.retain(keep)?;
        self.stats.retain(keep)?;
        Ok(())
    }

    fn sync(&mut self, map: &GaussianMap) -> Result<()> {
        map.check_lengths()?;
        let n = map.len();
        if self.adam.len() > n {
            return Err(Error::InvalidState(format!(
                "the map shrank from {} to {n} Gaussians without LocalBundleAdjuster::retain",
                self.adam.len()
            )));
        }
        self.adam.append(n - self.adam.len());
        self.stats.resize(n);
        Ok(())
    }

    /// Runs `run.iterations` of the bundle adjustment over `window` (newest first) with states
    /// `states`, drawing random views from `older` (states `older_states`, read-only), then the
    /// covisibility prune. `gate` bounds densification.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] / [`Error::SizeMismatch`] for an empty window, states that do not
    /// match the views, or views whose images, masks and intrinsics disagree; rasterizer and
    /// optimiser errors. Inputs are checked before anything changes; an error inside an
    /// iteration stops the call with the map and states as far as that iteration got (every
    /// step checks its gradients before writing, so they stay finite).
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &mut self,
        raster: &mut dyn Rasterizer,
        map: &mut GaussianMap,
        gate: &BudgetGate,
        window: &[BaView<'_>],
        states: &mut [ViewState],
        older: &[BaView<'_>],
        older_states: &[ViewState],
        run: &BaRun,
    ) -> Result<BaReport> {
        if window.is_empty() {
            return Err(Error::invalid("bundle adjustment window", "is empty"));
        }
        for (what, views, n) in [
            ("window states", window.len(), states.len()),
            ("older states", older.len(), older_states.len()),
        ] {
            if views != n {
                return Err(Error::size_mismatch(
                    format!("bundle adjustment {what}"),
                    views,
                    n,
                ));
            }
        }
        for (i, v) in window.iter().chain(older).enumerate() {
            v.validate(i)?;
        }
        self.sync(map)?;

        let free: Vec<bool> = window
            .iter()
            .enumerate()
            .map(|(i, v)| i < run.pose_window && Some(v.keyframe_id) != run.fixed_keyframe)
            .collect();
        let optimised: Vec<bool> = window
            .iter()
            .map(|v| Some(v.keyframe_id) != run.fixed_keyframe)
            .collect();
        let mut lrs = self.config.pose_exposure_lrs;
        for lr in &mut lrs[..6] {
            *lr *= self.config.pose_lr_factor;
        }
        let mut pose_adams =
            vec![PoseExposureAdam::new(lrs, AdamHyper::TORCH_DEFAULT)?; window.len()];

        let n_random = self.config.random_older_views.min(older.len());
        let mut random = vec![0usize; n_random];
        let mut pose_grads = vec![[0.0f64; 8]; window.len()];
        let mut times = StageTimes::default();
        // The sampler's weights: only the window's keyframes are sampled (module `schedule`).
        self.view_iterations
            .retain(|id, _| window.iter().any(|v| v.keyframe_id == *id));
        let mut view_counts: Vec<u64> = window
            .iter()
            .map(|v| {
                self.view_iterations
                    .get(&v.keyframe_id)
                    .copied()
                    .unwrap_or(0)
            })
            .collect();
        let mut sampled: Vec<usize> = Vec::with_capacity(window.len());
        let mut early_stop = self.config.early_stop.map(EarlyStop::new);
        let full_views = window.len() + n_random;
        let mut report = BaReport {
            iterations: 0,
            views_per_iteration: full_views,
            view_renders: 0,
            schedule_steps: 0,
            stopped_early: false,
            free_poses: free.iter().filter(|&&f| f).count(),
            initial_loss: 0.0,
            final_loss: 0.0,
            times,
            densify: DensifyReport::default(),
            covisibility_pruned: 0,
            map_size: map.len(),
            iteration_count: self.iteration,
        };

        for it in 0..run.iterations {
            if self.cut_short.load(Ordering::Relaxed) {
                report.stopped_early = true;
                tracing::warn!(
                    iterations = it,
                    of = run.iterations,
                    "bundle adjustment cut short (the process is stopping)"
                );
                break;
            }
            sample_window_views(
                &view_counts,
                self.config.views_per_iteration,
                &mut self.view_rng,
                &mut sampled,
            );
            let rendered = sampled.len() + n_random;
            let counted = self.clock.tick(rendered, full_views);
            if counted {
                self.iteration += 1;
                report.schedule_steps += 1;
            }
            self.rng.sample_distinct(older.len(), &mut random);
            let n = map.len();
            self.scratch.reset_sums(n);
            pose_grads.fill([0.0; 8]);
            let mut bg_grad = [0.0f64; 3];
            let mut loss = 0.0f64;
            let options = RenderOptions {
                background: self.background.color(),
                ..self.config.render
            };
            let slots = sampled
                .iter()
                .copied()
                .chain(window.len()..window.len() + n_random);
            for slot in slots {
                let (view, state) = if slot < window.len() {
                    (&window[slot], &states[slot])
                } else {
                    let k = random[slot - window.len()];
                    (&older[k], &older_states[k])
                };
                let t = Instant::now();
                let camera = Camera::new(state.t_cw, view.intrinsics);
                raster.forward(map, &camera, &options, &mut self.scratch.out)?;
                times.render += t.elapsed().as_secs_f64();

                let t = Instant::now();
                let (w, h) = (camera.width(), camera.height());
                self.scratch.ensure_image(w, h)?;
                let (l, ga, gb) = self.view_loss(view, state)?;
                loss += l;
                times.loss += t.elapsed().as_secs_f64();

                let t = Instant::now();
                let up = OutputGradients {
                    color: Some(&self.scratch.up_color),
                    opacity: Some(&self.scratch.up_opacity),
                    depth: None,
                };
                raster.backward(&up, GradientRequest::All, &mut self.scratch.grads)?;
                self.accumulate()?;
                if slot < window.len() {
                    let g = &mut pose_grads[slot];
                    if free[slot] {
                        g[..6].copy_from_slice(self.scratch.grads.pose.as_slice());
                    }
                    g[EXPOSURE_A] = ga;
                    g[EXPOSURE_B] = gb;
                }
                for (b, v) in bg_grad.iter_mut().zip(self.scratch.grads.background) {
                    *b += v;
                }
                times.backward += t.elapsed().as_secs_f64();
            }
            let t = Instant::now();
            let iso = self.add_isotropic_term(map)?;
            loss += iso;
            times.loss += t.elapsed().as_secs_f64();
            if it == 0 {
                report.initial_loss = loss;
            }
            report.final_loss = loss;

            let densify_now = counted && self.config.densify.is_due(self.iteration);
            if densify_now {
                let t = Instant::now();
                let seed = self.config.seed ^ self.iteration.wrapping_mul(0x9e37_79b9_7f4a_7c15);
                report.densify += densify_and_prune(
                    map,
                    &mut self.adam,
                    &mut self.stats,
                    &self.config.densify,
                    gate,
                    seed,
                )?;
                times.densify += t.elapsed().as_secs_f64();
            }

            let t = Instant::now();
            if !densify_now {
                let lr = self.config.position_schedule.lr(self.iteration);
                self.adam.set_lr(ParamGroup::Means, lr)?;
                self.step_visible_gaussians(map)?;
            }
            // A window view not rendered this iteration was not observed: its pose and exposure
            // Adam neither steps nor counts the iteration (a zero gradient would still move the
            // pose by the momentum and decay the moments as if the view had agreed with the map).
            let mut next_sampled = sampled.iter().peekable();
            for (k, state) in states.iter_mut().enumerate() {
                let rendered_now = next_sampled.next_if_eq(&&k).is_some();
                if !optimised[k] || !rendered_now {
                    continue;
                }
                let delta = pose_adams[k].step(&pose_grads[k])?;
                if free[k] {
                    let tau = nalgebra::Vector6::from_column_slice(&delta[..6]);
                    state.t_cw = state.t_cw.left_update(&tau);
                    if let Some(anchor) = &state.anchor {
                        state.t_cw = anchor.project(&state.t_cw);
                    }
                }
                state.exposure.log_gain += delta[EXPOSURE_A];
                state.exposure.bias += delta[EXPOSURE_B];
            }
            self.background.step(&bg_grad)?;
            times.step += t.elapsed().as_secs_f64();
            report.iterations += 1;
            report.view_renders += rendered;
            for &s in &sampled {
                view_counts[s] += 1;
            }
            if let Some(stop) = early_stop.as_mut() {
                let photometric = loss - iso;
                if stop.converged_after(photometric / rendered as f64 + iso) {
                    report.stopped_early = it + 1 < run.iterations;
                    break;
                }
            }
        }
        for (v, &c) in window.iter().zip(&view_counts) {
            self.view_iterations.insert(v.keyframe_id, c);
        }
        if report.iterations > 0 {
            report.views_per_iteration =
                (report.view_renders as f64 / report.iterations as f64).round() as usize;
        }

        if run.covisibility_prune != CovisibilityPrune::Off
            && window.len() >= self.config.window_size
        {
            let t = Instant::now();
            report.covisibility_pruned =
                self.covisibility_prune(raster, map, window, states, run)?;
            times.covisibility += t.elapsed().as_secs_f64();
        }
        report.times = times;
        report.map_size = map.len();
        report.iteration_count = self.iteration;
        tracing::debug!(
            iterations = report.iterations,
            initial_loss = report.initial_loss,
            final_loss = report.final_loss,
            map_size = report.map_size,
            seconds = times.total(),
            "local bundle adjustment"
        );
        Ok(report)
    }

    /// Adds the isotropic term's gradient to the iteration's sums and returns its loss.
    fn add_isotropic_term(&mut self, map: &GaussianMap) -> Result<f64> {
        let grad = self.scratch.sums[ParamGroup::LogScales.index()]
            .as_chunks_mut::<3>()
            .0;
        add_isotropic_loss(&map.log_scales, self.config.isotropic_weight, grad)
    }

    /// One Adam step of the Gaussians the iteration's renders saw, on its summed gradients.
    fn step_visible_gaussians(&mut self, map: &mut GaussianMap) -> Result<()> {
        visible_indices(&self.scratch.vis_radii, &mut self.scratch.visible);
        let s = &self.scratch.sums;
        let grads = GaussianGrads {
            means: &s[0],
            rotations: &s[1],
            log_scales: &s[2],
            opacity_logits: &s[3],
            colors: &s[4],
        };
        self.adam.step(map, &grads, &self.scratch.visible)
    }

    /// Renders the window, counts per Gaussian the keyframes whose render touched it (written to
    /// `map.observation_count`) and prunes (module docs).
    fn covisibility_prune(
        &mut self,
        raster: &mut dyn Rasterizer,
        map: &mut GaussianMap,
        window: &[BaView<'_>],
        states: &[ViewState],
        run: &BaRun,
    ) -> Result<usize> {
        let n = map.len();
        let options = RenderOptions {
            background: self.background.color(),
            ..self.config.render
        };
        let obs = &mut self.scratch.observations;
        obs.clear();
        obs.resize(n, 0);
        for (view, state) in window.iter().zip(states) {
            let camera = Camera::new(state.t_cw, view.intrinsics);
            raster.forward(map, &camera, &options, &mut self.scratch.out)?;
            for (o, &t) in obs.iter_mut().zip(&self.scratch.out.touched) {
                *o += u32::from(t > 0);
            }
        }
        map.observation_count.copy_from_slice(obs);
        let scope = match run.covisibility_prune {
            CovisibilityPrune::All => CovisibilityScope::All,
            _ => {
                let mut ids: Vec<u32> = window.iter().map(|v| v.keyframe_id).collect();
                ids.sort_unstable_by(|a, b| b.cmp(a));
                let k = self.config.covisibility_newest.min(ids.len()) - 1;
                CovisibilityScope::CreatedSince(ids[k])
            }
        };
        let obs = std::mem::take(&mut self.scratch.observations);
        let removed = prune_by_covisibility(
            map,
            &mut self.adam,
            &mut self.stats,
            &obs,
            self.config.covisibility_max_observations,
            scope,
        );
        self.scratch.observations = obs;
        removed
    }
}

mod colour_refinement;
pub mod pose_anchor;
pub mod schedule;
mod view_loss;

#[cfg(test)]
mod tests;
