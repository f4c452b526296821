//! Pushing camera frames: 8-bit grey, RGB, BGR or RGBA rows with a stride, an optional mask,
//! timestamps in nanoseconds; with or without an external vehicle pose.

use crate::Timestamp;
use crate::error::Error;
use crate::imgproc::{ImageView, PixelFormat};

use super::poses::{OgsFrameResult, read_pose};
use super::status::{FfiError, FfiResult, OgsStatus, guard};
use super::{OgsSlam, with_instance, write_opt};

/// Byte layout of one pixel of an `OgsImage`.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OgsPixelFormat {
    /// One byte of grey.
    Gray8 = 0,
    /// Three bytes R G B.
    Rgb8 = 1,
    /// Three bytes B G R (OpenCV's order).
    Bgr8 = 2,
    /// Four bytes R G B A (alpha ignored).
    Rgba8 = 3,
}

/// A borrowed 8-bit image: `height` rows of `width` pixels, `stride_bytes` apart, in a buffer of
/// `data_len` bytes (at least `stride_bytes * (height - 1) + width * bytes_per_pixel`).
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct OgsImage {
    /// The first row's first byte.
    pub data: *const u8,
    /// Bytes readable at `data`.
    pub data_len: usize,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Bytes from one row's start to the next (>= width * bytes per pixel).
    pub stride_bytes: usize,
    /// An `OgsPixelFormat` value.
    pub format: u32,
}

/// A view of the caller's image (format and pointer checked here).
///
/// # Safety
/// `image.data` must be NULL or valid for reads of `image.data_len` bytes for `'a`.
unsafe fn view<'a>(image: &OgsImage, what: &'static str) -> FfiResult<ImageView<'a>> {
    let format = match image.format {
        0 => PixelFormat::Gray8,
        1 => PixelFormat::Rgb8,
        2 => PixelFormat::Bgr8,
        3 => PixelFormat::Rgba8,
        f => {
            return Err(Error::invalid(
                format!("{what}.format"),
                format!("{f} is not an OgsPixelFormat (0..=3)"),
            )
            .into());
        }
    };
    if image.data.is_null() {
        return Err(FfiError::Null(if what == "mask" {
            "mask.data"
        } else {
            "image.data"
        }));
    }
    if image.data_len > isize::MAX as usize {
        return Err(Error::invalid(format!("{what}.data_len"), "exceeds isize::MAX").into());
    }
    // SAFETY: non-null, and the caller promises `data_len` readable bytes for 'a.
    let data = unsafe { std::slice::from_raw_parts(image.data, image.data_len) };
    // Sizes and stride are checked by the library (`ImageView::validate`) before a byte is
    // read, and a refusal there counts as a rejected frame.
    Ok(ImageView {
        width: image.width,
        height: image.height,
        stride_bytes: image.stride_bytes,
        format,
        data,
    })
}

/// The image and optional mask of a push call.
///
/// # Safety
/// `image` and `mask` must each be NULL or point to a valid `OgsImage` whose data is readable.
unsafe fn frame_views<'a>(
    image: *const OgsImage,
    mask: *const OgsImage,
) -> FfiResult<(ImageView<'a>, Option<ImageView<'a>>)> {
    // SAFETY: per this function's contract.
    let image = unsafe { image.as_ref() }.ok_or(FfiError::Null("image"))?;
    // SAFETY: per this function's contract.
    let img = unsafe { view(image, "image") }?;
    // SAFETY: per this function's contract.
    let mask = match unsafe { mask.as_ref() } {
        // SAFETY: per this function's contract.
        Some(m) => Some(unsafe { view(m, "mask") }?),
        None => None,
    };
    Ok((img, mask))
}

/// Tracks one frame taken at `timestamp_ns` (strictly increasing). `mask` (NULL for none) is an
/// `OGS_PIXEL_FORMAT_GRAY8` image of the frame's size; 0 marks pixels to ignore (ego-vehicle
/// hood, dynamic objects). `out` (may be NULL) receives the frame's result.
///
/// A frame of the wrong size or format, a timestamp that does not increase, an all-black or
/// saturated image is refused with an error and leaves the instance unchanged: the next good
/// frame tracks as if the refused one never came. Every refusal, this layer's (a NULL `data`,
/// an unknown format) included, counts in the status's `rejected_frames`.
///
/// A frame whose mask (with its black areas) leaves under 1% of the pixels usable is accepted
/// but not tracked: it comes back `OGS_FRAME_STATE_LOST` at the motion model's prediction, is
/// never a keyframe, and the next frame is tracked from the last one that had pixels.
///
/// Threading: one call per instance at a time; tracking runs in the calling thread.
///
/// # Safety
/// `slam` NULL or live; `image`/`mask` NULL or valid `OgsImage`s whose `data_len` bytes are
/// readable; `out` NULL or writable.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ogs_push_frame(
    slam: *mut OgsSlam,
    image: *const OgsImage,
    timestamp_ns: i64,
    mask: *const OgsImage,
    out: *mut OgsFrameResult,
) -> OgsStatus {
    guard("ogs_push_frame", || {
        let body = |h: &mut OgsSlam| {
            // SAFETY: per the contract.
            let (img, mask) = h.refused_here(unsafe { frame_views(image, mask) })?;
            Ok(h.slam
                .push_frame(&img, Timestamp::from_nanos(timestamp_ns), mask.as_ref())?)
        };
        // SAFETY: per the contract.
        let r = unsafe { with_instance(slam, body) }?;
        // SAFETY: per the contract.
        unsafe { write_opt(out, OgsFrameResult::from(&r)) };
        Ok(())
    })
}

/// Maps a frame at an externally known vehicle pose `t_w_vehicle` (16 doubles, row-major 4x4,
/// e.g. from GNSS/INS) instead of tracking it; the camera pose is `t_w_vehicle * T_vc` with the
/// config's `t_vehicle_camera`. External poses make the map metric. Otherwise as
/// `ogs_push_frame`.
///
/// Threading: one call per instance at a time.
///
/// # Safety
/// As `ogs_push_frame`; `t_w_vehicle` NULL or 16 readable doubles.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ogs_push_frame_with_pose(
    slam: *mut OgsSlam,
    image: *const OgsImage,
    timestamp_ns: i64,
    t_w_vehicle: *const f64,
    mask: *const OgsImage,
    out: *mut OgsFrameResult,
) -> OgsStatus {
    guard("ogs_push_frame_with_pose", || {
        let body = |h: &mut OgsSlam| {
            // SAFETY: per the contract.
            let pose = h.refused_here(unsafe { read_pose(t_w_vehicle, "t_w_vehicle") })?;
            // SAFETY: per the contract.
            let (img, mask) = h.refused_here(unsafe { frame_views(image, mask) })?;
            Ok(h.slam.push_frame_with_pose(
                &img,
                Timestamp::from_nanos(timestamp_ns),
                &pose,
                mask.as_ref(),
            )?)
        };
        // SAFETY: per the contract.
        let r = unsafe { with_instance(slam, body) }?;
        // SAFETY: per the contract.
        unsafe { write_opt(out, OgsFrameResult::from(&r)) };
        Ok(())
    })
}

impl OgsSlam {
    /// `checked`, counting a refusal as a frame refused in this layer.
    fn refused_here<T>(&mut self, checked: FfiResult<T>) -> FfiResult<T> {
        if checked.is_err() {
            self.frames_refused_here += 1;
        }
        checked
    }
}
