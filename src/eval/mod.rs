//! Evaluation: trajectory I/O (TUM, KITTI), trajectory metrics (ATE, RPE) and rendering metrics
//! (PSNR, SSIM; LPIPS through ONNX Runtime with the feature `onnx`), computed as the reference
//! tools do (evo for trajectories, the 3DGS papers' evaluation code for images) so that our figures
//! compare with published ones.
//!
//! Typical use: read both trajectories, then [`ate::ate`] with [`ate::AteOptions`] (timestamp
//! association within 0.01 s and Sim(3) alignment by default, evo's `evo_ape tum GT EST -as`).

pub mod association;
pub mod ate;
pub mod image_metrics;
#[cfg(feature = "onnx")]
pub mod lpips;
pub mod rpe;
pub mod stats;
pub mod trajectory;

pub use association::{Association, MatchedPair, associate};
pub use ate::{AlignMode, AteOptions, AteResult, ate};
pub use image_metrics::{PsnrOptions, psnr};
pub use rpe::{RpeDelta, RpeOptions, RpeResult, RpeScale, rpe};
pub use stats::ErrorStats;
pub use trajectory::{Trajectory, read_kitti, read_tum, write_kitti, write_tum};
