//! Sessions on disk and the initial pose of localisation-only runs: the minimal versions the C
//! API is written against, to be replaced by the pipeline's own (they only use `Slam`'s public
//! surface, so they cannot restore pipeline internals).
//!
//! A session folder holds:
//! - `map.ply`: the latest map snapshot ([`Slam::export_map`]);
//! - `trajectory.txt`: one line per frame, `frame_id timestamp_ns state keyframe metric
//!   tx ty tz qw qx qy qz` (`T_wc`, Hamilton quaternion), after a `#` header line;
//! - `config.toml`: the configuration the session ran with.

use std::path::Path;

use crate::error::{Error, Result};
use crate::geometry::Se3;

use super::config::SlamConfig;
use super::slam::Slam;
use super::types::FrameState;

/// File names inside a session folder.
const MAP_FILE: &str = "map.ply";
const TRAJECTORY_FILE: &str = "trajectory.txt";
const CONFIG_FILE: &str = "config.toml";

impl Slam {
    /// Writes the session (map, trajectory, configuration) into `dir`, created if needed.
    pub fn save_session(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        self.export_map(&dir.join(MAP_FILE))?;
        let mut text = String::from(
            "# frame_id timestamp_ns state keyframe metric tx ty tz qw qx qy qz (T_wc)\n",
        );
        for r in self.trajectory() {
            let t = r.t_wc.translation;
            let q = r.t_wc.rotation.quaternion_wxyz();
            text.push_str(&format!(
                "{} {} {} {} {} {:e} {:e} {:e} {:e} {:e} {:e} {:e}\n",
                r.frame_id,
                r.timestamp.nanos(),
                r.state.name(),
                u8::from(r.is_keyframe),
                u8::from(r.metric),
                t[0],
                t[1],
                t[2],
                q[0],
                q[1],
                q[2],
                q[3]
            ));
        }
        let path = dir.join(TRAJECTORY_FILE);
        std::fs::write(&path, text).map_err(|e| Error::io(&path, e))?;
        let path = dir.join(CONFIG_FILE);
        std::fs::write(&path, self.config().to_toml_string()?).map_err(|e| Error::io(&path, e))
    }

    /// Reads the session in `dir` back and checks it against `config`.
    ///
    /// # Errors
    /// [`Error::Io`] / [`Error::Parse`] for a missing or truncated file (naming it, with the
    /// 1-based line for the trajectory), [`Error::InvalidInput`] when `config`'s camera differs
    /// from the session's, and [`Error::Unsupported`] once everything is read: re-inserting a
    /// map and trajectory needs the pipeline's session support, which this build lacks.
    pub fn load_session(dir: &Path, config: SlamConfig) -> Result<Slam> {
        let saved = SlamConfig::from_toml_file(&dir.join(CONFIG_FILE))?;
        if saved.camera != config.camera {
            return Err(Error::invalid(
                "session config",
                format!(
                    "the session in {} was made with another camera ({:?})",
                    dir.display(),
                    saved.camera
                ),
            ));
        }
        let map = crate::gaussians::ply::load_ply(&dir.join(MAP_FILE))?;
        let frames = read_trajectory(&dir.join(TRAJECTORY_FILE))?;
        tracing::info!(
            gaussians = map.len(),
            frames,
            dir = %dir.display(),
            "session read"
        );
        Err(Error::Unsupported(format!(
            "resuming the session in {} (map and {frames} frames read): this build's pipeline \
             cannot take a saved map",
            dir.display()
        )))
    }

    /// Places the first frame of a localisation-only run at `t_wc` in a loaded map.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] for a non-finite pose, [`Error::InvalidState`] once frames have
    /// been pushed, [`Error::Unsupported`] otherwise: localisation-only mode needs the pipeline's
    /// support, which this build lacks.
    pub fn set_initial_pose(&mut self, t_wc: &Se3) -> Result<()> {
        let finite = t_wc.translation.iter().all(|v| v.is_finite())
            && t_wc.rotation.matrix().iter().all(|v| v.is_finite());
        if !finite {
            return Err(Error::invalid("initial pose t_wc", "not finite"));
        }
        if !self.trajectory().is_empty() {
            return Err(Error::InvalidState(format!(
                "set_initial_pose after {} frames were pushed (only before the first)",
                self.trajectory().len()
            )));
        }
        Err(Error::Unsupported(
            "localisation-only mode (set_initial_pose) in this build's pipeline".into(),
        ))
    }
}

/// Parses a session trajectory; returns the number of frames.
fn read_trajectory(path: &Path) -> Result<usize> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    if !text.ends_with('\n') {
        return Err(Error::parse(path, text.lines().count(), "truncated line"));
    }
    let mut frames = 0usize;
    for (i, line) in text.lines().enumerate() {
        if line.starts_with('#') || line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() != 12 {
            return Err(Error::parse(
                path,
                i + 1,
                format!("{} fields, expected 12", f.len()),
            ));
        }
        let id: u64 = f[0]
            .parse()
            .map_err(|_| Error::parse(path, i + 1, format!("frame id {:?}", f[0])))?;
        if id != frames as u64 {
            return Err(Error::parse(
                path,
                i + 1,
                format!("frame id {id}, expected {frames}"),
            ));
        }
        f[1].parse::<i64>()
            .map_err(|_| Error::parse(path, i + 1, format!("timestamp {:?}", f[1])))?;
        let known = [
            FrameState::Initializing,
            FrameState::Ok,
            FrameState::Weak,
            FrameState::Lost,
            FrameState::External,
        ];
        if !known.iter().any(|s| s.name() == f[2]) {
            return Err(Error::parse(path, i + 1, format!("state {:?}", f[2])));
        }
        for v in &f[5..] {
            let x: f64 = v
                .parse()
                .map_err(|_| Error::parse(path, i + 1, format!("number {v:?}")))?;
            if !x.is_finite() {
                return Err(Error::parse(path, i + 1, format!("{v} is not finite")));
            }
        }
        frames += 1;
    }
    Ok(frames)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Timestamp;
    use crate::imgproc::{ImageView, PixelFormat};
    use crate::system::config::CameraSection;

    fn small_config() -> SlamConfig {
        let camera = CameraSection {
            width: 64,
            height: 48,
            fx: 60.0,
            fy: 60.0,
            cx: 31.5,
            cy: 23.5,
            distortion: None,
            t_vehicle_camera: None,
        };
        SlamConfig::preset("ci", camera).unwrap()
    }

    #[test]
    fn saved_sessions_read_back_and_truncation_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let mut slam = Slam::new(small_config()).unwrap();
        let px: Vec<u8> = (0..64 * 48).map(|i| (i * 7 % 200 + 20) as u8).collect();
        let img = ImageView::packed(64, 48, PixelFormat::Gray8, &px);
        slam.push_frame(&img, Timestamp::from_nanos(1), None)
            .unwrap();
        slam.push_frame(&img, Timestamp::from_nanos(2), None)
            .unwrap();
        slam.save_session(dir.path()).unwrap();
        let err = Slam::load_session(dir.path(), small_config()).unwrap_err();
        assert!(err.to_string().contains("2 frames"), "{err}");
        assert!(slam.set_initial_pose(&Se3::identity()).is_err());

        let traj = dir.path().join(TRAJECTORY_FILE);
        let text = std::fs::read_to_string(&traj).unwrap();
        std::fs::write(&traj, &text[..text.len() - 5]).unwrap();
        let err = Slam::load_session(dir.path(), small_config()).unwrap_err();
        assert!(matches!(err, Error::Parse { line: 3, .. }), "{err}");

        let mut other = small_config();
        other.camera.fx = 31.0;
        let err = Slam::load_session(dir.path(), other).unwrap_err();
        assert!(err.to_string().contains("another camera"), "{err}");
    }

    #[test]
    fn initial_pose_is_refused_after_the_first_frame() {
        let mut slam = Slam::new(small_config()).unwrap();
        let err = slam.set_initial_pose(&Se3::identity()).unwrap_err();
        assert!(matches!(err, Error::Unsupported(_)), "{err}");
        let px: Vec<u8> = (0..64 * 48).map(|i| (i * 5 % 200 + 20) as u8).collect();
        let img = ImageView::packed(64, 48, PixelFormat::Gray8, &px);
        slam.push_frame(&img, Timestamp::from_nanos(1), None)
            .unwrap();
        let err = slam.set_initial_pose(&Se3::identity()).unwrap_err();
        assert!(matches!(err, Error::InvalidState(_)), "{err}");
    }
}
