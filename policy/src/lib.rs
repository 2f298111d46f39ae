//! The navigation policy's actor-critic (spec `policy_ppo.md` §4–§5): the CrowdNav++
//! `selfAttn_merge_SRNN` network in burn, its diagonal-Gaussian action distribution, observation
//! batching that skips absent pedestrian slots, weight bytes, and a trained policy as a planner
//! with the spec that describes it. The actor runs the network on a plain device, the learner on
//! an autodiff one; PPO itself lives in the learner.

pub mod config;
pub mod dist;
pub mod grad;
pub mod init;
pub mod io;
pub mod net;
pub mod obs;
pub mod planner;
pub mod spec;

pub use config::{DEAD_LAYER_PARAMS, InputFrame, PolicyConfig};
pub use dist::{entropy, log_prob, log_prob_slice, sample};
pub use grad::{global_grad_norm, global_grad_norm_clip};
pub use io::{from_bytes, load_file, save_file, to_bytes};
pub use net::{ActOutput, ActingPolicy, GruCell, MultiHeadAttention, PolicyNet, PolicyOutput, ego_frame, goal_relative};
pub use obs::{ObsBatch, PAD};
pub use planner::{PolicyPlanner, TrainedPolicy};
pub use spec::{Network, PolicySpec, PredictorRef};
