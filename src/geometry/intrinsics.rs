//! Pinhole camera intrinsics.
//!
//! Pixel convention (OpenCV's): the centre of the top-left pixel is at (0, 0), so pixel `(u, v)`
//! covers `[u - 0.5, u + 0.5) x [v - 0.5, v + 0.5)` and the image spans `[-0.5, width - 0.5)`.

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

    /// Projects a point in camera coordinates (z forward) to pixels. `None` when `z <= 0`.
    pub fn project(&self, p_c: &Vector3<f64>) -> Option<Vector2<f64>> {
        if p_c.z <= 0.0 {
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
