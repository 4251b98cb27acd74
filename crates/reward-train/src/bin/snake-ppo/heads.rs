//! `snake-ppo heads`: what trajectory heads say about a policy's episodes, and whether the
//! episodes did what the instruction asked.
//!
//! A policy trained on a learned reward can fool the head that trained it, so its roll-outs are
//! judged three ways: by each head on the episode as played (forward), by each head on the same
//! frames reversed (an order-aware head must score "turning green" above "turning away from
//! green"; a mean-pooled one cannot tell them apart), and by the client-side colour check at the
//! first and the last frame (the task's success: the body is not mostly the colour at the start
//! and is at the end). `--random` gives the baseline: uniform random actions.

use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::Args;
use rand::{Rng, SeedableRng, rngs::StdRng};
use reward_server::client::ConnectArgs;
use reward_train::snake::dataset::{body_colors, mostly, prompt_color};
use reward_train::snake::env::{ACTION_DIM, EPISODE_STEPS};
use reward_train::snake::learned::{Frames, HeadScorer};
use reward_train::snake::plot::{Curve, plot_curves_smoothed};
use reward_train::snake::ppo::{Agent, Episode};
use reward_train::snake::vocab::Color;
use reward_train::snake::world::Robot;
use serde::Serialize;

use crate::run::{check_seeds, load_agent, mean_sd, play, summary_of};

/// Settings of `snake-ppo heads`.
#[derive(Args, Debug, Clone)]
pub struct HeadsArgs {
    #[command(flatten)]
    connect: ConnectArgs,
    /// The policy written by training (policy.safetensors).
    #[arg(long, required_unless_present = "random", conflicts_with = "random")]
    policy: Option<PathBuf>,
    /// Uniform random actions in [-1, 1] instead of a policy (the baseline).
    #[arg(long)]
    random: bool,
    /// The instruction the heads are given (verbatim), e.g. "turn the snake green".
    #[arg(long)]
    prompt: String,
    /// The heads to score with (names the server serves).
    #[arg(long, value_delimiter = ',', default_value = "order,synth")]
    heads: Vec<String>,
    /// Roll-outs, on the training summary's colour-check seeds (1001, 1002, ...).
    #[arg(long, default_value_t = 50)]
    rollouts: u64,
    /// The colour of the colour check (by default the one the prompt names).
    #[arg(long)]
    color: Option<Color>,
    /// Start each roll-out with the whole body this colour (by default the policy's training
    /// `--start-color`, if any).
    #[arg(long, value_name = "COLOR")]
    start_color: Option<Color>,
    /// Write the figures as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Also draw the learning curves of these training runs (their episodes.jsonl) into --plot.
    #[arg(long, value_delimiter = ',', requires = "plot")]
    curves: Vec<PathBuf>,
    /// Where --curves are drawn.
    #[arg(long)]
    plot: Option<PathBuf>,
}

/// One head's mean scores of the roll-outs.
#[derive(Debug, Serialize)]
struct HeadScores {
    head: String,
    forward_mean: f32,
    forward_sd: f32,
    reversed_mean: f32,
    reversed_sd: f32,
    /// Share of roll-outs the head scores higher forward than reversed.
    forward_above_reversed: f64,
    /// Share it scores the same (within 1e-6) both ways.
    forward_equals_reversed: f64,
}

/// What `heads` measured.
#[derive(Debug, Serialize)]
struct Report {
    policy: String,
    prompt: String,
    rollouts: usize,
    color: Option<Color>,
    /// The colour each roll-out started in, if one.
    start_color: Option<Color>,
    /// Share of roll-outs mostly `color` at the first frame.
    start_share: Option<f64>,
    /// Share mostly `color` at the last frame.
    end_share: Option<f64>,
    /// Share not mostly `color` at the first frame and mostly `color` at the last: success.
    changed_to_share: Option<f64>,
    heads: Vec<HeadScores>,
}

/// Who acts.
enum Actor {
    Policy(Box<Agent>),
    Random,
}

/// A 30-step roll-out's 31 frames (the reset frame, then one after each step) and its body's
/// colours at the first and the last frame. The policy acts deterministically; random actions are
/// seeded by the roll-out's seed.
fn trajectory(
    actor: &Actor,
    robot: Robot,
    n_eval: usize,
    seed: u64,
    start_color: Option<Color>,
) -> anyhow::Result<(Frames, Vec<Color>, Vec<Color>)> {
    let mut rng = StdRng::seed_from_u64(seed ^ 0x5eed);
    let played = play(robot, n_eval, seed, start_color, |obs| match actor {
        Actor::Policy(agent) => Ok(agent.mean_actions(obs)?),
        Actor::Random => Ok((0..ACTION_DIM)
            .map(|_| rng.random_range(-1.0..=1.0f32))
            .collect()),
    })?;
    Ok((
        played.frames,
        body_colors(robot, &played.start),
        body_colors(robot, &played.end),
    ))
}

/// `snake-ppo heads`.
pub fn heads(args: &HeadsArgs) -> anyhow::Result<()> {
    if let (Some(plot), false) = (&args.plot, args.curves.is_empty()) {
        curves(plot, &args.prompt, &args.curves)?;
        println!("learning curves: {}", plot.display());
    }
    let summary = args.policy.as_deref().and_then(summary_of);
    let (actor, n_eval, name) = match &args.policy {
        Some(path) => (
            Actor::Policy(Box::new(load_agent(path)?)),
            summary.as_ref().map_or(5, |s| s.n_eval()),
            path.display().to_string(),
        ),
        None => (Actor::Random, EPISODE_STEPS, "random".to_string()),
    };
    let start_color = args
        .start_color
        .or_else(|| summary.as_ref().and_then(|s| s.start_color()));
    if args.rollouts == 0 || args.heads.is_empty() {
        bail!("nothing to measure: --rollouts is 0 or --heads is empty");
    }
    let robot = Robot::Snake;
    let (mut forward, mut reversed) = (Vec::new(), Vec::new());
    let (mut starts, mut ends) = (Vec::new(), Vec::new());
    for seed in check_seeds(args.rollouts) {
        let (frames, start, end) = trajectory(&actor, robot, n_eval, seed, start_color)?;
        let mut back = frames.clone();
        back.reverse();
        forward.push(frames);
        reversed.push(back);
        starts.push(start);
        ends.push(end);
    }
    let mut scores = Vec::new();
    for head in &args.heads {
        let mut scorer = HeadScorer::connect(&args.connect, head, &args.prompt)?;
        let f = scorer.score(forward.clone())?;
        let r = scorer.score(reversed.clone())?;
        let (forward_mean, forward_sd) = mean_sd(&f);
        let (reversed_mean, reversed_sd) = mean_sd(&r);
        let above = f.iter().zip(&r).filter(|(a, b)| *a - *b > 1e-6).count();
        let same = f
            .iter()
            .zip(&r)
            .filter(|(a, b)| (*a - *b).abs() <= 1e-6)
            .count();
        scores.push(HeadScores {
            head: head.clone(),
            forward_mean,
            forward_sd,
            reversed_mean,
            reversed_sd,
            forward_above_reversed: above as f64 / f.len() as f64,
            forward_equals_reversed: same as f64 / f.len() as f64,
        });
    }
    let color = args.color.or_else(|| prompt_color(&args.prompt));
    let n = starts.len() as f64;
    let share =
        |pick: &dyn Fn(usize) -> bool| (0..starts.len()).filter(|&k| pick(k)).count() as f64 / n;
    let report = Report {
        policy: name,
        prompt: args.prompt.clone(),
        rollouts: starts.len(),
        color,
        start_color,
        start_share: color.map(|c| share(&|k| mostly(&starts[k], c))),
        end_share: color.map(|c| share(&|k| mostly(&ends[k], c))),
        changed_to_share: color.map(|c| share(&|k| !mostly(&starts[k], c) && mostly(&ends[k], c))),
        heads: scores,
    };
    println!(
        "{}: \"{}\", {} roll-outs",
        report.policy, report.prompt, report.rollouts
    );
    println!(
        "| head | forward | reversed | forward > reversed | forward = reversed |\n|---|---:|---:|---:|---:|"
    );
    for h in &report.heads {
        println!(
            "| {} | {:.3} ± {:.3} | {:.3} ± {:.3} | {:.0}% | {:.0}% |",
            h.head,
            h.forward_mean,
            h.forward_sd,
            h.reversed_mean,
            h.reversed_sd,
            100.0 * h.forward_above_reversed,
            100.0 * h.forward_equals_reversed
        );
    }
    if let (Some(c), Some(s), Some(e), Some(ch)) = (
        color,
        report.start_share,
        report.end_share,
        report.changed_to_share,
    ) {
        println!(
            "colour check ({c}): {:.0}% mostly {c} at the start, {:.0}% at the end, {:.0}% turned {c}",
            100.0 * s,
            100.0 * e,
            100.0 * ch
        );
    }
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

/// Draws the episode returns of `runs` (each run's `episodes.jsonl`) into one PNG at `path`,
/// each labelled by its folder's last two names.
fn curves(path: &std::path::Path, prompt: &str, runs: &[PathBuf]) -> anyhow::Result<()> {
    let mut all = Vec::new();
    for run in runs {
        let file = run.join("episodes.jsonl");
        let text = std::fs::read_to_string(&file)
            .with_context(|| format!("cannot read {}", file.display()))?;
        let points = text
            .lines()
            .map(|l| {
                let e: Episode = serde_json::from_str(l)
                    .with_context(|| format!("bad line in {}", file.display()))?;
                Ok((e.global_step as f64, f64::from(e.episode_return)))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let label: Vec<String> = run
            .components()
            .rev()
            .take(2)
            .map(|c| c.as_os_str().to_string_lossy().to_string())
            .collect();
        all.push(Curve {
            label: label.into_iter().rev().collect::<Vec<_>>().join("/"),
            points,
        });
    }
    plot_curves_smoothed(
        path,
        &format!("learned reward inside PPO: \"{prompt}\""),
        "environment steps",
        "episode reward (head score)",
        &all,
        40,
    )?;
    Ok(())
}
