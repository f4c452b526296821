//! Status codes, the thread-local last error and the guard every entry point runs its body in:
//! it catches panics (nothing unwinds into C) and turns every outcome into an [`OgsStatus`] plus
//! a message.

use std::cell::RefCell;
use std::ffi::{CString, c_char};
use std::panic::{self, AssertUnwindSafe};

use crate::error::Error;

/// What every `ogs_*` call that can fail returns. Negative codes -1 .. -12 are the library's
/// error kinds (`Error::status_code`); -100 and below are the C layer's own.
#[repr(i32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OgsStatus {
    /// Success.
    Ok = 0,
    /// An argument or configuration value is out of range.
    InvalidInput = -1,
    /// Two inputs that must agree in size do not (e.g. a frame of the wrong size).
    SizeMismatch = -2,
    /// A numerical problem is degenerate.
    Degenerate = -3,
    /// A file could not be read or written.
    Io = -4,
    /// A file's content could not be parsed (truncated map or session, bad TOML).
    Parse = -5,
    /// An image could not be decoded or encoded.
    Image = -6,
    /// The map would exceed its memory budget.
    BudgetExceeded = -7,
    /// Not supported by this backend or build.
    Unsupported = -8,
    /// A GPU error.
    Gpu = -9,
    /// An ONNX Runtime error.
    Onnx = -10,
    /// An IPC error.
    Ipc = -11,
    /// The instance cannot honour the call in its state (no frame yet, no map yet, poisoned by
    /// a panic).
    InvalidState = -12,
    /// A required pointer argument was NULL.
    NullPointer = -100,
    /// A caller buffer is too small; the message (and, where the call has one, the count
    /// out-parameter) says how much is needed.
    BufferTooSmall = -101,
    /// The library panicked; the instance involved is poisoned (destroy it).
    Panic = -102,
    /// A library error this header does not know (a newer library behind an older header).
    Unknown = -103,
}

impl OgsStatus {
    /// The status for a library error.
    pub(crate) fn from_error(e: &Error) -> Self {
        match e.status_code() {
            -1 => OgsStatus::InvalidInput,
            -2 => OgsStatus::SizeMismatch,
            -3 => OgsStatus::Degenerate,
            -4 => OgsStatus::Io,
            -5 => OgsStatus::Parse,
            -6 => OgsStatus::Image,
            -7 => OgsStatus::BudgetExceeded,
            -8 => OgsStatus::Unsupported,
            -9 => OgsStatus::Gpu,
            -10 => OgsStatus::Onnx,
            -11 => OgsStatus::Ipc,
            -12 => OgsStatus::InvalidState,
            _ => OgsStatus::Unknown,
        }
    }
}

/// Why an entry point failed.
#[derive(Debug)]
pub(crate) enum FfiError {
    /// The named pointer argument was NULL.
    Null(&'static str),
    /// The named buffer holds `got` elements, `needed` are required.
    TooSmall {
        what: &'static str,
        needed: usize,
        got: usize,
    },
    /// The library refused.
    Slam(Error),
}

impl From<Error> for FfiError {
    fn from(e: Error) -> Self {
        FfiError::Slam(e)
    }
}

impl std::fmt::Display for FfiError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FfiError::Null(what) => write!(f, "{what} is NULL"),
            FfiError::TooSmall { what, needed, got } => {
                write!(f, "{what} holds {got} elements, {needed} are needed")
            }
            FfiError::Slam(e) => write!(f, "{e}"),
        }
    }
}

impl FfiError {
    fn status(&self) -> OgsStatus {
        match self {
            FfiError::Null(_) => OgsStatus::NullPointer,
            FfiError::TooSmall { .. } => OgsStatus::BufferTooSmall,
            FfiError::Slam(e) => OgsStatus::from_error(e),
        }
    }
}

/// Result of an entry point's body.
pub(crate) type FfiResult<T = ()> = std::result::Result<T, FfiError>;

thread_local! {
    /// The message of this thread's last failed call ("" after a successful one).
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_last_error(message: String) {
    // An interior NUL would cut the C string short; spell it out instead.
    let text = CString::new(message.replace('\0', "\\0")).unwrap_or_default();
    LAST_ERROR.with(|e| *e.borrow_mut() = text);
}

fn clear_last_error() {
    LAST_ERROR.with(|e| {
        let mut e = e.borrow_mut();
        if !e.as_bytes().is_empty() {
            *e = CString::default();
        }
    });
}

/// The text of a panic payload (`panic!` with a literal or a formatted message).
fn panic_text(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_owned()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "(non-text panic payload)".to_owned()
    }
}

/// Runs the body of entry point `name`: catches a panic, records the message of a failure (or
/// clears it on success) and returns the status.
pub(crate) fn guard(name: &'static str, body: impl FnOnce() -> FfiResult) -> OgsStatus {
    match panic::catch_unwind(AssertUnwindSafe(body)) {
        Ok(Ok(())) => {
            clear_last_error();
            OgsStatus::Ok
        }
        Ok(Err(e)) => {
            set_last_error(format!("{name}: {e}"));
            tracing::debug!(target: "opengs_slam::ffi", call = name, error = %e, "call failed");
            e.status()
        }
        Err(payload) => {
            let text = panic_text(payload.as_ref());
            set_last_error(format!("{name}: internal panic: {text}"));
            tracing::error!(target: "opengs_slam::ffi", call = name, panic = %text, "panic caught at the C boundary");
            OgsStatus::Panic
        }
    }
}

/// The message of the calling thread's last failed `ogs_*` call, or "" when the last call
/// succeeded. Never NULL.
///
/// Threading: per thread. The pointer stays valid until the next `ogs_*` call on this thread
/// (other than `ogs_last_error` itself); copy the text to keep it.
#[unsafe(no_mangle)]
pub extern "C" fn ogs_last_error() -> *const c_char {
    // `with` only fails during thread teardown; a static empty string is the safe answer then.
    LAST_ERROR
        .try_with(|e| e.borrow().as_ptr())
        .unwrap_or(c"".as_ptr())
}

/// The library version, e.g. "0.1.0" (a static string, never NULL).
///
/// Threading: any thread, any time.
#[unsafe(no_mangle)]
pub extern "C" fn ogs_version() -> *const c_char {
    const VERSION: &std::ffi::CStr = match std::ffi::CStr::from_bytes_with_nul(
        concat!(env!("CARGO_PKG_VERSION"), "\0").as_bytes(),
    ) {
        Ok(v) => v,
        Err(_) => c"unknown",
    };
    VERSION.as_ptr()
}

/// The text `ogs_last_error` currently points to (for the tests).
#[cfg(test)]
pub(crate) fn last_error_text() -> String {
    // SAFETY: ogs_last_error returns a valid NUL-terminated string owned by this thread, and no
    // ogs_* call happens while it is read.
    unsafe { std::ffi::CStr::from_ptr(ogs_last_error()) }
        .to_string_lossy()
        .into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every error kind, by an exhaustive match: a new variant fails to compile here until the
    /// C status table above has it.
    fn one_of_each() -> Vec<Error> {
        let all = vec![
            Error::invalid("a", "b"),
            Error::size_mismatch("a", 1, 2),
            Error::degenerate("a", "b"),
            Error::io("p", std::io::Error::other("x")),
            Error::parse("p", 1, "x"),
            Error::Image {
                path: "p".into(),
                reason: "x".into(),
            },
            Error::BudgetExceeded {
                what: "g".into(),
                requested: 2,
                limit: 1,
            },
            Error::Unsupported("x".into()),
            Error::Gpu("x".into()),
            Error::Onnx("x".into()),
            Error::Ipc("x".into()),
            Error::InvalidState("x".into()),
        ];
        for e in &all {
            match e {
                Error::InvalidInput { .. }
                | Error::SizeMismatch { .. }
                | Error::Degenerate { .. }
                | Error::Io { .. }
                | Error::Parse { .. }
                | Error::Image { .. }
                | Error::BudgetExceeded { .. }
                | Error::Unsupported(_)
                | Error::Gpu(_)
                | Error::Onnx(_)
                | Error::Ipc(_)
                | Error::InvalidState(_) => {}
            }
        }
        all
    }

    #[test]
    fn every_error_kind_has_its_own_status_equal_to_its_code() {
        let errors = one_of_each();
        let mut seen = std::collections::HashSet::new();
        for e in &errors {
            let s = OgsStatus::from_error(e);
            assert_ne!(s, OgsStatus::Unknown, "{e}");
            assert_eq!(s as i32, e.status_code(), "{e}");
            assert!(seen.insert(s as i32), "{e}");
        }
        assert_eq!(seen.len(), 12);
    }

    #[test]
    fn panics_become_a_status_and_a_message_and_success_clears_it() {
        let s = guard("ogs_test", || panic!("boom {}", 42));
        assert_eq!(s, OgsStatus::Panic);
        let text = last_error_text();
        assert!(
            text.contains("ogs_test") && text.contains("boom 42"),
            "{text}"
        );
        assert_eq!(guard("ogs_test", || Ok(())), OgsStatus::Ok);
        assert_eq!(last_error_text(), "");
        let s = guard("ogs_test", || Err(FfiError::Null("image")));
        assert_eq!(s, OgsStatus::NullPointer);
        assert_eq!(last_error_text(), "ogs_test: image is NULL");
        let s = guard("ogs_test", || {
            Err(Error::invalid("frame", "contains \0 a nul").into())
        });
        assert_eq!(s, OgsStatus::InvalidInput);
        assert!(last_error_text().contains("\\0 a nul"));
    }

    #[test]
    fn last_error_is_per_thread() {
        let _ = guard("ogs_test", || Err(FfiError::Null("x")));
        std::thread::spawn(|| assert_eq!(last_error_text(), ""))
            .join()
            .unwrap();
        assert!(last_error_text().contains("x is NULL"));
    }

    #[test]
    fn version_is_the_crate_version() {
        // SAFETY: ogs_version returns a static NUL-terminated string.
        let v = unsafe { std::ffi::CStr::from_ptr(ogs_version()) };
        assert_eq!(v.to_str().unwrap(), env!("CARGO_PKG_VERSION"));
    }
}
