//! Exact caching of AV-independent predictions.
//!
//! A pedestrian's prediction depends on the AV only through the vehicle grid. For each
//! `(scenario, frame)` the cache keeps the rollout *without* the AV: its predictions and, for
//! every step and stepped pedestrian, the state the grids used and the AV-free vehicle grid. A
//! request is answered from the cache when the AV changes no vehicle-grid input anywhere in the
//! rollout: then every input of every step is identical (by induction over the steps: same
//! states → same pedestrian grids and displacements; the max-pooled vehicle grid is unchanged
//! when the AV's `T_max − t` does not exceed the AV-free value of its sector), and the fast path
//! computes a row identically whatever it is batched with, so the cached result is bit-for-bit
//! the uncached one. Otherwise the request is recomputed with the AV. Only for dropout `off` and
//! `seeded` (masks are a function of scenario, frame, pedestrian and step).

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use crowdnav_env::prediction::{PedestrianForecast, PredictionRequest};

use crate::data::{OBS, STEPS};
use crate::env_predictor::{history_columns, request_group, request_group_without_av, write_forecasts};
use crate::grid::{self, Inside, SECTORS};
use crate::rollout::{Dropout, Engine, Group, PedPrediction, StepRecord};

#[derive(Debug, Default, Clone, Copy, PartialEq)]
pub struct CacheStats {
    /// Requests answered from the cache.
    pub hits: u64,
    /// Requests recomputed (the AV changed an input).
    pub misses: u64,
    /// AV-free rollouts computed (cache fills).
    pub fills: u64,
}

impl CacheStats {
    pub fn hit_rate(&self) -> f64 {
        self.hits as f64 / (self.hits + self.misses).max(1) as f64
    }
}

/// The AV-free rollout of one `(scenario, frame)`.
#[derive(Debug)]
struct Entry {
    /// Per step: `(row, state used by the grids, AV-free vehicle grid)` of the stepped rows.
    steps: Vec<Vec<(u16, [f32; 4], [f32; SECTORS])>>,
    preds: Vec<PedPrediction>,
}

/// The cache. Bounded: when `capacity` entries are reached it is cleared.
#[derive(Debug)]
pub struct ExactCache {
    map: Mutex<HashMap<(usize, usize), Arc<Entry>>>,
    capacity: usize,
    hits: AtomicU64,
    misses: AtomicU64,
    fills: AtomicU64,
}

impl Default for ExactCache {
    fn default() -> Self {
        ExactCache::with_capacity(20_000)
    }
}

impl ExactCache {
    pub fn with_capacity(capacity: usize) -> ExactCache {
        ExactCache { map: Mutex::new(HashMap::new()), capacity, hits: AtomicU64::new(0), misses: AtomicU64::new(0), fills: AtomicU64::new(0) }
    }

    pub fn stats(&self) -> CacheStats {
        CacheStats { hits: self.hits.load(Ordering::Relaxed), misses: self.misses.load(Ordering::Relaxed), fills: self.fills.load(Ordering::Relaxed) }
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
            let mut preds = Vec::new();
            let mut trace: Vec<StepRecord> = Vec::new();
            engine.run(&groups, dropout, &mut preds, Some(&mut trace));
            let mut steps: Vec<Vec<Vec<(u16, [f32; 4], [f32; SECTORS])>>> = vec![vec![Vec::new(); STEPS]; groups.len()];
            for t in &trace {
                steps[t.group][t.step].push((t.row as u16, t.cur, t.g_veh));
            }
            let mut map = self.map.lock().unwrap();
            if map.len() + missing.len() > self.capacity {
                map.clear();
            }
            for ((r, st), p) in missing.iter().zip(steps).zip(preds) {
                let e = Arc::new(Entry { steps: st, preds: p });
                map.insert(keys[*r], e);
            }
            self.fills.fetch_add(missing.len() as u64, Ordering::Relaxed);
            for r in 0..requests.len() {
                if entries[r].is_none() {
                    entries[r] = map.get(&keys[r]).cloned();
                }
            }
        }
        // 2. Serve the requests the AV does not touch; recompute the others in one batch.
        let mut dirty = Vec::new();
        for (r, req) in requests.iter().enumerate() {
            let e = entries[r].as_ref().expect("filled");
            if av_changes_inputs(req, e) {
                dirty.push(r);
            } else {
                let cols = history_columns(req);
                out[r].clear();
                for &ped in req.pedestrians {
                    let row = cols.binary_search(&ped).expect("present pedestrian");
                    let p = e.preds.iter().find(|p| p.row == row).expect("predicted");
                    out[r].push(crate::env_predictor::forecast(ped, p));
                }
            }
        }
        self.hits.fetch_add((requests.len() - dirty.len()) as u64, Ordering::Relaxed);
        self.misses.fetch_add(dirty.len() as u64, Ordering::Relaxed);
        if !dirty.is_empty() {
            let groups: Vec<Group> = dirty.iter().map(|&r| request_group(&requests[r])).collect();
            let mut preds = Vec::new();
            engine.run(&groups, dropout, &mut preds, None);
            for ((&r, g), p) in dirty.iter().zip(&groups).zip(&preds) {
                write_forecasts(&requests[r], g, p, &mut out[r]);
            }
        }
    }
}

/// Whether the AV raises any stepped row's vehicle-grid value at any step of the AV-free rollout.
fn av_changes_inputs(req: &PredictionRequest<'_>, e: &Entry) -> bool {
    for (s, rows) in e.steps.iter().enumerate() {
        let a = if s < OBS { req.robot_history[s] } else { req.robot_plan[s - OBS] };
        let (q, u) = ([a[0], a[1]], [a[2], a[3]]);
        for (_, cur, g) in rows {
            if let Some((sec, val)) = grid::contribution([cur[0], cur[1]], [cur[2], cur[3]], q, u, grid::VEH, Inside::Max) {
                if val > g[sec] {
                    return true;
                }
            }
        }
    }
    false
}
