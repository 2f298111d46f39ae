//! A trained policy as a planner of the simulator. As in the authors' test procedure (spec
//! `policy_ppo.md` §9): the action is the Gaussian mean, the GRU state is reset at the first
//! step of every episode.

use std::path::Path;

use burn::tensor::Device;
use crowdnav_env::{Action, CrowdEnv, Planner, ROBOT_WIDTH};

use crate::net::ActingPolicy;
use crate::obs::ObsBatch;
use crate::spec::PolicySpec;

/// A trained policy: what it is, its weights (burnpack bytes), and a label for reports.
///
/// Loading a checkpoint (or a shipped policy's directory) and driving the env it was trained in:
///
/// ```no_run
/// use crowdnav_policy::TrainedPolicy;
///
/// let policy = TrainedPolicy::load("runs/local".as_ref())?;
/// let predictor = policy.spec.load_predictor(None, None)?;
/// let set = crowdnav_env::load_scenarios("../shared/data/hbs.csv".as_ref(), &policy.spec.env)?;
/// let test = crowdnav_env::scenario_list(&set, Some(crowdnav_env::Split::Test));
/// let mut env = crowdnav_env::CrowdEnv::new(policy.spec.env.clone(), test, predictor.map(|p| p as _))?;
/// let records = crowdnav_env::evaluate(&mut env, &mut policy.planner()?, |_| {});
/// # Ok::<(), anyhow::Error>(())
/// ```
#[derive(Debug, Clone)]
pub struct TrainedPolicy {
    pub spec: PolicySpec,
    pub weights: Vec<u8>,
    pub label: String,
}

impl TrainedPolicy {
    /// Loads and verifies a checkpoint: a run dir, its `checkpoints/`, `latest`, one version,
    /// or a shipped policy's directory (a manifest and `model.bpk`).
    pub fn load(path: &Path) -> anyhow::Result<TrainedPolicy> {
        let (dir, manifest, weights) = crowdnav_checkpoint::load_model(path)?;
        let spec = PolicySpec::of_manifest(&manifest).map_err(|e| e.context(dir.display().to_string()))?;
        Ok(TrainedPolicy { spec, weights, label: format!("policy(v{})", manifest.counters.version) })
    }

    /// The policy as a deterministic planner, on the CPU. A model whose weights are not finite
    /// (the checkpoint of a poisoned run) is refused here instead of driving into everyone.
    pub fn planner(&self) -> anyhow::Result<PolicyPlanner> {
        self.planner_with(false)
    }

    /// [`planner`](Self::planner), with the linear pairs folded once (see [`ActingPolicy`]) when
    /// `fused_linear_pairs`: fewer multiply-adds per decision, actions equal up to rounding.
    pub fn planner_with(&self, fused_linear_pairs: bool) -> anyhow::Result<PolicyPlanner> {
        let device = Device::flex();
        let model = ActingPolicy::new(crate::io::from_bytes(&self.spec.network, &self.weights, &device)?, fused_linear_pairs);
        let (w, hidden) = (self.spec.network.spatial_width, self.spec.network.hidden);
        let probe = ObsBatch::new(vec![0.0; ROBOT_WIDTH], vec![0.0; w], vec![1], 1, w);
        let out = model.act(&probe, &vec![0.0; hidden], &[0.0], &device);
        anyhow::ensure!(
            out.mean.iter().chain(&out.value).chain(&out.hidden).all(|x| x.is_finite()),
            "{}: the model's weights are not finite (its outputs are NaN or infinite); it cannot be evaluated",
            self.label
        );
        Ok(PolicyPlanner { model, device, hidden: vec![0.0; hidden], mask: 0.0, label: self.label.clone() })
    }
}

pub struct PolicyPlanner {
    model: ActingPolicy,
    device: Device,
    hidden: Vec<f32>,
    mask: f32,
    label: String,
}

impl Planner for PolicyPlanner {
    fn name(&self) -> String {
        self.label.clone()
    }

    fn reset(&mut self, _env: &CrowdEnv) {
        self.hidden.fill(0.0);
        self.mask = 0.0;
    }

    fn act(&mut self, env: &CrowdEnv) -> Action {
        let obs = ObsBatch::from_observations(&[env.observation()]);
        let out = self.model.act(&obs, &self.hidden, &[self.mask], &self.device);
        self.hidden = out.hidden;
        self.mask = 1.0;
        [out.mean[0], out.mean[1]]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Network, PolicySpec};

    #[test]
    fn a_model_with_non_finite_weights_is_refused_and_a_sound_one_plans() {
        let env = crowdnav_env::EnvConfig::default();
        let spec = PolicySpec::new(Network::Fast.config(2), env, None).unwrap();
        let weights = crate::io::to_bytes(&spec.network.init(3, &Device::flex())).unwrap();
        let sound = TrainedPolicy { spec: spec.clone(), weights: weights.clone(), label: "sound".into() };
        assert!(sound.planner().is_ok());
        // 0xFF…: a NaN f32 at any alignment, over a stretch of the parameter data.
        let mut poisoned = weights;
        let mid = poisoned.len() / 2;
        poisoned[mid..mid + 65_536].fill(0xFF);
        let err = TrainedPolicy { spec, weights: poisoned, label: "poisoned".into() }.planner().err().expect("refused").to_string();
        assert!(err.contains("poisoned: the model's weights are not finite"), "{err}");
    }
}
