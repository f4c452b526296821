//! Step 3 of the mapper (parent module docs): a new keyframe's geometry in map scale. The
//! window's persistent tracks are triangulated with the window's poses (plus the depth fill),
//! a dense source's points are scaled to the map per keyframe, and both go through the
//! insertion policy from the keyframe's camera.

use std::collections::BTreeSet;

use super::Mapper;
use crate::error::{Error, Result};
use crate::gaussians::coarsen::CoarsenInputs;
use crate::geometry::Se3;
use crate::mapping::dense::{DenseCandidates, scale_dense_points};
use crate::mapping::depth_fill::fill_depth;
use crate::mapping::insertion::{FramePoints, InsertionContext, MapView, insert_points};
use crate::mapping::keyframes::KeyframeId;
use crate::mapping::scale::ScaleEstimate;
use crate::mapping::triangulate::{TrackObservation, triangulate_tracks};
use crate::render::{Camera, RenderOutput};

impl Mapper {
    /// Triangulates the window's tracks not yet in the map and inserts them from the new
    /// keyframe's camera, with the depth fill when `fill` (and configured). Returns
    /// (triangulated, inserted, coarsened).
    pub(super) fn insert_tracks(
        &mut self,
        id: KeyframeId,
        cam: &Camera,
        render: &RenderOutput,
        fill: bool,
    ) -> Result<(usize, usize, usize)> {
        let obs = self.window_observations();
        let poses = self.pose_table();
        let Some(kf) = self.store.get(id) else {
            return Err(Error::InvalidState("mapper: new keyframe missing".into()));
        };
        let frame_id = kf.frame_id();
        let (points, _stats) =
            triangulate_tracks(&obs, &poses, kf.intrinsics(), &self.config.triangulation)?;
        let image = kf.image().clone();
        let k = *kf.intrinsics();
        let mut pts = Vec::with_capacity(points.len());
        let mut cols = Vec::with_capacity(points.len());
        let mut conf = Vec::with_capacity(points.len());
        for p in &points {
            let pw = nalgebra::Vector3::new(p.point_w[0], p.point_w[1], p.point_w[2]);
            let pc = cam.t_cw.transform_point(&pw);
            if pc.z <= 0.0 {
                continue;
            }
            let u = k.fx * pc.x / pc.z + k.cx;
            let v = k.fy * pc.y / pc.z + k.cy;
            let color = image.bilinear_rgb(u, v).unwrap_or([0.5; 3]);
            pts.push([pc.x as f32, pc.y as f32, pc.z as f32]);
            cols.push(color);
            conf.push(p.confidence);
        }
        // Tracks already in the map are offered again: the insertion policy skips what the map
        // explains, and they anchor the dense fill.
        if let Some(fc) = self.config.depth_fill.as_ref().filter(|_| fill) {
            let filled = fill_depth(&image, &k, &pts, fc)?;
            pts.extend(filled.points_c);
            cols.extend(filled.colors);
            conf.extend(filled.confidences);
        }
        let (inserted, coarsened) = self.insert(frame_id, cam, render, &pts, &cols, &conf, id)?;
        Ok((points.len(), inserted, coarsened))
    }

    /// Fits the scale of the new keyframe's dense points against the map (rendered at its pose
    /// on the points' grid) and inserts them from its camera ([`crate::mapping::dense`]). Returns (the
    /// fit, inserted, coarsened).
    pub(super) fn insert_dense(
        &mut self,
        id: KeyframeId,
        cam: &Camera,
        candidates: &DenseCandidates,
    ) -> Result<(ScaleEstimate, usize, usize)> {
        let grid_render = self.render_at(&Camera::new(cam.t_cw, candidates.intrinsics))?;
        let Some(kf) = self.store.get(id) else {
            return Err(Error::InvalidState("mapper: new keyframe missing".into()));
        };
        let frame_id = kf.frame_id();
        let (estimate, points) = scale_dense_points(
            candidates,
            &grid_render,
            kf.image(),
            kf.intrinsics(),
            &self.config.dense,
            &mut Vec::new(),
        )?;
        self.render = Some(grid_render);
        tracing::debug!(
            keyframe = id,
            scale = estimate.scale,
            verdict = ?estimate.verdict,
            support = estimate.support,
            inliers = estimate.inliers,
            candidates = points.points_c.len(),
            "dense keyframe scale"
        );
        if points.points_c.is_empty() {
            return Ok((estimate, 0, 0));
        }
        // The map as it is after the tracks' insertion, for the "already explained" test.
        let render = self.render_at(cam)?;
        let (inserted, coarsened) = self.insert(
            frame_id,
            cam,
            &render,
            &points.points_c,
            &points.colors,
            &points.confidences,
            id,
        )?;
        self.render = Some(render);
        Ok((estimate, inserted, coarsened))
    }

    /// The track observations of the window's keyframes.
    pub(super) fn window_observations(&self) -> Vec<TrackObservation> {
        let window: BTreeSet<u64> = self
            .store
            .window_ids()
            .iter()
            .filter_map(|k| self.store.get(*k).map(|k| k.frame_id()))
            .collect();
        self.observations
            .iter()
            .filter(|o| window.contains(&o.frame_id))
            .copied()
            .collect()
    }

    /// The window's tracks triangulated with the keyframe poses as they are now (after the
    /// bundle adjustment), for the tracker's PnP prior ([`Landmarks`](crate::pointmap::Landmarks));
    /// none unless [`MapperConfig::landmarks`](super::MapperConfig::landmarks) asks for them.
    pub fn landmarks(&self) -> Result<crate::pointmap::Landmarks> {
        let k = match self.store.iter().next() {
            Some(kf) if self.config.landmarks => *kf.intrinsics(),
            _ => return Ok(crate::pointmap::Landmarks::default()),
        };
        let (tracks, _) = triangulate_tracks(
            &self.window_observations(),
            &self.pose_table(),
            &k,
            &self.config.triangulation,
        )?;
        Ok(crate::pointmap::Landmarks::from_points(tracks.iter().map(
            |t| {
                (
                    t.track_id,
                    crate::pointmap::Landmark {
                        point_w: nalgebra::Vector3::from(t.point_w),
                        relative_depth_sigma: t.relative_depth_sigma,
                    },
                )
            },
        )))
    }

    pub(super) fn pose_table(&self) -> std::collections::BTreeMap<u64, Se3> {
        self.store
            .iter()
            .map(|k| (k.frame_id(), *k.t_cw()))
            .collect()
    }

    /// Inserts points in frame `frame_id`'s camera; returns (inserted, coarsened away).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn insert(
        &mut self,
        frame_id: u64,
        cam: &Camera,
        render: &RenderOutput,
        points_c: &[[f32; 3]],
        colors: &[[f32; 3]],
        confidences: &[f32],
        keyframe: KeyframeId,
    ) -> Result<(usize, usize)> {
        if points_c.is_empty() {
            return Ok((0, 0));
        }
        let poses = self.pose_table();
        let view = MapView::new(frame_id, *cam, render)?;
        let centres: Vec<[f64; 3]> = self
            .store
            .window_ids()
            .iter()
            .filter_map(|id| self.store.get(*id))
            .map(|k| {
                let c = k.centre();
                [c.x, c.y, c.z]
            })
            .collect();
        let report = {
            let ctx = InsertionContext {
                poses: &poses,
                scale: &self.scale,
                gate: &self.gate,
                coarsen_inputs: CoarsenInputs {
                    window_centres_w: &centres,
                    distance_scale: self.scale.scene_extent(),
                },
                keyframe,
            };
            insert_points(
                &mut self.map,
                &FramePoints {
                    frame_id,
                    points_c,
                    colors,
                    confidences,
                },
                &view,
                &ctx,
                &self.config.insertion,
            )?
        };
        let removed = report.coarsen.removed;
        if report.coarsen.removed > 0 {
            self.ba.retain(&report.coarsen.keep)?;
            self.store.retain_gaussians(&report.coarsen.keep)?;
        }
        Ok((report.inserted.len(), removed))
    }
}
