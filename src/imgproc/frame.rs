//! Frame preparation, the first pipeline stage: a raw 8-bit camera image becomes the planar f32
//! colour image, masks and pyramid that tracking and mapping consume.
//!
//! Steps, in order (each done once per frame; everything that depends only on the camera is
//! precomputed once in a [`FramePreparer`]):
//! 1. convert to planar RGB in [0, 1];
//! 2. undistort at native resolution with a cached [`UndistortMap`] (skipped when there is no
//!    distortion or it is the identity); the output keeps the native intrinsics `K`;
//! 3. resize to the working resolution with the [`AreaResampler`] (skipped at native size); the
//!    intrinsics follow [`Intrinsics::scaled`]'s half-pixel convention, which the resampler obeys
//!    exactly;
//! 4. masks at the working resolution ([`super::masks`]): the RGB-boundary mask and the Scharr
//!    edge mask. Where undistortion left pixels without a source, the working pixels whose
//!    resampling footprint touches one are also excluded from the RGB mask and from gradients
//!    (after resizing they are a blend of image and black border, bright enough to pass the RGB
//!    threshold and to fake an edge);
//! 5. a colour pyramid: level 0 is the working image, level `l + 1` the 2x2 box average of level
//!    `l` ([`downsample_2x`]), `floor` of each side (an odd last column/row is dropped), with
//!    intrinsics `cropped(0, 0, 2 w', 2 h')` then `scaled(w', h')`, i.e. `f' = f / 2`,
//!    `c' = (c + 0.5) / 2 - 0.5`: the half-pixel convention at an exact factor of 2.
//!
//! Masks are computed for level 0 only; [`super::masks`] offers the functions for other levels.

use image::RgbImage;

use super::masks::{edge_mask, rgb_boundary_mask};
use super::resample::{AreaResampler, downsample_2x};
use super::{ImageF32, UndistortMap};
use crate::error::{Error, Result};
use crate::geometry::{Intrinsics, RadialTangential};

/// Largest working-image side accepted (a typo in a scale should not allocate gigabytes).
pub const MAX_WORKING_SIDE: u32 = 1 << 15;

/// A working pixel counts as having a valid undistortion source when the resampled validity is at
/// least this (1 up to the f32 rounding of the resampling weights).
const FOOTPRINT_VALID: f32 = 1.0 - 1e-4;

/// The resolution frames are processed at.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum WorkingSize {
    /// The camera's native resolution (no resizing).
    Native,
    /// An explicit size in pixels (aspect ratio may change; `fx` and `fy` scale separately).
    Pixels {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
    },
    /// The native size times this factor, each side rounded to the nearest integer (the
    /// intrinsics use the rounded sizes, so they stay exact).
    Scale(f64),
}

/// Settings of frame preparation. Defaults are the reference implementation's values at native
/// resolution with no pyramid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameConfig {
    /// The working resolution.
    pub working_size: WorkingSize,
    /// Pyramid levels including level 0 (>= 1).
    pub pyramid_levels: usize,
    /// RGB-boundary mask threshold on `R + G + B` (reference: 0.01).
    pub rgb_boundary_threshold: f32,
    /// Edge mask: magnitude above this times the median magnitude (reference Waymo: 1.1).
    pub edge_threshold: f32,
    /// Edge mask: grey level all 3x3 neighbours must exceed for a gradient to count (0.01).
    pub edge_min_intensity: f32,
}

impl Default for FrameConfig {
    fn default() -> Self {
        Self {
            working_size: WorkingSize::Native,
            pyramid_levels: 1,
            rgb_boundary_threshold: super::masks::RGB_BOUNDARY_THRESHOLD,
            edge_threshold: super::masks::EDGE_THRESHOLD,
            edge_min_intensity: super::masks::EDGE_MIN_INTENSITY,
        }
    }
}

impl FrameConfig {
    /// Checks the values that do not depend on the camera (errors name the field).
    pub fn validate(&self) -> Result<()> {
        if self.pyramid_levels == 0 {
            return Err(Error::invalid(
                "frame.pyramid_levels",
                "must be at least 1 (level 0 is the working image)",
            ));
        }
        for (name, v) in [
            ("frame.rgb_boundary_threshold", self.rgb_boundary_threshold),
            ("frame.edge_threshold", self.edge_threshold),
            ("frame.edge_min_intensity", self.edge_min_intensity),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::invalid(name, format!("{v} is not finite and >= 0")));
            }
        }
        match self.working_size {
            WorkingSize::Native => {}
            WorkingSize::Pixels { width, height } => {
                check_working_side(width, height)?;
            }
            WorkingSize::Scale(s) => {
                if !(s.is_finite() && s > 0.0) {
                    return Err(Error::invalid(
                        "frame.working_size",
                        format!("scale {s} is not finite and > 0"),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The working size for a camera of `native` size (validates the result).
    pub fn working_size_for(&self, native: &Intrinsics) -> Result<(u32, u32)> {
        let (w, h) = match self.working_size {
            WorkingSize::Native => (native.width, native.height),
            WorkingSize::Pixels { width, height } => (width, height),
            WorkingSize::Scale(s) => {
                let side = |n: u32| -> Result<u32> {
                    let v = (f64::from(n) * s).round();
                    if !(v.is_finite() && v >= 0.0 && v <= f64::from(MAX_WORKING_SIDE)) {
                        return Err(Error::invalid(
                            "frame.working_size",
                            format!("scale {s} of {n} pixels gives {v}"),
                        ));
                    }
                    Ok(v as u32)
                };
                (side(native.width)?, side(native.height)?)
            }
        };
        check_working_side(w, h)?;
        Ok((w, h))
    }
}

fn check_working_side(width: u32, height: u32) -> Result<()> {
    if width == 0 || height == 0 || width > MAX_WORKING_SIDE || height > MAX_WORKING_SIDE {
        return Err(Error::invalid(
            "frame.working_size",
            format!("{width}x{height} is not within 1..={MAX_WORKING_SIDE} per side"),
        ));
    }
    Ok(())
}

/// One pyramid level: the colour image and the intrinsics of the camera that sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct PyramidLevel {
    /// Planar RGB in [0, 1].
    pub image: ImageF32,
    /// Intrinsics at this level's resolution.
    pub intrinsics: Intrinsics,
}

/// A frame ready for tracking and mapping, at the working resolution.
#[derive(Debug, Clone, PartialEq)]
pub struct PreparedFrame {
    /// Level 0 (the working image) first; never empty.
    levels: Vec<PyramidLevel>,
    rgb_mask: ImageF32,
    edge_mask: ImageF32,
}

impl PreparedFrame {
    /// Prepares a single frame: builds a [`FramePreparer`] (including the undistortion map) and
    /// applies it. For a sequence, build the preparer once and call [`FramePreparer::prepare`].
    pub fn prepare(
        raw: &RgbImage,
        intrinsics: &Intrinsics,
        distortion: Option<&RadialTangential>,
        config: &FrameConfig,
    ) -> Result<Self> {
        FramePreparer::new(intrinsics, distortion, config)?.prepare(raw)
    }

    /// The undistorted colour image at the working resolution (pyramid level 0).
    pub fn color(&self) -> &ImageF32 {
        &self.levels[0].image
    }

    /// The intrinsics of [`PreparedFrame::color`].
    pub fn intrinsics(&self) -> &Intrinsics {
        &self.levels[0].intrinsics
    }

    /// The RGB-boundary mask (1-channel, 0/1) at the working resolution.
    pub fn rgb_mask(&self) -> &ImageF32 {
        &self.rgb_mask
    }

    /// The Scharr edge mask (1-channel, 0/1) at the working resolution.
    pub fn edge_mask(&self) -> &ImageF32 {
        &self.edge_mask
    }

    /// Excludes the pixels where `mask` (1 plane, working size, 1 = use) is below 0.5 from the
    /// RGB-boundary and edge masks, so tracking ignores them (ego-vehicle hood, dynamic
    /// objects). Errors when the size differs.
    pub fn restrict_to(&mut self, mask: &ImageF32) -> Result<()> {
        let (w, h) = (self.rgb_mask.width(), self.rgb_mask.height());
        if (mask.width(), mask.height(), mask.channels()) != (w, h, 1) {
            return Err(Error::size_mismatch(
                "frame mask",
                format!("{w}x{h}x1"),
                format!("{}x{}x{}", mask.width(), mask.height(), mask.channels()),
            ));
        }
        for m in [&mut self.rgb_mask, &mut self.edge_mask] {
            for (v, &u) in m.data_mut().iter_mut().zip(mask.data()) {
                if u < 0.5 {
                    *v = 0.0;
                }
            }
        }
        Ok(())
    }

    /// All pyramid levels, finest (the working image) first.
    pub fn levels(&self) -> &[PyramidLevel] {
        &self.levels
    }

    /// Pyramid level `l`, if it exists.
    pub fn level(&self, l: usize) -> Option<&PyramidLevel> {
        self.levels.get(l)
    }
}

/// Prepares the frames of one camera: holds everything that depends only on the camera
/// (undistortion map, resampling weights, validity of the working pixels, per-level intrinsics).
#[derive(Debug, Clone)]
pub struct FramePreparer {
    native: Intrinsics,
    undistort: Option<UndistortMap>,
    resampler: Option<AreaResampler>,
    /// 1 where the working pixel's resampling footprint had undistortion sources only; `None`
    /// when every pixel is valid (no distortion).
    footprint_valid: Option<ImageF32>,
    /// Intrinsics of every pyramid level, working resolution first.
    level_intrinsics: Vec<Intrinsics>,
    config: FrameConfig,
}

impl FramePreparer {
    /// The preparer for a camera with native-resolution `intrinsics` and optional lens
    /// `distortion`. Errors on an invalid camera or configuration, a zero or oversized working
    /// size, or more pyramid levels than the working size allows (each level halves, floor, and
    /// must keep a side of at least 1 pixel).
    pub fn new(
        intrinsics: &Intrinsics,
        distortion: Option<&RadialTangential>,
        config: &FrameConfig,
    ) -> Result<Self> {
        intrinsics.validate()?;
        config.validate()?;
        let (width, height) = config.working_size_for(intrinsics)?;
        let working = intrinsics.scaled(width, height)?;

        let mut level_intrinsics = vec![working];
        for level in 1..config.pyramid_levels {
            let prev = level_intrinsics[level - 1];
            let (w, h) = (prev.width / 2, prev.height / 2);
            if w == 0 || h == 0 {
                return Err(Error::invalid(
                    "frame.pyramid_levels",
                    format!(
                        "{} levels from a {width}x{height} working image: level {level} would \
                         halve {}x{} to nothing",
                        config.pyramid_levels, prev.width, prev.height
                    ),
                ));
            }
            level_intrinsics.push(prev.cropped(0, 0, 2 * w, 2 * h)?.scaled(w, h)?);
        }

        let undistort = match distortion {
            Some(d) if !d.is_identity() => Some(UndistortMap::new(intrinsics, d)?),
            Some(d) => {
                d.validate()?;
                None
            }
            None => None,
        };
        let resampler = if (width, height) == (intrinsics.width, intrinsics.height) {
            None
        } else {
            Some(AreaResampler::new(
                intrinsics.width as usize,
                intrinsics.height as usize,
                width as usize,
                height as usize,
            )?)
        };
        let footprint_valid = match &undistort {
            Some(map) => {
                let native_valid = map.valid_mask()?;
                let mut valid = match &resampler {
                    Some(r) => r.apply(&native_valid)?,
                    None => native_valid,
                };
                for v in valid.data_mut() {
                    *v = if *v >= FOOTPRINT_VALID { 1.0 } else { 0.0 };
                }
                Some(valid)
            }
            None => None,
        };
        tracing::debug!(
            native_width = intrinsics.width,
            native_height = intrinsics.height,
            width,
            height,
            levels = config.pyramid_levels,
            undistort = undistort.is_some(),
            "frame preparer built"
        );
        Ok(Self {
            native: *intrinsics,
            undistort,
            resampler,
            footprint_valid,
            level_intrinsics,
            config: *config,
        })
    }

    /// Prepares one raw frame (module docs). Errors when its size is not the camera's.
    pub fn prepare(&self, raw: &RgbImage) -> Result<PreparedFrame> {
        let (w, h) = raw.dimensions();
        if (w, h) != (self.native.width, self.native.height) {
            return Err(Error::size_mismatch(
                "raw frame for this camera",
                format!("{}x{}", self.native.width, self.native.height),
                format!("{w}x{h}"),
            ));
        }
        self.prepare_image(ImageF32::from_rgb8(raw))
    }

    /// Prepares a frame already converted to planar RGB (3 channels, values in [0, 1]) at
    /// native resolution: for sources that are not 8-bit (synthetic renders, HDR cameras).
    pub fn prepare_image(&self, rgb: ImageF32) -> Result<PreparedFrame> {
        let (nw, nh) = (self.native.width as usize, self.native.height as usize);
        if rgb.width() != nw || rgb.height() != nh || rgb.channels() != 3 {
            return Err(Error::size_mismatch(
                "native frame for this camera",
                format!("{nw}x{nh}x3"),
                format!("{}x{}x{}", rgb.width(), rgb.height(), rgb.channels()),
            ));
        }
        let undistorted = match &self.undistort {
            Some(map) => map.apply(&rgb)?,
            None => rgb,
        };
        let color = match &self.resampler {
            Some(r) => r.apply(&undistorted)?,
            None => undistorted,
        };
        let valid = self.footprint_valid.as_ref();
        let mut rgb_mask = rgb_boundary_mask(&color, self.config.rgb_boundary_threshold)?;
        if let Some(v) = valid {
            for (m, &ok) in rgb_mask.data_mut().iter_mut().zip(v.data()) {
                *m *= ok;
            }
        }
        let edge_mask = edge_mask(
            &color,
            self.config.edge_threshold,
            self.config.edge_min_intensity,
            valid,
        )?;
        let mut levels = Vec::with_capacity(self.level_intrinsics.len());
        levels.push(PyramidLevel {
            image: color,
            intrinsics: self.level_intrinsics[0],
        });
        for (l, k) in self.level_intrinsics.iter().enumerate().skip(1) {
            // `levels` holds levels 0..l here.
            let image = downsample_2x(&levels[l - 1].image)?;
            levels.push(PyramidLevel {
                image,
                intrinsics: *k,
            });
        }
        Ok(PreparedFrame {
            levels,
            rgb_mask,
            edge_mask,
        })
    }

    /// Native-resolution intrinsics (of the raw and of the undistorted image).
    pub fn native_intrinsics(&self) -> &Intrinsics {
        &self.native
    }

    /// Intrinsics of every pyramid level, working resolution (level 0) first.
    pub fn level_intrinsics(&self) -> &[Intrinsics] {
        &self.level_intrinsics
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &FrameConfig {
        &self.config
    }

    /// Whether frames are undistorted (a non-identity distortion was given).
    pub fn undistorts(&self) -> bool {
        self.undistort.is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Vector2, Vector3};

    /// Blob centres in camera coordinates (metres; only their directions matter).
    fn points() -> Vec<Vector3<f64>> {
        vec![
            Vector3::new(0.0, 0.0, 5.0),
            Vector3::new(-1.2, -0.6, 4.0),
            Vector3::new(1.5, 0.4, 6.0),
            Vector3::new(0.5, -1.0, 5.0),
            Vector3::new(-1.3, 0.75, 5.0),
        ]
    }

    /// Blob radius (standard deviation) in normalised image units.
    const BLOB_SIGMA: f64 = 0.02;
    const BACKGROUND: f64 = 0.25;

    /// The analytic scene seen through the pinhole camera: Gaussian blobs on a background, as
    /// a function of normalised coordinates; colour channels scaled differently.
    fn scene(n: &Vector2<f64>) -> [f64; 3] {
        let mut v = BACKGROUND;
        for p in points() {
            let d2 = (n.x - p.x / p.z).powi(2) + (n.y - p.y / p.z).powi(2);
            v += 0.6 * (-d2 / (2.0 * BLOB_SIGMA * BLOB_SIGMA)).exp();
        }
        [v, 0.8 * v, 0.6 * v + 0.1]
    }

    /// Renders the scene at the pixel centres of camera `k` (undistorted).
    fn render(k: &Intrinsics) -> ImageF32 {
        render_with(k, |uv| Some(k.to_normalized(uv)))
    }

    /// Renders through a lens: raw pixel `(u, v)` shows the ray `undistort(K^-1 (u, v))`.
    fn render_distorted(k: &Intrinsics, d: &RadialTangential) -> ImageF32 {
        render_with(k, |uv| {
            d.undistort_pixel(k, uv).ok().map(|p| k.to_normalized(&p))
        })
    }

    fn render_with(
        k: &Intrinsics,
        ray: impl Fn(&Vector2<f64>) -> Option<Vector2<f64>>,
    ) -> ImageF32 {
        let (w, h) = (k.width as usize, k.height as usize);
        let mut img = ImageF32::zeros(w, h, 3).unwrap();
        for y in 0..h {
            for x in 0..w {
                if let Some(n) = ray(&Vector2::new(x as f64, y as f64)) {
                    for (c, value) in scene(&n).into_iter().enumerate() {
                        img.set(x, y, c, value as f32);
                    }
                }
            }
        }
        img
    }

    /// The background-subtracted intensity centroid of channel 0 in a disc around `guess` (a disc,
    /// not a square, so that its reach towards a neighbouring blob is the radius).
    fn centroid(img: &ImageF32, guess: &Vector2<f64>, radius: f64) -> Vector2<f64> {
        let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
        let r = radius.ceil() as i64;
        let (gx, gy) = (guess.x.round() as i64, guess.y.round() as i64);
        for y in (gy - r).max(0)..=(gy + r).min(img.height() as i64 - 1) {
            for x in (gx - r).max(0)..=(gx + r).min(img.width() as i64 - 1) {
                if ((x as f64 - guess.x).powi(2) + (y as f64 - guess.y).powi(2)).sqrt() > radius {
                    continue;
                }
                let w = f64::from(img.get(x as usize, y as usize, 0)) - BACKGROUND;
                sx += w * x as f64;
                sy += w * y as f64;
                sw += w;
            }
        }
        Vector2::new(sx / sw, sy / sw)
    }

    /// Worst distance (pixels) between the blob centroids of `img` and the blobs' projections
    /// through `k`.
    fn worst_centroid_error(img: &ImageF32, k: &Intrinsics) -> f64 {
        let radius = 5.0 * BLOB_SIGMA * k.fx.max(k.fy);
        points()
            .iter()
            .map(|p| {
                let expected = k.project(p).unwrap();
                (centroid(img, &expected, radius) - expected).norm()
            })
            .fold(0.0, f64::max)
    }

    fn camera() -> Intrinsics {
        // A small Waymo-like camera: 2055 px focal at 1920 wide, scaled to 240 x 160.
        Intrinsics::new(257.0, 257.0, 119.3, 80.2, 240, 160).unwrap()
    }

    fn config(working_size: WorkingSize, pyramid_levels: usize) -> FrameConfig {
        FrameConfig {
            working_size,
            pyramid_levels,
            ..FrameConfig::default()
        }
    }

    #[test]
    fn resized_intrinsics_project_points_onto_the_same_content() {
        let k = camera();
        let native = render(&k);
        for size in [
            WorkingSize::Pixels {
                width: 96,
                height: 64,
            }, // f = 2.5
            WorkingSize::Pixels {
                width: 150,
                height: 73,
            }, // anisotropic, fractional
            WorkingSize::Scale(0.5), // exact 2x
            WorkingSize::Pixels {
                width: 331,
                height: 217,
            }, // upscale
        ] {
            let prep = FramePreparer::new(&k, None, &config(size, 1)).unwrap();
            let frame = prep.prepare_image(native.clone()).unwrap();
            let kw = *frame.intrinsics();
            assert_eq!(kw, k.scaled(kw.width, kw.height).unwrap());
            // Same content: the prepared image against the scene rendered directly at the
            // working resolution (differences are the resampler's smoothing of the blobs).
            let direct = render(&kw);
            let diff = frame
                .color()
                .data()
                .iter()
                .zip(direct.data())
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            // Same place: blob centroids at the projections through the working intrinsics.
            let err = worst_centroid_error(frame.color(), &kw);
            // The naive principal point c * s is off by (s - 1)/2 pixels, which the test sees.
            let (sx, sy) = (
                f64::from(kw.width) / f64::from(k.width),
                f64::from(kw.height) / f64::from(k.height),
            );
            let naive = Intrinsics {
                cx: k.cx * sx,
                cy: k.cy * sy,
                ..kw
            };
            let naive_err = worst_centroid_error(frame.color(), &naive);
            eprintln!(
                "{}x{} -> {}x{}: max |prepared - direct render| {diff:.2e}, centroid error \
                 {err:.2e} px (naive cx*s: {naive_err:.2e} px)",
                k.width, k.height, kw.width, kw.height
            );
            assert!(diff < 0.02, "{size:?}: {diff}");
            assert!(err < 1e-3, "{size:?}: centroid error {err} px");
            assert!(
                naive_err > 0.1,
                "{size:?}: naive convention not detected ({naive_err})"
            );
        }
    }

    #[test]
    fn undistortion_then_resizing_puts_points_at_their_pinhole_projection() {
        let k = camera();
        let lens = RadialTangential::new(-0.25, 0.08, 1e-3, -5e-4, 0.0).unwrap();
        let raw = render_distorted(&k, &lens);
        let raw_err = worst_centroid_error(&raw, &k);
        for size in [
            WorkingSize::Native,
            WorkingSize::Pixels {
                width: 96,
                height: 64,
            },
        ] {
            let prep = FramePreparer::new(&k, Some(&lens), &config(size, 1)).unwrap();
            assert!(prep.undistorts());
            let frame = prep.prepare_image(raw.clone()).unwrap();
            let kw = *frame.intrinsics();
            let err = worst_centroid_error(frame.color(), &kw);
            eprintln!(
                "distorted {}x{} -> {}x{}: centroid error {err:.2e} px (raw image {raw_err:.2} px)",
                k.width, k.height, kw.width, kw.height
            );
            assert!(
                raw_err > 1.0,
                "the lens must move the blobs visibly: {raw_err}"
            );
            // Bilinear undistortion of a distorted blob shifts its centroid slightly.
            assert!(err < 0.015, "{size:?}: centroid error {err} px");
        }
    }

    #[test]
    fn masks_exclude_the_undistortion_border_and_find_edges() {
        // Pincushion distortion leaves a black border; a vertical step edge crosses the image,
        // on a gentle vertical ramp (so the median gradient is not 0: on a perfectly flat image
        // every rounding-level gradient would exceed 1.1 x 0). The lens changes the ramp's slope
        // across the image by up to ~30 %, more than the reference's 1.1 allows, so this test
        // uses edge_threshold 3 (masks.rs tests the 1.1 cut on an undistorted image).
        let k = camera();
        let lens = RadialTangential::new(0.35, 0.0, 0.0, 0.0, 0.0).unwrap();
        let mut raw = ImageF32::zeros(k.width as usize, k.height as usize, 3).unwrap();
        for y in 0..raw.height() {
            for x in 0..raw.width() {
                let v = if x < 130 { 0.25 } else { 0.75 } + 0.0015 * y as f32;
                for c in 0..3 {
                    raw.set(x, y, c, v);
                }
            }
        }
        let cfg = FrameConfig {
            edge_threshold: 3.0,
            ..config(WorkingSize::Scale(0.5), 1)
        };
        let prep = FramePreparer::new(&k, Some(&lens), &cfg).unwrap();
        let frame = prep.prepare_image(raw).unwrap();
        let (w, h) = (frame.color().width(), frame.color().height());
        let valid = prep.footprint_valid.as_ref().unwrap();
        let rgb = frame.rgb_mask();
        let edges = frame.edge_mask();
        let (mut border, mut edge_count) = (0, 0);
        for y in 0..h {
            for x in 0..w {
                let ok = valid.get(x, y, 0);
                // The RGB mask is inside the valid footprints, and is all of them here (the image
                // has no black content).
                assert_eq!(rgb.get(x, y, 0), ok, "({x}, {y})");
                border += usize::from(ok == 0.0);
                if edges.get(x, y, 0) == 1.0 {
                    edge_count += 1;
                    // Every edge pixel has a fully valid 3x3 neighbourhood...
                    for (dx, dy) in [
                        (-1i64, -1i64),
                        (0, -1),
                        (1, -1),
                        (-1, 0),
                        (1, 0),
                        (-1, 1),
                        (0, 1),
                        (1, 1),
                    ] {
                        let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                        if (0..w as i64).contains(&nx) && (0..h as i64).contains(&ny) {
                            assert_eq!(valid.get(nx as usize, ny as usize, 0), 1.0, "({x}, {y})");
                        }
                    }
                    // ...and lies on the step (its pinhole position; the lens bends it elsewhere).
                    let n = frame
                        .intrinsics()
                        .to_normalized(&Vector2::new(x as f64, y as f64));
                    let d = lens.distort(n.x, n.y);
                    let u_raw = k.from_normalized(&d).x;
                    assert!(
                        (u_raw - 129.5).abs() < 4.0,
                        "edge at ({x}, {y}) maps to raw u {u_raw}"
                    );
                }
            }
        }
        eprintln!(
            "masks {w}x{h}: {border} border pixels out of the RGB mask, {edge_count} edge pixels"
        );
        assert!(border > 0, "the lens should leave a black border");
        // The step crosses most rows.
        assert!(edge_count >= h, "only {edge_count} edge pixels");
        // A flat row far from the step has no edge.
        assert!((0..w / 3).all(|x| edges.get(x, h / 2, 0) == 0.0));
    }

    #[test]
    fn pyramid_sizes_floor_and_intrinsics_follow_the_half_pixel_convention() {
        let k = Intrinsics::new(180.0, 176.0, 150.3, 83.1, 301, 167).unwrap();
        let native = render(&k);
        let prep = FramePreparer::new(&k, None, &config(WorkingSize::Native, 4)).unwrap();
        let frame = prep.prepare_image(native).unwrap();
        let sizes: Vec<(usize, usize)> = frame
            .levels()
            .iter()
            .map(|l| (l.image.width(), l.image.height()))
            .collect();
        assert_eq!(sizes, vec![(301, 167), (150, 83), (75, 41), (37, 20)]);
        assert_eq!(frame.level(0).unwrap().image, *frame.color());
        for (l, pair) in frame
            .levels()
            .windows(2)
            .enumerate()
            .map(|(i, p)| (i + 1, p))
        {
            let (prev, cur) = (&pair[0].intrinsics, &pair[1].intrinsics);
            assert_eq!(
                (cur.width as usize, cur.height as usize),
                (pair[1].image.width(), pair[1].image.height())
            );
            assert!(
                (cur.fx - prev.fx / 2.0).abs() < 1e-12 && (cur.fy - prev.fy / 2.0).abs() < 1e-12
            );
            assert!((cur.cx - ((prev.cx + 0.5) / 2.0 - 0.5)).abs() < 1e-12);
            assert!((cur.cy - ((prev.cy + 0.5) / 2.0 - 0.5)).abs() < 1e-12);
            // Closed form from level 0: c_l = (c_0 + 0.5) / 2^l - 0.5.
            let s = 0.5f64.powi(l as i32);
            assert!((cur.cx - ((k.cx + 0.5) * s - 0.5)).abs() < 1e-12);
            assert_eq!(prep.level_intrinsics()[l], *cur);
        }
        // Content follows: blob centroids at every level at the level's projections (the
        // coarsest blobs have sigma 0.45 px, so the sampled centroid is only approximate there).
        for (l, level) in frame.levels().iter().enumerate() {
            let err = worst_centroid_error(&level.image, &level.intrinsics);
            eprintln!(
                "pyramid level {l} ({}x{}): centroid error {err:.2e} px",
                level.intrinsics.width, level.intrinsics.height
            );
            assert!(err < if l < 3 { 1e-4 } else { 0.02 }, "level {l}: {err}");
        }
        // Too many levels for the size.
        let e = FramePreparer::new(&k, None, &config(WorkingSize::Native, 9))
            .unwrap_err()
            .to_string();
        assert!(e.contains("frame.pyramid_levels"), "{e}");
        assert!(FramePreparer::new(&k, None, &config(WorkingSize::Native, 8)).is_ok());
    }

    #[test]
    fn bad_input_is_an_error() {
        let k = camera();
        let ok = FramePreparer::new(&k, None, &FrameConfig::default()).unwrap();
        let e = ok
            .prepare(&RgbImage::new(239, 160))
            .unwrap_err()
            .to_string();
        assert!(e.contains("240x160") && e.contains("239x160"), "{e}");
        assert!(
            ok.prepare_image(ImageF32::zeros(240, 160, 1).unwrap())
                .is_err()
        );
        for size in [
            WorkingSize::Pixels {
                width: 0,
                height: 10,
            },
            WorkingSize::Pixels {
                width: 10,
                height: 0,
            },
            WorkingSize::Pixels {
                width: MAX_WORKING_SIDE + 1,
                height: 10,
            },
            WorkingSize::Scale(0.0),
            WorkingSize::Scale(-1.0),
            WorkingSize::Scale(f64::NAN),
            WorkingSize::Scale(1e-3), // rounds to 0 pixels
            WorkingSize::Scale(1e9),
        ] {
            let e = FramePreparer::new(&k, None, &config(size, 1))
                .unwrap_err()
                .to_string();
            assert!(e.contains("frame.working_size"), "{size:?}: {e}");
        }
        let bad = [
            FrameConfig {
                pyramid_levels: 0,
                ..FrameConfig::default()
            },
            FrameConfig {
                edge_threshold: f32::NAN,
                ..FrameConfig::default()
            },
            FrameConfig {
                rgb_boundary_threshold: -0.1,
                ..FrameConfig::default()
            },
            FrameConfig {
                edge_min_intensity: f32::INFINITY,
                ..FrameConfig::default()
            },
        ];
        for c in bad {
            assert!(FramePreparer::new(&k, None, &c).is_err(), "{c:?}");
        }
        let nan_lens = RadialTangential {
            k1: f64::NAN,
            ..RadialTangential::none()
        };
        assert!(FramePreparer::new(&k, Some(&nan_lens), &FrameConfig::default()).is_err());
        // The identity lens needs no map; the one-shot path works.
        let id = FramePreparer::new(&k, Some(&RadialTangential::none()), &FrameConfig::default())
            .unwrap();
        assert!(!id.undistorts());
        let f = PreparedFrame::prepare(&RgbImage::new(240, 160), &k, None, &FrameConfig::default())
            .unwrap();
        // An all-black frame: nothing passes the RGB mask, no edges.
        assert!(f.rgb_mask().data().iter().all(|&m| m == 0.0));
        assert!(f.edge_mask().data().iter().all(|&m| m == 0.0));
    }
}
