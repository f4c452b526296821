//! Frame lists: replay only some frames of a sequence, re-timestamped uniformly.
//!
//! A frame list (e.g. `../shared/data/kitti_odometry/frame_lists/06_stride1-3_seed1.txt`) picks
//! frames with a varying stride. Replayed, frame `i` of the list gets the timestamp
//! `t_i = i x (median frame interval of the whole sequence)`, starting at 0, so the distance per
//! frame *and* per second varies and a motion model cannot use the time gaps to predict the
//! motion. The original frame index stays in every output ([`FrameInfo::source_index`]), and the
//! ground truth follows the selected frames.
//!
//! # File format
//! One frame index per line (a non-negative integer, an index into the sequence the list is
//! applied to: `0..len`, which for every reader here is the original frame number); `#` starts a
//! comment, blank lines are ignored. Indices must increase strictly; at least one is needed.

use std::path::{Path, PathBuf};

use image::RgbImage;

use super::calibration::Calibration;
use super::sequence::{FrameInfo, Sequence, index_error};
use super::text::{data_lines, expect_fields, read_text};
use crate::error::{Error, Result};
use crate::rng::Pcg32;
use crate::time::Timestamp;

/// A list of frame indices to replay.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameList {
    indices: Vec<usize>,
    /// Where each index came from (file, 1-based line), for errors found when applying.
    origin: Option<(PathBuf, Vec<usize>)>,
}

impl FrameList {
    /// From indices given in code: strictly increasing, at least one.
    pub fn from_indices(indices: Vec<usize>) -> Result<Self> {
        if indices.is_empty() {
            return Err(Error::invalid("frame list", "no frame indices"));
        }
        if let Some(w) = indices.windows(2).find(|w| w[1] <= w[0]) {
            return Err(Error::invalid(
                "frame list",
                format!(
                    "indices must increase strictly, but {} follows {}",
                    w[1], w[0]
                ),
            ));
        }
        Ok(Self {
            indices,
            origin: None,
        })
    }

    /// Reads a frame-list file (format in the module docs).
    pub fn read(path: &Path) -> Result<Self> {
        Self::parse(&read_text(path)?, path)
    }

    /// Parses the content of a frame-list file; `path` names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let mut indices: Vec<usize> = Vec::new();
        let mut lines = Vec::new();
        for line in data_lines(text) {
            expect_fields(path, &line, 1, "one frame index")?;
            let field = line.fields[0];
            let index: usize = field.parse().map_err(|_| {
                Error::parse(
                    path,
                    line.number,
                    format!("frame index '{field}' is not a non-negative integer"),
                )
            })?;
            if let (Some(&prev), Some(&prev_line)) = (indices.last(), lines.last())
                && index <= prev
            {
                return Err(Error::parse(
                    path,
                    line.number,
                    format!(
                        "frame index {index} does not follow {prev} (line {prev_line}); \
                         indices must increase strictly"
                    ),
                ));
            }
            indices.push(index);
            lines.push(line.number);
        }
        if indices.is_empty() {
            return Err(Error::parse(path, 0, "no frame indices in the file"));
        }
        Ok(Self {
            indices,
            origin: Some((path.to_path_buf(), lines)),
        })
    }

    /// A variable-stride replay of a `len`-frame sequence: starts at frame 0, and each next
    /// index is `1 ..= max_step` frames later, drawn uniformly from a PCG32 seeded with `seed`;
    /// stops before passing `len`. Replayed (re-timestamped uniformly, see the module docs), the
    /// distance per frame varies by up to `max_step`x, so neither a motion model nor a step-length
    /// prior can predict it. The same `(len, max_step, seed)` always gives the same list.
    pub fn variable_stride(len: usize, max_step: usize, seed: u64) -> Result<Self> {
        if !(1..=1000).contains(&max_step) {
            return Err(Error::invalid(
                "frame list max_step",
                format!("{max_step} is outside 1..=1000"),
            ));
        }
        if len < 2 {
            return Err(Error::invalid(
                "frame list len",
                format!("{len} frames: a replay needs at least 2"),
            ));
        }
        let mut rng = Pcg32::new(seed);
        let mut indices = vec![0usize];
        loop {
            let next = indices[indices.len() - 1] + 1 + rng.below(max_step as u32) as usize;
            if next >= len {
                break;
            }
            indices.push(next);
        }
        Self::from_indices(indices)
    }

    /// The list in the file format (one index per line after a comment saying what made it).
    pub fn to_text(&self, comment: &str) -> String {
        let mut text = String::new();
        for line in comment.lines() {
            text.push_str("# ");
            text.push_str(line);
            text.push('\n');
        }
        for i in &self.indices {
            text.push_str(&i.to_string());
            text.push('\n');
        }
        text
    }

    /// The frame indices, increasing.
    pub fn indices(&self) -> &[usize] {
        &self.indices
    }

    /// Number of frames listed.
    pub fn len(&self) -> usize {
        self.indices.len()
    }

    /// Always false (a frame list has at least one index); for API symmetry with `len`.
    pub fn is_empty(&self) -> bool {
        self.indices.is_empty()
    }

    /// Replays `sequence` through this list. Errors when an index is past the sequence's end
    /// (naming the list's file and line) or when the sequence has fewer than two frames (no frame
    /// interval to re-timestamp with).
    pub fn apply<S: Sequence>(&self, sequence: S) -> Result<Replay<S>> {
        let len = sequence.len();
        if let Some(pos) = self.indices.iter().position(|&i| i >= len) {
            let index = self.indices[pos];
            let reason = format!(
                "frame index {index} is past the end of {} ({len} frames)",
                sequence.description()
            );
            return Err(match &self.origin {
                Some((path, lines)) => {
                    Error::parse(path, lines.get(pos).copied().unwrap_or(0), reason)
                }
                None => Error::invalid("frame list", reason),
            });
        }
        let interval_ns = median_frame_interval_ns(&sequence)?;
        Ok(Replay {
            inner: sequence,
            indices: self.indices.clone(),
            interval_ns,
        })
    }
}

/// The median of the differences between consecutive timestamps of `sequence`, in ns (for an
/// even number of differences, the mean of the two middle ones, rounded down).
pub fn median_frame_interval_ns<S: Sequence + ?Sized>(sequence: &S) -> Result<i64> {
    let n = sequence.len();
    if n < 2 {
        return Err(Error::degenerate(
            "frame interval",
            format!(
                "{} has {n} frame(s); a median frame interval needs two",
                sequence.description()
            ),
        ));
    }
    let mut previous = sequence.info(0)?.timestamp;
    let mut gaps: Vec<i64> = Vec::with_capacity(n - 1);
    for i in 1..n {
        let t = sequence.info(i)?.timestamp;
        let gap = t.nanos().checked_sub(previous.nanos()).filter(|&g| g > 0);
        let Some(gap) = gap else {
            return Err(Error::invalid(
                "sequence timestamps",
                format!(
                    "{}: frame {i} ({t}) is not after frame {} ({previous})",
                    sequence.description(),
                    i - 1
                ),
            ));
        };
        gaps.push(gap);
        previous = t;
    }
    gaps.sort_unstable();
    let m = gaps.len() / 2;
    Ok(if gaps.len() % 2 == 1 {
        gaps[m]
    } else {
        // Both positive: the midpoint cannot overflow this way.
        gaps[m - 1] + (gaps[m] - gaps[m - 1]) / 2
    })
}

/// A sequence replayed through a [`FrameList`]: frame `i` is frame `indices[i]` of the inner
/// sequence with timestamp `i x interval`.
#[derive(Debug, Clone)]
pub struct Replay<S> {
    inner: S,
    indices: Vec<usize>,
    interval_ns: i64,
}

impl<S: Sequence> Replay<S> {
    /// The uniform frame interval of the replay (the inner sequence's median interval), ns.
    pub fn interval_ns(&self) -> i64 {
        self.interval_ns
    }

    /// The sequence being replayed.
    pub fn inner(&self) -> &S {
        &self.inner
    }

    /// The inner index of replayed frame `index`.
    fn inner_index(&self, index: usize) -> Result<usize> {
        self.indices
            .get(index)
            .copied()
            .ok_or_else(|| index_error(index, self.indices.len(), &self.description()))
    }

    fn replay_time(&self, index: usize) -> Result<Timestamp> {
        i64::try_from(index)
            .ok()
            .and_then(|i| i.checked_mul(self.interval_ns))
            .map(Timestamp::from_nanos)
            .ok_or_else(|| {
                Error::invalid(
                    "frame index",
                    format!("replay time of frame {index} overflows the nanosecond clock"),
                )
            })
    }
}

impl<S: Sequence> Sequence for Replay<S> {
    fn description(&self) -> String {
        format!(
            "{} replayed through a frame list of {} frames",
            self.inner.description(),
            self.indices.len()
        )
    }

    fn len(&self) -> usize {
        self.indices.len()
    }

    fn calibration(&self) -> Calibration {
        self.inner.calibration()
    }

    fn camera_height_m(&self) -> Option<f64> {
        self.inner.camera_height_m()
    }

    fn has_ground_truth(&self) -> bool {
        self.inner.has_ground_truth()
    }

    fn info(&self, index: usize) -> Result<FrameInfo> {
        let inner = self.inner.info(self.inner_index(index)?)?;
        Ok(FrameInfo {
            timestamp: self.replay_time(index)?,
            ..inner
        })
    }

    fn image(&self, index: usize) -> Result<RgbImage> {
        self.inner.image(self.inner_index(index)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Intrinsics, Se3};
    use nalgebra::Vector3;

    /// Steps lie in 1..=max_step, every step length occurs, the list stays inside the sequence,
    /// is reproducible from the seed and round-trips through the file format.
    #[test]
    fn variable_stride_lists_are_seeded_bounded_and_round_trip() {
        let a = FrameList::variable_stride(200, 5, 7).unwrap();
        assert_eq!(a, FrameList::variable_stride(200, 5, 7).unwrap());
        assert_ne!(
            a.indices(),
            FrameList::variable_stride(200, 5, 8).unwrap().indices()
        );
        assert_eq!(a.indices()[0], 0);
        assert!(*a.indices().last().unwrap() < 200);
        let steps: Vec<usize> = a.indices().windows(2).map(|w| w[1] - w[0]).collect();
        for step in 1..=5 {
            assert!(steps.contains(&step), "step {step} never drawn: {steps:?}");
        }
        assert!(steps.iter().all(|s| (1..=5).contains(s)));
        // Mean step near 3 (uniform 1..5): 200 frames give about 66 entries.
        assert!((50..=85).contains(&a.len()), "{} entries", a.len());
        let text = a.to_text("made by a test\nsecond line");
        let back = FrameList::parse(&text, Path::new("x.txt")).unwrap();
        assert_eq!(back.indices(), a.indices());
        assert_eq!(FrameList::variable_stride(10, 1, 0).unwrap().len(), 10);
        assert!(FrameList::variable_stride(1, 3, 0).is_err());
        assert!(FrameList::variable_stride(10, 0, 0).is_err());
    }

    /// An in-memory sequence with given timestamps; frame i has ground truth translated by i.
    #[derive(Debug)]
    struct Fake {
        times: Vec<i64>,
    }

    impl Sequence for Fake {
        fn description(&self) -> String {
            "fake".into()
        }
        fn len(&self) -> usize {
            self.times.len()
        }
        fn calibration(&self) -> Calibration {
            Calibration::pinhole(Intrinsics::new(1.0, 1.0, 0.0, 0.0, 2, 2).unwrap())
        }
        fn has_ground_truth(&self) -> bool {
            true
        }
        fn info(&self, index: usize) -> Result<FrameInfo> {
            let t = *self
                .times
                .get(index)
                .ok_or_else(|| index_error(index, self.len(), "fake"))?;
            Ok(FrameInfo {
                source_index: index + 100,
                timestamp: Timestamp(t),
                ground_truth_t_cw: Some(Se3::new(
                    Default::default(),
                    Vector3::new(index as f64, 0.0, 0.0),
                )),
            })
        }
        fn image(&self, index: usize) -> Result<RgbImage> {
            self.info(index)?;
            Ok(RgbImage::from_pixel(2, 2, image::Rgb([index as u8; 3])))
        }
    }

    #[test]
    fn median_interval() {
        // Gaps 10, 30, 20 -> 20 (odd count).
        assert_eq!(
            median_frame_interval_ns(&Fake {
                times: vec![0, 10, 40, 60]
            })
            .unwrap(),
            20
        );
        // Gaps 10, 30, 20, 11 -> (11 + 20) / 2 rounded down = 15.
        assert_eq!(
            median_frame_interval_ns(&Fake {
                times: vec![0, 10, 40, 60, 71]
            })
            .unwrap(),
            15
        );
        assert!(median_frame_interval_ns(&Fake { times: vec![5] }).is_err());
        assert!(median_frame_interval_ns(&Fake { times: vec![5, 5] }).is_err());
    }

    #[test]
    fn replay_retimestamps_and_keeps_source_indices() {
        let seq = Fake {
            times: vec![3, 13, 23, 40, 43, 53],
        };
        let list = FrameList::parse("# picks\n0\n\n2 # two\n3\n5\n", Path::new("l.txt")).unwrap();
        assert_eq!(list.indices(), &[0, 2, 3, 5]);
        let r = list.apply(&seq).unwrap();
        assert_eq!(r.interval_ns(), 10);
        assert_eq!(r.len(), 4);
        let infos = r.infos().unwrap();
        let times: Vec<i64> = infos.iter().map(|f| f.timestamp.nanos()).collect();
        assert_eq!(times, vec![0, 10, 20, 30]);
        let src: Vec<usize> = infos.iter().map(|f| f.source_index).collect();
        assert_eq!(src, vec![100, 102, 103, 105]);
        let gt_x: Vec<f64> = infos
            .iter()
            .map(|f| f.ground_truth_t_cw.unwrap().translation.x)
            .collect();
        assert_eq!(gt_x, vec![0.0, 2.0, 3.0, 5.0]);
        let f = r.frame(3).unwrap();
        assert_eq!(
            (f.index, f.source_index, f.timestamp),
            (3, 105, Timestamp(30))
        );
        assert_eq!(f.image.get_pixel(0, 0).0, [5, 5, 5]);
        assert!(r.frame(4).is_err());
        // Replays nest: the list indexes the replay, source indices still come from the recording.
        let rr = FrameList::from_indices(vec![1, 3])
            .unwrap()
            .apply(&r)
            .unwrap();
        assert_eq!(rr.info(1).unwrap().source_index, 105);
        assert_eq!(rr.info(1).unwrap().timestamp, Timestamp(10));
    }

    #[test]
    fn bad_lists_name_file_and_line() {
        let p = Path::new("list.txt");
        let cases = [
            ("0\n2\n2\n", 3, "increase strictly"),
            ("0\n5\n\n3\n", 4, "line 2"),
            ("0\n-1\n", 2, "non-negative"),
            ("0\n1.5\n", 2, "non-negative"),
            ("0\n1 2\n", 2, "expected 1 fields"),
            ("# none\n", 0, "no frame indices"),
        ];
        for (text, line, needle) in cases {
            let e = FrameList::parse(text, p).unwrap_err().to_string();
            assert!(e.contains(&format!("list.txt:{line}")), "{text:?}: {e}");
            assert!(e.contains(needle), "{text:?}: {e}");
        }
        let seq = Fake {
            times: vec![0, 1, 2],
        };
        let e = FrameList::parse("0\n\n2\n3\n", p)
            .unwrap()
            .apply(&seq)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("list.txt:4") && e.contains("past the end"),
            "{e}"
        );
        assert!(FrameList::from_indices(vec![]).is_err());
        assert!(FrameList::from_indices(vec![1, 1]).is_err());
        assert!(
            FrameList::from_indices(vec![0, 5])
                .unwrap()
                .apply(&seq)
                .is_err()
        );
        assert!(
            FrameList::from_indices(vec![0])
                .unwrap()
                .apply(Fake { times: vec![0] })
                .is_err()
        );
    }
}
