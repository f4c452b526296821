//! The far-field background: Gaussians on a sphere far beyond the median depth, where a keyframe
//! sees sky, so that renders of other frames are not black there (the far-field alternative to
//! the learnable background colour). Outdoor frames are a third sky; without this the photometric loss either
//! pulls foreground Gaussians into the sky or leaves holes.
//!
//! For every `stride x stride` block of the keyframe whose pixels are mostly sky, one Gaussian is
//! placed on the ray through the sky pixels' mean position at range `R = distance_factor x median
//! depth` from the camera centre, with the sky pixels' mean colour, isotropic `sigma = 0.6 stride
//! z / f` (`z` the point's depth: it covers its block with its neighbours' overlap) and opacity
//! `opacity`. Sky pixels come from a given mask (e.g. a segmentation; the synthetic street's
//! ground truth) or from the heuristic "the map does not cover it (rendered opacity below
//! `max_map_opacity`) and it is bright (luminance at least `min_luminance`)".
//!
//! Far-field Gaussians render depth too: the keyframe policy's median rendered depth should be
//! taken over pixels the far field does not dominate (the caller knows their index range from
//! the report).

use std::ops::Range;

use nalgebra::{Vector2, Vector3};

use super::insertion::{MapView, median_rendered_depth};
use crate::error::{Error, Result};
use crate::gaussians::coarsen::{CoarsenConfig, CoarsenInputs, CoarsenReport, coarsen_to_fit};
use crate::gaussians::map::MAX_ABS_LOG_SCALE;
use crate::gaussians::{BudgetGate, Gaussian, GaussianMap};
use crate::imgproc::ImageF32;

/// Far-field parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SkyConfig {
    /// Sphere radius in median depths.
    pub distance_factor: f32,
    /// Block side, pixels (one Gaussian per sky block).
    pub stride_px: u32,
    /// A block needs at least this fraction of sky pixels.
    pub min_sky_fraction: f32,
    /// Heuristic mask: rendered opacity below this ...
    pub max_map_opacity: f32,
    /// ... and Rec. 709 luminance at least this.
    pub min_luminance: f32,
    /// Opacity of a far-field Gaussian.
    pub opacity: f32,
    /// Heuristic mask: keep only the candidate regions 4-connected to the image's top row (the
    /// sky of an upright camera reaches it; a bright, untextured patch of road that the map
    /// has not covered yet does not).
    pub top_connected: bool,
}

impl Default for SkyConfig {
    /// 50 median depths, 16-pixel blocks at least half sky, heuristic opacity < 0.5 (the
    /// insertion's "not explained") and luminance >= 0.45 in regions connected to the top row,
    /// opacity 0.9 (the sky is opaque; the reference's 0.5 would leave half the background
    /// black until optimised).
    fn default() -> Self {
        Self {
            distance_factor: 50.0,
            stride_px: 16,
            min_sky_fraction: 0.5,
            max_map_opacity: 0.5,
            min_luminance: 0.45,
            opacity: 0.9,
            top_connected: true,
        }
    }
}

impl SkyConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        if !(self.distance_factor.is_finite() && self.distance_factor > 1.0) {
            return Err(Error::invalid(
                "sky.distance_factor",
                format!("must be finite and > 1, got {}", self.distance_factor),
            ));
        }
        if self.stride_px == 0 {
            return Err(Error::invalid("sky.stride_px", "must be > 0"));
        }
        for (name, v) in [
            ("min_sky_fraction", self.min_sky_fraction),
            ("max_map_opacity", self.max_map_opacity),
            ("min_luminance", self.min_luminance),
        ] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(Error::invalid(
                    format!("sky.{name}"),
                    format!("must be in [0, 1], got {v}"),
                ));
            }
        }
        if !(self.opacity > 0.0 && self.opacity < 1.0) {
            return Err(Error::invalid(
                "sky.opacity",
                format!("must be in (0, 1), got {}", self.opacity),
            ));
        }
        Ok(())
    }
}

/// Which pixels are sky.
#[derive(Debug, Clone, Copy)]
#[allow(dead_code, reason = "only the unit tests use it")]
pub enum SkyMask<'a> {
    /// Row-major, `true` = sky, one entry per pixel of the view.
    Given(&'a [bool]),
    /// Low rendered opacity and high luminance (module docs).
    Heuristic,
}

/// The sky mask the heuristic of `config` gives for `image` over `view`.
///
/// # Errors
/// [`Error::SizeMismatch`] unless `image` is RGB of the view's size.
pub fn heuristic_sky_mask(
    image: &ImageF32,
    view: &MapView<'_>,
    config: &SkyConfig,
) -> Result<Vec<bool>> {
    check_image(image, view)?;
    let opacity = view.render().opacity.data();
    let (r, g, b) = (image.plane(0), image.plane(1), image.plane(2));
    let candidates: Vec<bool> = (0..opacity.len())
        .map(|i| {
            let luma = 0.2126 * r[i] + 0.7152 * g[i] + 0.0722 * b[i];
            opacity[i] < config.max_map_opacity && luma >= config.min_luminance
        })
        .collect();
    Ok(if config.top_connected {
        connected_to_top(&candidates, image.width())
    } else {
        candidates
    })
}

/// The pixels of `mask` (row-major, `width` wide) 4-connected through `mask` to its top row.
pub fn connected_to_top(mask: &[bool], width: usize) -> Vec<bool> {
    let mut out = vec![false; mask.len()];
    if width == 0 {
        return out;
    }
    let mut stack: Vec<usize> = (0..width.min(mask.len())).filter(|&i| mask[i]).collect();
    for &i in &stack {
        out[i] = true;
    }
    while let Some(i) = stack.pop() {
        let (x, y) = (i % width, i / width);
        let neighbours = [
            (x > 0).then(|| i - 1),
            (x + 1 < width).then(|| i + 1),
            (y > 0).then(|| i - width),
            (i + width < mask.len()).then(|| i + width),
        ];
        for j in neighbours.into_iter().flatten() {
            if mask[j] && !out[j] {
                out[j] = true;
                stack.push(j);
            }
        }
    }
    out
}

fn check_image(image: &ImageF32, view: &MapView<'_>) -> Result<()> {
    let want = (view.camera().width(), view.camera().height(), 3);
    let got = (image.width(), image.height(), image.channels());
    if got != want {
        return Err(Error::size_mismatch(
            "sky keyframe image",
            format!("{}x{}x3", want.0, want.1),
            format!("{}x{}x{}", got.0, got.1, got.2),
        ));
    }
    Ok(())
}

/// The far-field Gaussians for `image` seen from `view`'s camera (module docs); `median_depth` in
/// map units, else the view's median rendered depth.
///
/// # Errors
/// [`Error::InvalidInput`] for an invalid config, [`Error::SizeMismatch`] for an image or mask of
/// the wrong size, [`Error::Degenerate`] when no median depth is given or rendered.
#[allow(dead_code, reason = "only the unit tests use it")]
pub fn sky_gaussians(
    image: &ImageF32,
    view: &MapView<'_>,
    mask: SkyMask<'_>,
    median_depth: Option<f32>,
    config: &SkyConfig,
) -> Result<Vec<Gaussian>> {
    config.validate()?;
    check_image(image, view)?;
    let heuristic;
    let mask: &[bool] = match mask {
        SkyMask::Given(m) => m,
        SkyMask::Heuristic => {
            heuristic = heuristic_sky_mask(image, view, config)?;
            &heuristic
        }
    };
    let (w, h) = (view.camera().width(), view.camera().height());
    if mask.len() != w * h {
        return Err(Error::size_mismatch(
            "sky mask (width * height)",
            w * h,
            mask.len(),
        ));
    }
    let median = median_depth
        .filter(|d| d.is_finite() && *d > 0.0)
        .or_else(|| median_rendered_depth(view.render()))
        .ok_or_else(|| {
            Error::degenerate("sky far field", "no median depth given and none rendered")
        })?;
    let range = f64::from(config.distance_factor * median);
    let k = view.camera().intrinsics;
    let t_wc = view.camera().t_cw.inverse();
    let centre = t_wc.translation;
    let stride = config.stride_px as usize;
    let logit = (config.opacity / (1.0 - config.opacity)).ln();
    let mut out = Vec::new();
    for by in (0..h).step_by(stride) {
        for bx in (0..w).step_by(stride) {
            let (mut n, mut total) = (0usize, 0usize);
            let mut uv = Vector2::zeros();
            let mut rgb = [0.0f64; 3];
            for y in by..(by + stride).min(h) {
                for x in bx..(bx + stride).min(w) {
                    total += 1;
                    let i = y * w + x;
                    if mask[i] {
                        n += 1;
                        uv += Vector2::new(x as f64, y as f64);
                        for (c, v) in rgb.iter_mut().enumerate() {
                            *v += f64::from(image.plane(c)[i]);
                        }
                    }
                }
            }
            if n == 0 || (n as f32) < config.min_sky_fraction * total as f32 {
                continue;
            }
            let uv = uv / n as f64;
            let ray = Vector3::new((uv.x - k.cx) / k.fx, (uv.y - k.cy) / k.fy, 1.0);
            let z = range / ray.norm();
            let p_w = centre + t_wc.rotation.act(&(ray * z));
            let sigma = 0.6 * config.stride_px as f64 * z / (0.5 * (k.fx + k.fy));
            let ls = (sigma.ln() as f32).clamp(-MAX_ABS_LOG_SCALE, MAX_ABS_LOG_SCALE);
            let g = Gaussian {
                mean: [p_w.x as f32, p_w.y as f32, p_w.z as f32],
                rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
                log_scale: [ls; 3],
                opacity_logit: logit,
                color: rgb.map(|v| (v / n as f64) as f32),
            };
            if g.validate(out.len()).is_ok() {
                out.push(g);
            }
        }
    }
    Ok(out)
}

/// What [`insert_sky`] did.
#[derive(Debug, Clone, Default, PartialEq)]
#[allow(dead_code, reason = "only the unit tests use it")]
pub struct SkyReport {
    /// Map indices of the far-field Gaussians.
    pub inserted: Range<usize>,
    /// The coarsening that made room.
    pub coarsen: CoarsenReport,
}

/// Adds the far field of [`sky_gaussians`] to `map` through the budget gate, coarsening first
/// if needed.
///
/// # Errors
/// As [`sky_gaussians`], [`coarsen_to_fit`] and [`BudgetGate::insert`].
#[allow(clippy::too_many_arguments)]
#[allow(dead_code, reason = "only the unit tests use it")]
pub fn insert_sky(
    map: &mut GaussianMap,
    gate: &BudgetGate,
    image: &ImageF32,
    view: &MapView<'_>,
    mask: SkyMask<'_>,
    median_depth: Option<f32>,
    coarsen_inputs: &CoarsenInputs<'_>,
    keyframe: u32,
    config: &SkyConfig,
) -> Result<SkyReport> {
    let gaussians = sky_gaussians(image, view, mask, median_depth, config)?;
    let coarsen = coarsen_to_fit(
        map,
        gate,
        gaussians.len(),
        coarsen_inputs,
        &CoarsenConfig::default(),
    )?;
    let inserted = gate.insert(map, &gaussians, keyframe)?;
    tracing::debug!(sky = inserted.len(), map = map.len(), "inserted far field");
    Ok(SkyReport { inserted, coarsen })
}

#[cfg(test)]
mod tests {
    use super::connected_to_top;

    #[test]
    fn only_regions_reaching_the_top_row_are_kept() {
        // 5x4: a region touching the top (left), a blob below that does not (right), joined
        // to nothing; an L-shaped region reaching the top through a thin column.
        #[rustfmt::skip]
        let m = [
            1, 1, 0, 0, 1,
            1, 0, 0, 0, 1,
            0, 0, 1, 1, 1,
            0, 1, 1, 0, 0,
        ].map(|v| v == 1);
        #[rustfmt::skip]
        let want = [
            1, 1, 0, 0, 1,
            1, 0, 0, 0, 1,
            0, 0, 1, 1, 1,
            0, 1, 1, 0, 0,
        ].map(|v| v == 1);
        assert_eq!(connected_to_top(&m, 5), want);
        #[rustfmt::skip]
        let island = [
            1, 0, 0,
            0, 0, 0,
            0, 1, 1,
        ].map(|v| v == 1);
        #[rustfmt::skip]
        let kept = [
            1, 0, 0,
            0, 0, 0,
            0, 0, 0,
        ].map(|v| v == 1);
        assert_eq!(connected_to_top(&island, 3), kept);
        assert!(connected_to_top(&[], 0).is_empty());
    }
}
