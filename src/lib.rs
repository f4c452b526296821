//! # opengs-slam
//!
//! RGB-only 3D Gaussian Splatting SLAM for unbounded outdoor scenes (OpenGS-SLAM, Yu, Cheng et al.,
//! ICRA 2025), as a Rust library with a stable C ABI.
//!
//! ## Data flow
//! ```text
//! dataset / camera ──u8 image + Timestamp──▶ frame preparation (imgproc: f32 planar RGB, undistort,
//!     pyramid, masks) ──▶ tracking (pointmap correspondences → PnP prior in map scale →
//!     photometric refinement through render's se(3) gradients) ──keyframe──▶ mapping (insertion,
//!     local-window BA on gaussians + poses, budget) ──map snapshot──▶ tracking / API / export
//! ```
//!
//! ## Layers (a lower layer never imports a higher one)
//! 1. [`geometry`] (Lie groups, cameras, alignment) and [`imgproc`] (planar images, SSIM): pure maths.
//! 2. [`gaussians`] (the map, its budget and PLY I/O) and `optim` (Adam, schedules).
//! 3. `render`: the `Rasterizer` trait, its CPU reference and its wgpu backend.
//! 4. `pointmap`, 5. `tracking` / `mapping`, 6. `system`: the SLAM pipeline.
//! 7. Shells: `ffi` (C ABI), `ipc` (daemon), the CLI; [`dataset`] and [`eval`] serve the CLI and tests.
//!
//! Conventions (poses `T_cw`, left updates, `tau = [rho; theta]`, quaternions w x y z) are written
//! once, in [`geometry`].

pub mod dataset;
pub mod error;
pub mod eval;
pub mod experiment;
pub mod exposure;
pub mod ffi;
pub mod gaussians;
pub mod geometry;
pub mod imgproc;
#[cfg(feature = "ipc")]
pub mod ipc;
pub mod mapping;
#[cfg(feature = "onnx")]
pub(crate) mod onnx;
pub mod optim;
pub mod pointmap;
pub mod render;
pub(crate) mod rng;
pub mod system;
pub mod time;
pub mod tracking;

pub use error::{Error, Result};
pub use time::Timestamp;
