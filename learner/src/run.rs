//! The learner process loop: ingest → batch → PPO update → publish → checkpoint → metrics.
//!
//! Sync mode (the default, exact PPO as in the paper): an update uses chunks of the current
//! policy version only; actors wait for the new version before collecting again.
//! Async mode (`[learner] max_policy_lag > 0`): actors never wait; chunks up to that many versions
//! old are admitted and corrected in the update (`ppo.rs`), and the lag is reported per update.

use std::collections::VecDeque;
use std::io::Write;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use burn::tensor::{Bytes, Device};
pub use crowdnav_dataplane::RolloutsFrom;
use crowdnav_dataplane::{LearnerLink, LearnerLinkConfig};
use crowdnav_env::EnvConfig;
use crowdnav_policy::{PolicyConfig, PolicySpec};
use crowdnav_proto::EpisodeStats;
use crowdnav_replay::{AdmissionConfig, ReplayStore, Rollout};
use crowdnav_rpc::{ServerConfig, ServerTls, Services, StatusSnapshot};
use crowdnav_transport::ZenohConfig;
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
    /// Also serve gRPC on this address (e.g. "127.0.0.1:7448"): rollouts and weights for actors
    /// with `[actor] transport = "grpc"`, the run's checkpoints, and `crowdnav status`. None or
    /// "": off.
    pub grpc_listen: Option<String>,
    /// A file holding the bearer token every gRPC call (but health) must carry. Without one the
    /// server is open to anyone who can reach it: leave it out on loopback only.
    pub grpc_token_file: Option<PathBuf>,
    /// PEM certificate chain of the gRPC server: TLS (https://) instead of plaintext. Needs
    /// `grpc_tls_key`.
    pub grpc_tls_cert: Option<PathBuf>,
    /// PEM private key of `grpc_tls_cert`.
    pub grpc_tls_key: Option<PathBuf>,
    /// Where zenoh rollouts come from: `actors` (each actor's stream) or `replay` (what a
    /// standalone `crowdnav replay` service admitted, so the learner terminates one stream).
    pub rollouts_from: RolloutsFrom,
    /// Say once, naming the silent actors, when no full batch has come for this many seconds
    /// (a dead actor stalls a sync-mode run).
    pub stall_warn_s: f64,
    /// Threads of the learner process's burn kernels (its rayon pool), 0: one per core. In sync
    /// mode the actors wait while the update runs, so the update may take every core.
    pub threads: usize,
}

impl Default for LearnerSettings {
    fn default() -> Self {
        LearnerSettings {
            checkpoint_every: 50,
            max_chunk_bytes: 64 << 20,
            ingest_capacity: 64,
            max_policy_lag: 0,
            grpc_listen: None,
            grpc_token_file: None,
            grpc_tls_cert: None,
            grpc_tls_key: None,
            rollouts_from: RolloutsFrom::Actors,
            stall_warn_s: 60.0,
            threads: 0,
        }
    }
}

impl LearnerSettings {
    /// Checks what can be checked without touching files, naming the field of a bad value.
    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(self.stall_warn_s > 0.0, "config field `learner.stall_warn_s`: must be positive (seconds), got {}", self.stall_warn_s);
        self.grpc_addr()?;
        anyhow::ensure!(
            self.grpc_tls_cert.is_some() == self.grpc_tls_key.is_some(),
            "config fields `learner.grpc_tls_cert` and `learner.grpc_tls_key`: give both (TLS) or neither (plaintext)"
        );
        let needs_listen = self.grpc_token_file.is_some() || self.grpc_tls_cert.is_some();
        anyhow::ensure!(
            !needs_listen || self.grpc_addr()?.is_some(),
            "config field `learner.grpc_listen`: set it (e.g. \"127.0.0.1:7448\") to serve gRPC, or drop the other `learner.grpc_*` fields"
        );
        Ok(())
    }

    /// The gRPC listen address, None when gRPC is off.
    fn grpc_addr(&self) -> anyhow::Result<Option<SocketAddr>> {
        let Some(listen) = self.grpc_listen.as_deref().map(str::trim).filter(|l| !l.is_empty()) else { return Ok(None) };
        let addr =
            listen.parse().with_context(|| format!("config field `learner.grpc_listen`: `{listen}` is not an address like 127.0.0.1:7448 or 0.0.0.0:7448"))?;
        Ok(Some(addr))
    }

    /// The gRPC server's settings (reading the token file), None when gRPC is off.
    pub fn grpc_server_config(&self) -> anyhow::Result<Option<ServerConfig>> {
        self.validate()?;
        let Some(addr) = self.grpc_addr()? else { return Ok(None) };
        let mut config = ServerConfig::new(addr);
        config.max_chunk_bytes = self.max_chunk_bytes;
        config.token = match &self.grpc_token_file {
            Some(path) => Some(crowdnav_rpc::read_token_file(path).context("config field `learner.grpc_token_file`")?),
            None => {
                if !addr.ip().is_loopback() {
                    tracing::warn!("the gRPC server on {addr} takes requests from anyone who can reach it: set `learner.grpc_token_file`");
                }
                None
            }
        };
        if let (Some(cert_pem), Some(key_pem)) = (&self.grpc_tls_cert, &self.grpc_tls_key) {
            config.tls = Some(ServerTls { cert_pem: cert_pem.clone(), key_pem: key_pem.clone() });
        }
        Ok(Some(config))
    }
}

/// What the learner (and a standalone replay service) admits: the run's shapes and limits.
pub fn admission(
    settings: &LearnerSettings,
    steps: usize,
    policy: &PolicyConfig,
    env: &EnvConfig,
    chunk_key: Option<crowdnav_proto::ChunkKey>,
) -> AdmissionConfig {
    AdmissionConfig::new(
        steps,
        policy.spatial_width,
        policy.hidden,
        env,
        settings.max_chunk_bytes,
        settings.max_policy_lag,
        settings.ingest_capacity,
        chunk_key,
    )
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
    /// What the trained policy is: its network and the env and predictor it learns in.
    pub spec: PolicySpec,
    /// The width preset's name, for listings.
    pub network: String,
    pub zenoh: ZenohConfig,
    pub settings: LearnerSettings,
    /// The resolved run configuration, stored in every checkpoint.
    pub config_toml: String,
    /// Continue from `run_dir`'s latest checkpoint.
    pub resume: bool,
    pub stop: Arc<AtomicBool>,
    pub progress: bool,
    /// Shared key: chunks without a valid MAC are rejected.
    pub chunk_key: Option<crowdnav_proto::ChunkKey>,
    /// The digest weights are published with (and the MAC a shared key uses).
    pub integrity: crowdnav_proto::Integrity,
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

/// Trains until the step budget is reached or `stop` is raised: [`Learner::open`], then
/// [`Learner::next_batch`] → [`Learner::step`] until done, then [`Learner::close`].
pub fn train(r: LearnerRun) -> anyhow::Result<RunSummary> {
    let mut learner = Learner::open(r)?;
    while !learner.done() {
        let Some(batch) = learner.next_batch()? else { break };
        learner.step(&batch)?;
    }
    learner.close()
}

/// One learner process: its PPO state and counters, its replay store, and its link to the
/// actors (zenoh, and gRPC when configured).
pub struct Learner {
    r: LearnerRun,
    ppo: Ppo,
    counters: Counters,
    store: ReplayStore,
    link: LearnerLink,
    status: crowdnav_rpc::SharedStatus,
    metrics: std::fs::File,
    bar: indicatif::ProgressBar,
    /// The last 100 finished episodes, for the rates in `metrics.jsonl`.
    recent: VecDeque<EpisodeStats>,
    last_checkpoint: Option<PathBuf>,
    start: Instant,
    start_steps: u64,
    updates_this_run: u64,
    spec_json: serde_json::Value,
}

impl Learner {
    /// Loads or creates the model, opens the zenoh session (and the gRPC server), and publishes
    /// the starting weights.
    pub fn open(r: LearnerRun) -> anyhow::Result<Learner> {
        r.ppo.validate()?;
        std::fs::create_dir_all(&r.run_dir).with_context(|| format!("cannot create {}", r.run_dir.display()))?;
        let device = Device::flex().autodiff();

        // Model, optimizer and counters: fresh, or from the latest checkpoint.
        let (ppo, counters) = if r.resume {
            let c = checkpoint::load_newest_intact(&r.run_dir).with_context(|| format!("--resume: no usable checkpoint in {}", r.run_dir.display()))?;
            anyhow::ensure!(
                c.manifest.network == r.network && c.manifest.spatial_width == r.spec.network.spatial_width,
                "--resume: checkpoint {} is a `{}` network of width {}, the config asks for `{}` of width {}",
                c.dir.display(),
                c.manifest.network,
                c.manifest.spatial_width,
                r.network,
                r.spec.network.spatial_width
            );
            let model = crowdnav_policy::from_bytes(&r.spec.network, &c.model, &device)?;
            let mut ppo = Ppo::with_model(r.ppo.clone(), r.spec.network.clone(), model, r.seed.wrapping_add(c.manifest.counters.version), device.clone());
            ppo.optim =
                ppo.optim.from_bytes(Bytes::from_bytes_vec(c.optimizer.clone())).map_err(|e| anyhow::anyhow!("optimizer state in {}: {e}", c.dir.display()))?;
            tracing::info!("resuming from {} (version {}, {} env steps)", c.dir.display(), c.manifest.counters.version, c.manifest.counters.env_steps);
            (ppo, c.manifest.counters)
        } else {
            (Ppo::new(r.ppo.clone(), r.spec.network.clone(), r.seed, device.clone()), Counters::default())
        };

        // This learner is the run's only checkpoint writer: what a killed predecessor left half
        // written goes.
        let removed = checkpoint::remove_partial(&checkpoint::root_of(&r.run_dir))?;
        if removed > 0 {
            tracing::info!("removed {removed} partial checkpoint file(s) of an interrupted write");
        }
        let mut store = ReplayStore::new(admission(&r.settings, r.ppo.steps, &r.spec.network, &r.spec.env, r.chunk_key.clone()));
        store.set_version(counters.version);

        // The gRPC face, when configured: the same chunks, weights and checkpoints as over zenoh,
        // plus the status that `crowdnav status` shows (kept current either way: it is cheap).
        let status = StatusSnapshot::shared(&r.run);
        let grpc = match r.settings.grpc_server_config()? {
            Some(config) => {
                let root = r.run_dir.join(checkpoint::DIR);
                // `List` and `Watch` answer "none yet" instead of failing before the first checkpoint.
                std::fs::create_dir_all(&root).with_context(|| format!("cannot create {}", root.display()))?;
                Some((config, Services { checkpoints: Some(root), status: Some(status.clone()), ..Services::default() }))
            }
            None => None,
        };
        let link = LearnerLink::open(LearnerLinkConfig {
            run: r.run.clone(),
            zenoh: r.zenoh.clone(),
            rollouts_from: r.settings.rollouts_from,
            ingest_capacity: r.settings.ingest_capacity,
            integrity: r.integrity,
            chunk_key: r.chunk_key.clone(),
            grpc,
        })?;

        let metrics_path = r.run_dir.join("metrics.jsonl");
        let metrics = std::fs::OpenOptions::new().create(true).append(true).open(&metrics_path)?;
        let bar = if r.progress { indicatif::ProgressBar::new(r.total_env_steps) } else { indicatif::ProgressBar::hidden() };
        bar.set_style(indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} env steps ({per_sec}) {msg}").expect("template").progress_chars("=> "));
        bar.set_position(counters.env_steps);
        let spec_json = serde_json::to_value(&r.spec)?;
        let learner = Learner {
            ppo,
            counters,
            store,
            link,
            status,
            metrics,
            bar,
            recent: VecDeque::with_capacity(100),
            last_checkpoint: None,
            start: Instant::now(),
            start_steps: counters.env_steps,
            updates_this_run: 0,
            spec_json,
            r,
        };
        learner.publish()?;
        learner.status.lock().expect("status lock").record_progress(counters.version, counters.env_steps, counters.episodes, 0.0);
        tracing::info!(
            "learner up: run `{}`, policy version {}, waiting for {} env sequences per update",
            learner.r.run,
            counters.version,
            learner.r.batch_envs
        );
        Ok(learner)
    }

    /// The step budget is reached or a stop was asked for.
    pub fn done(&self) -> bool {
        self.counters.env_steps >= self.r.total_env_steps || self.r.stop.load(Ordering::Relaxed)
    }

    /// Sends the current weights to the actors.
    fn publish(&self) -> anyhow::Result<()> {
        self.link.publish(self.counters.version, &crowdnav_policy::to_bytes(&self.ppo.model)?)
    }

    /// Ingests chunks until a full batch of the current version is there; `None` when told to
    /// stop first.
    pub fn next_batch(&mut self) -> anyhow::Result<Option<Vec<Rollout>>> {
        let (waiting, mut told) = (Instant::now(), false);
        loop {
            if let Some(b) = self.store.take_batch(self.r.batch_envs) {
                return Ok(Some(b));
            }
            if self.r.stop.load(Ordering::Relaxed) {
                return Ok(None);
            }
            if !told && waiting.elapsed().as_secs_f64() > self.r.settings.stall_warn_s {
                told = true;
                let queued = self.store.queued_actors();
                let s = self.status.lock().expect("status lock");
                let missing = s.silent_actors(&queued);
                tracing::warn!(
                    "no full batch of version {} for {:.0} s ({} of {} env sequences queued, from {queued:?}); nothing queued from the known actor(s) {missing:?}: stopped, dead, or its chunks refused?",
                    self.counters.version,
                    waiting.elapsed().as_secs_f64(),
                    self.store.envs_waiting(),
                    self.r.batch_envs
                );
            }
            let (store, status) = (&mut self.store, &self.status);
            self.link.next_chunk(Duration::from_millis(200), |source, bytes| {
                let admitted = store.admit_bytes(source, bytes);
                let mut s = status.lock().expect("status lock");
                s.record_admission(source, &admitted);
                s.record_replay(&store.stats());
            })?;
        }
    }

    /// One PPO update on `batch`, then the new weights out, a `metrics.jsonl` line, and a
    /// checkpoint every `checkpoint_every` versions.
    pub fn step(&mut self, batch: &[Rollout]) -> anyhow::Result<UpdateStats> {
        self.status.lock().expect("status lock").record_batch(batch, self.counters.version);
        let t0 = Instant::now();
        let stats = self.ppo.update(batch, self.counters.version as usize);
        let update_s = t0.elapsed().as_secs_f64();
        if stats.skipped_minibatches > 0 {
            let senders: std::collections::BTreeSet<&str> = batch.iter().map(|b| b.actor_id.as_str()).collect();
            tracing::warn!(
                "update {}: skipped {} minibatch step(s) whose loss or gradient norm was not finite (batch from {senders:?}); the weights did not take them",
                self.counters.version,
                stats.skipped_minibatches
            );
        }
        let counters = &mut self.counters;
        counters.version += 1;
        counters.env_steps += batch.iter().map(|b| (b.steps * b.envs) as u64).sum::<u64>();
        for b in crate::ppo::in_canonical_order(batch) {
            for e in &b.episodes {
                if self.recent.len() == 100 {
                    self.recent.pop_front();
                }
                self.recent.push_back(e.clone());
                counters.episodes += 1;
            }
        }
        let counters = *counters;
        self.store.set_version(counters.version);
        self.publish()?;
        self.updates_this_run += 1;

        let recent = &self.recent;
        let rate = |o: &str| recent.iter().filter(|e| e.outcome == o).count() as f64 / recent.len().max(1) as f64;
        let wall = self.start.elapsed().as_secs_f64();
        let replay = self.store.stats();
        let line = MetricsLine {
            update: counters.version,
            version: counters.version,
            env_steps: counters.env_steps,
            episodes: counters.episodes,
            wall_s: wall,
            env_steps_per_s: (counters.env_steps - self.start_steps) as f64 / wall.max(1e-9),
            update_s,
            stats: &stats,
            success_rate: rate("success"),
            collision_rate: rate("collision"),
            timeout_rate: rate("timeout"),
            mean_return: recent.iter().map(|e| e.episode_return as f64).sum::<f64>() / recent.len().max(1) as f64,
            rejected: replay.rejected.values().sum(),
            rejects: replay.rejected.clone(),
            dropped_stale: replay.dropped_stale,
        };
        writeln!(self.metrics, "{}", serde_json::to_string(&line)?)?;
        {
            let mut s = self.status.lock().expect("status lock");
            s.record_replay(&replay);
            s.record_progress(counters.version, counters.env_steps, counters.episodes, line.env_steps_per_s);
        }
        self.bar.set_position(counters.env_steps);
        let lag = if self.r.settings.max_policy_lag > 0 { format!(" | lag {:.1}", stats.policy_lag_mean) } else { String::new() };
        self.bar.set_message(format!(
            "v{} success {:.2} coll {:.2} | pi {:+.3} V {:.3}{lag}",
            counters.version, line.success_rate, line.collision_rate, stats.policy_loss, stats.value_loss
        ));
        if self.r.settings.checkpoint_every > 0 && counters.version.is_multiple_of(self.r.settings.checkpoint_every) {
            self.checkpoint()?;
        }
        Ok(stats)
    }

    /// Writes a checkpoint of the current model, optimizer and counters (atomically).
    pub fn checkpoint(&mut self) -> anyhow::Result<PathBuf> {
        let model = crowdnav_policy::to_bytes(&self.ppo.model)?;
        let optim = self.ppo.optim.into_bytes().map_err(|e| anyhow::anyhow!("optimizer state: {e}"))?.to_vec();
        let manifest = Manifest {
            format: checkpoint::FORMAT,
            counters: self.counters,
            network: self.r.network.clone(),
            spatial_width: self.r.spec.network.spatial_width,
            config_toml: self.r.config_toml.clone(),
            policy: Some(self.spec_json.clone()),
            files: vec![],
            created_unix_s: std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |t| t.as_secs()),
        };
        let dir = checkpoint::write(&self.r.run_dir, manifest, &model, &optim)?;
        self.last_checkpoint = Some(dir.clone());
        Ok(dir)
    }

    /// The final checkpoint, a stop to the actors, and the servers down.
    pub fn close(mut self) -> anyhow::Result<RunSummary> {
        self.bar.finish_and_clear();
        // The final checkpoint, unless the newest one already holds this version (rewriting it
        // would open a window in which `latest` names a directory being replaced).
        if checkpoint::latest_version(&checkpoint::root_of(&self.r.run_dir)) != Some(self.counters.version) {
            self.checkpoint()?;
        }
        let last_checkpoint = self.last_checkpoint.clone().or_else(|| checkpoint::resolve(&self.r.run_dir).ok());
        let wall = self.start.elapsed().as_secs_f64();
        let counters = self.counters;
        let summary = RunSummary {
            counters,
            updates_this_run: self.updates_this_run,
            env_steps_per_s: (counters.env_steps - self.start_steps) as f64 / wall.max(1e-9),
            last_checkpoint,
        };
        self.link.close()?;
        tracing::info!("learner done: {:?}", summary);
        Ok(summary)
    }
}
