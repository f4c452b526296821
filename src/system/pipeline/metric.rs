//! The metric scale from the camera's height (`camera.height_m`): the mapper's road planes go to
//! the estimator ([`crate::mapping::metric_scale`]), and when it decides, the whole state moves
//! into the new gauge at once ([`GaugeChange`]): the mapper's (map, keyframes, optimiser), the
//! scene scale and every configuration derived from it, the tracker's (previous poses, motion
//! history), the pointmap prior's scale, the keyframe policy's reference, and - through
//! [`Pipeline::take_gauge`] - the trajectory the caller holds.
//!
//! A decision waits for the next frame's start ([`Pipeline::apply_pending_gauge`]): then the
//! mapper is idle (in asynchronous mode too: at most one keyframe is in flight, and its result
//! was just collected) and no pose of the frame is yet computed, so every pose the frame returns
//! is in the new gauge.

use nalgebra::Vector3;

use crate::error::Result;
use crate::gaussians::SceneScale;
use crate::geometry::gauge::GaugeChange;
use crate::mapping::mapper::RoadPlaneOutcome;
use crate::mapping::metric_scale::{MetricScaleConfig, MetricScaleEstimator};

use super::{Pipeline, PoseUpdate};

impl Pipeline {
    /// The estimator for a map made now (`metric`: already in metres, as a restored session
    /// can be): `None` without a camera height or with external poses.
    pub(super) fn start_metric_scale(&mut self, external: bool, metric: bool) -> Result<()> {
        self.metric_scale = match self.config.camera_height_m() {
            Some(h) if !external => {
                let c = MetricScaleConfig::new(h);
                Some(if metric {
                    MetricScaleEstimator::already_metric(c)?
                } else {
                    MetricScaleEstimator::new(c)?
                })
            }
            _ => None,
        };
        Ok(())
    }

    /// Feeds a mapper step's road planes to the estimator; a decision waits for
    /// [`Self::apply_pending_gauge`].
    pub(super) fn observe_road_planes(&mut self, planes: &[(u64, RoadPlaneOutcome)]) {
        let Some(estimator) = self.metric_scale.as_mut() else {
            return;
        };
        for (frame_id, outcome) in planes {
            match outcome {
                Ok(plane) => {
                    if let Some(factor) = estimator.observe_plane(plane.height) {
                        tracing::debug!(frame = frame_id, factor, "gauge change decided");
                        self.pending_factor = Some(factor);
                    }
                }
                Err(why) => estimator.observe_refusal(why.kind()),
            }
        }
    }

    /// Applies a decided gauge change (module docs); `updates` (computed in the old gauge)
    /// follow it. A busy mapper keeps it pending.
    pub(super) fn apply_pending_gauge(&mut self, updates: &mut [PoseUpdate]) -> Result<()> {
        let (Some(factor), Some(scale)) = (self.pending_factor, self.scale) else {
            return Ok(());
        };
        let Some(mapper) = self.mapper.as_mut() else {
            return Ok(());
        };
        if mapper.busy() {
            return Ok(());
        }
        self.pending_factor = None;
        let first = !self.metric;
        // The first fix scales about the world origin (the first keyframe's camera stays the
        // world frame); later corrections about the newest keyframe's centre, so the live pose
        // does not jump.
        let pivot_w = if first {
            Vector3::zeros()
        } else {
            self.keyframes
                .iter()
                .max_by_key(|k| k.keyframe_id)
                .map(|k| k.t_wc.translation)
                .unwrap_or_else(Vector3::zeros)
        };
        let gauge = GaugeChange::new(factor, pivot_w)?;
        let new_scale = SceneScale::new(
            (f64::from(scale.reference_depth()) * factor) as f32,
            Some(1.0),
        )?;
        let mapper_config = self.config.mapper_config(&new_scale, false)?;
        let tracker_config = self.config.tracker_config(&new_scale)?;
        let done = mapper.change_gauge(gauge, mapper_config, new_scale)?;
        self.snapshot = done.snapshot;
        self.refresh_keyframes(&done.keyframe_poses_full);
        if let Some(t) = self.tracking.tracker_mut() {
            t.change_gauge(&gauge, tracker_config)?;
            t.set_landmarks(done.landmarks);
        }
        self.pair_scale.change_gauge(factor);
        if let Some(last) = self.last_keyframe.as_mut() {
            last.t_cw = gauge.t_cw(&last.t_cw);
        }
        for u in updates.iter_mut() {
            u.t_cw = gauge.t_cw(&u.t_cw);
        }
        self.scale = Some(new_scale);
        self.metric = true;
        self.gauge_for_caller = Some(match self.gauge_for_caller {
            Some(before) => gauge.after(&before),
            None => gauge,
        });
        if let Some(e) = self.metric_scale.as_mut() {
            e.applied(factor);
        }
        tracing::info!(
            factor,
            first_fix = first,
            "map moved into a new gauge (metric scale from the camera height)"
        );
        Ok(())
    }

    /// Decides a gauge change by `factor` now, whatever the estimator says (the gauge tests).
    #[cfg(test)]
    pub(crate) fn force_gauge_change(&mut self, factor: f64) {
        self.pending_factor = Some(factor);
    }

    /// The gauge change(s) applied since the last call, as one: the caller's earlier poses
    /// must follow it.
    pub fn take_gauge(&mut self) -> Option<GaugeChange> {
        self.gauge_for_caller.take()
    }

    /// What the metric-scale estimator knows (`None` when it is off).
    pub fn metric_scale_status(&self) -> Option<crate::mapping::metric_scale::MetricScaleStatus> {
        self.metric_scale.as_ref().map(|e| e.status())
    }
}

#[cfg(test)]
mod tests;
