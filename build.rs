//! Build script: the shared library's soname, and the C header generated from `src/ffi/`
//! into `OUT_DIR/opengs_slam.h` (tests/it/ffi.rs compares it with the committed
//! `include/opengs_slam.h`, so a stale header fails the tests); with feature `ipc`, the daemon's
//! wire-type header `include/opengs_ipc.h` (scripts/ipc_check.sh fails on a stale one).

use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=cbindgen.toml");
    println!("cargo:rerun-if-changed=src/ffi");

    // The ABI major version is the soname's suffix (OGS_ABI_VERSION in src/ffi/mod.rs).
    if std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("linux") {
        println!("cargo:rustc-cdylib-link-arg=-Wl,-soname,libopengs_slam.so.0");
    }

    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_default());
    let out = PathBuf::from(std::env::var("OUT_DIR").unwrap_or_default()).join("opengs_slam.h");
    // A header problem must not break the Rust build: on failure the generated file says so,
    // and the header test fails with that text.
    let generated = cbindgen::Config::from_file(root.join("cbindgen.toml"))
        .map_err(|e| e.to_string())
        .and_then(|config| {
            cbindgen::Builder::new()
                .with_config(config)
                .with_src(root.join("src/ffi/mod.rs"))
                .generate()
                .map_err(|e| e.to_string())
        });
    match generated {
        Ok(bindings) => {
            bindings.write_to_file(&out);
        }
        Err(e) => {
            println!("cargo:warning=cbindgen could not generate the C header: {e}");
            let _ = std::fs::write(&out, format!("#error \"cbindgen failed: {e}\"\n"));
        }
    }
    if std::env::var_os("CARGO_FEATURE_IPC").is_some() {
        generate_ipc_header();
    }
}

/// include/opengs_ipc.h from src/ipc/messages.rs and cbindgen_ipc.toml (rewritten only when its
/// text changes, so that an unchanged checkout stays clean).
fn generate_ipc_header() {
    println!("cargo:rerun-if-changed=src/ipc/messages.rs");
    println!("cargo:rerun-if-changed=cbindgen_ipc.toml");
    // Read at run time: the compiled build script is shared by every checkout that uses one
    // target dir, so a path fixed at its compile time would write into another checkout.
    let root = std::path::PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_default());
    let config = match cbindgen::Config::from_file(root.join("cbindgen_ipc.toml")) {
        Ok(c) => c,
        Err(e) => panic!("cbindgen_ipc.toml: {e}"),
    };
    let bindings = match cbindgen::Builder::new()
        .with_config(config)
        .with_src(root.join("src/ipc/messages.rs"))
        .generate()
    {
        Ok(b) => b,
        Err(e) => panic!("generating include/opengs_ipc.h: {e}"),
    };
    let mut text = Vec::new();
    bindings.write(&mut text);
    let out = root.join("include/opengs_ipc.h");
    if std::fs::read(&out).ok().as_deref() != Some(text.as_slice()) {
        if let Err(e) = std::fs::create_dir_all(root.join("include")) {
            panic!("creating include/: {e}");
        }
        if let Err(e) = std::fs::write(&out, &text) {
            panic!("writing {}: {e}", out.display());
        }
    }
}
