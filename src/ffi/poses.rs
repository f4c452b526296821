//! Reading poses back (one frame, the latest, the whole trajectory) and placing the first frame
//! of a localisation-only run.

use crate::error::Error;
use crate::geometry::Se3;
use crate::system::{FrameResult, FrameState};

use super::status::{FfiError, FfiResult, OgsStatus, guard};
use super::{OgsSlam, with_slam};

/// `ogs_get_pose`'s frame id for "the latest frame".
pub const OGS_LATEST_FRAME: u64 = 0xFFFF_FFFF_FFFF_FFFF;

/// How a frame's pose was obtained (`OgsFrameResult.state`).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OgsFrameState {
    /// Before the map exists: provisional, revised once initialisation has tracked the frame.
    Initializing = 0,
    /// Tracked and accepted.
    Ok = 1,
    /// Tracked weakly: the pose is the prior.
    Weak = 2,
    /// Tracking failed: the motion model's prediction.
    Lost = 3,
    /// Given by the caller (`ogs_push_frame_with_pose`).
    External = 4,
}

/// A Hamilton unit quaternion (w, x, y, z), `qw >= 0`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OgsQuaternion {
    /// Scalar part.
    pub qw: f64,
    /// x of the vector part.
    pub qx: f64,
    /// y of the vector part.
    pub qy: f64,
    /// z of the vector part.
    pub qz: f64,
}

/// One frame's result. Poses are world-from-camera (`T_wc`: "where is the camera"), OpenCV
/// camera axes (x right, y down, z forward), in map units (metres when `metric`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OgsFrameResult {
    /// 0, 1, 2, ... in push order.
    pub frame_id: u64,
    /// The caller's timestamp, nanoseconds.
    pub timestamp_ns: i64,
    /// `T_wc` as a row-major 4x4 matrix.
    pub t_wc: [f64; 16],
    /// The rotation of `T_wc`.
    pub rotation_wc: OgsQuaternion,
    /// The translation of `T_wc` (the camera centre in the world).
    pub translation_wc: [f64; 3],
    /// An `OgsFrameState` value.
    pub state: u32,
    /// 1 when the frame became a keyframe.
    pub is_keyframe: u32,
    /// 1 when map units are metres (external poses gave the scale), 0 when up to scale.
    pub metric: u32,
    /// Zero (keeps the size a multiple of 8 on every platform).
    pub reserved: u32,
}

impl From<&FrameResult> for OgsFrameResult {
    fn from(r: &FrameResult) -> Self {
        let m = r.t_wc.matrix();
        let mut t_wc = [0.0; 16];
        for (i, v) in t_wc.iter_mut().enumerate() {
            *v = m[(i / 4, i % 4)];
        }
        let [qw, qx, qy, qz] = r.t_wc.rotation.quaternion_wxyz();
        let t = r.t_wc.translation;
        OgsFrameResult {
            frame_id: r.frame_id,
            timestamp_ns: r.timestamp.nanos(),
            t_wc,
            rotation_wc: OgsQuaternion { qw, qx, qy, qz },
            translation_wc: [t[0], t[1], t[2]],
            state: state_code(r.state),
            is_keyframe: u32::from(r.is_keyframe),
            metric: u32::from(r.metric),
            reserved: 0,
        }
    }
}

/// The C code of a state ([`FrameState::code`], which [`OgsFrameState`] mirrors).
fn state_code(s: FrameState) -> u32 {
    s.code()
}

/// A caller's row-major 4x4 rigid transform.
///
/// # Safety
/// `m` must be NULL or point to 16 readable doubles.
pub(crate) unsafe fn read_pose(m: *const f64, what: &'static str) -> FfiResult<Se3> {
    if m.is_null() {
        return Err(FfiError::Null(what));
    }
    // SAFETY: non-null, 16 readable doubles per the contract.
    let v = unsafe { std::slice::from_raw_parts(m, 16) };
    if !v.iter().all(|x| x.is_finite()) {
        return Err(Error::invalid(what, "has a non-finite entry").into());
    }
    Se3::from_matrix(&nalgebra::Matrix4::from_row_slice(v))
        .map_err(|e| Error::invalid(what, e.to_string()).into())
}

/// The current result of frame `frame_id` (or of the latest frame for `OGS_LATEST_FRAME`):
/// mapping and initialisation may have revised it since it was pushed. An unknown id fails
/// with `OGS_STATUS_INVALID_INPUT`; no frame yet with `OGS_STATUS_INVALID_STATE`.
///
/// Threading: one call per instance at a time.
///
/// # Safety
/// `slam` NULL or live; `out` NULL or writable.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ogs_get_pose(
    slam: *mut OgsSlam,
    frame_id: u64,
    out: *mut OgsFrameResult,
) -> OgsStatus {
    guard("ogs_get_pose", || {
        if out.is_null() {
            return Err(FfiError::Null("out"));
        }
        // SAFETY: per the contract.
        let r = unsafe {
            with_slam(slam, |s| {
                let r = if frame_id == OGS_LATEST_FRAME {
                    s.latest()
                        .ok_or_else(|| Error::InvalidState("no frame has been pushed".into()))?
                } else if s.trajectory().is_empty() {
                    return Err(Error::InvalidState(format!(
                        "no frame has been pushed (frame_id {frame_id})"
                    ))
                    .into());
                } else {
                    s.pose(frame_id).ok_or_else(|| {
                        Error::invalid(
                            "frame_id",
                            format!("{frame_id} is unknown ({} frames)", s.trajectory().len()),
                        )
                    })?
                };
                Ok(r)
            })
        }?;
        // SAFETY: non-null and writable per the contract.
        unsafe { out.write(OgsFrameResult::from(&r)) };
        Ok(())
    })
}

/// Copies every frame's current result, in push order, into `out[0 .. capacity)` and sets
/// `*count` to the number of frames. When `capacity < *count` nothing is copied and the call
/// fails with `OGS_STATUS_BUFFER_TOO_SMALL` (`*count` still says how many are needed); `out` may
/// be NULL when `capacity` is 0 (a size query).
///
/// Threading: one call per instance at a time.
///
/// # Safety
/// `slam` NULL or live; `out` NULL or `capacity` writable elements; `count` NULL or writable.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ogs_get_trajectory(
    slam: *mut OgsSlam,
    out: *mut OgsFrameResult,
    capacity: usize,
    count: *mut usize,
) -> OgsStatus {
    guard("ogs_get_trajectory", || {
        if count.is_null() {
            return Err(FfiError::Null("count"));
        }
        if out.is_null() && capacity > 0 {
            return Err(FfiError::Null("out"));
        }
        let copy = |s: &mut crate::system::Slam| -> FfiResult {
            let traj = s.trajectory();
            // SAFETY: `count` is non-null and writable per the contract.
            unsafe { count.write(traj.len()) };
            if capacity < traj.len() {
                return Err(FfiError::TooSmall {
                    what: "out",
                    needed: traj.len(),
                    got: capacity,
                });
            }
            for (i, r) in traj.iter().enumerate() {
                // SAFETY: i < traj.len() <= capacity writable elements at `out` (non-null
                // whenever traj is non-empty, as capacity > 0 then).
                unsafe { out.add(i).write(OgsFrameResult::from(r)) };
            }
            Ok(())
        };
        // SAFETY: per the contract.
        unsafe { with_slam(slam, copy) }
    })
}

/// Places the tracker at `t_wc` (16 doubles, row-major 4x4) in a loaded map, typically in
/// localisation-only mode: the first frame after `ogs_load_session` starts from this pose
/// instead of the last saved one. `OGS_STATUS_INVALID_STATE` on an instance without a loaded
/// map or once a frame was pushed after loading.
///
/// Threading: one call per instance at a time.
///
/// # Safety
/// `slam` NULL or live; `t_wc` NULL or 16 readable doubles.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ogs_set_initial_pose(slam: *mut OgsSlam, t_wc: *const f64) -> OgsStatus {
    guard("ogs_set_initial_pose", || {
        // SAFETY: per the contract.
        let pose = unsafe { read_pose(t_wc, "t_wc") }?;
        // SAFETY: per the contract.
        unsafe { with_slam(slam, |s| Ok(s.set_initial_pose(&pose)?)) }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Timestamp;
    use crate::geometry::So3;

    #[test]
    fn c_states_mirror_the_library_codes() {
        for (s, c) in [
            (FrameState::Initializing, OgsFrameState::Initializing),
            (FrameState::Ok, OgsFrameState::Ok),
            (FrameState::Weak, OgsFrameState::Weak),
            (FrameState::Lost, OgsFrameState::Lost),
            (FrameState::External, OgsFrameState::External),
        ] {
            assert_eq!(state_code(s), c as u32, "{s:?}");
        }
    }

    #[test]
    fn results_carry_a_row_major_matrix_and_the_matching_quaternion() {
        let angle = 0.3f64;
        let rotation = So3::exp(&nalgebra::Vector3::new(0.0, 0.0, angle));
        let r = FrameResult {
            frame_id: 4,
            timestamp: Timestamp::from_nanos(-5),
            t_wc: Se3::new(rotation, nalgebra::Vector3::new(1.0, 2.0, 3.0)),
            state: FrameState::Weak,
            is_keyframe: true,
            metric: false,
        };
        let c = OgsFrameResult::from(&r);
        // Rotation about z by `angle`: row 0 is (cos, -sin, 0, tx) in row-major order.
        let (s, co) = angle.sin_cos();
        let expected_row0 = [co, -s, 0.0, 1.0];
        for (a, b) in c.t_wc[..4].iter().zip(expected_row0) {
            assert!((a - b).abs() < 1e-12, "{:?}", c.t_wc);
        }
        assert_eq!(&c.t_wc[12..], &[0.0, 0.0, 0.0, 1.0]);
        assert_eq!(c.translation_wc, [1.0, 2.0, 3.0]);
        let q = c.rotation_wc;
        assert!((q.qw - (angle / 2.0).cos()).abs() < 1e-12);
        assert!((q.qz - (angle / 2.0).sin()).abs() < 1e-12);
        assert!(q.qx.abs() < 1e-12 && q.qy.abs() < 1e-12);
        assert_eq!(
            (c.frame_id, c.timestamp_ns, c.state, c.is_keyframe),
            (4, -5, 2, 1)
        );
        // SAFETY: 16 readable doubles.
        let back = unsafe { read_pose(c.t_wc.as_ptr(), "t") }.unwrap();
        assert!((back.matrix() - r.t_wc.matrix()).norm() < 1e-12);
        let mut bad = c.t_wc;
        bad[0] = 2.0;
        // SAFETY: 16 readable doubles.
        assert!(unsafe { read_pose(bad.as_ptr(), "t") }.is_err());
        bad[0] = f64::NAN;
        // SAFETY: 16 readable doubles.
        assert!(unsafe { read_pose(bad.as_ptr(), "t") }.is_err());
    }
}
