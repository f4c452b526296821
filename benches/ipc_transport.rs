//! Frame transport between two real processes: the daemon's iceoryx2 frame service (zero-copy:
//! the publisher writes the pixels once into shared memory, the subscriber reads them in place)
//! against the same frames copied through a Unix socket. Figures, not assertions.
//!
//! Each frame goes in lockstep (publish, receive, acknowledge), so the latency is one frame's
//! publish-to-receive time (wall clock across processes) and the throughput is what one frame in
//! flight sustains. The publisher writes every pixel of every frame in both transports; the
//! receiver reads one byte per 4 KiB page (so the pages are really mapped in / copied).
//!
//! `cargo bench --bench ipc_transport --no-default-features --features ipc`

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Child, Command};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use iceoryx2::prelude::*;
use opengs_slam::imgproc::PixelFormat;
use opengs_slam::ipc::{
    EVENT_FRAME_PUBLISHED, FRAME_PUBLISHER_LOANED, FrameHeader, IpcSettings, ServiceNames,
    frame_pool_size, open_event_service, open_frame_service,
};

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

fn settings(tag: &str, root: &std::path::Path) -> IpcSettings {
    IpcSettings {
        prefix: format!("ogsbench{}{tag}_", std::process::id()),
        root: Some(root.to_path_buf()),
    }
}

/// Receiving side of iceoryx2, in this process; the publisher is a child process.
fn bench_iceoryx(width: u32, height: u32, frames: usize, root: &std::path::Path) -> Figures {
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
fn bench_socket(width: u32, height: u32, frames: usize, root: &std::path::Path) -> Figures {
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

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match std::env::var(ROLE).as_deref() {
        Ok("iceoryx2") => return child_iceoryx(&args),
        Ok("socket") => return child_socket(&args),
        _ => {}
    }
    if args.iter().any(|a| a == "--list") {
        return;
    }
    let root = tempfile::tempdir().unwrap();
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
        let iox = bench_iceoryx(w, h, n, root.path());
        let sock = bench_socket(w, h, n, root.path());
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
