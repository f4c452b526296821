//! The wire types of the daemon's services, shared with C and C++ through `include/opengs_ipc.h`.
//!
//! Every type is `#[repr(C)]`, has only fixed-size fields with explicit padding (so the layout is
//! the same in every language and no byte of a message is uninitialised), and carries an explicit
//! iceoryx2 type name: iceoryx2 compares type names and layouts when a port opens a service, so a
//! C++ publisher must declare the same name, e.g.
//! `static constexpr const char* IOX2_TYPE_NAME = "opengs::ipc::FrameHeader";` inside its
//! `FrameHeader` struct. The names are the `*_TYPE_NAME` constants below.

use iceoryx2::prelude::ZeroCopySend;

use crate::error::{Error, Result};
use crate::imgproc::{ImageView, PixelFormat};
use crate::system::FrameResult;

/// iceoryx2 type name of [`FrameHeader`] (C++: `IOX2_TYPE_NAME`).
#[allow(dead_code, reason = "only the unit tests use it")]
pub const FRAME_HEADER_TYPE_NAME: &str = "opengs::ipc::FrameHeader";
/// iceoryx2 type name of [`PoseMessage`].
#[allow(dead_code, reason = "only the unit tests use it")]
pub const POSE_MESSAGE_TYPE_NAME: &str = "opengs::ipc::PoseMessage";
/// iceoryx2 type name of [`ControlRequest`].
#[allow(dead_code, reason = "only the unit tests use it")]
pub const CONTROL_REQUEST_TYPE_NAME: &str = "opengs::ipc::ControlRequest";
/// iceoryx2 type name of [`ControlResponse`].
#[allow(dead_code, reason = "only the unit tests use it")]
pub const CONTROL_RESPONSE_TYPE_NAME: &str = "opengs::ipc::ControlResponse";

/// Pixel format code of 8-bit grey (`FrameHeader::pixel_format`). 0 is never valid, so a zeroed
/// header is refused.
pub const PIXEL_FORMAT_GRAY8: u32 = 1;
/// Pixel format code of packed R G B bytes.
pub const PIXEL_FORMAT_RGB8: u32 = 2;
/// Pixel format code of packed B G R bytes.
pub const PIXEL_FORMAT_BGR8: u32 = 3;
/// Pixel format code of packed R G B A bytes.
pub const PIXEL_FORMAT_RGBA8: u32 = 4;

/// Bytes of the path / message text fields of the control messages.
pub const CONTROL_TEXT_CAPACITY: usize = 256;

/// The stable code of a pixel format on the wire.
pub fn pixel_format_code(format: PixelFormat) -> u32 {
    match format {
        PixelFormat::Gray8 => PIXEL_FORMAT_GRAY8,
        PixelFormat::Rgb8 => PIXEL_FORMAT_RGB8,
        PixelFormat::Bgr8 => PIXEL_FORMAT_BGR8,
        PixelFormat::Rgba8 => PIXEL_FORMAT_RGBA8,
    }
}

/// The pixel format of a wire code, `None` for an unknown code.
pub fn pixel_format_from_code(code: u32) -> Option<PixelFormat> {
    match code {
        PIXEL_FORMAT_GRAY8 => Some(PixelFormat::Gray8),
        PIXEL_FORMAT_RGB8 => Some(PixelFormat::Rgb8),
        PIXEL_FORMAT_BGR8 => Some(PixelFormat::Bgr8),
        PIXEL_FORMAT_RGBA8 => Some(PixelFormat::Rgba8),
        _ => None,
    }
}

/// The iceoryx2 user header in front of every frame; the payload is the pixel bytes (`[u8]`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("opengs::ipc::FrameHeader")]
pub struct FrameHeader {
    /// Per-publisher frame counter: 0 for the first frame, +1 per frame. A gap counts dropped
    /// frames; a value not above the previous one means a new publisher.
    pub sequence: u64,
    /// Capture time on the camera's clock, nanoseconds.
    pub capture_timestamp_ns: i64,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Bytes from one row's start to the next's (`>= width * bytes per pixel`).
    pub stride_bytes: u32,
    /// One of the `PIXEL_FORMAT_*` codes.
    pub pixel_format: u32,
    /// The driver's camera id (informational; the service name selects the camera).
    pub camera_id: u32,
    /// Explicit padding to 8-byte alignment; publishers write 0.
    pub reserved: u32,
}

/// Why a frame was refused before it reached SLAM.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum HeaderRejection {
    /// Width, height or payload length is 0.
    ZeroSize,
    /// The pixel format code is not one of the `PIXEL_FORMAT_*` codes.
    UnknownFormat,
    /// Stride or payload length does not match `width x height x bytes per pixel`.
    SizeMismatch,
}

impl HeaderRejection {
    /// Lower-case name for logs.
    pub fn name(self) -> &'static str {
        match self {
            HeaderRejection::ZeroSize => "zero_size",
            HeaderRejection::UnknownFormat => "unknown_format",
            HeaderRejection::SizeMismatch => "size_mismatch",
        }
    }
}

impl FrameHeader {
    /// A header for a packed image of `format`.
    pub fn packed(
        sequence: u64,
        capture_timestamp_ns: i64,
        width: u32,
        height: u32,
        format: PixelFormat,
        camera_id: u32,
    ) -> Self {
        Self {
            sequence,
            capture_timestamp_ns,
            width,
            height,
            stride_bytes: width.saturating_mul(format.bytes_per_pixel() as u32),
            pixel_format: pixel_format_code(format),
            camera_id,
            reserved: 0,
        }
    }

    /// Checks the header against the payload length it arrived with and returns the pixel format.
    ///
    /// The payload must hold exactly `height` rows of `stride` bytes, or `height - 1` of them plus
    /// one unpadded last row (drivers hand out both); the stride must hold one row.
    pub fn validate(
        &self,
        payload_len: usize,
    ) -> std::result::Result<PixelFormat, HeaderRejection> {
        if self.width == 0 || self.height == 0 || payload_len == 0 {
            return Err(HeaderRejection::ZeroSize);
        }
        let format =
            pixel_format_from_code(self.pixel_format).ok_or(HeaderRejection::UnknownFormat)?;
        let row = u64::from(self.width) * format.bytes_per_pixel() as u64;
        let stride = u64::from(self.stride_bytes);
        if stride < row {
            return Err(HeaderRejection::SizeMismatch);
        }
        let full = stride * u64::from(self.height);
        let last_unpadded = stride * u64::from(self.height - 1) + row;
        let len = payload_len as u64;
        if len != full && len != last_unpadded {
            return Err(HeaderRejection::SizeMismatch);
        }
        Ok(format)
    }

    /// A view of `payload` as described by this header (validated first).
    pub fn view<'a>(&self, payload: &'a [u8]) -> Result<ImageView<'a>> {
        let format = self.validate(payload.len()).map_err(|r| {
            Error::invalid(
                "frame header",
                format!(
                    "{} (sequence {}, {}x{}, stride {}, format code {}, payload {} bytes)",
                    r.name(),
                    self.sequence,
                    self.width,
                    self.height,
                    self.stride_bytes,
                    self.pixel_format,
                    payload.len()
                ),
            )
        })?;
        Ok(ImageView {
            width: self.width,
            height: self.height,
            stride_bytes: self.stride_bytes as usize,
            format,
            data: payload,
        })
    }
}

/// One pose the daemon publishes per processed frame: `T_wc` (world from camera, map units).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("opengs::ipc::PoseMessage")]
pub struct PoseMessage {
    /// The frame's [`FrameHeader::sequence`].
    pub sequence: u64,
    /// The frame's capture timestamp, nanoseconds.
    pub capture_timestamp_ns: i64,
    /// Camera position in the world, x.
    pub tx: f64,
    /// Camera position, y.
    pub ty: f64,
    /// Camera position, z.
    pub tz: f64,
    /// Rotation world-from-camera, Hamilton quaternion, w.
    pub qw: f64,
    /// Quaternion x.
    pub qx: f64,
    /// Quaternion y.
    pub qy: f64,
    /// Quaternion z.
    pub qz: f64,
    /// `FrameState::code()`: 0 initializing, 1 ok, 2 weak, 3 lost, 4 external.
    pub tracking_state: u32,
    /// 1 when the frame became a keyframe, else 0.
    pub is_keyframe: u32,
    /// Gaussians in the map after this frame.
    pub map_gaussians: u64,
    /// The SLAM instance's frame id (0, 1, ... over the daemon's life, across publishers).
    pub frame_id: u64,
}

impl PoseMessage {
    /// The message for `result` of the frame with `sequence`.
    pub fn from_result(sequence: u64, result: &FrameResult, map_gaussians: usize) -> Self {
        let q = result.t_wc.rotation.quaternion_wxyz();
        let t = result.t_wc.translation;
        Self {
            sequence,
            capture_timestamp_ns: result.timestamp.nanos(),
            tx: t.x,
            ty: t.y,
            tz: t.z,
            qw: q[0],
            qx: q[1],
            qy: q[2],
            qz: q[3],
            tracking_state: result.state.code(),
            is_keyframe: u32::from(result.is_keyframe),
            map_gaussians: map_gaussians as u64,
            frame_id: result.frame_id,
        }
    }
}

/// Control commands (`ControlRequest::command`; stable: append only).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ControlCommand {
    /// Counters only.
    Stats,
    /// Write the map as a 3DGS PLY to the request's path.
    ExportMap,
    /// Save the session (map, keyframes, trajectory) to the request's directory.
    SaveSession,
    /// Render the map to a PNG at the request's path (pose from the request or the latest).
    RenderView,
    /// Stop the daemon cleanly (with the final session save when configured).
    Shutdown,
}

impl ControlCommand {
    /// The wire code.
    pub fn code(self) -> u32 {
        match self {
            ControlCommand::Stats => 1,
            ControlCommand::ExportMap => 2,
            ControlCommand::SaveSession => 3,
            ControlCommand::RenderView => 4,
            ControlCommand::Shutdown => 5,
        }
    }

    /// The command of a wire code.
    pub fn from_code(code: u32) -> Option<Self> {
        Some(match code {
            1 => ControlCommand::Stats,
            2 => ControlCommand::ExportMap,
            3 => ControlCommand::SaveSession,
            4 => ControlCommand::RenderView,
            5 => ControlCommand::Shutdown,
            _ => return None,
        })
    }

    /// Lower-case name for logs and the command line.
    pub fn name(self) -> &'static str {
        match self {
            ControlCommand::Stats => "stats",
            ControlCommand::ExportMap => "export-map",
            ControlCommand::SaveSession => "save-session",
            ControlCommand::RenderView => "render-view",
            ControlCommand::Shutdown => "shutdown",
        }
    }
}

/// A request on the control service.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("opengs::ipc::ControlRequest")]
pub struct ControlRequest {
    /// A [`ControlCommand`] code.
    pub command: u32,
    /// Bytes used in `path` (UTF-8, no terminator needed).
    pub path_len: u32,
    /// Output file or directory of export-map, save-session and render-view.
    pub path: [u8; CONTROL_TEXT_CAPACITY],
    /// Render-view: 1 to render from the pose below, 0 from the latest frame's pose.
    pub use_pose: u32,
    /// Render-view: output width (0 = the camera's).
    pub width: u32,
    /// Render-view: output height (0 = the camera's).
    pub height: u32,
    /// Explicit padding; write 0.
    pub reserved: u32,
    /// Render-view pose `T_wc`: translation x, y, z then quaternion w, x, y, z.
    pub t_wc: [f64; 7],
}

impl ControlRequest {
    /// A request for `command` with `path` (empty for stats and shutdown).
    pub fn new(command: ControlCommand, path: &str) -> Result<Self> {
        let bytes = path.as_bytes();
        if bytes.len() > CONTROL_TEXT_CAPACITY {
            return Err(Error::invalid(
                "control request path",
                format!(
                    "{} bytes is longer than {CONTROL_TEXT_CAPACITY}",
                    bytes.len()
                ),
            ));
        }
        let mut buf = [0u8; CONTROL_TEXT_CAPACITY];
        buf[..bytes.len()].copy_from_slice(bytes);
        Ok(Self {
            command: command.code(),
            path_len: bytes.len() as u32,
            path: buf,
            use_pose: 0,
            width: 0,
            height: 0,
            reserved: 0,
            t_wc: [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
        })
    }

    /// The path text, or an error when the length is out of range or it is not UTF-8.
    pub fn path(&self) -> Result<&str> {
        let n = self.path_len as usize;
        let bytes = self.path.get(..n).ok_or_else(|| {
            Error::invalid(
                "control request path_len",
                format!("{n} is over {CONTROL_TEXT_CAPACITY}"),
            )
        })?;
        std::str::from_utf8(bytes)
            .map_err(|e| Error::invalid("control request path", format!("not UTF-8: {e}")))
    }
}

/// Counters of a running daemon (inside every [`ControlResponse`]).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("opengs::ipc::DaemonStats")]
pub struct DaemonStats {
    /// Frames taken from the frame service (valid or not).
    pub frames_received: u64,
    /// Frames handed to SLAM and answered with a pose.
    pub frames_processed: u64,
    /// Frames a publisher sent that SLAM never processed: sequence gaps (overwritten in the
    /// one-deep subscriber buffer while SLAM was busy, or lost while no daemon ran) and valid
    /// frames received but replaced by a newer one in the daemon's latest-frame hand-off.
    pub frames_dropped: u64,
    /// Frames refused for a malformed header (sum of the three counters below).
    pub frames_rejected_header: u64,
    /// ... of them for zero width, height or payload.
    pub rejected_zero_size: u64,
    /// ... for an unknown pixel format.
    pub rejected_unknown_format: u64,
    /// ... for a stride or payload length not matching the size and format.
    pub rejected_size_mismatch: u64,
    /// Frames SLAM refused (wrong size for the camera, timestamps not increasing, no content).
    pub frames_rejected_slam: u64,
    /// Publishers seen (a sequence number not above the previous one starts a new one).
    pub publishers_seen: u64,
    /// Between the last two publishers: capture-time gap, nanoseconds (0 before a restart).
    pub last_gap_ns: i64,
    /// Between the last two publishers: frames missed, estimated from the gap and the frame
    /// interval the previous publisher kept (0 before a restart).
    pub last_gap_frames: u64,
    /// The last received sequence number.
    pub last_sequence: u64,
    /// Poses published.
    pub poses_published: u64,
    /// Keyframes in the map.
    pub keyframes: u64,
    /// Gaussians in the map.
    pub map_gaussians: u64,
    /// Bytes of the map.
    pub map_bytes: u64,
    /// The last frame's tracking time (front end, prior, refinement, keyframe decision),
    /// microseconds.
    pub last_tracking_us: u64,
    /// The frame whose keyframe the mapper is mapping when `mapper_state` is 2, else 0.
    pub mapper_frame_id: u64,
    /// The mapper's state: 0 not started, 1 idle, 2 mapping, 3 the last keyframe failed
    /// (`opengs_slam::system::MapperActivity::code`).
    pub mapper_state: u32,
    /// Explicit padding; 0.
    pub reserved: u32,
}

/// The daemon's answer to one [`ControlRequest`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("opengs::ipc::ControlResponse")]
pub struct ControlResponse {
    /// The request's command code.
    pub command: u32,
    /// 0 on success, else `opengs_slam::Error::status_code()` (negative).
    pub status: i32,
    /// The counters after the command.
    pub stats: DaemonStats,
    /// Bytes used in `message`.
    pub message_len: u32,
    /// Explicit padding; 0.
    pub reserved: u32,
    /// A human-readable result or error (UTF-8, truncated at a character boundary).
    pub message: [u8; CONTROL_TEXT_CAPACITY],
}

impl ControlResponse {
    /// A response with `status` and `message` (truncated to the capacity).
    pub fn new(command: u32, status: i32, stats: DaemonStats, message: &str) -> Self {
        let mut end = message.len().min(CONTROL_TEXT_CAPACITY);
        while !message.is_char_boundary(end) {
            end -= 1;
        }
        let mut buf = [0u8; CONTROL_TEXT_CAPACITY];
        buf[..end].copy_from_slice(&message.as_bytes()[..end]);
        Self {
            command,
            status,
            stats,
            message_len: end as u32,
            reserved: 0,
            message: buf,
        }
    }

    /// The message text (lossy for bytes a foreign writer got wrong).
    pub fn message(&self) -> String {
        let n = (self.message_len as usize).min(CONTROL_TEXT_CAPACITY);
        String::from_utf8_lossy(&self.message[..n]).into_owned()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::mem::{align_of, offset_of, size_of};

    /// The same numbers are asserted in C by tests/c/ipc_layout.c against include/opengs_ipc.h.
    #[test]
    fn wire_layouts_are_fixed() {
        assert_eq!(size_of::<FrameHeader>(), 40);
        assert_eq!(align_of::<FrameHeader>(), 8);
        assert_eq!(offset_of!(FrameHeader, sequence), 0);
        assert_eq!(offset_of!(FrameHeader, capture_timestamp_ns), 8);
        assert_eq!(offset_of!(FrameHeader, width), 16);
        assert_eq!(offset_of!(FrameHeader, height), 20);
        assert_eq!(offset_of!(FrameHeader, stride_bytes), 24);
        assert_eq!(offset_of!(FrameHeader, pixel_format), 28);
        assert_eq!(offset_of!(FrameHeader, camera_id), 32);

        assert_eq!(size_of::<PoseMessage>(), 96);
        assert_eq!(offset_of!(PoseMessage, tx), 16);
        assert_eq!(offset_of!(PoseMessage, qw), 40);
        assert_eq!(offset_of!(PoseMessage, qz), 64);
        assert_eq!(offset_of!(PoseMessage, tracking_state), 72);
        assert_eq!(offset_of!(PoseMessage, is_keyframe), 76);
        assert_eq!(offset_of!(PoseMessage, map_gaussians), 80);
        assert_eq!(offset_of!(PoseMessage, frame_id), 88);

        assert_eq!(size_of::<ControlRequest>(), 336);
        assert_eq!(offset_of!(ControlRequest, path), 8);
        assert_eq!(offset_of!(ControlRequest, use_pose), 264);
        assert_eq!(offset_of!(ControlRequest, t_wc), 280);

        assert_eq!(size_of::<DaemonStats>(), 152);
        assert_eq!(offset_of!(DaemonStats, last_tracking_us), 128);
        assert_eq!(offset_of!(DaemonStats, mapper_state), 144);
        assert_eq!(size_of::<ControlResponse>(), 424);
        assert_eq!(offset_of!(ControlResponse, stats), 8);
        assert_eq!(offset_of!(ControlResponse, message_len), 160);
        assert_eq!(offset_of!(ControlResponse, message), 168);
    }

    #[test]
    fn type_names_are_explicit() {
        // `type_name` is unsafe only for implementors (they promise a unique name); reading it
        // has no precondition.
        assert_eq!(unsafe { FrameHeader::type_name() }, FRAME_HEADER_TYPE_NAME);
        assert_eq!(unsafe { PoseMessage::type_name() }, POSE_MESSAGE_TYPE_NAME);
        assert_eq!(
            unsafe { ControlRequest::type_name() },
            CONTROL_REQUEST_TYPE_NAME
        );
        assert_eq!(
            unsafe { ControlResponse::type_name() },
            CONTROL_RESPONSE_TYPE_NAME
        );
    }

    /// The committed C header carries the same type names (its structs are checked by the C test).
    #[test]
    fn c_header_declares_the_type_names() {
        let header = include_str!("../../include/opengs_ipc.h");
        for (macro_name, value) in [
            ("FRAME_HEADER_TYPE_NAME", FRAME_HEADER_TYPE_NAME),
            ("POSE_MESSAGE_TYPE_NAME", POSE_MESSAGE_TYPE_NAME),
            ("CONTROL_REQUEST_TYPE_NAME", CONTROL_REQUEST_TYPE_NAME),
            ("CONTROL_RESPONSE_TYPE_NAME", CONTROL_RESPONSE_TYPE_NAME),
        ] {
            let line = format!("#define {macro_name} \"{value}\"");
            assert!(
                header.contains(&line),
                "{line} missing from include/opengs_ipc.h"
            );
        }
        for name in [
            "FrameHeader",
            "PoseMessage",
            "ControlRequest",
            "ControlResponse",
            "DaemonStats",
        ] {
            assert!(header.contains(&format!("}} {name};")), "{name} missing");
        }
    }

    #[test]
    fn header_validation_accepts_both_buffer_layouts_and_rejects_the_rest() {
        let h = FrameHeader::packed(0, 0, 4, 3, PixelFormat::Rgb8, 0);
        assert_eq!(h.validate(36), Ok(PixelFormat::Rgb8));
        let padded = FrameHeader {
            stride_bytes: 16,
            ..h
        };
        assert_eq!(padded.validate(48), Ok(PixelFormat::Rgb8));
        assert_eq!(padded.validate(16 * 2 + 12), Ok(PixelFormat::Rgb8));
        assert_eq!(padded.validate(47), Err(HeaderRejection::SizeMismatch));
        assert_eq!(h.validate(35), Err(HeaderRejection::SizeMismatch));
        assert_eq!(h.validate(37), Err(HeaderRejection::SizeMismatch));
        assert_eq!(h.validate(0), Err(HeaderRejection::ZeroSize));
        let short_stride = FrameHeader {
            stride_bytes: 11,
            ..h
        };
        assert_eq!(
            short_stride.validate(33),
            Err(HeaderRejection::SizeMismatch)
        );
        assert_eq!(
            FrameHeader { width: 0, ..h }.validate(36),
            Err(HeaderRejection::ZeroSize)
        );
        assert_eq!(
            FrameHeader { height: 0, ..h }.validate(36),
            Err(HeaderRejection::ZeroSize)
        );
        for code in [0, 5, u32::MAX] {
            assert_eq!(
                FrameHeader {
                    pixel_format: code,
                    ..h
                }
                .validate(36),
                Err(HeaderRejection::UnknownFormat)
            );
        }
        // A huge claimed size cannot overflow the check.
        let huge = FrameHeader {
            width: u32::MAX,
            height: u32::MAX,
            stride_bytes: u32::MAX,
            ..h
        };
        assert_eq!(huge.validate(36), Err(HeaderRejection::SizeMismatch));
        let gray = FrameHeader::packed(0, 0, 4, 3, PixelFormat::Gray8, 0);
        let view = gray.view(&[7u8; 12]).unwrap();
        assert_eq!((view.width, view.height, view.stride_bytes), (4, 3, 4));
        assert!(gray.view(&[7u8; 13]).is_err());
    }

    #[test]
    fn format_codes_round_trip() {
        for f in [
            PixelFormat::Gray8,
            PixelFormat::Rgb8,
            PixelFormat::Bgr8,
            PixelFormat::Rgba8,
        ] {
            assert_eq!(pixel_format_from_code(pixel_format_code(f)), Some(f));
        }
        for c in [
            ControlCommand::Stats,
            ControlCommand::ExportMap,
            ControlCommand::SaveSession,
            ControlCommand::RenderView,
            ControlCommand::Shutdown,
        ] {
            assert_eq!(ControlCommand::from_code(c.code()), Some(c));
        }
        assert_eq!(ControlCommand::from_code(0), None);
    }

    #[test]
    fn control_text_fields_are_bounded() {
        let r = ControlRequest::new(ControlCommand::ExportMap, "/tmp/map.ply").unwrap();
        assert_eq!(r.path().unwrap(), "/tmp/map.ply");
        assert!(ControlRequest::new(ControlCommand::ExportMap, &"x".repeat(257)).is_err());
        let bad = ControlRequest { path_len: 300, ..r };
        assert!(bad.path().is_err());
        // Truncation keeps whole characters.
        let long = "é".repeat(200);
        let resp = ControlResponse::new(1, 0, DaemonStats::default(), &long);
        assert_eq!(resp.message_len, 256);
        assert_eq!(resp.message(), "é".repeat(128));
    }

    #[test]
    fn pose_message_carries_t_wc() {
        use crate::Timestamp;
        use crate::geometry::{Se3, So3};
        use crate::system::FrameState;
        use nalgebra::Vector3;
        let r = So3::exp(&Vector3::new(0.1, -0.2, 0.3));
        let result = FrameResult {
            frame_id: 4,
            timestamp: Timestamp::from_nanos(123),
            t_wc: Se3::new(r, Vector3::new(1.0, 2.0, 3.0)),
            state: FrameState::Ok,
            is_keyframe: true,
            metric: false,
        };
        let m = PoseMessage::from_result(9, &result, 77);
        let q = r.quaternion_wxyz();
        assert_eq!((m.qw, m.qx, m.qy, m.qz), (q[0], q[1], q[2], q[3]));
        assert_eq!((m.tx, m.ty, m.tz), (1.0, 2.0, 3.0));
        assert_eq!((m.sequence, m.frame_id, m.map_gaussians), (9, 4, 77));
        assert_eq!((m.tracking_state, m.is_keyframe), (1, 1));
        assert_eq!(m.capture_timestamp_ns, 123);
    }
}
