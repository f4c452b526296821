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

    /// The parameters of `group` were multiplied by `factor` (a gauge change: the means by its
    /// scale): a gradient with respect to them is divided by it, so the first moments are
    /// divided by `factor` and the second by `factor^2`, and Adam's next steps are those of the
    /// old state, scaled (with the learning rate scaled alongside).
    pub fn rescale_moments(&mut self, group: ParamGroup, factor: f32) {
        let k = group.index();
        let inv = 1.0 / factor;
        for m in &mut self.exp_avg[k] {
            *m *= inv;
        }
        let inv2 = inv * inv;
        for v in &mut self.exp_avg_sq[k] {
            *v *= inv2;
        }
    }

    /// Replaces every group's learning rate (a new gauge's configuration).
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for an invalid rate; nothing changes then.
    pub fn set_lrs(&mut self, lrs: GaussianLrs) -> Result<()> {
        lrs.validate()?;
        self.config.lrs = lrs;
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
mod tests;
