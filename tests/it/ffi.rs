//! The C API called as C would call it: null pointers, wrong sizes, versioned structs, error
//! strings, state unchanged after refused input, and the committed header's freshness.

use std::ffi::{CStr, CString, c_char, c_void};
use std::ptr;
use std::sync::Mutex;

use opengs_slam::ffi::ogs_config_default;
use opengs_slam::ffi::ogs_poll_status;
use opengs_slam::ffi::ogs_render_view;
use opengs_slam::ffi::ogs_set_log_callback;
use opengs_slam::ffi::{OGS_LATEST_FRAME, ogs_get_pose, ogs_get_trajectory, ogs_set_initial_pose};
use opengs_slam::ffi::{
    OgsConfig, OgsFrameResult, OgsImage, OgsPixelFormat, OgsPreset, OgsRenderBuffers, OgsSlam,
    OgsSlamStatus, OgsStatus,
};
use opengs_slam::ffi::{
    ogs_create, ogs_destroy, ogs_export_map, ogs_finish, ogs_load_session, ogs_save_session,
};
use opengs_slam::ffi::{ogs_last_error, ogs_version};
use opengs_slam::ffi::{ogs_push_frame, ogs_push_frame_with_pose};

pub(crate) const W: u32 = 64;
pub(crate) const H: u32 = 48;
pub(crate) const IDENTITY: [f64; 16] = [
    1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
];

pub(crate) fn last_error() -> String {
    // SAFETY: ogs_last_error never returns NULL; the text is read before the next call.
    unsafe { CStr::from_ptr(ogs_last_error()) }
        .to_string_lossy()
        .into_owned()
}

pub(crate) fn config() -> OgsConfig {
    // SAFETY: an all-zero OgsConfig is a valid bit pattern (null path, zero numbers).
    let mut c: OgsConfig = unsafe { std::mem::zeroed() };
    c.struct_size = std::mem::size_of::<OgsConfig>() as u32;
    // SAFETY: `c` is a valid, writable OgsConfig of struct_size bytes.
    assert_eq!(unsafe { ogs_config_default(&mut c) }, OgsStatus::Ok);
    c.preset = OgsPreset::Ci as u32;
    c.camera.width = W;
    c.camera.height = H;
    c.camera.fx = 50.0;
    c.camera.fy = 50.0;
    c.camera.cx = 31.5;
    c.camera.cy = 23.5;
    c
}

/// [`config`] (the `ci` preset) for a camera `k`.
pub(crate) fn config_for_camera(k: &opengs_slam::geometry::Intrinsics) -> OgsConfig {
    let mut c = config();
    c.camera.width = k.width;
    c.camera.height = k.height;
    c.camera.fx = k.fx;
    c.camera.fy = k.fy;
    c.camera.cx = k.cx;
    c.camera.cy = k.cy;
    c
}

pub(crate) struct Instance(pub(crate) *mut OgsSlam);

impl Instance {
    pub(crate) fn new() -> Self {
        let mut slam = ptr::null_mut();
        // SAFETY: valid config and out pointer.
        let s = unsafe { ogs_create(&config(), &mut slam) };
        assert_eq!(s, OgsStatus::Ok, "{}", last_error());
        Instance(slam)
    }

    pub(crate) fn status(&self) -> OgsSlamStatus {
        // SAFETY: all-zero is a valid OgsSlamStatus.
        let mut st: OgsSlamStatus = unsafe { std::mem::zeroed() };
        st.struct_size = std::mem::size_of::<OgsSlamStatus>() as u32;
        // SAFETY: live instance, writable status.
        assert_eq!(unsafe { ogs_poll_status(self.0, &mut st) }, OgsStatus::Ok);
        st
    }
}

impl Drop for Instance {
    fn drop(&mut self) {
        // SAFETY: created by ogs_create, destroyed once.
        unsafe { ogs_destroy(self.0) };
    }
}

/// A textured RGB frame (passes the exposure check).
pub(crate) fn pixels(seed: u32) -> Vec<u8> {
    (0..W * H * 3)
        .map(|i| ((i.wrapping_mul(2_654_435_761) ^ seed) % 200 + 30) as u8)
        .collect()
}

fn image(px: &[u8], format: OgsPixelFormat, stride: usize) -> OgsImage {
    OgsImage {
        data: px.as_ptr(),
        data_len: px.len(),
        width: W,
        height: H,
        stride_bytes: stride,
        format: format as u32,
    }
}

fn push(slam: &Instance, img: &OgsImage, t_ns: i64, out: *mut OgsFrameResult) -> OgsStatus {
    // SAFETY: live instance; the image's buffer outlives the call.
    unsafe { ogs_push_frame(slam.0, img, t_ns, ptr::null(), out) }
}

#[test]
fn the_committed_header_matches_a_fresh_generation() {
    let generated = include_str!(concat!(env!("OUT_DIR"), "/opengs_slam.h"));
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/include/opengs_slam.h");
    let committed = std::fs::read_to_string(path).unwrap_or_default();
    assert!(
        generated == committed,
        "include/opengs_slam.h is stale: cp {}/opengs_slam.h {path}",
        env!("OUT_DIR")
    );
    for name in [
        "ogs_version",
        "ogs_last_error",
        "ogs_set_log_callback",
        "ogs_config_default",
        "ogs_create",
        "ogs_destroy",
        "ogs_push_frame",
        "ogs_push_frame_with_pose",
        "ogs_get_pose",
        "ogs_get_trajectory",
        "ogs_render_view",
        "ogs_export_map",
        "ogs_save_session",
        "ogs_load_session",
        "ogs_set_initial_pose",
        "ogs_poll_status",
    ] {
        assert!(generated.contains(&format!("{name}(")), "{name} missing");
    }
    assert!(generated.contains("double qw;") && generated.contains("double qz;"));
}

#[test]
fn versioned_config_checks_struct_size() {
    // SAFETY (whole test): every pointer passed is valid for the sizes given.
    let mut c = config();
    c.struct_size = 0;
    assert_eq!(
        unsafe { ogs_config_default(&mut c) },
        OgsStatus::InvalidInput
    );
    assert!(last_error().contains("struct_size"), "{}", last_error());
    assert_eq!(
        unsafe { ogs_config_default(ptr::null_mut()) },
        OgsStatus::NullPointer
    );
    assert_eq!(last_error(), "ogs_config_default: config is NULL");

    // A newer header's larger struct: accepted while the unknown tail is zero.
    #[repr(C)]
    struct Newer {
        base: OgsConfig,
        extra: [u64; 4],
    }
    let mut n = Newer {
        base: config(),
        extra: [7; 4],
    };
    n.base.struct_size = std::mem::size_of::<Newer>() as u32;
    let as_config = |n: &mut Newer| ptr::from_mut(n).cast::<OgsConfig>();
    assert_eq!(
        unsafe { ogs_config_default(as_config(&mut n)) },
        OgsStatus::Ok
    );
    assert_eq!(n.extra, [0; 4], "the unknown tail is zeroed");
    n.base = config();
    n.base.struct_size = std::mem::size_of::<Newer>() as u32;
    let mut slam = ptr::null_mut();
    assert_eq!(
        unsafe { ogs_create(as_config(&mut n), &mut slam) },
        OgsStatus::Ok
    );
    unsafe { ogs_destroy(slam) };
    n.extra[2] = 1;
    let mut slam = ptr::dangling_mut::<OgsSlam>();
    assert_eq!(
        unsafe { ogs_create(as_config(&mut n), &mut slam) },
        OgsStatus::InvalidInput
    );
    assert!(slam.is_null(), "out is NULL after a failure");
    assert!(last_error().contains("newer header"), "{}", last_error());
}

#[test]
fn create_refuses_null_pointers_and_bad_fields_by_name() {
    let mut slam = ptr::null_mut();
    // SAFETY (whole test): every non-null pointer is valid.
    assert_eq!(
        unsafe { ogs_create(ptr::null(), &mut slam) },
        OgsStatus::NullPointer
    );
    assert_eq!(
        unsafe { ogs_create(&config(), ptr::null_mut()) },
        OgsStatus::NullPointer
    );
    let mut c = config();
    c.camera.width = 0;
    assert_eq!(
        unsafe { ogs_create(&c, &mut slam) },
        OgsStatus::InvalidInput
    );
    assert!(last_error().contains("camera"), "{}", last_error());
    let mut c = config();
    c.preset = 42;
    assert_eq!(
        unsafe { ogs_create(&c, &mut slam) },
        OgsStatus::InvalidInput
    );
    assert!(
        last_error().contains("OgsConfig.preset"),
        "{}",
        last_error()
    );
    let missing = CString::new("/nonexistent/opengs.toml").unwrap();
    let mut c = config();
    c.config_toml_path = missing.as_ptr();
    assert_eq!(unsafe { ogs_create(&c, &mut slam) }, OgsStatus::Io);
    assert!(last_error().contains("/nonexistent/opengs.toml"));
    assert!(slam.is_null());
    unsafe { ogs_destroy(ptr::null_mut()) };
    // SAFETY: static string.
    let v = unsafe { CStr::from_ptr(ogs_version()) };
    assert_eq!(v.to_str().unwrap(), env!("CARGO_PKG_VERSION"));
}

#[test]
fn refused_frames_leave_the_instance_unchanged() {
    let slam = Instance::new();
    let px = pixels(1);
    let good = image(&px, OgsPixelFormat::Rgb8, W as usize * 3);
    let mut r: OgsFrameResult = unsafe { std::mem::zeroed() };
    assert_eq!(push(&slam, &good, 1_000, &mut r), OgsStatus::Ok);
    assert_eq!(last_error(), "");
    assert_eq!((r.frame_id, r.timestamp_ns), (0, 1_000));

    let black = vec![0u8; px.len()];
    let short = &px[..px.len() - 1];
    let cases: Vec<(OgsImage, i64, OgsStatus, &str)> = vec![
        (good, 1_000, OgsStatus::InvalidInput, "timestamp"),
        (good, 500, OgsStatus::InvalidInput, "timestamp"),
        (
            image(&black, OgsPixelFormat::Rgb8, W as usize * 3),
            2_000,
            OgsStatus::InvalidInput,
            "all black",
        ),
        (
            image(short, OgsPixelFormat::Rgb8, W as usize * 3),
            2_000,
            OgsStatus::SizeMismatch,
            "image buffer",
        ),
        (
            image(&px, OgsPixelFormat::Rgb8, W as usize * 3 - 1),
            2_000,
            OgsStatus::InvalidInput,
            "stride",
        ),
        (
            OgsImage { format: 9, ..good },
            2_000,
            OgsStatus::InvalidInput,
            "image.format",
        ),
        (
            OgsImage {
                data: ptr::null(),
                ..good
            },
            2_000,
            OgsStatus::NullPointer,
            "image.data is NULL",
        ),
        (
            OgsImage {
                width: W / 2,
                stride_bytes: W as usize / 2 * 3,
                ..good
            },
            2_000,
            OgsStatus::SizeMismatch,
            "frame",
        ),
    ];
    for (i, (img, t, status, text)) in cases.iter().enumerate() {
        assert_eq!(push(&slam, img, *t, ptr::null_mut()), *status, "case {i}");
        let e = last_error();
        assert!(
            e.starts_with("ogs_push_frame: ") && e.contains(text),
            "case {i}: {e}"
        );
        let st = slam.status();
        assert_eq!(st.frames, 1, "case {i}");
    }
    // SAFETY: NULL instance and NULL image are refused before use.
    assert_eq!(
        unsafe { ogs_push_frame(ptr::null_mut(), &good, 3_000, ptr::null(), ptr::null_mut()) },
        OgsStatus::NullPointer
    );
    assert_eq!(
        unsafe { ogs_push_frame(slam.0, ptr::null(), 3_000, ptr::null(), ptr::null_mut()) },
        OgsStatus::NullPointer
    );
    // A mask must be grey and of the frame's size.
    let mask = image(&px, OgsPixelFormat::Rgb8, W as usize * 3);
    assert_eq!(
        unsafe { ogs_push_frame(slam.0, &good, 3_000, &mask, ptr::null_mut()) },
        OgsStatus::InvalidInput
    );
    assert!(last_error().contains("mask"), "{}", last_error());

    // The next good frame is frame 1, with a stride-padded BGR layout and a mask.
    let stride = W as usize * 3 + 5;
    let mut padded = vec![0u8; stride * H as usize];
    for y in 0..H as usize {
        padded[y * stride..y * stride + W as usize * 3]
            .copy_from_slice(&pixels(2)[y * W as usize * 3..(y + 1) * W as usize * 3]);
    }
    let bgr = image(&padded, OgsPixelFormat::Bgr8, stride);
    let mask_px = vec![255u8; (W * H) as usize];
    let mask = image(&mask_px, OgsPixelFormat::Gray8, W as usize);
    assert_eq!(
        unsafe { ogs_push_frame(slam.0, &bgr, 2_000, &mask, &mut r) },
        OgsStatus::Ok,
        "{}",
        last_error()
    );
    assert_eq!(r.frame_id, 1);
    let st = slam.status();
    // Every refusal counts, the C layer's (format, NULL data, NULL image) included.
    assert_eq!((st.frames, st.rejected_frames), (2, 10));
}

#[test]
fn poses_and_trajectory_use_caller_buffers() {
    let slam = Instance::new();
    let mut r: OgsFrameResult = unsafe { std::mem::zeroed() };
    // SAFETY (whole test): every non-null pointer is valid for the sizes given.
    assert_eq!(
        unsafe { ogs_get_pose(slam.0, OGS_LATEST_FRAME, &mut r) },
        OgsStatus::InvalidState
    );
    let px = pixels(3);
    let img = image(&px, OgsPixelFormat::Rgb8, W as usize * 3);
    for k in 0..3 {
        assert_eq!(push(&slam, &img, 10 + k, ptr::null_mut()), OgsStatus::Ok);
    }
    assert_eq!(
        unsafe { ogs_get_pose(slam.0, OGS_LATEST_FRAME, &mut r) },
        OgsStatus::Ok
    );
    assert_eq!((r.frame_id, r.timestamp_ns), (2, 12));
    assert_eq!(&r.t_wc[12..], &[0.0, 0.0, 0.0, 1.0]);
    let q = r.rotation_wc;
    let norm = (q.qw * q.qw + q.qx * q.qx + q.qy * q.qy + q.qz * q.qz).sqrt();
    assert!((norm - 1.0).abs() < 1e-9);
    assert_eq!(
        unsafe { ogs_get_pose(slam.0, 7, &mut r) },
        OgsStatus::InvalidInput
    );
    assert!(
        last_error().contains("7 is unknown (3 frames)"),
        "{}",
        last_error()
    );
    assert_eq!(
        unsafe { ogs_get_pose(slam.0, 0, ptr::null_mut()) },
        OgsStatus::NullPointer
    );

    let mut count = 0usize;
    assert_eq!(
        unsafe { ogs_get_trajectory(slam.0, ptr::null_mut(), 0, &mut count) },
        OgsStatus::BufferTooSmall
    );
    assert_eq!(count, 3);
    let mut buf: Vec<OgsFrameResult> = vec![r; 2];
    assert_eq!(
        unsafe { ogs_get_trajectory(slam.0, buf.as_mut_ptr(), 2, &mut count) },
        OgsStatus::BufferTooSmall
    );
    assert!(last_error().contains("3 are needed"), "{}", last_error());
    assert_eq!(
        unsafe { ogs_get_trajectory(slam.0, buf.as_mut_ptr(), 2, ptr::null_mut()) },
        OgsStatus::NullPointer
    );
    assert_eq!(
        unsafe { ogs_get_trajectory(slam.0, ptr::null_mut(), 5, &mut count) },
        OgsStatus::NullPointer
    );
    let mut buf: Vec<OgsFrameResult> = vec![r; 4];
    assert_eq!(
        unsafe { ogs_get_trajectory(slam.0, buf.as_mut_ptr(), 4, &mut count) },
        OgsStatus::Ok
    );
    assert_eq!(count, 3);
    let ids: Vec<u64> = buf[..3].iter().map(|f| f.frame_id).collect();
    assert_eq!(ids, [0, 1, 2]);

    // An initial pose only before the first frame.
    assert_eq!(
        unsafe { ogs_set_initial_pose(slam.0, IDENTITY.as_ptr()) },
        OgsStatus::InvalidState
    );
    assert_eq!(
        unsafe { ogs_set_initial_pose(slam.0, ptr::null()) },
        OgsStatus::NullPointer
    );
}

#[test]
fn external_poses_are_checked_and_marked() {
    let slam = Instance::new();
    let px = pixels(4);
    let img = image(&px, OgsPixelFormat::Rgb8, W as usize * 3);
    let mut r: OgsFrameResult = unsafe { std::mem::zeroed() };
    let mut skew = IDENTITY;
    skew[1] = 0.5;
    // SAFETY (whole test): every non-null pointer is valid for the sizes given.
    for (pose, status) in [
        (skew.as_ptr(), OgsStatus::InvalidInput),
        (ptr::null(), OgsStatus::NullPointer),
    ] {
        let s = unsafe { ogs_push_frame_with_pose(slam.0, &img, 5, pose, ptr::null(), &mut r) };
        assert_eq!(s, status, "{}", last_error());
        assert!(last_error().contains("t_w_vehicle"), "{}", last_error());
    }
    let mut pose = IDENTITY;
    pose[3] = 2.5;
    let s =
        unsafe { ogs_push_frame_with_pose(slam.0, &img, 5, pose.as_ptr(), ptr::null(), &mut r) };
    assert_eq!(s, OgsStatus::Ok, "{}", last_error());
    assert_eq!(r.state, 4, "OGS_FRAME_STATE_EXTERNAL");
    assert_eq!(r.translation_wc, [2.5, 0.0, 0.0]);
    assert_eq!(slam.status().frames, 1);
}

#[test]
fn renders_check_every_buffer_before_rendering() {
    let slam = Instance::new();
    let k = config().camera;
    let n = (k.width * k.height) as usize;
    let mut rgb = vec![0u8; 3 * n];
    let mut depth = vec![-1.0f32; n];
    let empty = OgsRenderBuffers {
        color_rgb8: ptr::null_mut(),
        color_rgb8_len: 0,
        color_rgb_f32: ptr::null_mut(),
        color_rgb_f32_len: 0,
        depth: ptr::null_mut(),
        depth_len: 0,
        opacity: ptr::null_mut(),
        opacity_len: 0,
    };
    // SAFETY (whole test): every non-null pointer is valid for the lengths given.
    let render =
        |b: &OgsRenderBuffers| unsafe { ogs_render_view(slam.0, IDENTITY.as_ptr(), &k, b) };
    assert_eq!(render(&empty), OgsStatus::InvalidInput);
    let short = OgsRenderBuffers {
        color_rgb8: rgb.as_mut_ptr(),
        color_rgb8_len: 3 * n - 1,
        ..empty
    };
    assert_eq!(render(&short), OgsStatus::BufferTooSmall);
    assert!(
        last_error().contains(&format!(
            "color_rgb8 holds {} elements, {} are needed",
            3 * n - 1,
            3 * n
        )),
        "{}",
        last_error()
    );
    let ok = OgsRenderBuffers {
        color_rgb8: rgb.as_mut_ptr(),
        color_rgb8_len: rgb.len(),
        depth: depth.as_mut_ptr(),
        depth_len: depth.len(),
        ..empty
    };
    // Buffers and camera are checked first; then there is no map to render yet.
    assert_eq!(render(&ok), OgsStatus::InvalidState, "{}", last_error());
    assert!(
        depth.iter().all(|d| *d == -1.0),
        "a refused render wrote depth"
    );
    let mut bad_k = k;
    bad_k.fx = -1.0;
    assert_eq!(
        unsafe { ogs_render_view(slam.0, IDENTITY.as_ptr(), &bad_k, &ok) },
        OgsStatus::InvalidInput
    );
    assert_eq!(
        unsafe { ogs_render_view(slam.0, IDENTITY.as_ptr(), ptr::null(), &ok) },
        OgsStatus::NullPointer
    );
    assert_eq!(
        unsafe { ogs_render_view(slam.0, IDENTITY.as_ptr(), &k, ptr::null()) },
        OgsStatus::NullPointer
    );
}

#[test]
fn status_maps_and_sessions() {
    let slam = Instance::new();
    let px = pixels(5);
    let img = image(&px, OgsPixelFormat::Rgb8, W as usize * 3);
    assert_eq!(push(&slam, &img, 1, ptr::null_mut()), OgsStatus::Ok);
    // SAFETY (whole test): every non-null pointer is valid.
    assert_eq!(unsafe { ogs_finish(slam.0) }, OgsStatus::Ok);
    let mut st: OgsSlamStatus = unsafe { std::mem::zeroed() };
    st.struct_size = 8;
    assert_eq!(
        unsafe { ogs_poll_status(slam.0, &mut st) },
        OgsStatus::InvalidInput
    );
    assert!(last_error().contains("OgsSlamStatus.struct_size"));
    assert_eq!(slam.status().frames, 1);
    assert_eq!(slam.status().mapper_error[0], 0);
    // The appended fields: the last frame's tracking time and the mapper's state (no map yet
    // after one frame).
    let full = slam.status();
    assert!(full.tracking_ms >= 0.0);
    assert_eq!(
        full.mapper_state,
        opengs_slam::ffi::OgsMapperState::NotStarted as u32
    );
    assert_eq!(full.reserved, 0);
    // A program built against the first header passes its smaller struct: it gets exactly its
    // own bytes, and not one byte beyond them is written.
    let v1 = opengs_slam::ffi::OGS_SLAM_STATUS_V1_SIZE as usize;
    let mut old = vec![0xA5u8; std::mem::size_of::<OgsSlamStatus>() + 16];
    old[..4].copy_from_slice(&(v1 as u32).to_ne_bytes());
    assert_eq!(
        unsafe { ogs_poll_status(slam.0, old.as_mut_ptr().cast::<OgsSlamStatus>()) },
        OgsStatus::Ok,
        "{}",
        last_error()
    );
    assert!(
        old[v1..].iter().all(|&b| b == 0xA5),
        "bytes beyond the old struct written"
    );
    // SAFETY: the buffer holds a whole OgsSlamStatus (unaligned read).
    let read = unsafe { old.as_ptr().cast::<OgsSlamStatus>().read_unaligned() };
    assert_eq!(read.struct_size as usize, v1);
    assert_eq!(read.frames, 1);
    assert_eq!(read.budget_exhausted_frames, full.budget_exhausted_frames);
    // A size below the first version's is refused.
    old[..4].copy_from_slice(&(v1 as u32 - 8).to_ne_bytes());
    assert_eq!(
        unsafe { ogs_poll_status(slam.0, old.as_mut_ptr().cast::<OgsSlamStatus>()) },
        OgsStatus::InvalidInput
    );

    let dir = tempfile::tempdir().unwrap();
    let map = CString::new(dir.path().join("map.ply").to_str().unwrap()).unwrap();
    assert_eq!(
        unsafe { ogs_export_map(slam.0, ptr::null()) },
        OgsStatus::NullPointer
    );
    assert_eq!(
        unsafe { ogs_export_map(slam.0, c"".as_ptr()) },
        OgsStatus::InvalidInput
    );
    // One frame makes no map: nothing to export.
    assert_eq!(
        unsafe { ogs_export_map(slam.0, map.as_ptr()) },
        OgsStatus::InvalidState,
        "{}",
        last_error()
    );
    assert!(!dir.path().join("map.ply").exists());

    // One frame makes no map: there is nothing to resume yet.
    let session = dir.path().join("session");
    let session_c = CString::new(session.to_str().unwrap()).unwrap();
    assert_eq!(
        unsafe { ogs_save_session(slam.0, session_c.as_ptr()) },
        OgsStatus::InvalidState
    );
    assert!(last_error().contains("no map"), "{}", last_error());
    assert!(!session.exists());
    let mut out = ptr::dangling_mut::<OgsSlam>();
    let missing = CString::new(dir.path().join("none").to_str().unwrap()).unwrap();
    let s = unsafe { ogs_load_session(missing.as_ptr(), &config(), &mut out) };
    assert_eq!(s, OgsStatus::Io, "{}", last_error());
    assert!(last_error().contains("session.toml"), "{}", last_error());
    assert!(out.is_null());
    assert_eq!(
        unsafe { ogs_load_session(ptr::null(), &config(), &mut out) },
        OgsStatus::NullPointer
    );
}

/// The synthetic street's session of `system_session` through the C functions: load, push,
/// save, load again in localisation-only mode with an initial pose, push; broken input.
#[test]
fn sessions_save_load_and_continue_through_the_c_api() {
    use crate::system_session::{MORE, SAVED, fixture};
    use opengs_slam::dataset::Sequence;
    let f = fixture();
    let k = f.seq.calibration().intrinsics;
    let c = config_for_camera(&k);
    let c_str = |p: &std::path::Path| CString::new(p.to_str().unwrap()).unwrap();
    let load = |dir: &CString, cfg: &OgsConfig| {
        let mut out = ptr::dangling_mut::<OgsSlam>();
        // SAFETY: valid strings, config and out pointer.
        let s = unsafe { ogs_load_session(dir.as_ptr(), cfg, &mut out) };
        (s, out)
    };
    let push_frame = |slam: *mut OgsSlam, i: usize| {
        let frame = f.seq.frame(i).unwrap();
        let px = frame.image.as_raw();
        let img = OgsImage {
            data: px.as_ptr(),
            data_len: px.len(),
            width: k.width,
            height: k.height,
            stride_bytes: k.width as usize * 3,
            format: OgsPixelFormat::Rgb8 as u32,
        };
        let mut r: OgsFrameResult = unsafe { std::mem::zeroed() };
        // SAFETY: live instance, the image outlives the call, writable result.
        let s = unsafe { ogs_push_frame(slam, &img, frame.timestamp.nanos(), ptr::null(), &mut r) };
        (s, r)
    };

    let (s, slam) = load(&c_str(&f.session()), &c);
    assert_eq!(s, OgsStatus::Ok, "{}", last_error());
    let slam = Instance(slam);
    for i in SAVED..SAVED + 2 {
        let (s, r) = push_frame(slam.0, i);
        assert_eq!(s, OgsStatus::Ok, "{}", last_error());
        assert_eq!(r.frame_id, i as u64);
        assert_ne!(r.state, 3, "frame {i} lost");
    }
    let tmp = tempfile::tempdir().unwrap();
    let second = c_str(&tmp.path().join("second"));
    assert_eq!(
        unsafe { ogs_save_session(slam.0, second.as_ptr()) },
        OgsStatus::Ok,
        "{}",
        last_error()
    );
    let mut last: OgsFrameResult = unsafe { std::mem::zeroed() };
    assert_eq!(
        unsafe { ogs_get_pose(slam.0, OGS_LATEST_FRAME, &mut last) },
        OgsStatus::Ok
    );
    drop(slam);

    // Localisation only, through the configuration file, from the last pose.
    let toml = tmp.path().join("localise.toml");
    std::fs::write(&toml, "[mapping]\nlocalisation_only = true\n").unwrap();
    let toml_c = c_str(&toml);
    let mut lc = c;
    lc.config_toml_path = toml_c.as_ptr();
    let (s, slam) = load(&second, &lc);
    assert_eq!(s, OgsStatus::Ok, "{}", last_error());
    let slam = Instance(slam);
    assert_eq!(slam.status().frames, SAVED as u64 + 2);
    assert_eq!(
        unsafe { ogs_set_initial_pose(slam.0, last.t_wc.as_ptr()) },
        OgsStatus::Ok,
        "{}",
        last_error()
    );
    let keyframes = slam.status().keyframes;
    for i in SAVED + 2..SAVED + MORE {
        let (s, r) = push_frame(slam.0, i);
        assert_eq!(s, OgsStatus::Ok, "{}", last_error());
        assert_eq!(r.is_keyframe, 0);
        assert_ne!(r.state, 3, "frame {i} lost");
    }
    assert_eq!(slam.status().keyframes, keyframes);
    assert_eq!(
        unsafe { ogs_set_initial_pose(slam.0, last.t_wc.as_ptr()) },
        OgsStatus::InvalidState
    );

    drop(slam);

    // Localisation only through the struct's field: the same, without a file.
    let mut lf = c;
    lf.localisation_only = 1;
    let (s, slam) = load(&second, &lf);
    assert_eq!(s, OgsStatus::Ok, "{}", last_error());
    let slam = Instance(slam);
    let keyframes = slam.status().keyframes;
    let (s, r) = push_frame(slam.0, SAVED + 2);
    assert_eq!(s, OgsStatus::Ok, "{}", last_error());
    assert_eq!(r.is_keyframe, 0);
    assert_eq!(slam.status().keyframes, keyframes);
    drop(slam);
    lf.localisation_only = 2;
    let (s, out) = load(&second, &lf);
    assert_eq!(s, OgsStatus::InvalidInput, "{}", last_error());
    assert!(out.is_null());
    assert!(
        last_error().contains("OgsConfig.localisation_only"),
        "{}",
        last_error()
    );

    // Another camera, and a truncated map.
    let mut wrong = c;
    wrong.camera.fx += 2.0;
    let (s, out) = load(&second, &wrong);
    assert_eq!(s, OgsStatus::InvalidInput, "{}", last_error());
    assert!(out.is_null());
    assert!(last_error().contains("camera"), "{}", last_error());
    let ply = tmp.path().join("second").join("map.ply");
    let bytes = std::fs::read(&ply).unwrap();
    std::fs::write(&ply, &bytes[..bytes.len() - 10]).unwrap();
    let (s, out) = load(&second, &c);
    assert_eq!(s, OgsStatus::Parse, "{}", last_error());
    assert!(out.is_null());
    assert!(last_error().contains("map.ply"), "{}", last_error());

    // No map, no initial pose.
    let fresh = Instance::new();
    assert_eq!(
        unsafe { ogs_set_initial_pose(fresh.0, IDENTITY.as_ptr()) },
        OgsStatus::InvalidState
    );
    assert!(last_error().contains("load a session"), "{}", last_error());
}

static LOG: Mutex<Vec<(u32, String, String)>> = Mutex::new(Vec::new());

unsafe extern "C" fn collect(
    user_data: *mut c_void,
    level: u32,
    target: *const c_char,
    message: *const c_char,
) {
    assert_eq!(user_data as usize, 0x5eed);
    // SAFETY: the library passes NUL-terminated strings valid during the call.
    let (t, m) = unsafe { (CStr::from_ptr(target), CStr::from_ptr(message)) };
    LOG.lock().unwrap().push((
        level,
        t.to_string_lossy().into_owned(),
        m.to_string_lossy().into_owned(),
    ));
}

#[test]
fn log_messages_reach_the_callback_with_level_and_target() {
    // SAFETY: `collect` has the callback's signature and lives for the whole process.
    let s = unsafe { ogs_set_log_callback(Some(collect), 0x5eed as *mut c_void, 3) };
    assert_eq!(s, OgsStatus::Ok, "{}", last_error());
    assert_eq!(
        unsafe { ogs_set_log_callback(Some(collect), ptr::null_mut(), 9) },
        OgsStatus::InvalidInput
    );
    let slam = Instance::new();
    let px = pixels(6);
    let img = image(&px, OgsPixelFormat::Rgb8, W as usize * 3);
    assert_eq!(push(&slam, &img, 1, ptr::null_mut()), OgsStatus::Ok);
    assert_ne!(push(&slam, &img, 1, ptr::null_mut()), OgsStatus::Ok);
    let log = LOG.lock().unwrap().clone();
    assert!(
        log.iter().any(|(l, t, m)| *l == 3
            && t == "opengs_slam::system::slam"
            && m.starts_with("slam instance created")),
        "{log:?}"
    );
    assert!(
        log.iter()
            .any(|(l, _, m)| *l == 2 && m.contains("frame refused") && m.contains("timestamp")),
        "{log:?}"
    );
    assert!(log.iter().all(|(l, _, _)| (1..=3).contains(l)), "{log:?}");
    // NULL stops forwarding (other tests of this process may log concurrently, so only this
    // thread's messages are counted after the switch: none may arrive).
    assert_eq!(
        unsafe { ogs_set_log_callback(None, ptr::null_mut(), 0) },
        OgsStatus::Ok
    );
    let before = LOG.lock().unwrap().len();
    assert_ne!(push(&slam, &img, 1, ptr::null_mut()), OgsStatus::Ok);
    assert_eq!(LOG.lock().unwrap().len(), before);
}
