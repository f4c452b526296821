//! The plane-dominated drive (`dataset::PlaneDrive`): a camera translating sideways past one
//! slanted textured plane, no rotation. Two-view geometry on a single plane has the planar
//! ambiguity, so this is where a tracker turns where the truth does not.
//!
//! Figures (printed; `--nocapture`): the heading error (direction of last minus first camera centre,
//! estimated against true, in frame 0's camera frame, no alignment), the rotation drift (angle
//! of the last camera's orientation relative to the first's: the truth has none), and the RMS of
//! the camera centres after the best scale about frame 0 (a stricter fit than Sim(3): no rotation
//! may hide a heading error), for the poses each push returned and for the poses after the
//! bundle adjustment revised them.

use opengs_slam::Timestamp;
use opengs_slam::dataset::{PlaneDrive, PlaneDriveConfig, Sequence};
use opengs_slam::geometry::Se3;
use opengs_slam::imgproc::{ImageView, PixelFormat};
use opengs_slam::system::{FrameState, Slam, SlamConfig};

use super::system::camera_of;

/// What one run of the plane drive measured.
#[derive(Debug, Clone, Copy)]
pub(crate) struct PlaneDriveFigures {
    pub heading_deg: f64,
    pub rotation_drift_deg: f64,
    /// Scale-aligned RMS of the returned poses, m.
    pub rms_returned_m: f64,
    /// Scale-aligned RMS of the revised (final) poses, m.
    pub rms_revised_m: f64,
    pub path_m: f64,
    pub ok: usize,
    pub weak: usize,
}

/// Centres of `t_wc` in frame 0's camera frame.
fn centres_in_first_camera(t_wc: &[Se3]) -> Vec<nalgebra::Vector3<f64>> {
    let t_c0w = t_wc[0].inverse();
    t_wc.iter()
        .map(|t| t_c0w.transform_point(&t.translation))
        .collect()
}

/// RMS of `s e_k - g_k` with the least-squares scale `s` (both anchored at frame 0).
fn scaled_rms(est: &[nalgebra::Vector3<f64>], truth: &[nalgebra::Vector3<f64>]) -> f64 {
    let num: f64 = est.iter().zip(truth).map(|(e, g)| e.dot(g)).sum();
    let den: f64 = est.iter().map(|e| e.norm_squared()).sum();
    let s = if den > 0.0 { num / den } else { 0.0 };
    let sq: f64 = est
        .iter()
        .zip(truth)
        .map(|(e, g)| (s * e - g).norm_squared())
        .sum();
    (sq / est.len() as f64).sqrt()
}

fn heading_deg(est: &[nalgebra::Vector3<f64>], truth: &[nalgebra::Vector3<f64>]) -> f64 {
    let (e, g) = (
        est[est.len() - 1] - est[0],
        truth[truth.len() - 1] - truth[0],
    );
    (e.dot(&g) / (e.norm() * g.norm()).max(1e-12))
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

pub(crate) fn run_plane_drive(preset: &str, drive: PlaneDriveConfig) -> PlaneDriveFigures {
    let seq = PlaneDrive::new(drive).unwrap();
    let config = SlamConfig::preset(preset, camera_of(&seq)).unwrap();
    let mut slam = Slam::new(config).unwrap();
    let mut returned = Vec::new();
    let mut truth = Vec::new();
    let mut stamps: Vec<Timestamp> = Vec::new();
    for i in 0..seq.len() {
        let f = seq.frame(i).unwrap();
        let (w, h) = f.image.dimensions();
        let view = ImageView::packed(w, h, PixelFormat::Rgb8, f.image.as_raw());
        let r = slam.push_frame(&view, f.timestamp, None).unwrap();
        returned.push(r);
        truth.push(f.ground_truth_t_cw.unwrap().inverse());
        stamps.push(f.timestamp);
    }
    slam.finish().unwrap();
    let revised: Vec<_> = slam.trajectory().to_vec();
    assert_eq!(revised.len(), seq.len());
    // Frames pushed before the two-view start come back provisional; the first pose that
    // initialisation fixed counts as returned for them (what a consumer would have next).
    let returned_wc: Vec<Se3> = returned
        .iter()
        .zip(&revised)
        .map(|(r, v)| {
            if r.state == FrameState::Initializing {
                v.t_wc
            } else {
                r.t_wc
            }
        })
        .collect();
    let revised_wc: Vec<Se3> = revised.iter().map(|r| r.t_wc).collect();
    let g = centres_in_first_camera(&truth);
    let e_ret = centres_in_first_camera(&returned_wc);
    let e_rev = centres_in_first_camera(&revised_wc);
    let drift = (revised_wc[0].rotation.inverse() * revised_wc[revised_wc.len() - 1].rotation)
        .angle()
        .to_degrees();
    if std::env::var_os("OGS_PLANE_TRACE").is_some() {
        for (i, (r, v)) in returned_wc.iter().zip(&revised).enumerate() {
            let w = (revised_wc[0].rotation.inverse() * r.rotation)
                .log()
                .map(f64::to_degrees);
            let wr = (revised_wc[0].rotation.inverse() * v.t_wc.rotation)
                .log()
                .map(f64::to_degrees);
            eprintln!(
                "frame {i:2} {:?} kf={} returned c=({:+.3} {:+.3} {:+.3}) rot=({:+.2} {:+.2} {:+.2}) revised rot=({:+.2} {:+.2} {:+.2})",
                v.state,
                v.is_keyframe,
                e_ret[i].x,
                e_ret[i].y,
                e_ret[i].z,
                w.x,
                w.y,
                w.z,
                wr.x,
                wr.y,
                wr.z
            );
        }
    }
    let count = |s: FrameState| revised.iter().filter(|r| r.state == s).count();
    PlaneDriveFigures {
        heading_deg: heading_deg(&e_rev, &g),
        rotation_drift_deg: drift,
        rms_returned_m: scaled_rms(&e_ret, &g),
        rms_revised_m: scaled_rms(&e_rev, &g),
        path_m: (g[g.len() - 1] - g[0]).norm(),
        ok: count(FrameState::Ok),
        weak: count(FrameState::Weak),
    }
}

#[test]
fn plane_drive_keeps_heading_and_revised_poses_do_no_harm() {
    // Two textures: one run costs about 20 s on two cores.
    for seed in [0, 2] {
        let f = run_plane_drive(
            "ci",
            PlaneDriveConfig {
                seed,
                ..PlaneDriveConfig::default()
            },
        );
        eprintln!("plane drive (ci, seed {seed}): {f:?}");
        // Regression bounds at today's level (issue targets: heading within 3 degrees, RMS
        // under 5 % of the path, revised poses no worse than the returned ones).
        assert!(
            f.ok >= 25,
            "seed {seed}: {} frames ok, {} weak",
            f.ok,
            f.weak
        );
        assert!(
            f.heading_deg < 6.0,
            "seed {seed}: heading {:.2} deg",
            f.heading_deg
        );
        assert!(
            f.rotation_drift_deg < 6.0,
            "seed {seed}: rotation drift {:.2} deg",
            f.rotation_drift_deg
        );
        assert!(
            f.rms_revised_m < 0.06 * f.path_m,
            "seed {seed}: RMS {:.3} m over a {:.1} m path",
            f.rms_revised_m,
            f.path_m
        );
        assert!(
            f.rms_revised_m <= 1.05 * f.rms_returned_m,
            "seed {seed}: the bundle adjustment made the poses worse ({:.3} -> {:.3} m)",
            f.rms_returned_m,
            f.rms_revised_m
        );
    }
}
