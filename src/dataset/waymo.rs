//! The Waymo layout used by OpenGS-SLAM for its extracted segments.
//!
//! Layout: a segment folder holding
//! - `rgb/*.png`: the front camera's images, ordered by file name;
//! - `gt/*.txt` (optional): one 4x4 camera-to-world matrix `T_wc` per image (16 numbers, any line
//!   split, e.g. 4 lines of 4), paired with the images by sorted position (as the reference does;
//!   stems are not compared), converted here to `T_cw`;
//! - `calib.toml`: flat `key = number` lines, keys `fx fy cx cy width height` (required) and
//!   `k1 k2 p1 p2 k3` (optional, missing ones are 0; none at all means no distortion). `#` comments;
//!   no tables, strings or arrays (only this flat subset of TOML is read);
//! - `times.txt` (optional): seconds per image; without it a uniform 10 Hz clock (Waymo's camera
//!   rate) or [`WaymoOptions::rate_hz`].
//!
//! # Camera axes
//! The poses must describe cameras in **OpenCV axes** (x right, y down, z forward), as the
//! reference's extracted segments do. Waymo's native camera frame is x forward, y left, z up; for
//! matrices exported in that frame, set [`WaymoAxes::WaymoNative`] and the reader applies the fixed
//! rotation `T_wc_opencv = T_wc_native * R_native_opencv` with
//! `R_native_opencv = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]` (columns: OpenCV x, y, z expressed in
//! native axes: right = -y_native, down = -z_native, forward = x_native).

use std::path::Path;

use nalgebra::{Matrix3, Matrix4};

use super::calibration::Calibration;
use super::folder::{is_image_file, list_files, timestamps_for};
use super::sequence::FileSequence;
use super::text::{data_lines, parse_f64, parse_side, read_text};
use crate::error::{Error, Result};
use crate::geometry::{Intrinsics, RadialTangential, Se3, So3};

/// The camera axes the `gt/*.txt` matrices use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum WaymoAxes {
    /// OpenCV axes (x right, y down, z forward): the reference's extracted segments.
    #[default]
    OpenCv,
    /// Waymo's native camera frame (x forward, y left, z up); converted on reading.
    WaymoNative,
}

/// Options of [`open_waymo`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WaymoOptions {
    /// Camera axes of the `gt/*.txt` matrices.
    pub axes: WaymoAxes,
    /// Frame rate of the uniform clock used without `times.txt`, Hz.
    pub rate_hz: f64,
}

impl Default for WaymoOptions {
    fn default() -> Self {
        Self {
            axes: WaymoAxes::OpenCv,
            rate_hz: 10.0,
        }
    }
}

/// `R_native_opencv`: OpenCV camera axes expressed in Waymo's native camera axes.
pub fn r_native_opencv() -> Matrix3<f64> {
    Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0)
}

/// Reads the flat `calib.toml` (format in the module docs).
pub fn read_calib_toml(path: &Path) -> Result<Calibration> {
    parse_calib_toml(&read_text(path)?, path)
}

/// Parses the content of a `calib.toml`; `path` names it in errors.
pub fn parse_calib_toml(text: &str, path: &Path) -> Result<Calibration> {
    const KEYS: [&str; 11] = [
        "fx", "fy", "cx", "cy", "width", "height", "k1", "k2", "p1", "p2", "k3",
    ];
    let mut values: [Option<(f64, usize)>; 11] = [None; 11];
    let mut sides = [0u32; 2];
    for (i, raw) in text.lines().enumerate() {
        let n = i + 1;
        let content = raw.find('#').map_or(raw, |p| &raw[..p]).trim();
        if content.is_empty() {
            continue;
        }
        let Some((key, value)) = content.split_once('=') else {
            return Err(Error::parse(
                path,
                n,
                format!(
                    "expected `key = number`, found '{content}' (tables, arrays and strings are \
                     not supported)"
                ),
            ));
        };
        let (key, value) = (key.trim(), value.trim());
        let Some(k) = KEYS.iter().position(|&x| x == key) else {
            return Err(Error::parse(
                path,
                n,
                format!("unknown key '{key}' (known: {})", KEYS.join(", ")),
            ));
        };
        if let Some((_, first)) = values[k] {
            return Err(Error::parse(
                path,
                n,
                format!("key '{key}' repeated (first at line {first})"),
            ));
        }
        let v = if k == 4 || k == 5 {
            let side = parse_side(path, n, value, key)?;
            sides[k - 4] = side;
            f64::from(side)
        } else {
            parse_f64(path, n, value, key)?
        };
        values[k] = Some((v, n));
    }
    let get = |k: usize| -> Result<f64> {
        values[k]
            .map(|(v, _)| v)
            .ok_or_else(|| Error::parse(path, 0, format!("required key '{}' is missing", KEYS[k])))
    };
    let (fx, fy, cx, cy) = (get(0)?, get(1)?, get(2)?, get(3)?);
    get(4)?;
    get(5)?;
    let intrinsics = Intrinsics::new(fx, fy, cx, cy, sides[0], sides[1])
        .map_err(|e| Error::parse(path, 0, e.to_string()))?;
    // Any distortion key present means a model (missing coefficients are 0); none means none.
    // Errors name the first distortion key's line.
    let distortion = match values[6..].iter().flatten().map(|&(_, line)| line).min() {
        Some(line) => Some(
            RadialTangential::from_opencv(std::array::from_fn(|j| {
                values[6 + j].map_or(0.0, |(v, _)| v)
            }))
            .map_err(|e| Error::parse(path, line, e.to_string()))?,
        ),
        None => None,
    };
    Ok(Calibration {
        intrinsics,
        distortion,
    })
}

/// Reads one `gt/*.txt`: a 4x4 camera-to-world matrix, 16 numbers in row-major order.
pub fn read_pose_t_wc(path: &Path) -> Result<Se3> {
    let text = read_text(path)?;
    let mut v = Vec::with_capacity(16);
    let mut last_line = 0;
    for line in data_lines(&text) {
        for field in &line.fields {
            if v.len() == 16 {
                return Err(Error::parse(
                    path,
                    line.number,
                    "more than 16 numbers (expected one 4x4 matrix)",
                ));
            }
            let what = format!("matrix entry {}", v.len());
            v.push(parse_f64(path, line.number, field, &what)?);
        }
        last_line = line.number;
    }
    if v.len() != 16 {
        return Err(Error::parse(
            path,
            last_line,
            format!("{} numbers, expected 16 (one 4x4 matrix)", v.len()),
        ));
    }
    let m = Matrix4::from_row_slice(&v);
    Se3::from_matrix(&m).map_err(|e| Error::parse(path, 0, e.to_string()))
}

/// Opens a Waymo segment folder in OpenGS-SLAM's layout (see the module docs).
pub fn open_waymo(segment_dir: &Path, options: &WaymoOptions) -> Result<FileSequence> {
    let calibration = read_calib_toml(&segment_dir.join("calib.toml"))?;
    let rgb_dir = segment_dir.join("rgb");
    let images = list_files(&rgb_dir, |p| {
        is_image_file(p) && p.extension().is_some_and(|e| e.eq_ignore_ascii_case("png"))
    })?;
    if images.is_empty() {
        return Err(Error::invalid(
            "Waymo segment",
            format!("{} holds no .png images", rgb_dir.display()),
        ));
    }
    let gt_dir = segment_dir.join("gt");
    let ground_truth: Option<Vec<Se3>> = if gt_dir.is_dir() {
        let files = list_files(&gt_dir, |p| {
            p.is_file() && p.extension().is_some_and(|e| e.eq_ignore_ascii_case("txt"))
        })?;
        if files.len() != images.len() {
            return Err(Error::invalid(
                "Waymo segment",
                format!(
                    "{} holds {} pose files for the {} images of {}",
                    gt_dir.display(),
                    files.len(),
                    images.len(),
                    rgb_dir.display()
                ),
            ));
        }
        let to_opencv = match options.axes {
            WaymoAxes::OpenCv => Se3::identity(),
            WaymoAxes::WaymoNative => {
                Se3::new(So3::from_matrix(&r_native_opencv())?, Default::default())
            }
        };
        let poses = files
            .iter()
            .map(|f| read_pose_t_wc(f).map(|t_wc| (t_wc * to_opencv).inverse()))
            .collect::<Result<Vec<_>>>()?;
        Some(poses)
    } else {
        None
    };
    let times = timestamps_for(
        &segment_dir.join("times.txt"),
        images.len(),
        options.rate_hz,
    )?;
    FileSequence::from_ordered_files(
        format!("Waymo segment {}", segment_dir.display()),
        calibration,
        images,
        times,
        ground_truth,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{DatasetFormat, Sequence, detect_format, open_sequence};
    use crate::time::Timestamp;
    use image::{Rgb, RgbImage};
    use nalgebra::Vector3;
    use std::path::PathBuf;

    /// Known camera-to-world matrices (rotation about a tilted axis, then a translation).
    fn fake_t_wc(i: usize) -> Matrix4<f64> {
        let r = So3::exp(&Vector3::new(0.1 * i as f64, 0.3, -0.05));
        Se3::new(r, Vector3::new(2.0 * i as f64, -1.0, 0.5)).matrix()
    }

    /// A segment with three 6x4 images, gt/ as 4 lines of 4 numbers, calib.toml.
    fn fake_segment(root: &Path) -> PathBuf {
        let dir = root.join("segment-1");
        std::fs::create_dir_all(dir.join("rgb")).unwrap();
        std::fs::create_dir_all(dir.join("gt")).unwrap();
        std::fs::write(
            dir.join("calib.toml"),
            "fx = 20.5\nfy = 20.5\ncx = 2.5\ncy = 1.5\nwidth = 6\nheight = 4\n\
             k1 = -0.3\nk2 = 0.1\np1 = 0.001\np2 = -0.002\nk3 = 0.0\n",
        )
        .unwrap();
        for i in 0..3 {
            RgbImage::from_pixel(6, 4, Rgb([i as u8, 1, 2]))
                .save(dir.join(format!("rgb/{i:06}.png")))
                .unwrap();
            let m = fake_t_wc(i);
            let rows: Vec<String> = (0..4)
                .map(|r| {
                    (0..4)
                        .map(|c| format!("{}", m[(r, c)]))
                        .collect::<Vec<_>>()
                        .join(" ")
                })
                .collect();
            std::fs::write(dir.join(format!("gt/{i:06}.txt")), rows.join("\n")).unwrap();
        }
        dir
    }

    #[test]
    fn open_segment_in_opencv_and_native_axes() {
        let root = tempfile::tempdir().unwrap();
        let dir = fake_segment(root.path());
        assert_eq!(detect_format(&dir).unwrap(), DatasetFormat::Waymo);
        let seq = open_waymo(&dir, &WaymoOptions::default()).unwrap();
        assert_eq!(seq.len(), 3);
        assert_eq!(
            seq.calibration().distortion.map(|d| d.to_opencv()),
            Some([-0.3, 0.1, 0.001, -0.002, 0.0])
        );
        let times: Vec<i64> = seq.infos().unwrap().iter().map(|f| f.timestamp.0).collect();
        assert_eq!(times, vec![0, 100_000_000, 200_000_000]);
        for i in 0..3 {
            let t_cw = seq.info(i).unwrap().ground_truth_t_cw.unwrap();
            let err = (t_cw.matrix() * fake_t_wc(i) - Matrix4::identity())
                .abs()
                .max();
            assert!(err < 1e-12, "frame {i}: {err}");
        }
        assert_eq!(seq.frame(1).unwrap().image.get_pixel(0, 0).0, [1, 1, 2]);

        // Native axes: the camera's forward (OpenCV z) is the native x axis, its right (OpenCV x)
        // is native -y; the camera centre does not move.
        let native = open_waymo(
            &dir,
            &WaymoOptions {
                axes: WaymoAxes::WaymoNative,
                ..Default::default()
            },
        )
        .unwrap();
        for i in 0..3 {
            let t_wc = native.info(i).unwrap().ground_truth_t_cw.unwrap().inverse();
            let m = fake_t_wc(i);
            let native_x = Vector3::new(m[(0, 0)], m[(1, 0)], m[(2, 0)]);
            let native_y = Vector3::new(m[(0, 1)], m[(1, 1)], m[(2, 1)]);
            let centre = Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
            assert!((t_wc.rotation.act(&Vector3::z()) - native_x).norm() < 1e-12);
            assert!((t_wc.rotation.act(&Vector3::x()) + native_y).norm() < 1e-12);
            assert!((t_wc.translation - centre).norm() < 1e-12);
        }

        // times.txt replaces the 10 Hz clock; open_sequence detects the layout.
        std::fs::write(dir.join("times.txt"), "5\n5.05\n5.1\n").unwrap();
        let seq = open_sequence(&dir, None).unwrap();
        assert_eq!(seq.info(2).unwrap().timestamp, Timestamp(5_100_000_000));
    }

    #[test]
    fn broken_segments() {
        let root = tempfile::tempdir().unwrap();
        let dir = fake_segment(root.path());
        // A pose file too many.
        std::fs::copy(dir.join("gt/000000.txt"), dir.join("gt/000003.txt")).unwrap();
        let e = open_waymo(&dir, &WaymoOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("4 pose files for the 3 images"), "{e}");
        std::fs::remove_file(dir.join("gt/000003.txt")).unwrap();
        // A broken pose file is named with its line.
        std::fs::write(
            dir.join("gt/000001.txt"),
            "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 one\n",
        )
        .unwrap();
        let e = open_waymo(&dir, &WaymoOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("000001.txt:4"), "{e}");
        // No gt/ folder: no ground truth.
        std::fs::remove_dir_all(dir.join("gt")).unwrap();
        let seq = open_waymo(&dir, &WaymoOptions::default()).unwrap();
        assert!(!seq.has_ground_truth());
        // A times.txt that goes backwards.
        std::fs::write(dir.join("times.txt"), "1\n3\n2\n").unwrap();
        let e = open_waymo(&dir, &WaymoOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("times.txt:3"), "{e}");
        std::fs::remove_file(dir.join("times.txt")).unwrap();
        // A differently sized image.
        RgbImage::new(6, 5)
            .save(dir.join("rgb/000002.png"))
            .unwrap();
        let seq = open_waymo(&dir, &WaymoOptions::default()).unwrap();
        let e = seq.frame(2).unwrap_err().to_string();
        assert!(e.contains("000002.png") && e.contains("6x5"), "{e}");
        // No calib.toml.
        std::fs::remove_file(dir.join("calib.toml")).unwrap();
        let e = open_waymo(&dir, &WaymoOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("calib.toml"), "{e}");
    }

    #[test]
    fn calib_toml_parses_the_flat_subset() {
        let text = "# front camera\nfx = 2055.5\nfy=2055.5 # same\ncx = 939.6\n cy = 641.1\n\
                    width = 1920\nheight = 1280\nk1 = 0.03\np2 = -1e-4\n";
        let c = parse_calib_toml(text, Path::new("calib.toml")).unwrap();
        assert_eq!(
            c.intrinsics,
            Intrinsics::new(2055.5, 2055.5, 939.6, 641.1, 1920, 1280).unwrap()
        );
        assert_eq!(
            c.distortion,
            Some(RadialTangential {
                k1: 0.03,
                p2: -1e-4,
                ..RadialTangential::none()
            })
        );
        let c = parse_calib_toml(
            "fx = 1\nfy = 1\ncx = 0\ncy = 0\nwidth = 4\nheight = 4\n",
            Path::new("calib.toml"),
        )
        .unwrap();
        assert_eq!(c.distortion, None);
    }

    #[test]
    fn calib_toml_errors() {
        let base = "fx = 1\nfy = 1\ncx = 0\ncy = 0\nwidth = 4\n";
        let cases = [
            (
                format!("{base}height = 4\n[camera]\n"),
                7,
                "expected `key = number`",
            ),
            (format!("{base}height = 4\nfz = 1\n"), 7, "unknown key 'fz'"),
            (format!("{base}height = 4\nfx = 2\n"), 7, "first at line 1"),
            (format!("{base}height = 4.5\n"), 6, "height"),
            (format!("{base}height = 4\nk1 = \"0.1\"\n"), 7, "k1"),
            (format!("{base}height = 4\nk2 = nan\n"), 7, "k2 'nan'"),
            (
                format!("{base}height = 4\nk1 = 0.1\n# lens\nk3 = -inf\n"),
                9,
                "k3 '-inf'",
            ),
            (base.to_string(), 0, "'height' is missing"),
        ];
        for (text, line, needle) in cases {
            let e = parse_calib_toml(&text, Path::new("calib.toml"))
                .unwrap_err()
                .to_string();
            assert!(e.contains(&format!("calib.toml:{line}")), "{text:?}: {e}");
            assert!(e.contains(needle), "{text:?}: {e}");
        }
    }

    #[test]
    fn native_axes_rotation_maps_opencv_axes_to_waymo_axes() {
        let r = r_native_opencv();
        // OpenCV forward (z) is native x; OpenCV right (x) is native -y; OpenCV down (y) native -z.
        assert_eq!(r * Vector3::z(), Vector3::x());
        assert_eq!(r * Vector3::x(), -Vector3::y());
        assert_eq!(r * Vector3::y(), -Vector3::z());
        assert!((r.determinant() - 1.0).abs() < 1e-15);
    }

    #[test]
    fn pose_file_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("000000.txt");
        let id = "1 0 0 0\n0 1 0 0\n0 0 1 0\n";
        let cases = [
            (format!("{id}0 0 0\n"), 4, "15 numbers"),
            (format!("{id}0 0 0 1\n1\n"), 5, "more than 16"),
            (format!("{id}0 0 x 1\n"), 4, "entry 14 'x'"),
            (format!("{id}0 0 1 1\n"), 0, "last row"),
            (
                "2 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1".to_string(),
                0,
                "not a rotation",
            ),
        ];
        for (text, line, needle) in cases {
            std::fs::write(&p, &text).unwrap();
            let e = read_pose_t_wc(&p).unwrap_err().to_string();
            assert!(e.contains(&format!("000000.txt:{line}")), "{text:?}: {e}");
            assert!(e.contains(needle), "{text:?}: {e}");
        }
        std::fs::write(&p, "1 0 0 5 0 1 0 6 0 0 1 7 0 0 0 1").unwrap();
        let t = read_pose_t_wc(&p).unwrap();
        assert_eq!(t.translation, Vector3::new(5.0, 6.0, 7.0));
    }
}
