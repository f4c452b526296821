//! The gauge change through the whole pipeline. That the mapper's state moves exactly is
//! `mapping::mapper::tests` (a mapper scaled by 3.7 maps its next keyframe as before to 3e-4).
//! Here: a change of factor 1 leaves a run bit-identical (the plumbing itself perturbs nothing);
//! a change of 2 moves every pose recorded before it exactly and marks the run metric. (A run
//! does not continue as the unscaled run scaled to better than a few percent: the `ci` street
//! is that sensitive to any perturbation, a factor of 1 + 1e-6 included, as measured.)

use crate::dataset::synthetic::{SyntheticConfig, SyntheticStreet};
use crate::imgproc::{ImageView, PixelFormat};
use crate::system::config::{CameraSection, SlamConfig};
use crate::system::{FrameResult, Slam};

const W: u32 = 160;
const H: u32 = 96;

/// The synthetic street's first `frames` frames through a deterministic `ci` instance; after
/// each frame listed in `gauges`, that gauge factor is forced.
fn run(
    frames: usize,
    gauges: &[(usize, f64)],
    masked: std::ops::Range<usize>,
    height_m: Option<f64>,
) -> (Vec<FrameResult>, Slam) {
    let street = SyntheticStreet::new(SyntheticConfig {
        width: W,
        height: H,
        frames,
        ..SyntheticConfig::default()
    })
    .unwrap();
    let mut config =
        SlamConfig::preset("ci", CameraSection::new(street.intrinsics(), None)).unwrap();
    config.camera.height_m = height_m;
    // The frames in `masked` see a truck: the caller's mask hides the lower half.
    let truck: Vec<u8> = (0..H)
        .flat_map(|y| (0..W).map(move |_| if y < H / 2 { 255 } else { 0 }))
        .collect();
    let mut slam = Slam::new(config).unwrap();
    for i in 0..frames {
        let f = street.render(i).unwrap();
        let view = ImageView::packed(W, H, PixelFormat::Rgb8, f.rgb.as_raw());
        let mask = masked
            .contains(&i)
            .then(|| ImageView::packed(W, H, PixelFormat::Gray8, &truck));
        slam.push_frame(&view, street.timestamp(i).unwrap(), mask.as_ref())
            .unwrap();
        for &(_, s) in gauges.iter().filter(|(at, _)| *at == i) {
            slam.pipeline.force_gauge_change(s);
        }
    }
    slam.finish().unwrap();
    (slam.trajectory().to_vec(), slam)
}

#[test]
fn a_gauge_change_of_one_changes_no_bit() {
    let (a, _) = run(12, &[], 0..0, None);
    let (b, _) = run(12, &[(5, 1.0)], 0..0, None);
    for (ra, rb) in a.iter().zip(&b) {
        assert_eq!(ra.t_wc, rb.t_wc, "frame {}", ra.frame_id);
        assert!(rb.metric && !ra.metric);
    }
}

#[test]
fn a_gauge_change_moves_every_recorded_pose_and_marks_the_run_metric() {
    let at = 6;
    let (a, _) = run(10, &[], 0..0, None);
    let (b, slam) = run(10, &[(at, 2.0)], 0..0, None);
    // Frames up to `at` were computed identically; the change (about the world origin, the
    // first fix) moved their records. Non-keyframes are not revised afterwards.
    for (ra, rb) in a
        .iter()
        .zip(&b)
        .take(at + 1)
        .filter(|(ra, _)| !ra.is_keyframe)
    {
        let d = (rb.t_wc.translation - ra.t_wc.translation * 2.0).norm();
        assert!(d < 1e-12, "frame {}: {d}", ra.frame_id);
        assert_eq!(rb.t_wc.rotation, ra.t_wc.rotation);
    }
    assert!(b.iter().all(|r| r.metric));
    assert!(slam.status().metric);
    // The map moved too: its snapshot is in the new units (the scene's depth about doubles).
    let depth = |s: &Slam| {
        let m = s.map();
        let mut z: Vec<f32> = m
            .means
            .iter()
            .map(|p| p[0].abs() + p[1].abs() + p[2].abs())
            .collect();
        z.sort_by(f32::total_cmp);
        z[z.len() / 2]
    };
    let (_, slam_a) = run(10, &[], 0..0, None);
    let ratio = depth(&slam) / depth(&slam_a);
    assert!((ratio - 2.0).abs() < 0.3, "map extent ratio {ratio}");
}

#[test]
fn a_hidden_road_holds_the_scale_and_says_why() {
    let frames = 16;
    let hidden = 6..16;
    let (_, before) = run(6, &[], 0..0, Some(1.5));
    let (_, slam) = run(frames, &[], hidden.clone(), Some(1.5));
    let s0 = before.status().metric_scale.unwrap();
    let s = slam.status().metric_scale.unwrap();
    eprintln!("before the truck: {s0:?}\nafter: {s:?}");
    // No plane while the road is hidden: every keyframe in the span is refused, for having
    // too few points below the horizon, and the scale does not move.
    assert_eq!(s.planes_accepted, s0.planes_accepted, "{s:?}");
    assert_eq!(s.changes, s0.changes);
    assert_eq!(s.estimate, s0.estimate);
    let refused_in_span = s.planes_refused - s0.planes_refused;
    assert!(
        refused_in_span >= 3,
        "{refused_in_span} refusals while hidden"
    );
    assert!(
        s.refusals
            .iter()
            .any(|(k, n)| k == "too_few_candidates" && *n >= refused_in_span),
        "{:?}",
        s.refusals
    );
}
