//! Zero-copy frame ingestion from camera processes and pose publication, over iceoryx2
//! (feature `ipc`).
//!
//! ```text
//! camera driver ──[u8] + FrameHeader──▶ opengs/<camera>/frames (pub-sub, 1-deep, safe overflow)
//!               ──FRAME_PUBLISHED────▶ opengs/<camera>/frames (event) ─wakes─▶ opengs-slamd
//! opengs-slamd  ──PoseMessage────────▶ opengs/<camera>/pose   (pub-sub) ─▶ any number of listeners
//!               ──POSE_PUBLISHED / CONTROL_REPLY / FRAME_REJECTED─▶ opengs/<camera>/pose (event)
//! tools         ◀─ControlRequest/Response─▶ opengs/<camera>/control (request-response)
//! ```
//! Nobody ever blocks on anybody: every publisher uses safe overflow, so a dead or slow
//! subscriber costs it nothing, and every process that starts cleans the stale resources of dead
//! ones (iceoryx2 does this when a node is created; the daemon repeats it periodically).
//!
//! - `messages`: the `#[repr(C)]` wire types (also in `include/opengs_ipc.h`).
//! - `handoff`: the one-deep latest-frame slot and sequence-gap accounting.
//! - [`daemon`]: the SLAM daemon's loop ([`daemon::Daemon`], run by `opengs-slamd`).
//! - [`replay`]: a camera driver replaying a dataset ([`replay::run_replay`]).
//! - [`client`]: pose listener and control client used by the tools and the tests.

pub mod client;
pub mod daemon;
pub(crate) mod handoff;
pub(crate) mod messages;
pub mod replay;

use std::path::{Path, PathBuf};

use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe, request_response};

use crate::error::{Error, Result};
pub use messages::{
    CONTROL_TEXT_CAPACITY, PIXEL_FORMAT_BGR8, PIXEL_FORMAT_GRAY8, PIXEL_FORMAT_RGB8,
    PIXEL_FORMAT_RGBA8,
};
pub use messages::{
    ControlCommand, ControlRequest, ControlResponse, DaemonStats, FrameHeader, HeaderRejection,
    PoseMessage,
};

/// The iceoryx2 service flavour every process uses (inter-process, shared memory).
pub type IpcService = ipc::Service;
/// The frame service: `[u8]` pixels behind a [`FrameHeader`].
pub type FrameService = publish_subscribe::PortFactory<IpcService, [u8], FrameHeader>;
/// The pose service.
pub type PoseService = publish_subscribe::PortFactory<IpcService, PoseMessage, ()>;
/// The control service.
pub type ControlService =
    request_response::PortFactory<IpcService, ControlRequest, (), ControlResponse, ()>;
/// An event service (wake-ups).
pub type EventService = event::PortFactory<IpcService>;

/// Event id a camera publisher sends on `opengs/<camera>/frames` after each frame.
pub const EVENT_FRAME_PUBLISHED: usize = 1;
/// Event id a control client sends on `opengs/<camera>/frames` after each request (wakes the
/// daemon, which sleeps on that event).
pub const EVENT_CONTROL_REQUEST: usize = 2;
/// Event id the daemon sends on `opengs/<camera>/pose` after each pose.
pub const EVENT_POSE_PUBLISHED: usize = 1;
/// Event id the daemon sends on `opengs/<camera>/pose` after each control response.
pub const EVENT_CONTROL_REPLY: usize = 2;
/// Event id the daemon sends on `opengs/<camera>/pose` after refusing a frame.
pub const EVENT_FRAME_REJECTED: usize = 3;
/// Event id the daemon sends on `opengs/<camera>/pose` once all its ports exist.
pub const EVENT_DAEMON_READY: usize = 4;

/// Depth of the daemon's frame buffer: one, the latest frame (older ones are overwritten).
pub const FRAME_SUBSCRIBER_BUFFER: usize = 1;
/// Frame samples a subscriber may hold at once: the one SLAM is reading.
pub const FRAME_SUBSCRIBER_BORROWED: usize = 1;
/// Frame samples a publisher loans at once: the one it is filling.
pub const FRAME_PUBLISHER_LOANED: usize = 1;
/// Frame subscribers: the daemon, plus one more (a recorder, a viewer, or a restarted daemon
/// before the dead one's port is cleaned).
pub const FRAME_MAX_SUBSCRIBERS: usize = 2;
/// Frame publishers (a restarted driver may overlap with its dead predecessor until cleanup).
pub const FRAME_MAX_PUBLISHERS: usize = 2;
/// Default largest frame the publisher pre-allocates for: 1920 x 1280 RGB.
pub const DEFAULT_MAX_FRAME_BYTES: usize = 1920 * 1280 * 3;

/// Samples a frame publisher needs so that it can always loan: every subscriber's buffer plus
/// what it borrows, plus the publisher's own loan (iceoryx2's worst case for this service; set
/// explicitly so that the memory it costs is visible: 5 x 7.4 MB at 1920 x 1280 RGB).
pub const fn frame_pool_size() -> usize {
    FRAME_MAX_SUBSCRIBERS * (FRAME_SUBSCRIBER_BUFFER + FRAME_SUBSCRIBER_BORROWED)
        + FRAME_PUBLISHER_LOANED
}

/// Pose buffer per subscriber (listeners that fall behind lose the oldest poses, never block).
pub const POSE_SUBSCRIBER_BUFFER: usize = 16;
/// Pose subscribers.
pub const POSE_MAX_SUBSCRIBERS: usize = 8;

/// Where the iceoryx2 resources of a deployment live: a file prefix (shared memory in /dev/shm
/// and sockets carry it) and a root directory for service and node records. Processes only see
/// each other when both agree, so tests give every run its own pair.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IpcSettings {
    /// File-name prefix of every resource (iceoryx2's default is `iox2_`).
    pub prefix: String,
    /// Root directory (iceoryx2's default is `/tmp/iceoryx2/`).
    pub root: Option<PathBuf>,
}

impl Default for IpcSettings {
    fn default() -> Self {
        Self {
            prefix: "iox2_".into(),
            root: None,
        }
    }
}

impl IpcSettings {
    /// The iceoryx2 configuration.
    pub fn iceoryx_config(&self) -> Result<Config> {
        let mut config = Config::default();
        config.global.prefix = FileName::new(self.prefix.as_bytes())
            .map_err(|e| Error::invalid("ipc prefix", format!("{:?}: {e:?}", self.prefix)))?;
        if let Some(root) = &self.root {
            let mut text = root.to_string_lossy().into_owned();
            if !text.ends_with('/') {
                text.push('/');
            }
            let path = iceoryx2::prelude::Path::new(text.as_bytes())
                .map_err(|e| Error::invalid("ipc root", format!("{text:?}: {e:?}")))?;
            std::fs::create_dir_all(root).map_err(|e| Error::io(root, e))?;
            config.global.set_root_path(&path);
        }
        Ok(config)
    }

    /// A node named `name`; iceoryx2 installs its SIGINT/SIGTERM handler, which
    /// [`Node::wait`] reports (the only signal handling of the processes).
    pub fn node(&self, name: &str) -> Result<Node<IpcService>> {
        let config = self.iceoryx_config()?;
        let node_name =
            NodeName::new(name).map_err(|e| Error::invalid("node name", format!("{e:?}")))?;
        NodeBuilder::new()
            .name(&node_name)
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<IpcService>()
            .map_err(|e| ipc_error("create node", e))
    }
}

/// The service names of one camera.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    /// Frames (pub-sub) and their wake-up event.
    pub frames: String,
    /// Poses (pub-sub) and the daemon's event.
    pub pose: String,
    /// The control service (request-response).
    pub control: String,
}

impl ServiceNames {
    /// `opengs/<camera>/frames`, `opengs/<camera>/pose`, `opengs/<camera>/control`.
    pub fn for_camera(camera: &str) -> Result<Self> {
        if camera.is_empty() || camera.contains('/') || camera.chars().any(char::is_whitespace) {
            return Err(Error::invalid(
                "camera name",
                format!("{camera:?} must be non-empty, without '/' or spaces"),
            ));
        }
        Ok(Self {
            frames: format!("opengs/{camera}/frames"),
            pose: format!("opengs/{camera}/pose"),
            control: format!("opengs/{camera}/control"),
        })
    }
}

/// Wraps an iceoryx2 error with what was being done.
pub(crate) fn ipc_error(what: &str, e: impl std::fmt::Debug) -> Error {
    Error::Ipc(format!("{what}: {e:?}"))
}

fn service_name(name: &str) -> Result<ServiceName> {
    ServiceName::new(name).map_err(|e| Error::invalid("service name", format!("{name:?}: {e:?}")))
}

/// Opens (or creates) the frame service. Every process opens it with these same settings, so
/// whoever comes first creates a compatible one.
pub fn open_frame_service(node: &Node<IpcService>, names: &ServiceNames) -> Result<FrameService> {
    node.service_builder(&service_name(&names.frames)?)
        .publish_subscribe::<[u8]>()
        .user_header::<FrameHeader>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(FRAME_SUBSCRIBER_BUFFER)
        .subscriber_max_borrowed_samples(FRAME_SUBSCRIBER_BORROWED)
        .history_size(0)
        .max_subscribers(FRAME_MAX_SUBSCRIBERS)
        .max_publishers(FRAME_MAX_PUBLISHERS)
        .open_or_create()
        .map_err(|e| ipc_error(&format!("open frame service {}", names.frames), e))
}

/// Opens (or creates) the pose service.
pub fn open_pose_service(node: &Node<IpcService>, names: &ServiceNames) -> Result<PoseService> {
    node.service_builder(&service_name(&names.pose)?)
        .publish_subscribe::<PoseMessage>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(POSE_SUBSCRIBER_BUFFER)
        .history_size(1)
        .max_subscribers(POSE_MAX_SUBSCRIBERS)
        .max_publishers(2)
        .open_or_create()
        .map_err(|e| ipc_error(&format!("open pose service {}", names.pose), e))
}

/// Opens (or creates) an event service named `name` (the frame or the pose channel's).
pub fn open_event_service(node: &Node<IpcService>, name: &str) -> Result<EventService> {
    node.service_builder(&service_name(name)?)
        .event()
        .max_listeners(16)
        .max_notifiers(16)
        .open_or_create()
        .map_err(|e| ipc_error(&format!("open event service {name}"), e))
}

/// Opens (or creates) the control service.
pub fn open_control_service(
    node: &Node<IpcService>,
    names: &ServiceNames,
) -> Result<ControlService> {
    node.service_builder(&service_name(&names.control)?)
        .request_response::<ControlRequest, ControlResponse>()
        .enable_safe_overflow_for_requests(true)
        .enable_safe_overflow_for_responses(true)
        .max_servers(2)
        .max_clients(8)
        .open_or_create()
        .map_err(|e| ipc_error(&format!("open control service {}", names.control), e))
}

/// Removes the stale resources of dead processes (nodes) under `node`'s configuration; returns
/// how many dead nodes were cleaned.
pub fn cleanup_dead_nodes(node: &Node<IpcService>) -> u64 {
    let state = node.try_cleanup_dead_nodes();
    if state.cleanups > 0 || state.failed_cleanups > 0 {
        tracing::info!(
            cleaned = state.cleanups,
            failed = state.failed_cleanups,
            "removed stale iceoryx2 resources of dead processes"
        );
    }
    state.cleanups
}

/// True when `path`'s parent exists (or it has none), for output paths given over the control
/// channel.
pub(crate) fn parent_exists(path: &Path) -> bool {
    path.parent()
        .is_none_or(|p| p.as_os_str().is_empty() || p.is_dir())
}

/// Nodes (processes' iceoryx2 handles) registered under one deployment's settings.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NodeCensus {
    /// Nodes whose process runs.
    pub alive: usize,
    /// Nodes whose process died without cleaning up (stale resources).
    pub dead: usize,
    /// Nodes that could not be inspected.
    pub other: usize,
}

/// Counts the nodes registered under `settings` (for monitoring and the fault tests).
pub fn node_census(settings: &IpcSettings) -> Result<NodeCensus> {
    let config = settings.iceoryx_config()?;
    let mut census = NodeCensus::default();
    Node::<IpcService>::list(&config, |state| {
        match state {
            NodeState::Alive(_) => census.alive += 1,
            NodeState::Dead(_) => census.dead += 1,
            _ => census.other += 1,
        }
        CallbackProgression::Continue
    })
    .map_err(|e| ipc_error("list nodes", e))?;
    Ok(census)
}
