//! `snake-ppo table`: the study's Table 1 on this server's model.
//!
//! Each trained row ([`TRAINED_ROWS`]) trains one policy per prompt and seed with `snake-ppo
//! train`'s own settings; each robot also gets a random-policy row (an untrained agent). Every
//! cell is judged by the same measure, whatever the row trained on: the single-prompt CLIP reward
//! of deterministic evaluation roll-outs, averaged per policy, then mean ± std over the seeds.

use std::path::PathBuf;

use anyhow::bail;
use reward_server::proto::TemplateSet;
use reward_train::snake::env::{ACTION_DIM, OBS_DIM};
use reward_train::snake::plot::frame_grid;
use reward_train::snake::ppo::{Agent, HIDDEN};
use reward_train::snake::render::FRAME_SIZE;
use reward_train::snake::world::Robot;
use serde::Serialize;

use crate::run::{load_agent, mean, mean_sd, rollouts_scored, scorer, summary_of, train};
use crate::{RewardKind, TableArgs, Templates, TrainArgs};

/// The study's five prompts.
const PROMPTS: [&str; 5] = [
    "a vertical line",
    "a green L",
    "a red W",
    "a blue circle",
    "a rainbow",
];

/// A row of policies trained one way.
struct Row {
    /// Its name in the table (and, with `_` for spaces, its folder under `--out`).
    name: &'static str,
    robot: Robot,
    templates: Templates,
    reward: RewardKind,
}

/// The trained rows, in table order; "pixel loss" only with `--references`.
const TRAINED_ROWS: [Row; 4] = [
    Row {
        name: "single prompt",
        robot: Robot::Snake,
        templates: Templates::None,
        reward: RewardKind::Clip,
    },
    Row {
        name: "prompt ensembling",
        robot: Robot::Snake,
        templates: Templates::Imagenet80,
        reward: RewardKind::Clip,
    },
    Row {
        name: "pixel loss",
        robot: Robot::Snake,
        templates: Templates::None,
        reward: RewardKind::Pixel,
    },
    Row {
        name: "octopus",
        robot: Robot::Octopus,
        templates: Templates::None,
        reward: RewardKind::Clip,
    },
];

/// The table's name of the random-policy row of `robot`.
fn random_row(robot: Robot) -> &'static str {
    match robot {
        Robot::Snake => "random policy",
        Robot::Octopus => "random policy (octopus)",
    }
}

/// One cell's figures, as `table.json` lists them.
#[derive(Serialize)]
struct Cell {
    row: &'static str,
    prompt: &'static str,
    /// Each seed's policy's mean reward over its evaluation roll-outs.
    per_seed: Vec<f32>,
    mean: f32,
    sd: f32,
}

/// One row's cells, and the final frame of one evaluation roll-out per prompt.
struct RowResult {
    name: &'static str,
    robot: Robot,
    cells: Vec<Cell>,
    frames: Vec<Option<Vec<u8>>>,
}

/// The evaluation roll-outs of training seed `seed`: seeds 100 + seed, 1100 + seed, ...
fn eval_seeds(seed: u64, rollouts: u64) -> Vec<u64> {
    (0..rollouts.max(1))
        .map(|k| 100 + seed + 1000 * k)
        .collect()
}

/// Scores the policies of one cell (`policy(seed)` for each training seed) on the
/// single-prompt reward of `prompt`; keeps the final frame of the first seed's first roll-out.
fn score_cell(
    args: &TableArgs,
    n_eval: usize,
    row: &'static str,
    robot: Robot,
    prompt: &'static str,
    mut policy: impl FnMut(u64) -> anyhow::Result<Agent>,
) -> anyhow::Result<(Cell, Option<Vec<u8>>)> {
    let mut scorer = scorer(&args.connect, prompt, TemplateSet::None)?;
    let (mut per_seed, mut frame) = (Vec::new(), None);
    for &seed in &args.seeds {
        let agent = policy(seed)?;
        let (rewards, finals) = rollouts_scored(
            &agent,
            robot,
            n_eval,
            &mut scorer,
            &eval_seeds(seed, args.eval_rollouts),
        )?;
        per_seed.push(mean(&rewards));
        if seed == args.seeds[0] {
            frame = finals.into_iter().next();
        }
    }
    let (mean, sd) = mean_sd(&per_seed);
    let cell = Cell {
        row,
        prompt,
        per_seed,
        mean,
        sd,
    };
    Ok((cell, frame))
}

/// Trains (or, with `--resume`, reuses) the policy of one row, prompt and seed; returns its path.
fn trained_policy(
    args: &TableArgs,
    defaults: &TrainArgs,
    row: &Row,
    prompt: &str,
    seed: u64,
) -> anyhow::Result<PathBuf> {
    let out = args
        .out
        .join(row.name.replace(' ', "_"))
        .join(prompt.replace(' ', "_"))
        .join(format!("seed{seed}"));
    let policy = out.join("policy.safetensors");
    if args.resume && policy.exists() && summary_of(&policy).is_some() {
        eprintln!(
            "reusing {} / {prompt} / seed {seed} ({})",
            row.name,
            out.display()
        );
        return Ok(policy);
    }
    eprintln!("training {} / {prompt} / seed {seed} ...", row.name);
    train(&TrainArgs {
        connect: args.connect.clone(),
        prompt: prompt.into(),
        robot: row.robot,
        templates: row.templates,
        seed,
        steps: args.steps,
        reward: row.reward,
        reference: args
            .references
            .as_ref()
            .map(|r| r.join(prompt.replace(' ', "_"))),
        out,
        quiet: true,
        ..defaults.clone()
    })?;
    Ok(policy)
}

/// A markdown table of one value per row and prompt.
fn markdown(rows: impl Iterator<Item = (&'static str, Vec<String>)>) -> String {
    let mut md = format!(
        "| row | {} |\n|---|{}\n",
        PROMPTS.join(" | "),
        "---:|".repeat(PROMPTS.len())
    );
    for (name, cells) in rows {
        md += &format!("| {name} | {} |\n", cells.join(" | "));
    }
    md
}

/// `snake-ppo table`.
pub fn table(args: &TableArgs) -> anyhow::Result<()> {
    if args.seeds.is_empty() {
        bail!("--seeds is empty");
    }
    let defaults = TrainArgs::defaults();
    let mut results = Vec::new();
    for row in TRAINED_ROWS
        .iter()
        .filter(|r| r.reward != RewardKind::Pixel || args.references.is_some())
    {
        let mut result = RowResult {
            name: row.name,
            robot: row.robot,
            cells: Vec::new(),
            frames: Vec::new(),
        };
        for prompt in PROMPTS {
            let (cell, frame) =
                score_cell(args, defaults.n_eval, row.name, row.robot, prompt, |seed| {
                    load_agent(&trained_policy(args, &defaults, row, prompt, seed)?)
                })?;
            result.cells.push(cell);
            result.frames.push(frame);
        }
        results.push(result);
    }
    let trained = results.len();
    // The random-policy baselines, one per robot: untrained agents, same measure.
    for robot in [Robot::Snake, Robot::Octopus] {
        let name = random_row(robot);
        let mut result = RowResult {
            name,
            robot,
            cells: Vec::new(),
            frames: Vec::new(),
        };
        for prompt in PROMPTS {
            let (cell, frame) = score_cell(args, defaults.n_eval, name, robot, prompt, |seed| {
                Ok(Agent::new(OBS_DIM, ACTION_DIM, HIDDEN, seed)?)
            })?;
            result.cells.push(cell);
            result.frames.push(frame);
        }
        results.push(result);
    }
    let (trained_rows, random_rows) = results.split_at(trained);

    let mut table = markdown(results.iter().map(|r| {
        let cells = r
            .cells
            .iter()
            .map(|c| format!("{:.3} ± {:.3}", c.mean, c.sd));
        (r.name, cells.collect())
    }));
    // How far each trained row's mean is above the random policy's of the same robot.
    table += "\nMargin over the random policy of the same robot (row mean minus random-policy mean):\n\n";
    table += &markdown(trained_rows.iter().map(|r| {
        let random = random_rows
            .iter()
            .find(|b| b.robot == r.robot)
            .expect("a baseline per robot");
        let cells = r.cells.iter().zip(&random.cells);
        let margins = cells.map(|(c, b)| format!("{:+.3}", c.mean - b.mean));
        (r.name, margins.collect())
    }));

    std::fs::create_dir_all(&args.out)?;
    frame_grid(
        &args.out.join("final_frames.png"),
        &format!(
            "Table 1: the last frame of one evaluation roll-out per cell (training seed {}, roll-out seed {})",
            args.seeds[0],
            eval_seeds(args.seeds[0], 1)[0]
        ),
        &results
            .iter()
            .map(|r| r.name.to_string())
            .collect::<Vec<_>>(),
        &PROMPTS.map(String::from),
        &results.iter().map(|r| r.frames.clone()).collect::<Vec<_>>(),
        FRAME_SIZE,
        2,
    )?;
    std::fs::write(args.out.join("table.md"), &table)?;
    let cells: Vec<&Cell> = results.iter().flat_map(|r| &r.cells).collect();
    std::fs::write(
        args.out.join("table.json"),
        serde_json::to_string_pretty(&cells)?,
    )?;
    println!("{table}");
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

    #[test]
    fn the_rows_are_the_studys() {
        let names: Vec<&str> = TRAINED_ROWS.iter().map(|r| r.name).collect();
        assert_eq!(
            names,
            [
                "single prompt",
                "prompt ensembling",
                "pixel loss",
                "octopus"
            ]
        );
        let md = markdown([("x", vec!["1".to_string(); 5])].into_iter());
        assert!(
            md.starts_with("| row | a vertical line | a green L |"),
            "{md}"
        );
        assert!(md.ends_with("| x | 1 | 1 | 1 | 1 | 1 |\n"), "{md}");
    }
}
