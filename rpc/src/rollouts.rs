//! `RolloutService`: rollout chunks from actors to the learner over gRPC, for sites without zenoh.
//!
//! Each actor holds one bidirectional stream: it sends encoded `RolloutChunk`s, the server puts
//! each into a bounded channel as a `(source, bytes)` pair — the shape the learner's zenoh
//! subscriber gives it — and acks it. Admission (sizes, shapes, versions, HMAC) stays in the
//! learner's `ReplayStore`. When the channel is full the server stops reading, HTTP/2 flow control
//! stops the actor, and nothing is dropped.

use std::time::Duration;

use prost::bytes::Bytes;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Code, Request, Response, Status, Streaming};

use crate::conn::{Backoff, ClientOptions, connect};
use crate::pb::rollout_service_client::RolloutServiceClient;
use crate::pb::rollout_service_server::RolloutService;
use crate::pb::{RolloutAck, RolloutUpload};
use crate::server::{ServerCounters, Stop, stopped};

/// The request metadata naming the sending actor.
pub const ACTOR_METADATA: &str = "crowdnav-actor";
/// What the `RolloutUpload` wrapper adds to an encoded chunk (field tag and length).
pub(crate) const UPLOAD_OVERHEAD: usize = 16;

/// A received chunk: its source (`grpc/<peer ip>/rollouts/<actor>`, whose last segment is the
/// actor like the zenoh key's) and its encoded bytes, for `ReplayStore::admit_bytes`.
pub type RolloutItem = (String, Bytes);
pub type RolloutSender = mpsc::Sender<RolloutItem>;
/// The learner's end. From sync code: `rt.block_on(tokio::time::timeout(d, rx.recv()))`.
pub type RolloutReceiver = mpsc::Receiver<RolloutItem>;

/// The channel between the rollout service and the learner, holding at most `capacity` chunks.
pub fn rollout_channel(capacity: usize) -> (RolloutSender, RolloutReceiver) {
    mpsc::channel(capacity.max(1))
}

pub(crate) struct RolloutServer {
    pub(crate) tx: RolloutSender,
    pub(crate) counters: std::sync::Arc<ServerCounters>,
    pub(crate) stop: Stop,
}

/// Actor ids as the replay store accepts them, and usable as a key segment.
fn valid_actor(id: &str) -> bool {
    (1..=128).contains(&id.len()) && !id.contains(['/', '*', '$', '?', '#'])
}

type Acks = ReceiverStream<Result<RolloutAck, Status>>;

#[tonic::async_trait]
impl RolloutService for RolloutServer {
    type StreamStream = Acks;

    async fn stream(&self, request: Request<Streaming<RolloutUpload>>) -> Result<Response<Acks>, Status> {
        let actor = request.metadata().get(ACTOR_METADATA).and_then(|v| v.to_str().ok()).unwrap_or_default().to_string();
        if !valid_actor(&actor) {
            return Err(Status::invalid_argument(format!("metadata `{ACTOR_METADATA}` must name the actor (1 to 128 bytes, no / * $ ? #)")));
        }
        let peer = request.remote_addr().map_or_else(|| "unknown".to_string(), |a| a.ip().to_string());
        let source = format!("grpc/{peer}/rollouts/{actor}");
        let mut inbound = request.into_inner();
        let (tx, counters, mut stop) = (self.tx.clone(), self.counters.clone(), self.stop.clone());
        let (ack_tx, ack_rx) = mpsc::channel(4);
        tokio::spawn(async move {
            let shutting_down = || Some(Status::unavailable("the learner is shutting down"));
            let mut index = 0u64;
            // The status the stream ends with, if it does not end cleanly.
            let end = loop {
                let message = tokio::select! {
                    m = inbound.message() => m,
                    _ = stopped(&mut stop) => break shutting_down(),
                };
                let upload = match message {
                    Ok(Some(u)) => u,
                    Ok(None) => break None,
                    Err(status) => {
                        if status.code() == Code::OutOfRange {
                            let n = counters.oversized.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                            tracing::warn!("refused an oversized rollout upload from {source}: {} ({n} so far)", status.message());
                        }
                        break Some(status);
                    }
                };
                let ack = if upload.chunk.is_empty() {
                    RolloutAck { index, accepted: false, reason: "empty chunk".into() }
                } else {
                    // Waiting here while the learner's channel is full is the back-pressure.
                    let delivered = tokio::select! {
                        sent = tx.send((source.clone(), upload.chunk)) => sent.is_ok(),
                        _ = stopped(&mut stop) => false,
                    };
                    if !delivered {
                        break shutting_down();
                    }
                    RolloutAck { index, accepted: true, reason: String::new() }
                };
                index += 1;
                if ack_tx.send(Ok(ack)).await.is_err() {
                    break None;
                }
            };
            if let Some(status) = end {
                let _ = ack_tx.send(Err(status)).await;
            }
        });
        Ok(Response::new(ReceiverStream::new(ack_rx)))
    }
}

/// Why [`RolloutSink::send`] failed.
#[derive(Debug, thiserror::Error)]
pub enum SendError {
    /// The server took the stream but refused this chunk (e.g. empty).
    #[error("the learner refused the chunk: {0}")]
    Rejected(String),
    /// A refusal that retrying cannot fix: wrong token, bad actor id, chunk over the size limit.
    #[error("the learner's server refused the rollout stream: {0}")]
    Refused(Status),
    #[error("the learner was unreachable for {after:?}: {last}")]
    GaveUp { after: Duration, last: String },
}

/// An open stream and the index of the next ack it owes.
struct Open {
    tx: mpsc::Sender<RolloutUpload>,
    acks: Streaming<RolloutAck>,
    next_ack: u64,
}

/// How one attempt failed.
enum Attempt {
    Retry(String),
    Fatal(SendError),
}

fn classify(status: Status) -> Attempt {
    match status.code() {
        Code::Unauthenticated | Code::PermissionDenied | Code::InvalidArgument | Code::OutOfRange | Code::ResourceExhausted => {
            Attempt::Fatal(SendError::Refused(status))
        }
        _ => Attempt::Retry(status.to_string()),
    }
}

/// An actor's sink for rollout chunks: one stream to the learner, reopened with capped
/// exponential back-off whenever it breaks. A chunk counts as sent once acked; one whose stream
/// broke before the ack is sent again on the next stream (the replay store drops a duplicate by
/// its sequence number, so a resend is harmless).
pub struct RolloutSink {
    url: String,
    opts: ClientOptions,
    actor_id: String,
    backoff: Backoff,
    open: Option<Open>,
}

impl RolloutSink {
    /// Connects lazily, on the first [`RolloutSink::send`].
    pub fn new(url: &str, opts: ClientOptions, actor_id: &str, backoff: Backoff) -> RolloutSink {
        RolloutSink { url: url.to_string(), opts, actor_id: actor_id.to_string(), backoff, open: None }
    }

    /// Sends one encoded `RolloutChunk` and waits for its ack: while the learner is full this
    /// waits too, which is how back-pressure reaches the actor.
    pub async fn send(&mut self, chunk: Bytes) -> Result<(), SendError> {
        let start = tokio::time::Instant::now();
        let mut delay = self.backoff.initial;
        loop {
            match self.attempt(chunk.clone()).await {
                Ok(ack) if ack.accepted => return Ok(()),
                Ok(ack) => return Err(SendError::Rejected(ack.reason)),
                Err(Attempt::Fatal(e)) => {
                    self.open = None;
                    return Err(e);
                }
                Err(Attempt::Retry(why)) => {
                    self.open = None;
                    if self.backoff.give_up_after.is_some_and(|limit| start.elapsed() >= limit) {
                        return Err(SendError::GaveUp { after: start.elapsed(), last: why });
                    }
                    tracing::warn!("rollout stream to {} failed ({why}); retrying in {delay:?}", self.url);
                    tokio::time::sleep(delay).await;
                    delay = self.backoff.next(delay);
                }
            }
        }
    }

    async fn attempt(&mut self, chunk: Bytes) -> Result<RolloutAck, Attempt> {
        if self.open.is_none() {
            self.open = Some(self.connect().await?);
        }
        let open = self.open.as_mut().expect("opened above");
        open.tx.send(RolloutUpload { chunk }).await.map_err(|_| Attempt::Retry("the stream closed".into()))?;
        match open.acks.message().await {
            Ok(Some(ack)) if ack.index == open.next_ack => {
                open.next_ack += 1;
                Ok(ack)
            }
            Ok(Some(ack)) => Err(Attempt::Retry(format!("ack {} out of order (expected {})", ack.index, open.next_ack))),
            Ok(None) => Err(Attempt::Retry("the server ended the stream".into())),
            Err(status) => Err(classify(status)),
        }
    }

    async fn connect(&self) -> Result<Open, Attempt> {
        let conn = connect(&self.url, &self.opts).await.map_err(|e| Attempt::Retry(format!("{e:#}")))?;
        let (tx, rx) = mpsc::channel(1);
        let mut request = Request::new(ReceiverStream::new(rx));
        let actor = self.actor_id.parse().map_err(|_| Attempt::Fatal(SendError::Refused(Status::invalid_argument("the actor id must be ASCII"))))?;
        request.metadata_mut().insert(ACTOR_METADATA, actor);
        let acks = RolloutServiceClient::new(conn).stream(request).await.map_err(classify)?.into_inner();
        Ok(Open { tx, acks, next_ack: 0 })
    }
}
