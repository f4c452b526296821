//! The "do no harm" gate: a photometrically refined pose replaces its prior (PnP or motion
//! model) only when it explains the frame better *and* stays close to that prior.
//!
//! The trust region is centred on the prior, never on the previous pose (the prior already
//! carries the frame's motion; around the previous pose a refinement that fell back to it would
//! pass and a correct large step would not): the refined
//! camera centre may move at most [`GateConfig::max_step_fraction`] of the prior's step length
//! (the distance between the previous camera centre and the prior's), but never less than
//! [`GateConfig::min_translation`] (so that a stationary camera can still be refined), and
//! rotate at most [`GateConfig::max_rotation_deg`] away from the prior.

use crate::geometry::Se3;

use super::photometric::RefineResult;

/// Tracking quality of one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrackingState {
    /// The refined pose was accepted.
    Ok,
    /// The prior was kept: the refinement did not lower the cost or left the trust region.
    Weak,
    /// The map explains too little of the frame for the photometric cost to mean anything.
    Lost,
}

/// Thresholds of [`gate`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GateConfig {
    /// Largest centre deviation from the prior as a fraction of the prior's step length (0.3).
    pub max_step_fraction: f64,
    /// Floor of the allowed centre deviation, scene units (0.01: 1 % of a normalised map's
    /// median depth).
    pub min_translation: f64,
    /// Largest rotation away from the prior, degrees (2).
    pub max_rotation_deg: f64,
    /// Below this fraction of the mask covered by the map (opacity > 0.5) the frame is lost (0.1).
    pub min_coverage: f64,
}

impl Default for GateConfig {
    fn default() -> Self {
        Self {
            max_step_fraction: 0.3,
            min_translation: 0.01,
            max_rotation_deg: 2.0,
            min_coverage: 0.1,
        }
    }
}

/// Why [`gate`] decided as it did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GateReason {
    /// Lower cost, inside the trust region.
    Accepted,
    /// The refined cost is not below the prior's.
    NoImprovement,
    /// The centre moved too far from the prior.
    TranslationOutsideTrustRegion,
    /// The rotation moved too far from the prior.
    RotationOutsideTrustRegion,
    /// Too little of the frame is covered by the map.
    LowCoverage,
}

impl GateReason {
    /// Its name in the per-frame diagnostics (`accepted`, `no_improvement`,
    /// `translation_outside_trust_region`, `rotation_outside_trust_region`, `low_coverage`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Accepted => "accepted",
            Self::NoImprovement => "no_improvement",
            Self::TranslationOutsideTrustRegion => "translation_outside_trust_region",
            Self::RotationOutsideTrustRegion => "rotation_outside_trust_region",
            Self::LowCoverage => "low_coverage",
        }
    }
}

/// The decision of [`gate`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GateDecision {
    /// The pose to use: the refined one when accepted, the prior otherwise.
    pub t_cw: Se3,
    /// Tracking state of the frame.
    pub state: TrackingState,
    /// Why.
    pub reason: GateReason,
    /// Distance between the refined and the prior camera centres, scene units.
    pub translation_deviation: f64,
    /// Allowed centre deviation, scene units.
    pub translation_limit: f64,
    /// Rotation between the refined and the prior pose, degrees.
    pub rotation_deviation_deg: f64,
}

/// Accepts `refined` over `prior_t_cw` or keeps the prior (module docs). `previous_t_cw` is the
/// last tracked pose: with the prior it defines the step length the trust region scales with.
pub fn gate(
    prior_t_cw: &Se3,
    previous_t_cw: &Se3,
    refined: &RefineResult,
    config: &GateConfig,
) -> GateDecision {
    let step = (prior_t_cw.camera_centre() - previous_t_cw.camera_centre()).norm();
    let translation_limit = (config.max_step_fraction * step).max(config.min_translation);
    let translation_deviation = (refined.t_cw.camera_centre() - prior_t_cw.camera_centre()).norm();
    let rotation_deviation_deg = (refined.t_cw.rotation * prior_t_cw.rotation.inverse())
        .angle()
        .to_degrees();
    // Each test is written so that a NaN fails it.
    let covered = refined.coverage >= config.min_coverage;
    let improved = refined.final_cost < refined.initial_cost;
    let near_in_translation = translation_deviation <= translation_limit;
    let near_in_rotation = rotation_deviation_deg <= config.max_rotation_deg;
    let reason = if !covered {
        GateReason::LowCoverage
    } else if !improved {
        GateReason::NoImprovement
    } else if !near_in_translation {
        GateReason::TranslationOutsideTrustRegion
    } else if !near_in_rotation {
        GateReason::RotationOutsideTrustRegion
    } else {
        GateReason::Accepted
    };
    let (t_cw, state) = match reason {
        GateReason::Accepted => (refined.t_cw, TrackingState::Ok),
        GateReason::LowCoverage => (*prior_t_cw, TrackingState::Lost),
        _ => (*prior_t_cw, TrackingState::Weak),
    };
    if state != TrackingState::Ok {
        tracing::debug!(
            ?reason,
            translation_deviation,
            translation_limit,
            rotation_deviation_deg,
            "photometric refinement rejected, prior kept"
        );
    }
    GateDecision {
        t_cw,
        state,
        reason,
        translation_deviation,
        translation_limit,
        rotation_deviation_deg,
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::*;
    use crate::exposure::Exposure;
    use crate::geometry::So3;

    fn pose_at(c: Vector3<f64>, r: So3) -> Se3 {
        Se3::new(r, -(r.act(&c)))
    }

    fn result(t_cw: Se3, initial: f64, fin: f64, coverage: f64) -> RefineResult {
        RefineResult {
            t_cw,
            exposure: Exposure::IDENTITY,
            iterations: 1,
            initial_cost: initial,
            final_cost: fin,
            coverage,
            levels: Vec::new(),
            budget_exhausted: false,
        }
    }

    #[test]
    fn accepts_inside_and_rejects_outside_the_trust_region() {
        let r = So3::exp(&Vector3::new(0.1, -0.2, 0.05));
        let previous = pose_at(Vector3::zeros(), r);
        // Prior step 1.0 along x: the limit is 0.3.
        let prior = pose_at(Vector3::new(1.0, 0.0, 0.0), r);
        let cfg = GateConfig::default();
        let inside = pose_at(Vector3::new(1.0, 0.29, 0.0), r);
        let d = gate(&prior, &previous, &result(inside, 1.0, 0.5, 1.0), &cfg);
        assert_eq!(d.state, TrackingState::Ok);
        assert_eq!(d.t_cw, inside);
        assert!((d.translation_deviation - 0.29).abs() < 1e-12);
        assert!((d.translation_limit - 0.3).abs() < 1e-12);

        let outside = pose_at(Vector3::new(1.0, 0.0, 0.31), r);
        let d = gate(&prior, &previous, &result(outside, 1.0, 0.5, 1.0), &cfg);
        assert_eq!(d.state, TrackingState::Weak);
        assert_eq!(d.reason, GateReason::TranslationOutsideTrustRegion);
        assert_eq!(d.t_cw, prior);

        // 2.1 degrees about y from the prior, same centre.
        let r_far = So3::exp(&Vector3::new(0.0, 2.1f64.to_radians(), 0.0)) * r;
        let rotated = pose_at(Vector3::new(1.0, 0.0, 0.0), r_far);
        let d = gate(&prior, &previous, &result(rotated, 1.0, 0.5, 1.0), &cfg);
        assert_eq!(d.reason, GateReason::RotationOutsideTrustRegion);
        assert!((d.rotation_deviation_deg - 2.1).abs() < 1e-9);
        let r_near = So3::exp(&Vector3::new(0.0, 1.9f64.to_radians(), 0.0)) * r;
        let rotated = pose_at(Vector3::new(1.0, 0.0, 0.0), r_near);
        let d = gate(&prior, &previous, &result(rotated, 1.0, 0.5, 1.0), &cfg);
        assert_eq!(d.state, TrackingState::Ok);
    }

    #[test]
    fn the_region_is_centred_on_the_prior_not_the_previous_pose() {
        let r = So3::identity();
        let previous = pose_at(Vector3::zeros(), r);
        let prior = pose_at(Vector3::new(0.0, 0.0, 1.0), r);
        // Back at the previous pose: 1.0 from the prior, far outside 0.3.
        let back = result(previous, 1.0, 0.1, 1.0);
        let d = gate(&prior, &previous, &back, &GateConfig::default());
        assert_eq!(d.reason, GateReason::TranslationOutsideTrustRegion);
    }

    #[test]
    fn a_stationary_prior_uses_the_floor() {
        let r = So3::identity();
        let previous = pose_at(Vector3::zeros(), r);
        let cfg = GateConfig::default();
        let near = pose_at(Vector3::new(0.009, 0.0, 0.0), r);
        let d = gate(&previous, &previous, &result(near, 1.0, 0.5, 1.0), &cfg);
        assert_eq!(d.state, TrackingState::Ok);
        assert!((d.translation_limit - cfg.min_translation).abs() < 1e-15);
        let far = pose_at(Vector3::new(0.011, 0.0, 0.0), r);
        let d = gate(&previous, &previous, &result(far, 1.0, 0.5, 1.0), &cfg);
        assert_eq!(d.state, TrackingState::Weak);
    }

    #[test]
    fn no_improvement_is_weak_and_low_coverage_is_lost() {
        let r = So3::identity();
        let previous = pose_at(Vector3::zeros(), r);
        let prior = pose_at(Vector3::new(0.0, 0.0, 1.0), r);
        let cfg = GateConfig::default();
        let same = result(prior, 1.0, 1.0, 1.0);
        let d = gate(&prior, &previous, &same, &cfg);
        assert_eq!(
            (d.state, d.reason),
            (TrackingState::Weak, GateReason::NoImprovement)
        );
        let nan = result(prior, 1.0, f64::NAN, 1.0);
        assert_eq!(
            gate(&prior, &previous, &nan, &cfg).state,
            TrackingState::Weak
        );
        let empty = result(prior, 1.0, 0.5, 0.05);
        let d = gate(&prior, &previous, &empty, &cfg);
        assert_eq!(
            (d.state, d.reason),
            (TrackingState::Lost, GateReason::LowCoverage)
        );
        assert_eq!(d.t_cw, prior);
    }
}
