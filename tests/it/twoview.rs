//! Two-view front end on real KITTI 06 pixels: Shi-Tomasi corners and pyramidal KLT against a known
//! synthetic warp.

use nalgebra::Vector2;
use opengs_slam::bench_api::imgproc::Pyramid;
use opengs_slam::bench_api::imgproc::{CornerConfig, detect_corners};
use opengs_slam::bench_api::imgproc::{KltConfig, TrackStatus, track_features};
use opengs_slam::imgproc::ImageF32;

/// Keys' cubic convolution kernel (a = -0.5), the test's own resampler: independent of the
/// tracker's bilinear sampling.
fn keys(t: f64) -> f64 {
    let t = t.abs();
    if t < 1.0 {
        1.5 * t * t * t - 2.5 * t * t + 1.0
    } else if t < 2.0 {
        -0.5 * t * t * t + 2.5 * t * t - 4.0 * t + 2.0
    } else {
        0.0
    }
}

fn bicubic(img: &ImageF32, x: f64, y: f64) -> f32 {
    let (w, h) = (img.width() as isize, img.height() as isize);
    let (x0, y0) = (x.floor() as isize, y.floor() as isize);
    let mut acc = 0.0;
    for j in -1..=2 {
        let wy = keys(y - (y0 + j) as f64);
        let yy = (y0 + j).clamp(0, h - 1) as usize;
        for i in -1..=2 {
            let wx = keys(x - (x0 + i) as f64);
            let xx = (x0 + i).clamp(0, w - 1) as usize;
            acc += wx * wy * f64::from(img.get(xx, yy, 0));
        }
    }
    acc as f32
}

#[test]
fn klt_recovers_a_subpixel_warp_of_a_kitti_crop() {
    let Some(path) =
        crate::prereq::shared_path("data/kitti_odometry/sequences/06/image_0/000000.png")
    else {
        return;
    };
    let grey = image::open(&path).expect("decode KITTI frame").to_luma8();
    // A 640x300 crop around the road and the facades.
    let (x0, y0, w, h) = (290usize, 40usize, 640usize, 300usize);
    let mut data = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            data.push(f32::from(grey.get_pixel((x0 + x) as u32, (y0 + y) as u32)[0]) / 255.0);
        }
    }
    let a = ImageF32::from_planar(w, h, 1, data).expect("crop");

    // The warp: rotate by 0.6 degrees about the crop centre, then shift by (4.37, -2.61) px.
    // A point p of image a is at W(p) in image b; b is a resampled at W^-1.
    let (angle, shift) = (0.6f64.to_radians(), Vector2::new(4.37f64, -2.61));
    let centre = Vector2::new((w - 1) as f64 / 2.0, (h - 1) as f64 / 2.0);
    let (c, s) = (angle.cos(), angle.sin());
    let warp = |p: Vector2<f64>| -> Vector2<f64> {
        let d = p - centre;
        Vector2::new(c * d.x - s * d.y, s * d.x + c * d.y) + centre + shift
    };
    let unwarp = |q: Vector2<f64>| -> Vector2<f64> {
        let d = q - centre - shift;
        Vector2::new(c * d.x + s * d.y, -s * d.x + c * d.y) + centre
    };
    let mut bdata = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            let p = unwarp(Vector2::new(x as f64, y as f64));
            bdata.push(bicubic(&a, p.x, p.y));
        }
    }
    let b = ImageF32::from_planar(w, h, 1, bdata).expect("warped");

    let corners = detect_corners(&a, &CornerConfig::default(), &[]).expect("corners");
    // Keep corners whose warped window stays clear of b's resampled-from-outside border.
    let margin = 20.0;
    let points: Vec<Vector2<f32>> = corners
        .iter()
        .map(|c| c.position)
        .filter(|p| {
            let q = warp(Vector2::new(f64::from(p.x), f64::from(p.y)));
            q.x > margin && q.y > margin && q.x < w as f64 - margin && q.y < h as f64 - margin
        })
        .collect();
    assert!(points.len() >= 100, "only {} corners", points.len());

    let (pa, pb) = (
        Pyramid::new(&a, 3).expect("pyramid a"),
        Pyramid::new(&b, 3).expect("pyramid b"),
    );
    let start = std::time::Instant::now();
    let tracks = track_features(&pa, &pb, &points, None, &KltConfig::default()).expect("klt");
    let elapsed = start.elapsed();
    let mut errors: Vec<f64> = points
        .iter()
        .zip(&tracks)
        .filter(|(_, t)| t.status == TrackStatus::Tracked)
        .map(|(p, t)| {
            let truth = warp(Vector2::new(f64::from(p.x), f64::from(p.y)));
            (Vector2::new(f64::from(t.position.x), f64::from(t.position.y)) - truth).norm()
        })
        .collect();
    errors.sort_by(f64::total_cmp);
    let q = |f: f64| errors[((errors.len() - 1) as f64 * f).round() as usize];
    let (median, p90) = (q(0.5), q(0.9));
    println!(
        "KITTI 06 crop {w}x{h}, 0.6 deg + (4.37, -2.61) px warp: {} corners, {} tracked, error median \
         {median:.4} px, p90 {p90:.4} px, max {:.4} px; tracking (with forward-backward) {:.1} ms",
        points.len(),
        errors.len(),
        errors[errors.len() - 1],
        elapsed.as_secs_f64() * 1e3
    );
    assert!(
        errors.len() as f64 >= 0.8 * points.len() as f64,
        "{} of {} tracked",
        errors.len(),
        points.len()
    );
    assert!(median < 0.1, "median error {median} px");
    assert!(p90 < 0.1, "90th percentile error {p90} px");
}

#[test]
fn corners_cover_every_textured_cell_of_a_kitti_frame() {
    let Some(path) =
        crate::prereq::shared_path("data/kitti_odometry/sequences/06/image_0/000000.png")
    else {
        return;
    };
    let grey = image::open(&path).expect("decode KITTI frame").to_luma8();
    let (w, h) = (grey.width() as usize, grey.height() as usize);
    let data: Vec<f32> = grey.pixels().map(|p| f32::from(p[0]) / 255.0).collect();
    let img = ImageF32::from_planar(w, h, 1, data).expect("frame");
    let config = CornerConfig::default();
    let corners = detect_corners(&img, &config, &[]).expect("corners");
    // A cell is textured when some pixel clear of the border has a response above the floor.
    // Every such cell must get a corner, unless its strongest pixel is already within
    // `min_distance` of a neighbour's corner (the spacing rule takes precedence; that texture is
    // tracked by the neighbour's corner).
    let response = opengs_slam::bench_api::imgproc::shi_tomasi_response(&img, config.window_radius)
        .expect("r");
    let cs = config.cell_size;
    let (nx, ny) = (w.div_ceil(cs), h.div_ceil(cs));
    let (mut n_textured, mut covered_by_neighbour, mut missing) = (0, 0, Vec::new());
    for cy in 0..ny {
        for cx in 0..nx {
            let mut best = (0.0f32, 0usize, 0usize);
            for y in (cy * cs).max(config.border)..((cy + 1) * cs).min(h - config.border) {
                for x in (cx * cs).max(config.border)..((cx + 1) * cs).min(w - config.border) {
                    let v = response.get(x, y, 0);
                    if v > best.0 {
                        best = (v, x, y);
                    }
                }
            }
            if best.0 < config.min_response {
                continue;
            }
            n_textured += 1;
            let inside = corners
                .iter()
                .any(|c| c.position.x as usize / cs == cx && c.position.y as usize / cs == cy);
            if inside {
                continue;
            }
            let peak = Vector2::new(best.1 as f32, best.2 as f32);
            if corners
                .iter()
                .any(|c| (c.position - peak).norm() < config.min_distance)
            {
                covered_by_neighbour += 1;
            } else {
                missing.push((cx, cy));
            }
        }
    }
    println!(
        "KITTI 06 frame 0: {} corners, {n_textured} of {} cells textured, {covered_by_neighbour} \
         of them covered by a neighbour's corner within min_distance, {} without",
        corners.len(),
        nx * ny,
        missing.len()
    );
    assert!(
        missing.is_empty(),
        "textured cells without a corner: {missing:?}"
    );
    assert!(n_textured as f64 > 0.8 * (nx * ny) as f64);
}
