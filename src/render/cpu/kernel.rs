//! Which compiled form of the compositing loops (one tile's forward and backward,
//! `forward::composite_tile` and `backward::backward_tile`) runs.
//!
//! The loops are written branch-free so that the compiler vectorises them (see `forward`,
//! `backward`). Built for the x86-64 baseline they get SSE2 only, 4 `f32` lanes; compiled a
//! second time with AVX2 (and FMA enabled) they get 8. The choice is made at run time from the
//! CPU's features, so one binary runs everywhere.
//!
//! Why the two kernels give the same bits: Rust never contracts `a * b + c` into a fused
//! multiply-add and never reassociates floating-point sums (there are no fast-math flags), so
//! enabling FMA changes no instruction's result, and wider vectors only run more pixels at once
//! through the same per-lane operations in the same order (the backward's lane sums have a fixed
//! `LANES` layout). A test compares both kernels bit for bit. aarch64 (Jetson) always runs the
//! portable kernel, which the compiler vectorises with NEON, part of that target's baseline.
//!
//! `OGS_CPU_KERNEL=portable` in the environment forces the portable kernel (for comparisons, or
//! to rule the dispatch out); `metrics.json` names the kernel a run used.

use std::sync::OnceLock;
use std::sync::atomic::AtomicU32;

use super::backward::{PixelInputs, backward_tile};
use super::binning::TileWork;
use super::composite::RasterParams;
use super::float::Float;
use super::forward::composite_tile;
use super::projection::CameraF;
use crate::error::{Error, Result};

/// The environment variable that forces the portable kernel.
pub(crate) const KERNEL_ENV: &str = "OGS_CPU_KERNEL";

/// A compiled form of the compositing loops.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CpuKernel {
    /// The target's baseline instructions (SSE2 on x86-64, NEON on aarch64).
    Portable,
    /// The same loops compiled with AVX2 and FMA enabled (x86-64 CPUs that have both).
    Avx2Fma,
}

impl Default for CpuKernel {
    /// [`CpuKernel::detect`].
    fn default() -> Self {
        Self::detect()
    }
}

impl CpuKernel {
    /// The fastest kernel this CPU runs, unless `OGS_CPU_KERNEL=portable` (read once per
    /// process; any other value but `auto` is warned about and ignored).
    pub fn detect() -> Self {
        static CHOICE: OnceLock<CpuKernel> = OnceLock::new();
        *CHOICE.get_or_init(|| {
            match std::env::var(KERNEL_ENV).as_deref() {
                Ok("portable") => return Self::Portable,
                Ok("auto") | Err(_) => {}
                Ok(other) => tracing::warn!(
                    value = other,
                    "{KERNEL_ENV} is neither `portable` nor `auto`; detecting the kernel"
                ),
            }
            if Self::Avx2Fma.is_supported() {
                Self::Avx2Fma
            } else {
                Self::Portable
            }
        })
    }

    /// Whether this CPU can run the kernel.
    pub fn is_supported(self) -> bool {
        match self {
            Self::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Self::Avx2Fma => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(not(target_arch = "x86_64"))]
            Self::Avx2Fma => false,
        }
    }

    /// The kernel if this CPU runs it, else an error naming what is missing.
    pub fn checked(self) -> Result<Self> {
        if self.is_supported() {
            Ok(self)
        } else {
            Err(Error::invalid(
                "cpu kernel",
                format!("{} needs a CPU with AVX2 and FMA", self.name()),
            ))
        }
    }

    /// The name `metrics.json` records.
    pub fn name(self) -> &'static str {
        match self {
            Self::Portable => "portable",
            Self::Avx2Fma => "avx2_fma",
        }
    }

    /// [`composite_tile`] with this kernel.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    pub(crate) fn composite_tile<F: Float>(
        self,
        work: &mut TileWork<F>,
        keys: &[u64],
        row: usize,
        tx: usize,
        cam: &CameraF<F>,
        raster: &[RasterParams<F>],
        touched: &[AtomicU32],
    ) {
        match self {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: an `Avx2Fma` value only reaches here after `is_supported` saw AVX2 and FMA
            // on this CPU (`detect` and `checked` are the only ways to choose it for an engine).
            Self::Avx2Fma => unsafe {
                avx2::composite_tile(work, keys, row, tx, cam, raster, touched)
            },
            _ => composite_tile(work, keys, row, tx, cam, raster, touched),
        }
    }

    /// [`backward_tile`] with this kernel.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    pub(crate) fn backward_tile<F: Float>(
        self,
        work: &mut TileWork<F>,
        keys: &[u64],
        row: usize,
        tx: usize,
        cam: &CameraF<F>,
        raster: &[RasterParams<F>],
        background: [F; 3],
        input: &PixelInputs<'_, F>,
    ) {
        match self {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as in `composite_tile`: the CPU has AVX2 and FMA.
            Self::Avx2Fma => unsafe {
                avx2::backward_tile(work, keys, row, tx, cam, raster, background, input)
            },
            _ => backward_tile(work, keys, row, tx, cam, raster, background, input),
        }
    }
}

/// The loops compiled with AVX2 and FMA: `composite_tile` and `backward_tile` are
/// `#[inline(always)]`, so their bodies (and the row loops they inline) are generated here
/// under these features.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::*;

    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) fn composite_tile<F: Float>(
        work: &mut TileWork<F>,
        keys: &[u64],
        row: usize,
        tx: usize,
        cam: &CameraF<F>,
        raster: &[RasterParams<F>],
        touched: &[AtomicU32],
    ) {
        super::composite_tile(work, keys, row, tx, cam, raster, touched)
    }

    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) fn backward_tile<F: Float>(
        work: &mut TileWork<F>,
        keys: &[u64],
        row: usize,
        tx: usize,
        cam: &CameraF<F>,
        raster: &[RasterParams<F>],
        background: [F; 3],
        input: &PixelInputs<'_, F>,
    ) {
        super::backward_tile(work, keys, row, tx, cam, raster, background, input)
    }
}
