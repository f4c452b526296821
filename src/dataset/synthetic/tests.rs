//! Tests of the whole generator: ground-truth properties, determinism, multi-view consistency.

use std::sync::OnceLock;

use nalgebra::{Vector2, Vector3};

use super::test_frames::RenderedFrames;
use super::*;

/// Resolution of the cheap tests.
const SMALL: (u32, u32) = (160, 96);
/// Resolution of the image tests (the end-to-end CI resolution); every figure quoted below was
/// measured at it with 3 x 3 samples.
const FULL: (u32, u32) = (320, 192);
/// Frames of the shared 200-frame street that the image tests render.
const RENDERED: [usize; 10] = [0, 40, 41, 42, 100, 101, 102, 150, 151, 152];

fn street_at(size: (u32, u32), frames: usize, seed: u64) -> SyntheticStreet {
    SyntheticStreet::new(SyntheticConfig {
        width: size.0,
        height: size.1,
        frames,
        seed,
        ..SyntheticConfig::default()
    })
    .expect("valid config")
}

fn street(frames: usize, seed: u64) -> SyntheticStreet {
    street_at(SMALL, frames, seed)
}

/// The shared 200-frame street at [`FULL`] and its rendered frames, each rendered once however
/// many tests (running in parallel) ask for it.
fn shared() -> &'static RenderedFrames {
    static S: OnceLock<RenderedFrames> = OnceLock::new();
    S.get_or_init(|| RenderedFrames::new(street_at(FULL, 200, 0), &RENDERED))
}

fn frame(i: usize) -> &'static SyntheticFrame {
    shared().frame(i)
}

fn centre(t: &Se3) -> Vector3<f64> {
    t.translation
}

#[test]
fn trajectory_turns_climbs_and_changes_speed() {
    let st = street(200, 0);
    let poses: Vec<Se3> = (0..st.len()).map(|i| st.t_wc(i).expect("pose")).collect();
    // Heading of the optical axis projected on the horizontal plane (world z is up), unwrapped.
    let fwd = |t: &Se3| t.rotation.matrix().column(2).into_owned();
    let mut heading = vec![0.0f64];
    for w in poses.windows(2) {
        let (a, b) = (fwd(&w[0]), fwd(&w[1]));
        let d = (a.x * b.y - a.y * b.x).atan2(a.x * b.x + a.y * b.y);
        heading.push(heading.last().copied().unwrap_or(0.0) + d);
    }
    let net = (heading[199] - heading[0]).to_degrees();
    assert!(net >= 90.0, "net heading change {net:.1} deg");
    // The relative rotation, convention-free, agrees.
    let rel = (poses[0].inverse() * poses[199])
        .rotation
        .angle()
        .to_degrees();
    assert!(rel >= 90.0, "relative rotation {rel:.1} deg");
    // Slope: elevation change and camera pitch.
    let z: Vec<f64> = poses.iter().map(|p| centre(p).z).collect();
    let rise =
        z.iter().cloned().fold(f64::MIN, f64::max) - z.iter().cloned().fold(f64::MAX, f64::min);
    assert!(rise > 2.0, "elevation change {rise:.2} m");
    let pitch_max = poses
        .iter()
        .map(|p| fwd(p).z.asin().to_degrees())
        .fold(f64::MIN, f64::max);
    assert!(pitch_max > 2.0, "max pitch {pitch_max:.2} deg");
    // Speed: step lengths vary by more than 1.3x, with both acceleration and braking.
    let steps: Vec<f64> = poses
        .windows(2)
        .map(|w| (centre(&w[1]) - centre(&w[0])).norm())
        .collect();
    let (smin, smax) = steps
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &s| (a.min(s), b.max(s)));
    assert!(smax / smin > 1.3, "step ratio {:.2}", smax / smin);
    let accel = steps.windows(2).filter(|w| w[1] > w[0] * 1.005).count();
    let brake = steps.windows(2).filter(|w| w[1] < w[0] / 1.005).count();
    assert!(
        accel > 20 && brake > 20,
        "accelerating {accel}, braking {brake} steps"
    );
    // Short runs: frames 10..40 already turn, pitch and change speed.
    let short_turn = (heading[40] - heading[10]).to_degrees();
    assert!(short_turn > 15.0, "frames 10..40 turn {short_turn:.1} deg");
    let short_pitch = fwd(&poses[40]).z.asin().to_degrees() - fwd(&poses[10]).z.asin().to_degrees();
    assert!(
        short_pitch > 1.0,
        "frames 10..40 pitch change {short_pitch:.2} deg"
    );
    let (a, b) = steps[10..40]
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &s| (a.min(s), b.max(s)));
    assert!(b / a > 1.3, "frames 10..40 step ratio {:.2}", b / a);
    // A constant-velocity model is wrong by centimetres per frame on average.
    let cv_err: f64 = (1..199)
        .map(|i| {
            let pred = poses[i] * (poses[i - 1].inverse() * poses[i]);
            (centre(&pred) - centre(&poses[i + 1])).norm()
        })
        .sum::<f64>()
        / 198.0;
    assert!(cv_err > 0.01, "constant-velocity error {cv_err:.4} m");
    eprintln!(
        "trajectory: net heading {net:.1} deg, rise {rise:.2} m, pitch {pitch_max:.2} deg, \
         steps {smin:.3}..{smax:.3} m, frames 10..40 turn {short_turn:.1} deg, \
         CV error {cv_err:.3} m"
    );
}

#[test]
fn poses_and_timestamps_follow_conventions() {
    let st = street(12, 3);
    for i in 0..st.len() {
        let (t_cw, t_wc) = (st.t_cw(i).expect("pose"), st.t_wc(i).expect("pose"));
        assert!(((t_cw * t_wc).log()).norm() < 1e-12);
        // OpenCV axes: camera y points down (world z up), x right, z forward.
        let r = t_wc.rotation.matrix();
        assert!(r.column(1).z < -0.99, "camera y is down");
        if i + 1 < st.len() {
            let next = centre(&st.t_wc(i + 1).expect("pose"));
            assert!(
                r.column(2).dot(&(next - centre(&t_wc))) > 0.0,
                "camera z is forward"
            );
        }
        assert_eq!(st.timestamp(i).expect("ts").nanos(), i as i64 * 100_000_000);
        // Camera 1.5 m above the road: for the flat start, world z = 1.5.
        if i < 3 {
            assert!((centre(&t_wc).z - 1.5).abs() < 1e-9);
        }
    }
    assert!(st.t_cw(12).is_err() && st.render(12).is_err() && st.timestamp(99).is_err());
}

#[test]
fn invalid_configs_are_rejected() {
    let ok = SyntheticConfig::default();
    for bad in [
        SyntheticConfig {
            width: 0,
            ..ok.clone()
        },
        SyntheticConfig {
            frames: 0,
            ..ok.clone()
        },
        SyntheticConfig {
            frames: MAX_FRAMES + 1,
            ..ok.clone()
        },
        SyntheticConfig {
            supersampling: 2,
            ..ok.clone()
        },
        SyntheticConfig {
            width: 8192,
            height: 8192,
            ..ok.clone()
        },
        SyntheticConfig {
            frame_rate_hz: f64::NAN,
            ..ok.clone()
        },
        SyntheticConfig {
            camera: CameraModel::HorizontalFov { degrees: 170.0 },
            ..ok.clone()
        },
        SyntheticConfig {
            camera: CameraModel::Explicit(
                Intrinsics::new(100.0, 100.0, 50.0, 40.0, 100, 80).expect("k"),
            ),
            ..ok.clone()
        },
    ] {
        assert!(
            SyntheticStreet::new(bad.clone()).is_err(),
            "{bad:?} accepted"
        );
    }
    let k = ok.intrinsics().expect("k");
    // 80-degree horizontal field of view on 640 pixels, principal point at the centre.
    assert!((k.fx - 320.0 / 40f64.to_radians().tan()).abs() < 1e-9);
    assert_eq!((k.cx, k.cy), (319.5, 191.5));
}

#[test]
fn same_seed_gives_identical_images_for_any_thread_count() {
    let a = street(8, 7).render(6).expect("render");
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    let b = pool.install(|| street(8, 7).render(6).expect("render"));
    assert_eq!(a.rgb.as_raw(), b.rgb.as_raw());
    let bits = |f: &SyntheticFrame| f.depth_m.iter().map(|d| d.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&a), bits(&b));
    let c = street(8, 8).render(6).expect("render");
    let differing = a
        .rgb
        .as_raw()
        .iter()
        .zip(c.rgb.as_raw())
        .filter(|(x, y)| x != y)
        .count();
    assert!(
        differing > a.rgb.as_raw().len() / 10,
        "another seed changes the street"
    );
    // The seed changes the appearance and layout, never the path.
    assert_eq!(
        street(8, 7).t_cw(5).expect("pose"),
        street(8, 8).t_cw(5).expect("pose")
    );
}

#[test]
fn depth_sky_and_contrast_are_sane() {
    let st = shared().seq();
    let k = st.intrinsics();
    let (w, h) = FULL;
    for i in [0usize, 40, 100, 150] {
        let f = frame(i);
        let t_wc = st.t_wc(i).expect("pose");
        let mut sky = 0usize;
        for y in 0..h {
            for x in 0..w {
                let d = f.depth_at(x, y).expect("in image");
                assert!(
                    d.is_infinite() || (d.is_finite() && d > 0.0),
                    "depth {d} at ({x}, {y})"
                );
                if d.is_infinite() {
                    sky += 1;
                    // A sky pixel looks above the horizon (a ray leaking through the ground
                    // would look down).
                    let dir = t_wc
                        .rotation
                        .act(&k.unproject(&Vector2::new(f64::from(x), f64::from(y)), 1.0));
                    assert!(
                        dir.z > 0.0,
                        "frame {i}: sky below the horizon at ({x}, {y})"
                    );
                }
            }
        }
        let frac = sky as f64 / f64::from(w * h);
        assert!(
            (0.12..=0.5).contains(&frac),
            "frame {i}: sky fraction {frac:.3}"
        );
        let lum: Vec<f64> = f.rgb.pixels().map(|p| f64::from(p[1])).collect();
        let mean = lum.iter().sum::<f64>() / lum.len() as f64;
        let sd = (lum.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / lum.len() as f64).sqrt();
        assert!(sd > 20.0, "frame {i}: contrast {sd:.1}");
        eprintln!("frame {i}: sky fraction {frac:.3}, luminance sd {sd:.1}");
    }
    // Closed form: at frame 0 the road below the camera is flat, so the bottom row's centre
    // pixel sees the road at z = h fy / (v - cy).
    let f = frame(0);
    let v = f64::from(h - 1);
    let expected = 1.5 * k.fy / (v - k.cy);
    let d = f64::from(f.depth_at(w / 2, h - 1).expect("pixel"));
    assert!((d - expected).abs() < 1e-4 * expected, "{d} vs {expected}");
}

/// Photometric consistency of warping `src` into `dst` with ground-truth depth of `src` and the
/// poses `t_cw_src`, `t_cw_dst`.
struct Warp {
    /// Mean absolute error per channel in [0, 1] over valid pixels.
    mean_abs: f64,
    /// Valid pixels: non-sky in src, inside dst, and not occluded in dst.
    valid: usize,
}

/// Relative tolerance of the occlusion test on inverse depth (1 %).
const OCCLUSION_TOL: f64 = 0.01;

fn warp(
    k: &Intrinsics,
    src: &SyntheticFrame,
    t_cw_src: &Se3,
    dst: &SyntheticFrame,
    t_cw_dst: &Se3,
) -> Warp {
    let (w, h) = (k.width as usize, k.height as usize);
    let t_ds = *t_cw_dst * t_cw_src.inverse();
    let (mut sum, mut valid) = (0.0, 0usize);
    let px = |img: &image::RgbImage, x: usize, y: usize, c: usize| {
        f64::from(img.get_pixel(x as u32, y as u32)[c]) / 255.0
    };
    for y in 0..h {
        for x in 0..w {
            let z = f64::from(src.depth_m[y * w + x]);
            if !z.is_finite() {
                continue;
            }
            let p_src = k.unproject(&Vector2::new(x as f64, y as f64), z);
            let p_dst = t_ds.transform_point(&p_src);
            let Some(uv) = k.project(&p_dst) else {
                continue;
            };
            if !(uv.x >= 0.0 && uv.y >= 0.0 && uv.x < (w - 1) as f64 && uv.y < (h - 1) as f64) {
                continue;
            }
            let (x0, y0) = (uv.x.floor() as usize, uv.y.floor() as usize);
            let (ax, ay) = (uv.x - x0 as f64, uv.y - y0 as f64);
            let wts = [
                (1.0 - ax) * (1.0 - ay),
                ax * (1.0 - ay),
                (1.0 - ax) * ay,
                ax * ay,
            ];
            let nb = [(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)];
            // Occlusion: for a plane, inverse depth is affine in the image, so the bilinear
            // interpolation of the four neighbours' inverse depths is exact there; mixing
            // across an occlusion edge or seeing another surface breaks the agreement.
            let mut inv = 0.0;
            let mut finite = true;
            for (&(nx, ny), wt) in nb.iter().zip(wts) {
                let d = f64::from(dst.depth_m[ny * w + nx]);
                finite &= d.is_finite();
                inv += wt / d;
            }
            if !finite || (inv * p_dst.z - 1.0).abs() > OCCLUSION_TOL {
                continue;
            }
            let mut e = 0.0;
            for c in 0..3 {
                let v: f64 = nb
                    .iter()
                    .zip(wts)
                    .map(|(&(nx, ny), wt)| wt * px(&dst.rgb, nx, ny, c))
                    .sum();
                e += (px(&src.rgb, x, y, c) - v).abs();
            }
            sum += e / 3.0;
            valid += 1;
        }
    }
    Warp {
        mean_abs: if valid > 0 {
            sum / valid as f64
        } else {
            f64::INFINITY
        },
        valid,
    }
}

/// Stated threshold on the mean absolute photometric error of a correct warp (per channel,
/// [0, 1]), about twice the worst measured value. Measured at 320 x 192 with 3 x 3 samples,
/// seed 0: 0.0031 (turn, frame 40), 0.0036 (slope, frame 100), 0.0032 (straight, frame 150);
/// over frames 20..180 in steps of 10 at most 0.0042, i.e. about one 8-bit level: what remains
/// is quantisation and bilinear resampling at edges. The controls there: T_cw/T_wc swapped
/// 15x..34x, frame k+2 4.5x..17x (the lowest at the slow end of the turn, frames 70-80, at
/// 6.2 m/s; the frames tested below are 9x..15x).
const WARP_THRESHOLD: f64 = 0.008;

fn check_warp(label: &str, k_frame: usize) {
    let st = shared().seq();
    let k = st.intrinsics();
    let (a, b, c) = (frame(k_frame), frame(k_frame + 1), frame(k_frame + 2));
    let (ta, tb) = (
        st.t_cw(k_frame).expect("pose"),
        st.t_cw(k_frame + 1).expect("pose"),
    );
    let good = warp(&k, a, &ta, b, &tb);
    let non_sky = a.depth_m.iter().filter(|d| d.is_finite()).count();
    // Negative controls: the convention mistake (poses read as T_wc) and a frame of motion
    // missing (frame k + 2's image and depth in place of k + 1's).
    let swapped = warp(&k, a, &ta.inverse(), b, &tb.inverse());
    let skipped = warp(&k, a, &ta, c, &tb);
    eprintln!(
        "warp {label} (frame {k_frame}): correct {:.4} on {} px ({:.0} % of non-sky); \
         T_cw/T_wc swapped {:.4} on {} px ({:.1}x); frame k+2 {:.4} on {} px ({:.1}x)",
        good.mean_abs,
        good.valid,
        100.0 * good.valid as f64 / non_sky as f64,
        swapped.mean_abs,
        swapped.valid,
        swapped.mean_abs / good.mean_abs,
        skipped.mean_abs,
        skipped.valid,
        skipped.mean_abs / good.mean_abs,
    );
    assert!(
        good.valid * 2 > non_sky,
        "{label}: only {} valid pixels",
        good.valid
    );
    assert!(
        good.mean_abs < WARP_THRESHOLD,
        "{label}: error {:.4}",
        good.mean_abs
    );
    assert!(
        swapped.mean_abs >= 5.0 * good.mean_abs,
        "{label}: swapped poses {:.4}",
        swapped.mean_abs
    );
    assert!(
        skipped.mean_abs >= 5.0 * good.mean_abs,
        "{label}: frame k+2 {:.4}",
        skipped.mean_abs
    );
}

/// In the first corner (curvature 0.03 /m) while the grade rises.
#[test]
fn warp_is_consistent_in_the_turn() {
    let st = shared().seq();
    let r = st.road_state(40).expect("frame");
    assert!(
        r.curvature_per_m > 0.025 && r.pitch_rate_per_m > 0.0,
        "{r:?}"
    );
    check_warp("turn", 40);
}

/// On the 6 % grade, on a straight.
#[test]
fn warp_is_consistent_on_the_slope() {
    let st = shared().seq();
    let r = st.road_state(100).expect("frame");
    assert!(r.curvature_per_m == 0.0 && r.pitch_rad > 0.05, "{r:?}");
    check_warp("slope", 100);
}

/// On a flat straight.
#[test]
fn warp_is_consistent_on_the_straight() {
    let st = shared().seq();
    for i in 150..=152 {
        let r = st.road_state(i).expect("frame");
        assert!(
            r.curvature_per_m == 0.0 && r.pitch_rad == 0.0,
            "frame {i}: {r:?}"
        );
    }
    check_warp("straight", 150);
}
