//! End-to-end over gRPC, with real processes on loopback: a learner serving `[learner]
//! grpc_listen` and two actors with `transport = "grpc"` train; meanwhile `crowdnav status`,
//! `crowdnav checkpoint list|pull` and `crowdnav eval --checkpoint grpc://…` talk to the same
//! server, and a client without the token is refused with a message saying what to do. Chunks
//! and weights are checked with BLAKE3 here (`[run] integrity = "blake3"`).

use std::path::Path;
use std::process::{Command, Output};
use std::time::Duration;

use crate::common::{Proc, data_dir, free_port, metrics, temp_dir, wait_until};

const LIMIT: Duration = Duration::from_secs(180);
const TOKEN: &str = "an-e2e-grpc-token";

/// `crowdnav ARGS` to completion; `token` is passed in `CROWDNAV_GRPC_TOKEN` (never inherited).
fn crowdnav(args: &[&str], token: Option<&str>, cache: &Path) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_crowdnav"));
    cmd.args(args).env("CROWDNAV_DATA_DIR", data_dir()).env("CROWDNAV_LOG", "warn").env("XDG_CACHE_HOME", cache).env_remove("CROWDNAV_GRPC_TOKEN");
    if let Some(t) = token {
        cmd.env("CROWDNAV_GRPC_TOKEN", t);
    }
    cmd.output().unwrap()
}

fn ok_json(args: &[&str], cache: &Path) -> serde_json::Value {
    let out = crowdnav(args, Some(TOKEN), cache);
    assert!(out.status.success(), "crowdnav {args:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("crowdnav {args:?}: not JSON ({e}):\n{}", String::from_utf8_lossy(&out.stdout)))
}

fn logs(procs: &[&Proc]) -> String {
    procs.iter().map(|p| format!("--- {}\n{}", p.log.display(), p.log_text())).collect()
}

#[test]
fn actors_train_over_grpc_and_the_cli_lists_pulls_and_evaluates_its_checkpoints() {
    let dir = temp_dir("grpc");
    let token = dir.join("token");
    std::fs::write(&token, format!("{TOKEN}\n")).unwrap();
    let (grpc_port, zenoh_port) = (free_port(), free_port());
    let url = format!("http://127.0.0.1:{grpc_port}");
    let learner_section = format!("checkpoint_every = 2\ngrpc_listen = \"127.0.0.1:{grpc_port}\"\ngrpc_token_file = {token:?}");
    let cfg = crate::common::config(&dir, "grpc", 2, &learner_section);
    // The actors' side of the same file: the transport, the learner's URL and the token. And
    // keyed BLAKE3 / BLAKE3 for chunk MACs and weights digests (the zenoh tests keep SHA-256):
    // nothing rejected below shows both sides agree.
    let text = std::fs::read_to_string(&cfg).unwrap();
    let actor_section = format!("[actor]\ntransport = \"grpc\"\nlearner_url = \"{url}\"\ngrpc_token_file = {token:?}\n");
    let text = text.replacen("[actor]\n", &actor_section, 1).replacen("[run]\n", "[run]\nintegrity = \"blake3\"\n", 1);
    std::fs::write(&cfg, text).unwrap();
    let (cfg_s, run) = (cfg.to_str().unwrap(), dir.join("run"));
    let zenoh_listen = format!("tcp/127.0.0.1:{zenoh_port}");

    let t0 = std::time::Instant::now();
    let mut learner = Proc::start(&["learner", "--config", cfg_s, "--run-dir", run.to_str().unwrap(), "--listen", &zenoh_listen], dir.join("learner.log"));
    // One actor from the config alone, one told the URL on the command line.
    let a0 = Proc::start(&["actor", "--config", cfg_s, "--actor-id", "actor-0", "--index", "0"], dir.join("actor-0.log"));
    let a1 = Proc::start(&["actor", "--config", cfg_s, "--learner-url", &url, "--actor-id", "actor-1", "--index", "1"], dir.join("actor-1.log"));
    let version = || metrics(&run).last().and_then(|l| l["version"].as_u64()).unwrap_or(0);
    wait_until(LIMIT, "three updates over gRPC", || version() >= 3, || logs(&[&learner, &a0, &a1]));
    eprintln!("3 updates after {:.1} s", t0.elapsed().as_secs_f64());
    assert!(learner.log_text().contains(&format!("learner gRPC server at {url}")), "{}", learner.log_text());

    // The learner's status: its version, both actors, nothing rejected.
    let s = ok_json(&["status", "--server", &url, "--format", "json"], &dir);
    assert!(s["version"].as_u64().unwrap() >= 3, "{s}");
    let mut actors: Vec<&str> = s["actors"].as_array().unwrap().iter().map(|a| a["actor_id"].as_str().unwrap()).collect();
    actors.sort();
    assert_eq!(actors, ["actor-0", "actor-1"], "{s}");
    assert!(s["actors"].as_array().unwrap().iter().all(|a| a["accepted"].as_u64().unwrap() >= 3 && a["rejected"].as_object().unwrap().is_empty()), "{s}");
    assert!(s["env_steps_per_s"].as_f64().unwrap() > 0.0, "{s}");

    // Its checkpoints (every 2 updates), and one pulled, verified and evaluated.
    let list = ok_json(&["checkpoint", "list", "--server", &url, "--format", "json"], &dir);
    let versions: Vec<u64> = list["checkpoints"].as_array().unwrap().iter().map(|c| c["version"].as_u64().unwrap()).collect();
    assert!(versions.contains(&2), "{list}");
    assert_eq!(list["latest"].as_u64(), versions.last().copied(), "{list}");
    let out_root = dir.join("pulled");
    let out = crowdnav(&["checkpoint", "pull", "--server", &url, "--version", "2", "--out", out_root.to_str().unwrap()], Some(TOKEN), &dir);
    assert!(out.status.success(), "pull failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let pulled = String::from_utf8(out.stdout).unwrap().trim().to_string();
    assert_eq!(Path::new(&pulled), out_root.join("00000002"));
    let eval = ok_json(&["eval", "--planner", "policy", "--checkpoint", &pulled, "--split", "validation", "--format", "json"], &dir);
    assert_eq!((eval["planner"].as_str(), eval["episodes"].as_u64()), (Some("policy"), Some(48)), "{eval}");
    // The same straight from the server, through the cache (XDG_CACHE_HOME = dir).
    let remote = format!("grpc://127.0.0.1:{grpc_port}/2");
    let eval_remote = ok_json(&["eval", "--planner", "policy", "--checkpoint", &remote, "--split", "validation", "--format", "json"], &dir);
    assert_eq!(eval_remote["success_rate"], eval["success_rate"], "{eval_remote}");
    assert!(dir.join(format!("crowdnav/checkpoints/127.0.0.1_{grpc_port}/00000002/manifest.json")).is_file());

    // Without the token: refused, saying how to pass one.
    let out = crowdnav(&["checkpoint", "list", "--server", &url], None, &dir);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("requires a bearer token") && err.contains("--token-file"), "{err}");

    assert!(learner.terminate(Duration::from_secs(60)), "learner did not stop cleanly:\n{}", learner.log_text());
    // Sync mode over gRPC: full batches of one version, versions one at a time, nothing rejected.
    for (i, line) in metrics(&run).iter().enumerate() {
        assert_eq!(line["version"], i as u64 + 1, "{line}");
        assert_eq!(line["samples"], 32, "{line}");
        assert_eq!(line["rejected"], 0, "{line}");
    }
    eprintln!("done after {:.1} s", t0.elapsed().as_secs_f64());
    drop((a0, a1));
    std::fs::remove_dir_all(dir).ok();
}
