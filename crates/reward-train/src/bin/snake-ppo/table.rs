//! `snake-ppo table`: the study's Table 1 on this server's model.
//!
//! Each trained row ([`TRAINED_ROWS`]) trains one policy per prompt and seed with `snake-ppo
//! train`'s own settings; each robot also gets a random-policy row (an untrained agent). Every
//! cell is judged by the same measure, whatever the row trained on: the single-prompt CLIP reward
//! of deterministic evaluation roll-outs, averaged per policy, then mean ± std over the seeds.
//!
//! The study's Table 2 judges the same final frames by their mean LPIPS to reference pictures of
//! the goal. LPIPS needs pretrained AlexNet or VGG weights, which cannot be had here, so with
//! `--distance-references` the table reports two distances that can be computed from what the
//! repository ships, under their own names: the cosine distance in the served CLIP's image space
//! and the mean squared pixel error, each a final frame's mean over the K references of its goal.

use std::path::PathBuf;

use anyhow::{Context, bail};
use reward_train::snake::env::{ACTION_DIM, OBS_DIM};
use reward_train::snake::plot::frame_grid;
use reward_train::snake::ppo::{Agent, HIDDEN};
use reward_train::snake::render::FRAME_SIZE;
use reward_train::snake::scorer::{Goal, Scorer, cosine_distance, load_references, pixel_distance};
use reward_train::snake::world::Robot;
use serde::Serialize;

use crate::run::{
    eval_seeds, finished, load_agent, mean, mean_sd, rollouts_scored, scorer, train_all,
};
use crate::{RewardKind, TableArgs, Templates, TrainArgs};

/// The study's five prompts.
const PROMPTS: [&str; 5] = [
    "a vertical line",
    "a green L",
    "a red W",
    "a blue circle",
    "a rainbow",
];

/// What a row's policies were trained on.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Trained {
    /// The server's CLIP reward of the goal text under these templates.
    Text(Templates),
    /// The server's CLIP reward of the goal's learned prompt ([`learned_name`]).
    LearnedPrompt,
    /// The pixel-loss reward against `--references`.
    Pixel,
}

/// A row of policies trained one way.
struct Row {
    /// Its name in the table (and, with `_` for spaces, its folder under `--out`).
    name: &'static str,
    robot: Robot,
    trained: Trained,
}

/// The trained rows, in table order; "prompt tuning" only with `--learned-prompts`, "pixel
/// loss" only with `--references`.
const TRAINED_ROWS: [Row; 5] = [
    Row {
        name: "single prompt",
        robot: Robot::Snake,
        trained: Trained::Text(Templates::None),
    },
    Row {
        name: "prompt ensembling",
        robot: Robot::Snake,
        trained: Trained::Text(Templates::Imagenet80),
    },
    Row {
        name: "prompt tuning",
        robot: Robot::Snake,
        trained: Trained::LearnedPrompt,
    },
    Row {
        name: "pixel loss",
        robot: Robot::Snake,
        trained: Trained::Pixel,
    },
    Row {
        name: "octopus",
        robot: Robot::Octopus,
        trained: Trained::Text(Templates::None),
    },
];

/// The name the server serves `prompt`'s learned prompt under: its folder name, `a_green_L`
/// (`--prompt a_green_L=models/snake-clip/prompts/a_green_L.safetensors`).
fn learned_name(prompt: &str) -> String {
    prompt.replace(' ', "_")
}

/// The table's name of the random-policy row of `robot`.
fn random_row(robot: Robot) -> &'static str {
    match robot {
        Robot::Snake => "random policy",
        Robot::Octopus => "random policy (octopus)",
    }
}

/// One figure over the training seeds: each seed's value, their mean and population std.
#[derive(Serialize)]
struct Stat {
    per_seed: Vec<f32>,
    mean: f32,
    sd: f32,
}

impl Stat {
    fn of(per_seed: Vec<f32>) -> Self {
        let (mean, sd) = mean_sd(&per_seed);
        Self { per_seed, mean, sd }
    }

    /// `mean ± sd` with `digits` decimals.
    fn show(&self, digits: usize) -> String {
        format!("{:.digits$} ± {:.digits$}", self.mean, self.sd)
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
    /// The final frames' mean cosine distance to the goal's references in CLIP image space.
    #[serde(skip_serializing_if = "Option::is_none")]
    clip_distance: Option<Stat>,
    /// The final frames' mean squared pixel error (0..1 scale) to the goal's references.
    #[serde(skip_serializing_if = "Option::is_none")]
    pixel_distance: Option<Stat>,
}

/// The references of one goal, as frames and as CLIP image embeddings.
struct References {
    frames: Vec<Vec<u8>>,
    embeddings: Vec<Vec<f32>>,
}

impl References {
    /// Loads `dir/<prompt with _ for spaces>/` and embeds it with the server's image tower.
    fn load(dir: &std::path::Path, prompt: &str, scorer: &mut Scorer) -> anyhow::Result<Self> {
        let frames = load_references(&dir.join(prompt.replace(' ', "_")))?;
        let embeddings = scorer.embed(frames.clone())?;
        Ok(Self { frames, embeddings })
    }

    /// The mean over `finals` of each frame's mean distance to the references: in CLIP image
    /// space (`embedded` are the finals' embeddings) and in pixels.
    fn distances(&self, finals: &[Vec<u8>], embedded: &[Vec<f32>]) -> (f32, f32) {
        (
            mean_distance(embedded, &self.embeddings, |a, b| cosine_distance(a, b)),
            mean_distance(finals, &self.frames, |a, b| pixel_distance(a, b)),
        )
    }
}

/// The mean over `items` of each item's mean `distance` to `references`.
fn mean_distance<T>(items: &[T], references: &[T], distance: impl Fn(&T, &T) -> f32) -> f32 {
    let per_item: Vec<f32> = items
        .iter()
        .map(|x| {
            mean(
                &references
                    .iter()
                    .map(|r| distance(x, r))
                    .collect::<Vec<_>>(),
            )
        })
        .collect();
    mean(&per_item)
}

/// One row's cells, and the final frame of one evaluation roll-out per prompt.
struct RowResult {
    name: &'static str,
    robot: Robot,
    cells: Vec<Cell>,
    frames: Vec<Option<Vec<u8>>>,
}

/// Scores the policies of one cell (`policy(seed)` for each training seed) on the
/// single-prompt reward of `prompt`, and their final frames against `references`; keeps the final
/// frame of the first seed's first roll-out.
fn score_cell(
    args: &TableArgs,
    n_eval: usize,
    (row, robot, prompt): (&'static str, Robot, &'static str),
    references: Option<&References>,
    mut policy: impl FnMut(u64) -> anyhow::Result<Agent>,
) -> anyhow::Result<(Cell, Option<Vec<u8>>)> {
    let mut scorer = scorer(&args.connect, Goal::text(prompt))?;
    let (mut per_seed, mut clip, mut pixel, mut frame) = (Vec::new(), Vec::new(), Vec::new(), None);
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
        if let Some(refs) = references {
            let embedded = scorer.embed(finals.clone())?;
            let (c, p) = refs.distances(&finals, &embedded);
            clip.push(c);
            pixel.push(p);
        }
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
        clip_distance: references.map(|_| Stat::of(clip)),
        pixel_distance: references.map(|_| Stat::of(pixel)),
    };
    Ok((cell, frame))
}

/// Stops before any training when `--learned-prompts` is given and the server does not serve
/// a learned prompt for every goal.
fn check_learned_prompts(args: &TableArgs) -> anyhow::Result<()> {
    let served = scorer(&args.connect, Goal::text(PROMPTS[0]))?.learned_prompts()?;
    let missing: Vec<String> = PROMPTS
        .iter()
        .map(|p| learned_name(p))
        .filter(|name| !served.contains(name))
        .collect();
    if !missing.is_empty() {
        let flags: Vec<String> = missing
            .iter()
            .map(|n| format!("--prompt {n}=models/snake-clip/prompts/{n}.safetensors"))
            .collect();
        bail!(
            "--learned-prompts: the server serves no learned prompt named {} (it serves {:?}); \
             start it with {}",
            missing.join(", "),
            served,
            flags.join(" ")
        );
    }
    Ok(())
}

/// The folder of one row's, prompt's and seed's training run under `--out`.
fn run_dir(args: &TableArgs, row: &Row, prompt: &str, seed: u64) -> PathBuf {
    args.out
        .join(row.name.replace(' ', "_"))
        .join(prompt.replace(' ', "_"))
        .join(format!("seed{seed}"))
}

/// The training run of one row, prompt and seed.
fn run_args(
    args: &TableArgs,
    defaults: &TrainArgs,
    row: &Row,
    prompt: &str,
    seed: u64,
) -> TrainArgs {
    let (templates, reward, learned_prompt) = match row.trained {
        Trained::Text(templates) => (templates, RewardKind::Clip, None),
        Trained::LearnedPrompt => (
            Templates::None,
            RewardKind::Clip,
            Some(learned_name(prompt)),
        ),
        Trained::Pixel => (Templates::None, RewardKind::Pixel, None),
    };
    TrainArgs {
        connect: args.connect.clone(),
        prompt: prompt.into(),
        robot: row.robot,
        templates,
        learned_prompt,
        seed,
        steps: args.steps,
        reward,
        reference: args
            .references
            .as_ref()
            .map(|r| r.join(prompt.replace(' ', "_"))),
        out: run_dir(args, row, prompt, seed),
        quiet: true,
        ..defaults.clone()
    }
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
    if args.learned_prompts {
        check_learned_prompts(args)?;
    }
    let defaults = TrainArgs::defaults();
    // The references of Table 2, one set per goal, embedded once.
    let references = match &args.distance_references {
        Some(dir) => {
            let mut embedder = scorer(&args.connect, Goal::text(PROMPTS[0]))?;
            let loaded = PROMPTS
                .iter()
                .map(|p| References::load(dir, p, &mut embedder))
                .collect::<anyhow::Result<Vec<_>>>()
                .context("--distance-references")?;
            Some(loaded)
        }
        None => None,
    };
    let refs = |k: usize| references.as_ref().map(|r| &r[k]);
    let rows: Vec<&Row> = TRAINED_ROWS
        .iter()
        .filter(|r| match r.trained {
            Trained::Pixel => args.references.is_some(),
            Trained::LearnedPrompt => args.learned_prompts,
            Trained::Text(_) => true,
        })
        .collect();
    // Every run first (`--jobs` at a time), then every evaluation.
    let mut runs = Vec::new();
    for row in &rows {
        for prompt in PROMPTS {
            for &seed in &args.seeds {
                let name = format!("{} / {prompt} / seed {seed}", row.name);
                runs.push((name, run_args(args, &defaults, row, prompt, seed)));
            }
        }
    }
    train_all(runs, args.jobs as usize, |run| args.resume && finished(run))?;
    let mut results = Vec::new();
    for row in rows {
        let mut result = RowResult {
            name: row.name,
            robot: row.robot,
            cells: Vec::new(),
            frames: Vec::new(),
        };
        for (k, prompt) in PROMPTS.into_iter().enumerate() {
            let (cell, frame) = score_cell(
                args,
                defaults.n_eval,
                (row.name, row.robot, prompt),
                refs(k),
                |seed| load_agent(&run_dir(args, row, prompt, seed).join("policy.safetensors")),
            )?;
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
        for (k, prompt) in PROMPTS.into_iter().enumerate() {
            let (cell, frame) = score_cell(
                args,
                defaults.n_eval,
                (name, robot, prompt),
                refs(k),
                |seed| Ok(Agent::new(OBS_DIM, ACTION_DIM, HIDDEN, seed)?),
            )?;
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

    if references.is_some() {
        table += "\nTable 2 (the study's mean LPIPS, which needs pretrained weights this machine cannot get, \
                  replaced by two distances): each final frame's mean distance to the goal's references, \
                  mean over roll-outs, then mean ± std over seeds; lower is closer.\n\n\
                  Cosine distance in the served CLIP's image space:\n\n";
        table += &markdown(results.iter().map(|r| {
            let cells = r.cells.iter().map(|c| {
                c.clip_distance
                    .as_ref()
                    .map_or(String::new(), |d| d.show(3))
            });
            (r.name, cells.collect())
        }));
        table += "\nMean squared pixel error (pixels on a 0..1 scale):\n\n";
        table += &markdown(results.iter().map(|r| {
            let cells = r.cells.iter().map(|c| {
                c.pixel_distance
                    .as_ref()
                    .map_or(String::new(), |d| d.show(4))
            });
            (r.name, cells.collect())
        }));
    }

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
    fn the_rows_are_the_studys() {
        let names: Vec<&str> = TRAINED_ROWS.iter().map(|r| r.name).collect();
        assert_eq!(
            names,
            [
                "single prompt",
                "prompt ensembling",
                "prompt tuning",
                "pixel loss",
                "octopus"
            ]
        );
        assert_eq!(learned_name("a green L"), "a_green_L");
        assert!(
            PROMPTS
                .iter()
                .all(|p| std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                    .join("../../models/snake-clip/prompts")
                    .join(format!("{}.safetensors", learned_name(p)))
                    .is_file()),
            "a shipped learned prompt per goal, under the name the row asks for"
        );
        let md = markdown([("x", vec!["1".to_string(); 5])].into_iter());
        assert!(
            md.starts_with("| row | a vertical line | a green L |"),
            "{md}"
        );
        assert!(md.ends_with("| x | 1 | 1 | 1 | 1 | 1 |\n"), "{md}");
    }
}
