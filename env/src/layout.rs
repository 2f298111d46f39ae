//! The observation's layout: written by the simulator, read by the policy, the actors and the
//! replay store. One place for the widths and for where a pedestrian row keeps what (spec §10).

use crate::HORIZON;
use crate::config::{EnvConfig, PredictionMode};

/// Features of the policy's robot row: `temporal_edges` then `robot_node`, i.e. `[vx, vy, px, py,
/// r, gx, gy, v_pref, θ]`.
pub const ROBOT_WIDTH: usize = 2 + 7;

/// No observation feature of this env but the predicted covariances reaches this magnitude:
/// positions, offsets and padding are tens of metres, speeds a few m/s, an unwrapped heading at
/// most `max_heading_change` per frame over [`crate::MAX_EPISODE_FRAMES`]. What a learner admits
/// from actors.
pub const OBSERVATION_BOUND: f32 = 1e4;

/// No entry of a predicted 2×2 covariance reaches this magnitude, m². The predictors' σ = exp(s)
/// is unclamped, as the authors' is, and with dropout on their UAW-PCG gave a variance of 1.08e4
/// (σ ≈ 104 m) in a training run, beyond [`OBSERVATION_BOUND`]; σ = 10⁶ m is no forecast at all.
pub const COVARIANCE_BOUND: f32 = 1e12;

/// What a pedestrian row holds, by prediction mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObsLayout {
    /// No prediction: the offset `[dx, dy]` from the AV (2 features).
    Offset,
    /// The offset, then the [`HORIZON`] predicted offsets (14).
    Predicted,
    /// UAW-PCG (§10.3): the offset, a dummy 2×2 identity, the predicted offsets, then their
    /// row-major 2×2 covariances (42).
    UncertaintyAware,
}

impl ObsLayout {
    pub fn of(cfg: &EnvConfig) -> ObsLayout {
        match (cfg.prediction, cfg.uncertainty_aware) {
            (PredictionMode::None, _) => ObsLayout::Offset,
            (_, false) => ObsLayout::Predicted,
            (_, true) => ObsLayout::UncertaintyAware,
        }
    }

    /// The layout of rows `width` wide.
    pub fn of_width(width: usize) -> Option<ObsLayout> {
        [ObsLayout::Offset, ObsLayout::Predicted, ObsLayout::UncertaintyAware].into_iter().find(|l| l.width() == width)
    }

    /// Features per pedestrian row.
    pub fn width(self) -> usize {
        match self {
            ObsLayout::Offset => 2,
            ObsLayout::Predicted => 2 * (HORIZON + 1),
            ObsLayout::UncertaintyAware => 6 * (HORIZON + 1),
        }
    }

    /// Where the predicted offset of step `k` (0-based) starts.
    pub fn mean(self, k: usize) -> usize {
        match self {
            ObsLayout::Offset => panic!("rows without prediction hold no predicted offsets"),
            ObsLayout::Predicted => 2 + 2 * k,
            ObsLayout::UncertaintyAware => 6 + 2 * k,
        }
    }

    /// Where the covariance of step `k` starts (UAW rows only).
    pub fn cov(self, k: usize) -> usize {
        assert_eq!(self, ObsLayout::UncertaintyAware, "only UAW rows hold covariances");
        6 + 2 * HORIZON + 4 * k
    }

    /// Where every (x, y) offset of a row starts: the current one, then the predicted ones.
    pub fn offsets(self) -> Vec<usize> {
        let predicted = if self == ObsLayout::Offset { 0 } else { HORIZON };
        std::iter::once(0).chain((0..predicted).map(|k| self.mean(k))).collect()
    }

    /// A bound per column: `covariance` in the 2×2 matrices, `observation` elsewhere (the env's
    /// own are [`COVARIANCE_BOUND`] and [`OBSERVATION_BOUND`]).
    pub fn column_bounds(self, observation: f32, covariance: f32) -> Vec<f32> {
        let mut bounds = vec![observation; self.width()];
        for c in self.covariances() {
            bounds[c..c + 4].fill(covariance);
        }
        bounds
    }

    /// Where every row-major 2×2 matrix of a row starts: the dummy identity, then the covariances.
    pub fn covariances(self) -> Vec<usize> {
        match self {
            ObsLayout::UncertaintyAware => std::iter::once(2).chain((0..HORIZON).map(|k| self.cov(k))).collect(),
            ObsLayout::Offset | ObsLayout::Predicted => Vec::new(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_three_layouts_tile_their_rows_exactly() {
        for l in [ObsLayout::Offset, ObsLayout::Predicted, ObsLayout::UncertaintyAware] {
            assert_eq!(ObsLayout::of_width(l.width()), Some(l));
            // Every feature belongs to exactly one offset or one 2×2 matrix.
            let mut covered = vec![0; l.width()];
            l.offsets().iter().for_each(|&o| (o..o + 2).for_each(|i| covered[i] += 1));
            l.covariances().iter().for_each(|&c| (c..c + 4).for_each(|i| covered[i] += 1));
            assert!(covered.iter().all(|&n| n == 1), "{l:?}: {covered:?}");
        }
        assert_eq!((ObsLayout::Predicted.width(), ObsLayout::UncertaintyAware.width()), (14, 42));
        assert_eq!(ObsLayout::of_width(7), None);
    }
}
