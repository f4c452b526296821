//! Pinhole camera intrinsics.
//!
//! # Pixel convention (OpenCV's)
//! The centre of the top-left pixel is at (0, 0), so pixel `(u, v)` covers
//! `[u - 0.5, u + 0.5) x [v - 0.5, v + 0.5)` and the image spans `[-0.5, width - 0.5)`.
//!
//! # Resizing (the half-pixel convention)
//! Resizing an image by `sx = new_width / width` maps pixel *areas*: the image's left edge `-0.5`
//! stays at `-0.5` and its right edge `width - 0.5` goes to `new_width - 0.5`. In pixel-centre
//! coordinates that is `u' = (u + 0.5) sx - 0.5`, hence `fx' = fx sx` and
//! `cx' = (cx + 0.5) sx - 0.5` (likewise for y). This is what area-averaging and bilinear
//! resizers with centre alignment (OpenCV `INTER_AREA`/`INTER_LINEAR`, PyTorch
//! `align_corners=False`) do; the naive `cx' = cx sx` is off by `(sx - 1) / 2` pixels.
//!
//! Distortion coefficients ([`super::distortion`]) act on normalised coordinates and are
//! unchanged by resizing or cropping.

use nalgebra::{Matrix3, Vector2, Vector3};

use crate::error::{Error, Result};

/// Pinhole intrinsics in pixels, with the image size they belong to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels (pixel-centre convention above).
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
}

impl Intrinsics {
    /// Validated constructor: focal lengths finite and > 0, principal point finite, size > 0.
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64, width: u32, height: u32) -> Result<Self> {
        let k = Self {
            fx,
            fy,
            cx,
            cy,
            width,
            height,
        };
        k.validate()?;
        Ok(k)
    }

    /// Checks the invariants of [`Intrinsics::new`].
    pub fn validate(&self) -> Result<()> {
        for (name, f) in [("fx", self.fx), ("fy", self.fy)] {
            if !(f.is_finite() && f > 0.0) {
                return Err(Error::invalid(
                    format!("intrinsics.{name}"),
                    format!("{f} is not > 0"),
                ));
            }
        }
        for (name, c) in [("cx", self.cx), ("cy", self.cy)] {
            if !c.is_finite() {
                return Err(Error::invalid(format!("intrinsics.{name}"), "not finite"));
            }
        }
        if self.width == 0 || self.height == 0 {
            return Err(Error::invalid(
                "intrinsics size",
                format!("{}x{} has a zero side", self.width, self.height),
            ));
        }
        Ok(())
    }

    /// The 3x3 camera matrix K.
    pub fn k_matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// The inverse of [`Intrinsics::k_matrix`], in closed form.
    pub fn inverse_k(&self) -> Matrix3<f64> {
        Matrix3::new(
            1.0 / self.fx,
            0.0,
            -self.cx / self.fx,
            0.0,
            1.0 / self.fy,
            -self.cy / self.fy,
            0.0,
            0.0,
            1.0,
        )
    }

    /// Normalised image coordinates `((u - cx)/fx, (v - cy)/fy)` of a pixel: the point on the
    /// `z = 1` plane it sees.
    pub fn to_normalized(&self, uv: &Vector2<f64>) -> Vector2<f64> {
        Vector2::new((uv.x - self.cx) / self.fx, (uv.y - self.cy) / self.fy)
    }

    /// The pixel of normalised coordinates `xy` (inverse of [`Intrinsics::to_normalized`]).
    pub fn from_normalized(&self, xy: &Vector2<f64>) -> Vector2<f64> {
        Vector2::new(self.fx * xy.x + self.cx, self.fy * xy.y + self.cy)
    }

    /// The intrinsics of the same camera with its image resized to `new_width x new_height`,
    /// under the half-pixel convention of the module docs: `fx' = fx sx`,
    /// `cx' = (cx + 0.5) sx - 0.5` with `sx = new_width / width` (likewise for y; `sx` and `sy`
    /// may differ). Errors on a zero size or invalid `self`.
    pub fn scaled(&self, new_width: u32, new_height: u32) -> Result<Self> {
        self.validate()?;
        if new_width == 0 || new_height == 0 {
            return Err(Error::invalid(
                "scaled intrinsics size",
                format!("{new_width}x{new_height} has a zero side"),
            ));
        }
        let sx = f64::from(new_width) / f64::from(self.width);
        let sy = f64::from(new_height) / f64::from(self.height);
        Self::new(
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            new_width,
            new_height,
        )
    }

    /// The intrinsics of the crop whose top-left pixel is `(x0, y0)` of this image and whose size
    /// is `width x height`: `cx' = cx - x0`, `cy' = cy - y0`. Errors when the crop is empty or
    /// does not lie inside the image.
    pub fn cropped(&self, x0: u32, y0: u32, width: u32, height: u32) -> Result<Self> {
        self.validate()?;
        let fits = |start: u32, len: u32, total: u32| {
            len > 0 && start.checked_add(len).is_some_and(|end| end <= total)
        };
        if !fits(x0, width, self.width) || !fits(y0, height, self.height) {
            return Err(Error::invalid(
                "crop",
                format!(
                    "{width}x{height} at ({x0}, {y0}) is empty or exceeds the {}x{} image",
                    self.width, self.height
                ),
            ));
        }
        Self::new(
            self.fx,
            self.fy,
            self.cx - f64::from(x0),
            self.cy - f64::from(y0),
            width,
            height,
        )
    }

    /// Projects a point in camera coordinates (z forward) to pixels. `None` when `z <= 0` or `z`
    /// is NaN.
    pub fn project(&self, p_c: &Vector3<f64>) -> Option<Vector2<f64>> {
        if p_c.z.is_nan() || p_c.z <= 0.0 {
            return None;
        }
        Some(Vector2::new(
            self.fx * p_c.x / p_c.z + self.cx,
            self.fy * p_c.y / p_c.z + self.cy,
        ))
    }

    /// The camera-frame point at depth `depth` (along z) seen at pixel `(u, v)`.
    pub fn unproject(&self, uv: &Vector2<f64>, depth: f64) -> Vector3<f64> {
        Vector3::new(
            (uv.x - self.cx) / self.fx * depth,
            (uv.y - self.cy) / self.fy * depth,
            depth,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> Intrinsics {
        Intrinsics::new(718.856, 710.2, 607.1928, 185.2157, 1241, 376).unwrap()
    }

    #[test]
    fn new_rejects_invalid_values() {
        assert!(Intrinsics::new(0.0, 1.0, 0.0, 0.0, 10, 10).is_err());
        assert!(Intrinsics::new(1.0, -1.0, 0.0, 0.0, 10, 10).is_err());
        assert!(Intrinsics::new(f64::NAN, 1.0, 0.0, 0.0, 10, 10).is_err());
        assert!(Intrinsics::new(1.0, 1.0, f64::INFINITY, 0.0, 10, 10).is_err());
        assert!(Intrinsics::new(1.0, 1.0, 0.0, 0.0, 0, 10).is_err());
        assert!(Intrinsics::new(1.0, 1.0, 0.0, 0.0, 10, 0).is_err());
    }

    #[test]
    fn project_unproject_round_trip() {
        let k = camera();
        for p in [
            Vector3::new(1.5, -0.4, 12.0),
            Vector3::new(-20.0, 3.0, 7.5),
            Vector3::new(0.0, 0.0, 0.1),
        ] {
            let uv = k.project(&p).unwrap();
            let back = k.unproject(&uv, p.z);
            assert!((back - p).norm() < 1e-12 * p.norm(), "{back} vs {p}");
            // K [x/z, y/z, 1] = [u, v, 1] and K^-1 undoes it.
            let h = k.k_matrix() * (p / p.z);
            assert!((h.x - uv.x).abs() < 1e-12 && (h.y - uv.y).abs() < 1e-12);
            let n = k.inverse_k() * Vector3::new(uv.x, uv.y, 1.0);
            assert!((n * p.z - p).norm() < 1e-12 * p.norm());
            assert!((k.to_normalized(&uv) - Vector2::new(p.x / p.z, p.y / p.z)).norm() < 1e-15);
            assert!((k.from_normalized(&k.to_normalized(&uv)) - uv).norm() < 1e-12);
        }
        assert!(
            (k.inverse_k() * k.k_matrix() - Matrix3::identity())
                .abs()
                .max()
                < 1e-15
        );
        assert!(k.project(&Vector3::new(1.0, 1.0, 0.0)).is_none());
        assert!(k.project(&Vector3::new(1.0, 1.0, -2.0)).is_none());
        assert!(k.project(&Vector3::new(1.0, 1.0, f64::NAN)).is_none());
    }

    #[test]
    fn scaling_maps_pixel_areas() {
        let k = camera();
        let half = k.scaled(620, 188).unwrap();
        let (sx, sy) = (620.0 / 1241.0, 188.0 / 376.0);
        // Closed form of the convention.
        assert!((half.fx - k.fx * sx).abs() < 1e-12);
        assert!((half.cx - ((k.cx + 0.5) * sx - 0.5)).abs() < 1e-12);
        assert!((half.cy - ((k.cy + 0.5) * sy - 0.5)).abs() < 1e-12);
        // A 3D point lands at the pixel-area-consistent position u' = (u + 0.5) s - 0.5.
        for p in [Vector3::new(1.5, -0.4, 12.0), Vector3::new(-9.0, 2.0, 5.0)] {
            let uv = k.project(&p).unwrap();
            let uv2 = half.project(&p).unwrap();
            assert!(
                (uv2.x - ((uv.x + 0.5) * sx - 0.5)).abs() < 1e-10,
                "{uv2} from {uv}"
            );
            assert!((uv2.y - ((uv.y + 0.5) * sy - 0.5)).abs() < 1e-10);
        }
        // The image edges map to the image edges: the ray through the left edge of the full image
        // passes through the left edge of the scaled one.
        let edge = k.unproject(&Vector2::new(-0.5, k.height as f64 - 0.5), 1.0);
        let e2 = half.project(&edge).unwrap();
        assert!(
            (e2.x + 0.5).abs() < 1e-10 && (e2.y - (188.0 - 0.5)).abs() < 1e-10,
            "{e2}"
        );
        // Exact 2x downscale of an even image: a 2x2 block of pixels (0..1) has its centre 0.5,
        // which lands on the centre 0 of the coarse pixel.
        let even = Intrinsics::new(100.0, 100.0, 31.5, 23.5, 64, 48).unwrap();
        let coarse = even.scaled(32, 24).unwrap();
        assert_eq!((coarse.cx, coarse.cy, coarse.fx), (15.5, 11.5, 50.0));
        // Scaling back up restores the original.
        let back = half.scaled(k.width, k.height).unwrap();
        for (a, b) in [
            (back.fx, k.fx),
            (back.fy, k.fy),
            (back.cx, k.cx),
            (back.cy, k.cy),
        ] {
            assert!((a - b).abs() < 1e-10, "{a} vs {b}");
        }
        assert!(k.scaled(0, 10).is_err());
        assert!(k.scaled(10, 0).is_err());
    }

    #[test]
    fn cropping_shifts_the_principal_point() {
        let k = camera();
        let c = k.cropped(100, 20, 800, 300).unwrap();
        assert_eq!((c.width, c.height), (800, 300));
        assert_eq!(
            (c.cx, c.cy, c.fx, c.fy),
            (k.cx - 100.0, k.cy - 20.0, k.fx, k.fy)
        );
        // Same 3D point, same pixel up to the offset.
        let p = Vector3::new(0.8, 0.3, 9.0);
        let (a, b) = (k.project(&p).unwrap(), c.project(&p).unwrap());
        assert!((a - b - Vector2::new(100.0, 20.0)).norm() < 1e-12);
        assert!(k.cropped(0, 0, k.width, k.height).is_ok());
        assert!(k.cropped(1, 0, k.width, k.height).is_err());
        assert!(k.cropped(0, 0, 0, 10).is_err());
        assert!(k.cropped(u32::MAX, 0, 2, 10).is_err());
    }
}
