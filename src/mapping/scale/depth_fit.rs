//! The per-keyframe (or per-pair) fit of a point set's depths to the map's rendered depth: on
//! pixels where the map is opaque (rendered opacity >= 0.95) and the source is confident, `m` is
//! the robust fit of `rendered depth = m x source depth` in the log domain ([`super::robust`]: the
//! weighted median of `ln(d_map / d_src)`, then Huber IRLS with a hard outlier gate), accepted only
//! when it passes the support / inlier / spread guard. Nothing is chained, so no error accumulates
//! from keyframe to keyframe.
//!
//! Samples come from a dense source's grid ([`collect_dense_depth_samples`], the pointmap's pixel
//! `i` against the render's pixel `i`) or from sparse points ([`rendered_depth_at`], the render at
//! the point's nearest pixel).

use crate::error::{Error, Result};
use crate::imgproc::ImageF32;
use crate::pointmap::DensePointmap;

use super::robust::{
    LogSample, RobustScaleConfig, ScaleEstimate, WeakReason, judge, robust_location,
};

/// One pixel of the per-keyframe fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthSample {
    /// The source's depth (camera z), source units.
    pub source_depth: f64,
    /// The rendered depth (`sum z alpha T / opacity`), map units.
    pub map_depth: f64,
    /// Confidence weight, > 0.
    pub weight: f64,
}

/// Settings of the per-keyframe depth fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthScaleConfig {
    /// Pixels count only where the rendered opacity is at least this (0.95): there the rendered
    /// depth is the map's surface, not a blend with empty space.
    pub min_opacity: f32,
    /// Pixels count only where the source's confidence is above this (0).
    pub min_confidence: f32,
    /// The estimator; at least 50 pixels.
    pub robust: RobustScaleConfig,
}

impl Default for DepthScaleConfig {
    fn default() -> Self {
        Self {
            min_opacity: 0.95,
            min_confidence: 0.0,
            robust: RobustScaleConfig::with_min_support(50),
        }
    }
}

impl DepthScaleConfig {
    /// Checks every field; errors name it (prefixed `mapping.depth_scale.`).
    pub fn validate(&self) -> Result<()> {
        if !(self.min_opacity > 0.0 && self.min_opacity <= 1.0) {
            return Err(Error::invalid(
                "mapping.depth_scale.min_opacity",
                format!("must be in (0, 1], got {}", self.min_opacity),
            ));
        }
        if !(self.min_confidence.is_finite() && self.min_confidence >= 0.0) {
            return Err(Error::invalid(
                "mapping.depth_scale.min_confidence",
                format!("must be finite and >= 0, got {}", self.min_confidence),
            ));
        }
        self.robust.validate("mapping.depth_scale.robust")
    }
}

/// The rendered depth (`depth / opacity`) at the pixel nearest to `pixel` where the opacity is at
/// least `min_opacity`, or `None` (outside the image, too transparent, not finite and positive).
/// For sparse sources: pair it with the point's depth to make a [`DepthSample`].
pub fn rendered_depth_at(
    render_depth: &ImageF32,
    render_opacity: &ImageF32,
    pixel: [f64; 2],
    min_opacity: f32,
) -> Option<f64> {
    let (x, y) = (pixel[0].round(), pixel[1].round());
    let (w, h) = (render_opacity.width(), render_opacity.height());
    if !(x >= 0.0 && y >= 0.0 && x < w as f64 && y < h as f64)
        || render_depth.width() != w
        || render_depth.height() != h
    {
        return None;
    }
    let (x, y) = (x as usize, y as usize);
    let opacity = render_opacity.get(x, y, 0);
    if opacity.is_nan() || opacity < min_opacity {
        return None;
    }
    let d = f64::from(render_depth.get(x, y, 0)) / f64::from(opacity);
    (d.is_finite() && d > 0.0).then_some(d)
}

/// Appends to `out` (cleared first) a [`DepthSample`] for every pixel where the dense pointmap is
/// confident and finite in front of the camera and the render is opaque (`config`); weights are
/// the confidences (floored at 1e-6).
///
/// # Errors
/// [`Error::SizeMismatch`] when the pointmap grid, its arrays and the render images differ in size.
pub fn collect_dense_depth_samples(
    pointmap: &DensePointmap,
    render_depth: &ImageF32,
    render_opacity: &ImageF32,
    config: &DepthScaleConfig,
    out: &mut Vec<DepthSample>,
) -> Result<()> {
    out.clear();
    let (w, h) = (pointmap.width, pointmap.height);
    let n = w * h;
    if pointmap.points_a.len() != n || pointmap.confidence.len() != n {
        return Err(Error::size_mismatch(
            "dense pointmap arrays",
            n,
            format!(
                "{} points, {} confidences",
                pointmap.points_a.len(),
                pointmap.confidence.len()
            ),
        ));
    }
    for (what, img) in [
        ("render depth", render_depth),
        ("render opacity", render_opacity),
    ] {
        if img.width() != w || img.height() != h || img.channels() != 1 {
            return Err(Error::size_mismatch(
                what,
                format!("{w}x{h}x1 (the pointmap grid)"),
                format!("{}x{}x{}", img.width(), img.height(), img.channels()),
            ));
        }
    }
    let (depth, opacity) = (render_depth.plane(0), render_opacity.plane(0));
    for i in 0..n {
        let c = pointmap.confidence[i];
        let z = f64::from(pointmap.points_a[i][2]);
        let o = opacity[i];
        if !(c > config.min_confidence && z.is_finite() && z > 0.0 && o >= config.min_opacity) {
            continue;
        }
        let d = f64::from(depth[i]) / f64::from(o);
        if d.is_finite() && d > 0.0 {
            out.push(DepthSample {
                source_depth: z,
                map_depth: d,
                weight: f64::from(c).max(1e-6),
            });
        }
    }
    Ok(())
}

/// The per-keyframe, non-chained fit `map_depth = m x source_depth` (module docs). Samples that
/// are not finite and positive are ignored. On a failed guard the result carries `previous`.
pub fn fit_depth_scale(
    samples: &[DepthSample],
    previous: f64,
    config: &RobustScaleConfig,
) -> ScaleEstimate {
    let mut logs: Vec<LogSample> = samples
        .iter()
        .filter(|s| {
            s.source_depth.is_finite()
                && s.source_depth > 0.0
                && s.map_depth.is_finite()
                && s.map_depth > 0.0
                && s.weight.is_finite()
                && s.weight > 0.0
        })
        .map(|s| LogSample {
            value: s.map_depth.ln() - s.source_depth.ln(),
            weight: s.weight,
        })
        .collect();
    let support = logs.len();
    if support < config.min_support {
        return ScaleEstimate::weak(previous, WeakReason::TooFewSamples, support);
    }
    let mut scratch = Vec::with_capacity(support);
    let location = robust_location(&mut logs, config, &mut scratch);
    judge(location, support, previous, config)
}
