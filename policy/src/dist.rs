//! The diagonal Gaussian of spec §4.2 item 10: mean μ from the network, state-independent σ =
//! exp(log_std). Not squashed: samples are unbounded, the env clips (spec §5).

use burn::tensor::Tensor;
use rand::Rng;

/// ½ ln(2π).
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_7;

/// log π(a) = Σ_d [−(a_d − μ_d)²/(2σ_d²) − log σ_d − ½ ln 2π], `actions, mean [N,2]`,
/// `log_std [2]` → `[N]`. Differentiable in `mean` and `log_std`.
pub fn log_prob(actions: Tensor<2>, mean: Tensor<2>, log_std: Tensor<1>) -> Tensor<1> {
    let n = actions.dims()[0];
    let ls = log_std.unsqueeze::<2>(); // [1, 2]
    let inv_var = ls.clone().mul_scalar(-2.0).exp();
    let z = (actions - mean).square() * inv_var;
    let per_dim = z.mul_scalar(-0.5) - ls.add_scalar(HALF_LN_2PI);
    per_dim.sum_dim(1).reshape([n])
}

/// Entropy averaged over the action dims (the batch mean is the same, σ being state
/// independent): mean_d(½ ln(2πe) + log σ_d), `[1]`. 1.4189 at init.
pub fn entropy(log_std: Tensor<1>) -> Tensor<1> {
    log_std.add_scalar(0.5 + HALF_LN_2PI).mean()
}

/// [`log_prob`] on plain buffers (what an actor stores), `[N·2]` each → `[N]`.
pub fn log_prob_slice(actions: &[f32], mean: &[f32], log_std: &[f32]) -> Vec<f32> {
    let d = log_std.len();
    assert_eq!(actions.len(), mean.len());
    actions
        .chunks(d)
        .zip(mean.chunks(d))
        .map(|(a, m)| {
            let mut lp = 0.0f64;
            for k in 0..d {
                let ls = log_std[k] as f64;
                let z = (a[k] as f64 - m[k] as f64) / ls.exp();
                lp += -0.5 * z * z - ls - HALF_LN_2PI;
            }
            lp as f32
        })
        .collect()
}

/// a = μ + σ·ε, ε ~ N(0, I) (Box–Muller on `rng`), `mean [N·2]` → `[N·2]`.
pub fn sample(mean: &[f32], log_std: &[f32], rng: &mut impl Rng) -> Vec<f32> {
    let d = log_std.len();
    fn unit(rng: &mut impl Rng) -> f64 {
        (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    mean.iter()
        .enumerate()
        .map(|(i, &m)| {
            let u1 = 1.0 - unit(rng);
            let u2 = unit(rng);
            let eps = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
            (m as f64 + (log_std[i % d] as f64).exp() * eps) as f32
        })
        .collect()
}
