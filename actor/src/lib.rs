//! `crowdnav-actor`: one actor process. It steps a vector of environments (with the configured
//! predictor), acts with the newest policy it has, and sends T-step rollout chunks to the learner
//! through `crowdnav-dataplane`'s [`ActorLink`] (zenoh or gRPC). New weights are reassembled in
//! the background and applied between chunks only, so a chunk is always collected by a single
//! policy version.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use burn::tensor::Device;
use crowdnav_dataplane::{ActorLink, Bytes, LatestWeights, Weights, WeightsCheck};
use crowdnav_env::{EnvConfig, ROBOT_WIDTH, Scenario, StepInfo, TrajectoryPredictor, VecEnv};
use crowdnav_policy::{ActingPolicy, ObsBatch, PAD, PolicyConfig, log_prob_slice, sample};
use crowdnav_proto::{EpisodeStats, Message, RolloutChunk, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

pub use crowdnav_dataplane::LinkConfig;

/// How an actor reaches its learner.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    /// zenoh (`[zenoh]`): peer to peer on a LAN, or through `crowdnav router`.
    #[default]
    Zenoh,
    /// The learner's gRPC server (`[learner] grpc_listen`), at `learner_url`: one TCP (or TLS)
    /// connection, for sites where zenoh cannot run.
    Grpc,
}

/// The `[actor]` section: how much each actor process runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActorSettings {
    /// Environments per actor process.
    pub envs: usize,
    /// Threads stepping them, and of the process's burn kernels (policy and predictor: its rayon
    /// pool). 1 by default: two actors on two cores would otherwise each spread over both.
    pub threads: usize,
    /// How long to wait for the learner's first weights, s.
    pub connect_timeout_s: f64,
    /// Sync mode: after waiting this long for the next version, send the last chunk again (same
    /// sequence number: a learner that has it rejects the copy as a duplicate), in case it was
    /// lost while a link was down.
    pub resend_after_s: f64,
    /// zenoh (default) or grpc.
    pub transport: Transport,
    /// With `transport = "grpc"`: the learner's gRPC server, `http://HOST:PORT` or
    /// `https://HOST:PORT`.
    pub learner_url: Option<String>,
    /// With `transport = "grpc"`: a file holding the learner's bearer token
    /// (`learner.grpc_token_file`); `CROWDNAV_GRPC_TOKEN` is used when unset.
    pub grpc_token_file: Option<std::path::PathBuf>,
    /// With an `https://` learner_url: the PEM file of the CA that signed the learner's certificate.
    pub grpc_ca: Option<std::path::PathBuf>,
    /// `crowdnav train` restarts an actor that dies (exits with an error or by a signal) up to
    /// this many times over the run, waiting 1 s, 2 s, 4 s … (at most 30 s) first; 0: never.
    pub restart_limit: u32,
    /// Act with each pair of adjacent linears folded into one matrix once per weights version
    /// (`crowdnav_policy::ActingPolicy`): fewer multiply-adds per step, actions (and so the run)
    /// equal to the unfolded ones up to rounding only. Off by default, as the authors act.
    pub fused_linear_pairs: bool,
}

impl Default for ActorSettings {
    fn default() -> Self {
        ActorSettings {
            envs: 8,
            threads: 1,
            connect_timeout_s: 120.0,
            resend_after_s: 10.0,
            transport: Transport::Zenoh,
            learner_url: None,
            grpc_token_file: None,
            grpc_ca: None,
            restart_limit: 5,
            fused_linear_pairs: false,
        }
    }
}

impl ActorSettings {
    /// Checks the gRPC fields, naming the field of a bad value. They may be set with
    /// `transport = "zenoh"` too, so that one config serves actors started either way
    /// (`crowdnav actor --learner-url` picks gRPC).
    pub fn validate(&self) -> anyhow::Result<()> {
        if let Some(url) = &self.learner_url {
            let https = url.starts_with("https://");
            anyhow::ensure!(https || url.starts_with("http://"), "config field `actor.learner_url`: `{url}` must start with http:// or https://");
            anyhow::ensure!(
                !https || self.grpc_ca.is_some(),
                "config field `actor.grpc_ca`: the https:// learner_url `{url}` needs the PEM file of the CA that signed the learner's certificate"
            );
        }
        anyhow::ensure!(
            self.transport != Transport::Grpc || self.learner_url.is_some(),
            "config field `actor.learner_url`: `actor.transport = \"grpc\"` needs the learner's URL, e.g. \"http://127.0.0.1:7448\""
        );
        Ok(())
    }
}

/// Everything an actor needs.
pub struct ActorRun {
    pub actor_id: String,
    pub run: String,
    pub seed: u64,
    pub env: EnvConfig,
    pub scenarios: Arc<Vec<Arc<Scenario>>>,
    pub predictor: Option<Arc<dyn TrajectoryPredictor>>,
    pub policy: PolicyConfig,
    pub steps: usize,
    pub link: LinkConfig,
    pub settings: ActorSettings,
    /// Sync mode: wait for the next version after each chunk (exact on-policy PPO).
    pub sync: bool,
    pub stop: Arc<AtomicBool>,
    /// Shared key: chunks are signed (HMAC-SHA256 or keyed BLAKE3, as the key says) when set.
    pub chunk_key: Option<crowdnav_proto::ChunkKey>,
}

/// Collects and sends rollout chunks until `stop` is set or the learner says stop.
pub fn collect(a: ActorRun) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let check_cfg = a.policy.clone();
    let check: WeightsCheck = Arc::new(move |blob| crowdnav_policy::from_bytes(&check_cfg, blob, &Device::flex()).map(drop).map_err(|e| format!("{e:#}")));
    let mut link = rt.block_on(ActorLink::open(&a.link, &a.run, &a.actor_id, check, a.chunk_key.clone()))?;
    let learner_stop = link.learner_stop();
    let stopped = || a.stop.load(Ordering::Relaxed) || learner_stop.load(Ordering::Relaxed);
    let deadline = Duration::from_secs_f64(a.settings.connect_timeout_s);
    let first = rt.block_on(link.first_weights(deadline))?;
    tracing::info!("{}: got policy version {first}", a.actor_id);
    let device = Device::flex();
    let mut latest = link.latest();
    let fold = a.settings.fused_linear_pairs;
    let (mut held, mut model) = load_latest(&latest, &a.policy, fold, &device)?;

    let mut venv = VecEnv::new(&a.env, a.scenarios.clone(), a.predictor.clone(), a.settings.envs, a.settings.threads, a.seed)?;
    let reward = &a.env.reward;
    venv.set_prediction_reward_scale(reward.prediction_reward_scale_at(held.version));
    let b = venv.len();
    let hidden = a.policy.hidden;
    let mut h = vec![0.0f32; b * hidden];
    let mut masks = vec![1.0f32; b];
    let mut rng = ChaCha8Rng::seed_from_u64(a.seed ^ 0xac70_7200);
    let inc = crowdnav_proto::new_incarnation();
    let mut sequence = 0u64;
    let mut env_steps = 0u64;
    // The (learner, version) of weights that would not load: not "newer" again.
    let mut refused: Option<(u64, u64)> = None;
    let t_start = Instant::now();
    while !stopped() {
        let chunk = collect_chunk(&mut venv, &model, &device, &mut h, &mut masks, &mut rng, a.steps);
        env_steps += (a.steps * b) as u64;
        let version = held.version;
        let msg = chunk.into_message(&a.actor_id, inc, sequence, version, hidden);
        let bytes = Bytes::from(match &a.chunk_key {
            Some(key) => crowdnav_proto::encode_signed(msg, key),
            None => msg.encode_to_vec(),
        });
        sequence += 1;
        if unless_stopped(&rt, &stopped, link.send(&bytes)).transpose()?.is_none() {
            break;
        }
        tracing::debug!(
            "{}: chunk {} of version {version} sent ({:.0} env steps/s)",
            a.actor_id,
            sequence - 1,
            env_steps as f64 / t_start.elapsed().as_secs_f64()
        );
        // New weights are applied between chunks only; in sync mode the next chunk waits for them.
        // A restarted learner (another incarnation) is followed even to a lower version.
        let newer = |w: &Option<Weights>| w.as_ref().is_some_and(|w| w.supersedes(Some(&held)) && refused != Some((w.learner, w.version)));
        if a.sync {
            let (mut waited, mut since_sent) = (Instant::now(), Instant::now());
            loop {
                if stopped() {
                    return Ok(());
                }
                let got = rt.block_on(async { tokio::time::timeout(Duration::from_millis(200), latest.wait_for(newer)).await });
                if matches!(got, Ok(Ok(_))) {
                    break;
                }
                // A broadcast missed while the link was down must not stall us: ask now and then.
                if waited.elapsed() > Duration::from_secs(2) {
                    rt.block_on(link.refresh_weights())?;
                    waited = Instant::now();
                }
                if since_sent.elapsed().as_secs_f64() > a.settings.resend_after_s {
                    tracing::info!(
                        "{}: no version after {} for {:.0} s; sending chunk {} again",
                        a.actor_id,
                        held.version,
                        a.settings.resend_after_s,
                        sequence - 1
                    );
                    if unless_stopped(&rt, &stopped, link.send(&bytes)).transpose()?.is_none() {
                        return Ok(());
                    }
                    since_sent = Instant::now();
                }
            }
        }
        if newer(&latest.borrow()) {
            match load_latest(&latest, &a.policy, fold, &device) {
                Ok(loaded) => {
                    (held, model) = loaded;
                    if held.version <= version {
                        tracing::info!("{}: new learner incarnation; continuing at its policy version {}", a.actor_id, held.version);
                    }
                    venv.set_prediction_reward_scale(reward.prediction_reward_scale_at(held.version));
                }
                // Never fatal: one bad blob must not stop the actor; it keeps the model it has.
                Err(e) => {
                    let w = latest.borrow().as_ref().map(|w| (w.learner, w.version));
                    tracing::error!("{}: cannot use weights {w:?} ({e:#}); keeping policy version {}", a.actor_id, held.version);
                    refused = w;
                }
            }
        }
        latest.mark_unchanged();
    }
    tracing::info!("{}: stopping after {sequence} chunks", a.actor_id);
    Ok(())
}

/// Runs `fut` unless a stop is requested first (checked every 100 ms; None then): a send waits
/// as long as the learner is unreachable (a gRPC sink retries until it is back).
fn unless_stopped<T>(rt: &tokio::runtime::Runtime, stopped: &dyn Fn() -> bool, fut: impl Future<Output = T>) -> Option<T> {
    rt.block_on(async {
        tokio::pin!(fut);
        loop {
            tokio::select! {
                out = &mut fut => return Some(out),
                _ = tokio::time::sleep(Duration::from_millis(100)) => if stopped() { return None },
            }
        }
    })
}

/// The newest weights: their identity (blob dropped) and the network built from them.
fn load_latest(latest: &LatestWeights, cfg: &PolicyConfig, fused_linear_pairs: bool, device: &Device) -> anyhow::Result<(Weights, ActingPolicy)> {
    let w = latest.borrow().clone().ok_or_else(|| anyhow::anyhow!("no weights yet"))?;
    let model = ActingPolicy::new(crowdnav_policy::from_bytes(cfg, &w.blob, device)?, fused_linear_pairs);
    Ok((Weights { blob: Arc::default(), ..w }, model))
}

/// T steps of B envs, as the learner needs them.
struct Chunk {
    steps: usize,
    envs: usize,
    width: usize,
    obs: Vec<ObsBatch>,
    actions: Vec<f32>,
    log_probs: Vec<f32>,
    values: Vec<f32>,
    rewards: Vec<f32>,
    masks: Vec<f32>,
    timeouts: Vec<f32>,
    next_values: Vec<f32>,
    hidden0: Vec<f32>,
    episodes: Vec<EpisodeStats>,
    /// x_T, for a learner that re-evaluates V(x_T) with newer weights (async mode).
    bootstrap: Option<ObsBatch>,
}

/// Collects one chunk (spec §6's rollout loop), carrying the GRU state and masks across chunks.
fn collect_chunk(venv: &mut VecEnv, model: &ActingPolicy, device: &Device, h: &mut Vec<f32>, masks: &mut [f32], rng: &mut ChaCha8Rng, steps: usize) -> Chunk {
    let b = venv.len();
    let log_std: Vec<f32> = model.net().log_std().into_data().try_into_vec::<f32>().expect("f32");
    let mut c = Chunk {
        steps,
        envs: b,
        width: venv.env(0).observation().width,
        obs: Vec::with_capacity(steps),
        actions: Vec::with_capacity(steps * b * 2),
        log_probs: Vec::with_capacity(steps * b),
        values: Vec::with_capacity(steps * b),
        rewards: Vec::with_capacity(steps * b),
        masks: Vec::with_capacity((steps + 1) * b),
        timeouts: Vec::with_capacity(steps * b),
        next_values: Vec::new(),
        hidden0: h.clone(),
        episodes: Vec::new(),
        bootstrap: None,
    };
    for _ in 0..steps {
        let obs = ObsBatch::from_observations(&venv.envs().map(|e| e.observation()).collect::<Vec<_>>());
        let out = model.act(&obs, h, masks, device);
        let actions = sample(&out.mean, &log_std, rng);
        c.log_probs.extend(log_prob_slice(&actions, &out.mean, &log_std));
        c.values.extend_from_slice(&out.value);
        c.masks.extend_from_slice(masks);
        let pairs: Vec<[f32; 2]> = actions.chunks_exact(2).map(|a| [a[0], a[1]]).collect();
        c.actions.extend_from_slice(&actions);
        c.obs.push(obs);
        *h = out.hidden;
        for (i, r) in venv.step(&pairs).iter().enumerate() {
            c.rewards.push(r.transition.reward as f32);
            c.timeouts.push(if r.transition.info == StepInfo::Timeout { 1.0 } else { 0.0 });
            masks[i] = if r.transition.done { 0.0 } else { 1.0 };
            if let Some(e) = &r.episode {
                c.episodes.push(EpisodeStats {
                    scenario: e.scenario as u32,
                    outcome: e.outcome.name().into(),
                    steps: e.steps as u32,
                    episode_return: e.episode_reward as f32,
                    path_length_m: e.path_length_m as f32,
                    intrusion_steps: e.intrusions.len() as u32,
                });
            }
        }
    }
    c.masks.extend_from_slice(masks);
    let last = ObsBatch::from_observations(&venv.envs().map(|e| e.observation()).collect::<Vec<_>>());
    c.next_values = model.act(&last, h, masks, device).value;
    c.bootstrap = Some(last);
    c
}

impl Chunk {
    fn into_message(self, actor: &str, incarnation: u64, sequence: u64, version: u64, hidden: usize) -> RolloutChunk {
        let (t, b, d) = (self.steps, self.envs, self.width);
        let slots = self.obs.iter().chain(&self.bootstrap).map(|o| o.slots).max().unwrap_or(1);
        // Observations as [.., B, 9], [.., B, slots, D], [.., B], every one padded to `slots`.
        let flatten = |obs: &[ObsBatch]| {
            let (mut robot, mut spatial, mut visible) = (Vec::new(), Vec::new(), Vec::new());
            for o in obs {
                robot.extend_from_slice(&o.robot);
                for e in 0..b {
                    spatial.extend_from_slice(&o.spatial[e * o.slots * d..(e + 1) * o.slots * d]);
                    spatial.resize(spatial.len() + (slots - o.slots) * d, PAD);
                    visible.push(o.detected[e] as f32);
                }
            }
            (robot, spatial, visible)
        };
        let (robot, spatial, visible) = flatten(&self.obs);
        let boot = self.bootstrap.as_ref().map(|o| flatten(std::slice::from_ref(o)));
        RolloutChunk {
            actor_id: actor.into(),
            incarnation,
            sequence,
            policy_version: version,
            steps: t as u32,
            envs: b as u32,
            robot: Some(Tensor::from_f32(&[t, b, ROBOT_WIDTH], &robot)),
            spatial: Some(Tensor::from_f32(&[t, b, slots, d], &spatial)),
            visible: Some(Tensor::from_f32(&[t, b], &visible)),
            actions: Some(Tensor::from_f32(&[t, b, 2], &self.actions)),
            log_probs: Some(Tensor::from_f32(&[t, b], &self.log_probs)),
            values: Some(Tensor::from_f32(&[t, b], &self.values)),
            rewards: Some(Tensor::from_f32(&[t, b], &self.rewards)),
            masks: Some(Tensor::from_f32(&[t + 1, b], &self.masks)),
            timeouts: Some(Tensor::from_f32(&[t, b], &self.timeouts)),
            next_values: Some(Tensor::from_f32(&[b], &self.next_values)),
            hidden: Some(Tensor::from_f32(&[b, hidden], &self.hidden0)),
            episodes: self.episodes,
            mac: Default::default(),
            bootstrap_robot: boot.as_ref().map(|(r, _, _)| Tensor::from_f32(&[b, ROBOT_WIDTH], r)),
            bootstrap_spatial: boot.as_ref().map(|(_, s, _)| Tensor::from_f32(&[b, slots, d], s)),
            bootstrap_visible: boot.as_ref().map(|(_, _, v)| Tensor::from_f32(&[b], v)),
        }
    }
}
