//! What a drive throws at `opengs run` (`run_sequence`): a frame the system refuses (all black:
//! a tunnel exit, a covered lens) is counted and skipped, never the end of the run; two seconds
//! without frames (a camera that stalls) are bridged by the motion model and reported.

use opengs_slam::Result;
use opengs_slam::Timestamp;
use opengs_slam::dataset::{Calibration, FrameInfo, Sequence};
use opengs_slam::experiment::{RunOptions, compute_metrics, run_sequence};
use opengs_slam::system::SlamConfig;

use crate::system::{camera_of, street};

/// The street with frame `black` all black and the timestamps after frame `gap` shifted by two
/// seconds (frames not delivered).
struct FaultyDrive<S> {
    inner: S,
    black: usize,
    gap: usize,
}

impl<S: Sequence> Sequence for FaultyDrive<S> {
    fn description(&self) -> String {
        format!("{} with faults", self.inner.description())
    }
    fn len(&self) -> usize {
        self.inner.len()
    }
    fn calibration(&self) -> Calibration {
        self.inner.calibration()
    }
    fn has_ground_truth(&self) -> bool {
        self.inner.has_ground_truth()
    }
    fn info(&self, index: usize) -> Result<FrameInfo> {
        let mut info = self.inner.info(index)?;
        if index >= self.gap {
            info.timestamp = Timestamp::from_nanos(info.timestamp.nanos() + 2_000_000_000);
        }
        Ok(info)
    }
    fn image(&self, index: usize) -> Result<image::RgbImage> {
        let mut image = self.inner.image(index)?;
        if index == self.black {
            image.pixels_mut().for_each(|p| p.0 = [0, 0, 0]);
        }
        Ok(image)
    }
}

#[test]
fn a_refused_frame_is_skipped_and_a_gap_is_bridged_and_reported() -> Result<()> {
    let seq = FaultyDrive {
        inner: street(20, 96, 64),
        black: 11,
        gap: 15,
    };
    let mut config = SlamConfig::preset("ci", camera_of(&seq.inner))?;
    config.runtime.async_mapping = false;
    let options = RunOptions {
        test_every: 0,
        ..RunOptions::default()
    };
    let run = run_sequence(&seq, &config, &options, None, &mut |_| {})?;
    assert_eq!(run.refused.len(), 1);
    assert_eq!(run.refused[0].index, 11);
    assert!(
        run.refused[0].reason.contains("black"),
        "{}",
        run.refused[0].reason
    );
    assert_eq!(run.frames.len(), 19, "every other frame was pushed");
    assert!(run.frames.iter().all(|f| f.index != 11));
    assert_eq!(run.status.rejected_frames, 1);
    let gaps = run.status.timestamp_gaps;
    assert_eq!(gaps.count, 1);
    assert!((gaps.longest_s - 2.1).abs() < 1e-6, "{}", gaps.longest_s);
    let after = run.frames.iter().find(|f| f.index == 15).expect("frame 15");
    assert_eq!(gaps.last_frame_id, Some(after.result.frame_id));
    // The frames after the gap are tracked on (the run goes to its end) and metrics.json says
    // both.
    assert_eq!(run.frames.last().map(|f| f.index), Some(19));
    let metrics = compute_metrics(&run, None)?;
    assert_eq!(metrics.refused_frames.count, 1);
    assert_eq!(metrics.timestamp_gaps.count, 1);
    Ok(())
}
