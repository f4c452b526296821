//! Synthetic outdoor drives with exact ground truth: a street (the embedded default sequence of
//! the demo and of the end-to-end tests) and a highway ([`SyntheticScene`]).
//!
//! The scenes are analytic and ray-cast (never rendered with the Gaussian rasterizer, which would
//! make tests circular). The street: a road with lane markings and asphalt texture that turns
//! and climbs, building facades with windows on both sides, lamp poles, parked box-cars, and a
//! sky at infinity. The highway, a tuning proxy for highway drives: three lanes and shoulders
//! (15.5 m of low-contrast asphalt with strictly periodic dashes and a chevron gore area) on an
//! embankment in open terrain, guard rails with posts every 2 m, sparse trees 12 .. 40 m out, far
//! hills 300 m and more away, and moving traffic. A vehicle camera drives along either at 10 Hz;
//! every frame comes with its exact pose and per-pixel z-depth.
//!
//! - `trajectory`: each scene's [`Drive`](trajectory::Drive): the centreline (arc length,
//!   curvature and grade profiles), the speed and the camera mount.
//! - `scene`: the layout in road coordinates, turned into analytic primitives.
//! - `traffic`: the highway's moving vehicles, posed per frame and traced beside the BVH.
//! - `raycast`: exact ray / primitive intersection and the BVH.
//! - `texture`: hashed-lattice gradient noise, band-limited.
//! - `appearance`: materials, shading and sky.
//! - `render`: supersampled colour and centre-ray depth.
//! - `writer`: the TUM-like and KITTI layouts on disk.
//!
//! What every street run guarantees (asserted by the tests from the poses, not assumed):
//! - 200 frames or more turn by at least 90 degrees, climb a 6 % grade (about 4.5 m) and both
//!   accelerate and brake (speed 5.3 .. 11.7 m/s), so a constant-velocity model is exact nowhere;
//! - already frames 10..40 turn, pitch and change speed;
//! - the path keeps clear of itself up to [`MAX_FRAMES`].
//!
//! What every highway run guarantees (`tests_highway.rs`):
//! - speed 21 .. 29 m/s (2.1 .. 2.9 m per frame), accelerating and braking;
//! - frames 0..40 are in a 250 m radius bend (radius never under 150 m; 13 degrees of turn) and
//!   pitch up a 2.5 % grade by about 0.8 degrees; 200 frames climb 8 m; the heading stays within
//!   20 degrees of world x, so the path never comes back near itself at any length;
//! - the camera is 1.5 m above the middle lane; 25 .. 45 % of each tested frame is sky;
//! - a car overtakes in the left lane (+4.5 m/s) from frame 0 and a truck in the right lane
//!   (18 m/s) is passed by frame 39: moving vehicles cover a part of every tested frame, and the
//!   ground-truth depth includes them where their pose at the frame's time puts them.
//!
//! The street's routes ([`SyntheticRoute`]): the spiral above, or a loop (`trajectory::circuit`):
//! a closed circuit of town blocks with corners, a hill and the same speed changes, driven lap
//! after lap (about 790 frames a lap), so that a long run comes back to where it has been; its
//! aliased variant gives two legs the same buildings (a place that looks like another).
//!
//! Both: the same seed gives byte-identical images; the seed varies the layout's objects and the
//! textures, never the path. The street's output does not depend on the highway's existence.
//!
//! Depth is the z-depth of the ray through each pixel's centre (`+inf` for sky); colour is the
//! tent-filtered mean of `n x n` stratified rays per pixel (see `render.rs`).

mod appearance;
mod as_sequence;
mod raycast;
mod render;
mod scene;
mod texture;
mod traffic;
pub(crate) mod trajectory;
pub(crate) mod writer;

use crate::error::{Error, Result};
use crate::geometry::{Intrinsics, Se3};
use crate::time::Timestamp;

pub use writer::{DepthFormat, ImageFormat, Layout, WriteOptions, write_sequence};

/// The longest sequence offered (the path's self-clearance is verified up to here).
pub const MAX_FRAMES: usize = 5000;
/// Most colour samples one frame may take (`width x height x n^2`); the renderer keeps them all
/// (12 bytes each) for the reconstruction filter, so this caps a frame at about 0.8 GB.
pub const MAX_SAMPLES_PER_FRAME: u64 = 1 << 26;
/// How far the street continues past the last camera, m.
const LOOKAHEAD_M: f64 = 250.0;
/// How far the highway continues past the last camera, m (its far end is open terrain).
const HIGHWAY_LOOKAHEAD_M: f64 = 800.0;

/// Which synthetic scene is rendered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SyntheticScene {
    /// A town street at 5 .. 12 m/s: two lanes, facades, parked cars, 90-degree corners,
    /// 6 % hills.
    #[default]
    Street,
    /// A highway at 20 .. 30 m/s: three lanes on an embankment in open terrain, guard rails,
    /// sparse trees, far hills (about a third of the image is sky), a 250 m radius S-bend
    /// ramp with a 2.5 % grade, and traffic (cars overtaking, trucks being passed).
    Highway,
}

impl SyntheticScene {
    /// The scene's name as the command line and file headers spell it: `street`, `highway`.
    pub fn name(self) -> &'static str {
        match self {
            SyntheticScene::Street => "street",
            SyntheticScene::Highway => "highway",
        }
    }
}

/// Which way the street's vehicle drives (the highway has one route, its own).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SyntheticRoute {
    /// A square spiral of ever longer blocks that never comes back near itself.
    #[default]
    Spiral,
    /// A closed circuit of town blocks (about 669 m: two flat 100 m straights, two 90 m
    /// straights over a 6 % hill, four 90-degree corners) driven lap after lap, about 790
    /// frames a lap: a long run comes back to where it has been.
    Loop,
    /// The loop whose third leg has the first leg's buildings, parked cars and poles (the legs
    /// are geometrically identical): a place that looks like another, the trap for place
    /// recognition.
    LoopAliased,
}

impl SyntheticRoute {
    /// The route's name as the command line spells it: `spiral`, `loop`, `loop-aliased`.
    pub fn name(self) -> &'static str {
        match self {
            SyntheticRoute::Spiral => "spiral",
            SyntheticRoute::Loop => "loop",
            SyntheticRoute::LoopAliased => "loop-aliased",
        }
    }

    /// Whether the route comes back to where it has been.
    pub fn revisits(self) -> bool {
        !matches!(self, SyntheticRoute::Spiral)
    }
}

/// How the camera's intrinsics are chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CameraModel {
    /// Square pixels, principal point at the image centre, `fx` from the horizontal field of
    /// view in degrees.
    HorizontalFov {
        /// Horizontal field of view, degrees, in (10, 150).
        degrees: f64,
    },
    /// Explicit intrinsics; their size must equal the configured width and height.
    Explicit(Intrinsics),
}

/// Configuration of a synthetic sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticConfig {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Number of frames, 1 ..= [`MAX_FRAMES`].
    pub frames: usize,
    /// Seed of the layout and textures.
    pub seed: u64,
    /// Intrinsics.
    pub camera: CameraModel,
    /// Rays per pixel side (`n x n` per pixel), 3 ..= 8.
    pub supersampling: u32,
    /// Frame rate, Hz, in [1, 100].
    pub frame_rate_hz: f64,
    /// The scene (the street by default).
    pub scene: SyntheticScene,
    /// The street's route (the spiral by default); the highway has only its own.
    pub route: SyntheticRoute,
}

impl Default for SyntheticConfig {
    /// 640 x 384, 200 frames at 10 Hz, 80-degree horizontal field of view, 3 x 3 samples.
    fn default() -> Self {
        Self {
            width: 640,
            height: 384,
            frames: 200,
            seed: 0,
            camera: CameraModel::HorizontalFov { degrees: 80.0 },
            supersampling: 3,
            frame_rate_hz: 10.0,
            scene: SyntheticScene::Street,
            route: SyntheticRoute::Spiral,
        }
    }
}

impl SyntheticConfig {
    /// Checks every field (each error names it).
    pub fn validate(&self) -> Result<()> {
        if !(8..=8192).contains(&self.width) || !(8..=8192).contains(&self.height) {
            return Err(Error::invalid(
                "synthetic.width/height",
                format!("{}x{} is outside 8..=8192", self.width, self.height),
            ));
        }
        if !(1..=MAX_FRAMES).contains(&self.frames) {
            return Err(Error::invalid(
                "synthetic.frames",
                format!("{} is outside 1..={MAX_FRAMES}", self.frames),
            ));
        }
        if !(3..=8).contains(&self.supersampling) {
            return Err(Error::invalid(
                "synthetic.supersampling",
                format!(
                    "{} is outside 3..=8 (rays per pixel side)",
                    self.supersampling
                ),
            ));
        }
        let samples = u64::from(self.width)
            * u64::from(self.height)
            * u64::from(self.supersampling * self.supersampling);
        if samples > MAX_SAMPLES_PER_FRAME {
            return Err(Error::invalid(
                "synthetic.supersampling",
                format!(
                    "{}x{} with {}x{} samples per pixel is {samples} samples, over \
                     {MAX_SAMPLES_PER_FRAME}",
                    self.width, self.height, self.supersampling, self.supersampling
                ),
            ));
        }
        if !(self.frame_rate_hz.is_finite() && (1.0..=100.0).contains(&self.frame_rate_hz)) {
            return Err(Error::invalid(
                "synthetic.frame_rate_hz",
                format!("{} is outside [1, 100]", self.frame_rate_hz),
            ));
        }
        if self.route.revisits() && self.scene != SyntheticScene::Street {
            return Err(Error::invalid(
                "synthetic.route",
                format!(
                    "the {} route is the street's; the {} drives its own",
                    self.route.name(),
                    self.scene.name()
                ),
            ));
        }
        match self.camera {
            CameraModel::HorizontalFov { degrees } => {
                if !(degrees.is_finite() && degrees > 10.0 && degrees < 150.0) {
                    return Err(Error::invalid(
                        "synthetic.camera.degrees",
                        format!("{degrees} is outside (10, 150)"),
                    ));
                }
            }
            CameraModel::Explicit(k) => {
                k.validate()?;
                if (k.width, k.height) != (self.width, self.height) {
                    return Err(Error::size_mismatch(
                        "synthetic.camera intrinsics size",
                        format!("{}x{}", self.width, self.height),
                        format!("{}x{}", k.width, k.height),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The intrinsics this configuration describes.
    pub fn intrinsics(&self) -> Result<Intrinsics> {
        self.validate()?;
        match self.camera {
            CameraModel::HorizontalFov { degrees } => {
                let f = 0.5 * f64::from(self.width) / (0.5 * degrees.to_radians()).tan();
                Intrinsics::new(
                    f,
                    f,
                    0.5 * f64::from(self.width - 1),
                    0.5 * f64::from(self.height - 1),
                    self.width,
                    self.height,
                )
            }
            CameraModel::Explicit(k) => Ok(k),
        }
    }
}

/// One rendered frame with its ground truth.
#[derive(Debug, Clone)]
pub struct SyntheticFrame {
    /// Frame index.
    pub index: usize,
    /// Capture time (frame index / frame rate).
    pub timestamp: Timestamp,
    /// The anti-aliased colour image.
    pub rgb: image::RgbImage,
    /// Row-major z-depth along the camera's optical axis, metres, of the ray through each
    /// pixel's centre; `+inf` where that ray sees the sky.
    pub depth_m: Vec<f32>,
}

impl SyntheticFrame {
    /// Row-major mask, true where the pixel centre sees the sky (infinite depth).
    pub fn sky_mask(&self) -> Vec<bool> {
        self.depth_m.iter().map(|d| d.is_infinite()).collect()
    }

    /// Depth at pixel (x, y); `None` outside the image.
    pub fn depth_at(&self, x: u32, y: u32) -> Option<f32> {
        if x >= self.rgb.width() || y >= self.rgb.height() {
            return None;
        }
        self.depth_m
            .get(y as usize * self.rgb.width() as usize + x as usize)
            .copied()
    }
}

/// The synthetic street (or highway, see [`SyntheticConfig::scene`]) sequence: poses are
/// computed at creation, images on demand.
#[derive(Debug, Clone)]
pub struct SyntheticStreet {
    config: SyntheticConfig,
    intrinsics: Intrinsics,
    drive: trajectory::Drive,
    scene: scene::Scene,
    /// Arc length of each frame's camera, m.
    arc_m: Vec<f64>,
    /// Camera-to-world pose of each frame.
    t_wc: Vec<Se3>,
}

impl SyntheticStreet {
    /// Builds the street (or highway) for `config` (validated).
    pub fn new(config: SyntheticConfig) -> Result<Self> {
        let intrinsics = config.intrinsics()?;
        let drive = trajectory::Drive::for_scene(config.scene);
        let arc_m: Vec<f64> = (0..config.frames)
            .map(|i| drive.speed.distance_at(i as f64 / config.frame_rate_hz))
            .collect();
        let last = arc_m.last().copied().unwrap_or(0.0);
        let scene = match (config.scene, config.route) {
            (SyntheticScene::Street, SyntheticRoute::Spiral) => {
                scene::Scene::new(config.seed, last + LOOKAHEAD_M)
            }
            (SyntheticScene::Street, route) => {
                scene::Scene::circuit(config.seed, route == SyntheticRoute::LoopAliased, last)
            }
            (SyntheticScene::Highway, _) => scene::Scene::highway(
                config.seed,
                &drive,
                last + HIGHWAY_LOOKAHEAD_M,
                (config.frames.max(1) - 1) as f64 / config.frame_rate_hz,
            ),
        };
        let t_wc = arc_m
            .iter()
            .map(|&s| drive.camera_t_wc(&scene.line, s))
            .collect();
        tracing::info!(
            scene = ?config.scene,
            route = config.route.name(),
            frames = config.frames,
            width = config.width,
            height = config.height,
            seed = config.seed,
            path_m = last,
            primitives = scene.primitive_count(),
            "synthetic sequence ready"
        );
        Ok(Self {
            config,
            intrinsics,
            drive,
            scene,
            arc_m,
            t_wc,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &SyntheticConfig {
        &self.config
    }

    /// The world of frame `i`: the static scene and, on the highway, the traffic at its time.
    fn frame_scene(&self, i: usize) -> traffic::FrameScene<'_> {
        match self.config.scene {
            SyntheticScene::Street => traffic::FrameScene::still(&self.scene),
            SyntheticScene::Highway => traffic::FrameScene::at(
                &self.scene,
                &self.drive,
                i as f64 / self.config.frame_rate_hz,
                scene::SCENE_START_M,
            ),
        }
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.t_wc.len()
    }

    /// Always false (a sequence has at least one frame).
    pub fn is_empty(&self) -> bool {
        self.t_wc.is_empty()
    }

    /// The camera intrinsics (the same for every frame).
    pub fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    fn check_index(&self, i: usize) -> Result<()> {
        if i >= self.len() {
            return Err(Error::invalid(
                "synthetic frame index",
                format!("{i} is not below the frame count {}", self.len()),
            ));
        }
        Ok(())
    }

    /// Exact camera-from-world pose of frame `i` (OpenCV camera axes; world z up, x along the
    /// initial heading).
    pub fn t_cw(&self, i: usize) -> Result<Se3> {
        self.check_index(i)?;
        Ok(self.t_wc[i].inverse())
    }

    /// Exact camera-to-world pose of frame `i` ("where the camera is").
    pub fn t_wc(&self, i: usize) -> Result<Se3> {
        self.check_index(i)?;
        Ok(self.t_wc[i])
    }

    /// Timestamp of frame `i`: `i / frame_rate`, rounded to the nanosecond.
    pub fn timestamp(&self, i: usize) -> Result<Timestamp> {
        self.check_index(i)?;
        Ok(Timestamp::from_nanos(
            (i as f64 * 1e9 / self.config.frame_rate_hz).round() as i64,
        ))
    }

    /// Renders frame `i` (parallel over rows; identical for any thread count).
    pub fn render(&self, i: usize) -> Result<SyntheticFrame> {
        let t_wc = self.t_wc(i)?;
        self.render_from(i, &t_wc)
    }

    /// Renders the world of frame `i` (its traffic) from the camera pose `t_wc`.
    fn render_from(&self, i: usize, t_wc: &Se3) -> Result<SyntheticFrame> {
        let appearance = appearance::Appearance {
            blocks: &self.scene.blocks,
            cars: &self.scene.cars,
            seed: self.config.seed,
        };
        let jitter_seed = texture::mix64(self.config.seed ^ 0x5eed_5a3f);
        let buffers = render::render(
            &self.frame_scene(i),
            &appearance,
            &self.intrinsics,
            t_wc,
            self.config.supersampling,
            jitter_seed,
        );
        let rgb = image::RgbImage::from_raw(self.config.width, self.config.height, buffers.rgb)
            .ok_or_else(|| {
                Error::size_mismatch(
                    "synthetic rgb buffer",
                    format!("{}x{}x3", self.config.width, self.config.height),
                    "another length",
                )
            })?;
        Ok(SyntheticFrame {
            index: i,
            timestamp: self.timestamp(i)?,
            rgb,
            depth_m: buffers.depth_m,
        })
    }

    /// One lap's length, m, on a route that comes back (`None` on the spiral and the highway).
    pub fn lap_length_m(&self) -> Option<f64> {
        (self.config.scene == SyntheticScene::Street && self.config.route.revisits())
            .then(trajectory::circuit::lap_length_m)
    }

    /// The lap frame `i` is on (0 for the first), on a route that comes back.
    pub fn lap(&self, i: usize) -> Result<Option<usize>> {
        self.check_index(i)?;
        Ok(self
            .lap_length_m()
            .map(|lap| (self.arc_m[i] / lap).floor() as usize))
    }

    /// Where frame `i` is on the road and how the vehicle moves there (descriptive: the ground
    /// truth is [`SyntheticStreet::t_cw`]).
    pub fn road_state(&self, i: usize) -> Result<RoadState> {
        self.check_index(i)?;
        let s = self.arc_m[i];
        let line = &self.scene.line;
        Ok(RoadState {
            arc_length_m: s,
            speed_mps: self
                .drive
                .speed
                .speed_at(i as f64 / self.config.frame_rate_hz),
            heading_rad: line.heading(s),
            curvature_per_m: line.curvature(s),
            pitch_rad: line.pitch(s),
            pitch_rate_per_m: line.pitch_rate(s),
        })
    }
}

/// The road and vehicle state at one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoadState {
    /// Distance driven along the centreline, m.
    pub arc_length_m: f64,
    /// Vehicle speed, m/s.
    pub speed_mps: f64,
    /// Heading of the road, radians from the world x axis, positive to the left.
    pub heading_rad: f64,
    /// Horizontal curvature, 1/m (positive: turning left).
    pub curvature_per_m: f64,
    /// Grade angle, radians (positive uphill); the camera pitches with it.
    pub pitch_rad: f64,
    /// Rate of change of the grade angle along the road, 1/m.
    pub pitch_rate_per_m: f64,
}

#[cfg(test)]
mod test_frames;
#[cfg(test)]
mod tests;
#[cfg(test)]
mod tests_highway;
#[cfg(test)]
mod tests_loop;
