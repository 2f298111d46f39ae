//! The actor-critic `selfAttn_merge_SRNN` (spec §4): robot embedding, pedestrian self-attention,
//! robot–pedestrian attention, a masked GRU, actor and critic heads, free log-std.
//!
//! burn 0.22 has no backend type parameter: a tensor's backend lives in its `Device`. The actor
//! runs this network on `Device::flex()` (no autodiff), the learner on `Device::flex().autodiff()`
//! — same module type, same code.
//!
//! Absent pedestrian slots are never computed: the per-pedestrian layers see only the
//! `Σ n_b` valid rows, and only the two attentions use a `[B, S = max n]` padded layout with
//! key masks. [`PolicyNet::forward_dense`] is the authors' all-slots computation, kept as the
//! reference the tests compare against.

use burn::module::Param;
use burn::nn::Linear;
use burn::prelude::*;
use burn::tensor::activation::{relu, sigmoid, softmax};
use burn::tensor::{Device, Int, Tensor, TensorData};

use crowdnav_env::{ObsLayout, ROBOT_WIDTH};

use crate::config::{InputFrame, PolicyConfig};
use crate::init::{InitRng, LinearInit, linear, orthogonal, param1, param2, uniform};
use crate::obs::{ObsBatch, PAD};

/// Score of a masked key: far below any real score, so its softmax weight is exactly 0 in f32
/// (PyTorch uses −∞ in the MHA and −1e9 in the robot–human attention; both give weight 0 here).
const MASKED: f32 = -1e9;

/// PyTorch `nn.GRU` cell (one layer): gate rows stacked r, z, n; the reset gate multiplies the
/// *projected* hidden state (`reset_after`), exactly as spec §4.2 item 7.
#[derive(Module, Debug)]
pub struct GruCell {
    /// `[3H, in]`, PyTorch `weight_ih_l0`.
    pub weight_ih: Param<Tensor<2>>,
    /// `[3H, H]`, PyTorch `weight_hh_l0`.
    pub weight_hh: Param<Tensor<2>>,
    pub bias_ih: Param<Tensor<1>>,
    pub bias_hh: Param<Tensor<1>>,
}

impl GruCell {
    /// `x W_ihᵀ + b_ih` for many rows at once (hoisted out of the time loop).
    pub fn input_projection(&self, x: Tensor<2>) -> Tensor<2> {
        x.matmul(self.weight_ih.val().transpose()) + self.bias_ih.val().unsqueeze::<2>()
    }

    /// One step from a precomputed input projection `gi [B,3H]` and the (already masked) state.
    pub fn step(&self, gi: Tensor<2>, h: Tensor<2>) -> Tensor<2> {
        let hid = h.dims()[1];
        let gh = h.clone().matmul(self.weight_hh.val().transpose()) + self.bias_hh.val().unsqueeze::<2>();
        let r = sigmoid(gi.clone().narrow(1, 0, hid) + gh.clone().narrow(1, 0, hid));
        let z = sigmoid(gi.clone().narrow(1, hid, hid) + gh.clone().narrow(1, hid, hid));
        let n = (gi.narrow(1, 2 * hid, hid) + r * gh.narrow(1, 2 * hid, hid)).tanh();
        // (1 − z) ⊙ n + z ⊙ h
        n.clone() + z * (h - n)
    }

    /// `h' = GRU(x, h)`.
    pub fn forward(&self, x: Tensor<2>, h: Tensor<2>) -> Tensor<2> {
        self.step(self.input_projection(x), h)
    }
}

/// torch `nn.MultiheadAttention` (batch-first, dropout 0): its own q/k/v in-projection
/// (PyTorch `in_proj_weight` rows split into `query`, `key`, `value`) and `out_proj` (`output`).
#[derive(Module, Debug)]
pub struct MultiHeadAttention {
    pub query: Linear,
    pub key: Linear,
    pub value: Linear,
    pub output: Linear,
    pub heads: usize,
}

impl MultiHeadAttention {
    /// Scaled dot-product attention of already in-projected `q, k, v [B,S,A]` with an additive key
    /// mask `key_bias [B,1,1,S]` (0 valid, −1e9 padded); returns the heads concatenated, before
    /// `out_proj`, `[B,S,A]`.
    fn attend(&self, q: Tensor<3>, k: Tensor<3>, v: Tensor<3>, key_bias: Tensor<4>) -> Tensor<3> {
        let [b, s, a] = q.dims();
        let hd = a / self.heads;
        let split = |t: Tensor<3>| t.reshape([b, s, self.heads, hd]).swap_dims(1, 2); // [B,h,S,hd]
        let (q, k, v) = (split(q), split(k), split(v));
        let scores = q.matmul(k.swap_dims(2, 3)).mul_scalar(1.0 / (hd as f32).sqrt()) + key_bias;
        let w = softmax(scores, 3);
        w.matmul(v).swap_dims(1, 2).reshape([b, s, a])
    }
}

/// The actor-critic. Field names follow the PyTorch state dict of spec §4.1 where one exists.
#[derive(Module, Debug)]
pub struct PolicyNet {
    /// R1: `[vx,vy,px,py,r,gx,gy,v_pref,θ]` → robot embedding.
    pub robot_linear: Linear,
    /// S1, S2: pedestrian embedding.
    pub spatial_embed_0: Linear,
    pub spatial_embed_2: Linear,
    /// S3: the extra q/k/v linears in front of the MHA's own in-projection.
    pub q_linear: Linear,
    pub k_linear: Linear,
    pub v_linear: Linear,
    /// S4.
    pub multihead_attn: MultiHeadAttention,
    /// S5: per-pedestrian feature h_i.
    pub spatial_linear: Linear,
    /// A1 (robot query), A2 (pedestrian key).
    pub temporal_edge_layer: Linear,
    pub spatial_edge_layer: Linear,
    /// G1 (robot part of the GRU input), G2 (attention part).
    pub encoder_linear: Linear,
    pub edge_attention_embed: Linear,
    /// G3.
    pub gru: GruCell,
    /// G4 (no activation).
    pub output_linear: Linear,
    /// P1.
    pub actor_0: Linear,
    pub actor_2: Linear,
    /// V1, V2.
    pub critic_0: Linear,
    pub critic_2: Linear,
    pub critic_linear: Linear,
    /// M1: μ = tanh(fc_mean(f_a)).
    pub fc_mean: Linear,
    /// M2: state-independent log σ, one per action dim, starts at 0.
    pub log_std: Param<Tensor<1>>,
    /// `slots / √rh_attn_dim` (7.5 for the paper's 60 slots): fixed by the config, never by the
    /// tensor size, so packed batches give the same numbers.
    pub rh_score_scale: f32,
    pub hidden: usize,
    #[module(skip)]
    pub input_frame: InputFrame,
}

/// `[vx, vy, px, py, r, gx, gy, v_pref, θ]` rows → `[vx, vy, gx−px, gy−py, r, cos θ, sin θ,
/// v_pref, |g−p|/10]` (see [`InputFrame::GoalRelative`]).
pub fn goal_relative(robot: &[f32]) -> Vec<f32> {
    robot
        .chunks_exact(ROBOT_WIDTH)
        .flat_map(|u| {
            let [vx, vy, px, py, r, gx, gy, v_pref, theta] = u.try_into().expect("rows of 9");
            let (dx, dy) = (gx - px, gy - py);
            [vx, vy, dx, dy, r, theta.cos(), theta.sin(), v_pref, (dx * dx + dy * dy).sqrt() / 10.0]
        })
        .collect()
}

/// The batch in each AV's heading frame (see [`InputFrame::Ego`]): robot rows become
/// `[v_fwd, v_lat, g_fwd, g_lat, r, cos β, sin β, v_pref, |g−p|/10]`; pedestrian rows are rotated
/// by −θ, padding rows (first entry [`PAD`]) are left as they are. The spatial width says what a
/// row holds (spec §2.2): 2 / 14 are offsets only; 42 is an offset, a 2×2 dummy, 6 offsets and 6
/// row-major 2×2 covariances.
pub fn ego_frame(obs: &ObsBatch) -> ObsBatch {
    let mut out = obs.clone();
    let (w, s) = (obs.width, obs.slots);
    let layout = ObsLayout::of_width(w).expect("a batch has one of the env's layouts");
    let (offsets, covs) = (layout.offsets(), layout.covariances());
    for (b, u) in obs.robot.chunks_exact(ROBOT_WIDTH).enumerate() {
        let [vx, vy, px, py, r, gx, gy, v_pref, theta] = u.try_into().expect("robot rows");
        let (c, sn) = (theta.cos(), theta.sin());
        let rot = |x: f32, y: f32| (c * x + sn * y, -sn * x + c * y);
        let (v_fwd, v_lat) = rot(vx, vy);
        let (g_fwd, g_lat) = rot(gx - px, gy - py);
        let dist = (g_fwd * g_fwd + g_lat * g_lat).sqrt();
        let (cb, sb) = if dist > 0.0 { (g_fwd / dist, g_lat / dist) } else { (1.0, 0.0) };
        out.robot[b * ROBOT_WIDTH..(b + 1) * ROBOT_WIDTH].copy_from_slice(&[v_fwd, v_lat, g_fwd, g_lat, r, cb, sb, v_pref, dist / 10.0]);
        for row in out.spatial[b * s * w..(b + 1) * s * w].chunks_exact_mut(w) {
            if row[0] == PAD {
                continue;
            }
            for &k in &offsets {
                (row[k], row[k + 1]) = rot(row[k], row[k + 1]);
            }
            for &k in &covs {
                // x_ego = M x with M = [[c, s], [−s, c]], so Σ_ego = M Σ Mᵀ.
                let (a, bb, d) = (row[k], row[k + 1], row[k + 3]);
                let xx = c * c * a + 2.0 * c * sn * bb + sn * sn * d;
                let yy = sn * sn * a - 2.0 * c * sn * bb + c * c * d;
                let xy = (c * c - sn * sn) * bb + c * sn * (d - a);
                row[k..k + 4].copy_from_slice(&[xx, xy, xy, yy]);
            }
        }
    }
    out
}

/// Outputs of a batched forward over `rows` observations.
#[derive(Clone, Debug)]
pub struct PolicyOutput {
    /// V(s), `[rows]`.
    pub value: Tensor<1>,
    /// μ = tanh(M1(f_a)), `[rows, 2]`.
    pub mean: Tensor<2>,
    /// z = M1(f_a), μ before the tanh, `[rows, 2]`: where |z| is large, tanh′(z) lets almost no
    /// gradient through to μ (`ppo.mean_preactivation_l2`).
    pub mean_preactivation: Tensor<2>,
    /// The GRU state after the last step, `[B, hidden]`.
    pub hidden: Tensor<2>,
}

/// Plain-data result of [`PolicyNet::act`].
#[derive(Clone, Debug, PartialEq)]
pub struct ActOutput {
    pub value: Vec<f32>,
    /// `[B, 2]` row-major.
    pub mean: Vec<f32>,
    /// `[B, hidden]` row-major.
    pub hidden: Vec<f32>,
}

impl PolicyConfig {
    /// The network with spec §4.1's initialisation, drawn from a ChaCha stream seeded by `seed`.
    pub fn init(&self, seed: u64, device: &Device) -> PolicyNet {
        self.build(&mut InitRng::new(seed), false, device)
    }

    /// An all-zero network of the right shapes: cheap to build, for loading a weight record into.
    pub fn init_zeros(&self, device: &Device) -> PolicyNet {
        self.build(&mut InitRng::new(0), true, device)
    }

    fn build(&self, rng: &mut InitRng, zeros: bool, device: &Device) -> PolicyNet {
        assert!(self.attn_dim.is_multiple_of(self.heads), "attn_dim must be a multiple of heads");
        let pick = |i: LinearInit| if zeros { LinearInit::Zeros } else { i };
        let torch = pick(LinearInit::TorchDefault);
        let orth2 = pick(LinearInit::Orthogonal(std::f64::consts::SQRT_2));
        let mut lin = |i, o, init| linear(rng, i, o, init, device);
        let a = self.attn_dim;
        let robot_linear = lin(9, self.robot_embed, orth2);
        let spatial_embed_0 = lin(self.spatial_width, self.spatial_embed, torch);
        let spatial_embed_2 = lin(self.spatial_embed, a, torch);
        let q_linear = lin(a, a, torch);
        let k_linear = lin(a, a, torch);
        let v_linear = lin(a, a, torch);
        // MHA in_proj: Xavier-uniform on the stacked [3A, A] matrix, bias 0; out_proj: default
        // weight, bias 0 (torch `_reset_parameters`).
        let xavier = (6.0 / (4 * a) as f64).sqrt();
        let in_proj = if zeros { vec![0.0; 3 * a * a] } else { uniform(rng, 3 * a * a, xavier) };
        let part = |k: usize| crate::init::linear_from_torch(&in_proj[k * a * a..(k + 1) * a * a], vec![0.0; a], a, a, device);
        let (query, key, value) = (part(0), part(1), part(2));
        let mut output = linear(rng, a, a, torch, device);
        output.bias = Some(param1(vec![0.0; a], device));
        let multihead_attn = MultiHeadAttention { query, key, value, output, heads: self.heads };
        let mut lin = |i, o, init| linear(rng, i, o, init, device);
        let spatial_linear = lin(a, self.human_feat, orth2);
        let temporal_edge_layer = lin(self.robot_embed, self.rh_attn_dim, torch);
        let spatial_edge_layer = lin(self.human_feat, self.rh_attn_dim, torch);
        let encoder_linear = lin(self.robot_embed, self.gru_embed, torch);
        let edge_attention_embed = lin(self.human_feat, self.gru_embed, torch);
        let (h, g) = (self.hidden, self.gru_input());
        let (w_ih, w_hh) = if zeros {
            (vec![0.0; 3 * h * g], vec![0.0; 3 * h * h])
        } else {
            // One orthogonal [3H, in] matrix per weight; the gate blocks alone are not orthogonal.
            (orthogonal(rng, 3 * h, g, 1.0), orthogonal(rng, 3 * h, h, 1.0))
        };
        let gru = GruCell {
            weight_ih: param2(w_ih, [3 * h, g], device),
            weight_hh: param2(w_hh, [3 * h, h], device),
            bias_ih: param1(vec![0.0; 3 * h], device),
            bias_hh: param1(vec![0.0; 3 * h], device),
        };
        let mut lin = |i, o, init| linear(rng, i, o, init, device);
        let output_linear = lin(h, self.gru_out, torch);
        let actor_0 = lin(self.gru_out, self.mlp, orth2);
        let actor_2 = lin(self.mlp, self.mlp, orth2);
        let critic_0 = lin(self.gru_out, self.mlp, orth2);
        let critic_2 = lin(self.mlp, self.mlp, orth2);
        let critic_linear = lin(self.mlp, 1, orth2);
        let fc_mean = lin(self.mlp, self.action_dim, pick(LinearInit::Orthogonal(1.0)));
        PolicyNet {
            robot_linear,
            spatial_embed_0,
            spatial_embed_2,
            q_linear,
            k_linear,
            v_linear,
            multihead_attn,
            spatial_linear,
            temporal_edge_layer,
            spatial_edge_layer,
            encoder_linear,
            edge_attention_embed,
            gru,
            output_linear,
            actor_0,
            actor_2,
            critic_0,
            critic_2,
            critic_linear,
            fc_mean,
            log_std: param1(vec![self.log_std_init; self.action_dim], device),
            rh_score_scale: self.rh_score_scale(),
            input_frame: self.input_frame,
            hidden: self.hidden,
        }
    }
}

/// Index and mask tensors that map the `Σ n_b` valid rows to the `[B, S]` padded layout.
struct Layout {
    b: usize,
    s: usize,
    nv: usize,
    /// `[B·S]`: position of slot (b, j) in the valid rows, or `nv` (an appended zero row) if padded.
    pad_idx: Tensor<1, Int>,
    /// `[Nv]`: flat `b·S + j` of each valid row.
    valid_idx: Tensor<1, Int>,
    /// `[Nv]`: env index b of each valid row.
    row_env: Tensor<1, Int>,
    /// `[B, S]`: 0 for valid keys, −1e9 for padded ones.
    key_bias: Tensor<2>,
}

impl Layout {
    fn new(obs: &ObsBatch, device: &Device) -> Self {
        let (b, s) = (obs.batch, obs.slots);
        let nv: usize = obs.detected.iter().sum();
        let mut pad_idx = vec![nv as i64; b * s];
        let mut valid_idx = Vec::with_capacity(nv);
        let mut row_env = Vec::with_capacity(nv);
        let mut key_bias = vec![MASKED; b * s];
        let mut k = 0i64;
        for (e, &n) in obs.detected.iter().enumerate() {
            for j in 0..n {
                pad_idx[e * s + j] = k;
                valid_idx.push((e * s + j) as i64);
                row_env.push(e as i64);
                key_bias[e * s + j] = 0.0;
                k += 1;
            }
        }
        let int = |v: Vec<i64>| {
            let n = v.len();
            Tensor::<1, Int>::from_data(TensorData::new(v, [n]), device)
        };
        Self {
            b,
            s,
            nv,
            pad_idx: int(pad_idx),
            valid_idx: int(valid_idx),
            row_env: int(row_env),
            key_bias: Tensor::<2>::from_data(TensorData::new(key_bias, [b, s]), device),
        }
    }

    /// Valid rows `[Nv, F]` → padded `[B, S, F]` (padded slots zero).
    fn pad(&self, rows: Tensor<2>) -> Tensor<3> {
        let f = rows.dims()[1];
        let zero = Tensor::<2>::zeros([1, f], &rows.device());
        Tensor::cat(vec![rows, zero], 0).select(0, self.pad_idx.clone()).reshape([self.b, self.s, f])
    }

    /// Padded `[B, S, F]` → valid rows `[Nv, F]`.
    fn unpad(&self, t: Tensor<3>) -> Tensor<2> {
        let f = t.dims()[2];
        t.reshape([self.b * self.s, f]).select(0, self.valid_idx.clone())
    }
}

/// `second(first(x))` as one linear: `x·W + b` with `W = W₁W₂` and `b = b₁W₂ + b₂`, one `[rows,
/// in] × [in, out]` matmul instead of two once the `in·mid·out` product is paid. Built from the
/// parameters' values, so gradients reach all four parameters through it.
#[derive(Clone, Debug)]
struct FoldedLinear {
    weight: Tensor<2>,
    bias: Option<Tensor<1>>,
}

impl FoldedLinear {
    fn new(first: &Linear, second: &Linear) -> Self {
        let w2 = second.weight.val();
        let out = w2.dims()[1];
        let carried = first.bias.as_ref().map(|b| b.val().unsqueeze::<2>().matmul(w2.clone()).reshape([out]));
        let bias = match (carried, &second.bias) {
            (Some(c), Some(b)) => Some(c + b.val()),
            (Some(c), None) => Some(c),
            (None, b) => b.as_ref().map(|b| b.val()),
        };
        FoldedLinear { weight: first.weight.val().matmul(w2), bias }
    }

    fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let y = x.matmul(self.weight.clone());
        match &self.bias {
            Some(b) => y + b.clone().unsqueeze::<2>(),
            None => y,
        }
    }
}

/// The pedestrian layers' four linear pairs (S3 then the MHA in-projection, ×3; the MHA
/// out-projection then S5), each folded into one [`FoldedLinear`].
#[derive(Clone, Debug)]
struct FoldedPairs {
    query: FoldedLinear,
    key: FoldedLinear,
    value: FoldedLinear,
    output: FoldedLinear,
}

/// A network for acting only (actors, `eval`), optionally with its linear pairs folded once
/// when it is built ([`FoldedPairs`]): 4 of the 7 `attn_dim²` multiply-adds per pedestrian row
/// gone at every step, whatever the batch, where [`PolicyNet::forward_sequence_fused`] pays the
/// products on every call. It owns its network, so the folded weights cannot fall behind a
/// training step; outputs equal [`PolicyNet::act`]'s up to rounding.
#[derive(Clone, Debug)]
pub struct ActingPolicy {
    net: PolicyNet,
    folded: Option<FoldedPairs>,
}

impl ActingPolicy {
    pub fn new(net: PolicyNet, fused_linear_pairs: bool) -> Self {
        let folded = fused_linear_pairs.then(|| {
            let mha = &net.multihead_attn;
            FoldedPairs {
                query: FoldedLinear::new(&net.q_linear, &mha.query),
                key: FoldedLinear::new(&net.k_linear, &mha.key),
                value: FoldedLinear::new(&net.v_linear, &mha.value),
                output: FoldedLinear::new(&mha.output, &net.spatial_linear),
            }
        });
        ActingPolicy { net, folded }
    }

    pub fn net(&self) -> &PolicyNet {
        &self.net
    }

    /// [`PolicyNet::act`], with the folded pairs when built with them.
    pub fn act(&self, obs: &ObsBatch, h_prev: &[f32], masks: &[f32], device: &Device) -> ActOutput {
        let features = match &self.folded {
            Some(pairs) => Features::Folded(pairs),
            None => Features::Packed,
        };
        self.net.act_with(obs, h_prev, masks, device, features)
    }
}

/// How [`PolicyNet::graph_features`] computes: over the valid rows only, the same with linear
/// pairs fused on the call or folded beforehand, or the authors' way over every slot.
#[derive(Clone, Copy)]
enum Features<'a> {
    Packed,
    PackedFused,
    Folded(&'a FoldedPairs),
    Dense,
}

fn tensor2(v: Vec<f32>, shape: [usize; 2], device: &Device) -> Tensor<2> {
    Tensor::<2>::from_data(TensorData::new(v, shape), device)
}

impl PolicyNet {
    /// One step for B envs: `h_prev [B, hidden]`, `masks [B]` (0 at the first step of an episode).
    pub fn forward(&self, obs: &ObsBatch, h_prev: Tensor<2>, masks: Tensor<1>) -> PolicyOutput {
        self.forward_sequence(obs, h_prev, masks)
    }

    /// T steps of B envs (`obs` and `masks` time-major, row t·B + b; B from `h0`), unrolled one
    /// step at a time with `h ← GRU(x_t, h·m_t)` (spec §4.4). Everything but the GRU is batched
    /// over all T·B rows.
    pub fn forward_sequence(&self, obs: &ObsBatch, h0: Tensor<2>, masks: Tensor<1>) -> PolicyOutput {
        let x = self.graph_features(obs, &h0.device(), Features::Packed);
        self.recurrent_heads(x, h0, masks)
    }

    /// [`forward_sequence`](Self::forward_sequence) with each pair of linears that has nothing
    /// between them (S3 then the MHA in-projection, ×3; the MHA out-projection then S5) applied
    /// as one matmul by the product of their weights ([`FoldedLinear`]): the same function up
    /// to rounding, with 4 of the 7 `attn_dim²` multiply-adds per pedestrian row gone. The
    /// products cost `attn_dim³` per call, so this pays on the learner's minibatches (thousands
    /// of rows), not on an actor's step (tens).
    pub fn forward_sequence_fused(&self, obs: &ObsBatch, h0: Tensor<2>, masks: Tensor<1>) -> PolicyOutput {
        let x = self.graph_features(obs, &h0.device(), Features::PackedFused);
        self.recurrent_heads(x, h0, masks)
    }

    /// The authors' computation: every one of `obs.slots` slots goes through the pedestrian
    /// layers, padded ones masked in the attentions. Reference for tests; same outputs as
    /// [`forward_sequence`](Self::forward_sequence) up to rounding.
    pub fn forward_dense(&self, obs: &ObsBatch, h0: Tensor<2>, masks: Tensor<1>) -> PolicyOutput {
        let x = self.graph_features(obs, &h0.device(), Features::Dense);
        self.recurrent_heads(x, h0, masks)
    }

    /// Acting on plain buffers: `h_prev [B·hidden]`, `masks [B]`.
    pub fn act(&self, obs: &ObsBatch, h_prev: &[f32], masks: &[f32], device: &Device) -> ActOutput {
        self.act_with(obs, h_prev, masks, device, Features::Packed)
    }

    fn act_with(&self, obs: &ObsBatch, h_prev: &[f32], masks: &[f32], device: &Device, features: Features) -> ActOutput {
        let b = obs.batch;
        assert_eq!(h_prev.len(), b * self.hidden, "h_prev must be [B, hidden]");
        assert_eq!(masks.len(), b, "masks must be [B]");
        let h = tensor2(h_prev.to_vec(), [b, self.hidden], device);
        let m = Tensor::<1>::from_data(TensorData::new(masks.to_vec(), [b]), device);
        let x = self.graph_features(obs, device, features);
        let out = self.recurrent_heads(x, h, m);
        let v = |t: TensorData| t.try_into_vec::<f32>().expect("f32 tensor");
        ActOutput { value: v(out.value.into_data()), mean: v(out.mean.into_data()), hidden: v(out.hidden.into_data()) }
    }

    /// log σ, `[action_dim]`.
    pub fn log_std(&self) -> Tensor<1> {
        self.log_std.val()
    }

    /// GRU input `[rows, 2·gru_embed]` = cat(ReLU(G1(r)), ReLU(G2(c))) (spec §4.2 items 1–6).
    fn graph_features(&self, obs: &ObsBatch, device: &Device, features: Features) -> Tensor<2> {
        let ego;
        let obs = if self.input_frame == InputFrame::Ego {
            ego = ego_frame(obs);
            &ego
        } else {
            obs
        };
        let b = obs.batch;
        let robot = if self.input_frame == InputFrame::GoalRelative { goal_relative(&obs.robot) } else { obs.robot.clone() };
        let r = relu(self.robot_linear.forward(tensor2(robot, [b, ROBOT_WIDTH], device)));
        let a = self.temporal_edge_layer.forward(r.clone()); // [B, rh]
        let layout = Layout::new(obs, device);
        let (s, d) = (obs.slots, obs.width);
        let c = if matches!(features, Features::Dense) {
            let x = tensor2(obs.spatial.clone(), [b * s, d], device);
            let pad = |t: Tensor<2>| {
                let f = t.dims()[1];
                t.reshape([b, s, f])
            };
            let unpad = |t: Tensor<3>| {
                let f = t.dims()[2];
                t.reshape([b * s, f])
            };
            let hum = self.pedestrian_features(x, pad, unpad, &layout, features);
            let f = hum.dims()[1];
            let keys = pad(self.spatial_edge_layer.forward(hum.clone())); // [B, S, rh]
            let scores = keys.matmul(a.unsqueeze_dim::<3>(2)).reshape([b, s]); // [B, S]
            self.rh_attention(scores, hum.reshape([b, s, f]), &layout)
        } else {
            let x = tensor2(obs.valid_rows(), [layout.nv, d], device);
            let hum = self.pedestrian_features(x, |t| layout.pad(t), |t| layout.unpad(t), &layout, features);
            let keys = self.spatial_edge_layer.forward(hum.clone()); // [Nv, rh]
            let a_rows = a.select(0, layout.row_env.clone());
            let scores = (keys * a_rows).sum_dim(1); // [Nv, 1]
            let scores = layout.pad(scores).reshape([b, s]);
            self.rh_attention(scores, layout.pad(hum), &layout)
        };
        Tensor::cat(vec![relu(self.encoder_linear.forward(r)), relu(self.edge_attention_embed.forward(c))], 1)
    }

    /// Embedding → S3 → MHA → S5 for the rows given (`pad`/`unpad` map rows to and from the
    /// `[B, S, ·]` attention layout; fused or folded pairs: see
    /// [`forward_sequence_fused`](Self::forward_sequence_fused), [`ActingPolicy`]). Returns h_i of
    /// the same rows.
    fn pedestrian_features(
        &self,
        x: Tensor<2>,
        pad: impl Fn(Tensor<2>) -> Tensor<3>,
        unpad: impl Fn(Tensor<3>) -> Tensor<2>,
        layout: &Layout,
        features: Features,
    ) -> Tensor<2> {
        let pair = |first: &Linear, second: &Linear, folded: fn(&FoldedPairs) -> &FoldedLinear, x: Tensor<2>| match features {
            Features::Folded(pairs) => folded(pairs).forward(x),
            Features::PackedFused => FoldedLinear::new(first, second).forward(x),
            Features::Packed | Features::Dense => second.forward(first.forward(x)),
        };
        let e = relu(self.spatial_embed_2.forward(relu(self.spatial_embed_0.forward(x))));
        let mha = &self.multihead_attn;
        let q = pad(pair(&self.q_linear, &mha.query, |p| &p.query, e.clone()));
        let k = pad(pair(&self.k_linear, &mha.key, |p| &p.key, e.clone()));
        let v = pad(pair(&self.v_linear, &mha.value, |p| &p.value, e));
        let key_bias = layout.key_bias.clone().reshape([layout.b, 1, 1, layout.s]);
        let z = unpad(mha.attend(q, k, v, key_bias));
        relu(pair(&mha.output, &self.spatial_linear, |p| &p.output, z))
    }

    /// α = softmax(score·scale, masked), c = Σ α_i h_i; `scores [B,S]`, `hum [B,S,F]` → `[B,F]`.
    fn rh_attention(&self, scores: Tensor<2>, hum: Tensor<3>, layout: &Layout) -> Tensor<2> {
        let alpha = softmax(scores.mul_scalar(self.rh_score_scale) + layout.key_bias.clone(), 1);
        let f = hum.dims()[2];
        alpha.unsqueeze_dim::<3>(1).matmul(hum).reshape([layout.b, f])
    }

    /// GRU over T = rows / B steps, then G4 and the heads over all rows.
    fn recurrent_heads(&self, x: Tensor<2>, h0: Tensor<2>, masks: Tensor<1>) -> PolicyOutput {
        let rows = x.dims()[0];
        let b = h0.dims()[0];
        assert!(b > 0 && rows.is_multiple_of(b), "rows {rows} is not a multiple of B = {b}");
        assert_eq!(masks.dims()[0], rows, "masks must have one entry per row");
        let t_len = rows / b;
        let gi = self.gru.input_projection(x);
        let masks = masks.unsqueeze_dim::<2>(1); // [rows, 1]
        let mut h = h0;
        let mut hs = Vec::with_capacity(t_len);
        for t in 0..t_len {
            let m = masks.clone().narrow(0, t * b, b);
            h = self.gru.step(gi.clone().narrow(0, t * b, b), h * m);
            hs.push(h.clone());
        }
        let hs = if t_len == 1 { h.clone() } else { Tensor::cat(hs, 0) };
        let o = self.output_linear.forward(hs);
        let f_a = self.actor_2.forward(self.actor_0.forward(o.clone()).tanh()).tanh();
        let f_c = self.critic_2.forward(self.critic_0.forward(o).tanh()).tanh();
        let value = self.critic_linear.forward(f_c).reshape([rows]);
        let mean_preactivation = self.fc_mean.forward(f_a);
        let mean = mean_preactivation.clone().tanh();
        PolicyOutput { value, mean, mean_preactivation, hidden: h }
    }
}
