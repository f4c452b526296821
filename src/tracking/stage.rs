//! The tracking stage as the system runs it: the one owner of the pointmap source, with the
//! [`Tracker`] once a map exists and the externally posed frames ([`super::external`]). Every
//! call to the source, and every render the keyframe policy needs, happens here, in the order of
//! the system's calls (the source keeps tracks and caches and draws random numbers; the
//! rasterizer keeps caches).
//!
//! - Initialisation: consecutive frames are paired ([`TrackingStage::pair`]) for the two-view
//!   initialiser.
//! - Tracked frames: [`TrackingStage::track`] runs the tracker with the owned source.
//! - Externally posed frames: [`TrackingStage::observe_external`] pairs the frame with the
//!   previous external one, [`TrackingStage::external_view`] renders the map at the given pose
//!   for the keyframe policy.
//! - A new keyframe's dense points: [`TrackingStage::tracked_keyframe_dense`] and
//!   [`TrackingStage::external_keyframe_dense`] pair it with the frame it was tracked from (or the
//!   external frame before it); only a dense source is asked.
//! - The last keyframe's touched counts: [`TrackingStage::touched_at`].
//!
//! The rasterizer is the caller's, passed in: it also serves the caller's own renders of the map,
//! and its caches see all of those calls in one order.

use crate::Timestamp;
use crate::error::Result;
use crate::gaussians::GaussianMap;
use crate::geometry::{Intrinsics, Se3};
use crate::imgproc::PreparedFrame;
use crate::pointmap::{DensePointmap, PairPointmap, PointmapFrame, PointmapSource};
use crate::render::{Camera, Rasterizer, RenderOptions, RenderOutput};

use super::external::{ExternalFrames, SavedFrame};
use super::pair_scale::PairScale;
use super::tracker::{TrackOutput, Tracker, median_rendered_depth};

/// What the keyframe policy needs of a frame at a pose.
#[derive(Debug, Clone)]
pub(crate) struct PoseView {
    /// Per Gaussian of the map: pixels it touched in the render at the pose.
    pub touched: Vec<u32>,
    /// Median rendered depth there (map units); `None` when no pixel is opaque enough.
    pub median_depth: Option<f64>,
}

/// The tracking stage (module docs).
pub(crate) struct TrackingStage {
    source: Box<dyn PointmapSource>,
    /// The tracking resolution's intrinsics (every frame the stage sees has them).
    k: Intrinsics,
    tracker: Option<Tracker>,
    external: ExternalFrames,
    /// Scratch of the keyframe policy's renders.
    view: Option<RenderOutput>,
}

fn pm_frame(id: u64, frame: &PreparedFrame) -> PointmapFrame<'_> {
    PointmapFrame {
        id,
        image: frame.color(),
        intrinsics: *frame.intrinsics(),
    }
}

impl TrackingStage {
    /// A stage around `source`, for frames at the tracking intrinsics `k`; no tracker yet.
    pub fn new(source: Box<dyn PointmapSource>, k: Intrinsics) -> Self {
        Self {
            source,
            k,
            tracker: None,
            external: ExternalFrames::default(),
            view: None,
        }
    }

    /// The source's name (for logs).
    pub fn source_name(&self) -> &str {
        self.source.name()
    }

    /// The pair of two consecutive frames from the source (initialisation).
    pub fn pair(
        &mut self,
        a_id: u64,
        a: &PreparedFrame,
        b_id: u64,
        b: &PreparedFrame,
    ) -> Result<PairPointmap> {
        self.source.pair(&pm_frame(a_id, a), &pm_frame(b_id, b))
    }

    /// The tracker, once tracking has started.
    pub fn tracker(&self) -> Option<&Tracker> {
        self.tracker.as_ref()
    }

    /// The tracker, once tracking has started.
    pub fn tracker_mut(&mut self) -> Option<&mut Tracker> {
        self.tracker.as_mut()
    }

    /// Tracking goes on with `tracker`.
    pub fn set_tracker(&mut self, tracker: Tracker) {
        self.tracker = Some(tracker);
    }

    /// Tracks `frame` with `tracker`, which is not (yet) the stage's: the frames buffered during
    /// initialisation are tracked before the tracker takes over.
    #[allow(clippy::too_many_arguments)]
    pub fn track_with(
        &mut self,
        tracker: &mut Tracker,
        frame: &PreparedFrame,
        frame_id: u64,
        timestamp: Timestamp,
        map: &GaussianMap,
        raster: &mut dyn Rasterizer,
        pointmap_scale: Option<&mut dyn PairScale>,
    ) -> Result<TrackOutput> {
        tracker.track(
            frame,
            frame_id,
            timestamp,
            map,
            raster,
            self.source.as_mut(),
            pointmap_scale,
        )
    }

    /// Tracks `frame` with the stage's tracker ([`Tracker::track`]); `InvalidState` before
    /// tracking has started.
    pub fn track(
        &mut self,
        frame: &PreparedFrame,
        frame_id: u64,
        timestamp: Timestamp,
        map: &GaussianMap,
        raster: &mut dyn Rasterizer,
        pointmap_scale: Option<&mut dyn PairScale>,
    ) -> Result<TrackOutput> {
        let tracker = self.tracker.as_mut().ok_or_else(|| {
            crate::error::Error::InvalidState("tracking before initialisation".into())
        })?;
        tracker.track(
            frame,
            frame_id,
            timestamp,
            map,
            raster,
            self.source.as_mut(),
            pointmap_scale,
        )
    }

    /// The dense points of the just tracked keyframe `frame` paired with the frame it was
    /// tracked from (the tracker's [`Tracker::keyframe_partner`]); `None` from a source without
    /// dense points, without a partner, or when the partner is `held_out` (an evaluation frame
    /// whose image must not shape the map). See [`dense_of`] for errors.
    pub fn tracked_keyframe_dense(
        &mut self,
        frame_id: u64,
        frame: &PreparedFrame,
        held_out: Option<u64>,
    ) -> Option<DensePointmap> {
        if !self.source.provides_dense() {
            return None;
        }
        let partner = self.tracker.as_ref()?.keyframe_partner()?;
        if Some(partner.id) == held_out {
            return None;
        }
        let b = PointmapFrame {
            id: partner.id,
            image: partner.image,
            intrinsics: partner.intrinsics,
        };
        dense_of(self.source.as_mut(), frame_id, frame, &b)
    }

    /// Continues externally posed frames after `last` ([`ExternalFrames::start`]).
    pub fn start_external(&mut self, last: SavedFrame, median_depth_min_opacity: f32) {
        self.external = ExternalFrames::start(last, median_depth_min_opacity);
    }

    /// The newest externally posed frame.
    pub fn previous_external(&self) -> Option<&SavedFrame> {
        self.external.previous()
    }

    /// An externally posed frame: its pair with the previous external frame (`None` for the
    /// first one), for track observations; then it becomes the newest external frame. On a
    /// source error nothing changes.
    pub fn observe_external(
        &mut self,
        frame_id: u64,
        frame: &PreparedFrame,
        timestamp: Timestamp,
        t_cw: Se3,
    ) -> Result<Option<PairPointmap>> {
        let pair = match self.external.previous() {
            Some(prev) => {
                let a = PointmapFrame {
                    id: prev.frame_id,
                    image: &prev.image,
                    intrinsics: self.k,
                };
                let b = pm_frame(frame_id, frame);
                Some(self.source.pair(&a, &b)?)
            }
            None => None,
        };
        self.external.push(SavedFrame {
            frame_id,
            timestamp,
            t_cw,
            image: frame.color().clone(),
        });
        Ok(pair)
    }

    /// The keyframe policy's inputs at an external frame's pose: `map` rendered at `t_cw` with
    /// `options` ([`TrackingStage::touched_at`]) and the median rendered depth of that render.
    pub fn external_view(
        &mut self,
        map: &GaussianMap,
        t_cw: &Se3,
        options: &RenderOptions,
        raster: &mut dyn Rasterizer,
    ) -> Result<PoseView> {
        let touched = self.touched_at(map, t_cw, options, raster)?;
        let min_opacity = self.external.median_depth_min_opacity;
        let median_depth = self
            .view
            .as_ref()
            .and_then(|r| median_rendered_depth(r, min_opacity, &mut Vec::new()));
        Ok(PoseView {
            touched,
            median_depth,
        })
    }

    /// The dense points of the newest external frame, `frame` (a new keyframe), paired with the
    /// external frame before it; `None` from a source without dense points, for the first
    /// external frame, or when that frame is `held_out`. See [`dense_of`] for errors.
    pub fn external_keyframe_dense(
        &mut self,
        frame_id: u64,
        frame: &PreparedFrame,
        held_out: Option<u64>,
    ) -> Option<DensePointmap> {
        let partner = self
            .external
            .partner
            .as_ref()
            .filter(|p| self.source.provides_dense() && Some(p.frame_id) != held_out)?;
        let b = PointmapFrame {
            id: partner.frame_id,
            image: &partner.image,
            intrinsics: self.k,
        };
        dense_of(self.source.as_mut(), frame_id, frame, &b)
    }

    /// Touched counts of `map` seen from `t_cw` at the tracking resolution, rendered with
    /// `options` (the keyframe policy's covisibility); the render stays in the stage's scratch.
    pub fn touched_at(
        &mut self,
        map: &GaussianMap,
        t_cw: &Se3,
        options: &RenderOptions,
        raster: &mut dyn Rasterizer,
    ) -> Result<Vec<u32>> {
        let cam = Camera::new(*t_cw, self.k);
        let mut out = match self.view.take() {
            Some(o) => o,
            None => RenderOutput::new(cam.width(), cam.height())?,
        };
        raster.forward(map, &cam, options, &mut out)?;
        let touched = out.touched.clone();
        self.view = Some(out);
        Ok(touched)
    }
}

/// The dense points of the new keyframe `frame` paired with frame `b`, from a dense source;
/// `None` from the others. The frame is already tracked when this runs, so a failing source
/// (e.g. an ONNX Runtime error) is logged and the keyframe is mapped without dense points rather
/// than the frame refused.
fn dense_of(
    source: &mut dyn PointmapSource,
    frame_id: u64,
    frame: &PreparedFrame,
    b: &PointmapFrame<'_>,
) -> Option<DensePointmap> {
    let a = pm_frame(frame_id, frame);
    match source.dense_pointmap(&a, b) {
        Ok(points) => points,
        Err(e) => {
            tracing::warn!(frame = frame_id, error = %e, "dense points of a keyframe failed; mapping it without them");
            None
        }
    }
}
