//! The map's metric scale from the camera's known height above the road.
//!
//! Each keyframe's road plane (`super::road_plane`, fitted after its bundle adjustment) gives the
//! camera's height in map units, `h_k`; with the mounted height `H` in metres, `r_k = H / h_k` is
//! how many metres one map unit is at that keyframe. The estimator keeps the logs of the newest
//! `window` ratios (in the map's current units) and decides when the map's gauge changes:
//!
//! 1. **The first fix.** Nothing happens until `min_planes` keyframes have an accepted plane and
//!    their median is known well enough: its relative standard error, `1.2533 s / sqrt(n)` with
//!    `s = 1.4826 MAD(ln r)` the robust spread of one plane's ratio, is at most
//!    `max_standard_error`. (Single planes scatter by 15-20 % on the maps the `ci` preset makes
//!    of KITTI at quarter resolution while their median lands within a few percent, so the gate
//!    is on the median's error, not on each plane's.) Then the whole state is scaled by the
//!    median at once: the map becomes metric (a consumer sees one jump, flagged by the status's
//!    `metric` turning on).
//! 2. **Following.** A monocular map's scale drifts. After the fix, each accepted plane may move
//!    the gauge by at most `max_step` (relative; 1 % by default, about the frame-to-frame speed
//!    noise of a car, so it does not read as motion) towards the median of the window, and only
//!    when the median is known as above and the correction exceeds `deadband`.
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
    /// Largest relative standard error of the window's median for any change.
    pub max_standard_error: f64,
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
            min_planes: 6,
            window: 40,
            max_standard_error: 0.05,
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
            ("metric_scale.max_standard_error", self.max_standard_error),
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
        let se = self.standard_error()?;
        if se > c.max_standard_error {
            tracing::debug!(
                standard_error = se,
                max = c.max_standard_error,
                planes = self.log_ratios.len(),
                "the road planes' median is not known well enough yet; no change"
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

    /// The median's relative standard error (asymptotic, `sqrt(pi / 2) s / sqrt(n)`).
    fn standard_error(&self) -> Option<f64> {
        let n = self.log_ratios.len() as f64;
        self.spread().map(|s| 1.2533 * s / n.sqrt())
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

    /// Six planes at 0.2 map units: the first fix.
    fn fixed() -> MetricScaleEstimator {
        let mut e = estimator();
        for _ in 0..6 {
            if let Some(f) = e.observe_plane(0.2) {
                e.applied(f);
            }
        }
        assert!(e.is_metric());
        e
    }

    #[test]
    fn first_fix_waits_for_agreeing_planes_then_jumps_to_their_median() {
        let mut e = estimator();
        // The map's unit is 8.25 m: the camera sits 0.2 units above the road.
        for h in [0.2, 0.202, 0.199, 0.201, 0.2] {
            assert_eq!(e.observe_plane(h), None, "fewer than six planes");
        }
        let f = e
            .observe_plane(0.198)
            .expect("six agreeing planes fix the scale");
        assert!((f / (1.65 / 0.2) - 1.0).abs() < 0.005, "{f}");
        assert!(!e.is_metric());
        e.applied(f);
        assert!(e.is_metric());
        let s = e.status();
        assert!((s.estimate.unwrap() - 1.0).abs() < 1e-9);
        assert_eq!(s.planes_accepted, 6);
        assert_eq!(s.changes, 1);
    }

    #[test]
    fn scattered_planes_wait_until_their_median_is_known() {
        let mut e = estimator();
        // Planes scattered by up to 20 % around 0.2 (deterministic).
        let h = |i: usize| {
            let sign = if i % 2 == 0 { 1.0 } else { -1.0 };
            0.2 * (1.0 + 0.2 * sign * ((i % 5) as f64 / 4.0))
        };
        let mut fixed_at = None;
        for i in 0..40 {
            if let Some(f) = e.observe_plane(h(i)) {
                fixed_at = Some((i + 1, f));
                break;
            }
        }
        let (n, f) = fixed_at.expect("enough planes pin the median down");
        let s = e.status().spread.unwrap();
        assert!(n > 6, "fixed after {n} planes with a spread of {s}");
        assert!(1.2533 * s / (n as f64).sqrt() <= 0.05);
        assert!((f / (1.65 / 0.2) - 1.0).abs() < 0.05, "factor {f}");
    }

    #[test]
    fn after_the_fix_corrections_are_rate_limited() {
        let mut e = fixed();
        // The map's scale has drifted 5 %: heights now read 1.05 x 1.65 map units (after a
        // change by f, every height reads f times longer).
        let mut total = 1.0;
        for _ in 0..60 {
            if let Some(f) = e.observe_plane(1.65 * 1.05 * total) {
                assert!(f.ln().abs() <= 0.01f64.ln_1p() + 1e-12, "step {f}");
                e.applied(f);
                total *= f;
            }
        }
        // It converges towards 1 / 1.05 but never jumped.
        assert!((total * 1.05 - 1.0).abs() < 0.011, "total {total}");
    }

    #[test]
    fn refusals_hold_the_scale_and_are_counted() {
        let mut e = fixed();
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
        c.window = 5;
        assert!(MetricScaleEstimator::new(c).is_err());
        c = MetricScaleConfig::new(1.5);
        c.max_step = 0.0;
        assert!(MetricScaleEstimator::new(c).is_err());
    }
}
