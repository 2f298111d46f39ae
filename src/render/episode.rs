//! The episode, run once: one [`Snapshot`] per env step of everything the drawing needs (poses,
//! trails, visibility, forecasts with their 1σ ellipses), so drawing never touches the env.

use crowdnav_env::{CrowdEnv, HISTORY, Planner, StepInfo, run_episode};

use super::view::Ellipse;

/// Pedestrian frames of past trajectory drawn behind each pedestrian (the paper's 6 frames, 3 s).
pub(super) const TRAIL_FRAMES: usize = HISTORY;
/// Below this speed a replayed car's logged heading is meaningless.
pub(super) const STOPPED_MPS: f32 = 0.05;

/// Sizes of the drawn things, metres (from the env config).
#[derive(Debug, Clone, Copy)]
pub(super) struct Radii {
    pub(super) robot: f32,
    pub(super) pedestrian: f32,
    /// Pedestrian radius + discomfort distance: the personal-space ring.
    pub(super) personal: f32,
    /// Sensor range (surface to surface) + AV radius, around the AV centre.
    pub(super) sensor: f32,
    pub(super) goal: f32,
    pub(super) vehicle: f32,
}

impl Default for Radii {
    fn default() -> Self {
        Radii { robot: 1.0, pedestrian: 0.3, personal: 1.3, sensor: 16.0, goal: 2.0, vehicle: 0.7 }
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(super) struct Pose {
    pub(super) x: f32,
    pub(super) y: f32,
    pub(super) theta: f32,
    pub(super) speed: f32,
}

/// One predicted future step of a pedestrian.
#[derive(Debug, Clone, Copy)]
pub(super) struct ForecastStep {
    pub(super) mean: [f32; 2],
    /// The 1σ ellipse, drawn only for uncertainty-aware predictors.
    pub(super) ellipse: Option<Ellipse>,
}

#[derive(Debug, Clone, Default)]
pub(super) struct PedSnap {
    pub(super) pos: [f32; 2],
    /// Within the AV's sensor range (in the observation).
    pub(super) visible: bool,
    /// Up to the last `TRAIL_FRAMES` positions, oldest first, ending at `pos`.
    pub(super) trail: Vec<[f32; 2]>,
    /// Predicted means k = 1..K (only the available ones), for visible pedestrians.
    pub(super) forecast: Vec<ForecastStep>,
}

#[derive(Debug, Clone, Default)]
pub(super) struct VehicleSnap {
    pub(super) pos: [f32; 2],
    pub(super) trail: Vec<[f32; 2]>,
}

/// The world after reset (step 0) or after one step.
#[derive(Debug, Clone, Default)]
pub(super) struct Snapshot {
    pub(super) step: usize,
    pub(super) robot: Pose,
    /// The step's info name (None at reset).
    pub(super) info: Option<&'static str>,
    /// Intrusion steps so far.
    pub(super) intrusions: usize,
    pub(super) peds: Vec<PedSnap>,
    pub(super) vehicles: Vec<VehicleSnap>,
    /// The planner's own plan from this step (MPC: positions p0..pK), drawn as a path.
    pub(super) planned: Vec<[f32; 2]>,
}

/// A whole episode, ready to draw.
#[derive(Debug, Clone)]
pub(super) struct Episode {
    pub(super) id: usize,
    pub(super) split: &'static str,
    pub(super) planner: String,
    pub(super) prediction: &'static str,
    pub(super) start: [f32; 2],
    pub(super) goal: [f32; 2],
    pub(super) dt: f64,
    pub(super) radii: Radii,
    /// Whether forecasts exist (draws the prediction legend).
    pub(super) forecasts: bool,
    /// Whether 1σ ellipses are drawn (uncertainty-aware predictor).
    pub(super) ellipses: bool,
    /// The final outcome ("success", ...).
    pub(super) outcome: &'static str,
    pub(super) frames: Vec<Snapshot>,
}

impl Episode {
    pub(super) fn last_step(&self) -> usize {
        self.frames.len() - 1
    }
}

/// Runs the episode of the scenario at `index` and snapshots every step.
/// Runs the episode and snapshots every step; `plan` reads the planner's current plan (if any).
pub(super) fn collect(env: &mut CrowdEnv, planner: &mut dyn Planner, index: usize, plan: &dyn Fn() -> Vec<[f32; 2]>) -> Episode {
    let mut frames = Vec::new();
    let mut intrusions = 0;
    let mut ellipses = false;
    let record = run_episode(env, planner, index, |env| {
        if env.last_transition().is_some_and(|t| matches!(t.info, StepInfo::Danger { .. })) {
            intrusions += 1;
        }
        ellipses = env.predictor().is_some_and(|p| p.uncertainty_aware());
        let mut snap = snapshot(env, intrusions, ellipses);
        snap.planned = plan();
        frames.push(snap);
    });
    let cfg = env.config();
    if cfg.human_driver {
        // The replayed log gives the heading as atan2(vy, vx), 0 while the car stands still: draw
        // the last heading it moved with instead.
        for n in 1..frames.len() {
            if frames[n].robot.speed < STOPPED_MPS {
                frames[n].robot.theta = frames[n - 1].robot.theta;
            }
        }
    }
    let sc = env.scenario();
    Episode {
        id: sc.id,
        split: sc.split.name(),
        planner: planner.name(),
        prediction: cfg.prediction.name(),
        start: sc.start(),
        goal: sc.goal,
        dt: cfg.time_step,
        radii: Radii {
            robot: cfg.robot.radius as f32,
            pedestrian: cfg.pedestrian_radius as f32,
            personal: (cfg.pedestrian_radius + cfg.reward.discomfort_dist) as f32,
            sensor: (cfg.robot.sensor_range + cfg.robot.radius) as f32,
            goal: cfg.robot.goal_radius as f32,
            vehicle: cfg.vehicle_radius as f32,
        },
        forecasts: env.predictor().is_some(),
        ellipses,
        outcome: record.outcome.name(),
        frames,
    }
}

/// Which present pedestrians the observation holds: the env's rule (spec §8: centre distance ≤
/// sensor range + both radii, inside the FOV, not exactly at the AV centre), capped like the
/// observation to its `visible` nearest.
pub(super) fn visible_flags(env: &CrowdEnv) -> Vec<bool> {
    let cfg = env.config();
    let r = env.robot();
    let half_fov = cfg.robot.fov / 2.0;
    let (hx, hy) = (r.theta.cos() as f64, r.theta.sin() as f64);
    let reach = (cfg.robot.sensor_range + cfg.pedestrian_radius + cfg.robot.radius) as f32;
    let peds = &env.scenario().pedestrians;
    let mut dist: Vec<(f32, usize)> = Vec::new();
    for (n, &i) in env.present_pedestrians().iter().enumerate() {
        let Some(s) = peds.get(env.frame(), i) else { continue };
        let (dx, dy) = (s[0] - r.px, s[1] - r.py);
        let d = (dx * dx + dy * dy).sqrt();
        let in_fov = d > 0.0 && ((hx * dx as f64 + hy * dy as f64) / d as f64).clamp(-1.0, 1.0).acos() <= half_fov;
        if in_fov && d <= reach {
            dist.push((d, n));
        }
    }
    dist.sort_by(|a, b| a.0.total_cmp(&b.0));
    dist.truncate(env.observation().visible);
    let mut flags = vec![false; env.present_pedestrians().len()];
    for (_, n) in dist {
        flags[n] = true;
    }
    flags
}

pub(super) fn snapshot(env: &CrowdEnv, intrusions: usize, ellipses: bool) -> Snapshot {
    let frame = env.frame();
    let sc = env.scenario();
    let r = env.robot();
    let visible = visible_flags(env);
    let trail = |arr: &crowdnav_env::scenario::AgentArrays, i: usize| -> Vec<[f32; 2]> {
        (frame.saturating_sub(TRAIL_FRAMES)..=frame).filter_map(|f| arr.get(f, i)).map(|s| [s[0], s[1]]).collect()
    };
    let peds = env
        .present_pedestrians()
        .iter()
        .zip(&visible)
        .map(|(&i, &visible)| {
            let s = sc.pedestrians.get(frame, i).expect("present pedestrians have a state");
            let forecast = match env.forecasts().iter().find(|f| f.pedestrian == i) {
                Some(f) if visible => (0..f.mean.len())
                    .filter(|&k| f.available[k])
                    .map(|k| {
                        let c = &f.cov[k];
                        ForecastStep {
                            mean: [f.mean[k].x, f.mean[k].y],
                            ellipse: ellipses.then(|| Ellipse::of_cov([[c[(0, 0)], c[(0, 1)]], [c[(1, 0)], c[(1, 1)]]])),
                        }
                    })
                    .collect(),
                _ => Vec::new(),
            };
            PedSnap { pos: [s[0], s[1]], visible, trail: trail(&sc.pedestrians, i), forecast }
        })
        .collect();
    let vehicles =
        (0..sc.vehicles.len()).filter_map(|j| sc.vehicles.get(frame, j).map(|s| VehicleSnap { pos: [s[0], s[1]], trail: trail(&sc.vehicles, j) })).collect();
    Snapshot {
        step: env.steps(),
        robot: Pose { x: r.px, y: r.py, theta: r.theta, speed: r.speed() },
        info: env.last_transition().map(|t| t.info.name()),
        intrusions,
        peds,
        vehicles,
        planned: Vec::new(),
    }
}
