//! Pointmap sources: for two frames with known intrinsics, pixel correspondences with a 3D point in
//! the first frame's camera and a confidence, plus dense per-pixel points where a source has them.
//!
//! # Scale
//! **Every length a source returns has an arbitrary scale.** A two-view geometric source fixes
//! `|t| = 1` between the two frames; a network picks its own normalisation per pair. No consumer
//! may read metres, scene units or even a scale consistent between two pairs into `point_a` or the
//! dense points: the map owns the scale (`gaussians::SceneScale`), and the tracker takes its
//! default 3D points from the map, using a source only for correspondences (the scale belongs to
//! the map: a per-pair scale would make every pair's points disagree with the map's). A consumer
//! that needs depths in map units must fit the scale itself (e.g. against rendered depth) and say
//! so.
//!
//! # Frames and caching
//! A [`PointmapFrame`] carries a caller-chosen frame id. Sources may cache per-frame work keyed by
//! that id (the geometric source keeps the previous frame's pyramid and tracks), so an id must
//! name one image for the lifetime of the source; calling `pair(k-1, k)`, then `pair(k, k+1)`, ...
//! is the fast path and the one along which tracks persist.
//!
//! Sources: [`geometric::Geometric`] (corners + KLT tracks + 5-point essential matrix, no
//! weights: the embedded default); with the feature `onnx`, `xfeat::XFeat` (learned keypoints,
//! mutual-nearest-neighbour tracks, the same two-view geometry) and `dust3r::Dust3rOnnx`
//! (DUSt3R/MASt3R pointmaps through ONNX Runtime, dense).

#[cfg(feature = "onnx")]
pub mod dust3r;
pub(crate) mod geometric;
pub(crate) mod landmarks;
pub(crate) mod tracks;
#[cfg(feature = "onnx")]
pub mod xfeat;

/// The ONNX Runtime settings of the network sources (the runtime wrapper is shared with
/// `eval::Lpips`).
#[cfg(feature = "onnx")]
pub use crate::onnx::{ExecutionProvider, OnnxConfig};
pub use geometric::{Geometric, GeometricConfig, TwoViewConfig};
pub use landmarks::{Landmark, Landmarks};

use crate::error::{Error, Result};
use crate::geometry::{Intrinsics, So3};
use crate::imgproc::ImageF32;

/// One frame handed to a [`PointmapSource`].
#[derive(Debug, Clone, Copy)]
pub struct PointmapFrame<'a> {
    /// Caller-chosen id; the same id must always mean the same image (sources cache by it).
    pub id: u64,
    /// The prepared (undistorted, working-resolution) image, grey (1 channel) or RGB (3 channels),
    /// values in [0, 1].
    pub image: &'a ImageF32,
    /// Intrinsics of `image` (its size must equal the image's).
    pub intrinsics: Intrinsics,
}

impl PointmapFrame<'_> {
    /// Checks a frame handed to a source: valid intrinsics of the image's size, and a grey or RGB
    /// image. `which` names it in errors (`"a"`, `"b"`).
    pub(crate) fn validate(&self, which: &str) -> Result<()> {
        self.intrinsics.validate()?;
        let img = self.image;
        if (img.width(), img.height())
            != (
                self.intrinsics.width as usize,
                self.intrinsics.height as usize,
            )
        {
            return Err(Error::size_mismatch(
                format!(
                    "pointmap frame {which} (id {}): image against intrinsics",
                    self.id
                ),
                format!("{}x{}", self.intrinsics.width, self.intrinsics.height),
                format!("{}x{}", img.width(), img.height()),
            ));
        }
        if img.channels() != 1 && img.channels() != 3 {
            return Err(Error::invalid(
                format!("pointmap frame {which} (id {})", self.id),
                format!(
                    "needs a grey (1-channel) or RGB (3-channel) image, got {} channels",
                    img.channels()
                ),
            ));
        }
        Ok(())
    }
}

/// One pixel correspondence between frames a and b.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correspondence {
    /// Pixel in frame a (pixel centre of the top-left pixel at (0, 0)).
    pub pixel_a: [f64; 2],
    /// Pixel in frame b.
    pub pixel_b: [f64; 2],
    /// The 3D point in a's camera frame (OpenCV axes), at an **arbitrary scale** (see the module
    /// docs: never metres, never comparable between pairs); `None` where the source has no
    /// trustworthy point (e.g. too little parallax).
    pub point_a: Option<[f64; 3]>,
    /// Trust in [0, 1] of the match and, when `point_a` is set, of its point (each source
    /// documents its formula).
    pub confidence: f32,
    /// Persistent id of the feature track this match belongs to, for sources that track
    /// features over frames: the same id in two pairs is the same scene point.
    pub track_id: Option<u64>,
}

/// Dense per-pixel points of frame a, for sources that predict them (DUSt3R-like networks).
#[derive(Debug, Clone, PartialEq)]
pub struct DensePointmap {
    /// Width of the grid, pixels of frame a.
    pub width: usize,
    /// Height of the grid.
    pub height: usize,
    /// Row-major points in a's camera frame, arbitrary scale (as [`Correspondence::point_a`]).
    pub points_a: Vec<[f32; 3]>,
    /// Row-major confidence per point, in [0, 1].
    pub confidence: Vec<f32>,
}

/// The two-view relative motion `T_ba` (`p_b = R_ba p_a + s t_ba` for an unknown `s > 0`): a
/// direction, never a length.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelativeMotion {
    /// Rotation from a's camera frame to b's.
    pub rotation_ba: So3,
    /// Unit translation direction, in b's camera frame.
    pub translation_dir_ba: [f64; 3],
    /// Correspondences that support the motion (epipolar inliers in front of both views).
    pub num_inliers: usize,
    /// Median parallax of those inliers, degrees (how well the translation is determined).
    pub median_parallax_deg: f64,
}

/// What a source returns for a pair of frames.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PairPointmap {
    /// Sparse correspondences (every source).
    pub correspondences: Vec<Correspondence>,
    /// Dense points of frame a (sources that have them).
    pub dense: Option<DensePointmap>,
    /// The two-view motion estimate, where the source computes one and the geometry determines
    /// it (not for near-pure rotation or too small a motion).
    pub relative_motion_ba: Option<RelativeMotion>,
}

/// A source of pairwise pointmaps (see the module docs for the scale and caching contract).
pub trait PointmapSource: Send {
    /// Correspondences (and points) between frames `a` and `b`. Errors on frames the source
    /// cannot use (mismatched sizes or intrinsics, unsupported channel counts, images too small);
    /// a scene without enough texture or motion is not an error but a sparse or point-less result.
    fn pair(&mut self, a: &PointmapFrame<'_>, b: &PointmapFrame<'_>) -> Result<PairPointmap>;

    /// Whether [`PointmapSource::dense_pointmap`] gives points (callers skip the work of
    /// preparing its frames otherwise); `false` by default.
    fn provides_dense(&self) -> bool {
        false
    }

    /// The dense points of frame `a` paired with `b`, for the mapper's insertion of a new
    /// keyframe `a` (the points are then in the keyframe's own camera), computed without
    /// changing what [`PointmapSource::pair`] keeps along the sequence (tracks). `Ok(None)` for
    /// sources without dense points (the default).
    ///
    /// # Errors
    /// As [`PointmapSource::pair`].
    fn dense_pointmap(
        &mut self,
        a: &PointmapFrame<'_>,
        b: &PointmapFrame<'_>,
    ) -> Result<Option<DensePointmap>> {
        let _ = (a, b);
        Ok(None)
    }

    /// A short name for logs and configs (e.g. `"geometric"`).
    fn name(&self) -> &str;
}
