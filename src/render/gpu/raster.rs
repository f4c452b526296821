//! [`GpuRasterizer`]: the [`Rasterizer`] trait on a wgpu device, matching the CPU reference
//! ([`crate::render::cpu::CpuRasterizer`]) within `f32` rounding.
//!
//! # A forward
//! 1. `project` (one thread per Gaussian): splat parameters, tile rectangle, tile count;
//!    [`PrefixSum`] of the counts gives each Gaussian's first key slot; `finalize` writes the
//!    number of intersections, the one value read back before the outputs (it sizes the keys).
//! 2. `emit` writes one (depth bits, slot) pair per Gaussian-tile intersection; a stable
//!    [`RadixSort`] on 32 bits orders them by depth, `tile_keys` swaps each key for its slot's
//!    tile id and a second stable sort on `ceil(log2(tiles))` bits orders them by tile: the total
//!    order (tile, depth, index) of the CPU rasterizer, without 64-bit keys.
//! 3. `tile_ranges` finds each tile's range; `rasterize` composites one tile per workgroup.
//! 4. Colour, depth, opacity, radii and touch counts are read back.
//!
//! # A backward
//! `rasterize_backward` (one tile per workgroup, reverse order) reduces each entry's
//! screen-space gradient over the tile's pixels in workgroup memory, then either stores it at
//! the entry's slot (deterministic: no atomics, bit-for-bit repeatable) or adds it to the
//! Gaussian's accumulators with a compare-and-swap loop (fast: memory per Gaussian, not per
//! intersection). `project_backward` chains each Gaussian's sum to its parameters and twist
//! partials; `reduce` sums the twist and background partials in a fixed order, so a pose-only
//! request reads back 9 floats. [`GradientRequest::PoseNormalEquations`] adds `twist_rows`
//! (per Gaussian, `d(u, v, A, B, C, z)/dtau`) and `normal_equations` (per tile, the forward-mode
//! twist Jacobian of every pixel and `sum w J J^T`), reduced to the 21 unique entries of
//! `J^T W J` on the GPU.
//!
//! # Residency
//! The map's parameters live in a GPU buffer between calls. By default ([`MapResidency::Upload`])
//! every forward uploads the whole map (always correct). With [`MapResidency::Explicit`] the
//! caller uploads changes itself ([`GpuRasterizer::upload_map`],
//! [`GpuRasterizer::update_gaussians`]) and a forward renders the resident copy (the map passed
//! must have its length). Every buffer is kept and grows geometrically within the adapter's
//! binding limit (`raster_buffers`); bind groups are rebuilt only when a buffer was reallocated.
//!
//! # Where the parts live
//! This file holds the rasterizer's state, its public API and the [`Rasterizer`] impl (inputs
//! are validated by the trait's provided methods); the forward is in `forward`, the backward in
//! `backward` and `reduce`, the stages and their binding tables in `pipelines`.
//!
//! # Profiling
//! [`GpuRasterizer::set_gpu_profiling`] (devices with timestamp queries) gives every stage its
//! own timed compute pass and reads the timestamps back at the end of each forward and
//! backward ([`GpuRasterizer::last_gpu_timings`], see [`super::timing`]). Off, the passes are
//! exactly the untimed ones above.

use std::ops::Range;

use super::buffers::Readback;
use super::forward::{ForwardState, TIMED_PASSES};
use super::frame::{PARAM_FLOATS, pack_params};
use super::kernel::BindGroupCache;
use super::pipelines::{FRAME_BYTES, REDUCE_PARAMS_BYTES, RasterPipelines};
use super::raster_buffers::{RasterBuffers, bytes};
use super::timing::{GpuCall, GpuStageTimings, GpuTimer};
use super::{GpuContext, PrefixSum, RadixSort};
use crate::error::{Error, Result};
use crate::gaussians::GaussianMap;
use crate::render::{
    Camera, GradientRequest, Gradients, OutputGradients, Rasterizer, RenderOptions, RenderOutput,
    RenderStats, no_forward_error, validate_map,
};

/// Workgroup memory the backward and normal-equation stages declare (~27.4 KiB: a 256-entry
/// batch of splats, the 10 x 256 reduction scratch, the compaction scan), rounded up to what
/// adapters report (every desktop and Apple GPU offers at least 32 KiB).
const REQUIRED_WORKGROUP_BYTES: u32 = 32 * 1024;

/// Storage buffers the backward stage binds (WebGPU guarantees 8; Vulkan, Metal and DX12
/// adapters offer far more, and `GpuContext::new` requests the adapter's limits).
const REQUIRED_STORAGE_BINDINGS: u32 = 10;

/// How the map's parameters reach the GPU.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum MapResidency {
    /// Every forward uploads the whole map.
    #[default]
    Upload,
    /// The caller uploads changes ([`GpuRasterizer::upload_map`],
    /// [`GpuRasterizer::update_gaussians`]); a forward renders the resident copy.
    Explicit,
}

/// Options of a [`GpuRasterizer`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GpuRasterOptions {
    /// Fixed-order reductions and no float atomics: gradients repeat bit for bit on one
    /// adapter. Costs 40 bytes of GPU memory per Gaussian-tile intersection.
    pub deterministic: bool,
    /// How the map reaches the GPU.
    pub residency: MapResidency,
    /// The fast backward adds with `atomic<f32>` where the adapter has it (else, or when this
    /// is set, with a compare-and-swap loop on the bits).
    pub force_cas_atomics: bool,
}

/// Reusable host memory (no allocation in the steady state).
#[derive(Default)]
pub(super) struct HostScratch {
    pub params: Vec<f32>,
    pub planes: Vec<f32>,
    pub upstream: Vec<f32>,
    pub weights: Vec<f32>,
    pub grads: Vec<f32>,
    pub reduce_bytes: Vec<u8>,
}

/// The cached bind groups of every stage (rebuilt only when a buffer they bind was
/// reallocated).
#[derive(Default)]
pub(super) struct StageCaches {
    pub project: BindGroupCache,
    pub emit: BindGroupCache,
    pub ranges: BindGroupCache,
    pub raster: BindGroupCache,
    pub backward: BindGroupCache,
    pub project_backward: BindGroupCache,
    pub normal_equations: BindGroupCache,
    pub reduce: BindGroupCache,
}

/// The GPU rasterizer. One per thread (like every [`Rasterizer`]); the [`GpuContext`] it runs on
/// may be shared.
///
/// Its forward lives in `forward.rs`, its backward in `backward.rs` and `reduce.rs`; the fields
/// are visible to those sibling modules.
pub struct GpuRasterizer {
    pub(super) ctx: GpuContext,
    pub(super) options: GpuRasterOptions,
    pub(super) pipes: RasterPipelines,
    pub(super) bufs: RasterBuffers,
    pub(super) scan: PrefixSum,
    pub(super) sort: RadixSort,
    pub(super) readback: Readback,
    pub(super) reduce_slot: u64,
    /// Gaussians in the resident parameter buffer (`None`: nothing uploaded yet).
    resident: Option<usize>,
    pub(super) state: Option<ForwardState>,
    pub(super) stats: RenderStats,
    pub(super) host: HostScratch,
    pub(super) caches: StageCaches,
    /// Timestamp queries, once profiling was first switched on.
    pub(super) timer: Option<GpuTimer>,
    /// Calls, seconds and tile intersections (pair counts are not measured on the GPU).
    counters: crate::render::RenderCounters,
}

impl std::fmt::Debug for GpuRasterizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuRasterizer")
            .field("adapter", &self.ctx.capabilities().adapter_name)
            .field("options", &self.options)
            .field("resident", &self.resident)
            .finish_non_exhaustive()
    }
}

impl GpuRasterizer {
    /// Compiles the pipelines on `ctx` and allocates minimal buffers (they grow on the first
    /// frames).
    pub fn new(ctx: &GpuContext, options: GpuRasterOptions) -> Result<Self> {
        let caps = ctx.capabilities();
        if caps.max_workgroup_storage_bytes < REQUIRED_WORKGROUP_BYTES {
            return Err(Error::Unsupported(format!(
                "GPU rasterizer on '{}': {} bytes of workgroup memory, the backward needs {}",
                caps.adapter_name, caps.max_workgroup_storage_bytes, REQUIRED_WORKGROUP_BYTES
            )));
        }
        let storage_bindings = ctx.device().limits().max_storage_buffers_per_shader_stage;
        if storage_bindings < REQUIRED_STORAGE_BINDINGS {
            return Err(Error::Unsupported(format!(
                "GPU rasterizer on '{}': {storage_bindings} storage buffers per shader stage, the \
                 backward binds {REQUIRED_STORAGE_BINDINGS}",
                caps.adapter_name
            )));
        }
        let reduce_slot = super::kernel::uniform_slot_size(ctx, REDUCE_PARAMS_BYTES);
        Ok(GpuRasterizer {
            pipes: RasterPipelines::new(ctx, caps.float32_atomics && !options.force_cas_atomics)?,
            bufs: RasterBuffers::new(ctx, FRAME_BYTES, reduce_slot)?,
            scan: PrefixSum::new(ctx)?,
            sort: RadixSort::new(ctx)?,
            readback: Readback::new(ctx)?,
            reduce_slot,
            ctx: ctx.clone(),
            options,
            resident: None,
            state: None,
            stats: RenderStats::default(),
            host: HostScratch::default(),
            caches: StageCaches::default(),
            timer: None,
            counters: crate::render::RenderCounters::calls_only(),
        })
    }

    /// The device this rasterizer runs on.
    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    /// How many times the rasterizer's own GPU buffers were reallocated so far (they only grow:
    /// in the steady state this stays constant).
    pub fn buffer_reallocations(&self) -> u64 {
        self.bufs.all().iter().map(|b| b.generation()).sum()
    }

    /// Bytes of GPU memory the rasterizer's own buffers hold.
    pub fn gpu_bytes(&self) -> u64 {
        self.bufs.all().iter().map(|b| b.capacity()).sum()
    }

    /// Whether the fast backward uses native `atomic<f32>` adds.
    pub fn native_float_atomics(&self) -> bool {
        self.ctx.capabilities().float32_atomics && !self.options.force_cas_atomics
    }

    /// The options it was created with.
    pub fn options(&self) -> GpuRasterOptions {
        self.options
    }

    /// Switches how the map reaches the GPU (see [`MapResidency`]).
    pub fn set_residency(&mut self, residency: MapResidency) {
        self.options.residency = residency;
    }

    /// Switches GPU-side stage timing on or off. When on, every compute pass of a forward and a
    /// backward writes timestamps (work that shares one pass when off gets one pass per stage)
    /// and the call reads them back once at its end: [`GpuRasterizer::last_gpu_timings`].
    /// Outputs are unchanged. The query set is created at the first switch-on and kept.
    ///
    /// `Error::Unsupported` when the device has no timestamp queries.
    pub fn set_gpu_profiling(&mut self, on: bool) -> Result<()> {
        match &mut self.timer {
            Some(timer) => timer.set_enabled(on),
            None if on => {
                let mut timer = GpuTimer::new(&self.ctx, TIMED_PASSES)?;
                timer.set_enabled(true);
                self.timer = Some(timer);
            }
            None => {}
        }
        Ok(())
    }

    /// Whether GPU stage timing is on.
    pub fn gpu_profiling(&self) -> bool {
        self.timer.as_ref().is_some_and(GpuTimer::enabled)
    }

    /// Device-side stage times of the last forward or backward, when profiling was on for the
    /// whole call and it succeeded (`None` otherwise).
    pub fn last_gpu_timings(&self) -> Option<&GpuStageTimings> {
        self.timer
            .as_ref()
            .filter(|t| t.enabled())
            .and_then(GpuTimer::last)
    }

    /// With profiling on: forgets the last timings and makes room for a call of `passes` passes.
    pub(super) fn begin_timing(&mut self, passes: u32) -> Result<()> {
        match self.timer.as_mut().filter(|t| t.enabled()) {
            Some(timer) => timer.begin_call(&self.ctx, passes),
            None => Ok(()),
        }
    }

    /// With profiling on: reads the call's timestamps back as the last timings.
    pub(super) fn finish_timing(&mut self, call: GpuCall) -> Result<()> {
        match self.timer.as_mut().filter(|t| t.enabled()) {
            Some(timer) => timer.finish_call(&self.ctx, &mut self.readback, call),
            None => Ok(()),
        }
    }

    /// Switches between the deterministic and the fast backward; takes effect at the next
    /// forward.
    pub fn set_deterministic(&mut self, deterministic: bool) {
        self.options.deterministic = deterministic;
        self.state = None;
    }

    /// Uploads the whole map (the resident copy then holds `map.len()` Gaussians).
    pub fn upload_map(&mut self, map: &GaussianMap) -> Result<()> {
        let n = validate_map(map)?;
        self.upload_validated(map, n)
    }

    /// [`GpuRasterizer::upload_map`] of a map whose storage holds `n` Gaussians (validated).
    fn upload_validated(&mut self, map: &GaussianMap, n: usize) -> Result<()> {
        pack_params(map, 0..n, &mut self.host.params);
        self.bufs.params.write(&self.ctx, &self.host.params)?;
        self.resident = Some(n);
        self.state = None;
        Ok(())
    }

    /// Uploads Gaussians `range` of `map` into the resident copy, which then holds `map.len()`
    /// Gaussians. Gaussians outside `range` must be unchanged since the last upload, so when the
    /// map grew, `range` must cover every new Gaussian; a shorter map keeps the resident prefix
    /// (only valid when the kept Gaussians did not move).
    pub fn update_gaussians(&mut self, map: &GaussianMap, range: Range<usize>) -> Result<()> {
        let n = validate_map(map)?;
        let Some(resident) = self.resident else {
            return Err(Error::InvalidState(
                "update_gaussians before any upload_map".into(),
            ));
        };
        if range.start > range.end || range.end > n {
            return Err(Error::invalid(
                "gaussian update range",
                format!("{range:?} is not within the map's {n} Gaussians"),
            ));
        }
        if n > resident && (range.start > resident || range.end < n) {
            return Err(Error::invalid(
                "gaussian update range",
                format!(
                    "{range:?} does not cover the new Gaussians {resident}..{n} of a grown map"
                ),
            ));
        }
        let stride = (PARAM_FLOATS * 4) as u64;
        let keep = bytes(resident.min(n) as u64, stride);
        self.bufs
            .params
            .reserve_preserving(&self.ctx, bytes(n as u64, stride).max(4), keep)?;
        pack_params(map, range.clone(), &mut self.host.params);
        if !self.host.params.is_empty() {
            self.ctx.queue().write_buffer(
                self.bufs.params.buffer(),
                bytes(range.start as u64, stride),
                bytemuck::cast_slice(&self.host.params),
            );
        }
        self.resident = Some(n);
        self.state = None;
        Ok(())
    }
}

impl Rasterizer for GpuRasterizer {
    fn name(&self) -> &'static str {
        "wgpu"
    }

    fn discard_forward(&mut self) {
        self.state = None;
    }

    fn forward_image_size(&self) -> Option<(usize, usize)> {
        self.state.map(|st| (st.width, st.height))
    }

    fn forward_validated(
        &mut self,
        map: &GaussianMap,
        n: usize,
        camera: &Camera,
        options: &RenderOptions,
        out: &mut RenderOutput,
    ) -> Result<()> {
        match self.options.residency {
            MapResidency::Upload => self.upload_validated(map, n)?,
            MapResidency::Explicit => {
                if self.resident != Some(n) {
                    return Err(Error::InvalidState(format!(
                        "GPU rasterizer holds {:?} resident Gaussians but the map has {n}: \
                         upload changes first",
                        self.resident
                    )));
                }
            }
        }
        let started = std::time::Instant::now();
        self.run_forward(camera, options, n as u32, out)?;
        self.counters.record_forward(
            started.elapsed().as_secs_f64(),
            None,
            Some(out.stats.intersections as u64),
        );
        Ok(())
    }

    fn kernel(&self) -> &'static str {
        "wgsl"
    }

    fn counters(&self) -> Option<crate::render::RenderCounters> {
        Some(self.counters)
    }

    fn backward_validated(
        &mut self,
        upstream: &OutputGradients<'_>,
        request: GradientRequest<'_>,
        out: &mut Gradients,
    ) -> Result<()> {
        let Some(st) = self.state else {
            return Err(no_forward_error());
        };
        let started = std::time::Instant::now();
        match request {
            GradientRequest::Pose => self.run_backward(st, upstream, false, None, out),
            GradientRequest::All => self.run_backward(st, upstream, true, None, out),
            GradientRequest::PoseNormalEquations(weights) => {
                self.run_backward(st, upstream, false, Some(&weights), out)
            }
        }?;
        self.counters
            .record_backward(started.elapsed().as_secs_f64(), None);
        Ok(())
    }
}
