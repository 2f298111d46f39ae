//! `crowdnav-env`: the HBS shared-space crowd-navigation simulator of Golchoubian et al. (IEEE
//! T-IV 2024), ported from the authors' code (spec `environment.md`): dataset and scenarios,
//! unicycle AV among replayed pedestrians, the paper's reward and metrics, human-driver replay,
//! and a parallel vector of environments. No ML dependency: predictors plug in through
//! [`prediction::TrajectoryPredictor`].

pub mod config;
pub mod data_dir;
pub mod dataset;
pub mod layout;
pub mod metrics;
pub mod planner;
pub mod prediction;
pub mod scenario;
pub mod sim;
#[cfg(any(test, feature = "test-support"))]
pub mod testkit;
pub mod vec_env;

/// Observed history length H (frames), fixed by the dataset windows the predictors are trained on.
pub const HISTORY: usize = 6;
/// Prediction horizon K (frames), fixed by the published predictors.
pub const HORIZON: usize = 6;

pub use config::{ConfigError, EnvConfig, MAX_EPISODE_FRAMES, PredictionMode};
pub use dataset::{DataError, Dataset};
pub use layout::{COVARIANCE_BOUND, OBSERVATION_BOUND, ObsLayout, ROBOT_WIDTH};
pub use metrics::{EpisodeRecord, MeanStd, MetricOptions, Outcome, Summary};
pub use planner::{GoalSeek, HumanDriver, Planner, evaluate, run_episode};
pub use prediction::{PedestrianForecast, PredictionRequest, TrajectoryPredictor, TruthPredictor};
pub use scenario::{Scenario, ScenarioSet, Split, TrainingScenarios};
pub use sim::{Action, CrowdEnv, Observation, StepInfo, Transition};
pub use vec_env::{ScenarioSchedule, VecEnv, VecStep};

use std::sync::Arc;

/// Loads `hbs.csv` and extracts the scenarios: the usual first step of every tool.
pub fn load_scenarios(path: &std::path::Path, cfg: &EnvConfig) -> Result<ScenarioSet, DataError> {
    ScenarioSet::extract(&Dataset::load(path)?, &cfg.splits)
}

/// The scenarios of `split` (or all), shared, in ascending id order: what [`CrowdEnv::new`] takes.
pub fn scenario_list(set: &ScenarioSet, split: Option<Split>) -> Arc<Vec<Arc<Scenario>>> {
    Arc::new(set.scenarios.iter().filter(|s| split.is_none_or(|sp| s.split == sp)).cloned().map(Arc::new).collect())
}

/// The training split as `which` says: the recorded scenarios in ascending id order, then (with
/// mirrors) their mirror images in the same order.
pub fn training_list(set: &ScenarioSet, which: TrainingScenarios) -> Arc<Vec<Arc<Scenario>>> {
    let recorded = || set.split(Split::Train);
    Arc::new(match which {
        TrainingScenarios::Recorded => recorded().cloned().map(Arc::new).collect(),
        TrainingScenarios::RecordedAndMirrored => recorded().cloned().chain(recorded().map(Scenario::mirrored)).map(Arc::new).collect(),
    })
}
