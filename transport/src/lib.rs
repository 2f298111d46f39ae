//! `crowdnav-transport`: the zenoh data plane between actors and the learner.
//!
//! Key expressions live under `crowdnav/<run>/`: actors publish rollout chunks on
//! `rollouts/<actor>`, the learner broadcasts versioned, chunked weights on `weights` and answers
//! late joiners on the queryable `weights/latest`. Locally every process is a zenoh peer on
//! loopback with multicast scouting off (no daemon); scaled out, peers connect to zenoh routers.

/// The zenoh the sessions are of, for callers that name its types.
pub use zenoh;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context;
use crowdnav_proto::{ChunkKey, Message, Seal, WeightsAssembler, WeightsChunk, seal_weights};
use serde::{Deserialize, Serialize};
use zenoh::Wait;
use zenoh::bytes::ZBytes;
use zenoh::qos::CongestionControl;
use zenoh::query::ConsolidationMode;

/// Weights travel in pieces of this size: small enough to interleave with rollouts.
pub const WEIGHT_CHUNK_BYTES: usize = 256 * 1024;
/// The largest weights blob an actor accepts (the paper network is about 10 MB).
pub const MAX_WEIGHTS_BYTES: u64 = 256 << 20;

/// How a process joins the zenoh network (TOML section `[zenoh]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ZenohConfig {
    /// `peer` (local runs, or beside a router), `client` (behind a router: every message goes
    /// through it) or `router` (`crowdnav router`).
    pub mode: String,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Endpoints to connect to (the learner's, or routers').
    pub connect: Vec<String>,
    /// Multicast scouting finds peers on the LAN; off by default (explicit endpoints only).
    pub multicast_scouting: bool,
    /// Gossip scouting: peers tell each other the endpoints they know, and a peer connects to
    /// every peer it hears of. Off by default, so that a process connects to the endpoints it is
    /// given and to nothing a stranger announces; every topology here names its endpoints (a
    /// router relays between the peers and clients connected to it). Routers keep zenoh's own
    /// setting.
    pub gossip: bool,
    /// A zenoh configuration file (JSON5, as `zenohd -c` reads it) the session starts from, for
    /// what these fields do not cover: TLS certificates, access control, buffer sizes. The fields
    /// above override its mode and multicast scouting, and its endpoints when they list any.
    pub config_file: Option<PathBuf>,
    /// Batches (64 KiB each) a link may queue for data-priority messages, 1–16 (this field
    /// overrides the config file's). zenoh's default of 2 makes a publisher of large messages wait
    /// on the link every 128 KiB; 16 (ours) took the 8-actor weights broadcast of `bench ingest`
    /// from 150–175 to 105–130 ms on a 2-core host.
    pub tx_queue_batches: usize,
    /// Let same-host peers hand over weights through POSIX shared memory (zenoh's SHM): the
    /// learner writes each version once into a pool that actors on its host map, instead of
    /// sending a copy down every loopback link. Used only where this process may lock memory
    /// without limit (root, `CAP_IPC_LOCK`, or `LimitMEMLOCK=infinity`), since zenoh locks the
    /// pages of every pool it maps; elsewhere, and between hosts, weights go over the links.
    pub shared_memory: bool,
    /// The largest message a session assembles (zenoh's default is 1 GiB): a bigger one is
    /// refused by the link before it takes memory. It must hold the largest rollout chunk the
    /// learner admits (`learner.max_chunk_bytes`, 64 MiB), so the default is that plus 1 MiB.
    pub max_message_bytes: usize,
}

impl Default for ZenohConfig {
    fn default() -> Self {
        ZenohConfig {
            mode: "peer".into(),
            listen: vec![],
            connect: vec![],
            multicast_scouting: false,
            gossip: false,
            config_file: None,
            tx_queue_batches: 16,
            shared_memory: true,
            max_message_bytes: (64 << 20) + (1 << 20),
        }
    }
}

impl ZenohConfig {
    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            matches!(self.mode.as_str(), "peer" | "client" | "router"),
            "config field `zenoh.mode`: `{}`, allowed values: peer, client, router",
            self.mode
        );
        anyhow::ensure!(
            self.max_message_bytes >= 1 << 20,
            "config field `zenoh.max_message_bytes`: {} is below 1 MiB, less than a weights piece and its header",
            self.max_message_bytes
        );
        anyhow::ensure!((1..=16).contains(&self.tx_queue_batches), "config field `zenoh.tx_queue_batches`: {}, allowed values: 1 to 16", self.tx_queue_batches);
        for e in self.listen.iter().chain(&self.connect) {
            e.parse::<zenoh::config::EndPoint>().map_err(|err| anyhow::anyhow!("config field `zenoh.listen/connect`: bad endpoint `{e}`: {err}"))?;
            // Without the link compiled in, zenoh would only say the protocol is unsupported.
            anyhow::ensure!(
                cfg!(feature = "tls") || !e.starts_with("tls/"),
                "config field `zenoh.listen/connect`: `{e}` needs TLS, which this binary was built without; rebuild with the default features (or `--features tls`)"
            );
        }
        Ok(())
    }

    /// Whether this process's sessions offer shared memory: asked for, compiled in (feature
    /// `shm`) and allowed by the memory-lock limit. Peers negotiate it per link, so a peer that
    /// says no (or sits on another host) gets the same weights over the network.
    pub fn shared_memory_in_use(&self) -> bool {
        if !self.shared_memory || !cfg!(feature = "shm") {
            return false;
        }
        match unlimited_memory_lock() {
            Ok(()) => true,
            Err(why) => {
                static SAID: std::sync::Once = std::sync::Once::new();
                SAID.call_once(|| tracing::info!("zenoh shared memory off ({why}): weights go over the links; `zenoh.shared_memory = false` silences this"));
                false
            }
        }
    }

    fn to_zenoh(&self) -> anyhow::Result<zenoh::Config> {
        self.validate()?;
        let mut c = match &self.config_file {
            Some(path) => zenoh::Config::from_file(path).map_err(|e| anyhow::anyhow!("config field `zenoh.config_file`: {}: {e}", path.display()))?,
            None => zenoh::Config::default(),
        };
        let set =
            |c: &mut zenoh::Config, key: &str, value: String| c.insert_json5(key, &value).map_err(|e| anyhow::anyhow!("zenoh config {key} = {value}: {e}"));
        set(&mut c, "mode", serde_json::to_string(&self.mode)?)?;
        // Empty lists replace zenoh's defaults (a peer would listen on every interface) unless a
        // config file supplies the endpoints.
        if !self.listen.is_empty() || self.config_file.is_none() {
            set(&mut c, "listen/endpoints", serde_json::to_string(&self.listen)?)?;
        }
        if !self.connect.is_empty() || self.config_file.is_none() {
            set(&mut c, "connect/endpoints", serde_json::to_string(&self.connect)?)?;
        }
        set(&mut c, "scouting/multicast/enabled", self.multicast_scouting.to_string())?;
        if self.mode != "router" {
            set(&mut c, "scouting/gossip/enabled", self.gossip.to_string())?;
        }
        set(&mut c, "transport/link/tx/queue/size/data", self.tx_queue_batches.to_string())?;
        set(&mut c, "transport/link/rx/max_message_size", self.max_message_bytes.to_string())?;
        set(&mut c, "transport/shared_memory/enabled", self.shared_memory_in_use().to_string())?;
        // zenoh's implicit optimisation would copy every large message (rollouts too) into a pool
        // per sender, which each receiver maps and locks, and (zenoh#2787 reports) keeps after the
        // sender restarts: a long-lived learner would pile up its actors' pools. Only the weights
        // broadcaster's one explicit pool is shared.
        set(&mut c, "transport/shared_memory/transport_optimization/enabled", "false".into())?;
        // Keep retrying the connect endpoints forever: actors may start before the learner, and
        // everyone may start before the router. The same endpoints are redialled (with
        // `connect/retry` backoff, 1 s doubling to 4 s) whenever an established session drops,
        // which is how clients and peers rejoin a restarted router.
        set(&mut c, "connect/timeout_ms", "-1".into())?;
        set(&mut c, "connect/exit_on_failure", "false".into())?;
        if self.mode == "router" {
            // `Router::sessions` reads the router's own admin space (`@/<zid>/router`).
            set(&mut c, "adminspace/enabled", "true".into())?;
        }
        Ok(c)
    }
}

/// zenoh `mlock`s every shared-memory pool it creates or maps, and a failed lock on the
/// receiving side drops the sample without a word (reported as eclipse-zenoh/zenoh#2788), so
/// shared memory is only safe where locking is not limited.
fn unlimited_memory_lock() -> Result<(), String> {
    if !cfg!(target_os = "linux") {
        return Err("supported on Linux only".into());
    }
    let status = std::fs::read_to_string("/proc/self/status").map_err(|e| format!("/proc/self/status: {e}"))?;
    let cap_ipc_lock = status
        .lines()
        .find_map(|l| l.strip_prefix("CapEff:"))
        .and_then(|hex| u64::from_str_radix(hex.trim(), 16).ok())
        .is_some_and(|caps| caps & (1 << 14) != 0);
    if cap_ipc_lock {
        return Ok(());
    }
    let limits = std::fs::read_to_string("/proc/self/limits").map_err(|e| format!("/proc/self/limits: {e}"))?;
    let memlock = limits.lines().find(|l| l.starts_with("Max locked memory")).map(|l| l.split_whitespace().nth(3).unwrap_or("?").to_owned());
    match memlock.as_deref() {
        Some("unlimited") => Ok(()),
        Some(bytes) => Err(format!("this process may lock {bytes} bytes (`ulimit -l`); it needs `unlimited` or CAP_IPC_LOCK")),
        None => Err("no memory-lock limit in /proc/self/limits".into()),
    }
}

/// Opens a zenoh session (needs a multi-thread tokio runtime).
pub async fn open(cfg: &ZenohConfig) -> anyhow::Result<zenoh::Session> {
    let c = cfg.to_zenoh()?;
    zenoh::open(c).await.map_err(|e| anyhow::anyhow!("cannot open the zenoh session ({cfg:?}): {e}"))
}

/// A zenoh router (`crowdnav router`): the rendezvous of a multi-machine run. Learner and actors
/// connect to it as clients or peers, and it forwards rollouts, weights and commands between them.
pub struct Router {
    session: zenoh::Session,
}

/// What a router reports about itself.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RouterStatus {
    /// Where it accepts connections, e.g. `tcp/10.77.0.1:7447`.
    pub locators: Vec<String>,
    pub sessions: Vec<RemoteSession>,
}

/// One session a router holds with a client, a peer or another router.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct RemoteSession {
    pub zid: String,
    /// `client`, `peer` or `router`.
    pub whatami: String,
    /// The far ends of its links, e.g. `tcp/10.77.0.2:51234`.
    pub remote: Vec<String>,
}

impl Router {
    /// Opens the router session (blocking: zenoh runs it on its own threads, so no async runtime
    /// is needed). `cfg.mode` must be `router`.
    pub fn open(cfg: &ZenohConfig) -> anyhow::Result<Router> {
        anyhow::ensure!(cfg.mode == "router", "a router needs `zenoh.mode = \"router\"`, not `{}`", cfg.mode);
        let session = zenoh::open(cfg.to_zenoh()?).wait().map_err(|e| anyhow::anyhow!("cannot open the zenoh router ({cfg:?}): {e}"))?;
        Ok(Router { session })
    }

    pub fn zid(&self) -> String {
        self.session.zid().to_string()
    }

    /// Locators and sessions, read from the router's own admin space (`@/<zid>/router`): zenoh's
    /// stable API lists the peers and routers it is connected to, but not its clients.
    pub fn status(&self) -> anyhow::Result<RouterStatus> {
        let key = format!("@/{}/router", self.zid());
        let replies = self.session.get(&key).timeout(Duration::from_secs(2)).wait().map_err(|e| anyhow::anyhow!("query {key}: {e}"))?;
        let reply = replies.recv().map_err(|e| anyhow::anyhow!("no answer from {key}: {e}"))?;
        let sample = reply.result().map_err(|e| anyhow::anyhow!("{key} answered with an error: {e:?}"))?;
        let json: serde_json::Value = serde_json::from_slice(&sample.payload().to_bytes()).with_context(|| format!("{key} is not JSON"))?;
        let strings = |v: &serde_json::Value| -> Vec<String> { v.as_array().into_iter().flatten().filter_map(|s| s.as_str().map(str::to_string)).collect() };
        let mut sessions: Vec<RemoteSession> = json["sessions"]
            .as_array()
            .into_iter()
            .flatten()
            .map(|s| RemoteSession {
                zid: s["peer"].as_str().unwrap_or("unknown").to_string(),
                whatami: s["whatami"].as_str().unwrap_or("unknown").to_string(),
                remote: s["links"].as_array().into_iter().flatten().filter_map(|l| l["dst"].as_str().map(str::to_string)).collect(),
            })
            .collect();
        sessions.sort();
        Ok(RouterStatus { locators: strings(&json["locators"]), sessions })
    }

    pub fn close(self) -> anyhow::Result<()> {
        self.session.close().wait().map_err(|e| anyhow::anyhow!("close the zenoh router: {e}"))
    }
}

/// The key expressions of one training run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    run: String,
}

impl Keys {
    /// `run` becomes one key-expression chunk, so it may not contain `/`, `*`, `$`, `?` or `#`.
    pub fn new(run: &str) -> anyhow::Result<Keys> {
        anyhow::ensure!(!run.is_empty() && !run.contains(['/', '*', '$', '?', '#']), "run name `{run}`: must be non-empty without / * $ ? #");
        Ok(Keys { run: run.to_string() })
    }
    pub fn rollouts(&self, actor: &str) -> String {
        format!("crowdnav/{}/rollouts/{actor}", self.run)
    }
    pub fn all_rollouts(&self) -> String {
        format!("crowdnav/{}/rollouts/*", self.run)
    }
    /// Where a standalone replay service (`crowdnav replay`) republishes the chunks it admitted.
    pub fn admitted(&self, actor: &str) -> String {
        format!("crowdnav/{}/admitted/{actor}", self.run)
    }
    pub fn all_admitted(&self) -> String {
        format!("crowdnav/{}/admitted/*", self.run)
    }
    pub fn weights(&self) -> String {
        format!("crowdnav/{}/weights", self.run)
    }
    pub fn latest_weights(&self) -> String {
        format!("crowdnav/{}/weights/latest", self.run)
    }
    pub fn stats(&self, actor: &str) -> String {
        format!("crowdnav/{}/stats/{actor}", self.run)
    }
    pub fn all_stats(&self) -> String {
        format!("crowdnav/{}/stats/*", self.run)
    }
    /// Run-wide commands from the learner (`stop`).
    pub fn control(&self) -> String {
        format!("crowdnav/{}/control", self.run)
    }
}

/// An actor's view of the learner's run-wide commands.
pub struct ControlListener {
    _subscriber: zenoh::pubsub::Subscriber<()>,
    stop: Arc<AtomicBool>,
}

impl ControlListener {
    /// Set once the learner has said `stop`.
    pub fn flag(&self) -> Arc<AtomicBool> {
        self.stop.clone()
    }
}

/// Listens for the learner's commands; with the run's key, only signed ones count (anyone on
/// the network could otherwise stop every actor with one message). Refusals are logged at the
/// 1st, 2nd, 4th, 8th … one, so a flood cannot flood the log.
pub async fn control_subscriber(session: &zenoh::Session, keys: &Keys, key: Option<ChunkKey>) -> anyhow::Result<ControlListener> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let run = keys.run.clone();
    let refused = std::sync::atomic::AtomicU64::new(0);
    let subscriber = session
        .declare_subscriber(keys.control())
        .callback(move |sample| match crowdnav_proto::decode_control(&sample.payload().to_bytes(), &run, key.as_ref()) {
            Ok(c) if c == "stop" => flag.store(true, Ordering::Relaxed),
            Ok(c) => tracing::warn!("ignored unknown control command `{c}`"),
            Err(why) => {
                let n = refused.fetch_add(1, Ordering::Relaxed) + 1;
                if n.is_power_of_two() {
                    tracing::warn!("refused a control message on {} ({why}); {n} refused so far", sample.key_expr());
                }
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("declare control subscriber: {e}"))?;
    Ok(ControlListener { _subscriber: subscriber, stop })
}

/// Tells every actor of the run to finish (signed with the run's key when there is one).
pub async fn send_stop(session: &zenoh::Session, keys: &Keys, key: Option<&ChunkKey>) -> anyhow::Result<()> {
    let msg = crowdnav_proto::encode_control("stop", &keys.run, key);
    session.put(keys.control(), msg).await.map_err(|e| anyhow::anyhow!("send stop: {e}"))
}

/// The learner's side of weight distribution: broadcasts each new version and answers
/// `weights/latest` queries with the newest one. Replies always carry the bytes, never
/// shared-memory descriptors: zenoh's orphan clean-up in another process starting or exiting
/// on the host can unlink a pool in the instant between its creation and its lock, after which
/// no receiver can open it and zenoh drops its descriptors silently; the query, which waiting
/// actors repeat every 2 s, then still delivers every version.
pub struct WeightsBroadcaster {
    /// This learner process's incarnation, stamped on every chunk.
    incarnation: u64,
    seal: Seal,
    publisher: zenoh::pubsub::Publisher<'static>,
    /// The newest version's encoded pieces; shared (not copied) with each put and query reply.
    latest: Arc<Mutex<Vec<ZBytes>>>,
    /// Where pieces are written when shared memory is in use: made at the first publish.
    pool: Option<std::sync::OnceLock<Option<SharedPool>>>,
    _queryable: zenoh::query::Queryable<()>,
}

impl WeightsBroadcaster {
    /// `seal`: a digest algorithm, or the run's key ([`Seal::of`]); `shared_memory`:
    /// [`ZenohConfig::shared_memory_in_use`] of the session's configuration.
    pub async fn new(session: &zenoh::Session, keys: &Keys, seal: impl Into<Seal>, shared_memory: bool) -> anyhow::Result<WeightsBroadcaster> {
        let publisher = session
            .declare_publisher(keys.weights())
            .congestion_control(CongestionControl::Block)
            .await
            .map_err(|e| anyhow::anyhow!("declare weights publisher: {e}"))?;
        let latest: Arc<Mutex<Vec<ZBytes>>> = Arc::default();
        let answer = latest.clone();
        let key = keys.latest_weights();
        let reply_key = key.clone();
        let queryable = session
            .declare_queryable(key)
            .callback(move |query| {
                let chunks = answer.lock().expect("weights lock").clone();
                for c in chunks {
                    if let Err(e) = query.reply(reply_key.clone(), c.to_bytes().into_owned()).wait() {
                        tracing::warn!("weights/latest reply failed: {e}");
                    }
                }
            })
            .await
            .map_err(|e| anyhow::anyhow!("declare weights queryable: {e}"))?;
        let pool = shared_memory.then(std::sync::OnceLock::new);
        Ok(WeightsBroadcaster { incarnation: crowdnav_proto::new_incarnation(), seal: seal.into(), publisher, latest, pool, _queryable: queryable })
    }

    /// Publishes `blob` as `version` (blocking on congestion rather than dropping pieces).
    /// Returns how it was cut: pieces, and how many were written to shared memory (same-host
    /// receivers that offer it get those as descriptors; everyone else gets the bytes).
    pub async fn publish(&self, version: u64, blob: &[u8]) -> anyhow::Result<Published> {
        let pieces: Vec<WeightsChunk> = seal_weights(version, self.incarnation, blob, WEIGHT_CHUNK_BYTES, &self.seal);
        let pool = self
            .pool
            .as_ref()
            .and_then(|p| p.get_or_init(|| SharedPool::new(SHARED_POOL_VERSIONS * pieces.iter().map(|c| c.encoded_len()).sum::<usize>())).as_ref());
        let mut shared = 0;
        let chunks: Vec<ZBytes> = pieces
            .iter()
            .map(|c| match pool.and_then(|p| p.place(c)) {
                Some(z) => {
                    shared += 1;
                    z
                }
                None => c.encode_to_vec().into(),
            })
            .collect();
        if pool.is_some() && shared < chunks.len() {
            tracing::debug!("weights v{version}: {} of {} pieces did not fit the shared pool and go over the links", chunks.len() - shared, chunks.len());
        }
        let published = Published { pieces: chunks.len(), shared };
        *self.latest.lock().expect("weights lock") = chunks.clone();
        for c in chunks {
            self.publisher.put(c).await.map_err(|e| anyhow::anyhow!("publish weights v{version}: {e}"))?;
        }
        Ok(published)
    }
}

/// What [`WeightsBroadcaster::publish`] sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Published {
    pub pieces: usize,
    /// Pieces written to shared memory.
    pub shared: usize,
}

/// A pool holds this many versions: the newest (kept for late joiners), the one being written,
/// and pieces receivers have not let go of yet.
const SHARED_POOL_VERSIONS: usize = 3;

#[cfg(feature = "shm")]
struct SharedPool(zenoh::shm::ShmProvider<zenoh::shm::PosixShmProviderBackend>);

#[cfg(feature = "shm")]
impl SharedPool {
    fn new(bytes: usize) -> Option<SharedPool> {
        match zenoh::shm::ShmProviderBuilder::default_backend(bytes).wait() {
            Ok(p) => Some(SharedPool(p)),
            Err(e) => {
                tracing::warn!("no shared-memory pool of {bytes} bytes ({e}): weights go over the links");
                None
            }
        }
    }

    /// The encoded piece in shared memory, or `None` when the pool is full.
    fn place(&self, c: &WeightsChunk) -> Option<ZBytes> {
        let mut buf = self.0.alloc(c.encoded_len()).with_policy::<zenoh::shm::GarbageCollect>().wait().ok()?;
        let mut out: &mut [u8] = buf.as_mut();
        c.encode(&mut out).expect("a buffer of the encoded length");
        Some(buf.into())
    }
}

/// Without the `shm` feature no pool is ever made.
#[cfg(not(feature = "shm"))]
struct SharedPool;

#[cfg(not(feature = "shm"))]
impl SharedPool {
    fn new(_bytes: usize) -> Option<SharedPool> {
        None
    }

    fn place(&self, _c: &WeightsChunk) -> Option<ZBytes> {
        None
    }
}

pub use crowdnav_proto::{LatestWeights, Weights};

/// The actor's side: a subscriber that reassembles broadcast versions in the background, so the
/// env-stepping thread only ever swaps in a finished, verified blob.
pub struct WeightsListener {
    _subscriber: zenoh::pubsub::Subscriber<()>,
    rx: LatestWeights,
    sink: Arc<Sink>,
}

/// What a receiver accepts as weights: `Err(why)` for a blob it cannot use (one that does not
/// decode into its network). Such a blob never becomes the latest version, so a junk version
/// with a valid digest can neither stop an actor nor hide the real version behind it.
pub type WeightsCheck = Arc<dyn Fn(&[u8]) -> Result<(), String> + Send + Sync>;

/// Where assembled versions go: checked, then into the watch channel.
struct Sink {
    tx: tokio::sync::watch::Sender<Option<Weights>>,
    check: WeightsCheck,
    rejected: std::sync::atomic::AtomicU64,
    /// The run's key: only versions sealed with it complete.
    key: Option<ChunkKey>,
}

impl Sink {
    fn assembler(&self) -> Mutex<WeightsAssembler> {
        Mutex::new(WeightsAssembler::new(MAX_WEIGHTS_BYTES).with_key(self.key.clone()))
    }
}

impl WeightsListener {
    /// `key`: the run's shared key, when set; weights must then be sealed with it.
    pub async fn new(session: &zenoh::Session, keys: &Keys, check: WeightsCheck, key: Option<ChunkKey>) -> anyhow::Result<WeightsListener> {
        let (tx, rx) = tokio::sync::watch::channel(None);
        let sink = Arc::new(Sink { tx, check, rejected: Default::default(), key });
        let to = sink.clone();
        let assembler = sink.assembler();
        let subscriber = session
            .declare_subscriber(keys.weights())
            .callback(move |sample| offer(&to, &assembler, &sample.payload().to_bytes()))
            .await
            .map_err(|e| anyhow::anyhow!("declare weights subscriber: {e}"))?;
        Ok(WeightsListener { _subscriber: subscriber, rx, sink })
    }

    /// Chunks and versions refused so far (malformed, badly sealed, or failing the check).
    pub fn rejected(&self) -> u64 {
        self.sink.rejected.load(std::sync::atomic::Ordering::Relaxed)
    }

    pub fn latest(&self) -> LatestWeights {
        self.rx.clone()
    }

    /// Asks the learner for its newest weights (late joiners), retrying with capped back-off
    /// until `deadline`; returns the version it holds then.
    pub async fn fetch_latest(&self, session: &zenoh::Session, keys: &Keys, deadline: Duration) -> anyhow::Result<u64> {
        let start = tokio::time::Instant::now();
        let mut backoff = Duration::from_millis(100);
        loop {
            if let Some(w) = self.rx.borrow().as_ref() {
                return Ok(w.version);
            }
            self.query_latest(session, keys).await?;
            if let Some(w) = self.rx.borrow().as_ref() {
                return Ok(w.version);
            }
            anyhow::ensure!(start.elapsed() < deadline, "no weights from the learner within {deadline:?} ({})", keys.latest_weights());
            tokio::time::sleep(backoff).await;
            backoff = (backoff * 2).min(Duration::from_secs(2));
        }
    }

    /// One `weights/latest` query; what it brings is offered like a broadcast. Actors waiting
    /// in sync mode call it now and then, so a broadcast missed while the link was down (a
    /// restarted learner or router) cannot stall them.
    pub async fn query_latest(&self, session: &zenoh::Session, keys: &Keys) -> anyhow::Result<()> {
        let replies = session
            .get(keys.latest_weights())
            .consolidation(ConsolidationMode::None)
            .timeout(Duration::from_secs(5))
            .await
            .map_err(|e| anyhow::anyhow!("query weights/latest: {e}"))?;
        let assembler = self.sink.assembler();
        while let Ok(reply) = replies.recv_async().await {
            if let Ok(sample) = reply.result() {
                offer(&self.sink, &assembler, &sample.payload().to_bytes());
            }
        }
        Ok(())
    }
}

/// Feeds an encoded chunk to an assembler and publishes a completed version if it is newer, or
/// from another learner incarnation.
fn offer(sink: &Sink, assembler: &Mutex<WeightsAssembler>, chunk: &[u8]) {
    let mut guard = assembler.lock().expect("assembler lock");
    let done = guard.push_encoded(chunk);
    let learner = guard.learner();
    drop(guard);
    match done {
        Ok(Some((version, blob))) => {
            if let Err(why) = (sink.check)(&blob) {
                assembler.lock().expect("assembler lock").refuse_completed();
                let n = sink.rejected.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                tracing::warn!("refused weights version {version} of learner {learner} ({} bytes): {why} ({n} refused so far)", blob.len());
                return;
            }
            Weights { learner, version, blob: Arc::new(blob) }.offer(&sink.tx);
        }
        Ok(None) => {}
        Err(e) => {
            let n = sink.rejected.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            // At the 1st, 2nd, 4th … refusal: a flood cannot flood the log.
            if n.is_power_of_two() {
                tracing::warn!("dropped weights: {e} ({n} refused so far)");
            }
        }
    }
}

/// Declares the publisher an actor sends its rollout chunks on (reliable, blocking on congestion:
/// a slow learner slows the actor down instead of losing data).
pub async fn rollout_publisher(session: &zenoh::Session, keys: &Keys, actor: &str) -> anyhow::Result<zenoh::pubsub::Publisher<'static>> {
    rollout_publisher_on(session, keys.rollouts(actor)).await
}

/// A reliable, blocking rollout publisher on any key (a replay service forwards on `admitted/…`).
pub async fn rollout_publisher_on(session: &zenoh::Session, key_expr: String) -> anyhow::Result<zenoh::pubsub::Publisher<'static>> {
    session
        .declare_publisher(key_expr)
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(|e| anyhow::anyhow!("declare rollout publisher: {e}"))
        .context("rollout publisher")
}

/// The learner's rollout subscriber: a bounded FIFO, so a full learner pushes back on the actors.
pub async fn rollout_subscriber(
    session: &zenoh::Session,
    keys: &Keys,
    capacity: usize,
) -> anyhow::Result<zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>> {
    chunk_subscriber(session, keys.all_rollouts(), capacity).await
}

/// A bounded FIFO subscriber on `key_expr`: the actors' rollouts, or what a replay service admitted.
pub async fn chunk_subscriber(
    session: &zenoh::Session,
    key_expr: String,
    capacity: usize,
) -> anyhow::Result<zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>> {
    session.declare_subscriber(key_expr).with(zenoh::handlers::FifoChannel::new(capacity)).await.map_err(|e| anyhow::anyhow!("declare rollout subscriber: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crowdnav_proto::Integrity;

    #[test]
    fn the_tx_queue_reaches_zenoh_and_bad_values_name_the_field() {
        let c = ZenohConfig::default().to_zenoh().unwrap();
        assert_eq!(c.get_json("transport/link/tx/queue/size/data").unwrap(), "16");
        let small = ZenohConfig { tx_queue_batches: 2, ..Default::default() }.to_zenoh().unwrap();
        assert_eq!(small.get_json("transport/link/tx/queue/size/data").unwrap(), "2");
        assert_eq!(c.get_json("transport/link/rx/max_message_size").unwrap(), ((64 << 20) + (1 << 20)).to_string());
        for bad in [0, 17] {
            let err = ZenohConfig { tx_queue_batches: bad, ..Default::default() }.validate().unwrap_err().to_string();
            assert!(err.contains("zenoh.tx_queue_batches") && err.contains("1 to 16"), "{err}");
        }
    }

    fn free_port() -> u16 {
        std::net::TcpListener::bind(("127.0.0.1", 0)).unwrap().local_addr().unwrap().port()
    }

    /// A receiver session on `port`, with the weights it assembles and, per piece it got,
    /// whether the piece arrived in shared memory.
    async fn receiver(port: u16, keys: &Keys, shared_memory: bool) -> (zenoh::Session, WeightsListener, Arc<Mutex<Vec<bool>>>) {
        let cfg = ZenohConfig { connect: vec![format!("tcp/127.0.0.1:{port}")], shared_memory, ..Default::default() };
        let session = open(&cfg).await.unwrap();
        let in_shm = Arc::new(Mutex::new(Vec::new()));
        let seen = in_shm.clone();
        session.declare_subscriber(keys.weights()).callback(move |s| seen.lock().unwrap().push(is_shm(s.payload()))).background().await.unwrap();
        let listener = WeightsListener::new(&session, keys, Arc::new(|_| Ok(())), None).await.unwrap();
        (session, listener, in_shm)
    }

    #[cfg(feature = "shm")]
    fn is_shm(z: &ZBytes) -> bool {
        z.as_shm().is_some()
    }

    #[cfg(not(feature = "shm"))]
    fn is_shm(_z: &ZBytes) -> bool {
        false
    }

    async fn wait_version(l: &WeightsListener, v: u64) -> Weights {
        let mut rx = l.latest();
        let w = tokio::time::timeout(Duration::from_secs(20), rx.wait_for(|w| w.as_ref().is_some_and(|w| w.version == v))).await;
        w.expect("weights in time").unwrap().clone().unwrap()
    }

    /// A version the receiver cannot use (here: not starting with its magic) is refused and
    /// counted; the real version of the same number still gets through after it.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn weights_the_receiver_cannot_use_are_refused_without_hiding_the_real_ones() {
        let port = free_port();
        let learner = open(&ZenohConfig { listen: vec![format!("tcp/127.0.0.1:{port}")], shared_memory: false, ..Default::default() }).await.unwrap();
        let keys = Keys::new(&format!("check-test-{}", std::process::id())).unwrap();
        let broadcaster = WeightsBroadcaster::new(&learner, &keys, Integrity::Sha256, false).await.unwrap();
        let session = open(&ZenohConfig { connect: vec![format!("tcp/127.0.0.1:{port}")], shared_memory: false, ..Default::default() }).await.unwrap();
        let check: WeightsCheck = Arc::new(|b| if b.starts_with(b"GOOD") { Ok(()) } else { Err("invalid magic number".into()) });
        let listener = WeightsListener::new(&session, &keys, check, None).await.unwrap();
        for _ in 0..100 {
            broadcaster.publish(0, b"GOOD v0").await.unwrap();
            tokio::time::sleep(Duration::from_millis(100)).await;
            if listener.latest().borrow().is_some() {
                break;
            }
        }
        broadcaster.publish(1, b"junk with a valid digest").await.unwrap();
        tokio::time::timeout(Duration::from_secs(20), async {
            while listener.rejected() == 0 {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        })
        .await
        .expect("the junk version was seen");
        assert_eq!(listener.latest().borrow().as_ref().unwrap().version, 0);
        broadcaster.publish(1, b"GOOD v1").await.unwrap();
        assert_eq!(*wait_version(&listener, 1).await.blob, b"GOOD v1".to_vec());
        assert_eq!(listener.rejected(), 1);
    }

    /// Where this process may use zenoh's shared memory, a same-host receiver that offers it gets
    /// every piece in it, one that does not gets them over TCP, and a version bigger than the pool
    /// still arrives whole (the pieces that do not fit go over the link); elsewhere nothing is in
    /// shared memory and both receivers still get every version. A `weights/latest` query gets
    /// the bytes either way, so it still works when the pool has been unlinked.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn weights_go_through_shared_memory_to_same_host_receivers_that_offer_it() {
        let port = free_port();
        let cfg = ZenohConfig { listen: vec![format!("tcp/127.0.0.1:{port}")], ..Default::default() };
        let shm = cfg.shared_memory_in_use();
        let learner = open(&cfg).await.unwrap();
        let keys = Keys::new(&format!("shm-test-{}", std::process::id())).unwrap();
        let broadcaster = WeightsBroadcaster::new(&learner, &keys, Integrity::Blake3, shm).await.unwrap();
        let (s1, with, with_seen) = receiver(port, &keys, true).await;
        let (_s2, without, without_seen) = receiver(port, &keys, false).await;
        let blob = |pieces: usize| (0..pieces * WEIGHT_CHUNK_BYTES - 7).map(|i| (i * 31 % 251) as u8).collect::<Vec<u8>>();
        let small = blob(4);
        // Version 0 until both receivers have it: their subscriptions must reach the learner first.
        for _ in 0..100 {
            broadcaster.publish(0, &small).await.unwrap();
            tokio::time::sleep(Duration::from_millis(100)).await;
            if with.latest().borrow().is_some() && without.latest().borrow().is_some() {
                break;
            }
        }
        with_seen.lock().unwrap().clear();
        without_seen.lock().unwrap().clear();

        assert_eq!(broadcaster.publish(1, &small).await.unwrap().shared, if shm { 4 } else { 0 });
        for l in [&with, &without] {
            assert_eq!(*wait_version(l, 1).await.blob, small);
        }
        assert_eq!(*with_seen.lock().unwrap(), vec![shm; 4], "pieces in shared memory, receiver that offers it");
        assert_eq!(*without_seen.lock().unwrap(), vec![false; 4], "receiver without shared memory");

        // The pool was sized at the first version (3 × 4 pieces), one of which it still holds.
        let big = blob(24);
        let shared = broadcaster.publish(2, &big).await.unwrap().shared;
        assert!(if shm { shared > 0 && shared < 24 } else { shared == 0 }, "{shared} of 24 pieces in shared memory");
        for l in [&with, &without] {
            assert_eq!(*wait_version(l, 2).await.blob, big);
        }

        let replies = s1.get(keys.latest_weights()).consolidation(ConsolidationMode::None).await.unwrap();
        let mut in_shm = Vec::new();
        while let Ok(reply) = replies.recv_async().await {
            in_shm.push(is_shm(reply.result().unwrap().payload()));
        }
        assert_eq!(in_shm, vec![false; 24], "weights/latest replies, receiver that offers shared memory");
    }
}
