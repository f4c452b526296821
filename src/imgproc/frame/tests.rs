use super::*;
use nalgebra::{Vector2, Vector3};

/// Blob centres in camera coordinates (metres; only their directions matter).
fn points() -> Vec<Vector3<f64>> {
    vec![
        Vector3::new(0.0, 0.0, 5.0),
        Vector3::new(-1.2, -0.6, 4.0),
        Vector3::new(1.5, 0.4, 6.0),
        Vector3::new(0.5, -1.0, 5.0),
        Vector3::new(-1.3, 0.75, 5.0),
    ]
}

/// Blob radius (standard deviation) in normalised image units.
const BLOB_SIGMA: f64 = 0.02;
const BACKGROUND: f64 = 0.25;

/// The analytic scene seen through the pinhole camera: Gaussian blobs on a background, as
/// a function of normalised coordinates; colour channels scaled differently.
fn scene(n: &Vector2<f64>) -> [f64; 3] {
    let mut v = BACKGROUND;
    for p in points() {
        let d2 = (n.x - p.x / p.z).powi(2) + (n.y - p.y / p.z).powi(2);
        v += 0.6 * (-d2 / (2.0 * BLOB_SIGMA * BLOB_SIGMA)).exp();
    }
    [v, 0.8 * v, 0.6 * v + 0.1]
}

/// Renders the scene at the pixel centres of camera `k` (undistorted).
fn render(k: &Intrinsics) -> ImageF32 {
    render_with(k, |uv| Some(k.to_normalized(uv)))
}

/// Renders through a lens: raw pixel `(u, v)` shows the ray `undistort(K^-1 (u, v))`.
fn render_distorted(k: &Intrinsics, d: &RadialTangential) -> ImageF32 {
    render_with(k, |uv| {
        d.undistort_pixel(k, uv).ok().map(|p| k.to_normalized(&p))
    })
}

fn render_with(k: &Intrinsics, ray: impl Fn(&Vector2<f64>) -> Option<Vector2<f64>>) -> ImageF32 {
    let (w, h) = (k.width as usize, k.height as usize);
    let mut img = ImageF32::zeros(w, h, 3).unwrap();
    for y in 0..h {
        for x in 0..w {
            if let Some(n) = ray(&Vector2::new(x as f64, y as f64)) {
                for (c, value) in scene(&n).into_iter().enumerate() {
                    img.set(x, y, c, value as f32);
                }
            }
        }
    }
    img
}

/// The background-subtracted intensity centroid of channel 0 in a disc around `guess` (a disc,
/// not a square, so that its reach towards a neighbouring blob is the radius).
fn centroid(img: &ImageF32, guess: &Vector2<f64>, radius: f64) -> Vector2<f64> {
    let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
    let r = radius.ceil() as i64;
    let (gx, gy) = (guess.x.round() as i64, guess.y.round() as i64);
    for y in (gy - r).max(0)..=(gy + r).min(img.height() as i64 - 1) {
        for x in (gx - r).max(0)..=(gx + r).min(img.width() as i64 - 1) {
            if ((x as f64 - guess.x).powi(2) + (y as f64 - guess.y).powi(2)).sqrt() > radius {
                continue;
            }
            let w = f64::from(img.get(x as usize, y as usize, 0)) - BACKGROUND;
            sx += w * x as f64;
            sy += w * y as f64;
            sw += w;
        }
    }
    Vector2::new(sx / sw, sy / sw)
}

/// Worst distance (pixels) between the blob centroids of `img` and the blobs' projections
/// through `k`.
fn worst_centroid_error(img: &ImageF32, k: &Intrinsics) -> f64 {
    let radius = 5.0 * BLOB_SIGMA * k.fx.max(k.fy);
    points()
        .iter()
        .map(|p| {
            let expected = k.project(p).unwrap();
            (centroid(img, &expected, radius) - expected).norm()
        })
        .fold(0.0, f64::max)
}

fn camera() -> Intrinsics {
    // A small Waymo-like camera: 2055 px focal at 1920 wide, scaled to 240 x 160.
    Intrinsics::new(257.0, 257.0, 119.3, 80.2, 240, 160).unwrap()
}

fn config(working_size: WorkingSize, pyramid_levels: usize) -> FrameConfig {
    FrameConfig {
        working_size,
        pyramid_levels,
        ..FrameConfig::default()
    }
}

#[test]
fn resized_intrinsics_project_points_onto_the_same_content() {
    let k = camera();
    let native = render(&k);
    for size in [
        WorkingSize::Pixels {
            width: 96,
            height: 64,
        }, // f = 2.5
        WorkingSize::Pixels {
            width: 150,
            height: 73,
        }, // anisotropic, fractional
        WorkingSize::Scale(0.5), // exact 2x
        WorkingSize::Pixels {
            width: 331,
            height: 217,
        }, // upscale
    ] {
        let prep = FramePreparer::new(&k, None, &config(size, 1)).unwrap();
        let frame = prep.prepare_image(native.clone()).unwrap();
        let kw = *frame.intrinsics();
        assert_eq!(kw, k.scaled(kw.width, kw.height).unwrap());
        // Same content: the prepared image against the scene rendered directly at the
        // working resolution (differences are the resampler's smoothing of the blobs).
        let direct = render(&kw);
        let diff = frame
            .color()
            .data()
            .iter()
            .zip(direct.data())
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        // Same place: blob centroids at the projections through the working intrinsics.
        let err = worst_centroid_error(frame.color(), &kw);
        // The naive principal point c * s is off by (s - 1)/2 pixels, which the test sees.
        let (sx, sy) = (
            f64::from(kw.width) / f64::from(k.width),
            f64::from(kw.height) / f64::from(k.height),
        );
        let naive = Intrinsics {
            cx: k.cx * sx,
            cy: k.cy * sy,
            ..kw
        };
        let naive_err = worst_centroid_error(frame.color(), &naive);
        eprintln!(
            "{}x{} -> {}x{}: max |prepared - direct render| {diff:.2e}, centroid error \
             {err:.2e} px (naive cx*s: {naive_err:.2e} px)",
            k.width, k.height, kw.width, kw.height
        );
        assert!(diff < 0.02, "{size:?}: {diff}");
        assert!(err < 1e-3, "{size:?}: centroid error {err} px");
        assert!(
            naive_err > 0.1,
            "{size:?}: naive convention not detected ({naive_err})"
        );
    }
}

#[test]
fn undistortion_then_resizing_puts_points_at_their_pinhole_projection() {
    let k = camera();
    let lens = RadialTangential::new(-0.25, 0.08, 1e-3, -5e-4, 0.0).unwrap();
    let raw = render_distorted(&k, &lens);
    let raw_err = worst_centroid_error(&raw, &k);
    for size in [
        WorkingSize::Native,
        WorkingSize::Pixels {
            width: 96,
            height: 64,
        },
    ] {
        let prep = FramePreparer::new(&k, Some(&lens), &config(size, 1)).unwrap();
        assert!(prep.undistorts());
        let frame = prep.prepare_image(raw.clone()).unwrap();
        let kw = *frame.intrinsics();
        let err = worst_centroid_error(frame.color(), &kw);
        eprintln!(
            "distorted {}x{} -> {}x{}: centroid error {err:.2e} px (raw image {raw_err:.2} px)",
            k.width, k.height, kw.width, kw.height
        );
        assert!(
            raw_err > 1.0,
            "the lens must move the blobs visibly: {raw_err}"
        );
        // Bilinear undistortion of a distorted blob shifts its centroid slightly.
        assert!(err < 0.015, "{size:?}: centroid error {err} px");
    }
}

#[test]
fn masks_exclude_the_undistortion_border_and_find_edges() {
    // Pincushion distortion leaves a black border; a vertical step edge crosses the image,
    // on a gentle vertical ramp (so the median gradient is not 0: on a perfectly flat image
    // every rounding-level gradient would exceed 1.1 x 0). The lens changes the ramp's slope
    // across the image by up to ~30 %, more than the reference's 1.1 allows, so this test
    // uses edge_threshold 3 (masks.rs tests the 1.1 cut on an undistorted image).
    let k = camera();
    let lens = RadialTangential::new(0.35, 0.0, 0.0, 0.0, 0.0).unwrap();
    let mut raw = ImageF32::zeros(k.width as usize, k.height as usize, 3).unwrap();
    for y in 0..raw.height() {
        for x in 0..raw.width() {
            let v = if x < 130 { 0.25 } else { 0.75 } + 0.0015 * y as f32;
            for c in 0..3 {
                raw.set(x, y, c, v);
            }
        }
    }
    let cfg = FrameConfig {
        edge_threshold: 3.0,
        ..config(WorkingSize::Scale(0.5), 1)
    };
    let prep = FramePreparer::new(&k, Some(&lens), &cfg).unwrap();
    let frame = prep.prepare_image(raw).unwrap();
    let (w, h) = (frame.color().width(), frame.color().height());
    let valid = prep.footprint_valid.as_ref().unwrap();
    let rgb = frame.rgb_mask();
    let edges = frame.edge_mask();
    let (mut border, mut edge_count) = (0, 0);
    for y in 0..h {
        for x in 0..w {
            let ok = valid.get(x, y, 0);
            // The RGB mask is inside the valid footprints, and is all of them here (the image
            // has no black content).
            assert_eq!(rgb.get(x, y, 0), ok, "({x}, {y})");
            border += usize::from(ok == 0.0);
            if edges.get(x, y, 0) == 1.0 {
                edge_count += 1;
                // Every edge pixel has a fully valid 3x3 neighbourhood...
                for (dx, dy) in [
                    (-1i64, -1i64),
                    (0, -1),
                    (1, -1),
                    (-1, 0),
                    (1, 0),
                    (-1, 1),
                    (0, 1),
                    (1, 1),
                ] {
                    let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                    if (0..w as i64).contains(&nx) && (0..h as i64).contains(&ny) {
                        assert_eq!(valid.get(nx as usize, ny as usize, 0), 1.0, "({x}, {y})");
                    }
                }
                // ...and lies on the step (its pinhole position; the lens bends it elsewhere).
                let n = frame
                    .intrinsics()
                    .to_normalized(&Vector2::new(x as f64, y as f64));
                let d = lens.distort(n.x, n.y);
                let u_raw = k.from_normalized(&d).x;
                assert!(
                    (u_raw - 129.5).abs() < 4.0,
                    "edge at ({x}, {y}) maps to raw u {u_raw}"
                );
            }
        }
    }
    eprintln!(
        "masks {w}x{h}: {border} border pixels out of the RGB mask, {edge_count} edge pixels"
    );
    assert!(border > 0, "the lens should leave a black border");
    // The step crosses most rows.
    assert!(edge_count >= h, "only {edge_count} edge pixels");
    // A flat row far from the step has no edge.
    assert!((0..w / 3).all(|x| edges.get(x, h / 2, 0) == 0.0));
}

#[test]
fn pyramid_sizes_floor_and_intrinsics_follow_the_half_pixel_convention() {
    let k = Intrinsics::new(180.0, 176.0, 150.3, 83.1, 301, 167).unwrap();
    let native = render(&k);
    let prep = FramePreparer::new(&k, None, &config(WorkingSize::Native, 4)).unwrap();
    let frame = prep.prepare_image(native).unwrap();
    let sizes: Vec<(usize, usize)> = frame
        .levels()
        .iter()
        .map(|l| (l.image.width(), l.image.height()))
        .collect();
    assert_eq!(sizes, vec![(301, 167), (150, 83), (75, 41), (37, 20)]);
    assert_eq!(frame.level(0).unwrap().image, *frame.color());
    for (l, pair) in frame
        .levels()
        .windows(2)
        .enumerate()
        .map(|(i, p)| (i + 1, p))
    {
        let (prev, cur) = (&pair[0].intrinsics, &pair[1].intrinsics);
        assert_eq!(
            (cur.width as usize, cur.height as usize),
            (pair[1].image.width(), pair[1].image.height())
        );
        assert!((cur.fx - prev.fx / 2.0).abs() < 1e-12 && (cur.fy - prev.fy / 2.0).abs() < 1e-12);
        assert!((cur.cx - ((prev.cx + 0.5) / 2.0 - 0.5)).abs() < 1e-12);
        assert!((cur.cy - ((prev.cy + 0.5) / 2.0 - 0.5)).abs() < 1e-12);
        // Closed form from level 0: c_l = (c_0 + 0.5) / 2^l - 0.5.
        let s = 0.5f64.powi(l as i32);
        assert!((cur.cx - ((k.cx + 0.5) * s - 0.5)).abs() < 1e-12);
        assert_eq!(prep.level_intrinsics()[l], *cur);
    }
    // Content follows: blob centroids at every level at the level's projections (the
    // coarsest blobs have sigma 0.45 px, so the sampled centroid is only approximate there).
    for (l, level) in frame.levels().iter().enumerate() {
        let err = worst_centroid_error(&level.image, &level.intrinsics);
        eprintln!(
            "pyramid level {l} ({}x{}): centroid error {err:.2e} px",
            level.intrinsics.width, level.intrinsics.height
        );
        assert!(err < if l < 3 { 1e-4 } else { 0.02 }, "level {l}: {err}");
    }
    // Too many levels for the size.
    let e = FramePreparer::new(&k, None, &config(WorkingSize::Native, 9))
        .unwrap_err()
        .to_string();
    assert!(e.contains("frame.pyramid_levels"), "{e}");
    assert!(FramePreparer::new(&k, None, &config(WorkingSize::Native, 8)).is_ok());
}

#[test]
fn bad_input_is_an_error() {
    let k = camera();
    let ok = FramePreparer::new(&k, None, &FrameConfig::default()).unwrap();
    let e = ok
        .prepare(&RgbImage::new(239, 160))
        .unwrap_err()
        .to_string();
    assert!(e.contains("240x160") && e.contains("239x160"), "{e}");
    assert!(
        ok.prepare_image(ImageF32::zeros(240, 160, 1).unwrap())
            .is_err()
    );
    for size in [
        WorkingSize::Pixels {
            width: 0,
            height: 10,
        },
        WorkingSize::Pixels {
            width: 10,
            height: 0,
        },
        WorkingSize::Pixels {
            width: MAX_WORKING_SIDE + 1,
            height: 10,
        },
        WorkingSize::Scale(0.0),
        WorkingSize::Scale(-1.0),
        WorkingSize::Scale(f64::NAN),
        WorkingSize::Scale(1e-3), // rounds to 0 pixels
        WorkingSize::Scale(1e9),
    ] {
        let e = FramePreparer::new(&k, None, &config(size, 1))
            .unwrap_err()
            .to_string();
        assert!(e.contains("frame.working_size"), "{size:?}: {e}");
    }
    let bad = [
        FrameConfig {
            pyramid_levels: 0,
            ..FrameConfig::default()
        },
        FrameConfig {
            edge_threshold: f32::NAN,
            ..FrameConfig::default()
        },
        FrameConfig {
            rgb_boundary_threshold: -0.1,
            ..FrameConfig::default()
        },
        FrameConfig {
            edge_min_intensity: f32::INFINITY,
            ..FrameConfig::default()
        },
    ];
    for c in bad {
        assert!(FramePreparer::new(&k, None, &c).is_err(), "{c:?}");
    }
    let nan_lens = RadialTangential {
        k1: f64::NAN,
        ..RadialTangential::none()
    };
    assert!(FramePreparer::new(&k, Some(&nan_lens), &FrameConfig::default()).is_err());
    // The identity lens needs no map; the one-shot path works.
    let id =
        FramePreparer::new(&k, Some(&RadialTangential::none()), &FrameConfig::default()).unwrap();
    assert!(!id.undistorts());
    let f = PreparedFrame::prepare(&RgbImage::new(240, 160), &k, None, &FrameConfig::default())
        .unwrap();
    // An all-black frame: nothing passes the RGB mask, no edges.
    assert!(f.rgb_mask().data().iter().all(|&m| m == 0.0));
    assert!(f.edge_mask().data().iter().all(|&m| m == 0.0));
}
