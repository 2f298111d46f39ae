//! Runs MPC variants over an HBS split with ground-truth predictions and prints, per variant, the
//! paper's summary, the MPC bench report and the infeasible steps (until the CLI wires them).
//!
//! `cargo run --release -p crowdnav-mpc --example mpc_eval -- [test|validation] [variant …]`

use crowdnav_env::{CrowdEnv, EnvConfig, MetricOptions, PredictionMode, Split, Summary, data_dir, load_scenarios, scenario_list};
use crowdnav_mpc::{MpcConfig, MpcPlanner, MpcVariant, bench};

fn main() {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let split = match args.first().map(String::as_str) {
        Some("validation") => Split::Validation,
        Some("train") => Split::Train,
        _ => Split::Test,
    };
    if matches!(args.first().map(String::as_str), Some("test" | "validation" | "train")) {
        args.remove(0);
    }
    let variants: Vec<MpcVariant> = if args.is_empty() { MpcVariant::ALL.to_vec() } else { args.iter().map(|a| a.parse().expect("variant")).collect() };
    let dir = data_dir::locate(None).unwrap_or_else(|_| concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data").into());
    let cfg = EnvConfig { prediction: PredictionMode::Truth, ..EnvConfig::default() };
    let set = load_scenarios(&dir.join(data_dir::HBS_FILE), &cfg).expect("dataset loads");
    let list = scenario_list(&set, Some(split));
    for v in variants {
        let mut env = CrowdEnv::new(cfg.clone(), list.clone(), None).expect("env");
        let mut planner = MpcPlanner::new(v, MpcConfig::default());
        let (report, records) = bench(&mut env, &mut planner, None);
        let summary = Summary::new(v.name(), split.name(), &records, cfg.time_step, MetricOptions::default());
        let per_episode: Vec<(usize, usize)> = planner.handle().episodes().iter().map(|e| (e.scenario, e.infeasible_steps)).collect();
        println!("{}", serde_json::json!({ "variant": v.name(), "bench": report, "summary": summary }));
        eprintln!(
            "{:12} success {:.3} collision {:.3} timeout {:.3} | nav {} s path {} m intrusion {} % dist {} speed {} | infeasible {} (episodes with any: {}) restarts {} | median {:.2} ms p99 {:.2} ms max {:.1} ms mean {:.2} ms",
            v.name(),
            summary.success_rate,
            summary.collision_rate,
            summary.timeout_rate,
            summary.nav_time_s.paper(),
            summary.path_length_m.paper(),
            summary.intrusion_ratio_pct.paper(),
            summary.intrusion_min_dist_m.paper(),
            summary.intrusion_speed_mps.paper(),
            report.infeasible_steps,
            per_episode.iter().filter(|e| e.1 > 0).count(),
            report.restarts,
            report.median_ms,
            report.p99_ms,
            report.max_ms,
            report.mean_ms,
        );
        eprintln!("  collisions {:?} timeouts {:?}", summary.collision_cases, summary.timeout_cases);
    }
}
