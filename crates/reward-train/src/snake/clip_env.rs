//! The Snake as a vector environment whose reward comes from a [`Scorer`].
//!
//! Every step, the frames of all environments that are due (every `n_eval` steps) are scored
//! together, in ONE `Similarity` call when the scorer is the reward server, so the server batches
//! them. The Snake has no reward of its own (neither has the study's), so the reward is the
//! scorer's alone, scaled by `clip_weight`; environments that do have one combine the two in the
//! Python client's gym wrappers (`R = a r_env + b R_clip`).
//!
//! With a learned reward ([`ClipVecEnv::with_learned`]) the reward is `alpha r_env + beta
//! r_learned`: `r_env` is the scorer's reward above (the only per-step reward the Snake trainer
//! has; `alpha = clip_weight`, and with `alpha = 0` no `Similarity` call is made) and `r_learned`
//! a trajectory head's score of the episode so far ([`super::learned`]), both on the head's clock.

use super::env::{ACTION_DIM, OBS_DIM, SnakeEnv};
use super::learned::{LearnedReward, TrajectoryStats};
use super::ppo::{PpoError, VecEnv, VecStep};
use super::scorer::{CallStats, Scorer};
use super::world::Robot;

/// Eight (by default) Snakes or Octopuses scored together.
pub struct ClipVecEnv {
    envs: Vec<SnakeEnv>,
    scorer: Scorer,
    clip_weight: f32,
    best: Option<(f32, Vec<u8>)>,
    learned: Option<LearnedReward>,
    log: Vec<RewardTerms>,
    steps: usize,
    last_trajectory: Option<Vec<Vec<u8>>>,
}

/// The two terms of one reward given with a learned reward (`rewards.jsonl`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RewardTerms {
    /// Vector steps taken when it was given (1 for the first step).
    pub step: usize,
    /// The environment.
    pub env: usize,
    /// `r_env`, unweighted (0 when `alpha` is 0: not computed).
    pub r_env: f32,
    /// `r_learned`: the head's served score, unweighted.
    pub r_learned: f32,
    /// What the learner got: `alpha r_env + beta r_learned`.
    pub reward: f32,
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
            learned: None,
            log: Vec::new(),
            steps: 0,
            last_trajectory: None,
        }
    }

    /// Starts every episode with the robot painted `rgb` (before [`Self::with_learned`], whose
    /// first frames show it).
    pub fn with_start_color(mut self, rgb: Option<[f32; 3]>) -> Self {
        for e in &mut self.envs {
            e.set_start_color(rgb);
        }
        self
    }

    /// Adds a learned reward: every frame is recorded and episodes are scored by its head.
    pub fn with_learned(mut self, mut learned: LearnedReward) -> Self {
        let first = self
            .envs
            .iter_mut()
            .map(|e| {
                e.record_frames(true);
                e.render()
            })
            .collect();
        learned.start(first);
        self.learned = Some(learned);
        self
    }

    /// Every reward given with a learned reward, in order (empty without one).
    pub fn reward_log(&self) -> &[RewardTerms] {
        &self.log
    }

    /// The last trajectory of environment 0 the head scored (its reset frame first).
    pub fn last_trajectory(&self) -> Option<&[Vec<u8>]> {
        self.last_trajectory.as_deref()
    }

    /// What has been sent to `ScoreTrajectory` so far (nothing without a learned reward).
    pub fn trajectory_stats(&self) -> TrajectoryStats {
        self.learned
            .as_ref()
            .map(LearnedReward::stats)
            .unwrap_or_default()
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
        self.steps += 1;
        let mut due = Vec::new();
        let mut frames = Vec::new();
        let mut recorded = Vec::new();
        // With a learned reward and alpha 0, r_env is not computed at all.
        let skip_env = self.learned.is_some() && self.clip_weight == 0.0;
        for (i, (env, action)) in self
            .envs
            .iter_mut()
            .zip(actions.chunks(ACTION_DIM))
            .enumerate()
        {
            let step = env.step(action);
            out.dones[i] = step.done;
            if let Some(frame) = step.frame.filter(|_| !skip_env) {
                due.push(i);
                frames.push(frame);
            }
            recorded.extend(step.recorded);
        }
        let mut r_env = vec![0.0f32; n];
        if !frames.is_empty() {
            let scores = self.scorer.score(frames.clone())?;
            for ((&i, r), (s, frame)) in due
                .iter()
                .zip(&scores.rewards)
                .zip(scores.similarities.iter().zip(frames))
            {
                r_env[i] = *r;
                out.rewards[i] = self.clip_weight * r;
                if self.best.as_ref().is_none_or(|(b, _)| s > b) {
                    self.best = Some((*s, frame));
                }
            }
        }
        if let Some(learned) = &mut self.learned {
            let (scored, first) = learned.record(recorded)?;
            if first.is_some() {
                self.last_trajectory = first;
            }
            for (i, r_learned) in scored {
                out.rewards[i] = self.clip_weight * r_env[i] + learned.weight() * r_learned;
                self.log.push(RewardTerms {
                    step: self.steps,
                    env: i,
                    r_env: r_env[i],
                    r_learned,
                    reward: out.rewards[i],
                });
            }
            for (i, env) in self.envs.iter_mut().enumerate() {
                if out.dones[i] {
                    learned.restart(i, env.render());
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
