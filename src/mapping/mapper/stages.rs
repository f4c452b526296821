//! Where a mapper step's time went, split as the run's stage timing reports it: insertion
//! (everything before the bundle adjustment: the new keyframe's render, window update,
//! triangulation, insertion), bundle adjustment (the BA call without its densification, then
//! the sky mask and the window's visibility refresh that follow it) and densify/prune (the BA's
//! `densify_and_prune` steps). Renders are read from the mapper's own rasterizer.

use std::time::Instant;

use crate::render::{Rasterizer, RenderCounters};

/// Seconds and renders of one mapper step per stage.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MapperStages {
    /// Insertion, seconds.
    pub insertion_s: f64,
    /// Bundle adjustment without densification, seconds.
    pub bundle_adjustment_s: f64,
    /// Densification and pruning inside the BA, seconds (it renders nothing).
    pub densify_prune_s: f64,
    /// The rasterizer's work during insertion (`None`: the backend does not count).
    pub insertion_renders: Option<RenderCounters>,
    /// The rasterizer's work during the BA and what follows it.
    pub bundle_adjustment_renders: Option<RenderCounters>,
    /// BA iterations run.
    pub ba_iterations: u64,
    /// Forward renders inside the BA call (its views and its covisibility pass).
    pub ba_view_renders: u64,
}

/// A reading of the clock and the rasterizer's counters.
#[derive(Debug, Clone, Copy)]
pub(super) struct Mark {
    at: Instant,
    counters: Option<RenderCounters>,
}

impl Mark {
    pub fn now(raster: &dyn Rasterizer) -> Self {
        Self {
            at: Instant::now(),
            counters: raster.counters(),
        }
    }
}

impl MapperStages {
    /// The split of a step read at `start`, before the BA (`before_ba`), right after it
    /// (`after_ba`) and at the step's end (`end`); `densify_s` of the BA's time was
    /// densification.
    pub(super) fn from_marks(
        start: Mark,
        before_ba: Mark,
        after_ba: Mark,
        end: Mark,
        densify_s: f64,
        ba_iterations: usize,
    ) -> Self {
        let span = |a: Mark, b: Mark| b.at.duration_since(a.at).as_secs_f64();
        let renders = |a: Mark, b: Mark| match (a.counters, b.counters) {
            (Some(a), Some(b)) => Some(b - a),
            _ => None,
        };
        Self {
            insertion_s: span(start, before_ba),
            bundle_adjustment_s: (span(before_ba, end) - densify_s).max(0.0),
            densify_prune_s: densify_s,
            insertion_renders: renders(start, before_ba),
            bundle_adjustment_renders: renders(before_ba, end),
            ba_iterations: ba_iterations as u64,
            ba_view_renders: renders(before_ba, after_ba).map_or(0, |r| r.forward_calls),
        }
    }
}
