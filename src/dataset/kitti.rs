//! KITTI odometry reader.
//!
//! Layout (the official one): the dataset path is a sequence folder `.../sequences/XX` holding
//! - `image_0/` .. `image_3/` with `000000.png, 000001.png, ...` (0/1: grey, 2/3: colour; rectified,
//!   so there is no distortion),
//! - `calib.txt` with lines `Pk: 12 numbers` (row-major 3x4 projection of camera k; other lines
//!   such as `Tr:` are ignored),
//! - `times.txt`, one timestamp in seconds per frame (it defines the number of frames),
//!
//! and ground truth, when present, at `../../poses/XX.txt`: one row-major 3x4 `T_world_cam0` per
//! frame, world = camera 0 at frame 0.
//!
//! Rectified KITTI projections are `Pk = K [I | t_k]`: the cameras share camera 0's axes and
//! differ by the offset `t_k = K^-1 Pk[:, 3]`, with `x_camk = x_cam0 + t_k` for a point's
//! coordinates (camera k's centre sits at `-t_k` in camera-0 axes; e.g. `image_2` is ~6 cm left of
//! `image_0`, `t_2 ~ (+0.06, 0, 0)`). The ground truth of camera k is therefore
//! `T_camk_w = Tr(t_k) * T_cam0_w`.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Vector3};

use super::calibration::Calibration;
use super::sequence::FileSequence;
use super::text::{data_lines, parse_f64, read_text};
use super::times::read_times_file;
use crate::error::{Error, Result};
use crate::geometry::{Intrinsics, Se3, So3};

/// Which KITTI camera to read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KittiCamera {
    /// `image_0`, left grey (read as RGB with the channel replicated), projection `P0`.
    Grey0,
    /// `image_1`, right grey, projection `P1`.
    Grey1,
    /// `image_2`, left colour, projection `P2`.
    Colour2,
    /// `image_3`, right colour, projection `P3`.
    Colour3,
}

impl KittiCamera {
    /// The camera number `k` (image folder `image_k`, projection `Pk`).
    pub fn number(self) -> usize {
        match self {
            KittiCamera::Grey0 => 0,
            KittiCamera::Grey1 => 1,
            KittiCamera::Colour2 => 2,
            KittiCamera::Colour3 => 3,
        }
    }

    /// The image folder name, `image_k`.
    pub fn folder(self) -> String {
        format!("image_{}", self.number())
    }

    /// The camera for `image_k`, if `k` is 0..=3.
    pub fn from_number(k: usize) -> Option<Self> {
        match k {
            0 => Some(KittiCamera::Grey0),
            1 => Some(KittiCamera::Grey1),
            2 => Some(KittiCamera::Colour2),
            3 => Some(KittiCamera::Colour3),
            _ => None,
        }
    }
}

/// One camera's rectified projection `P = K [I | t]`, decomposed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KittiProjection {
    /// Focal lengths and principal point of `K` (the image size is not in `calib.txt`).
    pub fx: f64,
    /// See `fx`.
    pub fy: f64,
    /// See `fx`.
    pub cx: f64,
    /// See `fx`.
    pub cy: f64,
    /// `t = K^-1 P[:, 3]`, metres: the translation of camera-k-from-camera-0 (the axes are
    /// shared), `x_cam = x_cam0 + t`.
    pub t_cam_cam0: Vector3<f64>,
}

/// Reads `Pk` from a KITTI `calib.txt`.
pub fn read_projection(calib_path: &Path, camera: KittiCamera) -> Result<KittiProjection> {
    let text = read_text(calib_path)?;
    let key = format!("P{}:", camera.number());
    let Some(line) = data_lines(&text)
        .into_iter()
        .find(|l| l.fields.first() == Some(&key.as_str()))
    else {
        return Err(Error::parse(
            calib_path,
            0,
            format!("no `{key}` line for camera {}", camera.number()),
        ));
    };
    let n = line.number;
    if line.fields.len() != 13 {
        return Err(Error::parse(
            calib_path,
            n,
            format!(
                "`{key}` needs 12 numbers (row-major 3x4), found {}",
                line.fields.len() - 1
            ),
        ));
    }
    let mut p = [0.0; 12];
    for (k, slot) in p.iter_mut().enumerate() {
        *slot = parse_f64(
            calib_path,
            n,
            line.fields[k + 1],
            &format!("{key} entry {k}"),
        )?;
    }
    let bad = |reason: String| Error::parse(calib_path, n, reason);
    // A rectified KITTI projection has K upper triangular with no skew and K[2,2] = 1; our
    // Intrinsics has no skew, so anything else would be silently misread.
    let (fx, skew, cx) = (p[0], p[1], p[2]);
    let (k10, fy, cy) = (p[4], p[5], p[6]);
    let (k20, k21, k22) = (p[8], p[9], p[10]);
    let tol = 1e-9 * fx.abs().max(1.0);
    if skew.abs() > tol || k10.abs() > tol || k20.abs() > 1e-9 || k21.abs() > 1e-9 {
        return Err(bad(format!(
            "`{key}` is not K [I | t] with an upper-triangular, skew-free K"
        )));
    }
    if (k22 - 1.0).abs() > 1e-9 {
        return Err(bad(format!("`{key}` has P[2][2] = {k22}, expected 1")));
    }
    if !(fx > 0.0 && fy > 0.0) {
        return Err(bad(format!(
            "`{key}` has non-positive focal lengths ({fx}, {fy})"
        )));
    }
    let k = Matrix3::new(fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0);
    let last_column = Vector3::new(p[3], p[7], p[11]);
    let Some(k_inv) = k.try_inverse() else {
        return Err(bad(format!("`{key}` has a singular K")));
    };
    Ok(KittiProjection {
        fx,
        fy,
        cx,
        cy,
        t_cam_cam0: k_inv * last_column,
    })
}

/// Reads a KITTI pose file: one row-major 3x4 `T_world_cam0` per non-blank line, returned as-is
/// (camera-to-world of camera 0).
pub fn read_poses_t_w_cam0(path: &Path) -> Result<Vec<Se3>> {
    let text = read_text(path)?;
    let mut out = Vec::new();
    for line in data_lines(&text) {
        if line.fields.len() != 12 {
            return Err(Error::parse(
                path,
                line.number,
                format!(
                    "expected 12 numbers (row-major 3x4 pose), found {}",
                    line.fields.len()
                ),
            ));
        }
        let mut v = [0.0; 12];
        for (k, slot) in v.iter_mut().enumerate() {
            *slot = parse_f64(
                path,
                line.number,
                line.fields[k],
                &format!("pose entry {k}"),
            )?;
        }
        let pose =
            Se3::from_rows_3x4(&v).map_err(|e| Error::parse(path, line.number, e.to_string()))?;
        out.push(pose);
    }
    Ok(out)
}

/// Opens a KITTI odometry sequence folder (`.../sequences/XX`) for `camera`.
///
/// Ground truth is read from `../../poses/XX.txt` when that file exists (it must then hold at least
/// one pose per frame) and converted to `T_cw` of `camera`; without it the sequence has none.
pub fn open_kitti(sequence_dir: &Path, camera: KittiCamera) -> Result<FileSequence> {
    let dir = std::fs::canonicalize(sequence_dir).map_err(|e| Error::io(sequence_dir, e))?;
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let calib_path = dir.join("calib.txt");
    let projection = read_projection(&calib_path, camera)?;
    let times_path = dir.join("times.txt");
    let times = read_times_file(&times_path)?;
    let image_dir = dir.join(camera.folder());
    if !image_dir.is_dir() {
        return Err(Error::io(
            &image_dir,
            std::io::Error::new(std::io::ErrorKind::NotFound, "image folder not found"),
        ));
    }
    let paths: Vec<PathBuf> = (0..times.len())
        .map(|i| image_dir.join(format!("{i:06}.png")))
        .collect();
    if let Some(missing) = paths.iter().find(|p| !p.is_file()) {
        return Err(Error::io(
            missing,
            std::io::Error::new(
                std::io::ErrorKind::NotFound,
                format!(
                    "{} lists {} frames but this image is missing",
                    times_path.display(),
                    times.len()
                ),
            ),
        ));
    }

    let poses_path = dir
        .parent()
        .and_then(Path::parent)
        .map(|root| root.join("poses").join(format!("{name}.txt")));
    let ground_truth: Option<Vec<Se3>> = match &poses_path {
        Some(p) if p.is_file() => {
            let t_w_cam0 = read_poses_t_w_cam0(p)?;
            if t_w_cam0.len() < times.len() {
                return Err(Error::parse(
                    p,
                    0,
                    format!(
                        "{} poses for the {} frames of {}",
                        t_w_cam0.len(),
                        times.len(),
                        times_path.display()
                    ),
                ));
            }
            let cam_from_cam0 = Se3::new(So3::identity(), projection.t_cam_cam0);
            Some(
                t_w_cam0
                    .iter()
                    .take(times.len())
                    .map(|t| cam_from_cam0 * t.inverse())
                    .collect(),
            )
        }
        _ => {
            tracing::info!(
                "KITTI {}: no ground truth at {:?}",
                dir.display(),
                poses_path
            );
            None
        }
    };

    // The image size is not in calib.txt: take it from the first image's header.
    let (width, height) = image::image_dimensions(&paths[0]).map_err(|e| Error::Image {
        path: paths[0].clone(),
        reason: e.to_string(),
    })?;
    let intrinsics = Intrinsics::new(
        projection.fx,
        projection.fy,
        projection.cx,
        projection.cy,
        width,
        height,
    )
    .map_err(|e| Error::parse(&calib_path, 0, e.to_string()))?;

    FileSequence::from_ordered_files(
        format!("KITTI odometry {} ({})", dir.display(), camera.folder()),
        Calibration::pinhole(intrinsics),
        paths,
        times,
        ground_truth,
    )
    .map(|s| s.with_camera_height_m(KITTI_CAMERA_HEIGHT_M))
}

/// The height of KITTI's cameras above the road, metres (Geiger et al., "Vision meets robotics:
/// the KITTI dataset", 2013, fig. 3: the cameras sit 1.65 m above the ground).
pub const KITTI_CAMERA_HEIGHT_M: f64 = 1.65;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{DatasetFormat, Sequence, open_sequence};
    use image::{Rgb, RgbImage};
    use nalgebra::Matrix4;

    fn write(path: &Path, text: &str) {
        std::fs::write(path, text).unwrap();
    }

    /// The known cam0 -> cam2 offset of the fake sequence (`x_cam2 = x_cam0 + T2`).
    const T2: [f64; 3] = [0.06, -0.01, 0.002];

    /// Row-major 3x4 of a pose as one text line (shortest round-trip numbers).
    fn pose_line(m: &Matrix4<f64>) -> String {
        let mut v = Vec::new();
        for r in 0..3 {
            for c in 0..4 {
                v.push(format!("{}", m[(r, c)]));
            }
        }
        v.join(" ")
    }

    /// Three known `T_world_cam0`; the first is the identity (world = camera 0 at frame 0).
    fn fake_t_w_cam0() -> Vec<Matrix4<f64>> {
        let moved = |angle: f64, x: f64, z: f64| {
            let r = So3::exp(&Vector3::new(0.01, angle, -0.02));
            Se3::new(r, Vector3::new(x, 0.05, z)).matrix()
        };
        vec![
            Matrix4::identity(),
            moved(0.1, 0.2, 1.0),
            moved(-0.2, 0.25, 2.1),
        ]
    }

    /// `root/sequences/07` with image_2 (8x6 colour PNGs), calib.txt (P0, P2 with offset T2),
    /// times.txt, and `root/poses/07.txt`.
    fn fake_kitti(root: &Path) -> PathBuf {
        let seq = root.join("sequences/07");
        std::fs::create_dir_all(seq.join("image_2")).unwrap();
        std::fs::create_dir_all(root.join("poses")).unwrap();
        let (fx, fy, cx, cy) = (100.0, 90.0, 3.5, 2.5);
        let [tx, ty, tz] = T2;
        let p2_last = [fx * tx + cx * tz, fy * ty + cy * tz, tz];
        write(
            &seq.join("calib.txt"),
            &format!(
                "P0: {fx} 0 {cx} 0 0 {fy} {cy} 0 0 0 1 0\n\
                 P2: {fx} 0 {cx} {} 0 {fy} {cy} {} 0 0 1 {}\n\
                 Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n",
                p2_last[0], p2_last[1], p2_last[2]
            ),
        );
        write(&seq.join("times.txt"), "0.000000e+00\n1.0e-01\n2.0e-01\n");
        for i in 0..3u8 {
            RgbImage::from_pixel(8, 6, Rgb([10 * i, 100, 200]))
                .save(seq.join(format!("image_2/{i:06}.png")))
                .unwrap();
        }
        let poses: Vec<String> = fake_t_w_cam0().iter().map(pose_line).collect();
        write(&root.join("poses/07.txt"), &(poses.join("\n") + "\n"));
        seq
    }

    #[test]
    fn colour_camera_ground_truth_carries_the_p2_offset() {
        let root = tempfile::tempdir().unwrap();
        let seq_dir = fake_kitti(root.path());
        let seq = open_kitti(&seq_dir, KittiCamera::Colour2).unwrap();
        assert_eq!(seq.len(), 3);
        let k = seq.intrinsics();
        assert_eq!(
            (k.fx, k.fy, k.cx, k.cy, k.width, k.height),
            (100.0, 90.0, 3.5, 2.5, 8, 6)
        );
        let t2 = Vector3::from(T2);
        // Frame 0: camera 0 is the world, so T_cam2_w is the pure offset.
        let g0 = seq.info(0).unwrap().ground_truth_t_cw.unwrap();
        assert!((g0.translation - t2).norm() < 1e-12);
        assert!(g0.rotation.angle() < 1e-12);
        // Every frame: a world point lands at (T_w_cam0^-1 p) + t2 in camera 2.
        let p_w = Vector3::new(1.5, -0.7, 9.0);
        for (i, t_w_cam0) in fake_t_w_cam0().iter().enumerate() {
            let in_cam0 = t_w_cam0.try_inverse().unwrap() * p_w.push(1.0);
            let expected = in_cam0.xyz() + t2;
            let t_cw = seq.info(i).unwrap().ground_truth_t_cw.unwrap();
            let got = t_cw.transform_point(&p_w);
            assert!(
                (got - expected).norm() < 1e-12,
                "frame {i}: {got} vs {expected}"
            );
        }
        // Colour survives, and auto-detection picks image_2.
        assert_eq!(
            seq.frame(2).unwrap().image.get_pixel(7, 5).0,
            [20, 100, 200]
        );
        assert_eq!(
            crate::dataset::detect_format(&seq_dir).unwrap(),
            DatasetFormat::Kitti
        );
        let auto = open_sequence(&seq_dir, None).unwrap();
        assert_eq!(auto.info(1).unwrap(), seq.info(1).unwrap());
    }

    #[test]
    fn broken_sequences_give_named_errors() {
        let root = tempfile::tempdir().unwrap();
        let seq_dir = fake_kitti(root.path());
        let poses = root.path().join("poses/07.txt");
        // Too few poses.
        let text = std::fs::read_to_string(&poses).unwrap();
        let two: Vec<&str> = text.lines().take(2).collect();
        write(&poses, &two.join("\n"));
        let e = open_kitti(&seq_dir, KittiCamera::Colour2)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("07.txt") && e.contains("2 poses for the 3 frames"),
            "{e}"
        );
        // No poses at all: no ground truth, not an error.
        std::fs::remove_file(&poses).unwrap();
        let seq = open_kitti(&seq_dir, KittiCamera::Colour2).unwrap();
        assert!(!seq.has_ground_truth());
        assert_eq!(seq.info(2).unwrap().ground_truth_t_cw, None);
        // Non-monotonic times.
        write(&seq_dir.join("times.txt"), "0\n0.2\n0.1\n");
        let e = open_kitti(&seq_dir, KittiCamera::Colour2)
            .unwrap_err()
            .to_string();
        assert!(e.contains("times.txt:3"), "{e}");
        // A listed frame without its image.
        write(&seq_dir.join("times.txt"), "0\n0.1\n0.2\n0.3\n");
        let e = open_kitti(&seq_dir, KittiCamera::Colour2)
            .unwrap_err()
            .to_string();
        assert!(e.contains("000003.png"), "{e}");
        // A camera folder that is absent.
        let e = open_kitti(&seq_dir, KittiCamera::Grey0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("image_0"), "{e}");
        // A differently sized image is named when its frame is decoded.
        write(&seq_dir.join("times.txt"), "0\n0.1\n0.2\n");
        RgbImage::new(8, 7)
            .save(seq_dir.join("image_2/000001.png"))
            .unwrap();
        let seq = open_kitti(&seq_dir, KittiCamera::Colour2).unwrap();
        let e = seq.frame(1).unwrap_err().to_string();
        assert!(e.contains("000001.png") && e.contains("8x7"), "{e}");
        // Missing calib.txt / folder.
        std::fs::remove_file(seq_dir.join("calib.txt")).unwrap();
        let e = open_kitti(&seq_dir, KittiCamera::Colour2)
            .unwrap_err()
            .to_string();
        assert!(e.contains("calib.txt"), "{e}");
        assert!(open_kitti(&root.path().join("nope"), KittiCamera::Grey0).is_err());
    }

    #[test]
    fn projection_offset_is_k_inverse_times_last_column() {
        let dir = tempfile::tempdir().unwrap();
        let calib = dir.path().join("calib.txt");
        // KITTI 00's P2; t is checked against the closed form of K^-1 for an upper-triangular K.
        write(
            &calib,
            "P0: 718.856 0 607.1928 0 0 718.856 185.2157 0 0 0 1 0\n\
             P2: 718.856 0 607.1928 45.38225 0 718.856 185.2157 -0.1130887 0 0 1 0.003779761\n",
        );
        let p = read_projection(&calib, KittiCamera::Colour2).unwrap();
        let tz = 0.003779761;
        let tx = (45.38225 - 607.1928 * tz) / 718.856;
        let ty = (-0.1130887 - 185.2157 * tz) / 718.856;
        assert!((p.t_cam_cam0 - Vector3::new(tx, ty, tz)).norm() < 1e-14);
        assert!((p.t_cam_cam0.x - 0.05993).abs() < 1e-4);
        let p0 = read_projection(&calib, KittiCamera::Grey0).unwrap();
        assert_eq!(p0.t_cam_cam0, Vector3::zeros());
        assert_eq!(
            (p0.fx, p0.fy, p0.cx, p0.cy),
            (718.856, 718.856, 607.1928, 185.2157)
        );
    }

    #[test]
    fn bad_calib_names_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let calib = dir.path().join("calib.txt");
        let cases = [
            ("P1: 1 0 0 0 0 1 0 0 0 0 1 0\n", 0, "no `P0:` line"),
            ("P1: 1\nP0: 1 0 0 0 0 1 0 0 0 0 1\n", 2, "needs 12 numbers"),
            ("P0: 1 0 0 0 0 1 0 0 0 0 x 0\n", 1, "P0: entry 10 'x'"),
            ("P0: 1 0.5 0 0 0 1 0 0 0 0 1 0\n", 1, "skew-free"),
            ("P0: 1 0 0 0 0 1 0 0 0 0 2 0\n", 1, "P[2][2]"),
            ("P0: -1 0 0 0 0 1 0 0 0 0 1 0\n", 1, "non-positive"),
        ];
        for (text, line, needle) in cases {
            write(&calib, text);
            let e = read_projection(&calib, KittiCamera::Grey0)
                .unwrap_err()
                .to_string();
            assert!(e.contains(&format!("calib.txt:{line}")), "{text:?}: {e}");
            assert!(e.contains(needle), "{text:?}: {e}");
        }
    }

    #[test]
    fn bad_pose_files_name_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let poses = dir.path().join("06.txt");
        let id = "1 0 0 0 0 1 0 0 0 0 1 0\n";
        let cases = [
            (format!("{id}1 0 0 0 0 1 0 0 0 0 1\n"), 2, "found 11"),
            (format!("{id}\n1 0 0 0 0 1 0 0 0 0 1 inf\n"), 3, "entry 11"),
            (
                format!("{id}2 0 0 0 0 1 0 0 0 0 1 0\n"),
                2,
                "not a rotation",
            ),
        ];
        for (text, line, needle) in cases {
            write(&poses, &text);
            let e = read_poses_t_w_cam0(&poses).unwrap_err().to_string();
            assert!(e.contains(&format!("06.txt:{line}")), "{text:?}: {e}");
            assert!(e.contains(needle), "{text:?}: {e}");
        }
    }
}
