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

    /// The fraction of the working image's pixels that tracking may use (those of
    /// [`PreparedFrame::rgb_mask`]: not black, not masked out).
    pub fn usable_fraction(&self) -> f64 {
        let m = self.rgb_mask.data();
        if m.is_empty() {
            return 0.0;
        }
        m.iter().filter(|&&v| v > 0.5).count() as f64 / m.len() as f64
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
mod tests;
