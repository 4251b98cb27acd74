//! The order tasks ([`Tasks::Order`](super::Tasks::Order)): clips played forward and reversed.
//!
//! A clip is 30 frames of a colour change, a shape forming or the tail swinging to one side
//! ([`swing`]). Written forward it is one episode and reversed another, under the
//! same instruction, sharing their PNG files and split.

use rand::{Rng, SeedableRng, rngs::StdRng, seq::IndexedRandom};

use super::{
    Color, FRAMES, Goal, JOINTS, Line, MAX_COLOR_DELTA, Meta, ORDER_COLOR_DISTANCE,
    ORDER_PAINT_STEPS, OrderTasks, PARTS, Path, Policy, Renderer, Robot, SHAPES, SUCCESS_THRESHOLD,
    Spec, Split, Start, World, Written, held_out, reset, save_frames, swing, wrap_angle,
};

/// Frames of an order task played forward, and what they are worth forward and reversed.
pub(super) struct Clip {
    /// The frames, in the order they were played.
    pub(super) frames: Vec<Vec<u8>>,
    /// The policies the forward and the reversed episode are labelled with.
    pub(super) policies: [Policy; 2],
    /// Rewards of the forward episode (its last frame's state) and of the reversed one (the
    /// first frame's state).
    pub(super) rewards: [f32; 2],
}

/// One unit of the order tasks: an instruction and its clips, each written forward then
/// reversed. The first clip is the success forward and the failure reversed.
pub(super) struct OrderUnit {
    /// The instruction every episode of the unit is given.
    pub(super) instruction: String,
    /// What it asks for.
    pub(super) goal: Goal,
    /// The clips, the goal's own first.
    pub(super) clips: Vec<Clip>,
}

/// What an order clip's actions pursue, and how hard.
pub(super) struct Script {
    /// The colour every segment moves towards, if any.
    pub(super) color: Option<[f32; 3]>,
    /// The joint angles the joints move towards, if any.
    pub(super) shape: Option<[f32; JOINTS]>,
    /// Gain of both controllers.
    pub(super) gain: f32,
    /// Noise on the joint speeds of a shape.
    pub(super) noise: f32,
    /// Whether the joints wander smoothly while a colour changes (as a policy's do).
    pub(super) wander: bool,
}

/// Plays `script` on `world`: [`FRAMES`] frames, the first before any step.
pub(super) fn play(
    world: &mut World,
    script: &Script,
    rng: &mut StdRng,
    renderer: &mut Renderer,
) -> Vec<Vec<u8>> {
    let mut wander = [0.0f32; JOINTS];
    let mut frames = Vec::with_capacity(FRAMES);
    frames.push(renderer.render(&world.parts()));
    for _ in 1..FRAMES {
        let speeds = match script.shape {
            Some(target) => {
                let angles = world.joint_angles();
                std::array::from_fn(|j| {
                    (script.gain * 1.5 * wrap_angle(target[j] - angles[j])).clamp(-1.0, 1.0)
                        + script.noise * rng.random_range(-1.0..1.0f32)
                })
            }
            None if script.wander => {
                for w in &mut wander {
                    *w = 0.8 * *w + 0.2 * rng.random_range(-1.0..1.0f32);
                }
                wander
            }
            None => [0.0; JOINTS],
        };
        let deltas = match script.color {
            Some(target) => color_step(world, target, script.gain),
            None => [[0.0; 3]; PARTS],
        };
        world.step(&speeds, &deltas);
        frames.push(renderer.render(&world.parts()));
    }
    frames
}

/// Episodes in one unit of the order tasks starting as `start` says.
pub(super) fn per_unit(start: Start) -> usize {
    match start {
        Start::Painted => 2,
        Start::Reset => 4,
    }
}

/// Generates order pair `pair` of the benchmark seeded by `seed`: a colour change (from a
/// one-colour snake) or a shape forming, of the kinds `tasks` holds, retried with new draws until
/// forward is a success and reversed a clear failure.
pub(super) fn order_pair(
    seed: u64,
    pair: u64,
    tasks: OrderTasks,
    renderer: &mut Renderer,
) -> OrderUnit {
    for attempt in 0u64.. {
        let mut rng = StdRng::seed_from_u64(
            seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ pair ^ (attempt << 48) ^ 0x0_7de7,
        );
        let mut world = World::new(Robot::Snake, &mut StdRng::seed_from_u64(rng.random()));
        let still = [0.0f32; JOINTS];
        let color = rng.random_bool(0.5);
        if !tasks.draws(color) {
            continue;
        }
        let (goal, color_target, shape_target) = if color {
            let to = Color::ALL[rng.random_range(0..Color::ALL.len())];
            let far: Vec<Color> = Color::ALL
                .into_iter()
                .filter(|c| rgb_distance(c.rgb(), to.rgb()) >= ORDER_COLOR_DISTANCE)
                .collect();
            let Some(&from) = far.choose(&mut rng) else {
                continue;
            };
            for _ in 0..ORDER_PAINT_STEPS {
                world.step(&still, &color_step(&world, from.rgb(), 1.0));
            }
            (Goal::Color(to), Some(to.rgb()), None)
        } else {
            let shape = *SHAPES.choose(&mut rng).expect("shapes");
            let target = *shape.variants().choose(&mut rng).expect("variants");
            (Goal::Shape(shape), None, Some(target))
        };
        let instruction = goal.instruction(&mut rng);
        let script = Script {
            color: color_target,
            shape: shape_target,
            gain: rng.random_range(0.8..1.5f32),
            noise: rng.random_range(0.0..0.1f32),
            wander: false,
        };
        let reversed = goal.score(&world);
        let frames = play(&mut world, &script, &mut rng, renderer);
        let forward = goal.score(&world);
        if forward >= SUCCESS_THRESHOLD && reversed < 0.5 {
            return OrderUnit {
                instruction,
                goal,
                clips: vec![Clip {
                    frames,
                    policies: [Policy::Forward, Policy::Reversed],
                    rewards: [forward, reversed],
                }],
            };
        }
    }
    unreachable!("the attempts never end")
}

/// RGB distance of two colours.
pub(super) fn rgb_distance(a: [f32; 3], b: [f32; 3]) -> f32 {
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f32>()
        .sqrt()
}

/// Colour actions that move every segment towards `target` (full speed at `gain` 1).
pub(super) fn color_step(world: &World, target: [f32; 3], gain: f32) -> [[f32; 3]; PARTS] {
    world.parts().map(|p| {
        std::array::from_fn(|c| {
            (gain * (target[c] - p.color[c]) / MAX_COLOR_DELTA).clamp(-1.0, 1.0)
        })
    })
}

/// The manifest lines of order unit `unit` of `spec`: episodes `k unit` to `k unit + k - 1` for
/// `k` per unit (those below its count), each clip's frames written once under its forward
/// episode's folder.
pub(super) fn order_lines(
    out: &Path,
    spec: &Spec,
    unit: usize,
    renderer: &mut Renderer,
) -> std::io::Result<Vec<Written>> {
    let Spec {
        count,
        seed,
        test_fraction,
        start,
        order_tasks: tasks,
        ..
    } = *spec;
    let u = match start {
        _ if tasks.swing_unit(seed, unit as u64) => {
            swing::swing_unit(seed, unit as u64, start, renderer)
        }
        Start::Painted => order_pair(seed, unit as u64, tasks, renderer),
        Start::Reset => reset::reset_unit(seed, unit as u64, tasks, renderer),
    };
    let first = per_unit(start) * unit;
    let test = held_out(seed, unit, test_fraction);
    let task = match u.goal {
        Goal::Color(_) => "order-color",
        Goal::Shape(_) => "order-shape",
        Goal::Swing(_) => "order-swing",
    };
    let mut lines = Vec::new();
    for (c, clip) in u.clips.iter().enumerate() {
        let i = first + 2 * c;
        if i >= count {
            break;
        }
        let frames = save_frames(out, i, &clip.frames, renderer)?;
        for (k, (policy, reward)) in clip.policies.into_iter().zip(clip.rewards).enumerate() {
            if i + k >= count {
                break;
            }
            let mut ordered = frames.clone();
            if k == 1 {
                ordered.reverse();
            }
            let line = Line {
                instruction: &u.instruction,
                reward,
                success: reward >= SUCCESS_THRESHOLD,
                frames: ordered,
                split: if test { Split::Test } else { Split::Train },
                meta: Meta {
                    task,
                    goal: u.goal.name(),
                    policy,
                },
            };
            let json = serde_json::to_string(&line).expect("a line serialises");
            lines.push((i + k, json, reward, test));
        }
    }
    Ok(lines)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn order_pairs_succeed_forward_and_fail_reversed() {
        let mut r = Renderer::default();
        let mut kinds = std::collections::HashSet::new();
        for pair in 0..12 {
            let u = order_pair(3, pair, OrderTasks::default(), &mut r);
            let [forward, reversed] = u.clips[0].rewards;
            assert!(forward >= SUCCESS_THRESHOLD, "pair {pair}: {forward}");
            assert!(reversed < 0.5, "pair {pair}: {reversed}");
            let frames = &u.clips[0].frames;
            assert_eq!(frames.len(), FRAMES);
            // The frames change: the first and the last differ.
            assert_ne!(frames[0], frames[FRAMES - 1]);
            kinds.insert(std::mem::discriminant(&u.goal));
        }
        assert_eq!(kinds.len(), 2, "both colour and shape pairs");
        let all = OrderTasks::default();
        let again = order_pair(3, 5, all, &mut r);
        assert_eq!(
            again.clips[0].frames,
            order_pair(3, 5, all, &mut r).clips[0].frames
        );
    }
}
