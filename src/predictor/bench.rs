//! `crowdnav bench predictor`: per-env-step predictor cost on one core.
//!
//! * `faithful_ms_per_env_step`: goal-seek AV over every test-split episode, every present
//!   pedestrian re-predicted at every step (no cache, dropout on), as the authors do.
//! * `worst_case_60_ms`: one request with 60 present pedestrians (and vehicles), no cache.
//! * `amortised_ms_per_env_step`: a training-like rollout of a vector of envs over the train
//!   split (goal-seek with heading noise), seeded dropout, exact cache on; total predictor time
//!   over env steps.

use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crowdnav_env::prediction::{PedestrianForecast, PredictionRequest, TrajectoryPredictor};
use crowdnav_env::scenario::{AgentArrays, Scenario};
use crowdnav_env::{EnvConfig, GoalSeek, Planner, PredictionMode, Split, VecEnv};
use serde::Serialize;

use crowdnav_predictor::env_predictor::{PcgPredictor, PredictorOptions, load_predictor};
use crowdnav_predictor::{DropoutMode, Pretrained};

#[derive(Debug, Clone, Serialize)]
pub struct BenchResult {
    pub predictor: String,
    pub faithful_ms_per_env_step: f64,
    pub faithful_env_steps: usize,
    pub faithful_mean_pedestrians: f64,
    pub worst_case_60_ms: f64,
    pub amortised_ms_per_env_step: f64,
    pub amortised_env_steps: usize,
    pub amortised_cache_hit_rate: f64,
    pub threads: usize,
}

/// Times the wrapped predictor.
pub struct Timed {
    pub inner: Arc<PcgPredictor>,
    pub time: Mutex<(Duration, usize, usize)>,
}

impl TrajectoryPredictor for Timed {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn uncertainty_aware(&self) -> bool {
        self.inner.uncertainty_aware()
    }
    fn predict(&self, requests: &[PredictionRequest<'_>], out: &mut [Vec<PedestrianForecast>]) {
        let t0 = Instant::now();
        self.inner.predict(requests, out);
        let dt = t0.elapsed();
        let mut t = self.time.lock().unwrap();
        t.0 += dt;
        t.1 += requests.len();
        t.2 += requests.iter().map(|r| r.pedestrians.len()).sum::<usize>();
    }
}

fn env_config(uaw: bool) -> EnvConfig {
    EnvConfig { prediction: PredictionMode::Inferred, uncertainty_aware: uaw, ..Default::default() }
}

pub fn measure(data_dir: &Path, model: Pretrained, envs: usize, steps: usize) -> anyhow::Result<BenchResult> {
    let cfg = env_config(model.uncertainty_aware());
    let set = crowdnav_env::load_scenarios(&data_dir.join(crowdnav_env::data_dir::HBS_FILE), &cfg)?;

    // Faithful: the test episodes of a goal-seek AV, no cache, dropout on.
    let opts = PredictorOptions { dropout: DropoutMode::On, seed: 1, uncertainty_aware: None, cache: false };
    let timed = Arc::new(Timed { inner: load_predictor(model.name(), Some(data_dir), &opts)?, time: Mutex::new(Default::default()) });
    let test = crowdnav_env::scenario_list(&set, Some(Split::Test));
    let mut env = crowdnav_env::CrowdEnv::new(cfg.clone(), test.clone(), Some(timed.clone() as Arc<dyn TrajectoryPredictor>))?;
    let mut planner = GoalSeek { speed_fraction: 1.0 };
    for i in 0..test.len() {
        crowdnav_env::run_episode(&mut env, &mut planner, i, |_| {});
    }
    let (t, n_steps, n_peds) = *timed.time.lock().unwrap();
    let faithful = t.as_secs_f64() * 1e3 / n_steps.max(1) as f64;

    // Worst case: 60 present pedestrians.
    let sc = synthetic_scenario(60, 8);
    let inner = load_predictor(model.name(), Some(data_dir), &opts)?;
    let cols: Vec<usize> = (0..60).collect();
    let mut hist = [[0.0f32; 5]; 6];
    for (k, h) in hist.iter_mut().enumerate() {
        *h = [20.0 + 2.0 * k as f32, 30.0, 4.0, 0.0, 0.5];
    }
    let plan = std::array::from_fn(|k| [30.0 + 2.0 * k as f32, 30.0, 4.0, 0.0, 0.5]);
    let req = PredictionRequest { scenario: &sc, frame: 10, robot_history: hist, robot_plan: plan, pedestrians: &cols };
    let mut out = vec![Vec::new()];
    for _ in 0..5 {
        inner.predict(std::slice::from_ref(&req), &mut out);
    }
    let reps = 50;
    let t0 = Instant::now();
    for _ in 0..reps {
        inner.predict(std::slice::from_ref(&req), &mut out);
    }
    let worst = t0.elapsed().as_secs_f64() * 1e3 / reps as f64;

    // Amortised: a training-like rollout with the exact cache.
    let opts_c = PredictorOptions { dropout: DropoutMode::Seeded, seed: 1, uncertainty_aware: None, cache: true };
    let cached = load_predictor(model.name(), Some(data_dir), &opts_c)?;
    let timed_c = Arc::new(Timed { inner: cached.clone(), time: Mutex::new(Default::default()) });
    let train = crowdnav_env::scenario_list(&set, Some(Split::Train));
    let mut venv = VecEnv::new(&cfg, train, Some(timed_c.clone() as Arc<dyn TrajectoryPredictor>), envs, 1, 7)?;
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(3);
    let mut gs = GoalSeek { speed_fraction: 0.8 };
    for _ in 0..steps {
        let actions: Vec<[f32; 2]> = (0..venv.len())
            .map(|i| {
                let a = gs.act(venv.env(i));
                let noise = (rand::Rng::next_u32(&mut rng) as f32 / u32::MAX as f32) * 2.0 - 1.0;
                [a[0], (a[1] + 0.5 * noise).clamp(-1.0, 1.0)]
            })
            .collect();
        venv.step(&actions);
    }
    let (tc, n_c, _) = *timed_c.time.lock().unwrap();
    let stats = cached.cache().map(|c| c.stats()).unwrap_or_default();
    Ok(BenchResult {
        predictor: model.name().into(),
        faithful_ms_per_env_step: faithful,
        faithful_env_steps: n_steps,
        faithful_mean_pedestrians: n_peds as f64 / n_steps.max(1) as f64,
        worst_case_60_ms: worst,
        amortised_ms_per_env_step: tc.as_secs_f64() * 1e3 / n_c.max(1) as f64,
        amortised_env_steps: n_c,
        amortised_cache_hit_rate: stats.hit_rate(),
        threads: 1,
    })
}

/// A scenario of `n` pedestrians walking through a square in all frames, crossing paths, plus
/// `m` vehicles.
pub fn synthetic_scenario(n: usize, m: usize) -> Scenario {
    let frames = 40;
    let mk = |count: usize, f: &dyn Fn(usize, usize) -> [f32; 5]| AgentArrays {
        ids: (0..count as u32).collect(),
        n_frames: frames,
        state: (0..frames).flat_map(|t| (0..count).map(move |i| (t, i))).map(|(t, i)| f(t, i)).collect(),
        mask: vec![true; frames * count],
    };
    let ped = |t: usize, i: usize| {
        let a = i as f32 * 0.7;
        let (vx, vy) = (1.2 * a.cos(), 1.2 * a.sin());
        let (x0, y0) = (40.0 + 6.0 * ((i * 7) % 11) as f32 - 12.0 * a.cos(), 30.0 + 4.0 * ((i * 5) % 9) as f32 - 12.0 * a.sin());
        [x0 + vx * 0.5 * t as f32, y0 + vy * 0.5 * t as f32, vx, vy, 0.5 * t as f32]
    };
    let veh = |t: usize, j: usize| {
        let y = 20.0 + 3.0 * j as f32;
        [10.0 + 3.0 * 0.5 * t as f32, y, 3.0, 0.0, 0.5 * t as f32]
    };
    let pedestrians = mk(n, &ped);
    let vehicles = mk(m, &veh);
    Scenario {
        id: 9999,
        split: Split::Test,
        vehicle_id: 0,
        length: frames,
        dataset_frames: (0..frames as u32).collect(),
        ego: (0..frames).map(|t| [20.0 + 2.0 * t as f32, 30.0, 4.0, 0.0, 0.5 * t as f32]).collect(),
        pedestrians,
        vehicles,
        goal: [100.0, 30.0],
        mirrored: false,
    }
}
