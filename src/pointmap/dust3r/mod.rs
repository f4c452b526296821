//! The DUSt3R / MASt3R pointmap source (feature `onnx`): the network exported to ONNX and run
//! through ONNX Runtime, as the reference implementation calls it (a symmetric pair, the
//! reference view by confidence, reciprocal 3D matches), with every returned point in a's camera
//! frame.
//!
//! # Models
//! Two exports are accepted; the README explains how to produce them.
//! - **Single graph**: inputs `img1`, `img2` f32 `[1, 3, H, W]` (and optionally `true_shape1`,
//!   `true_shape2` int64 `[1, 2]` = `(H, W)`), outputs `pts3d1`, `pts3d2` f32 `[1, H, W, 3]` and
//!   `conf1`, `conf2` f32 `[1, H, W]`. As in DUSt3R, **both** pointmaps are in image 1's camera
//!   frame (`pts3d2` is DUSt3R's `pts3d_in_other_view`) and the confidences are `1 + exp(.)`.
//! - **Split**: an encoder with input `img` (and optionally `true_shape`) whose every output `X`
//!   (DUSt3R: the patch features and the RoPE patch positions) the decoder+head takes as `X1` and
//!   `X2`, plus optionally `true_shape1` / `true_shape2`; the decoder's outputs are the four
//!   above. Each frame is encoded once: the shared frame of consecutive pairs is taken from a
//!   cache keyed by frame id.
//!
//! H and W may be dynamic; static ones must equal the preprocessed size. Every other input, a
//! missing one, a wrong type or rank, and outputs of the wrong size at run time are errors
//! naming the model and the port.
//!
//! # Preprocessing
//! As DUSt3R's `load_images` at size 512 (`preprocess`): long side to 512, centre crop to
//! multiples of 16, `(x - 0.5) / 0.5`; grey frames are replicated to RGB; the resize is the
//! crate's area filter (DUSt3R uses PIL's LANCZOS). **Wide images**: DUSt3R's 512 models were
//! trained at 512x384 ... 512x160, i.e. aspects up to 3.2 : 1, but a KITTI frame (1226x370)
//! would become 512x144 (3.56 : 1). The policy is to crop first: a frame wider than
//! `max_aspect : 1` (default 3.2) loses equal strips left and right until it is not (KITTI: 21
//! columns each side, then 512x160 exactly); taller frames likewise lose rows. Pixels in the
//! strips get no points (dense confidence 0) and no correspondences.
//!
//! # The pair
//! Both orderings run, `(a, b)` and `(b, a)`. As DUSt3R's `PairViewer`, the run whose product of
//! mean confidences (over both of its outputs) is larger is the **reference**: its two
//! pointmaps share its first view's frame and give the matches (reciprocal nearest neighbours in
//! 3D among pixels with confidence >= `min_confidence`, DUSt3R's 3, within twice the median
//! point spacing). When the reference is `(b, a)` its points are in b's frame; they are brought
//! into a's frame by the similarity aligning a's points of the `(b, a)` run to a's points of
//! the `(a, b)` run (Umeyama over confident pixels), of which only the rotation and the
//! translation divided by the scale are applied, so the reference run's geometry and scale
//! stand (`align::frame_change`). This replaces the PnP the reference code runs for the same
//! purpose: both runs already predict a dense pointmap of view a.
//!
//! # Intrinsics
//! - [`IntrinsicsMode::Known`] (default): a's depth (z in a's frame) is unprojected with the
//!   frame's calibrated intrinsics carried to the network image (crop, scale, crop), so the
//!   points lie exactly on the pixels' calibrated rays.
//! - [`IntrinsicsMode::EstimatedFocal`] (the paper): the focal estimated from a's pointmap with
//!   the principal point at the network image's centre (DUSt3R's Weiszfeld estimate,
//!   `align::weiszfeld_focal`; DUSt3R puts that centre at `(W/2, H/2)`, here it is the
//!   geometric centre `((W-1)/2, (H-1)/2)` of our pixel-centre convention).
//!
//! # Output
//! Correspondences: network pixels of a and b mapped back to frame pixels, a's point in a's
//! frame at an arbitrary scale, confidence `1 - 1/min(c_a, c_b)` of the raw confidences (0 at
//! DUSt3R's floor of 1, 2/3 at its threshold 3), no track id. Dense (when enabled): for every
//! pixel of frame a, the depth and confidence interpolated bilinearly from the network grid and
//! the point on that pixel's ray (as the mode above defines the ray); pixels outside the
//! network image's footprint have confidence 0 and NaN points. No [`super::RelativeMotion`] is
//! reported (run PnP on the correspondences).

mod align;
mod preprocess;
mod session;

use std::path::PathBuf;

use self::align::{frame_change, median_step, point, reciprocal_matches, weiszfeld_focal};
use self::preprocess::{InputGeometry, PreprocessParams, Preprocessor};
use self::session::Network;
use super::{Correspondence, DensePointmap, PairPointmap, PointmapFrame, PointmapSource};
use crate::error::{Error, Result};
use crate::geometry::Intrinsics;
use crate::onnx::OnnxConfig;

/// Which export to load (module docs).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Dust3rModel {
    /// One graph `(img1, img2) -> (pts3d1, conf1, pts3d2, conf2)`.
    Single(PathBuf),
    /// Encoder and decoder+head.
    Split {
        /// The encoder (`img` -> features, positions).
        encoder: PathBuf,
        /// The decoder and heads.
        decoder: PathBuf,
    },
}

/// How a's points are placed on pixel rays (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum IntrinsicsMode {
    /// The frame's calibrated intrinsics, resized with the image (default).
    #[default]
    Known,
    /// The paper's: a focal estimated from the pointmap, principal point at the centre.
    EstimatedFocal,
}

/// Settings of [`Dust3rOnnx`].
#[derive(Debug, Clone, PartialEq)]
pub struct Dust3rConfig {
    /// The model files.
    pub model: Dust3rModel,
    /// Runtime library, execution provider, threads.
    pub onnx: OnnxConfig,
    /// Long side of the network image (DUSt3R 512).
    pub long_side: usize,
    /// Patch size the network image is cropped to multiples of (DUSt3R 16).
    pub patch_size: usize,
    /// Widest (and tallest) aspect the network sees; wider frames are cropped (module docs).
    pub max_aspect: f64,
    /// How a's points are placed on pixel rays.
    pub intrinsics: IntrinsicsMode,
    /// Raw confidence (`1 + exp`) a pixel needs to be matched or used for the frame change
    /// (DUSt3R's 3).
    pub min_confidence: f32,
    /// Every `match_stride`-th pixel of a is a match candidate (1: all).
    pub match_stride: usize,
    /// Also return the dense pointmap of frame a.
    pub dense: bool,
}

impl Dust3rConfig {
    /// DUSt3R's 512 settings for `model`.
    pub fn new(model: Dust3rModel) -> Self {
        Self {
            model,
            onnx: OnnxConfig::default(),
            long_side: 512,
            patch_size: 16,
            max_aspect: 3.2,
            intrinsics: IntrinsicsMode::Known,
            min_confidence: 3.0,
            match_stride: 1,
            dense: true,
        }
    }

    /// Checks every field; errors name it.
    pub fn validate(&self) -> Result<()> {
        if self.patch_size < 2 || !self.patch_size.is_multiple_of(2) {
            return Err(Error::invalid(
                "dust3r.patch_size",
                format!("{} is not an even size >= 2", self.patch_size),
            ));
        }
        if self.long_side < self.patch_size {
            return Err(Error::invalid(
                "dust3r.long_side",
                format!(
                    "{} is below the patch size {}",
                    self.long_side, self.patch_size
                ),
            ));
        }
        if !(self.max_aspect.is_finite() && self.max_aspect >= 1.0) {
            return Err(Error::invalid(
                "dust3r.max_aspect",
                format!("{} is not a finite value >= 1", self.max_aspect),
            ));
        }
        if !self.min_confidence.is_finite() {
            return Err(Error::invalid("dust3r.min_confidence", "must be finite"));
        }
        if self.match_stride == 0 {
            return Err(Error::invalid("dust3r.match_stride", "must be >= 1"));
        }
        Ok(())
    }

    fn preprocess(&self) -> PreprocessParams {
        PreprocessParams {
            long_side: self.long_side,
            patch_size: self.patch_size,
            max_aspect: self.max_aspect,
        }
    }
}

/// What the last pair decided, for logs and tests.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dust3rPairInfo {
    /// True when the run `(a, b)` was the reference (its points were already in a's frame):
    /// when its confidence product is the larger, or the runs could not be aligned.
    pub reference_is_a: bool,
    /// Products of mean confidences of the runs `(a, b)` and `(b, a)`.
    pub confidence_ab: f64,
    /// See `confidence_ab`.
    pub confidence_ba: f64,
    /// Network image `(width, height)`.
    pub network_size: (usize, usize),
    /// Focal (network pixels) of a's rays: the resized calibrated one in `Known` mode, the
    /// estimate in `EstimatedFocal` mode.
    pub focal_network_px: f64,
}

/// The DUSt3R/MASt3R ONNX source (module docs).
#[derive(Debug)]
pub struct Dust3rOnnx {
    config: Dust3rConfig,
    network: Network,
    preprocessor: Option<Preprocessor>,
    last_info: Option<Dust3rPairInfo>,
}

impl Dust3rOnnx {
    /// Loads and checks the model(s) (module docs for the contract).
    pub fn new(config: Dust3rConfig) -> Result<Self> {
        config.validate()?;
        let network = match &config.model {
            Dust3rModel::Single(path) => Network::single(path, &config.onnx)?,
            Dust3rModel::Split { encoder, decoder } => {
                Network::split(encoder, decoder, &config.onnx)?
            }
        };
        Ok(Self {
            config,
            network,
            preprocessor: None,
            last_info: None,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &Dust3rConfig {
        &self.config
    }

    /// What the last successful pair decided.
    pub fn last_pair_info(&self) -> Option<Dust3rPairInfo> {
        self.last_info
    }

    /// The preprocessor for frames of `width x height`, checked against a static model size.
    fn preprocessor(&mut self, width: usize, height: usize) -> Result<&Preprocessor> {
        let fits = self
            .preprocessor
            .as_ref()
            .is_some_and(|p| (p.geometry().x.input, p.geometry().y.input) == (width, height));
        if !fits {
            let geometry = InputGeometry::new(width, height, &self.config.preprocess())?;
            if let Some(fixed) = self.network.static_size()
                && fixed != geometry.network_size()
            {
                return Err(Error::size_mismatch(
                    format!(
                        "dust3r network image for {width}x{height} frames (the model's input \
                         is static; export it with dynamic H, W or at the preprocessed size)"
                    ),
                    format!("{}x{}", fixed.0, fixed.1),
                    format!(
                        "{}x{}",
                        geometry.network_size().0,
                        geometry.network_size().1
                    ),
                ));
            }
            // Encodings cached for the old size are useless now.
            self.network.clear_cache();
            self.preprocessor = Some(Preprocessor::new(geometry)?);
        }
        self.preprocessor
            .as_ref()
            .ok_or_else(|| Error::InvalidState("dust3r: preprocessor missing".into()))
    }
}

fn mean(v: &[f32]) -> f64 {
    v.iter().map(|&c| f64::from(c)).sum::<f64>() / v.len().max(1) as f64
}

/// `1 - 1/c` of a raw DUSt3R confidence, 0 below its floor of 1.
fn unit_confidence(c: f32) -> f32 {
    if c > 1.0 { 1.0 - 1.0 / c } else { 0.0 }
}

/// Bilinear sample of a row-major `w x h` grid at `(x, y)` (inside `[0, w-1] x [0, h-1]`).
fn bilinear(grid: &[f32], w: usize, h: usize, x: f64, y: f64) -> f64 {
    let (x0, y0) = (
        (x.floor() as usize).min(w - 1),
        (y.floor() as usize).min(h - 1),
    );
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let g = |xx: usize, yy: usize| f64::from(grid[yy * w + xx]);
    (1.0 - fy) * ((1.0 - fx) * g(x0, y0) + fx * g(x1, y0))
        + fy * ((1.0 - fx) * g(x0, y1) + fx * g(x1, y1))
}

impl PointmapSource for Dust3rOnnx {
    fn pair(&mut self, a: &PointmapFrame<'_>, b: &PointmapFrame<'_>) -> Result<PairPointmap> {
        if a.id == b.id {
            return Err(Error::invalid(
                format!("pointmap pair ({} -> {})", a.id, b.id),
                "a frame cannot be paired with itself (same id)",
            ));
        }
        a.validate("a")?;
        b.validate("b")?;
        let size = (a.image.width(), a.image.height());
        if (b.image.width(), b.image.height()) != size {
            return Err(Error::size_mismatch(
                format!(
                    "dust3r pair ({} -> {}): frame b against frame a",
                    a.id, b.id
                ),
                format!("{}x{}", size.0, size.1),
                format!("{}x{}", b.image.width(), b.image.height()),
            ));
        }
        let t0 = std::time::Instant::now();
        let cfg = self.config.clone();
        let pre = self.preprocessor(size.0, size.1)?;
        let geom = *pre.geometry();
        let (img_a, img_b) = (pre.apply(a.image)?, pre.apply(b.image)?);
        let (w, h) = geom.network_size();
        let (ab, ba) = self
            .network
            .symmetric((a.id, &img_a), (b.id, &img_b), (w, h))?;

        let preprocess_and_network_ms = t0.elapsed().as_secs_f64() * 1e3;
        // The reference run (PairViewer: product of the mean confidences of its two outputs).
        let confidence_ab = mean(&ab.conf1) * mean(&ab.conf2);
        let confidence_ba = mean(&ba.conf1) * mean(&ba.conf2);
        // When (b, a) is the reference, its points go to a's frame (module docs). Without enough
        // confident pixels to align the two runs, (a, b) stands in: a sparser or less
        // confident result, not an error.
        let to_a = if confidence_ab >= confidence_ba {
            None
        } else {
            match frame_change(
                &ba.pts2,
                &ba.conf2,
                &ab.pts1,
                &ab.conf1,
                cfg.min_confidence,
                4,
            ) {
                Ok(t) => Some(t),
                Err(Error::Degenerate { reason, .. }) => {
                    tracing::warn!(a = a.id, b = b.id, %reason, "dust3r: cannot align the runs; run (a, b) is the reference");
                    None
                }
                Err(e) => return Err(e),
            }
        };
        let reference_is_a = to_a.is_none();
        // a's points in a's frame, a's and b's points in the reference frame (for matching),
        // and their confidences.
        let (a_in_a, a_ref, b_ref, conf_a, conf_b) = match to_a {
            None => (
                ab.pts1.clone(),
                ab.pts1.as_slice(),
                ab.pts2.as_slice(),
                ab.conf1.as_slice(),
                ab.conf2.as_slice(),
            ),
            Some(to_a) => {
                let moved: Vec<f32> = (0..w * h)
                    .flat_map(|i| {
                        let p = to_a.apply(&point(&ba.pts2, i));
                        [p.x as f32, p.y as f32, p.z as f32]
                    })
                    .collect();
                (
                    moved,
                    ba.pts2.as_slice(),
                    ba.pts1.as_slice(),
                    ba.conf2.as_slice(),
                    ba.conf1.as_slice(),
                )
            }
        };

        // a's rays on the network grid.
        let k_net: Intrinsics = match cfg.intrinsics {
            IntrinsicsMode::Known => geom.network_intrinsics(&a.intrinsics)?,
            IntrinsicsMode::EstimatedFocal => {
                let pp = [(w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0];
                let f = weiszfeld_focal(&a_in_a, w, pp)?;
                Intrinsics::new(f, f, pp[0], pp[1], w as u32, h as u32)?
            }
        };
        let depth_a: Vec<f32> = (0..w * h).map(|i| a_in_a[3 * i + 2]).collect();
        let point_at = |x: f64, y: f64, z: f64| -> [f64; 3] {
            let p = k_net.unproject(&nalgebra::Vector2::new(x, y), z);
            [p.x, p.y, p.z]
        };

        let mut out = PairPointmap::default();
        let radius = median_step(a_ref, conf_a, w, cfg.min_confidence).map_or(0.0, |s| 2.0 * s);
        let matches = reciprocal_matches(
            a_ref,
            conf_a,
            b_ref,
            conf_b,
            cfg.min_confidence,
            radius,
            cfg.match_stride,
        );
        out.correspondences = matches
            .iter()
            .filter(|&&(i, _)| depth_a[i] > 0.0)
            .map(|&(i, j)| {
                let (xa, ya) = ((i % w) as f64, (i / w) as f64);
                let (xb, yb) = ((j % w) as f64, (j / w) as f64);
                Correspondence {
                    pixel_a: geom.to_input(xa, ya),
                    pixel_b: geom.to_input(xb, yb),
                    point_a: Some(point_at(xa, ya, f64::from(depth_a[i]))),
                    confidence: unit_confidence(conf_a[i].min(conf_b[j])),
                    track_id: None,
                }
            })
            .collect();

        if cfg.dense {
            let (fw, fh) = size;
            let mut points_a = Vec::with_capacity(fw * fh);
            let mut confidence = Vec::with_capacity(fw * fh);
            let inside = |c: f64, n: usize| c >= 0.0 && c <= (n - 1) as f64;
            for v in 0..fh {
                for u in 0..fw {
                    let [x, y] = geom.to_network(u as f64, v as f64);
                    let z = if inside(x, w) && inside(y, h) {
                        bilinear(&depth_a, w, h, x, y)
                    } else {
                        f64::NAN
                    };
                    if z > 0.0 {
                        let p = point_at(x, y, z);
                        points_a.push([p[0] as f32, p[1] as f32, p[2] as f32]);
                        confidence.push(unit_confidence(bilinear(conf_a, w, h, x, y) as f32));
                    } else {
                        points_a.push([f32::NAN; 3]);
                        confidence.push(0.0);
                    }
                }
            }
            out.dense = Some(DensePointmap {
                width: fw,
                height: fh,
                points_a,
                confidence,
            });
        }
        let info = Dust3rPairInfo {
            reference_is_a,
            confidence_ab,
            confidence_ba,
            network_size: (w, h),
            focal_network_px: k_net.fx,
        };
        tracing::debug!(
            a = a.id,
            b = b.id,
            ?info,
            preprocess_and_network_ms,
            total_ms = t0.elapsed().as_secs_f64() * 1e3,
            matches = out.correspondences.len(),
            "pointmap dust3r pair"
        );
        self.last_info = Some(info);
        Ok(out)
    }

    fn provides_dense(&self) -> bool {
        true
    }

    /// The pair run with dense output on; the pair itself keeps no state but the encoder cache
    /// (which `(k, k-1)` after `(k-1, k)` reuses) and the last pair's info, which stays the
    /// tracking pair's.
    fn dense_pointmap(
        &mut self,
        a: &PointmapFrame<'_>,
        b: &PointmapFrame<'_>,
    ) -> Result<Option<DensePointmap>> {
        let (dense, info) = (self.config.dense, self.last_info);
        self.config.dense = true;
        let out = self.pair(a, b);
        self.config.dense = dense;
        self.last_info = info;
        Ok(out?.dense)
    }

    fn name(&self) -> &str {
        "dust3r"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_validation_names_the_field() {
        let base = Dust3rConfig::new(Dust3rModel::Single("m.onnx".into()));
        assert!(base.validate().is_ok());
        let mut c = base.clone();
        c.patch_size = 15;
        assert!(
            matches!(c.validate(), Err(Error::InvalidInput { what, .. }) if what == "dust3r.patch_size")
        );
        let mut c = base.clone();
        c.max_aspect = 0.5;
        assert!(
            matches!(c.validate(), Err(Error::InvalidInput { what, .. }) if what == "dust3r.max_aspect")
        );
        let mut c = base;
        c.match_stride = 0;
        assert!(c.validate().is_err());
    }

    #[test]
    fn confidence_mapping_and_bilinear_sampling() {
        assert_eq!(unit_confidence(0.5), 0.0);
        assert!((unit_confidence(3.0) - 2.0 / 3.0).abs() < 1e-6);
        // Bilinear reproduces a linear function.
        let (w, h) = (5, 4);
        let g: Vec<f32> = (0..w * h)
            .map(|i| (2 * (i % w) + 3 * (i / w)) as f32)
            .collect();
        let v = bilinear(&g, w, h, 2.25, 1.5);
        assert!((v - (2.0 * 2.25 + 3.0 * 1.5)).abs() < 1e-9);
        assert!((bilinear(&g, w, h, 4.0, 3.0) - 17.0).abs() < 1e-9);
    }
}
