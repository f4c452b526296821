//! Adam over the Gaussian map's five parameter groups, dense or visible-only.
//!
//! # Modes
//! - [`AdamMode::Dense`] (reference parity): every Gaussian steps every iteration, invisible ones
//!   with their zero gradient (their moments decay and they keep drifting on momentum, as in
//!   3DGS/MonoGS). torch keeps one step count per parameter tensor, so Gaussians appended by
//!   densification inherit the global step count with zero moments; this mode does the same.
//! - [`AdamMode::VisibleOnly`] (the default): only the Gaussians listed as visible in the current
//!   step advance their moments and parameters; the others are not read or written, so a step costs
//!   O(visible). Each Gaussian keeps its **own step count** (u32), incremented only when it steps,
//!   and its bias corrections `1 - beta^t_i` use that count: a Gaussian seen for the k-th time takes
//!   exactly the step a fresh Adam would take at step k, however long it was out of view, and a new
//!   Gaussian starts at 0 (a properly bias-corrected first step of size ~lr).
//!
//! With every Gaussian visible at every step the two modes are bit-identical (tested); they differ
//! only in what happens to invisible or newly appended Gaussians.
//!
//! # State following the map
//! After the map grows (insertion, clone, split) call [`GaussianAdam::append`] with the number of
//! new Gaussians; after it shrinks call [`GaussianAdam::retain`] with the same keep-mask given to
//! [`GaussianMap::retain`]. [`GaussianAdam::step`] refuses to run when the sizes differ.
//!
//! # Bad input
//! Wrong gradient lengths, non-finite gradients (of the Gaussians being stepped), unsorted,
//! duplicate or out-of-range visible indices are errors, checked before anything is written, so a
//! failed step leaves both the map and the state untouched.

use super::adam::{AdamHyper, StepF32, check_lr};
use crate::error::{Error, Result};
use crate::gaussians::map::{GaussianMap, ParamGroup};
use crate::gaussians::ply::SH_C0;
use crate::gaussians::scene_scale::SceneScale;

/// Reference rotation learning rate (`opt_params.rotation_lr`).
pub const REFERENCE_ROTATION_LR: f32 = 0.001;
/// Reference opacity-logit learning rate (`opt_params.opacity_lr`).
pub const REFERENCE_OPACITY_LR: f32 = 0.05;
/// Reference learning rate of the SH DC coefficient (`opt_params.feature_lr`).
pub const REFERENCE_FEATURE_DC_LR: f32 = 0.0025;

/// One learning rate per parameter group.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaussianLrs {
    /// Means (usually driven by [`ExponLr`](super::ExponLr) every iteration).
    pub means: f32,
    /// Quaternions.
    pub rotations: f32,
    /// Log-scales.
    pub log_scales: f32,
    /// Opacity logits.
    pub opacity_logits: f32,
    /// Linear RGB.
    pub colors: f32,
}

impl GaussianLrs {
    /// The reference learning rates in this map's units: means at the position schedule's initial
    /// value (0.0096 x k), log-scales 0.006, rotations 0.001, opacity logits 0.05, and colours
    /// `0.0025 x C0 = 7.05e-4`: the reference steps the SH DC coefficient, and Adam's step is
    /// about one learning rate in the parameter's own units, so a step of 0.0025 in `f_dc` is a
    /// step of `0.0025 x 0.2821` in rgb (`rgb = 0.2821 f_dc + 0.5`).
    pub fn reference(scale: &SceneScale) -> Self {
        Self {
            means: scale.position_lr_init(),
            rotations: REFERENCE_ROTATION_LR,
            log_scales: scale.log_scale_lr(),
            opacity_logits: REFERENCE_OPACITY_LR,
            colors: (f64::from(REFERENCE_FEATURE_DC_LR) * SH_C0) as f32,
        }
    }

    /// The learning rate of `group`.
    pub fn get(&self, group: ParamGroup) -> f32 {
        match group {
            ParamGroup::Means => self.means,
            ParamGroup::Rotations => self.rotations,
            ParamGroup::LogScales => self.log_scales,
            ParamGroup::OpacityLogits => self.opacity_logits,
            ParamGroup::Colors => self.colors,
        }
    }

    fn slot(&mut self, group: ParamGroup) -> &mut f32 {
        match group {
            ParamGroup::Means => &mut self.means,
            ParamGroup::Rotations => &mut self.rotations,
            ParamGroup::LogScales => &mut self.log_scales,
            ParamGroup::OpacityLogits => &mut self.opacity_logits,
            ParamGroup::Colors => &mut self.colors,
        }
    }

    fn validate(&self) -> Result<()> {
        for g in ParamGroup::ALL {
            check_lr(&format!("lr.{}", g.name()), f64::from(self.get(g)))?;
        }
        Ok(())
    }
}

/// Which Gaussians step; see the module docs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AdamMode {
    /// Every Gaussian steps (reference parity).
    Dense,
    /// Only the Gaussians listed as visible step, with per-Gaussian bias correction.
    #[default]
    VisibleOnly,
}

/// Configuration of [`GaussianAdam`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaussianAdamConfig {
    /// Per-group learning rates.
    pub lrs: GaussianLrs,
    /// Betas and eps ([`AdamHyper::GAUSSIANS`]: eps 1e-15 as 3DGS).
    pub hyper: AdamHyper,
    /// Dense or visible-only.
    pub mode: AdamMode,
}

impl GaussianAdamConfig {
    /// Reference learning rates and hyperparameters, visible-only mode.
    pub fn reference(scale: &SceneScale) -> Self {
        Self {
            lrs: GaussianLrs::reference(scale),
            hyper: AdamHyper::GAUSSIANS,
            mode: AdamMode::VisibleOnly,
        }
    }
}

/// The gradient of a loss with respect to every parameter group, as flat Gaussian-major slices of
/// `len x width` floats (the layout of [`GaussianMap::group`]).
#[derive(Debug, Clone, Copy)]
pub struct GaussianGrads<'a> {
    /// d loss / d means.
    pub means: &'a [f32],
    /// d loss / d quaternion (w, x, y, z).
    pub rotations: &'a [f32],
    /// d loss / d log-scales.
    pub log_scales: &'a [f32],
    /// d loss / d opacity logits.
    pub opacity_logits: &'a [f32],
    /// d loss / d linear RGB.
    pub colors: &'a [f32],
}

impl<'a> GaussianGrads<'a> {
    /// The gradient slice of `group`.
    pub fn group(&self, group: ParamGroup) -> &'a [f32] {
        match group {
            ParamGroup::Means => self.means,
            ParamGroup::Rotations => self.rotations,
            ParamGroup::LogScales => self.log_scales,
            ParamGroup::OpacityLogits => self.opacity_logits,
            ParamGroup::Colors => self.colors,
        }
    }
}

/// Adam state for every Gaussian of a map: two moments per parameter and a step count.
#[derive(Debug, Clone, PartialEq)]
pub struct GaussianAdam {
    config: GaussianAdamConfig,
    /// First moments, per group, same layout as the map's flat groups.
    exp_avg: [Vec<f32>; 5],
    /// Second moments.
    exp_avg_sq: [Vec<f32>; 5],
    /// Per-Gaussian step counts (equal to `global_step` for all in dense mode).
    steps: Vec<u32>,
    /// Number of successful `step` calls.
    global_step: u32,
}

impl GaussianAdam {
    /// Bytes of state per Gaussian: two f32 moments for each of the 14 parameters and a u32 step
    /// count (116). State it to the map's [`BudgetGate`](crate::gaussians::BudgetGate).
    pub const BYTES_PER_GAUSSIAN: u64 =
        (2 * ParamGroup::FLOATS_PER_GAUSSIAN * std::mem::size_of::<f32>()
            + std::mem::size_of::<u32>()) as u64;

    /// An optimiser with zero state for `len` Gaussians.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for an invalid learning rate or hyperparameter.
    pub fn new(config: GaussianAdamConfig, len: usize) -> Result<Self> {
        config.hyper.validate()?;
        config.lrs.validate()?;
        let mut s = Self {
            config,
            exp_avg: Default::default(),
            exp_avg_sq: Default::default(),
            steps: Vec::new(),
            global_step: 0,
        };
        s.append(len);
        Ok(s)
    }

    /// The configuration (with the current learning rates).
    pub fn config(&self) -> &GaussianAdamConfig {
        &self.config
    }

    /// Sets one group's learning rate (e.g. the means' from the schedule, every iteration).
    ///
    /// # Errors
    /// [`Error::InvalidInput`] unless finite and `>= 0`; the rate is unchanged.
    pub fn set_lr(&mut self, group: ParamGroup, lr: f32) -> Result<()> {
        check_lr(&format!("lr.{}", group.name()), f64::from(lr))?;
        *self.config.lrs.slot(group) = lr;
        Ok(())
    }

    /// Number of Gaussians with state.
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    /// Whether there is no state.
    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// Number of successful [`GaussianAdam::step`] calls.
    pub fn global_step(&self) -> u32 {
        self.global_step
    }

    /// How many times Gaussian `i` has stepped (see the module docs for dense mode).
    pub fn step_count(&self, i: usize) -> Option<u32> {
        self.steps.get(i).copied()
    }

    /// Gaussian `i`'s first and second moments in `group`.
    pub fn moments(&self, group: ParamGroup, i: usize) -> Option<(&[f32], &[f32])> {
        let w = group.width();
        let range = i.checked_mul(w)?..(i + 1).checked_mul(w)?;
        let k = group.index();
        Some((
            self.exp_avg[k].get(range.clone())?,
            self.exp_avg_sq[k].get(range)?,
        ))
    }

    /// Adds zero state for `n` Gaussians appended to the map. Their step count is 0 in
    /// visible-only mode and the global step count in dense mode (module docs).
    pub fn append(&mut self, n: usize) {
        for g in ParamGroup::ALL {
            let k = g.index();
            let new_len = self.exp_avg[k].len() + n * g.width();
            self.exp_avg[k].resize(new_len, 0.0);
            self.exp_avg_sq[k].resize(new_len, 0.0);
        }
        let start = match self.config.mode {
            AdamMode::Dense => self.global_step,
            AdamMode::VisibleOnly => 0,
        };
        self.steps.resize(self.steps.len() + n, start);
    }

    /// Keeps the state of the Gaussians whose flag is true, in order, in place: pass the mask
    /// given to [`GaussianMap::retain`]. Returns how many were removed.
    ///
    /// # Errors
    /// [`Error::SizeMismatch`] if `keep.len() != self.len()`; the state is unchanged.
    pub fn retain(&mut self, keep: &[bool]) -> Result<usize> {
        let n = self.len();
        if keep.len() != n {
            return Err(Error::size_mismatch(
                "GaussianAdam::retain mask",
                n,
                keep.len(),
            ));
        }
        let mut w = 0;
        for (r, &k) in keep.iter().enumerate() {
            if !k {
                continue;
            }
            if w != r {
                self.steps[w] = self.steps[r];
                for g in ParamGroup::ALL {
                    let (gi, width) = (g.index(), g.width());
                    self.exp_avg[gi].copy_within(r * width..(r + 1) * width, w * width);
                    self.exp_avg_sq[gi].copy_within(r * width..(r + 1) * width, w * width);
                }
            }
            w += 1;
        }
        self.steps.truncate(w);
        for g in ParamGroup::ALL {
            self.exp_avg[g.index()].truncate(w * g.width());
            self.exp_avg_sq[g.index()].truncate(w * g.width());
        }
        Ok(n - w)
    }

    /// One Adam step on `map` with `grads`. In visible-only mode only the Gaussians in `visible`
    /// (strictly increasing indices) step; in dense mode every Gaussian steps and `visible` is not
    /// consulted (pass `&[]`), so the mode is a configuration switch and callers stay the same.
    ///
    /// # Errors
    /// [`Error::SizeMismatch`] if the map, the state and the gradients disagree in size,
    /// [`Error::InvalidInput`] for bad visible indices or a non-finite gradient; nothing is
    /// changed then.
    pub fn step(
        &mut self,
        map: &mut GaussianMap,
        grads: &GaussianGrads<'_>,
        visible: &[u32],
    ) -> Result<()> {
        map.check_lengths()?;
        let n = map.len();
        if self.len() != n {
            return Err(Error::size_mismatch(
                "GaussianAdam state (call append/retain with the map)",
                n,
                self.len(),
            ));
        }
        for g in ParamGroup::ALL {
            let len = grads.group(g).len();
            if len != n * g.width() {
                return Err(Error::size_mismatch(
                    format!("gradient of {}", g.name()),
                    n * g.width(),
                    len,
                ));
            }
        }
        match self.config.mode {
            AdamMode::Dense => {
                for g in ParamGroup::ALL {
                    if let Some(k) = grads.group(g).iter().position(|v| !v.is_finite()) {
                        return Err(non_finite(g, k, grads.group(g)[k]));
                    }
                }
                self.step_dense(map, grads);
            }
            AdamMode::VisibleOnly => {
                check_visible(visible, n)?;
                for &i in visible {
                    let i = i as usize;
                    for g in ParamGroup::ALL {
                        let w = g.width();
                        let row = &grads.group(g)[i * w..(i + 1) * w];
                        if let Some(k) = row.iter().position(|v| !v.is_finite()) {
                            return Err(non_finite(g, i * w + k, row[k]));
                        }
                    }
                }
                self.step_visible(map, grads, visible);
            }
        }
        self.global_step = self.global_step.saturating_add(1);
        Ok(())
    }

    /// Every element steps with the shared count; contiguous loops the compiler vectorises.
    fn step_dense(&mut self, map: &mut GaussianMap, grads: &GaussianGrads<'_>) {
        let t = self.global_step.saturating_add(1);
        let params = map.groups_mut();
        for (g, p) in ParamGroup::ALL.into_iter().zip(params) {
            let c = StepF32::new(&self.config.hyper, self.config.lrs.get(g), t);
            let k = g.index();
            let rows = p
                .iter_mut()
                .zip(self.exp_avg[k].iter_mut())
                .zip(self.exp_avg_sq[k].iter_mut())
                .zip(grads.group(g));
            for (((p, m), v), &gr) in rows {
                c.update(p, m, v, gr);
            }
        }
        for s in &mut self.steps {
            *s = t;
        }
    }

    /// The visible Gaussians step with their own counts. Consecutive Gaussians usually share a
    /// count, so the bias corrections are recomputed only when it changes.
    fn step_visible(&mut self, map: &mut GaussianMap, grads: &GaussianGrads<'_>, visible: &[u32]) {
        let hyper = self.config.hyper;
        let lrs = self.config.lrs;
        let params = map.groups_mut();
        let mut cached: Option<(u32, [StepF32; 5])> = None;
        for &i in visible {
            let i = i as usize;
            let t = self.steps[i].saturating_add(1);
            self.steps[i] = t;
            let consts = match cached {
                Some((ct, c)) if ct == t => c,
                _ => {
                    let c = ParamGroup::ALL.map(|g| StepF32::new(&hyper, lrs.get(g), t));
                    cached = Some((t, c));
                    c
                }
            };
            for g in ParamGroup::ALL {
                let (k, w) = (g.index(), g.width());
                let r = i * w..(i + 1) * w;
                let rows = params[k][r.clone()]
                    .iter_mut()
                    .zip(&mut self.exp_avg[k][r.clone()])
                    .zip(&mut self.exp_avg_sq[k][r.clone()])
                    .zip(&grads.group(g)[r]);
                for (((p, m), v), &gr) in rows {
                    consts[k].update(p, m, v, gr);
                }
            }
        }
    }
}

/// Collects into `out` (cleared first, its capacity reused) the indices `i` with
/// `values[i] > T::default()`: the visible list [`GaussianAdam::step`] takes, from per-Gaussian
/// screen radii or touched-pixel counts (accumulate them over the iteration's views first, e.g.
/// by `max`, to step the union).
pub fn visible_indices<T: PartialOrd + Default + Copy>(values: &[T], out: &mut Vec<u32>) {
    out.clear();
    let zero = T::default();
    out.extend(
        values
            .iter()
            .enumerate()
            .filter(|(_, v)| **v > zero)
            .map(|(i, _)| i as u32),
    );
}

fn non_finite(group: ParamGroup, k: usize, value: f32) -> Error {
    Error::invalid(
        format!("gradient of {}", group.name()),
        format!(
            "Gaussian {} component {} is {value}",
            k / group.width(),
            k % group.width()
        ),
    )
}

fn check_visible(visible: &[u32], n: usize) -> Result<()> {
    let mut prev: Option<u32> = None;
    for (pos, &i) in visible.iter().enumerate() {
        if i as usize >= n {
            return Err(Error::invalid(
                "visible Gaussian indices",
                format!("entry {pos} is {i}, out of range for {n} Gaussians"),
            ));
        }
        if prev.is_some_and(|p| p >= i) {
            return Err(Error::invalid(
                "visible Gaussian indices",
                format!("must be strictly increasing; entry {pos} is {i} after {prev:?}"),
            ));
        }
        prev = Some(i);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gaussians::Gaussian;
    use crate::optim::ExponLr;

    fn lcg(state: &mut u64) -> f32 {
        *state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*state >> 40) as f32) / ((1u64 << 24) as f32) * 2.0 - 1.0
    }

    fn random_map(n: usize, seed: u64) -> GaussianMap {
        let mut s = seed;
        let mut map = GaussianMap::new();
        for _ in 0..n {
            let mut r = || lcg(&mut s);
            let g = Gaussian {
                mean: [r(), r(), 2.0 + r()],
                rotation_wxyz: [1.5 + r(), r(), r(), r()],
                log_scale: [r() - 3.0, r() - 3.0, r() - 3.0],
                opacity_logit: r(),
                color: [0.5 + 0.4 * r(), 0.5 + 0.4 * r(), 0.5 + 0.4 * r()],
            };
            map.push(g, 0).unwrap();
        }
        map
    }

    /// Owned gradient storage for tests.
    struct Grads([Vec<f32>; 5]);

    impl Grads {
        fn random(n: usize, seed: u64) -> Self {
            let mut s = seed;
            Grads(ParamGroup::ALL.map(|g| (0..n * g.width()).map(|_| lcg(&mut s)).collect()))
        }
        /// The gradient of `sum (p - target)^2 / 2` over every parameter.
        fn quadratic(map: &GaussianMap, target: &GaussianMap) -> Self {
            Grads(ParamGroup::ALL.map(|g| {
                map.group(g)
                    .iter()
                    .zip(target.group(g))
                    .map(|(p, t)| p - t)
                    .collect()
            }))
        }
        fn view(&self) -> GaussianGrads<'_> {
            GaussianGrads {
                means: &self.0[0],
                rotations: &self.0[1],
                log_scales: &self.0[2],
                opacity_logits: &self.0[3],
                colors: &self.0[4],
            }
        }
    }

    fn config(mode: AdamMode) -> GaussianAdamConfig {
        GaussianAdamConfig {
            lrs: GaussianLrs {
                means: 0.01,
                rotations: 0.002,
                log_scales: 0.006,
                opacity_logits: 0.05,
                colors: 0.001,
            },
            hyper: AdamHyper::GAUSSIANS,
            mode,
        }
    }

    fn all(n: usize) -> Vec<u32> {
        (0..n as u32).collect()
    }

    #[test]
    fn first_step_moves_each_parameter_by_its_lr() {
        // Bias-corrected Adam's first step is lr * g / (|g| + eps), i.e. lr * sign(g).
        let mut map = random_map(4, 1);
        let before = map.clone();
        let grads = Grads::random(4, 2);
        let mut adam = GaussianAdam::new(config(AdamMode::VisibleOnly), 4).unwrap();
        adam.step(&mut map, &grads.view(), &all(4)).unwrap();
        for g in ParamGroup::ALL {
            let lr = adam.config().lrs.get(g);
            for ((a, b), gr) in map
                .group(g)
                .iter()
                .zip(before.group(g))
                .zip(grads.view().group(g))
            {
                let expected = b - lr * gr.signum();
                assert!(
                    (a - expected).abs() <= 1e-6 * b.abs().max(1.0),
                    "{g:?}: {a} vs {expected}"
                );
            }
        }
    }

    #[test]
    fn adam_on_a_quadratic_converges() {
        let mut map = random_map(50, 3);
        let target = random_map(50, 4);
        let mut cfg = config(AdamMode::VisibleOnly);
        cfg.lrs = GaussianLrs {
            means: 0.05,
            rotations: 0.05,
            log_scales: 0.05,
            opacity_logits: 0.05,
            colors: 0.05,
        };
        let mut adam = GaussianAdam::new(cfg, 50).unwrap();
        // Constant-lr Adam jitters at about lr; decay all rates log-linearly to 1e-4 of themselves
        // (the steps still add up to ~11 units, more than the largest distance).
        let base = adam.config().lrs;
        let sched = ExponLr::new(1.0, 1e-4, 2000).unwrap();
        let visible = all(50);
        let initial = max_error(&map, &target);
        for step in 0..2000 {
            let f = sched.lr(step);
            for g in ParamGroup::ALL {
                adam.set_lr(g, base.get(g) * f).unwrap();
            }
            let grads = Grads::quadratic(&map, &target);
            adam.step(&mut map, &grads.view(), &visible).unwrap();
        }
        let err = max_error(&map, &target);
        eprintln!("quadratic: max |p - p*| {initial} -> {err:e} after 2000 steps");
        assert!(initial > 0.5 && err < 1e-4, "max error {initial} -> {err}");
    }

    fn max_error(a: &GaussianMap, b: &GaussianMap) -> f32 {
        ParamGroup::ALL
            .iter()
            .flat_map(|&g| {
                a.group(g)
                    .iter()
                    .zip(b.group(g))
                    .map(|(x, y)| (x - y).abs())
            })
            .fold(0.0, f32::max)
    }

    #[test]
    fn visible_only_with_all_visible_equals_dense_bit_for_bit() {
        let n = 37;
        let mut dense_map = random_map(n, 5);
        let mut vis_map = dense_map.clone();
        let mut dense = GaussianAdam::new(config(AdamMode::Dense), n).unwrap();
        let mut vis = GaussianAdam::new(config(AdamMode::VisibleOnly), n).unwrap();
        for step in 0..25 {
            let grads = Grads::random(n, 100 + step);
            dense.step(&mut dense_map, &grads.view(), &[]).unwrap();
            vis.step(&mut vis_map, &grads.view(), &all(n)).unwrap();
        }
        for g in ParamGroup::ALL {
            let a: Vec<u32> = dense_map.group(g).iter().map(|v| v.to_bits()).collect();
            let b: Vec<u32> = vis_map.group(g).iter().map(|v| v.to_bits()).collect();
            assert_eq!(a, b, "{g:?}");
            for i in 0..n {
                assert_eq!(dense.moments(g, i), vis.moments(g, i));
            }
        }
        assert_ne!(dense_map, random_map(n, 5));
        assert_eq!(dense.step_count(3), Some(25));
        assert_eq!(vis.step_count(3), Some(25));
    }

    #[test]
    fn invisible_gaussians_are_untouched() {
        let n = 10;
        let mut map = random_map(n, 6);
        let mut adam = GaussianAdam::new(config(AdamMode::VisibleOnly), n).unwrap();
        // A few steps with everything visible so the moments are non-zero.
        for s in 0..3 {
            adam.step(&mut map, &Grads::random(n, s).view(), &all(n))
                .unwrap();
        }
        let map_before = map.clone();
        let adam_before = adam.clone();
        let visible = [1u32, 4, 5, 9];
        for s in 0..4 {
            adam.step(&mut map, &Grads::random(n, 50 + s).view(), &visible)
                .unwrap();
        }
        for i in 0..n {
            let seen = visible.contains(&(i as u32));
            assert_eq!(adam.step_count(i), Some(if seen { 7 } else { 3 }));
            for g in ParamGroup::ALL {
                let w = g.width();
                let now = &map.group(g)[i * w..(i + 1) * w];
                let then = &map_before.group(g)[i * w..(i + 1) * w];
                assert_eq!(now == then, !seen, "Gaussian {i} {g:?}");
                assert_eq!(adam.moments(g, i) == adam_before.moments(g, i), !seen);
            }
        }
        assert_eq!(adam.global_step(), 7);
    }

    #[test]
    fn per_gaussian_bias_correction_and_dense_inheritance() {
        // A Gaussian appended after 10 steps: visible-only gives it a fresh first step (lr sign g);
        // dense gives it torch's shared count, so its first step uses t = 11 with zero moments,
        // which is about 0.48 lr. Both against the closed form in f64.
        let lr = 0.01f64;
        for mode in [AdamMode::VisibleOnly, AdamMode::Dense] {
            let mut map = random_map(2, 7);
            let mut cfg = config(mode);
            cfg.lrs.means = lr as f32;
            let mut adam = GaussianAdam::new(cfg, 2).unwrap();
            for s in 0..10 {
                adam.step(&mut map, &Grads::random(2, s).view(), &all(2))
                    .unwrap();
            }
            let new = random_map(1, 8).get(0).unwrap();
            map.push(new, 1).unwrap();
            adam.append(1);
            let expected_t = if mode == AdamMode::Dense { 10 } else { 0 };
            assert_eq!(adam.step_count(2), Some(expected_t));
            assert_eq!(
                adam.moments(ParamGroup::Means, 2),
                Some((&[0.0; 3][..], &[0.0; 3][..]))
            );
            let grads = Grads::random(3, 99);
            adam.step(&mut map, &grads.view(), &all(3)).unwrap();
            let t = (expected_t + 1) as i32;
            let g = f64::from(grads.0[0][6]);
            let m_hat = 0.1 * g / (1.0 - 0.9f64.powi(t));
            let v_hat = 0.001 * g * g / (1.0 - 0.999f64.powi(t));
            let step = lr * m_hat / v_hat.sqrt();
            let moved = f64::from(new.mean[0]) - f64::from(map.means[2][0]);
            assert!(
                (moved - step).abs() < 1e-7,
                "{mode:?}: moved {moved}, expected {step}"
            );
            if mode == AdamMode::VisibleOnly {
                assert!((moved.abs() - lr).abs() < 1e-7);
            } else {
                assert!(moved.abs() < 0.9 * lr);
            }
        }
    }

    #[test]
    fn state_follows_retain_and_append() {
        // Adam is element-wise, so optimising 6 Gaussians and then dropping 3 must equal having
        // optimised only the 3 kept ones, bit for bit.
        let n = 6;
        let keep = [true, false, true, true, false, false];
        let kept: Vec<usize> = (0..n).filter(|&i| keep[i]).collect();
        let mut full = random_map(n, 9);
        let mut small = GaussianMap::new();
        for &i in &kept {
            small.push(full.get(i).unwrap(), 0).unwrap();
        }
        let mut a_full = GaussianAdam::new(config(AdamMode::VisibleOnly), n).unwrap();
        let mut a_small = GaussianAdam::new(config(AdamMode::VisibleOnly), kept.len()).unwrap();
        let sub = |gr: &Grads| {
            Grads(ParamGroup::ALL.map(|g| {
                let w = g.width();
                kept.iter()
                    .flat_map(|&i| gr.0[g.index()][i * w..(i + 1) * w].to_vec())
                    .collect()
            }))
        };
        for s in 0..5 {
            let gr = Grads::random(n, 200 + s);
            a_full.step(&mut full, &gr.view(), &[0, 2, 3, 5]).unwrap();
            a_small.step(&mut small, &sub(&gr).view(), &all(3)).unwrap();
        }
        assert_eq!(full.retain(&keep).unwrap(), 3);
        assert_eq!(a_full.retain(&keep).unwrap(), 3);
        assert_eq!(a_full.len(), 3);
        // Grow both by one new Gaussian, then continue.
        let extra = random_map(1, 10).get(0).unwrap();
        full.push(extra, 2).unwrap();
        small.push(extra, 2).unwrap();
        a_full.append(1);
        a_small.append(1);
        for s in 0..5 {
            let gr = Grads::random(4, 300 + s);
            a_full.step(&mut full, &gr.view(), &all(4)).unwrap();
            a_small.step(&mut small, &gr.view(), &all(4)).unwrap();
        }
        for g in ParamGroup::ALL {
            assert_eq!(full.group(g), small.group(g), "{g:?}");
            for i in 0..4 {
                assert_eq!(a_full.moments(g, i), a_small.moments(g, i));
                assert_eq!(a_full.step_count(i), a_small.step_count(i));
            }
        }
        assert!(a_full.retain(&[true]).is_err());
    }

    #[test]
    fn zero_lr_freezes_a_group_exactly() {
        let mut map = random_map(5, 11);
        let before = map.clone();
        let mut cfg = config(AdamMode::Dense);
        cfg.lrs.means = 0.0;
        cfg.lrs.rotations = 0.0;
        cfg.lrs.log_scales = 0.0;
        let mut adam = GaussianAdam::new(cfg, 5).unwrap();
        for s in 0..5 {
            adam.step(&mut map, &Grads::random(5, s).view(), &[])
                .unwrap();
        }
        assert_eq!(map.means, before.means);
        assert_eq!(map.rotations, before.rotations);
        assert_eq!(map.log_scales, before.log_scales);
        assert_ne!(map.colors, before.colors);
        assert_ne!(map.opacity_logits, before.opacity_logits);
    }

    #[test]
    fn bad_input_is_an_error_and_changes_nothing() {
        let n = 4;
        let mut map = random_map(n, 12);
        let mut adam = GaussianAdam::new(config(AdamMode::VisibleOnly), n).unwrap();
        adam.step(&mut map, &Grads::random(n, 1).view(), &all(n))
            .unwrap();
        let (map0, adam0) = (map.clone(), adam.clone());
        let good = Grads::random(n, 2);

        let mut nan = Grads::random(n, 2);
        nan.0[2][3 * 3 + 1] = f32::NAN;
        let err = adam
            .step(&mut map, &nan.view(), &[0, 3])
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("log_scales") && err.contains("Gaussian 3 component 1"),
            "{err}"
        );
        // The same NaN on an invisible Gaussian is never read.
        adam.clone()
            .step(&mut map.clone(), &nan.view(), &[0, 2])
            .unwrap();

        let mut short = Grads::random(n, 2);
        short.0[4].pop();
        assert!(matches!(
            adam.step(&mut map, &short.view(), &all(n)),
            Err(Error::SizeMismatch { .. })
        ));
        for bad in [&[0u32, 4][..], &[2, 1], &[1, 1]] {
            assert!(
                matches!(
                    adam.step(&mut map, &good.view(), bad),
                    Err(Error::InvalidInput { .. })
                ),
                "{bad:?}"
            );
        }
        map.push(random_map(1, 13).get(0).unwrap(), 0).unwrap();
        let err = adam
            .step(&mut map, &Grads::random(n + 1, 3).view(), &[])
            .unwrap_err();
        assert!(err.to_string().contains("append/retain"), "{err}");
        map.truncate(n);
        assert_eq!(map, map0);
        assert_eq!(adam, adam0);

        let mut dense = GaussianAdam::new(config(AdamMode::Dense), n).unwrap();
        assert!(dense.step(&mut map, &nan.view(), &[]).is_err());
        assert_eq!(map, map0);
        assert!(dense.set_lr(ParamGroup::Colors, f32::NAN).is_err());
        let mut cfg = config(AdamMode::Dense);
        cfg.lrs.opacity_logits = -1.0;
        assert!(GaussianAdam::new(cfg, 1).is_err());
    }

    /// Timing figure, not asserted: `cargo test --lib step_timing -- --ignored --nocapture`.
    #[test]
    #[ignore = "a timing figure, not a check: run with --ignored --nocapture"]
    fn step_timing() {
        let n = 300_000;
        let mut map = random_map(n, 14);
        let grads = Grads::random(n, 15);
        let visible: Vec<u32> = (0..n as u32).filter(|i| i % 10 == 0).collect();
        for (mode, vis, label) in [
            (AdamMode::Dense, &[][..], "dense, all 300k"),
            (AdamMode::VisibleOnly, &all(n)[..], "visible-only, all 300k"),
            (
                AdamMode::VisibleOnly,
                &visible[..],
                "visible-only, 30k visible",
            ),
        ] {
            let mut adam = GaussianAdam::new(config(mode), n).unwrap();
            adam.step(&mut map, &grads.view(), vis).unwrap();
            let t0 = std::time::Instant::now();
            for _ in 0..10 {
                adam.step(&mut map, &grads.view(), vis).unwrap();
            }
            eprintln!("{label}: {:.2} ms/step", t0.elapsed().as_secs_f64() * 100.0);
        }
    }

    #[test]
    fn visible_indices_from_radii_and_counts() {
        let mut out = vec![99];
        visible_indices(&[0.0f32, 2.5, 0.0, 1e-3], &mut out);
        assert_eq!(out, vec![1, 3]);
        visible_indices(&[0u32, 0, 7], &mut out);
        assert_eq!(out, vec![2]);
        check_visible(&out, 3).unwrap();
    }

    #[test]
    fn reference_lrs_and_state_size() {
        let lrs = GaussianLrs::reference(&SceneScale::monocular());
        assert!((lrs.means - 0.0096).abs() < 1e-9);
        assert!((lrs.log_scales - 0.006).abs() < 1e-9);
        assert!((f64::from(lrs.colors) - 0.0025 * SH_C0).abs() < 1e-10);
        assert_eq!(GaussianAdam::BYTES_PER_GAUSSIAN, 116);
    }
}
