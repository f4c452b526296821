//! What the header promises, checked to the letter: the status of each refusal and the field its
//! message names, refusals of the C layer counted with the library's, the calls that need a map
//! refused before it exists, paths taken as bytes, and a frame with nothing to track on lost.

use std::ffi::{CStr, CString};
use std::ptr;

use crate::ffi::{H, IDENTITY, Instance, W, config, last_error, pixels};
use opengs_slam::ffi::{
    OGS_LATEST_FRAME, OgsConfig, OgsFrameResult, OgsFrameState, OgsImage, OgsPixelFormat,
    OgsRenderBuffers, OgsStatus, ogs_create, ogs_export_map, ogs_get_pose, ogs_get_trajectory,
    ogs_load_session, ogs_push_frame, ogs_push_frame_with_pose, ogs_render_view,
};

impl Instance {
    fn create(c: &OgsConfig) -> Result<Self, (OgsStatus, String)> {
        let mut slam = ptr::null_mut();
        // SAFETY: valid config and out pointer.
        match unsafe { ogs_create(c, &mut slam) } {
            OgsStatus::Ok => Ok(Instance(slam)),
            s => Err((s, last_error())),
        }
    }

    fn load(dir: &std::path::Path, c: &OgsConfig) -> Self {
        let dir = CString::new(dir.to_str().unwrap()).unwrap();
        let mut slam = ptr::null_mut();
        // SAFETY: valid string, config and out pointer.
        let s = unsafe { ogs_load_session(dir.as_ptr(), c, &mut slam) };
        assert_eq!(s, OgsStatus::Ok, "{}", last_error());
        Instance(slam)
    }

    fn push(
        &self,
        img: &OgsImage,
        t_ns: i64,
        mask: Option<&OgsImage>,
    ) -> (OgsStatus, OgsFrameResult) {
        // SAFETY: all-zero is a valid OgsFrameResult.
        let mut r: OgsFrameResult = unsafe { std::mem::zeroed() };
        let mask = mask.map_or(ptr::null(), |m| m as *const OgsImage);
        // SAFETY: live instance; the buffers outlive the call; writable result.
        let s = unsafe { ogs_push_frame(self.0, img, t_ns, mask, &mut r) };
        (s, r)
    }
}

pub(crate) fn rgb(px: &[u8], w: u32, h: u32) -> OgsImage {
    OgsImage {
        data: px.as_ptr(),
        data_len: px.len(),
        width: w,
        height: h,
        stride_bytes: w as usize * 3,
        format: OgsPixelFormat::Rgb8 as u32,
    }
}

fn gray(px: &[u8], w: u32, h: u32) -> OgsImage {
    OgsImage {
        data: px.as_ptr(),
        data_len: px.len(),
        width: w,
        height: h,
        stride_bytes: w as usize,
        format: OgsPixelFormat::Gray8 as u32,
    }
}

fn no_buffers() -> OgsRenderBuffers {
    OgsRenderBuffers {
        color_rgb8: ptr::null_mut(),
        color_rgb8_len: 0,
        color_rgb_f32: ptr::null_mut(),
        color_rgb_f32_len: 0,
        depth: ptr::null_mut(),
        depth_len: 0,
        opacity: ptr::null_mut(),
        opacity_len: 0,
    }
}

/// The header: `OGS_STATUS_PARSE` for bad TOML (not TOML, unknown key, wrong type), with the
/// file and line; `OGS_STATUS_INVALID_INPUT` for a value out of range.
#[test]
fn a_config_file_that_does_not_parse_is_a_parse_error_at_its_line() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.toml");
    let cpath = CString::new(path.to_str().unwrap()).unwrap();
    let mut c = config();
    c.config_toml_path = cpath.as_ptr();
    let cases = [
        ("[runtime]\nseed = 1\n[mapping\n", OgsStatus::Parse, ":3:"),
        ("[mapping]\nwindow = 8\n", OgsStatus::Parse, ":2:"),
        ("[runtime]\n\nseed = \"x\"\n", OgsStatus::Parse, ":3:"),
        (
            "[mapping]\nwindow_size = 1\n",
            OgsStatus::InvalidInput,
            "mapping.window_size",
        ),
    ];
    for (text, status, needle) in cases {
        std::fs::write(&path, text).unwrap();
        let (s, e) = Instance::create(&c).err().expect("refused");
        assert_eq!(s, status, "{text:?}: {e}");
        assert!(
            e.contains("bad.toml") && e.contains(needle),
            "{text:?}: {e}"
        );
    }
    std::fs::write(&path, "[mapping]\nwindow_size = 6\n").unwrap();
    assert!(Instance::create(&c).is_ok(), "{}", last_error());
}

/// The header: `OGS_STATUS_INVALID_STATE` covers "no frame yet" and "no map yet".
#[test]
fn calls_that_need_a_frame_or_a_map_refuse_before_there_is_one() {
    let slam = Instance::new();
    let mut r: OgsFrameResult = unsafe { std::mem::zeroed() };
    // SAFETY (whole test): live instance, writable outputs, buffers of the stated lengths.
    for id in [0, 7, OGS_LATEST_FRAME] {
        assert_eq!(
            unsafe { ogs_get_pose(slam.0, id, &mut r) },
            OgsStatus::InvalidState,
            "frame {id}"
        );
        assert!(last_error().contains("no frame"), "{}", last_error());
    }
    let k = config().camera;
    let mut rgb8 = vec![7u8; (3 * W * H) as usize];
    let buffers = OgsRenderBuffers {
        color_rgb8: rgb8.as_mut_ptr(),
        color_rgb8_len: rgb8.len(),
        ..no_buffers()
    };
    let render = || unsafe { ogs_render_view(slam.0, IDENTITY.as_ptr(), &k, &buffers) };
    assert_eq!(render(), OgsStatus::InvalidState);
    assert!(last_error().contains("no map yet"), "{}", last_error());
    let dir = tempfile::tempdir().unwrap();
    let ply = dir.path().join("map.ply");
    let ply_c = CString::new(ply.to_str().unwrap()).unwrap();
    assert_eq!(
        unsafe { ogs_export_map(slam.0, ply_c.as_ptr()) },
        OgsStatus::InvalidState
    );
    assert!(last_error().contains("no map yet"), "{}", last_error());
    assert!(!ply.exists(), "a refused export wrote a file");

    // One frame: a pose, still no map (the first frames wait for a second view).
    let px = pixels(1);
    let (s, _) = slam.push(&rgb(&px, W, H), 1_000, None);
    assert_eq!(s, OgsStatus::Ok, "{}", last_error());
    assert_eq!(unsafe { ogs_get_pose(slam.0, 0, &mut r) }, OgsStatus::Ok);
    assert_eq!(
        unsafe { ogs_get_pose(slam.0, 1, &mut r) },
        OgsStatus::InvalidInput,
        "an unknown id once there are frames"
    );
    assert_eq!(render(), OgsStatus::InvalidState);
    assert!(
        rgb8.iter().all(|&v| v == 7),
        "a refused render wrote pixels"
    );
}

/// A camera too large is refused naming the field the C caller set, with the limit.
#[test]
fn a_camera_too_large_is_refused_by_its_c_field_with_the_limit() {
    for (w, h, field, limit) in [
        (u32::MAX, 48, "camera.width", "32768"),
        (64, 40_000, "camera.height", "32768"),
        (20_000, 20_000, "camera.width x camera.height", "67108864"),
    ] {
        let mut c = config();
        c.camera.width = w;
        c.camera.height = h;
        let (s, e) = Instance::create(&c).err().expect("refused");
        assert_eq!(s, OgsStatus::InvalidInput, "{w}x{h}: {e}");
        assert!(e.contains(field) && e.contains(limit), "{w}x{h}: {e}");
        assert!(!e.contains("working_size"), "{w}x{h}: {e}");
    }
    // The largest frame accepted is accepted.
    let mut c = config();
    c.camera.width = 8192;
    c.camera.height = 8192;
    assert!(Instance::create(&c).is_ok(), "{}", last_error());
}

/// Every refused frame counts in `rejected_frames`, the C layer's refusals included, and the
/// message names the field (`image.data`, not the struct).
#[test]
fn refusals_of_the_c_layer_count_and_name_the_field() {
    let slam = Instance::new();
    let px = pixels(2);
    let good = rgb(&px, W, H);
    let mask_px = vec![255u8; (W * H) as usize];
    let mask = gray(&mask_px, W, H);
    let push_pose = |img: &OgsImage, t: i64, pose: &[f64; 16]| {
        // SAFETY: live instance; buffers outlive the call.
        unsafe {
            ogs_push_frame_with_pose(slam.0, img, t, pose.as_ptr(), ptr::null(), ptr::null_mut())
        }
    };
    let mut nan = IDENTITY;
    nan[3] = f64::NAN;
    let mut sheared = IDENTITY;
    sheared[1] = 0.5;
    let null_data = OgsImage {
        data: ptr::null(),
        ..good
    };
    type Call<'a> = Box<dyn Fn() -> OgsStatus + 'a>;
    let refusals: Vec<(OgsStatus, &str, Call<'_>)> = vec![
        (
            OgsStatus::NullPointer,
            "image.data is NULL",
            Box::new(|| slam.push(&null_data, 10, None).0),
        ),
        (
            OgsStatus::NullPointer,
            "mask.data is NULL",
            Box::new(|| {
                slam.push(
                    &good,
                    10,
                    Some(&OgsImage {
                        data: ptr::null(),
                        ..mask
                    }),
                )
                .0
            }),
        ),
        (
            OgsStatus::InvalidInput,
            "image.format",
            Box::new(|| slam.push(&OgsImage { format: 77, ..good }, 10, None).0),
        ),
        (
            OgsStatus::InvalidInput,
            "image.data_len",
            Box::new(|| {
                slam.push(
                    &OgsImage {
                        data_len: usize::MAX,
                        ..good
                    },
                    10,
                    None,
                )
                .0
            }),
        ),
        (
            OgsStatus::InvalidInput,
            "t_w_vehicle",
            Box::new(|| push_pose(&good, 10, &nan)),
        ),
        (
            OgsStatus::InvalidInput,
            "t_w_vehicle",
            Box::new(|| push_pose(&good, 10, &sheared)),
        ),
        (
            OgsStatus::NullPointer,
            "image is NULL",
            // SAFETY: live instance; a NULL image is refused before use.
            Box::new(|| unsafe {
                ogs_push_frame(slam.0, ptr::null(), 10, ptr::null(), ptr::null_mut())
            }),
        ),
        // The library's own refusal, for comparison: a frame of the wrong size.
        (
            OgsStatus::SizeMismatch,
            "frame",
            Box::new(|| {
                slam.push(&rgb(&px[..(3 * 32 * H) as usize], 32, H), 10, None)
                    .0
            }),
        ),
    ];
    for (n, (status, text, call)) in refusals.iter().enumerate() {
        assert_eq!(call(), *status, "case {n}: {}", last_error());
        assert!(last_error().contains(text), "case {n}: {}", last_error());
        let st = slam.status();
        assert_eq!(
            (st.frames, st.rejected_frames),
            (0, n as u64 + 1),
            "case {n}"
        );
    }
    // A NULL instance has nothing to count in.
    // SAFETY: a NULL instance is refused before use.
    let s = unsafe { ogs_push_frame(ptr::null_mut(), &good, 10, ptr::null(), ptr::null_mut()) };
    assert_eq!(s, OgsStatus::NullPointer);
    let (s, _) = slam.push(&good, 10, Some(&mask));
    assert_eq!(s, OgsStatus::Ok, "{}", last_error());
    assert_eq!(slam.status().frames, 1);
}

/// The camera of the session fixture, in C.
fn fixture_config() -> OgsConfig {
    use opengs_slam::dataset::Sequence;
    let k = crate::system_session::fixture()
        .seq
        .calibration()
        .intrinsics;
    crate::ffi::config_for_camera(&k)
}

/// Paths are bytes on Unix: a map exports to a path that is not UTF-8, and renders work once a
/// map exists.
#[cfg(unix)]
#[test]
fn a_loaded_map_exports_to_a_path_that_is_not_utf8_and_renders() {
    use std::os::unix::ffi::OsStrExt;
    let f = crate::system_session::fixture();
    let c = fixture_config();
    let slam = Instance::load(&f.session(), &c);
    let dir = tempfile::tempdir().unwrap();
    let mut name = b"map-\xff\xfe.ply".to_vec();
    let path = dir.path().join(std::ffi::OsStr::from_bytes(&name));
    let mut bytes = path.as_os_str().as_bytes().to_vec();
    bytes.push(0);
    let cpath = CStr::from_bytes_with_nul(&bytes).unwrap();
    // SAFETY: live instance, NUL-terminated path.
    assert_eq!(
        unsafe { ogs_export_map(slam.0, cpath.as_ptr()) },
        OgsStatus::Ok,
        "{}",
        last_error()
    );
    let written = std::fs::read(&path).unwrap();
    assert!(written.starts_with(b"ply\n"), "not a PLY");
    assert!(
        !written.windows(16).any(|w| w == b"element vertex 0"),
        "the loaded map exported no Gaussians"
    );
    name.clear();

    let k = c.camera;
    let n = (k.width * k.height) as usize;
    let mut opacity = vec![0f32; n];
    let buffers = OgsRenderBuffers {
        opacity: opacity.as_mut_ptr(),
        opacity_len: n,
        ..no_buffers()
    };
    let mut last: OgsFrameResult = unsafe { std::mem::zeroed() };
    // SAFETY: live instance, writable output, a buffer of the stated length.
    assert_eq!(
        unsafe { ogs_get_pose(slam.0, OGS_LATEST_FRAME, &mut last) },
        OgsStatus::Ok
    );
    let s = unsafe { ogs_render_view(slam.0, last.t_wc.as_ptr(), &k, &buffers) };
    assert_eq!(s, OgsStatus::Ok, "{}", last_error());
    assert!(opacity.iter().any(|&o| o > 0.5), "the map renders nothing");
}

/// A frame masked everywhere is accepted, comes back lost at the motion model's prediction
/// (never a keyframe), and the next frame is tracked from the last one that had pixels.
#[test]
fn a_frame_masked_everywhere_is_lost_at_the_prediction() {
    use crate::system_session::{SAVED, fixture};
    use opengs_slam::dataset::Sequence;
    use opengs_slam::geometry::Se3;
    let f = fixture();
    let c = fixture_config();
    let slam = Instance::load(&f.session(), &c);
    let k = c.camera;
    let frame = |i: usize| f.seq.frame(i).unwrap();
    let zeros = vec![0u8; (k.width * k.height) as usize];
    let blind = gray(&zeros, k.width, k.height);

    let mut count = 0usize;
    // SAFETY: live instance; a size query.
    assert_eq!(
        unsafe { ogs_get_trajectory(slam.0, ptr::null_mut(), 0, &mut count) },
        OgsStatus::BufferTooSmall
    );
    let mut saved: Vec<OgsFrameResult> = vec![unsafe { std::mem::zeroed() }; count];
    // SAFETY: a buffer of `count` results.
    assert_eq!(
        unsafe { ogs_get_trajectory(slam.0, saved.as_mut_ptr(), count, &mut count) },
        OgsStatus::Ok
    );
    let pose = |r: &OgsFrameResult| {
        Se3::from_matrix(&nalgebra::Matrix4::from_row_slice(&r.t_wc))
            .unwrap()
            .inverse()
    };
    let (a, b) = (&saved[count - 2], &saved[count - 1]);

    let masked = frame(SAVED);
    let px = masked.image.as_raw();
    let (s, r) = slam.push(
        &rgb(px, k.width, k.height),
        masked.timestamp.nanos(),
        Some(&blind),
    );
    assert_eq!(s, OgsStatus::Ok, "{}", last_error());
    assert_eq!(r.state, OgsFrameState::Lost as u32);
    assert_eq!(r.is_keyframe, 0);
    // Constant velocity from the two saved frames before it, in camera-from-world.
    let ratio = (masked.timestamp.nanos() - b.timestamp_ns) as f64
        / (b.timestamp_ns - a.timestamp_ns) as f64;
    let step = (pose(b) * pose(a).inverse()).log() * ratio;
    let predicted = Se3::exp(&step) * pose(b);
    let got = pose(&r);
    let dt = (got.translation - predicted.translation).norm();
    let dr = (got.rotation * predicted.rotation.inverse()).angle();
    assert!(
        dt < 1e-9 && dr < 1e-9,
        "not the prediction: {dt} m, {dr} rad"
    );

    let keyframes = slam.status().keyframes;
    for i in SAVED + 1..SAVED + 3 {
        let next = frame(i);
        let px = next.image.as_raw();
        let (s, r) = slam.push(&rgb(px, k.width, k.height), next.timestamp.nanos(), None);
        assert_eq!(s, OgsStatus::Ok, "{}", last_error());
        assert_ne!(
            r.state,
            OgsFrameState::Lost as u32,
            "frame {i} lost after the blind one"
        );
    }
    assert!(slam.status().keyframes >= keyframes);
    assert_eq!(
        slam.status().rejected_frames,
        0,
        "the masked frame is no refusal"
    );
}

/// Before the map exists a masked frame is lost too, and is not one of the initialisation's
/// views.
#[test]
fn a_frame_masked_everywhere_before_the_map_is_lost() {
    let slam = Instance::new();
    let px = pixels(3);
    let zeros = vec![0u8; (W * H) as usize];
    let (s, r) = slam.push(&rgb(&px, W, H), 5, Some(&gray(&zeros, W, H)));
    assert_eq!(s, OgsStatus::Ok, "{}", last_error());
    assert_eq!(r.state, OgsFrameState::Lost as u32);
    // Every pixel masked but a few: still nothing to track on (under 1%).
    let mut few = zeros.clone();
    few[..10].fill(255);
    let (s, r) = slam.push(&rgb(&px, W, H), 6, Some(&gray(&few, W, H)));
    assert_eq!(s, OgsStatus::Ok, "{}", last_error());
    assert_eq!(r.state, OgsFrameState::Lost as u32);
    let (s, r) = slam.push(&rgb(&px, W, H), 7, None);
    assert_eq!(s, OgsStatus::Ok, "{}", last_error());
    assert_eq!(r.state, OgsFrameState::Initializing as u32);
}
