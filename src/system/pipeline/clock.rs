//! The stage clock: where a frame's wall time goes. The pipeline names the stage it enters
//! ([`StageClock::enter`]); the time since the previous call and the renders the tracking
//! rasterizer made meanwhile go to the stage it leaves, so a frame's stages add up to its wall
//! time from the start of its preparation to the end of the pipeline. Calls that span several
//! stages (tracking a frame, mapping a keyframe inline) are entered as one stage and then split
//! by what they report ([`StageClock::split_track`], [`StageClock::attribute_mapper`]).

use std::time::Instant;

use crate::mapping::mapper::MapperStages;
use crate::render::{Rasterizer, RenderCounters};
use crate::tracking::tracker::StageTimings as TrackStageTimings;

use super::super::types::{Stage, StageBreakdown};

#[derive(Debug)]
pub(crate) struct StageClock {
    current: Stage,
    since: Instant,
    /// The tracking rasterizer's counters when the current stage was entered.
    mark: Option<RenderCounters>,
    frame: StageBreakdown,
    in_frame: bool,
    /// Everything the mapper's rasterizer has rendered (its steps' renders summed).
    mapper_renders: Option<RenderCounters>,
    /// BA iterations and the forward renders of the BA calls, over the run.
    pub ba_iterations: u64,
    pub ba_view_renders: u64,
}

impl Default for StageClock {
    fn default() -> Self {
        Self {
            current: Stage::Prepare,
            since: Instant::now(),
            mark: None,
            frame: StageBreakdown::default(),
            in_frame: false,
            mapper_renders: Some(RenderCounters::with_pairs()),
            ba_iterations: 0,
            ba_view_renders: 0,
        }
    }
}

impl StageClock {
    /// Starts a frame whose preparation began at `since`.
    pub fn begin(&mut self, since: Instant, raster: &dyn Rasterizer) {
        self.frame = StageBreakdown::default();
        self.in_frame = true;
        self.current = Stage::Prepare;
        self.since = since;
        self.mark = raster.counters();
    }

    /// Closes the current stage (its time and renders so far) and enters `stage`.
    pub fn enter(&mut self, stage: Stage, raster: &dyn Rasterizer) {
        let now = Instant::now();
        let seconds = now.duration_since(self.since).as_secs_f64();
        let counters = raster.counters();
        let (forward, backward) = match (self.mark, counters) {
            (Some(a), Some(b)) => {
                let d = b - a;
                (d.forward_calls, d.backward_calls)
            }
            _ => (0, 0),
        };
        self.frame.add(self.current, seconds, forward, backward);
        self.current = stage;
        self.since = now;
        self.mark = counters;
    }

    /// Closes the frame and returns where its time went.
    pub fn finish(&mut self, raster: &dyn Rasterizer) -> StageBreakdown {
        self.enter(Stage::Prepare, raster);
        self.in_frame = false;
        std::mem::take(&mut self.frame)
    }

    /// Splits a tracking call that was timed as [`Stage::Refine`] (call this after leaving it)
    /// by the tracker's own timings: the front end, the prior (render at `k-1` and PnP) and the
    /// final render (the keyframe policy's touched counts and median depth) move out; the rest
    /// (refinement, gate, state update) stays. Renders: the final render is one forward
    /// (keyframe decision), the prior render one forward when it ran; the rest is the
    /// refinement's.
    pub fn split_track(&mut self, t: &TrackStageTimings) {
        let f = &mut self.frame;
        f.move_seconds(Stage::Refine, Stage::FrontEnd, t.front_end_s);
        f.move_seconds(Stage::Refine, Stage::Prior, t.prior_render_s + t.pnp_s);
        f.move_seconds(Stage::Refine, Stage::KeyframeDecision, t.final_render_s);
        f.move_renders(Stage::Refine, Stage::KeyframeDecision, 1, 0);
        if t.prior_render_s > 0.0 {
            f.move_renders(Stage::Refine, Stage::Prior, 1, 0);
        }
    }

    /// Attributes a mapper step to the current frame. `inline`: it ran inside the frame's
    /// current stage, [`Stage::Insertion`], whose time its BA and densification parts move out
    /// of; otherwise (the mapper's thread) its times are added beside the frame's own.
    pub fn attribute_mapper(&mut self, s: &MapperStages, inline: bool, raster: &dyn Rasterizer) {
        if inline {
            // Close the span the step ran in, so that its parts can move out of it.
            self.enter(self.current, raster);
            let f = &mut self.frame;
            f.move_seconds(
                Stage::Insertion,
                Stage::BundleAdjustment,
                s.bundle_adjustment_s,
            );
            f.move_seconds(Stage::Insertion, Stage::DensifyPrune, s.densify_prune_s);
            self.count_mapper(s);
        } else {
            let mut f = std::mem::take(&mut self.frame);
            self.add_detached(&mut f, s);
            self.frame = f;
        }
    }

    /// A mapper step that ran on its own thread and was collected outside a frame: its stages.
    pub fn attribute_detached(&mut self, s: &MapperStages) -> StageBreakdown {
        let mut f = StageBreakdown::default();
        self.add_detached(&mut f, s);
        f
    }

    fn add_detached(&mut self, f: &mut StageBreakdown, s: &MapperStages) {
        f.add(Stage::Insertion, s.insertion_s, 0, 0);
        f.add(Stage::BundleAdjustment, s.bundle_adjustment_s, 0, 0);
        f.add(Stage::DensifyPrune, s.densify_prune_s, 0, 0);
        std::mem::swap(f, &mut self.frame);
        self.count_mapper(s);
        std::mem::swap(f, &mut self.frame);
    }

    /// The step's renders (into the current frame) and counts.
    fn count_mapper(&mut self, s: &MapperStages) {
        for (stage, renders) in [
            (Stage::Insertion, s.insertion_renders),
            (Stage::BundleAdjustment, s.bundle_adjustment_renders),
        ] {
            if let Some(r) = renders {
                self.frame
                    .add(stage, 0.0, r.forward_calls, r.backward_calls);
            }
            match (&mut self.mapper_renders, renders) {
                (Some(total), Some(r)) => *total += r,
                (total, _) => *total = None,
            }
        }
        self.ba_iterations += s.ba_iterations;
        self.ba_view_renders += s.ba_view_renders;
    }

    /// The final colour refinement (run after the last frame): its stage, and its renders
    /// into the mapper's totals.
    pub fn attribute_refinement(
        &mut self,
        seconds: f64,
        renders: Option<RenderCounters>,
    ) -> StageBreakdown {
        let mut f = StageBreakdown::default();
        let (forward, backward) = renders.map_or((0, 0), |r| (r.forward_calls, r.backward_calls));
        f.add(Stage::FinalRefinement, seconds, forward, backward);
        match (&mut self.mapper_renders, renders) {
            (Some(total), Some(r)) => *total += r,
            (total, _) => *total = None,
        }
        f
    }

    /// Whether a frame is being timed ([`StageClock::begin`] .. [`StageClock::finish`]).
    pub fn in_frame(&self) -> bool {
        self.in_frame
    }

    /// Everything the mapper's rasterizer rendered so far (`None`: it does not count).
    pub fn mapper_renders(&self) -> Option<RenderCounters> {
        self.mapper_renders
    }
}
