//! What a trained policy is, stored beside its weights: the network (widths, observation width,
//! input frame), the env it was trained in, and the predictor whose forecasts it reads. Loading
//! and running a policy needs this and the weights, nothing of the training code or its config
//! file, so a renamed config field cannot break a shipped policy.

use serde::{Deserialize, Serialize};

use crowdnav_checkpoint::Manifest;
use crowdnav_env::{EnvConfig, PredictionMode};
use crowdnav_predictor::{DropoutMode, PredictorOptions, PredictorSpec};

use crate::config::{InputFrame, PolicyConfig};

/// The width presets (`[run] network`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Network {
    /// The authors' widths (about 2.5 M parameters).
    Paper,
    /// Narrower, for CPUs.
    Fast,
}

impl Network {
    pub fn name(self) -> &'static str {
        match self {
            Network::Paper => "paper",
            Network::Fast => "fast",
        }
    }

    pub fn parse(name: &str) -> anyhow::Result<Network> {
        match name {
            "paper" => Ok(Network::Paper),
            "fast" => Ok(Network::Fast),
            other => anyhow::bail!("network `{other}`: allowed values are paper, fast"),
        }
    }

    /// The widths for `spatial_width` features per pedestrian, inputs in the world frame.
    pub fn config(self, spatial_width: usize) -> PolicyConfig {
        match self {
            Network::Paper => PolicyConfig::paper(spatial_width),
            Network::Fast => PolicyConfig::fast(spatial_width),
        }
    }
}

/// The predictor a policy was trained with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PredictorRef {
    /// A name of `crowdnav_predictor::Pretrained` or a weights path.
    pub name: String,
    /// Its dropout at inference during training; evaluation uses the same by default.
    pub dropout: DropoutMode,
}

/// A policy's self-description (a checkpoint manifest's `policy`; `PolicySpec::FORMAT` versions
/// it apart from the checkpoint container). Every field is required and none unknown is
/// accepted, so a renamed field fails loudly on the fixture test instead of loading a
/// different policy: rename with a serde alias.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicySpec {
    pub format: u32,
    /// Everything the weights need: widths, features per pedestrian, input frame.
    pub network: PolicyConfig,
    /// The env the policy was trained in; evaluation runs under it unless told otherwise.
    pub env: EnvConfig,
    /// The predictor of `env.prediction = "inferred"`, else none.
    pub predictor: Option<PredictorRef>,
}

impl PolicySpec {
    pub const FORMAT: u32 = 1;

    /// Checks that the parts agree; the one constructor.
    pub fn new(network: PolicyConfig, env: EnvConfig, predictor: Option<PredictorRef>) -> anyhow::Result<PolicySpec> {
        let spec = PolicySpec { format: Self::FORMAT, network, env, predictor };
        spec.check()?;
        Ok(spec)
    }

    fn check(&self) -> anyhow::Result<()> {
        let width = self.env.features_per_pedestrian();
        anyhow::ensure!(
            self.network.spatial_width == width,
            "policy spec: the network reads {} features per pedestrian, its env gives {width}",
            self.network.spatial_width
        );
        anyhow::ensure!(
            self.predictor.is_some() == (self.env.prediction == PredictionMode::Inferred),
            "policy spec: a predictor is named exactly when env.prediction = \"inferred\" (it is `{}`)",
            self.env.prediction.name()
        );
        self.env.validate().map_err(|e| anyhow::anyhow!("policy spec: {e}"))
    }

    /// The spec of a checkpoint: its `policy` entry, or for a checkpoint of format 1 (before
    /// specs) the same facts read from the training config it stored.
    pub fn of_manifest(manifest: &Manifest) -> anyhow::Result<PolicySpec> {
        let spec = match &manifest.policy {
            Some(v) => {
                if let Some(f) = v.get("format").and_then(|f| f.as_u64()).filter(|&f| f > u64::from(Self::FORMAT)) {
                    anyhow::bail!("policy spec format {f} is newer than this build reads ({}): update crowdnav", Self::FORMAT);
                }
                PolicySpec::deserialize(v).map_err(|e| anyhow::anyhow!("the manifest's policy spec: {e}"))?
            }
            None => Self::from_training_config(&manifest.network, manifest.spatial_width, &manifest.config_toml)?,
        };
        spec.check()?;
        Ok(spec)
    }

    /// A format-1 checkpoint's facts: the preset and width from its manifest, the rest from the
    /// `[run]` and `[env]` sections of its training config (read as plain TOML, so fields of
    /// other sections may have been renamed since).
    fn from_training_config(network: &str, spatial_width: usize, config_toml: &str) -> anyhow::Result<PolicySpec> {
        let table: toml::Table = config_toml.parse().map_err(|e| anyhow::anyhow!("the checkpoint's training config: {e}"))?;
        let section = |name: &str| table.get(name).cloned().unwrap_or_else(|| toml::Value::Table(Default::default()));
        let (run, env) = (section("run"), section("env"));
        let field = |key: &str| run.get(key).cloned();
        let frame = match field("robot_input") {
            Some(v) => InputFrame::deserialize(v).map_err(|e| anyhow::anyhow!("[run] robot_input: {e}"))?,
            None => InputFrame::World,
        };
        let mut env = EnvConfig::deserialize(env).map_err(|e| anyhow::anyhow!("the checkpoint's [env]: {e}"))?;
        // The observation width is what the network was built for; it says whether the
        // forecasts carried covariances.
        env.uncertainty_aware = spatial_width == 6 * (crowdnav_env::HORIZON + 1);
        let predictor = (env.prediction == PredictionMode::Inferred)
            .then(|| -> anyhow::Result<PredictorRef> {
                let name = field("predictor").and_then(|v| v.as_str().map(str::to_string)).unwrap_or_else(|| "uaw-pcg".into());
                let dropout = match field("predictor_dropout") {
                    Some(v) => DropoutMode::deserialize(v).map_err(|e| anyhow::anyhow!("[run] predictor_dropout: {e}"))?,
                    None => DropoutMode::On,
                };
                Ok(PredictorRef { name, dropout })
            })
            .transpose()?;
        PolicySpec::new(Network::parse(network)?.config(spatial_width).with_input_frame(frame), env, predictor)
    }

    /// The predictor the policy reads, as trained: its model and dropout. `data_dir` holds the
    /// authors' weights; `dropout` overrides the training setting.
    pub fn load_predictor(
        &self,
        data_dir: Option<&std::path::Path>,
        dropout: Option<DropoutMode>,
    ) -> anyhow::Result<Option<std::sync::Arc<crowdnav_predictor::PcgPredictor>>> {
        let Some(p) = &self.predictor else { return Ok(None) };
        let opts = PredictorOptions { dropout: dropout.unwrap_or(p.dropout), ..PredictorOptions::default() };
        Ok(Some(PredictorSpec::parse(&p.name)?.load(data_dir, &opts)?))
    }
}
