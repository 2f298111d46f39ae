//! A trained policy as a planner: `crowdnav eval --planner policy --checkpoint PATH`.
//!
//! As in the authors' test procedure (spec policy_ppo.md §9): deterministic action = the
//! Gaussian mean, GRU state reset at the first step of every episode.

use std::path::Path;

use anyhow::Context;

use burn::tensor::Device;
use crowdnav_env::{Action, CrowdEnv, Planner};
use crowdnav_policy::{ObsBatch, PolicyNet};

use crate::train::Network;

pub struct PolicyPlanner {
    model: PolicyNet,
    device: Device,
    hidden: Vec<f32>,
    mask: f32,
    label: String,
}

impl PolicyPlanner {
    /// Loads and verifies a checkpoint (a run dir, its `checkpoints/`, `latest`, or one version).
    pub fn load(path: &Path) -> anyhow::Result<PolicyPlanner> {
        let (dir, manifest, bytes) = crowdnav_learner::checkpoint::load_model(path)?;
        let network = Network::parse(&manifest.network)?;
        // The training config fixes what the network reads (`[run] robot_input`).
        let trained: crate::config::Config = toml::from_str(&manifest.config_toml).with_context(|| format!("{}: its training config", dir.display()))?;
        let policy = crate::train::RunSettings { network, ..trained.run }.policy_config(manifest.spatial_width);
        let device = Device::flex();
        let model = crowdnav_policy::from_bytes(&policy, &bytes, &device)?;
        Ok(PolicyPlanner {
            model,
            device,
            hidden: vec![0.0; policy.hidden],
            mask: 0.0,
            label: format!("policy(v{})", manifest.counters.version),
        })
    }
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
