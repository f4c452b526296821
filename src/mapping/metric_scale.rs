//! The map's metric scale from the camera's known height above the road.
//!
//! Each keyframe's road plane (`super::road_plane`, fitted after its bundle adjustment) gives the
//! camera's height in map units, `h_k`; with the mounted height `H` in metres, `r_k = H / h_k` is
//! how many metres one map unit is at that keyframe. The estimator keeps the logs of the newest
//! `window` ratios (in the map's current units) and decides when the map's gauge changes:
//!
//! 1. **The first fix.** Nothing happens until `min_planes` keyframes have an accepted plane and
//!    the ratios agree (robust spread `1.4826 MAD(ln r) <= max_spread`). Then the whole state is
//!    scaled by their median at once: the map becomes metric (a consumer sees one jump, flagged
//!    by the status's `metric` turning on).
//! 2. **Following.** A monocular map's scale drifts. After the fix, each accepted plane may move
//!    the gauge by at most `max_step` (relative; 1 % by default, about the frame-to-frame speed
//!    noise of a car, so it does not read as motion) towards the median of the window, and only
//!    when the window agrees as above and the correction exceeds `deadband`.
//!
//! A keyframe without an accepted plane (road hidden by a truck, a wall, a crest) adds nothing:
//! the scale holds, and the refusal is counted by its reason.

use std::collections::{BTreeMap, VecDeque};

use crate::error::{Error, Result};

/// When the map's gauge moves (module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MetricScaleConfig {
    /// The camera's height above the road, metres.
    pub camera_height_m: f64,
    /// Accepted planes needed before the first fix.
    pub min_planes: usize,
    /// The newest ratios kept.
    pub window: usize,
    /// Largest robust spread of `ln r` over the window for any change.
    pub max_spread: f64,
    /// Largest relative change per accepted plane after the first fix.
    pub max_step: f64,
    /// Smaller corrections than this (relative) are not applied.
    pub deadband: f64,
}

impl MetricScaleConfig {
    /// The defaults for a camera `camera_height_m` above the road.
    pub fn new(camera_height_m: f64) -> Self {
        Self {
            camera_height_m,
            min_planes: 3,
            window: 12,
            max_spread: 0.06,
            max_step: 0.01,
            deadband: 0.002,
        }
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        if !(self.camera_height_m.is_finite() && self.camera_height_m > 0.0) {
            return Err(Error::invalid(
                "metric_scale.camera_height_m",
                format!("{} is not finite and > 0", self.camera_height_m),
            ));
        }
        if self.min_planes == 0 || self.window < self.min_planes {
            return Err(Error::invalid(
                "metric_scale.window",
                format!(
                    "window {} and min_planes {} need 0 < min_planes <= window",
                    self.window, self.min_planes
                ),
            ));
        }
        for (name, v) in [
            ("metric_scale.max_spread", self.max_spread),
            ("metric_scale.max_step", self.max_step),
            ("metric_scale.deadband", self.deadband),
        ] {
            if !(v.is_finite() && v > 0.0 && v < 1.0) {
                return Err(Error::invalid(name, format!("{v} is not in (0, 1)")));
            }
        }
        Ok(())
    }
}

/// What the estimator knows now (for the status).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MetricScaleStatus {
    /// Whether the first fix was applied (the map is in metres).
    pub metric: bool,
    /// Metres per map unit by the window's median (about 1 once metric); `None` before any plane.
    pub estimate: Option<f64>,
    /// The window's robust spread of `ln r` (a relative spread); `None` with fewer than two planes.
    pub spread: Option<f64>,
    /// Keyframes with an accepted road plane.
    pub planes_accepted: u64,
    /// Keyframes whose plane was refused, by reason.
    pub planes_refused: BTreeMap<&'static str, u64>,
    /// Gauge changes applied (the first fix included).
    pub changes: u64,
}

/// The running estimate and its decisions (module docs).
#[derive(Debug, Clone)]
pub struct MetricScaleEstimator {
    config: MetricScaleConfig,
    /// `ln(H / h_k)` of the newest accepted planes, in the map's current units.
    log_ratios: VecDeque<f64>,
    status: MetricScaleStatus,
}

impl MetricScaleEstimator {
    /// An estimator with no observation.
    ///
    /// # Errors
    /// The config's validation errors.
    pub fn new(config: MetricScaleConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self {
            config,
            log_ratios: VecDeque::new(),
            status: MetricScaleStatus::default(),
        })
    }

    /// An estimator continuing a map that is already metric (a restored session).
    pub fn already_metric(config: MetricScaleConfig) -> Result<Self> {
        let mut e = Self::new(config)?;
        e.status.metric = true;
        Ok(e)
    }

    /// What it knows now.
    pub fn status(&self) -> MetricScaleStatus {
        let mut s = self.status.clone();
        s.estimate = self.median().map(f64::exp);
        s.spread = self.spread();
        s
    }

    /// Whether the first fix was applied.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn is_metric(&self) -> bool {
        self.status.metric
    }

    /// A keyframe's accepted plane: the camera `height` map units above it. Returns the factor
    /// the map's lengths should be multiplied by now, if any (then call [`Self::applied`]).
    pub fn observe_plane(&mut self, height: f64) -> Option<f64> {
        if !(height.is_finite() && height > 0.0) {
            self.observe_refusal("bad_height");
            return None;
        }
        self.status.planes_accepted += 1;
        self.log_ratios
            .push_back((self.config.camera_height_m / height).ln());
        while self.log_ratios.len() > self.config.window {
            self.log_ratios.pop_front();
        }
        self.decide()
    }

    /// A keyframe whose plane was refused (`kind`: the refusal's short name).
    pub fn observe_refusal(&mut self, kind: &'static str) {
        *self.status.planes_refused.entry(kind).or_insert(0) += 1;
    }

    /// The map's lengths were multiplied by `factor`: the stored ratios follow, and the first
    /// change makes the map metric.
    pub fn applied(&mut self, factor: f64) {
        let ln = factor.ln();
        for r in &mut self.log_ratios {
            *r -= ln;
        }
        self.status.metric = true;
        self.status.changes += 1;
    }

    fn decide(&self) -> Option<f64> {
        let c = &self.config;
        if self.log_ratios.len() < c.min_planes {
            return None;
        }
        let spread = self.spread()?;
        if spread > c.max_spread {
            tracing::debug!(
                spread,
                max = c.max_spread,
                "road-plane scales disagree; no change"
            );
            return None;
        }
        let median = self.median()?;
        if !self.status.metric {
            return Some(median.exp());
        }
        if median.abs() < c.deadband.ln_1p() {
            return None;
        }
        let limit = c.max_step.ln_1p();
        Some(median.clamp(-limit, limit).exp())
    }

    fn median(&self) -> Option<f64> {
        median(self.log_ratios.iter().copied().collect())
    }

    fn spread(&self) -> Option<f64> {
        if self.log_ratios.len() < 2 {
            return None;
        }
        let m = self.median()?;
        median(self.log_ratios.iter().map(|r| (r - m).abs()).collect()).map(|mad| 1.4826 * mad)
    }
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn estimator() -> MetricScaleEstimator {
        MetricScaleEstimator::new(MetricScaleConfig::new(1.65)).unwrap()
    }

    #[test]
    fn first_fix_waits_for_agreeing_planes_then_jumps_to_their_median() {
        let mut e = estimator();
        // The map's unit is 8.25 m: the camera sits 0.2 units above the road.
        assert_eq!(e.observe_plane(0.2), None);
        assert_eq!(e.observe_plane(0.202), None);
        let f = e
            .observe_plane(0.199)
            .expect("three agreeing planes fix the scale");
        assert!((f - 1.65 / 0.2).abs() < 1e-9, "{f}");
        assert!(!e.is_metric());
        e.applied(f);
        assert!(e.is_metric());
        let s = e.status();
        assert!((s.estimate.unwrap() - 1.0).abs() < 1e-9);
        assert_eq!(s.planes_accepted, 3);
        assert_eq!(s.changes, 1);
    }

    #[test]
    fn disagreeing_planes_change_nothing() {
        let mut e = estimator();
        for h in [0.2, 0.3, 0.15, 0.25] {
            assert_eq!(e.observe_plane(h), None, "h {h}");
        }
        assert!(e.status().spread.unwrap() > 0.06);
    }

    #[test]
    fn after_the_fix_corrections_are_rate_limited() {
        let mut e = estimator();
        for _ in 0..3 {
            if let Some(f) = e.observe_plane(0.2) {
                e.applied(f);
            }
        }
        assert!(e.is_metric());
        // The map's scale has drifted 5 %: heights now read 1.65 x 1.05 m.
        let mut total = 1.0;
        for _ in 0..12 {
            if let Some(f) = e.observe_plane(1.65 * 1.05 * total) {
                assert!((f.ln().abs() - 0.01f64.ln_1p()).abs() < 1e-12 || f.ln().abs() < 0.0101);
                e.applied(f);
                total *= f;
            }
        }
        // It converges towards 1 / 1.05 but never jumped.
        assert!((total * 1.05 - 1.0).abs() < 0.011, "total {total}");
    }

    #[test]
    fn refusals_hold_the_scale_and_are_counted() {
        let mut e = estimator();
        for _ in 0..3 {
            if let Some(f) = e.observe_plane(0.2) {
                e.applied(f);
            }
        }
        let before = e.status();
        for _ in 0..20 {
            e.observe_refusal("tilted");
        }
        e.observe_refusal("weak_support");
        let after = e.status();
        assert_eq!(after.estimate, before.estimate);
        assert_eq!(after.changes, before.changes);
        assert_eq!(after.planes_refused.get("tilted"), Some(&20));
        assert_eq!(after.planes_refused.get("weak_support"), Some(&1));
    }

    #[test]
    fn bad_configs_are_refused() {
        assert!(MetricScaleEstimator::new(MetricScaleConfig::new(0.0)).is_err());
        let mut c = MetricScaleConfig::new(1.5);
        c.window = 2;
        assert!(MetricScaleEstimator::new(c).is_err());
        c = MetricScaleConfig::new(1.5);
        c.max_step = 0.0;
        assert!(MetricScaleEstimator::new(c).is_err());
    }
}
