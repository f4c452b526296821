//! The fuzz harnesses: one function per target, fed raw bytes. The cargo-fuzz targets
//! (`fuzz/fuzz_targets/*.rs`, libFuzzer) and the stable property tests (`tests/it/fuzz_props.rs`,
//! random and mutated inputs for a few seconds in CI) include this same file, so neither rots.
//!
//! A harness feeds its input to one parser or entry point and panics only where the library has
//! a bug: a panic inside the library, `OGS_STATUS_PANIC` from the C ABI, a refusal without a
//! message, or a broken round trip (what parsed must write and parse back the same). Files go to
//! a scratch folder per process, target and thread, rewritten on every input.

#![allow(dead_code, reason = "each fuzz target uses one harness")]

use std::ffi::{CStr, CString};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use arbitrary::{Arbitrary, Unstructured};

use opengs_slam::dataset::{
    Calibration, FrameList, KittiCamera, Sequence, TumOptions, WaymoOptions, open_kitti, open_tum,
    open_waymo,
};
use opengs_slam::ffi::{
    OgsConfig, OgsImage, OgsSlam, OgsStatus, ogs_config_default, ogs_create, ogs_destroy,
    ogs_last_error, ogs_push_frame, ogs_push_frame_with_pose,
};
use opengs_slam::gaussians::{read_ply, write_ply};
use opengs_slam::system::{CameraSection, Slam, SlamConfig};

/// Every target's name and harness, for the property tests and `scripts/fuzz`.
pub const TARGETS: [(&str, fn(&[u8])); 13] = [
    ("ply", ply),
    ("config_toml", config_toml),
    ("c_config", c_config),
    ("intrinsics_txt", intrinsics_txt),
    ("frame_list", frame_list),
    ("kitti_folder", kitti_folder),
    ("tum_folder", tum_folder),
    ("waymo_folder", waymo_folder),
    ("push_frame", push_frame),
    ("ipc_header", ipc_header),
    ("session_manifest", session_manifest),
    ("session_files", session_files),
    ("session_folder", session_folder),
];

/// A scratch folder for `target` in this process and thread (created empty on first use).
fn scratch(target: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!(
        "ogs-fuzz-{}-{target}-{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch folder");
    dir
}

fn write(path: &Path, bytes: &[u8]) {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).expect("scratch parent");
    }
    std::fs::write(path, bytes).expect("scratch file");
}

/// A library error must say something.
fn check_error(e: &opengs_slam::Error) {
    assert!(
        !e.to_string().trim().is_empty(),
        "an error without a message: {e:?}"
    );
}

fn text(u: &mut Unstructured<'_>) -> String {
    String::arbitrary(u).unwrap_or_default()
}

/// PLY import; what imports writes and imports back the same.
pub fn ply(data: &[u8]) {
    match read_ply(data, Path::new("fuzz.ply")) {
        Ok(map) => {
            let mut bytes = Vec::new();
            write_ply(&map, &mut bytes).expect("an imported map writes");
            let again = read_ply(&bytes, Path::new("again.ply")).expect("a written map reads");
            assert_eq!(again.len(), map.len(), "PLY round trip changed the count");
        }
        Err(e) => check_error(&e),
    }
}

/// The configuration TOML; what parses writes and parses back the same.
pub fn config_toml(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    match SlamConfig::from_toml_str(text) {
        Ok(c) => {
            let back = SlamConfig::from_toml_str(&c.to_toml_string().expect("writes"))
                .expect("a written config parses");
            assert_eq!(back, c, "config round trip");
        }
        Err(e) => check_error(&e),
    }
}

fn last_error() -> String {
    // SAFETY: ogs_last_error never returns NULL.
    unsafe { CStr::from_ptr(ogs_last_error()) }
        .to_string_lossy()
        .into_owned()
}

/// `ogs_create` with arbitrary struct fields and an arbitrary TOML file.
pub fn c_config(data: &[u8]) {
    let mut u = Unstructured::new(data);
    // SAFETY: all-zero is a valid OgsConfig (NULL path, zero numbers).
    let mut c: OgsConfig = unsafe { std::mem::zeroed() };
    c.struct_size = std::mem::size_of::<OgsConfig>() as u32;
    // SAFETY: valid, writable, struct_size set.
    assert_eq!(unsafe { ogs_config_default(&mut c) }, OgsStatus::Ok);
    let small = |u: &mut Unstructured<'_>, n: u32| u.int_in_range(0..=n).unwrap_or(0);
    c.preset = small(&mut u, 5);
    c.backend = small(&mut u, 4);
    c.deterministic = small(&mut u, 3) as i32 - 1;
    c.async_mapping = small(&mut u, 3) as i32 - 1;
    c.threads = small(&mut u, 4) as i32 - 1;
    c.camera.width = u.arbitrary().unwrap_or(32);
    c.camera.height = u.arbitrary().unwrap_or(24);
    c.camera.fx = u.arbitrary().unwrap_or(30.0);
    c.camera.fy = u.arbitrary().unwrap_or(30.0);
    c.camera.cx = u.arbitrary().unwrap_or(15.5);
    c.camera.cy = u.arbitrary().unwrap_or(11.5);
    c.max_gaussians = u.arbitrary().unwrap_or(0);
    c.localisation_only = small(&mut u, 2);
    c.frame_time_budget_ms = u.arbitrary().unwrap_or(0.0);
    let dir = scratch("c_config");
    let toml_path = dir.join("c.toml");
    write(&toml_path, text(&mut u).as_bytes());
    let toml_c = CString::new(toml_path.to_str().expect("utf-8 scratch")).expect("no NUL");
    if u.arbitrary().unwrap_or(false) {
        c.config_toml_path = toml_c.as_ptr();
    }
    // A camera that would need gigabytes is refused by its size; keep the accepted ones small
    // so that an input does not spend the run allocating.
    if u64::from(c.camera.width) * u64::from(c.camera.height) > 1 << 16 && c.camera.width < 1 << 15
    {
        return;
    }
    let mut slam: *mut OgsSlam = std::ptr::null_mut();
    // SAFETY: valid config (its path outlives the call) and out pointer.
    let s = unsafe { ogs_create(&c, &mut slam) };
    assert_ne!(s, OgsStatus::Panic, "{}", last_error());
    if s == OgsStatus::Ok {
        // SAFETY: created just now, destroyed once.
        unsafe { ogs_destroy(slam) };
    } else {
        assert!(slam.is_null());
        assert!(!last_error().is_empty(), "refused without a message: {s:?}");
    }
}

/// `intrinsics.txt`; what parses writes and parses back the same.
pub fn intrinsics_txt(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    match Calibration::parse(text, Path::new("intrinsics.txt")) {
        Ok(c) => {
            let back = Calibration::parse(&c.to_text(), Path::new("again.txt"))
                .expect("a written calibration parses");
            assert_eq!(back, c, "calibration round trip");
        }
        Err(e) => check_error(&e),
    }
}

/// A frame list (`--frames`).
pub fn frame_list(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    match FrameList::parse(text, Path::new("frames.txt")) {
        Ok(l) => assert!(!l.is_empty() || l.indices().is_empty()),
        Err(e) => check_error(&e),
    }
}

/// A tiny PNG, written once per process.
fn png() -> &'static [u8] {
    static PNG: OnceLock<Vec<u8>> = OnceLock::new();
    PNG.get_or_init(|| {
        let img = image::RgbImage::from_fn(8, 6, |x, y| {
            image::Rgb([(x * 30) as u8, (y * 40) as u8, 90])
        });
        let mut bytes = std::io::Cursor::new(Vec::new());
        img.write_to(&mut bytes, image::ImageFormat::Png)
            .expect("png");
        bytes.into_inner()
    })
}

/// Opening a sequence read its files: its frames' metadata and ground truth are usable.
fn touch_sequence(seq: &impl Sequence) {
    for i in 0..seq.len().min(3) {
        let _ = seq.frame(i);
    }
}

/// A KITTI odometry layout with arbitrary `calib.txt`, `times.txt`, ground-truth poses and up
/// to three frames present.
pub fn kitti_folder(data: &[u8]) {
    let mut u = Unstructured::new(data);
    let root = scratch("kitti_folder");
    let seq = root.join("sequences").join("00");
    write(&seq.join("calib.txt"), text(&mut u).as_bytes());
    write(&seq.join("times.txt"), text(&mut u).as_bytes());
    if u.arbitrary().unwrap_or(false) {
        write(&root.join("poses").join("00.txt"), text(&mut u).as_bytes());
    }
    let frames = u.int_in_range(0..=3).unwrap_or(0);
    std::fs::create_dir_all(seq.join("image_0")).expect("image folder");
    for i in 0..frames {
        write(&seq.join("image_0").join(format!("{i:06}.png")), png());
    }
    match open_kitti(&seq, KittiCamera::Grey0) {
        Ok(s) => touch_sequence(&s),
        Err(e) => check_error(&e),
    }
}

/// A TUM RGB-D layout with arbitrary `intrinsics.txt`, `rgb.txt` and `groundtruth.txt`.
pub fn tum_folder(data: &[u8]) {
    let mut u = Unstructured::new(data);
    let dir = scratch("tum_folder").join("rgbd_dataset_fuzz");
    if u.arbitrary().unwrap_or(true) {
        write(&dir.join("intrinsics.txt"), text(&mut u).as_bytes());
    }
    write(&dir.join("rgb.txt"), text(&mut u).as_bytes());
    if u.arbitrary().unwrap_or(false) {
        write(&dir.join("groundtruth.txt"), text(&mut u).as_bytes());
    }
    for name in ["rgb/1.png", "rgb/2.png"] {
        write(&dir.join(name), png());
    }
    match open_tum(&dir, &TumOptions::default()) {
        Ok(s) => touch_sequence(&s),
        Err(e) => check_error(&e),
    }
}

/// The Waymo layout with arbitrary `calib.toml`, `times.txt` and pose files.
pub fn waymo_folder(data: &[u8]) {
    let mut u = Unstructured::new(data);
    let dir = scratch("waymo_folder");
    write(&dir.join("calib.toml"), text(&mut u).as_bytes());
    if u.arbitrary().unwrap_or(false) {
        write(&dir.join("times.txt"), text(&mut u).as_bytes());
    }
    let frames = u.int_in_range(1..=2).unwrap_or(1);
    let with_gt = u.arbitrary().unwrap_or(false);
    for i in 0..frames {
        write(&dir.join("rgb").join(format!("{i:03}.png")), png());
        if with_gt {
            write(
                &dir.join("gt").join(format!("{i:03}.txt")),
                text(&mut u).as_bytes(),
            );
        }
    }
    match open_waymo(&dir, &WaymoOptions::default()) {
        Ok(s) => touch_sequence(&s),
        Err(e) => check_error(&e),
    }
}

const CAM_W: u32 = 32;
const CAM_H: u32 = 24;

/// A live instance per thread for `push_frame` (the `ci` preset on a 32 x 24 camera).
struct Live(*mut OgsSlam);

impl Drop for Live {
    fn drop(&mut self) {
        // SAFETY: created by ogs_create, destroyed once.
        unsafe { ogs_destroy(self.0) };
    }
}

thread_local! {
    static LIVE: Live = {
        // SAFETY: all-zero is a valid OgsConfig.
        let mut c: OgsConfig = unsafe { std::mem::zeroed() };
        c.struct_size = std::mem::size_of::<OgsConfig>() as u32;
        // SAFETY: valid and writable.
        unsafe { ogs_config_default(&mut c) };
        c.preset = 3;
        c.camera.width = CAM_W;
        c.camera.height = CAM_H;
        c.camera.fx = 30.0;
        c.camera.fy = 30.0;
        c.camera.cx = 15.5;
        c.camera.cy = 11.5;
        c.threads = 1;
        let mut slam = std::ptr::null_mut();
        // SAFETY: valid config and out pointer.
        let s = unsafe { ogs_create(&c, &mut slam) };
        assert_eq!(s, OgsStatus::Ok, "{}", last_error());
        Live(slam)
    };
}

/// `ogs_push_frame` (and `_with_pose`) on a live instance with arbitrary size, stride, format,
/// length, timestamp, mask and pose. The buffers are the harness's own and `data_len` never
/// exceeds them, so what this finds is the library's.
pub fn push_frame(data: &[u8]) {
    let mut u = Unstructured::new(data);
    let pick = |u: &mut Unstructured<'_>, exact: u32| -> u32 {
        match u.int_in_range(0..=3).unwrap_or(0) {
            0 => exact,
            1 => u.int_in_range(0..=64).unwrap_or(0),
            2 => u.arbitrary().unwrap_or(0),
            _ => exact.wrapping_add(u.int_in_range(0..=2).unwrap_or(0)),
        }
    };
    let width = pick(&mut u, CAM_W);
    let height = pick(&mut u, CAM_H);
    let format: u32 = u.int_in_range(0..=4).unwrap_or(1);
    let bpp = [1usize, 3, 3, 4, 3][format as usize];
    let stride = match u.int_in_range(0..=2).unwrap_or(0) {
        0 => width as usize * bpp,
        1 => width as usize * bpp + u.int_in_range(0..=7).unwrap_or(0),
        _ => u.arbitrary::<u16>().unwrap_or(0) as usize,
    };
    let cap = 64 * 64 * 4 + 64;
    let mut buf = vec![0u8; cap];
    let fill: Vec<u8> = u.arbitrary().unwrap_or_default();
    for (i, b) in buf.iter_mut().enumerate() {
        *b = fill
            .get(i % fill.len().max(1))
            .copied()
            .unwrap_or((i * 37 % 251) as u8);
    }
    let data_len = u.int_in_range(0..=cap).unwrap_or(cap);
    let image = OgsImage {
        data: if u.int_in_range(0..=15).unwrap_or(1) == 0 {
            std::ptr::null()
        } else {
            buf.as_ptr()
        },
        data_len,
        width,
        height,
        stride_bytes: stride,
        format,
    };
    let mask_buf = vec![u.arbitrary::<u8>().unwrap_or(255); (CAM_W * CAM_H) as usize];
    let mask = OgsImage {
        data: mask_buf.as_ptr(),
        data_len: mask_buf.len(),
        width: pick(&mut u, CAM_W),
        height: CAM_H,
        stride_bytes: CAM_W as usize,
        format: u.int_in_range(0..=1).unwrap_or(0),
    };
    let with_mask = u.arbitrary().unwrap_or(false);
    let timestamp: i64 = u.arbitrary().unwrap_or(0);
    let pose: [f64; 16] = u.arbitrary().unwrap_or([0.0; 16]);
    let with_pose = u.int_in_range(0..=7).unwrap_or(1) == 0;
    LIVE.with(|live| {
        let mask_ptr = if with_mask {
            &mask as *const OgsImage
        } else {
            std::ptr::null()
        };
        // SAFETY: live instance; every buffer outlives the call and holds data_len bytes.
        let s = unsafe {
            if with_pose {
                ogs_push_frame_with_pose(
                    live.0,
                    &image,
                    timestamp,
                    pose.as_ptr(),
                    mask_ptr,
                    std::ptr::null_mut(),
                )
            } else {
                ogs_push_frame(live.0, &image, timestamp, mask_ptr, std::ptr::null_mut())
            }
        };
        assert_ne!(s, OgsStatus::Panic, "{}", last_error());
        if s != OgsStatus::Ok {
            assert!(!last_error().is_empty(), "refused without a message: {s:?}");
        }
    });
}

/// The daemon's frame-header validation and the view it makes of the payload: a header that
/// validates describes bytes the payload holds, and the library reads them without panicking.
#[cfg(feature = "ipc")]
pub fn ipc_header(data: &[u8]) {
    use opengs_slam::ipc::FrameHeader;
    let mut u = Unstructured::new(data);
    let header = FrameHeader {
        sequence: u.arbitrary().unwrap_or(0),
        capture_timestamp_ns: u.arbitrary().unwrap_or(0),
        width: u.int_in_range(0..=70).unwrap_or(8),
        height: u.int_in_range(0..=70).unwrap_or(8),
        stride_bytes: u.int_in_range(0..=300).unwrap_or(24),
        pixel_format: u.int_in_range(0..=5).unwrap_or(1),
        camera_id: u.arbitrary().unwrap_or(0),
        reserved: u.arbitrary().unwrap_or(0),
    };
    let payload: Vec<u8> = u.arbitrary().unwrap_or_default();
    match header.view(&payload) {
        Ok(view) => {
            if let Err(e) = view.to_rgb_f32() {
                check_error(&e);
            }
        }
        Err(e) => check_error(&e),
    }
}

#[cfg(not(feature = "ipc"))]
pub fn ipc_header(_data: &[u8]) {}

/// A small saved session (the synthetic street at 64 x 48, `ci`), made once per process.
fn base_session() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        use opengs_slam::dataset::synthetic::{SyntheticConfig, SyntheticStreet};
        use opengs_slam::imgproc::{ImageView, PixelFormat};
        let street = SyntheticStreet::new(SyntheticConfig {
            width: 64,
            height: 48,
            frames: 1000,
            ..SyntheticConfig::default()
        })
        .expect("street");
        let camera = CameraSection::new(street.calibration().intrinsics, None);
        let mut slam = Slam::new(SlamConfig::preset("ci", camera).expect("ci")).expect("slam");
        let dir =
            std::env::temp_dir().join(format!("ogs-fuzz-{}-base-session", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut after_init = 0;
        // The daemon tests' street (`synthetic:64x48:1000`), initialised within some tens of
        // frames.
        for i in 0..300 {
            let f = street.frame(i).expect("frame");
            let (w, h) = f.image.dimensions();
            let view = ImageView::packed(w, h, PixelFormat::Rgb8, f.image.as_raw());
            slam.push_frame(&view, f.timestamp, None).expect("push");
            if slam.status().initialized {
                after_init += 1;
                if after_init == 6 {
                    break;
                }
            }
        }
        slam.save_session(&dir).expect("base session saves");
        dir
    })
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("copy");
    for e in std::fs::read_dir(from).expect("read base") {
        let e = e.expect("entry");
        let target = to.join(e.file_name());
        if e.file_type().expect("type").is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).expect("copy file");
        }
    }
}

/// The base session's files, sorted (keyframe images included).
fn session_files_of(dir: &Path) -> Vec<PathBuf> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        let mut entries: Vec<_> = std::fs::read_dir(dir)
            .expect("read")
            .map(|e| e.expect("entry").path())
            .collect();
        entries.sort();
        for p in entries {
            if p.is_dir() {
                walk(&p, out);
            } else {
                out.push(p);
            }
        }
    }
    let mut out = Vec::new();
    walk(dir, &mut out);
    out
}

/// Loads `dir` (the base session's configuration) and checks the outcome.
fn load(dir: &Path) {
    let config =
        SlamConfig::from_toml_file(&base_session().join("config.toml")).expect("base config");
    match Slam::load_session(dir, config) {
        Ok(slam) => assert!(
            !slam.trajectory().is_empty(),
            "a loaded session without frames"
        ),
        Err(e) => check_error(&e),
    }
}

/// The manifest replaced by arbitrary text.
pub fn session_manifest(data: &[u8]) {
    let dir = scratch("session_manifest").join("s");
    copy_dir(base_session(), &dir);
    write(&dir.join("session.toml"), data);
    load(&dir);
}

/// One of the session's files (config, map, keyframes, tracks, trajectory, images) replaced by
/// arbitrary bytes, with the manifest's size and checksum updated to match, so the decoders
/// (not the checksum) meet the bytes.
pub fn session_files(data: &[u8]) {
    let mut u = Unstructured::new(data);
    let dir = scratch("session_files").join("s");
    copy_dir(base_session(), &dir);
    let files: Vec<PathBuf> = session_files_of(&dir)
        .into_iter()
        .filter(|p| p.file_name().is_some_and(|n| n != "session.toml"))
        .collect();
    let pick = u.choose_index(files.len()).unwrap_or(0);
    let path = &files[pick];
    let original = std::fs::read(path).expect("read");
    let bytes: Vec<u8> = match u.int_in_range(0..=2).unwrap_or(0) {
        // Overwrite a stretch.
        0 => {
            let mut b = original.clone();
            let at = u.int_in_range(0..=b.len().saturating_sub(1)).unwrap_or(0);
            let patch: Vec<u8> = u.arbitrary().unwrap_or_default();
            for (i, v) in patch.iter().enumerate() {
                if let Some(x) = b.get_mut(at + i) {
                    *x = *v;
                }
            }
            b
        }
        // Truncate.
        1 => original[..u.int_in_range(0..=original.len()).unwrap_or(0)].to_vec(),
        // Replace.
        _ => u.arbitrary().unwrap_or_default(),
    };
    write(path, &bytes);
    let name = path
        .strip_prefix(&dir)
        .expect("inside")
        .to_string_lossy()
        .replace('\\', "/");
    let manifest_path = dir.join("session.toml");
    let manifest = std::fs::read_to_string(&manifest_path).expect("manifest");
    let mut table: toml::Table = toml::from_str(&manifest).expect("base manifest parses");
    if let Some(toml::Value::Array(files)) = table.get_mut("files") {
        for f in files.iter_mut() {
            if let Some(t) = f.as_table_mut()
                && t.get("name").and_then(|v| v.as_str()) == Some(name.as_str())
            {
                t.insert("bytes".into(), toml::Value::Integer(bytes.len() as i64));
                t.insert(
                    "fnv1a64".into(),
                    toml::Value::String(format!("{:016x}", fnv1a64(&bytes))),
                );
            }
        }
    }
    write(
        &manifest_path,
        toml::to_string(&table).expect("manifest writes").as_bytes(),
    );
    load(&dir);
}

/// The folder's shape mutated: files removed, emptied or swapped, staging and set-aside
/// siblings of an interrupted save left beside it.
pub fn session_folder(data: &[u8]) {
    let mut u = Unstructured::new(data);
    let root = scratch("session_folder");
    let dir = root.join("s");
    copy_dir(base_session(), &dir);
    let files = session_files_of(&dir);
    for _ in 0..u.int_in_range(0..=3).unwrap_or(0) {
        let a = &files[u.choose_index(files.len()).unwrap_or(0)];
        match u.int_in_range(0..=3).unwrap_or(0) {
            0 => {
                let _ = std::fs::remove_file(a);
            }
            1 => write(a, b""),
            2 => {
                let b = &files[u.choose_index(files.len()).unwrap_or(0)];
                let _ = std::fs::copy(b, a);
            }
            _ => {}
        }
    }
    for sibling in [".s.saving", ".s.old"] {
        if u.arbitrary().unwrap_or(false) {
            copy_dir(base_session(), &root.join(sibling));
            if u.arbitrary().unwrap_or(false) {
                let _ = std::fs::remove_file(root.join(sibling).join("session.toml"));
            }
        }
    }
    if u.arbitrary().unwrap_or(false) {
        let _ = std::fs::remove_dir_all(&dir);
    }
    load(&dir);
}

/// The manifest's checksum (the session's FNV-1a 64).
fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}
