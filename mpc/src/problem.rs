//! One MPC call as a small dense NLP (spec §4–§6): single shooting over the K = 6 controls, the
//! rollout with its exact Jacobian, the cost, and the scaled constraints g ≤ 0.

use crowdnav_env::HORIZON as K;

use crate::config::{CostWeights, Dynamics, MdCovariance, MdNormaliser, MpcConfig, MpcVariant, Profile};

/// Control variables: v_0…v_{K−1} (m/s), then ω_0…ω_{K−1} (rad/s). Slacks (AEDC) follow.
pub const N_CTRL: usize = 2 * K;

/// The AV's limits and sizes, taken from the env config so plan and plant agree.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    pub dt: f64,
    pub v_min: f64,
    pub v_max: f64,
    /// Heading-rate bound, rad/s (= max heading change per step / dt).
    pub omega_max: f64,
    /// r_ped + r_AV + personal space: the ED constraint radius and the MD sphere radius.
    pub r_safe: f64,
    /// r_ped + r_AV: physical contact.
    pub r_phys: f64,
}

impl Limits {
    pub fn from_env(cfg: &crowdnav_env::EnvConfig, v_min: f64) -> Limits {
        let r_phys = cfg.pedestrian_radius + cfg.robot.radius;
        Limits {
            dt: cfg.time_step,
            v_min,
            v_max: cfg.robot.v_pref,
            omega_max: cfg.robot.max_heading_change / cfg.time_step,
            r_safe: r_phys + cfg.reward.discomfort_dist,
            r_phys,
        }
    }
}

impl Default for Limits {
    fn default() -> Self {
        Limits::from_env(&crowdnav_env::EnvConfig::default(), 0.0)
    }
}

/// One visible pedestrian as the MPC sees it: where it is now and its forecast for k = 1…K.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PedestrianPrediction {
    pub current: [f64; 2],
    pub mean: [[f64; 2]; K],
    /// Per-step covariance, row-major 2×2.
    pub cov: [[f64; 4]; K],
    /// Steps without a forecast carry neither cost nor constraint.
    pub available: [bool; K],
}

/// The inputs of one MPC call.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// AV pose (x, y, θ).
    pub pose: [f64; 3],
    pub goal: [f64; 2],
    /// The goal normaliser D.
    pub goal_scale: f64,
    pub pedestrians: Vec<PedestrianPrediction>,
    /// The previously applied control (v, ω), for the Δu term.
    pub previous_control: [f64; 2],
    /// The previously applied slack (AEDC), for its Δ term.
    pub previous_slack: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ConstraintKind {
    /// (R² − ‖p − μ‖² − s) / R².
    Distance { r2: f64 },
    /// (τ − dᵀΣ⁻¹d) / max(|τ|, 1), Σ⁻¹ stored as (a, b, c) of [[a, b], [b, c]].
    Mahalanobis { inv: [f64; 3], tau: f64, scale: f64 },
}

/// One (pedestrian, stage) constraint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Constraint {
    pub stage: usize,
    pub mu: [f64; 2],
    pub kind: ConstraintKind,
    /// Index of the stage's slack variable (AEDC).
    pub slack: Option<usize>,
}

/// The AV's planned positions and their Jacobians with respect to the controls.
#[derive(Debug, Clone)]
pub struct PlannedPath {
    pub p: [[f64; 2]; K + 1],
    pub theta: [f64; K + 1],
    pub jac: [[[f64; N_CTRL]; 2]; K + 1],
}

/// sin(h)/h and its derivative, by series near 0 (spec §4).
pub fn sinc(h: f64) -> (f64, f64) {
    if h.abs() < 1e-3 {
        let h2 = h * h;
        (1.0 - h2 / 6.0 + h2 * h2 / 120.0, -h / 3.0 + h * h2 / 30.0)
    } else {
        let (s, c) = h.sin_cos();
        (s / h, (h * c - s) / (h * h))
    }
}

/// Rolls the unicycle out over the horizon from `pose` with controls `z[..N_CTRL]`.
pub fn rollout(pose: [f64; 3], z: &[f64], dt: f64, dynamics: Dynamics) -> PlannedPath {
    let mut r = PlannedPath { p: [[0.0; 2]; K + 1], theta: [0.0; K + 1], jac: [[[0.0; N_CTRL]; 2]; K + 1] };
    r.p[0] = [pose[0], pose[1]];
    r.theta[0] = pose[2];
    for j in 0..K {
        let (v, w, th) = (z[j], z[K + j], r.theta[j]);
        // dp: the step; dv, dw: its partials in v_j and ω_j; t: its partial in θ_j (times dt,
        // the partial of θ_j in every earlier ω_i).
        let (dp, dv, dw, t) = match dynamics {
            Dynamics::Euler => {
                let (s, c) = th.sin_cos();
                ([v * dt * c, v * dt * s], [dt * c, dt * s], [0.0, 0.0], [-v * dt * dt * s, v * dt * dt * c])
            }
            Dynamics::ExactArc => {
                let h = 0.5 * w * dt;
                let (sc, dsc) = sinc(h);
                let (s, c) = (th + h).sin_cos();
                let a = v * dt * 0.5 * dt;
                (
                    [v * dt * sc * c, v * dt * sc * s],
                    [dt * sc * c, dt * sc * s],
                    [a * (dsc * c - sc * s), a * (dsc * s + sc * c)],
                    [-v * dt * sc * dt * s, v * dt * sc * dt * c],
                )
            }
        };
        let mut jac = r.jac[j];
        for d in 0..2 {
            jac[d][j] += dv[d];
            jac[d][K + j] += dw[d];
            for i in 0..j {
                jac[d][K + i] += t[d];
            }
        }
        r.jac[j + 1] = jac;
        r.p[j + 1] = [r.p[j][0] + dp[0], r.p[j][1] + dp[1]];
        r.theta[j + 1] = th + w * dt;
    }
    r
}

/// The NLP of one MPC call, in physical units.
#[derive(Debug, Clone)]
pub struct Problem {
    pub pose: [f64; 3],
    pub goal: [f64; 2],
    pub goal_scale: f64,
    pub dt: f64,
    pub dynamics: Dynamics,
    pub weights: CostWeights,
    pub delta_u_weight: f64,
    pub slack_weight: f64,
    pub previous_control: [f64; 2],
    pub previous_slack: f64,
    /// Number of slack variables (K for AEDC, else 0).
    pub n_slack: usize,
    /// (stage, μ) of every 1/d² cost term.
    pub ped_terms: Vec<(usize, [f64; 2])>,
    pub constraints: Vec<Constraint>,
    /// (lo, hi) per variable.
    pub bounds: Vec<(f64, f64)>,
}

/// The MD threshold τ = −2 ln(N·δ/V_s) for covariance (a, b, c), or None when Σ is not
/// positive definite.
pub fn md_threshold(cov: [f64; 4], delta: f64, r_safe: f64, normaliser: MdNormaliser) -> Option<f64> {
    let (a, b, c) = (cov[0], 0.5 * (cov[1] + cov[2]), cov[3]);
    let det = a * c - b * b;
    if !det.is_finite() || det <= 0.0 || a.is_nan() || a <= 0.0 {
        return None;
    }
    let two_pi = 2.0 * std::f64::consts::PI;
    let n = match normaliser {
        MdNormaliser::Det2PiSigma => two_pi * det.sqrt(),
        MdNormaliser::PaperText => std::f64::consts::PI * det.sqrt(),
        MdNormaliser::AkhtyamovCode => (two_pi * det).sqrt(),
    };
    let sphere = 4.0 / 3.0 * std::f64::consts::PI * r_safe.powi(3);
    Some(-2.0 * (n * delta / sphere).ln())
}

/// The covariance the MD constraint reads at forecast stage k ≥ 1.
fn stage_covariance(ped: &PedestrianPrediction, k: usize, which: MdCovariance) -> [f64; 4] {
    match which {
        MdCovariance::PerStep => ped.cov[k - 1],
        MdCovariance::Accumulated => ped.cov[..k].iter().fold([0.0; 4], |s, c| std::array::from_fn(|i| s[i] + c[i])),
    }
}

impl Problem {
    /// Builds the NLP of `variant` for `scene` (spec §5, §6), with the pre-filter if enabled.
    pub fn build(variant: MpcVariant, cfg: &MpcConfig, lim: &Limits, scene: &Scene) -> Problem {
        let soft = variant == MpcVariant::EdSoft;
        let n_slack = if soft { K } else { 0 };
        let slack_max = cfg.ed_soft.slack_max.unwrap_or(lim.r_safe * lim.r_safe - lim.r_phys * lim.r_phys);
        let mut bounds = Vec::with_capacity(N_CTRL + n_slack);
        bounds.extend(std::iter::repeat_n((lim.v_min, lim.v_max), K));
        bounds.extend(std::iter::repeat_n((-lim.omega_max, lim.omega_max), K));
        bounds.extend(std::iter::repeat_n((0.0, slack_max), n_slack));

        // Stage k of the horizon reads forecast slot k−1 (Robust: k = 1…K) or, in the reference
        // indexing (k = 0…K−1), the current position at k = 0.
        let stages: Vec<usize> = match cfg.profile {
            Profile::Robust => (1..=K).collect(),
            Profile::Reference => (0..K).collect(),
        };
        let p_now = [scene.pose[0], scene.pose[1]];
        let reach_speed = lim.v_max.max(lim.v_min.abs());
        let r2 = lim.r_safe * lim.r_safe;
        let mut ped_terms = Vec::with_capacity(scene.pedestrians.len() * K);
        let mut constraints = Vec::new();
        for ped in &scene.pedestrians {
            for (j, &k) in stages.iter().enumerate() {
                let (mu, cov) = if k == 0 {
                    (ped.current, [1.0, 0.0, 0.0, 1.0])
                } else if ped.available[k - 1] {
                    (ped.mean[k - 1], stage_covariance(ped, k, cfg.md_covariance))
                } else {
                    continue;
                };
                ped_terms.push((k, mu));
                let reach = reach_speed * lim.dt * k as f64 + 0.5;
                let dist = ((mu[0] - p_now[0]).powi(2) + (mu[1] - p_now[1]).powi(2)).sqrt();
                let kind = match variant {
                    MpcVariant::EdCost => continue,
                    MpcVariant::EdHard | MpcVariant::EdSoft => {
                        if cfg.prefilter && dist > lim.r_safe + reach {
                            continue;
                        }
                        ConstraintKind::Distance { r2 }
                    }
                    MpcVariant::MdHard => {
                        let Some(tau) = md_threshold(cov, cfg.md_delta, lim.r_safe, cfg.md_normaliser) else {
                            continue;
                        };
                        if tau <= 0.0 {
                            continue;
                        }
                        let (a, b, c) = (cov[0], 0.5 * (cov[1] + cov[2]), cov[3]);
                        let det = a * c - b * b;
                        let lmax = 0.5 * (a + c) + (0.25 * (a - c) * (a - c) + b * b).sqrt();
                        if cfg.prefilter && dist > (tau * lmax).sqrt() + reach {
                            continue;
                        }
                        ConstraintKind::Mahalanobis { inv: [c / det, -b / det, a / det], tau, scale: tau.abs().max(1.0) }
                    }
                };
                constraints.push(Constraint { stage: k, mu, kind, slack: soft.then_some(N_CTRL + j) });
            }
        }
        let w = cfg.weights(variant);
        Problem {
            pose: scene.pose,
            goal: scene.goal,
            goal_scale: scene.goal_scale.max(1e-3),
            dt: lim.dt,
            dynamics: cfg.dynamics,
            weights: w,
            delta_u_weight: cfg.delta_u_weight,
            slack_weight: if soft { cfg.ed_soft.slack_weight } else { 0.0 },
            previous_control: scene.previous_control,
            previous_slack: scene.previous_slack,
            n_slack,
            ped_terms,
            constraints,
            bounds,
        }
    }

    pub fn n(&self) -> usize {
        N_CTRL + self.n_slack
    }

    pub fn m(&self) -> usize {
        self.constraints.len()
    }

    /// The braking guess: stand still, slack at its bound (spec §7.2 step 3).
    pub fn braking_guess(&self) -> Vec<f64> {
        let mut z = vec![0.0f64; self.n()];
        for (zi, &(lo, hi)) in z.iter_mut().zip(&self.bounds) {
            *zi = zi.clamp(lo, hi);
        }
        for j in 0..self.n_slack {
            z[N_CTRL + j] = self.bounds[N_CTRL + j].1;
        }
        z
    }

    /// J(z), and ∇J, g(z) and its row-major m×n Jacobian when the slices are given.
    pub fn evaluate(&self, z: &[f64], grad: Option<&mut [f64]>, cons: Option<(&mut [f64], Option<&mut [f64]>)>) -> f64 {
        let n = self.n();
        let ro = rollout(self.pose, z, self.dt, self.dynamics);
        let mut scratch;
        let grad = match grad {
            Some(g) => g,
            None => {
                scratch = vec![0.0; n];
                &mut scratch[..]
            }
        };
        grad.fill(0.0);
        let w = &self.weights;
        let mut j = 0.0;

        // Control effort and do-mpc's Δu term.
        for k in 0..K {
            let (v, om) = (z[k], z[K + k]);
            j += w.q_v * v * v + w.q_omega * om * om;
            grad[k] += 2.0 * w.q_v * v;
            grad[K + k] += 2.0 * w.q_omega * om;
            let (pv, pw) = if k == 0 { (self.previous_control[0], self.previous_control[1]) } else { (z[k - 1], z[K + k - 1]) };
            let (dv, dw) = (v - pv, om - pw);
            let wd = self.delta_u_weight;
            j += wd * (dv * dv + dw * dw);
            grad[k] += 2.0 * wd * dv;
            grad[K + k] += 2.0 * wd * dw;
            if k > 0 {
                grad[k - 1] -= 2.0 * wd * dv;
                grad[K + k - 1] -= 2.0 * wd * dw;
            }
        }
        // Goal: stage terms k = 0…K−1 plus the terminal term at K.
        let qg = w.q_goal / (self.goal_scale * self.goal_scale);
        for k in 0..=K {
            let e = [ro.p[k][0] - self.goal[0], ro.p[k][1] - self.goal[1]];
            j += qg * (e[0] * e[0] + e[1] * e[1]);
            chain(grad, [2.0 * qg * e[0], 2.0 * qg * e[1]], &ro.jac[k]);
        }
        // Distance cost Q_ED / max(d², 0.01).
        for &(k, mu) in &self.ped_terms {
            let d = [ro.p[k][0] - mu[0], ro.p[k][1] - mu[1]];
            let d2 = d[0] * d[0] + d[1] * d[1];
            if d2 > 0.01 {
                j += w.q_ped / d2;
                let f = -2.0 * w.q_ped / (d2 * d2);
                chain(grad, [f * d[0], f * d[1]], &ro.jac[k]);
            } else {
                j += w.q_ped / 0.01;
            }
        }
        // Slack (AEDC): its weight and its own Δ term.
        for s in 0..self.n_slack {
            let x = z[N_CTRL + s];
            j += self.slack_weight * x * x;
            grad[N_CTRL + s] += 2.0 * self.slack_weight * x;
            let prev = if s == 0 { self.previous_slack } else { z[N_CTRL + s - 1] };
            let d = x - prev;
            j += self.delta_u_weight * d * d;
            grad[N_CTRL + s] += 2.0 * self.delta_u_weight * d;
            if s > 0 {
                grad[N_CTRL + s - 1] -= 2.0 * self.delta_u_weight * d;
            }
        }

        if let Some((g, mut jac)) = cons {
            for (r, c) in self.constraints.iter().enumerate() {
                let p = ro.p[c.stage];
                let d = [p[0] - c.mu[0], p[1] - c.mu[1]];
                let (val, dp, ds) = match c.kind {
                    ConstraintKind::Distance { r2 } => {
                        let s = c.slack.map_or(0.0, |i| z[i]);
                        ((r2 - d[0] * d[0] - d[1] * d[1] - s) / r2, [-2.0 * d[0] / r2, -2.0 * d[1] / r2], -1.0 / r2)
                    }
                    ConstraintKind::Mahalanobis { inv: [a, b, cc], tau, scale } => {
                        let ad = [a * d[0] + b * d[1], b * d[0] + cc * d[1]];
                        let q = d[0] * ad[0] + d[1] * ad[1];
                        ((tau - q) / scale, [-2.0 * ad[0] / scale, -2.0 * ad[1] / scale], 0.0)
                    }
                };
                g[r] = val;
                if let Some(jac) = jac.as_deref_mut() {
                    let row = &mut jac[r * n..(r + 1) * n];
                    row.fill(0.0);
                    chain(row, dp, &ro.jac[c.stage]);
                    if let Some(i) = c.slack {
                        row[i] = ds;
                    }
                }
            }
        }
        j
    }

    /// The largest scaled constraint value at z (−∞ without constraints).
    pub fn max_violation(&self, z: &[f64]) -> f64 {
        let mut g = vec![0.0; self.m()];
        self.evaluate(z, None, Some((&mut g, None)));
        g.into_iter().fold(f64::NEG_INFINITY, f64::max)
    }
}

/// out += dpᵀ · J_p (the chain rule through one planned position).
#[inline]
fn chain(out: &mut [f64], dp: [f64; 2], jac: &[[f64; N_CTRL]; 2]) {
    for i in 0..N_CTRL {
        out[i] += dp[0] * jac[0][i] + dp[1] * jac[1][i];
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The env's arc update (spec `environment.md` §6), in float64.
    fn env_arc(p: [f64; 3], v: f64, r: f64, dt: f64) -> [f64; 3] {
        if r.abs() < 1e-4 {
            [p[0] + v * p[2].cos() * dt, p[1] + v * p[2].sin() * dt, p[2] + r]
        } else {
            let rad = v / (r / dt);
            [p[0] - rad * p[2].sin() + rad * (p[2] + r).sin(), p[1] + rad * p[2].cos() - rad * (p[2] + r).cos(), p[2] + r]
        }
    }

    #[test]
    fn half_angle_rollout_equals_the_env_arc() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for trial in 0..200 {
            let pose = [rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0), rng.random_range(-3.0..3.0)];
            let mut z = vec![0.0; N_CTRL];
            // every other trial in the straight-line branch of the env (|r| < 1e-4)
            let rmax = if trial % 2 == 0 { 0.1 } else { 0.9e-4 };
            for k in 0..K {
                z[k] = rng.random_range(-4.17..4.17);
                z[K + k] = rng.random_range(-rmax..rmax) / 0.5;
            }
            // One step at a time from the env's own pose, so the small-r branch's per-step
            // difference does not accumulate.
            let mut p = pose;
            for k in 0..K {
                let one = rollout(p, &[z[k], 0.0, 0.0, 0.0, 0.0, 0.0, z[K + k], 0.0, 0.0, 0.0, 0.0, 0.0], 0.5, Dynamics::ExactArc);
                p = env_arc(p, z[k], z[K + k] * 0.5, 0.5);
                let err = ((one.p[1][0] - p[0]).powi(2) + (one.p[1][1] - p[1]).powi(2)).sqrt();
                let tol = if (z[K + k] * 0.5).abs() >= 1e-4 { 1e-9 } else { 1e-4 };
                assert!(err < tol, "trial {trial} step {k}: {err}");
                assert!((one.theta[1] - p[2]).abs() < 1e-12);
            }
            // and the multi-step rollout chains those steps exactly (arc branch)
            if (0..K).all(|k| (z[K + k] * 0.5).abs() >= 1e-4) {
                let ro = rollout(pose, &z, 0.5, Dynamics::ExactArc);
                let mut p = pose;
                for k in 0..K {
                    p = env_arc(p, z[k], z[K + k] * 0.5, 0.5);
                }
                assert!((ro.p[K][0] - p[0]).abs() < 1e-9 && (ro.p[K][1] - p[1]).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn rollout_matches_the_env_f32_plant() {
        use crowdnav_env::sim::{RobotState, unicycle_f64};
        let mut s = RobotState { px: 1.0, py: -2.0, vx: 0.0, vy: 0.0, v: 0.0, theta: 0.3 };
        let z: Vec<f64> = (0..K).map(|k| 1.0 + 0.4 * k as f64).chain((0..K).map(|k| 0.2 - 0.07 * k as f64)).collect();
        let ro = rollout([1.0, -2.0, 0.3], &z, 0.5, Dynamics::ExactArc);
        for k in 0..K {
            s = unicycle_f64(&s, z[k] as f32, (z[K + k] * 0.5) as f32, 0.5, 1e-4);
            assert!((s.px as f64 - ro.p[k + 1][0]).abs() < 1e-5 && (s.py as f64 - ro.p[k + 1][1]).abs() < 1e-5);
        }
    }

    fn scene(peds: Vec<PedestrianPrediction>) -> Scene {
        Scene { pose: [0.0, 0.0, 0.0], goal: [10.0, 0.0], goal_scale: 10.0, pedestrians: peds, previous_control: [0.0, 0.0], previous_slack: 0.0 }
    }

    fn fixed(x: f64, y: f64, sigma: f64) -> PedestrianPrediction {
        let s2 = sigma * sigma;
        PedestrianPrediction { current: [x, y], mean: [[x, y]; K], cov: [[s2, 0.0, 0.0, s2]; K], available: [true; K] }
    }

    #[test]
    fn cost_value_by_hand() {
        // AV at the origin heading +x, goal (10, 0), one pedestrian fixed at (5, 3), z = (2, 0).
        let cfg = MpcConfig::default();
        let p = Problem::build(MpcVariant::EdCost, &cfg, &Limits::default(), &scene(vec![fixed(5.0, 3.0, 0.5)]));
        let mut z = vec![2.0; K];
        z.extend([0.0; K]);
        // positions x_k = k (1 m per step), on the x axis
        let effort = 6.0 * 4.0;
        let du = 0.01 * 4.0; // only the first step changes v, from the previous 0
        let goal: f64 = (0..=K).map(|k| 1000.0 * ((10.0 - k as f64) / 10.0).powi(2)).sum();
        let ped: f64 = (1..=K).map(|k| 500.0 / ((5.0 - k as f64).powi(2) + 9.0)).sum();
        let j = p.evaluate(&z, None, None);
        assert!((j - (effort + du + goal + ped)).abs() < 1e-9, "{j} vs {}", effort + du + goal + ped);
        // The k = 0 goal term is the same for every z.
        let mut z2 = z.clone();
        z2[0] = 0.0;
        let ro = rollout(p.pose, &z2, 0.5, Dynamics::ExactArc);
        assert_eq!(ro.p[0], [0.0, 0.0]);
    }

    fn check_gradients(p: &Problem, z: &[f64]) {
        let n = p.n();
        let m = p.m();
        let mut grad = vec![0.0; n];
        let mut g = vec![0.0; m];
        let mut jac = vec![0.0; m * n];
        let j = p.evaluate(z, Some(&mut grad), Some((&mut g, Some(&mut jac))));
        let h = 1e-6;
        // Central differences of J carry a roundoff of about eps·|J|/h on top of the 1e-5.
        let noise = 1e-9 * j.abs();
        for i in 0..n {
            let (mut zp, mut zm) = (z.to_vec(), z.to_vec());
            zp[i] += h;
            zm[i] -= h;
            let (mut gp, mut gm) = (vec![0.0; m], vec![0.0; m]);
            let fd = (p.evaluate(&zp, None, Some((&mut gp, None))) - p.evaluate(&zm, None, Some((&mut gm, None)))) / (2.0 * h);
            let rel = |a: f64, b: f64| (a - b).abs() / (1.0f64).max(a.abs()).max(b.abs());
            assert!((fd - grad[i]).abs() < 1e-5 * fd.abs().max(grad[i].abs()).max(1.0) + noise, "dJ/dz{i}: fd {fd} vs {}", grad[i]);
            for r in 0..m {
                let fd = (gp[r] - gm[r]) / (2.0 * h);
                assert!(rel(fd, jac[r * n + i]) < 1e-5, "dg{r}/dz{i}: fd {fd} vs {}", jac[r * n + i]);
            }
        }
    }

    #[test]
    fn gradients_match_central_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let peds: Vec<PedestrianPrediction> = (0..4)
            .map(|i| {
                let mut p = fixed(2.0 + 2.0 * i as f64, -2.0 + 1.3 * i as f64, 0.4);
                for k in 0..K {
                    p.mean[k][1] += 0.3 * k as f64;
                    p.cov[k] = [0.3 + 0.05 * k as f64, 0.08, 0.08, 0.2 + 0.1 * k as f64];
                }
                p
            })
            .collect();
        for dyn_ in [Dynamics::ExactArc, Dynamics::Euler] {
            for variant in MpcVariant::ALL {
                let cfg = MpcConfig { dynamics: dyn_, prefilter: false, ..MpcConfig::default() };
                let mut sc = scene(peds.clone());
                sc.previous_control = [1.0, 0.05];
                sc.previous_slack = 0.4;
                let p = Problem::build(variant, &cfg, &Limits::default(), &sc);
                for omega_scale in [1.0, 1e-5] {
                    let z: Vec<f64> = (0..p.n())
                        .map(|i| match i {
                            i if i < K => rng.random_range(0.5..4.0),
                            i if i < N_CTRL => omega_scale * rng.random_range(-0.2..0.2),
                            _ => rng.random_range(0.0..3.0),
                        })
                        .collect();
                    check_gradients(&p, &z);
                }
            }
        }
    }

    #[test]
    fn md_threshold_table() {
        // spec §6: σ → τ and the isotropic clearance σ·sqrt(τ)
        let table = [(0.05, 20.78, 0.23), (0.1, 18.00, 0.42), (0.2, 15.23, 0.78), (0.3, 13.61, 1.11), (0.5, 11.56, 1.70), (1.0, 8.79, 2.97), (2.0, 6.02, 4.91)];
        for (sigma, tau, clearance) in table {
            let t = md_threshold([sigma * sigma, 0.0, 0.0, sigma * sigma], 0.1, 2.3, MdNormaliser::Det2PiSigma).unwrap();
            assert!((t - tau).abs() < 6e-3, "σ {sigma}: τ {t}");
            assert!((sigma * t.sqrt() - clearance).abs() < 6e-3, "σ {sigma}: clearance {}", sigma * t.sqrt());
        }
        // correlated Σ (ρ = 0.5): det = σ⁴(1 − ρ²)
        let s2 = 0.25;
        let t = md_threshold([s2, 0.5 * s2, 0.5 * s2, s2], 0.1, 2.3, MdNormaliser::Det2PiSigma).unwrap();
        let expect = -2.0 * (2.0 * std::f64::consts::PI * (s2 * s2 * 0.75f64).sqrt() * 0.1 / (4.0 / 3.0 * std::f64::consts::PI * 2.3f64.powi(3))).ln();
        assert!((t - expect).abs() < 1e-12);
        let base = md_threshold([s2, 0.0, 0.0, s2], 0.1, 2.3, MdNormaliser::Det2PiSigma).unwrap();
        let paper = md_threshold([s2, 0.0, 0.0, s2], 0.1, 2.3, MdNormaliser::PaperText).unwrap();
        let akh = md_threshold([s2, 0.0, 0.0, s2], 0.1, 2.3, MdNormaliser::AkhtyamovCode).unwrap();
        assert!((paper - base - 2.0 * 2f64.ln()).abs() < 1e-12);
        assert!((akh - base - (2.0 * std::f64::consts::PI).ln()).abs() < 1e-12);
        // τ ≤ 0 (σ > 9 m) leaves no constraint; a singular Σ none either.
        let cfg = MpcConfig { prefilter: false, ..MpcConfig::default() };
        let p = Problem::build(MpcVariant::MdHard, &cfg, &Limits::default(), &scene(vec![fixed(3.0, 0.0, 10.0)]));
        assert_eq!(p.m(), 0);
        let p = Problem::build(MpcVariant::MdHard, &cfg, &Limits::default(), &scene(vec![fixed(3.0, 0.0, 0.0)]));
        assert_eq!(p.m(), 0);
        let p = Problem::build(MpcVariant::MdHard, &cfg, &Limits::default(), &scene(vec![fixed(3.0, 0.0, 1.0)]));
        assert_eq!(p.m(), K);
    }

    #[test]
    fn accumulated_covariance_reads_the_sum_of_the_steps_so_far() {
        let lim = Limits::default();
        let tau_of = |md_covariance| {
            let cfg = MpcConfig { md_covariance, prefilter: false, ..MpcConfig::default() };
            let p = Problem::build(MpcVariant::MdHard, &cfg, &lim, &scene(vec![fixed(3.0, 0.0, 0.2)]));
            p.constraints.iter().map(|c| (c.stage, c.kind)).collect::<Vec<_>>()
        };
        let (per_step, accumulated) = (tau_of(MdCovariance::PerStep), tau_of(MdCovariance::Accumulated));
        assert_eq!((per_step.len(), accumulated.len()), (K, K));
        for ((k, a), (k2, b)) in per_step.into_iter().zip(accumulated) {
            assert_eq!(k, k2);
            let s2 = 0.04 * k as f64;
            let want = md_threshold([s2, 0.0, 0.0, s2], 0.1, lim.r_safe, MdNormaliser::Det2PiSigma).unwrap();
            match (a, b) {
                (ConstraintKind::Mahalanobis { tau: t1, .. }, ConstraintKind::Mahalanobis { tau: t2, inv, .. }) => {
                    assert!((t1 - md_threshold([0.04, 0.0, 0.0, 0.04], 0.1, lim.r_safe, MdNormaliser::Det2PiSigma).unwrap()).abs() < 1e-12);
                    assert!((t2 - want).abs() < 1e-12 && (inv[0] - 1.0 / s2).abs() < 1e-9, "stage {k}: τ {t2} vs {want}");
                }
                other => panic!("{other:?}"),
            }
        }
    }

    #[test]
    fn reference_profile_constrains_stage_zero_with_the_current_position() {
        let cfg = MpcConfig { profile: Profile::Reference, prefilter: false, ..MpcConfig::default() };
        let mut ped = fixed(2.0, 0.0, 0.3);
        ped.mean = [[50.0, 50.0]; K];
        let p = Problem::build(MpcVariant::EdHard, &cfg, &Limits::default(), &scene(vec![ped]));
        let stages: Vec<usize> = p.constraints.iter().map(|c| c.stage).collect();
        assert_eq!(stages, (0..K).collect::<Vec<_>>());
        assert_eq!(p.constraints[0].mu, [2.0, 0.0]);
        assert!(p.max_violation(&[0.0; N_CTRL]) > 0.2);
    }
}
