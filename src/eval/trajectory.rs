//! Trajectories for evaluation, and their TUM and KITTI file formats.
//!
//! Both file formats store *camera-to-world* poses (`T_wc`: where the camera is), unlike the
//! crate's internal `T_cw`; a [`Trajectory`] therefore holds `T_wc`, named as such, and offers
//! [`Trajectory::from_t_cw`] for the pipeline's poses.
//!
//! - TUM: one pose per line, `timestamp tx ty tz qx qy qz qw` (seconds; quaternion Hamilton, x y z
//!   w order), `#` starts a comment line. Timestamps are parsed from their decimal text exactly to
//!   the nanosecond (an `f64` of ~1.3e9 s only resolves ~0.2 us).
//! - KITTI: one pose per line, the 12 numbers of the row-major 3x4 matrix `[R | t]` of `T_wc`; no
//!   timestamps, so poses are identified by their line order (frame index 0, 1, ...).

use std::io::{BufWriter, Write};
use std::path::Path;

use nalgebra::Vector3;

use crate::Timestamp;
use crate::error::{Error, Result};
use crate::geometry::{Se3, So3};

/// A sequence of camera poses `T_wc`, with timestamps (TUM) or without (KITTI), and optionally
/// the index of the source frame each pose belongs to (e.g. for replays of a frame list).
///
/// Invariants (checked by the constructors): timestamps, when present, are one per pose and
/// non-decreasing; frame indices, when present, are one per pose.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Trajectory {
    timestamps: Option<Vec<Timestamp>>,
    t_wc: Vec<Se3>,
    frame_indices: Option<Vec<usize>>,
}

impl Trajectory {
    /// A timed trajectory from camera-to-world poses. Errors when the lengths differ or the
    /// timestamps decrease (equal neighbours are allowed: real TUM ground truth has them).
    pub fn from_t_wc(timestamps: Vec<Timestamp>, t_wc: Vec<Se3>) -> Result<Self> {
        if timestamps.len() != t_wc.len() {
            return Err(Error::size_mismatch(
                "trajectory timestamps vs poses",
                t_wc.len(),
                timestamps.len(),
            ));
        }
        if let Some(i) = timestamps.windows(2).position(|w| w[1] < w[0]) {
            return Err(Error::invalid(
                "trajectory timestamps",
                format!(
                    "pose {} at {} is earlier than pose {} at {}",
                    i + 1,
                    timestamps[i + 1],
                    i,
                    timestamps[i]
                ),
            ));
        }
        Ok(Self {
            timestamps: Some(timestamps),
            t_wc,
            frame_indices: None,
        })
    }

    /// A timed trajectory from the crate's camera-from-world poses (each is inverted).
    pub fn from_t_cw(timestamps: Vec<Timestamp>, t_cw: &[Se3]) -> Result<Self> {
        Self::from_t_wc(timestamps, t_cw.iter().map(Se3::inverse).collect())
    }

    /// A trajectory without timestamps (poses identified by their order, as in KITTI files).
    pub fn from_t_wc_untimed(t_wc: Vec<Se3>) -> Self {
        Self {
            timestamps: None,
            t_wc,
            frame_indices: None,
        }
    }

    /// Attaches the source frame index of every pose. Errors when the length differs.
    pub fn with_frame_indices(mut self, frame_indices: Vec<usize>) -> Result<Self> {
        if frame_indices.len() != self.t_wc.len() {
            return Err(Error::size_mismatch(
                "trajectory frame indices vs poses",
                self.t_wc.len(),
                frame_indices.len(),
            ));
        }
        self.frame_indices = Some(frame_indices);
        Ok(self)
    }

    /// Number of poses.
    pub fn len(&self) -> usize {
        self.t_wc.len()
    }

    /// True when there is no pose.
    pub fn is_empty(&self) -> bool {
        self.t_wc.is_empty()
    }

    /// The camera-to-world poses.
    pub fn t_wc(&self) -> &[Se3] {
        &self.t_wc
    }

    /// The timestamps, one per pose, when the trajectory is timed.
    pub fn timestamps(&self) -> Option<&[Timestamp]> {
        self.timestamps.as_deref()
    }

    /// The source frame indices, one per pose, when known.
    pub fn frame_indices(&self) -> Option<&[usize]> {
        self.frame_indices.as_deref()
    }

    /// The camera centres in the world frame (the translation of each `T_wc`).
    pub fn positions_w(&self) -> Vec<Vector3<f64>> {
        self.t_wc.iter().map(|t| t.translation).collect()
    }
}

/// Reads a TUM trajectory file (`timestamp tx ty tz qx qy qz qw` per line, `T_wc`).
pub fn read_tum(path: &Path) -> Result<Trajectory> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_tum(&text, path)
}

/// Parses TUM trajectory text; `source` names the input in errors (with 1-based line numbers).
pub fn parse_tum(text: &str, source: &Path) -> Result<Trajectory> {
    let mut timestamps = Vec::new();
    let mut t_wc = Vec::new();
    for (line_idx, line) in text.lines().enumerate() {
        let line_no = line_idx + 1;
        let content = line.trim();
        if content.is_empty() || content.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = content.split_whitespace().collect();
        if fields.len() != 8 {
            return Err(Error::parse(
                source,
                line_no,
                format!(
                    "expected 8 fields (timestamp tx ty tz qx qy qz qw), found {}",
                    fields.len()
                ),
            ));
        }
        let stamp = Timestamp::parse_decimal_seconds(fields[0]).ok_or_else(|| {
            Error::parse(
                source,
                line_no,
                format!("invalid timestamp {:?}", fields[0]),
            )
        })?;
        let mut v = [0.0f64; 7];
        for (k, (slot, field)) in v.iter_mut().zip(&fields[1..]).enumerate() {
            *slot = parse_finite(field).ok_or_else(|| {
                Error::parse(
                    source,
                    line_no,
                    format!("field {} ({field:?}) is not a finite number", k + 2),
                )
            })?;
        }
        // File order x y z w; So3 takes w x y z.
        let rotation = So3::from_quaternion_wxyz([v[6], v[3], v[4], v[5]])
            .map_err(|e| Error::parse(source, line_no, format!("bad quaternion: {e}")))?;
        if let Some(&prev) = timestamps.last()
            && stamp < prev
        {
            return Err(Error::parse(
                source,
                line_no,
                format!("timestamp {stamp} is earlier than the previous pose's {prev}"),
            ));
        }
        timestamps.push(stamp);
        t_wc.push(Se3::new(rotation, Vector3::new(v[0], v[1], v[2])));
    }
    Trajectory::from_t_wc(timestamps, t_wc)
}

/// Writes a timed trajectory as a TUM file (timestamps with 9 decimals, exact; numbers in
/// their shortest round-trip form). Errors when the trajectory has no timestamps.
pub fn write_tum(path: &Path, trajectory: &Trajectory) -> Result<()> {
    let Some(stamps) = trajectory.timestamps() else {
        return Err(Error::invalid(
            "trajectory for a TUM file",
            "has no timestamps (TUM needs one per pose)",
        ));
    };
    write_lines(path, |w| {
        writeln!(w, "# timestamp tx ty tz qx qy qz qw (camera-to-world)")?;
        for (stamp, pose) in stamps.iter().zip(trajectory.t_wc()) {
            let t = pose.translation;
            let [qw, qx, qy, qz] = pose.rotation.quaternion_wxyz();
            writeln!(
                w,
                "{} {} {} {} {} {} {} {}",
                stamp.to_decimal_seconds(),
                t.x,
                t.y,
                t.z,
                qx,
                qy,
                qz,
                qw
            )?;
        }
        Ok(())
    })
}

/// Reads a KITTI pose file (12 numbers per line: row-major 3x4 `[R | t]` of `T_wc`). The
/// trajectory is untimed and its frame indices are the line order 0, 1, ...; blank lines are
/// skipped.
pub fn read_kitti(path: &Path) -> Result<Trajectory> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_kitti(&text, path)
}

/// Parses KITTI pose text; `source` names the input in errors (with 1-based line numbers).
pub fn parse_kitti(text: &str, source: &Path) -> Result<Trajectory> {
    let mut t_wc = Vec::new();
    for (line_idx, line) in text.lines().enumerate() {
        let line_no = line_idx + 1;
        if line.trim().is_empty() {
            continue;
        }
        let mut v = [0.0f64; 12];
        let mut count = 0usize;
        for field in line.split_whitespace() {
            if let Some(slot) = v.get_mut(count) {
                *slot = parse_finite(field).ok_or_else(|| {
                    Error::parse(
                        source,
                        line_no,
                        format!("field {} ({field:?}) is not a finite number", count + 1),
                    )
                })?;
            }
            count += 1;
        }
        if count != 12 {
            return Err(Error::parse(
                source,
                line_no,
                format!("expected 12 numbers (row-major 3x4 pose), found {count}"),
            ));
        }
        let pose = Se3::from_rows_3x4(&v)
            .map_err(|e| Error::parse(source, line_no, format!("bad pose: {e}")))?;
        t_wc.push(pose);
    }
    let n = t_wc.len();
    Trajectory::from_t_wc_untimed(t_wc).with_frame_indices((0..n).collect())
}

/// Writes a trajectory as a KITTI pose file (timestamps and frame indices are not stored).
pub fn write_kitti(path: &Path, trajectory: &Trajectory) -> Result<()> {
    write_lines(path, |w| {
        for pose in trajectory.t_wc() {
            let rows = pose.to_rows_3x4();
            let line: Vec<String> = rows.iter().map(|x| x.to_string()).collect();
            writeln!(w, "{}", line.join(" "))?;
        }
        Ok(())
    })
}

fn write_lines(
    path: &Path,
    body: impl FnOnce(&mut BufWriter<std::fs::File>) -> std::io::Result<()>,
) -> Result<()> {
    let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let mut w = BufWriter::new(file);
    body(&mut w)
        .and_then(|()| w.flush())
        .map_err(|e| Error::io(path, e))
}

fn parse_finite(s: &str) -> Option<f64> {
    s.parse::<f64>().ok().filter(|x| x.is_finite())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector6;

    fn sample_trajectory() -> Trajectory {
        let stamps = vec![
            Timestamp::from_nanos(1_305_031_098_665_900_001),
            Timestamp::from_nanos(1_305_031_098_675_800_000),
            Timestamp::from_nanos(1_305_031_098_675_800_000),
            Timestamp::from_nanos(1_305_031_100_000_000_000),
        ];
        let poses = vec![
            Se3::identity(),
            Se3::exp(&Vector6::new(0.1, -2.0, 3.5, 0.3, -0.2, 0.1)),
            Se3::exp(&Vector6::new(1e-7, 0.0, 120.0, 3.1, 0.05, -0.02)),
            Se3::exp(&Vector6::new(-5.0, 0.25, 0.0, 0.0, 0.0, -2.9)),
        ];
        Trajectory::from_t_wc(stamps, poses).unwrap()
    }

    fn assert_poses_close(a: &Trajectory, b: &Trajectory, tol: f64) {
        assert_eq!(a.len(), b.len());
        for (p, q) in a.t_wc().iter().zip(b.t_wc()) {
            let d = (p.matrix() - q.matrix()).abs().max();
            assert!(d <= tol, "pose differs by {d}");
        }
    }

    #[test]
    fn tum_round_trip_is_exact() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("traj.txt");
        let traj = sample_trajectory();
        write_tum(&path, &traj).unwrap();
        let back = read_tum(&path).unwrap();
        assert_eq!(back.timestamps(), traj.timestamps());
        // Quaternions are re-normalised on reading: rounding level only.
        assert_poses_close(&back, &traj, 1e-14);
    }

    #[test]
    fn kitti_round_trip_keeps_order_as_frame_index() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("poses.txt");
        let traj = sample_trajectory();
        write_kitti(&path, &traj).unwrap();
        let back = read_kitti(&path).unwrap();
        assert!(back.timestamps().is_none());
        assert_eq!(back.frame_indices(), Some(&[0, 1, 2, 3][..]));
        assert_poses_close(&back, &traj, 1e-14);
    }

    #[test]
    fn tum_parses_comments_and_quaternion_order() {
        // A 90 degree rotation about z, written x y z w = 0 0 s s.
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let text = format!("# header\n\n1305031098.6659 1 2 3 0 0 {s} {s}\n  # indented comment\n");
        let traj = parse_tum(&text, Path::new("mem.txt")).unwrap();
        assert_eq!(traj.len(), 1);
        assert_eq!(
            traj.timestamps().unwrap()[0],
            Timestamp::from_nanos(1_305_031_098_665_900_000)
        );
        let p = &traj.t_wc()[0];
        assert_eq!(p.translation, Vector3::new(1.0, 2.0, 3.0));
        let x_axis = p.rotation.act(&Vector3::x());
        assert!((x_axis - Vector3::y()).norm() < 1e-15);
    }

    #[test]
    fn tum_errors_name_file_and_line() {
        let cases = [
            ("1 2 3\n", 1, "expected 8 fields"),
            ("# c\n1 0 0 0 0 0 0 1\n2 0 0 x 0 0 0 1\n", 3, "field 4"),
            ("1 0 0 0 0 0 0 0\n", 1, "quaternion"),
            ("abc 0 0 0 0 0 0 1\n", 1, "timestamp"),
            ("2 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n", 2, "earlier"),
            ("1 0 0 inf 0 0 0 1\n", 1, "finite"),
        ];
        for (text, line, needle) in cases {
            let err = parse_tum(text, Path::new("gt.txt")).unwrap_err();
            match &err {
                Error::Parse {
                    path,
                    line: l,
                    reason,
                } => {
                    assert_eq!(path, Path::new("gt.txt"));
                    assert_eq!(*l, line, "{err}");
                    assert!(reason.contains(needle), "{err}");
                }
                other => panic!("unexpected error {other}"),
            }
        }
        let err = read_tum(Path::new("/nonexistent/gt.txt")).unwrap_err();
        assert!(matches!(err, Error::Io { .. }));
    }

    #[test]
    fn kitti_errors_name_file_and_line() {
        let ok = "1 0 0 0 0 1 0 0 0 0 1 0\n";
        let cases = [
            (format!("{ok}1 0 0 0 0 1 0 0 0 0 1\n"), 2, "found 11"),
            (
                format!("{ok}{ok}1 0 0 0 0 1 0 0 0 0 1 0 7\n"),
                3,
                "found 13",
            ),
            ("2 0 0 0 0 1 0 0 0 0 1 0\n".to_string(), 1, "bad pose"),
            ("1 0 0 0 0 1 0 0 0 0 1 NaN\n".to_string(), 1, "field 12"),
        ];
        for (text, line, needle) in cases {
            let err = parse_kitti(&text, Path::new("06.txt")).unwrap_err();
            match &err {
                Error::Parse {
                    path,
                    line: l,
                    reason,
                } => {
                    assert_eq!(path, Path::new("06.txt"));
                    assert_eq!(*l, line, "{err}");
                    assert!(reason.contains(needle), "{err}");
                }
                other => panic!("unexpected error {other}"),
            }
        }
    }

    #[test]
    fn constructors_check_invariants() {
        let t = |ns| Timestamp::from_nanos(ns);
        assert!(Trajectory::from_t_wc(vec![t(0)], vec![]).is_err());
        assert!(Trajectory::from_t_wc(vec![t(2), t(1)], vec![Se3::identity(); 2]).is_err());
        let traj = Trajectory::from_t_wc(vec![t(1), t(1)], vec![Se3::identity(); 2]).unwrap();
        assert!(traj.clone().with_frame_indices(vec![0]).is_err());
        assert_eq!(
            traj.with_frame_indices(vec![4, 9]).unwrap().frame_indices(),
            Some(&[4, 9][..])
        );
        // from_t_cw inverts: the camera centre of T_cw = (I, -c) is c.
        let t_cw = Se3::new(So3::identity(), Vector3::new(-1.0, -2.0, -3.0));
        let traj = Trajectory::from_t_cw(vec![t(0)], &[t_cw]).unwrap();
        assert_eq!(traj.positions_w()[0], Vector3::new(1.0, 2.0, 3.0));
        let untimed = Trajectory::from_t_wc_untimed(vec![Se3::identity()]);
        let dir = tempfile::tempdir().unwrap();
        assert!(write_tum(&dir.path().join("x.txt"), &untimed).is_err());
    }
}
