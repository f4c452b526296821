//! Prints what this machine offers the project: wgpu adapters, ONNX Runtime, `../shared` data.
//! `.ci/run` ends with it so a CI log shows what the tests actually ran against.

fn main() {
    let instance =
        wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
    if adapters.is_empty() {
        println!("wgpu adapter: none found");
    }
    for a in adapters {
        let info = a.get_info();
        println!(
            "wgpu adapter: {} ({:?}, {:?}, driver {} {})",
            info.name, info.device_type, info.backend, info.driver, info.driver_info
        );
    }
    match std::env::var("ORT_DYLIB_PATH") {
        Ok(path) => match ort::init_from(&path) {
            Ok(builder) => match builder.with_name("inventory").build() {
                Ok(_) => {
                    // The wheel names its library libonnxruntime.so.MAJOR.MINOR.PATCH.
                    let version = path.rsplit(".so.").next().unwrap_or("?");
                    println!(
                        "onnx runtime: version {version} loaded from {path}; {}",
                        ort::info()
                    )
                }
                Err(e) => println!("onnx runtime: environment failed: {e}"),
            },
            Err(e) => println!("onnx runtime: failed to load {path}: {e}"),
        },
        Err(_) => println!("onnx runtime: ORT_DYLIB_PATH not set"),
    }
    let shared = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared");
    for rel in [
        "data/kitti_odometry/sequences/06/image_0/000050.png",
        "data/kitti_odometry/poses/06.txt",
        "data/kitti_odometry/frame_lists/06_stride1-3_seed1.txt",
        "data/trajectories/freiburg1_xyz-groundtruth.txt",
        "models/xfeat.onnx",
        "models/lpips_alex.onnx",
    ] {
        let p = shared.join(rel);
        println!(
            "shared {}: {}",
            rel,
            if p.exists() { "found" } else { "MISSING" }
        );
    }
}
