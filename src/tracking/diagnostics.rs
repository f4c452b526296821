//! What one frame's pose rests on, kept for the per-frame diagnostics of a run (`frames.csv`):
//! the path the frame took (initialisation, tracking, a blind frame, an external pose) and, for a
//! tracked frame, the PnP prior's support, the motion model's prediction, the refinement's costs
//! and the gate's verdict.
//!
//! Why: the run's summary figures (ATE, the step-scale spread) say that a trajectory went wrong,
//! not at which frame or through which decision. These are copies of what the tracker already
//! computed; nothing here feeds back into tracking.

use crate::geometry::Se3;

use super::gate::GateReason;
use super::tracker::{PriorSource, TrackOutput};

/// How a frame got its pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FramePath {
    /// Buffered for initialisation with a provisional pose (no map yet when it was pushed, and
    /// none made since).
    Initialising,
    /// Posed when the map started: the initialiser's reference or its frame `k*`, or a frame
    /// between them localised by PnP on the two-view triangulation's tracks.
    TwoView,
    /// Tracked against the map ([`FrameDiagnostics::prior_source`] says from which prior).
    Tracked,
    /// Too few usable pixels to track on: lost at the motion model's prediction.
    Blind,
    /// The caller's pose (`push_frame_with_pose`).
    External,
}

impl FramePath {
    /// The `prior_source` spelling of an untracked path in `frames.csv` (`init`, `init_two_view`,
    /// `tracked`, `blind`, `external`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Initialising => "init",
            Self::TwoView => "init_two_view",
            Self::Tracked => "tracked",
            Self::Blind => "blind",
            Self::External => "external",
        }
    }
}

/// One frame's diagnostics (module docs). Lengths are map units, measured between camera
/// centres; `None` where the frame's path has no such value (no PnP on an initialisation frame).
#[derive(Debug, Clone, PartialEq)]
pub struct FrameDiagnostics {
    /// The frame's id.
    pub frame_id: u64,
    /// How it got its pose.
    pub path: FramePath,
    /// The prior its refinement started from (tracked frames).
    pub prior_source: Option<PriorSource>,
    /// Inliers of the PnP pose, when PnP produced one.
    pub pnp_inliers: Option<usize>,
    /// Points lifted for PnP (the candidates it was given), when PnP ran.
    pub pnp_candidates: Option<usize>,
    /// Of those, the points that came from the mapper's landmarks instead of the render
    /// (`tracking.landmarks`).
    pub pnp_from_landmarks: Option<usize>,
    /// Fraction of the image grid's cells holding a PnP inlier
    /// ([`crate::tracking::prior::inlier_coverage`]).
    pub pnp_inlier_coverage: Option<f64>,
    /// Why PnP produced no pose, when it ran and failed.
    pub pnp_failure: Option<String>,
    /// Centre distance of the PnP pose from frame `k-1`'s pose as the tracker held it.
    pub pnp_step: Option<f64>,
    /// Centre distance of the constant-velocity prediction from that pose.
    pub predicted_step: Option<f64>,
    /// Centre distance of the gate's chosen pose from that pose (before mapping revises
    /// either).
    pub tracked_step: Option<f64>,
    /// The gate's decision (its state follows: [`FrameDiagnostics::gate_verdict`]).
    pub gate_reason: Option<GateReason>,
    /// Centre distance between the refined pose and the prior.
    pub gate_translation_deviation: Option<f64>,
    /// The gate's trust-region radius for that distance.
    pub gate_translation_limit: Option<f64>,
    /// Refinement iterations over all pyramid levels.
    pub refine_iterations: Option<usize>,
    /// Photometric cost at the prior (full resolution, exposure reset).
    pub cost_before: Option<f64>,
    /// Photometric cost at the refined pose.
    pub cost_after: Option<f64>,
    /// Whether the motion model's prediction won as the second hypothesis over a rejected weak
    /// PnP prior ([`TrackOutput::second_hypothesis`]; `None` off the tracked path).
    pub second_hypothesis: Option<bool>,
}

impl FrameDiagnostics {
    /// A frame that the tracker did not see: only its id and path.
    pub(crate) fn untracked(frame_id: u64, path: FramePath) -> Self {
        Self {
            frame_id,
            path,
            prior_source: None,
            pnp_inliers: None,
            pnp_candidates: None,
            pnp_from_landmarks: None,
            pnp_inlier_coverage: None,
            pnp_failure: None,
            pnp_step: None,
            predicted_step: None,
            tracked_step: None,
            gate_reason: None,
            gate_translation_deviation: None,
            gate_translation_limit: None,
            refine_iterations: None,
            cost_before: None,
            cost_after: None,
            second_hypothesis: None,
        }
    }

    /// What the tracker reported about a frame it tracked.
    pub(crate) fn tracked(out: &TrackOutput) -> Self {
        let origin = out.previous_t_cw.camera_centre();
        let step = |t_cw: &Se3| (t_cw.camera_centre() - origin).norm();
        Self {
            frame_id: out.frame_id,
            path: FramePath::Tracked,
            prior_source: Some(out.prior_source),
            pnp_inliers: out.pnp.as_ref().map(|p| p.num_inliers),
            pnp_candidates: out.lifted.as_ref().map(|l| l.points_w.len()),
            pnp_from_landmarks: out.lifted.as_ref().map(|l| l.from_landmarks),
            pnp_inlier_coverage: out.pnp.as_ref().map(|p| p.inlier_coverage),
            pnp_failure: out.pnp_failure.clone(),
            pnp_step: out.pnp.as_ref().map(|p| step(&p.t_cw)),
            predicted_step: out.predicted_t_cw.as_ref().map(step),
            tracked_step: Some(step(&out.t_cw)),
            gate_reason: Some(out.gate.reason),
            gate_translation_deviation: Some(out.gate.translation_deviation),
            gate_translation_limit: Some(out.gate.translation_limit),
            refine_iterations: Some(out.refine.iterations),
            cost_before: Some(out.refine.initial_cost),
            cost_after: Some(out.refine.final_cost),
            second_hypothesis: Some(out.second_hypothesis),
        }
    }

    /// The `prior_source` column: the tracked frame's prior, else the path's name.
    pub fn source_name(&self) -> &'static str {
        match self.prior_source {
            Some(p) => p.name(),
            None => self.path.name(),
        }
    }

    /// The gate's verdict: `accepted` (the refined pose, state ok), `prior_kept` (weak) or
    /// `lost` (too little of the frame covered), as [`crate::tracking::gate::gate`] maps its
    /// reasons to states.
    pub fn gate_verdict(&self) -> Option<&'static str> {
        self.gate_reason.map(|r| match r {
            GateReason::Accepted => "accepted",
            GateReason::LowCoverage => "lost",
            GateReason::NoImprovement
            | GateReason::TranslationOutsideTrustRegion
            | GateReason::RotationOutsideTrustRegion => "prior_kept",
        })
    }
}
