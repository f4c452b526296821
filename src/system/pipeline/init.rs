//! The *Initialising* state: frames are buffered and paired until the two-view initialiser
//! accepts a frame `k*`; then the mapper fits the initial map on the reference and `k*`, and
//! every buffered frame gets a pose (PnP on the two-view points, [`TwoViewPoints`], or tracking
//! against the new map where too few of its tracks reach a frame).

use std::sync::Arc;
use std::time::Instant;

use crate::error::{Error, Result};
use crate::exposure::Exposure;
use crate::gaussians::SceneScale;
use crate::geometry::Se3;
use crate::mapping::initializer::{TwoViewPoints, TwoViewStart};
use crate::tracking::{FrameDiagnostics, FramePath, Tracker};

use super::super::backend::make_rasterizer;
use super::super::mapper_thread::MapperHandle;
use super::super::types::{FrameState, Stage};
use super::{Buffered, FrameInput, LastKeyframe, Pipeline, PoseUpdate, SavedFrame};
use super::{pointmap_scale, state_of};

impl Pipeline {
    pub(super) fn initialise_step(
        &mut self,
        input: FrameInput,
        external_t_cw: Option<Se3>,
    ) -> Result<Vec<PoseUpdate>> {
        let id = input.frame_id;
        let provisional = PoseUpdate {
            frame_id: id,
            t_cw: external_t_cw.unwrap_or_else(Se3::identity),
            state: Some(if external_t_cw.is_some() {
                FrameState::External
            } else {
                FrameState::Initializing
            }),
            is_keyframe: false,
        };
        // The provisional pose's path; a start of the map below replaces it by the frame's own.
        let provisional_path = if external_t_cw.is_some() {
            FramePath::External
        } else {
            FramePath::Initialising
        };
        let Some(prev) = self.buffer.last() else {
            self.last_diagnostics
                .push(FrameDiagnostics::untracked(id, provisional_path));
            self.initializer.restart(id);
            self.buffer.push(Buffered {
                input,
                external_t_cw,
                observations: Vec::new(),
            });
            return Ok(vec![provisional]);
        };
        self.clock.enter(Stage::FrontEnd, self.raster.as_ref());
        let t0 = Instant::now();
        let pair = self.tracking.pair(
            prev.input.frame_id,
            &prev.input.tracking,
            id,
            &input.tracking,
        )?;
        self.timings.frontend_ms = t0.elapsed().as_secs_f64() * 1e3;
        let prev_id = prev.input.frame_id;
        let known = match (
            external_t_cw,
            self.buffer.first().and_then(|b| b.external_t_cw),
        ) {
            (Some(cur), Some(reference)) => Some(cur * reference.inverse()),
            _ => None,
        };
        self.enter(Stage::Prior);
        let start = self
            .initializer
            .observe(&pair, prev_id, id, &self.k_track, known.as_ref())?;
        if self.buffer.len() == 1 {
            // The reference frame's own observations are the first pair's `pixel_a`.
            self.buffer[0].observations = pair
                .correspondences
                .iter()
                .filter_map(|c| self.track_id(c.track_id).map(|t| (t, c.pixel_a)))
                .collect();
        }
        let observations = self.observations_b(&pair);
        self.buffer.push(Buffered {
            input,
            external_t_cw,
            observations,
        });
        if let Some(start) = start {
            return self.start_map(start);
        }
        if self.initializer.exhausted() {
            // Start over from the newest frame: the reference saw too little.
            let last = self.buffer.pop();
            self.buffer.clear();
            if let Some(mut last) = last {
                self.initializer.restart(last.input.frame_id);
                last.observations.clear();
                self.buffer.push(last);
            }
            tracing::info!("initialisation: reference moved to frame {id}");
        }
        self.last_diagnostics
            .push(FrameDiagnostics::untracked(id, provisional_path));
        Ok(vec![provisional])
    }

    /// Builds the map from a two-view start and gives every buffered frame a pose.
    fn start_map(&mut self, start: TwoViewStart) -> Result<Vec<PoseUpdate>> {
        let buffer = std::mem::take(&mut self.buffer);
        let external = buffer.first().and_then(|b| b.external_t_cw).is_some();
        let (Some(first), Some(last)) = (buffer.first(), buffer.last()) else {
            return Err(Error::InvalidState("initialisation without frames".into()));
        };
        let scale = if external {
            let mut d: Vec<f32> = start.points_ref.iter().map(|p| p[2]).collect();
            d.sort_by(f32::total_cmp);
            SceneScale::metric(d[d.len() / 2])?
        } else {
            SceneScale::monocular()
        };
        let t_cw_ref = first.external_t_cw.unwrap_or_else(Se3::identity);
        let t_cw_k = last.external_t_cw.unwrap_or_else(|| start.t_kr * t_cw_ref);
        let colors: Vec<[f32; 3]> = start
            .pixels_ref
            .iter()
            .map(|p| {
                let q = self.to_mapping_px(*p);
                first
                    .input
                    .mapping
                    .color()
                    .bilinear_rgb(q[0], q[1])
                    .unwrap_or([0.5; 3])
            })
            .collect();
        self.enter(Stage::Insertion);
        let mapper_config = self.config.mapper_config(&scale, external)?;
        let (raster, _) = make_rasterizer(self.config.runtime.backend)?;
        let mut mapper = MapperHandle::new(
            mapper_config,
            scale,
            raster,
            self.config.runtime.async_mapping,
        )?;
        let kf0 = self.keyframe_of(first, t_cw_ref, Exposure::IDENTITY);
        let kf1 = self.keyframe_of(last, t_cw_k, Exposure::IDENTITY);
        let t0 = Instant::now();
        let two_view = TwoViewPoints::new(&start, &t_cw_ref, self.track_id_base);
        let init = mapper.initialise(kf0, kf1, start.points_ref, colors, start.confidences)?;
        self.timings.mapping_ms = t0.elapsed().as_secs_f64() * 1e3;
        self.enter(Stage::Prior);
        self.clock
            .attribute_mapper(&init.report.stages, true, self.raster.as_ref());
        self.snapshot = Arc::clone(&init.snapshot);
        self.background = init.background;
        self.keyframes_mapped += 2;
        self.map_growth.add(&init.report);
        self.scale = Some(scale);
        self.metric = external;
        self.start_metric_scale(external, false)?;
        self.observe_road_planes(&init.report.road_planes);
        tracing::info!(
            reference = start.reference_id,
            frame = start.frame_id,
            parallax_deg = start.median_parallax_deg,
            points = init.report.inserted,
            "map started"
        );
        let refined = |frame_id: u64| init.pose_of(frame_id);
        let ref_pose = refined(first.input.frame_id).unwrap_or(t_cw_ref);
        let k_pose = refined(last.input.frame_id).unwrap_or(t_cw_k);
        let two_view_path = if external {
            FramePath::External
        } else {
            FramePath::TwoView
        };
        self.last_diagnostics.push(FrameDiagnostics::untracked(
            first.input.frame_id,
            two_view_path,
        ));
        let mut updates = vec![PoseUpdate {
            frame_id: first.input.frame_id,
            t_cw: ref_pose,
            state: Some(if external {
                FrameState::External
            } else {
                FrameState::Ok
            }),
            is_keyframe: true,
        }];
        self.mapper = Some(mapper);
        if external {
            for b in &buffer[1..] {
                let t = if b.input.frame_id == last.input.frame_id {
                    k_pose
                } else {
                    b.external_t_cw.unwrap_or(ref_pose)
                };
                self.last_diagnostics.push(FrameDiagnostics::untracked(
                    b.input.frame_id,
                    FramePath::External,
                ));
                updates.push(PoseUpdate {
                    frame_id: b.input.frame_id,
                    t_cw: t,
                    state: Some(FrameState::External),
                    is_keyframe: b.input.frame_id == last.input.frame_id,
                });
            }
            // The keyframe policy's median depth at an external pose takes the tracker's opacity
            // threshold, though no tracker runs.
            let tracker_config = self.config.tracker_config(&scale)?;
            self.tracking.start_external(
                SavedFrame {
                    frame_id: last.input.frame_id,
                    timestamp: last.input.timestamp,
                    t_cw: k_pose,
                    image: last.input.tracking.color().clone(),
                },
                tracker_config.median_depth_min_opacity,
            );
        } else {
            let mut tracker = Tracker::new(self.config.tracker_config(&scale)?)?;
            tracker.set_background(self.background)?;
            tracker.set_landmarks(Arc::clone(&init.landmarks));
            tracker.seed(
                &first.input.tracking,
                first.input.frame_id,
                first.input.timestamp,
                ref_pose,
            )?;
            let mut last_pose = (first.input.timestamp, ref_pose);
            self.pair_scale.reset();
            for b in &buffer[1..] {
                let is_k = b.input.frame_id == last.input.frame_id;
                // Frames between the reference and k* see the initial triangulation's tracks:
                // PnP on those gives their pose in the start's own geometry. Tracking them
                // against the two-keyframe map instead starts from constant position (the
                // motion model has one pose), which the gate's small trust region often keeps,
                // and the velocity of the frames after k* then doubles (measured on the KITTI
                // stride replays: first steps 1.6-4x too long).
                let from_tracks = if is_k {
                    Some(k_pose)
                } else {
                    two_view.pose_of(&b.observations, &self.k_track, self.config.runtime.seed)
                };
                let (t_cw, state) = if let Some(t_cw) = from_tracks {
                    self.pair_scale.reset();
                    tracker.restore_previous(
                        b.input.tracking.color().clone(),
                        self.k_track,
                        b.input.frame_id,
                        b.input.timestamp,
                        t_cw,
                        Some(last_pose),
                    )?;
                    self.last_diagnostics.push(FrameDiagnostics::untracked(
                        b.input.frame_id,
                        FramePath::TwoView,
                    ));
                    (t_cw, FrameState::Ok)
                } else {
                    self.clock.enter(Stage::Refine, self.raster.as_ref());
                    let tracked = self.tracking.track_with(
                        &mut tracker,
                        &b.input.tracking,
                        b.input.frame_id,
                        b.input.timestamp,
                        &self.snapshot,
                        self.raster.as_mut(),
                        pointmap_scale(&self.config, &mut self.pair_scale),
                    );
                    self.clock.enter(Stage::Prior, self.raster.as_ref());
                    if let Ok(o) = &tracked {
                        self.clock.split_track(&o.timings);
                    }
                    self.last_diagnostics.push(match &tracked {
                        Ok(o) => FrameDiagnostics::tracked(o),
                        Err(_) => FrameDiagnostics::untracked(b.input.frame_id, FramePath::Tracked),
                    });
                    match tracked {
                        Ok(o) => (o.t_cw, state_of(o.state)),
                        Err(e) => {
                            tracing::warn!(error = %e, frame = b.input.frame_id, "tracking an initialisation frame failed");
                            (last_pose.1, FrameState::Lost)
                        }
                    }
                };
                last_pose = (b.input.timestamp, t_cw);
                updates.push(PoseUpdate {
                    frame_id: b.input.frame_id,
                    t_cw,
                    state: Some(if is_k { FrameState::Ok } else { state }),
                    is_keyframe: is_k,
                });
            }
            self.tracking.set_tracker(tracker);
        }
        self.last_keyframe = Some(LastKeyframe {
            t_cw: k_pose,
            touched: self.touched_at(&k_pose)?,
        });
        self.frames_since_keyframe = 0;
        self.refresh_keyframes(&init.keyframe_poses_full);
        Ok(updates)
    }
}
