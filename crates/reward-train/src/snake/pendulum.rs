//! Pendulum, the classic control task with a known answer, for checking PPO itself.
//!
//! The dynamics are Gymnasium's `Pendulum-v1`: a unit rod swung up by a torque in [-2, 2],
//! cost `theta^2 + 0.1 thetadot^2 + 0.001 u^2`, 200 steps an episode (a time limit, not a terminal
//! state). A random policy scores about -1200 per episode; a good one better than -200.

use rand::{Rng, SeedableRng, rngs::StdRng};

use super::ppo::{PpoError, VecEnv, VecStep};
use super::world::wrap_angle;

/// Steps in one Pendulum episode.
pub const EPISODE_STEPS: usize = 200;
const MAX_SPEED: f32 = 8.0;
const MAX_TORQUE: f32 = 2.0;
const DT: f32 = 0.05;
const G: f32 = 10.0;

/// One pendulum.
#[derive(Debug, Clone)]
pub struct Pendulum {
    theta: f32,
    theta_dot: f32,
    t: usize,
}

impl Pendulum {
    /// A pendulum at a random angle and speed.
    pub fn reset(rng: &mut StdRng) -> Self {
        use std::f32::consts::PI;
        Self {
            theta: rng.random_range(-PI..PI),
            theta_dot: rng.random_range(-1.0..1.0),
            t: 0,
        }
    }

    /// `[cos theta, sin theta, theta_dot]`.
    pub fn obs(&self) -> [f32; 3] {
        [self.theta.cos(), self.theta.sin(), self.theta_dot]
    }

    /// Applies torque `u` (clipped to [-2, 2]); returns the reward and whether the time limit hit.
    pub fn step(&mut self, u: f32) -> (f32, bool) {
        let u = u.clamp(-MAX_TORQUE, MAX_TORQUE);
        let th = wrap_angle(self.theta);
        let cost = th * th + 0.1 * self.theta_dot * self.theta_dot + 0.001 * u * u;
        let new_dot = (self.theta_dot + (3.0 * G / 2.0 * self.theta.sin() + 3.0 * u) * DT)
            .clamp(-MAX_SPEED, MAX_SPEED);
        self.theta += new_dot * DT;
        self.theta_dot = new_dot;
        self.t += 1;
        (-cost, self.t >= EPISODE_STEPS)
    }
}

/// Several pendulums stepped together.
pub struct PendulumVec {
    envs: Vec<Pendulum>,
    rng: StdRng,
}

impl PendulumVec {
    /// `n` pendulums seeded from `seed`.
    pub fn new(n: usize, seed: u64) -> Self {
        let mut rng = StdRng::seed_from_u64(seed);
        Self {
            envs: (0..n).map(|_| Pendulum::reset(&mut rng)).collect(),
            rng,
        }
    }
}

impl VecEnv for PendulumVec {
    fn num_envs(&self) -> usize {
        self.envs.len()
    }
    fn obs_dim(&self) -> usize {
        3
    }
    fn action_dim(&self) -> usize {
        1
    }
    fn observations(&self) -> Vec<f32> {
        self.envs.iter().flat_map(|e| e.obs()).collect()
    }
    fn step(&mut self, actions: &[f32]) -> Result<VecStep, PpoError> {
        let mut out = VecStep::default();
        for (env, &u) in self.envs.iter_mut().zip(actions) {
            let (r, done) = env.step(u);
            out.rewards.push(r);
            out.dones.push(done);
            out.truncated_obs.push(done.then(|| env.obs().to_vec()));
            if done {
                *env = Pendulum::reset(&mut self.rng);
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dynamics_match_gymnasium() {
        // Hanging straight down at rest with no torque stays put; the cost is pi^2.
        let mut p = Pendulum {
            theta: std::f32::consts::PI,
            theta_dot: 0.0,
            t: 0,
        };
        let (r, done) = p.step(0.0);
        assert!((r + std::f32::consts::PI.powi(2)).abs() < 1e-4);
        assert!(!done && p.theta_dot.abs() < 1e-4);
        // Upright with full torque: thetadot += 3 u dt = 0.3.
        let mut p = Pendulum {
            theta: 0.0,
            theta_dot: 0.0,
            t: 0,
        };
        let (r, _) = p.step(5.0);
        assert!((p.theta_dot - 0.3).abs() < 1e-6 && (p.theta - 0.015).abs() < 1e-6);
        assert!(
            (r + 0.001 * 4.0).abs() < 1e-6,
            "torque clipped to 2 before the cost"
        );
    }

    #[test]
    fn a_random_policy_scores_about_minus_1200() {
        let mut rng = StdRng::seed_from_u64(0);
        let episodes = 20;
        let mut total = 0.0;
        for _ in 0..episodes {
            let mut p = Pendulum::reset(&mut rng);
            loop {
                let (r, done) = p.step(rng.random_range(-2.0..2.0));
                total += r;
                if done {
                    break;
                }
            }
        }
        let mean = total / episodes as f32;
        assert!(
            (-1600.0..-800.0).contains(&mean),
            "random policy mean return {mean}"
        );
    }
}
