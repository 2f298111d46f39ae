//! A vector of environments stepped in parallel on a rayon pool, with auto-reset, per-env seeds
//! and a seeded scenario shuffle (the authors' shuffle is unseeded and shared by all envs, spec
//! §14.2 item 20; ours is reproducible and differs per env).
//!
//! Prediction requests of all envs go to the predictor in one call per step, so an inferred
//! predictor can batch every pedestrian of every env.

use std::sync::Arc;

use rand::seq::SliceRandom;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::config::{ConfigError, EnvConfig};
use crate::metrics::{EpisodeRecord, EpisodeTracker};
use crate::prediction::{PedestrianForecast, TrajectoryPredictor};
use crate::scenario::Scenario;
use crate::sim::{Action, CrowdEnv, Transition};

/// An env step costs about a microsecond: hand rayon a few envs per task so that scheduling does
/// not dominate.
const MIN_ENVS_PER_TASK: usize = 4;

/// One env's result of a vector step. After a terminal step the env has already been reset and
/// its observation is the next episode's first one (gym's convention).
#[derive(Debug, Clone)]
pub struct VecStep {
    pub transition: Transition,
    /// Set when this step ended an episode.
    pub episode: Option<EpisodeRecord>,
}

/// The order one env plays its scenarios in: a seeded permutation of the list, reshuffled when
/// used up. Env `index` of a vector seeded with `seed` (the Python env uses index 0).
#[derive(Debug, Clone)]
pub struct ScenarioSchedule {
    order: Vec<usize>,
    cursor: usize,
    rng: ChaCha8Rng,
}

impl ScenarioSchedule {
    pub fn new(len: usize, seed: u64, index: u64) -> ScenarioSchedule {
        let mut rng = env_rng(seed, index);
        let mut order: Vec<usize> = (0..len).collect();
        order.shuffle(&mut rng);
        ScenarioSchedule { order, cursor: 0, rng }
    }

    /// The index (into the scenario list) of the next episode's scenario.
    pub fn next_scenario(&mut self) -> usize {
        if self.cursor == self.order.len() {
            self.order.shuffle(&mut self.rng);
            self.cursor = 0;
        }
        self.cursor += 1;
        self.order[self.cursor - 1]
    }
}

/// Env `index`'s generator of a vector seeded with `seed`, on stream 0 (the scenario shuffle);
/// other uses of the same seed move to another stream, so one never shifts another's draws.
fn env_rng(seed: u64, index: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(index))
}

struct Slot {
    env: CrowdEnv,
    schedule: ScenarioSchedule,
    /// Draws the start headings of `env.random_start_heading` (its own stream: the scenario order
    /// is the same whatever the probability).
    turns: ChaCha8Rng,
    tracker: EpisodeTracker,
    /// The tracker of the episode that ended this step (its last reward is not final until the
    /// prediction phase).
    finishing: Option<EpisodeTracker>,
    pending: Option<Transition>,
    /// This step's result, built inside the parallel passes.
    result: Option<VecStep>,
    terminal_pos: [f32; 2],
    forecasts: Vec<PedestrianForecast>,
}

impl Slot {
    /// Records the finished transition in the episode tracker (once its reward is final).
    fn conclude(&mut self) {
        let t = self.pending.take().expect("stepped");
        let episode = if t.done {
            self.finishing.take().expect("a finished episode has its tracker").record(&t, self.terminal_pos, 0.0)
        } else {
            self.tracker.record(&t, self.terminal_pos, 0.0)
        };
        self.result = Some(VecStep { transition: t, episode });
    }

    /// Resets to the next scenario; the previous episode's tracker moves to `finishing`.
    fn start_episode(&mut self) {
        let index = self.schedule.next_scenario();
        self.env.begin_reset(index);
        let p = self.env.config().random_start_heading;
        if p > 0.0 && self.turns.random_bool(p) {
            let theta = self.turns.random_range(-std::f32::consts::PI..std::f32::consts::PI);
            self.env.turn_at_reset(theta);
        }
        let start = [self.env.robot().px, self.env.robot().py];
        self.finishing = Some(std::mem::replace(&mut self.tracker, EpisodeTracker::new(self.env.scenario().id, start)));
    }
}

/// N environments over the same scenario list, stepped together on a thread pool. An env whose
/// episode ends starts its next scenario at once; the step reports the finished episode.
///
/// ```no_run
/// use crowdnav_env::{EnvConfig, Split, VecEnv};
///
/// let cfg = EnvConfig::default();
/// let set = crowdnav_env::load_scenarios("../shared/data/hbs.csv".as_ref(), &cfg)?;
/// let mut envs = VecEnv::new(&cfg, crowdnav_env::scenario_list(&set, Some(Split::Train)), None, 16, 2, 425)?;
/// let full_speed_ahead = vec![[1.0, 0.0]; envs.len()];
/// for _ in 0..100 {
///     for (i, s) in envs.step(&full_speed_ahead).iter().enumerate() {
///         if let Some(e) = &s.episode {
///             println!("env {i}: scenario {} ended in {:?} after {} steps", e.scenario, e.outcome, e.steps);
///         }
///     }
/// }
/// let next_input = envs.env(0).observation();
/// # let _ = next_input;
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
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
            let schedule = ScenarioSchedule::new(scenarios.len(), seed, i as u64);
            let mut turns = env_rng(seed, i as u64);
            turns.set_stream(1);
            let tracker = EpisodeTracker::new(0, [0.0; 2]);
            slots.push(Slot { env, schedule, turns, tracker, finishing: None, pending: None, result: None, terminal_pos: [0.0; 2], forecasts: Vec::new() });
        }
        let predictor = slots[0].env.predictor().cloned();
        let mut v = VecEnv { slots, predictor, pool, results: Vec::with_capacity(n) };
        v.pool.install(|| v.slots.par_iter_mut().for_each(Slot::start_episode));
        v.slots.iter_mut().for_each(|s| s.finishing = None);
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

    /// Sets every env's factor on r_pred for the transitions to come
    /// ([`CrowdEnv::set_prediction_reward_scale`]).
    pub fn set_prediction_reward_scale(&mut self, k: f64) {
        self.slots.iter_mut().for_each(|s| s.env.set_prediction_reward_scale(k));
    }

    /// Steps every env with its action; returns one result per env.
    pub fn step(&mut self, actions: &[Action]) -> &[VecStep] {
        assert_eq!(actions.len(), self.slots.len(), "one action per env");
        let predictor = self.predictor.clone();
        let batched = predictor.is_some();
        self.pool.install(|| {
            self.slots.par_iter_mut().zip(actions).with_min_len(MIN_ENVS_PER_TASK).for_each(|(slot, &a)| {
                let mut t = slot.env.advance(a);
                slot.terminal_pos = [slot.env.robot().px, slot.env.robot().py];
                if t.done {
                    if slot.env.config().fixes.terminal_prediction_reward_from_terminal_state
                        && let Some(p) = &predictor
                    {
                        let mut out = [std::mem::take(&mut slot.forecasts)];
                        p.predict(&[slot.env.prediction_request()], &mut out);
                        let [f] = out;
                        t.pred_reward = slot.env.observe(Some(f));
                        t.reward = t.env_reward + t.pred_reward;
                    }
                    slot.start_episode();
                }
                slot.pending = Some(t);
                if !batched {
                    // Without a predictor there is nothing to batch: finish in the same pass.
                    slot.env.observe(None);
                    slot.conclude();
                }
            })
        });
        if batched {
            self.predict_and_observe();
        }
        self.results.clear();
        self.results.extend(self.slots.iter_mut().map(|s| s.result.take().expect("concluded")));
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
            self.slots.par_iter_mut().zip(out).with_min_len(MIN_ENVS_PER_TASK).for_each(|(slot, f)| {
                let r = slot.env.observe(has_predictor.then_some(f));
                if let Some(t) = slot.pending.as_mut() {
                    let from_terminal = slot.env.config().fixes.terminal_prediction_reward_from_terminal_state;
                    if !t.done || !from_terminal {
                        t.pred_reward = r;
                        t.reward = t.env_reward + r;
                    }
                    slot.conclude();
                }
            })
        });
    }
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicUsize, Ordering};

    use super::*;
    use crate::config::PredictionMode;
    use crate::prediction::{PredictionRequest, TruthPredictor};
    use crate::testkit::{scenarios, standing, walking};

    fn list() -> Arc<Vec<Arc<Scenario>>> {
        let mut tracks: Vec<_> = (0..5).map(|k| walking("car", 1116 + k, 0..(12 + 2 * k), 0.0, 10.0 * k as f32, 2.0, 0.0)).collect();
        tracks.push(standing("ped", 1, 0..30, 9.0, 0.5));
        scenarios(&tracks)
    }

    fn episode_order(seed: u64) -> Vec<Vec<usize>> {
        episodes(&EnvConfig::default(), seed, 200).1
    }

    #[test]
    fn auto_reset_and_seeded_reproducible_shuffles() {
        let a = episode_order(7);
        assert_eq!(a, episode_order(7));
        assert_ne!(a, episode_order(8));
        assert_ne!(a[0], a[1], "envs get different orders");
        // Every scenario is used once per pass through the list.
        let mut first: Vec<usize> = a[0][..5].to_vec();
        first.sort();
        assert_eq!(first, vec![0, 1, 2, 3, 4]);
    }

    /// Three envs driving at 0.6 v_max for `steps` steps: every episode's start heading (the
    /// first three at construction) and each env's order of finished scenarios.
    fn episodes(cfg: &EnvConfig, seed: u64, steps: usize) -> (Vec<f32>, Vec<Vec<usize>>) {
        let mut v = VecEnv::new(cfg, list(), None, 3, 2, seed).unwrap();
        let mut headings: Vec<f32> = v.envs().map(|e| e.robot().theta).collect();
        let mut order = vec![Vec::new(); 3];
        for _ in 0..steps {
            let out = v.step(&[[0.6, 0.0]; 3]).to_vec();
            for (i, r) in out.iter().enumerate() {
                if let Some(ep) = &r.episode {
                    order[i].push(ep.scenario);
                    let robot = v.env(i).robot();
                    assert!((robot.vx.hypot(robot.vy) - robot.v).abs() < 1e-5 && (robot.vy.atan2(robot.vx) - robot.theta).abs() < 1e-5 || robot.v == 0.0);
                    headings.push(robot.theta);
                }
            }
        }
        (headings, order)
    }

    #[test]
    fn random_start_headings_turn_training_resets_only_and_keep_the_scenario_order() {
        let (data, order) = episodes(&EnvConfig::default(), 7, 600);
        assert!(data.iter().all(|&t| t == 0.0), "every test car drives along +x: {data:?}");
        let turned_cfg = EnvConfig { random_start_heading: 1.0, ..EnvConfig::default() };
        let (turned, turned_order) = episodes(&turned_cfg, 7, 600);
        // Turned episodes last longer, so fewer of them: the same order, cut short.
        for (turned, data) in turned_order.iter().zip(&order) {
            assert!(turned.len() >= 5 && data.starts_with(turned), "the headings draw from their own stream: {turned:?} vs {data:?}");
        }
        assert!(turned.len() > 20 && turned.iter().all(|t| (-std::f32::consts::PI..std::f32::consts::PI).contains(t)));
        let backwards = turned.iter().filter(|t| t.abs() > std::f32::consts::FRAC_PI_2).count();
        assert!(backwards > turned.len() / 4 && backwards < turned.len() * 3 / 4, "{backwards} of {} face backwards", turned.len());
        let half = EnvConfig { random_start_heading: 0.5, ..EnvConfig::default() };
        let some = episodes(&half, 7, 600).0;
        let kept = some.iter().filter(|&&t| t == 0.0).count();
        assert!(kept > some.len() / 4 && kept < some.len() * 3 / 4, "{kept} of {} kept", some.len());
        // An evaluation reset is the data's, whatever the probability.
        let mut single = CrowdEnv::new(turned_cfg, list(), None).unwrap();
        single.reset(0);
        assert_eq!(single.robot().theta, 0.0);
    }

    #[test]
    fn episode_records_match_a_single_env_run() {
        let mut v = VecEnv::new(&EnvConfig::default(), list(), None, 1, 1, 3).unwrap();
        let index = v.env(0).scenarios().iter().position(|s| s.id == v.env(0).scenario().id).unwrap();
        let mut single = CrowdEnv::new(EnvConfig::default(), list(), None).unwrap();
        let mut goal_seek = crate::GoalSeek { speed_fraction: 0.6 };
        let want = crate::run_episode(&mut single, &mut goal_seek, index, |_| {});
        let got = loop {
            let a = crate::Planner::act(&mut goal_seek, v.env(0));
            if let Some(ep) = v.step(&[a])[0].episode.clone() {
                break ep;
            }
        };
        assert_eq!((got.scenario, got.outcome, got.steps), (want.scenario, want.outcome, want.steps));
        assert_eq!(got.path_length_m, want.path_length_m);
        assert_eq!(got.episode_reward, want.episode_reward);
    }

    /// Counts calls and requests; delegates to the truth predictor.
    struct Counting(AtomicUsize, AtomicUsize);
    impl TrajectoryPredictor for Counting {
        fn name(&self) -> &str {
            "counting"
        }
        fn uncertainty_aware(&self) -> bool {
            false
        }
        fn predict(&self, r: &[PredictionRequest<'_>], out: &mut [Vec<PedestrianForecast>]) {
            self.0.fetch_add(1, Ordering::SeqCst);
            self.1.fetch_add(r.len(), Ordering::SeqCst);
            TruthPredictor::default().predict(r, out)
        }
    }

    #[test]
    fn one_batched_predictor_call_per_step() {
        let cfg = EnvConfig { prediction: PredictionMode::Inferred, ..EnvConfig::default() };
        let p = Arc::new(Counting(AtomicUsize::new(0), AtomicUsize::new(0)));
        let dynp: Arc<dyn TrajectoryPredictor> = p.clone();
        let mut v = VecEnv::new(&cfg, list(), Some(dynp), 4, 2, 1).unwrap();
        for _ in 0..10 {
            v.step(&[[0.3, 0.0]; 4]);
        }
        assert_eq!(p.0.load(Ordering::SeqCst), 11, "one call at construction + one per step");
        assert_eq!(p.1.load(Ordering::SeqCst), 44);
        assert_eq!(v.env(0).observation().width, 14);
    }

    #[test]
    fn terminal_prediction_reward_comes_from_the_next_episode_unless_fixed() {
        // A pedestrian crossing the start (x = 5) upwards: from every reset it is predicted 2 m from
        // the AV at k = 3 (r_pred = −2.5); at the timeout it is far away (r_pred = 0).
        let tracks = vec![walking("car", 1116, 0..12, 0.0, 0.0, 2.0, 0.0), walking("ped", 1, 0..40, 5.0, -10.0, 0.0, 2.0)];
        for (fix, want) in [(false, -2.5), (true, 0.0)] {
            let mut cfg = EnvConfig { prediction: PredictionMode::Truth, ..EnvConfig::default() };
            cfg.fixes.terminal_prediction_reward_from_terminal_state = fix;
            let mut v = VecEnv::new(&cfg, scenarios(&tracks), None, 1, 1, 0).unwrap();
            // Drive backwards, away from the goal, until the timeout.
            let t = loop {
                let r = v.step(&[[-0.2, 0.0]])[0].clone();
                if r.transition.done {
                    break r.transition;
                }
            };
            assert_eq!(t.info, crate::StepInfo::Timeout);
            assert_eq!(t.pred_reward, want, "fix = {fix}");
            assert_eq!(t.reward, t.env_reward + want);
        }
    }
}
