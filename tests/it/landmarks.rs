//! The landmark fill of the map prior (`tracking.landmarks`): with it on, frames get PnP points
//! from the mapper's triangulated tracks where the render has no depth, and the run stays within
//! 1.25x of the render-only one; with it off (the default) no point comes from a landmark.
//!
//! Figures (printed; `--nocapture`): ATE with and without, and the landmark points used.

use opengs_slam::experiment::{RunOptions, compute_metrics, run_sequence};
use opengs_slam::system::SlamConfig;

use super::system::{camera_of, street};

#[test]
fn landmarks_fill_the_map_prior_only_when_asked() {
    let seq = street(16, 160, 96);
    let mut figures = Vec::new();
    for landmarks in [false, true] {
        let mut config = SlamConfig::preset("ci", camera_of(&seq)).unwrap();
        assert!(!config.tracking.landmarks, "landmarks are opt-in");
        config.tracking.landmarks = landmarks;
        let run = run_sequence(&seq, &config, &RunOptions::default(), None, &mut |_| {}).unwrap();
        let used: usize = run
            .frames
            .iter()
            .filter_map(|f| f.diagnostics.pnp_from_landmarks)
            .sum();
        let frames_using = run
            .frames
            .iter()
            .filter(|f| f.diagnostics.pnp_from_landmarks.unwrap_or(0) > 0)
            .count();
        let m = compute_metrics(&run, None).unwrap();
        let ate = m.ate_all.unwrap().rmse;
        let cv = m.ate_constant_velocity.unwrap().rmse;
        eprintln!(
            "landmarks {landmarks}: ATE {ate:.3} (constant velocity {cv:.3}), {used} landmark \
             points on {frames_using} frames"
        );
        figures.push((used, frames_using, ate, cv));
    }
    assert_eq!(
        figures[0].0, 0,
        "landmarks off, yet points came from landmarks"
    );
    assert!(
        figures[1].1 >= 3,
        "landmarks on: only {} frames used any",
        figures[1].1
    );
    // At 160x96 neither variant beats constant velocity on this street (README); the bound is
    // against the render-only run (measured: 0.254 m with landmarks, 0.236 m without).
    assert!(
        figures[1].2 < 1.25 * figures[0].2,
        "landmarks on: ATE {:.3} against {:.3} without",
        figures[1].2,
        figures[0].2
    );
}
