//! The robust statistics both scale estimators share: a weighted location estimate of log ratios
//! (weighted median, a robust sigma from the weighted MAD, then Huber IRLS with a hard outlier
//! gate) and the guards that decide whether its result can be trusted ([`ScaleEstimate`],
//! [`ScaleVerdict`]).
//!
//! Scales are estimated in the log domain: a ratio's error is relative, so `ln` makes it additive
//! and symmetric (half the scale is as wrong as twice it), and a location estimate of `ln ratio`
//! is the scale's.

use crate::error::{Error, Result};

/// 1.4826 x MAD estimates a normal distribution's sigma.
pub(super) const MAD_TO_SIGMA: f64 = 1.482_602_218_505_602;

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
    pub(super) fn weak(previous: f64, reason: WeakReason, support: usize) -> Self {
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
pub(super) struct LogSample {
    pub(super) value: f64,
    pub(super) weight: f64,
}

/// Weighted median of `samples` (sorted in place by value); `None` when empty or weightless.
pub(super) fn weighted_median(samples: &mut [LogSample]) -> Option<f64> {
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
pub(super) struct Location {
    pub(super) value: f64,
    pub(super) sigma: f64,
    pub(super) inliers: usize,
}

/// Weighted median, robust sigma from the weighted MAD, then Huber IRLS with a hard gate.
/// `samples` must be finite with positive weights; `scratch` is reused.
pub(super) fn robust_location(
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
pub(super) fn judge(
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
