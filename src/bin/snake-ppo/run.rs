//! What `snake-ppo`'s subcommands do: train with outputs, evaluate, and the Table 1 sweep.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use reward_server::proto::TemplateSet;
use reward_server::snake::clip_env::{CallStats, ClipVecEnv, RewardSource, load_references};
use reward_server::snake::env::{ACTION_DIM, EPISODE_STEPS, OBS_DIM, SnakeEnv};
use reward_server::snake::plot::{Curve, plot_curves};
use reward_server::snake::ppo::{Agent, PpoConfig, train as ppo_train};
use reward_server::snake::render::{FRAME_SIZE, save_png};
use reward_server::snake::world::Robot;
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
    Ok(summary)
}

/// Mean scaled CLIP reward of every frame of deterministic 30-step roll-outs, one per seed.
fn rollout_rewards(
    agent: &Agent,
    robot: Robot,
    n_eval: usize,
    scorer: &mut ClipVecEnv,
    seeds: &[u64],
) -> anyhow::Result<Vec<f32>> {
    let mut out = Vec::new();
    for &seed in seeds {
        let mut env = SnakeEnv::new(robot, n_eval, seed);
        let mut frames = Vec::with_capacity(EPISODE_STEPS);
        for _ in 0..EPISODE_STEPS {
            let action = agent.mean_actions(&env.obs())?;
            env.step(&action);
            frames.push(env.render());
        }
        let (rewards, _) = scorer.score(frames)?;
        out.push(mean(&rewards));
    }
    Ok(out)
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
    let mut scorer = scorer(&args.server, &args.prompt, args.templates.into())?;
    let rewards = rollout_rewards(&agent, args.robot, n_eval, &mut scorer, &args.seeds)?;
    let (m, sd) = mean_sd(&rewards);
    println!("| policy | prompt | robot | mean reward (3 seeds) |\n|---|---|---|---:|");
    println!(
        "| {} | {} | {:?} | {m:.3} ± {sd:.3} |",
        args.policy.display(),
        args.prompt,
        args.robot
    );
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
    for (name, robot, templates, reward) in &rows {
        let mut cells = Vec::new();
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
                eprintln!("training {name} / {prompt} / seed {seed} ...");
                train(&train_args)?;
                let agent = load_agent(&out.join("policy.safetensors"))?;
                // Every row is judged by the same measure: the single-prompt CLIP reward.
                let mut s = scorer(&args.server, prompt, TemplateSet::None)?;
                per_seed.push(mean(&rollout_rewards(
                    &agent,
                    *robot,
                    5,
                    &mut s,
                    &[100 + seed],
                )?));
            }
            let (m, sd) = mean_sd(&per_seed);
            cells.push(format!("{m:.3} ± {sd:.3}"));
            json.push(serde_json::json!({"row": name, "prompt": prompt, "per_seed": per_seed, "mean": m, "sd": sd}));
        }
        table += &format!("| {name} | {} |\n", cells.join(" | "));
    }
    // The random-policy baseline: untrained agents, same measure.
    let mut random_cells = Vec::new();
    for prompt in TABLE1_PROMPTS {
        let mut s = scorer(&args.server, prompt, TemplateSet::None)?;
        let per_seed: Vec<f32> = args
            .seeds
            .iter()
            .map(|&seed| {
                let agent = Agent::new(OBS_DIM, ACTION_DIM, 64, seed)?;
                Ok(mean(&rollout_rewards(
                    &agent,
                    Robot::Snake,
                    5,
                    &mut s,
                    &[100 + seed],
                )?))
            })
            .collect::<anyhow::Result<_>>()?;
        random_cells.push(format!("{:.3}", mean(&per_seed)));
    }
    table += &format!("| random policy | {} |\n", random_cells.join(" | "));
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
    let mut renderer = reward_server::snake::render::Renderer::default();
    // The manifest is written to a temporary name and renamed at the end: never half-written.
    let partial = args.out.join("captions.jsonl.partial");
    let mut manifest = std::io::BufWriter::new(std::fs::File::create(&partial)?);
    let started = Instant::now();
    for i in 0..args.count {
        let (sample, rgb) = reward_server::snake::dataset::generate(
            args.seed,
            i,
            &mut renderer,
            args.test_fraction,
        );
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
