//! `crowdnav replay` between the actors and the learner: real processes over zenoh on loopback.

use std::time::Duration;

use crate::common::{Proc, config, free_port, metrics, temp_dir, wait_until};

#[test]
fn a_standalone_replay_service_admits_and_forwards_the_actors_chunks() {
    let dir = temp_dir("replay-service");
    let cfg = config(&dir, "replay-service", 2, "checkpoint_every = 100\nrollouts_from = \"replay\"");
    let (cfg_s, run) = (cfg.to_str().unwrap(), dir.join("run"));
    let (port, replay_port) = (free_port(), free_port());
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let listen = endpoint.clone();
    // zenoh peers do not relay for each other: the actors reach the replay service directly.
    let replay_endpoint = format!("tcp/127.0.0.1:{replay_port}");
    let mut learner = Proc::start(&["learner", "--config", cfg_s, "--run-dir", run.to_str().unwrap(), "--listen", &listen], dir.join("learner.log"));
    let actors: Vec<Proc> = (0..2)
        .map(|i| {
            let (id, idx) = (format!("actor-{i}"), i.to_string());
            let args = ["actor", "--config", cfg_s, "--connect", &endpoint, "--connect", &replay_endpoint, "--actor-id", &id, "--index", &idx];
            Proc::start(&args, dir.join(format!("{id}.log")))
        })
        .collect();
    let logs = |extra: &[&Proc]| actors.iter().chain(std::iter::once(&learner)).chain(extra.iter().copied()).map(|p| p.log_text()).collect::<String>();
    // The learner reads only what a replay service admitted: without one, nothing trains.
    std::thread::sleep(Duration::from_secs(3));
    assert!(metrics(&run).is_empty(), "the learner trained on the actors' own keys\n{}", logs(&[]));

    let mut replay = Proc::start(&["replay", "--config", cfg_s, "--connect", &endpoint, "--listen", &replay_endpoint], dir.join("replay.log"));
    wait_until(Duration::from_secs(180), "three updates through the replay service", || metrics(&run).len() >= 3, || logs(&[&replay]));
    assert!(learner.terminate(Duration::from_secs(60)), "{}", learner.log_text());
    assert!(replay.terminate(Duration::from_secs(30)), "{}", replay.log_text());
    let summary: serde_json::Value = {
        let text = replay.log_text();
        let start = text.find("\n{\n").expect("the replay service prints its counters as JSON") + 1;
        serde_json::Deserializer::from_str(&text[start..]).into_iter().next().unwrap().unwrap()
    };
    assert!(summary["accepted"].as_u64().unwrap() >= 6, "{summary}");
    // An actor that waited for the service re-sent its first chunk: the copy is refused, nothing else.
    assert!(summary["rejected"].as_object().unwrap().keys().all(|k| k == "duplicate"), "{summary}");
    for (i, line) in metrics(&run).iter().enumerate() {
        assert_eq!(line["version"], i as u64 + 1);
        assert_eq!(line["samples"], 32);
        assert_eq!(line["rejected"], 0, "signatures survive the forwarding: {line}");
    }
    std::fs::remove_dir_all(dir).ok();
}
