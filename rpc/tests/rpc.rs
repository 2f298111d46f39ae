//! The gRPC services end to end on 127.0.0.1 (ephemeral ports): real servers, real clients.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use crowdnav_checkpoint::{Counters, Manifest};
use crowdnav_rpc::pb::rollout_service_client::RolloutServiceClient;
use crowdnav_rpc::{Backoff, ClientOptions, SendError, ServerConfig, ServerHandle, ServerTls, Services, StatusSnapshot};
use prost::bytes::Bytes;
use tonic::Code;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

const WAIT: Duration = Duration::from_secs(10);

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("crowdnav-rpc-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn manifest(version: u64) -> Manifest {
    Manifest {
        format: crowdnav_checkpoint::FORMAT,
        counters: Counters { version, env_steps: version * 480, episodes: version + 1 },
        network: "fast".into(),
        spatial_width: 2,
        config_toml: "[run]\n".into(),
        policy: None,
        files: vec![],
        created_unix_s: 1_700_000_000 + version,
    }
}

/// A model big enough to take several 1 MiB chunks, different per version.
fn model(version: u64) -> Vec<u8> {
    (0..2_600_000u64).map(|i| (i.wrapping_mul(31).wrapping_add(version * 7) % 251) as u8).collect()
}

fn write(run: &Path, version: u64) -> PathBuf {
    crowdnav_checkpoint::write(run, manifest(version), &model(version), format!("optim-{version}").as_bytes()).unwrap()
}

fn local() -> ServerConfig {
    ServerConfig { watch_interval: Duration::from_millis(50), ..ServerConfig::new("127.0.0.1:0".parse().unwrap()) }
}

async fn serve_checkpoints(root: &Path, config: ServerConfig) -> ServerHandle {
    crowdnav_rpc::spawn(Services { checkpoints: Some(root.to_path_buf()), ..Default::default() }, config).await.unwrap()
}

fn status_code(e: &anyhow::Error) -> Option<Code> {
    e.downcast_ref::<tonic::Status>().map(|s| s.code())
}

async fn next_version(stream: &mut tonic::Streaming<crowdnav_rpc::pb::CheckpointInfo>) -> u64 {
    tokio::time::timeout(WAIT, stream.message()).await.expect("watch timed out").unwrap().expect("watch ended").version
}

#[tokio::test]
async fn checkpoints_list_pull_and_watch() {
    let run = temp("ckpt");
    write(&run, 3);
    write(&run, 7);
    let server = serve_checkpoints(&crowdnav_checkpoint::root_of(&run), local()).await;
    let (url, opts) = (server.url(), ClientOptions::default());

    let listed = crowdnav_rpc::list(&url, &opts).await.unwrap();
    assert_eq!(listed.latest, Some(7));
    let versions: Vec<u64> = listed.checkpoints.iter().map(|c| c.version).collect();
    assert_eq!(versions, [3, 7]);
    let v7 = &listed.checkpoints[1];
    assert_eq!((v7.env_steps, v7.episodes, v7.network.as_str(), v7.spatial_width, v7.created_unix_s), (3360, 8, "fast", 2, 1_700_000_007));
    let (_, on_disk) = crowdnav_checkpoint::read_manifest(&run.join("checkpoints/00000007")).unwrap();
    for (name, sha) in &on_disk.files {
        assert!(v7.files.iter().any(|f| &f.name == name && &f.sha256 == sha), "{name} listed with its manifest sha256");
    }
    assert_eq!(v7.files[0].name, "manifest.json");

    // Pulled checkpoints are complete directories that `load` verifies and accepts.
    let out = temp("ckpt-out");
    let dir = crowdnav_rpc::pull(&url, None, &out, &opts).await.unwrap();
    assert_eq!(dir, out.join("00000007"));
    let c = crowdnav_checkpoint::load(&out).unwrap();
    assert_eq!((c.manifest, c.model, c.optimizer), (on_disk, model(7), b"optim-7".to_vec()));
    crowdnav_rpc::pull(&url, Some(3), &out, &opts).await.unwrap();
    assert_eq!(crowdnav_checkpoint::load(&out.join("00000003")).unwrap().model, model(3));
    let missing = crowdnav_rpc::pull(&url, Some(5), &out, &opts).await.unwrap_err();
    assert_eq!(status_code(&missing), Some(Code::NotFound), "{missing:#}");

    // Watch from the start replays what exists; watch without `after` starts at the latest.
    let mut from_start = crowdnav_rpc::watch(&url, Some(0), &opts).await.unwrap();
    let mut from_latest = crowdnav_rpc::watch(&url, None, &opts).await.unwrap();
    assert_eq!(next_version(&mut from_start).await, 3);
    assert_eq!(next_version(&mut from_start).await, 7);
    assert_eq!(next_version(&mut from_latest).await, 7);
    // A directory without its manifest (not renamed into place by `write`) is not announced.
    std::fs::create_dir_all(run.join("checkpoints/00000008")).unwrap();
    write(&run, 9);
    assert_eq!(next_version(&mut from_start).await, 9);
    assert_eq!(next_version(&mut from_latest).await, 9);

    // Shutting down ends the open watch streams instead of waiting for them.
    tokio::time::timeout(WAIT, server.shutdown()).await.expect("shutdown hung").unwrap();
    let ended = tokio::time::timeout(WAIT, from_start.message()).await.expect("watch did not end");
    assert!(!matches!(ended, Ok(Some(_))));
    for d in [run, out] {
        std::fs::remove_dir_all(d).ok();
    }
}

#[tokio::test]
async fn a_file_damaged_on_the_server_is_detected_and_nothing_is_installed() {
    let run = temp("damaged");
    let dir = write(&run, 1);
    let mut bytes = std::fs::read(dir.join("model.bpk")).unwrap();
    bytes[1_500_000] ^= 1; // same size, one bit off, in the second chunk
    std::fs::write(dir.join("model.bpk"), &bytes).unwrap();
    let server = serve_checkpoints(&run.join("checkpoints"), local()).await;
    let out = temp("damaged-out");
    let err = crowdnav_rpc::pull(&server.url(), Some(1), &out, &ClientOptions::default()).await.unwrap_err();
    assert!(format!("{err:#}").contains("model.bpk: sha256"), "{err:#}");
    assert_eq!(std::fs::read_dir(&out).unwrap().count(), 0, "no partial or temporary directory is left");
    assert!(crowdnav_checkpoint::load(&out).is_err());

    // A truncated file fails on its size.
    std::fs::write(dir.join("model.bpk"), &bytes[..1000]).unwrap();
    let err = crowdnav_rpc::pull(&server.url(), None, &out, &ClientOptions::default()).await.unwrap_err();
    assert!(format!("{err:#}").contains("sha256"), "{err:#}");
    for d in [run, out] {
        std::fs::remove_dir_all(d).ok();
    }
}

async fn health(url: &str, service: &str) -> ServingStatus {
    let channel = tonic::transport::Endpoint::from_shared(url.to_string()).unwrap().connect().await.unwrap();
    let response = HealthClient::new(channel).check(HealthCheckRequest { service: service.into() }).await.unwrap();
    response.into_inner().status()
}

#[tokio::test]
async fn a_token_is_required_when_configured_and_health_stays_open() {
    let run = temp("token");
    write(&run, 2);
    let server = serve_checkpoints(&run.join("checkpoints"), ServerConfig { token: Some("s3cret".into()), ..local() }).await;
    let url = server.url();
    for token in [None, Some("wrong".to_string())] {
        let err = crowdnav_rpc::list(&url, &ClientOptions { token, ..Default::default() }).await.unwrap_err();
        assert_eq!(status_code(&err), Some(Code::Unauthenticated), "{err:#}");
    }
    let err = crowdnav_rpc::pull(&url, None, &run.join("out"), &ClientOptions::default()).await.unwrap_err();
    assert_eq!(status_code(&err), Some(Code::Unauthenticated), "{err:#}");
    assert_eq!(server.counters().unauthenticated(), 3);
    let good = ClientOptions { token: Some("s3cret".into()), ..Default::default() };
    assert_eq!(crowdnav_rpc::list(&url, &good).await.unwrap().latest, Some(2));
    assert_eq!(server.counters().unauthenticated(), 3);

    assert_eq!(health(&url, "").await, ServingStatus::Serving);
    assert_eq!(health(&url, "crowdnav.v1.CheckpointService").await, ServingStatus::Serving);
    std::fs::remove_dir_all(run).ok();
}

#[tokio::test]
async fn tls_round_trip_with_a_self_signed_certificate() {
    let run = temp("tls");
    write(&run, 4);
    let cert = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let (cert_pem, key_pem) = (run.join("server.pem"), run.join("server.key"));
    std::fs::write(&cert_pem, cert.cert.pem()).unwrap();
    std::fs::write(&key_pem, cert.signing_key.serialize_pem()).unwrap();
    let tls = ServerTls { cert_pem: cert_pem.clone(), key_pem };
    let server = serve_checkpoints(&run.join("checkpoints"), ServerConfig { tls: Some(tls), token: Some("t".into()), ..local() }).await;
    let url = server.url();
    assert!(url.starts_with("https://127.0.0.1:"), "{url}");
    let opts = ClientOptions { token: Some("t".into()), ca_pem: Some(cert_pem), tls_domain: Some("localhost".into()) };
    assert_eq!(crowdnav_rpc::list(&url, &opts).await.unwrap().latest, Some(4));
    let out = run.join("pulled");
    crowdnav_rpc::pull(&url, None, &out, &opts).await.unwrap();
    assert_eq!(crowdnav_checkpoint::load(&out).unwrap().model, model(4));

    // Plaintext to a TLS server, or TLS with the wrong name, does not get through.
    let plain = url.replace("https://", "http://");
    assert!(crowdnav_rpc::list(&plain, &ClientOptions { token: Some("t".into()), ..Default::default() }).await.is_err());
    assert!(crowdnav_rpc::list(&url, &ClientOptions { tls_domain: Some("example.org".into()), ..opts.clone() }).await.is_err());
    std::fs::remove_dir_all(run).ok();
}

async fn serve_rollouts(capacity: usize, max_chunk_bytes: usize) -> (ServerHandle, crowdnav_rpc::RolloutReceiver) {
    let (tx, rx) = crowdnav_rpc::rollout_channel(capacity);
    let config = ServerConfig { max_chunk_bytes, ..local() };
    (crowdnav_rpc::spawn(Services { rollouts: Some(tx), ..Default::default() }, config).await.unwrap(), rx)
}

fn quick() -> Backoff {
    Backoff { initial: Duration::from_millis(20), max: Duration::from_millis(200), give_up_after: Some(Duration::from_secs(5)) }
}

#[tokio::test]
async fn a_full_rollout_channel_pushes_back_and_loses_nothing() {
    let (server, mut rx) = serve_rollouts(2, 1 << 20).await;
    let acked = Arc::new(AtomicUsize::new(0));
    let sender = {
        let (url, acked) = (server.url(), acked.clone());
        tokio::spawn(async move {
            let mut sink = crowdnav_rpc::RolloutSink::new(&url, ClientOptions::default(), "actor-1", quick());
            for i in 0..6u8 {
                sink.send(Bytes::from(vec![i; 1000 + i as usize])).await.unwrap();
                acked.fetch_add(1, Ordering::SeqCst);
            }
        })
    };
    // Nobody reads: two chunks fill the channel, the third waits in the server, unacked.
    tokio::time::timeout(WAIT, async {
        while acked.load(Ordering::SeqCst) < 2 {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await
    .expect("the first two chunks were not acked");
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(acked.load(Ordering::SeqCst), 2);
    assert!(!sender.is_finished());
    for i in 0..6u8 {
        let (source, bytes) = tokio::time::timeout(WAIT, rx.recv()).await.unwrap().unwrap();
        assert!(source.starts_with("grpc/127.0.0.1/") && source.ends_with("/rollouts/actor-1"), "{source}");
        assert_eq!(bytes, vec![i; 1000 + i as usize]);
    }
    tokio::time::timeout(WAIT, sender).await.unwrap().unwrap();
    assert_eq!(acked.load(Ordering::SeqCst), 6);
}

#[tokio::test]
async fn oversized_rollouts_are_refused_and_counted() {
    let (server, mut rx) = serve_rollouts(4, 4096).await;
    let mut sink = crowdnav_rpc::RolloutSink::new(&server.url(), ClientOptions::default(), "big", quick());
    match sink.send(Bytes::from(vec![1u8; 10_000])).await {
        Err(SendError::Refused(status)) => assert_eq!(status.code(), Code::OutOfRange, "{status}"),
        other => panic!("expected a refusal, got {other:?}"),
    }
    assert_eq!(server.counters().oversized(), 1);
    // The sink reopens its stream for the next chunk, which fits.
    sink.send(Bytes::from(vec![2u8; 4000])).await.unwrap();
    let (_, bytes) = tokio::time::timeout(WAIT, rx.recv()).await.unwrap().unwrap();
    assert_eq!(bytes.len(), 4000);
    assert!(rx.try_recv().is_err(), "the oversized chunk never reached the learner");

    // A stream that does not name its actor is refused.
    let channel = tonic::transport::Endpoint::from_shared(server.url()).unwrap().connect().await.unwrap();
    let anonymous = RolloutServiceClient::new(channel).stream(tokio_stream::iter(Vec::new())).await.unwrap_err();
    assert_eq!(anonymous.code(), Code::InvalidArgument);
}

#[tokio::test]
async fn a_sink_reconnects_to_a_restarted_server() {
    let (tx, mut rx) = crowdnav_rpc::rollout_channel(4);
    let first = crowdnav_rpc::spawn(Services { rollouts: Some(tx.clone()), ..Default::default() }, local()).await.unwrap();
    let addr = first.local_addr();
    let mut sink = crowdnav_rpc::RolloutSink::new(&first.url(), ClientOptions::default(), "a", quick());
    sink.send(Bytes::from_static(b"one")).await.unwrap();
    first.shutdown().await.unwrap();
    let restart = async move {
        tokio::time::sleep(Duration::from_millis(300)).await;
        crowdnav_rpc::spawn(Services { rollouts: Some(tx), ..Default::default() }, ServerConfig { listen: addr, ..local() }).await.unwrap()
    };
    let (sent, _second) = tokio::join!(sink.send(Bytes::from_static(b"two")), restart);
    sent.unwrap();
    assert_eq!(rx.recv().await.unwrap().1, &b"one"[..]);
    assert_eq!(rx.recv().await.unwrap().1, &b"two"[..]);
}

async fn next_weights(stream: &mut crowdnav_rpc::WeightsStream) -> crowdnav_rpc::Weights {
    tokio::time::timeout(WAIT, stream.next()).await.expect("no weights in time").unwrap().expect("the weights stream ended")
}

#[tokio::test]
async fn weights_subscribers_get_the_latest_then_every_version_in_order() {
    // BLAKE3 digests here (the zenoh tests use SHA-256): the receiver follows what the chunks say.
    let hub = crowdnav_rpc::WeightsHub::new(crowdnav_proto::Integrity::Blake3);
    let blob = |v: u64| -> Vec<u8> { (0..2_500_000u64).map(|i| ((i + v) % 256) as u8).collect() };
    hub.publish(0, &blob(0));
    let server = crowdnav_rpc::spawn(Services { weights: Some(hub.clone()), ..Default::default() }, local()).await.unwrap();
    let (url, opts) = (server.url(), ClientOptions::default());
    let mut sub = crowdnav_rpc::subscribe_weights(&url, None, &opts, None).await.unwrap();
    let w0 = next_weights(&mut sub).await;
    assert_eq!((w0.version, w0.learner, w0.blob.as_slice()), (0, hub.incarnation(), blob(0).as_slice()));
    for v in 1..=2 {
        hub.publish(v, &blob(v));
        let w = next_weights(&mut sub).await;
        assert_eq!((w.version, w.blob.as_slice()), (v, blob(v).as_slice()));
    }
    // A burst: the subscriber may skip to the newest, but never goes back.
    for v in 3..=10 {
        hub.publish(v, &blob(v));
    }
    let mut last = 2;
    while last < 10 {
        let w = next_weights(&mut sub).await;
        assert!(w.version > last, "version {} after {last}", w.version);
        assert_eq!(w.blob.as_slice(), blob(w.version).as_slice());
        last = w.version;
    }
    assert_eq!(crowdnav_rpc::latest_weights(&url, &opts, None).await.unwrap().version, 10);

    // A resubscriber that has version 10 of this learner waits for 11.
    let mut again = crowdnav_rpc::subscribe_weights(&url, Some((10, hub.incarnation())), &opts, None).await.unwrap();
    hub.publish(11, b"eleven");
    assert_eq!(next_weights(&mut again).await.version, 11);

    // The background follower keeps an actor's receiver current.
    let (mut latest, task) = crowdnav_rpc::follow_weights(&url, opts.clone(), quick(), None);
    tokio::time::timeout(WAIT, latest.wait_for(|w| w.as_ref().is_some_and(|w| w.version == 11))).await.unwrap().unwrap();
    hub.publish(12, b"twelve");
    let w = tokio::time::timeout(WAIT, latest.wait_for(|w| w.as_ref().is_some_and(|w| w.version == 12))).await.unwrap().unwrap().clone().unwrap();
    assert_eq!(w.blob.as_slice(), b"twelve");
    drop(latest);
    hub.publish(13, b"thirteen");
    tokio::time::timeout(WAIT, task).await.expect("the follower ends without receivers").unwrap().unwrap();
}

#[tokio::test]
async fn status_reports_the_learner_snapshot_and_server_counters() {
    let status = StatusSnapshot::shared("run-a");
    status.lock().unwrap().record_progress(12, 5760, 40, 321.5);
    status.lock().unwrap().record_admission("crowdnav/run-a/rollouts/a0", &Ok(()));
    let config = ServerConfig { token: Some("k".into()), ..local() };
    let server = crowdnav_rpc::spawn(Services { status: Some(status.clone()), ..Default::default() }, config).await.unwrap();
    assert!(crowdnav_rpc::fetch_status(&server.url(), &ClientOptions::default()).await.is_err());
    let got = crowdnav_rpc::fetch_status(&server.url(), &ClientOptions { token: Some("k".into()), ..Default::default() }).await.unwrap();
    assert_eq!((got.run.as_str(), got.version, got.env_steps, got.episodes, got.env_steps_per_s), ("run-a", 12, 5760, 40, 321.5));
    assert_eq!(got.actors.len(), 1);
    assert_eq!(got.actors[0].actor_id, "a0");
    assert_eq!(got.rpc_unauthenticated, 1);
    // The CLI prints the snapshot as JSON.
    assert!(serde_json::to_string(&got).unwrap().contains("\"run\":\"run-a\""));
}
