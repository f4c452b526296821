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
//! 3. [`render`]: the [`render::Rasterizer`] trait, its CPU reference and its wgpu backend.
//! 4. [`pointmap`], 5. `tracking` / `mapping`, 6. [`system`]: the SLAM pipeline.
//! 7. Shells: `ffi` (C ABI), `ipc` (daemon), the CLI; [`dataset`] and [`eval`] serve the CLI and tests.
//!
//! ## Public API
//! What a Rust user names: [`system::Slam`] with [`system::SlamConfig`] and what it reports;
//! [`dataset`] (sequences and their readers), [`eval`] (trajectory I/O, ATE/RPE, PSNR/SSIM, LPIPS)
//! and [`experiment`] (a sequence run and scored, as the CLI does); the map
//! ([`gaussians::GaussianMap`], PLY I/O, [`gaussians::SceneScale`], [`gaussians::MapBudget`]); the
//! rasterizers ([`render`]); the geometry types ([`geometry`]); the image types a caller passes
//! ([`imgproc`]); [`pointmap`] sources; `ipc` for the daemon and its clients; [`Timestamp`],
//! [`Error`] and [`Result`]. Each item has one public path. Tracking, mapping and optimisation
//! are internal (`pub(crate)`). `public-api.txt` lists every public item; a test fails when the
//! surface changes without it (`scripts/public_api` rewrites it).
//!
//! Conventions (poses `T_cw`, left updates, `tau = [rho; theta]`, quaternions w x y z) are written
//! once, in [`geometry`].

#![warn(missing_docs)]

#[doc(hidden)]
pub mod bench_api;
pub mod dataset;
mod error;
pub mod eval;
pub mod experiment;
pub(crate) mod exposure;
// The C ABI: its `#[no_mangle]` functions are what the cdylib exports (`include/opengs_slam.h`);
// Rust users have `system::Slam`. Public, but hidden from the docs, for the crate's own FFI tests.
#[doc(hidden)]
pub mod ffi;
pub mod gaussians;
pub mod geometry;
pub mod imgproc;
#[cfg(feature = "ipc")]
pub mod ipc;
pub(crate) mod mapping;
#[cfg(feature = "onnx")]
pub(crate) mod onnx;
pub(crate) mod optim;
pub mod pointmap;
pub mod render;
pub(crate) mod rng;
pub mod system;
mod time;
pub(crate) mod tracking;

pub use error::{Error, Result};
pub use time::Timestamp;
