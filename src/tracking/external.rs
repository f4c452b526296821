//! Frames whose pose the caller gives (external localisation) instead of the tracker: they are
//! not tracked, but the keyframe policy and the mapper need what tracking would have measured.
//!
//! - Track observations: the frame is paired with the previous external frame by the pointmap
//!   source, so the source's tracks go on through the sequence as they do when tracking.
//! - The keyframe policy's inputs at the given pose: the map rendered there gives the touched
//!   counts and the median rendered depth, with the tracker's opacity threshold
//!   ([`super::TrackerConfig::median_depth_min_opacity`]).
//! - A keyframe's dense points: its pair with the external frame before it.
//!
//! [`ExternalFrames`] keeps the last two external frames; [`super::stage::TrackingStage`] runs the
//! source and the rasterizer on them.

use crate::Timestamp;
use crate::geometry::Se3;
use crate::imgproc::ImageF32;

/// The last frame as tracking continues from it (and a session saves it).
#[derive(Debug, Clone)]
pub(crate) struct SavedFrame {
    pub frame_id: u64,
    pub timestamp: Timestamp,
    pub t_cw: Se3,
    /// At the tracking resolution (pyramid level 0).
    pub image: ImageF32,
}

/// The last two externally posed frames (module docs).
#[derive(Debug, Clone, Default)]
pub(crate) struct ExternalFrames {
    /// The newest external frame: the next one is paired with it.
    pub(super) previous: Option<SavedFrame>,
    /// The external frame before `previous`: `previous`'s partner for dense points.
    pub(super) partner: Option<SavedFrame>,
    /// Opacity above which a pixel enters the median rendered depth (the tracker's
    /// [`super::TrackerConfig::median_depth_min_opacity`]).
    pub(super) median_depth_min_opacity: f32,
}

impl ExternalFrames {
    /// Continues after `last` (the map's newest external frame, or a saved session's last
    /// frame), with the tracker's median-depth opacity threshold.
    pub fn start(last: SavedFrame, median_depth_min_opacity: f32) -> Self {
        Self {
            previous: Some(last),
            partner: None,
            median_depth_min_opacity,
        }
    }

    /// The newest external frame.
    pub fn previous(&self) -> Option<&SavedFrame> {
        self.previous.as_ref()
    }

    /// Makes `frame` the newest external frame; the one before becomes its partner.
    pub(super) fn push(&mut self, frame: SavedFrame) {
        self.partner = self.previous.replace(frame);
    }
}
