//! The SLAM daemon's loop: sleep on the frame event, take the newest frame, track it straight
//! out of shared memory, publish its pose, answer control requests; stop on SIGINT/SIGTERM (as
//! reported by iceoryx2's `Node::wait`) or a shutdown command.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use iceoryx2::node::NodeWaitFailure;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::server::Server;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;

use crate::Timestamp;
use crate::error::{Error, Result};
use crate::geometry::{Se3, So3};
use crate::system::{FrameResult, Slam};

use super::handoff::{LatestFrame, SequenceEvent, SequenceTracker};
use super::messages::{
    ControlCommand, ControlRequest, ControlResponse, DaemonStats, FrameHeader, HeaderRejection,
    PoseMessage,
};
use super::{
    EVENT_CONTROL_REPLY, EVENT_DAEMON_READY, EVENT_FRAME_REJECTED, EVENT_POSE_PUBLISHED,
    IpcService, IpcSettings, ServiceNames, cleanup_dead_nodes, ipc_error, open_control_service,
    open_event_service, open_frame_service, open_pose_service, parent_exists,
};

/// How the daemon runs.
#[derive(Debug, Clone)]
pub struct DaemonOptions {
    /// Where the iceoryx2 resources live.
    pub ipc: IpcSettings,
    /// The camera name in the service names (`opengs/<camera>/...`).
    pub camera: String,
    /// Save the session here on shutdown (signal or command).
    pub final_session_dir: Option<PathBuf>,
    /// Longest sleep without a frame or request (the loop then checks for signals and cleans
    /// stale resources).
    pub idle_wake: Duration,
    /// Period of the stale-resource cleanup of dead processes.
    pub cleanup_interval: Duration,
    /// On stopping, how long to wait for the keyframe being mapped before its bundle
    /// adjustment is cut short ([`Slam::finish_within`]); the final colour refinement follows
    /// within its own budget (`mapping.final_refinement_max_s`), then the final save. A save on
    /// command during the drive waits for mapping but does not refine.
    pub stop_patience: Duration,
}

impl DaemonOptions {
    /// Defaults for `camera`: default iceoryx2 settings, no final save, 200 ms idle wake-ups,
    /// cleanup every 2 s, 5 s of patience with mapping on stopping (a service manager's stop
    /// timeout is typically 10 s or more: the save needs the rest).
    pub fn new(camera: &str) -> Self {
        Self {
            ipc: IpcSettings::default(),
            camera: camera.to_string(),
            final_session_dir: None,
            idle_wake: Duration::from_millis(200),
            cleanup_interval: Duration::from_secs(2),
            stop_patience: Duration::from_secs(5),
        }
    }
}

/// Why [`Daemon::run`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// SIGINT.
    Interrupt,
    /// SIGTERM.
    Terminate,
    /// A shutdown control command.
    ShutdownCommand,
}

type FrameSample = Sample<IpcService, [u8], FrameHeader>;

/// The wall clock in nanoseconds since the UNIX epoch (`CLOCK_REALTIME`): the clock a camera
/// driver on the same machine stamps [`FrameHeader::capture_timestamp_ns`] with, so that
/// differences to it are latencies across processes. 0 if the clock is before 1970.
pub fn unix_time_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX))
}

/// When one frame passed the daemon's stages, for latency measurements
/// ([`Daemon::set_frame_observer`]; `benches/ipc_transport.rs` uses it). With a driver that
/// stamps capture times on [`unix_time_ns`]'s clock, `received_unix_ns - capture_timestamp_ns`
/// is the transport latency (including the wait in the one-deep buffer while SLAM was busy).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameTiming {
    /// The frame's [`FrameHeader::sequence`].
    pub sequence: u64,
    /// The frame's [`FrameHeader::capture_timestamp_ns`].
    pub capture_timestamp_ns: i64,
    /// [`unix_time_ns`] when the daemon took the sample from its subscriber.
    pub received_unix_ns: i64,
    /// Duration of `Slam::push_frame` on it, nanoseconds (monotonic clock).
    pub slam_ns: i64,
    /// Whether its pose was published (false: SLAM refused the frame, or sending failed).
    pub pose_published: bool,
}

/// Called with the [`FrameTiming`] of every frame handed to SLAM.
type FrameObserver = Box<dyn FnMut(&FrameTiming)>;

/// A running daemon: a [`Slam`] instance behind the camera's services.
pub struct Daemon {
    slam: Slam,
    options: DaemonOptions,
    node: Node<IpcService>,
    frames: Subscriber<IpcService, [u8], FrameHeader>,
    frame_listener: Listener<IpcService>,
    poses: Publisher<IpcService, PoseMessage, ()>,
    pose_notifier: Notifier<IpcService>,
    control: Server<IpcService, ControlRequest, (), ControlResponse, ()>,
    /// The newest valid frame and when it was received ([`unix_time_ns`]).
    latest: LatestFrame<(FrameSample, i64)>,
    sequences: SequenceTracker,
    /// Valid frames received but released for a newer one before SLAM took them (the hand-off
    /// slot's own count misses these: it is emptied before each receive).
    released_unprocessed: u64,
    stats: DaemonStats,
    last_result: Option<FrameResult>,
    frame_observer: Option<FrameObserver>,
}

impl std::fmt::Debug for Daemon {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Daemon")
            .field("camera", &self.options.camera)
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

impl Daemon {
    /// Opens the camera's services (cleaning stale resources of dead processes first) and
    /// attaches `slam` to them.
    pub fn new(slam: Slam, options: DaemonOptions) -> Result<Self> {
        let names = ServiceNames::for_camera(&options.camera)?;
        let node = options
            .ipc
            .node(&format!("opengs-slamd-{}", options.camera))?;
        // A daemon killed before us may have left its ports behind; they would occupy the
        // subscriber slot and hold samples the camera needs.
        cleanup_dead_nodes(&node);
        let frame_service = open_frame_service(&node, &names)?;
        let frames = frame_service
            .subscriber_builder()
            .buffer_size(super::FRAME_SUBSCRIBER_BUFFER)
            .create()
            .map_err(|e| ipc_error("create frame subscriber", e))?;
        let frame_listener = open_event_service(&node, &names.frames)?
            .listener_builder()
            .create()
            .map_err(|e| ipc_error("create frame listener", e))?;
        let poses = open_pose_service(&node, &names)?
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(|e| ipc_error("create pose publisher", e))?;
        let pose_notifier = open_event_service(&node, &names.pose)?
            .notifier_builder()
            .create()
            .map_err(|e| ipc_error("create pose notifier", e))?;
        let control = open_control_service(&node, &names)?
            .server_builder()
            .create()
            .map_err(|e| ipc_error("create control server", e))?;
        tracing::info!(
            frames = %names.frames,
            pose = %names.pose,
            control = %names.control,
            max_gaussians = slam.config().budget.max_gaussians,
            max_map_bytes = slam.config().budget.max_bytes,
            "daemon ready"
        );
        let daemon = Self {
            slam,
            options,
            node,
            frames,
            frame_listener,
            poses,
            pose_notifier,
            control,
            latest: LatestFrame::new(),
            sequences: SequenceTracker::new(),
            released_unprocessed: 0,
            stats: DaemonStats::default(),
            last_result: None,
            frame_observer: None,
        };
        daemon.notify_pose_listeners(EVENT_DAEMON_READY);
        Ok(daemon)
    }

    /// The SLAM instance.
    pub fn slam(&self) -> &Slam {
        &self.slam
    }

    /// Calls `observer` with the timing of every frame handed to SLAM, right after its pose was
    /// published or the frame refused (so its cost is not in that frame's latency, but it delays
    /// the loop: keep it short and allocation-free, e.g. push into a pre-sized buffer).
    pub fn set_frame_observer(&mut self, observer: impl FnMut(&FrameTiming) + 'static) {
        self.frame_observer = Some(Box::new(observer));
    }

    /// Runs until SIGINT/SIGTERM or a shutdown command; then finishes mapping and makes the
    /// final session save when configured.
    pub fn run(&mut self) -> Result<StopReason> {
        let mut last_cleanup = Instant::now();
        let reason = loop {
            // The one place signals are seen: iceoryx2's handler sets a flag, `wait` reports it.
            match self.node.wait(Duration::ZERO) {
                Ok(()) => {}
                Err(NodeWaitFailure::Interrupt) => break StopReason::Interrupt,
                Err(NodeWaitFailure::TerminationRequest) => break StopReason::Terminate,
            }
            // Sleep until a frame or a request arrives (or the idle period passes).
            match self
                .frame_listener
                .timed_wait(|_| {}, self.options.idle_wake)
            {
                Ok(_) => {}
                // A signal interrupted the sleep: `node.wait` reports it on the next turn.
                Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => continue,
                Err(e) => return Err(ipc_error("wait for frames", e)),
            }
            if self.serve_control()? {
                break StopReason::ShutdownCommand;
            }
            self.receive_frames()?;
            self.process_latest();
            if last_cleanup.elapsed() >= self.options.cleanup_interval {
                cleanup_dead_nodes(&self.node);
                last_cleanup = Instant::now();
            }
        };
        tracing::info!(?reason, "daemon stopping");
        self.latest.clear();
        if let Err(e) = self.slam.finish_within(self.options.stop_patience) {
            tracing::error!(error = %e, "finishing mapping failed");
        }
        if let Some(dir) = self.options.final_session_dir.clone() {
            match save_session(&mut self.slam, &dir) {
                Ok(()) => tracing::info!(dir = %dir.display(), "final session saved"),
                Err(e) => {
                    tracing::error!(dir = %dir.display(), error = %e, "final session save failed")
                }
            }
        }
        self.refresh_map_stats();
        tracing::info!(stats = ?self.stats, "daemon stopped");
        Ok(reason)
    }

    /// The counters now.
    pub fn stats(&mut self) -> DaemonStats {
        self.refresh_map_stats();
        self.stats
    }

    fn refresh_map_stats(&mut self) {
        let s = self.slam.status();
        self.stats.keyframes = u64::from(s.keyframes);
        self.stats.map_gaussians = s.gaussians as u64;
        self.stats.map_bytes = s.map_bytes;
        self.stats.last_tracking_us = (s.tracking_ms * 1e3).round() as u64;
        self.stats.mapper_frame_id = s.mapper.frame_id().unwrap_or(0);
        self.stats.mapper_state = s.mapper.code();
        self.stats.frames_dropped =
            self.sequences.dropped() + self.latest.superseded() + self.released_unprocessed;
        self.stats.publishers_seen = self.sequences.publishers();
        self.stats.last_gap_ns = self.sequences.last_gap_ns();
        self.stats.last_gap_frames = self.sequences.last_gap_frames();
        self.stats.last_sequence = self.sequences.last_sequence().unwrap_or(0);
    }

    /// Takes every waiting frame, validates its header and keeps only the newest valid one.
    fn receive_frames(&mut self) -> Result<()> {
        loop {
            let waiting = self
                .frames
                .has_samples()
                .map_err(|e| ipc_error("check frame subscriber", e))?;
            if !waiting {
                return Ok(());
            }
            // Only one sample may be borrowed: release the older frame before taking a newer.
            if self.latest.take().is_some() {
                self.released_unprocessed += 1;
            }
            let Some(sample) = self
                .frames
                .receive()
                .map_err(|e| ipc_error("receive frame", e))?
            else {
                return Ok(());
            };
            let received_unix_ns = unix_time_ns();
            self.stats.frames_received += 1;
            let header = *sample.user_header();
            match self
                .sequences
                .observe(header.sequence, header.capture_timestamp_ns)
            {
                SequenceEvent::First => {
                    tracing::info!(sequence = header.sequence, "first frame from a publisher");
                }
                SequenceEvent::Next { dropped } if dropped > 0 => {
                    tracing::debug!(dropped, sequence = header.sequence, "frames dropped");
                }
                SequenceEvent::Next { .. } => {}
                SequenceEvent::NewPublisher { gap_ns, gap_frames } => {
                    tracing::warn!(
                        gap_frames,
                        gap_s = gap_ns as f64 * 1e-9,
                        sequence = header.sequence,
                        "sequence number reset: new publisher after a gap"
                    );
                }
            }
            match header.validate(sample.payload().len()) {
                Ok(_) => {
                    self.latest.offer((sample, received_unix_ns));
                }
                Err(reason) => {
                    self.count_rejection(reason);
                    tracing::warn!(
                        reason = reason.name(),
                        sequence = header.sequence,
                        width = header.width,
                        height = header.height,
                        stride = header.stride_bytes,
                        format = header.pixel_format,
                        payload_bytes = sample.payload().len(),
                        "malformed frame header rejected"
                    );
                    drop(sample);
                    self.notify_pose_listeners(EVENT_FRAME_REJECTED);
                }
            }
        }
    }

    fn count_rejection(&mut self, reason: HeaderRejection) {
        self.stats.frames_rejected_header += 1;
        match reason {
            HeaderRejection::ZeroSize => self.stats.rejected_zero_size += 1,
            HeaderRejection::UnknownFormat => self.stats.rejected_unknown_format += 1,
            HeaderRejection::SizeMismatch => self.stats.rejected_size_mismatch += 1,
        }
    }

    /// Tracks the held frame directly from shared memory and publishes its pose.
    fn process_latest(&mut self) {
        let Some((sample, received_unix_ns)) = self.latest.take() else {
            return;
        };
        let header = *sample.user_header();
        let slam_start = Instant::now();
        let result = header.view(sample.payload()).and_then(|view| {
            self.slam.push_frame(
                &view,
                Timestamp::from_nanos(header.capture_timestamp_ns),
                None,
            )
        });
        let slam_ns = i64::try_from(slam_start.elapsed().as_nanos()).unwrap_or(i64::MAX);
        // The sample goes back to the camera as soon as SLAM has read it.
        drop(sample);
        let mut pose_published = false;
        match result {
            Ok(r) => {
                self.stats.frames_processed += 1;
                self.last_result = Some(r);
                let gaussians = self.slam.status().gaussians;
                let msg = PoseMessage::from_result(header.sequence, &r, gaussians);
                match self.poses.send_copy(msg) {
                    Ok(_) => {
                        self.stats.poses_published += 1;
                        pose_published = true;
                    }
                    Err(e) => tracing::warn!(error = ?e, "pose not published"),
                }
                self.notify_pose_listeners(EVENT_POSE_PUBLISHED);
            }
            Err(e) => {
                self.stats.frames_rejected_slam += 1;
                tracing::warn!(sequence = header.sequence, error = %e, "frame refused by SLAM");
                self.notify_pose_listeners(EVENT_FRAME_REJECTED);
            }
        }
        let timing = FrameTiming {
            sequence: header.sequence,
            capture_timestamp_ns: header.capture_timestamp_ns,
            received_unix_ns,
            slam_ns,
            pose_published,
        };
        // `since_capture_us` is a latency only when the camera stamps on the wall clock.
        tracing::trace!(
            sequence = timing.sequence,
            since_capture_us = received_unix_ns.saturating_sub(header.capture_timestamp_ns) / 1000,
            slam_us = slam_ns / 1000,
            "frame timing"
        );
        if let Some(observer) = &mut self.frame_observer {
            observer(&timing);
        }
    }

    fn notify_pose_listeners(&self, id: usize) {
        if let Err(e) = self
            .pose_notifier
            .notify_with_custom_event_id(EventId::new(id))
        {
            tracing::warn!(error = ?e, "pose event not sent");
        }
    }

    /// Answers every waiting control request; true when one asked for shutdown.
    fn serve_control(&mut self) -> Result<bool> {
        let mut shutdown = false;
        while let Some(active) = self
            .control
            .receive()
            .map_err(|e| ipc_error("receive control request", e))?
        {
            let request: ControlRequest = *active.payload();
            let (status, message, stop) = match self.execute(&request) {
                Ok((message, stop)) => (0, message, stop),
                Err(e) => {
                    tracing::warn!(command = request.command, error = %e, "control command failed");
                    (e.status_code(), e.to_string(), false)
                }
            };
            shutdown |= stop;
            let stats = self.stats();
            let response = ControlResponse::new(request.command, status, stats, &message);
            if let Err(e) = active.send_copy(response) {
                tracing::warn!(error = ?e, "control response not sent");
            }
            drop(active);
            self.notify_pose_listeners(EVENT_CONTROL_REPLY);
        }
        Ok(shutdown)
    }

    /// Runs one command: its message and whether the daemon should stop.
    fn execute(&mut self, request: &ControlRequest) -> Result<(String, bool)> {
        let command = ControlCommand::from_code(request.command).ok_or_else(|| {
            Error::invalid(
                "control command",
                format!("unknown code {}", request.command),
            )
        })?;
        tracing::info!(command = command.name(), "control command");
        match command {
            ControlCommand::Stats => {
                let s = self.stats();
                Ok((
                    format!(
                        "received {} processed {} dropped {} rejected {}+{}",
                        s.frames_received,
                        s.frames_processed,
                        s.frames_dropped,
                        s.frames_rejected_header,
                        s.frames_rejected_slam
                    ),
                    false,
                ))
            }
            ControlCommand::ExportMap => {
                let path = output_path(request)?;
                self.slam.export_map(&path)?;
                Ok((format!("map written to {}", path.display()), false))
            }
            ControlCommand::SaveSession => {
                let path = PathBuf::from(request.path()?);
                if request.path_len == 0 {
                    return Err(Error::invalid("save-session directory", "empty"));
                }
                save_session(&mut self.slam, &path)?;
                Ok((format!("session saved to {}", path.display()), false))
            }
            ControlCommand::RenderView => {
                let path = output_path(request)?;
                self.render_view(request, &path)?;
                Ok((format!("view written to {}", path.display()), false))
            }
            ControlCommand::Shutdown => Ok(("shutting down".into(), true)),
        }
    }

    fn render_view(&mut self, request: &ControlRequest, path: &Path) -> Result<()> {
        let t_wc = if request.use_pose != 0 {
            let p = request.t_wc;
            if p.iter().any(|v| !v.is_finite()) {
                return Err(Error::invalid("render-view pose", "not finite"));
            }
            let rotation = So3::from_quaternion_wxyz([p[3], p[4], p[5], p[6]])?;
            Se3::new(rotation, nalgebra::Vector3::new(p[0], p[1], p[2]))
        } else {
            self.last_result
                .map(|r| r.t_wc)
                .ok_or_else(|| Error::InvalidState("render-view: no frame tracked yet".into()))?
        };
        let native = *self.slam.native_intrinsics();
        let intrinsics = match (request.width, request.height) {
            (0, 0) => native,
            (w, h) => native.scaled(w, h)?,
        };
        let view = self.slam.render(&t_wc, &intrinsics)?;
        view.color.to_rgb8().save(path).map_err(|e| Error::Image {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })
    }
}

fn output_path(request: &ControlRequest) -> Result<PathBuf> {
    let text = request.path()?;
    if text.is_empty() {
        return Err(Error::invalid("control request path", "empty"));
    }
    let path = PathBuf::from(text);
    if !parent_exists(&path) {
        return Err(Error::invalid(
            "control request path",
            format!("the folder of {} does not exist", path.display()),
        ));
    }
    Ok(path)
}

/// Saves `slam`'s session to `dir` ([`Slam::save_session`]: everything `Slam::load_session`
/// needs to resume, written atomically).
pub fn save_session(slam: &mut Slam, dir: &Path) -> Result<()> {
    slam.save_session(dir)
}
