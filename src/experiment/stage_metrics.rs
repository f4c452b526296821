//! Where a run's time went (`metrics.json` `stage_seconds`, `stage_renders`, `rasterizer`,
//! `mapping`): the per-frame stage breakdowns summed, the rasterizers' counters and the
//! mapper's counts. A figure the backend cannot measure is `null`, never a guessed 0.

use serde::Serialize;

use crate::system::{Stage, StageBreakdown};

use super::run::RunOutcome;

/// One value per stage, serialised with the stages' names in a frame's order.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct PerStage<T> {
    /// [`Stage::Prepare`].
    pub prepare: T,
    /// [`Stage::FrontEnd`].
    pub front_end: T,
    /// [`Stage::Prior`].
    pub prior: T,
    /// [`Stage::Refine`].
    pub refine: T,
    /// [`Stage::KeyframeDecision`].
    pub keyframe_decision: T,
    /// [`Stage::Insertion`].
    pub insertion: T,
    /// [`Stage::BundleAdjustment`] (densification excluded).
    pub bundle_adjustment: T,
    /// [`Stage::DensifyPrune`].
    pub densify_prune: T,
    /// [`Stage::FinalRefinement`].
    pub final_refinement: T,
    /// [`Stage::Evaluation`].
    pub evaluation: T,
}

impl<T> PerStage<T> {
    /// Each stage's value from `f`.
    pub fn from_fn(mut f: impl FnMut(Stage) -> T) -> Self {
        Self {
            prepare: f(Stage::Prepare),
            front_end: f(Stage::FrontEnd),
            prior: f(Stage::Prior),
            refine: f(Stage::Refine),
            keyframe_decision: f(Stage::KeyframeDecision),
            insertion: f(Stage::Insertion),
            bundle_adjustment: f(Stage::BundleAdjustment),
            densify_prune: f(Stage::DensifyPrune),
            final_refinement: f(Stage::FinalRefinement),
            evaluation: f(Stage::Evaluation),
        }
    }
}

/// The rasterizer calls of one stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct RenderCalls {
    /// Forward renders.
    pub forward: u64,
    /// Backward passes.
    pub backward: u64,
}

/// The run's rasterizers (tracking and mapping together).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RasterizerMetrics {
    /// `"cpu"` or `"gpu"`.
    pub backend: String,
    /// The compositing kernel (`"portable"`, `"avx2_fma"`, `"wgsl"`).
    pub kernel: String,
    /// Wall time of the forward passes, seconds (`None`: not counted).
    pub forward_seconds: Option<f64>,
    /// Wall time of the backward passes, seconds.
    pub backward_seconds: Option<f64>,
    /// Pixel-Gaussian pairs the forward passes visited ([`crate::render::RenderCounters`]).
    pub forward_pairs: Option<u64>,
    /// Pixel-Gaussian pairs the backward passes visited.
    pub backward_pairs: Option<u64>,
    /// `forward_pairs / forward_seconds`.
    pub forward_pairs_per_second: Option<f64>,
    /// `backward_pairs / backward_seconds`.
    pub backward_pairs_per_second: Option<f64>,
    /// Gaussian-tile intersections of the forward passes.
    pub tile_intersections: Option<u64>,
    /// Forward and backward calls together.
    pub renders: Option<u64>,
}

/// The mapper's work over the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct MappingMetrics {
    /// Keyframes the mapper finished (the two of the initial map included).
    pub keyframes_mapped: u64,
    /// Bundle-adjustment iterations.
    pub ba_iterations: u64,
    /// Forward renders inside the bundle-adjustment calls.
    pub ba_view_renders: u64,
}

/// The run's stage breakdown: every frame's summed.
pub fn run_stages(run: &RunOutcome) -> StageBreakdown {
    let mut total = StageBreakdown::default();
    for f in &run.frames {
        total.accumulate(&f.stages);
    }
    total
}

/// `stage_seconds` and `stage_renders` of `run`.
pub fn stage_figures(run: &RunOutcome) -> (PerStage<f64>, PerStage<RenderCalls>) {
    let total = run_stages(run);
    (
        PerStage::from_fn(|s| total.seconds(s)),
        PerStage::from_fn(|s| RenderCalls {
            forward: total.forward_renders(s),
            backward: total.backward_renders(s),
        }),
    )
}

/// `rasterizer` of `run`.
pub fn rasterizer_figures(run: &RunOutcome) -> RasterizerMetrics {
    let c = run.render_counters;
    let rate = |pairs: Option<u64>, seconds: Option<f64>| match (pairs, seconds) {
        (Some(p), Some(s)) if s > 0.0 => Some(p as f64 / s),
        _ => None,
    };
    let forward_seconds = c.map(|c| c.forward_seconds);
    let backward_seconds = c.map(|c| c.backward_seconds);
    let forward_pairs = c.and_then(|c| c.forward_pairs);
    let backward_pairs = c.and_then(|c| c.backward_pairs);
    let (backend, kernel) = &run.rasterizer;
    RasterizerMetrics {
        backend: if backend == "cpu" { "cpu" } else { "gpu" }.to_string(),
        kernel: kernel.clone(),
        forward_seconds,
        backward_seconds,
        forward_pairs,
        backward_pairs,
        forward_pairs_per_second: rate(forward_pairs, forward_seconds),
        backward_pairs_per_second: rate(backward_pairs, backward_seconds),
        tile_intersections: c.and_then(|c| c.tile_intersections),
        renders: c.map(|c| c.forward_calls + c.backward_calls),
    }
}

/// `mapping` of `run`.
pub fn mapping_figures(run: &RunOutcome) -> MappingMetrics {
    MappingMetrics {
        keyframes_mapped: u64::from(run.status.keyframes_mapped),
        ba_iterations: run.mapping_counts.0,
        ba_view_renders: run.mapping_counts.1,
    }
}
