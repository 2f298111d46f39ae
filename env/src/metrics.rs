//! Episode records and the paper's evaluation metrics, computed as the authors' `evaluate()`
//! does (spec §11): nav time one step short, intrusion distance and speed pooled over all danger
//! steps of all episodes, population standard deviations.

use serde::Serialize;

use crate::sim::{StepInfo, Transition};

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Success,
    Collision,
    VehicleCollision,
    Timeout,
}

impl Outcome {
    pub const ALL: [Outcome; 4] = [Outcome::Success, Outcome::Collision, Outcome::VehicleCollision, Outcome::Timeout];

    pub fn name(self) -> &'static str {
        match self {
            Outcome::Success => "success",
            Outcome::Collision => "collision",
            Outcome::VehicleCollision => "vehicle_collision",
            Outcome::Timeout => "timeout",
        }
    }

    fn from_info(info: StepInfo) -> Option<Outcome> {
        match info {
            StepInfo::ReachGoal => Some(Outcome::Success),
            StepInfo::Collision => Some(Outcome::Collision),
            StepInfo::CollisionVehicle => Some(Outcome::VehicleCollision),
            StepInfo::Timeout => Some(Outcome::Timeout),
            StepInfo::Nothing | StepInfo::Danger { .. } => None,
        }
    }
}

/// One intrusion (danger) step: the smallest surface distance and the AV speed then.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Intrusion {
    pub dmin: f64,
    pub speed: f64,
}

/// The steps whose mean speed an episode's `start_speed_mps` is: the first 5 s at the paper's
/// 0.5 s step. A policy that never learned to slow down for the pedestrians near its start
/// drives these at v_max (docs/results.md, "How the runs fail").
pub const START_STEPS: usize = 10;

/// Everything the metrics need about one finished episode.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeRecord {
    pub scenario: usize,
    pub outcome: Outcome,
    /// `step()` calls until the episode ended.
    pub steps: usize,
    pub path_length_m: f64,
    /// The path length over the first [`START_STEPS`] steps (all of them in a shorter episode).
    pub start_path_m: f64,
    pub intrusions: Vec<Intrusion>,
    pub episode_reward: f64,
    /// Wall time of each decision + env step, s.
    pub step_times_s: Vec<f64>,
}

impl EpisodeRecord {
    /// The authors' navigation time: `(steps − 1)·dt` (their `global_frame` is read before the last
    /// step). With `fix_off_by_one` it is `steps·dt`.
    pub fn nav_time_s(&self, dt: f64, fix_off_by_one: bool) -> f64 {
        if fix_off_by_one { self.steps as f64 * dt } else { (self.steps as f64 - 1.0) * dt }
    }

    /// The mean speed over the first [`START_STEPS`] steps (fewer in a shorter episode), m/s.
    pub fn start_speed_mps(&self, dt: f64) -> f64 {
        self.start_path_m / (self.steps.min(START_STEPS) as f64 * dt)
    }

    pub fn intrusion_ratio_pct(&self) -> f64 {
        100.0 * self.intrusions.len() as f64 / self.steps as f64
    }

    /// The episode's closest intrusion and the speed then (None without intrusion).
    pub fn min_intrusion(&self) -> Option<Intrusion> {
        self.intrusions.iter().copied().min_by(|a, b| a.dmin.total_cmp(&b.dmin))
    }
}

/// Accumulates one episode step by step.
#[derive(Debug, Clone)]
pub struct EpisodeTracker {
    scenario: usize,
    last_pos: [f32; 2],
    steps: usize,
    path: f64,
    start_path: f64,
    reward: f64,
    intrusions: Vec<Intrusion>,
    step_times: Vec<f64>,
}

impl EpisodeTracker {
    /// Starts at the AV's reset position (`robot_node[0..2]`).
    pub fn new(scenario: usize, start: [f32; 2]) -> EpisodeTracker {
        EpisodeTracker { scenario, last_pos: start, steps: 0, path: 0.0, start_path: 0.0, reward: 0.0, intrusions: Vec::new(), step_times: Vec::new() }
    }

    /// Records a step that left the AV at `pos`; returns the record when the episode is over.
    pub fn record(&mut self, t: &Transition, pos: [f32; 2], step_time_s: f64) -> Option<EpisodeRecord> {
        self.steps += 1;
        // float32 norm of the float32 positions, summed in float64, as the authors' numpy code.
        let (dx, dy) = (pos[0] - self.last_pos[0], pos[1] - self.last_pos[1]);
        self.path += (dx * dx + dy * dy).sqrt() as f64;
        self.last_pos = pos;
        if self.steps <= START_STEPS {
            self.start_path = self.path;
        }
        self.reward += t.reward;
        self.step_times.push(step_time_s);
        if let StepInfo::Danger { dmin, speed } = t.info {
            self.intrusions.push(Intrusion { dmin: dmin as f64, speed: speed as f64 });
        }
        let outcome = Outcome::from_info(t.info)?;
        Some(EpisodeRecord {
            scenario: self.scenario,
            outcome,
            steps: self.steps,
            path_length_m: self.path,
            start_path_m: self.start_path,
            intrusions: std::mem::take(&mut self.intrusions),
            episode_reward: self.reward,
            step_times_s: std::mem::take(&mut self.step_times),
        })
    }
}

/// Mean and population standard deviation; NaN (JSON `null`) over an empty set, as numpy.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MeanStd {
    pub mean: f64,
    pub std: f64,
}

impl MeanStd {
    pub fn of(values: impl IntoIterator<Item = f64>) -> MeanStd {
        let v: Vec<f64> = values.into_iter().collect();
        if v.is_empty() {
            return MeanStd { mean: f64::NAN, std: f64::NAN };
        }
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let var = v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n;
        MeanStd { mean, std: var.sqrt() }
    }

    /// `mean±std` with two decimals, as the authors' log prints it.
    pub fn paper(&self) -> String {
        format!("{:.2}±{:.2}", self.mean, self.std)
    }
}

/// Options of the metric computation (both off: the authors' definitions).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MetricOptions {
    /// Nav time = `steps·dt` instead of `(steps − 1)·dt` (spec §14.2 item 10).
    pub nav_time_full_steps: bool,
    /// Intrusion distance and speed as the mean of per-episode minima, the paper's wording
    /// (§14.3 item 28), instead of pooled over all danger steps.
    pub per_episode_intrusion: bool,
}

/// The evaluation summary: one row of the paper's Table III.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    pub planner: String,
    pub split: String,
    pub episodes: usize,
    pub success_rate: f64,
    pub collision_rate: f64,
    pub vehicle_collision_rate: f64,
    pub timeout_rate: f64,
    pub nav_time_s: MeanStd,
    pub path_length_m: MeanStd,
    pub intrusion_ratio_pct: MeanStd,
    pub intrusion_min_dist_m: MeanStd,
    pub intrusion_speed_mps: MeanStd,
    /// Over all episodes: [`EpisodeRecord::start_speed_mps`] (ours; not in the paper).
    pub start_speed_mps: MeanStd,
    pub step_compute_time_s: MeanStd,
    pub collision_cases: Vec<usize>,
    pub timeout_cases: Vec<usize>,
    #[serde(skip)]
    intrusion_count: usize,
}

impl Summary {
    /// How many intrusion values the distance and speed statistics pool.
    pub fn intrusions_pooled_count(&self) -> usize {
        self.intrusion_count
    }

    pub fn new(planner: &str, split: &str, episodes: &[EpisodeRecord], dt: f64, opts: MetricOptions) -> Summary {
        let n = episodes.len();
        let rate = |o: Outcome| episodes.iter().filter(|e| e.outcome == o).count() as f64 / n.max(1) as f64;
        let cases = |o: Outcome| episodes.iter().filter(|e| e.outcome == o).map(|e| e.scenario).collect::<Vec<_>>();
        let success = || episodes.iter().filter(|e| e.outcome == Outcome::Success);
        let intrusions: Vec<Intrusion> = if opts.per_episode_intrusion {
            episodes.iter().filter_map(EpisodeRecord::min_intrusion).collect()
        } else {
            episodes.iter().flat_map(|e| e.intrusions.iter().copied()).collect()
        };
        Summary {
            planner: planner.to_string(),
            split: split.to_string(),
            episodes: n,
            success_rate: rate(Outcome::Success),
            collision_rate: rate(Outcome::Collision),
            vehicle_collision_rate: rate(Outcome::VehicleCollision),
            timeout_rate: rate(Outcome::Timeout),
            nav_time_s: MeanStd::of(success().map(|e| e.nav_time_s(dt, opts.nav_time_full_steps))),
            path_length_m: MeanStd::of(success().map(|e| e.path_length_m)),
            intrusion_ratio_pct: MeanStd::of(episodes.iter().map(EpisodeRecord::intrusion_ratio_pct)),
            intrusion_min_dist_m: MeanStd::of(intrusions.iter().map(|i| i.dmin)),
            intrusion_speed_mps: MeanStd::of(intrusions.iter().map(|i| i.speed)),
            start_speed_mps: MeanStd::of(episodes.iter().map(|e| e.start_speed_mps(dt))),
            step_compute_time_s: MeanStd::of(episodes.iter().flat_map(|e| e.step_times_s.iter().copied())),
            collision_cases: cases(Outcome::Collision),
            timeout_cases: cases(Outcome::Timeout),
            intrusion_count: intrusions.len(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(outcome: Outcome, steps: usize, dmins: &[f64]) -> EpisodeRecord {
        EpisodeRecord {
            scenario: steps,
            outcome,
            steps,
            path_length_m: steps as f64,
            start_path_m: steps.min(START_STEPS) as f64,
            intrusions: dmins.iter().map(|&d| Intrusion { dmin: d, speed: 2.0 * d }).collect(),
            episode_reward: 0.0,
            step_times_s: vec![0.001; steps],
        }
    }

    #[test]
    fn mean_std_is_population_and_nan_when_empty() {
        let m = MeanStd::of([1.0, 2.0, 3.0, 4.0]);
        assert_eq!(m.mean, 2.5);
        assert!((m.std - 1.118_033_988_749_895).abs() < 1e-12);
        assert!(MeanStd::of([]).mean.is_nan());
        assert_eq!(MeanStd { mean: 16.104, std: 5.567 }.paper(), "16.10±5.57");
    }

    #[test]
    fn summary_follows_the_authors_definitions() {
        let eps = [
            episode(Outcome::Success, 10, &[0.5, 0.1]),
            episode(Outcome::Success, 20, &[]),
            episode(Outcome::Collision, 4, &[0.3]),
            episode(Outcome::Timeout, 40, &[]),
        ];
        let s = Summary::new("p", "test", &eps, 0.5, MetricOptions::default());
        assert_eq!((s.success_rate, s.collision_rate, s.timeout_rate), (0.5, 0.25, 0.25));
        // nav time over successes only, one step short
        assert_eq!(s.nav_time_s.mean, (4.5 + 9.5) / 2.0);
        assert_eq!(s.path_length_m.mean, 15.0);
        // 1 m per 0.5 s step over the first 10 steps (4 in the short episode): 2 m/s each
        assert_eq!(s.start_speed_mps.mean, 2.0);
        // intrusion ratio over all episodes
        assert_eq!(s.intrusion_ratio_pct.mean, (20.0 + 0.0 + 25.0 + 0.0) / 4.0);
        // pooled over all danger steps, not per-episode minima
        assert!((s.intrusion_min_dist_m.mean - 0.3).abs() < 1e-12);
        assert_eq!(s.collision_cases, vec![4]);
        assert_eq!(s.timeout_cases, vec![40]);

        let opts = MetricOptions { nav_time_full_steps: true, per_episode_intrusion: true };
        let s = Summary::new("p", "test", &eps, 0.5, opts);
        assert_eq!(s.nav_time_s.mean, (5.0 + 10.0) / 2.0);
        assert!((s.intrusion_min_dist_m.mean - 0.2).abs() < 1e-12);
    }
}
