//! Conformance with the authors' code: the golden human-driver traces and validation rows
//! (`../shared/golden/env/`, tolerances from its README §5.1) and the published Table III row;
//! and the bounds a learner admits actors' data within, checked on every scenario.

mod common;

use std::sync::Arc;

use common::Table;
use crowdnav_env::config::DangerPenalty;
use crowdnav_env::{
    CrowdEnv, EnvConfig, GoalSeek, HumanDriver, MAX_EPISODE_FRAMES, MetricOptions, OBSERVATION_BOUND, Planner, PredictionMode, Split, StepInfo, Summary,
    TrainingScenarios, evaluate, run_episode, scenario_list, training_list,
};

fn human_env(split: Option<Split>) -> CrowdEnv {
    let cfg = EnvConfig { human_driver: true, ..EnvConfig::default() };
    CrowdEnv::new(cfg, scenario_list(&common::scenarios(), split), None).unwrap()
}

fn close(what: &str, got: f64, want: f64, abs: f64, rel: f64) {
    let tol = abs.max(rel * want.abs());
    assert!((got - want).abs() <= tol, "{what}: got {got}, want {want} (tolerance {tol})");
}

fn check_trace(scenario_id: usize) {
    let table = Table::read(common::golden_dir().join(format!("env/trace_{scenario_id}.csv")));
    let set = common::scenarios();
    let list = Arc::new(vec![Arc::new(set.by_id(scenario_id).unwrap().clone())]);
    let cfg = EnvConfig { human_driver: true, ..EnvConfig::default() };
    let mut env = CrowdEnv::new(cfg, list, None).unwrap();
    let mut rows = table.rows.iter();
    let check = |env: &CrowdEnv, row: &[String]| {
        let step: usize = table.get(row, "step").parse().unwrap();
        let at = format!("scenario {scenario_id} step {step}");
        assert_eq!(env.steps(), step, "{at}");
        assert_eq!(env.frame().to_string(), table.get(row, "frame"), "{at}");
        assert_eq!(env.scenario().dataset_frames[env.frame()].to_string(), table.get(row, "dataset_frame"), "{at}");
        let r = env.robot();
        // Human-mode positions are dataset values cast to float32: exact.
        assert_eq!(r.px as f64, table.f64(row, "px").unwrap(), "{at} px");
        assert_eq!(r.py as f64, table.f64(row, "py").unwrap(), "{at} py");
        for (name, got) in [("theta", r.theta), ("v", r.speed()), ("vx", r.vx), ("vy", r.vy)] {
            close(&format!("{at} {name}"), got as f64, table.f64(row, name).unwrap(), 1e-4, 0.0);
        }
        close(&format!("{at} dist_to_goal"), env.distance_to_goal(), table.f64(row, "dist_to_goal").unwrap(), 1e-4, 0.0);
        let info = table.get(row, "info");
        match env.last_transition() {
            None => assert_eq!(info, "reset", "{at}"),
            Some(t) => {
                assert_eq!(t.info.name(), info, "{at}");
                close(&format!("{at} reward"), t.reward, table.f64(row, "reward").unwrap(), 1e-4, 1e-6);
                match (t.info, table.f64(row, "dmin_env")) {
                    (StepInfo::Danger { dmin, .. }, Some(want)) => close(&format!("{at} dmin"), dmin as f64, want, 1e-4, 0.0),
                    (StepInfo::Danger { .. }, None) => panic!("{at}: unexpected danger"),
                    (_, Some(_)) => panic!("{at}: missed danger"),
                    _ => {}
                }
            }
        }
        // Nearest pedestrian over the present ones, in scenario column order.
        let peds = &env.scenario().pedestrians;
        let present = env.present_pedestrians();
        assert_eq!(present.len().to_string(), table.get(row, "n_peds_present"), "{at}");
        assert_eq!(env.observation().visible.to_string(), table.get(row, "n_peds_visible"), "{at}");
        let nearest = present
            .iter()
            .map(|&i| {
                let s = peds.get(env.frame(), i).unwrap();
                let d = ((s[0] as f64 - r.px as f64).powi(2) + (s[1] as f64 - r.py as f64).powi(2)).sqrt() - 1.3;
                (d, i as i64)
            })
            .min_by(|a, b| a.0.total_cmp(&b.0));
        match nearest {
            Some((d, i)) => {
                close(&format!("{at} nearest"), d, table.f64(row, "nearest_ped_dist").unwrap(), 1e-4, 0.0);
                assert_eq!(i.to_string(), table.get(row, "nearest_ped_index"), "{at}");
            }
            None => assert_eq!(table.get(row, "nearest_ped_index"), "-1", "{at}"),
        }
    };
    let mut checked = 0;
    let record = run_episode(&mut env, &mut HumanDriver, 0, |env| {
        check(env, rows.next().expect("trace has a row per step"));
        checked += 1;
    });
    assert!(rows.next().is_none(), "the episode ended early");
    assert_eq!(checked, table.rows.len());
    assert_eq!(record.steps + 1, table.rows.len());
}

#[test]
fn human_driver_trace_248() {
    check_trace(248);
}

#[test]
fn human_driver_trace_262() {
    check_trace(262);
}

#[test]
fn human_driver_trace_303() {
    check_trace(303);
}

#[test]
fn human_driver_validation_rows() {
    let table = Table::read(common::golden_dir().join("env/human_driver_validation.csv"));
    let mut env = human_env(Some(Split::Validation));
    let records = evaluate(&mut env, &mut HumanDriver, |_| {});
    assert_eq!(records.len(), table.rows.len());
    let set = common::scenarios();
    for (rec, row) in records.iter().zip(&table.rows) {
        let at = format!("validation scenario {}", rec.scenario);
        assert_eq!(rec.scenario.to_string(), table.get(row, "scenario"), "{at}");
        let sc = set.by_id(rec.scenario).unwrap();
        assert_eq!(sc.vehicle_id.to_string(), table.get(row, "vehicle_id"), "{at}");
        assert_eq!(sc.length.to_string(), table.get(row, "scenario_length_frames"), "{at}");
        assert_eq!((sc.length + 30).to_string(), table.get(row, "time_out_f"), "{at}");
        assert_eq!(sc.pedestrians.len().to_string(), table.get(row, "n_peds_scenario"), "{at}");
        assert_eq!(sc.vehicles.len().to_string(), table.get(row, "n_other_vehicles"), "{at}");
        assert_eq!(rec.outcome.name(), table.get(row, "outcome"), "{at}");
        assert_eq!(rec.steps.to_string(), table.get(row, "n_steps"), "{at}");
        assert_eq!(rec.intrusions.len().to_string(), table.get(row, "n_intrusion_steps"), "{at}");
        close(&at, rec.nav_time_s(0.5, false), table.f64(row, "nav_time_code_s").unwrap(), 1e-4, 0.0);
        close(&at, rec.path_length_m, table.f64(row, "path_length_m").unwrap(), 1e-4, 0.0);
        close(&at, rec.intrusion_ratio_pct(), table.f64(row, "intrusion_ratio_pct").unwrap(), 1e-4, 0.0);
        close(&at, rec.episode_reward, table.f64(row, "episode_reward").unwrap(), 1e-4, 1e-6);
        let sum: f64 = rec.intrusions.iter().map(|i| i.dmin).sum();
        let sumsq_speed: f64 = rec.intrusions.iter().map(|i| i.speed * i.speed).sum();
        close(&at, sum, table.f64(row, "sum_intrusion_dist").unwrap(), 1e-4, 0.0);
        close(&at, sumsq_speed, table.f64(row, "sumsq_intrusion_speed").unwrap(), 1e-4, 1e-6);
        match (rec.min_intrusion(), table.f64(row, "min_intrusion_dist_m")) {
            (Some(m), Some(want)) => {
                close(&at, m.dmin, want, 1e-4, 0.0);
                close(&at, m.speed, table.f64(row, "speed_at_min_intrusion_mps").unwrap(), 1e-4, 0.0);
            }
            (None, None) => {}
            (got, want) => panic!("{at}: min intrusion {got:?} vs {want:?}"),
        }
    }
    let s = Summary::new("human-driver", "validation", &records, 0.5, MetricOptions::default());
    assert_eq!(s.intrusions_pooled_count(), 54);
    check_row(&s, 1.00, [(21.84, 7.96), (57.07, 7.23), (2.48, 5.06), (0.56, 0.41), (1.87, 1.28)]);
}

/// Compares a summary with a printed 2-decimal row: success, then nav time, path, intrusion %,
/// min intrusion distance, speed at it (mean, std).
fn check_row(s: &Summary, success: f64, row: [(f64, f64); 5]) {
    let fields = [&s.nav_time_s, &s.path_length_m, &s.intrusion_ratio_pct, &s.intrusion_min_dist_m, &s.intrusion_speed_mps];
    assert_eq!(format!("{:.2}", s.success_rate), format!("{success:.2}"), "success rate");
    for (got, (mean, std)) in fields.iter().zip(row) {
        assert_eq!(got.paper(), format!("{mean:.2}±{std:.2}"), "{s:?}");
    }
}

#[test]
fn human_driver_test_split_matches_the_published_row() {
    let mut env = human_env(Some(Split::Test));
    let records = evaluate(&mut env, &mut HumanDriver, |_| {});
    assert_eq!(records.len(), 58);
    let s = Summary::new("human-driver", "test", &records, 0.5, MetricOptions::default());
    check_row(&s, 1.00, [(16.10, 5.57), (45.83, 6.59), (2.54, 3.93), (0.62, 0.29), (2.07, 1.66)]);
}

#[test]
fn human_driver_train_and_all_rows() {
    for (split, row) in [
        (Some(Split::Train), [(19.19, 7.85), (51.45, 6.25), (3.09, 5.29), (0.55, 0.40), (1.75, 1.68)]),
        (None, [(19.02, 7.68), (51.26, 7.29), (2.89, 5.03), (0.56, 0.39), (1.81, 1.63)]),
    ] {
        let mut env = human_env(split);
        let records = evaluate(&mut env, &mut HumanDriver, |_| {});
        let s = Summary::new("human-driver", "x", &records, 0.5, MetricOptions::default());
        check_row(&s, 1.00, row);
    }
}

/// The authors' scripted goal-seek reference (spec §13) exercises the RL-mode unicycle, the
/// clipping and collisions: success 0.55, collision 0.45 on the test split.
#[test]
fn goal_seek_reference_rows() {
    for (fraction, success, collision, timeout, row) in [
        (0.8f32, 0.55, 0.45, 0.0, [(13.81, 3.96), (47.71, 13.20), (8.23, 13.13), (0.61, 0.29), (3.33, 0.00)]),
        (0.15, 0.0, 0.52, 0.48, [(f64::NAN, f64::NAN), (f64::NAN, f64::NAN), (8.55, 10.71), (0.58, 0.27), (0.62, 0.00)]),
    ] {
        let mut env = CrowdEnv::new(EnvConfig::default(), scenario_list(&common::scenarios(), Some(Split::Test)), None).unwrap();
        let mut planner = GoalSeek { speed_fraction: fraction };
        let records = evaluate(&mut env, &mut planner as &mut dyn Planner, |_| {});
        let s = Summary::new("goal-seek", "test", &records, 0.5, MetricOptions::default());
        assert_eq!(format!("{:.2}", s.collision_rate), format!("{collision:.2}"), "{fraction}");
        assert_eq!(format!("{:.2}", s.timeout_rate), format!("{timeout:.2}"), "{fraction}");
        check_row(&s, success, row);
    }
}

/// The simulator has no handedness: goal-seek drives every training scenario's mirror image
/// (`run.training_scenarios = "recorded-and-mirrored"`) to the same end, in as many steps, with
/// the same path length and return, with ground-truth predictions and their reward on. With the
/// float64 unicycle: the authors' float32 arc update loses millimetres to cancellation at small
/// turn rates, differently on each side.
#[test]
fn a_mirrored_training_scenario_plays_out_as_its_recording() {
    let mut cfg = EnvConfig { prediction: PredictionMode::Truth, ..EnvConfig::default() };
    cfg.fixes.float64_kinematics = true;
    let list = training_list(&common::scenarios(), TrainingScenarios::RecordedAndMirrored);
    let n = list.len() / 2;
    assert_eq!(n, 195);
    assert!(list[..n].iter().all(|s| !s.mirrored) && list[n..].iter().all(|s| s.mirrored));
    let mut env = CrowdEnv::new(cfg, list, None).unwrap();
    let mut planner = GoalSeek { speed_fraction: 0.8 };
    let mut outcomes = std::collections::HashMap::new();
    for i in 0..n {
        let a = run_episode(&mut env, &mut planner, i, |_| {});
        let b = run_episode(&mut env, &mut planner, n + i, |_| {});
        let at = format!("scenario {}", a.scenario);
        assert_eq!(b.scenario, a.scenario, "{at}");
        assert_eq!((b.outcome, b.steps), (a.outcome, a.steps), "{at}");
        close(&format!("{at} path length"), b.path_length_m, a.path_length_m, 1e-4, 0.0);
        // The mirrored tracks are rounded to float32 (≈ 1e-5 m), and the danger penalty's slope
        // of 40 per metre turns that into ≈ 1e-3 of return in an episode that intrudes.
        close(&format!("{at} return"), b.episode_reward, a.episode_reward, 2e-3, 0.0);
        assert_eq!(b.intrusions.len(), a.intrusions.len(), "{at}");

        *outcomes.entry(format!("{:?}", a.outcome)).or_insert(0) += 1;
    }
    // Not a vacuous match: the scenes end in more than one way.
    assert!(outcomes.len() >= 2, "{outcomes:?}");
}

/// Every reward and observation feature the RL-driven env produces on the data lies within
/// `reward_bound()` and `OBSERVATION_BOUND`, for drivers that push each term to its extreme (full
/// speed, full turns, reversing, a seeded random walk), with and without the prediction reward.
#[test]
fn rewards_and_observations_stay_within_the_admission_bounds() {
    let truth = EnvConfig { prediction: PredictionMode::Truth, ..EnvConfig::default() };
    let sd_truth =
        EnvConfig { reward: crowdnav_env::config::RewardConfig { danger_penalty: DangerPenalty::SpeedDependent, ..truth.reward.clone() }, ..truth.clone() };
    let mut largest = 0.0f64;
    for cfg in [EnvConfig::default(), sd_truth] {
        let bound = cfg.reward_bound();
        let mut env = CrowdEnv::new(cfg.clone(), scenario_list(&common::scenarios(), None), None).unwrap();
        let mut rng = 0x9e37_79b9_7f4a_7c15u64;
        for driver in 0..4 {
            for i in 0..env.scenarios().len() {
                env.reset(i);
                for step in 0.. {
                    rng ^= rng << 13;
                    rng ^= rng >> 7;
                    rng ^= rng << 17;
                    let u = |bits: u64| (bits % 2001) as f32 / 1000.0 - 1.0;
                    let action = match driver {
                        0 => [1.0, 0.0],
                        1 => [1.0, if step % 8 < 4 { 1.0 } else { -1.0 }],
                        2 => [-1.0, 1.0],
                        _ => [u(rng), u(rng >> 20)],
                    };
                    let t = env.step(action);
                    assert!(t.reward.abs() <= bound, "scenario {i}, driver {driver}: reward {} beyond the bound {bound}", t.reward);
                    largest = largest.max(t.reward.abs());
                    let o = env.observation();
                    for &x in o.robot_node.iter().chain(&o.temporal_edges).chain(&o.spatial_edges) {
                        assert!(x.abs() < OBSERVATION_BOUND, "scenario {i}: observation feature {x}");
                    }
                    if t.done {
                        assert!(env.steps() <= MAX_EPISODE_FRAMES);
                        break;
                    }
                }
            }
        }
    }
    // A bound far above every reward would let a poisoner through unnoticed: it is not vacuous.
    assert!(largest >= 20.0, "largest |reward| seen {largest}");
}
