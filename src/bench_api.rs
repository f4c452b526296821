//! Internals that the crate's benches and the integration tests that need real data
//! (`../shared`: KITTI frames, ONNX models) drive directly: the tracker and its prior, the
//! mapping bundle adjuster, frame preparation, corners/KLT and the Sampson distance.
//!
//! Not part of the API: hidden from the documentation, no stability promise, one path each
//! (the items stay where they live; this module only names them for code outside the crate).

/// The photometric tracker, its configuration and the PnP prior (benches/tracking.rs,
/// tests/it/tracking.rs).
pub mod tracking {
    pub use crate::tracking::prior::{estimate_prior, lift_from_pointmap};
    pub use crate::tracking::{
        FixedScale, PhotometricConfig, PriorConfig, PriorMode, PriorSource, Tracker, TrackerConfig,
        TrackingState,
    };
}

/// The local-window bundle adjuster (benches/mapping.rs).
pub mod mapping {
    pub use crate::mapping::ba::{BaConfig, BaRun, BaView, LocalBundleAdjuster, ViewState};
}

/// Frame preparation (working size, pyramid) and the two-view features (tests/it/twoview.rs,
/// benches/tracking.rs).
pub mod imgproc {
    pub use crate::imgproc::corners::{CornerConfig, detect_corners, shi_tomasi_response};
    pub use crate::imgproc::frame::{FrameConfig, FramePreparer, WorkingSize};
    pub use crate::imgproc::klt::{KltConfig, TrackStatus, track_features};
    pub use crate::imgproc::pyramid::Pyramid;
}

/// Two-view geometry (tests/it/xfeat.rs checks matches against the ground-truth epipolar geometry).
pub mod geometry {
    pub use crate::geometry::essential::sampson_distance;
}

/// The CPU rasterizer's binning rule (benches/rasterizer.rs compares the rules).
pub mod render {
    pub use crate::render::cpu::{BinningRule, CpuKernel};
}
