//! `snake-ppo`: train the CLIP Snake with PPO on rewards from `reward-server`, and evaluate it.
mod density;
mod heads;
mod run;
mod table;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand, ValueEnum};
use reward_server::client::ConnectArgs;
use reward_server::proto::TemplateSet;
use reward_train::snake::vocab::{Color, UnknownName};
use reward_train::snake::world::Robot;

/// CLIP Snake: a 2D robot learns, with PPO, to look like a sentence.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    train: TrainArgs,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Train a policy (the default).
    Train(TrainArgs),
    /// Deterministic 30-step roll-outs of a saved policy: mean reward, and a colour check.
    Eval(EvalArgs),
    /// Write captioned pictures of the Snake world (images/*.png + captions.jsonl) for training a CLIP.
    Dataset(DatasetArgs),
    /// Train and evaluate the study's Table 1: five prompts; single prompt, ensembling, pixel loss, octopus.
    Table(TableArgs),
    /// The study's reward-density sweep: train one goal at several n_eval, plot and tabulate.
    Density(DensityArgs),
    /// Score deterministic roll-outs of a policy (or random ones) with trajectory heads, forward
    /// and reversed, with the colour check at the start and the end.
    Heads(heads::HeadsArgs),
}

/// Prompt templates, as the server's `TemplateSet`.
#[derive(Debug, Clone, Copy, ValueEnum, PartialEq)]
pub enum Templates {
    /// The prompt verbatim.
    None,
    /// "a photo of a {}."
    Photo,
    /// The 80 ImageNet templates (prompt ensembling).
    Imagenet80,
}

impl From<Templates> for TemplateSet {
    fn from(t: Templates) -> Self {
        match t {
            Templates::None => TemplateSet::None,
            Templates::Photo => TemplateSet::Photo,
            Templates::Imagenet80 => TemplateSet::Imagenet80,
        }
    }
}

/// Where rewards come from: `clip`, `pixel` or `head:NAME`.
#[derive(Debug, Clone, PartialEq)]
pub enum RewardKind {
    /// The server's CLIP similarity.
    Clip,
    /// Minus the mean squared pixel error to reference images (client-side).
    Pixel,
    /// The server's trajectory head of this name (`ScoreTrajectory`), on whole episodes.
    Head(String),
}

impl std::str::FromStr for RewardKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "clip" => Ok(Self::Clip),
            "pixel" => Ok(Self::Pixel),
            _ => match s.strip_prefix("head:") {
                Some(name) if !name.is_empty() => Ok(Self::Head(name.into())),
                _ => Err(format!(
                    "unknown reward {s:?}: clip, pixel or head:NAME (a head the server serves)"
                )),
            },
        }
    }
}

impl std::fmt::Display for RewardKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Clip => f.write_str("clip"),
            Self::Pixel => f.write_str("pixel"),
            Self::Head(name) => write!(f, "head:{name}"),
        }
    }
}

/// Settings of one training run.
#[derive(Args, Debug, Clone)]
pub struct TrainArgs {
    #[command(flatten)]
    connect: ConnectArgs,
    /// What the robot should look like.
    #[arg(long, default_value = "a green snake shaped as the letter L")]
    prompt: String,
    /// Which robot.
    #[arg(long, default_value = "snake")]
    robot: Robot,
    /// Prompt templates.
    #[arg(long, value_enum, default_value = "none")]
    templates: Templates,
    /// Score against the learned prompt the server serves under this name (`reward-server
    /// --prompt NAME=PATH`) instead of the text of --prompt, which still names the goal (the
    /// colour check, the plots).
    #[arg(long, value_name = "NAME", conflicts_with = "templates")]
    learned_prompt: Option<String>,
    /// Score the frame every this many steps (1, 5, 10, 20, 30).
    #[arg(long, default_value_t = 5)]
    n_eval: usize,
    /// Seed of resets, init and sampling.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Total environment steps.
    #[arg(long, default_value_t = 50_000)]
    steps: usize,
    /// Parallel environments.
    #[arg(long, default_value_t = 8)]
    envs: usize,
    /// Steps per environment per PPO rollout.
    #[arg(long, default_value_t = 120)]
    rollout: usize,
    /// Reward source: `clip`, `pixel`, or `head:NAME`, the learned reward of the server's
    /// trajectory head NAME on whole episodes (the instruction is --prompt, verbatim), mixed as
    /// `--env-weight` r_env + `--head-weight` r_learned.
    #[arg(long, default_value = "clip")]
    reward: RewardKind,
    /// Reference images for `--reward pixel`.
    #[arg(long)]
    reference: Option<PathBuf>,
    /// Weight of the CLIP (or pixel) reward (the Snake has no reward of its own).
    #[arg(long, default_value_t = 1.0)]
    clip_reward_weight: f32,
    /// With `--reward head:NAME`: alpha, the weight of r_env, the CLIP reward of --prompt on the
    /// head's clock (the Snake has no reward of its own; 0: no `Similarity` calls).
    #[arg(long, default_value_t = 0.0)]
    env_weight: f32,
    /// With `--reward head:NAME`: beta, the weight of r_learned, the head's score.
    #[arg(long, default_value_t = 1.0)]
    head_weight: f32,
    /// With `--reward head:NAME`: also score the episode so far every K steps (K divides 30;
    /// 0: only at the episode's end). Sets the observation's reward flags (replaces --n-eval).
    #[arg(long, value_name = "K", default_value_t = 0)]
    head_every: usize,
    /// Start every episode (and the colour check's roll-outs) with the whole body this colour,
    /// as the order tasks' episodes begin, instead of random colours per part.
    #[arg(long, value_name = "COLOR")]
    start_color: Option<Color>,
    /// Output directory: learning curve, frames, policy, summary.
    #[arg(long, default_value = "runs/snake")]
    out: PathBuf,
    /// No progress bar (for logs).
    #[arg(long)]
    quiet: bool,
}

impl TrainArgs {
    /// `snake-ppo train`'s settings when no flag is given: clap's defaults, read from the one
    /// place they are written.
    fn defaults() -> Self {
        #[derive(Parser)]
        struct Only {
            #[command(flatten)]
            train: TrainArgs,
        }
        Only::parse_from(["snake-ppo"]).train
    }
}

/// `--color-check`: a colour, or `none`.
#[derive(Debug, Clone, Copy)]
pub enum ColorCheck {
    /// No colour check.
    Off,
    /// The check for this colour.
    Of(Color),
}

impl std::str::FromStr for ColorCheck {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "none" => Ok(Self::Off),
            name => name
                .parse()
                .map(Self::Of)
                .map_err(|e: UnknownName| format!("{e}, or none")),
        }
    }
}

/// Settings of an evaluation.
#[derive(Args, Debug, Clone)]
pub struct EvalArgs {
    /// The policy written by training (policy.safetensors).
    #[arg(long)]
    policy: PathBuf,
    #[command(flatten)]
    connect: ConnectArgs,
    /// The prompt to score against.
    #[arg(long)]
    prompt: String,
    /// Which robot.
    #[arg(long, default_value = "snake")]
    robot: Robot,
    /// Prompt templates.
    #[arg(long, value_enum, default_value = "none")]
    templates: Templates,
    /// Score against the server's learned prompt of this name instead of the text of --prompt.
    #[arg(long, value_name = "NAME", conflicts_with = "templates")]
    learned_prompt: Option<String>,
    /// Seeds of the roll-outs.
    #[arg(long, value_delimiter = ',', default_value = "101,102,103")]
    seeds: Vec<u64>,
    /// Make this many roll-outs instead, on the training summary's colour-check seeds (1001, 1002, ...).
    #[arg(long)]
    rollouts: Option<u64>,
    /// Report the share of roll-outs whose final body is mostly this colour (one of the 8 colour
    /// names; by default the colour the prompt names, if any; `none` turns it off).
    #[arg(long, alias = "colour-check")]
    color_check: Option<ColorCheck>,
    /// Write the roll-outs' final frames as a PNG grid here.
    #[arg(long)]
    frames: Option<PathBuf>,
}

/// Settings of the dataset generator.
#[derive(Args, Debug, Clone)]
pub struct DatasetArgs {
    /// Output directory.
    #[arg(long, default_value = "data/snake-captions")]
    out: PathBuf,
    /// Pictures to write.
    #[arg(long, default_value_t = 100_000)]
    count: u64,
    /// Seed (the same seed writes the same dataset).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Fraction held out as the test split.
    #[arg(long, default_value_t = 0.1)]
    test_fraction: f64,
}

/// Settings of the Table 1 reproduction.
#[derive(Args, Debug, Clone)]
pub struct TableArgs {
    #[command(flatten)]
    connect: ConnectArgs,
    /// Training steps per run.
    #[arg(long, default_value_t = 50_000)]
    steps: usize,
    /// Training seeds.
    #[arg(long, value_delimiter = ',', default_value = "1,2,3")]
    seeds: Vec<u64>,
    /// Reference images per prompt for the pixel-loss row: DIR/<prompt with spaces as _>/*.png.
    #[arg(long)]
    references: Option<PathBuf>,
    /// Output directory (one sub-directory per run; table.md, table.json and final_frames.png at
    /// the top).
    #[arg(long, default_value = "runs/table1")]
    out: PathBuf,
    /// Deterministic evaluation roll-outs per trained policy (seeds 100 + seed, 1100 + seed, ...);
    /// a cell is the mean over training seeds of each policy's mean over its roll-outs.
    #[arg(long, default_value_t = 10)]
    eval_rollouts: u64,
    /// Reuse runs that already finished under --out (a policy and its summary.json) instead of
    /// training them again; they are still evaluated.
    #[arg(long)]
    resume: bool,
    /// Add the prompt-tuning row: train on the server's learned prompt of each goal, served
    /// under the goal's folder name (`--prompt a_green_L=models/snake-clip/prompts/a_green_L.safetensors`).
    #[arg(long)]
    learned_prompts: bool,
    /// Training runs at once (each waits on the server part of the time, so 2 keep 2 cores
    /// busier than 1; results do not depend on it).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=64))]
    jobs: u64,
    /// Add Table 2: the final frames' distances to K references per goal,
    /// DIR/<prompt with spaces as _>/*.png (the shipped `assets/prompt_references`).
    #[arg(long, value_name = "DIR")]
    distance_references: Option<PathBuf>,
}

/// Settings of the reward-density sweep.
#[derive(Args, Debug, Clone)]
pub struct DensityArgs {
    #[command(flatten)]
    connect: ConnectArgs,
    /// The goal.
    #[arg(long, default_value = "a rainbow")]
    prompt: String,
    /// The reward densities: a reward every this many steps.
    #[arg(long, value_delimiter = ',', default_value = "1,5,10,20,30")]
    n_evals: Vec<usize>,
    /// Training seeds.
    #[arg(long, value_delimiter = ',', default_value = "1,2,3")]
    seeds: Vec<u64>,
    /// Training steps per run.
    #[arg(long, default_value_t = 50_000)]
    steps: usize,
    /// Deterministic evaluation roll-outs per trained policy (seeds 100 + seed, 1100 + seed, ...).
    #[arg(long, default_value_t = 10)]
    eval_rollouts: u64,
    /// Output directory: n_eval<N>/seed<S>/ per run; learning_curves.png, final_reward.png,
    /// density.md and density.json at the top.
    #[arg(long, default_value = "runs/density")]
    out: PathBuf,
    /// Reuse runs that already finished under --out instead of training them again.
    #[arg(long)]
    resume: bool,
    /// Training runs at once (results do not depend on it).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=64))]
    jobs: u64,
}

fn main() -> ExitCode {
    // SNAKE_SERVER was this tool's own variable before every client took REWARD_SERVER; it still
    // works when REWARD_SERVER is unset. Set before any thread starts.
    if std::env::var_os("REWARD_SERVER").is_none()
        && let Some(server) = std::env::var_os("SNAKE_SERVER")
    {
        eprintln!("snake-ppo: SNAKE_SERVER is deprecated; set REWARD_SERVER instead");
        // SAFETY: nothing else runs yet; no thread can read the environment concurrently.
        unsafe { std::env::set_var("REWARD_SERVER", server) };
    }
    let cli = Cli::parse();
    let result = match cli.command {
        None => run::train(&cli.train).map(|_| ()),
        Some(Command::Train(args)) => run::train(&args).map(|_| ()),
        Some(Command::Eval(args)) => run::eval(&args),
        Some(Command::Table(args)) => table::table(&args),
        Some(Command::Density(args)) => density::density(&args),
        Some(Command::Dataset(args)) => run::dataset(&args),
        Some(Command::Heads(args)) => heads::heads(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("snake-ppo: {e:#}");
            ExitCode::FAILURE
        }
    }
}
