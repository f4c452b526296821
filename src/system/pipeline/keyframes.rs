//! Keyframes between the stages: the keyframe policy's decision on what tracking measured, the
//! hand-over of a frame to the mapper, and what the mapper hands back (a new snapshot, refined
//! keyframe poses) flowing into the trajectory, the keyframe list and the tracker.

use crate::error::{Error, Result};
use crate::exposure::Exposure;
use crate::geometry::Se3;
use crate::mapping::mapper::{KeyframePose, NewKeyframe};
use crate::tracking::keyframe_policy::{KeyframeInputs, centre_distance, decide_keyframe};

use super::super::types::{KeyframeInfo, Stage};
use super::{Buffered, LastKeyframe, Pipeline, PoseUpdate};

impl Pipeline {
    /// The keyframe policy's decision for a frame at `t_cw` with the render's `touched` counts
    /// and median depth there; `false` before the map exists.
    pub(super) fn wants_keyframe(
        &mut self,
        t_cw: &Se3,
        touched: &[u32],
        median_depth: Option<f64>,
    ) -> bool {
        let (Some(last), Some(scale), Some(mapper)) =
            (&self.last_keyframe, &self.scale, &self.mapper)
        else {
            return false;
        };
        let busy = mapper.busy();
        let inputs = |mapper_busy| KeyframeInputs {
            touched_current: touched,
            touched_last_keyframe: &last.touched,
            translation: centre_distance(t_cw, &last.t_cw),
            median_depth,
            scene: *scale,
            frames_since_keyframe: self.frames_since_keyframe,
            window_len: mapper.window_len(),
            mapper_busy,
        };
        let policy = self.config.policy_config();
        let decision = decide_keyframe(&inputs(busy), &policy);
        tracing::debug!(?decision, "keyframe policy");
        // A busy mapper refuses every keyframe; what the policy would have decided with a free
        // one says whether this refusal cost a keyframe (the live-use figure of merit).
        let refused = busy && decide_keyframe(&inputs(false), &policy).is_keyframe;
        if refused {
            self.keyframes_refused_mapper_busy += 1;
        }
        decision.is_keyframe
    }

    /// The keyframe made from `b` at `t_cw` (observations at the mapping resolution; no dense
    /// points).
    pub(super) fn keyframe_of(&self, b: &Buffered, t_cw: Se3, exposure: Exposure) -> NewKeyframe {
        NewKeyframe {
            frame_id: b.input.frame_id,
            timestamp: b.input.timestamp,
            t_cw,
            exposure,
            image: b.input.mapping.color().clone(),
            intrinsics: self.k_map,
            mask: b.input.map_mask.clone(),
            observations: b
                .observations
                .iter()
                .map(|&(t, p)| (t, self.to_mapping_px(p)))
                .collect(),
            dense: None,
        }
    }

    /// Hands a keyframe to the mapper; inline mode returns the refined poses at once.
    pub(super) fn map_keyframe(&mut self, kf: NewKeyframe) -> Result<Vec<PoseUpdate>> {
        let t_cw = kf.t_cw;
        let mapper = self
            .mapper
            .as_mut()
            .ok_or_else(|| Error::InvalidState("mapping before initialisation".into()))?;
        self.clock.enter(Stage::Insertion, self.raster.as_ref());
        mapper.submit(kf)?;
        self.frames_since_keyframe = 0;
        let updates = self.collect_mapper_results()?;
        // The policy compares against the newest keyframe as the current map shows it.
        let pose = updates
            .iter()
            .rev()
            .find(|u| u.is_keyframe)
            .map(|u| u.t_cw)
            .unwrap_or(t_cw);
        self.last_keyframe = Some(LastKeyframe {
            t_cw: pose,
            touched: self.touched_at(&pose)?,
        });
        Ok(updates)
    }

    /// Applies what the mapper finished: new snapshot, refined keyframe poses.
    pub(super) fn collect_mapper_results(&mut self) -> Result<Vec<PoseUpdate>> {
        let Some(mapper) = self.mapper.as_mut() else {
            return Ok(Vec::new());
        };
        let mut updates = Vec::new();
        let inline = mapper.is_inline();
        for done in mapper.poll() {
            self.mapper_failed = done.is_err();
            match done {
                Ok(d) => {
                    if self.clock.in_frame() {
                        self.clock
                            .attribute_mapper(&d.report.stages, inline, self.raster.as_ref());
                    } else {
                        self.late_stages
                            .accumulate(&self.clock.attribute_detached(&d.report.stages));
                    }
                    self.snapshot = d.snapshot;
                    self.background = d.background;
                    self.timings.mapping_ms = d.report.seconds * 1e3;
                    self.keyframes_mapped += 1;
                    self.map_growth.add(&d.report);
                    self.store_footprint = d.store;
                    for &(frame_id, t_cw) in &d.keyframe_poses {
                        updates.push(PoseUpdate {
                            frame_id,
                            t_cw,
                            state: None,
                            is_keyframe: true,
                        });
                    }
                    self.refresh_keyframes(&d.keyframe_poses_full);
                    self.observe_road_planes(&d.report.road_planes);
                    if let Some(t) = self.tracking.tracker_mut() {
                        t.set_background(d.background)?;
                        t.set_landmarks(d.landmarks);
                        t.invalidate_render();
                    }
                }
                Err(e) => {
                    tracing::error!(error = %e, "mapping a keyframe failed; the map is unchanged");
                    self.mapper_error = Some(e.to_string());
                }
            }
        }
        Ok(updates)
    }

    /// The keyframe list as the mapper's keyframes stand now.
    pub(super) fn refresh_keyframes(&mut self, full: &[KeyframePose]) {
        self.keyframes = full
            .iter()
            .map(|k| KeyframeInfo {
                keyframe_id: k.keyframe_id,
                frame_id: k.frame_id,
                timestamp: k.timestamp,
                t_wc: k.t_cw.inverse(),
                in_window: k.in_window,
            })
            .collect();
    }
}
