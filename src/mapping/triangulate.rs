//! New points in map scale by multi-view triangulation of persistent feature tracks with the
//! tracked, map-scale window poses: new geometry must come in the map's scale, and a track seen by
//! several keyframes gets baselines of several metres instead of one frame pair's ~1 m, while its
//! point inherits the map's scale from the poses, so no per-pair scale ever enters the map.
//!
//! Per track (observations grouped by `track_id`, keyframes looked up in a [`PoseLookup`]):
//! 1. all-view linear DLT (`geometry::triangulation`, unit-normalised rows), then Gauss-Newton on
//!    the summed squared reprojection error;
//! 2. cheirality: in front of every camera by more than the near plane;
//! 3. reprojection: the largest pixel error must be within `max_reprojection_px`; otherwise the
//!    worst view is dropped and the track re-triangulated, while at least `min_views` remain;
//! 4. parallax: the widest angle between two views' rays must reach `min_parallax_deg`.
//!
//! Confidence from parallax: with pixel noise `sigma_px` and focal `f`, a ray's direction is
//! uncertain by `sigma_px / f` radians, so the depth's relative standard deviation is about
//! `sigma_rel = sqrt(2) sigma_px / (f parallax)` (two rays of that uncertainty meeting at the
//! parallax angle). `confidence = 1 / (1 + (sigma_rel / target_relative_sigma)^2)`: 0.5 where the
//! predicted depth error equals the target (1 % by default).

use std::collections::BTreeMap;

use nalgebra::Vector2;

use super::insertion::PoseLookup;
use crate::error::{Error, Result};
use crate::geometry::triangulation::{TriangulationMethod, triangulate_pixels};
use crate::geometry::{Intrinsics, Se3};

/// One observation of a persistent track in one keyframe.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackObservation {
    /// Persistent track id (`pointmap::Correspondence::track_id`).
    pub track_id: u64,
    /// The keyframe (its pose comes from the [`PoseLookup`]).
    pub frame_id: u64,
    /// Pixel, top-left pixel centre at (0, 0).
    pub pixel: [f64; 2],
}

/// Triangulation parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TriangulationConfig {
    /// Fewest views a track needs (>= 2).
    pub min_views: usize,
    /// Smallest accepted widest-ray angle, degrees.
    pub min_parallax_deg: f64,
    /// Largest accepted pixel reprojection error over the views.
    pub max_reprojection_px: f64,
    /// Points must lie beyond this depth in every view (map units; the near plane).
    pub min_depth: f64,
    /// Gauss-Newton iterations.
    pub refine_iterations: usize,
    /// Pixel noise assumed by the confidence.
    pub pixel_sigma_px: f64,
    /// Relative depth error at which the confidence is 0.5.
    pub target_relative_sigma: f64,
}

impl Default for TriangulationConfig {
    /// Two views, 1 degree, 2 px, near plane 0.2 (the monocular map's), 10 GN iterations, 0.5 px
    /// noise, 1 % target.
    fn default() -> Self {
        Self {
            min_views: 2,
            min_parallax_deg: 1.0,
            max_reprojection_px: 2.0,
            min_depth: 0.2,
            refine_iterations: 10,
            pixel_sigma_px: 0.5,
            target_relative_sigma: 0.01,
        }
    }
}

impl TriangulationConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        if self.min_views < 2 {
            return Err(Error::invalid(
                "triangulation.min_views",
                format!("must be >= 2, got {}", self.min_views),
            ));
        }
        for (name, v) in [
            ("min_parallax_deg", self.min_parallax_deg),
            ("max_reprojection_px", self.max_reprojection_px),
            ("min_depth", self.min_depth),
            ("pixel_sigma_px", self.pixel_sigma_px),
            ("target_relative_sigma", self.target_relative_sigma),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::invalid(
                    format!("triangulation.{name}"),
                    format!("must be finite and >= 0, got {v}"),
                ));
            }
        }
        if self.target_relative_sigma == 0.0 {
            return Err(Error::invalid(
                "triangulation.target_relative_sigma",
                "must be > 0",
            ));
        }
        Ok(())
    }
}

/// A triangulated track.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackPoint {
    /// The track.
    pub track_id: u64,
    /// World point, map units.
    pub point_w: [f64; 3],
    /// The keyframes used (after outlier removal), ascending.
    pub frames: Vec<u64>,
    /// Widest angle between two views' rays, radians.
    pub parallax_rad: f64,
    /// Largest pixel reprojection error over the views used.
    pub max_reprojection_px: f64,
    /// Predicted relative depth standard deviation (module docs).
    pub relative_depth_sigma: f64,
    /// Confidence in [0, 1] (module docs).
    pub confidence: f32,
}

/// Why tracks were not triangulated.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TriangulationStats {
    /// Distinct tracks offered.
    pub tracks: usize,
    /// Triangulated.
    pub accepted: usize,
    /// Fewer than `min_views` views with a known pose.
    pub too_few_views: usize,
    /// A track seen twice in one keyframe at different pixels (a tracking fault).
    pub inconsistent: usize,
    /// Degenerate geometry (parallel rays, point at infinity).
    pub degenerate: usize,
    /// Behind a camera or nearer than `min_depth`.
    pub cheirality: usize,
    /// Reprojection error too large even after dropping views.
    pub reprojection: usize,
    /// Parallax below `min_parallax_deg`.
    pub low_parallax: usize,
    /// Views dropped as outliers inside accepted tracks.
    pub outlier_views: usize,
}

/// Triangulates every track of `observations` seen by at least `min_views` keyframes with a
/// pose in `poses`; results in ascending track id.
///
/// # Errors
/// [`Error::InvalidInput`] for an invalid config or intrinsics. Bad tracks are counted in the
/// stats, never errors.
pub fn triangulate_tracks<P: PoseLookup>(
    observations: &[TrackObservation],
    poses: &P,
    intrinsics: &Intrinsics,
    config: &TriangulationConfig,
) -> Result<(Vec<TrackPoint>, TriangulationStats)> {
    config.validate()?;
    intrinsics.validate()?;
    let mut by_track: BTreeMap<u64, Vec<(u64, [f64; 2])>> = BTreeMap::new();
    for o in observations {
        by_track
            .entry(o.track_id)
            .or_default()
            .push((o.frame_id, o.pixel));
    }
    let mut stats = TriangulationStats {
        tracks: by_track.len(),
        ..TriangulationStats::default()
    };
    let mut out = Vec::new();
    let mut views: Vec<(u64, Se3, Vector2<f64>)> = Vec::new();
    for (track_id, mut obs) in by_track {
        obs.sort_by(|a, b| {
            a.0.cmp(&b.0)
                .then(a.1[0].total_cmp(&b.1[0]))
                .then(a.1[1].total_cmp(&b.1[1]))
        });
        obs.dedup();
        if obs.windows(2).any(|w| w[0].0 == w[1].0) {
            stats.inconsistent += 1;
            continue;
        }
        views.clear();
        views.extend(obs.iter().filter_map(|&(f, px)| {
            let ok = px.iter().all(|v| v.is_finite());
            let t = poses.t_cw(f)?;
            ok.then(|| (f, t, Vector2::new(px[0], px[1])))
        }));
        match triangulate_track(&mut views, intrinsics, config, &mut stats) {
            Some(mut p) => {
                p.track_id = track_id;
                stats.accepted += 1;
                out.push(p);
            }
            None => continue,
        }
    }
    tracing::debug!(?stats, "triangulated tracks");
    Ok((out, stats))
}

fn triangulate_track(
    views: &mut Vec<(u64, Se3, Vector2<f64>)>,
    k: &Intrinsics,
    config: &TriangulationConfig,
    stats: &mut TriangulationStats,
) -> Option<TrackPoint> {
    let mut dropped = 0usize;
    loop {
        if views.len() < config.min_views {
            if dropped > 0 {
                stats.reprojection += 1;
            } else {
                stats.too_few_views += 1;
            }
            return None;
        }
        let poses: Vec<Se3> = views.iter().map(|v| v.1).collect();
        let pixels: Vec<Vector2<f64>> = views.iter().map(|v| v.2).collect();
        let Ok(t) = triangulate_pixels(
            k,
            &poses,
            &pixels,
            TriangulationMethod::Dlt,
            config.refine_iterations,
        ) else {
            stats.degenerate += 1;
            return None;
        };
        let min_depth = poses
            .iter()
            .map(|p| p.transform_point(&t.point_w).z)
            .fold(f64::INFINITY, f64::min);
        if !(t.in_front && min_depth > config.min_depth) {
            stats.cheirality += 1;
            return None;
        }
        if t.max_reprojection_error_px > config.max_reprojection_px {
            // Drop the worst view and try again.
            let worst = views
                .iter()
                .enumerate()
                .map(|(i, v)| {
                    let e = k
                        .project(&v.1.transform_point(&t.point_w))
                        .map_or(f64::INFINITY, |uv| (uv - v.2).norm());
                    (i, e)
                })
                .max_by(|a, b| a.1.total_cmp(&b.1).then(b.0.cmp(&a.0)))
                .map(|(i, _)| i)?;
            views.remove(worst);
            dropped += 1;
            continue;
        }
        if t.parallax_rad < config.min_parallax_deg.to_radians() {
            stats.low_parallax += 1;
            return None;
        }
        stats.outlier_views += dropped;
        let f = 0.5 * (k.fx + k.fy);
        let rel = std::f64::consts::SQRT_2 * config.pixel_sigma_px / (f * t.parallax_rad);
        let confidence = 1.0 / (1.0 + (rel / config.target_relative_sigma).powi(2));
        return Some(TrackPoint {
            track_id: 0,
            point_w: [t.point_w.x, t.point_w.y, t.point_w.z],
            frames: views.iter().map(|v| v.0).collect(),
            parallax_rad: t.parallax_rad,
            max_reprojection_px: t.max_reprojection_error_px,
            relative_depth_sigma: rel,
            confidence: confidence as f32,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::So3;
    use crate::rng::SplitMix64;
    use nalgebra::Vector3;

    fn kitti() -> Intrinsics {
        Intrinsics::new(707.0912, 707.0912, 601.8873, 183.1104, 1226, 370).unwrap()
    }

    /// Eight keyframes 1 m apart along z (a car driving forward), slightly yawing.
    fn window() -> BTreeMap<u64, Se3> {
        (0..8u64)
            .map(|i| {
                let c = Vector3::new(0.05 * i as f64, 0.0, i as f64);
                let r = So3::exp(&Vector3::new(0.0, 0.01 * i as f64, 0.0));
                (100 + i, Se3::new(r, -r.act(&c)))
            })
            .collect()
    }

    fn observe(
        poses: &BTreeMap<u64, Se3>,
        k: &Intrinsics,
        points: &[Vector3<f64>],
        noise_px: f64,
        rng: &mut SplitMix64,
    ) -> Vec<TrackObservation> {
        let mut obs = Vec::new();
        for (t, p) in points.iter().enumerate() {
            for (&f, pose) in poses {
                let Some(uv) = k.project(&pose.transform_point(p)) else {
                    continue;
                };
                if uv.x < 0.0 || uv.y < 0.0 || uv.x > 1225.0 || uv.y > 369.0 {
                    continue;
                }
                obs.push(TrackObservation {
                    track_id: t as u64,
                    frame_id: f,
                    pixel: [
                        uv.x + noise_px * rng.normal(),
                        uv.y + noise_px * rng.normal(),
                    ],
                });
            }
        }
        obs
    }

    #[test]
    fn street_tracks_with_half_pixel_noise_give_depth_within_one_percent() {
        let k = kitti();
        let poses = window();
        let mut rng = SplitMix64::from_state(7);
        // Facade and parked-car points 3-9 m to the side, 10-40 m ahead of the first keyframe.
        let points: Vec<Vector3<f64>> = (0..400)
            .map(|i| {
                let side = if i % 2 == 0 { -1.0 } else { 1.0 };
                Vector3::new(
                    side * (3.0 + 6.0 * rng.uniform()),
                    -2.0 + 3.5 * rng.uniform(),
                    10.0 + 30.0 * rng.uniform(),
                )
            })
            .collect();
        let obs = observe(&poses, &k, &points, 0.5, &mut rng);
        let (tri, stats) =
            triangulate_tracks(&obs, &poses, &k, &TriangulationConfig::default()).unwrap();
        let newest = poses[&107];
        let mut errs: Vec<(f64, f32, f64)> = tri
            .iter()
            .map(|t| {
                let truth = points[t.track_id as usize];
                let z_true = newest.transform_point(&truth).z;
                let z = newest.transform_point(&Vector3::from(t.point_w)).z;
                (
                    (z - z_true).abs() / z_true,
                    t.confidence,
                    t.relative_depth_sigma,
                )
            })
            .collect();
        errs.sort_by(|a, b| a.0.total_cmp(&b.0));
        let pct = |v: &[f64], q: f64| v[((v.len() - 1) as f64 * q) as usize];
        let all: Vec<f64> = errs.iter().map(|e| e.0).collect();
        // "Confident": predicted relative depth sigma <= 0.5 % (confidence >= 0.8).
        let confident: Vec<f64> = errs.iter().filter(|e| e.1 >= 0.8).map(|e| e.0).collect();
        let rms = |v: &[f64]| (v.iter().map(|e| e * e).sum::<f64>() / v.len() as f64).sqrt();
        println!(
            "{stats:?}\nrelative depth error in the newest keyframe over {} points: median {:.3}%, \
             RMS {:.3}%, p95 {:.3}%; confidence >= 0.8 ({} points): median {:.3}%, p95 {:.3}%, max {:.3}%",
            all.len(),
            100.0 * pct(&all, 0.5),
            100.0 * rms(&all),
            100.0 * pct(&all, 0.95),
            confident.len(),
            100.0 * pct(&confident, 0.5),
            100.0 * pct(&confident, 0.95),
            100.0 * confident.last().copied().unwrap_or(0.0),
        );
        assert!(stats.accepted >= 300, "{stats:?}");
        assert!(pct(&all, 0.5) < 0.01);
        assert!(pct(&confident, 0.95) < 0.01);
        assert!(confident.len() * 10 > all.len());
        // The predicted sigma is honest: the errors' RMS over sigma is of order one.
        let ratio =
            (errs.iter().map(|e| (e.0 / e.2).powi(2)).sum::<f64>() / errs.len() as f64).sqrt();
        println!("RMS(error / predicted sigma) = {ratio:.2}");
        assert!((0.2..3.0).contains(&ratio), "{ratio}");
    }

    #[test]
    fn outliers_cheirality_and_missing_poses_are_handled() {
        let k = kitti();
        let poses = window();
        let mut rng = SplitMix64::from_state(1);
        let p = Vector3::new(-5.0, -1.0, 25.0);
        let mut obs = observe(&poses, &k, &[p], 0.0, &mut rng);
        assert_eq!(obs.len(), 8);
        // One view 15 px off: dropped as an outlier, the point is still exact.
        obs[3].pixel[0] += 15.0;
        let cfg = TriangulationConfig::default();
        let (tri, stats) = triangulate_tracks(&obs, &poses, &k, &cfg).unwrap();
        assert_eq!(stats.outlier_views, 1);
        assert_eq!(tri[0].frames.len(), 7);
        assert!(!tri[0].frames.contains(&obs[3].frame_id));
        assert!((Vector3::from(tri[0].point_w) - p).norm() < 1e-6);
        // Only one keyframe has a pose: too few views.
        let one: BTreeMap<u64, Se3> = poses.iter().take(1).map(|(a, b)| (*a, *b)).collect();
        let (tri, stats) = triangulate_tracks(&obs, &one, &k, &cfg).unwrap();
        assert!(tri.is_empty());
        assert_eq!(stats.too_few_views, 1);
        // A point behind the cameras observed "through" the image (mirrored rays).
        let behind = Vector3::new(2.0, 0.5, -30.0);
        let mirrored: Vec<TrackObservation> = poses
            .iter()
            .map(|(&f, pose)| {
                let q = -pose.transform_point(&behind);
                let uv = k.project(&q).unwrap();
                TrackObservation {
                    track_id: 9,
                    frame_id: f,
                    pixel: [uv.x, uv.y],
                }
            })
            .collect();
        let (tri, stats) = triangulate_tracks(&mirrored, &poses, &k, &cfg).unwrap();
        assert!(tri.is_empty(), "{tri:?}");
        assert_eq!(stats.cheirality + stats.reprojection + stats.degenerate, 1);
        // A far point near the focus of expansion has too little parallax.
        let far = Vector3::new(0.4, 0.0, 3000.0);
        let obs = observe(&poses, &k, &[far], 0.0, &mut rng);
        let (_, stats) = triangulate_tracks(&obs, &poses, &k, &cfg).unwrap();
        assert_eq!(stats.low_parallax + stats.degenerate, 1, "{stats:?}");
        // Two different pixels for one track in one keyframe.
        let mut dup = observe(&poses, &k, &[p], 0.0, &mut rng);
        let mut extra = dup[0];
        extra.pixel[1] += 3.0;
        dup.push(extra);
        let (_, stats) = triangulate_tracks(&dup, &poses, &k, &cfg).unwrap();
        assert_eq!(stats.inconsistent, 1);
        assert!(
            triangulate_tracks(
                &dup,
                &poses,
                &k,
                &TriangulationConfig {
                    min_views: 1,
                    ..cfg
                }
            )
            .is_err()
        );
    }

    #[test]
    fn confidence_follows_parallax() {
        let k = kitti();
        let poses = window();
        let mut rng = SplitMix64::from_state(2);
        let near = Vector3::new(-4.0, 0.0, 12.0);
        let far = Vector3::new(-6.0, 0.0, 30.0);
        let obs = observe(&poses, &k, &[near, far], 0.0, &mut rng);
        let (tri, _) =
            triangulate_tracks(&obs, &poses, &k, &TriangulationConfig::default()).unwrap();
        assert_eq!(tri.len(), 2);
        assert!(tri[0].parallax_rad > tri[1].parallax_rad);
        assert!(tri[0].confidence > tri[1].confidence);
        assert!(tri[0].relative_depth_sigma < tri[1].relative_depth_sigma);
    }
}
