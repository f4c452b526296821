//! The XFeat source on real KITTI 06 frames with the real network (`../shared/models/xfeat.onnx`),
//! against the ground-truth epipolar geometry.

use nalgebra::{Matrix3, Vector2, Vector3};
use opengs_slam::Error;
use opengs_slam::bench_api::geometry::sampson_distance;
use opengs_slam::dataset::{KittiCamera, Sequence, open_kitti};
use opengs_slam::geometry::{Intrinsics, Se3, So3};
use opengs_slam::imgproc::ImageF32;
use opengs_slam::pointmap::xfeat::{XFeat, XFeatConfig, mutual_matches};
use opengs_slam::pointmap::{PointmapFrame, PointmapSource};

fn skew(t: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0)
}

/// The fundamental matrix of the ground-truth motion `T_ba` (`x_b^T F x_a = 0`).
fn fundamental(t_ba: &Se3, k: &Intrinsics) -> Matrix3<f64> {
    let e = skew(&t_ba.translation) * t_ba.rotation.matrix();
    let kinv = k.inverse_k();
    kinv.transpose() * e * kinv
}

struct Kitti {
    frames: Vec<(ImageF32, Se3)>,
    k: Intrinsics,
}

fn kitti(indices: &[usize]) -> Option<Kitti> {
    let root = crate::prereq::shared_path("data/kitti_odometry")?;
    let seq = open_kitti(&root.join("sequences/06"), KittiCamera::Grey0).expect("open KITTI 06");
    let frames = indices
        .iter()
        .map(|&i| {
            let f = seq.frame(i).expect("KITTI frame");
            let grey = ImageF32::from_rgb8(&f.image).to_grey().expect("grey");
            (
                grey,
                f.ground_truth_t_cw.expect("KITTI 06 has ground truth"),
            )
        })
        .collect();
    Some(Kitti {
        frames,
        k: seq.intrinsics(),
    })
}

fn source() -> Option<XFeat> {
    let model = crate::prereq::shared_path("models/xfeat.onnx")?;
    crate::dust3r::onnx_runtime()?;
    Some(XFeat::new(XFeatConfig::new(model)).expect("XFeat source"))
}

#[test]
fn xfeat_mutual_matches_on_consecutive_kitti_frames_fit_the_true_epipolar_geometry() {
    let Some(mut xfeat) = source() else { return };
    let indices = [0, 1, 2, 20, 21, 40, 41];
    let Some(data) = kitti(&indices) else { return };
    let min_cos = xfeat.config().min_cosine_similarity;
    let mut detected = Vec::new();
    for (img, _) in &data.frames {
        let start = std::time::Instant::now();
        detected.push(xfeat.detect(img).expect("detect"));
        println!(
            "XFeat detect: {} keypoints, {:.0} ms",
            detected.last().map_or(0, |k| k.len()),
            start.elapsed().as_secs_f64() * 1e3
        );
    }
    for w in 0..indices.len() - 1 {
        if indices[w + 1] != indices[w] + 1 {
            continue;
        }
        let (ka, kb) = (&detected[w], &detected[w + 1]);
        let t_ba = data.frames[w + 1].1 * data.frames[w].1.inverse();
        let f = fundamental(&t_ba, &data.k);
        let start = std::time::Instant::now();
        let m = mutual_matches(ka, kb, min_cos).expect("matches");
        let ms = start.elapsed().as_secs_f64() * 1e3;
        let within = m
            .iter()
            .filter(|&&(i, j, _)| {
                let pa = Vector2::new(f64::from(ka.positions[i][0]), f64::from(ka.positions[i][1]));
                let pb = Vector2::new(f64::from(kb.positions[j][0]), f64::from(kb.positions[j][1]));
                sampson_distance(&f, &pa, &pb).abs() <= 2.0
            })
            .count();
        let frac = within as f64 / m.len().max(1) as f64;
        println!(
            "KITTI 06 {}->{}: {} / {} keypoints, {} mutual matches, {:.1}% within 2 px (Sampson) \
             of the true epipolar geometry, matching {ms:.0} ms",
            indices[w],
            indices[w + 1],
            ka.len(),
            kb.len(),
            m.len(),
            100.0 * frac
        );
        assert!(m.len() >= 300, "{} mutual matches", m.len());
        assert!(frac >= 0.6, "{:.3} within 2 px", frac);
    }
}

#[test]
fn xfeat_source_tracks_persist_and_the_motion_fits_the_ground_truth() {
    let Some(mut xfeat) = source() else { return };
    let indices = [10, 11, 12, 13];
    let Some(data) = kitti(&indices) else { return };
    let mut previous: Option<Vec<u64>> = None;
    for w in 0..indices.len() - 1 {
        let fa = PointmapFrame {
            id: indices[w] as u64,
            image: &data.frames[w].0,
            intrinsics: data.k,
        };
        let fb = PointmapFrame {
            id: indices[w + 1] as u64,
            image: &data.frames[w + 1].0,
            intrinsics: data.k,
        };
        let start = std::time::Instant::now();
        let out = xfeat.pair(&fa, &fb).expect("pair");
        let ms = start.elapsed().as_secs_f64() * 1e3;
        let t_ba = data.frames[w + 1].1 * data.frames[w].1.inverse();
        let motion = out.relative_motion_ba.expect("a relative motion");
        let dr = motion.rotation_ba.matrix() * t_ba.rotation.matrix().transpose();
        let rot_err = So3::from_matrix(&dr)
            .expect("rotation")
            .angle()
            .to_degrees();
        let t = Vector3::from(motion.translation_dir_ba);
        let t_err = t.angle(&t_ba.translation).to_degrees();
        let with_points = out
            .correspondences
            .iter()
            .filter(|c| c.point_a.is_some())
            .count();
        let ids: Vec<u64> = out
            .correspondences
            .iter()
            .filter_map(|c| c.track_id)
            .collect();
        let persisted = previous
            .as_ref()
            .map(|p| p.iter().filter(|id| ids.contains(id)).count() as f64 / p.len().max(1) as f64);
        println!(
            "XFeat source {}->{}: {} correspondences ({with_points} with points), rotation error \
             {rot_err:.4} deg, translation direction error {t_err:.3} deg, tracks kept from the \
             previous pair {:?}, {ms:.0} ms",
            indices[w],
            indices[w + 1],
            out.correspondences.len(),
            persisted.map(|p| format!("{:.1}%", 100.0 * p))
        );
        assert!(out.correspondences.len() >= 200);
        assert!(rot_err < 0.2, "rotation error {rot_err} deg");
        assert!(t_err < 3.0, "translation direction error {t_err} deg");
        if let Some(p) = persisted {
            assert!(p > 0.35, "only {:.1}% of the tracks persisted", 100.0 * p);
        }
        previous = Some(ids);
    }
}

#[test]
fn xfeat_rejects_missing_and_wrong_models() {
    let dir = tempfile::tempdir().expect("tempdir");
    let missing = dir.path().join("xfeat.onnx");
    assert!(
        matches!(XFeat::new(XFeatConfig::new(&missing)), Err(Error::Io { path, .. }) if path == missing)
    );
    let Some(()) = crate::dust3r::onnx_runtime() else {
        return;
    };
    let Some(models) = crate::dust3r::test_models() else {
        return;
    };
    // A model without XFeat's `input`.
    let err = XFeat::new(XFeatConfig::new(models.path().join("dust3r_single.onnx")))
        .expect_err("not XFeat");
    assert!(
        matches!(&err, Error::InvalidInput { what, reason } if what.contains("`input`") && reason.contains("img1")),
        "{err}"
    );
}
