//! Planar f32 images: the working image type of the pipeline.
//!
//! Planar (channel-major) layout: `data[c * width * height + y * width + x]`. Planar rather than
//! interleaved because every consumer (rasterizer loss, gradients, SSIM, pyramids) walks one
//! channel at a time, and it mirrors the GPU buffers.

use crate::error::{Error, Result};

/// A planar f32 image with `channels` planes of `width x height`.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageF32 {
    width: usize,
    height: usize,
    channels: usize,
    data: Vec<f32>,
}

impl ImageF32 {
    /// A zero image. Errors on a zero side or zero channels.
    pub fn zeros(width: usize, height: usize, channels: usize) -> Result<Self> {
        Self::filled(width, height, channels, 0.0)
    }

    /// An image with every sample set to `value`.
    pub fn filled(width: usize, height: usize, channels: usize, value: f32) -> Result<Self> {
        if width == 0 || height == 0 || channels == 0 {
            return Err(Error::invalid(
                "image size",
                format!("{width}x{height}x{channels} has a zero dimension"),
            ));
        }
        Ok(Self {
            width,
            height,
            channels,
            data: vec![value; width * height * channels],
        })
    }

    /// Wraps planar data; errors when its length is not `width * height * channels`.
    pub fn from_planar(
        width: usize,
        height: usize,
        channels: usize,
        data: Vec<f32>,
    ) -> Result<Self> {
        if width == 0 || height == 0 || channels == 0 {
            return Err(Error::invalid(
                "image size",
                format!("{width}x{height}x{channels} has a zero dimension"),
            ));
        }
        if data.len() != width * height * channels {
            return Err(Error::size_mismatch(
                "planar image data",
                width * height * channels,
                data.len(),
            ));
        }
        Ok(Self {
            width,
            height,
            channels,
            data,
        })
    }

    /// From an 8-bit RGB image, scaled to [0, 1].
    pub fn from_rgb8(img: &image::RgbImage) -> Self {
        let (w, h) = (img.width() as usize, img.height() as usize);
        let mut data = vec![0.0f32; w * h * 3];
        let plane = w * h;
        for (i, px) in img.pixels().enumerate() {
            for c in 0..3 {
                data[c * plane + i] = f32::from(px[c]) / 255.0;
            }
        }
        Self {
            width: w,
            height: h,
            channels: 3,
            data,
        }
    }

    /// To an 8-bit RGB image (1-channel images are replicated), clamped to [0, 1] and rounded.
    pub fn to_rgb8(&self) -> image::RgbImage {
        let plane = self.width * self.height;
        let mut out = image::RgbImage::new(self.width as u32, self.height as u32);
        for (i, px) in out.pixels_mut().enumerate() {
            for c in 0..3 {
                let src = if self.channels >= 3 { c } else { 0 };
                let v = self.data[src * plane + i];
                px[c] = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
        out
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }
    /// Number of channels (planes).
    pub fn channels(&self) -> usize {
        self.channels
    }
    /// All samples, planar.
    pub fn data(&self) -> &[f32] {
        &self.data
    }
    /// All samples, planar, mutable.
    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }
    /// One channel plane.
    pub fn plane(&self, c: usize) -> &[f32] {
        let n = self.width * self.height;
        &self.data[c * n..(c + 1) * n]
    }
    /// One channel plane, mutable.
    pub fn plane_mut(&mut self, c: usize) -> &mut [f32] {
        let n = self.width * self.height;
        &mut self.data[c * n..(c + 1) * n]
    }
    /// Sample at (x, y) of channel c. Panics when out of range (callers index in-bounds loops).
    pub fn get(&self, x: usize, y: usize, c: usize) -> f32 {
        self.data[c * self.width * self.height + y * self.width + x]
    }
    /// Sets the sample at (x, y) of channel c.
    pub fn set(&mut self, x: usize, y: usize, c: usize, v: f32) {
        let i = c * self.width * self.height + y * self.width + x;
        self.data[i] = v;
    }

    /// The first three channels bilinearly interpolated at `(u, v)` (pixel centres at integer
    /// coordinates); `None` outside `[0, w-1] x [0, h-1]` or with fewer than 3 channels.
    pub fn bilinear_rgb(&self, u: f64, v: f64) -> Option<[f32; 3]> {
        let (w, h) = (self.width, self.height);
        if self.channels < 3
            || !(u >= 0.0 && v >= 0.0 && u <= (w - 1) as f64 && v <= (h - 1) as f64)
        {
            return None;
        }
        let (x0, y0) = (u.floor() as usize, v.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (fx, fy) = ((u - x0 as f64) as f32, (v - y0 as f64) as f32);
        let mut out = [0.0f32; 3];
        for (c, o) in out.iter_mut().enumerate() {
            let p = |x, y| self.get(x, y, c);
            *o = (1.0 - fy) * ((1.0 - fx) * p(x0, y0) + fx * p(x1, y0))
                + fy * ((1.0 - fx) * p(x0, y1) + fx * p(x1, y1));
        }
        Some(out)
    }

    /// A single-channel grey copy: a grey image is copied as is; an RGB image becomes its
    /// Rec. 601 luma `Y = 0.299 R + 0.587 G + 0.114 B` (the weights of the usual 8-bit
    /// RGB-to-grey conversion, so a grey-from-RGB frame matches a camera's own grey output).
    /// Errors (`invalid`) on any other channel count.
    pub fn to_grey(&self) -> Result<ImageF32> {
        match self.channels {
            1 => Ok(self.clone()),
            3 => {
                let (r, g, b) = (self.plane(0), self.plane(1), self.plane(2));
                let data = r
                    .iter()
                    .zip(g)
                    .zip(b)
                    .map(|((r, g), b)| 0.299 * r + 0.587 * g + 0.114 * b)
                    .collect();
                ImageF32::from_planar(self.width, self.height, 1, data)
            }
            n => Err(Error::invalid(
                "grey conversion",
                format!("needs a 1- or 3-channel image, got {n} channels"),
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_rgb_interpolates_and_refuses_outside() {
        // R = x, G = y, B = x + y: bilinear interpolation of a linear function is exact.
        let (w, h) = (4, 3);
        let mut data = Vec::new();
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    data.push(match c {
                        0 => x as f32,
                        1 => y as f32,
                        _ => (x + y) as f32,
                    });
                }
            }
        }
        let img = ImageF32::from_planar(w, h, 3, data).unwrap();
        assert_eq!(img.bilinear_rgb(1.25, 0.5), Some([1.25, 0.5, 1.75]));
        assert_eq!(img.bilinear_rgb(3.0, 2.0), Some([3.0, 2.0, 5.0]));
        assert_eq!(img.bilinear_rgb(3.01, 1.0), None);
        assert_eq!(img.bilinear_rgb(-0.01, 1.0), None);
        assert_eq!(img.bilinear_rgb(f64::NAN, 1.0), None);
        let grey = ImageF32::zeros(2, 2, 1).unwrap();
        assert_eq!(grey.bilinear_rgb(0.5, 0.5), None);
    }

    #[test]
    fn to_grey_is_rec601_luma_and_copies_grey() {
        // Pure R, G, B and a mixed pixel: the luma weights themselves, and their dot product.
        let (r, g, b) = (
            [1.0, 0.0, 0.0, 0.5],
            [0.0, 1.0, 0.0, 0.25],
            [0.0, 0.0, 1.0, 1.0],
        );
        let data: Vec<f32> = r.iter().chain(&g).chain(&b).copied().collect();
        let rgb = ImageF32::from_planar(2, 2, 3, data).expect("rgb");
        let grey = rgb.to_grey().expect("grey");
        assert_eq!((grey.width(), grey.height(), grey.channels()), (2, 2, 1));
        let expected = [0.299, 0.587, 0.114, 0.299 * 0.5 + 0.587 * 0.25 + 0.114];
        for (got, want) in grey.data().iter().zip(expected) {
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        }
        assert_eq!(grey.to_grey().expect("grey of grey"), grey);
        let two = ImageF32::zeros(2, 2, 2).expect("2 channels");
        assert!(matches!(two.to_grey(), Err(Error::InvalidInput { .. })));
    }
}
