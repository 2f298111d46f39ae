//! `WeightsService`: policy versions from the learner to actors over gRPC. The learner publishes
//! into a [`WeightsHub`]; every subscriber gets the latest version at once and then each new one.
//! The hub keeps only the newest version, so a subscriber that falls behind skips to it (never
//! to an older one) instead of making the learner buffer versions nobody will use.

use std::sync::Arc;

use anyhow::Context;

use crowdnav_proto::{ChunkKey, Seal, WeightsAssembler, WeightsChunk, seal_weights};
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Code, Request, Response, Status, Streaming};

use crate::conn::{Backoff, ClientOptions, connect};
use crate::pb::weights_service_client::WeightsServiceClient;
use crate::pb::weights_service_server::WeightsService;
use crate::pb::{LatestWeightsRequest, SubscribeWeightsRequest};
use crate::server::{Stop, stopped};

/// Weights travel in pieces of this size, well under tonic's default 4 MiB message limit.
pub const WEIGHT_CHUNK_BYTES: usize = 1 << 20;
/// The largest weights blob a client accepts (the paper network is about 10 MB).
pub const MAX_WEIGHTS_BYTES: u64 = 256 << 20;

/// One published version, already split into its chunks.
#[derive(Debug)]
struct Published {
    version: u64,
    chunks: Vec<WeightsChunk>,
}

/// The learner's side: the newest policy version, handed to every subscriber.
#[derive(Debug, Clone)]
pub struct WeightsHub {
    incarnation: u64,
    seal: Seal,
    latest: Arc<watch::Sender<Option<Arc<Published>>>>,
}

impl WeightsHub {
    /// A hub with a fresh learner incarnation, stamped on every chunk: actors adopt a restarted
    /// learner's (lower) versions because the incarnation changed.
    pub fn new(seal: impl Into<Seal>) -> WeightsHub {
        WeightsHub { incarnation: crowdnav_proto::new_incarnation(), seal: seal.into(), latest: Arc::new(watch::channel(None).0) }
    }

    /// Makes `blob` version `version` and wakes every subscriber (cheap; callable from sync code).
    pub fn publish(&self, version: u64, blob: &[u8]) {
        let chunks = seal_weights(version, self.incarnation, blob, WEIGHT_CHUNK_BYTES, &self.seal);
        self.latest.send_replace(Some(Arc::new(Published { version, chunks })));
    }

    pub fn latest_version(&self) -> Option<u64> {
        self.latest.borrow().as_ref().map(|p| p.version)
    }

    pub fn incarnation(&self) -> u64 {
        self.incarnation
    }
}

pub(crate) struct WeightsServer {
    pub(crate) hub: WeightsHub,
    pub(crate) stop: Stop,
}

type Chunks = ReceiverStream<Result<WeightsChunk, Status>>;

/// Sends the chunks of one version; false once the client has gone.
async fn send_version(tx: &mpsc::Sender<Result<WeightsChunk, Status>>, published: &Published) -> bool {
    for c in &published.chunks {
        if tx.send(Ok(c.clone())).await.is_err() {
            return false;
        }
    }
    true
}

#[tonic::async_trait]
impl WeightsService for WeightsServer {
    type SubscribeStream = Chunks;

    async fn subscribe(&self, request: Request<SubscribeWeightsRequest>) -> Result<Response<Chunks>, Status> {
        let request = request.into_inner();
        let mut after = request.after_version.filter(|_| request.learner_incarnation == self.hub.incarnation);
        let mut latest = self.hub.latest.subscribe();
        let mut stop = self.stop.clone();
        let (tx, rx) = mpsc::channel(4);
        tokio::spawn(async move {
            loop {
                let current = latest.borrow_and_update().clone();
                if let Some(p) = current.filter(|p| after.is_none_or(|a| p.version > a)) {
                    after = Some(p.version);
                    if !send_version(&tx, &p).await {
                        return;
                    }
                }
                tokio::select! {
                    changed = latest.changed() => if changed.is_err() { return },
                    _ = tx.closed() => return,
                    _ = stopped(&mut stop) => return,
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    type LatestStream = Chunks;

    async fn latest(&self, _: Request<LatestWeightsRequest>) -> Result<Response<Chunks>, Status> {
        let current = self.hub.latest.borrow().clone().ok_or_else(|| Status::unavailable("no weights published yet"))?;
        let (tx, rx) = mpsc::channel(4);
        tokio::spawn(async move { send_version(&tx, &current).await });
        Ok(Response::new(ReceiverStream::new(rx)))
    }
}

pub use crowdnav_proto::{LatestWeights, Weights};

/// Chunks from the server, reassembled and verified into whole versions.
pub struct WeightsStream {
    inner: Streaming<WeightsChunk>,
    assembler: WeightsAssembler,
}

impl WeightsStream {
    /// The next complete version; None when the server ends the stream.
    pub async fn next(&mut self) -> anyhow::Result<Option<Weights>> {
        while let Some(chunk) = self.inner.message().await? {
            if let Some((version, blob)) = self.assembler.push(chunk)? {
                return Ok(Some(Weights { learner: self.assembler.learner(), version, blob: Arc::new(blob) }));
            }
        }
        Ok(None)
    }
}

async fn client(url: &str, opts: &ClientOptions) -> anyhow::Result<WeightsServiceClient<crate::conn::Conn>> {
    Ok(WeightsServiceClient::new(connect(url, opts).await?))
}

/// Subscribes to the learner's weights: its latest version first (unless `after` — a version and
/// its learner incarnation — says the caller has it), then each new one.
/// With `key` (the run's), only versions sealed with it complete.
pub async fn subscribe_weights(url: &str, after: Option<(u64, u64)>, opts: &ClientOptions, key: Option<&ChunkKey>) -> anyhow::Result<WeightsStream> {
    let request = SubscribeWeightsRequest { after_version: after.map(|(v, _)| v), learner_incarnation: after.map_or(0, |(_, l)| l) };
    let inner = client(url, opts).await?.subscribe(request).await.with_context(|| format!("{url}: Subscribe"))?.into_inner();
    Ok(WeightsStream { inner, assembler: WeightsAssembler::new(MAX_WEIGHTS_BYTES).with_key(key.cloned()) })
}

/// The learner's latest weights, once.
pub async fn latest_weights(url: &str, opts: &ClientOptions, key: Option<&ChunkKey>) -> anyhow::Result<Weights> {
    let inner = client(url, opts).await?.latest(LatestWeightsRequest {}).await.with_context(|| format!("{url}: Latest"))?.into_inner();
    let mut stream = WeightsStream { inner, assembler: WeightsAssembler::new(MAX_WEIGHTS_BYTES).with_key(key.cloned()) };
    stream.next().await?.ok_or_else(|| anyhow::anyhow!("{url}: the weights stream ended before a whole version"))
}

/// Keeps an actor's weights current in a task on the current tokio runtime: subscribes, publishes each complete
/// version into the returned receiver, and resubscribes with `backoff` when the stream breaks
/// (asking only for versions it does not have). The task ends when every receiver is dropped, or
/// with an error on a refusal that retrying cannot fix (a wrong token).
pub fn follow_weights(url: &str, opts: ClientOptions, backoff: Backoff, key: Option<ChunkKey>) -> (LatestWeights, tokio::task::JoinHandle<anyhow::Result<()>>) {
    let (tx, rx) = watch::channel(None::<Weights>);
    let url = url.to_string();
    let task = tokio::spawn(async move {
        let mut delay = backoff.initial;
        let mut unreachable_since: Option<tokio::time::Instant> = None;
        loop {
            let have = tx.borrow().as_ref().map(|w| (w.version, w.learner));
            let result = async {
                let mut stream = subscribe_weights(&url, have, &opts, key.as_ref()).await?;
                while let Some(w) = stream.next().await? {
                    delay = backoff.initial;
                    unreachable_since = None;
                    if tx.is_closed() {
                        break;
                    }
                    w.offer(&tx);
                }
                anyhow::Ok(())
            }
            .await;
            if tx.is_closed() {
                return Ok(());
            }
            if let Err(e) = &result
                && e.downcast_ref::<Status>().is_some_and(|s| matches!(s.code(), Code::Unauthenticated | Code::PermissionDenied))
            {
                return result;
            }
            let since = *unreachable_since.get_or_insert_with(tokio::time::Instant::now);
            if backoff.give_up_after.is_some_and(|limit| since.elapsed() >= limit) {
                anyhow::bail!("weights from {url} unavailable for {:?}: {}", since.elapsed(), result.err().map_or("stream ended".into(), |e| format!("{e:#}")));
            }
            match &result {
                Err(e) => tracing::warn!("weights stream from {url} failed ({e:#}); resubscribing in {delay:?}"),
                Ok(()) => tracing::info!("weights stream from {url} ended; resubscribing in {delay:?}"),
            }
            tokio::select! {
                _ = tokio::time::sleep(delay) => {}
                _ = tx.closed() => return Ok(()),
            }
            delay = backoff.next(delay);
        }
    });
    (rx, task)
}
