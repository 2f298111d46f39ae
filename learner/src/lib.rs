//! `crowdnav-learner`: the central learner. It admits rollout chunks from the actors into the
//! replay store, runs the PPO update (`ppo.rs`, one file, top to bottom) on burn's autodiff CPU
//! device, broadcasts each new policy version (through `crowdnav-dataplane`'s `LearnerLink`),
//! writes checkpoints and metrics.

pub use crowdnav_checkpoint as checkpoint;
pub mod ppo;
mod recorded;
pub mod run;

pub use checkpoint::{Checkpoint, Counters, Manifest};
pub use ppo::{Ppo, PpoConfig, UpdateStats};
pub use recorded::recorded_chunk;
pub use run::{Learner, LearnerRun, LearnerSettings, RolloutsFrom, RunSummary, train};
