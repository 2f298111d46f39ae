//! SLSQP on a [`Problem`] (spec §7.1): variables scaled to O(1), one shared evaluation cache
//! keyed on z so the m scalar constraint callbacks cost one rollout, and acceptance judged by
//! feasibility rather than by the solver's status.

use std::cell::{Cell, RefCell};

use crate::config::SolverConfig;
use crate::problem::Problem;

/// What one solve returned.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    /// The returned point, physical units.
    pub z: Vec<f64>,
    pub cost: f64,
    /// Largest scaled constraint value at z (−∞ without constraints).
    pub max_violation: f64,
    pub feasible: bool,
    /// Objective evaluations the solver used.
    pub evaluations: usize,
    /// The solver's own status, for logs only.
    pub status: String,
}

/// Everything at one point, in the solver's scaled variables.
struct Cache {
    u: Vec<f64>,
    f: f64,
    grad: Vec<f64>,
    g: Vec<f64>,
    jac: Vec<f64>,
}

struct Scaled<'a> {
    problem: &'a Problem,
    /// z = scale ⊙ u.
    scale: Vec<f64>,
    /// The objective is divided by this, so the first BFGS steps (identity Hessian) are sensible.
    cost_scale: f64,
    cache: RefCell<Cache>,
    evaluations: Cell<usize>,
    z: RefCell<Vec<f64>>,
}

impl Scaled<'_> {
    fn ensure(&self, u: &[f64]) {
        let mut c = self.cache.borrow_mut();
        if c.u.as_slice() == u && !c.u.is_empty() {
            return;
        }
        let n = u.len();
        let mut z = self.z.borrow_mut();
        for i in 0..n {
            z[i] = u[i] * self.scale[i];
        }
        let Cache { grad, g, jac, .. } = &mut *c;
        let f = self.problem.evaluate(&z, Some(grad), Some((g, Some(jac))));
        c.f = f / self.cost_scale;
        for i in 0..n {
            c.grad[i] *= self.scale[i] / self.cost_scale;
        }
        let m = c.g.len();
        for r in 0..m {
            for i in 0..n {
                c.jac[r * n + i] *= self.scale[i];
            }
        }
        c.u.clear();
        c.u.extend_from_slice(u);
    }
}

/// Minimises `problem` from `guess` (physical units; clamped into the bounds).
pub fn solve(problem: &Problem, guess: &[f64], settings: &SolverConfig) -> Solution {
    let n = problem.n();
    let m = problem.m();
    let scale: Vec<f64> = problem.bounds.iter().map(|&(lo, hi)| lo.abs().max(hi.abs()).max(1e-9)).collect();
    let bounds: Vec<(f64, f64)> = problem.bounds.iter().zip(&scale).map(|(&(lo, hi), s)| (lo / s, hi / s)).collect();
    let u0: Vec<f64> = guess.iter().zip(&problem.bounds).zip(&scale).map(|((&z, &(lo, hi)), s)| z.clamp(lo, hi) / s).collect();
    let s = Scaled {
        problem,
        scale,
        cost_scale: problem.weights.q_goal.max(1.0),
        cache: RefCell::new(Cache { u: Vec::new(), f: 0.0, grad: vec![0.0; n], g: vec![0.0; m], jac: vec![0.0; m * n] }),
        evaluations: Cell::new(0),
        z: RefCell::new(vec![0.0; n]),
    };
    let objective = |u: &[f64], grad: Option<&mut [f64]>, _: &mut ()| -> f64 {
        s.evaluations.set(s.evaluations.get() + 1);
        s.ensure(u);
        let c = s.cache.borrow();
        if let Some(g) = grad {
            g.copy_from_slice(&c.grad);
        }
        c.f
    };
    let make = |r: usize| {
        let s = &s;
        move |u: &[f64], grad: Option<&mut [f64]>, _: &mut ()| -> f64 {
            s.ensure(u);
            let c = s.cache.borrow();
            if let Some(g) = grad {
                g.copy_from_slice(&c.jac[r * n..(r + 1) * n]);
            }
            c.g[r]
        }
    };
    let cons: Vec<_> = (0..m).map(make).collect();
    let tols = slsqp::StopTols { ftol_rel: settings.ftol_rel, xtol_rel: settings.xtol_rel, ..Default::default() };
    let (status, u) = match slsqp::minimize(objective, &u0, &bounds, &cons, (), settings.max_eval, Some(tols)) {
        Ok((st, u, _)) => (format!("{st:?}"), u),
        Err((st, u, _)) => (format!("{st:?}"), u),
    };
    // The solver may hand back a non-finite point after a breakdown: fall back to the guess.
    let u = if u.iter().all(|x| x.is_finite()) { u } else { u0 };
    let z: Vec<f64> = u.iter().zip(&s.scale).zip(&problem.bounds).map(|((&u, sc), &(lo, hi))| (u * sc).clamp(lo, hi)).collect();
    let mut g = vec![0.0; m];
    let cost = problem.evaluate(&z, None, Some((&mut g, None)));
    let max_violation = g.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    Solution { feasible: max_violation <= settings.feasibility_tol, z, cost, max_violation, evaluations: s.evaluations.get(), status }
}
