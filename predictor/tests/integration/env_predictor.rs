//! The simulator's `inferred` mode: exactness of the cache over whole episodes (cached vs
//! uncached forecasts, bit for bit, batched across envs), the AV in the vehicle grid, and the
//! 14/42-wide observations.

use std::sync::{Arc, Mutex};

use crate::common::*;
use crowdnav_env::prediction::{PedestrianForecast, PredictionRequest, TrajectoryPredictor};
use crowdnav_env::{EnvConfig, GoalSeek, Planner, PredictionMode, Split, VecEnv};
use crowdnav_predictor::env_predictor::{request_group, request_group_without_av};
use crowdnav_predictor::{DropoutMode, PcgPredictor, PredictorOptions, Pretrained};

fn env_config(uaw: bool) -> EnvConfig {
    EnvConfig { prediction: PredictionMode::Inferred, uncertainty_aware: uaw, ..Default::default() }
}

/// Runs the cached predictor and compares with the uncached one on every call.
struct Checker {
    cached: PcgPredictor,
    uncached: PcgPredictor,
    compared: Mutex<(usize, usize)>,
}

impl TrajectoryPredictor for Checker {
    fn name(&self) -> &str {
        "checker"
    }
    fn uncertainty_aware(&self) -> bool {
        self.cached.uncertainty_aware()
    }
    fn predict(&self, requests: &[PredictionRequest<'_>], out: &mut [Vec<PedestrianForecast>]) {
        self.cached.predict(requests, out);
        let mut want: Vec<Vec<PedestrianForecast>> = vec![Vec::new(); requests.len()];
        self.uncached.predict(requests, &mut want);
        let mut c = self.compared.lock().unwrap();
        for (a, b) in out.iter().zip(&want) {
            assert_eq!(a.len(), b.len());
            for (x, y) in a.iter().zip(b) {
                // Bit-for-bit (PartialEq on f32 arrays; no NaNs occur).
                if x != y {
                    c.1 += 1;
                }
                c.0 += 1;
            }
        }
    }
}

fn cache_is_exact(dropout: DropoutMode, model: Pretrained) {
    let p = params(model);
    let uaw = model.uncertainty_aware();
    let mk = |cache| PcgPredictor::new("x", &p, uaw, &PredictorOptions { dropout, seed: 11, uncertainty_aware: None, cache });
    let checker = Arc::new(Checker { cached: mk(true), uncached: mk(false), compared: Mutex::new((0, 0)) });
    let cfg = env_config(uaw);
    let set = crowdnav_env::load_scenarios(&data_dir().join("hbs.csv"), &cfg).unwrap();
    // A few validation scenarios, several envs (batched requests), enough steps for whole
    // episodes and repeated visits of the same (scenario, frame).
    let list: Vec<_> = set.split(Split::Validation).take(6).cloned().map(Arc::new).collect();
    let list = Arc::new(list);
    let mut venv = VecEnv::new(&cfg, list, Some(checker.clone() as Arc<dyn TrajectoryPredictor>), 4, 1, 5).unwrap();
    let mut gs = GoalSeek { speed_fraction: 0.7 };
    let mut episodes = 0;
    for step in 0..160 {
        let actions: Vec<[f32; 2]> = (0..venv.len())
            .map(|i| {
                let a = gs.act(venv.env(i));
                [a[0], (a[1] + if (step + i) % 7 < 3 { 0.8 } else { -0.3 }).clamp(-1.0, 1.0)]
            })
            .collect();
        episodes += venv.step(&actions).iter().filter(|s| s.episode.is_some()).count();
    }
    let (compared, mismatched) = *checker.compared.lock().unwrap();
    let stats = checker.cached.cache().unwrap().stats();
    assert!(episodes >= 4, "whole episodes ran ({episodes})");
    assert!(compared > 1000, "{compared} forecasts compared");
    assert_eq!(mismatched, 0, "cached forecasts differ from uncached ones ({mismatched} of {compared})");
    // Both paths were exercised: served from the cache, and recomputed because of the AV, also
    // within one request (per-pedestrian reuse).
    assert!(stats.hits > 0 && stats.misses > 0 && stats.partial > 0, "{stats:?}");
}

#[test]
fn cache_is_exact_over_whole_episodes_seeded() {
    cache_is_exact(DropoutMode::Seeded, Pretrained::UawPcg);
}

#[test]
fn cache_is_exact_over_whole_episodes_dropout_off() {
    cache_is_exact(DropoutMode::Off, Pretrained::PcgItsc2023);
}

#[test]
fn av_enters_the_vehicle_grid_through_history_and_plan() {
    let cfg = env_config(true);
    let set = crowdnav_env::load_scenarios(&data_dir().join("hbs.csv"), &cfg).unwrap();
    let sc = set.split(Split::Test).next().unwrap();
    let cols: Vec<usize> = (0..sc.pedestrians.len()).filter(|&i| sc.pedestrians.present(8, i)).collect();
    let hist: [[f32; 5]; 6] = std::array::from_fn(|k| [1.0 + k as f32, 2.0, 3.0, 4.0, 0.5]);
    let plan: [[f32; 5]; 6] = std::array::from_fn(|k| [10.0 + k as f32, 20.0, 30.0, 40.0, 0.5]);
    let req = PredictionRequest { scenario: sc, frame: 8, robot_history: hist, robot_plan: plan, pedestrians: &cols };
    let with = request_group(&req);
    let without = request_group_without_av(&req);
    for s in 0..11 {
        assert_eq!(with.vehicles[s].len(), without.vehicles[s].len() + 1);
        let av = *with.vehicles[s].last().unwrap();
        let want = if s < 6 { hist[s] } else { plan[s - 6] };
        assert_eq!(av, [want[0], want[1], want[2], want[3]], "step {s}");
    }
    // Vehicles of predicted frames are the true (extended) future of frames 9..=13.
    let truth: Vec<[f32; 4]> = (0..sc.vehicles.len()).filter_map(|j| sc.vehicles.get(8 + 5, j)).map(|v| [v[0], v[1], v[2], v[3]]).collect();
    assert_eq!(without.vehicles[10], truth);
    // Pedestrians present anywhere in frames 3..=8 are rows; those present at 8 are predicted.
    assert!(with.ids.len() >= cols.len());
}

#[test]
fn inferred_observations_are_42_and_14_wide() {
    for (model, uaw, width) in [(Pretrained::UawPcg, true, 42), (Pretrained::PcgItsc2023, false, 14)] {
        let cfg = env_config(uaw);
        let set = crowdnav_env::load_scenarios(&data_dir().join("hbs.csv"), &cfg).unwrap();
        let list = crowdnav_env::scenario_list(&set, Some(Split::Test));
        let p = Arc::new(PcgPredictor::new(model.name(), &params(model), uaw, &PredictorOptions::default()));
        let mut env = crowdnav_env::CrowdEnv::new(cfg, list, Some(p as Arc<dyn TrajectoryPredictor>)).unwrap();
        let mut visible_rows = 0;
        let mut gs = GoalSeek { speed_fraction: 1.0 };
        crowdnav_env::run_episode(&mut env, &mut gs, 0, |e| {
            let o = e.observation();
            assert_eq!(o.width, width);
            for r in 0..o.visible {
                let row = o.row(r);
                assert!(row.iter().all(|v| v.is_finite()));
                // Predicted offsets move smoothly from the current offset (≤ 6 steps of ≤ 5 m).
                assert!((row[width - 2 - if width == 42 { 24 } else { 0 }] - row[0]).abs() < 30.0);
                visible_rows += 1;
            }
            for f in e.forecasts() {
                for k in 0..6 {
                    assert!(f.cov[k].determinant() > 0.0, "covariances are positive definite");
                }
            }
        });
        assert!(visible_rows > 0);
    }
}
