//! The Gaussian map: structure-of-arrays storage of N 3D Gaussians.
//!
//! Parameters are stored in their *optimised* (unconstrained) form, as 3DGS does:
//! - `means`: world position (scene units, see [`SceneScale`](super::SceneScale));
//! - `rotations`: quaternion, Hamilton, (w, x, y, z); normalised when used, not when stored;
//! - `log_scales`: natural log of the three standard deviations (scene units);
//! - `opacity_logits`: `opacity = sigmoid(logit)`;
//! - `colors`: linear RGB in [0, 1] (not the SH DC coefficient; no spherical harmonics, as the
//!   paper). The forward pass clamps rgb >= 0 as 3DGS does. Learning rates quoted for the DC
//!   coefficient `f_dc` scale by 0.2821 (rgb = 0.2821 f_dc + 0.5).
//!
//! Bookkeeping the mapper needs: the keyframe that created each Gaussian and how many keyframes
//! observe it.
//!
//! # Validity policy
//! A Gaussian is *valid* when every parameter is finite, its quaternion's squared norm is at least
//! [`MIN_QUATERNION_NORM_SQUARED`] (so normalising it is well conditioned), and every log-scale lies
//! in `[-MAX_ABS_LOG_SCALE, MAX_ABS_LOG_SCALE]` (so `exp(2 log_scale)`, the covariance, neither
//! overflows nor underflows in f32). Colours may leave [0, 1] during optimisation and are not
//! range-checked. The policy is **reject, never clamp**: [`GaussianMap::push`] and the `extend_*`
//! methods return [`Error::InvalidInput`] naming the Gaussian and the field, and leave the map
//! unchanged. Clamping would silently move a Gaussian the caller computed wrongly; the insertion
//! code is better placed to decide (usually: drop the point). Because the fields are public and the
//! optimiser writes them in place, [`GaussianMap::validate`] and [`GaussianMap::invalid_indices`]
//! scan an existing map with the same rules.
//!
//! # Keeping the arrays in sync
//! All seven vectors have the same length. Every method here keeps it so; code that writes the
//! public fields directly must too ([`GaussianMap::validate`] checks the lengths first). Removal
//! goes through a keep-mask ([`GaussianMap::retain`]) so that the optimiser state can be compacted
//! with the *same* mask (`optim::GaussianAdam::retain`).

use std::ops::Range;

use crate::error::{Error, Result};

/// Smallest accepted squared norm of a stored quaternion (|q| >= 1e-6).
pub const MIN_QUATERNION_NORM_SQUARED: f32 = 1e-12;

/// Largest accepted |log-scale|: `exp(±30)` is 1e13 / 9e-14 scene units, whose squares stay well
/// inside f32's normal range.
pub const MAX_ABS_LOG_SCALE: f32 = 30.0;

/// One Gaussian, in the map's storage parameterisation (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gaussian {
    /// World position.
    pub mean: [f32; 3],
    /// Quaternion (w, x, y, z), not necessarily normalised.
    pub rotation_wxyz: [f32; 4],
    /// Log standard deviations.
    pub log_scale: [f32; 3],
    /// Opacity logit.
    pub opacity_logit: f32,
    /// Linear RGB.
    pub color: [f32; 3],
}

impl Gaussian {
    /// Checks this Gaussian against the module's validity policy; `index` names it in the error.
    pub fn validate(&self, index: usize) -> Result<()> {
        check_gaussian(
            index,
            &self.mean,
            &self.rotation_wxyz,
            &self.log_scale,
            self.opacity_logit,
            &self.color,
        )
    }
}

/// The optimised parameter groups, in the order the optimiser and the rasterizer's gradients use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ParamGroup {
    /// `means`, 3 floats per Gaussian.
    Means,
    /// `rotations` (w, x, y, z), 4 floats per Gaussian.
    Rotations,
    /// `log_scales`, 3 floats per Gaussian.
    LogScales,
    /// `opacity_logits`, 1 float per Gaussian.
    OpacityLogits,
    /// `colors` (linear RGB), 3 floats per Gaussian.
    Colors,
}

impl ParamGroup {
    /// All groups, in storage order.
    pub const ALL: [ParamGroup; 5] = [
        ParamGroup::Means,
        ParamGroup::Rotations,
        ParamGroup::LogScales,
        ParamGroup::OpacityLogits,
        ParamGroup::Colors,
    ];

    /// Total floats per Gaussian over all groups (3 + 4 + 3 + 1 + 3).
    pub const FLOATS_PER_GAUSSIAN: usize = 14;

    /// Floats per Gaussian in this group.
    pub const fn width(self) -> usize {
        match self {
            ParamGroup::Means => 3,
            ParamGroup::Rotations => 4,
            ParamGroup::LogScales => 3,
            ParamGroup::OpacityLogits => 1,
            ParamGroup::Colors => 3,
        }
    }

    /// Position in [`ParamGroup::ALL`].
    pub const fn index(self) -> usize {
        match self {
            ParamGroup::Means => 0,
            ParamGroup::Rotations => 1,
            ParamGroup::LogScales => 2,
            ParamGroup::OpacityLogits => 3,
            ParamGroup::Colors => 4,
        }
    }

    /// The field name, for messages.
    pub const fn name(self) -> &'static str {
        match self {
            ParamGroup::Means => "means",
            ParamGroup::Rotations => "rotations",
            ParamGroup::LogScales => "log_scales",
            ParamGroup::OpacityLogits => "opacity_logits",
            ParamGroup::Colors => "colors",
        }
    }
}

/// Borrowed structure-of-arrays input for [`GaussianMap::extend_from_slices`]; all slices have the
/// same length.
#[derive(Debug, Clone, Copy)]
pub struct GaussianSlices<'a> {
    /// World positions.
    pub means: &'a [[f32; 3]],
    /// Quaternions (w, x, y, z).
    pub rotations: &'a [[f32; 4]],
    /// Log standard deviations.
    pub log_scales: &'a [[f32; 3]],
    /// Opacity logits.
    pub opacity_logits: &'a [f32],
    /// Linear RGB.
    pub colors: &'a [[f32; 3]],
}

/// Structure-of-arrays Gaussian storage. All vectors have the same length.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GaussianMap {
    /// World positions.
    pub means: Vec<[f32; 3]>,
    /// Quaternions (w, x, y, z).
    pub rotations: Vec<[f32; 4]>,
    /// Log standard deviations.
    pub log_scales: Vec<[f32; 3]>,
    /// Opacity logits.
    pub opacity_logits: Vec<f32>,
    /// Linear RGB.
    pub colors: Vec<[f32; 3]>,
    /// Id of the keyframe that created each Gaussian.
    pub created_by_keyframe: Vec<u32>,
    /// Number of keyframes that observe each Gaussian (maintained by the mapper).
    pub observation_count: Vec<u32>,
}

impl GaussianMap {
    /// Moves every Gaussian into a new gauge: means by `gauge`, sizes by its factor (the
    /// log-scales shift by `ln s`); rotations, opacities and colours are unchanged, so every
    /// render from a camera moved the same way is the same image.
    pub fn change_gauge(&mut self, gauge: &crate::geometry::gauge::GaugeChange) {
        let ln_s = gauge.scale.ln() as f32;
        for m in &mut self.means {
            *m = gauge.point_f32(m);
        }
        for s in &mut self.log_scales {
            for v in s.iter_mut() {
                *v += ln_s;
            }
        }
    }

    /// Bytes of one Gaussian's storage in this struct: its 14 f32 parameters plus the two u32
    /// bookkeeping fields (64 bytes). Optimiser state, gradients and GPU mirrors live elsewhere and
    /// are stated by their owners (see [`GaussianMap::size_in_bytes`]).
    pub const BYTES_PER_GAUSSIAN: u64 = (ParamGroup::FLOATS_PER_GAUSSIAN
        * std::mem::size_of::<f32>()
        + 2 * std::mem::size_of::<u32>()) as u64;

    /// An empty map.
    pub fn new() -> Self {
        Self::default()
    }

    /// An empty map with room for `n` Gaussians in every array.
    pub fn with_capacity(n: usize) -> Self {
        Self {
            means: Vec::with_capacity(n),
            rotations: Vec::with_capacity(n),
            log_scales: Vec::with_capacity(n),
            opacity_logits: Vec::with_capacity(n),
            colors: Vec::with_capacity(n),
            created_by_keyframe: Vec::with_capacity(n),
            observation_count: Vec::with_capacity(n),
        }
    }

    /// Number of Gaussians.
    pub fn len(&self) -> usize {
        self.means.len()
    }

    /// Whether the map holds no Gaussian.
    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }

    /// The i-th Gaussian's parameters.
    pub fn get(&self, i: usize) -> Option<Gaussian> {
        Some(Gaussian {
            mean: *self.means.get(i)?,
            rotation_wxyz: *self.rotations.get(i)?,
            log_scale: *self.log_scales.get(i)?,
            opacity_logit: *self.opacity_logits.get(i)?,
            color: *self.colors.get(i)?,
        })
    }

    /// Bytes per Gaussian: [`GaussianMap::BYTES_PER_GAUSSIAN`].
    pub fn bytes_per_gaussian(&self) -> u64 {
        Self::BYTES_PER_GAUSSIAN
    }

    /// Memory the map costs in total: `len * (BYTES_PER_GAUSSIAN + extra_bytes_per_gaussian)`,
    /// where the caller states the per-Gaussian bytes that live elsewhere (optimiser moments,
    /// gradient buffers, GPU mirrors). Counts elements, not `Vec` capacity, so it is deterministic;
    /// saturates instead of overflowing.
    pub fn size_in_bytes(&self, extra_bytes_per_gaussian: u64) -> u64 {
        (self.len() as u64)
            .saturating_mul(Self::BYTES_PER_GAUSSIAN.saturating_add(extra_bytes_per_gaussian))
    }

    /// Appends one valid Gaussian created by `keyframe` (observation count 0) and returns its index.
    ///
    /// Bypasses the budget: mapping code inserts through
    /// [`BudgetGate::insert`](super::BudgetGate::insert) instead.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] if the Gaussian breaks the validity policy (module docs); the map
    /// is unchanged.
    pub fn push(&mut self, gaussian: Gaussian, keyframe: u32) -> Result<usize> {
        let index = self.len();
        gaussian.validate(index)?;
        self.push_unchecked(&gaussian, keyframe);
        Ok(index)
    }

    /// Appends all `gaussians`, created by `keyframe`; all or nothing. Returns the new indices.
    ///
    /// Bypasses the budget (see [`GaussianMap::push`]).
    ///
    /// # Errors
    /// [`Error::InvalidInput`] naming the first invalid Gaussian (by its would-be map index); the
    /// map is unchanged.
    pub fn extend_from_slice(
        &mut self,
        gaussians: &[Gaussian],
        keyframe: u32,
    ) -> Result<Range<usize>> {
        let start = self.len();
        for (k, g) in gaussians.iter().enumerate() {
            g.validate(start + k)?;
        }
        self.reserve(gaussians.len());
        for g in gaussians {
            self.push_unchecked(g, keyframe);
        }
        Ok(start..self.len())
    }

    /// Appends Gaussians given as structure-of-arrays slices, created by `keyframe`; all or
    /// nothing. Returns the new indices.
    ///
    /// Bypasses the budget (see [`GaussianMap::push`]).
    ///
    /// # Errors
    /// [`Error::SizeMismatch`] if the slices differ in length, [`Error::InvalidInput`] naming the
    /// first invalid Gaussian; the map is unchanged.
    pub fn extend_from_slices(
        &mut self,
        parts: GaussianSlices<'_>,
        keyframe: u32,
    ) -> Result<Range<usize>> {
        let n = parts.means.len();
        for (what, len) in [
            ("rotations", parts.rotations.len()),
            ("log_scales", parts.log_scales.len()),
            ("opacity_logits", parts.opacity_logits.len()),
            ("colors", parts.colors.len()),
        ] {
            if len != n {
                return Err(Error::size_mismatch(
                    format!("GaussianSlices.{what} (vs means)"),
                    n,
                    len,
                ));
            }
        }
        let start = self.len();
        let rows = parts
            .means
            .iter()
            .zip(parts.rotations)
            .zip(parts.log_scales)
            .zip(parts.opacity_logits)
            .zip(parts.colors);
        for (k, ((((m, q), s), o), c)) in rows.clone().enumerate() {
            check_gaussian(start + k, m, q, s, *o, c)?;
        }
        self.reserve(n);
        for ((((m, q), s), o), c) in rows {
            self.means.push(*m);
            self.rotations.push(*q);
            self.log_scales.push(*s);
            self.opacity_logits.push(*o);
            self.colors.push(*c);
            self.created_by_keyframe.push(keyframe);
            self.observation_count.push(0);
        }
        Ok(start..self.len())
    }

    /// Reserves room for `additional` more Gaussians in every array.
    pub fn reserve(&mut self, additional: usize) {
        self.means.reserve(additional);
        self.rotations.reserve(additional);
        self.log_scales.reserve(additional);
        self.opacity_logits.reserve(additional);
        self.colors.reserve(additional);
        self.created_by_keyframe.reserve(additional);
        self.observation_count.reserve(additional);
    }

    /// Keeps the Gaussians whose `keep` flag is true, preserving their order, in one in-place pass
    /// (no allocation). Returns how many were removed. Apply the same mask to the optimiser state.
    ///
    /// # Errors
    /// [`Error::SizeMismatch`] if `keep.len() != self.len()` or the arrays are out of sync; the
    /// map is unchanged.
    pub fn retain(&mut self, keep: &[bool]) -> Result<usize> {
        self.check_lengths()?;
        let n = self.len();
        if keep.len() != n {
            return Err(Error::size_mismatch(
                "GaussianMap::retain mask",
                n,
                keep.len(),
            ));
        }
        let mut w = 0;
        for (r, &k) in keep.iter().enumerate() {
            if k {
                if w != r {
                    self.means[w] = self.means[r];
                    self.rotations[w] = self.rotations[r];
                    self.log_scales[w] = self.log_scales[r];
                    self.opacity_logits[w] = self.opacity_logits[r];
                    self.colors[w] = self.colors[r];
                    self.created_by_keyframe[w] = self.created_by_keyframe[r];
                    self.observation_count[w] = self.observation_count[r];
                }
                w += 1;
            }
        }
        self.truncate(w);
        Ok(n - w)
    }

    /// The keep-mask that removes `indices` (any order, duplicates allowed) from a map of this
    /// size; pass it to [`GaussianMap::retain`] and to the optimiser's `retain`.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] if an index is out of range.
    pub fn keep_mask_without(&self, indices: &[usize]) -> Result<Vec<bool>> {
        let n = self.len();
        let mut keep = vec![true; n];
        for &i in indices {
            match keep.get_mut(i) {
                Some(k) => *k = false,
                None => {
                    return Err(Error::invalid(
                        "Gaussian index to remove",
                        format!("{i} is out of range for a map of {n} Gaussians"),
                    ));
                }
            }
        }
        Ok(keep)
    }

    /// Removes the Gaussians at `indices` (any order, duplicates allowed) and returns the mask it
    /// applied, for the optimiser state.
    ///
    /// # Errors
    /// As [`GaussianMap::keep_mask_without`] and [`GaussianMap::retain`]; the map is unchanged.
    pub fn remove_indices(&mut self, indices: &[usize]) -> Result<Vec<bool>> {
        let keep = self.keep_mask_without(indices)?;
        self.retain(&keep)?;
        Ok(keep)
    }

    /// Shortens every array to `len` Gaussians (no-op if already shorter).
    pub fn truncate(&mut self, len: usize) {
        self.means.truncate(len);
        self.rotations.truncate(len);
        self.log_scales.truncate(len);
        self.opacity_logits.truncate(len);
        self.colors.truncate(len);
        self.created_by_keyframe.truncate(len);
        self.observation_count.truncate(len);
    }

    /// Removes every Gaussian.
    pub fn clear(&mut self) {
        self.truncate(0);
    }

    /// Checks that all arrays have the same length and every Gaussian is valid.
    ///
    /// # Errors
    /// [`Error::SizeMismatch`] for out-of-sync arrays, else [`Error::InvalidInput`] naming the
    /// first invalid Gaussian and field.
    pub fn validate(&self) -> Result<()> {
        self.check_lengths()?;
        for i in 0..self.len() {
            check_gaussian(
                i,
                &self.means[i],
                &self.rotations[i],
                &self.log_scales[i],
                self.opacity_logits[i],
                &self.colors[i],
            )?;
        }
        Ok(())
    }

    /// Indices of every Gaussian that breaks the validity policy, for a caller that prunes them
    /// instead of failing.
    ///
    /// # Errors
    /// [`Error::SizeMismatch`] for out-of-sync arrays.
    pub fn invalid_indices(&self) -> Result<Vec<usize>> {
        self.check_lengths()?;
        Ok((0..self.len())
            .filter(|&i| {
                check_gaussian(
                    i,
                    &self.means[i],
                    &self.rotations[i],
                    &self.log_scales[i],
                    self.opacity_logits[i],
                    &self.colors[i],
                )
                .is_err()
            })
            .collect())
    }

    /// Checks that all seven arrays have the same length.
    ///
    /// # Errors
    /// [`Error::SizeMismatch`] naming the first array that differs from `means`.
    pub fn check_lengths(&self) -> Result<()> {
        let n = self.means.len();
        for (what, len) in [
            ("rotations", self.rotations.len()),
            ("log_scales", self.log_scales.len()),
            ("opacity_logits", self.opacity_logits.len()),
            ("colors", self.colors.len()),
            ("created_by_keyframe", self.created_by_keyframe.len()),
            ("observation_count", self.observation_count.len()),
        ] {
            if len != n {
                return Err(Error::size_mismatch(
                    format!("GaussianMap.{what} (vs means)"),
                    n,
                    len,
                ));
            }
        }
        Ok(())
    }

    /// One parameter group as a flat slice of `len * group.width()` floats (Gaussian-major).
    pub fn group(&self, group: ParamGroup) -> &[f32] {
        match group {
            ParamGroup::Means => self.means.as_flattened(),
            ParamGroup::Rotations => self.rotations.as_flattened(),
            ParamGroup::LogScales => self.log_scales.as_flattened(),
            ParamGroup::OpacityLogits => &self.opacity_logits,
            ParamGroup::Colors => self.colors.as_flattened(),
        }
    }

    /// One parameter group as a flat mutable slice of `len * group.width()` floats.
    pub fn group_mut(&mut self, group: ParamGroup) -> &mut [f32] {
        match group {
            ParamGroup::Means => self.means.as_flattened_mut(),
            ParamGroup::Rotations => self.rotations.as_flattened_mut(),
            ParamGroup::LogScales => self.log_scales.as_flattened_mut(),
            ParamGroup::OpacityLogits => &mut self.opacity_logits,
            ParamGroup::Colors => self.colors.as_flattened_mut(),
        }
    }

    /// All five groups as flat mutable slices at once, in [`ParamGroup::ALL`] order.
    pub fn groups_mut(&mut self) -> [&mut [f32]; 5] {
        [
            self.means.as_flattened_mut(),
            self.rotations.as_flattened_mut(),
            self.log_scales.as_flattened_mut(),
            &mut self.opacity_logits,
            self.colors.as_flattened_mut(),
        ]
    }

    fn push_unchecked(&mut self, g: &Gaussian, keyframe: u32) {
        self.means.push(g.mean);
        self.rotations.push(g.rotation_wxyz);
        self.log_scales.push(g.log_scale);
        self.opacity_logits.push(g.opacity_logit);
        self.colors.push(g.color);
        self.created_by_keyframe.push(keyframe);
        self.observation_count.push(0);
    }
}

fn check_finite(index: usize, field: &str, values: &[f32]) -> Result<()> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(k) => Err(Error::invalid(
            format!("gaussian {index} {field}[{k}]"),
            format!("not finite ({})", values[k]),
        )),
    }
}

fn check_gaussian(
    index: usize,
    mean: &[f32; 3],
    rotation_wxyz: &[f32; 4],
    log_scale: &[f32; 3],
    opacity_logit: f32,
    color: &[f32; 3],
) -> Result<()> {
    check_finite(index, "mean", mean)?;
    check_finite(index, "rotation_wxyz", rotation_wxyz)?;
    check_finite(index, "log_scale", log_scale)?;
    check_finite(index, "opacity_logit", &[opacity_logit])?;
    check_finite(index, "color", color)?;
    let norm_sq: f32 = rotation_wxyz.iter().map(|v| v * v).sum();
    if norm_sq < MIN_QUATERNION_NORM_SQUARED {
        return Err(Error::invalid(
            format!("gaussian {index} rotation_wxyz"),
            format!(
                "degenerate quaternion: squared norm {norm_sq:e} < {MIN_QUATERNION_NORM_SQUARED:e}"
            ),
        ));
    }
    if let Some(k) = log_scale.iter().position(|s| s.abs() > MAX_ABS_LOG_SCALE) {
        return Err(Error::invalid(
            format!("gaussian {index} log_scale[{k}]"),
            format!(
                "{} is outside [-{MAX_ABS_LOG_SCALE}, {MAX_ABS_LOG_SCALE}]",
                log_scale[k]
            ),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests;
