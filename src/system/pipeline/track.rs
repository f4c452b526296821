//! The *Tracking* state: the tracking stage tracks the frame against the latest snapshot; the
//! keyframe policy decides on what it measured; a keyframe gets its dense points from the
//! tracking stage (dense sources only) and goes to the mapper, whose refined pose of it becomes
//! the tracker's frame `k-1`.

use crate::error::Result;
use crate::mapping::DenseCandidates;
use crate::tracking::{FrameDiagnostics, PriorSource};

use super::super::config::PriorMode;
use super::super::types::{FrameState, Stage};
use super::{Buffered, FrameInput, Pipeline, PoseUpdate};
use super::{pointmap_scale, state_of};

impl Pipeline {
    pub(super) fn track_step(&mut self, input: FrameInput) -> Result<Vec<PoseUpdate>> {
        let id = input.frame_id;
        let held_out = input.held_out;
        self.enter(Stage::Refine);
        let out = self.tracking.track(
            &input.tracking,
            id,
            input.timestamp,
            &self.snapshot,
            self.raster.as_mut(),
            pointmap_scale(&self.config, &mut self.pair_scale),
        )?;
        self.enter(Stage::KeyframeDecision);
        self.last_diagnostics.push(FrameDiagnostics::tracked(&out));
        self.clock.split_track(&out.timings);
        self.timings.frontend_ms = out.timings.front_end_s * 1e3;
        self.timings.prior_ms = (out.timings.prior_render_s + out.timings.pnp_s) * 1e3;
        self.timings.refine_ms = out.timings.refine_s * 1e3;
        if out.refine.budget_exhausted {
            self.budget_exhausted_frames += 1;
        }
        if out.prior_source == PriorSource::PointmapPnp {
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
            && !held_out
            && self.wants_keyframe(&out.t_cw, &out.touched, out.median_depth);
        let previous_held_out = std::mem::replace(&mut self.last_held_out, held_out.then_some(id));
        if !is_kf {
            return Ok(vec![PoseUpdate {
                frame_id: id,
                t_cw: out.t_cw,
                state: Some(state),
                is_keyframe: false,
            }]);
        }
        self.enter(Stage::Insertion);
        let mut kf = self.keyframe_of(&buffered, out.t_cw, out.refine.exposure);
        self.enter(Stage::FrontEnd);
        kf.dense = self
            .tracking
            .tracked_keyframe_dense(id, &buffered.input.tracking, previous_held_out)
            .map(|points| DenseCandidates {
                points,
                intrinsics: self.k_track,
            });
        let mut updates = self.map_keyframe(kf)?;
        let t_cw = updates
            .iter()
            .find(|u| u.frame_id == id)
            .map(|u| u.t_cw)
            .unwrap_or(out.t_cw);
        if let Some(tracker) = self.tracking.tracker_mut() {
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
}
