//! `opengs-ipc`: the other ends of the daemon's services.
//!
//! ```text
//! opengs-ipc replay --source synthetic:640x384 --fps 10 [--start-frame 40]   # a camera driver
//! opengs-ipc replay --source ../shared/data/kitti_odometry/06 --fps 10
//! opengs-ipc poses [--count 100]                                            # pose listener
//! opengs-ipc control stats | export-map --path map.ply | render-view --path v.png | shutdown
//! ```

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, Subcommand, ValueEnum};
use opengs_slam::ipc::client::{ControlClient, PoseListener};
use opengs_slam::ipc::replay::{ReplayOptions, ReplaySource, run_replay};
use opengs_slam::ipc::{ControlCommand, ControlRequest, DEFAULT_MAX_FRAME_BYTES};
use opengs_slam::{Error, Result};

#[path = "ipc_cli/mod.rs"]
mod ipc_cli;

#[derive(Parser, Debug)]
#[command(
    name = "opengs-ipc",
    version,
    about = "Camera replay, pose listener and control client for opengs-slamd"
)]
struct Cli {
    #[command(flatten)]
    ipc: ipc_cli::IpcArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Replay a dataset (or the synthetic street) into the frame service, as a camera would.
    Replay(ReplayArgs),
    /// Print the daemon's poses, one line each.
    Poses(PosesArgs),
    /// Send one control command and print the answer.
    Control(ControlArgs),
}

#[derive(clap::Args, Debug)]
struct ReplayArgs {
    /// A dataset folder, or `synthetic:WIDTHxHEIGHT[:FRAMES]`.
    #[arg(long)]
    source: String,
    /// Frames per second (0 = as fast as possible).
    #[arg(long, default_value_t = 10.0)]
    fps: f64,
    /// First frame to send (keeps its capture time).
    #[arg(long, default_value_t = 0)]
    start_frame: usize,
    /// Most frames to send.
    #[arg(long)]
    max_frames: Option<usize>,
    /// Camera id in the headers.
    #[arg(long, default_value_t = 0)]
    camera_id: u32,
    /// Pre-allocated frame size, bytes (default 1920x1280 RGB).
    #[arg(long, default_value_t = DEFAULT_MAX_FRAME_BYTES)]
    max_frame_bytes: usize,
}

#[derive(clap::Args, Debug)]
struct PosesArgs {
    /// Stop after this many poses.
    #[arg(long)]
    count: Option<u64>,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum CommandName {
    Stats,
    ExportMap,
    SaveSession,
    RenderView,
    Shutdown,
}

#[derive(clap::Args, Debug)]
struct ControlArgs {
    /// The command.
    command: CommandName,
    /// Output file (export-map, render-view) or directory (save-session).
    #[arg(long, default_value = "")]
    path: String,
    /// Seconds to wait for the answer.
    #[arg(long, default_value_t = 30.0)]
    timeout_s: f64,
}

fn parse_source(text: &str) -> Result<ReplaySource> {
    let Some(rest) = text.strip_prefix("synthetic:") else {
        return Ok(ReplaySource::Dataset(PathBuf::from(text)));
    };
    let bad = || {
        Error::invalid(
            "--source",
            format!("{text:?} is not synthetic:WxH[:FRAMES]"),
        )
    };
    let mut parts = rest.split(':');
    let size = parts.next().ok_or_else(bad)?;
    let (w, h) = size.split_once('x').ok_or_else(bad)?;
    let frames = match parts.next() {
        Some(n) => n.parse().map_err(|_| bad())?,
        None => 600,
    };
    Ok(ReplaySource::Synthetic {
        width: w.parse().map_err(|_| bad())?,
        height: h.parse().map_err(|_| bad())?,
        frames,
    })
}

fn replay(ipc: &ipc_cli::IpcArgs, args: ReplayArgs) -> Result<()> {
    let options = ReplayOptions {
        ipc: ipc.settings(),
        camera: ipc.camera.clone(),
        camera_id: args.camera_id,
        source: parse_source(&args.source)?,
        fps: args.fps,
        start_frame: args.start_frame,
        max_frames: args.max_frames,
        max_frame_bytes: args.max_frame_bytes,
    };
    let summary = run_replay(&options, |sequence, t| {
        tracing::debug!(sequence, t_ns = t.nanos(), "frame sent");
    })?;
    println!(
        "sent {} frames, {} skipped (no free sample){}",
        summary.sent,
        summary.loan_failures,
        if summary.interrupted {
            ", interrupted"
        } else {
            ""
        }
    );
    Ok(())
}

fn poses(ipc: &ipc_cli::IpcArgs, args: PosesArgs) -> Result<()> {
    let mut listener = PoseListener::new(&ipc.settings(), &ipc.camera, "opengs-pose-listener")?;
    let mut seen = 0u64;
    println!("# sequence timestamp_ns state keyframe tx ty tz qw qx qy qz gaussians");
    // `wait_once` returns false on SIGINT/SIGTERM.
    while listener.wait_once(Duration::from_millis(500), |p| {
        seen += 1;
        println!(
            "{} {} {} {} {:.6} {:.6} {:.6} {:.6} {:.6} {:.6} {:.6} {}",
            p.sequence,
            p.capture_timestamp_ns,
            p.tracking_state,
            p.is_keyframe,
            p.tx,
            p.ty,
            p.tz,
            p.qw,
            p.qx,
            p.qy,
            p.qz,
            p.map_gaussians
        );
    })? && listener.node().wait(Duration::ZERO).is_ok()
    {
        if args.count.is_some_and(|n| seen >= n) {
            break;
        }
    }
    Ok(())
}

fn control(ipc: &ipc_cli::IpcArgs, args: ControlArgs) -> Result<()> {
    let command = match args.command {
        CommandName::Stats => ControlCommand::Stats,
        CommandName::ExportMap => ControlCommand::ExportMap,
        CommandName::SaveSession => ControlCommand::SaveSession,
        CommandName::RenderView => ControlCommand::RenderView,
        CommandName::Shutdown => ControlCommand::Shutdown,
    };
    if !(args.timeout_s.is_finite() && args.timeout_s > 0.0) {
        return Err(Error::invalid("--timeout-s", "must be > 0"));
    }
    let client = ControlClient::new(&ipc.settings(), &ipc.camera, "opengs-control")?;
    let response = client.request(
        ControlRequest::new(command, &args.path)?,
        Duration::from_secs_f64(args.timeout_s),
    )?;
    println!("status {}: {}", response.status, response.message());
    println!("{:#?}", response.stats);
    if response.status != 0 {
        return Err(Error::Ipc(format!(
            "{} failed: {}",
            command.name(),
            response.message()
        )));
    }
    Ok(())
}

fn main() -> ExitCode {
    ipc_cli::init_logging();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Replay(a) => replay(&cli.ipc, a),
        Command::Poses(a) => poses(&cli.ipc, a),
        Command::Control(a) => control(&cli.ipc, a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("opengs-ipc: error: {e}");
            ExitCode::FAILURE
        }
    }
}
