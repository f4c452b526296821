//! A pose consumer process: prints every pose the daemon of camera `cam0` publishes until Ctrl-C.
//!
//! ```text
//! cargo run --example pose_listener --features ipc,cli
//! ```

use std::time::Duration;

use opengs_slam::ipc::IpcSettings;
use opengs_slam::ipc::client::PoseListener;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .init();
    let mut listener = PoseListener::new(&IpcSettings::default(), "cam0", "pose-listener-example")?;
    // `wait_once` sleeps on the daemon's event and returns false on SIGINT/SIGTERM.
    while listener.wait_once(Duration::from_secs(1), |p| {
        println!(
            "seq {} t {} ns state {} position ({:.3}, {:.3}, {:.3}) q ({:.4}, {:.4}, {:.4}, {:.4})",
            p.sequence,
            p.capture_timestamp_ns,
            p.tracking_state,
            p.tx,
            p.ty,
            p.tz,
            p.qw,
            p.qx,
            p.qy,
            p.qz
        );
    })? {}
    Ok(())
}
