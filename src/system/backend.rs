//! Building the stages a config names: the rasterizer backend and the pointmap front end.

use crate::error::{Error, Result};
use crate::pointmap::{Geometric, GeometricConfig, PointmapSource};
use crate::render::Rasterizer;
use crate::render::cpu::CpuRasterizer;

use super::config::{BackendKind, FrontendKind};

/// A rasterizer for `kind` and the reason it was chosen (logged by the caller).
///
/// `auto` takes a real GPU (discrete, then integrated) and otherwise the CPU rasterizer — never
/// a CPU-type wgpu adapter such as lavapipe, which is slower than the native CPU code; `gpu`
/// takes any wgpu adapter (what the tests use) and fails when there is none; `cpu` the CPU one.
pub(crate) fn make_rasterizer(kind: BackendKind) -> Result<(Box<dyn Rasterizer>, String)> {
    match kind {
        BackendKind::Cpu => Ok((
            Box::new(CpuRasterizer::new()),
            "CPU rasterizer requested".into(),
        )),
        BackendKind::Auto | BackendKind::Gpu => gpu_or_cpu(kind),
    }
}

#[cfg(not(feature = "gpu"))]
fn gpu_or_cpu(kind: BackendKind) -> Result<(Box<dyn Rasterizer>, String)> {
    match kind {
        BackendKind::Gpu => Err(Error::Unsupported(
            "backend \"gpu\": this build has no `gpu` feature".into(),
        )),
        _ => Ok((
            Box::new(CpuRasterizer::new()),
            "built without the `gpu` feature: CPU rasterizer".into(),
        )),
    }
}

#[cfg(feature = "gpu")]
fn gpu_or_cpu(kind: BackendKind) -> Result<(Box<dyn Rasterizer>, String)> {
    use crate::render::gpu::{BackendChoice, SelectedBackend, select_backend};
    let choice = match kind {
        BackendKind::Gpu => BackendChoice::Gpu,
        _ => BackendChoice::Auto,
    };
    let selection = select_backend(choice)?;
    match selection.backend {
        SelectedBackend::Cpu => Ok((Box::new(CpuRasterizer::new()), selection.reason)),
        SelectedBackend::Gpu(adapter) => gpu_rasterizer(adapter, selection.reason, kind),
    }
}

#[cfg(feature = "gpu")]
fn gpu_rasterizer(
    adapter: wgpu::Adapter,
    reason: String,
    kind: BackendKind,
) -> Result<(Box<dyn Rasterizer>, String)> {
    let _ = adapter;
    let why = "the wgpu rasterizer kernels are not in this build yet (issue 8)";
    if kind == BackendKind::Gpu {
        return Err(Error::Unsupported(format!("backend \"gpu\": {why}")));
    }
    Ok((
        Box::new(CpuRasterizer::new()),
        format!("{reason}; but {why}: CPU rasterizer"),
    ))
}

/// The pointmap source a config names.
pub(crate) fn make_source(frontend: &FrontendKind, seed: u64) -> Result<Box<dyn PointmapSource>> {
    match frontend {
        FrontendKind::Geometric => {
            let mut c = GeometricConfig::default();
            c.essential.seed = seed;
            Ok(Box::new(Geometric::new(c)?))
        }
        FrontendKind::Xfeat { model } => onnx_source("xfeat", model),
        FrontendKind::Dust3r { dir } => onnx_source("dust3r", dir),
    }
}

fn onnx_source(kind: &str, path: &str) -> Result<Box<dyn PointmapSource>> {
    Err(Error::Unsupported(format!(
        "front end {kind}:{path}: the ONNX front ends are not wired into the system yet"
    )))
}
