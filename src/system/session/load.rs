//! [`Slam::load_session`] and [`Slam::set_initial_pose`]: a saved session read back and checked
//! completely before a [`Slam`] exists, then restored in the *Tracking* state.

use std::path::{Path, PathBuf};

use crate::Timestamp;
use crate::error::{Error, Result};
use crate::gaussians::SceneScale;
use crate::gaussians::ply::read_ply;
use crate::geometry::Se3;
use crate::mapping::keyframes::Keyframe;
use crate::mapping::mapper::{MapperCounters, MapperState};
use crate::mapping::triangulate::TrackObservation;
use crate::system::config::SlamConfig;
use crate::system::pipeline::{PipelineState, SavedFrame};
use crate::system::slam::Slam;
use crate::system::types::FrameResult;

use super::files::{
    apply_map_extra, decode_archive, decode_image, decode_keyframes, decode_tracks,
    decode_trajectory, fnv1a64,
};
use super::{
    ARCHIVE_FILE, CONFIG_FILE, FORMAT, FileRecord, KEYFRAMES_FILE, LAST_FRAME_FILE, MANIFEST_FILE,
    MAP_EXTRA_FILE, MAP_FILE, Manifest, TRACKS_FILE, TRAJECTORY_FILE, VERSION, keyframe_image_name,
    keyframe_mask_name,
};

/// The session's files as the manifest lists them.
struct Folder<'a> {
    dir: &'a Path,
    files: &'a [FileRecord],
}

impl Folder<'_> {
    fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// The bytes of `name`, after checking them against the manifest's size and checksum.
    fn read(&self, name: &str) -> Result<Vec<u8>> {
        let bytes = self.read_unchecked(name)?;
        self.check(name, &bytes)?;
        Ok(bytes)
    }

    fn read_unchecked(&self, name: &str) -> Result<Vec<u8>> {
        let path = self.path(name);
        std::fs::read(&path).map_err(|e| Error::io(&path, e))
    }

    /// Compares `bytes` (of `name`) with the manifest's size and checksum.
    fn check(&self, name: &str, bytes: &[u8]) -> Result<()> {
        let record = self.files.iter().find(|f| f.name == name).ok_or_else(|| {
            Error::parse(
                self.dir.join(MANIFEST_FILE),
                0,
                format!("no entry for {name}"),
            )
        })?;
        if bytes.len() as u64 != record.bytes {
            return Err(Error::parse(
                self.path(name),
                0,
                format!(
                    "{} bytes, the manifest lists {} (truncated or rewritten after the save)",
                    bytes.len(),
                    record.bytes
                ),
            ));
        }
        if format!("{:016x}", fnv1a64(bytes)) != record.fnv1a64 {
            return Err(Error::parse(
                self.path(name),
                0,
                "checksum differs from the manifest's (the file is corrupt)",
            ));
        }
        Ok(())
    }

    /// A text file: parsed first, so that malformed content is reported with its line, then
    /// checked against the manifest.
    fn read_text<T>(&self, name: &str, parse: impl FnOnce(&str, &Path) -> Result<T>) -> Result<T> {
        let path = self.path(name);
        let raw = self.read_unchecked(name)?;
        let text = std::str::from_utf8(&raw).map_err(|e| {
            let line = raw[..e.valid_up_to()]
                .iter()
                .filter(|&&b| b == b'\n')
                .count()
                + 1;
            Error::parse(&path, line, "not UTF-8 text")
        })?;
        let value = parse(text, &path)?;
        self.check(name, &raw)?;
        Ok(value)
    }
}

/// The 1-based line of byte `offset` in `text`.
fn line_of(text: &str, offset: usize) -> usize {
    text.as_bytes()
        .iter()
        .take(offset)
        .filter(|&&b| b == b'\n')
        .count()
        + 1
}

/// Whether `dir` holds a complete session: its manifest reads and every file it lists has the
/// listed size and checksum (what a load checks first; nothing is decoded).
pub(super) fn verify_complete(dir: &Path) -> Result<()> {
    let manifest = read_manifest(dir)?;
    let folder = Folder {
        dir,
        files: &manifest.files,
    };
    for f in &manifest.files {
        folder.read(&f.name)?;
    }
    Ok(())
}

fn read_manifest(dir: &Path) -> Result<Manifest> {
    let path = dir.join(MANIFEST_FILE);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(Error::io(
                &path,
                std::io::Error::new(
                    e.kind(),
                    "no session manifest: not a session folder, or its save did not complete",
                ),
            ));
        }
        Err(e) => return Err(Error::io(&path, e)),
    };
    let manifest: Manifest = toml::from_str(&text).map_err(|e| {
        let line = e.span().map_or(0, |s| line_of(&text, s.start));
        Error::parse(&path, line, e.message().to_owned())
    })?;
    if manifest.format != FORMAT || manifest.version != VERSION {
        return Err(Error::parse(
            &path,
            1,
            format!(
                "{:?} version {}: this build reads {FORMAT:?} version {VERSION}",
                manifest.format, manifest.version
            ),
        ));
    }
    Ok(manifest)
}

/// Refuses a configuration that would give the saved map or images another meaning (the
/// [module docs](super) list the fields).
fn check_compatible(saved: &SlamConfig, config: &SlamConfig, dir: &Path) -> Result<()> {
    let differs = |field: &str, saved: String, given: String| {
        Error::invalid(
            format!("config {field}"),
            format!(
                "the session in {} was made with {saved}, this configuration has {given}",
                dir.display()
            ),
        )
    };
    if saved.camera != config.camera {
        return Err(differs(
            "camera",
            format!("another camera ({:?})", saved.camera),
            format!("{:?}", config.camera),
        ));
    }
    for (field, a, b) in [
        (
            "frame.tracking_scale",
            saved.frame.tracking_scale,
            config.frame.tracking_scale,
        ),
        (
            "frame.mapping_scale",
            saved.frame.mapping_scale,
            config.frame.mapping_scale,
        ),
    ] {
        if a != b {
            return Err(differs(field, a.to_string(), b.to_string()));
        }
    }
    if saved.hash() != config.hash() {
        tracing::info!(
            dir = %dir.display(),
            "the session's configuration differs outside the camera and the frame scales; \
             continuing with the new one"
        );
    }
    Ok(())
}

fn pose(rows: &[f64; 12], manifest: &Path, what: &str) -> Result<Se3> {
    if !rows.iter().all(|v| v.is_finite()) {
        return Err(Error::parse(manifest, 0, format!("{what}: not finite")));
    }
    Se3::from_rows_3x4(rows).map_err(|e| Error::parse(manifest, 0, format!("{what}: {e}")))
}

/// Keyframes with their images, masks and observations.
fn read_keyframes(
    folder: &Folder<'_>,
    observations: &[TrackObservation],
    k_map: &crate::geometry::Intrinsics,
) -> Result<Vec<Keyframe>> {
    let records = folder.read_text(KEYFRAMES_FILE, decode_keyframes)?;
    let (w, h) = (k_map.width as usize, k_map.height as usize);
    let mut out = Vec::with_capacity(records.len());
    for r in records {
        let name = keyframe_image_name(r.keyframe_id);
        let path = folder.path(&name);
        let image = decode_image(&folder.read(&name)?, &path, w, h, 3)?;
        let obs: Vec<crate::mapping::keyframes::TrackObservation> = observations
            .iter()
            .filter(|o| o.frame_id == r.frame_id)
            .map(|o| crate::mapping::keyframes::TrackObservation {
                track_id: o.track_id,
                pixel: o.pixel,
            })
            .collect();
        let bad = |e: Error| Error::parse(folder.path(KEYFRAMES_FILE), 0, e.to_string());
        let mut k = Keyframe::new(
            r.keyframe_id,
            r.frame_id,
            r.timestamp,
            r.t_cw,
            image,
            *k_map,
            r.median_depth,
        )
        .and_then(|k| k.with_exposure(r.exposure))
        .and_then(|k| k.with_tracked(r.tracked_t_cw, r.tracked_step))
        .and_then(|k| k.with_observations(obs))
        .map_err(bad)?;
        if r.has_mask {
            let name = keyframe_mask_name(r.keyframe_id);
            let path = folder.path(&name);
            let mask = decode_image(&folder.read(&name)?, &path, w, h, 1)?;
            k = k.with_mask(mask).map_err(bad)?;
        }
        out.push(k);
    }
    Ok(out)
}

impl Slam {
    /// [`Slam::load_session`] when `dir` holds a session, `None` when it holds none (absent or
    /// empty folder), after finishing or undoing a save that a crash interrupted there: what a
    /// service that resumes across restarts calls.
    ///
    /// # Errors
    /// As [`Slam::load_session`]'s; a folder that holds a session that does not load is an
    /// error, never `None` (starting afresh would overwrite it at the next save).
    pub fn load_session_if_present(dir: &Path, config: SlamConfig) -> Result<Option<Slam>> {
        super::recover::recover_interrupted_save(dir)?;
        let empty = match std::fs::read_dir(dir) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => true,
            Err(e) => return Err(Error::io(dir, e)),
            Ok(mut entries) => entries.next().is_none(),
        };
        if empty {
            return Ok(None);
        }
        Self::load_session(dir, config).map(Some)
    }

    /// Reads the session in `dir` (written by [`Slam::save_session`]) and continues it with
    /// `config`: a new instance in the *Tracking* state, with the saved map in the mapper and
    /// the tracker, the keyframe store (window, images, poses, exposures), the tracker at the
    /// last saved frame, and the trajectory. New frames get ids after the last saved one and
    /// need timestamps after its. `config` may differ from the saved configuration except in
    /// the camera and the frame scales (see the module docs, which also list what is
    /// not restored). A save that a crash interrupted in `dir` is finished or undone first
    /// (the newest complete session wins; see `session::recover`).
    ///
    /// # Errors
    /// Nothing is returned but the error when any of this fails: [`Error::Io`] for a missing
    /// file (the manifest included: an incomplete save), [`Error::Parse`] naming the file (with
    /// the 1-based line for text files) for a truncated, corrupt or inconsistent one,
    /// [`Error::InvalidInput`] for an invalid `config` or one incompatible with the session.
    pub fn load_session(dir: &Path, config: SlamConfig) -> Result<Slam> {
        config.validate()?;
        super::recover::recover_interrupted_save(dir)?;
        let manifest = read_manifest(dir)?;
        let manifest_path = dir.join(MANIFEST_FILE);
        let folder = Folder {
            dir,
            files: &manifest.files,
        };
        let (saved, saved_hash) = folder.read_text(CONFIG_FILE, |text, path| {
            let config = SlamConfig::from_toml_str(text)
                .map_err(|e| Error::parse(path, 0, e.to_string()))?;
            Ok((config, SlamConfig::hash_text(text)))
        })?;
        if format!("{saved_hash:016x}") != manifest.config_hash {
            return Err(Error::parse(
                folder.path(CONFIG_FILE),
                0,
                "its hash differs from the manifest's config_hash",
            ));
        }
        check_compatible(&saved, &config, dir)?;
        let s = &manifest.state;

        let trajectory: Vec<FrameResult> = folder.read_text(TRAJECTORY_FILE, decode_trajectory)?;
        let inconsistent = |what: String| Error::parse(&manifest_path, 0, what);
        if trajectory.len() as u64 != s.frames {
            return Err(inconsistent(format!(
                "{} frames, {TRAJECTORY_FILE} has {}",
                s.frames,
                trajectory.len()
            )));
        }
        let last = trajectory
            .get(usize::try_from(s.last_frame_id).unwrap_or(usize::MAX))
            .ok_or_else(|| {
                inconsistent(format!(
                    "last frame {} is not in {TRAJECTORY_FILE}",
                    s.last_frame_id
                ))
            })?;

        let mut map = read_ply(&folder.read(MAP_FILE)?, &folder.path(MAP_FILE))?;
        apply_map_extra(
            &folder.read(MAP_EXTRA_FILE)?,
            &folder.path(MAP_EXTRA_FILE),
            &mut map,
        )?;
        if map.len() as u64 != s.gaussians {
            return Err(inconsistent(format!(
                "{} Gaussians, {MAP_FILE} has {}",
                s.gaussians,
                map.len()
            )));
        }
        let observations = decode_tracks(&folder.read(TRACKS_FILE)?, &folder.path(TRACKS_FILE))?;
        if let Some(o) = observations.iter().find(|o| o.track_id >= s.track_id_base) {
            return Err(inconsistent(format!(
                "track {} is not below track_id_base {}",
                o.track_id, s.track_id_base
            )));
        }

        // Sessions saved before the archive existed have none.
        let archive = if folder.files.iter().any(|f| f.name == ARCHIVE_FILE) {
            decode_archive(&folder.read(ARCHIVE_FILE)?, &folder.path(ARCHIVE_FILE))?
        } else {
            Vec::new()
        };

        let mut slam = Slam::new(config)?;
        let k_map = slam.mapping_intrinsics();
        let k_track = slam.tracking_intrinsics();
        let keyframes = read_keyframes(&folder, &observations, &k_map)?;
        if keyframes.len() as u64 != s.keyframes {
            return Err(inconsistent(format!(
                "{} keyframes, {KEYFRAMES_FILE} has {}",
                s.keyframes,
                keyframes.len()
            )));
        }
        let last_image = decode_image(
            &folder.read(LAST_FRAME_FILE)?,
            &folder.path(LAST_FRAME_FILE),
            k_track.width as usize,
            k_track.height as usize,
            3,
        )?;
        let scale = SceneScale::new(s.scale_reference_depth, s.scale_metres_per_unit)
            .map_err(|e| inconsistent(format!("scene scale: {e}")))?;
        let before_last = match (s.before_last_timestamp_ns, &s.before_last_t_cw) {
            (Some(t), Some(rows)) => Some((
                Timestamp::from_nanos(t),
                pose(rows, &manifest_path, "before_last_t_cw")?,
            )),
            (None, None) => None,
            _ => {
                return Err(inconsistent(
                    "before_last_timestamp_ns and before_last_t_cw come together".into(),
                ));
            }
        };
        let pipeline = PipelineState {
            scale,
            metric: s.metric,
            external: s.external,
            frames_since_keyframe: s.frames_since_keyframe,
            keyframes_mapped: s.keyframes_mapped,
            track_id_base: s.track_id_base,
            last_keyframe_t_cw: pose(&s.last_keyframe_t_cw, &manifest_path, "last_keyframe_t_cw")?,
            last_frame: SavedFrame {
                frame_id: s.last_frame_id,
                timestamp: last.timestamp,
                t_cw: pose(&s.last_frame_t_cw, &manifest_path, "last_frame_t_cw")?,
                image: last_image,
            },
            before_last,
        };
        let mapper = MapperState {
            map,
            keyframes,
            window: s.window.clone(),
            observations,
            archive,
            counters: MapperCounters {
                next_keyframe_id: s.next_keyframe_id,
                store_initialised: s.store_initialised,
                initial_ba_done: s.initial_ba_done,
                fixed_keyframe: s.fixed_keyframe,
                ba_iterations: s.ba_iterations,
                background: s.background,
            },
        };
        if slam.config().budget.max_gaussians < mapper.map.len() {
            tracing::warn!(
                gaussians = mapper.map.len(),
                budget = slam.config().budget.max_gaussians,
                "the loaded map is over this configuration's budget: the next insertion coarsens it"
            );
        }
        slam.in_pool(|p| p.restore(pipeline, mapper))
            .map_err(|e| match e {
                // The saved keyframes, window or counters contradict each other.
                Error::InvalidInput { .. } | Error::SizeMismatch { .. } => Error::parse(
                    &manifest_path,
                    0,
                    format!("the session does not restore: {e}"),
                ),
                other => other,
            })?;
        slam.trajectory = trajectory;
        slam.resumed_frames = Some(slam.trajectory.len());
        tracing::info!(
            dir = %dir.display(),
            frames = slam.trajectory.len(),
            keyframes = s.keyframes,
            gaussians = s.gaussians,
            "session loaded"
        );
        Ok(slam)
    }

    /// Places the tracker at `t_wc` (world-from-camera) for the first frame after
    /// [`Slam::load_session`], typically in localisation-only mode (`mapping.localisation_only`):
    /// that frame starts from this pose instead of the last saved one and is refined against
    /// the map (within the tracking gate's trust region around it; see
    /// [`crate::tracking::Tracker::place`]).
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for a non-finite pose; [`Error::InvalidState`] on an instance
    /// without a loaded map, once a frame was pushed after loading, or on a map made from
    /// external poses outside localisation-only mode. The instance is unchanged then.
    pub fn set_initial_pose(&mut self, t_wc: &Se3) -> Result<()> {
        let finite = t_wc.translation.iter().all(|v| v.is_finite())
            && t_wc.rotation.matrix().iter().all(|v| v.is_finite());
        if !finite {
            return Err(Error::invalid("initial pose t_wc", "not finite"));
        }
        let Some(loaded) = self.resumed_frames else {
            return Err(Error::InvalidState(
                "set_initial_pose needs a map to localise in: load a session \
                 (Slam::load_session) first; this instance has no saved map"
                    .into(),
            ));
        };
        if self.trajectory.len() != loaded {
            return Err(Error::InvalidState(format!(
                "set_initial_pose only before the first frame after loading ({} frames were \
                 pushed since)",
                self.trajectory.len() - loaded
            )));
        }
        self.pipeline.set_initial_pose(t_wc.inverse())?;
        self.placed_frame = Some(self.trajectory.len() as u64);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::system::config::CameraSection;
    use crate::system::session::StateRecord;

    fn manifest() -> Manifest {
        let t = crate::geometry::Se3::new(
            crate::geometry::So3::exp(&nalgebra::Vector3::new(0.3, -0.1, 0.7)),
            nalgebra::Vector3::new(1.0 / 3.0, -2e-9, 7.5),
        );
        Manifest {
            format: FORMAT.into(),
            version: VERSION,
            config_hash: "00ff00ff00ff00ff".into(),
            state: StateRecord {
                frames: 3,
                keyframes: 2,
                gaussians: 10,
                external: false,
                metric: true,
                scale_reference_depth: 0.1,
                scale_metres_per_unit: Some(1.0 / 7.0),
                frames_since_keyframe: 1,
                keyframes_mapped: 2,
                track_id_base: 99,
                last_keyframe_t_cw: t.to_rows_3x4(),
                last_frame_id: 2,
                last_frame_t_cw: t.inverse().to_rows_3x4(),
                before_last_timestamp_ns: Some(-4),
                before_last_t_cw: Some(t.to_rows_3x4()),
                window: vec![1, 0],
                next_keyframe_id: Some(2),
                store_initialised: true,
                initial_ba_done: false,
                fixed_keyframe: None,
                ba_iterations: 1234,
                background: [0.1, 1.0 / 3.0, 0.0],
            },
            files: vec![FileRecord::of("map.ply", b"abc")],
        }
    }

    #[test]
    fn the_manifest_round_trips_exactly_and_errors_name_its_line() {
        let tmp = tempfile::tempdir().unwrap();
        let m = manifest();
        let text = toml::to_string(&m).unwrap();
        std::fs::write(tmp.path().join(MANIFEST_FILE), &text).unwrap();
        assert_eq!(read_manifest(tmp.path()).unwrap(), m);

        let broken = text.replacen("frames = 3", "frames = three", 1);
        std::fs::write(tmp.path().join(MANIFEST_FILE), &broken).unwrap();
        let e = read_manifest(tmp.path()).unwrap_err();
        let line = broken
            .lines()
            .position(|l| l.starts_with("frames = three"))
            .unwrap()
            + 1;
        assert!(
            matches!(e, Error::Parse { line: l, .. } if l == line),
            "{e}"
        );

        let other = text.replacen("version = 1", "version = 2", 1);
        std::fs::write(tmp.path().join(MANIFEST_FILE), other).unwrap();
        let e = read_manifest(tmp.path()).unwrap_err();
        assert!(e.to_string().contains("version 2"), "{e}");

        let e = read_manifest(&tmp.path().join("none")).unwrap_err();
        assert!(matches!(e, Error::Io { .. }), "{e}");
        assert!(
            e.to_string().contains(MANIFEST_FILE) && e.to_string().contains("manifest"),
            "{e}"
        );
    }

    #[test]
    fn only_the_camera_and_the_frame_scales_must_match() {
        let camera = CameraSection {
            width: 64,
            height: 48,
            fx: 60.0,
            fy: 60.0,
            cx: 31.5,
            cy: 23.5,
            distortion: None,
            t_vehicle_camera: None,
            height_m: None,
        };
        let saved = SlamConfig::preset("ci", camera).unwrap();
        let dir = Path::new("s");
        let mut c = saved.clone();
        c.tracking.max_iterations = 3;
        c.mapping.localisation_only = true;
        c.mapping.window_size = 6;
        c.runtime.threads = 1;
        check_compatible(&saved, &c, dir).unwrap();
        let mut c = saved.clone();
        c.camera.distortion = Some([0.1, 0.0, 0.0, 0.0, 0.0]);
        let e = check_compatible(&saved, &c, dir).unwrap_err();
        assert!(e.to_string().contains("config camera"), "{e}");
        let mut c = saved.clone();
        c.frame.tracking_scale = 0.5;
        let e = check_compatible(&saved, &c, dir).unwrap_err();
        assert!(e.to_string().contains("frame.tracking_scale"), "{e}");
    }
}
