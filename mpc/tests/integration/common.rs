//! Hand-made worlds for the MPC tests: tracks written as an HBS CSV and run through the env's real
//! loader (as the env's own testkit does), and a constant-velocity predictor with chosen Σ.

use std::sync::Arc;

use crowdnav_env::{CrowdEnv, EnvConfig, HORIZON, PedestrianForecast, PredictionMode, PredictionRequest, Scenario, TrajectoryPredictor};
use crowdnav_mpc::{MpcConfig, MpcPlanner, MpcVariant};
use nalgebra::{Matrix2, Vector2};

pub use crowdnav_env::testkit::Track;

/// The AV starts at frame 5 at (0, 0) heading +x at 2 m/s; its goal (the ego's last position) is (40, 0).
pub const START_FRAME: u32 = 5;
pub const LAST_FRAME: u32 = 45;

fn ego() -> Track {
    Track { label: "car", id: 1116, rows: (0..=LAST_FRAME).map(|f| (f, -5.0 + f as f32, 0.0, 2.0, 0.0)).collect() }
}

/// A pedestrian at (x, y) at the AV's start, walking at (vx, vy) throughout.
pub fn walker(id: u32, x: f32, y: f32, vx: f32, vy: f32) -> Track {
    let rows = (0..=LAST_FRAME)
        .map(|f| {
            let t = 0.5 * (f as f32 - START_FRAME as f32);
            (f, x + vx * t, y + vy * t, vx, vy)
        })
        .collect();
    Track { label: "ped", id, rows }
}

/// A pedestrian standing at (x, y) until `t_go` s after the start, then walking at (vx, vy).
pub fn stand_then_walk(id: u32, x: f32, y: f32, t_go: f32, vx: f32, vy: f32) -> Track {
    let rows = (0..=LAST_FRAME)
        .map(|f| {
            let t = 0.5 * (f as f32 - START_FRAME as f32);
            if t < t_go { (f, x, y, 0.0, 0.0) } else { (f, x + vx * (t - t_go), y + vy * (t - t_go), vx, vy) }
        })
        .collect();
    Track { label: "ped", id, rows }
}

pub fn scenarios(peds: Vec<Track>) -> Arc<Vec<Arc<Scenario>>> {
    let mut tracks = vec![ego()];
    tracks.extend(peds);
    crowdnav_env::testkit::scenarios(&tracks)
}

/// Constant velocity from the current data row, Σ_k = (scale·(0.2 + 0.15k))²·I for k = 1…6.
pub struct ConstantVelocity {
    pub sigma_scale: f32,
}

impl TrajectoryPredictor for ConstantVelocity {
    fn name(&self) -> &str {
        "constant-velocity"
    }
    fn uncertainty_aware(&self) -> bool {
        true
    }
    fn predict(&self, requests: &[PredictionRequest<'_>], out: &mut [Vec<PedestrianForecast>]) {
        for (req, out) in requests.iter().zip(out.iter_mut()) {
            out.clear();
            for &i in req.pedestrians {
                let s = req.scenario.pedestrians.get(req.frame, i).expect("present");
                let mut f =
                    PedestrianForecast { pedestrian: i, mean: [Vector2::zeros(); HORIZON], cov: [Matrix2::identity(); HORIZON], available: [true; HORIZON] };
                for k in 0..HORIZON {
                    let t = 0.5 * (k + 1) as f32;
                    f.mean[k] = Vector2::new(s[0] + s[2] * t, s[1] + s[3] * t);
                    let sigma = self.sigma_scale * (0.2 + 0.15 * (k + 1) as f32);
                    f.cov[k] = Matrix2::identity() * (sigma * sigma);
                }
                out.push(f);
            }
        }
    }
}

pub fn env(peds: Vec<Track>, sigma_scale: f32) -> CrowdEnv {
    let cfg = EnvConfig { prediction: PredictionMode::Inferred, uncertainty_aware: true, ..EnvConfig::default() };
    CrowdEnv::new(cfg, scenarios(peds), Some(Arc::new(ConstantVelocity { sigma_scale }))).expect("env builds")
}

/// What a closed-loop run showed.
#[derive(Debug, Clone)]
pub struct Run {
    pub outcome: &'static str,
    pub steps: usize,
    /// Smallest surface-to-surface distance to any present pedestrian after any step, m.
    pub min_clearance: f32,
    /// Steps with a commanded speed below 0.05 m/s.
    pub stopped: usize,
    pub infeasible_steps: usize,
    pub infeasible_flags: usize,
}

pub fn drive(variant: MpcVariant, cfg: MpcConfig, mut env: CrowdEnv) -> Run {
    use crowdnav_env::Planner;
    let mut planner = MpcPlanner::new(variant, cfg);
    let handle = planner.handle();
    env.reset(0);
    planner.reset(&env);
    let surface = (env.config().pedestrian_radius + env.config().robot.radius) as f32;
    let (mut min_clearance, mut stopped, mut steps) = (f32::INFINITY, 0, 0);
    loop {
        let a = planner.act(&env);
        if (a[0] * env.config().robot.v_pref as f32) < 0.05 {
            stopped += 1;
        }
        let t = env.step(a);
        steps += 1;
        let (px, py) = (env.robot().px, env.robot().py);
        for &i in env.present_pedestrians() {
            let s = env.scenario().pedestrians.get(env.frame(), i).unwrap();
            min_clearance = min_clearance.min(((s[0] - px).powi(2) + (s[1] - py).powi(2)).sqrt() - surface);
        }
        if t.done {
            let ep = handle.episodes().pop().unwrap();
            return Run {
                outcome: t.info.name(),
                steps,
                min_clearance,
                stopped,
                infeasible_steps: ep.infeasible_steps,
                infeasible_flags: ep.steps.iter().filter(|s| s.infeasible).count(),
            };
        }
    }
}

/// Spec §9 scenario 7: nine pedestrians crossing at x = 12, +y at 1 m/s.
pub fn stream() -> Vec<Track> {
    (0..9).map(|i| walker(10 + i, 12.0, -1.0 - 1.25 * i as f32, 0.0, 1.0)).collect()
}

/// Spec §9 scenario 8: three standing at x = 8 that walk off +y at 1.5 m/s after 6 s.
pub fn wall() -> Vec<Track> {
    [-2.5, 0.0, 2.5].iter().enumerate().map(|(i, &y)| stand_then_walk(20 + i as u32, 8.0, y, 6.0, 0.0, 1.5)).collect()
}

/// Spec §9 scenario 9: one pedestrian from (12, −4), +y at 1.2 m/s.
pub fn single() -> Vec<Track> {
    vec![walker(30, 12.0, -4.0, 0.0, 1.2)]
}
