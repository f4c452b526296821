//! The pipeline behind [`super::Slam`]: initialisation, tracking, keyframe selection and mapping,
//! wired from the stage modules. It owns the tracking rasterizer, the pointmap source, the tracker,
//! the mapper (inline, or on its own thread: [`super::mapper_thread`]) and the latest map snapshot.
//!
//! # States
//! 1. *Initialising*: frames are buffered (at most `InitializerConfig::max_frames`) while the
//!    two-view initialiser looks for a frame `k*` with enough parallax to the reference. Their
//!    poses are provisional ([`FrameState::Initializing`]).
//! 2. At `k*`: the mapper fits the initial map on the reference and `k*`; the buffered frames
//!    between them are localised by PnP on the two-view triangulation (matched by track id), or,
//!    where too few of its tracks reach them, tracked against the new map, so every frame gets a
//!    pose.
//! 3. *Tracking*: each frame is tracked; the keyframe policy decides; keyframes go to the mapper,
//!    whose refined keyframe poses flow back into the trajectory and the tracker.
//!
//! External poses (`push_frame_with_pose`) replace tracking: the same initialisation with the
//! known relative pose (metric units), then keyframes by the same policy, mapped with their
//! poses fixed.
//!
//! A saved session ([`super::session`]) enters the *Tracking* state directly
//! ([`Pipeline::restore`]). In localisation-only mode (`mapping.localisation_only`) frames are
//! tracked and never become keyframes, so the map stays as loaded.

use std::sync::Arc;
use std::time::Instant;

use crate::Timestamp;
use crate::error::{Error, Result};
use crate::exposure::Exposure;
use crate::gaussians::{GaussianMap, MapBudget, SceneScale};
use crate::geometry::{Intrinsics, Se3};
use crate::imgproc::{ImageF32, PreparedFrame};
use crate::mapping::DenseCandidates;
use crate::mapping::initializer::{InitializerConfig, TwoViewInitializer, TwoViewStart};
use crate::mapping::mapper::{Mapper, MapperConfig, MapperState, NewKeyframe};
use crate::pointmap::{PairPointmap, PointmapFrame, PointmapSource};
use crate::render::{Camera, Rasterizer, RenderOptions, RenderOutput};
use crate::system::pair_scale::MapPairScale;
use crate::tracking::keyframe_policy::{
    KeyframeInputs, KeyframePolicyConfig, centre_distance, decide_keyframe,
};
use crate::tracking::{Tracker, TrackerConfig, TrackingState};

use super::backend::{make_rasterizer, make_source};
use super::config::{PriorMode, SlamConfig, SolverKind};
use super::mapper_thread::MapperHandle;
use super::types::{FrameState, KeyframeInfo, SlamStatus, StageTimings};

/// A validated, prepared frame.
pub(crate) struct FrameInput {
    pub frame_id: u64,
    pub timestamp: Timestamp,
    /// At the tracking resolution, with its pyramid.
    pub tracking: PreparedFrame,
    /// At the mapping resolution.
    pub mapping: PreparedFrame,
    /// The caller's mask at the mapping resolution.
    pub map_mask: Option<ImageF32>,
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

struct Buffered {
    input: FrameInput,
    external_t_cw: Option<Se3>,
    /// Track observations of this frame (track id, pixel at the tracking resolution).
    observations: Vec<(u64, [f64; 2])>,
}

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
    source: Box<dyn PointmapSource>,
    tracker: Option<Tracker>,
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
    /// The previous frame when poses are external (pairs for track observations).
    previous_external: Option<SavedFrame>,
    frames_since_keyframe: u64,
    keyframes: Vec<KeyframeInfo>,
    timings: StageTimings,
    mapper_error: Option<String>,
    keyframes_mapped: u32,
    /// Frames whose refinement the per-frame time budget cut short.
    budget_exhausted_frames: u64,
    pointmap_priors: u64,
    pointmap_scale_missing: u64,
    render_out: Option<RenderOutput>,
    /// Added to the front end's track ids: a restored pipeline's source numbers its tracks from
    /// 0 again, and they must not meet the saved keyframes' tracks.
    track_id_base: u64,
}

/// The last frame as a session saves it: what the tracker continues from.
#[derive(Debug, Clone)]
pub(crate) struct SavedFrame {
    pub frame_id: u64,
    pub timestamp: Timestamp,
    pub t_cw: Se3,
    /// At the tracking resolution (pyramid level 0).
    pub image: ImageF32,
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
        let source = make_source(&config.tracking.frontend, config.runtime.seed, &tracking)?;
        tracing::info!(
            backend = raster.name(),
            reason = %backend_reason,
            frontend = source.name(),
            "pipeline created"
        );
        Ok(Self {
            config: config.clone(),
            k_track: tracking,
            k_map: mapping,
            raster,
            backend_reason,
            source,
            tracker: None,
            pair_scale: MapPairScale::new(config.mapping.pointmap_scale, config.runtime.seed)?,
            mapper: None,
            snapshot: Arc::new(GaussianMap::new()),
            background: [0.0; 3],
            scale: None,
            metric: false,
            external_mode: None,
            initializer: TwoViewInitializer::new(InitializerConfig {
                essential: crate::geometry::essential::EssentialConfig {
                    seed: config.runtime.seed,
                    ..Default::default()
                },
                ..InitializerConfig::default()
            })?,
            buffer: Vec::new(),
            last_keyframe: None,
            previous_external: None,
            frames_since_keyframe: 0,
            keyframes: Vec::new(),
            timings: StageTimings::default(),
            mapper_error: None,
            keyframes_mapped: 0,
            budget_exhausted_frames: 0,
            pointmap_priors: 0,
            pointmap_scale_missing: 0,
            render_out: None,
            track_id_base: 0,
        })
    }

    pub fn process(
        &mut self,
        input: FrameInput,
        external_t_cw: Option<Se3>,
    ) -> Result<Vec<PoseUpdate>> {
        // One instance runs in one mode: mixing tracked and external frames would mix units.
        // Localisation-only mode tracks in the map's units, whichever mode made the map.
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
        let mut new = if self.scale.is_none() {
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

    fn pm_frame<'a>(&self, id: u64, frame: &'a PreparedFrame) -> PointmapFrame<'a> {
        PointmapFrame {
            id,
            image: frame.color(),
            intrinsics: *frame.intrinsics(),
        }
    }

    /// Tracking-resolution pixel to mapping-resolution pixel (half-pixel convention).
    fn to_mapping_px(&self, p: [f64; 2]) -> [f64; 2] {
        let sx = self.k_map.width as f64 / self.k_track.width as f64;
        let sy = self.k_map.height as f64 / self.k_track.height as f64;
        [(p[0] + 0.5) * sx - 0.5, (p[1] + 0.5) * sy - 0.5]
    }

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

    fn initialise_step(
        &mut self,
        input: FrameInput,
        external_t_cw: Option<Se3>,
    ) -> Result<Vec<PoseUpdate>> {
        let id = input.frame_id;
        let provisional = PoseUpdate {
            frame_id: id,
            t_cw: external_t_cw.unwrap_or_else(Se3::identity),
            state: Some(if external_t_cw.is_some() {
                FrameState::External
            } else {
                FrameState::Initializing
            }),
            is_keyframe: false,
        };
        let Some(prev) = self.buffer.last() else {
            self.initializer.restart(id);
            self.buffer.push(Buffered {
                input,
                external_t_cw,
                observations: Vec::new(),
            });
            return Ok(vec![provisional]);
        };
        let t0 = Instant::now();
        let pair = {
            let a = self.pm_frame(prev.input.frame_id, &prev.input.tracking);
            let b = self.pm_frame(id, &input.tracking);
            self.source.pair(&a, &b)?
        };
        self.timings.frontend_ms = t0.elapsed().as_secs_f64() * 1e3;
        let prev_id = prev.input.frame_id;
        let known = match (
            external_t_cw,
            self.buffer.first().and_then(|b| b.external_t_cw),
        ) {
            (Some(cur), Some(reference)) => Some(cur * reference.inverse()),
            _ => None,
        };
        let start = self
            .initializer
            .observe(&pair, prev_id, id, &self.k_track, known.as_ref())?;
        if self.buffer.len() == 1 {
            // The reference frame's own observations are the first pair's `pixel_a`.
            self.buffer[0].observations = pair
                .correspondences
                .iter()
                .filter_map(|c| self.track_id(c.track_id).map(|t| (t, c.pixel_a)))
                .collect();
        }
        let observations = self.observations_b(&pair);
        self.buffer.push(Buffered {
            input,
            external_t_cw,
            observations,
        });
        if let Some(start) = start {
            return self.start_map(start);
        }
        if self.initializer.exhausted() {
            // Start over from the newest frame: the reference saw too little.
            let last = self.buffer.pop();
            self.buffer.clear();
            if let Some(mut last) = last {
                self.initializer.restart(last.input.frame_id);
                last.observations.clear();
                self.buffer.push(last);
            }
            tracing::info!("initialisation: reference moved to frame {id}");
        }
        Ok(vec![provisional])
    }

    fn tracker_config(&self, scale: &SceneScale) -> Result<TrackerConfig> {
        let mut c = TrackerConfig::for_scale(scale);
        let t = &self.config.tracking;
        c.prior_mode = match t.prior {
            PriorMode::Map => crate::tracking::PriorMode::Map,
            PriorMode::Pointmap => crate::tracking::PriorMode::Pointmap,
            PriorMode::Motion => crate::tracking::PriorMode::MotionOnly,
        };
        c.motion_fallback = t.motion_fallback;
        c.photometric = match t.solver {
            SolverKind::Lm => crate::tracking::PhotometricConfig::gauss_newton(scale),
            SolverKind::Adam => crate::tracking::PhotometricConfig::reference(scale),
        };
        c.photometric.coarsest_level = self.config.frame.pyramid_levels.saturating_sub(1);
        c.photometric.adam.max_iterations = t.max_iterations;
        c.photometric.lm.max_iterations = t.max_iterations;
        c.gate.max_step_fraction = t.gate_step_fraction;
        c.gate.max_rotation_deg = t.gate_max_rotation_deg;
        c.frame_budget = (t.frame_time_budget_ms > 0.0)
            .then(|| std::time::Duration::from_secs_f64(t.frame_time_budget_ms * 1e-3));
        c.validate()?;
        Ok(c)
    }

    fn mapper_config(&self, scale: &SceneScale, fixed_poses: bool) -> Result<MapperConfig> {
        let m = &self.config.mapping;
        let mut c = MapperConfig::reference(scale);
        c.ba.window_size = m.window_size;
        // External poses are the truth the caller has: the BA must not move them.
        c.ba.pose_window = if fixed_poses { 0 } else { m.pose_window };
        if fixed_poses {
            c.ba.initial_pose_window = 0;
        }
        c.ba.iterations_per_keyframe = m.iterations_per_keyframe;
        c.ba.initial_iterations = m.initial_ba_iterations;
        c.ba.random_older_views = m.random_older_keyframes;
        c.ba.isotropic_weight = m.lambda_iso as f32;
        c.ba.seed = self.config.runtime.seed;
        c.ba.background.learnable = m.learn_background;
        if !m.sky_mask {
            c.sky_mask = None;
        }
        c.store.window.size = m.window_size;
        c.store.max_outside_window = m.max_stored_keyframes.saturating_sub(m.window_size);
        c.store.seed = self.config.runtime.seed;
        if !m.adaptive_lr {
            c.adaptive_lr = None;
        }
        c.budget = MapBudget::new(
            self.config.budget.max_gaussians,
            self.config.budget.max_bytes,
        );
        c.init_iterations = m.init_iterations;
        c.validate()?;
        Ok(c)
    }

    fn policy_config(&self) -> KeyframePolicyConfig {
        KeyframePolicyConfig {
            window_size: self.config.mapping.window_size,
            ..KeyframePolicyConfig::default()
        }
    }

    /// The dense points of the new keyframe `input` paired with frame `b` (the previous one),
    /// from a dense source; `None` from the others. The frame is already tracked when this runs,
    /// so a failing source (e.g. an ONNX Runtime error) is logged and the keyframe is mapped
    /// without dense points rather than the frame refused.
    fn dense_of(&mut self, input: &FrameInput, b: &PointmapFrame<'_>) -> Option<DenseCandidates> {
        let a = self.pm_frame(input.frame_id, &input.tracking);
        match self.source.dense_pointmap(&a, b) {
            Ok(points) => points.map(|points| DenseCandidates {
                points,
                intrinsics: self.k_track,
            }),
            Err(e) => {
                tracing::warn!(frame = input.frame_id, error = %e, "dense points of a keyframe failed; mapping it without them");
                None
            }
        }
    }

    fn keyframe_of(&self, b: &Buffered, t_cw: Se3, exposure: Exposure) -> NewKeyframe {
        NewKeyframe {
            frame_id: b.input.frame_id,
            timestamp: b.input.timestamp,
            t_cw,
            exposure,
            image: b.input.mapping.color().clone(),
            intrinsics: self.k_map,
            mask: b.input.map_mask.clone(),
            observations: b
                .observations
                .iter()
                .map(|&(t, p)| (t, self.to_mapping_px(p)))
                .collect(),
            dense: None,
        }
    }

    /// Builds the map from a two-view start and gives every buffered frame a pose.
    fn start_map(&mut self, start: TwoViewStart) -> Result<Vec<PoseUpdate>> {
        let buffer = std::mem::take(&mut self.buffer);
        let external = buffer.first().and_then(|b| b.external_t_cw).is_some();
        let (Some(first), Some(last)) = (buffer.first(), buffer.last()) else {
            return Err(Error::InvalidState("initialisation without frames".into()));
        };
        let scale = if external {
            let mut d: Vec<f32> = start.points_ref.iter().map(|p| p[2]).collect();
            d.sort_by(f32::total_cmp);
            SceneScale::metric(d[d.len() / 2])?
        } else {
            SceneScale::monocular()
        };
        let t_cw_ref = first.external_t_cw.unwrap_or_else(Se3::identity);
        let t_cw_k = last.external_t_cw.unwrap_or_else(|| start.t_kr * t_cw_ref);
        let colors: Vec<[f32; 3]> = start
            .pixels_ref
            .iter()
            .map(|p| {
                let q = self.to_mapping_px(*p);
                first
                    .input
                    .mapping
                    .color()
                    .bilinear_rgb(q[0], q[1])
                    .unwrap_or([0.5; 3])
            })
            .collect();
        let mapper_config = self.mapper_config(&scale, external)?;
        let (raster, _) = make_rasterizer(self.config.runtime.backend)?;
        let mut mapper = MapperHandle::new(
            mapper_config,
            scale,
            raster,
            self.config.runtime.async_mapping,
        )?;
        let kf0 = self.keyframe_of(first, t_cw_ref, Exposure::IDENTITY);
        let kf1 = self.keyframe_of(last, t_cw_k, Exposure::IDENTITY);
        let t0 = Instant::now();
        let two_view = TwoViewPoints::new(&start, &t_cw_ref, self.track_id_base);
        let init = mapper.initialise(kf0, kf1, start.points_ref, colors, start.confidences)?;
        self.timings.mapping_ms = t0.elapsed().as_secs_f64() * 1e3;
        self.snapshot = Arc::clone(&init.snapshot);
        self.background = init.background;
        self.keyframes_mapped += 2;
        self.scale = Some(scale);
        self.metric = external;
        tracing::info!(
            reference = start.reference_id,
            frame = start.frame_id,
            parallax_deg = start.median_parallax_deg,
            points = init.report.inserted,
            "map started"
        );
        let refined = |frame_id: u64| init.pose_of(frame_id);
        let ref_pose = refined(first.input.frame_id).unwrap_or(t_cw_ref);
        let k_pose = refined(last.input.frame_id).unwrap_or(t_cw_k);
        let mut updates = vec![PoseUpdate {
            frame_id: first.input.frame_id,
            t_cw: ref_pose,
            state: Some(if external {
                FrameState::External
            } else {
                FrameState::Ok
            }),
            is_keyframe: true,
        }];
        self.mapper = Some(mapper);
        if external {
            for b in &buffer[1..] {
                let t = if b.input.frame_id == last.input.frame_id {
                    k_pose
                } else {
                    b.external_t_cw.unwrap_or(ref_pose)
                };
                updates.push(PoseUpdate {
                    frame_id: b.input.frame_id,
                    t_cw: t,
                    state: Some(FrameState::External),
                    is_keyframe: b.input.frame_id == last.input.frame_id,
                });
            }
            self.previous_external = Some(SavedFrame {
                frame_id: last.input.frame_id,
                timestamp: last.input.timestamp,
                t_cw: k_pose,
                image: last.input.tracking.color().clone(),
            });
        } else {
            let mut tracker = Tracker::new(self.tracker_config(&scale)?)?;
            tracker.set_background(self.background)?;
            tracker.seed(
                &first.input.tracking,
                first.input.frame_id,
                first.input.timestamp,
                ref_pose,
            )?;
            let mut last_pose = (first.input.timestamp, ref_pose);
            self.pair_scale.reset();
            for b in &buffer[1..] {
                let is_k = b.input.frame_id == last.input.frame_id;
                // Frames between the reference and k* see the initial triangulation's tracks:
                // PnP on those gives their pose in the start's own geometry. Tracking them
                // against the two-keyframe map instead starts from constant position (the
                // motion model has one pose), which the gate's small trust region often keeps,
                // and the velocity of the frames after k* then doubles (measured on the KITTI
                // stride replays: first steps 1.6-4x too long).
                let from_tracks = if is_k {
                    Some(k_pose)
                } else {
                    two_view.pose_of(&b.observations, &self.k_track, self.config.runtime.seed)
                };
                let (t_cw, state) = if let Some(t_cw) = from_tracks {
                    self.pair_scale.reset();
                    tracker.restore_previous(
                        b.input.tracking.color().clone(),
                        self.k_track,
                        b.input.frame_id,
                        b.input.timestamp,
                        t_cw,
                        Some(last_pose),
                    )?;
                    (t_cw, FrameState::Ok)
                } else {
                    match tracker.track(
                        &b.input.tracking,
                        b.input.frame_id,
                        b.input.timestamp,
                        &self.snapshot,
                        self.raster.as_mut(),
                        self.source.as_mut(),
                        pointmap_scale(&self.config, &mut self.pair_scale),
                    ) {
                        Ok(o) => (o.t_cw, state_of(o.state)),
                        Err(e) => {
                            tracing::warn!(error = %e, frame = b.input.frame_id, "tracking an initialisation frame failed");
                            (last_pose.1, FrameState::Lost)
                        }
                    }
                };
                last_pose = (b.input.timestamp, t_cw);
                updates.push(PoseUpdate {
                    frame_id: b.input.frame_id,
                    t_cw,
                    state: Some(if is_k { FrameState::Ok } else { state }),
                    is_keyframe: is_k,
                });
            }
            self.tracker = Some(tracker);
        }
        self.last_keyframe = Some(LastKeyframe {
            t_cw: k_pose,
            touched: self.touched_at(&k_pose)?,
        });
        self.frames_since_keyframe = 0;
        self.refresh_keyframes(&init.keyframe_poses_full);
        Ok(updates)
    }

    /// Touched counts of the current snapshot seen from `t_cw` at the tracking resolution.
    fn touched_at(&mut self, t_cw: &Se3) -> Result<Vec<u32>> {
        let cam = Camera::new(*t_cw, self.k_track);
        let mut out = match self.render_out.take() {
            Some(o) => o,
            None => RenderOutput::new(cam.width(), cam.height())?,
        };
        self.raster
            .forward(&self.snapshot, &cam, &self.render_options(), &mut out)?;
        let touched = out.touched.clone();
        self.render_out = Some(out);
        Ok(touched)
    }

    fn render_options(&self) -> RenderOptions {
        RenderOptions {
            background: self.background,
            near: self.near_plane(),
            ..RenderOptions::default()
        }
    }

    fn track_step(&mut self, input: FrameInput) -> Result<Vec<PoseUpdate>> {
        let id = input.frame_id;
        let tracker = self
            .tracker
            .as_mut()
            .ok_or_else(|| Error::InvalidState("tracking before initialisation".into()))?;
        // Frame k-1 as the tracker holds it, for a dense source's keyframe pair (k, k-1).
        let previous = if self.source.provides_dense() {
            tracker
                .previous_frame()
                .map(|p| (p.id, p.image.clone(), p.intrinsics))
        } else {
            None
        };
        let out = tracker.track(
            &input.tracking,
            id,
            input.timestamp,
            &self.snapshot,
            self.raster.as_mut(),
            self.source.as_mut(),
            pointmap_scale(&self.config, &mut self.pair_scale),
        )?;
        self.timings.frontend_ms = out.timings.front_end_s * 1e3;
        self.timings.prior_ms = (out.timings.prior_render_s + out.timings.pnp_s) * 1e3;
        self.timings.refine_ms = out.timings.refine_s * 1e3;
        if out.refine.budget_exhausted {
            self.budget_exhausted_frames += 1;
        }
        if out.prior_source == crate::tracking::PriorSource::PointmapPnp {
            self.pointmap_priors += 1;
        }
        if self.config.tracking.prior == PriorMode::Pointmap
            && out.pointmap.is_some()
            && out.pointmap_scale.is_none()
        {
            self.pointmap_scale_missing += 1;
        }
        let state = state_of(out.state);
        self.frames_since_keyframe += 1;
        let observations = out
            .pointmap
            .as_ref()
            .map(|p| self.observations_b(p))
            .unwrap_or_default();
        let buffered = Buffered {
            input,
            external_t_cw: None,
            observations,
        };
        let is_kf = state != FrameState::Lost
            && !self.config.mapping.localisation_only
            && self.wants_keyframe(&out.t_cw, &out.touched, out.median_depth);
        if !is_kf {
            return Ok(vec![PoseUpdate {
                frame_id: id,
                t_cw: out.t_cw,
                state: Some(state),
                is_keyframe: false,
            }]);
        }
        let mut kf = self.keyframe_of(&buffered, out.t_cw, out.refine.exposure);
        if let Some((prev_id, prev_image, prev_k)) = &previous {
            let b = PointmapFrame {
                id: *prev_id,
                image: prev_image,
                intrinsics: *prev_k,
            };
            kf.dense = self.dense_of(&buffered.input, &b);
        }
        let mut updates = self.map_keyframe(kf)?;
        let t_cw = updates
            .iter()
            .find(|u| u.frame_id == id)
            .map(|u| u.t_cw)
            .unwrap_or(out.t_cw);
        if let Some(tracker) = self.tracker.as_mut() {
            tracker.set_previous_pose(t_cw)?;
            tracker.invalidate_render();
        }
        updates.retain(|u| u.frame_id != id);
        updates.push(PoseUpdate {
            frame_id: id,
            t_cw,
            state: Some(state),
            is_keyframe: true,
        });
        Ok(updates)
    }

    fn external_step(&mut self, input: FrameInput, t_cw: Se3) -> Result<Vec<PoseUpdate>> {
        let id = input.frame_id;
        let observations = match &self.previous_external {
            Some(prev) => {
                let a = PointmapFrame {
                    id: prev.frame_id,
                    image: &prev.image,
                    intrinsics: self.k_track,
                };
                let b = self.pm_frame(id, &input.tracking);
                let pair = self.source.pair(&a, &b)?;
                self.observations_b(&pair)
            }
            None => Vec::new(),
        };
        let previous_for_dense = self.previous_external.replace(SavedFrame {
            frame_id: id,
            timestamp: input.timestamp,
            t_cw,
            image: input.tracking.color().clone(),
        });
        self.frames_since_keyframe += 1;
        let touched = self.touched_at(&t_cw)?;
        let median = self
            .render_out
            .as_ref()
            .and_then(|r| crate::tracking::tracker::median_rendered_depth(r, 0.5, &mut Vec::new()));
        let buffered = Buffered {
            input,
            external_t_cw: Some(t_cw),
            observations,
        };
        if !self.wants_keyframe(&t_cw, &touched, median) {
            return Ok(vec![PoseUpdate {
                frame_id: id,
                t_cw,
                state: Some(FrameState::External),
                is_keyframe: false,
            }]);
        }
        let mut kf = self.keyframe_of(&buffered, t_cw, Exposure::IDENTITY);
        if let Some(prev) = previous_for_dense
            .as_ref()
            .filter(|_| self.source.provides_dense())
        {
            let b = PointmapFrame {
                id: prev.frame_id,
                image: &prev.image,
                intrinsics: self.k_track,
            };
            kf.dense = self.dense_of(&buffered.input, &b);
        }
        let mut updates = self.map_keyframe(kf)?;
        updates.retain(|u| u.frame_id != id);
        updates.push(PoseUpdate {
            frame_id: id,
            t_cw,
            state: Some(FrameState::External),
            is_keyframe: true,
        });
        Ok(updates)
    }

    fn wants_keyframe(&self, t_cw: &Se3, touched: &[u32], median_depth: Option<f64>) -> bool {
        let (Some(last), Some(scale), Some(mapper)) =
            (&self.last_keyframe, &self.scale, &self.mapper)
        else {
            return false;
        };
        let decision = decide_keyframe(
            &KeyframeInputs {
                touched_current: touched,
                touched_last_keyframe: &last.touched,
                translation: centre_distance(t_cw, &last.t_cw),
                median_depth,
                scene: *scale,
                frames_since_keyframe: self.frames_since_keyframe,
                window_len: mapper.window_len(),
                mapper_busy: mapper.busy(),
            },
            &self.policy_config(),
        );
        tracing::debug!(?decision, "keyframe policy");
        decision.is_keyframe
    }

    /// Hands a keyframe to the mapper; inline mode returns the refined poses at once.
    fn map_keyframe(&mut self, kf: NewKeyframe) -> Result<Vec<PoseUpdate>> {
        let t_cw = kf.t_cw;
        let mapper = self
            .mapper
            .as_mut()
            .ok_or_else(|| Error::InvalidState("mapping before initialisation".into()))?;
        mapper.submit(kf)?;
        self.frames_since_keyframe = 0;
        let updates = self.collect_mapper_results()?;
        // The policy compares against the newest keyframe as the current map shows it.
        let pose = updates
            .iter()
            .rev()
            .find(|u| u.is_keyframe)
            .map(|u| u.t_cw)
            .unwrap_or(t_cw);
        self.last_keyframe = Some(LastKeyframe {
            t_cw: pose,
            touched: self.touched_at(&pose)?,
        });
        Ok(updates)
    }

    /// Applies what the mapper finished: new snapshot, refined keyframe poses.
    fn collect_mapper_results(&mut self) -> Result<Vec<PoseUpdate>> {
        let Some(mapper) = self.mapper.as_mut() else {
            return Ok(Vec::new());
        };
        let mut updates = Vec::new();
        for done in mapper.poll() {
            match done {
                Ok(d) => {
                    self.snapshot = d.snapshot;
                    self.background = d.background;
                    self.timings.mapping_ms = d.report.seconds * 1e3;
                    self.keyframes_mapped += 1;
                    for &(frame_id, t_cw) in &d.keyframe_poses {
                        updates.push(PoseUpdate {
                            frame_id,
                            t_cw,
                            state: None,
                            is_keyframe: true,
                        });
                    }
                    self.refresh_keyframes(&d.keyframe_poses_full);
                    if let Some(t) = self.tracker.as_mut() {
                        t.set_background(d.background)?;
                        t.invalidate_render();
                    }
                }
                Err(e) => {
                    tracing::error!(error = %e, "mapping a keyframe failed; the map is unchanged");
                    self.mapper_error = Some(e.to_string());
                }
            }
        }
        Ok(updates)
    }

    fn refresh_keyframes(&mut self, full: &[(u32, u64, Timestamp, Se3, bool)]) {
        self.keyframes = full
            .iter()
            .map(
                |&(keyframe_id, frame_id, timestamp, t_cw, in_window)| KeyframeInfo {
                    keyframe_id,
                    frame_id,
                    timestamp,
                    t_wc: t_cw.inverse(),
                    in_window,
                },
            )
            .collect();
    }

    /// What a session saves of the pipeline; `InvalidState` before the map exists. The saved
    /// track-id base is the current one: the session raises it above the saved observations.
    /// `before_last` is left to the caller (it comes from the trajectory).
    pub fn session_state(&self) -> Result<PipelineState> {
        let (Some(scale), Some(last_keyframe)) = (self.scale, self.last_keyframe.as_ref()) else {
            return Err(Error::InvalidState(
                "there is no map yet (the instance is still initialising): nothing to resume"
                    .into(),
            ));
        };
        // The newer of the tracker's last frame and the last external one (both exist when a
        // map made from external poses was tracked against in localisation-only mode).
        let tracked = self
            .tracker
            .as_ref()
            .and_then(|t| t.previous_frame())
            .map(|t| SavedFrame {
                frame_id: t.id,
                timestamp: t.timestamp,
                t_cw: t.t_cw,
                image: t.image.clone(),
            });
        let last_frame = match (tracked, &self.previous_external) {
            (Some(t), Some(e)) if e.frame_id > t.frame_id => e.clone(),
            (Some(t), _) => t,
            (None, Some(e)) => e.clone(),
            (None, None) => {
                return Err(Error::InvalidState(
                    "no tracked or external frame to resume from".into(),
                ));
            }
        };
        Ok(PipelineState {
            scale,
            metric: self.metric,
            external: self.external_mode == Some(true),
            frames_since_keyframe: self.frames_since_keyframe,
            keyframes_mapped: self.keyframes_mapped,
            track_id_base: self.track_id_base,
            last_keyframe_t_cw: last_keyframe.t_cw,
            last_frame,
            before_last: None,
        })
    }

    /// Runs `f` on the mapper where it lives (after the keyframes already handed to it);
    /// `InvalidState` before the map exists.
    pub fn with_mapper<R: Send + 'static>(
        &mut self,
        f: impl FnOnce(&Mapper) -> R + Send + 'static,
    ) -> Result<R> {
        self.mapper
            .as_mut()
            .ok_or_else(|| Error::InvalidState("there is no mapper before the map exists".into()))?
            .with_mapper(f)
    }

    /// Puts a fresh pipeline into the *Tracking* state of a saved session: the mapper from
    /// `mapper` (its keyframes must be at this pipeline's mapping resolution), the tracker at the
    /// saved last frame (at the tracking resolution) with its motion history, the keyframe
    /// policy's reference and counters. On error the pipeline is unusable (the caller drops it).
    pub fn restore(&mut self, state: PipelineState, mapper: MapperState) -> Result<()> {
        if self.scale.is_some() || !self.buffer.is_empty() {
            return Err(Error::InvalidState(
                "restoring a session into a pipeline that has seen frames".into(),
            ));
        }
        if let Some(k) = mapper
            .keyframes
            .iter()
            .find(|k| *k.intrinsics() != self.k_map)
        {
            return Err(Error::invalid(
                format!("session keyframe {}", k.id()),
                format!(
                    "intrinsics {:?} are not this configuration's mapping intrinsics {:?}",
                    k.intrinsics(),
                    self.k_map
                ),
            ));
        }
        let scale = state.scale;
        let mapper_config = self.mapper_config(&scale, state.external)?;
        let (raster, _) = make_rasterizer(self.config.runtime.backend)?;
        let mapper = Mapper::restore(mapper_config, scale, raster, mapper)?;
        let snapshot = mapper.snapshot();
        let background = mapper.background();
        let keyframes = mapper.keyframes();
        let handle = MapperHandle::restored(mapper, self.config.runtime.async_mapping)?;
        let mut tracker = Tracker::new(self.tracker_config(&scale)?)?;
        tracker.set_background(background)?;
        let last = state.last_frame;
        tracker.restore_previous(
            last.image.clone(),
            self.k_track,
            last.frame_id,
            last.timestamp,
            last.t_cw,
            state.before_last,
        )?;
        self.pair_scale.reset();
        self.snapshot = snapshot;
        self.background = background;
        self.scale = Some(scale);
        self.metric = state.metric;
        self.external_mode = Some(state.external);
        self.frames_since_keyframe = state.frames_since_keyframe;
        self.keyframes_mapped = state.keyframes_mapped;
        self.track_id_base = state.track_id_base;
        self.previous_external = state.external.then_some(last);
        self.tracker = Some(tracker);
        self.mapper = Some(handle);
        self.refresh_keyframes(&keyframes);
        self.last_keyframe = Some(LastKeyframe {
            t_cw: state.last_keyframe_t_cw,
            touched: self.touched_at(&state.last_keyframe_t_cw)?,
        });
        Ok(())
    }

    /// Places the tracker at `t_cw` for the next frame ([`Tracker::place`]).
    pub fn set_initial_pose(&mut self, t_cw: Se3) -> Result<()> {
        if self.external_mode == Some(true) && !self.config.mapping.localisation_only {
            return Err(Error::InvalidState(
                "this map was made from external poses, which new frames must carry too; \
                 an initial pose is for tracking (set mapping.localisation_only)"
                    .into(),
            ));
        }
        self.tracker
            .as_mut()
            .ok_or_else(|| {
                Error::InvalidState(
                    "set_initial_pose needs a map to localise in: load a session first \
                     (this instance has no map)"
                        .into(),
                )
            })?
            .place(t_cw)?;
        self.pair_scale.reset();
        Ok(())
    }

    pub fn metric(&self) -> bool {
        self.metric
    }

    pub fn keyframes(&self) -> Vec<KeyframeInfo> {
        self.keyframes.clone()
    }

    pub fn map_snapshot(&self) -> Arc<GaussianMap> {
        Arc::clone(&self.snapshot)
    }

    pub fn background(&self) -> [f32; 3] {
        self.background
    }

    pub fn near_plane(&self) -> f32 {
        self.scale
            .map(|s| s.near_plane())
            .unwrap_or(RenderOptions::default().near)
    }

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
        self.collect_mapper_results()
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
            timings: self.timings,
            mapper_error: self.mapper_error.clone(),
            metric: self.metric,
            backend: format!("{} ({})", self.raster.name(), self.backend_reason),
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

/// The initial two-view triangulation by track id, in world coordinates (map units): what the
/// frames buffered between the reference and `k*` are localised against.
struct TwoViewPoints {
    points_w: std::collections::HashMap<u64, nalgebra::Vector3<f64>>,
}

impl TwoViewPoints {
    /// Fewest track points, and the lowest inlier fraction, for a pose from them.
    const MIN_POINTS: usize = 12;
    const MIN_INLIER_FRACTION: f64 = 0.5;

    /// `start`'s points (reference camera) put into the world with the reference pose; track ids
    /// offset by `track_id_base` as the pipeline's observations are.
    fn new(start: &TwoViewStart, t_cw_ref: &Se3, track_id_base: u64) -> Self {
        let t_wr = t_cw_ref.inverse();
        let points_w = start
            .reference_observations
            .iter()
            .zip(&start.points_ref)
            .filter_map(|(&(track, _), p)| {
                let id = track.checked_add(track_id_base)?;
                let p = nalgebra::Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                Some((id, t_wr.transform_point(&p)))
            })
            .collect();
        Self { points_w }
    }

    /// RANSAC-PnP of a frame's track observations (tracking-resolution pixels) against the
    /// points; `None` when too few points are seen or too few of them agree.
    fn pose_of(&self, observations: &[(u64, [f64; 2])], k: &Intrinsics, seed: u64) -> Option<Se3> {
        let (points, pixels): (Vec<_>, Vec<_>) = observations
            .iter()
            .filter_map(|(id, px)| {
                self.points_w
                    .get(id)
                    .map(|p| (*p, nalgebra::Vector2::new(px[0], px[1])))
            })
            .unzip();
        if points.len() < Self::MIN_POINTS {
            return None;
        }
        let config = crate::geometry::pnp::PnpConfig {
            seed,
            ..Default::default()
        };
        match crate::geometry::pnp::solve_pnp_ransac(&points, &pixels, k, &config) {
            Ok(sol)
                if sol.num_inliers >= Self::MIN_POINTS
                    && sol.num_inliers as f64
                        >= Self::MIN_INLIER_FRACTION * points.len() as f64 =>
            {
                Some(sol.t_cw)
            }
            Ok(sol) => {
                tracing::debug!(
                    inliers = sol.num_inliers,
                    points = points.len(),
                    "initialisation frame: too few PnP inliers on the two-view points"
                );
                None
            }
            Err(e) => {
                tracing::debug!(error = %e, "initialisation frame: no PnP pose on the two-view points");
                None
            }
        }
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

#[cfg(test)]
mod tests {
    use nalgebra::{Vector3, Vector6};

    use super::*;

    fn k() -> Intrinsics {
        Intrinsics {
            fx: 177.0,
            fy: 177.0,
            cx: 153.0,
            cy: 46.0,
            width: 307,
            height: 93,
        }
    }

    /// A start whose reference sees 60 points 4-20 units ahead; a frame 0.3 units further on,
    /// slightly turned, observes them with ids offset by the track id base.
    fn scene(base: u64) -> (TwoViewStart, Se3, Vec<(u64, [f64; 2])>) {
        let k = k();
        let mut points = Vec::new();
        let mut obs_ref = Vec::new();
        for i in 0..60u64 {
            let f = i as f64;
            let p = Vector3::new(
                -3.0 + 0.1 * f,
                -1.0 + 0.6 * (f * 0.37).sin(),
                4.0 + (f * 7.3) % 16.0,
            );
            let px = k.project(&p).expect("in front");
            points.push([p.x as f32, p.y as f32, p.z as f32]);
            obs_ref.push((100 + i, [px.x, px.y]));
        }
        let t_ir = Se3::exp(&Vector6::new(0.02, -0.01, -0.3, 0.004, 0.01, -0.002));
        let observations = points
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let q = t_ir.transform_point(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
                let px = k.project(&q).expect("in front");
                (100 + i as u64 + base, [px.x, px.y])
            })
            .collect();
        let start = TwoViewStart {
            reference_id: 0,
            frame_id: 3,
            t_kr: t_ir,
            pixels_ref: obs_ref.iter().map(|o| o.1).collect(),
            points_ref: points,
            confidences: vec![1.0; 60],
            median_parallax_deg: 2.0,
            scale_factor: 1.0,
            reference_observations: obs_ref,
        };
        (start, t_ir, observations)
    }

    #[test]
    fn initialisation_frames_are_localised_on_the_two_view_points() {
        for base in [0, 1 << 40] {
            let (start, t_ir, observations) = scene(base);
            // A reference that is not the origin: the frame's pose is T_ir T_cw_ref.
            let t_cw_ref = Se3::exp(&Vector6::new(1.0, 0.0, 2.0, 0.0, 0.1, 0.0));
            let points = TwoViewPoints::new(&start, &t_cw_ref, base);
            let pose = points.pose_of(&observations, &k(), 7).expect("a pose");
            let truth = t_ir * t_cw_ref;
            let err = (pose.inverse().translation - truth.inverse().translation).norm();
            let rot = (pose.rotation * truth.rotation.inverse())
                .angle()
                .to_degrees();
            assert!(err < 1e-3 && rot < 0.01, "{err} units, {rot} deg");
        }
    }

    #[test]
    fn initialisation_frames_with_too_few_or_inconsistent_tracks_get_no_pose() {
        let (start, _, observations) = scene(0);
        let points = TwoViewPoints::new(&start, &Se3::identity(), 0);
        // Too few points seen.
        assert!(points.pose_of(&observations[..11], &k(), 7).is_none());
        // Ids the start does not know.
        let foreign: Vec<_> = observations.iter().map(|&(id, p)| (id + 1000, p)).collect();
        assert!(points.pose_of(&foreign, &k(), 7).is_none());
        // Pixels scrambled: no pose agrees with half of them.
        let mut scrambled = observations.clone();
        let n = scrambled.len();
        for i in 0..n {
            scrambled[i].1 = observations[(i * 17 + 5) % n].1;
        }
        assert!(points.pose_of(&scrambled, &k(), 7).is_none());
    }
}
