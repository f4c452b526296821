//! LPIPS through ONNX Runtime with the real network (`../shared/models/lpips_alex.onnx`), against
//! onnxruntime in Python on images that Python builds itself from the same formulas (so the
//! tensor layout, the clamping and the port handling are checked, not only the runtime), and its
//! use in an experiment run.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;

use opengs_slam::Error;
use opengs_slam::dataset::synthetic::SyntheticStreet;
use opengs_slam::eval::Lpips;
use opengs_slam::experiment::{RunOptions, compute_metrics, run_sequence};
use opengs_slam::imgproc::ImageF32;
use opengs_slam::pointmap::OnnxConfig;
use opengs_slam::system::SlamConfig;

fn model_path() -> Option<PathBuf> {
    let p = crate::prereq::shared_path("models/lpips_alex.onnx")?;
    crate::dust3r::onnx_runtime()?;
    Some(p)
}

fn model() -> Option<Lpips> {
    let p = model_path()?;
    Some(Lpips::load(&p, &OnnxConfig::default()).expect("load lpips_alex.onnx"))
}

/// The smooth test pattern, sample (x, y, c), in [0.1, 0.9]. [`REFERENCE_PY`] has the same.
fn pattern(x: usize, y: usize, c: usize) -> f64 {
    let (x, y, c) = (x as f64, y as f64, c as f64);
    0.5 + 0.4 * (0.21 * x + 0.37 * y + 1.3 * c).sin() * (0.13 * y - 0.05 * x * c).cos()
}

/// Deterministic noise in [-0.5, 0.5). [`REFERENCE_PY`] has the same.
fn noise(x: usize, y: usize, c: usize) -> f64 {
    let h = (x as u64 * 73_856_093) ^ (y as u64 * 19_349_663) ^ (c as u64 * 83_492_791);
    (h % 1000) as f64 / 1000.0 - 0.5
}

/// The pattern (`sigma` = 0) or the pattern plus `sigma` times the noise, clamped to [0, 1]
/// (so that our own clamping changes nothing and both sides score the same samples).
fn image(w: usize, h: usize, sigma: f64) -> ImageF32 {
    let mut data = Vec::with_capacity(3 * w * h);
    for c in 0..3 {
        for y in 0..h {
            for x in 0..w {
                let v = pattern(x, y, c) + sigma * noise(x, y, c);
                data.push(v.clamp(0.0, 1.0) as f32);
            }
        }
    }
    ImageF32::from_planar(w, h, 3, data).expect("image")
}

/// The reference: the same images built with numpy, scored by onnxruntime's Python API.
/// argv: model, width, height, sigmas...; prints one LPIPS per sigma (pattern vs noisy pattern).
const REFERENCE_PY: &str = r#"
import sys
import numpy as np
import onnxruntime as ort
model, w, h = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
c, y, x = np.meshgrid(np.arange(3), np.arange(h), np.arange(w), indexing="ij")
xf, yf, cf = x.astype(np.float64), y.astype(np.float64), c.astype(np.float64)
pattern = 0.5 + 0.4 * np.sin(0.21 * xf + 0.37 * yf + 1.3 * cf) * np.cos(0.13 * yf - 0.05 * xf * cf)
hsh = (x.astype(np.uint64) * np.uint64(73856093)) ^ (y.astype(np.uint64) * np.uint64(19349663)) \
    ^ (c.astype(np.uint64) * np.uint64(83492791))
noise = (hsh % np.uint64(1000)).astype(np.float64) / 1000.0 - 0.5
sess = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
a = np.clip(pattern, 0.0, 1.0).astype(np.float32)[None]
for s in sys.argv[4:]:
    b = np.clip(pattern + float(s) * noise, 0.0, 1.0).astype(np.float32)[None]
    d = sess.run(["lpips"], {"img0": a, "img1": b})[0]
    print(repr(float(d[0])))
"#;

/// Python with onnxruntime and numpy (`OGS_PYTHON`, set by scripts/env.sh, else `python3`).
fn python() -> Option<PathBuf> {
    let py = std::env::var_os("OGS_PYTHON").map_or_else(|| PathBuf::from("python3"), PathBuf::from);
    let ok = Command::new(&py)
        .args(["-c", "import onnxruntime, numpy"])
        .output()
        .is_ok_and(|o| o.status.success());
    if ok {
        Some(py)
    } else {
        crate::prereq::missing(&format!(
            "python with onnxruntime and numpy ({})",
            py.display()
        ))
    }
}

fn reference(py: &Path, model: &Path, w: usize, h: usize, sigmas: &[f64]) -> Vec<f64> {
    let out = Command::new(py)
        .arg("-c")
        .arg(REFERENCE_PY)
        .arg(model)
        .arg(w.to_string())
        .arg(h.to_string())
        .args(sigmas.iter().map(|s| s.to_string()))
        .output()
        .expect("run python");
    assert!(
        out.status.success(),
        "reference script failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).expect("utf-8");
    let values: Vec<f64> = text
        .lines()
        .map(|l| l.trim().parse().expect("a number"))
        .collect();
    assert_eq!(values.len(), sigmas.len(), "{text}");
    values
}

#[test]
fn lpips_matches_onnxruntime_in_python_and_grows_with_noise() {
    let Some(path) = model_path() else { return };
    let Some(py) = python() else { return };
    let lpips = Lpips::load(&path, &OnnxConfig::default()).expect("load");
    // Not square, so that a width/height swap in the tensor shape cannot pass.
    let (w, h) = (96, 64);
    let sigmas = [0.02, 0.05, 0.1, 0.2, 0.4];
    let expected = reference(&py, &path, w, h, &sigmas);
    let clean = image(w, h, 0.0);
    let mut previous = 0.0;
    for (&sigma, &want) in sigmas.iter().zip(&expected) {
        let start = std::time::Instant::now();
        let got = lpips
            .distance(&clean, &image(w, h, sigma))
            .expect("distance");
        println!(
            "LPIPS {w}x{h}, noise sigma {sigma}: ours {got:.7}, python {want:.7}, |diff| {:.1e}, \
             {:.1} ms",
            (got - want).abs(),
            start.elapsed().as_secs_f64() * 1e3
        );
        // The same runtime on the same samples: equal up to float summation order.
        assert!(
            (got - want).abs() <= 1e-6 + 1e-4 * want,
            "sigma {sigma}: {got} vs {want}"
        );
        assert!(got > previous, "sigma {sigma}: {got} not above {previous}");
        previous = got;
    }
    // The distance is symmetric in the network's definition.
    let noisy = image(w, h, 0.1);
    let ab = lpips.distance(&clean, &noisy).unwrap();
    let ba = lpips.distance(&noisy, &clean).unwrap();
    assert!((ab - ba).abs() < 1e-6, "{ab} vs {ba}");
}

#[test]
fn lpips_of_identical_images_is_zero_at_the_smallest_size_and_above() {
    let Some(lpips) = model() else { return };
    for (w, h) in [(31, 31), (64, 48), (320, 192)] {
        let a = image(w, h, 0.0);
        let d = lpips.distance(&a, &a).expect("distance");
        println!("LPIPS of identical {w}x{h} images: {d:e}");
        assert!(d.abs() < 1e-6, "{w}x{h}: {d}");
    }
}

#[test]
fn lpips_rejects_small_mismatched_grey_and_non_finite_images() {
    let Some(lpips) = model() else { return };
    let ok = image(64, 64, 0.0);
    for (w, h) in [(30, 64), (64, 30), (8, 8)] {
        let small = image(w, h, 0.0);
        match lpips.distance(&small, &small) {
            Err(Error::InvalidInput { reason, .. }) => assert!(reason.contains("31"), "{reason}"),
            other => panic!("{w}x{h}: expected an invalid-input error, got {other:?}"),
        }
    }
    assert!(matches!(
        lpips.distance(&ok, &image(64, 65, 0.0)),
        Err(Error::SizeMismatch { .. })
    ));
    let grey = ImageF32::filled(64, 64, 1, 0.5).unwrap();
    assert!(matches!(
        lpips.distance(&grey, &grey),
        Err(Error::InvalidInput { .. })
    ));
    let mut nan = ok.clone();
    nan.set(10, 10, 1, f32::NAN);
    assert!(matches!(
        lpips.distance(&ok, &nan),
        Err(Error::InvalidInput { .. })
    ));
    // Out-of-range samples (a rendering can overshoot) are clamped as PSNR/SSIM clamp them.
    let mut over = ok.clone();
    over.data_mut().iter_mut().for_each(|v| *v += 2.0);
    let white = ImageF32::filled(64, 64, 3, 1.0).unwrap();
    let d = lpips.distance(&over, &white).unwrap();
    assert!(d.abs() < 1e-6, "{d}");
}

#[test]
fn a_model_with_other_ports_is_rejected_naming_the_port() {
    let Some(_) = model_path() else { return };
    let Some(dir) = crate::dust3r::test_models() else {
        return;
    };
    let other = std::fs::read_dir(dir.path())
        .expect("models")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| p.extension().is_some_and(|e| e == "onnx"))
        .expect("a generated model");
    match Lpips::load(&other, &OnnxConfig::default()) {
        Err(Error::InvalidInput { what, .. }) => {
            assert!(what.contains("img0"), "{what}")
        }
        other => panic!("expected an invalid-input error, got {other:?}"),
    }
}

fn street(frames: usize, width: u32, height: u32) -> (SyntheticStreet, SlamConfig) {
    let seq = crate::system::street(frames, width, height);
    let config = SlamConfig::preset("ci", crate::system::camera_of(&seq)).unwrap();
    (seq, config)
}

#[test]
fn an_experiment_run_scores_lpips_on_the_psnr_frames() {
    let Some(lpips) = model() else { return };
    let (seq, config) = street(14, 160, 96);
    let options = RunOptions {
        lpips: Some(Arc::new(lpips)),
        ..RunOptions::default()
    };
    let run = run_sequence(&seq, &config, &options, None, &mut |_| {}).expect("run");
    let (mean, n) = run.mean_lpips().expect("LPIPS scored");
    let m = compute_metrics(&run, Some(mean)).unwrap();
    println!(
        "synthetic street 14 frames 160x96: LPIPS {mean:.4} on {n} frames, PSNR {:?} dB, SSIM \
         {:?}, {:.1} s",
        m.psnr_db, m.ssim, m.seconds
    );
    assert!(n > 0);
    assert_eq!(n, m.frames_scored);
    assert_eq!(m.lpips_frames_scored, n);
    assert_eq!(m.lpips, Some(mean));
    assert!(run.image_scores.iter().all(|s| s.lpips.is_some()));
    assert!((0.0..1.0).contains(&mean), "{mean}");
    // Without a model (the same run with its LPIPS scores taken out): no scores, and a mean
    // handed in anyway is refused.
    let mut plain = run.clone();
    plain.image_scores.iter_mut().for_each(|s| s.lpips = None);
    assert!(plain.mean_lpips().is_none());
    let m0 = compute_metrics(&plain, None).unwrap();
    assert_eq!((m0.lpips, m0.lpips_frames_scored), (None, 0));
    assert!(compute_metrics(&plain, Some(0.1)).is_err());
}

#[test]
fn a_mapping_resolution_below_the_lpips_minimum_fails_before_the_run() {
    let Some(lpips) = model() else { return };
    let (seq, mut config) = street(4, 160, 96);
    config.frame.mapping_scale = 0.25; // 40x24
    let options = RunOptions {
        lpips: Some(Arc::new(lpips)),
        ..RunOptions::default()
    };
    let mut pushed = 0;
    let err = run_sequence(&seq, &config, &options, None, &mut |_| pushed += 1)
        .expect_err("too small for LPIPS");
    assert!(matches!(err, Error::InvalidInput { .. }), "{err}");
    assert!(err.to_string().contains("31"), "{err}");
    assert_eq!(pushed, 0);
}
