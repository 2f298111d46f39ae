//! The policy's integration tests in one binary: the network (spec §15) and the policy spec.
mod policy;
mod spec;
