//! `models/snake-clip` understands the Snake world, measured through the real server.
//!
//! Fresh pictures from the project's own generator (a seed the training data never used) are
//! embedded by `Embed`, and each is classified zero-shot by the nearest prompt: its dominant colour
//! among 8, its shape among 7, snake vs octopus. The prompts are the phrasings the model was
//! trained on (see `models/snake-clip/README.md`).

mod common;

use common::{TestServer, raw, repo};
use reward_server::proto::EmbedRequest;
use reward_server::similarity::dot;
use reward_server::snake::dataset::{COLORS, generate};
use reward_server::snake::render::Renderer;
use reward_server::snake::world::Robot;

const SEED: u64 = 424_242;
const PICTURES: u64 = 300;

fn argmax(image: &[f32], prompts: &[Vec<f32>]) -> usize {
    let scores: Vec<f32> = prompts.iter().map(|p| dot(image, p)).collect();
    (0..scores.len())
        .max_by(|&a, &b| scores[a].total_cmp(&scores[b]))
        .unwrap()
}

#[tokio::test]
async fn snake_clip_names_colours_shapes_and_robots() {
    let server = TestServer::start_with_model(
        &repo().join("models/snake-clip"),
        &["--max-images-per-request", "512"],
    );
    let mut client = server.client().await;
    let mut renderer = Renderer::default();
    let samples: Vec<_> = (0..PICTURES)
        .map(|i| generate(SEED, i, &mut renderer, 0.0))
        .collect();

    let colors: Vec<&str> = COLORS.iter().map(|c| c.0).collect();
    let shapes = [
        ("line", "a straight line"),
        ("vertical", "a vertical line"),
        ("horizontal", "a horizontal line"),
        ("L", "the letter L"),
        ("U", "the letter U"),
        ("W", "a zigzag"),
        ("circle", "a circle"),
    ];
    let mut prompts: Vec<String> = Vec::new();
    for robot in ["snake", "octopus"] {
        prompts.extend(colors.iter().map(|c| format!("a {c} {robot}")));
    }
    prompts.extend(shapes.iter().map(|s| s.1.to_string()));
    let images = samples
        .iter()
        .map(|(_, px)| raw(64, 64, px.clone()))
        .collect();
    let resp = client
        .embed(EmbedRequest {
            images,
            texts: prompts.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    let text: Vec<Vec<f32>> = resp.texts.into_iter().map(|e| e.values).collect();
    let (snake_colors, rest) = text.split_at(8);
    let (octopus_colors, shape_prompts) = rest.split_at(8);
    // A robot's prompt: the mean of its 8 colour prompts.
    let mean = |rows: &[Vec<f32>]| -> Vec<f32> {
        (0..rows[0].len())
            .map(|k| rows.iter().map(|r| r[k]).sum::<f32>() / rows.len() as f32)
            .collect()
    };
    let robots = [mean(snake_colors), mean(octopus_colors)];

    let (mut color_ok, mut color_n, mut shape_ok, mut shape_n, mut robot_ok) = (0, 0, 0, 0, 0);
    for ((sample, _), image) in samples.iter().zip(&resp.images) {
        let x = &image.values;
        let robot_guess = if argmax(x, &robots) == 0 {
            Robot::Snake
        } else {
            Robot::Octopus
        };
        robot_ok += (robot_guess == sample.robot) as usize;
        if let Some(c) = &sample.dominant_color {
            let table = if sample.robot == Robot::Snake {
                snake_colors
            } else {
                octopus_colors
            };
            color_ok += (colors[argmax(x, table)] == c) as usize;
            color_n += 1;
        }
        if sample.robot == Robot::Snake {
            shape_ok += (shapes[argmax(x, shape_prompts)].0 == sample.shape) as usize;
            shape_n += 1;
        }
    }
    let pct = |ok: usize, n: usize| 100.0 * ok as f64 / n as f64;
    let (color, shape, robot) = (
        pct(color_ok, color_n),
        pct(shape_ok, shape_n),
        pct(robot_ok, PICTURES as usize),
    );
    println!(
        "colour {color:.1}% of {color_n}, shape {shape:.1}% of {shape_n}, robot {robot:.1}% of {PICTURES}"
    );
    assert!(
        color_n >= 100 && shape_n >= 150,
        "too few pictures of a kind: {color_n} {shape_n}"
    );
    assert!(color >= 90.0, "dominant colour accuracy {color:.1}% < 90%");
    assert!(shape >= 70.0, "shape accuracy {shape:.1}% < 70%");
    assert!(robot >= 95.0, "snake vs octopus accuracy {robot:.1}% < 95%");
}
