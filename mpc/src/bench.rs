//! Per-step MPC decision time over an env's scenario list (`crowdnav bench mpc`).

use crowdnav_env::{CrowdEnv, EpisodeRecord, Outcome, Planner, run_episode};
use serde::Serialize;

use crate::planner::{EpisodeSolves, MpcPlanner};

/// Decision-time statistics (the MPC's `act`, env step excluded) and the episodes' outcomes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BenchReport {
    pub planner: String,
    pub predictor: String,
    pub episodes: usize,
    /// Timed MPC calls.
    pub count: usize,
    pub mean_ms: f64,
    pub std_ms: f64,
    pub median_ms: f64,
    pub p95_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    pub infeasible_steps: usize,
    pub restarts: usize,
    /// Mean visible pedestrians and mean kept constraints per call.
    pub mean_visible_pedestrians: f64,
    pub mean_constraints: f64,
    pub successes: usize,
    pub collisions: usize,
    pub timeouts: usize,
}

/// Nearest-rank percentile (`q` in 0–100) of sorted values; NaN when there are none.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((q / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// Summarises per-episode MPC statistics (and, if given, the episode records' outcomes).
pub fn report(planner: &str, predictor: &str, episodes: &[EpisodeSolves], records: &[EpisodeRecord]) -> BenchReport {
    let steps: Vec<_> = episodes.iter().flat_map(|e| e.steps.iter()).collect();
    let mut ms: Vec<f64> = steps.iter().map(|s| 1e3 * s.solve_time_s).collect();
    ms.sort_by(f64::total_cmp);
    let n = ms.len();
    let mean = ms.iter().sum::<f64>() / n.max(1) as f64;
    let var = ms.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n.max(1) as f64;
    let count = |o: Outcome| records.iter().filter(|r| r.outcome == o).count();
    BenchReport {
        planner: planner.to_string(),
        predictor: predictor.to_string(),
        episodes: episodes.len(),
        count: n,
        mean_ms: if n == 0 { f64::NAN } else { mean },
        std_ms: if n == 0 { f64::NAN } else { var.sqrt() },
        median_ms: percentile(&ms, 50.0),
        p95_ms: percentile(&ms, 95.0),
        p99_ms: percentile(&ms, 99.0),
        max_ms: ms.last().copied().unwrap_or(f64::NAN),
        infeasible_steps: episodes.iter().map(|e| e.infeasible_steps).sum(),
        restarts: episodes.iter().map(|e| e.restarts).sum(),
        mean_visible_pedestrians: steps.iter().map(|s| s.visible_pedestrians as f64).sum::<f64>() / n.max(1) as f64,
        mean_constraints: steps.iter().map(|s| s.constraints as f64).sum::<f64>() / n.max(1) as f64,
        successes: count(Outcome::Success),
        collisions: count(Outcome::Collision) + count(Outcome::VehicleCollision),
        timeouts: count(Outcome::Timeout),
    }
}

/// Runs `planner` closed loop over the env's scenarios (the first `max_episodes`, or all) and
/// times every decision. Returns the report and the episode records (for the usual summary).
pub fn bench(env: &mut CrowdEnv, planner: &mut MpcPlanner, max_episodes: Option<usize>) -> (BenchReport, Vec<EpisodeRecord>) {
    let handle = planner.handle();
    handle.clear();
    let n = env.scenarios().len().min(max_episodes.unwrap_or(usize::MAX));
    let records: Vec<EpisodeRecord> = (0..n).map(|i| run_episode(env, planner, i, |_| {})).collect();
    let predictor = env.predictor().map_or("none".to_string(), |p| p.name().to_string());
    (report(&planner.name(), &predictor, &handle.episodes(), &records), records)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&v, 50.0), 50.0);
        assert_eq!(percentile(&v, 99.0), 99.0);
        assert_eq!(percentile(&v, 100.0), 100.0);
        assert_eq!(percentile(&[3.0], 99.0), 3.0);
        assert!(percentile(&[], 50.0).is_nan());
    }
}
