//! One HBS crowd-navigation episode at a time: the unicycle AV among replayed pedestrians
//! (spec §4, §6–§10, Appendix A).
//!
//! A step is split in two phases so that a vector of environments can send all its prediction
//! requests to the predictor in one batch: [`CrowdEnv::advance`] moves the world and computes the
//! env reward; [`CrowdEnv::observe`] takes the forecasts (if any), builds the observation and
//! returns the prediction reward `r_pred`. [`CrowdEnv::step`] and [`CrowdEnv::reset`] do both.

use std::sync::Arc;

use nalgebra::Vector2;

use crate::config::{EnvConfig, PredictionMode};
use crate::layout::ObsLayout;
use crate::prediction::{PedestrianForecast, PredictionRequest, TrajectoryPredictor, TruthPredictor};
use crate::scenario::{AgentState, Scenario};
use crate::{HISTORY, HORIZON};

/// Below this data speed an ego stands still for `fixes.at_rest_heading_from_path`: 5 cm a
/// frame, the size of the recording's position jitter.
const AT_REST_MPS: f32 = 0.1;

/// The raw policy output: `[speed fraction, heading-change fraction]`, clipped by the env to
/// `[−1, 1]` after scaling (spec §6).
pub type Action = [f32; 2];

/// How a step ended (the authors' `info` values, spec §9.2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StepInfo {
    Nothing,
    /// A personal-space intrusion: smallest surface distance and the AV speed at that step.
    Danger {
        dmin: f32,
        speed: f32,
    },
    ReachGoal,
    Collision,
    CollisionVehicle,
    Timeout,
}

impl StepInfo {
    pub fn done(self) -> bool {
        matches!(self, StepInfo::ReachGoal | StepInfo::Collision | StepInfo::CollisionVehicle | StepInfo::Timeout)
    }

    /// The name the authors log.
    pub fn name(self) -> &'static str {
        match self {
            StepInfo::Nothing => "Nothing",
            StepInfo::Danger { .. } => "Intrusion",
            StepInfo::ReachGoal => "Reaching goal",
            StepInfo::Collision => "Collision",
            StepInfo::CollisionVehicle => "Collision_Vehicle",
            StepInfo::Timeout => "Timeout",
        }
    }
}

/// What one step produced. `reward` includes `pred_reward` once [`CrowdEnv::observe`] has run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition {
    pub reward: f64,
    /// The env's own reward (branch reward + spin + backward penalties).
    pub env_reward: f64,
    /// `r_pred` of the prediction envs (0 without prediction).
    pub pred_reward: f64,
    pub info: StepInfo,
    pub done: bool,
}

/// The policy's input (spec §10). Pedestrian rows are relative offsets in the world frame,
/// padded with `padding_value` and, by default, sorted by distance.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// `[px, py, radius, gx, gy, v_pref, theta]`, absolute.
    pub robot_node: [f32; 7],
    /// `[vx, vy]`.
    pub temporal_edges: [f32; 2],
    /// Features per pedestrian row: 2, 14 or 42.
    pub width: usize,
    /// `max_pedestrians × width`, row-major.
    pub spatial_edges: Vec<f32>,
    /// True for the first `visible` rows.
    pub visible_mask: Vec<bool>,
    /// Visible pedestrians (the authors' `detected_human_num` is `max(visible, 1)`).
    pub visible: usize,
    /// Other vehicles, `max_vehicles × 2`, only with `consider_vehicles`.
    pub vehicle_edges: Vec<f32>,
    pub visible_vehicles: usize,
}

impl Observation {
    fn new(cfg: &EnvConfig) -> Observation {
        let n = cfg.splits.max_pedestrians;
        let width = cfg.features_per_pedestrian();
        let pad = cfg.padding_value as f32;
        let nv = if cfg.consider_vehicles { cfg.splits.max_vehicles } else { 0 };
        Observation {
            robot_node: [0.0; 7],
            temporal_edges: [0.0; 2],
            width,
            spatial_edges: vec![pad; n * width],
            visible_mask: vec![false; n],
            visible: 0,
            vehicle_edges: vec![pad; nv * 2],
            visible_vehicles: 0,
        }
    }

    /// The authors' `detected_human_num`: visible pedestrians, replaced by 1 when none is visible.
    pub fn detected_human_num(&self) -> usize {
        self.visible.max(1)
    }

    /// Row `r` of the pedestrian features.
    pub fn row(&self, r: usize) -> &[f32] {
        &self.spatial_edges[r * self.width..(r + 1) * self.width]
    }
}

/// The AV's kinematic state, float32 as in the authors' code (spec §12).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RobotState {
    pub px: f32,
    pub py: f32,
    pub vx: f32,
    pub vy: f32,
    /// Signed speed command of the last step (RL mode may drive backwards).
    pub v: f32,
    pub theta: f32,
}

impl RobotState {
    pub fn speed(&self) -> f32 {
        (self.vx * self.vx + self.vy * self.vy).sqrt()
    }
}

/// The unicycle ("differential drive" arc) update of spec §6, in float32 like the authors.
pub fn unicycle_f32(s: &RobotState, v: f32, r: f32, dt: f32, eps: f32) -> RobotState {
    let (px, py) = if r.abs() < eps {
        (s.px + v * s.theta.cos() * dt, s.py + v * s.theta.sin() * dt)
    } else {
        let radius = v / (r / dt);
        (s.px - radius * s.theta.sin() + radius * (s.theta + r).sin(), s.py + radius * s.theta.cos() - radius * (s.theta + r).cos())
    };
    let theta = ((s.theta as f64 + r as f64).rem_euclid(std::f64::consts::TAU)) as f32;
    RobotState { px, py, vx: v * theta.cos(), vy: v * theta.sin(), v, theta }
}

/// The same update in float64 (the `fixes.float64_kinematics` option).
pub fn unicycle_f64(s: &RobotState, v: f32, r: f32, dt: f32, eps: f32) -> RobotState {
    let (v, r, dt, th) = (v as f64, r as f64, dt as f64, s.theta as f64);
    let (px, py) = if r.abs() < eps as f64 {
        (s.px as f64 + v * th.cos() * dt, s.py as f64 + v * th.sin() * dt)
    } else {
        let radius = v / (r / dt);
        (s.px as f64 - radius * th.sin() + radius * (th + r).sin(), s.py as f64 + radius * th.cos() - radius * (th + r).cos())
    };
    let theta = (th + r).rem_euclid(std::f64::consts::TAU);
    RobotState { px: px as f32, py: py as f32, vx: (v * theta.cos()) as f32, vy: (v * theta.sin()) as f32, v: v as f32, theta: theta as f32 }
}

/// Wraps an angle to (−π, π].
pub fn wrap_to_pi(a: f64) -> f64 {
    let w = (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    if w == -std::f64::consts::PI { std::f64::consts::PI } else { w }
}

/// The crowd-navigation environment.
///
/// The paper's Human-Driver row on the test split (the authors' evaluation protocol):
///
/// ```no_run
/// use crowdnav_env::{CrowdEnv, EnvConfig, HumanDriver, MetricOptions, Split, Summary};
///
/// let mut cfg = EnvConfig::default();
/// cfg.human_driver = true;
/// let set = crowdnav_env::load_scenarios("../shared/data/hbs.csv".as_ref(), &cfg)?;
/// let mut env = CrowdEnv::new(cfg, crowdnav_env::scenario_list(&set, Some(Split::Test)), None)?;
/// let records = crowdnav_env::evaluate(&mut env, &mut HumanDriver, |_| {});
/// let row = Summary::new("human-driver", "test", &records, 0.5, MetricOptions::default());
/// assert_eq!(row.success_rate, 1.0);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub struct CrowdEnv {
    cfg: EnvConfig,
    scenarios: Arc<Vec<Arc<Scenario>>>,
    predictor: Option<Arc<dyn TrajectoryPredictor>>,
    scenario: Arc<Scenario>,
    frame: usize,
    robot: RobotState,
    /// The last `HISTORY` AV states `[x, y, vx, vy, t]` the predictor sees (spec §6).
    history: [AgentState; HISTORY],
    /// Progress potential: minus the distance to the goal at the last "Nothing" step.
    potential: f64,
    steps: usize,
    /// Pedestrians present at the current frame, ascending column.
    present: Vec<usize>,
    forecasts: Vec<PedestrianForecast>,
    obs: Observation,
    /// Sort scratch: (distance², present-list index).
    order: Vec<(f32, usize)>,
    last: Option<Transition>,
    /// The factor on r_pred now: `cfg.reward.prediction_reward_scale` unless an actor follows
    /// the warm-up schedule ([`CrowdEnv::set_prediction_reward_scale`]).
    pred_reward_scale: f64,
}

impl CrowdEnv {
    /// Builds an environment over `scenarios`. 'truth' mode brings its own predictor; 'inferred'
    /// mode needs one whose uncertainty awareness matches the config.
    pub fn new(
        cfg: EnvConfig,
        scenarios: Arc<Vec<Arc<Scenario>>>,
        predictor: Option<Arc<dyn TrajectoryPredictor>>,
    ) -> Result<CrowdEnv, crate::config::ConfigError> {
        cfg.validate()?;
        let bad = |message: String| crate::config::ConfigError { field: "env.prediction".into(), message };
        let predictor: Option<Arc<dyn TrajectoryPredictor>> = match cfg.prediction {
            PredictionMode::None => None,
            PredictionMode::Truth => Some(Arc::new(TruthPredictor { hold_current_position: cfg.fixes.truth_hold_current_position })),
            PredictionMode::Inferred => {
                let p = predictor.ok_or_else(|| bad("`inferred` needs a trained predictor, and none was given".into()))?;
                if p.uncertainty_aware() != cfg.uncertainty_aware {
                    return Err(bad(format!(
                        "predictor `{}` is {}uncertainty-aware but env.uncertainty_aware = {}",
                        p.name(),
                        if p.uncertainty_aware() { "" } else { "not " },
                        cfg.uncertainty_aware
                    )));
                }
                Some(p)
            }
        };
        let scenario = scenarios
            .first()
            .cloned()
            .ok_or_else(|| crate::config::ConfigError { field: "scenarios".into(), message: "the environment needs at least one scenario".into() })?;
        let obs = Observation::new(&cfg);
        let mut env = CrowdEnv {
            scenarios,
            predictor,
            scenario,
            frame: 0,
            robot: RobotState::default(),
            history: [[0.0; 5]; HISTORY],
            potential: 0.0,
            steps: 0,
            present: Vec::with_capacity(cfg.splits.max_pedestrians),
            forecasts: Vec::with_capacity(cfg.splits.max_pedestrians),
            obs,
            order: Vec::with_capacity(cfg.splits.max_pedestrians),
            last: None,
            pred_reward_scale: cfg.reward.prediction_reward_scale,
            cfg,
        };
        env.begin_reset(0);
        Ok(env)
    }

    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    /// Sets the factor on r_pred for the transitions to come (an actor following
    /// `env.reward.prediction_reward_warmup`); `k` must be finite and ≥ 0.
    pub fn set_prediction_reward_scale(&mut self, k: f64) {
        assert!(k.is_finite() && k >= 0.0, "r_pred factor {k}: it must be a finite number ≥ 0");
        self.pred_reward_scale = k;
    }

    pub fn scenarios(&self) -> &Arc<Vec<Arc<Scenario>>> {
        &self.scenarios
    }

    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    pub fn predictor(&self) -> Option<&Arc<dyn TrajectoryPredictor>> {
        self.predictor.as_ref()
    }

    /// The env frame index (5 at reset).
    pub fn frame(&self) -> usize {
        self.frame
    }

    /// `step()` calls since the last reset.
    pub fn steps(&self) -> usize {
        self.steps
    }

    pub fn robot(&self) -> &RobotState {
        &self.robot
    }

    pub fn robot_history(&self) -> &[AgentState; HISTORY] {
        &self.history
    }

    pub fn observation(&self) -> &Observation {
        &self.obs
    }

    /// The forecasts of the last observation (empty without prediction).
    pub fn forecasts(&self) -> &[PedestrianForecast] {
        &self.forecasts
    }

    /// Pedestrians present at the current frame.
    pub fn present_pedestrians(&self) -> &[usize] {
        &self.present
    }

    /// The last transition (None right after a reset).
    pub fn last_transition(&self) -> Option<&Transition> {
        self.last.as_ref()
    }

    /// The frame at which the episode times out: `L + extended_time_out`.
    pub fn timeout_frame(&self) -> usize {
        self.scenario.length + self.cfg.extended_time_out
    }

    pub fn distance_to_goal(&self) -> f64 {
        let g = self.scenario.goal;
        ((self.robot.px as f64 - g[0] as f64).powi(2) + (self.robot.py as f64 - g[1] as f64).powi(2)).sqrt()
    }

    /// Resets to the scenario at `index` of this env's list and builds the first observation.
    pub fn reset(&mut self, index: usize) -> &Observation {
        self.begin_reset(index);
        self.finish_with_own_predictor();
        &self.obs
    }

    /// Applies `action` and builds the next observation (running the predictor if there is one).
    pub fn step(&mut self, action: Action) -> Transition {
        self.advance(action);
        self.finish_with_own_predictor();
        self.last.expect("advance records the transition")
    }

    fn finish_with_own_predictor(&mut self) {
        if let Some(p) = self.predictor.clone() {
            let mut out = [std::mem::take(&mut self.forecasts)];
            let req = [self.prediction_request()];
            p.predict(&req, &mut out);
            let [f] = out;
            self.observe(Some(f));
        } else {
            self.observe(None);
        }
    }

    /// Phase one of a reset: the scenario's first state, no observation yet.
    pub fn begin_reset(&mut self, index: usize) {
        self.scenario = self.scenarios[index].clone();
        self.frame = HISTORY - 1;
        let s = self.scenario.ego[self.frame];
        let (vx, vy) = (s[2], s[3]);
        self.robot = RobotState { px: s[0], py: s[1], vx, vy, v: (vx * vx + vy * vy).sqrt(), theta: vy.atan2(vx) };
        if self.cfg.fixes.at_rest_heading_from_path && self.robot.v < AT_REST_MPS {
            let leaving = self.scenario.ego[self.frame..self.scenario.length].iter().find(|e| (e[0] - s[0]).hypot(e[1] - s[1]) >= 1.0);
            if let Some(e) = leaving {
                self.robot.theta = (e[1] - s[1]).atan2(e[0] - s[0]);
            }
        }
        self.history.copy_from_slice(&self.scenario.ego[0..HISTORY]);
        self.potential = -self.distance_to_goal();
        self.steps = 0;
        self.last = None;
        self.update_present();
    }

    /// Between [`Self::begin_reset`] and the first observation: turns the AV to `theta`, its speed
    /// kept along the new heading (`env.random_start_heading`).
    pub fn turn_at_reset(&mut self, theta: f32) {
        assert_eq!(self.steps, 0, "the AV is turned at reset only");
        let v = self.robot.v;
        self.robot = RobotState { vx: v * theta.cos(), vy: v * theta.sin(), theta, ..self.robot };
    }

    /// Phase one of a step: clip the action, move the AV and the world, compute the env reward
    /// and termination (spec Appendix A up to `calc_reward`).
    pub fn advance(&mut self, action: Action) -> Transition {
        let cfg = &self.cfg;
        self.frame += 1;
        self.steps += 1;
        let (v_act, r_act): (f64, f64);
        if cfg.human_driver {
            let prev_theta = self.robot.theta;
            let s = self.scenario.ego[self.frame];
            let (vx, vy) = (s[2], s[3]);
            let v = (vx * vx + vy * vy).sqrt();
            self.robot = RobotState { px: s[0], py: s[1], vx, vy, v, theta: vy.atan2(vx) };
            self.history.copy_from_slice(&self.scenario.ego[self.frame + 1 - HISTORY..=self.frame]);
            v_act = v as f64;
            let dtheta = self.robot.theta as f64 - prev_theta as f64;
            r_act = if cfg.fixes.wrap_human_heading_change { wrap_to_pi(dtheta) } else { dtheta };
        } else {
            let vmax = cfg.robot.v_pref as f32;
            let rmax = cfg.robot.max_heading_change as f32;
            let v = (vmax * action[0]).clamp(-vmax, vmax);
            let r = (rmax * action[1]).clamp(-rmax, rmax);
            let dt = cfg.time_step as f32;
            let eps = cfg.robot.straight_epsilon as f32;
            let mut next = if cfg.fixes.float64_kinematics { unicycle_f64(&self.robot, v, r, dt, eps) } else { unicycle_f32(&self.robot, v, r, dt, eps) };
            if cfg.fixes.wrap_rl_heading {
                next.theta = wrap_to_pi(next.theta as f64) as f32;
            }
            self.robot = next;
            self.history.rotate_left(1);
            self.history[HISTORY - 1] = [next.px, next.py, next.vx, next.vy, 0.5];
            v_act = v as f64;
            r_act = r as f64;
        }
        self.update_present();
        let (env_reward, info) = self.calc_reward(v_act, r_act);
        let t = Transition { reward: env_reward, env_reward, pred_reward: 0.0, info, done: info.done() };
        self.last = Some(t);
        t
    }

    fn update_present(&mut self) {
        self.present.clear();
        let peds = &self.scenario.pedestrians;
        self.present.extend((0..peds.len()).filter(|&i| peds.present(self.frame, i)));
    }

    /// `calc_reward` of spec §9.1–§9.2.
    fn calc_reward(&mut self, v_act: f64, r_act: f64) -> (f64, StepInfo) {
        let cfg = &self.cfg;
        let p = Vector2::new(self.robot.px, self.robot.py);
        let surface = (cfg.pedestrian_radius + cfg.robot.radius) as f32;
        let speed = self.robot.speed();
        let mut dmin = f32::INFINITY;
        let mut speed_at_dmin = 0.0f32;
        let mut collision = false;
        for &i in &self.present {
            let s = self.scenario.pedestrians.get(self.frame, i).expect("present");
            let d = (Vector2::new(s[0], s[1]) - p).norm() - surface;
            if !cfg.human_driver && d < 0.0 {
                collision = true;
                break;
            } else if d < dmin {
                dmin = d;
                speed_at_dmin = speed;
            }
        }
        let vehicle_collision = cfg.consider_vehicles && {
            let vs = &self.scenario.vehicles;
            let reach = (cfg.vehicle_radius + cfg.robot.radius) as f32;
            (0..vs.len()).filter_map(|j| vs.get(self.frame, j)).any(|s| (Vector2::new(s[0], s[1]) - p).norm() - reach < 0.0)
        };
        let dist_goal = self.distance_to_goal();
        let rw = &cfg.reward;
        let (base, info) = if self.frame >= self.timeout_frame() {
            (0.0, StepInfo::Timeout)
        } else if collision {
            (rw.collision_penalty, StepInfo::Collision)
        } else if vehicle_collision {
            (rw.vehicle_collision_penalty, StepInfo::CollisionVehicle)
        } else if dist_goal < cfg.robot.goal_radius {
            (rw.success_reward, StepInfo::ReachGoal)
        } else if (dmin as f64) < rw.discomfort_dist {
            let mut r = (dmin as f64 - rw.discomfort_dist) * rw.discomfort_penalty_factor * cfg.time_step;
            if cfg.speed_dependent_danger() {
                r *= 1.0 + speed_at_dmin as f64 / cfg.robot.v_pref;
            }
            if cfg.fixes.progress_on_danger_steps {
                self.potential = -dist_goal;
            }
            (r, StepInfo::Danger { dmin, speed: speed_at_dmin })
        } else {
            let now = -dist_goal;
            let r = now - self.potential;
            self.potential = now;
            (r, StepInfo::Nothing)
        };
        let spin = -rw.spin_penalty * r_act * r_act;
        let back = if v_act < 0.0 { -rw.backward_penalty * v_act.abs() } else { 0.0 };
        (base + spin + back, info)
    }

    /// What the predictor needs for the current state (spec §6 plan, §10.3 inputs).
    pub fn prediction_request(&self) -> PredictionRequest<'_> {
        let cur = self.history[HISTORY - 1];
        let dt = self.cfg.time_step as f32;
        let mut plan = [[0.0f32; 5]; HORIZON];
        for (k, row) in plan.iter_mut().enumerate() {
            let t = (k + 1) as f32 * dt;
            *row = [self.robot.px + t * self.robot.vx, self.robot.py + t * self.robot.vy, self.robot.vx, self.robot.vy, cur[4] + t];
        }
        PredictionRequest { scenario: &self.scenario, frame: self.frame, robot_history: self.history, robot_plan: plan, pedestrians: &self.present }
    }

    /// Phase two: builds the observation from the current state and `forecasts` (one per present
    /// pedestrian, as [`TrajectoryPredictor::predict`] returns them), and adds `r_pred` to the
    /// last transition. Returns `r_pred`.
    pub fn observe(&mut self, forecasts: Option<Vec<PedestrianForecast>>) -> f64 {
        self.forecasts = forecasts.unwrap_or_default();
        let cfg = &self.cfg;
        let r = &self.robot;
        let g = self.scenario.goal;
        self.obs.robot_node = [r.px, r.py, cfg.robot.radius as f32, g[0], g[1], cfg.robot.v_pref as f32, r.theta];
        self.obs.temporal_edges = [r.vx, r.vy];
        let consider_vehicles = cfg.consider_vehicles;
        let pred_reward = if cfg.prediction == PredictionMode::None { 0.0 } else { self.pred_reward_scale * self.prediction_reward() };
        self.fill_pedestrian_rows();
        if consider_vehicles {
            self.fill_vehicle_rows();
        }
        if let Some(t) = self.last.as_mut() {
            t.pred_reward = pred_reward;
            t.reward = t.env_reward + pred_reward;
        }
        pred_reward
    }

    /// `r_pred` of spec §9.3 over every present pedestrian (visibility ignored).
    fn prediction_reward(&self) -> f64 {
        let cfg = &self.cfg;
        let p = Vector2::new(self.robot.px as f64, self.robot.py as f64);
        let r_sum = cfg.robot.radius + cfg.pedestrian_radius + cfg.reward.discomfort_dist;
        let sphere = 4.0 / 3.0 * std::f64::consts::PI * r_sum.powi(3);
        let delta = cfg.reward.collision_probability_threshold;
        let mut best = 0.0f64;
        for f in &self.forecasts {
            for k in 0..HORIZON {
                if !f.available[k] {
                    continue;
                }
                let mu = Vector2::new(f.mean[k].x as f64, f.mean[k].y as f64);
                let d = mu - p;
                let hit = if cfg.uncertainty_aware {
                    let cov = f.cov[k].cast::<f64>();
                    let det2pi = (2.0 * std::f64::consts::PI).powi(2) * cov.determinant();
                    match cov.try_inverse() {
                        Some(inv) if det2pi > 0.0 => {
                            let dm2 = (d.transpose() * inv * d)[(0, 0)];
                            dm2 < -2.0 * (delta * det2pi.sqrt() / sphere).ln()
                        }
                        _ => false,
                    }
                } else {
                    d.norm() < r_sum
                };
                if hit {
                    let penalty = 2.0 * cfg.reward.collision_penalty / 2f64.powi(k as i32 + 2);
                    best = best.min(penalty);
                    break; // later steps have smaller penalties
                }
            }
        }
        best
    }

    fn fill_pedestrian_rows(&mut self) {
        let cfg = &self.cfg;
        let width = self.obs.width;
        let layout = ObsLayout::of(cfg);
        let pad = cfg.padding_value as f32;
        let half_fov = cfg.robot.fov / 2.0;
        let (px, py) = (self.robot.px, self.robot.py);
        let heading = (self.robot.theta.cos() as f64, self.robot.theta.sin() as f64);
        self.order.clear();
        for (n, &i) in self.present.iter().enumerate() {
            let s = self.scenario.pedestrians.get(self.frame, i).expect("present");
            let (dx, dy) = (s[0] - px, s[1] - py);
            let d = (dx * dx + dy * dy).sqrt();
            // The authors' FOV test normalises the offset: a pedestrian exactly at the AV's centre
            // gives NaN and is invisible (spec §8).
            let in_fov = d > 0.0 && {
                let cos = (heading.0 * dx as f64 + heading.1 * dy as f64) / d as f64;
                cos.clamp(-1.0, 1.0).acos() <= half_fov
            };
            if in_fov && d - (cfg.pedestrian_radius + cfg.robot.radius) as f32 <= cfg.robot.sensor_range as f32 {
                self.order.push((d, n));
            }
        }
        if cfg.sort_pedestrians {
            self.order.sort_by(|a, b| a.0.total_cmp(&b.0));
        }
        let rows = cfg.splits.max_pedestrians;
        let visible = self.order.len().min(rows);
        self.obs.spatial_edges.fill(pad);
        self.obs.visible_mask.fill(false);
        self.obs.visible = visible;
        for (row, &(_, n)) in self.order.iter().take(visible).enumerate() {
            let i = self.present[n];
            let s = self.scenario.pedestrians.get(self.frame, i).expect("present");
            let out = &mut self.obs.spatial_edges[row * width..(row + 1) * width];
            out[0] = s[0] - px;
            out[1] = s[1] - py;
            self.obs.visible_mask[row] = true;
            if layout == ObsLayout::Offset {
                continue;
            }
            let f = &self.forecasts[n];
            debug_assert_eq!(f.pedestrian, i);
            for k in 0..HORIZON {
                let m = layout.mean(k);
                out[m] = f.mean[k].x - px;
                out[m + 1] = f.mean[k].y - py;
            }
            if layout == ObsLayout::UncertaintyAware {
                let identity = layout.covariances()[0];
                out[identity..identity + 4].copy_from_slice(&[1.0, 0.0, 0.0, 1.0]);
                for k in 0..HORIZON {
                    let (c, at) = (&f.cov[k], layout.cov(k));
                    out[at..at + 4].copy_from_slice(&[c[(0, 0)], c[(0, 1)], c[(1, 0)], c[(1, 1)]]);
                }
            }
        }
    }

    fn fill_vehicle_rows(&mut self) {
        let cfg = &self.cfg;
        let pad = cfg.padding_value as f32;
        let (px, py) = (self.robot.px, self.robot.py);
        let vs = &self.scenario.vehicles;
        let range = cfg.robot.sensor_range as f32;
        let reach = (cfg.vehicle_radius + cfg.robot.radius) as f32;
        let mut rows: Vec<(f32, f32, f32)> = (0..vs.len())
            .filter_map(|j| vs.get(self.frame, j))
            .map(|s| (s[0] - px, s[1] - py))
            .map(|(dx, dy)| ((dx * dx + dy * dy).sqrt(), dx, dy))
            .filter(|&(d, _, _)| d > 0.0 && d - reach <= range)
            .collect();
        rows.sort_by(|a, b| a.0.total_cmp(&b.0));
        rows.truncate(cfg.splits.max_vehicles);
        self.obs.vehicle_edges.fill(pad);
        for (k, &(_, dx, dy)) in rows.iter().enumerate() {
            self.obs.vehicle_edges[2 * k] = dx;
            self.obs.vehicle_edges[2 * k + 1] = dy;
        }
        self.obs.visible_vehicles = rows.len();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::DangerPenalty;
    use crate::testkit::{scenarios, standing, walking};

    const V: f32 = (15.0f64 / 3.6) as f32;

    /// An ego car driving +x at 2 m/s from (0, 0) for 40 frames: the AV starts at x = 5 (frame 5),
    /// the goal is x = 39. Pedestrians as given.
    fn world(peds: Vec<crate::testkit::Track>) -> Arc<Vec<Arc<Scenario>>> {
        let mut tracks = vec![walking("car", 1116, 0..40, 0.0, 0.0, 2.0, 0.0)];
        tracks.extend(peds);
        scenarios(&tracks)
    }

    fn env(cfg: EnvConfig, peds: Vec<crate::testkit::Track>) -> CrowdEnv {
        let mut e = CrowdEnv::new(cfg, world(peds), None).unwrap();
        e.reset(0);
        e
    }

    fn close(a: f64, b: f64, tol: f64) {
        assert!((a - b).abs() <= tol, "{a} vs {b}");
    }

    #[test]
    fn unicycle_straight_arc_and_heading_wrap() {
        let s = RobotState { px: 1.0, py: 2.0, theta: 0.0, ..Default::default() };
        let n = unicycle_f32(&s, 2.0, 0.0, 0.5, 1e-4);
        assert_eq!((n.px, n.py, n.vx, n.vy), (2.0, 2.0, 2.0, 0.0));
        // Arc of radius R = v/(r/dt) = 20 m, turning left by 0.1 rad.
        let n = unicycle_f32(&s, 4.0, 0.1, 0.5, 1e-4);
        close(n.px as f64, 1.0 + 20.0 * 0.1f64.sin(), 1e-4);
        close(n.py as f64, 2.0 + 20.0 * (1.0 - 0.1f64.cos()), 1e-4);
        close(n.theta as f64, 0.1, 1e-7);
        // Python modulo: heading in [0, 2π) after an RL step, and the velocity uses the new heading.
        let s = RobotState { theta: 6.25, ..Default::default() };
        let n = unicycle_f32(&s, 1.0, 0.1, 0.5, 1e-4);
        close(n.theta as f64, 6.35 - std::f64::consts::TAU, 1e-5);
        close(n.vx as f64, (n.theta as f64).cos(), 1e-6);
        let s = RobotState { theta: 0.05, ..Default::default() };
        close(unicycle_f32(&s, 1.0, -0.1, 0.5, 1e-4).theta as f64, std::f64::consts::TAU - 0.05, 1e-5);
        // float64 variant agrees closely away from the small-r cancellation.
        let s = RobotState { px: 30.0, py: 40.0, theta: 1.0, ..Default::default() };
        let (a, b) = (unicycle_f32(&s, 3.0, 0.05, 0.5, 1e-4), unicycle_f64(&s, 3.0, 0.05, 0.5, 1e-4));
        close(a.px as f64, b.px as f64, 1e-4);
    }

    #[test]
    fn an_ego_at_rest_faces_the_way_it_leaves_with_the_fix_only() {
        // Parked at (0, 0) until frame 9 with a backwards jitter of 0.02 m/s, then off along +y.
        let mut rows: Vec<_> = (0..10).map(|f| (f, 0.0, 0.0, -0.02, 0.0)).collect();
        rows.extend((10..40).map(|f| (f, 0.0, (f - 9) as f32, 0.0, 2.0)));
        let parked = scenarios(&[crate::testkit::Track { label: "car", id: 1116, rows }]);
        let mut faithful = CrowdEnv::new(EnvConfig::default(), parked.clone(), None).unwrap();
        faithful.reset(0);
        close(faithful.robot().theta as f64, std::f64::consts::PI, 1e-6);
        let mut cfg = EnvConfig::default();
        cfg.fixes.at_rest_heading_from_path = true;
        let mut fixed = CrowdEnv::new(cfg.clone(), parked, None).unwrap();
        fixed.reset(0);
        close(fixed.robot().theta as f64, std::f64::consts::FRAC_PI_2, 1e-6);
        assert_eq!(fixed.robot().v, faithful.robot().v, "only the heading changes");
        // A moving ego keeps the data's heading.
        let mut moving = env(cfg, vec![]);
        moving.reset(0);
        assert_eq!(moving.robot().theta, 0.0);
    }

    #[test]
    fn actions_are_clipped_and_backward_driving_is_penalised() {
        let mut e = env(EnvConfig::default(), vec![]);
        let theta0 = e.robot().theta;
        let t = e.step([3.0, -7.0]);
        assert_eq!(e.robot().v, V);
        close(wrap_to_pi((e.robot().theta - theta0) as f64), -0.1, 1e-6);
        // r_spin = −200·0.1² = −2 on top of the progress reward.
        let progress = t.env_reward + 2.0;
        assert!(progress > 1.9 && progress < 2.1, "{progress}");
        let mut e = env(EnvConfig::default(), vec![]);
        let d0 = e.distance_to_goal();
        let t = e.step([-0.5, 0.0]);
        assert_eq!(e.robot().v, -0.5 * V);
        assert!(e.robot().speed() > 0.0);
        let progress = d0 - e.distance_to_goal();
        close(t.env_reward, progress - 2.0 * 0.5 * V as f64, 1e-5);
        assert!(progress < 0.0);
    }

    #[test]
    fn progress_reward_is_the_drop_in_goal_distance() {
        let mut e = env(EnvConfig::default(), vec![]);
        let d0 = e.distance_to_goal();
        let t = e.step([0.5, 0.0]);
        assert_eq!(t.info, StepInfo::Nothing);
        close(t.reward, d0 - e.distance_to_goal(), 1e-9);
        close(t.reward, 0.5 * V as f64 * 0.5, 1e-5);
    }

    #[test]
    fn danger_penalty_both_forms_and_potential_freeze() {
        // A pedestrian 2.0 m ahead of where the AV will be after one step at 2 m/s (x = 6):
        // surface distance 2.0 − 1.3 = 0.7 < 1 → danger.
        let ped = || vec![standing("ped", 1, 0..40, 8.0, 0.0)];
        for (form, scale) in [(DangerPenalty::SpeedIndependent, 1.0), (DangerPenalty::SpeedDependent, 1.0 + 2.0 / V as f64)] {
            let mut cfg = EnvConfig::default();
            cfg.reward.danger_penalty = form;
            let mut e = env(cfg, ped());
            let t = e.step([2.0 / V, 0.0]);
            let StepInfo::Danger { dmin, speed } = t.info else { panic!("{:?}", t.info) };
            close(dmin as f64, 0.7, 1e-5);
            close(speed as f64, 2.0, 1e-5);
            close(t.reward, 20.0 * (0.7 - 1.0) * scale, 1e-4);
        }
        // The potential is not updated on danger steps: the next "Nothing" step pays both steps'
        // progress (faithful), or only its own with the fix.
        for fix in [false, true] {
            let mut cfg = EnvConfig::default();
            cfg.fixes.progress_on_danger_steps = fix;
            // Pedestrian walks away fast after frame 6, so step 2 is clear.
            let mut e = env(
                cfg,
                vec![crate::testkit::Track { label: "ped", id: 1, rows: (0..40).map(|f| (f, if f <= 6 { 8.0 } else { 8.0 + 50.0 }, 0.0, 0.0, 0.0)).collect() }],
            );
            let d0 = e.distance_to_goal();
            assert!(matches!(e.step([2.0 / V, 0.0]).info, StepInfo::Danger { .. }));
            let d1 = e.distance_to_goal();
            let t = e.step([2.0 / V, 0.0]);
            assert_eq!(t.info, StepInfo::Nothing);
            let want = if fix { d1 - e.distance_to_goal() } else { d0 - e.distance_to_goal() };
            close(t.reward, want, 1e-6);
        }
    }

    #[test]
    fn collision_in_rl_mode_but_not_for_the_human_driver() {
        let ped = || vec![standing("ped", 1, 0..40, 6.5, 0.0)];
        let mut e = env(EnvConfig::default(), ped());
        let t = e.step([2.0 / V, 0.0]);
        assert_eq!(t.info, StepInfo::Collision);
        assert!(t.done);
        close(t.reward, -20.0, 1e-9);
        let cfg = EnvConfig { human_driver: true, ..EnvConfig::default() };
        let mut e = env(cfg, ped());
        let t = e.step([0.0, 0.0]);
        let StepInfo::Danger { dmin, .. } = t.info else { panic!("{:?}", t.info) };
        assert!(dmin < 0.0);
        assert!(!t.done);
    }

    #[test]
    fn reaching_the_goal_and_timing_out() {
        // The ego data end at frame 39 (x = 39): the goal. Human replay reaches it within 2 m.
        let cfg = EnvConfig { human_driver: true, ..EnvConfig::default() };
        let mut e = env(cfg, vec![]);
        let mut last = None;
        for _ in 0..60 {
            let t = e.step([0.0, 0.0]);
            if t.done {
                last = Some(t);
                break;
            }
        }
        let t = last.unwrap();
        assert_eq!(t.info, StepInfo::ReachGoal);
        close(t.env_reward, 10.0, 1e-9);
        assert!(e.distance_to_goal() < 2.0);
        // Standing still: timeout on step L + 25 (frame L + 30), reward 0.
        let mut e = env(EnvConfig::default(), vec![]);
        let mut n = 0;
        let t = loop {
            n += 1;
            let t = e.step([0.0, 0.0]);
            if t.done {
                break t;
            }
        };
        assert_eq!(t.info, StepInfo::Timeout);
        assert_eq!(n, 40 + 25);
        assert_eq!(e.frame(), e.timeout_frame());
        assert_eq!(t.reward, 0.0);
    }

    #[test]
    fn two_feature_observation_is_sorted_padded_and_range_limited() {
        let peds = vec![
            standing("ped", 1, 0..40, -3.0, 8.0), // visible (centre distance ≈ 11.3)
            standing("ped", 2, 0..40, 7.0, 1.0),  // nearest at reset (AV at x = 5)
            standing("ped", 3, 0..40, 5.0, 16.2), // just inside the 16.3 m centre range
            standing("ped", 4, 0..40, 5.0, 16.4), // just outside
        ];
        let e = env(EnvConfig::default(), peds);
        let o = e.observation();
        assert_eq!(e.robot().px, 5.0);
        assert_eq!((o.width, o.visible, o.detected_human_num()), (2, 3, 3));
        assert_eq!(o.row(0), &[2.0, 1.0]);
        assert_eq!(o.row(1), &[-8.0, 8.0]);
        assert!((o.row(2)[1] - 16.2).abs() < 1e-5);
        assert_eq!(o.row(3), &[30.0, 30.0]);
        assert_eq!(&o.visible_mask[..4], &[true, true, true, false]);
        assert_eq!(o.spatial_edges.len(), 60 * 2);
        assert_eq!(o.robot_node[2..6], [1.0, 39.0, 0.0, V]);
        assert_eq!(o.temporal_edges, [2.0, 0.0]);
        // No pedestrian: detected_human_num is the authors' dummy 1.
        let e = env(EnvConfig::default(), vec![]);
        assert_eq!((e.observation().visible, e.observation().detected_human_num()), (0, 1));
    }

    #[test]
    fn truth_prediction_gives_fourteen_features_and_the_prediction_reward() {
        // A pedestrian walking −x at 2 m/s: at frame f it is at x = 15 − f.
        let peds = vec![walking("ped", 1, 0..40, 15.0, 0.0, -2.0, 0.0)];
        let mut cfg = EnvConfig { prediction: PredictionMode::Truth, ..EnvConfig::default() };
        cfg.reward.danger_penalty = DangerPenalty::SpeedIndependent;
        let mut e = CrowdEnv::new(cfg, world(peds), None).unwrap();
        e.reset(0);
        let o = e.observation();
        assert_eq!(o.width, 14);
        // At reset (frame 5) the AV is at x = 5 and the pedestrian at x = 10.
        assert_eq!(o.row(0)[0..2], [5.0, 0.0]);
        for k in 1..=6 {
            assert!((o.row(0)[2 * k] - (5.0 - k as f32)).abs() < 1e-5, "k={k}: {:?}", o.row(0));
        }
        // Standing still at x = 5: the pedestrian (x = 9 − k at frame 6 + k) first comes within
        // 2.3 m of the AV's current position at k = 2 (x = 7): r_pred = −20/2² = −5.
        let t = e.step([0.0, 0.0]);
        assert_eq!(t.info, StepInfo::Nothing);
        close(t.pred_reward, -5.0, 1e-12);
        close(t.reward, t.env_reward - 5.0, 1e-12);
        // `prediction_reward_scale` scales r_pred alone; 0 keeps the 14 predicted features.
        for (scale, expected) in [(0.25, -1.25), (0.0, 0.0)] {
            let mut cfg = e.config().clone();
            cfg.reward.prediction_reward_scale = scale;
            let mut scaled = CrowdEnv::new(cfg, world(vec![walking("ped", 1, 0..40, 15.0, 0.0, -2.0, 0.0)]), None).unwrap();
            scaled.reset(0);
            let u = scaled.step([0.0, 0.0]);
            close(u.pred_reward, expected, 1e-12);
            close(u.env_reward, t.env_reward, 1e-12);
            assert_eq!(scaled.observation().width, 14);
            // An actor following the warm-up sets the same factor on an env built with 1.
            let mut set = CrowdEnv::new(e.config().clone(), world(vec![walking("ped", 1, 0..40, 15.0, 0.0, -2.0, 0.0)]), None).unwrap();
            set.set_prediction_reward_scale(scale);
            set.reset(0);
            close(set.step([0.0, 0.0]).pred_reward, expected, 1e-12);
        }
    }

    #[test]
    fn truth_prediction_of_a_vanishing_pedestrian_reproduces_the_hold_bug() {
        // Pedestrian present until frame 6 only; after one step (frame 6) it is gone at t+1.
        let peds = [standing("ped", 1, 0..7, 14.0, 3.0)];
        for (fix, want) in [(false, [0.0f32, 0.0]), (true, [14.0, 3.0])] {
            let mut cfg = EnvConfig { prediction: PredictionMode::Truth, ..EnvConfig::default() };
            cfg.fixes.truth_hold_current_position = fix;
            let mut e = CrowdEnv::new(cfg, world(peds.iter().map(|t| standing(t.label, t.id, 0..7, 14.0, 3.0)).collect()), None).unwrap();
            e.reset(0);
            e.step([0.0, 0.0]);
            let f = &e.forecasts()[0];
            assert_eq!(f.available, [false; HORIZON]);
            assert_eq!([f.mean[5].x, f.mean[5].y], want, "fix = {fix}");
        }
    }

    /// A predictor placing every pedestrian on the AV's current position with a chosen covariance.
    struct OnTheAv(f32, bool);
    impl TrajectoryPredictor for OnTheAv {
        fn name(&self) -> &str {
            "on-the-av"
        }
        fn uncertainty_aware(&self) -> bool {
            self.1
        }
        fn predict(&self, requests: &[PredictionRequest<'_>], out: &mut [Vec<PedestrianForecast>]) {
            for (r, o) in requests.iter().zip(out.iter_mut()) {
                o.clear();
                let p = r.robot_history[HISTORY - 1];
                for (k, &i) in r.pedestrians.iter().enumerate() {
                    let mut cov = [nalgebra::Matrix2::identity(); HORIZON];
                    for (j, c) in cov.iter_mut().enumerate() {
                        *c = nalgebra::Matrix2::new(self.0, 0.01 * j as f32, 0.01 * j as f32, self.0 * 2.0);
                    }
                    let off = k as f32 * 100.0; // only the first pedestrian is on the AV
                    o.push(PedestrianForecast { pedestrian: i, mean: [Vector2::new(p[0] + off, p[1]); HORIZON], cov, available: [true; HORIZON] });
                }
            }
        }
    }

    #[test]
    fn uncertainty_aware_layout_and_collision_probability_reward() {
        let peds = vec![standing("ped", 1, 0..40, 14.0, 0.0)];
        let cfg = EnvConfig { prediction: PredictionMode::Inferred, uncertainty_aware: true, ..EnvConfig::default() };
        // Σ = diag(0.5, 1): V_s·N(μ; μ, Σ) = 50.96 / (2π·sqrt(0.5)) ≈ 11.5 > 0.1 → hit at k = 1.
        let p: Arc<dyn TrajectoryPredictor> = Arc::new(OnTheAv(0.5, true));
        let mut e = CrowdEnv::new(cfg.clone(), world(peds), Some(p)).unwrap();
        e.reset(0);
        let row = e.observation().row(0).to_vec();
        assert_eq!(row.len(), 42);
        assert_eq!(row[0..6], [9.0, 0.0, 1.0, 0.0, 0.0, 1.0]);
        assert_eq!(row[6..18], [0.0; 12]);
        for k in 0..HORIZON {
            let c = &row[18 + 4 * k..22 + 4 * k];
            let off = 0.01 * k as f32;
            assert_eq!(c, &[0.5, off, off, 1.0], "k = {k}");
        }
        close(e.step([0.0, 0.0]).pred_reward, -10.0, 1e-12);
        // A huge covariance spreads the density below the 10 % threshold: no hit.
        let p: Arc<dyn TrajectoryPredictor> = Arc::new(OnTheAv(1e4, true));
        let mut e = CrowdEnv::new(cfg, world(vec![standing("ped", 1, 0..40, 14.0, 0.0)]), Some(p)).unwrap();
        e.reset(0);
        assert_eq!(e.step([0.0, 0.0]).pred_reward, 0.0);
    }

    #[test]
    fn inferred_mode_checks_its_predictor() {
        let cfg = EnvConfig { prediction: PredictionMode::Inferred, uncertainty_aware: true, ..EnvConfig::default() };
        let err = CrowdEnv::new(cfg.clone(), world(vec![]), None).err().unwrap();
        assert_eq!(err.field, "env.prediction");
        let p: Arc<dyn TrajectoryPredictor> = Arc::new(OnTheAv(1.0, false));
        let err = CrowdEnv::new(cfg, world(vec![]), Some(p)).err().unwrap();
        assert!(err.message.contains("not uncertainty-aware"), "{err}");
    }

    #[test]
    fn wrap_to_pi_range() {
        close(wrap_to_pi(3.0 * std::f64::consts::PI), std::f64::consts::PI, 1e-12);
        close(wrap_to_pi(-std::f64::consts::PI), std::f64::consts::PI, 1e-12);
        close(wrap_to_pi(6.0), 6.0 - std::f64::consts::TAU, 1e-12);
    }
}
