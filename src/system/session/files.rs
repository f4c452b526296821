//! The encodings of a session's files (layout in the [module docs](super)): raw f32 images, the
//! map's exact colours and bookkeeping beside the PLY, track observations, the keyframe table, the
//! keyframe archive and the trajectory. Writers return bytes (the caller checksums and stores them); readers take
//! bytes and the file's path, which every error names (with the 1-based line for text files).
//! Readers check every length and number before using it: bad bytes give [`Error::Parse`], never
//! a panic.

use std::path::Path;

use crate::Timestamp;
use crate::error::{Error, Result};
use crate::exposure::Exposure;
use crate::gaussians::GaussianMap;
use crate::geometry::{Intrinsics, Se3};
use crate::imgproc::ImageF32;
use crate::mapping::keyframes::{ArchivedKeyframe, Covisible, DESCRIPTOR_LEN, Thumbnail};
use crate::mapping::triangulate::TrackObservation;
use crate::system::types::{FrameResult, FrameState};

/// Magic of a raw image file.
const IMAGE_MAGIC: &[u8; 8] = b"OGSIMG01";
/// Magic of the map's side file.
const MAP_EXTRA_MAGIC: &[u8; 8] = b"OGSMAPX1";
/// Magic of the track-observation file.
const TRACKS_MAGIC: &[u8; 8] = b"OGSTRK01";
/// Magic of the keyframe archive.
const ARCHIVE_MAGIC: &[u8; 8] = b"OGSARC01";

/// 64-bit FNV-1a of `bytes` (the manifest's per-file checksum: it finds truncation and
/// corruption, it is no defence against deliberate tampering).
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// A little-endian reader over `bytes` whose errors name `path` and say what was being read.
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
    path: &'a Path,
}

impl<'a> Reader<'a> {
    fn new(bytes: &'a [u8], path: &'a Path, magic: &[u8; 8]) -> Result<Self> {
        let mut r = Self { bytes, at: 0, path };
        if r.take(8, "magic")? != magic {
            return Err(Error::parse(
                path,
                0,
                format!("not a {} file (bad magic)", String::from_utf8_lossy(magic)),
            ));
        }
        Ok(r)
    }

    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.bytes.len());
        let Some(end) = end else {
            return Err(Error::parse(
                self.path,
                0,
                format!(
                    "truncated: {what} needs {n} bytes at offset {}, the file has {}",
                    self.at,
                    self.bytes.len()
                ),
            ));
        };
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }

    fn array<const N: usize>(&mut self, what: &str) -> Result<[u8; N]> {
        let s = self.take(N, what)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    fn u32(&mut self, what: &str) -> Result<u32> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }

    fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }

    fn f64(&mut self, what: &str) -> Result<f64> {
        Ok(f64::from_le_bytes(self.array(what)?))
    }

    /// `count` little-endian f32, after checking that they are there.
    fn f32s(&mut self, count: usize, what: &str) -> Result<Vec<f32>> {
        let n = count.checked_mul(4).ok_or_else(|| {
            Error::parse(self.path, 0, format!("{what}: {count} values overflow"))
        })?;
        let s = self.take(n, what)?;
        Ok(s.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }

    /// `count` little-endian u32.
    fn u32s(&mut self, count: usize, what: &str) -> Result<Vec<u32>> {
        let n = count.checked_mul(4).ok_or_else(|| {
            Error::parse(self.path, 0, format!("{what}: {count} values overflow"))
        })?;
        let s = self.take(n, what)?;
        Ok(s.chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }

    fn count(&mut self, what: &str) -> Result<usize> {
        let n = self.u64(what)?;
        usize::try_from(n)
            .map_err(|_| Error::parse(self.path, 0, format!("{what} {n} does not fit in memory")))
    }

    fn finish(self) -> Result<()> {
        if self.at != self.bytes.len() {
            return Err(Error::parse(
                self.path,
                0,
                format!(
                    "{} unexpected bytes after the data",
                    self.bytes.len() - self.at
                ),
            ));
        }
        Ok(())
    }
}

/// A raw image: magic, `u32` width, height and channel count, then the planar samples as
/// little-endian f32 (bit-exact: the tracker and the mapper continue on exactly these values).
pub fn encode_image(image: &ImageF32) -> Vec<u8> {
    let mut out = Vec::with_capacity(20 + 4 * image.data().len());
    out.extend_from_slice(IMAGE_MAGIC);
    for v in [image.width(), image.height(), image.channels()] {
        // Image sides and channel counts are far below u32::MAX (they come from u32 intrinsics).
        out.extend_from_slice(&(v as u32).to_le_bytes());
    }
    for v in image.data() {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Reads [`encode_image`]'s bytes; the image must be `width x height x channels`.
pub fn decode_image(
    bytes: &[u8],
    path: &Path,
    width: usize,
    height: usize,
    channels: usize,
) -> Result<ImageF32> {
    let mut r = Reader::new(bytes, path, IMAGE_MAGIC)?;
    let (w, h, c) = (r.u32("width")?, r.u32("height")?, r.u32("channels")?);
    if (w as usize, h as usize, c as usize) != (width, height, channels) {
        return Err(Error::parse(
            path,
            0,
            format!(
                "image is {w}x{h}x{c}, the session's configuration needs {width}x{height}x{channels}"
            ),
        ));
    }
    let samples = width
        .checked_mul(height)
        .and_then(|n| n.checked_mul(channels))
        .ok_or_else(|| Error::parse(path, 0, "image size overflows"))?;
    let data = r.f32s(samples, "image samples")?;
    r.finish()?;
    if data.iter().any(|v| !v.is_finite()) {
        return Err(Error::parse(path, 0, "image samples are not all finite"));
    }
    ImageF32::from_planar(width, height, channels, data)
        .map_err(|e| Error::parse(path, 0, e.to_string()))
}

/// What the PLY does not carry exactly: the colours (the PLY stores `f_dc`, whose round trip
/// through f64 can move an f32 colour by an ulp) and the mapper's bookkeeping. Magic, `u64`
/// count, then `3 count` f32 colours, `count` u32 creating keyframes, `count` u32 observation
/// counts.
pub fn encode_map_extra(map: &GaussianMap) -> Vec<u8> {
    let n = map.len();
    let mut out = Vec::with_capacity(16 + 20 * n);
    out.extend_from_slice(MAP_EXTRA_MAGIC);
    out.extend_from_slice(&(n as u64).to_le_bytes());
    for c in &map.colors {
        for v in c {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    for v in map.created_by_keyframe.iter().chain(&map.observation_count) {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Applies [`encode_map_extra`]'s bytes to `map` (read from the PLY); the counts must agree.
pub fn apply_map_extra(bytes: &[u8], path: &Path, map: &mut GaussianMap) -> Result<()> {
    let mut r = Reader::new(bytes, path, MAP_EXTRA_MAGIC)?;
    let n = r.count("Gaussian count")?;
    if n != map.len() {
        return Err(Error::parse(
            path,
            0,
            format!("{n} Gaussians, the PLY has {}", map.len()),
        ));
    }
    let colors = r.f32s(3 * n, "colours")?;
    let created = r.u32s(n, "creating keyframes")?;
    let observed = r.u32s(n, "observation counts")?;
    r.finish()?;
    if colors.iter().any(|v| !v.is_finite()) {
        return Err(Error::parse(path, 0, "colours are not all finite"));
    }
    map.colors = colors.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    map.created_by_keyframe = created;
    map.observation_count = observed;
    Ok(())
}

/// The mapper's track observations in its order: magic, `u64` count, then per observation
/// `u64` track id, `u64` frame id, `f64` x and y.
pub fn encode_tracks(observations: &[TrackObservation]) -> Vec<u8> {
    let mut out = Vec::with_capacity(16 + 32 * observations.len());
    out.extend_from_slice(TRACKS_MAGIC);
    out.extend_from_slice(&(observations.len() as u64).to_le_bytes());
    for o in observations {
        out.extend_from_slice(&o.track_id.to_le_bytes());
        out.extend_from_slice(&o.frame_id.to_le_bytes());
        out.extend_from_slice(&o.pixel[0].to_le_bytes());
        out.extend_from_slice(&o.pixel[1].to_le_bytes());
    }
    out
}

/// Reads [`encode_tracks`]'s bytes.
pub fn decode_tracks(bytes: &[u8], path: &Path) -> Result<Vec<TrackObservation>> {
    let mut r = Reader::new(bytes, path, TRACKS_MAGIC)?;
    let n = r.count("observation count")?;
    // Bounded by the file's length before anything is allocated.
    if n.checked_mul(32).is_none_or(|b| b > bytes.len()) {
        return Err(Error::parse(
            path,
            0,
            format!(
                "truncated: {n} observations need {} bytes",
                n.saturating_mul(32)
            ),
        ));
    }
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let what = format!("observation {i}");
        let o = TrackObservation {
            track_id: r.u64(&what)?,
            frame_id: r.u64(&what)?,
            pixel: [r.f64(&what)?, r.f64(&what)?],
        };
        if !(o.pixel[0].is_finite() && o.pixel[1].is_finite()) {
            return Err(Error::parse(
                path,
                0,
                format!("{what}: pixel is not finite"),
            ));
        }
        out.push(o);
    }
    r.finish()?;
    Ok(out)
}

/// The keyframe archive: a count, then per keyframe its id (u32), frame id (u64), timestamp
/// (i64 ns), `T_cw` (12 f64, 3x4 row-major), exposure and median depth (3 f64), covisibility
/// (u32 count, then id and shared count as u32 pairs), descriptor (64 f32), thumbnail
/// intrinsics (fx, fy, cx, cy as f64, width and height as u32) and its RGB bytes.
pub fn encode_archive(archive: &[ArchivedKeyframe]) -> Vec<u8> {
    let mut out = Vec::new();
    out.extend_from_slice(ARCHIVE_MAGIC);
    out.extend_from_slice(&(archive.len() as u64).to_le_bytes());
    for a in archive {
        out.extend_from_slice(&a.id.to_le_bytes());
        out.extend_from_slice(&a.frame_id.to_le_bytes());
        out.extend_from_slice(&a.timestamp.nanos().to_le_bytes());
        let m = a.t_cw.matrix();
        for r in 0..3 {
            for c in 0..4 {
                out.extend_from_slice(&m[(r, c)].to_le_bytes());
            }
        }
        for v in [a.exposure.log_gain, a.exposure.bias, a.median_depth] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&(a.covisible.len() as u32).to_le_bytes());
        for c in &a.covisible {
            out.extend_from_slice(&c.id.to_le_bytes());
            out.extend_from_slice(&c.shared.to_le_bytes());
        }
        for v in a.descriptor {
            out.extend_from_slice(&v.to_le_bytes());
        }
        let k = &a.thumbnail.intrinsics;
        for v in [k.fx, k.fy, k.cx, k.cy] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&k.width.to_le_bytes());
        out.extend_from_slice(&k.height.to_le_bytes());
        out.extend_from_slice(&a.thumbnail.rgb);
    }
    out
}

/// Reads [`encode_archive`]'s bytes; every pose, exposure, depth and intrinsics is checked.
pub fn decode_archive(bytes: &[u8], path: &Path) -> Result<Vec<ArchivedKeyframe>> {
    let mut r = Reader::new(bytes, path, ARCHIVE_MAGIC)?;
    let n = r.count("archived keyframe count")?;
    // Each takes at least 400 bytes: bounded by the file's length before allocating.
    if n.checked_mul(400).is_none_or(|b| b > bytes.len()) {
        return Err(Error::parse(
            path,
            0,
            format!(
                "truncated: {n} archived keyframes do not fit in {} bytes",
                bytes.len()
            ),
        ));
    }
    let bad = |what: String| Error::parse(path, 0, what);
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let what = format!("archived keyframe {i}");
        let id = r.u32(&what)?;
        let frame_id = r.u64(&what)?;
        let timestamp = Timestamp::from_nanos(r.u64(&what)? as i64);
        let mut m = nalgebra::Matrix4::identity();
        for row in 0..3 {
            for col in 0..4 {
                m[(row, col)] = r.f64(&what)?;
            }
        }
        let t_cw = Se3::from_matrix(&m).map_err(|e| bad(format!("{what}: pose: {e}")))?;
        let exposure = Exposure {
            log_gain: r.f64(&what)?,
            bias: r.f64(&what)?,
        };
        let median_depth = r.f64(&what)?;
        if !(exposure.is_finite() && median_depth.is_finite() && median_depth > 0.0) {
            return Err(bad(format!("{what}: exposure or median depth not finite")));
        }
        let covisible_len = r.u32(&what)? as usize;
        let pairs = r.u32s(covisible_len.saturating_mul(2), &what)?;
        let covisible = pairs
            .chunks_exact(2)
            .map(|p| Covisible {
                id: p[0],
                shared: p[1],
            })
            .collect();
        let d = r.f32s(DESCRIPTOR_LEN, &what)?;
        let mut descriptor = [0.0f32; DESCRIPTOR_LEN];
        descriptor.copy_from_slice(&d);
        if descriptor.iter().any(|v| !v.is_finite()) {
            return Err(bad(format!("{what}: descriptor not finite")));
        }
        let (fx, fy, cx, cy) = (r.f64(&what)?, r.f64(&what)?, r.f64(&what)?, r.f64(&what)?);
        let (w, h) = (r.u32(&what)?, r.u32(&what)?);
        let intrinsics = Intrinsics::new(fx, fy, cx, cy, w, h)
            .map_err(|e| bad(format!("{what}: thumbnail intrinsics: {e}")))?;
        let len = (w as usize)
            .checked_mul(h as usize)
            .and_then(|p| p.checked_mul(3))
            .ok_or_else(|| bad(format!("{what}: thumbnail {w}x{h} overflows")))?;
        let rgb = r.take(len, &what)?.to_vec();
        out.push(ArchivedKeyframe {
            id,
            frame_id,
            timestamp,
            t_cw,
            exposure,
            median_depth,
            covisible,
            descriptor,
            thumbnail: Thumbnail { intrinsics, rgb },
        });
    }
    r.finish()?;
    Ok(out)
}

/// One line of the keyframe table.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyframeRecord {
    /// Keyframe id.
    pub keyframe_id: u32,
    /// The frame it was made from.
    pub frame_id: u64,
    /// Its timestamp.
    pub timestamp: Timestamp,
    /// Median rendered depth, map units.
    pub median_depth: f64,
    /// Exposure `(a, b)`.
    pub exposure: Exposure,
    /// Whether a mask file exists.
    pub has_mask: bool,
    /// Camera-from-world pose.
    pub t_cw: Se3,
    /// The pose the tracker gave it ([`crate::mapping::keyframes::Keyframe::tracked_t_cw`]).
    pub tracked_t_cw: Se3,
    /// Its tracked step from the previous keyframe, map units.
    pub tracked_step: f64,
}

const KEYFRAMES_HEADER: &str = "# keyframe_id frame_id timestamp_ns median_depth exposure_a \
                                exposure_b mask T_cw(3x4 row-major) tracked_T_cw(3x4 row-major) \
                                tracked_step\n";

/// Fields of a keyframe line written before the tracked pose and step were appended: such a
/// line reads as tracked where it stands, with step 0.
const KEYFRAME_FIELDS_WITHOUT_TRACKED: usize = 19;
const KEYFRAME_FIELDS: usize = 32;

/// The keyframe table: a header line, then one line per keyframe with every float in Rust's
/// shortest round-trip notation.
pub fn encode_keyframes(records: &[KeyframeRecord]) -> String {
    let mut text = String::from(KEYFRAMES_HEADER);
    for k in records {
        text.push_str(&format!(
            "{} {} {} {:e} {:e} {:e} {}",
            k.keyframe_id,
            k.frame_id,
            k.timestamp.nanos(),
            k.median_depth,
            k.exposure.log_gain,
            k.exposure.bias,
            u8::from(k.has_mask)
        ));
        for v in k.t_cw.to_rows_3x4() {
            text.push_str(&format!(" {v:e}"));
        }
        for v in k.tracked_t_cw.to_rows_3x4() {
            text.push_str(&format!(" {v:e}"));
        }
        text.push_str(&format!(" {:e}\n", k.tracked_step));
    }
    text
}

/// The fields of a text line, with errors naming the file and the 1-based line.
struct Line<'a> {
    path: &'a Path,
    number: usize,
    fields: Vec<&'a str>,
}

impl<'a> Line<'a> {
    fn new(path: &'a Path, number: usize, line: &'a str, expected: usize) -> Result<Self> {
        let fields: Vec<&str> = line.split_whitespace().collect();
        if fields.len() != expected {
            return Err(Error::parse(
                path,
                number,
                format!("{} fields, expected {expected}", fields.len()),
            ));
        }
        Ok(Self {
            path,
            number,
            fields,
        })
    }

    fn parse<T: std::str::FromStr>(&self, i: usize, what: &str) -> Result<T> {
        let f = self.fields.get(i).copied().unwrap_or("");
        f.parse()
            .map_err(|_| Error::parse(self.path, self.number, format!("{what} {f:?}")))
    }

    fn finite(&self, i: usize, what: &str) -> Result<f64> {
        let v: f64 = self.parse(i, what)?;
        if !v.is_finite() {
            return Err(Error::parse(
                self.path,
                self.number,
                format!("{what} {v} is not finite"),
            ));
        }
        Ok(v)
    }

    fn flag(&self, i: usize, what: &str) -> Result<bool> {
        match self.fields.get(i).copied() {
            Some("0") => Ok(false),
            Some("1") => Ok(true),
            f => Err(Error::parse(
                self.path,
                self.number,
                format!("{what} {f:?} is not 0 or 1"),
            )),
        }
    }

    fn error(&self, reason: impl Into<String>) -> Error {
        Error::parse(self.path, self.number, reason)
    }
}

/// The data lines of a text file (with their 1-based numbers); a last line without its newline
/// is a truncation.
fn data_lines<'a>(text: &'a str, path: &Path) -> Result<impl Iterator<Item = (usize, &'a str)>> {
    if !text.is_empty() && !text.ends_with('\n') {
        return Err(Error::parse(
            path,
            text.lines().count(),
            "truncated line (no newline at the end of the file)",
        ));
    }
    Ok(text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l))
        .filter(|(_, l)| !(l.starts_with('#') || l.trim().is_empty())))
}

/// Parses [`encode_keyframes`]' text.
pub fn decode_keyframes(text: &str, path: &Path) -> Result<Vec<KeyframeRecord>> {
    let mut out = Vec::new();
    for (number, line) in data_lines(text, path)? {
        let expected = if line.split_whitespace().count() == KEYFRAME_FIELDS_WITHOUT_TRACKED {
            KEYFRAME_FIELDS_WITHOUT_TRACKED
        } else {
            KEYFRAME_FIELDS
        };
        let l = Line::new(path, number, line, expected)?;
        let pose_at = |first: usize, what: &str| -> Result<Se3> {
            let mut m = [0.0f64; 12];
            for (j, v) in m.iter_mut().enumerate() {
                *v = l.finite(first + j, &format!("{what} entry"))?;
            }
            Se3::from_rows_3x4(&m).map_err(|e| l.error(format!("{what}: {e}")))
        };
        let t_cw = pose_at(7, "pose")?;
        let (tracked_t_cw, tracked_step) = if expected == KEYFRAME_FIELDS {
            let step = l.finite(31, "tracked step")?;
            if step < 0.0 {
                return Err(l.error(format!("tracked step {step} is negative")));
            }
            (pose_at(19, "tracked pose")?, step)
        } else {
            (t_cw, 0.0)
        };
        out.push(KeyframeRecord {
            keyframe_id: l.parse(0, "keyframe id")?,
            frame_id: l.parse(1, "frame id")?,
            timestamp: Timestamp::from_nanos(l.parse(2, "timestamp")?),
            median_depth: l.finite(3, "median depth")?,
            exposure: Exposure::new(l.finite(4, "exposure a")?, l.finite(5, "exposure b")?),
            has_mask: l.flag(6, "mask flag")?,
            t_cw,
            tracked_t_cw,
            tracked_step,
        });
    }
    Ok(out)
}

const TRAJECTORY_HEADER: &str =
    "# frame_id timestamp_ns state keyframe metric tx ty tz qw qx qy qz (T_wc)\n";

/// The trajectory: a header line, then per frame `frame_id timestamp_ns state keyframe metric
/// tx ty tz qw qx qy qz` (`T_wc`, Hamilton quaternion).
pub fn encode_trajectory(frames: &[FrameResult]) -> String {
    let mut text = String::from(TRAJECTORY_HEADER);
    for r in frames {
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
    text
}

/// Parses [`encode_trajectory`]'s text: ids must be 0, 1, 2, ... and timestamps increasing.
pub fn decode_trajectory(text: &str, path: &Path) -> Result<Vec<FrameResult>> {
    let states = [
        FrameState::Initializing,
        FrameState::Ok,
        FrameState::Weak,
        FrameState::Lost,
        FrameState::External,
    ];
    let mut out: Vec<FrameResult> = Vec::new();
    for (number, line) in data_lines(text, path)? {
        let l = Line::new(path, number, line, 12)?;
        let frame_id: u64 = l.parse(0, "frame id")?;
        if frame_id != out.len() as u64 {
            return Err(l.error(format!("frame id {frame_id}, expected {}", out.len())));
        }
        let timestamp = Timestamp::from_nanos(l.parse(1, "timestamp")?);
        if let Some(prev) = out.last()
            && timestamp <= prev.timestamp
        {
            return Err(l.error(format!(
                "timestamp {} is not after the previous frame's {}",
                timestamp.nanos(),
                prev.timestamp.nanos()
            )));
        }
        let name = l.fields.get(2).copied().unwrap_or("");
        let state = states
            .iter()
            .copied()
            .find(|s| s.name() == name)
            .ok_or_else(|| l.error(format!("state {name:?}")))?;
        let mut v = [0.0f64; 7];
        for (j, x) in v.iter_mut().enumerate() {
            *x = l.finite(5 + j, "pose entry")?;
        }
        let rotation = crate::geometry::So3::from_quaternion_wxyz([v[3], v[4], v[5], v[6]])
            .map_err(|e| l.error(format!("rotation: {e}")))?;
        out.push(FrameResult {
            frame_id,
            timestamp,
            t_wc: Se3::new(rotation, nalgebra::Vector3::new(v[0], v[1], v[2])),
            state,
            is_keyframe: l.flag(3, "keyframe flag")?,
            metric: l.flag(4, "metric flag")?,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gaussians::map::Gaussian;
    use crate::geometry::So3;
    use nalgebra::Vector3;

    fn path() -> &'static Path {
        Path::new("session/x")
    }

    fn pose(i: f64) -> Se3 {
        Se3::new(
            So3::exp(&Vector3::new(0.1 * i, -0.2, 0.03)),
            Vector3::new(i, 1e-300, -3.5),
        )
    }

    #[test]
    fn images_round_trip_bit_for_bit_and_refuse_bad_bytes() {
        let data: Vec<f32> = (0..4 * 3 * 3)
            .map(|i| (i as f32 * 0.137).sin() / 3.0)
            .collect();
        let img = ImageF32::from_planar(4, 3, 3, data).unwrap();
        let bytes = encode_image(&img);
        let back = decode_image(&bytes, path(), 4, 3, 3).unwrap();
        assert_eq!(back.data(), img.data());
        for cut in [0, 7, 8, 19, 20, bytes.len() - 1] {
            let e = decode_image(&bytes[..cut], path(), 4, 3, 3).unwrap_err();
            assert!(matches!(e, Error::Parse { .. }), "{e}");
            assert!(e.to_string().contains("session/x"), "{e}");
        }
        let e = decode_image(&bytes, path(), 4, 3, 1).unwrap_err();
        assert!(e.to_string().contains("4x3x3"), "{e}");
        let mut long = bytes.clone();
        long.push(0);
        assert!(decode_image(&long, path(), 4, 3, 3).is_err());
        let mut nan = bytes.clone();
        let at = nan.len() - 4;
        nan[at..].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(decode_image(&nan, path(), 4, 3, 3).is_err());
    }

    #[test]
    fn map_side_file_restores_colours_and_bookkeeping() {
        let mut map = GaussianMap::new();
        for i in 0..5u32 {
            let g = Gaussian {
                mean: [i as f32, 0.5, 2.0],
                rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
                log_scale: [-2.0; 3],
                opacity_logit: 0.3,
                color: [0.1 + 0.1 * i as f32, 1.7, -0.2],
            };
            map.push(g, i).unwrap();
        }
        map.observation_count = vec![3, 1, 4, 1, 5];
        let bytes = encode_map_extra(&map);
        let mut other = map.clone();
        other.colors.iter_mut().for_each(|c| *c = [0.0; 3]);
        other.created_by_keyframe.fill(0);
        other.observation_count.fill(0);
        apply_map_extra(&bytes, path(), &mut other).unwrap();
        assert_eq!(other, map);
        let mut short = map.clone();
        short.truncate(4);
        assert!(apply_map_extra(&bytes, path(), &mut short).is_err());
        assert!(apply_map_extra(&bytes[..bytes.len() - 1], path(), &mut other).is_err());
    }

    #[test]
    fn tracks_round_trip_and_huge_counts_are_refused_before_allocating() {
        let obs = vec![
            TrackObservation {
                track_id: 7,
                frame_id: 3,
                pixel: [1.25, -0.5],
            },
            TrackObservation {
                track_id: u64::MAX,
                frame_id: 0,
                pixel: [1e-9, 3e9],
            },
        ];
        let bytes = encode_tracks(&obs);
        assert_eq!(decode_tracks(&bytes, path()).unwrap(), obs);
        let mut huge = bytes.clone();
        huge[8..16].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(decode_tracks(&huge, path()).is_err());
        assert!(decode_tracks(&bytes[..bytes.len() - 3], path()).is_err());
        assert!(decode_tracks(b"OGSIMG01", path()).is_err());
    }

    #[test]
    fn the_archive_round_trips_and_bad_bytes_are_refused() {
        let archive: Vec<ArchivedKeyframe> = (0..3u32)
            .map(|i| {
                let mut descriptor = [0.0f32; DESCRIPTOR_LEN];
                descriptor[i as usize] = 1.0;
                ArchivedKeyframe {
                    id: 10 + i,
                    frame_id: 100 + u64::from(i),
                    timestamp: Timestamp::from_nanos(-7 + i64::from(i)),
                    t_cw: pose(f64::from(i)),
                    exposure: Exposure::new(0.125, -0.5),
                    median_depth: 3.25,
                    covisible: (0..i)
                        .map(|j| Covisible {
                            id: j,
                            shared: 9 * j,
                        })
                        .collect(),
                    descriptor,
                    thumbnail: Thumbnail {
                        intrinsics: Intrinsics::new(10.0, 10.0, 2.5, 1.5, 5, 3).unwrap(),
                        rgb: (0..45).map(|v| (v * 5 + i) as u8).collect(),
                    },
                }
            })
            .collect();
        let bytes = encode_archive(&archive);
        let back = decode_archive(&bytes, path()).unwrap();
        assert_eq!(back.len(), 3);
        for (a, b) in archive.iter().zip(&back) {
            // Poses go through `Se3::from_matrix` (projected onto SO(3) again): 1e-15, not bits.
            assert!((a.t_cw.matrix() - b.t_cw.matrix()).norm() < 1e-12);
            let mut b = b.clone();
            b.t_cw = a.t_cw;
            assert_eq!(*a, b);
        }
        assert!(decode_archive(&bytes[..bytes.len() - 1], path()).is_err());
        let mut huge = bytes.clone();
        huge[8..16].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(decode_archive(&huge, path()).is_err());
        let mut nan = bytes.clone();
        // The first keyframe's median depth: after magic, count, id, frame, time, pose, (a, b).
        let at = 8 + 8 + 4 + 8 + 8 + 96 + 16;
        nan[at..at + 8].copy_from_slice(&f64::NAN.to_le_bytes());
        assert!(decode_archive(&nan, path()).is_err());
        assert!(decode_archive(b"OGSTRK01", path()).is_err());
        assert!(
            decode_archive(&encode_archive(&[]), path())
                .unwrap()
                .is_empty()
        );
    }

    #[test]
    fn keyframe_table_round_trips_and_names_the_line() {
        let records: Vec<KeyframeRecord> = (0..3)
            .map(|i| KeyframeRecord {
                keyframe_id: i,
                frame_id: 10 * u64::from(i),
                timestamp: Timestamp::from_nanos(-5 + i64::from(i)),
                median_depth: 1.0 / 3.0,
                exposure: Exposure::new(1e-17, -0.25),
                has_mask: i == 1,
                t_cw: pose(f64::from(i)),
                tracked_t_cw: pose(f64::from(i) + 0.5),
                tracked_step: 0.25 * f64::from(i),
            })
            .collect();
        let text = encode_keyframes(&records);
        let back = decode_keyframes(&text, path()).unwrap();
        for (a, b) in back.iter().zip(&records) {
            assert_eq!(
                (a.keyframe_id, a.frame_id, a.timestamp, a.has_mask),
                (b.keyframe_id, b.frame_id, b.timestamp, b.has_mask)
            );
            assert_eq!((a.median_depth, a.exposure), (b.median_depth, b.exposure));
            assert_eq!(a.tracked_step, b.tracked_step);
            for (pa, pb) in [(a.t_cw, b.t_cw), (a.tracked_t_cw, b.tracked_t_cw)] {
                let (ma, mb) = (pa.to_rows_3x4(), pb.to_rows_3x4());
                for (x, y) in ma.iter().zip(&mb) {
                    assert!((x - y).abs() <= 1e-15, "{x} {y}");
                }
            }
        }
        // A table written before the tracked columns: tracked where it stands, step 0.
        let old: String = text
            .lines()
            .map(|l| {
                let f: Vec<&str> = l.split_whitespace().collect();
                if l.starts_with('#') {
                    format!("{l}\n")
                } else {
                    format!("{}\n", f[..19].join(" "))
                }
            })
            .collect();
        let back = decode_keyframes(&old, path()).unwrap();
        assert_eq!(
            back[2].tracked_t_cw.to_rows_3x4(),
            back[2].t_cw.to_rows_3x4()
        );
        assert_eq!(back[2].tracked_step, 0.0);
        let negative = text.replacen(" 5e-1\n", " -5e-1\n", 1);
        assert_ne!(negative, text);
        assert!(decode_keyframes(&negative, path()).is_err());
        // Line 3 is the second keyframe (line 1 is the header).
        let bad = text.replacen(" 10 ", " ten ", 1);
        let e = decode_keyframes(&bad, path()).unwrap_err();
        assert!(matches!(e, Error::Parse { line: 3, .. }), "{e}");
        let e = decode_keyframes(&text[..text.len() - 4], path()).unwrap_err();
        assert!(matches!(e, Error::Parse { line: 4, .. }), "{e}");
        let bad = text.replacen(" 1 ", " 2 ", 1);
        assert!(decode_keyframes(&bad, path()).is_err());
    }

    #[test]
    fn trajectory_round_trips_and_refuses_disorder() {
        let frames: Vec<FrameResult> = (0..3)
            .map(|i| FrameResult {
                frame_id: i,
                timestamp: Timestamp::from_nanos(100 * i as i64),
                t_wc: pose(i as f64),
                state: [FrameState::Ok, FrameState::Weak, FrameState::External][i as usize],
                is_keyframe: i != 1,
                metric: i == 2,
            })
            .collect();
        let text = encode_trajectory(&frames);
        let back = decode_trajectory(&text, path()).unwrap();
        assert_eq!(back.len(), 3);
        for (a, b) in back.iter().zip(&frames) {
            assert_eq!(
                (a.frame_id, a.timestamp, a.state, a.is_keyframe, a.metric),
                (b.frame_id, b.timestamp, b.state, b.is_keyframe, b.metric)
            );
            assert!((a.t_wc.translation - b.t_wc.translation).norm() < 1e-15);
            assert!((a.t_wc.rotation.matrix() - b.t_wc.rotation.matrix()).norm() < 1e-14);
        }
        let e = decode_trajectory(&text.replacen("\n1 100 ", "\n1 -100 ", 1), path()).unwrap_err();
        assert!(matches!(e, Error::Parse { line: 3, .. }), "{e}");
        let e = decode_trajectory(&text.replacen(" weak ", " lazy ", 1), path()).unwrap_err();
        assert!(matches!(e, Error::Parse { line: 3, .. }), "{e}");
        let e = decode_trajectory(&text[..text.len() - 1], path()).unwrap_err();
        assert!(matches!(e, Error::Parse { line: 4, .. }), "{e}");
    }
}
