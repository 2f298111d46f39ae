//! The MPC on real HBS test scenarios with ground-truth predictions: the CLI's path end to end.

use std::path::PathBuf;

use crowdnav_env::{CrowdEnv, EnvConfig, Outcome, PredictionMode, Split, data_dir, load_scenarios, scenario_list};
use crowdnav_mpc::{MpcConfig, MpcPlanner, MpcVariant, bench};

fn data() -> PathBuf {
    data_dir::locate(None).unwrap_or_else(|_| concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data").into())
}

#[test]
fn hard_constraint_mpc_on_the_first_test_scenarios() {
    let cfg = EnvConfig { prediction: PredictionMode::Truth, ..EnvConfig::default() };
    let set = load_scenarios(&data().join(data_dir::HBS_FILE), &cfg).expect("hbs.csv loads");
    let list = scenario_list(&set, Some(Split::Test));
    assert_eq!(list.len(), 58);
    let mut env = CrowdEnv::new(cfg, list, None).unwrap();
    let mut planner = MpcPlanner::new(MpcVariant::EdHard, MpcConfig::default());
    let (report, records) = bench(&mut env, &mut planner, Some(6));
    assert_eq!((report.episodes, records.len()), (6, 6));
    assert_eq!(report.count, records.iter().map(|r| r.steps).sum::<usize>());
    let eps = planner.handle().episodes();
    assert_eq!(eps.iter().map(|e| e.scenario).collect::<Vec<_>>(), records.iter().map(|r| r.scenario).collect::<Vec<_>>());
    assert_eq!(report.infeasible_steps, eps.iter().map(|e| e.infeasible_steps).sum::<usize>());
    assert!(report.median_ms <= report.p99_ms && report.p99_ms <= report.max_ms);
    // The first test scenarios are easy ones for a constrained planner.
    assert!(records.iter().filter(|r| r.outcome == Outcome::Success).count() >= 5, "{records:?}");
    assert_eq!(planner.planned_path().len(), crowdnav_env::HORIZON + 1);
    let json = serde_json::to_value(&report).unwrap();
    assert!(json["median_ms"].is_number() && json["p99_ms"].is_number());
}
