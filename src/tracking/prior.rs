//! The PnP pose prior of a frame `k`: 3D points for the correspondences `(pixel_a in k-1,
//! pixel_b in k)` of a pointmap source, then RANSAC-PnP on `pixel_b` with frame `k`'s intrinsics.
//!
//! Two ways to get the 3D points (the scale belongs to the map: a pose in map units needs points
//! in map units):
//! - **map** ([`lift_from_render`], the default): the map rendered at frame `k-1`'s pose gives
//!   the depth `z = depth / opacity` at `pixel_a` (the rasterizer's depth is `sum z alpha T`,
//!   unnormalised), used only where the opacity exceeds [`PriorConfig::min_opacity`] (0.95) on
//!   every pixel of the sample's support and the support has no depth discontinuity; the pixel is
//!   back-projected with `k-1`'s intrinsics and `T_wc(k-1)`. The points are in map units, so the
//!   pose is too: no per-pair scale reaches the trajectory (the follow-up paper S3PO-GS does the
//!   same).
//! - **pointmap** ([`lift_from_pointmap`], the paper): the source's `point_a` (arbitrary scale)
//!   times a caller-supplied scale (the pair's scale to the map, estimated by the mapping
//!   stage), placed with `T_wc(k-1)`.
//!
//! # Depth sampling
//! The support of a sample at `(u, v)` is the 2x2 block of pixels around it (`floor`, `floor + 1`,
//! clamped at the last row or column). [`DepthSampling::Bilinear`] (the default) interpolates the
//! four normalised depths `z_i = depth_i / opacity_i` bilinearly; [`DepthSampling::Nearest`] takes
//! the nearest pixel's. Either way the sample is rejected when any support pixel has opacity
//! `<= min_opacity`, or when `max z_i / min z_i - 1 > max_depth_jump`: interpolating across an
//! occlusion edge would invent a point between the two surfaces. The test is a relative one, so
//! a road close to the horizon (whose depth changes by `1 / (v - v_horizon)` per row) is rejected
//! too, where its depth is poorly determined anyway.
//!
//! # Verdict
//! Fewer than [`PriorConfig::min_points`] lifted points, or a PnP failure, is an error (never a
//! pose). A pose with fewer than [`PriorConfig::good_min_inliers`] inliers or an inlier ratio below
//! [`PriorConfig::good_min_inlier_ratio`] is [`PriorQuality::Weak`]: the tracker then prefers the
//! motion model where it has one, unless the motion model's prediction explains fewer of the
//! lifted points than the PnP pose does ([`motion_consensus`]).

use nalgebra::{Vector2, Vector3};

use crate::error::{Error, Result};
use crate::geometry::pnp::{PNP_MIN_POINTS, PnpConfig, solve_pnp_ransac};
use crate::geometry::{Intrinsics, Se3};
use crate::pointmap::{Correspondence, Landmarks};
use crate::render::RenderOutput;

mod coverage;

pub use coverage::{COVERAGE_GRID, inlier_coverage};

/// How the rendered depth is read at a sub-pixel position (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DepthSampling {
    /// The nearest pixel's depth.
    Nearest,
    /// Bilinear interpolation of the 2x2 support's normalised depths.
    Bilinear,
}

/// Settings of the PnP prior (module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PriorConfig {
    /// Rendered opacity every support pixel must exceed (0.95: where the render is this opaque its
    /// depth is the surface's, not a blend with the background).
    pub min_opacity: f32,
    /// Depth sampling (bilinear).
    pub sampling: DepthSampling,
    /// Largest relative depth spread `max z / min z - 1` over a sample's support (0.1).
    pub max_depth_jump: f64,
    /// Correspondences below this confidence are not used (0: all).
    pub min_confidence: f32,
    /// RANSAC-PnP settings (threshold in pixels of frame `k`).
    pub pnp: PnpConfig,
    /// Fewest lifted points PnP is attempted with (12; at least `PNP_MIN_POINTS`).
    pub min_points: usize,
    /// Fewest inliers of a `PriorQuality::Good` prior (30).
    pub good_min_inliers: usize,
    /// Lowest inlier ratio of a `PriorQuality::Good` prior (0.5).
    pub good_min_inlier_ratio: f64,
    /// A weak PnP prior overrules the motion model when the model's predicted pose explains
    /// fewer lifted points (within the PnP inlier threshold) than this fraction of the PnP
    /// inliers' count (1.0: the better-supported hypothesis wins, the motion model on ties; 0:
    /// the motion model always wins, the behaviour before). See `motion_consensus`.
    pub motion_min_consensus: f64,
    /// Map mode: a correspondence the render cannot lift (too little opacity, a depth
    /// discontinuity, outside) takes its track's landmark when the mapper has one
    /// ([`fill_from_landmarks`]).
    pub landmark_fill: bool,
    /// Largest predicted relative depth error of a landmark the fill uses (0.1: a parallax of
    /// about 4.6 degrees at 1 px noise and f = 177 px). Measured on KITTI 06 at 1/4 resolution:
    /// with every landmark the fill helped the replays of 1..5-frame steps but cost 0.11 m on the
    /// 1..3 replay seed 1; with this bound that replay was as before.
    pub landmark_max_relative_depth_sigma: f64,
}

impl Default for PriorConfig {
    fn default() -> Self {
        Self {
            min_opacity: 0.95,
            sampling: DepthSampling::Bilinear,
            max_depth_jump: 0.1,
            min_confidence: 0.0,
            pnp: PnpConfig::default(),
            min_points: 12,
            good_min_inliers: 30,
            good_min_inlier_ratio: 0.5,
            motion_min_consensus: 1.0,
            landmark_fill: false,
            landmark_max_relative_depth_sigma: 0.1,
        }
    }
}

impl PriorConfig {
    /// Checks every value (errors name the field).
    pub fn validate(&self) -> Result<()> {
        if !(self.min_opacity.is_finite() && (0.0..1.0).contains(&self.min_opacity)) {
            return Err(Error::invalid(
                "prior.min_opacity",
                format!("{} is not in [0, 1)", self.min_opacity),
            ));
        }
        if !(self.max_depth_jump.is_finite() && self.max_depth_jump >= 0.0) {
            return Err(Error::invalid(
                "prior.max_depth_jump",
                format!("{} is not finite and >= 0", self.max_depth_jump),
            ));
        }
        if !(self.landmark_max_relative_depth_sigma.is_finite()
            && self.landmark_max_relative_depth_sigma > 0.0)
        {
            return Err(Error::invalid(
                "prior.landmark_max_relative_depth_sigma",
                format!(
                    "{} is not finite and > 0",
                    self.landmark_max_relative_depth_sigma
                ),
            ));
        }
        if !self.min_confidence.is_finite() {
            return Err(Error::invalid("prior.min_confidence", "not finite"));
        }
        let p = &self.pnp;
        if !(p.threshold_px.is_finite() && p.threshold_px > 0.0) {
            return Err(Error::invalid(
                "prior.pnp.threshold_px",
                format!("{} is not finite and > 0", p.threshold_px),
            ));
        }
        if !(p.confidence > 0.0 && p.confidence < 1.0) {
            return Err(Error::invalid(
                "prior.pnp.confidence",
                format!("{} is not in (0, 1)", p.confidence),
            ));
        }
        if p.max_iterations == 0 {
            return Err(Error::invalid("prior.pnp.max_iterations", "must be > 0"));
        }
        if self.min_points < PNP_MIN_POINTS {
            return Err(Error::invalid(
                "prior.min_points",
                format!(
                    "{} is below PnP's minimum {PNP_MIN_POINTS}",
                    self.min_points
                ),
            ));
        }
        if !(self.good_min_inlier_ratio.is_finite()
            && (0.0..=1.0).contains(&self.good_min_inlier_ratio))
        {
            return Err(Error::invalid(
                "prior.good_min_inlier_ratio",
                format!("{} is not in [0, 1]", self.good_min_inlier_ratio),
            ));
        }
        if !(self.motion_min_consensus.is_finite()
            && (0.0..=1.0).contains(&self.motion_min_consensus))
        {
            return Err(Error::invalid(
                "prior.motion_min_consensus",
                format!("{} is not in [0, 1]", self.motion_min_consensus),
            ));
        }
        Ok(())
    }
}

/// Number of `lifted` points that `t_cw` reprojects within `threshold_px` of their pixels in
/// frame `k` (points behind the camera count as outliers).
pub fn count_consistent(
    lifted: &LiftedPoints,
    k_b: &Intrinsics,
    t_cw: &Se3,
    threshold_px: f64,
) -> usize {
    lifted
        .points_w
        .iter()
        .zip(&lifted.pixels_b)
        .filter(|(p_w, px)| {
            k_b.project(&t_cw.transform_point(p_w))
                .is_some_and(|uv| (uv - **px).norm() <= threshold_px)
        })
        .count()
}

/// How the motion model's predicted pose fares on the measurements behind a weak PnP prior
/// ([`motion_consensus`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MotionConsensus {
    /// Lifted points the predicted pose reprojects within the PnP inlier threshold.
    pub explained: usize,
    /// The PnP pose's inliers, the count to match.
    pub pnp_inliers: usize,
    /// `explained >= motion_min_consensus * pnp_inliers`: the prediction is as consistent with
    /// the correspondences as the tracker requires, and it is preferred over the weak PnP pose.
    pub agrees: bool,
}

/// Judges the motion model's predicted pose `predicted_t_cw` on the lifted points behind a weak
/// PnP prior `pnp`: it agrees when it reprojects at least [`PriorConfig::motion_min_consensus`]
/// times as many of them within the PnP inlier threshold as the PnP pose has inliers.
///
/// Why: a PnP pose from 12-30 inliers is rated weak and the tracker preferred constant velocity
/// whenever it had one. On replays with uneven frame spacing (the KITTI stride replays: steps of
/// 1-3 frames under uniform timestamps) the predicted step is off by up to 3x; the photometric
/// refinement may move only 30% of the prior's step, so the frame kept the wrong length while the
/// weak PnP pose had the right one. Both hypotheses are judged on the same evidence, as RANSAC
/// judges its samples; with the default 1.0 the motion model wins ties, so wherever it explains
/// the measurements (a smooth drive) nothing changes.
pub fn motion_consensus(
    lifted: &LiftedPoints,
    pnp: &PnpPrior,
    k_b: &Intrinsics,
    predicted_t_cw: &Se3,
    config: &PriorConfig,
) -> MotionConsensus {
    let explained = count_consistent(lifted, k_b, predicted_t_cw, config.pnp.threshold_px);
    MotionConsensus {
        explained,
        pnp_inliers: pnp.num_inliers,
        agrees: explained as f64 >= config.motion_min_consensus * pnp.num_inliers as f64,
    }
}

/// 3D points (world, map units) for correspondences, and why the others were dropped.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LiftedPoints {
    /// World points.
    pub points_w: Vec<Vector3<f64>>,
    /// Their pixels in frame `k`.
    pub pixels_b: Vec<Vector2<f64>>,
    /// Index of each point's correspondence in the input slice.
    pub correspondence_index: Vec<usize>,
    /// Dropped: confidence below the threshold.
    pub rejected_confidence: usize,
    /// Dropped: `pixel_a` outside the render, or no `point_a` (pointmap mode).
    pub rejected_outside: usize,
    /// Dropped: a support pixel's opacity at or below the threshold (map mode).
    pub rejected_opacity: usize,
    /// Dropped: a depth discontinuity across the support (map mode).
    pub rejected_discontinuity: usize,
    /// Of the points, those that came from a track's landmark instead of the render.
    pub from_landmarks: usize,
}

impl LiftedPoints {
    fn push(&mut self, index: usize, p_w: Vector3<f64>, pixel_b: [f64; 2]) {
        self.points_w.push(p_w);
        self.pixels_b.push(Vector2::from(pixel_b));
        self.correspondence_index.push(index);
    }
}

/// Whether both pixels of a correspondence are finite and its confidence passes.
fn usable(c: &Correspondence, config: &PriorConfig) -> Result<bool> {
    if !c.pixel_a.iter().chain(&c.pixel_b).all(|v| v.is_finite()) {
        return Err(Error::invalid("correspondence pixel", "not finite"));
    }
    Ok(c.confidence >= config.min_confidence)
}

/// Map mode (module docs): lifts `correspondences` with the depth of `render`, the map rendered
/// with intrinsics `k_a` at the pose `t_wc_a` of frame `k-1`.
///
/// Errors on a render whose size is not `k_a`'s, invalid intrinsics or configuration, or a
/// non-finite pixel.
pub fn lift_from_render(
    render: &RenderOutput,
    k_a: &Intrinsics,
    t_wc_a: &Se3,
    correspondences: &[Correspondence],
    config: &PriorConfig,
) -> Result<LiftedPoints> {
    config.validate()?;
    k_a.validate()?;
    let (w, h) = (render.opacity.width(), render.opacity.height());
    if (w, h) != (k_a.width as usize, k_a.height as usize)
        || (render.depth.width(), render.depth.height()) != (w, h)
    {
        return Err(Error::size_mismatch(
            "render for the map prior (against frame k-1's intrinsics)",
            format!("{}x{}", k_a.width, k_a.height),
            format!("{w}x{h}"),
        ));
    }
    let depth = render.depth.data();
    let opacity = render.opacity.data();
    let mut out = LiftedPoints::default();
    for (i, c) in correspondences.iter().enumerate() {
        if !usable(c, config)? {
            out.rejected_confidence += 1;
            continue;
        }
        let [u, v] = c.pixel_a;
        if !(u >= 0.0 && v >= 0.0 && u <= (w - 1) as f64 && v <= (h - 1) as f64) {
            out.rejected_outside += 1;
            continue;
        }
        // The 2x2 support; `u <= w - 1` so the floor is a valid column.
        let (x0, y0) = (u.floor() as usize, v.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let support = [(x0, y0), (x1, y0), (x0, y1), (x1, y1)];
        let mut z = [0.0f64; 4];
        let mut opaque = true;
        for (zj, &(x, y)) in z.iter_mut().zip(&support) {
            let o = opacity[y * w + x];
            // NaN-safe: a NaN opacity is not opaque.
            if o.is_nan() || o <= config.min_opacity {
                opaque = false;
                break;
            }
            *zj = f64::from(depth[y * w + x]) / f64::from(o);
        }
        if !opaque {
            out.rejected_opacity += 1;
            continue;
        }
        let (zmin, zmax) = z
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(a, b), &v| (a.min(v), b.max(v)));
        if !(zmin > 0.0 && zmax / zmin - 1.0 <= config.max_depth_jump) {
            out.rejected_discontinuity += 1;
            continue;
        }
        let (fx, fy) = (u - x0 as f64, v - y0 as f64);
        let d = match config.sampling {
            DepthSampling::Bilinear => {
                (1.0 - fy) * ((1.0 - fx) * z[0] + fx * z[1]) + fy * ((1.0 - fx) * z[2] + fx * z[3])
            }
            DepthSampling::Nearest => z[usize::from(fx >= 0.5) + 2 * usize::from(fy >= 0.5)],
        };
        let p_c = k_a.unproject(&Vector2::new(u, v), d);
        out.push(i, t_wc_a.transform_point(&p_c), c.pixel_b);
    }
    Ok(out)
}

/// Map mode, second source (module docs): every usable correspondence that `lifted` does not
/// hold yet and whose track has a well-observed landmark (relative depth sigma at most
/// [`PriorConfig::landmark_max_relative_depth_sigma`]) gets that landmark's world point, when the
/// point lies in front of frame `k-1`'s camera `t_cw_a` (a landmark behind it belongs to a wrong
/// track).
/// Returns how many were added (also counted in [`LiftedPoints::from_landmarks`]).
pub fn fill_from_landmarks(
    lifted: &mut LiftedPoints,
    correspondences: &[Correspondence],
    landmarks: &Landmarks,
    t_cw_a: &Se3,
    config: &PriorConfig,
) -> Result<usize> {
    let mut have = vec![false; correspondences.len()];
    for &i in &lifted.correspondence_index {
        if let Some(h) = have.get_mut(i) {
            *h = true;
        }
    }
    let mut added = 0;
    for (i, c) in correspondences.iter().enumerate() {
        if have[i] || !usable(c, config)? {
            continue;
        }
        let Some(landmark) = c.track_id.and_then(|id| landmarks.get(id)) else {
            continue;
        };
        // `Landmarks` holds finite sigmas only.
        if landmark.relative_depth_sigma > config.landmark_max_relative_depth_sigma
            || t_cw_a.transform_point(&landmark.point_w).z <= 0.0
        {
            continue;
        }
        lifted.push(i, landmark.point_w, c.pixel_b);
        added += 1;
    }
    lifted.from_landmarks += added;
    Ok(added)
}

/// Pointmap mode (module docs): lifts the correspondences that have a `point_a`, scaled by
/// `scale` into map units and placed with frame `k-1`'s pose `t_wc_a`.
///
/// Errors on a `scale` that is not finite and positive, an invalid configuration, or a
/// non-finite pixel or point.
pub fn lift_from_pointmap(
    correspondences: &[Correspondence],
    t_wc_a: &Se3,
    scale: f64,
    config: &PriorConfig,
) -> Result<LiftedPoints> {
    config.validate()?;
    if !(scale.is_finite() && scale > 0.0) {
        return Err(Error::invalid(
            "pointmap scale",
            format!("{scale} is not finite and > 0"),
        ));
    }
    let mut out = LiftedPoints::default();
    for (i, c) in correspondences.iter().enumerate() {
        if !usable(c, config)? {
            out.rejected_confidence += 1;
            continue;
        }
        let Some(p) = c.point_a else {
            out.rejected_outside += 1;
            continue;
        };
        let p_c = Vector3::from(p) * scale;
        if !p_c.iter().all(|v| v.is_finite()) {
            return Err(Error::invalid(
                format!("correspondence {i} point_a"),
                "not finite",
            ));
        }
        out.push(i, t_wc_a.transform_point(&p_c), c.pixel_b);
    }
    Ok(out)
}

/// How far a PnP prior can be trusted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PriorQuality {
    /// Enough inliers at a high enough ratio.
    Good,
    /// A pose, but on few inliers or a low inlier ratio.
    Weak,
}

/// A PnP pose prior.
#[derive(Debug, Clone, PartialEq)]
pub struct PnpPrior {
    /// Camera-from-world pose of frame `k`, map units.
    pub t_cw: Se3,
    /// Points PnP was given.
    pub num_points: usize,
    /// Its inliers.
    pub num_inliers: usize,
    /// `num_inliers / num_points`.
    pub inlier_ratio: f64,
    /// RMS reprojection error over the inliers, pixels.
    pub rms_px: f64,
    /// Fraction of the [`COVERAGE_GRID`] cells over frame `k` holding an inlier
    /// ([`inlier_coverage`]; a diagnostic, no decision uses it).
    pub inlier_coverage: f64,
    /// The verdict (module docs).
    pub quality: PriorQuality,
}

/// RANSAC-PnP of `lifted` with frame `k`'s intrinsics `k_b` (module docs).
///
/// Errors (never a pose) on fewer than [`PriorConfig::min_points`] points and on every PnP
/// failure (degenerate or collinear points, too few inliers).
pub fn estimate_prior(
    lifted: &LiftedPoints,
    k_b: &Intrinsics,
    config: &PriorConfig,
) -> Result<PnpPrior> {
    config.validate()?;
    let n = lifted.points_w.len();
    if n < config.min_points {
        return Err(Error::degenerate(
            "pnp prior",
            format!(
                "{n} lifted points, at least {} needed (dropped: {} low confidence, {} outside, \
                 {} low opacity, {} at a depth discontinuity)",
                config.min_points,
                lifted.rejected_confidence,
                lifted.rejected_outside,
                lifted.rejected_opacity,
                lifted.rejected_discontinuity
            ),
        ));
    }
    let sol = solve_pnp_ransac(&lifted.points_w, &lifted.pixels_b, k_b, &config.pnp)?;
    let inlier_ratio = sol.num_inliers as f64 / n as f64;
    let quality = if sol.num_inliers >= config.good_min_inliers
        && inlier_ratio >= config.good_min_inlier_ratio
    {
        PriorQuality::Good
    } else {
        PriorQuality::Weak
    };
    Ok(PnpPrior {
        t_cw: sol.t_cw,
        num_points: n,
        num_inliers: sol.num_inliers,
        inlier_ratio,
        rms_px: sol.rms_px,
        inlier_coverage: inlier_coverage(
            &lifted.pixels_b,
            &sol.inliers,
            k_b.width,
            k_b.height,
            COVERAGE_GRID,
        ),
        quality,
    })
}

#[cfg(test)]
mod tests;
