//! Order-aware pooling of a trajectory's frames: a small pre-norm transformer over the sampled
//! frame embeddings in time order, as plain Rust over slices.
//!
//! Mean pooling cannot tell "red turning green" from "green turning red": the two trajectories
//! hold the same frames, so their means are equal. An attention head reads the frames as a
//! sequence instead:
//!
//! 1. the sampled frames, L2-normalised, resampled to exactly `positions` tokens with
//!    [`sample_indices`] (the identity when the head's own N frames come in; a 1-frame
//!    trajectory repeats its frame, a longer one is thinned uniformly);
//! 2. `x_p = W_in e_p + b_in + pos_p` (width `d`, learned position embeddings);
//! 3. `layers` pre-norm transformer blocks: `x += Attn(LN(x))` (multi-head self-attention,
//!    `heads` heads, no mask) and `x += FF(LN(x))` (`d -> ffn -> d`, tanh-approximated GELU);
//! 4. a final LayerNorm and the mean over tokens: the pooled vector (width `d`) that the head's
//!    MLP reads in place of the mean-pooled frames, joined with the instruction embedding.
//!
//! Mean over tokens after attention was chosen over a learned query/CLS token: every token's
//! output already mixes the whole sequence with its own position, it needs no extra parameter
//! and it degrades gracefully to a (position-aware) mean. This module is the one forward pass:
//! the server runs it and the trainer's evaluation runs it; the candle model that trains the
//! weights is tested against it (`reward-train`'s `roboreward::attention`).
//!
//! The weights are a flat list of tensors in the fixed order of [`param_specs`], so the file
//! format, this forward pass and the trainer agree on names and shapes in one place.

use crate::recipe::similarity::l2_normalize;
use crate::recipe::trajectory::sample_indices;

/// LayerNorm's epsilon (PyTorch's default).
pub const LN_EPS: f32 = 1e-5;

/// Tensors per transformer layer, in [`param_specs`] order.
pub const LAYER_PARAMS: usize = 12;

/// The sizes of an attention pooling block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AttentionShape {
    /// Size of one CLIP embedding (the tokens' input size).
    pub embedding_dim: usize,
    /// Model width `d` (the pooled vector's size).
    pub width: usize,
    /// Attention heads (divides `width`).
    pub heads: usize,
    /// Transformer layers.
    pub layers: usize,
    /// Hidden width of each feed-forward block.
    pub ffn: usize,
    /// Tokens read (learned position embeddings).
    pub positions: usize,
}

impl AttentionShape {
    /// Why these sizes cannot form a block, if they cannot.
    pub fn check(&self) -> Result<(), String> {
        let s = self;
        if s.embedding_dim == 0 || s.width == 0 || s.heads == 0 || s.ffn == 0 || s.positions == 0 {
            return Err(format!("attention sizes must be positive: {s:?}"));
        }
        if !s.width.is_multiple_of(s.heads) {
            return Err(format!(
                "attention width {} is not a multiple of its {} heads",
                s.width, s.heads
            ));
        }
        if s.layers == 0 || s.layers > 8 || s.positions > 4096 {
            return Err(format!(
                "attention with {} layers and {} positions is outside 1-8 layers, 1-4096 positions",
                s.layers, s.positions
            ));
        }
        Ok(())
    }

    /// The length of an input row from [`input`]: the tokens, then the instruction.
    pub fn input_len(&self) -> usize {
        (self.positions + 1) * self.embedding_dim
    }
}

/// Names and shapes of the block's tensors, in the order they are stored and trained.
///
/// `attn.in_proj.{weight,bias}`, `attn.pos`, then for each layer `l`
/// `attn.layers.l.{ln1.weight, ln1.bias, qkv.weight, qkv.bias, out.weight, out.bias, ln2.weight,
/// ln2.bias, ff1.weight, ff1.bias, ff2.weight, ff2.bias}`, then `attn.ln_f.{weight,bias}`.
/// Linear weights are PyTorch's `[out, in]`; `qkv` stacks the query, key and value rows.
pub fn param_specs(s: &AttentionShape) -> Vec<(String, Vec<usize>)> {
    let (d, f) = (s.width, s.ffn);
    let mut out = vec![
        ("attn.in_proj.weight".to_string(), vec![d, s.embedding_dim]),
        ("attn.in_proj.bias".to_string(), vec![d]),
        ("attn.pos".to_string(), vec![s.positions, d]),
    ];
    for l in 0..s.layers {
        for (name, shape) in [
            ("ln1.weight", vec![d]),
            ("ln1.bias", vec![d]),
            ("qkv.weight", vec![3 * d, d]),
            ("qkv.bias", vec![3 * d]),
            ("out.weight", vec![d, d]),
            ("out.bias", vec![d]),
            ("ln2.weight", vec![d]),
            ("ln2.bias", vec![d]),
            ("ff1.weight", vec![f, d]),
            ("ff1.bias", vec![f]),
            ("ff2.weight", vec![d, f]),
            ("ff2.bias", vec![d]),
        ] {
            out.push((format!("attn.layers.{l}.{name}"), shape));
        }
    }
    out.push(("attn.ln_f.weight".to_string(), vec![d]));
    out.push(("attn.ln_f.bias".to_string(), vec![d]));
    out
}

/// The input row of an attention head: `positions` normalised frame tokens (resampled with
/// [`sample_indices`]), then the normalised instruction; `None` without frames.
///
/// The trainer builds its rows with this function and the served forward pass reads the same
/// row, so both see the same tokens.
pub fn input(frames: &[&[f32]], instruction: &[f32], positions: usize) -> Option<Vec<f32>> {
    if frames.is_empty() {
        return None;
    }
    let d = instruction.len();
    let mut row = Vec::with_capacity((positions + 1) * d);
    for i in sample_indices(frames.len(), positions) {
        assert_eq!(
            frames[i].len(),
            d,
            "frame and instruction embeddings differ in size"
        );
        let start = row.len();
        row.extend_from_slice(frames[i]);
        l2_normalize(&mut row[start..]);
    }
    let start = row.len();
    row.extend_from_slice(instruction);
    l2_normalize(&mut row[start..]);
    Some(row)
}

/// The trained attention pooling block.
#[derive(Debug, Clone, PartialEq)]
pub struct AttentionPool {
    /// Its sizes.
    pub shape: AttentionShape,
    /// Its tensors, row-major, in [`param_specs`] order.
    pub params: Vec<Vec<f32>>,
}

impl AttentionPool {
    /// A block from tensors in [`param_specs`] order; the error names a tensor of the wrong size.
    pub fn new(shape: AttentionShape, params: Vec<Vec<f32>>) -> Result<Self, String> {
        shape.check()?;
        let specs = param_specs(&shape);
        if specs.len() != params.len() {
            return Err(format!(
                "{} attention tensors, {} expected",
                params.len(),
                specs.len()
            ));
        }
        for ((name, dims), p) in specs.iter().zip(&params) {
            if dims.iter().product::<usize>() != p.len() {
                return Err(format!(
                    "tensor {name:?} has {} values, its shape {dims:?} needs {}",
                    p.len(),
                    dims.iter().product::<usize>()
                ));
            }
        }
        Ok(Self { shape, params })
    }

    /// Number of weights in the block.
    pub fn parameter_count(&self) -> usize {
        self.params.iter().map(Vec::len).sum()
    }

    /// The features an MLP reads: the pooled tokens of `row` (from [`input`]), then its
    /// instruction part.
    pub fn features(&self, row: &[f32]) -> Vec<f32> {
        let s = &self.shape;
        assert_eq!(
            row.len(),
            s.input_len(),
            "attention input has the wrong size"
        );
        let (tokens, instruction) = row.split_at(s.positions * s.embedding_dim);
        let mut z = self.pool(tokens);
        z.extend_from_slice(instruction);
        z
    }

    /// The pooled vector (width `d`) of `positions` tokens of `embedding_dim` values each.
    pub fn pool(&self, tokens: &[f32]) -> Vec<f32> {
        let s = &self.shape;
        let (p_n, d) = (s.positions, s.width);
        let p = &self.params;
        let mut x: Vec<f32> = Vec::with_capacity(p_n * d);
        for (t, token) in tokens.chunks_exact(s.embedding_dim).enumerate() {
            let mut h = linear(&p[0], &p[1], token);
            h.iter_mut()
                .zip(&p[2][t * d..(t + 1) * d])
                .for_each(|(a, b)| *a += b);
            x.extend(h);
        }
        for l in 0..s.layers {
            let w = &p[3 + l * LAYER_PARAMS..3 + (l + 1) * LAYER_PARAMS];
            let h = layer_norm_rows(&x, d, &w[0], &w[1]);
            let attended = self.attend(&h, &w[2], &w[3]);
            for (xr, ar) in x.chunks_exact_mut(d).zip(attended.chunks_exact(d)) {
                let o = linear(&w[4], &w[5], ar);
                xr.iter_mut().zip(&o).for_each(|(a, b)| *a += b);
            }
            let h = layer_norm_rows(&x, d, &w[6], &w[7]);
            for (xr, hr) in x.chunks_exact_mut(d).zip(h.chunks_exact(d)) {
                let mut f = linear(&w[8], &w[9], hr);
                f.iter_mut().for_each(|v| *v = gelu(*v));
                let o = linear(&w[10], &w[11], &f);
                xr.iter_mut().zip(&o).for_each(|(a, b)| *a += b);
            }
        }
        let n = p.len();
        let y = layer_norm_rows(&x, d, &p[n - 2], &p[n - 1]);
        let mut pooled = vec![0.0f32; d];
        for row in y.chunks_exact(d) {
            pooled.iter_mut().zip(row).for_each(|(a, b)| *a += b);
        }
        pooled.iter_mut().for_each(|v| *v /= p_n as f32);
        pooled
    }

    /// Multi-head self-attention of `h` ([positions, d]) before the output projection.
    fn attend(&self, h: &[f32], qkv_w: &[f32], qkv_b: &[f32]) -> Vec<f32> {
        let (p_n, d, heads) = (self.shape.positions, self.shape.width, self.shape.heads);
        let dh = d / heads;
        let qkv: Vec<Vec<f32>> = h.chunks_exact(d).map(|r| linear(qkv_w, qkv_b, r)).collect();
        let scale = 1.0 / (dh as f32).sqrt();
        let mut out = vec![0.0f32; p_n * d];
        let mut scores = vec![0.0f32; p_n];
        for head in 0..heads {
            let (q0, k0, v0) = (head * dh, d + head * dh, 2 * d + head * dh);
            for i in 0..p_n {
                let q = &qkv[i][q0..q0 + dh];
                for (j, s) in scores.iter_mut().enumerate() {
                    let k = &qkv[j][k0..k0 + dh];
                    *s = q.iter().zip(k).map(|(a, b)| a * b).sum::<f32>() * scale;
                }
                let max = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                scores.iter_mut().for_each(|s| *s = (*s - max).exp());
                let sum: f32 = scores.iter().sum();
                let o = &mut out[i * d + head * dh..i * d + (head + 1) * dh];
                for (j, &s) in scores.iter().enumerate() {
                    let v = &qkv[j][v0..v0 + dh];
                    o.iter_mut().zip(v).for_each(|(a, b)| *a += s / sum * b);
                }
            }
        }
        out
    }
}

/// `w x + b` for a row-major `w` of `[b.len(), x.len()]`.
fn linear(w: &[f32], b: &[f32], x: &[f32]) -> Vec<f32> {
    w.chunks_exact(x.len())
        .zip(b)
        .map(|(row, bias)| bias + row.iter().zip(x).map(|(a, c)| a * c).sum::<f32>())
        .collect()
}

/// LayerNorm of each `d`-value row of `x` (biased variance, [`LN_EPS`]), scaled and shifted.
fn layer_norm_rows(x: &[f32], d: usize, weight: &[f32], bias: &[f32]) -> Vec<f32> {
    let mut out = Vec::with_capacity(x.len());
    for row in x.chunks_exact(d) {
        let mean = row.iter().sum::<f32>() / d as f32;
        let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / d as f32;
        let inv = 1.0 / (var + LN_EPS).sqrt();
        out.extend(
            row.iter()
                .zip(weight.iter().zip(bias))
                .map(|(v, (w, b))| (v - mean) * inv * w + b),
        );
    }
    out
}

/// GELU, tanh approximation (candle's `gelu`, PyTorch's `approximate="tanh"`).
fn gelu(x: f32) -> f32 {
    const SQRT_TWO_OVER_PI: f32 = 0.797_884_6;
    0.5 * x * (1.0 + (SQRT_TWO_OVER_PI * x * (1.0 + 0.044715 * x * x)).tanh())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic pseudo-random values in [-1, 1) (no RNG crate in the server).
    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    fn block(positions: usize) -> AttentionPool {
        let shape = AttentionShape {
            embedding_dim: 4,
            width: 8,
            heads: 2,
            layers: 2,
            ffn: 16,
            positions,
        };
        let params = param_specs(&shape)
            .iter()
            .enumerate()
            .map(|(k, (_, dims))| values(dims.iter().product(), k as u64))
            .collect();
        AttentionPool::new(shape, params).unwrap()
    }

    #[test]
    fn the_input_resamples_frames_to_the_heads_positions_and_normalises_them() {
        let frames: Vec<Vec<f32>> = (0..5).map(|i| vec![i as f32 + 1.0, 0.0]).collect();
        let refs: Vec<&[f32]> = frames.iter().map(|f| &f[..]).collect();
        let row = input(&refs, &[0.0, 3.0], 3).unwrap();
        // Frames 0, 2 and 4, each normalised to [1, 0], then the instruction [0, 1].
        assert_eq!(row, vec![1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 1.0]);
        assert_eq!(input(&refs[..1], &[0.0, 3.0], 3).unwrap().len(), 8);
        assert!(input(&[], &[0.0, 1.0], 3).is_none());
    }

    #[test]
    fn pooling_depends_on_frame_order_where_a_mean_cannot() {
        let pool = block(3);
        let (a, b, c) = (
            [1.0f32, 0.0, 0.0, 0.0],
            [0.0f32, 1.0, 0.0, 0.0],
            [0.0f32, 0.0, 1.0, 0.0],
        );
        let forward = input(&[&a, &b, &c], &a, 3).unwrap();
        let backward = input(&[&c, &b, &a], &a, 3).unwrap();
        let (zf, zb) = (pool.features(&forward), pool.features(&backward));
        assert_eq!(zf.len(), 8 + 4);
        let diff: f32 = zf.iter().zip(&zb).map(|(x, y)| (x - y).abs()).sum();
        assert!(diff > 1e-3, "order made no difference: {zf:?}");
        // The same sequence gives the same output.
        assert_eq!(pool.features(&forward), zf);
    }

    #[test]
    fn a_block_with_a_wrong_tensor_size_or_shape_is_refused() {
        let good = block(2);
        let mut params = good.params.clone();
        params[2].pop();
        let e = AttentionPool::new(good.shape, params).unwrap_err();
        assert!(e.contains("attn.pos"), "{e}");
        let odd = AttentionShape {
            heads: 3,
            ..good.shape
        };
        assert!(
            AttentionPool::new(odd, good.params.clone())
                .unwrap_err()
                .contains("multiple")
        );
        assert_eq!(
            good.parameter_count(),
            param_specs(&good.shape)
                .iter()
                .map(|(_, d)| d.iter().product::<usize>())
                .sum::<usize>()
        );
    }

    #[test]
    fn layer_norm_and_gelu_match_their_definitions() {
        let y = layer_norm_rows(&[1.0, 3.0], 2, &[1.0, 2.0], &[0.0, 0.5]);
        let inv = 1.0 / (1.0f32 + LN_EPS).sqrt();
        assert!((y[0] + inv).abs() < 1e-6 && (y[1] - (2.0 * inv + 0.5)).abs() < 1e-6);
        assert_eq!(gelu(0.0), 0.0);
        assert!((gelu(1.0) - 0.841_192).abs() < 1e-5);
        assert!(gelu(-6.0).abs() < 1e-6);
    }
}
