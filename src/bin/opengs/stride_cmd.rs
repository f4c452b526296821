//! `opengs stride-list`: writes a variable-stride frame list (steps drawn from `1..=max-step`
//! with a seed), the replays the measured table runs on KITTI 06 and the synthetic scenes.

use std::path::PathBuf;

use clap::Args;
use opengs_slam::dataset::FrameList;

#[derive(Args)]
pub struct StrideListArgs {
    /// Frames in the sequence the list is for (KITTI 06 in ../shared: 51).
    #[arg(long)]
    len: usize,
    /// Largest step between listed frames; steps are drawn uniformly from 1..=MAX_STEP.
    #[arg(long, default_value_t = 5)]
    max_step: usize,
    /// Seed of the draws (the same seed gives the same list).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Where to write the list (standard output when absent).
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(args: StrideListArgs) -> crate::anyhow_like::Result {
    let list = FrameList::variable_stride(args.len, args.max_step, args.seed)?;
    let text = list.to_text(&format!(
        "opengs stride-list --len {} --max-step {} --seed {}: {} frames; replay with \
         `opengs run ... --frames FILE` (re-timestamped uniformly)",
        args.len,
        args.max_step,
        args.seed,
        list.len()
    ));
    match &args.out {
        Some(path) => {
            std::fs::write(path, text).map_err(|e| format!("writing {}: {e}", path.display()))?
        }
        None => print!("{text}"),
    }
    Ok(())
}
