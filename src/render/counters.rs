//! What a rasterizer has done since it was made: calls, wall time and work per pass. The
//! pipeline reads them before and after a stage and attributes the difference to the stage
//! (the stages themselves know nothing of it).

use std::ops::Sub;

/// Cumulative counts of one rasterizer instance ([`super::Rasterizer::counters`]). Only
/// successful calls count. A figure the backend cannot measure exactly is `None`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RenderCounters {
    /// Forward passes.
    pub forward_calls: u64,
    /// Backward passes.
    pub backward_calls: u64,
    /// Wall time of the forward passes (validation excluded), seconds.
    pub forward_seconds: f64,
    /// Wall time of the backward passes, seconds.
    pub backward_seconds: f64,
    /// Pixel-Gaussian pairs the forward compositing visited: per pixel, the entries of its
    /// tile's depth-ordered list up to and including its last composited Gaussian (the per-pixel
    /// loop of the 3DGS kernel), summed over pixels and passes.
    pub forward_pairs: Option<u64>,
    /// The same for the backward passes, over the pixels with a non-zero upstream gradient.
    pub backward_pairs: Option<u64>,
    /// Gaussian-tile intersections (the per-tile lists' lengths) of the forward passes.
    pub tile_intersections: Option<u64>,
}

impl RenderCounters {
    /// Counts of a backend that measures calls and seconds but not the work per pass.
    pub fn calls_only() -> Self {
        Self::default()
    }

    /// Counts of a backend that measures everything (the pair counts start at 0).
    pub fn with_pairs() -> Self {
        Self {
            forward_pairs: Some(0),
            backward_pairs: Some(0),
            tile_intersections: Some(0),
            ..Self::default()
        }
    }

    /// Adds one successful forward of `seconds` that visited `pairs` pairs over
    /// `intersections` tile intersections (`None`: not measured).
    pub fn record_forward(&mut self, seconds: f64, pairs: Option<u64>, intersections: Option<u64>) {
        self.forward_calls += 1;
        self.forward_seconds += seconds;
        add_known(&mut self.forward_pairs, pairs);
        add_known(&mut self.tile_intersections, intersections);
    }

    /// Adds one successful backward of `seconds` that visited `pairs` pairs.
    pub fn record_backward(&mut self, seconds: f64, pairs: Option<u64>) {
        self.backward_calls += 1;
        self.backward_seconds += seconds;
        add_known(&mut self.backward_pairs, pairs);
    }
}

/// A count that stays known only while every addition is known.
fn add_known(total: &mut Option<u64>, v: Option<u64>) {
    *total = match (*total, v) {
        (Some(t), Some(v)) => Some(t + v),
        _ => None,
    };
}

impl Sub for RenderCounters {
    type Output = RenderCounters;

    /// What happened between two readings of the same rasterizer (`self` the later one).
    fn sub(self, earlier: RenderCounters) -> RenderCounters {
        let diff = |a: Option<u64>, b: Option<u64>| match (a, b) {
            (Some(a), Some(b)) => Some(a.saturating_sub(b)),
            _ => None,
        };
        RenderCounters {
            forward_calls: self.forward_calls.saturating_sub(earlier.forward_calls),
            backward_calls: self.backward_calls.saturating_sub(earlier.backward_calls),
            forward_seconds: (self.forward_seconds - earlier.forward_seconds).max(0.0),
            backward_seconds: (self.backward_seconds - earlier.backward_seconds).max(0.0),
            forward_pairs: diff(self.forward_pairs, earlier.forward_pairs),
            backward_pairs: diff(self.backward_pairs, earlier.backward_pairs),
            tile_intersections: diff(self.tile_intersections, earlier.tile_intersections),
        }
    }
}

impl std::ops::AddAssign for RenderCounters {
    /// Sums the counts of two rasterizers (or two spans); an unknown figure stays unknown.
    fn add_assign(&mut self, other: RenderCounters) {
        self.forward_calls += other.forward_calls;
        self.backward_calls += other.backward_calls;
        self.forward_seconds += other.forward_seconds;
        self.backward_seconds += other.backward_seconds;
        add_known(&mut self.forward_pairs, other.forward_pairs);
        add_known(&mut self.backward_pairs, other.backward_pairs);
        add_known(&mut self.tile_intersections, other.tile_intersections);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn differences_and_sums_keep_unknown_figures_unknown() {
        let mut a = RenderCounters::with_pairs();
        a.record_forward(0.5, Some(10), Some(4));
        let before = a;
        a.record_forward(0.25, Some(7), Some(3));
        a.record_backward(1.0, Some(5));
        let d = a - before;
        assert_eq!((d.forward_calls, d.backward_calls), (1, 1));
        assert_eq!((d.forward_pairs, d.backward_pairs), (Some(7), Some(5)));
        assert_eq!(d.tile_intersections, Some(3));
        let mut g = RenderCounters::calls_only();
        g.record_forward(0.1, None, None);
        assert_eq!(g.forward_pairs, None);
        let mut sum = d;
        sum += g;
        assert_eq!(sum.forward_calls, 2);
        assert_eq!(sum.forward_pairs, None);
        // A known count meeting an unknown addition becomes unknown.
        let mut c = RenderCounters::with_pairs();
        c.record_forward(0.1, None, Some(1));
        assert_eq!((c.forward_pairs, c.tile_intersections), (None, Some(1)));
    }
}
