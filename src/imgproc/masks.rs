//! The per-frame pixel masks of photometric tracking, as the reference implementation builds them
//! (OpenGS-SLAM's tracking, inherited from MonoGS: `utils/slam_utils.py`, the tracking loss
//! `|I' M - I M|` with `M = rgb_mask & edge_mask`):
//!
//! - **RGB boundary**: `R + G + B > rgb_boundary_threshold` (0.01): drops the black border that
//!   undistortion leaves (and pure-black pixels).
//! - **Edge mask**: on the grey image (mean of R, G, B), the Scharr gradient with normaliser
//!   1/32, trusted only where all 3x3 neighbours are brighter than 0.01 (elsewhere the gradient is
//!   set to 0, so a black border makes no edge), magnitude `sqrt(gx^2 + gy^2)`, then
//!   `mask = magnitude > edge_threshold * median(magnitude)` with the median over the whole image
//!   (zeros included) and `edge_threshold = 1.1`: the reference's Waymo setting (its Replica/TUM
//!   setting uses 32x32 block medians instead). Borders are reflected (`-1 -> 1`), as PyTorch's
//!   `reflect` padding. For an even pixel count the median is the lower middle value, as
//!   `torch.median`.
//!
//! Masks are 1-channel [`ImageF32`] planes holding exactly 0 or 1.

use crate::error::{Error, Result};
use crate::imgproc::ImageF32;

/// The reference's `rgb_boundary_threshold`: pixels with `R + G + B <=` this are excluded.
pub const RGB_BOUNDARY_THRESHOLD: f32 = 0.01;

/// The reference's `edge_threshold`: edge pixels have a gradient magnitude above this times the
/// median magnitude.
pub const EDGE_THRESHOLD: f32 = 1.1;

/// Grey level every 3x3 neighbour must exceed for the gradient there to count (the reference's
/// gradient-validity `eps`).
pub const EDGE_MIN_INTENSITY: f32 = 0.01;

fn check_rgb(img: &ImageF32, what: &str) -> Result<()> {
    if img.channels() < 3 {
        return Err(Error::invalid(
            what,
            format!("needs 3 colour channels, the image has {}", img.channels()),
        ));
    }
    Ok(())
}

/// The RGB-boundary mask: 1 where `R + G + B > threshold` (channels 0, 1, 2), else 0.
pub fn rgb_boundary_mask(img: &ImageF32, threshold: f32) -> Result<ImageF32> {
    check_rgb(img, "rgb boundary mask input")?;
    let mut mask = ImageF32::zeros(img.width(), img.height(), 1)?;
    let (r, g, b) = (img.plane(0), img.plane(1), img.plane(2));
    for (((m, &r), &g), &b) in mask.data_mut().iter_mut().zip(r).zip(g).zip(b) {
        *m = if r + g + b > threshold { 1.0 } else { 0.0 };
    }
    Ok(mask)
}

/// The grey image `(R + G + B) / 3`, one channel.
pub fn grey(img: &ImageF32) -> Result<ImageF32> {
    check_rgb(img, "grey conversion input")?;
    let mut out = ImageF32::zeros(img.width(), img.height(), 1)?;
    let (r, g, b) = (img.plane(0), img.plane(1), img.plane(2));
    for (((o, &r), &g), &b) in out.data_mut().iter_mut().zip(r).zip(g).zip(b) {
        *o = (r + g + b) / 3.0;
    }
    Ok(out)
}

/// Reflect-101 border index (`-1 -> 1`, `n -> n - 2`); a 1-pixel axis maps everything to 0.
fn reflect(i: isize, n: usize) -> usize {
    let n = n as isize;
    if n == 1 {
        return 0;
    }
    let r = if i < 0 {
        -i
    } else if i >= n {
        2 * (n - 1) - i
    } else {
        i
    };
    r.clamp(0, n - 1) as usize
}

/// The Scharr gradient magnitude of a 1-channel image (module docs): kernels
/// `[[3, 0, -3], [10, 0, -10], [3, 0, -3]] / 32` and its transpose, so a ramp of slope `s` per
/// pixel has magnitude exactly `s`. Set to 0 wherever a 3x3 neighbour is not brighter than
/// `min_intensity`, or is 0 in `valid` (a 1-channel 0/1 plane of the same size, when given).
pub fn scharr_magnitude(
    grey: &ImageF32,
    min_intensity: f32,
    valid: Option<&ImageF32>,
) -> Result<ImageF32> {
    if grey.channels() != 1 {
        return Err(Error::invalid(
            "scharr input",
            format!("needs 1 channel, the image has {}", grey.channels()),
        ));
    }
    let (w, h) = (grey.width(), grey.height());
    if let Some(v) = valid
        && (v.width() != w || v.height() != h || v.channels() != 1)
    {
        return Err(Error::size_mismatch(
            "scharr validity plane",
            format!("{w}x{h}x1"),
            format!("{}x{}x{}", v.width(), v.height(), v.channels()),
        ));
    }
    let p = grey.plane(0);
    // Whether each pixel may take part in a gradient.
    let usable: Vec<bool> = match valid {
        Some(v) => p
            .iter()
            .zip(v.plane(0))
            .map(|(&g, &m)| g > min_intensity && m > 0.5)
            .collect(),
        None => p.iter().map(|&g| g > min_intensity).collect(),
    };
    let mut out = ImageF32::zeros(w, h, 1)?;
    let o = out.plane_mut(0);
    for y in 0..h {
        let rows = [
            reflect(y as isize - 1, h) * w,
            y * w,
            reflect(y as isize + 1, h) * w,
        ];
        for x in 0..w {
            let cols = [reflect(x as isize - 1, w), x, reflect(x as isize + 1, w)];
            if !rows.iter().all(|&r| cols.iter().all(|&c| usable[r + c])) {
                continue;
            }
            let at = |r: usize, c: usize| p[rows[r] + cols[c]];
            let gx = 3.0 * (at(0, 2) - at(0, 0))
                + 10.0 * (at(1, 2) - at(1, 0))
                + 3.0 * (at(2, 2) - at(2, 0));
            let gy = 3.0 * (at(2, 0) - at(0, 0))
                + 10.0 * (at(2, 1) - at(0, 1))
                + 3.0 * (at(2, 2) - at(0, 2));
            o[y * w + x] = (gx * gx + gy * gy).sqrt() / 32.0;
        }
    }
    Ok(out)
}

/// The lower median (element `(n - 1) / 2` in sorted order) of `values`, reordering them;
/// (positive) NaN sorts above every number. `None` when empty.
pub(crate) fn lower_median(values: &mut [f32]) -> Option<f32> {
    if values.is_empty() {
        return None;
    }
    let k = (values.len() - 1) / 2;
    let (_, m, _) = values.select_nth_unstable_by(k, f32::total_cmp);
    Some(*m)
}

/// The edge mask of an RGB image (module docs): 1 where the Scharr magnitude of the grey image
/// exceeds `threshold` times its median over the image. `valid` as in [`scharr_magnitude`].
pub fn edge_mask(
    img: &ImageF32,
    threshold: f32,
    min_intensity: f32,
    valid: Option<&ImageF32>,
) -> Result<ImageF32> {
    let magnitude = scharr_magnitude(&grey(img)?, min_intensity, valid)?;
    let mut sorted = magnitude.data().to_vec();
    let median = lower_median(&mut sorted).unwrap_or(0.0);
    let cut = threshold * median;
    let mut mask = magnitude;
    for m in mask.data_mut() {
        *m = if *m > cut { 1.0 } else { 0.0 };
    }
    Ok(mask)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rgb(w: usize, h: usize, f: impl Fn(usize, usize) -> [f32; 3]) -> ImageF32 {
        let mut img = ImageF32::zeros(w, h, 3).unwrap();
        for y in 0..h {
            for x in 0..w {
                let v = f(x, y);
                for (c, &value) in v.iter().enumerate() {
                    img.set(x, y, c, value);
                }
            }
        }
        img
    }

    #[test]
    fn rgb_mask_excludes_black_borders() {
        let border = 3;
        let img = rgb(20, 12, |x, y| {
            if x < border || y < border || x >= 20 - border || y >= 12 - border {
                [0.0, 0.0, 0.0]
            } else {
                [0.2, 0.0, 0.0]
            }
        });
        let m = rgb_boundary_mask(&img, RGB_BOUNDARY_THRESHOLD).unwrap();
        for y in 0..12 {
            for x in 0..20 {
                let inside =
                    (border..20 - border).contains(&x) && (border..12 - border).contains(&y);
                assert_eq!(m.get(x, y, 0), if inside { 1.0 } else { 0.0 }, "({x}, {y})");
            }
        }
        // The threshold is on the sum and strict: 0.004 * 3 > 0.01, 0.003 * 3 is not.
        let dim = rgb(2, 1, |x, _| if x == 0 { [0.004; 3] } else { [0.003; 3] });
        let m = rgb_boundary_mask(&dim, RGB_BOUNDARY_THRESHOLD).unwrap();
        assert_eq!(m.data(), &[1.0, 0.0]);
        assert!(rgb_boundary_mask(&ImageF32::zeros(4, 4, 1).unwrap(), 0.01).is_err());
    }

    #[test]
    fn scharr_normaliser_gives_the_slope_of_a_ramp() {
        // grey = 0.1 + 0.003 x + 0.004 y: magnitude 0.005 everywhere inside (borders reflect,
        // which zeroes the normal component there).
        let img = rgb(16, 10, |x, y| {
            [0.1 + 0.003 * x as f32 + 0.004 * y as f32; 3]
        });
        let g = grey(&img).unwrap();
        let m = scharr_magnitude(&g, EDGE_MIN_INTENSITY, None).unwrap();
        for y in 1..9 {
            for x in 1..15 {
                assert!(
                    (m.get(x, y, 0) - 0.005).abs() < 1e-6,
                    "({x}, {y}): {}",
                    m.get(x, y, 0)
                );
            }
        }
        // Reflection at the left edge: x-gradient 0, y-gradient intact.
        assert!((m.get(0, 5, 0) - 0.004).abs() < 1e-6);
    }

    #[test]
    fn step_edge_is_in_the_mask_and_flat_regions_and_black_borders_are_not() {
        // Two gently sloped halves (slope 0.002/px, so the median magnitude is that slope) with a
        // step of 0.5 between x = 19 and x = 20, inside a 2-pixel black border.
        let (w, h, border) = (40, 24, 2);
        let img = rgb(w, h, |x, y| {
            if x < border || y < border || x >= w - border || y >= h - border {
                return [0.0; 3];
            }
            let base = 0.2 + 0.002 * y as f32;
            let v = if x >= 20 { base + 0.5 } else { base };
            [v, v * 0.9, v * 1.1]
        });
        let mask = edge_mask(&img, EDGE_THRESHOLD, EDGE_MIN_INTENSITY, None).unwrap();
        let rgb_mask = rgb_boundary_mask(&img, RGB_BOUNDARY_THRESHOLD).unwrap();
        for y in 0..h {
            for x in 0..w {
                let m = mask.get(x, y, 0);
                // Columns 19 and 20 see the step; a border pixel or a neighbour of one has no
                // trusted gradient.
                let near_border =
                    x <= border || y <= border || x + 1 >= w - border || y + 1 >= h - border;
                let expected = if !near_border && (x == 19 || x == 20) {
                    1.0
                } else {
                    0.0
                };
                assert_eq!(m, expected, "({x}, {y})");
            }
        }
        // The black border is out of the RGB mask; the whole image interior is in.
        assert_eq!(rgb_mask.get(1, 10, 0), 0.0);
        assert_eq!(rgb_mask.get(2, 10, 0), 1.0);
        // Without the slope the median is 0 and the mask is every pixel with any gradient:
        // still exactly the step columns.
        let flat = rgb(w, h, |x, _| if x >= 20 { [0.7; 3] } else { [0.2; 3] });
        let mask = edge_mask(&flat, EDGE_THRESHOLD, EDGE_MIN_INTENSITY, None).unwrap();
        for x in 0..w {
            assert_eq!(
                mask.get(x, 7, 0),
                if x == 19 || x == 20 { 1.0 } else { 0.0 },
                "x {x}"
            );
        }
    }

    #[test]
    fn validity_plane_suppresses_gradients_next_to_invalid_pixels() {
        let img = rgb(12, 8, |x, _| [0.1 + 0.05 * x as f32; 3]);
        let mut valid = ImageF32::filled(12, 8, 1, 1.0).unwrap();
        valid.set(6, 4, 0, 0.0);
        let m = scharr_magnitude(&grey(&img).unwrap(), EDGE_MIN_INTENSITY, Some(&valid)).unwrap();
        for y in 0..8usize {
            for x in 0..12usize {
                let value = m.get(x, y, 0);
                if x.abs_diff(6) <= 1 && y.abs_diff(4) <= 1 {
                    assert_eq!(value, 0.0, "({x}, {y})");
                } else if (1..11).contains(&x) {
                    // (Columns 0 and 11 reflect the x-ramp into a zero gradient.)
                    assert!((value - 0.05).abs() < 1e-6, "({x}, {y}): {value}");
                }
            }
        }
        let wrong = ImageF32::filled(11, 8, 1, 1.0).unwrap();
        assert!(scharr_magnitude(&grey(&img).unwrap(), 0.01, Some(&wrong)).is_err());
        assert!(scharr_magnitude(&img, 0.01, None).is_err());
    }

    #[test]
    fn lower_median_and_reflection() {
        assert_eq!(lower_median(&mut [3.0, 1.0, 2.0, 4.0]), Some(2.0));
        assert_eq!(lower_median(&mut [5.0, 1.0, 3.0]), Some(3.0));
        assert_eq!(lower_median(&mut [f32::NAN, 1.0, 2.0]), Some(2.0));
        assert_eq!(lower_median(&mut []), None);
        assert_eq!((reflect(-1, 5), reflect(5, 5), reflect(2, 5)), (1, 3, 2));
        assert_eq!((reflect(-1, 1), reflect(1, 1)), (0, 0));
        assert_eq!((reflect(-1, 2), reflect(2, 2)), (1, 0));
        // A 1x1 image has no gradient and no panic.
        let one = rgb(1, 1, |_, _| [0.5; 3]);
        assert_eq!(
            edge_mask(&one, EDGE_THRESHOLD, EDGE_MIN_INTENSITY, None)
                .unwrap()
                .data(),
            &[0.0]
        );
    }
}
