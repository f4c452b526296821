//! The rasterizer's compute stages: one WGSL file each (see `shaders/`), compiled once per
//! [`super::GpuRasterizer`] with explicit bind-group layouts.
//!
//! Binding numbers here mirror the `@binding` lines of the shaders; a layout that disagrees with
//! its shader fails pipeline creation, which the lavapipe tests exercise for every stage.

use std::num::NonZeroU64;

use super::GpuContext;
use super::kernel::{Kernel, Stage, uniform_slot_entry};
use crate::{Error, Result};

const PROJECT: &str = include_str!("../../../shaders/project.wgsl");
const EMIT_KEYS: &str = include_str!("../../../shaders/emit_keys.wgsl");
const TILE_RANGES: &str = include_str!("../../../shaders/tile_ranges.wgsl");
const RASTERIZE: &str = include_str!("../../../shaders/rasterize.wgsl");
const RASTERIZE_BACKWARD: &str = include_str!("../../../shaders/rasterize_backward.wgsl");
const PROJECT_BACKWARD: &str = include_str!("../../../shaders/project_backward.wgsl");
const REDUCE: &str = include_str!("../../../shaders/reduce.wgsl");
const NORMAL_EQUATIONS: &str = include_str!("../../../shaders/normal_equations.wgsl");

/// Bytes of the `Frame` uniform (`common.wgsl`): 9 vec4.
pub(crate) const FRAME_BYTES: u64 = 144;
/// Bytes of the `ReduceParams` uniform (`reduce.wgsl`).
pub(crate) const REDUCE_PARAMS_BYTES: u64 = 16;

/// A storage binding of an array whose element is `element_bytes` wide (the minimum binding
/// size must cover one element).
fn storage(binding: u32, read_only: bool, element_bytes: u64) -> wgpu::BindGroupLayoutEntry {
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

const RO: bool = true;
const RW: bool = false;
const WORD: u64 = 4;
const VEC2: u64 = 8;
const VEC4: u64 = 16;

/// The backward raster source with native `atomic<f32>` accumulation instead of the CAS loop.
pub(crate) fn backward_source(native_float_atomics: bool) -> Result<String> {
    if !native_float_atomics {
        return Ok(RASTERIZE_BACKWARD.to_string());
    }
    let decl_old = "var<storage, read_write> accum: array<atomic<u32>>; // ACCUM_DECL";
    let decl_new = "var<storage, read_write> accum: array<atomic<f32>>;";
    let (begin, end) = ("// BEGIN_CAS_ADD", "// END_CAS_ADD");
    let (Some(a), Some(b)) = (RASTERIZE_BACKWARD.find(begin), RASTERIZE_BACKWARD.find(end)) else {
        return Err(Error::Gpu(
            "rasterize_backward.wgsl lacks its CAS markers".into(),
        ));
    };
    if !RASTERIZE_BACKWARD.contains(decl_old) || b < a {
        return Err(Error::Gpu(
            "rasterize_backward.wgsl lacks its accumulator declaration".into(),
        ));
    }
    let native = "fn atomic_add_f32(i: u32, v: f32) {\n    atomicAdd(&accum[i], v);\n}\n";
    let source = format!(
        "{}{native}{}",
        &RASTERIZE_BACKWARD[..a],
        &RASTERIZE_BACKWARD[b + end.len()..]
    );
    Ok(source.replacen(decl_old, decl_new, 1))
}

/// Every stage and entry point of the rasterizer.
pub(crate) struct RasterPipelines {
    pub project_stage: Stage,
    pub project: Kernel,
    pub finalize: Kernel,
    pub emit_stage: Stage,
    pub emit: Kernel,
    pub tile_keys: Kernel,
    pub ranges_stage: Stage,
    pub ranges: Kernel,
    pub raster_stage: Stage,
    pub raster: Kernel,
    pub backward_stage: Stage,
    pub backward: Kernel,
    pub project_backward_stage: Stage,
    pub project_backward: Kernel,
    pub twist_rows: Kernel,
    pub normal_equations_stage: Stage,
    pub normal_equations: Kernel,
    pub reduce_stage: Stage,
    pub reduce: Kernel,
}

impl RasterPipelines {
    /// Compiles every stage on `ctx`; `native_float_atomics` selects `atomic<f32>` for the fast
    /// backward (the adapter must have `SHADER_FLOAT32_ATOMIC`).
    pub fn new(ctx: &GpuContext, native_float_atomics: bool) -> Result<Self> {
        let backward_wgsl = backward_source(native_float_atomics)?;
        let frame = uniform_slot_entry(0, FRAME_BYTES);
        let project_stage = Stage::new(
            ctx,
            "project",
            PROJECT,
            &[
                frame,
                storage(1, RO, VEC4),
                storage(2, RW, VEC4),
                storage(3, RW, VEC2),
                storage(4, RW, WORD),
                storage(5, RW, WORD),
                storage(6, RW, WORD),
                storage(7, RO, WORD),
            ],
        )?;
        let emit_stage = Stage::new(
            ctx,
            "emit_keys",
            EMIT_KEYS,
            &[
                frame,
                storage(1, RO, VEC4),
                storage(2, RO, VEC2),
                storage(3, RO, WORD),
                storage(4, RO, WORD),
                storage(5, RW, WORD),
                storage(6, RW, WORD),
                storage(7, RW, WORD),
                storage(8, RW, WORD),
            ],
        )?;
        let ranges_stage = Stage::new(
            ctx,
            "tile_ranges",
            TILE_RANGES,
            &[frame, storage(1, RO, WORD), storage(2, RW, VEC2)],
        )?;
        let raster_stage = Stage::new(
            ctx,
            "rasterize",
            RASTERIZE,
            &[
                frame,
                storage(1, RO, VEC2),
                storage(2, RO, WORD),
                storage(3, RO, WORD),
                storage(4, RO, VEC4),
                storage(5, RW, WORD),
                storage(6, RW, WORD),
                storage(7, RW, WORD),
                storage(8, RW, WORD),
            ],
        )?;
        let backward_stage = Stage::new(
            ctx,
            "rasterize_backward",
            &backward_wgsl,
            &[
                frame,
                storage(1, RO, VEC2),
                storage(2, RO, WORD),
                storage(3, RO, WORD),
                storage(4, RO, VEC4),
                storage(5, RO, WORD),
                storage(6, RO, WORD),
                storage(7, RO, WORD),
                storage(8, RW, WORD),
                storage(9, RW, WORD),
                storage(10, RW, WORD),
            ],
        )?;
        let project_backward_stage = Stage::new(
            ctx,
            "project_backward",
            PROJECT_BACKWARD,
            &[
                frame,
                storage(1, RO, VEC4),
                storage(2, RO, VEC4),
                storage(3, RO, WORD),
                storage(4, RO, WORD),
                storage(5, RO, WORD),
                storage(6, RO, WORD),
                storage(7, RW, WORD),
                storage(8, RW, WORD),
                storage(9, RW, WORD),
            ],
        )?;
        let normal_equations_stage = Stage::new(
            ctx,
            "normal_equations",
            NORMAL_EQUATIONS,
            &[
                frame,
                storage(1, RO, VEC2),
                storage(2, RO, WORD),
                storage(3, RO, WORD),
                storage(4, RO, VEC4),
                storage(5, RO, WORD),
                storage(6, RO, WORD),
                storage(7, RO, WORD),
                storage(8, RO, WORD),
                storage(9, RW, WORD),
            ],
        )?;
        let reduce_stage = Stage::new(
            ctx,
            "reduce",
            REDUCE,
            &[
                uniform_slot_entry(0, REDUCE_PARAMS_BYTES),
                storage(1, RO, WORD),
                storage(2, RW, WORD),
            ],
        )?;
        Ok(RasterPipelines {
            project: project_stage.kernel(ctx, "project")?,
            finalize: project_stage.kernel(ctx, "finalize")?,
            emit: emit_stage.kernel(ctx, "emit")?,
            tile_keys: emit_stage.kernel(ctx, "tile_keys")?,
            ranges: ranges_stage.kernel(ctx, "main")?,
            raster: raster_stage.kernel(ctx, "main")?,
            backward: backward_stage.kernel(ctx, "main")?,
            project_backward: project_backward_stage.kernel(ctx, "main")?,
            twist_rows: project_backward_stage.kernel(ctx, "twist_rows")?,
            normal_equations: normal_equations_stage.kernel(ctx, "main")?,
            normal_equations_stage,
            reduce: reduce_stage.kernel(ctx, "main")?,
            project_stage,
            emit_stage,
            ranges_stage,
            raster_stage,
            backward_stage,
            project_backward_stage,
            reduce_stage,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_native_atomic_variant_replaces_exactly_the_cas_loop() {
        let cas = backward_source(false).expect("CAS source");
        assert!(cas.contains("atomicCompareExchangeWeak"));
        let native = backward_source(true).expect("native source");
        assert!(!native.contains("atomicCompareExchangeWeak"));
        assert!(!native.contains("BEGIN_CAS_ADD"));
        assert!(native.contains("array<atomic<f32>>"));
        assert!(native.contains("atomicAdd(&accum[i], v);"));
        assert_eq!(native.matches("fn atomic_add_f32").count(), 1);
        // Everything else is untouched.
        assert!(native.contains("fn reduce_quantities") && native.contains("fn compact"));
    }
}
