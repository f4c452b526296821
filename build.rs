//! Build script: generated C headers.
//!
//! `generate_ipc_header` writes include/opengs_ipc.h (the daemon's iceoryx2 wire types) when the
//! `ipc` feature is on. It is one function so that it can sit beside the C API's header step.

fn main() {
    if std::env::var_os("CARGO_FEATURE_IPC").is_some() {
        generate_ipc_header();
    }
}

/// include/opengs_ipc.h from src/ipc/messages.rs and cbindgen_ipc.toml (rewritten only when its
/// text changes, so that an unchanged checkout stays clean).
fn generate_ipc_header() {
    println!("cargo:rerun-if-changed=src/ipc/messages.rs");
    println!("cargo:rerun-if-changed=cbindgen_ipc.toml");
    let root = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"));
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
