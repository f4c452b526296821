//! The plane a trajectory is drawn in "from above".
//!
//! World frames differ between datasets (KITTI's is the first camera's, y down; the synthetic
//! street's is z up; TUM's is a motion-capture frame), so no fixed pair of world axes is the
//! ground plane. The ground truth tells which plane is: when its cameras agree on a down axis
//! (their image y axes, OpenCV convention), that axis is gravity's to within the cameras' pitch
//! and roll, and the plane is the one normal to it; otherwise the plane of the two principal
//! axes of the ground-truth positions (largest spread). Within the plane the first axis is the
//! positions' principal direction, oriented along the travel, so the picture does not depend on
//! the world's heading. Principal axes alone would pick a wall-like plane for a straight drive
//! (KITTI 06's first 51 frames), where the vertical jitter can exceed the lateral one; the down
//! axis of the cameras does not.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// How the plane was chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlaneBasis {
    /// Normal to the ground-truth cameras' mean up axis (seen from above, not mirrored).
    CameraUp,
    /// The two principal axes of the ground-truth positions (seen from one side of it).
    Principal,
}

/// Two orthonormal world directions spanning the plot's plane (module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlotPlane {
    /// Plot x and plot y, as world unit vectors.
    pub axes: [Vector3<f64>; 2],
    /// How they were chosen.
    pub basis: PlaneBasis,
}

/// The cameras must agree on down at least this well: the mean of their unit down axes has at
/// least this length (1 = all equal; 0.5 still holds for pitch/roll spreads of about 60 degrees).
const MIN_DOWN_AGREEMENT: f64 = 0.5;

impl PlotPlane {
    /// The plane of ground-truth `positions` with the world directions `camera_down` of the
    /// ground-truth cameras' image y axes (one per position). `None` without positions.
    pub fn fit(positions: &[Vector3<f64>], camera_down: &[Vector3<f64>]) -> Option<Self> {
        let n = positions.len();
        if n == 0 {
            return None;
        }
        let mean = positions.iter().sum::<Vector3<f64>>() / n as f64;
        let cov = positions
            .iter()
            .map(|p| (p - mean) * (p - mean).transpose())
            .sum::<Matrix3<f64>>()
            / n as f64;
        let down = camera_down.iter().sum::<Vector3<f64>>() / camera_down.len().max(1) as f64;
        let travel = positions[n - 1] - positions[0];
        if down.norm() >= MIN_DOWN_AGREEMENT {
            let up = -down.normalize();
            let project = Matrix3::identity() - up * up.transpose();
            let in_plane = project * cov * project;
            // The largest eigenvector of the in-plane spread; with no spread at all, any
            // direction in the plane (the world axis closest to it).
            let mut e1 = principal_axes(&in_plane)[0];
            if (project * e1).norm() < 0.5 {
                e1 = [Vector3::x(), Vector3::y(), Vector3::z()]
                    .into_iter()
                    .map(|a| project * a)
                    .max_by(|a, b| a.norm().total_cmp(&b.norm()))?
                    .normalize();
            }
            e1 = (project * e1).normalize();
            if e1.dot(&travel) < 0.0 {
                e1 = -e1;
            }
            // e1 x e2 = up: plot x right, plot y up, up towards the viewer.
            let e2 = up.cross(&e1);
            Some(Self {
                axes: [e1, e2],
                basis: PlaneBasis::CameraUp,
            })
        } else {
            let [mut e1, e2, _] = principal_axes(&cov);
            if e1.dot(&travel) < 0.0 {
                e1 = -e1;
            }
            Some(Self {
                axes: [e1, e2],
                basis: PlaneBasis::Principal,
            })
        }
    }

    /// Plot coordinates of world point `p` (its components along the two axes).
    pub fn project(&self, p: &Vector3<f64>) -> (f64, f64) {
        (self.axes[0].dot(p), self.axes[1].dot(p))
    }

    /// The label of plot axis `i` (0 or 1): the world direction it shows.
    pub fn axis_label(&self, i: usize) -> String {
        // Adding 0.0 turns -0.0 into 0.0, so that no "-0.00" is printed.
        let a = self.axes[i.min(1)].map(|v| v + 0.0);
        format!(
            "axis {}: world ({:.2}, {:.2}, {:.2})",
            i.min(1) + 1,
            a.x,
            a.y,
            a.z
        )
    }

    /// The plot's caption.
    pub fn caption(&self) -> &'static str {
        match self.basis {
            PlaneBasis::CameraUp => "trajectory from above (plane normal to the cameras' up)",
            PlaneBasis::Principal => "trajectory in the ground truth's principal plane",
        }
    }
}

/// Unit eigenvectors of a symmetric 3x3 matrix, by decreasing eigenvalue.
fn principal_axes(m: &Matrix3<f64>) -> [Vector3<f64>; 3] {
    let eig = SymmetricEigen::new(*m);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    order.map(|i| eig.eigenvectors.column(i).normalize())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic jitter in [-1, 1].
    fn jitter(i: usize, k: u32) -> f64 {
        (((i as u64 + 1) * 2654435761 + u64::from(k) * 40503) % 1000) as f64 / 500.0 - 1.0
    }

    #[test]
    fn a_z_up_drive_with_a_turn_is_drawn_in_the_xy_plane_from_above() {
        // The synthetic street: world z up, cameras' image y = world -z.
        let positions: Vec<Vector3<f64>> = (0..40)
            .map(|i| {
                let s = i as f64;
                let y = if s > 25.0 {
                    0.1 * (s - 25.0).powi(2)
                } else {
                    0.0
                };
                Vector3::new(s, y, 1.5 + 0.01 * jitter(i, 0))
            })
            .collect();
        let down = vec![-Vector3::z(); positions.len()];
        let plane = PlotPlane::fit(&positions, &down).unwrap();
        assert_eq!(plane.basis, PlaneBasis::CameraUp);
        assert!(
            !plane.axis_label(1).contains("-0.00"),
            "{}",
            plane.axis_label(1)
        );
        for a in plane.axes {
            assert!(a.z.abs() < 1e-12, "{a:?}");
            assert!((a.norm() - 1.0).abs() < 1e-12);
        }
        assert!(plane.axes[0].dot(&plane.axes[1]).abs() < 1e-12);
        // Not mirrored: axis 1 x axis 2 = up.
        assert!((plane.axes[0].cross(&plane.axes[1]) - Vector3::z()).norm() < 1e-12);
        // Oriented along the travel.
        let (x0, _) = plane.project(&positions[0]);
        let (x1, _) = plane.project(&positions[39]);
        assert!(x1 > x0);
    }

    #[test]
    fn a_straight_y_down_drive_is_drawn_in_xz_though_its_vertical_jitter_dominates() {
        // KITTI-like: world = first camera (y down), driving along +z, with more vertical
        // (y) than lateral (x) jitter: the principal plane would be (z, y), a side view.
        let positions: Vec<Vector3<f64>> = (0..51)
            .map(|i| Vector3::new(0.01 * jitter(i, 1), 0.05 * jitter(i, 2), 0.9 * i as f64))
            .collect();
        let down = vec![Vector3::y(); positions.len()];
        let plane = PlotPlane::fit(&positions, &down).unwrap();
        assert_eq!(plane.basis, PlaneBasis::CameraUp);
        assert!(
            (plane.axes[0] - Vector3::z()).norm() < 1e-3,
            "{:?}",
            plane.axes
        );
        // Up is -y, so axis 2 = up x axis 1 = -x: the vehicle's left is up in the plot.
        assert!(
            (plane.axes[1] + Vector3::x()).norm() < 1e-3,
            "{:?}",
            plane.axes
        );
        let principal = PlotPlane::fit(&positions, &[]).unwrap();
        assert_eq!(principal.basis, PlaneBasis::Principal);
        assert!(principal.axes[1].y.abs() > 0.9, "{:?}", principal.axes);
    }

    #[test]
    fn without_agreeing_cameras_the_principal_plane_is_used() {
        // A path in the plane x + y + z = 0 and cameras looking every which way.
        let (u, v) = (
            Vector3::new(1.0, -1.0, 0.0).normalize(),
            Vector3::new(1.0, 1.0, -2.0).normalize(),
        );
        let positions: Vec<Vector3<f64>> = (0..30)
            .map(|i| {
                let t = i as f64 * 0.2;
                u * (3.0 * t) + v * t.sin()
            })
            .collect();
        let down: Vec<Vector3<f64>> = (0..30)
            .map(|i| match i % 3 {
                0 => Vector3::x(),
                1 => -Vector3::x(),
                _ => Vector3::y() * if i % 2 == 0 { 1.0 } else { -1.0 },
            })
            .collect();
        let plane = PlotPlane::fit(&positions, &down).unwrap();
        assert_eq!(plane.basis, PlaneBasis::Principal);
        let normal = Vector3::new(1.0, 1.0, 1.0).normalize();
        for a in plane.axes {
            assert!(a.dot(&normal).abs() < 1e-9, "{a:?}");
        }
        assert!(plane.axes[0].dot(&u) > 0.99, "{:?}", plane.axes);
        assert!(PlotPlane::fit(&[], &[]).is_none());
    }
}
