//! Exact caching of AV-independent predictions.
//!
//! A pedestrian's prediction depends on the AV only through the vehicle grids of the rollout.
//! For each `(scenario, frame)` the cache keeps the trace of the rollout *without* the AV: every
//! stepped row's state, inputs and output at every step. A request is then run by
//! [`Engine::run_reusing`], which reuses a row's recorded steps for as long as its inputs equal
//! the recorded ones (the AV raises none of its vehicle-grid values and no neighbour has left its
//! recorded state) and computes it, from a replay of its recorded steps, from the first step where
//! they differ. The fast path computes a row identically whatever it is batched with, so
//! the result is bit for bit the uncached one. Only for dropout `off` and `seeded` (masks are a
//! function of scenario, frame, pedestrian and step).

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use crowdnav_env::prediction::{PedestrianForecast, PredictionRequest};

use crate::data::STEPS;
use crate::env_predictor::{request_group, request_group_without_av, write_forecasts};
use crate::rollout::{Dropout, Engine, Group, RowStep, StepRecord};

#[derive(Debug, Default, Clone, Copy, PartialEq)]
pub struct CacheStats {
    /// Predicted pedestrians answered from the cache.
    pub hits: u64,
    /// Predicted pedestrians recomputed (the AV changed an input of theirs at some step).
    pub misses: u64,
    /// Requests with both: some pedestrians recomputed, the others answered from the cache.
    pub partial: u64,
    /// AV-free rollouts computed (cache fills).
    pub fills: u64,
}

impl CacheStats {
    pub fn hit_rate(&self) -> f64 {
        self.hits as f64 / (self.hits + self.misses).max(1) as f64
    }
}

/// The AV-free rollout of one `(scenario, frame)`: its trace `[step * rows + row]` (`None` where a
/// row is not stepped), as [`Engine::run_reusing`] takes it.
type Entry = Vec<Option<RowStep>>;

/// The cache. Bounded: when `capacity` entries are reached it is cleared.
#[derive(Debug)]
pub struct ExactCache {
    map: Mutex<HashMap<(usize, usize), Arc<Entry>>>,
    capacity: usize,
    hits: AtomicU64,
    misses: AtomicU64,
    partial: AtomicU64,
    fills: AtomicU64,
}

impl Default for ExactCache {
    fn default() -> Self {
        ExactCache::with_capacity(20_000)
    }
}

impl ExactCache {
    pub fn with_capacity(capacity: usize) -> ExactCache {
        ExactCache {
            map: Mutex::new(HashMap::new()),
            capacity,
            hits: AtomicU64::new(0),
            misses: AtomicU64::new(0),
            partial: AtomicU64::new(0),
            fills: AtomicU64::new(0),
        }
    }

    pub fn stats(&self) -> CacheStats {
        let load = |a: &AtomicU64| a.load(Ordering::Relaxed);
        CacheStats { hits: load(&self.hits), misses: load(&self.misses), partial: load(&self.partial), fills: load(&self.fills) }
    }

    pub fn len(&self) -> usize {
        self.map.lock().unwrap().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn predict(&self, engine: &mut Engine, dropout: Dropout, requests: &[PredictionRequest<'_>], out: &mut [Vec<PedestrianForecast>]) {
        assert!(!matches!(dropout, Dropout::On { .. }), "fresh dropout masks cannot be cached");
        let keys: Vec<(usize, usize)> = requests.iter().map(|r| (r.scenario.id, r.frame)).collect();
        // 1. Fill missing entries, all in one batch.
        let mut entries: Vec<Option<Arc<Entry>>> = {
            let map = self.map.lock().unwrap();
            keys.iter().map(|k| map.get(k).cloned()).collect()
        };
        let missing: Vec<usize> = {
            let mut seen = std::collections::HashSet::new();
            (0..requests.len()).filter(|&r| entries[r].is_none() && seen.insert(keys[r])).collect()
        };
        if !missing.is_empty() {
            let groups: Vec<Group> = missing.iter().map(|&r| request_group_without_av(&requests[r])).collect();
            let mut trace: Vec<StepRecord> = Vec::new();
            engine.predict(&groups, dropout, &mut Vec::new(), Some(&mut trace));
            let mut filled: Vec<Entry> = groups.iter().map(|g| vec![None; STEPS * g.n()]).collect();
            for t in &trace {
                filled[t.group][t.step * groups[t.group].n() + t.row] = Some(t.io);
            }
            let mut map = self.map.lock().unwrap();
            if map.len() + missing.len() > self.capacity {
                map.clear();
            }
            for (&r, e) in missing.iter().zip(filled) {
                map.insert(keys[r], Arc::new(e));
            }
            self.fills.fetch_add(missing.len() as u64, Ordering::Relaxed);
            for r in 0..requests.len() {
                if entries[r].is_none() {
                    entries[r] = map.get(&keys[r]).cloned();
                }
            }
        }
        // 2. Run all requests with the AV, reusing the AV-free traces.
        let groups: Vec<Group> = requests.iter().map(request_group).collect();
        let records: Vec<&[Option<RowStep>]> = entries.iter().map(|e| e.as_deref().expect("filled").as_slice()).collect();
        let mut preds = Vec::new();
        let computed = engine.run_reusing(&groups, &records, dropout, &mut preds);
        for (&c, p) in computed.iter().zip(&preds) {
            self.hits.fetch_add((p.len() - c) as u64, Ordering::Relaxed);
            self.misses.fetch_add(c as u64, Ordering::Relaxed);
            if c > 0 && c < p.len() {
                self.partial.fetch_add(1, Ordering::Relaxed);
            }
        }
        for ((req, p), o) in requests.iter().zip(&preds).zip(out.iter_mut()) {
            write_forecasts(req, p, o);
        }
    }
}
