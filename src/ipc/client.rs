//! The other ends of the daemon's services: a pose listener and a control client, as a
//! navigation stack, a monitoring tool or a test uses them.

use std::time::{Duration, Instant};

use iceoryx2::port::client::Client;
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use crate::error::{Error, Result};

use super::messages::{ControlRequest, ControlResponse, PoseMessage};
use super::{
    EVENT_CONTROL_REQUEST, IpcService, IpcSettings, ServiceNames, ipc_error, open_control_service,
    open_event_service, open_pose_service,
};

/// Event counts by id seen on the pose event service (ids above the table are counted in the
/// last slot).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EventCounts(pub [u64; 8]);

impl EventCounts {
    fn add(&mut self, id: usize, count: u64) {
        let i = id.min(self.0.len() - 1);
        self.0[i] += count;
    }

    /// Events with `id` seen so far.
    pub fn get(&self, id: usize) -> u64 {
        self.0[id.min(self.0.len() - 1)]
    }
}

/// Subscribes to a camera's poses and sleeps on the daemon's event.
pub struct PoseListener {
    node: Node<IpcService>,
    poses: Subscriber<IpcService, PoseMessage, ()>,
    events: Listener<IpcService>,
    counts: EventCounts,
}

impl std::fmt::Debug for PoseListener {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PoseListener")
            .field("counts", &self.counts)
            .finish_non_exhaustive()
    }
}

impl PoseListener {
    /// A listener on `camera`'s pose service, as node `node_name`.
    pub fn new(ipc: &IpcSettings, camera: &str, node_name: &str) -> Result<Self> {
        let names = ServiceNames::for_camera(camera)?;
        let node = ipc.node(node_name)?;
        let poses = open_pose_service(&node, &names)?
            .subscriber_builder()
            .create()
            .map_err(|e| ipc_error("create pose subscriber", e))?;
        let events = open_event_service(&node, &names.pose)?
            .listener_builder()
            .create()
            .map_err(|e| ipc_error("create pose listener", e))?;
        Ok(Self {
            node,
            poses,
            events,
            counts: EventCounts::default(),
        })
    }

    /// The node (for `wait`, signals).
    pub fn node(&self) -> &Node<IpcService> {
        &self.node
    }

    /// Event counts seen so far.
    pub fn counts(&self) -> EventCounts {
        self.counts
    }

    /// Sleeps until the daemon signals (or `timeout`), then hands every waiting pose to `f`.
    /// Returns false when a signal interrupted the wait.
    pub fn wait_once(
        &mut self,
        timeout: Duration,
        mut f: impl FnMut(&PoseMessage),
    ) -> Result<bool> {
        let counts = &mut self.counts;
        let interrupted = match self
            .events
            .timed_wait(|e| counts.add(e.id.as_value(), e.count), timeout)
        {
            Ok(_) => false,
            Err(ListenerWaitError::InterruptSignal) => true,
            Err(e) => return Err(ipc_error("wait for pose events", e)),
        };
        while let Some(sample) = self
            .poses
            .receive()
            .map_err(|e| ipc_error("receive pose", e))?
        {
            f(sample.payload());
        }
        Ok(!interrupted)
    }

    /// Waits up to `timeout` for a pose `accept`ed by the predicate; every pose received meanwhile
    /// goes through it. `None` on timeout.
    pub fn wait_for_pose(
        &mut self,
        timeout: Duration,
        mut accept: impl FnMut(&PoseMessage) -> bool,
    ) -> Result<Option<PoseMessage>> {
        let deadline = Instant::now() + timeout;
        loop {
            let mut found = None;
            self.wait_once(remaining(deadline), |p| {
                if found.is_none() && accept(p) {
                    found = Some(*p);
                }
            })?;
            if found.is_some() {
                return Ok(found);
            }
            if Instant::now() >= deadline {
                return Ok(None);
            }
        }
    }

    /// Waits up to `timeout` until `count` events with `id` have been seen in total.
    pub fn wait_for_event(&mut self, id: usize, count: u64, timeout: Duration) -> Result<bool> {
        let deadline = Instant::now() + timeout;
        while self.counts.get(id) < count {
            if Instant::now() >= deadline {
                return Ok(false);
            }
            self.wait_once(remaining(deadline), |_| {})?;
        }
        Ok(true)
    }
}

fn remaining(deadline: Instant) -> Duration {
    deadline
        .saturating_duration_since(Instant::now())
        .max(Duration::from_millis(1))
}

/// Sends control requests to a camera's daemon and waits for the answers.
pub struct ControlClient {
    _node: Node<IpcService>,
    client: Client<IpcService, ControlRequest, (), ControlResponse, ()>,
    wake: Notifier<IpcService>,
    replies: Listener<IpcService>,
}

impl std::fmt::Debug for ControlClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ControlClient").finish_non_exhaustive()
    }
}

impl ControlClient {
    /// A client of `camera`'s control service, as node `node_name`.
    pub fn new(ipc: &IpcSettings, camera: &str, node_name: &str) -> Result<Self> {
        let names = ServiceNames::for_camera(camera)?;
        let node = ipc.node(node_name)?;
        let client = open_control_service(&node, &names)?
            .client_builder()
            .create()
            .map_err(|e| ipc_error("create control client", e))?;
        let wake = open_event_service(&node, &names.frames)?
            .notifier_builder()
            .create()
            .map_err(|e| ipc_error("create control notifier", e))?;
        let replies = open_event_service(&node, &names.pose)?
            .listener_builder()
            .create()
            .map_err(|e| ipc_error("create control reply listener", e))?;
        Ok(Self {
            _node: node,
            client,
            wake,
            replies,
        })
    }

    /// Sends `request`, wakes the daemon and waits up to `timeout` for its response.
    pub fn request(&self, request: ControlRequest, timeout: Duration) -> Result<ControlResponse> {
        let pending = self
            .client
            .send_copy(request)
            .map_err(|e| ipc_error("send control request", e))?;
        if pending.number_of_server_connections() == 0 {
            return Err(Error::Ipc("control request: no daemon is serving".into()));
        }
        self.wake
            .notify_with_custom_event_id(EventId::new(EVENT_CONTROL_REQUEST))
            .map_err(|e| ipc_error("wake the daemon", e))?;
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(response) = pending
                .receive()
                .map_err(|e| ipc_error("receive control response", e))?
            {
                return Ok(*response.payload());
            }
            if Instant::now() >= deadline {
                return Err(Error::Ipc(format!(
                    "control request: no response within {timeout:?}"
                )));
            }
            match self.replies.timed_wait(|_| {}, remaining(deadline)) {
                Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
                Err(e) => return Err(ipc_error("wait for control response", e)),
            }
        }
    }
}
