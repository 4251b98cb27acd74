//! The learned reward inside PPO: a Snake's episodes scored by a trajectory reward head.
//!
//! A trajectory head (`reward-head`, served by `ScoreTrajectory`) judges a whole episode, so it
//! can reward what no single frame shows, such as the ORDER of events ("turn the snake green":
//! the colour must change TO green). The trainer therefore keeps every frame of every running
//! episode (the reset frame, then the frame after each step) and sends them, with the goal as the
//! trajectory's instruction, when a reward is due:
//!
//! - at the episode's last step (always), where the head sees the whole episode;
//! - with `every = K`, also at steps K, 2K, ... on the frames so far (K divides the 30 steps, so
//!   the last of them is the whole episode). Each scored prefix is a reward at the step it was
//!   scored: an episode's learned return is the SUM of its served scores, and with K unset it is
//!   the one score of the whole episode.
//!
//! Rewards are the head's `rewards` (the training data's scale, about 0 to 1), not its z-scored
//! output. All due trajectories go to the server in ONE call, so it batches their frames (split
//! only where the server's image limit or [`MAX_REQUEST_BYTES`] would refuse it).

use reward_server::client::{Client, ConnectArgs};
use reward_server::proto::{InfoRequest, ScoreTrajectoryRequest, Trajectory};

use super::env::EPISODE_STEPS;
use super::ppo::PpoError;
use super::scorer::raw_images;
use crate::rpc::{self, RpcError};

/// Most raw frame bytes in one `ScoreTrajectory` call (under tonic's default 4 MiB limit).
pub const MAX_REQUEST_BYTES: usize = 3 << 20;

/// Counters of what was sent to `ScoreTrajectory`.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrajectoryStats {
    /// `ScoreTrajectory` calls made.
    pub calls: u64,
    /// Trajectories scored in them.
    pub trajectories: u64,
    /// Frames sent in them (the server samples the head's own number of each).
    pub frames: u64,
}

/// A connection to the server, the head that scores and the instruction it is given.
pub struct HeadScorer {
    client: Client,
    runtime: tokio::runtime::Runtime,
    head: String,
    instruction: String,
    stats: TrajectoryStats,
    /// Frames the head samples from each trajectory (0: all).
    num_frames: usize,
    /// Most images the server takes in one request.
    max_images: usize,
}

impl HeadScorer {
    /// Connects now and checks that the server serves `head`, so a wrong name fails at start-up.
    pub fn connect(connect: &ConnectArgs, head: &str, instruction: &str) -> Result<Self, PpoError> {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| PpoError::Env(format!("cannot start the async runtime: {e}")))?;
        let mut client = runtime
            .block_on(rpc::connect(connect))
            .map_err(RpcError::from)?;
        let info = runtime
            .block_on(client.info(InfoRequest {}))
            .map_err(|s| RpcError::status("Info", s))?
            .into_inner();
        let num_frames = info
            .heads
            .iter()
            .find(|h| h.name == head)
            .map(|h| h.num_frames);
        let served: Vec<String> = info.heads.into_iter().map(|h| h.name).collect();
        let Some(num_frames) = num_frames else {
            return Err(PpoError::Env(format!(
                "the reward server serves no head named {head:?} (it serves: {}); start it with \
                 --model-heads or --head {head}=PATH",
                if served.is_empty() {
                    "none".to_string()
                } else {
                    served.join(", ")
                }
            )));
        };
        Ok(Self {
            client,
            runtime,
            head: head.into(),
            instruction: instruction.into(),
            stats: TrajectoryStats::default(),
            num_frames: num_frames as usize,
            max_images: (info.max_images_per_request as usize).max(1),
        })
    }

    /// What has been sent so far.
    pub fn stats(&self) -> TrajectoryStats {
        self.stats
    }

    /// The head's rewards (training data's scale) of `trajectories` (64 x 64 RGB frames in time
    /// order), in request order, with the head's own number of sampled frames: in one
    /// `ScoreTrajectory` call, or as few as the server's limits allow.
    pub fn score(&mut self, trajectories: Vec<Vec<Vec<u8>>>) -> Result<Vec<f32>, PpoError> {
        let mut rewards = Vec::with_capacity(trajectories.len());
        let mut call: Vec<Vec<Vec<u8>>> = Vec::new();
        let (mut images, mut bytes) = (0, 0);
        for t in trajectories {
            let sampled = if self.num_frames == 0 {
                t.len()
            } else {
                self.num_frames
            };
            let size: usize = t.iter().map(Vec::len).sum();
            if !call.is_empty()
                && (images + sampled > self.max_images || bytes + size > MAX_REQUEST_BYTES)
            {
                rewards.extend(self.call(std::mem::take(&mut call))?);
                (images, bytes) = (0, 0);
            }
            images += sampled;
            bytes += size;
            call.push(t);
        }
        if !call.is_empty() {
            rewards.extend(self.call(call)?);
        }
        Ok(rewards)
    }

    /// One `ScoreTrajectory` call.
    fn call(&mut self, trajectories: Vec<Vec<Vec<u8>>>) -> Result<Vec<f32>, PpoError> {
        self.stats.calls += 1;
        self.stats.trajectories += trajectories.len() as u64;
        self.stats.frames += trajectories.iter().map(|t| t.len() as u64).sum::<u64>();
        let request = ScoreTrajectoryRequest {
            trajectories: trajectories
                .into_iter()
                .map(|frames| Trajectory {
                    frames: raw_images(frames),
                    instruction: self.instruction.clone(),
                })
                .collect(),
            head: self.head.clone(),
            num_frames: None,
        };
        let response = self
            .runtime
            .block_on(self.client.score_trajectory(request))
            .map_err(|s| RpcError::status("ScoreTrajectory", s))?
            .into_inner();
        Ok(response.rewards)
    }
}

/// When the learned reward is computed: `every` steps (dividing the episode), or only at the end.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HeadClock {
    every: usize,
}

impl HeadClock {
    /// Every `every` steps (`0`: only at the episode's end); `every` must divide the 30 steps.
    pub fn new(every: usize) -> Result<Self, PpoError> {
        match every {
            0 => Ok(Self {
                every: EPISODE_STEPS,
            }),
            k if EPISODE_STEPS.is_multiple_of(k) => Ok(Self { every: k }),
            k => Err(PpoError::Env(format!(
                "--head-every {k} does not divide the episode's {EPISODE_STEPS} steps (use 0, 1, \
                 2, 3, 5, 6, 10, 15 or 30)"
            ))),
        }
    }

    /// Steps between learned rewards: the environment's `n_eval`, so the observation's flags
    /// mark the steps the head scores.
    pub fn every(self) -> usize {
        self.every
    }

    /// Whether a trajectory of `frames` frames (the reset frame and one per step) is due.
    pub fn due(self, frames: usize) -> bool {
        frames > 1 && (frames - 1).is_multiple_of(self.every)
    }
}

/// 64 x 64 RGB frames of one episode, in time order.
pub type Frames = Vec<Vec<u8>>;

/// What one step's scoring gave: `(env, served score)` of each due environment, and env 0's
/// trajectory when it was scored.
pub(crate) type Scored = (Vec<(usize, f32)>, Option<Frames>);

/// The learned term of the reward: the head, its weight and clock, and the running episodes.
pub struct LearnedReward {
    scorer: HeadScorer,
    weight: f32,
    clock: HeadClock,
    episodes: Vec<Vec<Vec<u8>>>,
}

impl LearnedReward {
    /// `scorer`'s rewards times `weight`, on `clock`.
    pub fn new(scorer: HeadScorer, weight: f32, clock: HeadClock) -> Self {
        Self {
            scorer,
            weight,
            clock,
            episodes: Vec::new(),
        }
    }

    /// The weight (beta).
    pub fn weight(&self) -> f32 {
        self.weight
    }

    /// The clock.
    pub fn clock(&self) -> HeadClock {
        self.clock
    }

    /// What has been sent so far.
    pub fn stats(&self) -> TrajectoryStats {
        self.scorer.stats()
    }

    /// Starts the episodes of `first` (each environment's reset frame).
    pub(crate) fn start(&mut self, first: Vec<Vec<u8>>) {
        self.episodes = first.into_iter().map(|f| vec![f]).collect();
    }

    /// Adds each environment's frame after a step; returns the due environments' served scores
    /// (unweighted), `(env, reward)`, and the trajectory of env 0 when it was scored.
    pub(crate) fn record(&mut self, frames: Vec<Vec<u8>>) -> Result<Scored, PpoError> {
        let mut due = Vec::new();
        let mut batch = Vec::new();
        for (i, (episode, frame)) in self.episodes.iter_mut().zip(frames).enumerate() {
            episode.push(frame);
            if self.clock.due(episode.len()) {
                due.push(i);
                batch.push(episode.clone());
            }
        }
        let first = (due.first() == Some(&0)).then(|| batch[0].clone());
        let scores = self.scorer.score(batch)?;
        if scores.len() != due.len() {
            return Err(PpoError::Env(format!(
                "ScoreTrajectory answered {} rewards for {} trajectories",
                scores.len(),
                due.len()
            )));
        }
        Ok((due.into_iter().zip(scores).collect(), first))
    }

    /// Starts environment `i`'s next episode at `first`, its reset frame.
    pub(crate) fn restart(&mut self, i: usize, first: Vec<u8>) {
        self.episodes[i] = vec![first];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_clock_scores_the_end_and_every_kth_step() {
        let end = HeadClock::new(0).unwrap();
        assert_eq!(end.every(), 30);
        let due = |c: HeadClock| (1..=31).filter(|&n| c.due(n)).collect::<Vec<_>>();
        assert_eq!(due(end), vec![31], "the reset frame and 30 step frames");
        assert_eq!(due(HeadClock::new(10).unwrap()), vec![11, 21, 31]);
        assert_eq!(due(HeadClock::new(1).unwrap()).len(), 30);
        let refused = HeadClock::new(7).unwrap_err().to_string();
        assert!(refused.contains("--head-every 7"), "{refused}");
    }
}
