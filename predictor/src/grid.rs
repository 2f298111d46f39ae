//! The polar collision grid (spec `predictor.md` §2): time to conflict, approach-angle sector,
//! max-pooled `T_max − t` per sector.
//!
//! The arithmetic is float64 from the float32 inputs (this matches the golden observed-frame
//! features to a few 1e-6, closer than emulating float32 intermediate products); the feature is
//! stored as float32.

/// Number of approach-angle sectors.
pub const SECTORS: usize = 8;

/// What to do with a pair that is already closer than `D_min` (spec §2.1, §10.3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Inside {
    /// Training/test code: no conflict, the pair is ignored.
    Skip,
    /// RL env code: `t = 0`, the pair gets the maximum value `T_max`.
    Max,
}

/// One grid's thresholds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridParams {
    pub d_min: f32,
    pub t_max: f32,
}

/// Pedestrian neighbours: `D_min = 0.7 m`, `T_max = 9 s` (config `TTC = [9]`).
pub const PED: GridParams = GridParams { d_min: 0.7, t_max: 9.0 };
/// Vehicle neighbours: `D_min = 1.0 m`, `T_max = 8 s` (config `TTC_veh = [8]`).
pub const VEH: GridParams = GridParams { d_min: 1.0, t_max: 8.0 };

/// Time to conflict of an ego at `p` with velocity `v` and a neighbour at `q` with velocity `u`
/// (spec §2.1), or `None` when there is no conflict. Not yet limited to `T_max`.
#[inline]
pub fn time_to_conflict(p: [f32; 2], v: [f32; 2], q: [f32; 2], u: [f32; 2], d_min: f32, inside: Inside) -> Option<f64> {
    let f = |x: f32| x as f64;
    let r = [f(q[0]) - f(p[0]), f(q[1]) - f(p[1])];
    let w = [f(u[0]) - f(v[0]), f(u[1]) - f(v[1])];
    let b = r[0] * w[0] + r[1] * w[1];
    let rr = r[0] * r[0] + r[1] * r[1];
    let ww = w[0] * w[0] + w[1] * w[1];
    let d = d_min as f64;
    let disc = b * b - ww * (rr - d * d);
    if ww == 0.0 || disc < 0.0 {
        return None;
    }
    if rr.sqrt() < d {
        return match inside {
            Inside::Skip => None,
            Inside::Max => Some(0.0),
        };
    }
    let sq = disc.sqrt();
    let t1 = (-b - sq) / ww;
    let t2 = (-b + sq) / ww;
    if t2 > 0.0 { Some(t1) } else { None }
}

/// Approach-angle sector of a neighbour with velocity `u` relative to an ego with velocity `v`
/// (spec §2.2): `atan2(v × u, v · u)` in degrees, in [0, 360), cut into 45° sectors.
#[inline]
pub fn sector(v: [f32; 2], u: [f32; 2]) -> usize {
    let (v, u) = ([v[0] as f64, v[1] as f64], [u[0] as f64, u[1] as f64]);
    let dot = v[0] * u[0] + v[1] * u[1];
    let det = v[0] * u[1] - u[0] * v[1];
    let mut angle = det.atan2(dot) * (180.0 / std::f64::consts::PI);
    if angle < 0.0 {
        angle += 360.0;
    }
    let cell = (angle / (360.0 / SECTORS as f64)) as usize;
    cell.min(SECTORS - 1)
}

/// The contribution `T_max − t` of one neighbour, with its sector, or `None` when it does not count.
#[inline]
pub fn contribution(p: [f32; 2], v: [f32; 2], q: [f32; 2], u: [f32; 2], g: GridParams, inside: Inside) -> Option<(usize, f32)> {
    let t = time_to_conflict(p, v, q, u, g.d_min, inside)?;
    if !(0.0..=g.t_max as f64).contains(&t) {
        return None;
    }
    Some((sector(v, u), (g.t_max as f64 - t) as f32))
}

/// Max-pools one neighbour into `grid`.
#[inline]
pub fn pool(grid: &mut [f32; SECTORS], p: [f32; 2], v: [f32; 2], q: [f32; 2], u: [f32; 2], g: GridParams, inside: Inside) {
    if let Some((s, val)) = contribution(p, v, q, u, g, inside)
        && val > grid[s]
    {
        grid[s] = val;
    }
}

/// The grid of ego `(p, v)` over `others` (`[x, y, vx, vy]`), skipping index `skip` (the ego
/// itself in its own pedestrian grid).
pub fn grid(p: [f32; 2], v: [f32; 2], others: &[[f32; 4]], skip: Option<usize>, g: GridParams, inside: Inside) -> [f32; SECTORS] {
    let mut out = [0.0f32; SECTORS];
    for (j, o) in others.iter().enumerate() {
        if Some(j) == skip {
            continue;
        }
        pool(&mut out, p, v, [o[0], o[1]], [o[2], o[3]], g, inside);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn head_on_pair_conflicts_at_the_closing_time() {
        // 10 m apart, closing at 2 m/s, D_min 1 m: contact after (10 − 1)/2 = 4.5 s.
        let t = time_to_conflict([0.0, 0.0], [1.0, 0.0], [10.0, 0.0], [-1.0, 0.0], 1.0, Inside::Skip).unwrap();
        assert!((t - 4.5).abs() < 1e-9, "{t}");
        // The neighbour comes head-on: approach angle 180° → sector 4; value 8 − 4.5.
        let g = grid([0.0, 0.0], [1.0, 0.0], &[[10.0, 0.0, -1.0, 0.0]], None, VEH, Inside::Skip);
        assert_eq!(g, [0.0, 0.0, 0.0, 0.0, 3.5, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn sector_is_the_relative_heading_not_the_bearing() {
        // Neighbour straight ahead but moving left (+y) relative to an ego moving +x: 90° → sector 2.
        assert_eq!(sector([1.0, 0.0], [0.0, 1.0]), 2);
        // Moving right: −90° → 270° → sector 6.
        assert_eq!(sector([1.0, 0.0], [0.0, -1.0]), 6);
        // Zero velocities: atan2(0, 0) = 0 → sector 0.
        assert_eq!(sector([0.0, 0.0], [1.0, 1.0]), 0);
        // Just below 45°: sector 0; just above: sector 1.
        assert_eq!(sector([1.0, 0.0], [1.0, 0.999]), 0);
        assert_eq!(sector([1.0, 0.0], [1.0, 1.001]), 1);
        // atan2(−0.0, −1) = −180° → 180° → sector 4 (not 360 → 8).
        assert_eq!(sector([1.0, 0.0], [-1.0, -0.0]), 4);
    }

    #[test]
    fn inside_d_min_is_skipped_in_training_and_maximal_in_the_rl_env() {
        // 0.5 m apart (< 0.7), moving apart slowly: a real root pair exists, the pair is inside.
        let p = [0.0, 0.0];
        let v = [1.0, 0.0];
        let q = [0.5, 0.0];
        let u = [1.2, 0.0];
        assert_eq!(time_to_conflict(p, v, q, u, 0.7, Inside::Skip), None);
        assert_eq!(time_to_conflict(p, v, q, u, 0.7, Inside::Max), Some(0.0));
        let others = [[0.5, 0.0, 1.2, 0.0]];
        assert_eq!(grid(p, v, &others, None, PED, Inside::Skip), [0.0; 8]);
        // Same heading → sector 0 with the maximum T_max = 9.
        assert_eq!(grid(p, v, &others, None, PED, Inside::Max), [9.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn no_conflict_cases() {
        // Equal velocities: ww = 0.
        assert_eq!(time_to_conflict([0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [1.0, 0.0], 0.7, Inside::Max), None);
        // Passing 2 m to the side: disc < 0.
        assert_eq!(time_to_conflict([0.0, 0.0], [1.0, 0.0], [10.0, 2.0], [-1.0, 0.0], 1.0, Inside::Max), None);
        // Moving apart: both roots negative.
        assert_eq!(time_to_conflict([0.0, 0.0], [-1.0, 0.0], [5.0, 0.0], [1.0, 0.0], 1.0, Inside::Max), None);
        // Beyond the horizon: conflict at 49.5 s > T_max.
        let g = grid([0.0, 0.0], [0.1, 0.0], &[[10.0, 0.0, -0.1, 0.0]], None, PED, Inside::Skip);
        assert_eq!(g, [0.0; 8]);
    }

    #[test]
    fn pooling_takes_the_most_urgent_neighbour_per_sector_and_skips_the_ego() {
        let p = [0.0, 0.0];
        let v = [1.0, 0.0];
        let others = [
            [0.0, 0.0, 1.0, 0.0],   // the ego itself (skipped)
            [10.0, 0.0, -1.0, 0.0], // head-on, t = (10 − 0.7)/2 = 4.65 → 4.35
            [6.0, 0.0, -1.0, 0.0],  // head-on, t = (6 − 0.7)/2 = 2.65 → 6.35 (wins sector 4)
            [4.0, -4.0, 0.0, 1.0],  // crossing from the right, meets the ego at (4, 0): sector 2
        ];
        let g = grid(p, v, &others, Some(0), PED, Inside::Skip);
        assert!((g[4] - 6.35).abs() < 1e-5, "{g:?}");
        assert!(g[2] > 0.0, "{g:?}");
        assert_eq!(g.iter().filter(|&&x| x != 0.0).count(), 2, "{g:?}");
    }
}
