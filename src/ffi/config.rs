//! The versioned C configuration [`OgsConfig`] and its translation to [`SlamConfig`].
//!
//! Versioning: the caller sets `struct_size = sizeof(OgsConfig)` of the header it was compiled
//! with. The library refuses a size smaller than its first version's, and accepts a larger one
//! (a newer header) only when the bytes it does not know are all zero, so that a field added
//! later always means "as before" when zero.

use std::ffi::c_char;

use crate::error::{Error, Result};
use crate::system::config::{BackendKind, CameraSection, SlamConfig};

use super::status::{FfiError, FfiResult, OgsStatus, guard};

/// Named parameter sets (`SlamConfig` presets).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OgsPreset {
    /// The reference implementation's values (the default).
    Reference = 0,
    /// The paper's exact values (full resolution, Adam, pointmap prior).
    Paper = 1,
    /// The CPU profile (reduced resolution, LM tracking, capped iterations, CPU backend).
    Cpu = 2,
    /// Tiny iteration counts for tests (deterministic, CPU backend, 2 threads).
    Ci = 3,
}

/// Rasterizer backend choice.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OgsBackend {
    /// Whatever the preset chooses.
    Preset = 0,
    /// A real GPU when one exists, else the CPU rasterizer.
    Auto = 1,
    /// Any GPU adapter (feature `gpu`).
    Gpu = 2,
    /// The CPU rasterizer.
    Cpu = 3,
}

/// A pinhole camera: focal lengths and principal point in pixels (the top-left pixel's centre is
/// (0, 0)) and the image size.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OgsIntrinsics {
    /// Focal length x, pixels.
    pub fx: f64,
    /// Focal length y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
}

/// Everything `ogs_create` needs. Fill with `ogs_config_default` after setting `struct_size`,
/// then change what differs.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct OgsConfig {
    /// `sizeof(OgsConfig)` as the caller compiled it (set before `ogs_config_default`).
    pub struct_size: u32,
    /// An `OgsPreset` value.
    pub preset: u32,
    /// The camera at native resolution (every pushed frame has this size): at most 32768
    /// pixels a side and 2^26 pixels in all.
    pub camera: OgsIntrinsics,
    /// OpenCV radial-tangential `k1 k2 p1 p2 k3`; all zero for an undistorted camera.
    pub distortion: [f64; 5],
    /// Camera-to-vehicle extrinsic `T_vc`, row-major 4x4, for `ogs_push_frame_with_pose`; all
    /// zero means identity.
    pub t_vehicle_camera: [f64; 16],
    /// An `OgsBackend` value.
    pub backend: u32,
    /// Bit-identical results (CPU backend, inline mapping, fixed threads): -1 the preset's,
    /// 0 off, 1 on (1 also turns asynchronous mapping off and, with `OGS_BACKEND_PRESET`, picks
    /// the CPU backend).
    pub deterministic: i32,
    /// Mapping on its own thread: -1 the preset's, 0 inline, 1 asynchronous.
    pub async_mapping: i32,
    /// Worker threads: -1 the preset's, 0 all cores, N > 0 exactly N.
    pub threads: i32,
    /// Seed of every random choice.
    pub seed: u64,
    /// Most Gaussians the map may hold; 0 the preset's.
    pub max_gaussians: u64,
    /// Most bytes the map may take; 0 the preset's.
    pub max_map_bytes: u64,
    /// NULL, or a TOML file (the path's bytes as they are on Unix, UTF-8 elsewhere) whose keys
    /// override every other field (same layout as `opengs run --config`). A file that is not
    /// TOML, has an unknown key or a value of the wrong type fails with `OGS_STATUS_PARSE` (the
    /// message names the file and line); a value out of range with `OGS_STATUS_INVALID_INPUT`.
    pub config_toml_path: *const c_char,
    /// 1: localisation-only mode (`[mapping] localisation_only`): frames are tracked against a
    /// map loaded with `ogs_load_session` and never change it (no insertion, no bundle
    /// adjustment); 0: the preset's (off in every preset) or the TOML file's.
    pub localisation_only: u32,
    /// Per-frame time budget in ms (`[tracking] frame_time_budget_ms`): the photometric
    /// refinement stops at its first iteration boundary past it. 0: the preset's (none in every
    /// preset) or the TOML file's. Refused with deterministic mode (results would depend on load).
    pub frame_time_budget_ms: f64,
    /// The camera's height above the road in metres (`[camera] height_m`): > 0 makes the map
    /// metric from the road plane the keyframes see (the status's `metric` turns 1 once the
    /// scale is fixed); 0: the TOML file's, else off. Appended after the first version.
    pub camera_height_m: f64,
}

/// `sizeof(OgsConfig)` of the first version (up to `frame_time_budget_ms`): the smallest
/// `struct_size` the library accepts; the fields after it take their defaults for such a caller.
pub const OGS_CONFIG_V1_SIZE: u32 = 280;

impl OgsConfig {
    /// The defaults `ogs_config_default` writes.
    fn defaults() -> Self {
        let c = CameraSection::default();
        OgsConfig {
            struct_size: std::mem::size_of::<OgsConfig>() as u32,
            preset: OgsPreset::Reference as u32,
            camera: OgsIntrinsics {
                fx: c.fx,
                fy: c.fy,
                cx: c.cx,
                cy: c.cy,
                width: c.width,
                height: c.height,
            },
            distortion: [0.0; 5],
            t_vehicle_camera: [0.0; 16],
            backend: OgsBackend::Preset as u32,
            deterministic: -1,
            async_mapping: -1,
            threads: -1,
            seed: 0,
            max_gaussians: 0,
            max_map_bytes: 0,
            config_toml_path: std::ptr::null(),
            localisation_only: 0,
            frame_time_budget_ms: 0.0,
            camera_height_m: 0.0,
        }
    }

    /// The Rust configuration this describes (validated).
    ///
    /// # Safety
    /// `config_toml_path` must be NULL or point to a NUL-terminated string.
    pub(crate) unsafe fn to_slam_config(self) -> Result<SlamConfig> {
        let preset = match self.preset {
            0 => "reference",
            1 => "paper",
            2 => "cpu",
            3 => "ci",
            p => {
                return Err(Error::invalid(
                    "OgsConfig.preset",
                    format!("{p} is not an OgsPreset (0..=3)"),
                ));
            }
        };
        let k = &self.camera;
        let camera = CameraSection {
            width: k.width,
            height: k.height,
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            distortion: self
                .distortion
                .iter()
                .any(|&v| v != 0.0)
                .then_some(self.distortion),
            t_vehicle_camera: self
                .t_vehicle_camera
                .iter()
                .any(|&v| v != 0.0)
                .then_some(self.t_vehicle_camera),
            height_m: None,
        };
        let mut c = SlamConfig::preset(preset, camera)?;
        let rt = &mut c.runtime;
        match self.backend {
            0 => {}
            1 => rt.backend = BackendKind::Auto,
            2 => rt.backend = BackendKind::Gpu,
            3 => rt.backend = BackendKind::Cpu,
            b => {
                return Err(Error::invalid(
                    "OgsConfig.backend",
                    format!("{b} is not an OgsBackend (0..=3)"),
                ));
            }
        }
        match self.deterministic {
            -1 => {}
            0 => rt.deterministic = false,
            1 => {
                rt.deterministic = true;
                rt.async_mapping = false;
                if self.backend == OgsBackend::Preset as u32 {
                    rt.backend = BackendKind::Cpu;
                }
            }
            d => {
                return Err(Error::invalid(
                    "OgsConfig.deterministic",
                    format!("{d} is not -1, 0 or 1"),
                ));
            }
        }
        match self.async_mapping {
            -1 => {}
            0 | 1 => rt.async_mapping = self.async_mapping == 1,
            a => {
                return Err(Error::invalid(
                    "OgsConfig.async_mapping",
                    format!("{a} is not -1, 0 or 1"),
                ));
            }
        }
        match self.threads {
            -1 => {}
            t if t >= 0 => rt.threads = t as usize,
            t => {
                return Err(Error::invalid(
                    "OgsConfig.threads",
                    format!("{t} is not -1 or >= 0"),
                ));
            }
        }
        rt.seed = self.seed;
        if self.max_gaussians != 0 {
            c.budget.max_gaussians = usize::try_from(self.max_gaussians).map_err(|_| {
                Error::invalid("OgsConfig.max_gaussians", "exceeds this platform's usize")
            })?;
        }
        if self.max_map_bytes != 0 {
            c.budget.max_bytes = self.max_map_bytes;
        }
        match self.localisation_only {
            0 => {}
            1 => c.mapping.localisation_only = true,
            l => {
                return Err(Error::invalid(
                    "OgsConfig.localisation_only",
                    format!("{l} is not 0 or 1"),
                ));
            }
        }
        if self.frame_time_budget_ms != 0.0 {
            // Range (finite, >= 0, not with deterministic mode) is checked by `validate` below,
            // whose error names the TOML field; name the C field here for the obvious cases.
            if !(self.frame_time_budget_ms.is_finite() && self.frame_time_budget_ms > 0.0) {
                return Err(Error::invalid(
                    "OgsConfig.frame_time_budget_ms",
                    format!("{} is not finite and >= 0", self.frame_time_budget_ms),
                ));
            }
            c.tracking.frame_time_budget_ms = self.frame_time_budget_ms;
        }
        if self.camera_height_m != 0.0 {
            if !(self.camera_height_m.is_finite() && self.camera_height_m > 0.0) {
                return Err(Error::invalid(
                    "OgsConfig.camera_height_m",
                    format!("{} m is not finite and >= 0", self.camera_height_m),
                ));
            }
            c.camera.height_m = Some(self.camera_height_m);
        }
        if !self.config_toml_path.is_null() {
            // SAFETY: non-null, and NUL-terminated per this function's contract.
            let path = unsafe { super::path_from_c(self.config_toml_path) };
            c = c.overlaid_with_toml_file(&path)?;
        }
        c.validate()?;
        Ok(c)
    }
}

/// Checks a caller's `struct_size` for a struct this library knows as `known` bytes: at least
/// that, at most 64 KiB (a guard against an uninitialised field).
pub(crate) fn check_struct_size(what: &'static str, size: u32, known: usize) -> Result<usize> {
    let size = size as usize;
    if size < known {
        return Err(Error::invalid(
            format!("{what}.struct_size"),
            format!(
                "{size} is smaller than this library's {what} ({known} bytes); set it to sizeof({what})"
            ),
        ));
    }
    if size > 1 << 16 {
        return Err(Error::invalid(
            format!("{what}.struct_size"),
            format!("{size} is implausible (uninitialised?); set it to sizeof({what})"),
        ));
    }
    Ok(size)
}

/// Reads a caller's config (versioning rules in the module docs).
///
/// # Safety
/// `config` must be NULL or point to at least `config->struct_size` readable bytes.
pub(crate) unsafe fn read_config(config: *const OgsConfig) -> FfiResult<OgsConfig> {
    if config.is_null() {
        return Err(FfiError::Null("config"));
    }
    let known = std::mem::size_of::<OgsConfig>();
    // SAFETY: non-null; struct_size is the first field, present in every version.
    let size = unsafe { std::ptr::addr_of!((*config).struct_size).read_unaligned() };
    let size = check_struct_size("OgsConfig", size, OGS_CONFIG_V1_SIZE as usize)?;
    if size < known {
        // An older header: its fields over the defaults of the ones it does not have.
        let mut value = OgsConfig::defaults();
        // SAFETY: the caller promises `size` readable bytes at `config`, and `size < known`
        // bytes fit in `value`; OgsConfig is plain old data with no invalid bit patterns.
        unsafe {
            std::ptr::copy_nonoverlapping(
                config.cast::<u8>(),
                std::ptr::addr_of_mut!(value).cast::<u8>(),
                size,
            );
        }
        return Ok(value);
    }
    if size > known {
        // SAFETY: the caller promises `size` readable bytes at `config`.
        let tail =
            unsafe { std::slice::from_raw_parts(config.cast::<u8>().add(known), size - known) };
        if let Some(i) = tail.iter().position(|&b| b != 0) {
            return Err(Error::invalid(
                "OgsConfig",
                format!(
                    "byte {} is set, but this library knows only the first {known} bytes (a newer header's field)",
                    known + i
                ),
            )
            .into());
        }
    }
    // SAFETY: at least `known` readable bytes (checked above); OgsConfig is plain old data with
    // no invalid bit patterns.
    Ok(unsafe { config.read_unaligned() })
}

/// Fills `*config` with the defaults: the reference preset, KITTI 06's camera (1226x370), no
/// distortion, every optional field "the preset's". Set `config->struct_size =
/// sizeof(OgsConfig)` first; bytes beyond what this library knows are zeroed.
///
/// Threading: any thread; touches only `*config`.
///
/// # Safety
/// `config` must be NULL or point to `config->struct_size` writable bytes.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ogs_config_default(config: *mut OgsConfig) -> OgsStatus {
    guard("ogs_config_default", || {
        if config.is_null() {
            return Err(FfiError::Null("config"));
        }
        let known = std::mem::size_of::<OgsConfig>();
        // SAFETY: non-null; struct_size is the first field.
        let size = unsafe { std::ptr::addr_of!((*config).struct_size).read_unaligned() };
        let size = check_struct_size("OgsConfig", size, OGS_CONFIG_V1_SIZE as usize)?;
        let mut value = OgsConfig::defaults();
        value.struct_size = size as u32;
        // SAFETY: the caller promises `size` writable bytes at `config`: an older header's
        // smaller struct gets its own bytes of the defaults, a newer one's tail is zeroed.
        unsafe {
            std::ptr::copy_nonoverlapping(
                std::ptr::addr_of!(value).cast::<u8>(),
                config.cast::<u8>(),
                size.min(known),
            );
            if size > known {
                std::ptr::write_bytes(config.cast::<u8>().add(known), 0, size - known);
            }
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn convert(c: OgsConfig) -> Result<SlamConfig> {
        // SAFETY: the tests' paths are NULL or CStrings alive during the call.
        unsafe { c.to_slam_config() }
    }

    fn filled() -> OgsConfig {
        let mut c = OgsConfig::defaults();
        c.struct_size = std::mem::size_of::<OgsConfig>() as u32;
        // SAFETY: a valid OgsConfig.
        assert_eq!(unsafe { ogs_config_default(&mut c) }, OgsStatus::Ok);
        c
    }

    #[test]
    fn the_first_version_ends_where_the_appended_fields_begin() {
        assert_eq!(
            std::mem::offset_of!(OgsConfig, camera_height_m),
            OGS_CONFIG_V1_SIZE as usize
        );
        assert_eq!(
            std::mem::size_of::<OgsConfig>(),
            OGS_CONFIG_V1_SIZE as usize + 8
        );
    }

    #[test]
    fn a_first_version_caller_gets_the_new_fields_defaults() {
        // A caller built against the first header: its struct ends before `camera_height_m`,
        // and the byte after it (here poisoned) is not its to read.
        let mut c = filled();
        c.struct_size = OGS_CONFIG_V1_SIZE;
        c.camera_height_m = 7.0;
        // SAFETY: `c` is a whole OgsConfig, so struct_size bytes are readable.
        let read = unsafe { read_config(&c) }.unwrap();
        assert_eq!(read.camera_height_m, 0.0);
        let s = convert(read).unwrap();
        assert_eq!(s.camera_height_m(), None);
        let mut old = OgsConfig::defaults();
        old.struct_size = OGS_CONFIG_V1_SIZE;
        old.camera_height_m = 9.0;
        // SAFETY: `old` is writable for its whole size.
        assert_eq!(unsafe { ogs_config_default(&mut old) }, OgsStatus::Ok);
        assert_eq!(
            old.camera_height_m, 9.0,
            "the defaults wrote past the caller's struct"
        );
        let mut small = filled();
        small.struct_size = OGS_CONFIG_V1_SIZE - 8;
        // SAFETY: as above.
        assert!(unsafe { read_config(&small) }.is_err());
    }

    #[test]
    fn camera_height_is_passed_and_checked() {
        let mut c = filled();
        c.camera_height_m = 1.65;
        assert_eq!(convert(c).unwrap().camera_height_m(), Some(1.65));
        c.camera_height_m = -1.0;
        assert!(convert(c).is_err());
        c.camera_height_m = f64::NAN;
        assert!(convert(c).is_err());
    }

    #[test]
    fn defaults_are_the_reference_preset_and_overrides_apply() {
        let c = filled();
        let s = convert(c).unwrap();
        assert_eq!(
            s,
            SlamConfig::preset("reference", CameraSection::default()).unwrap()
        );
        let mut c = filled();
        c.preset = OgsPreset::Cpu as u32;
        c.deterministic = 1;
        c.threads = 2;
        c.seed = 7;
        c.max_gaussians = 1000;
        c.distortion[0] = -0.1;
        let s = convert(c).unwrap();
        assert!(s.runtime.deterministic && !s.runtime.async_mapping);
        assert_eq!(s.runtime.backend, BackendKind::Cpu);
        assert_eq!((s.runtime.threads, s.runtime.seed), (2, 7));
        assert_eq!(s.budget.max_gaussians, 1000);
        assert_eq!(s.camera.distortion, Some([-0.1, 0.0, 0.0, 0.0, 0.0]));
        assert_eq!(s.frame.pyramid_levels, 3, "the cpu preset's");
        assert!(!s.mapping.localisation_only);
        let mut c = filled();
        c.localisation_only = 1;
        assert!(convert(c).unwrap().mapping.localisation_only);
        let mut c = filled();
        c.deterministic = 0;
        c.frame_time_budget_ms = 25.0;
        assert_eq!(convert(c).unwrap().tracking.frame_time_budget_ms, 25.0);
    }

    #[test]
    fn out_of_range_fields_are_named() {
        for (edit, field) in [
            (
                (|c: &mut OgsConfig| c.preset = 9) as fn(&mut OgsConfig),
                "OgsConfig.preset",
            ),
            (|c| c.backend = 4, "OgsConfig.backend"),
            (|c| c.deterministic = 2, "OgsConfig.deterministic"),
            (|c| c.async_mapping = -2, "OgsConfig.async_mapping"),
            (|c| c.threads = -5, "OgsConfig.threads"),
            (|c| c.localisation_only = 2, "OgsConfig.localisation_only"),
            (
                |c| c.frame_time_budget_ms = -1.0,
                "OgsConfig.frame_time_budget_ms",
            ),
            (
                |c| c.frame_time_budget_ms = f64::INFINITY,
                "OgsConfig.frame_time_budget_ms",
            ),
            (
                |c| {
                    c.deterministic = 1;
                    c.frame_time_budget_ms = 10.0;
                },
                "tracking.frame_time_budget_ms",
            ),
            (|c| c.camera.fx = f64::NAN, "camera"),
            (
                |c| {
                    c.deterministic = 1;
                    c.threads = 0;
                },
                "runtime.threads",
            ),
        ] {
            let mut c = filled();
            edit(&mut c);
            let err = convert(c).unwrap_err().to_string();
            assert!(err.contains(field), "{field}: {err}");
        }
    }

    #[test]
    fn the_toml_file_overrides_the_struct_key_by_key() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(&path, "[mapping]\nwindow_size = 6\n[runtime]\nseed = 9\n").unwrap();
        let cpath = std::ffi::CString::new(path.to_str().unwrap()).unwrap();
        let mut c = filled();
        c.preset = OgsPreset::Ci as u32;
        c.seed = 3;
        c.config_toml_path = cpath.as_ptr();
        let s = convert(c).unwrap();
        assert_eq!(s.mapping.window_size, 6);
        assert_eq!(s.runtime.seed, 9);
        let ci = SlamConfig::preset("ci", CameraSection::default()).unwrap();
        assert_eq!(
            s.mapping.iterations_per_keyframe, ci.mapping.iterations_per_keyframe,
            "the ci preset's, kept"
        );
        assert_ne!(
            ci.mapping.iterations_per_keyframe,
            SlamConfig::default().mapping.iterations_per_keyframe
        );
        std::fs::write(&path, "[mapping]\nwindow_size = 1\n").unwrap();
        let err = convert(c).unwrap_err().to_string();
        assert!(
            err.contains("c.toml") && err.contains("mapping.window_size"),
            "{err}"
        );
        std::fs::write(&path, "[mapping\n").unwrap();
        let err = convert(c).unwrap_err().to_string();
        assert!(err.contains("c.toml"), "{err}");
    }
}
