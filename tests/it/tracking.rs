//! The tracker's pointmap-mode PnP prior on real KITTI 06 frames: the geometric front end's
//! points (at its arbitrary `|t| = 1` scale) times the true step length give the next pose, which
//! is checked against the ground truth. The map is empty (there is no KITTI map without mapping),
//! so the refinement has nothing to fit and the frames are reported lost with the prior kept.

use opengs_slam::bench_api::imgproc::{FrameConfig, FramePreparer};
use opengs_slam::bench_api::tracking::{
    FixedScale, PriorMode, PriorSource, Tracker, TrackerConfig, TrackingState,
};
use opengs_slam::dataset::{KittiCamera, Sequence, open_kitti};
use opengs_slam::gaussians::GaussianMap;
use opengs_slam::geometry::Se3;
use opengs_slam::pointmap::{Geometric, GeometricConfig};
use opengs_slam::render::CpuRasterizer;

fn centre(t_cw: &Se3) -> nalgebra::Vector3<f64> {
    t_cw.inverse().translation
}

#[test]
fn pointmap_prior_on_kitti_06_recovers_the_true_pose_given_the_scale() {
    let Some(root) = crate::prereq::shared_path("data/kitti_odometry") else {
        return;
    };
    let seq = open_kitti(&root.join("sequences/06"), KittiCamera::Grey0).expect("open KITTI 06");
    let preparer =
        FramePreparer::new(&seq.intrinsics(), None, &FrameConfig::default()).expect("preparer");
    let mut tracker = Tracker::new(TrackerConfig {
        prior_mode: PriorMode::Pointmap,
        motion_fallback: false,
        ..TrackerConfig::default()
    })
    .expect("tracker");
    let mut source = Geometric::new(GeometricConfig::default()).expect("source");
    let mut raster = CpuRasterizer::new();
    let map = GaussianMap::new();
    let first = seq.frame(0).expect("frame 0");
    let mut prev_truth = first.ground_truth_t_cw.expect("ground truth");
    tracker
        .seed(
            &preparer.prepare(&first.image).expect("prepare"),
            0,
            first.timestamp,
            prev_truth,
        )
        .expect("seed");
    for i in 1..6 {
        let f = seq.frame(i).expect("frame");
        let truth = f.ground_truth_t_cw.expect("ground truth");
        let step = (centre(&truth) - centre(&prev_truth)).norm();
        let out = tracker
            .track(
                &preparer.prepare(&f.image).expect("prepare"),
                i as u64,
                f.timestamp,
                &map,
                &mut raster,
                &mut source,
                Some(&mut FixedScale(step)),
            )
            .expect("track");
        let pnp = out.pnp.as_ref().expect("a PnP prior");
        let et = (centre(&out.prior_t_cw) - centre(&truth)).norm();
        let er = (out.prior_t_cw.rotation * truth.rotation.inverse())
            .angle()
            .to_degrees();
        eprintln!(
            "frame {i}: step {step:.3} m, {} correspondences, {} lifted, {} inliers ({:?}), prior \
             error {:.1} cm ({:.2}% of the step) / {er:.3} deg; front end {:.3} s, pnp {:.4} s",
            out.pointmap.as_ref().map_or(0, |p| p.correspondences.len()),
            out.lifted.as_ref().map_or(0, |l| l.points_w.len()),
            pnp.num_inliers,
            pnp.quality,
            100.0 * et,
            100.0 * et / step,
            out.timings.front_end_s,
            out.timings.pnp_s
        );
        assert_eq!(out.prior_source, PriorSource::PointmapPnp);
        assert_eq!(out.state, TrackingState::Lost);
        assert_eq!(out.t_cw, out.prior_t_cw);
        assert!(pnp.num_inliers >= 100, "{} inliers", pnp.num_inliers);
        // Measured: 0.10-0.15 deg and 0.6-1.0 % of the 1.2 m step on frames 1-5 (every lifted
        // point is an inlier: PnP re-derives the pair's two-view motion, so this checks the
        // lifting, the scale and the frames' conventions, not an independent estimate).
        assert!(er < 0.25, "rotation error {er} deg");
        assert!(et < 0.03 * step, "centre error {et} m for a {step} m step");
        // Chain on the truth so that each frame tests one pair.
        tracker.set_previous_pose(truth).expect("correct");
        prev_truth = truth;
    }
}
