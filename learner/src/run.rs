//! The learner process loop: ingest → batch → PPO update → publish → checkpoint → metrics.
//!
//! Sync mode (the default, exact PPO as in the paper): an update uses chunks of the current
//! policy version only; actors wait for the new version before collecting again.
//! Async mode (`[learner] max_policy_lag > 0`): actors never wait; chunks up to that many versions
//! old are admitted and corrected in the update (`ppo.rs`), and the lag is reported per update.

use std::collections::VecDeque;
use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use burn::tensor::{Bytes, Device};
use crowdnav_policy::PolicyConfig;
use crowdnav_proto::EpisodeStats;
use crowdnav_replay::{AdmissionConfig, ReplayStore};
use crowdnav_transport::{Keys, WeightsBroadcaster, ZenohConfig};
use serde::{Deserialize, Serialize};

use crate::checkpoint::{self, Counters, Manifest};
use crate::ppo::{Ppo, PpoConfig, UpdateStats};

/// The `[learner]` section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerSettings {
    /// Write a checkpoint every this many updates (and at exit).
    pub checkpoint_every: u64,
    /// Largest rollout chunk accepted, bytes.
    pub max_chunk_bytes: usize,
    /// Chunks buffered between zenoh and the replay store; when full, actors are pushed back.
    pub ingest_capacity: usize,
    /// Versions a chunk may lag (0: sync mode, exact PPO).
    pub max_policy_lag: u64,
}

impl Default for LearnerSettings {
    fn default() -> Self {
        LearnerSettings { checkpoint_every: 50, max_chunk_bytes: 64 << 20, ingest_capacity: 64, max_policy_lag: 0 }
    }
}

/// Everything the learner needs.
pub struct LearnerRun {
    pub run: String,
    pub run_dir: PathBuf,
    pub seed: u64,
    /// Stop after this many env steps in total (counting resumed ones).
    pub total_env_steps: u64,
    /// Env sequences per update: actors × envs per actor.
    pub batch_envs: usize,
    pub ppo: PpoConfig,
    pub policy: PolicyConfig,
    pub network: String,
    pub zenoh: ZenohConfig,
    pub settings: LearnerSettings,
    /// The resolved run configuration, stored in every checkpoint.
    pub config_toml: String,
    /// Continue from `run_dir`'s latest checkpoint.
    pub resume: bool,
    pub stop: Arc<AtomicBool>,
    pub progress: bool,
    /// Shared key: chunks without a valid HMAC are rejected.
    pub hmac_key: Option<Vec<u8>>,
}

/// What a finished (or stopped) run reached.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    pub counters: Counters,
    pub updates_this_run: u64,
    pub env_steps_per_s: f64,
    pub last_checkpoint: Option<PathBuf>,
}

/// One line of `metrics.jsonl`.
#[derive(Debug, Serialize)]
struct MetricsLine<'a> {
    update: u64,
    version: u64,
    env_steps: u64,
    episodes: u64,
    wall_s: f64,
    env_steps_per_s: f64,
    update_s: f64,
    #[serde(flatten)]
    stats: &'a UpdateStats,
    /// Over the last 100 finished episodes.
    success_rate: f64,
    collision_rate: f64,
    timeout_rate: f64,
    mean_return: f64,
    rejected: u64,
    /// Rejected chunks by reason (`stale`, `malformed`, `unauthenticated`, …).
    rejects: std::collections::HashMap<String, u64>,
    /// Admitted chunks dropped unused because the learner moved past their lag limit.
    dropped_stale: u64,
}

pub fn run(r: LearnerRun) -> anyhow::Result<RunSummary> {
    r.ppo.validate()?;
    std::fs::create_dir_all(&r.run_dir).with_context(|| format!("cannot create {}", r.run_dir.display()))?;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let keys = Keys::new(&r.run)?;
    let device = Device::flex().autodiff();

    // Model, optimizer and counters: fresh, or from the latest checkpoint.
    let (mut ppo, mut counters) = if r.resume {
        let c = checkpoint::load(&r.run_dir).with_context(|| format!("--resume: no usable checkpoint in {}", r.run_dir.display()))?;
        anyhow::ensure!(
            c.manifest.network == r.network && c.manifest.spatial_width == r.policy.spatial_width,
            "--resume: checkpoint {} is a `{}` network of width {}, the config asks for `{}` of width {}",
            c.dir.display(),
            c.manifest.network,
            c.manifest.spatial_width,
            r.network,
            r.policy.spatial_width
        );
        let model = crowdnav_policy::from_bytes(&r.policy, &c.model, &device)?;
        let mut ppo = Ppo::with_model(r.ppo.clone(), r.policy.clone(), model, r.seed.wrapping_add(c.manifest.counters.version), device.clone());
        ppo.optim = ppo.optim.from_bytes(Bytes::from_bytes_vec(c.optimizer.clone())).map_err(|e| anyhow::anyhow!("optimizer state in {}: {e}", c.dir.display()))?;
        tracing::info!("resuming from {} (version {}, {} env steps)", c.dir.display(), c.manifest.counters.version, c.manifest.counters.env_steps);
        (ppo, c.manifest.counters)
    } else {
        (Ppo::new(r.ppo.clone(), r.policy.clone(), r.seed, device.clone()), Counters::default())
    };

    let d = r.policy.spatial_width;
    let mut store = ReplayStore::new(AdmissionConfig {
        steps: r.ppo.steps,
        spatial_width: d,
        max_slots: 60,
        hidden: r.policy.hidden,
        max_chunk_bytes: r.settings.max_chunk_bytes,
        max_policy_lag: r.settings.max_policy_lag,
        max_envs: 4096,
        capacity: r.settings.ingest_capacity.max(1),
        hmac_key: r.hmac_key.clone(),
    });
    store.set_version(counters.version);

    let (session, broadcaster, subscriber) = rt.block_on(async {
        let session = crowdnav_transport::open(&r.zenoh).await?;
        let b = WeightsBroadcaster::new(&session, &keys).await?;
        let s = crowdnav_transport::rollout_subscriber(&session, &keys, r.settings.ingest_capacity.max(1)).await?;
        anyhow::Ok((session, b, s))
    })?;
    let publish = |ppo: &Ppo, version: u64| -> anyhow::Result<()> {
        let blob = crowdnav_policy::to_bytes(&ppo.model)?;
        rt.block_on(broadcaster.publish(version, &blob))
    };
    publish(&ppo, counters.version)?;
    tracing::info!("learner up: run `{}`, policy version {}, waiting for {} env sequences per update", r.run, counters.version, r.batch_envs);

    let metrics_path = r.run_dir.join("metrics.jsonl");
    let mut metrics = std::fs::OpenOptions::new().create(true).append(true).open(&metrics_path)?;
    let bar = if r.progress { indicatif::ProgressBar::new(r.total_env_steps) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} env steps ({per_sec}) {msg}").expect("template").progress_chars("=> "),
    );
    bar.set_position(counters.env_steps);
    let mut recent: VecDeque<EpisodeStats> = VecDeque::with_capacity(100);
    let mut last_checkpoint = None;
    let start = Instant::now();
    let start_steps = counters.env_steps;
    let mut updates_this_run = 0u64;
    let write_checkpoint = |ppo: &Ppo, counters: Counters| -> anyhow::Result<PathBuf> {
        let model = crowdnav_policy::to_bytes(&ppo.model)?;
        let optim = ppo.optim.into_bytes().map_err(|e| anyhow::anyhow!("optimizer state: {e}"))?.to_vec();
        let manifest = Manifest {
            format: checkpoint::FORMAT,
            counters,
            network: r.network.clone(),
            spatial_width: d,
            config_toml: r.config_toml.clone(),
            files: vec![],
            created_unix_s: std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |t| t.as_secs()),
        };
        checkpoint::write(&r.run_dir, manifest, &model, &optim)
    };

    while counters.env_steps < r.total_env_steps && !r.stop.load(Ordering::Relaxed) {
        // Ingest until a full batch of the current version is there (or we are told to stop).
        let batch = loop {
            if let Some(b) = store.take_batch(r.batch_envs) {
                break Some(b);
            }
            if r.stop.load(Ordering::Relaxed) {
                break None;
            }
            match subscriber.recv_timeout(Duration::from_millis(200)) {
                Ok(Some(sample)) => {
                    let key = sample.key_expr().to_string();
                    let bytes = sample.payload().to_bytes();
                    let _ = store.admit_bytes(&key, &bytes);
                }
                Ok(None) => {}
                Err(e) => anyhow::bail!("rollout subscriber closed: {e}"),
            }
        };
        let Some(batch) = batch else { break };
        let t0 = Instant::now();
        let stats = ppo.update(&batch, counters.version as usize);
        let update_s = t0.elapsed().as_secs_f64();
        counters.version += 1;
        counters.env_steps += batch.iter().map(|b| (b.steps * b.envs) as u64).sum::<u64>();
        for b in &batch {
            for e in &b.episodes {
                if recent.len() == 100 {
                    recent.pop_front();
                }
                recent.push_back(e.clone());
                counters.episodes += 1;
            }
        }
        store.set_version(counters.version);
        publish(&ppo, counters.version)?;
        updates_this_run += 1;

        let rate = |o: &str| recent.iter().filter(|e| e.outcome == o).count() as f64 / recent.len().max(1) as f64;
        let wall = start.elapsed().as_secs_f64();
        let line = MetricsLine {
            update: counters.version,
            version: counters.version,
            env_steps: counters.env_steps,
            episodes: counters.episodes,
            wall_s: wall,
            env_steps_per_s: (counters.env_steps - start_steps) as f64 / wall.max(1e-9),
            update_s,
            stats: &stats,
            success_rate: rate("success"),
            collision_rate: rate("collision"),
            timeout_rate: rate("timeout"),
            mean_return: recent.iter().map(|e| e.episode_return as f64).sum::<f64>() / recent.len().max(1) as f64,
            rejected: store.stats().rejected.values().sum(),
            rejects: store.stats().rejected,
            dropped_stale: store.stats().dropped_stale,
        };
        writeln!(metrics, "{}", serde_json::to_string(&line)?)?;
        bar.set_position(counters.env_steps);
        let lag = if r.settings.max_policy_lag > 0 { format!(" | lag {:.1}", stats.policy_lag_mean) } else { String::new() };
        bar.set_message(format!(
            "v{} success {:.2} coll {:.2} | pi {:+.3} V {:.3}{lag}",
            counters.version, line.success_rate, line.collision_rate, stats.policy_loss, stats.value_loss
        ));
        if r.settings.checkpoint_every > 0 && counters.version % r.settings.checkpoint_every == 0 {
            last_checkpoint = Some(write_checkpoint(&ppo, counters)?);
        }
    }
    bar.finish_and_clear();
    if updates_this_run > 0 || last_checkpoint.is_none() {
        last_checkpoint = Some(write_checkpoint(&ppo, counters)?);
    }
    let _ = rt.block_on(crowdnav_transport::send_stop(&session, &keys));
    let wall = start.elapsed().as_secs_f64();
    let summary = RunSummary {
        counters,
        updates_this_run,
        env_steps_per_s: (counters.env_steps - start_steps) as f64 / wall.max(1e-9),
        last_checkpoint,
    };
    tracing::info!("learner done: {:?}", summary);
    rt.block_on(async { session.close().await.ok() });
    Ok(summary)
}
