//! Proximal Policy Optimisation, CleanRL-style: [`train`] reads top to bottom as CleanRL's
//! `ppo_continuous_action.py` does, one named step per function.
//!
//! 1. `Rollout`: a time-major buffer of `rollout_steps x num_envs` transitions.
//! 2. `collect`: step every environment `rollout_steps` times with actions sampled from the
//!    agent ([`agent`]); time-limit ends are bootstrapped with the value of the last observation.
//! 3. `gae`: generalised advantage estimation (gamma, lambda) over all environments at once.
//! 4. `update`: `epochs` passes of shuffled minibatches: per-minibatch advantage normalisation,
//!    then `ppo_loss` (the clipped surrogate objective, an MSE value loss weighted by `vf_coef`
//!    and an optional entropy bonus: the loss that trains, and the one the tests check), and a
//!    global gradient-norm clip before each Adam step. It reports CleanRL's diagnostics in
//!    [`UpdateStats`], among them the clip fraction and the explained variance of the value
//!    function.
//!
//! Autodiff and Adam come from candle. The variables are always visited in name order, so a
//! seeded run is repeatable bit for bit.

pub mod agent;

use candle_core::{Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::{SeedableRng, rngs::StdRng, seq::SliceRandom};
use thiserror::Error;

pub use agent::{Agent, HIDDEN};

/// Why training failed.
#[derive(Debug, Error)]
pub enum PpoError {
    /// A tensor operation failed.
    #[error("tensor error: {0}")]
    Tensor(#[from] candle_core::Error),
    /// The environment failed (e.g. a reference image could not be read).
    #[error("environment error: {0}")]
    Env(String),
    /// A call to the reward server failed.
    #[error(transparent)]
    Rpc(#[from] crate::rpc::RpcError),
}

/// PPO's settings. Defaults are the CLIP Snake study's.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct PpoConfig {
    /// Total environment steps (over all envs).
    pub total_steps: usize,
    /// Steps per env per rollout.
    pub rollout_steps: usize,
    /// Adam learning rate.
    pub lr: f64,
    /// Discount.
    pub gamma: f32,
    /// GAE lambda.
    pub gae_lambda: f32,
    /// Surrogate clip range.
    pub clip: f32,
    /// Passes over each rollout.
    pub epochs: usize,
    /// Minibatch size.
    pub minibatch: usize,
    /// Weight of the value loss.
    pub vf_coef: f32,
    /// Weight of the entropy bonus.
    pub ent_coef: f32,
    /// Global gradient-norm clip.
    pub max_grad_norm: f32,
    /// Normalise advantages per minibatch.
    pub norm_adv: bool,
    /// Hidden units of both MLPs.
    pub hidden: usize,
    /// Seed of init, sampling and shuffling.
    pub seed: u64,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            total_steps: 50_000,
            rollout_steps: 120,
            lr: 1e-3,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip: 0.2,
            epochs: 10,
            minibatch: 64,
            vf_coef: 0.5,
            ent_coef: 0.0,
            max_grad_norm: 0.5,
            norm_adv: true,
            hidden: HIDDEN,
            seed: 1,
        }
    }
}

/// One step of a vector environment.
#[derive(Debug, Clone, Default)]
pub struct VecStep {
    /// Reward of each env.
    pub rewards: Vec<f32>,
    /// Whether each env's episode ended (it has already reset).
    pub dones: Vec<bool>,
    /// For episodes cut by a time limit rather than a terminal state: the last observation
    /// before the reset, so its value can be bootstrapped (as Stable-Baselines3 does).
    pub truncated_obs: Vec<Option<Vec<f32>>>,
}

/// Several environments stepped together.
pub trait VecEnv {
    /// Number of environments.
    fn num_envs(&self) -> usize;
    /// Values per observation.
    fn obs_dim(&self) -> usize;
    /// Values per action.
    fn action_dim(&self) -> usize;
    /// Current observations, env-major (`num_envs * obs_dim`).
    fn observations(&self) -> Vec<f32>;
    /// Applies one action per env (`num_envs * action_dim`, raw policy samples).
    fn step(&mut self, actions: &[f32]) -> Result<VecStep, PpoError>;
}

/// What one PPO update saw and did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct UpdateStats {
    /// Environment steps so far.
    pub global_step: usize,
    /// Mean return of the episodes that ended in this rollout (NaN if none).
    pub mean_episode_return: f32,
    /// Episodes that ended in this rollout.
    pub episodes: usize,
    /// Last minibatch's policy loss.
    pub policy_loss: f32,
    /// Last minibatch's value loss.
    pub value_loss: f32,
    /// Mean approximate KL of the last epoch.
    pub approx_kl: f32,
    /// Share of samples whose probability ratio left [1 - clip, 1 + clip], over every
    /// minibatch of the update.
    pub clip_fraction: f32,
    /// How much of the variance of the returns the rollout's values explain, `1 - Var(R - V) /
    /// Var(R)` (1: perfect; 0: no better than a constant; NaN for constant returns).
    pub explained_variance: f32,
    /// Mean gradient norm before clipping.
    pub grad_norm: f32,
}

/// One finished episode.
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize)]
pub struct Episode {
    /// Environment steps when it ended.
    pub global_step: usize,
    /// Its undiscounted return.
    pub episode_return: f32,
}

/// One rollout, stored time-major: row `t` holds step `t` of every env, `[t * num_envs + env]`.
struct Rollout {
    num_envs: usize,
    obs: Vec<f32>,
    actions: Vec<f32>,
    log_probs: Vec<f32>,
    values: Vec<f32>,
    /// Rewards, with `gamma * V(last obs)` folded in where a time limit cut an episode.
    rewards: Vec<f32>,
    dones: Vec<bool>,
    /// GAE advantages, filled by [`gae`] after collection.
    advantages: Vec<f32>,
    /// Advantages plus values: the value function's targets.
    returns: Vec<f32>,
}

impl Rollout {
    /// An empty buffer for `steps x num_envs` transitions.
    fn new(steps: usize, num_envs: usize, obs_dim: usize, action_dim: usize) -> Self {
        let n = steps * num_envs;
        Self {
            num_envs,
            obs: Vec::with_capacity(n * obs_dim),
            actions: Vec::with_capacity(n * action_dim),
            log_probs: Vec::with_capacity(n),
            values: Vec::with_capacity(n),
            rewards: Vec::with_capacity(n),
            dones: Vec::with_capacity(n),
            advantages: Vec::new(),
            returns: Vec::new(),
        }
    }

    fn clear(&mut self) {
        self.obs.clear();
        self.actions.clear();
        self.log_probs.clear();
        self.values.clear();
        self.rewards.clear();
        self.dones.clear();
    }

    /// Transitions held.
    fn len(&self) -> usize {
        self.values.len()
    }
}

/// Where training stands between rollouts.
struct Progress {
    /// The envs' current observations.
    obs: Vec<f32>,
    /// Environment steps so far, over all envs.
    global_step: usize,
    /// The return of each env's episode so far.
    running: Vec<f32>,
    /// Every episode that ended.
    episodes: Vec<Episode>,
}

/// Fills `rollout` with `rollout_steps` steps of every env; returns the returns of the episodes
/// that ended.
fn collect<E: VecEnv>(
    env: &mut E,
    agent: &Agent,
    config: &PpoConfig,
    rollout: &mut Rollout,
    progress: &mut Progress,
    rng: &mut StdRng,
) -> Result<Vec<f32>, PpoError> {
    rollout.clear();
    let n = rollout.num_envs;
    let mut ended = Vec::new();
    for _ in 0..config.rollout_steps {
        let sampled = agent.act(&progress.obs, rng)?;
        let step = env.step(&sampled.actions)?;
        progress.global_step += n;
        // Time limits are not terminal states: fold gamma * V(last obs) into the reward.
        let cut: Vec<(usize, &Vec<f32>)> = step
            .truncated_obs
            .iter()
            .enumerate()
            .filter_map(|(e, o)| o.as_ref().map(|o| (e, o)))
            .collect();
        let mut shaped = step.rewards.clone();
        if !cut.is_empty() {
            let last: Vec<f32> = cut.iter().flat_map(|(_, o)| o.iter().copied()).collect();
            for ((e, _), v) in cut.iter().zip(agent.values(&last)?) {
                shaped[*e] += config.gamma * v;
            }
        }
        rollout.obs.extend_from_slice(&progress.obs);
        rollout.actions.extend_from_slice(&sampled.actions);
        rollout.log_probs.extend(sampled.log_probs);
        rollout.values.extend(sampled.values);
        rollout.rewards.extend_from_slice(&shaped);
        rollout.dones.extend_from_slice(&step.dones);
        for ((ret, &r), &done) in progress
            .running
            .iter_mut()
            .zip(&step.rewards)
            .zip(&step.dones)
        {
            *ret += r;
            if done {
                progress.episodes.push(Episode {
                    global_step: progress.global_step,
                    episode_return: *ret,
                });
                ended.push(*ret);
                *ret = 0.0;
            }
        }
        progress.obs = env.observations();
    }
    Ok(ended)
}

/// GAE over a time-major rollout of `last_values.len()` envs: returns `(advantages, returns)`,
/// time-major too.
///
/// `dones[t * n + e]` says env `e`'s episode ended with step `t` (so nothing after it is
/// bootstrapped); `last_values[e]` is the critic's value of env `e`'s observation after the last
/// step.
fn gae(
    rewards: &[f32],
    values: &[f32],
    dones: &[bool],
    last_values: &[f32],
    gamma: f32,
    lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    let n = last_values.len();
    let steps = rewards.len() / n.max(1);
    let mut advantages = vec![0.0f32; rewards.len()];
    let mut running = vec![0.0f32; n];
    for t in (0..steps).rev() {
        for e in 0..n {
            let i = t * n + e;
            let next_value = if t + 1 < steps {
                values[i + n]
            } else {
                last_values[e]
            };
            let live = if dones[i] { 0.0 } else { 1.0 };
            let delta = rewards[i] + gamma * next_value * live - values[i];
            running[e] = delta + gamma * lambda * live * running[e];
            advantages[i] = running[e];
        }
    }
    let returns = advantages.iter().zip(values).map(|(a, v)| a + v).collect();
    (advantages, returns)
}

/// The parts of one minibatch's PPO loss.
struct Losses {
    /// The clipped surrogate objective, `mean(max(-A r, -A clip(r, 1 - c, 1 + c)))`.
    pub policy: Tensor,
    /// Half the mean squared error of the values against the returns.
    pub value: Tensor,
    /// What is minimised: `policy - ent_coef * mean(entropy) + vf_coef * value`.
    pub total: Tensor,
    /// The k3 estimate of the KL divergence from the old policy, `mean((r - 1) - log r)`.
    pub approx_kl: f32,
    /// Share of samples whose ratio `r` is outside [1 - c, 1 + c].
    pub clip_fraction: f32,
}

/// PPO's loss of one minibatch from the new and old log-probabilities of its actions, their
/// (already normalised) advantages, the policy's entropies, and the critic's values and returns.
fn ppo_loss(
    log_probs: &Tensor,
    old_log_probs: &Tensor,
    advantages: &Tensor,
    entropy: &Tensor,
    values: &Tensor,
    returns: &Tensor,
    config: &PpoConfig,
) -> candle_core::Result<Losses> {
    let log_ratio = (log_probs - old_log_probs)?;
    let ratio = log_ratio.exp()?;
    let approx_kl = ((&ratio - 1.0)? - &log_ratio)?
        .mean_all()?
        .to_scalar::<f32>()?;
    let clip_fraction = (&ratio - 1.0)?
        .abs()?
        .gt(f64::from(config.clip))?
        .to_dtype(candle_core::DType::F32)?
        .mean_all()?
        .to_scalar::<f32>()?;
    let unclipped = (advantages.neg()? * &ratio)?;
    let clipped = (advantages.neg()? * ratio.clamp(1.0 - config.clip, 1.0 + config.clip)?)?;
    let policy = unclipped.maximum(&clipped)?.mean_all()?;
    let value = ((values - returns)?.sqr()?.mean_all()? * 0.5)?;
    let total = ((&policy - (entropy.mean_all()? * f64::from(config.ent_coef))?)?
        + (&value * f64::from(config.vf_coef))?)?;
    Ok(Losses {
        policy,
        value,
        total,
        approx_kl,
        clip_fraction,
    })
}

/// Scales all gradients so their global L2 norm is at most `max_norm`; returns the norm before.
fn clip_grad_norm(
    grads: &mut candle_core::backprop::GradStore,
    vars: &[Var],
    max_norm: f32,
) -> candle_core::Result<f32> {
    let mut sq = 0.0f32;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += g.sqr()?.sum_all()?.to_scalar::<f32>()?;
        }
    }
    let norm = sq.sqrt();
    if norm > max_norm {
        let scale = f64::from(max_norm / (norm + 1e-6));
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * scale)?);
            }
        }
    }
    Ok(norm)
}

/// `1 - Var(returns - values) / Var(returns)`, NaN when the returns are constant.
fn explained_variance(values: &[f32], returns: &[f32]) -> f32 {
    let var = |x: &mut dyn Iterator<Item = f32>| -> f32 {
        let x: Vec<f32> = x.collect();
        let mean = x.iter().sum::<f32>() / x.len().max(1) as f32;
        x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / x.len().max(1) as f32
    };
    let var_returns = var(&mut returns.iter().copied());
    if var_returns == 0.0 {
        return f32::NAN;
    }
    1.0 - var(&mut returns.iter().zip(values).map(|(r, v)| r - v)) / var_returns
}

/// Optimises the agent on one rollout whose advantages are in: `epochs` passes over shuffled
/// minibatches.
fn update(
    agent: &Agent,
    vars: &[Var],
    opt: &mut AdamW,
    rollout: &Rollout,
    config: &PpoConfig,
    rng: &mut StdRng,
) -> Result<UpdateStats, PpoError> {
    let (advantages, returns) = (&rollout.advantages, &rollout.returns);
    let total = rollout.len();
    let (od, ad) = (rollout.obs.len() / total, rollout.actions.len() / total);
    let obs = Tensor::from_slice(&rollout.obs, (total, od), &Device::Cpu)?;
    let actions = Tensor::from_slice(&rollout.actions, (total, ad), &Device::Cpu)?;
    let mut stats = UpdateStats {
        explained_variance: explained_variance(&rollout.values, returns),
        ..Default::default()
    };
    let mut idx: Vec<u32> = (0..total as u32).collect();
    let (mut norms, mut kls, mut clip_fractions) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..config.epochs {
        idx.shuffle(rng);
        kls.clear();
        for mb in idx.chunks(config.minibatch) {
            let ids = Tensor::from_slice(mb, mb.len(), &Device::Cpu)?;
            let pick = |v: &[f32]| -> candle_core::Result<Tensor> {
                let data: Vec<f32> = mb.iter().map(|&i| v[i as usize]).collect();
                Tensor::from_vec(data, mb.len(), &Device::Cpu)
            };
            let (old_log_probs, mb_returns) = (pick(&rollout.log_probs)?, pick(returns)?);
            let mut mb_advantages = pick(advantages)?;
            if config.norm_adv && mb.len() > 1 {
                let mean = mb_advantages.mean_all()?;
                let std = mb_advantages
                    .broadcast_sub(&mean)?
                    .sqr()?
                    .mean_all()?
                    .sqrt()?;
                mb_advantages = mb_advantages
                    .broadcast_sub(&mean)?
                    .broadcast_div(&(std + 1e-8)?)?;
            }
            let (log_probs, entropy, values) =
                agent.evaluate(&obs.index_select(&ids, 0)?, &actions.index_select(&ids, 0)?)?;
            let losses = ppo_loss(
                &log_probs,
                &old_log_probs,
                &mb_advantages,
                &entropy,
                &values,
                &mb_returns,
                config,
            )?;
            kls.push(losses.approx_kl);
            clip_fractions.push(losses.clip_fraction);
            let mut grads = losses.total.backward()?;
            norms.push(clip_grad_norm(&mut grads, vars, config.max_grad_norm)?);
            opt.step(&grads)?;
            stats.policy_loss = losses.policy.to_scalar()?;
            stats.value_loss = losses.value.to_scalar()?;
        }
    }
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len().max(1) as f32;
    stats.approx_kl = mean(&kls);
    stats.clip_fraction = mean(&clip_fractions);
    stats.grad_norm = mean(&norms);
    Ok(stats)
}

/// Trains a fresh agent on `env`; `on_update` sees each update's statistics.
pub fn train<E: VecEnv>(
    env: &mut E,
    config: &PpoConfig,
    mut on_update: impl FnMut(&UpdateStats, &Agent),
) -> Result<(Agent, Vec<Episode>), PpoError> {
    let (n, od, ad) = (env.num_envs(), env.obs_dim(), env.action_dim());
    let agent = Agent::new(od, ad, config.hidden, config.seed)?;
    let vars = agent.vars();
    let mut opt = AdamW::new(
        vars.clone(),
        ParamsAdamW {
            lr: config.lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-5,
            weight_decay: 0.0,
        },
    )?;
    let mut rng = StdRng::seed_from_u64(config.seed);
    let mut rollout = Rollout::new(config.rollout_steps, n, od, ad);
    let mut progress = Progress {
        obs: env.observations(),
        global_step: 0,
        running: vec![0.0; n],
        episodes: Vec::new(),
    };
    while progress.global_step < config.total_steps {
        let ended = collect(env, &agent, config, &mut rollout, &mut progress, &mut rng)?;
        (rollout.advantages, rollout.returns) = gae(
            &rollout.rewards,
            &rollout.values,
            &rollout.dones,
            &agent.values(&progress.obs)?,
            config.gamma,
            config.gae_lambda,
        );
        let mut stats = update(&agent, &vars, &mut opt, &rollout, config, &mut rng)?;
        stats.global_step = progress.global_step;
        stats.episodes = ended.len();
        stats.mean_episode_return = if ended.is_empty() {
            f32::NAN
        } else {
            ended.iter().sum::<f32>() / ended.len() as f32
        };
        on_update(&stats, &agent);
    }
    Ok((agent, progress.episodes))
}

#[cfg(test)]
mod tests;
