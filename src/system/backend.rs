//! Building the stages a config names: the rasterizer backend and the pointmap front end.

use crate::error::{Error, Result};
use crate::geometry::Intrinsics;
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
    use crate::render::gpu::{GpuContext, GpuRasterOptions, GpuRasterizer, MapResidency};
    let built = GpuContext::new(&adapter).and_then(|ctx| {
        GpuRasterizer::new(
            &ctx,
            GpuRasterOptions {
                deterministic: false,
                residency: MapResidency::Upload,
                force_cas_atomics: false,
            },
        )
    });
    match built {
        Ok(r) => Ok((Box::new(r), reason)),
        // `gpu` was asked for explicitly: say why it cannot be had. `auto` falls back.
        Err(e) if kind == BackendKind::Gpu => Err(e),
        Err(e) => Ok((
            Box::new(CpuRasterizer::new()),
            format!("{reason}; but the wgpu rasterizer failed ({e}): CPU rasterizer"),
        )),
    }
}

/// The pointmap source a config names, for frames of the tracking intrinsics' size.
pub(crate) fn make_source(
    frontend: &FrontendKind,
    seed: u64,
    klt_affine: bool,
    tracking: &Intrinsics,
) -> Result<Box<dyn PointmapSource>> {
    match frontend {
        FrontendKind::Geometric => {
            let mut c = GeometricConfig::for_image_size(tracking.width, tracking.height);
            c.two_view.essential.seed = seed;
            c.klt.affine = klt_affine;
            Ok(Box::new(Geometric::new(c)?))
        }
        FrontendKind::Xfeat { model } => onnx_source("xfeat", model),
        FrontendKind::Dust3r { dir } => onnx_source("dust3r", dir),
    }
}

#[cfg(not(feature = "onnx"))]
fn onnx_source(kind: &str, path: &str) -> Result<Box<dyn PointmapSource>> {
    Err(Error::Unsupported(format!(
        "front end {kind}:{path}: this build has no `onnx` feature"
    )))
}

/// `xfeat:PATH` is the model file; `dust3r:DIR` holds `encoder.onnx` + `decoder.onnx` (the split
/// export) or one `*.onnx` graph, or names the single graph itself.
#[cfg(feature = "onnx")]
fn onnx_source(kind: &str, path: &str) -> Result<Box<dyn PointmapSource>> {
    use std::path::Path;

    use crate::pointmap::dust3r::{Dust3rConfig, Dust3rModel, Dust3rOnnx};
    use crate::pointmap::xfeat::{XFeat, XFeatConfig};
    let p = Path::new(path);
    match kind {
        "xfeat" => Ok(Box::new(XFeat::new(XFeatConfig::new(p))?)),
        _ => {
            let model = if p.is_file() {
                Dust3rModel::Single(p.to_path_buf())
            } else if p.join("encoder.onnx").is_file() && p.join("decoder.onnx").is_file() {
                Dust3rModel::Split {
                    encoder: p.join("encoder.onnx"),
                    decoder: p.join("decoder.onnx"),
                }
            } else {
                let graphs: Vec<_> = std::fs::read_dir(p)
                    .map_err(|e| Error::io(p, e))?
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|q| q.extension().is_some_and(|x| x == "onnx"))
                    .collect();
                match graphs.as_slice() {
                    [one] => Dust3rModel::Single(one.clone()),
                    _ => {
                        return Err(Error::invalid(
                            format!("front end dust3r:{path}"),
                            "expected encoder.onnx + decoder.onnx or exactly one .onnx graph",
                        ));
                    }
                }
            };
            Ok(Box::new(Dust3rOnnx::new(Dust3rConfig::new(model))?))
        }
    }
}
