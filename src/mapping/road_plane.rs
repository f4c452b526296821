//! The road plane under a vehicle camera, found in the map's own points: the metric anchor of a
//! monocular map.
//!
//! # Why
//! A monocular map has no metric scale ([`super::scale`]): its unit is whatever the initialisation
//! made it. A vehicle camera's height above the road is known and nearly constant, so where the
//! map's road can be found at a keyframe, the camera's height above it *in map units* fixes the
//! scale: `metres per map unit = known_height_m / fitted height`. The caller does that division;
//! this module only finds the plane, or says why it would not. A refused keyframe gives no scale,
//! never a guessed one: every refusal is a [`RoadPlaneRefusal`] carrying the measured numbers.
//!
//! # How
//! 1. Candidates, from one of two sources. [`road_candidates_from_points`] (what the mapper
//!    uses): the map's points - the window's tracks triangulated with the refined poses - in the
//!    keyframe's camera, kept when they project into the image on a usable mask pixel at least
//!    `min_below_horizon_deg` below the horizon. [`road_candidates`] (measured, not used): the
//!    mapper's render of the map at the keyframe's pose (`depth` is
//!    `sum z alpha T`, unnormalised, so `depth / opacity` is the expected camera-z; see
//!    `render::RenderOutput`) becomes camera-frame points for the pixels whose ray is at least
//!    `min_below_horizon_deg` below the horizon, whose rendered opacity is at least `min_opacity`
//!    (there the depth is the map's surface, not a blend with empty space) and which an optional
//!    mask allows. Rays near the horizon are left out: they meet the road far away, where the
//!    rendered depth is least reliable and a small depth error moves the point the most. The
//!    pixels are thinned on a regular grid, not at random, so the same render always gives the
//!    same points.
//! 2. [`fit_road_plane`]: seeded RANSAC over 3-point planes, keeping only hypotheses whose
//!    upward normal is within `max_tilt_deg` of `up_c` and whose plane lies below the camera,
//!    scored by MSAC's truncated quadratic of the distances relative to the hypothesis's height
//!    (not the plain inlier count, which a plane bridging road and sidewalk can win); then
//!    least-squares refinement (centroid and the covariance's
//!    smallest eigenvector, inliers re-selected, three rounds); then the acceptance checks in a
//!    fixed order: tilt, support, spread.
//!
//! # Scale-free thresholds
//! Map units are arbitrary, so no threshold here is a length: the inlier band and the spread are
//! fractions of the candidate plane's own height, tilt and the horizon margin are angles, support
//! is a count and a fraction. Multiplying every point by `k` multiplies the fitted height by `k`
//! and leaves everything else as it was (up to rounding).
//!
//! # Conventions
//! Camera frame as OpenCV (x right, y down, z forward); pixel centres at integer coordinates, the
//! top-left pixel's at (0, 0) (`geometry::intrinsics`). `up_c` is the up direction in the camera
//! frame (`[0, -1, 0]` for a level camera); any finite non-zero vector, normalised here. A plane is
//! `normal_c . X = -height` with `normal_c` the unit normal pointing up (`normal_c . up_c > 0`),
//! so the camera centre is `height` above it along `normal_c`.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

use crate::error::{Error, Result};
use crate::geometry::Intrinsics;
use crate::imgproc::ImageF32;
use crate::rng::Pcg32;

/// `1.4826 x MAD` estimates a Gaussian's standard deviation.
const MAD_TO_SIGMA: f64 = 1.4826;

/// Least-squares refinement rounds after RANSAC (refit, then re-select the inliers).
const REFINE_ROUNDS: usize = 3;

/// Settings of the road-plane fit. Every threshold is scale-free (module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct RoadPlaneConfig {
    /// Only rays at least this far below the horizon (degrees; the horizon is the plane through
    /// the camera centre orthogonal to `up_c`): near-horizon rays meet the road far away, where
    /// rendered depth is least reliable.
    pub min_below_horizon_deg: f64,
    /// Largest angle between the plane's normal and `up_c`, degrees.
    pub max_tilt_deg: f64,
    /// Inlier band: `|signed distance to plane| < inlier_band x` the hypothesis's height.
    pub inlier_band: f64,
    /// Fewest inliers accepted.
    pub min_support: usize,
    /// Fewest inliers as a fraction of the candidate points.
    pub min_inlier_ratio: f64,
    /// Largest robust spread of the inliers' residuals (1.4826 x MAD of the signed distances) as
    /// a fraction of the height.
    pub max_spread: f64,
    /// RANSAC hypotheses drawn.
    pub iterations: usize,
    /// Candidate points kept at most (regular subsampling of the pixels, not random).
    pub max_points: usize,
    /// Pixels whose rendered opacity is below this are not candidates.
    pub min_opacity: f32,
    /// Seed of the RANSAC sampler (`rng::Pcg32`).
    pub seed: u64,
}

impl Default for RoadPlaneConfig {
    /// 3 degrees below the horizon, 12 degrees of tilt, a 5 % band, at least 150 inliers and 30 %
    /// of the candidates, spread at most 2.5 % of the height, 300 hypotheses over at most 4000
    /// points of opacity >= 0.95 (the depth fit's opacity gate).
    fn default() -> Self {
        Self {
            min_below_horizon_deg: 3.0,
            max_tilt_deg: 12.0,
            inlier_band: 0.05,
            min_support: 150,
            min_inlier_ratio: 0.3,
            max_spread: 0.025,
            iterations: 300,
            max_points: 4000,
            min_opacity: 0.95,
            seed: 0x726f_6164_706c_616e,
        }
    }
}

impl RoadPlaneConfig {
    /// The thresholds for the map's triangulated track points (what the mapper fits): tens of
    /// points below the horizon per keyframe, not thousands of pixels, so less support is
    /// required; the normal must be within 6 deg of up (a car pitches a few degrees at most;
    /// the synthetic street's fits that strayed further were the ones off by 30 % and more);
    /// a spread of 4 % of the height (the fits within 3 deg measured 0.6-3.2 %).
    pub(crate) fn for_track_points() -> Self {
        Self {
            max_tilt_deg: 6.0,
            min_support: 12,
            min_inlier_ratio: 0.25,
            max_spread: 0.04,
            ..Self::default()
        }
    }

    /// Checks every field; errors name it (`road_plane.<field>`).
    pub(crate) fn validate(&self) -> Result<()> {
        for (name, deg) in [
            ("min_below_horizon_deg", self.min_below_horizon_deg),
            ("max_tilt_deg", self.max_tilt_deg),
        ] {
            if !(deg.is_finite() && (0.0..90.0).contains(&deg)) {
                return Err(Error::invalid(
                    format!("road_plane.{name}"),
                    format!("must be in [0, 90) degrees, got {deg}"),
                ));
            }
        }
        // A band of a whole height or more would reach the camera centre itself.
        if !(self.inlier_band > 0.0 && self.inlier_band < 1.0) {
            return Err(Error::invalid(
                "road_plane.inlier_band",
                format!("must be in (0, 1), got {}", self.inlier_band),
            ));
        }
        if self.min_support < 3 {
            return Err(Error::invalid(
                "road_plane.min_support",
                format!(
                    "must be >= 3 (a plane needs 3 points), got {}",
                    self.min_support
                ),
            ));
        }
        if !(0.0..=1.0).contains(&self.min_inlier_ratio) {
            return Err(Error::invalid(
                "road_plane.min_inlier_ratio",
                format!("must be in [0, 1], got {}", self.min_inlier_ratio),
            ));
        }
        if !(self.max_spread.is_finite() && self.max_spread > 0.0) {
            return Err(Error::invalid(
                "road_plane.max_spread",
                format!("must be finite and > 0, got {}", self.max_spread),
            ));
        }
        if self.iterations == 0 {
            return Err(Error::invalid("road_plane.iterations", "must be > 0"));
        }
        // Fewer points than the support needed could never be accepted.
        if self.max_points < self.min_support {
            return Err(Error::invalid(
                "road_plane.max_points",
                format!(
                    "must be >= min_support ({}), got {}",
                    self.min_support, self.max_points
                ),
            ));
        }
        if !(self.min_opacity > 0.0 && self.min_opacity <= 1.0) {
            return Err(Error::invalid(
                "road_plane.min_opacity",
                format!("must be in (0, 1], got {}", self.min_opacity),
            ));
        }
        Ok(())
    }
}

/// An accepted road plane, in the keyframe's camera frame: points `X` on the road satisfy
/// `normal_c . X = -height`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct RoadPlane {
    /// Unit normal, pointing up (`normal_c . up_c > 0`).
    pub normal_c: [f64; 3],
    /// The camera centre's distance above the plane, map units, > 0.
    pub height: f64,
    /// Inliers of the final refined plane.
    pub support: usize,
    /// Candidate points given (finite ones).
    pub candidates: usize,
    /// Robust spread of the inliers' signed distances (1.4826 x MAD) over `height`.
    pub spread: f64,
    /// Angle between `normal_c` and `up_c`, degrees.
    pub tilt_deg: f64,
}

/// Why no plane was accepted, each with the measured numbers (for logs and status).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum RoadPlaneRefusal {
    /// Fewer finite candidate points than the support needed.
    TooFewCandidates {
        /// Finite candidate points given.
        candidates: usize,
        /// The least that could be accepted (`min_support`, at least 3).
        needed: usize,
    },
    /// No sampled triple gave a valid plane: upward normal within the tilt limit, below the
    /// camera (or `up_c` was zero or not finite).
    NoHypothesis,
    /// The refined plane's normal is too far from `up_c`.
    Tilted {
        /// Angle between the refined normal and `up_c`, degrees.
        tilt_deg: f64,
        /// `max_tilt_deg`.
        max_deg: f64,
    },
    /// Too few inliers, in count or as a fraction of the candidates.
    WeakSupport {
        /// Inliers of the refined plane.
        support: usize,
        /// Finite candidate points given.
        candidates: usize,
    },
    /// The inliers scatter too much about the plane: not a clean road surface.
    Spread {
        /// 1.4826 x MAD of the inliers' signed distances, over the height.
        spread: f64,
        /// `max_spread`.
        max: f64,
    },
}

impl std::fmt::Display for RoadPlaneRefusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            Self::TooFewCandidates { candidates, needed } => write!(
                f,
                "road plane: too few candidate points ({candidates}, at least {needed} needed)"
            ),
            Self::NoHypothesis => write!(
                f,
                "road plane: no sampled triple gave an upward plane below the camera within the \
                 tilt limit"
            ),
            Self::Tilted { tilt_deg, max_deg } => write!(
                f,
                "road plane: tilted {tilt_deg:.2} deg from up (at most {max_deg:.2} deg)"
            ),
            Self::WeakSupport {
                support,
                candidates,
            } => write!(
                f,
                "road plane: weak support ({support} inliers of {candidates} candidates)"
            ),
            Self::Spread { spread, max } => write!(
                f,
                "road plane: residual spread {spread:.4} of the height (at most {max:.4})"
            ),
        }
    }
}

impl RoadPlaneRefusal {
    /// A short stable name for logs and status: `too_few_candidates`, `no_hypothesis`, `tilted`,
    /// `weak_support`, `spread`.
    pub(crate) fn kind(&self) -> &'static str {
        match self {
            Self::TooFewCandidates { .. } => "too_few_candidates",
            Self::NoHypothesis => "no_hypothesis",
            Self::Tilted { .. } => "tilted",
            Self::WeakSupport { .. } => "weak_support",
            Self::Spread { .. } => "spread",
        }
    }
}

/// `up_c` normalised, or `None` when it is zero or not finite.
fn unit_up(up_c: [f64; 3]) -> Option<Vector3<f64>> {
    let up = Vector3::from(up_c);
    let norm = up.norm();
    (norm.is_finite() && norm > 0.0).then(|| up / norm)
}

/// The candidates among the map's points (the mapper passes the window's triangulated tracks) in
/// the keyframe's camera frame: those in front of the camera that project inside the image, on a
/// usable mask pixel, at least `min_below_horizon_deg` below the horizon. At most `max_points` are
/// kept, by a regular stride over the list.
pub(crate) fn road_candidates_from_points(
    points_c: &[[f64; 3]],
    mask: Option<&ImageF32>,
    intrinsics: &Intrinsics,
    up_c: [f64; 3],
    config: &RoadPlaneConfig,
) -> Result<Vec<[f64; 3]>> {
    let (up, w, h) = checked_inputs(config, intrinsics, up_c, &[("mask", mask)])?;
    let mask = mask.map(|m| m.plane(0));
    let sin_min_below = config.min_below_horizon_deg.to_radians().sin();
    let eligible: Vec<[f64; 3]> = points_c
        .iter()
        .filter(|p| {
            let v = Vector3::new(p[0], p[1], p[2]);
            if !(v.iter().all(|c| c.is_finite()) && v.z > 0.0) {
                return false;
            }
            let (x, y) = (
                intrinsics.fx * v.x / v.z + intrinsics.cx,
                intrinsics.fy * v.y / v.z + intrinsics.cy,
            );
            let (xi, yi) = (x.round(), y.round());
            if !(xi >= 0.0 && yi >= 0.0 && (xi as usize) < w && (yi as usize) < h) {
                return false;
            }
            if mask.is_some_and(|m| {
                let a = m[yi as usize * w + xi as usize];
                a.is_nan() || a < 0.5
            }) {
                return false;
            }
            -v.dot(&up) >= sin_min_below * v.norm()
        })
        .copied()
        .collect();
    let stride = eligible.len().div_ceil(config.max_points.max(1)).max(1);
    Ok(eligible.into_iter().step_by(stride).collect())
}

/// Camera-frame points of the pixels below the horizon (by at least `min_below_horizon_deg`)
/// with rendered opacity `>= min_opacity`, a finite positive expected depth `depth / opacity`,
/// and `mask >= 0.5` where a mask is given. `depth` and `opacity` are a render's
/// (`render::RenderOutput`: `depth` is the unnormalised `sum z alpha T`). The pixels are thinned
/// on a regular grid of stride `s` (the smallest for which at most `max_points` qualify), so the
/// result is deterministic and spread over the whole road region.
///
/// # Errors
/// [`Error::InvalidInput`] when `config` or `intrinsics` is invalid, `up_c` is zero or not finite,
/// or `depth`, `opacity` or `mask` is not one plane of the intrinsics' size.
#[allow(
    dead_code,
    reason = "the rendered-depth candidates: measured worse than the track points (README), kept tested for comparison"
)]
pub(crate) fn road_candidates(
    depth: &ImageF32,
    opacity: &ImageF32,
    mask: Option<&ImageF32>,
    intrinsics: &Intrinsics,
    up_c: [f64; 3],
    config: &RoadPlaneConfig,
) -> Result<Vec<[f64; 3]>> {
    let (up, w, h) = checked_inputs(
        config,
        intrinsics,
        up_c,
        &[
            ("depth", Some(depth)),
            ("opacity", Some(opacity)),
            ("mask", mask),
        ],
    )?;
    let (depth, opacity, mask) = (depth.plane(0), opacity.plane(0), mask.map(|m| m.plane(0)));
    let sin_min_below = config.min_below_horizon_deg.to_radians().sin();
    // The camera-frame point of pixel (x, y), when it is a candidate.
    let point_at = |x: usize, y: usize| -> Option<[f64; 3]> {
        let i = y * w + x;
        let a = opacity[i];
        // NaN samples fail.
        if a.is_nan() || a < config.min_opacity || mask.is_some_and(|m| m[i].is_nan() || m[i] < 0.5)
        {
            return None;
        }
        // The ray through the pixel centre, scaled to z = 1 so that `ray * z` is the point.
        let ray = Vector3::new(
            (x as f64 - intrinsics.cx) / intrinsics.fx,
            (y as f64 - intrinsics.cy) / intrinsics.fy,
            1.0,
        );
        // sin of the angle below the horizon, times |ray|.
        let below = -ray.dot(&up);
        if !(below > 0.0 && below >= sin_min_below * ray.norm()) {
            return None;
        }
        let z = f64::from(depth[i]) / f64::from(a);
        (z.is_finite() && z > 0.0).then(|| (ray * z).into())
    };
    let eligible: Vec<bool> = (0..h)
        .flat_map(|y| (0..w).map(move |x| (x, y)))
        .map(|(x, y)| point_at(x, y).is_some())
        .collect();
    // Grid of stride s, centred in its cells: pixels (s/2 + i s, s/2 + j s).
    let on_grid = |s: usize| {
        let o = s / 2;
        (o..h)
            .step_by(s)
            .flat_map(move |y| (o..w).step_by(s).map(move |x| (x, y)))
    };
    // The smallest stride keeping at most max_points; it exists because a stride of max(w, h)
    // leaves at most one pixel and validate() made max_points >= 3.
    let stride = (1..=w.max(h))
        .find(|&s| on_grid(s).filter(|&(x, y)| eligible[y * w + x]).count() <= config.max_points)
        .unwrap_or(w.max(h));
    Ok(on_grid(stride)
        .filter(|&(x, y)| eligible[y * w + x])
        .filter_map(|(x, y)| point_at(x, y))
        .collect())
}

/// A candidate plane `normal . X + height = 0`, `normal` unit and pointing up.
#[derive(Debug, Clone, Copy)]
struct Plane {
    normal: Vector3<f64>,
    height: f64,
}

impl Plane {
    /// Signed distance of `p` to the plane, positive above it.
    fn residual(&self, p: &Vector3<f64>) -> f64 {
        self.normal.dot(p) + self.height
    }

    /// The angle between the normal and `up`, degrees.
    fn tilt_deg(&self, up: &Vector3<f64>) -> f64 {
        self.normal.dot(up).clamp(-1.0, 1.0).acos().to_degrees()
    }

    /// The plane with `normal` (flipped to point along `up`) through `point`; `None` when the
    /// normal is not finite.
    fn oriented(normal: Vector3<f64>, point: &Vector3<f64>, up: &Vector3<f64>) -> Option<Self> {
        let normal = if normal.dot(up) < 0.0 {
            -normal
        } else {
            normal
        };
        let height = -normal.dot(point);
        (normal.iter().all(|v| v.is_finite()) && height.is_finite())
            .then_some(Self { normal, height })
    }

    /// The plane through three points; `None` when they are (nearly) collinear. The collinearity
    /// test compares the cross product with the product of the edge lengths, so it is scale-free.
    fn through(
        a: &Vector3<f64>,
        b: &Vector3<f64>,
        c: &Vector3<f64>,
        up: &Vector3<f64>,
    ) -> Option<Self> {
        let (ab, ac) = (b - a, c - a);
        let cross = ab.cross(&ac);
        let len = cross.norm();
        if len.is_nan() || len <= 1e-9 * ab.norm() * ac.norm() {
            return None;
        }
        Self::oriented(cross / len, a, up)
    }

    /// The least-squares plane of `points[inliers]`: through their centroid, normal to the
    /// covariance's smallest eigenvector. `None` with fewer than 3 points or a non-finite result.
    fn least_squares(
        points: &[Vector3<f64>],
        inliers: &[usize],
        up: &Vector3<f64>,
    ) -> Option<Self> {
        if inliers.len() < 3 {
            return None;
        }
        let n = inliers.len() as f64;
        let centroid = inliers.iter().map(|&i| points[i]).sum::<Vector3<f64>>() / n;
        let covariance = inliers
            .iter()
            .map(|&i| {
                let d = points[i] - centroid;
                d * d.transpose()
            })
            .sum::<Matrix3<f64>>()
            / n;
        let eigen = SymmetricEigen::new(covariance);
        let smallest = eigen.eigenvalues.imin();
        let normal = eigen.eigenvectors.column(smallest).into_owned();
        let norm = normal.norm();
        if norm.is_nan() || norm <= 0.0 {
            return None;
        }
        Self::oriented(normal / norm, &centroid, up)
    }

    /// Indices of the points within the band `inlier_band x height` of the plane.
    fn inliers(&self, points: &[Vector3<f64>], inlier_band: f64) -> Vec<usize> {
        let band = inlier_band * self.height;
        (0..points.len())
            .filter(|&i| self.residual(&points[i]).abs() < band)
            .collect()
    }
}

/// The median of `values` (reordered); `values` must be non-empty.
fn median(values: &mut [f64]) -> f64 {
    let (len, mid) = (values.len(), values.len() / 2);
    let (lower, m, _) = values.select_nth_unstable_by(mid, f64::total_cmp);
    let m = *m;
    if len % 2 == 1 {
        m
    } else {
        let below = lower.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        0.5 * (below + m)
    }
}

/// Fits the road plane to camera-frame points (module docs): seeded RANSAC over 3-point
/// hypotheses, keeping those whose normal (oriented to `up_c`) is within `max_tilt_deg` of `up_c`
/// and whose plane is below the camera (`height > 0`), scored by MSAC's cost
/// `sum min((r / height)^2, inlier_band^2)` of the signed distances `r` (lower wins; on a tie the
/// earlier hypothesis; why not the inlier count: see the code); then three rounds of least-squares refinement
/// (centroid and the covariance's smallest eigenvector, inliers re-selected with the refined
/// height's band; a round that would give a degenerate plane or one not below the camera ends the
/// refinement with the last valid plane); then the acceptance checks, in this order: tilt,
/// support (`>= min_support` and `>= min_inlier_ratio x candidates`), spread.
///
/// Points that are not finite are dropped and not counted as candidates. `config` should be
/// valid ([`RoadPlaneConfig::validate`]); the checks are written so that a NaN threshold refuses.
/// A zero or non-finite `up_c` gives [`RoadPlaneRefusal::NoHypothesis`].
pub(crate) fn fit_road_plane(
    points_c: &[[f64; 3]],
    up_c: [f64; 3],
    config: &RoadPlaneConfig,
) -> std::result::Result<RoadPlane, RoadPlaneRefusal> {
    let Some(up) = unit_up(up_c) else {
        return Err(RoadPlaneRefusal::NoHypothesis);
    };
    let points: Vec<Vector3<f64>> = points_c
        .iter()
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .map(|p| Vector3::from(*p))
        .collect();
    let candidates = points.len();
    let needed = config.min_support.max(3);
    if candidates < needed {
        return Err(RoadPlaneRefusal::TooFewCandidates { candidates, needed });
    }
    let band = config.inlier_band;

    // RANSAC, MSAC-scored (Torr & Zisserman 2000, as `geometry::ransac`): the cost of a
    // hypothesis is `sum min((r / height)^2, inlier_band^2)` over all points, lower wins, and a
    // strict comparison keeps the earlier hypothesis on a tie. Not the plain inlier count: next to
    // a kerb (a sidewalk 10 % of the height above the road, i.e. two bands) a slightly rolled
    // plane between road and sidewalk holds more points within the band than the road itself
    // does, and the count would pick it; its residuals fill the whole band, so MSAC does not.
    let mut rng = Pcg32::new(config.seed);
    let mut sample = [0usize; 3];
    let truncation = band * band;
    let mut best: Option<(Plane, f64)> = None;
    for _ in 0..config.iterations {
        rng.sample_distinct(candidates, &mut sample);
        let [a, b, c] = sample.map(|i| &points[i]);
        let Some(plane) = Plane::through(a, b, c, &up) else {
            continue;
        };
        if !(plane.tilt_deg(&up) <= config.max_tilt_deg && plane.height > 0.0) {
            continue;
        }
        let cost: f64 = points
            .iter()
            .map(|p| (plane.residual(p) / plane.height).powi(2).min(truncation))
            .sum();
        if best.is_none_or(|(_, best_cost)| cost < best_cost) {
            best = Some((plane, cost));
        }
    }
    let Some((mut plane, _)) = best else {
        return Err(RoadPlaneRefusal::NoHypothesis);
    };

    // Refinement: the band follows the refined height.
    let mut inliers = plane.inliers(&points, band);
    for _ in 0..REFINE_ROUNDS {
        match Plane::least_squares(&points, &inliers, &up) {
            Some(refit) if refit.height > 0.0 => {
                plane = refit;
                inliers = plane.inliers(&points, band);
            }
            _ => break,
        }
    }

    // Acceptance, in a fixed order: tilt, support, spread. Each test is "passes", so that a NaN
    // (measured or configured) refuses.
    let tilt_deg = plane.tilt_deg(&up);
    let tilt_ok = tilt_deg <= config.max_tilt_deg;
    if !tilt_ok {
        return Err(RoadPlaneRefusal::Tilted {
            tilt_deg,
            max_deg: config.max_tilt_deg,
        });
    }
    let support = inliers.len();
    if !(support >= needed && support as f64 >= config.min_inlier_ratio * candidates as f64) {
        return Err(RoadPlaneRefusal::WeakSupport {
            support,
            candidates,
        });
    }
    let mut residuals: Vec<f64> = inliers
        .iter()
        .map(|&i| plane.residual(&points[i]))
        .collect();
    let centre = median(&mut residuals);
    for r in &mut residuals {
        *r = (*r - centre).abs();
    }
    let spread = MAD_TO_SIGMA * median(&mut residuals) / plane.height;
    let spread_ok = spread <= config.max_spread;
    if !spread_ok {
        return Err(RoadPlaneRefusal::Spread {
            spread,
            max: config.max_spread,
        });
    }
    Ok(RoadPlane {
        normal_c: plane.normal.into(),
        height: plane.height,
        support,
        candidates,
        spread,
        tilt_deg,
    })
}

#[cfg(test)]
mod tests;

/// Validates the config, the intrinsics and `up_c` (normalised), and that every given image is
/// one plane of the intrinsics' size; returns the unit up and the size.
fn checked_inputs(
    config: &RoadPlaneConfig,
    intrinsics: &Intrinsics,
    up_c: [f64; 3],
    images: &[(&str, Option<&ImageF32>)],
) -> Result<(Vector3<f64>, usize, usize)> {
    config.validate()?;
    intrinsics.validate()?;
    let up = unit_up(up_c).ok_or_else(|| {
        Error::invalid("road_plane.up_c", format!("{up_c:?} is zero or not finite"))
    })?;
    let (w, h) = (intrinsics.width as usize, intrinsics.height as usize);
    for (name, img) in images {
        if let Some(img) = img
            && (img.width() != w || img.height() != h || img.channels() != 1)
        {
            return Err(Error::invalid(
                format!("road_plane {name}"),
                format!(
                    "is {}x{}x{}, expected {w}x{h}x1 (the intrinsics' size, one plane)",
                    img.width(),
                    img.height(),
                    img.channels()
                ),
            ));
        }
    }
    Ok((up, w, h))
}
