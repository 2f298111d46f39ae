//! `crowdnav replay`: the rollout store as a process of its own, for runs with so many actors
//! that the learner should not also terminate all their streams. It subscribes to the actors'
//! rollouts, runs the learner's own admission on every chunk (sizes, shapes, finite values,
//! signatures, incarnations, sequences, version lag), and republishes the admitted chunks, bytes
//! unchanged, on `crowdnav/<run>/admitted/<actor>`, which a learner with
//! `[learner] rollouts_from = "replay"` reads instead of the actors' keys. The learner still checks
//! what it gets (the HMAC survives, the bytes are the actor's), and does the batching.
//!
//! The one check left to the learner is the policy-version window: only the learner knows its
//! version at the moment a chunk arrives (the weights broadcast would tell this service a moment
//! late, and turn races into false rejects).

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crowdnav_replay::{AdmissionConfig, ReplayStats, ReplayStore};
use crowdnav_transport::{Keys, ZenohConfig};

/// Everything the service needs: the run's name and zenoh settings, and the learner's admission
/// (`crowdnav_learner::run::admission`, the run's shapes and limits).
pub struct ReplayRun {
    pub run: String,
    pub admission: AdmissionConfig,
    pub zenoh: ZenohConfig,
    pub stop: Arc<AtomicBool>,
}

/// Admits and forwards chunks until `stop` is set; returns what it admitted and rejected.
pub fn serve(r: ReplayRun) -> anyhow::Result<ReplayStats> {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let keys = Keys::new(&r.run)?;
    // Every version is inside the window: the learner checks it (see the module doc).
    let mut limits = r.admission;
    limits.max_policy_lag = u64::MAX;
    let capacity = limits.capacity.max(1);
    let mut store = ReplayStore::new(limits);
    store.set_version(u64::MAX / 2);
    let (session, subscriber) = rt.block_on(async {
        let session = crowdnav_transport::open(&r.zenoh).await?;
        let subscriber = crowdnav_transport::rollout_subscriber(&session, &keys, capacity).await?;
        anyhow::Ok((session, subscriber))
    })?;
    let mut publishers = HashMap::new();
    let mut forwarded = 0u64;
    let mut report = Instant::now();
    tracing::info!("replay service up: run `{}`, admitted chunks go to {}", r.run, keys.all_admitted());
    while !r.stop.load(Ordering::Relaxed) {
        let sample = match subscriber.recv_timeout(Duration::from_millis(200)) {
            Ok(Some(s)) => s,
            Ok(None) => continue,
            Err(e) => anyhow::bail!("rollout subscriber closed: {e}"),
        };
        let key = sample.key_expr().to_string();
        let bytes = sample.payload().to_bytes();
        if store.admit_bytes(&key, &bytes).is_err() {
            continue;
        }
        // Admitted means forwarded: nothing is held here but the bookkeeping.
        while store.take_batch(1).is_some() {}
        let actor = key.rsplit('/').next().unwrap_or("unknown").to_string();
        if !publishers.contains_key(&actor) {
            let p = rt.block_on(crowdnav_transport::rollout_publisher_on(&session, keys.admitted(&actor)))?;
            publishers.insert(actor.clone(), p);
        }
        let publisher = &publishers[&actor];
        rt.block_on(async { publisher.put(bytes.to_vec()).await }).map_err(|e| anyhow::anyhow!("forward a chunk of {actor}: {e}"))?;
        forwarded += 1;
        if report.elapsed() > Duration::from_secs(10) {
            let s = store.stats();
            tracing::info!("replay: {forwarded} chunks admitted and forwarded ({} env steps), rejected {:?}", s.accepted_env_steps, s.rejected);
            report = Instant::now();
        }
    }
    let stats = store.stats();
    tracing::info!("replay service stopping: {forwarded} chunks forwarded, rejected {:?}", stats.rejected);
    drop(publishers);
    rt.block_on(async { session.close().await.ok() });
    Ok(stats)
}
