//! `EnvSpec`: what one environment is, resolved once from the Python keyword arguments (split,
//! prediction, predictor, danger penalty, config file or mapping, data directory): the checked
//! [`EnvConfig`], the scenario list and the loaded predictor.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::SystemTime;

use crowdnav_env::data_dir::{DATA_DIR_ENV, HBS_FILE};
use crowdnav_env::{EnvConfig, PredictionMode, Scenario, Split, TrajectoryPredictor};
use crowdnav_predictor::{DropoutMode, PredictorOptions, PredictorSpec, Pretrained};
use pyo3::exceptions::{PyFileNotFoundError, PyOSError};
use pyo3::prelude::*;
use serde::Deserialize;

use crate::errors::{config_error, from_env_config, guard};

/// The split names `split=` accepts, `all` meaning every scenario.
pub const SPLITS: [&str; 4] = ["train", "validation", "test", "all"];

/// A keyword argument by the name the TOML config uses for the same value (the enum's serde
/// name, so the two never disagree); the error names the field and the allowed values.
fn parse_named<T: serde::de::DeserializeOwned>(field: &str, s: &str) -> PyResult<T> {
    serde_json::from_value(serde_json::Value::String(s.to_string())).map_err(|e| config_error(field, e.to_string().replace('`', "'")))
}

/// The serde name of a value (what the TOML config writes).
fn name_of(v: impl serde::Serialize) -> String {
    serde_json::to_value(v).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default()
}

pub fn parse_split(s: &str) -> PyResult<Option<Split>> {
    if s == "all" {
        Ok(None)
    } else {
        parse_named::<Split>("split", s)
            .map(Some)
            .map_err(|_| config_error("split", format!("'{s}' is not one of {}", SPLITS.map(|v| format!("'{v}'")).join(", "))))
    }
}

/// The parts of a crowdnav TOML file the env reads: `[env]`, and the predictor of `[run]`.
/// Other tables (`[actor]`, `[learner]`, …) belong to the training tools and are ignored.
#[derive(Deserialize)]
struct ConfigFile {
    env: Option<EnvConfig>,
    run: Option<RunTable>,
}

#[derive(Deserialize)]
struct RunTable {
    predictor: Option<String>,
    predictor_dropout: Option<String>,
}

/// Parsed scenario sets, by (hbs.csv path, size, mtime, split configuration), and the per-split
/// lists cut from them: `gymnasium.make` builds one env per call, and a vector of N single envs
/// should not parse the 4 MB recording N times.
type SetKey = (PathBuf, u64, Option<SystemTime>, String);
type ListCache = HashMap<(SetKey, Option<Split>), Arc<Vec<Arc<Scenario>>>>;

fn list_cache() -> &'static Mutex<ListCache> {
    static CACHE: OnceLock<Mutex<ListCache>> = OnceLock::new();
    CACHE.get_or_init(|| Mutex::new(HashMap::new()))
}

fn scenarios(csv: &Path, cfg: &EnvConfig, split: Option<Split>) -> PyResult<Arc<Vec<Arc<Scenario>>>> {
    let meta = std::fs::metadata(csv).map_err(|e| PyOSError::new_err(format!("data_dir: {}: {e}", csv.display())))?;
    let key: SetKey = (csv.to_path_buf(), meta.len(), meta.modified().ok(), format!("{:?}", cfg.splits));
    let mut cache = list_cache().lock().unwrap_or_else(|p| p.into_inner());
    if let Some(list) = cache.get(&(key.clone(), split)) {
        return Ok(list.clone());
    }
    let set = crowdnav_env::load_scenarios(csv, cfg).map_err(|e| PyOSError::new_err(format!("data_dir: {}: {e}", csv.display())))?;
    for sp in [Some(Split::Train), Some(Split::Validation), Some(Split::Test), None] {
        cache.insert((key.clone(), sp), crowdnav_env::scenario_list(&set, sp));
    }
    Ok(cache[&(key, split)].clone())
}

/// The data directory: `data_dir=`, else `CROWDNAV_DATA_DIR`, else the user cache (the
/// project's resolver, `crowdnav_env::data_dir`).
fn resolve_data_dir(explicit: Option<&Path>) -> PyResult<PathBuf> {
    if let Some(dir) = explicit {
        return if dir.join(HBS_FILE).is_file() {
            Ok(dir.to_path_buf())
        } else {
            Err(PyFileNotFoundError::new_err(format!("data_dir: {}: no {HBS_FILE} there", dir.display())))
        };
    }
    crowdnav_env::data_dir::locate(None).map_err(|_| {
        let tried: Vec<String> = crowdnav_env::data_dir::candidates(None).iter().map(|(d, s)| format!("{} ({s})", d.display())).collect();
        PyFileNotFoundError::new_err(format!(
            "data_dir: cannot find {HBS_FILE}; looked in: {}. Pass data_dir=DIR, set {DATA_DIR_ENV}, or run `crowdnav data fetch`",
            if tried.is_empty() { "nowhere".to_string() } else { tried.join(", ") }
        ))
    })
}

/// One resolved environment description. Immutable; the envs built from it share its scenarios
/// and its predictor.
#[pyclass(module = "crowdnav_py._core", frozen)]
pub struct EnvSpec {
    pub cfg: EnvConfig,
    pub split: Option<Split>,
    pub scenarios: Arc<Vec<Arc<Scenario>>>,
    pub predictor: Option<Arc<dyn TrajectoryPredictor>>,
    predictor_name: Option<String>,
    predictor_dropout: Option<DropoutMode>,
    data_dir: PathBuf,
}

impl EnvSpec {
    pub fn split_name(&self) -> &'static str {
        self.split.map_or("all", Split::name)
    }

    /// Features per pedestrian row.
    pub fn width(&self) -> usize {
        self.cfg.features_per_pedestrian()
    }

    pub fn vehicles(&self) -> usize {
        if self.cfg.consider_vehicles { self.cfg.splits.max_vehicles } else { 0 }
    }

    /// Position of the scenario with this id in the list.
    pub fn index_of(&self, id: usize) -> Option<usize> {
        self.scenarios.iter().position(|s| s.id == id)
    }
}

#[pymethods]
impl EnvSpec {
    /// Resolves the arguments in this order: defaults, then the config (file `[env]` table, or
    /// a mapping of its contents as JSON), then the keyword arguments.
    #[new]
    #[pyo3(signature = (*, split = "train", prediction = None, predictor = None, predictor_dropout = None, predictor_seed = 0, danger_penalty = None, human_driver = None, config = None, config_json = None, data_dir = None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        split: &str,
        prediction: Option<&str>,
        predictor: Option<&str>,
        predictor_dropout: Option<&str>,
        predictor_seed: u64,
        danger_penalty: Option<&str>,
        human_driver: Option<bool>,
        config: Option<PathBuf>,
        config_json: Option<&str>,
        data_dir: Option<PathBuf>,
    ) -> PyResult<EnvSpec> {
        guard("EnvSpec", || {
            let split = parse_split(split)?;
            let mut cfg = EnvConfig::default();
            let mut file_run = None;
            match (&config, config_json) {
                (Some(_), Some(_)) => return Err(config_error("config", "give a file or a mapping, not both")),
                (Some(path), None) => {
                    let text = std::fs::read_to_string(path).map_err(|e| match e.kind() {
                        std::io::ErrorKind::NotFound => PyFileNotFoundError::new_err(format!("config: {}: no such file", path.display())),
                        _ => PyOSError::new_err(format!("config: {}: {e}", path.display())),
                    })?;
                    let file: ConfigFile =
                        toml::from_str(&text).map_err(|e| config_error("config", format!("{}: {}", path.display(), e.to_string().trim_end())))?;
                    cfg = file.env.ok_or_else(|| config_error("config", format!("{}: no [env] table", path.display())))?;
                    file_run = file.run;
                }
                (None, Some(json)) => {
                    cfg = serde_json::from_str(json).map_err(|e| config_error("config", format!("the mapping (the [env] table's contents): {e}")))?;
                }
                (None, None) => {}
            }
            let mode = prediction.map(|p| parse_named::<PredictionMode>("prediction", p)).transpose()?;
            let (file_predictor, file_dropout) = file_run.map_or((None, None), |r| (r.predictor, r.predictor_dropout));
            let dropout = match (predictor_dropout, file_dropout.as_deref()) {
                (Some(d), _) => parse_named("predictor_dropout", d)?,
                (None, Some(d)) => parse_named("config: [run] predictor_dropout", d)?,
                (None, None) => DropoutMode::On,
            };
            let names = Pretrained::names();
            let chosen = match (mode, predictor) {
                (Some(m), Some(name)) if m != PredictionMode::Inferred => {
                    return Err(config_error("predictor", format!("'{name}' runs only with prediction='inferred', but prediction is '{}'", m.name())));
                }
                (_, Some(name)) => Some(name.to_string()),
                (Some(PredictionMode::Inferred), None) => file_predictor,
                (Some(m), None) => {
                    cfg.prediction = m;
                    None
                }
                (None, None) if cfg.prediction == PredictionMode::Inferred => file_predictor,
                (None, None) => None,
            };
            let mut spec = None;
            match (&chosen, mode.unwrap_or(cfg.prediction)) {
                (Some(name), _) => {
                    let s = PredictorSpec::parse(name).map_err(|e| config_error("predictor", e))?;
                    s.configure(&mut cfg).map_err(|e| config_error("predictor", e))?;
                    spec = Some(s);
                }
                (None, PredictionMode::Inferred) => {
                    return Err(config_error(
                        "predictor",
                        format!("prediction='inferred' needs a trained predictor: give predictor= one of {names}, or a safetensors weights file"),
                    ));
                }
                (None, _) => {}
            }
            if let Some(d) = danger_penalty {
                cfg.reward.danger_penalty = parse_named("danger_penalty", d)?;
            }
            if let Some(h) = human_driver {
                cfg.human_driver = h;
            }
            cfg.validate().map_err(from_env_config)?;
            let dir = resolve_data_dir(data_dir.as_deref())?;
            let csv = dir.join(HBS_FILE);
            let cfg_ref = &cfg;
            let list = py.detach(|| scenarios(&csv, cfg_ref, split))?;
            if list.is_empty() {
                return Err(config_error("split", format!("the {} split has no scenario under this configuration", split.map_or("all", Split::name))));
            }
            let predictor = match &spec {
                None => None,
                Some(s) => {
                    let opts = PredictorOptions { dropout, seed: predictor_seed, ..PredictorOptions::default() };
                    let dir_ref = &dir;
                    let p = py.detach(|| s.load(Some(dir_ref), &opts)).map_err(|e| config_error("predictor", format!("{e:#}")))?;
                    Some(p as Arc<dyn TrajectoryPredictor>)
                }
            };
            Ok(EnvSpec {
                cfg,
                split,
                scenarios: list,
                predictor,
                predictor_name: spec.map(|s| s.name()),
                predictor_dropout: chosen.as_ref().map(|_| dropout),
                data_dir: dir,
            })
        })
    }

    /// `train`, `validation`, `test` or `all`.
    #[getter]
    fn split(&self) -> &'static str {
        self.split_name()
    }

    /// `none`, `truth` or `inferred`.
    #[getter]
    fn prediction(&self) -> &'static str {
        self.cfg.prediction.name()
    }

    /// The predictor's canonical name (or weights path) with `inferred` prediction.
    #[getter]
    fn predictor(&self) -> Option<String> {
        self.predictor_name.clone()
    }

    #[getter]
    fn predictor_dropout(&self) -> Option<String> {
        self.predictor_dropout.map(name_of)
    }

    #[getter]
    fn uncertainty_aware(&self) -> bool {
        self.cfg.uncertainty_aware
    }

    #[getter]
    fn human_driver(&self) -> bool {
        self.cfg.human_driver
    }

    /// Features per pedestrian row: 2, 14 or 42.
    #[getter(width)]
    fn py_width(&self) -> usize {
        self.width()
    }

    /// The magnitude no feature of each pedestrian-row column reaches (`width` of them): the
    /// predicted covariances have a bound of their own.
    #[getter]
    fn spatial_bounds(&self) -> Vec<f32> {
        crowdnav_env::ObsLayout::of(&self.cfg).column_bounds(crowdnav_env::OBSERVATION_BOUND, crowdnav_env::COVARIANCE_BOUND)
    }

    #[getter]
    fn max_pedestrians(&self) -> usize {
        self.cfg.splits.max_pedestrians
    }

    /// Rows of the vehicle observation (0 unless `consider_vehicles`).
    #[getter(max_vehicles)]
    fn py_vehicles(&self) -> usize {
        self.vehicles()
    }

    #[getter]
    fn padding_value(&self) -> f64 {
        self.cfg.padding_value
    }

    #[getter]
    fn time_step(&self) -> f64 {
        self.cfg.time_step
    }

    #[getter]
    fn danger_penalty(&self) -> String {
        name_of(self.cfg.reward.danger_penalty)
    }

    /// The largest |reward| one step can produce (`EnvConfig::reward_bound`).
    #[getter]
    fn reward_bound(&self) -> f64 {
        self.cfg.reward_bound()
    }

    /// The ids of the split's scenarios, in list order.
    #[getter]
    fn scenario_ids(&self) -> Vec<usize> {
        self.scenarios.iter().map(|s| s.id).collect()
    }

    #[getter(data_dir)]
    fn py_data_dir(&self) -> PathBuf {
        self.data_dir.clone()
    }

    /// The resolved `[env]` table as TOML (every value, defaults included).
    fn config_toml(&self) -> PyResult<String> {
        toml::to_string(&self.cfg).map_err(|e| crate::errors::value_error(format!("config: {e}")))
    }

    fn __repr__(&self) -> String {
        format!(
            "EnvSpec(split='{}', prediction='{}', predictor={}, width={}, scenarios={})",
            self.split_name(),
            self.cfg.prediction.name(),
            self.predictor_name.as_deref().map_or("None".to_string(), |p| format!("'{p}'")),
            self.width(),
            self.scenarios.len()
        )
    }
}
