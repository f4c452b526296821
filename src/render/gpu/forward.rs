//! The forward of [`GpuRasterizer`]: projection and the intersection count, key emission and
//! the two stable sorts, tile ranges and compositing, then the outputs' readback (the stages
//! are listed in [`super::raster`]'s module docs). The GPU counterpart of `cpu::forward` and
//! the CPU engine's forward.

use super::frame::{Frame, frame_uniform};
use super::kernel::dispatch;
use super::raster::GpuRasterizer;
use super::raster_buffers::{RasterBuffers, bytes};
use super::timing::{GpuCall, StagePasses, stage};
use super::{GpuContext, kernel};
use crate::error::{Error, Result};
use crate::render::{Camera, RenderOptions, RenderOutput, RenderStats};

/// Floats per Gaussian in the splat buffer (3 x vec4).
const SPLAT_FLOATS: u64 = 12;
/// Threads per workgroup of every stage.
const WG: u32 = kernel::WORKGROUP_SIZE;

/// Compute passes of a profiled forward (project, prefix sum, keys, sort, keys, sort, ranges,
/// rasterize); a backward runs at most 4. The query set starts with this room.
pub(crate) const TIMED_PASSES: u32 = 8;

/// What a backward needs to know of the latest forward.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ForwardState {
    /// The forward's uniform (the backward rewrites only its `mode`).
    pub frame: Frame,
    pub width: usize,
    pub height: usize,
    pub n: u32,
    pub tiles: u32,
    pub intersections: u32,
}

/// Key bits that distinguish `tiles` tile ids.
fn tile_bits(tiles: u32) -> u32 {
    if tiles <= 1 {
        0
    } else {
        32 - (tiles - 1).leading_zeros()
    }
}

/// The counters `project` and `finalize` write.
struct ProjectionStats {
    visible: u32,
    invalid: u32,
    /// Gaussian-tile intersections.
    total: u32,
}

/// Grows every buffer sized by the Gaussian count or the image.
fn reserve_frame(
    ctx: &GpuContext,
    b: &mut RasterBuffers,
    n: u64,
    npix: u64,
    tiles: u64,
) -> Result<()> {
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

impl GpuRasterizer {
    /// Renders the resident map (`n` Gaussians) from `camera` into `out` (sized for it) and
    /// keeps what the backward needs.
    pub(super) fn run_forward(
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
        reserve_frame(&ctx, &mut self.bufs, u64::from(n), npix, u64::from(tiles))?;
        ctx.queue()
            .write_buffer(&self.bufs.frame, 0, bytemuck::bytes_of(&frame));

        // 1. Projection, scan, intersection count.
        let ProjectionStats {
            visible,
            invalid,
            total,
        } = self.project(&ctx, n)?;
        frame.size2[3] = total;
        ctx.queue()
            .write_buffer(&self.bufs.frame, 0, bytemuck::bytes_of(&frame));

        // 2. Keys, the two stable sorts, tile ranges and compositing.
        self.sort_intersections(&ctx, n, total, tiles)?;
        self.composite(&ctx, n, total, tiles)?;

        self.finish_timing(GpuCall::Forward)?;

        // 3. Outputs.
        self.read_outputs(&ctx, npix as usize, n, out)?;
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

    /// `project`, the prefix sum of the tile counts and `finalize`; reads the counters back.
    fn project(&mut self, ctx: &GpuContext, n: u32) -> Result<ProjectionStats> {
        let gauss_groups = n.div_ceil(WG);
        ctx.scoped("GPU rasterizer projection", || {
            let b = &self.bufs;
            let group = self
                .pipes
                .project_stage
                .bind(ctx, &mut self.caches.project, b)?;
            let mut encoder = new_encoder(ctx, "raster projection");
            encoder.clear_buffer(b.stats.buffer(), 0, Some(16));
            {
                let mut passes = StagePasses::new("raster projection", self.timer.as_mut());
                dispatch(
                    ctx,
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
                    ctx,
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
            .read_into(ctx, self.bufs.stats.buffer(), 0, &mut stats)?;
        let [visible, invalid, total, _] = stats;
        if u64::from(total) >= u64::from(u32::MAX) {
            return Err(Error::invalid(
                "gaussian-tile intersections",
                format!("{total} exceed 32-bit slot indices"),
            ));
        }
        Ok(ProjectionStats {
            visible,
            invalid,
            total,
        })
    }

    /// `emit`, the stable depth sort, `tile_keys` and the stable tile sort: the (tile, depth,
    /// index) order of the CPU rasterizer.
    fn sort_intersections(
        &mut self,
        ctx: &GpuContext,
        n: u32,
        total: u32,
        tiles: u32,
    ) -> Result<()> {
        {
            let b = &mut self.bufs;
            let t = u64::from(total).max(1);
            for buf in [
                &mut b.keys,
                &mut b.values,
                &mut b.tile_of_slot,
                &mut b.gauss_of_slot,
            ] {
                buf.reserve(ctx, bytes(t, 4))?;
            }
        }
        let gauss_groups = n.div_ceil(WG);
        let total_groups = total.div_ceil(WG);
        ctx.scoped("GPU rasterizer key emission", || {
            let b = &self.bufs;
            let group = self.pipes.emit_stage.bind(ctx, &mut self.caches.emit, b)?;
            let mut encoder = new_encoder(ctx, "raster keys");
            {
                let mut passes = StagePasses::new("raster keys", self.timer.as_mut());
                dispatch(
                    ctx,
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
            let mut encoder = new_encoder(ctx, "raster tile keys");
            {
                let mut passes = StagePasses::new("raster tile keys", self.timer.as_mut());
                dispatch(
                    ctx,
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
            )
        })
    }

    /// `tile_ranges` and `rasterize`.
    fn composite(&mut self, ctx: &GpuContext, n: u32, total: u32, tiles: u32) -> Result<()> {
        let total_groups = total.div_ceil(WG);
        ctx.scoped("GPU rasterizer compositing", || {
            let b = &self.bufs;
            let ranges_group = self
                .pipes
                .ranges_stage
                .bind(ctx, &mut self.caches.ranges, b)?;
            let raster_group = self
                .pipes
                .raster_stage
                .bind(ctx, &mut self.caches.raster, b)?;
            let mut encoder = new_encoder(ctx, "raster compositing");
            encoder.clear_buffer(b.ranges.buffer(), 0, Some(bytes(u64::from(tiles), 8)));
            if n > 0 {
                encoder.clear_buffer(b.touched.buffer(), 0, Some(bytes(u64::from(n), 4)));
            }
            {
                let mut passes = StagePasses::new("raster compositing", self.timer.as_mut());
                dispatch(
                    ctx,
                    passes.stage(&mut encoder, stage::RANGES),
                    &self.pipes.ranges,
                    &ranges_group,
                    0,
                    total_groups,
                )?;
                dispatch(
                    ctx,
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
        })
    }

    /// Reads colour, depth, opacity, radii and touch counts into `out`.
    fn read_outputs(
        &mut self,
        ctx: &GpuContext,
        npix: usize,
        n: u32,
        out: &mut RenderOutput,
    ) -> Result<()> {
        self.host.planes.resize(5 * npix, 0.0);
        self.readback
            .read_into(ctx, self.bufs.planes.buffer(), 0, &mut self.host.planes)?;
        let planes = &self.host.planes;
        out.color.data_mut().copy_from_slice(&planes[..3 * npix]);
        out.depth
            .data_mut()
            .copy_from_slice(&planes[3 * npix..4 * npix]);
        out.opacity.data_mut().copy_from_slice(&planes[4 * npix..]);
        out.radii.resize(n as usize, 0);
        out.touched.resize(n as usize, 0);
        self.readback
            .read_into(ctx, self.bufs.radii.buffer(), 0, &mut out.radii)?;
        self.readback
            .read_into(ctx, self.bufs.touched.buffer(), 0, &mut out.touched)
    }
}

/// A command encoder labelled `label`.
pub(crate) fn new_encoder(ctx: &GpuContext, label: &str) -> wgpu::CommandEncoder {
    ctx.device()
        .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) })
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
}
