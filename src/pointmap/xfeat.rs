//! The XFeat pointmap source (feature `onnx`): learned keypoints and descriptors from the XFeat
//! network (Potje et al., "XFeat: Accelerated Features for Lightweight Image Matching", CVPR
//! 2024) run through ONNX Runtime, mutual-nearest-neighbour matches linked over consecutive
//! frames into persistent tracks, then the geometric source's two-view stage
//! (`super::geometric::two_view`: 5-point RANSAC, triangulation, confidences).
//!
//! # The model
//! The export of the authors' repository (`../shared/models/README.md`): input `input`
//! `[1, 3, S, S]` RGB (the network normalises internally, so [0, 1] is fine), outputs
//! `output` `[1, 64, S/8, S/8]` descriptors, `1266` `[1, 65, S/8, S/8]` keypoint logits (the 64
//! positions of each 8x8 cell plus a dustbin) and `266` `[1, 1, S/8, S/8]` reliability. The
//! output names are configurable ([`XFeatOutputs`]) because they are graph-internal numbers of
//! that export.
//!
//! # Letterbox
//! The export has a fixed square input, so a frame is resized (area filter, aspect kept) until
//! its long side is `S` and padded with zeros below / right. Keypoints within
//! [`XFeatConfig::padding_margin_px`] network pixels of the padding are dropped: the step from
//! image to padding is a strong, motion-independent edge. Positions map back to frame pixels with
//! the resampler's half-pixel convention, `u = (x + 0.5) / s - 0.5`.
//!
//! # Keypoints (as XFeat's `detectAndCompute`)
//! Softmax over the 65 channels, dustbin dropped, the 64 channels pixel-shuffled to an `S x S`
//! heatmap; local maxima over a `(2r + 1)^2` window above `detection_threshold`; score = heatmap
//! (nearest) x reliability (bilinear); the `top_k` best. Descriptors: the L2-normalised dense
//! map sampled bilinearly (XFeat samples bicubically) at the keypoint, L2-normalised again. The
//! sparse sampling uses XFeat's grid convention: keypoint `x` of an `S`-pixel image sits at
//! feature coordinate `x (S/8) / (S - 1) - 1/2`.
//!
//! # Tracks
//! The keypoints of the last frame b are kept with their track ids. In `pair(a, b)` with `a` that
//! frame, a mutual match `i <-> j` with cosine similarity at least `min_cosine_similarity` that
//! the two-view stage keeps passes `a`'s id on to `b`'s keypoint `j`; every other keypoint of b
//! starts a new track. Ids are never reused. Any other `a` is detected afresh with new ids.

use std::path::PathBuf;

use nalgebra::Vector2;
use rayon::prelude::*;

use super::geometric::{TwoViewConfig, two_view};
use super::{PairPointmap, PointmapFrame, PointmapSource};
use crate::error::{Error, Result};
use crate::imgproc::ImageF32;
use crate::imgproc::resample::AreaResampler;
use crate::onnx::{ElementType, HostTensor, OnnxConfig, OnnxModel};

/// Output names of the XFeat export.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct XFeatOutputs {
    /// Dense descriptors `[1, 64, S/8, S/8]`.
    pub descriptors: String,
    /// Keypoint logits `[1, 65, S/8, S/8]`.
    pub keypoint_logits: String,
    /// Reliability `[1, 1, S/8, S/8]`.
    pub reliability: String,
}

impl Default for XFeatOutputs {
    fn default() -> Self {
        // The names of verlab/accelerated_features' ONNX export (../shared/models/README.md).
        Self {
            descriptors: "output".into(),
            keypoint_logits: "1266".into(),
            reliability: "266".into(),
        }
    }
}

/// Settings of [`XFeat`].
#[derive(Debug, Clone, PartialEq)]
pub struct XFeatConfig {
    /// The ONNX model file (never bundled: tests use `../shared/models/xfeat.onnx`).
    pub model: PathBuf,
    /// Name of the image input.
    pub input: String,
    /// Names of the outputs.
    pub outputs: XFeatOutputs,
    /// Runtime library, execution provider, threads.
    pub onnx: OnnxConfig,
    /// Keypoints kept per frame (XFeat's default 4096).
    pub top_k: usize,
    /// Smallest heatmap value of a keypoint (XFeat's default 0.05).
    pub detection_threshold: f32,
    /// Non-maximum suppression radius `r`, network pixels (XFeat's kernel 5: `r = 2`).
    pub nms_radius: usize,
    /// Keypoints closer than this to the zero padding (network pixels) are dropped.
    pub padding_margin_px: usize,
    /// Smallest cosine similarity of a mutual match (XFeat's `min_cossim` 0.82).
    pub min_cosine_similarity: f32,
    /// The two-view stage (shared with the geometric source).
    pub two_view: TwoViewConfig,
}

impl XFeatConfig {
    /// The defaults above for the model at `model`.
    pub fn new(model: impl Into<PathBuf>) -> Self {
        Self {
            model: model.into(),
            input: "input".into(),
            outputs: XFeatOutputs::default(),
            onnx: OnnxConfig::default(),
            top_k: 4096,
            detection_threshold: 0.05,
            nms_radius: 2,
            padding_margin_px: 8,
            min_cosine_similarity: 0.82,
            two_view: Self::default_two_view(),
        }
    }

    /// The geometric source's two-view settings with the pixel tolerances doubled: XFeat
    /// localises keypoints to a network pixel, and the letterbox makes that about two frame
    /// pixels on a KITTI-like frame (1226 px wide into 640), where KLT tracks are sub-pixel.
    pub fn default_two_view() -> TwoViewConfig {
        let mut t = TwoViewConfig::default();
        t.essential.threshold_px = 2.0;
        t.max_reprojection_px = 3.0;
        t.confidence_sigma_px = 2.0;
        t
    }

    /// Checks every field; errors name it.
    pub fn validate(&self) -> Result<()> {
        if self.top_k == 0 {
            return Err(Error::invalid("xfeat.top_k", "must be >= 1"));
        }
        if !(self.detection_threshold.is_finite() && (0.0..1.0).contains(&self.detection_threshold))
        {
            return Err(Error::invalid(
                "xfeat.detection_threshold",
                format!("{} is not in [0, 1)", self.detection_threshold),
            ));
        }
        if !(self.min_cosine_similarity.is_finite()
            && (-1.0..=1.0).contains(&self.min_cosine_similarity))
        {
            return Err(Error::invalid(
                "xfeat.min_cosine_similarity",
                format!("{} is not in [-1, 1]", self.min_cosine_similarity),
            ));
        }
        self.two_view.validate("xfeat.two_view")
    }
}

/// Keypoints of one frame with unit descriptors.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Keypoints {
    /// Positions in frame pixels (pixel centre of the top-left pixel at (0, 0)).
    pub positions: Vec<[f32; 2]>,
    /// Detection scores (heatmap x reliability), descending.
    pub scores: Vec<f32>,
    /// Row-major `positions.len() x dim` unit descriptors.
    pub descriptors: Vec<f32>,
    /// Descriptor length (64 for XFeat).
    pub dim: usize,
}

impl Keypoints {
    /// Number of keypoints.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// True when there are none.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    fn descriptor(&self, i: usize) -> &[f32] {
        &self.descriptors[i * self.dim..(i + 1) * self.dim]
    }
}

/// Mutual nearest neighbours of `a` and `b` by cosine similarity (dot product of the unit
/// descriptors), keeping pairs with similarity at least `min_cosine`: `(i, j, similarity)` with
/// `j` the best of `i` in `b` and `i` the best of `j` in `a`. Errors when the descriptor lengths
/// differ.
pub fn mutual_matches(
    a: &Keypoints,
    b: &Keypoints,
    min_cosine: f32,
) -> Result<Vec<(usize, usize, f32)>> {
    if a.dim != b.dim && !a.is_empty() && !b.is_empty() {
        return Err(Error::size_mismatch(
            "xfeat descriptor length",
            a.dim,
            b.dim,
        ));
    }
    if a.is_empty() || b.is_empty() {
        return Ok(Vec::new());
    }
    let best = |from: &Keypoints, to: &Keypoints| -> Vec<(usize, f32)> {
        (0..from.len())
            .into_par_iter()
            .map(|i| {
                let d = from.descriptor(i);
                let mut best = (usize::MAX, f32::NEG_INFINITY);
                for j in 0..to.len() {
                    let s: f32 = d.iter().zip(to.descriptor(j)).map(|(x, y)| x * y).sum();
                    if s > best.1 {
                        best = (j, s);
                    }
                }
                best
            })
            .collect()
    };
    let ab = best(a, b);
    let ba = best(b, a);
    Ok(ab
        .iter()
        .enumerate()
        .filter_map(|(i, &(j, s))| {
            (ba.get(j).is_some_and(|&(back, _)| back == i) && s >= min_cosine).then_some((i, j, s))
        })
        .collect())
}

/// The letterbox of a frame into the square network input (module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Letterbox {
    /// Network input side `S`.
    side: usize,
    /// Resized content size inside the input.
    width: usize,
    height: usize,
    /// Network pixels per frame pixel, per axis.
    scale_x: f64,
    scale_y: f64,
}

impl Letterbox {
    fn new(frame_w: usize, frame_h: usize, side: usize) -> Self {
        let s = side as f64 / frame_w.max(frame_h) as f64;
        let width = ((frame_w as f64 * s).round() as usize).clamp(1, side);
        let height = ((frame_h as f64 * s).round() as usize).clamp(1, side);
        Self {
            side,
            width,
            height,
            scale_x: width as f64 / frame_w as f64,
            scale_y: height as f64 / frame_h as f64,
        }
    }

    /// Network pixel to frame pixel.
    fn to_frame(self, x: f64, y: f64) -> [f32; 2] {
        [
            ((x + 0.5) / self.scale_x - 0.5) as f32,
            ((y + 0.5) / self.scale_y - 0.5) as f32,
        ]
    }
}

/// A frame's keypoints with their track ids, kept for the next pair.
#[derive(Debug, Clone)]
struct TrackedFrame {
    id: u64,
    size: (usize, usize),
    keypoints: Keypoints,
    track_ids: Vec<u64>,
}

/// The XFeat pointmap source (module docs).
#[derive(Debug)]
pub struct XFeat {
    config: XFeatConfig,
    model: OnnxModel,
    side: usize,
    last: Option<TrackedFrame>,
    next_track_id: u64,
    resampler: Option<AreaResampler>,
}

impl XFeat {
    /// Loads the model and checks its input and outputs (names, types, a square input whose
    /// side is a multiple of 8, output grids of a eighth of it). Errors name the model and port.
    pub fn new(config: XFeatConfig) -> Result<Self> {
        config.validate()?;
        let model = OnnxModel::load(&config.model, &config.onnx)?;
        let input = model.require(
            true,
            &config.input,
            ElementType::F32,
            &[Some(1), Some(3), None, None],
        )?;
        let side = match (input.dim(2), input.dim(3)) {
            (Some(h), Some(w)) if h == w && h % 8 == 0 && h >= 16 => h,
            _ => {
                return Err(Error::invalid(
                    format!(
                        "ONNX model {} input `{}`",
                        config.model.display(),
                        config.input
                    ),
                    format!(
                        "shape {:?}: the XFeat source needs a static square input whose side is \
                         a multiple of 8",
                        input.shape
                    ),
                ));
            }
        };
        let cells = Some(side / 8);
        let o = &config.outputs;
        model.require(
            false,
            &o.descriptors,
            ElementType::F32,
            &[None, None, cells, cells],
        )?;
        model.require(
            false,
            &o.keypoint_logits,
            ElementType::F32,
            &[Some(1), Some(65), cells, cells],
        )?;
        model.require(
            false,
            &o.reliability,
            ElementType::F32,
            &[None, Some(1), cells, cells],
        )?;
        Ok(Self {
            config,
            model,
            side,
            last: None,
            next_track_id: 0,
            resampler: None,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &XFeatConfig {
        &self.config
    }

    /// Side of the network's square input.
    pub fn input_side(&self) -> usize {
        self.side
    }

    /// Keypoints and descriptors of an image (grey or RGB in [0, 1]), positions in its pixels.
    pub fn detect(&mut self, image: &ImageF32) -> Result<Keypoints> {
        if image.channels() != 1 && image.channels() != 3 {
            return Err(Error::invalid(
                "xfeat image",
                format!("needs 1 or 3 channels, got {}", image.channels()),
            ));
        }
        let lb = Letterbox::new(image.width(), image.height(), self.side);
        let input = self.letterbox(image, &lb)?;
        let o = self.config.outputs.clone();
        let outs = self.model.run(
            &[(self.config.input.as_str(), &input)],
            &[&o.descriptors, &o.keypoint_logits, &o.reliability],
        )?;
        let [desc, logits, rel] = outs.as_slice() else {
            return Err(Error::Onnx("xfeat: expected three outputs".into()));
        };
        let (
            HostTensor::F32 {
                data: desc,
                shape: dshape,
            },
            HostTensor::F32 { data: logits, .. },
            HostTensor::F32 { data: rel, .. },
        ) = (desc, logits, rel)
        else {
            return Err(Error::Onnx(format!(
                "xfeat {}: outputs must be f32",
                self.model.path().display()
            )));
        };
        let cells = self.side / 8;
        let dim = dshape.get(1).copied().unwrap_or(0);
        let plane = cells * cells;
        if desc.len() != dim * plane || logits.len() != 65 * plane || rel.len() != plane || dim == 0
        {
            return Err(Error::size_mismatch(
                format!("xfeat {} outputs", self.model.path().display()),
                format!(
                    "[1, D, {cells}, {cells}], [1, 65, {cells}, {cells}], [1, 1, {cells}, {cells}]"
                ),
                format!("{} / {} / {} values", desc.len(), logits.len(), rel.len()),
            ));
        }
        Ok(self.keypoints(desc, dim, logits, rel, &lb))
    }

    /// The network input: the frame resized into the top-left of a zero `S x S` RGB tensor.
    fn letterbox(&mut self, image: &ImageF32, lb: &Letterbox) -> Result<HostTensor> {
        let fits = self.resampler.as_ref().is_some_and(|r| {
            r.input_size() == (image.width(), image.height())
                && r.output_size() == (lb.width, lb.height)
        });
        if !fits {
            self.resampler = Some(AreaResampler::new(
                image.width(),
                image.height(),
                lb.width,
                lb.height,
            )?);
        }
        let resized = match &self.resampler {
            Some(r) => r.apply(image)?,
            None => return Err(Error::InvalidState("xfeat: resampler missing".into())),
        };
        let s = self.side;
        let mut data = vec![0.0f32; 3 * s * s];
        for c in 0..3 {
            let src = resized.plane(if resized.channels() == 3 { c } else { 0 });
            let dst = &mut data[c * s * s..(c + 1) * s * s];
            for (row_src, row_dst) in src.chunks_exact(lb.width).zip(dst.chunks_exact_mut(s)) {
                row_dst[..lb.width].copy_from_slice(row_src);
            }
        }
        Ok(HostTensor::F32 {
            shape: vec![1, 3, s, s],
            data,
        })
    }

    /// Heatmap, NMS, scores, top-k and descriptors (module docs).
    fn keypoints(
        &self,
        desc: &[f32],
        dim: usize,
        logits: &[f32],
        rel: &[f32],
        lb: &Letterbox,
    ) -> Keypoints {
        let s = self.side;
        let cells = s / 8;
        let plane = cells * cells;
        // Softmax over the 65 channels of each cell, pixel-shuffled: channel 8 dy + dx of cell
        // (cx, cy) is pixel (8 cx + dx, 8 cy + dy).
        let mut heat = vec![0.0f32; s * s];
        for cell in 0..plane {
            let (cx, cy) = (cell % cells, cell / cells);
            let max = (0..65)
                .map(|c| logits[c * plane + cell])
                .fold(f32::NEG_INFINITY, f32::max);
            let sum: f32 = (0..65)
                .map(|c| (logits[c * plane + cell] - max).exp())
                .sum();
            for c in 0..64 {
                let p = (logits[c * plane + cell] - max).exp() / sum;
                heat[(8 * cy + c / 8) * s + 8 * cx + c % 8] = p;
            }
        }
        // Local maxima above the threshold, away from the padding.
        let r = self.config.nms_radius;
        let margin = self.config.padding_margin_px;
        let (w_ok, h_ok) = (
            lb.width.saturating_sub(margin),
            lb.height.saturating_sub(margin),
        );
        let mut cand: Vec<(f32, usize, usize)> = Vec::new();
        for y in 0..h_ok {
            for x in 0..w_ok {
                let v = heat[y * s + x];
                if v <= self.config.detection_threshold {
                    continue;
                }
                let (x0, x1) = (x.saturating_sub(r), (x + r).min(s - 1));
                let (y0, y1) = (y.saturating_sub(r), (y + r).min(s - 1));
                let is_max = (y0..=y1).all(|yy| (x0..=x1).all(|xx| heat[yy * s + xx] <= v));
                if is_max {
                    let score = v * sample_sparse(rel, cells, s, x as f64, y as f64);
                    cand.push((score, x, y));
                }
            }
        }
        cand.sort_by(|a, b| b.0.total_cmp(&a.0));
        cand.truncate(self.config.top_k);

        // L2-normalised dense descriptors, sampled and normalised again.
        let mut norm = vec![0.0f32; plane];
        for (cell, n) in norm.iter_mut().enumerate() {
            *n = (0..dim)
                .map(|c| desc[c * plane + cell].powi(2))
                .sum::<f32>()
                .sqrt()
                .max(1e-12);
        }
        let mut kp = Keypoints {
            positions: Vec::with_capacity(cand.len()),
            scores: Vec::with_capacity(cand.len()),
            descriptors: Vec::with_capacity(cand.len() * dim),
            dim,
        };
        let mut d = vec![0.0f32; dim];
        for &(score, x, y) in &cand {
            let taps = bilinear_taps(cells, s, x as f64, y as f64);
            for (c, v) in d.iter_mut().enumerate() {
                *v = taps
                    .iter()
                    .map(|&(cell, w)| w * desc[c * plane + cell] / norm[cell])
                    .sum();
            }
            let n = d.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
            kp.descriptors.extend(d.iter().map(|v| v / n));
            kp.positions.push(lb.to_frame(x as f64, y as f64));
            kp.scores.push(score);
        }
        kp
    }
}

/// Bilinear taps `(cell index, weight)` of the `cells x cells` grid at keypoint `(x, y)` of the
/// `s`-pixel image, under XFeat's grid convention (module docs), clamped to the grid.
fn bilinear_taps(cells: usize, s: usize, x: f64, y: f64) -> [(usize, f32); 4] {
    let to_grid =
        |p: f64| (p * cells as f64 / (s as f64 - 1.0) - 0.5).clamp(0.0, (cells - 1) as f64);
    let (gx, gy) = (to_grid(x), to_grid(y));
    let (x0, y0) = (gx.floor() as usize, gy.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(cells - 1), (y0 + 1).min(cells - 1));
    let (fx, fy) = ((gx - x0 as f64) as f32, (gy - y0 as f64) as f32);
    [
        (y0 * cells + x0, (1.0 - fx) * (1.0 - fy)),
        (y0 * cells + x1, fx * (1.0 - fy)),
        (y1 * cells + x0, (1.0 - fx) * fy),
        (y1 * cells + x1, fx * fy),
    ]
}

/// One channel of a `cells x cells` map sampled at keypoint `(x, y)` ([`bilinear_taps`]).
fn sample_sparse(map: &[f32], cells: usize, s: usize, x: f64, y: f64) -> f32 {
    bilinear_taps(cells, s, x, y)
        .iter()
        .map(|&(i, w)| w * map[i])
        .sum()
}

impl PointmapSource for XFeat {
    fn pair(&mut self, a: &PointmapFrame<'_>, b: &PointmapFrame<'_>) -> Result<PairPointmap> {
        if a.id == b.id {
            return Err(Error::invalid(
                format!("pointmap pair ({} -> {})", a.id, b.id),
                "a frame cannot be paired with itself (same id)",
            ));
        }
        if a.intrinsics != b.intrinsics {
            return Err(Error::invalid(
                format!("pointmap pair ({} -> {})", a.id, b.id),
                "the XFeat source needs one camera: the two frames' intrinsics differ",
            ));
        }
        a.validate("a")?;
        b.validate("b")?;
        let size = (a.image.width(), a.image.height());
        let frame_a = match self.last.take() {
            Some(t) if t.id == a.id && t.size == size => t,
            _ => {
                let keypoints = self.detect(a.image)?;
                let track_ids = self.fresh_ids(keypoints.len());
                TrackedFrame {
                    id: a.id,
                    size,
                    keypoints,
                    track_ids,
                }
            }
        };
        let kb = self.detect(b.image)?;
        let matches = mutual_matches(&frame_a.keypoints, &kb, self.config.min_cosine_similarity)?;
        let to_f64 = |p: [f32; 2]| Vector2::new(f64::from(p[0]), f64::from(p[1]));
        let px_a: Vec<Vector2<f64>> = matches
            .iter()
            .map(|&(i, _, _)| to_f64(frame_a.keypoints.positions[i]))
            .collect();
        let px_b: Vec<Vector2<f64>> = matches
            .iter()
            .map(|&(_, j, _)| to_f64(kb.positions[j]))
            .collect();
        let ids: Vec<u64> = matches
            .iter()
            .map(|&(i, _, _)| frame_a.track_ids[i])
            .collect();
        let (out, kept) = two_view(
            a.id,
            b.id,
            &px_a,
            &px_b,
            &ids,
            &a.intrinsics,
            &self.config.two_view,
        )?;

        let mut ids_b = vec![u64::MAX; kb.len()];
        for ((&(_, j, _), &id), keep) in matches.iter().zip(&ids).zip(&kept) {
            if *keep {
                ids_b[j] = id;
            }
        }
        for id in ids_b.iter_mut().filter(|id| **id == u64::MAX) {
            *id = self.next_track_id;
            self.next_track_id += 1;
        }
        tracing::debug!(
            a = a.id,
            b = b.id,
            keypoints_a = frame_a.keypoints.len(),
            keypoints_b = kb.len(),
            mutual = matches.len(),
            kept = kept.iter().filter(|k| **k).count(),
            "pointmap xfeat pair"
        );
        self.last = Some(TrackedFrame {
            id: b.id,
            size,
            keypoints: kb,
            track_ids: ids_b,
        });
        Ok(out)
    }

    fn name(&self) -> &str {
        "xfeat"
    }
}

impl XFeat {
    fn fresh_ids(&mut self, n: usize) -> Vec<u64> {
        let start = self.next_track_id;
        self.next_track_id += n as u64;
        (start..self.next_track_id).collect()
    }
}

#[cfg(test)]
mod tests;
