//! The PnP pose prior of a frame `k`: 3D points for the correspondences `(pixel_a in k-1,
//! pixel_b in k)` of a pointmap source, then RANSAC-PnP on `pixel_b` with frame `k`'s intrinsics.
//!
//! Two ways to get the 3D points (issue 5, "scale belongs to the map"):
//! - **map** ([`lift_from_render`], the default): the map rendered at frame `k-1`'s pose gives
//!   the depth `z = depth / opacity` at `pixel_a` (the rasterizer's depth is `sum z alpha T`,
//!   unnormalised), used only where the opacity exceeds [`PriorConfig::min_opacity`] (0.95) on
//!   every pixel of the sample's support and the support has no depth discontinuity; the pixel is
//!   back-projected with `k-1`'s intrinsics and `T_wc(k-1)`. The points are in map units, so the
//!   pose is too: no per-pair scale reaches the trajectory (the follow-up paper S3PO-GS does the
//!   same).
//! - **pointmap** ([`lift_from_pointmap`], the paper): the source's `point_a` (arbitrary scale)
//!   times a caller-supplied scale (the mapping issue's scale mapper), placed with `T_wc(k-1)`.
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
use crate::pointmap::Correspondence;
use crate::render::RenderOutput;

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
    /// Rendered opacity every support pixel must exceed (0.95, the issue's).
    pub min_opacity: f32,
    /// Depth sampling (bilinear).
    pub sampling: DepthSampling,
    /// Largest relative depth spread `max z / min z - 1` over a sample's support (0.1).
    pub max_depth_jump: f64,
    /// Correspondences below this confidence are not used (0: all).
    pub min_confidence: f32,
    /// RANSAC-PnP settings (threshold in pixels of frame `k`).
    pub pnp: PnpConfig,
    /// Fewest lifted points PnP is attempted with (12; at least [`PNP_MIN_POINTS`]).
    pub min_points: usize,
    /// Fewest inliers of a [`PriorQuality::Good`] prior (30).
    pub good_min_inliers: usize,
    /// Lowest inlier ratio of a [`PriorQuality::Good`] prior (0.5).
    pub good_min_inlier_ratio: f64,
    /// A weak PnP prior overrules the motion model when the model's predicted pose explains
    /// fewer lifted points (within the PnP inlier threshold) than this fraction of the PnP
    /// inliers' count (1.0: the better-supported hypothesis wins, the motion model on ties; 0:
    /// the motion model always wins, the behaviour before). See [`motion_consensus`].
    pub motion_min_consensus: f64,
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
        quality,
    })
}

#[cfg(test)]
mod tests {
    use nalgebra::{Vector2, Vector3};

    use super::*;
    use crate::gaussians::{Gaussian, GaussianMap};
    use crate::geometry::So3;
    use crate::render::cpu::CpuRasterizer;
    use crate::render::{Camera, Rasterizer, RenderOptions};

    const W: u32 = 96;
    const H: u32 = 64;
    /// Wall plane `z = WALL_Z` and a box face `z = BOX_Z` over `|x|, |y| <= BOX_HALF` (frame-a
    /// camera coordinates, which are also the world's up to `t_wc_a`).
    const WALL_Z: f64 = 8.0;
    const BOX_Z: f64 = 5.0;
    const BOX_HALF: f64 = 1.0;

    fn k() -> Intrinsics {
        Intrinsics::new(80.0, 80.0, 47.5, 31.5, W, H).expect("intrinsics")
    }

    fn t_wc_a() -> Se3 {
        Se3::new(
            So3::exp(&Vector3::new(0.05, -0.1, 0.02)),
            Vector3::new(1.0, -0.5, 2.0),
        )
    }

    /// Frame b: 0.4 forward, 0.2 right, 2 degrees of yaw from frame a.
    fn t_cw_b() -> Se3 {
        let t_ba = Se3::new(
            So3::exp(&Vector3::new(0.0, 2f64.to_radians(), 0.0)),
            Vector3::new(-0.2, 0.0, -0.4),
        );
        t_ba * t_wc_a().inverse()
    }

    /// The true first surface along frame a's ray through `uv` (camera-a point).
    fn surface_a(uv: &Vector2<f64>) -> Vector3<f64> {
        let k = k();
        let ray = k.unproject(uv, 1.0);
        let on_box = ray * BOX_Z;
        if on_box.x.abs() <= BOX_HALF && on_box.y.abs() <= BOX_HALF {
            on_box
        } else {
            ray * WALL_Z
        }
    }

    /// Flat isotropic Gaussians on a grid over a rectangle of the plane `z` (camera a).
    fn plane(map: &mut GaussianMap, z: f64, half_x: f64, half_y: f64, spacing: f64) {
        let t = t_wc_a();
        let nx = (2.0 * half_x / spacing) as i64;
        let ny = (2.0 * half_y / spacing) as i64;
        let ls = (0.7 * spacing).ln() as f32;
        for j in 0..=ny {
            for i in 0..=nx {
                let p = Vector3::new(
                    -half_x + i as f64 * spacing,
                    -half_y + j as f64 * spacing,
                    z,
                );
                let p_w = t.transform_point(&p);
                map.push(
                    Gaussian {
                        mean: [p_w.x as f32, p_w.y as f32, p_w.z as f32],
                        rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
                        log_scale: [ls; 3],
                        opacity_logit: 3.0,
                        color: [0.5; 3],
                    },
                    0,
                )
                .expect("push");
            }
        }
    }

    /// The wall (wider than the view) and the box in front of it.
    fn known_map() -> GaussianMap {
        let mut map = GaussianMap::new();
        plane(&mut map, BOX_Z, BOX_HALF, BOX_HALF, 0.04);
        plane(&mut map, WALL_Z, 6.0, 4.0, 0.08);
        map
    }

    fn render_a(map: &GaussianMap) -> RenderOutput {
        CpuRasterizer::new()
            .render(
                map,
                &Camera::new(t_wc_a().inverse(), k()),
                &RenderOptions::default(),
            )
            .expect("render")
    }

    /// Correspondences on a sub-pixel grid of frame a (inside a 4-pixel border), with their true
    /// world points; pixel_b is the exact projection into frame b.
    fn scripted() -> (Vec<Correspondence>, Vec<Vector3<f64>>) {
        let (k, t_wc, t_cw_b) = (k(), t_wc_a(), t_cw_b());
        let mut corr = Vec::new();
        let mut truth = Vec::new();
        for j in 0..14 {
            for i in 0..22 {
                let uv = Vector2::new(4.3 + 4.0 * i as f64, 4.6 + 4.0 * j as f64);
                let p_a = surface_a(&uv);
                let p_w = t_wc.transform_point(&p_a);
                let Some(px_b) = k.project(&t_cw_b.transform_point(&p_w)) else {
                    continue;
                };
                corr.push(Correspondence {
                    pixel_a: [uv.x, uv.y],
                    pixel_b: [px_b.x, px_b.y],
                    point_a: Some([p_a.x, p_a.y, p_a.z]),
                    confidence: 1.0,
                    track_id: None,
                });
                truth.push(p_w);
            }
        }
        (corr, truth)
    }

    fn pose_errors(t: &Se3, truth: &Se3) -> (f64, f64) {
        let d = *t * truth.inverse();
        (
            (t.inverse().translation - truth.inverse().translation).norm(),
            d.rotation.angle().to_degrees(),
        )
    }

    #[test]
    fn map_mode_lifts_the_rendered_depth_and_recovers_the_pose() {
        let map = known_map();
        let render = render_a(&map);
        let (corr, truth) = scripted();
        for sampling in [DepthSampling::Bilinear, DepthSampling::Nearest] {
            let config = PriorConfig {
                sampling,
                ..PriorConfig::default()
            };
            let lifted = lift_from_render(&render, &k(), &t_wc_a(), &corr, &config).expect("lift");
            // The box's outline crosses the grid: some samples straddle it and must be dropped.
            assert!(lifted.rejected_discontinuity > 0, "{lifted:?}");
            assert!(lifted.points_w.len() > corr.len() / 2);
            let mut rel: Vec<f64> = lifted
                .points_w
                .iter()
                .zip(&lifted.correspondence_index)
                .map(|(p, &i)| {
                    let d = truth[i] - t_wc_a().translation;
                    (p - truth[i]).norm() / d.norm()
                })
                .collect();
            rel.sort_by(f64::total_cmp);
            let (median, max) = (rel[rel.len() / 2], rel[rel.len() - 1]);
            eprintln!(
                "{sampling:?}: {} of {} lifted ({} discontinuity, {} opacity); depth error median \
                 {:.4}%, max {:.3}%",
                lifted.points_w.len(),
                corr.len(),
                lifted.rejected_discontinuity,
                lifted.rejected_opacity,
                100.0 * median,
                100.0 * max
            );
            // No accepted point lies between the two surfaces (3 m apart at 5-8 m).
            assert!(max < 0.02, "max relative error {max}");
            assert!(median < 0.002, "median relative error {median}");
            let prior = estimate_prior(&lifted, &k(), &config).expect("prior");
            let (et, er) = pose_errors(&prior.t_cw, &t_cw_b());
            eprintln!(
                "  pose error {et:.5} m / {er:.4} deg, {} inliers of {}, rms {:.3} px",
                prior.num_inliers, prior.num_points, prior.rms_px
            );
            assert_eq!(prior.quality, PriorQuality::Good);
            assert!(et < 0.01 && er < 0.05, "{et} m, {er} deg");
        }
    }

    #[test]
    fn the_motion_model_agrees_only_when_it_explains_as_many_points_as_pnp() {
        // Exact lifted points: the true pose explains all of them.
        let (corr, truth) = scripted();
        let lifted = LiftedPoints {
            points_w: truth.clone(),
            pixels_b: corr.iter().map(|c| Vector2::from(c.pixel_b)).collect(),
            correspondence_index: (0..corr.len()).collect(),
            ..LiftedPoints::default()
        };
        let config = PriorConfig::default();
        let pnp = estimate_prior(&lifted, &k(), &config).expect("prior");
        assert_eq!(pnp.num_inliers, lifted.points_w.len());
        let c_b = centre_of(&t_cw_b());
        let c_a = t_wc_a().translation;
        // A prediction with the right pose, and ones whose step from a is 1.5x / 0.5x the true
        // one (a stride replay's constant-velocity error), same rotation.
        let with_step = |f: f64| {
            let c = c_a + f * (c_b - c_a);
            let r = t_cw_b().rotation;
            Se3::new(r, -(r.act(&c)))
        };
        let exact = motion_consensus(&lifted, &pnp, &k(), &with_step(1.0), &config);
        assert!(exact.agrees, "{exact:?}");
        assert_eq!(exact.explained, lifted.points_w.len());
        for f in [1.5, 0.5] {
            let off = motion_consensus(&lifted, &pnp, &k(), &with_step(f), &config);
            assert!(!off.agrees, "step x{f}: {off:?}");
            // Far points barely move with the step length: a wrong step still explains many of
            // them (233 of 308 at x1.5 here), which is why the default ratio is 1, not a half.
            assert!(off.explained < off.pnp_inliers, "step x{f}: {off:?}");
            // With the ratio at 0 the motion model always wins (the behaviour before).
            let lenient = PriorConfig {
                motion_min_consensus: 0.0,
                ..config
            };
            assert!(motion_consensus(&lifted, &pnp, &k(), &with_step(f), &lenient).agrees);
        }
        // A point behind the predicted camera is not explained.
        assert_eq!(
            count_consistent(&lifted, &k(), &with_step(40.0), config.pnp.threshold_px),
            0
        );
        let bad = PriorConfig {
            motion_min_consensus: 1.5,
            ..config
        };
        assert!(bad.validate().is_err());
    }

    fn centre_of(t_cw: &Se3) -> Vector3<f64> {
        -(t_cw.rotation.inverse().act(&t_cw.translation))
    }

    #[test]
    fn map_mode_drops_pixels_the_map_does_not_cover() {
        // Only the box: every wall sample is transparent.
        let mut map = GaussianMap::new();
        plane(&mut map, BOX_Z, BOX_HALF, BOX_HALF, 0.04);
        let render = render_a(&map);
        let (corr, _) = scripted();
        let config = PriorConfig::default();
        let lifted = lift_from_render(&render, &k(), &t_wc_a(), &corr, &config).expect("lift");
        assert!(lifted.rejected_opacity > corr.len() / 2);
        for p in &lifted.points_w {
            let p_a = t_wc_a().inverse().transform_point(p);
            assert!((p_a.z - BOX_Z).abs() < 0.05, "{p_a:?}");
        }
        // An empty map: nothing lifts, and the prior is an error, not a pose.
        let render = render_a(&GaussianMap::new());
        let lifted = lift_from_render(&render, &k(), &t_wc_a(), &corr, &config).expect("lift");
        assert!(lifted.points_w.is_empty());
        assert_eq!(lifted.rejected_opacity, corr.len());
        assert!(matches!(
            estimate_prior(&lifted, &k(), &config),
            Err(Error::Degenerate { .. })
        ));
    }

    #[test]
    fn pointmap_mode_uses_the_supplied_scale() {
        let (mut corr, _) = scripted();
        // The source's points at an arbitrary scale: a third of the truth.
        for c in &mut corr {
            if let Some(p) = &mut c.point_a {
                *p = p.map(|v| v / 3.0);
            }
        }
        corr[0].point_a = None;
        let config = PriorConfig::default();
        let lifted = lift_from_pointmap(&corr, &t_wc_a(), 3.0, &config).expect("lift");
        assert_eq!(lifted.points_w.len(), corr.len() - 1);
        assert_eq!(lifted.rejected_outside, 1);
        let prior = estimate_prior(&lifted, &k(), &config).expect("prior");
        let (et, er) = pose_errors(&prior.t_cw, &t_cw_b());
        assert!(et < 1e-6 && er < 1e-6, "{et} m, {er} deg");
        // The wrong scale gives another pose: the scale is not silently ignored.
        let lifted = lift_from_pointmap(&corr, &t_wc_a(), 1.0, &config).expect("lift");
        let prior = estimate_prior(&lifted, &k(), &config).expect("prior");
        assert!(pose_errors(&prior.t_cw, &t_cw_b()).0 > 0.1);
        assert!(lift_from_pointmap(&corr, &t_wc_a(), 0.0, &config).is_err());
        assert!(lift_from_pointmap(&corr, &t_wc_a(), f64::NAN, &config).is_err());
    }

    #[test]
    fn too_few_points_outliers_and_bad_input() {
        let (corr, _) = scripted();
        let config = PriorConfig::default();
        // Fewer than min_points: an error.
        let few = lift_from_pointmap(&corr[..config.min_points - 1], &t_wc_a(), 1.0, &config)
            .expect("lift");
        assert!(matches!(
            estimate_prior(&few, &k(), &config),
            Err(Error::Degenerate { .. })
        ));
        // 70 % outliers: still the pose (to a few mm: some scrambled pixels land within the
        // threshold by chance), but a weak verdict.
        let mut noisy = corr.clone();
        for (i, c) in noisy.iter_mut().enumerate() {
            if i % 10 < 7 {
                c.pixel_b = [(i * 37 % 96) as f64, (i * 53 % 64) as f64];
            }
        }
        let lifted = lift_from_pointmap(&noisy, &t_wc_a(), 1.0, &config).expect("lift");
        let prior = estimate_prior(&lifted, &k(), &config).expect("prior");
        assert_eq!(prior.quality, PriorQuality::Weak);
        assert!(prior.inlier_ratio < 0.5);
        let (et, er) = pose_errors(&prior.t_cw, &t_cw_b());
        assert!(et < 0.02 && er < 0.1, "{et} m, {er} deg");
        // Non-finite pixels, low confidence, a wrong render size, bad settings.
        let mut bad = corr.clone();
        bad[3].pixel_b[0] = f64::NAN;
        assert!(lift_from_pointmap(&bad, &t_wc_a(), 1.0, &config).is_err());
        let mut low = corr.clone();
        low[0].confidence = 0.1;
        let cfg = PriorConfig {
            min_confidence: 0.5,
            ..config
        };
        let lifted = lift_from_pointmap(&low, &t_wc_a(), 1.0, &cfg).expect("lift");
        assert_eq!(lifted.rejected_confidence, 1);
        let small = RenderOutput::new(10, 10).expect("render");
        assert!(matches!(
            lift_from_render(&small, &k(), &t_wc_a(), &corr, &config),
            Err(Error::SizeMismatch { .. })
        ));
        for cfg in [
            PriorConfig {
                min_opacity: 1.0,
                ..config
            },
            PriorConfig {
                max_depth_jump: -0.1,
                ..config
            },
            PriorConfig {
                min_points: 3,
                ..config
            },
        ] {
            assert!(cfg.validate().is_err());
        }
    }
}
