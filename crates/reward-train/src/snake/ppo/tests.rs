//! Hand-checked PPO math (GAE, the loss that trains, gradient clipping, explained variance) and
//! a bandit the whole loop must learn.

use super::*;

fn tensor(v: &[f32]) -> Tensor {
    Tensor::from_slice(v, v.len(), &Device::Cpu).unwrap()
}

#[test]
fn gae_matches_hand_computation() {
    // gamma 0.9, lambda 0.8, an episode ending after step 1, then one more step bootstrapped.
    let r = [1.0, 2.0, 3.0];
    let v = [0.5, 1.0, 1.5];
    let d = [false, true, false];
    let (adv, ret) = gae(&r, &v, &d, &[2.0], 0.9, 0.8);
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
fn gae_over_all_envs_is_gae_of_each_env() {
    // Three envs, four steps, time-major; each column must equal its own single-env GAE.
    let (steps, n) = (4, 3);
    let rewards: Vec<f32> = (0..steps * n).map(|i| (i as f32 * 0.7).sin()).collect();
    let values: Vec<f32> = (0..steps * n).map(|i| (i as f32 * 0.3).cos()).collect();
    let dones: Vec<bool> = (0..steps * n).map(|i| i % 5 == 2).collect();
    let last = [0.2, -0.4, 1.1];
    let (adv, ret) = gae(&rewards, &values, &dones, &last, 0.99, 0.95);
    for e in 0..n {
        let col = |v: &[f32]| (0..steps).map(|t| v[t * n + e]).collect::<Vec<_>>();
        let d: Vec<bool> = (0..steps).map(|t| dones[t * n + e]).collect();
        let (a1, r1) = gae(&col(&rewards), &col(&values), &d, &[last[e]], 0.99, 0.95);
        assert_eq!(col(&adv), a1, "env {e}");
        assert_eq!(col(&ret), r1, "env {e}");
    }
}

/// The loss of one sample with log-ratio `ln(ratio)` and advantage `adv` (clip 0.2), and the
/// gradient of its policy loss with respect to the new log-probability.
fn surrogate(ratio: f32, adv: f32) -> (f32, f32) {
    let log_probs = Var::new(&[ratio.ln()], &Device::Cpu).unwrap();
    let zeros = tensor(&[0.0]);
    let losses = ppo_loss(
        log_probs.as_tensor(),
        &zeros,
        &tensor(&[adv]),
        &zeros,
        &zeros,
        &zeros,
        &PpoConfig::default(),
    )
    .unwrap();
    let grads = losses.policy.backward().unwrap();
    let g = grads
        .get(log_probs.as_tensor())
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()[0];
    (losses.policy.to_scalar::<f32>().unwrap(), g)
}

#[test]
fn the_clipped_objective_that_trains_clips_in_the_right_direction() {
    let close = |a: f32, b: f32| (a - b).abs() < 1e-5;
    // Positive advantage: gains beyond 1 + clip are not rewarded, and push no gradient.
    let (loss, grad) = surrogate(1.5, 2.0);
    assert!(close(loss, -2.0 * 1.2) && grad == 0.0, "{loss} {grad}");
    // Below 1 + clip the objective is -A r, whose gradient in log r is -A r.
    let (loss, grad) = surrogate(0.5, 2.0);
    assert!(
        close(loss, -2.0 * 0.5) && close(grad, -2.0 * 0.5),
        "{loss} {grad}"
    );
    // Negative advantage: the pessimistic (larger) loss is kept.
    let (loss, grad) = surrogate(0.5, -2.0);
    assert!(close(loss, 2.0 * 0.8) && grad == 0.0, "{loss} {grad}");
    let (loss, grad) = surrogate(1.5, -2.0);
    assert!(
        close(loss, 2.0 * 1.5) && close(grad, 2.0 * 1.5),
        "{loss} {grad}"
    );
}

#[test]
fn the_loss_weighs_value_and_entropy_and_reports_clipping_and_kl() {
    let config = PpoConfig {
        vf_coef: 0.5,
        ent_coef: 0.1,
        ..Default::default()
    };
    let ratios = [1.0f32, 1.1, 1.3, 0.7];
    let log_probs = tensor(&ratios.map(f32::ln));
    let old = tensor(&[0.0; 4]);
    let adv = tensor(&[1.0, -1.0, 1.0, 1.0]);
    let entropy = tensor(&[2.0; 4]);
    let (values, returns) = (tensor(&[1.0, 2.0, 3.0, 4.0]), tensor(&[1.0, 2.0, 3.0, 6.0]));
    let l = ppo_loss(&log_probs, &old, &adv, &entropy, &values, &returns, &config).unwrap();
    let policy = (-1.0 + 1.1 - 1.2 - 0.7) / 4.0;
    let value = 0.5 * (4.0 / 4.0);
    let scalar = |t: &Tensor| t.to_scalar::<f32>().unwrap();
    assert!((scalar(&l.policy) - policy).abs() < 1e-6);
    assert!((scalar(&l.value) - value).abs() < 1e-6);
    assert!((scalar(&l.total) - (policy - 0.1 * 2.0 + 0.5 * value)).abs() < 1e-6);
    assert_eq!(l.clip_fraction, 0.5, "1.3 and 0.7 are outside [0.8, 1.2]");
    let kl = ratios.iter().map(|r| (r - 1.0) - r.ln()).sum::<f32>() / 4.0;
    assert!((l.approx_kl - kl).abs() < 1e-6);
}

#[test]
fn explained_variance_is_one_for_perfect_values_and_zero_for_the_mean() {
    let returns = [1.0, 2.0, 3.0, 6.0];
    assert_eq!(explained_variance(&returns, &returns), 1.0);
    assert!(explained_variance(&[3.0; 4], &returns).abs() < 1e-6);
    assert!(explained_variance(&[0.0; 2], &[1.0, 1.0]).is_nan());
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
fn ppo_learns_a_bandit_and_logs_its_diagnostics() {
    let config = PpoConfig {
        total_steps: 8 * 64 * 12,
        rollout_steps: 64,
        lr: 3e-3,
        seed: 4,
        ..Default::default()
    };
    let mut env = Bandit { n: 8 };
    let mut updates = Vec::new();
    let (agent, episodes) = train(&mut env, &config, |s, _| updates.push(s.clone())).unwrap();
    let mean = agent.mean_actions(&[1.0]).unwrap()[0];
    assert!((mean - 0.7).abs() < 0.15, "policy mean {mean}");
    assert_eq!(episodes.len(), config.total_steps);
    assert_eq!(updates.len(), 12);
    for s in &updates {
        assert!(s.grad_norm.is_finite(), "{s:?}");
        assert!((0.0..=1.0).contains(&s.clip_fraction), "{s:?}");
        assert!(s.explained_variance <= 1.0, "{s:?}");
    }
    assert_eq!(updates[11].global_step, config.total_steps);
}

#[test]
fn seeded_training_is_repeatable_bit_for_bit() {
    let config = PpoConfig {
        total_steps: 8 * 16 * 2,
        rollout_steps: 16,
        seed: 2,
        ..Default::default()
    };
    let weights = || {
        let (agent, _) = train(&mut Bandit { n: 8 }, &config, |_, _| {}).unwrap();
        agent
            .vars()
            .iter()
            .map(|v| {
                v.as_tensor()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(weights(), weights());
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
