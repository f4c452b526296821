//! GPU-side stage timing with timestamp queries (`Features::TIMESTAMP_QUERY`).
//!
//! With profiling on, every compute pass of a rasterizer call writes a timestamp when it begins
//! and when it ends ([`wgpu::ComputePassTimestampWrites`]); after the call the query set is
//! resolved and read back once, and the pass durations are summed per stage. The query set and
//! its two buffers are created once and only replaced when a call needs more passes than they
//! hold, so a profiled steady state creates no GPU objects.
//!
//! Timestamps measure the device's time inside the passes only: the buffer clears and copies
//! recorded between passes, the gaps between submissions and the host's waits are not in them.

use super::GpuContext;
use super::buffers::Readback;
use crate::error::{Error, Result};

/// The stage names a [`GpuStageTimings`] reports (the rasterizer's own pass grouping).
pub mod stage {
    /// Per-Gaussian projection to splats and tile rectangles (`project`).
    pub const PROJECT: &str = "project";
    /// The scan of the per-Gaussian tile counts and the intersection count (`finalize`).
    pub const PREFIX_SUM: &str = "prefix sum";
    /// Key emission (`emit`) and the depth-to-tile key swap (`tile_keys`).
    pub const KEYS: &str = "keys";
    /// The two stable radix sorts (depth, then tile).
    pub const SORT: &str = "sort";
    /// Each tile's range in the sorted keys (`tile_ranges`).
    pub const RANGES: &str = "ranges";
    /// Per-tile compositing (`rasterize`).
    pub const RASTERIZE: &str = "rasterize";
    /// Per-tile reverse compositing (`rasterize_backward`).
    pub const BACKWARD: &str = "backward";
    /// Chaining the screen-space gradients to the parameters and the twist (`project_backward`).
    pub const PROJECTION_BACKWARD: &str = "projection backward";
    /// Per-Gaussian twist rows and per-tile normal equations (`twist_rows`, `normal_equations`).
    pub const NORMAL_EQUATIONS: &str = "normal equations";
    /// The fixed-order sums of the twist, background and `J^T W J` partials (`reduce`).
    pub const REDUCTIONS: &str = "reductions";
}

/// Which rasterizer call a [`GpuStageTimings`] measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GpuCall {
    /// [`crate::render::Rasterizer::forward`].
    Forward,
    /// [`crate::render::Rasterizer::backward`].
    Backward,
}

/// The device time of one stage of a call.
#[derive(Debug, Clone, PartialEq)]
pub struct GpuStageTime {
    /// One of the names in [`stage`].
    pub name: &'static str,
    /// Compute passes the stage ran.
    pub passes: u32,
    /// Summed pass durations in milliseconds; `None` when a pass's end timestamp preceded its
    /// beginning (counter wrap or reset) or both read zero (never written), so no honest
    /// figure exists.
    pub ms: Option<f64>,
}

/// Device-side stage times of the last profiled rasterizer call.
#[derive(Debug, Clone, PartialEq)]
pub struct GpuStageTimings {
    /// The call measured.
    pub call: GpuCall,
    /// Stages in the order they first ran.
    pub stages: Vec<GpuStageTime>,
    /// Sum of the measured stages' times, in milliseconds (stages with `ms == None` are left
    /// out; see [`GpuStageTimings::complete`]).
    pub total_ms: f64,
    /// Nanoseconds per timestamp tick the queue reported.
    pub ns_per_tick: f64,
}

impl GpuStageTimings {
    /// The time of stage `name` in milliseconds, if it ran and was measured.
    pub fn stage_ms(&self, name: &str) -> Option<f64> {
        self.stages
            .iter()
            .find(|s| s.name == name)
            .and_then(|s| s.ms)
    }

    /// Whether every stage was measured (so `total_ms` covers all timed passes).
    pub fn complete(&self) -> bool {
        self.stages.iter().all(|s| s.ms.is_some())
    }
}

/// Queries per compute pass (beginning and end).
const QUERIES_PER_PASS: u32 = 2;
/// Bytes of one resolved query.
const QUERY_BYTES: u64 = wgpu::QUERY_SIZE as u64;

/// The timestamp query set of one rasterizer, its resolve buffer, and the passes of the call in
/// progress.
pub(crate) struct GpuTimer {
    enabled: bool,
    query_set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    /// Passes the query set holds.
    capacity: u32,
    /// Stage of each pass of the current call, in query order.
    passes: Vec<&'static str>,
    /// Passes the current call wanted beyond `capacity` (they ran untimed).
    overflow: u32,
    ticks: Vec<u64>,
    last: Option<GpuStageTimings>,
    /// The stage list of an earlier result, reused so profiled calls do not allocate.
    spare: Vec<GpuStageTime>,
}

/// A query set with room for `passes` passes and its resolve buffer.
fn create(ctx: &GpuContext, passes: u32) -> Result<(wgpu::QuerySet, wgpu::Buffer)> {
    let count = passes * QUERIES_PER_PASS;
    if count > wgpu::QUERY_SET_MAX_QUERIES {
        return Err(Error::BudgetExceeded {
            what: "timestamp queries of one rasterizer call".into(),
            requested: u64::from(count),
            limit: u64::from(wgpu::QUERY_SET_MAX_QUERIES),
        });
    }
    ctx.scoped("allocating the timestamp query set", || {
        let query_set = ctx.device().create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("raster timestamps"),
            ty: wgpu::QueryType::Timestamp,
            count,
        });
        let resolve = ctx.device().create_buffer(&wgpu::BufferDescriptor {
            label: Some("raster timestamps resolve"),
            size: u64::from(count) * QUERY_BYTES,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        Ok((query_set, resolve))
    })
}

impl GpuTimer {
    /// A disabled timer with room for `passes` passes per call; `Error::Unsupported` when the
    /// device has no timestamp queries.
    pub(crate) fn new(ctx: &GpuContext, passes: u32) -> Result<Self> {
        let caps = ctx.capabilities();
        if !caps.timestamp_queries {
            return Err(Error::Unsupported(format!(
                "GPU stage timing on '{}': the device has no timestamp queries \
                 (Features::TIMESTAMP_QUERY)",
                caps.adapter_name
            )));
        }
        let passes = passes.max(1);
        let (query_set, resolve) = create(ctx, passes)?;
        Ok(GpuTimer {
            enabled: false,
            query_set,
            resolve,
            capacity: passes,
            passes: Vec::with_capacity(passes as usize),
            overflow: 0,
            ticks: Vec::with_capacity((passes * QUERIES_PER_PASS) as usize),
            last: None,
            spare: Vec::new(),
        })
    }

    pub(crate) fn enabled(&self) -> bool {
        self.enabled
    }

    /// Switches timing on or off; either way forgets the last call's timings.
    pub(crate) fn set_enabled(&mut self, on: bool) {
        self.enabled = on;
        self.forget_last();
    }

    fn forget_last(&mut self) {
        if let Some(last) = self.last.take() {
            self.spare = last.stages;
        }
    }

    /// Starts a call that runs about `passes` compute passes: grows the query set when it is
    /// smaller (no call is in flight: every call reads its timestamps back before it returns)
    /// and forgets the previous call's timings.
    pub(crate) fn begin_call(&mut self, ctx: &GpuContext, passes: u32) -> Result<()> {
        self.forget_last();
        self.passes.clear();
        self.overflow = 0;
        if passes > self.capacity {
            let grown = passes.max(self.capacity.saturating_mul(2));
            let (query_set, resolve) = create(ctx, grown)?;
            self.query_set = query_set;
            self.resolve = resolve;
            self.capacity = grown;
            tracing::debug!(passes = grown, "timestamp query set grown");
        }
        Ok(())
    }

    /// The timestamp writes of the next compute pass, which belongs to stage `name`; `None`
    /// (an untimed pass) when the query set is full.
    pub(crate) fn writes(
        &mut self,
        name: &'static str,
    ) -> Option<wgpu::ComputePassTimestampWrites<'_>> {
        let pass = self.passes.len() as u32;
        if pass >= self.capacity {
            self.overflow += 1;
            return None;
        }
        self.passes.push(name);
        Some(wgpu::ComputePassTimestampWrites {
            query_set: &self.query_set,
            beginning_of_pass_write_index: Some(pass * QUERIES_PER_PASS),
            end_of_pass_write_index: Some(pass * QUERIES_PER_PASS + 1),
        })
    }

    /// Resolves and reads back the current call's timestamps (after its last submission) and
    /// keeps them as the last timings. A call that overflowed the query set keeps none (a
    /// partial total would understate it) and grows the set for the next call.
    pub(crate) fn finish_call(
        &mut self,
        ctx: &GpuContext,
        readback: &mut Readback,
        call: GpuCall,
    ) -> Result<()> {
        if self.overflow > 0 {
            tracing::debug!(
                untimed_passes = self.overflow,
                "timestamp query set too small for this call; no timings kept"
            );
            let wanted = self.capacity + self.overflow;
            self.begin_call(ctx, wanted)?;
            return Ok(());
        }
        let queries = self.passes.len() as u32 * QUERIES_PER_PASS;
        self.ticks.clear();
        self.ticks.resize(queries as usize, 0);
        if queries > 0 {
            ctx.scoped("resolving timestamps", || {
                let mut encoder =
                    ctx.device()
                        .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                            label: Some("raster timestamps"),
                        });
                encoder.resolve_query_set(&self.query_set, 0..queries, &self.resolve, 0);
                ctx.queue().submit([encoder.finish()]);
                Ok(())
            })?;
            readback.read_into(ctx, &self.resolve, 0, &mut self.ticks)?;
        }
        let ns_per_tick = f64::from(ctx.queue().get_timestamp_period());
        let mut timings = GpuStageTimings {
            call,
            stages: std::mem::take(&mut self.spare),
            total_ms: 0.0,
            ns_per_tick,
        };
        accumulate(&self.passes, &self.ticks, ns_per_tick, &mut timings);
        self.last = Some(timings);
        Ok(())
    }

    /// The last completed call's timings.
    pub(crate) fn last(&self) -> Option<&GpuStageTimings> {
        self.last.as_ref()
    }
}

/// The compute passes of one command encoder's stages: a single pass labelled `label` when
/// timing is off (exactly what an untimed call records), one timed pass per run of consecutive
/// work of one stage when it is on. Splitting a pass changes no result: wgpu orders storage
/// accesses between dispatches the same way within a pass and across passes.
///
/// The current pass does not borrow the encoder (`forget_lifetime`), so it must end (drop this,
/// or call [`StagePasses::end`]) before the encoder records anything else or finishes.
pub(crate) struct StagePasses<'t> {
    label: &'static str,
    timer: Option<&'t mut GpuTimer>,
    pass: Option<wgpu::ComputePass<'static>>,
    current: &'static str,
}

impl<'t> StagePasses<'t> {
    /// Passes labelled `label`, timed by `timer` when it is enabled.
    pub(crate) fn new(label: &'static str, timer: Option<&'t mut GpuTimer>) -> Self {
        StagePasses {
            label,
            timer: timer.filter(|t| t.enabled),
            pass: None,
            current: "",
        }
    }

    /// The pass to record work of stage `name` in: the current one, unless timing is on and
    /// the current pass belongs to another stage (then that pass ends and a timed one begins).
    pub(crate) fn stage(
        &mut self,
        encoder: &mut wgpu::CommandEncoder,
        name: &'static str,
    ) -> &mut wgpu::ComputePass<'static> {
        if self.timer.is_some() && self.current != name {
            // Ends the previous stage's pass before the encoder begins the next one.
            self.pass = None;
        }
        let (timer, current, label) = (&mut self.timer, &mut self.current, self.label);
        self.pass.get_or_insert_with(|| {
            *current = name;
            let (label, timestamp_writes) = match timer.as_deref_mut() {
                Some(timer) => (name, timer.writes(name)),
                None => (label, None),
            };
            encoder
                .begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some(label),
                    timestamp_writes,
                })
                .forget_lifetime()
        })
    }

    /// Ends the current pass.
    pub(crate) fn end(self) {}
}

/// Sums the durations of the passes (`stages[i]` ran pass `i`, timed by `ticks[2 i]` and
/// `ticks[2 i + 1]`) per stage into `out`.
fn accumulate(stages: &[&'static str], ticks: &[u64], ns_per_tick: f64, out: &mut GpuStageTimings) {
    out.stages.clear();
    for (&name, pair) in stages.iter().zip(ticks.chunks_exact(2)) {
        let (begin, end) = (pair[0], pair[1]);
        // end < begin: the counter wrapped or was reset between the writes; 0 and 0: the
        // driver wrote nothing. Neither gives a duration.
        let ms = (end >= begin && end != 0).then(|| (end - begin) as f64 * ns_per_tick * 1e-6);
        match out.stages.iter_mut().find(|s| s.name == name) {
            Some(s) => {
                s.passes += 1;
                s.ms = s.ms.zip(ms).map(|(a, b)| a + b);
            }
            None => out.stages.push(GpuStageTime {
                name,
                passes: 1,
                ms,
            }),
        }
    }
    out.total_ms = out.stages.iter().filter_map(|s| s.ms).sum();
}

#[cfg(test)]
mod tests {
    use super::*;

    fn timings(stages: &[&'static str], ticks: &[u64], ns_per_tick: f64) -> GpuStageTimings {
        let mut t = GpuStageTimings {
            call: GpuCall::Forward,
            stages: Vec::new(),
            total_ms: f64::NAN,
            ns_per_tick,
        };
        accumulate(stages, ticks, ns_per_tick, &mut t);
        t
    }

    #[test]
    fn passes_of_one_stage_add_up_in_milliseconds() {
        let t = timings(
            &[stage::PROJECT, stage::SORT, stage::SORT],
            &[100, 1100, 2000, 2500, 3000, 4500],
            2.0,
        );
        assert_eq!(t.stages.len(), 2);
        assert_eq!(t.stages[0].name, stage::PROJECT);
        assert_eq!(t.stages[0].passes, 1);
        assert!((t.stage_ms(stage::PROJECT).unwrap() - 2e-3).abs() < 1e-15);
        assert_eq!(t.stages[1].passes, 2);
        assert!((t.stage_ms(stage::SORT).unwrap() - 4e-3).abs() < 1e-15);
        assert!((t.total_ms - 6e-3).abs() < 1e-15);
        assert!(t.complete());
        assert_eq!(t.stage_ms(stage::RASTERIZE), None);
    }

    #[test]
    fn wrapped_or_unwritten_passes_give_no_figure() {
        // The second sort pass ends before it begins (wrap); the keys pass reads zeros.
        let t = timings(
            &[stage::SORT, stage::SORT, stage::KEYS, stage::RANGES],
            &[10, 20, u64::MAX - 5, 3, 0, 0, 40, 40],
            1.0,
        );
        assert_eq!(t.stage_ms(stage::SORT), None);
        assert_eq!(t.stage_ms(stage::KEYS), None);
        // A zero-length pass is a real measurement.
        assert_eq!(t.stage_ms(stage::RANGES), Some(0.0));
        assert!(!t.complete());
        assert_eq!(t.total_ms, 0.0);
    }
}
