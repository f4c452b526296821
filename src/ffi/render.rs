//! Rendering the map into caller buffers: interleaved RGB as u8 or f32, depth, opacity.

use crate::error::Error;
use crate::geometry::Intrinsics;

use super::config::OgsIntrinsics;
use super::poses::read_pose;
use super::status::{FfiError, FfiResult, OgsStatus, guard};
use super::{OgsSlam, with_slam};

/// Caller buffers for `ogs_render_view`, all row-major and tightly packed at the render's size
/// `width x height`. A NULL pointer means "not wanted" (its length is ignored); at least one
/// must be set. Lengths count elements (bytes for u8, floats for f32).
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct OgsRenderBuffers {
    /// Interleaved R G B bytes (`3 * width * height`), linear values in [0, 1] times 255, rounded,
    /// in the same encoding as the pushed frames.
    pub color_rgb8: *mut u8,
    /// Elements at `color_rgb8`.
    pub color_rgb8_len: usize,
    /// Interleaved R G B floats in [0, 1] (`3 * width * height`).
    pub color_rgb_f32: *mut f32,
    /// Elements at `color_rgb_f32`.
    pub color_rgb_f32_len: usize,
    /// Expected depth along the optical axis in map units, 0 where nothing was rendered
    /// (`width * height`).
    pub depth: *mut f32,
    /// Elements at `depth`.
    pub depth_len: usize,
    /// Accumulated opacity in [0, 1] (`width * height`).
    pub opacity: *mut f32,
    /// Elements at `opacity`.
    pub opacity_len: usize,
}

/// Checks that a wanted buffer holds `needed` elements.
fn check_len<T>(ptr: *mut T, len: usize, needed: usize, what: &'static str) -> FfiResult<bool> {
    if ptr.is_null() {
        return Ok(false);
    }
    if len < needed {
        return Err(FfiError::TooSmall {
            what,
            needed,
            got: len,
        });
    }
    Ok(true)
}

/// The first `pixels` values of a rendered plane (an error, not a panic, if the renderer
/// returned less).
fn plane<'a>(data: &'a [f32], pixels: usize, what: &str) -> FfiResult<&'a [f32]> {
    data.get(..pixels).ok_or_else(|| {
        Error::InvalidState(format!(
            "render returned {} {what} values for {pixels} pixels",
            data.len()
        ))
        .into()
    })
}

/// Renders the latest map snapshot from `t_wc` (16 doubles, row-major 4x4 world-from-camera)
/// through `camera` (which sets the render's size, within the camera limits of `OgsConfig`)
/// into `buffers`. Sizes are checked before anything is rendered: a short buffer fails with
/// `OGS_STATUS_BUFFER_TOO_SMALL` and a message giving the needed length.
/// `OGS_STATUS_INVALID_STATE` before the map exists (no frame has initialised it and no
/// session was loaded): nothing is written.
///
/// Threading: one call per instance at a time; runs in the calling thread (it reads a map
/// snapshot, so asynchronous mapping continues meanwhile).
///
/// # Safety
/// `slam` NULL or live; `t_wc` NULL or 16 readable doubles; `camera` and `buffers` NULL or
/// valid; each non-null buffer writable for its stated length.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ogs_render_view(
    slam: *mut OgsSlam,
    t_wc: *const f64,
    camera: *const OgsIntrinsics,
    buffers: *const OgsRenderBuffers,
) -> OgsStatus {
    guard("ogs_render_view", || {
        // SAFETY: per the contract.
        let pose = unsafe { read_pose(t_wc, "t_wc") }?;
        // SAFETY: per the contract.
        let k = unsafe { camera.as_ref() }.ok_or(FfiError::Null("camera"))?;
        // SAFETY: per the contract.
        let b = *unsafe { buffers.as_ref() }.ok_or(FfiError::Null("buffers"))?;
        let intrinsics = Intrinsics {
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            width: k.width,
            height: k.height,
        };
        intrinsics
            .validate()
            .map_err(|e| Error::invalid("camera", e.to_string()))?;
        let pixels = (k.width as usize)
            .checked_mul(k.height as usize)
            .filter(|p| p.checked_mul(3).is_some())
            .ok_or_else(|| Error::invalid("camera", "pixel count overflows"))?;
        let want_rgb8 = check_len(b.color_rgb8, b.color_rgb8_len, 3 * pixels, "color_rgb8")?;
        let want_f32 = check_len(
            b.color_rgb_f32,
            b.color_rgb_f32_len,
            3 * pixels,
            "color_rgb_f32",
        )?;
        let want_depth = check_len(b.depth, b.depth_len, pixels, "depth")?;
        let want_opacity = check_len(b.opacity, b.opacity_len, pixels, "opacity")?;
        if !(want_rgb8 || want_f32 || want_depth || want_opacity) {
            return Err(
                Error::invalid("buffers", "every buffer is NULL (nothing to render into)").into(),
            );
        }
        // SAFETY: per the contract.
        let view = unsafe { with_slam(slam, |s| Ok(s.render(&pose, &intrinsics)?)) }?;
        let color = view.color.data();
        let (r, g, bl) = (
            plane(color, pixels, "color")?,
            plane(color.get(pixels..).unwrap_or_default(), pixels, "color")?,
            plane(color.get(2 * pixels..).unwrap_or_default(), pixels, "color")?,
        );
        if want_rgb8 {
            // SAFETY: non-null and writable for color_rgb8_len >= 3 * pixels bytes (checked).
            let out = unsafe { std::slice::from_raw_parts_mut(b.color_rgb8, 3 * pixels) };
            for (i, px) in out.chunks_exact_mut(3).enumerate() {
                for (o, plane) in px.iter_mut().zip([r, g, bl]) {
                    *o = (plane[i].clamp(0.0, 1.0) * 255.0).round() as u8;
                }
            }
        }
        if want_f32 {
            // SAFETY: non-null and writable for >= 3 * pixels floats (checked).
            let out = unsafe { std::slice::from_raw_parts_mut(b.color_rgb_f32, 3 * pixels) };
            for (i, px) in out.chunks_exact_mut(3).enumerate() {
                for (o, plane) in px.iter_mut().zip([r, g, bl]) {
                    *o = plane[i];
                }
            }
        }
        if want_depth {
            // SAFETY: non-null and writable for >= pixels floats (checked).
            let out = unsafe { std::slice::from_raw_parts_mut(b.depth, pixels) };
            out.copy_from_slice(plane(view.depth.data(), pixels, "depth")?);
        }
        if want_opacity {
            // SAFETY: non-null and writable for >= pixels floats (checked).
            let out = unsafe { std::slice::from_raw_parts_mut(b.opacity, pixels) };
            out.copy_from_slice(plane(view.opacity.data(), pixels, "opacity")?);
        }
        Ok(())
    })
}
