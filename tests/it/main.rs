//! The integration tests: one binary (every extra test binary would link wgpu, ort and iceoryx2
//! again). Tests that need `../shared` data, lavapipe or ONNX Runtime go through [`prereq`].

mod dataset;
mod drive_faults;
#[cfg(feature = "onnx")]
mod dust3r;
mod eval;
mod ffi;
mod ffi_promises;
mod frames_csv;
mod fuzz_props;
mod held_out;
mod landmarks;
#[cfg(feature = "onnx")]
mod live;
mod lpips;
mod plane_drive;
mod pointmap;
mod prereq;
mod public_api;
mod soak;
mod stage_timing;
mod system;
mod system_session;
mod tracking;
mod twoview;
#[cfg(feature = "onnx")]
mod xfeat;

#[cfg(all(feature = "ipc", feature = "cli"))]
mod daemon;
#[cfg(all(feature = "ipc", feature = "cli"))]
mod daemon_save;
#[cfg(feature = "gpu")]
mod gpu_raster;
#[cfg(feature = "gpu")]
mod gpu_sort;
