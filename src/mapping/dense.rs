//! New geometry from a dense pointmap source (DUSt3R-like): the keyframe's own dense points,
//! brought into map units by a per-keyframe robust fit against the map (issue 6, "DUSt3R source:
//! per keyframe, a robust non-chained fit (median or IRLS) of the pointmap depth to the rendered
//! depth on high-opacity covisible pixels").
//!
//! The points are frame a's of a pair `(keyframe, neighbour)`, so they are in the keyframe's own
//! camera and go into the map with the keyframe's pose (never the neighbour's: reference bug
//! §1.16.6). The map is rendered at the keyframe's pose at the pointmap's grid resolution; on
//! pixels where that render is opaque (>= 0.95) and the source confident, the fit
//! ([`fit_depth_scale`]: weighted median of the log depth ratios, then Huber IRLS with an outlier
//! gate) gives `m`, map units per source unit. A failed guard (too little overlap with the map,
//! too few inliers, too much spread) inserts nothing from that keyframe: a wrong scale would put
//! a whole keyframe's geometry at the wrong depth. Nothing is chained, so one bad keyframe does
//! not spoil the next.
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
mod tests {
    use nalgebra::Vector2;

    use super::*;
    use crate::geometry::ransac::Pcg32;

    fn k(w: u32, h: u32) -> Intrinsics {
        let s = f64::from(w) / 160.0;
        Intrinsics::new(
            120.0 * s,
            120.0 * s,
            (f64::from(w) - 1.0) / 2.0,
            (f64::from(h) - 1.0) / 2.0,
            w,
            h,
        )
        .unwrap()
    }

    /// A slanted scene: depth in metres at grid pixel (x, y).
    fn depth_m(x: usize, y: usize) -> f64 {
        3.0 + 0.05 * x as f64 + 0.12 * y as f64
    }

    /// The source's dense points at `per_metre` source units per metre, a fraction `bad` of
    /// them at a wrong depth (x 0.3 .. 3), confidence 0.9.
    fn candidates(per_metre: f64, bad: f64) -> DenseCandidates {
        let kk = k(160, 96);
        let mut rng = Pcg32::new(5);
        let mut points_a = Vec::new();
        for y in 0..96 {
            for x in 0..160 {
                let wrong = f64::from(rng.below(1000)) / 1000.0 < bad;
                let f = if wrong {
                    0.3 + 2.7 * f64::from(rng.below(1000)) / 1000.0
                } else {
                    1.0
                };
                let p = kk.unproject(
                    &Vector2::new(x as f64, y as f64),
                    depth_m(x, y) * per_metre * f,
                );
                points_a.push([p.x as f32, p.y as f32, p.z as f32]);
            }
        }
        DenseCandidates {
            points: DensePointmap {
                width: 160,
                height: 96,
                confidence: vec![0.9; points_a.len()],
                points_a,
            },
            intrinsics: kk,
        }
    }

    /// The map's render at `map_per_metre` map units per metre, opaque only on the rows
    /// `opaque_rows` (the rest is new to the map).
    fn render(map_per_metre: f64, opaque_rows: std::ops::Range<usize>) -> RenderOutput {
        let mut r = RenderOutput::new(160, 96).unwrap();
        for y in 0..96 {
            for x in 0..160 {
                if opaque_rows.contains(&y) {
                    r.opacity.set(x, y, 0, 1.0);
                    r.depth.set(x, y, 0, (depth_m(x, y) * map_per_metre) as f32);
                }
            }
        }
        r
    }

    #[test]
    fn the_keyframe_scale_is_fitted_to_the_map_within_one_percent_with_30_percent_outliers() {
        let c = candidates(3.7, 0.3);
        // The map covers only the upper third: the rest is what gets inserted.
        let r = render(0.4, 0..32);
        let image = ImageF32::zeros(320, 192, 3).unwrap();
        let mut samples = Vec::new();
        let (est, pts) = scale_dense_points(
            &c,
            &r,
            &image,
            &k(320, 192),
            &DenseInsertionConfig::default(),
            &mut samples,
        )
        .unwrap();
        let truth = 0.4 / 3.7;
        assert_eq!(est.verdict, ScaleVerdict::Ok);
        assert!(
            (est.scale / truth - 1.0).abs() < 0.01,
            "{} vs {truth}",
            est.scale
        );
        // Every finite confident point comes out (outliers too: the insertion policy and the
        // BA judge points, the fit judges the keyframe), at the fitted scale.
        assert!(pts.points_c.len() > 15_000, "{}", pts.points_c.len());
        let p = c.points.points_a[50 * 160 + 80];
        let q = pts
            .points_c
            .iter()
            .find(|q| (q[0] / p[0] - est.scale as f32).abs() < 1e-3);
        assert!(q.is_some());
    }

    #[test]
    fn too_little_overlap_inserts_nothing() {
        let c = candidates(3.7, 0.0);
        // Opaque on 40 pixels only: below the 50-pixel support.
        let mut r = render(0.4, 0..0);
        for x in 0..40 {
            r.opacity.set(x, 10, 0, 1.0);
            r.depth.set(x, 10, 0, 1.0);
        }
        let image = ImageF32::zeros(160, 96, 3).unwrap();
        let (est, pts) = scale_dense_points(
            &c,
            &r,
            &image,
            &k(160, 96),
            &DenseInsertionConfig::default(),
            &mut Vec::new(),
        )
        .unwrap();
        assert!(matches!(est.verdict, ScaleVerdict::Weak(_)));
        assert!(pts.points_c.is_empty());
    }

    #[test]
    fn mismatched_sizes_are_refused() {
        let c = candidates(1.0, 0.0);
        let r = RenderOutput::new(80, 48).unwrap();
        let image = ImageF32::zeros(160, 96, 3).unwrap();
        let cfg = DenseInsertionConfig::default();
        assert!(matches!(
            scale_dense_points(&c, &r, &image, &k(160, 96), &cfg, &mut Vec::new()),
            Err(Error::SizeMismatch { .. })
        ));
        let r = RenderOutput::new(160, 96).unwrap();
        assert!(matches!(
            scale_dense_points(&c, &r, &image, &k(320, 192), &cfg, &mut Vec::new()),
            Err(Error::SizeMismatch { .. })
        ));
        let bad = DenseInsertionConfig { stride: 0, ..cfg };
        assert!(scale_dense_points(&c, &r, &image, &k(160, 96), &bad, &mut Vec::new()).is_err());
    }
}
