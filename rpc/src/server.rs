//! One gRPC server for any subset of the services, standalone or inside the learner's runtime.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use anyhow::Context;
use tokio::sync::watch;
use tonic::transport::server::TcpIncoming;
use tonic::transport::{Identity, Server, ServerTlsConfig};
use tonic_health::ServingStatus;

use crate::checkpoints::CheckpointServer;
use crate::conn::{Auth, ServerTls};
use crate::pb::checkpoint_service_server::{self, CheckpointServiceServer};
use crate::pb::rollout_service_server::{self, RolloutServiceServer};
use crate::pb::status_service_server::{self, StatusServiceServer};
use crate::pb::weights_service_server::{self, WeightsServiceServer};
use crate::rollouts::{RolloutSender, RolloutServer, UPLOAD_OVERHEAD};
use crate::status::{SharedStatus, StatusServer};
use crate::weights::{WeightsHub, WeightsServer};

/// Where and how the server listens.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerConfig {
    /// Port 0 picks a free one ([`ServerHandle::local_addr`] tells which).
    pub listen: SocketAddr,
    /// Every service but health requires `authorization: Bearer <token>` when set.
    pub token: Option<String>,
    pub tls: Option<ServerTls>,
    /// Largest encoded rollout chunk accepted; bigger uploads are refused (OUT_OF_RANGE) by
    /// tonic's decoder before they are buffered, and counted.
    pub max_chunk_bytes: usize,
    /// How often `CheckpointService.Watch` looks for new checkpoints.
    pub watch_interval: Duration,
}

impl ServerConfig {
    pub fn new(listen: SocketAddr) -> ServerConfig {
        ServerConfig { listen, token: None, tls: None, max_chunk_bytes: 64 << 20, watch_interval: Duration::from_millis(500) }
    }
}

/// The services to serve; those left None are not offered.
#[derive(Debug, Default)]
pub struct Services {
    /// A checkpoints root (`RUN_DIR/checkpoints`; see `crowdnav_checkpoint::root_of`).
    pub checkpoints: Option<PathBuf>,
    /// Where the rollout service puts received chunks (from [`crate::rollout_channel`]).
    pub rollouts: Option<RolloutSender>,
    pub weights: Option<WeightsHub>,
    pub status: Option<SharedStatus>,
}

/// What the server refused, for logs and `crowdnav status`.
#[derive(Debug, Default)]
pub struct ServerCounters {
    pub(crate) unauthenticated: AtomicU64,
    pub(crate) oversized: AtomicU64,
}

impl ServerCounters {
    /// Requests refused for a missing or wrong bearer token.
    pub fn unauthenticated(&self) -> u64 {
        self.unauthenticated.load(Ordering::Relaxed)
    }

    /// Rollout uploads refused for their size.
    pub fn oversized(&self) -> u64 {
        self.oversized.load(Ordering::Relaxed)
    }
}

/// Set to true when the server stops; the never-ending streams (Watch, Subscribe, rollouts) end
/// on it, so that a graceful shutdown does not wait for them forever.
pub(crate) type Stop = watch::Receiver<bool>;

/// Resolves once `stop` is set (or its sender is gone).
pub(crate) async fn stopped(stop: &mut Stop) {
    let _ = stop.wait_for(|s| *s).await;
}

/// A running server. Dropping it stops the server too (its stop sender goes, which every stream
/// and the accept loop watch); [`ServerHandle::shutdown`] also waits for the end.
#[derive(Debug)]
pub struct ServerHandle {
    addr: SocketAddr,
    tls: bool,
    stop: watch::Sender<bool>,
    task: tokio::task::JoinHandle<anyhow::Result<()>>,
    counters: Arc<ServerCounters>,
}

impl ServerHandle {
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// The URL clients use: `http://` or `https://` and the bound address.
    pub fn url(&self) -> String {
        format!("{}://{}", if self.tls { "https" } else { "http" }, self.addr)
    }

    pub fn counters(&self) -> &ServerCounters {
        &self.counters
    }

    /// Stops accepting, ends the open streams, and waits (a few seconds at most) for the server.
    pub async fn shutdown(self) -> anyhow::Result<()> {
        self.stop.send_replace(true);
        let abort = self.task.abort_handle();
        match tokio::time::timeout(Duration::from_secs(5), self.task).await {
            Ok(joined) => joined.context("the gRPC server task panicked")?,
            Err(_) => {
                abort.abort();
                tracing::warn!("gRPC server on {} did not stop within 5 s; aborted", self.addr);
                Ok(())
            }
        }
    }
}

/// Binds `config.listen` and serves `services` plus `grpc.health.v1` (SERVING for each of them)
/// on the current tokio runtime; returns once the port is bound, so errors come back here.
pub async fn spawn(services: Services, config: ServerConfig) -> anyhow::Result<ServerHandle> {
    let counters = Arc::new(ServerCounters::default());
    let auth = Auth::new(config.token.as_deref(), counters.clone());
    let (stop_tx, stop) = watch::channel(false);
    let mut builder = Server::builder();
    if let Some(tls) = &config.tls {
        let cert = std::fs::read(&tls.cert_pem).with_context(|| format!("cannot read the server certificate {}", tls.cert_pem.display()))?;
        let key = std::fs::read(&tls.key_pem).with_context(|| format!("cannot read the server key {}", tls.key_pem.display()))?;
        builder = builder.tls_config(ServerTlsConfig::new().identity(Identity::from_pem(cert, key))).context("server TLS settings")?;
    }
    let (health, health_service) = tonic_health::server::health_reporter();
    let mut router = builder.add_service(health_service);
    let mut serving = Vec::new();
    if let Some(root) = services.checkpoints {
        let svc = CheckpointServer { root, watch_interval: config.watch_interval, stop: stop.clone() };
        router = router.add_service(CheckpointServiceServer::with_interceptor(svc, auth.clone()));
        serving.push(checkpoint_service_server::SERVICE_NAME);
    }
    if let Some(tx) = services.rollouts {
        let svc = RolloutServer { tx, counters: counters.clone(), stop: stop.clone() };
        let svc = RolloutServiceServer::new(svc).max_decoding_message_size(config.max_chunk_bytes.saturating_add(UPLOAD_OVERHEAD));
        router = router.add_service(tonic::service::interceptor::InterceptedService::new(svc, auth.clone()));
        serving.push(rollout_service_server::SERVICE_NAME);
    }
    if let Some(hub) = services.weights {
        router = router.add_service(WeightsServiceServer::with_interceptor(WeightsServer { hub, stop: stop.clone() }, auth.clone()));
        serving.push(weights_service_server::SERVICE_NAME);
    }
    if let Some(status) = services.status {
        router = router.add_service(StatusServiceServer::with_interceptor(StatusServer { status, counters: counters.clone() }, auth.clone()));
        serving.push(status_service_server::SERVICE_NAME);
    }
    for name in &serving {
        health.set_service_status(name, ServingStatus::Serving).await;
    }

    let incoming = TcpIncoming::bind(config.listen).with_context(|| format!("cannot listen on {}", config.listen))?.with_nodelay(Some(true));
    let addr = incoming.local_addr()?;
    let mut shutdown = stop.clone();
    let task =
        tokio::spawn(async move { router.serve_with_incoming_shutdown(incoming, async move { stopped(&mut shutdown).await }).await.context("gRPC server") });
    tracing::info!("gRPC server on {addr} ({}): {}", if config.tls.is_some() { "TLS" } else { "plaintext" }, serving.join(", "));
    Ok(ServerHandle { addr, tls: config.tls.is_some(), stop: stop_tx, task, counters })
}
