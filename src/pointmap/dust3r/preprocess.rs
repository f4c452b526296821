//! DUSt3R's input geometry: from a frame to the network's image and back (see the [policy in
//! the parent module](super#preprocessing)).
//!
//! Three steps, each a map of pixel coordinates under the crate's half-pixel convention:
//! 1. **aspect crop** (input pixels): a centred crop of the width (or height) when the frame is
//!    wider (taller) than `max_aspect : 1`, so the network sees an aspect it was trained on;
//! 2. **resize** so the long side is `long_side` (DUSt3R: `round(side * 512 / max side)`), with
//!    [`AreaResampler`], whose output pixel `i` is centred on input `(i + 1/2) f - 1/2`;
//! 3. **centre crop** to multiples of the patch size, with DUSt3R's own offsets
//!    (`c = n / 2`, `half = ((2 c) / 16) * 8`, crop `[c - half, c + half)`, integer division).
//!
//! So network pixel `x` is input pixel `u = x0 + (x + c0 + 1/2) (w_a / w_r) - 1/2` (likewise
//! `v`), and the network image's intrinsics are those of the input cropped, scaled, cropped
//! ([`Intrinsics::cropped`], [`Intrinsics::scaled`]), the same map.

use crate::error::{Error, Result};
use crate::geometry::Intrinsics;
use crate::imgproc::ImageF32;
use crate::imgproc::resample::AreaResampler;

/// The settings of the preprocessing (fields of [`super::Dust3rConfig`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct PreprocessParams {
    pub long_side: usize,
    pub patch_size: usize,
    pub max_aspect: f64,
}

/// One axis of the map (module docs): aspect crop `[offset, offset + len)` of the input, resize
/// to `resized`, crop `[crop_offset, crop_offset + out)` of that.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Axis {
    pub input: usize,
    pub offset: usize,
    pub len: usize,
    pub resized: usize,
    pub crop_offset: usize,
    pub out: usize,
}

impl Axis {
    /// Network coordinate to input coordinate.
    pub fn to_input(self, x: f64) -> f64 {
        self.offset as f64
            + (x + self.crop_offset as f64 + 0.5) * self.len as f64 / self.resized as f64
            - 0.5
    }

    /// Input coordinate to network coordinate (inverse of [`Axis::to_input`]).
    pub fn to_network(self, u: f64) -> f64 {
        (u + 0.5 - self.offset as f64) * self.resized as f64 / self.len as f64
            - self.crop_offset as f64
            - 0.5
    }
}

/// The map between a frame of one size and the network image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct InputGeometry {
    pub x: Axis,
    pub y: Axis,
}

impl InputGeometry {
    /// The geometry for a `width x height` frame. Errors when the result would have a side
    /// below one patch.
    pub fn new(width: usize, height: usize, p: &PreprocessParams) -> Result<Self> {
        if width == 0 || height == 0 {
            return Err(Error::invalid(
                "dust3r input",
                format!("{width}x{height} frame"),
            ));
        }
        // 1. Aspect crop, centred (integer offset).
        let (mut aw, mut ah) = (width, height);
        if width as f64 > p.max_aspect * height as f64 {
            aw = ((p.max_aspect * height as f64).floor() as usize).max(1);
        } else if height as f64 > p.max_aspect * width as f64 {
            ah = ((p.max_aspect * width as f64).floor() as usize).max(1);
        }
        let (ox, oy) = ((width - aw) / 2, (height - ah) / 2);
        // 2. Long side to `long_side`.
        let s = p.long_side as f64 / aw.max(ah) as f64;
        let (rw, rh) = (
            ((aw as f64 * s).round() as usize).max(1),
            ((ah as f64 * s).round() as usize).max(1),
        );
        // 3. DUSt3R's centre crop to multiples of the patch.
        let half_patch = p.patch_size / 2;
        let crop = |n: usize| {
            let c = n / 2;
            let half = ((2 * c) / p.patch_size) * half_patch;
            (c - half, 2 * half)
        };
        let (cx0, w) = crop(rw);
        let (cy0, h) = crop(rh);
        if w < p.patch_size || h < p.patch_size {
            return Err(Error::invalid(
                "dust3r input",
                format!(
                    "a {width}x{height} frame gives a {w}x{h} network image, below one \
                     {0}x{0} patch",
                    p.patch_size
                ),
            ));
        }
        Ok(Self {
            x: Axis {
                input: width,
                offset: ox,
                len: aw,
                resized: rw,
                crop_offset: cx0,
                out: w,
            },
            y: Axis {
                input: height,
                offset: oy,
                len: ah,
                resized: rh,
                crop_offset: cy0,
                out: h,
            },
        })
    }

    /// Network image `(width, height)`.
    pub fn network_size(&self) -> (usize, usize) {
        (self.x.out, self.y.out)
    }

    /// Network pixel to input pixel.
    pub fn to_input(self, x: f64, y: f64) -> [f64; 2] {
        [self.x.to_input(x), self.y.to_input(y)]
    }

    /// Input pixel to network pixel.
    pub fn to_network(self, u: f64, v: f64) -> [f64; 2] {
        [self.x.to_network(u), self.y.to_network(v)]
    }

    /// The intrinsics of the network image, from the frame's.
    pub fn network_intrinsics(&self, k: &Intrinsics) -> Result<Intrinsics> {
        let u32_of = |n: usize, what: &str| {
            u32::try_from(n)
                .map_err(|_| Error::invalid("dust3r input", format!("{what} {n} too large")))
        };
        k.cropped(
            u32_of(self.x.offset, "crop x")?,
            u32_of(self.y.offset, "crop y")?,
            u32_of(self.x.len, "crop width")?,
            u32_of(self.y.len, "crop height")?,
        )?
        .scaled(
            u32_of(self.x.resized, "width")?,
            u32_of(self.y.resized, "height")?,
        )?
        .cropped(
            u32_of(self.x.crop_offset, "crop x")?,
            u32_of(self.y.crop_offset, "crop y")?,
            u32_of(self.x.out, "width")?,
            u32_of(self.y.out, "height")?,
        )
    }
}

/// Builds network images for one [`InputGeometry`], keeping the resampler between frames.
#[derive(Debug, Clone)]
pub(crate) struct Preprocessor {
    geometry: InputGeometry,
    resampler: AreaResampler,
}

impl Preprocessor {
    pub fn new(geometry: InputGeometry) -> Result<Self> {
        let resampler = AreaResampler::new(
            geometry.x.len,
            geometry.y.len,
            geometry.x.resized,
            geometry.y.resized,
        )?;
        Ok(Self {
            geometry,
            resampler,
        })
    }

    pub fn geometry(&self) -> &InputGeometry {
        &self.geometry
    }

    /// The `[3, H, W]` network image of `image` (grey or RGB in [0, 1], of the geometry's input
    /// size): aspect crop, resize, centre crop, `(x - 0.5) / 0.5` (DUSt3R's mean = std = 0.5);
    /// a grey image is replicated into the three channels.
    pub fn apply(&self, image: &ImageF32) -> Result<Vec<f32>> {
        let (gx, gy) = (&self.geometry.x, &self.geometry.y);
        if (image.width(), image.height()) != (gx.input, gy.input) {
            return Err(Error::size_mismatch(
                "dust3r input image",
                format!("{}x{}", gx.input, gy.input),
                format!("{}x{}", image.width(), image.height()),
            ));
        }
        let channels = image.channels();
        if channels != 1 && channels != 3 {
            return Err(Error::invalid(
                "dust3r input image",
                format!("needs 1 or 3 channels, got {channels}"),
            ));
        }
        let mut cropped = Vec::with_capacity(gx.len * gy.len * channels);
        for c in 0..channels {
            let plane = image.plane(c);
            for row in plane.chunks_exact(gx.input).skip(gy.offset).take(gy.len) {
                cropped.extend_from_slice(&row[gx.offset..gx.offset + gx.len]);
            }
        }
        let cropped = ImageF32::from_planar(gx.len, gy.len, channels, cropped)?;
        let resized = self.resampler.apply(&cropped)?;
        let (w, h) = self.geometry.network_size();
        let mut out = Vec::with_capacity(3 * w * h);
        for c in 0..3 {
            let plane = resized.plane(if channels == 3 { c } else { 0 });
            for row in plane.chunks_exact(gx.resized).skip(gy.crop_offset).take(h) {
                out.extend(
                    row[gx.crop_offset..gx.crop_offset + w]
                        .iter()
                        .map(|v| (v - 0.5) / 0.5),
                );
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: PreprocessParams = PreprocessParams {
        long_side: 512,
        patch_size: 16,
        max_aspect: 3.2,
    };

    #[test]
    fn dust3r_sizes_and_the_wide_image_policy() {
        // The reference's Waymo frames: 1920x1280 -> 512x341 -> 512x336, crop offset 2.
        let g = InputGeometry::new(1920, 1280, &P).expect("geometry");
        assert_eq!(g.network_size(), (512, 336));
        assert_eq!((g.y.resized, g.y.crop_offset), (341, 2));
        // KITTI 1226x370 would be 512x154 -> 512x144 (aspect 3.6); the width is cropped to
        // 1184 first (aspect 3.2), giving 512x160, an aspect DUSt3R was trained on.
        let g = InputGeometry::new(1226, 370, &P).expect("geometry");
        assert_eq!((g.x.offset, g.x.len), (21, 1184));
        assert_eq!(g.network_size(), (512, 160));
        // Tall images crop the height.
        let g = InputGeometry::new(100, 400, &P).expect("geometry");
        assert_eq!((g.y.len, g.network_size()), (320, (160, 512)));
        assert!(InputGeometry::new(0, 10, &P).is_err());
        // An extreme frame is cropped to the widest trained aspect.
        let g = InputGeometry::new(4000, 10, &P).expect("geometry");
        assert_eq!((g.x.len, g.network_size()), (32, (512, 160)));
    }

    #[test]
    fn the_pixel_map_is_inverted_and_matches_the_intrinsics() {
        let g = InputGeometry::new(1226, 370, &P).expect("geometry");
        let k = Intrinsics::new(707.09, 707.09, 601.89, 183.11, 1226, 370).expect("k");
        let kn = g.network_intrinsics(&k).expect("network k");
        for (x, y) in [(0.0, 0.0), (17.3, 99.5), (511.0, 159.0)] {
            let [u, v] = g.to_input(x, y);
            let [x2, y2] = g.to_network(u, v);
            assert!((x2 - x).abs() < 1e-9 && (y2 - y).abs() < 1e-9);
            // The same ray through both intrinsics.
            let rn = kn.to_normalized(&nalgebra::Vector2::new(x, y));
            let ri = k.to_normalized(&nalgebra::Vector2::new(u, v));
            assert!((rn - ri).norm() < 1e-12, "{rn} vs {ri}");
        }
    }

    #[test]
    fn preprocessing_places_content_where_the_map_says() {
        // A linear ramp in u is reproduced exactly by the area resampler away from the edges,
        // so the network image, de-normalised, must read back the input coordinate.
        let (w, h) = (300, 410);
        let mut data = Vec::with_capacity(w * h * 3);
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    data.push(match c {
                        0 => x as f32 / w as f32,
                        1 => y as f32 / h as f32,
                        _ => 0.25,
                    });
                }
            }
        }
        let img = ImageF32::from_planar(w, h, 3, data).expect("image");
        let g = InputGeometry::new(w, h, &P).expect("geometry");
        assert_eq!(g.network_size(), (368, 512));
        assert_eq!(g.x.crop_offset, 3);
        let pre = Preprocessor::new(g).expect("preprocessor");
        let net = pre.apply(&img).expect("apply");
        let (nw, nh) = g.network_size();
        for y in (4..nh - 4).step_by(37) {
            for x in (4..nw - 4).step_by(29) {
                let [u, v] = g.to_input(x as f64, y as f64);
                let read_u = (0.5 * net[y * nw + x] + 0.5) as f64 * w as f64;
                let read_v = (0.5 * net[nw * nh + y * nw + x] + 0.5) as f64 * h as f64;
                assert!(
                    (read_u - u).abs() < 1e-3,
                    "u at ({x}, {y}): {read_u} vs {u}"
                );
                assert!(
                    (read_v - v).abs() < 1e-3,
                    "v at ({x}, {y}): {read_v} vs {v}"
                );
                assert!((net[2 * nw * nh + y * nw + x] + 0.5).abs() < 1e-6);
            }
        }
        let grey = ImageF32::zeros(w, h, 1).expect("grey");
        assert_eq!(pre.apply(&grey).expect("grey").len(), 3 * nw * nh);
        assert!(
            pre.apply(&ImageF32::zeros(w + 1, h, 3).expect("img"))
                .is_err()
        );
    }
}
