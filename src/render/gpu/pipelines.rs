//! The rasterizer's compute stages: one WGSL file each (see `shaders/`), compiled once per
//! [`super::GpuRasterizer`] with explicit bind-group layouts.
//!
//! Each stage's bindings are declared once, in its table below (`@binding` index, the buffer it
//! binds, read-only / read-write / uniform); the layout and the bind groups are both made from
//! that table. The shaders' `@binding` lines are the other copy: a test parses them and checks
//! every table against its shader (and pipeline creation on lavapipe would fail on a mismatch).

use super::GpuContext;
use super::kernel::{BindGroupCache, Binding, Kernel, Stage, bind_declared};
use super::raster_buffers::{RasterBuffer, RasterBuffers};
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

/// Element widths of the storage arrays: `u32` / `f32` / atomics, `vec2`, `vec4`.
const WORD: u64 = 4;
const VEC2: u64 = 8;
const VEC4: u64 = 16;

use RasterBuffer as B;

/// The `Frame` uniform at binding 0, shared by every raster stage.
const FRAME: Binding<RasterBuffer> = Binding::uniform(0, B::Frame, FRAME_BYTES);
const fn read(index: u32, role: RasterBuffer, element_bytes: u64) -> Binding<RasterBuffer> {
    Binding::read(index, role, element_bytes)
}
const fn write(index: u32, role: RasterBuffer, element_bytes: u64) -> Binding<RasterBuffer> {
    Binding::read_write(index, role, element_bytes)
}

/// `project.wgsl` (entry points `project`, `finalize`).
pub(crate) const PROJECT_BINDINGS: &[Binding<RasterBuffer>] = &[
    FRAME,
    read(1, B::Params, VEC4),
    write(2, B::Splats, VEC4),
    write(3, B::Rects, VEC2),
    write(4, B::Counts, WORD),
    write(5, B::Radii, WORD),
    write(6, B::Stats, WORD),
    read(7, B::Offsets, WORD),
];

/// `emit_keys.wgsl` (entry points `emit`, `tile_keys`).
pub(crate) const EMIT_BINDINGS: &[Binding<RasterBuffer>] = &[
    FRAME,
    read(1, B::Splats, VEC4),
    read(2, B::Rects, VEC2),
    read(3, B::Counts, WORD),
    read(4, B::Offsets, WORD),
    write(5, B::Keys, WORD),
    write(6, B::Values, WORD),
    write(7, B::TileOfSlot, WORD),
    write(8, B::GaussOfSlot, WORD),
];

/// `tile_ranges.wgsl`.
pub(crate) const RANGES_BINDINGS: &[Binding<RasterBuffer>] =
    &[FRAME, read(1, B::Keys, WORD), write(2, B::Ranges, VEC2)];

/// `rasterize.wgsl`.
pub(crate) const RASTER_BINDINGS: &[Binding<RasterBuffer>] = &[
    FRAME,
    read(1, B::Ranges, VEC2),
    read(2, B::Values, WORD),
    read(3, B::GaussOfSlot, WORD),
    read(4, B::Splats, VEC4),
    write(5, B::Planes, WORD),
    write(6, B::FinalT, WORD),
    write(7, B::NContrib, WORD),
    write(8, B::Touched, WORD),
];

/// `rasterize_backward.wgsl` (both accumulator variants).
pub(crate) const BACKWARD_BINDINGS: &[Binding<RasterBuffer>] = &[
    FRAME,
    read(1, B::Ranges, VEC2),
    read(2, B::Values, WORD),
    read(3, B::GaussOfSlot, WORD),
    read(4, B::Splats, VEC4),
    read(5, B::FinalT, WORD),
    read(6, B::NContrib, WORD),
    read(7, B::Upstream, WORD),
    write(8, B::EntryGrads, WORD),
    write(9, B::Accum, WORD),
    write(10, B::BgPartials, WORD),
];

/// `project_backward.wgsl` (entry points `main`, `twist_rows`).
pub(crate) const PROJECT_BACKWARD_BINDINGS: &[Binding<RasterBuffer>] = &[
    FRAME,
    read(1, B::Params, VEC4),
    read(2, B::Splats, VEC4),
    read(3, B::Counts, WORD),
    read(4, B::Offsets, WORD),
    read(5, B::EntryGrads, WORD),
    read(6, B::Accum, WORD),
    write(7, B::Grads, WORD),
    write(8, B::PosePartials, WORD),
    write(9, B::TwistRows, WORD),
];

/// `normal_equations.wgsl`.
pub(crate) const NORMAL_EQUATIONS_BINDINGS: &[Binding<RasterBuffer>] = &[
    FRAME,
    read(1, B::Ranges, VEC2),
    read(2, B::Values, WORD),
    read(3, B::GaussOfSlot, WORD),
    read(4, B::Splats, VEC4),
    read(5, B::FinalT, WORD),
    read(6, B::NContrib, WORD),
    read(7, B::Weights, WORD),
    read(8, B::TwistRows, WORD),
    write(9, B::NePartials, WORD),
];

/// What a binding of `reduce.wgsl` binds: one dispatch sums the rows of `Input` into `Output`,
/// and each dispatch of a backward has its own (input, output) pair (see `super::reduce`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ReduceBinding {
    /// The `ReduceParams` uniform (one slot per dispatch).
    Params,
    Input,
    Output,
}

/// `reduce.wgsl`.
pub(crate) const REDUCE_BINDINGS: &[Binding<ReduceBinding>] = &[
    Binding::uniform(0, ReduceBinding::Params, REDUCE_PARAMS_BYTES),
    Binding::read(1, ReduceBinding::Input, WORD),
    Binding::read_write(2, ReduceBinding::Output, WORD),
];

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

/// A raster stage: its module and layout, and the binding table the layout was made from (its
/// bind groups are made from the same table).
pub(crate) struct RasterStage {
    pub stage: Stage,
    pub bindings: &'static [Binding<RasterBuffer>],
}

impl RasterStage {
    fn new(
        ctx: &GpuContext,
        label: &'static str,
        source: &str,
        bindings: &'static [Binding<RasterBuffer>],
    ) -> Result<Self> {
        Ok(RasterStage {
            stage: Stage::with_bindings(ctx, label, source, bindings)?,
            bindings,
        })
    }

    /// The pipeline of entry point `entry`.
    pub fn kernel(&self, ctx: &GpuContext, entry: &str) -> Result<Kernel> {
        self.stage.kernel(ctx, entry)
    }

    /// The stage's bind group over `bufs` (from `cache` while the buffers are the same).
    pub fn bind(
        &self,
        ctx: &GpuContext,
        cache: &mut BindGroupCache,
        bufs: &RasterBuffers,
    ) -> Result<wgpu::BindGroup> {
        bind_declared(
            ctx,
            cache,
            &self.stage.layout,
            "raster stage",
            self.bindings,
            FRAME_BYTES,
            |role| bufs.buffer(role),
        )
    }
}

/// Every stage and entry point of the rasterizer.
pub(crate) struct RasterPipelines {
    pub project_stage: RasterStage,
    pub project: Kernel,
    pub finalize: Kernel,
    pub emit_stage: RasterStage,
    pub emit: Kernel,
    pub tile_keys: Kernel,
    pub ranges_stage: RasterStage,
    pub ranges: Kernel,
    pub raster_stage: RasterStage,
    pub raster: Kernel,
    pub backward_stage: RasterStage,
    pub backward: Kernel,
    pub project_backward_stage: RasterStage,
    pub project_backward: Kernel,
    pub twist_rows: Kernel,
    pub normal_equations_stage: RasterStage,
    pub normal_equations: Kernel,
    pub reduce_stage: Stage,
    pub reduce: Kernel,
}

impl RasterPipelines {
    /// Compiles every stage on `ctx`; `native_float_atomics` selects `atomic<f32>` for the fast
    /// backward (the adapter must have `SHADER_FLOAT32_ATOMIC`).
    pub fn new(ctx: &GpuContext, native_float_atomics: bool) -> Result<Self> {
        let backward_wgsl = backward_source(native_float_atomics)?;
        let project_stage = RasterStage::new(ctx, "project", PROJECT, PROJECT_BINDINGS)?;
        let emit_stage = RasterStage::new(ctx, "emit_keys", EMIT_KEYS, EMIT_BINDINGS)?;
        let ranges_stage = RasterStage::new(ctx, "tile_ranges", TILE_RANGES, RANGES_BINDINGS)?;
        let raster_stage = RasterStage::new(ctx, "rasterize", RASTERIZE, RASTER_BINDINGS)?;
        let backward_stage =
            RasterStage::new(ctx, "rasterize_backward", &backward_wgsl, BACKWARD_BINDINGS)?;
        let project_backward_stage = RasterStage::new(
            ctx,
            "project_backward",
            PROJECT_BACKWARD,
            PROJECT_BACKWARD_BINDINGS,
        )?;
        let normal_equations_stage = RasterStage::new(
            ctx,
            "normal_equations",
            NORMAL_EQUATIONS,
            NORMAL_EQUATIONS_BINDINGS,
        )?;
        let reduce_stage = Stage::with_bindings(ctx, "reduce", REDUCE, REDUCE_BINDINGS)?;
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
    use crate::render::gpu::kernel::Access;

    /// The `@group(0) @binding(n)` declarations of a WGSL source, as the tables declare them:
    /// storage arrays by element width (`vec4` 16, `vec2` 8, anything else 4 bytes), uniforms by
    /// the size of their struct.
    fn wgsl_bindings(source: &str) -> Vec<(u32, Access)> {
        let mut out = Vec::new();
        for line in source.lines() {
            let Some(rest) = line.trim_start().strip_prefix("@group(0) @binding(") else {
                continue;
            };
            let (index, rest) = rest.split_once(')').expect("binding index");
            let index: u32 = index.parse().expect("numeric binding index");
            let ty = rest
                .split_once(':')
                .expect("typed binding")
                .1
                .split(';')
                .next()
                .expect("type")
                .trim();
            let element_bytes = if ty.contains("vec4") {
                16
            } else if ty.contains("vec2") {
                8
            } else {
                4
            };
            let access = if rest.contains("var<uniform>") {
                let bytes = match ty {
                    "Frame" => FRAME_BYTES,
                    "ReduceParams" => REDUCE_PARAMS_BYTES,
                    other => panic!("uniform of unknown size: {other}"),
                };
                Access::Uniform { bytes }
            } else if rest.contains("var<storage, read_write>") {
                Access::ReadWrite { element_bytes }
            } else if rest.contains("var<storage, read>") {
                Access::Read { element_bytes }
            } else {
                panic!("unrecognised binding: {line}");
            };
            out.push((index, access));
        }
        out
    }

    fn declared<R>(table: &[Binding<R>]) -> Vec<(u32, Access)> {
        table.iter().map(|b| (b.index, b.access)).collect()
    }

    #[test]
    fn binding_tables_match_the_shaders() {
        let cas = backward_source(false).expect("CAS source");
        let native = backward_source(true).expect("native source");
        let raster_stages: [(&str, &str, &[Binding<RasterBuffer>]); 8] = [
            ("project", PROJECT, PROJECT_BINDINGS),
            ("emit_keys", EMIT_KEYS, EMIT_BINDINGS),
            ("tile_ranges", TILE_RANGES, RANGES_BINDINGS),
            ("rasterize", RASTERIZE, RASTER_BINDINGS),
            ("rasterize_backward (CAS)", &cas, BACKWARD_BINDINGS),
            ("rasterize_backward (native)", &native, BACKWARD_BINDINGS),
            (
                "project_backward",
                PROJECT_BACKWARD,
                PROJECT_BACKWARD_BINDINGS,
            ),
            (
                "normal_equations",
                NORMAL_EQUATIONS,
                NORMAL_EQUATIONS_BINDINGS,
            ),
        ];
        for (name, source, table) in raster_stages {
            assert_eq!(wgsl_bindings(source), declared(table), "{name}");
            // One role per binding: a stage never binds a buffer twice.
            for (i, b) in table.iter().enumerate() {
                assert!(
                    table[..i].iter().all(|a| a.role != b.role),
                    "{name}: {:?} bound twice",
                    b.role
                );
            }
        }
        assert_eq!(wgsl_bindings(REDUCE), declared(REDUCE_BINDINGS), "reduce");
    }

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
