//! What `snake-ppo`'s subcommands do: train with outputs, evaluate, and the Table 1 sweep.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use reward_server::proto::TemplateSet;
use reward_train::snake::clip_env::{CallStats, ClipVecEnv, RewardSource, load_references};
use reward_train::snake::dataset::{body_color_names, prompt_color, share_mostly};
use reward_train::snake::env::{ACTION_DIM, EPISODE_STEPS, OBS_DIM, SnakeEnv, split_action};
use reward_train::snake::plot::{Curve, frame_grid, plot_curves};
use reward_train::snake::ppo::{Agent, PpoConfig, train as ppo_train};
use reward_train::snake::render::{FRAME_SIZE, save_png};
use reward_train::snake::world::{PARTS, Part, Robot};
use serde::{Deserialize, Serialize};

use crate::{DatasetArgs, EvalArgs, RewardKind, TableArgs, TrainArgs};

/// The study's five prompts.
pub const TABLE1_PROMPTS: [&str; 5] = [
    "a vertical line",
    "a green L",
    "a red W",
    "a blue circle",
    "a rainbow",
];

/// What a training run wrote into `summary.json`.
#[derive(Debug, Serialize, Deserialize)]
pub struct Summary {
    prompt: String,
    robot: Robot,
    templates: String,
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
}

/// Roll-outs of the colour check (seeds `CHECK_SEED_BASE + 1 ..= CHECK_SEED_BASE + n`).
pub const CHECK_ROLLOUTS: u64 = 50;
/// The colour check's seeds start after this.
pub const CHECK_SEED_BASE: u64 = 1000;

/// Whether deterministic roll-outs end mostly in the prompt's colour.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ColorCheck {
    /// The colour looked for.
    color: String,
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

/// A deterministic 30-step roll-out: the frame after every step, and the final parts.
///
/// The last step is applied to the world directly: `SnakeEnv::step` would reset the world after
/// the episode's last step, and the last frame must show where the episode ended.
fn rollout(
    agent: &Agent,
    robot: Robot,
    n_eval: usize,
    seed: u64,
) -> anyhow::Result<(Vec<Vec<u8>>, [Part; PARTS])> {
    let mut env = SnakeEnv::new(robot, n_eval, seed);
    let mut frames = Vec::with_capacity(EPISODE_STEPS);
    for t in 0..EPISODE_STEPS {
        let action = agent.mean_actions(&env.obs())?;
        if t + 1 < EPISODE_STEPS {
            env.step(&action);
        } else {
            let (speeds, deltas) = split_action(&action);
            env.world_mut().step(&speeds, &deltas);
        }
        frames.push(env.render());
    }
    Ok((frames, env.world().parts()))
}

/// The colour check over `seeds`: the share of roll-outs that end mostly `color`, and their final
/// frames.
fn color_check(
    agent: &Agent,
    robot: Robot,
    n_eval: usize,
    color: &str,
    seeds: &[u64],
) -> anyhow::Result<(ColorCheck, Vec<Vec<u8>>)> {
    let mut bodies = Vec::new();
    let mut finals = Vec::new();
    for &seed in seeds {
        let (frames, parts) = rollout(agent, robot, n_eval, seed)?;
        bodies.push(body_color_names(robot, &parts));
        finals.push(frames.last().cloned().expect("a 30-step roll-out"));
    }
    let check = ColorCheck {
        color: color.to_string(),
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

fn mean(v: &[f32]) -> f32 {
    if v.is_empty() {
        f32::NAN
    } else {
        v.iter().sum::<f32>() / v.len() as f32
    }
}

fn source(args: &TrainArgs) -> anyhow::Result<RewardSource> {
    Ok(match args.reward {
        RewardKind::Clip => RewardSource::Clip {
            server: args.server.clone(),
            prompt: args.prompt.clone(),
            templates: args.templates.into(),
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
    let mut env = ClipVecEnv::new(
        args.robot,
        args.envs,
        args.n_eval,
        args.seed,
        source(args)?,
        args.env_reward_weight,
        args.clip_reward_weight,
    )?;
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
    let (agent, episodes) = ppo_train(&mut env, &config, |stats, _| {
        bar.set_position(stats.global_step.min(args.steps) as u64);
        if stats.episodes > 0 {
            bar.set_message(format!(
                "mean episode reward {:.3}",
                stats.mean_episode_return
            ));
        }
    })?;
    bar.finish();
    let seconds = started.elapsed().as_secs_f64();

    agent.save(&args.out.join("policy.safetensors"))?;
    let points: Vec<(f64, f64)> = episodes
        .iter()
        .map(|e| (e.global_step as f64, f64::from(e.episode_return)))
        .collect();
    plot_curves(
        &args.out.join("learning_curve.png"),
        &match args.reward {
            RewardKind::Clip => format!(
                "CLIP reward: \"{}\" ({:?}, n_eval {})",
                args.prompt, args.robot, args.n_eval
            ),
            RewardKind::Pixel => format!(
                "pixel-loss reward ({:?}, n_eval {})",
                args.robot, args.n_eval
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
                args.n_eval,
                color,
                &check_seeds(CHECK_ROLLOUTS),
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
        reward: format!("{:?}", args.reward).to_lowercase(),
        n_eval: args.n_eval,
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

/// Mean scaled CLIP reward of every frame of deterministic 30-step roll-outs, one per seed, and
/// the final frame of each roll-out.
fn rollouts_scored(
    agent: &Agent,
    robot: Robot,
    n_eval: usize,
    scorer: &mut ClipVecEnv,
    seeds: &[u64],
) -> anyhow::Result<(Vec<f32>, Vec<Vec<u8>>)> {
    let (mut rewards, mut finals) = (Vec::new(), Vec::new());
    for &seed in seeds {
        let (frames, _) = rollout(agent, robot, n_eval, seed)?;
        finals.push(frames.last().cloned().expect("a 30-step roll-out"));
        let (r, _) = scorer.score(frames)?;
        rewards.push(mean(&r));
    }
    Ok((rewards, finals))
}

fn load_agent(path: &Path) -> anyhow::Result<Agent> {
    let mut agent = Agent::new(OBS_DIM, ACTION_DIM, 64, 0)?;
    agent
        .load(path)
        .with_context(|| format!("cannot load policy {}", path.display()))?;
    Ok(agent)
}

fn scorer(server: &str, prompt: &str, templates: TemplateSet) -> anyhow::Result<ClipVecEnv> {
    let source = RewardSource::Clip {
        server: server.into(),
        prompt: prompt.into(),
        templates,
    };
    Ok(ClipVecEnv::new(Robot::Snake, 0, 1, 0, source, 0.0, 1.0)?)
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
    let mut scorer = scorer(&args.server, &args.prompt, args.templates.into())?;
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
    let color = match args.color_check.as_deref() {
        Some("none") => None,
        Some(c) => Some(
            reward_train::snake::dataset::COLORS
                .iter()
                .find(|p| p.0 == c)
                .map(|p| p.0)
                .with_context(|| format!("--color-check {c:?} is not one of the 8 colour names"))?,
        ),
        None => prompt_color(&args.prompt),
    };
    if let Some(color) = color {
        let (check, _) = color_check(&agent, args.robot, n_eval, color, &seeds)?;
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

fn summary_of(policy: &Path) -> Option<Summary> {
    let text = std::fs::read_to_string(policy.parent()?.join("summary.json")).ok()?;
    serde_json::from_str(&text).ok()
}

fn mean_sd(v: &[f32]) -> (f32, f32) {
    let m = mean(v);
    let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f32>() / v.len().max(1) as f32;
    (m, var.sqrt())
}

/// The evaluation roll-outs of training seed `seed`: seeds 100 + seed, 1100 + seed, ...
pub fn eval_seeds(seed: u64, rollouts: u64) -> Vec<u64> {
    (0..rollouts.max(1))
        .map(|k| 100 + seed + 1000 * k)
        .collect()
}

/// The table's name of the random-policy row of `robot`.
fn random_row(robot: Robot) -> String {
    match robot {
        Robot::Snake => "random policy".into(),
        Robot::Octopus => "random policy (octopus)".into(),
    }
}

/// `snake-ppo table`: the study's Table 1 on this server's model.
pub fn table(args: &TableArgs) -> anyhow::Result<()> {
    if args.seeds.is_empty() {
        bail!("--seeds is empty");
    }
    let rows: Vec<(&str, Robot, TemplateSet, RewardKind)> = {
        let mut r = vec![
            (
                "single prompt",
                Robot::Snake,
                TemplateSet::None,
                RewardKind::Clip,
            ),
            (
                "prompt ensembling",
                Robot::Snake,
                TemplateSet::Imagenet80,
                RewardKind::Clip,
            ),
            (
                "octopus",
                Robot::Octopus,
                TemplateSet::None,
                RewardKind::Clip,
            ),
        ];
        if args.references.is_some() {
            r.insert(
                2,
                (
                    "pixel loss",
                    Robot::Snake,
                    TemplateSet::None,
                    RewardKind::Pixel,
                ),
            );
        }
        r
    };
    let mut table = format!(
        "| row | {} |\n|---|{}\n",
        TABLE1_PROMPTS.join(" | "),
        "---:|".repeat(TABLE1_PROMPTS.len())
    );
    let mut json = Vec::new();
    // Final frames of the first seed's evaluation roll-out, per row and prompt; and row means.
    let mut frames: Vec<Vec<Option<Vec<u8>>>> = Vec::new();
    let mut means: Vec<Vec<f32>> = Vec::new();
    for (name, robot, templates, reward) in &rows {
        let mut cells = Vec::new();
        let mut frames_row = Vec::new();
        let mut means_row = Vec::new();
        for prompt in TABLE1_PROMPTS {
            let mut per_seed = Vec::new();
            for &seed in &args.seeds {
                let out: PathBuf = args
                    .out
                    .join(name.replace(' ', "_"))
                    .join(prompt.replace(' ', "_"))
                    .join(format!("seed{seed}"));
                let train_args = TrainArgs {
                    server: args.server.clone(),
                    prompt: prompt.into(),
                    robot: *robot,
                    templates: match templates {
                        TemplateSet::Imagenet80 => crate::Templates::Imagenet80,
                        _ => crate::Templates::None,
                    },
                    n_eval: 5,
                    seed,
                    steps: args.steps,
                    envs: 8,
                    rollout: 120,
                    reward: *reward,
                    reference: args
                        .references
                        .as_ref()
                        .map(|r| r.join(prompt.replace(' ', "_"))),
                    env_reward_weight: 0.0,
                    clip_reward_weight: 1.0,
                    out: out.clone(),
                    quiet: true,
                };
                let done = out.join("policy.safetensors").exists()
                    && summary_of(&out.join("policy.safetensors")).is_some();
                if args.resume && done {
                    eprintln!(
                        "reusing {name} / {prompt} / seed {seed} ({})",
                        out.display()
                    );
                } else {
                    eprintln!("training {name} / {prompt} / seed {seed} ...");
                    train(&train_args)?;
                }
                let agent = load_agent(&out.join("policy.safetensors"))?;
                // Every row is judged by the same measure: the single-prompt CLIP reward.
                let mut s = scorer(&args.server, prompt, TemplateSet::None)?;
                let (rewards, finals) = rollouts_scored(
                    &agent,
                    *robot,
                    5,
                    &mut s,
                    &eval_seeds(seed, args.eval_rollouts),
                )?;
                per_seed.push(mean(&rewards));
                if seed == args.seeds[0] {
                    frames_row.push(finals.into_iter().next());
                }
            }
            let (m, sd) = mean_sd(&per_seed);
            means_row.push(m);
            cells.push(format!("{m:.3} ± {sd:.3}"));
            json.push(serde_json::json!({"row": name, "prompt": prompt, "per_seed": per_seed, "mean": m, "sd": sd}));
        }
        table += &format!("| {name} | {} |\n", cells.join(" | "));
        frames.push(frames_row);
        means.push(means_row);
    }
    // The random-policy baselines, one per robot: untrained agents, same measure.
    let mut random_means = Vec::new();
    for robot in [Robot::Snake, Robot::Octopus] {
        let mut cells = Vec::new();
        let mut row_means = Vec::new();
        let mut row_frames = Vec::new();
        for prompt in TABLE1_PROMPTS {
            let mut s = scorer(&args.server, prompt, TemplateSet::None)?;
            let mut per_seed = Vec::new();
            for &seed in &args.seeds {
                let agent = Agent::new(OBS_DIM, ACTION_DIM, 64, seed)?;
                let (rewards, finals) = rollouts_scored(
                    &agent,
                    robot,
                    5,
                    &mut s,
                    &eval_seeds(seed, args.eval_rollouts),
                )?;
                per_seed.push(mean(&rewards));
                if seed == args.seeds[0] {
                    row_frames.push(finals.into_iter().next());
                }
            }
            let (m, sd) = mean_sd(&per_seed);
            cells.push(format!("{m:.3} ± {sd:.3}"));
            row_means.push(m);
            json.push(serde_json::json!({"row": random_row(robot), "prompt": prompt, "per_seed": per_seed, "mean": m, "sd": sd}));
        }
        table += &format!("| {} | {} |\n", random_row(robot), cells.join(" | "));
        frames.push(row_frames);
        random_means.push((robot, row_means));
    }
    // How far each row's mean is above the random policy's of the same robot.
    table += &format!(
        "\nMargin over the random policy of the same robot (row mean minus random-policy mean):\n\n| row | {} |\n|---|{}\n",
        TABLE1_PROMPTS.join(" | "),
        "---:|".repeat(TABLE1_PROMPTS.len())
    );
    for ((name, robot, ..), row) in rows.iter().zip(&means) {
        let random = &random_means
            .iter()
            .find(|r| r.0 == *robot)
            .expect("a baseline per robot")
            .1;
        let cells: Vec<String> = row
            .iter()
            .zip(random)
            .map(|(m, r)| format!("{:+.3}", m - r))
            .collect();
        table += &format!("| {name} | {} |\n", cells.join(" | "));
    }
    let mut row_labels: Vec<String> = rows.iter().map(|r| r.0.to_string()).collect();
    row_labels.extend([Robot::Snake, Robot::Octopus].map(random_row));
    std::fs::create_dir_all(&args.out)?;
    frame_grid(
        &args.out.join("final_frames.png"),
        &format!(
            "Table 1: the last frame of one evaluation roll-out per cell (training seed {}, roll-out seed {})",
            args.seeds[0],
            100 + args.seeds[0]
        ),
        &row_labels,
        &TABLE1_PROMPTS.map(String::from),
        &frames,
        FRAME_SIZE,
        2,
    )?;
    std::fs::create_dir_all(&args.out)?;
    std::fs::write(args.out.join("table.md"), &table)?;
    std::fs::write(
        args.out.join("table.json"),
        serde_json::to_string_pretty(&json)?,
    )?;
    println!("{table}");
    Ok(())
}

/// `snake-ppo dataset`: captioned pictures for training a Snake CLIP.
pub fn dataset(args: &DatasetArgs) -> anyhow::Result<()> {
    use std::io::Write;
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
