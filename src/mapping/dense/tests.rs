use nalgebra::Vector2;

use super::*;
use crate::rng::Pcg32;

fn k(w: u32, h: u32) -> Intrinsics {
    let s = f64::from(w) / 160.0;
    Intrinsics::new(
        120.0 * s,
        120.0 * s,
        (f64::from(w) - 1.0) / 2.0,
        (f64::from(h) - 1.0) / 2.0,
        w,
        h,
    )
    .unwrap()
}

/// A slanted scene: depth in metres at grid pixel (x, y).
fn depth_m(x: usize, y: usize) -> f64 {
    3.0 + 0.05 * x as f64 + 0.12 * y as f64
}

/// The source's dense points at `per_metre` source units per metre, a fraction `bad` of
/// them at a wrong depth (x 0.3 .. 3), confidence 0.9.
fn candidates(per_metre: f64, bad: f64) -> DenseCandidates {
    let kk = k(160, 96);
    let mut rng = Pcg32::new(5);
    let mut points_a = Vec::new();
    for y in 0..96 {
        for x in 0..160 {
            let wrong = f64::from(rng.below(1000)) / 1000.0 < bad;
            let f = if wrong {
                0.3 + 2.7 * f64::from(rng.below(1000)) / 1000.0
            } else {
                1.0
            };
            let p = kk.unproject(
                &Vector2::new(x as f64, y as f64),
                depth_m(x, y) * per_metre * f,
            );
            points_a.push([p.x as f32, p.y as f32, p.z as f32]);
        }
    }
    DenseCandidates {
        points: DensePointmap {
            width: 160,
            height: 96,
            confidence: vec![0.9; points_a.len()],
            points_a,
        },
        intrinsics: kk,
    }
}

/// The map's render at `map_per_metre` map units per metre, opaque only on the rows
/// `opaque_rows` (the rest is new to the map).
fn render(map_per_metre: f64, opaque_rows: std::ops::Range<usize>) -> RenderOutput {
    let mut r = RenderOutput::new(160, 96).unwrap();
    for y in 0..96 {
        for x in 0..160 {
            if opaque_rows.contains(&y) {
                r.opacity.set(x, y, 0, 1.0);
                r.depth.set(x, y, 0, (depth_m(x, y) * map_per_metre) as f32);
            }
        }
    }
    r
}

#[test]
fn the_keyframe_scale_is_fitted_to_the_map_within_one_percent_with_30_percent_outliers() {
    let c = candidates(3.7, 0.3);
    // The map covers only the upper third: the rest is what gets inserted.
    let r = render(0.4, 0..32);
    let image = ImageF32::zeros(320, 192, 3).unwrap();
    let mut samples = Vec::new();
    let (est, pts) = scale_dense_points(
        &c,
        &r,
        &image,
        &k(320, 192),
        &DenseInsertionConfig::default(),
        &mut samples,
    )
    .unwrap();
    let truth = 0.4 / 3.7;
    assert_eq!(est.verdict, ScaleVerdict::Ok);
    assert!(
        (est.scale / truth - 1.0).abs() < 0.01,
        "{} vs {truth}",
        est.scale
    );
    // Every finite confident point comes out (outliers too: the insertion policy and the
    // BA judge points, the fit judges the keyframe), at the fitted scale.
    assert!(pts.points_c.len() > 15_000, "{}", pts.points_c.len());
    let p = c.points.points_a[50 * 160 + 80];
    let q = pts
        .points_c
        .iter()
        .find(|q| (q[0] / p[0] - est.scale as f32).abs() < 1e-3);
    assert!(q.is_some());
}

#[test]
fn too_little_overlap_inserts_nothing() {
    let c = candidates(3.7, 0.0);
    // Opaque on 40 pixels only: below the 50-pixel support.
    let mut r = render(0.4, 0..0);
    for x in 0..40 {
        r.opacity.set(x, 10, 0, 1.0);
        r.depth.set(x, 10, 0, 1.0);
    }
    let image = ImageF32::zeros(160, 96, 3).unwrap();
    let (est, pts) = scale_dense_points(
        &c,
        &r,
        &image,
        &k(160, 96),
        &DenseInsertionConfig::default(),
        &mut Vec::new(),
    )
    .unwrap();
    assert!(matches!(est.verdict, ScaleVerdict::Weak(_)));
    assert!(pts.points_c.is_empty());
}

#[test]
fn mismatched_sizes_are_refused() {
    let c = candidates(1.0, 0.0);
    let r = RenderOutput::new(80, 48).unwrap();
    let image = ImageF32::zeros(160, 96, 3).unwrap();
    let cfg = DenseInsertionConfig::default();
    assert!(matches!(
        scale_dense_points(&c, &r, &image, &k(160, 96), &cfg, &mut Vec::new()),
        Err(Error::SizeMismatch { .. })
    ));
    let r = RenderOutput::new(160, 96).unwrap();
    assert!(matches!(
        scale_dense_points(&c, &r, &image, &k(320, 192), &cfg, &mut Vec::new()),
        Err(Error::SizeMismatch { .. })
    ));
    let bad = DenseInsertionConfig { stride: 0, ..cfg };
    assert!(scale_dense_points(&c, &r, &image, &k(160, 96), &bad, &mut Vec::new()).is_err());
}
