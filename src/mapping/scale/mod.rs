//! Scale of new geometry: how many map units one unit of a pointmap source is.
//!
//! # What scale means here
//! Scale belongs to the map. A monocular map has no metric scale, so its unit is fixed once, at
//! initialisation: the first keyframe's median depth is 1 map unit (`gaussians::SceneScale`; with
//! external poses the map stays metric instead). Every length the map, the tracker and the mapper
//! hold is in that unit, and nothing here changes it; only a known camera height does, by moving
//! the whole state into metres at once (`mapping::metric_scale`, `geometry::gauge`). A pointmap source's lengths have an
//! arbitrary scale, different for every pair (`crate::pointmap` module docs). Before its points
//! become Gaussians, or the 3D points of the tracker's pointmap prior, they are multiplied by a
//! factor `m` (map units per source unit) measured against the map. Two estimators:
//!
//! 1. **Per-keyframe fit against the map** ([`fit_depth_scale`], the default). On pixels where
//!    the map is opaque (rendered opacity >= 0.95) and the source is confident, `m` is the robust
//!    fit of `rendered depth = m x source depth` in the log domain: the weighted median of
//!    `ln(d_map / d_src)`, then Huber IRLS with a hard outlier gate. Nothing is chained, so no
//!    error accumulates from keyframe to keyframe.
//! 2. **The paper's chained scale mapper** (eq. 9-10, [`ChainedScaleMapper`]; paper mode and its
//!    ablation). For points seen in both the previous pair `(k-1, k)` and the current pair
//!    `(k, k+1)`, distance ratios `rho_ij = |X'_i - X'_j| / |X_i - X_j|` measure the current
//!    pair's scale relative to the previous one, and `S_k = S_{k-1} rho` chains them.
//!
//! # Files
//! - `robust.rs`: what both estimators share: [`RobustScaleConfig`], the weighted median, the
//!   Huber IRLS location estimate of log ratios, the support / inlier / spread guard and its
//!   outcome ([`ScaleEstimate`], [`ScaleVerdict`], [`WeakReason`]).
//! - `depth_fit.rs`: the fit of a point set's depths to the map's rendered depth
//!   ([`fit_depth_scale`]) and its samples from a dense grid ([`collect_dense_depth_samples`]) or
//!   from sparse points ([`rendered_depth_at`]); a dense source's keyframe fit
//!   (`mapping::dense`) uses it.
//! - `chained.rs`: the paper's chained mapper, eq. 9-10, made robust ([`ChainedScaleMapper`]).
//! - `pair.rs`: the pointmap prior's per-pair scale in the `fit`, `chained` and `fixed` modes
//!   ([`PointmapScaleMode`]), which the system hands the tracker (`system::pair_scale`).
//!
//! # Conventions
//! Every estimate is `m`: *multiply* source points by it to get map units. The paper's `S_k`
//! (divide by it) is `m_0 / m_k`.

pub(crate) mod chained;
pub(crate) mod depth_fit;
pub(crate) mod pair;
pub(crate) mod robust;
#[cfg(test)]
mod tests;

pub use chained::{ChainedScaleConfig, ChainedScaleMapper, ScalePoint};
pub use depth_fit::{
    DepthSample, DepthScaleConfig, collect_dense_depth_samples, fit_depth_scale, rendered_depth_at,
};
pub(crate) use pair::PairScaleEstimator;
pub use pair::{PairScaleReport, PointmapScaleMode};
pub use robust::{RobustScaleConfig, ScaleEstimate, ScaleVerdict};
