//! The tracker's handling of bad input (it errors and stays unchanged) and of a failing prior
//! (the motion model takes over only when enabled).

use super::*;

fn ts(ms: i64) -> crate::Timestamp {
    crate::Timestamp::from_nanos(ms * 1_000_000)
}

#[test]
fn bad_input_is_an_error_and_leaves_the_tracker_unchanged() {
    let frame = textured_frame(32, 24);
    let other_size = textured_frame(34, 24);
    let map = GaussianMap::new();
    let mut raster = CpuRasterizer::new();
    let mut source = Scripted(Default::default());
    let config = TrackerConfig {
        prior_mode: PriorMode::MotionOnly,
        ..TrackerConfig::default()
    };
    let mut tracker = Tracker::new(config).expect("tracker");
    // Not seeded.
    assert!(matches!(
        tracker.track(&frame, 1, ts(100), &map, &mut raster, &mut source, None),
        Err(crate::Error::InvalidState(_))
    ));
    let seed = Se3::new(So3::identity(), Vector3::new(0.0, 0.0, 1.0));
    tracker.seed(&frame, 0, ts(100), seed).expect("seed");
    let before = tracker.previous_pose();
    assert!(matches!(
        tracker.track(
            &other_size,
            1,
            ts(200),
            &map,
            &mut raster,
            &mut source,
            None
        ),
        Err(crate::Error::SizeMismatch { .. })
    ));
    for t in [ts(100), ts(50)] {
        assert!(matches!(
            tracker.track(&frame, 1, t, &map, &mut raster, &mut source, None),
            Err(crate::Error::InvalidInput { .. })
        ));
    }
    assert!(
        tracker
            .track(&frame, 0, ts(200), &map, &mut raster, &mut source, None)
            .is_err()
    );
    assert_eq!(tracker.previous_pose(), before);
    // Pointmap mode without (or with a bad) scale.
    let mut pm = Tracker::new(TrackerConfig {
        prior_mode: PriorMode::Pointmap,
        ..TrackerConfig::default()
    })
    .expect("tracker");
    pm.seed(&frame, 0, ts(100), seed).expect("seed");
    assert!(matches!(
        pm.track(&frame, 1, ts(200), &map, &mut raster, &mut source, None),
        Err(crate::Error::InvalidInput { .. })
    ));
    for scale in [0.0, f64::INFINITY, f64::NAN] {
        let mut fixed = FixedScale(scale);
        assert!(matches!(
            pm.track(
                &frame,
                1,
                ts(200),
                &map,
                &mut raster,
                &mut source,
                Some(&mut fixed)
            ),
            Err(crate::Error::InvalidInput { .. })
        ));
    }
    assert_eq!(pm.previous_pose(), Some(seed));
    // Invalid configurations name their field.
    let mut bad = TrackerConfig::default();
    bad.gate.max_rotation_deg = f64::NAN;
    let msg = Tracker::new(bad).expect_err("invalid").to_string();
    assert!(msg.contains("gate.max_rotation_deg"), "{msg}");
    let mut bad = TrackerConfig::default();
    bad.prior.min_opacity = 1.5;
    let msg = Tracker::new(bad).expect_err("invalid").to_string();
    assert!(msg.contains("prior.min_opacity"), "{msg}");
    // A valid frame still tracks after all that (an empty map: the prior is kept, lost).
    let out = tracker
        .track(&frame, 1, ts(200), &map, &mut raster, &mut source, None)
        .expect("track");
    assert_eq!(out.prior_source, PriorSource::ConstantPosition);
    assert_eq!(out.state, TrackingState::Lost);
    assert_eq!(out.t_cw, seed);
    assert_eq!(out.median_depth, None);
}

#[test]
fn a_failed_prior_falls_back_to_the_motion_model_only_when_enabled() {
    let frame = textured_frame(32, 24);
    let map = GaussianMap::new();
    let mut raster = CpuRasterizer::new();
    // No correspondences at all: PnP cannot run.
    let mut source = Scripted(Default::default());
    let p0 = Se3::new(So3::identity(), Vector3::new(0.0, 0.0, 0.0));
    let p1 = Se3::new(So3::identity(), Vector3::new(0.0, 0.0, -0.1));
    for fallback in [true, false] {
        let mut tracker = Tracker::new(TrackerConfig {
            motion_fallback: fallback,
            ..TrackerConfig::default()
        })
        .expect("tracker");
        tracker.seed(&frame, 0, ts(0), p0).expect("seed");
        let out = tracker
            .track(&frame, 1, ts(100), &map, &mut raster, &mut source, None)
            .expect("track");
        // One pose only: no velocity either way.
        assert_eq!(out.prior_source, PriorSource::ConstantPosition);
        assert!(out.pnp.is_none() && out.pnp_failure.is_some());
        // Mapping corrects frame 1's pose; the velocity follows the correction.
        tracker.set_previous_pose(p1).expect("correct");
        let out = tracker
            .track(&frame, 2, ts(150), &map, &mut raster, &mut source, None)
            .expect("track");
        if fallback {
            assert_eq!(out.prior_source, PriorSource::ConstantVelocity);
            // Half the interval: half the step.
            let expected = Vector3::new(0.0, 0.0, -0.15);
            assert!((out.prior_t_cw.translation - expected).norm() < 1e-12);
        } else {
            assert_eq!(out.prior_source, PriorSource::ConstantPosition);
            assert_eq!(out.prior_t_cw, p1);
        }
        tracker.reset();
        assert!(tracker.previous_pose().is_none());
        assert!(tracker.set_previous_pose(p1).is_err());
    }
}
