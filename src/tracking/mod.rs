//! Tracking: the pose of each new frame against the map.
//!
//! - [`photometric`]: refinement of a pose prior by minimising the masked photometric error of
//!   the map's render (Adam, as the paper, or Levenberg-Marquardt on the rasterizer's normal
//!   equations), coarse to fine.
//! - [`gate`]: the "do no harm" gate that accepts a refined pose only when it lowers the cost
//!   and stays in a trust region around its prior, and the per-frame [`TrackingState`].

pub mod gate;
pub mod photometric;

pub use gate::{GateConfig, GateDecision, GateReason, TrackingState, gate};
pub use photometric::{
    AdamConfig, ExposureMode, LevelReport, LmConfig, PhotometricConfig, RefineResult, Solver,
    refine,
};

#[cfg(test)]
mod tests;
