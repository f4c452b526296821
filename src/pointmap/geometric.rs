//! The geometric pointmap source, the embedded default (no weights): grid-spread Shi-Tomasi
//! corners, persistent pyramidal KLT tracks with a forward-backward check ([`super::tracks`]),
//! the essential matrix by 5-point RANSAC with cheirality ([`crate::geometry::essential`]; the
//! 8-point solver is degenerate on the road plane), and two-view triangulation of the inliers in
//! a's camera frame with `|t_ba| = 1` (an arbitrary scale: see the [module docs](super)).
//!
//! # When there are no points
//! The translation direction, and so every depth, is determined only by parallax. The parallax of
//! a correspondence is the angle between its two viewing rays once the rotation is removed,
//! `angle(R_ba K^-1 x_a, K^-1 x_b)` (the angle the triangulated point subtends at the two camera
//! centres). When the median over the inliers is below `min_median_parallax_deg` (near-pure
//! rotation, or a standing camera) the pair gets correspondences with `point_a = None` and no
//! [`RelativeMotion`]: an essential matrix fitted to such a pair has an arbitrary translation, and
//! its "depths" would be garbage. Single points below `min_point_parallax_deg` get no point either.
//!
//! # Confidence
//! With `sigma = confidence_sigma_px` and `theta0 = confidence_parallax_deg`:
//! - a correspondence with a point: `c = p^2 / (p^2 + theta0^2) * exp(-e^2 / (2 sigma^2))` with `p`
//!   its parallax and `e` the larger of its two reprojection errors in pixels. The first factor
//!   follows the depth's relative precision, which is proportional to `1 / p` (so `c` is half
//!   at `p = theta0` and tends to 0 with the parallax); the second is a Gaussian likelihood of
//!   the reprojection residual.
//! - without a point: `c = exp(-d^2 / (2 sigma^2))` with `d` the Sampson distance in pixels to the
//!   estimated epipolar geometry, or `c = 1` when no geometry could be estimated (the match then
//!   passed only KLT's residual and forward-backward checks).
//!
//! Epipolar outliers are left out of the result and their tracks are ended (a track that breaks
//! the epipolar constraint has drifted or sits on a moving object).

use nalgebra::{Matrix3, Vector2, Vector3};

use super::tracks::{ActiveTrack, TrackMatch, TrackStore};
use super::{Correspondence, PairPointmap, PointmapFrame, PointmapSource, RelativeMotion};
use crate::error::{Error, Result};
use crate::geometry::essential::{
    ESSENTIAL_MIN_POINTS, EssentialConfig, estimate_relative_pose, sampson_distance,
};
use crate::geometry::triangulation::{TriangulationMethod, triangulate_pixels};
use crate::geometry::{Intrinsics, Se3};
use crate::imgproc::ImageF32;
use crate::imgproc::corners::CornerConfig;
use crate::imgproc::klt::KltConfig;

/// Settings of [`Geometric`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeometricConfig {
    /// Corner detection (grid cells, corners per cell, spacing), also for replenishing.
    pub corners: CornerConfig,
    /// KLT tracking.
    pub klt: KltConfig,
    /// Pyramid levels for KLT (level 0 is the image).
    pub pyramid_levels: usize,
    /// The two-view stage (essential matrix, triangulation, confidence), shared with the other
    /// sparse sources.
    pub two_view: TwoViewConfig,
}

impl Default for GeometricConfig {
    fn default() -> Self {
        Self {
            // Denser than the detector's own default: two-view geometry and PnP both gain from
            // more, evenly spread matches (about 1500 candidates on a 1226x370 KITTI frame).
            corners: CornerConfig {
                cell_size: 20,
                max_per_cell: 3,
                min_distance: 7.0,
                ..CornerConfig::default()
            },
            klt: KltConfig::default(),
            pyramid_levels: 4,
            two_view: TwoViewConfig::default(),
        }
    }
}

impl GeometricConfig {
    /// Pixels of the image the defaults were tuned on (KITTI's 1226x370).
    const TUNED_PIXELS: f64 = 1226.0 * 370.0;

    /// The defaults adapted to frames of `width x height`: the defaults' spacings are pixels of a
    /// 1226x370 frame, and kept as they are a 307x93 frame (a quarter of KITTI) gets only ~50
    /// tracks per pair, of which a tenth survive five frames, too few to start a map on the
    /// stride replays. Below that size the corner grid, the spacing and the KLT window shrink
    /// with the linear scale `s = sqrt(pixels / 1226x370)` (never below 8 px cells, 3 px
    /// spacing, radius 4), so the candidate count stays of the same order, and the pyramid stops
    /// where its top level would be under 12 px high. Measured on the KITTI 06 stride replay seed
    /// 4 at 307x93: 229 matches per pair instead of 47, and 55 instead of 12 of the first pair's
    /// tracks alive two frames later. At 1226x370 and above this is [`Default::default`].
    pub fn for_image_size(width: u32, height: u32) -> Self {
        let mut c = Self::default();
        let s = ((width as f64 * height as f64) / Self::TUNED_PIXELS).sqrt();
        if s < 1.0 {
            c.corners.cell_size = ((c.corners.cell_size as f64 * s).round() as usize).max(8);
            c.corners.min_distance = (c.corners.min_distance * s as f32).max(3.0);
            c.klt.window_radius = ((c.klt.window_radius as f64 * s).round() as usize).max(4);
            c.corners.border = c.corners.border.min(c.klt.window_radius + 1);
        }
        while c.pyramid_levels > 1 && (height >> (c.pyramid_levels - 1)) < 12 {
            c.pyramid_levels -= 1;
        }
        c
    }

    /// Checks every field (errors name it), including the nested configs.
    pub fn validate(&self) -> Result<()> {
        self.corners.validate()?;
        self.klt.validate()?;
        if self.pyramid_levels == 0 {
            return Err(Error::invalid("geometric.pyramid_levels", "must be >= 1"));
        }
        self.two_view.validate("geometric.two_view")
    }
}

/// Settings of the two-view stage (module docs): from pixel matches to a relative
/// motion, triangulated points and confidences. Used by [`Geometric`] and by the XFeat source.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TwoViewConfig {
    /// Essential-matrix RANSAC and refinement.
    pub essential: EssentialConfig,
    /// Fewest tracked correspondences for which a relative pose is attempted (at least 5).
    pub min_matches_for_geometry: usize,
    /// Median inlier parallax, degrees, below which the pair is treated as rotation-only or
    /// standing (no points, no motion).
    pub min_median_parallax_deg: f64,
    /// Parallax, degrees, below which a single correspondence gets no point.
    pub min_point_parallax_deg: f64,
    /// Largest reprojection error, pixels, of a triangulated point that is returned.
    pub max_reprojection_px: f64,
    /// `theta0` of the confidence (module docs), degrees: the parallax at which the parallax
    /// factor is 1/2.
    pub confidence_parallax_deg: f64,
    /// `sigma` of the confidence (module docs), pixels.
    pub confidence_sigma_px: f64,
    /// Gauss-Newton iterations refining each triangulated point.
    pub triangulation_refine_iterations: usize,
}

impl Default for TwoViewConfig {
    fn default() -> Self {
        Self {
            essential: EssentialConfig::default(),
            min_matches_for_geometry: 15,
            min_median_parallax_deg: 0.25,
            min_point_parallax_deg: 0.05,
            max_reprojection_px: 2.0,
            confidence_parallax_deg: 1.0,
            confidence_sigma_px: 1.0,
            triangulation_refine_iterations: 3,
        }
    }
}

impl TwoViewConfig {
    /// Checks every field; errors name it as `{prefix}.{field}` (e.g. `geometric.two_view`).
    pub fn validate(&self, prefix: &str) -> Result<()> {
        if self.min_matches_for_geometry < ESSENTIAL_MIN_POINTS {
            return Err(Error::invalid(
                format!("{prefix}.min_matches_for_geometry"),
                format!(
                    "{} is below the 5-point minimum {ESSENTIAL_MIN_POINTS}",
                    self.min_matches_for_geometry
                ),
            ));
        }
        for (name, v) in [
            ("min_median_parallax_deg", self.min_median_parallax_deg),
            ("min_point_parallax_deg", self.min_point_parallax_deg),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::invalid(
                    format!("{prefix}.{name}"),
                    format!("{v} is not a finite value >= 0"),
                ));
            }
        }
        for (name, v) in [
            ("max_reprojection_px", self.max_reprojection_px),
            ("confidence_parallax_deg", self.confidence_parallax_deg),
            ("confidence_sigma_px", self.confidence_sigma_px),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::invalid(
                    format!("{prefix}.{name}"),
                    format!("{v} is not a finite value > 0"),
                ));
            }
        }
        Ok(())
    }
}

/// The geometric pointmap source (module docs). Keeps one track store: calls along a sequence
/// (`pair(k-1, k)`, `pair(k, k+1)`, ...) continue the tracks; any other `a` restarts them.
#[derive(Debug, Clone)]
pub struct Geometric {
    config: GeometricConfig,
    store: TrackStore,
}

impl Geometric {
    /// A source with `config` (validated).
    pub fn new(config: GeometricConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self {
            config,
            store: TrackStore::new(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &GeometricConfig {
        &self.config
    }

    /// The tracks alive in the last frame b seen (including the corners just added there), with
    /// their ids and observation counts.
    pub fn tracks(&self) -> &[ActiveTrack] {
        self.store.tracks()
    }

    /// Id of the last frame b seen (the frame `a` of the fast path's next call).
    pub fn last_frame_id(&self) -> Option<u64> {
        self.store.frame_id()
    }
}

/// The grey image of a frame, after checking it against its intrinsics
/// ([`PointmapFrame::validate`]; the conversion cannot fail once the channel count is 1 or 3).
fn grey_of(frame: &PointmapFrame<'_>, which: &str) -> Result<ImageF32> {
    frame.validate(which)?;
    frame.image.to_grey()
}

/// Smallest side the front end accepts: a KLT window and the corner border must fit.
fn min_side(config: &GeometricConfig) -> usize {
    2 * (config.klt.window_radius + config.corners.border.max(config.corners.window_radius + 1)) + 2
}

/// The unit viewing ray of a pixel.
fn ray(k: &Intrinsics, p: &Vector2<f64>) -> Vector3<f64> {
    Vector3::new((p.x - k.cx) / k.fx, (p.y - k.cy) / k.fy, 1.0).normalize()
}

/// Parallax angle (radians) of a correspondence under rotation `r_ba` (module docs).
fn parallax(r_ba: &Matrix3<f64>, ray_a: &Vector3<f64>, ray_b: &Vector3<f64>) -> f64 {
    let ra = r_ba * ray_a;
    ra.cross(ray_b).norm().atan2(ra.dot(ray_b))
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(0.0)
}

fn to_f64(p: &Vector2<f32>) -> Vector2<f64> {
    Vector2::new(f64::from(p.x), f64::from(p.y))
}

/// The two-view stage of the [module docs](self) on the matches `px_a[i] <-> px_b[i]` (track
/// `track_ids[i]`) between frames `a_id` and `b_id` of one camera `k`: relative pose by 5-point
/// RANSAC, triangulated inlier points in a's camera frame with `|t_ba| = 1`, and confidences.
///
/// Returns the pair pointmap and, per match, whether it was kept: epipolar outliers are left out
/// (their tracks should end); when no geometry can be estimated every match is kept, without a
/// point and with confidence 1. Shared by [`Geometric`] and the XFeat source.
pub(crate) fn two_view(
    a_id: u64,
    b_id: u64,
    px_a: &[Vector2<f64>],
    px_b: &[Vector2<f64>],
    track_ids: &[u64],
    k: &Intrinsics,
    cfg: &TwoViewConfig,
) -> Result<(PairPointmap, Vec<bool>)> {
    if px_a.len() != px_b.len() || px_a.len() != track_ids.len() {
        return Err(Error::size_mismatch(
            format!("two-view matches ({a_id} -> {b_id})"),
            format!("{} pixels in a, b and track ids", px_a.len()),
            format!("{}, {}, {}", px_a.len(), px_b.len(), track_ids.len()),
        ));
    }
    let geometry = if px_a.len() >= cfg.min_matches_for_geometry {
        match estimate_relative_pose(px_a, px_b, k, &cfg.essential) {
            Ok(rel) => Some(rel),
            Err(Error::Degenerate { .. }) => None,
            Err(e) => return Err(e),
        }
    } else {
        None
    };

    let mut out = PairPointmap::default();
    let Some(rel) = geometry else {
        tracing::debug!(
            a = a_id,
            b = b_id,
            matches = px_a.len(),
            "pointmap two-view: no relative pose; correspondences without points"
        );
        out.correspondences = px_a
            .iter()
            .zip(px_b)
            .zip(track_ids)
            .map(|((pa, pb), id)| Correspondence {
                pixel_a: [pa.x, pa.y],
                pixel_b: [pb.x, pb.y],
                point_a: None,
                confidence: 1.0,
                track_id: Some(*id),
            })
            .collect();
        return Ok((out, vec![true; px_a.len()]));
    };

    let t_ba: Se3 = rel.t_21;
    let r_ba = *t_ba.rotation.matrix();
    let kinv = k.inverse_k();
    let f = kinv.transpose() * rel.essential * kinv;
    let parallaxes: Vec<f64> = px_a
        .iter()
        .zip(px_b)
        .map(|(pa, pb)| parallax(&r_ba, &ray(k, pa), &ray(k, pb)))
        .collect();
    let mut inlier_parallax: Vec<f64> = parallaxes
        .iter()
        .zip(&rel.inliers)
        .filter(|(_, inl)| **inl)
        .map(|(p, _)| *p)
        .collect();
    let median_parallax_deg = median(&mut inlier_parallax).to_degrees();
    let well_conditioned = median_parallax_deg >= cfg.min_median_parallax_deg;
    let sigma2 = cfg.confidence_sigma_px * cfg.confidence_sigma_px;
    let theta0 = cfg.confidence_parallax_deg.to_radians();
    let min_point_parallax = cfg.min_point_parallax_deg.to_radians();
    let poses = [Se3::identity(), t_ba];

    let mut kept = vec![false; px_a.len()];
    let mut with_points = 0usize;
    for (i, keep) in kept.iter_mut().enumerate() {
        if !rel.inliers.get(i).copied().unwrap_or(false) {
            continue;
        }
        *keep = true;
        let (pa, pb) = (px_a[i], px_b[i]);
        let d = sampson_distance(&f, &pa, &pb);
        let mut c = Correspondence {
            pixel_a: [pa.x, pa.y],
            pixel_b: [pb.x, pb.y],
            point_a: None,
            confidence: (-(d * d) / (2.0 * sigma2)).exp() as f32,
            track_id: Some(track_ids[i]),
        };
        let p = parallaxes[i];
        if well_conditioned && p >= min_point_parallax {
            // A failed triangulation (parallel rays) just leaves the point out.
            if let Ok(tp) = triangulate_pixels(
                k,
                &poses,
                &[pa, pb],
                TriangulationMethod::Dlt,
                cfg.triangulation_refine_iterations,
            ) && tp.in_front
                && tp.max_reprojection_error_px <= cfg.max_reprojection_px
                && tp.point_w.iter().all(|v| v.is_finite())
            {
                let e = tp.max_reprojection_error_px;
                let c_par = p * p / (p * p + theta0 * theta0);
                c.confidence = (c_par * (-(e * e) / (2.0 * sigma2)).exp()) as f32;
                c.point_a = Some([tp.point_w.x, tp.point_w.y, tp.point_w.z]);
                with_points += 1;
            }
        }
        out.correspondences.push(c);
    }
    if well_conditioned {
        let t = t_ba.translation;
        out.relative_motion_ba = Some(RelativeMotion {
            rotation_ba: t_ba.rotation,
            translation_dir_ba: [t.x, t.y, t.z],
            num_inliers: rel.num_inliers,
            median_parallax_deg,
        });
    }
    tracing::debug!(
        a = a_id,
        b = b_id,
        matches = px_a.len(),
        inliers = rel.num_inliers,
        with_points,
        median_parallax_deg,
        well_conditioned,
        "pointmap two-view"
    );
    Ok((out, kept))
}

impl PointmapSource for Geometric {
    fn pair(&mut self, a: &PointmapFrame<'_>, b: &PointmapFrame<'_>) -> Result<PairPointmap> {
        let cfg = self.config;
        if a.intrinsics != b.intrinsics {
            return Err(Error::invalid(
                format!("pointmap pair ({} -> {})", a.id, b.id),
                "the geometric source needs one camera: the two frames' intrinsics differ",
            ));
        }
        if a.id == b.id {
            return Err(Error::invalid(
                format!("pointmap pair ({} -> {})", a.id, b.id),
                "a frame cannot be paired with itself (same id)",
            ));
        }
        let grey_a = grey_of(a, "a")?;
        let grey_b = grey_of(b, "b")?;
        let side = min_side(&cfg);
        if grey_a.width() < side || grey_a.height() < side {
            return Err(Error::invalid(
                format!("pointmap frame a (id {})", a.id),
                format!(
                    "{}x{} is too small: the geometric source needs at least {side}x{side}",
                    grey_a.width(),
                    grey_a.height()
                ),
            ));
        }
        let k = a.intrinsics;

        let reused = self
            .store
            .ensure_at(a.id, &grey_a, cfg.pyramid_levels, &cfg.corners)?;
        let matches = self.store.track_to(&grey_b, cfg.pyramid_levels, &cfg.klt)?;
        let px_a: Vec<Vector2<f64>> = matches.iter().map(|m| to_f64(&m.from)).collect();
        let px_b: Vec<Vector2<f64>> = matches.iter().map(|m| to_f64(&m.to)).collect();

        let ids: Vec<u64> = matches.iter().map(|m| m.id).collect();
        let (out, kept_flags) = two_view(a.id, b.id, &px_a, &px_b, &ids, &k, &cfg.two_view)?;
        let kept: Vec<TrackMatch> = matches
            .iter()
            .zip(&kept_flags)
            .filter(|(_, keep)| **keep)
            .map(|(m, _)| *m)
            .collect();
        tracing::debug!(
            a = a.id,
            b = b.id,
            reused_tracks = reused,
            tracked = matches.len(),
            kept = kept.len(),
            "pointmap geometric pair"
        );
        self.store.commit(b.id, &grey_b, &kept, &cfg.corners)?;
        Ok(out)
    }

    fn name(&self) -> &str {
        "geometric"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_config_for_an_image_size_scales_below_the_tuned_size_only() {
        let d = GeometricConfig::default();
        assert_eq!(GeometricConfig::for_image_size(1226, 370), d);
        assert_eq!(GeometricConfig::for_image_size(2452, 740), d);
        // A quarter of KITTI: cells 20 * 0.25 = 5 -> the 8 px floor, spacing 7 * 0.25 -> 3 px,
        // and a pyramid whose top level (93 >> 2 = 23 px) is at least 12 px high.
        let q = GeometricConfig::for_image_size(307, 93);
        assert_eq!(q.corners.cell_size, 8);
        assert_eq!(q.corners.min_distance, 3.0);
        assert_eq!(q.pyramid_levels, 3);
        assert_eq!(q.klt.window_radius, 4);
        assert_eq!(q.corners.border, 5);
        assert!(q.validate().is_ok());
        assert!(min_side(&q) <= 93, "{}", min_side(&q));
        // Half of KITTI: cells 10, spacing 3.5, all four levels (185 >> 3 = 23).
        let h = GeometricConfig::for_image_size(613, 185);
        assert_eq!(h.corners.cell_size, 10);
        assert_eq!(h.corners.min_distance, 3.5);
        assert_eq!(h.pyramid_levels, 4);
        // A tiny frame keeps one level.
        assert_eq!(GeometricConfig::for_image_size(40, 20).pyramid_levels, 1);
    }

    /// A smooth random texture (sum of sinusoids): well-conditioned corners everywhere.
    fn texture(w: usize, h: usize, shift_x: usize) -> ImageF32 {
        let mut data = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                let (u, v) = ((x + shift_x) as f32, y as f32);
                let s = (0.21 * u + 0.05 * v).sin()
                    + (0.07 * u - 0.19 * v).sin()
                    + 0.6 * (0.13 * u * 0.7 + 0.31 * v).cos() * (0.05 * u).sin();
                data.push(0.5 + 0.15 * s);
            }
        }
        ImageF32::from_planar(w, h, 1, data).expect("texture")
    }

    fn k(w: usize, h: usize) -> Intrinsics {
        Intrinsics::new(
            200.0,
            200.0,
            w as f64 / 2.0,
            h as f64 / 2.0,
            w as u32,
            h as u32,
        )
        .expect("k")
    }

    #[test]
    fn rejects_mismatched_and_unsupported_frames() {
        let mut src = Geometric::new(GeometricConfig::default()).expect("source");
        let (a, b) = (texture(160, 120, 0), texture(150, 120, 0));
        let fa = PointmapFrame {
            id: 0,
            image: &a,
            intrinsics: k(160, 120),
        };
        // Image of another size than its (shared) intrinsics.
        let fb = PointmapFrame {
            id: 1,
            image: &b,
            intrinsics: k(160, 120),
        };
        assert!(matches!(
            src.pair(&fa, &fb),
            Err(Error::SizeMismatch { .. })
        ));
        // Differing intrinsics.
        let fb = PointmapFrame {
            id: 1,
            image: &b,
            intrinsics: k(150, 120),
        };
        assert!(matches!(
            src.pair(&fa, &fb),
            Err(Error::InvalidInput { .. })
        ));
        // Two channels.
        let two = ImageF32::zeros(160, 120, 2).expect("2 channels");
        let fb = PointmapFrame {
            id: 1,
            image: &two,
            intrinsics: k(160, 120),
        };
        assert!(matches!(
            src.pair(&fa, &fb),
            Err(Error::InvalidInput { .. })
        ));
        // Too small for the tracker, and a frame paired with itself.
        let tiny = texture(12, 12, 0);
        let ft = PointmapFrame {
            id: 2,
            image: &tiny,
            intrinsics: k(12, 12),
        };
        let ft2 = PointmapFrame { id: 3, ..ft };
        assert!(matches!(
            src.pair(&ft, &ft2),
            Err(Error::InvalidInput { .. })
        ));
        assert!(matches!(
            src.pair(&fa, &fa),
            Err(Error::InvalidInput { .. })
        ));
        // Invalid config.
        let mut cfg = GeometricConfig::default();
        cfg.two_view.min_matches_for_geometry = 4;
        assert!(Geometric::new(cfg).is_err());
    }

    #[test]
    fn a_standing_camera_gives_matches_without_points() {
        // The same image under two ids: zero motion, so no parallax, no points, no motion.
        let img = texture(200, 150, 0);
        let mut src = Geometric::new(GeometricConfig::default()).expect("source");
        let fa = PointmapFrame {
            id: 0,
            image: &img,
            intrinsics: k(200, 150),
        };
        let fb = PointmapFrame { id: 1, ..fa };
        let out = src.pair(&fa, &fb).expect("pair");
        assert!(
            out.correspondences.len() >= 30,
            "{}",
            out.correspondences.len()
        );
        assert!(out.correspondences.iter().all(|c| c.point_a.is_none()));
        assert!(out.relative_motion_ba.is_none());
    }

    #[test]
    fn tracks_continue_along_consecutive_calls_and_restart_otherwise() {
        // A texture shifted by whole pixels: a fronto-parallel plane seen by a camera moving
        // sideways, exactly (no resampling).
        let imgs: Vec<ImageF32> = (0..3).map(|i| texture(200, 150, 4 * i)).collect();
        let kk = k(200, 150);
        let frame = |i: usize| PointmapFrame {
            id: i as u64,
            image: &imgs[i],
            intrinsics: kk,
        };
        let mut src = Geometric::new(GeometricConfig::default()).expect("source");
        let first = src.pair(&frame(0), &frame(1)).expect("pair 0-1");
        assert_eq!(src.last_frame_id(), Some(1));
        let second = src.pair(&frame(1), &frame(2)).expect("pair 1-2");
        let ids1: Vec<u64> = first
            .correspondences
            .iter()
            .filter_map(|c| c.track_id)
            .collect();
        let again = second
            .correspondences
            .iter()
            .filter(|c| c.track_id.is_some_and(|id| ids1.contains(&id)))
            .count();
        assert!(
            again as f64 > 0.6 * ids1.len() as f64,
            "{again} of {}",
            ids1.len()
        );
        // Every match moved 4 px to the left.
        for c in &second.correspondences {
            assert!((c.pixel_b[0] - (c.pixel_a[0] - 4.0)).abs() < 0.1);
            assert!((c.pixel_b[1] - c.pixel_a[1]).abs() < 0.1);
        }
        // A pair that does not start at the last frame restarts: all ids are new.
        let max_id = src.tracks().iter().map(|t| t.id).max().expect("tracks");
        let third = src.pair(&frame(0), &frame(1)).expect("restart");
        assert!(
            third
                .correspondences
                .iter()
                .all(|c| c.track_id.is_some_and(|id| id > max_id))
        );
    }
}
