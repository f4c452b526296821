//! A change of a monocular map's gauge: every world length multiplied by `scale` about a world
//! point `pivot_w` (`X' = s (X - p) + p`), rotations untouched.
//!
//! A monocular map is defined up to a similarity; once an observation (the camera's known
//! height above the road) says what its unit is in metres, the whole state - Gaussians, keyframe
//! and frame poses, motion model - moves by one such transform, so nothing changes relative to
//! anything else and every render stays the same. The pivot says which point keeps its place:
//! the world origin (the first keyframe's camera) for the first metric fix, the newest
//! keyframe's camera centre for the small corrections after it, so the live pose a consumer
//! reads does not jump.

use nalgebra::Vector3;

use super::se3::Se3;
use crate::error::{Error, Result};

/// `X' = scale (X - pivot_w) + pivot_w` on world points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaugeChange {
    /// Factor on every world length (> 0, finite).
    pub scale: f64,
    /// The world point that stays in place.
    pub pivot_w: Vector3<f64>,
}

impl GaugeChange {
    /// A change of `scale` about `pivot_w`.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] unless the scale is finite and positive and the pivot finite.
    pub fn new(scale: f64, pivot_w: Vector3<f64>) -> Result<Self> {
        if !(scale.is_finite() && scale > 0.0) {
            return Err(Error::invalid(
                "gauge change scale",
                format!("{scale} is not finite and > 0"),
            ));
        }
        if !pivot_w.iter().all(|v| v.is_finite()) {
            return Err(Error::invalid("gauge change pivot", "not finite"));
        }
        Ok(Self { scale, pivot_w })
    }

    /// The world point `x_w` in the new gauge.
    pub fn point(&self, x_w: &Vector3<f64>) -> Vector3<f64> {
        (x_w - self.pivot_w) * self.scale + self.pivot_w
    }

    /// The world point `x_w` (f32) in the new gauge.
    pub fn point_f32(&self, x_w: &[f32; 3]) -> [f32; 3] {
        let p = self.point(&Vector3::new(
            f64::from(x_w[0]),
            f64::from(x_w[1]),
            f64::from(x_w[2]),
        ));
        [p.x as f32, p.y as f32, p.z as f32]
    }

    /// A camera-from-world pose in the new gauge: the camera frame's lengths scale too, so
    /// `X'_c = s X_c` for every world point, i.e. `t' = s t + (s - 1) R p`.
    pub fn t_cw(&self, t_cw: &Se3) -> Se3 {
        let r_p = t_cw.rotation.act(&self.pivot_w);
        Se3::new(
            t_cw.rotation,
            t_cw.translation * self.scale + r_p * (self.scale - 1.0),
        )
    }

    /// A world-from-camera pose in the new gauge: the centre moves as a point, the rotation
    /// stays (the same change as [`Self::t_cw`], without inverting twice).
    pub fn t_wc(&self, t_wc: &Se3) -> Se3 {
        Se3::new(t_wc.rotation, self.point(&t_wc.translation))
    }

    /// `self` after `first` (apply `first`, then `self`) as one change.
    pub fn after(&self, first: &GaugeChange) -> GaugeChange {
        // s2 (s1 (X - p1) + p1 - p2) + p2 = s1 s2 X + [s2 (1 - s1) p1 + (1 - s2) p2]; the
        // combined pivot p solves (1 - s1 s2) p = that constant, unless s1 s2 = 1 (a pure
        // translation, which a gauge of this form cannot express: keep p1 then, exact when
        // the pivots agree).
        let s = self.scale * first.scale;
        let c =
            first.pivot_w * (self.scale * (1.0 - first.scale)) + self.pivot_w * (1.0 - self.scale);
        let denom = 1.0 - s;
        let pivot_w = if denom.abs() > 1e-12 {
            c / denom
        } else {
            first.pivot_w
        };
        GaugeChange { scale: s, pivot_w }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::So3;
    use nalgebra::Vector3;

    fn pose() -> Se3 {
        Se3::new(
            So3::exp(&Vector3::new(0.1, -0.3, 0.2)),
            Vector3::new(1.0, -2.0, 0.5),
        )
    }

    #[test]
    fn camera_frame_points_scale_by_the_factor() {
        let g = GaugeChange::new(2.5, Vector3::new(3.0, -1.0, 4.0)).unwrap();
        let t = pose();
        let t2 = g.t_cw(&t);
        for x in [Vector3::new(0.3, 2.0, -1.0), Vector3::new(-5.0, 1.0, 7.0)] {
            let before = t.transform_point(&x);
            let after = t2.transform_point(&g.point(&x));
            assert!((after - before * 2.5).norm() < 1e-12, "{after} vs {before}");
        }
    }

    #[test]
    fn the_pivot_stays_and_a_camera_there_keeps_its_pose() {
        let t = pose();
        let centre = t.inverse().translation;
        let g = GaugeChange::new(1.3, centre).unwrap();
        assert!((g.point(&centre) - centre).norm() < 1e-12);
        let t2 = g.t_cw(&t);
        assert!((t2.inverse().translation - centre).norm() < 1e-12);
        let t_wc = g.t_wc(&t.inverse());
        assert!((t_wc.translation - centre).norm() < 1e-12);
        assert!((t_wc.inverse().translation - t2.translation).norm() < 1e-12);
    }

    #[test]
    fn composition_equals_applying_both() {
        let a = GaugeChange::new(2.0, Vector3::new(1.0, 0.0, -2.0)).unwrap();
        let b = GaugeChange::new(0.7, Vector3::new(-3.0, 5.0, 1.0)).unwrap();
        let ab = b.after(&a);
        let x = Vector3::new(0.4, -0.2, 9.0);
        assert!((ab.point(&x) - b.point(&a.point(&x))).norm() < 1e-12);
        let t = pose();
        let both = b.t_cw(&a.t_cw(&t));
        let once = ab.t_cw(&t);
        assert!((both.translation - once.translation).norm() < 1e-12);
    }

    #[test]
    fn bad_factors_are_refused() {
        assert!(GaugeChange::new(0.0, Vector3::zeros()).is_err());
        assert!(GaugeChange::new(f64::NAN, Vector3::zeros()).is_err());
        assert!(GaugeChange::new(1.0, Vector3::new(f64::INFINITY, 0.0, 0.0)).is_err());
    }
}
