//! Faults, each with real processes over real zenoh on loopback: an actor killed with SIGKILL
//! and restarted, the learner killed with SIGKILL and resumed, and the learner dying in the
//! middle of a checkpoint write.

use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

use crate::common::{Proc, config, free_port, metrics, temp_dir, wait_until};

const LIMIT: Duration = Duration::from_secs(180);

fn learner(cfg: &Path, run: &Path, port: u16, resume: bool, log: &str) -> Proc {
    let listen = format!("tcp/127.0.0.1:{port}");
    let mut args = vec!["learner", "--config", cfg.to_str().unwrap(), "--run-dir", run.to_str().unwrap(), "--listen", &listen];
    if resume {
        args.push("--resume");
    }
    Proc::start(&args, run.parent().unwrap().join(log))
}

fn actor(cfg: &Path, port: u16, index: usize, log: &str) -> Proc {
    let (id, idx, connect) = (format!("actor-{index}"), index.to_string(), format!("tcp/127.0.0.1:{port}"));
    let dir = cfg.parent().unwrap();
    Proc::start(&["actor", "--config", cfg.to_str().unwrap(), "--connect", &connect, "--actor-id", &id, "--index", &idx], dir.join(log))
}

fn last_version(run: &Path) -> u64 {
    metrics(run).last().and_then(|l| l["version"].as_u64()).unwrap_or(0)
}

fn logs(procs: &[&Proc]) -> String {
    procs.iter().map(|p| format!("--- {}\n{}", p.log.display(), p.log_text())).collect()
}

#[test]
fn a_killed_actor_is_replaced_and_training_goes_on() {
    let dir = temp_dir("kill-actor");
    let cfg = config(&dir, "kill-actor", 2, "checkpoint_every = 100\nstall_warn_s = 1.5");
    let run = dir.join("run");
    let port = free_port();
    let mut l = learner(&cfg, &run, port, false, "learner.log");
    let a0 = actor(&cfg, port, 0, "actor-0.log");
    let mut a1 = actor(&cfg, port, 1, "actor-1.log");
    wait_until(LIMIT, "two updates", || last_version(&run) >= 2, || logs(&[&l, &a0, &a1]));

    a1.kill();
    let at_kill = last_version(&run);
    // Without its second actor a sync-mode learner cannot complete a batch, and says whom it
    // misses.
    std::thread::sleep(Duration::from_secs(2));
    assert!(last_version(&run) <= at_kill + 1, "updates went on without actor-1");
    wait_until(
        Duration::from_secs(20),
        "the stall warning",
        || l.log_text().contains("nothing queued from the known actor(s) [\"actor-1\"]"),
        || logs(&[&l, &a0, &a1]),
    );

    // The restarted actor (same id, new incarnation) fetches the current weights and rejoins.
    let a1 = actor(&cfg, port, 1, "actor-1-restarted.log");
    wait_until(LIMIT, "three more updates", || last_version(&run) >= at_kill + 3, || logs(&[&l, &a0, &a1]));
    assert!(a1.log_text().contains("got policy version"), "{}", a1.log_text());
    assert!(l.terminate(Duration::from_secs(60)), "learner did not stop cleanly:\n{}", l.log_text());

    // Every update had a full batch of one version, and the versions went up one at a time.
    let m = metrics(&run);
    for (i, line) in m.iter().enumerate() {
        assert_eq!(line["version"], i as u64 + 1);
        assert_eq!(line["samples"], 32, "{line}");
        assert_eq!(line["rejected"], 0, "{line}");
    }
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn a_killed_learner_resumes_from_its_checkpoint_and_the_actors_reconnect() {
    let dir = temp_dir("kill-learner");
    let cfg = config(&dir, "kill-learner", 1, "checkpoint_every = 1");
    let run = dir.join("run");
    let port = free_port();
    let mut l = learner(&cfg, &run, port, false, "learner.log");
    let a0 = actor(&cfg, port, 0, "actor-0.log");
    wait_until(LIMIT, "three updates", || last_version(&run) >= 3, || logs(&[&l, &a0]));
    l.kill();
    let ckpt = crowdnav_checkpoint_manifest(&run);
    let (version, env_steps) = (ckpt["counters"]["version"].as_u64().unwrap(), ckpt["counters"]["env_steps"].as_u64().unwrap());
    // The checkpoint of an update is written right after its metrics line: at most one behind.
    assert!(version >= 2, "{ckpt}");
    let before = metrics(&run).len();

    // Same port, same actor process: it reconnects and follows the new learner incarnation,
    // whose versions restart at the checkpoint's.
    let mut l = learner(&cfg, &run, port, true, "learner-resumed.log");
    wait_until(LIMIT, "two updates after the resume", || metrics(&run).len() >= before + 2, || logs(&[&l, &a0]));
    assert!(l.log_text().contains("resuming from"), "{}", l.log_text());
    assert!(l.terminate(Duration::from_secs(60)), "resumed learner did not stop cleanly:\n{}", l.log_text());

    let m = metrics(&run);
    let first = &m[before];
    // The counters continue from the checkpoint (a metrics line written after it but before
    // the kill is simply superseded).
    assert_eq!(first["version"], version + 1, "{first}");
    assert_eq!(first["env_steps"], env_steps + 16, "{first}");
    assert!(first["policy_loss"].as_f64().unwrap().is_finite());
    std::fs::remove_dir_all(dir).ok();
}

/// The manifest `checkpoints/latest` points at, checked for completeness by `crowdnav`'s reader.
fn crowdnav_checkpoint_manifest(run: &Path) -> serde_json::Value {
    let latest = std::fs::read_to_string(run.join("checkpoints/latest")).unwrap();
    let dir = run.join("checkpoints").join(latest.trim());
    serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap()
}

#[test]
fn a_learner_killed_while_writing_a_checkpoint_leaves_the_previous_one() {
    let dir = temp_dir("kill-ckpt");
    let cfg = config(&dir, "kill-ckpt", 1, "checkpoint_every = 1");
    let run = dir.join("run");
    let port = free_port();
    // The learner aborts (as a kill would) at its third checkpoint commit: the files of
    // version 3 are written and synced, nothing is renamed yet.
    let mut l = {
        let listen = format!("tcp/127.0.0.1:{port}");
        let args = ["learner", "--config", cfg.to_str().unwrap(), "--run-dir", run.to_str().unwrap(), "--listen", &listen];
        Proc::start_with_env(&args, dir.join("learner.log"), &[("CROWDNAV_FAILPOINT", "checkpoint-commit:3")])
    };
    let a0 = actor(&cfg, port, 0, "actor-0.log");
    let status = l.wait(LIMIT).unwrap_or_else(|| panic!("the learner did not hit its failpoint\n{}", logs(&[&l, &a0])));
    assert!(!status.success());
    assert!(l.log_text().contains("aborting at checkpoint-commit"), "{}", l.log_text());

    let root = run.join("checkpoints");
    assert_eq!(std::fs::read_to_string(root.join("latest")).unwrap().trim(), "00000002");
    let partial: Vec<_> = std::fs::read_dir(&root).unwrap().flatten().filter(|e| e.file_name().to_string_lossy().starts_with(".tmp-")).collect();
    assert_eq!(partial.len(), 1, "the interrupted write is left as a temporary directory");
    assert!(!root.join("00000003").exists());
    let c = crowdnav_learner::checkpoint::load(&run).expect("the previous checkpoint is intact (sha256 verified)");
    assert_eq!(c.manifest.counters.version, 2);

    // Resuming continues from version 2 and clears the leftover.
    let mut l = learner(&cfg, &run, port, true, "learner-resumed.log");
    wait_until(LIMIT, "a checkpoint after the resume", || crowdnav_learner::checkpoint::latest_version(&root) >= Some(4), || logs(&[&l, &a0]));
    assert!(l.log_text().contains("removed 1 partial checkpoint"), "{}", l.log_text());
    assert!(l.terminate(Duration::from_secs(60)), "{}", l.log_text());
    let m = metrics(&run);
    let resumed = m.iter().position(|x| x["version"] == 3 && x["env_steps"] == 48).expect("version 3 trained again after the resume");
    assert!(resumed >= 2);
    std::fs::remove_dir_all(dir).ok();
}

/// The pids `crowdnav train` logged for its actors ("started actor-0 (pid N)").
fn actor_pids(log: &str) -> Vec<i32> {
    log.lines().filter_map(|l| l.split("(pid ").nth(1)?.split(')').next()?.parse().ok()).collect()
}

fn alive(pid: i32) -> bool {
    // Signal 0 checks existence; a zombie (exited, not yet reaped by init) counts as gone.
    let zombie = std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| s.rsplit(')').next().is_some_and(|r| r.trim_start().starts_with('Z')));
    // SAFETY: signal 0 only checks that the pid exists.
    let exists = unsafe { libc::kill(pid, 0) } == 0;
    exists && !zombie
}

#[test]
fn actors_die_with_a_killed_train_process_instead_of_living_on_as_orphans() {
    let dir = temp_dir("orphans");
    let cfg = config(&dir, "orphans", 2, "checkpoint_every = 100");
    let run = dir.join("run");
    let mut train = Proc::start(&["train", "--config", cfg.to_str().unwrap(), "--run-dir", run.to_str().unwrap(), "--quiet"], dir.join("train.log"));
    wait_until(LIMIT, "one update", || last_version(&run) >= 1, || logs(&[&train]));
    let pids = actor_pids(&train.log_text());
    assert_eq!(pids.len(), 2, "{}", train.log_text());
    assert!(pids.iter().all(|&p| alive(p)));
    train.kill();
    wait_until(Duration::from_secs(20), "both actors to exit", || pids.iter().all(|&p| !alive(p)), || logs(&[&train]));
    std::fs::remove_dir_all(dir).ok();
}

/// A zenoh peer that joins the learner at `port`, listens on a loopback port of its own and
/// gossips: what any local process could start.
async fn stranger(port: u16) -> crowdnav_transport::zenoh::Session {
    let zc = crowdnav_transport::ZenohConfig {
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        listen: vec![format!("tcp/127.0.0.1:{}", free_port())],
        shared_memory: false,
        gossip: true,
        ..Default::default()
    };
    crowdnav_transport::open(&zc).await.unwrap()
}

/// A stranger on the network (a plain zenoh peer of the learner, no key) sends what the issue
/// saw stop a run: `stop` on the control key, and a weights version whose SHA-256 is right but
/// whose blob is junk. With the run's key set (as `config` does), control messages and weights
/// must carry its MAC: neither stops anything.
#[test]
fn a_strangers_stop_and_junk_weights_stop_nothing() {
    use crowdnav_proto::Message;
    let dir = temp_dir("strangers");
    let cfg = config(&dir, "strangers", 1, "checkpoint_every = 100");
    // Gossip on (off by default; see the next test), so that the stranger reaches the actor.
    std::fs::OpenOptions::new().append(true).open(&cfg).unwrap().write_all(b"gossip = true\n").unwrap();
    let run = dir.join("run");
    let port = free_port();
    let l = learner(&cfg, &run, port, false, "learner.log");
    let mut a0 = actor(&cfg, port, 0, "actor-0.log");
    wait_until(LIMIT, "two updates", || last_version(&run) >= 2, || logs(&[&l, &a0]));
    let keys = crowdnav_transport::Keys::new(&format!("strangers-{}", std::process::id())).unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        // A listening peer: gossip (on in this run) brings the actor to it.
        let s = stranger(port).await;
        let junk = vec![7u8; 4096];
        for _ in 0..10 {
            tokio::time::sleep(Duration::from_millis(500)).await;
            s.put(keys.control(), "stop").await.unwrap();
            for c in crowdnav_proto::split_weights(1_000_000, &junk, crowdnav_transport::WEIGHT_CHUNK_BYTES, crowdnav_proto::Integrity::Sha256) {
                s.put(keys.weights(), c.encode_to_vec()).await.unwrap();
            }
        }
        s.close().await.unwrap();
    });
    let at = last_version(&run);
    wait_until(LIMIT, "three more updates", || last_version(&run) >= at + 3, || logs(&[&l, &a0]));
    assert!(a0.wait(Duration::from_millis(10)).is_none(), "the actor exited:\n{}", a0.log_text());
    let log = a0.log_text();
    assert!(log.contains("refused a control message") && log.contains("unsigned"), "{log}");
    assert!(log.contains("version 1000000: not sealed with the run's key"), "{log}");
    std::fs::remove_dir_all(dir).ok();
}

/// With gossip off (the default) an actor connects to the endpoints it is given, not to a
/// listening stranger that joined the learner: the stranger hears none of its rollouts and cannot
/// reach it with a message (a peer does not relay for another).
#[test]
fn with_gossip_off_an_actor_never_connects_to_a_stranger() {
    let dir = temp_dir("no-gossip");
    let cfg = config(&dir, "no-gossip", 1, "checkpoint_every = 100");
    let run = dir.join("run");
    let port = free_port();
    let l = learner(&cfg, &run, port, false, "learner.log");
    let a0 = actor(&cfg, port, 0, "actor-0.log");
    wait_until(LIMIT, "two updates", || last_version(&run) >= 2, || logs(&[&l, &a0]));
    let keys = crowdnav_transport::Keys::new(&format!("no-gossip-{}", std::process::id())).unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (heard, at) = rt.block_on(async {
        let s = stranger(port).await;
        let rollouts = s.declare_subscriber(keys.all_rollouts()).await.unwrap();
        let at = last_version(&run);
        let (mut heard, deadline) = (0, Instant::now() + LIMIT);
        while last_version(&run) < at + 3 && Instant::now() < deadline {
            if let Ok(Ok(_)) = tokio::time::timeout(Duration::from_millis(200), rollouts.recv_async()).await {
                heard += 1;
            }
            s.put(keys.control(), "stop").await.unwrap();
        }
        s.close().await.unwrap();
        (heard, at)
    });
    assert!(last_version(&run) >= at + 3, "training stalled:\n{}", logs(&[&l, &a0]));
    assert_eq!(heard, 0, "a stranger heard the actor's rollouts");
    let log = a0.log_text();
    assert!(!log.contains("refused a control message"), "a stranger's message reached the actor:\n{log}");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn train_restarts_a_killed_actor_and_training_goes_on() {
    let dir = temp_dir("supervise");
    let cfg = config(&dir, "supervise", 2, "checkpoint_every = 100");
    let run = dir.join("run");
    let train = Proc::start(&["train", "--config", cfg.to_str().unwrap(), "--run-dir", run.to_str().unwrap(), "--quiet"], dir.join("train.log"));
    wait_until(LIMIT, "two updates", || last_version(&run) >= 2, || logs(&[&train]));
    let pids = actor_pids(&train.log_text());
    // SAFETY: kill(2) on an actor pid that `train` logged (its child, alive: it sends chunks).
    unsafe { libc::kill(pids[1], libc::SIGKILL) };
    let at_kill = last_version(&run);
    wait_until(LIMIT, "the restart", || actor_pids(&train.log_text()).len() == 3, || logs(&[&train]));
    wait_until(LIMIT, "three more updates", || last_version(&run) >= at_kill + 3, || logs(&[&train]));
    let log = train.log_text();
    assert!(log.contains("actor-1 exited with signal: 9") && log.contains("restarting it in 1s (1 of 5)"), "{log}");
    assert!(std::fs::read_to_string(run.join("logs/actor-1.restart-1.log")).unwrap().contains("got policy version"));
    std::fs::remove_dir_all(dir).ok();
}

/// With every actor dead for good the learner would wait for rollouts forever (an experiment
/// runner behind it too): `train` stops it, keeps what it trained, and fails naming the logs.
#[test]
fn train_stops_with_an_error_once_every_actor_is_dead_for_good() {
    let dir = temp_dir("abandoned");
    let cfg = config(&dir, "abandoned", 2, "checkpoint_every = 100");
    let text = std::fs::read_to_string(&cfg).unwrap().replace("[actor]\n", "[actor]\nrestart_limit = 0\n");
    std::fs::write(&cfg, text).unwrap();
    let run = dir.join("run");
    let mut train = Proc::start(&["train", "--config", cfg.to_str().unwrap(), "--run-dir", run.to_str().unwrap(), "--quiet"], dir.join("train.log"));
    wait_until(LIMIT, "two updates", || last_version(&run) >= 2, || logs(&[&train]));
    for pid in actor_pids(&train.log_text()) {
        // SAFETY: kill(2) on an actor pid that `train` logged (its child, alive: it sends chunks).
        unsafe { libc::kill(pid, libc::SIGKILL) };
    }
    let status = train.wait(LIMIT).unwrap_or_else(|| panic!("train kept waiting without actors:\n{}", train.log_text()));
    let log = train.log_text();
    assert!(!status.success(), "{log}");
    assert!(log.contains("every actor died with no restarts left (`actor.restart_limit` = 0)") && log.contains("`--resume` continues it"), "{log}");
    let kept = std::fs::read_dir(run.join("checkpoints")).map(|d| d.count()).unwrap_or(0);
    assert!(kept >= 1, "no checkpoint kept what it trained:\n{log}");
    std::fs::remove_dir_all(dir).ok();
}
