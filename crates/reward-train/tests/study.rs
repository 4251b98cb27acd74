//! The rest of the CLIP Snake study through the real binaries: training on a learned prompt,
//! Table 1's prompt-tuning row with Table 2's distances, and the reward-density sweep, against a
//! real server on `models/snake-clip` serving the shipped learned prompts.
//!
//! The runs are a few hundred steps (one PPO update), so what is checked is the plumbing and the
//! reports, not learning; the README's figures come from 50,000-step runs.

#[path = "../../../tests/common/mod.rs"]
mod common;

use std::path::Path;
use std::process::{Command, Output};

use common::{TestServer, repo};

/// The five goals' learned prompts, by the names `snake-ppo table --learned-prompts` asks for.
const GOALS: [&str; 5] = [
    "a_vertical_line",
    "a_green_L",
    "a_red_W",
    "a_blue_circle",
    "a_rainbow",
];

/// A server on snake-clip serving the learned prompts of `goals`.
fn server(goals: &[&str]) -> TestServer {
    let flags: Vec<String> = goals
        .iter()
        .flat_map(|g| {
            [
                "--prompt".to_string(),
                format!("{g}=models/snake-clip/prompts/{g}.safetensors"),
            ]
        })
        .collect();
    let flags: Vec<&str> = flags.iter().map(String::as_str).collect();
    TestServer::start_with_model(&repo().join("models/snake-clip"), &flags)
}

/// Runs `snake-ppo` with `args` from the repository root.
fn snake_ppo(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_snake-ppo"))
        .current_dir(repo())
        .args(args)
        .output()
        .unwrap()
}

fn ok(o: &Output) -> String {
    assert!(
        o.status.success(),
        "snake-ppo failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout.clone()).unwrap()
}

/// The mean reward `eval` prints in its table's last column.
fn eval_mean(stdout: &str) -> f64 {
    let row = stdout
        .lines()
        .find(|l| l.contains("policy.safetensors"))
        .unwrap_or_else(|| panic!("no result row: {stdout}"));
    let cell = row.trim_end_matches('|').rsplit('|').next().unwrap();
    cell.split('±').next().unwrap().trim().parse().unwrap()
}

#[test]
fn training_and_evaluation_score_against_a_learned_prompt() {
    let server = server(&["a_green_L"]);
    let address = format!("http://{}", server.addr);
    let out = tempfile::tempdir().unwrap();
    let run = out.path().join("run");
    let trained = snake_ppo(&[
        "--server",
        &address,
        "--prompt",
        "a green L",
        "--learned-prompt",
        "a_green_L",
        "--steps",
        "480",
        "--quiet",
        "--out",
        run.to_str().unwrap(),
    ]);
    ok(&trained);
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["learned_prompt"], "a_green_L", "{summary}");
    assert!(summary["server_calls"].as_u64().unwrap() > 0, "{summary}");
    let episodes = std::fs::read_to_string(run.join("episodes.jsonl")).unwrap();
    assert_eq!(
        episodes.lines().count() as u64,
        summary["episodes"].as_u64().unwrap()
    );

    // The same roll-outs score higher against the tuned prompt than against its plain text:
    // tuning lifts the similarity of every Snake picture (see the prompts' model card).
    let policy = run.join("policy.safetensors");
    let eval = |extra: &[&str]| {
        let mut args = vec!["eval", "--server", &address, "--prompt", "a green L"];
        args.extend(["--policy", policy.to_str().unwrap()]);
        args.extend(extra);
        eval_mean(&ok(&snake_ppo(&args)))
    };
    let (tuned, plain) = (eval(&["--learned-prompt", "a_green_L"]), eval(&[]));
    assert!(tuned > plain + 0.5, "tuned {tuned}, plain {plain}");

    // A name the server does not serve fails, naming the names it does.
    let refused = snake_ppo(&[
        "eval",
        "--server",
        &address,
        "--prompt",
        "a red W",
        "--learned-prompt",
        "a_red_W",
        "--policy",
        policy.to_str().unwrap(),
    ]);
    assert!(!refused.status.success());
    let text = String::from_utf8_lossy(&refused.stderr);
    assert!(
        text.contains("NotFound") && text.contains("a_green_L"),
        "{text}"
    );
    // A learned prompt has no templates.
    let conflict = snake_ppo(&["--learned-prompt", "a_green_L", "--templates", "imagenet80"]);
    assert_eq!(conflict.status.code(), Some(2));
}

#[test]
fn the_prompt_tuning_row_needs_every_goals_prompt_before_any_training() {
    let server = server(&["a_green_L"]);
    let out = tempfile::tempdir().unwrap();
    let o = snake_ppo(&[
        "table",
        "--server",
        &format!("http://{}", server.addr),
        "--learned-prompts",
        "--out",
        out.path().to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let text = String::from_utf8_lossy(&o.stderr);
    assert!(
        text.contains("a_vertical_line")
            && text.contains("--prompt a_red_W=models/snake-clip/prompts/a_red_W.safetensors"),
        "{text}"
    );
    assert!(
        !text.contains("--prompt a_green_L="),
        "a_green_L is served: {text}"
    );
    assert_eq!(
        std::fs::read_dir(out.path()).unwrap().count(),
        0,
        "nothing was trained"
    );
}

/// The cells of a markdown table's row named `row` in `section` of `text`.
fn row_cells<'a>(text: &'a str, section: &str, row: &str) -> Vec<&'a str> {
    let from = text
        .find(section)
        .unwrap_or_else(|| panic!("no {section}: {text}"));
    let line = text[from..]
        .lines()
        .find(|l| l.starts_with(&format!("| {row} |")))
        .unwrap_or_else(|| panic!("no row {row} after {section}: {text}"));
    line.trim_matches('|')
        .split('|')
        .skip(1)
        .map(str::trim)
        .collect()
}

#[test]
fn table_adds_the_prompt_tuning_row_and_table_2() {
    let server = server(&GOALS);
    let out = tempfile::tempdir().unwrap();
    let stdout = ok(&snake_ppo(&[
        "table",
        "--server",
        &format!("http://{}", server.addr),
        "--steps",
        "8",
        "--seeds",
        "1",
        "--eval-rollouts",
        "1",
        "--jobs",
        "2",
        "--learned-prompts",
        "--distance-references",
        "assets/prompt_references",
        "--out",
        out.path().to_str().unwrap(),
    ]));
    let md = std::fs::read_to_string(out.path().join("table.md")).unwrap();
    assert!(
        stdout.trim_end().ends_with(md.trim()),
        "the table is printed last: {stdout}"
    );
    for section in [
        "| row |",
        "Cosine distance in the served CLIP's image space",
        "Mean squared pixel error",
    ] {
        for row in ["single prompt", "prompt tuning", "random policy"] {
            let cells = row_cells(&md, section, row);
            assert_eq!(cells.len(), 5, "{section} / {row}: {cells:?}");
        }
    }
    // Cosine distances of unit vectors lie in [0, 2]; pixel errors on a 0..1 scale in [0, 1].
    let value = |cell: &str| -> f64 { cell.split('±').next().unwrap().trim().parse().unwrap() };
    for cell in row_cells(&md, "Cosine distance", "prompt tuning") {
        assert!((0.0..=2.0).contains(&value(cell)), "{cell}");
    }
    for cell in row_cells(&md, "Mean squared pixel error", "prompt tuning") {
        assert!((0.0..=1.0).contains(&value(cell)), "{cell}");
    }
    let tuned = out.path().join("prompt_tuning/a_red_W/seed1/summary.json");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tuned).unwrap()).unwrap();
    assert_eq!(summary["learned_prompt"], "a_red_W");
    let cells: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("table.json")).unwrap())
            .unwrap();
    let cell = cells
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["row"] == "prompt tuning" && c["prompt"] == "a red W")
        .unwrap();
    assert_eq!(
        cell["clip_distance"]["per_seed"].as_array().unwrap().len(),
        1
    );
    assert!(Path::new(&out.path().join("final_frames.png")).is_file());
}

#[test]
fn the_density_sweep_writes_its_plots_and_table() {
    let server = server(&[]);
    let out = tempfile::tempdir().unwrap();
    let address = format!("http://{}", server.addr);
    let stdout = ok(&snake_ppo(&[
        "density",
        "--server",
        &address,
        "--n-evals",
        "5,30",
        "--seeds",
        "1",
        "--steps",
        "8",
        "--eval-rollouts",
        "1",
        "--jobs",
        "2",
        "--out",
        out.path().to_str().unwrap(),
    ]));
    assert!(
        stdout.contains("| 5 |") && stdout.contains("| 30 |"),
        "{stdout}"
    );
    for png in ["learning_curves.png", "final_reward.png"] {
        let img = image::open(out.path().join(png)).unwrap();
        assert!(img.width() > 500, "{png}");
    }
    let points: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("density.json")).unwrap())
            .unwrap();
    let calls: Vec<u64> = points
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["server_calls"][0].as_u64().unwrap())
        .collect();
    assert!(
        calls[0] > calls[1],
        "a reward every 5 steps calls the server more often than every 30: {calls:?}"
    );
    let refused = snake_ppo(&["density", "--server", &address, "--n-evals", "0"]);
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("--n-evals: 0"));
}
