//! Hand-tuned f32 inference of the PCG network (spec `predictor.md` §3): one LSTM step for a
//! batch of rows, with the four gates fused into one `[320 → 512]` product (input and recurrent
//! weights stacked), AVX2/FMA kernels (portable fallback otherwise), and vectorisable polynomial
//! `exp` for the gate activations.
//!
//! The gate sums run in two parts, each gate accumulating over `k` in ascending order from its
//! bias. The 192 embedding inputs are mostly zero (ReLU, and dropout halves the rest: about 15 of
//! 192 are non-zero with dropout, 29 without), so each row adds only the weight rows of its
//! non-zero inputs; then the 128 dense hidden-state inputs go through a 6×16 micro-kernel over
//! blocks of rows. Skipping a zero term leaves the sum unchanged, and every row is computed by the
//! same sequence of operations whatever the other rows are (a last block of fewer than 6 rows
//! runs the same per-row sequence), so a row's result does not depend on how it was batched: the
//! exact cache in [`crate::cache`] relies on this.

use crate::grid::SECTORS;
use crate::weights::{EMB, GATES, HID, OUT, Params, X};

/// Columns of a weight panel (two AVX registers).
const NC: usize = 16;
/// Rows of the micro-kernel.
const MR: usize = 6;
/// Inner dimension of the fused product: embeddings then hidden state.
pub const K: usize = X + HID;

/// The network, rearranged for the fast step.
#[derive(Debug, Clone)]
pub struct FastNet {
    /// The three embeddings (e_pos, e_ped, e_veh): weights transposed to `[input][unit]` so that
    /// the units vectorise, and biases.
    emb_w: [Vec<f32>; 3],
    emb_b: [Vec<f32>; 3],
    /// Embedding-input weights `[X][GATES]`: one gate row per input.
    w_x: Vec<f32>,
    /// Hidden-state weights `[GATES / NC][HID][NC]`: panel `p` holds gates `p·16 .. p·16+16`, k-major.
    panels: Vec<f32>,
    bias: Vec<f32>,
    out_w: Vec<f32>,
    out_b: Vec<f32>,
    /// False for a model trained without dropout: masks are then ignored.
    dropout: bool,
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
        let w_x = (0..X * GATES).map(|t| p.weight_ih[(t % GATES) * X + t / GATES]).collect();
        let mut panels = vec![0.0f32; GATES * HID];
        for j in 0..GATES {
            let (pi, c) = (j / NC, j % NC);
            for k in 0..HID {
                panels[(pi * HID + k) * NC + c] = p.weight_hh[j * HID + k];
            }
        }
        let bias = (0..GATES).map(|j| p.bias_ih[j] + p.bias_hh[j]).collect();
        #[cfg(target_arch = "x86_64")]
        let avx2 = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
        #[cfg(not(target_arch = "x86_64"))]
        let avx2 = false;
        // `[unit][input]` → `[input][unit]`.
        let transpose = |w: &[f32], inputs: usize| -> Vec<f32> { (0..inputs * EMB).map(|t| w[(t % EMB) * inputs + t / EMB]).collect() };
        FastNet {
            emb_w: [transpose(&p.in_w, 2), transpose(&p.ped_w, SECTORS), transpose(&p.veh_w, SECTORS)],
            emb_b: [p.in_b.clone(), p.ped_b.clone(), p.veh_b.clone()],
            w_x,
            panels,
            bias,
            out_w: p.out_w.clone(),
            out_b: p.out_b.clone(),
            dropout: p.trained_with_dropout,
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
    pub fn embed(&self, d: [f32; 2], g_ped: &[f32; SECTORS], g_veh: &[f32; SECTORS], masks: Option<[u64; 3]>, x: &mut [f32]) {
        let masks = masks.filter(|_| self.dropout);
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            // SAFETY: the CPU supports AVX2 and FMA (checked at construction).
            unsafe { embed_avx2(self, d, g_ped, g_veh, masks, x) };
            return;
        }
        embed_rows(self, d, g_ped, g_veh, masks, x);
    }

    /// One LSTM step for `n` rows. `scratch.x` holds `n` rows of `K` inputs (embeddings from
    /// [`FastNet::embed`], then `h`), `c` the `n × 128` cell states (updated in place); the new
    /// hidden states go to `h_out` (`n × 128`) and the raw outputs `(μx, μy, s_x, s_y, r)` to `o`.
    pub fn step(&self, n: usize, scratch: &mut Scratch, c: &mut [f32], h_out: &mut [f32], o: &mut [[f32; OUT]]) {
        assert!(scratch.x.len() >= n * K, "scratch.x holds the inputs of every row");
        scratch.z.resize(n * GATES, 0.0);
        self.gates(n, &scratch.x, &mut scratch.z);
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            // SAFETY: as above.
            unsafe { cell_avx2(self, n, &scratch.z, c, h_out, o) };
            return;
        }
        cell_rows(self, n, &mut scratch.z, c, h_out, o);
    }

    fn gates(&self, n: usize, x: &[f32], z: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            // SAFETY: the CPU supports AVX2 and FMA (checked at construction).
            unsafe { gates_avx2(self, n, x, z) };
            return;
        }
        gates_portable(self, n, x, z);
    }
}

// The embedding is written once and compiled twice, plain and with AVX2 (where its loops
// vectorise 8-wide); neither uses FMA contraction, so both give the same bits.

#[inline(always)]
fn embed_rows(net: &FastNet, d: [f32; 2], g_ped: &[f32; SECTORS], g_veh: &[f32; SECTORS], masks: Option<[u64; 3]>, x: &mut [f32]) {
    let inputs: [&[f32]; 3] = [&d, g_ped, g_veh];
    for (l, inp) in inputs.into_iter().enumerate() {
        let (w, b) = (&net.emb_w[l], &net.emb_b[l]);
        let mut v = [0.0f32; EMB];
        // Grid inputs are mostly zero; a zero input adds nothing.
        for (k, &g) in inp.iter().enumerate().filter(|(_, g)| **g != 0.0) {
            let wk = &w[k * EMB..(k + 1) * EMB];
            for j in 0..EMB {
                v[j] += wk[j] * g;
            }
        }
        // Inverted dropout: kept units ×2, dropped ones 0 (32-bit halves of the mask vectorise).
        let (bits, scale) = masks.map_or((u64::MAX, 1.0), |m| (m[l], 2.0));
        let halves = [bits as u32, (bits >> 32) as u32];
        let xl = &mut x[EMB * l..EMB * (l + 1)];
        for j in 0..EMB {
            let keep = ((halves[j / 32] >> (j % 32)) & 1) as f32 * scale;
            xl[j] = (v[j] + b[j]).max(0.0) * keep;
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn embed_avx2(net: &FastNet, d: [f32; 2], g_ped: &[f32; SECTORS], g_veh: &[f32; SECTORS], masks: Option<[u64; 3]>, x: &mut [f32]) {
    embed_rows(net, d, g_ped, g_veh, masks, x)
}

/// Gate activations, cell and hidden update and output layer of `n` rows of gate sums `z`.
#[inline(always)]
fn cell_rows(net: &FastNet, n: usize, z: &mut [f32], c: &mut [f32], h_out: &mut [f32], o: &mut [[f32; OUT]]) {
    for r in 0..n {
        let z = &mut z[r * GATES..(r + 1) * GATES];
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
        for (m, om) in o[r].iter_mut().enumerate() {
            let w = &net.out_w[m * HID..(m + 1) * HID];
            let mut acc = [0.0f32; 8];
            for k in (0..HID).step_by(8) {
                for l in 0..8 {
                    acc[l] += w[k + l] * hr[k + l];
                }
            }
            *om = ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7])) + net.out_b[m];
        }
    }
}

/// [`cell_rows`] in AVX2/FMA, one pass over the 128 units (FMA in the `exp` polynomial and the
/// output layer, so the last bits differ from the portable path).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn cell_avx2(net: &FastNet, n: usize, z: &[f32], c: &mut [f32], h_out: &mut [f32], o: &mut [[f32; OUT]]) {
    use std::arch::x86_64::*;
    assert!(z.len() >= n * GATES && c.len() >= n * HID && h_out.len() >= n * HID && o.len() >= n && net.out_w.len() == OUT * HID);
    for (r, or) in o[..n].iter_mut().enumerate() {
        // SAFETY: r < n, and z, c and h_out hold n rows (asserted above); AVX2/FMA are enabled.
        unsafe {
            let zr = z.as_ptr().add(r * GATES);
            let cr = c.as_mut_ptr().add(r * HID);
            let hr = h_out.as_mut_ptr().add(r * HID);
            let mut acc = [_mm256_setzero_ps(); OUT];
            // Two groups of 8 units per iteration: independent chains for the out-of-order core.
            for j in (0..HID).step_by(16) {
                let js = [j, j + 8];
                let gate = |q: usize| js.map(|j| _mm256_loadu_ps(zr.add(q * HID + j)));
                let (zi, zf, zg, zo) = (gate(0), gate(1), gate(2), gate(3));
                let mut h = [_mm256_setzero_ps(); 2];
                for u in 0..2 {
                    let (i, f, g, og) = (sigmoid8(zi[u]), sigmoid8(zf[u]), tanh8(zg[u]), sigmoid8(zo[u]));
                    let cv = _mm256_fmadd_ps(f, _mm256_loadu_ps(cr.add(js[u])), _mm256_mul_ps(i, g));
                    _mm256_storeu_ps(cr.add(js[u]), cv);
                    h[u] = _mm256_mul_ps(og, tanh8(cv));
                    _mm256_storeu_ps(hr.add(js[u]), h[u]);
                }
                for (m, a) in acc.iter_mut().enumerate() {
                    let w = net.out_w.as_ptr().add(m * HID + j);
                    *a = _mm256_fmadd_ps(_mm256_loadu_ps(w.add(8)), h[1], _mm256_fmadd_ps(_mm256_loadu_ps(w), h[0], *a));
                }
            }
            for (m, a) in acc.iter().enumerate() {
                let mut l = [0.0f32; 8];
                _mm256_storeu_ps(l.as_mut_ptr(), *a);
                or[m] = ((l[0] + l[1]) + (l[2] + l[3])) + ((l[4] + l[5]) + (l[6] + l[7])) + net.out_b[m];
            }
        }
    }
}

fn gates_portable(net: &FastNet, n: usize, x: &[f32], z: &mut [f32]) {
    for r in 0..n {
        let zr = &mut z[r * GATES..(r + 1) * GATES];
        zr.copy_from_slice(&net.bias);
        for (k, &xv) in x[r * K..r * K + X].iter().enumerate() {
            if xv != 0.0 {
                let w = &net.w_x[k * GATES..(k + 1) * GATES];
                for j in 0..GATES {
                    zr[j] += xv * w[j];
                }
            }
        }
    }
    for p in 0..GATES / NC {
        let panel = &net.panels[p * HID * NC..(p + 1) * HID * NC];
        for rb in (0..n).step_by(MR) {
            let rows = MR.min(n - rb);
            let mut acc = [[0.0f32; NC]; MR];
            for (r, a) in acc[..rows].iter_mut().enumerate() {
                a.copy_from_slice(&z[(rb + r) * GATES + p * NC..(rb + r) * GATES + (p + 1) * NC]);
            }
            for k in 0..HID {
                let w = &panel[k * NC..(k + 1) * NC];
                for (r, a) in acc[..rows].iter_mut().enumerate() {
                    let xv = x[(rb + r) * K + X + k];
                    for cc in 0..NC {
                        a[cc] += xv * w[cc];
                    }
                }
            }
            for (r, a) in acc[..rows].iter().enumerate() {
                z[(rb + r) * GATES + p * NC..(rb + r) * GATES + (p + 1) * NC].copy_from_slice(a);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gates_avx2(net: &FastNet, n: usize, x: &[f32], z: &mut [f32]) {
    use std::arch::x86_64::*;
    assert!(x.len() >= n * K && z.len() >= n * GATES);
    assert!(net.w_x.len() == X * GATES && net.panels.len() == GATES * HID && net.bias.len() == GATES);
    let zp = z.as_mut_ptr();
    // Embedding inputs: per row, the weight rows of its non-zero inputs, 64 gates at a time in
    // eight registers.
    let mut nz = [0usize; X];
    for r in 0..n {
        let xr = &x[r * K..r * K + X];
        let mut m = 0;
        for q in (0..X).step_by(8) {
            // SAFETY: q + 8 ≤ X = xr.len().
            let v = unsafe { _mm256_loadu_ps(xr.as_ptr().add(q)) };
            let mut bits = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_NEQ_UQ>(v, _mm256_setzero_ps())) as u32;
            while bits != 0 {
                nz[m] = q + bits.trailing_zeros() as usize;
                m += 1;
                bits &= bits - 1;
            }
        }
        for c in (0..GATES).step_by(64) {
            // SAFETY: r < n, c + 64 ≤ GATES and k < X (asserted above).
            unsafe {
                let b = net.bias.as_ptr().add(c);
                let mut a: [__m256; 8] = std::array::from_fn(|q| _mm256_loadu_ps(b.add(8 * q)));
                for &k in &nz[..m] {
                    let v = _mm256_broadcast_ss(&xr[k]);
                    let w = net.w_x.as_ptr().add(k * GATES + c);
                    for (q, acc) in a.iter_mut().enumerate() {
                        *acc = _mm256_fmadd_ps(v, _mm256_loadu_ps(w.add(8 * q)), *acc);
                    }
                }
                let dst = zp.add(r * GATES + c);
                for (q, acc) in a.iter().enumerate() {
                    _mm256_storeu_ps(dst.add(8 * q), *acc);
                }
            }
        }
    }
    // Hidden-state inputs: blocks of 6 rows (and one block of the remaining rows), continuing
    // from the sums above. Skipped when every row is at its first step (h = 0 adds nothing).
    if (0..n).all(|r| x[r * K + X..(r + 1) * K].iter().all(|&v| v == 0.0)) {
        return;
    }
    let (full, rest) = (n / MR * MR, n % MR);
    for p in 0..GATES / NC {
        // SAFETY: every block's rows are < n and its gates < GATES (asserted above).
        unsafe {
            let panel = net.panels.as_ptr().add(p * HID * NC);
            let block = |rb: usize| (x.as_ptr().add(rb * K + X), zp.add(rb * GATES + p * NC));
            for rb in (0..full).step_by(MR) {
                let (xb, zb) = block(rb);
                hidden_block::<MR>(panel, xb, zb);
            }
            if rest > 0 {
                let (xb, zb) = block(full);
                match rest {
                    1 => hidden_block::<1>(panel, xb, zb),
                    2 => hidden_block::<2>(panel, xb, zb),
                    3 => hidden_block::<3>(panel, xb, zb),
                    4 => hidden_block::<4>(panel, xb, zb),
                    _ => hidden_block::<5>(panel, xb, zb),
                }
            }
        }
    }
}

/// `R` rows × 16 gates of the hidden-state product: `z[r] += Σ_k h[r][k] · panel[k]`, `k`
/// ascending (the same per-row sequence for every `R`). `x` points at row 0's `h`, `z` at row 0's
/// first gate of the panel; rows are `K` and `GATES` apart.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn hidden_block<const R: usize>(panel: *const f32, x: *const f32, z: *mut f32) {
    use std::arch::x86_64::*;
    // SAFETY: the caller passes pointers to R rows of GATES gates and a full panel (its contract).
    unsafe {
        let mut a: [[__m256; 2]; R] = std::array::from_fn(|r| [_mm256_loadu_ps(z.add(r * GATES)), _mm256_loadu_ps(z.add(r * GATES + 8))]);
        for k in 0..HID {
            let w0 = _mm256_loadu_ps(panel.add(k * NC));
            let w1 = _mm256_loadu_ps(panel.add(k * NC + 8));
            for (r, acc) in a.iter_mut().enumerate() {
                let v = _mm256_broadcast_ss(&*x.add(r * K + k));
                acc[0] = _mm256_fmadd_ps(v, w0, acc[0]);
                acc[1] = _mm256_fmadd_ps(v, w1, acc[1]);
            }
        }
        for (r, acc) in a.iter().enumerate() {
            _mm256_storeu_ps(z.add(r * GATES), acc[0]);
            _mm256_storeu_ps(z.add(r * GATES + 8), acc[1]);
        }
    }
}

/// 1.5·2²³: adding it rounds to an integer (no rounding instruction needed), which is then the
/// difference of the bit patterns (no float → int conversion either).
const MAGIC: f32 = 12_582_912.0;
/// ln 2 split in two for the range reduction (Cephes).
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
/// The Cephes `expf` polynomial, highest degree first.
#[allow(clippy::excessive_precision)]
const EXP_POLY: [f32; 6] = [1.987_569_1e-4, 1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 1.666_666_5e-1, 5.000_000_1e-1];

/// `exp(x)` for |x| ≲ 87, relative error ≈ 2e-7 (Cephes `expf` polynomial), written so that
/// loops over slices vectorise.
#[inline(always)]
pub fn exp_fast(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // n = round(x / ln 2).
    let t = x * std::f32::consts::LOG2_E + MAGIC;
    let n = t - MAGIC;
    let r = x - n * LN2_HI - n * LN2_LO;
    let r2 = r * r;
    let mut p = EXP_POLY[0];
    for c in &EXP_POLY[1..] {
        p = p * r + c;
    }
    let e = p * r2 + r + 1.0;
    let n_int = (t.to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32);
    e * f32::from_bits(((n_int + 127) as u32) << 23)
}

/// [`exp_fast`] on 8 lanes, with FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
fn exp8(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    let set = _mm256_set1_ps;
    let x = _mm256_min_ps(_mm256_max_ps(x, set(-87.0)), set(88.0));
    let t = _mm256_fmadd_ps(x, set(std::f32::consts::LOG2_E), set(MAGIC));
    let n = _mm256_sub_ps(t, set(MAGIC));
    let r = _mm256_fnmadd_ps(n, set(LN2_LO), _mm256_fnmadd_ps(n, set(LN2_HI), x));
    let r2 = _mm256_mul_ps(r, r);
    let mut p = set(EXP_POLY[0]);
    for &c in &EXP_POLY[1..] {
        p = _mm256_fmadd_ps(p, r, set(c));
    }
    let e = _mm256_add_ps(_mm256_fmadd_ps(p, r2, r), set(1.0));
    let n_int = _mm256_sub_epi32(_mm256_castps_si256(t), _mm256_set1_epi32(MAGIC.to_bits() as i32));
    let pow2 = _mm256_slli_epi32::<23>(_mm256_add_epi32(n_int, _mm256_set1_epi32(127)));
    _mm256_mul_ps(e, _mm256_castsi256_ps(pow2))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
fn sigmoid8(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    let one = _mm256_set1_ps(1.0);
    _mm256_div_ps(one, _mm256_add_ps(one, exp8(_mm256_sub_ps(_mm256_setzero_ps(), x))))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
fn tanh8(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    let one = _mm256_set1_ps(1.0);
    let e = exp8(_mm256_add_ps(x, x));
    _mm256_sub_ps(one, _mm256_div_ps(_mm256_set1_ps(2.0), _mm256_add_ps(e, one)))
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

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx2_activations_match_std() {
        use std::arch::x86_64::*;
        if !(std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")) {
            return;
        }
        for k in (-400..400).step_by(8) {
            let x: [f32; 8] = std::array::from_fn(|l| (k + l as i32) as f32 * 0.05);
            let (mut e, mut t, mut s) = ([0.0f32; 8], [0.0f32; 8], [0.0f32; 8]);
            // SAFETY: AVX2 and FMA are available (checked above).
            unsafe {
                let v = _mm256_loadu_ps(x.as_ptr());
                _mm256_storeu_ps(e.as_mut_ptr(), exp8(v));
                _mm256_storeu_ps(t.as_mut_ptr(), tanh8(v));
                _mm256_storeu_ps(s.as_mut_ptr(), sigmoid8(v));
            }
            for l in 0..8 {
                let want = (x[l] as f64).exp();
                assert!(((e[l] as f64 - want) / want).abs() < 1e-6, "exp {}", x[l]);
                assert!((t[l] - x[l].tanh()).abs() < 3e-7, "tanh {}", x[l]);
                assert!((s[l] - 1.0 / (1.0 + (-x[l]).exp())).abs() < 3e-7, "sigmoid {}", x[l]);
            }
        }
    }
}
