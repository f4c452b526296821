//! Landmarks: world points of the front end's feature tracks, keyed by track id.
//!
//! Why: the map prior lifts a correspondence with the map's rendered depth at frame `k-1`, and
//! only where the render is nearly opaque. A sparse map (a small budget, a new area, a long step)
//! leaves most correspondences without depth: on the KITTI 06 replays with steps of up to five
//! frames, 250 tracked matches gave 1-24 lifted points, and PnP on so few is noisy or fails. A
//! track that the local window's keyframes observed has a multi-view triangulated point in the
//! same units and frame as the map (triangulated with the poses the bundle adjustment just
//! refined): ORB-SLAM's map points, made from the tracks the front end keeps anyway. The mapper
//! publishes them after each keyframe; the tracker fills the gaps of the render's lift with them.

use std::collections::BTreeMap;

use nalgebra::Vector3;

/// One track's world point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Landmark {
    /// World point, map units.
    pub point_w: Vector3<f64>,
    /// Predicted relative standard deviation of its depth, `sqrt(2) sigma_px / (f parallax)`
    /// (the triangulation's): the tracker uses only well-observed landmarks.
    pub relative_depth_sigma: f64,
}

/// World points (map units) of feature tracks, by track id.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Landmarks {
    points: BTreeMap<u64, Landmark>,
}

impl Landmarks {
    /// From `(track id, landmark)` pairs; landmarks with a non-finite point or sigma are left
    /// out (a later id replaces an earlier one).
    pub fn from_points(points: impl IntoIterator<Item = (u64, Landmark)>) -> Self {
        let points = points
            .into_iter()
            .filter(|(_, l)| {
                l.point_w.iter().all(|v| v.is_finite()) && l.relative_depth_sigma.is_finite()
            })
            .collect();
        Self { points }
    }

    /// The landmark of track `track_id`, when it has one.
    pub fn get(&self, track_id: u64) -> Option<&Landmark> {
        self.points.get(&track_id)
    }

    /// Number of landmarks.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// True when there are none.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lookup_by_track_and_non_finite_points_are_dropped() {
        let at = |x: f64, y: f64, z: f64, sigma: f64| Landmark {
            point_w: Vector3::new(x, y, z),
            relative_depth_sigma: sigma,
        };
        let l = Landmarks::from_points([
            (3, at(1.0, 2.0, 3.0, 0.01)),
            (5, at(f64::NAN, 0.0, 1.0, 0.01)),
            (7, at(0.0, 0.0, f64::INFINITY, 0.01)),
            (8, at(0.0, 0.0, 1.0, f64::NAN)),
            (9, at(-1.0, 0.5, 4.0, 0.2)),
        ]);
        assert_eq!(l.len(), 2);
        assert_eq!(
            l.get(3).map(|l| l.point_w),
            Some(Vector3::new(1.0, 2.0, 3.0))
        );
        assert_eq!(l.get(9).map(|l| l.relative_depth_sigma), Some(0.2));
        assert!(l.get(5).is_none() && l.get(7).is_none() && l.get(8).is_none());
        assert!(l.get(4).is_none());
        assert!(Landmarks::default().is_empty());
    }
}
