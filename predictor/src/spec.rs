//! Which trained predictor a run or an evaluation uses: one of the shipped names or a weights
//! file, resolved here and nowhere else.

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crowdnav_env::{EnvConfig, PredictionMode};

use crate::env_predictor::{PcgPredictor, PredictorOptions};
use crate::weights::{Params, Pretrained, metadata_flag};

/// A predictor by name ([`Pretrained::names`]) or as a PyTorch-named safetensors file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PredictorSpec {
    Pretrained(Pretrained),
    File(PathBuf),
}

impl PredictorSpec {
    /// A name, else an existing file; the error lists the names.
    pub fn parse(name_or_path: &str) -> anyhow::Result<PredictorSpec> {
        if let Some(p) = Pretrained::parse(name_or_path) {
            return Ok(PredictorSpec::Pretrained(p));
        }
        let path = PathBuf::from(name_or_path);
        anyhow::ensure!(path.is_file(), "predictor `{name_or_path}`: no such model; give one of {}, or a safetensors weights file", Pretrained::names());
        Ok(PredictorSpec::File(path))
    }

    /// The canonical name, or the path as given: what a config or a policy records.
    pub fn name(&self) -> String {
        match self {
            PredictorSpec::Pretrained(p) => p.name().to_string(),
            PredictorSpec::File(path) => path.display().to_string(),
        }
    }

    /// Whether the model's covariances are meaningful (it was trained with the Mahalanobis
    /// term): known for the shipped names, read from a file's metadata without its tensors.
    pub fn uncertainty_aware(&self) -> anyhow::Result<bool> {
        match self {
            PredictorSpec::Pretrained(p) => Ok(p.uncertainty_aware()),
            PredictorSpec::File(path) => metadata_flag(path, "uncertainty_aware").ok_or_else(|| {
                anyhow::anyhow!(
                    "predictor {}: the weights file does not say whether the model is uncertainty-aware (safetensors metadata `uncertainty_aware`)",
                    path.display()
                )
            }),
        }
    }

    /// Makes `env` run this predictor: inferred prediction, and the observation layout and the
    /// reward that follow from its covariances.
    pub fn configure(&self, env: &mut EnvConfig) -> anyhow::Result<()> {
        env.prediction = PredictionMode::Inferred;
        env.uncertainty_aware = self.uncertainty_aware()?;
        Ok(())
    }

    /// The model. `data_dir` holds the authors' `predictor_weights/`; `None` uses the usual
    /// lookup (`CROWDNAV_DATA_DIR`, then the user cache).
    pub fn load(&self, data_dir: Option<&Path>, opts: &PredictorOptions) -> anyhow::Result<Arc<PcgPredictor>> {
        let params = self.params(data_dir)?;
        let label = match self {
            PredictorSpec::Pretrained(p) => p.name().to_string(),
            PredictorSpec::File(path) => path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default(),
        };
        let uaw = match opts.uncertainty_aware {
            Some(uaw) => uaw,
            None => self.uncertainty_aware()?,
        };
        Ok(Arc::new(PcgPredictor::new(label, &params, uaw, opts)))
    }
}

impl PredictorSpec {
    /// The network's parameters (the authors' from `data_dir`'s `predictor_weights/`).
    pub fn params(&self, data_dir: Option<&Path>) -> anyhow::Result<Params> {
        match self {
            PredictorSpec::Pretrained(p @ (Pretrained::UawPcg | Pretrained::PcgItsc2023)) => {
                p.load(&crowdnav_env::data_dir::locate(data_dir).map_err(anyhow::Error::msg)?)
            }
            PredictorSpec::Pretrained(p) => p.load(&PathBuf::new()),
            PredictorSpec::File(path) => Params::load(path),
        }
    }
}

impl fmt::Display for PredictorSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_aliases_and_files_resolve_and_anything_else_is_refused_with_the_list() {
        assert_eq!(PredictorSpec::parse("pcg").unwrap(), PredictorSpec::Pretrained(Pretrained::PcgItsc2023));
        assert_eq!(PredictorSpec::parse("uaw-pcg").unwrap().name(), "uaw-pcg");
        let own = crate::weights::own_weights_dir().join("crowdnav_pcg.safetensors");
        let file = PredictorSpec::parse(own.to_str().unwrap()).unwrap();
        assert_eq!(file, PredictorSpec::File(own));
        assert!(!file.uncertainty_aware().unwrap());
        let err = PredictorSpec::parse("nope").unwrap_err().to_string();
        assert!(err.contains(&Pretrained::names()) && err.contains("nope"), "{err}");
    }

    #[test]
    fn configuring_an_env_turns_on_inferred_prediction_with_the_models_layout() {
        let mut env = EnvConfig::default();
        PredictorSpec::Pretrained(Pretrained::UawPcg).configure(&mut env).unwrap();
        assert_eq!((env.prediction, env.uncertainty_aware), (PredictionMode::Inferred, true));
        PredictorSpec::Pretrained(Pretrained::CrowdnavPcg).configure(&mut env).unwrap();
        assert_eq!((env.prediction, env.features_per_pedestrian()), (PredictionMode::Inferred, 14));
    }
}
