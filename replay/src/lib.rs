//! `crowdnav-replay`: where rollout chunks wait between the actors and the learner.
//!
//! Every chunk is decoded and checked before it is stored (admission): sizes, shapes, finite
//! values within the ranges the env and the policy can produce ([`ValueBounds`]), the
//! policy-version lag, the sender's incarnation and sequence. A rejected chunk is
//! counted by reason, logged once per sender and reason, and never reaches the optimizer. The
//! store holds whole env sequences and hands the learner batches of them; its capacity is bounded,
//! and a full store makes the ingest loop stop reading (the transport then pushes back on actors).

use std::collections::{HashMap, HashSet, VecDeque};

use crowdnav_env::{COVARIANCE_BOUND, EnvConfig, MAX_EPISODE_FRAMES, OBSERVATION_BOUND, ObsLayout, Outcome, ROBOT_WIDTH};
use crowdnav_proto::{EpisodeStats, Message, RolloutChunk, WireError, tensor};
use serde::Serialize;

/// What the learner accepts.
#[derive(Debug, Clone, PartialEq)]
pub struct AdmissionConfig {
    /// Rollout length T every chunk must have.
    pub steps: usize,
    /// Features per pedestrian row D.
    pub spatial_width: usize,
    /// Pedestrian slots of the observation (an upper bound on S).
    pub max_slots: usize,
    /// GRU state width.
    pub hidden: usize,
    /// Largest encoded chunk accepted, bytes.
    pub max_chunk_bytes: usize,
    /// Versions a chunk may lag the learner: 0 in sync mode (exact PPO).
    pub max_policy_lag: u64,
    /// Largest number of envs in one chunk.
    pub max_envs: usize,
    /// Chunks held at most; `is_full` tells the ingest loop to wait.
    pub capacity: usize,
    /// The run's shared key: when set, every chunk must carry a valid MAC under it.
    pub chunk_key: Option<crowdnav_proto::ChunkKey>,
    /// The magnitudes an honest actor's values stay within.
    pub bounds: ValueBounds,
}

impl AdmissionConfig {
    /// The limits of a run: its rollout length, widths, env, and the learner's byte, lag and
    /// queue limits. Slots and envs are capped at [`MAX_SLOTS`] and [`MAX_ENVS`].
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        steps: usize,
        spatial_width: usize,
        hidden: usize,
        env: &EnvConfig,
        max_chunk_bytes: usize,
        max_policy_lag: u64,
        capacity: usize,
        chunk_key: Option<crowdnav_proto::ChunkKey>,
    ) -> AdmissionConfig {
        AdmissionConfig {
            steps,
            spatial_width,
            max_slots: MAX_SLOTS,
            hidden,
            max_chunk_bytes,
            max_policy_lag,
            max_envs: MAX_ENVS,
            capacity: capacity.max(1),
            chunk_key,
            bounds: ValueBounds::of(env),
        }
    }
}

/// Pedestrian slots a chunk may carry (the env observes at most `splits.max_pedestrians`, 60).
pub const MAX_SLOTS: usize = 60;
/// Envs one chunk may carry.
pub const MAX_ENVS: usize = 4096;

/// What a finite value may reach before it is refused as `out_of_range`: the env's own extremes
/// for what the env produces, generous limits for the policy's outputs. A finite 3e38 reward
/// would otherwise overflow the returns and turn every parameter into NaN.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValueBounds {
    /// |reward| of one step: [`EnvConfig::reward_bound`].
    pub reward: f32,
    /// |feature| of an observation but a predicted covariance: [`OBSERVATION_BOUND`].
    pub observation: f32,
    /// |entry| of a predicted covariance in a pedestrian row: [`COVARIANCE_BOUND`].
    pub covariance: f32,
    /// |value estimate|: no return exceeds `reward` × [`MAX_EPISODE_FRAMES`].
    pub value: f32,
    /// |action| and |log-prob|: μ = tanh(·) lies in [−1, 1] and σ is the policy's own, so a
    /// sampled action or its log-density beyond this is not the policy's.
    pub policy_output: f32,
    /// The GRU state is a convex mix of tanh outputs: |h| ≤ 1.
    pub hidden: f32,
    /// Path length of one step, m: v_pref · Δt.
    pub stride: f32,
}

impl ValueBounds {
    pub fn of(env: &EnvConfig) -> ValueBounds {
        let reward = env.reward_bound();
        ValueBounds {
            reward: reward as f32,
            observation: OBSERVATION_BOUND,
            covariance: COVARIANCE_BOUND,
            value: (reward * MAX_EPISODE_FRAMES as f64) as f32,
            policy_output: 1e4,
            hidden: 1.0,
            stride: (env.robot.v_pref * env.time_step) as f32,
        }
    }
}

/// One admitted chunk, decoded into flat arrays (shapes in the proto's comments).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Rollout {
    pub actor_id: String,
    pub incarnation: u64,
    pub sequence: u64,
    pub policy_version: u64,
    pub steps: usize,
    pub envs: usize,
    /// Pedestrian slots carried per observation (max visible in the chunk).
    pub slots: usize,
    pub robot: Vec<f32>,
    pub spatial: Vec<f32>,
    pub visible: Vec<f32>,
    pub actions: Vec<f32>,
    pub log_probs: Vec<f32>,
    pub values: Vec<f32>,
    pub rewards: Vec<f32>,
    pub masks: Vec<f32>,
    pub timeouts: Vec<f32>,
    pub next_values: Vec<f32>,
    pub hidden: Vec<f32>,
    pub episodes: Vec<EpisodeStats>,
    /// The observation after the last step, when the actor sent it (async mode needs it).
    pub bootstrap: Option<BootstrapObs>,
}

/// x_T of every env of a chunk: `robot [B, 9]`, `spatial [B, slots, D]`, `visible [B]`.
#[derive(Debug, Clone, PartialEq)]
pub struct BootstrapObs {
    pub robot: Vec<f32>,
    pub spatial: Vec<f32>,
    pub visible: Vec<f32>,
}

/// (sender, reason) pairs whose first reject is logged; later ones are only counted.
pub const MAX_LOGGED: usize = 256;
/// Actors the store keeps sequence state for; an admissible chunk from one more is refused.
pub const MAX_SENDERS: usize = 1024;

/// How far a sender's clock (its incarnation is its start time) may run ahead of ours.
pub const MAX_CLOCK_AHEAD_S: u64 = 60;

/// Why a chunk was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Reject {
    #[error("{bytes} bytes, over the {limit} byte limit")]
    Oversized { bytes: usize, limit: usize },
    #[error("malformed: {0}")]
    Malformed(String),
    #[error("non-finite value in `{0}`")]
    NonFinite(&'static str),
    #[error("`{field}` holds {value}, beyond ±{bound}: no env or policy of this run produces it")]
    OutOfRange { field: &'static str, value: f32, bound: f32 },
    #[error("policy version {version} is stale (learner at {current}, max lag {max_lag})")]
    Stale { version: u64, current: u64, max_lag: u64 },
    #[error("policy version {version} is ahead of the learner ({current})")]
    FromTheFuture { version: u64, current: u64 },
    #[error("incarnation {got} is older than {current}: a restarted actor's leftovers")]
    OldIncarnation { got: u64, current: u64 },
    #[error("a new actor id, but {limit} actors are known already")]
    TooManySenders { limit: usize },
    #[error("incarnation {got} lies more than {MAX_CLOCK_AHEAD_S} s ahead of this host's clock ({now}): forged, or a clock far off")]
    FutureIncarnation { got: u64, now: u64 },
    #[error("sequence {got} already seen (last {last})")]
    Duplicate { got: u64, last: u64 },
    #[error("missing or invalid MAC (the run requires signed chunks: does the actor have the run's key and the same `[run] integrity`?)")]
    Unauthenticated,
}

impl Reject {
    /// A short stable name for counters and metrics.
    pub fn kind(&self) -> &'static str {
        match self {
            Reject::Oversized { .. } => "oversized",
            Reject::Malformed(_) => "malformed",
            Reject::NonFinite(_) => "non_finite",
            Reject::OutOfRange { .. } => "out_of_range",
            Reject::Stale { .. } => "stale",
            Reject::FromTheFuture { .. } => "future_version",
            Reject::OldIncarnation { .. } => "old_incarnation",
            Reject::FutureIncarnation { .. } => "future_incarnation",
            Reject::TooManySenders { .. } => "too_many_senders",
            Reject::Duplicate { .. } => "duplicate",
            Reject::Unauthenticated => "unauthenticated",
        }
    }
}

impl From<WireError> for Reject {
    fn from(e: WireError) -> Reject {
        Reject::Malformed(e.to_string())
    }
}

/// Counters the learner reports.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct ReplayStats {
    pub accepted: u64,
    pub accepted_env_steps: u64,
    pub rejected: HashMap<String, u64>,
    pub dropped_stale: u64,
    pub queue_depth: usize,
}

#[derive(Debug, Clone, Copy)]
struct Sender {
    incarnation: u64,
    last_sequence: Option<u64>,
}

/// The rollout store. The ingest loop hands it every received message as bytes, with where it
/// came from; the learner takes whole env sequences out in batches.
///
/// ```
/// use crowdnav_replay::{AdmissionConfig, ReplayStore};
///
/// // 30-step chunks of 42-wide pedestrian rows and a 128-wide GRU, sync mode, no run key.
/// let limits = AdmissionConfig::new(30, 42, 128, &crowdnav_env::EnvConfig::default(), 64 << 20, 0, 8, None);
/// let mut store = ReplayStore::new(limits);
/// let refused = store.admit_bytes("crowdnav/run/rollouts/actor-0", b"not a chunk").unwrap_err();
/// assert_eq!(refused.kind(), "malformed");
/// assert_eq!(store.stats().rejected["malformed"], 1);
/// assert!(store.take_batch(32).is_none(), "no batch until 32 env sequences are admitted");
/// ```
#[derive(Debug)]
pub struct ReplayStore {
    cfg: AdmissionConfig,
    version: u64,
    queue: VecDeque<Rollout>,
    senders: HashMap<String, Sender>,
    logged: HashSet<(String, &'static str)>,
    stats: ReplayStats,
}

/// Every value of `v` finite and within its column's bound, `bounds` repeating along `v` (one
/// bound: every value's).
fn within(name: &'static str, v: &[f32], bounds: &[f32]) -> Result<(), Reject> {
    // One branch-free pass per block or row, so the compiler may vectorise it (an early-exit `any`
    // cannot be): NaN and ±inf fail `|x| <= bound` too; which one it was is sorted out after.
    let ok = match bounds {
        [b] => v.chunks(256).all(|block| block.iter().fold(true, |ok, x| ok & (x.abs() <= *b))),
        _ => v.chunks(bounds.len()).all(|row| row.iter().zip(bounds).fold(true, |ok, (x, b)| ok & (x.abs() <= *b))),
    };
    if ok {
        return Ok(());
    }
    if !v.iter().all(|x| x.is_finite()) {
        return Err(Reject::NonFinite(name));
    }
    let (value, bound) = v.iter().zip(bounds.iter().cycle()).find(|(x, b)| x.abs() > **b).map(|(x, b)| (*x, *b)).unwrap_or_default();
    Err(Reject::OutOfRange { field: name, value, bound })
}

/// Finished-episode reports feed the logs and the curves: each must be an episode this env can
/// have run (a known outcome, a length within [`MAX_EPISODE_FRAMES`], a return, path and
/// intrusion count that length allows).
fn check_episodes(episodes: &[EpisodeStats], bd: &ValueBounds) -> Result<(), Reject> {
    let out = |field, value: f32, bound: f32| Err(Reject::OutOfRange { field, value, bound });
    for e in episodes {
        if !Outcome::ALL.iter().any(|o| o.name() == e.outcome) {
            let shown: String = e.outcome.chars().take(32).collect();
            return Err(Reject::Malformed(format!("episode outcome `{shown}`, expected one of {:?}", Outcome::ALL.map(Outcome::name))));
        }
        let steps = e.steps as f32;
        if e.steps == 0 || e.steps as usize > MAX_EPISODE_FRAMES {
            return out("episodes.steps", steps, MAX_EPISODE_FRAMES as f32);
        }
        if !e.episode_return.is_finite() || e.episode_return.abs() > bd.reward * steps {
            return out("episodes.episode_return", e.episode_return, bd.reward * steps);
        }
        // Rounded sums of f32 strides: a per-mille margin.
        let path = bd.stride * steps * 1.001;
        if !e.path_length_m.is_finite() || e.path_length_m < 0.0 || e.path_length_m > path {
            return out("episodes.path_length_m", e.path_length_m, path);
        }
        if e.intrusion_steps > e.steps {
            return out("episodes.intrusion_steps", e.intrusion_steps as f32, steps);
        }
    }
    Ok(())
}

impl ReplayStore {
    pub fn new(cfg: AdmissionConfig) -> ReplayStore {
        ReplayStore { cfg, version: 0, queue: VecDeque::new(), senders: HashMap::new(), logged: HashSet::new(), stats: ReplayStats::default() }
    }

    pub fn config(&self) -> &AdmissionConfig {
        &self.cfg
    }

    /// The learner's current policy version. Chunks now lagging more than allowed are dropped.
    pub fn set_version(&mut self, version: u64) {
        self.version = version;
        let max_lag = self.cfg.max_policy_lag;
        let before = self.queue.len();
        self.queue.retain(|r| version.saturating_sub(r.policy_version) <= max_lag);
        self.stats.dropped_stale += (before - self.queue.len()) as u64;
    }

    pub fn version(&self) -> u64 {
        self.version
    }

    pub fn is_full(&self) -> bool {
        self.queue.len() >= self.cfg.capacity
    }

    pub fn len(&self) -> usize {
        self.queue.len()
    }

    pub fn is_empty(&self) -> bool {
        self.queue.is_empty()
    }

    /// The actors with a chunk waiting.
    pub fn queued_actors(&self) -> std::collections::BTreeSet<&str> {
        self.queue.iter().map(|r| r.actor_id.as_str()).collect()
    }

    /// Envs (whole sequences) waiting.
    pub fn envs_waiting(&self) -> usize {
        self.queue.iter().map(|r| r.envs).sum()
    }

    pub fn stats(&self) -> ReplayStats {
        ReplayStats { queue_depth: self.queue.len(), ..self.stats.clone() }
    }

    /// Decodes, checks and stores an encoded chunk from `source` (e.g. its zenoh key).
    pub fn admit_bytes(&mut self, source: &str, bytes: &[u8]) -> Result<(), Reject> {
        let result = self.check_bytes(bytes).and_then(|r| self.check_sender(r));
        match result {
            Ok(r) => {
                self.stats.accepted += 1;
                self.stats.accepted_env_steps += (r.steps * r.envs) as u64;
                self.queue.push_back(r);
                Ok(())
            }
            Err(e) => {
                *self.stats.rejected.entry(e.kind().to_string()).or_default() += 1;
                // Once per sender and reason, for at most MAX_LOGGED pairs: a flood of messages
                // on ever new keys is counted, not logged line by line, nor remembered.
                if self.logged.len() < MAX_LOGGED && self.logged.insert((source.to_string(), e.kind())) {
                    tracing::warn!("rejected a rollout chunk from {source}: {e} (further `{}` rejects from it are counted, not logged)", e.kind());
                    if self.logged.len() == MAX_LOGGED {
                        tracing::warn!("{MAX_LOGGED} senders and reasons logged; rejects from any other sender are only counted from now on");
                    }
                }
                Err(e)
            }
        }
    }

    fn check_bytes(&self, bytes: &[u8]) -> Result<Rollout, Reject> {
        if bytes.len() > self.cfg.max_chunk_bytes {
            return Err(Reject::Oversized { bytes: bytes.len(), limit: self.cfg.max_chunk_bytes });
        }
        let c = RolloutChunk::decode(bytes).map_err(|e| Reject::Malformed(format!("undecodable: {e}")))?;
        if self.cfg.chunk_key.as_ref().is_some_and(|key| !crowdnav_proto::verify_encoded(bytes, key)) {
            return Err(Reject::Unauthenticated);
        }
        let (t, b) = (c.steps as usize, c.envs as usize);
        if t != self.cfg.steps {
            return Err(Reject::Malformed(format!("{t} steps, the learner trains on {}", self.cfg.steps)));
        }
        if b == 0 || b > self.cfg.max_envs {
            return Err(Reject::Malformed(format!("{b} envs, allowed 1..={}", self.cfg.max_envs)));
        }
        if c.actor_id.is_empty() || c.actor_id.len() > 128 {
            return Err(Reject::Malformed("actor id must have 1 to 128 bytes".into()));
        }
        let spatial_dims = c.spatial.as_ref().map(|s| s.dims()).unwrap_or_default();
        let slots = match spatial_dims.as_slice() {
            [tt, bb, s, d] if *tt == t && *bb == b && *d == self.cfg.spatial_width && (1..=self.cfg.max_slots).contains(s) => *s,
            other => {
                return Err(Reject::Malformed(format!("spatial shape {other:?}, expected [{t}, {b}, 1..={}, {}]", self.cfg.max_slots, self.cfg.spatial_width)));
            }
        };
        let d = self.cfg.spatial_width;
        let bootstrap = match (&c.bootstrap_robot, &c.bootstrap_spatial, &c.bootstrap_visible) {
            (None, None, None) => None,
            (robot, spatial, visible) => Some(BootstrapObs {
                robot: tensor(robot, "bootstrap_robot", &[b, ROBOT_WIDTH])?,
                spatial: tensor(spatial, "bootstrap_spatial", &[b, slots, d])?,
                visible: tensor(visible, "bootstrap_visible", &[b])?,
            }),
        };
        let r = Rollout {
            robot: tensor(&c.robot, "robot", &[t, b, ROBOT_WIDTH])?,
            spatial: tensor(&c.spatial, "spatial", &[t, b, slots, d])?,
            visible: tensor(&c.visible, "visible", &[t, b])?,
            actions: tensor(&c.actions, "actions", &[t, b, 2])?,
            log_probs: tensor(&c.log_probs, "log_probs", &[t, b])?,
            values: tensor(&c.values, "values", &[t, b])?,
            rewards: tensor(&c.rewards, "rewards", &[t, b])?,
            masks: tensor(&c.masks, "masks", &[t + 1, b])?,
            timeouts: tensor(&c.timeouts, "timeouts", &[t, b])?,
            next_values: tensor(&c.next_values, "next_values", &[b])?,
            hidden: tensor(&c.hidden, "hidden", &[b, self.cfg.hidden])?,
            actor_id: c.actor_id,
            incarnation: c.incarnation,
            sequence: c.sequence,
            policy_version: c.policy_version,
            steps: t,
            envs: b,
            slots,
            episodes: c.episodes,
            bootstrap,
        };
        let none: &[f32] = &[];
        let boot = |f: fn(&BootstrapObs) -> &[f32]| r.bootstrap.as_ref().map_or(none, f);
        let bd = self.cfg.bounds;
        let one = std::slice::from_ref;
        // Pedestrian rows column by column: the covariances have a bound of their own.
        let columns = ObsLayout::of_width(d).map_or_else(|| vec![bd.observation; d], |l| l.column_bounds(bd.observation, bd.covariance));
        // Masks, timeouts and visible counts are checked for exact values below.
        let fields: [(&'static str, &[f32], &[f32]); 14] = [
            ("robot", &r.robot, one(&bd.observation)),
            ("spatial", &r.spatial, &columns),
            ("visible", &r.visible, one(&f32::MAX)),
            ("actions", &r.actions, one(&bd.policy_output)),
            ("log_probs", &r.log_probs, one(&bd.policy_output)),
            ("values", &r.values, one(&bd.value)),
            ("rewards", &r.rewards, one(&bd.reward)),
            ("masks", &r.masks, one(&f32::MAX)),
            ("timeouts", &r.timeouts, one(&f32::MAX)),
            ("next_values", &r.next_values, one(&bd.value)),
            ("hidden", &r.hidden, one(&bd.hidden)),
            ("bootstrap_robot", boot(|o| &o.robot), one(&bd.observation)),
            ("bootstrap_spatial", boot(|o| &o.spatial), &columns),
            ("bootstrap_visible", boot(|o| &o.visible), one(&f32::MAX)),
        ];
        for (name, v, bounds) in fields {
            within(name, v, bounds)?;
        }
        check_episodes(&r.episodes, &bd)?;
        if r.visible.iter().chain(boot(|o| &o.visible)).any(|&n| n < 1.0 || n > slots as f32 || n.fract() != 0.0) {
            return Err(Reject::Malformed(format!("visible counts must be integers in 1..={slots}")));
        }
        if r.masks.iter().chain(&r.timeouts).any(|&m| m != 0.0 && m != 1.0) {
            return Err(Reject::Malformed("masks and timeouts must be 0 or 1".into()));
        }
        if r.policy_version > self.version {
            return Err(Reject::FromTheFuture { version: r.policy_version, current: self.version });
        }
        if self.version - r.policy_version > self.cfg.max_policy_lag {
            return Err(Reject::Stale { version: r.policy_version, current: self.version, max_lag: self.cfg.max_policy_lag });
        }
        Ok(r)
    }

    /// Incarnation and sequence bookkeeping: a restarted actor (new incarnation) replaces its old
    /// self, whose queued chunks are dropped; replays and reorders within an incarnation are refused.
    fn check_sender(&mut self, r: Rollout) -> Result<Rollout, Reject> {
        // An incarnation is its process's start time (ns): one far ahead of ours would make every
        // later start of the real actor look like old leftovers, locking it out for good.
        let now = crowdnav_proto::new_incarnation();
        if r.incarnation > now.saturating_add(MAX_CLOCK_AHEAD_S * 1_000_000_000) {
            return Err(Reject::FutureIncarnation { got: r.incarnation, now });
        }
        let known = self.senders.get(&r.actor_id).copied();
        if known.is_none() && self.senders.len() >= MAX_SENDERS {
            return Err(Reject::TooManySenders { limit: MAX_SENDERS });
        }
        match known {
            Some(s) if r.incarnation < s.incarnation => Err(Reject::OldIncarnation { got: r.incarnation, current: s.incarnation }),
            Some(s) if r.incarnation == s.incarnation => match s.last_sequence {
                Some(last) if r.sequence <= last => Err(Reject::Duplicate { got: r.sequence, last }),
                _ => {
                    self.senders.insert(r.actor_id.clone(), Sender { incarnation: r.incarnation, last_sequence: Some(r.sequence) });
                    Ok(r)
                }
            },
            _ => {
                if known.is_some() {
                    tracing::info!("actor {} restarted (incarnation {}); dropping its queued chunks", r.actor_id, r.incarnation);
                    self.queue.retain(|q| q.actor_id != r.actor_id);
                }
                self.senders.insert(r.actor_id.clone(), Sender { incarnation: r.incarnation, last_sequence: Some(r.sequence) });
                Ok(r)
            }
        }
    }

    /// Takes chunks until they hold at least `min_envs` env sequences: the newest policy version
    /// first, and in arrival order within a version (in sync mode all are of the current version,
    /// so this is arrival order). Preferring fresh chunks keeps the lag of async mode low when
    /// actors outpace the learner; what is left behind ages out in [`set_version`](Self::set_version).
    /// None (and nothing taken) if there are not enough yet.
    pub fn take_batch(&mut self, min_envs: usize) -> Option<Vec<Rollout>> {
        if self.envs_waiting() < min_envs {
            return None;
        }
        let mut order: Vec<usize> = (0..self.queue.len()).collect();
        order.sort_by_key(|&i| (std::cmp::Reverse(self.queue[i].policy_version), i));
        let mut envs = 0;
        let mut take = vec![false; self.queue.len()];
        for i in order {
            if envs >= min_envs {
                break;
            }
            envs += self.queue[i].envs;
            take[i] = true;
        }
        let (mut out, mut keep) = (Vec::new(), VecDeque::new());
        for (r, t) in self.queue.drain(..).zip(take) {
            if t { out.push(r) } else { keep.push_back(r) }
        }
        self.queue = keep;
        Some(out)
    }
}

#[cfg(test)]
mod tests;
