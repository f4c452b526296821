//! Scale of new geometry: how many map units one unit of a pointmap source is.
//!
//! A pointmap source's lengths have an arbitrary scale, different for every pair
//! (`crate::pointmap` module docs). Before its points become Gaussians they are multiplied by a
//! factor `m` (map units per source unit). Two estimators:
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
//! # What the reference gets wrong in eq. 9-10, and what is done instead (notes §1.7, §1.16.3)
//! - One anchor: every distance goes to the first common match, so one bad anchor corrupts the
//!   whole estimate. Here: many random pairs `(i, j)` (all pairs when there are few).
//! - Plain mean, no outlier rejection (the median is computed and unused). Here: points whose
//!   pairs disagree with the consensus are rejected first (a bad point spoils every pair it is in,
//!   so pair-level robustness alone is not enough at 30 % bad points), then the weighted median
//!   and Huber IRLS of the log ratios with a gate.
//! - No confidence: here a pair weighs the geometric mean of `c_i c_j` over the two pairs.
//! - No guard: with fewer than 2 common matches the reference crashes. Here: a minimum support,
//!   a minimum inlier fraction and a maximum spread; failing any, the previous scale is kept and
//!   the verdict is [`ScaleVerdict::Weak`].
//! - Matching by exact pixel equality in the shared frame: here by persistent track id (a DUSt3R
//!   caller without tracks can use the shared frame's pixel index `y W + x` as the id, which is
//!   the reference's rule).
//!
//! # Conventions
//! Every estimate is `m`: *multiply* source points by it to get map units. The paper's `S_k`
//! (divide by it) is `m_0 / m_k`.

use crate::error::{Error, Result};
use crate::geometry::ransac::Pcg32;
use crate::imgproc::ImageF32;
use crate::pointmap::DensePointmap;

/// 1.4826 x MAD estimates a normal distribution's sigma.
const MAD_TO_SIGMA: f64 = 1.482_602_218_505_602;

/// The robust estimator shared by both modes (a weighted location estimate of log ratios).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobustScaleConfig {
    /// Huber threshold in sigmas (1.345: 95 % efficiency on normal data).
    pub huber_k: f64,
    /// Residuals beyond this many sigmas get zero weight and are not inliers (3).
    pub outlier_gate: f64,
    /// Most IRLS iterations (20; it stops earlier once the estimate moves by < 1e-12).
    pub iterations: usize,
    /// Fewest usable samples (pixels, or point pairs) for a fit.
    pub min_support: usize,
    /// Fewest inliers as a fraction of the usable samples (0.5).
    pub min_inlier_fraction: f64,
    /// Largest robust spread (sigma of the log ratios) of a trustworthy fit (0.3, i.e. ~30 %).
    pub max_spread: f64,
    /// Floor of the robust sigma, log units (1e-4), so that exact data keeps a finite gate.
    pub min_sigma: f64,
}

impl RobustScaleConfig {
    /// The defaults with `min_support` fewest samples.
    pub fn with_min_support(min_support: usize) -> Self {
        Self {
            huber_k: 1.345,
            outlier_gate: 3.0,
            iterations: 20,
            min_support,
            min_inlier_fraction: 0.5,
            max_spread: 0.3,
            min_sigma: 1e-4,
        }
    }

    /// Checks every field; errors name it under `prefix`.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        for (name, v) in [
            ("huber_k", self.huber_k),
            ("outlier_gate", self.outlier_gate),
            ("max_spread", self.max_spread),
            ("min_sigma", self.min_sigma),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::invalid(
                    format!("{prefix}.{name}"),
                    format!("must be finite and > 0, got {v}"),
                ));
            }
        }
        if self.outlier_gate < self.huber_k {
            return Err(Error::invalid(
                format!("{prefix}.outlier_gate"),
                format!("{} is below huber_k {}", self.outlier_gate, self.huber_k),
            ));
        }
        if !(0.0..=1.0).contains(&self.min_inlier_fraction) {
            return Err(Error::invalid(
                format!("{prefix}.min_inlier_fraction"),
                format!("must be in [0, 1], got {}", self.min_inlier_fraction),
            ));
        }
        if self.iterations == 0 {
            return Err(Error::invalid(
                format!("{prefix}.iterations"),
                "must be at least 1",
            ));
        }
        if self.min_support < 2 {
            return Err(Error::invalid(
                format!("{prefix}.min_support"),
                format!("must be at least 2, got {}", self.min_support),
            ));
        }
        Ok(())
    }
}

/// Whether an estimate can be trusted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScaleVerdict {
    /// The fit passed every guard; its scale is used.
    Ok,
    /// A guard failed; the previous scale was kept.
    Weak(WeakReason),
}

/// Which guard failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeakReason {
    /// Fewer usable samples (pixels, common points or point pairs) than the minimum support.
    TooFewSamples,
    /// Too small a fraction of the samples agrees with the fit.
    TooFewInliers,
    /// The inliers disagree too much (robust spread above the maximum).
    TooMuchSpread,
}

/// The outcome of a scale estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScaleEstimate {
    /// Map units per source unit: the fitted value when [`ScaleVerdict::Ok`], the previous one
    /// otherwise.
    pub scale: f64,
    /// Whether it can be trusted.
    pub verdict: ScaleVerdict,
    /// The fitted value even when a guard failed (`None` when there was nothing to fit).
    pub fitted: Option<f64>,
    /// Usable samples.
    pub support: usize,
    /// Samples within the outlier gate of the fit.
    pub inliers: usize,
    /// Robust sigma of the log ratios (relative spread).
    pub spread: f64,
}

impl ScaleEstimate {
    fn weak(previous: f64, reason: WeakReason, support: usize) -> Self {
        Self {
            scale: previous,
            verdict: ScaleVerdict::Weak(reason),
            fitted: None,
            support,
            inliers: 0,
            spread: f64::NAN,
        }
    }
}

/// A log ratio and its weight.
#[derive(Debug, Clone, Copy)]
struct LogSample {
    value: f64,
    weight: f64,
}

/// Weighted median of `samples` (sorted in place by value); `None` when empty or weightless.
fn weighted_median(samples: &mut [LogSample]) -> Option<f64> {
    samples.sort_unstable_by(|a, b| a.value.total_cmp(&b.value));
    let total: f64 = samples.iter().map(|s| s.weight).sum();
    if !total.is_finite() || total <= 0.0 {
        return None;
    }
    let mut acc = 0.0;
    for s in samples.iter() {
        acc += s.weight;
        if acc >= 0.5 * total {
            return Some(s.value);
        }
    }
    samples.last().map(|s| s.value)
}

/// Result of [`robust_location`].
#[derive(Debug, Clone, Copy)]
struct Location {
    value: f64,
    sigma: f64,
    inliers: usize,
}

/// Weighted median, robust sigma from the weighted MAD, then Huber IRLS with a hard gate.
/// `samples` must be finite with positive weights; `scratch` is reused.
fn robust_location(
    samples: &mut [LogSample],
    config: &RobustScaleConfig,
    scratch: &mut Vec<LogSample>,
) -> Option<Location> {
    let median = weighted_median(samples)?;
    scratch.clear();
    scratch.extend(samples.iter().map(|s| LogSample {
        value: (s.value - median).abs(),
        weight: s.weight,
    }));
    let mad = weighted_median(scratch)?;
    let sigma = (MAD_TO_SIGMA * mad).max(config.min_sigma);
    let mut mu = median;
    for _ in 0..config.iterations {
        let (mut num, mut den) = (0.0, 0.0);
        for s in samples.iter() {
            let u = ((s.value - mu) / sigma).abs();
            let h = if u > config.outlier_gate {
                0.0
            } else if u > config.huber_k {
                config.huber_k / u
            } else {
                1.0
            };
            num += s.weight * h * s.value;
            den += s.weight * h;
        }
        if den.is_nan() || den <= 0.0 {
            break;
        }
        let next = num / den;
        let moved = (next - mu).abs();
        mu = next;
        if moved < 1e-12 {
            break;
        }
    }
    let inliers = samples
        .iter()
        .filter(|s| ((s.value - mu) / sigma).abs() <= config.outlier_gate)
        .count();
    Some(Location {
        value: mu,
        sigma,
        inliers,
    })
}

/// Applies the guards to a location estimate of `ln m` from `support` samples.
fn judge(
    location: Option<Location>,
    support: usize,
    previous: f64,
    config: &RobustScaleConfig,
) -> ScaleEstimate {
    let Some(loc) = location else {
        return ScaleEstimate::weak(previous, WeakReason::TooFewSamples, support);
    };
    let fitted = loc.value.exp();
    let verdict = if support < config.min_support {
        ScaleVerdict::Weak(WeakReason::TooFewSamples)
    } else if (loc.inliers as f64) < config.min_inlier_fraction * support as f64 {
        ScaleVerdict::Weak(WeakReason::TooFewInliers)
    } else if loc.sigma.is_nan()
        || loc.sigma > config.max_spread
        || !(fitted.is_finite() && fitted > 0.0)
    {
        ScaleVerdict::Weak(WeakReason::TooMuchSpread)
    } else {
        ScaleVerdict::Ok
    };
    if verdict != ScaleVerdict::Ok {
        tracing::debug!(
            ?verdict,
            fitted,
            support,
            inliers = loc.inliers,
            spread = loc.sigma,
            "scale fit rejected; previous scale kept"
        );
    }
    ScaleEstimate {
        scale: if verdict == ScaleVerdict::Ok {
            fitted
        } else {
            previous
        },
        verdict,
        fitted: Some(fitted),
        support,
        inliers: loc.inliers,
        spread: loc.sigma,
    }
}

/// One pixel of the per-keyframe fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthSample {
    /// The source's depth (camera z), source units.
    pub source_depth: f64,
    /// The rendered depth (`sum z alpha T / opacity`), map units.
    pub map_depth: f64,
    /// Confidence weight, > 0.
    pub weight: f64,
}

/// Settings of the per-keyframe depth fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthScaleConfig {
    /// Pixels count only where the rendered opacity is at least this (0.95): there the rendered
    /// depth is the map's surface, not a blend with empty space.
    pub min_opacity: f32,
    /// Pixels count only where the source's confidence is above this (0).
    pub min_confidence: f32,
    /// The estimator; at least 50 pixels.
    pub robust: RobustScaleConfig,
}

impl Default for DepthScaleConfig {
    fn default() -> Self {
        Self {
            min_opacity: 0.95,
            min_confidence: 0.0,
            robust: RobustScaleConfig::with_min_support(50),
        }
    }
}

impl DepthScaleConfig {
    /// Checks every field; errors name it (prefixed `mapping.depth_scale.`).
    pub fn validate(&self) -> Result<()> {
        if !(self.min_opacity > 0.0 && self.min_opacity <= 1.0) {
            return Err(Error::invalid(
                "mapping.depth_scale.min_opacity",
                format!("must be in (0, 1], got {}", self.min_opacity),
            ));
        }
        if !(self.min_confidence.is_finite() && self.min_confidence >= 0.0) {
            return Err(Error::invalid(
                "mapping.depth_scale.min_confidence",
                format!("must be finite and >= 0, got {}", self.min_confidence),
            ));
        }
        self.robust.validate("mapping.depth_scale.robust")
    }
}

/// The rendered depth (`depth / opacity`) at the pixel nearest to `pixel` where the opacity is at
/// least `min_opacity`, or `None` (outside the image, too transparent, not finite and positive).
/// For sparse sources: pair it with the point's depth to make a [`DepthSample`].
pub fn rendered_depth_at(
    render_depth: &ImageF32,
    render_opacity: &ImageF32,
    pixel: [f64; 2],
    min_opacity: f32,
) -> Option<f64> {
    let (x, y) = (pixel[0].round(), pixel[1].round());
    let (w, h) = (render_opacity.width(), render_opacity.height());
    if !(x >= 0.0 && y >= 0.0 && x < w as f64 && y < h as f64)
        || render_depth.width() != w
        || render_depth.height() != h
    {
        return None;
    }
    let (x, y) = (x as usize, y as usize);
    let opacity = render_opacity.get(x, y, 0);
    if opacity.is_nan() || opacity < min_opacity {
        return None;
    }
    let d = f64::from(render_depth.get(x, y, 0)) / f64::from(opacity);
    (d.is_finite() && d > 0.0).then_some(d)
}

/// Appends to `out` (cleared first) a [`DepthSample`] for every pixel where the dense pointmap is
/// confident and finite in front of the camera and the render is opaque (`config`); weights are
/// the confidences (floored at 1e-6).
///
/// # Errors
/// [`Error::SizeMismatch`] when the pointmap grid, its arrays and the render images differ in size.
pub fn collect_dense_depth_samples(
    pointmap: &DensePointmap,
    render_depth: &ImageF32,
    render_opacity: &ImageF32,
    config: &DepthScaleConfig,
    out: &mut Vec<DepthSample>,
) -> Result<()> {
    out.clear();
    let (w, h) = (pointmap.width, pointmap.height);
    let n = w * h;
    if pointmap.points_a.len() != n || pointmap.confidence.len() != n {
        return Err(Error::size_mismatch(
            "dense pointmap arrays",
            n,
            format!(
                "{} points, {} confidences",
                pointmap.points_a.len(),
                pointmap.confidence.len()
            ),
        ));
    }
    for (what, img) in [
        ("render depth", render_depth),
        ("render opacity", render_opacity),
    ] {
        if img.width() != w || img.height() != h || img.channels() != 1 {
            return Err(Error::size_mismatch(
                what,
                format!("{w}x{h}x1 (the pointmap grid)"),
                format!("{}x{}x{}", img.width(), img.height(), img.channels()),
            ));
        }
    }
    let (depth, opacity) = (render_depth.plane(0), render_opacity.plane(0));
    for i in 0..n {
        let c = pointmap.confidence[i];
        let z = f64::from(pointmap.points_a[i][2]);
        let o = opacity[i];
        if !(c > config.min_confidence && z.is_finite() && z > 0.0 && o >= config.min_opacity) {
            continue;
        }
        let d = f64::from(depth[i]) / f64::from(o);
        if d.is_finite() && d > 0.0 {
            out.push(DepthSample {
                source_depth: z,
                map_depth: d,
                weight: f64::from(c).max(1e-6),
            });
        }
    }
    Ok(())
}

/// The per-keyframe, non-chained fit `map_depth = m x source_depth` (module docs). Samples that
/// are not finite and positive are ignored. On a failed guard the result carries `previous`.
pub fn fit_depth_scale(
    samples: &[DepthSample],
    previous: f64,
    config: &RobustScaleConfig,
) -> ScaleEstimate {
    let mut logs: Vec<LogSample> = samples
        .iter()
        .filter(|s| {
            s.source_depth.is_finite()
                && s.source_depth > 0.0
                && s.map_depth.is_finite()
                && s.map_depth > 0.0
                && s.weight.is_finite()
                && s.weight > 0.0
        })
        .map(|s| LogSample {
            value: s.map_depth.ln() - s.source_depth.ln(),
            weight: s.weight,
        })
        .collect();
    let support = logs.len();
    if support < config.min_support {
        return ScaleEstimate::weak(previous, WeakReason::TooFewSamples, support);
    }
    let mut scratch = Vec::with_capacity(support);
    let location = robust_location(&mut logs, config, &mut scratch);
    judge(location, support, previous, config)
}

/// A 3D point of one pair, for the chained mapper.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScalePoint {
    /// Persistent track id (or the shared frame's pixel index): equal ids are the same point.
    pub track_id: u64,
    /// The point in the pair's camera frame, the pair's (arbitrary) units.
    pub point: [f64; 3],
    /// Confidence in (0, 1].
    pub confidence: f32,
}

/// Settings of the chained scale mapper.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChainedScaleConfig {
    /// Fewest points common to both pairs (8).
    pub min_common_points: usize,
    /// Most point pairs sampled; all pairs are used when there are at most this many (4096).
    pub max_pairs: usize,
    /// Pairs closer than this fraction of the points' RMS spread (in either pair) are skipped:
    /// their ratio is mostly noise (0.05).
    pub min_pair_separation: f64,
    /// Points whose median pair residual exceeds this many robust sigmas are rejected (3).
    pub point_gate: f64,
    /// Seed of the pair sampling.
    pub seed: u64,
    /// The estimator on pair log ratios; at least 20 pairs.
    pub robust: RobustScaleConfig,
}

impl Default for ChainedScaleConfig {
    fn default() -> Self {
        Self {
            min_common_points: 8,
            max_pairs: 4096,
            min_pair_separation: 0.05,
            point_gate: 3.0,
            seed: 0,
            robust: RobustScaleConfig::with_min_support(20),
        }
    }
}

impl ChainedScaleConfig {
    /// Checks every field; errors name it (prefixed `mapping.chained_scale.`).
    pub fn validate(&self) -> Result<()> {
        if self.min_common_points < 3 {
            return Err(Error::invalid(
                "mapping.chained_scale.min_common_points",
                format!(
                    "must be at least 3 (point screening needs several pairs per point), got {}",
                    self.min_common_points
                ),
            ));
        }
        if self.max_pairs == 0 {
            return Err(Error::invalid(
                "mapping.chained_scale.max_pairs",
                "must be at least 1",
            ));
        }
        if !(self.min_pair_separation.is_finite() && (0.0..1.0).contains(&self.min_pair_separation))
        {
            return Err(Error::invalid(
                "mapping.chained_scale.min_pair_separation",
                format!("must be in [0, 1), got {}", self.min_pair_separation),
            ));
        }
        if !(self.point_gate.is_finite() && self.point_gate > 0.0) {
            return Err(Error::invalid(
                "mapping.chained_scale.point_gate",
                format!("must be finite and > 0, got {}", self.point_gate),
            ));
        }
        self.robust.validate("mapping.chained_scale.robust")
    }
}

/// One sampled point pair.
#[derive(Debug, Clone, Copy)]
struct Pair {
    i: u32,
    j: u32,
    log_ratio: f64,
    weight: f64,
}

/// The paper's chained scale mapper (eq. 9-10), made robust (module docs). Holds `m_k`, the map
/// units per unit of the latest pair.
#[derive(Debug, Clone)]
pub struct ChainedScaleMapper {
    config: ChainedScaleConfig,
    scale: f64,
    rng: Pcg32,
}

fn finite_point(p: &ScalePoint) -> bool {
    p.point.iter().all(|v| v.is_finite()) && p.confidence.is_finite() && p.confidence > 0.0
}

fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// RMS distance of `points` from their centroid.
fn rms_spread<'a>(points: impl Iterator<Item = &'a [f64; 3]> + Clone) -> f64 {
    let n = points.clone().count().max(1) as f64;
    let mut c = [0.0; 3];
    for p in points.clone() {
        for k in 0..3 {
            c[k] += p[k] / n;
        }
    }
    (points.map(|p| dist(p, &c).powi(2)).sum::<f64>() / n).sqrt()
}

/// Ids that occur exactly once in `points` (finite ones only), sorted, with their index.
fn unique_ids(points: &[ScalePoint]) -> Vec<(u64, usize)> {
    let mut ids: Vec<(u64, usize)> = points
        .iter()
        .enumerate()
        .filter(|(_, p)| finite_point(p))
        .map(|(k, p)| (p.track_id, k))
        .collect();
    ids.sort_unstable();
    let mut out = Vec::with_capacity(ids.len());
    let mut k = 0;
    while k < ids.len() {
        let mut e = k + 1;
        while e < ids.len() && ids[e].0 == ids[k].0 {
            e += 1;
        }
        if e == k + 1 {
            out.push(ids[k]);
        }
        k = e;
    }
    out
}

impl ChainedScaleMapper {
    /// Starts at `initial_scale` map units per unit of the first pair (the initialiser's
    /// normalisation).
    ///
    /// # Errors
    /// The config's validation errors; [`Error::InvalidInput`] for a scale that is not finite
    /// and positive.
    pub fn new(config: ChainedScaleConfig, initial_scale: f64) -> Result<Self> {
        config.validate()?;
        if !(initial_scale.is_finite() && initial_scale > 0.0) {
            return Err(Error::invalid(
                "chained scale mapper initial_scale",
                format!("must be finite and > 0, got {initial_scale}"),
            ));
        }
        Ok(Self {
            config,
            scale: initial_scale,
            rng: Pcg32::new(config.seed),
        })
    }

    /// `m_k`: map units per unit of the latest pair passed to [`ChainedScaleMapper::update`].
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn scale(&self) -> f64 {
        self.scale
    }

    /// Chains one step: `previous_pair` holds the points of pair `(k-1, k)`, `current_pair` those
    /// of `(k, k+1)` (each in its own camera frame and units; equal track ids are the same scene
    /// point). On success `m_k = m_{k-1} / rho` with `rho` the robust current/previous distance
    /// ratio; on a failed guard `m` is unchanged. The estimate's `scale` is the new `m`.
    pub fn update(
        &mut self,
        previous_pair: &[ScalePoint],
        current_pair: &[ScalePoint],
    ) -> ScaleEstimate {
        let previous = self.scale;
        // Common points, matched by id.
        let (ua, ub) = (unique_ids(previous_pair), unique_ids(current_pair));
        let mut common: Vec<(usize, usize)> = Vec::with_capacity(ua.len().min(ub.len()));
        let (mut x, mut y) = (0, 0);
        while x < ua.len() && y < ub.len() {
            match ua[x].0.cmp(&ub[y].0) {
                std::cmp::Ordering::Less => x += 1,
                std::cmp::Ordering::Greater => y += 1,
                std::cmp::Ordering::Equal => {
                    common.push((ua[x].1, ub[y].1));
                    x += 1;
                    y += 1;
                }
            }
        }
        let n = common.len();
        if n < self.config.min_common_points {
            return ScaleEstimate::weak(previous, WeakReason::TooFewSamples, n);
        }
        let a = |k: usize| &previous_pair[common[k].0];
        let b = |k: usize| &current_pair[common[k].1];
        let spread_a = rms_spread((0..n).map(|k| &a(k).point));
        let spread_b = rms_spread((0..n).map(|k| &b(k).point));
        let (min_a, min_b) = (
            self.config.min_pair_separation * spread_a,
            self.config.min_pair_separation * spread_b,
        );
        let make_pair = |i: usize, j: usize| -> Option<Pair> {
            let (pa, pb) = (a(i), a(j));
            let (qa, qb) = (b(i), b(j));
            let (da, db) = (dist(&pa.point, &pb.point), dist(&qa.point, &qb.point));
            if !(da > min_a && db > min_b && da > 0.0 && db > 0.0) {
                return None;
            }
            let weight = f64::from(pa.confidence.min(1.0) * pb.confidence.min(1.0))
                * f64::from(qa.confidence.min(1.0) * qb.confidence.min(1.0));
            Some(Pair {
                i: i as u32,
                j: j as u32,
                log_ratio: db.ln() - da.ln(),
                weight: weight.sqrt(),
            })
        };
        // All pairs when few, else random ones (with replacement; duplicates are harmless).
        let total_pairs = n.saturating_mul(n - 1) / 2;
        let mut pairs: Vec<Pair> = Vec::with_capacity(total_pairs.min(self.config.max_pairs));
        if total_pairs <= self.config.max_pairs {
            for i in 0..n {
                for j in i + 1..n {
                    pairs.extend(make_pair(i, j));
                }
            }
        } else {
            let bound = u32::try_from(n).unwrap_or(u32::MAX);
            for _ in 0..self.config.max_pairs {
                let i = self.rng.below(bound) as usize;
                let j = self.rng.below(bound - 1) as usize;
                let j = if j >= i { j + 1 } else { j };
                pairs.extend(make_pair(i.min(j), i.max(j)));
            }
        }
        if pairs.len() < self.config.robust.min_support {
            return ScaleEstimate::weak(previous, WeakReason::TooFewSamples, pairs.len());
        }

        // 1. Consensus of all pairs.
        let mut logs: Vec<LogSample> = pairs
            .iter()
            .map(|p| LogSample {
                value: p.log_ratio,
                weight: p.weight,
            })
            .collect();
        let Some(consensus) = weighted_median(&mut logs) else {
            return ScaleEstimate::weak(previous, WeakReason::TooFewSamples, pairs.len());
        };
        // 2. Point screening: a point's score is the median residual of its pairs.
        let mut per_point: Vec<(u32, f64)> = Vec::with_capacity(2 * pairs.len());
        for p in &pairs {
            let r = (p.log_ratio - consensus).abs();
            per_point.push((p.i, r));
            per_point.push((p.j, r));
        }
        per_point.sort_unstable_by(|x, y| x.0.cmp(&y.0).then(x.1.total_cmp(&y.1)));
        let mut score = vec![f64::INFINITY; n];
        let mut k = 0;
        while k < per_point.len() {
            let mut e = k + 1;
            while e < per_point.len() && per_point[e].0 == per_point[k].0 {
                e += 1;
            }
            score[per_point[k].0 as usize] = per_point[k + (e - k - 1) / 2].1;
            k = e;
        }
        let mut finite_scores: Vec<f64> = score.iter().copied().filter(|s| s.is_finite()).collect();
        finite_scores.sort_unstable_by(f64::total_cmp);
        let median_score = finite_scores
            .get(finite_scores.len() / 2)
            .copied()
            .unwrap_or(0.0);
        let gate = self.config.point_gate
            * (MAD_TO_SIGMA * median_score).max(self.config.robust.min_sigma);
        let inlier_point: Vec<bool> = score.iter().map(|&s| s <= gate).collect();
        let inlier_points = inlier_point.iter().filter(|&&v| v).count();
        // 3. The robust fit on pairs of inlier points.
        logs.clear();
        logs.extend(
            pairs
                .iter()
                .filter(|p| inlier_point[p.i as usize] && inlier_point[p.j as usize])
                .map(|p| LogSample {
                    value: p.log_ratio,
                    weight: p.weight,
                }),
        );
        let support = logs.len();
        if support < self.config.robust.min_support {
            return ScaleEstimate::weak(previous, WeakReason::TooFewSamples, support);
        }
        if (inlier_points as f64) < self.config.robust.min_inlier_fraction * n as f64 {
            let mut e = ScaleEstimate::weak(previous, WeakReason::TooFewInliers, support);
            e.inliers = inlier_points;
            return e;
        }
        let mut scratch = Vec::with_capacity(support);
        let location = robust_location(&mut logs, &self.config.robust, &mut scratch);
        // ln m_k = ln m_{k-1} - ln rho.
        let location = location.map(|l| Location {
            value: previous.ln() - l.value,
            ..l
        });
        let estimate = judge(location, support, previous, &self.config.robust);
        self.scale = estimate.scale;
        estimate
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::*;
    use crate::geometry::So3;

    /// Log-normal relative noise of ~`sigma`.
    fn noisy(rng: &mut Pcg32, v: f64, sigma: f64) -> f64 {
        v * (sigma * rng.normal()).exp()
    }

    #[test]
    fn depth_fit_recovers_a_known_scale_with_30_percent_outliers() {
        let mut rng = Pcg32::new(11);
        let truth = 3.7;
        let mut samples = Vec::new();
        for k in 0..600 {
            let src = 1.0 + 19.0 * rng.next_f64();
            let map = if k % 10 < 3 {
                // Gross outliers, biased to one side so that a mean would be far off.
                truth * src * (1.5 + 3.0 * rng.next_f64())
            } else {
                noisy(&mut rng, truth * src, 0.02)
            };
            samples.push(DepthSample {
                source_depth: src,
                map_depth: map,
                weight: 0.5 + 0.5 * rng.next_f64(),
            });
        }
        let e = fit_depth_scale(&samples, 1.0, &DepthScaleConfig::default().robust);
        assert_eq!(e.verdict, ScaleVerdict::Ok, "{e:?}");
        let err = (e.scale / truth - 1.0).abs();
        println!("depth fit, 30 % outliers: relative scale error {err:.2e}, {e:?}");
        assert!(err < 0.01, "relative error {err}: {e:?}");
        assert!(e.inliers >= 400 && e.inliers <= 440, "{e:?}");
        // The mean ratio (the reference's estimator) is far off on the same data.
        let mean: f64 = samples
            .iter()
            .map(|s| s.map_depth / s.source_depth)
            .sum::<f64>()
            / 600.0;
        assert!((mean / truth - 1.0).abs() > 0.3);
    }

    #[test]
    fn depth_fit_guards() {
        let config = DepthScaleConfig::default().robust;
        let few: Vec<DepthSample> = (0..20)
            .map(|k| DepthSample {
                source_depth: 1.0 + k as f64,
                map_depth: 2.0 * (1.0 + k as f64),
                weight: 1.0,
            })
            .collect();
        let e = fit_depth_scale(&few, 0.8, &config);
        assert_eq!(e.verdict, ScaleVerdict::Weak(WeakReason::TooFewSamples));
        assert_eq!(e.scale, 0.8);
        // Non-finite and non-positive samples do not count as support.
        let mut junk = few.clone();
        junk.extend((0..100).map(|_| DepthSample {
            source_depth: f64::NAN,
            map_depth: 1.0,
            weight: 1.0,
        }));
        assert_eq!(fit_depth_scale(&junk, 0.8, &config).support, 20);
        // Pure noise: enough samples, but the spread guard refuses it.
        let mut rng = Pcg32::new(3);
        let noise: Vec<DepthSample> = (0..200)
            .map(|_| DepthSample {
                source_depth: 1.0 + rng.next_f64(),
                map_depth: 0.1 + 10.0 * rng.next_f64(),
                weight: 1.0,
            })
            .collect();
        let e = fit_depth_scale(&noise, 0.8, &config);
        assert!(matches!(e.verdict, ScaleVerdict::Weak(_)), "{e:?}");
        assert_eq!(e.scale, 0.8);
    }

    #[test]
    fn dense_samples_select_opaque_confident_pixels() {
        let (w, h) = (4, 2);
        let pm = DensePointmap {
            width: w,
            height: h,
            points_a: (0..8).map(|i| [0.0, 0.0, 1.0 + i as f32]).collect(),
            confidence: vec![0.9, 0.0, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9],
        };
        let opacity =
            ImageF32::from_planar(w, h, 1, vec![1.0, 1.0, 0.5, 0.96, 1.0, 1.0, 1.0, 1.0]).unwrap();
        let depth =
            ImageF32::from_planar(w, h, 1, vec![2.0, 2.0, 2.0, 1.92, 0.0, 2.0, 2.0, 2.0]).unwrap();
        let mut out = Vec::new();
        collect_dense_depth_samples(
            &pm,
            &depth,
            &opacity,
            &DepthScaleConfig::default(),
            &mut out,
        )
        .unwrap();
        // Pixel 1: zero confidence; 2: transparent; 4: zero depth.
        assert_eq!(out.len(), 5);
        assert!((out[1].map_depth - 2.0).abs() < 1e-6 && out[1].source_depth == 4.0);
        let bad = ImageF32::zeros(3, 2, 1).unwrap();
        assert!(
            collect_dense_depth_samples(
                &pm,
                &bad,
                &opacity,
                &DepthScaleConfig::default(),
                &mut out
            )
            .is_err()
        );
        assert_eq!(
            rendered_depth_at(&depth, &opacity, [3.2, -0.3], 0.95),
            Some(2.0)
        );
        assert_eq!(rendered_depth_at(&depth, &opacity, [2.0, 0.0], 0.95), None);
        assert_eq!(rendered_depth_at(&depth, &opacity, [4.0, 0.0], 0.95), None);
    }

    /// Scene points and their coordinates in pair `k`'s camera frame and units.
    struct Script {
        world: Vec<Vector3<f64>>,
    }

    impl Script {
        fn new(n: usize, rng: &mut Pcg32) -> Self {
            let world = (0..n)
                .map(|_| {
                    Vector3::new(
                        20.0 * rng.next_f64() - 10.0,
                        4.0 * rng.next_f64() - 2.0,
                        5.0 + 30.0 * rng.next_f64(),
                    )
                })
                .collect();
            Self { world }
        }

        /// Pair with scale `s`, pose `(rotation, t)`, tracks `ids`; with `bad`, the 30 % of
        /// tracks with `id % 10 < 3` are displaced by metres (differently in every pair: outliers),
        /// the rest get relative noise `noise`.
        #[allow(clippy::too_many_arguments)]
        fn pair(
            &self,
            s: f64,
            omega: Vector3<f64>,
            t: Vector3<f64>,
            ids: std::ops::Range<usize>,
            bad: bool,
            noise: f64,
            rng: &mut Pcg32,
        ) -> Vec<ScalePoint> {
            let r = So3::exp(&omega);
            ids.map(|id| {
                let mut x = r.act(&self.world[id]) + t;
                if bad && id % 10 < 3 {
                    x += Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 5.0;
                } else {
                    x *= (noise * rng.normal()).exp();
                }
                let x = x * s;
                ScalePoint {
                    track_id: id as u64 + 1000,
                    point: [x.x, x.y, x.z],
                    confidence: (0.5 + 0.5 * rng.next_f64()) as f32,
                }
            })
            .collect()
        }
    }

    #[test]
    fn chained_mode_composes_over_three_pairs() {
        let mut rng = Pcg32::new(5);
        let script = Script::new(420, &mut rng);
        let scales = [1.0, 2.5, 0.7, 1.8];
        let pairs: Vec<Vec<ScalePoint>> = scales
            .iter()
            .enumerate()
            .map(|(k, &s)| {
                let kf = k as f64;
                // Tracks 40 k .. 40 k + 300: consecutive pairs share 260 points.
                script.pair(
                    s,
                    Vector3::new(0.01 * kf, 0.05 * kf, -0.02 * kf),
                    Vector3::new(0.3 * kf, 0.0, -1.5 * kf),
                    40 * k..40 * k + 300,
                    false,
                    0.0,
                    &mut rng,
                )
            })
            .collect();
        let mut mapper = ChainedScaleMapper::new(ChainedScaleConfig::default(), 2.0).unwrap();
        for k in 1..4 {
            let e = mapper.update(&pairs[k - 1], &pairs[k]);
            assert_eq!(e.verdict, ScaleVerdict::Ok, "step {k}: {e:?}");
            // m_k = m_0 s_0 / s_k.
            let expected = 2.0 * scales[0] / scales[k];
            assert!(
                (e.scale / expected - 1.0).abs() < 1e-9,
                "step {k}: {} vs {expected}",
                e.scale
            );
            assert_eq!(mapper.scale(), e.scale);
        }
    }

    #[test]
    fn chained_mode_is_robust_to_30_percent_bad_points() {
        let mut errors = Vec::new();
        for seed in 0..3 {
            let mut rng = Pcg32::new(100 + seed);
            let script = Script::new(500, &mut rng);
            let a = script.pair(
                1.3,
                Vector3::zeros(),
                Vector3::zeros(),
                0..400,
                true,
                0.005,
                &mut rng,
            );
            let b = script.pair(
                0.45,
                Vector3::new(0.0, 0.1, 0.0),
                Vector3::new(0.0, 0.0, -2.0),
                50..450,
                true,
                0.005,
                &mut rng,
            );
            let mut mapper = ChainedScaleMapper::new(
                ChainedScaleConfig {
                    seed,
                    ..Default::default()
                },
                1.0,
            )
            .unwrap();
            let e = mapper.update(&a, &b);
            assert_eq!(e.verdict, ScaleVerdict::Ok, "{e:?}");
            errors.push((e.scale / (1.3 / 0.45) - 1.0).abs());
        }
        println!("chained step, 30 % bad points: relative errors {errors:?}");
        assert!(errors.iter().all(|&e| e < 0.01), "{errors:?}");
    }

    #[test]
    fn chained_guard_keeps_the_previous_scale() {
        let mut rng = Pcg32::new(9);
        let script = Script::new(100, &mut rng);
        let a = script.pair(
            1.0,
            Vector3::zeros(),
            Vector3::zeros(),
            0..50,
            false,
            0.0,
            &mut rng,
        );
        // Only 5 tracks in common.
        let b = script.pair(
            2.0,
            Vector3::zeros(),
            Vector3::zeros(),
            45..95,
            false,
            0.0,
            &mut rng,
        );
        let mut mapper = ChainedScaleMapper::new(ChainedScaleConfig::default(), 1.5).unwrap();
        let e = mapper.update(&a, &b);
        assert_eq!(e.verdict, ScaleVerdict::Weak(WeakReason::TooFewSamples));
        assert_eq!(e.support, 5);
        assert_eq!((e.scale, mapper.scale()), (1.5, 1.5));
        // No common point at all (the reference crashes here).
        let e = mapper.update(&a, &[]);
        assert_eq!(e.verdict, ScaleVerdict::Weak(WeakReason::TooFewSamples));
        // Repeated ids are ambiguous and ignored.
        let mut dup = a.clone();
        for p in dup.iter_mut() {
            p.track_id = 7;
        }
        assert_eq!(mapper.update(&dup, &a).support, 0);
    }

    #[test]
    fn invalid_configs_name_their_field() {
        let c = ChainedScaleConfig {
            min_common_points: 1,
            ..Default::default()
        };
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("min_common_points")
        );
        let c = ChainedScaleConfig {
            robust: RobustScaleConfig {
                huber_k: 0.0,
                ..RobustScaleConfig::with_min_support(20)
            },
            ..Default::default()
        };
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("mapping.chained_scale.robust.huber_k")
        );
        let d = DepthScaleConfig {
            min_opacity: 0.0,
            ..Default::default()
        };
        assert!(
            d.validate()
                .unwrap_err()
                .to_string()
                .contains("min_opacity")
        );
        assert!(ChainedScaleMapper::new(ChainedScaleConfig::default(), 0.0).is_err());
        DepthScaleConfig::default().validate().unwrap();
        ChainedScaleConfig::default().validate().unwrap();
    }
}
