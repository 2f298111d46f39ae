//! The end-to-end tests in one binary (one link of the crowdnav stack instead of six): each
//! module starts real `crowdnav` processes, as a user would.
mod common;

mod cli;
mod cluster_netns;
mod experiment_e2e;
mod faults;
mod grpc_e2e;
mod replay_service;
mod train_e2e;
