//! Order tasks that start where the Snake environment's episodes start
//! ([`Start::Reset`](super::Start::Reset)).
//!
//! A policy trained on a head sees episodes that begin at the environment's reset: a random pose
//! and random colours per segment ([`reset_world`]), with the joints moving. The painted order
//! tasks begin with a one-colour snake, so a head trained on them is scored out of its training
//! distribution there. Each unit here starts from one reset and holds two clips from it:
//!
//! - the goal's own: the colour changing to the named one (joints wandering) or the named shape
//!   forming, a success forward and a failure reversed;
//! - a distractor: the same start changing to another colour far from the named one, or forming
//!   another shape, a failure both ways under the same instruction.
//!
//! So the head must reward ending in the named colour or shape, not any change, and the order of
//! the frames still decides the goal's own clip. Swing units from a reset (the tail's own clip,
//! and a distractor swinging it the other way) are drawn in [`swing`](super::swing).

use rand::{Rng, SeedableRng, rngs::StdRng, seq::IndexedRandom};

use super::order::{Clip, OrderUnit, Script, play, rgb_distance};
use super::{
    Color, FRAMES, Goal, ORDER_COLOR_DISTANCE, OrderTasks, Policy, Renderer, SHAPES,
    SUCCESS_THRESHOLD,
};
use crate::snake::env::reset_world;
use crate::snake::world::Robot;

/// Most goal reward a distractor may end with (and the goal's clip start with).
pub(super) const FAILURE_BELOW: f32 = 0.5;

/// Generates reset-start order unit `unit` of the benchmark seeded by `seed`, a colour or shape
/// one of the kinds `tasks` holds, retried with new draws until the goal's clip succeeds forward
/// and fails reversed and the distractor fails.
pub(super) fn reset_unit(
    seed: u64,
    unit: u64,
    tasks: OrderTasks,
    renderer: &mut Renderer,
) -> OrderUnit {
    for attempt in 0u64.. {
        let mut rng = StdRng::seed_from_u64(
            seed.wrapping_mul(0xD1B5_4A32_D192_ED03) ^ unit ^ (attempt << 48) ^ 0x5e7_5e7,
        );
        let world_seed: u64 = rng.random();
        let color = rng.random_bool(0.5);
        if !tasks.draws(color) {
            continue;
        }
        let (goal, other) = if color {
            let to = Color::ALL[rng.random_range(0..Color::ALL.len())];
            let far: Vec<Color> = Color::ALL
                .into_iter()
                .filter(|c| rgb_distance(c.rgb(), to.rgb()) >= ORDER_COLOR_DISTANCE)
                .collect();
            let Some(&away) = far.choose(&mut rng) else {
                continue;
            };
            (Goal::Color(to), Goal::Color(away))
        } else {
            let shape = Goal::Shape(*SHAPES.choose(&mut rng).expect("shapes"));
            (shape, shape.other(&mut rng))
        };
        let instruction = goal.instruction(&mut rng);
        let mut clip = |pursued: Goal, policies: [Policy; 2], rng: &mut StdRng| {
            let script = script(pursued, rng);
            let mut world = reset_world(Robot::Snake, &mut StdRng::seed_from_u64(world_seed));
            let before = goal.score(&world);
            let frames = play(&mut world, &script, rng, renderer);
            Clip {
                frames,
                policies,
                rewards: [goal.score(&world), before],
            }
        };
        let own = clip(goal, [Policy::Forward, Policy::Reversed], &mut rng);
        let distractor = clip(
            other,
            [Policy::Distractor, Policy::DistractorReversed],
            &mut rng,
        );
        let [forward, reversed] = own.rewards;
        if forward >= SUCCESS_THRESHOLD
            && reversed < FAILURE_BELOW
            && distractor.rewards[0] < FAILURE_BELOW
        {
            debug_assert_eq!(own.frames.len(), FRAMES);
            return OrderUnit {
                instruction,
                goal,
                clips: vec![own, distractor],
            };
        }
    }
    unreachable!("the attempts never end")
}

/// The actions that pursue `goal` with a random gain and noise: the colour changing with the
/// joints wandering, or the joints forming one variant of the shape.
fn script(goal: Goal, rng: &mut StdRng) -> Script {
    let (color, shape) = match goal {
        Goal::Color(c) => (Some(c.rgb()), None),
        Goal::Shape(s) => (None, Some(*s.variants().choose(rng).expect("variants"))),
        Goal::Swing(_) => unreachable!("swing units are drawn by the swing module"),
    };
    Script {
        color,
        shape,
        gain: rng.random_range(0.8..1.5f32),
        noise: rng.random_range(0.0..0.1f32),
        wander: true,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::snake::env::SnakeEnv;

    #[test]
    fn units_start_at_the_environments_reset() {
        let mut r = Renderer::default();
        let mut kinds = std::collections::HashSet::new();
        let all = OrderTasks::default();
        for unit in 0..10 {
            let u = reset_unit(4, unit, all, &mut r);
            assert_eq!(u.clips.len(), 2);
            let [own, distractor] = [&u.clips[0], &u.clips[1]];
            // Both clips leave the same reset.
            assert_eq!(own.frames[0], distractor.frames[0]);
            assert_eq!(own.rewards[1], distractor.rewards[1]);
            assert!(
                own.rewards[0] >= SUCCESS_THRESHOLD,
                "unit {unit}: {:?}",
                own.rewards
            );
            assert!(
                own.rewards[1] < FAILURE_BELOW,
                "unit {unit}: {:?}",
                own.rewards
            );
            assert!(
                distractor.rewards[0] < FAILURE_BELOW,
                "{:?}",
                distractor.rewards
            );
            assert_eq!(own.policies, [Policy::Forward, Policy::Reversed]);
            assert_eq!(
                distractor.policies,
                [Policy::Distractor, Policy::DistractorReversed]
            );
            assert_eq!(own.frames.len(), FRAMES);
            assert_ne!(own.frames[FRAMES - 1], distractor.frames[FRAMES - 1]);
            kinds.insert(std::mem::discriminant(&u.goal));
        }
        assert_eq!(kinds.len(), 2, "both colour and shape units");
        let again = reset_unit(4, 3, all, &mut r);
        assert_eq!(
            again.clips[1].frames,
            reset_unit(4, 3, all, &mut r).clips[1].frames
        );
    }

    #[test]
    fn the_reset_is_the_environments_own() {
        // A Snake environment seeded with s starts from reset_world(seed s): the frame a policy
        // sees first is the one these units start from for the same draw.
        let mut r = Renderer::default();
        let mut env = SnakeEnv::new(Robot::Snake, 30, 77);
        let world = reset_world(Robot::Snake, &mut StdRng::seed_from_u64(77));
        assert_eq!(env.render(), r.render(&world.parts()));
        // Its colours differ per segment, unlike a painted start.
        let colors = world.parts().map(|p| p.color);
        assert!(colors.windows(2).any(|w| w[0] != w[1]), "{colors:?}");
    }
}
