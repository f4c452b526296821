//! The pipeline behind [`super::Slam`]: it orchestrates the stages and keeps what lies between
//! them (the buffered initialisation frames, the latest map snapshot, the keyframe policy's
//! reference, counters). It does no stage work itself: pairs, tracking and the keyframe policy's
//! renders are the tracking stage's ([`crate::tracking::stage::TrackingStage`], which owns the
//! pointmap source and the tracker), the two-view start and the localisation of the frames
//! buffered before it are the initialiser's ([`crate::mapping::initializer`]), the stage
//! configurations are derived by [`SlamConfig`], and mapping is the mapper's (inline, or on its
//! own thread: [`super::mapper_thread`]). The pipeline owns the tracking rasterizer and passes it
//! in: tracking, the keyframe policy's renders and the caller's [`Pipeline::render`] share it.
//!
//! # A frame's path
//! ```text
//! Slam::push_frame ─▶ Pipeline::process
//!   initialising (init.rs):  TrackingStage::pair (source) ─▶ TwoViewInitializer::observe
//!     at k*: Mapper::initialise ─▶ buffered frames: TwoViewPoints::pose_of (PnP)
//!            or TrackingStage::track_with ─▶ TrackingStage::touched_at (last keyframe)
//!   tracking (track.rs):     TrackingStage::track (source, rasterizer) ─▶ decide_keyframe
//!     keyframe: TrackingStage::tracked_keyframe_dense (source) ─▶ mapper ─▶ touched_at
//!   external pose (external.rs): TrackingStage::observe_external (source)
//!     ─▶ TrackingStage::external_view (rasterizer) ─▶ decide_keyframe
//!     keyframe: TrackingStage::external_keyframe_dense (source) ─▶ mapper ─▶ touched_at
//!   ◀─ PoseUpdate (the frame's pose, and earlier ones the mapper or initialisation revised)
//! ```
//!
//! # States
//! 1. *Initialising* ([`init`]): frames are buffered (at most `InitializerConfig::max_frames`)
//!    while the two-view initialiser looks for a frame `k*` with enough parallax to the
//!    reference. Their poses are provisional ([`FrameState::Initializing`]).
//! 2. At `k*`: the mapper fits the initial map on the reference and `k*`; the buffered frames
//!    between them are localised by PnP on the two-view triangulation (matched by track id), or,
//!    where too few of its tracks reach them, tracked against the new map, so every frame gets a
//!    pose.
//! 3. *Tracking* ([`track`]): each frame is tracked; the keyframe policy decides; keyframes go
//!    to the mapper ([`keyframes`]), whose refined keyframe poses flow back into the trajectory
//!    and the tracker.
//!
//! With `camera.height_m`, each mapped keyframe's road plane goes to the metric-scale estimator
//! and a decided gauge change moves the whole state at the next frame's start ([`metric`]).
//!
//! Where a frame's time goes is the stage clock's ([`clock`]): each phase names the stage it
//! enters, and the calls that span several stages are split by what they report.
//!
//! External poses (`push_frame_with_pose`, [`external`]) replace tracking: the same
//! initialisation with the known relative pose (metric units), then keyframes by the same policy,
//! mapped with their poses fixed.
//!
//! A saved session ([`super::session`]) enters the *Tracking* state directly
//! ([`Pipeline::restore`], [`session`]). In localisation-only mode (`mapping.localisation_only`)
//! frames are tracked and never become keyframes, so the map stays as loaded.

mod blind;
mod clock;
mod external;
mod init;
mod keyframes;
mod metric;
mod session;
mod track;

use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::Timestamp;
use crate::error::{Error, Result};
use crate::gaussians::{GaussianMap, SceneScale};
use crate::geometry::{Intrinsics, Se3};
use crate::imgproc::{ImageF32, PreparedFrame};
use crate::mapping::ba::ColourRefinementReport;
use crate::mapping::initializer::TwoViewInitializer;
use crate::pointmap::PairPointmap;
use crate::render::{Camera, Rasterizer, RenderCounters, RenderOptions, RenderOutput};
use crate::system::pair_scale::MapPairScale;
use crate::tracking::stage::TrackingStage;
use crate::tracking::{FrameDiagnostics, TrackingState};

use super::backend::{make_rasterizer, make_source};
use super::config::{PriorMode, SlamConfig};
use super::mapper_thread::MapperHandle;
use super::types::{
    FrameState, KeyframeInfo, KeyframeStorage, MapGrowth, MapperActivity, MetricScaleInfo,
    SlamStatus, Stage, StageBreakdown, StageTimings,
};
use clock::StageClock;

pub(crate) use crate::tracking::external::SavedFrame;

/// A validated, prepared frame.
pub(crate) struct FrameInput {
    /// When its preparation began (the start of its [`Stage::Prepare`]).
    pub received: Instant,
    pub frame_id: u64,
    pub timestamp: Timestamp,
    /// At the tracking resolution, with its pyramid.
    pub tracking: PreparedFrame,
    /// At the mapping resolution.
    pub mapping: PreparedFrame,
    /// The caller's mask at the mapping resolution.
    pub map_mask: Option<ImageF32>,
    /// Held out from mapping (an evaluation frame): tracked, never a keyframe
    /// ([`super::Slam::push_held_out_frame`]).
    pub held_out: bool,
}

/// A revised pose of one frame (the newest, or earlier ones after initialisation and mapping).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct PoseUpdate {
    pub frame_id: u64,
    pub t_cw: Se3,
    /// `None` keeps the frame's state (a keyframe's pose refined by mapping).
    pub state: Option<FrameState>,
    pub is_keyframe: bool,
}

/// A frame on its way to the mapper (or buffered during initialisation).
struct Buffered {
    input: FrameInput,
    external_t_cw: Option<Se3>,
    /// Track observations of this frame (track id, pixel at the tracking resolution).
    observations: Vec<(u64, [f64; 2])>,
}

/// The keyframe policy's reference: the newest keyframe as the current map shows it.
struct LastKeyframe {
    t_cw: Se3,
    touched: Vec<u32>,
}

pub(crate) struct Pipeline {
    config: SlamConfig,
    k_track: Intrinsics,
    k_map: Intrinsics,
    raster: Box<dyn Rasterizer>,
    backend_reason: String,
    /// The pointmap source, the tracker and the externally posed frames.
    tracking: TrackingStage,
    /// The pointmap prior's per-pair scale (used in `tracking.prior = "pointmap"` only).
    pair_scale: MapPairScale,
    mapper: Option<MapperHandle>,
    snapshot: Arc<GaussianMap>,
    background: [f32; 3],
    scale: Option<SceneScale>,
    metric: bool,
    external_mode: Option<bool>,
    initializer: TwoViewInitializer,
    buffer: Vec<Buffered>,
    last_keyframe: Option<LastKeyframe>,
    frames_since_keyframe: u64,
    keyframes: Vec<KeyframeInfo>,
    timings: StageTimings,
    /// Where the current frame's time goes.
    clock: StageClock,
    /// The last finished frame's stages.
    last_stages: StageBreakdown,
    /// What the poses of the current (after it, the last) frame's updates rest on: the frame's
    /// own, and at the map's start those of the buffered frames it posed.
    last_diagnostics: Vec<FrameDiagnostics>,
    /// Mapper steps collected outside a frame ([`Pipeline::finish`]).
    late_stages: StageBreakdown,
    /// The newest frame if it was held out from mapping (a keyframe paired with it takes no
    /// dense points from the pair).
    last_held_out: Option<u64>,
    /// `keyframes_mapped` when the final colour refinement last ran.
    refined_at_keyframes: Option<u32>,
    /// Whether the mapper's latest step failed.
    mapper_failed: bool,
    mapper_error: Option<String>,
    keyframes_mapped: u32,
    /// Where the map's Gaussians came from and went.
    map_growth: MapGrowth,
    /// Frames whose refinement the per-frame time budget cut short.
    budget_exhausted_frames: u64,
    pointmap_priors: u64,
    pointmap_scale_missing: u64,
    /// Frames the keyframe policy would have made keyframes had the mapper not been busy.
    keyframes_refused_mapper_busy: u64,
    /// The keyframe store's footprint after the mapper's last step.
    store_footprint: crate::mapping::keyframes::StoreFootprint,
    /// Added to the front end's track ids: a restored pipeline's source numbers its tracks from
    /// 0 again, and they must not meet the saved keyframes' tracks.
    track_id_base: u64,
    /// The metric scale from the camera's height (`None` when off; [`metric`]).
    metric_scale: Option<crate::mapping::metric_scale::MetricScaleEstimator>,
    /// A gauge change decided and not yet applied (the factor on every length).
    pending_factor: Option<f64>,
    /// The gauge changes applied that the caller's trajectory has not followed yet.
    gauge_for_caller: Option<crate::geometry::gauge::GaugeChange>,
}

/// What a session saves of the pipeline besides the mapper ([`super::session`]).
#[derive(Debug, Clone)]
pub(crate) struct PipelineState {
    pub scale: SceneScale,
    pub metric: bool,
    /// The map was made from external poses.
    pub external: bool,
    pub frames_since_keyframe: u64,
    pub keyframes_mapped: u32,
    /// No track id of the saved keyframes is at or above it.
    pub track_id_base: u64,
    /// The newest keyframe's pose (the keyframe policy's reference).
    pub last_keyframe_t_cw: Se3,
    pub last_frame: SavedFrame,
    /// The frame before the last one (the motion model's history), if any.
    pub before_last: Option<(Timestamp, Se3)>,
}

impl Pipeline {
    pub fn new(
        config: &SlamConfig,
        _native: Intrinsics,
        mapping: Intrinsics,
        tracking: Intrinsics,
    ) -> Result<Self> {
        let (raster, backend_reason) = make_rasterizer(config.runtime.backend)?;
        let source = make_source(
            &config.tracking.frontend,
            config.runtime.seed,
            config.tracking.klt_affine,
            &tracking,
        )?;
        let stage = TrackingStage::new(source, tracking);
        tracing::info!(
            backend = raster.name(),
            reason = %backend_reason,
            frontend = stage.source_name(),
            "pipeline created"
        );
        Ok(Self {
            config: config.clone(),
            k_track: tracking,
            k_map: mapping,
            raster,
            backend_reason,
            tracking: stage,
            pair_scale: MapPairScale::new(config.mapping.pointmap_scale, config.runtime.seed)?,
            mapper: None,
            snapshot: Arc::new(GaussianMap::new()),
            background: [0.0; 3],
            scale: None,
            metric: false,
            external_mode: None,
            initializer: TwoViewInitializer::new(config.initializer_config())?,
            buffer: Vec::new(),
            last_keyframe: None,
            frames_since_keyframe: 0,
            keyframes: Vec::new(),
            timings: StageTimings::default(),
            clock: StageClock::default(),
            last_stages: StageBreakdown::default(),
            last_diagnostics: Vec::new(),
            late_stages: StageBreakdown::default(),
            refined_at_keyframes: None,
            last_held_out: None,
            mapper_failed: false,
            mapper_error: None,
            keyframes_mapped: 0,
            map_growth: MapGrowth::default(),
            budget_exhausted_frames: 0,
            pointmap_priors: 0,
            pointmap_scale_missing: 0,
            keyframes_refused_mapper_busy: 0,
            store_footprint: Default::default(),
            track_id_base: 0,
            metric_scale: None,
            pending_factor: None,
            gauge_for_caller: None,
        })
    }

    pub fn process(
        &mut self,
        input: FrameInput,
        external_t_cw: Option<Se3>,
    ) -> Result<Vec<PoseUpdate>> {
        // One instance runs in one mode: mixing tracked and external frames would mix units.
        // Localisation-only mode tracks in the map's units, whichever mode made the map.
        self.clock.begin(input.received, self.raster.as_ref());
        self.last_diagnostics.clear();
        let external = external_t_cw.is_some();
        let localising = self.config.mapping.localisation_only;
        if localising {
            if external {
                return Err(Error::InvalidState(
                    "localisation-only mode tracks frames: a frame with an external pose has \
                     nothing to add to a map that stays fixed"
                        .into(),
                ));
            }
            if self.scale.is_none() {
                return Err(Error::InvalidState(
                    "localisation-only mode needs a map: load a session (Slam::load_session) \
                     first"
                        .into(),
                ));
            }
        } else if let Some(mode) = self.external_mode
            && mode != external
        {
            return Err(Error::InvalidState(format!(
                "this instance runs with {} poses; a frame {} a pose cannot be mixed in",
                if mode { "external" } else { "tracked" },
                if external { "with" } else { "without" }
            )));
        }
        let mut updates = self.collect_mapper_results()?;
        self.apply_pending_gauge(&mut updates)?;
        let mut new = if external_t_cw.is_none() && Self::is_blind(&input) {
            self.blind_step(&input)?
        } else if self.scale.is_none() {
            self.initialise_step(input, external_t_cw)?
        } else if let Some(t_cw) = external_t_cw {
            self.external_step(input, t_cw)?
        } else {
            self.track_step(input)?
        };
        if !localising {
            self.external_mode = Some(external);
        }
        updates.append(&mut new);
        Ok(updates)
    }

    /// Tracking-resolution pixel to mapping-resolution pixel (half-pixel convention).
    fn to_mapping_px(&self, p: [f64; 2]) -> [f64; 2] {
        let sx = self.k_map.width as f64 / self.k_track.width as f64;
        let sy = self.k_map.height as f64 / self.k_track.height as f64;
        [(p[0] + 0.5) * sx - 0.5, (p[1] + 0.5) * sy - 0.5]
    }

    /// The track observations of a pair's frame `b` (track ids as the mapper sees them).
    fn observations_b(&self, pair: &PairPointmap) -> Vec<(u64, [f64; 2])> {
        pair.correspondences
            .iter()
            .filter_map(|c| self.track_id(c.track_id).map(|t| (t, c.pixel_b)))
            .collect()
    }

    /// A front-end track id as the mapper sees it ([`Pipeline::track_id_base`]).
    fn track_id(&self, source_id: Option<u64>) -> Option<u64> {
        source_id.and_then(|t| t.checked_add(self.track_id_base))
    }

    /// How the map is rendered for the keyframe policy and the caller: over the learnt
    /// background, with the scene's near plane.
    pub fn render_options(&self) -> RenderOptions {
        RenderOptions {
            background: self.background,
            near: self.near_plane(),
            ..RenderOptions::default()
        }
    }

    /// Touched counts of the current snapshot seen from `t_cw` (the keyframe policy's reference).
    fn touched_at(&mut self, t_cw: &Se3) -> Result<Vec<u32>> {
        self.enter(Stage::KeyframeDecision);
        let options = self.render_options();
        self.tracking
            .touched_at(&self.snapshot, t_cw, &options, self.raster.as_mut())
    }

    /// The current frame enters `stage` ([`StageClock::enter`]).
    fn enter(&mut self, stage: Stage) {
        self.clock.enter(stage, self.raster.as_ref());
    }

    /// Closes the current frame's stage clock (after the caller applied its updates) and
    /// returns where its time went.
    pub fn end_frame(&mut self) -> StageBreakdown {
        self.last_stages = self.clock.finish(self.raster.as_ref());
        self.last_stages
    }

    /// The last finished frame's stages.
    pub fn last_stages(&self) -> StageBreakdown {
        self.last_stages
    }

    /// The diagnostics of the last pushed frame and of the buffered frames it posed (one per
    /// frame id, in no promised order).
    pub fn last_diagnostics(&self) -> &[FrameDiagnostics] {
        &self.last_diagnostics
    }

    /// Mapper steps collected after the last frame ([`Pipeline::finish`]), taken.
    pub fn take_late_stages(&mut self) -> StageBreakdown {
        std::mem::take(&mut self.late_stages)
    }

    /// What both rasterizers (tracking and the mapper's) have rendered; `None` when either
    /// does not count.
    pub fn render_counters(&self) -> Option<RenderCounters> {
        let mut total = self.raster.counters()?;
        total += self.clock.mapper_renders()?;
        Some(total)
    }

    /// BA iterations and the BA calls' forward renders over the run.
    pub fn mapping_counts(&self) -> (u64, u64) {
        (self.clock.ba_iterations, self.clock.ba_view_renders)
    }

    /// The tracking rasterizer's name (`"cpu"`, `"wgpu"`) and kernel ([`Rasterizer::kernel`]).
    pub fn backend_name(&self) -> (&'static str, &'static str) {
        (self.raster.name(), self.raster.kernel())
    }

    pub fn metric(&self) -> bool {
        self.metric
    }

    pub fn keyframes(&self) -> Vec<KeyframeInfo> {
        self.keyframes.clone()
    }

    /// Whether the map exists: initialisation made it, or a session restored it.
    pub fn has_map(&self) -> bool {
        self.scale.is_some()
    }

    pub fn map_snapshot(&self) -> Arc<GaussianMap> {
        Arc::clone(&self.snapshot)
    }

    pub fn near_plane(&self) -> f32 {
        self.scale
            .map(|s| s.near_plane())
            .unwrap_or(RenderOptions::default().near)
    }

    /// Renders `map` with the tracking rasterizer (the caller's views of the map).
    pub fn render(
        &mut self,
        map: &GaussianMap,
        camera: &Camera,
        options: &RenderOptions,
    ) -> Result<RenderOutput> {
        self.raster.render(map, camera, options)
    }

    pub fn finish(&mut self) -> Result<Vec<PoseUpdate>> {
        if let Some(m) = self.mapper.as_mut() {
            m.wait_idle()?;
        }
        let mut updates = self.collect_mapper_results()?;
        self.apply_pending_gauge(&mut updates)?;
        Ok(updates)
    }

    /// The final colour refinement (`mapping.final_refinement_*`) once every keyframe is mapped:
    /// the map is optimised against every stored keyframe with the poses held, so no pose
    /// update follows. Runs again only after new keyframes (a second `finish` without new
    /// frames leaves the map as it is). `None` when it did not run (off, no map yet, nothing new,
    /// localisation-only mode).
    ///
    /// # Errors
    /// [`Error::InvalidState`] with a keyframe in flight (call after [`Pipeline::finish`]); the
    /// refinement's errors.
    pub fn refine_colours(&mut self) -> Result<Option<ColourRefinementReport>> {
        let config = self.config.colour_refinement();
        let Some(mapper) = self.mapper.as_mut() else {
            return Ok(None);
        };
        // Localisation-only mode keeps the loaded map as it is.
        if config.iterations == 0
            || self.config.mapping.localisation_only
            || self.refined_at_keyframes == Some(self.keyframes_mapped)
        {
            return Ok(None);
        }
        let done = mapper.refine_colours(config)?;
        self.refined_at_keyframes = Some(self.keyframes_mapped);
        self.map_growth.add_refinement(&done.report);
        self.snapshot = done.snapshot;
        if let Some(t) = self.tracking.tracker_mut() {
            t.invalidate_render();
        }
        let stages = self
            .clock
            .attribute_refinement(done.report.seconds, done.renders);
        self.late_stages.accumulate(&stages);
        Ok(Some(done.report))
    }

    /// [`Pipeline::finish`], cutting the keyframe in flight short after `patience`
    /// ([`MapperHandle::wait_idle_within`]); also says whether it had to.
    pub fn finish_within(&mut self, patience: Duration) -> Result<(Vec<PoseUpdate>, bool)> {
        let cut = match self.mapper.as_mut() {
            Some(m) => m.wait_idle_within(patience)?,
            None => false,
        };
        let mut updates = self.collect_mapper_results()?;
        self.apply_pending_gauge(&mut updates)?;
        Ok((updates, cut))
    }

    pub fn status(&self) -> SlamStatus {
        SlamStatus {
            keyframes: self.keyframes.len() as u32,
            gaussians: self.snapshot.len(),
            map_bytes: self
                .snapshot
                .size_in_bytes(crate::mapping::mapper::extra_bytes_per_gaussian()),
            initialized: self.scale.is_some(),
            mapper_busy: self.mapper.as_ref().is_some_and(|m| m.busy()),
            keyframes_mapped: self.keyframes_mapped,
            budget_exhausted_frames: self.budget_exhausted_frames,
            pointmap_priors: self.pointmap_priors,
            pointmap_scale_missing: self.pointmap_scale_missing,
            keyframes_refused_mapper_busy: self.keyframes_refused_mapper_busy,
            timings: self.timings,
            mapper_error: self.mapper_error.clone(),
            metric: self.metric,
            backend: format!("{} ({})", self.raster.name(), self.backend_reason),
            tracking_ms: [
                Stage::FrontEnd,
                Stage::Prior,
                Stage::Refine,
                Stage::KeyframeDecision,
            ]
            .iter()
            .map(|&s| self.last_stages.seconds(s))
            .sum::<f64>()
                * 1e3,
            mapper: match &self.mapper {
                None => MapperActivity::NotStarted,
                Some(m) => match m.mapping_frame() {
                    Some(frame_id) => MapperActivity::Mapping { frame_id },
                    None if self.mapper_failed => MapperActivity::Failed,
                    None => MapperActivity::Idle,
                },
            },
            map_growth: self.map_growth,
            keyframe_storage: KeyframeStorage::of(
                &self.store_footprint,
                crate::mapping::keyframes::ArchivedKeyframe::max_bytes_for(
                    self.k_map.width as usize,
                    self.k_map.height as usize,
                    self.config.mapping.window_size,
                ) as u64,
            ),
            metric_scale: self.metric_scale_status().map(|s| MetricScaleInfo {
                estimate: s.estimate,
                spread: s.spread,
                planes_accepted: s.planes_accepted,
                planes_refused: s.planes_refused.values().sum(),
                refusals: s
                    .planes_refused
                    .iter()
                    .map(|(k, v)| ((*k).to_string(), *v))
                    .collect(),
                changes: s.changes,
            }),
            ..SlamStatus::default()
        }
    }
}

fn state_of(s: TrackingState) -> FrameState {
    match s {
        TrackingState::Ok => FrameState::Ok,
        TrackingState::Weak => FrameState::Weak,
        TrackingState::Lost => FrameState::Lost,
    }
}

/// The tracker's scale provider in the pointmap prior mode, else none.
fn pointmap_scale<'a>(
    config: &SlamConfig,
    pair_scale: &'a mut MapPairScale,
) -> Option<&'a mut dyn crate::tracking::PairScale> {
    (config.tracking.prior == PriorMode::Pointmap)
        .then_some(pair_scale as &mut dyn crate::tracking::PairScale)
}
