//! Every constant of the simulator, with the authors' value as default (spec `environment.md` §5),
//! and every fix of an authors' quirk (§14) as a named option that is off by default.

use serde::{Deserialize, Serialize};

use crate::scenario::SplitConfig;

/// Where the pedestrians' future comes from (`sim.predict_method`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum PredictionMode {
    /// No prediction: 2 features per pedestrian (`PedSim-v0`).
    #[default]
    None,
    /// Ground-truth future from the data: 14 features (`PedSimPred-v0`, `truth`).
    Truth,
    /// A trained predictor (PCG or UAW-PCG): 14 or 42 features (`PedSimPred-v0`, `inferred`).
    Inferred,
}

impl PredictionMode {
    pub fn name(self) -> &'static str {
        match self {
            PredictionMode::None => "none",
            PredictionMode::Truth => "truth",
            PredictionMode::Inferred => "inferred",
        }
    }
}

/// The personal-space ("danger") penalty form, paper Eq. (4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum DangerPenalty {
    /// As the authors' env files do: speed-dependent without prediction (`ped_sim_no_pred.py` at
    /// HEAD, used by No_pred_SD and the human-driver replay), speed-independent with prediction.
    #[default]
    Auto,
    /// `r_c·(PS − d)/PS` scaled as the code does: `(d − 1)·40·0.5`.
    SpeedIndependent,
    /// `(1 + v/v_max)` times the speed-independent form.
    SpeedDependent,
}

/// The AV (the authors' `robot` section, unicycle kinematics).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RobotConfig {
    /// Disc radius, m.
    pub radius: f64,
    /// Maximum speed, m/s (15 km/h; the authors' comment says 20 km/h).
    pub v_pref: f64,
    /// Maximum heading change per step, rad (a per-step change, not a rate).
    pub max_heading_change: f64,
    /// Below this heading change the unicycle moves straight.
    pub straight_epsilon: f64,
    /// Visibility range, surface to surface, m.
    pub sensor_range: f64,
    /// Field of view, rad (2π: every direction is visible).
    pub fov: f64,
    /// Distance to the goal point that counts as arrival, m (hard-coded in the authors' code).
    pub goal_radius: f64,
}

impl Default for RobotConfig {
    fn default() -> Self {
        RobotConfig {
            radius: 1.0,
            v_pref: 15.0 / 3.6,
            max_heading_change: 0.1,
            straight_epsilon: 1e-4,
            sensor_range: 15.0,
            fov: 2.0 * std::f64::consts::PI,
            goal_radius: 2.0,
        }
    }
}

/// Reward constants (`reward` section plus the hard-coded action penalties).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardConfig {
    pub success_reward: f64,
    pub collision_penalty: f64,
    pub vehicle_collision_penalty: f64,
    /// Personal-space margin, surface to surface, m.
    pub discomfort_dist: f64,
    /// Slope of the danger penalty (times the time step: 20 per metre).
    pub discomfort_penalty_factor: f64,
    pub danger_penalty: DangerPenalty,
    /// `r_spin = −spin_penalty·r²` for the heading change r of the step.
    pub spin_penalty: f64,
    /// `r_back = −backward_penalty·|v|` when driving backwards.
    pub backward_penalty: f64,
    /// Collision-probability threshold δ of the uncertainty-aware prediction reward (paper Eq. 6).
    pub collision_probability_threshold: f64,
    /// Ours, not the paper's: a factor on the prediction reward `r_pred` (1 = the paper's Eq. 5–6;
    /// 0 = the predictions reach the policy's input only), to separate what the predicted inputs
    /// and the prediction reward each do.
    pub prediction_reward_scale: f64,
    /// Ours, not the paper's: r_pred is off for transitions collected by policy versions below
    /// this, then rises linearly to `prediction_reward_scale` over `prediction_reward_ramp`
    /// versions: to tell whether r_pred harms only while a seed's mode (waiting for pedestrians
    /// or rushing them) forms, in its first ~200 updates (docs/results.md: it harms later too). 0
    /// (default): the paper's reward throughout. Applied by the actors, which know the version;
    /// an env on its own (eval, Python) pays the full factor.
    pub prediction_reward_warmup: u64,
    /// Policy versions over which r_pred's factor rises from 0 to `prediction_reward_scale` after
    /// the warm-up (ours; 0: at once).
    pub prediction_reward_ramp: u64,
}

impl RewardConfig {
    /// The factor on r_pred for transitions collected by policy version `version`: the warm-up
    /// and ramp schedule of `prediction_reward_warmup` and `prediction_reward_ramp`.
    pub fn prediction_reward_scale_at(&self, version: u64) -> f64 {
        let Some(past) = version.checked_sub(self.prediction_reward_warmup) else {
            return 0.0;
        };
        let risen = if self.prediction_reward_ramp == 0 { 1.0 } else { (past as f64 / self.prediction_reward_ramp as f64).min(1.0) };
        self.prediction_reward_scale * risen
    }
}

impl Default for RewardConfig {
    fn default() -> Self {
        RewardConfig {
            success_reward: 10.0,
            collision_penalty: -20.0,
            vehicle_collision_penalty: -20.0,
            discomfort_dist: 1.0,
            discomfort_penalty_factor: 40.0,
            danger_penalty: DangerPenalty::Auto,
            spin_penalty: 200.0,
            backward_penalty: 2.0,
            collision_probability_threshold: 0.1,
            prediction_reward_scale: 1.0,
            prediction_reward_warmup: 0,
            prediction_reward_ramp: 0,
        }
    }
}

/// Fixes of the authors' quirks (spec §14). All off by default: the faithful behaviour.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Fixes {
    /// Update the progress potential on danger steps too, so progress is paid when it is made
    /// (§14.2 item 12; paper Eq. 3 pays nothing during danger steps).
    pub progress_on_danger_steps: bool,
    /// Wrap the human driver's heading change to (−π, π] before the spin penalty (§14.2 item 15).
    pub wrap_human_heading_change: bool,
    /// 'truth' prediction: a pedestrian leaving at t+1 keeps its current position instead of (0, 0)
    /// (§14.2 item 18).
    pub truth_hold_current_position: bool,
    /// Training: the terminal step's prediction reward comes from the terminal observation, not
    /// from the next episode's first one (§14.2 item 13).
    pub terminal_prediction_reward_from_terminal_state: bool,
    /// Unicycle update in float64 instead of the authors' float32 (§12).
    pub float64_kinematics: bool,
    /// Report heading in (−π, π] after RL steps too, instead of [0, 2π) (§14.2 item 16).
    pub wrap_rl_heading: bool,
    /// At reset, an ego standing still (data speed under 0.1 m/s) faces the way it leaves: towards
    /// its first logged position 1 m or more from the start. The authors' heading is the
    /// direction of the velocity (§6), for a car at rest the jitter of its position: test scenes
    /// 304 and 307 start 141° and 178° away from the goal.
    pub at_rest_heading_from_path: bool,
}

/// The whole simulator configuration (TOML section `[env]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvConfig {
    /// Step length, s. It must equal the dataset's frame period (2 Hz).
    pub time_step: f64,
    /// Frames beyond the last data frame before a timeout (`sim.extended_time_out`).
    pub extended_time_out: usize,
    pub pedestrian_radius: f64,
    pub vehicle_radius: f64,
    /// Value of every element of an invisible or absent pedestrian row (2·sensor_range).
    pub padding_value: f64,
    pub prediction: PredictionMode,
    /// Use the predictor's covariances (UAW-PCG): 42 features and the collision-probability reward.
    pub uncertainty_aware: bool,
    /// Sort pedestrian rows by distance (`sort_humans`).
    pub sort_pedestrians: bool,
    /// Other vehicles cause collisions and are observed (`consider_veh`; off in every published model).
    pub consider_vehicles: bool,
    /// Replay the logged ego vehicle instead of applying actions (`robot.human_driver`).
    pub human_driver: bool,
    /// Ours (0 = the authors'): the probability that a training episode ([`crate::VecEnv`]) starts
    /// with the AV turned to a heading drawn uniformly from [−π, π), its speed kept along it.
    /// The reset heading is the data's velocity direction, noise for an ego at rest: two test
    /// scenes (304, 307) start facing away from the goal, no training scene does. Evaluation
    /// ([`crate::CrowdEnv::reset`]) never turns the AV.
    pub random_start_heading: f64,
    pub robot: RobotConfig,
    pub reward: RewardConfig,
    pub splits: SplitConfig,
    pub fixes: Fixes,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            time_step: 0.5,
            extended_time_out: 30,
            pedestrian_radius: 0.3,
            vehicle_radius: 0.7,
            padding_value: 30.0,
            prediction: PredictionMode::None,
            uncertainty_aware: false,
            sort_pedestrians: true,
            consider_vehicles: false,
            human_driver: false,
            random_start_heading: 0.0,
            robot: RobotConfig::default(),
            reward: RewardConfig::default(),
            splits: SplitConfig::default(),
            fixes: Fixes::default(),
        }
    }
}

/// Frames an episode is assumed to last at most, for the bounds a learner checks actors' data
/// against: 7× the longest HBS scenario (110 frames) plus its `extended_time_out`.
pub const MAX_EPISODE_FRAMES: usize = 1000;

/// A configuration value that cannot work: which field, what it is, what is allowed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("config field `{field}`: {message}")]
pub struct ConfigError {
    pub field: String,
    pub message: String,
}

impl EnvConfig {
    /// Features per pedestrian row of the observation: 2, 14 or 42 (spec §10).
    pub fn features_per_pedestrian(&self) -> usize {
        crate::ObsLayout::of(self).width()
    }

    /// The danger-penalty form actually used (resolves `auto` as the authors' env files do).
    pub fn speed_dependent_danger(&self) -> bool {
        match self.reward.danger_penalty {
            DangerPenalty::SpeedDependent => true,
            DangerPenalty::SpeedIndependent => false,
            DangerPenalty::Auto => self.prediction == PredictionMode::None,
        }
    }

    /// The largest |reward| one step of an RL-driven episode (at most [`MAX_EPISODE_FRAMES`]
    /// long) can produce: the larger of the terminal, danger and progress terms, plus the spin,
    /// backward and prediction penalties. What a learner admits from actors (a value beyond it
    /// did not come from this env).
    pub fn reward_bound(&self) -> f64 {
        let rw = &self.reward;
        let stride = self.robot.v_pref * self.time_step;
        let terminal = rw.success_reward.abs().max(rw.collision_penalty.abs()).max(rw.vehicle_collision_penalty.abs());
        // dmin lies in [0, discomfort_dist) on a danger step; the speed factor is at most 2.
        let danger = rw.discomfort_dist * rw.discomfort_penalty_factor.abs() * self.time_step * 2.0;
        // Faithfully the potential stands still on danger steps, so the progress paid after them
        // covers every step since it last moved.
        let progress = if self.fixes.progress_on_danger_steps { stride } else { stride * MAX_EPISODE_FRAMES as f64 };
        let spin = rw.spin_penalty.abs() * self.robot.max_heading_change.powi(2);
        let backward = rw.backward_penalty.abs() * self.robot.v_pref;
        // 2·collision_penalty / 2^(k+2) with k ≥ 0.
        let prediction = rw.collision_penalty.abs() / 2.0 * rw.prediction_reward_scale;
        terminal.max(danger).max(progress) + spin + backward + prediction
    }

    /// Checks every value the simulator cannot run with, naming the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |field: &str, message: String| Err(ConfigError { field: field.into(), message });
        if self.time_step != 0.5 {
            return bad("env.time_step", format!("{} s, but the HBS data are recorded at 2 Hz: only 0.5 is allowed", self.time_step));
        }
        let positive = [
            ("env.pedestrian_radius", self.pedestrian_radius),
            ("env.vehicle_radius", self.vehicle_radius),
            ("env.robot.radius", self.robot.radius),
            ("env.robot.v_pref", self.robot.v_pref),
            ("env.robot.max_heading_change", self.robot.max_heading_change),
            ("env.robot.sensor_range", self.robot.sensor_range),
            ("env.robot.fov", self.robot.fov),
            ("env.robot.goal_radius", self.robot.goal_radius),
            ("env.reward.discomfort_dist", self.reward.discomfort_dist),
        ];
        for (field, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return bad(field, format!("{v}, but it must be a positive number"));
            }
        }
        let finite = [
            ("env.robot.straight_epsilon", self.robot.straight_epsilon),
            ("env.padding_value", self.padding_value),
            ("env.reward.success_reward", self.reward.success_reward),
            ("env.reward.collision_penalty", self.reward.collision_penalty),
            ("env.reward.vehicle_collision_penalty", self.reward.vehicle_collision_penalty),
            ("env.reward.discomfort_penalty_factor", self.reward.discomfort_penalty_factor),
            ("env.reward.spin_penalty", self.reward.spin_penalty),
            ("env.reward.backward_penalty", self.reward.backward_penalty),
        ];
        for (field, v) in finite {
            if !v.is_finite() {
                return bad(field, format!("{v}, but it must be a finite number"));
            }
        }
        let k = self.reward.prediction_reward_scale;
        if !(k.is_finite() && k >= 0.0) {
            return bad("env.reward.prediction_reward_scale", format!("{k}, but it must be a finite number ≥ 0"));
        }
        let p = self.random_start_heading;
        if !(0.0..=1.0).contains(&p) {
            return bad("env.random_start_heading", format!("{p}, but it is a probability: it must lie in [0, 1]"));
        }
        let p = self.reward.collision_probability_threshold;
        if !(p > 0.0 && p < 1.0) {
            return bad("env.reward.collision_probability_threshold", format!("{p}, but it must lie in (0, 1)"));
        }
        if self.robot.fov > 2.0 * std::f64::consts::PI + 1e-9 {
            return bad("env.robot.fov", format!("{} rad, but it can be at most 2π", self.robot.fov));
        }
        if self.uncertainty_aware && self.prediction != PredictionMode::Inferred {
            return bad(
                "env.uncertainty_aware",
                format!("true needs `prediction = \"inferred\"` (a predictor with covariances), but prediction is `{}`", self.prediction.name()),
            );
        }
        if self.human_driver && self.prediction != PredictionMode::None {
            return bad("env.human_driver", "the human-driver replay runs only with `prediction = \"none\"` (PedSim-v0)".into());
        }
        if self.splits.max_pedestrians == 0 {
            return bad("env.splits.max_pedestrians", "0, but it must be at least 1".into());
        }
        if self.splits.extension_frames < self.extended_time_out + crate::HORIZON + 1 {
            return bad(
                "env.splits.extension_frames",
                format!(
                    "{}, but the episode reaches extended_time_out + horizon + 1 = {} frames past the data",
                    self.splits.extension_frames,
                    self.extended_time_out + crate::HORIZON + 1
                ),
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_authors_values_and_valid() {
        let c = EnvConfig::default();
        c.validate().unwrap();
        assert!((c.robot.v_pref - 4.166_666_7).abs() < 1e-6);
        assert_eq!(c.features_per_pedestrian(), 2);
        assert!(c.speed_dependent_danger());
        let mut u = c.clone();
        u.prediction = PredictionMode::Inferred;
        u.uncertainty_aware = true;
        assert_eq!(u.features_per_pedestrian(), 42);
        assert!(!u.speed_dependent_danger());
        u.uncertainty_aware = false;
        assert_eq!(u.features_per_pedestrian(), 14);
    }

    #[test]
    fn toml_errors_name_the_field_and_the_allowed_values() {
        let e = toml::from_str::<EnvConfig>("prediction = \"oracle\"").unwrap_err().to_string();
        assert!(e.contains("prediction") && e.contains("none") && e.contains("truth") && e.contains("inferred"), "{e}");
        let e = toml::from_str::<EnvConfig>("[robot]\nspeed = 3").unwrap_err().to_string();
        assert!(e.contains("speed") && e.contains("v_pref"), "{e}");
        let c: EnvConfig = toml::from_str("[reward]\ndanger_penalty = \"speed-independent\"").unwrap();
        assert!(!c.speed_dependent_danger());
    }

    #[test]
    fn validation_names_the_field() {
        let c = EnvConfig { time_step: 0.1, ..Default::default() };
        assert_eq!(c.validate().unwrap_err().field, "env.time_step");
        let mut c = EnvConfig::default();
        c.robot.v_pref = -1.0;
        assert_eq!(c.validate().unwrap_err().field, "env.robot.v_pref");
        let c = EnvConfig { prediction: PredictionMode::Truth, uncertainty_aware: true, ..Default::default() };
        assert_eq!(c.validate().unwrap_err().field, "env.uncertainty_aware");
        let mut c = EnvConfig::default();
        c.reward.collision_probability_threshold = 1.5;
        assert!(c.validate().unwrap_err().to_string().contains("(0, 1)"));
        let mut c = EnvConfig::default();
        c.reward.prediction_reward_scale = -1.0;
        assert_eq!(c.validate().unwrap_err().field, "env.reward.prediction_reward_scale");
        let c = EnvConfig { random_start_heading: 1.5, ..Default::default() };
        assert_eq!(c.validate().unwrap_err().field, "env.random_start_heading");
    }

    #[test]
    fn the_prediction_reward_warms_up_then_ramps_to_its_scale() {
        let paper = RewardConfig::default();
        assert_eq!([0, 1, 10_000].map(|v| paper.prediction_reward_scale_at(v)), [1.0; 3]);
        let c: EnvConfig = toml::from_str("[reward]\nprediction_reward_scale = 0.5\nprediction_reward_warmup = 200\nprediction_reward_ramp = 100").unwrap();
        let at = |v| c.reward.prediction_reward_scale_at(v);
        assert_eq!([at(0), at(199), at(200), at(250), at(300), at(5_000)], [0.0, 0.0, 0.0, 0.25, 0.5, 0.5]);
        let at_once = RewardConfig { prediction_reward_warmup: 200, ..RewardConfig::default() };
        assert_eq!([at_once.prediction_reward_scale_at(199), at_once.prediction_reward_scale_at(200)], [0.0, 1.0]);
    }
}
