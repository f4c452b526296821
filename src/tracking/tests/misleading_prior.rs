//! A weak PnP prior that is wrong: the correspondences put frame `k` a whole step further than it
//! is, too few of them for a good PnP, and the constant-velocity prediction (right) explains
//! none of them. The tracker prefers the weak PnP pose over a prediction it contradicts; once
//! the gate rejects that pose's refinement the prediction must win as the second hypothesis, or
//! the wrong step becomes the motion model's next velocity.

use super::*;
use crate::pointmap::{Correspondence, PairPointmap};
use crate::render::{Camera, RenderOutput};

/// `n` correspondences from pixels of frame `k-1` where the map's render at `t_cw_a` is opaque
/// and locally flat in depth (so that the lift's bilinear sample is the pixel's point), to where
/// those points project at `t_cw_b`.
fn correspondences_to(
    map: &GaussianMap,
    k: &crate::geometry::Intrinsics,
    t_cw_a: &Se3,
    t_cw_b: &Se3,
    n: usize,
) -> Vec<Correspondence> {
    let (w, h) = (k.width as usize, k.height as usize);
    let mut render = RenderOutput::new(w, h).expect("render");
    CpuRasterizer::new()
        .forward(
            map,
            &Camera::new(*t_cw_a, *k),
            &PhotometricConfig::default().render,
            &mut render,
        )
        .expect("forward");
    let z = |x: usize, y: usize| render.depth.get(x, y, 0) / render.opacity.get(x, y, 0);
    let t_wc_a = t_cw_a.inverse();
    let mut out = Vec::new();
    // A grid over the image, usable pixels in row order (the upper rows are sky).
    let cells = 16;
    'grid: for gy in 0..cells {
        for gx in 0..cells {
            let (x, y) = (
                (gx * 2 + 1) * w / (2 * cells),
                (gy * 2 + 1) * h / (2 * cells),
            );
            let flat = (x.saturating_sub(1)..=(x + 1).min(w - 1)).all(|xx| {
                (y.saturating_sub(1)..=(y + 1).min(h - 1)).all(|yy| {
                    render.opacity.get(xx, yy, 0) > 0.96 && (z(xx, yy) / z(x, y) - 1.0).abs() < 0.02
                })
            });
            if !flat {
                continue;
            }
            let depth = f64::from(z(x, y));
            let ray = Vector3::new((x as f64 - k.cx) / k.fx, (y as f64 - k.cy) / k.fy, 1.0);
            let p_w = t_wc_a.transform_point(&(ray * depth));
            let p_b = t_cw_b.transform_point(&p_w);
            let pixel_b = [k.fx * p_b.x / p_b.z + k.cx, k.fy * p_b.y / p_b.z + k.cy];
            if p_b.z <= 0.0 || !(0.0..w as f64).contains(&pixel_b[0]) {
                continue;
            }
            if !(0.0..h as f64).contains(&pixel_b[1]) {
                continue;
            }
            out.push(Correspondence {
                pixel_a: [x as f64, y as f64],
                pixel_b,
                point_a: None,
                confidence: 1.0,
                track_id: None,
            });
            if out.len() == n {
                break 'grid;
            }
        }
    }
    out
}

#[test]
fn a_rejected_weak_pnp_pose_gives_way_to_the_motion_prediction() {
    let (street, scenes) = scenes();
    let scene = scenes
        .iter()
        .find(|s| s.name == "turn")
        .expect("turn scene");
    let k = scene.k;
    eprintln!("{}", describe(street, scene));
    let truth = |i: usize| scaled_t_cw(street, i, scene.median);
    let step = (truth(k).camera_centre() - truth(k - 1).camera_centre()).norm();
    // Frame k as the misleading correspondences have it: a whole step further along the
    // camera's optical axis.
    // The camera's z axis in the world is the third row of R_cw; moving the centre by d moves
    // t_cw by -R_cw d, which along that axis is -|d| e_z.
    let wrong = Se3::new(
        truth(k).rotation,
        truth(k).translation - Vector3::new(0.0, 0.0, step),
    );
    let frame_k = prepare(street, k, 3);
    let k_level0 = *frame_k.intrinsics();
    // 16: above PnP's 12-point minimum, below the 30 inliers of a good prior.
    let scripted = correspondences_to(&scene.map, &k_level0, &truth(k - 1), &wrong, 16);
    assert_eq!(
        scripted.len(),
        16,
        "too few usable pixels in the map's render"
    );

    let run = |motion_fallback: bool| {
        let mut tracker = Tracker::new(TrackerConfig {
            motion_fallback,
            ..TrackerConfig::default()
        })
        .expect("tracker");
        let ts = |i: usize| street.timestamp(i).expect("ts");
        tracker
            .seed(
                &prepare(street, k - 2, 3),
                (k - 2) as u64,
                ts(k - 2),
                truth(k - 2),
            )
            .expect("seed");
        let mut raster = CpuRasterizer::new();
        // Frame k-1 without correspondences, then mapping's correction to its true pose: the
        // motion model's velocity is the true one from k-2 to k-1.
        tracker
            .track(
                &prepare(street, k - 1, 3),
                (k - 1) as u64,
                ts(k - 1),
                &scene.map,
                &mut raster,
                &mut Scripted(PairPointmap::default()),
                None,
            )
            .expect("track k-1");
        tracker.set_previous_pose(truth(k - 1)).expect("correct");
        let mut source = Scripted(PairPointmap {
            correspondences: scripted.clone(),
            ..PairPointmap::default()
        });
        tracker
            .track(
                &frame_k,
                k as u64,
                ts(k),
                &scene.map,
                &mut raster,
                &mut source,
                None,
            )
            .expect("track k")
    };

    let out = run(true);
    let pnp = out.pnp.as_ref().expect("a PnP pose");
    let (pnp_error, _) = errors(&pnp.t_cw, &truth(k));
    let (error, rotation_error) = errors(&out.t_cw, &truth(k));
    eprintln!(
        "step {step:.4}; pnp {:?} with {} inliers, {:.2} steps from the truth; consensus {:?}; \
         second hypothesis {}, {:?} prior, {:?} ({:?}), tracked {:.3} % of the median depth / \
         {rotation_error:.3} deg",
        pnp.quality,
        pnp.num_inliers,
        pnp_error / step,
        out.motion_consensus,
        out.second_hypothesis,
        out.prior_source,
        out.state,
        out.gate.reason,
        100.0 * error
    );
    // The scenario is the ambiguous one: a weak PnP pose near the wrong place, contradicted by
    // the prediction.
    assert_eq!(pnp.quality, crate::tracking::prior::PriorQuality::Weak);
    assert!(
        pnp_error > 0.8 * step,
        "the PnP pose is not the misleading one"
    );
    assert!(out.motion_consensus.is_some_and(|c| !c.agrees));
    assert!(out.second_hypothesis);
    assert_eq!(out.prior_source, PriorSource::ConstantVelocity);
    // Ok, or Weak where the refinement cannot improve on the (right) prediction.
    assert_ne!(out.state, TrackingState::Lost);
    assert!(
        error < 0.2 * step && rotation_error < 0.5,
        "tracked {error} from the truth (step {step})"
    );

    // Without a motion model the weak PnP pose is all there is: the tracker keeps it (the
    // failure the second hypothesis prevents).
    let alone = run(false);
    assert!(!alone.second_hypothesis);
    assert_eq!(alone.prior_source, PriorSource::MapPnp);
    let (alone_error, _) = errors(&alone.t_cw, &truth(k));
    eprintln!(
        "cost at the PnP pose {:.5}, at the prediction {:.5}",
        alone.refine.initial_cost, out.refine.initial_cost
    );
    assert!(
        alone_error > 0.5 * step,
        "without the motion model the tracker ended {alone_error} from the truth (step {step})"
    );
}
