//! Insertion of new Gaussians: confident points the map does not yet explain, subsampled by the
//! depth-adaptive voxel hierarchy, placed with the pose of the camera they are expressed in, and
//! admitted through the budget gate after coarsening the map if needed (paper sec. III-D, the
//! sparse hierarchical subsampling of new points).
//!
//! # Which pose places the points (a reference bug, fixed by construction)
//! The reference places DUSt3R's points with the *current* keyframe's pose although they are in
//! the pair's *reference* camera, which is the previous frame about half the time (an offset of one
//! inter-frame motion). Here [`FramePoints`] names the frame its points are expressed in and the
//! caller never hands over a pose for them: [`insert_points`] looks the pose up by that id in a
//! [`PoseLookup`] (the mapper's keyframe store), and refuses a [`MapView`] rendered at another
//! frame or at a pose other than the looked-up one. There is no parameter through which a wrong
//! pose could enter.
//!
//! # Policy, in order
//! 1. Keep points that are finite, confident (`confidence >= min_confidence`) and at a depth in
//!    `(near plane, max_depth]` (map units; farther points are left to the sky model).
//! 2. Skip points the map already explains: projected into the view, the rendered opacity is at
//!    least `explained_opacity` and the rendered depth (`sum z alpha T / opacity`) agrees within
//!    `depth_tolerance` (relative). Low opacity or a depth disagreement means "insert".
//! 3. Transform to world with the looked-up `T_cw^-1` and subsample with the
//!    [`VoxelHierarchy`]: cells of `cell_pixels` pixels' footprint at the point's depth (`cell =
//!    cell_pixels / fx x depth`, so near geometry stays dense and far geometry sparse), one
//!    Gaussian per occupied cell, at the finest level offset whose batch fits the free room of
//!    the budget or, when the map is (nearly) full, `max_batch_fraction` of the budget.
//! 4. Initial scale ([`InitialScale`]), identity rotation, opacity `initial_opacity` (0.5, the
//!    reference's), the cell's mean colour.
//! 5. Coarsen the map until the batch fits ([`coarsen_to_fit`]), then insert through
//!    [`BudgetGate::insert`]: the map never exceeds the budget.
//!
//! Points must already be in map units: the scale fit (triangulation with map-scale poses, or a
//! per-keyframe fit of pointmap depth to rendered depth) is the caller's job.
//!
//! # Initial scale: half the cell by default
//! The reference rule, `sigma = 0.1 x RMS distance to the 3 nearest neighbours`
//! ([`InitialScale::ReferenceKnn`], exact k-d tree kNN over the batch), gives Gaussians a tenth
//! of their spacing: the first render after an insertion is a field of dots that the 150 mapping
//! iterations must grow by ~10x at a log-scale learning rate of 0.006 per step. With voxel
//! subsampling the spacing *is* the cell, so [`InitialScale::HalfCell`] (`sigma = cell / 2`)
//! covers the surface without holes from the start, and grows with the level offset when the
//! budget forces coarser cells. The test `half_cell_covers_better_than_the_reference_rule`
//! measures the difference: unoptimised non-sky PSNR 21.6 dB (half cell) against 12.3 dB
//! (reference rule) on two keyframes of the synthetic street at 160 x 96.

use std::collections::{BTreeMap, HashMap};
use std::ops::Range;

use nalgebra::{Vector2, Vector3};

use super::knn::mean_sq_knn_distance;
use crate::error::{Error, Result};
use crate::gaussians::coarsen::{CoarsenConfig, CoarsenInputs, CoarsenReport, coarsen_to_fit};
use crate::gaussians::map::MAX_ABS_LOG_SCALE;
use crate::gaussians::voxel::{VoxelConfig, VoxelHierarchy, VoxelPoint};
use crate::gaussians::{BudgetGate, Gaussian, GaussianMap, SceneScale};
use crate::geometry::Se3;
use crate::render::{Camera, RenderOutput};

/// Where the mapper's current poses come from: the camera-from-world pose of a frame by id.
pub trait PoseLookup {
    /// `T_cw` of frame `frame_id`, `None` when the frame is unknown.
    fn t_cw(&self, frame_id: u64) -> Option<Se3>;
}

impl<F: Fn(u64) -> Option<Se3>> PoseLookup for F {
    fn t_cw(&self, frame_id: u64) -> Option<Se3> {
        self(frame_id)
    }
}

impl PoseLookup for BTreeMap<u64, Se3> {
    fn t_cw(&self, frame_id: u64) -> Option<Se3> {
        self.get(&frame_id).copied()
    }
}

impl PoseLookup for HashMap<u64, Se3> {
    fn t_cw(&self, frame_id: u64) -> Option<Se3> {
        self.get(&frame_id).copied()
    }
}

/// Candidate points expressed in the camera of frame `frame_id` (OpenCV axes, map units).
#[derive(Debug, Clone, Copy)]
pub struct FramePoints<'a> {
    /// The frame whose camera the points are in: for a pair pointmap, its *reference* view.
    pub frame_id: u64,
    /// Points in that camera's frame.
    pub points_c: &'a [[f32; 3]],
    /// Linear RGB per point.
    pub colors: &'a [[f32; 3]],
    /// Confidence per point, in [0, 1].
    pub confidences: &'a [f32],
}

/// The map rendered at frame `frame_id` from `camera`.
#[derive(Debug, Clone, Copy)]
pub struct MapView<'a> {
    frame_id: u64,
    camera: Camera,
    render: &'a RenderOutput,
}

impl<'a> MapView<'a> {
    /// Wraps a render of the map at frame `frame_id` from `camera`.
    ///
    /// # Errors
    /// [`Error::SizeMismatch`] when the render's size differs from the camera's.
    pub fn new(frame_id: u64, camera: Camera, render: &'a RenderOutput) -> Result<Self> {
        camera.validate()?;
        let want = (camera.width(), camera.height());
        for (what, img) in [
            ("map view colour", &render.color),
            ("map view depth", &render.depth),
            ("map view opacity", &render.opacity),
        ] {
            if (img.width(), img.height()) != want {
                return Err(Error::size_mismatch(
                    what,
                    format!("{}x{}", want.0, want.1),
                    format!("{}x{}", img.width(), img.height()),
                ));
            }
        }
        Ok(Self {
            frame_id,
            camera,
            render,
        })
    }

    /// The frame rendered.
    #[allow(dead_code, reason = "only the unit tests use it")]
    pub fn frame_id(&self) -> u64 {
        self.frame_id
    }

    /// The camera rendered from.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// The render.
    pub fn render(&self) -> &RenderOutput {
        self.render
    }

    /// Rendered opacity and expected depth (`sum z alpha T / opacity`, `None` where the opacity
    /// is below 1e-6) at the pixel nearest `uv`, `None` outside the image.
    pub fn sample(&self, uv: &Vector2<f64>) -> Option<(f32, Option<f32>)> {
        let (x, y) = (uv.x.round(), uv.y.round());
        let (w, h) = (self.camera.width() as f64, self.camera.height() as f64);
        if !(x >= 0.0 && y >= 0.0 && x < w && y < h) {
            return None;
        }
        let i = y as usize * self.camera.width() + x as usize;
        let o = *self.render.opacity.data().get(i)?;
        let d = *self.render.depth.data().get(i)?;
        Some((o, (o > 1e-6).then(|| d / o)))
    }
}

/// The median expected depth over pixels of rendered opacity `>= 0.5`, `None` when there are
/// none: the "median depth" of the keyframe policy and the sky model.
pub fn median_rendered_depth(render: &RenderOutput) -> Option<f32> {
    let mut d: Vec<f32> = render
        .opacity
        .data()
        .iter()
        .zip(render.depth.data())
        .filter(|(o, _)| **o >= 0.5)
        .map(|(o, d)| d / o)
        .filter(|d| d.is_finite() && *d > 0.0)
        .collect();
    if d.is_empty() {
        return None;
    }
    let mid = d.len() / 2;
    let (_, m, _) = d.select_nth_unstable_by(mid, f32::total_cmp);
    Some(*m)
}

/// How new Gaussians get their initial size (module docs explain the default).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum InitialScale {
    /// `sigma = cell side / 2`.
    HalfCell,
    /// The reference rule: `sigma = factor x RMS distance to the 3 nearest new points`
    /// (factor 0.1 in the reference); a lone point falls back to half its cell.
    #[allow(dead_code, reason = "only the unit tests use it")]
    ReferenceKnn {
        /// The factor (0.1).
        factor: f32,
    },
}

/// Insertion parameters; lengths are fractions of the map's reference depth or pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InsertionConfig {
    /// Points below this confidence are never inserted.
    pub min_confidence: f32,
    /// A pixel is explained when its rendered opacity is at least this ...
    pub explained_opacity: f32,
    /// ... and its rendered depth agrees with the point's within this relative tolerance.
    pub depth_tolerance: f32,
    /// Voxel footprint in pixels at the point's depth.
    pub cell_pixels: f32,
    /// Side of the finest voxel as a fraction of `SceneScale::reference_depth`.
    pub finest_cell_fraction: f32,
    /// Coarsest voxel level.
    pub max_level: u8,
    /// Points deeper than this many reference depths are left to the sky model.
    pub max_depth_factor: f32,
    /// One insertion may claim at most this fraction of the budget's Gaussians (0, 1].
    pub max_batch_fraction: f32,
    /// Initial size rule.
    pub initial_scale: InitialScale,
    /// Initial opacity (0.5, the reference's).
    pub initial_opacity: f32,
    /// How the map is coarsened when the batch does not fit.
    pub coarsen: CoarsenConfig,
}

impl Default for InsertionConfig {
    /// Confidence >= 0.5; explained at opacity >= 0.5 (a fresh insertion, opacity 0.5 per
    /// half-cell Gaussian, renders about 0.55 midway between its Gaussians) with depth within 10 %; 6-pixel cells
    /// (about the reference's density: 1/64 of two images, one point per 32 pixels); finest cell
    /// 1e-3 reference depths; up to 100 reference depths; a batch of at most a quarter of the
    /// budget once it is full; half-cell scale; opacity 0.5.
    fn default() -> Self {
        Self {
            min_confidence: 0.5,
            explained_opacity: 0.5,
            depth_tolerance: 0.1,
            cell_pixels: 6.0,
            finest_cell_fraction: 1e-3,
            max_level: 24,
            max_depth_factor: 100.0,
            max_batch_fraction: 0.25,
            initial_scale: InitialScale::HalfCell,
            initial_opacity: 0.5,
            coarsen: CoarsenConfig::default(),
        }
    }
}

impl InsertionConfig {
    /// Checks every field; each error names it.
    pub fn validate(&self) -> Result<()> {
        let unit = |name: &str, v: f32| {
            if v.is_finite() && (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                Err(Error::invalid(
                    format!("insertion.{name}"),
                    format!("must be in [0, 1], got {v}"),
                ))
            }
        };
        unit("min_confidence", self.min_confidence)?;
        unit("explained_opacity", self.explained_opacity)?;
        for (name, v) in [
            ("depth_tolerance", self.depth_tolerance),
            ("cell_pixels", self.cell_pixels),
            ("finest_cell_fraction", self.finest_cell_fraction),
            ("max_depth_factor", self.max_depth_factor),
            ("max_batch_fraction", self.max_batch_fraction),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::invalid(
                    format!("insertion.{name}"),
                    format!("must be finite and > 0, got {v}"),
                ));
            }
        }
        if self.max_batch_fraction > 1.0 {
            return Err(Error::invalid(
                "insertion.max_batch_fraction",
                format!("must be <= 1, got {}", self.max_batch_fraction),
            ));
        }
        if !(self.initial_opacity > 0.0 && self.initial_opacity < 1.0) {
            return Err(Error::invalid(
                "insertion.initial_opacity",
                format!("must be in (0, 1), got {}", self.initial_opacity),
            ));
        }
        if let InitialScale::ReferenceKnn { factor } = self.initial_scale
            && !(factor.is_finite() && factor > 0.0)
        {
            return Err(Error::invalid(
                "insertion.initial_scale.factor",
                format!("must be finite and > 0, got {factor}"),
            ));
        }
        Ok(())
    }
}

/// What one insertion did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct InsertionReport {
    /// Points offered.
    pub candidates: usize,
    /// Dropped for a non-finite coordinate, colour or confidence.
    pub invalid: usize,
    /// Dropped for low confidence.
    pub low_confidence: usize,
    /// Dropped for a depth outside `(near, max_depth]`.
    pub out_of_range: usize,
    /// Skipped because the map already explains their pixel.
    pub explained: usize,
    /// Occupied voxels at the finest level (an unlimited insertion's count).
    pub cells_at_finest: usize,
    /// Level offset the budget imposed.
    pub level_offset: u8,
    /// Map indices of the new Gaussians.
    pub inserted: Range<usize>,
    /// The coarsening that made room (apply `keep` to the optimiser state before `append`).
    pub coarsen: CoarsenReport,
}

/// Everything [`insert_points`] needs besides the points and the view.
#[derive(Debug, Clone, Copy)]
pub struct InsertionContext<'a, P: PoseLookup> {
    /// The mapper's current poses, by frame id.
    pub poses: &'a P,
    /// The map's units.
    pub scale: &'a SceneScale,
    /// The budget.
    pub gate: &'a BudgetGate,
    /// What coarsening measures usefulness against.
    pub coarsen_inputs: CoarsenInputs<'a>,
    /// Tag of the new Gaussians (`GaussianMap::created_by_keyframe`).
    pub keyframe: u32,
}

/// Inserts `points` into `map` (module docs).
///
/// # Errors
/// [`Error::InvalidInput`] for an invalid config, a frame without a pose, a view of another
/// frame or of a pose other than the frame's current one; [`Error::SizeMismatch`] for point
/// arrays of different lengths; errors of coarsening and of [`BudgetGate::insert`]. The map is
/// unchanged when an error is returned before coarsening.
pub fn insert_points<P: PoseLookup>(
    map: &mut GaussianMap,
    points: &FramePoints<'_>,
    view: &MapView<'_>,
    ctx: &InsertionContext<'_, P>,
    config: &InsertionConfig,
) -> Result<InsertionReport> {
    config.validate()?;
    let t_cw = checked_pose(points.frame_id, view, ctx.poses)?;
    for (what, len) in [
        ("insertion colours (vs points)", points.colors.len()),
        (
            "insertion confidences (vs points)",
            points.confidences.len(),
        ),
    ] {
        if len != points.points_c.len() {
            return Err(Error::size_mismatch(what, points.points_c.len(), len));
        }
    }
    let mut report = InsertionReport {
        candidates: points.points_c.len(),
        ..InsertionReport::default()
    };
    let t_wc = t_cw.inverse();
    let near = ctx.scale.near_plane();
    let max_depth = config.max_depth_factor * ctx.scale.reference_depth();
    let k = &view.camera.intrinsics;
    let mut voxel_points = Vec::with_capacity(points.points_c.len());
    for ((p, c), &conf) in points
        .points_c
        .iter()
        .zip(points.colors)
        .zip(points.confidences)
    {
        if !(p.iter().chain(c).all(|v| v.is_finite()) && conf.is_finite()) {
            report.invalid += 1;
            continue;
        }
        if conf < config.min_confidence {
            report.low_confidence += 1;
            continue;
        }
        let z = p[2];
        if !(z > near && z <= max_depth) {
            report.out_of_range += 1;
            continue;
        }
        let pc = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(z));
        if let Some(uv) = k.project(&pc)
            && let Some((opacity, Some(depth))) = view.sample(&uv)
            && opacity >= config.explained_opacity
            && (depth - z).abs() <= config.depth_tolerance * z
        {
            report.explained += 1;
            continue;
        }
        let pw = t_wc.transform_point(&pc);
        voxel_points.push(VoxelPoint {
            position_w: [pw.x as f32, pw.y as f32, pw.z as f32],
            color: *c,
            weight: conf.max(f32::MIN_POSITIVE),
            depth: z,
        });
    }
    let hierarchy = VoxelHierarchy::new(VoxelConfig {
        finest_cell: config.finest_cell_fraction * ctx.scale.reference_depth(),
        cell_per_depth: config.cell_pixels / k.fx.min(k.fy) as f32,
        max_level: config.max_level,
    })?;
    // The finest level that fits the free room, or, once the map is full, a level whose batch
    // is at most `max_batch_fraction` of the budget (the map is coarsened to make room for it).
    let limit = ctx.gate.max_gaussians();
    let share = (f64::from(config.max_batch_fraction) * limit as f64)
        .floor()
        .min(usize::MAX as f64) as usize;
    let max_batch = ctx.gate.headroom(map).max(share).min(limit);
    let sub = hierarchy.subsample(&voxel_points, max_batch);
    report.cells_at_finest = sub.cells_at_finest;
    report.level_offset = sub.level_offset;
    let sigmas: Vec<f32> = match config.initial_scale {
        InitialScale::HalfCell => sub.cells.iter().map(|c| 0.5 * c.side).collect(),
        InitialScale::ReferenceKnn { factor } => {
            let centres: Vec<[f32; 3]> = sub.cells.iter().map(|c| c.position_w).collect();
            mean_sq_knn_distance(&centres, 3)
                .iter()
                .zip(&sub.cells)
                .map(|(d2, c)| match d2 {
                    // The reference floors the squared distance at 1e-7 (simple-knn).
                    Some(d2) => factor * d2.max(1e-7).sqrt(),
                    None => 0.5 * c.side,
                })
                .collect()
        }
    };
    let opacity_logit = (config.initial_opacity / (1.0 - config.initial_opacity)).ln();
    let gaussians: Vec<Gaussian> = sub
        .cells
        .iter()
        .zip(&sigmas)
        .map(|(c, &s)| {
            let ls = s.ln().clamp(-MAX_ABS_LOG_SCALE, MAX_ABS_LOG_SCALE);
            Gaussian {
                mean: c.position_w,
                rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
                log_scale: [ls; 3],
                opacity_logit,
                color: c.color,
            }
        })
        .collect();
    report.coarsen = coarsen_to_fit(
        map,
        ctx.gate,
        gaussians.len(),
        &ctx.coarsen_inputs,
        &config.coarsen,
    )?;
    report.inserted = ctx.gate.insert(map, &gaussians, ctx.keyframe)?;
    tracing::debug!(
        candidates = report.candidates,
        explained = report.explained,
        low_confidence = report.low_confidence,
        cells_at_finest = report.cells_at_finest,
        level_offset = report.level_offset,
        inserted = report.inserted.len(),
        coarsened = report.coarsen.removed,
        map = map.len(),
        "inserted Gaussians"
    );
    Ok(report)
}

/// The pose of `frame_id` from `poses`, after checking that `view` shows that frame at that
/// pose. The only way a pose reaches [`insert_points`].
fn checked_pose<P: PoseLookup>(frame_id: u64, view: &MapView<'_>, poses: &P) -> Result<Se3> {
    let Some(t_cw) = poses.t_cw(frame_id) else {
        return Err(Error::invalid(
            "insertion points frame_id",
            format!("frame {frame_id} has no pose"),
        ));
    };
    if view.frame_id != frame_id {
        return Err(Error::invalid(
            "insertion map view",
            format!(
                "rendered at frame {} but the points are in frame {frame_id}'s camera",
                view.frame_id
            ),
        ));
    }
    let v = &view.camera.t_cw;
    let dt = (v.translation - t_cw.translation).norm();
    let dr = (v.rotation * t_cw.rotation.inverse()).angle();
    let tol = 1e-9 * (1.0 + t_cw.translation.norm());
    if dt > tol || dr > 1e-9 {
        return Err(Error::invalid(
            "insertion map view",
            format!(
                "rendered at a pose {dt:.3e} units / {dr:.3e} rad from frame {frame_id}'s current pose (stale render?)"
            ),
        ));
    }
    Ok(t_cw)
}

#[cfg(test)]
mod tests;
