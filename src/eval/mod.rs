//! Evaluation: trajectory I/O (TUM, KITTI), trajectory metrics (ATE, RPE) and rendering metrics
//! (PSNR, SSIM; LPIPS through ONNX Runtime with the feature `onnx`), computed as the reference
//! tools do (evo for trajectories, the 3DGS papers' evaluation code for images) so that our figures
//! compare with published ones.
//!
//! Typical use: read both trajectories, then [`ate::ate`] with [`ate::AteOptions`] (timestamp
//! association within 0.01 s and Sim(3) alignment by default, evo's `evo_ape tum GT EST -as`).

pub(crate) mod association;
pub(crate) mod ate;
pub(crate) mod image_metrics;
#[cfg(feature = "onnx")]
pub(crate) mod lpips;
pub(crate) mod pose_alignment;
pub(crate) mod rpe;
pub(crate) mod stats;
pub(crate) mod trajectory;

pub use association::{Association, MatchedPair, associate};
pub use ate::{AlignMode, AteOptions, AteResult, ate};
pub use image_metrics::{PsnrOptions, psnr, ssim};
#[cfg(feature = "onnx")]
pub use lpips::Lpips;
pub use rpe::{RpeDelta, RpeOptions, RpePair, RpeResult, RpeScale, SEGMENT_LENGTHS_M, rpe};
pub use stats::ErrorStats;
pub use trajectory::{
    Trajectory, parse_kitti, parse_tum, read_kitti, read_tum, write_kitti, write_tum,
};
