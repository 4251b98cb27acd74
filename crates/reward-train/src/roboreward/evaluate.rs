//! Held-out evaluation of a reward head: the study's figures, overall and per dataset, plus the
//! zero-shot CLIP baseline (cosine of pooled frames and instruction, no training).

use rand::{SeedableRng, rngs::StdRng, seq::SliceRandom};
use serde::Serialize;

use super::cache::{CacheError, CachedTrajectory};
use super::stats::{auroc, mse, pearson, rmse};
use crate::split::Split;
use reward_server::head::RewardHead;
use reward_server::trajectory::{features, zero_shot};

/// Share of trajectories held out when the manifest fixes no split.
const TEST_FRACTION: f64 = 0.2;

/// Indices of training and test trajectories: the manifest's own split when every trajectory has
/// one, otherwise a seeded 80:20 shuffle by trajectory.
pub fn split(trajectories: &[CachedTrajectory], seed: u64) -> (Vec<usize>, Vec<usize>) {
    if trajectories.iter().all(|t| t.record.split.is_some()) {
        let (train, test): (Vec<usize>, Vec<usize>) = (0..trajectories.len())
            .partition(|&i| trajectories[i].record.split == Some(Split::Train));
        return (train, test);
    }
    let mut order: Vec<usize> = (0..trajectories.len()).collect();
    order.shuffle(&mut StdRng::seed_from_u64(seed ^ 0x5b11_7000));
    let n_test = ((trajectories.len() as f64) * TEST_FRACTION).round() as usize;
    let test = order.split_off(trajectories.len() - n_test);
    (order, test)
}

/// The figures of one set of trajectories.
#[derive(Debug, Clone, Serialize)]
pub struct Metrics {
    /// Trajectories scored.
    pub n: usize,
    /// MSE of the head's output against z-scored rewards.
    pub mse_normalized: f64,
    /// RMSE on the rewards' own scale.
    pub rmse: f64,
    /// Pearson's r of predicted and true rewards.
    pub pearson: Option<f64>,
    /// AUROC of the prediction for success, when successes are labelled with both outcomes.
    pub auroc: Option<f64>,
    /// Pearson's r of the zero-shot CLIP score with the reward.
    pub zero_shot_pearson: Option<f64>,
    /// AUROC of the zero-shot CLIP score for success.
    pub zero_shot_auroc: Option<f64>,
}

/// One trajectory's prediction.
#[derive(Debug, Clone, Serialize)]
pub struct Prediction {
    /// Its manifest line.
    pub line: usize,
    /// The true reward.
    pub reward: f32,
    /// The head's reward.
    pub predicted: f32,
    /// The head's z-scored output.
    pub normalized: f32,
    /// The zero-shot CLIP score.
    pub zero_shot: f32,
}

/// Predictions of `head` with `n` frames for each trajectory of `items`.
fn predict(
    head: &RewardHead,
    items: &[&CachedTrajectory],
    n: usize,
) -> Result<Vec<Prediction>, CacheError> {
    items
        .iter()
        .map(|t| {
            // The served forward pass, whatever the head's pooling.
            let frames = t.sampled(n)?;
            let normalized = head
                .score(&frames, &t.instruction)
                .expect("a trajectory has frames");
            let z = features(frames, &t.instruction).expect("a trajectory has frames");
            Ok(Prediction {
                line: t.record.line,
                reward: t.record.reward,
                predicted: head.denormalize(normalized),
                normalized,
                zero_shot: zero_shot(&z),
            })
        })
        .collect()
}

/// The figures of `predictions` (whose trajectories are `items`, in the same order).
pub fn metrics(
    head: &RewardHead,
    items: &[&CachedTrajectory],
    predictions: &[Prediction],
) -> Metrics {
    let truth: Vec<f32> = predictions.iter().map(|p| p.reward).collect();
    let pred: Vec<f32> = predictions.iter().map(|p| p.predicted).collect();
    let norm_pred: Vec<f32> = predictions.iter().map(|p| p.normalized).collect();
    let norm_truth: Vec<f32> = truth.iter().map(|&r| head.normalize(r)).collect();
    let zs: Vec<f32> = predictions.iter().map(|p| p.zero_shot).collect();
    let labelled: Vec<(usize, bool)> = items
        .iter()
        .enumerate()
        .filter_map(|(i, t)| t.record.success.map(|s| (i, s)))
        .collect();
    let roc = |scores: &[f32]| {
        let s: Vec<f32> = labelled.iter().map(|&(i, _)| scores[i]).collect();
        let l: Vec<bool> = labelled.iter().map(|&(_, l)| l).collect();
        auroc(&s, &l)
    };
    Metrics {
        n: predictions.len(),
        mse_normalized: mse(&norm_pred, &norm_truth),
        rmse: rmse(&pred, &truth),
        pearson: pearson(&pred, &truth),
        auroc: roc(&pred),
        zero_shot_pearson: pearson(&zs, &truth),
        zero_shot_auroc: roc(&zs),
    }
}

/// Figures by dataset name ("all" first), as [`evaluate`] gives them.
pub type Figures = Vec<(String, Metrics)>;

/// Figures for all of `items` ("all") and, when they name several datasets, for each.
pub fn evaluate(
    head: &RewardHead,
    items: &[&CachedTrajectory],
    n: usize,
) -> Result<(Figures, Vec<Prediction>), CacheError> {
    let predictions = predict(head, items, n)?;
    let mut out = vec![("all".to_string(), metrics(head, items, &predictions))];
    let mut names: Vec<&str> = items
        .iter()
        .filter_map(|t| t.record.dataset.as_deref())
        .collect();
    names.sort_unstable();
    names.dedup();
    if names.len() > 1 {
        for name in names {
            let (sub, preds): (Vec<&CachedTrajectory>, Vec<Prediction>) = items
                .iter()
                .zip(&predictions)
                .filter(|(t, _)| t.record.dataset.as_deref() == Some(name))
                .map(|(t, p)| (*t, p.clone()))
                .unzip();
            out.push((name.to_string(), metrics(head, &sub, &preds)));
        }
    }
    Ok((out, predictions))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::roboreward::cache::Record;

    fn item(line: usize, split: Option<Split>) -> CachedTrajectory {
        CachedTrajectory {
            record: Record {
                line,
                instruction: "x".into(),
                reward: line as f32,
                success: Some(line > 5),
                dataset: Some(
                    if line.is_multiple_of(2) {
                        "even"
                    } else {
                        "odd"
                    }
                    .into(),
                ),
                split,
                total_frames: 1,
                frame_indices: vec![0],
            },
            frames: vec![vec![1.0, 0.0]],
            instruction: vec![(line as f32).cos(), (line as f32).sin()],
        }
    }

    #[test]
    fn the_manifest_split_wins_and_the_seeded_split_is_80_20() {
        let fixed: Vec<_> = (0..10)
            .map(|i| item(i, Some(if i < 3 { Split::Test } else { Split::Train })))
            .collect();
        assert_eq!(split(&fixed, 1), ((3..10).collect(), vec![0, 1, 2]));
        let free: Vec<_> = (0..10).map(|i| item(i, None)).collect();
        let (train, test) = split(&free, 1);
        assert_eq!((train.len(), test.len()), (8, 2));
        assert_eq!(split(&free, 1), (train.clone(), test.clone()));
        let mut all: Vec<usize> = train.iter().chain(&test).copied().collect();
        all.sort();
        assert_eq!(all, (0..10).collect::<Vec<_>>());
    }

    #[test]
    fn figures_are_given_per_dataset() {
        let items: Vec<_> = (0..10).map(|i| item(i, None)).collect();
        let refs: Vec<&CachedTrajectory> = items.iter().collect();
        // A head whose output is the instruction's second value (w picks z[3]).
        let head = RewardHead {
            meta: reward_server::head::HeadMeta {
                num_frames: 0,
                reward_mean: 0.0,
                reward_std: 1.0,
                embedding_dim: 2,
                clip_fingerprint: String::new(),
                extra: Default::default(),
            },
            pooling: reward_server::head::Pooling::Mean,
            hidden: 1,
            w1: vec![0.0, 0.0, 0.0, 1.0],
            b1: vec![1.0],
            w2: vec![1.0],
            b2: 0.0,
        };
        let (figures, preds) = evaluate(&head, &refs, 0).unwrap();
        assert_eq!(
            figures.iter().map(|f| f.0.as_str()).collect::<Vec<_>>(),
            ["all", "even", "odd"]
        );
        assert_eq!(figures[0].1.n, 10);
        assert_eq!(figures[1].1.n, 5);
        assert!((preds[2].predicted - (1.0 + 2.0f32.sin())).abs() < 1e-6);
        assert!((preds[2].zero_shot - 2.0f32.cos()).abs() < 1e-6);
        assert!(figures[0].1.auroc.is_some());
    }
}
