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
//! binding limit; bind groups are rebuilt only when a buffer was reallocated.
//!
//! # Profiling
//! [`GpuRasterizer::set_gpu_profiling`] (devices with timestamp queries) gives every stage its
//! own timed compute pass and reads the timestamps back at the end of each forward and
//! backward ([`GpuRasterizer::last_gpu_timings`], see [`super::timing`]). Off, the passes are
//! exactly the untimed ones above.

use std::ops::Range;

use bytemuck::{Pod, Zeroable};

use super::buffers::{GrowableBuffer, Readback};
use super::kernel::{BindGroupCache, dispatch, storage_binding, uniform_slot_binding};
use super::pipelines::{FRAME_BYTES, REDUCE_PARAMS_BYTES, RasterPipelines};
use super::timing::{GpuCall, GpuStageTimings, GpuTimer, StagePasses, stage};
use super::{GpuContext, PrefixSum, RadixSort};
use crate::error::{Error, Result};
use crate::gaussians::GaussianMap;
use crate::imgproc::ImageF32;
use crate::render::{
    Camera, GradientRequest, Gradients, OutputGradients, OutputWeights, Rasterizer, RenderOptions,
    RenderOutput, RenderStats, TILE_SIZE, validate_map,
};

/// Floats per Gaussian in the parameter buffer (4 x vec4).
const PARAM_FLOATS: usize = 16;
/// Floats per Gaussian in the splat buffer (3 x vec4).
const SPLAT_FLOATS: u64 = 12;
/// Floats per Gaussian of the parameter gradients (`project_backward.wgsl`).
const GRAD_FLOATS: usize = 16;
/// Floats of one entry's screen-space gradient.
const SPLAT_GRAD_LEN: u64 = 10;
/// Threads per workgroup of every stage.
const WG: u32 = super::kernel::WORKGROUP_SIZE;
/// Rows one `reduce` workgroup sums (two dispatches cover 4096^2 rows).
const REDUCE_ROWS_PER_GROUP: u32 = 4096;
/// Offsets into the result buffer: twist (6), background (3).
const RESULT_POSE: u32 = 0;
const RESULT_BACKGROUND: u32 = 8;
/// Upper triangle of `J^T W J` (21).
const RESULT_HESSIAN: u32 = 12;
const RESULT_FLOATS: usize = 36;

/// Workgroup memory the backward and normal-equation stages declare (~27.4 KiB: a 256-entry
/// batch of splats, the 10 x 256 reduction scratch, the compaction scan), rounded up to what
/// adapters report (every desktop and Apple GPU offers at least 32 KiB).
const REQUIRED_WORKGROUP_BYTES: u32 = 32 * 1024;

/// Storage buffers the backward stage binds (WebGPU guarantees 8; Vulkan, Metal and DX12
/// adapters offer far more, and `GpuContext::new` requests the adapter's limits).
const REQUIRED_STORAGE_BINDINGS: u32 = 10;

/// Compute passes of a profiled forward (project, prefix sum, keys, sort, keys, sort, ranges,
/// rasterize); a backward runs at most 4. The query set starts with this room.
const TIMED_PASSES: u32 = 8;
/// Compute passes of a profiled backward (backward, projection backward, normal equations,
/// reductions).
const BACKWARD_PASSES: u32 = 4;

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

/// The `Frame` uniform of `common.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
struct Frame {
    r0: [f32; 4],
    r1: [f32; 4],
    r2: [f32; 4],
    intr: [f32; 4],
    lim: [f32; 4],
    bg: [f32; 4],
    size: [u32; 4],
    size2: [u32; 4],
    mode: [u32; 4],
}

/// The `ReduceParams` uniform of `reduce.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
struct ReduceParams {
    rows: u32,
    cols: u32,
    rows_per_group: u32,
    out_offset: u32,
}

/// What a backward needs to know of the latest forward.
#[derive(Debug, Clone, Copy)]
struct ForwardState {
    /// The forward's uniform (the backward rewrites only its `mode`).
    frame: Frame,
    width: usize,
    height: usize,
    n: u32,
    tiles: u32,
    intersections: u32,
}

/// The persistent GPU buffers.
struct Buffers {
    params: GrowableBuffer,
    splats: GrowableBuffer,
    rects: GrowableBuffer,
    counts: GrowableBuffer,
    offsets: GrowableBuffer,
    radii: GrowableBuffer,
    touched: GrowableBuffer,
    stats: GrowableBuffer,
    keys: GrowableBuffer,
    values: GrowableBuffer,
    tile_of_slot: GrowableBuffer,
    gauss_of_slot: GrowableBuffer,
    ranges: GrowableBuffer,
    planes: GrowableBuffer,
    final_t: GrowableBuffer,
    n_contrib: GrowableBuffer,
    upstream: GrowableBuffer,
    entry_grads: GrowableBuffer,
    accum: GrowableBuffer,
    bg_partials: GrowableBuffer,
    grads: GrowableBuffer,
    pose_partials: GrowableBuffer,
    scratch_pose: GrowableBuffer,
    scratch_bg: GrowableBuffer,
    weights: GrowableBuffer,
    twist_rows: GrowableBuffer,
    ne_partials: GrowableBuffer,
    scratch_ne: GrowableBuffer,
    result: GrowableBuffer,
    frame: wgpu::Buffer,
    reduce_params: wgpu::Buffer,
}

impl Buffers {
    /// Every growable buffer.
    fn all(&self) -> [&GrowableBuffer; 29] {
        [
            &self.params,
            &self.splats,
            &self.rects,
            &self.counts,
            &self.offsets,
            &self.radii,
            &self.touched,
            &self.stats,
            &self.keys,
            &self.values,
            &self.tile_of_slot,
            &self.gauss_of_slot,
            &self.ranges,
            &self.planes,
            &self.final_t,
            &self.n_contrib,
            &self.upstream,
            &self.entry_grads,
            &self.accum,
            &self.bg_partials,
            &self.grads,
            &self.pose_partials,
            &self.scratch_pose,
            &self.scratch_bg,
            &self.weights,
            &self.twist_rows,
            &self.ne_partials,
            &self.scratch_ne,
            &self.result,
        ]
    }

    fn new(ctx: &GpuContext, reduce_slot: u64) -> Result<Self> {
        let s = wgpu::BufferUsages::STORAGE;
        let b = |label: &str| GrowableBuffer::new(ctx, label, s, 0);
        let uniform = |label: &str, size: u64| {
            ctx.scoped(&format!("allocating {label}"), || {
                Ok(ctx.device().create_buffer(&wgpu::BufferDescriptor {
                    label: Some(label),
                    size,
                    usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                }))
            })
        };
        Ok(Buffers {
            params: b("raster params")?,
            splats: b("raster splats")?,
            rects: b("raster rects")?,
            counts: b("raster tile counts")?,
            offsets: b("raster slot offsets")?,
            radii: b("raster radii")?,
            touched: b("raster touched")?,
            stats: b("raster stats")?,
            keys: b("raster keys")?,
            values: b("raster values")?,
            tile_of_slot: b("raster tile of slot")?,
            gauss_of_slot: b("raster gaussian of slot")?,
            ranges: b("raster tile ranges")?,
            planes: b("raster output planes")?,
            final_t: b("raster final transmittance")?,
            n_contrib: b("raster last contributor")?,
            upstream: b("raster upstream gradients")?,
            entry_grads: b("raster entry gradients")?,
            accum: b("raster gaussian accumulators")?,
            bg_partials: b("raster background partials")?,
            grads: b("raster parameter gradients")?,
            pose_partials: b("raster twist partials")?,
            scratch_pose: b("raster twist reduction")?,
            scratch_bg: b("raster background reduction")?,
            weights: b("raster normal-equation weights")?,
            twist_rows: b("raster twist rows")?,
            ne_partials: b("raster normal-equation partials")?,
            scratch_ne: b("raster normal-equation reduction")?,
            result: b("raster reduced results")?,
            frame: uniform("raster frame", FRAME_BYTES.max(256))?,
            reduce_params: uniform("raster reduce params", reduce_slot * 4)?,
        })
    }
}

/// Reusable host memory (no allocation in the steady state).
#[derive(Default)]
struct HostScratch {
    params: Vec<f32>,
    planes: Vec<f32>,
    upstream: Vec<f32>,
    weights: Vec<f32>,
    grads: Vec<f32>,
    reduce_bytes: Vec<u8>,
}

/// The GPU rasterizer. One per thread (like every [`Rasterizer`]); the [`GpuContext`] it runs on
/// may be shared.
pub struct GpuRasterizer {
    ctx: GpuContext,
    options: GpuRasterOptions,
    pipes: RasterPipelines,
    bufs: Buffers,
    scan: PrefixSum,
    sort: RadixSort,
    readback: Readback,
    reduce_slot: u64,
    /// Gaussians in the resident parameter buffer (`None`: nothing uploaded yet).
    resident: Option<usize>,
    state: Option<ForwardState>,
    stats: RenderStats,
    host: HostScratch,
    cache_project: BindGroupCache,
    cache_emit: BindGroupCache,
    cache_ranges: BindGroupCache,
    cache_raster: BindGroupCache,
    cache_backward: BindGroupCache,
    cache_project_backward: BindGroupCache,
    cache_normal_equations: BindGroupCache,
    cache_reduce: BindGroupCache,
    /// Timestamp queries, once profiling was first switched on.
    timer: Option<GpuTimer>,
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

/// Packs Gaussians `range` of `map` (lengths validated) as the parameter buffer's layout.
fn pack_params(map: &GaussianMap, range: Range<usize>, out: &mut Vec<f32>) {
    out.clear();
    out.reserve(range.len() * PARAM_FLOATS);
    for i in range {
        let (m, q, s, c) = (
            map.means[i],
            map.rotations[i],
            map.log_scales[i],
            map.colors[i],
        );
        out.extend_from_slice(&[
            m[0],
            m[1],
            m[2],
            map.opacity_logits[i],
            q[0],
            q[1],
            q[2],
            q[3],
            s[0],
            s[1],
            s[2],
            0.0,
            c[0],
            c[1],
            c[2],
            0.0,
        ]);
    }
}

/// The uniform for `camera` and `options` (both validated), in the CPU's rounding: camera
/// values are `f64` rounded once to `f32`, as `cpu::projection::CameraF::new` does.
fn frame_uniform(camera: &Camera, options: &RenderOptions, n: u32, deterministic: bool) -> Frame {
    let k = &camera.intrinsics;
    let r = camera.t_cw.rotation.matrix();
    let t = camera.t_cw.translation;
    let row = |i: usize| {
        [
            r[(i, 0)] as f32,
            r[(i, 1)] as f32,
            r[(i, 2)] as f32,
            t[i] as f32,
        ]
    };
    let (wd, ht) = (f64::from(k.width), f64::from(k.height));
    let (lim, clamp_on) = match options.fov_clamp_margin {
        Some(m) => {
            let mx = f64::from(m) * wd / (2.0 * k.fx);
            let my = f64::from(m) * ht / (2.0 * k.fy);
            (
                [
                    ((-0.5 - k.cx) / k.fx - mx) as f32,
                    ((wd - 0.5 - k.cx) / k.fx + mx) as f32,
                    ((-0.5 - k.cy) / k.fy - my) as f32,
                    ((ht - 0.5 - k.cy) / k.fy + my) as f32,
                ],
                1,
            )
        }
        None => ([0.0; 4], 0),
    };
    let tiles_x = k.width.div_ceil(TILE_SIZE);
    let tiles_y = k.height.div_ceil(TILE_SIZE);
    let bg = options.background;
    Frame {
        r0: row(0),
        r1: row(1),
        r2: row(2),
        intr: [k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32],
        lim,
        bg: [bg[0], bg[1], bg[2], options.near],
        size: [k.width, k.height, tiles_x, tiles_y],
        size2: [n, clamp_on, u32::from(deterministic), 0],
        mode: [0; 4],
    }
}

/// Key bits that distinguish `tiles` tile ids.
fn tile_bits(tiles: u32) -> u32 {
    if tiles <= 1 {
        0
    } else {
        32 - (tiles - 1).leading_zeros()
    }
}

/// Bytes of `count` elements of `elem` bytes, as `u64`.
fn bytes(count: u64, elem: u64) -> u64 {
    count.saturating_mul(elem)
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
            bufs: Buffers::new(ctx, reduce_slot)?,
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
            cache_project: BindGroupCache::default(),
            cache_emit: BindGroupCache::default(),
            cache_ranges: BindGroupCache::default(),
            cache_raster: BindGroupCache::default(),
            cache_backward: BindGroupCache::default(),
            cache_project_backward: BindGroupCache::default(),
            cache_normal_equations: BindGroupCache::default(),
            cache_reduce: BindGroupCache::default(),
            timer: None,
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
    fn begin_timing(&mut self, passes: u32) -> Result<()> {
        match self.timer.as_mut().filter(|t| t.enabled()) {
            Some(timer) => timer.begin_call(&self.ctx, passes),
            None => Ok(()),
        }
    }

    /// With profiling on: reads the call's timestamps back as the last timings.
    fn finish_timing(&mut self, call: GpuCall) -> Result<()> {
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

    /// Grows every buffer sized by the Gaussian count or the image.
    fn reserve_frame(&mut self, n: u64, npix: u64, tiles: u64) -> Result<()> {
        let ctx = &self.ctx;
        let b = &mut self.bufs;
        for (buf, size) in [
            (&mut b.splats, bytes(n, SPLAT_FLOATS * 4)),
            (&mut b.rects, bytes(n, 8)),
            (&mut b.counts, bytes(n, 4)),
            (&mut b.offsets, bytes(n, 4)),
            (&mut b.radii, bytes(n, 4)),
            (&mut b.touched, bytes(n, 4)),
            (&mut b.stats, 16),
            (&mut b.ranges, bytes(tiles, 8)),
            (&mut b.planes, bytes(npix, 20)),
            (&mut b.final_t, bytes(npix, 4)),
            (&mut b.n_contrib, bytes(npix, 4)),
        ] {
            buf.reserve(ctx, size)?;
        }
        Ok(())
    }

    fn run_forward(
        &mut self,
        camera: &Camera,
        options: &RenderOptions,
        n: u32,
        out: &mut RenderOutput,
    ) -> Result<()> {
        let ctx = self.ctx.clone();
        self.begin_timing(TIMED_PASSES)?;
        let (width, height) = (camera.width(), camera.height());
        let npix = (width * height) as u64;
        let mut frame = frame_uniform(camera, options, n, self.options.deterministic);
        let tiles = frame.size[2] * frame.size[3];
        self.reserve_frame(u64::from(n), npix, u64::from(tiles))?;
        ctx.queue()
            .write_buffer(&self.bufs.frame, 0, bytemuck::bytes_of(&frame));
        let gauss_groups = n.div_ceil(WG);

        // 1. Projection, scan, intersection count.
        ctx.scoped("GPU rasterizer projection", || {
            let b = &self.bufs;
            let key = [
                &b.frame,
                b.params.buffer(),
                b.splats.buffer(),
                b.rects.buffer(),
                b.counts.buffer(),
                b.radii.buffer(),
                b.stats.buffer(),
                b.offsets.buffer(),
            ];
            let group = bind_cached(
                &ctx,
                &mut self.cache_project,
                &self.pipes.project_stage.layout,
                &key,
                FRAME_BYTES,
            )?;
            let mut encoder = new_encoder(&ctx, "raster projection");
            encoder.clear_buffer(b.stats.buffer(), 0, Some(16));
            {
                let mut passes = StagePasses::new("raster projection", self.timer.as_mut());
                dispatch(
                    &ctx,
                    passes.stage(&mut encoder, stage::PROJECT),
                    &self.pipes.project,
                    &group,
                    0,
                    gauss_groups,
                )?;
                self.scan.encode(
                    passes.stage(&mut encoder, stage::PREFIX_SUM),
                    b.counts.buffer(),
                    b.offsets.buffer(),
                    n,
                )?;
                dispatch(
                    &ctx,
                    passes.stage(&mut encoder, stage::PREFIX_SUM),
                    &self.pipes.finalize,
                    &group,
                    0,
                    1,
                )?;
                passes.end();
            }
            ctx.queue().submit([encoder.finish()]);
            Ok(())
        })?;
        let mut stats = [0u32; 4];
        self.readback
            .read_into(&ctx, self.bufs.stats.buffer(), 0, &mut stats)?;
        let [visible, invalid, total, _] = stats;
        if u64::from(total) >= u64::from(u32::MAX) {
            return Err(Error::invalid(
                "gaussian-tile intersections",
                format!("{total} exceed 32-bit slot indices"),
            ));
        }
        frame.size2[3] = total;
        ctx.queue()
            .write_buffer(&self.bufs.frame, 0, bytemuck::bytes_of(&frame));

        // 2. Keys, the two stable sorts, tile ranges and compositing.
        {
            let b = &mut self.bufs;
            let t = u64::from(total).max(1);
            for buf in [
                &mut b.keys,
                &mut b.values,
                &mut b.tile_of_slot,
                &mut b.gauss_of_slot,
            ] {
                buf.reserve(&ctx, bytes(t, 4))?;
            }
        }
        let total_groups = total.div_ceil(WG);
        ctx.scoped("GPU rasterizer key emission", || {
            let b = &self.bufs;
            let key = [
                &b.frame,
                b.splats.buffer(),
                b.rects.buffer(),
                b.counts.buffer(),
                b.offsets.buffer(),
                b.keys.buffer(),
                b.values.buffer(),
                b.tile_of_slot.buffer(),
                b.gauss_of_slot.buffer(),
            ];
            let group = bind_cached(
                &ctx,
                &mut self.cache_emit,
                &self.pipes.emit_stage.layout,
                &key,
                FRAME_BYTES,
            )?;
            let mut encoder = new_encoder(&ctx, "raster keys");
            {
                let mut passes = StagePasses::new("raster keys", self.timer.as_mut());
                dispatch(
                    &ctx,
                    passes.stage(&mut encoder, stage::KEYS),
                    &self.pipes.emit,
                    &group,
                    0,
                    gauss_groups,
                )?;
                passes.end();
            }
            ctx.queue().submit([encoder.finish()]);
            self.sort.sort_pairs_timed(
                b.keys.buffer(),
                b.values.buffer(),
                total,
                32,
                self.timer.as_mut(),
            )?;
            let mut encoder = new_encoder(&ctx, "raster tile keys");
            {
                let mut passes = StagePasses::new("raster tile keys", self.timer.as_mut());
                dispatch(
                    &ctx,
                    passes.stage(&mut encoder, stage::KEYS),
                    &self.pipes.tile_keys,
                    &group,
                    0,
                    total_groups,
                )?;
                passes.end();
            }
            ctx.queue().submit([encoder.finish()]);
            self.sort.sort_pairs_timed(
                b.keys.buffer(),
                b.values.buffer(),
                total,
                tile_bits(tiles),
                self.timer.as_mut(),
            )?;
            Ok(())
        })?;
        ctx.scoped("GPU rasterizer compositing", || {
            let b = &self.bufs;
            let key = [&b.frame, b.keys.buffer(), b.ranges.buffer()];
            let ranges_group = bind_cached(
                &ctx,
                &mut self.cache_ranges,
                &self.pipes.ranges_stage.layout,
                &key,
                FRAME_BYTES,
            )?;
            let key = [
                &b.frame,
                b.ranges.buffer(),
                b.values.buffer(),
                b.gauss_of_slot.buffer(),
                b.splats.buffer(),
                b.planes.buffer(),
                b.final_t.buffer(),
                b.n_contrib.buffer(),
                b.touched.buffer(),
            ];
            let raster_group = bind_cached(
                &ctx,
                &mut self.cache_raster,
                &self.pipes.raster_stage.layout,
                &key,
                FRAME_BYTES,
            )?;
            let mut encoder = new_encoder(&ctx, "raster compositing");
            encoder.clear_buffer(b.ranges.buffer(), 0, Some(bytes(u64::from(tiles), 8)));
            if n > 0 {
                encoder.clear_buffer(b.touched.buffer(), 0, Some(bytes(u64::from(n), 4)));
            }
            {
                let mut passes = StagePasses::new("raster compositing", self.timer.as_mut());
                dispatch(
                    &ctx,
                    passes.stage(&mut encoder, stage::RANGES),
                    &self.pipes.ranges,
                    &ranges_group,
                    0,
                    total_groups,
                )?;
                dispatch(
                    &ctx,
                    passes.stage(&mut encoder, stage::RASTERIZE),
                    &self.pipes.raster,
                    &raster_group,
                    0,
                    tiles,
                )?;
                passes.end();
            }
            ctx.queue().submit([encoder.finish()]);
            Ok(())
        })?;

        self.finish_timing(GpuCall::Forward)?;

        // 3. Outputs.
        let npix = npix as usize;
        self.host.planes.resize(5 * npix, 0.0);
        self.readback
            .read_into(&ctx, self.bufs.planes.buffer(), 0, &mut self.host.planes)?;
        let planes = &self.host.planes;
        out.color.data_mut().copy_from_slice(&planes[..3 * npix]);
        out.depth
            .data_mut()
            .copy_from_slice(&planes[3 * npix..4 * npix]);
        out.opacity.data_mut().copy_from_slice(&planes[4 * npix..]);
        out.radii.resize(n as usize, 0);
        out.touched.resize(n as usize, 0);
        self.readback
            .read_into(&ctx, self.bufs.radii.buffer(), 0, &mut out.radii)?;
        self.readback
            .read_into(&ctx, self.bufs.touched.buffer(), 0, &mut out.touched)?;
        if invalid > 0 {
            tracing::debug!(
                culled_invalid = invalid,
                "GPU rasterizer culled Gaussians with invalid parameters"
            );
        }
        self.stats = RenderStats {
            gaussians: n as usize,
            visible: visible as usize,
            culled_invalid: invalid as usize,
            intersections: total as usize,
        };
        out.stats = self.stats;
        self.state = Some(ForwardState {
            frame,
            width,
            height,
            n,
            tiles,
            intersections: total,
        });
        Ok(())
    }

    fn run_backward(
        &mut self,
        st: ForwardState,
        upstream: &OutputGradients<'_>,
        full: bool,
        weights: Option<&OutputWeights<'_>>,
        out: &mut Gradients,
    ) -> Result<()> {
        let ctx = self.ctx.clone();
        self.begin_timing(BACKWARD_PASSES)?;
        let npix = st.width * st.height;
        if let Some(wts) = weights {
            fill_planes(
                &mut self.host.weights,
                npix,
                [wts.color, wts.depth, wts.opacity],
            );
        }
        fill_planes(
            &mut self.host.upstream,
            npix,
            [upstream.color, upstream.depth, upstream.opacity],
        );
        let (n, tiles, total) = (
            u64::from(st.n),
            u64::from(st.tiles),
            u64::from(st.intersections),
        );
        let deterministic = st.frame.size2[2] != 0;
        let mut frame = st.frame;
        frame.mode[0] = u32::from(full);
        ctx.queue()
            .write_buffer(&self.bufs.frame, 0, bytemuck::bytes_of(&frame));
        {
            let b = &mut self.bufs;
            b.upstream.write(&ctx, &self.host.upstream)?;
            let entry_bytes = if deterministic {
                bytes(total, SPLAT_GRAD_LEN * 4)
            } else {
                4
            };
            let accum_bytes = if deterministic {
                4
            } else {
                bytes(n, SPLAT_GRAD_LEN * 4)
            };
            b.entry_grads.reserve(&ctx, entry_bytes)?;
            b.accum.reserve(&ctx, accum_bytes)?;
            b.bg_partials.reserve(&ctx, bytes(tiles, 12))?;
            b.grads.reserve(&ctx, bytes(n, (GRAD_FLOATS * 4) as u64))?;
            b.pose_partials.reserve(&ctx, bytes(n, 24))?;
            let groups = |rows: u64| rows.div_ceil(u64::from(REDUCE_ROWS_PER_GROUP));
            b.scratch_pose.reserve(&ctx, bytes(groups(n), 24))?;
            b.scratch_bg.reserve(&ctx, bytes(groups(tiles), 12))?;
            if weights.is_some() {
                b.weights.write(&ctx, &self.host.weights)?;
                b.twist_rows.reserve(&ctx, bytes(n, 36 * 4))?;
                b.ne_partials.reserve(&ctx, bytes(tiles, 21 * 4))?;
                b.scratch_ne.reserve(&ctx, bytes(groups(tiles), 21 * 4))?;
            }
            b.result.reserve(&ctx, (RESULT_FLOATS * 4) as u64)?;
        }
        ctx.scoped("GPU rasterizer backward", || {
            let b = &self.bufs;
            let key = [
                &b.frame,
                b.ranges.buffer(),
                b.values.buffer(),
                b.gauss_of_slot.buffer(),
                b.splats.buffer(),
                b.final_t.buffer(),
                b.n_contrib.buffer(),
                b.upstream.buffer(),
                b.entry_grads.buffer(),
                b.accum.buffer(),
                b.bg_partials.buffer(),
            ];
            let back_group = bind_cached(
                &ctx,
                &mut self.cache_backward,
                &self.pipes.backward_stage.layout,
                &key,
                FRAME_BYTES,
            )?;
            let key = [
                &b.frame,
                b.params.buffer(),
                b.splats.buffer(),
                b.counts.buffer(),
                b.offsets.buffer(),
                b.entry_grads.buffer(),
                b.accum.buffer(),
                b.grads.buffer(),
                b.pose_partials.buffer(),
                b.twist_rows.buffer(),
            ];
            let pb_group = bind_cached(
                &ctx,
                &mut self.cache_project_backward,
                &self.pipes.project_backward_stage.layout,
                &key,
                FRAME_BYTES,
            )?;
            let key = [
                &b.frame,
                b.ranges.buffer(),
                b.values.buffer(),
                b.gauss_of_slot.buffer(),
                b.splats.buffer(),
                b.final_t.buffer(),
                b.n_contrib.buffer(),
                b.weights.buffer(),
                b.twist_rows.buffer(),
                b.ne_partials.buffer(),
            ];
            let ne_group = bind_cached(
                &ctx,
                &mut self.cache_normal_equations,
                &self.pipes.normal_equations_stage.layout,
                &key,
                FRAME_BYTES,
            )?;
            let plan = reduce_plan(st.n, st.tiles, weights.is_some())?;
            let slot = self.reduce_slot as usize;
            let bytes_out = &mut self.host.reduce_bytes;
            bytes_out.clear();
            bytes_out.resize(slot * plan.len(), 0);
            for (k, step) in plan.iter().enumerate() {
                bytes_out[k * slot..k * slot + REDUCE_PARAMS_BYTES as usize]
                    .copy_from_slice(bytemuck::bytes_of(&step.params));
            }
            ctx.queue()
                .write_buffer(&b.reduce_params, 0, &self.host.reduce_bytes);
            let reduce_buffers = [
                b.pose_partials.buffer(),
                b.bg_partials.buffer(),
                b.scratch_pose.buffer(),
                b.scratch_bg.buffer(),
                b.result.buffer(),
                b.ne_partials.buffer(),
                b.scratch_ne.buffer(),
            ];
            let (reduce_params, reduce_slot) = (&b.reduce_params, self.reduce_slot);
            let layout = &self.pipes.reduce_stage.layout;
            let reduce_groups = self.cache_reduce.get(&reduce_buffers, || {
                let bind = |input: &wgpu::Buffer, output: &wgpu::Buffer| {
                    ctx.device().create_bind_group(&wgpu::BindGroupDescriptor {
                        label: Some("raster reduce"),
                        layout,
                        entries: &[
                            wgpu::BindGroupEntry {
                                binding: 0,
                                resource: uniform_slot_binding(reduce_params, reduce_slot),
                            },
                            wgpu::BindGroupEntry {
                                binding: 1,
                                resource: storage_binding(&ctx, input),
                            },
                            wgpu::BindGroupEntry {
                                binding: 2,
                                resource: storage_binding(&ctx, output),
                            },
                        ],
                    })
                };
                let [pp, bp, sp, sb, res, np, sn] = reduce_buffers;
                // Indexed by ReduceIo.
                vec![
                    bind(pp, sp),
                    bind(pp, res),
                    bind(sp, res),
                    bind(bp, sb),
                    bind(bp, res),
                    bind(sb, res),
                    bind(np, sn),
                    bind(np, res),
                    bind(sn, res),
                ]
            });
            let mut encoder = new_encoder(&ctx, "raster backward");
            if deterministic {
                if total > 0 {
                    encoder.clear_buffer(
                        b.entry_grads.buffer(),
                        0,
                        Some(bytes(total, SPLAT_GRAD_LEN * 4)),
                    );
                }
            } else if n > 0 {
                encoder.clear_buffer(b.accum.buffer(), 0, Some(bytes(n, SPLAT_GRAD_LEN * 4)));
            }
            encoder.clear_buffer(b.result.buffer(), 0, Some((RESULT_FLOATS * 4) as u64));
            {
                let mut passes = StagePasses::new("raster backward", self.timer.as_mut());
                dispatch(
                    &ctx,
                    passes.stage(&mut encoder, stage::BACKWARD),
                    &self.pipes.backward,
                    &back_group,
                    0,
                    st.tiles,
                )?;
                dispatch(
                    &ctx,
                    passes.stage(&mut encoder, stage::PROJECTION_BACKWARD),
                    &self.pipes.project_backward,
                    &pb_group,
                    0,
                    st.n.div_ceil(WG),
                )?;
                if weights.is_some() {
                    dispatch(
                        &ctx,
                        passes.stage(&mut encoder, stage::NORMAL_EQUATIONS),
                        &self.pipes.twist_rows,
                        &pb_group,
                        0,
                        st.n.div_ceil(WG),
                    )?;
                    dispatch(
                        &ctx,
                        passes.stage(&mut encoder, stage::NORMAL_EQUATIONS),
                        &self.pipes.normal_equations,
                        &ne_group,
                        0,
                        st.tiles,
                    )?;
                }
                let pass = passes.stage(&mut encoder, stage::REDUCTIONS);
                for (k, step) in plan.iter().enumerate() {
                    pass.set_pipeline(&self.pipes.reduce.pipeline);
                    pass.set_bind_group(
                        0,
                        &reduce_groups[step.io as usize],
                        &[(k as u64 * reduce_slot) as u32],
                    );
                    pass.dispatch_workgroups(step.groups, step.params.cols, 1);
                }
                passes.end();
            }
            ctx.queue().submit([encoder.finish()]);
            Ok(())
        })?;
        self.finish_timing(GpuCall::Backward)?;
        let mut result = [0f32; RESULT_FLOATS];
        self.readback
            .read_into(&ctx, self.bufs.result.buffer(), 0, &mut result)?;
        let p = RESULT_POSE as usize;
        let bgo = RESULT_BACKGROUND as usize;
        out.pose = nalgebra::Vector6::from_fn(|i, _| f64::from(result[p + i]));
        out.background = [
            f64::from(result[bgo]),
            f64::from(result[bgo + 1]),
            f64::from(result[bgo + 2]),
        ];
        out.pose_hessian = weights.map(|_| {
            let h = RESULT_HESSIAN as usize;
            let mut m = nalgebra::Matrix6::zeros();
            let mut idx = h;
            for a in 0..6 {
                for b in a..6 {
                    m[(a, b)] = f64::from(result[idx]);
                    m[(b, a)] = f64::from(result[idx]);
                    idx += 1;
                }
            }
            m
        });
        let n = st.n as usize;
        if full {
            self.host.grads.resize(n * GRAD_FLOATS, 0.0);
            self.readback
                .read_into(&ctx, self.bufs.grads.buffer(), 0, &mut self.host.grads)?;
            let g = &self.host.grads;
            let row = |i: usize| &g[i * GRAD_FLOATS..(i + 1) * GRAD_FLOATS];
            out.means.clear();
            out.means.extend((0..n).map(|i| {
                let r = row(i);
                [r[0], r[1], r[2]]
            }));
            out.rotations.clear();
            out.rotations.extend((0..n).map(|i| {
                let r = row(i);
                [r[3], r[4], r[5], r[6]]
            }));
            out.log_scales.clear();
            out.log_scales.extend((0..n).map(|i| {
                let r = row(i);
                [r[7], r[8], r[9]]
            }));
            out.opacity_logits.clear();
            out.opacity_logits.extend((0..n).map(|i| row(i)[10]));
            out.colors.clear();
            out.colors.extend((0..n).map(|i| {
                let r = row(i);
                [r[11], r[12], r[13]]
            }));
            out.mean2d_ndc_norm.clear();
            out.mean2d_ndc_norm.extend((0..n).map(|i| row(i)[14]));
        } else {
            out.means.clear();
            out.rotations.clear();
            out.log_scales.clear();
            out.opacity_logits.clear();
            out.colors.clear();
            out.mean2d_ndc_norm.clear();
        }
        Ok(())
    }
}

/// Which (input, output) pair a reduction dispatch binds (index into the cached groups).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ReduceIo {
    PoseToScratch = 0,
    PoseToResult = 1,
    PoseScratchToResult = 2,
    BackgroundToScratch = 3,
    BackgroundToResult = 4,
    BackgroundScratchToResult = 5,
    HessianToScratch = 6,
    HessianToResult = 7,
    HessianScratchToResult = 8,
}

/// One dispatch of `reduce.wgsl`.
#[derive(Debug, Clone, Copy)]
struct ReduceStep {
    io: ReduceIo,
    groups: u32,
    params: ReduceParams,
}

/// The dispatches that sum `n` twist rows, `tiles` background rows and, `with_hessian`,
/// `tiles` rows of `J^T W J` into the result buffer: one per matrix when it fits one
/// workgroup, else two.
fn reduce_plan(n: u32, tiles: u32, with_hessian: bool) -> Result<Vec<ReduceStep>> {
    let per = REDUCE_ROWS_PER_GROUP;
    let mut plan = Vec::with_capacity(6);
    let hessian = (
        tiles,
        21,
        RESULT_HESSIAN,
        ReduceIo::HessianToResult,
        ReduceIo::HessianToScratch,
        ReduceIo::HessianScratchToResult,
    );
    let matrices = [
        (
            n,
            6,
            RESULT_POSE,
            ReduceIo::PoseToResult,
            ReduceIo::PoseToScratch,
            ReduceIo::PoseScratchToResult,
        ),
        (
            tiles,
            3,
            RESULT_BACKGROUND,
            ReduceIo::BackgroundToResult,
            ReduceIo::BackgroundToScratch,
            ReduceIo::BackgroundScratchToResult,
        ),
    ];
    for (rows, cols, dest, direct, first, second) in
        matrices.into_iter().chain(with_hessian.then_some(hessian))
    {
        let groups = rows.div_ceil(per);
        if groups > per {
            return Err(Error::BudgetExceeded {
                what: "rows of the GPU twist / background reduction".into(),
                requested: u64::from(rows),
                limit: u64::from(per) * u64::from(per),
            });
        }
        let params = |rows: u32, out_offset: u32| ReduceParams {
            rows,
            cols,
            rows_per_group: per,
            out_offset,
        };
        if groups <= 1 {
            plan.push(ReduceStep {
                io: direct,
                groups: 1,
                params: params(rows, dest),
            });
        } else {
            plan.push(ReduceStep {
                io: first,
                groups,
                params: params(rows, 0),
            });
            plan.push(ReduceStep {
                io: second,
                groups: 1,
                params: params(groups, dest),
            });
        }
    }
    Ok(plan)
}

/// `dst` as 5 planes (r, g, b, depth, opacity) of `npix` from the present images, zeros
/// elsewhere (sizes were validated).
fn fill_planes(dst: &mut Vec<f32>, npix: usize, [color, depth, opacity]: [Option<&ImageF32>; 3]) {
    dst.clear();
    dst.resize(5 * npix, 0.0);
    if let Some(c) = color {
        dst[..3 * npix].copy_from_slice(c.data());
    }
    if let Some(d) = depth {
        dst[3 * npix..4 * npix].copy_from_slice(d.data());
    }
    if let Some(o) = opacity {
        dst[4 * npix..].copy_from_slice(o.data());
    }
}

fn new_encoder(ctx: &GpuContext, label: &str) -> wgpu::CommandEncoder {
    ctx.device()
        .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) })
}

/// The cached bind group of a stage whose binding 0 is the frame uniform (`keys[0]`) and whose
/// bindings 1.. are the storage buffers `keys[1..]`.
fn bind_cached(
    ctx: &GpuContext,
    cache: &mut BindGroupCache,
    layout: &wgpu::BindGroupLayout,
    keys: &[&wgpu::Buffer],
    uniform_bytes: u64,
) -> Result<wgpu::BindGroup> {
    let groups = cache.get(keys, || {
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: uniform_slot_binding(keys[0], uniform_bytes),
        }];
        entries.extend(
            keys[1..]
                .iter()
                .zip(1u32..)
                .map(|(b, binding)| wgpu::BindGroupEntry {
                    binding,
                    resource: storage_binding(ctx, b),
                }),
        );
        vec![ctx.device().create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("raster stage"),
            layout,
            entries: &entries,
        })]
    });
    groups
        .first()
        .cloned()
        .ok_or_else(|| Error::Gpu("bind group cache returned no group".into()))
}

impl Rasterizer for GpuRasterizer {
    fn name(&self) -> &'static str {
        "wgpu"
    }

    fn forward(
        &mut self,
        map: &GaussianMap,
        camera: &Camera,
        options: &RenderOptions,
        out: &mut RenderOutput,
    ) -> Result<()> {
        self.state = None;
        let n = validate_map(map)?;
        camera.validate()?;
        options.validate()?;
        out.ensure_size(camera.width(), camera.height())?;
        match self.options.residency {
            MapResidency::Upload => self.upload_map(map)?,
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
        self.run_forward(camera, options, n as u32, out)
    }

    fn backward(
        &mut self,
        upstream: &OutputGradients<'_>,
        request: GradientRequest<'_>,
        out: &mut Gradients,
    ) -> Result<()> {
        let Some(st) = self.state else {
            return Err(Error::InvalidState(
                "rasterizer backward called without a successful forward".into(),
            ));
        };
        upstream.validate(st.width, st.height)?;
        let full = match request {
            GradientRequest::Pose => false,
            GradientRequest::All => true,
            GradientRequest::PoseNormalEquations(weights) => {
                weights.validate(st.width, st.height)?;
                return self.run_backward(st, upstream, false, Some(&weights), out);
            }
        };
        self.run_backward(st, upstream, full, None, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tile_bits_distinguish_every_tile() {
        assert_eq!(tile_bits(0), 0);
        assert_eq!(tile_bits(1), 0);
        assert_eq!(tile_bits(2), 1);
        assert_eq!(tile_bits(3), 2);
        assert_eq!(tile_bits(4), 2);
        assert_eq!(tile_bits(5), 3);
        for tiles in [7u32, 960, 1817, 1 << 20] {
            let bits = tile_bits(tiles);
            assert!(u64::from(tiles - 1) < (1u64 << bits), "{tiles}");
            assert!(u64::from(tiles - 1) >= (1u64 << (bits - 1)), "{tiles}");
        }
    }

    #[test]
    fn reduce_plan_uses_two_steps_only_beyond_one_workgroup() {
        let plan = reduce_plan(100, 960, false).expect("plan");
        assert_eq!(plan.len(), 2);
        assert_eq!(plan[0].io, ReduceIo::PoseToResult);
        assert_eq!(plan[1].io, ReduceIo::BackgroundToResult);
        let plan = reduce_plan(300_000, 960, true).expect("plan");
        assert_eq!(plan.len(), 4);
        assert_eq!(plan[3].io, ReduceIo::HessianToResult);
        assert_eq!(plan[3].params.out_offset, RESULT_HESSIAN);
        assert_eq!((plan[0].io, plan[0].groups), (ReduceIo::PoseToScratch, 74));
        assert_eq!(plan[1].params.rows, 74);
        assert_eq!(plan[1].params.out_offset, RESULT_POSE);
        assert_eq!(plan[2].params.out_offset, RESULT_BACKGROUND);
        assert!(reduce_plan(4096 * 4096 + 1, 1, false).is_err());
    }

    /// The value of `const NAME: f32 = EXPR;` in `common.wgsl`, for a plain number or `1.0 / x`.
    fn wgsl_const(name: &str) -> Option<f32> {
        let source = include_str!("../../../shaders/common.wgsl");
        let line = source
            .lines()
            .find(|l| l.starts_with(&format!("const {name}: f32 =")))?;
        let rhs = line.split('=').nth(1)?.trim().trim_end_matches(';');
        match rhs.split_once('/') {
            Some((a, b)) => Some(a.trim().parse::<f32>().ok()? / b.trim().parse::<f32>().ok()?),
            None => rhs.parse().ok(),
        }
    }

    #[test]
    fn wgsl_rule_constants_are_the_rust_ones() {
        use crate::render::{
            ALPHA_MAX, ALPHA_MIN, COV2D_DILATION, MIN_QUATERNION_NORM2, TOUCHED_TRANSMITTANCE,
            TRANSMITTANCE_MIN,
        };
        for (name, want) in [
            ("ALPHA_MAX", ALPHA_MAX),
            ("ALPHA_MIN", ALPHA_MIN),
            ("TRANSMITTANCE_MIN", TRANSMITTANCE_MIN),
            ("TOUCHED_TRANSMITTANCE", TOUCHED_TRANSMITTANCE),
            ("COV2D_DILATION", COV2D_DILATION),
            ("MIN_QUATERNION_NORM2", MIN_QUATERNION_NORM2),
        ] {
            let got = wgsl_const(name);
            assert_eq!(
                got.map(f32::to_bits),
                Some(want.to_bits()),
                "{name}: {got:?}"
            );
        }
    }

    #[test]
    fn frame_uniform_rounds_the_camera_like_the_cpu() {
        use crate::geometry::{Intrinsics, Se3};
        let k = Intrinsics::new(500.0, 480.0, 320.5, 190.25, 640, 384).expect("intrinsics");
        let tau = nalgebra::Vector6::new(0.1, -0.2, 0.3, 0.05, -0.02, 0.01);
        let cam = Camera::new(Se3::exp(&tau), k);
        let opts = RenderOptions::default();
        let f = frame_uniform(&cam, &opts, 7, true);
        let r = cam.t_cw.rotation.matrix();
        assert_eq!(f.r1[2], r[(1, 2)] as f32);
        assert_eq!(f.r2[3], cam.t_cw.translation.z as f32);
        let mx = 0.3f64 * 640.0 / (2.0 * 500.0);
        assert_eq!(f.lim[1], ((640.0 - 0.5 - 320.5) / 500.0 + mx) as f32);
        assert_eq!(f.size, [640, 384, 40, 24]);
        assert_eq!(f.size2, [7, 1, 1, 0]);
        assert_eq!(f.bg[3], opts.near);
        let no_clamp = RenderOptions {
            fov_clamp_margin: None,
            ..opts
        };
        assert_eq!(frame_uniform(&cam, &no_clamp, 7, false).size2, [7, 0, 0, 0]);
    }

    #[test]
    fn frame_uniform_has_the_wgsl_size() {
        assert_eq!(std::mem::size_of::<Frame>() as u64, FRAME_BYTES);
        assert_eq!(
            std::mem::size_of::<ReduceParams>() as u64,
            REDUCE_PARAMS_BYTES
        );
    }
}
