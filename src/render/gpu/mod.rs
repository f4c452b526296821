//! The wgpu foundation of the GPU rasterizer (feature `gpu`).
//!
//! - `backend`: which rasterizer runs (`auto`: a real GPU, else the CPU rasterizer; `gpu`: any wgpu
//!   adapter, lavapipe included; `cpu`), and why, logged and returned.
//! - `context`: the device and queue, the adapter's capability record, and error scopes that turn
//!   wgpu's validation / out-of-memory / internal errors into [`crate::Error::Gpu`] instead of the
//!   default handler's panic.
//! - `buffers`: storage buffers that grow within the adapter's binding limit, and readback.
//! - `raster`: [`GpuRasterizer`], the [`crate::render::Rasterizer`] on the device, with its
//!   stages in `shaders/` (projection, key emission, tile ranges, forward and backward
//!   compositing, projection backward, fixed-order reductions). Its parts mirror `cpu/`:
//!   `forward` and `backward` (the two passes), `reduce` (the twist / background / `J^T W J`
//!   sums), `pipelines` (each stage's binding table, from which both its layout and its bind
//!   groups are made), `raster_buffers` (the persistent buffers, by name) and `frame` (the
//!   uniform and the packed parameters the host writes).
//! - `prefix_sum` and `sort`: an exclusive scan of `u32` and a stable key-value radix sort, both
//!   reduce-then-scan with no forward-progress or subgroup-size assumption (see `shaders/`).
//! - `timing`: opt-in device-side stage times from timestamp queries
//!   ([`GpuRasterizer::set_gpu_profiling`]).
//!
//! Everything here takes a [`GpuContext`]; one context (device + queue) is shared by every GPU
//! object of a process, while the objects themselves (sorters, scans, buffers) belong to one thread.

pub(crate) mod backend;
pub(crate) mod backward;
pub(crate) mod buffers;
pub(crate) mod context;
pub(crate) mod forward;
pub(crate) mod frame;
mod kernel;
mod pipelines;
pub(crate) mod prefix_sum;
pub(crate) mod raster;
pub(crate) mod raster_buffers;
pub(crate) mod reduce;
pub(crate) mod sort;
pub(crate) mod timing;

pub use backend::{BackendChoice, BackendSelection, SelectedBackend, select_backend};
pub use buffers::{GrowableBuffer, Readback, read_buffer};
pub use context::{GpuCapabilities, GpuContext, SubgroupSizes};
pub use prefix_sum::PrefixSum;
pub use raster::{GpuRasterOptions, GpuRasterizer, MapResidency};
pub use sort::RadixSort;
pub use timing::{GpuCall, GpuStageTime, GpuStageTimings, stage};
