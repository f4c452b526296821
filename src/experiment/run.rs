//! Running a recorded sequence through [`Slam`]: every frame pushed in order (or its ground-truth
//! pose for mapping-only runs), per-frame timings and map sizes recorded, and after the last
//! frame the evaluation renders of non-keyframes taken from the final map, scored by PSNR, SSIM
//! and, when configured, a perceptual distance (LPIPS).

use std::sync::Arc;
use std::time::Instant;

use crate::dataset::Sequence;
use crate::error::{Error, Result};
use crate::geometry::Se3;
use crate::imgproc::pixels::downsample_mask_min;
use crate::imgproc::{ImageF32, ImageView, PixelFormat};
use crate::render::RenderCounters;
use crate::system::{
    FrameResult, KeyframeInfo, Slam, SlamConfig, SlamStatus, Stage, StageBreakdown,
};
use crate::tracking::{FrameDiagnostics, FramePath};

/// A perceptual image distance scored beside PSNR and SSIM on every evaluation frame: LPIPS
/// ([`crate::eval::lpips::Lpips`], feature `onnx`, implements it). Lower = more similar.
pub trait PerceptualDistance: Send + Sync {
    /// A short name for logs and errors.
    fn name(&self) -> &str;
    /// The smallest image side it accepts; [`run_sequence`] checks the mapping resolution
    /// against it before the run, so that a long run cannot fail at its evaluation.
    fn min_side(&self) -> usize;
    /// The distance of a rendering from the observed frame (RGB in [0, 1], same size).
    fn distance(&self, rendered: &ImageF32, observed: &ImageF32) -> Result<f64>;
}

#[cfg(feature = "onnx")]
impl PerceptualDistance for crate::eval::lpips::Lpips {
    fn name(&self) -> &str {
        "LPIPS"
    }

    fn min_side(&self) -> usize {
        Self::MIN_SIDE
    }

    fn distance(&self, rendered: &ImageF32, observed: &ImageF32) -> Result<f64> {
        crate::eval::lpips::Lpips::distance(self, rendered, observed)
    }
}

/// What [`run_sequence`] does besides tracking.
#[derive(Clone)]
pub struct RunOptions {
    /// Feed the ground-truth poses as external poses (mapping only: the upper reference for
    /// rendering quality). Errors when the sequence has no ground truth.
    pub poses_from_ground_truth: bool,
    /// Score every `eval_stride`-th non-keyframe (1 = all).
    pub eval_stride: usize,
    /// Hold out frame `k` from mapping when `k > 0`, `k % test_every == 0` and the map exists
    /// when it comes ([`Slam::push_held_out_frame`]): tracked, never a keyframe, scored as a
    /// test frame at its tracked pose and, with ground truth, at its true pose. 0: none (the
    /// paper's protocol alone, as before this option).
    pub test_every: usize,
    /// Keep at most this many evaluation renders in memory for pictures (the metrics use all).
    pub keep_renders: usize,
    /// Score every frame at this fraction of the camera's native size (each side), whatever the
    /// mapping resolution, so that runs at different resolutions compare; `None`: at the
    /// mapping resolution (the figures before this option).
    pub eval_scale: Option<f64>,
    /// LPIPS, scored on the full frame of every evaluation frame (LPIPS has no mask, so the sky
    /// counts; the sky-masked figure is PSNR's). `None`: not scored.
    pub lpips: Option<Arc<dyn PerceptualDistance>>,
    /// Push frame `k` no earlier than `k / pace_hz` seconds after the first push, as a camera
    /// at that rate delivers them (live use: pair with asynchronous mapping). A push that runs
    /// late is not skipped: the next frame follows at once and the run counts it late. `None`:
    /// as fast as the pipeline goes.
    pub pace_hz: Option<f64>,
}

impl Default for RunOptions {
    fn default() -> Self {
        Self {
            poses_from_ground_truth: false,
            eval_stride: 1,
            test_every: 0,
            keep_renders: 6,
            eval_scale: None,
            lpips: None,
            pace_hz: None,
        }
    }
}

impl std::fmt::Debug for RunOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunOptions")
            .field("poses_from_ground_truth", &self.poses_from_ground_truth)
            .field("eval_stride", &self.eval_stride)
            .field("test_every", &self.test_every)
            .field("keep_renders", &self.keep_renders)
            .field("eval_scale", &self.eval_scale)
            .field("lpips", &self.lpips.as_ref().map(|m| m.name().to_string()))
            .field("pace_hz", &self.pace_hz)
            .finish()
    }
}

impl PartialEq for RunOptions {
    /// Equal options; perceptual distances are equal when they are the same object.
    fn eq(&self, other: &Self) -> bool {
        self.poses_from_ground_truth == other.poses_from_ground_truth
            && self.eval_stride == other.eval_stride
            && self.test_every == other.test_every
            && self.keep_renders == other.keep_renders
            && self.eval_scale == other.eval_scale
            && self.pace_hz == other.pace_hz
            && match (&self.lpips, &other.lpips) {
                (None, None) => true,
                (Some(a), Some(b)) => Arc::ptr_eq(a, b),
                _ => false,
            }
    }
}

/// One pushed frame with what the run measured about it.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRecord {
    /// The frame's position in the sequence.
    pub index: usize,
    /// Its index in the original recording.
    pub source_index: usize,
    /// The final result (after the run, so revised poses count).
    pub result: FrameResult,
    /// Ground-truth `T_cw`, when known.
    pub ground_truth_t_cw: Option<Se3>,
    /// Held out from mapping as a test frame ([`RunOptions::test_every`]).
    pub held_out: bool,
    /// Wall time of `push_frame`, milliseconds.
    pub push_ms: f64,
    /// Gaussians after the frame.
    pub gaussians: usize,
    /// Where the frame's time went: reading it from the sequence (as [`Stage::Prepare`]),
    /// its push, and its evaluation after the run.
    pub stages: StageBreakdown,
    /// What its final pose rests on (the prior, PnP's support, the gate): from its own push,
    /// or for a frame buffered during initialisation from the push that started the map.
    pub diagnostics: FrameDiagnostics,
}

/// An evaluation render of a non-keyframe from the final map at its tracked pose.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalRender {
    /// Sequence index of the frame.
    pub index: usize,
    /// The render (mapping resolution).
    pub rendered: ImageF32,
    /// The observed frame at the mapping resolution.
    pub observed: ImageF32,
    /// `true` = pixel scored (not sky), when a sky mask exists.
    pub non_sky: Option<Vec<bool>>,
}

/// How a paced run kept up with the camera's clock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pacing {
    /// The frame rate the frames were pushed at.
    pub hz: f64,
    /// Frames pushed after the next frame was already due (the pipeline fell behind).
    pub frames_late: usize,
    /// Seconds spent waiting for frames to be due (in `seconds`, in no stage).
    pub idle_seconds: f64,
}

/// Everything a run produced.
#[derive(Debug, Clone)]
pub struct RunOutcome {
    /// Per frame, in push order (frames the system refused are not among them).
    pub frames: Vec<FrameRecord>,
    /// Frames the system refused (bad input: all black, saturated, ...), counted and skipped.
    pub refused: Vec<RefusedFrame>,
    /// The keyframes at the end.
    pub keyframes: Vec<KeyframeInfo>,
    /// The final status.
    pub status: SlamStatus,
    /// Scores per evaluated non-keyframe that was not held out (the paper's protocol).
    pub image_scores: Vec<ImageScore>,
    /// A few evaluation renders of those for pictures.
    pub renders: Vec<EvalRender>,
    /// Scores per keyframe at its final pose: how well the map fits the views it was
    /// optimised on (the gap to the test frames is what the map does not generalise).
    pub keyframe_scores: Vec<ImageScore>,
    /// The held-out test frames ([`RunOptions::test_every`]): scores at the tracked pose, and
    /// at the true pose where ground truth exists.
    pub test: TestEvaluation,
    /// [`RunOptions::test_every`] as the run used it.
    pub test_every: usize,
    /// The size every frame was scored at, `(width, height)` ([`RunOptions::eval_scale`]).
    pub evaluation_size: (u32, u32),
    /// The final colour refinement's report (`None`: it did not run).
    pub refinement: Option<crate::system::ColourRefinementReport>,
    /// Wall time of the whole run (start-up, reading the frames, pushes, finish and the
    /// evaluation), seconds.
    pub seconds: f64,
    /// The part of `seconds` spent in the evaluation after the last frame.
    pub evaluation_seconds: f64,
    /// What the run's rasterizers (tracking and mapping) rendered, evaluation included;
    /// `None` when a backend does not count.
    pub render_counters: Option<RenderCounters>,
    /// The tracking rasterizer's backend (`"cpu"`, `"wgpu"`) and kernel.
    pub rasterizer: (String, String),
    /// BA iterations over the run and the forward renders of its BA calls.
    pub mapping_counts: (u64, u64),
    /// The config the run used.
    pub config: SlamConfig,
    /// How a paced run ([`RunOptions::pace_hz`]) kept up with its clock; `None` unpaced.
    pub pacing: Option<Pacing>,
    /// The final map.
    pub map: std::sync::Arc<crate::gaussians::GaussianMap>,
}

/// The scores of the frames held out from mapping.
#[derive(Debug, Clone, Default)]
pub struct TestEvaluation {
    /// Per test frame, rendered at its final tracked pose.
    pub tracked_pose: Vec<ImageScore>,
    /// Per test frame, rendered at its ground-truth pose carried into the map's frame by a
    /// Sim(3) fitted to every posed frame ([`crate::eval::pose_alignment`]); empty without
    /// ground truth or where the fit is degenerate.
    pub true_pose: Vec<ImageScore>,
    /// The test frame with the lowest PSNR at the tracked pose (pictures).
    pub worst: Option<EvalRender>,
    /// The test frame with the highest.
    pub best: Option<EvalRender>,
}

/// Image-quality scores of one evaluated frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageScore {
    /// Sequence index.
    pub index: usize,
    /// PSNR over the whole frame, dB.
    pub psnr_db: f64,
    /// PSNR without sky pixels, dB (where a sky mask exists).
    pub psnr_no_sky_db: Option<f64>,
    /// SSIM over the whole frame.
    pub ssim: f64,
    /// LPIPS over the whole frame, when [`RunOptions::lpips`] was given.
    pub lpips: Option<f64>,
}

impl RunOutcome {
    /// The mean LPIPS over the frames scored for it and their count; `None` when no frame was
    /// (no model configured, or no frame to evaluate).
    pub fn mean_lpips(&self) -> Option<(f64, usize)> {
        let (sum, n) = self
            .image_scores
            .iter()
            .filter_map(|s| s.lpips)
            .fold((0.0, 0usize), |(sum, n), v| (sum + v, n + 1));
        (n > 0).then(|| (sum / n as f64, n))
    }
}

/// Progress report after each frame.
#[derive(Debug, Clone, Copy)]
pub struct Progress<'a> {
    /// Frames done.
    pub done: usize,
    /// Frames in the run.
    pub total: usize,
    /// The latest frame's result.
    pub latest: &'a FrameResult,
    /// Gaussians in the map.
    pub gaussians: usize,
}

/// A frame the system refused ([`RunOutcome::refused`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RefusedFrame {
    /// Its index in the sequence.
    pub index: usize,
    /// Why.
    pub reason: String,
}

/// A per-frame sky mask at native resolution (`true` = sky), for sequences that know it.
pub type SkyMaskFn<'a> = dyn Fn(usize) -> Result<Option<Vec<bool>>> + 'a;

/// Pushes every frame of `sequence` through a new [`Slam`] built from `config`, then scores the
/// non-keyframes' renders from the final map.
pub fn run_sequence(
    sequence: &dyn Sequence,
    config: &SlamConfig,
    options: &RunOptions,
    sky_mask: Option<&SkyMaskFn<'_>>,
    progress: &mut dyn FnMut(&Progress<'_>),
) -> Result<RunOutcome> {
    if options.eval_stride == 0 {
        return Err(Error::invalid("run eval_stride", "must be > 0"));
    }
    if let Some(hz) = options.pace_hz
        && !(hz.is_finite() && hz > 0.0)
    {
        return Err(Error::invalid(
            "run pace_hz",
            format!("{hz} is not a positive frame rate"),
        ));
    }
    if options.poses_from_ground_truth && !sequence.has_ground_truth() {
        return Err(Error::invalid(
            "run --poses gt",
            format!("{} has no ground truth", sequence.description()),
        ));
    }
    let start = Instant::now();
    let mut slam = Slam::new(config.clone())?;
    // Checked before the run, so that a long run cannot fail at its evaluation.
    let eval = EvalSize::new(&slam, options.eval_scale)?;
    // Start-up (rasterizers, front end) is preparation of the first frame.
    let mut startup_s = start.elapsed().as_secs_f64();
    if let Some(metric) = &options.lpips {
        let k = slam.mapping_intrinsics();
        if (k.width.min(k.height) as usize) < metric.min_side() {
            return Err(Error::invalid(
                format!("run {} evaluation", metric.name()),
                format!(
                    "the mapping resolution {}x{} is below the {} px {} needs on each side",
                    k.width,
                    k.height,
                    metric.min_side(),
                    metric.name()
                ),
            ));
        }
    }
    let total = sequence.len();
    let mut frames = Vec::with_capacity(total);
    let mut pacing = options.pace_hz.map(|hz| Pacing {
        hz,
        frames_late: 0,
        idle_seconds: 0.0,
    });
    let mut first_push: Option<Instant> = None;
    let mut refused = Vec::new();
    for index in 0..total {
        let read = Instant::now();
        let frame = sequence.frame(index)?;
        let read_s = read.elapsed().as_secs_f64() + std::mem::take(&mut startup_s);
        let (w, h) = frame.image.dimensions();
        let view = ImageView::packed(w, h, PixelFormat::Rgb8, frame.image.as_raw());
        if let (Some(p), Some(t_first)) = (pacing.as_mut(), first_push) {
            let due = t_first + std::time::Duration::from_secs_f64(index as f64 / p.hz);
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
                p.idle_seconds += (due - now).as_secs_f64();
            } else if now - due > std::time::Duration::from_secs_f64(1.0 / p.hz) {
                p.frames_late += 1;
            }
        }
        // Held out only once the map exists: the frames that start it are all mapped.
        let held_out = options.test_every > 0
            && index > 0
            && index % options.test_every == 0
            && slam.status().initialized;
        let t0 = Instant::now();
        first_push.get_or_insert(t0);
        let pushed = if options.poses_from_ground_truth {
            let t_cw = frame.ground_truth_t_cw.ok_or_else(|| {
                Error::invalid(
                    "run --poses gt",
                    format!("frame {index} has no ground-truth pose"),
                )
            })?;
            let t_wc = t_cw.inverse();
            if held_out {
                slam.push_held_out_frame(&view, frame.timestamp, Some(&t_wc), None)
            } else {
                slam.push_frame_with_pose(&view, frame.timestamp, &t_wc, None)
            }
        } else if held_out {
            slam.push_held_out_frame(&view, frame.timestamp, None, None)
        } else {
            slam.push_frame(&view, frame.timestamp, None)
        };
        // A frame the system refuses (bad input) is counted and skipped: a drive goes on.
        let result = match pushed {
            Ok(r) => r,
            Err(e @ (Error::InvalidInput { .. } | Error::SizeMismatch { .. })) => {
                tracing::warn!(frame = index, error = %e, "frame refused; skipped");
                refused.push(RefusedFrame {
                    index,
                    reason: e.to_string(),
                });
                continue;
            }
            Err(e) => return Err(e),
        };
        let push_ms = t0.elapsed().as_secs_f64() * 1e3;
        let mut stages = slam.last_frame_stages();
        stages.add(Stage::Prepare, read_s, 0, 0);
        let gaussians = slam.status().gaussians;
        let mut diagnostics = FrameDiagnostics::untracked(result.frame_id, FramePath::Tracked);
        for d in slam.last_frame_diagnostics() {
            if d.frame_id == result.frame_id {
                diagnostics = d.clone();
            } else if let Some(rec) = frames
                .iter_mut()
                .rev()
                .find(|r: &&mut FrameRecord| r.result.frame_id == d.frame_id)
            {
                rec.diagnostics = d.clone();
            }
        }
        progress(&Progress {
            done: index + 1,
            total,
            latest: &result,
            gaussians,
        });
        frames.push(FrameRecord {
            index,
            source_index: frame.source_index,
            result,
            ground_truth_t_cw: frame.ground_truth_t_cw,
            held_out,
            push_ms,
            gaussians,
            stages,
            diagnostics,
        });
    }
    slam.finish()?;
    let late = slam.take_late_stages();
    if let Some(last) = frames.last_mut() {
        last.stages.accumulate(&late);
    }
    for rec in &mut frames {
        if let Some(r) = slam.pose(rec.result.frame_id) {
            rec.result = r;
        }
    }
    let evaluation = Instant::now();
    let (image_scores, renders) =
        score_images(&mut slam, &eval, sequence, &mut frames, options, sky_mask)?;
    let test = score_test_frames(&mut slam, &eval, sequence, &mut frames, options, sky_mask)?;
    // Every keyframe at its final pose: the map's fit to what it was optimised on.
    let keyframe_poses: Vec<(usize, Se3)> = frames
        .iter()
        .enumerate()
        .filter(|(_, f)| f.result.is_keyframe)
        .map(|(i, f)| (i, f.result.t_wc))
        .collect();
    let (keyframe_scores, _) = score_at(
        &mut slam,
        &eval,
        sequence,
        &mut frames,
        &keyframe_poses,
        0,
        options,
        sky_mask,
    )?;
    let evaluation_seconds = evaluation.elapsed().as_secs_f64();
    let seconds = start.elapsed().as_secs_f64();
    let (render_counters, (backend, kernel)) = slam.render_counters();
    Ok(RunOutcome {
        evaluation_seconds,
        render_counters,
        rasterizer: (backend.to_string(), kernel.to_string()),
        mapping_counts: slam.mapping_counts(),
        refused,
        keyframes: slam.keyframes(),
        status: slam.status(),
        frames,
        image_scores,
        renders,
        keyframe_scores,
        test,
        test_every: options.test_every,
        refinement: slam.last_refinement(),
        evaluation_size: (eval.intrinsics(&slam).width, eval.intrinsics(&slam).height),
        seconds,
        config: config.clone(),
        pacing,
        map: slam.map(),
    })
}

/// Renders every `eval_stride`-th non-keyframe that was not held out from the final map at its
/// final pose and scores it against the observed frame at the evaluation size; the time and
/// renders of each go to its frame's [`Stage::Evaluation`].
fn score_images(
    slam: &mut Slam,
    eval: &EvalSize,
    sequence: &dyn Sequence,
    frames: &mut [FrameRecord],
    options: &RunOptions,
    sky_mask: Option<&SkyMaskFn<'_>>,
) -> Result<(Vec<ImageScore>, Vec<EvalRender>)> {
    let candidates: Vec<(usize, Se3)> = frames
        .iter()
        .enumerate()
        .filter(|(_, f)| {
            !f.result.is_keyframe
                && !f.held_out
                && f.result.state != crate::system::FrameState::Initializing
        })
        .map(|(i, f)| (i, f.result.t_wc))
        .step_by(options.eval_stride)
        .collect();
    score_at(
        slam,
        eval,
        sequence,
        frames,
        &candidates,
        options.keep_renders,
        options,
        sky_mask,
    )
}

/// Scores the frames at `positions` (each at its pose) and keeps the renders of the first
/// `keep` for pictures.
#[allow(clippy::too_many_arguments)]
fn score_at(
    slam: &mut Slam,
    eval: &EvalSize,
    sequence: &dyn Sequence,
    frames: &mut [FrameRecord],
    positions: &[(usize, Se3)],
    keep: usize,
    options: &RunOptions,
    sky_mask: Option<&SkyMaskFn<'_>>,
) -> Result<(Vec<ImageScore>, Vec<EvalRender>)> {
    let mut scores = Vec::with_capacity(positions.len());
    let mut renders = Vec::new();
    for (position, t_wc) in positions {
        let (score, render) = score_frame(
            slam, eval, sequence, frames, *position, t_wc, options, sky_mask,
        )?;
        scores.push(score);
        if renders.len() < keep {
            renders.push(render);
        }
    }
    Ok((scores, renders))
}

/// Scores every held-out frame at its tracked pose and, with ground truth, at its true pose.
fn score_test_frames(
    slam: &mut Slam,
    eval: &EvalSize,
    sequence: &dyn Sequence,
    frames: &mut [FrameRecord],
    options: &RunOptions,
    sky_mask: Option<&SkyMaskFn<'_>>,
) -> Result<TestEvaluation> {
    let mut test = TestEvaluation::default();
    let held: Vec<usize> = (0..frames.len()).filter(|&i| frames[i].held_out).collect();
    if held.is_empty() {
        return Ok(test);
    }
    let alignment = true_pose_alignment(frames);
    for &position in &held {
        let t_wc = frames[position].result.t_wc;
        let (score, render) = score_frame(
            slam, eval, sequence, frames, position, &t_wc, options, sky_mask,
        )?;
        let worse = test
            .worst
            .as_ref()
            .is_none_or(|w| score.psnr_db < psnr_of(&test.tracked_pose, w.index));
        let better = test
            .best
            .as_ref()
            .is_none_or(|b| score.psnr_db > psnr_of(&test.tracked_pose, b.index));
        test.tracked_pose.push(score);
        if worse {
            test.worst = Some(render.clone());
        }
        if better {
            test.best = Some(render);
        }
        if let (Some(s), Some(gt)) = (&alignment, frames[position].ground_truth_t_cw) {
            let t_wc_true = crate::eval::pose_alignment::pose_in_estimate_frame(s, &gt.inverse());
            let (score, _) = score_frame(
                slam, eval, sequence, frames, position, &t_wc_true, options, sky_mask,
            )?;
            test.true_pose.push(score);
        }
    }
    Ok(test)
}

fn psnr_of(scores: &[ImageScore], index: usize) -> f64 {
    scores
        .iter()
        .find(|s| s.index == index)
        .map_or(f64::NAN, |s| s.psnr_db)
}

/// The ground truth's similarity into the map's frame over every posed frame with ground truth;
/// `None` (logged) with fewer than three or a degenerate fit.
fn true_pose_alignment(
    frames: &[FrameRecord],
) -> Option<crate::geometry::umeyama::SimilarityTransform> {
    let (gt, est): (Vec<Se3>, Vec<Se3>) = frames
        .iter()
        .filter(|f| f.result.state != crate::system::FrameState::Initializing)
        .filter_map(|f| f.ground_truth_t_cw.map(|g| (g.inverse(), f.result.t_wc)))
        .unzip();
    if gt.len() < 3 {
        return None;
    }
    match crate::eval::pose_alignment::align_poses_sim3(&gt, &est) {
        Ok(s) => Some(s),
        Err(e) => {
            tracing::warn!(error = %e, "test frames: no true-pose scores (alignment failed)");
            None
        }
    }
}

/// Renders the final map at `t_wc` for frame `frames[position]` and scores it against the
/// observed frame at the evaluation size (`eval`); the time and renders go to the frame's
/// [`Stage::Evaluation`].
#[allow(clippy::too_many_arguments)]
fn score_frame(
    slam: &mut Slam,
    eval: &EvalSize,
    sequence: &dyn Sequence,
    frames: &mut [FrameRecord],
    position: usize,
    t_wc: &Se3,
    options: &RunOptions,
    sky_mask: Option<&SkyMaskFn<'_>>,
) -> Result<(ImageScore, EvalRender)> {
    let k = eval.intrinsics(slam);
    let started = Instant::now();
    let counted = slam.render_counters().0;
    let index = frames[position].index;
    let frame = sequence.frame(index)?;
    let (w, h) = frame.image.dimensions();
    let view = ImageView::packed(w, h, PixelFormat::Rgb8, frame.image.as_raw());
    let observed = eval.observed(slam, &view)?;
    let rendered = slam.render(t_wc, &k)?.color;
    let psnr_db = crate::eval::psnr(&rendered, &observed, &crate::eval::PsnrOptions::default())?;
    let ssim = crate::eval::image_metrics::ssim(&rendered, &observed, true)?;
    let non_sky = match sky_mask {
        Some(f) => match f(index)? {
            Some(sky) => Some(non_sky_at(&sky, w as usize, h as usize, &observed)?),
            None => None,
        },
        None => None,
    };
    let psnr_no_sky_db = match &non_sky {
        Some(mask) if mask.iter().any(|&m| m) => Some(crate::eval::psnr(
            &rendered,
            &observed,
            &crate::eval::PsnrOptions {
                pixel_mask: Some(mask),
                ..Default::default()
            },
        )?),
        _ => None,
    };
    // Full frame: LPIPS has no mask (crate::eval::lpips, "Masks").
    let lpips = match &options.lpips {
        Some(metric) => Some(metric.distance(&rendered, &observed)?),
        None => None,
    };
    let renders_made = match (counted, slam.render_counters().0) {
        (Some(a), Some(b)) => b - a,
        _ => RenderCounters::default(),
    };
    frames[position].stages.add(
        Stage::Evaluation,
        started.elapsed().as_secs_f64(),
        renders_made.forward_calls,
        renders_made.backward_calls,
    );
    Ok((
        ImageScore {
            index,
            psnr_db,
            psnr_no_sky_db,
            ssim,
            lpips,
        },
        EvalRender {
            index,
            rendered,
            observed,
            non_sky,
        },
    ))
}

/// The size frames are scored at: the mapping resolution, or a fraction of the native size with
/// its own preparation (the same undistortion and resampling the mapper's frames get).
enum EvalSize {
    Mapping,
    Scaled(Box<crate::imgproc::FramePreparer>),
}

impl EvalSize {
    fn new(slam: &Slam, scale: Option<f64>) -> Result<Self> {
        let Some(scale) = scale else {
            return Ok(Self::Mapping);
        };
        if !(scale.is_finite() && scale > 0.0 && scale <= 1.0) {
            return Err(Error::invalid(
                "run eval_scale",
                format!("{scale} is not in (0, 1]"),
            ));
        }
        let config = crate::imgproc::FrameConfig {
            working_size: crate::imgproc::WorkingSize::Scale(scale),
            pyramid_levels: 1,
            ..crate::imgproc::FrameConfig::default()
        };
        let preparer = crate::imgproc::FramePreparer::new(
            slam.native_intrinsics(),
            slam.config().distortion().as_ref(),
            &config,
        )
        .map_err(|e| Error::invalid("run eval_scale", e.to_string()))?;
        Ok(Self::Scaled(Box::new(preparer)))
    }

    fn intrinsics(&self, slam: &Slam) -> crate::geometry::Intrinsics {
        match self {
            Self::Mapping => slam.mapping_intrinsics(),
            Self::Scaled(p) => p.level_intrinsics()[0],
        }
    }

    fn observed(&self, slam: &Slam, view: &ImageView<'_>) -> Result<ImageF32> {
        match self {
            Self::Mapping => slam.observed_at_mapping_resolution(view),
            Self::Scaled(p) => Ok(p.prepare_image(view.to_rgb_f32()?)?.color().clone()),
        }
    }
}

/// The native sky mask reduced to the mapping resolution: a working pixel is scored only when
/// no native pixel under it is sky.
fn non_sky_at(sky: &[bool], w: usize, h: usize, target: &ImageF32) -> Result<Vec<bool>> {
    if sky.len() != w * h {
        return Err(Error::size_mismatch("sky mask", w * h, sky.len()));
    }
    let valid: Vec<f32> = sky.iter().map(|&s| if s { 0.0 } else { 1.0 }).collect();
    let img = ImageF32::from_planar(w, h, 1, valid)?;
    let small = downsample_mask_min(&img, target.width(), target.height())?;
    Ok(small.data().iter().map(|&v| v > 0.5).collect())
}
