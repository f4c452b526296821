//! The [`Sequence`] abstraction every reader delivers, and [`FileSequence`], the image-file-backed
//! sequence the readers build.
//!
//! A sequence lists its frames up front (timestamps, original indices, ground truth) and decodes an
//! image only when it is asked for, so opening a long recording costs no decoding.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use image::RgbImage;

use super::calibration::Calibration;
use crate::error::{Error, Result};
use crate::geometry::{Intrinsics, Se3};
use crate::time::Timestamp;

/// Everything known about a frame without decoding its image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameInfo {
    /// The frame's index in the original recording (KITTI frame number, line order of TUM's
    /// `rgb.txt`, sorted position in an image folder). Kept through frame lists.
    pub source_index: usize,
    /// When the frame was taken (or its uniform replay time, see `frame_list`).
    pub timestamp: Timestamp,
    /// Ground-truth pose `T_cw` of the camera whose images are read, when known.
    pub ground_truth_t_cw: Option<Se3>,
}

/// One decoded frame.
#[derive(Debug, Clone)]
pub struct DatasetFrame {
    /// Position of the frame in the sequence it came from (`0..sequence.len()`).
    pub index: usize,
    /// The frame's index in the original recording (see [`FrameInfo::source_index`]).
    pub source_index: usize,
    /// Timestamp in integer nanoseconds.
    pub timestamp: Timestamp,
    /// The raw 8-bit image at native resolution, not undistorted (grey sources have their
    /// channel replicated into R, G and B).
    pub image: RgbImage,
    /// Ground-truth pose `T_cw` of the camera whose images are read, when known.
    pub ground_truth_t_cw: Option<Se3>,
}

/// A recorded image sequence: frames with timestamps, one camera calibration and optional ground
/// truth.
///
/// Contract for implementors: `info(i)` and `image(i)` succeed for every `i < len()` unless the
/// underlying data is bad (then an [`Error`] naming the file); timestamps increase strictly with
/// `i`; every image has the calibration's `width x height` (an image of another size is an
/// [`Error::SizeMismatch`] naming the file, never a silent resize); `i >= len()` is an
/// [`Error::InvalidInput`].
pub trait Sequence: Send + Sync {
    /// A human-readable name for logs and errors (layout and path).
    fn description(&self) -> String;

    /// Number of frames.
    fn len(&self) -> usize;

    /// True when the sequence has no frames.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The camera of every frame: intrinsics at native resolution and distortion.
    fn calibration(&self) -> Calibration;

    /// Shorthand for `calibration().intrinsics`.
    fn intrinsics(&self) -> Intrinsics {
        self.calibration().intrinsics
    }

    /// The camera's height above the road in metres when the dataset documents it (KITTI:
    /// 1.65 m; the synthetic street: 1.5 m). Only a caller that asks for the metric scale uses
    /// it (`opengs run --camera-height dataset`).
    fn camera_height_m(&self) -> Option<f64> {
        None
    }

    /// True when the sequence has a ground-truth source. Single frames may still lack a pose
    /// (e.g. a TUM frame with no ground-truth sample within the association window).
    fn has_ground_truth(&self) -> bool;

    /// Timestamp, original index and ground truth of frame `index`, without decoding its image.
    fn info(&self, index: usize) -> Result<FrameInfo>;

    /// Decodes the image of frame `index` (RGB, native size, checked against the calibration).
    fn image(&self, index: usize) -> Result<RgbImage>;

    /// Frame `index` with its image.
    fn frame(&self, index: usize) -> Result<DatasetFrame> {
        let info = self.info(index)?;
        let image = self.image(index)?;
        Ok(DatasetFrame {
            index,
            source_index: info.source_index,
            timestamp: info.timestamp,
            image,
            ground_truth_t_cw: info.ground_truth_t_cw,
        })
    }

    /// The [`FrameInfo`] of every frame, in order (for evaluation against ground truth).
    fn infos(&self) -> Result<Vec<FrameInfo>> {
        (0..self.len()).map(|i| self.info(i)).collect()
    }
}

/// Forwards every method, so `Box<dyn Sequence>`, `&S` and `Arc<S>` are sequences too (e.g. to
/// apply a frame list to a sequence that is kept).
macro_rules! forward_sequence {
    ($($ty:ty),*) => {$(
        impl<S: Sequence + ?Sized> Sequence for $ty {
            fn description(&self) -> String { (**self).description() }
            fn len(&self) -> usize { (**self).len() }
            fn calibration(&self) -> Calibration { (**self).calibration() }
            fn has_ground_truth(&self) -> bool { (**self).has_ground_truth() }
            fn camera_height_m(&self) -> Option<f64> { (**self).camera_height_m() }
            fn info(&self, index: usize) -> Result<FrameInfo> { (**self).info(index) }
            fn image(&self, index: usize) -> Result<RgbImage> { (**self).image(index) }
            fn frame(&self, index: usize) -> Result<DatasetFrame> { (**self).frame(index) }
        }
    )*};
}
forward_sequence!(Box<S>, &S, Arc<S>);

/// The error for a frame index past the end.
pub(crate) fn index_error(index: usize, len: usize, description: &str) -> Error {
    Error::invalid(
        "frame index",
        format!("{index} is out of range: {description} has {len} frames"),
    )
}

/// One frame of a [`FileSequence`].
#[derive(Debug, Clone, PartialEq)]
pub struct FileFrame {
    /// The image file (PNG or JPEG; grey, RGB or RGBA, 8 or 16 bit).
    pub path: PathBuf,
    /// The frame's index in the original recording.
    pub source_index: usize,
    /// Timestamp.
    pub timestamp: Timestamp,
    /// Ground-truth `T_cw` of this camera, when known.
    pub ground_truth_t_cw: Option<Se3>,
}

/// A sequence of image files, decoded lazily: what every reader in this module returns.
#[derive(Debug, Clone)]
pub struct FileSequence {
    description: String,
    calibration: Calibration,
    frames: Vec<FileFrame>,
    has_ground_truth: bool,
    camera_height_m: Option<f64>,
}

impl FileSequence {
    /// Builds a sequence from images listed in recording order, with one timestamp each and,
    /// optionally, one ground-truth `T_cw` each; frame `i` keeps `i` as its source index. The
    /// lists must have equal lengths. Then as [`FileSequence::new`].
    pub fn from_ordered_files(
        description: impl Into<String>,
        calibration: Calibration,
        paths: Vec<PathBuf>,
        timestamps: Vec<Timestamp>,
        ground_truth_t_cw: Option<Vec<Se3>>,
    ) -> Result<Self> {
        let description = description.into();
        if timestamps.len() != paths.len() {
            return Err(Error::size_mismatch(
                format!("timestamps of {description}"),
                paths.len(),
                timestamps.len(),
            ));
        }
        if let Some(gt) = &ground_truth_t_cw {
            if gt.len() < paths.len() {
                return Err(Error::size_mismatch(
                    format!("ground-truth poses of {description}"),
                    paths.len(),
                    gt.len(),
                ));
            }
        }
        let has_ground_truth = ground_truth_t_cw.is_some();
        let frames = paths
            .into_iter()
            .zip(timestamps)
            .enumerate()
            .map(|(i, (path, timestamp))| FileFrame {
                path,
                source_index: i,
                timestamp,
                ground_truth_t_cw: ground_truth_t_cw.as_ref().and_then(|g| g.get(i).copied()),
            })
            .collect();
        Self::new(description, calibration, frames, has_ground_truth)
    }

    /// Builds a sequence after checking it: a valid calibration, at least one frame, strictly
    /// increasing timestamps, and a first image whose header (read, not decoded) has the
    /// calibration's size, so a wrong `intrinsics.txt` fails at open rather than at frame 0.
    pub fn new(
        description: impl Into<String>,
        calibration: Calibration,
        frames: Vec<FileFrame>,
        has_ground_truth: bool,
    ) -> Result<Self> {
        let description = description.into();
        calibration.validate()?;
        let Some(first) = frames.first() else {
            return Err(Error::invalid(
                "sequence",
                format!("{description} has no frames"),
            ));
        };
        for pair in frames.windows(2) {
            if pair[1].timestamp <= pair[0].timestamp {
                return Err(Error::invalid(
                    "sequence timestamps",
                    format!(
                        "{} ({}) is not after {} ({})",
                        pair[1].path.display(),
                        pair[1].timestamp,
                        pair[0].path.display(),
                        pair[0].timestamp
                    ),
                ));
            }
        }
        let (w, h) = image::ImageReader::open(&first.path)
            .map_err(|e| Error::io(&first.path, e))?
            .with_guessed_format()
            .map_err(|e| Error::io(&first.path, e))?
            .into_dimensions()
            .map_err(|e| image_error(&first.path, e))?;
        check_size(&first.path, (w, h), &calibration.intrinsics)?;
        Ok(Self {
            description,
            calibration,
            frames,
            has_ground_truth,
            camera_height_m: None,
        })
    }

    /// The same sequence, documenting the camera's height above the road (metres).
    pub fn with_camera_height_m(mut self, height_m: f64) -> Self {
        self.camera_height_m = Some(height_m);
        self
    }

    /// The frames (paths, timestamps, ground truth).
    pub fn frames(&self) -> &[FileFrame] {
        &self.frames
    }

    fn get(&self, index: usize) -> Result<&FileFrame> {
        self.frames
            .get(index)
            .ok_or_else(|| index_error(index, self.frames.len(), &self.description))
    }
}

impl Sequence for FileSequence {
    fn description(&self) -> String {
        self.description.clone()
    }

    fn len(&self) -> usize {
        self.frames.len()
    }

    fn calibration(&self) -> Calibration {
        self.calibration
    }

    fn has_ground_truth(&self) -> bool {
        self.has_ground_truth
    }

    fn camera_height_m(&self) -> Option<f64> {
        self.camera_height_m
    }

    fn info(&self, index: usize) -> Result<FrameInfo> {
        let f = self.get(index)?;
        Ok(FrameInfo {
            source_index: f.source_index,
            timestamp: f.timestamp,
            ground_truth_t_cw: f.ground_truth_t_cw,
        })
    }

    fn image(&self, index: usize) -> Result<RgbImage> {
        let f = self.get(index)?;
        load_rgb(&f.path, &self.calibration.intrinsics)
    }
}

/// Decodes an image file to 8-bit RGB (grey replicated, alpha dropped, 16 bit scaled) and checks
/// its size against `intrinsics`.
pub(crate) fn load_rgb(path: &Path, intrinsics: &Intrinsics) -> Result<RgbImage> {
    let img = image::ImageReader::open(path)
        .map_err(|e| Error::io(path, e))?
        .with_guessed_format()
        .map_err(|e| Error::io(path, e))?
        .decode()
        .map_err(|e| image_error(path, e))?;
    check_size(path, (img.width(), img.height()), intrinsics)?;
    Ok(img.into_rgb8())
}

fn image_error(path: &Path, e: image::ImageError) -> Error {
    match e {
        image::ImageError::IoError(io) => Error::io(path, io),
        other => Error::Image {
            path: path.to_path_buf(),
            reason: other.to_string(),
        },
    }
}

fn check_size(path: &Path, (w, h): (u32, u32), k: &Intrinsics) -> Result<()> {
    if (w, h) != (k.width, k.height) {
        return Err(Error::size_mismatch(
            format!("image {} (against the calibration's size)", path.display()),
            format!("{}x{}", k.width, k.height),
            format!("{w}x{h}"),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{GrayImage, Luma, Rgb};

    fn calib(w: u32, h: u32) -> Calibration {
        Calibration::pinhole(Intrinsics::new(10.0, 10.0, 2.0, 1.5, w, h).unwrap())
    }

    fn frame(path: PathBuf, i: usize, t: i64) -> FileFrame {
        FileFrame {
            path,
            source_index: i,
            timestamp: Timestamp(t),
            ground_truth_t_cw: None,
        }
    }

    #[test]
    fn decodes_lazily_and_replicates_grey() {
        let dir = tempfile::tempdir().unwrap();
        let grey = dir.path().join("a.png");
        GrayImage::from_fn(5, 4, |x, y| Luma([(10 * x + y) as u8]))
            .save(&grey)
            .unwrap();
        let rgb = dir.path().join("b.png");
        RgbImage::from_pixel(5, 4, Rgb([1, 2, 3]))
            .save(&rgb)
            .unwrap();
        let late = dir.path().join("c.png");
        let seq = FileSequence::new(
            "test",
            calib(5, 4),
            vec![
                frame(grey, 0, 0),
                frame(rgb, 1, 10),
                frame(late.clone(), 2, 20),
            ],
            false,
        )
        .unwrap();
        assert_eq!(seq.len(), 3);
        let f0 = seq.frame(0).unwrap();
        assert_eq!(f0.image.get_pixel(3, 2).0, [32, 32, 32]);
        assert_eq!(seq.frame(1).unwrap().image.get_pixel(0, 0).0, [1, 2, 3]);
        // Frame 2's file does not exist yet: listing succeeded, decoding is lazy.
        let e = seq.frame(2).unwrap_err().to_string();
        assert!(e.contains("c.png"), "{e}");
        RgbImage::new(6, 4).save(&late).unwrap();
        let e = seq.image(2).unwrap_err();
        assert!(matches!(e, Error::SizeMismatch { .. }), "{e}");
        assert!(
            e.to_string().contains("c.png") && e.to_string().contains("6x4"),
            "{e}"
        );
        assert!(matches!(seq.info(3), Err(Error::InvalidInput { .. })));
        // Forwarding impls.
        let boxed: Box<dyn Sequence> = Box::new(seq.clone());
        assert_eq!(boxed.len(), 3);
        fn second_time<S: Sequence>(s: S) -> Timestamp {
            s.info(1).unwrap().timestamp
        }
        assert_eq!(second_time(&seq), Timestamp(10));
        assert_eq!(second_time(Arc::new(seq.clone())), Timestamp(10));
    }

    #[test]
    fn construction_checks() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.png");
        RgbImage::new(5, 4).save(&a).unwrap();
        // Wrong calibration size is caught at open, from the header.
        let e = FileSequence::new("t", calib(4, 4), vec![frame(a.clone(), 0, 0)], false)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("a.png") && e.contains("4x4") && e.contains("5x4"),
            "{e}"
        );
        // Non-increasing timestamps.
        let e = FileSequence::new(
            "t",
            calib(5, 4),
            vec![frame(a.clone(), 0, 5), frame(a.clone(), 1, 5)],
            false,
        )
        .unwrap_err();
        assert!(matches!(e, Error::InvalidInput { .. }), "{e}");
        assert!(FileSequence::new("t", calib(5, 4), vec![], false).is_err());
        // A file that is not an image.
        let junk = dir.path().join("junk.png");
        std::fs::write(&junk, b"not a png").unwrap();
        let e = FileSequence::new("t", calib(5, 4), vec![frame(junk, 0, 0)], false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("junk.png"), "{e}");
    }
}
