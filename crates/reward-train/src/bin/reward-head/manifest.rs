//! `reward-head manifest --lerobot DIR`: a LeRobot dataset (v2.1 or v3.0) as a manifest for
//! `embed`, checked whole before the manifest is written.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use reward_train::roboreward::lerobot::{Dataset, Options, RewardSource};
use reward_train::roboreward::manifest::RewardMap;

/// `reward-head manifest` arguments.
#[derive(Args, Debug)]
pub struct ManifestArgs {
    /// The LeRobot dataset's folder (with meta/info.json)
    #[arg(long)]
    lerobot: PathBuf,
    /// The manifest to write (JSONL; its video paths are relative to its folder)
    #[arg(long)]
    out: PathBuf,
    /// The camera (a video feature such as observation.images.top); default: the first
    #[arg(long)]
    camera: Option<String>,
    /// The reward: COLUMN (its value at the last frame), sum:COLUMN (summed over the episode) or
    /// success (next.success at the last frame, 1 or 0); default: next.reward, else success
    #[arg(long)]
    reward: Option<RewardSource>,
    /// Map the rewards LOW:HIGH onto [0, 1] as they are written (e.g. 0:300 for summed rewards)
    #[arg(long, value_parser = crate::parse_reward_map)]
    reward_map: Option<RewardMap>,
    /// One instruction for every episode instead of each episode's task text
    #[arg(long)]
    instruction: Option<String>,
    /// The manifest's dataset name (default: the folder's name)
    #[arg(long)]
    dataset: Option<String>,
}

/// Runs `manifest`.
pub fn run(args: ManifestArgs) -> anyhow::Result<()> {
    let options = Options {
        camera: args.camera,
        reward: args.reward,
        reward_map: args.reward_map,
        instruction: args.instruction,
        dataset: args.dataset,
    };
    let dataset = Dataset::read(&args.lerobot, &options)
        .with_context(|| format!("{} is not a usable LeRobot dataset", args.lerobot.display()))?;
    dataset.write_manifest(&args.out)?;
    let frames: u64 = dataset.episodes.iter().map(|e| e.frames).sum();
    println!(
        "wrote {}: {} episodes ({frames} frames) of {} (LeRobot {}), camera {}",
        args.out.display(),
        dataset.episodes.len(),
        dataset.name,
        dataset.version,
        dataset.camera
    );
    Ok(())
}
