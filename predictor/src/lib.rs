//! `crowdnav-predictor`: the Polar Collision Grid pedestrian predictor (PCG, ITSC 2023) and its
//! uncertainty-aware variant (UAW-PCG, IEEE T-IV 2024), ported from the authors' code
//! (spec `predictor.md`, `predictor_checkpoint.md`).
//!
//! * [`data`]: HBS windows and splits; [`grid`]: the TTC polar grid in both conventions;
//! * [`fast`] + [`rollout`]: hand-tuned batched f32 inference and the 11-step closed loop, with
//!   dropout `off` / `on` / `seeded`;
//! * [`model`] + [`train`]: the burn model (import of the published weights, training);
//! * [`metrics`]: ADE, FDE, NLL, ΔESV; [`eval`]: Table II evaluation;
//! * [`env_predictor`] + [`cache`]: the simulator's `inferred` mode with exact caching;
//! * `crowdnav predictor train|eval` and `crowdnav bench predictor` live in the binary (`src/predictor/`).

pub mod cache;
pub mod data;
pub mod env_predictor;
pub mod eval;
pub mod fast;
pub mod grid;
pub mod metrics;
pub mod model;
pub mod rollout;
pub mod spec;
pub mod train;
pub mod weights;

pub use env_predictor::{PcgPredictor, PredictorOptions, load_predictor, load_trajectory_predictor};
pub use rollout::{Dropout, DropoutMode};
pub use spec::PredictorSpec;
pub use weights::{Params, Pretrained};
