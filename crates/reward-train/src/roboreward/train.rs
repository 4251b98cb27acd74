//! Training a reward head with candle: the study's settings (Adam, lr 5e-5, batch 32, 25 epochs,
//! MSE on z-scored rewards), seeded end to end.
//!
//! The weights start as PyTorch's `nn.Linear` would (uniform in ±1/sqrt(fan_in)) from a seeded
//! RNG, mini-batches are shuffled by the same RNG, and the finished weights become a
//! [`RewardHead`] whose plain-Rust forward pass is what the server runs.

use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::{Rng, SeedableRng, rngs::StdRng, seq::SliceRandom};
use serde::Serialize;

use reward_server::head::{HeadMeta, RewardHead};

/// Why training failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// candle failed.
    #[error("training failed: {0}")]
    Candle(#[from] candle_core::Error),
    /// The data cannot train a head.
    #[error("{0}")]
    Data(String),
}

/// The training settings.
#[derive(Debug, Clone, Serialize)]
pub struct TrainConfig {
    /// Passes over the training set.
    pub epochs: usize,
    /// Trajectories per step.
    pub batch_size: usize,
    /// Adam's learning rate.
    pub lr: f64,
    /// Hidden width.
    pub hidden: usize,
    /// Seed of the initial weights and the shuffling.
    pub seed: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            epochs: 25,
            batch_size: 32,
            lr: 5e-5,
            hidden: 512,
            seed: 1,
        }
    }
}

/// Losses after one epoch, both on z-scored rewards.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct EpochLoss {
    /// 1-based epoch.
    pub epoch: usize,
    /// Mean training loss over the epoch's steps, per trajectory.
    pub train: f64,
    /// MSE on the evaluation set after the epoch.
    pub eval: f64,
}

/// A trained head and how training went.
pub struct Trained {
    /// The head (its metadata filled but for `clip_fingerprint`, `num_frames` and `extra`,
    /// which the caller knows).
    pub head: RewardHead,
    /// Per-epoch losses.
    pub epochs: Vec<EpochLoss>,
    /// Wall-clock training time in seconds.
    pub seconds: f64,
}

struct Mlp {
    w1: Var,
    b1: Var,
    w2: Var,
    b2: Var,
}

impl Mlp {
    fn new(input: usize, hidden: usize, rng: &mut StdRng) -> Result<Self, TrainError> {
        let mut uniform = |n: usize, fan_in: usize| -> Vec<f32> {
            let bound = 1.0 / (fan_in as f32).sqrt();
            (0..n).map(|_| rng.random_range(-bound..bound)).collect()
        };
        let dev = &Device::Cpu;
        let var =
            |v: Vec<f32>, shape: &[usize]| Var::from_tensor(&Tensor::from_vec(v, shape, dev)?);
        Ok(Self {
            w1: var(uniform(hidden * input, input), &[hidden, input])?,
            b1: var(uniform(hidden, input), &[hidden])?,
            w2: var(uniform(hidden, hidden), &[1, hidden])?,
            b2: var(uniform(1, hidden), &[1])?,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let h = x
            .matmul(&self.w1.as_tensor().t()?)?
            .broadcast_add(self.b1.as_tensor())?
            .relu()?;
        h.matmul(&self.w2.as_tensor().t()?)?
            .broadcast_add(self.b2.as_tensor())?
            .squeeze(1)
    }

    fn vars(&self) -> Vec<Var> {
        vec![
            self.w1.clone(),
            self.b1.clone(),
            self.w2.clone(),
            self.b2.clone(),
        ]
    }
}

fn rows_tensor(rows: &[&[f32]]) -> Result<Tensor, TrainError> {
    let d = rows.first().map_or(0, |r| r.len());
    let flat: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
    Ok(Tensor::from_vec(flat, (rows.len(), d), &Device::Cpu)?)
}

fn mse_on(mlp: &Mlp, x: &Tensor, y: &Tensor) -> Result<f64, TrainError> {
    let loss = (mlp.forward(x)? - y)?.sqr()?.mean_all()?;
    Ok(loss.to_scalar::<f32>()? as f64)
}

/// Trains a head on `(features, reward)` pairs, reporting losses on `eval` after each epoch.
pub fn train(
    train_x: &[Vec<f32>],
    train_y: &[f32],
    eval_x: &[Vec<f32>],
    eval_y: &[f32],
    config: &TrainConfig,
    mut on_epoch: impl FnMut(&EpochLoss),
) -> Result<Trained, TrainError> {
    if train_x.len() < 2 {
        return Err(TrainError::Data(format!(
            "{} training trajectories; at least 2 are needed",
            train_x.len()
        )));
    }
    let mean = super::stats::mean(train_y) as f32;
    let std = super::stats::std(train_y) as f32;
    if std.is_nan() || std <= 1e-8 {
        return Err(TrainError::Data(format!(
            "every training reward is {mean}: a head cannot learn from constant rewards"
        )));
    }
    let z = |y: &[f32]| -> Vec<f32> { y.iter().map(|&r| (r - mean) / std).collect() };
    let (train_z, eval_z) = (z(train_y), z(eval_y));
    let input = train_x[0].len();
    let started = Instant::now();
    let mut rng = StdRng::seed_from_u64(config.seed);
    let mlp = Mlp::new(input, config.hidden, &mut rng)?;
    let mut opt = AdamW::new(
        mlp.vars(),
        ParamsAdamW {
            lr: config.lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        },
    )?;
    let eval_xt = (!eval_x.is_empty())
        .then(|| rows_tensor(&eval_x.iter().map(|r| &r[..]).collect::<Vec<_>>()))
        .transpose()?;
    let eval_yt = Tensor::from_vec(eval_z.clone(), eval_z.len(), &Device::Cpu)?;
    let mut order: Vec<usize> = (0..train_x.len()).collect();
    let mut epochs = Vec::with_capacity(config.epochs);
    for epoch in 1..=config.epochs {
        order.shuffle(&mut rng);
        let mut total = 0.0f64;
        for batch in order.chunks(config.batch_size.max(1)) {
            let x = rows_tensor(&batch.iter().map(|&i| &train_x[i][..]).collect::<Vec<_>>())?;
            let y = Tensor::from_vec(
                batch.iter().map(|&i| train_z[i]).collect::<Vec<f32>>(),
                batch.len(),
                &Device::Cpu,
            )?;
            let loss = (mlp.forward(&x)? - &y)?.sqr()?.mean_all()?;
            opt.backward_step(&loss)?;
            total += loss.to_scalar::<f32>()? as f64 * batch.len() as f64;
        }
        let eval = match &eval_xt {
            Some(x) => mse_on(&mlp, x, &eval_yt)?,
            None => f64::NAN,
        };
        let e = EpochLoss {
            epoch,
            train: total / train_x.len() as f64,
            eval,
        };
        on_epoch(&e);
        epochs.push(e);
    }
    let seconds = started.elapsed().as_secs_f64();
    let flat = |v: &Var| -> Result<Vec<f32>, TrainError> {
        Ok(v.as_tensor()
            .flatten_all()?
            .to_dtype(DType::F32)?
            .to_vec1()?)
    };
    let head = RewardHead {
        meta: HeadMeta {
            num_frames: 0,
            pooling: "mean".into(),
            reward_mean: mean,
            reward_std: std,
            embedding_dim: input / 2,
            clip_fingerprint: String::new(),
            extra: Default::default(),
        },
        hidden: config.hidden,
        w1: flat(&mlp.w1)?,
        b1: flat(&mlp.b1)?,
        w2: flat(&mlp.w2)?,
        b2: flat(&mlp.b2)?[0],
    };
    Ok(Trained {
        head,
        epochs,
        seconds,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A target the MLP can fit: reward = first feature minus the last.
    fn data(n: usize, seed: u64) -> (Vec<Vec<f32>>, Vec<f32>) {
        let mut rng = StdRng::seed_from_u64(seed);
        let x: Vec<Vec<f32>> = (0..n)
            .map(|_| (0..8).map(|_| rng.random_range(-1.0..1.0)).collect())
            .collect();
        let y = x.iter().map(|r| 3.0 + r[0] - r[7]).collect();
        (x, y)
    }

    #[test]
    fn training_fits_and_the_head_predicts_like_candle() {
        let (x, y) = data(512, 1);
        let (ex, ey) = data(128, 2);
        let config = TrainConfig {
            epochs: 30,
            lr: 3e-3,
            hidden: 32,
            ..Default::default()
        };
        let mut seen = 0;
        let t = train(&x, &y, &ex, &ey, &config, |_| seen += 1).unwrap();
        assert_eq!(seen, 30);
        let (first, last) = (t.epochs[0], t.epochs[29]);
        assert!(last.eval < 0.1 * first.eval, "{first:?} -> {last:?}");
        // The plain-Rust head gives the rewards candle was trained to give.
        let pred: Vec<f32> = ex
            .iter()
            .map(|r| t.head.denormalize(t.head.forward(r)))
            .collect();
        let r = super::super::stats::pearson(&pred, &ey).unwrap();
        assert!(r > 0.95, "pearson {r}");
        assert!((t.head.meta.reward_mean - 3.0).abs() < 0.1);
    }

    #[test]
    fn training_is_seeded() {
        let (x, y) = data(64, 3);
        let config = TrainConfig {
            epochs: 2,
            hidden: 8,
            ..Default::default()
        };
        let a = train(&x, &y, &x, &y, &config, |_| {}).unwrap();
        let b = train(&x, &y, &x, &y, &config, |_| {}).unwrap();
        assert_eq!(a.head, b.head);
        let other = TrainConfig { seed: 2, ..config };
        assert_ne!(train(&x, &y, &x, &y, &other, |_| {}).unwrap().head, a.head);
    }

    #[test]
    fn constant_rewards_are_refused() {
        let x = vec![vec![0.0; 4]; 4];
        let e = train(&x, &[1.0; 4], &[], &[], &TrainConfig::default(), |_| {});
        assert!(e.err().unwrap().to_string().contains("constant"));
    }
}
