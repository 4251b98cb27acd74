//! The PPO agent: separate actor and critic MLPs and a Gaussian policy, initialised as CleanRL
//! does.
//!
//! - Each MLP is 2 x [`HIDDEN`] tanh units. Every layer is made by `layer`, which takes its
//!   orthogonal-init gain: sqrt 2 for hidden layers, 0.01 for the actor's output (near-zero
//!   first actions), 1 for the critic's. Biases start at zero.
//! - The policy is a diagonal Gaussian around the actor's output with a state-independent log
//!   std (a learned vector, initialised to 0).
//!
//! The Gaussian log-density is written twice, as a plain function over slices (used when
//! sampling, and checkable by hand) and as tensors (used by the loss); the tests pin them
//! together.

use std::f32::consts::SQRT_2;

use candle_core::{D, DType, Device, Tensor, Var};
use candle_nn::{Linear, Module, VarMap};
use rand::{Rng, SeedableRng, rngs::StdRng};
use rand_distr::StandardNormal;

use super::PpoError;

/// Hidden units of both MLPs, the study's and CleanRL's 64.
pub const HIDDEN: usize = 64;

/// Orthogonal matrix `rows x cols` (row-major) scaled by `gain`, from Gram-Schmidt on Gaussians.
fn orthogonal(rows: usize, cols: usize, gain: f32, rng: &mut StdRng) -> Vec<f32> {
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
fn gaussian_log_prob(x: &[f32], mean: &[f32], log_std: &[f32]) -> f32 {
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

/// A linear layer `inputs -> outputs` with orthogonal weights scaled by `gain` and zero biases
/// (CleanRL's `layer_init`), registered in `vars` as `NAME.weight` and `NAME.bias`.
fn layer(
    vars: &VarMap,
    name: &str,
    inputs: usize,
    outputs: usize,
    gain: f32,
    rng: &mut StdRng,
) -> candle_core::Result<Linear> {
    let weight = Var::from_vec(
        orthogonal(outputs, inputs, gain, rng),
        (outputs, inputs),
        &Device::Cpu,
    )?;
    let bias = Var::zeros(outputs, DType::F32, &Device::Cpu)?;
    let linear = Linear::new(weight.as_tensor().clone(), Some(bias.as_tensor().clone()));
    let mut data = vars.data().lock().expect("varmap lock");
    data.insert(format!("{name}.weight"), weight);
    data.insert(format!("{name}.bias"), bias);
    Ok(linear)
}

/// A tanh MLP with two hidden layers.
struct Mlp {
    layers: [Linear; 3],
}

impl Mlp {
    /// Layers `NAME.0` to `NAME.2`; the output layer's init gain is `output_gain`.
    fn new(
        vars: &VarMap,
        name: &str,
        sizes: (usize, usize, usize),
        output_gain: f32,
        rng: &mut StdRng,
    ) -> candle_core::Result<Self> {
        let (input, hidden, output) = sizes;
        Ok(Self {
            layers: [
                layer(vars, &format!("{name}.0"), input, hidden, SQRT_2, rng)?,
                layer(vars, &format!("{name}.1"), hidden, hidden, SQRT_2, rng)?,
                layer(vars, &format!("{name}.2"), hidden, output, output_gain, rng)?,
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
pub(crate) struct Sampled {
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
        let mut rng = StdRng::seed_from_u64(seed ^ 0x5eed);
        let actor = Mlp::new(
            &varmap,
            "actor",
            (obs_dim, hidden, action_dim),
            0.01,
            &mut rng,
        )?;
        let critic = Mlp::new(&varmap, "critic", (obs_dim, hidden, 1), 1.0, &mut rng)?;
        let log_std = Var::zeros(action_dim, DType::F32, &Device::Cpu)?;
        let log_std_tensor = log_std.as_tensor().clone();
        varmap
            .data()
            .lock()
            .expect("varmap lock")
            .insert("log_std".into(), log_std);
        Ok(Self {
            varmap,
            actor,
            critic,
            log_std: log_std_tensor,
            obs_dim,
            action_dim,
        })
    }

    /// All trainable variables, in name order: the global gradient norm sums over them, and a
    /// fixed order keeps a seeded run bit-for-bit the same (the map's own order changes from
    /// process to process).
    pub(crate) fn vars(&self) -> Vec<Var> {
        let data = self.varmap.data().lock().expect("varmap lock");
        let mut named: Vec<(&String, &Var)> = data.iter().collect();
        named.sort_by(|a, b| a.0.cmp(b.0));
        named.into_iter().map(|(_, v)| v.clone()).collect()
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

    /// Critic values for a batch of observations.
    pub(crate) fn values(&self, obs: &[f32]) -> Result<Vec<f32>, PpoError> {
        Ok(self
            .critic
            .forward(&self.obs_tensor(obs)?)?
            .flatten_all()?
            .to_vec1()?)
    }

    /// Samples actions for a batch of observations.
    pub(crate) fn act(&self, obs: &[f32], rng: &mut StdRng) -> Result<Sampled, PpoError> {
        let mean = self.mean_actions(obs)?;
        let log_std: Vec<f32> = self.log_std.to_vec1()?;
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

    /// Differentiable log-probabilities, entropies and values of `actions` at `obs` (tensors
    /// [B, *]).
    pub(crate) fn evaluate(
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

#[cfg(test)]
mod tests {
    use super::*;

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
    }

    #[test]
    fn each_layer_gets_its_gain_and_zero_biases() {
        let agent = Agent::new(43, 19, HIDDEN, 1).unwrap();
        let data = agent.varmap.data().lock().unwrap();
        let values = |name: &str| -> Vec<f32> {
            data[name]
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        // An orthogonal matrix with more columns than rows has rows of norm `gain`.
        let row_norm = |name: &str, cols: usize| -> f32 {
            values(name)[..cols]
                .iter()
                .map(|x| x * x)
                .sum::<f32>()
                .sqrt()
        };
        assert!((row_norm("actor.2.weight", HIDDEN) - 0.01).abs() < 1e-5);
        assert!((row_norm("critic.2.weight", HIDDEN) - 1.0).abs() < 1e-4);
        assert!((row_norm("actor.1.weight", HIDDEN) - SQRT_2).abs() < 1e-4);
        for name in ["actor.0.bias", "actor.2.bias", "critic.1.bias"] {
            assert!(values(name).iter().all(|b| *b == 0.0), "{name}");
        }
        assert!(values("log_std").iter().all(|s| *s == 0.0));
        // Saved names are the layers' names, so policies saved before still load.
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        assert_eq!(names.len(), 13, "{names:?}");
    }
}
