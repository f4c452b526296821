//! A small generic RANSAC driver: seeded, MSAC-scored, with an adaptive iteration count.
//!
//! A problem supplies a minimal solver (which may return several models per sample, as P3P and the
//! 5-point solver do) and a per-datum residual. Every model of every sample is scored with MSAC's
//! truncated quadratic cost `sum_i min(r_i^2, threshold^2)` (Torr & Zisserman 2000), which ranks
//! models with equal inlier counts by how well they fit, and the number of iterations shrinks as
//! the best inlier ratio `w` grows: `N = log(1 - p) / log(1 - w^s)` (Fischler & Bolles 1981).
//!
//! Determinism: the only randomness is a private PCG32 generator (`crate::rng::Pcg32`) seeded
//! from [`RansacConfig::seed`].

use crate::error::{Error, Result};
use crate::rng::Pcg32;

/// Settings of one RANSAC run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RansacConfig {
    /// Inlier threshold on [`RansacProblem::residual`] (same units).
    pub threshold: f64,
    /// Probability that at least one all-inlier sample is drawn, in (0, 1).
    pub confidence: f64,
    /// Hard cap on the number of samples drawn (invalid samples count too).
    pub max_iterations: usize,
    /// Samples drawn even when the adaptive count says fewer suffice.
    pub min_iterations: usize,
    /// Seed of the sampler.
    pub seed: u64,
}

impl Default for RansacConfig {
    fn default() -> Self {
        Self {
            threshold: 1.0,
            confidence: 0.999,
            max_iterations: 1000,
            min_iterations: 10,
            seed: 0x5eed,
        }
    }
}

impl RansacConfig {
    /// Checks the ranges; errors name the field.
    pub fn validate(&self) -> Result<()> {
        if !(self.threshold.is_finite() && self.threshold > 0.0) {
            return Err(Error::invalid(
                "ransac.threshold",
                format!("{} is not a finite value > 0", self.threshold),
            ));
        }
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            return Err(Error::invalid(
                "ransac.confidence",
                format!("{} is not in (0, 1)", self.confidence),
            ));
        }
        if self.max_iterations == 0 {
            return Err(Error::invalid("ransac.max_iterations", "must be > 0"));
        }
        if self.min_iterations > self.max_iterations {
            return Err(Error::invalid(
                "ransac.min_iterations",
                format!(
                    "{} exceeds max_iterations {}",
                    self.min_iterations, self.max_iterations
                ),
            ));
        }
        Ok(())
    }
}

/// A robust estimation problem: data indexed `0..num_data()`, a minimal solver and a residual.
pub trait RansacProblem {
    /// The estimated model (a pose, an essential matrix, ...).
    type Model: Clone;

    /// Number of data (correspondences).
    fn num_data(&self) -> usize;

    /// Size of a minimal sample.
    fn sample_size(&self) -> usize;

    /// Cheap test that a sample can give a model (e.g. its points are not collinear).
    fn sample_is_valid(&self, _sample: &[usize]) -> bool {
        true
    }

    /// Fits the models of a minimal sample and appends them to `models` (possibly none).
    fn fit(&self, sample: &[usize], models: &mut Vec<Self::Model>);

    /// The non-negative residual of datum `i` under `model`, in the units of the threshold.
    /// Return `f64::INFINITY` for a datum the model cannot explain at all (behind a camera).
    fn residual(&self, model: &Self::Model, i: usize) -> f64;
}

/// The best model found and its consensus set.
#[derive(Debug, Clone)]
pub struct RansacOutput<M> {
    /// The model with the lowest MSAC cost.
    pub model: M,
    /// `inliers[i]` is true when datum `i`'s residual is below the threshold.
    pub inliers: Vec<bool>,
    /// Number of `true` entries in `inliers`.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub num_inliers: usize,
    /// Samples drawn.
    pub iterations: usize,
}

/// Runs RANSAC on `problem`.
///
/// Errors: an invalid config; fewer data than a minimal sample (`degenerate`); no sample produced a
/// model with at least `sample_size` inliers (`degenerate`).
pub fn ransac<P: RansacProblem>(
    problem: &P,
    config: &RansacConfig,
) -> Result<RansacOutput<P::Model>> {
    config.validate()?;
    let n = problem.num_data();
    let s = problem.sample_size();
    if s == 0 {
        return Err(Error::invalid("ransac sample size", "must be > 0"));
    }
    if n < s {
        return Err(Error::degenerate(
            "ransac",
            format!("{n} data, a minimal sample needs {s}"),
        ));
    }
    let th2 = config.threshold * config.threshold;
    let mut rng = Pcg32::new(config.seed);
    let mut sample = vec![0usize; s];
    let mut models: Vec<P::Model> = Vec::new();
    let mut best: Option<(P::Model, f64, usize)> = None;
    let mut needed = config.max_iterations;
    let mut iterations = 0;
    while iterations < needed.max(config.min_iterations) && iterations < config.max_iterations {
        iterations += 1;
        rng.sample_distinct(n, &mut sample);
        if !problem.sample_is_valid(&sample) {
            continue;
        }
        models.clear();
        problem.fit(&sample, &mut models);
        for model in models.drain(..) {
            let best_cost = best.as_ref().map_or(f64::INFINITY, |b| b.1);
            let mut cost = 0.0;
            let mut count = 0;
            for i in 0..n {
                let r = problem.residual(&model, i);
                let r2 = r * r;
                if r2 < th2 {
                    cost += r2;
                    count += 1;
                } else {
                    cost += th2;
                }
                // Early exit: this model can no longer beat the best one.
                if cost >= best_cost {
                    break;
                }
            }
            if cost < best_cost {
                needed = adaptive_iterations(count, n, s, config.confidence);
                best = Some((model, cost, count));
            }
        }
    }
    let Some((model, _, _)) = best else {
        return Err(Error::degenerate(
            "ransac",
            format!("no valid model in {iterations} samples of {n} data"),
        ));
    };
    let inliers: Vec<bool> = (0..n)
        .map(|i| problem.residual(&model, i) < config.threshold)
        .collect();
    let num_inliers = inliers.iter().filter(|&&b| b).count();
    if num_inliers < s {
        return Err(Error::degenerate(
            "ransac",
            format!("best model has {num_inliers} inliers, fewer than a minimal sample ({s})"),
        ));
    }
    tracing::trace!(iterations, num_inliers, n, "ransac done");
    Ok(RansacOutput {
        model,
        inliers,
        num_inliers,
        iterations,
    })
}

/// Samples needed to draw one all-inlier sample of size `s` with probability `p`, when `count`
/// of `n` data are inliers.
pub fn adaptive_iterations(count: usize, n: usize, s: usize, p: f64) -> usize {
    if n == 0 {
        return usize::MAX;
    }
    let w = count as f64 / n as f64;
    let ws = w.powi(s as i32);
    if ws >= 1.0 {
        return 1;
    }
    if ws <= f64::MIN_POSITIVE {
        return usize::MAX;
    }
    let k = (1.0 - p).ln() / (1.0 - ws).ln();
    if k.is_finite() && k < usize::MAX as f64 {
        k.ceil().max(1.0) as usize
    } else {
        usize::MAX
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Line fitting y = a x + b: a two-point minimal solver.
    struct Line {
        pts: Vec<(f64, f64)>,
    }

    impl RansacProblem for Line {
        type Model = (f64, f64);
        fn num_data(&self) -> usize {
            self.pts.len()
        }
        fn sample_size(&self) -> usize {
            2
        }
        fn sample_is_valid(&self, s: &[usize]) -> bool {
            (self.pts[s[0]].0 - self.pts[s[1]].0).abs() > 1e-9
        }
        fn fit(&self, s: &[usize], models: &mut Vec<(f64, f64)>) {
            let (x0, y0) = self.pts[s[0]];
            let (x1, y1) = self.pts[s[1]];
            let a = (y1 - y0) / (x1 - x0);
            models.push((a, y0 - a * x0));
        }
        fn residual(&self, m: &(f64, f64), i: usize) -> f64 {
            let (x, y) = self.pts[i];
            (m.0 * x + m.1 - y).abs()
        }
    }

    fn line_data(seed: u64, n: usize, outlier_ratio: f64) -> (Line, Vec<bool>) {
        let mut rng = Pcg32::new(seed);
        let mut truth = Vec::new();
        let pts = (0..n)
            .map(|_| {
                let x = rng.next_f64() * 10.0;
                if rng.next_f64() < outlier_ratio {
                    truth.push(false);
                    (x, rng.next_f64() * 100.0 - 50.0)
                } else {
                    truth.push(true);
                    (x, 2.0 * x - 3.0 + 0.01 * rng.normal())
                }
            })
            .collect();
        (Line { pts }, truth)
    }

    #[test]
    fn fits_a_line_with_60_percent_outliers() {
        let (problem, truth) = line_data(7, 500, 0.6);
        let config = RansacConfig {
            threshold: 0.05,
            ..Default::default()
        };
        let out = ransac(&problem, &config).expect("ransac");
        assert!((out.model.0 - 2.0).abs() < 0.01, "{:?}", out.model);
        assert!((out.model.1 + 3.0).abs() < 0.05, "{:?}", out.model);
        let agree = out
            .inliers
            .iter()
            .zip(truth.iter())
            .filter(|(a, b)| a == b)
            .count();
        assert!(agree as f64 > 0.98 * 500.0, "agreement {agree}/500");
        // The adaptive count stops far below the cap: s = 2, w ~ 0.4 needs ~40 samples.
        assert!(out.iterations < 200, "{} iterations", out.iterations);
    }

    #[test]
    fn same_seed_same_result_other_seed_same_answer() {
        let (problem, _) = line_data(11, 300, 0.5);
        let c1 = RansacConfig {
            threshold: 0.05,
            seed: 1,
            ..Default::default()
        };
        let a = ransac(&problem, &c1).expect("a");
        let b = ransac(&problem, &c1).expect("b");
        assert_eq!(a.model, b.model);
        assert_eq!(a.iterations, b.iterations);
        let c = ransac(&problem, &RansacConfig { seed: 2, ..c1 }).expect("c");
        assert!((a.model.0 - c.model.0).abs() < 0.01);
    }

    #[test]
    fn errors_instead_of_models() {
        let (problem, _) = line_data(3, 1, 0.0);
        assert!(matches!(
            ransac(&problem, &RansacConfig::default()),
            Err(Error::Degenerate { .. })
        ));
        let (problem, _) = line_data(3, 50, 0.0);
        for bad in [
            RansacConfig {
                threshold: -1.0,
                ..Default::default()
            },
            RansacConfig {
                confidence: 1.0,
                ..Default::default()
            },
            RansacConfig {
                max_iterations: 0,
                min_iterations: 0,
                ..Default::default()
            },
        ] {
            assert!(matches!(
                ransac(&problem, &bad),
                Err(Error::InvalidInput { .. })
            ));
        }
        // All x equal: every sample is invalid, so no model.
        let same_x = Line {
            pts: vec![(1.0, 0.0); 20],
        };
        assert!(matches!(
            ransac(&same_x, &RansacConfig::default()),
            Err(Error::Degenerate { .. })
        ));
    }

    #[test]
    fn adaptive_count_matches_closed_form() {
        // w = 0.5, s = 3, p = 0.99: log(0.01) / log(0.875) = 34.49 -> 35.
        assert_eq!(adaptive_iterations(50, 100, 3, 0.99), 35);
        assert_eq!(adaptive_iterations(100, 100, 3, 0.99), 1);
        assert_eq!(adaptive_iterations(0, 100, 3, 0.99), usize::MAX);
    }

    #[test]
    fn rng_is_uniform_enough() {
        let mut rng = Pcg32::new(42);
        let mut hist = [0usize; 10];
        for _ in 0..100_000 {
            hist[rng.below(10) as usize] += 1;
        }
        for h in hist {
            assert!((9_500..10_500).contains(&h), "{hist:?}");
        }
        let mut s = [0usize; 5];
        rng.sample_distinct(5, &mut s);
        let mut sorted = s;
        sorted.sort_unstable();
        assert_eq!(sorted, [0, 1, 2, 3, 4]);
    }
}
