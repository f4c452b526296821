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
    let mut rgb_index = String::from("# color images (synthetic street)\n# timestamp filename\n");
    let mut depth_index = String::from("# depth maps (synthetic street)\n# timestamp filename\n");
    let mut gt = String::from(
        "# ground truth trajectory (synthetic street, camera-to-world, world z up)\n\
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
                times.push_str(&format!("{t_s:.6e}\n"));
                let rel = (t_c0w * t_wc).to_rows_3x4();
                let line: Vec<String> = rel.iter().map(|v| format!("{v:.9e}")).collect();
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
                "{:.12e} 0 {:.12e} 0 0 {:.12e} {:.12e} 0 0 0 1 0",
                k.fx, k.cx, k.fy, k.cy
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
