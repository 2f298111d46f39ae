//! `crowdnav-dataplane`: how rollout chunks travel from actors to the learner and policy
//! versions back, over zenoh (`crowdnav-transport`, the default) or gRPC (`crowdnav-rpc`'s
//! rollout and weights services, for sites where zenoh cannot run).
//!
//! * [`ActorLink`]: the actor's side, chunks out and the newest weights in, one type whichever
//!   transport `[actor] transport` names.
//! * [`LearnerLink`]: the learner's side, `(source, bytes)` chunks in from every transport the run
//!   serves and each new version out to all of them.
//! * [`replay_service`]: `crowdnav replay`, the learner's admission as a zenoh process of its own
//!   between the actors and the learner.
//!
//! Everything else the two crates below carry is control: checkpoints, status and health
//! (`crowdnav-rpc`), the router and the stop message (`crowdnav-transport`).

mod actor;
mod learner;
pub mod replay_service;

pub use actor::{ActorLink, LinkConfig};
pub use crowdnav_rpc::Bytes;
pub use crowdnav_transport::{LatestWeights, Weights, WeightsCheck};
pub use learner::{LearnerLink, LearnerLinkConfig, RolloutsFrom};
