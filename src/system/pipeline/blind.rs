//! A frame with nothing to track on (masked out, or black, nearly everywhere): it comes back
//! *lost* at the motion model's prediction and touches no stage, so no pose is made from
//! nothing, no keyframe from it, and the next frame pairs with the last one that had pixels.

use crate::error::Result;
use crate::geometry::Se3;
use crate::tracking::{FrameDiagnostics, FramePath};

use super::super::types::FrameState;
use super::{FrameInput, Pipeline, PoseUpdate};

/// Below this fraction of usable pixels (of the tracking image) a frame is blind: photometric
/// refinement would fit a pose to a handful of pixels, and the front end would pair pixels the
/// caller asked to ignore.
pub(crate) const MIN_USABLE_FRACTION: f64 = 0.01;

impl Pipeline {
    /// Whether `input` has too few usable pixels to be tracked ([`MIN_USABLE_FRACTION`]).
    pub(super) fn is_blind(input: &FrameInput) -> bool {
        input.tracking.usable_fraction() < MIN_USABLE_FRACTION
    }

    /// The blind frame `input`'s update: *lost* at the tracker's prediction for its timestamp
    /// (before the map exists: the provisional identity every initialising frame has).
    pub(super) fn blind_step(&mut self, input: &FrameInput) -> Result<Vec<PoseUpdate>> {
        let predicted = match self.tracking.tracker() {
            Some(t) => t.predicted_pose(input.timestamp)?,
            None => None,
        };
        tracing::warn!(
            frame = input.frame_id,
            usable_fraction = input.tracking.usable_fraction(),
            "frame has too few usable pixels (mask, black areas): lost, not tracked"
        );
        self.last_diagnostics.push(FrameDiagnostics::untracked(
            input.frame_id,
            FramePath::Blind,
        ));
        Ok(vec![PoseUpdate {
            frame_id: input.frame_id,
            t_cw: predicted.unwrap_or_else(Se3::identity),
            state: Some(FrameState::Lost),
            is_keyframe: false,
        }])
    }
}
