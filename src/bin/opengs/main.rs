//! `opengs`: the command-line tool (datasets, evaluation, synthetic data, reports).
//!
//! Each subcommand lives in its own file; this file only parses and dispatches.

use clap::{Parser, Subcommand};

mod demo_cmd;
mod eval_cmd;
mod plot_plane;
mod render_cmd;
mod report;
mod run_cmd;
mod soak_cmd;
mod stride_cmd;
mod synth_cmd;

#[derive(Parser)]
#[command(
    name = "opengs",
    version,
    about = "RGB-only Gaussian Splatting SLAM for outdoor scenes"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    // Subcommands are added here, one module each.
    /// Run the embedded default end to end (synthetic street, geometric front end) and print
    /// its ATE and PSNR.
    Demo(demo_cmd::DemoArgs),
    /// Run a dataset through the SLAM system and write a results directory with a report.
    Run(Box<run_cmd::RunArgs>),
    /// Render a saved map from a pose.
    Render(render_cmd::RenderArgs),
    /// Evaluate results against ground truth (trajectory error).
    Eval(eval_cmd::EvalArgs),
    /// Write a synthetic sequence (the street or, with `--scene highway`, the highway: images,
    /// depth, ground truth) to a directory.
    Synth(synth_cmd::SynthArgs),
    /// Push thousands of frames of the synthetic loop route through the system, sampling memory,
    /// map size, keyframe storage and tracking time after every frame (CSV, JSON, plot).
    Soak(soak_cmd::SoakArgs),
    /// Write a variable-stride frame list (seeded steps of 1..=N frames) for `run --frames`.
    StrideList(stride_cmd::StrideListArgs),
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result: anyhow_like::Result = match cli.command {
        Command::Demo(args) => demo_cmd::run(args),
        Command::Run(args) => run_cmd::run(*args),
        Command::Render(args) => render_cmd::run(args),
        Command::Eval(args) => eval_cmd::run(args),
        Command::Synth(args) => synth_cmd::run(args),
        Command::Soak(args) => soak_cmd::run(args),
        Command::StrideList(args) => stride_cmd::run(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

mod anyhow_like {
    /// The CLI's result: any library error, displayed to the user.
    pub type Result = std::result::Result<(), Box<dyn std::error::Error>>;
}
