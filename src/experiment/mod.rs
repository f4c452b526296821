//! Experiments: a recorded sequence run through [`crate::system::Slam`] and scored, as the CLI's
//! `opengs run` / `opengs demo` and the end-to-end tests do. A shell over the system layer (it
//! uses `dataset` and `eval`; nothing below `system` knows it).

pub(crate) mod frames_csv;
pub(crate) mod live_metrics;
pub(crate) mod metrics;
pub(crate) mod run;
pub(crate) mod soak;
pub(crate) mod stage_metrics;

pub use frames_csv::{FRAMES_CSV_HEADER, frames_csv};
pub use live_metrics::{Latency, LiveMetrics};
pub use metrics::{
    AteSummary, FrameStep, ImageQuality, MetricScaleMetrics, RefusedFrames, RunMetrics, Spread,
    StateCounts, compute_metrics, constant_velocity, frame_steps,
};
pub use run::{
    EvalRender, FrameRecord, ImageScore, Pacing, PerceptualDistance, Progress, RefusedFrame,
    RunOptions, RunOutcome, SkyMaskFn, TestEvaluation, run_sequence,
};
pub use soak::{
    LapError, SOAK_CSV_HEADER, SoakOptions, SoakOutcome, SoakSample, SoakSummary, rss_bytes, soak,
    summarise,
};
pub use stage_metrics::{MappingMetrics, PerStage, RasterizerMetrics, RenderCalls, run_stages};
