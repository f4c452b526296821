//! A camera driver process: replays a dataset (or the synthetic street) at a frame rate into the
//! daemon's frame service. The same as `opengs-ipc replay`, written out as a minimal program.
//!
//! ```text
//! cargo run --example camera_publisher --features ipc,cli -- synthetic:640x384 10 [START_FRAME]
//! cargo run --example camera_publisher --features ipc,cli -- ../shared/data/kitti_odometry/06 10
//! ```

use std::path::PathBuf;

use opengs_slam::ipc::replay::{ReplayOptions, ReplaySource, run_replay};
use opengs_slam::ipc::{DEFAULT_MAX_FRAME_BYTES, IpcSettings};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .init();
    let mut args = std::env::args().skip(1);
    let source = args.next().unwrap_or_else(|| "synthetic:640x384".into());
    let fps: f64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(10.0);
    let start_frame: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(0);
    let source = match source.strip_prefix("synthetic:") {
        Some(size) => {
            let (w, h) = size.split_once('x').ok_or("synthetic:WIDTHxHEIGHT")?;
            ReplaySource::Synthetic {
                width: w.parse()?,
                height: h.parse()?,
                frames: 600,
            }
        }
        None => ReplaySource::Dataset(PathBuf::from(source)),
    };
    let summary = run_replay(
        &ReplayOptions {
            ipc: IpcSettings::default(),
            camera: "cam0".into(),
            camera_id: 0,
            source,
            fps,
            start_frame,
            max_frames: None,
            max_frame_bytes: DEFAULT_MAX_FRAME_BYTES,
        },
        |sequence, t| println!("sent frame {sequence} at {t}"),
    )?;
    println!("{summary:?}");
    Ok(())
}
