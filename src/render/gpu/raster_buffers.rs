//! The rasterizer's persistent GPU buffers ([`RasterBuffers`]), one named field each, and the
//! roles ([`RasterBuffer`]) the stages' binding tables (`pipelines`) refer to them by.
//!
//! Every storage buffer is a [`GrowableBuffer`]: kept between calls and grown geometrically
//! within the adapter's binding limit, so the steady state allocates nothing and bind groups are
//! rebuilt only after a reallocation.

use super::GpuContext;
use super::buffers::GrowableBuffer;
use crate::error::Result;

/// Bytes of `count` elements of `elem` bytes, as `u64`.
pub(crate) fn bytes(count: u64, elem: u64) -> u64 {
    count.saturating_mul(elem)
}

/// A buffer of [`RasterBuffers`] as a binding table names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum RasterBuffer {
    /// The `Frame` uniform (one slot).
    Frame,
    /// Per Gaussian: the map's parameters (4 x vec4).
    Params,
    /// Per Gaussian: the projected splat (3 x vec4).
    Splats,
    /// Per Gaussian: the tile rectangle.
    Rects,
    /// Per Gaussian: tiles it touches.
    Counts,
    /// Per Gaussian: its first key slot (exclusive scan of the counts).
    Offsets,
    /// Per Gaussian: screen radius.
    Radii,
    /// Per Gaussian: touched-pixel count.
    Touched,
    /// Forward counters (visible, invalid, intersections).
    Stats,
    /// Per intersection: sort keys (depth bits, then tile id).
    Keys,
    /// Per intersection: sorted slots.
    Values,
    /// Per slot: its tile.
    TileOfSlot,
    /// Per slot: its Gaussian.
    GaussOfSlot,
    /// Per tile: its range of sorted slots.
    Ranges,
    /// Per pixel: the 5 output planes (r, g, b, depth, opacity).
    Planes,
    /// Per pixel: final transmittance.
    FinalT,
    /// Per pixel: last contributor.
    NContrib,
    /// Per pixel: the 5 upstream gradient planes.
    Upstream,
    /// Per intersection (deterministic backward): the entry's screen-space gradient.
    EntryGrads,
    /// Per Gaussian (fast backward): the summed screen-space gradient.
    Accum,
    /// Per tile: background gradient partials.
    BgPartials,
    /// Per Gaussian: parameter gradients.
    Grads,
    /// Per Gaussian: twist gradient partials.
    PosePartials,
    /// Per reduction workgroup: twist partial sums.
    ScratchPose,
    /// Per reduction workgroup: background partial sums.
    ScratchBg,
    /// Per pixel: the 5 normal-equation weight planes.
    Weights,
    /// Per Gaussian: `d(u, v, A, B, C, z)/dtau`.
    TwistRows,
    /// Per tile: `J^T W J` partials.
    NePartials,
    /// Per reduction workgroup: `J^T W J` partial sums.
    ScratchNe,
    /// The reduced twist, background and `J^T W J` (read back).
    Result,
}

/// The persistent GPU buffers.
pub(crate) struct RasterBuffers {
    pub params: GrowableBuffer,
    pub splats: GrowableBuffer,
    pub rects: GrowableBuffer,
    pub counts: GrowableBuffer,
    pub offsets: GrowableBuffer,
    pub radii: GrowableBuffer,
    pub touched: GrowableBuffer,
    pub stats: GrowableBuffer,
    pub keys: GrowableBuffer,
    pub values: GrowableBuffer,
    pub tile_of_slot: GrowableBuffer,
    pub gauss_of_slot: GrowableBuffer,
    pub ranges: GrowableBuffer,
    pub planes: GrowableBuffer,
    pub final_t: GrowableBuffer,
    pub n_contrib: GrowableBuffer,
    pub upstream: GrowableBuffer,
    pub entry_grads: GrowableBuffer,
    pub accum: GrowableBuffer,
    pub bg_partials: GrowableBuffer,
    pub grads: GrowableBuffer,
    pub pose_partials: GrowableBuffer,
    pub scratch_pose: GrowableBuffer,
    pub scratch_bg: GrowableBuffer,
    pub weights: GrowableBuffer,
    pub twist_rows: GrowableBuffer,
    pub ne_partials: GrowableBuffer,
    pub scratch_ne: GrowableBuffer,
    pub result: GrowableBuffer,
    /// The `Frame` uniform of `common.wgsl`.
    pub frame: wgpu::Buffer,
    /// One `ReduceParams` slot per reduction dispatch of a backward.
    pub reduce_params: wgpu::Buffer,
}

impl RasterBuffers {
    /// Minimal buffers (they grow on the first frames); the frame uniform holds `frame_bytes`
    /// and the reduction uniform four slots of `reduce_slot` bytes.
    pub fn new(ctx: &GpuContext, frame_bytes: u64, reduce_slot: u64) -> Result<Self> {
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
        Ok(RasterBuffers {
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
            frame: uniform("raster frame", frame_bytes.max(256))?,
            reduce_params: uniform("raster reduce params", reduce_slot * 4)?,
        })
    }

    /// The buffer a binding table's `role` names.
    pub fn buffer(&self, role: RasterBuffer) -> &wgpu::Buffer {
        use RasterBuffer as B;
        match role {
            B::Frame => &self.frame,
            B::Params => self.params.buffer(),
            B::Splats => self.splats.buffer(),
            B::Rects => self.rects.buffer(),
            B::Counts => self.counts.buffer(),
            B::Offsets => self.offsets.buffer(),
            B::Radii => self.radii.buffer(),
            B::Touched => self.touched.buffer(),
            B::Stats => self.stats.buffer(),
            B::Keys => self.keys.buffer(),
            B::Values => self.values.buffer(),
            B::TileOfSlot => self.tile_of_slot.buffer(),
            B::GaussOfSlot => self.gauss_of_slot.buffer(),
            B::Ranges => self.ranges.buffer(),
            B::Planes => self.planes.buffer(),
            B::FinalT => self.final_t.buffer(),
            B::NContrib => self.n_contrib.buffer(),
            B::Upstream => self.upstream.buffer(),
            B::EntryGrads => self.entry_grads.buffer(),
            B::Accum => self.accum.buffer(),
            B::BgPartials => self.bg_partials.buffer(),
            B::Grads => self.grads.buffer(),
            B::PosePartials => self.pose_partials.buffer(),
            B::ScratchPose => self.scratch_pose.buffer(),
            B::ScratchBg => self.scratch_bg.buffer(),
            B::Weights => self.weights.buffer(),
            B::TwistRows => self.twist_rows.buffer(),
            B::NePartials => self.ne_partials.buffer(),
            B::ScratchNe => self.scratch_ne.buffer(),
            B::Result => self.result.buffer(),
        }
    }

    /// Every growable buffer.
    pub fn all(&self) -> [&GrowableBuffer; 29] {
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
}
