//! The ground truth in the map's frame: a similarity fitted to whole camera poses, so that a test
//! frame can be rendered from the map at its true pose (the rendering score that does not depend
//! on how well the frame was tracked).
//!
//! A render is far more sensitive to the camera's rotation than to a small offset of its centre
//! (a degree moves the image by several pixels, a centimetre barely), so the rotation comes from
//! the orientations and only the scale and the translation from the centres:
//! - `R`: the chordal L2 mean of the relative rotations `R_est,i R_gt,i^T` (their sum projected
//!   onto SO(3), [`So3::from_matrix_unchecked`]);
//! - `s`: the least-squares scale of the centres given `R`,
//!   `sum (e_i - e) . R (g_i - g) / sum |g_i - g|^2` (bars: means);
//! - `t = e - s R g`.
//!
//! Umeyama on the centres alone (what ATE uses) would leave the roll about a straight drive's
//! axis unconstrained, and on a short run takes a bias of the estimated direction of travel into
//! the rotation: on an 18-frame street run that put the true-pose renders 12 degrees off.

use nalgebra::{Matrix3, Vector3};

use crate::error::{Error, Result};
use crate::geometry::umeyama::SimilarityTransform;
use crate::geometry::{Se3, So3};

/// The similarity `est ~ s R gt + t` over matched camera-to-world poses (same length, at least
/// three; module docs). Errors (never NaN) for mismatched or too short inputs, centres that do
/// not spread, or a scale that is not positive.
pub fn align_poses_sim3(gt_t_wc: &[Se3], est_t_wc: &[Se3]) -> Result<SimilarityTransform> {
    if gt_t_wc.len() != est_t_wc.len() {
        return Err(Error::size_mismatch(
            "pose alignment (ground truth vs estimate)",
            gt_t_wc.len(),
            est_t_wc.len(),
        ));
    }
    let n = gt_t_wc.len();
    if n < 3 {
        return Err(Error::invalid(
            "pose alignment",
            format!("{n} poses; at least 3 are needed"),
        ));
    }
    let sum: Matrix3<f64> = gt_t_wc
        .iter()
        .zip(est_t_wc)
        .map(|(g, e)| e.rotation.matrix() * g.rotation.matrix().transpose())
        .sum();
    let rotation = So3::from_matrix_unchecked(&(sum / n as f64));
    let mean = |p: &[Se3]| p.iter().map(|t| t.translation).sum::<Vector3<f64>>() / n as f64;
    let (g_mean, e_mean) = (mean(gt_t_wc), mean(est_t_wc));
    let (mut num, mut den) = (0.0, 0.0);
    for (g, e) in gt_t_wc.iter().zip(est_t_wc) {
        let rg = rotation.act(&(g.translation - g_mean));
        num += (e.translation - e_mean).dot(&rg);
        den += rg.norm_squared();
    }
    let scale = num / den;
    if !(den > 0.0 && scale.is_finite() && scale > 0.0) {
        return Err(Error::Degenerate {
            what: "pose alignment".into(),
            reason: format!(
                "no positive scale from the centres (spread {den:e}, correlation {num:e})"
            ),
        });
    }
    Ok(SimilarityTransform {
        rotation,
        translation: e_mean - rotation.act(&g_mean) * scale,
        scale,
    })
}

/// A ground-truth camera-to-world pose carried into the estimate's frame by `s`: rotation
/// `R R_gt`, centre `s R c_gt + t`.
pub fn pose_in_estimate_frame(s: &SimilarityTransform, gt_t_wc: &Se3) -> Se3 {
    let rotation: So3 = s.rotation * gt_t_wc.rotation;
    Se3::new(rotation, s.transform_point(&gt_t_wc.translation))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector6;

    /// A straight drive (collinear centres) with the camera's yaw wobbling, and its image under
    /// a known similarity: the fit recovers the similarity and maps every true pose onto its
    /// estimate.
    #[test]
    fn a_straight_drive_aligns_with_its_roll_about_the_road() {
        let gt: Vec<Se3> = (0..12)
            .map(|i| {
                let yaw = 0.02 * (i as f64).sin();
                Se3::exp(&Vector6::new(0.0, 0.0, 1.3 * i as f64, 0.0, yaw, 0.0))
            })
            .map(|t| Se3::new(t.rotation, Vector3::new(0.0, 0.0, t.translation.z)))
            .collect();
        let truth = SimilarityTransform {
            rotation: So3::exp(&Vector3::new(0.3, -1.1, 0.7)),
            translation: Vector3::new(4.0, -2.0, 0.5),
            scale: 0.37,
        };
        let est: Vec<Se3> = gt
            .iter()
            .map(|t| pose_in_estimate_frame(&truth, t))
            .collect();
        let fit = align_poses_sim3(&gt, &est).expect("alignment");
        assert!((fit.scale - truth.scale).abs() < 1e-9, "{}", fit.scale);
        assert!((fit.translation - truth.translation).norm() < 1e-8);
        for (g, e) in gt.iter().zip(&est) {
            let mapped = pose_in_estimate_frame(&fit, g);
            let d = mapped.inverse() * *e;
            assert!(d.log().norm() < 1e-8, "{:?}", d.log());
        }
    }

    /// Noisy centres do not tilt the rotation: it comes from the orientations.
    #[test]
    fn the_rotation_follows_the_orientations_not_noisy_centres() {
        let gt: Vec<Se3> = (0..8)
            .map(|i| {
                Se3::new(
                    So3::exp(&Vector3::new(0.0, 0.1 * i as f64, 0.0)),
                    Vector3::new(0.3 * i as f64, 0.0, 2.0 * i as f64),
                )
            })
            .collect();
        let truth = SimilarityTransform {
            rotation: So3::exp(&Vector3::new(-0.4, 0.2, 0.9)),
            translation: Vector3::new(1.0, 2.0, 3.0),
            scale: 2.5,
        };
        let est: Vec<Se3> = gt
            .iter()
            .enumerate()
            .map(|(i, t)| {
                let p = pose_in_estimate_frame(&truth, t);
                let wobble = Vector3::new(0.3, -0.2, 0.1) * if i % 2 == 0 { 1.0 } else { -1.0 };
                Se3::new(p.rotation, p.translation + wobble)
            })
            .collect();
        let fit = align_poses_sim3(&gt, &est).expect("alignment");
        assert!((fit.rotation.inverse() * truth.rotation).angle() < 1e-9);
        assert!(
            (fit.scale - truth.scale).abs() < 0.05 * truth.scale,
            "{}",
            fit.scale
        );
    }

    #[test]
    fn mismatched_or_degenerate_inputs_are_errors() {
        let poses = vec![Se3::identity(); 4];
        assert!(align_poses_sim3(&poses, &poses[..3]).is_err());
        // Coincident centres.
        assert!(align_poses_sim3(&poses, &poses).is_err());
    }
}
