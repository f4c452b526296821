//! Running the network: the single-graph export or the split encoder / decoder+head export, for
//! the two orderings of a pair (see the [model contract in the parent module](super#models)).

use std::path::Path;

use crate::error::{Error, Result};
use crate::onnx::{ElementType, HostTensor, OnnxConfig, OnnxModel};

/// The four outputs of one run `(img1, img2)`, row-major over the network grid: `pts1` and `pts2`
/// are `H x W x 3` points of images 1 and 2 **in image 1's camera frame**, `conf1` / `conf2`
/// the raw confidences (DUSt3R: `1 + exp`, at least 1).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct RunOutput {
    pub pts1: Vec<f32>,
    pub conf1: Vec<f32>,
    pub pts2: Vec<f32>,
    pub conf2: Vec<f32>,
}

const OUTPUTS: [&str; 4] = ["pts3d1", "conf1", "pts3d2", "conf2"];

/// The network, in one of its two exports.
#[derive(Debug)]
pub(crate) enum Network {
    Single {
        model: OnnxModel,
        true_shape: bool,
    },
    Split {
        encoder: OnnxModel,
        decoder: OnnxModel,
        encoder_true_shape: bool,
        decoder_true_shape: bool,
        /// Names of the encoder outputs, each fed to the decoder as `{name}1` / `{name}2`.
        features: Vec<String>,
        /// Encoder outputs of the last two frames encoded, by frame id (the next pair reuses
        /// the shared frame).
        cache: Vec<(u64, Vec<HostTensor>)>,
    },
}

/// Requires `name` (`[1, 2]` int64) when the model declares it; true if so.
fn optional_shape_input(model: &OnnxModel, name: &str) -> Result<bool> {
    if model.input(name).is_none() {
        return Ok(false);
    }
    model.require(true, name, ElementType::I64, &[Some(1), Some(2)])?;
    Ok(true)
}

/// Checks the four pointmap outputs.
fn require_outputs(model: &OnnxModel) -> Result<()> {
    for name in OUTPUTS {
        let rank = if name.starts_with("pts") { 4 } else { 3 };
        let mut dims = vec![Some(1), None, None];
        if rank == 4 {
            dims.push(Some(3));
        }
        model.require(false, name, ElementType::F32, &dims)?;
    }
    Ok(())
}

/// Errors when `model` declares an input outside `allowed` (it could not be fed).
fn no_other_inputs(model: &OnnxModel, allowed: &[String]) -> Result<()> {
    if let Some(extra) = model.inputs().iter().find(|p| !allowed.contains(&p.name)) {
        return Err(Error::invalid(
            format!(
                "ONNX model {} input `{}`",
                model.path().display(),
                extra.name
            ),
            format!("not part of the DUSt3R export contract; expected only {allowed:?}"),
        ));
    }
    Ok(())
}

/// The static network size `(W, H)` an image input declares, if any.
fn static_size(model: &OnnxModel, name: &str) -> Option<(usize, usize)> {
    let p = model.input(name)?;
    Some((p.dim(3)?, p.dim(2)?))
}

impl Network {
    /// Loads and checks the single-graph export.
    pub fn single(path: &Path, onnx: &OnnxConfig) -> Result<Self> {
        let model = OnnxModel::load(path, onnx)?;
        for name in ["img1", "img2"] {
            model.require(
                true,
                name,
                ElementType::F32,
                &[Some(1), Some(3), None, None],
            )?;
        }
        let true_shape = optional_shape_input(&model, "true_shape1")?;
        if true_shape != optional_shape_input(&model, "true_shape2")? {
            return Err(Error::invalid(
                format!("ONNX model {}", path.display()),
                "declares only one of true_shape1 / true_shape2",
            ));
        }
        let mut allowed = vec!["img1".to_string(), "img2".to_string()];
        if true_shape {
            allowed.extend(["true_shape1".to_string(), "true_shape2".to_string()]);
        }
        no_other_inputs(&model, &allowed)?;
        require_outputs(&model)?;
        Ok(Network::Single { model, true_shape })
    }

    /// Loads and checks the split export.
    pub fn split(encoder_path: &Path, decoder_path: &Path, onnx: &OnnxConfig) -> Result<Self> {
        let encoder = OnnxModel::load(encoder_path, onnx)?;
        let decoder = OnnxModel::load(decoder_path, onnx)?;
        encoder.require(
            true,
            "img",
            ElementType::F32,
            &[Some(1), Some(3), None, None],
        )?;
        let encoder_true_shape = optional_shape_input(&encoder, "true_shape")?;
        let mut allowed = vec!["img".to_string()];
        if encoder_true_shape {
            allowed.push("true_shape".into());
        }
        no_other_inputs(&encoder, &allowed)?;
        let features: Vec<String> = encoder.outputs().iter().map(|p| p.name.clone()).collect();
        let mut allowed = Vec::new();
        for f in &features {
            let enc = encoder
                .outputs()
                .iter()
                .find(|p| &p.name == f)
                .map(|p| (p.ty, p.shape.len()))
                .unwrap_or((ElementType::Other, 0));
            for side in ["1", "2"] {
                let name = format!("{f}{side}");
                let dims = vec![None; enc.1];
                decoder.require(true, &name, enc.0, &dims)?;
                allowed.push(name);
            }
        }
        let decoder_true_shape = optional_shape_input(&decoder, "true_shape1")?;
        if decoder_true_shape {
            optional_shape_input(&decoder, "true_shape2")?;
            allowed.extend(["true_shape1".to_string(), "true_shape2".to_string()]);
        }
        no_other_inputs(&decoder, &allowed)?;
        require_outputs(&decoder)?;
        Ok(Network::Split {
            encoder,
            decoder,
            encoder_true_shape,
            decoder_true_shape,
            features,
            cache: Vec::new(),
        })
    }

    /// The network size `(W, H)` fixed by the export, if its image inputs are static.
    pub fn static_size(&self) -> Option<(usize, usize)> {
        match self {
            Network::Single { model, .. } => static_size(model, "img1"),
            Network::Split { encoder, .. } => static_size(encoder, "img"),
        }
    }

    /// Runs the pair both ways: `((a, b), (b, a))`. `a` and `b` are `(frame id, [3, H, W]
    /// network image)`.
    pub fn symmetric(
        &mut self,
        a: (u64, &[f32]),
        b: (u64, &[f32]),
        size: (usize, usize),
    ) -> Result<(RunOutput, RunOutput)> {
        let (w, h) = size;
        let true_shape = HostTensor::I64 {
            shape: vec![1, 2],
            data: vec![h as i64, w as i64],
        };
        let image = |d: &[f32]| HostTensor::F32 {
            shape: vec![1, 3, h, w],
            data: d.to_vec(),
        };
        let (ab, ba) = match self {
            Network::Single {
                model,
                true_shape: with_shape,
            } => {
                let (ia, ib) = (image(a.1), image(b.1));
                let mut run = |i1: &HostTensor, i2: &HostTensor| {
                    let mut inputs = vec![("img1", i1), ("img2", i2)];
                    if *with_shape {
                        inputs.extend([("true_shape1", &true_shape), ("true_shape2", &true_shape)]);
                    }
                    model.run(&inputs, &OUTPUTS)
                };
                (run(&ia, &ib)?, run(&ib, &ia)?)
            }
            Network::Split {
                encoder,
                decoder,
                encoder_true_shape,
                decoder_true_shape,
                features,
                cache,
            } => {
                let mut encode = |id: u64, img: &[f32]| -> Result<Vec<HostTensor>> {
                    if let Some((_, f)) = cache.iter().find(|(c, _)| *c == id) {
                        return Ok(f.clone());
                    }
                    let input = image(img);
                    let mut inputs = vec![("img", &input)];
                    if *encoder_true_shape {
                        inputs.push(("true_shape", &true_shape));
                    }
                    let names: Vec<&str> = features.iter().map(String::as_str).collect();
                    let f = encoder.run(&inputs, &names)?;
                    if cache.len() >= 2 {
                        cache.remove(0);
                    }
                    cache.push((id, f.clone()));
                    Ok(f)
                };
                let fa = encode(a.0, a.1)?;
                let fb = encode(b.0, b.1)?;
                let names: Vec<(String, String)> = features
                    .iter()
                    .map(|f| (format!("{f}1"), format!("{f}2")))
                    .collect();
                let mut decode = |f1: &[HostTensor], f2: &[HostTensor]| {
                    let mut inputs: Vec<(&str, &HostTensor)> = Vec::new();
                    for ((n1, n2), (t1, t2)) in names.iter().zip(f1.iter().zip(f2)) {
                        inputs.push((n1, t1));
                        inputs.push((n2, t2));
                    }
                    if *decoder_true_shape {
                        inputs.extend([("true_shape1", &true_shape), ("true_shape2", &true_shape)]);
                    }
                    decoder.run(&inputs, &OUTPUTS)
                };
                (decode(&fa, &fb)?, decode(&fb, &fa)?)
            }
        };
        let path = self.output_model_path().to_path_buf();
        Ok((unpack(ab, size, &path)?, unpack(ba, size, &path)?))
    }

    /// Forgets cached encodings (after a frame id was reused for another image).
    pub fn clear_cache(&mut self) {
        if let Network::Split { cache, .. } = self {
            cache.clear();
        }
    }

    fn output_model_path(&self) -> &Path {
        match self {
            Network::Single { model, .. } => model.path(),
            Network::Split { decoder, .. } => decoder.path(),
        }
    }
}

/// Checks the run's output shapes against the network grid and takes the data.
fn unpack(outputs: Vec<HostTensor>, (w, h): (usize, usize), model: &Path) -> Result<RunOutput> {
    let mut data = Vec::with_capacity(4);
    for (name, t) in OUTPUTS.iter().zip(outputs) {
        let want: Vec<usize> = if name.starts_with("pts") {
            vec![1, h, w, 3]
        } else {
            vec![1, h, w]
        };
        match t {
            HostTensor::F32 { shape, data: d } if shape == want => data.push(d),
            other => {
                return Err(Error::size_mismatch(
                    format!("ONNX model {} output `{name}`", model.display()),
                    format!("f32 {want:?} (the network image is {w}x{h})"),
                    format!("{:?}", other.shape()),
                ));
            }
        }
    }
    let mut it = data.into_iter();
    match (it.next(), it.next(), it.next(), it.next()) {
        (Some(pts1), Some(conf1), Some(pts2), Some(conf2)) => Ok(RunOutput {
            pts1,
            conf1,
            pts2,
            conf2,
        }),
        _ => Err(Error::Onnx(format!("{}: missing outputs", model.display()))),
    }
}
