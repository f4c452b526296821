//! The DUSt3R ONNX source against generated models whose outputs are an analytic function of the
//! input pixels (scripts/make_test_onnx.py: a plane seen by two cameras, the images encoding their
//! own pixel coordinates), so preprocessing, crop, the reference choice, the change of frame and
//! the map back to frame pixels are checked against closed forms.
//!
//! Also home of the ONNX prerequisites of the tests (the runtime library, python with `onnx`).

use std::path::{Path, PathBuf};
use std::process::Command;

use nalgebra::{Matrix3, Vector2, Vector3};
use opengs_slam::Error;
use opengs_slam::geometry::Intrinsics;
use opengs_slam::imgproc::ImageF32;
use opengs_slam::pointmap::ExecutionProvider;
use opengs_slam::pointmap::dust3r::{Dust3rConfig, Dust3rModel, Dust3rOnnx, IntrinsicsMode};
use opengs_slam::pointmap::{PairPointmap, PointmapFrame, PointmapSource};

/// ONNX Runtime's library (`ORT_DYLIB_PATH`, set by scripts/env.sh), or a skip (a failure under CI).
pub(crate) fn onnx_runtime() -> Option<()> {
    match std::env::var_os("ORT_DYLIB_PATH") {
        Some(p) if Path::new(&p).is_file() => Some(()),
        Some(p) => crate::prereq::missing(&format!(
            "ONNX Runtime library {} (ORT_DYLIB_PATH)",
            Path::new(&p).display()
        )),
        None => crate::prereq::missing(
            "ONNX Runtime library (ORT_DYLIB_PATH unset; source scripts/env.sh)",
        ),
    }
}

/// Python with the `onnx` package (`OGS_PYTHON`, set by scripts/env.sh, else `python3`).
fn python() -> Option<PathBuf> {
    let py = std::env::var_os("OGS_PYTHON").map_or_else(|| PathBuf::from("python3"), PathBuf::from);
    let ok = Command::new(&py)
        .args(["-c", "import onnx"])
        .output()
        .is_ok_and(|o| o.status.success());
    if ok {
        Some(py)
    } else {
        crate::prereq::missing(&format!("python with the onnx package ({})", py.display()))
    }
}

/// The scene of the generated models (scripts/make_test_onnx.py, whose defaults these are).
#[derive(Debug, Clone, Copy)]
struct Scene {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    width: usize,
    height: usize,
    depth: f64,
    baseline: f64,
    theta_scale: f64,
    gamma: f64,
}

const DEFAULT_SCENE: Scene = Scene {
    fx: 300.0,
    fy: 300.0,
    cx: 199.5,
    cy: 149.5,
    width: 400,
    height: 300,
    depth: 5.0,
    baseline: 0.5,
    theta_scale: 0.1,
    gamma: 2.0,
};

impl Scene {
    fn k(&self) -> Intrinsics {
        Intrinsics::new(
            self.fx,
            self.fy,
            self.cx,
            self.cy,
            self.width as u32,
            self.height as u32,
        )
        .expect("k")
    }

    fn rotation(&self, kappa: f64) -> Matrix3<f64> {
        let (s, c) = (self.theta_scale * kappa).sin_cos();
        Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
    }

    /// The point of input pixel (u, v) of the view `kappa`, in its camera frame.
    fn point(&self, kappa: f64, u: f64, v: f64) -> Vector3<f64> {
        let r = Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0);
        let (s, c) = (self.theta_scale * kappa).sin_cos();
        r * (self.depth / (c - s * r.x))
    }

    /// A point of view `from` in the camera frame of view `to`.
    fn transfer(&self, from: f64, to: f64, p: &Vector3<f64>) -> Vector3<f64> {
        let world = self.rotation(from) * p + Vector3::new(self.baseline * from, 0.0, 0.0);
        self.rotation(to).transpose() * (world - Vector3::new(self.baseline * to, 0.0, 0.0))
    }

    /// The raw confidence of the pixel u of an output of a run whose first view is `first`.
    fn confidence(&self, first: f64, u: f64) -> f64 {
        1.0 + (self.gamma * first + u / self.width as f64).exp()
    }

    /// The test image of view `kappa`: its own coordinates (module docs).
    fn image(&self, kappa: f32) -> ImageF32 {
        let (w, h) = (self.width, self.height);
        let mut data = Vec::with_capacity(3 * w * h);
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    data.push(match c {
                        0 => x as f32 / w as f32,
                        1 => y as f32 / h as f32,
                        _ => kappa,
                    });
                }
            }
        }
        ImageF32::from_planar(w, h, 3, data).expect("image")
    }

    /// Generates the models for this scene.
    fn models(&self) -> Option<tempfile::TempDir> {
        let py = python()?;
        let dir = tempfile::tempdir().expect("tempdir");
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/make_test_onnx.py");
        let args: Vec<String> = [
            ("--fx", self.fx),
            ("--fy", self.fy),
            ("--cx", self.cx),
            ("--cy", self.cy),
            ("--width", self.width as f64),
            ("--height", self.height as f64),
            ("--depth", self.depth),
            ("--baseline", self.baseline),
            ("--theta-scale", self.theta_scale),
            ("--gamma", self.gamma),
        ]
        .iter()
        .flat_map(|(k, v)| [k.to_string(), v.to_string()])
        .collect();
        let out = Command::new(&py)
            .arg(&script)
            .arg(dir.path())
            .args(&args)
            .output()
            .expect("run the generator");
        assert!(
            out.status.success(),
            "make_test_onnx.py failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        Some(dir)
    }
}

/// The generated models of the default scene (also used by the XFeat tests as wrong models).
pub(crate) fn test_models() -> Option<tempfile::TempDir> {
    DEFAULT_SCENE.models()
}

/// The box of the default scene checked by [`check`].
const INNER: [f64; 4] = [2.0, 397.0, 2.0, 297.0];

fn single(dir: &Path, name: &str) -> Dust3rConfig {
    Dust3rConfig::new(Dust3rModel::Single(dir.join(name)))
}

fn run(
    config: Dust3rConfig,
    scene: &Scene,
    kappa_a: f32,
    kappa_b: f32,
) -> (PairPointmap, Dust3rOnnx) {
    let mut src = Dust3rOnnx::new(config).expect("source");
    let (ia, ib) = (scene.image(kappa_a), scene.image(kappa_b));
    let fa = PointmapFrame {
        id: 1,
        image: &ia,
        intrinsics: scene.k(),
    };
    let fb = PointmapFrame {
        id: 2,
        image: &ib,
        intrinsics: scene.k(),
    };
    let out = src.pair(&fa, &fb).expect("pair");
    (out, src)
}

fn rel_err(p: &Vector3<f64>, q: &Vector3<f64>) -> f64 {
    (p - q).norm() / q.norm()
}

/// Checks a pair's output against the scene inside the box `[u0, u1] x [v0, v1]` of frame pixels
/// (away from the edges, where the resampler's clamping bends the coordinate ramps); returns (max
/// point error of the correspondences, max dense error, max reprojection error into b, pixels).
fn check(
    out: &PairPointmap,
    scene: &Scene,
    ka: f64,
    kb: f64,
    reference_is_a: bool,
    inner: [f64; 4],
) -> (f64, f64, f64) {
    assert!(
        out.correspondences.len() > 1000,
        "{} correspondences",
        out.correspondences.len()
    );
    let [u0, u1, v0, v1] = inner;
    let inner = |u: f64, v: f64| u >= u0 && u <= u1 && v >= v0 && v <= v1;
    let (mut e_corr, mut e_reproj) = (0.0f64, 0.0f64);
    let k = scene.k();
    for c in &out.correspondences {
        let [u, v] = c.pixel_a;
        if !inner(u, v) || !inner(c.pixel_b[0], c.pixel_b[1]) {
            continue;
        }
        let p = Vector3::from(c.point_a.expect("a point"));
        e_corr = e_corr.max(rel_err(&p, &scene.point(ka, u, v)));
        let uv_b = k
            .project(&scene.transfer(ka, kb, &p))
            .expect("in front of b");
        e_reproj = e_reproj.max((uv_b - Vector2::from(c.pixel_b)).norm());
        assert!(c.track_id.is_none());
    }
    let dense = out.dense.as_ref().expect("dense");
    assert_eq!((dense.width, dense.height), (scene.width, scene.height));
    let first = if reference_is_a { ka } else { kb };
    let mut e_dense = 0.0f64;
    for y in (0..scene.height).step_by(7) {
        for x in (0..scene.width).step_by(5) {
            let (u, v) = (x as f64, y as f64);
            if !inner(u, v) {
                continue;
            }
            let i = y * scene.width + x;
            let p = dense.points_a[i];
            let p = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            e_dense = e_dense.max(rel_err(&p, &scene.point(ka, u, v)));
            let want_conf = 1.0 - 1.0 / scene.confidence(first, u);
            assert!(
                (f64::from(dense.confidence[i]) - want_conf).abs() < 1e-4,
                "confidence at ({x}, {y})"
            );
        }
    }
    (e_corr, e_dense, e_reproj)
}

#[test]
fn single_graph_points_land_in_a_frame_whichever_view_is_the_reference() {
    let Some(()) = onnx_runtime() else { return };
    let Some(dir) = test_models() else { return };
    let scene = DEFAULT_SCENE;
    // kappa picks the reference: the run whose first image has the larger kappa.
    for (ka, kb, reference_is_a) in [(0.6f32, 0.2f32, true), (0.2, 0.6, false)] {
        let start = std::time::Instant::now();
        let (out, src) = run(single(dir.path(), "dust3r_single.onnx"), &scene, ka, kb);
        let ms = start.elapsed().as_secs_f64() * 1e3;
        let info = src.last_pair_info().expect("info");
        assert_eq!(info.reference_is_a, reference_is_a);
        assert_eq!(info.network_size, (512, 384));
        assert!((info.focal_network_px - 300.0 * 1.28).abs() < 1e-9);
        let (e_corr, e_dense, e_reproj) = check(
            &out,
            &scene,
            f64::from(ka),
            f64::from(kb),
            reference_is_a,
            INNER,
        );
        println!(
            "dust3r single graph, reference {}: {} correspondences, point error {e_corr:.2e} \
             (matches), {e_dense:.2e} (dense), reprojection into b {e_reproj:.3} px, {ms:.0} ms",
            if reference_is_a { "a" } else { "b" },
            out.correspondences.len()
        );
        assert!(e_corr < 1e-4 && e_dense < 1e-4, "{e_corr} {e_dense}");
        // Nearest neighbours on the network grid: within a network pixel (0.78 input px).
        assert!(e_reproj < 1.0, "{e_reproj}");
    }
}

#[test]
fn the_estimated_focal_mode_recovers_the_resized_focal() {
    let Some(()) = onnx_runtime() else { return };
    let Some(dir) = test_models() else { return };
    let scene = DEFAULT_SCENE;
    // The principal point of this scene is at the image centre, so the paper's centred
    // principal point is right and the Weiszfeld focal must be the resized one.
    for (ka, kb) in [(0.6f32, 0.2f32), (0.2, 0.6)] {
        let mut cfg = single(dir.path(), "dust3r_single.onnx");
        cfg.intrinsics = IntrinsicsMode::EstimatedFocal;
        let (out, src) = run(cfg, &scene, ka, kb);
        let f = src.last_pair_info().expect("info").focal_network_px;
        println!(
            "dust3r estimated focal: {f:.6} network px (true {})",
            300.0 * 1.28
        );
        assert!((f / (300.0 * 1.28) - 1.0).abs() < 1e-4, "{f}");
        let info = src.last_pair_info().expect("info");
        let (e_corr, e_dense, _) = check(
            &out,
            &scene,
            f64::from(ka),
            f64::from(kb),
            info.reference_is_a,
            INNER,
        );
        assert!(e_corr < 2e-4 && e_dense < 2e-4, "{e_corr} {e_dense}");
    }
}

#[test]
fn wide_and_tall_frames_are_cropped_and_mapped_back() {
    let Some(()) = onnx_runtime() else { return };
    // Wide: 700x200 is 3.5 : 1, cropped to 640 columns (30 each side), then 512x160.
    let wide = Scene {
        width: 700,
        height: 200,
        cx: 351.2,
        cy: 97.3,
        fx: 420.0,
        fy: 410.0,
        ..DEFAULT_SCENE
    };
    // Tall, off-centre principal point: 300x410 -> 375x512, centre crop 368 from column 3.
    let tall = Scene {
        width: 300,
        height: 410,
        cx: 140.2,
        cy: 210.7,
        ..DEFAULT_SCENE
    };
    // The boxes: the network footprint (wide: columns 30.125..669.875; tall: 2.3..296.3) less
    // two pixels.
    for (scene, size, inner) in [
        (wide, (512, 160), [32.2, 667.8, 2.0, 197.0]),
        (tall, (368, 512), [4.3, 294.3, 2.0, 407.0]),
    ] {
        let Some(dir) = scene.models() else { return };
        let (out, src) = run(single(dir.path(), "dust3r_single.onnx"), &scene, 0.2, 0.6);
        let info = src.last_pair_info().expect("info");
        assert_eq!(info.network_size, size);
        let (e_corr, e_dense, e_reproj) = check(&out, &scene, 0.2, 0.6, false, inner);
        println!(
            "dust3r {}x{} -> {}x{}: point error {e_corr:.2e} (matches), {e_dense:.2e} (dense), \
             reprojection {e_reproj:.3} px",
            scene.width, scene.height, size.0, size.1
        );
        assert!(
            e_corr < 1e-4 && e_dense < 1e-4 && e_reproj < 1.5,
            "{e_corr} {e_dense} {e_reproj}"
        );
    }
    // The cropped strips of the wide frame have no points.
    let Some(dir) = wide.models() else { return };
    let (out, _) = run(single(dir.path(), "dust3r_single.onnx"), &wide, 0.6, 0.2);
    let dense = out.dense.expect("dense");
    for x in [0, 29, 670, 699] {
        assert_eq!(dense.confidence[100 * 700 + x], 0.0, "column {x}");
        assert!(dense.points_a[100 * 700 + x][2].is_nan());
    }
    assert!(dense.confidence[100 * 700 + 31] > 0.0);
    assert!(
        out.correspondences
            .iter()
            .all(|c| (30.0..=670.0).contains(&c.pixel_a[0])
                && (30.0..=670.0).contains(&c.pixel_b[0]))
    );
}

#[test]
fn the_split_export_matches_the_single_graph() {
    let Some(()) = onnx_runtime() else { return };
    let Some(dir) = test_models() else { return };
    let scene = DEFAULT_SCENE;
    let split = Dust3rConfig::new(Dust3rModel::Split {
        encoder: dir.path().join("dust3r_encoder.onnx"),
        decoder: dir.path().join("dust3r_decoder.onnx"),
    });
    let mut src = Dust3rOnnx::new(split).expect("split source");
    let mut reference =
        Dust3rOnnx::new(single(dir.path(), "dust3r_single.onnx")).expect("single source");
    let imgs = [scene.image(0.1), scene.image(0.5), scene.image(0.3)];
    let frame = |i: usize| PointmapFrame {
        id: i as u64,
        image: &imgs[i],
        intrinsics: scene.k(),
    };
    // Along a sequence: the second pair reuses frame 1's encoding.
    for (a, b) in [(0, 1), (1, 2)] {
        let got = src.pair(&frame(a), &frame(b)).expect("split pair");
        let want = reference.pair(&frame(a), &frame(b)).expect("single pair");
        assert_eq!(got.correspondences.len(), want.correspondences.len());
        for (g, w) in got.correspondences.iter().zip(&want.correspondences) {
            assert_eq!(g.pixel_a, w.pixel_a);
            assert_eq!(g.pixel_b, w.pixel_b);
            // The decoder multiplies the confidences by exp(-|true_shape - (H, W)|): equal
            // confidences mean the encoder and decoder got the right true_shape.
            assert!((g.confidence - w.confidence).abs() < 1e-6);
            let (pg, pw) = (
                Vector3::from(g.point_a.expect("p")),
                Vector3::from(w.point_a.expect("p")),
            );
            assert!(rel_err(&pg, &pw) < 1e-6);
        }
    }
}

/// The mapper's keyframe pair: `dense_pointmap(k, k-1)` gives the dense points of the keyframe
/// even with dense output off for tracking, equal to the pair's own, and leaves the last pair's
/// info as the tracking pair's.
#[test]
fn dense_pointmap_gives_the_keyframes_points_and_keeps_the_tracking_pairs_info() {
    let Some(()) = onnx_runtime() else { return };
    let Some(dir) = test_models() else { return };
    let scene = DEFAULT_SCENE;
    let mut config = single(dir.path(), "dust3r_single.onnx");
    config.dense = false;
    let mut src = Dust3rOnnx::new(config).expect("source");
    assert!(src.provides_dense());
    let imgs = [scene.image(0.1), scene.image(0.5)];
    let frame = |i: usize| PointmapFrame {
        id: i as u64,
        image: &imgs[i],
        intrinsics: scene.k(),
    };
    let tracking = src.pair(&frame(0), &frame(1)).expect("tracking pair");
    assert!(tracking.dense.is_none());
    let info = src.last_pair_info();
    let dense = src
        .dense_pointmap(&frame(1), &frame(0))
        .expect("dense")
        .expect("dense points");
    assert_eq!(src.last_pair_info(), info);
    let mut with_dense = Dust3rOnnx::new(single(dir.path(), "dust3r_single.onnx")).expect("source");
    let want = with_dense
        .pair(&frame(1), &frame(0))
        .expect("pair")
        .dense
        .expect("dense");
    assert_eq!(dense, want);
    assert_eq!((dense.width, dense.height), (scene.width, scene.height));
    assert!(dense.confidence.iter().any(|&c| c > 0.0));
}

#[test]
fn bad_models_frames_and_providers_are_clear_errors() {
    let dir = tempfile::tempdir().expect("tempdir");
    let missing = dir.path().join("nope.onnx");
    assert!(
        matches!(Dust3rOnnx::new(single(dir.path(), "nope.onnx")), Err(Error::Io { path, .. }) if path == missing)
    );
    let Some(()) = onnx_runtime() else { return };
    let Some(models) = test_models() else { return };
    let m = models.path();
    // Wrong input names.
    let err = Dust3rOnnx::new(single(m, "dust3r_wrong_names.onnx")).expect_err("wrong names");
    assert!(
        matches!(&err, Error::InvalidInput { what, .. } if what.contains("`img1`")),
        "{err}"
    );
    // A pointmap output of the wrong rank.
    let err = Dust3rOnnx::new(single(m, "dust3r_bad_rank.onnx")).expect_err("bad rank");
    assert!(
        matches!(&err, Error::SizeMismatch { what, .. } if what.contains("`pts3d1`")),
        "{err}"
    );
    // Outputs at half resolution: only the run can tell.
    let mut src = Dust3rOnnx::new(single(m, "dust3r_half_res.onnx")).expect("loads");
    let scene = DEFAULT_SCENE;
    let (ia, ib) = (scene.image(0.2), scene.image(0.6));
    let fa = PointmapFrame {
        id: 1,
        image: &ia,
        intrinsics: scene.k(),
    };
    let fb = PointmapFrame {
        id: 2,
        image: &ib,
        intrinsics: scene.k(),
    };
    let err = src.pair(&fa, &fb).expect_err("half resolution");
    assert!(
        matches!(&err, Error::SizeMismatch { what, expected, .. } if what.contains("pts3d1") && expected.contains("384")),
        "{err}"
    );
    // The split export's decoder given as a single graph, and a split pair swapped.
    assert!(Dust3rOnnx::new(single(m, "dust3r_decoder.onnx")).is_err());
    let swapped = Dust3rConfig::new(Dust3rModel::Split {
        encoder: m.join("dust3r_decoder.onnx"),
        decoder: m.join("dust3r_encoder.onnx"),
    });
    assert!(matches!(
        Dust3rOnnx::new(swapped),
        Err(Error::InvalidInput { .. })
    ));
    // Frames: different sizes, the same id, an unsupported channel count.
    let mut src = Dust3rOnnx::new(single(m, "dust3r_single.onnx")).expect("source");
    let small = Scene {
        width: 200,
        ..scene
    };
    let is = small.image(0.6);
    let fs = PointmapFrame {
        id: 2,
        image: &is,
        intrinsics: small.k(),
    };
    assert!(matches!(
        src.pair(&fa, &fs),
        Err(Error::SizeMismatch { .. })
    ));
    assert!(matches!(
        src.pair(&fa, &fa),
        Err(Error::InvalidInput { .. })
    ));
    let two = ImageF32::zeros(400, 300, 2).expect("two channels");
    let f2 = PointmapFrame {
        id: 3,
        image: &two,
        intrinsics: scene.k(),
    };
    assert!(matches!(
        src.pair(&fa, &f2),
        Err(Error::InvalidInput { .. })
    ));
    // Execution providers this runtime (the CPU wheel) lacks.
    for ep in [
        ExecutionProvider::Cuda { device_id: 0 },
        ExecutionProvider::TensorRt {
            device_id: 0,
            fp16: true,
            engine_cache_dir: None,
        },
    ] {
        let mut cfg = single(m, "dust3r_single.onnx");
        cfg.onnx.execution_provider = ep.clone();
        let err = Dust3rOnnx::new(cfg).expect_err("no such provider");
        println!("{} provider: {err}", ep.name());
        assert!(
            matches!(&err, Error::Unsupported(msg) if msg.contains(ep.name())),
            "{err}"
        );
    }
}
