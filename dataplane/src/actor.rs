//! The actor's side: its two ways to the learner — zenoh (the default) or gRPC (`[actor]
//! transport = "grpc"`, for sites where zenoh cannot run) — behind the few operations the env
//! loop needs, so the loop itself is written once.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use crowdnav_rpc::{Backoff, Bytes, ClientOptions, RolloutSink};
use crowdnav_transport::{ControlListener, Keys, LatestWeights, WeightsCheck, WeightsListener, ZenohConfig, zenoh};

/// How to reach the learner.
#[derive(Debug, Clone)]
pub enum LinkConfig {
    Zenoh(ZenohConfig),
    /// The learner's gRPC server (`[learner] grpc_listen`).
    Grpc {
        url: String,
        opts: ClientOptions,
    },
}

/// An open link: chunks out, the newest weights in (reassembled in the background).
pub struct ActorLink(Way);

enum Way {
    Zenoh {
        session: zenoh::Session,
        keys: Keys,
        listener: WeightsListener,
        publisher: zenoh::pubsub::Publisher<'static>,
        /// The learner's stop message sets its flag.
        control: ControlListener,
    },
    Grpc {
        url: String,
        sink: RolloutSink,
        latest: LatestWeights,
        /// Ends with an error only on a refusal retrying cannot fix (a wrong token).
        follower: tokio::task::JoinHandle<anyhow::Result<()>>,
    },
}

impl ActorLink {
    /// `check` refuses zenoh weights the actor cannot use (over gRPC the token and TLS stand
    /// between the actor and strangers); `key` (the run's shared key, when set) is the one the
    /// learner's weights and control messages must be sealed with.
    pub async fn open(config: &LinkConfig, run: &str, actor_id: &str, check: WeightsCheck, key: Option<crowdnav_proto::ChunkKey>) -> anyhow::Result<ActorLink> {
        Ok(ActorLink(match config {
            LinkConfig::Zenoh(zenoh) => {
                let keys = Keys::new(run)?;
                let session = crowdnav_transport::open(zenoh).await?;
                let listener = WeightsListener::new(&session, &keys, check, key.clone()).await?;
                let publisher = crowdnav_transport::rollout_publisher(&session, &keys, actor_id).await?;
                let control = crowdnav_transport::control_subscriber(&session, &keys, key).await?;
                Way::Zenoh { session, keys, listener, publisher, control }
            }
            LinkConfig::Grpc { url, opts } => {
                // Both clients retry forever: a learner that goes away may come back resumed.
                let (latest, follower) = crowdnav_rpc::follow_weights(url, opts.clone(), Backoff::default(), key);
                let sink = RolloutSink::new(url, opts.clone(), actor_id, Backoff::default());
                Way::Grpc { url: url.clone(), sink, latest, follower }
            }
        }))
    }

    /// The newest weights received so far, kept current in the background.
    pub fn latest(&self) -> LatestWeights {
        match &self.0 {
            Way::Zenoh { listener, .. } => listener.latest(),
            Way::Grpc { latest, .. } => latest.clone(),
        }
    }

    /// Waits up to `deadline` for the learner's first weights; returns their version.
    pub async fn first_weights(&mut self, deadline: Duration) -> anyhow::Result<u64> {
        match &mut self.0 {
            Way::Zenoh { session, keys, listener, .. } => listener.fetch_latest(session, keys, deadline).await,
            Way::Grpc { url, latest, follower, .. } => {
                let got = tokio::time::timeout(deadline, latest.wait_for(Option::is_some)).await;
                match got {
                    Ok(Ok(w)) => Ok(w.as_ref().expect("waited for Some").version),
                    Ok(Err(_)) => Err(follower.await?.err().unwrap_or_else(|| anyhow::anyhow!("the weights stream from {url} ended"))),
                    Err(_) => anyhow::bail!("no weights from the learner at {url} within {deadline:?}"),
                }
            }
        }
    }

    /// Sends one encoded chunk; returns once the transport has it (gRPC: the learner acked it).
    pub async fn send(&mut self, chunk: &Bytes) -> anyhow::Result<()> {
        match &mut self.0 {
            Way::Zenoh { publisher, .. } => publisher.put(chunk.clone()).await.map_err(|e| anyhow::anyhow!("publish rollout: {e}")),
            Way::Grpc { sink, .. } => Ok(sink.send(chunk.clone()).await?),
        }
    }

    /// Called now and then while waiting for a version: zenoh asks `weights/latest`, in case a
    /// broadcast was missed while the link was down (a failed query is only logged: the next one
    /// may work); the gRPC follower resubscribes by itself, so here it is only checked for having
    /// given up (a refused token), which is an error.
    pub async fn refresh_weights(&mut self) -> anyhow::Result<()> {
        match &mut self.0 {
            Way::Zenoh { session, keys, listener, .. } => {
                if let Err(e) = listener.query_latest(session, keys).await {
                    tracing::debug!("weights/latest: {e}");
                }
                Ok(())
            }
            Way::Grpc { url, follower, .. } if follower.is_finished() => {
                Err(follower.await?.err().unwrap_or_else(|| anyhow::anyhow!("the weights stream from {url} ended")))
            }
            Way::Grpc { .. } => Ok(()),
        }
    }

    /// The flag the learner's stop message sets. Over gRPC there is none: the actor runs until it
    /// is stopped, waiting for a learner that went away to come back (a resumed run).
    pub fn learner_stop(&self) -> Arc<AtomicBool> {
        match &self.0 {
            Way::Zenoh { control, .. } => control.flag(),
            Way::Grpc { .. } => Arc::new(AtomicBool::new(false)),
        }
    }
}
