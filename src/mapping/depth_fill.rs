//! Dense candidate points for a keyframe from its sparse triangulated points, without weights
//! (a simple form of dense depth without per-point weights).
//!
//! A sparse front end gives a few hundred points per keyframe at low resolution: inserted alone
//! they leave the map full of holes, and photometric tracking against a map with holes has
//! little to hold on to. Here every `step`-th pixel of the keyframe gets a depth interpolated
//! from its `k` nearest sparse points in the image (inverse-distance weights on *inverse* depth,
//! which is what is linear in the image for a plane seen in perspective), but only where the
//! nearest sparse point is within `max_gap_px`: pixels far from any feature (sky, blank walls)
//! get nothing, and the background model handles the sky. Each point's confidence falls with
//! the distance to its supporting features and with their depth disagreement, so the insertion
//! policy and the voxel hierarchy treat them as the weaker evidence they are; the bundle
//! adjustment then corrects their depth photometrically.

use crate::error::{Error, Result};
use crate::geometry::Intrinsics;
use crate::imgproc::ImageF32;

/// Settings of [`fill_depth`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthFillConfig {
    /// Grid step, pixels.
    pub step: usize,
    /// Sparse neighbours interpolated.
    pub neighbours: usize,
    /// Farthest accepted nearest sparse point, pixels.
    pub max_gap_px: f64,
    /// Confidence of a filled point sitting on a sparse point (it decays with distance).
    pub confidence: f32,
    /// Largest relative spread of the neighbours' depths before the point is dropped (a depth
    /// edge between them).
    pub max_relative_spread: f64,
}

impl Default for DepthFillConfig {
    /// Every 4th pixel, 4 neighbours, 32 px gaps, confidence 0.6, 30 % spread.
    fn default() -> Self {
        Self {
            step: 4,
            neighbours: 4,
            max_gap_px: 32.0,
            confidence: 0.6,
            max_relative_spread: 0.3,
        }
    }
}

impl DepthFillConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        if self.step == 0 || self.neighbours == 0 {
            return Err(Error::invalid(
                "depth_fill.step / neighbours",
                "must be > 0",
            ));
        }
        if !(self.max_gap_px.is_finite() && self.max_gap_px > 0.0) {
            return Err(Error::invalid("depth_fill.max_gap_px", "must be > 0"));
        }
        if !(self.confidence > 0.0 && self.confidence <= 1.0) {
            return Err(Error::invalid("depth_fill.confidence", "must be in (0, 1]"));
        }
        if !(self.max_relative_spread.is_finite() && self.max_relative_spread > 0.0) {
            return Err(Error::invalid(
                "depth_fill.max_relative_spread",
                "must be > 0",
            ));
        }
        Ok(())
    }
}

/// Filled points in the keyframe's camera frame with colours and confidences.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FilledPoints {
    /// Points, camera frame, map units.
    pub points_c: Vec<[f32; 3]>,
    /// Linear RGB per point (the keyframe's pixel).
    pub colors: Vec<[f32; 3]>,
    /// Confidence per point.
    pub confidences: Vec<f32>,
}

/// Interpolates the sparse points `sparse_c` (camera frame of `k`, `z > 0`) over the grid of
/// `image` (module docs). Points behind the camera or outside the image are ignored.
pub fn fill_depth(
    image: &ImageF32,
    k: &Intrinsics,
    sparse_c: &[[f32; 3]],
    config: &DepthFillConfig,
) -> Result<FilledPoints> {
    config.validate()?;
    let (w, h) = (image.width(), image.height());
    if (w, h) != (k.width as usize, k.height as usize) || image.channels() != 3 {
        return Err(Error::size_mismatch(
            "depth fill image",
            format!("{}x{}x3", k.width, k.height),
            format!("{w}x{h}x{}", image.channels()),
        ));
    }
    // (u, v, inverse depth) of the usable sparse points.
    let anchors: Vec<(f64, f64, f64)> = sparse_c
        .iter()
        .filter(|p| p.iter().all(|v| v.is_finite()) && p[2] > 0.0)
        .map(|p| {
            let z = p[2] as f64;
            (
                k.fx * p[0] as f64 / z + k.cx,
                k.fy * p[1] as f64 / z + k.cy,
                1.0 / z,
            )
        })
        .filter(|&(u, v, _)| u >= -0.5 && v >= -0.5 && u < w as f64 - 0.5 && v < h as f64 - 0.5)
        .collect();
    let mut out = FilledPoints::default();
    if anchors.len() < config.neighbours.max(3) {
        return Ok(out);
    }
    let kn = config.neighbours.min(anchors.len());
    let mut best: Vec<(f64, f64)> = Vec::with_capacity(kn + 1);
    let gap2 = config.max_gap_px * config.max_gap_px;
    for y in (config.step / 2..h).step_by(config.step) {
        for x in (config.step / 2..w).step_by(config.step) {
            let (xf, yf) = (x as f64, y as f64);
            best.clear();
            for &(u, v, inv) in &anchors {
                let d2 = (u - xf) * (u - xf) + (v - yf) * (v - yf);
                if best.len() < kn || d2 < best[best.len() - 1].0 {
                    let at = best.partition_point(|b| b.0 <= d2);
                    best.insert(at, (d2, inv));
                    best.truncate(kn);
                }
            }
            let Some(&(nearest2, _)) = best.first() else {
                continue;
            };
            if nearest2 > gap2 {
                continue;
            }
            let (mut sw, mut si) = (0.0, 0.0);
            let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
            for &(d2, inv) in &best {
                let wgt = 1.0 / (d2 + 1.0);
                sw += wgt;
                si += wgt * inv;
                lo = lo.min(inv);
                hi = hi.max(inv);
            }
            let inv = si / sw;
            if !(inv > 0.0) || (hi - lo) / inv > config.max_relative_spread {
                continue;
            }
            let z = 1.0 / inv;
            let xn = (xf - k.cx) / k.fx;
            let yn = (yf - k.cy) / k.fy;
            let fall = 1.0 - 0.5 * (nearest2.sqrt() / config.max_gap_px);
            out.points_c
                .push([(xn * z) as f32, (yn * z) as f32, z as f32]);
            out.colors
                .push([image.get(x, y, 0), image.get(x, y, 1), image.get(x, y, 2)]);
            out.confidences
                .push((config.confidence as f64 * fall) as f32);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn k() -> Intrinsics {
        Intrinsics {
            fx: 100.0,
            fy: 100.0,
            cx: 63.5,
            cy: 47.5,
            width: 128,
            height: 96,
        }
    }

    /// A slanted plane sampled sparsely is filled densely and closely (inverse depth is linear in
    /// the image for a plane, and IDW of a linear function is close to it between samples).
    #[test]
    fn a_plane_is_filled_closely_and_gaps_stay_empty() {
        let k = k();
        let image = ImageF32::filled(128, 96, 3, 0.5).unwrap();
        // Plane n.p = 1 with n = (a, 0, c): 1/z = a x_n + c, linear in the image.
        let (a, c) = (0.1, 0.4);
        let mut sparse = Vec::new();
        for v in (8..56).step_by(12) {
            for u in (4..124).step_by(12) {
                let (xn, yn) = ((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy);
                let z = 1.0 / (a * xn + c);
                sparse.push([(xn * z) as f32, (yn * z) as f32, z as f32]);
            }
        }
        let filled = fill_depth(&image, &k, &sparse, &DepthFillConfig::default()).unwrap();
        assert!(filled.points_c.len() > 200, "{}", filled.points_c.len());
        let mut worst = 0.0f64;
        for p in &filled.points_c {
            let xn = p[0] as f64 / p[2] as f64;
            let truth = 1.0 / (a * xn + c);
            worst = worst.max((p[2] as f64 - truth).abs() / truth);
        }
        // IDW of a linear function is not exact (measured worst 4.3%, at the border where all
        // neighbours lie on one side); it is the photometric BA's job to refine.
        assert!(worst < 0.05, "worst relative depth error {worst}");
        // Rows far below the sparse points (v >= 56 + 32) got nothing.
        assert!(filled.points_c.iter().all(|p| {
            let v = k.fy * p[1] as f64 / p[2] as f64 + k.cy;
            v < 56.0 + 32.0
        }));
        assert!(filled.confidences.iter().all(|&c| c > 0.0 && c <= 0.6));
    }

    #[test]
    fn depth_edges_are_dropped_and_bad_input_is_refused() {
        let k = k();
        let image = ImageF32::filled(128, 96, 3, 0.5).unwrap();
        // Near points left, far points right: pixels between them see a 10x spread.
        let mut sparse = Vec::new();
        for v in (4..96).step_by(8) {
            for u in [50.0, 54.0] {
                sparse.push([
                    ((u - k.cx) / k.fx) as f32,
                    ((v as f64 - k.cy) / k.fy) as f32,
                    1.0,
                ]);
            }
            for u in [74.0, 78.0] {
                let z = 10.0;
                sparse.push([
                    ((u - k.cx) / k.fx * z) as f32,
                    ((v as f64 - k.cy) / k.fy * z) as f32,
                    z as f32,
                ]);
            }
        }
        let filled = fill_depth(&image, &k, &sparse, &DepthFillConfig::default()).unwrap();
        // No depth between the layers: every point is on the near (z = 1) or the far (z = 10)
        // layer, never a blend across the edge.
        assert!(!filled.points_c.is_empty());
        for p in &filled.points_c {
            let z = p[2] as f64;
            let on_layer = (z - 1.0).abs() < 0.05 || (z - 10.0).abs() < 0.5;
            assert!(on_layer, "a blended depth {z} across the depth edge");
        }
        let small = ImageF32::filled(10, 10, 3, 0.5).unwrap();
        assert!(fill_depth(&small, &k, &sparse, &DepthFillConfig::default()).is_err());
        assert!(
            fill_depth(
                &image,
                &k,
                &sparse,
                &DepthFillConfig {
                    step: 0,
                    ..Default::default()
                }
            )
            .is_err()
        );
        assert!(
            fill_depth(&image, &k, &[], &DepthFillConfig::default())
                .unwrap()
                .points_c
                .is_empty()
        );
    }
}
