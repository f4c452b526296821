//! The SLAM system: [`Slam`], its configuration and what it reports.
//!
//! ```text
//! push_frame(u8 image, timestamp, mask) ─▶ validate (size, layout, timestamp order, exposure)
//!   ─▶ prepare (tracking resolution + pyramid, mapping resolution) ─▶ pipeline:
//!      initialisation ─▶ tracking (caller's thread) ─▶ keyframe? ─▶ mapping (inline or own thread)
//!   ◀─ FrameResult (T_wc, state, keyframe flag, metric flag)
//! ```
//! Every refusal happens before any state changes, so a bad frame is simply not there.

mod backend;
pub(crate) mod config;
mod mapper_thread;
pub(crate) mod pair_scale;
mod pipeline;
pub(crate) mod session;
pub(crate) mod slam;
pub(crate) mod types;

pub use crate::mapping::ba::ColourRefinementReport;
/// What each frame's pose rests on (`experiment::FrameRecord::diagnostics`, `frames.csv`): the
/// tracking layer's types, read-only for callers.
pub use crate::tracking::gate::GateReason;
pub use crate::tracking::{FrameDiagnostics, FramePath, PriorSource};
pub use config::{
    BackendKind, BudgetSection, CameraSection, FrameSection, FrontendKind, KeyframeSection,
    MappingSection, PRESETS, PriorMode, RuntimeSection, SlamConfig, SolverKind, TrackingSection,
};
pub use pair_scale::PointmapScaleMode;
pub use session::SAVE_PAUSE_ENV;
pub use slam::Slam;
pub use types::{
    FrameResult, FrameState, KeyframeInfo, KeyframeStorage, MapGrowth, MapperActivity,
    MetricScaleInfo, RenderedView, SlamStatus, Stage, StageBreakdown, StageTimings, TimestampGaps,
};
