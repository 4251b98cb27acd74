//! `reward-head`: the RoboReward recipe's tools. Build a synthetic benchmark, embed a dataset's
//! frames and instructions through a running reward server, train a head on the cached
//! embeddings, evaluate it and ablate the number of frames.
mod embed;
mod fit;
mod manifest;

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use reward_train::roboreward::manifest::RewardMap;

/// Train and evaluate trajectory reward heads over a frozen CLIP (the RoboReward recipe).
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    #[command(subcommand)]
    command: Command,
}

/// A number of frames, or every frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frames(pub usize);

impl std::str::FromStr for Frames {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "all" {
            return Ok(Self(0));
        }
        match s.parse::<usize>() {
            Ok(n) if n > 0 => Ok(Self(n)),
            _ => Err(format!(
                "{s:?} is not a positive number of frames or \"all\""
            )),
        }
    }
}

impl std::fmt::Display for Frames {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.0 {
            0 => write!(f, "all"),
            n => write!(f, "{n}"),
        }
    }
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Write the synthetic Snake benchmark: episodes of 30 frames, instructions, rewards, a manifest
    Synth(fit::SynthArgs),
    /// Write a manifest of a LeRobot dataset (v2.1 or v3.0): one episode a line, a span of its video
    Manifest(manifest::ManifestArgs),
    /// Embed a manifest's sampled frames and instructions through a server's Embed, into a cache
    Embed(embed::EmbedArgs),
    /// Train a head on a cache (Adam, MSE on z-scored rewards); writes the head, loss curve, report
    Train(fit::TrainArgs),
    /// Evaluate a head on a cache's held-out trajectories, with the zero-shot CLIP baseline
    Eval(fit::EvalArgs),
    /// Train and evaluate heads for several frame counts and seeds; one table with training times
    Ablate(fit::AblateArgs),
}

/// Parses a `--reward-map LOW:HIGH`.
pub fn parse_reward_map(s: &str) -> Result<RewardMap, String> {
    s.parse()
}

fn main() -> ExitCode {
    // The head is a small MLP: candle's thread hand-offs cost more than they save (25 epochs of
    // 1,639 trajectories took 9.4 s on 2 threads, 2.5 s on one). Set before any thread starts.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: nothing else runs yet; no thread can read the environment concurrently.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    }
    let args = Args::parse();
    let result = match args.command {
        Command::Synth(a) => fit::synth(a),
        Command::Manifest(a) => manifest::run(a),
        Command::Embed(a) => embed::run(a),
        Command::Train(a) => fit::train(a),
        Command::Eval(a) => fit::eval(a),
        Command::Ablate(a) => fit::ablate(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("reward-head: {e:#}");
            ExitCode::FAILURE
        }
    }
}
