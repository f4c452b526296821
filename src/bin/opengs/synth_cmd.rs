//! `opengs synth`: writes a synthetic sequence (the street or the highway) to disk.

use std::path::PathBuf;

use opengs_slam::dataset::synthetic::{
    CameraModel, DepthFormat, ImageFormat, Layout, SyntheticConfig, SyntheticRoute, SyntheticScene,
    SyntheticStreet, WriteOptions, write_sequence,
};

/// Arguments of `opengs synth`.
#[derive(clap::Args)]
pub struct SynthArgs {
    /// Output directory (created if needed).
    #[arg(long)]
    out: PathBuf,
    /// Which scene to render.
    #[arg(long, value_enum, default_value_t = SceneArg::Street)]
    scene: SceneArg,
    /// The street's route: spiral (default), loop, loop-aliased.
    #[arg(long, value_enum, default_value_t = RouteArg::Spiral)]
    route: RouteArg,
    /// Number of frames (10 Hz).
    #[arg(long, default_value_t = 200)]
    frames: usize,
    /// Image width, pixels.
    #[arg(long, default_value_t = 640)]
    width: u32,
    /// Image height, pixels.
    #[arg(long, default_value_t = 384)]
    height: u32,
    /// Seed of the layout and textures (the path is the same for every seed).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Directory layout.
    #[arg(long, value_enum, default_value_t = LayoutArg::Tum)]
    layout: LayoutArg,
    /// Write binary PPM / 16-bit PGM frames instead of PNG.
    #[arg(long)]
    ppm: bool,
    /// Depth files: 16-bit TUM-scaled (x5000, 0 for sky or beyond 13.1 m), raw f32, both, none.
    #[arg(long, value_enum, default_value_t = DepthArg::Both)]
    depth: DepthArg,
    /// Horizontal field of view, degrees.
    #[arg(long, default_value_t = 80.0)]
    hfov_deg: f64,
    /// Rays per pixel side (n x n rays per pixel).
    #[arg(long, default_value_t = 3)]
    supersampling: u32,
}

/// The synthetic scenes, as the command line names them.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum SceneArg {
    /// A town street at 5-12 m/s: two lanes, facades, parked cars, 90-degree corners, 6 % hills.
    Street,
    /// A highway at 20-30 m/s (2-3 m per frame): three lanes, guard rails, sparse trees, far
    /// hills (about a third of the image is sky), a 250 m radius S-bend with a 2.5 % grade,
    /// overtaking cars and trucks being passed.
    Highway,
}

impl From<SceneArg> for SyntheticScene {
    fn from(arg: SceneArg) -> Self {
        match arg {
            SceneArg::Street => SyntheticScene::Street,
            SceneArg::Highway => SyntheticScene::Highway,
        }
    }
}

/// The street's routes, as the command line names them.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum RouteArg {
    /// A square spiral of ever longer blocks that never comes back near itself.
    Spiral,
    /// A 669 m circuit of town blocks (corners, a 6 % hill, speed changes) driven lap after
    /// lap, about 790 frames a lap: long runs come back to where they have been.
    Loop,
    /// The loop whose third leg has the first leg's buildings: a place that looks like another.
    LoopAliased,
}

impl From<RouteArg> for SyntheticRoute {
    fn from(arg: RouteArg) -> Self {
        match arg {
            RouteArg::Spiral => SyntheticRoute::Spiral,
            RouteArg::Loop => SyntheticRoute::Loop,
            RouteArg::LoopAliased => SyntheticRoute::LoopAliased,
        }
    }
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum LayoutArg {
    /// rgb/, depth/, rgb.txt, depth.txt, groundtruth.txt, intrinsics.txt.
    Tum,
    /// sequences/00/{image_2,calib.txt,times.txt}, poses/00.txt.
    Kitti,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum DepthArg {
    Png16,
    F32,
    Both,
    None,
}

/// Runs the subcommand.
pub fn run(args: SynthArgs) -> crate::anyhow_like::Result {
    let street = SyntheticStreet::new(SyntheticConfig {
        width: args.width,
        height: args.height,
        frames: args.frames,
        seed: args.seed,
        camera: CameraModel::HorizontalFov {
            degrees: args.hfov_deg,
        },
        supersampling: args.supersampling,
        scene: args.scene.into(),
        route: args.route.into(),
        ..SyntheticConfig::default()
    })?;
    let opts = WriteOptions {
        layout: match args.layout {
            LayoutArg::Tum => Layout::Tum,
            LayoutArg::Kitti => Layout::Kitti,
        },
        image_format: if args.ppm {
            ImageFormat::Netpbm
        } else {
            ImageFormat::Png
        },
        depth: match args.depth {
            DepthArg::Png16 => DepthFormat::Scaled16,
            DepthArg::F32 => DepthFormat::Float32,
            DepthArg::Both => DepthFormat::Both,
            DepthArg::None => DepthFormat::None,
        },
    };
    let bar = indicatif::ProgressBar::new(street.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("synth {bar:40} {pos}/{len} frames, eta {eta}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    write_sequence(&street, &args.out, &opts, |done, _| {
        bar.set_position(done as u64)
    })?;
    bar.finish_and_clear();
    tracing::info!(out = %args.out.display(), frames = street.len(), "done");
    Ok(())
}
