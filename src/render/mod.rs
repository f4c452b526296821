//! Rendering of the Gaussian map: the `Rasterizer` trait, its CPU reference and its wgpu backend.

#[cfg(feature = "gpu")]
pub mod gpu;
