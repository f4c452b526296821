//! IPC figures between real processes, two parts (figures, never assertions on wall-clock time):
//!
//! `transport`: the daemon's iceoryx2 frame service (zero-copy: the publisher writes the pixels
//! once into shared memory, the subscriber reads them in place) against the same frames copied
//! through a Unix socket. Each frame goes in lockstep (publish, receive, acknowledge), so the
//! latency is one frame's publish-to-receive time (wall clock across processes) and the
//! throughput is what one frame in flight sustains. The publisher writes every pixel of every
//! frame in both transports; the receiver reads one byte per 4 KiB page (so the pages are really
//! mapped in / copied).
//!
//! `e2e`: frame in to pose out through the real daemon loop ([`Daemon`] in a child process, a
//! tiny SLAM configuration). This process is the camera (it loans a sample, writes the frame,
//! stamps the capture time on the wall clock, sends) and the pose subscriber (pose receive time
//! minus capture time = total latency); the daemon reports when it took each frame and how long
//! `Slam::push_frame` ran ([`FrameTiming`]). First in lockstep (next frame once the pose is back),
//! then overloaded (frames published faster than SLAM sustains: the latest-frame policy drops
//! the rest, and the latency must stay bounded), and a baseline: the same frame memcpy'd into a
//! `Vec`, what a copying path would pay per frame.
//!
//! `cargo bench --bench ipc_transport --no-default-features --features ipc [-- transport|e2e]`

use std::cell::RefCell;
use std::collections::HashMap;
use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::rc::Rc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use iceoryx2::prelude::*;
use opengs_slam::dataset::synthetic::{SyntheticConfig, SyntheticStreet};
use opengs_slam::imgproc::PixelFormat;
use opengs_slam::ipc::client::{ControlClient, PoseListener};
use opengs_slam::ipc::daemon::{Daemon, DaemonOptions, FrameTiming, StopReason, unix_time_ns};
use opengs_slam::ipc::{
    ControlCommand, ControlRequest, DaemonStats, EVENT_DAEMON_READY, EVENT_FRAME_PUBLISHED,
    FRAME_PUBLISHER_LOANED, FrameHeader, IpcSettings, PoseMessage, ServiceNames, frame_pool_size,
    open_event_service, open_frame_service,
};
use opengs_slam::system::{CameraSection, Slam, SlamConfig};

const ROLE: &str = "OPENGS_IPC_BENCH_ROLE";
const ACK_SERVICE: &str = "opengs/bench/ack";
const WAIT: Duration = Duration::from_secs(30);

fn now_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

fn touch(bytes: &[u8]) -> u64 {
    bytes.iter().step_by(4096).map(|&b| u64::from(b)).sum()
}

struct Figures {
    median_us: f64,
    p90_us: f64,
    fps: f64,
}

fn figures(mut latencies_ns: Vec<i64>, elapsed: Duration) -> Figures {
    latencies_ns.sort_unstable();
    let n = latencies_ns.len();
    Figures {
        median_us: latencies_ns[n / 2] as f64 * 1e-3,
        p90_us: latencies_ns[(n * 9) / 10] as f64 * 1e-3,
        fps: n as f64 / elapsed.as_secs_f64(),
    }
}

fn spawn_child(role: &str, args: &[String]) -> Child {
    let exe = std::env::current_exe().expect("bench executable path");
    Command::new(exe)
        .env(ROLE, role)
        .args(args)
        .spawn()
        .expect("spawn bench child")
}

fn settings(tag: &str, root: &Path) -> IpcSettings {
    IpcSettings {
        prefix: format!("ogsbench{}{tag}_", std::process::id()),
        root: Some(root.to_path_buf()),
    }
}

/// Receiving side of iceoryx2, in this process; the publisher is a child process.
fn bench_iceoryx(width: u32, height: u32, frames: usize, root: &Path) -> Figures {
    let ipc = settings(&format!("{width}"), root);
    let names = ServiceNames::for_camera("bench").unwrap();
    let node = ipc.node("bench-receiver").unwrap();
    let subscriber = open_frame_service(&node, &names)
        .unwrap()
        .subscriber_builder()
        .create()
        .unwrap();
    let frame_events = open_event_service(&node, &names.frames)
        .unwrap()
        .listener_builder()
        .create()
        .unwrap();
    let ack = open_event_service(&node, ACK_SERVICE)
        .unwrap()
        .notifier_builder()
        .create()
        .unwrap();
    let mut child = spawn_child(
        "iceoryx2",
        &[
            ipc.prefix.clone(),
            root.display().to_string(),
            width.to_string(),
            height.to_string(),
            frames.to_string(),
        ],
    );
    let mut latencies = Vec::with_capacity(frames);
    let mut sink = 0u64;
    let mut start = None;
    while latencies.len() < frames {
        frame_events.timed_wait(|_| {}, WAIT).unwrap();
        while let Some(sample) = subscriber.receive().unwrap() {
            let received = now_ns();
            start.get_or_insert_with(Instant::now);
            sink += touch(sample.payload());
            latencies.push(received - sample.user_header().capture_timestamp_ns);
            drop(sample);
            ack.notify_with_custom_event_id(EventId::new(1)).unwrap();
        }
    }
    let elapsed = start.map(|s| s.elapsed()).unwrap_or_default();
    assert!(child.wait().unwrap().success());
    std::hint::black_box(sink);
    drop((subscriber, frame_events, ack, node));
    // iceoryx2 keeps a domain-wide node counter segment; this domain is private to the bench.
    // SAFETY: both processes of this domain are done with it.
    unsafe {
        let _ = iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(
            &ipc.iceoryx_config().unwrap(),
        );
    }
    // The first frame includes the connection setup.
    figures(latencies.split_off(1), elapsed)
}

fn child_iceoryx(args: &[String]) {
    let ipc = IpcSettings {
        prefix: args[0].clone(),
        root: Some(args[1].clone().into()),
    };
    let (width, height, frames): (u32, u32, usize) = (
        args[2].parse().unwrap(),
        args[3].parse().unwrap(),
        args[4].parse().unwrap(),
    );
    let names = ServiceNames::for_camera("bench").unwrap();
    let node = ipc.node("bench-publisher").unwrap();
    let bytes = (width * height * 3) as usize;
    let publisher = open_frame_service(&node, &names)
        .unwrap()
        .publisher_builder()
        .initial_max_slice_len(bytes)
        .max_loaned_samples(FRAME_PUBLISHER_LOANED)
        .override_sample_preallocation(|_| frame_pool_size())
        .create()
        .unwrap();
    let notifier = open_event_service(&node, &names.frames)
        .unwrap()
        .notifier_builder()
        .create()
        .unwrap();
    let acks = open_event_service(&node, ACK_SERVICE)
        .unwrap()
        .listener_builder()
        .create()
        .unwrap();
    // Wait until the receiver's subscriber is connected.
    while publisher_subscribers(&node, &names) == 0 {
        node.wait(Duration::from_millis(1)).unwrap();
    }
    for k in 0..frames {
        let mut sample = publisher.loan_slice_uninit(bytes).unwrap();
        let value = (k % 251) as u8;
        for b in sample.payload_mut() {
            b.write(value);
        }
        // SAFETY: every element was written just above.
        let mut sample = unsafe { sample.assume_init() };
        *sample.user_header_mut() =
            FrameHeader::packed(k as u64, now_ns(), width, height, PixelFormat::Rgb8, 0);
        sample.send().unwrap();
        notifier
            .notify_with_custom_event_id(EventId::new(EVENT_FRAME_PUBLISHED))
            .unwrap();
        assert!(acks.timed_wait(|_| {}, WAIT).unwrap() > 0, "no ack");
    }
}

fn publisher_subscribers(node: &Node<ipc::Service>, names: &ServiceNames) -> usize {
    use iceoryx2::prelude::PortFactory as _;
    open_frame_service(node, names)
        .unwrap()
        .dynamic_config()
        .number_of_subscribers()
}

/// Receiving side of the socket, in this process; the sender is a child process.
fn bench_socket(width: u32, height: u32, frames: usize, root: &Path) -> Figures {
    let path = root.join(format!("frames{width}.sock"));
    let listener = UnixListener::bind(&path).unwrap();
    let mut child = spawn_child(
        "socket",
        &[
            path.display().to_string(),
            width.to_string(),
            height.to_string(),
            frames.to_string(),
        ],
    );
    let (mut stream, _) = listener.accept().unwrap();
    let bytes = (width * height * 3) as usize;
    let mut buf = vec![0u8; bytes];
    let mut header = [0u8; 16];
    let mut latencies = Vec::with_capacity(frames);
    let mut sink = 0u64;
    let mut start = None;
    for _ in 0..frames {
        stream.read_exact(&mut header).unwrap();
        stream.read_exact(&mut buf).unwrap();
        let received = now_ns();
        start.get_or_insert_with(Instant::now);
        sink += touch(&buf);
        let sent = i64::from_le_bytes(header[8..16].try_into().unwrap());
        latencies.push(received - sent);
        stream.write_all(&[1]).unwrap();
    }
    let elapsed = start.map(|s| s.elapsed()).unwrap_or_default();
    assert!(child.wait().unwrap().success());
    std::hint::black_box(sink);
    figures(latencies.split_off(1), elapsed)
}

fn child_socket(args: &[String]) {
    let (width, height, frames): (u32, u32, usize) = (
        args[1].parse().unwrap(),
        args[2].parse().unwrap(),
        args[3].parse().unwrap(),
    );
    let mut stream = UnixStream::connect(&args[0]).unwrap();
    let bytes = (width * height * 3) as usize;
    let mut buf = vec![0u8; bytes];
    let mut ack = [0u8; 1];
    for k in 0..frames {
        buf.fill((k % 251) as u8);
        let mut header = [0u8; 16];
        header[..8].copy_from_slice(&(k as u64).to_le_bytes());
        header[8..].copy_from_slice(&now_ns().to_le_bytes());
        stream.write_all(&header).unwrap();
        stream.write_all(&buf).unwrap();
        stream.read_exact(&mut ack).unwrap();
    }
}

// ---------------------------------------------------------------------------------------------
// End to end: camera (this process) -> daemon (child process) -> pose subscriber (this process).

const E2E_CAMERA: &str = "e2e";
/// Lockstep frames left out of the figures (SLAM initialisation).
const WARMUP_FRAMES: usize = 5;
/// Distinct renderings of the synthetic street per size (rendering is slow: ~0.2-0.4 s each here).
const DISTINCT_FRAMES: usize = 30;
/// The synthetic street's capture interval (10 Hz), the lockstep phase's shortest period.
const CAMERA_PERIOD: Duration = Duration::from_millis(100);
/// The overload phase's publish rate as a multiple of the rate the lockstep phase sustained.
const OVERLOAD_FACTOR: f64 = 3.0;
/// Timing records the daemon child keeps (more than one size's frames).
const MAX_TIMINGS: usize = 4096;
/// Repetitions of the copy baseline.
const COPY_REPEATS: usize = 50;

/// One frame size of the end-to-end run: the synthetic street is rendered at `width / factor`
/// x `height / factor` and each pixel written as a `factor` x `factor` block (rendering
/// 1920 x 1280 would take longer than the run); SLAM tracks and maps at `1 / factor`, i.e. at
/// the rendered resolution, so the SLAM stage is the tiny configuration at both sizes.
#[derive(Debug, Clone, Copy)]
struct E2eSize {
    width: u32,
    height: u32,
    factor: u32,
    /// Frames in lockstep (the first [`WARMUP_FRAMES`] of them left out of the figures).
    lockstep: usize,
    /// Frames published in the overload phase.
    overload: usize,
}

impl E2eSize {
    fn bytes(self) -> usize {
        (self.width * self.height * 3) as usize
    }
}

/// The `ci` preset at `size`, mapping on its own thread as deployed (the preset maps inline for
/// determinism), tracking and mapping at `1 / factor` of the native size.
fn e2e_config(size: E2eSize) -> SlamConfig {
    // The synthetic street's 80-degree horizontal field of view; the block upscaling keeps the
    // pinhole model with the principal point at the image centre.
    let f = f64::from(size.width) / 2.0 / 40f64.to_radians().tan();
    let camera = CameraSection {
        width: size.width,
        height: size.height,
        fx: f,
        fy: f,
        cx: (f64::from(size.width) - 1.0) / 2.0,
        cy: (f64::from(size.height) - 1.0) / 2.0,
        distortion: None,
        t_vehicle_camera: None,
        height_m: None,
    };
    let mut c = SlamConfig::preset("ci", camera).unwrap();
    c.frame.tracking_scale = 1.0 / f64::from(size.factor);
    c.frame.mapping_scale = 1.0 / f64::from(size.factor);
    c.runtime.deterministic = false;
    c.runtime.async_mapping = true;
    c.validate().unwrap();
    c
}

/// The daemon child: the library's daemon loop on the given settings and configuration (what
/// `opengs-slamd` runs), recording every frame's timing; prints them once it is shut down.
fn child_daemon(args: &[String]) {
    let ipc = IpcSettings {
        prefix: args[0].clone(),
        root: Some(args[1].clone().into()),
    };
    let config = SlamConfig::from_toml_file(Path::new(&args[2])).unwrap();
    let mut options = DaemonOptions::new(E2E_CAMERA);
    options.ipc = ipc;
    let mut daemon = Daemon::new(Slam::new(config).unwrap(), options).unwrap();
    // Pre-sized: the observer runs in the daemon's loop and should not allocate there.
    let timings = Rc::new(RefCell::new(Vec::<FrameTiming>::with_capacity(MAX_TIMINGS)));
    let sink = Rc::clone(&timings);
    daemon.set_frame_observer(move |t| sink.borrow_mut().push(*t));
    assert_eq!(daemon.run().unwrap(), StopReason::ShutdownCommand);
    let mut out = std::io::stdout().lock();
    for t in timings.borrow().iter() {
        writeln!(
            out,
            "{} {} {} {} {}",
            t.sequence,
            t.capture_timestamp_ns,
            t.received_unix_ns,
            t.slam_ns,
            u8::from(t.pose_published)
        )
        .unwrap();
    }
}

fn parse_timings(text: &str) -> HashMap<u64, FrameTiming> {
    text.lines()
        .map(|line| {
            let v: Vec<i64> = line.split(' ').map(|f| f.parse().unwrap()).collect();
            let t = FrameTiming {
                sequence: v[0] as u64,
                capture_timestamp_ns: v[1],
                received_unix_ns: v[2],
                slam_ns: v[3],
                pose_published: v[4] == 1,
            };
            (t.sequence, t)
        })
        .collect()
}

/// Writes frame `rgb` (the small rendering) into `out` as `factor` x `factor` pixel blocks,
/// one output row at a time, with `row` as scratch (one output row).
fn write_upscaled(
    rgb: &image::RgbImage,
    factor: usize,
    row: &mut Vec<u8>,
    out: &mut [std::mem::MaybeUninit<u8>],
) {
    let src_row_bytes = rgb.width() as usize * 3;
    let out_row_bytes = src_row_bytes * factor;
    for (src, dst_rows) in rgb
        .as_raw()
        .chunks_exact(src_row_bytes)
        .zip(out.chunks_exact_mut(out_row_bytes * factor))
    {
        row.clear();
        for px in src.chunks_exact(3) {
            for _ in 0..factor {
                row.extend_from_slice(px);
            }
        }
        for dst in dst_rows.chunks_exact_mut(out_row_bytes) {
            for (d, &v) in dst.iter_mut().zip(row.iter()) {
                d.write(v);
            }
        }
    }
}

/// The index of frame `k` when `n` frames are played forwards, backwards, forwards...: the
/// camera drives up and down the street, so that a few renderings make a continuous trajectory.
fn ping_pong(k: usize, n: usize) -> usize {
    if n < 2 {
        return 0;
    }
    let m = k % (2 * (n - 1));
    if m < n { m } else { 2 * (n - 1) - m }
}

/// The camera side: a frame publisher like a driver's (`ipc::replay` settings).
struct Camera {
    _node: Node<ipc::Service>,
    publisher: iceoryx2::port::publisher::Publisher<ipc::Service, [u8], FrameHeader>,
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
    /// The small renderings, played forwards and backwards ([`ping_pong`]).
    frames: Vec<image::RgbImage>,
    /// Wall-clock send instant of each sequence number ([`unix_time_ns`]).
    sent_unix_ns: Vec<i64>,
    size: E2eSize,
    row: Vec<u8>,
}

impl Camera {
    fn new(ipc: &IpcSettings, size: E2eSize, frames: Vec<image::RgbImage>) -> Self {
        let names = ServiceNames::for_camera(E2E_CAMERA).unwrap();
        let node = ipc.node("bench-camera").unwrap();
        let publisher = open_frame_service(&node, &names)
            .unwrap()
            .publisher_builder()
            .initial_max_slice_len(size.bytes())
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(FRAME_PUBLISHER_LOANED)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .override_sample_preallocation(|_| frame_pool_size())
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
            sent_unix_ns: vec![0; size.lockstep + size.overload],
            frames,
            size,
            row: Vec::with_capacity(size.width as usize * 3),
        }
    }

    /// Loans a sample, writes frame `sequence` into it with its capture time on the camera's
    /// 10 Hz timeline, notes the wall clock (after the write: the transport figure starts at
    /// the send) and sends it.
    fn publish(&mut self, sequence: usize) {
        let mut sample = self.publisher.loan_slice_uninit(self.size.bytes()).unwrap();
        write_upscaled(
            &self.frames[ping_pong(sequence, self.frames.len())],
            self.size.factor as usize,
            &mut self.row,
            sample.payload_mut(),
        );
        // SAFETY: `write_upscaled` wrote every byte: the rendering is exactly `1 / factor` of
        // the frame in both directions.
        let mut sample = unsafe { sample.assume_init() };
        *sample.user_header_mut() = FrameHeader::packed(
            sequence as u64,
            CAMERA_PERIOD.as_nanos() as i64 * sequence as i64,
            self.size.width,
            self.size.height,
            PixelFormat::Rgb8,
            0,
        );
        self.sent_unix_ns[sequence] = unix_time_ns();
        sample.send().unwrap();
        self.notifier
            .notify_with_custom_event_id(EventId::new(EVENT_FRAME_PUBLISHED))
            .unwrap();
    }
}

/// Nearest-rank percentile `q` of sorted `v`, milliseconds.
fn pct_ms(v: &[i64], q: f64) -> f64 {
    let n = v.len();
    let i = ((q * n as f64).ceil() as usize).clamp(1, n) - 1;
    v[i] as f64 * 1e-6
}

fn print_stage(label: &str, mut v: Vec<i64>) {
    v.sort_unstable();
    if v.is_empty() {
        println!("  {label:<34} (no frames)");
        return;
    }
    println!(
        "  {label:<34} {:>9.3} {:>9.3} {:>9.3} {:>9.3}",
        pct_ms(&v, 0.5),
        pct_ms(&v, 0.9),
        pct_ms(&v, 0.99),
        pct_ms(&v, 1.0)
    );
}

/// Per-frame stage latencies (ns) of the frames with sequence in `range` that got a pose.
struct Stages {
    transport: Vec<i64>,
    slam: Vec<i64>,
    total: Vec<i64>,
}

fn stages(
    range: std::ops::Range<usize>,
    sent_unix_ns: &[i64],
    daemon: &HashMap<u64, FrameTiming>,
    poses: &HashMap<u64, (i64, PoseMessage)>,
) -> Stages {
    let mut s = Stages {
        transport: Vec::new(),
        slam: Vec::new(),
        total: Vec::new(),
    };
    for k in range {
        let (Some(t), Some((received, _))) = (daemon.get(&(k as u64)), poses.get(&(k as u64)))
        else {
            continue;
        };
        s.transport.push(t.received_unix_ns - sent_unix_ns[k]);
        s.slam.push(t.slam_ns);
        s.total.push(received - sent_unix_ns[k]);
    }
    s
}

fn print_stages(s: &Stages) {
    println!(
        "  {:<34} {:>9} {:>9} {:>9} {:>9}",
        "stage (ms)", "p50", "p90", "p99", "max"
    );
    print_stage("transport: publish -> daemon took", s.transport.clone());
    print_stage("SLAM push_frame", s.slam.clone());
    print_stage("total: publish -> pose received", s.total.clone());
}

fn control_stats(control: &ControlClient) -> DaemonStats {
    control
        .request(
            ControlRequest::new(ControlCommand::Stats, "").unwrap(),
            WAIT,
        )
        .unwrap()
        .stats
}

/// Records a received pose with its wall-clock receive instant, by sequence.
fn record(poses: &mut HashMap<u64, (i64, PoseMessage)>, p: &PoseMessage) {
    poses.insert(p.sequence, (unix_time_ns(), *p));
}

fn bench_e2e(size: E2eSize, root: &Path) {
    let (w0, h0) = (size.width / size.factor, size.height / size.factor);
    let total_frames = size.lockstep + size.overload;
    let street = SyntheticStreet::new(SyntheticConfig {
        width: w0,
        height: h0,
        frames: DISTINCT_FRAMES,
        ..SyntheticConfig::default()
    })
    .unwrap();
    let render_start = Instant::now();
    let frames: Vec<image::RgbImage> = (0..DISTINCT_FRAMES)
        .map(|i| street.render(i).unwrap().rgb)
        .collect();
    let render_s = render_start.elapsed().as_secs_f64();

    let ipc = settings(&format!("e2e{}", size.width), root);
    let config_path = root.join(format!("e2e{}.toml", size.width));
    std::fs::write(&config_path, e2e_config(size).to_toml_string().unwrap()).unwrap();
    let mut poses_in = PoseListener::new(&ipc, E2E_CAMERA, "bench-poses").unwrap();
    let exe = std::env::current_exe().expect("bench executable path");
    let daemon = Command::new(exe)
        .env(ROLE, "daemon")
        .args([
            ipc.prefix.clone(),
            ipc.root.as_ref().unwrap().display().to_string(),
            config_path.display().to_string(),
        ])
        .stdout(Stdio::piped())
        .spawn()
        .expect("spawn the daemon");
    assert!(
        poses_in
            .wait_for_event(EVENT_DAEMON_READY, 1, WAIT)
            .unwrap(),
        "daemon not ready"
    );
    let control = ControlClient::new(&ipc, E2E_CAMERA, "bench-control").unwrap();
    let mut camera = Camera::new(&ipc, size, frames);
    let mut poses: HashMap<u64, (i64, PoseMessage)> = HashMap::new();

    // Lockstep: the next frame once the previous frame's pose is back, but not before the
    // camera's next 10 Hz tick (faster, the mapping thread would fall behind the tracker: not
    // how the daemon runs behind a real camera).
    let lockstep_start = Instant::now();
    for k in 0..size.lockstep {
        let due = lockstep_start + CAMERA_PERIOD * k as u32;
        std::thread::sleep(due.saturating_duration_since(Instant::now()));
        camera.publish(k);
        let got = poses_in
            .wait_for_pose(WAIT, |p| {
                record(&mut poses, p);
                p.sequence == k as u64
            })
            .unwrap();
        assert!(got.is_some(), "no pose for frame {k} (refused by SLAM?)");
    }
    let before = control_stats(&control);

    // Overload: frames on a fixed schedule, OVERLOAD_FACTOR times the rate lockstep sustained.
    let mut lockstep_totals: Vec<i64> = (WARMUP_FRAMES..size.lockstep)
        .filter_map(|k| {
            let sent = camera.sent_unix_ns[k];
            poses.get(&(k as u64)).map(|p| p.0 - sent)
        })
        .collect();
    lockstep_totals.sort_unstable();
    let sustained_fps = 1e3 / pct_ms(&lockstep_totals, 0.5);
    let period = Duration::from_secs_f64(1.0 / (OVERLOAD_FACTOR * sustained_fps));
    let start = Instant::now();
    for j in 0..size.overload {
        let due = start + period.mul_f64(j as f64);
        loop {
            let now = Instant::now();
            if now >= due {
                break;
            }
            poses_in
                .wait_once(due - now, |p| record(&mut poses, p))
                .unwrap();
        }
        camera.publish(size.lockstep + j);
    }
    let publish_elapsed = start.elapsed();
    // The newest frame always survives the latest-frame hand-off.
    let last = (total_frames - 1) as u64;
    let got = poses_in
        .wait_for_pose(WAIT, |p| {
            record(&mut poses, p);
            p.sequence == last
        })
        .unwrap();
    assert!(got.is_some(), "no pose for the last frame");
    let after = control_stats(&control);

    let shutdown_start = Instant::now();
    control
        .request(
            ControlRequest::new(ControlCommand::Shutdown, "").unwrap(),
            WAIT,
        )
        .unwrap();
    let output = daemon.wait_with_output().unwrap();
    let shutdown_s = shutdown_start.elapsed().as_secs_f64();
    assert!(output.status.success(), "daemon exit {}", output.status);
    let timings = parse_timings(&String::from_utf8_lossy(&output.stdout));
    let first_frame = camera.frames[0].clone();
    let sent_unix_ns = std::mem::take(&mut camera.sent_unix_ns);
    drop((camera, control, poses_in));
    // SAFETY: every process of this private domain is done with it.
    unsafe {
        let _ = iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(
            &ipc.iceoryx_config().unwrap(),
        );
    }

    println!(
        "\n{}x{} RGB ({:.2} MB), SLAM at {w0}x{h0} (`ci` preset, mapping thread); rendering the \
         frames took {render_s:.1} s, the daemon's shutdown (mapping drained) {shutdown_s:.1} s",
        size.width,
        size.height,
        size.bytes() as f64 / 1e6
    );
    let lock = stages(
        WARMUP_FRAMES..size.lockstep,
        &sent_unix_ns,
        &timings,
        &poses,
    );
    println!(
        "lockstep: {} frames after {WARMUP_FRAMES} warm-up (1 / total p50: {sustained_fps:.1} fps)",
        lock.total.len(),
    );
    print_stages(&lock);
    if let Some(first) = timings.get(&0) {
        println!(
            "  first frame (initialisation): SLAM {:.3} ms",
            first.slam_ns as f64 * 1e-6
        );
    }
    let mut states = [0usize; 5];
    for k in 0..size.lockstep {
        if let Some((_, p)) = poses.get(&(k as u64)) {
            states[(p.tracking_state as usize).min(4)] += 1;
        }
    }
    println!(
        "  tracking states: initializing {} ok {} weak {} lost {}",
        states[0], states[1], states[2], states[3]
    );

    let over = stages(size.lockstep..total_frames, &sent_unix_ns, &timings, &poses);
    let received = after.frames_received - before.frames_received;
    let processed = after.frames_processed - before.frames_processed;
    let dropped = after.frames_dropped - before.frames_dropped;
    println!(
        "overload: {} frames published in {:.2} s ({:.1} fps, {OVERLOAD_FACTOR}x \
         sustained): daemon received {received}, processed {processed}, dropped {dropped} \
         (published - processed - dropped = {})",
        size.overload,
        publish_elapsed.as_secs_f64(),
        size.overload as f64 / publish_elapsed.as_secs_f64(),
        size.overload as i64 - processed as i64 - dropped as i64
    );
    print_stages(&over);
    // Bounded: no growth from the first half of the overloaded frames to the second, and a
    // worst case of a few SLAM calls, where a queue without bound would fall ever further behind.
    let half = over.total.len() / 2;
    if half > 0 {
        let mut first_half = over.total[..half].to_vec();
        let mut second_half = over.total[half..].to_vec();
        first_half.sort_unstable();
        second_half.sort_unstable();
        let mut slam_sorted = over.slam.clone();
        slam_sorted.sort_unstable();
        let max_total = pct_ms(&first_half, 1.0).max(pct_ms(&second_half, 1.0));
        // A FIFO processes every frame: its last one is done after all of them were tracked.
        let fifo_ms =
            size.overload as f64 * pct_ms(&slam_sorted, 0.5) - publish_elapsed.as_secs_f64() * 1e3;
        println!(
            "  bounded: total p50 {:.3} ms over the first half, {:.3} ms over the second; max \
             {max_total:.3} ms = {:.1}x the longest SLAM call (a FIFO's last frame: ~{fifo_ms:.0} ms)",
            pct_ms(&first_half, 0.5),
            pct_ms(&second_half, 0.5),
            max_total / pct_ms(&slam_sorted, 1.0),
        );
    }

    // The copy baseline: what a copying transport pays per frame on top of the hand-off.
    let frame = image::imageops::resize(
        &first_frame,
        size.width,
        size.height,
        image::imageops::FilterType::Nearest,
    )
    .into_raw();
    // The first copy goes to fresh pages (page faults: a buffer allocated per frame pays
    // this), the rest into the same buffer.
    let t = Instant::now();
    let mut dst = frame.clone();
    let cold_ms = t.elapsed().as_secs_f64() * 1e3;
    let mut warm = Vec::with_capacity(COPY_REPEATS);
    for _ in 0..COPY_REPEATS {
        let t = Instant::now();
        dst.copy_from_slice(std::hint::black_box(&frame));
        warm.push(t.elapsed().as_nanos() as i64);
        std::hint::black_box(&dst);
    }
    warm.sort_unstable();
    let mut transport = lock.transport.clone();
    transport.sort_unstable();
    let zero_copy = pct_ms(&transport, 0.5);
    println!(
        "copy baseline: memcpy of the frame into a Vec {cold_ms:.3} ms (fresh pages), p50 {:.3} ms \
         (reused, {COPY_REPEATS} times) = {:.2}x the zero-copy transport's p50 {zero_copy:.3} ms",
        pct_ms(&warm, 0.5),
        pct_ms(&warm, 0.5) / zero_copy,
    );
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match std::env::var(ROLE).as_deref() {
        Ok("iceoryx2") => return child_iceoryx(&args),
        Ok("socket") => return child_socket(&args),
        Ok("daemon") => return child_daemon(&args),
        _ => {}
    }
    if args.iter().any(|a| a == "--list") {
        return;
    }
    // `cargo bench -- NAME` runs one part; `cargo bench` passes `--bench`, not a name.
    let only = args
        .iter()
        .find(|a| !a.starts_with("--"))
        .map(String::as_str);
    let root = tempfile::tempdir().unwrap();
    if only.is_none_or(|o| o == "transport") {
        transport(root.path());
    }
    if only.is_none_or(|o| o == "e2e") {
        println!(
            "\nframe in -> pose out through the daemon (child process): lockstep (next frame at the \
             camera's 10 Hz once the pose is back), then overloaded"
        );
        for size in [
            E2eSize {
                width: 320,
                height: 192,
                factor: 2,
                lockstep: 200,
                overload: 150,
            },
            E2eSize {
                width: 1920,
                height: 1280,
                factor: 10,
                lockstep: 120,
                overload: 90,
            },
        ] {
            bench_e2e(size, root.path());
        }
    }
}

fn transport(root: &Path) {
    println!("frame transport between two processes, lockstep (publish -> receive -> ack)");
    println!(
        "{:>10} {:>9} | {:>12} {:>10} {:>9} | {:>12} {:>10} {:>9} | {:>13}",
        "frame",
        "MB",
        "iox2 med us",
        "p90 us",
        "fps",
        "sock med us",
        "p90 us",
        "fps",
        "latency ratio"
    );
    for (w, h, n) in [(640u32, 480u32, 300usize), (1920, 1280, 100)] {
        let iox = bench_iceoryx(w, h, n, root);
        let sock = bench_socket(w, h, n, root);
        println!(
            "{:>10} {:>9.2} | {:>12.1} {:>10.1} {:>9.0} | {:>12.1} {:>10.1} {:>9.0} | {:>12.1}x",
            format!("{w}x{h}"),
            (w * h * 3) as f64 / 1e6,
            iox.median_us,
            iox.p90_us,
            iox.fps,
            sock.median_us,
            sock.p90_us,
            sock.fps,
            sock.median_us / iox.median_us
        );
    }
}
