//! How failures cross into Python: a bad argument is a `ConfigError` (a `ValueError`) whose
//! message starts with, and whose `field` attribute holds, the argument or config field at fault;
//! a missing dataset is a `FileNotFoundError`; a Rust panic (a bug) becomes a `RuntimeError`
//! instead of unwinding into the interpreter.

use std::fmt::Display;
use std::panic::{AssertUnwindSafe, catch_unwind};

use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

pyo3::create_exception!(crowdnav_py, ConfigError, PyValueError, "A bad argument or config value. `field` names it (e.g. `split`, `env.robot.v_pref`).");

/// A `ConfigError` for `field`: the message is `"{field}: {message}"`.
pub fn config_error(field: &str, message: impl Display) -> PyErr {
    let err = ConfigError::new_err(format!("{field}: {message}"));
    Python::attach(|py| {
        // Setting an attribute on a fresh exception instance cannot fail short of memory
        // exhaustion; the message names the field either way.
        let _ = err.value(py).setattr("field", field);
    });
    err
}

/// The simulator's own validation error, which already names its field (`env.…`).
pub fn from_env_config(e: crowdnav_env::ConfigError) -> PyErr {
    config_error(&e.field, e.message)
}

/// A plain `ValueError` (bad data rather than a bad setting).
pub fn value_error(message: impl Display) -> PyErr {
    PyValueError::new_err(message.to_string())
}

/// Runs `f`, turning a panic into a `RuntimeError` so that no unwinding reaches Python.
pub fn guard<T>(what: &str, f: impl FnOnce() -> PyResult<T>) -> PyResult<T> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(payload) => {
            let msg = payload.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| payload.downcast_ref::<String>().cloned()).unwrap_or_default();
            Err(PyRuntimeError::new_err(format!("crowdnav internal error in {what} (a bug; please report it): {msg}")))
        }
    }
}
