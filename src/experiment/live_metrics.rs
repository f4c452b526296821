//! What live use needs of a run: how long a push takes (the tracking latency a caller sees,
//! mapping included where it runs inline), how many keyframes a busy mapper cost, and whether a
//! paced run ([`super::RunOptions::pace_hz`]) kept up with its camera.

use serde::Serialize;

use super::run::RunOutcome;

/// Percentiles of the push time, milliseconds (nearest rank).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Latency {
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// The longest push.
    pub max: f64,
}

impl Latency {
    /// The percentiles of `ms`; `None` when empty.
    pub fn of(ms: &[f64]) -> Option<Self> {
        if ms.is_empty() {
            return None;
        }
        let mut v = ms.to_vec();
        v.sort_by(f64::total_cmp);
        // Nearest rank: the smallest value with at least p of the samples at or below it.
        let rank = |p: f64| v[((p * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
        Some(Self {
            p50: rank(0.5),
            p90: rank(0.9),
            p99: rank(0.99),
            max: v[v.len() - 1],
        })
    }
}

/// `metrics.json` `live`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LiveMetrics {
    /// Whether mapping ran on its own thread.
    pub async_mapping: bool,
    /// The rate frames were pushed at; `None` (JSON `null`): as fast as the pipeline went.
    pub pace_hz: Option<f64>,
    /// Push time percentiles over every frame.
    pub latency_ms: Option<Latency>,
    /// Frames pushed after the next one was already due (paced runs; else `null`).
    pub frames_late: Option<usize>,
    /// Keyframes made.
    pub keyframes: usize,
    /// Frames the policy would have made keyframes but for the busy mapper.
    pub keyframes_refused_mapper_busy: u64,
    /// `refused / (keyframes + refused)`: the share of wanted keyframes lost to a busy mapper.
    pub refused_fraction: f64,
}

impl LiveMetrics {
    /// The figures of `run`.
    pub fn of(run: &RunOutcome) -> Self {
        let ms: Vec<f64> = run.frames.iter().map(|f| f.push_ms).collect();
        let keyframes = run.keyframes.len();
        let refused = run.status.keyframes_refused_mapper_busy;
        let wanted = keyframes as u64 + refused;
        Self {
            async_mapping: run.config.runtime.async_mapping,
            pace_hz: run.pacing.map(|p| p.hz),
            latency_ms: Latency::of(&ms),
            frames_late: run.pacing.map(|p| p.frames_late),
            keyframes,
            keyframes_refused_mapper_busy: refused,
            refused_fraction: if wanted > 0 {
                refused as f64 / wanted as f64
            } else {
                0.0
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::Latency;

    #[test]
    fn nearest_rank_percentiles_of_known_values() {
        let ms: Vec<f64> = (1..=100).rev().map(f64::from).collect();
        let l = Latency::of(&ms).unwrap();
        assert_eq!((l.p50, l.p90, l.p99, l.max), (50.0, 90.0, 99.0, 100.0));
        let l = Latency::of(&[7.0]).unwrap();
        assert_eq!((l.p50, l.p99, l.max), (7.0, 7.0, 7.0));
        assert!(Latency::of(&[]).is_none());
    }
}
