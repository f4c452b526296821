//! ONNX Runtime plumbing (cargo feature `onnx`) shared by the network pointmap sources
//! (`pointmap::xfeat`, `pointmap::dust3r`) and the LPIPS metric (`eval::lpips`): the process-wide
//! runtime environment, execution providers, model loading with input/output checks, and plain
//! host tensors in and out. It sits below both users, so an evaluation metric does not import a
//! pointmap module for its runtime.
//!
//! # The runtime library
//! `ort` is built with `load-dynamic`: the ONNX Runtime shared library is opened at run time
//! from [`OnnxConfig::runtime_library`], or else from `ORT_DYLIB_PATH` (scripts/env.sh points it
//! at the venv's `libonnxruntime.so.1.31.1`). ONNX Runtime allows **one environment per
//! process**, so the first successful load fixes the library for the process; a later config
//! naming another library gets a warning and the loaded one.
//!
//! # Execution providers
//! [`ExecutionProvider::Cpu`] always works. CUDA and TensorRT need our cargo features `cuda` /
//! `tensorrt` (they enable `ort`'s EP builders) **and** a runtime library built with that
//! provider (PyPI's `onnxruntime-gpu`, or NVIDIA's JetPack build). Either missing is an
//! [`Error::Unsupported`] naming what is missing; a provider that is present but fails to
//! initialise (no device, missing CUDA libraries) is an [`Error::Onnx`] at session creation.
//! There is never a silent fall-back to the CPU.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use ort::environment::Environment;
use ort::session::Session;
use ort::value::{TensorElementType, TensorRef, ValueType};

use crate::error::{Error, Result};

/// Where a session runs.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum ExecutionProvider {
    /// ONNX Runtime's CPU provider (always available).
    #[default]
    Cpu,
    /// NVIDIA CUDA (cargo feature `cuda`, and a CUDA-enabled runtime library).
    Cuda {
        /// CUDA device ordinal.
        device_id: i32,
    },
    /// NVIDIA TensorRT (cargo feature `tensorrt`, and a TensorRT-enabled runtime library).
    /// Nodes TensorRT cannot take run on CUDA, then the CPU, inside the same session.
    TensorRt {
        /// CUDA device ordinal.
        device_id: i32,
        /// Build FP16 engines.
        fp16: bool,
        /// Folder for serialised engines (building one for a ViT-L takes minutes); `None`
        /// disables the cache.
        engine_cache_dir: Option<PathBuf>,
    },
}

impl ExecutionProvider {
    /// A short name for logs and errors.
    pub fn name(&self) -> &'static str {
        match self {
            ExecutionProvider::Cpu => "CPU",
            ExecutionProvider::Cuda { .. } => "CUDA",
            ExecutionProvider::TensorRt { .. } => "TensorRT",
        }
    }
}

/// How the network sources and LPIPS load ONNX Runtime and build their sessions.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct OnnxConfig {
    /// The ONNX Runtime shared library; `None` reads `ORT_DYLIB_PATH`.
    pub runtime_library: Option<PathBuf>,
    /// Where the sessions run.
    pub execution_provider: ExecutionProvider,
    /// Threads inside one operator; 0 leaves ONNX Runtime's default (one per core).
    pub intra_threads: usize,
}

/// The process's environment and the library it was loaded from.
static ENVIRONMENT: Mutex<Option<(Environment, PathBuf)>> = Mutex::new(None);

fn ort_error(context: impl std::fmt::Display, e: impl std::fmt::Display) -> Error {
    Error::Onnx(format!("{context}: {e}"))
}

/// The library `config` asks for.
fn runtime_library(config: &OnnxConfig) -> Result<PathBuf> {
    let path = match &config.runtime_library {
        Some(p) => p.clone(),
        None => match std::env::var_os("ORT_DYLIB_PATH") {
            Some(p) if !p.is_empty() => PathBuf::from(p),
            _ => {
                return Err(Error::Unsupported(
                    "ONNX Runtime library not configured: set ORT_DYLIB_PATH (or \
                     OnnxConfig::runtime_library) to libonnxruntime.so"
                        .into(),
                ));
            }
        },
    };
    if !path.is_file() {
        return Err(Error::io(
            &path,
            std::io::Error::new(
                std::io::ErrorKind::NotFound,
                "ONNX Runtime library not found",
            ),
        ));
    }
    Ok(path)
}

/// The process-wide ONNX Runtime environment, created on first use (module docs).
pub(crate) fn environment(config: &OnnxConfig) -> Result<Environment> {
    let mut guard = ENVIRONMENT.lock().unwrap_or_else(|e| e.into_inner());
    if let Some((env, loaded)) = guard.as_ref() {
        if let Some(wanted) = &config.runtime_library
            && wanted != loaded
        {
            tracing::warn!(
                wanted = %wanted.display(),
                loaded = %loaded.display(),
                "onnx: a process loads one ONNX Runtime library; keeping the one already loaded"
            );
        }
        return Ok(env.clone());
    }
    let path = runtime_library(config)?;
    let env = ort::init_from(&path)
        .map_err(|e| ort_error(format!("loading {}", path.display()), e))?
        .with_name("opengs-slam")
        .build()
        .map_err(|e| ort_error("creating the ONNX Runtime environment", e))?;
    tracing::info!(library = %path.display(), "onnx: runtime loaded");
    *guard = Some((env.clone(), path));
    Ok(env)
}

/// Element type of a model input or output, as far as the sources care.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ElementType {
    F32,
    I64,
    Other,
}

/// Name, element type and shape (`-1` for a dynamic axis) of a model input or output.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Port {
    pub name: String,
    pub ty: ElementType,
    pub shape: Vec<i64>,
}

impl Port {
    fn from_outlet(name: &str, dtype: &ValueType) -> Self {
        let (ty, shape) = match dtype {
            ValueType::Tensor { ty, shape, .. } => (
                match ty {
                    TensorElementType::Float32 => ElementType::F32,
                    TensorElementType::Int64 => ElementType::I64,
                    _ => ElementType::Other,
                },
                shape.to_vec(),
            ),
            _ => (ElementType::Other, Vec::new()),
        };
        Self {
            name: name.to_string(),
            ty,
            shape,
        }
    }

    /// The static size of axis `i`, `None` when dynamic or absent.
    pub fn dim(&self, i: usize) -> Option<usize> {
        self.shape
            .get(i)
            .and_then(|&d| usize::try_from(d).ok())
            .filter(|&d| d > 0)
    }
}

/// A tensor on the host: row-major data and its shape.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum HostTensor {
    F32 { shape: Vec<usize>, data: Vec<f32> },
    I64 { shape: Vec<usize>, data: Vec<i64> },
}

impl HostTensor {
    pub fn shape(&self) -> &[usize] {
        match self {
            HostTensor::F32 { shape, .. } | HostTensor::I64 { shape, .. } => shape,
        }
    }
}

/// A loaded model: its session, file and declared inputs and outputs.
pub(crate) struct OnnxModel {
    session: Session,
    path: PathBuf,
    inputs: Vec<Port>,
    outputs: Vec<Port>,
}

impl std::fmt::Debug for OnnxModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxModel")
            .field("path", &self.path)
            .field("inputs", &self.inputs)
            .field("outputs", &self.outputs)
            .finish_non_exhaustive()
    }
}

/// Registers `ep` on `builder`, or says why it cannot be.
fn with_provider(
    builder: ort::session::builder::SessionBuilder,
    ep: &ExecutionProvider,
    model: &Path,
) -> Result<ort::session::builder::SessionBuilder> {
    let context = || format!("{} execution provider for {}", ep.name(), model.display());
    match ep {
        ExecutionProvider::Cpu => Ok(builder),
        #[cfg(feature = "cuda")]
        ExecutionProvider::Cuda { device_id } => {
            use ort::ep::ExecutionProvider as _;
            if !ort::ep::CUDA::is_available().map_err(|e| ort_error(context(), e))? {
                return Err(Error::Unsupported(format!(
                    "{}: the loaded ONNX Runtime library has no CUDA provider (install a \
                     CUDA build, e.g. onnxruntime-gpu, and point ORT_DYLIB_PATH at it)",
                    context()
                )));
            }
            builder
                .with_execution_providers([ort::ep::CUDA::default()
                    .with_device_id(*device_id)
                    .build()
                    .error_on_failure()])
                .map_err(|e| ort_error(context(), e))
        }
        #[cfg(feature = "tensorrt")]
        ExecutionProvider::TensorRt {
            device_id,
            fp16,
            engine_cache_dir,
        } => {
            use ort::ep::ExecutionProvider as _;
            if !ort::ep::TensorRT::is_available().map_err(|e| ort_error(context(), e))? {
                return Err(Error::Unsupported(format!(
                    "{}: the loaded ONNX Runtime library has no TensorRT provider",
                    context()
                )));
            }
            let mut trt = ort::ep::TensorRT::default()
                .with_device_id(*device_id)
                .with_fp16(*fp16);
            if let Some(dir) = engine_cache_dir {
                trt = trt
                    .with_engine_cache(true)
                    .with_engine_cache_path(dir.display());
            }
            // TensorRT hands the nodes it cannot take to the next provider: CUDA.
            builder
                .with_execution_providers([
                    trt.build().error_on_failure(),
                    ort::ep::CUDA::default()
                        .with_device_id(*device_id)
                        .build()
                        .error_on_failure(),
                ])
                .map_err(|e| ort_error(context(), e))
        }
        #[allow(unreachable_patterns)]
        other => Err(Error::Unsupported(format!(
            "{}: this build lacks the cargo feature `{}`",
            context(),
            if matches!(other, ExecutionProvider::Cuda { .. }) {
                "cuda"
            } else {
                "tensorrt"
            }
        ))),
    }
}

impl OnnxModel {
    /// Loads the model at `path` with `config`. Errors: the file is missing ([`Error::Io`]),
    /// the runtime or the provider is unavailable ([`Error::Unsupported`]), or ONNX Runtime
    /// rejects the file ([`Error::Onnx`], naming it).
    pub fn load(path: &Path, config: &OnnxConfig) -> Result<Self> {
        if !path.is_file() {
            return Err(Error::io(
                path,
                std::io::Error::new(std::io::ErrorKind::NotFound, "ONNX model not found"),
            ));
        }
        let env = environment(config)?;
        let at = |e: ort::Error| ort_error(format!("model {}", path.display()), e);
        let mut builder = Session::builder(&env).map_err(at)?;
        if config.intra_threads > 0 {
            builder = builder
                .with_intra_threads(config.intra_threads)
                .map_err(|e| at(e.into()))?;
        }
        let mut builder = with_provider(builder, &config.execution_provider, path)?;
        let session = builder.commit_from_file(path).map_err(at)?;
        let inputs = session
            .inputs()
            .iter()
            .map(|o| Port::from_outlet(o.name(), o.dtype()))
            .collect();
        let outputs = session
            .outputs()
            .iter()
            .map(|o| Port::from_outlet(o.name(), o.dtype()))
            .collect();
        tracing::debug!(model = %path.display(), ?inputs, ?outputs, "onnx: model loaded");
        Ok(Self {
            session,
            path: path.to_path_buf(),
            inputs,
            outputs,
        })
    }

    /// The model file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The declared input `name`, if any.
    pub fn input(&self, name: &str) -> Option<&Port> {
        self.inputs.iter().find(|p| p.name == name)
    }

    /// The declared inputs.
    pub fn inputs(&self) -> &[Port] {
        &self.inputs
    }

    /// The declared outputs.
    pub fn outputs(&self) -> &[Port] {
        &self.outputs
    }

    /// Checks that the model declares `name` among its inputs (`is_input`) or outputs with
    /// element type `ty` and rank `rank`, and that every static axis in `dims` (`None` = any)
    /// matches. The error names the model, the port and what it declares.
    pub fn require(
        &self,
        is_input: bool,
        name: &str,
        ty: ElementType,
        dims: &[Option<usize>],
    ) -> Result<&Port> {
        let (ports, kind) = if is_input {
            (&self.inputs, "input")
        } else {
            (&self.outputs, "output")
        };
        let what = || format!("ONNX model {} {kind} `{name}`", self.path.display());
        let Some(port) = ports.iter().find(|p| p.name == name) else {
            let names: Vec<&str> = ports.iter().map(|p| p.name.as_str()).collect();
            return Err(Error::invalid(
                what(),
                format!("missing; the model's {kind}s are {names:?}"),
            ));
        };
        if port.ty != ty {
            return Err(Error::invalid(
                what(),
                format!("element type {:?}, expected {ty:?}", port.ty),
            ));
        }
        let shape_ok = port.shape.len() == dims.len()
            && port
                .shape
                .iter()
                .zip(dims)
                .all(|(&have, want)| have < 0 || want.is_none_or(|w| have == w as i64));
        if !shape_ok {
            let want: Vec<String> = dims
                .iter()
                .map(|d| d.map_or("?".to_string(), |d| d.to_string()))
                .collect();
            return Err(Error::size_mismatch(
                what(),
                format!("[{}]", want.join(", ")),
                format!("{:?}", port.shape),
            ));
        }
        Ok(port)
    }

    /// Runs the model on `inputs` (name, tensor) and returns the outputs named in `outputs`, in
    /// that order. Errors name the model (shape mismatches are caught by ONNX Runtime).
    pub fn run(
        &mut self,
        inputs: &[(&str, &HostTensor)],
        outputs: &[&str],
    ) -> Result<Vec<HostTensor>> {
        let path = self.path.clone();
        let at = |e: ort::Error| ort_error(format!("running {}", path.display()), e);
        let mut values: Vec<(
            std::borrow::Cow<'_, str>,
            ort::session::SessionInputValue<'_>,
        )> = Vec::with_capacity(inputs.len());
        for (name, t) in inputs {
            let v: ort::session::SessionInputValue<'_> = match t {
                HostTensor::F32 { shape, data } => {
                    TensorRef::from_array_view((shape.clone(), data.as_slice()))
                        .map_err(at)?
                        .into()
                }
                HostTensor::I64 { shape, data } => {
                    TensorRef::from_array_view((shape.clone(), data.as_slice()))
                        .map_err(at)?
                        .into()
                }
            };
            values.push(((*name).into(), v));
        }
        let result = self.session.run(values).map_err(at)?;
        let mut out = Vec::with_capacity(outputs.len());
        for name in outputs {
            let Some(value) = result.get(name) else {
                return Err(Error::invalid(
                    format!("ONNX model {} output `{name}`", path.display()),
                    "not produced by the run",
                ));
            };
            let convert = |s: &ort::value::Shape| -> Result<Vec<usize>> {
                s.iter()
                    .map(|&d| {
                        usize::try_from(d).map_err(|_| {
                            Error::Onnx(format!(
                                "{} output `{name}` has a negative dimension {d}",
                                path.display()
                            ))
                        })
                    })
                    .collect()
            };
            let tensor = if let Ok((shape, data)) = value.try_extract_tensor::<f32>() {
                HostTensor::F32 {
                    shape: convert(shape)?,
                    data: data.to_vec(),
                }
            } else {
                let (shape, data) = value.try_extract_tensor::<i64>().map_err(|e| {
                    ort_error(
                        format!("{} output `{name}` (neither f32 nor i64)", path.display()),
                        e,
                    )
                })?;
                HostTensor::I64 {
                    shape: convert(shape)?,
                    data: data.to_vec(),
                }
            };
            out.push(tensor);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_model_file_is_an_io_error() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("nope.onnx");
        let err = OnnxModel::load(&path, &OnnxConfig::default()).expect_err("missing file");
        match err {
            Error::Io { path: p, .. } => assert_eq!(p, path),
            other => panic!("expected an I/O error, got {other}"),
        }
    }

    #[test]
    fn a_missing_runtime_library_is_reported() {
        let dir = tempfile::tempdir().expect("tempdir");
        let lib = dir.path().join("libonnxruntime.so");
        let config = OnnxConfig {
            runtime_library: Some(lib.clone()),
            ..OnnxConfig::default()
        };
        match runtime_library(&config) {
            Err(Error::Io { path, .. }) => assert_eq!(path, lib),
            other => panic!("expected an I/O error, got {other:?}"),
        }
    }

    #[test]
    fn port_dims_read_static_axes_only() {
        let p = Port {
            name: "x".into(),
            ty: ElementType::F32,
            shape: vec![1, 3, -1, 640],
        };
        assert_eq!(p.dim(0), Some(1));
        assert_eq!(p.dim(2), None);
        assert_eq!(p.dim(3), Some(640));
        assert_eq!(p.dim(4), None);
    }
}
