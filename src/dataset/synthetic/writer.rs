//! Writes a synthetic sequence to disk in the TUM-like or the KITTI layout.
//!
//! TUM-like (`DIR/`):
//! - `rgb/NNNNNN.png` (or `.ppm`), `rgb.txt` with lines `timestamp rgb/NNNNNN.png`;
//! - `depth/NNNNNN.png` (or `.pgm`): 16-bit, `depth_m * 5000` rounded, 0 for sky and for depths
//!   beyond 13.1 m that 16 bits cannot hold (TUM's convention); `depth/NNNNNN.f32`: raw
//!   little-endian f32 metres, row-major, `+inf` for sky; `depth.txt` lists the 16-bit files
//!   (or the `.f32` ones when only those are written);
//! - `groundtruth.txt`: `timestamp tx ty tz qx qy qz qw`, camera-to-world, in the generator's
//!   world frame (z up, x along the initial heading);
//! - `intrinsics.txt`: one line `fx fy cx cy width height`.
//!
//! KITTI (`DIR/`):
//! - `sequences/00/image_2/NNNNNN.png` (or `.ppm`), `sequences/00/times.txt` (seconds),
//!   `sequences/00/calib.txt` with `P0:` .. `P3:` all equal to `K [I | 0]`;
//! - `poses/00.txt`: row-major 3x4 `T_world_cam` per frame with world = the first camera, so the
//!   first line is the identity;
//! - depth, when asked for, in `sequences/00/depth_2/` with the same encodings as above.
//!
//! Netpbm (`--ppm`): binary P6 (8-bit RGB) and P5 with maxval 65535 (16-bit, big-endian as the
//! Netpbm specification requires), readable by a C program without an image library.

use std::fs;
use std::path::{Path, PathBuf};

use super::{SyntheticFrame, SyntheticStreet};
use crate::error::{Error, Result};
use crate::geometry::Se3;

/// TUM's depth scale: stored value = metres x 5000.
pub const TUM_DEPTH_SCALE: f32 = 5000.0;

/// Directory layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// TUM RGB-D-like (with `intrinsics.txt`).
    Tum,
    /// KITTI odometry (sequence 00).
    Kitti,
}

/// Image file format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    /// PNG (8-bit RGB, 16-bit grey depth).
    Png,
    /// Binary Netpbm: PPM (P6) colour, PGM (P5, 16-bit) depth.
    Netpbm,
}

/// Which depth files to write.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DepthFormat {
    /// No depth.
    None,
    /// 16-bit, TUM-scaled (PNG or PGM per [`ImageFormat`]).
    Scaled16,
    /// Raw little-endian f32 metres (`.f32`).
    Float32,
    /// Both of the above.
    Both,
}

/// What to write.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WriteOptions {
    /// Directory layout.
    pub layout: Layout,
    /// Image format.
    pub image_format: ImageFormat,
    /// Depth files.
    pub depth: DepthFormat,
}

impl Default for WriteOptions {
    fn default() -> Self {
        Self {
            layout: Layout::Tum,
            image_format: ImageFormat::Png,
            depth: DepthFormat::Both,
        }
    }
}

fn create_dir(p: &Path) -> Result<()> {
    fs::create_dir_all(p).map_err(|e| Error::io(p, e))
}

fn write_file(p: &Path, bytes: &[u8]) -> Result<()> {
    fs::write(p, bytes).map_err(|e| Error::io(p, e))
}

fn write_text(p: &Path, text: &str) -> Result<()> {
    write_file(p, text.as_bytes())
}

/// The 16-bit TUM encoding of a depth: 0 for sky, non-finite or out-of-range values.
pub fn depth_to_u16(depth_m: f32) -> u16 {
    let v = (depth_m * TUM_DEPTH_SCALE).round();
    if v.is_finite() && v >= 1.0 && v <= f32::from(u16::MAX) {
        v as u16
    } else {
        0
    }
}

/// Binary PPM (P6) bytes of an RGB image.
pub fn ppm_bytes(img: &image::RgbImage) -> Vec<u8> {
    let mut out = format!("P6\n{} {}\n255\n", img.width(), img.height()).into_bytes();
    out.extend_from_slice(img.as_raw());
    out
}

/// Binary 16-bit PGM (P5, maxval 65535, big-endian samples).
pub fn pgm16_bytes(width: u32, height: u32, samples: &[u16]) -> Vec<u8> {
    let mut out = format!("P5\n{width} {height}\n65535\n").into_bytes();
    for s in samples {
        out.extend_from_slice(&s.to_be_bytes());
    }
    out
}

fn save_rgb(frame: &SyntheticFrame, dir: &Path, fmt: ImageFormat) -> Result<String> {
    let name = match fmt {
        ImageFormat::Png => format!("{:06}.png", frame.index),
        ImageFormat::Netpbm => format!("{:06}.ppm", frame.index),
    };
    let path = dir.join(&name);
    match fmt {
        ImageFormat::Png => frame.rgb.save(&path).map_err(|e| Error::Image {
            path: path.clone(),
            reason: e.to_string(),
        })?,
        ImageFormat::Netpbm => write_file(&path, &ppm_bytes(&frame.rgb))?,
    }
    Ok(name)
}

/// Writes the depth files of one frame; returns the name to list in an index.
fn save_depth(
    frame: &SyntheticFrame,
    dir: &Path,
    fmt: ImageFormat,
    depth: DepthFormat,
) -> Result<Option<String>> {
    let (w, h) = (frame.rgb.width(), frame.rgb.height());
    let mut listed = None;
    if matches!(depth, DepthFormat::Float32 | DepthFormat::Both) {
        let name = format!("{:06}.f32", frame.index);
        let bytes: Vec<u8> = frame.depth_m.iter().flat_map(|d| d.to_le_bytes()).collect();
        write_file(&dir.join(&name), &bytes)?;
        listed = Some(name);
    }
    if matches!(depth, DepthFormat::Scaled16 | DepthFormat::Both) {
        let samples: Vec<u16> = frame.depth_m.iter().map(|&d| depth_to_u16(d)).collect();
        let name = match fmt {
            ImageFormat::Png => {
                let name = format!("{:06}.png", frame.index);
                let path = dir.join(&name);
                let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w, h, samples)
                    .ok_or_else(|| {
                        Error::size_mismatch("depth image", w * h, frame.depth_m.len())
                    })?;
                img.save(&path).map_err(|e| Error::Image {
                    path: path.clone(),
                    reason: e.to_string(),
                })?;
                name
            }
            ImageFormat::Netpbm => {
                let name = format!("{:06}.pgm", frame.index);
                write_file(&dir.join(&name), &pgm16_bytes(w, h, &samples))?;
                name
            }
        };
        listed = Some(name);
    }
    Ok(listed)
}

/// `v` in C's `%.{prec}e` style (`7.188560e+02`), as the KITTI files are written; Rust's `{:e}`
/// would write `7.188560e2`.
fn c_sci(v: f64, prec: usize) -> String {
    let s = format!("{v:.prec$e}");
    match s.split_once('e') {
        Some((mantissa, exp)) => {
            let (sign, digits) = match exp.strip_prefix('-') {
                Some(d) => ('-', d),
                None => ('+', exp),
            };
            format!("{mantissa}e{sign}{digits:0>2}")
        }
        None => s,
    }
}

/// One TUM trajectory line: `timestamp tx ty tz qx qy qz qw`.
fn tum_pose_line(t_s: f64, t_wc: &Se3) -> String {
    let p = t_wc.translation;
    let [qw, qx, qy, qz] = t_wc.rotation.quaternion_wxyz();
    format!(
        "{t_s:.6} {:.9} {:.9} {:.9} {qx:.12} {qy:.12} {qz:.12} {qw:.12}\n",
        p.x, p.y, p.z
    )
}

/// Writes every frame of `street` under `out` (created if needed). `progress(done, total)` is
/// called after each frame.
pub fn write_sequence(
    street: &SyntheticStreet,
    out: &Path,
    opts: &WriteOptions,
    mut progress: impl FnMut(usize, usize),
) -> Result<()> {
    let k = street.intrinsics();
    let n = street.len();
    let (rgb_dir, depth_dir): (PathBuf, PathBuf) = match opts.layout {
        Layout::Tum => (out.join("rgb"), out.join("depth")),
        Layout::Kitti => {
            let seq = out.join("sequences").join("00");
            (seq.join("image_2"), seq.join("depth_2"))
        }
    };
    create_dir(&rgb_dir)?;
    if opts.depth != DepthFormat::None {
        create_dir(&depth_dir)?;
    }
    let scene = street.config().scene.name();
    let mut rgb_index = format!("# color images (synthetic {scene})\n# timestamp filename\n");
    let mut depth_index = format!("# depth maps (synthetic {scene})\n# timestamp filename\n");
    let mut gt = format!(
        "# ground truth trajectory (synthetic {scene}, camera-to-world, world z up)\n\
         # timestamp tx ty tz qx qy qz qw\n",
    );
    let mut times = String::new();
    let mut poses = String::new();
    let t_c0w = street.t_cw(0)?;
    for i in 0..n {
        let frame = street.render(i)?;
        let t_s = frame.timestamp.as_secs_f64();
        let rgb_name = save_rgb(&frame, &rgb_dir, opts.image_format)?;
        let depth_name = if opts.depth == DepthFormat::None {
            None
        } else {
            save_depth(&frame, &depth_dir, opts.image_format, opts.depth)?
        };
        let t_wc = street.t_wc(i)?;
        match opts.layout {
            Layout::Tum => {
                rgb_index.push_str(&format!("{t_s:.6} rgb/{rgb_name}\n"));
                if let Some(d) = depth_name {
                    depth_index.push_str(&format!("{t_s:.6} depth/{d}\n"));
                }
                gt.push_str(&tum_pose_line(t_s, &t_wc));
            }
            Layout::Kitti => {
                times.push_str(&c_sci(t_s, 6));
                times.push('\n');
                let rel = (t_c0w * t_wc).to_rows_3x4();
                let line: Vec<String> = rel.iter().map(|&v| c_sci(v, 9)).collect();
                poses.push_str(&line.join(" "));
                poses.push('\n');
            }
        }
        progress(i + 1, n);
    }
    match opts.layout {
        Layout::Tum => {
            write_text(&out.join("rgb.txt"), &rgb_index)?;
            if opts.depth != DepthFormat::None {
                write_text(&out.join("depth.txt"), &depth_index)?;
            }
            write_text(&out.join("groundtruth.txt"), &gt)?;
            write_text(
                &out.join("intrinsics.txt"),
                &format!(
                    "{} {} {} {} {} {}\n",
                    k.fx, k.fy, k.cx, k.cy, k.width, k.height
                ),
            )?;
        }
        Layout::Kitti => {
            let seq = out.join("sequences").join("00");
            let p = format!(
                "{} 0 {} 0 0 {} {} 0 0 0 1 0",
                c_sci(k.fx, 12),
                c_sci(k.cx, 12),
                c_sci(k.fy, 12),
                c_sci(k.cy, 12)
            );
            let calib: String = (0..4).map(|c| format!("P{c}: {p}\n")).collect();
            write_text(&seq.join("calib.txt"), &calib)?;
            write_text(&seq.join("times.txt"), &times)?;
            let poses_dir = out.join("poses");
            create_dir(&poses_dir)?;
            write_text(&poses_dir.join("00.txt"), &poses)?;
        }
    }
    tracing::info!(frames = n, out = %out.display(), "synthetic sequence written");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::synthetic::SyntheticConfig;
    use crate::geometry::So3;
    use nalgebra::Vector3;

    fn tiny() -> SyntheticStreet {
        SyntheticStreet::new(SyntheticConfig {
            width: 32,
            height: 20,
            frames: 3,
            seed: 5,
            ..SyntheticConfig::default()
        })
        .expect("config")
    }

    fn numbers(line: &str) -> Vec<f64> {
        line.split_whitespace()
            .filter_map(|t| t.parse().ok())
            .collect()
    }

    fn data_lines(text: &str) -> Vec<&str> {
        text.lines().filter(|l| !l.starts_with('#')).collect()
    }

    #[test]
    fn scientific_format_matches_c() {
        assert_eq!(c_sci(718.856, 6), "7.188560e+02");
        assert_eq!(c_sci(0.1, 6), "1.000000e-01");
        assert_eq!(c_sci(0.0, 6), "0.000000e+00");
        assert_eq!(c_sci(-1.5e-120, 2), "-1.50e-120");
    }

    #[test]
    fn depth_encoding_follows_tum() {
        assert_eq!(depth_to_u16(1.0), 5000);
        assert_eq!(depth_to_u16(0.00005), 0, "rounds to 0: no return");
        assert_eq!(depth_to_u16(f32::INFINITY), 0);
        assert_eq!(depth_to_u16(f32::NAN), 0);
        assert_eq!(depth_to_u16(13.107), 65535);
        assert_eq!(depth_to_u16(13.2), 0, "beyond 16 bits");
    }

    #[test]
    fn tum_layout_round_trips() {
        let street = tiny();
        let dir = tempfile::tempdir().expect("tempdir");
        let mut calls = 0;
        write_sequence(
            &street,
            dir.path(),
            &WriteOptions::default(),
            |done, total| {
                calls += 1;
                assert_eq!((done, total), (calls, 3));
            },
        )
        .expect("write");
        let read = |p: &str| fs::read_to_string(dir.path().join(p)).expect(p);
        let rgb_lines = read("rgb.txt");
        let rgb_lines = data_lines(&rgb_lines);
        let gt = read("groundtruth.txt");
        let gt = data_lines(&gt);
        let depth_lines = read("depth.txt");
        let depth_lines = data_lines(&depth_lines);
        assert_eq!((rgb_lines.len(), gt.len(), depth_lines.len()), (3, 3, 3));
        for i in 0..3 {
            let frame = street.render(i).expect("render");
            assert_eq!(
                rgb_lines[i],
                format!("{:.6} rgb/{i:06}.png", 0.1 * i as f64)
            );
            assert_eq!(
                depth_lines[i],
                format!("{:.6} depth/{i:06}.png", 0.1 * i as f64)
            );
            let png = image::open(dir.path().join(format!("rgb/{i:06}.png")))
                .expect("png")
                .to_rgb8();
            assert_eq!(png.as_raw(), frame.rgb.as_raw());
            let d16 = image::open(dir.path().join(format!("depth/{i:06}.png"))).expect("depth");
            let d16 = d16.as_luma16().expect("16-bit grey");
            for (v, d) in d16.as_raw().iter().zip(&frame.depth_m) {
                assert_eq!(*v, depth_to_u16(*d));
            }
            let raw = fs::read(dir.path().join(format!("depth/{i:06}.f32"))).expect("f32");
            let back: Vec<f32> = raw
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            assert_eq!(back.len(), frame.depth_m.len());
            assert!(
                back.iter()
                    .zip(&frame.depth_m)
                    .all(|(a, b)| a.to_bits() == b.to_bits())
            );
            // Ground truth: camera-to-world, quaternion x y z w.
            let v = numbers(gt[i]);
            assert_eq!(v.len(), 8);
            let t_wc = street.t_wc(i).expect("pose");
            let q = So3::from_quaternion_wxyz([v[7], v[4], v[5], v[6]]).expect("q");
            let back = Se3::new(q, Vector3::new(v[1], v[2], v[3]));
            assert!((back.inverse() * t_wc).log().norm() < 1e-8, "frame {i}");
        }
        let k = numbers(&read("intrinsics.txt"));
        let ki = street.intrinsics();
        assert_eq!(k, vec![ki.fx, ki.fy, ki.cx, ki.cy, 32.0, 20.0]);
    }

    #[test]
    fn netpbm_frames_are_readable_without_a_library() {
        let street = tiny();
        let dir = tempfile::tempdir().expect("tempdir");
        let opts = WriteOptions {
            image_format: ImageFormat::Netpbm,
            depth: DepthFormat::Scaled16,
            ..WriteOptions::default()
        };
        write_sequence(&street, dir.path(), &opts, |_, _| {}).expect("write");
        let index = fs::read_to_string(dir.path().join("rgb.txt")).expect("index");
        assert!(data_lines(&index)[1].ends_with("rgb/000001.ppm"));
        let depth_index = fs::read_to_string(dir.path().join("depth.txt")).expect("index");
        assert!(data_lines(&depth_index)[1].ends_with("depth/000001.pgm"));
        let frame = street.render(1).expect("render");
        let ppm = fs::read(dir.path().join("rgb/000001.ppm")).expect("ppm");
        let header = b"P6\n32 20\n255\n";
        assert_eq!(&ppm[..header.len()], header);
        assert_eq!(&ppm[header.len()..], frame.rgb.as_raw().as_slice());
        let pgm = fs::read(dir.path().join("depth/000001.pgm")).expect("pgm");
        let header = b"P5\n32 20\n65535\n";
        assert_eq!(&pgm[..header.len()], header);
        let samples: Vec<u16> = pgm[header.len()..]
            .chunks_exact(2)
            .map(|b| u16::from_be_bytes([b[0], b[1]]))
            .collect();
        let expected: Vec<u16> = frame.depth_m.iter().map(|&d| depth_to_u16(d)).collect();
        assert_eq!(samples, expected);
        assert!(!dir.path().join("depth/000001.f32").exists());
    }

    #[test]
    fn kitti_layout_is_relative_to_the_first_camera() {
        let street = tiny();
        let dir = tempfile::tempdir().expect("tempdir");
        let opts = WriteOptions {
            layout: Layout::Kitti,
            depth: DepthFormat::None,
            ..WriteOptions::default()
        };
        write_sequence(&street, dir.path(), &opts, |_, _| {}).expect("write");
        let seq = dir.path().join("sequences/00");
        for i in 0..3 {
            assert!(seq.join(format!("image_2/{i:06}.png")).is_file());
        }
        assert!(!seq.join("depth_2").exists());
        let poses = fs::read_to_string(dir.path().join("poses/00.txt")).expect("poses");
        let lines: Vec<&str> = poses.lines().collect();
        assert_eq!(lines.len(), 3);
        let first = numbers(lines[0]);
        let identity = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        assert!(
            first
                .iter()
                .zip(identity)
                .all(|(a, b)| (a - b).abs() < 1e-9)
        );
        let v = numbers(lines[2]);
        let rows: [f64; 12] = v.try_into().expect("12 numbers");
        let t_w0_c2 = Se3::from_rows_3x4(&rows).expect("pose");
        let expected = street.t_cw(0).expect("pose") * street.t_wc(2).expect("pose");
        assert!((t_w0_c2.inverse() * expected).log().norm() < 1e-8);
        // The car drives forward: camera 2 lies ahead (+z) of camera 0.
        assert!(t_w0_c2.translation.z > 0.5);
        let calib = fs::read_to_string(seq.join("calib.txt")).expect("calib");
        let k = street.intrinsics();
        for (c, line) in calib.lines().enumerate() {
            assert!(line.starts_with(&format!("P{c}: ")));
            let p = numbers(&line[4..]);
            let expected = [
                k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
            ];
            assert!(
                p.iter()
                    .zip(expected)
                    .all(|(a, b)| (a - b).abs() < 1e-9 * b.abs().max(1.0))
            );
        }
        let times = fs::read_to_string(seq.join("times.txt")).expect("times");
        let t: Vec<f64> = times
            .lines()
            .filter_map(|l| l.trim().parse().ok())
            .collect();
        assert_eq!(t, vec![0.0, 0.1, 0.2]);
    }

    #[test]
    fn unwritable_output_names_the_path() {
        let street = tiny();
        let dir = tempfile::tempdir().expect("tempdir");
        let blocker = dir.path().join("file");
        fs::write(&blocker, b"x").expect("write");
        let err = write_sequence(&street, &blocker, &WriteOptions::default(), |_, _| {})
            .expect_err("a file is not a directory");
        assert!(err.to_string().contains("file"), "{err}");
    }
}
