//! New geometry from a dense pointmap source (DUSt3R-like): the keyframe's own dense points,
//! brought into map units by a per-keyframe robust fit of their depth to the map's rendered depth
//! on pixels the map already covers opaquely (there the rendered depth is the map's surface).
//!
//! The points are frame a's of a pair `(keyframe, neighbour)`, so they are in the keyframe's own
//! camera and go into the map with the keyframe's pose (never the neighbour's: the reference code
//! places a pair's points with the current keyframe's pose whichever camera they are in, which
//! offsets them by one inter-frame motion when they are in the other one). The map is rendered at
//! the keyframe's pose at the pointmap's grid resolution; on pixels where that render is opaque
//! (>= 0.95) and the source confident, the fit ([`fit_depth_scale`] in [`super::scale`]:
//! weighted median of the log depth ratios, then Huber IRLS with an outlier gate) gives `m`, map
//! units per source unit. A failed guard (too little overlap with the map, too few inliers, too
//! much spread) inserts nothing from that keyframe: a wrong scale would put a whole keyframe's
//! geometry at the wrong depth. Nothing is chained, so one bad keyframe does not spoil the next.
//!
//! Colours come from the keyframe's image at the mapping resolution (the point projected with
//! its intrinsics); the insertion policy ([`super::insertion`]) then keeps only what the map
//! does not explain, voxel-subsampled, under the budget.

use crate::error::{Error, Result};
use crate::geometry::Intrinsics;
use crate::imgproc::ImageF32;
use crate::pointmap::DensePointmap;
use crate::render::RenderOutput;

use super::scale::{
    DepthSample, DepthScaleConfig, ScaleEstimate, ScaleVerdict, collect_dense_depth_samples,
    fit_depth_scale,
};

/// A keyframe's dense points as its source gave them.
#[derive(Debug, Clone, PartialEq)]
pub struct DenseCandidates {
    /// Per-pixel points in the keyframe's camera frame, the source's (arbitrary) units.
    pub points: DensePointmap,
    /// Intrinsics of the pointmap's grid (the same camera as the keyframe's image, at the
    /// source's resolution).
    pub intrinsics: Intrinsics,
}

/// Settings of the dense insertion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DenseInsertionConfig {
    /// The per-keyframe scale fit (opacity 0.95, at least 50 pixels).
    pub depth_scale: DepthScaleConfig,
    /// Every `stride`-th pixel in each direction becomes a candidate (the voxel hierarchy
    /// subsamples further).
    pub stride: usize,
    /// Candidates need at least this source confidence (in [0, 1]).
    pub min_confidence: f32,
}

impl Default for DenseInsertionConfig {
    /// The fit's defaults, every pixel, confidence >= 0.1.
    fn default() -> Self {
        Self {
            depth_scale: DepthScaleConfig::default(),
            stride: 1,
            min_confidence: 0.1,
        }
    }
}

impl DenseInsertionConfig {
    /// Checks every field (errors name it under `mapping.dense.`).
    pub fn validate(&self) -> Result<()> {
        self.depth_scale.validate()?;
        if self.stride == 0 {
            return Err(Error::invalid("mapping.dense.stride", "must be at least 1"));
        }
        if !(0.0..=1.0).contains(&self.min_confidence) {
            return Err(Error::invalid(
                "mapping.dense.min_confidence",
                format!("must be in [0, 1], got {}", self.min_confidence),
            ));
        }
        Ok(())
    }
}

/// A keyframe's dense points in map units, ready for the insertion policy.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ScaledDensePoints {
    /// Points in the keyframe's camera frame, map units (empty when the fit was weak).
    pub points_c: Vec<[f32; 3]>,
    /// Their colours from the keyframe image.
    pub colors: Vec<[f32; 3]>,
    /// Their source confidences.
    pub confidences: Vec<f32>,
}

/// Fits the scale of `candidates` against `render` (the map at the keyframe's pose, rendered
/// with `candidates.intrinsics`) and returns the fit with the scaled points (none when the fit
/// is weak; module docs). Colours are sampled from `image` (RGB, intrinsics `k_image`); points
/// that project outside it are dropped. `samples` is scratch.
///
/// # Errors
/// [`Error::SizeMismatch`] when the grid, the render, the intrinsics or the image disagree in
/// size; an invalid config.
pub fn scale_dense_points(
    candidates: &DenseCandidates,
    render: &RenderOutput,
    image: &ImageF32,
    k_image: &Intrinsics,
    config: &DenseInsertionConfig,
    samples: &mut Vec<DepthSample>,
) -> Result<(ScaleEstimate, ScaledDensePoints)> {
    config.validate()?;
    let grid = &candidates.points;
    let k = &candidates.intrinsics;
    if (k.width as usize, k.height as usize) != (grid.width, grid.height) {
        return Err(Error::size_mismatch(
            "dense pointmap grid",
            format!("{}x{} (its intrinsics)", k.width, k.height),
            format!("{}x{}", grid.width, grid.height),
        ));
    }
    if image.channels() != 3
        || (image.width(), image.height()) != (k_image.width as usize, k_image.height as usize)
    {
        return Err(Error::size_mismatch(
            "dense insertion keyframe image",
            format!("{}x{}x3", k_image.width, k_image.height),
            format!("{}x{}x{}", image.width(), image.height(), image.channels()),
        ));
    }
    collect_dense_depth_samples(
        grid,
        &render.depth,
        &render.opacity,
        &config.depth_scale,
        samples,
    )?;
    let estimate = fit_depth_scale(samples, f64::NAN, &config.depth_scale.robust);
    let mut out = ScaledDensePoints::default();
    if estimate.verdict != ScaleVerdict::Ok {
        return Ok((estimate, out));
    }
    let m = estimate.scale as f32;
    for y in (0..grid.height).step_by(config.stride) {
        for x in (0..grid.width).step_by(config.stride) {
            let i = y * grid.width + x;
            let c = grid.confidence[i];
            let p = grid.points_a[i];
            if !(c >= config.min_confidence && p.iter().all(|v| v.is_finite()) && p[2] > 0.0) {
                continue;
            }
            let q = [p[0] * m, p[1] * m, p[2] * m];
            let u = k_image.fx * f64::from(q[0]) / f64::from(q[2]) + k_image.cx;
            let v = k_image.fy * f64::from(q[1]) / f64::from(q[2]) + k_image.cy;
            let Some(color) = image.bilinear_rgb(u, v) else {
                continue;
            };
            out.points_c.push(q);
            out.colors.push(color);
            out.confidences.push(c);
        }
    }
    Ok((estimate, out))
}

#[cfg(test)]
mod tests;
