//! The PPO update of the paper's training (spec `policy_ppo.md` §7–§8), top to bottom: returns
//! by GAE with the authors' time-out handling, advantage normalisation, then epochs of
//! minibatches of whole env sequences with the clipped surrogate and the clipped value loss,
//! global gradient-norm clipping and Adam. Read it against the spec's pseudo-code.
//!
//! Async mode (spec §14.2) changes only what enters the loss for chunks that an older policy
//! version μ collected: a pre-pass re-runs the current weights θ_k over the chunk (log π_θk, V_θk,
//! V_θk(x_T)), V-trace replaces GAE, and the decoupled objective weighs the clipped surrogate
//! (centred on θ_k) by w = π_θk/μ. Chunks of the current version take the sync path unchanged,
//! so at zero lag an update is bit-for-bit the sync one.

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsAccumulator, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use crowdnav_env::ROBOT_WIDTH;
use crowdnav_policy::{ObsBatch, PAD, PolicyConfig, PolicyNet, global_grad_norm_clip, log_prob, log_prob_slice};
use crowdnav_replay::Rollout;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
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
    /// Async mode: truncation ρ̄ of V-trace's TD weights ρ_t = min(ρ̄, π_θk/μ).
    pub vtrace_rho_bar: f32,
    /// Async mode: truncation c̄ of V-trace's traces c_t = λ·min(c̄, π_θk/μ).
    pub vtrace_c_bar: f32,
    /// Async mode: truncation of the decoupled-PPO weights w_t = min(w̄, π_θk/μ).
    pub behaviour_weight_max: f32,
    /// Async mode: the policy-gradient advantage of lagged chunks.
    pub pg_advantage: PgAdvantage,
    /// Initial log σ of the action distribution (the authors': 0, σ = 1). A smaller σ spends
    /// fewer early episodes on the heading-change penalty −200·r², which σ = 1 pays on most steps.
    pub log_std_init: f32,
    /// Rewards are multiplied by this before GAE (the authors': 1). Their returns reach tens, so
    /// with a shared trunk and `max_grad_norm` 0.5 the value loss owns the clipped gradient; a
    /// scale of 0.1 gives the policy term its share back. `value_clip` is in scaled units.
    pub reward_scale: f32,
    /// Ours (1 = the authors' single pass): each minibatch is split into this many groups of
    /// whole sequences whose forward and backward passes run in parallel on the learner's kernel
    /// pool, and the groups' gradients, each weighted by its share of the rows, are summed. The
    /// same gradient up to rounding (the sum's order), and the same for any pool size; it lets
    /// both cores work on the `fast` network's small matrices, which burn-flex keeps on one.
    pub shards: usize,
    /// Ours (false = the authors' layers one after the other): the minibatch forward multiplies
    /// each pair of linears with nothing between them as one matrix
    /// (`PolicyNet::forward_sequence_fused`), the same function up to rounding with 4 of the 7
    /// `attn_dim²` multiply-adds per pedestrian row gone. The actors act with the separate layers.
    pub fused_linear_pairs: bool,
    /// Ours (0 = the authors' loss): adds this times the mean of z² to the loss, z = the action
    /// mean before its tanh. The env clips sampled speeds at v_max, so early on, when faster is
    /// better, samples above the mean keep pushing z up; once |z| > 3 the tanh passes under 1 %
    /// of the gradient back, and a policy that drives at full speed from the first step can no
    /// longer learn to slow down for the pedestrians near its start (docs/results.md, "How the runs
    /// fail"). The penalty pulls z back where the gradient reaches it.
    pub mean_preactivation_l2: f32,
}

/// Which advantage the surrogate of a lagged chunk uses (both give V-trace value targets v_t).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PgAdvantage {
    /// `A_t = v_t − V(x_t)`: the V-trace-corrected GAE; with ρ = c/λ = 1 it is GAE(γ, λ) exactly.
    Gae,
    /// IMPALA's `A_t = ρ_t·(r_t + γ·m_{t+1}·v_{t+1} − V(x_t))`, as in the spec's §14.2 formula (a
    /// one-step advantage: at zero lag it is not GAE).
    Impala,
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
            vtrace_rho_bar: 1.0,
            vtrace_c_bar: 1.0,
            behaviour_weight_max: 1.0,
            pg_advantage: PgAdvantage::Gae,
            log_std_init: 0.0,
            reward_scale: 1.0,
            shards: 1,
            fused_linear_pairs: false,
            mean_preactivation_l2: 0.0,
        }
    }
}

impl PpoConfig {
    pub fn validate(&self) -> anyhow::Result<()> {
        let bad = |f: &str, m: String| anyhow::bail!("config field `ppo.{f}`: {m}");
        if self.steps == 0 || self.epochs == 0 || self.minibatches == 0 || self.shards == 0 {
            return bad("steps/epochs/minibatches/shards", "must all be at least 1".into());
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
        for (f, v) in [("vtrace_rho_bar", self.vtrace_rho_bar), ("vtrace_c_bar", self.vtrace_c_bar), ("behaviour_weight_max", self.behaviour_weight_max)] {
            if !(v > 0.0 && v.is_finite()) {
                return bad(f, format!("{v}, must be a positive number"));
            }
        }
        if !(self.reward_scale > 0.0 && self.reward_scale.is_finite()) {
            return bad("reward_scale", format!("{}, must be a positive number", self.reward_scale));
        }
        if !(self.mean_preactivation_l2 >= 0.0 && self.mean_preactivation_l2.is_finite()) {
            return bad("mean_preactivation_l2", format!("{}, must be a finite number ≥ 0", self.mean_preactivation_l2));
        }
        if !self.log_std_init.is_finite() {
            return bad("log_std_init", format!("{}, must be a finite number", self.log_std_init));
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
    vtrace(rewards, values, next_value, masks, timeouts, None, cfg).0
}

/// V-trace (IMPALA; spec §14.2) over one env sequence, with the masks and time-outs of [`gae`]:
/// `a_t = v_t − V_t = ρ_t·δ_t + γ·λ·m_{t+1}·c̄_t·a_{t+1}`, with `ρ_t = min(ρ̄, π/μ)` and
/// `c̄_t = min(c̄, π/μ)` from `log_ratio[t] = log π_θk(a_t|x_t) − log μ(a_t|x_t)`.
/// `None` is on-policy (ρ = c̄ = 1): then the arithmetic is GAE's, operation for operation.
/// Returns the value targets `v_t` and the policy-gradient advantages of `cfg.pg_advantage`.
pub fn vtrace(
    rewards: &[f32],
    values: &[f32],
    next_value: f32,
    masks: &[f32],
    timeouts: &[f32],
    log_ratio: Option<&[f32]>,
    cfg: &PpoConfig,
) -> (Vec<f32>, Vec<f32>) {
    let t_len = rewards.len();
    assert_eq!(masks.len(), t_len + 1);
    let truncated = |t: usize, bar: f32| log_ratio.map_or(1.0, |l| l[t].exp().min(bar));
    let mut targets = vec![0.0; t_len];
    let mut pg = vec![0.0; t_len];
    let mut g = 0.0f32;
    for t in (0..t_len).rev() {
        let rho = truncated(t, cfg.vtrace_rho_bar);
        // The one-step target of IMPALA's advantage: r_t + γ·m·v_{t+1}.
        let one_step;
        g = if cfg.bootstrap_timeouts && timeouts[t] == 1.0 {
            // The state after a time-out is never observed (auto-reset): V(s_t) stands in for
            // it, and the chain to the next episode is cut.
            one_step = rewards[t] + cfg.gamma * values[t];
            rho * (rewards[t] + cfg.gamma * values[t] - values[t])
        } else {
            let v_next = if t + 1 < t_len { values[t + 1] } else { next_value };
            let target_next = if t + 1 < t_len { targets[t + 1] } else { next_value };
            let m = masks[t + 1];
            one_step = rewards[t] + cfg.gamma * m * target_next;
            let delta = rewards[t] + cfg.gamma * v_next * m - values[t];
            rho * delta + cfg.gamma * cfg.lambda * m * (truncated(t, cfg.vtrace_c_bar) * g)
        };
        targets[t] = g + values[t];
        pg[t] = match (log_ratio, cfg.pg_advantage) {
            (None, _) | (_, PgAdvantage::Gae) => g,
            (Some(_), PgAdvantage::Impala) => rho * (one_step - values[t]),
        };
    }
    (targets, pg)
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
/// With `weights` (async mode) the surrogate is the decoupled one, `−mean(w·min(…))`, where
/// `old_logp` is the proximal policy θ_k's and `w = π_θk/μ` (truncated) corrects for the
/// behaviour policy μ (spec §14.2); `None` is the sync loss.
#[allow(clippy::too_many_arguments)]
pub fn losses(
    cfg: &PpoConfig,
    logp: Tensor<1>,
    old_logp: Tensor<1>,
    adv: Tensor<1>,
    value: Tensor<1>,
    old_value: Tensor<1>,
    returns: Tensor<1>,
    weights: Option<Tensor<1>>,
) -> (Tensor<1>, Tensor<1>, Tensor<1>) {
    let ratio = (logp - old_logp).exp();
    let surr1 = ratio.clone() * adv.clone();
    let surr2 = ratio.clone().clamp(1.0 - cfg.clip, 1.0 + cfg.clip) * adv;
    let surrogate = surr1.min_pair(surr2);
    let policy_loss = match weights {
        None => surrogate.mean().neg(),
        Some(w) => (surrogate * w).mean().neg(),
    };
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

/// The chunks of a batch in a canonical order, not the order they arrived in: the minibatch
/// shuffle permutes sequence indices and the learner's episode window keeps the last 100, so with
/// two actors the arrival race would otherwise pick the minibatches and the logged rates, and the
/// same seed would not give the same run.
pub fn in_canonical_order(batch: &[Rollout]) -> Vec<&Rollout> {
    let mut sorted: Vec<&Rollout> = batch.iter().collect();
    sorted.sort_by(|a, b| (&a.actor_id, a.incarnation, a.sequence).cmp(&(&b.actor_id, b.incarnation, b.sequence)));
    sorted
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
    /// Versions the batch's chunks lag the learner: mean over env sequences, and the largest.
    pub policy_lag_mean: f64,
    pub policy_lag_max: u64,
    /// Over the samples of lagged chunks only (0 when none): mean |log π_θk/μ| and the fraction
    /// of decoupled weights truncated at `behaviour_weight_max` — the size of the correction.
    pub behaviour_log_ratio_abs: f64,
    pub behaviour_truncated_fraction: f64,
    /// Minibatches whose loss or gradient norm was not finite: their step was skipped, so
    /// neither the weights nor Adam's moments saw them (the losses above average the others).
    pub skipped_minibatches: usize,
    /// The fraction of samples whose speed mean μ₀ has |z₀| > 3 before its tanh, where tanh′
    /// passes under 1 % of the gradient back (`mean_preactivation_l2`).
    pub speed_saturated_fraction: f64,
}

/// One env sequence of a batch, with what its loss needs.
struct Sequence<'a> {
    r: &'a Rollout,
    env: usize,
    returns: Vec<f32>,
    adv: Vec<f32>,
    /// The proximal policy's log π(a_t|x_t) and V(x_t): the actor's for a current chunk,
    /// re-evaluated with θ_k for a lagged one.
    old_logp: Vec<f32>,
    old_v: Vec<f32>,
    /// Decoupled-PPO weights w_t, for a lagged chunk only.
    weights: Option<Vec<f32>>,
}

/// θ_k's view of a lagged chunk (the async pre-pass), time-major `[T·B]` and `[B]`.
struct Proximal {
    logp: Vec<f32>,
    values: Vec<f32>,
    next_values: Vec<f32>,
}

/// The learner's network, optimiser and minibatch shuffle.
///
/// ```
/// use burn::tensor::Device;
/// use crowdnav_learner::ppo::{Ppo, PpoConfig};
/// use crowdnav_learner::recorded_chunk;
/// use crowdnav_policy::PolicyConfig;
///
/// // The `fast` network over 42-wide (UAW-PCG) pedestrian rows, trained on the autodiff device.
/// let mut ppo = Ppo::new(PpoConfig::default(), PolicyConfig::fast(42), 425, Device::flex().autodiff());
/// // Two chunks of 4 envs × 30 steps, as actors would send them (admitted by a ReplayStore).
/// let batch: Vec<_> = (0..2).map(|seed| recorded_chunk(&ppo.model, &ppo.policy_cfg, 0, seed, 4, 3)).collect();
/// let stats = ppo.update(&batch, 0);
/// assert_eq!(stats.samples, 2 * 4 * 30);
/// assert!(stats.policy_loss.is_finite() && stats.skipped_minibatches == 0);
/// ```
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
        let model = policy_cfg.clone().with_log_std_init(cfg.log_std_init).init(seed, &device);
        Self::with_model(cfg, policy_cfg, model, seed, device)
    }

    pub fn with_model(cfg: PpoConfig, policy_cfg: PolicyConfig, model: PolicyNet, seed: u64, device: Device) -> Ppo {
        let optim = AdamConfig::new().with_beta_1(0.9).with_beta_2(0.999).with_epsilon(cfg.adam_eps).init();
        Ppo { cfg, policy_cfg, model, optim, device, rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5050_4f5f_7368_7566) }
    }

    /// The PPO update (index `j`, which is also the learner's policy version) on a batch of
    /// rollouts of the current version (sync) or of versions up to the configured lag (async).
    pub fn update(&mut self, batch: &[Rollout], j: usize) -> UpdateStats {
        let cfg = self.cfg.clone();
        let lr = cfg.learning_rate(j);
        let t_len = cfg.steps;
        let mut stats = UpdateStats { lr, ..Default::default() };
        let (mut lagged_samples, mut abs_log_ratio, mut truncated) = (0usize, 0.0f64, 0usize);

        // 1. Returns and advantages per env sequence (spec §7; V-trace for lagged chunks, §14.2).
        let mut seqs: Vec<Sequence> = Vec::new();
        // θ_k without autodiff, for the async pre-pass (built once, only if some chunk lags).
        let proximal_model = batch.iter().any(|r| r.policy_version < j as u64).then(|| self.model.valid());
        for r in in_canonical_order(batch) {
            let lag = (j as u64).saturating_sub(r.policy_version);
            let proximal = proximal_model.as_ref().filter(|_| lag > 0).map(|m| self.proximal(m, r));
            for e in 0..r.envs {
                stats.policy_lag_mean += lag as f64;
                stats.policy_lag_max = stats.policy_lag_max.max(lag);
                let col = |v: &[f32], rows: usize| (0..rows).map(|t| v[t * r.envs + e]).collect::<Vec<f32>>();
                let rew: Vec<f32> = col(&r.rewards, t_len).into_iter().map(|x| x * cfg.reward_scale).collect();
                let (msk, tmo) = (col(&r.masks, t_len + 1), col(&r.timeouts, t_len));
                let behaviour_logp = col(&r.log_probs, t_len);
                let seq = match &proximal {
                    None => {
                        let val = col(&r.values, t_len);
                        let returns = gae(&rew, &val, r.next_values[e], &msk, &tmo, &cfg);
                        let adv = returns.iter().zip(&val).map(|(g, v)| g - v).collect();
                        Sequence { r, env: e, returns, adv, old_logp: behaviour_logp, old_v: val, weights: None }
                    }
                    Some(p) => {
                        let (logp, val) = (col(&p.logp, t_len), col(&p.values, t_len));
                        let log_ratio: Vec<f32> = logp.iter().zip(&behaviour_logp).map(|(a, b)| a - b).collect();
                        let (returns, adv) = vtrace(&rew, &val, p.next_values[e], &msk, &tmo, Some(&log_ratio), &cfg);
                        let weights: Vec<f32> = log_ratio.iter().map(|l| l.exp().min(cfg.behaviour_weight_max)).collect();
                        lagged_samples += t_len;
                        abs_log_ratio += log_ratio.iter().map(|l| l.abs() as f64).sum::<f64>();
                        truncated += log_ratio.iter().filter(|l| l.exp() > cfg.behaviour_weight_max).count();
                        Sequence { r, env: e, returns, adv, old_logp: logp, old_v: val, weights: Some(weights) }
                    }
                };
                seqs.push(seq);
            }
        }
        stats.policy_lag_mean /= seqs.len().max(1) as f64;
        if lagged_samples > 0 {
            stats.behaviour_log_ratio_abs = abs_log_ratio / lagged_samples as f64;
            stats.behaviour_truncated_fraction = truncated as f64 / lagged_samples as f64;
        }
        // 2. One normalisation over the whole batch.
        let mut all: Vec<f32> = seqs.iter().flat_map(|s| s.adv.iter().copied()).collect();
        normalise(&mut all);
        for (i, s) in seqs.iter_mut().enumerate() {
            s.adv.copy_from_slice(&all[i * t_len..(i + 1) * t_len]);
        }

        // 3. Epochs of minibatches of whole sequences.
        stats.samples = seqs.len() * t_len;
        let mut order: Vec<usize> = (0..seqs.len()).collect();
        let per_mb = seqs.len().div_ceil(cfg.minibatches);
        let mut n_mb = 0;
        for _ in 0..cfg.epochs {
            order.shuffle(&mut self.rng);
            for mb in order.chunks(per_mb) {
                let group: Vec<&Sequence> = mb.iter().map(|&i| &seqs[i]).collect();
                let Some(s) = self.minibatch_step(&group, lr) else {
                    stats.skipped_minibatches += 1;
                    continue;
                };
                stats.policy_loss += s.policy_loss;
                stats.value_loss += s.value_loss;
                stats.entropy += s.entropy;
                stats.grad_norm += s.grad_norm;
                stats.clip_fraction += s.clip_fraction;
                stats.approx_kl += s.approx_kl;
                stats.speed_saturated_fraction += s.speed_saturated_fraction;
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
        stats.speed_saturated_fraction /= n;
        stats
    }

    /// The async pre-pass: θ_k (`model`, the learner's network without autodiff) over a lagged
    /// chunk's T steps and x_T, from the chunk's stored GRU state, with the masks the actor used.
    fn proximal(&self, model: &PolicyNet, r: &Rollout) -> Proximal {
        let (t_len, b, d) = (r.steps, r.envs, self.policy_cfg.spatial_width);
        let device = Device::flex();
        let mut robot = r.robot.clone();
        let mut spatial = r.spatial.clone();
        let mut detected: Vec<usize> = r.visible.iter().map(|&n| n as usize).collect();
        let rows = match &r.bootstrap {
            Some(x) => {
                robot.extend_from_slice(&x.robot);
                spatial.extend_from_slice(&x.spatial);
                detected.extend(x.visible.iter().map(|&n| n as usize));
                (t_len + 1) * b
            }
            None => t_len * b,
        };
        let masks = r.masks[..rows].to_vec();
        let obs = ObsBatch::new(robot, spatial, detected, r.slots, d);
        let h0 = Tensor::<2>::from_data(TensorData::new(r.hidden.clone(), [b, self.policy_cfg.hidden]), &device);
        let out = model.forward_sequence(&obs, h0, Tensor::<1>::from_data(TensorData::new(masks, [rows]), &device));
        let values = out.value.into_data().try_into_vec::<f32>().expect("f32");
        let mean = out.mean.into_data().try_into_vec::<f32>().expect("f32");
        let log_std = model.log_std().into_data().try_into_vec::<f32>().expect("f32");
        let logp = log_prob_slice(&r.actions, &mean[..t_len * b * 2], &log_std);
        let next_values = if r.bootstrap.is_some() {
            values[t_len * b..].to_vec()
        } else {
            tracing::warn!("chunk {}/{} lags but carries no x_T: V(x_T) is the actor's", r.actor_id, r.sequence);
            r.next_values.clone()
        };
        Proximal { logp, values: values[..t_len * b].to_vec(), next_values }
    }

    /// One gradient step on G whole sequences: re-run the network over T steps from the stored
    /// GRU state, then L = value_coef·L_V + L_π − entropy_coef·H (spec §8), plus
    /// mean_preactivation_l2·mean(z²) (ours), its gradient summed
    /// over `shards` groups of sequences. None, and no step, when the loss or the gradient norm
    /// is not finite: finite but extreme inputs (a reward of 3e38 passes every finiteness check)
    /// must not turn the weights into NaN.
    fn minibatch_step(&mut self, group: &[&Sequence], lr: f64) -> Option<UpdateStats> {
        let rows = self.cfg.steps * group.len();
        let shards = self.cfg.shards.clamp(1, group.len().max(1));
        let (cfg, policy_cfg, dev) = (&self.cfg, &self.policy_cfg, &self.device);
        let outcomes: Vec<ShardOutcome> = if shards == 1 {
            vec![shard_gradients(&self.model, cfg, policy_cfg, dev, group, 1.0)]
        } else {
            // Each group gets its own copy of the leaves (`fork`), so the groups build separate
            // autodiff graphs that backpropagate in parallel; the gradients keep the parameter ids.
            let parts: Vec<(PolicyNet, &[&Sequence])> = group.chunks(group.len().div_ceil(shards)).map(|g| (self.model.clone().fork(dev), g)).collect();
            parts.into_par_iter().map(|(model, g)| shard_gradients(&model, cfg, policy_cfg, dev, g, (g.len() * cfg.steps) as f32 / rows as f32)).collect()
        };

        let mut sum = GradientsAccumulator::<PolicyNet>::new();
        let mut step = UpdateStats { lr, samples: rows, ..Default::default() };
        let (mut total, mut ratios, mut old_logp, mut new_logp) = (0.0, Vec::with_capacity(rows), Vec::with_capacity(rows), Vec::with_capacity(rows));
        let mut saturated = 0;
        for o in outcomes {
            sum.accumulate(&self.model, o.grads);
            total += o.total;
            step.policy_loss += o.policy_loss;
            step.value_loss += o.value_loss;
            step.entropy += o.entropy;
            ratios.extend(o.ratios);
            old_logp.extend(o.old_logp);
            new_logp.extend(o.new_logp);
            saturated += o.saturated;
        }
        let mut grads = sum.grads();
        let grad_norm = global_grad_norm_clip(&self.model, &mut grads, cfg.max_grad_norm);
        if !(total.is_finite() && grad_norm.is_finite()) {
            return None;
        }
        self.model = self.optim.step(lr, self.model.clone(), grads);

        step.grad_norm = grad_norm as f64;
        step.clip_fraction = ratios.iter().filter(|r| (**r - 1.0).abs() > cfg.clip).count() as f64 / rows as f64;
        step.approx_kl = old_logp.iter().zip(&new_logp).map(|(o, n)| (o - n) as f64).sum::<f64>() / rows as f64;
        step.speed_saturated_fraction = saturated as f64 / rows as f64;
        Some(step)
    }
}

/// One group's part of a minibatch step: its gradients and loss terms, weighted by its `share`
/// of the minibatch's rows, and its rows' ratios and log-probabilities for the diagnostics.
struct ShardOutcome {
    grads: GradientsParams,
    total: f64,
    policy_loss: f64,
    value_loss: f64,
    entropy: f64,
    ratios: Vec<f32>,
    old_logp: Vec<f32>,
    new_logp: Vec<f32>,
    /// Rows whose speed mean has |z₀| > 3.
    saturated: usize,
}

/// Forward and backward of `share · L` over the sequences of `group` on `model`.
fn shard_gradients(model: &PolicyNet, cfg: &PpoConfig, policy_cfg: &PolicyConfig, dev: &Device, group: &[&Sequence], share: f32) -> ShardOutcome {
    let (t_len, g) = (cfg.steps, group.len());
    let d = policy_cfg.spatial_width;
    let hidden = policy_cfg.hidden;
    let slots = group.iter().map(|s| s.r.slots).max().unwrap_or(1);
    // Time-major rows t·G + g, as the network expects.
    let rows = t_len * g;
    let (mut robot, mut spatial, mut detected) = (Vec::with_capacity(rows * ROBOT_WIDTH), Vec::with_capacity(rows * slots * d), Vec::with_capacity(rows));
    let (mut masks, mut actions, mut old_logp, mut old_v, mut ret, mut adv) =
        (vec![0.0; rows], vec![0.0; rows * 2], vec![0.0; rows], vec![0.0; rows], vec![0.0; rows], vec![0.0; rows]);
    let mut weights = group.iter().any(|s| s.weights.is_some()).then(|| vec![1.0f32; rows]);
    for t in 0..t_len {
        for (k, s) in group.iter().enumerate() {
            let (r, e) = (s.r, s.env);
            let at = t * r.envs + e;
            let row = t * g + k;
            robot.extend_from_slice(&r.robot[at * ROBOT_WIDTH..(at + 1) * ROBOT_WIDTH]);
            let base = at * r.slots * d;
            spatial.extend_from_slice(&r.spatial[base..base + r.slots * d]);
            spatial.resize(spatial.len() + (slots - r.slots) * d, PAD);
            detected.push(r.visible[at] as usize);
            masks[row] = r.masks[at];
            actions[2 * row..2 * row + 2].copy_from_slice(&r.actions[2 * at..2 * at + 2]);
            old_logp[row] = s.old_logp[t];
            old_v[row] = s.old_v[t];
            ret[row] = s.returns[t];
            adv[row] = s.adv[t];
            if let (Some(w), Some(sw)) = (weights.as_mut(), &s.weights) {
                w[row] = sw[t];
            }
        }
    }
    let h0: Vec<f32> = group.iter().flat_map(|s| s.r.hidden[s.env * hidden..(s.env + 1) * hidden].iter().copied()).collect();
    let t1 = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v, [rows]), dev);
    let obs = ObsBatch::new(robot, spatial, detected, slots, d);
    let h0 = Tensor::<2>::from_data(TensorData::new(h0, [g, hidden]), dev);
    let out = if cfg.fused_linear_pairs { model.forward_sequence_fused(&obs, h0, t1(masks)) } else { model.forward_sequence(&obs, h0, t1(masks)) };
    let logp = log_prob(Tensor::<2>::from_data(TensorData::new(actions, [rows, 2]), dev), out.mean, model.log_std());
    let z = out.mean_preactivation;
    let saturated = z.clone().narrow(1, 0, 1).into_data().try_into_vec::<f32>().expect("f32").iter().filter(|z| z.abs() > 3.0).count();

    let (policy_loss, value_loss, ratio) = losses(cfg, logp.clone(), t1(old_logp.clone()), t1(adv), out.value, t1(old_v), t1(ret), weights.map(t1));
    let entropy = crowdnav_policy::entropy(model.log_std());
    let mut loss = value_loss.clone().mul_scalar(cfg.value_coef) + policy_loss.clone() - entropy.clone().mul_scalar(cfg.entropy_coef);
    if cfg.mean_preactivation_l2 > 0.0 {
        loss = loss + z.square().mean().mul_scalar(cfg.mean_preactivation_l2);
    }
    let loss = loss.mul_scalar(share);

    let scalar = |t: Tensor<1>| t.into_data().try_into_vec::<f32>().expect("f32")[0] as f64;
    let weighted = |t: Tensor<1>| scalar(t) * share as f64;
    let total = scalar(loss.clone());
    let grads = GradientsParams::from_grads(loss.backward(), model);
    ShardOutcome {
        grads,
        total,
        policy_loss: weighted(policy_loss),
        value_loss: weighted(value_loss),
        entropy: weighted(entropy),
        ratios: ratio.into_data().try_into_vec::<f32>().expect("f32"),
        old_logp,
        new_logp: logp.into_data().try_into_vec::<f32>().expect("f32"),
        saturated,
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
        let (pl, vl, ratio) = losses(&c, t(&lp), t(&old), t(&[1.0, -2.0]), t(&v), t(&v_old), t(&ret), None);
        let get = |x: Tensor<1>| x.into_data().try_into_vec::<f32>().unwrap();
        assert!((get(ratio)[0] - 1.5).abs() < 1e-6);
        // min(1.5·1, 1.2·1) = 1.2; min(0.5·−2, 0.8·−2) = −1.6 → L_π = −(1.2 − 1.6)/2 = 0.2
        assert!((get(pl)[0] - 0.2).abs() < 1e-6);
        // V_clip = 0.5 + clip(0.5, ±0.2) = 0.7: max((1−2)², (0.7−2)²) = 1.69; second: max(1, 1) = 1
        // → L_V = ½·(1.69 + 1)/2 = 0.6725
        assert!((get(vl)[0] - 0.6725).abs() < 1e-6);
        let unclipped = PpoConfig { clipped_value_loss: false, ..c.clone() };
        let (_, vl, _) = losses(&unclipped, t(&lp), t(&old), t(&[1.0, -2.0]), t(&v), t(&v_old), t(&ret), None);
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

    #[test]
    fn vtrace_at_zero_lag_is_gae_bit_for_bit() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        use rand::RngExt;
        for bootstrap_timeouts in [false, true] {
            let c = PpoConfig { bootstrap_timeouts, ..PpoConfig::default() };
            let t_len = 30;
            let rewards: Vec<f32> = (0..t_len).map(|_| rng.random_range(-2.0..2.0)).collect();
            let values: Vec<f32> = (0..t_len).map(|_| rng.random_range(-5.0..5.0)).collect();
            let mut masks = vec![1.0; t_len + 1];
            let mut timeouts = vec![0.0; t_len];
            (masks[8], masks[21], timeouts[20]) = (0.0, 0.0, 1.0);
            let ret = gae(&rewards, &values, 0.7, &masks, &timeouts, &c);
            let (targets, pg) = vtrace(&rewards, &values, 0.7, &masks, &timeouts, Some(&vec![0.0; t_len]), &c);
            assert_eq!(ret, targets);
            let adv: Vec<f32> = ret.iter().zip(&values).map(|(g, v)| g - v).collect();
            let pg_from_targets: Vec<f32> = targets.iter().zip(&values).map(|(g, v)| g - v).collect();
            assert_eq!(adv, pg_from_targets);
            // The GAE-form advantage is a_t itself, before the `+ V_t − V_t` round trip.
            for (a, b) in pg.iter().zip(&adv) {
                assert!((a - b).abs() < 1e-5, "{a} vs {b}");
            }
        }
    }

    #[test]
    fn vtrace_matches_hand_computation_with_truncated_ratios() {
        // T = 2, γ = 0.9, λ = 0.5; π/μ = 2 at t = 0 (truncated to 1) and 0.5 at t = 1.
        let c = cfg();
        let (r, v, next) = ([1.0, 2.0], [0.5, 1.0], 2.0);
        let log_ratio = [2.0f32.ln(), 0.5f32.ln()];
        let (targets, pg) = vtrace(&r, &v, next, &[1.0; 3], &[0.0; 2], Some(&log_ratio), &c);
        // t = 1: ρ = 0.5, δ = 2 + 0.9·2 − 1 = 2.8 → a_1 = 1.4, v_1 = 2.4
        // t = 0: ρ = 1, c̄ = 1, δ = 1 + 0.9·1 − 0.5 = 1.4 → a_0 = 1.4 + 0.45·1.4 = 2.03, v_0 = 2.53
        assert!((targets[1] - 2.4).abs() < 1e-6 && (targets[0] - 2.53).abs() < 1e-6, "{targets:?}");
        assert!((pg[0] - 2.03).abs() < 1e-6 && (pg[1] - 1.4).abs() < 1e-6, "{pg:?}");
        // IMPALA's one-step form: A_0 = 1·(1 + 0.9·v_1 − 0.5) = 2.66; A_1 = 0.5·(2 + 0.9·2 − 1) = 1.4
        let impala = PpoConfig { pg_advantage: PgAdvantage::Impala, ..c };
        let (_, pg) = vtrace(&r, &v, next, &[1.0; 3], &[0.0; 2], Some(&log_ratio), &impala);
        assert!((pg[0] - 2.66).abs() < 1e-6 && (pg[1] - 1.4).abs() < 1e-6, "{pg:?}");
    }

    #[test]
    fn decoupled_loss_with_unit_weights_is_the_sync_loss() {
        let dev = Device::flex();
        let t = |v: &[f32]| Tensor::<1>::from_data(TensorData::new(v.to_vec(), [v.len()]), &dev);
        let c = PpoConfig::default();
        let get = |x: Tensor<1>| x.into_data().try_into_vec::<f32>().unwrap();
        let (lp, old, adv) = ([0.3, -0.1, 0.05], [0.0, 0.0, 0.1], [1.0, -2.0, 0.5]);
        let (v, v_old, ret) = ([1.0, 0.0, 2.0], [0.5, 0.0, 1.0], [2.0, -1.0, 1.5]);
        let sync = losses(&c, t(&lp), t(&old), t(&adv), t(&v), t(&v_old), t(&ret), None);
        let unit = losses(&c, t(&lp), t(&old), t(&adv), t(&v), t(&v_old), t(&ret), Some(t(&[1.0; 3])));
        assert_eq!(get(sync.0.clone()), get(unit.0));
        assert_eq!(get(sync.1), get(unit.1));
        // Weights scale each sample's surrogate: halving the first one's.
        let half = losses(&c, t(&lp), t(&old), t(&adv), t(&v), t(&v_old), t(&ret), Some(t(&[0.5, 1.0, 1.0])));
        let r0 = 0.3f32.exp().min(1.2);
        assert!((get(half.0)[0] - (get(sync.0)[0] + 0.5 * r0 / 3.0)).abs() < 1e-6);
    }

    /// What the updated network says about a chunk: its means and values at every step.
    fn outputs(ppo: &Ppo, r: &Rollout) -> Vec<f32> {
        let mut probe = ppo.proximal(&ppo.model.valid(), r);
        probe.logp.append(&mut probe.values);
        probe.logp
    }

    #[test]
    fn a_batch_is_taken_in_one_order_whatever_order_its_chunks_arrived_in() {
        let pc = PolicyConfig::fast(14);
        let ppo = Ppo::new(PpoConfig::default(), pc.clone(), 3, Device::flex().autodiff());
        let chunk = |actor: &str, sequence| Rollout { actor_id: actor.into(), ..crate::recorded_chunk(&ppo.model.valid(), &pc, 0, sequence, 1, 2) };
        let arrived = vec![chunk("actor-1", 7), chunk("actor-0", 8), chunk("actor-0", 7)];
        let mut reversed = arrived.clone();
        reversed.reverse();
        let key = |b: &[Rollout]| in_canonical_order(b).iter().map(|r| (r.actor_id.clone(), r.sequence)).collect::<Vec<_>>();
        let want = vec![("actor-0".to_string(), 7), ("actor-0".to_string(), 8), ("actor-1".to_string(), 7)];
        assert_eq!(key(&arrived), want);
        assert_eq!(key(&reversed), want);
    }

    #[test]
    fn an_update_on_a_lagged_chunk_that_the_current_weights_collected_is_the_sync_update() {
        // The same data, once labelled with the learner's version (sync path) and once as two
        // versions old (async pre-pass, V-trace, decoupled loss): μ = π_θk, so every correction
        // must collapse to identity up to the re-evaluation's rounding.
        let pc = PolicyConfig::fast(14);
        let dev = Device::flex().autodiff();
        let mut sync = Ppo::new(PpoConfig::default(), pc.clone(), 11, dev.clone());
        let mut lagged = Ppo::new(PpoConfig::default(), pc.clone(), 11, dev);
        let actor_view = sync.model.valid();
        let batch: Vec<Rollout> = (0..2).map(|i| crate::recorded_chunk(&actor_view, &pc, 5, i, 3, 4)).collect();
        let old: Vec<Rollout> = batch.iter().map(|r| Rollout { policy_version: 3, ..r.clone() }).collect();
        let a = sync.update(&batch, 5);
        let b = lagged.update(&old, 5);
        assert_eq!((a.policy_lag_max, b.policy_lag_max), (0, 2));
        assert!(b.behaviour_log_ratio_abs < 1e-4, "θ_k re-evaluates its own data: {b:?}");
        assert_eq!(a.behaviour_log_ratio_abs, 0.0);
        for (x, y, what) in [(a.policy_loss, b.policy_loss, "policy"), (a.value_loss, b.value_loss, "value"), (a.approx_kl, b.approx_kl, "kl")] {
            assert!((x - y).abs() < 1e-4 * (1.0 + x.abs()), "{what}: {x} vs {y}");
        }
        let (oa, ob) = (outputs(&sync, &batch[0]), outputs(&lagged, &batch[0]));
        let diff = oa.iter().zip(&ob).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(diff < 1e-4, "the updated networks differ by up to {diff}");
        assert!(oa.iter().zip(&outputs(&Ppo::new(PpoConfig::default(), pc.clone(), 11, Device::flex().autodiff()), &batch[0])).any(|(x, y)| x != y));
    }

    #[test]
    fn a_behaviour_policy_unlike_the_current_one_is_corrected_and_reported() {
        let pc = PolicyConfig::fast(14);
        let mut ppo = Ppo::new(PpoConfig::default(), pc.clone(), 11, Device::flex().autodiff());
        let behaviour = pc.init(99, &Device::flex());
        let batch: Vec<Rollout> = (0..2).map(|i| crate::recorded_chunk(&behaviour, &pc, 4, i, 3, 4)).collect();
        let s = ppo.update(&batch, 5);
        assert_eq!(s.policy_lag_max, 1);
        assert!(s.behaviour_log_ratio_abs > 1e-3, "{s:?}");
        assert!(s.behaviour_truncated_fraction > 0.0 && s.behaviour_truncated_fraction < 1.0, "{s:?}");
        assert!(s.policy_loss.is_finite() && s.value_loss.is_finite());
        // The same data as if it were current: a different update (no correction).
        let mut plain = Ppo::new(PpoConfig::default(), pc.clone(), 11, Device::flex().autodiff());
        let current: Vec<Rollout> = batch.iter().map(|r| Rollout { policy_version: 5, ..r.clone() }).collect();
        let p = plain.update(&current, 5);
        assert!((p.value_loss - s.value_loss).abs() > 1e-6, "V-trace targets differ from the behaviour's GAE");
    }

    #[test]
    fn log_std_init_sets_the_initial_sigma_and_nothing_else() {
        let pc = PolicyConfig::fast(2);
        let dev = Device::flex().autodiff();
        let ls = |p: &Ppo| p.model.log_std().into_data().try_into_vec::<f32>().unwrap();
        let paper = Ppo::new(PpoConfig::default(), pc.clone(), 3, dev.clone());
        let narrow = Ppo::new(PpoConfig { log_std_init: -1.0, ..PpoConfig::default() }, pc.clone(), 3, dev);
        assert_eq!(ls(&paper), vec![0.0, 0.0]);
        assert_eq!(ls(&narrow), vec![-1.0, -1.0]);
        // The same seed gives the same weights otherwise: the means agree.
        let r = crate::recorded_chunk(&paper.model.valid(), &pc, 0, 1, 3, 4);
        let (a, b) = (paper.proximal(&paper.model.valid(), &r), narrow.proximal(&narrow.model.valid(), &r));
        assert_eq!(a.values, b.values);
        assert_ne!(a.logp, b.logp);
        assert!(PpoConfig { log_std_init: f32::NAN, ..PpoConfig::default() }.validate().is_err());
    }

    #[test]
    fn reward_scale_equals_feeding_scaled_rewards() {
        let pc = PolicyConfig::fast(14);
        let dev = Device::flex().autodiff();
        let mut scaled = Ppo::new(PpoConfig { reward_scale: 0.25, ..PpoConfig::default() }, pc.clone(), 11, dev.clone());
        let mut plain = Ppo::new(PpoConfig::default(), pc.clone(), 11, dev);
        let batch: Vec<Rollout> = (0..2).map(|i| crate::recorded_chunk(&plain.model.valid(), &pc, 5, i, 3, 4)).collect();
        let quartered: Vec<Rollout> = batch.iter().map(|r| Rollout { rewards: r.rewards.iter().map(|x| x * 0.25).collect(), ..r.clone() }).collect();
        let (a, b) = (scaled.update(&batch, 5), plain.update(&quartered, 5));
        assert_eq!((a.policy_loss, a.value_loss), (b.policy_loss, b.value_loss));
        assert_eq!(outputs(&scaled, &batch[0]), outputs(&plain, &batch[0]));
        // …and unlike the unscaled update.
        let mut unscaled = Ppo::new(PpoConfig::default(), pc.clone(), 11, Device::flex().autodiff());
        assert_ne!(unscaled.update(&batch, 5).value_loss, a.value_loss);
        assert!(PpoConfig { reward_scale: 0.0, ..PpoConfig::default() }.validate().is_err());
    }

    #[test]
    fn the_mean_preactivation_penalty_brings_a_saturated_speed_mean_back() {
        // A network whose speed mean sits deep in the tanh's flat tail (z₀ ≈ 8 on every row):
        // the policy gradient barely reaches it, the penalty does.
        let pc = PolicyConfig::fast(14);
        let dev = Device::flex().autodiff();
        let saturated = || {
            let mut net = pc.init(3, &dev);
            net.fc_mean.bias = Some(burn::module::Param::from_tensor(Tensor::<1>::from_data(TensorData::new(vec![8.0f32, 0.0], [2]), &dev)));
            net
        };
        let cfg = |l2: f32| PpoConfig { lr: 0.05, linear_lr_decay: false, mean_preactivation_l2: l2, ..PpoConfig::default() };
        let batch: Vec<Rollout> = (0..2).map(|i| crate::recorded_chunk(&saturated().valid(), &pc, 0, i, 3, 4)).collect();
        let train = |l2: f32| {
            let mut ppo = Ppo::with_model(cfg(l2), pc.clone(), saturated(), 3, dev.clone());
            (0..6).map(|j| ppo.update(&batch, j).speed_saturated_fraction).collect::<Vec<f64>>()
        };
        let (plain, penalised) = (train(0.0), train(1.0));
        assert_eq!(plain[0], 1.0, "every row starts saturated: {plain:?}");
        assert!(plain[5] > 0.9, "without the penalty the mean stays saturated: {plain:?} against {penalised:?}");
        assert!(penalised[5] < 0.1, "with it the mean comes back: {penalised:?}");
        assert!(PpoConfig { mean_preactivation_l2: -1.0, ..PpoConfig::default() }.validate().is_err());
    }

    #[test]
    fn a_finite_but_extreme_reward_skips_the_step_and_leaves_the_weights_as_they_were() {
        let pc = PolicyConfig::fast(14);
        let dev = Device::flex().autodiff();
        let mut ppo = Ppo::new(PpoConfig::default(), pc.clone(), 3, dev);
        let mut r = crate::recorded_chunk(&ppo.model.valid(), &pc, 0, 1, 3, 4);
        r.rewards[5] = 3e38; // finite (admission bounds refuse it; this is the second line); its square is not
        let stats = ppo.update(&[r.clone()], 0);
        // Every epoch has the extreme sequence in one minibatch: that step, and only it, goes.
        assert_eq!(stats.skipped_minibatches, ppo.cfg.epochs, "{stats:?}");
        assert!(outputs(&ppo, &r).iter().all(|x| x.is_finite()), "non-finite weights");
        assert!(stats.value_loss.is_finite(), "{stats:?}");
        // The next, sane batch trains as usual.
        r.rewards[5] = 0.5;
        let stats = ppo.update(&[r], 1);
        assert_eq!(stats.skipped_minibatches, 0);
        assert!(stats.value_loss.is_finite() && stats.grad_norm > 0.0, "{stats:?}");
    }

    #[test]
    fn the_kernel_pool_size_does_not_change_an_update() {
        // `paper` widths, so that burn splits the matmuls across the pool's threads: a minibatch
        // of 90 steps with 1–4 visible pedestrians each gives ≈ 225 rows × 512 × 512
        // multiply-adds per projection, above burn-flex's parallel threshold of 192³.
        let run = |threads: usize| probe_update(PolicyConfig::paper(14), PpoConfig { epochs: 1, ..PpoConfig::default() }, threads);
        assert_eq!(run(1), run(2));
    }

    /// One update of a fresh `pc` network on 2 chunks × 3 envs, on a pool of `threads`: its
    /// losses and diagnostics, and the updated network's outputs on chunk 0.
    fn probe_update(pc: PolicyConfig, cfg: PpoConfig, threads: usize) -> ([f64; 6], Vec<f32>) {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let mut ppo = Ppo::new(cfg, pc.clone(), 11, Device::flex().autodiff());
            let batch: Vec<Rollout> = (0..2).map(|i| crate::recorded_chunk(&ppo.model.valid(), &pc, 0, i, 3, 4)).collect();
            let s = ppo.update(&batch, 0);
            ([s.policy_loss, s.value_loss, s.entropy, s.grad_norm, s.clip_fraction, s.approx_kl], outputs(&ppo, &batch[0]))
        })
    }

    /// Two updates that differ by rounding only.
    fn assert_close(a: &([f64; 6], Vec<f32>), b: &([f64; 6], Vec<f32>), what: &str) {
        for (x, y) in a.0.iter().zip(&b.0) {
            assert!((x - y).abs() <= 1e-5 * (1.0 + x.abs()), "{what}: {:?} against {:?}", b.0, a.0);
        }
        let diff = a.1.iter().zip(&b.1).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(diff < 1e-4, "{what}: the updated networks differ by up to {diff}");
    }

    #[test]
    fn sharded_gradients_are_the_single_pass_gradients_up_to_rounding() {
        // 2 minibatches of 3 sequences: 2 shards hold 2 and 1 of them, so the shares (2/3, 1/3)
        // are unequal and a wrong weighting would show in the gradient norm.
        let sharded = |shards: usize, threads: usize| probe_update(PolicyConfig::fast(14), PpoConfig { epochs: 2, shards, ..PpoConfig::default() }, threads);
        let one = sharded(1, 2);
        for shards in [2, 3] {
            let a = sharded(shards, 1);
            assert_eq!(a, sharded(shards, 2), "{shards} shards: the pool size changed the update");
            assert_close(&one, &a, &format!("{shards} shards"));
        }
        assert_eq!(sharded(8, 2), sharded(3, 2), "more shards than sequences: one sequence each");
        assert!(PpoConfig { shards: 0, ..PpoConfig::default() }.validate().is_err());
    }

    #[test]
    fn fused_linear_pairs_change_an_update_only_by_rounding() {
        let fused = |on: bool| probe_update(PolicyConfig::fast(14), PpoConfig { epochs: 2, fused_linear_pairs: on, ..PpoConfig::default() }, 1);
        let (separate, joined) = (fused(false), fused(true));
        assert_ne!(separate, joined, "the option changes nothing");
        assert_close(&separate, &joined, "fused linear pairs");
    }

    #[test]
    fn the_arrival_order_of_two_actors_chunks_does_not_change_the_update() {
        let pc = PolicyConfig::fast(14);
        let dev = Device::flex().autodiff();
        let mut first = Ppo::new(PpoConfig::default(), pc.clone(), 11, dev.clone());
        let mut second = Ppo::new(PpoConfig::default(), pc.clone(), 11, dev);
        let mut batch: Vec<Rollout> = (0..2).map(|i| crate::recorded_chunk(&first.model.valid(), &pc, 5, i, 3, 4)).collect();
        batch[1].actor_id = "other".into();
        let a = first.update(&batch, 5);
        batch.reverse();
        let b = second.update(&batch, 5);
        assert_eq!((a.policy_loss, a.value_loss, a.grad_norm), (b.policy_loss, b.value_loss, b.grad_norm));
        assert_eq!(outputs(&first, &batch[0]), outputs(&second, &batch[0]));
    }
}
