//! Two-view initialisation for sparse sources: a sparse front end cannot start a map from one
//! image, so the first frame is a reference and every following frame is tested against it
//! through the persistent tracks; the first frame `k*` with enough matches and enough median
//! parallax starts the map.
//!
//! - Monocular: the relative pose comes from the five-point essential matrix (RANSAC + LM on the
//!   Sampson distance); its `|t| = 1` scale is replaced by the map's: the inliers are
//!   triangulated, and everything is scaled so that the reference frame's median depth is 1
//!   (`SceneScale::monocular`).
//! - External poses (metric): the known relative pose is used as is, the inliers of the epipolar
//!   check are triangulated in metres, and the map's units stay metres.
//!
//! Points come back in the reference camera's frame with a confidence from their parallax
//! (depth uncertainty) and reprojection error, for [`super::insertion`].
//!
//! The frames buffered between the reference and `k*` are localised on the start's own
//! triangulation ([`TwoViewPoints`]: RANSAC-PnP of their track observations), so that every frame
//! of the initialisation gets a pose in the start's geometry.

use std::collections::HashMap;

use nalgebra::Vector2;

use crate::error::{Error, Result};
use crate::geometry::essential::{EssentialConfig, estimate_relative_pose};
use crate::geometry::triangulation::{TriangulationMethod, triangulate_pixels};
use crate::geometry::{Intrinsics, Se3};
use crate::pointmap::PairPointmap;

/// Settings of the two-view initialisation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InitializerConfig {
    /// Fewest tracked matches to the reference frame before a pose is attempted.
    pub min_matches: usize,
    /// Fewest triangulated inliers to accept.
    pub min_inliers: usize,
    /// Median parallax of the inliers to accept, degrees.
    pub min_median_parallax_deg: f64,
    /// Largest reprojection error of a triangulated point, pixels.
    pub max_reprojection_px: f64,
    /// Frames tried against one reference before the reference moves to the newest frame.
    pub max_frames: usize,
    /// Essential-matrix RANSAC.
    pub essential: EssentialConfig,
}

impl Default for InitializerConfig {
    /// 40 matches, 30 inliers (what the geometric front end keeps over a few frames at
    /// 320x192), 1 degree median parallax, 2 px, 20 frames.
    fn default() -> Self {
        Self {
            min_matches: 40,
            min_inliers: 30,
            min_median_parallax_deg: 1.0,
            max_reprojection_px: 2.0,
            max_frames: 20,
            essential: EssentialConfig::default(),
        }
    }
}

impl InitializerConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        if self.min_inliers < 8 || self.min_matches < self.min_inliers {
            return Err(Error::invalid(
                "initializer.min_inliers",
                format!(
                    "needs 8 <= min_inliers ({}) <= min_matches ({})",
                    self.min_inliers, self.min_matches
                ),
            ));
        }
        if !(self.min_median_parallax_deg.is_finite() && self.min_median_parallax_deg > 0.0) {
            return Err(Error::invalid(
                "initializer.min_median_parallax_deg",
                "must be > 0",
            ));
        }
        if !(self.max_reprojection_px.is_finite() && self.max_reprojection_px > 0.0) {
            return Err(Error::invalid(
                "initializer.max_reprojection_px",
                "must be > 0",
            ));
        }
        if self.max_frames < 2 {
            return Err(Error::invalid("initializer.max_frames", "must be >= 2"));
        }
        Ok(())
    }
}

/// An accepted initialisation.
#[derive(Debug, Clone, PartialEq)]
pub struct TwoViewStart {
    /// The reference frame.
    pub reference_id: u64,
    /// The second frame (`k*`).
    pub frame_id: u64,
    /// `T_{k* <- ref}` in map units (median depth 1 when monocular, metres when external).
    pub t_kr: Se3,
    /// Points in the reference camera, map units.
    pub points_ref: Vec<[f32; 3]>,
    /// Their pixels in the reference frame.
    pub pixels_ref: Vec<[f64; 2]>,
    /// Confidence per point in [0, 1].
    pub confidences: Vec<f32>,
    /// Median parallax of the points, degrees.
    pub median_parallax_deg: f64,
    /// The factor applied to the two-view geometry (1 for external poses).
    pub scale_factor: f64,
    /// Track observations in the reference frame (track id, pixel).
    pub reference_observations: Vec<(u64, [f64; 2])>,
}

/// The state of a two-view initialisation (module docs).
#[derive(Debug, Clone)]
pub struct TwoViewInitializer {
    config: InitializerConfig,
    reference: Option<u64>,
    /// Pixel in the reference frame of every track that started there.
    first_pixels: HashMap<u64, [f64; 2]>,
    frames_tried: usize,
}

impl TwoViewInitializer {
    /// A fresh initialiser.
    pub fn new(config: InitializerConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self {
            config,
            reference: None,
            first_pixels: HashMap::new(),
            frames_tried: 0,
        })
    }

    /// The current reference frame.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn reference(&self) -> Option<u64> {
        self.reference
    }

    /// Whether the reference should move on (too many frames tried against it).
    pub fn exhausted(&self) -> bool {
        self.frames_tried >= self.config.max_frames
    }

    /// Makes `frame_id` the reference.
    pub fn restart(&mut self, frame_id: u64) {
        self.reference = Some(frame_id);
        self.first_pixels.clear();
        self.frames_tried = 0;
    }

    /// Feeds the consecutive pair `(a_id, b_id)` from the source. The first pair after a restart
    /// (with `a_id` the reference) records where its tracks start. `t_br_known`: the external
    /// relative pose `T_{b <- ref}` in metres, if poses are given. Returns a start when frame
    /// `b_id` qualifies.
    pub fn observe(
        &mut self,
        pair: &PairPointmap,
        a_id: u64,
        b_id: u64,
        k: &Intrinsics,
        t_br_known: Option<&Se3>,
    ) -> Result<Option<TwoViewStart>> {
        let Some(reference) = self.reference else {
            return Err(Error::InvalidState(
                "initializer: no reference frame".into(),
            ));
        };
        if a_id == reference {
            self.first_pixels.clear();
            for c in &pair.correspondences {
                if let Some(t) = c.track_id {
                    self.first_pixels.insert(t, c.pixel_a);
                }
            }
        }
        self.frames_tried += 1;
        let mut ids = Vec::new();
        let mut p0 = Vec::new();
        let mut p1 = Vec::new();
        for c in &pair.correspondences {
            if let Some(t) = c.track_id
                && let Some(px) = self.first_pixels.get(&t)
            {
                ids.push(t);
                p0.push(Vector2::new(px[0], px[1]));
                p1.push(Vector2::new(c.pixel_b[0], c.pixel_b[1]));
            }
        }
        if ids.len() < self.config.min_matches {
            tracing::debug!(
                matches = ids.len(),
                frame = b_id,
                "initialisation: too few matches"
            );
            return Ok(None);
        }
        let (t_br, inliers) = match t_br_known {
            Some(t) => (*t, vec![true; ids.len()]),
            None => match estimate_relative_pose(&p0, &p1, k, &self.config.essential) {
                Ok(r) => (r.t_21, r.inliers),
                Err(e) => {
                    tracing::debug!(error = %e, frame = b_id, "initialisation: no relative pose");
                    return Ok(None);
                }
            },
        };
        let poses = [Se3::identity(), t_br];
        let mut pts = Vec::new();
        let mut px_ref = Vec::new();
        let mut parallax = Vec::new();
        let mut errs = Vec::new();
        let mut obs_ref = Vec::new();
        for i in 0..ids.len() {
            if !inliers[i] {
                continue;
            }
            let Ok(tp) = triangulate_pixels(
                k,
                &poses,
                &[p0[i], p1[i]],
                TriangulationMethod::default(),
                3,
            ) else {
                continue;
            };
            if !tp.in_front || tp.max_reprojection_error_px > self.config.max_reprojection_px {
                continue;
            }
            pts.push(tp.point_w);
            px_ref.push([p0[i].x, p0[i].y]);
            parallax.push(tp.parallax_rad.to_degrees());
            errs.push(tp.max_reprojection_error_px);
            obs_ref.push((ids[i], [p0[i].x, p0[i].y]));
        }
        if pts.len() < self.config.min_inliers {
            tracing::debug!(
                inliers = pts.len(),
                frame = b_id,
                "initialisation: too few inliers"
            );
            return Ok(None);
        }
        let median_parallax = median(&mut parallax.clone());
        if median_parallax < self.config.min_median_parallax_deg {
            tracing::debug!(
                parallax_deg = median_parallax,
                frame = b_id,
                "initialisation: too little parallax"
            );
            return Ok(None);
        }
        let scale_factor = if t_br_known.is_some() {
            1.0
        } else {
            let mut depths: Vec<f64> = pts.iter().map(|p| p.z).collect();
            1.0 / median(&mut depths)
        };
        // Confidence: high parallax and low reprojection error (1 at >= 4x the minimum parallax
        // and 0 px; 0.5 at the minimum parallax).
        let confidences = parallax
            .iter()
            .zip(&errs)
            .map(|(&p, &e)| {
                let par = (p / (4.0 * self.config.min_median_parallax_deg)).min(1.0);
                let rep = 1.0 - (e / self.config.max_reprojection_px).min(1.0);
                (0.5 + 0.5 * par * rep).clamp(0.0, 1.0) as f32
            })
            .collect();
        let t_kr = Se3::new(t_br.rotation, t_br.translation * scale_factor);
        Ok(Some(TwoViewStart {
            reference_id: reference,
            frame_id: b_id,
            t_kr,
            points_ref: pts
                .iter()
                .map(|p| {
                    [
                        (p.x * scale_factor) as f32,
                        (p.y * scale_factor) as f32,
                        (p.z * scale_factor) as f32,
                    ]
                })
                .collect(),
            pixels_ref: px_ref,
            confidences,
            median_parallax_deg: median_parallax,
            scale_factor,
            reference_observations: obs_ref,
        }))
    }
}

/// The initial two-view triangulation by track id, in world coordinates (map units): what the
/// frames buffered between the reference and `k*` are localised against (by PnP on the tracks
/// they share with it), so that every frame of the initialisation gets a pose in the start's own
/// geometry.
pub(crate) struct TwoViewPoints {
    points_w: std::collections::HashMap<u64, nalgebra::Vector3<f64>>,
}

impl TwoViewPoints {
    /// Fewest track points, and the lowest inlier fraction, for a pose from them.
    const MIN_POINTS: usize = 12;
    const MIN_INLIER_FRACTION: f64 = 0.5;

    /// `start`'s points (reference camera) put into the world with the reference pose; track ids
    /// offset by `track_id_base` as the pipeline's observations are.
    pub(crate) fn new(start: &TwoViewStart, t_cw_ref: &Se3, track_id_base: u64) -> Self {
        let t_wr = t_cw_ref.inverse();
        let points_w = start
            .reference_observations
            .iter()
            .zip(&start.points_ref)
            .filter_map(|(&(track, _), p)| {
                let id = track.checked_add(track_id_base)?;
                let p = nalgebra::Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                Some((id, t_wr.transform_point(&p)))
            })
            .collect();
        Self { points_w }
    }

    /// RANSAC-PnP of a frame's track observations (tracking-resolution pixels) against the
    /// points; `None` when too few points are seen or too few of them agree.
    pub(crate) fn pose_of(
        &self,
        observations: &[(u64, [f64; 2])],
        k: &Intrinsics,
        seed: u64,
    ) -> Option<Se3> {
        let (points, pixels): (Vec<_>, Vec<_>) = observations
            .iter()
            .filter_map(|(id, px)| {
                self.points_w
                    .get(id)
                    .map(|p| (*p, nalgebra::Vector2::new(px[0], px[1])))
            })
            .unzip();
        if points.len() < Self::MIN_POINTS {
            return None;
        }
        let config = crate::geometry::pnp::PnpConfig {
            seed,
            ..Default::default()
        };
        match crate::geometry::pnp::solve_pnp_ransac(&points, &pixels, k, &config) {
            Ok(sol)
                if sol.num_inliers >= Self::MIN_POINTS
                    && sol.num_inliers as f64
                        >= Self::MIN_INLIER_FRACTION * points.len() as f64 =>
            {
                Some(sol.t_cw)
            }
            Ok(sol) => {
                tracing::debug!(
                    inliers = sol.num_inliers,
                    points = points.len(),
                    "initialisation frame: too few PnP inliers on the two-view points"
                );
                None
            }
            Err(e) => {
                tracing::debug!(error = %e, "initialisation frame: no PnP pose on the two-view points");
                None
            }
        }
    }
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::So3;
    use crate::pointmap::Correspondence;
    use nalgebra::Vector3;

    fn k() -> Intrinsics {
        Intrinsics {
            fx: 300.0,
            fy: 300.0,
            cx: 159.5,
            cy: 95.5,
            width: 320,
            height: 192,
        }
    }

    /// Points on a street-like scene seen from a reference and a camera `forward` metres ahead,
    /// slightly turned; pixel-perfect tracks.
    fn pair(points: &[Vector3<f64>], t_br: &Se3, from_ref: bool, ids: u64) -> PairPointmap {
        let k = k();
        let project = |t: &Se3, p: &Vector3<f64>| {
            let c = t.transform_point(p);
            [k.fx * c.x / c.z + k.cx, k.fy * c.y / c.z + k.cy]
        };
        let correspondences = points
            .iter()
            .enumerate()
            .map(|(i, p)| Correspondence {
                pixel_a: if from_ref {
                    project(&Se3::identity(), p)
                } else {
                    project(t_br, p)
                },
                pixel_b: project(t_br, p),
                point_a: None,
                confidence: 1.0,
                track_id: Some(ids + i as u64),
            })
            .collect();
        PairPointmap {
            correspondences,
            dense: None,
            relative_motion_ba: None,
        }
    }

    fn scene() -> Vec<Vector3<f64>> {
        let mut pts = Vec::new();
        for i in 0..20 {
            for j in 0..10 {
                let x = -6.0 + i as f64 * 0.6;
                let z = 6.0 + j as f64 * 1.5 + (i % 3) as f64 * 0.7;
                let y = if j % 2 == 0 {
                    1.5
                } else {
                    -1.0 + 0.2 * (i % 4) as f64
                };
                pts.push(Vector3::new(x, y, z));
            }
        }
        pts
    }

    #[test]
    fn monocular_start_normalises_the_median_depth_and_recovers_the_motion() {
        let pts = scene();
        let t_br = Se3::new(
            So3::exp(&Vector3::new(0.0, 0.03, 0.0)),
            Vector3::new(0.1, 0.0, -1.2),
        );
        let mut init = TwoViewInitializer::new(InitializerConfig::default()).unwrap();
        init.restart(0);
        // The first pair records the tracks' start; the motion is tiny, nothing qualifies.
        let small = Se3::new(So3::identity(), Vector3::new(0.0, 0.0, -0.01));
        assert!(
            init.observe(&pair(&pts, &small, true, 0), 0, 1, &k(), None)
                .unwrap()
                .is_none()
        );
        let start = init
            .observe(&pair(&pts, &t_br, false, 0), 1, 2, &k(), None)
            .unwrap()
            .expect("enough parallax");
        let mut depths: Vec<f64> = start.points_ref.iter().map(|p| p[2] as f64).collect();
        let m = median(&mut depths);
        assert!((m - 1.0).abs() < 1e-6, "median depth {m}");
        // Same motion up to the normalising scale: direction and rotation.
        let true_dir = t_br.translation.normalize();
        let dir = start.t_kr.translation.normalize();
        assert!(true_dir.dot(&dir) > 0.99999, "{dir:?}");
        let rot_err = (start.t_kr.rotation.inverse() * t_br.rotation).log().norm();
        assert!(rot_err < 1e-4, "{rot_err}");
        // The scale factor maps true depths to normalised ones.
        let mut true_depths: Vec<f64> = pts.iter().map(|p| p.z).collect();
        let expected = 1.0 / median(&mut true_depths) * t_br.translation.norm();
        assert!(
            (start.t_kr.translation.norm() - expected).abs() / expected < 0.05,
            "{} vs {expected}",
            start.t_kr.translation.norm()
        );
    }

    #[test]
    fn known_poses_keep_metres_and_too_few_matches_wait() {
        let pts = scene();
        let t_br = Se3::new(So3::identity(), Vector3::new(0.0, 0.0, -1.5));
        let mut init = TwoViewInitializer::new(InitializerConfig::default()).unwrap();
        init.restart(5);
        let start = init
            .observe(&pair(&pts, &t_br, true, 0), 5, 6, &k(), Some(&t_br))
            .unwrap()
            .expect("metric start");
        assert_eq!(start.scale_factor, 1.0);
        for (p, q) in start.points_ref.iter().zip(&pts) {
            assert!((p[2] as f64 - q.z).abs() < 1e-3);
        }
        let mut init = TwoViewInitializer::new(InitializerConfig::default()).unwrap();
        init.restart(0);
        let few = pair(&pts[..30], &t_br, true, 0);
        assert!(init.observe(&few, 0, 1, &k(), None).unwrap().is_none());
        assert!(
            TwoViewInitializer::new(InitializerConfig {
                min_inliers: 4,
                ..Default::default()
            })
            .is_err()
        );
    }
}

#[cfg(test)]
mod two_view_points_tests {
    use nalgebra::{Vector3, Vector6};

    use super::*;

    fn k() -> Intrinsics {
        Intrinsics {
            fx: 177.0,
            fy: 177.0,
            cx: 153.0,
            cy: 46.0,
            width: 307,
            height: 93,
        }
    }

    /// A start whose reference sees 60 points 4-20 units ahead; a frame 0.3 units further on,
    /// slightly turned, observes them with ids offset by the track id base.
    fn scene(base: u64) -> (TwoViewStart, Se3, Vec<(u64, [f64; 2])>) {
        let k = k();
        let mut points = Vec::new();
        let mut obs_ref = Vec::new();
        for i in 0..60u64 {
            let f = i as f64;
            let p = Vector3::new(
                -3.0 + 0.1 * f,
                -1.0 + 0.6 * (f * 0.37).sin(),
                4.0 + (f * 7.3) % 16.0,
            );
            let px = k.project(&p).expect("in front");
            points.push([p.x as f32, p.y as f32, p.z as f32]);
            obs_ref.push((100 + i, [px.x, px.y]));
        }
        let t_ir = Se3::exp(&Vector6::new(0.02, -0.01, -0.3, 0.004, 0.01, -0.002));
        let observations = points
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let q = t_ir.transform_point(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
                let px = k.project(&q).expect("in front");
                (100 + i as u64 + base, [px.x, px.y])
            })
            .collect();
        let start = TwoViewStart {
            reference_id: 0,
            frame_id: 3,
            t_kr: t_ir,
            pixels_ref: obs_ref.iter().map(|o| o.1).collect(),
            points_ref: points,
            confidences: vec![1.0; 60],
            median_parallax_deg: 2.0,
            scale_factor: 1.0,
            reference_observations: obs_ref,
        };
        (start, t_ir, observations)
    }

    #[test]
    fn initialisation_frames_are_localised_on_the_two_view_points() {
        for base in [0, 1 << 40] {
            let (start, t_ir, observations) = scene(base);
            // A reference that is not the origin: the frame's pose is T_ir T_cw_ref.
            let t_cw_ref = Se3::exp(&Vector6::new(1.0, 0.0, 2.0, 0.0, 0.1, 0.0));
            let points = TwoViewPoints::new(&start, &t_cw_ref, base);
            let pose = points.pose_of(&observations, &k(), 7).expect("a pose");
            let truth = t_ir * t_cw_ref;
            let err = (pose.inverse().translation - truth.inverse().translation).norm();
            let rot = (pose.rotation * truth.rotation.inverse())
                .angle()
                .to_degrees();
            assert!(err < 1e-3 && rot < 0.01, "{err} units, {rot} deg");
        }
    }

    #[test]
    fn initialisation_frames_with_too_few_or_inconsistent_tracks_get_no_pose() {
        let (start, _, observations) = scene(0);
        let points = TwoViewPoints::new(&start, &Se3::identity(), 0);
        // Too few points seen.
        assert!(points.pose_of(&observations[..11], &k(), 7).is_none());
        // Ids the start does not know.
        let foreign: Vec<_> = observations.iter().map(|&(id, p)| (id + 1000, p)).collect();
        assert!(points.pose_of(&foreign, &k(), 7).is_none());
        // Pixels scrambled: no pose agrees with half of them.
        let mut scrambled = observations.clone();
        let n = scrambled.len();
        for i in 0..n {
            scrambled[i].1 = observations[(i * 17 + 5) % n].1;
        }
        assert!(points.pose_of(&scrambled, &k(), 7).is_none());
    }
}
