//! Image undistortion through a precomputed remap table.
//!
//! The output is the image the pinhole camera with the *same* intrinsics `K` would have taken,
//! as OpenCV's `initUndistortRectifyMap(K, dist, I, K)` + `remap(INTER_LINEAR, BORDER_CONSTANT)`
//! (what the reference implementation does). For every output pixel `(u, v)` the map stores where
//! the lens imaged that ray in the distorted input: with `(x, y) = K^-1 (u, v)`,
//! `(u_s, v_s) = K distort(x, y)` — a forward evaluation of the model, so building the map needs
//! no iterative undistortion.
//!
//! Output pixels get 0 (a black border, which the RGB-boundary mask later excludes) when their
//! source's 2x2 bilinear support is not entirely inside the input, or when the ray lies beyond the
//! fold of the distortion polynomial ([`RadialTangential::is_invertible_at`]), where the model
//! maps it back into the image at a wrong place. [`UndistortMap::valid_mask`] returns these pixels.

use crate::error::{Error, Result};
use crate::geometry::{Intrinsics, RadialTangential};
use crate::imgproc::ImageF32;

/// Marks an output pixel with no valid source.
const INVALID: u32 = u32::MAX;

/// The bilinear source of one output pixel: top-left input sample and fractional offsets.
#[derive(Debug, Clone, Copy)]
struct Tap {
    /// `y0 * width + x0`, or [`INVALID`].
    index: u32,
    /// Fractional offset along x, in [0, 1].
    fx: f32,
    /// Fractional offset along y, in [0, 1].
    fy: f32,
}

/// A precomputed undistortion remap for one camera (intrinsics + distortion).
///
/// Build once per camera, apply to every frame; [`UndistortMap::apply_into`] allocates nothing.
/// The identity distortion stores no table and copies the input exactly.
#[derive(Debug, Clone)]
pub struct UndistortMap {
    width: usize,
    height: usize,
    /// One tap per output pixel, row-major; empty for the identity distortion.
    taps: Vec<Tap>,
    /// Offsets of the right and lower bilinear neighbours (0 for a 1-pixel-wide/-high image).
    dx: usize,
    dy: usize,
    identity: bool,
}

impl UndistortMap {
    /// Precomputes the map for images of `k.width x k.height` taken through `dist`.
    ///
    /// Errors when `k` or `dist` is invalid, or the image has more pixels than a 32-bit index
    /// holds.
    pub fn new(k: &Intrinsics, dist: &RadialTangential) -> Result<Self> {
        k.validate()?;
        dist.validate()?;
        let (width, height) = (k.width as usize, k.height as usize);
        let pixels = width
            .checked_mul(height)
            .filter(|&n| n < INVALID as usize)
            .ok_or_else(|| {
                Error::invalid(
                    "undistortion map size",
                    format!("{width}x{height} exceeds 2^32 - 1 pixels"),
                )
            })?;
        let dx = usize::from(width > 1);
        let dy = if height > 1 { width } else { 0 };
        if dist.is_identity() {
            return Ok(Self {
                width,
                height,
                taps: Vec::new(),
                dx,
                dy,
                identity: true,
            });
        }
        let (max_x, max_y) = ((width - 1) as f64, (height - 1) as f64);
        let mut taps = Vec::with_capacity(pixels);
        let mut valid = 0usize;
        for v in 0..height {
            for u in 0..width {
                let (uf, vf) = (u as f64, v as f64);
                let xn = (uf - k.cx) / k.fx;
                let yn = (vf - k.cy) / k.fy;
                let d = dist.distort(xn, yn);
                // The source as the pixel plus its displacement: exact for a zero displacement,
                // rather than a round trip through normalised coordinates.
                let us = uf + k.fx * (d.x - xn);
                let vs = vf + k.fy * (d.y - yn);
                let inside = (0.0..=max_x).contains(&us) && (0.0..=max_y).contains(&vs);
                let tap = if inside && dist.is_invertible_at(xn, yn) {
                    valid += 1;
                    // The last column/row uses the previous sample as its top-left tap with a
                    // fraction of 1, so the right/lower neighbour stays in range.
                    let x0 = (us.floor() as usize).min(width.saturating_sub(2));
                    let y0 = (vs.floor() as usize).min(height.saturating_sub(2));
                    Tap {
                        index: (y0 * width + x0) as u32,
                        fx: (us - x0 as f64) as f32,
                        fy: (vs - y0 as f64) as f32,
                    }
                } else {
                    Tap {
                        index: INVALID,
                        fx: 0.0,
                        fy: 0.0,
                    }
                };
                taps.push(tap);
            }
        }
        tracing::debug!(
            width,
            height,
            valid_fraction = valid as f64 / pixels as f64,
            "undistortion map built"
        );
        Ok(Self {
            width,
            height,
            taps,
            dx,
            dy,
            identity: false,
        })
    }

    /// Image width the map applies to.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn width(&self) -> usize {
        self.width
    }

    /// Image height the map applies to.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn height(&self) -> usize {
        self.height
    }

    /// True when the distortion is the identity (the map copies its input).
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn is_identity(&self) -> bool {
        self.identity
    }

    /// A 1-channel image: 1 where the output pixel has a valid source, 0 on the black border.
    /// (Errors only as [`ImageF32::from_planar`], which the map's own size never triggers.)
    pub fn valid_mask(&self) -> Result<ImageF32> {
        let data = if self.identity {
            vec![1.0; self.width * self.height]
        } else {
            self.taps
                .iter()
                .map(|t| if t.index == INVALID { 0.0 } else { 1.0 })
                .collect()
        };
        ImageF32::from_planar(self.width, self.height, 1, data)
    }

    /// Undistorts `src` (any channel count) into a new image of the same size.
    pub fn apply(&self, src: &ImageF32) -> Result<ImageF32> {
        self.check_size("undistortion input", src)?;
        let mut dst = ImageF32::zeros(self.width, self.height, src.channels())?;
        self.apply_into(src, &mut dst)?;
        Ok(dst)
    }

    /// Undistorts `src` into `dst` (same size and channel count), allocating nothing.
    pub fn apply_into(&self, src: &ImageF32, dst: &mut ImageF32) -> Result<()> {
        self.check_size("undistortion input", src)?;
        self.check_size("undistortion output", dst)?;
        if src.channels() != dst.channels() {
            return Err(Error::size_mismatch(
                "undistortion output channels",
                src.channels(),
                dst.channels(),
            ));
        }
        if self.identity {
            dst.data_mut().copy_from_slice(src.data());
            return Ok(());
        }
        for c in 0..src.channels() {
            let input = src.plane(c);
            let output = dst.plane_mut(c);
            for (out, tap) in output.iter_mut().zip(&self.taps) {
                *out = if tap.index == INVALID {
                    0.0
                } else {
                    let i = tap.index as usize;
                    let (fx, fy) = (tap.fx, tap.fy);
                    // Indices were bounds-checked when the map was built for this size.
                    let top = input[i] * (1.0 - fx) + input[i + self.dx] * fx;
                    let bottom =
                        input[i + self.dy] * (1.0 - fx) + input[i + self.dy + self.dx] * fx;
                    top * (1.0 - fy) + bottom * fy
                };
            }
        }
        Ok(())
    }

    fn check_size(&self, what: &str, img: &ImageF32) -> Result<()> {
        if img.width() != self.width || img.height() != self.height {
            return Err(Error::size_mismatch(
                what,
                format!("{}x{}", self.width, self.height),
                format!("{}x{}", img.width(), img.height()),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector2;

    /// The brief's KITTI-/Waymo-like coefficients.
    fn lens() -> RadialTangential {
        RadialTangential::new(0.04, -0.3, 1e-3, -5e-4, 0.0).unwrap()
    }

    /// A smooth pattern of the undistorted normalised coordinates.
    fn pattern(xn: f64, yn: f64) -> f64 {
        0.5 + 0.4 * (7.0 * xn + 0.3).sin() * (5.0 * yn - 0.2).cos()
    }

    /// Renders the pattern as the distorted camera sees it: pixel `(u, v)` of the real image
    /// shows the ray `undistort(K^-1 (u, v))`. NaN where that pixel has no preimage.
    fn render_distorted(k: &Intrinsics, d: &RadialTangential) -> ImageF32 {
        let (w, h) = (k.width as usize, k.height as usize);
        let mut img = ImageF32::zeros(w, h, 1).unwrap();
        for v in 0..h {
            for u in 0..w {
                let value = match d.undistort_pixel(k, &Vector2::new(u as f64, v as f64)) {
                    Ok(p) => {
                        let n = k.to_normalized(&p);
                        pattern(n.x, n.y) as f32
                    }
                    Err(_) => f32::NAN,
                };
                img.set(u, v, 0, value);
            }
        }
        img
    }

    /// Error statistics of an image against the pattern.
    struct Errors {
        /// Max |img - pattern| over compared pixels.
        max: f64,
        /// Max over compared pixels with normalised radius <= 0.8.
        max_inner: f64,
        /// RMS over compared pixels.
        rms: f64,
        /// Fraction of the image compared (finite value, mask 1).
        covered: f64,
    }

    fn error_vs_pattern(k: &Intrinsics, img: &ImageF32, mask: &ImageF32) -> Errors {
        let (mut max, mut max_inner, mut sum2, mut n) = (0.0f64, 0.0f64, 0.0f64, 0usize);
        for v in 0..img.height() {
            for u in 0..img.width() {
                let value = f64::from(img.get(u, v, 0));
                if mask.get(u, v, 0) == 0.0 || !value.is_finite() {
                    continue;
                }
                let p = k.to_normalized(&Vector2::new(u as f64, v as f64));
                let e = (value - pattern(p.x, p.y)).abs();
                max = max.max(e);
                if p.norm() <= 0.8 {
                    max_inner = max_inner.max(e);
                }
                sum2 += e * e;
                n += 1;
            }
        }
        let total = (img.width() * img.height()) as f64;
        Errors {
            max,
            max_inner,
            rms: (sum2 / n as f64).sqrt(),
            covered: n as f64 / total,
        }
    }

    #[test]
    fn undistorts_a_synthetic_distorted_image() {
        let d = lens();
        // KITTI-like (wide, reaching r ~ 0.9, close to this lens's fold at r ~ 0.926) and
        // Waymo-like (r <= 0.56) cameras at reduced resolution.
        for k in [
            Intrinsics::new(185.0, 185.0, 159.5, 47.5, 320, 96).unwrap(),
            Intrinsics::new(257.0, 257.0, 119.5, 79.5, 240, 160).unwrap(),
        ] {
            let distorted = render_distorted(&k, &d);
            let map = UndistortMap::new(&k, &d).unwrap();
            let mask = map.valid_mask().unwrap();
            let out = map.apply(&distorted).unwrap();
            let e = error_vs_pattern(&k, &out, &mask);
            let all = ImageF32::filled(out.width(), out.height(), 1, 1.0).unwrap();
            let raw = error_vs_pattern(&k, &distorted, &all);
            eprintln!(
                "{}x{}: undistorted max {:.2e} (r <= 0.8: {:.2e}) rms {:.2e} over {:.1}% of \
                 pixels; left distorted: max {:.2e} rms {:.2e}",
                k.width,
                k.height,
                e.max,
                e.max_inner,
                e.rms,
                100.0 * e.covered,
                raw.max,
                raw.rms
            );
            // What remains is bilinear interpolation error, <= h^2/8 |f''| (h = 1 px), with f''
            // the pattern's second derivative in *distorted* pixels:
            // 0.4 * 7^2 / fx^2 * stretch^2, where stretch = 1 / (d r_d / d r) is the lens's radial
            // magnification of the undistorted image. Up to r = 0.8 the stretch is <= 2.2, so the
            // bound is ~4e-4 (fx = 185); at r = 0.9, next to the fold (r = 0.926), the stretch is
            // ~9 and the bound ~6e-3: the distorted image itself undersamples the scene there.
            assert!(
                e.max_inner < 6e-4,
                "max error {:e} within r <= 0.8",
                e.max_inner
            );
            assert!(e.max < 1e-2, "max error {:e}", e.max);
            assert!(e.rms < 5e-4, "rms error {:e}", e.rms);
            assert!(e.covered > 0.95, "only {} of the image compared", e.covered);
            // The test can fail: leaving the image distorted is far worse.
            assert!(raw.max > 20.0 * e.max_inner && raw.rms > 20.0 * e.rms);
        }
    }

    #[test]
    fn identity_distortion_returns_the_input_exactly() {
        let k = Intrinsics::new(50.0, 50.0, 20.0, 15.0, 40, 30).unwrap();
        let map = UndistortMap::new(&k, &RadialTangential::none()).unwrap();
        assert!(map.is_identity());
        let data: Vec<f32> = (0..40 * 30 * 3).map(|i| (i as f32 * 0.37).sin()).collect();
        let img = ImageF32::from_planar(40, 30, 3, data).unwrap();
        assert_eq!(map.apply(&img).unwrap(), img);
        assert!(map.valid_mask().unwrap().data().iter().all(|&m| m == 1.0));
    }

    #[test]
    fn zero_displacement_samples_are_exact() {
        // With a distortion that vanishes nowhere but the centre, the central pixel (the
        // principal point on a pixel centre) is copied bit-exactly, and the map agrees with an
        // independent bilinear sample of the input at K distort(K^-1 (u, v)).
        let k = Intrinsics::new(60.0, 60.0, 20.0, 15.0, 41, 31).unwrap();
        let d = RadialTangential::new(-0.1, 0.02, 0.0, 0.0, 0.0).unwrap();
        let map = UndistortMap::new(&k, &d).unwrap();
        let data: Vec<f32> = (0..41 * 31)
            .map(|i| ((i * 7919) % 1000) as f32 / 1000.0)
            .collect();
        let img = ImageF32::from_planar(41, 31, 1, data).unwrap();
        let out = map.apply(&img).unwrap();
        assert_eq!(out.get(20, 15, 0), img.get(20, 15, 0));
        let mask = map.valid_mask().unwrap();
        for &(u, v) in &[(3usize, 4usize), (33, 27), (10, 20)] {
            assert_eq!(mask.get(u, v, 0), 1.0);
            let s = d.distort_pixel(&k, &Vector2::new(u as f64, v as f64));
            let (x0, y0) = (s.x.floor() as usize, s.y.floor() as usize);
            let (fx, fy) = (s.x - x0 as f64, s.y - y0 as f64);
            let at = |x, y| f64::from(img.get(x, y, 0));
            let expected = (at(x0, y0) * (1.0 - fx) + at(x0 + 1, y0) * fx) * (1.0 - fy)
                + (at(x0, y0 + 1) * (1.0 - fx) + at(x0 + 1, y0 + 1) * fx) * fy;
            let got = f64::from(out.get(u, v, 0));
            assert!(
                (got - expected).abs() < 1e-5,
                "({u}, {v}): {got} vs {expected}"
            );
        }
    }

    #[test]
    fn pincushion_corners_are_black_and_masked() {
        // Strong pincushion: the corners' rays leave the sensor, so the output corners are black.
        let k = Intrinsics::new(40.0, 40.0, 31.5, 23.5, 64, 48).unwrap();
        let d = RadialTangential::new(0.3, 0.0, 0.0, 0.0, 0.0).unwrap();
        let map = UndistortMap::new(&k, &d).unwrap();
        let img = ImageF32::filled(64, 48, 2, 0.75).unwrap();
        let out = map.apply(&img).unwrap();
        let mask = map.valid_mask().unwrap();
        for &(u, v) in &[(0usize, 0usize), (63, 0), (0, 47), (63, 47)] {
            assert_eq!(mask.get(u, v, 0), 0.0);
            assert_eq!((out.get(u, v, 0), out.get(u, v, 1)), (0.0, 0.0));
        }
        // Valid pixels interpolate a constant image to the constant.
        for (i, &m) in mask.data().iter().enumerate() {
            let value = out.plane(1)[i];
            if m == 1.0 {
                assert!((value - 0.75).abs() < 1e-6);
            } else {
                assert_eq!(value, 0.0);
            }
        }
    }

    #[test]
    fn rays_beyond_the_fold_are_masked() {
        // This lens folds at r ~ 0.926; a camera reaching r ~ 1.3 must not sample there even
        // though the folded model maps those rays back inside the image.
        let k = Intrinsics::new(100.0, 100.0, 99.5, 49.5, 200, 100).unwrap();
        let d = lens();
        let map = UndistortMap::new(&k, &d).unwrap();
        let mask = map.valid_mask().unwrap();
        for v in 0..100 {
            for u in 0..200 {
                let n = k.to_normalized(&Vector2::new(u as f64, v as f64));
                if !d.is_invertible_at(n.x, n.y) {
                    assert_eq!(mask.get(u, v, 0), 0.0, "({u}, {v})");
                }
            }
        }
        assert_eq!(mask.get(0, 49, 0), 0.0, "r ~ 1.0 lies beyond the fold");
        assert_eq!(mask.get(100, 50, 0), 1.0);
    }

    #[test]
    fn size_mismatches_are_errors() {
        let k = Intrinsics::new(50.0, 50.0, 20.0, 15.0, 40, 30).unwrap();
        let map = UndistortMap::new(&k, &lens()).unwrap();
        let wrong = ImageF32::zeros(41, 30, 3).unwrap();
        assert!(map.apply(&wrong).is_err());
        let src = ImageF32::zeros(40, 30, 3).unwrap();
        let mut dst = ImageF32::zeros(40, 30, 1).unwrap();
        assert!(map.apply_into(&src, &mut dst).is_err());
        let bad = RadialTangential {
            k1: f64::NAN,
            ..RadialTangential::none()
        };
        assert!(UndistortMap::new(&k, &bad).is_err());
    }

    #[test]
    fn one_pixel_wide_images_work() {
        let k = Intrinsics::new(10.0, 10.0, 0.0, 2.0, 1, 5).unwrap();
        let d = RadialTangential::new(1e-3, 0.0, 0.0, 0.0, 0.0).unwrap();
        let map = UndistortMap::new(&k, &d).unwrap();
        let img = ImageF32::filled(1, 5, 1, 0.5).unwrap();
        let out = map.apply(&img).unwrap();
        // The column's pixels all lie on x = cx, so their sources stay at x = 0 exactly.
        assert_eq!(out.get(0, 2, 0), 0.5);
        assert!(
            out.data()
                .iter()
                .all(|&x| (x - 0.5).abs() < 1e-6 || x == 0.0)
        );
    }
}
