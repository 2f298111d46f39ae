//! The TOML configuration file shared by the subcommands, and the dataset loading every command
//! starts with.

use std::path::{Path, PathBuf};

use anyhow::Context;
use crowdnav_env::{EnvConfig, ScenarioSet, data_dir};
use serde::{Deserialize, Serialize};

/// A crowdnav config file. Every section is optional; missing fields take the paper's defaults.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// What a training run is (name, seed, budget, network, actors, predictor).
    pub run: crate::train::RunSettings,
    pub env: EnvConfig,
    /// The MPC planners' weights and solver settings.
    pub mpc: crowdnav_mpc::MpcConfig,
    pub ppo: crowdnav_learner::PpoConfig,
    pub actor: crowdnav_actor::ActorSettings,
    pub learner: crowdnav_learner::LearnerSettings,
    pub zenoh: crowdnav_transport::ZenohConfig,
}

impl Config {
    /// Reads `path` (or the defaults when None), rejecting unknown fields and invalid values with
    /// the field's name.
    pub fn load(path: Option<&Path>) -> anyhow::Result<Config> {
        let Some(path) = path else { return Ok(Config::default()) };
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read config {}", path.display()))?;
        Config::parse(&text, &path.display().to_string())
    }

    /// Parses and checks config text; `origin` (a file name) prefixes every error.
    pub fn parse(text: &str, origin: &str) -> anyhow::Result<Config> {
        let cfg: Config = toml::from_str(text).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        cfg.env.validate().with_context(|| origin.to_string())?;
        cfg.ppo.validate().with_context(|| origin.to_string())?;
        cfg.zenoh.validate().with_context(|| origin.to_string())?;
        cfg.learner.validate().with_context(|| origin.to_string())?;
        cfg.actor.validate().with_context(|| origin.to_string())?;
        anyhow::ensure!(
            cfg.learner.max_chunk_bytes < cfg.zenoh.max_message_bytes,
            "{origin}: config field `zenoh.max_message_bytes` ({}) must exceed `learner.max_chunk_bytes` ({}), or zenoh would refuse chunks the learner admits",
            cfg.zenoh.max_message_bytes,
            cfg.learner.max_chunk_bytes
        );
        Ok(cfg)
    }
}

/// The located `hbs.csv`.
pub fn dataset_path(data: Option<&Path>) -> anyhow::Result<PathBuf> {
    let dir = data_dir::locate(data).map_err(anyhow::Error::msg)?;
    Ok(dir.join(data_dir::HBS_FILE))
}

/// Loads the dataset and extracts the scenarios.
pub fn load_scenarios(data: Option<&Path>, env: &EnvConfig) -> anyhow::Result<ScenarioSet> {
    let path = dataset_path(data)?;
    let t0 = std::time::Instant::now();
    let set = crowdnav_env::load_scenarios(&path, env)?;
    if std::env::var_os(crowdnav_env::dataset::OTHER_DATA_ENV).is_some_and(|v| v == "1") {
        let n = set.scenarios.len();
        tracing::warn!(
            "{}=1: {} loaded without its checksum: {n} scenarios (the published recording gives 301)",
            crowdnav_env::dataset::OTHER_DATA_ENV,
            path.display()
        );
    }
    tracing::debug!("loaded {} scenarios from {} in {:.0} ms", set.scenarios.len(), path.display(), t0.elapsed().as_secs_f64() * 1e3);
    Ok(set)
}
