//! `frames.csv`: one row per pushed frame of a run with what its pose rests on (the tracking
//! layer's [`FrameDiagnostics`](crate::tracking::FrameDiagnostics)) beside its step lengths
//! against the ground truth ([`frame_steps`]), so that a bad stretch of a trajectory can be traced
//! to the frames and the decisions (prior, PnP support, gate) behind it.
//!
//! # Columns
//! `index`, `source_index` (the frame's position in the run and in the recording),
//! `timestamp_s`, `state` (the final [`FrameState`](crate::system::FrameState) name), `keyframe`
//! (0/1, final), `prior_source` (`map_pnp`, `pointmap_pnp`, `constant_velocity`,
//! `constant_position` for tracked frames; `init`, `init_two_view`, `blind`, `external`, or
//! `tracked` for a tracked frame whose tracking failed), `pnp_inliers`, `pnp_candidates` (points
//! lifted for PnP), `pnp_from_landmarks` (of those, from the landmarks), `pnp_inlier_coverage` (fraction of an 8x6 image grid's cells holding an
//! inlier), `pnp_failure` (the reason, quoted), then lengths in map units between camera
//! centres: `pnp_step`, `predicted_step` (the constant-velocity prediction), `tracked_step` (the
//! gate's pose) - all three from frame `k-1`'s pose as the tracker held it - and `final_step`
//! (between the final poses of this frame and the previous one, as the trajectory files have
//! them); `true_step_m` (the ground truth's from the previous frame with ground truth, metres),
//! `step_ratio` (the estimate's step over the same frames, times the run's Sim(3) scale, over
//! `true_step_m`: `final_step` scaled over the true step wherever every frame has ground truth;
//! the per-step value `metrics.json` `step_scale_ratio` summarises),
//! `gate_verdict` (`accepted`, `prior_kept`, `lost`), `gate_reason`,
//! `gate_translation_deviation` and `gate_translation_limit` (map units), `refine_iterations`,
//! `cost_before` and `cost_after` (the photometric cost at the prior and at the refined pose),
//! `push_ms`, `gaussians` (after the frame) and `second_hypothesis` (1 where the motion
//! model's prediction replaced a rejected weak PnP prior). A cell is empty where the value does not exist
//! for the frame (no PnP before the map, no ratio without ground truth).

use std::fmt::Write as _;

use super::metrics::frame_steps;
use super::run::RunOutcome;

/// The header line of `frames.csv` (module docs), without its newline.
pub const FRAMES_CSV_HEADER: &str = "index,source_index,timestamp_s,state,keyframe,prior_source,\
pnp_inliers,pnp_candidates,pnp_from_landmarks,pnp_inlier_coverage,pnp_failure,pnp_step,predicted_step,tracked_step,\
final_step,true_step_m,step_ratio,gate_verdict,gate_reason,gate_translation_deviation,\
gate_translation_limit,refine_iterations,cost_before,cost_after,push_ms,gaussians,second_hypothesis";

/// `frames.csv` of `run` (module docs): the header and one line per frame, in push order.
pub fn frames_csv(run: &RunOutcome) -> String {
    let steps = frame_steps(run);
    let mut s = String::with_capacity(256 * (run.frames.len() + 1));
    s.push_str(FRAMES_CSV_HEADER);
    s.push('\n');
    for (f, step) in run.frames.iter().zip(&steps) {
        let d = &f.diagnostics;
        let cells: [String; 27] = [
            f.index.to_string(),
            f.source_index.to_string(),
            format!("{:.6}", f.result.timestamp.as_secs_f64()),
            f.result.state.name().to_string(),
            u8::from(f.result.is_keyframe).to_string(),
            d.source_name().to_string(),
            opt(d.pnp_inliers),
            opt(d.pnp_candidates),
            opt(d.pnp_from_landmarks),
            opt(d.pnp_inlier_coverage),
            d.pnp_failure.as_deref().map(quoted).unwrap_or_default(),
            opt(d.pnp_step),
            opt(d.predicted_step),
            opt(d.tracked_step),
            opt(step.final_step),
            opt(step.true_step_m),
            opt(step.step_ratio),
            d.gate_verdict().unwrap_or_default().to_string(),
            d.gate_reason
                .map(|r| r.name())
                .unwrap_or_default()
                .to_string(),
            opt(d.gate_translation_deviation),
            opt(d.gate_translation_limit),
            opt(d.refine_iterations),
            opt(d.cost_before),
            opt(d.cost_after),
            format!("{:.3}", f.push_ms),
            f.gaussians.to_string(),
            opt(d.second_hypothesis.map(u8::from)),
        ];
        let _ = writeln!(s, "{}", cells.join(","));
    }
    s
}

/// A value's cell, empty for `None` (floats in Rust's shortest round-trip form).
fn opt<T: std::fmt::Display>(v: Option<T>) -> String {
    v.map(|v| v.to_string()).unwrap_or_default()
}

/// A free-text cell: in double quotes with inner quotes doubled (RFC 4180), line breaks as
/// spaces so that every frame stays one line.
fn quoted(text: &str) -> String {
    let one_line: String = text
        .chars()
        .map(|c| if c == '\n' || c == '\r' { ' ' } else { c })
        .collect();
    format!("\"{}\"", one_line.replace('"', "\"\""))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cells_are_empty_for_none_and_text_is_quoted() {
        assert_eq!(opt::<usize>(None), "");
        assert_eq!(opt(Some(0.25)), "0.25");
        assert_eq!(quoted("a, \"b\"\nc"), "\"a, \"\"b\"\" c\"");
        assert_eq!(FRAMES_CSV_HEADER.split(',').count(), 27);
    }
}
