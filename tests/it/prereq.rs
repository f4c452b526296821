//! External prerequisites of tests: `../shared` data, a wgpu adapter, ONNX Runtime.
//!
//! On a developer machine a missing prerequisite skips the test with a visible message; under
//! `CI=true` it FAILS, so a broken install step can never turn CI green by skipping.

#![allow(dead_code)]

use std::path::PathBuf;
use std::sync::{Mutex, MutexGuard};

/// True when running under CI (`CI=true`).
pub fn in_ci() -> bool {
    std::env::var("CI")
        .map(|v| v == "true" || v == "1")
        .unwrap_or(false)
}

/// Reports a missing prerequisite: panics under CI, prints a visible SKIP line otherwise.
/// Returns `None` so callers can `let Some(x) = ... else { return };`.
pub fn missing<T>(what: &str) -> Option<T> {
    if in_ci() {
        panic!("prerequisite missing under CI=true: {what}");
    }
    eprintln!("SKIP: prerequisite missing: {what}");
    None
}

/// The project's `../shared` folder.
pub fn shared_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared")
}

/// A path inside `../shared` that must exist, or a skip (fail under CI).
pub fn shared_path(rel: &str) -> Option<PathBuf> {
    let p = shared_dir().join(rel);
    if p.exists() {
        Some(p)
    } else {
        missing(&format!("{} (shared data)", p.display()))
    }
}

static LAVAPIPE_LOCK: Mutex<()> = Mutex::new(());

/// Serialises tests that use the wgpu adapter (lavapipe is slow under contention).
pub fn gpu_lock() -> MutexGuard<'static, ()> {
    LAVAPIPE_LOCK.lock().unwrap_or_else(|e| e.into_inner())
}
