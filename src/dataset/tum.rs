//! TUM RGB-D reader (colour images only; depth is not used by an RGB-only SLAM).
//!
//! Layout: a sequence folder holding
//! - `rgb.txt`: `timestamp filename` per line (seconds; file relative to the folder; `#` comments),
//! - `groundtruth.txt` (optional): `timestamp tx ty tz qx qy qz qw` per line, the camera-to-world
//!   pose (`T_wc`, Hamilton quaternion in x y z w order), converted here to `T_cw`,
//! - `intrinsics.txt` (see [`super::calibration`]), required unless the folder name contains
//!   `freiburg1`, `freiburg2` or `freiburg3`, whose published calibrations are then used. An
//!   `intrinsics.txt` present in the folder always wins over the built-in values.
//!
//! Each image gets the ground-truth sample nearest in time if it lies within
//! [`TumOptions::max_time_diff_s`] (no interpolation); images without one keep no pose but stay in
//! the sequence, so frame indices are the line order of `rgb.txt`.

use std::path::Path;

use super::calibration::{Calibration, INTRINSICS_FILE};
use super::sequence::{FileFrame, FileSequence};
use super::text::{data_lines, expect_fields, parse_f64, read_text};
use super::times::{check_after, parse_timestamp};
use crate::error::{Error, Result};
use crate::geometry::{Intrinsics, RadialTangential, Se3, So3};
use crate::time::Timestamp;

/// Default maximum |image time - ground-truth time| for association, seconds (as TUM's
/// `associate.py` and evo's `--t_max_diff` default).
pub const TUM_DEFAULT_MAX_TIME_DIFF_S: f64 = 0.02;

/// Options of [`open_tum`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TumOptions {
    /// Maximum time difference for image / ground-truth association, seconds (>= 0).
    pub max_time_diff_s: f64,
}

impl Default for TumOptions {
    fn default() -> Self {
        Self {
            max_time_diff_s: TUM_DEFAULT_MAX_TIME_DIFF_S,
        }
    }
}

/// The published calibration of the TUM RGB-D colour camera whose name (`freiburg1`, `freiburg2`,
/// `freiburg3`) appears in `sequence_name`, at 640x480. freiburg3 images are already undistorted
/// (no coefficients); freiburg1/2 come with their `k1 k2 p1 p2 k3`.
pub fn tum_default_calibration(sequence_name: &str) -> Option<Calibration> {
    let (k, d): ([f64; 4], Option<[f64; 5]>) = if sequence_name.contains("freiburg1") {
        (
            [517.3, 516.5, 318.6, 255.3],
            Some([0.2624, -0.9531, -0.0054, 0.0026, 1.1633]),
        )
    } else if sequence_name.contains("freiburg2") {
        (
            [520.9, 521.0, 325.1, 249.7],
            Some([0.2312, -0.7849, -0.0033, -0.0001, 0.9172]),
        )
    } else if sequence_name.contains("freiburg3") {
        ([535.4, 539.2, 320.1, 247.6], None)
    } else {
        return None;
    };
    let intrinsics = Intrinsics::new(k[0], k[1], k[2], k[3], 640, 480).ok()?;
    let distortion = match d {
        Some(c) => Some(RadialTangential::from_opencv(c).ok()?),
        None => None,
    };
    Some(Calibration {
        intrinsics,
        distortion,
    })
}

/// Reads a TUM trajectory file (`timestamp tx ty tz qx qy qz qw`, camera-to-world) and returns
/// `(timestamp, T_cw)` pairs; timestamps must increase strictly.
pub fn read_tum_poses_t_cw(path: &Path) -> Result<Vec<(Timestamp, Se3)>> {
    let text = read_text(path)?;
    let mut out: Vec<(Timestamp, Se3)> = Vec::new();
    let mut prev_line = 0;
    for line in data_lines(&text) {
        let n = line.number;
        expect_fields(path, &line, 8, "timestamp tx ty tz qx qy qz qw")?;
        let t = parse_timestamp(path, n, line.fields[0])?;
        if let Some(&(prev, _)) = out.last() {
            check_after(path, n, t, prev, prev_line)?;
        }
        let mut v = [0.0; 7];
        for (k, (slot, name)) in v
            .iter_mut()
            .zip(["tx", "ty", "tz", "qx", "qy", "qz", "qw"])
            .enumerate()
        {
            *slot = parse_f64(path, n, line.fields[k + 1], name)?;
        }
        let rotation = So3::from_quaternion_wxyz([v[6], v[3], v[4], v[5]])
            .map_err(|e| Error::parse(path, n, e.to_string()))?;
        let t_wc = Se3::new(rotation, nalgebra::Vector3::new(v[0], v[1], v[2]));
        out.push((t, t_wc.inverse()));
        prev_line = n;
    }
    Ok(out)
}

/// Reads `rgb.txt`: `(timestamp, file name)` per line, timestamps strictly increasing.
fn read_rgb_list(path: &Path) -> Result<Vec<(Timestamp, String)>> {
    let text = read_text(path)?;
    let mut out: Vec<(Timestamp, String)> = Vec::new();
    let mut prev_line = 0;
    for line in data_lines(&text) {
        expect_fields(path, &line, 2, "timestamp filename")?;
        let t = parse_timestamp(path, line.number, line.fields[0])?;
        if let Some((prev, _)) = out.last() {
            check_after(path, line.number, t, *prev, prev_line)?;
        }
        out.push((t, line.fields[1].to_string()));
        prev_line = line.number;
    }
    if out.is_empty() {
        return Err(Error::parse(path, 0, "no images listed"));
    }
    Ok(out)
}

/// The sample of `poses` (sorted by time) nearest to `t`, if within `max_diff_ns`.
fn nearest_pose(poses: &[(Timestamp, Se3)], t: Timestamp, max_diff_ns: i64) -> Option<Se3> {
    let i = poses.partition_point(|(tp, _)| *tp < t);
    let candidates = [i.checked_sub(1), Some(i)];
    candidates
        .into_iter()
        .flatten()
        .filter_map(|j| poses.get(j))
        .map(|(tp, pose)| (tp.nanos().abs_diff(t.nanos()), pose))
        .filter(|(d, _)| *d <= max_diff_ns.unsigned_abs())
        .min_by_key(|(d, _)| *d)
        .map(|(_, pose)| *pose)
}

/// Opens a TUM RGB-D sequence folder (layout in the module docs).
pub fn open_tum(sequence_dir: &Path, options: &TumOptions) -> Result<FileSequence> {
    let max_diff_ns = (options.max_time_diff_s.is_finite() && options.max_time_diff_s >= 0.0)
        .then(|| Timestamp::from_secs_f64(options.max_time_diff_s))
        .flatten()
        .ok_or_else(|| {
            Error::invalid(
                "TUM max time difference",
                format!("{} s is not a finite value >= 0", options.max_time_diff_s),
            )
        })?
        .nanos();
    let dir = std::fs::canonicalize(sequence_dir).map_err(|e| Error::io(sequence_dir, e))?;
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();

    let intrinsics_path = dir.join(INTRINSICS_FILE);
    let calibration = if intrinsics_path.is_file() {
        Calibration::read(&intrinsics_path)?
    } else if let Some(c) = tum_default_calibration(&name) {
        tracing::info!(
            "TUM {}: using the published {name} calibration",
            dir.display()
        );
        c
    } else {
        return Err(Error::io(
            &intrinsics_path,
            std::io::Error::new(
                std::io::ErrorKind::NotFound,
                "needed: the folder name names no known TUM camera (freiburg1/2/3)",
            ),
        ));
    };

    let images = read_rgb_list(&dir.join("rgb.txt"))?;
    let gt_path = dir.join("groundtruth.txt");
    let poses = if gt_path.is_file() {
        Some(read_tum_poses_t_cw(&gt_path)?)
    } else {
        None
    };
    let mut matched = 0usize;
    let frames: Vec<FileFrame> = images
        .into_iter()
        .enumerate()
        .map(|(i, (timestamp, file))| {
            let ground_truth_t_cw = poses
                .as_deref()
                .and_then(|p| nearest_pose(p, timestamp, max_diff_ns));
            matched += usize::from(ground_truth_t_cw.is_some());
            FileFrame {
                path: dir.join(file),
                source_index: i,
                timestamp,
                ground_truth_t_cw,
            }
        })
        .collect();
    if poses.is_some() {
        tracing::info!(
            "TUM {}: {matched} of {} images have a ground-truth pose within {} s",
            dir.display(),
            frames.len(),
            options.max_time_diff_s
        );
    }
    FileSequence::new(
        format!("TUM RGB-D {}", dir.display()),
        calibration,
        frames,
        poses.is_some(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{Sequence, open_sequence};
    use image::{Rgb, RgbImage};
    use nalgebra::{Matrix4, UnitQuaternion, Vector3};
    use std::path::PathBuf;

    /// Ground-truth lines: (timestamp text, t_wc, q_wc as x y z w).
    const GT: [(&str, [f64; 3], [f64; 4]); 3] = [
        ("1305031102.1753", [1.0, 2.0, 3.0], [0.0, 0.0, 0.0, 1.0]),
        ("1305031102.2212", [1.1, 2.0, 3.0], [0.1, -0.2, 0.3, 0.9]),
        ("1305031102.3000", [1.2, 2.0, 3.0], [0.0, 0.3, 0.0, 0.95]),
    ];

    /// A TUM-like folder with three 640x480 images; the third has no pose within 0.02 s.
    fn fake_tum(root: &Path, name: &str) -> PathBuf {
        let dir = root.join(name);
        std::fs::create_dir_all(dir.join("rgb")).unwrap();
        let stamps = [
            "1305031102.175304",
            "1305031102.211214",
            "1305031102.243211",
        ];
        let mut rgb = String::from("# color images\n# file: 'x.bag'\n# timestamp filename\n");
        for (i, s) in stamps.iter().enumerate() {
            RgbImage::from_pixel(640, 480, Rgb([i as u8, 7, 9]))
                .save(dir.join(format!("rgb/{s}.png")))
                .unwrap();
            rgb.push_str(&format!("{s} rgb/{s}.png\n"));
        }
        std::fs::write(dir.join("rgb.txt"), rgb).unwrap();
        let mut gt = String::from("# ground truth trajectory\n# timestamp tx ty tz qx qy qz qw\n");
        for (t, p, q) in GT {
            gt.push_str(&format!(
                "{t} {} {} {} {} {} {} {}\n",
                p[0], p[1], p[2], q[0], q[1], q[2], q[3]
            ));
        }
        std::fs::write(dir.join("groundtruth.txt"), gt).unwrap();
        dir
    }

    /// T_cw of GT sample `j`, built independently with nalgebra's isometry.
    fn reference_t_cw(j: usize) -> Matrix4<f64> {
        let (_, p, q) = GT[j];
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[3], q[0], q[1], q[2]));
        let iso = nalgebra::Isometry3::from_parts(Vector3::from(p).into(), q);
        iso.inverse().to_homogeneous()
    }

    #[test]
    fn open_known_camera_and_associate() {
        let root = tempfile::tempdir().unwrap();
        let dir = fake_tum(root.path(), "rgbd_dataset_freiburg1_fake");
        let seq = open_tum(&dir, &TumOptions::default()).unwrap();
        assert_eq!(seq.len(), 3);
        assert!(seq.has_ground_truth());
        assert_eq!(
            seq.calibration(),
            tum_default_calibration("freiburg1").unwrap()
        );
        let infos = seq.infos().unwrap();
        assert_eq!(infos[0].timestamp, Timestamp(1_305_031_102_175_304_000));
        assert_eq!(infos[2].source_index, 2);
        // Image 0 is 4 us from GT 0, image 1 is 10 ms from GT 1, image 2 is 32 ms from GT 1
        // and 57 ms from GT 2.
        for (i, j) in [(0, 0), (1, 1)] {
            let got = infos[i].ground_truth_t_cw.unwrap().matrix();
            let err = (got - reference_t_cw(j)).abs().max();
            assert!(err < 1e-12, "image {i}: {err}");
        }
        assert_eq!(infos[2].ground_truth_t_cw, None);
        assert_eq!(seq.frame(2).unwrap().image.get_pixel(5, 5).0, [2, 7, 9]);

        // A tighter window drops image 1's pose; a wider one gives image 2 the nearest (GT 1).
        let tight = open_tum(
            &dir,
            &TumOptions {
                max_time_diff_s: 0.005,
            },
        )
        .unwrap();
        assert!(tight.info(0).unwrap().ground_truth_t_cw.is_some());
        assert_eq!(tight.info(1).unwrap().ground_truth_t_cw, None);
        let wide = open_tum(
            &dir,
            &TumOptions {
                max_time_diff_s: 0.04,
            },
        )
        .unwrap();
        let got = wide.info(2).unwrap().ground_truth_t_cw.unwrap().matrix();
        assert!((got - reference_t_cw(1)).abs().max() < 1e-12);
        for bad in [-0.1, f64::NAN] {
            assert!(
                open_tum(
                    &dir,
                    &TumOptions {
                        max_time_diff_s: bad
                    }
                )
                .is_err()
            );
        }

        // Auto-detection; and without groundtruth.txt there is simply no ground truth.
        assert_eq!(open_sequence(&dir, None).unwrap().len(), 3);
        std::fs::remove_file(dir.join("groundtruth.txt")).unwrap();
        let seq = open_tum(&dir, &TumOptions::default()).unwrap();
        assert!(!seq.has_ground_truth());
    }

    #[test]
    fn intrinsics_file_rules() {
        let root = tempfile::tempdir().unwrap();
        // Unknown camera, no intrinsics.txt: an error naming the missing file.
        let dir = fake_tum(root.path(), "my_room");
        let e = open_tum(&dir, &TumOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("intrinsics.txt"), "{e}");
        std::fs::write(dir.join(INTRINSICS_FILE), "600 600 320 240 640 480\n").unwrap();
        let seq = open_tum(&dir, &TumOptions::default()).unwrap();
        assert_eq!(seq.intrinsics().fx, 600.0);
        assert_eq!(seq.calibration().distortion, None);
        // intrinsics.txt wins over the built-in freiburg3 values.
        let dir3 = fake_tum(root.path(), "rgbd_dataset_freiburg3_x");
        assert_eq!(
            open_tum(&dir3, &TumOptions::default())
                .unwrap()
                .intrinsics()
                .fx,
            535.4
        );
        std::fs::write(dir3.join(INTRINSICS_FILE), "500 500 320 240 640 480\n").unwrap();
        assert_eq!(
            open_tum(&dir3, &TumOptions::default())
                .unwrap()
                .intrinsics()
                .fx,
            500.0
        );
        // An intrinsics.txt whose size is not the images' fails at open, naming the image.
        std::fs::write(dir3.join(INTRINSICS_FILE), "500 500 320 240 320 240\n").unwrap();
        let e = open_tum(&dir3, &TumOptions::default())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("1305031102.175304.png") && e.contains("640x480"),
            "{e}"
        );
    }

    #[test]
    fn bad_rgb_lists() {
        let root = tempfile::tempdir().unwrap();
        let dir = fake_tum(root.path(), "rgbd_dataset_freiburg2_bad");
        let rgb = dir.join("rgb.txt");
        let cases = [
            ("1.0 a.png\n0.5 b.png\n", 2, "not after"),
            ("1.0 a.png\n2.0\n", 2, "expected 2 fields"),
            ("# c\nabc a.png\n", 2, "timestamp 'abc'"),
            ("# only comments\n", 0, "no images"),
        ];
        for (text, line, needle) in cases {
            std::fs::write(&rgb, text).unwrap();
            let e = open_tum(&dir, &TumOptions::default())
                .unwrap_err()
                .to_string();
            assert!(e.contains(&format!("rgb.txt:{line}")), "{text:?}: {e}");
            assert!(e.contains(needle), "{text:?}: {e}");
        }
        // A listed image that does not exist.
        std::fs::write(&rgb, "1.0 rgb/missing.png\n").unwrap();
        let e = open_tum(&dir, &TumOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.png"), "{e}");
        std::fs::remove_file(&rgb).unwrap();
        let e = open_tum(&dir, &TumOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("rgb.txt"), "{e}");
    }

    #[test]
    fn ground_truth_is_inverted_to_t_cw() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("groundtruth.txt");
        // Rotation of +90 degrees about z: q = (w, x, y, z) = (c, 0, 0, s), c = s = sqrt(1/2).
        let h = std::f64::consts::FRAC_1_SQRT_2;
        std::fs::write(
            &p,
            format!("# timestamp tx ty tz qx qy qz qw\n1.0 1 2 3 0 0 {h} {h}\n"),
        )
        .unwrap();
        let poses = read_tum_poses_t_cw(&p).unwrap();
        assert_eq!(poses[0].0, Timestamp(1_000_000_000));
        // The camera centre (1, 2, 3) maps to the camera origin, and the world x axis to -y_c.
        let t_cw = poses[0].1;
        assert!(t_cw.transform_point(&Vector3::new(1.0, 2.0, 3.0)).norm() < 1e-12);
        let x_c = t_cw.rotation.act(&Vector3::x());
        assert!((x_c - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn nearest_pose_respects_the_window() {
        let a = Se3::new(So3::identity(), Vector3::new(1.0, 0.0, 0.0));
        let b = Se3::new(So3::identity(), Vector3::new(2.0, 0.0, 0.0));
        let poses = [(Timestamp(100), a), (Timestamp(200), b)];
        assert_eq!(nearest_pose(&poses, Timestamp(140), 50), Some(a));
        assert_eq!(nearest_pose(&poses, Timestamp(160), 50), Some(b));
        assert_eq!(nearest_pose(&poses, Timestamp(250), 50), Some(b));
        assert_eq!(nearest_pose(&poses, Timestamp(251), 50), None);
        assert_eq!(nearest_pose(&poses, Timestamp(49), 50), None);
        assert_eq!(nearest_pose(&poses, Timestamp(100), 0), Some(a));
        assert_eq!(nearest_pose(&[], Timestamp(100), 50), None);
    }

    #[test]
    fn known_cameras() {
        let c = tum_default_calibration("rgbd_dataset_freiburg1_xyz").unwrap();
        assert_eq!(
            (
                c.intrinsics.fx,
                c.intrinsics.fy,
                c.intrinsics.cx,
                c.intrinsics.cy
            ),
            (517.3, 516.5, 318.6, 255.3)
        );
        assert_eq!(
            c.distortion.map(|d| d.to_opencv()),
            Some([0.2624, -0.9531, -0.0054, 0.0026, 1.1633])
        );
        let c = tum_default_calibration("rgbd_dataset_freiburg2_desk").unwrap();
        assert_eq!(c.intrinsics.fy, 521.0);
        assert_eq!(
            c.distortion.map(|d| d.to_opencv()),
            Some([0.2312, -0.7849, -0.0033, -0.0001, 0.9172])
        );
        let c = tum_default_calibration("rgbd_dataset_freiburg3_long_office").unwrap();
        assert_eq!((c.intrinsics.cx, c.intrinsics.cy), (320.1, 247.6));
        assert_eq!(c.distortion, None);
        assert_eq!((c.intrinsics.width, c.intrinsics.height), (640, 480));
        assert!(tum_default_calibration("my_room").is_none());
    }

    #[test]
    fn bad_ground_truth_lines() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("groundtruth.txt");
        let ok = "1.0 0 0 0 0 0 0 1\n";
        let cases = [
            (format!("{ok}2.0 0 0 0 0 0 1\n"), 2, "expected 8 fields"),
            (format!("{ok}0.5 0 0 0 0 0 0 1\n"), 2, "not after"),
            (format!("{ok}2.0 0 0 0 0 0 0 0\n"), 2, "quaternion"),
            (format!("{ok}2.0 0 nan 0 0 0 0 1\n"), 2, "ty 'nan'"),
            (format!("{ok}x 0 0 0 0 0 0 1\n"), 2, "timestamp 'x'"),
        ];
        for (text, line, needle) in cases {
            std::fs::write(&p, &text).unwrap();
            let e = read_tum_poses_t_cw(&p).unwrap_err().to_string();
            assert!(
                e.contains(&format!("groundtruth.txt:{line}")),
                "{text:?}: {e}"
            );
            assert!(e.contains(needle), "{text:?}: {e}");
        }
    }
}
