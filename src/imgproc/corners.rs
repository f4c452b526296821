//! Shi-Tomasi corners ("Good features to track", CVPR 1994), selected on a grid so that they spread
//! evenly over the image.
//!
//! The response is the smaller eigenvalue of the structure tensor
//! `M = mean over a window of [gx^2, gx gy; gx gy, gy^2]`, with Sobel gradients (divided by 8, so
//! a unit step has a peak gradient of 0.5 per pixel). It is large only where the window has
//! gradient in two directions, which is what a translation-only tracker needs (the KLT system
//! matrix is this `M`).
//!
//! Selection: the image is cut into square cells; in each cell the 3x3 local maxima (within the
//! cell) whose response
//! exceeds both the absolute `min_response` (what "textured" means) and `quality_level` times the
//! cell's best are taken strongest first, up to `max_per_cell`, keeping `min_distance` from every
//! corner already taken and from the existing tracks passed in. A relative threshold per cell rather
//! than per image is what lets a low-contrast cell (road, shadow) still get its corner.

use nalgebra::Vector2;

use super::ImageF32;
use crate::error::{Error, Result};

/// Settings of [`detect_corners`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CornerConfig {
    /// Side of a grid cell, in pixels.
    pub cell_size: usize,
    /// Corners per cell at most (existing tracks in the cell count against it).
    pub max_per_cell: usize,
    /// Minimum distance between two corners (and to an existing track), in pixels.
    pub min_distance: f32,
    /// A corner's response must be at least this fraction of its cell's best, in [0, 1].
    pub quality_level: f32,
    /// Absolute response floor (squared intensity per pixel, intensities in [0, 1]).
    pub min_response: f32,
    /// Half-size of the structure-tensor window (window side `2 r + 1`).
    pub window_radius: usize,
    /// Pixels along the border where no corner is placed (a tracker's window must fit).
    pub border: usize,
}

impl Default for CornerConfig {
    fn default() -> Self {
        Self {
            cell_size: 32,
            max_per_cell: 2,
            min_distance: 10.0,
            quality_level: 0.1,
            min_response: 1e-4,
            window_radius: 2,
            border: 8,
        }
    }
}

impl CornerConfig {
    /// Checks the ranges; errors name the field.
    pub fn validate(&self) -> Result<()> {
        if self.cell_size == 0 {
            return Err(Error::invalid("corners.cell_size", "must be > 0"));
        }
        if !(self.min_distance.is_finite() && self.min_distance >= 0.0) {
            return Err(Error::invalid(
                "corners.min_distance",
                format!("{} is not a finite value >= 0", self.min_distance),
            ));
        }
        if !(0.0..=1.0).contains(&self.quality_level) {
            return Err(Error::invalid(
                "corners.quality_level",
                format!("{} is not in [0, 1]", self.quality_level),
            ));
        }
        if !(self.min_response.is_finite() && self.min_response >= 0.0) {
            return Err(Error::invalid(
                "corners.min_response",
                format!("{} is not a finite value >= 0", self.min_response),
            ));
        }
        Ok(())
    }
}

/// One detected corner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Corner {
    /// Pixel position (integer-valued: the response maximum).
    pub position: Vector2<f32>,
    /// Shi-Tomasi response (the structure tensor's smaller eigenvalue).
    pub response: f32,
}

fn require_grey(img: &ImageF32, what: &str) -> Result<()> {
    if img.channels() != 1 {
        return Err(Error::invalid(
            what,
            format!(
                "needs a single-channel grey image, got {} channels",
                img.channels()
            ),
        ));
    }
    Ok(())
}

/// The Shi-Tomasi response of every pixel of a grey image (zero within `window_radius + 1` of the
/// border, where the window does not fit).
pub fn shi_tomasi_response(img: &ImageF32, window_radius: usize) -> Result<ImageF32> {
    require_grey(img, "shi-tomasi image")?;
    let (w, h) = (img.width(), img.height());
    let mut out = ImageF32::zeros(w, h, 1)?;
    let r = window_radius;
    if w < 2 * r + 3 || h < 2 * r + 3 {
        return Ok(out);
    }
    let s = img.plane(0);
    // Structure tensor products at every interior pixel (Sobel / 8).
    let mut gxx = vec![0.0f32; w * h];
    let mut gxy = vec![0.0f32; w * h];
    let mut gyy = vec![0.0f32; w * h];
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let p = |dx: isize, dy: isize| {
                s[(y as isize + dy) as usize * w + (x as isize + dx) as usize]
            };
            let gx =
                (p(1, -1) + 2.0 * p(1, 0) + p(1, 1) - p(-1, -1) - 2.0 * p(-1, 0) - p(-1, 1)) / 8.0;
            let gy =
                (p(-1, 1) + 2.0 * p(0, 1) + p(1, 1) - p(-1, -1) - 2.0 * p(0, -1) - p(1, -1)) / 8.0;
            let i = y * w + x;
            gxx[i] = gx * gx;
            gxy[i] = gx * gy;
            gyy[i] = gy * gy;
        }
    }
    // Separable box sums over the window (horizontal, then vertical).
    let boxed = |src: &[f32]| -> Vec<f32> {
        let mut hs = vec![0.0f32; w * h];
        for y in 0..h {
            for x in r + 1..w - r - 1 {
                hs[y * w + x] = src[y * w + x - r..=y * w + x + r].iter().sum();
            }
        }
        let mut vs = vec![0.0f32; w * h];
        for y in r + 1..h - r - 1 {
            for x in 0..w {
                vs[y * w + x] = (y - r..=y + r).map(|yy| hs[yy * w + x]).sum();
            }
        }
        vs
    };
    let (sxx, sxy, syy) = (boxed(&gxx), boxed(&gxy), boxed(&gyy));
    let area = ((2 * r + 1) * (2 * r + 1)) as f32;
    let o = out.plane_mut(0);
    for y in r + 1..h - r - 1 {
        for x in r + 1..w - r - 1 {
            let i = y * w + x;
            let (a, b, c) = (sxx[i] / area, sxy[i] / area, syy[i] / area);
            // Smaller eigenvalue of [a b; b c].
            let half_tr = 0.5 * (a + c);
            let disc = (0.25 * (a - c) * (a - c) + b * b).sqrt();
            o[i] = (half_tr - disc).max(0.0);
        }
    }
    Ok(out)
}

/// Detects grid-spread Shi-Tomasi corners in a grey image, avoiding the `existing` track positions.
///
/// Corners come cell by cell in raster order, strongest first within a cell. Errors: a non-grey
/// image or an invalid config (`invalid`).
pub fn detect_corners(
    img: &ImageF32,
    config: &CornerConfig,
    existing: &[Vector2<f32>],
) -> Result<Vec<Corner>> {
    config.validate()?;
    let response = shi_tomasi_response(img, config.window_radius)?;
    let (w, h) = (img.width(), img.height());
    let resp = response.plane(0);
    let border = config.border.max(config.window_radius + 1);
    if w <= 2 * border || h <= 2 * border {
        return Ok(Vec::new());
    }
    let cs = config.cell_size;
    let (cells_x, cells_y) = (w.div_ceil(cs), h.div_ceil(cs));
    let mut taken = Occupancy::new(w, h, config.min_distance);
    let mut per_cell = vec![0usize; cells_x * cells_y];
    for p in existing {
        if p.x.is_finite() && p.y.is_finite() && p.x >= 0.0 && p.y >= 0.0 {
            let (cx, cy) = (p.x as usize / cs, p.y as usize / cs);
            if cx < cells_x && cy < cells_y {
                per_cell[cy * cells_x + cx] += 1;
            }
            taken.insert(*p);
        }
    }
    let mut out = Vec::new();
    let mut candidates: Vec<(f32, usize, usize)> = Vec::new();
    for cy in 0..cells_y {
        for cx in 0..cells_x {
            let room = config
                .max_per_cell
                .saturating_sub(per_cell[cy * cells_x + cx]);
            if room == 0 {
                continue;
            }
            let (x0, x1) = ((cx * cs).max(border), ((cx + 1) * cs).min(w - border));
            let (y0, y1) = ((cy * cs).max(border), ((cy + 1) * cs).min(h - border));
            candidates.clear();
            for y in y0..y1 {
                for x in x0..x1 {
                    let v = resp[y * w + x];
                    if v < config.min_response || v <= 0.0 {
                        continue;
                    }
                    // 3x3 non-maximum suppression within the cell's region, ties going to the
                    // first in raster order. Within the cell, so that a cell whose texture peaks
                    // just across its boundary (in a cell that spent its quota on stronger
                    // corners) still gets its best pixel; `min_distance` keeps it from
                    // duplicating a neighbour's corner.
                    let mut is_max = true;
                    'nb: for ny in y.saturating_sub(1).max(y0)..=(y + 1).min(y1 - 1) {
                        for nx in x.saturating_sub(1).max(x0)..=(x + 1).min(x1 - 1) {
                            if nx == x && ny == y {
                                continue;
                            }
                            let u = resp[ny * w + nx];
                            let before = ny < y || (ny == y && nx < x);
                            if u > v || (before && u == v) {
                                is_max = false;
                                break 'nb;
                            }
                        }
                    }
                    if is_max {
                        candidates.push((v, x, y));
                    }
                }
            }
            let Some(best) = candidates.iter().map(|c| c.0).reduce(f32::max) else {
                continue;
            };
            candidates.sort_by(|a, b| b.0.total_cmp(&a.0));
            let mut added = 0;
            for &(v, x, y) in candidates.iter() {
                if added == room || v < config.quality_level * best {
                    break;
                }
                let p = Vector2::new(x as f32, y as f32);
                if taken.is_free(&p) {
                    taken.insert(p);
                    out.push(Corner {
                        position: p,
                        response: v,
                    });
                    added += 1;
                }
            }
        }
    }
    Ok(out)
}

/// Points bucketed in square bins of side `min_distance`, for an O(1) "anything within
/// `min_distance`?" test.
struct Occupancy {
    bin: f32,
    bins_x: usize,
    bins_y: usize,
    bins: Vec<Vec<Vector2<f32>>>,
    min_d2: f32,
}

impl Occupancy {
    fn new(w: usize, h: usize, min_distance: f32) -> Self {
        let bin = min_distance.max(1.0);
        let bins_x = (w as f32 / bin).ceil() as usize + 1;
        let bins_y = (h as f32 / bin).ceil() as usize + 1;
        Self {
            bin,
            bins_x,
            bins_y,
            bins: vec![Vec::new(); bins_x * bins_y],
            min_d2: min_distance * min_distance,
        }
    }

    fn bin_of(&self, p: &Vector2<f32>) -> (usize, usize) {
        let bx = ((p.x / self.bin).max(0.0) as usize).min(self.bins_x - 1);
        let by = ((p.y / self.bin).max(0.0) as usize).min(self.bins_y - 1);
        (bx, by)
    }

    fn insert(&mut self, p: Vector2<f32>) {
        let (bx, by) = self.bin_of(&p);
        self.bins[by * self.bins_x + bx].push(p);
    }

    fn is_free(&self, p: &Vector2<f32>) -> bool {
        if self.min_d2 == 0.0 {
            return true;
        }
        let (bx, by) = self.bin_of(p);
        for y in by.saturating_sub(1)..=(by + 1).min(self.bins_y - 1) {
            for x in bx.saturating_sub(1)..=(bx + 1).min(self.bins_x - 1) {
                if self.bins[y * self.bins_x + x]
                    .iter()
                    .any(|q| (q - p).norm_squared() < self.min_d2)
                {
                    return false;
                }
            }
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A grey image from a function of the pixel position.
    fn image(w: usize, h: usize, f: impl Fn(f32, f32) -> f32) -> ImageF32 {
        let mut data = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                data.push(f(x as f32, y as f32));
            }
        }
        ImageF32::from_planar(w, h, 1, data).expect("image")
    }

    #[test]
    fn response_is_high_at_corners_and_low_on_edges_and_flats() {
        // A bright square [20, 40)^2 on black: corners at its vertices, edges along its sides.
        let img = image(64, 64, |x, y| {
            if (20.0..40.0).contains(&x) && (20.0..40.0).contains(&y) {
                1.0
            } else {
                0.0
            }
        });
        let r = shi_tomasi_response(&img, 2).expect("response");
        let at = |x: usize, y: usize| r.get(x, y, 0);
        let corner = [(19, 19), (19, 20), (20, 19), (20, 20)]
            .iter()
            .map(|&(x, y)| at(x, y))
            .fold(0.0f32, f32::max);
        assert!(corner > 0.01, "corner response {corner}");
        assert!(at(30, 20) < 1e-6, "edge response {}", at(30, 20));
        assert!(at(30, 30) == 0.0 && at(5, 5) == 0.0, "flat response");
        // A pure ramp has gradient in one direction only: zero response (up to rounding).
        let ramp = image(32, 32, |x, y| 0.01 * x + 0.02 * y);
        let rr = shi_tomasi_response(&ramp, 2).expect("ramp");
        assert!(rr.data().iter().all(|&v| v < 1e-9));
    }

    #[test]
    fn every_textured_cell_gets_a_corner_and_flat_cells_none() {
        // 8 x 4 cells of 32 px; every cell but a few holds a blob of a contrast that varies by a
        // factor of 20 across cells, so a threshold relative to the whole image would starve the
        // faint cells.
        let (cs, nx, ny) = (32usize, 8usize, 4usize);
        let flat = [(2usize, 1usize), (5, 3)];
        let img = image(cs * nx, cs * ny, |x, y| {
            let (cx, cy) = ((x as usize) / cs, (y as usize) / cs);
            if flat.contains(&(cx, cy)) {
                return 0.5;
            }
            let contrast = 0.02 + 0.38 * ((cx + nx * cy) as f32 / (nx * ny) as f32);
            let (ox, oy) = (
                cx as f32 * cs as f32 + 13.0 + (cy % 3) as f32,
                cy as f32 * cs as f32 + 17.0,
            );
            let d2 = (x - ox).powi(2) + (y - oy).powi(2);
            0.5 + contrast * (-d2 / 8.0).exp()
        });
        let config = CornerConfig {
            cell_size: cs,
            max_per_cell: 3,
            min_distance: 5.0,
            min_response: 1e-6,
            border: 4,
            ..Default::default()
        };
        let corners = detect_corners(&img, &config, &[]).expect("corners");
        let mut count = vec![0usize; nx * ny];
        for c in &corners {
            count[(c.position.y as usize / cs) * nx + c.position.x as usize / cs] += 1;
        }
        for cy in 0..ny {
            for cx in 0..nx {
                let n = count[cy * nx + cx];
                if flat.contains(&(cx, cy)) {
                    assert_eq!(n, 0, "flat cell ({cx}, {cy}) got {n} corners");
                } else {
                    assert!((1..=3).contains(&n), "cell ({cx}, {cy}) got {n} corners");
                }
            }
        }
        for (i, a) in corners.iter().enumerate() {
            for b in &corners[i + 1..] {
                assert!((a.position - b.position).norm() >= 5.0);
            }
        }
        // Existing tracks fill their cells and push new corners away.
        let existing: Vec<Vector2<f32>> = corners.iter().map(|c| c.position).collect();
        let more = detect_corners(&img, &config, &existing).expect("top-up");
        for c in &more {
            assert!(existing.iter().all(|e| (e - c.position).norm() >= 5.0));
        }
    }

    #[test]
    fn rejects_colour_images_and_bad_config() {
        let rgb = ImageF32::zeros(16, 16, 3).expect("rgb");
        assert!(matches!(
            detect_corners(&rgb, &CornerConfig::default(), &[]),
            Err(Error::InvalidInput { .. })
        ));
        let grey = ImageF32::zeros(16, 16, 1).expect("grey");
        for bad in [
            CornerConfig {
                cell_size: 0,
                ..Default::default()
            },
            CornerConfig {
                quality_level: 1.5,
                ..Default::default()
            },
            CornerConfig {
                min_distance: f32::NAN,
                ..Default::default()
            },
        ] {
            assert!(matches!(
                detect_corners(&grey, &bad, &[]),
                Err(Error::InvalidInput { .. })
            ));
        }
        // Too small for the border: no corners, no error.
        assert!(
            detect_corners(&grey, &CornerConfig::default(), &[])
                .expect("small")
                .is_empty()
        );
    }
}
