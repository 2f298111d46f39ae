//! End-to-end: `crowdnav train` with real actor processes over real zenoh on loopback.

use std::path::Path;
use std::process::Command;

use crate::common::{data_dir, metrics, temp_dir};

fn config(dir: &Path, name: &str, actors: usize) -> std::path::PathBuf {
    crate::common::config(dir, name, actors, "checkpoint_every = 2")
}

fn train(config: &Path, run_dir: &Path, steps: u64, resume: bool) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_crowdnav"));
    cmd.args(["train", "--quiet", "--config"]).arg(config).arg("--run-dir").arg(run_dir).args(["--steps", &steps.to_string()]);
    if resume {
        cmd.arg("--resume");
    }
    let out = cmd.env("CROWDNAV_DATA_DIR", data_dir()).env("CROWDNAV_LOG", "warn").output().unwrap();
    let logs: String = std::fs::read_dir(run_dir.join("logs"))
        .map(|d| d.flatten().map(|e| std::fs::read_to_string(e.path()).unwrap_or_default()).collect())
        .unwrap_or_default();
    assert!(out.status.success(), "train failed:\n{}\nactor logs:\n{logs}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn two_actors_train_checkpoint_and_resume() {
    let dir = temp_dir("two");
    let cfg = config(&dir, "e2e", 2);
    let run = dir.join("run");
    // 3 updates of 2 actors × 2 envs × 8 steps = 32 env steps each.
    train(&cfg, &run, 96, false);
    let m = metrics(&run);
    assert_eq!(m.len(), 3);
    for (i, line) in m.iter().enumerate() {
        // Version k+1 is trained on chunks collected with version k: the actors applied every
        // new version (sync mode admits the current version only).
        assert_eq!(line["version"], i as u64 + 1);
        assert_eq!(line["env_steps"], 32 * (i as u64 + 1));
        assert_eq!(line["rejected"], 0);
        assert!(line["policy_loss"].as_f64().unwrap().is_finite());
        assert_eq!(line["samples"], 32);
    }
    // Checkpoints at version 2 (every 2 updates) and at exit (3); `latest` names the newest.
    let latest = std::fs::read_to_string(run.join("checkpoints/latest")).unwrap();
    assert_eq!(latest.trim(), "00000003");
    let manifest: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(run.join("checkpoints/00000003/manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["counters"]["version"], 3);
    assert_eq!(manifest["counters"]["env_steps"], 96);
    assert_eq!(manifest["network"], "fast");
    assert!(run.join("checkpoints/00000002/model.bpk").is_file());

    // Resume continues the counters (and the optimizer state) from the checkpoint.
    train(&cfg, &run, 160, true);
    let m = metrics(&run);
    assert_eq!(m.len(), 5);
    assert_eq!(m[3]["version"], 4);
    assert_eq!(m[3]["env_steps"], 128);
    assert_eq!(m[4]["env_steps"], 160);
    assert_eq!(std::fs::read_to_string(run.join("checkpoints/latest")).unwrap().trim(), "00000005");

    // The trained checkpoint drives the evaluation (deterministic mean action), with the JSON
    // every planner prints.
    let out = Command::new(env!("CARGO_BIN_EXE_crowdnav"))
        .args(["eval", "--planner", "policy", "--split", "validation", "--format", "json", "--checkpoint"])
        .arg(&run)
        .env("CROWDNAV_DATA_DIR", data_dir())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(s["planner"], "policy");
    assert_eq!(s["episodes"], 48);
    let rates = ["success_rate", "collision_rate", "timeout_rate"].iter().map(|k| s[k].as_f64().unwrap()).sum::<f64>();
    assert!((rates - 1.0).abs() < 1e-9);
    let bad = Command::new(env!("CARGO_BIN_EXE_crowdnav"))
        .args(["eval", "--planner", "policy", "--checkpoint"])
        .arg(dir.join("nowhere"))
        .env("CROWDNAV_DATA_DIR", data_dir())
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("no checkpoint there"));

    // `validate` evaluates every checkpoint once (the newest gives what `eval` gave), and a
    // second pass finds nothing new.
    let validate = || {
        let out = Command::new(env!("CARGO_BIN_EXE_crowdnav"))
            .args(["validate", "--every", "2", "--format", "json"])
            .arg(&run)
            .env("CROWDNAV_DATA_DIR", data_dir())
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    };
    validate();
    let rows: Vec<serde_json::Value> =
        std::fs::read_to_string(run.join("validation.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    // Checkpoints 2, 3, 4, 5: every second one by version order (2, 4) plus the newest.
    assert_eq!(rows.iter().map(|r| r["version"].as_u64().unwrap()).collect::<Vec<_>>(), vec![2, 4, 5]);
    assert_eq!(rows[2]["env_steps"], 160);
    assert_eq!(rows[2]["episodes"], 48);
    assert_eq!(rows[2]["success_rate"], s["success_rate"]);
    assert_eq!(rows[2]["collision_rate"], s["collision_rate"]);
    validate();
    assert_eq!(std::fs::read_to_string(run.join("validation.jsonl")).unwrap().lines().count(), 3);

    // The learning curves render.
    let out = Command::new(env!("CARGO_BIN_EXE_crowdnav")).arg("plot").arg(&run).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(run.join("learning_curves.png").is_file());
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn same_seed_gives_identical_losses_with_one_actor_and_with_two() {
    // With two actors the chunks of an update arrive in either order; the update must not care.
    let run_once = |tag: &str, actors: usize, steps: u64| {
        let dir = temp_dir(tag);
        let cfg = config(&dir, tag, actors);
        let run = dir.join("run");
        train(&cfg, &run, steps, false);
        let m = metrics(&run);
        std::fs::remove_dir_all(dir).ok();
        m.iter().map(|l| (l["policy_loss"].as_f64().unwrap(), l["value_loss"].as_f64().unwrap())).collect::<Vec<_>>()
    };
    let a = run_once("det-a", 1, 32);
    assert_eq!(a.len(), 2);
    assert_eq!(a, run_once("det-b", 1, 32));
    let two = run_once("det-2a", 2, 32 * 4);
    assert_eq!(two.len(), 4);
    assert_eq!(two, run_once("det-2b", 2, 32 * 4));
}

#[test]
fn async_mode_trains_on_lagged_chunks_and_reports_the_lag() {
    let dir = temp_dir("async");
    let cfg = crate::common::config(&dir, "async", 2, "checkpoint_every = 100\nmax_policy_lag = 2");
    let run = dir.join("run");
    train(&cfg, &run, 32 * 6, false);
    let m = metrics(&run);
    assert!(m.len() >= 6, "{m:?}");
    for (i, line) in m.iter().enumerate() {
        assert_eq!(line["version"], i as u64 + 1);
        // Actors outpace this learner: what lags too far is refused as stale, nothing else.
        let rejects = line["rejects"].as_object().unwrap();
        assert!(rejects.keys().all(|k| k == "stale"), "{line}");
        assert!(line["policy_lag_max"].as_u64().unwrap() <= 2, "{line}");
        let lag = line["policy_lag_mean"].as_f64().unwrap();
        assert!((0.0..=2.0).contains(&lag), "{line}");
        assert!(line["policy_loss"].as_f64().unwrap().is_finite() && line["value_loss"].as_f64().unwrap().is_finite());
    }
    std::fs::remove_dir_all(dir).ok();
}
