//! What the store keeps of a keyframe it no longer holds in full: a long drive makes thousands
//! of keyframes, and the full ones (the mapping-resolution image as RGB f32, its masks and track
//! observations: 250 KB at 160x96, 1.4 MB at 640x192) cannot all stay. An
//! [`ArchivedKeyframe`] keeps what later work needs at a few kilobytes:
//!
//! | what | for | size |
//! |---|---|---|
//! | id, frame id, timestamp, `T_cw`, exposure, median depth | the trajectory, the pose graph of loop closure | 112 B |
//! | covisibility: the window members it shared Gaussians with when it left the window, and how many | the covisibility graph (the local map around a revisited place) | 8 B each, at most the window size |
//! | the Gaussians it anchored | what a loop correction moves with it | nothing here: the map keeps each Gaussian's creating keyframe (`GaussianMap::created_by_keyframe`) |
//! | a place descriptor: the image as an 8x8 grey "tiny image" (zero mean, unit norm) | the slot place recognition reads; a learned global descriptor replaces it in the same slot | 256 B |
//! | a thumbnail: the image box-filtered by 4 (or by the power of two that brings it to at most [`THUMBNAIL_MAX_WIDTH`] pixels wide), 8-bit RGB, with its intrinsics | a later bundle adjustment of old keyframes at coarse resolution, the reports | `w/f x h/f x 3` B: 2,880 B at 160x96, 23 KB at 640x192 |
//!
//! [`ArchivedKeyframe::size_in_bytes`] is what one takes (struct and heap), and
//! [`ArchivedKeyframe::max_bytes_for`] the most one can take for a mapping resolution: the
//! bound the soak test holds the store's growth to.

use super::{Keyframe, KeyframeId};
use crate::Timestamp;
use crate::exposure::Exposure;
use crate::geometry::{Intrinsics, Se3};
use crate::imgproc::ImageF32;

/// The smallest box-filter factor of a thumbnail.
pub const THUMBNAIL_MIN_FACTOR: usize = 4;
/// The widest a thumbnail gets, pixels (larger images take a larger power-of-two factor).
pub const THUMBNAIL_MAX_WIDTH: usize = 160;
/// Side of the tiny-image place descriptor, cells.
pub const DESCRIPTOR_SIDE: usize = 8;
/// Length of the place descriptor.
pub const DESCRIPTOR_LEN: usize = DESCRIPTOR_SIDE * DESCRIPTOR_SIDE;

/// A keyframe another one shared Gaussians with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Covisible {
    /// The other keyframe.
    pub id: KeyframeId,
    /// Gaussians both saw (their visibility sets' intersection).
    pub shared: u32,
}

/// A keyframe's image, small: box-filtered, 8-bit RGB, row-major interleaved.
#[derive(Debug, Clone, PartialEq)]
pub struct Thumbnail {
    /// The thumbnail's camera (the keyframe's, scaled).
    pub intrinsics: Intrinsics,
    /// `width * height * 3` bytes.
    pub rgb: Vec<u8>,
}

/// See the module docs.
#[derive(Debug, Clone, PartialEq)]
pub struct ArchivedKeyframe {
    /// The keyframe's id.
    pub id: KeyframeId,
    /// The frame it was made from.
    pub frame_id: u64,
    /// Its capture time.
    pub timestamp: Timestamp,
    /// Its pose when it was archived (camera-from-world).
    pub t_cw: Se3,
    /// Its affine exposure.
    pub exposure: Exposure,
    /// Its median rendered depth, map units.
    pub median_depth: f64,
    /// The window members it shared Gaussians with when it left the window, most shared first.
    pub covisible: Vec<Covisible>,
    /// The tiny-image place descriptor (zero mean, unit L2 norm; all zeros for a flat image).
    pub descriptor: [f32; DESCRIPTOR_LEN],
    /// The image, small.
    pub thumbnail: Thumbnail,
}

/// The box-filter factor for an image of `width x height`: [`THUMBNAIL_MIN_FACTOR`], doubled
/// until the thumbnail is at most [`THUMBNAIL_MAX_WIDTH`] wide, and never above the smaller
/// side (a tiny image keeps at least one pixel).
pub fn thumbnail_factor(width: usize, height: usize) -> usize {
    let mut f = THUMBNAIL_MIN_FACTOR;
    while width / f > THUMBNAIL_MAX_WIDTH {
        f *= 2;
    }
    f.min(width.min(height)).max(1)
}

impl ArchivedKeyframe {
    /// The archive of `keyframe` with its covisibility (any keyframe archives: its image is a
    /// valid RGB image of at least one pixel).
    pub fn from_keyframe(keyframe: &Keyframe, mut covisible: Vec<Covisible>) -> Self {
        covisible.sort_by(|a, b| b.shared.cmp(&a.shared).then(a.id.cmp(&b.id)));
        Self {
            id: keyframe.id(),
            frame_id: keyframe.frame_id(),
            timestamp: keyframe.timestamp(),
            t_cw: *keyframe.t_cw(),
            exposure: keyframe.exposure(),
            median_depth: keyframe.median_depth(),
            covisible,
            descriptor: tiny_image(keyframe.image()),
            thumbnail: thumbnail(keyframe.image(), keyframe.intrinsics()),
        }
    }

    /// Bytes this archive takes: the struct and its heap.
    pub fn size_in_bytes(&self) -> usize {
        std::mem::size_of::<Self>()
            + self.covisible.capacity() * std::mem::size_of::<Covisible>()
            + self.thumbnail.rgb.capacity()
    }

    /// The most bytes one archive takes for a mapping image of `width x height` and a window of
    /// `window_size` keyframes (the covisibility lists at most the other members).
    pub fn max_bytes_for(width: usize, height: usize, window_size: usize) -> usize {
        let f = thumbnail_factor(width, height);
        std::mem::size_of::<Self>()
            + window_size * std::mem::size_of::<Covisible>()
            + (width / f) * (height / f) * 3
    }

    /// Cosine similarity of two places' descriptors, in [-1, 1] (0 when either is flat).
    #[allow(
        dead_code,
        reason = "only the unit tests use it until place recognition does"
    )]
    pub fn similarity(&self, other: &ArchivedKeyframe) -> f32 {
        self.descriptor
            .iter()
            .zip(&other.descriptor)
            .map(|(a, b)| a * b)
            .sum()
    }
}

/// The box-filtered, 8-bit thumbnail of an RGB image and its intrinsics; the rightmost columns
/// and bottom rows that do not fill a box are left out (and the intrinsics cropped to match).
fn thumbnail(image: &ImageF32, k: &Intrinsics) -> Thumbnail {
    let (width, height) = (image.width(), image.height());
    let f = thumbnail_factor(width, height);
    let (w, h) = (width / f, height / f);
    // Cropping to whole boxes and scaling by 1/f keeps the half-pixel convention: thumbnail
    // pixel (u, v) is the mean of full pixels f u .. f u + f - 1.
    let intrinsics = Intrinsics {
        fx: k.fx / f as f64,
        fy: k.fy / f as f64,
        cx: (k.cx + 0.5) / f as f64 - 0.5,
        cy: (k.cy + 0.5) / f as f64 - 0.5,
        width: w as u32,
        height: h as u32,
    };
    let mut rgb = Vec::with_capacity(w * h * 3);
    let norm = 1.0 / (f * f) as f32;
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let plane = image.plane(c);
                let mut sum = 0.0f32;
                for yy in y * f..(y + 1) * f {
                    sum += plane[yy * width + x * f..][..f].iter().sum::<f32>();
                }
                rgb.push(((sum * norm).clamp(0.0, 1.0) * 255.0).round() as u8);
            }
        }
    }
    Thumbnail { intrinsics, rgb }
}

/// The 8x8 grey cell means of an RGB image (cells split the image as evenly as integers allow;
/// an image under 8 pixels on a side repeats pixels), zero mean and unit norm: Torralba's "tiny
/// image", the simplest global place descriptor.
fn tiny_image(image: &ImageF32) -> [f32; DESCRIPTOR_LEN] {
    let (w, h) = (image.width(), image.height());
    let span = |i: usize, n: usize| {
        let a = (i * n / DESCRIPTOR_SIDE).min(n - 1);
        (a, ((i + 1) * n / DESCRIPTOR_SIDE).clamp(a + 1, n))
    };
    let mut cells = [0.0f64; DESCRIPTOR_LEN];
    for (cell, v) in cells.iter_mut().enumerate() {
        let (x0, x1) = span(cell % DESCRIPTOR_SIDE, w);
        let (y0, y1) = span(cell / DESCRIPTOR_SIDE, h);
        let mut sum = 0.0f64;
        for c in 0..3 {
            let plane = image.plane(c);
            for y in y0..y1 {
                sum += plane[y * w + x0..y * w + x1]
                    .iter()
                    .map(|&p| f64::from(p))
                    .sum::<f64>();
            }
        }
        *v = sum / (3 * (x1 - x0) * (y1 - y0)) as f64;
    }
    let mean = cells.iter().sum::<f64>() / DESCRIPTOR_LEN as f64;
    cells.iter_mut().for_each(|v| *v -= mean);
    let norm = cells.iter().map(|v| v * v).sum::<f64>().sqrt();
    // A flat image (contrast under 1e-4 of the intensity range) has no descriptor.
    if norm < 1e-4 {
        return [0.0; DESCRIPTOR_LEN];
    }
    cells.map(|v| (v / norm) as f32)
}

#[cfg(test)]
mod tests;
