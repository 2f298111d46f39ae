//! The seam between the simulator and a pedestrian predictor (spec §10.3, §9.3).
//!
//! The simulator only needs, per present pedestrian and future step, a mean position and a 2×2
//! covariance. A predictor sees the scenario arrays and the AV's history and constant-velocity plan,
//! so the burn-based PCG crate plugs in without this crate depending on burn. Requests of many
//! environments go to the predictor in one call, so it can batch all pedestrians together.

use nalgebra::{Matrix2, Vector2};

use crate::scenario::{AgentState, Scenario};
use crate::{HISTORY, HORIZON};

/// The predicted future of one pedestrian: absolute means and per-step covariances for k = 1…K.
///
/// As in the authors' code, `cov[k]` is the covariance of the k-th one-step displacement, not of
/// the accumulated position (spec §10.3 item 1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PedestrianForecast {
    /// Column of the pedestrian in the scenario arrays.
    pub pedestrian: usize,
    pub mean: [Vector2<f32>; HORIZON],
    pub cov: [Matrix2<f32>; HORIZON],
    /// Whether step k counts for the prediction reward ('truth': the pedestrian still exists at
    /// t+k; 'inferred': always, the pedestrian being present now).
    pub available: [bool; HORIZON],
}

/// What a predictor gets for one environment: the scenario, the current frame, the AV's last
/// `HISTORY` states and its constant-velocity plan (spec §6), and which pedestrians to predict.
#[derive(Debug, Clone)]
pub struct PredictionRequest<'a> {
    pub scenario: &'a Scenario,
    pub frame: usize,
    pub robot_history: [AgentState; HISTORY],
    pub robot_plan: [AgentState; HORIZON],
    /// Columns of the pedestrians present at `frame`, ascending.
    pub pedestrians: &'a [usize],
}

/// A source of pedestrian forecasts.
pub trait TrajectoryPredictor: Send + Sync {
    /// Short name for logs and reports.
    fn name(&self) -> &str;
    /// True when the covariances are meaningful (UAW-PCG): the 42-wide observation and the
    /// collision-probability reward use them.
    fn uncertainty_aware(&self) -> bool;
    /// Fills `out[r]` with one forecast per pedestrian of `requests[r]`, in the same order.
    fn predict(&self, requests: &[PredictionRequest<'_>], out: &mut [Vec<PedestrianForecast>]);
}

/// 'truth' mode: the pedestrians' real future from the (extended) data (spec §9.3).
#[derive(Debug, Clone, Copy, Default)]
pub struct TruthPredictor {
    /// The fix of the hold-last-position bug (`fixes.truth_hold_current_position`).
    pub hold_current_position: bool,
}

impl TrajectoryPredictor for TruthPredictor {
    fn name(&self) -> &str {
        "truth"
    }

    fn uncertainty_aware(&self) -> bool {
        false
    }

    fn predict(&self, requests: &[PredictionRequest<'_>], out: &mut [Vec<PedestrianForecast>]) {
        for (req, out) in requests.iter().zip(out.iter_mut()) {
            out.clear();
            let peds = &req.scenario.pedestrians;
            for &i in req.pedestrians {
                let mut f =
                    PedestrianForecast { pedestrian: i, mean: [Vector2::zeros(); HORIZON], cov: [Matrix2::identity(); HORIZON], available: [false; HORIZON] };
                // The authors hold a vanished pedestrian at the previous horizon entry; when it is
                // gone already at t+1 that entry is index −1, the still all-zero last step.
                let mut held = if self.hold_current_position {
                    let s = peds.get(req.frame, i).expect("requested pedestrians are present");
                    Vector2::new(s[0], s[1])
                } else {
                    Vector2::zeros()
                };
                for k in 0..HORIZON {
                    if let Some(s) = peds.get(req.frame + k + 1, i) {
                        held = Vector2::new(s[0], s[1]);
                        f.available[k] = true;
                    }
                    f.mean[k] = held;
                }
                out.push(f);
            }
        }
    }
}
