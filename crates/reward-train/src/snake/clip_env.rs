//! The Snake as a vector environment whose reward comes from a [`Scorer`].
//!
//! Every step, the frames of all environments that are due (every `n_eval` steps) are scored
//! together, in ONE `Similarity` call when the scorer is the reward server, so the server batches
//! them. The Snake has no reward of its own (neither has the study's), so the reward is the
//! scorer's alone, scaled by `clip_weight`; environments that do have one combine the two in the
//! Python client's gym wrappers (`R = a r_env + b R_clip`).

use super::env::{ACTION_DIM, OBS_DIM, SnakeEnv};
use super::ppo::{PpoError, VecEnv, VecStep};
use super::scorer::{CallStats, Scorer};
use super::world::Robot;

/// Eight (by default) Snakes or Octopuses scored together.
pub struct ClipVecEnv {
    envs: Vec<SnakeEnv>,
    scorer: Scorer,
    clip_weight: f32,
    best: Option<(f32, Vec<u8>)>,
}

impl ClipVecEnv {
    /// `n` environments of `robot`, seeded from `seed`, scored by `scorer` with weight
    /// `clip_weight`.
    pub fn new(
        robot: Robot,
        n: usize,
        n_eval: usize,
        seed: u64,
        scorer: Scorer,
        clip_weight: f32,
    ) -> Self {
        let envs = (0..n)
            .map(|i| {
                SnakeEnv::new(
                    robot,
                    n_eval,
                    seed.wrapping_mul(1000).wrapping_add(i as u64),
                )
            })
            .collect();
        Self {
            envs,
            scorer,
            clip_weight,
            best: None,
        }
    }

    /// What has been sent to the server so far.
    pub fn stats(&self) -> CallStats {
        self.scorer.stats()
    }

    /// The highest-scoring frame seen so far and its score.
    pub fn best(&self) -> Option<&(f32, Vec<u8>)> {
        self.best.as_ref()
    }

    /// The current frame of environment `i`.
    pub fn render(&mut self, i: usize) -> Vec<u8> {
        self.envs[i].render()
    }
}

impl VecEnv for ClipVecEnv {
    fn num_envs(&self) -> usize {
        self.envs.len()
    }
    fn obs_dim(&self) -> usize {
        OBS_DIM
    }
    fn action_dim(&self) -> usize {
        ACTION_DIM
    }
    fn observations(&self) -> Vec<f32> {
        self.envs.iter().flat_map(|e| e.obs()).collect()
    }
    fn step(&mut self, actions: &[f32]) -> Result<VecStep, PpoError> {
        let n = self.envs.len();
        let mut out = VecStep {
            rewards: vec![0.0; n],
            dones: vec![false; n],
            truncated_obs: vec![None; n],
        };
        let mut due = Vec::new();
        let mut frames = Vec::new();
        for (i, (env, action)) in self
            .envs
            .iter_mut()
            .zip(actions.chunks(ACTION_DIM))
            .enumerate()
        {
            let step = env.step(action);
            out.dones[i] = step.done;
            if let Some(frame) = step.frame {
                due.push(i);
                frames.push(frame);
            }
        }
        if !frames.is_empty() {
            let scores = self.scorer.score(frames.clone())?;
            for ((&i, r), (s, frame)) in due
                .iter()
                .zip(&scores.rewards)
                .zip(scores.similarities.iter().zip(frames))
            {
                out.rewards[i] = self.clip_weight * r;
                if self.best.as_ref().is_none_or(|(b, _)| s > b) {
                    self.best = Some((*s, frame));
                }
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::snake::scorer::RewardSource;

    #[test]
    fn due_frames_are_scored_and_weighted() {
        let references = vec![vec![255u8; 64 * 64 * 3]];
        let scorer = Scorer::new(RewardSource::Pixel { references }).unwrap();
        let mut env = ClipVecEnv::new(Robot::Snake, 2, 1, 7, scorer, 2.0);
        let step = env.step(&[0.0; 2 * ACTION_DIM]).unwrap();
        // n_eval 1: every step is scored; a pixel reward is at most 0 and weighted by 2.
        assert!(
            step.rewards.iter().all(|r| *r < 0.0 && *r >= -2.0),
            "{step:?}"
        );
        assert!(env.best().is_some());
    }
}
