//! The RL environment around a robot world: observations, actions, episodes and reward timing.
//!
//! Observation (43 values): for each of the five parts x, y, R, G, B, angle, cos, sin, scaled to
//! about unit range (positions by the arena's half-size, colours to [-1, 1], angle by pi), then
//! three flags saying whether the reward is computed at step t-1, t and t+1. The reward comes
//! every `n_eval` steps (on steps n_eval - 1, 2 n_eval - 1, ... of a 30-step episode) and is 0
//! otherwise, so the flags let the policy know when it is being looked at.
//!
//! Action (19 values): four joint speeds, then an RGB change for each of the five parts. The
//! study reports 16 action values: its Octopus has four arm speeds and four arm colours (4 + 12),
//! while five Snake segments need 4 + 15 = 19. Both robots take 19 here; the Octopus ignores the
//! hull's three (its hull is always red). Every value is clipped to [-1, 1] and scaled by
//! `MAX_JOINT_SPEED` or
//! `MAX_COLOR_DELTA` (so colour changes are clipped to
//! [-10, 10] per step), and colours stay in [0, 255].

use rand::{SeedableRng, rngs::StdRng};

use super::render::Renderer;
use super::world::{ARENA, JOINTS, PARTS, Robot, World};

/// Values in one observation.
pub const OBS_DIM: usize = PARTS * 8 + 3;
/// Values in one action.
pub const ACTION_DIM: usize = JOINTS + PARTS * 3;
/// Steps in one episode.
pub const EPISODE_STEPS: usize = 30;

/// Whether the reward is computed at step `t` (0-based) of an episode, for `n_eval`.
fn is_reward_step(t: isize, n_eval: usize) -> bool {
    t >= 0 && (t as usize) < EPISODE_STEPS && ((t as usize) + 1).is_multiple_of(n_eval.max(1))
}

/// The observation of `world` before step `t`.
fn observe(world: &World, t: usize, n_eval: usize) -> [f32; OBS_DIM] {
    let mut obs = [0.0f32; OBS_DIM];
    for (i, p) in world.parts().iter().enumerate() {
        let o = &mut obs[i * 8..i * 8 + 8];
        let (s, c) = p.angle.sin_cos();
        o[0] = p.x / ARENA;
        o[1] = p.y / ARENA;
        o[2] = p.color[0] / 127.5 - 1.0;
        o[3] = p.color[1] / 127.5 - 1.0;
        o[4] = p.color[2] / 127.5 - 1.0;
        o[5] = super::world::wrap_angle(p.angle) / std::f32::consts::PI;
        o[6] = c;
        o[7] = s;
    }
    let t = t as isize;
    for (k, dt) in [-1isize, 0, 1].into_iter().enumerate() {
        obs[PARTS * 8 + k] = if is_reward_step(t + dt, n_eval) {
            1.0
        } else {
            0.0
        };
    }
    obs
}

/// Splits an action into joint speeds and colour changes (both still unclipped).
pub fn split_action(action: &[f32]) -> ([f32; JOINTS], [[f32; 3]; PARTS]) {
    assert_eq!(
        action.len(),
        ACTION_DIM,
        "an action has {ACTION_DIM} values"
    );
    let speeds = std::array::from_fn(|j| action[j]);
    let deltas = std::array::from_fn(|i| std::array::from_fn(|c| action[JOINTS + i * 3 + c]));
    (speeds, deltas)
}

/// What one environment step produced.
#[derive(Debug, Clone)]
pub struct Step {
    /// The next observation (of the new episode if this one ended).
    pub obs: [f32; OBS_DIM],
    /// The frame to score, when this step is a reward step.
    pub frame: Option<Vec<u8>>,
    /// Whether the episode ended with this step.
    pub done: bool,
    /// The frame after this step (before any reset), when the environment records every frame
    /// ([`SnakeEnv::record_frames`]): what a trajectory head scores.
    pub recorded: Option<Vec<u8>>,
}

/// A reset of `robot` drawn from `rng`: the random pose and random colours per part that every
/// episode starts from (before any start colour is painted).
pub fn reset_world(robot: Robot, rng: &mut StdRng) -> World {
    World::new(robot, rng)
}

/// One robot, its episode clock and its camera.
pub struct SnakeEnv {
    robot: Robot,
    n_eval: usize,
    rng: StdRng,
    world: World,
    t: usize,
    renderer: Renderer,
    record: bool,
    start_color: Option<[f32; 3]>,
}

impl SnakeEnv {
    /// An environment whose resets are drawn from `seed`.
    pub fn new(robot: Robot, n_eval: usize, seed: u64) -> Self {
        let mut rng = StdRng::seed_from_u64(seed);
        let world = reset_world(robot, &mut rng);
        Self {
            robot,
            n_eval: n_eval.max(1),
            rng,
            world,
            t: 0,
            renderer: Renderer::default(),
            record: false,
            start_color: None,
        }
    }

    /// The current observation.
    pub fn obs(&self) -> [f32; OBS_DIM] {
        observe(&self.world, self.t, self.n_eval)
    }

    /// The world as it is now.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The world, to act on it directly (an evaluation's last step, without the episode's reset).
    pub fn world_mut(&mut self) -> &mut World {
        &mut self.world
    }

    /// Renders the current frame.
    pub fn render(&mut self) -> Vec<u8> {
        self.renderer.render(&self.world.parts())
    }

    /// Paints the robot `rgb` now and at every reset (`None`: the reset's random colours from the
    /// next reset on).
    pub fn set_start_color(&mut self, rgb: Option<[f32; 3]>) {
        self.start_color = rgb;
        if let Some(rgb) = rgb {
            self.world.paint(rgb);
        }
    }

    /// Whether every step's frame comes back in [`Step::recorded`] (for trajectory heads).
    pub fn record_frames(&mut self, on: bool) {
        self.record = on;
    }

    /// Applies `action`; returns the frame when this step is scored, and resets after the last step.
    pub fn step(&mut self, action: &[f32]) -> Step {
        let (speeds, deltas) = split_action(action);
        self.world.step(&speeds, &deltas);
        let scored = is_reward_step(self.t as isize, self.n_eval);
        let recorded = (self.record || scored).then(|| self.render());
        let frame = if scored { recorded.clone() } else { None };
        let recorded = if self.record { recorded } else { None };
        self.t += 1;
        let done = self.t >= EPISODE_STEPS;
        if done {
            self.world = reset_world(self.robot, &mut self.rng);
            if let Some(rgb) = self.start_color {
                self.world.paint(rgb);
            }
            self.t = 0;
        }
        Step {
            obs: self.obs(),
            frame,
            done,
            recorded,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reward_steps_follow_n_eval() {
        let steps = |n| {
            (0..EPISODE_STEPS as isize)
                .filter(|&t| is_reward_step(t, n))
                .collect::<Vec<_>>()
        };
        assert_eq!(steps(5), vec![4, 9, 14, 19, 24, 29]);
        assert_eq!(steps(30), vec![29]);
        assert_eq!(steps(1).len(), 30);
        assert_eq!(steps(10), vec![9, 19, 29]);
        assert_eq!(steps(20), vec![19]);
        assert!(!is_reward_step(-1, 5) && !is_reward_step(30, 1));
    }

    #[test]
    fn observation_layout_and_flags() {
        let world = World::seeded(Robot::Snake, 5);
        let obs = observe(&world, 3, 5);
        assert_eq!(obs.len(), 43);
        let p = world.parts();
        for i in 0..PARTS {
            assert!((obs[i * 8] - p[i].x / ARENA).abs() < 1e-6);
            assert!((obs[i * 8 + 2] - (p[i].color[0] / 127.5 - 1.0)).abs() < 1e-6);
            assert!((obs[i * 8 + 6] - p[i].angle.cos()).abs() < 1e-6);
            assert!((obs[i * 8 + 7] - p[i].angle.sin()).abs() < 1e-6);
        }
        assert!(obs.iter().all(|v| v.abs() <= 1.0 + 1e-6));
        // Before step 3: reward at 2? no; at 3? no; at 4? yes.
        assert_eq!(&obs[40..], &[0.0, 0.0, 1.0]);
        assert_eq!(&observe(&world, 4, 5)[40..], &[0.0, 1.0, 0.0]);
        assert_eq!(&observe(&world, 5, 5)[40..], &[1.0, 0.0, 0.0]);
    }

    #[test]
    fn actions_split_in_order() {
        let a: Vec<f32> = (0..19).map(|i| i as f32).collect();
        let (speeds, deltas) = split_action(&a);
        assert_eq!(speeds, [0.0, 1.0, 2.0, 3.0]);
        assert_eq!(deltas[0], [4.0, 5.0, 6.0]);
        assert_eq!(deltas[4], [16.0, 17.0, 18.0]);
    }

    #[test]
    fn episodes_last_30_steps_with_sparse_frames() {
        let mut env = SnakeEnv::new(Robot::Octopus, 5, 9);
        let mut frames = 0;
        for t in 0..EPISODE_STEPS {
            let s = env.step(&[0.3; ACTION_DIM]);
            frames += s.frame.is_some() as usize;
            assert_eq!(s.done, t == EPISODE_STEPS - 1);
        }
        assert_eq!(frames, 6);
    }
}
