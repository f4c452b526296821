//! [`Slam::save_session`]: the files of the [layout](super), written into a staging folder that
//! replaces the target only once complete.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::gaussians::ply::write_ply;
use crate::mapping::mapper::Mapper;
use crate::system::slam::Slam;

use super::files::{
    KeyframeRecord, encode_archive, encode_image, encode_keyframes, encode_map_extra,
    encode_tracks, encode_trajectory,
};
use super::recover::recover_interrupted_save;
use super::{
    ARCHIVE_FILE, CONFIG_FILE, FORMAT, FileRecord, KEYFRAME_DIR, KEYFRAMES_FILE, LAST_FRAME_FILE,
    MANIFEST_FILE, MAP_EXTRA_FILE, MAP_FILE, Manifest, StateRecord, TRACKS_FILE, TRAJECTORY_FILE,
    VERSION, keyframe_image_name, keyframe_mask_name, pose_rows,
};

/// Writes `bytes` to `dir/name` and syncs it; returns its manifest record.
fn write_file(dir: &Path, name: &str, bytes: &[u8]) -> Result<FileRecord> {
    let path = dir.join(name);
    let mut f = File::create(&path).map_err(|e| Error::io(&path, e))?;
    f.write_all(bytes).map_err(|e| Error::io(&path, e))?;
    f.sync_all().map_err(|e| Error::io(&path, e))?;
    pause_point(name);
    Ok(FileRecord::of(name, bytes))
}

/// The environment variable of the save's test hook ([`pause_point`]).
pub const SAVE_PAUSE_ENV: &str = "OGS_TEST_SAVE_PAUSE";

/// Test hook for crash tests: with `OGS_TEST_SAVE_PAUSE=STEP` set, a save logs that it reached
/// STEP and then sleeps for an hour, so that a test can kill the process exactly there. The
/// steps are each file's name once it is written and synced (`config.toml`, `map.ply`,
/// `keyframes/000000.bin`, ..., `session.toml`), `aside` (the previous session renamed to
/// `.NAME.old`) and `in` (the new one renamed to `NAME`, the old one not yet removed). Unset,
/// it costs one environment lookup per file.
fn pause_point(step: &str) {
    if std::env::var_os(SAVE_PAUSE_ENV).is_some_and(|v| v == step) {
        tracing::warn!(step, "session save paused (test hook {SAVE_PAUSE_ENV})");
        std::thread::sleep(std::time::Duration::from_secs(3600));
    }
}

/// What the mapper's files say about it.
struct MapperFiles {
    files: Vec<FileRecord>,
    counters: crate::mapping::mapper::MapperCounters,
    window: Vec<u32>,
    keyframes: u64,
    gaussians: u64,
    /// One above the largest saved track id (0 without observations).
    track_id_end: u64,
}

/// The map, the keyframes and the track observations, written from the mapper itself (in its
/// thread when mapping is asynchronous): no keyframe image is copied.
fn write_mapper_files(mapper: &Mapper, dir: &Path) -> Result<MapperFiles> {
    let mut files = Vec::new();
    let map = mapper.map();
    let mut ply = Vec::new();
    write_ply(map, &mut ply)?;
    files.push(write_file(dir, MAP_FILE, &ply)?);
    drop(ply);
    files.push(write_file(dir, MAP_EXTRA_FILE, &encode_map_extra(map))?);

    let kdir = dir.join(KEYFRAME_DIR);
    std::fs::create_dir(&kdir).map_err(|e| Error::io(&kdir, e))?;
    let store = mapper.store();
    let mut records = Vec::with_capacity(store.len());
    for k in store.iter() {
        files.push(write_file(
            dir,
            &keyframe_image_name(k.id()),
            &encode_image(k.image()),
        )?);
        if let Some(m) = k.mask() {
            files.push(write_file(
                dir,
                &keyframe_mask_name(k.id()),
                &encode_image(m),
            )?);
        }
        records.push(KeyframeRecord {
            keyframe_id: k.id(),
            frame_id: k.frame_id(),
            timestamp: k.timestamp(),
            median_depth: k.median_depth(),
            exposure: k.exposure(),
            has_mask: k.mask().is_some(),
            t_cw: *k.t_cw(),
            tracked_t_cw: *k.tracked_t_cw(),
            tracked_step: k.tracked_step(),
        });
    }
    files.push(write_file(
        dir,
        KEYFRAMES_FILE,
        encode_keyframes(&records).as_bytes(),
    )?);
    let observations = mapper.track_observations();
    files.push(write_file(dir, TRACKS_FILE, &encode_tracks(observations))?);
    let archive: Vec<_> = store.archive().cloned().collect();
    files.push(write_file(dir, ARCHIVE_FILE, &encode_archive(&archive))?);
    Ok(MapperFiles {
        files,
        counters: mapper.counters(),
        window: store.window_ids().to_vec(),
        keyframes: store.len() as u64,
        gaussians: map.len() as u64,
        track_id_end: observations
            .iter()
            .map(|o| o.track_id.saturating_add(1))
            .max()
            .unwrap_or(0),
    })
}

/// `dir`'s sibling named `.NAME.suffix`.
pub(super) fn sibling(dir: &Path, suffix: &str) -> Result<PathBuf> {
    let name = dir.file_name().ok_or_else(|| {
        Error::invalid(
            "session folder",
            format!("{} has no final folder name", dir.display()),
        )
    })?;
    Ok(dir.with_file_name(format!(".{}.{suffix}", name.to_string_lossy())))
}

/// Refuses to replace a folder that is neither empty nor a session.
fn check_replaceable(dir: &Path) -> Result<()> {
    match std::fs::read_dir(dir) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(Error::io(dir, e)),
        Ok(mut entries) => {
            if !dir.is_dir() {
                return Err(Error::invalid(
                    "session folder",
                    format!("{} exists and is not a folder", dir.display()),
                ));
            }
            if entries.next().is_none() || dir.join(MANIFEST_FILE).is_file() {
                Ok(())
            } else {
                Err(Error::invalid(
                    "session folder",
                    format!(
                        "{} exists, is not empty and holds no {MANIFEST_FILE}: not replacing it",
                        dir.display()
                    ),
                ))
            }
        }
    }
}

pub(super) fn remove_dir_if_present(dir: &Path) -> Result<()> {
    match std::fs::remove_dir_all(dir) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(Error::io(dir, e)),
        _ => Ok(()),
    }
}

/// Moves the complete `staging` folder to `dir`, replacing a previous session there.
pub(super) fn replace(staging: &Path, dir: &Path) -> Result<()> {
    if dir.exists() {
        let old = sibling(dir, "old")?;
        remove_dir_if_present(&old)?;
        std::fs::rename(dir, &old).map_err(|e| Error::io(dir, e))?;
        pause_point("aside");
        std::fs::rename(staging, dir).map_err(|e| Error::io(dir, e))?;
        pause_point("in");
        remove_dir_if_present(&old)
    } else {
        std::fs::rename(staging, dir).map_err(|e| Error::io(dir, e))
    }
}

impl Slam {
    /// Writes the session into `dir` (created if needed, or replaced when it holds a session):
    /// the map, the keyframes at the mapping resolution with their poses and exposures, the
    /// tracker's last frame, the scene scale, the trajectory and the configuration (layout and
    /// guarantees in the `session` module docs). Waits for mapping first
    /// ([`Slam::wait_for_mapping`]: a save in the middle of a drive does not run the final
    /// colour refinement; a save after [`Slam::finish`] has the refined map).
    ///
    /// # Errors
    /// [`Error::InvalidState`] before the map exists (nothing to resume); [`Error::InvalidInput`]
    /// when `dir` is a folder holding other things; [`Error::Io`] naming the file that could not
    /// be written (the previous session in `dir`, if any, is then untouched).
    pub fn save_session(&mut self, dir: &Path) -> Result<()> {
        self.wait_for_mapping()?;
        let mut pipeline = self.pipeline.session_state()?;
        recover_interrupted_save(dir)?;
        check_replaceable(dir)?;
        if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        }
        let staging = sibling(dir, "saving")?;
        remove_dir_if_present(&staging)?;
        std::fs::create_dir(&staging).map_err(|e| Error::io(&staging, e))?;

        let written = (|| -> Result<()> {
            let target = staging.clone();
            let mapper = self
                .pipeline
                .with_mapper(move |m| write_mapper_files(m, &target))??;
            let mut files = mapper.files;
            files.push(write_file(
                &staging,
                LAST_FRAME_FILE,
                &encode_image(&pipeline.last_frame.image),
            )?);
            files.push(write_file(
                &staging,
                TRAJECTORY_FILE,
                encode_trajectory(&self.trajectory).as_bytes(),
            )?);
            let config = self.config().to_toml_string()?;
            files.push(write_file(&staging, CONFIG_FILE, config.as_bytes())?);

            let last_id = pipeline.last_frame.frame_id;
            // The motion model's history: the frame before the last one, unless the last one was
            // the first after a placement (its predecessor is elsewhere).
            let before = last_id
                .checked_sub(1)
                .filter(|_| self.placed_frame != Some(last_id))
                .and_then(|id| self.trajectory.get(id as usize));
            pipeline.track_id_base = pipeline.track_id_base.max(mapper.track_id_end);
            let c = mapper.counters;
            let manifest = Manifest {
                format: FORMAT.to_owned(),
                version: VERSION,
                config_hash: format!("{:016x}", self.config().hash()),
                state: StateRecord {
                    frames: self.trajectory.len() as u64,
                    keyframes: mapper.keyframes,
                    gaussians: mapper.gaussians,
                    external: pipeline.external,
                    metric: pipeline.metric,
                    scale_reference_depth: pipeline.scale.reference_depth(),
                    scale_metres_per_unit: pipeline.scale.metres_per_unit(),
                    frames_since_keyframe: pipeline.frames_since_keyframe,
                    keyframes_mapped: pipeline.keyframes_mapped,
                    track_id_base: pipeline.track_id_base,
                    last_keyframe_t_cw: pose_rows(&pipeline.last_keyframe_t_cw),
                    last_frame_id: last_id,
                    last_frame_t_cw: pose_rows(&pipeline.last_frame.t_cw),
                    before_last_timestamp_ns: before.map(|r| r.timestamp.nanos()),
                    before_last_t_cw: before.map(|r| pose_rows(&r.t_wc.inverse())),
                    window: mapper.window,
                    next_keyframe_id: c.next_keyframe_id,
                    store_initialised: c.store_initialised,
                    initial_ba_done: c.initial_ba_done,
                    fixed_keyframe: c.fixed_keyframe,
                    ba_iterations: c.ba_iterations,
                    background: c.background,
                },
                files,
            };
            let text = toml::to_string(&manifest)
                .map_err(|e| Error::invalid("session manifest", e.to_string()))?;
            write_file(&staging, MANIFEST_FILE, text.as_bytes())?;
            // The renames below must not overtake the files' contents.
            if let Ok(d) = File::open(&staging) {
                let _ = d.sync_all();
            }
            Ok(())
        })();
        if let Err(e) = written {
            let _ = std::fs::remove_dir_all(&staging);
            return Err(e);
        }
        replace(&staging, dir)?;
        tracing::info!(
            dir = %dir.display(),
            frames = self.trajectory.len(),
            "session saved"
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_absent_empty_or_session_folders_are_replaced() {
        let tmp = tempfile::tempdir().unwrap();
        let d = tmp.path().join("s");
        check_replaceable(&d).unwrap();
        std::fs::create_dir(&d).unwrap();
        check_replaceable(&d).unwrap();
        std::fs::write(d.join("notes.txt"), "x").unwrap();
        let e = check_replaceable(&d).unwrap_err();
        assert!(e.to_string().contains("not replacing"), "{e}");
        std::fs::write(d.join(MANIFEST_FILE), "x").unwrap();
        check_replaceable(&d).unwrap();
        let file = tmp.path().join("f");
        std::fs::write(&file, "x").unwrap();
        assert!(check_replaceable(&file).is_err());
    }

    #[test]
    fn staging_folders_are_hidden_siblings_and_replace_the_old_session() {
        let tmp = tempfile::tempdir().unwrap();
        let d = tmp.path().join("run").join("s");
        assert_eq!(
            sibling(&d, "saving").unwrap(),
            tmp.path().join("run").join(".s.saving")
        );
        assert!(sibling(Path::new("/"), "saving").is_err());
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("old.txt"), "old").unwrap();
        let staging = sibling(&d, "saving").unwrap();
        std::fs::create_dir(&staging).unwrap();
        let r = write_file(&staging, "new.txt", b"new").unwrap();
        assert_eq!((r.bytes, r.name.as_str()), (3, "new.txt"));
        replace(&staging, &d).unwrap();
        assert!(d.join("new.txt").is_file() && !d.join("old.txt").exists());
        let left: Vec<_> = std::fs::read_dir(tmp.path().join("run"))
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(left, [std::ffi::OsString::from("s")]);
    }
}
