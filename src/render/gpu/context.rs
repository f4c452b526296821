//! The device a GPU backend runs on: device and queue creation, the adapter's capability record,
//! and error handling.
//!
//! wgpu reports most errors asynchronously, and its default handler for errors nobody captured
//! *panics*. A library must not panic on a driver's complaint, so:
//! - every unit of GPU work runs inside [`GpuContext::scoped`], which pushes validation,
//!   out-of-memory and internal error scopes around it and returns what they caught as
//!   [`Error::Gpu`];
//! - errors outside any scope (another thread's work) go to a handler that logs them and keeps the
//!   latest for [`GpuContext::take_uncaptured_error`], and a lost device is logged and remembered,
//!   so the next scoped call fails instead of waiting forever.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use crate::{Error, Result};

/// The range of subgroup (warp / wave / SIMD) sizes the adapter may run a shader with.
///
/// The kernels in `shaders/` do not depend on it (they use workgroup memory and barriers only);
/// it is recorded so later kernels that use subgroup operations can size their scratch memory.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SubgroupSizes {
    /// Smallest subgroup size (lavapipe: 8 at a 256-bit vector width; NVIDIA 32; AMD GCN 64).
    pub min: u32,
    /// Largest subgroup size.
    pub max: u32,
}

/// What the device offers that the GPU kernels care about; fixed when the device is created.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GpuCapabilities {
    /// Adapter name as the driver reports it (e.g. `"llvmpipe (LLVM 15.0.6, 256 bits)"`).
    pub adapter_name: String,
    /// Discrete, integrated, virtual, CPU (software) or other.
    pub device_type: wgpu::DeviceType,
    /// The graphics API wgpu drives it through.
    pub backend: wgpu::Backend,
    /// Driver name and version, for logs and benchmark output.
    pub driver: String,
    /// Subgroup sizes, when the device was created with `Features::SUBGROUP`.
    pub subgroups: Option<SubgroupSizes>,
    /// `atomic<f32>` with `atomicAdd` is available (`Features::SHADER_FLOAT32_ATOMIC`).
    pub float32_atomics: bool,
    /// Timestamp queries are available (`Features::TIMESTAMP_QUERY`).
    pub timestamp_queries: bool,
    /// Largest storage-buffer binding, in bytes: the ceiling of every [`super::GrowableBuffer`].
    pub max_storage_buffer_binding_size: u64,
    /// Largest buffer, in bytes.
    pub max_buffer_size: u64,
    /// Most workgroups in one dispatch dimension (65535 on every adapter seen so far).
    pub max_workgroups_per_dimension: u32,
    /// Workgroup memory per workgroup, in bytes.
    pub max_workgroup_storage_bytes: u32,
    /// Most invocations in one workgroup.
    pub max_invocations_per_workgroup: u32,
    /// Alignment of dynamic uniform-buffer offsets, in bytes.
    pub min_uniform_buffer_offset_alignment: u32,
}

/// The optional features the GPU kernels can use; the device is created with those the adapter has.
pub const WANTED_FEATURES: wgpu::Features = wgpu::Features::SUBGROUP
    .union(wgpu::Features::SHADER_FLOAT32_ATOMIC)
    .union(wgpu::Features::TIMESTAMP_QUERY)
    .union(wgpu::Features::TIMESTAMP_QUERY_INSIDE_ENCODERS);

impl GpuCapabilities {
    /// The record for a device with `features` and `limits` on an adapter described by `info`.
    pub fn new(info: &wgpu::AdapterInfo, features: wgpu::Features, limits: &wgpu::Limits) -> Self {
        GpuCapabilities {
            adapter_name: info.name.clone(),
            device_type: info.device_type,
            backend: info.backend,
            driver: format!("{} {}", info.driver, info.driver_info)
                .trim()
                .to_string(),
            subgroups: features
                .contains(wgpu::Features::SUBGROUP)
                .then_some(SubgroupSizes {
                    min: info.subgroup_min_size,
                    max: info.subgroup_max_size,
                }),
            float32_atomics: features.contains(wgpu::Features::SHADER_FLOAT32_ATOMIC),
            timestamp_queries: features.contains(wgpu::Features::TIMESTAMP_QUERY),
            max_storage_buffer_binding_size: limits.max_storage_buffer_binding_size,
            max_buffer_size: limits.max_buffer_size,
            max_workgroups_per_dimension: limits.max_compute_workgroups_per_dimension,
            max_workgroup_storage_bytes: limits.max_compute_workgroup_storage_size,
            max_invocations_per_workgroup: limits.max_compute_invocations_per_workgroup,
            min_uniform_buffer_offset_alignment: limits.min_uniform_buffer_offset_alignment,
        }
    }

    /// The largest buffer that can be bound as one storage binding, rounded down to 4 bytes.
    pub fn storage_buffer_limit(&self) -> u64 {
        self.max_storage_buffer_binding_size
            .min(self.max_buffer_size)
            & !3
    }
}

/// Errors wgpu reported outside any error scope, and whether the device was lost.
#[derive(Default)]
struct ErrorSink {
    uncaptured: Mutex<Option<String>>,
    lost: AtomicBool,
}

/// A wgpu device and queue with their capability record; cheap to clone (handles are shared).
///
/// `Device` and `Queue` are thread-safe, so one context serves every rasterizer instance of a
/// process. Error scopes are per thread in wgpu, which is what [`GpuContext::scoped`] relies on.
#[derive(Clone)]
pub struct GpuContext {
    inner: Arc<Inner>,
}

struct Inner {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    capabilities: GpuCapabilities,
    sink: Arc<ErrorSink>,
}

impl std::fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuContext")
            .field("capabilities", &self.inner.capabilities)
            .finish_non_exhaustive()
    }
}

impl GpuContext {
    /// Creates the device and queue on `adapter`, with every limit it offers and the
    /// `WANTED_FEATURES` it supports.
    pub fn new(adapter: &wgpu::Adapter) -> Result<Self> {
        Self::with_limits(adapter, adapter.limits())
    }

    /// Like [`GpuContext::new`] with explicit `limits` (at most the adapter's), e.g.
    /// `wgpu::Limits::default()` to check that the kernels run within what WebGPU guarantees
    /// everywhere.
    pub fn with_limits(adapter: &wgpu::Adapter, limits: wgpu::Limits) -> Result<Self> {
        let info = adapter.get_info();
        let features = adapter.features() & WANTED_FEATURES;
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("opengs-slam"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| Error::Gpu(format!("creating a device on '{}': {e}", info.name)))?;

        let sink = Arc::new(ErrorSink::default());
        let handler_sink = Arc::clone(&sink);
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            tracing::error!("wgpu error outside an error scope: {e}");
            if let Ok(mut slot) = handler_sink.uncaptured.lock() {
                *slot = Some(e.to_string());
            }
        }));
        let lost_sink = Arc::clone(&sink);
        device.set_device_lost_callback(move |reason, message| {
            tracing::error!("wgpu device lost ({reason:?}): {message}");
            lost_sink.lost.store(true, Ordering::SeqCst);
        });

        let capabilities = GpuCapabilities::new(&info, device.features(), &device.limits());
        tracing::info!(
            adapter = %capabilities.adapter_name,
            device_type = ?capabilities.device_type,
            backend = ?capabilities.backend,
            subgroups = ?capabilities.subgroups,
            float32_atomics = capabilities.float32_atomics,
            timestamp_queries = capabilities.timestamp_queries,
            max_storage_buffer_binding_size = capabilities.max_storage_buffer_binding_size,
            "wgpu device created"
        );
        Ok(GpuContext {
            inner: Arc::new(Inner {
                device,
                queue,
                info,
                capabilities,
                sink,
            }),
        })
    }

    /// The wgpu device.
    pub fn device(&self) -> &wgpu::Device {
        &self.inner.device
    }

    /// The wgpu queue.
    pub fn queue(&self) -> &wgpu::Queue {
        &self.inner.queue
    }

    /// The adapter's own description.
    pub fn adapter_info(&self) -> &wgpu::AdapterInfo {
        &self.inner.info
    }

    /// What the device offers.
    pub fn capabilities(&self) -> &GpuCapabilities {
        &self.inner.capabilities
    }

    /// Runs `work` (resource creation, encoding, submission) inside error scopes and returns the
    /// first wgpu error it caused as [`Error::Gpu`], prefixed with `what`.
    ///
    /// A wgpu error takes precedence over an error `work` returned itself, since the former
    /// usually explains the latter. Scopes nest, so scoped calls may call each other.
    pub fn scoped<T>(&self, what: &str, work: impl FnOnce() -> Result<T>) -> Result<T> {
        if self.inner.sink.lost.load(Ordering::SeqCst) {
            return Err(Error::Gpu(format!("{what}: the device was lost")));
        }
        let device = &self.inner.device;
        let validation = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let out_of_memory = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let internal = device.push_error_scope(wgpu::ErrorFilter::Internal);
        let result = work();
        // Scopes pop in reverse order of their pushes.
        let caught = [
            pollster::block_on(internal.pop()),
            pollster::block_on(out_of_memory.pop()),
            pollster::block_on(validation.pop()),
        ];
        if let Some(e) = caught.into_iter().flatten().next() {
            tracing::error!("{what}: {e}");
            return Err(Error::Gpu(format!("{what}: {e}")));
        }
        if self.inner.sink.lost.load(Ordering::SeqCst) {
            return Err(Error::Gpu(format!("{what}: the device was lost")));
        }
        result
    }

    /// Blocks until `submission` (or, with `None`, everything submitted so far) has finished.
    pub fn wait(&self, submission: Option<wgpu::SubmissionIndex>) -> Result<()> {
        self.inner
            .device
            .poll(wgpu::PollType::Wait {
                submission_index: submission,
                timeout: None,
            })
            .map(|_| ())
            .map_err(|e| Error::Gpu(format!("waiting for the GPU: {e}")))
    }

    /// The latest wgpu error that happened outside any error scope, if any; clears it.
    pub fn take_uncaptured_error(&self) -> Option<String> {
        self.inner
            .sink
            .uncaptured
            .lock()
            .ok()
            .and_then(|mut slot| slot.take())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn capabilities_record_subgroups_only_with_the_feature() {
        let mut info = wgpu::AdapterInfo::new(wgpu::DeviceType::Cpu, wgpu::Backend::Vulkan);
        info.name = "llvmpipe".into();
        info.subgroup_min_size = 8;
        info.subgroup_max_size = 8;
        let limits = wgpu::Limits {
            max_storage_buffer_binding_size: 1 << 27,
            ..wgpu::Limits::default()
        };
        let with = GpuCapabilities::new(
            &info,
            wgpu::Features::SUBGROUP | wgpu::Features::SHADER_FLOAT32_ATOMIC,
            &limits,
        );
        assert_eq!(with.subgroups, Some(SubgroupSizes { min: 8, max: 8 }));
        assert!(with.float32_atomics);
        assert!(!with.timestamp_queries);
        assert_eq!(with.max_storage_buffer_binding_size, 1 << 27);
        let without = GpuCapabilities::new(&info, wgpu::Features::TIMESTAMP_QUERY, &limits);
        assert_eq!(without.subgroups, None);
        assert!(!without.float32_atomics);
        assert!(without.timestamp_queries);
    }

    #[test]
    fn storage_limit_is_the_smaller_limit_rounded_to_words() {
        let info = wgpu::AdapterInfo::new(wgpu::DeviceType::DiscreteGpu, wgpu::Backend::Vulkan);
        let limits = wgpu::Limits {
            max_storage_buffer_binding_size: 1_000_003,
            max_buffer_size: 2_000_000,
            ..wgpu::Limits::default()
        };
        let caps = GpuCapabilities::new(&info, wgpu::Features::empty(), &limits);
        assert_eq!(caps.storage_buffer_limit(), 1_000_000);
        let limits = wgpu::Limits {
            max_storage_buffer_binding_size: 4_000_000,
            max_buffer_size: 3_000_001,
            ..wgpu::Limits::default()
        };
        let caps = GpuCapabilities::new(&info, wgpu::Features::empty(), &limits);
        assert_eq!(caps.storage_buffer_limit(), 3_000_000);
    }
}
