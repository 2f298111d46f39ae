//! The trained policies that ship inside the binary, one per DRL model of the paper's Table III
//! (`policies/<name>/`, written by `crowdnav experiment ship`): `crowdnav eval --planner policy
//! --pretrained NAME`, `crowdnav render --pretrained NAME`, `crowdnav policies`.

use anyhow::Context;
use crowdnav_learner::checkpoint::{MODEL_FILE, Manifest, matches};
use crowdnav_policy::{PolicySpec, TrainedPolicy};
use serde::{Deserialize, Serialize};

/// One shipped policy: a checkpoint manifest (format 2, with the spec), its weights, and the
/// record of how it was chosen and what it scored.
pub struct Shipped {
    pub name: &'static str,
    manifest: &'static str,
    model: &'static [u8],
    record: &'static str,
}

include!(concat!(env!("OUT_DIR"), "/shipped_policies.rs"));

/// `shipped.json`: where a shipped policy comes from and the rows it scored.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Record {
    pub experiment: String,
    pub run: String,
    pub label: String,
    /// The seed shipped, and the seeds it was chosen from.
    pub seed: u64,
    pub seeds: Vec<u64>,
    pub version: u64,
    /// How the seed was chosen (never on test).
    pub chosen_by: String,
    /// The deterministic policy on the validation split, as recorded when it was selected.
    pub validation: Rates,
    /// Its one evaluation on the test split.
    pub test: Rates,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rates {
    pub episodes: usize,
    pub success_rate: f64,
    pub collision_rate: f64,
    pub timeout_rate: f64,
}

impl Shipped {
    /// The policy, its weights checked against the manifest.
    pub fn policy(&self) -> anyhow::Result<TrainedPolicy> {
        let manifest: Manifest = serde_json::from_str(self.manifest).with_context(|| format!("shipped policy `{}`: its manifest", self.name))?;
        anyhow::ensure!(matches(&manifest, MODEL_FILE, self.model), "shipped policy `{}`: the weights do not match the manifest's sha256", self.name);
        let spec = PolicySpec::of_manifest(&manifest).with_context(|| format!("shipped policy `{}`", self.name))?;
        Ok(TrainedPolicy { spec, weights: self.model.to_vec(), label: format!("{} (v{})", self.name, manifest.counters.version) })
    }

    pub fn record(&self) -> anyhow::Result<Record> {
        serde_json::from_str(self.record).with_context(|| format!("shipped policy `{}`: shipped.json", self.name))
    }

    /// Bytes this policy adds to the binary.
    pub fn size(&self) -> usize {
        self.manifest.len() + self.model.len() + self.record.len()
    }
}

/// The shipped policy called `name`; the error lists them.
pub fn find(name: &str) -> anyhow::Result<&'static Shipped> {
    SHIPPED.iter().find(|s| s.name == name).ok_or_else(|| anyhow::anyhow!("--pretrained {name}: no such policy; this build ships: {}", names()))
}

pub fn names() -> String {
    if SHIPPED.is_empty() { "none".into() } else { SHIPPED.iter().map(|s| s.name).collect::<Vec<_>>().join(", ") }
}

#[derive(clap::Args, Debug)]
pub struct Args {
    #[arg(long, value_enum, default_value_t)]
    format: crate::output::Format,
}

/// `crowdnav policies`: what ships, where it comes from, and what it scored.
pub fn run(args: Args) -> anyhow::Result<()> {
    let records = SHIPPED.iter().map(|s| Ok((s.name, s.record()?))).collect::<anyhow::Result<Vec<_>>>()?;
    match args.format {
        crate::output::Format::Json => {
            let v: serde_json::Map<String, serde_json::Value> =
                records.iter().map(|(n, r)| Ok((n.to_string(), serde_json::to_value(r)?))).collect::<anyhow::Result<_>>()?;
            println!("{}", serde_json::to_string_pretty(&v)?);
        }
        crate::output::Format::Table => {
            let rate = |r: &Rates| format!("{:.3} / {:.3} / {:.3}", r.success_rate, r.collision_rate, r.timeout_rate);
            let rows = records
                .iter()
                .map(|(n, r)| {
                    vec![n.to_string(), r.label.clone(), format!("{} of {:?}", r.seed, r.seeds), r.version.to_string(), rate(&r.validation), rate(&r.test)]
                })
                .collect::<Vec<_>>();
            crate::output::print_table(&["name", "model", "seed", "version", "validation succ/coll/t-out", "test succ/coll/t-out"], &rows);
            let bytes: usize = SHIPPED.iter().map(Shipped::size).sum();
            println!("{} policies, {:.1} MB of this binary", SHIPPED.len(), bytes as f64 / 1e6);
            println!("crowdnav eval --planner policy --pretrained NAME --split test   reproduces a test row");
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::{PlannerArg, PlannerArgs};
    use crate::scenarios::SplitArg;

    #[test]
    fn the_shipped_policies_are_few_small_and_load() {
        assert!(!SHIPPED.is_empty(), "no policy ships (policies/ is empty)");
        let total: usize = SHIPPED.iter().map(Shipped::size).sum();
        assert!(total < 20 << 20, "shipped policies take {total} bytes");
        for s in SHIPPED {
            let p = s.policy().unwrap();
            let r = s.record().unwrap();
            assert_eq!(r.run, s.name);
            assert!(r.seeds.contains(&r.seed), "{}", s.name);
            assert_eq!(p.spec.network.spatial_width, p.spec.env.features_per_pedestrian());
        }
    }

    /// The deterministic policy on the validation split gives the rates recorded when it was
    /// selected: the shipped bytes, spec and predictor are the ones trained and chosen.
    #[test]
    fn every_shipped_policy_scores_its_recorded_validation_row() {
        for s in SHIPPED {
            let args = PlannerArgs { pretrained: Some(s.name.to_string()), checkpoint: None, ..PlannerArgs::policy(std::path::Path::new("")) };
            assert_eq!(args.planner, PlannerArg::Policy);
            let mut built = args.build(None, SplitArg::Validation).unwrap();
            let records = crowdnav_env::evaluate(&mut built.env, built.planner.as_mut(), |_| {});
            let summary = crowdnav_env::Summary::new("policy", "validation", &records, built.env.config().time_step, Default::default());
            let want = s.record().unwrap().validation;
            // As episode counts: the recorded rates may differ from these in the last bit.
            let counts = |n: usize, rates: [f64; 3]| rates.map(|r| (r * n as f64).round() as usize);
            let got = counts(summary.episodes, [summary.success_rate, summary.collision_rate, summary.timeout_rate]);
            assert_eq!(summary.episodes, want.episodes, "{}", s.name);
            assert_eq!(got, counts(want.episodes, [want.success_rate, want.collision_rate, want.timeout_rate]), "{}", s.name);
        }
    }

    /// `--set` fields change a policy's own training env, and only those fields.
    #[test]
    fn settings_apply_over_a_shipped_policys_training_env() {
        let s = &SHIPPED[0];
        let setting = "env.fixes.at_rest_heading_from_path=true".parse().unwrap();
        let args =
            PlannerArgs { pretrained: Some(s.name.to_string()), checkpoint: None, settings: vec![setting], ..PlannerArgs::policy(std::path::Path::new("")) };
        let mut want = s.policy().unwrap().spec.env.clone();
        assert!(!want.fixes.at_rest_heading_from_path, "{} was trained with the fix", s.name);
        want.fixes.at_rest_heading_from_path = true;
        let got = args.env_config().unwrap();
        assert_eq!(serde_json::to_value(&got).unwrap(), serde_json::to_value(&want).unwrap());
        let bad = PlannerArgs { settings: vec!["env.fixes.at_rest_heading_from_path=2".parse().unwrap()], ..args };
        let err = format!("{:#}", bad.env_config().unwrap_err());
        assert!(err.contains("at_rest_heading_from_path"), "{err}");
    }
}
