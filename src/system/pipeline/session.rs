//! Sessions: what a saved session keeps of the pipeline ([`Pipeline::session_state`]), a fresh
//! pipeline put into the *Tracking* state of a saved one ([`Pipeline::restore`]), the mapper read
//! where it lives, and the tracker placed at a caller's initial pose.

use crate::error::{Error, Result};
use crate::geometry::Se3;
use crate::mapping::mapper::{Mapper, MapperState};
use crate::tracking::Tracker;

use super::super::backend::make_rasterizer;
use super::super::mapper_thread::MapperHandle;
use super::{LastKeyframe, Pipeline, PipelineState, SavedFrame};

impl Pipeline {
    /// What a session saves of the pipeline; `InvalidState` before the map exists. The saved
    /// track-id base is the current one: the session raises it above the saved observations.
    /// `before_last` is left to the caller (it comes from the trajectory).
    pub(crate) fn session_state(&self) -> Result<PipelineState> {
        let (Some(scale), Some(last_keyframe)) = (self.scale, self.last_keyframe.as_ref()) else {
            return Err(Error::InvalidState(
                "there is no map yet (the instance is still initialising): nothing to resume"
                    .into(),
            ));
        };
        // The newer of the tracker's last frame and the last external one (both exist when a
        // map made from external poses was tracked against in localisation-only mode).
        let tracked = self
            .tracking
            .tracker()
            .and_then(|t| t.previous_frame())
            .map(|t| SavedFrame {
                frame_id: t.id,
                timestamp: t.timestamp,
                t_cw: t.t_cw,
                image: t.image.clone(),
            });
        let last_frame = match (tracked, self.tracking.previous_external()) {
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
    pub(crate) fn with_mapper<R: Send + 'static>(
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
    pub(crate) fn restore(&mut self, state: PipelineState, mapper: MapperState) -> Result<()> {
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
        let mapper_config = self.config.mapper_config(&scale, state.external)?;
        let (raster, _) = make_rasterizer(self.config.runtime.backend)?;
        let mapper = Mapper::restore(mapper_config, scale, raster, mapper)?;
        let snapshot = mapper.snapshot();
        let background = mapper.background();
        let keyframes = mapper.keyframes();
        self.store_footprint = mapper.store_footprint();
        let handle = MapperHandle::restored(mapper, self.config.runtime.async_mapping)?;
        let tracker_config = self.config.tracker_config(&scale)?;
        let median_depth_min_opacity = tracker_config.median_depth_min_opacity;
        let mut tracker = Tracker::new(tracker_config)?;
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
        self.start_metric_scale(state.external, state.metric)?;
        self.external_mode = Some(state.external);
        self.frames_since_keyframe = state.frames_since_keyframe;
        self.keyframes_mapped = state.keyframes_mapped;
        self.track_id_base = state.track_id_base;
        if state.external {
            self.tracking.start_external(last, median_depth_min_opacity);
        }
        self.tracking.set_tracker(tracker);
        self.mapper = Some(handle);
        self.refresh_keyframes(&keyframes);
        self.last_keyframe = Some(LastKeyframe {
            t_cw: state.last_keyframe_t_cw,
            touched: self.touched_at(&state.last_keyframe_t_cw)?,
        });
        Ok(())
    }

    /// Places the tracker at `t_cw` for the next frame ([`Tracker::place`]).
    pub(crate) fn set_initial_pose(&mut self, t_cw: Se3) -> Result<()> {
        if self.external_mode == Some(true) && !self.config.mapping.localisation_only {
            return Err(Error::InvalidState(
                "this map was made from external poses, which new frames must carry too; \
                 an initial pose is for tracking (set mapping.localisation_only)"
                    .into(),
            ));
        }
        self.tracking
            .tracker_mut()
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
}
