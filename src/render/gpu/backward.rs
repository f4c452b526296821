//! The backward of [`GpuRasterizer`]: `rasterize_backward` per tile, `project_backward` per
//! Gaussian, for the normal equations `twist_rows` and `normal_equations`, then the fixed-order
//! reductions ([`super::reduce`]) and the readback of the twist, background and, for
//! [`crate::render::GradientRequest::All`], the per-Gaussian gradients. The GPU counterpart of
//! `cpu::backward` and `cpu::normal_equations`.

use super::GpuContext;
use super::forward::{ForwardState, new_encoder};
use super::kernel::{self, dispatch};
use super::raster::GpuRasterizer;
use super::raster_buffers::{RasterBuffers, bytes};
use super::reduce::{
    REDUCE_ROWS_PER_GROUP, RESULT_FLOATS, encode_plan, reduce_groups, reduce_plan, unpack_result,
    write_plan_params,
};
use super::timing::{GpuCall, StagePasses, stage};
use crate::error::Result;
use crate::imgproc::ImageF32;
use crate::render::{Gradients, OutputGradients, OutputWeights};

/// Floats per Gaussian of the parameter gradients (`project_backward.wgsl`).
const GRAD_FLOATS: usize = 16;
/// Floats of one entry's screen-space gradient.
const SPLAT_GRAD_LEN: u64 = 10;
/// Threads per workgroup of every stage.
const WG: u32 = kernel::WORKGROUP_SIZE;

/// Compute passes of a profiled backward (backward, projection backward, normal equations,
/// reductions).
pub(crate) const BACKWARD_PASSES: u32 = 4;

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

/// The per-Gaussian parameter gradients `grads` (`GRAD_FLOATS` per Gaussian) into `out`.
fn unpack_parameter_gradients(g: &[f32], n: usize, out: &mut Gradients) {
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
}

impl GpuRasterizer {
    /// Gradients for the forward `st`: per-Gaussian ones when `full`, `J^T W J` with
    /// `weights`.
    pub(super) fn run_backward(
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
        let deterministic = st.frame.size2[2] != 0;
        let mut frame = st.frame;
        frame.mode[0] = u32::from(full);
        ctx.queue()
            .write_buffer(&self.bufs.frame, 0, bytemuck::bytes_of(&frame));
        let with_hessian = weights.is_some();
        reserve_backward(
            &ctx,
            &mut self.bufs,
            &st,
            deterministic,
            &self.host.upstream,
            weights.map(|_| self.host.weights.as_slice()),
        )?;
        self.encode_backward(&ctx, &st, deterministic, with_hessian)?;
        self.finish_timing(GpuCall::Backward)?;
        let mut result = [0f32; RESULT_FLOATS];
        self.readback
            .read_into(&ctx, self.bufs.result.buffer(), 0, &mut result)?;
        unpack_result(&result, with_hessian, out);
        let n = st.n as usize;
        if full {
            self.host.grads.resize(n * GRAD_FLOATS, 0.0);
            self.readback
                .read_into(&ctx, self.bufs.grads.buffer(), 0, &mut self.host.grads)?;
            unpack_parameter_gradients(&self.host.grads, n, out);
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

    /// Records and submits every backward dispatch, the reductions included.
    fn encode_backward(
        &mut self,
        ctx: &GpuContext,
        st: &ForwardState,
        deterministic: bool,
        with_hessian: bool,
    ) -> Result<()> {
        let (n, total) = (u64::from(st.n), u64::from(st.intersections));
        ctx.scoped("GPU rasterizer backward", || {
            let b = &self.bufs;
            let back_group = self
                .pipes
                .backward_stage
                .bind(ctx, &mut self.caches.backward, b)?;
            let pb_group = self.pipes.project_backward_stage.bind(
                ctx,
                &mut self.caches.project_backward,
                b,
            )?;
            let ne_group = self.pipes.normal_equations_stage.bind(
                ctx,
                &mut self.caches.normal_equations,
                b,
            )?;
            let plan = reduce_plan(st.n, st.tiles, with_hessian)?;
            write_plan_params(
                ctx,
                &plan,
                self.reduce_slot,
                &mut self.host.reduce_bytes,
                &b.reduce_params,
            );
            let reduce_groups = reduce_groups(
                ctx,
                &mut self.caches.reduce,
                &self.pipes.reduce_stage.layout,
                b,
                self.reduce_slot,
            );
            let mut encoder = new_encoder(ctx, "raster backward");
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
                    ctx,
                    passes.stage(&mut encoder, stage::BACKWARD),
                    &self.pipes.backward,
                    &back_group,
                    0,
                    st.tiles,
                )?;
                dispatch(
                    ctx,
                    passes.stage(&mut encoder, stage::PROJECTION_BACKWARD),
                    &self.pipes.project_backward,
                    &pb_group,
                    0,
                    st.n.div_ceil(WG),
                )?;
                if with_hessian {
                    dispatch(
                        ctx,
                        passes.stage(&mut encoder, stage::NORMAL_EQUATIONS),
                        &self.pipes.twist_rows,
                        &pb_group,
                        0,
                        st.n.div_ceil(WG),
                    )?;
                    dispatch(
                        ctx,
                        passes.stage(&mut encoder, stage::NORMAL_EQUATIONS),
                        &self.pipes.normal_equations,
                        &ne_group,
                        0,
                        st.tiles,
                    )?;
                }
                let pass = passes.stage(&mut encoder, stage::REDUCTIONS);
                encode_plan(
                    pass,
                    &self.pipes.reduce,
                    reduce_groups,
                    &plan,
                    self.reduce_slot,
                );
                passes.end();
            }
            ctx.queue().submit([encoder.finish()]);
            Ok(())
        })
    }
}

/// Uploads the upstream planes (and the `weights` planes) and grows every buffer the backward
/// of `st` writes.
fn reserve_backward(
    ctx: &GpuContext,
    b: &mut RasterBuffers,
    st: &ForwardState,
    deterministic: bool,
    upstream: &[f32],
    weights: Option<&[f32]>,
) -> Result<()> {
    let (n, tiles, total) = (
        u64::from(st.n),
        u64::from(st.tiles),
        u64::from(st.intersections),
    );
    b.upstream.write(ctx, upstream)?;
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
    b.entry_grads.reserve(ctx, entry_bytes)?;
    b.accum.reserve(ctx, accum_bytes)?;
    b.bg_partials.reserve(ctx, bytes(tiles, 12))?;
    b.grads.reserve(ctx, bytes(n, (GRAD_FLOATS * 4) as u64))?;
    b.pose_partials.reserve(ctx, bytes(n, 24))?;
    let groups = |rows: u64| rows.div_ceil(u64::from(REDUCE_ROWS_PER_GROUP));
    b.scratch_pose.reserve(ctx, bytes(groups(n), 24))?;
    b.scratch_bg.reserve(ctx, bytes(groups(tiles), 12))?;
    if let Some(weights) = weights {
        b.weights.write(ctx, weights)?;
        b.twist_rows.reserve(ctx, bytes(n, 36 * 4))?;
        b.ne_partials.reserve(ctx, bytes(tiles, 21 * 4))?;
        b.scratch_ne.reserve(ctx, bytes(groups(tiles), 21 * 4))?;
    }
    b.result.reserve(ctx, (RESULT_FLOATS * 4) as u64)?;
    Ok(())
}
