//! The simulator's `inferred` prediction mode (spec `predictor.md` §7): a
//! [`TrajectoryPredictor`] running PCG / UAW-PCG on the requests of all envs of a vector step in
//! one batched rollout, with the RL env's grid convention (pairs inside `D_min` get `T_max`) and
//! the AV as an extra vehicle neighbour (its history at observed frames, its constant-velocity
//! plan at predicted frames).

use std::path::Path;
use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

use crowdnav_env::prediction::{PedestrianForecast, PredictionRequest, TrajectoryPredictor};
use crowdnav_env::{HISTORY, HORIZON};
use nalgebra::{Matrix2, Vector2};

use crate::cache::ExactCache;
use crate::data::{OBS, STEPS};
use crate::fast::FastNet;
use crate::grid::Inside;
use crate::rollout::{Dropout, DropoutMode, Engine, Group, PedPrediction, splitmix};
use crate::spec::PredictorSpec;
use crate::weights::Params;

/// How to build a predictor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PredictorOptions {
    pub dropout: DropoutMode,
    /// Base seed of the `on` stream and of the `seeded` masks.
    pub seed: u64,
    /// Uncertainty awareness of a weights file given by path (read from its metadata otherwise;
    /// named models know theirs).
    pub uncertainty_aware: Option<bool>,
    /// Exact caching of AV-independent predictions (modes `off` and `seeded` only).
    pub cache: bool,
}

impl Default for PredictorOptions {
    fn default() -> Self {
        PredictorOptions { dropout: DropoutMode::On, seed: 0, uncertainty_aware: None, cache: true }
    }
}

/// PCG / UAW-PCG as the simulator's predictor.
pub struct PcgPredictor {
    name: String,
    uncertainty_aware: bool,
    net: Arc<FastNet>,
    dropout: DropoutMode,
    seed: u64,
    calls: AtomicU64,
    engines: Mutex<Vec<Engine>>,
    cache: Option<ExactCache>,
}

impl PcgPredictor {
    pub fn new(name: impl Into<String>, params: &Params, uncertainty_aware: bool, opts: &PredictorOptions) -> PcgPredictor {
        // A network trained without dropout has no masks to draw: every mode is `off` (and cacheable).
        let dropout = if params.trained_with_dropout { opts.dropout } else { DropoutMode::Off };
        if dropout != opts.dropout {
            tracing::info!("predictor trained without dropout: dropout {:?} runs as off", opts.dropout);
        }
        let cache = (opts.cache && dropout != DropoutMode::On).then(ExactCache::default);
        PcgPredictor {
            name: name.into(),
            uncertainty_aware,
            net: Arc::new(FastNet::new(params)),
            dropout,
            seed: opts.seed,
            calls: AtomicU64::new(0),
            engines: Mutex::new(Vec::new()),
            cache,
        }
    }

    pub fn dropout(&self) -> DropoutMode {
        self.dropout
    }

    pub fn cache(&self) -> Option<&ExactCache> {
        self.cache.as_ref()
    }

    fn engine(&self) -> Engine {
        self.engines.lock().unwrap().pop().unwrap_or_else(|| Engine::new((*self.net).clone()))
    }

    fn give_back(&self, e: Engine) {
        self.engines.lock().unwrap().push(e);
    }

    fn dropout_for_call(&self) -> Dropout {
        match self.dropout {
            DropoutMode::Off => Dropout::Off,
            DropoutMode::Seeded => Dropout::Seeded { seed: self.seed },
            DropoutMode::On => Dropout::On { seed: splitmix(self.seed ^ splitmix(self.calls.fetch_add(1, Ordering::Relaxed))) },
        }
    }

    /// Predictions without the cache (every present pedestrian re-predicted, as the authors do).
    pub fn predict_uncached(&self, requests: &[PredictionRequest<'_>], out: &mut [Vec<PedestrianForecast>]) {
        let groups: Vec<Group> = requests.iter().map(request_group).collect();
        let mut engine = self.engine();
        let mut preds = Vec::new();
        engine.predict(&groups, self.dropout_for_call(), &mut preds, None);
        self.give_back(engine);
        for (req, (p, o)) in requests.iter().zip(preds.iter().zip(out.iter_mut())) {
            write_forecasts(req, p, o);
        }
    }
}

impl TrajectoryPredictor for PcgPredictor {
    fn name(&self) -> &str {
        &self.name
    }

    fn uncertainty_aware(&self) -> bool {
        self.uncertainty_aware
    }

    fn predict(&self, requests: &[PredictionRequest<'_>], out: &mut [Vec<PedestrianForecast>]) {
        match &self.cache {
            Some(cache) => {
                let mut engine = self.engine();
                cache.predict(&mut engine, self.dropout_for_call(), requests, out);
                self.give_back(engine);
            }
            None => self.predict_uncached(requests, out),
        }
    }
}

/// Pedestrian columns present in any of the request's history frames, ascending.
pub fn history_columns(req: &PredictionRequest<'_>) -> Vec<usize> {
    let peds = &req.scenario.pedestrians;
    let f0 = req.frame + 1 - HISTORY;
    (0..peds.len()).filter(|&i| (f0..=req.frame).any(|f| peds.present(f, i))).collect()
}

/// The rollout group of one env request (spec §7), AV included as the last vehicle.
pub fn request_group(req: &PredictionRequest<'_>) -> Group {
    let mut g = request_group_without_av(req);
    for s in 0..STEPS {
        let a = if s < OBS { req.robot_history[s] } else { req.robot_plan[s - OBS] };
        g.vehicles[s].push([a[0], a[1], a[2], a[3]]);
    }
    g
}

/// The same group without the AV (the cache's AV-independent part).
pub fn request_group_without_av(req: &PredictionRequest<'_>) -> Group {
    debug_assert!(req.frame + 1 >= HISTORY);
    let sc = req.scenario;
    let cols = history_columns(req);
    let n = cols.len();
    let f0 = req.frame + 1 - HISTORY;
    let mut g = Group {
        ids: cols.iter().map(|&c| sc.pedestrians.ids[c]).collect(),
        pos: vec![[0.0; 2]; OBS * n],
        vel: vec![[0.0; 2]; OBS * n],
        present: vec![false; OBS * n],
        vehicles: vec![Vec::new(); STEPS],
        inside: Some(Inside::Max),
        key: [sc.id as u64, req.frame as u64],
    };
    for hf in 0..OBS {
        for (i, &c) in cols.iter().enumerate() {
            if let Some(s) = sc.pedestrians.get(f0 + hf, c) {
                g.pos[hf * n + i] = [s[0], s[1]];
                g.vel[hf * n + i] = [s[2], s[3]];
                g.present[hf * n + i] = true;
            }
        }
    }
    for (s, vs) in g.vehicles.iter_mut().enumerate() {
        let f = f0 + s;
        for j in 0..sc.vehicles.len() {
            if let Some(v) = sc.vehicles.get(f, j) {
                vs.push([v[0], v[1], v[2], v[3]]);
            }
        }
    }
    g
}

/// Converts the group's predictions into one forecast per requested pedestrian.
pub fn write_forecasts(req: &PredictionRequest<'_>, preds: &[PedPrediction], out: &mut Vec<PedestrianForecast>) {
    out.clear();
    let cols = history_columns(req);
    for &ped in req.pedestrians {
        let row = cols.binary_search(&ped).expect("requested pedestrians are present in the current frame");
        let p = preds.iter().find(|p| p.row == row).expect("present pedestrians are predicted");
        out.push(forecast(ped, p));
    }
}

pub fn forecast(ped: usize, p: &PedPrediction) -> PedestrianForecast {
    let mut f = PedestrianForecast { pedestrian: ped, mean: [Vector2::zeros(); HORIZON], cov: [Matrix2::identity(); HORIZON], available: [true; HORIZON] };
    for k in 0..HORIZON {
        f.mean[k] = Vector2::new(p.mu[k][0], p.mu[k][1]);
        let (sx, sy, r) = (p.sigma[k][0], p.sigma[k][1], p.rho[k]);
        let sxy = r * sx * sy;
        f.cov[k] = Matrix2::new(sx * sx, sxy, sxy, sy * sy);
    }
    f
}

/// A predictor from a model name (`uaw-pcg`, `pcg-itsc2023`, `crowdnav-uaw-pcg`, `crowdnav-pcg`)
/// or a path to a PyTorch-named safetensors weight file (see [`PredictorSpec`]).
pub fn load_predictor(name_or_path: &str, data_dir: Option<&Path>, opts: &PredictorOptions) -> anyhow::Result<Arc<PcgPredictor>> {
    PredictorSpec::parse(name_or_path)?.load(data_dir, opts)
}

/// [`load_predictor`] as the simulator's trait object.
pub fn load_trajectory_predictor(name_or_path: &str, data_dir: Option<&Path>, opts: &PredictorOptions) -> anyhow::Result<Arc<dyn TrajectoryPredictor>> {
    Ok(load_predictor(name_or_path, data_dir, opts)? as Arc<dyn TrajectoryPredictor>)
}
