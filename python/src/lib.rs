//! `crowdnav_py._core`: the Rust half of the `crowdnav_py` Python package. The gymnasium classes
//! (`crowdnav_py.CrowdNavEnv`, `crowdnav_py.CrowdNavVectorEnv`) and `crowdnav_py.evaluate` are
//! thin Python over these types:
//!
//! * [`spec::EnvSpec`]: the keyword arguments resolved into a checked `EnvConfig`, the split's
//!   scenarios and the predictor;
//! * [`core::VecCore`]: N `CrowdEnv`s stepped in one call (rayon), writing into numpy arrays;
//! * [`eval::evaluate`]: the paper's evaluation protocol and Table III row;
//! * [`rollout`]: reference rollouts through the project's `VecEnv` and a bare `CrowdEnv`, for
//!   the tests.
//!
//! Nothing here panics into Python: arguments are checked (a `ConfigError` names the field) and
//! every entry point runs under [`errors::guard`].

use pyo3::prelude::*;

mod core;
mod errors;
mod eval;
mod rollout;
mod spec;

pyo3::create_exception!(crowdnav_py, ResetNeeded, pyo3::exceptions::PyRuntimeError, "step() on an env that has not been reset, or whose episode is over.");

pub(crate) fn reset_needed(message: String) -> PyErr {
    ResetNeeded::new_err(message)
}

/// The observation space's bounds: no feature of the env reaches this magnitude but the predicted
/// covariances, which have their own (`EnvSpec.spatial_bounds`, per column).
pub use crowdnav_env::OBSERVATION_BOUND;

#[pymodule]
#[pyo3(name = "_core")]
fn crowdnav_core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add_class::<spec::EnvSpec>()?;
    m.add_class::<core::VecCore>()?;
    m.add_function(wrap_pyfunction!(eval::evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(rollout::rust_vec_env_rollout, m)?)?;
    m.add_function(wrap_pyfunction!(rollout::rust_env_rollout, m)?)?;
    m.add("ConfigError", py.get_type::<errors::ConfigError>())?;
    m.add("ResetNeeded", py.get_type::<ResetNeeded>())?;
    m.add("EVENT_NAMES", core::EVENT_NAMES.to_vec())?;
    m.add("NO_EVENT", core::NO_EVENT)?;
    m.add("OBSERVATION_BOUND", OBSERVATION_BOUND)?;
    m.add("SPLITS", spec::SPLITS.to_vec())?;
    m.add("PREDICTORS", crowdnav_predictor::Pretrained::ALL.iter().map(|p| p.name()).collect::<Vec<_>>())?;
    m.add("HISTORY", crowdnav_env::HISTORY)?;
    m.add("HORIZON", crowdnav_env::HORIZON)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
