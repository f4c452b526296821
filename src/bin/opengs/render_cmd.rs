//! `opengs render`: one view of a saved map (a PLY, or a run's / session's directory holding
//! `map.ply`) from a given pose, as a PNG.

use std::path::PathBuf;

use opengs_slam::dataset::Calibration;
use opengs_slam::geometry::Se3;
use opengs_slam::render::{Camera, CpuRasterizer, Rasterizer, RenderOptions};

/// Arguments of `opengs render`.
#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    /// A `.ply` map, or a directory with `map.ply`.
    map: PathBuf,
    /// World-from-camera pose, 16 numbers row-major.
    #[arg(
        long = "t-wc",
        num_args = 16,
        allow_negative_numbers = true,
        required = true
    )]
    t_wc: Vec<f64>,
    /// `intrinsics.txt` of the view (its size is the image's).
    #[arg(long)]
    intrinsics: PathBuf,
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
    /// Background colour, linear RGB in [0, 1].
    #[arg(long, num_args = 3, default_values_t = [0.0, 0.0, 0.0])]
    background: Vec<f32>,
}

/// Runs the subcommand.
pub fn run(args: RenderArgs) -> crate::anyhow_like::Result {
    let ply = if args.map.is_dir() {
        args.map.join("map.ply")
    } else {
        args.map.clone()
    };
    let map = opengs_slam::gaussians::load_ply(&ply)?;
    let m: [f64; 16] = args
        .t_wc
        .as_slice()
        .try_into()
        .map_err(|_| "--t-wc needs 16 numbers")?;
    let t_wc = Se3::from_matrix(&nalgebra::Matrix4::from_row_slice(&m))?;
    let k = Calibration::read(&args.intrinsics)?.intrinsics;
    let camera = Camera::new(t_wc.inverse(), k);
    let options = RenderOptions {
        background: [args.background[0], args.background[1], args.background[2]],
        ..RenderOptions::default()
    };
    let out = CpuRasterizer::new().render(&map, &camera, &options)?;
    out.color.to_rgb8().save(&args.out)?;
    tracing::info!(
        gaussians = map.len(),
        visible = out.stats.visible,
        out = %args.out.display(),
        "rendered"
    );
    Ok(())
}
