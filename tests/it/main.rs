//! The integration tests: one binary (every extra test binary would link wgpu, ort and iceoryx2
//! again). Tests that need `../shared` data, lavapipe or ONNX Runtime go through [`prereq`].

mod dataset;
mod eval;
mod pointmap;
mod prereq;
mod twoview;

#[cfg(all(feature = "ipc", feature = "cli"))]
mod daemon;
#[cfg(feature = "gpu")]
mod gpu_sort;
