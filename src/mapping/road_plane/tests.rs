//! Tests of the road-plane fit against closed forms: synthetic roads of known height and normal,
//! and a synthetic render of a flat ground whose depth is the exact ray-plane intersection.

use nalgebra::{Matrix3, Vector3};

use super::*;
use crate::rng::SplitMix64;

/// Rotation about the camera's x axis (pitch) by `deg` degrees.
fn rot_x(deg: f64) -> Matrix3<f64> {
    let (s, c) = deg.to_radians().sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}

/// Rotation about the camera's z axis (roll) by `deg` degrees.
fn rot_z(deg: f64) -> Matrix3<f64> {
    let (s, c) = deg.to_radians().sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// The level-to-camera rotation of the tests: pitched 3 degrees, rolled 0.5 degrees, so the
/// road's normal is not exactly the nominal `up_c = [0, -1, 0]`.
fn camera_rotation() -> Matrix3<f64> {
    rot_z(0.5) * rot_x(3.0)
}

const UP_C: [f64; 3] = [0.0, -1.0, 0.0];

/// The road's upward unit normal in the camera frame.
fn true_normal_c() -> Vector3<f64> {
    camera_rotation() * Vector3::from(UP_C)
}

/// A synthetic scene in the camera frame: `n_road` points on the road `height` below a level
/// camera's centre (x in [-4, 4] heights, z in [2, 20] heights) with isotropic Gaussian noise of
/// `noise` heights, plus `n_outliers` points uniform in the same footprint between the road and
/// 2 heights above it; then rotated into the pitched, rolled camera.
fn scene(seed: u64, height: f64, noise: f64, n_road: usize, n_outliers: usize) -> Vec<[f64; 3]> {
    let mut rng = SplitMix64::new(seed);
    let r = camera_rotation();
    let mut points = Vec::with_capacity(n_road + n_outliers);
    for k in 0..n_road + n_outliers {
        let x = rng.range(-4.0, 4.0) * height;
        let z = rng.range(2.0, 20.0) * height;
        let p_level = if k < n_road {
            let n = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * noise * height;
            Vector3::new(x, height, z) + n
        } else {
            // y is down: above the road is y < height.
            let above = rng.range(0.0, 2.0) * height;
            Vector3::new(x, height - above, z)
        };
        points.push((r * p_level).into());
    }
    points
}

fn angle_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    (a.dot(b) / (a.norm() * b.norm()))
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

fn scaled(points: &[[f64; 3]], k: f64) -> Vec<[f64; 3]> {
    points.iter().map(|p| p.map(|v| v * k)).collect()
}

#[test]
fn recovers_height_and_normal_with_outliers_at_any_scale() {
    let config = RoadPlaneConfig::default();
    // 2800 road points, 1200 outliers (30 %), noise 0.5 % of the height.
    let base = scene(1, 1.65, 0.005, 2800, 1200);
    let truth = true_normal_c();
    let reference = fit_road_plane(&base, UP_C, &config).expect("accepted");
    for k in [1.0, 0.01, 100.0] {
        let points = scaled(&base, k);
        let height = 1.65 * k;
        let plane = fit_road_plane(&points, UP_C, &config).expect("accepted");
        let rel = (plane.height - height).abs() / height;
        assert!(
            rel < 0.01,
            "height {} vs {height} (rel {rel})",
            plane.height
        );
        let err_deg = angle_deg(&Vector3::from(plane.normal_c), &truth);
        assert!(err_deg < 0.5, "normal off by {err_deg} deg");
        assert!(
            (Vector3::from(plane.normal_c).norm() - 1.0).abs() < 1e-12,
            "normal not unit"
        );
        assert!(Vector3::from(plane.normal_c).dot(&Vector3::from(UP_C)) > 0.0);
        let true_tilt = angle_deg(&truth, &Vector3::from(UP_C));
        assert!((plane.tilt_deg - true_tilt).abs() < 0.5, "{plane:?}");
        assert_eq!(plane.candidates, 4000);
        // Nearly all road points, and few outliers (those that fall in the band).
        assert!(
            (2700..=2900).contains(&plane.support),
            "support {}",
            plane.support
        );
        assert!(plane.spread < 0.01, "spread {}", plane.spread);
        // Scale-free: the same inliers, the height times k.
        assert_eq!(plane.support, reference.support, "scale {k}");
        let ratio = plane.height / (k * reference.height);
        assert!((ratio - 1.0).abs() < 1e-9, "scale {k}: ratio {ratio}");
        assert!((plane.spread - reference.spread).abs() < 1e-9 * reference.spread);
    }
    // Noise-free road: the scaled fits agree to rounding. With the outliers, the few of them
    // that fall inside the band (above the road) lift the plane slightly; without them the
    // height is exact.
    let clean = scene(2, 1.65, 0.0, 2800, 1200);
    let a = fit_road_plane(&clean, UP_C, &config).expect("accepted");
    assert!((a.height - 1.65).abs() < 1e-3 * 1.65, "{a:?}");
    for k in [0.01, 100.0] {
        let b = fit_road_plane(&scaled(&clean, k), UP_C, &config).expect("accepted");
        assert_eq!(b.support, a.support);
        assert!(
            (b.height / (k * a.height) - 1.0).abs() < 1e-9,
            "{b:?} vs {a:?}"
        );
    }
    let exact = fit_road_plane(&scene(2, 1.65, 0.0, 2800, 0), UP_C, &config).expect("accepted");
    assert!((exact.height - 1.65).abs() < 1e-9 * 1.65, "{exact:?}");
    assert!(angle_deg(&Vector3::from(exact.normal_c), &truth) < 1e-6);
    assert_eq!(exact.support, 2800);
}

#[test]
fn up_c_is_normalised_and_invalid_up_is_refused() {
    let config = RoadPlaneConfig::default();
    let points = scene(3, 1.65, 0.005, 2000, 500);
    let unit = fit_road_plane(&points, UP_C, &config).expect("accepted");
    let long = fit_road_plane(&points, [0.0, -7.5, 0.0], &config).expect("accepted");
    assert_eq!(long.support, unit.support);
    assert!((long.height - unit.height).abs() < 1e-12 * unit.height);
    for bad in [[0.0; 3], [f64::NAN, -1.0, 0.0], [0.0, f64::INFINITY, 0.0]] {
        assert_eq!(
            fit_road_plane(&points, bad, &config),
            Err(RoadPlaneRefusal::NoHypothesis)
        );
    }
}

#[test]
fn a_wall_or_a_steep_slope_is_not_a_road() {
    let config = RoadPlaneConfig::default();
    let mut rng = SplitMix64::new(4);
    // A wall 8 units in front: normal along z, orthogonal to up.
    let wall: Vec<[f64; 3]> = (0..3000)
        .map(|_| {
            [
                rng.range(-4.0, 4.0),
                rng.range(-2.0, 1.6),
                8.0 + 0.01 * rng.normal(),
            ]
        })
        .collect();
    let refusal = fit_road_plane(&wall, UP_C, &config).expect_err("a wall");
    assert!(
        matches!(
            refusal,
            RoadPlaneRefusal::Tilted { .. } | RoadPlaneRefusal::NoHypothesis
        ),
        "{refusal}"
    );
    // A 20-degree slope below the camera: tilted beyond 12 degrees.
    let slope: Vec<[f64; 3]> = scene(5, 1.65, 0.002, 3000, 0)
        .iter()
        .map(|p| (rot_x(20.0) * Vector3::from(*p)).into())
        .collect();
    let refusal = fit_road_plane(&slope, UP_C, &config).expect_err("a slope");
    assert!(
        matches!(
            refusal,
            RoadPlaneRefusal::Tilted { .. } | RoadPlaneRefusal::NoHypothesis
        ),
        "{refusal}"
    );
    // The same slope is accepted once the tilt limit allows it (so the refusal above is the
    // tilt's, not something else's).
    let lenient = RoadPlaneConfig {
        max_tilt_deg: 30.0,
        ..config
    };
    let plane = fit_road_plane(&slope, UP_C, &lenient).expect("accepted at 30 deg");
    assert!((plane.height - 1.65).abs() < 0.01 * 1.65, "{plane:?}");
}

#[test]
fn too_few_points_weak_support_and_spread_are_refused() {
    let config = RoadPlaneConfig::default();
    let few = scene(6, 1.65, 0.005, 100, 0);
    assert_eq!(
        fit_road_plane(&few, UP_C, &config),
        Err(RoadPlaneRefusal::TooFewCandidates {
            candidates: 100,
            needed: 150
        })
    );
    // Non-finite points are dropped before counting.
    let mut with_nan = scene(6, 1.65, 0.005, 149, 0);
    with_nan.push([f64::NAN, 1.0, 5.0]);
    assert_eq!(
        fit_road_plane(&with_nan, UP_C, &config),
        Err(RoadPlaneRefusal::TooFewCandidates {
            candidates: 149,
            needed: 150
        })
    );
    // Noise of 10 % of the height: the band truncates it to about a uniform +-5 %, whose robust
    // spread (1.4826 x 2.5 %) exceeds 2.5 %.
    let noisy = scene(7, 1.65, 0.1, 4000, 0);
    match fit_road_plane(&noisy, UP_C, &config) {
        Err(RoadPlaneRefusal::Spread { spread, max }) => {
            assert!(spread > max && max == 0.025, "{spread}");
            assert!(spread < 0.05, "{spread}");
        }
        other => panic!("expected Spread, got {other:?}"),
    }
    // 300 road points among 1700 outliers (15 %): under the 30 % inlier ratio.
    let sparse = scene(8, 1.65, 0.005, 300, 1700);
    match fit_road_plane(&sparse, UP_C, &config) {
        Err(RoadPlaneRefusal::WeakSupport {
            support,
            candidates,
        }) => {
            assert_eq!(candidates, 2000);
            assert!((support as f64) < 0.3 * 2000.0, "{support}");
        }
        other => panic!("expected WeakSupport, got {other:?}"),
    }
}

#[test]
fn refusals_name_themselves_with_their_numbers() {
    let cases = [
        (
            RoadPlaneRefusal::TooFewCandidates {
                candidates: 12,
                needed: 150,
            },
            "too_few_candidates",
            vec!["12", "150"],
        ),
        (RoadPlaneRefusal::NoHypothesis, "no_hypothesis", vec![]),
        (
            RoadPlaneRefusal::Tilted {
                tilt_deg: 14.25,
                max_deg: 12.0,
            },
            "tilted",
            vec!["14.25", "12.00"],
        ),
        (
            RoadPlaneRefusal::WeakSupport {
                support: 120,
                candidates: 900,
            },
            "weak_support",
            vec!["120", "900"],
        ),
        (
            RoadPlaneRefusal::Spread {
                spread: 0.0312,
                max: 0.025,
            },
            "spread",
            vec!["0.0312", "0.0250"],
        ),
    ];
    for (refusal, kind, numbers) in cases {
        assert_eq!(refusal.kind(), kind);
        let line = refusal.to_string();
        assert!(!line.contains('\n'), "{line}");
        for n in numbers {
            assert!(line.contains(n), "{line} lacks {n}");
        }
    }
}

#[test]
fn a_sidewalk_does_not_win_over_the_road() {
    let config = RoadPlaneConfig::default();
    let height = 1.5;
    let mut rng = SplitMix64::new(9);
    let r = camera_rotation();
    // 3000 road points (x < 2 heights), 1000 sidewalk points (25 %) 0.15 higher, to the right.
    let points: Vec<[f64; 3]> = (0..4000)
        .map(|k| {
            let z = rng.range(2.0, 20.0) * height;
            let noise = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.003 * height;
            let p = if k < 3000 {
                Vector3::new(rng.range(-4.0, 2.0) * height, height, z)
            } else {
                Vector3::new(rng.range(2.0, 4.0) * height, height - 0.15, z)
            };
            (r * (p + noise)).into()
        })
        .collect();
    let plane = fit_road_plane(&points, UP_C, &config).expect("accepted");
    assert!(
        (plane.height - height).abs() < 0.02 * height,
        "height {}",
        plane.height
    );
    assert!(
        (2900..=3100).contains(&plane.support),
        "support {}",
        plane.support
    );
}

/// A synthetic render of a flat ground under the pitched, rolled camera at `height`: each pixel
/// whose ray goes down gets the closed-form ray-plane intersection (opacity 1, depth = z x
/// opacity); every other pixel opacity 0, depth 0. Columns `x >= 150` are half transparent
/// (opacity 0.5, depth = z x 0.5) and must not become candidates.
fn ground_render(height: f64) -> (ImageF32, ImageF32, Intrinsics) {
    let k = Intrinsics::new(140.0, 140.0, 79.5, 59.5, 160, 120).expect("intrinsics");
    let n = true_normal_c();
    let (w, h) = (k.width as usize, k.height as usize);
    let mut depth = ImageF32::zeros(w, h, 1).expect("depth");
    let mut opacity = ImageF32::zeros(w, h, 1).expect("opacity");
    for y in 0..h {
        for x in 0..w {
            let ray = Vector3::new((x as f64 - k.cx) / k.fx, (y as f64 - k.cy) / k.fy, 1.0);
            let down = n.dot(&ray);
            if down < 0.0 {
                // n . (t ray) = -height, and ray.z = 1 so t is the depth.
                let z = -height / down;
                let a = if x >= 150 { 0.5 } else { 1.0 };
                opacity.set(x, y, 0, a);
                depth.set(x, y, 0, (z * f64::from(a)) as f32);
            }
        }
    }
    (depth, opacity, k)
}

/// The pixel a camera-frame point projects to (rounded).
fn pixel_of(k: &Intrinsics, p: &[f64; 3]) -> (usize, usize) {
    let uv = k.project(&Vector3::from(*p)).expect("in front");
    (uv.x.round() as usize, uv.y.round() as usize)
}

#[test]
fn candidates_from_a_synthetic_render_lie_on_the_ground() {
    let height = 1.65;
    let (depth, opacity, k) = ground_render(height);
    let config = RoadPlaneConfig::default();
    // A non-unit up: normalised inside.
    let up_arg = [0.0, -2.0, 0.0];
    let up = Vector3::new(0.0, -1.0, 0.0);
    let n = true_normal_c();
    let points = road_candidates(&depth, &opacity, None, &k, up_arg, &config).expect("points");
    assert!(
        points.len() <= config.max_points && points.len() > 1000,
        "{} points",
        points.len()
    );
    let sin_min = config.min_below_horizon_deg.to_radians().sin();
    for p in &points {
        let x = Vector3::from(*p);
        assert!(
            (n.dot(&x) + height).abs() < 1e-4 * height,
            "{p:?} off the ground"
        );
        assert!(-x.normalize().dot(&up) >= sin_min - 1e-12, "{p:?} too high");
        let (u, _) = pixel_of(&k, p);
        assert!(u < 150, "{p:?} from a half-transparent pixel");
    }
    let plane = fit_road_plane(&points, up_arg, &config).expect("accepted");
    assert!((plane.height - height).abs() < 1e-3 * height, "{plane:?}");
    assert!(angle_deg(&Vector3::from(plane.normal_c), &n) < 0.01);

    // A small max_points: a coarser grid, still at most that many, still a fair share of them.
    let few = RoadPlaneConfig {
        max_points: 300,
        ..config
    };
    let thinned = road_candidates(&depth, &opacity, None, &k, up_arg, &few).expect("points");
    assert!(
        thinned.len() <= 300 && thinned.len() >= 300 / 8,
        "{}",
        thinned.len()
    );

    // With no thinning (stride 1), a mask zeroing the lower-left quarter removes exactly those
    // pixels' points and keeps every other one.
    let all = RoadPlaneConfig {
        max_points: usize::MAX,
        ..config
    };
    let (w, h) = (k.width as usize, k.height as usize);
    let mut mask = ImageF32::filled(w, h, 1, 1.0).expect("mask");
    for y in h / 2..h {
        for x in 0..w / 2 {
            mask.set(x, y, 0, 0.0);
        }
    }
    let in_quarter = |p: &[f64; 3]| {
        let (u, v) = pixel_of(&k, p);
        u < w / 2 && v >= h / 2
    };
    let unmasked = road_candidates(&depth, &opacity, None, &k, up_arg, &all).expect("points");
    let masked = road_candidates(&depth, &opacity, Some(&mask), &k, up_arg, &all).expect("points");
    let expected: Vec<[f64; 3]> = unmasked
        .iter()
        .copied()
        .filter(|p| !in_quarter(p))
        .collect();
    assert!(expected.len() < unmasked.len(), "the quarter had points");
    assert_eq!(masked, expected);
}

#[test]
fn road_candidates_reject_bad_inputs() {
    let (depth, opacity, k) = ground_render(1.65);
    let config = RoadPlaneConfig::default();
    let small = ImageF32::zeros(80, 60, 1).expect("small");
    let two = ImageF32::zeros(160, 120, 2).expect("two planes");
    let is_invalid = |r: Result<Vec<[f64; 3]>>| matches!(r, Err(Error::InvalidInput { .. }));
    assert!(is_invalid(road_candidates(
        &small, &opacity, None, &k, UP_C, &config
    )));
    assert!(is_invalid(road_candidates(
        &depth, &small, None, &k, UP_C, &config
    )));
    assert!(is_invalid(road_candidates(
        &depth, &two, None, &k, UP_C, &config
    )));
    assert!(is_invalid(road_candidates(
        &depth,
        &opacity,
        Some(&small),
        &k,
        UP_C,
        &config
    )));
    assert!(is_invalid(road_candidates(
        &depth,
        &opacity,
        Some(&two),
        &k,
        UP_C,
        &config
    )));
    for bad in [[0.0; 3], [f64::NAN, -1.0, 0.0]] {
        assert!(is_invalid(road_candidates(
            &depth, &opacity, None, &k, bad, &config
        )));
    }
    let bad_config = RoadPlaneConfig {
        iterations: 0,
        ..config
    };
    assert!(is_invalid(road_candidates(
        &depth,
        &opacity,
        None,
        &k,
        UP_C,
        &bad_config
    )));
}

#[test]
fn same_input_same_result() {
    let config = RoadPlaneConfig::default();
    let points = scene(10, 1.65, 0.01, 2500, 1500);
    let a = fit_road_plane(&points, UP_C, &config);
    let b = fit_road_plane(&points, UP_C, &config);
    assert!(a.is_ok(), "{a:?}");
    assert_eq!(a, b);
    let (depth, opacity, k) = ground_render(2.0);
    let c1 = road_candidates(&depth, &opacity, None, &k, UP_C, &config).expect("points");
    let c2 = road_candidates(&depth, &opacity, None, &k, UP_C, &config).expect("points");
    assert_eq!(c1, c2);
    // Another seed finds the same road (not bit-identically: other hypotheses).
    let other = fit_road_plane(
        &points,
        UP_C,
        &RoadPlaneConfig {
            seed: 12345,
            ..config
        },
    )
    .expect("accepted");
    let a = a.expect("accepted");
    assert!(
        (other.height - a.height).abs() < 1e-3 * a.height,
        "{other:?} vs {a:?}"
    );
}

#[test]
fn config_validation_names_the_field() {
    assert!(RoadPlaneConfig::default().validate().is_ok());
    let d = RoadPlaneConfig::default();
    let cases = [
        (
            RoadPlaneConfig {
                min_below_horizon_deg: -1.0,
                ..d
            },
            "road_plane.min_below_horizon_deg",
        ),
        (
            RoadPlaneConfig {
                min_below_horizon_deg: f64::NAN,
                ..d
            },
            "road_plane.min_below_horizon_deg",
        ),
        (
            RoadPlaneConfig {
                max_tilt_deg: 90.0,
                ..d
            },
            "road_plane.max_tilt_deg",
        ),
        (
            RoadPlaneConfig {
                inlier_band: -0.05,
                ..d
            },
            "road_plane.inlier_band",
        ),
        (
            RoadPlaneConfig {
                inlier_band: 0.0,
                ..d
            },
            "road_plane.inlier_band",
        ),
        (
            RoadPlaneConfig {
                inlier_band: f64::NAN,
                ..d
            },
            "road_plane.inlier_band",
        ),
        (
            RoadPlaneConfig {
                min_support: 2,
                ..d
            },
            "road_plane.min_support",
        ),
        (
            RoadPlaneConfig {
                min_inlier_ratio: 1.5,
                ..d
            },
            "road_plane.min_inlier_ratio",
        ),
        (
            RoadPlaneConfig {
                min_inlier_ratio: f64::NAN,
                ..d
            },
            "road_plane.min_inlier_ratio",
        ),
        (
            RoadPlaneConfig {
                max_spread: 0.0,
                ..d
            },
            "road_plane.max_spread",
        ),
        (
            RoadPlaneConfig { iterations: 0, ..d },
            "road_plane.iterations",
        ),
        (
            RoadPlaneConfig {
                max_points: 100,
                ..d
            },
            "road_plane.max_points",
        ),
        (
            RoadPlaneConfig {
                min_opacity: 0.0,
                ..d
            },
            "road_plane.min_opacity",
        ),
        (
            RoadPlaneConfig {
                min_opacity: 1.5,
                ..d
            },
            "road_plane.min_opacity",
        ),
    ];
    for (config, field) in cases {
        match config.validate() {
            Err(Error::InvalidInput { what, .. }) => assert_eq!(what, field, "{config:?}"),
            other => panic!("{field}: expected InvalidInput, got {other:?}"),
        }
    }
}

#[test]
fn point_candidates_keep_what_is_seen_below_the_horizon_and_unmasked() {
    let k = Intrinsics::new(140.0, 140.0, 79.5, 59.5, 160, 120).expect("intrinsics");
    let config = RoadPlaneConfig::for_track_points();
    let mut points = scene(11, 1.65, 0.003, 400, 0);
    let road = points.len();
    // Not candidates: behind the camera, above the horizon, outside the image, not finite.
    points.push([0.0, 0.5, -3.0]);
    points.push([0.0, -1.0, 10.0]);
    points.push([50.0, 1.0, 5.0]);
    points.push([f64::NAN, 1.0, 5.0]);
    let kept = road_candidates_from_points(&points, None, &k, UP_C, &config).unwrap();
    // Every road point in view and far enough below the horizon, none of the others.
    let sin_min = config.min_below_horizon_deg.to_radians().sin();
    let expected = points[..road]
        .iter()
        .filter(|p| {
            let v = Vector3::from(**p);
            k.project(&v).is_some_and(|uv| {
                uv.x.round() >= 0.0
                    && uv.y.round() >= 0.0
                    && uv.x.round() < 160.0
                    && uv.y.round() < 120.0
            }) && v.y >= sin_min * v.norm()
        })
        .count();
    assert!(expected > 100, "{expected} road points in view");
    assert_eq!(kept.len(), expected);
    let plane = fit_road_plane(&kept, UP_C, &config).unwrap();
    assert!((plane.height / 1.65 - 1.0).abs() < 0.01, "{plane:?}");
    // A mask over the left half removes the points that project there.
    let mut mask = ImageF32::filled(160, 120, 1, 1.0).unwrap();
    for y in 0..120 {
        for x in 0..80 {
            mask.set(x, y, 0, 0.0);
        }
    }
    let masked = road_candidates_from_points(&points, Some(&mask), &k, UP_C, &config).unwrap();
    assert!(masked.iter().all(|p| pixel_of(&k, p).0 >= 80));
    assert!(!masked.is_empty() && masked.len() < kept.len());
    // A mask of another size is refused.
    let small = ImageF32::filled(80, 60, 1, 1.0).unwrap();
    assert!(road_candidates_from_points(&points, Some(&small), &k, UP_C, &config).is_err());
}
