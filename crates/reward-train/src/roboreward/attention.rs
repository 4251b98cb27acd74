//! The attention pooling block in candle, so that it can be trained; the server never runs this.
//!
//! It is the same computation as [`reward_server::attention::AttentionPool::pool`] (plain Rust,
//! the served forward pass), written with candle's differentiable tensor ops, over a batch. Its
//! tensors are the [`param_specs`] list in that order, so a trained block becomes an
//! [`AttentionPool`] by copying them out, and a test checks the two forward passes agree to 1e-5
//! on random weights: the served head is the trained head, with no skew.

use candle_core::{D, Device, Tensor, Var};
use rand::{Rng, rngs::StdRng};
use serde::Serialize;

use reward_server::attention::{AttentionPool, AttentionShape, LAYER_PARAMS, LN_EPS, param_specs};

/// Sizes of an attention block chosen on the command line (the rest comes from the data).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct AttentionConfig {
    /// Model width `d`.
    pub width: usize,
    /// Attention heads.
    pub heads: usize,
    /// Transformer layers.
    pub layers: usize,
    /// Tokens read: the frames per trajectory (the longest trajectory when training on all).
    pub positions: usize,
    /// Size of one CLIP embedding.
    pub embedding_dim: usize,
}

impl AttentionConfig {
    /// The block's full shape (feed-forward width 4d, as in most transformers).
    pub fn shape(&self) -> AttentionShape {
        AttentionShape {
            embedding_dim: self.embedding_dim,
            width: self.width,
            heads: self.heads,
            layers: self.layers,
            ffn: 4 * self.width,
            positions: self.positions,
        }
    }
}

/// The trainable attention block.
pub struct AttentionModel {
    shape: AttentionShape,
    vars: Vec<Var>,
}

impl AttentionModel {
    /// A block with PyTorch-like initial weights from `rng`: linear weights uniform in
    /// ±1/sqrt(fan_in), biases 0, LayerNorms the identity, position embeddings uniform in ±0.1.
    pub fn new(shape: AttentionShape, rng: &mut StdRng) -> candle_core::Result<Self> {
        shape.check().map_err(candle_core::Error::msg)?;
        let params = param_specs(&shape)
            .into_iter()
            .map(|(name, dims)| {
                let n: usize = dims.iter().product();
                let last = name.rsplit('.').next().unwrap_or("");
                if name == "attn.pos" {
                    (0..n).map(|_| rng.random_range(-0.1..0.1f32)).collect()
                } else if name.contains("ln") {
                    vec![if last == "weight" { 1.0 } else { 0.0 }; n]
                } else if last == "weight" {
                    let bound = 1.0 / (dims[1] as f32).sqrt();
                    (0..n).map(|_| rng.random_range(-bound..bound)).collect()
                } else {
                    vec![0.0; n]
                }
            })
            .collect();
        Self::from_params(shape, params)
    }

    /// A block holding `pool`'s weights.
    pub fn from_pool(pool: &AttentionPool) -> candle_core::Result<Self> {
        Self::from_params(pool.shape, pool.params.clone())
    }

    fn from_params(shape: AttentionShape, params: Vec<Vec<f32>>) -> candle_core::Result<Self> {
        let vars = param_specs(&shape)
            .into_iter()
            .zip(params)
            .map(|((_, dims), p)| Var::from_tensor(&Tensor::from_vec(p, dims, &Device::Cpu)?))
            .collect::<candle_core::Result<_>>()?;
        Ok(Self { shape, vars })
    }

    /// Its sizes.
    pub fn shape(&self) -> AttentionShape {
        self.shape
    }

    /// Its variables, in [`param_specs`] order.
    pub fn vars(&self) -> &[Var] {
        &self.vars
    }

    /// The weights as they are now, as the served block.
    pub fn to_pool(&self) -> candle_core::Result<AttentionPool> {
        let params = self
            .vars
            .iter()
            .map(|v| v.as_tensor().flatten_all()?.to_vec1::<f32>())
            .collect::<candle_core::Result<_>>()?;
        AttentionPool::new(self.shape, params).map_err(candle_core::Error::msg)
    }

    /// The pooled vectors `[B, d]` of a batch of token sequences `[B, positions, D]`.
    pub fn pool(&self, tokens: &Tensor) -> candle_core::Result<Tensor> {
        let p = |k: usize| self.vars[k].as_tensor();
        let mut x = linear(tokens, p(0), p(1))?.broadcast_add(p(2))?;
        for l in 0..self.shape.layers {
            let w = |k: usize| p(3 + l * LAYER_PARAMS + k);
            let h = candle_nn::ops::layer_norm_slow(&x, w(0), w(1), LN_EPS)?;
            let attended = self.attend(&h, w(2), w(3))?;
            x = (x + linear(&attended, w(4), w(5))?)?;
            let h = candle_nn::ops::layer_norm_slow(&x, w(6), w(7), LN_EPS)?;
            let f = linear(&linear(&h, w(8), w(9))?.gelu()?, w(10), w(11))?;
            x = (x + f)?;
        }
        let n = self.vars.len();
        candle_nn::ops::layer_norm_slow(&x, p(n - 2), p(n - 1), LN_EPS)?.mean(1)
    }

    /// Multi-head self-attention of `h` `[B, P, d]`, before the output projection.
    fn attend(&self, h: &Tensor, qkv_w: &Tensor, qkv_b: &Tensor) -> candle_core::Result<Tensor> {
        let (b, positions, d) = h.dims3()?;
        let heads = self.shape.heads;
        let dh = d / heads;
        let qkv = linear(h, qkv_w, qkv_b)?;
        let split = |k: usize| -> candle_core::Result<Tensor> {
            qkv.narrow(2, k * d, d)?
                .reshape((b, positions, heads, dh))?
                .transpose(1, 2)?
                .contiguous()
        };
        let (q, k, v) = (split(0)?, split(1)?, split(2)?);
        let scores = (q.matmul(&k.t()?.contiguous()?)? / (dh as f64).sqrt())?;
        let weights = candle_nn::ops::softmax(&scores, D::Minus1)?;
        weights
            .matmul(&v)?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b, positions, d))
    }
}

/// `x w^T + b` over the last dimension of a `[B, P, in]` tensor.
fn linear(x: &Tensor, w: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    let (batch, positions, input) = x.dims3()?;
    let out = w.dim(0)?;
    x.reshape((batch * positions, input))?
        .matmul(&w.t()?)?
        .broadcast_add(b)?
        .reshape((batch, positions, out))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use reward_server::attention::input;

    /// A block whose every weight is random (LayerNorms included), so no term hides.
    fn random_pool(shape: AttentionShape, seed: u64) -> AttentionPool {
        let mut rng = StdRng::seed_from_u64(seed);
        let params = param_specs(&shape)
            .iter()
            .map(|(_, dims)| {
                (0..dims.iter().product::<usize>())
                    .map(|_| rng.random_range(-1.0..1.0f32))
                    .collect()
            })
            .collect();
        AttentionPool::new(shape, params).unwrap()
    }

    #[test]
    fn the_candle_block_pools_like_the_served_plain_rust_block() {
        let shape = AttentionShape {
            embedding_dim: 16,
            width: 32,
            heads: 4,
            layers: 2,
            ffn: 64,
            positions: 5,
        };
        let pool = random_pool(shape, 7);
        let model = AttentionModel::from_pool(&pool).unwrap();
        let mut rng = StdRng::seed_from_u64(8);
        // Trajectories of 1, 3, 5 and 9 frames: repeated, exact and thinned.
        let rows: Vec<Vec<f32>> = [1usize, 3, 5, 9]
            .iter()
            .map(|&t| {
                let frames: Vec<Vec<f32>> = (0..t)
                    .map(|_| (0..16).map(|_| rng.random_range(-1.0..1.0f32)).collect())
                    .collect();
                let refs: Vec<&[f32]> = frames.iter().map(|f| &f[..]).collect();
                let text: Vec<f32> = (0..16).map(|_| rng.random_range(-1.0..1.0f32)).collect();
                input(&refs, &text, shape.positions).unwrap()
            })
            .collect();
        let tokens: Vec<f32> = rows
            .iter()
            .flat_map(|r| r[..5 * 16].iter().copied())
            .collect();
        let batch = Tensor::from_vec(tokens, (4, 5, 16), &Device::Cpu).unwrap();
        let pooled: Vec<Vec<f32>> = model.pool(&batch).unwrap().to_vec2().unwrap();
        for (row, got) in rows.iter().zip(&pooled) {
            let want = pool.pool(&row[..5 * 16]);
            for (a, b) in want.iter().zip(got) {
                assert!((a - b).abs() < 1e-5, "served {a}, candle {b}");
            }
        }
        assert_eq!(model.to_pool().unwrap(), pool);
    }
}
