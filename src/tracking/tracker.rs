//! The per-frame tracker: pose prior (PnP against the map, PnP on the scaled pointmap, or the
//! motion model), photometric refinement, the do-no-harm gate, and what the keyframe policy needs.
//!
//! # One frame
//! 1. Front end: the pointmap source pairs frame `k-1` (kept by the tracker) with frame `k`
//!    (skipped in [`PriorMode::MotionOnly`]).
//! 2. Prior ([`super::prior`]): in [`PriorMode::Map`] the map is rendered at `k-1`'s pose with
//!    `k-1`'s level-0 intrinsics (or the tracker reuses its own final render of `k-1`, when
//!    [`TrackerConfig::reuse_last_render`] is set and nothing moved since), the correspondences
//!    are lifted with that depth and PnP gives `T_cw(k)`; in [`PriorMode::Pointmap`] the points
//!    are the source's times the per-pair scale of the caller's [`super::PairScale`] (which may
//!    ask for the same render of `k-1`; a pair without a scale has no prior). Where PnP fails the constant-velocity model
//!    ([`super::motion`]) takes over when [`TrackerConfig::motion_fallback`] is on and it has two
//!    poses; where PnP is [`PriorQuality::Weak`] it takes over only if its prediction explains the
//!    lifted points as well as the PnP pose does ([`super::prior::motion_consensus`]). Otherwise a
//!    failed PnP leaves the previous pose (constant position) and a weak one is used as it is.
//! 3. Refinement ([`super::photometric::refine_until`], with the frame budget's deadline) from
//!    the prior, then the gate ([`super::gate::gate`]) accepts the refined pose or keeps the
//!    prior. When the prior is a weak PnP pose that contradicted the motion model's prediction
//!    and the gate rejects its refinement, the prediction is refined and gated too, and wins if
//!    the pose the gate leaves it at has a clearly lower photometric cost
//!    ([`TrackOutput::second_hypothesis`], [`SECOND_HYPOTHESIS_MAX_COST_RATIO`]): a wrong step
//!    kept there would become the next velocity, and the trust region around it would reject
//!    every correction after.
//! 4. A final render at the chosen pose gives the per-Gaussian `touched` counts and the median
//!    rendered depth (`depth / opacity` over pixels with opacity above
//!    [`TrackerConfig::median_depth_min_opacity`]) for the keyframe policy.
//!
//! # State
//! The tracker owns only frame `k-1` (its id, time, pose, level-0 image and intrinsics), the
//! frame that `k-1` was paired with (a keyframe's partner for dense points,
//! [`Tracker::keyframe_partner`]), the motion model and its last render; the map, the rasterizer
//! and the source are injected per call. Any error leaves that state as it was (the injected
//! rasterizer and source may have updated their own caches, and so may an injected
//! `PairScale`). The first frame is seeded with a known pose ([`Tracker::seed`]);
//! [`Tracker::set_previous_pose`] takes in mapping's correction of `k-1`'s pose. A saved session
//! reads frame `k-1` with [`Tracker::previous_frame`] and puts it back with
//! [`Tracker::restore_previous`]; [`Tracker::place`] moves the tracker to a pose where it has
//! no image (localisation from a caller's initial pose).

use std::time::Instant;

use crate::error::{Error, Result};
use crate::gaussians::{GaussianMap, SceneScale};
use crate::geometry::{Intrinsics, Se3};
use crate::imgproc::ImageF32;
use crate::imgproc::frame::PreparedFrame;
use crate::pointmap::{PointmapFrame, PointmapSource};
use crate::render::{Camera, Rasterizer, RenderOutput};
use crate::time::Timestamp;

use super::gate::{GateConfig, GateDecision, TrackingState, gate};
use super::motion::{MotionKind, MotionModel};
use super::pair_scale::PairScale;
use super::photometric::{PhotometricConfig, RefineResult, refine_until};
use super::prior::{
    LiftedPoints, PriorConfig, PriorQuality, estimate_prior, fill_from_landmarks,
    lift_from_pointmap, lift_from_render, motion_consensus,
};

mod output;

/// The motion model's prediction replaces a rejected weak PnP pose only where its photometric
/// cost is below this fraction of the PnP pose's. Two plausible poses' costs differ by a few
/// percent (coverage, exposure; on the synthetic highway's early frames, where the motion
/// model's velocity still carries the initialisation's scale, the prediction was 1 % cheaper
/// and wrong); a PnP pose one step off costs 3.5 times the right one on the street's turn
/// (test `a_rejected_weak_pnp_pose_gives_way_to_the_motion_prediction`).
pub const SECOND_HYPOTHESIS_MAX_COST_RATIO: f64 = 0.8;

pub use output::{PriorSource, StageTimings, TrackOutput};

/// Where the 3D points of the PnP prior come from, or whether PnP runs at all. The system
/// config's `tracking.prior` is this type; its TOML spellings are `"map"`, `"pointmap"` and
/// `"motion"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PriorMode {
    /// Depth of the map rendered at frame `k-1` (the default; scale belongs to the map).
    Map,
    /// The pointmap source's points times a caller-supplied scale (the paper).
    Pointmap,
    /// No front end and no PnP: the motion model only (constant velocity). Spelled `"motion"`
    /// in a config file.
    #[serde(rename = "motion")]
    MotionOnly,
}

/// Settings of [`Tracker`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerConfig {
    /// Where the prior's 3D points come from.
    pub prior_mode: PriorMode,
    /// Depth sampling, PnP thresholds and the prior's verdict.
    pub prior: PriorConfig,
    /// Photometric refinement.
    pub photometric: PhotometricConfig,
    /// The do-no-harm gate.
    pub gate: GateConfig,
    /// Use the constant-velocity model where PnP fails or is weak.
    pub motion_fallback: bool,
    /// Steps the motion model's velocity is taken over ([`MotionModel::with_steps`]; 1: the
    /// last step, the reference's).
    pub motion_steps: usize,
    /// Opacity above which a pixel enters the median rendered depth (0.5).
    pub median_depth_min_opacity: f32,
    /// Reuse the tracker's final render of frame `k-1` as the map prior's render. Only valid
    /// while the map does not change between frames: call [`Tracker::invalidate_render`] after
    /// every map update, or leave this off (the default).
    pub reuse_last_render: bool,
    /// Per-frame time budget, counted from the start of [`Tracker::track`]: the photometric
    /// refinement stops at its first iteration boundary past it (`refine_until`), so a live
    /// caller is not stalled by a slow frame. `None` (the default): no budget. A budget makes
    /// results depend on machine load (the system config refuses it in deterministic mode).
    pub frame_budget: Option<std::time::Duration>,
}

impl TrackerConfig {
    /// The defaults for a map of scale `scale`: map prior, Levenberg-Marquardt coarse to fine
    /// ([`PhotometricConfig::gauss_newton`]: Adam's accuracy in less time on the synthetic
    /// street), default gate, motion fallback on.
    pub fn for_scale(scale: &SceneScale) -> Self {
        Self {
            prior_mode: PriorMode::Map,
            prior: PriorConfig::default(),
            photometric: PhotometricConfig::gauss_newton(scale),
            gate: GateConfig::default(),
            motion_fallback: true,
            motion_steps: 1,
            median_depth_min_opacity: 0.5,
            reuse_last_render: false,
            frame_budget: None,
        }
    }

    /// Checks every value (errors name the field).
    pub fn validate(&self) -> Result<()> {
        self.prior.validate()?;
        self.photometric.validate()?;
        let g = &self.gate;
        for (name, v) in [
            ("gate.max_step_fraction", g.max_step_fraction),
            ("gate.min_translation", g.min_translation),
            ("gate.max_rotation_deg", g.max_rotation_deg),
            ("gate.min_coverage", g.min_coverage),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::invalid(name, format!("{v} is not finite and >= 0")));
            }
        }
        if g.min_coverage > 1.0 {
            return Err(Error::invalid(
                "gate.min_coverage",
                format!("{} is above 1", g.min_coverage),
            ));
        }
        let o = self.median_depth_min_opacity;
        if !(o.is_finite() && (0.0..1.0).contains(&o)) {
            return Err(Error::invalid(
                "median_depth_min_opacity",
                format!("{o} is not in [0, 1)"),
            ));
        }
        Ok(())
    }
}

impl Default for TrackerConfig {
    /// [`TrackerConfig::for_scale`] for a normalised monocular map.
    fn default() -> Self {
        Self::for_scale(&SceneScale::monocular())
    }
}

/// Frame `k-1` as the tracker keeps it.
#[derive(Debug, Clone)]
struct Previous {
    id: u64,
    timestamp: Timestamp,
    t_cw: Se3,
    image: ImageF32,
    intrinsics: Intrinsics,
}

/// Frame `k-1` as [`Tracker::previous_frame`] shows it.
#[derive(Debug, Clone, Copy)]
pub struct PreviousFrame<'a> {
    /// Its id.
    pub id: u64,
    /// Its time.
    pub timestamp: Timestamp,
    /// Its camera-from-world pose.
    pub t_cw: Se3,
    /// Its image at the tracking resolution (pyramid level 0).
    pub image: &'a ImageF32,
    /// That image's intrinsics.
    pub intrinsics: Intrinsics,
}

/// The tracker (module docs).
#[derive(Debug, Clone)]
pub struct Tracker {
    config: TrackerConfig,
    previous: Option<Previous>,
    motion: MotionModel,
    /// Set by [`Tracker::place`]: `previous`'s image was not taken at its pose, so the next frame
    /// is not paired with it (no front end, no PnP; the placed pose is the prior).
    placed: bool,
    /// Scratch for the prior's render of `k-1`.
    prior_render: Option<RenderOutput>,
    /// The last final render, and the pose it was rendered at while it is still valid.
    final_render: Option<RenderOutput>,
    final_render_pose: Option<Se3>,
    depth_scratch: Vec<f32>,
    /// The frame the last tracked frame was paired with (its `k-1`), kept after tracking so
    /// that a keyframe's dense points can be asked for with it ([`Tracker::keyframe_partner`]).
    paired: Option<Previous>,
    /// The mapper's latest landmarks (map mode's second source of 3D points).
    landmarks: Option<std::sync::Arc<crate::pointmap::Landmarks>>,
}

/// The tracker's two render slots, borrowed apart from its previous frame.
struct PreviousRenders<'r> {
    prior: &'r mut Option<RenderOutput>,
    last: &'r Option<RenderOutput>,
    last_pose: Option<Se3>,
}

/// The map rendered at the previous frame's pose: the last final render when it was made at that
/// pose (and `reuse_last_render` is on), else a fresh render into the prior slot.
fn render_previous<'r>(
    slots: PreviousRenders<'r>,
    prev: &Previous,
    map: &GaussianMap,
    raster: &mut dyn Rasterizer,
    config: &TrackerConfig,
    timings: &mut StageTimings,
) -> Result<&'r RenderOutput> {
    if config.reuse_last_render
        && slots.last_pose == Some(prev.t_cw)
        && let Some(last) = slots.last.as_ref()
    {
        return Ok(last);
    }
    let t = Instant::now();
    let out = match slots.prior {
        Some(out) => out,
        slot => slot.insert(RenderOutput::new(
            prev.intrinsics.width as usize,
            prev.intrinsics.height as usize,
        )?),
    };
    raster.forward(
        map,
        &Camera::new(prev.t_cw, prev.intrinsics),
        &config.photometric.render,
        out,
    )?;
    timings.prior_render_s = t.elapsed().as_secs_f64();
    Ok(out)
}

fn check_pose(t_cw: &Se3, what: &str) -> Result<()> {
    let finite = t_cw.translation.iter().all(|v| v.is_finite())
        && t_cw.rotation.matrix().iter().all(|v| v.is_finite());
    if finite {
        Ok(())
    } else {
        Err(Error::invalid(what, "pose is not finite"))
    }
}

impl Tracker {
    /// A tracker with `config` (validated); seed it with [`Tracker::seed`] before tracking.
    pub fn new(config: TrackerConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self {
            config,
            previous: None,
            motion: MotionModel::with_steps(config.motion_steps),
            placed: false,
            prior_render: None,
            final_render: None,
            final_render_pose: None,
            depth_scratch: Vec::new(),
            paired: None,
            landmarks: None,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &TrackerConfig {
        &self.config
    }

    /// The pose of the last seeded or tracked frame.
    pub fn previous_pose(&self) -> Option<Se3> {
        self.previous.as_ref().map(|p| p.t_cw)
    }

    /// Where the motion model puts a frame taken at `timestamp` (constant velocity, or frame
    /// `k-1`'s pose with one pose seen), for a frame that has nothing to be tracked on;
    /// `None` before the first frame. Changes nothing.
    pub fn predicted_pose(&self, timestamp: Timestamp) -> Result<Option<Se3>> {
        let predicted = self.motion.predict(timestamp)?.map(|p| p.t_cw);
        Ok(predicted.or_else(|| self.previous.as_ref().map(|p| p.t_cw)))
    }

    /// Frame `k-1`: what [`Tracker::restore_previous`] needs to continue after it.
    pub fn previous_frame(&self) -> Option<PreviousFrame<'_>> {
        self.previous.as_ref().map(|p| PreviousFrame {
            id: p.id,
            timestamp: p.timestamp,
            t_cw: p.t_cw,
            image: &p.image,
            intrinsics: p.intrinsics,
        })
    }

    /// The frame the last tracked frame was paired with (its `k-1`, at the pose it had then or
    /// was placed at); `None` before the first [`Tracker::track`] after a seed or restore.
    pub fn keyframe_partner(&self) -> Option<PreviousFrame<'_>> {
        self.paired.as_ref().map(|p| PreviousFrame {
            id: p.id,
            timestamp: p.timestamp,
            t_cw: p.t_cw,
            image: &p.image,
            intrinsics: p.intrinsics,
        })
    }

    /// Continues after a saved frame `k-1` (`image` at the tracking resolution with
    /// `intrinsics`): as [`Tracker::seed`], and the motion model also gets the frame before it,
    /// `before` (time and pose), so that constant velocity carries on.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for a non-finite pose, `before` not earlier than `timestamp`, or
    /// invalid intrinsics; [`Error::SizeMismatch`] when the image does not have their size.
    pub fn restore_previous(
        &mut self,
        image: ImageF32,
        intrinsics: Intrinsics,
        frame_id: u64,
        timestamp: Timestamp,
        t_cw: Se3,
        before: Option<(Timestamp, Se3)>,
    ) -> Result<()> {
        check_pose(&t_cw, "restored previous pose")?;
        intrinsics.validate()?;
        if (image.width(), image.height())
            != (intrinsics.width as usize, intrinsics.height as usize)
        {
            return Err(Error::size_mismatch(
                "restored previous frame",
                format!("{}x{}", intrinsics.width, intrinsics.height),
                format!("{}x{}", image.width(), image.height()),
            ));
        }
        let mut motion = MotionModel::with_steps(self.config.motion_steps);
        if let Some((t, pose)) = before {
            check_pose(&pose, "restored pose before the previous frame")?;
            motion.observe(t, pose)?;
        }
        motion.observe(timestamp, t_cw)?;
        self.motion = motion;
        self.previous = Some(Previous {
            id: frame_id,
            timestamp,
            t_cw,
            image,
            intrinsics,
        });
        self.paired = None;
        self.placed = false;
        self.final_render_pose = None;
        Ok(())
    }

    /// Moves the tracker to `t_cw` without an image taken there: the next frame starts from
    /// `t_cw` (constant position; it is not paired with frame `k-1`'s image, which was taken
    /// elsewhere) and is refined and gated as any frame, after which tracking goes on as usual.
    /// The gate's trust region around a placed pose is its floor,
    /// [`GateConfig::min_translation`] and [`GateConfig::max_rotation_deg`]. The motion model
    /// forgets its history: the velocity before the move says nothing about the motion after
    /// it, so the frame after the placed one takes the PnP prior even when PnP rates it weak.
    ///
    /// # Errors
    /// [`Error::InvalidState`] when nothing was seeded; [`Error::InvalidInput`] for a non-finite
    /// pose.
    pub fn place(&mut self, t_cw: Se3) -> Result<()> {
        check_pose(&t_cw, "placed pose")?;
        let prev = self.previous.as_mut().ok_or_else(|| {
            Error::InvalidState("tracker: no previous frame to move (seed first)".to_owned())
        })?;
        self.motion.reset();
        prev.t_cw = t_cw;
        self.placed = true;
        self.final_render_pose = None;
        Ok(())
    }

    /// The final render of the last tracked frame while it matches that frame's pose (not after
    /// [`Tracker::set_previous_pose`] or [`Tracker::invalidate_render`]).
    pub fn last_render(&self) -> Option<&RenderOutput> {
        self.final_render_pose.and(self.final_render.as_ref())
    }

    /// Starts (or restarts) tracking at `frame` with the known pose `t_cw` (no tracking): the
    /// motion model is reset to this one pose.
    pub fn seed(
        &mut self,
        frame: &PreparedFrame,
        frame_id: u64,
        timestamp: Timestamp,
        t_cw: Se3,
    ) -> Result<()> {
        check_pose(&t_cw, "seed pose")?;
        let mut motion = MotionModel::with_steps(self.config.motion_steps);
        motion.observe(timestamp, t_cw)?;
        self.motion = motion;
        self.previous = Some(Previous {
            id: frame_id,
            timestamp,
            t_cw,
            image: frame.color().clone(),
            intrinsics: *frame.intrinsics(),
        });
        self.paired = None;
        self.placed = false;
        self.final_render_pose = None;
        Ok(())
    }

    /// Replaces frame `k-1`'s pose (after mapping adjusted it); the motion model's last pose
    /// follows. Errors when nothing was seeded or the pose is not finite.
    pub fn set_previous_pose(&mut self, t_cw: Se3) -> Result<()> {
        check_pose(&t_cw, "previous pose")?;
        let prev = self.previous.as_mut().ok_or_else(|| {
            Error::InvalidState("tracker: no previous frame to correct (seed first)".to_owned())
        })?;
        self.motion.correct_last(t_cw)?;
        prev.t_cw = t_cw;
        self.final_render_pose = None;
        Ok(())
    }

    /// Sets the landmarks the map prior may fill its lift with (the mapper's, after each
    /// keyframe and gauge change; [`PriorConfig::landmark_fill`]).
    pub fn set_landmarks(&mut self, landmarks: std::sync::Arc<crate::pointmap::Landmarks>) {
        self.landmarks = Some(landmarks);
    }

    /// Sets the background colour the map is rendered over (the mapper learns it): tracking
    /// must compare the frame with the same render the mapper optimised.
    pub fn set_background(&mut self, background: [f32; 3]) -> Result<()> {
        if !background.iter().all(|v| v.is_finite()) {
            return Err(Error::invalid(
                "tracker background",
                format!("{background:?} is not finite"),
            ));
        }
        self.config.photometric.render.background = background;
        self.final_render_pose = None;
        Ok(())
    }

    /// Forgets the tracker's last render (call after the map changed, when
    /// [`TrackerConfig::reuse_last_render`] is on).
    pub fn invalidate_render(&mut self) {
        self.final_render_pose = None;
    }

    /// Moves the tracker into a new gauge: the previous and paired frames' poses and the motion
    /// history follow `gauge`, `config` is the configuration for the new units, and the last
    /// render is forgotten (its depths are in the old units).
    ///
    /// # Errors
    /// The config's validation errors; nothing changes then.
    pub fn change_gauge(
        &mut self,
        gauge: &crate::geometry::gauge::GaugeChange,
        config: TrackerConfig,
    ) -> Result<()> {
        config.validate()?;
        let mut config = config;
        // The learnt background is the mapper's, set after construction; it has no unit.
        config.photometric.render.background = self.config.photometric.render.background;
        for p in self.previous.iter_mut().chain(self.paired.iter_mut()) {
            p.t_cw = gauge.t_cw(&p.t_cw);
        }
        self.motion.change_gauge(gauge);
        self.final_render_pose = None;
        self.config = config;
        Ok(())
    }

    /// Forgets everything: the next frame must be seeded.
    pub fn reset(&mut self) {
        self.previous = None;
        self.paired = None;
        self.motion.reset();
        self.placed = false;
        self.final_render_pose = None;
    }

    /// Tracks `frame` (module docs) against `map`, with `raster` and `source` injected.
    /// `pointmap_scale` (map units per pointmap unit, per pair: [`PairScale`]) is required in
    /// [`PriorMode::Pointmap`] and ignored otherwise.
    ///
    /// # Errors
    /// No seeded frame (`InvalidState`); a frame whose size differs from the previous one
    /// (`SizeMismatch`); a timestamp not after the previous one, the previous frame's id again,
    /// or a missing scale provider or an invalid scale from it in pointmap mode (`InvalidInput`); the source's and the
    /// rasterizer's errors. A PnP that finds no pose is not an error (see `pnp_failure`). On
    /// error the tracker's state is unchanged.
    #[allow(clippy::too_many_arguments)]
    pub fn track(
        &mut self,
        frame: &PreparedFrame,
        frame_id: u64,
        timestamp: Timestamp,
        map: &GaussianMap,
        raster: &mut dyn Rasterizer,
        source: &mut dyn PointmapSource,
        pointmap_scale: Option<&mut dyn PairScale>,
    ) -> Result<TrackOutput> {
        let started = Instant::now();
        let mut config = self.config;
        if self.placed {
            config.prior_mode = PriorMode::MotionOnly;
        }
        let prev = self.previous.as_ref().ok_or_else(|| {
            Error::InvalidState("tracker: no previous frame (seed the first frame)".to_owned())
        })?;
        let k_b = *frame.intrinsics();
        if (k_b.width, k_b.height) != (prev.intrinsics.width, prev.intrinsics.height) {
            return Err(Error::size_mismatch(
                format!("frame {frame_id} (against the previous frame {})", prev.id),
                format!("{}x{}", prev.intrinsics.width, prev.intrinsics.height),
                format!("{}x{}", k_b.width, k_b.height),
            ));
        }
        if timestamp <= prev.timestamp {
            return Err(Error::invalid(
                format!("frame {frame_id} timestamp"),
                format!(
                    "{timestamp} is not after the previous frame's, {}",
                    prev.timestamp
                ),
            ));
        }
        if frame_id == prev.id {
            return Err(Error::invalid(
                "frame id",
                format!("{frame_id} is the previous frame's id again"),
            ));
        }
        let mut scaler = match (config.prior_mode, pointmap_scale) {
            (PriorMode::Pointmap, None) => {
                return Err(Error::invalid(
                    "pointmap_scale",
                    "required in the pointmap prior mode",
                ));
            }
            (PriorMode::Pointmap, s) => s,
            _ => None,
        };
        let prediction = self.motion.predict(timestamp)?;
        let mut timings = StageTimings::default();

        // 1. Front end.
        let pointmap = if config.prior_mode == PriorMode::MotionOnly {
            None
        } else {
            let t = Instant::now();
            let a = PointmapFrame {
                id: prev.id,
                image: &prev.image,
                intrinsics: prev.intrinsics,
            };
            let b = PointmapFrame {
                id: frame_id,
                image: frame.color(),
                intrinsics: k_b,
            };
            let pair = source.pair(&a, &b)?;
            timings.front_end_s = t.elapsed().as_secs_f64();
            Some(pair)
        };

        // 2. PnP prior.
        let t_wc_prev = prev.t_cw.inverse();
        let mut lifted: Option<LiftedPoints> = None;
        let mut pnp_failure = None;
        let mut pointmap_scale_used = None;
        if let Some(pair) = &pointmap {
            // The map at k-1: the map prior's depth, and the scale estimator's when it asks.
            let wants_render = match config.prior_mode {
                PriorMode::Map => true,
                PriorMode::Pointmap => scaler.as_ref().is_some_and(|s| s.needs_render()),
                PriorMode::MotionOnly => false,
            };
            let render = if wants_render {
                Some(render_previous(
                    PreviousRenders {
                        prior: &mut self.prior_render,
                        last: &self.final_render,
                        last_pose: self.final_render_pose,
                    },
                    prev,
                    map,
                    raster,
                    &config,
                    &mut timings,
                )?)
            } else {
                None
            };
            match (config.prior_mode, render) {
                (PriorMode::Map, Some(render)) => {
                    let t = Instant::now();
                    let mut l = lift_from_render(
                        render,
                        &prev.intrinsics,
                        &t_wc_prev,
                        &pair.correspondences,
                        &config.prior,
                    )?;
                    if config.prior.landmark_fill
                        && let Some(landmarks) = &self.landmarks
                    {
                        fill_from_landmarks(
                            &mut l,
                            &pair.correspondences,
                            landmarks,
                            &prev.t_cw,
                            &config.prior,
                        )?;
                    }
                    lifted = Some(l);
                    timings.pnp_s += t.elapsed().as_secs_f64();
                }
                (PriorMode::Pointmap, render) => {
                    // `scaler` is `Some` in this mode (checked above).
                    if let Some(scaler) = scaler.as_mut() {
                        let t = Instant::now();
                        let s = scaler.scale_for(pair, render)?;
                        if let Some(s) = s
                            && !(s.is_finite() && s > 0.0)
                        {
                            return Err(Error::invalid(
                                "pointmap_scale",
                                format!("{s} is not finite and > 0"),
                            ));
                        }
                        pointmap_scale_used = s;
                        match s {
                            Some(s) => {
                                lifted = Some(lift_from_pointmap(
                                    &pair.correspondences,
                                    &t_wc_prev,
                                    s,
                                    &config.prior,
                                )?);
                            }
                            None => {
                                pnp_failure = Some("no scale for this pair".to_owned());
                            }
                        }
                        timings.pnp_s += t.elapsed().as_secs_f64();
                    }
                }
                _ => {}
            }
        }
        let mut pnp = None;
        if let Some(l) = &lifted {
            let t = Instant::now();
            match estimate_prior(l, &k_b, &config.prior) {
                Ok(p) => pnp = Some(p),
                Err(e @ Error::Degenerate { .. }) => {
                    tracing::debug!(frame_id, error = %e, "pnp prior failed");
                    pnp_failure = Some(e.to_string());
                }
                Err(e) => return Err(e),
            }
            timings.pnp_s += t.elapsed().as_secs_f64();
        }
        let velocity = prediction.filter(|p| p.kind == MotionKind::ConstantVelocity);
        let pnp_source = if config.prior_mode == PriorMode::Pointmap {
            PriorSource::PointmapPnp
        } else {
            PriorSource::MapPnp
        };
        let mut consensus = None;
        let (mut prior_source, mut prior_t_cw) = match (&pnp, config.prior_mode) {
            (_, PriorMode::MotionOnly) => match velocity {
                Some(v) => (PriorSource::ConstantVelocity, v.t_cw),
                None => (PriorSource::ConstantPosition, prev.t_cw),
            },
            (Some(p), _) if p.quality == PriorQuality::Good => (pnp_source, p.t_cw),
            // A weak PnP pose gives way to the motion model unless the lifted points contradict
            // the model's prediction (`motion_consensus`).
            (Some(p), _) => match (velocity, &lifted) {
                (Some(v), Some(l)) if config.motion_fallback => {
                    let c = motion_consensus(l, p, &k_b, &v.t_cw, &config.prior);
                    consensus = Some(c);
                    if c.agrees {
                        (PriorSource::ConstantVelocity, v.t_cw)
                    } else {
                        (pnp_source, p.t_cw)
                    }
                }
                _ => (pnp_source, p.t_cw),
            },
            (None, _) => match velocity {
                Some(v) if config.motion_fallback => (PriorSource::ConstantVelocity, v.t_cw),
                _ => (PriorSource::ConstantPosition, prev.t_cw),
            },
        };

        // 3. Refinement and gate.
        let t = Instant::now();
        let deadline = config.frame_budget.map(|b| started + b);
        let mut refined = refine_until(
            map,
            &prior_t_cw,
            frame,
            raster,
            &config.photometric,
            deadline,
        )?;
        let mut decision = gate(&prior_t_cw, &prev.t_cw, &refined, &config.gate);
        // A weak PnP pose chosen over a motion prediction it contradicts, whose refinement the
        // gate then rejects, is the ambiguous case: keeping it would make a possibly wrong step
        // the motion model's next velocity, and every later correction would fall outside a
        // trust region centred on it. The prediction is refined as a second hypothesis and
        // replaces the first when the pose the gate leaves it at (refined, or the prediction
        // itself when the refinement cannot improve on it) explains the frame clearly better
        // ([`SECOND_HYPOTHESIS_MAX_COST_RATIO`]).
        let kept_cost = |r: &RefineResult, d: &GateDecision| {
            if d.state == TrackingState::Ok {
                r.final_cost
            } else {
                r.initial_cost
            }
        };
        let mut second_hypothesis = false;
        if decision.state == TrackingState::Weak
            && prior_source == pnp_source
            && consensus.is_some_and(|c| !c.agrees)
            && let Some(v) = velocity
        {
            let alternative =
                refine_until(map, &v.t_cw, frame, raster, &config.photometric, deadline)?;
            let alternative_decision = gate(&v.t_cw, &prev.t_cw, &alternative, &config.gate);
            tracing::debug!(
                frame_id,
                pnp_cost = kept_cost(&refined, &decision),
                prediction_cost = kept_cost(&alternative, &alternative_decision),
                prediction_gate = ?alternative_decision.reason,
                "second hypothesis"
            );
            if kept_cost(&alternative, &alternative_decision)
                < SECOND_HYPOTHESIS_MAX_COST_RATIO * kept_cost(&refined, &decision)
            {
                prior_source = PriorSource::ConstantVelocity;
                prior_t_cw = v.t_cw;
                refined = alternative;
                decision = alternative_decision;
                second_hypothesis = true;
            }
        }
        timings.refine_s = t.elapsed().as_secs_f64();
        timings.refine_levels_s = refined
            .levels
            .iter()
            .map(|l| (l.level, l.seconds))
            .collect();

        // 4. Final render. The cached render is invalid from here until the state update.
        self.final_render_pose = None;
        let t = Instant::now();
        let out = match &mut self.final_render {
            Some(out) => out,
            slot => slot.insert(RenderOutput::new(k_b.width as usize, k_b.height as usize)?),
        };
        raster.forward(
            map,
            &Camera::new(decision.t_cw, k_b),
            &config.photometric.render,
            out,
        )?;
        let median_depth = median_rendered_depth(
            out,
            config.median_depth_min_opacity,
            &mut self.depth_scratch,
        );
        let touched = out.touched.clone();
        timings.final_render_s = t.elapsed().as_secs_f64();

        let prev_centre = prev.t_cw.camera_centre();
        let prev_t_cw = prev.t_cw;
        // State update (infallible from here: the timestamp was checked against the motion
        // model's last one, which is the previous frame's).
        self.motion.observe(timestamp, decision.t_cw)?;
        self.paired = self.previous.replace(Previous {
            id: frame_id,
            timestamp,
            t_cw: decision.t_cw,
            image: frame.color().clone(),
            intrinsics: k_b,
        });
        self.final_render_pose = Some(decision.t_cw);
        self.placed = false;
        timings.total_s = started.elapsed().as_secs_f64();
        tracing::debug!(
            frame_id,
            ?prior_source,
            state = ?decision.state,
            inliers = pnp.as_ref().map(|p| p.num_inliers),
            pnp_quality = ?pnp.as_ref().map(|p| p.quality),
            lifted_n = lifted.as_ref().map(|l| l.points_w.len()),
            motion_explained = consensus.map(|c| c.explained),
            prior_step = (prior_t_cw.camera_centre() - prev_centre).norm(),
            pnp_step = pnp.as_ref().map(|p| (p.t_cw.camera_centre() - prev_centre).norm()),
            velocity_step = velocity.map(|v| (v.t_cw.camera_centre() - prev_centre).norm()),
            final_step = (decision.t_cw.camera_centre() - prev_centre).norm(),
            gate = ?decision.reason,
            second_hypothesis,
            total_s = timings.total_s,
            "frame tracked"
        );
        Ok(TrackOutput {
            frame_id,
            timestamp,
            t_cw: decision.t_cw,
            state: decision.state,
            prior_source,
            prior_t_cw,
            previous_t_cw: prev_t_cw,
            predicted_t_cw: velocity.map(|v| v.t_cw),
            pnp,
            pnp_failure,
            pointmap_scale: pointmap_scale_used,
            motion_consensus: consensus,
            lifted,
            pointmap,
            refine: refined,
            gate: decision,
            second_hypothesis,
            timings,
            touched,
            median_depth,
        })
    }
}

/// Median of `depth / opacity` over the pixels with opacity above `min_opacity`; `None` when
/// there are none.
pub fn median_rendered_depth(
    render: &RenderOutput,
    min_opacity: f32,
    scratch: &mut Vec<f32>,
) -> Option<f64> {
    scratch.clear();
    scratch.extend(
        render
            .depth
            .data()
            .iter()
            .zip(render.opacity.data())
            .filter(|&(_, &o)| o > min_opacity)
            .map(|(&d, &o)| d / o),
    );
    if scratch.is_empty() {
        return None;
    }
    let mid = scratch.len() / 2;
    let (_, m, _) = scratch.select_nth_unstable_by(mid, f32::total_cmp);
    Some(f64::from(*m))
}

#[cfg(test)]
mod tests;
