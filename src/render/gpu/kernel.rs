//! Compute-pipeline plumbing shared by the GPU stages: WGSL composition, explicit bind-group
//! layouts, uniform slots and dispatch grids.
//!
//! Layouts are always explicit: wgpu's automatic layout drops the bindings an entry point does
//! not use, which makes one bind group unusable across the entry points of a stage.
//!
//! A stage can declare its bindings once, as a table of [`Binding`]s (index, the buffer's role,
//! [`Access`]): [`Stage::with_bindings`] makes the layout from it and [`bind_declared`] the bind
//! group, so the two cannot disagree; the shader's `@binding` lines are the only other copy
//! (the rasterizer's tables are checked against them in `pipelines`' tests).

use std::num::NonZeroU64;

use super::GpuContext;
use crate::{Error, Result};

/// Constants and workgroup helpers every stage shares, prepended to the stage's own source
/// (WGSL has no include mechanism).
const COMMON_WGSL: &str = include_str!("../../../shaders/common.wgsl");

/// Threads per workgroup of every stage (`WORKGROUP_SIZE` in `common.wgsl`).
pub(crate) const WORKGROUP_SIZE: u32 = 256;

/// The line of `common.wgsl` that [`Stage::new`] rewrites for adapters with little workgroup
/// memory.
const ELEMENTS_PER_THREAD_LINE: &str = "const ELEMENTS_PER_THREAD: u32 = 16u;";

/// Workgroup memory the 16-elements-per-thread block needs (~25 KiB, see `common.wgsl`), rounded
/// up to the value adapters report.
const WIDE_BLOCK_WORKGROUP_BYTES: u32 = 32 * 1024;

/// Elements per thread of the scan and sort stages on this device: 16, or 4 where workgroup
/// memory is below 32 KiB (4 fits the 16 KiB WebGPU guarantees).
pub(crate) fn elements_per_thread(ctx: &GpuContext) -> u32 {
    if ctx.capabilities().max_workgroup_storage_bytes >= WIDE_BLOCK_WORKGROUP_BYTES {
        16
    } else {
        4
    }
}

/// Elements one workgroup of the scan and the sort handles on this device.
pub(crate) fn block_size(ctx: &GpuContext) -> u32 {
    WORKGROUP_SIZE * elements_per_thread(ctx)
}

/// `common.wgsl` followed by `source`, with the block size of this device.
fn compose(ctx: &GpuContext, source: &str) -> String {
    let common = COMMON_WGSL.replacen(
        ELEMENTS_PER_THREAD_LINE,
        &format!(
            "const ELEMENTS_PER_THREAD: u32 = {}u;",
            elements_per_thread(ctx)
        ),
        1,
    );
    format!("{common}\n{source}")
}

/// How a stage's shader declares one binding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Access {
    /// `var<uniform>` of a `bytes`-wide struct, one slot of a buffer picked by dynamic offset.
    Uniform { bytes: u64 },
    /// `var<storage, read>` of an array of `element_bytes`-wide elements.
    Read { element_bytes: u64 },
    /// `var<storage, read_write>` of an array of `element_bytes`-wide elements.
    ReadWrite { element_bytes: u64 },
}

/// One binding of a stage's table: its `@binding` index, which buffer it binds (`R`: the
/// stage's buffer roles) and how the shader accesses it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Binding<R> {
    pub index: u32,
    pub role: R,
    pub access: Access,
}

impl<R> Binding<R> {
    /// A uniform of `bytes` at `index`.
    pub const fn uniform(index: u32, role: R, bytes: u64) -> Self {
        Binding {
            index,
            role,
            access: Access::Uniform { bytes },
        }
    }

    /// A read-only storage array at `index`.
    pub const fn read(index: u32, role: R, element_bytes: u64) -> Self {
        Binding {
            index,
            role,
            access: Access::Read { element_bytes },
        }
    }

    /// A read-write storage array at `index`.
    pub const fn read_write(index: u32, role: R, element_bytes: u64) -> Self {
        Binding {
            index,
            role,
            access: Access::ReadWrite { element_bytes },
        }
    }

    /// The layout entry: uniforms with a dynamic offset, storage arrays whose minimum binding
    /// size is one element.
    pub fn layout_entry(&self) -> wgpu::BindGroupLayoutEntry {
        match self.access {
            Access::Uniform { bytes } => uniform_slot_entry(self.index, bytes),
            Access::Read { element_bytes } => storage_array_entry(self.index, true, element_bytes),
            Access::ReadWrite { element_bytes } => {
                storage_array_entry(self.index, false, element_bytes)
            }
        }
    }
}

/// The bind group of a stage declared by `bindings`, from the cache while the buffers
/// `buffer(role)` binds stay the same. Uniforms bind one `uniform_slot_bytes` slot, storage
/// buffers as [`storage_binding`].
pub(crate) fn bind_declared<'a, R: Copy>(
    ctx: &GpuContext,
    cache: &mut BindGroupCache,
    layout: &wgpu::BindGroupLayout,
    label: &str,
    bindings: &[Binding<R>],
    uniform_slot_bytes: u64,
    buffer: impl Fn(R) -> &'a wgpu::Buffer,
) -> Result<wgpu::BindGroup> {
    let groups = cache.get_keyed(bindings.iter().map(|b| buffer(b.role)), || {
        vec![declared_group(
            ctx,
            layout,
            label,
            bindings,
            uniform_slot_bytes,
            &buffer,
        )]
    });
    groups
        .first()
        .cloned()
        .ok_or_else(|| Error::Gpu("bind group cache returned no group".into()))
}

/// A new bind group of a stage declared by `bindings` (see [`bind_declared`]).
pub(crate) fn declared_group<'a, R: Copy>(
    ctx: &GpuContext,
    layout: &wgpu::BindGroupLayout,
    label: &str,
    bindings: &[Binding<R>],
    uniform_slot_bytes: u64,
    buffer: &impl Fn(R) -> &'a wgpu::Buffer,
) -> wgpu::BindGroup {
    let entries: Vec<wgpu::BindGroupEntry<'_>> = bindings
        .iter()
        .map(|b| wgpu::BindGroupEntry {
            binding: b.index,
            resource: match b.access {
                Access::Uniform { .. } => uniform_slot_binding(buffer(b.role), uniform_slot_bytes),
                Access::Read { .. } | Access::ReadWrite { .. } => {
                    storage_binding(ctx, buffer(b.role))
                }
            },
        })
        .collect();
    ctx.device().create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some(label),
        layout,
        entries: &entries,
    })
}

/// One entry point of a WGSL stage with its pipeline.
pub(crate) struct Kernel {
    pub pipeline: wgpu::ComputePipeline,
}

/// A WGSL stage: its module (with `common.wgsl` prepended) and the one bind-group layout all its
/// entry points share.
pub(crate) struct Stage {
    module: wgpu::ShaderModule,
    pub layout: wgpu::BindGroupLayout,
    pipeline_layout: wgpu::PipelineLayout,
    label: &'static str,
}

impl Stage {
    /// Compiles `source` (a file of `shaders/`) with its layout `entries`.
    pub fn new(
        ctx: &GpuContext,
        label: &'static str,
        source: &str,
        entries: &[wgpu::BindGroupLayoutEntry],
    ) -> Result<Self> {
        ctx.scoped(&format!("compiling shader stage '{label}'"), || {
            let device = ctx.device();
            let code = compose(ctx, source);
            let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(label),
                source: wgpu::ShaderSource::Wgsl(code.into()),
            });
            let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some(label),
                entries,
            });
            let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some(label),
                bind_group_layouts: &[Some(&layout)],
                immediate_size: 0,
            });
            Ok(Stage {
                module,
                layout,
                pipeline_layout,
                label,
            })
        })
    }

    /// Compiles `source` with the layout its binding table declares.
    pub fn with_bindings<R>(
        ctx: &GpuContext,
        label: &'static str,
        source: &str,
        bindings: &[Binding<R>],
    ) -> Result<Self> {
        let entries: Vec<_> = bindings.iter().map(Binding::layout_entry).collect();
        Self::new(ctx, label, source, &entries)
    }

    /// The pipeline of entry point `entry`.
    pub fn kernel(&self, ctx: &GpuContext, entry: &str) -> Result<Kernel> {
        ctx.scoped(
            &format!("creating pipeline '{}::{entry}'", self.label),
            || {
                let pipeline =
                    ctx.device()
                        .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                            label: Some(entry),
                            layout: Some(&self.pipeline_layout),
                            module: &self.module,
                            entry_point: Some(entry),
                            compilation_options: wgpu::PipelineCompilationOptions::default(),
                            cache: None,
                        });
                Ok(Kernel { pipeline })
            },
        )
    }
}

/// Bind groups kept between calls while the buffers they bind stay the same.
///
/// The key is the list of bound buffers (wgpu buffers compare by identity), so a caller passing
/// other buffers, or a [`super::GrowableBuffer`] that reallocated, rebuilds them; the steady state
/// creates nothing.
#[derive(Default)]
pub(crate) struct BindGroupCache {
    key: Vec<wgpu::Buffer>,
    groups: Vec<wgpu::BindGroup>,
}

impl BindGroupCache {
    /// The cached groups when `key` matches, else those `build` makes (and caches).
    pub fn get(
        &mut self,
        key: &[&wgpu::Buffer],
        build: impl FnOnce() -> Vec<wgpu::BindGroup>,
    ) -> &[wgpu::BindGroup] {
        self.get_keyed(key.iter().copied(), build)
    }

    /// [`BindGroupCache::get`] with the key as an iterator (no key array to build).
    pub fn get_keyed<'a>(
        &mut self,
        key: impl ExactSizeIterator<Item = &'a wgpu::Buffer> + Clone,
        build: impl FnOnce() -> Vec<wgpu::BindGroup>,
    ) -> &[wgpu::BindGroup] {
        let hit =
            self.key.len() == key.len() && self.key.iter().zip(key.clone()).all(|(a, b)| a == b);
        if !hit {
            self.groups = build();
            self.key = key.cloned().collect();
        }
        &self.groups
    }
}

/// A storage-buffer layout entry for compute.
pub(crate) fn storage_entry(binding: u32, read_only: bool) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Storage { read_only },
            has_dynamic_offset: false,
            min_binding_size: NonZeroU64::new(4),
        },
        count: None,
    }
}

/// A storage-buffer layout entry for compute of an array whose element is `element_bytes` wide
/// (the minimum binding size covers one element).
pub(crate) fn storage_array_entry(
    binding: u32,
    read_only: bool,
    element_bytes: u64,
) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Storage { read_only },
            has_dynamic_offset: false,
            min_binding_size: NonZeroU64::new(element_bytes),
        },
        count: None,
    }
}

/// A uniform layout entry with a dynamic offset: one buffer holds the parameters of every
/// dispatch of a call, one aligned slot each, and the bind group is the same for all of them.
pub(crate) fn uniform_slot_entry(binding: u32, size: u64) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Uniform,
            has_dynamic_offset: true,
            min_binding_size: NonZeroU64::new(size),
        },
        count: None,
    }
}

/// Size of one uniform slot holding `param_bytes`, honouring the dynamic-offset alignment.
pub(crate) fn uniform_slot_size(ctx: &GpuContext, param_bytes: u64) -> u64 {
    let align = u64::from(ctx.capabilities().min_uniform_buffer_offset_alignment).max(16);
    param_bytes.div_ceil(align) * align
}

/// The binding of a caller's buffer as a storage binding, capped at the adapter's binding limit
/// (the kernels only index below their element count, which the caller checked fits).
pub(crate) fn storage_binding<'a>(
    ctx: &GpuContext,
    buffer: &'a wgpu::Buffer,
) -> wgpu::BindingResource<'a> {
    let size = buffer.size().min(ctx.capabilities().storage_buffer_limit()) & !3;
    wgpu::BindingResource::Buffer(wgpu::BufferBinding {
        buffer,
        offset: 0,
        size: NonZeroU64::new(size),
    })
}

/// A uniform binding of one `slot_size` slot of `buffer` (the slot is picked by dynamic offset).
pub(crate) fn uniform_slot_binding(
    buffer: &wgpu::Buffer,
    slot_size: u64,
) -> wgpu::BindingResource<'_> {
    wgpu::BindingResource::Buffer(wgpu::BufferBinding {
        buffer,
        offset: 0,
        size: NonZeroU64::new(slot_size),
    })
}

/// Checks that `buffer` can hold `n` `u32` as a storage binding with `usage`.
pub(crate) fn check_u32_buffer(
    ctx: &GpuContext,
    what: &str,
    buffer: &wgpu::Buffer,
    n: u32,
    usage: wgpu::BufferUsages,
) -> Result<()> {
    if !buffer.usage().contains(usage) {
        return Err(Error::invalid(
            what,
            format!("buffer usage {:?} lacks {usage:?}", buffer.usage()),
        ));
    }
    let needed = u64::from(n) * 4;
    if buffer.size() < needed {
        return Err(Error::size_mismatch(
            what,
            format!(">= {needed} bytes"),
            buffer.size(),
        ));
    }
    let limit = ctx.capabilities().storage_buffer_limit();
    if needed > limit {
        return Err(Error::BudgetExceeded {
            what: format!("{what} (adapter max_storage_buffer_binding_size)"),
            requested: needed,
            limit,
        });
    }
    Ok(())
}

/// The dispatch grid `(x, y)` for `groups` workgroups when one dimension holds at most
/// `max_per_dimension`: shaders index the workgroup as `x + y * num_workgroups.x` and skip the
/// `x * y - groups` surplus. Errors when even the square grid does not fit.
pub fn workgroup_grid(groups: u32, max_per_dimension: u32) -> Result<(u32, u32)> {
    if max_per_dimension == 0 {
        return Err(Error::invalid(
            "max_compute_workgroups_per_dimension",
            "is 0",
        ));
    }
    if groups <= max_per_dimension {
        return Ok((groups, 1));
    }
    let y = groups.div_ceil(max_per_dimension);
    if y > max_per_dimension {
        return Err(Error::BudgetExceeded {
            what: "compute workgroups in one dispatch".into(),
            requested: u64::from(groups),
            limit: u64::from(max_per_dimension) * u64::from(max_per_dimension),
        });
    }
    // Spread evenly so the surplus is less than one row.
    Ok((groups.div_ceil(y), y))
}

/// Records one dispatch of `kernel` over `groups` workgroups with `bind_group` at `offset`.
pub(crate) fn dispatch(
    ctx: &GpuContext,
    pass: &mut wgpu::ComputePass<'_>,
    kernel: &Kernel,
    bind_group: &wgpu::BindGroup,
    uniform_offset: u32,
    groups: u32,
) -> Result<()> {
    let (x, y) = workgroup_grid(groups, ctx.capabilities().max_workgroups_per_dimension)?;
    pass.set_pipeline(&kernel.pipeline);
    pass.set_bind_group(0, bind_group, &[uniform_offset]);
    pass.dispatch_workgroups(x, y, 1);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_is_one_dimensional_up_to_the_limit() {
        assert_eq!(workgroup_grid(0, 65535).ok(), Some((0, 1)));
        assert_eq!(workgroup_grid(1, 65535).ok(), Some((1, 1)));
        assert_eq!(workgroup_grid(65535, 65535).ok(), Some((65535, 1)));
    }

    #[test]
    fn grid_covers_every_group_with_less_than_a_row_of_surplus() {
        for (groups, max) in [
            (65536, 65535),
            (200_000, 65535),
            (1_000_003, 65535),
            (15, 4),
            (16, 4),
        ] {
            let Ok((x, y)) = workgroup_grid(groups, max) else {
                panic!("grid for {groups} / {max} failed");
            };
            assert!(x <= max && y <= max, "{groups}: ({x}, {y})");
            let cover = u64::from(x) * u64::from(y);
            assert!(cover >= u64::from(groups), "{groups}: ({x}, {y})");
            assert!(
                cover - u64::from(groups) < u64::from(x),
                "{groups}: ({x}, {y})"
            );
        }
    }

    #[test]
    fn grid_beyond_the_square_is_an_error() {
        assert!(workgroup_grid(17, 4).is_err());
        assert!(workgroup_grid(16, 4).is_ok());
        assert!(workgroup_grid(1, 0).is_err());
    }

    #[test]
    fn rust_constants_match_the_wgsl_ones() {
        let value = |name: &str| -> Option<u32> {
            let line = COMMON_WGSL
                .lines()
                .find(|l| l.trim_start().starts_with(&format!("const {name}:")))?;
            let rhs = line.split('=').nth(1)?;
            rhs.trim()
                .trim_end_matches(';')
                .trim_end_matches('u')
                .parse()
                .ok()
        };
        assert_eq!(value("WORKGROUP_SIZE"), Some(WORKGROUP_SIZE));
        assert_eq!(
            value("RADIX_BITS"),
            Some(crate::render::gpu::sort::DIGIT_BITS)
        );
        // The line the host rewrites exists exactly once.
        assert_eq!(COMMON_WGSL.matches(ELEMENTS_PER_THREAD_LINE).count(), 1);
    }
}
