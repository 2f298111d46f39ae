//! A trained policy as a planner of the simulator. As in the authors' test procedure (spec
//! `policy_ppo.md` §9): the action is the Gaussian mean, the GRU state is reset at the first
//! step of every episode.

use std::path::Path;

use burn::tensor::Device;
use crowdnav_env::{Action, CrowdEnv, Planner};

use crate::net::PolicyNet;
use crate::obs::ObsBatch;
use crate::spec::PolicySpec;

/// A trained policy: what it is, its weights (burnpack bytes), and a label for reports.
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

    /// The policy as a deterministic planner, on the CPU.
    pub fn planner(&self) -> anyhow::Result<PolicyPlanner> {
        let device = Device::flex();
        let model = crate::io::from_bytes(&self.spec.network, &self.weights, &device)?;
        Ok(PolicyPlanner { model, device, hidden: vec![0.0; self.spec.network.hidden], mask: 0.0, label: self.label.clone() })
    }
}

pub struct PolicyPlanner {
    model: PolicyNet,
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
