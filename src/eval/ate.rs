//! Absolute trajectory error (ATE): the translation error of associated poses after aligning the
//! estimate to the ground truth, as `evo_ape` computes it with its default translation-part
//! relation (`-a` for SE(3), `-as` for Sim(3)).
//!
//! The alignment is Umeyama's on the camera centres of all associated poses, estimate onto
//! ground truth; the error of pair `i` is `|c_gt_i - (s R c_est_i + t)|`, in ground-truth units
//! (metres for metric ground truth).

use nalgebra::Vector3;

use crate::error::Result;
use crate::geometry::umeyama::{SimilarityTransform, align_se3, align_sim3};

use super::association::{Association, MatchedPair, associate};
use super::stats::ErrorStats;
use super::trajectory::Trajectory;

/// How the estimate is aligned to the ground truth before the errors are taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AlignMode {
    /// No alignment (both already in one frame and scale).
    None,
    /// Rigid alignment, scale fixed to 1 (evo `-a`).
    Se3,
    /// Similarity alignment, scale estimated (evo `-as`): the usual choice for monocular SLAM.
    #[default]
    Sim3,
}

/// Options of [`ate`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AteOptions {
    /// How poses are paired (default: timestamps within 0.01 s).
    pub association: Association,
    /// How the estimate is aligned (default: Sim(3)).
    pub align: AlignMode,
}

/// The result of [`ate`].
#[derive(Debug, Clone, PartialEq)]
pub struct AteResult {
    /// Statistics of the per-pair translation errors (`rmse` is "the" ATE).
    pub stats: ErrorStats,
    /// The associated pairs, in estimate order; `errors[k]` belongs to `pairs[k]`.
    pub pairs: Vec<MatchedPair>,
    /// The translation error of each pair after alignment.
    pub errors: Vec<f64>,
    /// The transform applied to the estimate (identity for [`AlignMode::None`]).
    pub alignment: SimilarityTransform,
    /// Number of ground-truth poses read.
    pub gt_poses: usize,
    /// Number of estimated poses read.
    pub est_poses: usize,
}

impl AteResult {
    /// The ATE: RMSE of the translation errors.
    pub fn rmse(&self) -> f64 {
        self.stats.rmse
    }

    /// Number of associated pose pairs.
    pub fn matched(&self) -> usize {
        self.pairs.len()
    }

    /// The alignment's scale (1 unless [`AlignMode::Sim3`]).
    pub fn scale(&self) -> f64 {
        self.alignment.scale
    }
}

/// Associates `est` with `gt`, aligns it, and returns the translation errors and their
/// statistics. Errors when nothing associates or the alignment is degenerate (fewer than 3
/// pairs, collinear camera centres).
pub fn ate(gt: &Trajectory, est: &Trajectory, options: &AteOptions) -> Result<AteResult> {
    let pairs = associate(gt, est, options.association)?;
    let gt_c: Vec<Vector3<f64>> = pairs.iter().map(|p| gt.t_wc()[p.gt].translation).collect();
    let est_c: Vec<Vector3<f64>> = pairs
        .iter()
        .map(|p| est.t_wc()[p.est].translation)
        .collect();
    let (alignment, errors) = ate_of_positions(&gt_c, &est_c, options.align)?;
    let stats = ErrorStats::from_errors(&errors, "absolute trajectory error")?;
    tracing::debug!(
        rmse = stats.rmse,
        matched = pairs.len(),
        scale = alignment.scale,
        "ATE"
    );
    Ok(AteResult {
        stats,
        pairs,
        errors,
        alignment,
        gt_poses: gt.len(),
        est_poses: est.len(),
    })
}

/// The alignment and the per-point errors `|gt_i - A(est_i)|` for already associated camera
/// centres (same length).
pub fn ate_of_positions(
    gt_w: &[Vector3<f64>],
    est_w: &[Vector3<f64>],
    align: AlignMode,
) -> Result<(SimilarityTransform, Vec<f64>)> {
    if gt_w.len() != est_w.len() {
        return Err(crate::Error::size_mismatch(
            "ATE positions (ground truth vs estimate)",
            gt_w.len(),
            est_w.len(),
        ));
    }
    let alignment = match align {
        AlignMode::None => SimilarityTransform::identity(),
        AlignMode::Se3 => align_se3(est_w, gt_w)?,
        AlignMode::Sim3 => align_sim3(est_w, gt_w)?,
    };
    let errors = gt_w
        .iter()
        .zip(est_w)
        .map(|(g, e)| (g - alignment.transform_point(e)).norm())
        .collect();
    Ok((alignment, errors))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Timestamp;
    use crate::geometry::{Se3, So3};

    /// A non-collinear ground truth: a helix.
    fn helix(n: usize) -> Vec<Se3> {
        (0..n)
            .map(|i| {
                let a = i as f64 * 0.3;
                Se3::new(
                    So3::exp(&Vector3::new(0.0, a, 0.0)),
                    Vector3::new(2.0 * a.cos(), 0.1 * i as f64, 2.0 * a.sin()),
                )
            })
            .collect()
    }

    fn timed(poses: Vec<Se3>) -> Trajectory {
        let stamps = (0..poses.len() as i64)
            .map(|i| Timestamp::from_nanos(i * 100_000_000))
            .collect();
        Trajectory::from_t_wc(stamps, poses).unwrap()
    }

    #[test]
    fn sim3_alignment_removes_a_similarity_exactly() {
        let gt = helix(40);
        let s = SimilarityTransform {
            rotation: So3::exp(&Vector3::new(0.4, -1.1, 0.2)),
            translation: Vector3::new(3.0, -1.0, 0.5),
            scale: 0.37,
        };
        let est: Vec<Se3> = gt
            .iter()
            .map(|p| Se3::new(s.rotation * p.rotation, s.transform_point(&p.translation)))
            .collect();
        let r = ate(
            &timed(gt.clone()),
            &timed(est.clone()),
            &AteOptions::default(),
        )
        .unwrap();
        assert_eq!(r.matched(), 40);
        assert!(r.rmse() < 1e-12, "rmse {}", r.rmse());
        assert!((r.scale() - 1.0 / 0.37).abs() < 1e-10);
        // SE(3) cannot undo the scale: the error stays large.
        let opts = AteOptions {
            align: AlignMode::Se3,
            ..Default::default()
        };
        let r = ate(&timed(gt), &timed(est), &opts).unwrap();
        assert_eq!(r.scale(), 1.0);
        assert!(r.rmse() > 0.5);
    }

    #[test]
    fn unaligned_constant_offset_gives_that_offset() {
        // Closed form: est = gt + d for every pose -> every error is |d| with no alignment, and
        // 0 after SE(3) alignment.
        let gt = helix(25);
        let d = Vector3::new(0.3, -0.4, 1.2); // |d| = 1.3
        let est: Vec<Se3> = gt
            .iter()
            .map(|p| Se3::new(p.rotation, p.translation + d))
            .collect();
        let none = AteOptions {
            align: AlignMode::None,
            ..Default::default()
        };
        let r = ate(&timed(gt.clone()), &timed(est.clone()), &none).unwrap();
        assert!((r.rmse() - 1.3).abs() < 1e-12);
        assert!((r.stats.max - 1.3).abs() < 1e-12 && (r.stats.median - 1.3).abs() < 1e-12);
        let se3 = AteOptions {
            align: AlignMode::Se3,
            ..Default::default()
        };
        assert!(ate(&timed(gt), &timed(est), &se3).unwrap().rmse() < 1e-12);
    }

    #[test]
    fn collinear_trajectory_is_an_error_not_nan() {
        let line: Vec<Se3> = (0..10)
            .map(|i| Se3::new(So3::identity(), Vector3::new(i as f64, 0.0, 0.0)))
            .collect();
        let r = ate(&timed(line.clone()), &timed(line), &AteOptions::default());
        assert!(matches!(r, Err(crate::Error::Degenerate { .. })));
    }
}
