//! The figures of a run, all from the same run: trajectory errors (with the in-run
//! constant-velocity baseline beside them), image quality on non-keyframes, speed and memory.
//!
//! # Image quality and the sky
//! Every non-keyframe that left initialisation (every `eval_stride`-th) is rendered from the
//! final map at its final pose and compared with the observed frame at the mapping resolution.
//! PSNR is reported over the full frame and, where the sequence has a sky mask, without the sky
//! (`psnr_no_sky_db`). SSIM and LPIPS are full-frame only: both see a neighbourhood of each pixel,
//! so masking pixels out would still let the sky into the windows or features around them, and
//! filling the sky with one colour in both images would add a region of zero distance that
//! lowers the mean. The reference implementation's evaluation scores SSIM and LPIPS (AlexNet) on
//! the full image too (OpenGS-SLAM's `utils/eval_utils.py`: SSIM with an 11x11 Gaussian window,
//! LPIPS through torchmetrics).

use super::live_metrics::LiveMetrics;
use serde::Serialize;

use crate::Timestamp;
use crate::error::{Error, Result};
use crate::eval::{AlignMode, AteOptions, RpeDelta, RpeOptions, RpeScale, Trajectory, ate, rpe};
use crate::geometry::Se3;
use crate::system::FrameState;

use super::run::{FrameRecord, RunOutcome};
use super::stage_metrics::{
    MappingMetrics, PerStage, RasterizerMetrics, RenderCalls, mapping_figures, rasterizer_figures,
    stage_figures,
};

/// Summary of one ATE evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AteSummary {
    /// RMSE of the aligned translation errors (ground-truth units).
    pub rmse: f64,
    /// Mean error.
    pub mean: f64,
    /// Largest error.
    pub max: f64,
    /// Associated poses.
    pub matched: usize,
    /// The Sim(3) alignment's scale.
    pub scale: f64,
}

/// Distribution of a per-step quantity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Spread {
    /// Median.
    pub median: f64,
    /// 10th percentile.
    pub p10: f64,
    /// 90th percentile.
    pub p90: f64,
}

/// Frames per tracking state.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct StateCounts {
    /// Still provisional at the end (initialisation never covered them).
    pub initializing: usize,
    /// Tracked and accepted.
    pub ok: usize,
    /// Tracked, prior kept.
    pub weak: usize,
    /// Lost (predicted pose).
    pub lost: usize,
    /// External poses.
    pub external: usize,
}

/// Everything `metrics.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunMetrics {
    /// Frames pushed.
    pub frames: usize,
    /// Keyframes at the end.
    pub keyframes: usize,
    /// Frames per state.
    pub states: StateCounts,
    /// Fraction of frames `ok`.
    pub ok_fraction: f64,
    /// ATE (Sim(3)) over all frames; `None` without ground truth.
    pub ate_all: Option<AteSummary>,
    /// ATE with a rigid (SE(3)) alignment, no scale, over all frames: what a metric map is
    /// judged by (`scale` is 1); `None` without ground truth.
    pub ate_all_se3: Option<AteSummary>,
    /// ATE (Sim(3)) over keyframes.
    pub ate_keyframes: Option<AteSummary>,
    /// ATE (Sim(3)) of the SE(3) constant-velocity baseline from the first two ground-truth
    /// poses, on the same frames.
    pub ate_constant_velocity: Option<AteSummary>,
    /// RPE between consecutive frames after Sim(3) scaling: translation RMSE.
    pub rpe_translation_rmse: Option<f64>,
    /// RPE between consecutive frames: rotation RMSE, degrees.
    pub rpe_rotation_rmse_deg: Option<f64>,
    /// Per step: estimated step length (Sim(3)-scaled) over the true step length.
    pub step_scale_ratio: Option<Spread>,
    /// The ground truth's path length: the sum of its camera-centre steps between consecutive
    /// frames with ground truth, metres (`None` without ground truth).
    pub path_length_m: Option<f64>,
    /// The estimate's path length over all frames (final poses), map units.
    pub path_length_estimated: f64,
    /// The estimate's path length over the ground-truth steps times the Sim(3) scale of
    /// `step_scale_ratio`, metres: against `path_length_m`, the scale drift in one number.
    pub path_length_estimated_sim3_m: Option<f64>,
    /// Non-keyframes scored.
    pub frames_scored: usize,
    /// Mean PSNR over the scored frames, dB.
    pub psnr_db: Option<f64>,
    /// Mean PSNR without sky pixels, dB (where a sky mask exists).
    pub psnr_no_sky_db: Option<f64>,
    /// Mean SSIM.
    pub ssim: Option<f64>,
    /// Mean LPIPS over the full frames (sky included; module docs); `None` (JSON `null`) when
    /// no model was configured.
    pub lpips: Option<f64>,
    /// Non-keyframes scored for LPIPS (the PSNR/SSIM frames when a model was configured, else 0).
    pub lpips_frames_scored: usize,
    /// Mapping iterations per keyframe (configured).
    pub mapping_iterations_per_keyframe: usize,
    /// Wall time of the whole run (start-up, reading frames, pushes, evaluation), seconds.
    pub seconds: f64,
    /// Frames per second over the run without its evaluation.
    pub frames_per_second: f64,
    /// Mean push time, milliseconds.
    pub mean_push_ms: f64,
    /// Peak resident memory of the process, bytes (Linux `VmHWM`; `None` elsewhere).
    pub peak_rss_bytes: Option<u64>,
    /// Gaussians at the end.
    pub gaussians: usize,
    /// Bytes of the map at the end.
    pub map_bytes: u64,
    /// Seconds per stage ([`crate::system::Stage`]); with inline mapping they add up to
    /// `seconds` but for the gaps between the stage clock's spans (the frames' bookkeeping).
    pub stage_seconds: PerStage<f64>,
    /// Rasterizer calls per stage.
    pub stage_renders: PerStage<RenderCalls>,
    /// The rasterizers' totals (tracking and mapping).
    pub rasterizer: RasterizerMetrics,
    /// The mapper's work.
    pub mapping: MappingMetrics,
    /// Live use: push latency, keyframes refused for a busy mapper, the pacing.
    pub live: LiveMetrics,
    /// The metric scale from the camera's height; `None` when `camera.height_m` is off.
    pub metric_scale: Option<MetricScaleMetrics>,
    /// Every `test_every`-th frame was held out from mapping (0: none).
    pub test_every: usize,
    /// The size every image metric was computed at, `[width, height]`.
    pub evaluation_size: (u32, u32),
    /// The held-out test frames rendered at their tracked poses: the score that cannot flatter
    /// (the map never saw them).
    pub test: ImageQuality,
    /// The same frames rendered at their true poses (ground truth carried into the map's frame
    /// by a Sim(3) fitted to whole poses): rendering quality apart from tracking.
    pub test_true_pose: ImageQuality,
    /// The paper's protocol: non-keyframes that were not held out, at their tracked poses (the
    /// same figures as `frames_scored`, `psnr_db`, `psnr_no_sky_db`, `ssim`, `lpips`).
    pub non_keyframes: ImageQuality,
    /// The keyframes at their final poses: the map's fit to the views it was optimised on
    /// (LPIPS too when a model is given). Not a quality figure: its gap to `test` is what the
    /// map does not carry to views it never saw.
    pub keyframes_fit: ImageQuality,
    /// The final colour refinement; `None` when it did not run.
    pub final_refinement: Option<crate::system::ColourRefinementReport>,
    /// Where the map's Gaussians came from and went: new areas against detail, and what the
    /// prunes and the budget took back.
    pub map_growth: crate::system::MapGrowth,
    /// Frames the system refused (bad input), counted and skipped; the first 20 listed.
    pub refused_frames: RefusedFrames,
    /// Gaps in the timestamps the motion model bridged.
    pub timestamp_gaps: crate::system::TimestampGaps,
}

/// [`RunMetrics::refused_frames`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RefusedFrames {
    /// How many.
    pub count: usize,
    /// The first 20, with the reason.
    pub first: Vec<super::run::RefusedFrame>,
}

/// One evaluation protocol's image scores (means over its frames; `None` without frames).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ImageQuality {
    /// Frames scored.
    pub frames: usize,
    /// Mean PSNR, dB (each frame's capped at 100 dB).
    pub psnr_db: Option<f64>,
    /// Mean PSNR without sky pixels, dB (where sky masks exist).
    pub psnr_no_sky_db: Option<f64>,
    /// Mean SSIM.
    pub ssim: Option<f64>,
    /// Mean LPIPS (full frame), when a model was configured.
    pub lpips: Option<f64>,
    /// The frame with the lowest PSNR: `[sequence index, dB]`.
    pub worst: Option<(usize, f64)>,
    /// The frame with the highest PSNR.
    pub best: Option<(usize, f64)>,
}

impl ImageQuality {
    /// The means of `scores`.
    pub fn of(scores: &[crate::experiment::ImageScore]) -> Self {
        let mean = |v: Vec<f64>| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
        let by_psnr = |better: bool| {
            scores
                .iter()
                .map(|s| (s.index, s.psnr_db.min(100.0)))
                .reduce(|a, b| if (b.1 > a.1) == better { b } else { a })
        };
        Self {
            frames: scores.len(),
            psnr_db: mean(scores.iter().map(|s| s.psnr_db.min(100.0)).collect()),
            psnr_no_sky_db: mean(
                scores
                    .iter()
                    .filter_map(|s| s.psnr_no_sky_db.map(|p| p.min(100.0)))
                    .collect(),
            ),
            ssim: mean(scores.iter().map(|s| s.ssim).collect()),
            lpips: mean(scores.iter().filter_map(|s| s.lpips).collect()),
            worst: by_psnr(false),
            best: by_psnr(true),
        }
    }
}

/// The metric scale from the camera's height (`metrics.json` `metric_scale`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MetricScaleMetrics {
    /// The configured height, metres.
    pub camera_height_m: f64,
    /// Whether the map was made metric (the first fix happened).
    pub metric: bool,
    /// Metres per map unit by the newest accepted road planes at the end (about 1 when metric).
    pub estimate: Option<f64>,
    /// Their robust relative spread.
    pub spread: Option<f64>,
    /// Keyframes whose road plane was accepted.
    pub planes_accepted: u64,
    /// Keyframes whose road plane was refused, by reason.
    pub planes_refused: std::collections::BTreeMap<String, u64>,
    /// Gauge changes applied (the first fix included).
    pub gauge_changes: u64,
}

/// Computes the run's metrics. Trajectory metrics need ground truth on at least 3 frames whose
/// centres are not collinear; where they are undefined they are `None` (and logged).
///
/// `lpips` is the run's mean LPIPS, [`RunOutcome::mean_lpips`] (recorded as given); an error when
/// it is given but no frame of the run was scored for LPIPS.
pub fn compute_metrics(run: &RunOutcome, lpips: Option<f64>) -> Result<RunMetrics> {
    let mut states = StateCounts::default();
    for f in &run.frames {
        match f.result.state {
            FrameState::Initializing => states.initializing += 1,
            FrameState::Ok => states.ok += 1,
            FrameState::Weak => states.weak += 1,
            FrameState::Lost => states.lost += 1,
            FrameState::External => states.external += 1,
        }
    }
    let with_gt: Vec<_> = run
        .frames
        .iter()
        .filter_map(|f| f.ground_truth_t_cw.map(|g| (f, g)))
        .collect();
    let timestamps: Vec<Timestamp> = with_gt.iter().map(|(f, _)| f.result.timestamp).collect();
    let gt_wc: Vec<Se3> = with_gt.iter().map(|(_, g)| g.inverse()).collect();
    let est_wc: Vec<Se3> = with_gt.iter().map(|(f, _)| f.result.t_wc).collect();
    let kf: Vec<usize> = (0..with_gt.len())
        .filter(|&i| with_gt[i].0.result.is_keyframe)
        .collect();

    let (mut ate_all, mut ate_kf, mut ate_cv, mut rpe_t, mut rpe_r, mut ratio) =
        (None, None, None, None, None, None);
    let mut ate_all_se3 = None;
    let mut step_scale = None;
    if with_gt.len() >= 3 {
        let gt = Trajectory::from_t_wc(timestamps.clone(), gt_wc.clone())?;
        let est = Trajectory::from_t_wc(timestamps.clone(), est_wc.clone())?;
        ate_all = summarise_ate(&gt, &est)
            .inspect_err(|e| warn_ate(e, "all frames"))
            .ok();
        ate_all_se3 = summarise_ate_with(&gt, &est, AlignMode::Se3)
            .inspect_err(|e| warn_ate(e, "all frames, SE(3)"))
            .ok();
        if kf.len() >= 3 {
            let pick = |v: &[Se3]| kf.iter().map(|&i| v[i]).collect::<Vec<_>>();
            let ts: Vec<Timestamp> = kf.iter().map(|&i| timestamps[i]).collect();
            let gt_k = Trajectory::from_t_wc(ts.clone(), pick(&gt_wc))?;
            let est_k = Trajectory::from_t_wc(ts, pick(&est_wc))?;
            ate_kf = summarise_ate(&gt_k, &est_k)
                .inspect_err(|e| warn_ate(e, "keyframes"))
                .ok();
        }
        let cv = constant_velocity(&gt_wc, &timestamps);
        let cv_traj = Trajectory::from_t_wc(timestamps.clone(), cv.clone())?;
        ate_cv = match summarise_ate(&gt, &cv_traj) {
            Ok(s) => Some(s),
            Err(e) => {
                // A start without rotation makes the baseline an exact straight line, for which
                // Umeyama's rotation about the line is undetermined; the error is not.
                let g: Vec<_> = gt_wc.iter().map(|t| t.translation).collect();
                let c: Vec<_> = cv.iter().map(|t| t.translation).collect();
                let fit = collinear_sim3_ate(&g, &c);
                match &fit {
                    Some(_) => tracing::debug!(
                        reason = %e,
                        "constant-velocity baseline is a straight line: ATE by the collinear \
                         Sim(3) fit"
                    ),
                    None => warn_ate(&e, "constant velocity"),
                }
                fit
            }
        };
        let rpe_opts = RpeOptions {
            association: Default::default(),
            delta: RpeDelta::Frames(1),
            scale: RpeScale::Sim3Aligned,
        };
        match rpe(&gt, &est, &rpe_opts) {
            Ok(r) => {
                rpe_t = Some(r.translation.rmse);
                rpe_r = Some(r.rotation_deg.rmse);
                step_scale = Some(r.scale);
                let mut ratios: Vec<f64> = steps_with_scale(&run.frames, Some(r.scale))
                    .iter()
                    .filter_map(|s| s.step_ratio)
                    .collect();
                ratio = spread(&mut ratios);
            }
            Err(e) => tracing::warn!(error = %e, "RPE undefined for this run"),
        }
    }
    let n_scored = run.image_scores.len();
    let lpips_frames_scored = run
        .image_scores
        .iter()
        .filter(|s| s.lpips.is_some())
        .count();
    if lpips.is_some() && lpips_frames_scored == 0 {
        return Err(Error::invalid(
            "compute_metrics lpips",
            "a mean LPIPS was given but no frame of the run was scored for LPIPS \
             (RunOptions::lpips)",
        ));
    }
    let mean = |v: Vec<f64>| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    let psnr = mean(
        run.image_scores
            .iter()
            .map(|s| s.psnr_db.min(100.0))
            .collect(),
    );
    let psnr_ns = mean(
        run.image_scores
            .iter()
            .filter_map(|s| s.psnr_no_sky_db.map(|p| p.min(100.0)))
            .collect(),
    );
    let ssim = mean(run.image_scores.iter().map(|s| s.ssim).collect());
    let frames = run.frames.len();
    let mean_push_ms = mean(run.frames.iter().map(|f| f.push_ms).collect()).unwrap_or(0.0);
    let (stage_seconds, stage_renders) = stage_figures(run);
    let steps = steps_with_scale(&run.frames, step_scale);
    let path_length_m =
        (!with_gt.is_empty()).then(|| steps.iter().filter_map(|s| s.true_step_m).sum::<f64>());
    let path_length_estimated = steps.iter().filter_map(|s| s.final_step).sum::<f64>();
    let path_length_estimated_sim3_m = step_scale.map(|scale| {
        steps
            .iter()
            .filter_map(|s| s.estimated_gt_step.map(|e| e * scale))
            .sum::<f64>()
    });
    Ok(RunMetrics {
        frames,
        keyframes: run.keyframes.len(),
        states,
        ok_fraction: if frames > 0 {
            states.ok as f64 / frames as f64
        } else {
            0.0
        },
        ate_all,
        ate_all_se3,
        ate_keyframes: ate_kf,
        ate_constant_velocity: ate_cv,
        rpe_translation_rmse: rpe_t,
        rpe_rotation_rmse_deg: rpe_r,
        step_scale_ratio: ratio,
        path_length_m,
        path_length_estimated,
        path_length_estimated_sim3_m,
        frames_scored: n_scored,
        psnr_db: psnr,
        psnr_no_sky_db: psnr_ns,
        ssim,
        lpips,
        lpips_frames_scored,
        mapping_iterations_per_keyframe: run.config.mapping.iterations_per_keyframe,
        seconds: run.seconds,
        frames_per_second: {
            let tracking_s = run.seconds - run.evaluation_seconds;
            if tracking_s > 0.0 {
                frames as f64 / tracking_s
            } else {
                0.0
            }
        },
        mean_push_ms,
        peak_rss_bytes: peak_rss_bytes(),
        gaussians: run.status.gaussians,
        map_bytes: run.status.map_bytes,
        stage_seconds,
        stage_renders,
        rasterizer: rasterizer_figures(run),
        mapping: mapping_figures(run),
        live: LiveMetrics::of(run),
        metric_scale: match (run.config.camera_height_m(), &run.status.metric_scale) {
            (Some(h), Some(m)) => Some(MetricScaleMetrics {
                camera_height_m: h,
                metric: run.status.metric,
                estimate: m.estimate,
                spread: m.spread,
                planes_accepted: m.planes_accepted,
                planes_refused: m.refusals.iter().cloned().collect(),
                gauge_changes: m.changes,
            }),
            _ => None,
        },
        test_every: run.test_every,
        evaluation_size: run.evaluation_size,
        test: ImageQuality::of(&run.test.tracked_pose),
        test_true_pose: ImageQuality::of(&run.test.true_pose),
        non_keyframes: ImageQuality::of(&run.image_scores),
        keyframes_fit: ImageQuality::of(&run.keyframe_scores),
        final_refinement: run.refinement,
        map_growth: run.status.map_growth,
        refused_frames: RefusedFrames {
            count: run.refused.len(),
            first: run.refused.iter().take(20).cloned().collect(),
        },
        timestamp_gaps: run.status.timestamp_gaps,
    })
}

/// One frame's step from the frame before it (`frames.csv`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FrameStep {
    /// Camera-centre distance of the frame's final pose from the previous frame's, map units
    /// (`None` for the first frame).
    pub final_step: Option<f64>,
    /// Camera-centre distance of the ground truth from the previous frame with ground truth,
    /// metres (`None` without ground truth on both).
    pub true_step_m: Option<f64>,
    /// The estimate's step over the same pair of frames as `true_step_m`, map units (the same
    /// as `final_step` where every frame has ground truth).
    pub estimated_gt_step: Option<f64>,
    /// `estimated_gt_step` times the Sim(3) scale over `true_step_m`: the per-step value that
    /// `metrics.json` `step_scale_ratio` summarises (`None` without the scale or where the true
    /// step is below 1e-9).
    pub step_ratio: Option<f64>,
}

/// Each frame's step (one per frame of `run`, in order), with the Sim(3) scale of the run's
/// consecutive-frame RPE, as `metrics.json` `step_scale_ratio` uses it.
pub fn frame_steps(run: &RunOutcome) -> Vec<FrameStep> {
    let with_gt: Vec<_> = run
        .frames
        .iter()
        .filter_map(|f| f.ground_truth_t_cw.map(|g| (f, g)))
        .collect();
    let scale = (with_gt.len() >= 3)
        .then(|| {
            let ts: Vec<Timestamp> = with_gt.iter().map(|(f, _)| f.result.timestamp).collect();
            let gt = Trajectory::from_t_wc(
                ts.clone(),
                with_gt.iter().map(|(_, g)| g.inverse()).collect(),
            )
            .ok()?;
            let est =
                Trajectory::from_t_wc(ts, with_gt.iter().map(|(f, _)| f.result.t_wc).collect())
                    .ok()?;
            let opts = RpeOptions {
                association: Default::default(),
                delta: RpeDelta::Frames(1),
                scale: RpeScale::Sim3Aligned,
            };
            rpe(&gt, &est, &opts).ok().map(|r| r.scale)
        })
        .flatten();
    steps_with_scale(&run.frames, scale)
}

/// [`frame_steps`] with the Sim(3) scale given (`None`: no ratios). The ratio's arithmetic is
/// the one `step_scale_ratio` has always had (`e * scale / g`), so both stay bit-identical.
fn steps_with_scale(frames: &[FrameRecord], scale: Option<f64>) -> Vec<FrameStep> {
    let mut previous_gt: Option<(Se3, Se3)> = None;
    frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let est_wc = f.result.t_wc;
            let mut step = FrameStep {
                final_step: (i > 0)
                    .then(|| (est_wc.translation - frames[i - 1].result.t_wc.translation).norm()),
                ..FrameStep::default()
            };
            if let Some(gt_cw) = f.ground_truth_t_cw {
                let gt_wc = gt_cw.inverse();
                if let Some((g0, e0)) = previous_gt {
                    let g = (gt_wc.translation - g0.translation).norm();
                    let e = (est_wc.translation - e0.translation).norm();
                    step.true_step_m = Some(g);
                    step.estimated_gt_step = Some(e);
                    step.step_ratio = scale.and_then(|s| (g > 1e-9).then_some(e * s / g));
                }
                previous_gt = Some((gt_wc, est_wc));
            }
            step
        })
        .collect()
}

fn summarise_ate(gt: &Trajectory, est: &Trajectory) -> Result<AteSummary> {
    summarise_ate_with(gt, est, AlignMode::Sim3)
}

fn summarise_ate_with(gt: &Trajectory, est: &Trajectory, align: AlignMode) -> Result<AteSummary> {
    let opts = AteOptions {
        align,
        ..Default::default()
    };
    let r = ate(gt, est, &opts)?;
    Ok(AteSummary {
        rmse: r.rmse(),
        mean: r.stats.mean,
        max: r.stats.max,
        matched: r.matched(),
        scale: r.scale(),
    })
}

fn warn_ate(e: &Error, what: &str) {
    tracing::warn!(error = %e, "ATE undefined for {what}");
}

/// Sim(3) ATE of an estimate whose centres lie on one line, `e_i = m + t_i d`: every similarity
/// maps it to `a + t_i b` for some `a`, `b`, and every `a`, `b` is reachable, so the optimum is
/// the linear least-squares fit of the ground truth by `a + t_i b` (exact, no SVD; the rotation
/// about the line, which Umeyama cannot fix, does not change the error). `None` when the estimate
/// is not collinear (within 1e-9 relative) or has no extent.
pub fn collinear_sim3_ate(
    gt: &[nalgebra::Vector3<f64>],
    est: &[nalgebra::Vector3<f64>],
) -> Option<AteSummary> {
    let n = gt.len();
    if n < 3 || est.len() != n {
        return None;
    }
    let mean_e = est.iter().sum::<nalgebra::Vector3<f64>>() / n as f64;
    let far = est
        .iter()
        .map(|p| p - mean_e)
        .max_by(|a, b| a.norm().total_cmp(&b.norm()))?;
    let extent = far.norm();
    if extent <= 1e-12 {
        return None;
    }
    let d = far / extent;
    let t: Vec<f64> = est.iter().map(|p| (p - mean_e).dot(&d)).collect();
    let off_line = est
        .iter()
        .zip(&t)
        .map(|(p, &ti)| (p - mean_e - d * ti).norm())
        .fold(0.0, f64::max);
    if off_line > 1e-9 * extent {
        return None;
    }
    let t_mean = t.iter().sum::<f64>() / n as f64;
    let g_mean = gt.iter().sum::<nalgebra::Vector3<f64>>() / n as f64;
    let stt: f64 = t.iter().map(|ti| (ti - t_mean).powi(2)).sum();
    let b = gt
        .iter()
        .zip(&t)
        .map(|(g, ti)| (g - g_mean) * (ti - t_mean))
        .sum::<nalgebra::Vector3<f64>>()
        / stt;
    let a = g_mean - b * t_mean;
    let errors: Vec<f64> = gt
        .iter()
        .zip(&t)
        .map(|(g, ti)| (g - a - b * *ti).norm())
        .collect();
    let rmse = (errors.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt();
    Some(AteSummary {
        rmse,
        mean: errors.iter().sum::<f64>() / n as f64,
        max: errors.iter().copied().fold(0.0, f64::max),
        matched: n,
        scale: b.norm(),
    })
}

/// The SE(3) constant-velocity baseline: the body twist of the first two ground-truth poses,
/// per second, extrapolated over every timestamp (`T_wc(t) = T_wc0 Exp(xi (t - t0))`).
pub fn constant_velocity(gt_t_wc: &[Se3], timestamps: &[Timestamp]) -> Vec<Se3> {
    if gt_t_wc.len() < 2 || timestamps.len() != gt_t_wc.len() {
        return gt_t_wc.to_vec();
    }
    let dt = (timestamps[1].as_secs_f64() - timestamps[0].as_secs_f64()).max(1e-9);
    let xi = (gt_t_wc[0].inverse() * gt_t_wc[1]).log() / dt;
    timestamps
        .iter()
        .map(|t| gt_t_wc[0] * Se3::exp(&(xi * (t.as_secs_f64() - timestamps[0].as_secs_f64()))))
        .collect()
}

fn spread(v: &mut [f64]) -> Option<Spread> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    Some(Spread {
        median: q(0.5),
        p10: q(0.1),
        p90: q(0.9),
    })
}

/// The process's peak resident set size (Linux `/proc/self/status` `VmHWM`).
pub fn peak_rss_bytes() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = text.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector6;

    #[test]
    fn constant_velocity_reproduces_a_constant_twist_with_uneven_timestamps() {
        let xi = Vector6::new(1.0, 0.1, 0.3, 0.01, 0.05, -0.02);
        let times = [0.0, 0.1, 0.25, 0.3, 0.7];
        let t0 = Se3::exp(&Vector6::new(3.0, -1.0, 2.0, 0.2, -0.1, 0.4));
        let ts: Vec<Timestamp> = times
            .iter()
            .map(|&t| Timestamp::from_secs_f64(100.0 + t).unwrap())
            .collect();
        let gt: Vec<Se3> = times.iter().map(|&t| t0 * Se3::exp(&(xi * t))).collect();
        let cv = constant_velocity(&gt, &ts);
        for (a, b) in cv.iter().zip(&gt) {
            assert!((a.translation - b.translation).norm() < 1e-6);
            assert!((a.inverse() * *b).log().norm() < 1e-6);
        }
    }

    #[test]
    fn collinear_ate_matches_umeyama_where_both_are_defined() {
        use nalgebra::Vector3;
        // A curved ground truth against a straight estimate: compare with Umeyama on the same
        // estimate bent by a negligible amount (which makes Umeyama's rotation determined).
        let gt: Vec<Vector3<f64>> = (0..20)
            .map(|i| {
                let s = i as f64;
                Vector3::new(0.02 * s * s, 0.1 * (s * 0.3).sin(), s)
            })
            .collect();
        let est: Vec<Vector3<f64>> = (0..20)
            .map(|i| Vector3::new(1.0, 2.0, 0.5 * i as f64))
            .collect();
        let line = collinear_sim3_ate(&gt, &est).unwrap();
        let bent: Vec<Vector3<f64>> = est
            .iter()
            .enumerate()
            .map(|(i, p)| p + Vector3::new(1e-7 * (i as f64).powi(2), 0.0, 0.0))
            .collect();
        let r = crate::geometry::umeyama::align_sim3(&bent, &gt).unwrap();
        let rmse = (bent
            .iter()
            .zip(&gt)
            .map(|(e, g)| (r.transform_point(e) - g).norm_squared())
            .sum::<f64>()
            / 20.0)
            .sqrt();
        assert!((line.rmse - rmse).abs() < 1e-4, "{} vs {rmse}", line.rmse);
        let curved: Vec<Vector3<f64>> = gt.clone();
        assert!(collinear_sim3_ate(&gt, &curved).is_none());
    }

    #[test]
    fn spread_of_known_values() {
        let mut v: Vec<f64> = (0..=10).map(|i| i as f64).collect();
        v.reverse();
        let s = spread(&mut v).unwrap();
        assert_eq!((s.p10, s.median, s.p90), (1.0, 5.0, 9.0));
        assert!(spread(&mut []).is_none());
    }
}
