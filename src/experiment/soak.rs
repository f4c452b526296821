//! A soak run: thousands of frames pushed through [`Slam`] with what a long drive must keep
//! bounded sampled after every frame (process RSS, map size and bytes, keyframe storage,
//! tracking time, the mapper's state), then summarised against the long-run targets: the map
//! reaches its budget and never exceeds it, memory grows by at most the archived keyframe's
//! documented bytes once the full keyframes reach their cap, tracking does not slow down, and
//! the error per lap of a route that comes back.
//!
//! Optionally the session is saved at a frame, loaded into a new instance and the rest of the
//! sequence localised by the loaded one (a vehicle that parks and drives on).

use std::path::PathBuf;
use std::time::Instant;

use nalgebra::Vector3;

use crate::dataset::Sequence;
use crate::error::{Error, Result};
use crate::eval::AlignMode;
use crate::eval::ate::ate_of_positions;
use crate::imgproc::{ImageView, PixelFormat};
use crate::system::{FrameState, KeyframeStorage, MapperActivity, Slam, SlamConfig};

/// What [`soak`] does besides pushing frames.
#[derive(Debug, Clone, Default)]
pub struct SoakOptions {
    /// Save the session into this folder after this many frames, load it into a new instance
    /// and push the remaining frames through that one.
    pub save_and_resume: Option<(usize, PathBuf)>,
    /// Map with the ground-truth poses (`push_frame_with_pose`) instead of tracking: the
    /// long-run memory and mapping machinery measured apart from tracking failures.
    pub poses_from_ground_truth: bool,
    /// Start from a saved session instead of a new instance: load it from this folder and push
    /// the frames from this index on (every sample counts as resumed).
    pub resume_from: Option<(PathBuf, usize)>,
}

/// One frame's sample.
#[derive(Debug, Clone, PartialEq)]
pub struct SoakSample {
    /// Frame index in the sequence.
    pub index: usize,
    /// Resident set size of the process after the frame, bytes (`None` off Linux).
    pub rss_bytes: Option<u64>,
    /// Bytes the process's allocations hold after the frame (`None` off glibc): with RSS it
    /// separates what the program keeps from what the allocator keeps of freed memory.
    pub heap_bytes: Option<u64>,
    /// Gaussians in the map.
    pub gaussians: usize,
    /// Bytes of the map, optimiser state included.
    pub map_bytes: u64,
    /// Keyframes made so far.
    pub keyframes: u32,
    /// The keyframe store's footprint.
    pub storage: KeyframeStorage,
    /// The frame's tracking time, ms.
    pub tracking_ms: f64,
    /// The whole push (mapping included when inline), ms.
    pub push_ms: f64,
    /// Whether the mapper was working after the push.
    pub mapper_busy: bool,
    /// The frame's state.
    pub state: FrameState,
    /// Whether the frame became a keyframe.
    pub is_keyframe: bool,
    /// Pushed through the instance loaded from the saved session.
    pub resumed: bool,
    /// Camera centre, map frame (final pose for frames before the save, tracked pose after).
    pub centre: Vector3<f64>,
    /// True camera centre, where the sequence has ground truth.
    pub true_centre: Option<Vector3<f64>>,
}

/// Every sample of a soak run.
#[derive(Debug, Clone)]
pub struct SoakOutcome {
    /// One per pushed frame, in order.
    pub samples: Vec<SoakSample>,
    /// Frames the system refused (counted and skipped).
    pub refused: u64,
    /// The map's budget, Gaussians.
    pub budget_gaussians: usize,
    /// Wall time, s.
    pub seconds: f64,
}

/// The CSV header of [`SoakOutcome::csv`].
pub const SOAK_CSV_HEADER: &str = "frame,rss_bytes,gaussians,map_bytes,keyframes,full_keyframes,\
full_keyframe_bytes,archived_keyframes,archived_keyframe_bytes,tracking_ms,push_ms,mapper_busy,\
state,keyframe,resumed,x,y,z,true_x,true_y,true_z,heap_bytes";

impl SoakOutcome {
    /// One CSV row per sample under [`SOAK_CSV_HEADER`].
    pub fn csv(&self) -> String {
        let mut out = String::from(SOAK_CSV_HEADER);
        out.push('\n');
        for s in &self.samples {
            let t = s.true_centre.map_or_else(
                || ",,".to_string(),
                |c| format!("{:.4},{:.4},{:.4}", c.x, c.y, c.z),
            );
            out.push_str(&format!(
                "{},{},{},{},{},{},{},{},{},{:.3},{:.3},{},{},{},{},{:.4},{:.4},{:.4},{t},{}\n",
                s.index,
                s.rss_bytes.map_or(String::new(), |r| r.to_string()),
                s.gaussians,
                s.map_bytes,
                s.keyframes,
                s.storage.full,
                s.storage.full_bytes,
                s.storage.archived,
                s.storage.archived_bytes,
                s.tracking_ms,
                s.push_ms,
                u8::from(s.mapper_busy),
                s.state.name(),
                u8::from(s.is_keyframe),
                u8::from(s.resumed),
                s.centre.x,
                s.centre.y,
                s.centre.z,
                s.heap_bytes.map_or(String::new(), |b| b.to_string()),
            ));
        }
        out
    }
}

/// The resident set size of this process, bytes (Linux: `/proc/self/status` `VmRSS`).
pub fn rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Bytes in use by the process's allocations (glibc `mallinfo2`: every arena's allocated chunks
/// plus the mmapped ones); `None` where the C library is not glibc.
pub fn heap_bytes() -> Option<u64> {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        /// glibc's `struct mallinfo2`: ten `size_t` fields.
        #[repr(C)]
        struct MallInfo2 {
            arena: usize,
            ordblks: usize,
            smblks: usize,
            hblks: usize,
            hblkhd: usize,
            usmblks: usize,
            fsmblks: usize,
            uordblks: usize,
            fordblks: usize,
            keepcost: usize,
        }
        unsafe extern "C" {
            fn mallinfo2() -> MallInfo2;
        }
        // SAFETY: `mallinfo2` (glibc >= 2.33) takes no arguments, returns the struct by value
        // with the layout declared above, and only reads the allocator's statistics under its
        // own locks.
        let info = unsafe { mallinfo2() };
        Some((info.uordblks + info.hblkhd) as u64)
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        None
    }
}

/// Pushes every frame of `sequence` through a new [`Slam`] built from `config`, sampling after
/// each; frames the system refuses are counted and skipped. `progress` gets each sample.
pub fn soak(
    sequence: &dyn Sequence,
    config: &SlamConfig,
    options: &SoakOptions,
    progress: &mut dyn FnMut(&SoakSample, usize),
) -> Result<SoakOutcome> {
    if let Some((at, _)) = &options.save_and_resume
        && !(1..sequence.len()).contains(at)
    {
        return Err(Error::invalid(
            "soak save_and_resume",
            format!(
                "frame {at} is not inside the sequence's {} frames",
                sequence.len()
            ),
        ));
    }
    let start = Instant::now();
    let (mut slam, first, mut resumed) = match &options.resume_from {
        Some((dir, first)) => (Slam::load_session(dir, config.clone())?, *first, true),
        None => (Slam::new(config.clone())?, 0, false),
    };
    let mut samples: Vec<SoakSample> = Vec::with_capacity(sequence.len());
    let mut frame_ids: Vec<Option<u64>> = Vec::with_capacity(sequence.len());
    let mut refused = 0u64;
    for index in first..sequence.len() {
        if let Some((at, dir)) = &options.save_and_resume
            && index == *at
        {
            slam.save_session(dir)?;
            // The samples so far take the saved instance's final poses.
            refresh_centres(&slam, &mut samples, &frame_ids);
            drop(slam);
            slam = Slam::load_session(dir, config.clone())?;
            resumed = true;
            tracing::info!(frame = index, dir = %dir.display(), "session saved and loaded");
        }
        let frame = sequence.frame(index)?;
        let (w, h) = frame.image.dimensions();
        let view = ImageView::packed(w, h, PixelFormat::Rgb8, frame.image.as_raw());
        let t0 = Instant::now();
        let pushed = if options.poses_from_ground_truth {
            let t_cw = frame.ground_truth_t_cw.ok_or_else(|| {
                Error::invalid(
                    "soak poses_from_ground_truth",
                    format!("frame {index} has no ground truth"),
                )
            })?;
            slam.push_frame_with_pose(&view, frame.timestamp, &t_cw.inverse(), None)
        } else {
            slam.push_frame(&view, frame.timestamp, None)
        };
        let result = match pushed {
            Ok(r) => r,
            Err(e @ (Error::InvalidInput { .. } | Error::SizeMismatch { .. })) => {
                tracing::warn!(frame = index, error = %e, "frame refused; skipped");
                refused += 1;
                frame_ids.push(None);
                continue;
            }
            Err(e) => return Err(e),
        };
        let push_ms = t0.elapsed().as_secs_f64() * 1e3;
        let status = slam.status();
        let sample = SoakSample {
            index,
            rss_bytes: rss_bytes(),
            heap_bytes: heap_bytes(),
            gaussians: status.gaussians,
            map_bytes: status.map_bytes,
            keyframes: status.keyframes,
            storage: status.keyframe_storage,
            tracking_ms: status.tracking_ms,
            push_ms,
            mapper_busy: matches!(status.mapper, MapperActivity::Mapping { .. }),
            state: result.state,
            is_keyframe: result.is_keyframe,
            resumed,
            centre: result.t_wc.translation,
            true_centre: frame.ground_truth_t_cw.map(|t| t.inverse().translation),
        };
        progress(&sample, sequence.len());
        samples.push(sample);
        frame_ids.push(Some(result.frame_id));
    }
    slam.wait_for_mapping()?;
    if !resumed {
        refresh_centres(&slam, &mut samples, &frame_ids);
    }
    Ok(SoakOutcome {
        samples,
        refused,
        budget_gaussians: config.budget.max_gaussians,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Replaces each sample's centre by the instance's current (mapping-refined) pose of its frame.
fn refresh_centres(slam: &Slam, samples: &mut [SoakSample], frame_ids: &[Option<u64>]) {
    let ids = frame_ids.iter().flatten();
    for (s, &id) in samples.iter_mut().filter(|s| !s.resumed).zip(ids) {
        if let Some(r) = slam.pose(id) {
            s.centre = r.t_wc.translation;
        }
    }
}

/// One lap's error ([`SoakSummary::laps`]).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct LapError {
    /// Lap index (0 = the first).
    pub lap: usize,
    /// Frames of the lap.
    pub frames: usize,
    /// RMSE of the lap's positions under the whole run's Sim(3) alignment, m.
    pub ate_rmse_m: f64,
    /// How far the lap's end is from where it should be relative to its start, in percent of
    /// the lap's true length: the drift loop closure would remove.
    pub drift_percent: f64,
}

/// What the long-run targets are judged by.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SoakSummary {
    /// Frames sampled.
    pub frames: usize,
    /// Frames refused.
    pub refused: u64,
    /// Wall time, s.
    pub seconds: f64,
    /// The budget, Gaussians.
    pub budget_gaussians: usize,
    /// Most Gaussians the map held after any frame.
    pub max_gaussians: usize,
    /// The first frame after which the map held 95 % of its budget, if any.
    pub budget_reached_at: Option<usize>,
    /// Keyframes made.
    pub keyframes: u32,
    /// The most bytes an archived keyframe takes (status).
    pub archived_bytes_per_keyframe_max: u64,
    /// The frame from which memory growth is judged (`from_frame` of [`summarise`]).
    pub growth_from_frame: usize,
    /// Keyframe storage bytes (full + archived) at that frame.
    pub storage_bytes_from: u64,
    /// Keyframe storage bytes at the end.
    pub storage_bytes_end: u64,
    /// Keyframes made after that frame.
    pub keyframes_after: u32,
    /// Storage growth per keyframe made after that frame, bytes.
    pub storage_growth_per_keyframe: Option<f64>,
    /// The archive's growth per keyframe made after that frame, bytes: at most
    /// `archived_bytes_per_keyframe_max` by construction.
    pub archive_growth_per_keyframe: Option<f64>,
    /// Bytes of the keyframes held in full at that frame.
    pub full_bytes_from: u64,
    /// The most they took after it: at their cap they fluctuate with the track observations and
    /// visibility sets each holds, they do not grow with the run.
    pub full_bytes_max_after: u64,
    /// RSS at that frame, bytes.
    pub rss_from: Option<u64>,
    /// RSS at the end, bytes.
    pub rss_end: Option<u64>,
    /// RSS growth per keyframe made after that frame, bytes.
    pub rss_growth_per_keyframe: Option<f64>,
    /// The allocations' bytes at that frame.
    pub heap_from: Option<u64>,
    /// The allocations' bytes at the end.
    pub heap_end: Option<u64>,
    /// Their growth per keyframe made after that frame, bytes: what the program keeps, where
    /// RSS also counts the freed memory the allocator has not returned.
    pub heap_growth_per_keyframe: Option<f64>,
    /// Frames sampled after the growth frame.
    pub frames_after: usize,
    /// What a run keeps per frame besides the map and the keyframes: the `Slam`'s trajectory
    /// entry (`FrameResult`) and this soak's own sample (`SoakSample`), bytes. Both live in
    /// vectors whose capacity doubles, so up to twice this is allocated at a time.
    pub record_bytes_per_frame: u64,
    /// What the pipeline's keyframe list keeps per keyframe (`KeyframeInfo`), bytes.
    pub record_bytes_per_keyframe: u64,
    /// The growth per keyframe the documented sizes account for: the archive's growth, the
    /// keyframe record, and the per-frame records of the frames per keyframe made after the
    /// growth frame, bytes (the allocations' growth compares with it).
    pub documented_growth_per_keyframe: Option<f64>,
    /// Mean tracking time over the frames `[from_frame * 3/5, from_frame)` (frames 300-500 of a
    /// 500 cut-off), ms.
    pub tracking_ms_early: f64,
    /// Mean tracking time over the last 200 frames, ms.
    pub tracking_ms_late: f64,
    /// `tracking_ms_late / tracking_ms_early`.
    pub tracking_slowdown: f64,
    /// Frames per state.
    pub states: Vec<(String, usize)>,
    /// Whole-run Sim(3) ATE, m (with ground truth).
    pub ate_rmse_m: Option<f64>,
    /// Error per lap (with ground truth and laps).
    pub laps: Vec<LapError>,
    /// Frames pushed through the loaded session.
    pub resumed_frames: usize,
    /// Those of them tracked `ok`.
    pub resumed_ok: usize,
    /// RMSE of the resumed frames' positions under the alignment of the frames before (none
    /// when the run began from a saved session: the map's frame is then taken as the world's,
    /// as for a session mapped at external poses), m.
    pub resumed_ate_rmse_m: Option<f64>,
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 { f64::NAN } else { s / n as f64 }
}

/// Summarises `outcome`: memory growth from frame `from_frame` on, and, where `lap_of` gives each
/// sampled frame's lap (and the samples carry ground truth), the error per lap; `lap_length_m`
/// turns the end-of-lap drift into percent.
pub fn summarise(
    outcome: &SoakOutcome,
    from_frame: usize,
    lap_of: Option<&dyn Fn(usize) -> usize>,
    lap_length_m: f64,
) -> Result<SoakSummary> {
    let s = &outcome.samples;
    let last = s
        .last()
        .ok_or_else(|| Error::invalid("soak summary", "no frame was sampled"))?;
    let at = s.iter().find(|x| x.index >= from_frame).unwrap_or(last);
    let storage = |x: &SoakSample| x.storage.full_bytes + x.storage.archived_bytes;
    let kf_after = last.keyframes.saturating_sub(at.keyframes);
    let per_kf =
        |a: u64, b: u64| (kf_after > 0).then(|| (b as f64 - a as f64) / f64::from(kf_after));
    let early_from = from_frame * 3 / 5;
    let early = mean(
        s.iter()
            .filter(|x| (early_from..from_frame).contains(&x.index) && !x.resumed)
            .map(|x| x.tracking_ms),
    );
    let late = mean(s.iter().rev().take(200).map(|x| x.tracking_ms));
    let mut states: Vec<(String, usize)> = Vec::new();
    for x in s {
        match states.iter_mut().find(|(n, _)| n == x.state.name()) {
            Some((_, c)) => *c += 1,
            None => states.push((x.state.name().to_string(), 1)),
        }
    }
    // Errors against the ground truth: one Sim(3) alignment of the frames before any resume.
    let before: Vec<&SoakSample> = s
        .iter()
        .filter(|x| !x.resumed && x.true_centre.is_some())
        .collect();
    let mut ate_rmse_m = None;
    let mut laps = Vec::new();
    let mut resumed_ate_rmse_m = None;
    let mut align_before = None;
    let gt: Vec<Vector3<f64>> = before.iter().filter_map(|x| x.true_centre).collect();
    let est: Vec<Vector3<f64>> = before.iter().map(|x| x.centre).collect();
    // A straight drive cannot be Sim(3)-aligned (collinear centres): then no error is given.
    let aligned = match ate_of_positions(&gt, &est, AlignMode::Sim3) {
        Ok(a) => Some(a),
        Err(e) => {
            tracing::warn!(error = %e, "the soak's trajectory cannot be aligned: no ATE");
            None
        }
    };
    if let Some((align, errors)) = aligned {
        align_before = Some(align.clone());
        ate_rmse_m = Some(rms(&errors));
        if let Some(lap_of) = lap_of {
            let n_laps = before.iter().map(|x| lap_of(x.index)).max().unwrap_or(0) + 1;
            for lap in 0..n_laps {
                let idx: Vec<usize> = (0..before.len())
                    .filter(|&k| lap_of(before[k].index) == lap)
                    .collect();
                let (Some(&first), Some(&end)) = (idx.first(), idx.last()) else {
                    continue;
                };
                let lap_errors: Vec<f64> = idx.iter().map(|&k| errors[k]).collect();
                let moved = align.transform_point(&est[end]) - align.transform_point(&est[first]);
                let truly = gt[end] - gt[first];
                laps.push(LapError {
                    lap,
                    frames: idx.len(),
                    ate_rmse_m: rms(&lap_errors),
                    drift_percent: 100.0 * (moved - truly).norm() / lap_length_m.max(1e-9),
                });
            }
        }
    }
    // The resumed frames, under the alignment of the frames before (the identity when the run
    // began from a saved session).
    let after: Vec<&SoakSample> = s
        .iter()
        .filter(|x| x.resumed && x.true_centre.is_some())
        .collect();
    if !after.is_empty() {
        let errs: Vec<f64> = after
            .iter()
            .filter_map(|x| {
                let c = align_before.map_or(x.centre, |a| a.transform_point(&x.centre));
                Some((c - x.true_centre?).norm())
            })
            .collect();
        resumed_ate_rmse_m = Some(rms(&errs));
    }
    let resumed: Vec<&SoakSample> = s.iter().filter(|x| x.resumed).collect();
    let frames_after = s.iter().filter(|x| x.index > at.index).count();
    let record_bytes_per_frame = (std::mem::size_of::<crate::system::FrameResult>()
        + std::mem::size_of::<SoakSample>()) as u64;
    let record_bytes_per_keyframe = std::mem::size_of::<crate::system::KeyframeInfo>() as u64;
    let archive_growth_per_keyframe =
        per_kf(at.storage.archived_bytes, last.storage.archived_bytes);
    let documented_growth_per_keyframe = archive_growth_per_keyframe.map(|archive| {
        archive
            + record_bytes_per_keyframe as f64
            + frames_after as f64 * record_bytes_per_frame as f64 / f64::from(kf_after)
    });
    Ok(SoakSummary {
        frames: s.len(),
        refused: outcome.refused,
        seconds: outcome.seconds,
        budget_gaussians: outcome.budget_gaussians,
        max_gaussians: s.iter().map(|x| x.gaussians).max().unwrap_or(0),
        budget_reached_at: s
            .iter()
            .find(|x| x.gaussians as f64 >= 0.95 * outcome.budget_gaussians as f64)
            .map(|x| x.index),
        keyframes: last.keyframes,
        archived_bytes_per_keyframe_max: last.storage.archived_bytes_per_keyframe_max,
        growth_from_frame: at.index,
        storage_bytes_from: storage(at),
        storage_bytes_end: storage(last),
        keyframes_after: kf_after,
        storage_growth_per_keyframe: per_kf(storage(at), storage(last)),
        archive_growth_per_keyframe,
        full_bytes_from: at.storage.full_bytes,
        full_bytes_max_after: s
            .iter()
            .filter(|x| x.index >= at.index)
            .map(|x| x.storage.full_bytes)
            .max()
            .unwrap_or(0),
        rss_from: at.rss_bytes,
        rss_end: last.rss_bytes,
        rss_growth_per_keyframe: at
            .rss_bytes
            .zip(last.rss_bytes)
            .and_then(|(a, b)| per_kf(a, b)),
        heap_from: at.heap_bytes,
        heap_end: last.heap_bytes,
        heap_growth_per_keyframe: at
            .heap_bytes
            .zip(last.heap_bytes)
            .and_then(|(a, b)| per_kf(a, b)),
        frames_after,
        record_bytes_per_frame,
        record_bytes_per_keyframe,
        documented_growth_per_keyframe,
        tracking_ms_early: early,
        tracking_ms_late: late,
        tracking_slowdown: late / early,
        states,
        ate_rmse_m,
        laps,
        resumed_frames: resumed.len(),
        resumed_ok: resumed.iter().filter(|x| x.state == FrameState::Ok).count(),
        resumed_ate_rmse_m,
    })
}

fn rms(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    (v.iter().map(|e| e * e).sum::<f64>() / v.len() as f64).sqrt()
}
