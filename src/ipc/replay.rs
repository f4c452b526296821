//! A camera driver in software: replays a dataset (or the synthetic street) at a frame rate into
//! a camera's frame service, the way a real driver process would (`examples/camera_publisher.rs`
//! and `opengs-ipc replay` run it).
//!
//! Each frame is written once, straight into a loaned shared-memory sample (header + pixels),
//! sent, and announced on the frame event. The publisher never waits for a subscriber: the
//! service overflows safely, and a failed loan (all samples held by dead processes that nobody
//! has cleaned yet) skips the frame with a warning.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;

use crate::Timestamp;
use crate::dataset::synthetic::{SyntheticConfig, SyntheticStreet};
use crate::dataset::{FileSequence, Sequence, open_sequence};
use crate::error::{Error, Result};
use crate::imgproc::PixelFormat;

use super::messages::FrameHeader;
use super::{
    EVENT_FRAME_PUBLISHED, FRAME_PUBLISHER_LOANED, IpcSettings, ServiceNames, cleanup_dead_nodes,
    frame_pool_size, ipc_error, open_event_service, open_frame_service,
};

/// Where the replayed frames come from.
#[derive(Debug, Clone, PartialEq)]
pub enum ReplaySource {
    /// A dataset folder (any layout `open_sequence` detects).
    Dataset(PathBuf),
    /// The synthetic street at this size with this many frames (10 Hz capture times).
    Synthetic {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
        /// Frames.
        frames: usize,
    },
}

/// How to replay.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayOptions {
    /// Where the iceoryx2 resources live.
    pub ipc: IpcSettings,
    /// Camera name in the service names.
    pub camera: String,
    /// Camera id written into every header.
    pub camera_id: u32,
    /// The frames.
    pub source: ReplaySource,
    /// Frames per second (0 = as fast as possible).
    pub fps: f64,
    /// First frame of the source to send (its capture time is kept, so a restart continues
    /// the timeline); sequence numbers start at 0 regardless: a new publisher.
    pub start_frame: usize,
    /// Frames to send at most (`None` = to the end of the source).
    pub max_frames: Option<usize>,
    /// Largest frame the publisher pre-allocates for (bigger frames grow the pool by powers of 2).
    pub max_frame_bytes: usize,
}

/// What a replay did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ReplaySummary {
    /// Frames sent.
    pub sent: u64,
    /// Frames skipped because no sample could be loaned.
    pub loan_failures: u64,
    /// Whether SIGINT/SIGTERM ended the replay before the last frame.
    pub interrupted: bool,
}

enum Frames {
    Dataset(FileSequence),
    Synthetic(SyntheticStreet),
}

impl Frames {
    fn open(source: &ReplaySource) -> Result<Self> {
        Ok(match source {
            ReplaySource::Dataset(path) => Frames::Dataset(open_sequence(path, None)?),
            ReplaySource::Synthetic {
                width,
                height,
                frames,
            } => Frames::Synthetic(SyntheticStreet::new(SyntheticConfig {
                width: *width,
                height: *height,
                frames: *frames,
                ..SyntheticConfig::default()
            })?),
        })
    }

    fn len(&self) -> usize {
        match self {
            Frames::Dataset(s) => s.len(),
            Frames::Synthetic(s) => s.len(),
        }
    }

    fn frame(&self, index: usize) -> Result<(image::RgbImage, Timestamp)> {
        match self {
            Frames::Dataset(s) => {
                let f = s.frame(index)?;
                Ok((f.image, f.timestamp))
            }
            Frames::Synthetic(s) => {
                let f = s.render(index)?;
                Ok((f.rgb, f.timestamp))
            }
        }
    }
}

/// Replays `options.source` into the frame service; `on_sent(sequence, timestamp)` is called
/// after each frame. Stops at the end, after `max_frames`, or on SIGINT/SIGTERM.
pub fn run_replay(
    options: &ReplayOptions,
    mut on_sent: impl FnMut(u64, Timestamp),
) -> Result<ReplaySummary> {
    if !(options.fps.is_finite() && options.fps >= 0.0) {
        return Err(Error::invalid(
            "replay fps",
            format!("{} is not a finite rate >= 0", options.fps),
        ));
    }
    let frames = Frames::open(&options.source)?;
    if options.start_frame >= frames.len() {
        return Err(Error::invalid(
            "replay start frame",
            format!(
                "{} is past the source's {} frames",
                options.start_frame,
                frames.len()
            ),
        ));
    }
    let names = ServiceNames::for_camera(&options.camera)?;
    let node = options
        .ipc
        .node(&format!("opengs-camera-{}", options.camera))?;
    cleanup_dead_nodes(&node);
    let service = open_frame_service(&node, &names)?;
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(options.max_frame_bytes.max(1))
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .max_loaned_samples(FRAME_PUBLISHER_LOANED)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .override_sample_preallocation(|_| frame_pool_size())
        .create()
        .map_err(|e| ipc_error("create frame publisher", e))?;
    let notifier = open_event_service(&node, &names.frames)?
        .notifier_builder()
        .create()
        .map_err(|e| ipc_error("create frame notifier", e))?;

    let end = match options.max_frames {
        Some(n) => frames.len().min(options.start_frame.saturating_add(n)),
        None => frames.len(),
    };
    let period = if options.fps > 0.0 {
        Duration::from_secs_f64(1.0 / options.fps)
    } else {
        Duration::ZERO
    };
    tracing::info!(
        frames = end - options.start_frame,
        start = options.start_frame,
        fps = options.fps,
        service = %names.frames,
        "replay starting"
    );
    let mut summary = ReplaySummary::default();
    let start = Instant::now();
    for (sequence, index) in (options.start_frame..end).enumerate() {
        let sequence = sequence as u64;
        // Pace by the schedule, not by the previous frame, so slow frames do not accumulate;
        // `node.wait` is also where SIGINT/SIGTERM end the replay.
        let due = start + period.mul_f64(sequence as f64);
        if node
            .wait(due.saturating_duration_since(Instant::now()))
            .is_err()
        {
            summary.interrupted = true;
            break;
        }
        let (image, timestamp) = frames.frame(index)?;
        let header = FrameHeader::packed(
            sequence,
            timestamp.nanos(),
            image.width(),
            image.height(),
            PixelFormat::Rgb8,
            options.camera_id,
        );
        let pixels = image.as_raw();
        let mut sample = match publisher.loan_slice_uninit(pixels.len()) {
            Ok(s) => s,
            Err(e) => {
                summary.loan_failures += 1;
                tracing::warn!(error = ?e, sequence, "no frame sample free: frame skipped");
                continue;
            }
        };
        *sample.user_header_mut() = header;
        let sample = sample.write_from_slice(pixels);
        if let Err(e) = sample.send() {
            // A broken connection to one subscriber must not stop the camera.
            tracing::warn!(error = ?e, sequence, "frame not delivered");
        }
        if let Err(e) = notifier.notify_with_custom_event_id(EventId::new(EVENT_FRAME_PUBLISHED)) {
            tracing::warn!(error = ?e, "frame event not sent");
        }
        summary.sent += 1;
        on_sent(sequence, timestamp);
    }
    tracing::info!(?summary, "replay finished");
    Ok(summary)
}
