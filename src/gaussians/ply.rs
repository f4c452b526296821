//! PLY export and import in the layout the 3DGS ecosystem reads, so a saved map opens in common
//! splat viewers.
//!
//! # Layout written
//! `format binary_little_endian 1.0`, one `vertex` element, 17 `float` properties in this order:
//! `x y z` (mean), `nx ny nz` (zeros, as 3DGS writes), `f_dc_0..2` (SH DC coefficient,
//! `f_dc = (rgb - 0.5) / C0` with `C0 = 0.28209479177387814`), `opacity` (the logit), `scale_0..2`
//! (log standard deviations), `rot_0..3` (quaternion w, x, y, z, as stored, not normalised). No
//! `f_rest_*`: the map has no higher spherical harmonics, and viewers read a degree-0 file.
//!
//! # Import policy
//! - Binary little-endian only; ASCII and big-endian files are rejected with an error saying so.
//! - Exactly one element with data, `vertex`; other elements must be empty (count 0).
//! - The 14 parameter properties are found by name, in any order, and must be `float`/`float32`.
//! - Other scalar properties are skipped by their declared size: `nx ny nz` and `f_rest_*`
//!   silently (higher SH bands are discarded, so view-dependent colour is lost), anything else
//!   with a `tracing` warning naming them. A `list` property makes the file foreign (error).
//! - The data must be exactly `count x stride` bytes: shorter is "truncated", longer is an error.
//! - Every value must be finite and every Gaussian valid by the map's policy
//!   ([`map`](super::map) module docs); the error names the vertex.
//! - Bookkeeping is not stored: imported Gaussians get `created_by_keyframe = 0` and
//!   `observation_count = 0`.
//!
//! # Round trip
//! Means, log-scales, opacity logits and rotations round-trip bit for bit. Colours pass through
//! `f_dc` (computed in f64, stored as f32); the round trip is within 1 ulp of 1.0 (1.2e-7) for
//! rgb in [0, 1] (tested).
//!
//! Errors are [`Error::Parse`] naming the file, with the 1-based header line for header errors and
//! line 0 for data errors.

use std::collections::HashSet;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use super::map::{Gaussian, GaussianMap};
use crate::error::{Error, Result};

/// The degree-0 real spherical harmonic, `1 / (2 sqrt(pi))`: `rgb = 0.5 + C0 * f_dc`.
pub const SH_C0: f64 = 0.28209479177387814;

/// The property names written, in order (all `float`).
pub const PLY_PROPERTIES: [&str; 17] = [
    "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
    "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
];

/// The properties import requires, in the order of [`Gaussian`]'s fields.
const REQUIRED: [&str; 14] = [
    "x", "y", "z", "rot_0", "rot_1", "rot_2", "rot_3", "scale_0", "scale_1", "scale_2", "opacity",
    "f_dc_0", "f_dc_1", "f_dc_2",
];

/// `rgb -> f_dc`.
pub fn rgb_to_sh_dc(rgb: f32) -> f32 {
    ((f64::from(rgb) - 0.5) / SH_C0) as f32
}

/// `f_dc -> rgb`.
pub fn sh_dc_to_rgb(f_dc: f32) -> f32 {
    (0.5 + SH_C0 * f64::from(f_dc)) as f32
}

/// Writes `map` as a binary PLY to `writer` (see the module docs for the layout).
///
/// # Errors
/// [`Error::InvalidInput`]/[`Error::SizeMismatch`] if the map is invalid (nothing is written), and
/// [`Error::Io`] (path `"<PLY writer>"`) if writing fails.
pub fn write_ply<W: Write>(map: &GaussianMap, writer: W) -> Result<()> {
    map.validate()?;
    write_unchecked(map, writer).map_err(|e| Error::io("<PLY writer>", e))
}

/// Saves `map` as a binary PLY file at `path`.
///
/// # Errors
/// As [`write_ply`], with [`Error::Io`] naming `path`.
pub fn save_ply(map: &GaussianMap, path: &Path) -> Result<()> {
    map.validate()?;
    let file = File::create(path).map_err(|e| Error::io(path, e))?;
    write_unchecked(map, BufWriter::new(file)).map_err(|e| Error::io(path, e))
}

/// Loads a PLY file written by [`save_ply`] or by the 3DGS ecosystem (module docs: import policy).
///
/// # Errors
/// [`Error::Io`] if the file cannot be read, [`Error::Parse`] for anything the policy rejects.
pub fn load_ply(path: &Path) -> Result<GaussianMap> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    read_ply(&bytes, path)
}

/// Parses PLY `bytes`; `source` names them in errors.
///
/// # Errors
/// [`Error::Parse`] for anything the import policy rejects.
pub fn read_ply(bytes: &[u8], source: &Path) -> Result<GaussianMap> {
    let header = parse_header(bytes, source)?;
    let data = bytes.get(header.data_offset..).unwrap_or(&[]);
    let expected = header
        .count
        .checked_mul(header.stride)
        .ok_or_else(|| Error::parse(source, 0, "vertex count x stride overflows"))?;
    if data.len() < expected {
        return Err(Error::parse(
            source,
            0,
            format!(
                "truncated: {} vertices of {} bytes need {expected} bytes of data, found {}",
                header.count,
                header.stride,
                data.len()
            ),
        ));
    }
    if data.len() > expected {
        return Err(Error::parse(
            source,
            0,
            format!(
                "{} unexpected bytes after the {} vertices",
                data.len() - expected,
                header.count
            ),
        ));
    }

    let mut map = GaussianMap::with_capacity(header.count);
    // The stride is at least 14 x 4 bytes, so an empty map has count 0 and no chunk.
    for (i, chunk) in data.chunks_exact(header.stride).enumerate() {
        let mut v = [0f32; 14];
        for (k, (slot, &offset)) in v.iter_mut().zip(&header.offsets).enumerate() {
            let value = chunk
                .get(offset..offset + 4)
                .and_then(|b| <[u8; 4]>::try_from(b).ok())
                .map(f32::from_le_bytes)
                .ok_or_else(|| Error::parse(source, 0, format!("vertex {i}: short record")))?;
            if !value.is_finite() {
                return Err(Error::parse(
                    source,
                    0,
                    format!("vertex {i}: property {} is {value}", REQUIRED[k]),
                ));
            }
            *slot = value;
        }
        let g = Gaussian {
            mean: [v[0], v[1], v[2]],
            rotation_wxyz: [v[3], v[4], v[5], v[6]],
            log_scale: [v[7], v[8], v[9]],
            opacity_logit: v[10],
            color: [
                sh_dc_to_rgb(v[11]),
                sh_dc_to_rgb(v[12]),
                sh_dc_to_rgb(v[13]),
            ],
        };
        map.push(g, 0)
            .map_err(|e| Error::parse(source, 0, format!("vertex {i}: {e}")))?;
    }
    Ok(map)
}

fn write_unchecked<W: Write>(map: &GaussianMap, mut w: W) -> std::io::Result<()> {
    let mut header = String::new();
    header.push_str("ply\nformat binary_little_endian 1.0\n");
    header.push_str("comment opengs-slam Gaussian map (SH degree 0)\n");
    header.push_str(&format!("element vertex {}\n", map.len()));
    for name in PLY_PROPERTIES {
        header.push_str(&format!("property float {name}\n"));
    }
    header.push_str("end_header\n");
    w.write_all(header.as_bytes())?;

    let mut record = [0u8; 17 * 4];
    for i in 0..map.len() {
        let m = map.means[i];
        let c = map.colors[i];
        let s = map.log_scales[i];
        let q = map.rotations[i];
        let values = [
            m[0],
            m[1],
            m[2],
            0.0,
            0.0,
            0.0,
            rgb_to_sh_dc(c[0]),
            rgb_to_sh_dc(c[1]),
            rgb_to_sh_dc(c[2]),
            map.opacity_logits[i],
            s[0],
            s[1],
            s[2],
            q[0],
            q[1],
            q[2],
            q[3],
        ];
        for (dst, v) in record.chunks_exact_mut(4).zip(values) {
            dst.copy_from_slice(&v.to_le_bytes());
        }
        w.write_all(&record)?;
    }
    w.flush()
}

struct Header {
    count: usize,
    stride: usize,
    /// Byte offset within a vertex record of each [`REQUIRED`] property.
    offsets: [usize; 14],
    data_offset: usize,
}

fn scalar_size(ty: &str) -> Option<usize> {
    Some(match ty {
        "char" | "uchar" | "int8" | "uint8" => 1,
        "short" | "ushort" | "int16" | "uint16" => 2,
        "int" | "uint" | "int32" | "uint32" | "float" | "float32" => 4,
        "double" | "float64" => 8,
        _ => return None,
    })
}

fn parse_header(bytes: &[u8], source: &Path) -> Result<Header> {
    let err = |line: usize, reason: String| Error::parse(source, line, reason);
    let mut pos = 0usize;
    let mut line_no = 0usize;
    let mut format_seen = false;
    // (element name, count); properties of the vertex element as (type, name, offset).
    let mut elements: Vec<(String, usize)> = Vec::new();
    let mut vertex_props: Vec<(String, String, usize)> = Vec::new();
    let mut stride = 0usize;
    let mut in_vertex = false;

    loop {
        let rest = bytes.get(pos..).unwrap_or(&[]);
        let Some(nl) = rest.iter().position(|&b| b == b'\n') else {
            return Err(err(
                line_no + 1,
                "truncated header: no `end_header` line".into(),
            ));
        };
        line_no += 1;
        let raw = &rest[..nl];
        pos += nl + 1;
        let text = std::str::from_utf8(raw)
            .map_err(|_| err(line_no, "header line is not text".into()))?
            .trim_end_matches('\r');
        if line_no == 1 {
            if text != "ply" {
                return Err(err(1, "not a PLY file (first line is not `ply`)".into()));
            }
            continue;
        }
        let mut words = text.split_ascii_whitespace();
        let keyword = words.next().unwrap_or("");
        match keyword {
            "format" => {
                let fmt = words.next().unwrap_or("");
                let version = words.next().unwrap_or("");
                match fmt {
                    "binary_little_endian" => {}
                    "ascii" => {
                        return Err(err(line_no, "ASCII PLY is not supported".into()));
                    }
                    "binary_big_endian" => {
                        return Err(err(line_no, "big-endian PLY is not supported".into()));
                    }
                    other => return Err(err(line_no, format!("unknown PLY format `{other}`"))),
                }
                if version != "1.0" {
                    return Err(err(line_no, format!("unsupported PLY version `{version}`")));
                }
                format_seen = true;
            }
            "comment" | "obj_info" | "" => {}
            "element" => {
                let name = words.next().unwrap_or("").to_string();
                let count: usize = words
                    .next()
                    .and_then(|c| c.parse().ok())
                    .ok_or_else(|| err(line_no, "element line needs a name and a count".into()))?;
                in_vertex = name == "vertex";
                if in_vertex && elements.iter().any(|(n, _)| n == "vertex") {
                    return Err(err(line_no, "more than one `vertex` element".into()));
                }
                if !in_vertex && count != 0 {
                    return Err(err(
                        line_no,
                        format!(
                            "foreign layout: element `{name}` with {count} entries (only `vertex` is read)"
                        ),
                    ));
                }
                elements.push((name, count));
            }
            "property" => {
                if elements.is_empty() {
                    return Err(err(line_no, "property before any element".into()));
                }
                let ty = words.next().unwrap_or("");
                if !in_vertex {
                    // Properties of an empty element take no bytes.
                    continue;
                }
                if ty == "list" {
                    return Err(err(
                        line_no,
                        "foreign layout: list property in `vertex`".into(),
                    ));
                }
                let name = words
                    .next()
                    .ok_or_else(|| err(line_no, "property line needs a type and a name".into()))?;
                let size = scalar_size(ty)
                    .ok_or_else(|| err(line_no, format!("unknown property type `{ty}`")))?;
                if vertex_props.iter().any(|(_, n, _)| n == name) {
                    return Err(err(line_no, format!("duplicate property `{name}`")));
                }
                vertex_props.push((ty.to_string(), name.to_string(), stride));
                stride += size;
            }
            "end_header" => break,
            other => return Err(err(line_no, format!("unknown header keyword `{other}`"))),
        }
    }

    if !format_seen {
        return Err(err(line_no, "no `format` line".into()));
    }
    let count = elements
        .iter()
        .find(|(n, _)| n == "vertex")
        .map(|(_, c)| *c)
        .ok_or_else(|| err(line_no, "foreign layout: no `vertex` element".into()))?;

    let mut offsets = [0usize; 14];
    for (slot, name) in offsets.iter_mut().zip(REQUIRED) {
        let (ty, _, offset) = vertex_props
            .iter()
            .find(|(_, n, _)| n == name)
            .ok_or_else(|| {
                err(
                    line_no,
                    format!("foreign layout: missing vertex property `{name}`"),
                )
            })?;
        if ty != "float" && ty != "float32" {
            return Err(err(
                line_no,
                format!("foreign layout: property `{name}` is `{ty}`, expected `float`"),
            ));
        }
        *slot = *offset;
    }
    let required: HashSet<&str> = REQUIRED.into_iter().collect();
    let unknown: Vec<&str> = vertex_props
        .iter()
        .map(|(_, n, _)| n.as_str())
        .filter(|n| {
            !required.contains(n) && !matches!(*n, "nx" | "ny" | "nz") && !n.starts_with("f_rest_")
        })
        .collect();
    if !unknown.is_empty() {
        tracing::warn!(
            file = %source.display(),
            properties = ?unknown,
            "PLY import ignores unknown vertex properties"
        );
    }
    Ok(Header {
        count,
        stride,
        offsets,
        data_offset: pos,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Lcg64;

    fn random_map(n: usize, seed: u64) -> GaussianMap {
        let mut rng = Lcg64::from_state(seed);
        let mut map = GaussianMap::new();
        for k in 0..n {
            let mut r = || rng.uniform_f32();
            let g = Gaussian {
                mean: [10.0 * r() - 5.0, 10.0 * r() - 5.0, 30.0 * r()],
                rotation_wxyz: [r() + 0.1, r() - 0.5, r() - 0.5, r() - 0.5],
                log_scale: [-6.0 * r(), -6.0 * r(), -6.0 * r()],
                opacity_logit: 8.0 * r() - 4.0,
                color: [r(), r(), r()],
            };
            map.push(g, k as u32 % 5).unwrap();
        }
        map
    }

    fn encode(map: &GaussianMap) -> Vec<u8> {
        let mut buf = Vec::new();
        write_ply(map, &mut buf).unwrap();
        buf
    }

    /// A header with the given property lines, then `records` of raw little-endian f32 values.
    fn custom_ply(props: &[&str], records: &[Vec<f32>], format: &str) -> Vec<u8> {
        let mut text = format!(
            "ply\nformat {format} 1.0\nelement vertex {}\n",
            records.len()
        );
        for p in props {
            text.push_str(&format!("property {p}\n"));
        }
        text.push_str("end_header\n");
        let mut bytes = text.into_bytes();
        for r in records {
            for v in r {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        bytes
    }

    fn parse_err(bytes: &[u8]) -> String {
        read_ply(bytes, Path::new("test.ply"))
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn round_trip_through_a_file() {
        let map = random_map(500, 3);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.ply");
        save_ply(&map, &path).unwrap();
        let len = std::fs::metadata(&path).unwrap().len() as usize;
        assert_eq!(len, encode(&map).len());
        let back = load_ply(&path).unwrap();
        assert_eq!(back.len(), map.len());
        assert_eq!(back.means, map.means);
        assert_eq!(back.rotations, map.rotations);
        assert_eq!(back.log_scales, map.log_scales);
        assert_eq!(back.opacity_logits, map.opacity_logits);
        let worst = map
            .colors
            .as_flattened()
            .iter()
            .zip(back.colors.as_flattened())
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        eprintln!("PLY colour round trip: worst |rgb - rgb'| = {worst:e}");
        assert!(worst <= f32::EPSILON, "colour round trip error {worst:e}");
        assert!(back.created_by_keyframe.iter().all(|&k| k == 0));
        assert!(back.observation_count.iter().all(|&k| k == 0));
    }

    #[test]
    fn layout_matches_the_3dgs_convention() {
        let mut map = GaussianMap::new();
        map.push(
            Gaussian {
                mean: [1.0, 2.0, 3.0],
                rotation_wxyz: [0.5, 0.1, 0.2, 0.3],
                log_scale: [-1.0, -2.0, -3.0],
                opacity_logit: 0.25,
                color: [0.5, 1.0, 0.0],
            },
            0,
        )
        .unwrap();
        let bytes = encode(&map);
        let text = String::from_utf8_lossy(&bytes);
        let header_end = text.find("end_header\n").unwrap() + "end_header\n".len();
        for name in PLY_PROPERTIES {
            assert!(text.contains(&format!("property float {name}\n")));
        }
        let values: Vec<f32> = bytes[header_end..]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        assert_eq!(values.len(), 17);
        assert_eq!(values[..6], [1.0, 2.0, 3.0, 0.0, 0.0, 0.0]);
        assert_eq!(values[6], 0.0);
        assert!((f64::from(values[7]) - 0.5 / SH_C0).abs() < 1e-6);
        assert!((f64::from(values[8]) + 0.5 / SH_C0).abs() < 1e-6);
        assert_eq!(values[9..], [0.25, -1.0, -2.0, -3.0, 0.5, 0.1, 0.2, 0.3]);
    }

    #[test]
    fn empty_map_round_trips() {
        let back = read_ply(&encode(&GaussianMap::new()), Path::new("e.ply")).unwrap();
        assert!(back.is_empty());
    }

    #[test]
    fn truncated_files_are_errors() {
        let bytes = encode(&random_map(4, 1));
        let err = parse_err(&bytes[..bytes.len() - 1]);
        assert!(
            err.contains("truncated") && err.contains("test.ply"),
            "{err}"
        );
        let header_len = String::from_utf8_lossy(&bytes).find("end_header").unwrap();
        let err = parse_err(&bytes[..header_len]);
        assert!(err.contains("no `end_header`"), "{err}");
        let mut long = bytes.clone();
        long.push(0);
        assert!(parse_err(&long).contains("unexpected bytes"));
        // A huge declared count with no data is refused before any allocation.
        let huge = String::from_utf8_lossy(&bytes).replace(
            "element vertex 4",
            &format!("element vertex {}", usize::MAX / 8),
        );
        let err = parse_err(huge.as_bytes());
        assert!(
            err.contains("overflow") || err.contains("truncated"),
            "{err}"
        );
    }

    #[test]
    fn foreign_layouts_are_errors() {
        // A coloured point cloud.
        let pc = custom_ply(
            &["float x", "float y", "float z", "uchar red"],
            &[],
            "binary_little_endian",
        );
        let err = parse_err(&pc);
        assert!(err.contains("missing vertex property `rot_0`"), "{err}");
        // Right names, wrong type.
        let mut props: Vec<String> = PLY_PROPERTIES
            .iter()
            .map(|n| format!("float {n}"))
            .collect();
        props[9] = "double opacity".into();
        let refs: Vec<&str> = props.iter().map(String::as_str).collect();
        let err = parse_err(&custom_ply(&refs, &[], "binary_little_endian"));
        assert!(err.contains("`opacity` is `double`"), "{err}");
        // A mesh.
        let mesh = b"ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n";
        assert!(parse_err(mesh).contains("element `face`"));
        assert!(parse_err(b"solid cube\n").contains("not a PLY"));
        let ascii = String::from_utf8_lossy(&encode(&random_map(1, 2)))
            .replace("binary_little_endian", "ascii")
            .into_bytes();
        assert!(parse_err(&ascii).contains("ASCII"));
        let be = custom_ply(&refs, &[], "binary_big_endian");
        assert!(parse_err(&be).contains("big-endian"));
        let list = b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty list uchar float x\nend_header\n";
        assert!(parse_err(list).contains("list property"));
    }

    #[test]
    fn non_finite_and_invalid_values_are_errors() {
        let props: Vec<String> = PLY_PROPERTIES
            .iter()
            .map(|n| format!("float {n}"))
            .collect();
        let refs: Vec<&str> = props.iter().map(String::as_str).collect();
        let good = vec![
            0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, 0.0, -2.0, -2.0, -2.0, 1.0, 0.0, 0.0, 0.0,
        ];
        let mut nan = good.clone();
        nan[11] = f32::NAN;
        let err = parse_err(&custom_ply(
            &refs,
            &[good.clone(), nan],
            "binary_little_endian",
        ));
        assert!(err.contains("vertex 1") && err.contains("scale_1"), "{err}");
        let mut zero_q = good.clone();
        zero_q[13] = 0.0;
        let err = parse_err(&custom_ply(&refs, &[zero_q], "binary_little_endian"));
        assert!(
            err.contains("vertex 0") && err.contains("degenerate"),
            "{err}"
        );
    }

    #[test]
    fn extra_properties_are_skipped_in_any_order() {
        // A 3DGS degree-1 file with a different property order and an unknown uchar property.
        let mut props = vec![
            "float rot_3",
            "float rot_2",
            "float rot_1",
            "float rot_0",
            "uchar tag",
            "float x",
            "float y",
            "float z",
            "float nx",
            "float ny",
            "float nz",
            "float f_dc_0",
            "float f_dc_1",
            "float f_dc_2",
        ];
        let rest: Vec<String> = (0..9).map(|k| format!("float f_rest_{k}")).collect();
        props.extend(rest.iter().map(String::as_str));
        props.extend([
            "float opacity",
            "float scale_0",
            "float scale_1",
            "float scale_2",
        ]);
        let mut text =
            "ply\nformat binary_little_endian 1.0\ncomment from elsewhere\nelement vertex 1\n"
                .to_string();
        for p in &props {
            text.push_str(&format!("property {p}\n"));
        }
        text.push_str("element face 0\nproperty list uchar int vertex_indices\nend_header\n");
        let mut bytes = text.into_bytes();
        let mut put = |v: f32| bytes.extend_from_slice(&v.to_le_bytes());
        for v in [0.4, 0.3, 0.2, 0.9] {
            put(v);
        }
        // The uchar, then everything else.
        let mut rest_bytes = vec![7u8];
        for v in [1.0f32, 2.0, 3.0, 0.0, 0.0, 0.0, 0.0, 1.0, -1.0] {
            rest_bytes.extend_from_slice(&v.to_le_bytes());
        }
        for _ in 0..9 {
            rest_bytes.extend_from_slice(&5.0f32.to_le_bytes());
        }
        for v in [-0.5f32, -1.0, -2.0, -3.0] {
            rest_bytes.extend_from_slice(&v.to_le_bytes());
        }
        bytes.extend_from_slice(&rest_bytes);
        let map = read_ply(&bytes, Path::new("other.ply")).unwrap();
        let g = map.get(0).unwrap();
        assert_eq!(g.mean, [1.0, 2.0, 3.0]);
        assert_eq!(g.rotation_wxyz, [0.9, 0.2, 0.3, 0.4]);
        assert_eq!(g.log_scale, [-1.0, -2.0, -3.0]);
        assert_eq!(g.opacity_logit, -0.5);
        assert_eq!(g.color[0], 0.5);
        assert!((f64::from(g.color[1]) - (0.5 + SH_C0)).abs() < 1e-7);
    }

    #[test]
    fn invalid_map_is_not_written() {
        let mut map = random_map(3, 9);
        map.opacity_logits[1] = f32::NAN;
        let mut buf = Vec::new();
        assert!(write_ply(&map, &mut buf).is_err());
        assert!(buf.is_empty());
    }
}
