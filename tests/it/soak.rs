//! A short soak run (the CI-sized version of `scripts/soak`): a few hundred frames of the loop
//! route at a tiny size, mapped at the ground-truth poses so that keyframes keep coming whatever
//! tracking does, with a small map budget and a small full-keyframe cap so that both bind early.
//! What it asserts is deterministic: the map never exceeds its budget, the keyframe store holds
//! at most its cap in full and grows by at most the documented bytes per archived keyframe, the
//! session saved mid-run loads and the run goes on, nothing errs.

use opengs_slam::dataset::Sequence;
use opengs_slam::dataset::synthetic::{SyntheticConfig, SyntheticRoute, SyntheticStreet};
use opengs_slam::experiment::{SoakOptions, soak, summarise};
use opengs_slam::system::{CameraSection, SlamConfig};

const FRAMES: usize = 150;
const SAVE_AT: usize = 125;
/// Memory growth is judged from here (the full keyframes reach their cap by frame 30).
const FROM: usize = 60;
const BUDGET: usize = 2500;
const FULL_CAP: usize = 16;

#[test]
fn a_long_run_stays_in_its_map_budget_and_its_documented_keyframe_growth() {
    let street = SyntheticStreet::new(SyntheticConfig {
        width: 96,
        height: 64,
        frames: FRAMES,
        route: SyntheticRoute::Loop,
        ..SyntheticConfig::default()
    })
    .unwrap();
    let cal = street.calibration();
    let mut config =
        SlamConfig::preset("ci", CameraSection::new(cal.intrinsics, cal.distortion)).unwrap();
    config.budget.max_gaussians = BUDGET;
    config.mapping.max_stored_keyframes = FULL_CAP;
    config.validate().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let options = SoakOptions {
        save_and_resume: Some((SAVE_AT, dir.path().join("session"))),
        poses_from_ground_truth: true,
        ..SoakOptions::default()
    };
    let outcome = soak(&street, &config, &options, &mut |_, _| {}).unwrap();
    let summary = summarise(&outcome, FROM, None, 1.0).unwrap();
    assert_eq!((summary.frames, summary.refused), (FRAMES, 0));
    assert!(
        summary.max_gaussians <= BUDGET,
        "the map held {} Gaussians, over its budget of {BUDGET}",
        summary.max_gaussians
    );
    let reached = summary.budget_reached_at.expect("the budget binds");
    assert!(
        reached < FROM,
        "the budget was reached only at frame {reached}"
    );
    for s in &outcome.samples {
        assert!(
            s.gaussians <= BUDGET,
            "frame {}: {} Gaussians",
            s.index,
            s.gaussians
        );
        assert!(
            s.storage.full as usize <= FULL_CAP,
            "frame {}: {} keyframes in full",
            s.index,
            s.storage.full
        );
    }
    let last = outcome.samples.last().unwrap();
    assert!(
        last.storage.archived > 10,
        "{} archived",
        last.storage.archived
    );
    assert_eq!(
        last.storage.full + last.storage.archived,
        last.keyframes,
        "every keyframe is held in full or archived"
    );
    // Once the full keyframes are at their cap, the archive grows by at most the documented
    // bytes per keyframe and the full ones do not grow.
    let growth = summary
        .archive_growth_per_keyframe
        .expect("keyframes after the cut-off");
    assert!(summary.keyframes_after >= 20, "{}", summary.keyframes_after);
    assert!(
        growth > 0.0 && growth <= summary.archived_bytes_per_keyframe_max as f64,
        "the archive grows by {growth:.0} B per keyframe, the documented bound is {} B",
        summary.archived_bytes_per_keyframe_max
    );
    assert!(
        summary.full_bytes_max_after as f64 <= 1.25 * summary.full_bytes_from as f64,
        "the full keyframes grew from {} to {} B at their cap",
        summary.full_bytes_from,
        summary.full_bytes_max_after
    );
    // The loaded session went on mapping: keyframes kept coming, the archive came back.
    assert_eq!(summary.resumed_frames, FRAMES - SAVE_AT);
    let at_save = outcome.samples.iter().find(|s| s.index == SAVE_AT).unwrap();
    assert!(at_save.resumed && at_save.storage.archived > 0);
    assert!(
        last.keyframes > at_save.keyframes,
        "no keyframe after loading"
    );
    // Where the allocator reports its bytes in use (glibc), every frame samples them (they can
    // exceed RSS: mmapped zeroed buffers are counted whole, resident only where written).
    if cfg!(all(target_os = "linux", target_env = "gnu")) {
        for x in &outcome.samples {
            assert!(
                x.heap_bytes.is_some_and(|b| b > 1 << 20),
                "frame {}",
                x.index
            );
        }
        assert!(summary.heap_growth_per_keyframe.is_some());
    }
    let at_least = outcome.samples[SAVE_AT - 1].storage.archived;
    assert!(
        at_save.storage.archived >= at_least,
        "the archive was not restored"
    );
}
