//! Seeded initialisers of spec §4.1, drawn from our own ChaCha stream (not burn's global RNG) so
//! the same seed gives the same network on every backend and thread count.

use burn::module::Param;
use burn::nn::Linear;
use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A seeded source of uniform and Gaussian draws.
pub struct InitRng(ChaCha8Rng);

impl InitRng {
    pub fn new(seed: u64) -> Self {
        Self(ChaCha8Rng::seed_from_u64(seed))
    }

    /// U[0, 1) with 53 random bits.
    pub fn unit(&mut self) -> f64 {
        (self.0.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    /// N(0, 1) by Box–Muller.
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.unit(); // (0, 1]
        let u2 = self.unit();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// PyTorch's `nn.init.orthogonal_` on a weight of PyTorch shape `[rows, cols]`, returned row-major
/// in that shape: Gaussian matrix, QR of the taller orientation with sign(diag R) fixed (modified
/// Gram–Schmidt, re-orthogonalised once, yields exactly the R-positive Q), times `gain`.
pub fn orthogonal(rng: &mut InitRng, rows: usize, cols: usize, gain: f64) -> Vec<f32> {
    let (m, n) = if rows >= cols { (rows, cols) } else { (cols, rows) };
    // a[j] is column j (length m) of the tall m×n matrix; draw in PyTorch's [rows, cols] order.
    let mut flat = vec![0.0f64; rows * cols];
    for v in flat.iter_mut() {
        *v = rng.normal();
    }
    let mut a: Vec<Vec<f64>> = (0..n).map(|j| (0..m).map(|i| if rows >= cols { flat[i * cols + j] } else { flat[j * cols + i] }).collect()).collect();
    for j in 0..n {
        for _pass in 0..2 {
            for k in 0..j {
                let d: f64 = (0..m).map(|i| a[j][i] * a[k][i]).sum();
                let (head, tail) = a.split_at_mut(j);
                for i in 0..m {
                    tail[0][i] -= d * head[k][i];
                }
            }
        }
        let norm = a[j].iter().map(|x| x * x).sum::<f64>().sqrt();
        for x in a[j].iter_mut() {
            *x /= norm;
        }
    }
    let mut out = vec![0.0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            let v = if rows >= cols { a[c][r] } else { a[r][c] };
            out[r * cols + c] = (gain * v) as f32;
        }
    }
    out
}

/// `len` values from U(−bound, bound).
pub fn uniform(rng: &mut InitRng, len: usize, bound: f64) -> Vec<f32> {
    (0..len).map(|_| rng.uniform(-bound, bound) as f32).collect()
}

pub fn param2(v: Vec<f32>, shape: [usize; 2], device: &Device) -> Param<Tensor<2>> {
    Param::from_tensor(Tensor::<2>::from_data(TensorData::new(v, shape), device))
}

pub fn param1(v: Vec<f32>, device: &Device) -> Param<Tensor<1>> {
    let n = v.len();
    Param::from_tensor(Tensor::<1>::from_data(TensorData::new(v, [n]), device))
}

/// A burn `Linear` from a PyTorch-layout weight `[out, in]` (transposed to burn's `[in, out]`).
pub fn linear_from_torch(w: &[f32], b: Vec<f32>, d_in: usize, d_out: usize, device: &Device) -> Linear {
    let mut wt = vec![0.0f32; w.len()];
    for o in 0..d_out {
        for i in 0..d_in {
            wt[i * d_out + o] = w[o * d_in + i];
        }
    }
    Linear { weight: param2(wt, [d_in, d_out], device), bias: Some(param1(b, device)) }
}

/// How a Linear is initialised.
#[derive(Clone, Copy, Debug)]
pub enum LinearInit {
    /// PyTorch default: W, b ~ U(±1/√fan_in).
    TorchDefault,
    /// Orthogonal W with this gain, b = 0.
    Orthogonal(f64),
    /// All zeros (a skeleton that a weight record overwrites).
    Zeros,
}

pub fn linear(rng: &mut InitRng, d_in: usize, d_out: usize, init: LinearInit, device: &Device) -> Linear {
    let (w, b) = match init {
        LinearInit::TorchDefault => {
            let k = 1.0 / (d_in as f64).sqrt();
            let w = uniform(rng, d_in * d_out, k);
            (w, uniform(rng, d_out, k))
        }
        LinearInit::Orthogonal(gain) => (orthogonal(rng, d_out, d_in, gain), vec![0.0; d_out]),
        LinearInit::Zeros => (vec![0.0; d_in * d_out], vec![0.0; d_out]),
    };
    linear_from_torch(&w, b, d_in, d_out, device)
}
