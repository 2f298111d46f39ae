//! `crowdnav bench ppo`: the PPO update alone, on a batch shaped like the training runs' (2 × 16
//! env sequences of 30 steps, the network's own sampled actions on random observations), with
//! its FLOP count and the machine's matmul rate at the update's widest matrix shape, so the
//! distance to the arithmetic floor is one printed ratio.

use std::time::Instant;

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use crowdnav_learner::{Ppo, PpoConfig, recorded_chunk};
use crowdnav_policy::PolicyConfig;
use serde::Serialize;

/// What to time.
#[derive(Debug, Clone)]
pub struct PpoBench {
    pub name: String,
    pub network: PolicyConfig,
    pub ppo: PpoConfig,
    /// Chunks per batch and envs per chunk (the training runs: 2 actors × 16 envs).
    pub chunks: usize,
    pub envs: usize,
    /// Visible pedestrians per step are drawn from 1..=slots (HBS: 4 on average, so 8).
    pub slots: usize,
    /// Timed updates (one more, untimed, warms up).
    pub updates: usize,
}

#[derive(Debug, Serialize)]
pub struct PpoReport {
    pub network: String,
    pub spatial_width: usize,
    pub samples_per_update: usize,
    pub update_s_median: f64,
    pub update_s: Vec<f64>,
    /// Forward + backward (≈ 3× forward) over every sample of every epoch.
    pub gflop_per_update: f64,
    pub achieved_gflops: f64,
    /// burn's matmul on this machine at `[rows, w] × [w, w]`: a minibatch's rows, the widest layer.
    pub matmul_shape: [usize; 3],
    pub matmul_gflops: f64,
    pub fraction_of_matmul_rate: f64,
    /// The optional burn features this binary was built with (`simd`).
    pub burn_features: Vec<&'static str>,
    /// Threads of the rayon pool the update's kernels ran on (`--threads`).
    pub kernel_threads: usize,
    /// `[ppo] shards`: groups per minibatch whose gradients ran in parallel.
    pub shards: usize,
    /// `[ppo] fused_linear_pairs` (the FLOP count above is the fused one then).
    pub fused_linear_pairs: bool,
    /// The untimed first update's losses: the batch and the seed are fixed, so two builds that
    /// print different values here differ in numerics (a reduction order), not only in speed.
    pub first_update: FirstUpdate,
}

#[derive(Debug, Serialize)]
pub struct FirstUpdate {
    pub policy_loss: f64,
    pub value_loss: f64,
    pub grad_norm: f64,
}

pub fn measure(b: &PpoBench) -> anyhow::Result<PpoReport> {
    let dev = Device::flex().autodiff();
    let mut ppo = Ppo::new(b.ppo.clone(), b.network.clone(), 7, dev);
    let actor_view = ppo.model.valid();
    let batch: Vec<_> = (0..b.chunks).map(|i| recorded_chunk(&actor_view, &b.network, 0, i as u64, b.envs, b.slots)).collect();
    let samples: usize = batch.iter().map(|r| r.steps * r.envs).sum();
    let visible: Vec<usize> = batch.iter().flat_map(|r| r.visible.iter().map(|&v| v as usize)).collect();
    // Per step the network runs on B envs at once; FLOPs scale with the visible rows.
    let mut forward = visible.chunks(b.envs).map(|step| b.network.flops_per_step(step)).sum::<u64>() as f64;
    if b.ppo.fused_linear_pairs {
        // 4 of the 7 a² multiply-adds per pedestrian row go; the 4 weight products come per
        // forward call, one per shard of each minibatch.
        let (a, f) = (b.network.attn_dim as f64, b.network.human_feat as f64);
        let rows: usize = visible.iter().sum();
        let calls = (b.ppo.minibatches * b.ppo.shards) as f64;
        forward += 2.0 * (calls * (3.0 * a * a * a + a * a * f) - 4.0 * a * a * rows as f64);
    }
    let flop = 3.0 * b.ppo.epochs as f64 * forward;
    let first = ppo.update(&batch, 0);
    let mut times = Vec::with_capacity(b.updates);
    for _ in 0..b.updates {
        let t0 = Instant::now();
        let _ = ppo.update(&batch, 0);
        times.push(t0.elapsed().as_secs_f64());
    }
    let mut sorted = times.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    let shape = update_matmul_shape(samples, b.ppo.minibatches, &b.network);
    let rate = matmul_gflops(shape[0], shape[1]);
    let achieved = flop / median / 1e9;
    Ok(PpoReport {
        network: b.name.clone(),
        spatial_width: b.network.spatial_width,
        samples_per_update: samples,
        update_s_median: median,
        update_s: times,
        gflop_per_update: flop / 1e9,
        achieved_gflops: achieved,
        matmul_shape: shape,
        matmul_gflops: rate,
        fraction_of_matmul_rate: achieved / rate,
        burn_features: if cfg!(feature = "simd") { vec!["simd"] } else { Vec::new() },
        kernel_threads: rayon::current_num_threads(),
        shards: b.ppo.shards,
        fused_linear_pairs: b.ppo.fused_linear_pairs,
        first_update: FirstUpdate { policy_loss: first.policy_loss, value_loss: first.value_loss, grad_norm: first.grad_norm },
    })
}

/// The update's widest matmul, `[rows, w, w]` for `[rows, w] × [w, w]`: a minibatch of the
/// update's samples through the network's widest layer. Its rate is the floor's.
pub fn update_matmul_shape(samples: usize, minibatches: usize, network: &PolicyConfig) -> [usize; 3] {
    let width = network.attn_dim.max(network.robot_embed).max(network.mlp);
    [samples.div_ceil(minibatches), width, width]
}

/// burn's (flex) matmul rate at `[rows, w] × [w, w]`, GFLOP/s, best of a few runs.
pub fn matmul_gflops(rows: usize, w: usize) -> f64 {
    let dev = Device::flex();
    let a = Tensor::<2>::ones([rows, w], &dev);
    let m = Tensor::<2>::ones([w, w], &dev);
    let _ = a.clone().matmul(m.clone()).into_data();
    let reps = (2e9 / (2.0 * (rows * w * w) as f64)).clamp(3.0, 200.0) as usize;
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        let t0 = Instant::now();
        for _ in 0..reps {
            let _ = a.clone().matmul(m.clone()).into_data();
        }
        best = best.min(t0.elapsed().as_secs_f64() / reps as f64);
    }
    2.0 * (rows * w * w) as f64 / best / 1e9
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bench_times_real_updates_and_counts_their_flops() {
        let b = PpoBench {
            name: "fast".into(),
            network: PolicyConfig::fast(14),
            ppo: PpoConfig { epochs: 1, ..PpoConfig::default() },
            chunks: 1,
            envs: 2,
            slots: 3,
            updates: 1,
        };
        let r = measure(&b).unwrap();
        assert_eq!((r.samples_per_update, r.update_s.len()), (60, 1));
        assert!(r.update_s_median > 0.0 && r.gflop_per_update > 0.0 && r.matmul_gflops > 0.0, "{r:?}");
        assert!(r.first_update.value_loss.is_finite() && r.first_update.grad_norm > 0.0, "{r:?}");
    }
}
