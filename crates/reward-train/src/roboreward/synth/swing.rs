//! The swing order task (`order-swing`): the tail swinging from one side of the frame to the
//! other.
//!
//! The Snake cannot translate, but its joints swing. A swing clip turns the last joint so that
//! the tail (the last segment; the Snake is laid out head to tail) swings from pointing to one
//! side to pointing to the other, under "swing the tail to the left" (or "right"). Only the last
//! joint moves: the Snake floats free, so swinging two segments turns the rest of the body the
//! other way by about 45 degrees, and the tail's swing is then hard to see against the body's
//! turn; one segment turns the body by about 15.
//!
//! "Left" and "right" are the frame's, as its viewer sees them: the camera maps world x to image
//! x unchanged (it flips y only). The reward of a state ([`reward`]) is how far the tail points
//! to the named side, from the joint it hangs on to its free end, measured along image x; it
//! does not depend on how the rest of the body leans or curls. So forward (ending on the named
//! side) is a success and the same frames reversed (ending on the other side) a failure.
//!
//! One-colour segments look alike, so a frame shows which end is the tail only by where it is:
//! every swing clip starts and ends with the snake upright, head at the top and tail at the
//! bottom (the line from the head to the fourth segment within 0.3 rad, 17 degrees, of straight
//! down). At both ends of the goal's clip the tail's centre is also at least 1.5 pixels to the
//! side it points to of the other segments' mean x, so a viewer comparing the tail with the
//! body's centre sees the same side. Clips are redrawn until that holds.
//!
//! - [`Start::Painted`]: the snake is painted one colour while its joints
//!   settle straight with the tail bent 1.1 to 1.5 rad to one side; the clip bends it as far to
//!   the other. Half the clips swing towards the named side and are written as played; the other
//!   half swing away from it and are written reversed, so the forward episode (the success) ends
//!   on the named side either way. Forward, the swing then comes early in half the pairs and late
//!   in the others: a head cannot tell success by when the frames change (as the colour and
//!   shape clips, which always change early forward, allow) and must read the side.
//! - [`Start::Reset`]: the clip starts at an upright environment reset
//!   (random colours and bends) with the tail pointing to the other side (reward under 0.35);
//!   the other joints hold their bends. The unit's distractor swings the tail from the same start
//!   further to the other side: a failure both ways, so a head must see which way the tail
//!   swings, not only that it swings.

use std::f32::consts::FRAC_PI_2;

use rand::{Rng, SeedableRng, rngs::StdRng, seq::IndexedRandom};

use super::order::{Clip, OrderUnit, Script, color_step, play};
use super::reset::FAILURE_BELOW;
use super::{
    Color, Goal, JOINTS, ORDER_PAINT_STEPS, PARTS, Part, Policy, Renderer, Robot,
    SUCCESS_THRESHOLD, Start, World, joint_angles, wrap_angle,
};
use crate::snake::env::reset_world;

/// The tail: the last segment.
const TAIL: usize = PARTS - 1;
/// Largest tilt from straight down of the line from the head's centre to the fourth segment's
/// for the snake to count as upright.
const UPRIGHT_TILT: f32 = 0.3;
/// Range of the bend of the swinging joint, radians.
const BEND: std::ops::Range<f32> = 1.1..1.5;
/// How far (world units, 1.5 pixels) the tail's centre must be to the side of the other
/// segments' mean at both ends of the goal's clip.
const CLEAR_OF_CENTRE: f32 = 0.15;
/// Most reward a swing clip may start with (the end of its reversed episode): the tail clearly
/// on the other side.
const STARTS_BELOW: f32 = 0.35;

/// A side of the frame, as its viewer sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(super) enum Side {
    /// Towards the frame's left edge (smaller image x).
    Left,
    /// Towards the frame's right edge.
    Right,
}

impl Side {
    /// -1 on the left, +1 on the right: the direction of image (and world) x.
    fn sign(self) -> f32 {
        match self {
            Side::Left => -1.0,
            Side::Right => 1.0,
        }
    }

    /// The side facing this one.
    pub(super) fn other(self) -> Self {
        match self {
            Side::Left => Side::Right,
            Side::Right => Side::Left,
        }
    }

    /// The goal's name in the manifest.
    pub(super) fn goal_name(self) -> &'static str {
        match self {
            Side::Left => "tail-left",
            Side::Right => "tail-right",
        }
    }

    /// An instruction naming this side ("swing the tail to the left").
    pub(super) fn instruction(self, rng: &mut StdRng) -> String {
        let verb = [
            "swing the tail to the",
            "move the tail to the",
            "point the tail to the",
        ]
        .choose(rng)
        .expect("phrasings");
        let side = match self {
            Side::Left => "left",
            Side::Right => "right",
        };
        format!("{verb} {side}")
    }
}

/// How far the tail reaches to `side`: 0.5 plus half the image-x distance from the joint it
/// hangs on to its free end, over its length, clamped to [0, 1]. 1 is the tail pointing straight
/// at `side`, 0.5 pointing up or down, 0 pointing straight at the other side.
pub(super) fn reward(side: Side, parts: &[Part; PARTS]) -> f32 {
    // The tail points from its joint to its free end along its own x axis, so that distance over
    // its length is the cosine of its angle.
    (0.5 + 0.5 * side.sign() * parts[TAIL].angle.cos()).clamp(0.0, 1.0)
}

/// How far the tail's centre is towards `side` from the mean of the other segments' centres,
/// in world units (a tenth of the frame each): what a viewer compares the tail with.
fn off_centre(side: Side, parts: &[Part; PARTS]) -> f32 {
    let rest = parts[..TAIL].iter().map(|p| p.x).sum::<f32>() / TAIL as f32;
    side.sign() * (parts[TAIL].x - rest)
}

/// Whether the snake stands head up: the line from the head's centre to the fourth segment's
/// points within [`UPRIGHT_TILT`] of straight down.
fn upright(parts: &[Part; PARTS]) -> bool {
    let (head, hinge) = (parts[0], parts[TAIL - 1]);
    let down = (hinge.y - head.y).atan2(hinge.x - head.x);
    wrap_angle(down + FRAC_PI_2).abs() <= UPRIGHT_TILT
}

/// Joint angles that bend the tail's joint by `bend` towards `side` of an upright snake, the
/// other joints kept at `angles`. Bending a joint positively turns the segments after it
/// anticlockwise, so on a snake standing head up the tail goes right.
fn targets(side: Side, bend: f32, angles: &[f32; JOINTS]) -> [f32; JOINTS] {
    let mut t = *angles;
    t[JOINTS - 1] = side.sign() * bend;
    t
}

/// Generates swing unit `unit` of the benchmark seeded by `seed`, starting as `start` says.
pub(super) fn swing_unit(seed: u64, unit: u64, start: Start, renderer: &mut Renderer) -> OrderUnit {
    (0u64..)
        .find_map(|a| attempt(seed, unit, a, start, renderer))
        .expect("the attempts never end")
        .0
}

/// Attempt `attempt` at swing unit `unit`, with the state each clip's forward episode ends in.
/// `None` unless the snake is upright at both ends of every clip, the forward episode of the
/// goal's clip ends a success with the tail on the named side of the body's centre, its reversed
/// episode ends below [`STARTS_BELOW`] on the other side, and a distractor ends below
/// [`FAILURE_BELOW`].
fn attempt(
    seed: u64,
    unit: u64,
    attempt: u64,
    start: Start,
    renderer: &mut Renderer,
) -> Option<(OrderUnit, Vec<[Part; PARTS]>)> {
    let mut rng = StdRng::seed_from_u64(
        seed.wrapping_mul(0xBF58_476D_1CE4_E5B9) ^ unit ^ (attempt << 48) ^ 0x5_3196,
    );
    let world_seed: u64 = rng.random();
    let side = if rng.random_bool(0.5) {
        Side::Left
    } else {
        Side::Right
    };
    let goal = Goal::Swing(side);
    let instruction = goal.instruction(&mut rng);
    let new_world = || match start {
        Start::Painted => World::new(Robot::Snake, &mut StdRng::seed_from_u64(world_seed)),
        Start::Reset => reset_world(Robot::Snake, &mut StdRng::seed_from_u64(world_seed)),
    };
    let mut world = new_world();
    if !upright(&world.parts()) {
        return None;
    }
    // Each clip swings the tail to a side; a painted clip towards the named side or away from
    // it (then its frames are written the other way round), a reset unit's towards it and then
    // away.
    let clips: Vec<(Side, [Policy; 2])> = match start {
        Start::Painted => {
            let to = if rng.random_bool(0.5) {
                side
            } else {
                side.other()
            };
            // One colour, the joints settling straight with the tail on the side it leaves.
            let paint = Color::ALL[rng.random_range(0..Color::ALL.len())].rgb();
            let from = targets(to.other(), rng.random_range(BEND), &[0.0; JOINTS]);
            for _ in 0..ORDER_PAINT_STEPS {
                let speeds = steer(&world, &from, 1.0);
                world.step(&speeds, &color_step(&world, paint, 1.0));
            }
            vec![(to, [Policy::Forward, Policy::Reversed])]
        }
        Start::Reset => vec![
            (side, [Policy::Forward, Policy::Reversed]),
            (
                side.other(),
                [Policy::Distractor, Policy::DistractorReversed],
            ),
        ],
    };
    let first = world.parts();
    // Every clip starts clear of the side it swings to (a reset unit's goal clip: of the named
    // side); checked here too, as most draws fail it, before any clip is played.
    let leaves = clips[0].0.other();
    if !upright(&first)
        || Goal::Swing(leaves).reward(&first) <= 1.0 - STARTS_BELOW
        || off_centre(leaves, &first) < CLEAR_OF_CENTRE
    {
        return None;
    }
    let held = joint_angles(&first);
    let mut out = Vec::with_capacity(clips.len());
    let mut ends = Vec::with_capacity(clips.len());
    for (k, &(to, policies)) in clips.iter().enumerate() {
        let mut w = if k == 0 {
            std::mem::replace(&mut world, new_world())
        } else {
            new_world()
        };
        let script = Script {
            color: None,
            shape: Some(targets(to, rng.random_range(BEND), &held)),
            gain: rng.random_range(0.8..1.5f32),
            noise: rng.random_range(0.0..0.1f32),
            wander: false,
        };
        let mut frames = play(&mut w, &script, &mut rng, renderer);
        let last = w.parts();
        if !upright(&last) {
            return None;
        }
        let (mut end, mut begin) = (last, first);
        if k == 0 && to != side {
            // Played away from the named side: the episode that ends there is the reversal.
            frames.reverse();
            (end, begin) = (begin, end);
        }
        if k == 0 {
            let fits = goal.reward(&end) >= SUCCESS_THRESHOLD
                && goal.reward(&begin) < STARTS_BELOW
                && off_centre(side, &end) >= CLEAR_OF_CENTRE
                && off_centre(side, &begin) <= -CLEAR_OF_CENTRE;
            if !fits {
                return None;
            }
        } else if goal.reward(&end) >= FAILURE_BELOW {
            return None;
        }
        out.push(Clip {
            frames,
            policies,
            rewards: [goal.reward(&end), goal.reward(&begin)],
        });
        ends.push(end);
    }
    let unit = OrderUnit {
        instruction,
        goal,
        clips: out,
    };
    Some((unit, ends))
}

/// Joint speeds that drive `world`'s joints towards `target` (full speed at `gain` 1), as
/// [`play`] drives a shape's.
fn steer(world: &World, target: &[f32; JOINTS], gain: f32) -> [f32; JOINTS] {
    let angles = world.joint_angles();
    std::array::from_fn(|j| (gain * 1.5 * wrap_angle(target[j] - angles[j])).clamp(-1.0, 1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Units 0..12 of seed 6 starting as `start`, each with the states its clips end in.
    fn units(start: Start) -> Vec<(OrderUnit, Vec<[Part; PARTS]>)> {
        let mut r = Renderer::default();
        (0..12)
            .map(|u| {
                (0u64..)
                    .find_map(|a| attempt(6, u, a, start, &mut r))
                    .unwrap()
            })
            .collect()
    }

    /// Mean x of the pixels `parts` cover when drawn alone, in the frame's own pixels.
    fn mean_x(r: &mut Renderer, parts: &[Part]) -> f32 {
        let frame = r.render(parts);
        let xs: Vec<f32> = frame
            .chunks(3)
            .enumerate()
            .filter(|(_, px)| *px != [255, 255, 255])
            .map(|(i, _)| (i % r.size() as usize) as f32)
            .collect();
        assert!(!xs.is_empty(), "the parts are in the frame");
        xs.iter().sum::<f32>() / xs.len() as f32
    }

    #[test]
    fn swing_units_succeed_forward_and_fail_reversed() {
        // How much a clip's frames change between frames `a` and `b`.
        let change = |frames: &[Vec<u8>], a: usize, b: usize| -> u64 {
            frames[a]
                .iter()
                .zip(&frames[b])
                .map(|(x, y)| u64::from(x.abs_diff(*y)))
                .sum()
        };
        for start in [Start::Painted, Start::Reset] {
            let mut sides = std::collections::HashSet::new();
            let mut swings_early = std::collections::HashSet::new();
            for (i, (u, _)) in units(start).iter().enumerate() {
                let Goal::Swing(side) = u.goal else {
                    panic!("{:?}", u.goal)
                };
                sides.insert(side);
                let own = &u.clips[0];
                assert_eq!(own.policies, [Policy::Forward, Policy::Reversed]);
                assert_eq!(own.frames.len(), super::super::FRAMES);
                let [forward, reversed] = own.rewards;
                assert!(forward >= SUCCESS_THRESHOLD, "{start:?} {i}: {forward}");
                assert!(reversed < STARTS_BELOW, "{start:?} {i}: {reversed}");
                assert_ne!(own.frames[0], own.frames[29]);
                swings_early.insert(change(&own.frames, 0, 6) > change(&own.frames, 23, 29));
                match start {
                    Start::Painted => assert_eq!(u.clips.len(), 1),
                    Start::Reset => {
                        let d = &u.clips[1];
                        assert_eq!(d.policies, [Policy::Distractor, Policy::DistractorReversed]);
                        // The same start, swung the other way: a failure both ways.
                        assert_eq!(d.frames[0], own.frames[0]);
                        assert!(
                            d.rewards[0] < FAILURE_BELOW,
                            "{start:?} {i}: {:?}",
                            d.rewards
                        );
                        assert_eq!(d.rewards[1], reversed);
                    }
                }
            }
            assert_eq!(sides.len(), 2, "{start:?}: both sides are named");
            // A painted success swings early (the clip as played) or late (played away from the
            // named side and reversed), so when the frames change does not tell success; a reset
            // unit's own clip leaves the reset.
            let early = match start {
                Start::Painted => vec![false, true],
                Start::Reset => vec![true],
            };
            let mut seen: Vec<bool> = swings_early.into_iter().collect();
            seen.sort();
            assert_eq!(seen, early, "{start:?}");
        }
        let mut r = Renderer::default();
        assert_eq!(
            swing_unit(6, 3, Start::Reset, &mut r).clips[1].frames,
            swing_unit(6, 3, Start::Reset, &mut r).clips[1].frames
        );
    }

    #[test]
    fn the_instruction_names_the_side_the_forward_clip_ends_on() {
        for start in [Start::Painted, Start::Reset] {
            for (u, ends) in units(start) {
                let Goal::Swing(side) = u.goal else {
                    panic!("{:?}", u.goal)
                };
                let (named, other) = match side {
                    Side::Left => ("left", "right"),
                    Side::Right => ("right", "left"),
                };
                assert!(
                    u.instruction.ends_with(&format!("to the {named}")),
                    "{}",
                    u.instruction
                );
                assert!(!u.instruction.contains(other), "{}", u.instruction);
                // The forward clip ends with the tail on that side; a distractor on the other.
                assert!(off_centre(side, &ends[0]) > 0.0);
                assert_eq!(u.clips[0].rewards[0], reward(side, &ends[0]));
                for end in &ends[1..] {
                    assert!(reward(side.other(), end) > 0.5);
                }
            }
        }
    }

    #[test]
    fn left_is_left_in_the_rendered_frame() {
        let mut r = Renderer::default();
        for start in [Start::Painted, Start::Reset] {
            for (u, ends) in units(start) {
                let Goal::Swing(side) = u.goal else {
                    panic!("{:?}", u.goal)
                };
                for (clip, end, to) in [(&u.clips[0], &ends[0], side)]
                    .into_iter()
                    .chain(u.clips.get(1).map(|c| (c, &ends[1], side.other())))
                {
                    // The clip's last frame is these parts drawn.
                    assert_eq!(clip.frames[29], r.render(end));
                    let tail = mean_x(&mut r, &end[TAIL..]);
                    let body = mean_x(&mut r, &end[..TAIL]);
                    match to {
                        Side::Left => {
                            assert!(tail < body, "{start:?} {}: {tail} {body}", u.instruction)
                        }
                        Side::Right => {
                            assert!(tail > body, "{start:?} {}: {tail} {body}", u.instruction)
                        }
                    }
                    // And the head is at the top of the frame, the tail at the bottom.
                    let top = |p: &Part| -p.y;
                    assert!(top(&end[0]) < top(&end[TAIL]));
                }
            }
        }
        // An upright straight snake with its tail turned to the frame's left (world -x).
        let mut parts = World::new(Robot::Snake, &mut StdRng::seed_from_u64(0)).parts();
        for (i, p) in parts.iter_mut().enumerate() {
            (p.x, p.y, p.angle) = (0.0, 2.0 - i as f32, -FRAC_PI_2);
        }
        parts[TAIL].angle = std::f32::consts::PI;
        parts[TAIL].x = -0.5;
        parts[TAIL].y = -1.5;
        assert!((reward(Side::Left, &parts) - 1.0).abs() < 1e-6);
        assert!(reward(Side::Right, &parts) < 1e-6);
        assert!(mean_x(&mut r, &parts[TAIL..]) < mean_x(&mut r, &parts[..TAIL]));
        // Hanging straight down, it is level: 0.5 either way.
        parts[TAIL].angle = -FRAC_PI_2;
        assert!((reward(Side::Left, &parts) - 0.5).abs() < 1e-6);
    }
}
