//! The bundle adjustment's sampled schedule (ours; the paper and the reference render every
//! window view in every iteration).
//!
//! # View sampling
//! With [`BaConfig::views_per_iteration`](super::BaConfig::views_per_iteration) `k > 0` and a
//! window of more than `k` keyframes, an iteration renders `k` window views: the newest keyframe
//! always (it is the one the call maps), the other `k - 1` drawn without replacement from the
//! rest of the window with weights `1 / (1 + n_v / n_mean)`, `n_v` the view-iterations keyframe
//! `v` has had so far (renders that went into a step, over every call) and `n_mean` their mean
//! over the candidates (plus one): the least optimised views are favoured, but by a ratio that
//! does not grow with the counts, so the window's oldest keyframes, which anchor the map, keep
//! their share. The random older views are drawn as before and come on top:
//! they guard the map outside the window against forgetting, which the sampling does not touch.
//!
//! # View-iteration counting
//! The iteration counter that drives the densify schedule (`% 150 == 50`) and the means'
//! learning-rate schedule counts full-schedule iterations: an iteration rendering `r` of the
//! `R` views the full schedule would render advances it by `r / R` ([`ScheduleClock`]), so a
//! sampled run densifies and decays its rate as often per rendered view as the full one. With
//! every view rendered (`r = R`) it advances by exactly 1 each iteration, the paper's counter.
//!
//! # Convergence stop
//! [`EarlyStopConfig`]: after at least `min_iterations`, the call stops once the mean loss per
//! rendered view of the last `window` iterations is less than `min_relative_decrease` below the
//! mean of the `window` before. Means over windows, not single iterations, because a sampled
//! iteration's loss depends on which views it drew.

use crate::error::{Error, Result};
use crate::rng::Pcg32;

/// Settings of the convergence stop (module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EarlyStopConfig {
    /// Iterations per compared window (> 0).
    pub window: usize,
    /// Stop when the relative decrease of the windowed mean loss is below this (>= 0).
    pub min_relative_decrease: f64,
    /// Never stop before this many iterations of a call.
    pub min_iterations: usize,
}

impl EarlyStopConfig {
    /// Checks every field (errors name it).
    pub fn validate(&self) -> Result<()> {
        if self.window == 0 {
            return Err(Error::invalid("ba.early_stop.window", "must be > 0"));
        }
        let d = self.min_relative_decrease;
        if !(d.is_finite() && d >= 0.0) {
            return Err(Error::invalid(
                "ba.early_stop.min_relative_decrease",
                format!("{d} is not finite and >= 0"),
            ));
        }
        Ok(())
    }
}

/// One call's convergence test: feed it each iteration's loss per rendered view.
#[derive(Debug, Clone)]
pub(crate) struct EarlyStop {
    config: EarlyStopConfig,
    losses: Vec<f64>,
}

impl EarlyStop {
    pub(crate) fn new(config: EarlyStopConfig) -> Self {
        Self {
            config,
            losses: Vec::new(),
        }
    }

    /// Records one iteration's loss; true when the call should stop after it.
    pub(crate) fn converged_after(&mut self, loss_per_view: f64) -> bool {
        self.losses.push(loss_per_view);
        let (n, w) = (self.losses.len(), self.config.window);
        if n < self.config.min_iterations.max(2 * w) {
            return false;
        }
        let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len() as f64;
        let before = mean(&self.losses[n - 2 * w..n - w]);
        let last = mean(&self.losses[n - w..]);
        if !(before.is_finite() && last.is_finite()) || before <= 0.0 {
            return false;
        }
        (before - last) / before < self.config.min_relative_decrease
    }
}

/// The fractional iteration counter of the module docs ("View-iteration counting").
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct ScheduleClock {
    /// Full-schedule iterations owed but not yet counted, in [0, 1).
    credit: f64,
}

impl ScheduleClock {
    /// Rounding slack: `r / R` summed `R / r` times may land a hair below 1.
    const SLACK: f64 = 1e-9;

    /// An iteration that renders `rendered` of the full schedule's `full` views: true when the
    /// counter advances by one now (never more: `rendered <= full`).
    pub(crate) fn tick(&mut self, rendered: usize, full: usize) -> bool {
        debug_assert!(rendered <= full && full > 0);
        if rendered >= full {
            // The full schedule: exactly one count per iteration, whatever the credit.
            return true;
        }
        self.credit += rendered as f64 / full as f64;
        if self.credit >= 1.0 - Self::SLACK {
            self.credit = (self.credit - 1.0).max(0.0);
            true
        } else {
            false
        }
    }
}

/// Uniform in [0, 1) from 32 random bits.
fn unit(rng: &mut Pcg32) -> f64 {
    f64::from(rng.next_u32()) / 4_294_967_296.0
}

/// The window slots one iteration renders (module docs, "View sampling"), ascending: slot 0 (the
/// newest keyframe) always, then `k - 1` of the others drawn without replacement with weights
/// `1 / (1 + counts[slot] / mean)`, `mean` = 1 + the mean count of slots `1..`. `k = 0` or
/// `k >= counts.len()` takes every slot and draws nothing.
pub(crate) fn sample_window_views(counts: &[u64], k: usize, rng: &mut Pcg32, out: &mut Vec<usize>) {
    out.clear();
    let n = counts.len();
    if k == 0 || k >= n {
        out.extend(0..n);
        return;
    }
    out.push(0);
    let mean = 1.0 + counts[1..].iter().map(|&c| c as f64).sum::<f64>() / (n - 1) as f64;
    let mut pool: Vec<(usize, f64)> = (1..n)
        .map(|s| (s, 1.0 / (1.0 + counts[s] as f64 / mean)))
        .collect();
    for _ in 1..k {
        let total: f64 = pool.iter().map(|p| p.1).sum();
        let mut u = unit(rng) * total;
        // The last entry takes any rounding remainder.
        let mut pick = pool.len() - 1;
        for (i, p) in pool.iter().enumerate() {
            if u < p.1 {
                pick = i;
                break;
            }
            u -= p.1;
        }
        out.push(pool.swap_remove(pick).0);
    }
    out.sort_unstable();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_newest_view_is_always_drawn_and_no_view_twice() {
        let mut rng = Pcg32::new(7);
        let counts = [0u64, 5, 9, 100, 3, 0, 40, 7];
        let mut out = Vec::new();
        for k in 1..counts.len() {
            for _ in 0..200 {
                sample_window_views(&counts, k, &mut rng, &mut out);
                assert_eq!(out.len(), k);
                assert_eq!(out[0], 0, "the newest keyframe is always rendered");
                assert!(out.windows(2).all(|w| w[0] < w[1]), "distinct: {out:?}");
                assert!(out.iter().all(|&s| s < counts.len()));
            }
        }
        // k = 0 (the paper's schedule) and k >= the window take every view without drawing.
        let before = rng.clone().next_u32();
        for k in [0, counts.len(), counts.len() + 3] {
            sample_window_views(&counts, k, &mut rng, &mut out);
            assert_eq!(out, (0..counts.len()).collect::<Vec<_>>());
        }
        assert_eq!(rng.next_u32(), before, "no draw for the full schedule");
    }

    #[test]
    fn the_less_optimised_views_are_drawn_more_often() {
        let mut rng = Pcg32::new(3);
        // Slot 1 has had no view-iteration, slot 2 ten, slot 3 a hundred.
        let counts = [50u64, 0, 10, 100];
        let mut hits = [0usize; 4];
        let mut out = Vec::new();
        for _ in 0..6000 {
            sample_window_views(&counts, 2, &mut rng, &mut out);
            for &s in &out {
                hits[s] += 1;
            }
        }
        assert_eq!(hits[0], 6000);
        // Mean count 1 + 110/3 = 37.7: weights 1, 0.79 and 0.27, i.e. about 49%, 38% and 13%
        // of the draws.
        assert!(hits[1] as f64 > 1.15 * hits[2] as f64, "{hits:?}");
        assert!(hits[2] > 2 * hits[3], "{hits:?}");
        assert!(
            hits[3] > 400,
            "a well-optimised view keeps a share: {hits:?}"
        );
    }

    #[test]
    fn sampling_is_deterministic_for_a_seed() {
        let counts = [0u64, 1, 2, 3, 4, 5, 6, 7];
        let draw = |seed| {
            let mut rng = Pcg32::new(seed);
            let mut out = Vec::new();
            (0..50)
                .map(|_| {
                    sample_window_views(&counts, 3, &mut rng, &mut out);
                    out.clone()
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(draw(11), draw(11));
        assert_ne!(draw(11), draw(12));
    }

    #[test]
    fn the_clock_counts_view_iterations() {
        // Full schedule: one count per iteration.
        let mut c = ScheduleClock::default();
        assert!((0..1000).all(|_| c.tick(9, 9)));
        // 3 of 9 views: one count per 3 iterations, exactly, over a long run.
        let mut c = ScheduleClock::default();
        let counts = (0..9000).filter(|_| c.tick(3, 9)).count();
        assert_eq!(counts, 3000);
        // 3 of 10: 0.3 per iteration, 300 counts in 1000 iterations.
        let mut c = ScheduleClock::default();
        assert_eq!((0..1000).filter(|_| c.tick(3, 10)).count(), 300);
    }

    #[test]
    fn early_stop_stops_on_a_flat_loss_not_on_a_falling_one() {
        let config = EarlyStopConfig {
            window: 5,
            min_relative_decrease: 0.01,
            min_iterations: 20,
        };
        // Falling 2% per iteration: never stops.
        let mut s = EarlyStop::new(config);
        let mut loss = 1.0;
        for _ in 0..200 {
            assert!(!s.converged_after(loss));
            loss *= 0.98;
        }
        // Flat (with sampling noise): stops once min_iterations is reached, not before.
        let mut s = EarlyStop::new(config);
        let stopped = (0..200)
            .position(|i| s.converged_after(0.5 + if i % 2 == 0 { 0.01 } else { -0.01 }))
            .unwrap();
        assert_eq!(stopped + 1, 20);
        // Falling fast, then flat: stops only after the flattening.
        let mut s = EarlyStop::new(config);
        let stopped = (0..200)
            .position(|i| {
                let l = if i < 50 { 1.0 - 0.015 * i as f64 } else { 0.25 };
                s.converged_after(l)
            })
            .unwrap();
        assert!((50..=60).contains(&stopped), "{stopped}");
        assert!(
            EarlyStopConfig {
                window: 0,
                ..config
            }
            .validate()
            .is_err()
        );
    }
}
