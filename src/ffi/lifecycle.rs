//! Creating and destroying instances, and what they write to disk: the map alone
//! (`ogs_export_map`) or the whole session.

use std::ffi::c_char;
use std::panic::{self, AssertUnwindSafe};

use crate::system::Slam;

use super::config::{OgsConfig, read_config};
use super::status::{FfiError, OgsStatus, guard};
use super::{OgsSlam, path_arg, with_slam};

/// Creates an instance from `*config` and stores it in `*out` (set to NULL on failure). A
/// configuration out of range fails with a message naming the field.
///
/// Threading: any thread; the new instance may then be used from any thread, one at a time.
/// Set the log callback (`ogs_set_log_callback`) before the first `ogs_create` so that the
/// instance's threads log through it from their start.
///
/// # Safety
/// `config` must be NULL or a valid `OgsConfig` of `config->struct_size` bytes whose
/// `config_toml_path` is NULL or NUL-terminated; `out` must be NULL or valid for writing one
/// pointer.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ogs_create(config: *const OgsConfig, out: *mut *mut OgsSlam) -> OgsStatus {
    guard("ogs_create", || {
        if out.is_null() {
            return Err(FfiError::Null("out"));
        }
        // SAFETY: `out` is non-null and writable per the contract.
        unsafe { out.write(std::ptr::null_mut()) };
        // SAFETY: per the contract, `config` is NULL or a readable OgsConfig.
        let c = unsafe { read_config(config) }?;
        // SAFETY: the caller's config_toml_path is NULL or NUL-terminated (ogs_create's contract).
        let slam = Slam::new(unsafe { c.to_slam_config() }?)?;
        // SAFETY: as above.
        unsafe { out.write(OgsSlam::boxed(slam)) };
        Ok(())
    })
}

/// Destroys an instance: waits for its mapping thread, frees everything. NULL is a no-op.
///
/// Threading: any thread, once no other call on `slam` is running; `slam` is invalid afterwards.
///
/// # Safety
/// `slam` must be NULL or a pointer from `ogs_create`/`ogs_load_session` not destroyed before.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ogs_destroy(slam: *mut OgsSlam) {
    if slam.is_null() {
        return;
    }
    // SAFETY: per the contract, `slam` came from Box::into_raw in OgsSlam::boxed and is not
    // used again.
    let handle = unsafe { Box::from_raw(slam) };
    // A panic in a destructor (the mapper thread's join) must not cross into C either.
    if panic::catch_unwind(AssertUnwindSafe(move || drop(handle))).is_err() {
        tracing::error!(target: "opengs_slam::ffi", "panic while destroying an instance (memory may leak)");
    }
}

/// Waits until the mapper has processed every keyframe handed to it (a no-op when mapping runs
/// inline), so that poses and the map are final; then runs the final colour refinement (the map
/// optimised against every stored keyframe with all poses held: no pose changes), bounded by the
/// config's `mapping.final_refinement_iterations` and `final_refinement_max_s` (the `reference`
/// preset: at most 10 s; `ci`: 200 iterations, no time bound). In the `reference` preset it also
/// densifies (`final_refinement_densify_every`): the map may grow, never past its budget, by at
/// most `final_refinement_densify_max_growth` times. It runs again only after new keyframes.
///
/// Threading: one call per instance at a time; blocks the calling thread.
///
/// # Safety
/// `slam` must be NULL or a live instance.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ogs_finish(slam: *mut OgsSlam) -> OgsStatus {
    guard("ogs_finish", || {
        // SAFETY: per the contract.
        unsafe { with_slam(slam, |s| Ok(s.finish()?)) }
    })
}

/// Writes the latest map snapshot to `path` as a 3DGS PLY (the path's bytes as they are on
/// Unix, UTF-8 elsewhere). `OGS_STATUS_INVALID_STATE` before the map exists (no frame has
/// initialised it and no session was loaded): nothing is written.
///
/// Threading: one call per instance at a time.
///
/// # Safety
/// `slam` must be NULL or a live instance; `path` NULL or a NUL-terminated string.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ogs_export_map(slam: *mut OgsSlam, path: *const c_char) -> OgsStatus {
    guard("ogs_export_map", || {
        // SAFETY: per the contract.
        let path = unsafe { path_arg(path, "path") }?;
        // SAFETY: per the contract.
        unsafe { with_slam(slam, |s| Ok(s.export_map(&path)?)) }
    })
}

/// Writes the session (map, keyframes at the mapping resolution, poses, exposures, scene scale,
/// trajectory, configuration) into the folder `dir`, created if needed; an existing session
/// there is replaced only once the new one is complete. Waits for pending mapping first.
/// `OGS_STATUS_INVALID_STATE` before the map exists (nothing to resume yet).
///
/// Threading: one call per instance at a time.
///
/// # Safety
/// `slam` must be NULL or a live instance; `dir` NULL or a NUL-terminated string.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ogs_save_session(slam: *mut OgsSlam, dir: *const c_char) -> OgsStatus {
    guard("ogs_save_session", || {
        // SAFETY: per the contract.
        let dir = unsafe { path_arg(dir, "dir") }?;
        // SAFETY: per the contract.
        unsafe { with_slam(slam, |s| Ok(s.save_session(&dir)?)) }
    })
}

/// Creates an instance from the session in `dir` with `*config` and stores it in `*out` (NULL
/// on failure). The instance continues where the session was saved: frame ids go on after the
/// last saved one, timestamps must be later than its. The camera and the frame scales of
/// `*config` must match the session's; other settings may differ (e.g. localisation-only mode,
/// `[mapping] localisation_only = true` in the TOML file). A missing, truncated or corrupt
/// session fails with a message naming the file.
///
/// Threading: any thread (as `ogs_create`).
///
/// # Safety
/// As `ogs_create`; `dir` NULL or a NUL-terminated string.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ogs_load_session(
    dir: *const c_char,
    config: *const OgsConfig,
    out: *mut *mut OgsSlam,
) -> OgsStatus {
    guard("ogs_load_session", || {
        if out.is_null() {
            return Err(FfiError::Null("out"));
        }
        // SAFETY: `out` is non-null and writable per the contract.
        unsafe { out.write(std::ptr::null_mut()) };
        // SAFETY: per the contract.
        let dir = unsafe { path_arg(dir, "dir") }?;
        // SAFETY: per the contract.
        let c = unsafe { read_config(config) }?;
        // SAFETY: the caller's config_toml_path is NULL or NUL-terminated (the contract).
        let slam = Slam::load_session(&dir, unsafe { c.to_slam_config() }?)?;
        // SAFETY: as above.
        unsafe { out.write(OgsSlam::boxed(slam)) };
        Ok(())
    })
}
