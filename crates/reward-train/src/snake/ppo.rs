//! Proximal Policy Optimisation, CleanRL-style: one readable file where every detail is visible.
//!
//! - Separate actor and critic MLPs (2 x 64, tanh), orthogonal init (gain sqrt 2 for hidden
//!   layers, 0.01 for the actor's output, 1 for the critic's), zero biases.
//! - A Gaussian policy with a state-independent log std (a learned vector, initialised to 0).
//! - Generalised advantage estimation (gamma, lambda) over fixed-length rollouts of a vector env.
//! - Per-minibatch advantage normalisation, the clipped surrogate objective, an MSE value loss
//!   weighted by `vf_coef`, an optional entropy bonus, and a global gradient-norm clip before
//!   each Adam step.
//!
//! Autodiff and Adam come from candle; the math that can be checked by hand (GAE, the clipped
//! objective, Gaussian log-probabilities, orthogonal init) is also written as plain functions
//! over slices, which the tensor code mirrors and the unit tests pin.

use candle_core::{D, DType, Device, Tensor, Var};
use candle_nn::{AdamW, Init, Linear, Module, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use rand::{Rng, SeedableRng, rngs::StdRng, seq::SliceRandom};
use rand_distr::StandardNormal;
use thiserror::Error;

/// Why training failed.
#[derive(Debug, Error)]
pub enum PpoError {
    /// A tensor operation failed.
    #[error("tensor error: {0}")]
    Tensor(#[from] candle_core::Error),
    /// The environment failed (e.g. the reward server could not be reached).
    #[error("environment error: {0}")]
    Env(String),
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
            hidden: 64,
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

/// Orthogonal matrix `rows x cols` (row-major) scaled by `gain`, from Gram-Schmidt on Gaussians.
pub fn orthogonal(rows: usize, cols: usize, gain: f32, rng: &mut StdRng) -> Vec<f32> {
    // Orthonormalise the longer dimension's vectors so rows (or columns) are orthonormal.
    let (n, m) = if rows >= cols {
        (cols, rows)
    } else {
        (rows, cols)
    };
    let mut basis: Vec<Vec<f64>> = Vec::with_capacity(n);
    while basis.len() < n {
        let mut v: Vec<f64> = (0..m)
            .map(|_| rng.sample::<f64, _>(StandardNormal))
            .collect();
        for b in &basis {
            let d: f64 = v.iter().zip(b).map(|(x, y)| x * y).sum();
            v.iter_mut().zip(b).for_each(|(x, y)| *x -= d * y);
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm > 1e-6 {
            basis.push(v.into_iter().map(|x| x / norm).collect());
        }
    }
    let mut out = vec![0.0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            let v = if rows >= cols {
                basis[c][r]
            } else {
                basis[r][c]
            };
            out[r * cols + c] = gain * v as f32;
        }
    }
    out
}

/// Log-density of `x` under a diagonal Gaussian with `mean` and `log_std`.
pub fn gaussian_log_prob(x: &[f32], mean: &[f32], log_std: &[f32]) -> f32 {
    let half_log_2pi = 0.5 * (2.0 * std::f32::consts::PI).ln();
    x.iter()
        .zip(mean)
        .zip(log_std)
        .map(|((x, m), s)| {
            let z = (x - m) / s.exp();
            -0.5 * z * z - s - half_log_2pi
        })
        .sum()
}

/// GAE over one env's rollout: returns `(advantages, returns)`.
///
/// `dones[t]` says the episode ended with step `t` (so nothing after it is bootstrapped);
/// `last_value` is the critic's value of the observation after the last step.
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    dones: &[bool],
    last_value: f32,
    gamma: f32,
    lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    let n = rewards.len();
    let mut adv = vec![0.0f32; n];
    let mut running = 0.0f32;
    for t in (0..n).rev() {
        let next_value = if t + 1 < n { values[t + 1] } else { last_value };
        let live = if dones[t] { 0.0 } else { 1.0 };
        let delta = rewards[t] + gamma * next_value * live - values[t];
        running = delta + gamma * lambda * live * running;
        adv[t] = running;
    }
    let returns = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, returns)
}

/// The clipped surrogate loss of one sample: `max(-A r, -A clip(r, 1 - c, 1 + c))`.
pub fn clipped_surrogate(ratio: f32, advantage: f32, clip: f32) -> f32 {
    (-advantage * ratio).max(-advantage * ratio.clamp(1.0 - clip, 1.0 + clip))
}

/// A tanh MLP with two hidden layers.
struct Mlp {
    layers: [Linear; 3],
}

impl Mlp {
    fn new(
        vb: VarBuilder,
        input: usize,
        hidden: usize,
        output: usize,
    ) -> candle_core::Result<Self> {
        Ok(Self {
            layers: [
                candle_nn::linear(input, hidden, vb.pp("0"))?,
                candle_nn::linear(hidden, hidden, vb.pp("1"))?,
                candle_nn::linear(hidden, output, vb.pp("2"))?,
            ],
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let h = self.layers[0].forward(x)?.tanh()?;
        let h = self.layers[1].forward(&h)?.tanh()?;
        self.layers[2].forward(&h)
    }
}

/// Actions sampled for a batch of observations, with what PPO needs to remember of them.
#[derive(Debug, Clone)]
pub struct Sampled {
    /// Raw Gaussian samples, env-major.
    pub actions: Vec<f32>,
    /// Log-probability of each env's action.
    pub log_probs: Vec<f32>,
    /// Critic value of each env's observation.
    pub values: Vec<f32>,
}

/// The policy and value function.
pub struct Agent {
    varmap: VarMap,
    actor: Mlp,
    critic: Mlp,
    log_std: Tensor,
    obs_dim: usize,
    action_dim: usize,
}

impl Agent {
    /// A freshly initialised agent.
    pub fn new(
        obs_dim: usize,
        action_dim: usize,
        hidden: usize,
        seed: u64,
    ) -> Result<Self, PpoError> {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let actor = Mlp::new(vb.pp("actor"), obs_dim, hidden, action_dim)?;
        let critic = Mlp::new(vb.pp("critic"), obs_dim, hidden, 1)?;
        let log_std = vb.get_with_hints(action_dim, "log_std", Init::Const(0.0))?;
        let agent = Self {
            varmap,
            actor,
            critic,
            log_std,
            obs_dim,
            action_dim,
        };
        agent.orthogonal_init(seed)?;
        Ok(agent)
    }

    fn orthogonal_init(&self, seed: u64) -> Result<(), PpoError> {
        let mut rng = StdRng::seed_from_u64(seed ^ 0x5eed);
        let data = self.varmap.data().lock().expect("varmap lock");
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        for name in names {
            let var = &data[name];
            if name.ends_with(".bias") {
                var.set(&var.zeros_like()?)?;
            } else if name.ends_with(".weight") {
                let gain = match name.as_str() {
                    "actor.2.weight" => 0.01,
                    "critic.2.weight" => 1.0,
                    _ => std::f32::consts::SQRT_2,
                };
                let (rows, cols) = var.dims2()?;
                let w = Tensor::from_vec(
                    orthogonal(rows, cols, gain, &mut rng),
                    (rows, cols),
                    &Device::Cpu,
                )?;
                var.set(&w)?;
            }
        }
        Ok(())
    }

    /// All trainable variables.
    pub fn vars(&self) -> Vec<Var> {
        self.varmap.all_vars()
    }

    /// Saves the weights as safetensors.
    pub fn save(&self, path: &std::path::Path) -> Result<(), PpoError> {
        Ok(self.varmap.save(path)?)
    }

    /// Loads weights saved by [`Agent::save`] into an agent of the same shape.
    pub fn load(&mut self, path: &std::path::Path) -> Result<(), PpoError> {
        Ok(self.varmap.load(path)?)
    }

    fn obs_tensor(&self, obs: &[f32]) -> candle_core::Result<Tensor> {
        Tensor::from_slice(obs, (obs.len() / self.obs_dim, self.obs_dim), &Device::Cpu)
    }

    /// Policy means for a batch of observations (the deterministic action).
    pub fn mean_actions(&self, obs: &[f32]) -> Result<Vec<f32>, PpoError> {
        Ok(self
            .actor
            .forward(&self.obs_tensor(obs)?)?
            .flatten_all()?
            .to_vec1()?)
    }

    /// The state-independent log standard deviations.
    pub fn log_std(&self) -> Result<Vec<f32>, PpoError> {
        Ok(self.log_std.to_vec1()?)
    }

    /// Critic values for a batch of observations.
    pub fn values(&self, obs: &[f32]) -> Result<Vec<f32>, PpoError> {
        Ok(self
            .critic
            .forward(&self.obs_tensor(obs)?)?
            .flatten_all()?
            .to_vec1()?)
    }

    /// Samples actions for a batch of observations.
    pub fn act(&self, obs: &[f32], rng: &mut StdRng) -> Result<Sampled, PpoError> {
        let mean = self.mean_actions(obs)?;
        let log_std = self.log_std()?;
        let actions: Vec<f32> = mean
            .iter()
            .enumerate()
            .map(|(i, m)| {
                m + log_std[i % self.action_dim].exp() * rng.sample::<f32, _>(StandardNormal)
            })
            .collect();
        let log_probs = actions
            .chunks(self.action_dim)
            .zip(mean.chunks(self.action_dim))
            .map(|(a, m)| gaussian_log_prob(a, m, &log_std))
            .collect();
        Ok(Sampled {
            actions,
            log_probs,
            values: self.values(obs)?,
        })
    }

    /// Differentiable log-probabilities, entropies and values of `actions` at `obs` (tensors [B, *]).
    fn evaluate(
        &self,
        obs: &Tensor,
        actions: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor, Tensor)> {
        let mean = self.actor.forward(obs)?;
        let log_std = self.log_std.unsqueeze(0)?.broadcast_as(mean.shape())?;
        let z = ((actions - &mean)? / log_std.exp()?)?;
        let half_log_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
        let log_prob = ((z.sqr()? * -0.5)? - &log_std)?
            .affine(1.0, -half_log_2pi)?
            .sum(D::Minus1)?;
        let entropy = log_std.affine(1.0, 0.5 + half_log_2pi)?.sum(D::Minus1)?;
        let value = self.critic.forward(obs)?.squeeze(D::Minus1)?;
        Ok((log_prob, entropy, value))
    }
}

/// Scales all gradients so their global L2 norm is at most `max_norm`; returns the norm before.
pub fn clip_grad_norm(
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
    /// Mean gradient norm before clipping.
    pub grad_norm: f32,
}

/// One finished episode.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Episode {
    /// Environment steps when it ended.
    pub global_step: usize,
    /// Its undiscounted return.
    pub episode_return: f32,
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
    let t_max = config.rollout_steps;
    let mut episodes = Vec::new();
    let mut running_return = vec![0.0f32; n];
    let mut global_step = 0usize;
    let mut obs = env.observations();

    while global_step < config.total_steps {
        // Rollout, stored time-major: [t][env].
        let mut b_obs = Vec::with_capacity(t_max * n * od);
        let mut b_act = Vec::with_capacity(t_max * n * ad);
        let (mut b_logp, mut b_val, mut b_rew, mut b_done) = (vec![], vec![], vec![], vec![]);
        let mut ended = Vec::new();
        for _ in 0..t_max {
            let sampled = agent.act(&obs, &mut rng)?;
            let mut step = env.step(&sampled.actions)?;
            global_step += n;
            // Time limits are not terminal states: fold gamma * V(last obs) into the reward.
            let cut: Vec<(usize, &Vec<f32>)> = step
                .truncated_obs
                .iter()
                .enumerate()
                .filter_map(|(e, o)| o.as_ref().map(|o| (e, o)))
                .collect();
            let bootstrap = if cut.is_empty() {
                Vec::new()
            } else {
                agent.values(
                    &cut.iter()
                        .flat_map(|(_, o)| o.iter().copied())
                        .collect::<Vec<_>>(),
                )?
            };
            let mut shaped = step.rewards.clone();
            for ((e, _), v) in cut.iter().zip(bootstrap) {
                shaped[*e] += config.gamma * v;
            }
            b_obs.extend_from_slice(&obs);
            b_act.extend_from_slice(&sampled.actions);
            b_logp.extend(sampled.log_probs);
            b_val.extend(sampled.values);
            b_rew.extend_from_slice(&shaped);
            b_done.extend_from_slice(&step.dones);
            step.truncated_obs.clear();
            for ((ret, &r), &done) in running_return
                .iter_mut()
                .zip(&step.rewards)
                .zip(&step.dones)
            {
                *ret += r;
                if done {
                    episodes.push(Episode {
                        global_step,
                        episode_return: *ret,
                    });
                    ended.push(*ret);
                    *ret = 0.0;
                }
            }
            obs = env.observations();
        }
        let last_values = agent.values(&obs)?;

        // GAE per env, written back time-major.
        let mut b_adv = vec![0.0f32; t_max * n];
        let mut b_ret = vec![0.0f32; t_max * n];
        for e in 0..n {
            let col = |v: &Vec<f32>| (0..t_max).map(|t| v[t * n + e]).collect::<Vec<_>>();
            let dones: Vec<bool> = (0..t_max).map(|t| b_done[t * n + e]).collect();
            let (adv, ret) = gae(
                &col(&b_rew),
                &col(&b_val),
                &dones,
                last_values[e],
                config.gamma,
                config.gae_lambda,
            );
            for t in 0..t_max {
                b_adv[t * n + e] = adv[t];
                b_ret[t * n + e] = ret[t];
            }
        }

        // Optimise.
        let total = t_max * n;
        let obs_t = Tensor::from_vec(b_obs, (total, od), &Device::Cpu)?;
        let act_t = Tensor::from_vec(b_act, (total, ad), &Device::Cpu)?;
        let mut idx: Vec<u32> = (0..total as u32).collect();
        let mut stats = UpdateStats {
            global_step,
            mean_episode_return: if ended.is_empty() {
                f32::NAN
            } else {
                ended.iter().sum::<f32>() / ended.len() as f32
            },
            episodes: ended.len(),
            ..Default::default()
        };
        let (mut norms, mut kls) = (Vec::new(), Vec::new());
        for _ in 0..config.epochs {
            idx.shuffle(&mut rng);
            kls.clear();
            for mb in idx.chunks(config.minibatch) {
                let ids = Tensor::from_slice(mb, mb.len(), &Device::Cpu)?;
                let pick = |v: &[f32]| -> candle_core::Result<Tensor> {
                    let data: Vec<f32> = mb.iter().map(|&i| v[i as usize]).collect();
                    Tensor::from_vec(data, mb.len(), &Device::Cpu)
                };
                let (old_logp, ret) = (pick(&b_logp)?, pick(&b_ret)?);
                let mut adv = pick(&b_adv)?;
                if config.norm_adv && mb.len() > 1 {
                    let mean = adv.mean_all()?;
                    let std = adv.broadcast_sub(&mean)?.sqr()?.mean_all()?.sqrt()?;
                    adv = adv.broadcast_sub(&mean)?.broadcast_div(&(std + 1e-8)?)?;
                }
                let (logp, entropy, value) =
                    agent.evaluate(&obs_t.index_select(&ids, 0)?, &act_t.index_select(&ids, 0)?)?;
                let log_ratio = (&logp - &old_logp)?;
                let ratio = log_ratio.exp()?;
                // approx KL (k3 estimator): E[(r - 1) - log r]
                kls.push(
                    ((&ratio - 1.0)? - &log_ratio)?
                        .mean_all()?
                        .to_scalar::<f32>()?,
                );
                let unclipped = (adv.neg()? * &ratio)?;
                let clipped = (adv.neg()? * ratio.clamp(1.0 - config.clip, 1.0 + config.clip)?)?;
                let policy_loss = unclipped.maximum(&clipped)?.mean_all()?;
                let value_loss = ((value - ret)?.sqr()?.mean_all()? * 0.5)?;
                let loss = ((&policy_loss - (entropy.mean_all()? * f64::from(config.ent_coef))?)?
                    + (&value_loss * f64::from(config.vf_coef))?)?;
                let mut grads = loss.backward()?;
                norms.push(clip_grad_norm(&mut grads, &vars, config.max_grad_norm)?);
                opt.step(&grads)?;
                stats.policy_loss = policy_loss.to_scalar()?;
                stats.value_loss = value_loss.to_scalar()?;
            }
        }
        stats.approx_kl = kls.iter().sum::<f32>() / kls.len().max(1) as f32;
        stats.grad_norm = norms.iter().sum::<f32>() / norms.len().max(1) as f32;
        on_update(&stats, &agent);
    }
    Ok((agent, episodes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gae_matches_hand_computation() {
        // gamma 0.9, lambda 0.8, an episode ending after step 1, then one more step bootstrapped.
        let r = [1.0, 2.0, 3.0];
        let v = [0.5, 1.0, 1.5];
        let d = [false, true, false];
        let (adv, ret) = gae(&r, &v, &d, 2.0, 0.9, 0.8);
        let d2 = 3.0 + 0.9 * 2.0 - 1.5; // 3.3
        let d1 = 2.0 - 1.0; // terminal: no bootstrap, no carry
        let d0 = 1.0 + 0.9 * 1.0 - 0.5; // 1.4
        let a1 = d1;
        let a0 = d0 + 0.9 * 0.8 * a1; // 2.12
        for (got, want) in adv.iter().zip([a0, a1, d2]) {
            assert!((got - want).abs() < 1e-6, "{adv:?}");
        }
        for i in 0..3 {
            assert!((ret[i] - (adv[i] + v[i])).abs() < 1e-6);
        }
    }

    #[test]
    fn clipped_objective_clips_in_the_right_direction() {
        // Positive advantage: gains beyond 1 + clip are not rewarded.
        assert!((clipped_surrogate(1.5, 2.0, 0.2) - (-2.0 * 1.2)).abs() < 1e-6);
        assert!((clipped_surrogate(0.5, 2.0, 0.2) - (-2.0 * 0.5)).abs() < 1e-6);
        // Negative advantage: the pessimistic (larger) loss is kept.
        assert!((clipped_surrogate(0.5, -2.0, 0.2) - (2.0 * 0.8)).abs() < 1e-6);
        assert!((clipped_surrogate(1.5, -2.0, 0.2) - (2.0 * 1.5)).abs() < 1e-6);
    }

    #[test]
    fn gaussian_log_prob_matches_the_formula_and_the_tensor_version() {
        let lp = gaussian_log_prob(&[0.0], &[0.0], &[0.0]);
        assert!((lp - (-0.5 * (2.0 * std::f32::consts::PI).ln())).abs() < 1e-6);
        let x = [0.3, -1.2];
        let m = [0.1, 0.4];
        let s = [-0.5f32, 0.2];
        let by_hand: f32 = (0..2)
            .map(|i| {
                let sd = s[i].exp();
                -((x[i] - m[i]) * (x[i] - m[i])) / (2.0 * sd * sd)
                    - sd.ln()
                    - 0.5 * (2.0 * std::f32::consts::PI).ln()
            })
            .sum();
        assert!((gaussian_log_prob(&x, &m, &s) - by_hand).abs() < 1e-5);

        // The differentiable version agrees with the sampler's.
        let agent = Agent::new(3, 2, 8, 0).unwrap();
        let obs = [0.1f32, -0.2, 0.3];
        let mut rng = StdRng::seed_from_u64(0);
        let Sampled {
            actions: a,
            log_probs: lp,
            ..
        } = agent.act(&obs, &mut rng).unwrap();
        let (lp_t, ent, _) = agent
            .evaluate(
                &Tensor::from_slice(&obs, (1, 3), &Device::Cpu).unwrap(),
                &Tensor::from_slice(&a, (1, 2), &Device::Cpu).unwrap(),
            )
            .unwrap();
        assert!((lp_t.to_vec1::<f32>().unwrap()[0] - lp[0]).abs() < 1e-5);
        let want_ent = 2.0 * (0.5 + 0.5 * (2.0 * std::f32::consts::PI).ln());
        assert!((ent.to_vec1::<f32>().unwrap()[0] - want_ent).abs() < 1e-5);
    }

    #[test]
    fn orthogonal_init_is_orthogonal_with_gain() {
        let mut rng = StdRng::seed_from_u64(3);
        let w = orthogonal(4, 6, 2.0, &mut rng);
        for i in 0..4 {
            for j in 0..4 {
                let d: f32 = (0..6).map(|k| w[i * 6 + k] * w[j * 6 + k]).sum();
                let want = if i == j { 4.0 } else { 0.0 };
                assert!((d - want).abs() < 1e-4, "rows {i},{j}: {d}");
            }
        }
        let agent = Agent::new(43, 19, 64, 1).unwrap();
        let data = agent.varmap.data().lock().unwrap();
        let out = data["actor.2.weight"]
            .to_dtype(DType::F32)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let max = out.iter().fold(0.0f32, |a, b| a.max(b.abs()));
        assert!(
            max <= 0.01 + 1e-6,
            "actor output layer gain 0.01, got {max}"
        );
        let bias = data["critic.0.bias"]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(bias.iter().all(|b| *b == 0.0));
    }

    /// A one-step bandit: reward is -(a - 0.7)^2; PPO must move the mean towards 0.7.
    struct Bandit {
        n: usize,
    }

    impl VecEnv for Bandit {
        fn num_envs(&self) -> usize {
            self.n
        }
        fn obs_dim(&self) -> usize {
            1
        }
        fn action_dim(&self) -> usize {
            1
        }
        fn observations(&self) -> Vec<f32> {
            vec![1.0; self.n]
        }
        fn step(&mut self, actions: &[f32]) -> Result<VecStep, PpoError> {
            Ok(VecStep {
                rewards: actions.iter().map(|a| -(a - 0.7) * (a - 0.7)).collect(),
                dones: vec![true; self.n],
                truncated_obs: vec![None; self.n],
            })
        }
    }

    #[test]
    fn ppo_learns_a_bandit_and_clips_gradients() {
        let config = PpoConfig {
            total_steps: 8 * 64 * 12,
            rollout_steps: 64,
            lr: 3e-3,
            seed: 4,
            ..Default::default()
        };
        let mut env = Bandit { n: 8 };
        let mut norms = Vec::new();
        let (agent, episodes) = train(&mut env, &config, |s, _| norms.push(s.grad_norm)).unwrap();
        let mean = agent.mean_actions(&[1.0]).unwrap()[0];
        assert!((mean - 0.7).abs() < 0.15, "policy mean {mean}");
        assert_eq!(episodes.len(), config.total_steps);
        assert!(norms.iter().all(|n| n.is_finite()));
    }

    #[test]
    fn gradient_clipping_bounds_the_global_norm() {
        let a = Var::new(&[3.0f32, 4.0], &Device::Cpu).unwrap();
        let loss = (a.as_tensor().sqr().unwrap().sum_all().unwrap() * 0.5).unwrap(); // grad = a, norm 5
        let mut grads = loss.backward().unwrap();
        let norm = clip_grad_norm(&mut grads, std::slice::from_ref(&a), 0.5).unwrap();
        assert!((norm - 5.0).abs() < 1e-5);
        let g = grads.get(a.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        let clipped = (g[0] * g[0] + g[1] * g[1]).sqrt();
        assert!((clipped - 0.5).abs() < 1e-4, "{g:?}");
    }
}
