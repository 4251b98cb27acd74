//! `snake-ppo density`: the study's reward-density sweep (its Figure 5).
//!
//! The CLIP reward is given every `n_eval` steps of a 30-step episode. Denser rewards cost more
//! server calls and may or may not teach more; the study found 5 best. The sweep trains one goal
//! at each `n_eval` and seed with `snake-ppo train`'s own settings, and compares them two ways:
//! - while training, by the mean reward per *scored* step (an episode's return divided by the
//!   `floor(30 / n_eval)` steps that get a reward), since returns of different densities are sums
//!   of different numbers of rewards;
//! - after training, by the same measure as Table 1: the mean single-prompt CLIP reward of every
//!   frame of deterministic 30-step roll-outs, which does not depend on `n_eval`.

use std::path::Path;

use anyhow::{Context, bail};
use reward_train::snake::env::EPISODE_STEPS;
use reward_train::snake::plot::{Curve, plot_curves_smoothed};
use reward_train::snake::ppo::Episode;
use reward_train::snake::scorer::Goal;
use serde::Serialize;

use crate::run::{
    Summary, eval_seeds, finished, load_agent, mean, mean_sd, rollouts_scored, scorer, summary_of,
    train_all,
};
use crate::{DensityArgs, TrainArgs};

/// Steps of an episode that get a reward at `n_eval`.
fn scored_steps(n_eval: usize) -> usize {
    (EPISODE_STEPS / n_eval.max(1)).max(1)
}

/// Mean of `episodes`' reward per scored step in `bins` equal windows of `steps` environment
/// steps, as (window end, mean); windows without an episode are left out.
fn binned(episodes: &[Episode], n_eval: usize, steps: usize, bins: usize) -> Vec<(f64, f64)> {
    let width = (steps / bins.max(1)).max(1);
    let mut sums = vec![(0.0f64, 0usize); bins.max(1)];
    for e in episodes {
        let k = (e.global_step.saturating_sub(1) / width).min(sums.len() - 1);
        sums[k].0 += f64::from(e.episode_return) / scored_steps(n_eval) as f64;
        sums[k].1 += 1;
    }
    sums.iter()
        .enumerate()
        .filter(|(_, (_, n))| *n > 0)
        .map(|(k, (sum, n))| (((k + 1) * width) as f64, sum / *n as f64))
        .collect()
}

/// The episodes a training run wrote.
fn episodes_of(run: &Path) -> anyhow::Result<Vec<Episode>> {
    let path = run.join("episodes.jsonl");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    text.lines()
        .map(|l| serde_json::from_str(l).with_context(|| format!("bad line in {}", path.display())))
        .collect()
}

/// One `n_eval`'s figures, as `density.json` lists them.
#[derive(Serialize)]
struct Point {
    n_eval: usize,
    /// Each seed's policy's mean single-prompt reward over its evaluation roll-outs.
    eval_per_seed: Vec<f32>,
    eval_mean: f32,
    eval_sd: f32,
    /// Each seed's mean reward per scored step over the last tenth of its training episodes.
    final_train_per_step: Vec<f32>,
    /// `Similarity` calls of each seed's training run.
    server_calls: Vec<u64>,
    /// Wall-clock seconds of each seed's training run.
    seconds: Vec<f64>,
}

/// `snake-ppo density`.
pub fn density(args: &DensityArgs) -> anyhow::Result<()> {
    if args.seeds.is_empty() || args.n_evals.is_empty() {
        bail!("--seeds and --n-evals must each name at least one value");
    }
    if let Some(bad) = args
        .n_evals
        .iter()
        .find(|n| **n == 0 || **n > EPISODE_STEPS)
    {
        bail!(
            "--n-evals: {bad} is not in 1..={EPISODE_STEPS} (an episode has {EPISODE_STEPS} steps)"
        );
    }
    let defaults = TrainArgs::defaults();
    let run_dir = |n_eval: usize, seed: u64| {
        args.out
            .join(format!("n_eval{n_eval}"))
            .join(format!("seed{seed}"))
    };
    // Every run first (`--jobs` at a time), then every evaluation.
    let mut runs = Vec::new();
    for &n_eval in &args.n_evals {
        for &seed in &args.seeds {
            let run = TrainArgs {
                connect: args.connect.clone(),
                prompt: args.prompt.clone(),
                n_eval,
                seed,
                steps: args.steps,
                out: run_dir(n_eval, seed),
                quiet: true,
                ..defaults.clone()
            };
            runs.push((format!("n_eval {n_eval} / seed {seed}"), run));
        }
    }
    train_all(runs, args.jobs as usize, |run| {
        args.resume && finished(run) && run.out.join("episodes.jsonl").exists()
    })?;
    let mut eval = scorer(&args.connect, Goal::text(&args.prompt))?;
    let (mut points, mut curves) = (Vec::new(), Vec::new());
    for &n_eval in &args.n_evals {
        let mut point = Point {
            n_eval,
            eval_per_seed: Vec::new(),
            eval_mean: 0.0,
            eval_sd: 0.0,
            final_train_per_step: Vec::new(),
            server_calls: Vec::new(),
            seconds: Vec::new(),
        };
        let mut per_seed_curves = Vec::new();
        for &seed in &args.seeds {
            let out = run_dir(n_eval, seed);
            let policy = out.join("policy.safetensors");
            let summary: Summary = summary_of(&policy)
                .with_context(|| format!("no readable summary.json in {}", out.display()))?;
            let episodes = episodes_of(&out)?;
            let tenth = (episodes.len() / 10).max(1);
            let last: Vec<f32> = episodes[episodes.len().saturating_sub(tenth)..]
                .iter()
                .map(|e| e.episode_return / scored_steps(n_eval) as f32)
                .collect();
            point.final_train_per_step.push(mean(&last));
            point.server_calls.push(summary.server_calls());
            point.seconds.push(summary.seconds());
            per_seed_curves.push(binned(&episodes, n_eval, args.steps, 50));
            let agent = load_agent(&policy)?;
            let seeds = eval_seeds(seed, args.eval_rollouts);
            let (rewards, _) = rollouts_scored(&agent, defaults.robot, n_eval, &mut eval, &seeds)?;
            point.eval_per_seed.push(mean(&rewards));
        }
        (point.eval_mean, point.eval_sd) = mean_sd(&point.eval_per_seed);
        curves.push(Curve {
            label: format!("n_eval {n_eval}"),
            points: mean_curve(&per_seed_curves),
        });
        points.push(point);
    }
    std::fs::create_dir_all(&args.out)?;
    plot_curves_smoothed(
        &args.out.join("learning_curves.png"),
        &format!(
            "\"{}\": training reward per scored step, mean of {} seeds",
            args.prompt,
            args.seeds.len()
        ),
        "environment steps",
        "mean reward per scored step",
        &curves,
        3,
    )?;
    let mut finals = vec![Curve {
        label: "mean of seeds".into(),
        points: points
            .iter()
            .map(|p| (p.n_eval as f64, f64::from(p.eval_mean)))
            .collect(),
    }];
    for (k, seed) in args.seeds.iter().enumerate() {
        finals.push(Curve {
            label: format!("seed {seed}"),
            points: points
                .iter()
                .map(|p| (p.n_eval as f64, f64::from(p.eval_per_seed[k])))
                .collect(),
        });
    }
    plot_curves_smoothed(
        &args.out.join("final_reward.png"),
        &format!(
            "\"{}\": final reward ({} roll-outs) against n_eval",
            args.prompt, args.eval_rollouts
        ),
        "n_eval (a reward every n_eval steps)",
        "mean scaled CLIP reward",
        &finals,
        1,
    )?;
    let mut md = format!(
        "| n_eval | final reward ({} roll-outs, mean ± std of {} seeds) | training reward per scored step, last tenth | server calls a run | seconds a run |\n|---:|---:|---:|---:|---:|\n",
        args.eval_rollouts,
        args.seeds.len()
    );
    for p in &points {
        let (train_mean, train_sd) = mean_sd(&p.final_train_per_step);
        md += &format!(
            "| {} | {:.3} ± {:.3} | {train_mean:.3} ± {train_sd:.3} | {:.0} | {:.0} |\n",
            p.n_eval,
            p.eval_mean,
            p.eval_sd,
            p.server_calls.iter().sum::<u64>() as f64 / p.server_calls.len() as f64,
            p.seconds.iter().sum::<f64>() / p.seconds.len() as f64,
        );
    }
    let best = points
        .iter()
        .max_by(|a, b| a.eval_mean.total_cmp(&b.eval_mean))
        .expect("at least one n_eval");
    md += &format!("\nHighest final reward: n_eval {}.\n", best.n_eval);
    std::fs::write(args.out.join("density.md"), &md)?;
    std::fs::write(
        args.out.join("density.json"),
        serde_json::to_string_pretty(&points)?,
    )?;
    println!("{md}");
    println!(
        "plots: {} and {}",
        args.out.join("learning_curves.png").display(),
        args.out.join("final_reward.png").display()
    );
    Ok(())
}

/// The pointwise mean of curves binned alike (bins every curve has).
fn mean_curve(curves: &[Vec<(f64, f64)>]) -> Vec<(f64, f64)> {
    let Some(first) = curves.first() else {
        return Vec::new();
    };
    first
        .iter()
        .filter_map(|&(x, _)| {
            let ys: Vec<f64> = curves
                .iter()
                .filter_map(|c| c.iter().find(|p| p.0 == x).map(|p| p.1))
                .collect();
            (ys.len() == curves.len()).then(|| (x, ys.iter().sum::<f64>() / ys.len() as f64))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scored_steps_follow_the_episode() {
        let counts: Vec<usize> = [1, 5, 10, 20, 30]
            .iter()
            .map(|n| scored_steps(*n))
            .collect();
        assert_eq!(counts, vec![30, 6, 3, 1, 1]);
    }

    #[test]
    fn returns_become_rewards_per_scored_step_per_window() {
        let e = |global_step, episode_return| Episode {
            global_step,
            episode_return,
        };
        // n_eval 5: 6 scored steps an episode.
        let points = binned(&[e(10, 6.0), e(40, 12.0), e(90, -6.0)], 5, 100, 2);
        assert_eq!(points, vec![(50.0, 1.5), (100.0, -1.0)]);
        let mean = mean_curve(&[vec![(1.0, 1.0), (2.0, 3.0)], vec![(1.0, 3.0)]]);
        assert_eq!(mean, vec![(1.0, 2.0)], "only bins every curve has");
    }
}
