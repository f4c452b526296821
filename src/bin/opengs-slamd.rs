//! `opengs-slamd`: the SLAM daemon. Takes a camera's frames from shared memory (iceoryx2), tracks
//! them, publishes poses, and answers control requests; stops on SIGINT/SIGTERM or `shutdown`.
//!
//! ```text
//! opengs-slamd --camera front --config slam.toml [--session-dir DIR [--resume]]
//! opengs-slamd --camera front --preset cpu --size 1920x1280 --intrinsics 1000,1000,959.5,639.5
//! ```

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use opengs_slam::ipc::daemon::{Daemon, DaemonOptions};
use opengs_slam::system::{CameraSection, Slam, SlamConfig};
use opengs_slam::{Error, Result};

#[path = "ipc_cli/mod.rs"]
mod ipc_cli;

#[derive(Parser, Debug)]
#[command(
    name = "opengs-slamd",
    version,
    about = "Gaussian-splatting SLAM daemon (iceoryx2)"
)]
struct Args {
    #[command(flatten)]
    ipc: ipc_cli::IpcArgs,
    /// SLAM configuration file (TOML); alternative to --preset.
    #[arg(long, conflicts_with = "preset")]
    config: Option<PathBuf>,
    /// A named preset (reference, paper, cpu, ci); needs --size and --intrinsics.
    #[arg(long, requires_all = ["size", "intrinsics"])]
    preset: Option<String>,
    /// Native image size, WIDTHxHEIGHT (with --preset).
    #[arg(long)]
    size: Option<String>,
    /// Pinhole intrinsics fx,fy,cx,cy in pixels (with --preset).
    #[arg(long)]
    intrinsics: Option<String>,
    /// Override the map budget: most Gaussians.
    #[arg(long)]
    max_gaussians: Option<usize>,
    /// Override the map budget: most bytes.
    #[arg(long)]
    max_map_bytes: Option<u64>,
    /// Save the session to this directory when the daemon stops.
    #[arg(long)]
    session_dir: Option<PathBuf>,
    /// At start, continue the session in --session-dir when there is one (a save that a crash
    /// interrupted is finished or undone first); with none there, start a new map. A session
    /// that does not load is an error, never overwritten.
    #[arg(long, requires = "session_dir")]
    resume: bool,
    /// On SIGINT/SIGTERM, seconds to wait for the keyframe being mapped before its bundle
    /// adjustment is cut short; the final save follows.
    #[arg(long, default_value_t = 5.0)]
    stop_patience_s: f64,
}

fn parse_size(text: &str) -> Result<(u32, u32)> {
    let (w, h) = text
        .split_once('x')
        .ok_or_else(|| Error::invalid("--size", format!("{text:?} is not WIDTHxHEIGHT")))?;
    let w = w
        .parse()
        .map_err(|_| Error::invalid("--size", format!("bad width in {text:?}")))?;
    let h = h
        .parse()
        .map_err(|_| Error::invalid("--size", format!("bad height in {text:?}")))?;
    Ok((w, h))
}

fn parse_intrinsics(text: &str) -> Result<[f64; 4]> {
    let v: Vec<f64> = text
        .split(',')
        .map(|s| s.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| Error::invalid("--intrinsics", format!("{text:?} is not fx,fy,cx,cy")))?;
    <[f64; 4]>::try_from(v)
        .map_err(|_| Error::invalid("--intrinsics", format!("{text:?} needs 4 numbers")))
}

fn config(args: &Args) -> Result<SlamConfig> {
    let mut config = match (&args.config, &args.preset) {
        (Some(path), _) => SlamConfig::from_toml_file(path)?,
        (None, Some(preset)) => {
            let (width, height) = parse_size(args.size.as_deref().unwrap_or(""))?;
            let [fx, fy, cx, cy] = parse_intrinsics(args.intrinsics.as_deref().unwrap_or(""))?;
            let camera = CameraSection {
                width,
                height,
                fx,
                fy,
                cx,
                cy,
                distortion: None,
                t_vehicle_camera: None,
                height_m: None,
            };
            SlamConfig::preset(preset, camera)?
        }
        (None, None) => {
            return Err(Error::invalid(
                "configuration",
                "give --config FILE or --preset NAME --size WxH --intrinsics fx,fy,cx,cy",
            ));
        }
    };
    if let Some(n) = args.max_gaussians {
        config.budget.max_gaussians = n;
    }
    if let Some(n) = args.max_map_bytes {
        config.budget.max_bytes = n;
    }
    config.validate()?;
    Ok(config)
}

fn run(args: Args) -> Result<()> {
    if !(args.stop_patience_s.is_finite() && args.stop_patience_s >= 0.0) {
        return Err(Error::invalid(
            "--stop-patience-s",
            format!("{} is not finite and >= 0", args.stop_patience_s),
        ));
    }
    let config = config(&args)?;
    let resumed = match (&args.session_dir, args.resume) {
        (Some(dir), true) => Slam::load_session_if_present(dir, config.clone())?,
        _ => None,
    };
    let slam = match resumed {
        Some(slam) => {
            tracing::info!(
                dir = %args.session_dir.as_deref().unwrap_or_else(|| std::path::Path::new("")).display(),
                frames = slam.trajectory().len(),
                "resumed the saved session"
            );
            slam
        }
        None => {
            if args.resume {
                tracing::info!("no session to resume: starting a new map");
            }
            Slam::new(config)?
        }
    };
    let mut options = DaemonOptions::new(&args.ipc.camera);
    options.ipc = args.ipc.settings();
    options.final_session_dir = args.session_dir.clone();
    options.stop_patience = std::time::Duration::try_from_secs_f64(args.stop_patience_s)
        .map_err(|e| Error::invalid("--stop-patience-s", e.to_string()))?;
    let mut daemon = Daemon::new(slam, options)?;
    let reason = daemon.run()?;
    tracing::info!(?reason, "exit");
    Ok(())
}

fn main() -> ExitCode {
    ipc_cli::init_logging();
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("opengs-slamd: error: {e}");
            ExitCode::FAILURE
        }
    }
}
