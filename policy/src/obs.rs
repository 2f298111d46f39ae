//! Observation → network-input batching (spec §2). Plain f32 buffers, so actors can fill them
//! without touching burn and the learner can rebuild them from rollout tensors.

use crowdnav_env::{Observation, ROBOT_WIDTH};

/// Padding value of an absent slot (2 × sensor range, spec §2.2).
pub const PAD: f32 = 30.0;

/// A batch of `batch` observations with `slots` pedestrian rows of `width` features each.
///
/// `slots` is the tensor size of this batch, not the observation's 60: [`ObsBatch::packed`]
/// trims it to `max n`, which is exact because only rows `j < n_b` are ever read (the score
/// scale uses the config's constant slot count).
#[derive(Clone, Debug, PartialEq)]
pub struct ObsBatch {
    pub batch: usize,
    pub slots: usize,
    pub width: usize,
    /// `[batch, 9]`: `[vx, vy, px, py, r, gx, gy, v_pref, θ]` (velocity first, spec §4.2 item 1).
    pub robot: Vec<f32>,
    /// `[batch, slots, width]`, visible rows first (sorted by distance), then padding.
    pub spatial: Vec<f32>,
    /// `detected_human_num` per env (≥ 1, ≤ `slots`): key j is valid iff j < n.
    pub detected: Vec<usize>,
}

impl ObsBatch {
    /// From flat arrays: `robot [B,9]`, `spatial [B,slots,width]`, `detected [B]`.
    pub fn new(robot: Vec<f32>, spatial: Vec<f32>, detected: Vec<usize>, slots: usize, width: usize) -> Self {
        let batch = detected.len();
        assert_eq!(robot.len(), batch * ROBOT_WIDTH, "robot must be [B, {ROBOT_WIDTH}]");
        assert_eq!(spatial.len(), batch * slots * width, "spatial must be [B, slots, width]");
        for &n in &detected {
            assert!(n >= 1 && n <= slots, "detected_human_num {n} outside 1..={slots}");
        }
        Self { batch, slots, width, robot, spatial, detected }
    }

    /// Packed from env observations: only `S = max detected_human_num` rows per env are copied.
    pub fn from_observations(obs: &[&Observation]) -> Self {
        assert!(!obs.is_empty(), "empty observation batch");
        let width = obs[0].width;
        let slots = obs.iter().map(|o| o.detected_human_num()).max().unwrap_or(1);
        let mut robot = Vec::with_capacity(obs.len() * ROBOT_WIDTH);
        let mut spatial = Vec::with_capacity(obs.len() * slots * width);
        let mut detected = Vec::with_capacity(obs.len());
        for o in obs {
            assert_eq!(o.width, width, "mixed spatial-edge widths in one batch");
            robot.extend_from_slice(&o.temporal_edges);
            robot.extend_from_slice(&o.robot_node);
            let rows = (o.spatial_edges.len() / width).min(slots);
            spatial.extend_from_slice(&o.spatial_edges[..rows * width]);
            spatial.resize(spatial.len() + (slots - rows) * width, PAD);
            detected.push(o.detected_human_num());
        }
        Self::new(robot, spatial, detected, slots, width)
    }

    /// The largest `detected` of the batch.
    pub fn max_detected(&self) -> usize {
        self.detected.iter().copied().max().unwrap_or(1)
    }

    /// The same batch with `slots` trimmed to `max detected`.
    pub fn packed(&self) -> Self {
        let s = self.max_detected();
        if s == self.slots {
            return self.clone();
        }
        let mut spatial = Vec::with_capacity(self.batch * s * self.width);
        for b in 0..self.batch {
            let start = b * self.slots * self.width;
            spatial.extend_from_slice(&self.spatial[start..start + s * self.width]);
        }
        Self::new(self.robot.clone(), spatial, self.detected.clone(), s, self.width)
    }

    /// Concatenate batches of equal width (e.g. T steps of B envs, time-major), padding each to
    /// the largest `slots`.
    pub fn concat(parts: &[ObsBatch]) -> Self {
        assert!(!parts.is_empty(), "nothing to concatenate");
        let width = parts[0].width;
        let slots = parts.iter().map(|p| p.slots).max().unwrap_or(1);
        let (mut robot, mut spatial, mut detected) = (Vec::new(), Vec::new(), Vec::new());
        for p in parts {
            assert_eq!(p.width, width, "mixed spatial-edge widths");
            robot.extend_from_slice(&p.robot);
            for b in 0..p.batch {
                let start = b * p.slots * width;
                spatial.extend_from_slice(&p.spatial[start..start + p.slots * width]);
                spatial.resize(spatial.len() + (slots - p.slots) * width, PAD);
            }
            detected.extend_from_slice(&p.detected);
        }
        Self::new(robot, spatial, detected, slots, width)
    }

    /// Rows of the valid slots only, `[Σ n_b, width]`, env-major — the input of the
    /// per-pedestrian layers.
    pub(crate) fn valid_rows(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.detected.iter().sum::<usize>() * self.width);
        for (b, &n) in self.detected.iter().enumerate() {
            let start = b * self.slots * self.width;
            out.extend_from_slice(&self.spatial[start..start + n * self.width]);
        }
        out
    }
}
