//! `VecCore`: N [`CrowdEnv`]s stepped in one call on a rayon pool, writing observations, rewards
//! and step results straight into numpy arrays it owns (Python reads them without conversion).
//!
//! The single gymnasium env is a `VecCore` of one. Semantics follow gymnasium rather than
//! [`crowdnav_env::VecEnv`] (the training actors' vector): a terminal step returns the terminal
//! observation and its own prediction reward (exactly [`CrowdEnv::step`]), and the reset comes
//! where the autoreset mode puts it: on the next call (`NextStep`, gymnasium's default), within
//! the same call with the terminal observation kept apart (`SameStep`), or never (`Disabled`).
//! Prediction requests of all envs go to the predictor in one batch, as in `VecEnv`.

use std::sync::Arc;

use crowdnav_env::{CrowdEnv, Observation, PedestrianForecast, ScenarioSchedule, StepInfo, TrajectoryPredictor, Transition};
use numpy::{PyArray1, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use rayon::prelude::*;

use crate::errors::{config_error, guard, value_error};
use crate::spec::EnvSpec;

/// Envs per rayon task: a step costs about a microsecond (as in `VecEnv`).
const MIN_ENVS_PER_TASK: usize = 4;

/// Step events, as `event` codes; the names are `EVENT_NAMES` (the paper's events).
pub const EVENT_NAMES: [&str; 6] = ["nothing", "intrusion", "success", "collision", "vehicle_collision", "timeout"];
/// `event` of an env that did not step in this call (it was reset).
pub const NO_EVENT: i8 = -1;

pub fn event_code(info: StepInfo) -> i8 {
    match info {
        StepInfo::Nothing => 0,
        StepInfo::Danger { .. } => 1,
        StepInfo::ReachGoal => 2,
        StepInfo::Collision => 3,
        StepInfo::CollisionVehicle => 4,
        StepInfo::Timeout => 5,
    }
}

/// Success and collisions end the episode (terminated); the time-out cuts it (truncated).
pub fn is_terminated(info: StepInfo) -> bool {
    matches!(info, StepInfo::ReachGoal | StepInfo::Collision | StepInfo::CollisionVehicle)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    NextStep,
    SameStep,
    Disabled,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    /// Never reset: it cannot step.
    Fresh,
    Running,
    /// Its episode ended; it needs a reset.
    Over,
}

struct Slot {
    env: CrowdEnv,
    schedule: ScenarioSchedule,
    state: State,
    forecasts: Vec<PedestrianForecast>,
    // What this call did:
    /// Build a new observation in this call (in the next `observe` pass).
    observe: bool,
    /// A new observation was built in this call (it goes into the buffers).
    obs_changed: bool,
    reset_now: bool,
    stepped: Option<Transition>,
    step_scenario: usize,
    /// `SameStep`: the terminal observation, kept before the reset overwrote it.
    final_obs: Option<Observation>,
}

impl Slot {
    fn clear(&mut self) {
        self.observe = false;
        self.obs_changed = false;
        self.reset_now = false;
        self.stepped = None;
        self.final_obs = None;
    }

    fn reset_to(&mut self, index: usize) {
        self.env.begin_reset(index);
        self.reset_now = true;
        self.observe = true;
    }
}

/// Runs `f` on every slot, on the pool when there is one, inline otherwise (one thread: no
/// hand-over to a worker and back on every call).
fn for_each_slot(pool: Option<&rayon::ThreadPool>, slots: &mut [Slot], f: impl Fn(usize, &mut Slot) + Send + Sync) {
    match pool {
        None => slots.iter_mut().enumerate().for_each(|(i, s)| f(i, s)),
        Some(pool) => pool.install(|| slots.par_iter_mut().enumerate().with_min_len(MIN_ENVS_PER_TASK).for_each(|(i, s)| f(i, s))),
    }
}

/// `vehicle_edges` `(n, v, 2)` and `detected_vehicle_num` `(n, 1)`.
type VehicleBufs = (Py<PyArray3<f32>>, Py<PyArray2<f32>>);

/// Observation arrays, one row per env.
struct ObsBufs {
    robot_node: Py<PyArray2<f32>>,
    temporal_edges: Py<PyArray2<f32>>,
    spatial_edges: Py<PyArray3<f32>>,
    visible_masks: Py<PyArray2<bool>>,
    detected_human_num: Py<PyArray2<f32>>,
    vehicle: Option<VehicleBufs>,
    /// Envs, pedestrian rows, features per row, vehicle rows.
    dims: [usize; 4],
}

impl ObsBufs {
    fn new(py: Python<'_>, n: usize, m: usize, w: usize, v: usize) -> ObsBufs {
        ObsBufs {
            robot_node: PyArray2::zeros(py, [n, 7], false).unbind(),
            temporal_edges: PyArray2::zeros(py, [n, 2], false).unbind(),
            spatial_edges: PyArray3::zeros(py, [n, m, w], false).unbind(),
            visible_masks: PyArray2::zeros(py, [n, m], false).unbind(),
            detected_human_num: PyArray2::zeros(py, [n, 1], false).unbind(),
            vehicle: (v > 0).then(|| (PyArray3::zeros(py, [n, v, 2], false).unbind(), PyArray2::zeros(py, [n, 1], false).unbind())),
            dims: [n, m, w, v],
        }
    }

    fn dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        d.set_item("robot_node", self.robot_node.bind(py))?;
        d.set_item("temporal_edges", self.temporal_edges.bind(py))?;
        d.set_item("spatial_edges", self.spatial_edges.bind(py))?;
        d.set_item("visible_masks", self.visible_masks.bind(py))?;
        d.set_item("detected_human_num", self.detected_human_num.bind(py))?;
        if let Some((edges, num)) = &self.vehicle {
            d.set_item("vehicle_edges", edges.bind(py))?;
            d.set_item("detected_vehicle_num", num.bind(py))?;
        }
        Ok(d)
    }

    /// Writes the given observations into their rows, borrowing each array once per call (a
    /// numpy borrow costs more than copying a row).
    fn write<'a>(&self, py: Python<'_>, rows: impl Iterator<Item = (usize, &'a Observation)>) -> PyResult<()> {
        let [n, m, w, v] = self.dims;
        let (rn_b, te_b, se_b) = (self.robot_node.bind(py), self.temporal_edges.bind(py), self.spatial_edges.bind(py));
        let (vm_b, dh_b) = (self.visible_masks.bind(py), self.detected_human_num.bind(py));
        let (mut rn_g, mut te_g, mut se_g) = (borrow(rn_b, "robot_node")?, borrow(te_b, "temporal_edges")?, borrow(se_b, "spatial_edges")?);
        let (mut vm_g, mut dh_g) = (borrow(vm_b, "visible_masks")?, borrow(dh_b, "detected_human_num")?);
        let mut rn = Rows::new(&mut rn_g, "robot_node", n, 7)?;
        let mut te = Rows::new(&mut te_g, "temporal_edges", n, 2)?;
        let mut se = Rows::new(&mut se_g, "spatial_edges", n, m * w)?;
        let mut vm = Rows::new(&mut vm_g, "visible_masks", n, m)?;
        let mut dh = Rows::new(&mut dh_g, "detected_human_num", n, 1)?;
        let vb = self.vehicle.as_ref().map(|(e, c)| (e.bind(py), c.bind(py)));
        let mut vg = match &vb {
            Some((e, c)) => Some((borrow(e, "vehicle_edges")?, borrow(c, "detected_vehicle_num")?)),
            None => None,
        };
        let mut vr = match vg.as_mut() {
            Some((e, c)) => Some((Rows::new(e, "vehicle_edges", n, v * 2)?, Rows::new(c, "detected_vehicle_num", n, 1)?)),
            None => None,
        };
        for (i, obs) in rows {
            rn.row(i)?.copy_from_slice(&obs.robot_node);
            te.row(i)?.copy_from_slice(&obs.temporal_edges);
            se.row(i)?.copy_from_slice(&obs.spatial_edges);
            vm.row(i)?.copy_from_slice(&obs.visible_mask);
            dh.row(i)?[0] = obs.detected_human_num() as f32;
            if let Some((e, c)) = vr.as_mut() {
                e.row(i)?.copy_from_slice(&obs.vehicle_edges);
                c.row(i)?[0] = obs.visible_vehicles as f32;
            }
        }
        Ok(())
    }
}

fn borrow<'py, T: numpy::Element, D: numpy::ndarray::Dimension>(
    a: &Bound<'py, numpy::PyArray<T, D>>,
    name: &str,
) -> PyResult<numpy::PyReadwriteArray<'py, T, D>> {
    a.try_readwrite().map_err(|e| PyRuntimeError::new_err(format!("buffer `{name}`: {e}")))
}

/// The rows (everything after the first axis) of one of our arrays, for writing. The arrays are
/// ours, but Python may hold them (`copy=False`) and could have made them read-only or changed
/// their shape: that is an error, not a panic.
struct Rows<'a, T> {
    data: &'a mut [T],
    width: usize,
    name: &'static str,
}

impl<'a, T: numpy::Element> Rows<'a, T> {
    /// `n` rows of `width` elements each, or an error naming the array.
    fn new<'py, D: numpy::ndarray::Dimension>(
        g: &'a mut numpy::PyReadwriteArray<'py, T, D>,
        name: &'static str,
        n: usize,
        width: usize,
    ) -> PyResult<Rows<'a, T>> {
        let rows = g.shape().first().copied().unwrap_or(0);
        let data = g.as_slice_mut().map_err(|e| PyRuntimeError::new_err(format!("buffer `{name}`: {e}")))?;
        if rows != n || data.len() != n * width {
            return Err(PyRuntimeError::new_err(format!("buffer `{name}` was reshaped")));
        }
        Ok(Rows { data, width, name })
    }

    fn row(&mut self, i: usize) -> PyResult<&mut [T]> {
        let w = self.width;
        self.data.get_mut(i * w..(i + 1) * w).ok_or_else(|| PyRuntimeError::new_err(format!("buffer `{}` was reshaped", self.name)))
    }
}

/// Per-env step results.
struct StepBufs {
    reward: Py<PyArray1<f64>>,
    terminated: Py<PyArray1<bool>>,
    truncated: Py<PyArray1<bool>>,
    /// `EVENT_NAMES` index, or `NO_EVENT`.
    event: Py<PyArray1<i8>>,
    /// Intrusion steps: smallest surface distance and the AV speed then (0 otherwise).
    dmin: Py<PyArray1<f64>>,
    speed: Py<PyArray1<f64>>,
    env_reward: Py<PyArray1<f64>>,
    pred_reward: Py<PyArray1<f64>>,
    /// Scenario id the step ran in.
    step_scenario: Py<PyArray1<i64>>,
    /// Scenario id of the observation now in the buffers.
    obs_scenario: Py<PyArray1<i64>>,
    /// Envs that stepped in this call, and envs that were reset in it.
    stepped: Py<PyArray1<bool>>,
    reset: Py<PyArray1<bool>>,
}

impl StepBufs {
    fn new(py: Python<'_>, n: usize) -> StepBufs {
        StepBufs {
            reward: PyArray1::zeros(py, n, false).unbind(),
            terminated: PyArray1::zeros(py, n, false).unbind(),
            truncated: PyArray1::zeros(py, n, false).unbind(),
            event: PyArray1::zeros(py, n, false).unbind(),
            dmin: PyArray1::zeros(py, n, false).unbind(),
            speed: PyArray1::zeros(py, n, false).unbind(),
            env_reward: PyArray1::zeros(py, n, false).unbind(),
            pred_reward: PyArray1::zeros(py, n, false).unbind(),
            step_scenario: PyArray1::zeros(py, n, false).unbind(),
            obs_scenario: PyArray1::zeros(py, n, false).unbind(),
            stepped: PyArray1::zeros(py, n, false).unbind(),
            reset: PyArray1::zeros(py, n, false).unbind(),
        }
    }

    fn dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        d.set_item("reward", self.reward.bind(py))?;
        d.set_item("terminated", self.terminated.bind(py))?;
        d.set_item("truncated", self.truncated.bind(py))?;
        d.set_item("event", self.event.bind(py))?;
        d.set_item("dmin", self.dmin.bind(py))?;
        d.set_item("speed", self.speed.bind(py))?;
        d.set_item("env_reward", self.env_reward.bind(py))?;
        d.set_item("pred_reward", self.pred_reward.bind(py))?;
        d.set_item("step_scenario", self.step_scenario.bind(py))?;
        d.set_item("obs_scenario", self.obs_scenario.bind(py))?;
        d.set_item("stepped", self.stepped.bind(py))?;
        d.set_item("reset", self.reset.bind(py))?;
        Ok(d)
    }

    fn write(&self, py: Python<'_>, slots: &[Slot]) -> PyResult<()> {
        macro_rules! rows {
            ($($field:ident),*) => {
                $(
                    let b = self.$field.bind(py);
                    let mut g = borrow(b, stringify!($field))?;
                    let mut $field = Rows::new(&mut g, stringify!($field), slots.len(), 1)?;
                )*
            };
        }
        rows!(reward, terminated, truncated, event, dmin, speed, env_reward, pred_reward, step_scenario, obs_scenario, stepped, reset);
        for (i, slot) in slots.iter().enumerate() {
            let t = slot.stepped;
            let (d, v) = match t.map(|t| t.info) {
                Some(StepInfo::Danger { dmin, speed }) => (dmin as f64, speed as f64),
                _ => (0.0, 0.0),
            };
            reward.row(i)?[0] = t.map_or(0.0, |t| t.reward);
            terminated.row(i)?[0] = t.is_some_and(|t| is_terminated(t.info));
            truncated.row(i)?[0] = t.is_some_and(|t| t.info == StepInfo::Timeout);
            event.row(i)?[0] = t.map_or(NO_EVENT, |t| event_code(t.info));
            dmin.row(i)?[0] = d;
            speed.row(i)?[0] = v;
            env_reward.row(i)?[0] = t.map_or(0.0, |t| t.env_reward);
            pred_reward.row(i)?[0] = t.map_or(0.0, |t| t.pred_reward);
            step_scenario.row(i)?[0] = slot.step_scenario as i64;
            obs_scenario.row(i)?[0] = slot.env.scenario().id as i64;
            stepped.row(i)?[0] = t.is_some();
            reset.row(i)?[0] = slot.reset_now;
        }
        Ok(())
    }
}

/// N environments of one [`EnvSpec`], stepped together.
#[pyclass(module = "crowdnav_py._core")]
pub struct VecCore {
    slots: Vec<Slot>,
    predictor: Option<Arc<dyn TrajectoryPredictor>>,
    pool: Option<rayon::ThreadPool>,
    mode: Mode,
    spec: Py<EnvSpec>,
    obs: ObsBufs,
    finals: Option<ObsBufs>,
    out: StepBufs,
    /// Set when an error (a read-only or reshaped buffer) or a panic (a bug) interrupted a call
    /// after the envs moved: they may be half-stepped.
    poisoned: bool,
}

impl VecCore {
    fn check_usable(&self) -> PyResult<()> {
        if self.poisoned {
            return Err(PyRuntimeError::new_err("an earlier call was interrupted mid-step by an error, so the envs may be half-stepped; make a new env"));
        }
        Ok(())
    }

    /// One batched predictor call for the slots that need an observation, then each builds it.
    fn observe(&mut self) {
        let has_predictor = self.predictor.is_some();
        if let Some(p) = &self.predictor {
            let idx: Vec<usize> = (0..self.slots.len()).filter(|&i| self.slots[i].observe).collect();
            if !idx.is_empty() {
                let mut out: Vec<Vec<PedestrianForecast>> = idx.iter().map(|&i| std::mem::take(&mut self.slots[i].forecasts)).collect();
                let requests: Vec<_> = idx.iter().map(|&i| self.slots[i].env.prediction_request()).collect();
                match &self.pool {
                    Some(pool) => pool.install(|| p.predict(&requests, &mut out)),
                    None => p.predict(&requests, &mut out),
                }
                drop(requests);
                for (&i, f) in idx.iter().zip(out) {
                    self.slots[i].forecasts = f;
                }
            }
        }
        for_each_slot(self.pool.as_ref(), &mut self.slots, |_, s| {
            if s.observe {
                let f = std::mem::take(&mut s.forecasts);
                s.env.observe(has_predictor.then_some(f));
                s.observe = false;
                s.obs_changed = true;
                // observe() added r_pred to the env's record of the step.
                if let (Some(t), Some(last)) = (s.stepped.as_mut(), s.env.last_transition()) {
                    *t = *last;
                }
            }
        });
    }

    /// The Rust half of a step (no Python objects touched; runs without the GIL).
    fn run_step(&mut self, actions: &[[f32; 2]]) {
        let mode = self.mode;
        for_each_slot(self.pool.as_ref(), &mut self.slots, |i, s| {
            s.clear();
            s.step_scenario = s.env.scenario().id;
            match s.state {
                State::Over if mode == Mode::NextStep => {
                    let next = s.schedule.next_scenario();
                    s.reset_to(next);
                    s.state = State::Running;
                }
                State::Running => {
                    s.stepped = Some(s.env.advance(actions[i]));
                    s.observe = true;
                }
                // Refused before the call (see `step`).
                State::Over | State::Fresh => {}
            }
        });
        self.observe();
        for s in &mut self.slots {
            if s.stepped.is_some_and(|t| t.done) {
                s.state = State::Over;
            }
        }
        if mode == Mode::SameStep && self.slots.iter().any(|s| s.state == State::Over) {
            for_each_slot(self.pool.as_ref(), &mut self.slots, |_, s| {
                if s.state == State::Over {
                    s.final_obs = Some(s.env.observation().clone());
                    let next = s.schedule.next_scenario();
                    // Keep the terminal transition: reset_to only touches the env.
                    s.reset_to(next);
                    s.state = State::Running;
                }
            });
            // The terminal transitions are final; observe() must not overwrite them with the
            // reset (whose last_transition is None).
            let kept: Vec<Option<Transition>> = self.slots.iter_mut().map(|s| if s.reset_now { s.stepped.take() } else { None }).collect();
            self.observe();
            for (s, t) in self.slots.iter_mut().zip(kept) {
                if t.is_some() {
                    s.stepped = t;
                }
            }
        }
    }

    fn write_all(&self, py: Python<'_>) -> PyResult<()> {
        self.obs.write(py, self.slots.iter().enumerate().filter(|(_, s)| s.obs_changed).map(|(i, s)| (i, s.env.observation())))?;
        if let Some(bufs) = &self.finals {
            bufs.write(py, self.slots.iter().enumerate().filter_map(|(i, s)| s.final_obs.as_ref().map(|f| (i, f))))?;
        }
        self.out.write(py, &self.slots)
    }
}

#[pymethods]
impl VecCore {
    /// `num_envs` envs of `spec`; `threads` rayon workers (1: run inline); `autoreset_mode` one
    /// of `NextStep`, `SameStep`, `Disabled`; `seeds` one scenario-order seed per env (reseeded
    /// by `reset`).
    #[new]
    #[pyo3(signature = (spec, num_envs, threads, autoreset_mode, seeds))]
    fn new(py: Python<'_>, spec: Bound<'_, EnvSpec>, num_envs: usize, threads: usize, autoreset_mode: &str, seeds: Vec<u64>) -> PyResult<VecCore> {
        guard("VecCore", || {
            let mode = match autoreset_mode {
                "NextStep" => Mode::NextStep,
                "SameStep" => Mode::SameStep,
                "Disabled" => Mode::Disabled,
                _ => return Err(config_error("autoreset_mode", format!("'{autoreset_mode}' is not one of 'NextStep', 'SameStep', 'Disabled'"))),
            };
            if num_envs == 0 {
                return Err(config_error("num_envs", "0, but at least one env is needed"));
            }
            if threads == 0 {
                return Err(config_error("threads", "0, but at least one thread is needed"));
            }
            if seeds.len() != num_envs {
                return Err(config_error("seed", format!("{} seeds for {num_envs} envs", seeds.len())));
            }
            let s = spec.get();
            let mut slots = Vec::with_capacity(num_envs);
            for &seed in &seeds {
                let env = CrowdEnv::new(s.cfg.clone(), s.scenarios.clone(), s.predictor.clone()).map_err(crate::errors::from_env_config)?;
                slots.push(Slot {
                    env,
                    schedule: ScenarioSchedule::new(s.scenarios.len(), seed, 0),
                    state: State::Fresh,
                    forecasts: Vec::new(),
                    observe: false,
                    obs_changed: false,
                    reset_now: false,
                    stepped: None,
                    step_scenario: 0,
                    final_obs: None,
                });
            }
            let predictor = slots[0].env.predictor().cloned();
            let pool = if threads > 1 {
                Some(
                    rayon::ThreadPoolBuilder::new()
                        .num_threads(threads)
                        .thread_name(|i| format!("crowdnav-py-env-{i}"))
                        .build()
                        .map_err(|e| config_error("threads", e))?,
                )
            } else {
                None
            };
            let (m, w, v) = (s.cfg.splits.max_pedestrians, s.width(), s.vehicles());
            Ok(VecCore {
                slots,
                predictor,
                pool,
                mode,
                spec: spec.clone().unbind(),
                obs: ObsBufs::new(py, num_envs, m, w, v),
                finals: (mode == Mode::SameStep).then(|| ObsBufs::new(py, num_envs, m, w, v)),
                out: StepBufs::new(py, num_envs),
                poisoned: false,
            })
        })
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.slots.len()
    }

    #[getter]
    fn spec(&self, py: Python<'_>) -> Py<EnvSpec> {
        self.spec.clone_ref(py)
    }

    /// The arrays every call writes into (the same objects for the life of the core):
    /// `obs` (observation keys), `final_obs` (`SameStep` only), `out` (step results).
    fn buffers<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        d.set_item("obs", self.obs.dict(py)?)?;
        if let Some(f) = &self.finals {
            d.set_item("final_obs", f.dict(py)?)?;
        }
        d.set_item("out", self.out.dict(py)?)?;
        Ok(d)
    }

    /// Resets the envs of `mask` (all when None): env i reseeds its scenario order with
    /// `seeds[i]` when given, then starts the scenario with id `scenarios[i]` when given, else
    /// the next of its order.
    #[pyo3(signature = (seeds, mask = None, scenarios = None))]
    fn reset(&mut self, py: Python<'_>, seeds: Vec<Option<u64>>, mask: Option<Vec<bool>>, scenarios: Option<Vec<Option<usize>>>) -> PyResult<()> {
        let n = self.slots.len();
        self.check_usable()?;
        if seeds.len() != n {
            return Err(config_error("seed", format!("{} seeds for {n} envs", seeds.len())));
        }
        let mask = mask.unwrap_or_else(|| vec![true; n]);
        if mask.len() != n {
            return Err(config_error("options['reset_mask']", format!("{} values for {n} envs", mask.len())));
        }
        let scenarios = scenarios.unwrap_or_else(|| vec![None; n]);
        if scenarios.len() != n {
            return Err(config_error("options['scenario']", format!("{} values for {n} envs", scenarios.len())));
        }
        let spec = self.spec.bind(py).get();
        let mut index = vec![None; n];
        for (i, id) in scenarios.iter().enumerate() {
            if let Some(id) = *id {
                index[i] = Some(spec.index_of(id).ok_or_else(|| {
                    let ids = spec.scenario_ids_text();
                    config_error("options['scenario']", format!("{id} is not a scenario of the {} split (its ids: {ids})", spec.split_name()))
                })?);
            }
        }
        let len = spec.scenarios.len();
        let result = guard("reset", || {
            py.detach(|| {
                for_each_slot(self.pool.as_ref(), &mut self.slots, |i, s| {
                    s.clear();
                    if !mask[i] {
                        return;
                    }
                    if let Some(seed) = seeds[i] {
                        s.schedule = ScenarioSchedule::new(len, seed, 0);
                    }
                    let next = index[i].unwrap_or_else(|| s.schedule.next_scenario());
                    s.reset_to(next);
                    s.step_scenario = s.env.scenario().id;
                    s.state = State::Running;
                });
                self.observe();
            });
            self.write_all(py)
        });
        self.poisoned |= result.is_err();
        result
    }

    /// Steps env i with `actions[i]` (float32, shape `(num_envs, 2)`); with `NextStep`, an env
    /// whose episode ended in the last call is reset instead and its action ignored.
    fn step(&mut self, py: Python<'_>, actions: PyReadonlyArray2<'_, f32>) -> PyResult<()> {
        self.check_usable()?;
        let n = self.slots.len();
        if actions.shape() != [n, 2] {
            return Err(value_error(format!("action: shape {:?}, but {n} env(s) need ({n}, 2)", actions.shape())));
        }
        let a = actions.as_array();
        let mut acts = Vec::with_capacity(n);
        for i in 0..n {
            let (x, y) = (a[[i, 0]], a[[i, 1]]);
            if !(x.is_finite() && y.is_finite()) {
                return Err(value_error(format!("action: env {i} got [{x}, {y}]; actions must be finite")));
            }
            acts.push([x, y]);
        }
        for (i, s) in self.slots.iter().enumerate() {
            match (s.state, self.mode) {
                (State::Fresh, _) => return Err(crate::reset_needed(format!("env {i} has not been reset; call reset() before step()"))),
                (State::Over, Mode::Disabled) => {
                    return Err(crate::reset_needed(format!("env {i}: its episode is over; reset it before stepping it again")));
                }
                _ => {}
            }
        }
        let result = guard("step", || {
            py.detach(|| self.run_step(&acts));
            self.write_all(py)
        });
        self.poisoned |= result.is_err();
        result
    }

    /// The AV state `[px, py, vx, vy, v, theta]` of every env (float32, shape `(num_envs, 6)`).
    fn robot_states<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        let a = PyArray2::zeros(py, [self.slots.len(), 6], false);
        {
            let mut rw = a.readwrite();
            let mut v = rw.as_array_mut();
            for (i, s) in self.slots.iter().enumerate() {
                let r = s.env.robot();
                for (j, x) in [r.px, r.py, r.vx, r.vy, r.v, r.theta].into_iter().enumerate() {
                    v[[i, j]] = x;
                }
            }
        }
        a
    }

    /// `step()` calls since the last reset, per env.
    fn episode_steps(&self) -> Vec<usize> {
        self.slots.iter().map(|s| s.env.steps()).collect()
    }

    /// Distance of each AV to its goal, m.
    fn distances_to_goal(&self) -> Vec<f64> {
        self.slots.iter().map(|s| s.env.distance_to_goal()).collect()
    }
}

impl EnvSpec {
    pub fn scenario_ids_text(&self) -> String {
        let ids: Vec<usize> = self.scenarios.iter().map(|s| s.id).collect();
        if ids.len() <= 12 { format!("{ids:?}") } else { format!("{} ids from {} to {}", ids.len(), ids[0], ids[ids.len() - 1]) }
    }
}
