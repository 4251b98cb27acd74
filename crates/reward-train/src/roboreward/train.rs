//! Training a reward head with candle, seeded end to end.
//!
//! Two recipes share one loop. The study's (Adam, lr 5e-5, batch 32, 25 epochs, MSE on z-scored
//! rewards: [`TrainConfig::study`]) needs thousands of trajectories: on 300 it makes 200 tiny
//! steps and leaves the head at its random start, worse than the zero-shot baseline. The default
//! ([`TrainConfig::default`]) works from a few hundred up: a learning rate 20 times larger and
//! early stopping on a validation share of the *training* trajectories (the held-out ones are
//! never looked at), keeping the weights of the best validation epoch.
//!
//! The weights start as PyTorch's `nn.Linear` would (uniform in ±1/sqrt(fan_in)) from a seeded
//! RNG, mini-batches are shuffled by the same RNG, and the finished weights become a
//! [`RewardHead`] whose plain-Rust forward pass is what the server runs.
//!
//! With [`Pooling::Attention`] the rows are [`reward_server::attention::input`]'s (the sampled
//! frames' tokens, then the instruction) and an [`AttentionModel`] in front of the MLP is
//! trained with it, end to end; with [`Pooling::Mean`] the rows are the mean-pooled features.

use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::{Rng, SeedableRng, rngs::StdRng, seq::SliceRandom};
use serde::Serialize;

use super::attention::{AttentionConfig, AttentionModel};
use reward_server::head::{self, HeadMeta, RewardHead};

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

/// How the trained head pools frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Pooling {
    /// The normalised mean (rows are [`reward_server::trajectory::features`]).
    Mean,
    /// A trained attention block (rows are [`reward_server::attention::input`]).
    Attention(AttentionConfig),
}

/// The training settings.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrainConfig {
    /// How frames are pooled.
    pub pooling: Pooling,
    /// Most passes over the training set (fewer when early stopping ends training).
    pub epochs: usize,
    /// Trajectories per step.
    pub batch_size: usize,
    /// Adam's learning rate.
    pub lr: f64,
    /// Decoupled (AdamW) weight decay.
    pub weight_decay: f64,
    /// Hidden width.
    pub hidden: usize,
    /// Share of the training trajectories held back as a validation set (0: none). With one,
    /// the weights of the epoch with the lowest validation loss are kept.
    pub validation_fraction: f64,
    /// Stop after this many epochs without a lower validation loss (0: run every epoch).
    pub patience: usize,
    /// Seed of the initial weights, the shuffling and the validation split.
    pub seed: u64,
}

impl TrainConfig {
    /// The RoboReward study's settings: Adam, lr 5e-5, batch 32, 25 epochs, every training
    /// trajectory fitted, no weight decay, no early stopping.
    pub fn study() -> Self {
        Self {
            pooling: Pooling::Mean,
            epochs: 25,
            batch_size: 32,
            lr: 5e-5,
            weight_decay: 0.0,
            hidden: 512,
            validation_fraction: 0.0,
            patience: 0,
            seed: 1,
        }
    }
}

impl Default for TrainConfig {
    /// Settings that work from a few hundred trajectories to the 8,000 of the synthetic
    /// benchmark (see the README's figures): lr 1e-3, at most 200 epochs, stopping 20 epochs
    /// after the best loss on 10% of the training trajectories. Weight decay (0.01 to 1) made
    /// no measurable difference on 247, 1,000 or 8,000 trajectories, so it is off.
    fn default() -> Self {
        Self {
            epochs: 200,
            lr: 1e-3,
            validation_fraction: 0.1,
            patience: 20,
            ..Self::study()
        }
    }
}

/// Losses after one epoch, all on z-scored rewards.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct EpochLoss {
    /// 1-based epoch.
    pub epoch: usize,
    /// Mean training loss over the epoch's steps, per trajectory.
    pub train: f64,
    /// MSE on the validation share of the training trajectories (NaN without one).
    pub validation: f64,
    /// MSE on the evaluation (held-out) set after the epoch; never used to choose anything.
    pub eval: f64,
}

/// A trained head and how training went.
pub struct Trained {
    /// The head (its metadata filled but for `clip_fingerprint`, `num_frames` and `extra`,
    /// which the caller knows).
    pub head: RewardHead,
    /// Per-epoch losses.
    pub epochs: Vec<EpochLoss>,
    /// The epoch whose weights the head has: the best validation epoch, or the last.
    pub best_epoch: usize,
    /// Training trajectories fitted (the rest of the training split validated).
    pub fitted: usize,
    /// Training trajectories held back for validation.
    pub validated: usize,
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

/// Splits `0..n` into fitted and validation indices: a seeded shuffle, `fraction` of them (at
/// least one when `fraction > 0`) validated, at least two fitted.
fn validation_split(n: usize, fraction: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
    let mut order: Vec<usize> = (0..n).collect();
    if fraction <= 0.0 {
        return (order, Vec::new());
    }
    order.shuffle(&mut StdRng::seed_from_u64(seed ^ 0x7a11_da7e));
    let wanted = ((n as f64) * fraction).round().max(1.0) as usize;
    let held = wanted.min(n.saturating_sub(2));
    let validation = order.split_off(n - held);
    (order, validation)
}

/// The trained network: an optional attention block, then the MLP.
struct Model {
    attention: Option<AttentionModel>,
    mlp: Mlp,
}

impl Model {
    /// Seeded initial weights; the MLP is drawn first, so mean-pooled heads are what they were
    /// before attention existed.
    fn new(
        pooling: &Pooling,
        row: usize,
        hidden: usize,
        rng: &mut StdRng,
    ) -> Result<Self, TrainError> {
        match pooling {
            Pooling::Mean => Ok(Self {
                attention: None,
                mlp: Mlp::new(row, hidden, rng)?,
            }),
            Pooling::Attention(c) => {
                let shape = c.shape();
                if row != shape.input_len() {
                    return Err(TrainError::Data(format!(
                        "rows of {row} values do not hold {} tokens and an instruction of {}",
                        shape.positions, shape.embedding_dim
                    )));
                }
                let mlp = Mlp::new(shape.width + shape.embedding_dim, hidden, rng)?;
                Ok(Self {
                    attention: Some(AttentionModel::new(shape, rng)?),
                    mlp,
                })
            }
        }
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let Some(attn) = &self.attention else {
            return self.mlp.forward(x);
        };
        let s = attn.shape();
        let b = x.dim(0)?;
        let tokens = x.narrow(1, 0, s.positions * s.embedding_dim)?.reshape((
            b,
            s.positions,
            s.embedding_dim,
        ))?;
        let instruction = x.narrow(1, s.positions * s.embedding_dim, s.embedding_dim)?;
        let z = Tensor::cat(&[&attn.pool(&tokens)?, &instruction], 1)?;
        self.mlp.forward(&z)
    }

    fn vars(&self) -> Vec<Var> {
        let mut v = self.mlp.vars();
        if let Some(a) = &self.attention {
            v.extend(a.vars().iter().cloned());
        }
        v
    }

    /// A copy of the weights as they are now.
    fn snapshot(&self) -> candle_core::Result<Vec<Tensor>> {
        self.vars().iter().map(|v| v.as_tensor().copy()).collect()
    }

    /// Puts back weights taken by [`Model::snapshot`].
    fn restore(&self, weights: &[Tensor]) -> candle_core::Result<()> {
        for (var, w) in self.vars().iter().zip(weights) {
            var.set(w)?;
        }
        Ok(())
    }

    /// The weights as a head (metadata but for the pooling and the reward scale left empty).
    fn to_head(&self, mean: f32, std: f32, embedding_dim: usize) -> Result<RewardHead, TrainError> {
        let flat = |v: &Var| -> Result<Vec<f32>, TrainError> {
            Ok(v.as_tensor()
                .flatten_all()?
                .to_dtype(DType::F32)?
                .to_vec1()?)
        };
        let pooling = match &self.attention {
            None => head::Pooling::Mean,
            Some(a) => head::Pooling::Attention(a.to_pool()?),
        };
        Ok(RewardHead {
            meta: HeadMeta {
                num_frames: 0,
                reward_mean: mean,
                reward_std: std,
                embedding_dim,
                clip_fingerprint: String::new(),
                extra: Default::default(),
            },
            pooling,
            hidden: self.mlp.w1.as_tensor().dim(0)?,
            w1: flat(&self.mlp.w1)?,
            b1: flat(&self.mlp.b1)?,
            w2: flat(&self.mlp.w2)?,
            b2: flat(&self.mlp.b2)?[0],
        })
    }
}

fn rows_tensor(rows: &[&[f32]]) -> Result<Tensor, TrainError> {
    let d = rows.first().map_or(0, |r| r.len());
    let flat: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
    Ok(Tensor::from_vec(flat, (rows.len(), d), &Device::Cpu)?)
}

fn mse_on(mlp: &Model, x: &Tensor, y: &Tensor) -> Result<f64, TrainError> {
    let loss = (mlp.forward(x)? - y)?.sqr()?.mean_all()?;
    Ok(loss.to_scalar::<f32>()? as f64)
}

/// Trains a head on `(features, reward)` pairs, reporting losses on `eval` after each epoch.
///
/// With a validation fraction, that share of the training pairs is held back, its loss picks the
/// epoch whose weights are kept, and `patience` epochs without improvement end training.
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
    if !(0.0..1.0).contains(&config.validation_fraction) {
        return Err(TrainError::Data(format!(
            "a validation fraction of {} is not in [0, 1)",
            config.validation_fraction
        )));
    }
    if config.patience > 0 && config.validation_fraction == 0.0 {
        return Err(TrainError::Data(
            "early stopping (a patience) needs a validation fraction above 0".into(),
        ));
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
    let (mut order, held) =
        validation_split(train_x.len(), config.validation_fraction, config.seed);
    let input = train_x[0].len();
    let started = Instant::now();
    let mut rng = StdRng::seed_from_u64(config.seed);
    let mlp = Model::new(&config.pooling, input, config.hidden, &mut rng)?;
    let mut opt = AdamW::new(
        mlp.vars(),
        ParamsAdamW {
            lr: config.lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: config.weight_decay,
        },
    )?;
    let rows = |x: &[Vec<f32>], idx: &mut dyn Iterator<Item = usize>| -> Option<_> {
        let picked: Vec<&[f32]> = idx.map(|i| &x[i][..]).collect();
        (!picked.is_empty()).then(|| rows_tensor(&picked))
    };
    let eval_xt = rows(eval_x, &mut (0..eval_x.len())).transpose()?;
    let eval_yt = Tensor::from_vec(eval_z.clone(), eval_z.len(), &Device::Cpu)?;
    let val_xt = rows(train_x, &mut held.iter().copied()).transpose()?;
    let val_z: Vec<f32> = held.iter().map(|&i| train_z[i]).collect();
    let val_yt = Tensor::from_vec(val_z, held.len(), &Device::Cpu)?;
    let mut epochs = Vec::with_capacity(config.epochs);
    // The best validation epoch so far: its loss, number and weights.
    let mut best: Option<(f64, usize, Vec<Tensor>)> = None;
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
        let loss_on = |x: &Option<Tensor>, y: &Tensor| match x {
            Some(x) => mse_on(&mlp, x, y),
            None => Ok(f64::NAN),
        };
        let e = EpochLoss {
            epoch,
            train: total / order.len() as f64,
            validation: loss_on(&val_xt, &val_yt)?,
            eval: loss_on(&eval_xt, &eval_yt)?,
        };
        on_epoch(&e);
        epochs.push(e);
        if val_xt.is_some() {
            if best.as_ref().is_none_or(|b| e.validation < b.0) {
                best = Some((e.validation, epoch, mlp.snapshot()?));
            }
            let since = epoch - best.as_ref().map_or(epoch, |b| b.1);
            if config.patience > 0 && since >= config.patience {
                break;
            }
        }
    }
    let best_epoch = match &best {
        Some((_, epoch, weights)) => {
            mlp.restore(weights)?;
            *epoch
        }
        None => epochs.len(),
    };
    let seconds = started.elapsed().as_secs_f64();
    let embedding_dim = match &config.pooling {
        Pooling::Mean => input / 2,
        Pooling::Attention(c) => c.embedding_dim,
    };
    let head = mlp.to_head(mean, std, embedding_dim)?;
    Ok(Trained {
        head,
        epochs,
        best_epoch,
        fitted: order.len(),
        validated: held.len(),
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
            ..TrainConfig::study()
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

    fn attention(positions: usize, embedding_dim: usize, width: usize) -> Pooling {
        Pooling::Attention(AttentionConfig {
            width,
            heads: 2,
            layers: 2,
            positions,
            embedding_dim,
        })
    }

    #[test]
    fn the_served_attention_head_computes_what_the_candle_network_computes() {
        let mut rng = StdRng::seed_from_u64(11);
        let (d, positions) = (6, 4);
        let pooling = attention(positions, d, 8);
        let model = Model::new(&pooling, (positions + 1) * d, 16, &mut rng).unwrap();
        // Random weights everywhere, LayerNorms and biases included.
        for v in model.vars() {
            let t = v.as_tensor();
            let n = t.elem_count();
            let r: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
            v.set(&Tensor::from_vec(r, t.shape(), &Device::Cpu).unwrap())
                .unwrap();
        }
        let head = model.to_head(0.0, 1.0, d).unwrap();
        assert_eq!(head.pooling.name(), "attention");
        // Trajectories of 1, 4 and 7 sampled frames, as the server may see them.
        let trajectories: Vec<(Vec<Vec<f32>>, Vec<f32>)> = [1usize, 4, 7, 4]
            .iter()
            .map(|&t| {
                let frame =
                    |rng: &mut StdRng| (0..d).map(|_| rng.random_range(-1.0..1.0)).collect();
                ((0..t).map(|_| frame(&mut rng)).collect(), frame(&mut rng))
            })
            .collect();
        let rows: Vec<Vec<f32>> = trajectories
            .iter()
            .map(|(f, text)| {
                let refs: Vec<&[f32]> = f.iter().map(|x| &x[..]).collect();
                head.input(&refs, text).unwrap()
            })
            .collect();
        let refs: Vec<&[f32]> = rows.iter().map(|r| &r[..]).collect();
        let candle: Vec<f32> = model
            .forward(&rows_tensor(&refs).unwrap())
            .unwrap()
            .to_vec1()
            .unwrap();
        for ((frames, text), want) in trajectories.iter().zip(&candle) {
            let refs: Vec<&[f32]> = frames.iter().map(|x| &x[..]).collect();
            let served = head.score(&refs, text).unwrap();
            assert!(
                (served - want).abs() < 1e-5,
                "served {served}, candle {want}"
            );
        }
        // Through the file, too.
        let back = RewardHead::from_bytes(&head.to_bytes()).unwrap();
        assert_eq!(back, head);
    }

    /// Trajectories of two random frames, in either order; the reward says which order.
    fn order_data(n: usize, seed: u64) -> (Vec<Vec<f32>>, Vec<f32>) {
        let mut rng = StdRng::seed_from_u64(seed);
        let d = 8;
        let mut x = Vec::new();
        let mut y = Vec::new();
        let text = vec![1.0f32; d];
        for i in 0..n {
            let first = if i % 2 == 0 { 1.0 } else { -1.0 };
            let noise = |rng: &mut StdRng| -> Vec<f32> {
                (0..d).map(|_| rng.random_range(-0.3..0.3f32)).collect()
            };
            let (mut a, mut b) = (noise(&mut rng), noise(&mut rng));
            a[0] += first;
            b[0] -= first;
            x.push(reward_server::attention::input(&[&a, &b], &text, 2).unwrap());
            y.push(if first > 0.0 { 1.0 } else { 0.0 });
        }
        (x, y)
    }

    #[test]
    fn an_attention_head_learns_an_order_that_mean_pooling_cannot_see() {
        let (x, y) = order_data(256, 1);
        let (ex, ey) = order_data(64, 2);
        let config = TrainConfig {
            pooling: attention(2, 8, 16),
            epochs: 40,
            lr: 3e-3,
            hidden: 16,
            ..TrainConfig::study()
        };
        let t = train(&x, &y, &ex, &ey, &config, |_| {}).unwrap();
        let pred: Vec<f32> = ex
            .iter()
            .map(|r| t.head.forward(&t.head.features_of(r)))
            .collect();
        let r = super::super::stats::pearson(&pred, &ey).unwrap();
        assert!(r > 0.9, "pearson {r}");
    }

    #[test]
    fn training_is_seeded() {
        let (x, y) = data(64, 3);
        for base in [TrainConfig::study(), TrainConfig::default()] {
            let config = TrainConfig {
                epochs: 2,
                hidden: 8,
                ..base
            };
            let a = train(&x, &y, &x, &y, &config, |_| {}).unwrap();
            let b = train(&x, &y, &x, &y, &config, |_| {}).unwrap();
            assert_eq!(a.head, b.head);
            let other = TrainConfig { seed: 2, ..config };
            assert_ne!(train(&x, &y, &x, &y, &other, |_| {}).unwrap().head, a.head);
        }
    }

    #[test]
    fn the_validation_split_is_seeded_disjoint_and_leaves_two_to_fit() {
        let (fit, held) = validation_split(50, 0.1, 1);
        assert_eq!((fit.len(), held.len()), (45, 5));
        assert_eq!(validation_split(50, 0.1, 1), (fit.clone(), held.clone()));
        let mut all: Vec<usize> = fit.iter().chain(&held).copied().collect();
        all.sort();
        assert_eq!(all, (0..50).collect::<Vec<_>>());
        assert_eq!(validation_split(5, 0.01, 1).1.len(), 1);
        assert_eq!(validation_split(3, 0.9, 1).1.len(), 1);
        assert_eq!(validation_split(8, 0.0, 1), ((0..8).collect(), vec![]));
    }

    #[test]
    fn early_stopping_keeps_the_best_validation_epoch() {
        // Pure noise: a wide head at a large learning rate fits the training pairs and the
        // validation loss turns up, so training stops before its last epoch.
        let mut rng = StdRng::seed_from_u64(9);
        let x: Vec<Vec<f32>> = (0..60)
            .map(|_| (0..16).map(|_| rng.random_range(-1.0..1.0)).collect())
            .collect();
        let y: Vec<f32> = (0..60).map(|_| rng.random_range(0.0..1.0)).collect();
        let config = TrainConfig {
            epochs: 300,
            lr: 1e-2,
            hidden: 64,
            weight_decay: 0.0,
            validation_fraction: 0.25,
            patience: 5,
            ..TrainConfig::default()
        };
        let t = train(&x, &y, &[], &[], &config, |_| {}).unwrap();
        assert!(
            t.epochs.len() < 300,
            "never stopped: {} epochs",
            t.epochs.len()
        );
        assert_eq!((t.fitted, t.validated), (45, 15));
        let best = t
            .epochs
            .iter()
            .min_by(|a, b| a.validation.total_cmp(&b.validation))
            .unwrap();
        assert_eq!(t.best_epoch, best.epoch);
        assert_eq!(t.epochs.len(), best.epoch + 5);
        // The head has the best epoch's weights: its validation MSE is that epoch's.
        let (_, held) = validation_split(60, 0.25, config.seed);
        let mse = held
            .iter()
            .map(|&i| {
                let z = (y[i] - t.head.meta.reward_mean) / t.head.meta.reward_std;
                f64::from(t.head.forward(&x[i]) - z).powi(2)
            })
            .sum::<f64>()
            / held.len() as f64;
        assert!((mse - best.validation).abs() < 1e-4, "{mse} vs {best:?}");
    }

    #[test]
    fn early_stopping_without_a_validation_set_is_refused() {
        let (x, y) = data(8, 4);
        let config = TrainConfig {
            validation_fraction: 0.0,
            ..TrainConfig::default()
        };
        let e = train(&x, &y, &[], &[], &config, |_| {}).err().unwrap();
        assert!(e.to_string().contains("validation fraction"), "{e}");
    }

    #[test]
    fn constant_rewards_are_refused() {
        let x = vec![vec![0.0; 4]; 4];
        let e = train(&x, &[1.0; 4], &[], &[], &TrainConfig::default(), |_| {});
        assert!(e.err().unwrap().to_string().contains("constant"));
    }
}
