//! PPO on Pendulum, the check that the trainer itself learns: 3 seeds, 150,000 steps each.
//!
//! `cargo run --release --example pendulum [-- --out DIR]` prints the mean return of the last 10
//! episodes per seed and writes the learning curves as `DIR/pendulum.png` (default `runs/`).
use std::path::PathBuf;

use reward_train::snake::pendulum::PendulumVec;
use reward_train::snake::plot::{Curve, plot_curves};
use reward_train::snake::ppo::{PpoConfig, train};

fn main() -> anyhow::Result<()> {
    let out = std::env::args()
        .skip_while(|a| a != "--out")
        .nth(1)
        .map(PathBuf::from)
        .unwrap_or_else(|| "runs".into());
    std::fs::create_dir_all(&out)?;
    let mut curves = Vec::new();
    let mut passed = 0;
    for seed in 1..=3u64 {
        let config = PpoConfig {
            total_steps: 150_000,
            rollout_steps: 1024,
            gamma: 0.9,
            lr: 1e-3,
            seed,
            ..Default::default()
        };
        let mut env = PendulumVec::new(4, seed);
        let started = std::time::Instant::now();
        let (_, episodes) = train(&mut env, &config, |_, _| {})?;
        let last: Vec<f32> = episodes
            .iter()
            .rev()
            .take(10)
            .map(|e| e.episode_return)
            .collect();
        let mean = last.iter().sum::<f32>() / last.len() as f32;
        let ok = mean > -400.0;
        passed += ok as usize;
        println!(
            "seed {seed}: mean return of the last 10 episodes {mean:.1} ({}) in {:.0} s",
            if ok { "beats -400" } else { "MISSES -400" },
            started.elapsed().as_secs_f64()
        );
        curves.push(Curve {
            label: format!("seed {seed}"),
            points: episodes
                .iter()
                .map(|e| (e.global_step as f64, f64::from(e.episode_return)))
                .collect(),
        });
    }
    plot_curves(
        &out.join("pendulum.png"),
        "PPO on Pendulum (4 envs x 1024 steps, gamma 0.9)",
        "environment steps",
        "episode return",
        &curves,
    )?;
    println!(
        "{passed} of 3 seeds beat -400; curves in {}",
        out.join("pendulum.png").display()
    );
    Ok(())
}
