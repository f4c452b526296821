//! The pointmap prior's scale per pair, from the estimators beside it: scale belongs to the map,
//! so it is measured against the map. [`PairScaleEstimator`] is what the system hands the tracker
//! (the system adapts it to the tracker's `PairScale` trait).
//!
//! Three modes ([`PointmapScaleMode`], `mapping.pointmap_scale`):
//! - **`fit`** (default): every pair on its own, the robust fit ([`fit_depth_scale`]) of the
//!   depths of the pair's points in frame a to the map's rendered depth at frame a's pose, on
//!   pixels where the render is opaque (>= 0.95). Nothing is chained, so no error accumulates.
//! - **`chained`** (the paper, eq. 9-10): the [`ChainedScaleMapper`] carries the scale from pair
//!   `(k-2, k-1)` to pair `(k-1, k)` through the points both pairs see (equal track ids, or for
//!   sources without tracks the shared frame's pixel: pair `(k-2, k-1)`'s pixel in b and pair
//!   `(k-1, k)`'s pixel in a, the reference's rule). The chain starts - and restarts after a pair
//!   whose link failed a guard, or after [`PairScaleEstimator::reset`] - with one `fit` against
//!   the map; the paper starts it from the initialisation pair's normalisation, which our
//!   initialiser already put into the map.
//! - **`fixed`** (the ablation without the scale mapper): the first pair's fit, then that scale
//!   for every later pair.
//!
//! A guard that fails (too few samples, too few inliers, too much spread) gives the tracker no
//! scale for that pair (`None`: it has no pointmap prior and falls back as on a failed PnP). The
//! estimators themselves keep the previous value on a failed guard (so that a caller can carry on
//! from the last trusted scale); it is not handed on here because every pair of a two-view or
//! network source has a scale of its own (the geometric source fixes `|t| = 1` per pair), so the
//! previous pair's value would be wrong by the ratio of the two baselines.

use serde::{Deserialize, Serialize};

use super::{
    ChainedScaleConfig, ChainedScaleMapper, DepthSample, RobustScaleConfig, ScaleEstimate,
    ScalePoint, ScaleVerdict, fit_depth_scale, rendered_depth_at,
};
use crate::error::Result;
use crate::pointmap::PairPointmap;
use crate::render::RenderOutput;

/// How the pointmap prior's scale is estimated (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PointmapScaleMode {
    /// A robust per-pair fit against the map's rendered depth.
    #[default]
    Fit,
    /// The paper's chained scale mapper (eq. 9-10), started from a fit.
    Chained,
    /// The ablation "without the scale mapper" (the paper's Table II): the first pair's fit,
    /// then every pair's points at that one scale, whatever their own.
    Fixed,
}

/// Rendered opacity from which a pixel's rendered depth counts as the map's surface (0.95, as for
/// the map prior and the dense fit: below it the rendered depth blends the surface with empty
/// space).
const FIT_MIN_OPACITY: f32 = 0.95;
/// Fewest sparse samples for a per-pair fit.
const FIT_MIN_SUPPORT: usize = 20;

/// What the last pair's estimate was (for logs and tests).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairScaleReport {
    /// Whether the estimate chained from the previous pair (`false`: fitted to the map).
    pub chained: bool,
    /// The estimator's outcome.
    pub estimate: ScaleEstimate,
}

/// The per-pair scale estimator in one of the three modes (module docs).
#[derive(Debug, Clone)]
pub struct PairScaleEstimator {
    mode: PointmapScaleMode,
    fit: RobustScaleConfig,
    chained_config: ChainedScaleConfig,
    /// The running chain; `None` until a fit starts it (and after a failed link).
    chain: Option<ChainedScaleMapper>,
    /// The `fixed` mode's scale, once fitted.
    fixed: Option<f64>,
    /// The previous pair's points, keyed by their id in the previous pair's frame b.
    previous_points: Vec<ScalePoint>,
    last: Option<PairScaleReport>,
    samples: Vec<DepthSample>,
}

impl PairScaleEstimator {
    /// The map's lengths were multiplied by `factor`: the chain's and the fixed scale (map units
    /// per source unit) follow; source-unit points do not change.
    pub fn change_gauge(&mut self, factor: f64) {
        if let Some(c) = self.chain.as_mut() {
            c.rescale(factor);
        }
        if let Some(f) = self.fixed.as_mut() {
            *f *= factor;
        }
    }

    /// An estimator in `mode`; `seed` seeds the chained mapper's pair sampling.
    ///
    /// # Errors
    /// Invalid estimator settings (none with the built-in values).
    pub fn new(mode: PointmapScaleMode, seed: u64) -> Result<Self> {
        let fit = RobustScaleConfig::with_min_support(FIT_MIN_SUPPORT);
        fit.validate("mapping.pointmap_scale.fit")?;
        let chained_config = ChainedScaleConfig {
            seed,
            ..ChainedScaleConfig::default()
        };
        chained_config.validate()?;
        Ok(Self {
            mode,
            fit,
            chained_config,
            chain: None,
            fixed: None,
            previous_points: Vec::new(),
            last: None,
            samples: Vec::new(),
        })
    }

    /// The mode.
    pub fn mode(&self) -> PointmapScaleMode {
        self.mode
    }

    /// The last pair's estimate, `None` before the first pair.
    pub fn last(&self) -> Option<&PairScaleReport> {
        self.last.as_ref()
    }

    /// Breaks the chain: the next pair does not follow the previous one (the tracker was
    /// re-seeded, restored or placed).
    pub fn reset(&mut self) {
        self.chain = None;
        self.previous_points.clear();
    }

    fn fit_to_map(&mut self, pair: &PairPointmap, render: &RenderOutput) -> ScaleEstimate {
        self.samples.clear();
        for c in &pair.correspondences {
            let Some(p) = c.point_a else { continue };
            let Some(map_depth) =
                rendered_depth_at(&render.depth, &render.opacity, c.pixel_a, FIT_MIN_OPACITY)
            else {
                continue;
            };
            self.samples.push(DepthSample {
                source_depth: p[2],
                map_depth,
                weight: f64::from(c.confidence).max(1e-6),
            });
        }
        fit_depth_scale(&self.samples, f64::NAN, &self.fit)
    }
}

/// The id of a correspondence's point in the frame two consecutive pairs share.
fn shared_id(track_id: Option<u64>, pixel: [f64; 2]) -> Option<u64> {
    if let Some(t) = track_id {
        return Some(t);
    }
    let (x, y) = (pixel[0].round(), pixel[1].round());
    (x >= 0.0 && y >= 0.0 && x < 4.0e9 && y < 4.0e9).then_some(((y as u64) << 32) | x as u64)
}

/// The pair's points keyed by their id in frame `a` (as the current pair) or `b` (as the
/// previous pair of the next step).
fn scale_points(pair: &PairPointmap, in_b: bool) -> Vec<ScalePoint> {
    pair.correspondences
        .iter()
        .filter_map(|c| {
            let point = c.point_a?;
            let id = shared_id(c.track_id, if in_b { c.pixel_b } else { c.pixel_a })?;
            Some(ScalePoint {
                track_id: id,
                point,
                confidence: c.confidence.clamp(1e-6, 1.0),
            })
        })
        .collect()
}

impl PairScaleEstimator {
    /// Whether [`PairScaleEstimator::scale_for`] wants the map rendered at frame a's pose: always
    /// in `fit` mode, until the chain runs in `chained` mode, until the first fit in `fixed` mode.
    pub fn needs_render(&self) -> bool {
        match self.mode {
            PointmapScaleMode::Fit => true,
            PointmapScaleMode::Chained => self.chain.is_none(),
            PointmapScaleMode::Fixed => self.fixed.is_none(),
        }
    }

    /// The scale for `pair` (frame a is the tracker's previous frame, frame b the new one);
    /// `render_a` is the map rendered at frame a's pose when
    /// [`PairScaleEstimator::needs_render`] says so. `Ok(None)`: no trustworthy scale for this
    /// pair (module docs).
    ///
    /// # Errors
    /// Starting the chain with an invalid scale (the fit's guard refuses one that is not finite
    /// and positive, so none in practice).
    pub fn scale_for(
        &mut self,
        pair: &PairPointmap,
        render_a: Option<&RenderOutput>,
    ) -> Result<Option<f64>> {
        if let (PointmapScaleMode::Fixed, Some(m)) = (self.mode, self.fixed) {
            return Ok(Some(m));
        }
        let chained = self.chain.is_some() && self.mode == PointmapScaleMode::Chained;
        let estimate = if chained {
            let current = scale_points(pair, false);
            let previous = std::mem::take(&mut self.previous_points);
            self.chain.as_mut().map(|c| c.update(&previous, &current))
        } else {
            render_a.map(|r| self.fit_to_map(pair, r))
        };
        let Some(estimate) = estimate else {
            self.last = None;
            return Ok(None);
        };
        self.last = Some(PairScaleReport { chained, estimate });
        let ok = estimate.verdict == ScaleVerdict::Ok;
        if self.mode == PointmapScaleMode::Fixed && ok {
            self.fixed = Some(estimate.scale);
        }
        if self.mode == PointmapScaleMode::Chained {
            if ok {
                if !chained {
                    self.chain = Some(ChainedScaleMapper::new(
                        self.chained_config,
                        estimate.scale,
                    )?);
                }
                self.previous_points = scale_points(pair, true);
            } else {
                self.reset();
            }
        }
        tracing::debug!(
            mode = ?self.mode,
            chained,
            scale = estimate.scale,
            verdict = ?estimate.verdict,
            support = estimate.support,
            inliers = estimate.inliers,
            "pointmap scale"
        );
        Ok(ok.then_some(estimate.scale))
    }
}

#[cfg(test)]
mod tests;
