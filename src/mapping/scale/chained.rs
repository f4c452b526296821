//! The paper's chained scale mapper (eq. 9-10, [`ChainedScaleMapper`]; paper mode and its
//! ablation). For points seen in both the previous pair `(k-1, k)` and the current pair
//! `(k, k+1)`, distance ratios `rho_ij = |X'_i - X'_j| / |X_i - X_j|` measure the current pair's
//! scale relative to the previous one, and `S_k = S_{k-1} rho` chains them.
//!
//! # What the reference code gets wrong in eq. 9-10, and what is done instead
//! - One anchor: every distance goes to the first common match, so one bad anchor corrupts the
//!   whole estimate. Here: many random pairs `(i, j)` (all pairs when there are few).
//! - Plain mean, no outlier rejection (the median is computed and unused). Here: points whose
//!   pairs disagree with the consensus are rejected first (a bad point spoils every pair it is in,
//!   so pair-level robustness alone is not enough at 30 % bad points), then the weighted median
//!   and Huber IRLS of the log ratios with a gate ([`super::robust`]).
//! - No confidence: here a pair weighs the geometric mean of `c_i c_j` over the two pairs.
//! - No guard: with fewer than 2 common matches the reference crashes (an index into an empty
//!   array). Here: a minimum support, a minimum inlier fraction and a maximum spread; failing any,
//!   the previous scale is kept and the verdict is
//!   [`ScaleVerdict::Weak`](super::ScaleVerdict::Weak).
//! - Matching by exact pixel equality in the shared frame: here by persistent track id (a DUSt3R
//!   caller without tracks can use the shared frame's pixel index `y W + x` as the id, which is
//!   the reference's rule).
//!
//! The mapper's `m_k` multiplies the pair's points (the paper's `S_k`, which divides them, is
//! `m_0 / m_k`; module docs of [`super`]).

use crate::error::{Error, Result};
use crate::rng::Pcg32;

use super::robust::{
    Location, LogSample, MAD_TO_SIGMA, RobustScaleConfig, ScaleEstimate, WeakReason, judge,
    robust_location, weighted_median,
};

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
    /// The map's lengths were multiplied by `factor`: so is the running scale.
    pub fn rescale(&mut self, factor: f64) {
        self.scale *= factor;
    }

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
