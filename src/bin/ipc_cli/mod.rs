//! Command-line pieces shared by `opengs-slamd` and `opengs-ipc`: where the iceoryx2 resources
//! live, which camera, and logging.

use std::path::PathBuf;

use opengs_slam::ipc::IpcSettings;

/// Where to meet the other processes.
#[derive(clap::Args, Debug, Clone)]
pub struct IpcArgs {
    /// Camera name in the service names (`opengs/<camera>/frames`, `.../pose`, `.../control`).
    #[arg(long, default_value = "cam0")]
    pub camera: String,
    /// iceoryx2 resource prefix (processes see each other only with the same prefix and root).
    #[arg(long, default_value = "iox2_")]
    pub iox_prefix: String,
    /// iceoryx2 root directory (default: iceoryx2's, /tmp/iceoryx2/).
    #[arg(long)]
    pub iox_root: Option<PathBuf>,
}

impl IpcArgs {
    /// The library's settings.
    pub fn settings(&self) -> IpcSettings {
        IpcSettings {
            prefix: self.iox_prefix.clone(),
            root: self.iox_root.clone(),
        }
    }
}

/// `tracing` to stderr, filtered by `RUST_LOG` (default `info`).
pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
}
