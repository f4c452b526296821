//! Resizing planar images consistently with the crate's half-pixel convention.
//!
//! # Geometry
//! With `f = n_in / n_out` input pixels per output pixel (per axis), output pixel `i` covers the
//! input interval `[i f - 0.5, (i + 1) f - 0.5]` in input pixel-centre coordinates: image edges map
//! to image edges, which is exactly the convention of
//! [`Intrinsics::scaled`](crate::geometry::Intrinsics::scaled). Its centre is
//! `c_i = (i + 0.5) f - 0.5`.
//!
//! # The filter
//! The input is reconstructed by linear interpolation between pixel centres (constant beyond the
//! first and last centre), and each output pixel is the mean of that reconstruction over a window
//! of width `b = max(f - 1, 0)` centred on `c_i` (a point sample, i.e. bilinear, when upscaling).
//! Per axis, the kernel is a box of width `b` convolved with the linear-interpolation tent, so:
//! - its weights sum to 1 and their centroid is exactly `c_i`, hence a linear function of the
//!   pixel position is reproduced exactly wherever the window and its tent lie inside the image
//!   (the property the tests check), and content stays where [`Intrinsics::scaled`] puts it;
//! - at `f = 1` it is the identity, and at `f = 2` it is the 2x2 box average (OpenCV's
//!   `INTER_AREA` at both); at other factors it is an area filter of total support `f + 1` input
//!   pixels, like `INTER_AREA`, whose weights on piecewise-constant pixels instead put the
//!   centroid up to 1/12 pixel off `c_i` at fractional factors.
//!
//! The weights are precomputed once per (input size, output size) in an [`AreaResampler`];
//! applying it is separable (rows, then columns).
//!
//! [`Intrinsics::scaled`]: crate::geometry::Intrinsics::scaled

use crate::error::{Error, Result};
use crate::imgproc::ImageF32;

/// The taps of one axis: for output index `i`, `taps[offsets[i]..offsets[i + 1]]` holds
/// `(input index, weight)` pairs with increasing indices and weights summing to 1.
#[derive(Debug, Clone, PartialEq)]
struct AxisTaps {
    offsets: Vec<usize>,
    taps: Vec<(usize, f32)>,
}

impl AxisTaps {
    /// The taps for resizing an axis of `n_in` samples to `n_out` (both > 0).
    fn new(n_in: usize, n_out: usize) -> Self {
        let f = n_in as f64 / n_out as f64;
        let window = (f - 1.0).max(0.0);
        let last = n_in - 1;
        let mut offsets = Vec::with_capacity(n_out + 1);
        let mut taps = Vec::new();
        let mut scratch: Vec<(usize, f64)> = Vec::new();
        offsets.push(0);
        for i in 0..n_out {
            let centre = (i as f64 + 0.5) * f - 0.5;
            scratch.clear();
            // Below a millionth of a pixel the window mean equals the point sample to ~1e-13.
            if window < 1e-6 {
                point_weights(centre, last, &mut scratch);
            } else {
                window_weights(
                    centre - 0.5 * window,
                    centre + 0.5 * window,
                    last,
                    &mut scratch,
                );
            }
            // Normalise in f64 (the sum is 1 up to rounding) and drop exact zeros.
            let total: f64 = scratch.iter().map(|&(_, w)| w).sum();
            taps.extend(
                scratch
                    .iter()
                    .filter(|&&(_, w)| w != 0.0)
                    .map(|&(j, w)| (j, (w / total) as f32)),
            );
            offsets.push(taps.len());
        }
        Self { offsets, taps }
    }

    fn of(&self, i: usize) -> &[(usize, f32)] {
        &self.taps[self.offsets[i]..self.offsets[i + 1]]
    }

    fn len(&self) -> usize {
        self.offsets.len() - 1
    }
}

/// Pushes `(index, weight)` onto `out`, merging with the previous entry of the same index (the
/// callers produce non-decreasing indices).
fn push_merged(out: &mut Vec<(usize, f64)>, j: usize, w: f64) {
    match out.last_mut() {
        Some((last, acc)) if *last == j => *acc += w,
        _ => out.push((j, w)),
    }
}

/// Linear interpolation at `u` (input pixel-centre coordinates), clamped to `[0, last]`.
fn point_weights(u: f64, last: usize, out: &mut Vec<(usize, f64)>) {
    let u = u.clamp(0.0, last as f64);
    let j0 = (u.floor() as usize).min(last);
    let t = u - j0 as f64;
    push_merged(out, j0, 1.0 - t);
    push_merged(out, (j0 + 1).min(last), t);
}

/// The weights of the integral of the linear interpolant over `[lo, hi]` (`lo < hi`), not yet
/// divided by `hi - lo`. On the unit segment `[k, k + 1]` the interpolant is
/// `x_k (1 - t) + x_(k+1) t` with `t = u - k` (indices clamped to `[0, last]`, which makes it
/// constant outside the image), so a piece `[ta, tb]` of it contributes
/// `(tb - ta) - (tb^2 - ta^2)/2` to `x_k` and `(tb^2 - ta^2)/2` to `x_(k+1)`.
fn window_weights(lo: f64, hi: f64, last: usize, out: &mut Vec<(usize, f64)>) {
    let clamp = |k: f64| -> usize { if k <= 0.0 { 0 } else { (k as usize).min(last) } };
    let mut k = lo.floor();
    while k < hi {
        let ta = (lo - k).max(0.0);
        let tb = (hi - k).min(1.0);
        if tb > ta {
            let half_sq = 0.5 * (tb * tb - ta * ta);
            push_merged(out, clamp(k), (tb - ta) - half_sq);
            push_merged(out, clamp(k + 1.0), half_sq);
        }
        k += 1.0;
    }
}

/// Resizes images of one size to another (module docs for the filter and its geometry).
///
/// Build once per (input, output) size pair; [`AreaResampler::apply_into`] allocates nothing
/// beyond its caller-held scratch buffer.
#[derive(Debug, Clone, PartialEq)]
pub struct AreaResampler {
    in_width: usize,
    in_height: usize,
    columns: AxisTaps,
    rows: AxisTaps,
}

impl AreaResampler {
    /// The resampler from `in_width x in_height` to `out_width x out_height`; errors on a zero
    /// side.
    pub fn new(
        in_width: usize,
        in_height: usize,
        out_width: usize,
        out_height: usize,
    ) -> Result<Self> {
        if in_width == 0 || in_height == 0 || out_width == 0 || out_height == 0 {
            return Err(Error::invalid(
                "resample size",
                format!("{in_width}x{in_height} -> {out_width}x{out_height} has a zero side"),
            ));
        }
        Ok(Self {
            in_width,
            in_height,
            columns: AxisTaps::new(in_width, out_width),
            rows: AxisTaps::new(in_height, out_height),
        })
    }

    /// The input size `(width, height)` this resampler accepts.
    #[cfg_attr(
        not(feature = "onnx"),
        allow(
            dead_code,
            reason = "only the XFeat source (feature onnx) and the tests use it"
        )
    )]
    pub fn input_size(&self) -> (usize, usize) {
        (self.in_width, self.in_height)
    }

    /// The output size `(width, height)` it produces.
    pub fn output_size(&self) -> (usize, usize) {
        (self.columns.len(), self.rows.len())
    }

    /// Resizes `src` (any channel count) into a new image.
    pub fn apply(&self, src: &ImageF32) -> Result<ImageF32> {
        let (w, h) = self.output_size();
        let mut dst = ImageF32::zeros(w, h, src.channels())?;
        let mut scratch = Vec::new();
        self.apply_into(src, &mut dst, &mut scratch)?;
        Ok(dst)
    }

    /// Resizes `src` into `dst` (output size, same channel count). `scratch` holds the
    /// intermediate (rows resized, columns not yet) and is grown on first use only.
    pub fn apply_into(
        &self,
        src: &ImageF32,
        dst: &mut ImageF32,
        scratch: &mut Vec<f32>,
    ) -> Result<()> {
        let (out_w, out_h) = self.output_size();
        if src.width() != self.in_width || src.height() != self.in_height {
            return Err(Error::size_mismatch(
                "resample input",
                format!("{}x{}", self.in_width, self.in_height),
                format!("{}x{}", src.width(), src.height()),
            ));
        }
        if dst.width() != out_w || dst.height() != out_h || dst.channels() != src.channels() {
            return Err(Error::size_mismatch(
                "resample output",
                format!("{out_w}x{out_h}x{}", src.channels()),
                format!("{}x{}x{}", dst.width(), dst.height(), dst.channels()),
            ));
        }
        scratch.resize(out_w * self.in_height, 0.0);
        for c in 0..src.channels() {
            let input = src.plane(c);
            // Horizontal pass: every input row to out_w samples.
            for (row_in, row_mid) in input
                .chunks_exact(self.in_width)
                .zip(scratch.chunks_exact_mut(out_w))
            {
                for (i, out) in row_mid.iter_mut().enumerate() {
                    *out = self.columns.of(i).iter().map(|&(j, w)| row_in[j] * w).sum();
                }
            }
            // Vertical pass: each output row as a weighted sum of intermediate rows.
            let output = dst.plane_mut(c);
            for (i, row_out) in output.chunks_exact_mut(out_w).enumerate() {
                row_out.fill(0.0);
                for &(j, w) in self.rows.of(i) {
                    let row_mid = &scratch[j * out_w..(j + 1) * out_w];
                    for (o, &m) in row_out.iter_mut().zip(row_mid) {
                        *o += m * w;
                    }
                }
            }
        }
        Ok(())
    }
}

/// Halves an image by 2x2 box averaging: output `floor(w/2) x floor(h/2)`, pixel `(i, j)` the
/// mean of input pixels `(2i..2i+1, 2j..2j+1)`; an odd last column or row is left out.
///
/// This is [`AreaResampler`] at `f = 2` on the leading `2 floor(w/2)` columns (and rows), so its
/// intrinsics are those of the crop `(0, 0, 2 floor(w/2), 2 floor(h/2))`, scaled by exactly 1/2.
/// Errors when a side is below 2.
pub fn downsample_2x(src: &ImageF32) -> Result<ImageF32> {
    let (w, h) = (src.width() / 2, src.height() / 2);
    if w == 0 || h == 0 {
        return Err(Error::invalid(
            "2x downsampling",
            format!("{}x{} image has a side below 2", src.width(), src.height()),
        ));
    }
    let mut dst = ImageF32::zeros(w, h, src.channels())?;
    let sw = src.width();
    for c in 0..src.channels() {
        let input = src.plane(c);
        let output = dst.plane_mut(c);
        for (y, row_out) in output.chunks_exact_mut(w).enumerate() {
            let top = &input[2 * y * sw..2 * y * sw + 2 * w];
            let bottom = &input[(2 * y + 1) * sw..(2 * y + 1) * sw + 2 * w];
            for ((o, t), b) in row_out
                .iter_mut()
                .zip(top.chunks_exact(2))
                .zip(bottom.chunks_exact(2))
            {
                *o = 0.25 * ((t[0] + t[1]) + (b[0] + b[1]));
            }
        }
    }
    Ok(dst)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `a + b x + c y` at pixel centres, one channel per `(a, b, c)`.
    fn ramp(w: usize, h: usize, coeffs: &[(f32, f32, f32)]) -> ImageF32 {
        let mut img = ImageF32::zeros(w, h, coeffs.len()).unwrap();
        for (ch, &(a, b, c)) in coeffs.iter().enumerate() {
            for y in 0..h {
                for x in 0..w {
                    img.set(x, y, ch, a + b * x as f32 + c * y as f32);
                }
            }
        }
        img
    }

    /// Output indices along an axis whose kernel lies entirely inside the input:
    /// `c_i - b/2 >= 0` and `c_i + b/2 <= n_in - 1` (a point sample needs only `c_i` inside).
    fn interior(n_in: usize, n_out: usize) -> impl Iterator<Item = usize> {
        let f = n_in as f64 / n_out as f64;
        let half = 0.5 * (f - 1.0).max(0.0);
        (0..n_out).filter(move |&i| {
            let c = (i as f64 + 0.5) * f - 0.5;
            c - half >= 0.0 && c + half <= (n_in - 1) as f64
        })
    }

    #[test]
    fn linear_ramp_is_reproduced_exactly_in_the_interior() {
        let (w, h) = (40, 30);
        let coeffs = [(0.1, 0.02, -0.01), (0.9, -0.015, 0.025)];
        let src = ramp(w, h, &coeffs);
        let mut worst = 0.0f32;
        for (ow, oh) in [
            (20, 15),
            (17, 11),
            (7, 5),
            (13, 29),
            (53, 41),
            (80, 60),
            (40, 30),
        ] {
            let out = AreaResampler::new(w, h, ow, oh)
                .unwrap()
                .apply(&src)
                .unwrap();
            let (fx, fy) = (w as f32 / ow as f32, h as f32 / oh as f32);
            let mut checked = 0;
            for y in interior(h, oh) {
                for x in interior(w, ow) {
                    // The output centre in input pixel-centre coordinates (half-pixel convention).
                    let (u, v) = ((x as f32 + 0.5) * fx - 0.5, (y as f32 + 0.5) * fy - 0.5);
                    for (ch, &(a, b, c)) in coeffs.iter().enumerate() {
                        let err = (out.get(x, y, ch) - (a + b * u + c * v)).abs();
                        worst = worst.max(err);
                        assert!(err < 2e-6, "{ow}x{oh} ({x}, {y}) ch {ch}: {err:e}");
                    }
                    checked += 1;
                }
            }
            assert!(
                checked * 2 > ow * oh / 2,
                "{ow}x{oh}: only {checked} interior pixels"
            );
        }
        eprintln!("area resampling of linear ramps: worst interior error {worst:.2e}");
        // A constant image stays constant everywhere, borders included.
        let flat = ImageF32::filled(w, h, 1, 0.37).unwrap();
        for (ow, oh) in [(17, 11), (53, 41)] {
            let out = AreaResampler::new(w, h, ow, oh)
                .unwrap()
                .apply(&flat)
                .unwrap();
            assert!(out.data().iter().all(|&v| (v - 0.37).abs() < 1e-6));
        }
    }

    #[test]
    fn weights_sum_to_one_with_the_centroid_at_the_half_pixel_centre() {
        for (n_in, n_out) in [
            (40, 20),
            (40, 17),
            (40, 7),
            (40, 53),
            (1226, 613),
            (370, 123),
        ] {
            let taps = AxisTaps::new(n_in, n_out);
            let f = n_in as f64 / n_out as f64;
            let inner: Vec<usize> = interior(n_in, n_out).collect();
            for i in 0..n_out {
                let t = taps.of(i);
                let sum: f64 = t.iter().map(|&(_, w)| f64::from(w)).sum();
                assert!((sum - 1.0).abs() < 1e-6, "{n_in}->{n_out} [{i}]: sum {sum}");
                assert!(t.iter().all(|&(j, w)| j < n_in && w > 0.0));
                assert!(t.windows(2).all(|p| p[0].0 < p[1].0));
                if inner.contains(&i) {
                    let centroid: f64 = t.iter().map(|&(j, w)| j as f64 * f64::from(w)).sum();
                    let expected = (i as f64 + 0.5) * f - 0.5;
                    assert!(
                        (centroid - expected).abs() < 1e-4,
                        "{n_in}->{n_out} [{i}]: centroid {centroid} vs {expected}"
                    );
                }
            }
        }
    }

    #[test]
    fn factor_one_is_the_identity_and_factor_two_the_box_average() {
        let mut src = ImageF32::zeros(9, 7, 2).unwrap();
        for (i, v) in src.data_mut().iter_mut().enumerate() {
            *v = ((i * 37) % 11) as f32 / 11.0;
        }
        let same = AreaResampler::new(9, 7, 9, 7).unwrap().apply(&src).unwrap();
        assert_eq!(same, src);
        // 2x on the even-sized crop equals downsample_2x of the full (odd) image.
        let mut crop = ImageF32::zeros(8, 6, 2).unwrap();
        for c in 0..2 {
            for y in 0..6 {
                for x in 0..8 {
                    crop.set(x, y, c, src.get(x, y, c));
                }
            }
        }
        let halved = AreaResampler::new(8, 6, 4, 3)
            .unwrap()
            .apply(&crop)
            .unwrap();
        let boxed = downsample_2x(&src).unwrap();
        assert_eq!((boxed.width(), boxed.height()), (4, 3));
        for (a, b) in halved.data().iter().zip(boxed.data()) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
        let expected =
            0.25 * (src.get(2, 4, 1) + src.get(3, 4, 1) + src.get(2, 5, 1) + src.get(3, 5, 1));
        assert!((boxed.get(1, 2, 1) - expected).abs() < 1e-7);
    }

    #[test]
    fn downscaling_averages_away_a_checkerboard() {
        // A 1-pixel checkerboard has no content below its Nyquist rate: an area filter must
        // return (nearly) its mean at any factor >= 2, where point sampling would alias.
        let (w, h) = (64, 48);
        let mut src = ImageF32::zeros(w, h, 1).unwrap();
        for y in 0..h {
            for x in 0..w {
                src.set(x, y, 0, ((x + y) % 2) as f32);
            }
        }
        for (ow, oh) in [(32, 24), (21, 16), (9, 7)] {
            let out = AreaResampler::new(w, h, ow, oh)
                .unwrap()
                .apply(&src)
                .unwrap();
            let worst = out
                .data()
                .iter()
                .map(|&v| (v - 0.5).abs())
                .fold(0.0f32, f32::max);
            // The board is 1/2 - (-1)^x (-1)^y / 2. Per axis, the interpolated alternation
            // (-1)^j is a triangle wave of period 2; whole periods of the window integrate to 0
            // and the rest to at most 1/2 (its positive lobe), so its window mean is at most
            // 1/(2b). Hence |out - 1/2| <= 1/2 * 1/(2 b_x) * 1/(2 b_y).
            let bx = w as f32 / ow as f32 - 1.0;
            let by = h as f32 / oh as f32 - 1.0;
            let bound = 0.125 / (bx * by);
            eprintln!(
                "checkerboard {w}x{h} -> {ow}x{oh}: max deviation {worst:.3e} (bound {bound:.3e})"
            );
            assert!(
                worst <= bound + 1e-6,
                "{ow}x{oh}: max deviation {worst} > {bound}"
            );
        }
    }

    #[test]
    fn size_errors() {
        assert!(AreaResampler::new(0, 4, 2, 2).is_err());
        assert!(AreaResampler::new(4, 4, 2, 0).is_err());
        let r = AreaResampler::new(8, 6, 4, 3).unwrap();
        assert_eq!(r.input_size(), (8, 6));
        assert_eq!(r.output_size(), (4, 3));
        let wrong = ImageF32::zeros(6, 8, 3).unwrap();
        let e = r.apply(&wrong).unwrap_err().to_string();
        assert!(
            e.contains("resample input") && e.contains("8x6") && e.contains("6x8"),
            "{e}"
        );
        let src = ImageF32::zeros(8, 6, 3).unwrap();
        let mut dst = ImageF32::zeros(4, 3, 1).unwrap();
        assert!(r.apply_into(&src, &mut dst, &mut Vec::new()).is_err());
        assert!(downsample_2x(&ImageF32::zeros(1, 5, 1).unwrap()).is_err());
        let tiny = downsample_2x(&ImageF32::filled(3, 2, 1, 0.5).unwrap()).unwrap();
        assert_eq!((tiny.width(), tiny.height()), (1, 1));
    }
}
