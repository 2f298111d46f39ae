//! `crowdnav-mpc`: the paper's MPC baselines (ED-MPC-EDC, -AEDC, -MDC with any predictor) as
//! planners behind the env's [`crowdnav_env::Planner`] trait, solved with SLSQP (spec `mpc.md`).
//!
//! Depends only on the env: the predictor reaches the MPC through the env's forecasts.

pub mod bench;
pub mod config;
pub mod planner;
pub mod problem;
pub mod solve;

pub use bench::{BenchReport, bench, report};
pub use config::{CostWeights, Dynamics, GoalNormaliser, MdCovariance, MdNormaliser, MpcConfig, MpcVariant, Profile, SoftWeights, SolverConfig};
pub use planner::{EpisodeSolves, MpcHandle, MpcPlanner, MpcShared, StepStats, planner};
pub use problem::{Limits, PedestrianPrediction, Problem, Scene};
pub use solve::{Solution, solve};
