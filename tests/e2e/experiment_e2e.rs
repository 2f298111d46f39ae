//! End-to-end: `crowdnav experiment run` trains, validates, selects and tests every seed, one at a
//! time or several at once, with the same results either way.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use crate::common::{data_dir, metrics, temp_dir};

/// A two-seed experiment of two tiny updates each (1 actor × 2 envs × 8 steps), its results and
/// run directories under `dir/<tag>`.
fn experiment(dir: &Path, tag: &str) -> PathBuf {
    let cfg = crate::common::config(dir, "exp", 1, "checkpoint_every = 1");
    let path = dir.join(format!("{tag}.toml"));
    let (results, runs) = (dir.join(tag).join("results"), dir.join(tag).join("runs"));
    std::fs::write(
        &path,
        format!(
            "[experiment]\nname = \"e2e-{tag}-{pid}\"\nseeds = [1, 2]\ntotal_env_steps = 32\nresults_dir = {results:?}\nruns_dir = {runs:?}\n\n\
             [[run]]\nname = \"tiny\"\nconfig = {cfg:?}\n",
            pid = std::process::id()
        ),
    )
    .unwrap();
    path
}

fn run(file: &Path, jobs: &str) -> Output {
    let out = Command::new(env!("CARGO_BIN_EXE_crowdnav"))
        .args(["experiment", "run"])
        .arg(file)
        .args(["--jobs", jobs])
        .env("CROWDNAV_DATA_DIR", data_dir())
        .env("CROWDNAV_LOG", "info")
        .output()
        .unwrap();
    assert!(out.status.success(), "experiment run --jobs {jobs} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    out
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

#[test]
fn seeds_run_at_once_give_the_results_they_give_one_at_a_time_and_finished_seeds_are_skipped() {
    let dir = temp_dir("experiment");
    let (one, two) = (experiment(&dir, "one"), experiment(&dir, "two"));
    run(&one, "1");
    run(&two, "2");
    for seed in [1, 2] {
        let seed_dir = |tag: &str, what: &str| dir.join(tag).join(what).join("tiny").join(format!("seed-{seed}"));
        let (a, b) = (json(&seed_dir("one", "results").join("test.json")), json(&seed_dir("two", "results").join("test.json")));
        assert_eq!(a["seed"], seed);
        // The chosen checkpoint: one of the two updates of 16 env steps.
        let version = a["version"].as_u64().unwrap();
        assert!((1..=2).contains(&version) && a["env_steps"] == 16 * version, "{a}");
        // Sync training is reproducible: the same checkpoints, validation rows, choice and test
        // episodes whether the other seed trained before or beside it (step times aside).
        for key in ["/version", "/selection/validation", "/summary/success_rate", "/summary/collision_rate", "/summary/nav_time_s", "/summary/collision_cases"]
        {
            assert_eq!(a.pointer(key), b.pointer(key), "seed {seed}: {key} differs");
        }
        let read = |tag: &str, file: &str| std::fs::read_to_string(seed_dir(tag, "results").join(file)).unwrap();
        assert_eq!(read("one", "validation.jsonl"), read("two", "validation.jsonl"), "seed {seed}");
        assert_eq!(read("one", "test_episodes.csv").lines().count(), 59, "58 test episodes and a header");
        let losses = |tag: &str| metrics(&seed_dir(tag, "runs")).iter().map(|m| (m["policy_loss"].clone(), m["value_loss"].clone())).collect::<Vec<_>>();
        assert_eq!(losses("one").len(), 2);
        assert_eq!(losses("one"), losses("two"), "seed {seed}: the updates differ");
        assert!(seed_dir("one", "results").join("policy/model.bpk").is_file());
        // Side by side, each training's console goes to its own log instead of the terminal.
        let learner_log = |tag: &str| seed_dir(tag, "runs").join("logs/learner.log");
        assert!(!learner_log("one").exists());
        assert!(std::fs::read_to_string(learner_log("two")).unwrap().contains("learner up"), "seed {seed}: learner.log");
    }

    // A second run finds both seeds finished and trains nothing.
    let again = run(&two, "2");
    let log = String::from_utf8_lossy(&again.stderr);
    assert_eq!(log.matches("finished, skipped").count(), 2, "{log}");
    assert_eq!(metrics(&dir.join("two/runs/tiny/seed-1")).len(), 2);

    let zero = Command::new(env!("CARGO_BIN_EXE_crowdnav")).args(["experiment", "run"]).arg(&two).args(["--jobs", "0"]).output().unwrap();
    assert!(!zero.status.success());
    assert!(String::from_utf8_lossy(&zero.stderr).contains("--jobs"), "{}", String::from_utf8_lossy(&zero.stderr));
}
