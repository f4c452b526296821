//! `opengs run`: a dataset (or the synthetic street) through the SLAM system, with a progress bar,
//! and a results directory: trajectories, map, renders, metrics.json, report.md with plots.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use opengs_slam::dataset::synthetic::{
    SyntheticConfig, SyntheticRoute, SyntheticScene, SyntheticStreet,
};
use opengs_slam::dataset::{DatasetFormat, FrameList, Replay, Sequence, open_sequence};
use opengs_slam::experiment::{
    PerceptualDistance, Progress, RunMetrics, RunOptions, RunOutcome, compute_metrics, run_sequence,
};
use opengs_slam::system::{BackendKind, CameraSection, FrontendKind, SlamConfig};

use crate::report;

/// Arguments of `opengs run`.
#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// Dataset directory, or `synthetic` for the embedded synthetic street (or highway, `--scene`).
    pub dataset: String,
    /// Dataset layout (detected when absent).
    #[arg(long)]
    pub format: Option<String>,
    /// Output directory (created if needed).
    #[arg(long, default_value = "opengs-out")]
    pub out: PathBuf,
    /// A TOML config file; the preset is applied first, then the file's keys.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Preset: reference, paper, cpu, ci.
    #[arg(long, default_value = "cpu")]
    pub preset: String,
    /// Replay only the frame indices in this file, re-timestamped uniformly (recorded datasets
    /// and the synthetic scenes; `opengs stride-list` makes variable-stride lists).
    #[arg(long)]
    pub frames: Option<PathBuf>,
    /// Front end: geometric, xfeat:PATH, dust3r:DIR.
    #[arg(long)]
    pub frontend: Option<String>,
    /// Rasterizer: auto, gpu, cpu.
    #[arg(long)]
    pub backend: Option<String>,
    /// `gt`: map with the ground-truth poses instead of tracking (rendering-quality reference).
    #[arg(long)]
    pub poses: Option<String>,
    /// Scales the tracking and mapping resolutions of the preset by this factor.
    #[arg(long)]
    pub resolution_scale: Option<f64>,
    /// Map on a thread of its own, as live use does (results depend on machine load).
    #[arg(long = "async")]
    pub async_mapping: bool,
    /// Push the frames at this rate (Hz), as a camera delivers them: with `--async`, the live-use
    /// figures in `metrics.json` `live` (push latency, keyframes refused for a busy mapper).
    #[arg(long, value_name = "HZ")]
    pub rate_hz: Option<f64>,
    /// The camera's height above the road in metres, or `dataset` for the height the dataset
    /// documents (KITTI 1.65, the synthetic street and highway 1.5): the road plane then makes the
    /// map metric (`camera.height_m`). Absent: the config's (off by default).
    #[arg(long, value_name = "M|dataset")]
    pub camera_height: Option<String>,
    /// The synthetic scene (with `synthetic` as the dataset): `street` (default; town street,
    /// 5-12 m/s) or `highway` (20-30 m/s, open terrain, traffic); see `opengs synth --help`.
    #[arg(long, value_enum)]
    pub scene: Option<crate::synth_cmd::SceneArg>,
    /// The synthetic street's route: `spiral` (default; never comes back), `loop` (a circuit
    /// driven lap after lap, about 790 frames a lap) or `loop-aliased` (two legs look alike).
    #[arg(long, value_enum)]
    pub route: Option<crate::synth_cmd::RouteArg>,
    /// Frames of the synthetic street.
    #[arg(long, default_value_t = 40)]
    pub synthetic_frames: usize,
    /// Size of the synthetic street's frames, WxH.
    #[arg(long, default_value = "320x192")]
    pub synthetic_size: String,
    /// Score every n-th non-keyframe.
    #[arg(long, default_value_t = 1)]
    pub eval_stride: usize,
    /// Hold every N-th frame out of mapping (frames k > 0 with k % N == 0, once the map
    /// exists): tracked, never a keyframe, scored as a test frame at its tracked pose and, with
    /// ground truth, at its true pose (`metrics.json` `test`, `test_true_pose`). 0: none, the
    /// paper's protocol alone (what the measured figures before this option used).
    #[arg(long, default_value_t = 8, value_name = "N")]
    pub test_every: usize,
    /// Score every frame at this fraction of the camera's native size (each side), whatever the
    /// mapping resolution, so that presets and resolution scales compare. Absent: at the mapping
    /// resolution (the measured table's figures).
    #[arg(long, value_name = "F")]
    pub eval_scale: Option<f64>,
    /// An LPIPS ONNX model (e.g. ../shared/models/lpips_alex.onnx) to score the evaluation
    /// frames with; needs the cargo feature `onnx` and ONNX Runtime (ORT_DYLIB_PATH).
    #[arg(long, value_name = "PATH")]
    pub lpips: Option<PathBuf>,
}

/// The sequence a run reads, with the sky masks it knows.
pub enum Source {
    /// A recorded dataset.
    Recorded(Box<dyn Sequence>),
    /// The synthetic street or highway (ground-truth sky masks), whole or through a frame list.
    Synthetic {
        scene: Arc<SyntheticStreet>,
        replay: Option<Replay<Arc<SyntheticStreet>>>,
    },
}

impl Source {
    pub fn sequence(&self) -> &dyn Sequence {
        match self {
            Source::Recorded(s) => s.as_ref(),
            Source::Synthetic {
                replay: Some(r), ..
            } => r,
            Source::Synthetic { scene, .. } => scene.as_ref(),
        }
    }

    /// The ground-truth sky mask of frame `index` of [`Source::sequence`], where one is known.
    pub fn sky_mask(&self, index: usize) -> opengs_slam::Result<Option<Vec<bool>>> {
        match self {
            Source::Recorded(_) => Ok(None),
            Source::Synthetic { scene, replay } => {
                let source_index = match replay {
                    Some(r) => r.info(index)?.source_index,
                    None => index,
                };
                Ok(Some(scene.render(source_index)?.sky_mask()))
            }
        }
    }
}

pub fn open_source(args: &RunArgs) -> Result<Source, Box<dyn std::error::Error>> {
    let source = if args.dataset == "synthetic" {
        let (w, h) = parse_size(&args.synthetic_size)?;
        let scene = Arc::new(SyntheticStreet::new(SyntheticConfig {
            width: w,
            height: h,
            frames: args.synthetic_frames,
            scene: args.scene.map_or(SyntheticScene::Street, Into::into),
            route: args.route.map_or(SyntheticRoute::Spiral, Into::into),
            ..SyntheticConfig::default()
        })?);
        let replay = match &args.frames {
            Some(list) => Some(FrameList::read(list)?.apply(Arc::clone(&scene))?),
            None => None,
        };
        Source::Synthetic { scene, replay }
    } else {
        let format = args
            .format
            .as_deref()
            .map(str::parse::<DatasetFormat>)
            .transpose()?;
        let seq = open_sequence(Path::new(&args.dataset), format)?;
        match &args.frames {
            Some(list) => Source::Recorded(Box::new(FrameList::read(list)?.apply(seq)?)),
            None => Source::Recorded(Box::new(seq)),
        }
    };
    if (args.scene.is_some() || args.route.is_some()) && !matches!(source, Source::Synthetic { .. })
    {
        return Err("--scene and --route apply to the synthetic dataset only".into());
    }
    Ok(source)
}

fn parse_size(s: &str) -> Result<(u32, u32), Box<dyn std::error::Error>> {
    let (w, h) = s
        .split_once('x')
        .ok_or_else(|| format!("size {s:?} is not WxH"))?;
    Ok((w.trim().parse()?, h.trim().parse()?))
}

/// The config of a run: preset for the sequence's camera, then the file, then the flags.
pub fn build_config(
    args: &RunArgs,
    sequence: &dyn Sequence,
) -> Result<SlamConfig, Box<dyn std::error::Error>> {
    let cal = sequence.calibration();
    let camera = CameraSection::new(cal.intrinsics, cal.distortion);
    let mut config = SlamConfig::preset(&args.preset, camera.clone())?;
    if let Some(path) = &args.config {
        config = config.overlaid_with_toml_file(path)?;
        if args.dataset != "synthetic" && config.camera != camera {
            tracing::warn!(
                "the config's [camera] differs from the dataset's calibration; using the config's"
            );
        }
    }
    if let Some(f) = &args.frontend {
        config.tracking.frontend = match f.split_once(':') {
            None if f == "geometric" => FrontendKind::Geometric,
            Some(("xfeat", p)) => FrontendKind::Xfeat { model: p.into() },
            Some(("dust3r", d)) => FrontendKind::Dust3r { dir: d.into() },
            _ => {
                return Err(format!(
                    "--frontend {f:?} is none of geometric, xfeat:PATH, dust3r:DIR"
                )
                .into());
            }
        };
    }
    if let Some(b) = &args.backend {
        config.runtime.backend = match b.as_str() {
            "auto" => BackendKind::Auto,
            "gpu" => BackendKind::Gpu,
            "cpu" => BackendKind::Cpu,
            other => return Err(format!("--backend {other:?} is none of auto, gpu, cpu").into()),
        };
        if config.runtime.backend != BackendKind::Cpu {
            config.runtime.deterministic = false;
        }
    }
    if let Some(s) = args.resolution_scale {
        config.frame.tracking_scale *= s;
        config.frame.mapping_scale *= s;
    }
    if let Some(h) = &args.camera_height {
        config.camera.height_m = Some(if h == "dataset" {
            sequence
                .camera_height_m()
                .ok_or("--camera-height dataset: this dataset documents no camera height")?
        } else {
            h.parse::<f64>()
                .map_err(|e| format!("--camera-height {h:?}: {e}"))?
        });
    }
    if args.async_mapping {
        config.runtime.async_mapping = true;
        config.runtime.deterministic = false;
    } else {
        // `opengs run` maps inline by default: its figures must not depend on machine load.
        config.runtime.async_mapping = false;
    }
    config.validate()?;
    Ok(config)
}

/// Runs the subcommand.
pub fn run(args: RunArgs) -> crate::anyhow_like::Result {
    let lpips = load_lpips(args.lpips.as_deref())?;
    let source = open_source(&args)?;
    let config = build_config(&args, source.sequence())?;
    let gt_poses = match args.poses.as_deref() {
        None => false,
        Some("gt") => true,
        Some(other) => return Err(format!("--poses {other:?}: only `gt` is known").into()),
    };
    let options = RunOptions {
        poses_from_ground_truth: gt_poses,
        eval_stride: args.eval_stride,
        test_every: args.test_every,
        eval_scale: args.eval_scale,
        lpips,
        pace_hz: args.rate_hz,
        ..RunOptions::default()
    };
    let outcome = execute(&source, &config, &options)?;
    let metrics = compute_metrics(&outcome, outcome.mean_lpips().map(|(m, _)| m))?;
    report::write_all(&args.out, source.sequence(), &outcome, &metrics)?;
    print_summary(&metrics, &args.out);
    let scored = metrics.frames_scored + metrics.test.frames;
    if scored < 10 {
        return Err(format!(
            "only {} frames could be scored ({} non-keyframes, {} test frames; at least 10 are \
             needed for image metrics worth reporting); see {}",
            scored,
            metrics.frames_scored,
            metrics.test.frames,
            args.out.join("report.md").display()
        )
        .into());
    }
    Ok(())
}

/// The LPIPS model of `--lpips`, loaded (and its ports checked) before the run so that a bad
/// model fails at once.
pub fn load_lpips(
    path: Option<&Path>,
) -> Result<Option<Arc<dyn PerceptualDistance>>, Box<dyn std::error::Error>> {
    let Some(path) = path else { return Ok(None) };
    #[cfg(feature = "onnx")]
    {
        let model =
            opengs_slam::eval::Lpips::load(path, &opengs_slam::pointmap::OnnxConfig::default())
                .map_err(|e| format!("--lpips {}: {e}", path.display()))?;
        Ok(Some(Arc::new(model)))
    }
    #[cfg(not(feature = "onnx"))]
    {
        Err(format!(
            "--lpips {}: this build lacks the cargo feature `onnx` (LPIPS runs through ONNX \
             Runtime); rebuild with `--features onnx`",
            path.display()
        )
        .into())
    }
}

/// Runs `source` with a progress bar.
pub fn execute(
    source: &Source,
    config: &SlamConfig,
    options: &RunOptions,
) -> Result<RunOutcome, Box<dyn std::error::Error>> {
    let seq = source.sequence();
    let bar = indicatif::ProgressBar::new(seq.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "run {bar:30} {pos}/{len} frames {per_sec} eta {eta} | {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut on_progress = |p: &Progress<'_>| {
        bar.set_position(p.done as u64);
        bar.set_message(format!(
            "{} kf={} gaussians={}",
            p.latest.state.name(),
            p.latest.is_keyframe as u8,
            p.gaussians
        ));
    };
    let sky = |i: usize| source.sky_mask(i);
    let outcome = run_sequence(seq, config, options, Some(&sky), &mut on_progress)?;
    bar.finish_and_clear();
    Ok(outcome)
}

/// One screen of figures.
pub fn print_summary(m: &RunMetrics, out: &Path) {
    let f = |v: Option<f64>, unit: &str| match v {
        Some(x) => format!("{x:.4}{unit}"),
        None => "n/a".into(),
    };
    println!(
        "frames {} (ok {}, weak {}, lost {}, initializing {}, external {}), keyframes {}",
        m.frames,
        m.states.ok,
        m.states.weak,
        m.states.lost,
        m.states.initializing,
        m.states.external,
        m.keyframes
    );
    println!(
        "ATE (Sim3) {}  keyframes {}  constant-velocity baseline {}",
        f(m.ate_all.map(|a| a.rmse), ""),
        f(m.ate_keyframes.map(|a| a.rmse), ""),
        f(m.ate_constant_velocity.map(|a| a.rmse), "")
    );
    if let Some(s) = &m.metric_scale {
        println!(
            "metric scale ({} m camera): {}, {} road planes accepted, {} refused; ATE (SE3, no \
             scale) {}, Sim3 scale {}",
            s.camera_height_m,
            if s.metric { "metric" } else { "not fixed" },
            s.planes_accepted,
            s.planes_refused.values().sum::<u64>(),
            f(m.ate_all_se3.map(|a| a.rmse), ""),
            f(m.ate_all.map(|a| a.scale), "")
        );
    }
    if let Some(true_m) = m.path_length_m {
        println!(
            "path length {true_m:.3} m true, {} m estimated after Sim3 ({:.4} map units); step \
             ratio median {}; per frame: frames.csv",
            f(m.path_length_estimated_sim3_m, ""),
            m.path_length_estimated,
            f(m.step_scale_ratio.map(|r| r.median), "")
        );
    }
    println!(
        "PSNR {} (no sky {})  SSIM {}  on {} non-keyframes",
        f(m.psnr_db, " dB"),
        f(m.psnr_no_sky_db, " dB"),
        f(m.ssim, ""),
        m.frames_scored
    );
    if m.test_every > 0 {
        println!(
            "test frames (every {}th, never mapped): PSNR {} (no sky {})  SSIM {}  LPIPS {}  on \
             {} frames at the tracked pose; at the true pose PSNR {} on {}",
            m.test_every,
            f(m.test.psnr_db, " dB"),
            f(m.test.psnr_no_sky_db, " dB"),
            f(m.test.ssim, ""),
            f(m.test.lpips, ""),
            m.test.frames,
            f(m.test_true_pose.psnr_db, " dB"),
            m.test_true_pose.frames
        );
    }
    if let Some(r) = &m.final_refinement {
        println!(
            "final colour refinement: {} iterations over {} keyframes in {:.1} s{}, loss {:.4} -> \
             {:.4}",
            r.iterations,
            r.keyframes,
            r.seconds,
            if r.stopped_by_time {
                " (time budget)"
            } else {
                ""
            },
            r.first_pass_loss,
            r.last_pass_loss
        );
    }
    match m.lpips {
        Some(l) => println!(
            "LPIPS {l:.4} on {} non-keyframes (full frame)",
            m.lpips_frames_scored
        ),
        None => println!("LPIPS not computed (no --lpips model)"),
    }
    println!(
        "{:.2} frames/s, {} Gaussians, peak RSS {} MiB; results in {}",
        m.frames_per_second,
        m.gaussians,
        m.peak_rss_bytes.map(|b| b / (1 << 20)).unwrap_or(0),
        out.display()
    );
}
