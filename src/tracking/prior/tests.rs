use nalgebra::{Vector2, Vector3};

use super::*;
use crate::gaussians::{Gaussian, GaussianMap};
use crate::geometry::So3;
use crate::pointmap::Landmark;
use crate::render::cpu::CpuRasterizer;
use crate::render::{Camera, Rasterizer, RenderOptions};

const W: u32 = 96;
const H: u32 = 64;
/// Wall plane `z = WALL_Z` and a box face `z = BOX_Z` over `|x|, |y| <= BOX_HALF` (frame-a
/// camera coordinates, which are also the world's up to `t_wc_a`).
const WALL_Z: f64 = 8.0;
const BOX_Z: f64 = 5.0;
const BOX_HALF: f64 = 1.0;

fn k() -> Intrinsics {
    Intrinsics::new(80.0, 80.0, 47.5, 31.5, W, H).expect("intrinsics")
}

fn t_wc_a() -> Se3 {
    Se3::new(
        So3::exp(&Vector3::new(0.05, -0.1, 0.02)),
        Vector3::new(1.0, -0.5, 2.0),
    )
}

/// Frame b: 0.4 forward, 0.2 right, 2 degrees of yaw from frame a.
fn t_cw_b() -> Se3 {
    let t_ba = Se3::new(
        So3::exp(&Vector3::new(0.0, 2f64.to_radians(), 0.0)),
        Vector3::new(-0.2, 0.0, -0.4),
    );
    t_ba * t_wc_a().inverse()
}

/// The true first surface along frame a's ray through `uv` (camera-a point).
fn surface_a(uv: &Vector2<f64>) -> Vector3<f64> {
    let k = k();
    let ray = k.unproject(uv, 1.0);
    let on_box = ray * BOX_Z;
    if on_box.x.abs() <= BOX_HALF && on_box.y.abs() <= BOX_HALF {
        on_box
    } else {
        ray * WALL_Z
    }
}

/// Flat isotropic Gaussians on a grid over a rectangle of the plane `z` (camera a).
fn plane(map: &mut GaussianMap, z: f64, half_x: f64, half_y: f64, spacing: f64) {
    let t = t_wc_a();
    let nx = (2.0 * half_x / spacing) as i64;
    let ny = (2.0 * half_y / spacing) as i64;
    let ls = (0.7 * spacing).ln() as f32;
    for j in 0..=ny {
        for i in 0..=nx {
            let p = Vector3::new(
                -half_x + i as f64 * spacing,
                -half_y + j as f64 * spacing,
                z,
            );
            let p_w = t.transform_point(&p);
            map.push(
                Gaussian {
                    mean: [p_w.x as f32, p_w.y as f32, p_w.z as f32],
                    rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
                    log_scale: [ls; 3],
                    opacity_logit: 3.0,
                    color: [0.5; 3],
                },
                0,
            )
            .expect("push");
        }
    }
}

/// The wall (wider than the view) and the box in front of it.
fn known_map() -> GaussianMap {
    let mut map = GaussianMap::new();
    plane(&mut map, BOX_Z, BOX_HALF, BOX_HALF, 0.04);
    plane(&mut map, WALL_Z, 6.0, 4.0, 0.08);
    map
}

fn render_a(map: &GaussianMap) -> RenderOutput {
    CpuRasterizer::new()
        .render(
            map,
            &Camera::new(t_wc_a().inverse(), k()),
            &RenderOptions::default(),
        )
        .expect("render")
}

/// Correspondences on a sub-pixel grid of frame a (inside a 4-pixel border), with their true
/// world points; pixel_b is the exact projection into frame b.
fn scripted() -> (Vec<Correspondence>, Vec<Vector3<f64>>) {
    let (k, t_wc, t_cw_b) = (k(), t_wc_a(), t_cw_b());
    let mut corr = Vec::new();
    let mut truth = Vec::new();
    for j in 0..14 {
        for i in 0..22 {
            let uv = Vector2::new(4.3 + 4.0 * i as f64, 4.6 + 4.0 * j as f64);
            let p_a = surface_a(&uv);
            let p_w = t_wc.transform_point(&p_a);
            let Some(px_b) = k.project(&t_cw_b.transform_point(&p_w)) else {
                continue;
            };
            corr.push(Correspondence {
                pixel_a: [uv.x, uv.y],
                pixel_b: [px_b.x, px_b.y],
                point_a: Some([p_a.x, p_a.y, p_a.z]),
                confidence: 1.0,
                track_id: None,
            });
            truth.push(p_w);
        }
    }
    (corr, truth)
}

fn pose_errors(t: &Se3, truth: &Se3) -> (f64, f64) {
    let d = *t * truth.inverse();
    (
        (t.inverse().translation - truth.inverse().translation).norm(),
        d.rotation.angle().to_degrees(),
    )
}

#[test]
fn map_mode_lifts_the_rendered_depth_and_recovers_the_pose() {
    let map = known_map();
    let render = render_a(&map);
    let (corr, truth) = scripted();
    for sampling in [DepthSampling::Bilinear, DepthSampling::Nearest] {
        let config = PriorConfig {
            sampling,
            ..PriorConfig::default()
        };
        let lifted = lift_from_render(&render, &k(), &t_wc_a(), &corr, &config).expect("lift");
        // The box's outline crosses the grid: some samples straddle it and must be dropped.
        assert!(lifted.rejected_discontinuity > 0, "{lifted:?}");
        assert!(lifted.points_w.len() > corr.len() / 2);
        let mut rel: Vec<f64> = lifted
            .points_w
            .iter()
            .zip(&lifted.correspondence_index)
            .map(|(p, &i)| {
                let d = truth[i] - t_wc_a().translation;
                (p - truth[i]).norm() / d.norm()
            })
            .collect();
        rel.sort_by(f64::total_cmp);
        let (median, max) = (rel[rel.len() / 2], rel[rel.len() - 1]);
        eprintln!(
            "{sampling:?}: {} of {} lifted ({} discontinuity, {} opacity); depth error median \
             {:.4}%, max {:.3}%",
            lifted.points_w.len(),
            corr.len(),
            lifted.rejected_discontinuity,
            lifted.rejected_opacity,
            100.0 * median,
            100.0 * max
        );
        // No accepted point lies between the two surfaces (3 m apart at 5-8 m).
        assert!(max < 0.02, "max relative error {max}");
        assert!(median < 0.002, "median relative error {median}");
        let prior = estimate_prior(&lifted, &k(), &config).expect("prior");
        let (et, er) = pose_errors(&prior.t_cw, &t_cw_b());
        eprintln!(
            "  pose error {et:.5} m / {er:.4} deg, {} inliers of {}, rms {:.3} px",
            prior.num_inliers, prior.num_points, prior.rms_px
        );
        assert_eq!(prior.quality, PriorQuality::Good);
        assert!(et < 0.01 && er < 0.05, "{et} m, {er} deg");
    }
}

#[test]
fn the_motion_model_agrees_only_when_it_explains_as_many_points_as_pnp() {
    // Exact lifted points: the true pose explains all of them.
    let (corr, truth) = scripted();
    let lifted = LiftedPoints {
        points_w: truth.clone(),
        pixels_b: corr.iter().map(|c| Vector2::from(c.pixel_b)).collect(),
        correspondence_index: (0..corr.len()).collect(),
        ..LiftedPoints::default()
    };
    let config = PriorConfig::default();
    let pnp = estimate_prior(&lifted, &k(), &config).expect("prior");
    assert_eq!(pnp.num_inliers, lifted.points_w.len());
    let c_b = t_cw_b().camera_centre();
    let c_a = t_wc_a().translation;
    // A prediction with the right pose, and ones whose step from a is 1.5x / 0.5x the true
    // one (a stride replay's constant-velocity error), same rotation.
    let with_step = |f: f64| {
        let c = c_a + f * (c_b - c_a);
        let r = t_cw_b().rotation;
        Se3::new(r, -(r.act(&c)))
    };
    let exact = motion_consensus(&lifted, &pnp, &k(), &with_step(1.0), &config);
    assert!(exact.agrees, "{exact:?}");
    assert_eq!(exact.explained, lifted.points_w.len());
    for f in [1.5, 0.5] {
        let off = motion_consensus(&lifted, &pnp, &k(), &with_step(f), &config);
        assert!(!off.agrees, "step x{f}: {off:?}");
        // Far points barely move with the step length: a wrong step still explains many of
        // them (233 of 308 at x1.5 here), which is why the default ratio is 1, not a half.
        assert!(off.explained < off.pnp_inliers, "step x{f}: {off:?}");
        // With the ratio at 0 the motion model always wins (the behaviour before).
        let lenient = PriorConfig {
            motion_min_consensus: 0.0,
            ..config
        };
        assert!(motion_consensus(&lifted, &pnp, &k(), &with_step(f), &lenient).agrees);
    }
    // A point behind the predicted camera is not explained.
    assert_eq!(
        count_consistent(&lifted, &k(), &with_step(40.0), config.pnp.threshold_px),
        0
    );
    let bad = PriorConfig {
        motion_min_consensus: 1.5,
        ..config
    };
    assert!(bad.validate().is_err());
}

#[test]
fn map_mode_drops_pixels_the_map_does_not_cover() {
    // Only the box: every wall sample is transparent.
    let mut map = GaussianMap::new();
    plane(&mut map, BOX_Z, BOX_HALF, BOX_HALF, 0.04);
    let render = render_a(&map);
    let (corr, _) = scripted();
    let config = PriorConfig::default();
    let lifted = lift_from_render(&render, &k(), &t_wc_a(), &corr, &config).expect("lift");
    assert!(lifted.rejected_opacity > corr.len() / 2);
    for p in &lifted.points_w {
        let p_a = t_wc_a().inverse().transform_point(p);
        assert!((p_a.z - BOX_Z).abs() < 0.05, "{p_a:?}");
    }
    // An empty map: nothing lifts, and the prior is an error, not a pose.
    let render = render_a(&GaussianMap::new());
    let lifted = lift_from_render(&render, &k(), &t_wc_a(), &corr, &config).expect("lift");
    assert!(lifted.points_w.is_empty());
    assert_eq!(lifted.rejected_opacity, corr.len());
    assert!(matches!(
        estimate_prior(&lifted, &k(), &config),
        Err(Error::Degenerate { .. })
    ));
}

#[test]
fn pointmap_mode_uses_the_supplied_scale() {
    let (mut corr, _) = scripted();
    // The source's points at an arbitrary scale: a third of the truth.
    for c in &mut corr {
        if let Some(p) = &mut c.point_a {
            *p = p.map(|v| v / 3.0);
        }
    }
    corr[0].point_a = None;
    let config = PriorConfig::default();
    let lifted = lift_from_pointmap(&corr, &t_wc_a(), 3.0, &config).expect("lift");
    assert_eq!(lifted.points_w.len(), corr.len() - 1);
    assert_eq!(lifted.rejected_outside, 1);
    let prior = estimate_prior(&lifted, &k(), &config).expect("prior");
    let (et, er) = pose_errors(&prior.t_cw, &t_cw_b());
    assert!(et < 1e-6 && er < 1e-6, "{et} m, {er} deg");
    // The wrong scale gives another pose: the scale is not silently ignored.
    let lifted = lift_from_pointmap(&corr, &t_wc_a(), 1.0, &config).expect("lift");
    let prior = estimate_prior(&lifted, &k(), &config).expect("prior");
    assert!(pose_errors(&prior.t_cw, &t_cw_b()).0 > 0.1);
    assert!(lift_from_pointmap(&corr, &t_wc_a(), 0.0, &config).is_err());
    assert!(lift_from_pointmap(&corr, &t_wc_a(), f64::NAN, &config).is_err());
}

#[test]
fn too_few_points_outliers_and_bad_input() {
    let (corr, _) = scripted();
    let config = PriorConfig::default();
    // Fewer than min_points: an error.
    let few =
        lift_from_pointmap(&corr[..config.min_points - 1], &t_wc_a(), 1.0, &config).expect("lift");
    assert!(matches!(
        estimate_prior(&few, &k(), &config),
        Err(Error::Degenerate { .. })
    ));
    // 70 % outliers: still the pose (to a few mm: some scrambled pixels land within the
    // threshold by chance), but a weak verdict.
    let mut noisy = corr.clone();
    for (i, c) in noisy.iter_mut().enumerate() {
        if i % 10 < 7 {
            c.pixel_b = [(i * 37 % 96) as f64, (i * 53 % 64) as f64];
        }
    }
    let lifted = lift_from_pointmap(&noisy, &t_wc_a(), 1.0, &config).expect("lift");
    let prior = estimate_prior(&lifted, &k(), &config).expect("prior");
    assert_eq!(prior.quality, PriorQuality::Weak);
    assert!(prior.inlier_ratio < 0.5);
    let (et, er) = pose_errors(&prior.t_cw, &t_cw_b());
    assert!(et < 0.02 && er < 0.1, "{et} m, {er} deg");
    // Non-finite pixels, low confidence, a wrong render size, bad settings.
    let mut bad = corr.clone();
    bad[3].pixel_b[0] = f64::NAN;
    assert!(lift_from_pointmap(&bad, &t_wc_a(), 1.0, &config).is_err());
    let mut low = corr.clone();
    low[0].confidence = 0.1;
    let cfg = PriorConfig {
        min_confidence: 0.5,
        ..config
    };
    let lifted = lift_from_pointmap(&low, &t_wc_a(), 1.0, &cfg).expect("lift");
    assert_eq!(lifted.rejected_confidence, 1);
    let small = RenderOutput::new(10, 10).expect("render");
    assert!(matches!(
        lift_from_render(&small, &k(), &t_wc_a(), &corr, &config),
        Err(Error::SizeMismatch { .. })
    ));
    for cfg in [
        PriorConfig {
            min_opacity: 1.0,
            ..config
        },
        PriorConfig {
            max_depth_jump: -0.1,
            ..config
        },
        PriorConfig {
            min_points: 3,
            ..config
        },
    ] {
        assert!(cfg.validate().is_err());
    }
}

/// The landmark fill adds exactly the correspondences the render left out whose tracks have a
/// landmark in front of frame k-1, keeps what was lifted, and a PnP on the union finds frame
/// b's pose (the landmarks are the true surface points).
#[test]
fn landmarks_fill_what_the_render_left_out() {
    let k = k();
    let t_cw_b = t_cw_b();
    let t_wc_a = t_wc_a();
    let mut correspondences = Vec::new();
    let mut landmark_points = Vec::new();
    for j in 0..6 {
        for i in 0..8 {
            let uv = Vector2::new(8.0 + 11.0 * i as f64, 6.0 + 10.0 * j as f64);
            let p_w = t_wc_a.transform_point(&surface_a(&uv));
            let b = k
                .project(&t_cw_b.transform_point(&p_w))
                .expect("in front of b");
            let id = (j * 8 + i) as u64;
            correspondences.push(Correspondence {
                pixel_a: [uv.x, uv.y],
                pixel_b: [b.x, b.y],
                point_a: None,
                confidence: if id == 5 { 0.0 } else { 1.0 },
                track_id: Some(id),
            });
            landmark_points.push((
                id,
                Landmark {
                    point_w: p_w,
                    // Track 11's depth is too poorly determined to be used.
                    relative_depth_sigma: if id == 11 { 0.5 } else { 0.02 },
                },
            ));
        }
    }
    // Track 7's landmark lies behind camera a: a wrong association, never used.
    let behind = t_wc_a.transform_point(&Vector3::new(0.0, 0.0, -3.0));
    landmark_points[7].1.point_w = behind;
    // Track 9 has no landmark.
    landmark_points.remove(9);
    let landmarks = Landmarks::from_points(landmark_points);
    // The render lifted the first ten correspondences (indices 0..10).
    let mut lifted = LiftedPoints::default();
    for (i, c) in correspondences.iter().enumerate().take(10) {
        let uv = Vector2::new(c.pixel_a[0], c.pixel_a[1]);
        lifted.push(i, t_wc_a.transform_point(&surface_a(&uv)), c.pixel_b);
    }
    let config = PriorConfig {
        min_confidence: 0.5,
        ..PriorConfig::default()
    };
    let added = fill_from_landmarks(
        &mut lifted,
        &correspondences,
        &landmarks,
        &t_wc_a.inverse(),
        &config,
    )
    .unwrap();
    // 48 correspondences: 10 lifted; of the other 38 only track 11 (too uncertain) is left out
    // (5, 7 and 9 are below 10).
    assert_eq!(added, 37);
    assert_eq!(lifted.from_landmarks, 37);
    assert_eq!(lifted.points_w.len(), 47);
    let mut indices = lifted.correspondence_index.clone();
    indices.sort_unstable();
    indices.dedup();
    assert_eq!(indices.len(), 47, "a correspondence was lifted twice");
    // Now with nothing lifted by the render: 5 (confidence), 7 (behind), 9 (no landmark) and 11
    // (uncertain) are the ones left out.
    let mut only = LiftedPoints::default();
    let added = fill_from_landmarks(
        &mut only,
        &correspondences,
        &landmarks,
        &t_wc_a.inverse(),
        &config,
    )
    .unwrap();
    assert_eq!(added, 44);
    assert!(
        !only
            .correspondence_index
            .iter()
            .any(|i| [5, 7, 9, 11].contains(i)),
        "{:?}",
        only.correspondence_index
    );
    let prior = estimate_prior(&only, &k, &config).unwrap();
    let d = (prior.t_cw.matrix() - t_cw_b.matrix()).abs().max();
    assert!(d < 1e-6, "PnP on landmarks is off by {d}");
}
