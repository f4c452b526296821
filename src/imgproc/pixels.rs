//! Raw 8-bit camera buffers as they arrive from a camera driver or a C caller (grey, RGB, BGR or
//! RGBA rows with an arbitrary stride), validated and converted to planar RGB.
//!
//! This is the first contact with untrusted memory layouts, so every size is checked before a
//! byte is read: the stride must hold a row, the buffer must hold `stride * (height - 1)` plus
//! one row (the last row's padding may be missing, as many drivers hand out exactly that).

use crate::error::{Error, Result};

use super::ImageF32;

/// Byte layout of one pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PixelFormat {
    /// One byte of grey (replicated to R = G = B).
    Gray8,
    /// Three bytes, R G B.
    Rgb8,
    /// Three bytes, B G R (OpenCV's default order).
    Bgr8,
    /// Four bytes, R G B A (alpha ignored).
    Rgba8,
}

impl PixelFormat {
    /// Bytes per pixel.
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Gray8 => 1,
            PixelFormat::Rgb8 | PixelFormat::Bgr8 => 3,
            PixelFormat::Rgba8 => 4,
        }
    }

    /// Lower-case name as used in configs and logs (`"gray8"`, `"rgb8"`, `"bgr8"`, `"rgba8"`).
    pub fn name(self) -> &'static str {
        match self {
            PixelFormat::Gray8 => "gray8",
            PixelFormat::Rgb8 => "rgb8",
            PixelFormat::Bgr8 => "bgr8",
            PixelFormat::Rgba8 => "rgba8",
        }
    }
}

/// A borrowed 8-bit image with a row stride.
#[derive(Debug, Clone, Copy)]
pub struct ImageView<'a> {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Bytes from the start of one row to the start of the next (`>= width * bytes per pixel`).
    pub stride_bytes: usize,
    /// Pixel layout.
    pub format: PixelFormat,
    /// The pixels, row-major.
    pub data: &'a [u8],
}

impl<'a> ImageView<'a> {
    /// A tightly packed image (`stride = width * bytes per pixel`).
    pub fn packed(width: u32, height: u32, format: PixelFormat, data: &'a [u8]) -> Self {
        Self {
            width,
            height,
            stride_bytes: width as usize * format.bytes_per_pixel(),
            format,
            data,
        }
    }

    /// Checks the size, stride and buffer length (module docs).
    pub fn validate(&self) -> Result<()> {
        if self.width == 0 || self.height == 0 {
            return Err(Error::invalid(
                "image",
                format!("size {}x{} has a zero side", self.width, self.height),
            ));
        }
        let row = (self.width as usize)
            .checked_mul(self.format.bytes_per_pixel())
            .ok_or_else(|| Error::invalid("image width", "row size overflows"))?;
        if self.stride_bytes < row {
            return Err(Error::invalid(
                "image stride",
                format!(
                    "{} bytes is less than one {} row of {} pixels ({row} bytes)",
                    self.stride_bytes,
                    self.format.name(),
                    self.width
                ),
            ));
        }
        let needed = self
            .stride_bytes
            .checked_mul(self.height as usize - 1)
            .and_then(|b| b.checked_add(row))
            .ok_or_else(|| Error::invalid("image size", "byte count overflows"))?;
        if self.data.len() < needed {
            return Err(Error::size_mismatch(
                format!(
                    "image buffer ({}x{} {}, stride {})",
                    self.width,
                    self.height,
                    self.format.name(),
                    self.stride_bytes
                ),
                format!("at least {needed} bytes"),
                format!("{} bytes", self.data.len()),
            ));
        }
        Ok(())
    }

    /// Planar RGB in [0, 1] (grey replicated, BGR swapped, alpha dropped).
    pub fn to_rgb_f32(&self) -> Result<ImageF32> {
        self.validate()?;
        let (w, h) = (self.width as usize, self.height as usize);
        let bpp = self.format.bytes_per_pixel();
        let mut out = ImageF32::zeros(w, h, 3)?;
        let (order, grey) = match self.format {
            PixelFormat::Gray8 => ([0, 0, 0], true),
            PixelFormat::Rgb8 | PixelFormat::Rgba8 => ([0, 1, 2], false),
            PixelFormat::Bgr8 => ([2, 1, 0], false),
        };
        let plane_len = w * h;
        let data = out.data_mut();
        for y in 0..h {
            let row = &self.data[y * self.stride_bytes..y * self.stride_bytes + w * bpp];
            for (x, px) in row.chunks_exact(bpp).enumerate() {
                let i = y * w + x;
                for c in 0..3 {
                    let src = if grey { 0 } else { order[c] };
                    // Division, not a reciprocal product: identical to `ImageF32::from_rgb8`.
                    data[c * plane_len + i] = f32::from(px[src]) / 255.0;
                }
            }
        }
        Ok(out)
    }

    /// A per-pixel mask from a grey view: non-zero bytes are valid (1), zero bytes excluded (0).
    /// Errors unless the format is [`PixelFormat::Gray8`].
    pub fn to_mask_f32(&self) -> Result<ImageF32> {
        if self.format != PixelFormat::Gray8 {
            return Err(Error::invalid(
                "mask",
                format!("format {} is not gray8", self.format.name()),
            ));
        }
        self.validate()?;
        let (w, h) = (self.width as usize, self.height as usize);
        let mut out = ImageF32::zeros(w, h, 1)?;
        let data = out.data_mut();
        for y in 0..h {
            let row = &self.data[y * self.stride_bytes..y * self.stride_bytes + w];
            for (x, &b) in row.iter().enumerate() {
                data[y * w + x] = if b != 0 { 1.0 } else { 0.0 };
            }
        }
        Ok(out)
    }
}

/// A 0/1 mask resampled to `w x h` (a reduction): a working pixel stays valid only when
/// every native pixel it covers is valid (nearest-footprint minimum), so a masked object never
/// leaks into the loss through a blend.
pub fn downsample_mask_min(mask: &ImageF32, w: usize, h: usize) -> Result<ImageF32> {
    if (mask.width(), mask.height()) == (w, h) {
        return Ok(mask.clone());
    }
    let (sw, sh) = (mask.width(), mask.height());
    let mut out = ImageF32::zeros(w, h, 1)?;
    let src = mask.data();
    let dst = out.data_mut();
    for y in 0..h {
        let y0 = y * sh / h;
        let y1 = (((y + 1) * sh).div_ceil(h)).min(sh).max(y0 + 1);
        for x in 0..w {
            let x0 = x * sw / w;
            let x1 = (((x + 1) * sw).div_ceil(w)).min(sw).max(x0 + 1);
            let mut v = 1.0f32;
            'outer: for yy in y0..y1 {
                for xx in x0..x1 {
                    if src[yy * sw + xx] < 0.5 {
                        v = 0.0;
                        break 'outer;
                    }
                }
            }
            dst[y * w + x] = v;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_convert_to_the_same_planar_rgb() {
        // 2x2 image, stride with 3 bytes of padding on RGB rows.
        let px = [[10u8, 20, 30], [40, 50, 60], [70, 80, 90], [255, 0, 128]];
        let mut rgb = Vec::new();
        let mut bgr = Vec::new();
        let mut rgba = Vec::new();
        for y in 0..2 {
            for x in 0..2 {
                let p = px[y * 2 + x];
                rgb.extend_from_slice(&p);
                bgr.extend_from_slice(&[p[2], p[1], p[0]]);
                rgba.extend_from_slice(&[p[0], p[1], p[2], 7]);
            }
            if y == 0 {
                rgb.extend_from_slice(&[1, 2, 3]);
            }
        }
        let a = ImageView {
            width: 2,
            height: 2,
            stride_bytes: 9,
            format: PixelFormat::Rgb8,
            data: &rgb,
        }
        .to_rgb_f32()
        .unwrap();
        let b = ImageView::packed(2, 2, PixelFormat::Bgr8, &bgr)
            .to_rgb_f32()
            .unwrap();
        let c = ImageView::packed(2, 2, PixelFormat::Rgba8, &rgba)
            .to_rgb_f32()
            .unwrap();
        assert_eq!(a, b);
        assert_eq!(a, c);
        assert_eq!(a.get(1, 1, 0), 1.0);
        assert_eq!(a.get(1, 1, 2), 128.0 / 255.0);
        assert_eq!(a.get(0, 1, 1), 80.0 / 255.0);
        let g = ImageView::packed(2, 1, PixelFormat::Gray8, &[0, 51])
            .to_rgb_f32()
            .unwrap();
        assert_eq!(g.get(1, 0, 0), 0.2);
        assert_eq!(g.get(1, 0, 2), 0.2);
    }

    #[test]
    fn bad_layouts_are_errors() {
        let data = [0u8; 11];
        let short_stride = ImageView {
            width: 2,
            height: 2,
            stride_bytes: 5,
            format: PixelFormat::Rgb8,
            data: &data,
        };
        assert!(short_stride.to_rgb_f32().is_err());
        // Stride 6 x 1 + one row of 6 = 12 > 11 bytes.
        assert!(
            ImageView::packed(2, 2, PixelFormat::Rgb8, &data)
                .to_rgb_f32()
                .is_err()
        );
        assert!(
            ImageView::packed(0, 2, PixelFormat::Gray8, &data)
                .to_rgb_f32()
                .is_err()
        );
        assert!(
            ImageView::packed(2, 2, PixelFormat::Rgb8, &data)
                .to_mask_f32()
                .is_err()
        );
        // The last row's padding may be missing.
        let tight = ImageView {
            width: 2,
            height: 2,
            stride_bytes: 8,
            format: PixelFormat::Rgb8,
            data: &[0u8; 14],
        };
        assert!(tight.to_rgb_f32().is_ok());
    }
}
