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

/// World points (map units) of feature tracks, by track id.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Landmarks {
    points_w: BTreeMap<u64, Vector3<f64>>,
}

impl Landmarks {
    /// From `(track id, world point)` pairs; non-finite points are left out (a later id
    /// replaces an earlier one).
    pub fn from_points(points: impl IntoIterator<Item = (u64, [f64; 3])>) -> Self {
        let points_w = points
            .into_iter()
            .filter(|(_, p)| p.iter().all(|v| v.is_finite()))
            .map(|(id, p)| (id, Vector3::from(p)))
            .collect();
        Self { points_w }
    }

    /// The point of track `track_id`, when it has one.
    pub fn get(&self, track_id: u64) -> Option<&Vector3<f64>> {
        self.points_w.get(&track_id)
    }

    /// Number of landmarks.
    pub fn len(&self) -> usize {
        self.points_w.len()
    }

    /// True when there are none.
    pub fn is_empty(&self) -> bool {
        self.points_w.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lookup_by_track_and_non_finite_points_are_dropped() {
        let l = Landmarks::from_points([
            (3, [1.0, 2.0, 3.0]),
            (5, [f64::NAN, 0.0, 1.0]),
            (7, [0.0, 0.0, f64::INFINITY]),
            (9, [-1.0, 0.5, 4.0]),
        ]);
        assert_eq!(l.len(), 2);
        assert_eq!(l.get(3), Some(&Vector3::new(1.0, 2.0, 3.0)));
        assert_eq!(l.get(9), Some(&Vector3::new(-1.0, 0.5, 4.0)));
        assert!(l.get(5).is_none() && l.get(7).is_none() && l.get(4).is_none());
        assert!(Landmarks::default().is_empty());
    }
}
