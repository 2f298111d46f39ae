//! `crowdnav-rpc`: the gRPC face of crowdnav, for sites where zenoh cannot run and for tools
//! that only need to talk to a learner (services in `proto/crowdnav_rpc.proto`, tonic 0.14).
//!
//! * [`checkpoints`]: list, pull (chunked, every sha256 checked, installed atomically in the
//!   `crowdnav-checkpoint` layout) and watch the checkpoints of a run.
//! * [`rollouts`]: actors stream encoded rollout chunks to the learner over one bidirectional
//!   stream each; the learner reads `(source, bytes)` pairs from a bounded channel, exactly what
//!   its zenoh subscriber gives it, so one ingest loop serves both transports.
//! * [`weights`]: every new policy version, chunked, to subscribed actors.
//! * [`status`]: what the learner is doing (`crowdnav status`).
//!
//! [`server::spawn`] serves any subset of them (plus `grpc.health.v1`) either standalone
//! (`crowdnav checkpoints`) or inside the learner's tokio runtime. Every service but health
//! requires `authorization: Bearer <token>` when a token is configured, and TLS is optional.

pub mod checkpoints;
pub mod conn;
pub mod rollouts;
pub mod server;
pub mod status;
pub mod weights;

/// The generated messages and services (package `crowdnav.v1`); the messages shared with zenoh
/// (`WeightsChunk`, ...) are `crowdnav-proto`'s own types.
pub mod pb {
    tonic::include_proto!("crowdnav.v1");
}

pub use checkpoints::{list, pull, watch};
pub use conn::{Backoff, ClientOptions, ServerTls, read_token_file};
/// The byte buffer rollout chunks travel in (`Bytes::from(chunk.encode_to_vec())`).
pub use prost::bytes::Bytes;
pub use rollouts::{RolloutItem, RolloutReceiver, RolloutSender, RolloutSink, SendError, rollout_channel};
pub use server::{ServerConfig, ServerCounters, ServerHandle, Services, spawn};
pub use status::{SharedStatus, StatusSnapshot, fetch_status};
pub use weights::{LatestWeights, Weights, WeightsHub, WeightsStream, follow_weights, latest_weights, subscribe_weights};
