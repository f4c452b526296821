//! Tracking: the pose of each new frame against the map.
//!
//! - [`photometric`]: refinement of a pose prior by minimising the masked photometric error of
//!   the map's render (Adam, as the paper, or Levenberg-Marquardt on the rasterizer's normal
//!   equations), coarse to fine.
//! - [`gate`]: the "do no harm" gate that accepts a refined pose only when it lowers the cost
//!   and stays in a trust region around its prior, and the per-frame [`TrackingState`].
//! - [`keyframe_policy`]: whether the frame becomes a keyframe (covisibility and translation
//!   against the median rendered depth), as a pure function of what the tracker measured.

pub mod gate;
pub mod keyframe_policy;
pub mod photometric;

pub use gate::{GateConfig, GateDecision, GateReason, TrackingState, gate};
pub use keyframe_policy::{
    KeyframeDecision, KeyframeInputs, KeyframePolicyConfig, KeyframeReason, decide_keyframe,
};
pub use photometric::{
    AdamConfig, ExposureMode, LevelReport, LmConfig, PhotometricConfig, RefineResult, Solver,
    refine,
};

#[cfg(test)]
mod tests;
