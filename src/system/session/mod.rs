//! Sessions on disk: everything a [`Slam`](super::Slam) needs to resume where it was saved
//! ([`Slam::save_session`](super::Slam::save_session),
//! [`Slam::load_session`](super::Slam::load_session)), and the initial pose of a loaded map
//! ([`Slam::set_initial_pose`](super::Slam::set_initial_pose)).
//!
//! # Layout of a session folder
//! - `session.toml`: the manifest, written last: format and version, the configuration's hash,
//!   the pipeline's and the mapper's counters and poses (below), and every other file's size
//!   and 64-bit FNV-1a checksum;
//! - `config.toml`: the configuration the session ran with;
//! - `map.ply`: the map as a 3DGS PLY (viewers open it; means, rotations, scales and opacities
//!   are bit-exact);
//! - `map_extra.bin`: what the PLY does not carry exactly: the f32 colours and the mapper's
//!   per-Gaussian bookkeeping (creating keyframe, observation count);
//! - `keyframes.txt`: one line per stored keyframe: id, frame id, timestamp, median rendered
//!   depth, exposure `(a, b)`, mask flag, `T_cw` (3x4 row-major);
//! - `keyframes/NNNNNN.bin` (and `NNNNNN_mask.bin` where the frame had a mask): the keyframe's
//!   image at the mapping resolution as raw little-endian f32 with a small header (magic,
//!   width, height, channels). Raw f32 rather than 16-bit PNG because the mapper continues on
//!   exactly these values: a 16-bit PNG would quantise them to 1/65535;
//! - `archive.bin`: the keyframes no longer held in full
//!   ([`crate::mapping::keyframes::ArchivedKeyframe`]: pose, exposure, median depth,
//!   covisibility, place descriptor, 8-bit thumbnail); a session saved before the archive existed
//!   has none and loads with an empty archive;
//! - `tracks.bin`: the mapper's feature-track observations of the stored keyframes (track id,
//!   frame id, pixel), which the triangulation of new points reads;
//! - `last_frame.bin`: the last frame at the tracking resolution (raw f32), the tracker's frame
//!   `k-1`;
//! - `trajectory.txt`: every frame, `frame_id timestamp_ns state keyframe metric tx ty tz qw qx
//!   qy qz` (`T_wc`) after a `#` header line.
//!
//! Text files write floats in Rust's shortest round-trip notation. Poses are read back through
//! `Se3::from_matrix`, which projects the rotation onto SO(3) again: a round trip is exact to
//! about 1e-16, not bit for bit.
//!
//! # Saving atomically
//! A session is written into a sibling folder `.NAME.saving`, the manifest last and every file
//! synced; only then does it replace `NAME` (rename the old one aside, rename the new one in,
//! delete the old one). A crash leaves either the previous session, the new one, or no `NAME`
//! at all with the previous session in `.NAME.old`; never a folder that loads half written: a
//! session without its manifest, or with a file whose size or checksum differs from the
//! manifest's, does not load. The next load or save of `NAME` finishes or undoes what the crash
//! left (`recover`): a staging folder that checks out completely is moved in, an incomplete one
//! removed, and a previous session set aside is moved back when there is no `NAME`. `NAME` must be absent, empty or a session folder (a folder holding
//! other things is not replaced).
//!
//! # What is not saved
//! A loaded session continues close to, not bit-identical with, the instance that saved it:
//! - the front end's feature tracks (the pointmap source's state is behind a trait): the first
//!   frame after loading starts new tracks (their ids are kept apart from the saved ones);
//! - the Gaussians' Adam moments and densification statistics, the background colour's Adam
//!   moments, the random generators of the bundle adjustment and the keyframe store (re-seeded);
//! - the motion model's older pose is the trajectory's pose of the frame before the last one
//!   (mapping may have refined it since the tracker saw it).
//!
//! # Configuration compatibility
//! The saved configuration's hash is compared with the one a session is loaded with. They may
//! differ only outside the fields that give the map and the saved images their meaning:
//! `camera` (all of it), `frame.tracking_scale` and `frame.mapping_scale` must be equal; the
//! rest (iteration counts, solver, thresholds, budget, runtime, localisation-only mode) may
//! change, and the keyframe store must fit the new `mapping.window_size` and
//! `mapping.max_stored_keyframes`.

mod files;
mod load;
mod recover;
mod save;

pub use save::SAVE_PAUSE_ENV;

use serde::{Deserialize, Serialize};

use crate::geometry::Se3;

/// The manifest's file name (written last).
pub const MANIFEST_FILE: &str = "session.toml";
/// The configuration.
pub const CONFIG_FILE: &str = "config.toml";
/// The map as a PLY.
pub const MAP_FILE: &str = "map.ply";
/// The map's exact colours and bookkeeping.
pub const MAP_EXTRA_FILE: &str = "map_extra.bin";
/// The keyframe table.
pub const KEYFRAMES_FILE: &str = "keyframes.txt";
/// The folder of keyframe images.
pub const KEYFRAME_DIR: &str = "keyframes";
/// The track observations.
pub const TRACKS_FILE: &str = "tracks.bin";
/// The archived keyframes.
pub const ARCHIVE_FILE: &str = "archive.bin";
/// The last frame at the tracking resolution.
pub const LAST_FRAME_FILE: &str = "last_frame.bin";
/// The trajectory.
pub const TRAJECTORY_FILE: &str = "trajectory.txt";

/// The `format` value of a manifest.
const FORMAT: &str = "opengs-slam session";
/// The manifest version this build writes and reads.
const VERSION: u32 = 1;

/// The image file of keyframe `id` (relative to the session folder).
fn keyframe_image_name(id: u32) -> String {
    format!("{KEYFRAME_DIR}/{id:06}.bin")
}

/// The mask file of keyframe `id`.
fn keyframe_mask_name(id: u32) -> String {
    format!("{KEYFRAME_DIR}/{id:06}_mask.bin")
}

/// `session.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Manifest {
    format: String,
    version: u32,
    /// [`crate::system::SlamConfig::hash`] of `config.toml`, 16 hex digits.
    config_hash: String,
    state: StateRecord,
    files: Vec<FileRecord>,
}

/// The pipeline's and the mapper's scalars.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct StateRecord {
    /// Frames in the trajectory.
    frames: u64,
    /// Stored keyframes (lines of `keyframes.txt`).
    keyframes: u64,
    /// Gaussians in the map.
    gaussians: u64,
    /// The map was made from external poses.
    external: bool,
    /// Map units are metres.
    metric: bool,
    /// `SceneScale`: the reference depth, map units.
    scale_reference_depth: f32,
    /// `SceneScale`: metres per map unit, when metric.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    scale_metres_per_unit: Option<f64>,
    frames_since_keyframe: u64,
    keyframes_mapped: u32,
    /// No saved track id is at or above it.
    track_id_base: u64,
    /// The newest keyframe's `T_cw` (3x4 row-major), the keyframe policy's reference.
    last_keyframe_t_cw: [f64; 12],
    /// The tracker's frame `k-1` (its image is `last_frame.bin`).
    last_frame_id: u64,
    last_frame_t_cw: [f64; 12],
    /// The motion model's pose before it (timestamp, `T_cw`), when it has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    before_last_timestamp_ns: Option<i64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    before_last_t_cw: Option<[f64; 12]>,
    /// Keyframe window, newest first.
    window: Vec<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    next_keyframe_id: Option<u32>,
    store_initialised: bool,
    initial_ba_done: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    fixed_keyframe: Option<u32>,
    ba_iterations: u64,
    background: [f32; 3],
}

/// One file of the session and what the manifest knows of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileRecord {
    /// Path relative to the session folder, `/`-separated.
    name: String,
    bytes: u64,
    /// 64-bit FNV-1a, 16 hex digits.
    fnv1a64: String,
}

impl FileRecord {
    fn of(name: &str, bytes: &[u8]) -> Self {
        Self {
            name: name.to_owned(),
            bytes: bytes.len() as u64,
            fnv1a64: format!("{:016x}", files::fnv1a64(bytes)),
        }
    }
}

fn pose_rows(t: &Se3) -> [f64; 12] {
    t.to_rows_3x4()
}
