//! Frames with external poses (`push_frame_with_pose`) after the map exists: not tracked; the
//! tracking stage pairs each with the previous external frame (track observations) and renders
//! the map at the given pose for the keyframe policy; a keyframe goes to the mapper with its pose
//! fixed.

use crate::error::Result;
use crate::exposure::Exposure;
use crate::geometry::Se3;
use crate::mapping::DenseCandidates;
use crate::tracking::{FrameDiagnostics, FramePath};

use super::super::types::{FrameState, Stage};
use super::{Buffered, FrameInput, Pipeline, PoseUpdate};

impl Pipeline {
    pub(super) fn external_step(
        &mut self,
        input: FrameInput,
        t_cw: Se3,
    ) -> Result<Vec<PoseUpdate>> {
        let id = input.frame_id;
        let held_out = input.held_out;
        self.last_diagnostics
            .push(FrameDiagnostics::untracked(id, FramePath::External));
        self.enter(Stage::FrontEnd);
        let observations = self
            .tracking
            .observe_external(id, &input.tracking, input.timestamp, t_cw)?
            .map(|pair| self.observations_b(&pair))
            .unwrap_or_default();
        self.frames_since_keyframe += 1;
        self.enter(Stage::KeyframeDecision);
        let options = self.render_options();
        let view =
            self.tracking
                .external_view(&self.snapshot, &t_cw, &options, self.raster.as_mut())?;
        let buffered = Buffered {
            input,
            external_t_cw: Some(t_cw),
            observations,
        };
        let previous_held_out = std::mem::replace(&mut self.last_held_out, held_out.then_some(id));
        if held_out || !self.wants_keyframe(&t_cw, &view.touched, view.median_depth) {
            return Ok(vec![PoseUpdate {
                frame_id: id,
                t_cw,
                state: Some(FrameState::External),
                is_keyframe: false,
            }]);
        }
        self.enter(Stage::Insertion);
        let mut kf = self.keyframe_of(&buffered, t_cw, Exposure::IDENTITY);
        self.enter(Stage::FrontEnd);
        kf.dense = self
            .tracking
            .external_keyframe_dense(id, &buffered.input.tracking, previous_held_out)
            .map(|points| DenseCandidates {
                points,
                intrinsics: self.k_track,
            });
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
}
