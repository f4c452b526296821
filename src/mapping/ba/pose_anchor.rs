//! The bundle adjustment's trust region around a keyframe's tracked pose.
//!
//! Why: the photometric loss is nearly flat along some directions of a keyframe's pose — on a
//! road seen ahead, translation along the optical axis changes little but the low-contrast
//! asphalt — and Adam's steps are normalised, so a tiny, biased gradient still moves the pose by
//! the full learning rate every iteration. Over a keyframe's three BA calls that slides it along
//! the road by a large part of a frame step, while the tracker's pose, whose PnP prior is pinned by
//! geometric consensus, was right. The anchor keeps every BA pose within the tracker's own trust
//! region of that pose ([`crate::tracking::gate`]): the centre at most `max_translation` from
//! the tracked centre, the rotation at most `max_rotation_rad` from the tracked rotation. Inside
//! the region the map's residuals decide as before; the pose is projected back onto its edge
//! after each step that leaves it, so the Gaussians co-adapt to a pose the tracker would accept.

use crate::geometry::{Se3, So3};

/// A pose a keyframe's BA pose may not leave by more than the limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseAnchor {
    /// The tracked camera-from-world pose.
    pub t_cw: Se3,
    /// Largest distance of the camera centre from the anchor's, scene units.
    pub max_translation: f64,
    /// Largest rotation away from the anchor's, radians.
    pub max_rotation_rad: f64,
}

impl PoseAnchor {
    /// `t_cw` moved back into the region: its rotation pulled along the geodesic towards the
    /// anchor's until within `max_rotation_rad`, then its centre pulled along the straight line
    /// towards the anchor's until within `max_translation`. A pose inside is returned unchanged.
    pub fn project(&self, t_cw: &Se3) -> Se3 {
        let anchor_rotation = self.t_cw.rotation;
        let relative = t_cw.rotation * anchor_rotation.inverse();
        let angle = relative.angle();
        let rotation = if angle > self.max_rotation_rad {
            So3::exp(&(relative.log() * (self.max_rotation_rad / angle))) * anchor_rotation
        } else {
            t_cw.rotation
        };
        let anchor_centre = self.t_cw.camera_centre();
        let offset = t_cw.camera_centre() - anchor_centre;
        let distance = offset.norm();
        let centre_w = if distance > self.max_translation {
            anchor_centre + offset * (self.max_translation / distance)
        } else {
            anchor_centre + offset
        };
        if angle <= self.max_rotation_rad && distance <= self.max_translation {
            return *t_cw;
        }
        Se3::new(rotation, -rotation.act(&centre_w))
    }

    /// Whether `t_cw` is inside the region (up to `tolerance` in each limit's units).
    pub fn contains(&self, t_cw: &Se3, tolerance: f64) -> bool {
        let distance = (t_cw.camera_centre() - self.t_cw.camera_centre()).norm();
        let angle = (t_cw.rotation * self.t_cw.rotation.inverse()).angle();
        distance <= self.max_translation + tolerance && angle <= self.max_rotation_rad + tolerance
    }
}

/// How the mapper sizes each keyframe's anchor (`ba.pose_trust` in the TOML).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseTrustConfig {
    /// Largest centre deviation as a fraction of the keyframe's tracked step from the previous
    /// keyframe (0.3, the tracker's gate fraction).
    pub max_step_fraction: f64,
    /// Floor of the centre deviation as a fraction of the keyframe's median depth (0.01, the
    /// tracker's floor of 1 % of a normalised map's median depth).
    pub min_depth_fraction: f64,
    /// Largest rotation away from the tracked pose, degrees (2, the tracker's gate).
    pub max_rotation_deg: f64,
}

impl Default for PoseTrustConfig {
    fn default() -> Self {
        Self {
            max_step_fraction: 0.3,
            min_depth_fraction: 0.01,
            max_rotation_deg: 2.0,
        }
    }
}

impl PoseTrustConfig {
    /// Checks every field (errors name it).
    pub fn validate(&self) -> crate::error::Result<()> {
        for (name, v) in [
            ("ba.pose_trust.max_step_fraction", self.max_step_fraction),
            ("ba.pose_trust.min_depth_fraction", self.min_depth_fraction),
            ("ba.pose_trust.max_rotation_deg", self.max_rotation_deg),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(crate::error::Error::invalid(
                    name,
                    format!("{v} is not finite and >= 0"),
                ));
            }
        }
        Ok(())
    }

    /// The anchor of a keyframe tracked at `t_cw`, `step` (scene units) from the previous
    /// keyframe's tracked centre, with median depth `median_depth`.
    pub fn anchor(&self, t_cw: Se3, step: f64, median_depth: f64) -> PoseAnchor {
        PoseAnchor {
            t_cw,
            max_translation: (self.max_step_fraction * step)
                .max(self.min_depth_fraction * median_depth),
            max_rotation_rad: self.max_rotation_deg.to_radians(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Vector3, Vector6};

    fn pose(omega: [f64; 3], centre_w: [f64; 3]) -> Se3 {
        let r = So3::exp(&Vector3::from(omega));
        Se3::new(r, -r.act(&Vector3::from(centre_w)))
    }

    #[test]
    fn a_pose_inside_is_unchanged() {
        let a = PoseAnchor {
            t_cw: pose([0.1, -0.2, 0.05], [1.0, 2.0, 3.0]),
            max_translation: 0.5,
            max_rotation_rad: 0.1,
        };
        let inside = a
            .t_cw
            .left_update(&Vector6::new(0.1, 0.0, -0.1, 0.01, 0.02, 0.0));
        assert!(a.contains(&inside, 0.0));
        assert_eq!(a.project(&inside), inside);
    }

    #[test]
    fn the_centre_is_pulled_onto_the_sphere_along_the_line() {
        // Closed form: anchor centre (1, 2, 3), pose centre 2 m away along +x, limit 0.5 m:
        // the projected centre is (1.5, 2, 3) and the rotation (inside its limit) is kept.
        let a = PoseAnchor {
            t_cw: pose([0.0, 0.3, 0.0], [1.0, 2.0, 3.0]),
            max_translation: 0.5,
            max_rotation_rad: 0.2,
        };
        let out = pose([0.0, 0.35, 0.0], [3.0, 2.0, 3.0]);
        let p = a.project(&out);
        let c = p.camera_centre();
        assert!((c - Vector3::new(1.5, 2.0, 3.0)).norm() < 1e-12, "{c:?}");
        assert!((p.rotation * out.rotation.inverse()).angle() < 1e-12);
        assert!(a.contains(&p, 1e-12));
    }

    #[test]
    fn the_rotation_is_pulled_along_the_geodesic_and_the_centre_kept() {
        // Anchor rotation 0.1 rad about z, pose rotation 0.5 rad about z, limit 0.1 rad: the
        // projection is 0.2 rad about z; the centre (inside its limit) stays where it was.
        let a = PoseAnchor {
            t_cw: pose([0.0, 0.0, 0.1], [0.0, 0.0, 0.0]),
            max_translation: 1.0,
            max_rotation_rad: 0.1,
        };
        let out = pose([0.0, 0.0, 0.5], [0.2, -0.1, 0.3]);
        let p = a.project(&out);
        let expected = So3::exp(&Vector3::new(0.0, 0.0, 0.2));
        assert!((p.rotation * expected.inverse()).angle() < 1e-12);
        assert!((p.camera_centre() - Vector3::new(0.2, -0.1, 0.3)).norm() < 1e-12);
        assert!(a.contains(&p, 1e-12));
    }

    #[test]
    fn the_radius_is_a_fraction_of_the_step_with_a_depth_floor() {
        let c = PoseTrustConfig::default();
        let t = Se3::identity();
        assert!((c.anchor(t, 2.0, 10.0).max_translation - 0.6).abs() < 1e-12);
        assert!((c.anchor(t, 0.1, 10.0).max_translation - 0.1).abs() < 1e-12);
        assert!((c.anchor(t, 1.0, 1.0).max_rotation_rad - 2f64.to_radians()).abs() < 1e-15);
        let bad = PoseTrustConfig {
            max_step_fraction: f64::NAN,
            ..c
        };
        assert!(bad.validate().is_err());
    }
}
