//! `crowdnav bench ingest`: the learner's side of the wire under load, over real zenoh sessions
//! on loopback. Synthetic actors (one zenoh session and thread each) publish signed rollout
//! chunks as fast as the transport takes them; the learner's ingest thread decodes, verifies,
//! admits and hands them out in batches exactly as the learner loop does. Then the learner
//! broadcasts a `paper`-network weights blob to N listening actor sessions, timing each round
//! until every one of them holds the new version. `integrity` picks the chunk MAC and weights
//! digest, as `[run] integrity` does.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crowdnav_policy::PolicyConfig;
use crowdnav_proto::{ChunkKey, Integrity, RolloutChunk, Tensor};
use crowdnav_replay::{AdmissionConfig, ReplayStore};
use crowdnav_transport::{Keys, WeightsBroadcaster, WeightsListener, ZenohConfig};
use serde::Serialize;

/// What to load the learner with.
#[derive(Debug, Clone)]
pub struct IngestBench {
    /// Synthetic actor sessions publishing rollouts.
    pub actors: usize,
    /// Envs per chunk (B) and steps per chunk (T).
    pub envs: usize,
    pub steps: usize,
    /// Pedestrian slots carried per observation (S) and features per slot (D; 42 = UAW-PCG).
    pub slots: usize,
    pub width: usize,
    /// How long to measure ingest, s.
    pub seconds: f64,
    /// Actor sessions receiving each weights broadcast, and broadcasts timed.
    pub weight_receivers: usize,
    pub weight_rounds: usize,
    pub integrity: Integrity,
    /// `[zenoh] shared_memory` of every session (used where this process may lock memory).
    pub shared_memory: bool,
}

#[derive(Debug, Serialize)]
pub struct IngestReport {
    pub benchmark: &'static str,
    /// The chunk MAC and weights digest measured.
    pub integrity: Integrity,
    pub actors: usize,
    pub chunk_env_steps: usize,
    pub chunk_bytes: usize,
    pub seconds: f64,
    pub chunks_accepted: u64,
    pub rejected: u64,
    /// Admitted env steps per second (decode + MAC + validation + enqueue + batching).
    pub env_steps_per_s: f64,
    pub megabytes_per_s: f64,
    pub weights: BroadcastReport,
}

#[derive(Debug, Serialize)]
pub struct BroadcastReport {
    pub network: &'static str,
    pub bytes: usize,
    pub receivers: usize,
    /// Pieces per version, and how many of them went out in zenoh shared memory (the rest over
    /// loopback TCP).
    pub pieces: usize,
    pub shared_pieces: usize,
    /// Per round: publish start → the last receiver holds the verified blob, ms.
    pub rounds_ms: Vec<f64>,
    pub median_ms: f64,
    pub max_ms: f64,
    /// One digest of the blob on this machine (the report's `integrity`), ms (median of 5).
    pub digest_ms: f64,
    /// The hashing alone on the critical path: the learner's digest, then every receiver's
    /// check shared over this machine's cores (`digest_ms · (1 + receivers / cores)`), ms.
    pub hash_floor_ms: f64,
}

const SECRET: &[u8] = b"bench ingest shared key, 32 byte";

/// A chunk of the requested size with plausible values (every check of admission applies).
fn synthetic_chunk(b: &IngestBench, hidden: usize) -> RolloutChunk {
    let (t, n, s, d) = (b.steps, b.envs, b.slots, b.width);
    let f = |shape: &[usize], v: f32| Tensor::from_f32(shape, &vec![v; shape.iter().product()]);
    let ramp = |shape: &[usize]| Tensor::from_f32(shape, &(0..shape.iter().product::<usize>()).map(|i| (i % 97) as f32 * 0.1).collect::<Vec<_>>());
    RolloutChunk {
        actor_id: String::new(),
        incarnation: 1,
        sequence: 0,
        policy_version: 0,
        steps: t as u32,
        envs: n as u32,
        robot: Some(ramp(&[t, n, crowdnav_env::ROBOT_WIDTH])),
        spatial: Some(ramp(&[t, n, s, d])),
        visible: Some(f(&[t, n], s as f32)),
        actions: Some(ramp(&[t, n, 2])),
        log_probs: Some(f(&[t, n], -1.5)),
        values: Some(ramp(&[t, n])),
        rewards: Some(ramp(&[t, n])),
        masks: Some(f(&[t + 1, n], 1.0)),
        timeouts: Some(f(&[t, n], 0.0)),
        next_values: Some(f(&[n], 0.5)),
        // A GRU state lies in [−1, 1].
        hidden: Some(f(&[n, hidden], 0.5)),
        episodes: vec![],
        mac: Default::default(),
        bootstrap_robot: Some(ramp(&[n, crowdnav_env::ROBOT_WIDTH])),
        bootstrap_spatial: Some(ramp(&[n, s, d])),
        bootstrap_visible: Some(f(&[n], s as f32)),
    }
}

fn loopback(port: Option<u16>, shared_memory: bool) -> anyhow::Result<ZenohConfig> {
    let mut c = ZenohConfig { shared_memory, ..ZenohConfig::default() };
    match port {
        Some(p) => c.connect = vec![format!("tcp/127.0.0.1:{p}")],
        None => {
            let p = std::net::TcpListener::bind(("127.0.0.1", 0))?.local_addr()?.port();
            c.listen = vec![format!("tcp/127.0.0.1:{p}")];
        }
    }
    Ok(c)
}

fn port_of(c: &ZenohConfig) -> u16 {
    c.listen[0].rsplit(':').next().and_then(|p| p.parse().ok()).expect("a tcp/127.0.0.1:PORT endpoint")
}

pub fn measure(b: &IngestBench) -> anyhow::Result<IngestReport> {
    anyhow::ensure!(
        b.actors >= 1 && b.envs >= 1 && b.steps >= 1 && (1..=60).contains(&b.slots) && b.weight_rounds >= 1,
        "bench ingest: actors, envs, steps and weight rounds must be at least 1, slots in 1..=60"
    );
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let keys = Keys::new(&format!("bench-ingest-{}", std::process::id()))?;
    let paper = PolicyConfig::paper(b.width);
    let learner_cfg = loopback(None, b.shared_memory)?;
    let port = port_of(&learner_cfg);
    let learner = rt.block_on(crowdnav_transport::open(&learner_cfg))?;
    let subscriber = rt.block_on(crowdnav_transport::rollout_subscriber(&learner, &keys, 64))?;

    // Synthetic actors: each re-signs and re-encodes its chunk with the next sequence number,
    // as a real actor does, and publishes with congestion control Block.
    let key = ChunkKey::new(b.integrity, SECRET);
    let template = synthetic_chunk(b, paper.hidden);
    let chunk_bytes = crowdnav_proto::encode_signed(template.clone(), &key).len();
    let stop = Arc::new(AtomicBool::new(false));
    let mut actor_threads = Vec::new();
    for i in 0..b.actors {
        let session = rt.block_on(crowdnav_transport::open(&loopback(Some(port), b.shared_memory)?))?;
        let id = format!("synthetic-{i}");
        let publisher = rt.block_on(crowdnav_transport::rollout_publisher(&session, &keys, &id))?;
        let (handle, stop, mut chunk, key) = (rt.handle().clone(), stop.clone(), template.clone(), key.clone());
        chunk.actor_id = id;
        actor_threads.push(std::thread::spawn(move || {
            let _session = session;
            let mut sequence = 0;
            while !stop.load(Ordering::Relaxed) {
                chunk.sequence = sequence;
                let bytes = crowdnav_proto::encode_signed(chunk.clone(), &key);
                if handle.block_on(async { publisher.put(bytes).await }).is_err() {
                    break;
                }
                sequence += 1;
            }
        }));
    }

    // The learner's ingest loop (as in `run.rs`), timed from the first admitted chunk.
    let env = crowdnav_env::EnvConfig::default();
    let mut store = ReplayStore::new(AdmissionConfig::new(b.steps, b.width, paper.hidden, &env, 64 << 20, 0, 64, Some(key)));
    let mut start: Option<(Instant, u64)> = None;
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        if let Some((t0, _)) = start
            && t0.elapsed().as_secs_f64() >= b.seconds
        {
            break;
        }
        anyhow::ensure!(Instant::now() < deadline, "bench ingest: no chunks arrived within 60 s");
        let Ok(Some(sample)) = subscriber.recv_timeout(Duration::from_millis(200)) else { continue };
        if store.admit_bytes(sample.key_expr().as_str(), &sample.payload().to_bytes()).is_ok() && start.is_none() {
            start = Some((Instant::now(), store.stats().accepted_env_steps));
        }
        while store.take_batch(b.envs).is_some() {}
    }
    let (t0, steps0) = start.expect("set in the loop");
    let seconds = t0.elapsed().as_secs_f64();
    let stats = store.stats();
    let accepted_steps = stats.accepted_env_steps - steps0;
    stop.store(true, Ordering::Relaxed);
    // Unblock publishers stuck on a full channel, then let them go.
    while subscriber.try_recv().ok().flatten().is_some() {}
    drop(subscriber);
    for t in actor_threads {
        let _ = t.join();
    }
    let chunks = accepted_steps / (b.steps * b.envs) as u64;

    let weights = rt.block_on(broadcast(&learner, learner_cfg.shared_memory_in_use(), &keys, port, b, &paper))?;
    rt.block_on(async { learner.close().await.ok() });
    Ok(IngestReport {
        benchmark: "ingest",
        integrity: b.integrity,
        actors: b.actors,
        chunk_env_steps: b.steps * b.envs,
        chunk_bytes,
        seconds,
        chunks_accepted: chunks,
        rejected: stats.rejected.values().sum(),
        env_steps_per_s: accepted_steps as f64 / seconds,
        megabytes_per_s: (chunks as usize * chunk_bytes) as f64 / seconds / 1e6,
        weights,
    })
}

/// Times `weight_rounds` broadcasts of the `paper` network to `weight_receivers` sessions.
/// `shared_memory`: whether the learner's session offers it.
async fn broadcast(
    learner: &crowdnav_transport::zenoh::Session,
    shared_memory: bool,
    keys: &Keys,
    port: u16,
    b: &IngestBench,
    paper: &PolicyConfig,
) -> anyhow::Result<BroadcastReport> {
    let blob = crowdnav_policy::to_bytes(&paper.init(1, &burn::tensor::Device::flex()))?;
    let broadcaster = WeightsBroadcaster::new(learner, keys, b.integrity, shared_memory).await?;
    let mut receivers = Vec::new();
    for _ in 0..b.weight_receivers {
        let s = crowdnav_transport::open(&loopback(Some(port), b.shared_memory)?).await?;
        let l = WeightsListener::new(&s, keys, std::sync::Arc::new(|_| Ok(())), None).await?;
        receivers.push((s, l));
    }
    // Every receiver must be connected before the clock starts: version 0 reaches them all.
    broadcaster.publish(0, &blob).await?;
    for (_, l) in &receivers {
        let mut rx = l.latest();
        tokio::time::timeout(Duration::from_secs(30), rx.wait_for(|w| w.is_some())).await.map_err(|_| anyhow::anyhow!("a receiver never got version 0"))??;
    }
    let mut rounds_ms = Vec::new();
    let mut published = None;
    for v in 1..=b.weight_rounds as u64 {
        let t0 = Instant::now();
        published = Some(broadcaster.publish(v, &blob).await?);
        for (_, l) in &receivers {
            let mut rx = l.latest();
            tokio::time::timeout(Duration::from_secs(30), rx.wait_for(|w| w.as_ref().is_some_and(|w| w.version == v)))
                .await
                .map_err(|_| anyhow::anyhow!("a receiver never got version {v}"))??;
        }
        rounds_ms.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    for (s, _) in receivers {
        s.close().await.ok();
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let digest_ms = median(
        (0..5)
            .map(|_| {
                let t = Instant::now();
                std::hint::black_box(b.integrity.digest(&blob));
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    );
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()) as f64;
    let max_ms = rounds_ms.iter().copied().fold(f64::MIN, f64::max);
    Ok(BroadcastReport {
        network: "paper",
        bytes: blob.len(),
        receivers: b.weight_receivers,
        pieces: published.map_or(0, |p| p.pieces),
        shared_pieces: published.map_or(0, |p| p.shared),
        median_ms: median(rounds_ms.clone()),
        max_ms,
        digest_ms,
        hash_floor_ms: digest_ms * (1.0 + b.weight_receivers as f64 / cores),
        rounds_ms,
    })
}
