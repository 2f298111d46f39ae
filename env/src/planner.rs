//! The planner interface every driver of the AV implements (human-driver replay, goal-seek, the
//! DRL policy, MPC), and the evaluation loop of spec §11 built on it.

use std::time::Instant;

use crate::metrics::{EpisodeRecord, EpisodeTracker};
use crate::sim::{Action, CrowdEnv, wrap_to_pi};

/// Something that drives the AV: it sees the environment (observation, AV state, forecasts) and
/// returns the raw action the env clips.
pub trait Planner: Send {
    fn name(&self) -> String;
    /// True for the logged-driver replay: the env must run with `human_driver = true`.
    fn replays_human_driver(&self) -> bool {
        false
    }
    /// Called after every reset, before the first action.
    fn reset(&mut self, _env: &CrowdEnv) {}
    fn act(&mut self, env: &CrowdEnv) -> Action;
}

/// The authors' Human-Driver baseline: the env replays the logged ego car; the action is ignored.
#[derive(Debug, Clone, Copy, Default)]
pub struct HumanDriver;

impl Planner for HumanDriver {
    fn name(&self) -> String {
        "human-driver".into()
    }
    fn replays_human_driver(&self) -> bool {
        true
    }
    fn act(&mut self, _env: &CrowdEnv) -> Action {
        [0.0, 0.0]
    }
}

/// Drives straight at the goal at a constant fraction of v_max, blind to pedestrians; the
/// authors' scripted reference (spec §13): `a1 = clip(wrap(bearing − θ)/Δθ_max, −1, 1)`.
#[derive(Debug, Clone, Copy)]
pub struct GoalSeek {
    pub speed_fraction: f32,
}

impl Planner for GoalSeek {
    fn name(&self) -> String {
        format!("goal-seek({})", self.speed_fraction)
    }
    fn act(&mut self, env: &CrowdEnv) -> Action {
        let [px, py, _, gx, gy, _, theta] = env.observation().robot_node;
        let bearing = (gy - py).atan2(gx - px);
        let turn = wrap_to_pi(bearing as f64 - theta as f64) / env.config().robot.max_heading_change;
        [self.speed_fraction, turn.clamp(-1.0, 1.0) as f32]
    }
}

/// Runs one episode of the scenario at `index` to its end. `on_step` sees the env after every
/// step (for traces and renderings).
pub fn run_episode(env: &mut CrowdEnv, planner: &mut dyn Planner, index: usize, mut on_step: impl FnMut(&CrowdEnv)) -> EpisodeRecord {
    env.reset(index);
    planner.reset(env);
    on_step(env);
    let [px, py, ..] = env.observation().robot_node;
    let mut tracker = EpisodeTracker::new(env.scenario().id, [px, py]);
    loop {
        let t0 = Instant::now();
        let action = planner.act(env);
        let t = env.step(action);
        let elapsed = t0.elapsed().as_secs_f64();
        on_step(env);
        let [px, py, ..] = env.observation().robot_node;
        if let Some(record) = tracker.record(&t, [px, py], elapsed) {
            return record;
        }
    }
}

/// Evaluates `planner` on every scenario of the env's list, in order (one env, no auto-reset, as
/// the authors' `evaluate()`). `progress` is called after each episode.
pub fn evaluate(env: &mut CrowdEnv, planner: &mut dyn Planner, mut progress: impl FnMut(&EpisodeRecord)) -> Vec<EpisodeRecord> {
    (0..env.scenarios().len())
        .map(|i| {
            let r = run_episode(env, planner, i, |_| {});
            progress(&r);
            r
        })
        .collect()
}
