//! Rendering quality: PSNR (full-frame or masked) and SSIM, as the 3DGS SLAM papers report them.
//!
//! Images are planar f32 in [0, 1] ([`ImageF32`]). As in the papers' evaluation code the rendered
//! image is clamped to [0, 1] first (optional). OpenGS-SLAM's PSNR keeps only the samples where
//! the ground truth is > 0 (per channel: a pixel black in one channel only drops that channel's
//! sample), which leaves out e.g. the black border of undistorted images; an extra pixel mask
//! (e.g. excluding the sky) can restrict the evaluation further.

use crate::error::{Error, Result};
use crate::imgproc::ImageF32;
use crate::imgproc::ssim::Ssim;

/// Which samples the PSNR is computed over.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PsnrOptions<'a> {
    /// Only samples where the ground truth is > 0 (OpenGS-SLAM's evaluation).
    pub gt_positive_only: bool,
    /// Only pixels whose entry is `true` (row-major, `width * height`, all channels).
    pub pixel_mask: Option<&'a [bool]>,
    /// Clamp the rendered image to [0, 1] first (as the papers' evaluation does).
    pub clamp_rendered: bool,
}

impl Default for PsnrOptions<'_> {
    /// Full frame, rendered image clamped.
    fn default() -> Self {
        Self {
            gt_positive_only: false,
            pixel_mask: None,
            clamp_rendered: true,
        }
    }
}

impl PsnrOptions<'_> {
    /// OpenGS-SLAM's masked PSNR: samples where the ground truth is > 0, rendered clamped.
    pub fn gt_positive() -> Self {
        Self {
            gt_positive_only: true,
            ..Self::default()
        }
    }
}

/// PSNR in dB for a peak value of 1: `10 log10(1 / MSE)` over the selected samples.
///
/// Returns `f64::INFINITY` when the selected samples agree exactly. Errors when the sizes
/// differ, the mask has the wrong length, or no sample is selected.
pub fn psnr(rendered: &ImageF32, gt: &ImageF32, options: &PsnrOptions<'_>) -> Result<f64> {
    check_same_size(rendered, gt)?;
    let plane = gt.width() * gt.height();
    if let Some(mask) = options.pixel_mask
        && mask.len() != plane
    {
        return Err(Error::size_mismatch(
            "PSNR pixel mask (width * height)",
            plane,
            mask.len(),
        ));
    }
    let mut sum_sq = 0.0f64;
    let mut count = 0usize;
    for c in 0..gt.channels() {
        for (i, (&r, &g)) in rendered.plane(c).iter().zip(gt.plane(c)).enumerate() {
            // A NaN ground truth is kept, so that it surfaces as an error below.
            if options.gt_positive_only && g <= 0.0 {
                continue;
            }
            if let Some(mask) = options.pixel_mask
                && !mask[i]
            {
                continue;
            }
            let r = if options.clamp_rendered {
                r.clamp(0.0, 1.0)
            } else {
                r
            };
            let d = f64::from(r) - f64::from(g);
            sum_sq += d * d;
            count += 1;
        }
    }
    if count == 0 {
        return Err(Error::degenerate("PSNR", "the masks select no sample"));
    }
    let mse = sum_sq / count as f64;
    if !mse.is_finite() {
        return Err(Error::invalid("PSNR images", "contain NaN or infinity"));
    }
    Ok(if mse == 0.0 {
        f64::INFINITY
    } else {
        -10.0 * mse.log10()
    })
}

/// SSIM of the rendered image against the ground truth over the full frame (see
/// `crate::imgproc::ssim`), the rendered image clamped to [0, 1] first when asked.
pub fn ssim(rendered: &ImageF32, gt: &ImageF32, clamp_rendered: bool) -> Result<f64> {
    check_same_size(rendered, gt)?;
    let mut eval = Ssim::new();
    if clamp_rendered {
        let mut clamped = rendered.clone();
        clamped
            .data_mut()
            .iter_mut()
            .for_each(|v| *v = v.clamp(0.0, 1.0));
        eval.ssim(&clamped, gt)
    } else {
        eval.ssim(rendered, gt)
    }
}

fn check_same_size(a: &ImageF32, b: &ImageF32) -> Result<()> {
    let dims = |i: &ImageF32| format!("{}x{}x{}", i.width(), i.height(), i.channels());
    if dims(a) != dims(b) {
        return Err(Error::size_mismatch(
            "rendered vs ground-truth image",
            dims(b),
            dims(a),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn img(w: usize, h: usize, c: usize, f: impl Fn(usize, usize, usize) -> f32) -> ImageF32 {
        let mut out = ImageF32::zeros(w, h, c).unwrap();
        for ch in 0..c {
            for y in 0..h {
                for x in 0..w {
                    out.set(x, y, ch, f(x, y, ch));
                }
            }
        }
        out
    }

    #[test]
    fn constant_offset_has_closed_form_psnr() {
        // |rendered - gt| = 0.1 everywhere: MSE = 0.01, PSNR = 20 dB. Offsets of 0.125 (exact
        // in f32): PSNR = -10 log10(1/64) = 18.0618 dB.
        let gt = img(20, 10, 3, |x, y, c| 0.2 + 0.01 * ((x + y + c) % 7) as f32);
        let r = img(20, 10, 3, |x, y, c| gt.get(x, y, c) + 0.1);
        let p = psnr(&r, &gt, &PsnrOptions::default()).unwrap();
        assert!((p - 20.0).abs() < 1e-4, "{p}");
        let gt = img(8, 8, 1, |_, _, _| 0.5);
        let r = img(8, 8, 1, |x, _, _| if x % 2 == 0 { 0.625 } else { 0.375 });
        let p = psnr(&r, &gt, &PsnrOptions::default()).unwrap();
        assert!((p - 10.0 * 64f64.log10()).abs() < 1e-12, "{p}");
        assert_eq!(
            psnr(&gt, &gt, &PsnrOptions::default()).unwrap(),
            f64::INFINITY
        );
        let mut nan = gt.clone();
        nan.set(3, 3, 0, f32::NAN);
        assert!(psnr(&nan, &gt, &PsnrOptions::default()).is_err());
        assert!(psnr(&gt, &nan, &PsnrOptions::gt_positive()).is_err());
    }

    #[test]
    fn gt_positive_mask_drops_black_samples_per_channel() {
        // Left half of channel 0 is black in the ground truth and the rendering is wrong there
        // by 0.5; everywhere else the error is 0.125. Masked: only the 0.125 errors count.
        let (w, h) = (10, 4);
        let gt = img(w, h, 2, |x, _, c| if c == 0 && x < 5 { 0.0 } else { 0.5 });
        let r = img(w, h, 2, |x, y, c| {
            if c == 0 && x < 5 {
                0.5
            } else {
                gt.get(x, y, c) + 0.125
            }
        });
        let masked = psnr(&r, &gt, &PsnrOptions::gt_positive()).unwrap();
        assert!((masked - 10.0 * 64f64.log10()).abs() < 1e-12, "{masked}");
        // Full frame: 20 samples at 0.25 squared error and 60 at 1/64.
        let mse = (20.0 * 0.25 + 60.0 / 64.0) / 80.0;
        let full = psnr(&r, &gt, &PsnrOptions::default()).unwrap();
        assert!((full + 10.0 * f64::log10(mse)).abs() < 1e-12, "{full}");
    }

    #[test]
    fn pixel_mask_and_clamping() {
        let (w, h) = (4, 2);
        let gt = img(w, h, 1, |_, _, _| 1.0);
        // Rendered 1.5 (clamped to 1, error 0) on the top row, 0.75 on the bottom row.
        let r = img(w, h, 1, |_, y, _| if y == 0 { 1.5 } else { 0.75 });
        let clamped = psnr(&r, &gt, &PsnrOptions::default()).unwrap();
        let mse = 4.0 * 0.0625 / 8.0;
        assert!((clamped + 10.0 * f64::log10(mse)).abs() < 1e-12);
        let raw = PsnrOptions {
            clamp_rendered: false,
            ..Default::default()
        };
        let mse_raw = (4.0 * 0.25 + 4.0 * 0.0625) / 8.0;
        assert!((psnr(&r, &gt, &raw).unwrap() + 10.0 * f64::log10(mse_raw)).abs() < 1e-12);
        // Mask out the bottom row: the clamped top row matches exactly.
        let mask: Vec<bool> = (0..w * h).map(|i| i < w).collect();
        let top = PsnrOptions {
            pixel_mask: Some(&mask),
            ..Default::default()
        };
        assert_eq!(psnr(&r, &gt, &top).unwrap(), f64::INFINITY);
        let none = vec![false; w * h];
        let empty = PsnrOptions {
            pixel_mask: Some(&none),
            ..Default::default()
        };
        assert!(matches!(
            psnr(&r, &gt, &empty),
            Err(Error::Degenerate { .. })
        ));
        let short = vec![true; 3];
        let bad = PsnrOptions {
            pixel_mask: Some(&short),
            ..Default::default()
        };
        assert!(matches!(
            psnr(&r, &gt, &bad),
            Err(Error::SizeMismatch { .. })
        ));
        let other = img(3, 2, 1, |_, _, _| 0.0);
        assert!(psnr(&r, &other, &PsnrOptions::default()).is_err());
    }

    #[test]
    fn ssim_wrapper_clamps() {
        let gt = img(16, 16, 3, |x, y, c| {
            ((x * 3 + y * 5 + c) % 11) as f32 / 10.0
        });
        // Values above 1 where gt is 1 become exact after clamping.
        let r = img(16, 16, 3, |x, y, c| {
            let g = gt.get(x, y, c);
            if g >= 1.0 { 2.0 } else { g }
        });
        assert!((ssim(&r, &gt, true).unwrap() - 1.0).abs() < 1e-12);
        assert!(ssim(&r, &gt, false).unwrap() < 0.999);
    }
}
