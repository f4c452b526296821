//! Forwarding the library's `tracing` events to a C callback (a C host cannot see `tracing`).
//!
//! The first `ogs_set_log_callback` installs a small process-global `tracing` subscriber (no
//! `tracing-subscriber` dependency: the library's default build must carry the C API); later
//! calls swap the callback or its level. Spans are not reported; an event's fields other than
//! its message are appended as ` key=value`.

use std::ffi::{CString, c_char, c_void};
use std::fmt::Write as _;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::sync::{Mutex, OnceLock};

use tracing::field::{Field, Visit};
use tracing::span::{Attributes, Id, Record};
use tracing::{Event, Level, Metadata, Subscriber};

use crate::error::Error;

use super::status::{OgsStatus, guard};

/// Severity of a log message (`max_level` of `ogs_set_log_callback`; smaller is more severe).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OgsLogLevel {
    /// Nothing is reported.
    Off = 0,
    /// Failures.
    Error = 1,
    /// Refused input, fallbacks.
    Warn = 2,
    /// Milestones (instance created, map initialised).
    Info = 3,
    /// Per-frame details.
    Debug = 4,
    /// Everything.
    Trace = 5,
}

/// A log sink: `level` an `OgsLogLevel`, `target` the emitting module (e.g.
/// "opengs_slam::system::slam"), `message` the text; both strings are valid only during the
/// call. `user_data` is passed through.
pub type OgsLogCallback = Option<
    unsafe extern "C" fn(
        user_data: *mut c_void,
        level: u32,
        target: *const c_char,
        message: *const c_char,
    ),
>;

/// The installed callback and its opaque argument.
#[derive(Clone, Copy)]
struct Sink {
    callback: OgsLogCallback,
    user_data: *mut c_void,
}

// SAFETY: `user_data` is an opaque pointer the caller has promised may be used from any thread
// (documented on ogs_set_log_callback); the library never dereferences it.
unsafe impl Send for Sink {}

static SINK: Mutex<Sink> = Mutex::new(Sink {
    callback: None,
    user_data: std::ptr::null_mut(),
});
static MAX_LEVEL: AtomicU32 = AtomicU32::new(0);
/// Whether our subscriber is the global one (Ok) or another was there first (Err).
static INSTALLED: OnceLock<Result<(), String>> = OnceLock::new();

fn level_code(l: &Level) -> u32 {
    match *l {
        Level::ERROR => 1,
        Level::WARN => 2,
        Level::INFO => 3,
        Level::DEBUG => 4,
        Level::TRACE => 5,
    }
}

/// The subscriber that forwards events to [`SINK`].
struct CallbackSubscriber {
    next_span: AtomicU64,
}

/// Collects an event's message and fields.
struct Text(String);

impl Visit for Text {
    fn record_str(&mut self, field: &Field, value: &str) {
        if field.name() == "message" {
            self.0.insert_str(0, value);
        } else {
            let _ = write!(self.0, " {}={value}", field.name());
        }
    }

    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0.insert_str(0, &format!("{value:?}"));
        } else {
            let _ = write!(self.0, " {}={value:?}", field.name());
        }
    }
}

impl Subscriber for CallbackSubscriber {
    fn enabled(&self, metadata: &Metadata<'_>) -> bool {
        level_code(metadata.level()) <= MAX_LEVEL.load(Ordering::Relaxed)
    }

    fn register_callsite(
        &self,
        _metadata: &'static Metadata<'static>,
    ) -> tracing::subscriber::Interest {
        // The level can change at run time: ask `enabled` every time rather than caching.
        tracing::subscriber::Interest::sometimes()
    }

    fn new_span(&self, _span: &Attributes<'_>) -> Id {
        // Ids must be non-zero and unique; spans carry nothing to the callback.
        Id::from_u64(self.next_span.fetch_add(1, Ordering::Relaxed).max(1))
    }

    fn record(&self, _span: &Id, _values: &Record<'_>) {}

    fn record_follows_from(&self, _span: &Id, _follows: &Id) {}

    fn event(&self, event: &Event<'_>) {
        let sink = match SINK.lock() {
            Ok(s) => *s,
            Err(poisoned) => *poisoned.into_inner(),
        };
        let Some(callback) = sink.callback else {
            return;
        };
        let mut text = Text(String::new());
        event.record(&mut text);
        let meta = event.metadata();
        let message = CString::new(text.0.replace('\0', "\\0")).unwrap_or_default();
        let target = CString::new(meta.target().replace('\0', "\\0")).unwrap_or_default();
        // SAFETY: the callback was registered by the caller with this signature; both strings
        // are NUL-terminated and live across the call. The lock is not held, so a callback
        // that logs through the library again does not deadlock.
        unsafe {
            callback(
                sink.user_data,
                level_code(meta.level()),
                target.as_ptr(),
                message.as_ptr(),
            )
        };
    }

    fn enter(&self, _span: &Id) {}

    fn exit(&self, _span: &Id) {}

    fn max_level_hint(&self) -> Option<tracing::level_filters::LevelFilter> {
        // Levels can change at run time, so no static hint narrower than everything.
        Some(tracing::level_filters::LevelFilter::TRACE)
    }
}

/// Routes the library's log messages at `max_level` (an `OgsLogLevel`) and more severe to
/// `callback` (NULL: stop reporting). Process-global: one callback for every instance.
///
/// Call it before the first `ogs_create`: it installs the process's global `tracing`
/// subscriber, and fails with `OGS_STATUS_UNSUPPORTED` if the process already has another (a
/// Rust host that set its own). Later calls replace the callback and level.
///
/// Threading: `callback` is called synchronously on whichever thread logs (the caller's or
/// the mapping thread), possibly concurrently: it must be thread-safe, must return (no
/// longjmp, no C++ exception), and must not destroy the instance that is logging. `user_data`
/// must be usable from any thread.
///
/// # Safety
/// `callback` NULL or a function with this signature that stays callable while installed.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ogs_set_log_callback(
    callback: OgsLogCallback,
    user_data: *mut c_void,
    max_level: u32,
) -> OgsStatus {
    guard("ogs_set_log_callback", || {
        if max_level > OgsLogLevel::Trace as u32 {
            return Err(Error::invalid(
                "max_level",
                format!("{max_level} is not an OgsLogLevel (0..=5)"),
            )
            .into());
        }
        let installed = INSTALLED.get_or_init(|| {
            tracing::subscriber::set_global_default(CallbackSubscriber {
                next_span: AtomicU64::new(1),
            })
            .map_err(|e| e.to_string())
        });
        if let Err(e) = installed {
            return Err(Error::Unsupported(format!(
                "another tracing subscriber was installed first ({e})"
            ))
            .into());
        }
        let mut sink = match SINK.lock() {
            Ok(s) => s,
            Err(poisoned) => poisoned.into_inner(),
        };
        *sink = Sink {
            callback,
            user_data,
        };
        MAX_LEVEL.store(
            if callback.is_some() { max_level } else { 0 },
            Ordering::Relaxed,
        );
        // tracing caches "is this callsite enabled" per callsite; levels changed at run time
        // must invalidate that cache.
        tracing::callsite::rebuild_interest_cache();
        Ok(())
    })
}
