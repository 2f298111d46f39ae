//! The predictor's integration tests in one binary: the burn model, the env's `inferred` mode,
//! the authors' golden path, and the committed weights.
mod common;

mod burn_model;
mod env_predictor;
mod golden_predictor;
mod own_weights;
