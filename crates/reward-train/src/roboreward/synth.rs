//! A synthetic trajectory-reward benchmark from the Snake world.
//!
//! Each episode gives the Snake an instruction ("turn the snake red", "curl into a circle"), runs
//! 30 frames under a scripted policy (an expert with noise, one that gives up part way, one that
//! pursues another goal, or random moves) and scores the robot's state at the end: the colour
//! distance of its segments to the named colour, or how closely its joint angles match the named
//! shape, each mapped into [0, 1]. A reward of 0.8 or more (`SUCCESS_THRESHOLD`) is a success. Frames are
//! drawn by the trainer's own renderer, so `models/snake-clip` sees what it was trained on.
//!
//! The order tasks ([`Tasks::Order`]) are built so that only the order of the frames tells
//! success from failure, which no mean of frame embeddings can see: each pair of episodes holds
//! the same frames, once forward (the snake turning from one colour to the named one, a shape
//! forming, or the tail swinging to the named side of the frame: a success) and once reversed
//! (turning away from the colour, the shape dissolving, the tail swinging to the other side: a
//! failure), under the same instruction. A mean-pooled head gives both the same score, so its
//! AUROC over whole pairs is 0.5 by construction. Both episodes of a pair share a split.
//! [`OrderTasks`] picks the kinds; a third of the units are swing ones by default.

use std::f32::consts::{FRAC_PI_2, PI};
use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng, rngs::StdRng, seq::IndexedRandom};
use serde::Serialize;

use crate::snake::render::Renderer;
use crate::snake::vocab::Color;
use crate::snake::world::{JOINTS, MAX_COLOR_DELTA, PARTS, Part, Robot, World, wrap_angle};
use crate::split::Split;

mod order;
mod reset;
mod swing;

use order::{order_lines, per_unit};
use swing::Side;

/// Frames in one episode.
const FRAMES: usize = 30;
/// Rewards at or above this count as success.
const SUCCESS_THRESHOLD: f32 = 0.8;
/// Mean RGB distance (per segment) at which a colour task scores 0.
const COLOR_SCALE: f32 = 200.0;
/// Mean joint-angle error (radians) at which a shape task scores 0.
const SHAPE_SCALE: f32 = 0.8;

/// The shapes instructions name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shape {
    /// All joints straight.
    Line,
    /// One right-angle bend at a middle joint.
    L,
    /// Four equal bends adding up to half a turn.
    U,
    /// Alternating sharp bends.
    Zigzag,
    /// Four bends of a fifth of a turn: a closed curl.
    Circle,
}

const SHAPES: [Shape; 5] = [
    Shape::Line,
    Shape::L,
    Shape::U,
    Shape::Zigzag,
    Shape::Circle,
];

impl Shape {
    fn name(self) -> &'static str {
        match self {
            Shape::Line => "line",
            Shape::L => "L",
            Shape::U => "U",
            Shape::Zigzag => "zigzag",
            Shape::Circle => "circle",
        }
    }

    fn phrasings(self) -> &'static [&'static str] {
        match self {
            Shape::Line => &["straighten into a line", "make a straight line"],
            Shape::L => &["bend into the letter L", "make an L shape"],
            Shape::U => &["bend into a U", "make a U shape"],
            Shape::Zigzag => &["form a zigzag", "make a zigzag"],
            Shape::Circle => &["curl into a circle", "curl the snake into a circle"],
        }
    }

    /// Every joint-angle pattern that shows this shape (mirror images and bend positions).
    fn variants(self) -> Vec<[f32; JOINTS]> {
        let base: Vec<[f32; JOINTS]> = match self {
            Shape::Line => vec![[0.0; JOINTS]],
            Shape::L => vec![[0.0, FRAC_PI_2, 0.0, 0.0], [0.0, 0.0, FRAC_PI_2, 0.0]],
            Shape::U => vec![[PI / 4.0; JOINTS]],
            Shape::Zigzag => vec![[0.975, -1.95, 1.95, -1.95]],
            Shape::Circle => vec![[2.0 * PI / PARTS as f32; JOINTS]],
        };
        let mut out = base.clone();
        if self != Shape::Line {
            out.extend(base.iter().map(|v| v.map(|a| -a)));
        }
        out
    }
}

/// What an instruction asks for.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Goal {
    /// Every segment the named colour.
    Color(Color),
    /// The named shape.
    Shape(Shape),
    /// The tail on the named side of the frame ([`swing`]).
    Swing(Side),
}

impl Goal {
    /// The goal's short name ("red", "circle", "tail-left").
    pub fn name(self) -> &'static str {
        match self {
            Goal::Color(c) => c.name(),
            Goal::Shape(s) => s.name(),
            Goal::Swing(side) => side.goal_name(),
        }
    }

    fn instruction(self, rng: &mut StdRng) -> String {
        match self {
            Goal::Color(c) => {
                let verb = ["turn the snake", "make the snake", "paint the snake"]
                    .choose(rng)
                    .expect("phrasings");
                format!("{verb} {c}")
            }
            Goal::Shape(s) => s.phrasings().choose(rng).expect("phrasings").to_string(),
            Goal::Swing(side) => side.instruction(rng),
        }
    }

    /// The ground-truth reward of a final state (every segment's pose and colour), in [0, 1].
    pub fn reward(self, parts: &[Part; PARTS]) -> f32 {
        match self {
            Goal::Color(c) => color_reward(c, &parts.map(|p| p.color)),
            Goal::Shape(s) => shape_reward(s, &joint_angles(parts)),
            Goal::Swing(side) => swing::reward(side, parts),
        }
    }

    /// The reward of `world`'s state now.
    fn score(self, world: &World) -> f32 {
        self.reward(&world.parts())
    }

    fn other(self, rng: &mut StdRng) -> Goal {
        loop {
            let g = match self {
                Goal::Color(_) => Goal::Color(Color::ALL[rng.random_range(0..Color::ALL.len())]),
                Goal::Shape(_) => Goal::Shape(*SHAPES.choose(rng).expect("shapes")),
                Goal::Swing(side) => Goal::Swing(side.other()),
            };
            if g != self {
                return g;
            }
        }
    }
}

/// A colour goal's reward: 1 less the segments' mean RGB distance to `color` over
/// [`COLOR_SCALE`], clamped to [0, 1].
fn color_reward(color: Color, colors: &[[f32; 3]; PARTS]) -> f32 {
    let target = color.rgb();
    let d = colors
        .iter()
        .map(|col| {
            col.iter()
                .zip(&target)
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f32>()
                .sqrt()
        })
        .sum::<f32>()
        / PARTS as f32;
    (1.0 - d / COLOR_SCALE).clamp(0.0, 1.0)
}

/// A shape goal's reward: 1 less the mean joint-angle error to the nearest variant of `shape`
/// over [`SHAPE_SCALE`], clamped to [0, 1].
fn shape_reward(shape: Shape, angles: &[f32; JOINTS]) -> f32 {
    let err = shape
        .variants()
        .iter()
        .map(|v| {
            v.iter()
                .zip(angles)
                .map(|(t, a)| wrap_angle(a - t).abs())
                .sum::<f32>()
                / JOINTS as f32
        })
        .fold(f32::INFINITY, f32::min);
    (1.0 - err / SHAPE_SCALE).clamp(0.0, 1.0)
}

/// The Snake's joint angles from its segments' poses, as [`World`] computes them.
fn joint_angles(parts: &[Part; PARTS]) -> [f32; JOINTS] {
    std::array::from_fn(|j| wrap_angle(parts[j + 1].angle - parts[j].angle))
}

/// Which tasks a benchmark holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Tasks {
    /// Colours and shapes scored on the final state, under four policies
    #[default]
    Standard,
    /// Pairs of episodes with the same frames in opposite orders: success forward, failure
    /// reversed (colours, shapes and the tail swinging to one side; see `--order-tasks`)
    Order,
}

/// One kind of order task.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum OrderTask {
    /// The snake turning to the named colour (`order-color`)
    Color,
    /// The named shape forming (`order-shape`)
    Shape,
    /// The tail swinging to the named side of the frame (`order-swing`)
    Swing,
}

/// Which kinds of order task a benchmark draws from: never none.
///
/// A unit is a swing one with probability (swing kinds) / (kinds), drawn from a stream of its
/// own; any other unit is drawn exactly as before swing existed, its colour-or-shape draws
/// redrawn while they pick a kind left out. So with colour and shape alone a benchmark is the
/// one written before the swing task existed, and with all three its colour and shape units are
/// those of the same units without swing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OrderTasks {
    color: bool,
    shape: bool,
    swing: bool,
}

impl Default for OrderTasks {
    fn default() -> Self {
        Self {
            color: true,
            shape: true,
            swing: true,
        }
    }
}

impl OrderTasks {
    /// The kinds in `kinds`, or `None` when it names none.
    pub fn new(kinds: &[OrderTask]) -> Option<Self> {
        let t = Self {
            color: kinds.contains(&OrderTask::Color),
            shape: kinds.contains(&OrderTask::Shape),
            swing: kinds.contains(&OrderTask::Swing),
        };
        (t.color || t.shape || t.swing).then_some(t)
    }

    /// Whether a colour draw (`color`), or else a shape draw, picks a kind these tasks hold.
    fn draws(self, color: bool) -> bool {
        if color { self.color } else { self.shape }
    }

    /// Whether unit `unit` of the benchmark seeded by `seed` is a swing unit.
    fn swing_unit(self, seed: u64, unit: u64) -> bool {
        if !self.swing {
            return false;
        }
        let kinds = [self.color, self.shape, self.swing]
            .iter()
            .filter(|&&k| k)
            .count();
        let mut rng =
            StdRng::seed_from_u64(seed.wrapping_mul(0x2545_F491_4F6C_DD1D) ^ unit ^ 0x5_717e);
        rng.random_bool(1.0 / kinds as f64)
    }
}

/// How the order tasks' colour and swing episodes start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Start {
    /// The whole snake painted one colour (far from a colour goal), joints still
    #[default]
    Painted,
    /// The Snake environment's own reset (random colours per segment), joints wandering; each
    /// unit adds the same start changing to another colour (or shape, or the tail swinging the
    /// other way), a failure both ways
    Reset,
}

/// Minimum RGB distance between an order task's start and goal colours (reward at most 0.25).
const ORDER_COLOR_DISTANCE: f32 = 150.0;
/// Steps that paint the snake its start colour before an order episode is recorded.
const ORDER_PAINT_STEPS: usize = 30;

/// How an episode's actions are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
enum Policy {
    /// Pursues the goal, with noise.
    Expert,
    /// Pursues the goal, then stops part way.
    Partial,
    /// Pursues another goal of the same kind.
    Distractor,
    /// Smooth random moves.
    Random,
    /// An order task's expert, played forward.
    Forward,
    /// The same frames played backwards.
    Reversed,
    /// An order task's distractor (another goal from the same start) played backwards.
    #[serde(rename = "distractor-reversed")]
    DistractorReversed,
}

/// One generated episode.
struct Episode {
    /// The instruction given.
    pub instruction: String,
    /// What it asks for.
    pub goal: Goal,
    /// The policy that acted.
    pub policy: Policy,
    /// RGB frames, [`FRAMES`] of them, 64 x 64.
    pub frames: Vec<Vec<u8>>,
    /// Ground-truth reward from the final state.
    pub reward: f32,
}

/// Generates episode `index` of the benchmark seeded by `seed`.
fn episode(seed: u64, index: u64, renderer: &mut Renderer) -> Episode {
    let mut rng = StdRng::seed_from_u64(seed.wrapping_mul(0xA24B_AED4_963E_E407) ^ index);
    let goal = if rng.random_bool(0.5) {
        Goal::Color(Color::ALL[rng.random_range(0..Color::ALL.len())])
    } else {
        Goal::Shape(*SHAPES.choose(&mut rng).expect("shapes"))
    };
    let instruction = goal.instruction(&mut rng);
    let policy = *[
        Policy::Expert,
        Policy::Expert,
        Policy::Partial,
        Policy::Distractor,
        Policy::Random,
    ]
    .choose(&mut rng)
    .expect("policies");
    let pursued = if policy == Policy::Distractor {
        goal.other(&mut rng)
    } else {
        goal
    };
    let color_target = match pursued {
        Goal::Color(c) => Some(c.rgb()),
        Goal::Shape(_) | Goal::Swing(_) => None,
    };
    let shape_target = match pursued {
        Goal::Shape(s) => Some(*s.variants().choose(&mut rng).expect("variants")),
        Goal::Color(_) | Goal::Swing(_) => None,
    };
    let gain = rng.random_range(0.4..1.5f32);
    let noise = rng.random_range(0.0..0.4f32);
    let start = rng.random_range(0..8usize);
    let stop = match policy {
        Policy::Partial => rng.random_range(start + 1..FRAMES - 5),
        _ => FRAMES,
    };

    let mut world = World::new(Robot::Snake, &mut StdRng::seed_from_u64(rng.random()));
    let mut frames = Vec::with_capacity(FRAMES);
    frames.push(renderer.render(&world.parts()));
    let mut wander = [0.0f32; JOINTS + PARTS * 3];
    for t in 1..FRAMES {
        for w in &mut wander {
            *w = 0.8 * *w + 0.2 * rng.random_range(-1.0..1.0f32);
        }
        let acting = policy != Policy::Random && t >= start && t < stop;
        let angles = world.joint_angles();
        let parts = world.parts();
        let mut speeds = [0.0f32; JOINTS];
        let mut deltas = [[0.0f32; 3]; PARTS];
        for j in 0..JOINTS {
            speeds[j] = match (acting, shape_target) {
                (true, Some(target)) => {
                    (gain * 1.5 * wrap_angle(target[j] - angles[j])).clamp(-1.0, 1.0)
                        + noise * rng.random_range(-1.0..1.0f32)
                }
                (false, _) if policy != Policy::Random && t >= stop => 0.0,
                _ => 0.6 * wander[j],
            };
        }
        for (i, d) in deltas.iter_mut().enumerate() {
            for (c, v) in d.iter_mut().enumerate() {
                *v = match (acting, color_target) {
                    (true, Some(target)) => {
                        (gain * (target[c] - parts[i].color[c]) / (3.0 * MAX_COLOR_DELTA))
                            .clamp(-1.0, 1.0)
                            + noise * rng.random_range(-1.0..1.0f32)
                    }
                    (false, _) if policy != Policy::Random && t >= stop => 0.0,
                    _ => 0.3 * wander[JOINTS + i * 3 + c],
                };
            }
        }
        world.step(&speeds, &deltas);
        frames.push(renderer.render(&world.parts()));
    }
    let reward = goal.score(&world);
    Episode {
        instruction,
        goal,
        policy,
        frames,
        reward,
    }
}

/// One line of the benchmark's manifest.
#[derive(Debug, Serialize)]
struct Line<'a> {
    instruction: &'a str,
    reward: f32,
    success: bool,
    frames: Vec<String>,
    split: Split,
    meta: Meta,
}

/// The benchmark's own annotations of a line, under the manifest's free-form `meta` key.
#[derive(Debug, Serialize)]
struct Meta {
    task: &'static str,
    goal: &'static str,
    policy: Policy,
}

/// One episode as written: index, manifest line, reward, whether held out.
type Written = (usize, String, f32, bool);

/// Counts of a written benchmark.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// Trajectories written.
    pub trajectories: usize,
    /// Of those, held out.
    pub test: usize,
    /// Successes.
    pub successes: usize,
    /// Mean reward.
    pub mean_reward: f64,
    /// The manifest.
    pub manifest: PathBuf,
}

/// What a benchmark holds: how many episodes, from which seed, of which tasks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spec {
    /// Episodes (trajectories) to write.
    pub count: usize,
    /// Seed of every episode.
    pub seed: u64,
    /// Share of split units (episodes, or order units) marked "test".
    pub test_fraction: f64,
    /// Which tasks.
    pub tasks: Tasks,
    /// How the order tasks' colour and swing episodes start (ignored by the standard tasks).
    pub start: Start,
    /// Which kinds of order task (ignored by the standard tasks).
    pub order_tasks: OrderTasks,
}

/// Writes `spec.count` episodes under `out` (`frames/NNNNN/TT.png` and `manifest.jsonl`), with
/// `spec.test_fraction` of them marked "test"; `progress` is called once per episode written.
///
/// The manifest is written last, under a temporary name and renamed, so a benchmark folder either
/// has a complete manifest or none.
pub fn write(
    out: &Path,
    spec: &Spec,
    threads: usize,
    progress: &(dyn Fn() + Sync),
) -> std::io::Result<Summary> {
    let Spec {
        count,
        seed,
        test_fraction,
        tasks,
        start,
        ..
    } = *spec;
    let threads = threads.max(1);
    let units = match tasks {
        Tasks::Standard => count,
        Tasks::Order => count.div_ceil(per_unit(start)),
    };
    let results: Vec<std::io::Result<Vec<Written>>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|w| {
                scope.spawn(move || {
                    let mut renderer = Renderer::default();
                    let mut lines = Vec::new();
                    for unit in (w..units).step_by(threads) {
                        let written = match tasks {
                            Tasks::Standard => {
                                standard_line(out, seed, unit, test_fraction, &mut renderer)?
                            }
                            Tasks::Order => order_lines(out, spec, unit, &mut renderer)?,
                        };
                        for l in written {
                            lines.push(l);
                            progress();
                        }
                    }
                    Ok(lines)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("a synth worker panicked"))
            .collect()
    });
    let mut lines = Vec::with_capacity(count);
    for r in results {
        lines.extend(r?);
    }
    lines.sort_by_key(|l| l.0);
    let manifest = out.join("manifest.jsonl");
    reward_server::atomic_file::write_with(&manifest, |w| {
        for l in &lines {
            writeln!(w, "{}", l.1)?;
        }
        Ok(())
    })?;
    let rewards: Vec<f32> = lines.iter().map(|l| l.2).collect();
    Ok(Summary {
        trajectories: lines.len(),
        test: lines.iter().filter(|l| l.3).count(),
        successes: rewards.iter().filter(|&&r| r >= SUCCESS_THRESHOLD).count(),
        mean_reward: super::stats::mean(&rewards),
        manifest,
    })
}

/// Writes `frames` as `frames/NNNNN/TT.png` for episode `i`; returns their manifest paths.
fn save_frames(
    out: &Path,
    i: usize,
    frames: &[Vec<u8>],
    renderer: &Renderer,
) -> std::io::Result<Vec<String>> {
    let dir = out.join("frames").join(format!("{i:05}"));
    std::fs::create_dir_all(&dir)?;
    let mut paths = Vec::with_capacity(frames.len());
    for (t, rgb) in frames.iter().enumerate() {
        let name = format!("{t:02}.png");
        crate::snake::render::save_png(&dir.join(&name), renderer.size(), rgb)
            .map_err(std::io::Error::other)?;
        paths.push(format!("frames/{i:05}/{name}"));
    }
    Ok(paths)
}

/// Whether split unit `unit` (an episode, or an order pair) is held out.
fn held_out(seed: u64, unit: usize, test_fraction: f64) -> bool {
    StdRng::seed_from_u64(seed ^ 0x7e57 ^ (unit as u64) << 8).random_bool(test_fraction)
}

/// The manifest line of standard episode `i`, its frames written.
fn standard_line(
    out: &Path,
    seed: u64,
    i: usize,
    test_fraction: f64,
    renderer: &mut Renderer,
) -> std::io::Result<Vec<Written>> {
    let ep = episode(seed, i as u64, renderer);
    let frames = save_frames(out, i, &ep.frames, renderer)?;
    let test = held_out(seed, i, test_fraction);
    let line = Line {
        instruction: &ep.instruction,
        reward: ep.reward,
        success: ep.reward >= SUCCESS_THRESHOLD,
        frames,
        split: if test { Split::Test } else { Split::Train },
        meta: Meta {
            task: match ep.goal {
                Goal::Color(_) => "color",
                Goal::Shape(_) => "shape",
                Goal::Swing(_) => unreachable!("the standard tasks draw no swing goal"),
            },
            goal: ep.goal.name(),
            policy: ep.policy,
        },
    };
    let json = serde_json::to_string(&line).expect("a line serialises");
    Ok(vec![(i, json, ep.reward, test)])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The spec of `count` episodes from `seed`.
    fn spec(count: usize, seed: u64, test_fraction: f64, tasks: Tasks, start: Start) -> Spec {
        Spec {
            count,
            seed,
            test_fraction,
            tasks,
            start,
            order_tasks: OrderTasks::default(),
        }
    }

    #[test]
    fn rewards_score_the_final_state() {
        let red = Color::Red.rgb();
        assert_eq!(color_reward(Color::Red, &[red; PARTS]), 1.0);
        let blue = Color::Blue.rgb();
        assert!(color_reward(Color::Red, &[blue; PARTS]) < 0.1);
        // Half the segments red, half 100 away: mean distance 60 (3 of 5 at 100) -> 0.7.
        let off = [red[0] - 100.0, red[1], red[2]];
        let colors = [red, red, off, off, off];
        assert!((color_reward(Color::Red, &colors) - 0.7).abs() < 1e-5);
        let circle = [2.0 * PI / 5.0; JOINTS];
        assert_eq!(shape_reward(Shape::Circle, &circle), 1.0);
        // The mirror image is the same shape.
        assert_eq!(shape_reward(Shape::Circle, &circle.map(|a| -a)), 1.0);
        assert_eq!(shape_reward(Shape::Line, &circle), 0.0);
        let l = [0.0, 0.0, -FRAC_PI_2, 0.0];
        assert_eq!(shape_reward(Shape::L, &l), 1.0);
        // 0.4 rad mean error -> 0.5.
        assert!((shape_reward(Shape::Line, &[0.4; JOINTS]) - 0.5).abs() < 1e-5);
        // A goal scores a state through these, from the segments' colours and poses.
        let world = World::seeded(Robot::Snake, 3);
        let parts = world.parts();
        assert_eq!(
            Goal::Color(Color::Red).reward(&parts),
            color_reward(Color::Red, &parts.map(|p| p.color))
        );
        assert_eq!(
            Goal::Shape(Shape::U).reward(&parts),
            shape_reward(Shape::U, &world.joint_angles())
        );
    }

    #[test]
    fn episodes_are_seeded_and_experts_beat_random_moves() {
        let mut r = Renderer::default();
        let a = episode(7, 3, &mut r);
        let b = episode(7, 3, &mut r);
        assert_eq!(a.frames, b.frames);
        assert_eq!(a.instruction, b.instruction);
        assert_eq!(a.frames.len(), FRAMES);
        let (mut expert, mut random) = (Vec::new(), Vec::new());
        for i in 0..120 {
            let e = episode(1, i, &mut r);
            match e.policy {
                Policy::Expert => expert.push(e.reward),
                Policy::Random => random.push(e.reward),
                _ => {}
            }
        }
        let (me, mr) = (
            super::super::stats::mean(&expert),
            super::super::stats::mean(&random),
        );
        assert!(me > mr + 0.2, "expert {me} vs random {mr}");
    }

    #[test]
    fn order_episodes_hold_the_same_frames_in_opposite_orders() {
        let dir = tempfile::tempdir().unwrap();
        let s = write(
            dir.path(),
            &spec(11, 2, 0.3, Tasks::Order, Start::Painted),
            2,
            &|| {},
        )
        .unwrap();
        assert_eq!(s.trajectories, 11);
        let m = super::super::manifest::Manifest::read(&s.manifest, None).unwrap();
        let lines: Vec<serde_json::Value> = std::fs::read_to_string(&s.manifest)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(m.entries.len(), 11);
        for pair in lines.chunks(2).filter(|c| c.len() == 2) {
            let (f, b) = (&pair[0], &pair[1]);
            let mut frames: Vec<_> = f["frames"].as_array().unwrap().clone();
            frames.reverse();
            assert_eq!(&frames, b["frames"].as_array().unwrap());
            assert_eq!(f["instruction"], b["instruction"]);
            assert_eq!(f["split"], b["split"]);
            assert_eq!(
                (f["success"].as_bool(), b["success"].as_bool()),
                (Some(true), Some(false))
            );
            assert_eq!(f["meta"]["policy"], "forward");
            assert_eq!(b["meta"]["policy"], "reversed");
            assert!(f["meta"]["task"].as_str().unwrap().starts_with("order-"));
        }
        // The odd last episode is a forward one alone.
        assert_eq!(lines[10]["meta"]["policy"], "forward");
        assert_eq!(s.successes, 6);
    }

    /// The manifest lines of `spec` written under `dir`.
    fn lines(dir: &Path, spec: &Spec) -> Vec<serde_json::Value> {
        let s = write(dir, spec, 2, &|| {}).unwrap();
        std::fs::read_to_string(&s.manifest)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    }

    #[test]
    fn swing_episodes_hold_the_same_frames_in_opposite_orders() {
        let swing = OrderTasks::new(&[OrderTask::Swing]).unwrap();
        for (start, per) in [(Start::Painted, 2), (Start::Reset, 4)] {
            let dir = tempfile::tempdir().unwrap();
            let s = Spec {
                order_tasks: swing,
                ..spec(12, 4, 0.3, Tasks::Order, start)
            };
            let lines = lines(dir.path(), &s);
            assert_eq!(lines.len(), 12);
            for unit in lines.chunks(per) {
                assert!(unit.iter().all(|l| l["meta"]["task"] == "order-swing"));
                assert!(
                    unit.iter()
                        .all(|l| l["instruction"] == unit[0]["instruction"])
                );
                assert!(unit.iter().all(|l| l["split"] == unit[0]["split"]));
                let side = unit[0]["meta"]["goal"].as_str().unwrap();
                let named = side.strip_prefix("tail-").unwrap();
                assert!(
                    unit[0]["instruction"]
                        .as_str()
                        .unwrap()
                        .ends_with(&format!("the tail to the {named}")),
                    "{}",
                    unit[0]
                );
                for pair in unit.chunks(2) {
                    let mut frames = pair[0]["frames"].as_array().unwrap().clone();
                    frames.reverse();
                    assert_eq!(&frames, pair[1]["frames"].as_array().unwrap());
                }
                let success: Vec<_> = unit.iter().map(|l| l["success"].as_bool()).collect();
                let rewards: Vec<f64> =
                    unit.iter().map(|l| l["reward"].as_f64().unwrap()).collect();
                assert_eq!(success[..2], [Some(true), Some(false)]);
                assert!(rewards[1] < 0.5, "{rewards:?}");
                if per == 4 {
                    assert_eq!(success[2..], [Some(false), Some(false)]);
                    assert!(rewards[2] < 0.5, "{rewards:?}");
                }
            }
        }
    }

    #[test]
    fn swing_units_leave_the_other_order_units_as_they_were() {
        let before = OrderTasks::new(&[OrderTask::Color, OrderTask::Shape]).unwrap();
        for start in [Start::Painted, Start::Reset] {
            let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
            let mixed = lines(a.path(), &spec(40, 3, 0.3, Tasks::Order, start));
            let without = Spec {
                order_tasks: before,
                ..spec(40, 3, 0.3, Tasks::Order, start)
            };
            let without = lines(b.path(), &without);
            let mut swung = 0;
            for (m, w) in mixed.iter().zip(&without) {
                assert_ne!(w["meta"]["task"], "order-swing");
                if m["meta"]["task"] == "order-swing" {
                    swung += 1;
                    continue;
                }
                assert_eq!(m, w);
                for f in m["frames"].as_array().unwrap() {
                    let f = f.as_str().unwrap();
                    assert_eq!(
                        std::fs::read(a.path().join(f)).unwrap(),
                        std::fs::read(b.path().join(f)).unwrap()
                    );
                }
            }
            assert!(swung > 0, "{start:?}: no swing episodes");
        }
        // A third of the units swing by default; none without swing, all with swing alone.
        let share = |t: OrderTasks| (0..3000).filter(|&u| t.swing_unit(3, u)).count();
        assert!((900..1100).contains(&share(OrderTasks::default())));
        assert_eq!(share(before), 0);
        assert_eq!(share(OrderTasks::new(&[OrderTask::Swing]).unwrap()), 3000);
        assert!(OrderTasks::new(&[]).is_none());
    }

    #[test]
    fn reset_units_write_four_episodes_each() {
        let dir = tempfile::tempdir().unwrap();
        let s = write(
            dir.path(),
            &spec(10, 2, 0.3, Tasks::Order, Start::Reset),
            2,
            &|| {},
        )
        .unwrap();
        assert_eq!(s.trajectories, 10);
        let lines: Vec<serde_json::Value> = std::fs::read_to_string(&s.manifest)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        for unit in lines.chunks(4).filter(|c| c.len() == 4) {
            let policies: Vec<_> = unit.iter().map(|l| l["meta"]["policy"].clone()).collect();
            assert_eq!(
                policies,
                ["forward", "reversed", "distractor", "distractor-reversed"]
            );
            let success: Vec<_> = unit.iter().map(|l| l["success"].as_bool()).collect();
            assert_eq!(success, [Some(true), Some(false), Some(false), Some(false)]);
            for pair in unit.chunks(2) {
                let mut frames = pair[0]["frames"].as_array().unwrap().clone();
                frames.reverse();
                assert_eq!(&frames, pair[1]["frames"].as_array().unwrap());
            }
            assert!(unit.iter().all(|l| l["split"] == unit[0]["split"]));
            assert!(
                unit.iter()
                    .all(|l| l["instruction"] == unit[0]["instruction"])
            );
        }
        // The last unit is cut at the count: its own clip only.
        assert_eq!(lines[9]["meta"]["policy"], "reversed");
        assert_eq!(s.successes, 3);
    }

    #[test]
    fn write_gives_a_manifest_the_reader_accepts() {
        let dir = tempfile::tempdir().unwrap();
        let s = write(
            dir.path(),
            &spec(12, 5, 0.25, Tasks::Standard, Start::Painted),
            2,
            &|| {},
        )
        .unwrap();
        assert_eq!(s.trajectories, 12);
        let m = super::super::manifest::Manifest::read(&s.manifest, None).unwrap();
        assert_eq!(m.entries.len(), 12);
        assert!(m.entries.iter().all(|e| e.split.is_some()));
        let again = tempfile::tempdir().unwrap();
        write(
            again.path(),
            &spec(12, 5, 0.25, Tasks::Standard, Start::Painted),
            1,
            &|| {},
        )
        .unwrap();
        assert_eq!(
            std::fs::read(dir.path().join("manifest.jsonl")).unwrap(),
            std::fs::read(again.path().join("manifest.jsonl")).unwrap()
        );
    }
}
