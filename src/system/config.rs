//! The one configuration of a SLAM instance: sections per stage, reference values as defaults,
//! loadable from TOML, validated once (every error names the field as it is spelled in TOML).
//!
//! This is the stable surface that users, the CLI, the C API and the daemon set. The stage
//! configurations (`TrackerConfig`, the mapper's, the frame preparer's) are derived from it in
//! one place, so a stage's internal knobs can change without breaking a user's file.
//!
//! # Presets
//! - `reference` (= `Default`): the reference implementation's values at a reduced working
//!   resolution where the paper's full resolution is not needed for the method (see each field).
//! - `paper`: the exact reference values (full resolution, Adam, 100 tracking iterations,
//!   150 mapping iterations per keyframe), the paper's pointmap prior and chained scale, and
//!   bundle-adjusted poses free of the tracker's trust region (`mapping.pose_trust` off).
//! - `cpu`: the CPU profile: quarter-size mapping, Levenberg-Marquardt tracking on a 3-level
//!   pyramid, capped iterations, aimed at a 51-frame KITTI run in about 15 minutes on 2 cores.
//! - `ci`: small images and iteration counts for scenario tests (60 mapping iterations per
//!   keyframe, 8 LM tracking iterations on a 2-level pyramid).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::gaussians::{MapBudget, SceneScale};
use crate::geometry::{Intrinsics, RadialTangential};
use crate::mapping::ba::EarlyStopConfig;
use crate::mapping::initializer::InitializerConfig;
use crate::mapping::mapper::{MapperConfig, RoadPlaneSetup};
use crate::mapping::road_plane::RoadPlaneConfig;
use crate::tracking::keyframe_policy::KeyframePolicyConfig;
use crate::tracking::{PhotometricConfig, TrackerConfig};

/// Where the pose prior's 3D points come from (`tracking.prior`: `"map"`, `"pointmap"` or
/// `"motion"`): the tracker's own setting, so that the config needs no copy of it to map.
pub use crate::tracking::PriorMode;

/// Photometric refinement solver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SolverKind {
    /// Levenberg-Marquardt on the rasterizer's pose normal equations.
    Lm,
    /// Adam on (rho, theta, a, b), the paper's.
    Adam,
}

/// Which rasterizer runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BackendKind {
    /// A real GPU (discrete, then integrated) when one exists, else the CPU rasterizer.
    Auto,
    /// Any wgpu adapter (a CPU-type one such as lavapipe included).
    Gpu,
    /// The CPU rasterizer.
    Cpu,
}

/// The pointmap front end.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum FrontendKind {
    /// Corners + KLT + five-point geometry (no weights; the embedded default).
    Geometric,
    /// The XFeat network at `model` (feature `onnx`).
    Xfeat {
        /// Path of the ONNX model.
        model: String,
    },
    /// DUSt3R/MASt3R exported to ONNX in `dir` (feature `onnx`).
    Dust3r {
        /// Directory of the exported graph(s).
        dir: String,
    },
}

/// The camera: pinhole intrinsics at native resolution and optional radial-tangential lens.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSection {
    /// Native image width, pixels.
    pub width: u32,
    /// Native image height, pixels.
    pub height: u32,
    /// Focal length x, pixels.
    pub fx: f64,
    /// Focal length y, pixels.
    pub fy: f64,
    /// Principal point x, pixels (top-left pixel centre at 0).
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// OpenCV `k1 k2 p1 p2 k3`, or absent for an undistorted camera.
    #[serde(default)]
    pub distortion: Option<[f64; 5]>,
    /// Camera-to-vehicle extrinsic `T_vc`, 16 numbers row-major, for external vehicle poses
    /// (identity when absent).
    #[serde(default)]
    pub t_vehicle_camera: Option<[f64; 16]>,
    /// The camera's height above the road, metres: when given (> 0), the road plane seen by
    /// the keyframes fixes the monocular map's scale in metres (`mapping::metric_scale`). Absent
    /// or 0: off, the map's unit stays the first keyframe's median depth.
    #[serde(default)]
    pub height_m: Option<f64>,
}

impl CameraSection {
    /// The camera section of a calibrated camera: its native-resolution intrinsics and lens (if
    /// any), no vehicle extrinsic.
    pub fn new(intrinsics: Intrinsics, lens: Option<RadialTangential>) -> Self {
        let k = intrinsics;
        Self {
            width: k.width,
            height: k.height,
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            distortion: lens.map(|d| [d.k1, d.k2, d.p1, d.p2, d.k3]),
            t_vehicle_camera: None,
            height_m: None,
        }
    }
}

impl Default for CameraSection {
    /// KITTI 06's left grey camera (image_0) geometry, so a default config is usable.
    fn default() -> Self {
        Self {
            width: 1226,
            height: 370,
            fx: 707.0912,
            fy: 707.0912,
            cx: 601.8873,
            cy: 183.1104,
            distortion: None,
            t_vehicle_camera: None,
            height_m: None,
        }
    }
}

/// Frame preparation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FrameSection {
    /// Tracking resolution as a factor of the native size (reference: 1).
    pub tracking_scale: f64,
    /// Mapping resolution as a factor of the native size (keyframe images are stored at it).
    pub mapping_scale: f64,
    /// Pyramid levels for coarse-to-fine tracking (1 = the paper's single level).
    pub pyramid_levels: usize,
}

impl Default for FrameSection {
    fn default() -> Self {
        Self {
            tracking_scale: 1.0,
            mapping_scale: 1.0,
            pyramid_levels: 1,
        }
    }
}

/// Tracking.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackingSection {
    /// Front end.
    pub frontend: FrontendKind,
    /// Pose prior source.
    pub prior: PriorMode,
    /// Constant-velocity fallback where PnP fails or is weak.
    pub motion_fallback: bool,
    /// Frame steps the motion model's velocity is taken over (`tracking::motion`): 1 is the
    /// last step (the reference's, every preset); more average out the errors of single poses
    /// (a keyframe the bundle adjustment moved) and lag an acceleration by `(n - 1) / 2` frames.
    pub motion_steps: usize,
    /// Refinement solver.
    pub solver: SolverKind,
    /// Iteration cap per pyramid level (reference Adam: 100).
    pub max_iterations: usize,
    /// Gate: largest accepted correction as a fraction of the prior's step length.
    pub gate_step_fraction: f64,
    /// Gate: largest accepted rotation correction, degrees.
    pub gate_max_rotation_deg: f64,
    /// Per-frame time budget in milliseconds, counted from the start of tracking a frame: the
    /// photometric refinement stops at its first iteration boundary past it, so a live caller is
    /// not stalled (the frame can overrun it by one solver iteration plus two renders). 0: no
    /// budget (every preset). Results then depend on machine load, so deterministic mode refuses
    /// a budget.
    pub frame_time_budget_ms: f64,
    /// An interval between two accepted frames longer than this, seconds, is a gap (frames not
    /// delivered): counted in `SlamStatus::timestamp_gaps` and logged; the motion model bridges
    /// it (its prediction scales with the interval).
    pub gap_s: f64,
    /// Map prior: correspondences the map's render cannot lift (too transparent there, a depth
    /// edge) take the 3D point of their feature track as the local window triangulated it
    /// after the last bundle adjustment (`pointmap::Landmarks`). `false` is the paper's path
    /// (render depth only).
    pub landmarks: bool,
    /// Feature tracks (the geometric front end): refine each KLT track's window as an affine
    /// warp after the translation converges (`imgproc::klt::KltConfig::affine`). `false` is the
    /// translation-only tracker.
    pub klt_affine: bool,
    /// The keyframe decision's thresholds (`tracking::keyframe_policy`).
    pub keyframe: KeyframeSection,
}

/// The keyframe decision's thresholds: the reference's (MonoGS `Training.kf_*`) by default.
/// Higher translation fractions or a lower IoU make fewer keyframes, each of which costs a bundle
/// adjustment.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KeyframeSection {
    /// Covisibility IoU with the last keyframe below which a view is new enough (0.9).
    pub max_iou: f64,
    /// A keyframe whatever the overlap when the camera moved more than this x the median
    /// rendered depth (0.08).
    pub translation_fraction: f64,
    /// With the IoU below `max_iou`, a keyframe when the camera moved more than this x the
    /// median rendered depth (0.05).
    pub min_translation_fraction: f64,
}

impl Default for KeyframeSection {
    fn default() -> Self {
        let p = KeyframePolicyConfig::default();
        Self {
            max_iou: p.max_iou,
            translation_fraction: p.translation_fraction,
            min_translation_fraction: p.min_translation_fraction,
        }
    }
}

impl Default for TrackingSection {
    fn default() -> Self {
        Self {
            frontend: FrontendKind::Geometric,
            prior: PriorMode::Map,
            motion_fallback: true,
            motion_steps: 1,
            solver: SolverKind::Adam,
            max_iterations: 100,
            gate_step_fraction: 0.3,
            gate_max_rotation_deg: 2.0,
            frame_time_budget_ms: 0.0,
            gap_s: 0.5,
            landmarks: false,
            klt_affine: false,
            keyframe: KeyframeSection::default(),
        }
    }
}

/// Mapping.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MappingSection {
    /// Keyframes in the local window (|W|).
    pub window_size: usize,
    /// Newest window poses optimised with the map (the first keyframe stays fixed).
    pub pose_window: usize,
    /// Iterations per new keyframe.
    pub iterations_per_keyframe: usize,
    /// Iterations of the initial BA when the window first fills.
    pub initial_ba_iterations: usize,
    /// Iterations fitting the initial map.
    pub init_iterations: usize,
    /// Random older keyframes added to every iteration.
    pub random_older_keyframes: usize,
    /// Window keyframes rendered per bundle-adjustment iteration, the newest included (the
    /// others drawn favouring the least optimised; the random older keyframes come on top);
    /// 0 renders the whole window, the paper's schedule. The densify and learning-rate
    /// schedules count rendered views, so sampling does not thin densification
    /// (`crate::mapping::ba::schedule`).
    pub views_per_iteration: usize,
    /// Convergence stop of each bundle adjustment: iterations per compared window; 0 is off
    /// (the paper runs every iteration).
    pub early_stop_window: usize,
    /// The stop's threshold: a relative decrease of the windowed mean loss below this ends the
    /// call.
    pub early_stop_min_decrease: f64,
    /// No bundle adjustment stops before this many iterations.
    pub early_stop_min_iterations: usize,
    /// Weight of the isotropic regulariser (eq. 11-12).
    pub lambda_iso: f64,
    /// Adaptive learning rate from keyframe rotation (eq. 13).
    pub adaptive_lr: bool,
    /// Keyframes held in full (window included; memory cap): older ones are archived.
    pub max_stored_keyframes: usize,
    /// Archived keyframes kept (pose, covisibility, place descriptor, thumbnail: a few KB each);
    /// beyond it the oldest are forgotten.
    pub max_archived_keyframes: usize,
    /// A learnable background colour (sky model).
    pub learn_background: bool,
    /// Sky masks for the bundle adjustment: each keyframe's pixels that the map leaves
    /// transparent, that are bright and that connect to the image's top row count as sky, where
    /// the mapping loss drives the map's opacity down so that the learnt background colour
    /// shows (`crate::mapping::sky`). Off by default: on the synthetic street it made tracking
    /// and rendering worse (README, "Sky masks").
    pub sky_mask: bool,
    /// How the pointmap prior (`tracking.prior = "pointmap"`) gets its scale per pair: `fit`
    /// (a robust fit against the map's rendered depth, default), `chained` (the paper's
    /// scale mapper, eq. 9-10) or `fixed` (the ablation without a scale mapper: the first
    /// pair's scale for all; `crate::system::pair_scale`).
    pub pointmap_scale: crate::system::pair_scale::PointmapScaleMode,
    /// Keep each keyframe's bundle-adjusted pose within the tracker's trust region of its
    /// tracked pose (the gate's `tracking.gate_step_fraction` of its tracked step from the
    /// previous keyframe, at least 1 % of its median depth, and `tracking.gate_max_rotation_deg`;
    /// `crate::mapping::ba::pose_anchor`). On by default; off (the `paper` preset) is the
    /// paper: the BA moves the poses freely. README, "Unseen roads", has the figures.
    pub pose_trust: bool,
    /// Final colour refinement on `finish()` (`ogs_finish`, the daemon's shutdown save, `opengs
    /// run`): iterations, one stored keyframe each, optimising the map with every pose held
    /// (`crate::mapping::ba::colour_refinement`); 0 is off. The reference runs 26,000.
    pub final_refinement_iterations: usize,
    /// The refinement's wall-time budget in seconds, 0 = none. A run the budget cuts depends on
    /// the machine's speed (reported in `metrics.json`), so the `ci` preset has none.
    pub final_refinement_max_s: f64,
    /// Detail densification in the final refinement: clone and split (3DGS's rule) after every
    /// this many of its iterations, in the first half of its iterations and of its time budget;
    /// 0 is off (`crate::mapping::ba::colour_refinement`). 100 in `reference` (its 26,000
    /// iterations are for a GPU); off in `paper` (the reference code does not), `cpu` and `ci`
    /// (too few iterations for it to pay: README, "Map quality").
    pub final_refinement_densify_every: usize,
    /// The most the refinement's densification may grow the map, as a multiple of its size
    /// when the refinement began (the budget bounds it too).
    pub final_refinement_densify_max_growth: f64,
    /// Smallest parallax, degrees, at which a window track is triangulated into new Gaussians
    /// (`mapping::triangulate`; 1.0 in every preset). Higher keeps only better-determined
    /// points and fewer of them.
    pub min_parallax_deg: f64,
    /// The densification's prune threshold during mapping: a Gaussian whose opacity is below it
    /// at a densify step is removed (`crate::mapping::densify`). The reference's 0.7 (its
    /// `gaussian_th`) is the default.
    pub densify_min_opacity: f32,
    /// The mean screen-space gradient (NDC units) at or above which a Gaussian is cloned or
    /// split (3DGS's 2e-4, the default).
    pub densify_grad_threshold: f32,
    /// Localisation-only mode: frames are tracked against a loaded map
    /// ([`crate::system::Slam::load_session`]) that stays as it is: no keyframe reaches the
    /// mapper, so nothing is inserted, densified, pruned or bundle-adjusted. An instance in this
    /// mode has no way to build a map, so it refuses frames until a session is loaded.
    pub localisation_only: bool,
}

impl Default for MappingSection {
    fn default() -> Self {
        Self {
            window_size: 8,
            pose_window: 3,
            iterations_per_keyframe: 150,
            initial_ba_iterations: 300,
            init_iterations: 1050,
            random_older_keyframes: 2,
            views_per_iteration: 0,
            early_stop_window: 0,
            early_stop_min_decrease: 0.002,
            early_stop_min_iterations: 20,
            lambda_iso: 10.0,
            adaptive_lr: true,
            max_stored_keyframes: 256,
            max_archived_keyframes: 100_000,
            learn_background: true,
            sky_mask: false,
            pose_trust: true,
            final_refinement_iterations: 26_000,
            final_refinement_max_s: 10.0,
            final_refinement_densify_every: 100,
            final_refinement_densify_max_growth: 4.0,
            min_parallax_deg: crate::mapping::triangulate::TriangulationConfig::default()
                .min_parallax_deg,
            densify_min_opacity: 0.7,
            densify_grad_threshold: 2e-4,
            pointmap_scale: crate::system::pair_scale::PointmapScaleMode::Fit,
            localisation_only: false,
        }
    }
}

/// The map's memory budget.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BudgetSection {
    /// Most Gaussians the map may hold.
    pub max_gaussians: usize,
    /// Most bytes the map may take, optimiser state and GPU mirrors included.
    pub max_bytes: u64,
}

impl Default for BudgetSection {
    /// 2 million Gaussians and 2 GiB: room for a long drive at the reference density on an
    /// edge computer with 8 GiB or more (a Gaussian with Adam state costs ~500 bytes).
    fn default() -> Self {
        Self {
            max_gaussians: 2_000_000,
            max_bytes: 2 << 30,
        }
    }
}

/// Threads, determinism and time budgets.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RuntimeSection {
    /// Rasterizer backend.
    pub backend: BackendKind,
    /// Map on a thread of its own (live use). Off: mapping runs inline after each keyframe.
    pub async_mapping: bool,
    /// Bit-identical results: CPU backend, inline mapping, fixed thread count, seeded RNG.
    pub deterministic: bool,
    /// Worker threads of the CPU rasterizer (0 = all cores; deterministic mode needs > 0).
    pub threads: usize,
    /// Seed of every random choice.
    pub seed: u64,
    /// Largest accepted gap between two external poses used for interpolation, seconds.
    pub max_external_pose_gap_s: f64,
}

impl Default for RuntimeSection {
    fn default() -> Self {
        Self {
            backend: BackendKind::Auto,
            async_mapping: true,
            deterministic: false,
            threads: 0,
            seed: 0,
            max_external_pose_gap_s: 0.5,
        }
    }
}

/// Everything a [`crate::system::Slam`] is built from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SlamConfig {
    /// The camera.
    pub camera: CameraSection,
    /// Frame preparation.
    pub frame: FrameSection,
    /// Tracking.
    pub tracking: TrackingSection,
    /// Mapping.
    pub mapping: MappingSection,
    /// Memory budget.
    pub budget: BudgetSection,
    /// Runtime.
    pub runtime: RuntimeSection,
}

impl Default for SlamConfig {
    fn default() -> Self {
        Self {
            camera: CameraSection::default(),
            frame: FrameSection::default(),
            tracking: TrackingSection::default(),
            mapping: MappingSection::default(),
            budget: BudgetSection::default(),
            runtime: RuntimeSection::default(),
        }
    }
}

/// A TOML error as [`Error::Parse`] at its line in `text` (0 when the error has no position).
/// The reason quotes the line, which names the key (toml's message alone does not).
fn toml_error(source: &Path, text: &str, e: &toml::de::Error) -> Error {
    let line = e
        .span()
        .and_then(|s| text.get(..s.start))
        .map_or(0, |before| before.matches('\n').count() + 1);
    let message = e.message().trim_end();
    match text.lines().nth(line.wrapping_sub(1)).map(str::trim) {
        Some(quoted) if line > 0 && !quoted.is_empty() => {
            Error::parse(source, line, format!("{message} (`{quoted}`)"))
        }
        _ => Error::parse(source, line, message),
    }
}

/// A validation error of the file at `path`, naming it (parse errors name it already).
fn in_file(path: &Path, e: Error) -> Error {
    match e {
        Error::Parse { .. } => e,
        e => Error::invalid(format!("config file {}", path.display()), e.to_string()),
    }
}

/// `from` laid over `into`: tables merge key by key, any other value replaces.
fn merge_tables(into: &mut toml::Table, from: toml::Table) {
    for (k, v) in from {
        match (into.get_mut(&k), v) {
            (Some(toml::Value::Table(a)), toml::Value::Table(b)) => merge_tables(a, b),
            (_, v) => {
                into.insert(k, v);
            }
        }
    }
}

/// The highest camera mount accepted, metres (a mast; anything above is a unit mistake).
pub const MAX_CAMERA_HEIGHT_M: f64 = 100.0;

/// The widest and tallest camera accepted (the working images' limit, which scales <= 1 keep).
pub const MAX_CAMERA_SIDE: u32 = crate::imgproc::frame::MAX_WORKING_SIDE;

/// The most pixels a camera may have: every frame is held as RGB `f32` (12 bytes a pixel) at
/// its native size while it is prepared, so 2^26 pixels (e.g. 8192x8192) take 768 MiB; the
/// largest automotive sensors have an eighth of that.
pub const MAX_CAMERA_PIXELS: u64 = 1 << 26;

/// Named presets (module docs).
pub const PRESETS: [&str; 4] = ["reference", "paper", "cpu", "ci"];

impl SlamConfig {
    /// The preset `name` (one of [`PRESETS`]) for `camera`.
    pub fn preset(name: &str, camera: CameraSection) -> Result<Self> {
        let mut c = SlamConfig {
            camera,
            ..SlamConfig::default()
        };
        match name {
            "reference" => {}
            "paper" => {
                c.tracking.prior = PriorMode::Pointmap;
                c.mapping.pointmap_scale = crate::system::pair_scale::PointmapScaleMode::Chained;
                c.tracking.solver = SolverKind::Adam;
                c.tracking.motion_fallback = false;
                c.mapping.pose_trust = false;
                c.mapping.final_refinement_max_s = 0.0;
                // The reference's refinement does not densify.
                c.mapping.final_refinement_densify_every = 0;
            }
            "cpu" => {
                c.frame.tracking_scale = 0.5;
                c.frame.mapping_scale = 0.5;
                c.frame.pyramid_levels = 3;
                c.tracking.solver = SolverKind::Lm;
                c.tracking.max_iterations = 10;
                c.mapping.iterations_per_keyframe = 60;
                c.mapping.initial_ba_iterations = 100;
                c.mapping.init_iterations = 200;
                c.mapping.final_refinement_iterations = 1_000;
                // Densifying pays only with thousands of refinement iterations (README, "Map
                // quality"); 1,000 within 10 s on a CPU are too few.
                c.mapping.final_refinement_densify_every = 0;
                c.runtime.backend = BackendKind::Cpu;
            }
            "ci" => {
                c.frame.pyramid_levels = 2;
                c.tracking.solver = SolverKind::Lm;
                c.tracking.max_iterations = 8;
                // 60, not 30: on the KITTI 06 stride replays at 307x93, 30 iterations left the map
                // loose enough for its rendered depth (the PnP prior's 3D points) to drift the
                // scale by ~30% along a replay; 60 took the five replays' mean ATE from 0.70 m to
                // 0.20 m and the 51-frame run's from 0.185 m to 0.108 m (README, "Measured results").
                c.mapping.iterations_per_keyframe = 60;
                c.mapping.initial_ba_iterations = 40;
                c.mapping.init_iterations = 100;
                c.mapping.random_older_keyframes = 1;
                c.mapping.final_refinement_iterations = 200;
                c.mapping.final_refinement_max_s = 0.0;
                c.mapping.final_refinement_densify_every = 0;
                c.runtime.backend = BackendKind::Cpu;
                c.runtime.async_mapping = false;
                c.runtime.deterministic = true;
                c.runtime.threads = 2;
                c.budget.max_gaussians = 200_000;
            }
            other => {
                return Err(Error::invalid(
                    "config preset",
                    format!("unknown preset {other:?} (known: {})", PRESETS.join(", ")),
                ));
            }
        }
        Ok(c)
    }

    /// Parses TOML text (unknown keys are errors; absent keys take their defaults) and validates.
    /// Text that is not TOML, an unknown key or a value of the wrong type is [`Error::Parse`]
    /// (with the line); a value out of range is [`Error::InvalidInput`] naming the field.
    pub fn from_toml_str(text: &str) -> Result<Self> {
        Self::parse_toml(text, Path::new("<config text>"))?.validated()
    }

    /// Reads, parses and validates a TOML file (errors as [`SlamConfig::from_toml_str`]'s, each
    /// naming the file).
    pub fn from_toml_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::parse_toml(&text, path)?
            .validated()
            .map_err(|e| in_file(path, e))
    }

    /// This configuration with the keys of the TOML file at `path` laid over it (tables merge
    /// key by key, so a file that sets `[mapping] window_size` keeps every other key of this
    /// one), validated. Errors as [`SlamConfig::from_toml_file`]'s.
    pub fn overlaid_with_toml_file(&self, path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let file: toml::Table = toml::from_str(&text).map_err(|e| toml_error(path, &text, &e))?;
        // The file alone, for its unknown keys and wrong types at their line (absent keys take
        // defaults, so any fragment deserialises).
        Self::parse_toml(&text, path)?;
        let mut merged: toml::Table = toml::from_str(&self.to_toml_string()?)
            .map_err(|e| Error::invalid("config", e.to_string()))?;
        merge_tables(&mut merged, file);
        let text = toml::to_string(&merged).map_err(|e| Error::invalid("config", e.to_string()))?;
        Self::parse_toml(&text, path)?
            .validated()
            .map_err(|e| in_file(path, e))
    }

    fn parse_toml(text: &str, source: &Path) -> Result<Self> {
        toml::from_str(text).map_err(|e| toml_error(source, text, &e))
    }

    fn validated(self) -> Result<Self> {
        self.validate()?;
        Ok(self)
    }

    /// The TOML text of this config (what [`SlamConfig::from_toml_str`] reads back).
    pub fn to_toml_string(&self) -> Result<String> {
        toml::to_string(self).map_err(|e| Error::invalid("config", e.to_string()))
    }

    /// A stable 64-bit hash of the TOML text (FNV-1a), stored in sessions to spot a resume with
    /// a different configuration.
    pub fn hash(&self) -> u64 {
        Self::hash_text(&self.to_toml_string().unwrap_or_default())
    }

    /// [`SlamConfig::hash`] of a configuration's TOML text as written: a session checks its
    /// file against this, so that a file written before a key was added (which re-serialises
    /// with the key's default) still matches its manifest.
    pub(crate) fn hash_text(text: &str) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in text.bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
        h
    }

    /// The native intrinsics.
    pub fn intrinsics(&self) -> Result<Intrinsics> {
        let c = &self.camera;
        let k = Intrinsics {
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
            width: c.width,
            height: c.height,
        };
        k.validate()
            .map_err(|e| Error::invalid("config camera", e.to_string()))?;
        Ok(k)
    }

    /// The lens model, if any.
    pub fn distortion(&self) -> Option<RadialTangential> {
        self.camera.distortion.map(|d| RadialTangential {
            k1: d[0],
            k2: d[1],
            p1: d[2],
            p2: d[3],
            k3: d[4],
        })
    }

    /// The camera's height above the road in metres when the metric scale from it is on.
    pub fn camera_height_m(&self) -> Option<f64> {
        self.camera.height_m.filter(|&h| h > 0.0)
    }

    /// The camera's up direction in its own (OpenCV) axes: the vehicle's +z (up) through the
    /// extrinsic when one is given, else -y (a camera mounted level, looking ahead).
    pub fn camera_up(&self) -> nalgebra::Vector3<f64> {
        let up = nalgebra::Vector3::new(0.0, -1.0, 0.0);
        let Some(t) = self.camera.t_vehicle_camera else {
            return up;
        };
        match crate::geometry::Se3::from_matrix(&nalgebra::Matrix4::from_row_slice(&t)) {
            // T_vc maps camera points to the vehicle: the vehicle's z axis in camera axes is
            // R_vc^T z.
            Ok(t_vc) => t_vc
                .rotation
                .inverse()
                .act(&nalgebra::Vector3::new(0.0, 0.0, 1.0)),
            Err(_) => up,
        }
    }

    /// The final colour refinement's settings (`mapping.final_refinement_*`).
    pub(crate) fn colour_refinement(&self) -> crate::mapping::ba::ColourRefinementConfig {
        crate::mapping::ba::ColourRefinementConfig {
            iterations: self.mapping.final_refinement_iterations,
            max_seconds: self.mapping.final_refinement_max_s,
            ssim_weight: 0.2,
            seed: self.runtime.seed,
            densify: (self.mapping.final_refinement_densify_every > 0).then(|| {
                crate::mapping::ba::RefinementDensifyConfig {
                    every: self.mapping.final_refinement_densify_every,
                    max_growth: self.mapping.final_refinement_densify_max_growth,
                    ..Default::default()
                }
            }),
        }
    }

    /// Checks every field; errors name it as `section.field`.
    pub fn validate(&self) -> Result<()> {
        fn bad(field: &str, why: String) -> Error {
            Error::invalid(format!("config {field}"), why)
        }
        self.colour_refinement().validate()?;
        for (name, side) in [
            ("camera.width", self.camera.width),
            ("camera.height", self.camera.height),
        ] {
            if !(1..=MAX_CAMERA_SIDE).contains(&side) {
                return Err(bad(
                    name,
                    format!("{side} pixels is not within 1..={MAX_CAMERA_SIDE}"),
                ));
            }
        }
        let pixels = u64::from(self.camera.width) * u64::from(self.camera.height);
        if pixels > MAX_CAMERA_PIXELS {
            return Err(bad(
                "camera.width x camera.height",
                format!(
                    "{}x{} = {pixels} pixels exceeds the largest frame accepted, {MAX_CAMERA_PIXELS} pixels",
                    self.camera.width, self.camera.height
                ),
            ));
        }
        self.intrinsics()?;
        if let Some(d) = self.camera.distortion
            && !d.iter().all(|v| v.is_finite())
        {
            return Err(bad("camera.distortion", format!("{d:?} is not finite")));
        }
        if let Some(t) = self.camera.t_vehicle_camera {
            crate::geometry::Se3::from_matrix(&nalgebra::Matrix4::from_row_slice(&t))
                .map_err(|e| bad("camera.t_vehicle_camera", e.to_string()))?;
        }
        if let Some(h) = self.camera.height_m
            && !(h.is_finite() && (0.0..=MAX_CAMERA_HEIGHT_M).contains(&h))
        {
            return Err(bad(
                "camera.height_m",
                format!("{h} m is not within 0..={MAX_CAMERA_HEIGHT_M} (0 switches it off)"),
            ));
        }
        let f = &self.frame;
        for (name, s) in [
            ("frame.tracking_scale", f.tracking_scale),
            ("frame.mapping_scale", f.mapping_scale),
        ] {
            if !(s.is_finite() && s > 0.0 && s <= 1.0) {
                return Err(bad(name, format!("{s} is not in (0, 1]")));
            }
        }
        if !(1..=6).contains(&f.pyramid_levels) {
            return Err(bad(
                "frame.pyramid_levels",
                format!("{} is not in 1..=6", f.pyramid_levels),
            ));
        }
        let t = &self.tracking;
        if !(1..=10_000).contains(&t.max_iterations) {
            return Err(bad(
                "tracking.max_iterations",
                format!("{} is not in 1..=10000", t.max_iterations),
            ));
        }
        if !(t.gate_step_fraction.is_finite() && t.gate_step_fraction > 0.0) {
            return Err(bad(
                "tracking.gate_step_fraction",
                format!("{} is not > 0", t.gate_step_fraction),
            ));
        }
        if !(t.gate_max_rotation_deg.is_finite()
            && t.gate_max_rotation_deg > 0.0
            && t.gate_max_rotation_deg <= 180.0)
        {
            return Err(bad(
                "tracking.gate_max_rotation_deg",
                format!("{} is not in (0, 180]", t.gate_max_rotation_deg),
            ));
        }
        if !(t.frame_time_budget_ms.is_finite() && t.frame_time_budget_ms >= 0.0) {
            return Err(bad(
                "tracking.frame_time_budget_ms",
                format!("{} is not finite and >= 0", t.frame_time_budget_ms),
            ));
        }
        if !(t.gap_s.is_finite() && t.gap_s > 0.0) {
            return Err(bad(
                "tracking.gap_s",
                format!("{} is not finite and > 0", t.gap_s),
            ));
        }
        // Thirty steps are three seconds at 10 Hz: past that the average says little about the
        // motion now.
        if !(1..=30).contains(&t.motion_steps) {
            return Err(bad(
                "tracking.motion_steps",
                format!("{} is not in 1..=30", t.motion_steps),
            ));
        }
        if t.frame_time_budget_ms > 0.0 && self.runtime.deterministic {
            return Err(bad(
                "tracking.frame_time_budget_ms",
                format!(
                    "{} ms with runtime.deterministic = true: a time budget makes results \
                     depend on machine load",
                    t.frame_time_budget_ms
                ),
            ));
        }
        match &t.frontend {
            FrontendKind::Geometric => {}
            FrontendKind::Xfeat { model } if model.is_empty() => {
                return Err(bad("tracking.frontend.model", "is empty".into()));
            }
            FrontendKind::Dust3r { dir } if dir.is_empty() => {
                return Err(bad("tracking.frontend.dir", "is empty".into()));
            }
            _ => {}
        }
        self.policy_config().validate()?;
        let m = &self.mapping;
        if !(2..=64).contains(&m.window_size) {
            return Err(bad(
                "mapping.window_size",
                format!("{} is not in 2..=64", m.window_size),
            ));
        }
        if m.pose_window == 0 || m.pose_window >= m.window_size {
            return Err(bad(
                "mapping.pose_window",
                format!(
                    "{} is not in 1..window_size ({})",
                    m.pose_window, m.window_size
                ),
            ));
        }
        for (name, v) in [
            ("mapping.iterations_per_keyframe", m.iterations_per_keyframe),
            ("mapping.initial_ba_iterations", m.initial_ba_iterations),
            ("mapping.init_iterations", m.init_iterations),
        ] {
            if v > 100_000 {
                return Err(bad(name, format!("{v} exceeds 100000")));
            }
        }
        if m.init_iterations == 0 {
            return Err(bad("mapping.init_iterations", "must be > 0".into()));
        }
        if m.views_per_iteration > 64 {
            return Err(bad(
                "mapping.views_per_iteration",
                format!("{} exceeds 64", m.views_per_iteration),
            ));
        }
        if m.early_stop_window > 10_000 {
            return Err(bad(
                "mapping.early_stop_window",
                format!("{} exceeds 10000", m.early_stop_window),
            ));
        }
        if !(m.early_stop_min_decrease.is_finite() && m.early_stop_min_decrease >= 0.0) {
            return Err(bad(
                "mapping.early_stop_min_decrease",
                format!("{} is not finite and >= 0", m.early_stop_min_decrease),
            ));
        }
        if !(m.min_parallax_deg.is_finite()
            && m.min_parallax_deg > 0.0
            && m.min_parallax_deg <= 30.0)
        {
            return Err(bad(
                "mapping.min_parallax_deg",
                format!("{} is not in (0, 30]", m.min_parallax_deg),
            ));
        }
        if !(0.0..1.0).contains(&m.densify_min_opacity) {
            return Err(bad(
                "mapping.densify_min_opacity",
                format!("{} is not in [0, 1)", m.densify_min_opacity),
            ));
        }
        if !(m.densify_grad_threshold.is_finite() && m.densify_grad_threshold > 0.0) {
            return Err(bad(
                "mapping.densify_grad_threshold",
                format!("{} is not finite and > 0", m.densify_grad_threshold),
            ));
        }
        if m.random_older_keyframes > 16 {
            return Err(bad(
                "mapping.random_older_keyframes",
                format!("{} exceeds 16", m.random_older_keyframes),
            ));
        }
        if !(m.lambda_iso.is_finite() && m.lambda_iso >= 0.0) {
            return Err(bad(
                "mapping.lambda_iso",
                format!("{} is not >= 0", m.lambda_iso),
            ));
        }
        if m.max_stored_keyframes < m.window_size {
            return Err(bad(
                "mapping.max_stored_keyframes",
                format!(
                    "{} is below the window size {}",
                    m.max_stored_keyframes, m.window_size
                ),
            ));
        }
        if self.budget.max_gaussians == 0 || self.budget.max_bytes == 0 {
            return Err(bad(
                "budget",
                "max_gaussians and max_bytes must be > 0".into(),
            ));
        }
        let r = &self.runtime;
        if r.deterministic {
            if r.async_mapping {
                return Err(bad(
                    "runtime.async_mapping",
                    "must be false when runtime.deterministic is true".into(),
                ));
            }
            if r.backend != BackendKind::Cpu {
                return Err(bad(
                    "runtime.backend",
                    "must be \"cpu\" when runtime.deterministic is true".into(),
                ));
            }
            if r.threads == 0 {
                return Err(bad(
                    "runtime.threads",
                    "must be > 0 when runtime.deterministic is true".into(),
                ));
            }
        }
        if r.threads > 1024 {
            return Err(bad(
                "runtime.threads",
                format!("{} exceeds 1024", r.threads),
            ));
        }
        if !(r.max_external_pose_gap_s.is_finite() && r.max_external_pose_gap_s > 0.0) {
            return Err(bad(
                "runtime.max_external_pose_gap_s",
                format!("{} is not > 0", r.max_external_pose_gap_s),
            ));
        }
        Ok(())
    }
}

/// The stage configurations, derived from the one config (module docs).
impl SlamConfig {
    /// The two-view initialiser's settings: the defaults, its essential-matrix RANSAC seeded
    /// with `runtime.seed`.
    pub(crate) fn initializer_config(&self) -> InitializerConfig {
        InitializerConfig {
            essential: crate::geometry::essential::EssentialConfig {
                seed: self.runtime.seed,
                ..Default::default()
            },
            ..InitializerConfig::default()
        }
    }

    /// The tracker's settings for a map of scale `scale` (validated).
    pub(crate) fn tracker_config(&self, scale: &SceneScale) -> Result<TrackerConfig> {
        let mut c = TrackerConfig::for_scale(scale);
        let t = &self.tracking;
        c.prior_mode = t.prior;
        c.motion_fallback = t.motion_fallback;
        c.motion_steps = t.motion_steps;
        c.photometric = match t.solver {
            SolverKind::Lm => PhotometricConfig::gauss_newton(scale),
            SolverKind::Adam => PhotometricConfig::reference(scale),
        };
        c.photometric.coarsest_level = self.frame.pyramid_levels.saturating_sub(1);
        c.photometric.adam.max_iterations = t.max_iterations;
        c.photometric.lm.max_iterations = t.max_iterations;
        c.gate.max_step_fraction = t.gate_step_fraction;
        c.gate.max_rotation_deg = t.gate_max_rotation_deg;
        c.prior.landmark_fill = t.landmarks;
        c.frame_budget = (t.frame_time_budget_ms > 0.0)
            .then(|| std::time::Duration::from_secs_f64(t.frame_time_budget_ms * 1e-3));
        c.validate()?;
        Ok(c)
    }

    /// The mapper's settings for a map of scale `scale` (validated); `fixed_poses` when the
    /// poses are external.
    pub(crate) fn mapper_config(
        &self,
        scale: &SceneScale,
        fixed_poses: bool,
    ) -> Result<MapperConfig> {
        let m = &self.mapping;
        let mut c = MapperConfig::reference(scale);
        c.ba.window_size = m.window_size;
        // External poses are the truth the caller has: the BA must not move them.
        c.ba.pose_window = if fixed_poses { 0 } else { m.pose_window };
        if fixed_poses {
            c.ba.initial_pose_window = 0;
        }
        c.ba.iterations_per_keyframe = m.iterations_per_keyframe;
        c.ba.initial_iterations = m.initial_ba_iterations;
        c.ba.random_older_views = m.random_older_keyframes;
        c.ba.views_per_iteration = m.views_per_iteration;
        c.ba.early_stop = (m.early_stop_window > 0).then_some(EarlyStopConfig {
            window: m.early_stop_window,
            min_relative_decrease: m.early_stop_min_decrease,
            min_iterations: m.early_stop_min_iterations,
        });
        // `lambda_iso` is in the reference's units (a map whose first median depth is 1): the
        // regulariser is a length, so its weight follows the map's unit.
        c.ba.isotropic_weight = (m.lambda_iso * f64::from(scale.isotropic_weight()) / 10.0) as f32;
        c.ba.seed = self.runtime.seed;
        c.ba.densify.min_opacity = m.densify_min_opacity;
        c.triangulation.min_parallax_deg = m.min_parallax_deg;
        c.ba.densify.grad_threshold = m.densify_grad_threshold;
        c.landmarks = self.tracking.landmarks;
        c.ba.pose_trust = m.pose_trust.then(|| crate::mapping::ba::PoseTrustConfig {
            max_step_fraction: self.tracking.gate_step_fraction,
            max_rotation_deg: self.tracking.gate_max_rotation_deg,
            ..crate::mapping::ba::PoseTrustConfig::default()
        });
        c.ba.background.learnable = m.learn_background;
        if !m.sky_mask {
            c.sky_mask = None;
        }
        c.store.window.size = m.window_size;
        c.store.max_outside_window = m.max_stored_keyframes.saturating_sub(m.window_size);
        c.store.seed = self.runtime.seed;
        c.store.max_archived = m.max_archived_keyframes;
        if !m.adaptive_lr {
            c.adaptive_lr = None;
        }
        c.budget = MapBudget::new(self.budget.max_gaussians, self.budget.max_bytes);
        c.init_iterations = m.init_iterations;
        // External poses already give metres; the road plane would only restate them.
        if self.camera_height_m().is_some() && !fixed_poses {
            let up = self.camera_up();
            c.road_plane = Some(RoadPlaneSetup {
                fit: RoadPlaneConfig {
                    seed: self.runtime.seed,
                    ..RoadPlaneConfig::for_track_points()
                },
                up_c: [up.x, up.y, up.z],
            });
        }
        c.validate()?;
        Ok(c)
    }

    /// The keyframe policy's thresholds.
    pub(crate) fn policy_config(&self) -> KeyframePolicyConfig {
        let k = &self.tracking.keyframe;
        KeyframePolicyConfig {
            max_iou: k.max_iou,
            translation_fraction: k.translation_fraction,
            min_translation_fraction: k.min_translation_fraction,
            window_size: self.mapping.window_size,
            ..KeyframePolicyConfig::default()
        }
    }
}

#[cfg(test)]
mod tests;
