//! Relative pose error (RPE): how wrong the estimated motion between two poses is.
//!
//! For a pair (i, j) of associated poses (camera-to-world), the error is
//! `E = (Tgt_i^-1 Tgt_j)^-1 (Test_i^-1 Test_j)`; its translation norm (ground-truth units,
//! metres for metric ground truth) and its rotation angle (degrees) are reported. Pairs are
//! either consecutive frames (`j = i + k`) or path-length segments: for every start `i`, the
//! first `j` at which the ground-truth path length from `i` reaches the segment length (as the
//! KITTI devkit, but from every frame; our sequences are ~60 m, hence 10, 20 and 40 m segments
//! instead of KITTI's 100-800 m).
//!
//! A monocular estimate's translations are in an arbitrary scale; [`RpeScale`] multiplies the
//! estimated relative translations by a scale (given, or the Sim(3) Umeyama scale of the
//! associated camera centres) first. Rotations are unaffected by a similarity alignment.

use nalgebra::Vector3;

use crate::error::{Error, Result};
use crate::geometry::Se3;
use crate::geometry::umeyama::align_sim3;

use super::association::{Association, associate};
use super::stats::ErrorStats;
use super::trajectory::Trajectory;

/// The segment lengths used for our ~60 m sequences, in metres.
pub const SEGMENT_LENGTHS_M: [f64; 3] = [10.0, 20.0, 40.0];

/// Which pose pairs the RPE is taken over.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RpeDelta {
    /// Pairs `(i, i + k)` of associated poses, `k >= 1` (`Frames(1)`: consecutive frames).
    Frames(usize),
    /// For every start `i`, the first `j` where the ground-truth path length from `i` reaches
    /// this length (> 0, in ground-truth units).
    PathLength(f64),
}

/// The scale applied to the estimate's relative translations before comparing them.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum RpeScale {
    /// Use the estimate as it is (scale 1).
    #[default]
    Unit,
    /// The scale of the Sim(3) Umeyama alignment of the associated camera centres.
    Sim3Aligned,
    /// A given scale (> 0).
    Given(f64),
}

/// Options of [`rpe`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RpeOptions {
    /// How poses are paired between the trajectories.
    pub association: Association,
    /// Which pose pairs within a trajectory are compared.
    pub delta: RpeDelta,
    /// Scale applied to the estimate's relative translations.
    pub scale: RpeScale,
}

/// The error of one pair `(i, j)` (indices into the associated sequence).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RpePair {
    /// Start index.
    pub i: usize,
    /// End index.
    pub j: usize,
    /// Ground-truth path length from `i` to `j`.
    pub gt_path_length: f64,
    /// Translation norm of the error transform.
    pub translation: f64,
    /// Rotation angle of the error transform, degrees.
    pub rotation_deg: f64,
}

/// The result of [`rpe`].
#[derive(Debug, Clone, PartialEq)]
pub struct RpeResult {
    /// Every compared pair.
    pub pairs: Vec<RpePair>,
    /// Statistics of the translation errors (ground-truth units).
    pub translation: ErrorStats,
    /// Statistics of the rotation errors (degrees).
    pub rotation_deg: ErrorStats,
    /// The scale applied to the estimate's relative translations.
    pub scale: f64,
}

/// Associates the trajectories and computes the RPE over the pairs `options.delta` selects.
pub fn rpe(gt: &Trajectory, est: &Trajectory, options: &RpeOptions) -> Result<RpeResult> {
    let matched = associate(gt, est, options.association)?;
    let gt_t_wc: Vec<Se3> = matched.iter().map(|p| gt.t_wc()[p.gt]).collect();
    let est_t_wc: Vec<Se3> = matched.iter().map(|p| est.t_wc()[p.est]).collect();
    let scale = match options.scale {
        RpeScale::Unit => 1.0,
        RpeScale::Given(s) => s,
        RpeScale::Sim3Aligned => {
            let g: Vec<Vector3<f64>> = gt_t_wc.iter().map(|t| t.translation).collect();
            let e: Vec<Vector3<f64>> = est_t_wc.iter().map(|t| t.translation).collect();
            align_sim3(&e, &g)?.scale
        }
    };
    rpe_of_poses(&gt_t_wc, &est_t_wc, options.delta, scale)
}

/// The RPE of already associated poses (`gt_t_wc[k]` with `est_t_wc[k]`), the estimate's
/// relative translations multiplied by `est_scale`.
pub fn rpe_of_poses(
    gt_t_wc: &[Se3],
    est_t_wc: &[Se3],
    delta: RpeDelta,
    est_scale: f64,
) -> Result<RpeResult> {
    if gt_t_wc.len() != est_t_wc.len() {
        return Err(Error::size_mismatch(
            "RPE poses (ground truth vs estimate)",
            gt_t_wc.len(),
            est_t_wc.len(),
        ));
    }
    if !(est_scale.is_finite() && est_scale > 0.0) {
        return Err(Error::invalid(
            "RPE estimate scale",
            format!("{est_scale} must be finite and > 0"),
        ));
    }
    let index_pairs = pose_pairs(gt_t_wc, delta)?;
    let mut path = Vec::with_capacity(gt_t_wc.len());
    cumulative_path_length(gt_t_wc, &mut path);

    let pairs: Vec<RpePair> = index_pairs
        .iter()
        .map(|&(i, j)| {
            let gt_rel = gt_t_wc[i].inverse() * gt_t_wc[j];
            let mut est_rel = est_t_wc[i].inverse() * est_t_wc[j];
            est_rel.translation *= est_scale;
            let e = gt_rel.inverse() * est_rel;
            RpePair {
                i,
                j,
                gt_path_length: path[j] - path[i],
                translation: e.translation.norm(),
                rotation_deg: e.rotation.angle().to_degrees(),
            }
        })
        .collect();
    let what = format!("relative pose error over {delta:?}");
    let t: Vec<f64> = pairs.iter().map(|p| p.translation).collect();
    let r: Vec<f64> = pairs.iter().map(|p| p.rotation_deg).collect();
    Ok(RpeResult {
        translation: ErrorStats::from_errors(&t, &what)?,
        rotation_deg: ErrorStats::from_errors(&r, &what)?,
        pairs,
        scale: est_scale,
    })
}

/// `out[k]` = ground-truth path length from pose 0 to pose k.
fn cumulative_path_length(t_wc: &[Se3], out: &mut Vec<f64>) {
    out.clear();
    let mut acc = 0.0;
    let mut prev: Option<&Se3> = None;
    for pose in t_wc {
        if let Some(p) = prev {
            acc += (pose.translation - p.translation).norm();
        }
        out.push(acc);
        prev = Some(pose);
    }
}

/// The index pairs `(i, j)` selected by `delta`. Errors on an invalid delta or when no pair
/// exists (trajectory shorter than the delta).
fn pose_pairs(gt_t_wc: &[Se3], delta: RpeDelta) -> Result<Vec<(usize, usize)>> {
    let n = gt_t_wc.len();
    let pairs: Vec<(usize, usize)> = match delta {
        RpeDelta::Frames(k) => {
            if k == 0 {
                return Err(Error::invalid("RPE frame delta", "must be >= 1"));
            }
            (0..n.saturating_sub(k)).map(|i| (i, i + k)).collect()
        }
        RpeDelta::PathLength(len) => {
            if !(len.is_finite() && len > 0.0) {
                return Err(Error::invalid(
                    "RPE segment length",
                    format!("{len} must be finite and > 0"),
                ));
            }
            let mut path = Vec::with_capacity(n);
            cumulative_path_length(gt_t_wc, &mut path);
            // The path is non-decreasing, so the end of each segment never moves backwards.
            let mut pairs = Vec::new();
            let mut j = 0;
            for i in 0..n {
                j = j.max(i + 1);
                while j < n && path[j] - path[i] < len {
                    j += 1;
                }
                if j >= n {
                    break;
                }
                pairs.push((i, j));
            }
            pairs
        }
    };
    if pairs.is_empty() {
        let total = gt_t_wc
            .windows(2)
            .map(|w| (w[1].translation - w[0].translation).norm())
            .sum::<f64>();
        return Err(Error::degenerate(
            "relative pose error",
            format!("no pose pair for {delta:?} in {n} poses (path length {total:.3})"),
        ));
    }
    Ok(pairs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Timestamp;
    use crate::geometry::So3;
    use nalgebra::Vector6;

    /// Straight drive along z, 1 m per frame, no rotation.
    fn straight(n: usize) -> Vec<Se3> {
        (0..n)
            .map(|i| Se3::new(So3::identity(), Vector3::new(0.0, 0.0, i as f64)))
            .collect()
    }

    /// Each estimated step is the true step followed by a constant error `delta`:
    /// `Test_{k+1} = Test_k * Tgt_k^-1 Tgt_{k+1} * delta`, so the consecutive-pair error is
    /// exactly `delta` for every pair.
    fn with_per_step_error(gt: &[Se3], delta: Se3) -> Vec<Se3> {
        let mut est = vec![gt[0]];
        for k in 1..gt.len() {
            let step = gt[k - 1].inverse() * gt[k];
            let last = est[k - 1];
            est.push(last * step * delta);
        }
        est
    }

    #[test]
    fn constant_per_step_error_is_recovered_exactly() {
        // A curving ground truth, so that the relative motions are not all alike.
        let gt: Vec<Se3> = (0..30)
            .map(|i| Se3::exp(&Vector6::new(0.0, 0.0, i as f64, 0.0, 0.05 * i as f64, 0.0)))
            .collect();
        let delta = Se3::new(
            So3::exp(&Vector3::new(0.0, 0.0, 2f64.to_radians())),
            Vector3::new(0.03, -0.04, 0.0),
        );
        let est = with_per_step_error(&gt, delta);
        let r = rpe_of_poses(&gt, &est, RpeDelta::Frames(1), 1.0).unwrap();
        assert_eq!(r.pairs.len(), 29);
        for p in &r.pairs {
            assert!((p.translation - 0.05).abs() < 1e-12, "{p:?}");
            assert!((p.rotation_deg - 2.0).abs() < 1e-10, "{p:?}");
        }
        assert!((r.translation.rmse - 0.05).abs() < 1e-12);
        assert!((r.rotation_deg.max - 2.0).abs() < 1e-10);
    }

    #[test]
    fn two_step_pairs_compose_the_per_step_error() {
        // On a straight drive with a pure rotation error about the driving axis (z) of a per
        // step, the 2-frame error is step^-1 delta step delta: both rotations are about z and
        // a z-step commutes with them, so the error is a rotation of 2a with no translation.
        let gt = straight(12);
        let a = 1.5f64.to_radians();
        let delta = Se3::new(So3::exp(&Vector3::new(0.0, 0.0, a)), Vector3::zeros());
        let est = with_per_step_error(&gt, delta);
        let r = rpe_of_poses(&gt, &est, RpeDelta::Frames(2), 1.0).unwrap();
        assert_eq!(r.pairs.len(), 10);
        for p in &r.pairs {
            assert!(p.translation < 1e-12, "{p:?}");
            assert!((p.rotation_deg - 3.0).abs() < 1e-10, "{p:?}");
        }
    }

    #[test]
    fn path_length_segments_and_scale() {
        // 1 m per frame: a 10 m segment from i ends at i + 10; 25 poses give 15 segments.
        let gt = straight(25);
        // A monocular estimate at half scale: a translation error of 5 m per 10 m segment,
        // which the scale 2 removes.
        let est: Vec<Se3> = gt
            .iter()
            .map(|p| Se3::new(p.rotation, p.translation * 0.5))
            .collect();
        let r = rpe_of_poses(&gt, &est, RpeDelta::PathLength(10.0), 1.0).unwrap();
        assert_eq!(r.pairs.len(), 15);
        assert!(r.pairs.iter().all(|p| p.j == p.i + 10));
        assert!(
            r.pairs
                .iter()
                .all(|p| (p.gt_path_length - 10.0).abs() < 1e-12)
        );
        assert!((r.translation.mean - 5.0).abs() < 1e-12);
        let r = rpe_of_poses(&gt, &est, RpeDelta::PathLength(10.0), 2.0).unwrap();
        assert!(r.translation.max < 1e-12);
        // 9.5 m is first reached 10 frames later too.
        let r = rpe_of_poses(&gt, &est, RpeDelta::PathLength(9.5), 1.0).unwrap();
        assert!(r.pairs.iter().all(|p| p.j == p.i + 10));
        // 40 m does not fit in 24 m: an error, not an empty result.
        assert!(rpe_of_poses(&gt, &est, RpeDelta::PathLength(40.0), 1.0).is_err());
    }

    #[test]
    fn sim3_scale_through_the_trajectory_api() {
        let gt_poses: Vec<Se3> = (0..20)
            .map(|i| Se3::exp(&Vector6::new(i as f64, 0.0, 0.0, 0.0, 0.0, 0.1 * i as f64)))
            .collect();
        // The estimate: the ground truth in another frame at scale 0.25 (a similarity).
        let g = Se3::exp(&Vector6::new(1.0, 2.0, 3.0, 0.3, -0.2, 0.7));
        let est_poses: Vec<Se3> = gt_poses
            .iter()
            .map(|p| {
                let q = g * *p;
                Se3::new(q.rotation, q.translation * 0.25)
            })
            .collect();
        let stamps: Vec<Timestamp> = (0..20).map(|i| Timestamp::from_nanos(i * 1000)).collect();
        let gt = Trajectory::from_t_wc(stamps.clone(), gt_poses).unwrap();
        let est = Trajectory::from_t_wc(stamps, est_poses).unwrap();
        let opts = RpeOptions {
            association: Association::Index,
            delta: RpeDelta::Frames(1),
            scale: RpeScale::Sim3Aligned,
        };
        let r = rpe(&gt, &est, &opts).unwrap();
        assert!((r.scale - 4.0).abs() < 1e-10);
        assert!(r.translation.max < 1e-9 && r.rotation_deg.max < 1e-9);
        let unit = rpe(
            &gt,
            &est,
            &RpeOptions {
                scale: RpeScale::Unit,
                ..opts
            },
        )
        .unwrap();
        // Each estimated step is a quarter of the true ~1 m step: errors of ~0.75 m.
        assert!(
            (unit.translation.mean - 0.75).abs() < 0.01,
            "{}",
            unit.translation.mean
        );
    }

    #[test]
    fn invalid_inputs_are_errors() {
        let gt = straight(5);
        assert!(rpe_of_poses(&gt, &gt[..4], RpeDelta::Frames(1), 1.0).is_err());
        assert!(rpe_of_poses(&gt, &gt, RpeDelta::Frames(0), 1.0).is_err());
        assert!(rpe_of_poses(&gt, &gt, RpeDelta::Frames(5), 1.0).is_err());
        assert!(rpe_of_poses(&gt, &gt, RpeDelta::PathLength(-1.0), 1.0).is_err());
        assert!(rpe_of_poses(&gt, &gt, RpeDelta::Frames(1), 0.0).is_err());
        assert!(rpe_of_poses(&gt, &gt, RpeDelta::Frames(1), f64::NAN).is_err());
    }
}
