//! Network widths (spec `policy_ppo.md` §4.1) and the two named configurations, plus the
//! parameter and FLOP counts used by tests and the performance report.

use burn::prelude::*;

/// Widths of `selfAttn_merge_SRNN`. Field names follow the layer list of spec §4.1.
#[derive(Config, Debug, PartialEq)]
pub struct PolicyConfig {
    /// D: features per pedestrian row (2 No_pred, 14 PCG/GT, 42 UAW-PCG).
    pub spatial_width: usize,
    /// H: pedestrian slots of the observation. Only enters the robot–human score scale
    /// (`slots / √rh_attn_dim` = 7.5 in the paper); the network never computes absent slots.
    #[config(default = 60)]
    pub slots: usize,
    /// R1 output (robot embedding).
    #[config(default = 256)]
    pub robot_embed: usize,
    /// S1 output (first pedestrian embedding).
    #[config(default = 128)]
    pub spatial_embed: usize,
    /// S2 output = S3 q/k/v width = MHA model width.
    #[config(default = 512)]
    pub attn_dim: usize,
    /// MHA heads (head width `attn_dim / heads`).
    #[config(default = 8)]
    pub heads: usize,
    /// S5 output: the per-pedestrian feature h_i, also the robot–human attention value.
    #[config(default = 256)]
    pub human_feat: usize,
    /// A1/A2 output (robot–human query/key width).
    #[config(default = 64)]
    pub rh_attn_dim: usize,
    /// G1 and G2 outputs each; the GRU input is twice this.
    #[config(default = 64)]
    pub gru_embed: usize,
    /// GRU hidden size (the recurrent state per environment).
    #[config(default = 128)]
    pub hidden: usize,
    /// G4 output (GRU output projection).
    #[config(default = 256)]
    pub gru_out: usize,
    /// Actor and critic MLP width (P1, V1).
    #[config(default = 256)]
    pub mlp: usize,
    /// Action dimensions (v, Δθ).
    #[config(default = 2)]
    pub action_dim: usize,
    /// Initial log σ of the free log-std (the authors': 0, σ = 1). Only the fresh init reads it.
    #[config(default = 0.0)]
    pub log_std_init: f32,
    /// The frame of the network's inputs: the authors' world frame, or one of ours.
    #[config(default = "InputFrame::World")]
    pub input_frame: InputFrame,
}

/// The frame the policy reads its inputs in (the `[run] robot_input` of a training config).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InputFrame {
    /// The authors': R1 reads `[vx, vy, px, py, r, gx, gy, v_pref, θ]` in world coordinates.
    #[default]
    World,
    /// Ours: R1 reads `[vx, vy, gx−px, gy−py, r, cos θ, sin θ, v_pref, |g−p|/10]`. Absolute HBS
    /// coordinates (x ∈ [15, 95]) and a raw θ ∈ [0, 2π) make the direction to the goal a
    /// non-linear function the network must learn first; world axes are kept, as the pedestrian
    /// rows use them.
    GoalRelative,
    /// Ours: every input in the AV's heading frame. R1 reads `[v_fwd, v_lat, g_fwd, g_lat, r,
    /// cos β, sin β, v_pref, |g−p|/10]` (β the bearing of the goal) and each visible pedestrian
    /// row is rotated by −θ (offsets x ↦ Mx, covariances Σ ↦ MΣMᵀ). In world axes "a pedestrian
    /// ahead" is a different input for every heading; here it is one, so the policy need not
    /// learn the rotation before it can learn to yield.
    Ego,
}

impl InputFrame {
    pub const ALL: [InputFrame; 3] = [InputFrame::World, InputFrame::GoalRelative, InputFrame::Ego];

    pub fn name(self) -> &'static str {
        match self {
            InputFrame::World => "world",
            InputFrame::GoalRelative => "goal-relative",
            InputFrame::Ego => "ego",
        }
    }
}

/// Parameters of the dead `human_node_final_linear` (256 → 2) that the PyTorch state dict holds but
/// the forward pass never uses; this port does not build it.
pub const DEAD_LAYER_PARAMS: usize = 256 * 2 + 2;

impl PolicyConfig {
    /// The authors' widths (spec §4.1): ≈ 2.5 M parameters, 73 % in the 512-wide self-attention.
    pub fn paper(spatial_width: usize) -> Self {
        Self::new(spatial_width)
    }

    /// Narrow widths for CPU training: 64-wide pedestrian embedding, 128-wide two-head
    /// self-attention, 128-wide features and MLPs; the GRU state stays 128 and the robot–human
    /// attention keeps width 64 so the score scale stays 7.5. About 14× fewer FLOPs per
    /// visible pedestrian than `paper` and ≈ 10× fewer per step at HBS's typical 4 visible.
    pub fn fast(spatial_width: usize) -> Self {
        Self::new(spatial_width)
            .with_robot_embed(128)
            .with_spatial_embed(64)
            .with_attn_dim(128)
            .with_heads(2)
            .with_human_feat(128)
            .with_gru_out(128)
            .with_mlp(128)
    }

    /// The multiplier of the robot–human attention scores: `slots / √rh_attn_dim` (7.5 in the
    /// paper: CrowdNav++ *multiplies* by the slot count over √d instead of dividing by √d).
    pub fn rh_score_scale(&self) -> f32 {
        self.slots as f32 / (self.rh_attn_dim as f32).sqrt()
    }

    /// GRU input width (robot part, then attention part).
    pub fn gru_input(&self) -> usize {
        2 * self.gru_embed
    }

    /// Trainable parameters of the network built from this config (excluding the dead layer;
    /// add [`DEAD_LAYER_PARAMS`] for the PyTorch state-dict count of spec §4.6).
    pub fn num_params(&self) -> usize {
        let lin = |i: usize, o: usize| i * o + o;
        let (a, h, g) = (self.attn_dim, self.hidden, self.gru_input());
        lin(9, self.robot_embed)
            + lin(self.spatial_width, self.spatial_embed)
            + lin(self.spatial_embed, a)
            + 3 * lin(a, a) // S3 q/k/v
            + 4 * lin(a, a) // S4 in-projection (3) + out_proj
            + lin(a, self.human_feat)
            + lin(self.robot_embed, self.rh_attn_dim)
            + lin(self.human_feat, self.rh_attn_dim)
            + lin(self.robot_embed, self.gru_embed)
            + lin(self.human_feat, self.gru_embed)
            + 3 * h * g + 3 * h * h + 6 * h // GRU
            + lin(h, self.gru_out)
            + lin(self.gru_out, self.mlp) + lin(self.mlp, self.mlp) // actor
            + lin(self.gru_out, self.mlp) + lin(self.mlp, self.mlp) + lin(self.mlp, 1) // critic
            + lin(self.mlp, self.action_dim) + self.action_dim // mean head + log-std
    }

    /// FLOPs (2 × multiply-accumulates of the matrix products; element-wise work not counted) of
    /// one batched forward step as this crate computes it: per-pedestrian layers only for the
    /// `n_b = detected_human_num` valid slots of each env, self-attention padded to
    /// `S = max n_b`.
    pub fn flops_per_step(&self, detected: &[usize]) -> u64 {
        let s = detected.iter().copied().max().unwrap_or(1) as u64;
        let nv: u64 = detected.iter().map(|&n| n as u64).sum();
        let b = detected.len() as u64;
        2 * (nv * self.per_slot_macs() + b * (2 * self.attn_dim as u64 * s * s + self.per_env_macs()))
    }

    /// FLOPs of the authors' computation, which runs every one of the `slots` slots per env.
    pub fn flops_per_step_dense(&self, batch: usize) -> u64 {
        let s = self.slots as u64;
        2 * batch as u64 * (s * self.per_slot_macs() + 2 * self.attn_dim as u64 * s * s + self.per_env_macs())
    }

    /// MACs per pedestrian slot: embedding, S3, MHA projections, S5, A2, robot–human weights.
    fn per_slot_macs(&self) -> u64 {
        let a = self.attn_dim as u64;
        (self.spatial_width * self.spatial_embed + self.spatial_embed * self.attn_dim) as u64
            + 7 * a * a
            + (self.attn_dim * self.human_feat + self.human_feat * self.rh_attn_dim) as u64
            + (self.rh_attn_dim + self.human_feat) as u64
    }

    /// MACs per env independent of pedestrians: robot embedding, A1, G1, G2, GRU, G4, heads.
    fn per_env_macs(&self) -> u64 {
        let (h, g, m) = (self.hidden, self.gru_input(), self.mlp);
        (crowdnav_env::ROBOT_WIDTH * self.robot_embed
            + self.robot_embed * self.rh_attn_dim
            + self.robot_embed * self.gru_embed
            + self.human_feat * self.gru_embed
            + 3 * h * (g + h)
            + h * self.gru_out
            + 2 * (self.gru_out * m + m * m)
            + m
            + m * self.action_dim) as u64
    }
}
