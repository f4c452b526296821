//! Which rasterizer runs: a wgpu adapter or the CPU rasterizer, and why.
//!
//! - `auto` takes a real GPU: discrete, then integrated, then virtual. It never takes a CPU-type
//!   adapter (lavapipe, llvmpipe, WARP): such an adapter runs the same kernels on the CPU through
//!   an emulated GPU and is slower than the native CPU rasterizer. Adapters of type `Other` are not
//!   taken either, since nothing says they are hardware.
//! - `gpu` forces a wgpu adapter of any type (what the tests use on lavapipe).
//! - `cpu` forces the CPU rasterizer.
//!
//! Among equally ranked adapters, the native APIs (Vulkan, Metal, DX12) win over GL, which lacks
//! subgroups and float atomics. The decision and its reason are logged and returned. A machine with
//! no driver at all is a clean outcome (`auto`: the CPU rasterizer; `gpu`: an error), never a panic.

use std::str::FromStr;

use crate::{Error, Result};

/// The user's choice of rasterizer backend (configuration value `auto`, `gpu` or `cpu`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum BackendChoice {
    /// A real GPU when there is one, otherwise the CPU rasterizer.
    #[default]
    Auto,
    /// Any wgpu adapter, software ones included.
    Gpu,
    /// The CPU rasterizer.
    Cpu,
}

impl FromStr for BackendChoice {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "auto" => Ok(BackendChoice::Auto),
            "gpu" => Ok(BackendChoice::Gpu),
            "cpu" => Ok(BackendChoice::Cpu),
            other => Err(Error::invalid(
                "render backend",
                format!("'{other}' is none of auto, gpu, cpu"),
            )),
        }
    }
}

/// The backend that was selected.
#[derive(Debug)]
pub enum SelectedBackend {
    /// This wgpu adapter; create a [`super::GpuContext`] on it.
    Gpu(wgpu::Adapter),
    /// The CPU rasterizer.
    Cpu,
}

/// The outcome of [`select_backend`]: the backend and a human-readable reason.
#[derive(Debug)]
pub struct BackendSelection {
    /// What was chosen.
    pub backend: SelectedBackend,
    /// Why (names the adapter, or says why no adapter was taken).
    pub reason: String,
}

/// Enumerates the wgpu adapters (backends from `WGPU_BACKEND`, all by default) and applies `choice`.
///
/// Errors only for [`BackendChoice::Gpu`] when no adapter exists ([`Error::Unsupported`], with
/// wgpu's account of which drivers failed to load).
pub fn select_backend(choice: BackendChoice) -> Result<BackendSelection> {
    if choice == BackendChoice::Cpu {
        return Ok(log_selection(
            choice,
            BackendSelection {
                backend: SelectedBackend::Cpu,
                reason: "CPU rasterizer requested".into(),
            },
        ));
    }
    let instance =
        wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::all());
    let mut adapters = pollster::block_on(instance.enumerate_adapters(backends));
    let infos: Vec<wgpu::AdapterInfo> = adapters.iter().map(wgpu::Adapter::get_info).collect();
    let no_adapter_detail = if adapters.is_empty() {
        // request_adapter explains which drivers could not be loaded; enumerate_adapters does not.
        match pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            apply_limit_buckets: false,
        })) {
            Err(e) => e.to_string(),
            Ok(_) => "enumerate_adapters returned none".into(),
        }
    } else {
        String::new()
    };
    let decision = decide(choice, &infos, &no_adapter_detail);
    let selection = match decision.index {
        Some(i) if i < adapters.len() => BackendSelection {
            backend: SelectedBackend::Gpu(adapters.swap_remove(i)),
            reason: decision.reason,
        },
        _ if choice == BackendChoice::Gpu => {
            tracing::error!("render backend: {}", decision.reason);
            return Err(Error::Unsupported(decision.reason));
        }
        _ => BackendSelection {
            backend: SelectedBackend::Cpu,
            reason: decision.reason,
        },
    };
    Ok(log_selection(choice, selection))
}

fn log_selection(choice: BackendChoice, selection: BackendSelection) -> BackendSelection {
    let backend = match &selection.backend {
        SelectedBackend::Gpu(_) => "gpu",
        SelectedBackend::Cpu => "cpu",
    };
    tracing::info!(?choice, backend, "render backend: {}", selection.reason);
    selection
}

/// The pure part of the selection: which of `adapters` to take (`None`: the CPU rasterizer).
#[derive(Debug, PartialEq, Eq)]
pub(crate) struct Decision {
    pub index: Option<usize>,
    pub reason: String,
}

/// Lower is better; `None`: never chosen automatically.
fn auto_rank(device_type: wgpu::DeviceType) -> Option<u8> {
    match device_type {
        wgpu::DeviceType::DiscreteGpu => Some(0),
        wgpu::DeviceType::IntegratedGpu => Some(1),
        wgpu::DeviceType::VirtualGpu => Some(2),
        wgpu::DeviceType::Other | wgpu::DeviceType::Cpu => None,
    }
}

/// Rank when any adapter goes: real GPUs as for `auto`, then unknown, then software.
fn forced_rank(device_type: wgpu::DeviceType) -> u8 {
    auto_rank(device_type).unwrap_or(match device_type {
        wgpu::DeviceType::Other => 3,
        _ => 4,
    })
}

fn api_rank(backend: wgpu::Backend) -> u8 {
    match backend {
        wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 0,
        wgpu::Backend::Gl | wgpu::Backend::BrowserWebGpu => 1,
        wgpu::Backend::Noop => 2,
    }
}

fn describe(info: &wgpu::AdapterInfo) -> String {
    format!(
        "'{}' ({:?}, {:?})",
        info.name, info.device_type, info.backend
    )
}

pub(crate) fn decide(
    choice: BackendChoice,
    adapters: &[wgpu::AdapterInfo],
    no_adapter_detail: &str,
) -> Decision {
    let best = |rank: &dyn Fn(&wgpu::AdapterInfo) -> Option<u8>| {
        adapters
            .iter()
            .enumerate()
            .filter_map(|(i, a)| rank(a).map(|r| ((r, api_rank(a.backend), i), i)))
            .min()
            .map(|(_, i)| i)
    };
    match choice {
        BackendChoice::Cpu => Decision {
            index: None,
            reason: "CPU rasterizer requested".into(),
        },
        BackendChoice::Auto => match best(&|a| auto_rank(a.device_type)) {
            Some(i) => Decision {
                index: Some(i),
                reason: format!("real GPU {}", describe(&adapters[i])),
            },
            None if adapters.is_empty() => Decision {
                index: None,
                reason: format!(
                    "no real GPU: no wgpu adapter found ({no_adapter_detail}); using the CPU rasterizer"
                ),
            },
            None => Decision {
                index: None,
                reason: format!(
                    "no real GPU: only {}; a CPU-type (software) adapter is slower than the \
                     native CPU rasterizer, so using the CPU rasterizer",
                    adapters.iter().map(describe).collect::<Vec<_>>().join(", ")
                ),
            },
        },
        BackendChoice::Gpu => match best(&|a| Some(forced_rank(a.device_type))) {
            Some(i) => {
                let a = &adapters[i];
                let software = if a.device_type == wgpu::DeviceType::Cpu {
                    " (software adapter: slower than the CPU rasterizer, fine for tests)"
                } else {
                    ""
                };
                Decision {
                    index: Some(i),
                    reason: format!("GPU backend forced: {}{software}", describe(a)),
                }
            }
            None => Decision {
                index: None,
                reason: format!(
                    "GPU backend forced but no wgpu adapter found: {no_adapter_detail}"
                ),
            },
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wgpu::{Backend, DeviceType};

    fn info(name: &str, device_type: DeviceType, backend: Backend) -> wgpu::AdapterInfo {
        let mut i = wgpu::AdapterInfo::new(device_type, backend);
        i.name = name.into();
        i
    }

    fn lavapipe_machine() -> Vec<wgpu::AdapterInfo> {
        vec![
            info("llvmpipe", DeviceType::Cpu, Backend::Vulkan),
            info("llvmpipe", DeviceType::Cpu, Backend::Gl),
        ]
    }

    #[test]
    fn auto_prefers_discrete_then_integrated_then_virtual() {
        let all = vec![
            info("soft", DeviceType::Cpu, Backend::Vulkan),
            info("virt", DeviceType::VirtualGpu, Backend::Vulkan),
            info("igpu", DeviceType::IntegratedGpu, Backend::Vulkan),
            info("dgpu", DeviceType::DiscreteGpu, Backend::Gl),
        ];
        assert_eq!(decide(BackendChoice::Auto, &all, "").index, Some(3));
        assert_eq!(decide(BackendChoice::Auto, &all[..3], "").index, Some(2));
        assert_eq!(decide(BackendChoice::Auto, &all[..2], "").index, Some(1));
        let d = decide(BackendChoice::Auto, &all[..3], "");
        assert!(d.reason.contains("igpu"), "{}", d.reason);
    }

    #[test]
    fn auto_never_takes_a_software_or_unknown_adapter() {
        let mut adapters = lavapipe_machine();
        adapters.push(info("mystery", DeviceType::Other, Backend::Vulkan));
        let d = decide(BackendChoice::Auto, &adapters, "");
        assert_eq!(d.index, None);
        assert!(d.reason.starts_with("no real GPU"), "{}", d.reason);
        assert!(d.reason.contains("llvmpipe"), "{}", d.reason);
    }

    #[test]
    fn native_api_beats_gl_at_equal_type() {
        let adapters = vec![
            info("gpu-gl", DeviceType::DiscreteGpu, Backend::Gl),
            info("gpu-vk", DeviceType::DiscreteGpu, Backend::Vulkan),
        ];
        assert_eq!(decide(BackendChoice::Auto, &adapters, "").index, Some(1));
        assert_eq!(decide(BackendChoice::Gpu, &adapters, "").index, Some(1));
        // Type outranks API: an integrated Vulkan GPU loses to a discrete GL one.
        let adapters = vec![
            info("igpu-vk", DeviceType::IntegratedGpu, Backend::Vulkan),
            info("dgpu-gl", DeviceType::DiscreteGpu, Backend::Gl),
        ];
        assert_eq!(decide(BackendChoice::Auto, &adapters, "").index, Some(1));
    }

    #[test]
    fn forced_gpu_takes_lavapipe_over_gl_and_real_gpus_first() {
        let adapters = lavapipe_machine();
        let d = decide(BackendChoice::Gpu, &adapters, "");
        assert_eq!(d.index, Some(0));
        assert!(d.reason.contains("software adapter"), "{}", d.reason);
        let mut with_gpu = adapters.clone();
        with_gpu.push(info("igpu", DeviceType::IntegratedGpu, Backend::Vulkan));
        assert_eq!(decide(BackendChoice::Gpu, &with_gpu, "").index, Some(2));
        let with_other = vec![
            info("soft", DeviceType::Cpu, Backend::Vulkan),
            info("mystery", DeviceType::Other, Backend::Vulkan),
        ];
        assert_eq!(decide(BackendChoice::Gpu, &with_other, "").index, Some(1));
    }

    #[test]
    fn no_adapter_is_a_clean_decision_with_the_drivers_story() {
        let why = "vulkan drivers/libraries could not be loaded";
        let d = decide(BackendChoice::Auto, &[], why);
        assert_eq!(d.index, None);
        assert!(d.reason.starts_with("no real GPU") && d.reason.contains(why));
        let d = decide(BackendChoice::Gpu, &[], why);
        assert_eq!(d.index, None);
        assert!(d.reason.contains(why));
    }

    #[test]
    fn cpu_choice_takes_no_adapter() {
        let adapters = vec![info("dgpu", DeviceType::DiscreteGpu, Backend::Vulkan)];
        assert_eq!(decide(BackendChoice::Cpu, &adapters, "").index, None);
    }

    #[test]
    fn choice_parses_case_insensitively_and_rejects_others() {
        assert_eq!(
            "auto".parse::<BackendChoice>().ok(),
            Some(BackendChoice::Auto)
        );
        assert_eq!(
            " GPU ".parse::<BackendChoice>().ok(),
            Some(BackendChoice::Gpu)
        );
        assert_eq!(
            "Cpu".parse::<BackendChoice>().ok(),
            Some(BackendChoice::Cpu)
        );
        let err = "cuda".parse::<BackendChoice>().err().map(|e| e.to_string());
        assert!(err.is_some_and(|e| e.contains("cuda")));
    }
}
