//! A plain folder of images, for users' own cameras.
//!
//! Layout: `DIR/*.png`, `*.jpg`, `*.jpeg` (extension case-insensitive), ordered by file name
//! (byte order, so number them with leading zeros), plus `DIR/intrinsics.txt` (see
//! [`super::calibration`], with optional distortion). Timestamps come from `DIR/times.txt` (seconds,
//! one line per image, strictly increasing) when present, else from a uniform clock at
//! [`FolderOptions::rate_hz`]. No ground truth.

use std::path::{Path, PathBuf};

use super::calibration::{Calibration, INTRINSICS_FILE};
use super::sequence::FileSequence;
use super::times::{read_times_file, uniform_timestamps};
use crate::error::{Error, Result};
use crate::time::Timestamp;

/// Default frame rate when a folder has no `times.txt`, Hz.
pub const DEFAULT_RATE_HZ: f64 = 10.0;

/// Options of [`open_folder`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FolderOptions {
    /// Frame rate of the uniform clock used without `times.txt`, Hz.
    pub rate_hz: f64,
}

impl Default for FolderOptions {
    fn default() -> Self {
        Self {
            rate_hz: DEFAULT_RATE_HZ,
        }
    }
}

/// True for the image extensions the readers accept (png, jpg, jpeg; any case).
pub(crate) fn is_image_file(path: &Path) -> bool {
    path.is_file()
        && path.extension().and_then(|e| e.to_str()).is_some_and(|e| {
            ["png", "jpg", "jpeg"]
                .iter()
                .any(|x| e.eq_ignore_ascii_case(x))
        })
}

/// The files in `dir` accepted by `keep`, sorted by file name.
pub(crate) fn list_files(dir: &Path, keep: impl Fn(&Path) -> bool) -> Result<Vec<PathBuf>> {
    let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut out = Vec::new();
    for entry in entries {
        let path = entry.map_err(|e| Error::io(dir, e))?.path();
        if keep(&path) {
            out.push(path);
        }
    }
    out.sort_by(|a, b| a.file_name().cmp(&b.file_name()));
    Ok(out)
}

/// The frame timestamps of a layout with an optional `times.txt`: read from it (one per image) or
/// uniform at `rate_hz`.
pub(crate) fn timestamps_for(
    times_path: &Path,
    n_images: usize,
    rate_hz: f64,
) -> Result<Vec<Timestamp>> {
    if times_path.is_file() {
        let times = read_times_file(times_path)?;
        if times.len() != n_images {
            return Err(Error::parse(
                times_path,
                0,
                format!(
                    "{} timestamps for {n_images} images (one line per image)",
                    times.len()
                ),
            ));
        }
        Ok(times)
    } else {
        uniform_timestamps(n_images, rate_hz)
    }
}

/// Opens a folder of images (layout in the module docs).
pub fn open_folder(dir: &Path, options: &FolderOptions) -> Result<FileSequence> {
    let calibration = Calibration::read(&dir.join(INTRINSICS_FILE))?;
    let paths = list_files(dir, is_image_file)?;
    if paths.is_empty() {
        return Err(Error::invalid(
            "image folder",
            format!("{} holds no .png/.jpg/.jpeg images", dir.display()),
        ));
    }
    let times = timestamps_for(&dir.join("times.txt"), paths.len(), options.rate_hz)?;
    FileSequence::from_ordered_files(
        format!("image folder {}", dir.display()),
        calibration,
        paths,
        times,
        None,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Sequence;
    use image::{Rgb, RgbImage};

    fn setup(dir: &Path, names: &[&str]) {
        std::fs::write(
            dir.join(INTRINSICS_FILE),
            "100 100 3.5 2.5 8 6 0.1 0 0 0 0\n",
        )
        .unwrap();
        for (i, n) in names.iter().enumerate() {
            RgbImage::from_pixel(8, 6, Rgb([i as u8, 0, 0]))
                .save(dir.join(n))
                .unwrap();
        }
    }

    #[test]
    fn sorted_by_name_with_uniform_or_file_times() {
        let dir = tempfile::tempdir().unwrap();
        setup(dir.path(), &["b_001.png", "a_002.JPG", "b_000.jpeg"]);
        std::fs::write(dir.path().join("notes.md"), "not an image").unwrap();
        std::fs::create_dir(dir.path().join("sub.png")).unwrap();
        let seq = open_folder(dir.path(), &FolderOptions { rate_hz: 20.0 }).unwrap();
        assert_eq!(seq.len(), 3);
        let names: Vec<String> = seq
            .frames()
            .iter()
            .map(|f| f.path.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, vec!["a_002.JPG", "b_000.jpeg", "b_001.png"]);
        let times: Vec<i64> = seq.infos().unwrap().iter().map(|f| f.timestamp.0).collect();
        assert_eq!(times, vec![0, 50_000_000, 100_000_000]);
        assert!(!seq.has_ground_truth());
        assert_eq!(
            seq.calibration().distortion.map(|d| d.to_opencv()),
            Some([0.1, 0.0, 0.0, 0.0, 0.0])
        );
        // The PNG is lossless: its red channel is its creation index (0 for b_001.png).
        assert_eq!(seq.frame(2).unwrap().image.get_pixel(1, 1).0, [0, 0, 0]);
        assert_eq!(seq.frame(0).unwrap().image.dimensions(), (8, 6));

        std::fs::write(dir.path().join("times.txt"), "10\n10.5\n12\n").unwrap();
        let seq = open_folder(dir.path(), &FolderOptions::default()).unwrap();
        assert_eq!(seq.info(2).unwrap().timestamp, Timestamp(12_000_000_000));
        std::fs::write(dir.path().join("times.txt"), "10\n10.5\n").unwrap();
        let e = open_folder(dir.path(), &FolderOptions::default())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("times.txt") && e.contains("2 timestamps for 3 images"),
            "{e}"
        );
    }

    #[test]
    fn errors() {
        let dir = tempfile::tempdir().unwrap();
        // No intrinsics.txt.
        let e = open_folder(dir.path(), &FolderOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("intrinsics.txt"), "{e}");
        // No images.
        setup(dir.path(), &[]);
        assert!(open_folder(dir.path(), &FolderOptions::default()).is_err());
        // A differently sized image is named when decoded.
        setup(dir.path(), &["0.png", "1.png"]);
        RgbImage::new(9, 6).save(dir.path().join("2.png")).unwrap();
        let seq = open_folder(dir.path(), &FolderOptions::default()).unwrap();
        assert!(seq.frame(1).is_ok());
        let e = seq.frame(2).unwrap_err().to_string();
        assert!(e.contains("2.png") && e.contains("9x6"), "{e}");
        // Bad rate.
        assert!(open_folder(dir.path(), &FolderOptions { rate_hz: 0.0 }).is_err());
    }
}
