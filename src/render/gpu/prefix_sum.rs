//! Exclusive prefix sum (scan) of `u32` on the GPU: `output[i] = input[0] + ... + input[i-1]`,
//! wrapping modulo 2^32 like `u32::wrapping_add`.
//!
//! Reduce-then-scan over blocks of 4096 elements (1024 on adapters with under 32 KiB of
//! workgroup memory; see `shaders/prefix_sum.wgsl`): one `reduce` and one `scan_add` dispatch per
//! level, a level per factor of the block size (2 levels up to 16M elements, 3 up to 2^32). Intermediate block sums live in buffers kept between calls, and bind groups are
//! cached while the buffers stay the same.

use bytemuck::{Pod, Zeroable};

use super::GpuContext;
use super::buffers::GrowableBuffer;
use super::kernel::{
    BindGroupCache, Kernel, Stage, block_size, check_u32_buffer, dispatch, storage_binding,
    storage_entry, uniform_slot_binding, uniform_slot_entry, uniform_slot_size,
};
use crate::Result;

const SHADER: &str = include_str!("../../../shaders/prefix_sum.wgsl");

/// Levels needed for the largest `u32` length with the smallest block: 2^32 / 1024^3 = 4
/// elements at the top.
const MAX_LEVELS: usize = 4;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ScanParams {
    n: u32,
    num_blocks: u32,
    has_offsets: u32,
    _pad: u32,
}

/// Per level: the block sums `reduce` writes and their scan (the level above's output).
struct Level {
    sums: GrowableBuffer,
    offsets: GrowableBuffer,
}

/// The element counts of the levels of a scan of `n` elements: `n`, then the block counts,
/// ending with the first that fits one block.
fn level_lengths(n: u32, block: u32) -> Vec<u32> {
    let mut lengths = vec![n];
    let mut len = n;
    while len > block {
        len = len.div_ceil(block);
        lengths.push(len);
    }
    lengths
}

/// An exclusive scan of `u32` with its pipelines and scratch buffers.
pub struct PrefixSum {
    ctx: GpuContext,
    /// Elements per workgroup on this device.
    block: u32,
    stage: Stage,
    reduce: Kernel,
    scan_add: Kernel,
    levels: Vec<Level>,
    params: wgpu::Buffer,
    slot_size: u64,
    /// Length the parameter slots currently describe.
    staged_n: Option<u32>,
    param_bytes: Vec<u8>,
    bind_groups: BindGroupCache,
}

impl PrefixSum {
    /// Compiles the scan's pipelines on `ctx`.
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        let slot_size = uniform_slot_size(ctx, std::mem::size_of::<ScanParams>() as u64);
        let stage = Stage::new(
            ctx,
            "prefix_sum",
            SHADER,
            &[
                uniform_slot_entry(0, std::mem::size_of::<ScanParams>() as u64),
                storage_entry(1, true),
                storage_entry(2, false),
                storage_entry(3, false),
                storage_entry(4, true),
            ],
        )?;
        let reduce = stage.kernel(ctx, "reduce")?;
        let scan_add = stage.kernel(ctx, "scan_add")?;
        let params = ctx.scoped("allocating scan parameters", || {
            Ok(ctx.device().create_buffer(&wgpu::BufferDescriptor {
                label: Some("prefix_sum params"),
                size: slot_size * MAX_LEVELS as u64,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }))
        })?;
        Ok(PrefixSum {
            ctx: ctx.clone(),
            block: block_size(ctx),
            stage,
            reduce,
            scan_add,
            levels: Vec::new(),
            params,
            slot_size,
            staged_n: None,
            param_bytes: vec![0; (slot_size as usize) * MAX_LEVELS],
            bind_groups: BindGroupCache::default(),
        })
    }

    /// Scans `input[0..n]` into `output[0..n]` and submits the work (it does not wait; read the
    /// output back, or submit later work, in queue order). Both buffers need `STORAGE`; they must
    /// be different buffers. Work the caller recorded earlier must already be submitted.
    pub fn exclusive_scan(
        &mut self,
        input: &wgpu::Buffer,
        output: &wgpu::Buffer,
        n: u32,
    ) -> Result<()> {
        let ctx = self.ctx.clone();
        ctx.scoped("prefix sum", || {
            let mut encoder =
                ctx.device()
                    .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                        label: Some("prefix_sum"),
                    });
            {
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("prefix_sum"),
                    timestamp_writes: None,
                });
                self.encode(&mut pass, input, output, n)?;
            }
            ctx.queue().submit([encoder.finish()]);
            Ok(())
        })
    }

    /// Records the scan of `input[0..n]` into `output[0..n]` in `pass`.
    ///
    /// The per-level parameters go through `Queue::write_buffer`, which takes effect at the next
    /// submission: every scan recorded on one instance before a submission must have the same
    /// `n` (the sort records one per digit, all alike). Use one instance per distinct use.
    pub(crate) fn encode(
        &mut self,
        pass: &mut wgpu::ComputePass<'_>,
        input: &wgpu::Buffer,
        output: &wgpu::Buffer,
        n: u32,
    ) -> Result<()> {
        check_u32_buffer(
            &self.ctx,
            "prefix sum input",
            input,
            n,
            wgpu::BufferUsages::STORAGE,
        )?;
        check_u32_buffer(
            &self.ctx,
            "prefix sum output",
            output,
            n,
            wgpu::BufferUsages::STORAGE,
        )?;
        if n == 0 {
            return Ok(());
        }
        let lengths = level_lengths(n, self.block);
        self.prepare_levels(&lengths)?;
        if self.staged_n != Some(n) {
            self.stage_params(&lengths);
            self.staged_n = Some(n);
        }

        let ctx = &self.ctx;
        let top = lengths.len() - 1;
        // Level l reads `input_l` and writes `output_l`; level l + 1 scans level l's block sums.
        let mut key: Vec<&wgpu::Buffer> = vec![input, output];
        for level in &self.levels[..=top] {
            key.push(level.sums.buffer());
            key.push(level.offsets.buffer());
        }
        let levels = &self.levels;
        let (layout, params, slot_size) = (&self.stage.layout, &self.params, self.slot_size);
        let groups = self.bind_groups.get(&key, || {
            (0..=top)
                .map(|l| {
                    let (level_input, level_output) = if l == 0 {
                        (input, output)
                    } else {
                        (levels[l - 1].sums.buffer(), levels[l - 1].offsets.buffer())
                    };
                    let buffers = [
                        level_input,
                        level_output,
                        levels[l].sums.buffer(),
                        levels[l].offsets.buffer(),
                    ];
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
                        label: Some("prefix_sum level"),
                        layout,
                        entries: &entries,
                    })
                })
                .collect()
        });

        let block = self.block;
        let blocks = |l: usize| lengths[l].div_ceil(block);
        let offset = |l: usize| (l as u64 * slot_size) as u32;
        // Up: block sums level by level; the top level fits one block and is scanned alone;
        // down: every level adds the scanned sums of the level above.
        for (l, group) in groups.iter().enumerate().take(top) {
            dispatch(ctx, pass, &self.reduce, group, offset(l), blocks(l))?;
        }
        for (l, group) in groups.iter().enumerate().rev() {
            dispatch(ctx, pass, &self.scan_add, group, offset(l), blocks(l))?;
        }
        Ok(())
    }

    fn prepare_levels(&mut self, lengths: &[u32]) -> Result<()> {
        for (l, &len) in lengths.iter().enumerate() {
            // Level l's block sums: one per block of level l (the top level binds a minimal
            // pair it never touches, so its bind group has two distinct valid buffers).
            let bytes = u64::from(len.div_ceil(self.block)) * 4;
            if l == self.levels.len() {
                let storage = wgpu::BufferUsages::STORAGE;
                self.levels.push(Level {
                    sums: GrowableBuffer::new(&self.ctx, "prefix_sum block sums", storage, bytes)?,
                    offsets: GrowableBuffer::new(
                        &self.ctx,
                        "prefix_sum block offsets",
                        storage,
                        bytes,
                    )?,
                });
            } else {
                self.levels[l].sums.reserve(&self.ctx, bytes)?;
                self.levels[l].offsets.reserve(&self.ctx, bytes)?;
            }
        }
        Ok(())
    }

    fn stage_params(&mut self, lengths: &[u32]) {
        let top = lengths.len() - 1;
        for (l, &n) in lengths.iter().enumerate() {
            let params = ScanParams {
                n,
                num_blocks: n.div_ceil(self.block),
                has_offsets: u32::from(l < top),
                _pad: 0,
            };
            let start = l * self.slot_size as usize;
            self.param_bytes[start..start + std::mem::size_of::<ScanParams>()]
                .copy_from_slice(bytemuck::bytes_of(&params));
        }
        self.ctx
            .queue()
            .write_buffer(&self.params, 0, &self.param_bytes);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_shrink_by_the_block_size_until_one_block() {
        assert_eq!(level_lengths(1, 1024), vec![1]);
        assert_eq!(level_lengths(1024, 1024), vec![1024]);
        assert_eq!(level_lengths(1025, 1024), vec![1025, 2]);
        assert_eq!(level_lengths(1_200_000, 1024), vec![1_200_000, 1172, 2]);
        assert_eq!(level_lengths(1 << 30, 1024), vec![1 << 30, 1 << 20, 1024]);
        assert_eq!(level_lengths(u32::MAX, 1024).len(), MAX_LEVELS);
        assert_eq!(level_lengths(1_200_000, 4096), vec![1_200_000, 293]);
        assert!(level_lengths(u32::MAX, 4096).len() <= MAX_LEVELS);
    }
}
