//! What `snake-ppo`'s subcommands do: train with outputs, evaluate, and write the captioned
//! dataset; the roll-out and scoring helpers the Table 1 sweep ([`crate::table`]) shares.

use std::io::Write;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use reward_server::client::ConnectArgs;
use reward_train::snake::clip_env::ClipVecEnv;
use reward_train::snake::dataset::{body_colors, prompt_color, share_mostly};
use reward_train::snake::env::{ACTION_DIM, EPISODE_STEPS, OBS_DIM, SnakeEnv, split_action};
use reward_train::snake::learned::{HeadClock, HeadScorer, LearnedReward, TrajectoryStats};
use reward_train::snake::plot::{Curve, frame_grid, plot_curves};
use reward_train::snake::ppo::{Agent, HIDDEN, PpoConfig, UpdateStats, train as ppo_train};
use reward_train::snake::render::{FRAME_SIZE, save_png};
use reward_train::snake::scorer::{CallStats, Goal, RewardSource, Scorer, load_references};
use reward_train::snake::vocab::Color;
use reward_train::snake::world::{PARTS, Part, Robot};
use serde::{Deserialize, Serialize};

use crate::{ColorCheck as ColorCheckArg, DatasetArgs, EvalArgs, RewardKind, Templates, TrainArgs};

/// What a training run wrote into `summary.json`.
#[derive(Debug, Serialize, Deserialize)]
pub struct Summary {
    prompt: String,
    robot: Robot,
    templates: String,
    /// The server's learned prompt the rewards came from, if any.
    #[serde(default)]
    learned_prompt: Option<String>,
    reward: String,
    n_eval: usize,
    seed: u64,
    steps: usize,
    envs: usize,
    episodes: usize,
    first_mean_episode_reward: f32,
    final_mean_episode_reward: f32,
    best_score: Option<f32>,
    server_calls: u64,
    frames_scored: u64,
    frames_per_call: f64,
    seconds: f64,
    /// The colour check of the trained policy, when the prompt names one colour.
    #[serde(default)]
    color_check: Option<ColorCheck>,
    /// The learned reward, with `--reward head:NAME`.
    #[serde(default)]
    learned: Option<LearnedSummary>,
    /// The colour every episode started in (`--start-color`), if any.
    #[serde(default)]
    start_color: Option<Color>,
}

/// How a `--reward head:NAME` run mixed its reward, and what it sent to `ScoreTrajectory`.
#[derive(Debug, Serialize, Deserialize)]
pub struct LearnedSummary {
    /// The head.
    head: String,
    /// alpha, the weight of r_env (the CLIP reward of the prompt).
    env_weight: f32,
    /// beta, the weight of r_learned (the head's score).
    head_weight: f32,
    /// Steps between learned rewards (30: only at the episode's end).
    head_every: usize,
    /// Mean over the last tenth of the episodes of their learned return (sum of served scores,
    /// unweighted).
    final_mean_learned_return: f32,
    /// What was sent to `ScoreTrajectory`.
    calls: TrajectoryStats,
}

impl Summary {
    /// `Similarity` calls the run made.
    pub fn server_calls(&self) -> u64 {
        self.server_calls
    }

    /// Wall-clock seconds of the run.
    pub fn seconds(&self) -> f64 {
        self.seconds
    }

    /// Steps between rewards the run was trained with (the observation's flags).
    pub fn n_eval(&self) -> usize {
        self.n_eval
    }

    /// The colour every episode started in, if the run set one.
    pub fn start_color(&self) -> Option<Color> {
        self.start_color
    }
}

/// Roll-outs of the colour check (seeds `CHECK_SEED_BASE + 1 ..= CHECK_SEED_BASE + n`).
pub const CHECK_ROLLOUTS: u64 = 50;
/// The colour check's seeds start after this.
pub const CHECK_SEED_BASE: u64 = 1000;

/// Whether deterministic roll-outs end mostly in the prompt's colour.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ColorCheck {
    /// The colour looked for.
    color: Color,
    /// Roll-outs made.
    rollouts: usize,
    /// Share of roll-outs whose final body is mostly `color` (3 of 5 segments, 3 of 4 arms).
    share: f64,
    /// Per roll-out: how many body parts end `color`.
    matching_parts: Vec<usize>,
}

/// The seeds of `n` colour-check roll-outs.
pub fn check_seeds(n: u64) -> Vec<u64> {
    (CHECK_SEED_BASE + 1..=CHECK_SEED_BASE + n).collect()
}

/// A 30-step roll-out from the reset of `seed`.
pub struct Played {
    /// The reset frame, then the frame after every step (31 in all).
    pub frames: Vec<Vec<u8>>,
    /// The parts at the reset.
    pub start: [Part; PARTS],
    /// The parts after the last step.
    pub end: [Part; PARTS],
}

/// Plays a 30-step roll-out from the reset of `seed`, `act` choosing each step's action from the
/// observation.
///
/// The last step is applied to the world directly: `SnakeEnv::step` would reset the world after
/// the episode's last step, and the last frame must show where the episode ended.
pub fn play(
    robot: Robot,
    n_eval: usize,
    seed: u64,
    start: Option<Color>,
    mut act: impl FnMut(&[f32]) -> anyhow::Result<Vec<f32>>,
) -> anyhow::Result<Played> {
    let mut env = SnakeEnv::new(robot, n_eval, seed);
    env.set_start_color(start.map(Color::rgb));
    let parts = env.world().parts();
    let mut frames = Vec::with_capacity(EPISODE_STEPS + 1);
    frames.push(env.render());
    for t in 0..EPISODE_STEPS {
        let action = act(&env.obs())?;
        if t + 1 < EPISODE_STEPS {
            env.step(&action);
        } else {
            let (speeds, deltas) = split_action(&action);
            env.world_mut().step(&speeds, &deltas);
        }
        frames.push(env.render());
    }
    Ok(Played {
        frames,
        start: parts,
        end: env.world().parts(),
    })
}

/// `agent`'s deterministic roll-out: the frame after every step (30), and the final parts.
fn rollout(
    agent: &Agent,
    robot: Robot,
    n_eval: usize,
    seed: u64,
    start: Option<Color>,
) -> anyhow::Result<(Vec<Vec<u8>>, [Part; PARTS])> {
    let played = play(robot, n_eval, seed, start, |obs| {
        Ok(agent.mean_actions(obs)?)
    })?;
    Ok((played.frames[1..].to_vec(), played.end))
}

/// The colour check over `seeds`: the share of roll-outs that end mostly `color`, and their final
/// frames.
fn color_check(
    agent: &Agent,
    robot: Robot,
    n_eval: usize,
    color: Color,
    seeds: &[u64],
    start: Option<Color>,
) -> anyhow::Result<(ColorCheck, Vec<Vec<u8>>)> {
    let mut bodies = Vec::new();
    let mut finals = Vec::new();
    for &seed in seeds {
        let (frames, parts) = rollout(agent, robot, n_eval, seed, start)?;
        bodies.push(body_colors(robot, &parts));
        finals.push(frames.last().cloned().expect("a 30-step roll-out"));
    }
    let check = ColorCheck {
        color,
        rollouts: seeds.len(),
        share: share_mostly(&bodies, color),
        matching_parts: bodies
            .iter()
            .map(|b| b.iter().filter(|n| **n == color).count())
            .collect(),
    };
    Ok((check, finals))
}

/// Writes final frames as a grid of up to 10 columns, scaled up 2 times.
fn save_frames(path: &Path, title: &str, frames: Vec<Vec<u8>>) -> anyhow::Result<()> {
    let cells: Vec<Vec<Option<Vec<u8>>>> = frames
        .chunks(10)
        .map(|row| row.iter().cloned().map(Some).collect())
        .collect();
    frame_grid(path, title, &[], &[], &cells, FRAME_SIZE, 2)?;
    Ok(())
}

/// The mean of `v` (NaN when empty).
pub fn mean(v: &[f32]) -> f32 {
    if v.is_empty() {
        f32::NAN
    } else {
        v.iter().sum::<f32>() / v.len() as f32
    }
}

/// The goal of `--prompt`, `--templates` and `--learned-prompt`.
pub fn goal(prompt: &str, templates: Templates, learned: Option<&str>) -> Goal {
    match learned {
        Some(name) => Goal::Learned(name.into()),
        None => Goal::Text {
            text: prompt.into(),
            templates: templates.into(),
        },
    }
}

fn source(args: &TrainArgs) -> anyhow::Result<RewardSource> {
    Ok(match &args.reward {
        // r_env of a learned reward: the CLIP reward of the prompt.
        RewardKind::Clip | RewardKind::Head(_) => RewardSource::Clip {
            connect: args.connect.clone(),
            goal: goal(&args.prompt, args.templates, args.learned_prompt.as_deref()),
        },
        RewardKind::Pixel => {
            let dir = args
                .reference
                .as_ref()
                .context("--reward pixel needs --reference DIR with reference images")?;
            RewardSource::Pixel {
                references: load_references(dir)?,
            }
        }
    })
}

/// Trains one policy and writes its outputs under `args.out`.
pub fn train(args: &TrainArgs) -> anyhow::Result<Summary> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    // A learned reward sets the clock: its rewards land every --head-every steps (or at the
    // episode's end), and so do the observation's flags and r_env.
    let clock = match &args.reward {
        RewardKind::Head(_) => Some(HeadClock::new(args.head_every)?),
        _ => None,
    };
    let n_eval = clock.map_or(args.n_eval, HeadClock::every);
    let mut env = ClipVecEnv::new(
        args.robot,
        args.envs,
        n_eval,
        args.seed,
        Scorer::new(source(args)?)?,
        if clock.is_some() {
            args.env_weight
        } else {
            args.clip_reward_weight
        },
    )
    .with_start_color(args.start_color.map(Color::rgb));
    if let (RewardKind::Head(head), Some(clock)) = (&args.reward, clock) {
        let scorer = HeadScorer::connect(&args.connect, head, &args.prompt)?;
        env = env.with_learned(LearnedReward::new(scorer, args.head_weight, clock));
    }
    let config = PpoConfig {
        total_steps: args.steps,
        rollout_steps: args.rollout,
        seed: args.seed,
        ..Default::default()
    };
    let bar = if args.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(args.steps as u64)
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} steps, {per_sec}, {msg}",
        )
        .expect("valid template"),
    );
    bar.set_message("mean episode reward -");
    let started = Instant::now();
    let mut updates: Vec<UpdateStats> = Vec::new();
    let (agent, episodes) = ppo_train(&mut env, &config, |stats, _| {
        bar.set_position(stats.global_step.min(args.steps) as u64);
        if stats.episodes > 0 {
            bar.set_message(format!(
                "mean episode reward {:.3}, clip fraction {:.2}, explained variance {:.2}",
                stats.mean_episode_return, stats.clip_fraction, stats.explained_variance
            ));
        }
        updates.push(stats.clone());
    })?;
    bar.finish();
    let seconds = started.elapsed().as_secs_f64();
    // CleanRL's per-update diagnostics, one JSON object a line.
    reward_server::atomic_file::write_with(&args.out.join("updates.jsonl"), |w| {
        for u in &updates {
            writeln!(w, "{}", serde_json::to_string(u)?)?;
        }
        Ok(())
    })?;

    // Every episode's end step and return, one JSON object a line (what the curves are drawn from).
    reward_server::atomic_file::write_with(&args.out.join("episodes.jsonl"), |w| {
        for e in &episodes {
            writeln!(w, "{}", serde_json::to_string(e)?)?;
        }
        Ok(())
    })?;
    agent.save(&args.out.join("policy.safetensors"))?;
    let learned = match &args.reward {
        RewardKind::Head(head) => Some(write_learned(args, head, &env, n_eval, episodes.len())?),
        _ => None,
    };
    let points: Vec<(f64, f64)> = episodes
        .iter()
        .map(|e| (e.global_step as f64, f64::from(e.episode_return)))
        .collect();
    plot_curves(
        &args.out.join("learning_curve.png"),
        &match &args.reward {
            RewardKind::Clip => match &args.learned_prompt {
                None => format!(
                    "CLIP reward: \"{}\" ({:?}, n_eval {})",
                    args.prompt, args.robot, args.n_eval
                ),
                Some(name) => format!(
                    "CLIP reward: learned prompt {name} for \"{}\" ({:?}, n_eval {})",
                    args.prompt, args.robot, args.n_eval
                ),
            },
            RewardKind::Pixel => format!(
                "pixel-loss reward ({:?}, n_eval {})",
                args.robot, args.n_eval
            ),
            RewardKind::Head(head) => format!(
                "learned reward: head {head}, \"{}\" ({} r_env + {} r_head, every {n_eval} steps)",
                args.prompt, args.env_weight, args.head_weight
            ),
        },
        "environment steps",
        "episode reward",
        &[Curve {
            label: format!("seed {}", args.seed),
            points,
        }],
    )?;
    let final_frame = env.render(0);
    save_png(&args.out.join("final_frame.png"), FRAME_SIZE, &final_frame)?;
    if let Some((_, best)) = env.best() {
        save_png(&args.out.join("best_frame.png"), FRAME_SIZE, best)?;
    }
    // The colour check: deterministic roll-outs of the trained policy, named client-side.
    let color_check = match prompt_color(&args.prompt) {
        Some(color) => {
            let (check, finals) = color_check(
                &agent,
                args.robot,
                n_eval,
                color,
                &check_seeds(CHECK_ROLLOUTS),
                args.start_color,
            )?;
            save_frames(
                &args.out.join("final_frames.png"),
                &format!(
                    "\"{}\": final frames of {} roll-outs, {:.0}% mostly {color}",
                    args.prompt,
                    check.rollouts,
                    100.0 * check.share
                ),
                finals,
            )?;
            Some(check)
        }
        None => None,
    };
    let returns: Vec<f32> = episodes.iter().map(|e| e.episode_return).collect();
    let tenth = (returns.len() / 10).max(1);
    let CallStats { calls, frames } = env.stats();
    let summary = Summary {
        prompt: args.prompt.clone(),
        robot: args.robot,
        templates: format!("{:?}", args.templates).to_lowercase(),
        learned_prompt: args.learned_prompt.clone(),
        reward: args.reward.to_string(),
        n_eval,
        seed: args.seed,
        steps: args.steps,
        envs: args.envs,
        episodes: returns.len(),
        first_mean_episode_reward: mean(&returns[..tenth.min(returns.len())]),
        final_mean_episode_reward: mean(&returns[returns.len().saturating_sub(tenth)..]),
        best_score: env.best().map(|b| b.0),
        server_calls: calls,
        frames_scored: frames,
        frames_per_call: if calls == 0 {
            0.0
        } else {
            frames as f64 / calls as f64
        },
        seconds,
        color_check,
        learned,
        start_color: args.start_color,
    };
    std::fs::write(
        args.out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    println!(
        "trained {} steps in {seconds:.0} s; mean episode reward {:.3} -> {:.3}; outputs in {}",
        args.steps,
        summary.first_mean_episode_reward,
        summary.final_mean_episode_reward,
        args.out.display()
    );
    println!(
        "  learning curve: {}",
        args.out.join("learning_curve.png").display()
    );
    if let Some(c) = &summary.color_check {
        println!(
            "  colour check: {:.0}% of {} roll-outs end mostly {} (final frames: {})",
            100.0 * c.share,
            c.rollouts,
            c.color,
            args.out.join("final_frames.png").display()
        );
    }
    Ok(summary)
}

/// Writes a learned-reward run's `rewards.jsonl` (every reward's two terms) and
/// `last_trajectory/NN.png` (env 0's last scored episode, reset frame first); summarises it.
fn write_learned(
    args: &TrainArgs,
    head: &str,
    env: &ClipVecEnv,
    n_eval: usize,
    episodes: usize,
) -> anyhow::Result<LearnedSummary> {
    let log = env.reward_log();
    reward_server::atomic_file::write_with(&args.out.join("rewards.jsonl"), |w| {
        for terms in log {
            writeln!(w, "{}", serde_json::to_string(terms)?)?;
        }
        Ok(())
    })?;
    if let Some(frames) = env.last_trajectory() {
        let dir = args.out.join("last_trajectory");
        std::fs::create_dir_all(&dir)?;
        for (k, frame) in frames.iter().enumerate() {
            save_png(&dir.join(format!("{k:02}.png")), FRAME_SIZE, frame)?;
        }
    }
    // Learned returns of each environment's episodes, in order: the sum of its served scores
    // between resets (rewards land on the clock, and the last one on the episode's last step).
    let per_episode = (EPISODE_STEPS / n_eval).max(1);
    let mut by_env: Vec<Vec<f32>> = vec![Vec::new(); args.envs];
    for t in log {
        by_env[t.env].push(t.r_learned);
    }
    let mut returns: Vec<(usize, f32)> = Vec::new();
    for scores in &by_env {
        for (k, chunk) in scores.chunks(per_episode).enumerate() {
            if chunk.len() == per_episode {
                returns.push((k, chunk.iter().sum()));
            }
        }
    }
    returns.sort_by_key(|(k, _)| *k);
    let returns: Vec<f32> = returns.into_iter().map(|(_, r)| r).collect();
    let tenth = (episodes / 10).max(1).min(returns.len());
    Ok(LearnedSummary {
        head: head.into(),
        env_weight: args.env_weight,
        head_weight: args.head_weight,
        head_every: n_eval,
        final_mean_learned_return: mean(&returns[returns.len() - tenth..]),
        calls: env.trajectory_stats(),
    })
}

/// Trains `runs` on `jobs` threads at once (each run with its own server connection), or reuses
/// those that `reuse` accepts; stops starting new runs after the first failure and returns it.
///
/// A run waits on the server for part of every step, so two runs at once keep two cores busier
/// than one; a run's result does not depend on what runs beside it (its seed fixes it).
pub fn train_all(
    runs: Vec<(String, TrainArgs)>,
    jobs: usize,
    reuse: impl Fn(&TrainArgs) -> bool + Sync,
) -> anyhow::Result<()> {
    let total = runs.len();
    let queue = std::sync::Mutex::new(runs.into_iter().enumerate());
    let failed = std::sync::Mutex::new(None);
    std::thread::scope(|scope| {
        for _ in 0..jobs.clamp(1, total.max(1)) {
            scope.spawn(|| {
                loop {
                    if failed.lock().expect("not poisoned").is_some() {
                        return;
                    }
                    let Some((k, (name, run))) = queue.lock().expect("not poisoned").next() else {
                        return;
                    };
                    if reuse(&run) {
                        eprintln!("[{}/{total}] reusing {name} ({})", k + 1, run.out.display());
                        continue;
                    }
                    eprintln!("[{}/{total}] training {name} ...", k + 1);
                    if let Err(e) = train(&run).with_context(|| format!("training {name}")) {
                        failed.lock().expect("not poisoned").get_or_insert(e);
                    }
                }
            });
        }
    });
    match failed.into_inner().expect("not poisoned") {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// Whether `run` finished before: its policy and a readable summary are under its `--out`.
pub fn finished(run: &TrainArgs) -> bool {
    let policy = run.out.join("policy.safetensors");
    policy.exists() && summary_of(&policy).is_some()
}

/// The evaluation roll-outs of training seed `seed` (Table 1 and the density sweep): seeds
/// 100 + seed, 1100 + seed, ..., at least one.
pub fn eval_seeds(seed: u64, rollouts: u64) -> Vec<u64> {
    (0..rollouts.max(1))
        .map(|k| 100 + seed + 1000 * k)
        .collect()
}

/// Mean scaled CLIP reward of every frame of deterministic 30-step roll-outs, one per seed, and
/// the final frame of each roll-out.
pub fn rollouts_scored(
    agent: &Agent,
    robot: Robot,
    n_eval: usize,
    scorer: &mut Scorer,
    seeds: &[u64],
) -> anyhow::Result<(Vec<f32>, Vec<Vec<u8>>)> {
    let (mut rewards, mut finals) = (Vec::new(), Vec::new());
    for &seed in seeds {
        let (frames, _) = rollout(agent, robot, n_eval, seed, None)?;
        finals.push(frames.last().cloned().expect("a 30-step roll-out"));
        rewards.push(mean(&scorer.score(frames)?.rewards));
    }
    Ok((rewards, finals))
}

/// A policy saved by `train`.
pub fn load_agent(path: &Path) -> anyhow::Result<Agent> {
    let mut agent = Agent::new(OBS_DIM, ACTION_DIM, HIDDEN, 0)?;
    agent
        .load(path)
        .with_context(|| format!("cannot load policy {}", path.display()))?;
    Ok(agent)
}

/// A server scorer of `goal`.
pub fn scorer(connect: &ConnectArgs, goal: Goal) -> anyhow::Result<Scorer> {
    Ok(Scorer::new(RewardSource::Clip {
        connect: connect.clone(),
        goal,
    })?)
}

/// `snake-ppo eval`.
pub fn eval(args: &EvalArgs) -> anyhow::Result<()> {
    let agent = load_agent(&args.policy)?;
    let n_eval = summary_of(&args.policy).map_or(5, |s| s.n_eval);
    let seeds = match args.rollouts {
        Some(n) => check_seeds(n),
        None => args.seeds.clone(),
    };
    if seeds.is_empty() {
        bail!("no roll-outs: --seeds is empty or --rollouts is 0");
    }
    let mut scorer = scorer(
        &args.connect,
        goal(&args.prompt, args.templates, args.learned_prompt.as_deref()),
    )?;
    let (rewards, finals) = rollouts_scored(&agent, args.robot, n_eval, &mut scorer, &seeds)?;
    let (m, sd) = mean_sd(&rewards);
    println!(
        "| policy | prompt | robot | mean reward ({} roll-outs) |\n|---|---|---|---:|",
        seeds.len()
    );
    println!(
        "| {} | {} | {:?} | {m:.3} ± {sd:.3} |",
        args.policy.display(),
        args.prompt,
        args.robot
    );
    let color = match args.color_check {
        Some(ColorCheckArg::Off) => None,
        Some(ColorCheckArg::Of(c)) => Some(c),
        None => prompt_color(&args.prompt),
    };
    if let Some(color) = color {
        let start = summary_of(&args.policy).and_then(|s| s.start_color);
        let (check, _) = color_check(&agent, args.robot, n_eval, color, &seeds, start)?;
        println!(
            "colour check: {:.1}% of {} roll-outs end mostly {color} (parts {color} per roll-out: {:?})",
            100.0 * check.share,
            check.rollouts,
            check.matching_parts
        );
    }
    if let Some(path) = &args.frames {
        save_frames(
            path,
            &format!(
                "\"{}\": final frames of {} roll-outs",
                args.prompt,
                seeds.len()
            ),
            finals,
        )?;
        println!("final frames: {}", path.display());
    }
    Ok(())
}

/// The training summary beside a saved policy, when there is a readable one.
pub fn summary_of(policy: &Path) -> Option<Summary> {
    let text = std::fs::read_to_string(policy.parent()?.join("summary.json")).ok()?;
    serde_json::from_str(&text).ok()
}

/// The mean and population standard deviation of `v`.
pub fn mean_sd(v: &[f32]) -> (f32, f32) {
    let m = mean(v);
    let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f32>() / v.len().max(1) as f32;
    (m, var.sqrt())
}

/// `snake-ppo dataset`: captioned pictures for training a Snake CLIP.
pub fn dataset(args: &DatasetArgs) -> anyhow::Result<()> {
    let images = args.out.join("images");
    std::fs::create_dir_all(&images)
        .with_context(|| format!("cannot create {}", images.display()))?;
    let bar = ProgressBar::new(args.count);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} pictures, {per_sec}, eta {eta}")
            .expect("valid template"),
    );
    let mut renderer = reward_train::snake::render::Renderer::default();
    // The manifest is written to a temporary name and renamed at the end: never half-written.
    let partial = args.out.join("captions.jsonl.partial");
    let mut manifest = std::io::BufWriter::new(std::fs::File::create(&partial)?);
    let started = Instant::now();
    for i in 0..args.count {
        let (sample, rgb) =
            reward_train::snake::dataset::generate(args.seed, i, &mut renderer, args.test_fraction);
        save_png(&args.out.join(&sample.image), renderer.size(), &rgb)?;
        serde_json::to_writer(&mut manifest, &sample)?;
        manifest.write_all(b"\n")?;
        bar.inc(1);
    }
    manifest.flush()?;
    drop(manifest);
    std::fs::rename(&partial, args.out.join("captions.jsonl"))?;
    bar.finish();
    println!(
        "{} pictures in {:.1} s: {}",
        args.count,
        started.elapsed().as_secs_f64(),
        args.out.join("captions.jsonl").display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_training_seed_has_its_own_evaluation_roll_outs() {
        assert_eq!(eval_seeds(1, 3), vec![101, 1101, 2101]);
        assert_eq!(eval_seeds(2, 0), vec![102], "at least one roll-out");
    }
}
