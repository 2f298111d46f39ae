//! Table II evaluation on a window split (spec `predictor.md` §6, §8): single stochastic passes
//! (what the authors report), their mean and spread over passes, and the MC-dropout ensemble.

use serde::Serialize;

use crate::data::{OBS, Window};
use crate::fast::FastNet;
use crate::grid::Inside;
use crate::metrics::{Accum, Metrics, Point, mixture};
use crate::rollout::{Dropout, Engine, PedPrediction, window_group};

/// Dropout key domain of test-path windows (seeded mode).
pub const WINDOW_KEY: u64 = 0x5749_4e44_4f57; // "WINDOW"

/// What `evaluate` returns.
#[derive(Debug, Clone, Serialize)]
pub struct EvalResult {
    /// Pass 1 (a single stochastic pass, like the authors' numbers).
    pub single: Metrics,
    /// Every pass's metrics.
    pub passes: Vec<Metrics>,
    /// The ensemble of all passes (mean of the means, mixture covariance); `None` for one pass.
    pub ensemble: Option<Metrics>,
}

/// Runs `samples` passes over `windows`. Pass `p` uses seed `p` (for `on` / `seeded`).
pub fn evaluate(net: &FastNet, windows: &[&Window], dropout: Dropout, samples: usize, inside: Inside) -> EvalResult {
    let samples = samples.max(1);
    let mut engine = Engine::new(net.clone());
    // preds[pass][window] = per-pedestrian predictions
    let mut all: Vec<Vec<Vec<PedPrediction>>> = Vec::with_capacity(samples);
    for pass in 0..samples {
        let d = match dropout {
            Dropout::Off => Dropout::Off,
            Dropout::On { seed } => Dropout::On { seed: crate::rollout::splitmix(seed ^ pass as u64) },
            Dropout::Seeded { seed } => Dropout::Seeded { seed: seed.wrapping_add(pass as u64) },
        };
        let mut per_window = Vec::with_capacity(windows.len());
        for chunk in windows.chunks(64) {
            let groups: Vec<_> = chunk.iter().map(|w| window_group(w, inside, [WINDOW_KEY, w.start as u64])).collect();
            let mut out = Vec::new();
            engine.predict(&groups, d, &mut out, None);
            per_window.extend(out);
        }
        all.push(per_window);
    }
    let truth = |w: &Window| -> Vec<[[f32; 2]; 6]> { (0..w.n()).map(|i| std::array::from_fn(|k| w.p(OBS + k, i))).collect() };
    let points = |p: &PedPrediction| -> [Point; 6] { std::array::from_fn(|k| Point::from_sigma(p.mu[k], p.sigma[k], p.rho[k])) };
    let passes: Vec<Metrics> = all
        .iter()
        .map(|per_window| {
            let mut acc = Accum::default();
            for (w, preds) in windows.iter().zip(per_window) {
                let pts: Vec<[Point; 6]> = preds.iter().map(points).collect();
                acc.add_window(&truth(w), &pts);
            }
            acc.finish()
        })
        .collect();
    let ensemble = (samples > 1).then(|| {
        let mut acc = Accum::default();
        for (wi, w) in windows.iter().enumerate() {
            let n = all[0][wi].len();
            let pts: Vec<[Point; 6]> =
                (0..n).map(|i| std::array::from_fn(|k| mixture(&all.iter().map(|pass| points(&pass[wi][i])[k]).collect::<Vec<_>>()))).collect();
            acc.add_window(&truth(w), &pts);
        }
        acc.finish()
    });
    EvalResult { single: passes[0].clone(), passes, ensemble }
}
