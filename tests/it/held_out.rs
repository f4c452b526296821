//! Test frames held out from mapping (`RunOptions::test_every`, `Slam::push_held_out_frame`):
//! tracked and scored, never a keyframe; the two protocols are disjoint; the final colour
//! refinement runs on `finish` and is reported.

use opengs_slam::Timestamp;
use opengs_slam::dataset::Sequence;
use opengs_slam::experiment::{RunOptions, compute_metrics, run_sequence, run_stages};
use opengs_slam::imgproc::{ImageView, PixelFormat};
use opengs_slam::system::{Slam, SlamConfig, Stage};
use opengs_slam::{Error, Result};

use crate::system::{camera_of, street};

#[test]
fn held_out_frames_are_tracked_and_scored_but_never_mapped() -> Result<()> {
    let seq = street(18, 96, 64);
    let mut config = SlamConfig::preset("ci", camera_of(&seq))?;
    config.runtime.async_mapping = false;
    let options = RunOptions {
        test_every: 4,
        // Scored at half the camera's size, apart from the mapping resolution (the camera's).
        eval_scale: Some(0.5),
        ..RunOptions::default()
    };
    let run = run_sequence(&seq, &config, &options, None, &mut |_| {})?;
    assert_eq!(run.evaluation_size, (48, 32));
    let worst = run.test.worst.as_ref().expect("test renders");
    assert_eq!((worst.rendered.width(), worst.rendered.height()), (48, 32));
    assert_eq!((worst.observed.width(), worst.observed.height()), (48, 32));
    let held: Vec<usize> = run
        .frames
        .iter()
        .filter(|f| f.held_out)
        .map(|f| f.index)
        .collect();
    eprintln!(
        "held out {held:?}; keyframes {:?}",
        run.keyframes.iter().map(|k| k.frame_id).collect::<Vec<_>>()
    );
    // Every 4th frame once the map exists (the first frames start it and are all mapped).
    assert!(held.len() >= 3, "{held:?}");
    assert!(held.iter().all(|i| i % 4 == 0 && *i > 0));
    assert!(held.windows(2).all(|w| w[1] - w[0] == 4), "{held:?}");
    for f in run.frames.iter().filter(|f| f.held_out) {
        assert!(!f.result.is_keyframe, "frame {} became a keyframe", f.index);
        assert!(f.result.t_wc.translation.iter().all(|v| v.is_finite()));
    }
    for k in &run.keyframes {
        assert!(
            !held.contains(&(k.frame_id as usize)),
            "keyframe {}",
            k.frame_id
        );
    }
    // The two protocols are disjoint: the paper's non-keyframes exclude the test frames.
    let test_indices: Vec<usize> = run.test.tracked_pose.iter().map(|s| s.index).collect();
    assert_eq!(test_indices, held);
    assert!(run.image_scores.iter().all(|s| !held.contains(&s.index)));
    // The street has ground truth and turns: every test frame is also scored at its true pose.
    assert_eq!(run.test.true_pose.len(), held.len());
    let m = compute_metrics(&run, None)?;
    eprintln!(
        "test {:?}; true pose {:?}; non-keyframes {:?}; refinement {:?}",
        m.test, m.test_true_pose, m.non_keyframes, m.final_refinement
    );
    assert_eq!(m.test_every, 4);
    assert_eq!(m.test.frames, held.len());
    assert_eq!(m.non_keyframes.frames, m.frames_scored);
    assert_eq!(m.non_keyframes.psnr_db, m.psnr_db);
    for q in [&m.test, &m.test_true_pose] {
        let psnr = q.psnr_db.expect("scored");
        assert!(psnr.is_finite() && psnr > 10.0, "{psnr}");
        let (worst, best) = (q.worst.expect("worst"), q.best.expect("best"));
        assert!(worst.1 <= psnr && psnr <= best.1);
    }
    assert!(run.test.worst.is_some() && run.test.best.is_some());
    // Tracking is good here: at the true pose the renders score about as well (a rotation of
    // the alignment taken from the centres alone cost 8 dB on this run).
    let gap = m.test_true_pose.psnr_db.unwrap() - m.test.psnr_db.unwrap();
    assert!(
        gap.abs() < 3.0,
        "true pose {gap:+.2} dB against the tracked pose"
    );
    // The `ci` preset refines the map's colours on finish, in its own stage.
    let r = m.final_refinement.expect("refinement ran");
    assert_eq!(r.iterations, config.mapping.final_refinement_iterations);
    assert_eq!(r.keyframes, m.keyframes);
    assert!(r.last_pass_loss < r.first_pass_loss, "{r:?}");
    let stages = run_stages(&run);
    assert!(stages.seconds(Stage::FinalRefinement) > 0.0);
    assert_eq!(
        stages.backward_renders(Stage::FinalRefinement),
        r.iterations as u64
    );
    Ok(())
}

#[test]
fn an_evaluation_scale_outside_0_1_is_refused_before_the_run() -> Result<()> {
    let seq = street(3, 96, 64);
    let config = SlamConfig::preset("ci", camera_of(&seq))?;
    for bad in [0.0, 1.5, f64::NAN] {
        let options = RunOptions {
            eval_scale: Some(bad),
            ..RunOptions::default()
        };
        let mut pushed = 0;
        let e = run_sequence(&seq, &config, &options, None, &mut |_| pushed += 1)
            .expect_err("bad scale");
        assert!(e.to_string().contains("eval_scale"), "{e}");
        assert_eq!(pushed, 0, "the run started");
    }
    Ok(())
}

#[test]
fn a_held_out_frame_before_the_map_exists_is_refused_and_changes_nothing() -> Result<()> {
    let seq = street(3, 96, 64);
    let config = SlamConfig::preset("ci", camera_of(&seq))?;
    let mut slam = Slam::new(config)?;
    let frame = seq.frame(0)?;
    let (w, h) = frame.image.dimensions();
    let view = ImageView::packed(w, h, PixelFormat::Rgb8, frame.image.as_raw());
    let e = slam
        .push_held_out_frame(&view, Timestamp::from_nanos(1), None, None)
        .expect_err("no map yet");
    assert!(matches!(e, Error::InvalidState(_)), "{e}");
    assert!(e.to_string().contains("held-out frame needs a map"), "{e}");
    assert!(slam.trajectory().is_empty());
    // The same frame pushed normally starts the instance as if the refusal never happened.
    slam.push_frame(&view, Timestamp::from_nanos(1), None)?;
    assert_eq!(slam.trajectory().len(), 1);
    Ok(())
}
