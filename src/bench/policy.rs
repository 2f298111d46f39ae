//! `crowdnav bench policy`: the decision time of Table IV (the policy's action plus the env step
//! with its predictor, as `eval` times it) for a network's widths, with and without the linear
//! pairs folded, so the `paper` widths can be timed without a trained `paper` policy.

use std::path::Path;

use burn::tensor::Device;
use crowdnav_env::Outcome;
use crowdnav_policy::{Network, TrainedPolicy};
use serde::Serialize;

use crate::config::Config;
use crate::eval::PlannerArgs;
use crate::scenarios::SplitArg;

/// One network driving a split, once as the authors compute and once with folded pairs.
pub struct PolicyBench<'a> {
    pub config: &'a Path,
    pub network: Network,
    pub split: SplitArg,
    pub episodes: Option<usize>,
    pub data: Option<&'a Path>,
}

#[derive(Serialize)]
pub struct Timing {
    pub fused_linear_pairs: bool,
    pub decisions: usize,
    pub mean_ms: f64,
    pub median_ms: f64,
    pub p99_ms: f64,
}

#[derive(Serialize)]
pub struct PolicyReport {
    pub benchmark: &'static str,
    pub network: String,
    pub observation_width: usize,
    pub predictor: String,
    pub split: &'static str,
    pub episodes: usize,
    /// The untrained network's seed ([run] seed): timing needs widths, not a trained policy.
    pub init_seed: u64,
    pub timings: Vec<Timing>,
    /// Whether the folded network's episodes ended as the plain one's, at the same steps.
    pub same_outcomes: bool,
    /// plain mean / folded mean.
    pub speedup: f64,
}

pub fn measure(b: &PolicyBench) -> anyhow::Result<PolicyReport> {
    let mut cfg = Config::load(Some(b.config))?;
    cfg.run.network = b.network;
    let mut env_config = cfg.env.clone();
    crate::train::resolve_predictor(&mut env_config, &cfg.run)?;
    let spec = cfg.run.policy_spec(&env_config)?;
    let weights = crowdnav_policy::to_bytes(&spec.network.init(cfg.run.seed, &Device::flex()))?;
    let policy = TrainedPolicy { spec, weights, label: format!("untrained {}", b.network.name()) };
    let mut timings = Vec::new();
    let mut outcomes: Vec<Vec<(Outcome, usize)>> = Vec::new();
    let mut predictor = "none".to_string();
    for fused in [false, true] {
        let args = PlannerArgs { checkpoint: None, fused_linear_pairs: fused, loaded: Box::new(policy.clone()).into(), ..PlannerArgs::policy(Path::new("")) };
        let crate::eval::Built { mut env, mut planner, .. } = args.build(b.data, b.split)?;
        predictor = env.predictor().map_or("none".to_string(), |p| p.name().to_string());
        let records = super::drive(&mut env, planner.as_mut(), b.episodes, if fused { "episodes (folded)" } else { "episodes" });
        let mut ms: Vec<f64> = records.iter().flat_map(|r| r.step_times_s.iter().map(|s| s * 1e3)).collect();
        anyhow::ensure!(!ms.is_empty(), "no decision was timed: the split has no episodes");
        ms.sort_by(f64::total_cmp);
        let at = |q: f64| crowdnav_mpc::bench::percentile(&ms, q);
        timings.push(Timing {
            fused_linear_pairs: fused,
            decisions: ms.len(),
            mean_ms: ms.iter().sum::<f64>() / ms.len() as f64,
            median_ms: at(50.0),
            p99_ms: at(99.0),
        });
        outcomes.push(records.iter().map(|r| (r.outcome, r.steps)).collect());
    }
    Ok(PolicyReport {
        benchmark: "policy",
        network: b.network.name().into(),
        observation_width: policy.spec.network.spatial_width,
        predictor,
        split: b.split.name(),
        episodes: outcomes[0].len(),
        init_seed: cfg.run.seed,
        same_outcomes: outcomes[0] == outcomes[1],
        speedup: timings[0].mean_ms / timings[1].mean_ms,
        timings,
    })
}
