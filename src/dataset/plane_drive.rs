//! A plane-dominated drive: one slanted, textured plane passing sideways in front of the camera,
//! with exact ground truth.
//!
//! Why it exists: where a single plane fills the view (a highway's road surface, a wall passed
//! close by), two-view geometry degenerates. The essential matrix of a planar scene has two
//! nearly equally scoring decompositions (the planar ambiguity), and with little parallax a
//! five-point RANSAC may pick the rotated one; a tracker then turns where the truth does not.
//! This proxy makes that case small and exact: the camera translates along its own x axis
//! (no rotation at all), 0.1 m per frame at 10 Hz, past a plane 3-9 m away whose normal is tilted
//! 35 degrees about y and 20 degrees about x, so depth varies across the image but every pixel sees
//! the plane.
//!
//! The texture is coherent value noise (several octaves, band-limited by the pixel footprint)
//! in the plane's own metric coordinates, so it moves rigidly with the plane; colour is the mean
//! of `3 x 3` stratified rays per pixel. The world frame is camera 0's (OpenCV axes).

use image::{Rgb, RgbImage};
use nalgebra::{Matrix3, Vector3};

use super::calibration::Calibration;
use super::sequence::{FrameInfo, Sequence, index_error};
use crate::error::{Error, Result};
use crate::geometry::{Intrinsics, Se3, So3};
use crate::rng::mix64;
use crate::time::Timestamp;

/// Configuration of a [`PlaneDrive`].
#[derive(Debug, Clone, PartialEq)]
pub struct PlaneDriveConfig {
    /// Image width, pixels (16 ..= 4096).
    pub width: u32,
    /// Image height, pixels (16 ..= 4096).
    pub height: u32,
    /// Number of frames (2 ..= 10000).
    pub frames: usize,
    /// Seed of the texture.
    pub seed: u64,
    /// Camera step along its x axis per frame, m (0 < step <= 2).
    pub step_m: f64,
    /// Frame rate, Hz.
    pub frame_rate_hz: f64,
}

impl Default for PlaneDriveConfig {
    /// 160 x 96, 30 frames, 0.1 m per frame at 10 Hz (a 2.9 m path).
    fn default() -> Self {
        Self {
            width: 160,
            height: 96,
            frames: 30,
            seed: 0,
            step_m: 0.1,
            frame_rate_hz: 10.0,
        }
    }
}

/// Distance of the plane from camera 0 along its optical axis, m.
const PLANE_DEPTH_M: f64 = 5.0;
/// Tilt of the plane's normal about the camera's y and x axes, degrees.
const PLANE_TILT_DEG: (f64, f64) = (35.0, 20.0);
/// Horizontal field of view, degrees.
const HFOV_DEG: f64 = 68.0;
/// Wavelength of the coarsest texture octave, m.
const TEXTURE_WAVELENGTH_M: f64 = 0.9;
/// Octaves of the texture (each halves the wavelength).
const TEXTURE_OCTAVES: u32 = 6;
/// Rays per pixel side.
const SUPERSAMPLING: u32 = 3;

/// The plane-dominated drive as a [`Sequence`].
#[derive(Debug, Clone)]
pub struct PlaneDrive {
    config: PlaneDriveConfig,
    intrinsics: Intrinsics,
    /// Unit normal of the plane (world = camera 0 frame), pointing towards the cameras.
    normal_w: Vector3<f64>,
    /// A point of the plane.
    origin_w: Vector3<f64>,
    /// Two orthonormal in-plane directions, the texture's axes.
    axes_w: [Vector3<f64>; 2],
}

impl PlaneDrive {
    /// Checks the configuration and sets the scene up.
    pub fn new(config: PlaneDriveConfig) -> Result<Self> {
        if !(16..=4096).contains(&config.width) || !(16..=4096).contains(&config.height) {
            return Err(Error::invalid(
                "plane_drive.width/height",
                format!("{}x{} is outside 16..=4096", config.width, config.height),
            ));
        }
        if !(2..=10_000).contains(&config.frames) {
            return Err(Error::invalid(
                "plane_drive.frames",
                format!("{} is outside 2..=10000", config.frames),
            ));
        }
        if !(config.step_m > 0.0 && config.step_m <= 2.0) {
            return Err(Error::invalid(
                "plane_drive.step_m",
                format!("{} is outside (0, 2]", config.step_m),
            ));
        }
        if !(config.frame_rate_hz.is_finite() && (1.0..=100.0).contains(&config.frame_rate_hz)) {
            return Err(Error::invalid(
                "plane_drive.frame_rate_hz",
                format!("{} is outside [1, 100]", config.frame_rate_hz),
            ));
        }
        let (w, h) = (config.width as f64, config.height as f64);
        let fx = 0.5 * w / (0.5 * HFOV_DEG.to_radians()).tan();
        let intrinsics = Intrinsics::new(fx, fx, 0.5 * w, 0.5 * h, config.width, config.height)?;
        let (yaw, pitch) = (PLANE_TILT_DEG.0.to_radians(), PLANE_TILT_DEG.1.to_radians());
        let tilt: Matrix3<f64> = (So3::exp(&Vector3::new(0.0, yaw, 0.0))
            * So3::exp(&Vector3::new(pitch, 0.0, 0.0)))
        .matrix()
        .clone_owned();
        // A fronto-parallel plane faces the camera with normal -z; the tilt turns it.
        let normal_w = tilt * Vector3::new(0.0, 0.0, -1.0);
        let axes_w = [tilt * Vector3::x(), tilt * Vector3::y()];
        let drive = Self {
            intrinsics,
            normal_w,
            origin_w: Vector3::new(0.0, 0.0, PLANE_DEPTH_M),
            axes_w,
            config,
        };
        // Every ray of every frame must meet the plane in front of the camera (the scene has
        // nothing else); checked at the four corners of the first and last frames.
        for index in [0, drive.config.frames - 1] {
            for (u, v) in [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)] {
                if drive.depth_at(index, u, v).is_none() {
                    return Err(Error::invalid(
                        "plane_drive",
                        format!("frame {index} pixel ({u}, {v}) misses the plane"),
                    ));
                }
            }
        }
        Ok(drive)
    }

    /// The configuration.
    pub fn config(&self) -> &PlaneDriveConfig {
        &self.config
    }

    /// World-from-camera pose of frame `index`: a pure translation along x.
    pub fn t_wc(&self, index: usize) -> Se3 {
        Se3::new(
            So3::identity(),
            Vector3::new(self.config.step_m * index as f64, 0.0, 0.0),
        )
    }

    /// z-depth (m) of the ray through image point `(u, v)` of frame `index`, `None` when it
    /// misses the plane.
    pub fn depth_at(&self, index: usize, u: f64, v: f64) -> Option<f64> {
        let ray_c = self.ray(u, v);
        let centre = self.t_wc(index).translation;
        let t = self.hit(&centre, &ray_c)?;
        Some(t * ray_c.z)
    }

    /// Camera-frame ray direction (z = 1) through `(u, v)`.
    fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        let k = &self.intrinsics;
        Vector3::new((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0)
    }

    /// Ray parameter where `centre + t d` meets the plane (cameras never rotate, so camera and
    /// world directions coincide).
    fn hit(&self, centre: &Vector3<f64>, d: &Vector3<f64>) -> Option<f64> {
        let denom = self.normal_w.dot(d);
        if denom.abs() < 1e-9 {
            return None;
        }
        let t = self.normal_w.dot(&(self.origin_w - centre)) / denom;
        (t > 1e-6).then_some(t)
    }

    /// Texture colour at plane coordinates `(a, b)` (m), band-limited for a footprint of
    /// `footprint_m`.
    fn colour(&self, a: f64, b: f64, footprint_m: f64) -> [f64; 3] {
        let seed = self.config.seed;
        let luma = fbm(
            seed,
            a / TEXTURE_WAVELENGTH_M,
            b / TEXTURE_WAVELENGTH_M,
            footprint_m,
        );
        // A slow second noise tints the surface, so the three channels are not copies.
        let tint = value_noise(seed ^ 0x5eed, a / 3.1, b / 3.1) - 0.5;
        let l = 0.15 + 0.7 * luma;
        [
            (l * (1.0 + 0.25 * tint)).clamp(0.0, 1.0),
            l.clamp(0.0, 1.0),
            (l * (1.0 - 0.25 * tint)).clamp(0.0, 1.0),
        ]
    }

    /// Renders frame `index` (mean of `3 x 3` stratified rays per pixel).
    pub fn render(&self, index: usize) -> Result<RgbImage> {
        if index >= self.config.frames {
            return Err(index_error(index, self.config.frames, &self.description()));
        }
        let centre = self.t_wc(index).translation;
        let (w, h) = (self.config.width, self.config.height);
        let n = SUPERSAMPLING;
        let mut img = RgbImage::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let mut sum = [0.0; 3];
                for sy in 0..n {
                    for sx in 0..n {
                        let u = x as f64 + (sx as f64 + 0.5) / n as f64;
                        let v = y as f64 + (sy as f64 + 0.5) / n as f64;
                        let d = self.ray(u, v);
                        let t = self.hit(&centre, &d).ok_or_else(|| {
                            Error::invalid(
                                "plane_drive",
                                format!("frame {index} pixel ({x}, {y}) misses the plane"),
                            )
                        })?;
                        let p = centre + d * t - self.origin_w;
                        // One pixel's footprint on the plane: distance x pixel angle / obliquity.
                        let cos = (self.normal_w.dot(&d) / d.norm()).abs().max(0.05);
                        let footprint_m = t * d.norm() / self.intrinsics.fx / cos;
                        let c = self.colour(
                            p.dot(&self.axes_w[0]),
                            p.dot(&self.axes_w[1]),
                            footprint_m,
                        );
                        for (s, c) in sum.iter_mut().zip(c) {
                            *s += c;
                        }
                    }
                }
                let px = sum.map(|s| (s / (n * n) as f64 * 255.0).round().clamp(0.0, 255.0) as u8);
                img.put_pixel(x, y, Rgb(px));
            }
        }
        Ok(img)
    }
}

/// Value noise on the unit lattice: hashed values in [0, 1], interpolated with a quintic fade.
fn value_noise(seed: u64, x: f64, y: f64) -> f64 {
    let (xf, yf) = (x.floor(), y.floor());
    let (ix, iy) = (xf as i64, yf as i64);
    let fade = |t: f64| t * t * t * (t * (t * 6.0 - 15.0) + 10.0);
    let (fx, fy) = (fade(x - xf), fade(y - yf));
    let value = |cx: i64, cy: i64| {
        let h = mix64(mix64(seed ^ (cx as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)) ^ (cy as u64));
        (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    };
    let top = value(ix, iy) + (value(ix + 1, iy) - value(ix, iy)) * fx;
    let bottom = value(ix, iy + 1) + (value(ix + 1, iy + 1) - value(ix, iy + 1)) * fx;
    top + (bottom - top) * fy
}

/// Fractal sum of value noise in lattice units of the coarsest octave (wavelength
/// [`TEXTURE_WAVELENGTH_M`]); an octave finer than twice the footprint fades out (it would alias).
fn fbm(seed: u64, x: f64, y: f64, footprint_m: f64) -> f64 {
    let (mut sum, mut norm) = (0.0, 0.0);
    let mut amplitude = 1.0;
    for octave in 0..TEXTURE_OCTAVES {
        let frequency = (1u64 << octave) as f64;
        let wavelength_m = TEXTURE_WAVELENGTH_M / frequency;
        let weight = ((wavelength_m / footprint_m - 1.0).clamp(0.0, 1.0)) * amplitude;
        // Each octave is offset so lattices of different octaves never line up.
        let offset = 0.37 * octave as f64;
        let octave_seed = mix64(seed.wrapping_add(octave as u64));
        sum += weight
            * (value_noise(octave_seed, x * frequency + offset, y * frequency - offset) - 0.5);
        norm += amplitude;
        amplitude *= 0.6;
    }
    // Contrast-stretched around 0.5: the sum of centred octaves stays well inside +-0.5.
    (0.5 + 1.6 * sum / norm).clamp(0.0, 1.0)
}

impl Sequence for PlaneDrive {
    fn description(&self) -> String {
        format!(
            "plane drive ({} frames, {}x{})",
            self.config.frames, self.config.width, self.config.height
        )
    }

    fn len(&self) -> usize {
        self.config.frames
    }

    fn calibration(&self) -> Calibration {
        Calibration::pinhole(self.intrinsics)
    }

    fn has_ground_truth(&self) -> bool {
        true
    }

    fn info(&self, index: usize) -> Result<FrameInfo> {
        if index >= self.config.frames {
            return Err(index_error(index, self.config.frames, &self.description()));
        }
        let period_ns = 1e9 / self.config.frame_rate_hz;
        Ok(FrameInfo {
            source_index: index,
            timestamp: Timestamp::from_nanos((index as f64 * period_ns).round() as i64),
            ground_truth_t_cw: Some(self.t_wc(index).inverse()),
        })
    }

    fn image(&self, index: usize) -> Result<RgbImage> {
        self.render(index)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn drive() -> PlaneDrive {
        PlaneDrive::new(PlaneDriveConfig::default()).unwrap()
    }

    /// The depth of a pixel matches the closed form for a plane `n . X = n . P0` seen from a
    /// camera at `C` with identity rotation: `z = n . (P0 - C) / (n . d)` for `d = K^-1 (u, v, 1)`.
    #[test]
    fn depth_matches_the_plane_in_closed_form() {
        let s = drive();
        let n = s.normal_w;
        for (index, u, v) in [(0, 80.0, 48.0), (29, 3.0, 90.0), (10, 150.0, 5.0)] {
            let k = s.intrinsics;
            let d = Vector3::new((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0);
            let c = Vector3::new(0.1 * index as f64, 0.0, 0.0);
            let expected = n.dot(&(Vector3::new(0.0, 0.0, 5.0) - c)) / n.dot(&d);
            let z = s.depth_at(index, u, v).unwrap();
            assert!((z - expected).abs() < 1e-9, "{z} vs {expected}");
            assert!(
                (2.0..12.0).contains(&z),
                "depth {z} m outside the intended 3-9 m band"
            );
        }
        // The centre pixel of frame 0 sees the plane's origin.
        assert!((s.depth_at(0, 80.0, 48.0).unwrap() - 5.0).abs() < 1e-9);
    }

    /// A point of the plane keeps its colour from frame to frame: it moves rigidly with the plane
    /// (the photometric constancy the tracker relies on), checked by reprojecting frame 0's
    /// centre pixel into frame 5 with the true geometry.
    #[test]
    fn texture_moves_with_the_plane() {
        let s = drive();
        let (i0, i1) = (s.render(0).unwrap(), s.render(5).unwrap());
        let k = s.intrinsics;
        let mut diffs = Vec::new();
        for (u, v) in [(60.5, 40.5), (80.5, 48.5), (100.5, 60.5), (70.5, 30.5)] {
            let z = s.depth_at(0, u, v).unwrap();
            let x_w = Vector3::new((u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z);
            let x_c = x_w - Vector3::new(0.5, 0.0, 0.0);
            let (u1, v1) = (k.fx * x_c.x / x_c.z + k.cx, k.fy * x_c.y / x_c.z + k.cy);
            let a = i0.get_pixel(u as u32, v as u32).0;
            let b = i1.get_pixel(u1 as u32, v1 as u32).0;
            diffs.push((a[1] as i32 - b[1] as i32).abs());
        }
        // Nearest-pixel lookups on a band-limited texture: small, never a different pattern.
        assert!(diffs.iter().all(|&d| d < 40), "{diffs:?}");
        // And the image has texture at all (not a flat plane).
        let g: Vec<f64> = i0.pixels().map(|p| p.0[1] as f64).collect();
        let mean = g.iter().sum::<f64>() / g.len() as f64;
        let sd = (g.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / g.len() as f64).sqrt();
        assert!(sd > 15.0, "texture contrast {sd}");
    }

    #[test]
    fn same_seed_same_bytes_and_bad_configs_are_refused() {
        assert_eq!(drive().render(3).unwrap(), drive().render(3).unwrap());
        let other = PlaneDrive::new(PlaneDriveConfig {
            seed: 1,
            ..PlaneDriveConfig::default()
        })
        .unwrap();
        assert_ne!(drive().render(3).unwrap(), other.render(3).unwrap());
        for bad in [
            PlaneDriveConfig {
                frames: 1,
                ..PlaneDriveConfig::default()
            },
            PlaneDriveConfig {
                step_m: f64::NAN,
                ..PlaneDriveConfig::default()
            },
            PlaneDriveConfig {
                width: 8,
                ..PlaneDriveConfig::default()
            },
        ] {
            assert!(PlaneDrive::new(bad).is_err());
        }
        assert!(drive().image(30).is_err());
        let info = drive().info(29).unwrap();
        assert_eq!(info.timestamp.nanos(), 2_900_000_000);
        let t_wc = info.ground_truth_t_cw.unwrap().inverse();
        assert!((t_wc.translation - Vector3::new(2.9, 0.0, 0.0)).norm() < 1e-12);
    }
}
