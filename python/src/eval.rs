//! The paper's evaluation protocol from Python: every scenario of the split once, in order, one
//! env without auto-reset, scored by the Rust metrics (`EpisodeTracker`, `Summary`), so a row
//! is the Table III row the Rust tools print.

use std::time::Instant;

use crowdnav_env::metrics::EpisodeTracker;
use crowdnav_env::{CrowdEnv, EpisodeRecord, GoalSeek, HumanDriver, MeanStd, MetricOptions, Observation, Planner, Summary};
use numpy::{PyArray1, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::errors::{config_error, from_env_config, guard};
use crate::spec::EnvSpec;

enum Driver {
    Builtin(Box<dyn Planner>),
    Python { policy: Py<PyAny>, reset: Option<Py<PyAny>> },
}

fn parse_planner(name: &str) -> PyResult<Box<dyn Planner>> {
    let bad = || config_error("planner", format!("'{name}' is not one of 'human-driver', 'goal-seek', 'goal-seek:<speed fraction in (0, 1]>'"));
    match name {
        "human-driver" => Ok(Box::new(HumanDriver)),
        "goal-seek" => Ok(Box::new(GoalSeek { speed_fraction: 0.8 })),
        _ => {
            let f: f32 = name.strip_prefix("goal-seek:").ok_or_else(bad)?.parse().map_err(|_| bad())?;
            if !(f > 0.0 && f <= 1.0) {
                return Err(bad());
            }
            Ok(Box::new(GoalSeek { speed_fraction: f }))
        }
    }
}

/// One observation as fresh numpy arrays (the env's observation-space keys).
pub fn obs_dict<'py>(py: Python<'py>, spec: &EnvSpec, o: &Observation) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("robot_node", PyArray1::from_slice(py, &o.robot_node))?;
    d.set_item("temporal_edges", PyArray1::from_slice(py, &o.temporal_edges))?;
    d.set_item("spatial_edges", PyArray1::from_slice(py, &o.spatial_edges).reshape([spec.cfg.splits.max_pedestrians, o.width])?)?;
    d.set_item("visible_masks", PyArray1::from_slice(py, &o.visible_mask))?;
    d.set_item("detected_human_num", PyArray1::from_slice(py, &[o.detected_human_num() as f32]))?;
    if spec.vehicles() > 0 {
        d.set_item("vehicle_edges", PyArray1::from_slice(py, &o.vehicle_edges).reshape([spec.vehicles(), 2])?)?;
        d.set_item("detected_vehicle_num", PyArray1::from_slice(py, &[o.visible_vehicles as f32]))?;
    }
    Ok(d)
}

/// `run_episode` with a Python policy: stops at the first exception the policy raises.
fn python_episode(py: Python<'_>, spec: &EnvSpec, env: &mut CrowdEnv, policy: &Py<PyAny>, reset: Option<&Py<PyAny>>, index: usize) -> PyResult<EpisodeRecord> {
    env.reset(index);
    if let Some(r) = reset {
        r.call0(py)?;
    }
    let [px, py0, ..] = env.observation().robot_node;
    let mut tracker = EpisodeTracker::new(env.scenario().id, [px, py0]);
    loop {
        let t0 = Instant::now();
        let obs = obs_dict(py, spec, env.observation())?;
        let out = policy.call1(py, (obs,))?;
        let action: Result<(f32, f32), PyErr> = out.bind(py).extract();
        let (a0, a1) = action.map_err(|e| pyo3::exceptions::PyTypeError::new_err(format!("policy: must return an action of 2 numbers ({})", e.value(py))))?;
        if !(a0.is_finite() && a1.is_finite()) {
            return Err(crate::errors::value_error(format!("policy: returned [{a0}, {a1}]; actions must be finite")));
        }
        let t = env.step([a0, a1]);
        let elapsed = t0.elapsed().as_secs_f64();
        let [px, py0, ..] = env.observation().robot_node;
        if let Some(record) = tracker.record(&t, [px, py0], elapsed) {
            return Ok(record);
        }
    }
}

fn mean_std<'py>(py: Python<'py>, m: &MeanStd) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("mean", m.mean)?;
    d.set_item("std", m.std)?;
    Ok(d)
}

fn summary_dict<'py>(
    py: Python<'py>,
    s: &Summary,
    records: &[EpisodeRecord],
    with_records: bool,
    dt: f64,
    opts: MetricOptions,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("planner", &s.planner)?;
    d.set_item("split", &s.split)?;
    d.set_item("episodes", s.episodes)?;
    d.set_item("success_rate", s.success_rate)?;
    d.set_item("collision_rate", s.collision_rate)?;
    d.set_item("vehicle_collision_rate", s.vehicle_collision_rate)?;
    d.set_item("timeout_rate", s.timeout_rate)?;
    let stats = [
        ("nav_time_s", &s.nav_time_s),
        ("path_length_m", &s.path_length_m),
        ("intrusion_ratio_pct", &s.intrusion_ratio_pct),
        ("intrusion_min_dist_m", &s.intrusion_min_dist_m),
        ("intrusion_speed_mps", &s.intrusion_speed_mps),
        ("step_compute_time_s", &s.step_compute_time_s),
    ];
    for (k, m) in stats {
        d.set_item(k, mean_std(py, m)?)?;
    }
    d.set_item("collision_cases", s.collision_cases.clone())?;
    d.set_item("timeout_cases", s.timeout_cases.clone())?;
    d.set_item("intrusions_pooled", s.intrusions_pooled_count())?;
    // The row as the paper prints it: rates and mean±std with two decimals.
    let row = PyDict::new(py);
    for (k, v) in [("success_rate", s.success_rate), ("collision_rate", s.collision_rate), ("timeout_rate", s.timeout_rate)] {
        row.set_item(k, format!("{v:.2}"))?;
    }
    for (k, m) in &stats[..5] {
        row.set_item(*k, m.paper())?;
    }
    d.set_item("row", row)?;
    if with_records {
        let list = PyList::empty(py);
        for r in records {
            let e = PyDict::new(py);
            e.set_item("scenario", r.scenario)?;
            e.set_item("outcome", r.outcome.name())?;
            e.set_item("steps", r.steps)?;
            e.set_item("nav_time_s", r.nav_time_s(dt, opts.nav_time_full_steps))?;
            e.set_item("path_length_m", r.path_length_m)?;
            e.set_item("episode_reward", r.episode_reward)?;
            e.set_item("intrusion_steps", r.intrusions.len())?;
            e.set_item("intrusion_ratio_pct", r.intrusion_ratio_pct())?;
            list.append(e)?;
        }
        d.set_item("records", list)?;
    }
    Ok(d)
}

/// Evaluates a Python `policy` (observation dict → action) or a built-in `planner` on every
/// scenario of `spec`'s split; returns the summary (Table III row) as a dict.
#[pyfunction]
#[pyo3(signature = (spec, *, policy = None, reset = None, planner = None, name = None, nav_time_full_steps = false, per_episode_intrusion = false, records = false))]
#[allow(clippy::too_many_arguments)]
pub fn evaluate<'py>(
    py: Python<'py>,
    spec: &Bound<'py, EnvSpec>,
    policy: Option<Py<PyAny>>,
    reset: Option<Py<PyAny>>,
    planner: Option<&str>,
    name: Option<String>,
    nav_time_full_steps: bool,
    per_episode_intrusion: bool,
    records: bool,
) -> PyResult<Bound<'py, PyDict>> {
    guard("evaluate", || {
        let spec = spec.get();
        let driver = match (policy, planner) {
            (Some(_), Some(_)) => return Err(config_error("planner", "give a policy or a planner, not both")),
            (None, None) => return Err(config_error("policy", "give a policy (a callable: observation → action) or a planner name")),
            (Some(policy), None) => Driver::Python { policy, reset },
            (None, Some(p)) => Driver::Builtin(parse_planner(p)?),
        };
        let mut cfg = spec.cfg.clone();
        let label = match &driver {
            Driver::Builtin(p) => {
                if p.replays_human_driver() {
                    cfg.human_driver = true;
                } else if cfg.human_driver {
                    return Err(config_error(
                        "human_driver",
                        "True replays the logged driver and ignores the planner; evaluate planner='human-driver' instead",
                    ));
                }
                name.unwrap_or_else(|| p.name())
            }
            Driver::Python { .. } => {
                if cfg.human_driver {
                    return Err(config_error("human_driver", "True replays the logged driver and ignores the policy; evaluate planner='human-driver' instead"));
                }
                name.unwrap_or_else(|| "python-policy".into())
            }
        };
        let dt = cfg.time_step;
        let mut env = CrowdEnv::new(cfg, spec.scenarios.clone(), spec.predictor.clone()).map_err(from_env_config)?;
        let recs: Vec<EpisodeRecord> = match driver {
            Driver::Builtin(mut p) => py.detach(|| crowdnav_env::evaluate(&mut env, p.as_mut(), |_| {})),
            Driver::Python { policy, reset } => {
                (0..spec.scenarios.len()).map(|i| python_episode(py, spec, &mut env, &policy, reset.as_ref(), i)).collect::<PyResult<_>>()?
            }
        };
        let opts = MetricOptions { nav_time_full_steps, per_episode_intrusion };
        let s = Summary::new(&label, spec.split_name(), &recs, dt, opts);
        summary_dict(py, &s, &recs, records, dt, opts)
    })
}
