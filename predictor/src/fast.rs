//! Hand-tuned f32 inference of the PCG network (spec `predictor.md` §3): one LSTM step for a
//! batch of rows, with the four gates fused into one `[320 → 512]` matrix product (input and
//! recurrent weights stacked), a 6×16 AVX2/FMA micro-kernel (portable fallback otherwise), and
//! vectorisable polynomial `exp` for the gate activations.
//!
//! Every row is computed by the same instruction sequence whatever the other rows are (the batch
//! is padded to whole micro-kernel blocks with zero rows), so a row's result does not depend on
//! how it was batched: the exact-cache in [`crate::env_predictor`] relies on this.

use crate::weights::{EMB, GATES, HID, OUT, Params, X};

/// Columns of a weight panel (two AVX registers).
const NC: usize = 16;
/// Rows of the micro-kernel.
pub const MR: usize = 6;
/// Inner dimension of the fused product: embeddings then hidden state.
pub const K: usize = X + HID;

/// The network, rearranged for the fast step.
#[derive(Debug, Clone)]
pub struct FastNet {
    in_w: Vec<f32>,
    in_b: Vec<f32>,
    ped_w: Vec<f32>,
    ped_b: Vec<f32>,
    veh_w: Vec<f32>,
    veh_b: Vec<f32>,
    /// `[GATES / NC][K][NC]`: panel `p` holds gate rows `p·16 .. p·16+16`, k-major.
    panels: Vec<f32>,
    bias: Vec<f32>,
    out_w: Vec<f32>,
    out_b: Vec<f32>,
    avx2: bool,
}

/// Scratch buffers of a batched step, reused between calls.
#[derive(Debug, Default, Clone)]
pub struct Scratch {
    pub x: Vec<f32>,
    pub z: Vec<f32>,
}

impl FastNet {
    pub fn new(p: &Params) -> FastNet {
        let mut panels = vec![0.0f32; GATES * K];
        for j in 0..GATES {
            let (pi, c) = (j / NC, j % NC);
            for k in 0..K {
                let w = if k < X { p.weight_ih[j * X + k] } else { p.weight_hh[j * HID + (k - X)] };
                panels[(pi * K + k) * NC + c] = w;
            }
        }
        let bias = (0..GATES).map(|j| p.bias_ih[j] + p.bias_hh[j]).collect();
        #[cfg(target_arch = "x86_64")]
        let avx2 = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
        #[cfg(not(target_arch = "x86_64"))]
        let avx2 = false;
        FastNet {
            in_w: p.in_w.clone(),
            in_b: p.in_b.clone(),
            ped_w: p.ped_w.clone(),
            ped_b: p.ped_b.clone(),
            veh_w: p.veh_w.clone(),
            veh_b: p.veh_b.clone(),
            panels,
            bias,
            out_w: p.out_w.clone(),
            out_b: p.out_b.clone(),
            avx2,
        }
    }

    /// Forces the portable kernel (for tests of the two paths).
    pub fn set_portable(&mut self) {
        self.avx2 = false;
    }

    /// Writes the three (dropout-masked) embeddings of one row into `x[0..192]`. `masks[l]` bit
    /// `j` keeps unit `j` of embedding `l` (order e_pos, e_ped, e_veh); `None` is dropout off.
    #[inline]
    pub fn embed(&self, d: [f32; 2], g_ped: &[f32; 8], g_veh: &[f32; 8], masks: Option<[u64; 3]>, x: &mut [f32]) {
        for j in 0..EMB {
            let v = d[0] * self.in_w[2 * j] + d[1] * self.in_w[2 * j + 1] + self.in_b[j];
            x[j] = v.max(0.0);
        }
        for (l, (w, b, g)) in [(&self.ped_w, &self.ped_b, g_ped), (&self.veh_w, &self.veh_b, g_veh)].into_iter().enumerate() {
            let off = EMB * (l + 1);
            for j in 0..EMB {
                let row = &w[8 * j..8 * j + 8];
                let mut v = 0.0f32;
                for k in 0..8 {
                    v += row[k] * g[k];
                }
                x[off + j] = (v + b[j]).max(0.0);
            }
        }
        if let Some(m) = masks {
            for (l, bits) in m.iter().enumerate() {
                for j in 0..EMB {
                    let keep = (bits >> j) & 1 == 1;
                    x[EMB * l + j] = if keep { x[EMB * l + j] * 2.0 } else { 0.0 };
                }
            }
        }
    }

    /// One LSTM step for `n` rows. `scratch.x` holds `n` rows of `K` inputs (embeddings from
    /// [`FastNet::embed`], then `h`), `c` the `n × 128` cell states (updated in place); the new
    /// hidden states go to `h_out` (`n × 128`) and the raw outputs `(μx, μy, s_x, s_y, r)` to `o`.
    pub fn step(&self, n: usize, scratch: &mut Scratch, c: &mut [f32], h_out: &mut [f32], o: &mut [[f32; OUT]]) {
        let n_pad = n.div_ceil(MR) * MR;
        scratch.x.resize(n_pad * K, 0.0);
        scratch.x[n * K..].fill(0.0);
        scratch.z.resize(n_pad * GATES, 0.0);
        self.gates(n_pad, &scratch.x, &mut scratch.z);
        for r in 0..n {
            let z = &mut scratch.z[r * GATES..(r + 1) * GATES];
            // i, f, o: sigmoid; g: tanh.
            sigmoid_in_place(&mut z[0..2 * HID]);
            tanh_in_place(&mut z[2 * HID..3 * HID]);
            sigmoid_in_place(&mut z[3 * HID..4 * HID]);
            let cr = &mut c[r * HID..(r + 1) * HID];
            let hr = &mut h_out[r * HID..(r + 1) * HID];
            for j in 0..HID {
                cr[j] = z[HID + j] * cr[j] + z[j] * z[2 * HID + j];
                hr[j] = cr[j];
            }
            tanh_in_place(hr);
            for j in 0..HID {
                hr[j] *= z[3 * HID + j];
            }
            for m in 0..OUT {
                let w = &self.out_w[m * HID..(m + 1) * HID];
                let mut acc = [0.0f32; 8];
                for k in (0..HID).step_by(8) {
                    for l in 0..8 {
                        acc[l] += w[k + l] * hr[k + l];
                    }
                }
                o[r][m] = ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7])) + self.out_b[m];
            }
        }
    }

    fn gates(&self, n_pad: usize, x: &[f32], z: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            // SAFETY: the CPU supports AVX2 and FMA (checked at construction).
            unsafe { gates_avx2(&self.panels, &self.bias, n_pad, x, z) };
            return;
        }
        gates_portable(&self.panels, &self.bias, n_pad, x, z);
    }
}

fn gates_portable(panels: &[f32], bias: &[f32], n_pad: usize, x: &[f32], z: &mut [f32]) {
    for p in 0..GATES / NC {
        let panel = &panels[p * K * NC..(p + 1) * K * NC];
        for rb in (0..n_pad).step_by(MR) {
            let mut acc = [[0.0f32; NC]; MR];
            for a in acc.iter_mut() {
                a.copy_from_slice(&bias[p * NC..(p + 1) * NC]);
            }
            for k in 0..K {
                let w = &panel[k * NC..(k + 1) * NC];
                for r in 0..MR {
                    let xv = x[(rb + r) * K + k];
                    for cc in 0..NC {
                        acc[r][cc] += xv * w[cc];
                    }
                }
            }
            for r in 0..MR {
                z[(rb + r) * GATES + p * NC..(rb + r) * GATES + (p + 1) * NC].copy_from_slice(&acc[r]);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gates_avx2(panels: &[f32], bias: &[f32], n_pad: usize, x: &[f32], z: &mut [f32]) {
    use std::arch::x86_64::*;
    assert!(panels.len() >= GATES * K && x.len() >= n_pad * K && z.len() >= n_pad * GATES);
    let pp = panels.as_ptr();
    let xp = x.as_ptr();
    let zp = z.as_mut_ptr();
    for p in 0..GATES / NC {
        let panel = unsafe { pp.add(p * K * NC) };
        let b0 = unsafe { _mm256_loadu_ps(bias.as_ptr().add(p * NC)) };
        let b1 = unsafe { _mm256_loadu_ps(bias.as_ptr().add(p * NC + 8)) };
        for rb in (0..n_pad).step_by(MR) {
            let mut a = [b0, b1, b0, b1, b0, b1, b0, b1, b0, b1, b0, b1];
            let x0 = unsafe { xp.add(rb * K) };
            for k in 0..K {
                unsafe {
                    let w0 = _mm256_loadu_ps(panel.add(k * NC));
                    let w1 = _mm256_loadu_ps(panel.add(k * NC + 8));
                    let v0 = _mm256_broadcast_ss(&*x0.add(k));
                    a[0] = _mm256_fmadd_ps(v0, w0, a[0]);
                    a[1] = _mm256_fmadd_ps(v0, w1, a[1]);
                    let v1 = _mm256_broadcast_ss(&*x0.add(K + k));
                    a[2] = _mm256_fmadd_ps(v1, w0, a[2]);
                    a[3] = _mm256_fmadd_ps(v1, w1, a[3]);
                    let v2 = _mm256_broadcast_ss(&*x0.add(2 * K + k));
                    a[4] = _mm256_fmadd_ps(v2, w0, a[4]);
                    a[5] = _mm256_fmadd_ps(v2, w1, a[5]);
                    let v3 = _mm256_broadcast_ss(&*x0.add(3 * K + k));
                    a[6] = _mm256_fmadd_ps(v3, w0, a[6]);
                    a[7] = _mm256_fmadd_ps(v3, w1, a[7]);
                    let v4 = _mm256_broadcast_ss(&*x0.add(4 * K + k));
                    a[8] = _mm256_fmadd_ps(v4, w0, a[8]);
                    a[9] = _mm256_fmadd_ps(v4, w1, a[9]);
                    let v5 = _mm256_broadcast_ss(&*x0.add(5 * K + k));
                    a[10] = _mm256_fmadd_ps(v5, w0, a[10]);
                    a[11] = _mm256_fmadd_ps(v5, w1, a[11]);
                }
            }
            for r in 0..MR {
                unsafe {
                    let dst = zp.add((rb + r) * GATES + p * NC);
                    _mm256_storeu_ps(dst, a[2 * r]);
                    _mm256_storeu_ps(dst.add(8), a[2 * r + 1]);
                }
            }
        }
    }
}

/// `exp(x)` for |x| ≲ 87, relative error ≈ 2e-7 (Cephes `expf` polynomial), written so that
/// loops over slices vectorise.
#[inline(always)]
pub fn exp_fast(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // n = round(x / ln 2) with the 1.5·2²³ trick (no rounding instruction needed).
    const MAGIC: f32 = 12_582_912.0;
    let n = (x * std::f32::consts::LOG2_E + MAGIC) - MAGIC;
    let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let r2 = r * r;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 5.000_000_1e-1;
    let e = p * r2 + r + 1.0;
    let bits = ((n as i32 + 127) as u32) << 23;
    e * f32::from_bits(bits)
}

#[inline]
fn sigmoid_in_place(v: &mut [f32]) {
    for x in v.iter_mut() {
        *x = 1.0 / (1.0 + exp_fast(-*x));
    }
}

#[inline]
fn tanh_in_place(v: &mut [f32]) {
    for x in v.iter_mut() {
        // tanh(x) = 1 − 2 / (exp(2x) + 1); absolute error ≈ 1e-7.
        *x = 1.0 - 2.0 / (exp_fast(2.0 * *x) + 1.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_fast_matches_std() {
        let mut worst = 0.0f64;
        let mut x = -80.0f32;
        while x < 80.0 {
            let rel = ((exp_fast(x) as f64 - (x as f64).exp()) / (x as f64).exp()).abs();
            worst = worst.max(rel);
            x += 0.0137;
        }
        assert!(worst < 1e-6, "{worst}");
        assert_eq!(exp_fast(-1000.0), exp_fast(-87.0));
    }

    #[test]
    fn activations_match_std() {
        let mut v: Vec<f32> = (-400..400).map(|k| k as f32 * 0.05).collect();
        let want_t: Vec<f32> = v.iter().map(|x| x.tanh()).collect();
        let want_s: Vec<f32> = v.iter().map(|x| 1.0 / (1.0 + (-x).exp())).collect();
        let mut s = v.clone();
        tanh_in_place(&mut v);
        sigmoid_in_place(&mut s);
        for k in 0..v.len() {
            assert!((v[k] - want_t[k]).abs() < 3e-7, "tanh {k}");
            assert!((s[k] - want_s[k]).abs() < 3e-7, "sigmoid {k}");
        }
    }
}
