//! What [`super::Tracker::track`] reports about one frame: the pose and state, which prior the
//! refinement started from and why, per-stage wall times, and what the keyframe policy needs
//! (touched counts, median rendered depth).

use crate::geometry::Se3;
use crate::pointmap::PairPointmap;
use crate::time::Timestamp;
use crate::tracking::gate::{GateDecision, TrackingState};
use crate::tracking::photometric::RefineResult;
use crate::tracking::prior::{LiftedPoints, MotionConsensus, PnpPrior};

/// Which prior a frame's refinement started from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PriorSource {
    /// PnP on points lifted with the map's rendered depth.
    MapPnp,
    /// PnP on the scaled pointmap.
    PointmapPnp,
    /// The constant-velocity motion model.
    ConstantVelocity,
    /// The previous pose (no velocity yet, or PnP failed with the fallback off).
    ConstantPosition,
}

impl PriorSource {
    /// Its name in the per-frame diagnostics (`map_pnp`, `pointmap_pnp`, `constant_velocity`,
    /// `constant_position`).
    pub fn name(self) -> &'static str {
        match self {
            Self::MapPnp => "map_pnp",
            Self::PointmapPnp => "pointmap_pnp",
            Self::ConstantVelocity => "constant_velocity",
            Self::ConstantPosition => "constant_position",
        }
    }
}

/// Wall time of each stage of one frame, seconds.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StageTimings {
    /// The pointmap source (0 in motion-only mode).
    pub front_end_s: f64,
    /// Rendering frame `k-1` for the map prior (0 when reused or not in map mode).
    pub prior_render_s: f64,
    /// Lifting and RANSAC-PnP.
    pub pnp_s: f64,
    /// The whole photometric refinement.
    pub refine_s: f64,
    /// Per pyramid level, coarsest first: `(level, seconds)`.
    pub refine_levels_s: Vec<(usize, f64)>,
    /// The final render (touched counts, median depth).
    pub final_render_s: f64,
    /// The whole call.
    pub total_s: f64,
}

/// Everything [`Tracker::track`](super::Tracker::track) found out about one frame.
#[derive(Debug, Clone)]
pub struct TrackOutput {
    /// The frame's id.
    pub frame_id: u64,
    /// The frame's time.
    pub timestamp: Timestamp,
    /// The tracked camera-from-world pose (the gate's choice).
    pub t_cw: Se3,
    /// The frame's tracking state (the gate's).
    pub state: TrackingState,
    /// Which prior the refinement started from.
    pub prior_source: PriorSource,
    /// That prior's pose.
    pub prior_t_cw: Se3,
    /// Frame `k-1`'s pose as the tracker held it for this frame: the origin of every step the
    /// diagnostics measure (before mapping revises it).
    pub previous_t_cw: Se3,
    /// The constant-velocity model's prediction for this frame, whether or not it became the
    /// prior (`None` before the model has two poses).
    pub predicted_t_cw: Option<Se3>,
    /// The PnP result when PnP ran and produced a pose (also when the motion model was preferred
    /// over a weak one).
    pub pnp: Option<PnpPrior>,
    /// Why PnP produced no pose, when it ran and failed.
    pub pnp_failure: Option<String>,
    /// The pointmap prior's scale for this pair (map units per pointmap unit; `None` outside
    /// [`PriorMode::Pointmap`](super::PriorMode::Pointmap) or when the [`PairScale`](crate::tracking::PairScale) had none).
    pub pointmap_scale: Option<f64>,
    /// How the motion model's prediction fared against a weak PnP prior (`None` unless both
    /// existed and the motion fallback is on).
    pub motion_consensus: Option<MotionConsensus>,
    /// The points lifted for PnP and why the others were dropped (`None` when PnP did not run).
    pub lifted: Option<LiftedPoints>,
    /// The front end's result (`None` in motion-only mode), for mapping and the scale mapper.
    pub pointmap: Option<PairPointmap>,
    /// The photometric refinement.
    pub refine: RefineResult,
    /// The gate's decision.
    pub gate: GateDecision,
    /// The weak PnP prior's refinement was rejected and the motion model's prediction, refined
    /// and gated as a second hypothesis, explained the frame better (`prior_source`, `refine`
    /// and `gate` are then its).
    pub second_hypothesis: bool,
    /// Per-stage wall times.
    pub timings: StageTimings,
    /// Per Gaussian of the map: pixels it touched in the final render (covisibility).
    pub touched: Vec<u32>,
    /// Median rendered depth of the final render (map units); `None` when no pixel is opaque
    /// enough.
    pub median_depth: Option<f64>,
}
