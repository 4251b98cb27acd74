//! The RoboReward trajectory recipe's pure parts: which frames to sample, how to pool their
//! embeddings, and the feature vector a reward head reads.
//!
//! Training-serving skew is the classic bug of learned rewards, so the server's `ScoreTrajectory`
//! and the `reward-head` trainer both build a head's input with [`features`] over frames chosen by
//! [`sample_indices`]; nothing else computes it.

use crate::recipe::similarity::{ensemble, l2_normalize};

/// Frames sampled from each trajectory when nothing else is said (the study's N).
pub const DEFAULT_FRAMES: usize = 8;

/// Indices of `n` frames taken uniformly from a trajectory of `total` frames.
///
/// Index `i` is `round(i * (total - 1) / (n - 1))`, so the first and the last frame are always in
/// and frames repeat when `total < n`. `n = 0` means every frame; `n = 1` takes the last frame
/// (the outcome). A trajectory without frames has no indices.
pub fn sample_indices(total: usize, n: usize) -> Vec<usize> {
    if total == 0 {
        return Vec::new();
    }
    match n {
        0 => (0..total).collect(),
        1 => vec![total - 1],
        _ => {
            let (span, steps) = (total - 1, n - 1);
            // round(i * span / steps), halves rounded up, in exact integer arithmetic.
            (0..n)
                .map(|i| (2 * i * span + steps) / (2 * steps))
                .collect()
        }
    }
}

/// The frames [`sample_indices`] picks, each once, increasing: the ones to decode and embed.
pub fn distinct_indices(total: usize, n: usize) -> Vec<usize> {
    let mut idx = sample_indices(total, n);
    idx.dedup();
    idx
}

/// How many frames a request samples from each trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum FrameCount {
    /// The head's own number (what it was trained on).
    HeadDefault,
    /// Every frame.
    All,
    /// This many, uniformly (at least one).
    Uniform(usize),
}

impl FrameCount {
    /// The `n` of [`sample_indices`] for a head trained on `head_n` frames (0 there is all).
    pub(crate) fn resolve(self, head_n: usize) -> usize {
        match self {
            Self::HeadDefault => head_n,
            Self::All => 0,
            Self::Uniform(n) => n,
        }
    }
}

/// Which frames of a batch of trajectories to embed, and how each trajectory reads them back.
///
/// Sampling repeats frames of short trajectories; each distinct frame is embedded once, so
/// `frames` lists them (trajectory, frame) in order and `picks[t]` is trajectory `t`'s sampled
/// sequence as positions into `frames`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct FramePlan {
    /// The distinct frames to embed, as (trajectory, frame index), trajectory by trajectory.
    pub frames: Vec<(usize, usize)>,
    /// Each trajectory's sampled frames, repeats included, as positions into `frames`.
    pub picks: Vec<Vec<usize>>,
}

impl FramePlan {
    /// The plan for trajectories of `lengths` frames, `n` sampled from each ([`sample_indices`]).
    pub(crate) fn new(lengths: impl IntoIterator<Item = usize>, n: usize) -> Self {
        let mut frames = Vec::new();
        let mut picks = Vec::new();
        for (t, total) in lengths.into_iter().enumerate() {
            let distinct = distinct_indices(total, n);
            let base = frames.len();
            frames.extend(distinct.iter().map(|&f| (t, f)));
            picks.push(
                sample_indices(total, n)
                    .iter()
                    .map(|f| base + distinct.binary_search(f).expect("a sampled frame"))
                    .collect(),
            );
        }
        Self { frames, picks }
    }
}

/// The pooled, L2-normalised mean of frame embeddings (each normalised first); `None` when empty.
///
/// It is the same normalised mean as prompt ensembling ([`ensemble`]), over frames.
pub(crate) fn pool_mean<'a>(frames: impl IntoIterator<Item = &'a [f32]>) -> Option<Vec<f32>> {
    ensemble(frames)
}

/// A head's input `[z_v ; z_l]`: the pooled frames, then the normalised instruction embedding.
///
/// `frames` are the embeddings of the sampled frames, repeats included. Returns `None` when there
/// are no frames.
pub fn features<'a>(
    frames: impl IntoIterator<Item = &'a [f32]>,
    instruction: &[f32],
) -> Option<Vec<f32>> {
    let mut z = pool_mean(frames)?;
    assert_eq!(
        z.len(),
        instruction.len(),
        "frame and instruction embeddings differ in size"
    );
    let mut l = instruction.to_vec();
    l2_normalize(&mut l);
    z.extend_from_slice(&l);
    Some(z)
}

/// The zero-shot "CLIP baseline" score of a trajectory: cos(z_v, z_l) of its [`features`].
pub fn zero_shot(features: &[f32]) -> f32 {
    let d = features.len() / 2;
    crate::recipe::similarity::dot(&features[..d], &features[d..])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_plan_embeds_each_frame_once_and_reads_repeats_back() {
        // A 3-frame trajectory sampled at 5 repeats frames; a 9-frame one does not.
        let plan = FramePlan::new([3, 9], 5);
        assert_eq!(&plan.frames[..3], &[(0, 0), (0, 1), (0, 2)]);
        assert_eq!(&plan.frames[3..], &[(1, 0), (1, 2), (1, 4), (1, 6), (1, 8)]);
        let read = |t: usize| -> Vec<(usize, usize)> {
            plan.picks[t].iter().map(|&p| plan.frames[p]).collect()
        };
        let sampled = |t: usize, total| -> Vec<(usize, usize)> {
            sample_indices(total, 5)
                .into_iter()
                .map(|f| (t, f))
                .collect()
        };
        assert_eq!(read(0), sampled(0, 3));
        assert_eq!(read(1), sampled(1, 9));
        assert_eq!(
            FramePlan::new([4], FrameCount::All.resolve(8)).picks,
            [vec![0, 1, 2, 3]]
        );
        assert_eq!(FrameCount::HeadDefault.resolve(8), 8);
    }

    #[test]
    fn first_and_last_frames_are_always_sampled() {
        assert_eq!(sample_indices(30, 8), vec![0, 4, 8, 12, 17, 21, 25, 29]);
        assert_eq!(sample_indices(30, 4), vec![0, 10, 19, 29]);
        assert_eq!(sample_indices(9, 5), vec![0, 2, 4, 6, 8]);
        for total in 2..50 {
            for n in 2..12 {
                let idx = sample_indices(total, n);
                assert_eq!(idx.len(), n);
                assert_eq!((idx[0], idx[n - 1]), (0, total - 1), "T={total} N={n}");
                assert!(idx.windows(2).all(|w| w[0] <= w[1]));
            }
        }
    }

    #[test]
    fn short_trajectories_repeat_frames_and_edge_cases_hold() {
        assert_eq!(sample_indices(3, 8), vec![0, 0, 1, 1, 1, 1, 2, 2]);
        assert_eq!(sample_indices(1, 8), vec![0; 8]);
        assert_eq!(sample_indices(0, 8), Vec::<usize>::new());
        assert_eq!(sample_indices(5, 0), vec![0, 1, 2, 3, 4]);
        assert_eq!(sample_indices(5, 1), vec![4]);
        // Halves round up: 1 * 3 / 2 = 1.5 -> 2.
        assert_eq!(sample_indices(4, 3), vec![0, 2, 3]);
        assert_eq!(distinct_indices(3, 8), vec![0, 1, 2]);
        assert_eq!(distinct_indices(30, 4), vec![0, 10, 19, 29]);
    }

    #[test]
    fn pooling_normalises_each_frame_then_the_mean() {
        let a = [3.0f32, 0.0];
        let b = [0.0f32, 0.5];
        let p = pool_mean([&a[..], &b[..]]).unwrap();
        let h = std::f32::consts::FRAC_1_SQRT_2;
        assert!((p[0] - h).abs() < 1e-6 && (p[1] - h).abs() < 1e-6, "{p:?}");
        // A repeated frame counts as often as it was sampled.
        let p = pool_mean([&a[..], &a[..], &b[..]]).unwrap();
        let n = (4.0f32 + 1.0).sqrt();
        assert!((p[0] - 2.0 / n).abs() < 1e-6 && (p[1] - 1.0 / n).abs() < 1e-6);
        assert!(pool_mean(std::iter::empty()).is_none());
    }

    #[test]
    fn features_join_pooled_frames_and_instruction() {
        let frames = [[1.0f32, 0.0], [1.0, 0.0]];
        let z = features(frames.iter().map(|f| &f[..]), &[0.0, 2.0]).unwrap();
        assert_eq!(z, vec![1.0, 0.0, 0.0, 1.0]);
        assert_eq!(zero_shot(&z), 0.0);
        let z = features([&[0.6f32, 0.8][..]], &[3.0, 4.0]).unwrap();
        assert!((zero_shot(&z) - 1.0).abs() < 1e-6);
    }
}
