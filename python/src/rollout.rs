//! Reference rollouts in plain Rust, for the tests that check the Python envs step exactly as
//! the simulator does: the project's own `VecEnv` (the training actors' vector, auto-reset in the
//! same step) and a bare `CrowdEnv` driven through one episode.

use crowdnav_env::{CrowdEnv, Observation, Transition, VecEnv};
use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::core::event_code;
use crate::errors::{config_error, from_env_config, guard, value_error};
use crate::spec::EnvSpec;

/// Per-step records, flattened.
#[derive(Default)]
struct Trace {
    steps: usize,
    robot_node: Vec<f32>,
    temporal_edges: Vec<f32>,
    spatial_edges: Vec<f32>,
    visible_masks: Vec<bool>,
    detected_human_num: Vec<f32>,
    robot_state: Vec<f32>,
    reward: Vec<f64>,
    env_reward: Vec<f64>,
    pred_reward: Vec<f64>,
    done: Vec<bool>,
    event: Vec<i8>,
    scenario: Vec<i64>,
}

impl Trace {
    fn push(&mut self, env: &CrowdEnv, t: &Transition) {
        let o: &Observation = env.observation();
        self.steps += 1;
        self.robot_node.extend_from_slice(&o.robot_node);
        self.temporal_edges.extend_from_slice(&o.temporal_edges);
        self.spatial_edges.extend_from_slice(&o.spatial_edges);
        self.visible_masks.extend_from_slice(&o.visible_mask);
        self.detected_human_num.push(o.detected_human_num() as f32);
        let r = env.robot();
        self.robot_state.extend_from_slice(&[r.px, r.py, r.vx, r.vy, r.v, r.theta]);
        self.reward.push(t.reward);
        self.env_reward.push(t.env_reward);
        self.pred_reward.push(t.pred_reward);
        self.done.push(t.done);
        self.event.push(event_code(t.info));
        self.scenario.push(env.scenario().id as i64);
    }

    fn dict<'py>(self, py: Python<'py>, spec: &EnvSpec, initial: Bound<'py, PyDict>) -> PyResult<Bound<'py, PyDict>> {
        let (t, m, w) = (self.steps, spec.cfg.splits.max_pedestrians, spec.width());
        let d = PyDict::new(py);
        d.set_item("robot_node", PyArray1::from_vec(py, self.robot_node).reshape([t, 7])?)?;
        d.set_item("temporal_edges", PyArray1::from_vec(py, self.temporal_edges).reshape([t, 2])?)?;
        d.set_item("spatial_edges", PyArray1::from_vec(py, self.spatial_edges).reshape([t, m, w])?)?;
        d.set_item("visible_masks", PyArray1::from_vec(py, self.visible_masks).reshape([t, m])?)?;
        d.set_item("detected_human_num", PyArray1::from_vec(py, self.detected_human_num).reshape([t, 1])?)?;
        d.set_item("robot_state", PyArray1::from_vec(py, self.robot_state).reshape([t, 6])?)?;
        d.set_item("reward", PyArray1::from_vec(py, self.reward))?;
        d.set_item("env_reward", PyArray1::from_vec(py, self.env_reward))?;
        d.set_item("pred_reward", PyArray1::from_vec(py, self.pred_reward))?;
        d.set_item("done", PyArray1::from_vec(py, self.done))?;
        d.set_item("event", PyArray1::from_vec(py, self.event))?;
        d.set_item("scenario", PyArray1::from_vec(py, self.scenario))?;
        d.set_item("initial", initial)?;
        Ok(d)
    }
}

fn read_actions(actions: &PyReadonlyArray2<'_, f32>) -> PyResult<Vec<[f32; 2]>> {
    if actions.shape()[1] != 2 {
        return Err(value_error(format!("actions: shape {:?}, but (steps, 2) is needed", actions.shape())));
    }
    Ok(actions.as_array().rows().into_iter().map(|r| [r[0], r[1]]).collect())
}

/// Steps the project's `VecEnv` (one env, one thread, scenario-order seed `seed`) through
/// `actions`. After a terminal step its observation is already the next episode's first.
/// `terminal_reward_from_terminal_state` sets the fix of the same name (the single env's rule);
/// off, the terminal step's r_pred comes from the next episode (the authors' training quirk).
#[pyfunction]
#[pyo3(signature = (spec, actions, seed, terminal_reward_from_terminal_state = true))]
pub fn rust_vec_env_rollout<'py>(
    py: Python<'py>,
    spec: &Bound<'py, EnvSpec>,
    actions: PyReadonlyArray2<'py, f32>,
    seed: u64,
    terminal_reward_from_terminal_state: bool,
) -> PyResult<Bound<'py, PyDict>> {
    guard("rust_vec_env_rollout", || {
        let spec = spec.get();
        let acts = read_actions(&actions)?;
        let mut cfg = spec.cfg.clone();
        cfg.fixes.terminal_prediction_reward_from_terminal_state = terminal_reward_from_terminal_state;
        let mut v = VecEnv::new(&cfg, spec.scenarios.clone(), spec.predictor.clone(), 1, 1, seed).map_err(from_env_config)?;
        let initial = crate::eval::obs_dict(py, spec, v.env(0).observation())?;
        initial.set_item("scenario", v.env(0).scenario().id)?;
        let mut trace = Trace::default();
        for a in acts {
            let t = v.step(&[a])[0].transition;
            trace.push(v.env(0), &t);
        }
        trace.dict(py, spec, initial)
    })
}

/// Steps a bare `CrowdEnv` through one episode of the scenario with id `scenario`, with
/// `actions` until the episode ends (the rest are unused).
#[pyfunction]
pub fn rust_env_rollout<'py>(
    py: Python<'py>,
    spec: &Bound<'py, EnvSpec>,
    scenario: usize,
    actions: PyReadonlyArray2<'py, f32>,
) -> PyResult<Bound<'py, PyDict>> {
    guard("rust_env_rollout", || {
        let spec = spec.get();
        let acts = read_actions(&actions)?;
        let index =
            spec.index_of(scenario).ok_or_else(|| config_error("scenario", format!("{scenario} is not a scenario of the {} split", spec.split_name())))?;
        let mut env = CrowdEnv::new(spec.cfg.clone(), spec.scenarios.clone(), spec.predictor.clone()).map_err(from_env_config)?;
        env.reset(index);
        let initial = crate::eval::obs_dict(py, spec, env.observation())?;
        initial.set_item("scenario", env.scenario().id)?;
        let mut trace = Trace::default();
        for a in acts {
            let t = env.step(a);
            trace.push(&env, &t);
            if t.done {
                break;
            }
        }
        trace.dict(py, spec, initial)
    })
}
