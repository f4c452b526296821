//! Tests of the tracker's saved-session state: reading frame `k-1` back, restoring it, placing
//! the tracker.

use nalgebra::Vector3;

use super::*;
use crate::geometry::So3;

fn pose(x: f64) -> Se3 {
    Se3::new(
        So3::exp(&Vector3::new(0.0, 0.1 * x, 0.0)),
        Vector3::new(x, 0.0, 0.0),
    )
}

#[test]
fn a_restored_previous_frame_reads_back_and_bad_input_changes_nothing() {
    let k = Intrinsics::new(8.0, 8.0, 3.5, 2.5, 8, 6).unwrap();
    let image = ImageF32::filled(8, 6, 3, 0.25).unwrap();
    let mut t = Tracker::new(TrackerConfig::default()).unwrap();
    assert!(t.previous_frame().is_none());
    let e = t.place(pose(0.0)).unwrap_err();
    assert!(matches!(e, Error::InvalidState(_)), "{e}");
    t.restore_previous(
        image.clone(),
        k,
        7,
        Timestamp::from_nanos(200),
        pose(1.0),
        Some((Timestamp::from_nanos(100), pose(0.5))),
    )
    .unwrap();
    let p = t.previous_frame().unwrap();
    assert_eq!(
        (p.id, p.timestamp, p.t_cw),
        (7, Timestamp::from_nanos(200), pose(1.0))
    );
    assert_eq!(p.image.data(), image.data());
    // The motion history carries on: constant velocity from (0.5 at 100) to (1 at 200)
    // predicts `D T_2` with `D = T_2 T_1^-1` at 300.
    let expected = pose(1.0) * pose(0.5).inverse() * pose(1.0);
    let predicted = t
        .motion
        .predict(Timestamp::from_nanos(300))
        .unwrap()
        .unwrap();
    assert_eq!(predicted.kind, MotionKind::ConstantVelocity);
    assert!((predicted.t_cw.translation - expected.translation).norm() < 1e-9);
    assert!((predicted.t_cw.rotation.matrix() - expected.rotation.matrix()).norm() < 1e-9);

    let nan = Se3::new(So3::identity(), Vector3::new(f64::NAN, 0.0, 0.0));
    let small = ImageF32::filled(4, 6, 3, 0.25).unwrap();
    let late = Some((Timestamp::from_nanos(300), pose(0.5)));
    for (img, t_cw, before) in [
        (image.clone(), nan, None),
        (small, pose(2.0), None),
        (image.clone(), pose(2.0), late),
    ] {
        let mut u = t.clone();
        assert!(
            u.restore_previous(img, k, 8, Timestamp::from_nanos(250), t_cw, before)
                .is_err()
        );
    }
    assert!(t.place(nan).is_err());
    assert_eq!(t.previous_pose(), Some(pose(1.0)));

    // A placed tracker forgets the velocity and starts from the placed pose.
    t.place(pose(5.0)).unwrap();
    assert_eq!(t.previous_pose(), Some(pose(5.0)));
    assert!(
        t.motion
            .predict(Timestamp::from_nanos(300))
            .unwrap()
            .is_none()
    );
    assert!(t.placed);
}
