//! [`Slam`]: the library's front door. It validates every input before touching any state (a
//! refused frame leaves the instance exactly as it was), converts and prepares frames, runs the
//! pipeline and keeps the trajectory.
//!
//! Threading: a `Slam` is `Send`, not shared: one caller thread pushes frames (tracking runs in
//! it); in asynchronous mode the mapper runs on a thread of its own and publishes map snapshots
//! (`Arc<GaussianMap>`) that tracking and [`Slam::render`] read without holding a lock.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use crate::Timestamp;
use crate::error::{Error, Result};
use crate::gaussians::GaussianMap;
use crate::geometry::{Intrinsics, Se3};
use crate::imgproc::pixels::downsample_mask_min;
use crate::imgproc::{FrameConfig, FramePreparer, ImageF32, ImageView, WorkingSize};
use crate::mapping::ba::ColourRefinementReport;
use crate::render::{Camera, RenderCounters};

use super::config::{MAX_CAMERA_PIXELS, MAX_CAMERA_SIDE, SlamConfig};
use super::pipeline::{FrameInput, Pipeline, PoseUpdate};
use super::types::{
    FrameResult, FrameState, KeyframeInfo, RenderedView, SlamStatus, StageBreakdown, TimestampGaps,
};

/// One RGB-only Gaussian-splatting SLAM instance for one camera.
pub struct Slam {
    config: SlamConfig,
    native: Intrinsics,
    track_preparer: FramePreparer,
    map_preparer: FramePreparer,
    pool: Option<rayon::ThreadPool>,
    /// Every frame's result; a loaded session's frames first ([`super::session`]).
    pub(super) trajectory: Vec<FrameResult>,
    pub(super) pipeline: Pipeline,
    /// The number of frames a loaded session brought (`None` for a new instance).
    pub(super) resumed_frames: Option<usize>,
    /// The id of the frame that followed the last [`Slam::set_initial_pose`].
    pub(super) placed_frame: Option<u64>,
    rejected_frames: u64,
    timestamp_gaps: TimestampGaps,
    prepare_ms: f64,
    last_refinement: Option<ColourRefinementReport>,
}

impl std::fmt::Debug for Slam {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Slam")
            .field("frames", &self.trajectory.len())
            .field("native", &self.native)
            .finish_non_exhaustive()
    }
}

impl Slam {
    /// A SLAM instance for `config` (validated here; errors name the field).
    pub fn new(config: SlamConfig) -> Result<Self> {
        config.validate()?;
        let native = config.intrinsics()?;
        let distortion = config.distortion();
        let track_cfg = FrameConfig {
            working_size: WorkingSize::Scale(config.frame.tracking_scale),
            pyramid_levels: config.frame.pyramid_levels,
            ..FrameConfig::default()
        };
        let map_cfg = FrameConfig {
            working_size: WorkingSize::Scale(config.frame.mapping_scale),
            pyramid_levels: 1,
            ..FrameConfig::default()
        };
        let track_preparer = FramePreparer::new(&native, distortion.as_ref(), &track_cfg)
            .map_err(|e| Error::invalid("config frame (tracking resolution)", e.to_string()))?;
        let map_preparer = FramePreparer::new(&native, distortion.as_ref(), &map_cfg)
            .map_err(|e| Error::invalid("config frame (mapping resolution)", e.to_string()))?;
        let pool = if config.runtime.threads > 0 {
            Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(config.runtime.threads)
                    .build()
                    .map_err(|e| Error::invalid("config runtime.threads", e.to_string()))?,
            )
        } else {
            None
        };
        let pipeline = Pipeline::new(
            &config,
            *track_preparer.native_intrinsics(),
            map_preparer.level_intrinsics()[0],
            track_preparer.level_intrinsics()[0],
        )?;
        tracing::info!(
            width = native.width,
            height = native.height,
            tracking = ?track_preparer.level_intrinsics()[0],
            mapping = ?map_preparer.level_intrinsics()[0],
            "slam instance created"
        );
        Ok(Self {
            config,
            native,
            track_preparer,
            map_preparer,
            pool,
            trajectory: Vec::new(),
            pipeline,
            resumed_frames: None,
            placed_frame: None,
            rejected_frames: 0,
            timestamp_gaps: TimestampGaps::default(),
            prepare_ms: 0.0,
            last_refinement: None,
        })
    }

    /// The configuration this instance runs with.
    pub fn config(&self) -> &SlamConfig {
        &self.config
    }

    /// The camera's native intrinsics (the size every pushed frame must have).
    pub fn native_intrinsics(&self) -> &Intrinsics {
        &self.native
    }

    /// Tracks one frame. `mask` (optional, gray8, native size) marks pixels to ignore with 0
    /// (ego-vehicle hood, dynamic objects); tracking and mapping honour it.
    ///
    /// # Errors
    /// A frame of the wrong size or layout, a timestamp not after the previous frame's, a mask of
    /// the wrong size or format, an all-black or saturated frame: the frame is refused and the
    /// instance is unchanged (the next good frame tracks as if this one never came).
    pub fn push_frame(
        &mut self,
        image: &ImageView<'_>,
        timestamp: Timestamp,
        mask: Option<&ImageView<'_>>,
    ) -> Result<FrameResult> {
        let input = match self.prepare_input(image, timestamp, mask) {
            Ok(i) => i,
            Err(e) => {
                self.rejected_frames += 1;
                tracing::warn!(error = %e, "frame refused");
                return Err(e);
            }
        };
        self.run_pipeline(input, None)
    }

    /// Maps a frame at an externally known vehicle pose `t_w_vehicle` (GNSS/INS) instead of
    /// tracking it; the camera pose is `t_w_vehicle * T_vc` with the config's extrinsic. External
    /// poses fix the map's units to metres.
    pub fn push_frame_with_pose(
        &mut self,
        image: &ImageView<'_>,
        timestamp: Timestamp,
        t_w_vehicle: &Se3,
        mask: Option<&ImageView<'_>>,
    ) -> Result<FrameResult> {
        let finite = t_w_vehicle.translation.iter().all(|v| v.is_finite())
            && t_w_vehicle.rotation.matrix().iter().all(|v| v.is_finite());
        if !finite {
            self.rejected_frames += 1;
            return Err(Error::invalid("external pose t_w_vehicle", "not finite"));
        }
        let input = match self.prepare_input(image, timestamp, mask) {
            Ok(i) => i,
            Err(e) => {
                self.rejected_frames += 1;
                tracing::warn!(error = %e, "frame refused");
                return Err(e);
            }
        };
        let t_wc = *t_w_vehicle * self.t_vehicle_camera();
        self.run_pipeline(input, Some(t_wc.inverse()))
    }

    /// Tracks a frame held out from mapping: an evaluation frame whose image the map must
    /// never see. It is tracked (or placed at `t_w_vehicle`, an external vehicle pose, in an
    /// instance fed external poses) and its pose reported like any other; it never becomes a
    /// keyframe, so it is never bundle-adjusted, never inserts Gaussians and never enters the
    /// colour refinement, and a keyframe that follows it takes no dense points from their pair.
    /// The front end's feature tracks do run through it, as through every tracked frame.
    ///
    /// # Errors
    /// [`Error::InvalidState`] before the map exists (the frames that start it are mapped, so
    /// initialisation cannot hold one out); otherwise as [`Slam::push_frame`] and
    /// [`Slam::push_frame_with_pose`].
    pub fn push_held_out_frame(
        &mut self,
        image: &ImageView<'_>,
        timestamp: Timestamp,
        t_w_vehicle: Option<&Se3>,
        mask: Option<&ImageView<'_>>,
    ) -> Result<FrameResult> {
        if !self.pipeline.has_map() {
            self.rejected_frames += 1;
            return Err(Error::InvalidState(
                "a held-out frame needs a map: the frames that initialise it are all mapped".into(),
            ));
        }
        if let Some(t) = t_w_vehicle {
            let finite = t.translation.iter().all(|v| v.is_finite())
                && t.rotation.matrix().iter().all(|v| v.is_finite());
            if !finite {
                self.rejected_frames += 1;
                return Err(Error::invalid("external pose t_w_vehicle", "not finite"));
            }
        }
        let mut input = match self.prepare_input(image, timestamp, mask) {
            Ok(i) => i,
            Err(e) => {
                self.rejected_frames += 1;
                tracing::warn!(error = %e, "frame refused");
                return Err(e);
            }
        };
        input.held_out = true;
        let external = t_w_vehicle.map(|t| (*t * self.t_vehicle_camera()).inverse());
        self.run_pipeline(input, external)
    }

    /// Counts the interval before accepted frame `frame_id` as a gap when it is longer than
    /// `tracking.gap_s`.
    fn note_gap(&mut self, frame_id: u64, timestamp: Timestamp) {
        let Some(before) = frame_id
            .checked_sub(1)
            .and_then(|i| self.trajectory.get(i as usize))
        else {
            return;
        };
        let dt = (timestamp.nanos() - before.timestamp.nanos()) as f64 * 1e-9;
        if dt > self.config.tracking.gap_s {
            let g = &mut self.timestamp_gaps;
            g.count += 1;
            g.longest_s = g.longest_s.max(dt);
            g.last_frame_id = Some(frame_id);
            tracing::warn!(
                frame = frame_id,
                gap_s = dt,
                "no frame for {dt:.2} s: the motion model bridges the gap"
            );
        }
    }

    fn t_vehicle_camera(&self) -> Se3 {
        self.config
            .camera
            .t_vehicle_camera
            .and_then(|t| Se3::from_matrix(&nalgebra::Matrix4::from_row_slice(&t)).ok())
            .unwrap_or_else(Se3::identity)
    }

    /// Validation and preparation: everything that can refuse a frame, before any state changes.
    fn prepare_input(
        &mut self,
        image: &ImageView<'_>,
        timestamp: Timestamp,
        mask: Option<&ImageView<'_>>,
    ) -> Result<FrameInput> {
        let start = Instant::now();
        if (image.width, image.height) != (self.native.width, self.native.height) {
            return Err(Error::size_mismatch(
                "frame",
                format!("{}x{}", self.native.width, self.native.height),
                format!("{}x{}", image.width, image.height),
            ));
        }
        if let Some(last) = self.trajectory.last()
            && timestamp <= last.timestamp
        {
            return Err(Error::invalid(
                "frame timestamp",
                format!(
                    "{} ns is not after the previous frame's {} ns",
                    timestamp.nanos(),
                    last.timestamp.nanos()
                ),
            ));
        }
        let rgb = image.to_rgb_f32()?;
        check_exposure(&rgb)?;
        let mask_native = match mask {
            Some(m) => {
                if (m.width, m.height) != (self.native.width, self.native.height) {
                    return Err(Error::size_mismatch(
                        "frame mask",
                        format!("{}x{}", self.native.width, self.native.height),
                        format!("{}x{}", m.width, m.height),
                    ));
                }
                Some(m.to_mask_f32()?)
            }
            None => None,
        };
        let (tp, mp) = (&self.track_preparer, &self.map_preparer);
        let prepare = || -> Result<_> {
            let t = tp.prepare_image(rgb.clone())?;
            let m = mp.prepare_image(rgb)?;
            Ok((t, m))
        };
        let (tracking, mapping) = install(self.pool.as_ref(), prepare)?;
        let (mut tracking, mut mapping) = (tracking, mapping);
        let map_mask = match &mask_native {
            Some(m) => {
                let k = *tracking.intrinsics();
                tracking.restrict_to(&downsample_mask_min(
                    m,
                    k.width as usize,
                    k.height as usize,
                )?)?;
                let k = *mapping.intrinsics();
                let mm = downsample_mask_min(m, k.width as usize, k.height as usize)?;
                mapping.restrict_to(&mm)?;
                Some(mm)
            }
            None => None,
        };
        self.prepare_ms = start.elapsed().as_secs_f64() * 1e3;
        Ok(FrameInput {
            received: start,
            frame_id: self.trajectory.len() as u64,
            timestamp,
            tracking,
            mapping,
            map_mask,
            held_out: false,
        })
    }

    fn run_pipeline(
        &mut self,
        input: FrameInput,
        external_t_cw: Option<Se3>,
    ) -> Result<FrameResult> {
        let frame_id = input.frame_id;
        let timestamp = input.timestamp;
        // The new frame's record exists before the pipeline runs so that initialisation can
        // revise it together with its predecessors.
        self.trajectory.push(FrameResult {
            frame_id,
            timestamp,
            t_wc: Se3::identity(),
            state: FrameState::Initializing,
            is_keyframe: false,
            metric: self.pipeline.metric(),
        });
        let updates = self.in_pool(|p| p.process(input, external_t_cw));
        let updates = match updates {
            Ok(u) => u,
            Err(e) => {
                self.pipeline.end_frame();
                // The pipeline refuses atomically: drop the provisional record.
                self.trajectory.pop();
                self.follow_gauge();
                self.rejected_frames += 1;
                return Err(e);
            }
        };
        self.follow_gauge();
        self.apply(&updates);
        self.note_gap(frame_id, timestamp);
        self.pipeline.end_frame();
        self.trajectory
            .last()
            .copied()
            .ok_or_else(|| Error::InvalidState("trajectory empty after a frame".into()))
    }

    /// Moves every recorded pose into the gauge the pipeline moved the map to (the metric scale
    /// from the camera height): the updates that follow are in it.
    fn follow_gauge(&mut self) {
        let Some(gauge) = self.pipeline.take_gauge() else {
            return;
        };
        for r in &mut self.trajectory {
            r.t_wc = gauge.t_wc(&r.t_wc);
            r.metric = true;
        }
    }

    fn apply(&mut self, updates: &[PoseUpdate]) {
        let metric = self.pipeline.metric();
        for u in updates {
            if let Some(r) = self.trajectory.get_mut(u.frame_id as usize) {
                r.t_wc = u.t_cw.inverse();
                if let Some(state) = u.state {
                    r.state = state;
                }
                r.is_keyframe |= u.is_keyframe;
                r.metric = metric;
            }
        }
    }

    /// The result of frame `frame_id` as it stands now (mapping and initialisation may have
    /// revised it since it was pushed), or `None` for an unknown id.
    pub fn pose(&self, frame_id: u64) -> Option<FrameResult> {
        self.trajectory.get(frame_id as usize).copied()
    }

    /// The latest frame's result.
    pub fn latest(&self) -> Option<FrameResult> {
        self.trajectory.last().copied()
    }

    /// Every frame's current result, in push order.
    pub fn trajectory(&self) -> &[FrameResult] {
        &self.trajectory
    }

    /// The keyframes with their current poses.
    pub fn keyframes(&self) -> Vec<KeyframeInfo> {
        self.pipeline.keyframes()
    }

    /// The latest map snapshot.
    pub fn map(&self) -> Arc<GaussianMap> {
        self.pipeline.map_snapshot()
    }

    /// Renders the latest map snapshot from `t_wc` with `intrinsics` (which carry the size).
    pub fn render(&mut self, t_wc: &Se3, intrinsics: &Intrinsics) -> Result<RenderedView> {
        let camera = Camera::new(t_wc.inverse(), *intrinsics);
        camera.validate()?;
        check_render_size(intrinsics)?;
        self.require_map("render")?;
        let map = self.pipeline.map_snapshot();
        let options = self.pipeline.render_options();
        let out = self.in_pool(|p| p.render(&map, &camera, &options))?;
        let mut depth = out.depth.clone();
        for (d, &a) in depth.data_mut().iter_mut().zip(out.opacity.data()) {
            *d = if a > 1e-3 { *d / a } else { 0.0 };
        }
        Ok(RenderedView {
            color: out.color,
            depth,
            opacity: out.opacity,
        })
    }

    /// Runs `f` in the configured thread pool (the CPU rasterizer's workers), if there is one.
    pub(super) fn in_pool<R: Send>(&mut self, f: impl FnOnce(&mut Pipeline) -> R + Send) -> R {
        let pipeline = &mut self.pipeline;
        install(self.pool.as_ref(), || f(pipeline))
    }

    /// Writes the latest map snapshot as a 3DGS PLY.
    pub fn export_map(&self, path: &Path) -> Result<()> {
        self.require_map("export the map")?;
        crate::gaussians::ply::save_ply(&self.pipeline.map_snapshot(), path)
    }

    /// [`Error::InvalidState`] before the map exists: no frame has initialised it yet (the first
    /// frames are buffered until two views start the map) and no session was loaded.
    fn require_map(&self, what: &str) -> Result<()> {
        if self.pipeline.has_map() {
            return Ok(());
        }
        Err(Error::InvalidState(format!(
            "cannot {what}: there is no map yet ({} frames pushed, initialisation not done, no \
             session loaded)",
            self.trajectory.len()
        )))
    }

    /// Waits until the mapper has processed every keyframe handed to it (a no-op when mapping
    /// runs inline). Call before reading final results of an asynchronous run.
    ///
    /// Then the final colour refinement (`mapping.final_refinement_*`) optimises the map against
    /// every stored keyframe with all poses held, within its time budget
    /// ([`Slam::last_refinement`] reports it); it runs again only after new keyframes.
    pub fn finish(&mut self) -> Result<()> {
        self.wait_for_mapping()?;
        self.refine_colours()
    }

    /// Waits until the mapper has processed every keyframe handed to it, without the final
    /// colour refinement (a save in the middle of a drive: [`Slam::save_session`]).
    pub fn wait_for_mapping(&mut self) -> Result<()> {
        let updates = self.pipeline.finish()?;
        self.follow_gauge();
        self.apply(&updates);
        Ok(())
    }

    fn refine_colours(&mut self) -> Result<()> {
        if let Some(report) = self.pipeline.refine_colours()? {
            self.last_refinement = Some(report);
        }
        Ok(())
    }

    /// The latest final colour refinement's report (`None` before one ran).
    pub fn last_refinement(&self) -> Option<ColourRefinementReport> {
        self.last_refinement
    }

    /// [`Slam::finish`] for a process that must stop in time: after `patience`, the keyframe
    /// being mapped has its bundle adjustment cut short at its next iteration (kept, with the
    /// pose and map its iterations so far gave it; logged). Returns whether it was cut. The final
    /// colour refinement follows, within its own budget (`mapping.final_refinement_max_s`).
    pub fn finish_within(&mut self, patience: std::time::Duration) -> Result<bool> {
        let (updates, cut) = self.pipeline.finish_within(patience)?;
        self.follow_gauge();
        self.apply(&updates);
        if cut {
            tracing::warn!(
                patience_s = patience.as_secs_f64(),
                "mapping cut short to stop in time: the last keyframe is less refined"
            );
        }
        self.refine_colours()?;
        Ok(cut)
    }

    /// The intrinsics of the mapping resolution (keyframe images, evaluation renders).
    pub fn mapping_intrinsics(&self) -> Intrinsics {
        self.map_preparer.level_intrinsics()[0]
    }

    /// The intrinsics of the tracking resolution (pyramid level 0).
    pub fn tracking_intrinsics(&self) -> Intrinsics {
        self.track_preparer.level_intrinsics()[0]
    }

    /// `image` as the mapper sees it (undistorted, at the mapping resolution, planar RGB): the
    /// reference a render from [`Slam::mapping_intrinsics`] is compared with.
    pub fn observed_at_mapping_resolution(&self, image: &ImageView<'_>) -> Result<ImageF32> {
        let rgb = image.to_rgb_f32()?;
        Ok(self.map_preparer.prepare_image(rgb)?.color().clone())
    }

    /// Where the last frame's time went (from the start of its preparation to the end of
    /// the pipeline).
    pub(crate) fn last_frame_stages(&self) -> StageBreakdown {
        self.pipeline.last_stages()
    }

    /// What the poses of the last push rest on: the pushed frame's diagnostics, and at the
    /// map's start those of the buffered frames it posed (the tracking layer's
    /// [`FrameDiagnostics`](crate::tracking::FrameDiagnostics)).
    pub(crate) fn last_frame_diagnostics(&self) -> &[crate::tracking::FrameDiagnostics] {
        self.pipeline.last_diagnostics()
    }

    /// Mapper steps collected after the last frame (by [`Slam::finish`]), taken.
    pub(crate) fn take_late_stages(&mut self) -> StageBreakdown {
        self.pipeline.take_late_stages()
    }

    /// What the tracking and the mapping rasterizers have rendered (`None` when either does
    /// not count), and the tracking backend's name and kernel.
    pub(crate) fn render_counters(&self) -> (Option<RenderCounters>, (&'static str, &'static str)) {
        (
            self.pipeline.render_counters(),
            self.pipeline.backend_name(),
        )
    }

    /// BA iterations and the forward renders of the BA calls over the run.
    pub(crate) fn mapping_counts(&self) -> (u64, u64) {
        self.pipeline.mapping_counts()
    }

    /// Counters, latencies and the mapper's state.
    pub fn status(&self) -> SlamStatus {
        let mut s = self.pipeline.status();
        s.frames = self.trajectory.len() as u64;
        s.rejected_frames = self.rejected_frames;
        s.timestamp_gaps = self.timestamp_gaps;
        s.timings.prepare_ms = self.prepare_ms;
        s
    }
}

/// Runs `f` in `pool` (the CPU rasterizer's workers) when there is one, else in this thread.
fn install<R: Send>(pool: Option<&rayon::ThreadPool>, f: impl FnOnce() -> R + Send) -> R {
    match pool {
        Some(pool) => pool.install(f),
        None => f(),
    }
}

/// A render's size within the camera limits ([`MAX_CAMERA_SIDE`], [`MAX_CAMERA_PIXELS`]): a
/// caller's huge size would otherwise end in an allocation failure, which aborts the process.
fn check_render_size(k: &Intrinsics) -> Result<()> {
    let pixels = u64::from(k.width) * u64::from(k.height);
    if k.width > MAX_CAMERA_SIDE || k.height > MAX_CAMERA_SIDE || pixels > MAX_CAMERA_PIXELS {
        return Err(Error::invalid(
            "render size",
            format!(
                "{}x{} exceeds the largest accepted ({MAX_CAMERA_SIDE} per side, \
                 {MAX_CAMERA_PIXELS} pixels)",
                k.width, k.height
            ),
        ));
    }
    Ok(())
}

/// Refuses frames that carry no image: all black, or saturated (nothing to track or map).
fn check_exposure(rgb: &ImageF32) -> Result<()> {
    let n = rgb.data().len().max(1) as f64;
    let (mut dark, mut bright) = (0usize, 0usize);
    for &v in rgb.data() {
        if v <= 2.0 / 255.0 {
            dark += 1;
        } else if v >= 253.0 / 255.0 {
            bright += 1;
        }
    }
    if dark as f64 / n > 0.995 {
        return Err(Error::invalid("frame", "all black (no image content)"));
    }
    if bright as f64 / n > 0.995 {
        return Err(Error::invalid("frame", "saturated (no image content)"));
    }
    Ok(())
}
