//! Gaussian image pyramids for sparse feature tracking (KLT).
//!
//! Not the photometric pyramid: `frame::PreparedFrame` builds that one with box averaging and the
//! half-pixel intrinsics convention (`u_l = (u_0 + 0.5) / 2^l - 0.5`) that the rasterizer needs;
//! this one keeps even pixels, so `x_l = x_0 / 2^l`, which KLT's coarse-to-fine search uses.
//!
//! Each level is the previous one blurred by the separable 5-tap binomial kernel
//! `[1 4 6 4 1] / 16` (Burt & Adelson 1983) and decimated by keeping the even pixels. Keeping the
//! even pixels means that with the crate's pixel convention (the centre of the top-left pixel is
//! (0, 0)) a point at `x_0` on level 0 is exactly at `x_l = x_0 / 2^l` on level `l`.
//! Borders replicate the edge pixel.

use super::ImageF32;
use crate::error::{Error, Result};

/// Levels stop before either side would fall below this many pixels.
pub const MIN_LEVEL_SIDE: usize = 8;

/// An image pyramid: level 0 is the input, level `l` has about `1 / 2^l` of its width and height.
#[derive(Debug, Clone)]
pub struct Pyramid {
    levels: Vec<ImageF32>,
    /// Horizontal-pass buffer, kept so that [`Pyramid::rebuild`] does not allocate.
    scratch: Vec<f32>,
}

impl PartialEq for Pyramid {
    fn eq(&self, other: &Self) -> bool {
        self.levels == other.levels
    }
}

impl Pyramid {
    /// Builds up to `num_levels` levels from `base` (fewer when a level would have a side below
    /// [`MIN_LEVEL_SIDE`]). Errors when `num_levels` is zero.
    pub fn new(base: &ImageF32, num_levels: usize) -> Result<Self> {
        let mut p = Self {
            levels: Vec::new(),
            scratch: Vec::new(),
        };
        p.rebuild(base, num_levels)?;
        Ok(p)
    }

    /// Rebuilds in place from a new `base`, reusing the level buffers when the sizes match (the
    /// per-frame path: no allocation after the first frame of a given size).
    pub fn rebuild(&mut self, base: &ImageF32, num_levels: usize) -> Result<()> {
        if num_levels == 0 {
            return Err(Error::invalid("pyramid levels", "must be at least 1"));
        }
        // Level sizes; a side halves per level, so 64 levels can never be reached.
        let mut sizes = [(0usize, 0usize); 64];
        sizes[0] = (base.width(), base.height());
        let mut count = 1;
        while count < num_levels.min(sizes.len()) {
            let (w, h) = sizes[count - 1];
            let (nw, nh) = (w.div_ceil(2), h.div_ceil(2));
            if nw < MIN_LEVEL_SIDE || nh < MIN_LEVEL_SIDE {
                break;
            }
            sizes[count] = (nw, nh);
            count += 1;
        }
        let sizes = &sizes[..count];
        let c = base.channels();
        let reusable = self.levels.len() == sizes.len()
            && self
                .levels
                .iter()
                .zip(sizes)
                .all(|(l, &(w, h))| l.width() == w && l.height() == h && l.channels() == c);
        if !reusable {
            self.levels = sizes
                .iter()
                .map(|&(w, h)| ImageF32::zeros(w, h, c))
                .collect::<Result<_>>()?;
        }
        self.levels[0].data_mut().copy_from_slice(base.data());
        for l in 1..self.levels.len() {
            let (done, rest) = self.levels.split_at_mut(l);
            downsample_into(&done[l - 1], &mut rest[0], &mut self.scratch);
        }
        Ok(())
    }

    /// All levels, finest first.
    pub fn levels(&self) -> &[ImageF32] {
        &self.levels
    }

    /// Level `l`, if it exists.
    pub fn level(&self, l: usize) -> Option<&ImageF32> {
        self.levels.get(l)
    }

    /// Number of levels (at least 1).
    pub fn num_levels(&self) -> usize {
        self.levels.len()
    }
}

/// Blurs `img` with the binomial kernel and keeps the even pixels: `ceil(w / 2) x ceil(h / 2)`.
#[allow(dead_code, reason = "only the unit tests use it")]
pub fn downsample(img: &ImageF32) -> Result<ImageF32> {
    let mut out = ImageF32::zeros(
        img.width().div_ceil(2),
        img.height().div_ceil(2),
        img.channels(),
    )?;
    downsample_into(img, &mut out, &mut Vec::new());
    Ok(out)
}

const KERNEL: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];

/// `out` must be `ceil(w/2) x ceil(h/2)` with the same channels (guaranteed by the callers).
fn downsample_into(src: &ImageF32, out: &mut ImageF32, scratch: &mut Vec<f32>) {
    let (w, h) = (src.width(), src.height());
    let (ow, oh) = (out.width(), out.height());
    // Horizontal pass at the kept columns only, then vertical at the kept rows.
    scratch.clear();
    scratch.resize(ow * h, 0.0);
    for c in 0..src.channels() {
        let s = src.plane(c);
        for y in 0..h {
            let row = &s[y * w..(y + 1) * w];
            for ox in 0..ow {
                let x = 2 * ox as isize;
                let mut acc = 0.0;
                for (t, k) in KERNEL.iter().enumerate() {
                    let xi = (x + t as isize - 2).clamp(0, w as isize - 1) as usize;
                    acc += k * row[xi];
                }
                scratch[y * ow + ox] = acc;
            }
        }
        let o = out.plane_mut(c);
        for oy in 0..oh {
            let y = 2 * oy as isize;
            for ox in 0..ow {
                let mut acc = 0.0;
                for (t, k) in KERNEL.iter().enumerate() {
                    let yi = (y + t as isize - 2).clamp(0, h as isize - 1) as usize;
                    acc += k * scratch[yi * ow + ox];
                }
                o[oy * ow + ox] = acc;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blob(w: usize, h: usize, cx: f32, cy: f32, sigma: f32) -> ImageF32 {
        let mut data = vec![0.0; w * h];
        for y in 0..h {
            for x in 0..w {
                let d2 = (x as f32 - cx).powi(2) + (y as f32 - cy).powi(2);
                data[y * w + x] = (-d2 / (2.0 * sigma * sigma)).exp();
            }
        }
        ImageF32::from_planar(w, h, 1, data).expect("image")
    }

    fn centroid(img: &ImageF32) -> (f32, f32) {
        let (mut sx, mut sy, mut s) = (0.0, 0.0, 0.0);
        for y in 0..img.height() {
            for x in 0..img.width() {
                let v = img.get(x, y, 0);
                sx += v * x as f32;
                sy += v * y as f32;
                s += v;
            }
        }
        (sx / s, sy / s)
    }

    #[test]
    fn sizes_and_level_count() {
        let img = ImageF32::zeros(101, 60, 3).expect("img");
        let p = Pyramid::new(&img, 10).expect("pyramid");
        let sizes: Vec<_> = p.levels().iter().map(|l| (l.width(), l.height())).collect();
        // 60 -> 30 -> 15 -> 8 -> (4 stops).
        assert_eq!(sizes, vec![(101, 60), (51, 30), (26, 15), (13, 8)]);
        assert!(p.levels().iter().all(|l| l.channels() == 3));
        assert!(Pyramid::new(&img, 0).is_err());
    }

    #[test]
    fn constant_stays_constant_and_coordinates_halve() {
        let img = ImageF32::filled(40, 30, 1, 0.25).expect("img");
        let d = downsample(&img).expect("down");
        assert!(d.data().iter().all(|&v| (v - 0.25).abs() < 1e-6));
        // A blob at (37.3, 21.6) on level 0 sits at half those coordinates on level 1 and a
        // quarter on level 2 (the blur is symmetric, so the centroid is kept).
        let img = blob(96, 64, 37.3, 21.6, 4.0);
        let p = Pyramid::new(&img, 3).expect("pyr");
        let (x1, y1) = centroid(&p.levels()[1]);
        let (x2, y2) = centroid(&p.levels()[2]);
        assert!(
            (x1 - 37.3 / 2.0).abs() < 0.02 && (y1 - 21.6 / 2.0).abs() < 0.02,
            "{x1} {y1}"
        );
        assert!(
            (x2 - 37.3 / 4.0).abs() < 0.03 && (y2 - 21.6 / 4.0).abs() < 0.03,
            "{x2} {y2}"
        );
    }

    #[test]
    fn rebuild_reuses_and_matches_new() {
        let a = blob(64, 48, 20.0, 20.0, 3.0);
        let b = blob(64, 48, 30.0, 10.0, 5.0);
        let mut p = Pyramid::new(&a, 3).expect("a");
        let ptr = p.levels()[2].data().as_ptr();
        p.rebuild(&b, 3).expect("b");
        assert_eq!(ptr, p.levels()[2].data().as_ptr(), "buffers reused");
        assert_eq!(p, Pyramid::new(&b, 3).expect("b2"));
    }
}
