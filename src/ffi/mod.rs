//! The stable C ABI (`include/opengs_slam.h`, generated from this module by cbindgen).
//!
//! Every entry point checks its pointers and buffer sizes, runs its body under
//! `status::guard` (panics are caught: nothing unwinds into C) and returns an [`OgsStatus`];
//! the message of a failure is in the thread-local [`status::ogs_last_error`].
//!
//! Threading contract (repeated per function in the header): an [`OgsSlam`] may be used from any
//! thread, but from one at a time: calls on one instance must not overlap (the library does not
//! lock). Different instances are independent. The log callback is process-global.
//!
//! A panic inside a call on an instance poisons it: later calls on it return
//! `OGS_STATUS_INVALID_STATE`, and only `ogs_destroy` is useful.

// The declaration order is the header's order (cbindgen reads the modules in this order).
pub(crate) mod status;

pub(crate) mod log;

pub(crate) mod config;

pub(crate) mod lifecycle;

pub(crate) mod frames;

pub(crate) mod poses;

pub(crate) mod render;

pub(crate) mod report;

use std::ffi::{CStr, c_char};
use std::panic::{self, AssertUnwindSafe};
use std::path::PathBuf;

use crate::error::Error;
use crate::system::Slam;

pub use config::{
    OGS_CONFIG_V1_SIZE, OgsBackend, OgsConfig, OgsIntrinsics, OgsPreset, ogs_config_default,
};
pub use frames::{OgsImage, OgsPixelFormat, ogs_push_frame, ogs_push_frame_with_pose};
pub use lifecycle::{
    ogs_create, ogs_destroy, ogs_export_map, ogs_finish, ogs_load_session, ogs_save_session,
};
pub use log::{OgsLogCallback, OgsLogLevel, ogs_set_log_callback};
pub use poses::{
    OGS_LATEST_FRAME, OgsFrameResult, OgsFrameState, OgsQuaternion, ogs_get_pose,
    ogs_get_trajectory, ogs_set_initial_pose,
};
pub use render::{OgsRenderBuffers, ogs_render_view};
pub use report::{
    OGS_MAPPER_ERROR_LEN, OGS_SLAM_STATUS_V1_SIZE, OgsMapperState, OgsSlamStatus, ogs_poll_status,
};
pub use status::{OgsStatus, ogs_last_error, ogs_version};

use status::{FfiError, FfiResult};

/// The version of this C ABI (the shared library's soname is `libopengs_slam.so.<ABI>`).
pub const OGS_ABI_VERSION: u32 = 0;

/// An opaque SLAM instance (`ogs_create`, `ogs_load_session`; freed by `ogs_destroy`).
pub struct OgsSlam {
    slam: Slam,
    /// Set when a call panicked: the instance's invariants may be broken.
    poisoned: bool,
    /// Frames this layer refused before the library saw them (a NULL `data`, an unknown pixel
    /// format, an unreadable pose): the status counts them with the library's refusals.
    frames_refused_here: u64,
}

impl OgsSlam {
    fn boxed(slam: Slam) -> *mut OgsSlam {
        Box::into_raw(Box::new(OgsSlam {
            slam,
            poisoned: false,
            frames_refused_here: 0,
        }))
    }
}

/// Runs `body` on the handle `handle` points to (NULL and poisoned instances refused); a panic
/// inside poisons the instance before the guard reports it.
///
/// # Safety
/// `handle` must be NULL or a live pointer from `ogs_create`/`ogs_load_session` that no other
/// thread uses during the call.
pub(crate) unsafe fn with_instance<T>(
    handle: *mut OgsSlam,
    body: impl FnOnce(&mut OgsSlam) -> FfiResult<T>,
) -> FfiResult<T> {
    // SAFETY: per this function's contract, `handle` is NULL or valid and unaliased.
    let h = unsafe { handle.as_mut() }.ok_or(FfiError::Null("slam"))?;
    if h.poisoned {
        return Err(Error::InvalidState(
            "the instance was poisoned by an earlier internal panic; destroy it".into(),
        )
        .into());
    }
    match panic::catch_unwind(AssertUnwindSafe(|| body(&mut *h))) {
        Ok(r) => r,
        Err(payload) => {
            h.poisoned = true;
            panic::resume_unwind(payload)
        }
    }
}

/// [`with_instance`] for a body that needs only the library's instance.
///
/// # Safety
/// As [`with_instance`].
pub(crate) unsafe fn with_slam<T>(
    handle: *mut OgsSlam,
    body: impl FnOnce(&mut Slam) -> FfiResult<T>,
) -> FfiResult<T> {
    // SAFETY: per this function's contract.
    unsafe { with_instance(handle, |h| body(&mut h.slam)) }
}

/// A caller's NUL-terminated path (bytes taken as they are on Unix, UTF-8 elsewhere).
///
/// # Safety
/// `p` must be non-null and point to a NUL-terminated string.
pub(crate) unsafe fn path_from_c(p: *const c_char) -> PathBuf {
    // SAFETY: per this function's contract.
    let bytes = unsafe { CStr::from_ptr(p) }.to_bytes();
    #[cfg(unix)]
    {
        use std::os::unix::ffi::OsStrExt;
        PathBuf::from(std::ffi::OsStr::from_bytes(bytes))
    }
    #[cfg(not(unix))]
    {
        PathBuf::from(String::from_utf8_lossy(bytes).into_owned())
    }
}

/// [`path_from_c`] for an argument that may be NULL (refused, naming it) or empty.
///
/// # Safety
/// `p` must be NULL or point to a NUL-terminated string.
pub(crate) unsafe fn path_arg(p: *const c_char, what: &'static str) -> FfiResult<PathBuf> {
    if p.is_null() {
        return Err(FfiError::Null(what));
    }
    // SAFETY: non-null, NUL-terminated per this function's contract.
    let path = unsafe { path_from_c(p) };
    if path.as_os_str().is_empty() {
        return Err(Error::invalid(what, "is empty").into());
    }
    Ok(path)
}

/// Writes `value` through `out` when it is not NULL.
///
/// # Safety
/// `out` must be NULL or valid for a write of `T`.
pub(crate) unsafe fn write_opt<T>(out: *mut T, value: T) {
    if !out.is_null() {
        // SAFETY: non-null and valid per this function's contract.
        unsafe { out.write(value) };
    }
}

/// Static checks of the handle's thread contract: `Slam` must be `Send` for "any thread, one at
/// a time" to hold.
const _: () = {
    const fn assert_send<T: Send>() {}
    assert_send::<Slam>();
};

#[cfg(test)]
mod tests {
    use super::status::{OgsStatus, guard, last_error_text};
    use super::*;
    use crate::system::SlamConfig;
    use crate::system::config::CameraSection;

    #[test]
    fn a_panic_inside_an_instance_poisons_it() {
        let camera = CameraSection {
            width: 32,
            height: 24,
            fx: 30.0,
            fy: 30.0,
            cx: 15.5,
            cy: 11.5,
            distortion: None,
            t_vehicle_camera: None,
            height_m: None,
        };
        let slam = Slam::new(SlamConfig::preset("ci", camera).unwrap()).unwrap();
        let handle = OgsSlam::boxed(slam);
        // SAFETY (whole test): `handle` is live and used by this thread only until destroyed.
        let s = guard("ogs_test", || unsafe {
            with_slam(handle, |_| -> FfiResult { panic!("inside the instance") })
        });
        assert_eq!(s, OgsStatus::Panic);
        assert!(last_error_text().contains("inside the instance"));
        let s = guard("ogs_test", || unsafe { with_slam(handle, |_| Ok(())) });
        assert_eq!(s, OgsStatus::InvalidState);
        assert!(
            last_error_text().contains("poisoned"),
            "{}",
            last_error_text()
        );
        let s = guard("ogs_test", || unsafe {
            with_slam(std::ptr::null_mut(), |_| Ok(()))
        });
        assert_eq!(s, OgsStatus::NullPointer);
        unsafe { lifecycle::ogs_destroy(handle) };
    }
}
