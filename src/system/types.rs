//! What the [`crate::system::Slam`] API hands back: per-frame results, keyframe summaries,
//! renders and the instance's status.

use crate::Timestamp;
use crate::geometry::Se3;
use crate::imgproc::ImageF32;

/// How a frame's pose was obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FrameState {
    /// Before the map exists: the pose is provisional (identity or predicted) and is replaced
    /// once initialisation has tracked the frame.
    Initializing,
    /// Tracked and accepted by the gate.
    Ok,
    /// Tracked, but the refinement was rejected or the prior was weak: the pose is the prior.
    Weak,
    /// Tracking failed: the pose is the motion model's prediction, flagged.
    Lost,
    /// Given by the caller (external localisation), not tracked.
    External,
}

impl FrameState {
    /// Lower-case name for logs and files.
    pub fn name(self) -> &'static str {
        match self {
            FrameState::Initializing => "initializing",
            FrameState::Ok => "ok",
            FrameState::Weak => "weak",
            FrameState::Lost => "lost",
            FrameState::External => "external",
        }
    }

    /// The C API's / IPC's numeric code (stable: append only).
    pub fn code(self) -> u32 {
        match self {
            FrameState::Initializing => 0,
            FrameState::Ok => 1,
            FrameState::Weak => 2,
            FrameState::Lost => 3,
            FrameState::External => 4,
        }
    }
}

/// The outcome of one pushed frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameResult {
    /// Id the instance gave the frame (0, 1, 2, ... in push order).
    pub frame_id: u64,
    /// The caller's timestamp.
    pub timestamp: Timestamp,
    /// World-from-camera pose ("where is the camera"), in map units.
    pub t_wc: Se3,
    /// How the pose was obtained.
    pub state: FrameState,
    /// Whether the frame became a keyframe.
    pub is_keyframe: bool,
    /// Whether map units are metres (external poses gave the scale) or up to scale (monocular).
    pub metric: bool,
}

/// A keyframe's summary.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeyframeInfo {
    /// Keyframe id (0, 1, ... in creation order).
    pub keyframe_id: u32,
    /// The frame it was made from.
    pub frame_id: u64,
    /// Its timestamp.
    pub timestamp: Timestamp,
    /// Its current (mapping-refined) world-from-camera pose.
    pub t_wc: Se3,
    /// Whether it is in the local window now.
    pub in_window: bool,
}

/// A render of the map.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderedView {
    /// Linear RGB in [0, 1], 3 planes (background included).
    pub color: ImageF32,
    /// Expected depth in map units (`sum z alpha T / opacity`; 0 where opacity < 1e-3), 1 plane.
    pub depth: ImageF32,
    /// Accumulated opacity, 1 plane.
    pub opacity: ImageF32,
}

/// Latest wall times of the stages, milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StageTimings {
    /// Conversion, undistortion, resizing, pyramid.
    pub prepare_ms: f64,
    /// Front end (pointmap source).
    pub frontend_ms: f64,
    /// Pose prior (render + PnP).
    pub prior_ms: f64,
    /// Photometric refinement.
    pub refine_ms: f64,
    /// The last keyframe's mapping (insertion + BA).
    pub mapping_ms: f64,
}

/// What [`crate::system::Slam::status`] reports.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SlamStatus {
    /// Frames pushed and accepted.
    pub frames: u64,
    /// Frames refused (bad input); the state is unchanged after each.
    pub rejected_frames: u64,
    /// Keyframes made.
    pub keyframes: u32,
    /// Gaussians in the latest map snapshot.
    pub gaussians: usize,
    /// Bytes of the latest map snapshot, optimiser state included.
    pub map_bytes: u64,
    /// Whether the map has been initialised.
    pub initialized: bool,
    /// Whether the mapper is working on a keyframe now (asynchronous mode).
    pub mapper_busy: bool,
    /// Keyframes the mapper has finished.
    pub keyframes_mapped: u32,
    /// Frames whose photometric refinement was stopped by `tracking.frame_time_budget_ms`.
    pub budget_exhausted_frames: u64,
    /// Frames whose pose prior was PnP on the scaled pointmap (`tracking.prior = "pointmap"`).
    pub pointmap_priors: u64,
    /// Frames of that mode for which the scale estimator had no trustworthy scale (their prior
    /// fell back; `crate::system::pair_scale`).
    pub pointmap_scale_missing: u64,
    /// Frames the keyframe policy refused only because the mapper was still busy with the
    /// previous keyframe (asynchronous mode; always 0 inline): each would have been a keyframe.
    pub keyframes_refused_mapper_busy: u64,
    /// Latest stage timings.
    pub timings: StageTimings,
    /// The last error the mapping thread reported, if any (it keeps running).
    pub mapper_error: Option<String>,
    /// Whether map units are metres.
    pub metric: bool,
    /// The tracking rasterizer and why it was chosen.
    pub backend: String,
    /// The last frame's tracking time (front end, prior, refinement, the keyframe policy's
    /// render and decision), milliseconds; 0 before the first frame.
    pub tracking_ms: f64,
    /// What the mapper is doing now.
    pub mapper: MapperActivity,
    /// The metric scale from the camera's height (`camera.height_m`); `None` when it is off.
    pub metric_scale: Option<MetricScaleInfo>,
    /// Where the map's Gaussians came from and went, summed over every mapper step.
    pub map_growth: MapGrowth,
    /// What the keyframe store holds, as of the mapper's last step.
    pub keyframe_storage: KeyframeStorage,
    /// Gaps in the frames' timestamps (`tracking.gap_s`).
    pub timestamp_gaps: TimestampGaps,
}

/// Intervals between accepted frames longer than `tracking.gap_s` (frames the camera did not
/// deliver): the motion model bridged them ([`SlamStatus::timestamp_gaps`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct TimestampGaps {
    /// Gaps seen.
    pub count: u64,
    /// The longest, seconds.
    pub longest_s: f64,
    /// The frame after the latest gap.
    pub last_frame_id: Option<u64>,
}

/// What the keyframe store holds ([`SlamStatus::keyframe_storage`]): the newest keyframes in
/// full (image at the mapping resolution, masks, track observations; up to
/// `mapping.max_stored_keyframes`), the older ones archived (pose, covisibility, a place
/// descriptor and an 8-bit thumbnail; up to `mapping.max_archived_keyframes`, beyond which the
/// oldest are forgotten).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct KeyframeStorage {
    /// Keyframes held in full.
    pub full: u32,
    /// Their bytes (images, masks, observations, visibility sets).
    pub full_bytes: u64,
    /// Archived keyframes.
    pub archived: u32,
    /// Their bytes.
    pub archived_bytes: u64,
    /// Archived keyframes forgotten beyond the archive's cap.
    pub forgotten: u64,
    /// The most bytes one archived keyframe takes at this mapping resolution and window size:
    /// once the full keyframes reach their cap, storage grows by at most this per keyframe.
    pub archived_bytes_per_keyframe_max: u64,
}

impl KeyframeStorage {
    pub(crate) fn of(footprint: &crate::mapping::keyframes::StoreFootprint, max_each: u64) -> Self {
        Self {
            full: footprint.full as u32,
            full_bytes: footprint.full_bytes,
            archived: footprint.archived as u32,
            archived_bytes: footprint.archived_bytes,
            forgotten: footprint.forgotten,
            archived_bytes_per_keyframe_max: max_each,
        }
    }
}

/// How the map grew and shrank ([`SlamStatus::map_growth`], `metrics.json` `map_growth`): the
/// budget is shared between new areas (insertion of what the map does not explain) and detail
/// (the bundle adjustment's clones and splits where the image gradient asks for it); pruning
/// and coarsening give room back. Counted since the map started (a loaded session starts at 0).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct MapGrowth {
    /// Gaussians inserted for what the map did not explain: tracks, dense points (new areas).
    pub inserted: u64,
    /// Clones added by densification (detail; the bundle adjustment's and the final
    /// refinement's).
    pub cloned: u64,
    /// Gaussians split into smaller children (detail; each adds one Gaussian net).
    pub split: u64,
    /// Removed by the densification's prune: low opacity, too large on screen or in the world.
    pub pruned: u64,
    /// Removed by the covisibility prune (seen by too few keyframes).
    pub covisibility_pruned: u64,
    /// Removed by coarsening to make room for an insertion under the budget.
    pub coarsened: u64,
    /// Clones and splits the budget refused.
    pub densify_refused: u64,
}

impl MapGrowth {
    /// Adds one mapper step.
    pub(crate) fn add(&mut self, r: &crate::mapping::mapper::MapperReport) {
        self.inserted += r.inserted as u64;
        self.cloned += r.densify.cloned as u64;
        self.split += r.densify.split as u64;
        self.pruned += r.densify.pruned as u64;
        self.covisibility_pruned += r.covisibility_pruned as u64;
        self.coarsened += r.coarsened as u64;
        self.densify_refused += r.densify.refused as u64;
    }

    /// Adds the final colour refinement's densification.
    pub(crate) fn add_refinement(&mut self, r: &crate::mapping::ba::ColourRefinementReport) {
        self.cloned += r.cloned as u64;
        self.split += r.split as u64;
        self.pruned += r.pruned as u64;
        self.densify_refused += r.refused as u64;
    }
}

/// Where the metric scale from the camera's height stands ([`SlamStatus::metric_scale`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MetricScaleInfo {
    /// Metres per map unit by the newest accepted road planes (their median; about 1 once
    /// [`SlamStatus::metric`]); `None` before the first plane.
    pub estimate: Option<f64>,
    /// Their robust relative spread (1.4826 x MAD of the log ratios); `None` with fewer than two.
    pub spread: Option<f64>,
    /// Keyframes whose road plane was accepted.
    pub planes_accepted: u64,
    /// Keyframes whose road plane was refused.
    pub planes_refused: u64,
    /// The refusals by reason (`too_few_candidates`, `no_hypothesis`, `tilted`,
    /// `weak_support`, `spread`).
    pub refusals: Vec<(String, u64)>,
    /// Gauge changes applied (the first fix included).
    pub changes: u64,
}

/// The stages a run's wall time is attributed to (`metrics.json` `stage_seconds`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Stage {
    /// Reading the frame, conversion, undistortion, resizing, pyramids.
    Prepare,
    /// The pointmap source (pairs, dense points of keyframes).
    FrontEnd,
    /// The pose prior: the render at frame `k-1`, lifting, RANSAC-PnP (and the two-view
    /// initialiser's geometry).
    Prior,
    /// Photometric refinement and the tracker's bookkeeping around it.
    Refine,
    /// The keyframe policy: its renders and its decision.
    KeyframeDecision,
    /// The mapper before its bundle adjustment: window update, triangulation, insertion.
    Insertion,
    /// The local-window bundle adjustment (without densification) and the visibility refresh
    /// after it.
    BundleAdjustment,
    /// Densification and pruning inside the bundle adjustment.
    DensifyPrune,
    /// The final colour refinement after the last frame (`finish`).
    FinalRefinement,
    /// Scoring the run: evaluation renders and image metrics.
    Evaluation,
}

impl Stage {
    /// Every stage, in a frame's order.
    pub const ALL: [Stage; 10] = [
        Stage::Prepare,
        Stage::FrontEnd,
        Stage::Prior,
        Stage::Refine,
        Stage::KeyframeDecision,
        Stage::Insertion,
        Stage::BundleAdjustment,
        Stage::DensifyPrune,
        Stage::FinalRefinement,
        Stage::Evaluation,
    ];

    /// The key in `metrics.json`.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Prepare => "prepare",
            Stage::FrontEnd => "front_end",
            Stage::Prior => "prior",
            Stage::Refine => "refine",
            Stage::KeyframeDecision => "keyframe_decision",
            Stage::Insertion => "insertion",
            Stage::BundleAdjustment => "bundle_adjustment",
            Stage::DensifyPrune => "densify_prune",
            Stage::FinalRefinement => "final_refinement",
            Stage::Evaluation => "evaluation",
        }
    }

    fn index(self) -> usize {
        self as usize
    }
}

const STAGES: usize = Stage::ALL.len();

/// Seconds and rasterizer calls per [`Stage`] (of one frame, or summed over a run).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StageBreakdown {
    seconds: [f64; STAGES],
    forward: [u64; STAGES],
    backward: [u64; STAGES],
}

impl StageBreakdown {
    /// Seconds spent in `stage`.
    pub fn seconds(&self, stage: Stage) -> f64 {
        self.seconds[stage.index()]
    }

    /// Forward renders made in `stage`.
    pub fn forward_renders(&self, stage: Stage) -> u64 {
        self.forward[stage.index()]
    }

    /// Backward passes made in `stage`.
    pub fn backward_renders(&self, stage: Stage) -> u64 {
        self.backward[stage.index()]
    }

    /// The seconds of every stage together.
    pub fn total_seconds(&self) -> f64 {
        self.seconds.iter().sum()
    }

    /// Adds `seconds` and the renders `(forward, backward)` to `stage`.
    pub fn add(&mut self, stage: Stage, seconds: f64, forward: u64, backward: u64) {
        let i = stage.index();
        self.seconds[i] += seconds;
        self.forward[i] += forward;
        self.backward[i] += backward;
    }

    /// Moves up to `seconds` of `from`'s time to `to` (a span measured inside `from` that
    /// belongs to `to`); returns the seconds moved.
    pub(crate) fn move_seconds(&mut self, from: Stage, to: Stage, seconds: f64) -> f64 {
        let moved = seconds.clamp(0.0, self.seconds[from.index()]);
        self.seconds[from.index()] -= moved;
        self.seconds[to.index()] += moved;
        moved
    }

    /// Moves up to `(forward, backward)` renders of `from` to `to`.
    pub(crate) fn move_renders(&mut self, from: Stage, to: Stage, forward: u64, backward: u64) {
        let (f, b) = (from.index(), to.index());
        let forward = forward.min(self.forward[f]);
        let backward = backward.min(self.backward[f]);
        self.forward[f] -= forward;
        self.backward[f] -= backward;
        self.forward[b] += forward;
        self.backward[b] += backward;
    }

    /// Adds every stage of `other`.
    pub fn accumulate(&mut self, other: &StageBreakdown) {
        for stage in Stage::ALL {
            let i = stage.index();
            self.add(stage, other.seconds[i], other.forward[i], other.backward[i]);
        }
    }
}

/// What the mapper is doing, as [`SlamStatus::mapper`] reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MapperActivity {
    /// No map yet (initialising) or no mapper (localisation only before a session).
    #[default]
    NotStarted,
    /// Waiting for a keyframe.
    Idle,
    /// Mapping the keyframe made from this frame.
    Mapping {
        /// The frame the keyframe was made from.
        frame_id: u64,
    },
    /// The last keyframe failed to map ([`SlamStatus::mapper_error`]); the mapper waits for
    /// the next one with the map unchanged.
    Failed,
}

impl MapperActivity {
    /// The C API's / IPC's numeric code (stable: append only).
    pub fn code(self) -> u32 {
        match self {
            MapperActivity::NotStarted => 0,
            MapperActivity::Idle => 1,
            MapperActivity::Mapping { .. } => 2,
            MapperActivity::Failed => 3,
        }
    }

    /// The frame being mapped, if any.
    pub fn frame_id(self) -> Option<u64> {
        match self {
            MapperActivity::Mapping { frame_id } => Some(frame_id),
            _ => None,
        }
    }
}
