//! The fixed-order reductions of a backward (`reduce.wgsl`): the per-Gaussian twist partials,
//! the per-tile background partials and, for the normal equations, the per-tile `J^T W J`
//! partials are summed into one small result buffer, so a pose-only request reads back a few
//! floats. The GPU counterpart of the CPU backward's per-band sums.
//!
//! Each matrix of rows is summed by one dispatch when it fits one workgroup's
//! [`REDUCE_ROWS_PER_GROUP`] rows, else by two (rows to per-workgroup scratch, scratch to the
//! result); every dispatch has its own uniform slot and its own (input, output) bind group.

use bytemuck::{Pod, Zeroable};

use super::GpuContext;
use super::kernel::{BindGroupCache, Kernel, declared_group};
use super::pipelines::{REDUCE_BINDINGS, ReduceBinding};
use super::raster_buffers::{RasterBuffer, RasterBuffers};
use crate::error::{Error, Result};
use crate::render::Gradients;

/// Rows one `reduce` workgroup sums (two dispatches cover 4096^2 rows).
pub(crate) const REDUCE_ROWS_PER_GROUP: u32 = 4096;
/// Offsets into the result buffer: twist (6), background (3).
const RESULT_POSE: u32 = 0;
const RESULT_BACKGROUND: u32 = 8;
/// Upper triangle of `J^T W J` (21).
const RESULT_HESSIAN: u32 = 12;
/// Floats of the result buffer.
pub(crate) const RESULT_FLOATS: usize = 36;

/// The `ReduceParams` uniform of `reduce.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub(crate) struct ReduceParams {
    pub rows: u32,
    pub cols: u32,
    pub rows_per_group: u32,
    pub out_offset: u32,
}

/// Which (input, output) pair a reduction dispatch binds (index into the cached groups).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ReduceIo {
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

impl ReduceIo {
    /// Every pair, in the order of their discriminants (the cached groups' order).
    const ALL: [ReduceIo; 9] = [
        ReduceIo::PoseToScratch,
        ReduceIo::PoseToResult,
        ReduceIo::PoseScratchToResult,
        ReduceIo::BackgroundToScratch,
        ReduceIo::BackgroundToResult,
        ReduceIo::BackgroundScratchToResult,
        ReduceIo::HessianToScratch,
        ReduceIo::HessianToResult,
        ReduceIo::HessianScratchToResult,
    ];

    /// The (input, output) buffers.
    fn buffers(self) -> (RasterBuffer, RasterBuffer) {
        use RasterBuffer as B;
        match self {
            ReduceIo::PoseToScratch => (B::PosePartials, B::ScratchPose),
            ReduceIo::PoseToResult => (B::PosePartials, B::Result),
            ReduceIo::PoseScratchToResult => (B::ScratchPose, B::Result),
            ReduceIo::BackgroundToScratch => (B::BgPartials, B::ScratchBg),
            ReduceIo::BackgroundToResult => (B::BgPartials, B::Result),
            ReduceIo::BackgroundScratchToResult => (B::ScratchBg, B::Result),
            ReduceIo::HessianToScratch => (B::NePartials, B::ScratchNe),
            ReduceIo::HessianToResult => (B::NePartials, B::Result),
            ReduceIo::HessianScratchToResult => (B::ScratchNe, B::Result),
        }
    }
}

/// The storage buffers the reductions bind: the key of their cached bind groups.
const REDUCE_BUFFERS: [RasterBuffer; 7] = [
    RasterBuffer::PosePartials,
    RasterBuffer::BgPartials,
    RasterBuffer::ScratchPose,
    RasterBuffer::ScratchBg,
    RasterBuffer::Result,
    RasterBuffer::NePartials,
    RasterBuffer::ScratchNe,
];

/// One dispatch of `reduce.wgsl`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ReduceStep {
    pub io: ReduceIo,
    pub groups: u32,
    pub params: ReduceParams,
}

/// The dispatches that sum `n` twist rows, `tiles` background rows and, `with_hessian`,
/// `tiles` rows of `J^T W J` into the result buffer: one per matrix when it fits one
/// workgroup, else two.
pub(crate) fn reduce_plan(n: u32, tiles: u32, with_hessian: bool) -> Result<Vec<ReduceStep>> {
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

/// Writes the uniform slot of every step of `plan` (`slot` bytes apart) to `reduce_params`,
/// staged in `scratch`.
pub(crate) fn write_plan_params(
    ctx: &GpuContext,
    plan: &[ReduceStep],
    slot: u64,
    scratch: &mut Vec<u8>,
    reduce_params: &wgpu::Buffer,
) {
    let slot = slot as usize;
    scratch.clear();
    scratch.resize(slot * plan.len(), 0);
    for (k, step) in plan.iter().enumerate() {
        scratch[k * slot..k * slot + std::mem::size_of::<ReduceParams>()]
            .copy_from_slice(bytemuck::bytes_of(&step.params));
    }
    ctx.queue().write_buffer(reduce_params, 0, scratch);
}

/// The bind group of every [`ReduceIo`] (indexed by it), from `cache` while the buffers are
/// the same.
pub(crate) fn reduce_groups<'c>(
    ctx: &GpuContext,
    cache: &'c mut BindGroupCache,
    layout: &wgpu::BindGroupLayout,
    bufs: &RasterBuffers,
    slot: u64,
) -> &'c [wgpu::BindGroup] {
    cache.get_keyed(REDUCE_BUFFERS.iter().map(|&b| bufs.buffer(b)), || {
        ReduceIo::ALL
            .iter()
            .map(|io| {
                let (input, output) = io.buffers();
                let buffer = |binding| match binding {
                    ReduceBinding::Params => &bufs.reduce_params,
                    ReduceBinding::Input => bufs.buffer(input),
                    ReduceBinding::Output => bufs.buffer(output),
                };
                declared_group(ctx, layout, "raster reduce", REDUCE_BINDINGS, slot, &buffer)
            })
            .collect()
    })
}

/// Records the dispatches of `plan` into `pass`, step `k` with uniform slot `k`.
pub(crate) fn encode_plan(
    pass: &mut wgpu::ComputePass<'_>,
    kernel: &Kernel,
    groups: &[wgpu::BindGroup],
    plan: &[ReduceStep],
    slot: u64,
) {
    for (k, step) in plan.iter().enumerate() {
        pass.set_pipeline(&kernel.pipeline);
        pass.set_bind_group(0, &groups[step.io as usize], &[(k as u64 * slot) as u32]);
        pass.dispatch_workgroups(step.groups, step.params.cols, 1);
    }
}

/// The twist, background and (`with_hessian`) `J^T W J` of a read-back result buffer, into
/// `out`.
pub(crate) fn unpack_result(
    result: &[f32; RESULT_FLOATS],
    with_hessian: bool,
    out: &mut Gradients,
) {
    let p = RESULT_POSE as usize;
    let bgo = RESULT_BACKGROUND as usize;
    out.pose = nalgebra::Vector6::from_fn(|i, _| f64::from(result[p + i]));
    out.background = [
        f64::from(result[bgo]),
        f64::from(result[bgo + 1]),
        f64::from(result[bgo + 2]),
    ];
    out.pose_hessian = with_hessian.then(|| {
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
}

#[cfg(test)]
mod tests {
    use super::*;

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

    #[test]
    fn every_pair_is_listed_at_its_index() {
        for (i, io) in ReduceIo::ALL.iter().enumerate() {
            assert_eq!(*io as usize, i, "{io:?}");
            let (input, output) = io.buffers();
            assert!(REDUCE_BUFFERS.contains(&input) && REDUCE_BUFFERS.contains(&output));
        }
    }
}
