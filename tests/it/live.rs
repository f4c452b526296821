//! Live use: frames pushed at a camera's rate with the mapper on its own thread. The run keeps
//! to its clock (it never pushes a frame before it is due), `metrics.json` `live` reports the
//! push latency and the keyframes a busy mapper cost, and an inline run never counts one.

use opengs_slam::experiment::{RunOptions, compute_metrics, run_sequence};
use opengs_slam::system::SlamConfig;

use crate::system::{camera_of, street};

#[test]
fn a_paced_asynchronous_run_keeps_its_clock_and_counts_keyframes_lost_to_a_busy_mapper() {
    let seq = street(10, 96, 64);
    let mut config = SlamConfig::preset("ci", camera_of(&seq)).unwrap();
    config.runtime.async_mapping = true;
    config.runtime.deterministic = false;
    let hz = 50.0;
    let options = RunOptions {
        pace_hz: Some(hz),
        ..RunOptions::default()
    };
    let run = run_sequence(&seq, &config, &options, None, &mut |_| {}).unwrap();
    let m = compute_metrics(&run, None).unwrap();
    eprintln!("live: {:?}", m.live);
    let pacing = run.pacing.expect("a paced run reports its pacing");
    assert_eq!(pacing.hz, hz);
    // Frame k is pushed no earlier than k / hz after the first: the pushes after the first,
    // plus the waits, span at least (n - 1) / hz.
    let pushes_s: f64 = run.frames[1..].iter().map(|f| f.push_ms / 1e3).sum();
    let n = run.frames.len() as f64;
    assert!(
        pushes_s + pacing.idle_seconds + run.frames[0].push_ms / 1e3 >= (n - 1.0) / hz * 0.999,
        "pushes {pushes_s:.3} s + idle {:.3} s < {:.3} s",
        pacing.idle_seconds,
        (n - 1.0) / hz
    );
    let live = m.live;
    assert!(live.async_mapping);
    assert_eq!(live.pace_hz, Some(hz));
    let latency = live.latency_ms.expect("latency of 10 pushes");
    assert!(latency.p50 <= latency.p90 && latency.p90 <= latency.p99 && latency.p99 <= latency.max);
    // A keyframe's bundle adjustment (hundreds of renders) outlasts the 20 ms between frames
    // on any machine, and the synthetic street moves enough for the policy to want keyframes
    // while it runs.
    assert!(
        live.keyframes_refused_mapper_busy > 0,
        "no keyframe refused for a busy mapper at {hz} Hz: {live:?}"
    );
    let wanted = live.keyframes as u64 + live.keyframes_refused_mapper_busy;
    assert!(
        (live.refused_fraction - live.keyframes_refused_mapper_busy as f64 / wanted as f64).abs()
            < 1e-12
    );
    let bad = RunOptions {
        pace_hz: Some(f64::NAN),
        ..RunOptions::default()
    };
    let err = run_sequence(&seq, &config, &bad, None, &mut |_| {}).unwrap_err();
    assert!(err.to_string().contains("pace_hz"), "{err}");
}
