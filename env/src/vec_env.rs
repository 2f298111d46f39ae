//! A vector of environments stepped in parallel on a rayon pool, with auto-reset, per-env seeds
//! and a seeded scenario shuffle (the authors' shuffle is unseeded and shared by all envs, spec
//! §14.2 item 20; ours is reproducible and differs per env).
//!
//! Prediction requests of all envs go to the predictor in one call per step, so an inferred
//! predictor can batch every pedestrian of every env.

use std::sync::Arc;

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::config::{ConfigError, EnvConfig};
use crate::metrics::{EpisodeRecord, EpisodeTracker};
use crate::prediction::{PedestrianForecast, TrajectoryPredictor};
use crate::scenario::Scenario;
use crate::sim::{Action, CrowdEnv, Transition};

/// One env's result of a vector step. After a terminal step the env has already been reset and
/// its observation is the next episode's first one (gym's convention).
#[derive(Debug, Clone)]
pub struct VecStep {
    pub transition: Transition,
    /// Set when this step ended an episode.
    pub episode: Option<EpisodeRecord>,
}

struct Slot {
    env: CrowdEnv,
    order: Vec<usize>,
    cursor: usize,
    rng: ChaCha8Rng,
    tracker: EpisodeTracker,
    pending: Option<Transition>,
    terminal_pos: [f32; 2],
    forecasts: Vec<PedestrianForecast>,
}

impl Slot {
    fn next_scenario(&mut self) -> usize {
        if self.cursor == self.order.len() {
            self.order.shuffle(&mut self.rng);
            self.cursor = 0;
        }
        self.cursor += 1;
        self.order[self.cursor - 1]
    }

    fn start_episode(&mut self) {
        let index = self.next_scenario();
        self.env.begin_reset(index);
        let [px, py, ..] = [self.env.robot().px, self.env.robot().py];
        self.tracker = EpisodeTracker::new(self.env.scenario().id, [px, py]);
    }
}

/// N environments over the same scenario list.
pub struct VecEnv {
    slots: Vec<Slot>,
    predictor: Option<Arc<dyn TrajectoryPredictor>>,
    pool: rayon::ThreadPool,
    results: Vec<VecStep>,
}

impl VecEnv {
    /// `n` envs on `threads` worker threads; env `i` shuffles its scenario order with a generator
    /// seeded from `(seed, i)`.
    pub fn new(
        cfg: &EnvConfig,
        scenarios: Arc<Vec<Arc<Scenario>>>,
        predictor: Option<Arc<dyn TrajectoryPredictor>>,
        n: usize,
        threads: usize,
        seed: u64,
    ) -> Result<VecEnv, ConfigError> {
        if n == 0 {
            return Err(ConfigError { field: "num_envs".into(), message: "0, but at least one env is needed".into() });
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads.max(1))
            .thread_name(|i| format!("env-{i}"))
            .build()
            .map_err(|e| ConfigError { field: "threads".into(), message: e.to_string() })?;
        let mut slots = Vec::with_capacity(n);
        for i in 0..n {
            let env = CrowdEnv::new(cfg.clone(), scenarios.clone(), predictor.clone())?;
            let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(i as u64));
            let mut order: Vec<usize> = (0..scenarios.len()).collect();
            order.shuffle(&mut rng);
            let tracker = EpisodeTracker::new(0, [0.0; 2]);
            slots.push(Slot { env, order, cursor: 0, rng, tracker, pending: None, terminal_pos: [0.0; 2], forecasts: Vec::new() });
        }
        let predictor = slots[0].env.predictor().cloned();
        let mut v = VecEnv { slots, predictor, pool, results: Vec::with_capacity(n) };
        v.pool.install(|| v.slots.par_iter_mut().for_each(Slot::start_episode));
        v.predict_and_observe();
        Ok(v)
    }

    pub fn len(&self) -> usize {
        self.slots.len()
    }

    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    pub fn env(&self, i: usize) -> &CrowdEnv {
        &self.slots[i].env
    }

    pub fn envs(&self) -> impl Iterator<Item = &CrowdEnv> {
        self.slots.iter().map(|s| &s.env)
    }

    /// Steps every env with its action; returns one result per env.
    pub fn step(&mut self, actions: &[Action]) -> &[VecStep] {
        assert_eq!(actions.len(), self.slots.len(), "one action per env");
        let predictor = self.predictor.clone();
        self.pool.install(|| {
            self.slots.par_iter_mut().zip(actions).for_each(|(slot, &a)| {
                let mut t = slot.env.advance(a);
                slot.terminal_pos = [slot.env.robot().px, slot.env.robot().py];
                if t.done {
                    if slot.env.config().fixes.terminal_prediction_reward_from_terminal_state {
                        if let Some(p) = &predictor {
                            let mut out = [std::mem::take(&mut slot.forecasts)];
                            p.predict(&[slot.env.prediction_request()], &mut out);
                            let [f] = out;
                            t.pred_reward = slot.env.observe(Some(f));
                            t.reward = t.env_reward + t.pred_reward;
                        }
                    }
                    slot.start_episode();
                }
                slot.pending = Some(t);
            })
        });
        self.predict_and_observe();
        self.results.clear();
        for slot in &mut self.slots {
            let t = slot.pending.take().expect("stepped");
            let episode = if t.done {
                let mut finished = std::mem::replace(&mut slot.tracker, EpisodeTracker::new(0, [0.0; 2]));
                let r = finished.record(&t, slot.terminal_pos, 0.0);
                let [px, py] = [slot.env.robot().px, slot.env.robot().py];
                slot.tracker = EpisodeTracker::new(slot.env.scenario().id, [px, py]);
                r
            } else {
                slot.tracker.record(&t, slot.terminal_pos, 0.0)
            };
            self.results.push(VecStep { transition: t, episode });
        }
        &self.results
    }

    /// One batched predictor call for all envs, then every env builds its observation. A pending
    /// terminal transition gets the `r_pred` of the next episode's first observation, as in the
    /// authors' training (auto-reset runs before their prediction wrapper).
    fn predict_and_observe(&mut self) {
        let mut out: Vec<Vec<PedestrianForecast>> = self.slots.iter_mut().map(|s| std::mem::take(&mut s.forecasts)).collect();
        if let Some(p) = &self.predictor {
            let requests: Vec<_> = self.slots.iter().map(|s| s.env.prediction_request()).collect();
            p.predict(&requests, &mut out);
        }
        let has_predictor = self.predictor.is_some();
        self.pool.install(|| {
            self.slots.par_iter_mut().zip(out).for_each(|(slot, f)| {
                let r = slot.env.observe(has_predictor.then_some(f));
                if let Some(t) = slot.pending.as_mut() {
                    let from_terminal = slot.env.config().fixes.terminal_prediction_reward_from_terminal_state;
                    if !t.done || !from_terminal {
                        t.pred_reward = r;
                        t.reward = t.env_reward + r;
                    }
                }
            })
        });
    }
}
