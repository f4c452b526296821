//! Densification (clone, split) and pruning of the map during local-window mapping, as 3DGS's
//! `densify_and_prune` that OpenGS-SLAM runs through MonoGS (with the thresholds of its
//! `configs/mono/waymo/base_config.yaml`), plus the covisibility prune
//! that follows each keyframe's bundle adjustment.
//!
//! # Statistics
//! [`DensifyStats`] accumulates, per Gaussian and per view in which it is visible (screen radius
//! `> 0`), the screen-space gradient norm [`Gradients::mean2d_ndc_norm`](crate::render::Gradients)
//! and a count, and keeps the largest screen radius. The densification gradient is their ratio.
//!
//! # Densify and prune (reference defaults in [`DensifyConfig::reference`])
//! - **clone** a Gaussian whose mean gradient is `>= 2e-4` and whose largest scale is
//!   `<= split_scale_boundary` (0.01 x extent = 0.06 reference units): an exact copy;
//! - **split** one with the same gradient and a larger scale into 2 children whose means are drawn
//!   from the parent's Gaussian, with scales divided by `0.8 x 2 = 1.6`; the parent is removed;
//! - **prune** opacity `< 0.7` (the reference's `gaussian_th`), a screen radius `> 20` px, or a
//!   largest scale `> 0.1 x extent` (0.6 reference units).
//!
//! The reference prunes *after* densifying, so a copy inherits its parent's fate: a clone or
//! child that the prune would remove at once (low opacity; too large in the world; it has no
//! screen radius yet) is not created here, which gives the same map without the transient.
//! Children and clones inherit the parent's keyframe tag and observation count, as the
//! reference's `unique_kfIDs` / `n_obs`. Every statistic is reset afterwards (3DGS's
//! `densification_postfix`).
//!
//! # Budget
//! Removals are applied first and additions after, so the map's size never passes its final
//! size. Candidates are taken in decreasing gradient (ties by index); one whose net growth (a
//! clone +1, a split +1, or -1 when its children are pruned) no longer fits the
//! [`BudgetGate`]'s limit is refused and counted in [`DensifyReport::refused`]: the map never
//! exceeds the budget, and a refused split keeps its parent.
//!
//! # Covisibility prune
//! [`prune_by_covisibility`]: after a keyframe's iterations the reference renders the window and
//! removes Gaussians seen (touched) by at most 3 window keyframes that were created by one of
//! the 3 newest keyframes (any keyframe before initialisation), once the window is full.

use crate::error::{Error, Result};
use crate::gaussians::map::{Gaussian, GaussianMap};
use crate::gaussians::{BudgetGate, DensifyExtents, DensifyPhase, SceneScale};
use crate::geometry::So3;
use crate::optim::GaussianAdam;
use crate::rng::Pcg32;

/// Settings of [`densify_and_prune`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DensifyConfig {
    /// Densify when `iteration % every == offset` (reference 150).
    pub every: u64,
    /// See [`DensifyConfig::every`] (reference 50).
    pub offset: u64,
    /// Mean screen-space gradient norm at or above which a Gaussian densifies (2e-4).
    pub grad_threshold: f32,
    /// Prune opacity below this (the reference's mapping `gaussian_th` 0.7).
    pub min_opacity: f32,
    /// Prune a largest screen radius above this many pixels (20); `None` disables.
    pub max_screen_radius_px: Option<u32>,
    /// World-size thresholds (from the [`SceneScale`]).
    pub extents: DensifyExtents,
    /// Children per split (2).
    pub split_children: usize,
}

impl DensifyConfig {
    /// The reference's mapping settings in this map's units.
    pub fn reference(scale: &SceneScale) -> Self {
        Self {
            every: 150,
            offset: 50,
            grad_threshold: 2e-4,
            min_opacity: 0.7,
            max_screen_radius_px: Some(20),
            extents: scale.densify_extents(DensifyPhase::Mapping),
            split_children: 2,
        }
    }

    /// Whether the mapper densifies at `iteration` (the incremented iteration counter).
    pub fn is_due(&self, iteration: u64) -> bool {
        self.every > 0 && iteration % self.every == self.offset % self.every
    }

    /// Checks every field (errors name it).
    pub fn validate(&self) -> Result<()> {
        if self.every == 0 {
            return Err(Error::invalid("densify.every", "must be > 0"));
        }
        for (name, v) in [
            ("densify.grad_threshold", self.grad_threshold),
            ("densify.min_opacity", self.min_opacity),
            (
                "densify.extents.split_scale_boundary",
                self.extents.split_scale_boundary,
            ),
            (
                "densify.extents.prune_world_scale",
                self.extents.prune_world_scale,
            ),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::invalid(name, format!("{v} is not finite and >= 0")));
            }
        }
        if self.split_children < 2 {
            return Err(Error::invalid(
                "densify.split_children",
                format!("{} must be >= 2", self.split_children),
            ));
        }
        Ok(())
    }
}

/// Per-Gaussian densification statistics; see the module docs.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DensifyStats {
    grad_accum: Vec<f32>,
    denom: Vec<u32>,
    max_radii: Vec<u32>,
}

impl DensifyStats {
    /// Zero statistics for `n` Gaussians.
    pub fn new(n: usize) -> Self {
        let mut s = Self::default();
        s.resize(n);
        s
    }

    /// Number of Gaussians covered.
    pub fn len(&self) -> usize {
        self.denom.len()
    }

    /// Whether no Gaussian is covered.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn is_empty(&self) -> bool {
        self.denom.is_empty()
    }

    /// Grows (zero statistics for appended Gaussians) or shrinks to `n`.
    pub fn resize(&mut self, n: usize) {
        self.grad_accum.resize(n, 0.0);
        self.denom.resize(n, 0);
        self.max_radii.resize(n, 0);
    }

    /// Zeroes every statistic.
    pub fn reset(&mut self) {
        self.grad_accum.fill(0.0);
        self.denom.fill(0);
        self.max_radii.fill(0);
    }

    /// Adds one view: `mean2d_ndc_norm` and `radii` of that view's backward and forward.
    ///
    /// # Errors
    /// [`Error::SizeMismatch`] if either slice's length differs from [`DensifyStats::len`].
    pub fn accumulate(&mut self, mean2d_ndc_norm: &[f32], radii: &[u32]) -> Result<()> {
        let n = self.len();
        for (what, len) in [
            ("densify stats mean2d_ndc_norm", mean2d_ndc_norm.len()),
            ("densify stats radii", radii.len()),
        ] {
            if len != n {
                return Err(Error::size_mismatch(what, n, len));
            }
        }
        for i in 0..n {
            if radii[i] > 0 {
                let g = mean2d_ndc_norm[i];
                if g.is_finite() {
                    self.grad_accum[i] += g;
                }
                self.denom[i] += 1;
                self.max_radii[i] = self.max_radii[i].max(radii[i]);
            }
        }
        Ok(())
    }

    /// The mean screen-space gradient of Gaussian `i` (0 when never visible).
    pub fn mean_grad(&self, i: usize) -> f32 {
        match (self.grad_accum.get(i), self.denom.get(i)) {
            (Some(&a), Some(&d)) if d > 0 => a / d as f32,
            _ => 0.0,
        }
    }

    /// The largest screen radius of Gaussian `i` since the last reset.
    pub fn max_radius(&self, i: usize) -> u32 {
        self.max_radii.get(i).copied().unwrap_or(0)
    }

    /// Keeps the entries whose flag is true (the mask given to [`GaussianMap::retain`]).
    ///
    /// # Errors
    /// [`Error::SizeMismatch`] for a mask of another length.
    pub fn retain(&mut self, keep: &[bool]) -> Result<()> {
        if keep.len() != self.len() {
            return Err(Error::size_mismatch(
                "DensifyStats::retain mask",
                self.len(),
                keep.len(),
            ));
        }
        let mut w = 0;
        for (r, &k) in keep.iter().enumerate() {
            if k {
                self.grad_accum[w] = self.grad_accum[r];
                self.denom[w] = self.denom[r];
                self.max_radii[w] = self.max_radii[r];
                w += 1;
            }
        }
        self.resize(w);
        Ok(())
    }
}

/// What [`densify_and_prune`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DensifyReport {
    /// Clones added.
    pub cloned: usize,
    /// Gaussians split (each replaced by its surviving children).
    pub split: usize,
    /// Gaussians removed by the prune criteria (originals, plus copies that would have been
    /// pruned at once).
    pub pruned: usize,
    /// Densification candidates refused because the budget had no room.
    pub refused: usize,
}

impl std::ops::AddAssign for DensifyReport {
    fn add_assign(&mut self, o: Self) {
        self.cloned += o.cloned;
        self.split += o.split;
        self.pruned += o.pruned;
        self.refused += o.refused;
    }
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

fn max_scale(log_scale: &[f32; 3]) -> f32 {
    log_scale[0].max(log_scale[1]).max(log_scale[2]).exp()
}

/// A standard normal deviate by Box-Muller from two uniform draws.
fn normal(rng: &mut Pcg32) -> f64 {
    let u = |rng: &mut Pcg32| {
        let hi = u64::from(rng.next_u32()) << 21;
        let lo = u64::from(rng.next_u32()) >> 11;
        (hi | lo) as f64 / (1u64 << 53) as f64
    };
    let u1 = 1.0 - u(rng);
    let u2 = u(rng);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Candidate kinds of one densification.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Kind {
    Clone,
    Split,
}

/// Clones, splits and prunes `map` (and the optimiser state and `stats` with it) by the
/// statistics in `stats`; see the module docs. `seed` drives the split children's positions.
/// Resets `stats` afterwards.
///
/// # Errors
/// [`Error::SizeMismatch`] if `map`, `adam` and `stats` differ in size; [`Error::InvalidInput`]
/// for an invalid configuration. Nothing is changed then.
pub fn densify_and_prune(
    map: &mut GaussianMap,
    adam: &mut GaussianAdam,
    stats: &mut DensifyStats,
    config: &DensifyConfig,
    gate: &BudgetGate,
    seed: u64,
) -> Result<DensifyReport> {
    config.validate()?;
    map.check_lengths()?;
    let n = map.len();
    for (what, len) in [
        ("densify: optimiser state", adam.len()),
        ("densify: statistics", stats.len()),
    ] {
        if len != n {
            return Err(Error::size_mismatch(what, n, len));
        }
    }
    let ext = config.extents;
    let opacity_low = |i: usize| sigmoid(map.opacity_logits[i]) < config.min_opacity;
    let world_big = |s: f32| s > ext.prune_world_scale;
    let mut remove: Vec<bool> = (0..n)
        .map(|i| {
            opacity_low(i)
                || config
                    .max_screen_radius_px
                    .is_some_and(|m| stats.max_radius(i) > m)
                || world_big(max_scale(&map.log_scales[i]))
        })
        .collect();
    let mut report = DensifyReport {
        pruned: remove.iter().filter(|&&r| r).count(),
        ..DensifyReport::default()
    };
    let mut candidates: Vec<(f32, usize, Kind)> = (0..n)
        .filter_map(|i| {
            let g = stats.mean_grad(i);
            if g.is_nan() || g < config.grad_threshold {
                return None;
            }
            let kind = if max_scale(&map.log_scales[i]) <= ext.split_scale_boundary {
                Kind::Clone
            } else {
                Kind::Split
            };
            Some((g, i, kind))
        })
        .collect();
    candidates.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));

    let limit = gate.max_gaussians();
    let mut count = n - report.pruned;
    let mut rng = Pcg32::new(seed);
    let split_divisor = 0.8 * config.split_children as f32;
    let mut added: Vec<(Gaussian, u32, u32)> = Vec::new();
    for &(_, i, kind) in &candidates {
        let Some(parent) = map.get(i) else { continue };
        let copies_survive = !opacity_low(i);
        let (new, delta) = match kind {
            Kind::Clone => {
                let c = usize::from(copies_survive);
                (c, c as isize)
            }
            Kind::Split => {
                let child_scale = max_scale(&parent.log_scale) / split_divisor;
                let c = if copies_survive && !world_big(child_scale) {
                    config.split_children
                } else {
                    0
                };
                (c, c as isize - isize::from(!remove[i]))
            }
        };
        if delta > 0 && count + delta as usize > limit {
            report.refused += 1;
            continue;
        }
        count = (count as isize + delta) as usize;
        let (kf, obs) = (map.created_by_keyframe[i], map.observation_count[i]);
        match kind {
            Kind::Clone => {
                if new == 1 {
                    added.push((parent, kf, obs));
                    report.cloned += 1;
                } else {
                    report.pruned += 1;
                }
            }
            Kind::Split => {
                if !remove[i] {
                    remove[i] = true;
                }
                report.split += 1;
                if new == 0 {
                    report.pruned += config.split_children;
                }
                let q = parent.rotation_wxyz.map(f64::from);
                let rot = So3::from_quaternion_wxyz(q).unwrap_or_else(|_| So3::identity());
                let s = parent.log_scale.map(|l| f64::from(l).exp());
                let child_log = parent.log_scale.map(|l| l - split_divisor.ln());
                for _ in 0..new {
                    let local = nalgebra::Vector3::new(
                        s[0] * normal(&mut rng),
                        s[1] * normal(&mut rng),
                        s[2] * normal(&mut rng),
                    );
                    let d = rot.act(&local);
                    let mut child = parent;
                    for k in 0..3 {
                        child.mean[k] = (f64::from(parent.mean[k]) + d[k]) as f32;
                    }
                    child.log_scale = child_log;
                    added.push((child, kf, obs));
                }
            }
        }
    }

    let keep: Vec<bool> = remove.iter().map(|r| !r).collect();
    map.retain(&keep)?;
    adam.retain(&keep)?;
    let gaussians: Vec<Gaussian> = added.iter().map(|(g, _, _)| *g).collect();
    let range = gate.insert(map, &gaussians, 0)?;
    for (slot, (_, kf, obs)) in range.zip(&added) {
        map.created_by_keyframe[slot] = *kf;
        map.observation_count[slot] = *obs;
    }
    adam.append(gaussians.len());
    stats.resize(map.len());
    stats.reset();
    tracing::debug!(
        cloned = report.cloned,
        split = report.split,
        pruned = report.pruned,
        refused = report.refused,
        size = map.len(),
        "densify and prune"
    );
    Ok(report)
}

/// Which Gaussians the covisibility prune may remove.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CovisibilityScope {
    /// Those created by a keyframe with id `>=` this (the reference: the third-newest window
    /// keyframe's id).
    CreatedSince(u32),
    /// Every Gaussian (the reference before initialisation).
    All,
}

/// Removes the Gaussians observed by at most `max_observations` keyframes (`observations`, one
/// count per Gaussian, e.g. the number of window views whose render touched it) within `scope`,
/// keeping `adam` and `stats` in step. Returns how many were removed.
///
/// # Errors
/// [`Error::SizeMismatch`] if the sizes disagree; nothing is changed then.
pub fn prune_by_covisibility(
    map: &mut GaussianMap,
    adam: &mut GaussianAdam,
    stats: &mut DensifyStats,
    observations: &[u32],
    max_observations: u32,
    scope: CovisibilityScope,
) -> Result<usize> {
    map.check_lengths()?;
    let n = map.len();
    for (what, len) in [
        ("covisibility prune: observations", observations.len()),
        ("covisibility prune: optimiser state", adam.len()),
        ("covisibility prune: statistics", stats.len()),
    ] {
        if len != n {
            return Err(Error::size_mismatch(what, n, len));
        }
    }
    let keep: Vec<bool> = (0..n)
        .map(|i| {
            let in_scope = match scope {
                CovisibilityScope::All => true,
                CovisibilityScope::CreatedSince(id) => map.created_by_keyframe[i] >= id,
            };
            !(in_scope && observations[i] <= max_observations)
        })
        .collect();
    let removed = map.retain(&keep)?;
    adam.retain(&keep)?;
    stats.retain(&keep)?;
    Ok(removed)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gaussians::MapBudget;
    use crate::optim::GaussianAdamConfig;

    fn logit(p: f32) -> f32 {
        (p / (1.0 - p)).ln()
    }

    fn g(x: f32, log_scale: f32, opacity: f32) -> Gaussian {
        Gaussian {
            mean: [x, 0.0, 5.0],
            rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
            log_scale: [log_scale; 3],
            opacity_logit: logit(opacity),
            color: [0.3, 0.4, 0.5],
        }
    }

    /// Gaussians: 0 small + high grad (clone), 1 large + high grad (split), 2 low opacity
    /// (prune), 3 huge in the world (prune), 4 too large on screen (prune), 5 quiet (kept).
    fn scene() -> (GaussianMap, GaussianAdam, DensifyStats, DensifyConfig) {
        let scale = SceneScale::monocular();
        let cfg = DensifyConfig::reference(&scale);
        let small = (0.5 * cfg.extents.split_scale_boundary).ln();
        let large = (3.0 * cfg.extents.split_scale_boundary).ln();
        let huge = (2.0 * cfg.extents.prune_world_scale).ln();
        let mut map = GaussianMap::new();
        let gs = [
            g(0.0, small, 0.9),
            g(1.0, large, 0.9),
            g(2.0, small, 0.5),
            g(3.0, huge, 0.9),
            g(4.0, small, 0.9),
            g(5.0, small, 0.9),
        ];
        map.extend_from_slice(&gs, 4).unwrap();
        map.created_by_keyframe[1] = 9;
        map.observation_count[1] = 6;
        let adam = GaussianAdam::new(GaussianAdamConfig::reference(&scale), 6).unwrap();
        let mut stats = DensifyStats::new(6);
        let hi = 3.0 * cfg.grad_threshold;
        // Two views; Gaussian 4 has a 25 px radius in the second.
        stats
            .accumulate(&[hi, hi, 0.0, 0.0, 0.0, 0.0], &[3, 3, 3, 3, 3, 3])
            .unwrap();
        stats
            .accumulate(&[hi, hi, 0.0, 0.0, 0.0, 1e-5], &[3, 3, 3, 3, 25, 3])
            .unwrap();
        (map, adam, stats, cfg)
    }

    #[test]
    fn clone_split_and_prune_follow_the_reference_rules() {
        let (mut map, mut adam, mut stats, cfg) = scene();
        assert!((stats.mean_grad(0) - 3.0 * cfg.grad_threshold).abs() < 1e-9);
        assert_eq!(stats.max_radius(4), 25);
        let gate = BudgetGate::new(MapBudget::UNLIMITED);
        let parent = map.get(1).unwrap();
        let r = densify_and_prune(&mut map, &mut adam, &mut stats, &cfg, &gate, 7).unwrap();
        assert_eq!(
            r,
            DensifyReport {
                cloned: 1,
                split: 1,
                pruned: 3,
                refused: 0
            }
        );
        // Kept originals 0 and 5, then the clone of 0 and two children of 1.
        assert_eq!(map.len(), 5);
        assert_eq!(adam.len(), 5);
        assert_eq!(stats.len(), 5);
        assert_eq!(map.means[0][0], 0.0);
        assert_eq!(map.means[1][0], 5.0);
        assert_eq!(map.get(2), map.get(0));
        for c in 3..5 {
            let child = map.get(c).unwrap();
            for k in 0..3 {
                let expected = parent.log_scale[k] - 1.6f32.ln();
                assert!((child.log_scale[k] - expected).abs() < 1e-6);
            }
            // Drawn from the parent's Gaussian: within 5 sigma.
            let sigma = parent.log_scale[0].exp();
            let d: f32 = (0..3)
                .map(|k| (child.mean[k] - parent.mean[k]).powi(2))
                .sum::<f32>()
                .sqrt();
            assert!(d < 5.0 * sigma && d > 0.0, "{d} vs sigma {sigma}");
            assert_eq!(map.created_by_keyframe[c], 9);
            assert_eq!(map.observation_count[c], 6);
            assert_eq!(child.opacity_logit, parent.opacity_logit);
        }
        assert_ne!(map.means[3], map.means[4]);
        // Statistics were reset.
        assert!((0..5).all(|i| stats.mean_grad(i) == 0.0 && stats.max_radius(i) == 0));
        map.validate().unwrap();
    }

    #[test]
    fn the_budget_caps_densification_and_counts_refusals() {
        // After pruning 3 of 6, 3 remain; the clone and the split each add one. A limit of 4
        // admits only the stronger candidate.
        let (mut map, mut adam, mut stats, cfg) = scene();
        // Make the split the stronger candidate.
        stats.grad_accum[1] *= 2.0;
        let gate = BudgetGate::new(MapBudget::new(4, u64::MAX));
        let r = densify_and_prune(&mut map, &mut adam, &mut stats, &cfg, &gate, 1).unwrap();
        assert_eq!((r.cloned, r.split, r.refused), (0, 1, 1));
        assert_eq!(map.len(), 4);
        // A map already at its limit densifies nothing but still prunes.
        let (mut map, mut adam, mut stats, cfg) = scene();
        let gate = BudgetGate::new(MapBudget::new(3, u64::MAX));
        let r = densify_and_prune(&mut map, &mut adam, &mut stats, &cfg, &gate, 1).unwrap();
        assert_eq!((r.cloned, r.split, r.refused, r.pruned), (0, 0, 2, 3));
        assert_eq!(map.len(), 3);
        assert!(map.len() <= gate.max_gaussians());
    }

    #[test]
    fn children_that_would_be_pruned_are_not_created() {
        let scale = SceneScale::monocular();
        let cfg = DensifyConfig::reference(&scale);
        let mut map = GaussianMap::new();
        // Split candidate with opacity below the threshold: split, both children pruned.
        let large = (3.0 * cfg.extents.split_scale_boundary).ln();
        map.extend_from_slice(&[g(0.0, large, 0.5)], 0).unwrap();
        let mut adam = GaussianAdam::new(GaussianAdamConfig::reference(&scale), 1).unwrap();
        let mut stats = DensifyStats::new(1);
        stats.accumulate(&[1.0], &[2]).unwrap();
        let gate = BudgetGate::new(MapBudget::UNLIMITED);
        let r = densify_and_prune(&mut map, &mut adam, &mut stats, &cfg, &gate, 0).unwrap();
        assert_eq!((r.split, r.pruned), (1, 3));
        assert!(map.is_empty() && adam.is_empty());
    }

    #[test]
    fn covisibility_prune_respects_scope_and_count() {
        let scale = SceneScale::monocular();
        let mut map = GaussianMap::new();
        let gs: Vec<_> = (0..5).map(|i| g(i as f32, -3.0, 0.9)).collect();
        map.extend_from_slice(&gs, 0).unwrap();
        map.created_by_keyframe = vec![1, 5, 6, 7, 7];
        let mut adam = GaussianAdam::new(GaussianAdamConfig::reference(&scale), 5).unwrap();
        let mut stats = DensifyStats::new(5);
        let obs = [0, 2, 4, 3, 1];
        let removed = prune_by_covisibility(
            &mut map,
            &mut adam,
            &mut stats,
            &obs,
            3,
            CovisibilityScope::CreatedSince(6),
        )
        .unwrap();
        // Gaussian 0 (old) and 1 (kf 5 < 6) stay; 2 is seen by 4; 3 and 4 go.
        assert_eq!(removed, 2);
        assert_eq!(map.created_by_keyframe, vec![1, 5, 6]);
        assert_eq!((adam.len(), stats.len()), (3, 3));
        let removed = prune_by_covisibility(
            &mut map,
            &mut adam,
            &mut stats,
            &[0, 9, 9],
            3,
            CovisibilityScope::All,
        )
        .unwrap();
        assert_eq!(removed, 1);
        assert!(
            prune_by_covisibility(
                &mut map,
                &mut adam,
                &mut stats,
                &[1],
                3,
                CovisibilityScope::All
            )
            .is_err()
        );
    }

    #[test]
    fn schedule_and_validation() {
        let cfg = DensifyConfig::reference(&SceneScale::monocular());
        assert!(cfg.is_due(50) && cfg.is_due(200) && !cfg.is_due(150) && !cfg.is_due(51));
        let mut bad = cfg;
        bad.every = 0;
        assert!(bad.validate().is_err());
        let mut bad = cfg;
        bad.grad_threshold = f32::NAN;
        assert!(bad.validate().is_err());
        let mut stats = DensifyStats::new(2);
        assert!(stats.accumulate(&[0.0], &[1, 1]).is_err());
    }
}
