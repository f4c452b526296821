//! Opening a sequence by path: format selection and auto-detection.
//!
//! # Detection rules (first match wins)
//! 1. **KITTI**: the folder has `calib.txt`, `times.txt` and at least one `image_0`..`image_3`
//!    folder (it is a `sequences/XX` folder).
//! 2. **TUM**: the folder has `rgb.txt`.
//! 3. **Waymo**: the folder has an `rgb/` folder and `calib.toml`.
//! 4. **Folder**: the folder has `intrinsics.txt`.
//!
//! Anything else is an error that lists these rules. For KITTI without an explicit camera,
//! `image_2` (colour, what an RGB SLAM is built for) is read when present, else the first of
//! `image_0`, `image_1`, `image_3` that exists.

use std::path::Path;

use super::folder::{FolderOptions, open_folder};
use super::kitti::{KittiCamera, open_kitti};
use super::sequence::FileSequence;
use super::tum::{TumOptions, open_tum};
use super::waymo::{WaymoOptions, open_waymo};
use crate::error::{Error, Result};

/// The dataset layouts this module reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DatasetFormat {
    /// KITTI odometry sequence folder (`super::kitti`).
    Kitti,
    /// TUM RGB-D sequence folder (`super::tum`).
    Tum,
    /// Waymo segment in OpenGS-SLAM's layout (`super::waymo`).
    Waymo,
    /// A folder of images plus `intrinsics.txt` (`super::folder`).
    Folder,
}

impl DatasetFormat {
    /// The lower-case name (`kitti`, `tum`, `waymo`, `folder`), as accepted by `from_str`.
    pub fn name(self) -> &'static str {
        match self {
            DatasetFormat::Kitti => "kitti",
            DatasetFormat::Tum => "tum",
            DatasetFormat::Waymo => "waymo",
            DatasetFormat::Folder => "folder",
        }
    }
}

impl std::fmt::Display for DatasetFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for DatasetFormat {
    type Err = Error;

    /// Parses `kitti`, `tum`, `waymo` or `folder` (any case).
    fn from_str(s: &str) -> Result<Self> {
        [
            DatasetFormat::Kitti,
            DatasetFormat::Tum,
            DatasetFormat::Waymo,
            DatasetFormat::Folder,
        ]
        .into_iter()
        .find(|f| f.name().eq_ignore_ascii_case(s))
        .ok_or_else(|| {
            Error::invalid(
                "dataset format",
                format!("'{s}' is not one of kitti, tum, waymo, folder"),
            )
        })
    }
}

/// Options of every reader, for [`open_sequence_with`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct OpenOptions {
    /// KITTI camera; `None` picks one as described in the module docs.
    pub kitti_camera: Option<KittiCamera>,
    /// TUM options (association window).
    pub tum: TumOptions,
    /// Image-folder options (frame rate without `times.txt`).
    pub folder: FolderOptions,
    /// Waymo options (pose axes, frame rate without `times.txt`).
    pub waymo: WaymoOptions,
}

/// Detects the layout of `path` (rules in the module docs).
pub fn detect_format(path: &Path) -> Result<DatasetFormat> {
    if !path.is_dir() {
        return Err(Error::io(
            path,
            std::io::Error::new(
                std::io::ErrorKind::NotFound,
                "not a folder (a dataset is a sequence folder)",
            ),
        ));
    }
    let file = |n: &str| path.join(n).is_file();
    let dir = |n: &str| path.join(n).is_dir();
    if file("calib.txt") && file("times.txt") && (0..4).any(|k| dir(&format!("image_{k}"))) {
        Ok(DatasetFormat::Kitti)
    } else if file("rgb.txt") {
        Ok(DatasetFormat::Tum)
    } else if dir("rgb") && file("calib.toml") {
        Ok(DatasetFormat::Waymo)
    } else if file("intrinsics.txt") {
        Ok(DatasetFormat::Folder)
    } else {
        Err(Error::invalid(
            "dataset",
            format!(
                "cannot tell the layout of {}: expected calib.txt + times.txt + image_k/ (KITTI), \
                 rgb.txt (TUM), rgb/ + calib.toml (Waymo) or intrinsics.txt (image folder)",
                path.display()
            ),
        ))
    }
}

/// The KITTI camera read when none is given: `image_2`, else `image_0`, `image_1`, `image_3`.
fn default_kitti_camera(path: &Path) -> KittiCamera {
    [
        KittiCamera::Colour2,
        KittiCamera::Grey0,
        KittiCamera::Grey1,
        KittiCamera::Colour3,
    ]
    .into_iter()
    .find(|c| path.join(c.folder()).is_dir())
    .unwrap_or(KittiCamera::Colour2)
}

/// Opens the sequence at `path` with default options; `format: None` detects the layout.
pub fn open_sequence(path: &Path, format: Option<DatasetFormat>) -> Result<FileSequence> {
    open_sequence_with(path, format, &OpenOptions::default())
}

/// Opens the sequence at `path` with `options`; `format: None` detects the layout.
pub fn open_sequence_with(
    path: &Path,
    format: Option<DatasetFormat>,
    options: &OpenOptions,
) -> Result<FileSequence> {
    let format = match format {
        Some(f) => f,
        None => detect_format(path)?,
    };
    tracing::debug!("opening {} as {format}", path.display());
    match format {
        DatasetFormat::Kitti => open_kitti(
            path,
            options
                .kitti_camera
                .unwrap_or_else(|| default_kitti_camera(path)),
        ),
        DatasetFormat::Tum => open_tum(path, &options.tum),
        DatasetFormat::Waymo => open_waymo(path, &options.waymo),
        DatasetFormat::Folder => open_folder(path, &options.folder),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn detection_rules_in_order() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path();
        assert!(detect_format(p).is_err());
        assert!(detect_format(&p.join("nope")).is_err());
        std::fs::write(p.join("intrinsics.txt"), "").unwrap();
        assert_eq!(detect_format(p).unwrap(), DatasetFormat::Folder);
        std::fs::create_dir(p.join("rgb")).unwrap();
        assert_eq!(detect_format(p).unwrap(), DatasetFormat::Folder);
        std::fs::write(p.join("calib.toml"), "").unwrap();
        assert_eq!(detect_format(p).unwrap(), DatasetFormat::Waymo);
        std::fs::write(p.join("rgb.txt"), "").unwrap();
        assert_eq!(detect_format(p).unwrap(), DatasetFormat::Tum);
        std::fs::write(p.join("calib.txt"), "").unwrap();
        std::fs::write(p.join("times.txt"), "").unwrap();
        assert_eq!(detect_format(p).unwrap(), DatasetFormat::Tum);
        std::fs::create_dir(p.join("image_3")).unwrap();
        assert_eq!(detect_format(p).unwrap(), DatasetFormat::Kitti);
        assert_eq!(default_kitti_camera(p), KittiCamera::Colour3);
        std::fs::create_dir(p.join("image_0")).unwrap();
        assert_eq!(default_kitti_camera(p), KittiCamera::Grey0);
        std::fs::create_dir(p.join("image_2")).unwrap();
        assert_eq!(default_kitti_camera(p), KittiCamera::Colour2);
    }

    #[test]
    fn format_names() {
        for f in [
            DatasetFormat::Kitti,
            DatasetFormat::Tum,
            DatasetFormat::Waymo,
            DatasetFormat::Folder,
        ] {
            assert_eq!(f.name().parse::<DatasetFormat>().unwrap(), f);
        }
        assert_eq!("TUM".parse::<DatasetFormat>().unwrap(), DatasetFormat::Tum);
        assert!("euroc".parse::<DatasetFormat>().is_err());
    }
}
