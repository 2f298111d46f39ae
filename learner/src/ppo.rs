//! The PPO update of the paper's training (spec `policy_ppo.md` §7–§8), top to bottom: returns
//! by GAE with the authors' time-out handling, advantage normalisation, then epochs of
//! minibatches of whole env sequences with the clipped surrogate and the clipped value loss,
//! global gradient-norm clipping and Adam. Read it against the spec's pseudo-code.

use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use crowdnav_policy::{ObsBatch, PAD, PolicyConfig, PolicyNet, global_grad_norm_clip, log_prob};
use crowdnav_replay::Rollout;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// PPO constants; defaults are the authors' (spec §0, §8).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    /// Rollout length T (the authors' `num_steps`, equal to the sequence length).
    pub steps: usize,
    pub epochs: usize,
    pub minibatches: usize,
    pub clip: f32,
    /// Value clipping range, in raw return units.
    pub value_clip: f32,
    pub clipped_value_loss: bool,
    pub value_coef: f32,
    pub entropy_coef: f32,
    pub lr: f64,
    pub adam_eps: f32,
    pub max_grad_norm: f32,
    pub gamma: f32,
    pub lambda: f32,
    pub linear_lr_decay: bool,
    /// Updates with a constant learning rate before the linear decay starts (`j > 5000`).
    pub lr_decay_start: usize,
    /// The update count the decay reaches zero at: 4e7 / (16·30) = 83,333 in the paper.
    pub lr_decay_updates: usize,
    /// Fix (off by default): bootstrap V at time-outs instead of treating them as terminal.
    pub bootstrap_timeouts: bool,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            steps: 30,
            epochs: 5,
            minibatches: 2,
            clip: 0.2,
            value_clip: 0.2,
            clipped_value_loss: true,
            value_coef: 0.5,
            entropy_coef: 0.0,
            lr: 4e-5,
            adam_eps: 1e-5,
            max_grad_norm: 0.5,
            gamma: 0.99,
            lambda: 0.95,
            linear_lr_decay: true,
            lr_decay_start: 5000,
            lr_decay_updates: 83_333,
            bootstrap_timeouts: false,
        }
    }
}

impl PpoConfig {
    pub fn validate(&self) -> anyhow::Result<()> {
        let bad = |f: &str, m: String| anyhow::bail!("config field `ppo.{f}`: {m}");
        if self.steps == 0 || self.epochs == 0 || self.minibatches == 0 {
            return bad("steps/epochs/minibatches", "must all be at least 1".into());
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad("lr", format!("{}, must be a positive number", self.lr));
        }
        if !(0.0..=1.0).contains(&self.gamma) || !(0.0..=1.0).contains(&self.lambda) {
            return bad("gamma/lambda", "must lie in [0, 1]".into());
        }
        if self.clip <= 0.0 || self.max_grad_norm <= 0.0 {
            return bad("clip/max_grad_norm", "must be positive".into());
        }
        Ok(())
    }

    /// The learning rate of update `j` (0-based): constant up to `lr_decay_start`, then linear
    /// to zero at `lr_decay_updates` (the authors' condition is strictly `j > 5000`).
    pub fn learning_rate(&self, j: usize) -> f64 {
        if !self.linear_lr_decay || j <= self.lr_decay_start {
            return self.lr;
        }
        let span = (self.lr_decay_updates - self.lr_decay_start) as f64;
        (self.lr * (1.0 - (j - self.lr_decay_start) as f64 / span)).max(0.0)
    }
}

/// GAE over one env sequence of length T (spec §7). `masks[t+1] = 0` when step t ended an
/// episode; time-outs are terminal too unless `bootstrap_timeouts` (then the value of the
/// time-out state is used as if the episode went on). Returns `returns[t] = A_t + V_t`.
pub fn gae(rewards: &[f32], values: &[f32], next_value: f32, masks: &[f32], timeouts: &[f32], cfg: &PpoConfig) -> Vec<f32> {
    let t_len = rewards.len();
    assert_eq!(masks.len(), t_len + 1);
    let mut returns = vec![0.0; t_len];
    let mut g = 0.0f32;
    for t in (0..t_len).rev() {
        g = if cfg.bootstrap_timeouts && timeouts[t] == 1.0 {
            // The state after a time-out is never observed (auto-reset): V(s_t) stands in for
            // it, and the chain to the next episode is cut.
            rewards[t] + cfg.gamma * values[t] - values[t]
        } else {
            let v_next = if t + 1 < t_len { values[t + 1] } else { next_value };
            let m = masks[t + 1];
            let delta = rewards[t] + cfg.gamma * v_next * m - values[t];
            delta + cfg.gamma * cfg.lambda * m * g
        };
        returns[t] = g + values[t];
    }
    returns
}

/// (A − mean)/(std + 1e-5) over the whole batch, std with Bessel's correction (spec §7).
pub fn normalise(adv: &mut [f32]) {
    let n = adv.len() as f64;
    let mean = adv.iter().map(|&a| a as f64).sum::<f64>() / n;
    let var = adv.iter().map(|&a| (a as f64 - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    let std = var.sqrt();
    for a in adv.iter_mut() {
        *a = ((*a as f64 - mean) / (std + 1e-5)) as f32;
    }
}

/// The clipped surrogate `L_π = −mean(min(ρ·Â, clip(ρ, 1±ε)·Â))` and the clipped value loss
/// `L_V = ½·mean(max((V − R)², (V_old + clip(V − V_old, ±ε_V) − R)²))` (spec §8); also ρ.
pub fn losses(
    cfg: &PpoConfig,
    logp: Tensor<1>,
    old_logp: Tensor<1>,
    adv: Tensor<1>,
    value: Tensor<1>,
    old_value: Tensor<1>,
    returns: Tensor<1>,
) -> (Tensor<1>, Tensor<1>, Tensor<1>) {
    let ratio = (logp - old_logp).exp();
    let surr1 = ratio.clone() * adv.clone();
    let surr2 = ratio.clone().clamp(1.0 - cfg.clip, 1.0 + cfg.clip) * adv;
    let policy_loss = surr1.min_pair(surr2).mean().neg();
    let value_loss = if cfg.clipped_value_loss {
        let v_clip = old_value.clone() + (value.clone() - old_value).clamp(-cfg.value_clip, cfg.value_clip);
        let a = (value - returns.clone()).square();
        let b = (v_clip - returns).square();
        a.max_pair(b).mean().mul_scalar(0.5)
    } else {
        (value - returns).square().mean().mul_scalar(0.5)
    };
    (policy_loss, value_loss, ratio)
}

/// Losses and diagnostics of one update, averaged over its minibatches.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct UpdateStats {
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub grad_norm: f64,
    pub clip_fraction: f64,
    pub approx_kl: f64,
    pub lr: f64,
    pub samples: usize,
}

/// One env sequence of a batch, with its returns and advantages.
struct Sequence<'a> {
    r: &'a Rollout,
    env: usize,
    returns: Vec<f32>,
    adv: Vec<f32>,
}

/// The learner's network, optimiser and minibatch shuffle.
pub struct Ppo {
    pub cfg: PpoConfig,
    pub policy_cfg: PolicyConfig,
    pub model: PolicyNet,
    pub optim: ModuleOptimizer,
    device: Device,
    rng: ChaCha8Rng,
}

impl Ppo {
    /// A fresh network (seeded init) on the autodiff device.
    pub fn new(cfg: PpoConfig, policy_cfg: PolicyConfig, seed: u64, device: Device) -> Ppo {
        let model = policy_cfg.init(seed, &device);
        Self::with_model(cfg, policy_cfg, model, seed, device)
    }

    pub fn with_model(cfg: PpoConfig, policy_cfg: PolicyConfig, model: PolicyNet, seed: u64, device: Device) -> Ppo {
        let optim = AdamConfig::new().with_beta_1(0.9).with_beta_2(0.999).with_epsilon(cfg.adam_eps).init();
        Ppo { cfg, policy_cfg, model, optim, device, rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5050_4f5f_7368_7566) }
    }

    /// The PPO update on a batch of rollouts of the current policy (update index `j`).
    pub fn update(&mut self, batch: &[Rollout], j: usize) -> UpdateStats {
        let cfg = self.cfg.clone();
        let lr = cfg.learning_rate(j);
        let t_len = cfg.steps;

        // 1. Returns and advantages per env sequence (spec §7).
        let mut seqs: Vec<Sequence> = Vec::new();
        for r in batch {
            for e in 0..r.envs {
                let col = |v: &[f32], rows: usize| (0..rows).map(|t| v[t * r.envs + e]).collect::<Vec<f32>>();
                let (rew, val, msk, tmo) = (col(&r.rewards, t_len), col(&r.values, t_len), col(&r.masks, t_len + 1), col(&r.timeouts, t_len));
                let returns = gae(&rew, &val, r.next_values[e], &msk, &tmo, &cfg);
                let adv = returns.iter().zip(&val).map(|(g, v)| g - v).collect();
                seqs.push(Sequence { r, env: e, returns, adv });
            }
        }
        // 2. One normalisation over the whole batch.
        let mut all: Vec<f32> = seqs.iter().flat_map(|s| s.adv.iter().copied()).collect();
        normalise(&mut all);
        for (i, s) in seqs.iter_mut().enumerate() {
            s.adv.copy_from_slice(&all[i * t_len..(i + 1) * t_len]);
        }

        // 3. Epochs of minibatches of whole sequences.
        let mut stats = UpdateStats { lr, samples: seqs.len() * t_len, ..Default::default() };
        let mut order: Vec<usize> = (0..seqs.len()).collect();
        let per_mb = seqs.len().div_ceil(cfg.minibatches);
        let mut n_mb = 0;
        for _ in 0..cfg.epochs {
            order.shuffle(&mut self.rng);
            for mb in order.chunks(per_mb) {
                let group: Vec<&Sequence> = mb.iter().map(|&i| &seqs[i]).collect();
                let s = self.minibatch_step(&group, lr);
                stats.policy_loss += s.policy_loss;
                stats.value_loss += s.value_loss;
                stats.entropy += s.entropy;
                stats.grad_norm += s.grad_norm;
                stats.clip_fraction += s.clip_fraction;
                stats.approx_kl += s.approx_kl;
                n_mb += 1;
            }
        }
        let n = n_mb.max(1) as f64;
        stats.policy_loss /= n;
        stats.value_loss /= n;
        stats.entropy /= n;
        stats.grad_norm /= n;
        stats.clip_fraction /= n;
        stats.approx_kl /= n;
        stats
    }

    /// One gradient step on G whole sequences: re-run the network over T steps from the stored
    /// GRU state, then L = value_coef·L_V + L_π − entropy_coef·H (spec §8).
    fn minibatch_step(&mut self, group: &[&Sequence], lr: f64) -> UpdateStats {
        let cfg = &self.cfg;
        let (t_len, g) = (cfg.steps, group.len());
        let d = self.policy_cfg.spatial_width;
        let hidden = self.policy_cfg.hidden;
        let slots = group.iter().map(|s| s.r.slots).max().unwrap_or(1);
        // Time-major rows t·G + g, as the network expects.
        let rows = t_len * g;
        let (mut robot, mut spatial, mut detected) = (Vec::with_capacity(rows * 9), Vec::with_capacity(rows * slots * d), Vec::with_capacity(rows));
        let (mut masks, mut actions, mut old_logp, mut old_v, mut ret, mut adv) =
            (vec![0.0; rows], vec![0.0; rows * 2], vec![0.0; rows], vec![0.0; rows], vec![0.0; rows], vec![0.0; rows]);
        for t in 0..t_len {
            for (k, s) in group.iter().enumerate() {
                let (r, e) = (s.r, s.env);
                let at = t * r.envs + e;
                let row = t * g + k;
                robot.extend_from_slice(&r.robot[at * 9..at * 9 + 9]);
                let base = at * r.slots * d;
                spatial.extend_from_slice(&r.spatial[base..base + r.slots * d]);
                spatial.resize(spatial.len() + (slots - r.slots) * d, PAD);
                detected.push(r.visible[at] as usize);
                masks[row] = r.masks[at];
                actions[2 * row..2 * row + 2].copy_from_slice(&r.actions[2 * at..2 * at + 2]);
                old_logp[row] = r.log_probs[at];
                old_v[row] = r.values[at];
                ret[row] = s.returns[t];
                adv[row] = s.adv[t];
            }
        }
        let h0: Vec<f32> = group.iter().flat_map(|s| s.r.hidden[s.env * hidden..(s.env + 1) * hidden].iter().copied()).collect();
        let dev = &self.device;
        let t1 = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v, [rows]), dev);
        let obs = ObsBatch::new(robot, spatial, detected, slots, d);
        let out = self.model.forward_sequence(&obs, Tensor::<2>::from_data(TensorData::new(h0, [g, hidden]), dev), t1(masks));
        let logp = log_prob(Tensor::<2>::from_data(TensorData::new(actions, [rows, 2]), dev), out.mean, self.model.log_std());

        let (policy_loss, value_loss, ratio) = losses(cfg, logp.clone(), t1(old_logp.clone()), t1(adv), out.value, t1(old_v), t1(ret));
        let entropy = crowdnav_policy::entropy(self.model.log_std());
        let loss = value_loss.clone().mul_scalar(cfg.value_coef) + policy_loss.clone() - entropy.clone().mul_scalar(cfg.entropy_coef);

        let mut grads = GradientsParams::from_grads(loss.backward(), &self.model);
        let grad_norm = global_grad_norm_clip(&self.model, &mut grads, cfg.max_grad_norm);
        self.model = self.optim.step(lr, self.model.clone(), grads);

        let scalar = |t: Tensor<1>| t.into_data().try_into_vec::<f32>().expect("f32")[0] as f64;
        let ratios = ratio.into_data().try_into_vec::<f32>().expect("f32");
        let new_logp = logp.into_data().try_into_vec::<f32>().expect("f32");
        let clip_fraction = ratios.iter().filter(|r| (**r - 1.0).abs() > cfg.clip).count() as f64 / rows as f64;
        let approx_kl = old_logp.iter().zip(&new_logp).map(|(o, n)| (o - n) as f64).sum::<f64>() / rows as f64;
        UpdateStats {
            policy_loss: scalar(policy_loss),
            value_loss: scalar(value_loss),
            entropy: scalar(entropy),
            grad_norm: grad_norm as f64,
            clip_fraction,
            approx_kl,
            lr,
            samples: rows,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> PpoConfig {
        PpoConfig { gamma: 0.9, lambda: 0.5, ..PpoConfig::default() }
    }

    #[test]
    fn gae_matches_hand_computation_with_an_episode_end() {
        // T = 3; the episode ends after step 1 (masks[2] = 0).
        let (r, v, next) = ([1.0, 2.0, 3.0], [0.5, 1.0, 1.5], 2.0);
        let masks = [1.0, 1.0, 0.0, 1.0];
        let ret = gae(&r, &v, next, &masks, &[0.0; 3], &cfg());
        // t = 2: δ = 3 + 0.9·2 − 1.5 = 3.3; g = 3.3
        // t = 1: δ = 2 + 0.9·1.5·0 − 1 = 1.0; g = 1.0 (mask cuts the chain)
        // t = 0: δ = 1 + 0.9·1 − 0.5 = 1.4; g = 1.4 + 0.45·1.0 = 1.85
        let want = [1.85 + 0.5, 1.0 + 1.0, 3.3 + 1.5];
        for (a, b) in ret.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{ret:?}");
        }
    }

    #[test]
    fn timeouts_are_terminal_unless_bootstrapped() {
        // A time-out at the last step: the authors zero the bootstrap (mask 0 after it).
        let (r, v) = ([0.0, 0.0], [1.0, 1.0]);
        let masks = [1.0, 1.0, 0.0];
        let faithful = gae(&r, &v, 5.0, &masks, &[0.0, 1.0], &cfg());
        assert!((faithful[1] - 0.0).abs() < 1e-6, "V of the next state is not used: {faithful:?}");
        let fixed = gae(&r, &v, 5.0, &masks, &[0.0, 1.0], &PpoConfig { bootstrap_timeouts: true, ..cfg() });
        assert!((fixed[1] - 0.9).abs() < 1e-6, "{fixed:?}");
    }

    #[test]
    fn normalisation_uses_bessel_and_the_epsilon() {
        let mut a = [1.0, 2.0, 3.0, 4.0];
        normalise(&mut a);
        let std = (5.0f64 / 3.0).sqrt();
        assert!((a[0] as f64 - (-1.5 / (std + 1e-5))).abs() < 1e-6, "{a:?}");
        assert!(a.iter().sum::<f32>().abs() < 1e-6);
    }

    #[test]
    fn clipped_losses_match_hand_computation() {
        let dev = Device::flex();
        let t = |v: &[f32]| Tensor::<1>::from_data(TensorData::new(v.to_vec(), [v.len()]), &dev);
        let c = PpoConfig::default();
        // ρ = e^{ln 1.5} = 1.5 and e^{ln 0.5} = 0.5; Â = +1 and −2.
        let (lp, old) = ([1.5f32.ln(), 0.5f32.ln()], [0.0, 0.0]);
        let (v, v_old, ret) = ([1.0, 0.0], [0.5, 0.0], [2.0, -1.0]);
        let (pl, vl, ratio) = losses(&c, t(&lp), t(&old), t(&[1.0, -2.0]), t(&v), t(&v_old), t(&ret));
        let get = |x: Tensor<1>| x.into_data().try_into_vec::<f32>().unwrap();
        assert!((get(ratio)[0] - 1.5).abs() < 1e-6);
        // min(1.5·1, 1.2·1) = 1.2; min(0.5·−2, 0.8·−2) = −1.6 → L_π = −(1.2 − 1.6)/2 = 0.2
        assert!((get(pl)[0] - 0.2).abs() < 1e-6);
        // V_clip = 0.5 + clip(0.5, ±0.2) = 0.7: max((1−2)², (0.7−2)²) = 1.69; second: max(1, 1) = 1
        // → L_V = ½·(1.69 + 1)/2 = 0.6725
        assert!((get(vl)[0] - 0.6725).abs() < 1e-6);
        let unclipped = PpoConfig { clipped_value_loss: false, ..c.clone() };
        let (_, vl, _) = losses(&unclipped, t(&lp), t(&old), t(&[1.0, -2.0]), t(&v), t(&v_old), t(&ret));
        assert!((get(vl)[0] - 0.5).abs() < 1e-6);
    }

    #[test]
    fn learning_rate_schedule_matches_the_spec_examples() {
        let c = PpoConfig::default();
        assert_eq!(c.learning_rate(0), 4e-5);
        assert_eq!(c.learning_rate(5000), 4e-5);
        let close = |j, want: f64| assert!((c.learning_rate(j) - want).abs() / want < 2e-3, "{j}: {}", c.learning_rate(j));
        close(20_000, 3.23e-5);
        close(60_000, 1.19e-5);
        close(83_332, 5.1e-10);
        assert_eq!(PpoConfig { linear_lr_decay: false, ..c }.learning_rate(60_000), 4e-5);
    }
}
