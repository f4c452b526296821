//! Where a run's time goes: the stage breakdown of a short inline run adds up to its wall time,
//! every rasterizer call is attributed to exactly one stage, and the status carries the last
//! frame's tracking time and the mapper's state.

use opengs_slam::experiment::{RunOptions, compute_metrics, run_sequence, run_stages};
use opengs_slam::system::{MapperActivity, SlamConfig, Stage};

use crate::system::{camera_of, street};

#[test]
fn stage_times_add_up_to_the_run_and_every_render_has_a_stage() {
    let seq = street(12, 96, 64);
    let mut config = SlamConfig::preset("ci", camera_of(&seq)).unwrap();
    config.runtime.async_mapping = false;
    let run = run_sequence(&seq, &config, &RunOptions::default(), None, &mut |_| {}).unwrap();
    let m = compute_metrics(&run, None).unwrap();
    let stages = run_stages(&run);
    // Inline mapping is never busy when the policy asks: no keyframe is refused for it.
    assert_eq!(m.live.keyframes_refused_mapper_busy, 0);
    assert!(m.live.pace_hz.is_none() && m.live.frames_late.is_none());
    let sum = stages.total_seconds();
    let s = &m.stage_seconds;
    eprintln!(
        "stages over {:.3} s: sum {sum:.3} s; prepare {:.3}, front end {:.3}, prior {:.3}, \
         refine {:.3}, keyframe decision {:.3}, insertion {:.3}, BA {:.3}, densify {:.3}, \
         evaluation {:.3}; renders {:?}; rasterizer {:?}; mapping {:?}",
        m.seconds,
        s.prepare,
        s.front_end,
        s.prior,
        s.refine,
        s.keyframe_decision,
        s.insertion,
        s.bundle_adjustment,
        s.densify_prune,
        s.evaluation,
        m.stage_renders,
        m.rasterizer,
        m.mapping
    );
    // Inline mapping: the stages cover the run but for the bookkeeping between them.
    assert!(
        sum <= m.seconds * 1.001,
        "{sum} s of stages in {} s",
        m.seconds
    );
    assert!(
        (m.seconds - sum) / m.seconds < 0.03,
        "{sum} s of stages in {} s",
        m.seconds
    );
    for stage in [
        Stage::Prepare,
        Stage::FrontEnd,
        Stage::Prior,
        Stage::Refine,
        Stage::KeyframeDecision,
        Stage::Insertion,
        Stage::BundleAdjustment,
        Stage::Evaluation,
    ] {
        assert!(stages.seconds(stage) > 0.0, "{stage:?} took no time");
    }
    // Every call of both rasterizers (tracking, mapping) belongs to exactly one stage.
    let attributed: u64 = Stage::ALL
        .iter()
        .map(|&st| stages.forward_renders(st) + stages.backward_renders(st))
        .sum();
    assert_eq!(Some(attributed), m.rasterizer.renders);
    assert!(stages.backward_renders(Stage::Refine) > 0);
    assert!(stages.backward_renders(Stage::BundleAdjustment) > 0);
    assert_eq!(stages.backward_renders(Stage::KeyframeDecision), 0);
    assert_eq!(stages.forward_renders(Stage::DensifyPrune), 0);
    // One render per scored frame: the non-keyframes, the test frames (at both poses) and the
    // keyframes' fit.
    assert_eq!(
        stages.forward_renders(Stage::Evaluation),
        (m.frames_scored + m.test.frames + m.test_true_pose.frames + m.keyframes_fit.frames) as u64
    );
    assert!(m.keyframes_fit.frames > 0);
    // The BA's own forward renders are part of its stage's.
    assert!(m.mapping.ba_iterations > 0);
    assert!(m.mapping.ba_view_renders > 0);
    assert!(m.mapping.ba_view_renders <= stages.forward_renders(Stage::BundleAdjustment));
    assert_eq!(
        m.mapping.keyframes_mapped,
        u64::from(run.status.keyframes_mapped)
    );
    // The CPU backend measures pairs; the rates follow from them.
    assert_eq!(m.rasterizer.backend, "cpu");
    let pairs = m.rasterizer.forward_pairs.expect("forward pairs");
    assert!(pairs > 0);
    assert!(
        m.rasterizer
            .forward_pairs_per_second
            .is_some_and(|r| r > 0.0)
    );
    assert!(m.rasterizer.backward_pairs.is_some_and(|p| p > 0));
    // Per frame too: each frame's stages are at most its share of the run.
    for f in &run.frames {
        assert!(f.stages.total_seconds() > 0.0, "frame {}", f.index);
        assert!(
            f.stages.total_seconds() * 1e3 >= f.push_ms * 0.99,
            "frame {}",
            f.index
        );
    }
    // The status: the last frame's tracking time and an idle inline mapper.
    assert!(run.status.tracking_ms > 0.0);
    assert_eq!(run.status.mapper, MapperActivity::Idle);
    #[cfg(feature = "cli")]
    {
        let json = serde_json::to_string(&m).unwrap();
        for key in ["stage_seconds", "stage_renders", "rasterizer", "mapping"] {
            assert!(json.contains(&format!("\"{key}\"")), "{key} missing");
        }
    }
}
