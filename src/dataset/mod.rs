//! Datasets: recorded image sequences for the CLI, the tests and library users.
//!
//! Every reader returns a [`FileSequence`], which implements the [`Sequence`] trait: frames (raw
//! 8-bit RGB image, [`crate::Timestamp`], original frame index), one [`Calibration`] (intrinsics
//! at native resolution plus an optional [`crate::geometry::RadialTangential`] lens model;
//! undistortion happens once, when a frame is prepared, not here), and optional ground truth as
//! `T_cw` of the camera whose images are read. Images are listed up front and decoded on access.
//!
//! A [`FrameList`] replays only some frames, re-timestamped uniformly (`frame_list`).
//!
//! Readers: `kitti` (KITTI odometry), `tum` (TUM RGB-D), `waymo` (OpenGS-SLAM's Waymo
//! segments), `folder` (images + `intrinsics.txt`); [`open_sequence`] picks one, detecting the
//! layout when asked (`open` lists the rules).
//!
//! All text formats share one set of rules (1-based line numbers in errors, `#` comments, blank
//! lines ignored, finite numbers only); every parse error names the file and line.

pub(crate) mod calibration;
pub(crate) mod folder;
pub(crate) mod frame_list;
pub(crate) mod kitti;
pub(crate) mod open;
pub(crate) mod plane_drive;
pub(crate) mod sequence;
pub mod synthetic;
mod text;
pub(crate) mod times;
pub(crate) mod tum;
pub(crate) mod waymo;

pub use calibration::{Calibration, INTRINSICS_FILE};
pub use folder::{FolderOptions, open_folder};
pub use frame_list::{FrameList, Replay, median_frame_interval_ns};
pub use kitti::{KittiCamera, open_kitti};
pub use open::{DatasetFormat, OpenOptions, detect_format, open_sequence, open_sequence_with};
pub use plane_drive::{PlaneDrive, PlaneDriveConfig};
pub use sequence::{DatasetFrame, FileFrame, FileSequence, FrameInfo, Sequence};
pub use tum::{TumOptions, open_tum};
pub use waymo::{WaymoAxes, WaymoOptions, open_waymo};
