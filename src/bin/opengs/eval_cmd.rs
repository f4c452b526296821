//! `opengs eval`: evaluation of results from files (trajectory error against ground truth).

use std::path::PathBuf;

use clap::{Args, Subcommand, ValueEnum};
use opengs_slam::Error;
use opengs_slam::eval::{
    AlignMode, Association, AteOptions, AteResult, Trajectory, ate, read_kitti, read_tum,
};

/// `opengs eval ...`
#[derive(Args)]
pub struct EvalArgs {
    #[command(subcommand)]
    command: EvalCommand,
}

#[derive(Subcommand)]
enum EvalCommand {
    /// Absolute trajectory error (as `evo_ape`): RMSE of the camera positions after alignment.
    Ate(AteArgs),
}

#[derive(Args)]
struct AteArgs {
    /// Ground-truth trajectory file (camera-to-world poses).
    #[arg(long, value_name = "FILE")]
    gt: PathBuf,
    /// Estimated trajectory file (camera-to-world poses).
    #[arg(long, value_name = "FILE")]
    est: PathBuf,
    /// File format of both trajectories. TUM poses are associated by timestamp, KITTI poses
    /// (no timestamps) by line order.
    #[arg(long, value_enum, default_value_t = Format::Tum)]
    format: Format,
    /// Alignment of the estimate to the ground truth before the errors are taken.
    #[arg(long, value_enum, default_value_t = Align::Sim3)]
    align: Align,
    /// Largest timestamp difference, in seconds, for a pose pair (TUM only; default 0.01, as
    /// evo's --t_max_diff).
    #[arg(long, value_name = "S")]
    t_max_diff: Option<f64>,
    /// Print JSON (`rmse`, `matched`, `scale`, ...) instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Clone, Copy, ValueEnum)]
enum Format {
    /// `timestamp tx ty tz qx qy qz qw` per line.
    Tum,
    /// 12 numbers per line: the row-major 3x4 pose matrix.
    Kitti,
}

#[derive(Clone, Copy, ValueEnum)]
enum Align {
    /// Similarity (scale estimated): evo `-as`, the usual choice for monocular SLAM.
    Sim3,
    /// Rigid (scale 1): evo `-a`.
    Se3,
    /// No alignment.
    None,
}

/// Runs `opengs eval ...`.
pub fn run(args: EvalArgs) -> crate::anyhow_like::Result {
    match args.command {
        EvalCommand::Ate(a) => run_ate(&a),
    }
}

fn run_ate(args: &AteArgs) -> crate::anyhow_like::Result {
    let (read, association): (fn(&std::path::Path) -> opengs_slam::Result<Trajectory>, _) =
        match args.format {
            Format::Tum => (
                read_tum,
                Association::Timestamp {
                    max_diff_s: args.t_max_diff.unwrap_or(0.01),
                },
            ),
            Format::Kitti => {
                if args.t_max_diff.is_some() {
                    return Err(Error::invalid(
                        "--t-max-diff",
                        "KITTI files have no timestamps (poses are paired by line order)",
                    )
                    .into());
                }
                (read_kitti, Association::Index)
            }
        };
    let align = match args.align {
        Align::Sim3 => AlignMode::Sim3,
        Align::Se3 => AlignMode::Se3,
        Align::None => AlignMode::None,
    };
    let gt = read(&args.gt)?;
    let est = read(&args.est)?;
    let result = ate(&gt, &est, &AteOptions { association, align })?;
    if args.json {
        println!("{}", json(&result, args.align));
    } else {
        print_text(&result, args.align);
    }
    Ok(())
}

fn align_name(align: Align) -> &'static str {
    match align {
        Align::Sim3 => "sim3",
        Align::Se3 => "se3",
        Align::None => "none",
    }
}

fn json(r: &AteResult, align: Align) -> serde_json::Value {
    serde_json::json!({
        "rmse": r.rmse(),
        "matched": r.matched(),
        "scale": r.scale(),
        "mean": r.stats.mean,
        "median": r.stats.median,
        "max": r.stats.max,
        "min": r.stats.min,
        "std": r.stats.std,
        "align": align_name(align),
        "gt_poses": r.gt_poses,
        "est_poses": r.est_poses,
    })
}

fn print_text(r: &AteResult, align: Align) {
    println!(
        "ATE RMSE: {:.6} m ({} alignment)",
        r.rmse(),
        align_name(align)
    );
    println!(
        "matched:  {} of {} estimated poses ({} ground-truth poses)",
        r.matched(),
        r.est_poses,
        r.gt_poses
    );
    println!("scale:    {}", r.scale());
    println!(
        "errors:   mean {:.6} m, median {:.6} m, max {:.6} m",
        r.stats.mean, r.stats.median, r.stats.max
    );
}
