//! Association of estimated poses with ground-truth poses: by timestamp, by order, or by
//! source frame index.
//!
//! Timestamp association follows evo's `associate_trajectories` (`--t_max_diff`): the
//! trajectory with fewer poses (the estimate when both have as many) is walked, and each of its
//! poses is matched to the pose of the other trajectory nearest in time (the earliest one on a
//! tie), if that is within the maximum difference. Distances are computed as evo computes them,
//! in `f64` seconds parsed from the decimal timestamps, so that ties and the max-difference
//! boundary are decided bit for bit as evo decides them. evo walks the *shorter* trajectory, not
//! always the estimate, and the direction matters: on TUM fr1/xyz with 0.01 s, walking the 32
//! estimated poses gives evo's 32 pairs, while walking the 3000 ground-truth poses would pair 64
//! of them, several with the same estimated pose.
//!
//! The result is one-to-one: when two walked poses pick the same partner, only the one nearer in
//! time keeps it (the earlier on a tie). evo would keep both, weighting that partner twice; on
//! the reference data no partner is picked twice, so both rules give evo's matches there.

use crate::Timestamp;
use crate::error::{Error, Result};

use super::trajectory::Trajectory;

/// How estimated poses are paired with ground-truth poses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Association {
    /// Nearest timestamp within `max_diff_s` seconds (evo's `--t_max_diff`, default 0.01 s).
    Timestamp {
        /// Largest accepted |t_gt - t_est|, in seconds (inclusive, >= 0).
        max_diff_s: f64,
    },
    /// Pose `i` with pose `i` (evo's behaviour for KITTI files); the lengths must be equal.
    Index,
    /// Poses with the same source frame index (both trajectories must carry frame indices);
    /// estimated frames absent from the ground truth are left out.
    FrameIndex,
}

impl Default for Association {
    fn default() -> Self {
        Association::Timestamp { max_diff_s: 0.01 }
    }
}

/// One associated pair: indices into the ground-truth and the estimated trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct MatchedPair {
    /// Index of the pose in the ground truth.
    pub gt: usize,
    /// Index of the pose in the estimate.
    pub est: usize,
}

/// Pairs the poses of `est` with those of `gt`. The pairs are ordered by estimate index and
/// are one-to-one. Errors when the inputs lack what the mode needs or nothing matches.
pub fn associate(gt: &Trajectory, est: &Trajectory, how: Association) -> Result<Vec<MatchedPair>> {
    let pairs = match how {
        Association::Timestamp { max_diff_s } => by_timestamp(gt, est, max_diff_s)?,
        Association::Index => {
            if gt.len() != est.len() {
                return Err(Error::size_mismatch(
                    "index association (ground-truth vs estimated poses)",
                    gt.len(),
                    est.len(),
                ));
            }
            (0..gt.len())
                .map(|i| MatchedPair { gt: i, est: i })
                .collect()
        }
        Association::FrameIndex => by_frame_index(gt, est)?,
    };
    if pairs.is_empty() {
        return Err(Error::degenerate(
            "trajectory association",
            format!(
                "no estimated pose (of {}) matches a ground-truth pose (of {}) with {how:?}",
                est.len(),
                gt.len()
            ),
        ));
    }
    tracing::debug!(
        matched = pairs.len(),
        gt = gt.len(),
        est = est.len(),
        "associated trajectories"
    );
    Ok(pairs)
}

fn by_timestamp(gt: &Trajectory, est: &Trajectory, max_diff_s: f64) -> Result<Vec<MatchedPair>> {
    if !(max_diff_s.is_finite() && max_diff_s >= 0.0) {
        return Err(Error::invalid(
            "max timestamp difference",
            format!("{max_diff_s} s must be finite and >= 0"),
        ));
    }
    let (Some(gt_t), Some(est_t)) = (gt.timestamps(), est.timestamps()) else {
        return Err(Error::invalid(
            "timestamp association",
            "both trajectories need timestamps (KITTI files have none: associate by index)",
        ));
    };
    // evo walks the shorter trajectory; on equal lengths, the estimate.
    let walk_est = est_t.len() <= gt_t.len();
    let (walked, searched) = if walk_est {
        (est_t, gt_t)
    } else {
        (gt_t, est_t)
    };
    let walked = evo_seconds(walked);
    let searched = evo_seconds(searched);

    // best[j] = (walked index, |dt|) of the walked pose that keeps searched pose j.
    let mut best: Vec<Option<(usize, f64)>> = vec![None; searched.len()];
    for (i, &t) in walked.iter().enumerate() {
        let Some((j, dt)) = nearest(&searched, t) else {
            continue;
        };
        if dt > max_diff_s {
            continue;
        }
        match best[j] {
            Some((_, kept)) if kept <= dt => {}
            _ => best[j] = Some((i, dt)),
        }
    }
    let mut pairs: Vec<MatchedPair> = best
        .iter()
        .enumerate()
        .filter_map(|(j, b)| b.map(|(i, _)| (i, j)))
        .map(|(i, j)| {
            if walk_est {
                MatchedPair { gt: j, est: i }
            } else {
                MatchedPair { gt: i, est: j }
            }
        })
        .collect();
    pairs.sort_by_key(|p| (p.est, p.gt));
    Ok(pairs)
}

/// The timestamps as evo sees them: the `f64` nearest to the decimal seconds (what parsing the
/// file's text gives; `ns as f64 * 1e-9` rounds twice and can differ in the last bit).
///
/// This matters: TUM ground truth has 4 decimals and estimates 6, so an estimate can lie exactly
/// half-way between two ground-truth poses, and evo's choice then follows the rounding of the
/// parsed values (fr2/desk has such a pose, and the choice moves the Sim(3) scale by 2e-6).
fn evo_seconds(stamps: &[Timestamp]) -> Vec<f64> {
    stamps
        .iter()
        .map(|&t| {
            t.to_decimal_seconds()
                .parse::<f64>()
                .unwrap_or_else(|_| t.as_secs_f64())
        })
        .collect()
}

/// The index of the value in `sorted` (non-decreasing) nearest to `t` by the `f64` distance
/// `|s - t|` and that distance, the earliest index on a tie (as numpy's `argmin` over all).
fn nearest(sorted: &[f64], t: f64) -> Option<(usize, f64)> {
    // Rounding is monotone, so |s - t| is non-increasing up to k and non-decreasing from k.
    let k = sorted.partition_point(|&s| s < t);
    let after = sorted.get(k).map(|&s| (k, (s - t).abs()));
    let before = k.checked_sub(1).map(|mut b| {
        let d = (sorted[b] - t).abs();
        while b > 0 && (sorted[b - 1] - t).abs() == d {
            b -= 1;
        }
        (b, d)
    });
    match (before, after) {
        (Some(b), Some(a)) => Some(if a.1 < b.1 { a } else { b }),
        (b, a) => b.or(a),
    }
}

fn by_frame_index(gt: &Trajectory, est: &Trajectory) -> Result<Vec<MatchedPair>> {
    let (Some(gt_idx), Some(est_idx)) = (gt.frame_indices(), est.frame_indices()) else {
        return Err(Error::invalid(
            "frame-index association",
            "both trajectories need frame indices",
        ));
    };
    let mut gt_of_frame = std::collections::HashMap::with_capacity(gt_idx.len());
    for (i, &f) in gt_idx.iter().enumerate() {
        if gt_of_frame.insert(f, i).is_some() {
            return Err(Error::invalid(
                "ground-truth frame indices",
                format!("frame {f} appears twice"),
            ));
        }
    }
    let mut seen = std::collections::HashSet::with_capacity(est_idx.len());
    let mut pairs = Vec::with_capacity(est_idx.len());
    for (e, &f) in est_idx.iter().enumerate() {
        if !seen.insert(f) {
            return Err(Error::invalid(
                "estimated frame indices",
                format!("frame {f} appears twice"),
            ));
        }
        if let Some(&g) = gt_of_frame.get(&f) {
            pairs.push(MatchedPair { gt: g, est: e });
        }
    }
    Ok(pairs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Se3;

    fn timed(ns: &[i64]) -> Trajectory {
        Trajectory::from_t_wc(
            ns.iter().map(|&n| Timestamp::from_nanos(n)).collect(),
            vec![Se3::identity(); ns.len()],
        )
        .unwrap()
    }

    fn pairs(v: &[(usize, usize)]) -> Vec<MatchedPair> {
        v.iter().map(|&(gt, est)| MatchedPair { gt, est }).collect()
    }

    /// 1/256 s in ns: multiples of it are exact in f64 seconds, so the distances below are
    /// exact and ties are real ties.
    const U: i64 = 3_906_250;
    const U_S: f64 = 1.0 / 256.0;

    #[test]
    fn nearest_within_max_diff_inclusive_and_one_to_one() {
        let gt = timed(&[0, 100 * U, 200 * U, 300 * U, 400 * U]);
        // With a limit of 10 U: 110 U is 10 U from 100 U (accepted: inclusive); 189 U is 11 U
        // from 200 U; 250 U is half-way between 200 and 300 U; 310 U + 1 ns is just over 10 U.
        let est = timed(&[110 * U, 189 * U, 250 * U, 310 * U + 1]);
        let within = |units: f64| Association::Timestamp {
            max_diff_s: units * U_S,
        };
        let p = associate(&gt, &est, within(10.0)).unwrap();
        assert_eq!(p, pairs(&[(1, 0)]));
        // With 50 U, 189 U and 250 U (tie -> the earlier, 200 U) both pick 200 U: the nearer
        // (189 U) keeps it; 310 U + 1 ns takes 300 U.
        let p = associate(&gt, &est, within(50.0)).unwrap();
        assert_eq!(p, pairs(&[(1, 0), (2, 1), (3, 3)]));
    }

    #[test]
    fn walks_the_shorter_trajectory() {
        // The ground truth is shorter here, so it is walked: 100 U ties 95 and 105 U (-> the
        // earlier, est 1) and 200 U takes 190 U; 0 and 300 U are never searched for.
        let ten = Association::Timestamp {
            max_diff_s: 10.0 * U_S,
        };
        let gt = timed(&[100 * U, 200 * U]);
        let est = timed(&[0, 95 * U, 105 * U, 190 * U, 300 * U]);
        let p = associate(&gt, &est, ten).unwrap();
        assert_eq!(p, pairs(&[(0, 1), (1, 3)]));
        // Swapping the roles walks the estimate and gives the mirrored pairs.
        let p = associate(&est, &gt, ten).unwrap();
        assert_eq!(p, pairs(&[(1, 0), (3, 1)]));
    }

    #[test]
    fn nearest_prefers_the_earliest_of_equal_distances() {
        let s = [0.0, 100.0, 100.0, 200.0];
        assert_eq!(nearest(&s, 100.0), Some((1, 0.0)));
        assert_eq!(nearest(&s, 120.0), Some((1, 20.0)));
        assert_eq!(nearest(&s, 150.0), Some((1, 50.0)));
        assert_eq!(nearest(&s, 151.0), Some((3, 49.0)));
        assert_eq!(nearest(&s, -5.0), Some((0, 5.0)));
        assert_eq!(nearest(&s, 999.0), Some((3, 799.0)));
        assert_eq!(nearest(&[], 1.0), None);
    }

    #[test]
    fn seconds_are_the_correctly_rounded_decimal() {
        // The fr2/desk case: 1311868226.310950 is 1.65 ms from both 1311868226.3093 and
        // 1311868226.3126 in decimal; parsed as f64 (as evo does) the later one is nearer.
        let t = |ns| Timestamp::from_nanos(ns);
        let secs = evo_seconds(&[t(1_311_868_226_309_300_000), t(1_311_868_226_312_600_000)]);
        assert_eq!(secs[0], "1311868226.3093".parse::<f64>().unwrap());
        assert_eq!(secs[1], "1311868226.3126".parse::<f64>().unwrap());
        let query = evo_seconds(&[t(1_311_868_226_310_950_000)])[0];
        assert_eq!(query, "1311868226.310950".parse::<f64>().unwrap());
        assert_eq!(nearest(&secs, query).map(|n| n.0), Some(1));
        assert_eq!(evo_seconds(&[t(-1_500_000_000)])[0], -1.5);
    }

    #[test]
    fn index_and_frame_index_modes() {
        let a = timed(&[0, 1, 2]);
        let p = associate(&a, &a, Association::Index).unwrap();
        assert_eq!(p, pairs(&[(0, 0), (1, 1), (2, 2)]));
        assert!(matches!(
            associate(&a, &timed(&[0, 1]), Association::Index),
            Err(Error::SizeMismatch { .. })
        ));

        let gt = Trajectory::from_t_wc_untimed(vec![Se3::identity(); 6])
            .with_frame_indices((0..6).collect())
            .unwrap();
        let est = Trajectory::from_t_wc_untimed(vec![Se3::identity(); 4])
            .with_frame_indices(vec![0, 2, 5, 9])
            .unwrap();
        let p = associate(&gt, &est, Association::FrameIndex).unwrap();
        assert_eq!(p, pairs(&[(0, 0), (2, 1), (5, 2)]));
        let dup = Trajectory::from_t_wc_untimed(vec![Se3::identity(); 2])
            .with_frame_indices(vec![3, 3])
            .unwrap();
        assert!(associate(&gt, &dup, Association::FrameIndex).is_err());
        assert!(associate(&gt, &a, Association::FrameIndex).is_err());
    }

    #[test]
    fn errors_for_missing_stamps_bad_limits_and_no_match() {
        let a = timed(&[0, 1]);
        let untimed = Trajectory::from_t_wc_untimed(vec![Se3::identity(); 2]);
        let ts = |s| Association::Timestamp { max_diff_s: s };
        assert!(associate(&a, &untimed, ts(0.01)).is_err());
        assert!(associate(&a, &a, ts(-1.0)).is_err());
        assert!(associate(&a, &a, ts(f64::NAN)).is_err());
        let far = timed(&[10_000_000_000]);
        assert!(matches!(
            associate(&a, &far, ts(0.01)),
            Err(Error::Degenerate { .. })
        ));
    }
}
