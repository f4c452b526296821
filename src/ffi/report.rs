//! `ogs_poll_status`: the instance's counters, latencies and the mapper's state, in a versioned
//! struct the caller owns.
//!
//! Versioning: fields are appended. A caller compiled against an older header passes its smaller
//! `struct_size` (at least [`OGS_SLAM_STATUS_V1_SIZE`], the first version's) and gets exactly
//! that many bytes written; a newer header's larger struct gets the bytes this library does not
//! know zeroed.

use super::config::check_struct_size;
use super::status::{FfiError, OgsStatus, guard};
use super::{OgsSlam, with_instance};
use crate::system::MapperActivity;

/// Bytes of `OgsSlamStatus.mapper_error` (NUL included).
pub const OGS_MAPPER_ERROR_LEN: usize = 256;

/// `sizeof(OgsSlamStatus)` of the first version (up to `budget_exhausted_frames`): the
/// smallest `struct_size` `ogs_poll_status` accepts.
pub const OGS_SLAM_STATUS_V1_SIZE: u32 = 360;

/// What the mapper is doing (`OgsSlamStatus.mapper_state`).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OgsMapperState {
    /// No map yet.
    NotStarted = 0,
    /// Waiting for a keyframe.
    Idle = 1,
    /// Mapping the keyframe of frame `OgsSlamStatus.mapper_frame_id` (asynchronous mode).
    Mapping = 2,
    /// The last keyframe failed to map (`mapper_error`); the map is unchanged.
    Failed = 3,
}

/// What `ogs_poll_status` reports. Set `struct_size = sizeof(OgsSlamStatus)` before the call.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct OgsSlamStatus {
    /// `sizeof(OgsSlamStatus)` as the caller compiled it.
    pub struct_size: u32,
    /// 1 once the map has been initialised.
    pub initialized: u32,
    /// Frames pushed and accepted.
    pub frames: u64,
    /// Frames refused (bad input); the state is unchanged after each.
    pub rejected_frames: u64,
    /// Keyframes made.
    pub keyframes: u32,
    /// Keyframes the mapper has finished.
    pub keyframes_mapped: u32,
    /// Gaussians in the latest map snapshot.
    pub gaussians: u64,
    /// Bytes of the latest map snapshot, optimiser state included.
    pub map_bytes: u64,
    /// 1 while the mapper works on a keyframe (asynchronous mode).
    pub mapper_busy: u32,
    /// 1 when map units are metres.
    pub metric: u32,
    /// Latest frame preparation time (conversion, undistortion, pyramid), ms.
    pub prepare_ms: f64,
    /// Latest front-end (pointmap) time, ms.
    pub frontend_ms: f64,
    /// Latest pose-prior time, ms.
    pub prior_ms: f64,
    /// Latest photometric refinement time, ms.
    pub refine_ms: f64,
    /// Latest keyframe's mapping time, ms.
    pub mapping_ms: f64,
    /// The last error the mapping thread reported ("" if none; it keeps running), NUL-terminated,
    /// truncated to fit.
    pub mapper_error: [u8; OGS_MAPPER_ERROR_LEN],
    /// Frames whose photometric refinement the per-frame time budget stopped.
    pub budget_exhausted_frames: u64,
    /// The last frame's tracking time (front end, prior, refinement, keyframe decision), ms.
    /// Appended after the first version.
    pub tracking_ms: f64,
    /// The frame whose keyframe the mapper is mapping when `mapper_state` is
    /// `OGS_MAPPER_STATE_MAPPING`, else 0.
    pub mapper_frame_id: u64,
    /// An `OgsMapperState` value.
    pub mapper_state: u32,
    /// Zero (keeps the struct free of padding).
    pub reserved: u32,
    /// Metres per map unit by the newest accepted road planes (about 1 once `metric`); 0 when
    /// `camera_height_m` is off or no plane was accepted yet. Appended after the second version.
    pub metric_scale: f64,
    /// Its robust relative spread; 0 with fewer than two planes.
    pub metric_scale_spread: f64,
    /// Keyframes whose road plane was accepted.
    pub road_planes_accepted: u64,
    /// Keyframes whose road plane was refused (a hidden road, a wall, a crest: the scale holds).
    pub road_planes_refused: u64,
    /// Gauge changes applied to the map (the first metric fix included).
    pub metric_scale_changes: u64,
}

/// Fills `*out` with the instance's status. Cheap; never waits for the mapper.
///
/// Threading: one call per instance at a time (not concurrently with `ogs_push_frame` on the
/// same instance).
///
/// # Safety
/// `slam` NULL or live; `out` NULL or writable for `out->struct_size` bytes.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ogs_poll_status(slam: *mut OgsSlam, out: *mut OgsSlamStatus) -> OgsStatus {
    guard("ogs_poll_status", || {
        if out.is_null() {
            return Err(FfiError::Null("out"));
        }
        let known = std::mem::size_of::<OgsSlamStatus>();
        // SAFETY: non-null; struct_size is the first field of every version.
        let size = unsafe { std::ptr::addr_of!((*out).struct_size).read_unaligned() };
        let size = check_struct_size("OgsSlamStatus", size, OGS_SLAM_STATUS_V1_SIZE as usize)?;
        // SAFETY: per the contract.
        let (s, refused_here) =
            unsafe { with_instance(slam, |h| Ok((h.slam.status(), h.frames_refused_here))) }?;
        let mut mapper_error = [0u8; OGS_MAPPER_ERROR_LEN];
        if let Some(e) = &s.mapper_error {
            // Truncate on a character boundary so the C string stays valid UTF-8.
            let mut n = e.len().min(OGS_MAPPER_ERROR_LEN - 1);
            while !e.is_char_boundary(n) {
                n -= 1;
            }
            mapper_error[..n].copy_from_slice(&e.as_bytes()[..n]);
        }
        let t = s.timings;
        let m = s.metric_scale.as_ref();
        let value = OgsSlamStatus {
            struct_size: size as u32,
            initialized: u32::from(s.initialized),
            frames: s.frames,
            rejected_frames: s.rejected_frames + refused_here,
            keyframes: s.keyframes,
            keyframes_mapped: s.keyframes_mapped,
            gaussians: s.gaussians as u64,
            map_bytes: s.map_bytes,
            mapper_busy: u32::from(s.mapper_busy),
            metric: u32::from(s.metric),
            prepare_ms: t.prepare_ms,
            frontend_ms: t.frontend_ms,
            prior_ms: t.prior_ms,
            refine_ms: t.refine_ms,
            mapping_ms: t.mapping_ms,
            mapper_error,
            budget_exhausted_frames: s.budget_exhausted_frames,
            tracking_ms: s.tracking_ms,
            mapper_frame_id: s.mapper.frame_id().unwrap_or(0),
            mapper_state: mapper_state(s.mapper) as u32,
            reserved: 0,
            metric_scale: m.and_then(|m| m.estimate).unwrap_or(0.0),
            metric_scale_spread: m.and_then(|m| m.spread).unwrap_or(0.0),
            road_planes_accepted: m.map_or(0, |m| m.planes_accepted),
            road_planes_refused: m.map_or(0, |m| m.planes_refused),
            metric_scale_changes: m.map_or(0, |m| m.changes),
        };
        // SAFETY: the caller promises `size` writable bytes at `out`: an older header's
        // smaller struct gets its own bytes only, a newer one's tail is zeroed. `value` is
        // plain old data without padding (the layout test checks it), read as bytes.
        unsafe {
            let bytes = std::ptr::addr_of!(value).cast::<u8>();
            std::ptr::copy_nonoverlapping(bytes, out.cast::<u8>(), size.min(known));
            if size > known {
                std::ptr::write_bytes(out.cast::<u8>().add(known), 0, size - known);
            }
        }
        Ok(())
    })
}

/// The C code of the mapper's state.
fn mapper_state(a: MapperActivity) -> OgsMapperState {
    match a {
        MapperActivity::NotStarted => OgsMapperState::NotStarted,
        MapperActivity::Idle => OgsMapperState::Idle,
        MapperActivity::Mapping { .. } => OgsMapperState::Mapping,
        MapperActivity::Failed => OgsMapperState::Failed,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_version_ends_where_the_appended_fields_begin() {
        assert_eq!(
            std::mem::offset_of!(OgsSlamStatus, tracking_ms),
            OGS_SLAM_STATUS_V1_SIZE as usize
        );
        // No padding: every field's bytes are the struct's bytes.
        // Six u32, five u64 and five f64 of the first version, then the appended f64, u64, u32, u32.
        let fields = 4 * 6 + 8 * 5 + 8 * 5 + OGS_MAPPER_ERROR_LEN + 8 + 8 + 4 * 2;
        assert_eq!(std::mem::offset_of!(OgsSlamStatus, metric_scale), fields);
        // Then the metric scale's two f64 and three u64.
        assert_eq!(std::mem::size_of::<OgsSlamStatus>(), fields + 8 * 5);
    }

    #[test]
    fn c_mapper_states_mirror_the_library_codes() {
        for a in [
            MapperActivity::NotStarted,
            MapperActivity::Idle,
            MapperActivity::Mapping { frame_id: 7 },
            MapperActivity::Failed,
        ] {
            assert_eq!(mapper_state(a) as u32, a.code(), "{a:?}");
        }
    }
}
