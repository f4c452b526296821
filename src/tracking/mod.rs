//! Tracking: the pose of each new frame against the map.
//!
//! - [`tracker`]: the per-frame [`Tracker`] (front end, pose prior, refinement, gate, what the
//!   keyframe policy needs), with the map, rasterizer and pointmap source injected.
//! - [`prior`]: the PnP pose prior, its 3D points from the map's rendered depth (default) or the
//!   scaled pointmap.
//! - [`pair_scale`]: the [`PairScale`] through which the map's owner supplies the pointmap
//!   prior's scale per pair.
//! - [`motion`]: the constant-velocity motion model, the prior where PnP fails or is weak.
//! - [`photometric`]: refinement of a pose prior by minimising the masked photometric error of
//!   the map's render (Adam, as the paper, or Levenberg-Marquardt on the rasterizer's normal
//!   equations), coarse to fine.
//! - [`diagnostics`]: what each frame's pose rests on (prior, PnP support, gate), copied for
//!   the per-frame diagnostics of a run.
//! - [`gate`]: the "do no harm" gate that accepts a refined pose only when it lowers the cost
//!   and stays in a trust region around its prior, and the per-frame [`TrackingState`].
//! - [`keyframe_policy`]: whether the frame becomes a keyframe (covisibility and translation
//!   against the median rendered depth), as a pure function of what the tracker measured.
//! - `stage`: the tracking stage as the system runs it: the one owner of the pointmap source,
//!   the tracker once a map exists, and the renders the keyframe policy needs.
//! - `external`: frames whose pose the caller gives: their pairs for track observations, the
//!   keyframe policy's inputs at the given pose, the partner of a keyframe's dense points.

pub mod diagnostics;
pub(crate) mod external;
pub mod gate;
pub mod keyframe_policy;
pub mod motion;
pub mod pair_scale;
pub mod photometric;
pub mod prior;
pub(crate) mod stage;
pub mod tracker;

pub use diagnostics::{FrameDiagnostics, FramePath};
pub use gate::TrackingState;
#[cfg(test)]
use gate::{GateConfig, GateReason, gate};
pub use pair_scale::{FixedScale, PairScale};
pub use photometric::PhotometricConfig;
#[cfg(test)]
use photometric::{RefineResult, refine, refine_until};
pub use prior::PriorConfig;
pub use tracker::{PriorMode, PriorSource, Tracker, TrackerConfig};

#[cfg(test)]
mod tests;
