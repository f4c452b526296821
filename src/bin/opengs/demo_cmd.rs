//! `opengs demo`: the embedded default end to end — the synthetic street, the geometric front end,
//! the automatic backend (a real GPU if present, else the CPU rasterizer) — and its ATE and PSNR.
//! Needs no GPU, no model file and no network (`--lpips PATH` adds LPIPS with a model file).

use std::path::PathBuf;

use opengs_slam::experiment::compute_metrics;

use crate::{report, run_cmd};

/// Arguments of `opengs demo`.
#[derive(clap::Args, Debug)]
pub struct DemoArgs {
    /// Output directory for the report.
    #[arg(long, default_value = "opengs-demo")]
    out: PathBuf,
    /// Frames of the synthetic street (10 Hz; the turn starts after ~30 frames).
    #[arg(long, default_value_t = 40)]
    frames: usize,
    /// Frame size, WxH.
    #[arg(long, default_value = "320x192")]
    size: String,
    /// Preset (ci is sized for a few minutes on 2 cores).
    #[arg(long, default_value = "ci")]
    preset: String,
    /// An LPIPS ONNX model (e.g. ../shared/models/lpips_alex.onnx) to score the evaluation
    /// frames with; needs the cargo feature `onnx` and ONNX Runtime (ORT_DYLIB_PATH).
    #[arg(long, value_name = "PATH")]
    lpips: Option<PathBuf>,
}

/// Runs the subcommand.
pub fn run(args: DemoArgs) -> crate::anyhow_like::Result {
    let run_args = run_cmd::RunArgs {
        dataset: "synthetic".into(),
        format: None,
        out: args.out.clone(),
        config: None,
        preset: args.preset,
        frames: None,
        frontend: Some("geometric".into()),
        backend: Some("auto".into()),
        poses: None,
        resolution_scale: None,
        async_mapping: false,
        rate_hz: None,
        camera_height: None,
        synthetic_frames: args.frames,
        scene: None,
        route: None,
        synthetic_size: args.size,
        eval_stride: 1,
        test_every: 8,
        eval_scale: None,
        lpips: args.lpips,
    };
    let lpips = run_cmd::load_lpips(run_args.lpips.as_deref())?;
    let source = run_cmd::open_source(&run_args)?;
    let config = run_cmd::build_config(&run_args, source.sequence())?;
    let options = opengs_slam::experiment::RunOptions {
        test_every: run_args.test_every,
        lpips,
        ..opengs_slam::experiment::RunOptions::default()
    };
    let outcome = run_cmd::execute(&source, &config, &options)?;
    let metrics = compute_metrics(&outcome, outcome.mean_lpips().map(|(m, _)| m))?;
    report::write_all(&args.out, source.sequence(), &outcome, &metrics)?;
    run_cmd::print_summary(&metrics, &args.out);
    Ok(())
}
