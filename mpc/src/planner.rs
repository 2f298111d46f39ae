//! The MPC as a [`Planner`]: builds the scene from the env (visible pedestrians, forecasts),
//! solves with warm start and the spec §7.2 fallback, and records what the CLI reports.

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Instant;

use crowdnav_env::{Action, CrowdEnv, HORIZON as K, Planner};
use serde::Serialize;

use crate::config::{GoalNormaliser, MpcConfig, MpcVariant, Profile};
use crate::problem::{Limits, N_CTRL, PedestrianPrediction, Problem, Scene, rollout};
use crate::solve::{Solution, solve};

/// One MPC step, as logged.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StepStats {
    /// Wall time of the whole decision (scene, solves, fallback), s.
    pub solve_time_s: f64,
    /// No feasible plan: the AV braked (Robust) or applied an infeasible iterate (Reference).
    pub infeasible: bool,
    /// The first solve was infeasible and the braking-guess restart ran.
    pub restarted: bool,
    pub visible_pedestrians: usize,
    /// Constraints after the pre-filter.
    pub constraints: usize,
    /// Objective evaluations, all solves together.
    pub evaluations: usize,
}

/// One episode of MPC solves: infeasible steps, restarts and per-step solver statistics.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct EpisodeSolves {
    /// Scenario id.
    pub scenario: usize,
    pub infeasible_steps: usize,
    pub restarts: usize,
    pub steps: Vec<StepStats>,
}

impl EpisodeSolves {
    pub fn solve_times_s(&self) -> impl Iterator<Item = f64> + '_ {
        self.steps.iter().map(|s| s.solve_time_s)
    }
}

/// What the planner shares with its caller while the evaluation loop holds it: per-episode
/// statistics (one entry per `reset`, in order) and the last planned path.
#[derive(Debug, Default)]
pub struct MpcShared {
    pub episodes: Vec<EpisodeSolves>,
    /// AV positions p_0…p_K of the last applied plan (p_0 = the AV then).
    pub planned_path: Vec<[f32; 2]>,
}

/// A cloneable handle on [`MpcShared`].
#[derive(Debug, Clone, Default)]
pub struct MpcHandle(Arc<Mutex<MpcShared>>);

impl MpcHandle {
    pub fn lock(&self) -> MutexGuard<'_, MpcShared> {
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Per-episode statistics so far (cloned).
    pub fn episodes(&self) -> Vec<EpisodeSolves> {
        self.lock().episodes.clone()
    }

    /// The last planned path (cloned), for rendering.
    pub fn planned_path(&self) -> Vec<[f32; 2]> {
        self.lock().planned_path.clone()
    }

    /// Forgets the recorded episodes.
    pub fn clear(&self) {
        self.lock().episodes.clear();
    }
}

/// ED-MPC-EDC / -AEDC / -MDC (or the cost-only ED-MPC) behind the env's [`Planner`] trait.
pub struct MpcPlanner {
    variant: MpcVariant,
    cfg: MpcConfig,
    /// The last solution (physical units): the next warm start.
    warm: Vec<f64>,
    previous_control: [f64; 2],
    previous_slack: f64,
    episode_start: [f64; 2],
    path: Vec<[f32; 2]>,
    shared: MpcHandle,
}

impl MpcPlanner {
    /// Panics on an invalid config (see [`MpcConfig::validate`]); validate first for a message.
    pub fn new(variant: MpcVariant, cfg: MpcConfig) -> MpcPlanner {
        if let Err(e) = cfg.validate() {
            panic!("{e}");
        }
        MpcPlanner {
            variant,
            cfg,
            warm: Vec::new(),
            previous_control: [0.0; 2],
            previous_slack: 0.0,
            episode_start: [0.0; 2],
            path: Vec::new(),
            shared: MpcHandle::default(),
        }
    }

    pub fn variant(&self) -> MpcVariant {
        self.variant
    }

    pub fn config(&self) -> &MpcConfig {
        &self.cfg
    }

    /// A handle that stays readable while the evaluation loop borrows the planner.
    pub fn handle(&self) -> MpcHandle {
        self.shared.clone()
    }

    /// AV positions p_0…p_K of the last applied plan.
    pub fn planned_path(&self) -> &[[f32; 2]] {
        &self.path
    }

    /// The inputs of one MPC call from the env: AV pose, goal, visible pedestrians (spec §3).
    pub fn scene(&self, env: &CrowdEnv) -> Scene {
        let ec = env.config();
        let r = env.robot();
        let (px, py) = (r.px as f64, r.py as f64);
        let g = env.scenario().goal;
        let goal = [g[0] as f64, g[1] as f64];
        let goal_scale = match self.cfg.goal_normaliser {
            GoalNormaliser::Current => ((px - goal[0]).powi(2) + (py - goal[1]).powi(2)).sqrt(),
            GoalNormaliser::EpisodeStart => ((self.episode_start[0] - goal[0]).powi(2) + (self.episode_start[1] - goal[1]).powi(2)).sqrt(),
            GoalNormaliser::WorldOrigin => (goal[0].powi(2) + goal[1].powi(2)).sqrt(),
        };
        // Visibility as the env's observation (spec environment.md §8), without its row cap.
        let surface = (ec.pedestrian_radius + ec.robot.radius) as f32;
        let range = ec.robot.sensor_range as f32;
        let half_fov = ec.robot.fov / 2.0;
        let (hc, hs) = (r.theta.cos() as f64, r.theta.sin() as f64);
        let peds = &env.scenario().pedestrians;
        let frame = env.frame();
        let forecasts = env.forecasts();
        let mut pedestrians = Vec::new();
        for (n, &i) in env.present_pedestrians().iter().enumerate() {
            let Some(s) = peds.get(frame, i) else { continue };
            let (dx, dy) = (s[0] - r.px, s[1] - r.py);
            let d = (dx * dx + dy * dy).sqrt();
            let in_fov = d > 0.0 && ((hc * dx as f64 + hs * dy as f64) / d as f64).clamp(-1.0, 1.0).acos() <= half_fov;
            if !in_fov || d - surface > range {
                continue;
            }
            let mut p = PedestrianPrediction {
                current: [s[0] as f64, s[1] as f64],
                mean: [[s[0] as f64, s[1] as f64]; K],
                cov: [[1.0, 0.0, 0.0, 1.0]; K],
                available: [false; K],
            };
            if let Some(f) = forecasts.get(n) {
                debug_assert_eq!(f.pedestrian, i);
                for k in 0..K {
                    p.mean[k] = [f.mean[k].x as f64, f.mean[k].y as f64];
                    let c = &f.cov[k];
                    p.cov[k] = [c[(0, 0)] as f64, c[(0, 1)] as f64, c[(1, 0)] as f64, c[(1, 1)] as f64];
                    p.available[k] = f.available[k];
                }
            }
            pedestrians.push(p);
        }
        Scene { pose: [px, py, r.theta as f64], goal, goal_scale, pedestrians, previous_control: self.previous_control, previous_slack: self.previous_slack }
    }

    /// Plans from `scene`: the applied control (v, ω) in physical units and the step's stats.
    pub fn plan(&mut self, scene: &Scene, lim: &Limits) -> ([f64; 2], StepStats) {
        let t0 = Instant::now();
        let problem = Problem::build(self.variant, &self.cfg, lim, scene);
        let n = problem.n();
        let robust = self.cfg.profile == Profile::Robust;
        let guess: Vec<f64> = if self.warm.len() != n {
            vec![0.0; n]
        } else if robust {
            shifted(&self.warm, problem.n_slack)
        } else {
            self.warm.clone()
        };
        let first = solve(&problem, &guess, &self.cfg.solver);
        let mut evaluations = first.evaluations;
        let mut restarted = false;
        let chosen: Option<Solution> = if first.feasible || !robust {
            Some(first)
        } else {
            restarted = true;
            let second = solve(&problem, &problem.braking_guess(), &self.cfg.solver);
            evaluations += second.evaluations;
            if second.feasible { Some(second) } else { None }
        };
        let infeasible = chosen.as_ref().is_none_or(|s| !s.feasible);
        let z = match chosen {
            Some(s) => s.z,
            // Both solves infeasible: brake, and warm-start the next call from braking.
            None => problem.braking_guess(),
        };
        let control = [z[0], z[K]];
        self.previous_control = control;
        self.previous_slack = if problem.n_slack > 0 { z[N_CTRL] } else { 0.0 };
        let path = if infeasible && robust {
            vec![[scene.pose[0] as f32, scene.pose[1] as f32]; K + 1]
        } else {
            rollout(scene.pose, &z, lim.dt, self.cfg.dynamics).p.iter().map(|p| [p[0] as f32, p[1] as f32]).collect()
        };
        self.path = path;
        self.warm = z;
        let stats = StepStats {
            solve_time_s: t0.elapsed().as_secs_f64(),
            infeasible,
            restarted,
            visible_pedestrians: scene.pedestrians.len(),
            constraints: problem.m(),
            evaluations,
        };
        (control, stats)
    }
}

/// The previous solution one step left, the last step repeated (controls and slacks alike).
fn shifted(z: &[f64], n_slack: usize) -> Vec<f64> {
    let mut out = z.to_vec();
    let mut shift = |range: std::ops::Range<usize>| {
        let s = &mut out[range];
        if s.len() > 1 {
            s.rotate_left(1);
            let l = s.len();
            s[l - 1] = s[l - 2];
        }
    };
    shift(0..K);
    shift(K..N_CTRL);
    shift(N_CTRL..N_CTRL + n_slack);
    out
}

impl Planner for MpcPlanner {
    fn name(&self) -> String {
        self.variant.name().to_string()
    }

    fn reset(&mut self, env: &CrowdEnv) {
        let r = env.robot();
        self.warm.clear();
        self.previous_control = [r.v as f64, 0.0];
        self.previous_slack = 0.0;
        self.episode_start = [r.px as f64, r.py as f64];
        self.path.clear();
        let mut sh = self.shared.lock();
        sh.episodes.push(EpisodeSolves { scenario: env.scenario().id, ..Default::default() });
        sh.planned_path.clear();
    }

    fn act(&mut self, env: &CrowdEnv) -> Action {
        let t0 = Instant::now();
        let lim = Limits::from_env(env.config(), self.cfg.v_min);
        let scene = self.scene(env);
        let ([v, omega], mut stats) = self.plan(&scene, &lim);
        stats.solve_time_s = t0.elapsed().as_secs_f64();
        let ec = env.config();
        let action = [(v / ec.robot.v_pref).clamp(-1.0, 1.0) as f32, (omega * ec.time_step / ec.robot.max_heading_change).clamp(-1.0, 1.0) as f32];
        let mut sh = self.shared.lock();
        sh.planned_path.clone_from(&self.path);
        if sh.episodes.is_empty() {
            sh.episodes.push(EpisodeSolves { scenario: env.scenario().id, ..Default::default() });
        }
        let ep = sh.episodes.last_mut().expect("one episode at least");
        ep.infeasible_steps += stats.infeasible as usize;
        ep.restarts += stats.restarted as usize;
        ep.steps.push(stats);
        action
    }
}

/// The planner of `variant` boxed for the CLI, with the handle to read its statistics and path.
pub fn planner(variant: MpcVariant, cfg: MpcConfig) -> (Box<dyn Planner>, MpcHandle) {
    let p = MpcPlanner::new(variant, cfg);
    let h = p.handle();
    (Box::new(p), h)
}
