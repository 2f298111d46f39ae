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

/// One `--set KEY=VALUE`: a config field by its dotted path (`env.fixes.at_rest_heading_from_path`)
/// and a TOML value (`true`, `0.2`, `"ego"`; a bare word that is no TOML value is read as a string).
#[derive(Debug, Clone, PartialEq)]
pub struct Setting {
    path: Vec<String>,
    value: toml::Value,
}

impl std::str::FromStr for Setting {
    type Err = String;

    fn from_str(s: &str) -> Result<Setting, String> {
        let (key, raw) = s.split_once('=').ok_or_else(|| format!("{s:?}: expected KEY=VALUE, e.g. env.fixes.at_rest_heading_from_path=true"))?;
        let path: Vec<String> = key.trim().split('.').map(str::to_string).collect();
        if path.iter().any(|p| p.is_empty()) {
            return Err(format!("{key:?}: expected a dotted field path, e.g. env.random_start_heading"));
        }
        let raw = raw.trim();
        let value = match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
            Ok(mut t) => t.remove("v").expect("the table parsed has the key v"),
            Err(_) => toml::Value::String(raw.to_string()),
        };
        Ok(Setting { path, value })
    }
}

/// Sets each field of `settings` in `table` in order, creating the tables on its path.
fn apply_settings(table: &mut toml::Table, settings: &[Setting]) -> anyhow::Result<()> {
    for s in settings {
        let (last, parents) = s.path.split_last().expect("a parsed path is never empty");
        let mut t = &mut *table;
        for (i, key) in parents.iter().enumerate() {
            let entry = t.entry(key.clone()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
            t = entry.as_table_mut().ok_or_else(|| anyhow::anyhow!("--set {}: `{}` is a value, not a table", s.path.join("."), s.path[..=i].join(".")))?;
        }
        t.insert(last.clone(), s.value.clone());
    }
    Ok(())
}

impl Config {
    /// This config with `settings` applied, checked as a file is (unknown fields and invalid
    /// values are refused with the field's name).
    pub fn with_settings(self, settings: &[Setting]) -> anyhow::Result<Config> {
        if settings.is_empty() {
            return Ok(self);
        }
        let mut table = toml::Table::try_from(&self).context("the config as a TOML table")?;
        apply_settings(&mut table, settings)?;
        Config::parse(&toml::to_string(&table)?, "--set")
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

#[cfg(test)]
mod tests {
    use super::*;

    fn set(s: &str) -> Setting {
        s.parse().unwrap_or_else(|e| panic!("{s}: {e}"))
    }

    #[test]
    fn settings_set_nested_fields_and_keep_the_rest() {
        let base = Config::parse("[env]\nrandom_start_heading = 0.2\n[run]\nseed = 7\n", "t").unwrap();
        let cfg = base
            .with_settings(&[set("env.fixes.at_rest_heading_from_path=true"), set("run.robot_input = ego"), set("ppo.mean_preactivation_l2=0.03")])
            .unwrap();
        assert!(cfg.env.fixes.at_rest_heading_from_path);
        assert_eq!(cfg.run.robot_input, crowdnav_policy::InputFrame::Ego);
        assert_eq!(cfg.ppo.mean_preactivation_l2, 0.03);
        assert_eq!((cfg.env.random_start_heading, cfg.run.seed), (0.2, 7));
        // A later setting of the same field wins.
        let cfg = cfg.with_settings(&[set("run.seed=1"), set("run.seed=2")]).unwrap();
        assert_eq!(cfg.run.seed, 2);
    }

    #[test]
    fn bad_settings_are_refused_with_the_field() {
        for bad in ["env.fixes", "=1", "env..fixes=1"] {
            assert!(bad.parse::<Setting>().is_err(), "{bad}");
        }
        let err = |s: &str| format!("{:#}", Config::default().with_settings(&[set(s)]).unwrap_err());
        assert!(err("env.no_such_field=1").contains("no_such_field"), "{}", err("env.no_such_field=1"));
        let e = err("env.random_start_heading=1.5");
        assert!(e.contains("random_start_heading"), "{e}");
        let e = err("env.random_start_heading.x=1");
        assert!(e.contains("`env.random_start_heading` is a value, not a table"), "{e}");
        let e = err("env.fixes.at_rest_heading_from_path=ture");
        assert!(e.contains("at_rest_heading_from_path"), "{e}");
    }
}
