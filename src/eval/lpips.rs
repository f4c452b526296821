//! LPIPS (Zhang et al., CVPR 2018: "The Unreasonable Effectiveness of Deep Features as a
//! Perceptual Metric"), the learned perceptual distance the 3DGS SLAM papers report beside PSNR
//! and SSIM, through ONNX Runtime (cargo feature `onnx`).
//!
//! The network is a configured ONNX file; `../shared/models/lpips_alex.onnx` (LPIPS v0.1, AlexNet
//! trunk, i.e. `lpips.LPIPS(net='alex', version='0.1')`) is a validated one. The model contract
//! this module checks on load: inputs `img0`, `img1`, float32 `[N, 3, H, W]` RGB in [0, 1] (the
//! model maps to [-1, 1] itself), output `lpips`, float32 `[N]`, 0 for identical images.
//!
//! # Sizes
//! AlexNet's second max-pool needs a 3x3 window, so both sides must be at least
//! [`Lpips::MIN_SIDE`] = 31 pixels; smaller images are an [`Error::InvalidInput`] here and are
//! never handed to the runtime (the validated model answers NaN for them, other exports answer
//! garbage or crash). Images are not resized: LPIPS depends on the resolution, so full frames are
//! scored as they are.
//!
//! # Masks
//! LPIPS has no pixel mask (its features see a neighbourhood of each pixel, so a masked-out
//! region would still leak into the features around it). Callers score the full frame; the sky-
//! masked evaluation of [`crate::experiment`] reports masked PSNR only and full-frame LPIPS, as
//! the reference implementation's evaluation does.

use std::path::Path;
use std::sync::Mutex;

use crate::error::{Error, Result};
use crate::imgproc::ImageF32;
use crate::onnx::{ElementType, HostTensor, OnnxConfig, OnnxModel};

/// Input and output names of the model contract (module docs).
const INPUT_A: &str = "img0";
const INPUT_B: &str = "img1";
const OUTPUT: &str = "lpips";

/// A loaded LPIPS network (module docs). One session, shared: [`Lpips::distance`] takes
/// `&self` and serialises runs.
#[derive(Debug)]
pub struct Lpips {
    model: Mutex<OnnxModel>,
    path: std::path::PathBuf,
}

impl Lpips {
    /// The smallest image side the network accepts (module docs).
    pub const MIN_SIDE: usize = 31;

    /// Loads the model at `path` and checks its ports (`img0`, `img1`: float32 `[N, 3, H, W]`;
    /// `lpips`: float32 `[N]`). Errors: a missing file ([`Error::Io`]), no runtime
    /// ([`Error::Unsupported`]), a file ONNX Runtime rejects ([`Error::Onnx`]), or ports that
    /// differ from the contract (naming the model and the port).
    pub fn load(path: &Path, config: &OnnxConfig) -> Result<Self> {
        let model = OnnxModel::load(path, config)?;
        for input in [INPUT_A, INPUT_B] {
            model.require(true, input, ElementType::F32, &[None, Some(3), None, None])?;
        }
        model.require(false, OUTPUT, ElementType::F32, &[None])?;
        Ok(Self {
            model: Mutex::new(model),
            path: path.to_path_buf(),
        })
    }

    /// The model file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The LPIPS distance between two RGB images in [0, 1] of the same size, both sides at least
    /// [`Lpips::MIN_SIDE`] (lower = more similar; 0 for identical images). Samples are clamped to
    /// [0, 1] first, as PSNR and SSIM clamp a rendering. Errors: not 3 channels, sizes that
    /// differ or are too small, a non-finite sample ([`Error::InvalidInput`] /
    /// [`Error::SizeMismatch`]), or a non-finite result from the network ([`Error::Onnx`]).
    pub fn distance(&self, a: &ImageF32, b: &ImageF32) -> Result<f64> {
        for (img, which) in [(a, "a"), (b, "b")] {
            if img.channels() != 3 {
                return Err(Error::invalid(
                    format!("LPIPS image {which}"),
                    format!("needs RGB (3 channels), got {}", img.channels()),
                ));
            }
        }
        let dims = |i: &ImageF32| format!("{}x{}", i.width(), i.height());
        if (a.width(), a.height()) != (b.width(), b.height()) {
            return Err(Error::size_mismatch(
                "LPIPS image b against a",
                dims(a),
                dims(b),
            ));
        }
        let (w, h) = (a.width(), a.height());
        if w < Self::MIN_SIDE || h < Self::MIN_SIDE {
            return Err(Error::invalid(
                "LPIPS image size",
                format!(
                    "{w}x{h}: both sides must be at least {} pixels (AlexNet's pooling)",
                    Self::MIN_SIDE
                ),
            ));
        }
        let shape = vec![1, 3, h, w];
        let tensor = |img: &ImageF32, which: &str| -> Result<HostTensor> {
            if img.data().iter().any(|v| !v.is_finite()) {
                return Err(Error::invalid(
                    format!("LPIPS image {which}"),
                    "contains NaN or infinity",
                ));
            }
            // ImageF32 is planar, i.e. already CHW.
            Ok(HostTensor::F32 {
                shape: shape.clone(),
                data: img.data().iter().map(|v| v.clamp(0.0, 1.0)).collect(),
            })
        };
        let (ta, tb) = (tensor(a, "a")?, tensor(b, "b")?);
        let mut model = self.model.lock().unwrap_or_else(|e| e.into_inner());
        let out = model.run(&[(INPUT_A, &ta), (INPUT_B, &tb)], &[OUTPUT])?;
        let value = match out.first() {
            Some(HostTensor::F32 { shape, data }) if shape.as_slice() == [1] && data.len() == 1 => {
                f64::from(data[0])
            }
            Some(other) => {
                return Err(Error::Onnx(format!(
                    "{} output `{OUTPUT}`: expected one float32 value, got shape {:?}",
                    self.path.display(),
                    other.shape()
                )));
            }
            None => {
                return Err(Error::Onnx(format!(
                    "{} produced no output `{OUTPUT}`",
                    self.path.display()
                )));
            }
        };
        if !value.is_finite() {
            return Err(Error::Onnx(format!(
                "{} returned a non-finite LPIPS ({value}) for {w}x{h} images",
                self.path.display()
            )));
        }
        Ok(value)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_model_is_an_io_error_naming_it() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("lpips.onnx");
        match Lpips::load(&path, &OnnxConfig::default()) {
            Err(Error::Io { path: p, .. }) => assert_eq!(p, path),
            other => panic!("expected an I/O error, got {other:?}"),
        }
    }
}
