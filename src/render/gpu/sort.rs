//! A stable GPU radix sort of `(u32 key, u32 value)` pairs, least significant digit first.
//!
//! Each 4-bit digit is one reduce-then-scan round (see `shaders/`):
//! 1. `sort_histogram`: every block of 4096 pairs (1024 on adapters with little workgroup
//!    memory) counts its 16 digit values;
//! 2. [`PrefixSum`] over the digit-major histograms: where each (digit, block) group starts;
//! 3. `sort_scatter`: every block moves its pairs there, ranked in index order (stable).
//!
//! No workgroup waits on another (no decoupled look-back, which needs forward-progress guarantees
//! that mobile GPUs and lavapipe do not give), and no kernel uses subgroup operations, so the
//! result does not depend on the subgroup size. Pairs ping-pong between the caller's buffers and
//! scratch buffers kept by the sorter; an odd number of digits ends with one copy back.
//!
//! `bits` limits the sort to the low bits of the key: the order is the stable order of
//! `key & (2^bits - 1)` and costs `ceil(bits / 4)` rounds. WGSL has no 64-bit integers, so the
//! rasterizer sorts twice instead of once on a `tile | depth` key: by depth (32 bits), then,
//! stably, by tile id with only `ceil(log2(tiles))` bits, which keeps the depth order per tile.

use bytemuck::{Pod, Zeroable};

use super::buffers::GrowableBuffer;
use super::kernel::{
    BindGroupCache, Kernel, Stage, block_size, check_u32_buffer, dispatch, storage_binding,
    storage_entry, uniform_slot_binding, uniform_slot_entry, uniform_slot_size,
};
use super::timing::{GpuTimer, StagePasses, stage};
use super::{GpuContext, PrefixSum};
use crate::{Error, Result};

const HISTOGRAM_SHADER: &str = include_str!("../../../shaders/sort_histogram.wgsl");
const SCATTER_SHADER: &str = include_str!("../../../shaders/sort_scatter.wgsl");

/// Bits per radix digit (`RADIX_BITS` in `shaders/common.wgsl`).
pub const DIGIT_BITS: u32 = 4;
/// Distinct digit values.
const RADIX: u32 = 1 << DIGIT_BITS;
/// The widest key.
pub const MAX_KEY_BITS: u32 = 32;
const MAX_PASSES: usize = (MAX_KEY_BITS / DIGIT_BITS) as usize;

#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Pod, Zeroable)]
struct SortParams {
    n: u32,
    num_blocks: u32,
    shift: u32,
    digit_mask: u32,
}

/// The parameters of every digit round of a sort of `n` keys on their low `bits`, in blocks of
/// `block` keys.
fn pass_params(n: u32, bits: u32, block: u32) -> impl Iterator<Item = SortParams> {
    let num_blocks = n.div_ceil(block);
    (0..bits.div_ceil(DIGIT_BITS)).map(move |p| {
        let shift = p * DIGIT_BITS;
        let width = (bits - shift).min(DIGIT_BITS);
        SortParams {
            n,
            num_blocks,
            shift,
            digit_mask: (1 << width) - 1,
        }
    })
}

/// A stable key-value radix sorter with its pipelines and scratch buffers (reused across calls).
pub struct RadixSort {
    ctx: GpuContext,
    /// Keys per workgroup on this device.
    block: u32,
    histogram_stage: Stage,
    histogram: Kernel,
    scatter_stage: Stage,
    scatter: Kernel,
    scan: PrefixSum,
    scratch_keys: GrowableBuffer,
    scratch_values: GrowableBuffer,
    histograms: GrowableBuffer,
    offsets: GrowableBuffer,
    params: wgpu::Buffer,
    slot_size: u64,
    param_bytes: Vec<u8>,
    bind_groups: BindGroupCache,
}

impl RadixSort {
    /// Compiles the sort's pipelines on `ctx`.
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        let param_size = std::mem::size_of::<SortParams>() as u64;
        let slot_size = uniform_slot_size(ctx, param_size);
        let histogram_stage = Stage::new(
            ctx,
            "sort_histogram",
            HISTOGRAM_SHADER,
            &[
                uniform_slot_entry(0, param_size),
                storage_entry(1, true),
                storage_entry(2, false),
            ],
        )?;
        let scatter_stage = Stage::new(
            ctx,
            "sort_scatter",
            SCATTER_SHADER,
            &[
                uniform_slot_entry(0, param_size),
                storage_entry(1, true),
                storage_entry(2, true),
                storage_entry(3, true),
                storage_entry(4, false),
                storage_entry(5, false),
            ],
        )?;
        let histogram = histogram_stage.kernel(ctx, "main")?;
        let scatter = scatter_stage.kernel(ctx, "main")?;
        let storage = wgpu::BufferUsages::STORAGE;
        let params = ctx.scoped("allocating sort parameters", || {
            Ok(ctx.device().create_buffer(&wgpu::BufferDescriptor {
                label: Some("radix_sort params"),
                size: slot_size * MAX_PASSES as u64,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }))
        })?;
        Ok(RadixSort {
            scan: PrefixSum::new(ctx)?,
            scratch_keys: GrowableBuffer::new(ctx, "radix_sort scratch keys", storage, 0)?,
            scratch_values: GrowableBuffer::new(ctx, "radix_sort scratch values", storage, 0)?,
            histograms: GrowableBuffer::new(ctx, "radix_sort histograms", storage, 0)?,
            offsets: GrowableBuffer::new(ctx, "radix_sort digit offsets", storage, 0)?,
            ctx: ctx.clone(),
            block: block_size(ctx),
            histogram_stage,
            histogram,
            scatter_stage,
            scatter,
            params,
            slot_size,
            param_bytes: vec![0; slot_size as usize * MAX_PASSES],
            bind_groups: BindGroupCache::default(),
        })
    }

    /// Digit rounds a sort on `bits` key bits takes.
    pub fn passes(bits: u32) -> u32 {
        bits.min(MAX_KEY_BITS).div_ceil(DIGIT_BITS)
    }

    /// Sorts the first `n` pairs of `keys` / `values` in place, stably, by the low `bits` bits of
    /// the key (0..=32), and submits the work (it does not wait: read back, or submit later work,
    /// in queue order; work the caller recorded earlier must already be submitted).
    ///
    /// Both buffers need `STORAGE | COPY_DST` and at least `4 n` bytes, and must be distinct.
    /// Keys move whole: bits above `bits` travel with the key but do not affect the order.
    pub fn sort_pairs(
        &mut self,
        keys: &wgpu::Buffer,
        values: &wgpu::Buffer,
        n: u32,
        bits: u32,
    ) -> Result<()> {
        self.sort_pairs_timed(keys, values, n, bits, None)
    }

    /// [`RadixSort::sort_pairs`] whose compute pass (if any runs) writes its timestamps as
    /// stage [`stage::SORT`] of `timer`, when that is enabled.
    pub(crate) fn sort_pairs_timed(
        &mut self,
        keys: &wgpu::Buffer,
        values: &wgpu::Buffer,
        n: u32,
        bits: u32,
        timer: Option<&mut GpuTimer>,
    ) -> Result<()> {
        if bits > MAX_KEY_BITS {
            return Err(Error::invalid(
                "radix sort bits",
                format!("{bits} > {MAX_KEY_BITS}"),
            ));
        }
        if keys == values {
            return Err(Error::invalid(
                "radix sort buffers",
                "keys and values are the same buffer",
            ));
        }
        let usage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST;
        check_u32_buffer(&self.ctx, "radix sort keys", keys, n, usage)?;
        check_u32_buffer(&self.ctx, "radix sort values", values, n, usage)?;
        if n <= 1 || bits == 0 {
            return Ok(());
        }
        let ctx = self.ctx.clone();
        ctx.scoped("radix sort", || {
            self.record_and_submit(keys, values, n, bits, timer)
        })
    }

    fn record_and_submit(
        &mut self,
        keys: &wgpu::Buffer,
        values: &wgpu::Buffer,
        n: u32,
        bits: u32,
        timer: Option<&mut GpuTimer>,
    ) -> Result<()> {
        let ctx = &self.ctx;
        let num_blocks = n.div_ceil(self.block);
        let histogram_len = RADIX * num_blocks;
        let bytes = u64::from(n) * 4;
        self.scratch_keys.reserve(ctx, bytes)?;
        self.scratch_values.reserve(ctx, bytes)?;
        self.histograms.reserve(ctx, u64::from(histogram_len) * 4)?;
        self.offsets.reserve(ctx, u64::from(histogram_len) * 4)?;

        let mut passes = 0usize;
        for (p, params) in pass_params(n, bits, self.block).enumerate() {
            let start = p * self.slot_size as usize;
            self.param_bytes[start..start + std::mem::size_of::<SortParams>()]
                .copy_from_slice(bytemuck::bytes_of(&params));
            passes = p + 1;
        }
        let used = passes * self.slot_size as usize;
        ctx.queue()
            .write_buffer(&self.params, 0, &self.param_bytes[..used]);

        let (scratch_keys, scratch_values) =
            (self.scratch_keys.buffer(), self.scratch_values.buffer());
        let (histograms, offsets) = (self.histograms.buffer(), self.offsets.buffer());
        let key = [
            keys,
            values,
            scratch_keys,
            scratch_values,
            histograms,
            offsets,
        ];
        let (params, slot_size) = (&self.params, self.slot_size);
        let (histogram_layout, scatter_layout) =
            (&self.histogram_stage.layout, &self.scatter_stage.layout);
        let groups = self.bind_groups.get(&key, || {
            let bind = |layout: &wgpu::BindGroupLayout, buffers: &[&wgpu::Buffer]| {
                let mut entries = vec![wgpu::BindGroupEntry {
                    binding: 0,
                    resource: uniform_slot_binding(params, slot_size),
                }];
                entries.extend(buffers.iter().zip(1u32..).map(|(b, binding)| {
                    wgpu::BindGroupEntry {
                        binding,
                        resource: storage_binding(ctx, b),
                    }
                }));
                ctx.device().create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("radix_sort"),
                    layout,
                    entries: &entries,
                })
            };
            vec![
                // Even rounds read the caller's buffers, odd rounds the scratch ones.
                bind(histogram_layout, &[keys, histograms]),
                bind(histogram_layout, &[scratch_keys, histograms]),
                bind(
                    scatter_layout,
                    &[keys, values, offsets, scratch_keys, scratch_values],
                ),
                bind(
                    scatter_layout,
                    &[scratch_keys, scratch_values, offsets, keys, values],
                ),
            ]
        });

        let mut encoder = ctx
            .device()
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("radix_sort"),
            });
        {
            let mut passes_of = StagePasses::new("radix_sort", timer);
            let pass = passes_of.stage(&mut encoder, stage::SORT);
            for p in 0..passes {
                let offset = (p as u64 * slot_size) as u32;
                let parity = p % 2;
                dispatch(
                    ctx,
                    pass,
                    &self.histogram,
                    &groups[parity],
                    offset,
                    num_blocks,
                )?;
                self.scan.encode(pass, histograms, offsets, histogram_len)?;
                dispatch(
                    ctx,
                    pass,
                    &self.scatter,
                    &groups[2 + parity],
                    offset,
                    num_blocks,
                )?;
            }
        }
        if passes % 2 == 1 {
            encoder.copy_buffer_to_buffer(scratch_keys, 0, keys, 0, bytes);
            encoder.copy_buffer_to_buffer(scratch_values, 0, values, 0, bytes);
        }
        ctx.queue().submit([encoder.finish()]);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounds_cover_the_bits_with_a_narrow_last_digit() {
        let p: Vec<SortParams> = pass_params(5000, 10, 1024).collect();
        assert_eq!(p.len(), 3);
        assert_eq!((p[0].shift, p[0].digit_mask), (0, 0xf));
        assert_eq!((p[1].shift, p[1].digit_mask), (4, 0xf));
        assert_eq!((p[2].shift, p[2].digit_mask), (8, 0x3));
        assert!(p.iter().all(|q| q.n == 5000 && q.num_blocks == 5));
        let full: Vec<SortParams> = pass_params(1, 32, 4096).collect();
        assert_eq!(full.len(), MAX_PASSES);
        assert_eq!((full[7].shift, full[7].digit_mask), (28, 0xf));
        assert_eq!(pass_params(10, 0, 4096).count(), 0);
        assert_eq!(
            pass_params(10, 1, 4096)
                .map(|q| q.digit_mask)
                .collect::<Vec<_>>(),
            vec![1]
        );
    }

    #[test]
    fn the_rounds_masks_select_exactly_the_low_bits() {
        for bits in 0..=MAX_KEY_BITS {
            let covered = pass_params(1, bits, 4096)
                .fold(0u64, |acc, q| acc | (u64::from(q.digit_mask) << q.shift));
            assert_eq!(covered, (1u64 << bits) - 1, "bits {bits}");
            assert_eq!(
                RadixSort::passes(bits) as usize,
                pass_params(1, bits, 4096).count()
            );
        }
    }
}
