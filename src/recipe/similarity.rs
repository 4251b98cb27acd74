//! Reward math of the CLIP Snake recipe, as plain functions over slices.
//!
//! Everything here is model-free so it can be unit-tested by hand: cosine similarity of normalised
//! embeddings, the linear scaling `(s - low) / (high - low) - 1`, prompt ensembling (average of
//! normalised embeddings, re-normalised) and the VLM-RM goal-baseline reward.

/// Default similarity that maps to reward -1.
pub(crate) const DEFAULT_LOW: f32 = 0.2;
/// Default similarity that maps to reward 0.
pub(crate) const DEFAULT_HIGH: f32 = 0.4;

/// Scales `v` to unit L2 norm in place; an all-zero vector stays zero.
pub(crate) fn l2_normalize(v: &mut [f32]) {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm > 0.0 {
        v.iter_mut().for_each(|x| *x /= norm);
    }
}

/// Dot product of two equally long vectors: the cosine when both are normalised.
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Cosine similarity of two vectors of any norm (0 when either is zero).
#[cfg(test)]
pub(crate) fn cosine(a: &[f32], b: &[f32]) -> f32 {
    let na = dot(a, a).sqrt();
    let nb = dot(b, b).sqrt();
    if na == 0.0 || nb == 0.0 {
        0.0
    } else {
        dot(a, b) / (na * nb)
    }
}

/// The CLIP Snake reward: `(s - low) / (high - low) - 1`, so `low` maps to -1 and `high` to 0.
pub(crate) fn scaled_reward(similarity: f32, low: f32, high: f32) -> f32 {
    (similarity - low) / (high - low) - 1.0
}

/// Averages normalised embeddings and re-normalises the mean (prompt ensembling).
///
/// Each input is normalised first, so callers may pass raw rows. Returns `None` for no input.
pub fn ensemble<'a, I>(embeddings: I) -> Option<Vec<f32>>
where
    I: IntoIterator<Item = &'a [f32]>,
{
    let mut sum: Option<Vec<f32>> = None;
    for e in embeddings {
        let mut row = e.to_vec();
        l2_normalize(&mut row);
        match &mut sum {
            None => sum = Some(row),
            Some(s) => s.iter_mut().zip(&row).for_each(|(a, b)| *a += b),
        }
    }
    let mut mean = sum?;
    l2_normalize(&mut mean);
    Some(mean)
}

/// The VLM-RM goal-baseline reward over normalised embeddings.
///
/// With `d = goal - baseline` and `P = alpha * d d^T / |d|^2 + (1 - alpha) I`, the reward of image
/// embedding `x` is `1 - 0.5 * |(x - goal) P|^2`. With `alpha = 0` it equals the cosine
/// similarity `x . goal` for unit vectors. When goal and baseline coincide the projection is the
/// identity's `(1 - alpha)` part alone.
pub struct GoalBaseline {
    goal: Vec<f32>,
    /// Unit direction from baseline to goal, or `None` when they coincide.
    direction: Option<Vec<f32>>,
    alpha: f32,
}

impl GoalBaseline {
    /// Builds the projection from goal and baseline embeddings and the strength `alpha` in [0, 1].
    pub fn new(goal: &[f32], baseline: &[f32], alpha: f32) -> Self {
        let mut d: Vec<f32> = goal.iter().zip(baseline).map(|(g, b)| g - b).collect();
        let norm = dot(&d, &d).sqrt();
        let direction = (norm > f32::EPSILON).then(|| {
            l2_normalize(&mut d);
            d
        });
        Self {
            goal: goal.to_vec(),
            direction,
            alpha,
        }
    }

    /// The reward `1 - 0.5 * |(x - g) P|^2` of one normalised image embedding.
    pub fn reward(&self, x: &[f32]) -> f32 {
        let diff: Vec<f32> = x.iter().zip(&self.goal).map(|(a, g)| a - g).collect();
        // P is symmetric: (x - g) P = alpha * ((x - g) . u) u + (1 - alpha) (x - g), u = d / |d|.
        let along = self.direction.as_ref().map_or(0.0, |u| dot(&diff, u));
        let projected_sq: f32 = match &self.direction {
            Some(u) => diff
                .iter()
                .zip(u)
                .map(|(v, ui)| {
                    let p = self.alpha * along * ui + (1.0 - self.alpha) * v;
                    p * p
                })
                .sum(),
            None => (1.0 - self.alpha).powi(2) * dot(&diff, &diff),
        };
        1.0 - 0.5 * projected_sq
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(v: &[f32]) -> Vec<f32> {
        let mut v = v.to_vec();
        l2_normalize(&mut v);
        v
    }

    #[test]
    fn scaling_maps_low_and_high() {
        assert_eq!(scaled_reward(0.2, 0.2, 0.4), -1.0);
        assert!((scaled_reward(0.4, 0.2, 0.4)).abs() < 1e-6);
        // Defaults give r = 5 s - 2.
        let s = 0.31;
        assert!((scaled_reward(s, DEFAULT_LOW, DEFAULT_HIGH) - (5.0 * s - 2.0)).abs() < 1e-6);
    }

    #[test]
    fn cosine_of_known_vectors() {
        assert!((cosine(&[1.0, 0.0], &[0.0, 2.0])).abs() < 1e-7);
        assert!((cosine(&[1.0, 1.0], &[2.0, 2.0]) - 1.0).abs() < 1e-6);
        assert!((cosine(&[1.0, 0.0], &[-3.0, 0.0]) + 1.0).abs() < 1e-6);
        assert_eq!(cosine(&[0.0, 0.0], &[1.0, 0.0]), 0.0);
    }

    #[test]
    fn normalize_gives_unit_norm_and_keeps_zero() {
        let mut v = vec![3.0, 4.0];
        l2_normalize(&mut v);
        assert_eq!(v, vec![0.6, 0.8]);
        let mut z = vec![0.0; 3];
        l2_normalize(&mut z);
        assert_eq!(z, vec![0.0; 3]);
    }

    #[test]
    fn ensemble_averages_normalised_rows() {
        // Rows of different norm count equally once normalised.
        let a = [10.0, 0.0];
        let b = [0.0, 0.5];
        let e = ensemble([&a[..], &b[..]]).unwrap();
        let h = std::f32::consts::FRAC_1_SQRT_2;
        assert!((e[0] - h).abs() < 1e-6 && (e[1] - h).abs() < 1e-6);
        assert!(ensemble(std::iter::empty::<&[f32]>()).is_none());
    }

    #[test]
    fn goal_baseline_alpha_zero_is_cosine() {
        let g = unit(&[1.0, 2.0, 0.5]);
        let b = unit(&[0.3, -1.0, 2.0]);
        let x = unit(&[0.7, 0.1, -0.4]);
        let r = GoalBaseline::new(&g, &b, 0.0).reward(&x);
        // 1 - 0.5 |x - g|^2 = x . g for unit vectors.
        assert!((r - dot(&x, &g)).abs() < 1e-6, "{r} vs {}", dot(&x, &g));
    }

    #[test]
    fn goal_baseline_alpha_one_only_measures_along_direction() {
        let g = [1.0, 0.0];
        let b = [0.0, 1.0];
        let gb = GoalBaseline::new(&g, &b, 1.0);
        // Moving orthogonally to d = (1, -1) costs nothing at alpha = 1.
        let x = [1.5, 0.5];
        assert!((gb.reward(&x) - 1.0).abs() < 1e-6);
        // Moving along d: (x - g) = (-1, 1) projects onto itself, |.|^2 = 2.
        let y = [0.0, 1.0];
        assert!((gb.reward(&y) - 0.0).abs() < 1e-6);
        // Compare with the explicit matrix for an alpha in between.
        let alpha = 0.3;
        let gb = GoalBaseline::new(&g, &b, alpha);
        let d = [1.0f32, -1.0];
        let dd = 2.0f32;
        let v = [0.25f32, -0.75]; // x - g for x = (1.25, -0.75)
        let mut p = [0.0f32; 2];
        for (j, pj) in p.iter_mut().enumerate() {
            for (i, vi) in v.iter().enumerate() {
                let m = alpha * d[i] * d[j] / dd + if i == j { 1.0 - alpha } else { 0.0 };
                *pj += vi * m;
            }
        }
        let expected = 1.0 - 0.5 * (p[0] * p[0] + p[1] * p[1]);
        assert!((gb.reward(&[1.25, -0.75]) - expected).abs() < 1e-6);
    }

    #[test]
    fn goal_equal_to_baseline_does_not_divide_by_zero() {
        let g = unit(&[1.0, 1.0]);
        let r = GoalBaseline::new(&g, &g, 0.5).reward(&g);
        assert!((r - 1.0).abs() < 1e-6);
    }
}
