//! The daemon's fault behaviour with real processes: `opengs-slamd`, camera publishers
//! (`opengs-ipc replay`), pose subscribers, kills. The SLAM configuration is the `ci` preset on
//! 64 x 48 synthetic frames: these tests are about IPC, not tracking quality.
//!
//! Every test runs under its own iceoryx2 prefix and root (parallel-safe), waits on events with
//! generous deadlines (the machine may be 2 busy cores), and checks at the end that nothing with
//! its prefix is left in /dev/shm.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use opengs_slam::dataset::synthetic::{SyntheticConfig, SyntheticStreet};
use opengs_slam::imgproc::PixelFormat;
use opengs_slam::ipc::client::{ControlClient, PoseListener};
use opengs_slam::ipc::{ControlCommand, ControlRequest, ControlResponse, FrameHeader, PoseMessage};
use opengs_slam::ipc::{
    EVENT_DAEMON_READY, EVENT_FRAME_PUBLISHED, EVENT_FRAME_REJECTED, IpcSettings, ServiceNames,
    node_census, open_event_service, open_frame_service,
};
use opengs_slam::system::{CameraSection, SlamConfig};

pub(crate) const W: u32 = 64;
pub(crate) const H: u32 = 48;
pub(crate) const FRAME_BYTES: usize = (W * H * 3) as usize;
/// Capture interval of the synthetic street (10 Hz).
pub(crate) const FRAME_NS: i64 = 100_000_000;
pub(crate) const LONG: Duration = Duration::from_secs(90);
pub(crate) const CAMERA: &str = "cam0";

/// One test's world: a temporary root, a unique prefix, log files, children killed on drop.
pub(crate) struct World {
    pub(crate) dir: tempfile::TempDir,
    pub(crate) ipc: IpcSettings,
    children: Vec<(String, Child)>,
}

impl World {
    pub(crate) fn new(name: &str) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let ipc = IpcSettings {
            prefix: format!("ogs{}{name}_", std::process::id()),
            root: Some(dir.path().join("iox2")),
        };
        let config = SlamConfig::preset(
            "ci",
            CameraSection {
                width: W,
                height: H,
                // The synthetic street's 80-degree horizontal field of view.
                fx: 32.0 / 40f64.to_radians().tan(),
                fy: 32.0 / 40f64.to_radians().tan(),
                cx: 31.5,
                cy: 23.5,
                distortion: None,
                t_vehicle_camera: None,
                height_m: None,
            },
        )
        .unwrap();
        std::fs::write(
            dir.path().join("slam.toml"),
            config.to_toml_string().unwrap(),
        )
        .unwrap();
        Self {
            dir,
            ipc,
            children: Vec::new(),
        }
    }

    pub(crate) fn ipc_args(&self) -> Vec<String> {
        vec![
            "--camera".into(),
            CAMERA.into(),
            "--iox-prefix".into(),
            self.ipc.prefix.clone(),
            "--iox-root".into(),
            self.ipc.root.as_ref().unwrap().display().to_string(),
        ]
    }

    pub(crate) fn spawn(&mut self, label: &str, exe: &str, args: Vec<String>, stdout: Stdio) {
        let log = std::fs::File::create(self.dir.path().join(format!("{label}.log"))).unwrap();
        let child = Command::new(exe)
            .args(args)
            .env("RUST_LOG", "info")
            .stdout(stdout)
            .stderr(log)
            .spawn()
            .unwrap();
        self.children.push((label.to_string(), child));
    }

    pub(crate) fn spawn_daemon(&mut self, label: &str) {
        self.spawn_daemon_with(label, &[], &[]);
    }

    /// The daemon with `extra` arguments and `env` variables.
    pub(crate) fn spawn_daemon_with(
        &mut self,
        label: &str,
        extra: &[String],
        env: &[(&str, &str)],
    ) {
        let mut args = self.ipc_args();
        args.push("--config".into());
        args.push(self.dir.path().join("slam.toml").display().to_string());
        args.extend_from_slice(extra);
        let log = std::fs::File::create(self.dir.path().join(format!("{label}.log"))).unwrap();
        let child = Command::new(env!("CARGO_BIN_EXE_opengs-slamd"))
            .args(args)
            .env("RUST_LOG", "info")
            .envs(env.iter().copied())
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .unwrap();
        self.children.push((label.to_string(), child));
    }

    pub(crate) fn spawn_publisher(&mut self, label: &str, start_frame: usize) {
        let mut args = self.ipc_args();
        args.extend(
            [
                "replay",
                "--source",
                "synthetic:64x48:1000",
                "--fps",
                "20",
                "--max-frame-bytes",
                &FRAME_BYTES.to_string(),
                "--start-frame",
                &start_frame.to_string(),
            ]
            .map(String::from),
        );
        self.spawn(label, env!("CARGO_BIN_EXE_opengs-ipc"), args, Stdio::null());
    }

    pub(crate) fn index(&self, label: &str) -> usize {
        match self.children.iter().position(|(l, _)| l == label) {
            Some(i) => i,
            None => panic!("no child {label}"),
        }
    }

    pub(crate) fn child(&mut self, label: &str) -> &mut Child {
        let i = self.index(label);
        &mut self.children[i].1
    }

    pub(crate) fn alive(&mut self, label: &str) -> bool {
        self.child(label).try_wait().unwrap().is_none()
    }

    pub(crate) fn sigkill(&mut self, label: &str) {
        let i = self.index(label);
        let (_, mut child) = self.children.remove(i);
        child.kill().unwrap();
        child.wait().unwrap();
    }

    /// Sends `signal` (`"TERM"`, `"INT"`, ...) to the child `label`.
    pub(crate) fn signal(&mut self, label: &str, signal: &str) {
        let pid = self.child(label).id().to_string();
        let ok = Command::new("kill")
            .args([format!("-{signal}"), pid.clone()])
            .status()
            .unwrap()
            .success();
        assert!(ok, "kill -{signal} {pid}");
    }

    /// SIGTERM, then the exit status (waited for on a thread, with a deadline).
    pub(crate) fn sigterm_and_wait(&mut self, label: &str) -> ExitStatus {
        let pid = self.child(label).id().to_string();
        let ok = Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success();
        assert!(ok, "kill -TERM {pid}");
        self.wait_exit(label)
    }

    pub(crate) fn wait_exit(&mut self, label: &str) -> ExitStatus {
        let i = self.index(label);
        let (label, mut child) = self.children.remove(i);
        let (tx, rx) = mpsc::channel();
        let handle = std::thread::spawn(move || {
            let _ = tx.send(child.wait());
        });
        match rx.recv_timeout(LONG) {
            Ok(r) => {
                handle.join().unwrap();
                r.unwrap()
            }
            Err(_) => panic!("{label} did not exit within {LONG:?}\n{}", self.log(&label)),
        }
    }

    pub(crate) fn log(&self, label: &str) -> String {
        std::fs::read_to_string(self.dir.path().join(format!("{label}.log"))).unwrap_or_default()
    }

    pub(crate) fn listener(&self, name: &str) -> PoseListener {
        PoseListener::new(&self.ipc, CAMERA, name).unwrap()
    }

    pub(crate) fn control(&self, command: ControlCommand, path: &str) -> ControlResponse {
        let client = ControlClient::new(&self.ipc, CAMERA, "test-control").unwrap();
        client
            .request(ControlRequest::new(command, path).unwrap(), LONG)
            .unwrap()
    }

    /// After every process has ended: cleans what killed ones left and checks /dev/shm.
    pub(crate) fn assert_no_leftovers(&mut self) {
        assert!(self.children.is_empty(), "children still running");
        // Creating a node removes the resources of dead nodes.
        let node = self.ipc.node("test-cleanup").unwrap();
        opengs_slam::ipc::cleanup_dead_nodes(&node);
        drop(node);
        let census = node_census(&self.ipc).unwrap();
        assert_eq!(census.dead, 0, "{census:?}");
        let left = self.shm_entries();
        // What may stay is iceoryx2's domain-wide node counter (persistent by design, shared by
        // every process of the domain); everything of the services and nodes must be gone.
        assert!(
            left.iter().all(|n| n.ends_with(".global_mgmt")),
            "left in /dev/shm: {left:?}"
        );
        let config = self.ipc.iceoryx_config().unwrap();
        // SAFETY: every process of this test's domain (prefix + root) has ended.
        unsafe {
            iceoryx2::testing::remove_global_mgmt_segment::<opengs_slam::ipc::IpcService>(&config)
                .unwrap();
        }
        let left = self.shm_entries();
        assert!(left.is_empty(), "left in /dev/shm: {left:?}");
    }

    pub(crate) fn shm_entries(&self) -> Vec<String> {
        std::fs::read_dir("/dev/shm")
            .unwrap()
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with(&self.ipc.prefix))
            .collect()
    }
}

impl Drop for World {
    fn drop(&mut self) {
        for (_, c) in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

pub(crate) fn wait_ready(
    world: &World,
    listener: &mut PoseListener,
    label: &str,
    ready_count: u64,
) {
    assert!(
        listener
            .wait_for_event(EVENT_DAEMON_READY, ready_count, LONG)
            .unwrap(),
        "daemon not ready\n{}",
        world.log(label)
    );
}

pub(crate) fn wait_pose(
    world: &World,
    listener: &mut PoseListener,
    label: &str,
    accept: impl FnMut(&PoseMessage) -> bool,
) -> PoseMessage {
    match listener.wait_for_pose(LONG, accept).unwrap() {
        Some(p) => p,
        None => panic!("no matching pose within {LONG:?}\n{}", world.log(label)),
    }
}

#[test]
fn publisher_killed_and_restarted_later_is_a_new_publisher_after_a_gap() {
    let mut w = World::new("pubkill");
    let mut poses = w.listener("test-poses");
    w.spawn_daemon("daemon");
    wait_ready(&w, &mut poses, "daemon", 1);
    w.spawn_publisher("pub1", 0);
    let mut last_before = 0u64;
    wait_pose(&w, &mut poses, "daemon", |p| {
        last_before = last_before.max(p.sequence);
        p.sequence >= 5
    });
    w.sigkill("pub1");
    // Restart well after anything the first publisher can have reached: frame 600 = 60 s.
    w.spawn_publisher("pub2", 600);
    let after = wait_pose(&w, &mut poses, "daemon", |p| {
        p.capture_timestamp_ns >= 600 * FRAME_NS
    });
    assert!(w.alive("daemon"), "daemon died\n{}", w.log("daemon"));
    assert!(after.sequence < 600, "sequence numbers restart: {after:?}");
    // It keeps tracking the new publisher's frames (the poses keep coming, in order).
    let later = wait_pose(&w, &mut poses, "daemon", |p| p.sequence > after.sequence);
    assert!(later.frame_id > after.frame_id);

    let stats = w.control(ControlCommand::Stats, "").stats;
    assert_eq!(stats.publishers_seen, 2, "{stats:?}");
    // The gap spans the frames the first publisher never sent: from its last (>= frame 5)
    // to frame 600, at 10 Hz capture times.
    let gap_s = stats.last_gap_ns as f64 * 1e-9;
    assert!((1.0..60.0).contains(&gap_s), "{stats:?}");
    let expected_frames = (stats.last_gap_ns as f64 / FRAME_NS as f64).round() as u64 - 1;
    assert_eq!(stats.last_gap_frames, expected_frames, "{stats:?}");
    assert!(w.log("daemon").contains("new publisher after a gap"));

    assert!(w.sigterm_and_wait("pub2").success(), "{}", w.log("pub2"));
    let code = w.sigterm_and_wait("daemon");
    assert!(code.success(), "daemon exit {code}\n{}", w.log("daemon"));
    drop(poses);
    w.assert_no_leftovers();
}

/// Reads the pose-printing tool's stdout on a thread; the receiver gets each line.
fn lines(stdout: ChildStdout) -> mpsc::Receiver<String> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines() {
            let Ok(line) = line else { return };
            if tx.send(line).is_err() {
                return;
            }
        }
    });
    rx
}

#[test]
fn a_dead_pose_subscriber_never_blocks_the_daemon() {
    let mut w = World::new("subdie");
    let mut poses = w.listener("test-poses");
    w.spawn_daemon("daemon");
    wait_ready(&w, &mut poses, "daemon", 1);
    let mut args = w.ipc_args();
    args.push("poses".into());
    w.spawn(
        "subscriber",
        env!("CARGO_BIN_EXE_opengs-ipc"),
        args,
        Stdio::piped(),
    );
    let out = lines(w.child("subscriber").stdout.take().unwrap());
    // Its header line comes once its subscriber exists.
    let header = out.recv_timeout(LONG).unwrap();
    assert!(header.starts_with('#'), "{header}");
    w.spawn_publisher("pub", 0);
    let line = out.recv_timeout(LONG).unwrap();
    assert!(line.split(' ').count() == 12, "{line}");
    w.sigkill("subscriber");
    // The dead subscriber's buffer (16) fills within a second; the daemon goes on for many more.
    let killed_at = wait_pose(&w, &mut poses, "daemon", |_| true).sequence;
    wait_pose(&w, &mut poses, "daemon", |p| p.sequence >= killed_at + 40);
    assert!(w.alive("daemon"));
    let stats = w.control(ControlCommand::Stats, "").stats;
    assert!(stats.poses_published >= 40, "{stats:?}");

    assert!(w.sigterm_and_wait("pub").success(), "{}", w.log("pub"));
    assert!(
        w.sigterm_and_wait("daemon").success(),
        "{}",
        w.log("daemon")
    );
    drop(poses);
    w.assert_no_leftovers();
}

#[test]
fn a_restarted_daemon_cleans_up_and_continues_while_the_publisher_never_blocks() {
    let mut w = World::new("dkill");
    let mut poses = w.listener("test-poses");
    w.spawn_daemon("daemon1");
    wait_ready(&w, &mut poses, "daemon1", 1);
    w.spawn_publisher("pub", 0);
    let before = wait_pose(&w, &mut poses, "daemon1", |p| p.sequence >= 3);
    w.sigkill("daemon1");
    assert_eq!(
        node_census(&w.ipc).unwrap().dead,
        1,
        "the killed daemon's node is stale"
    );

    w.spawn_daemon("daemon2");
    wait_ready(&w, &mut poses, "daemon2", 2);
    // The new daemon removed the dead one's resources before opening the services.
    assert_eq!(node_census(&w.ipc).unwrap().dead, 0);
    // The same publisher (no sequence reset) went on meanwhile: it never waited for a reader.
    let after = wait_pose(&w, &mut poses, "daemon2", |p| p.frame_id >= 2);
    assert!(after.sequence > before.sequence + 2, "{before:?} {after:?}");
    assert!(w.alive("pub"), "publisher died\n{}", w.log("pub"));
    let stats = w.control(ControlCommand::Stats, "").stats;
    assert_eq!(stats.publishers_seen, 1, "{stats:?}");
    assert!(stats.frames_processed >= 3, "{stats:?}");

    assert!(w.sigterm_and_wait("pub").success(), "{}", w.log("pub"));
    assert!(
        w.sigterm_and_wait("daemon2").success(),
        "{}",
        w.log("daemon2")
    );
    drop(poses);
    w.assert_no_leftovers();
}

/// A publisher inside the test, for headers no real driver would send.
struct RawPublisher {
    _node: iceoryx2::prelude::Node<opengs_slam::ipc::IpcService>,
    publisher:
        iceoryx2::port::publisher::Publisher<opengs_slam::ipc::IpcService, [u8], FrameHeader>,
    notifier: iceoryx2::port::notifier::Notifier<opengs_slam::ipc::IpcService>,
}

impl RawPublisher {
    fn new(ipc: &IpcSettings) -> Self {
        let names = ServiceNames::for_camera(CAMERA).unwrap();
        let node = ipc.node("test-raw-publisher").unwrap();
        let publisher = open_frame_service(&node, &names)
            .unwrap()
            .publisher_builder()
            .initial_max_slice_len(2 * FRAME_BYTES)
            .create()
            .unwrap();
        let notifier = open_event_service(&node, &names.frames)
            .unwrap()
            .notifier_builder()
            .create()
            .unwrap();
        Self {
            _node: node,
            publisher,
            notifier,
        }
    }

    fn send(&self, header: FrameHeader, payload: &[u8]) {
        let mut s = self.publisher.loan_slice_uninit(payload.len()).unwrap();
        *s.user_header_mut() = header;
        s.write_from_slice(payload).send().unwrap();
        self.notifier
            .notify_with_custom_event_id(iceoryx2::prelude::EventId::new(EVENT_FRAME_PUBLISHED))
            .unwrap();
    }
}

#[test]
fn malformed_headers_are_rejected_counted_and_survived() {
    let mut w = World::new("malformed");
    let mut poses = w.listener("test-poses");
    w.spawn_daemon("daemon");
    wait_ready(&w, &mut poses, "daemon", 1);
    let street = SyntheticStreet::new(SyntheticConfig {
        width: W,
        height: H,
        frames: 10,
        ..SyntheticConfig::default()
    })
    .unwrap();
    let raw = RawPublisher::new(&w.ipc);
    let frame = |i: usize| street.render(i).unwrap();
    let good = |seq: u64, i: usize| {
        let f = frame(i);
        (
            FrameHeader::packed(seq, f.timestamp.nanos(), W, H, PixelFormat::Rgb8, 0),
            f.rgb.into_raw(),
        )
    };

    let (h0, p0) = good(0, 0);
    raw.send(h0, &p0);
    wait_pose(&w, &mut poses, "daemon", |p| p.sequence == 0);

    let (h, p) = good(1, 1);
    let bad = [
        // Zero size.
        FrameHeader { width: 0, ..h },
        // Unknown format.
        FrameHeader {
            pixel_format: 99,
            ..h
        },
        // Size not matching width x height x bytes per pixel (RGBA claimed on RGB bytes).
        FrameHeader {
            pixel_format: opengs_slam::ipc::PIXEL_FORMAT_RGBA8,
            stride_bytes: W * 4,
            ..h
        },
    ];
    for (k, header) in bad.iter().enumerate() {
        raw.send(
            FrameHeader {
                sequence: 1 + k as u64,
                ..*header
            },
            &p,
        );
        assert!(
            poses
                .wait_for_event(EVENT_FRAME_REJECTED, 1 + k as u64, LONG)
                .unwrap(),
            "rejection {k} not reported\n{}",
            w.log("daemon")
        );
    }
    // A well-formed frame of the wrong size for the camera: refused by SLAM, also counted.
    raw.send(
        FrameHeader::packed(
            4,
            h.capture_timestamp_ns,
            W / 2,
            H / 2,
            PixelFormat::Gray8,
            0,
        ),
        &vec![128u8; (W * H / 4) as usize],
    );
    assert!(poses.wait_for_event(EVENT_FRAME_REJECTED, 4, LONG).unwrap());
    // And it still tracks.
    let (h5, p5) = good(5, 2);
    raw.send(h5, &p5);
    let pose = wait_pose(&w, &mut poses, "daemon", |p| p.sequence == 5);
    assert_eq!(pose.capture_timestamp_ns, h5.capture_timestamp_ns);

    let stats = w.control(ControlCommand::Stats, "").stats;
    assert_eq!(
        (
            stats.frames_received,
            stats.frames_processed,
            stats.frames_rejected_header,
            stats.rejected_zero_size,
            stats.rejected_unknown_format,
            stats.rejected_size_mismatch,
            stats.frames_rejected_slam,
            stats.frames_dropped,
        ),
        (6, 2, 3, 1, 1, 1, 1, 0),
        "{stats:?}"
    );
    let log = w.log("daemon");
    for reason in ["zero_size", "unknown_format", "size_mismatch"] {
        assert!(log.contains(reason), "{reason} not logged");
    }

    // The other control commands, over the same channel. Two frames of 64x48 never
    // initialise: there is no map to export, render or resume, and the control channel must
    // carry each refusal back (maps and sessions themselves are tested in system_session.rs,
    // ffi.rs and daemon_save.rs) and leave nothing behind.
    let map = w.dir.path().join("map.ply");
    let r = w.control(ControlCommand::ExportMap, &map.display().to_string());
    assert_ne!(r.status, 0);
    assert!(r.message().contains("no map yet"), "{}", r.message());
    assert!(!map.exists());
    let view = w.dir.path().join("view.png");
    let r = w.control(ControlCommand::RenderView, &view.display().to_string());
    assert_ne!(r.status, 0);
    assert!(r.message().contains("no map yet"), "{}", r.message());
    assert!(!view.exists());
    let session = w.dir.path().join("session");
    let r = w.control(ControlCommand::SaveSession, &session.display().to_string());
    assert_ne!(r.status, 0);
    assert!(r.message().contains("no map yet"), "{}", r.message());
    assert!(!session.exists());
    let r = w.control(
        ControlCommand::ExportMap,
        &no_such_dir(w.dir.path()).display().to_string(),
    );
    assert_ne!(r.status, 0);

    let r = w.control(ControlCommand::Shutdown, "");
    assert_eq!(r.status, 0);
    assert!(w.wait_exit("daemon").success(), "{}", w.log("daemon"));
    drop(raw);
    drop(poses);
    w.assert_no_leftovers();
}

fn no_such_dir(root: &Path) -> PathBuf {
    root.join("missing").join("map.ply")
}
