//! The learner's side: rollout chunks in from zenoh and, when it serves gRPC, from the gRPC
//! rollout service; every policy version out to both. The learner sees `(source, bytes)` pairs
//! and weight blobs, never a transport.

use std::time::Duration;

use anyhow::Context;
use crowdnav_proto::{ChunkKey, Integrity, Seal};
use crowdnav_rpc::{RolloutReceiver, ServerConfig, ServerHandle, Services, WeightsHub};
use crowdnav_transport::zenoh::{self, handlers::FifoChannelHandler, pubsub::Subscriber, sample::Sample};
use crowdnav_transport::{Keys, WeightsBroadcaster, ZenohConfig};
use serde::{Deserialize, Serialize};

/// `[learner] rollouts_from`: which zenoh keys the learner reads chunks from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RolloutsFrom {
    /// Each actor's own stream (`crowdnav/<run>/rollouts/<actor>`).
    #[default]
    Actors,
    /// What a standalone replay service admitted (`crowdnav/<run>/admitted/<actor>`).
    Replay,
}

/// How the learner faces its actors.
pub struct LearnerLinkConfig {
    pub run: String,
    pub zenoh: ZenohConfig,
    pub rollouts_from: RolloutsFrom,
    /// Chunks buffered per transport before actors are pushed back.
    pub ingest_capacity: usize,
    /// The digest weights are published with (`[run] integrity`).
    pub integrity: Integrity,
    /// The run's shared key: weights and the stop message carry its MAC when set.
    pub chunk_key: Option<ChunkKey>,
    /// Also serve gRPC: the server's settings and the control services (checkpoints, status) it
    /// carries beside the rollout and weights services this link adds.
    pub grpc: Option<(ServerConfig, Services)>,
}

/// The learner's open data plane. It owns the tokio runtime its transports run on, so the
/// learner itself stays synchronous.
pub struct LearnerLink {
    rt: tokio::runtime::Runtime,
    keys: Keys,
    chunk_key: Option<ChunkKey>,
    session: zenoh::Session,
    broadcaster: WeightsBroadcaster,
    zenoh_rollouts: Subscriber<FifoChannelHandler<Sample>>,
    grpc_rollouts: Option<RolloutReceiver>,
    hub: Option<WeightsHub>,
    server: Option<ServerHandle>,
}

impl LearnerLink {
    /// Opens the zenoh session, subscribes to the rollouts, and starts the gRPC server when
    /// configured; returns once every port is bound, so a bad address fails here.
    pub fn open(c: LearnerLinkConfig) -> anyhow::Result<LearnerLink> {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
        let keys = Keys::new(&c.run)?;
        let seal = Seal::of(c.integrity, c.chunk_key.as_ref());
        let (session, broadcaster, zenoh_rollouts) = rt.block_on(async {
            let session = crowdnav_transport::open(&c.zenoh).await?;
            let b = WeightsBroadcaster::new(&session, &keys, seal.clone(), c.zenoh.shared_memory_in_use()).await?;
            let from = match c.rollouts_from {
                RolloutsFrom::Actors => keys.all_rollouts(),
                RolloutsFrom::Replay => keys.all_admitted(),
            };
            let s = crowdnav_transport::chunk_subscriber(&session, from, c.ingest_capacity.max(1)).await?;
            anyhow::Ok((session, b, s))
        })?;
        let (server, grpc_rollouts, hub) = match c.grpc {
            Some((config, mut services)) => {
                let (tx, rx) = crowdnav_rpc::rollout_channel(c.ingest_capacity);
                let hub = WeightsHub::new(seal);
                (services.rollouts, services.weights) = (Some(tx), Some(hub.clone()));
                let server = rt.block_on(crowdnav_rpc::spawn(services, config)).context("config field `learner.grpc_listen`")?;
                tracing::info!("learner gRPC server at {} (actors: `[actor] transport = \"grpc\"`, learner_url = \"{}\")", server.url(), server.url());
                (Some(server), Some(rx), Some(hub))
            }
            None => (None, None, None),
        };
        Ok(LearnerLink { rt, keys, chunk_key: c.chunk_key, session, broadcaster, zenoh_rollouts, grpc_rollouts, hub, server })
    }

    /// Sends policy `version` (the serialized model `blob`) to every actor.
    pub fn publish(&self, version: u64, blob: &[u8]) -> anyhow::Result<()> {
        if let Some(hub) = &self.hub {
            hub.publish(version, blob);
        }
        self.rt.block_on(self.broadcaster.publish(version, blob)).map(drop)
    }

    /// Waits up to `timeout` for one chunk from either transport and hands it to `admit` as
    /// `(source, bytes)`. Without gRPC this blocks on zenoh's channel directly; with it, both
    /// channels are awaited together on the runtime (no polling).
    pub fn next_chunk(&mut self, timeout: Duration, mut admit: impl FnMut(&str, &[u8])) -> anyhow::Result<()> {
        let Some(grpc) = &mut self.grpc_rollouts else {
            match self.zenoh_rollouts.recv_timeout(timeout) {
                Ok(Some(sample)) => admit(sample.key_expr().as_ref(), &sample.payload().to_bytes()),
                Ok(None) => {}
                Err(e) => anyhow::bail!("rollout subscriber closed: {e}"),
            }
            return Ok(());
        };
        let zenoh = &self.zenoh_rollouts;
        self.rt.block_on(async {
            tokio::select! {
                sample = zenoh.recv_async() => {
                    let sample = sample.map_err(|e| anyhow::anyhow!("rollout subscriber closed: {e}"))?;
                    admit(sample.key_expr().as_ref(), &sample.payload().to_bytes());
                }
                item = grpc.recv() => {
                    let (source, bytes) = item.context("the gRPC rollout service stopped")?;
                    admit(&source, &bytes);
                }
                _ = tokio::time::sleep(timeout) => {}
            }
            anyhow::Ok(())
        })
    }

    /// Tells the zenoh actors to stop (best effort), stops the gRPC server and closes the session.
    pub fn close(mut self) -> anyhow::Result<()> {
        let _ = self.rt.block_on(crowdnav_transport::send_stop(&self.session, &self.keys, self.chunk_key.as_ref()));
        if let Some(server) = self.server.take() {
            self.rt.block_on(server.shutdown())?;
        }
        let session = self.session;
        self.rt.block_on(async { session.close().await.ok() });
        Ok(())
    }
}
