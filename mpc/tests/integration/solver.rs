//! Open-loop checks of spec §9: infeasible starts (6) and the pre-filter's exactness (5).

use crowdnav_env::HORIZON as K;
use crowdnav_mpc::{Limits, MpcConfig, MpcPlanner, MpcVariant, PedestrianPrediction, Problem, Profile, Scene, solve};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn scene(peds: Vec<PedestrianPrediction>) -> Scene {
    Scene { pose: [0.0, 0.0, 0.0], goal: [40.0, 0.0], goal_scale: 40.0, pedestrians: peds, previous_control: [0.0, 0.0], previous_slack: 0.0 }
}

/// A pedestrian at (x, 0) at t = 0 walking at vx, Σ = I (so the MD clearance is 2.97 m).
fn ahead(x: f64, vx: f64) -> PedestrianPrediction {
    let mut mean = [[0.0; 2]; K];
    for (k, m) in mean.iter_mut().enumerate() {
        *m = [x + vx * 0.5 * (k + 1) as f64, 0.0];
    }
    PedestrianPrediction { current: [x, 0.0], mean, cov: [[1.0, 0.0, 0.0, 1.0]; K], available: [true; K] }
}

#[test]
fn standing_pedestrian_inside_the_safety_radius() {
    let lim = Limits::default();
    let sc = scene(vec![ahead(2.0, 0.0)]);
    for v in [MpcVariant::EdHard, MpcVariant::MdHard] {
        let mut p = MpcPlanner::new(v, MpcConfig::default());
        let (u, stats) = p.plan(&sc, &lim);
        assert!(stats.infeasible && stats.restarted, "{}: {stats:?}", v.name());
        assert_eq!(u, [0.0, 0.0], "{} brakes", v.name());
        assert!(p.planned_path().iter().all(|q| *q == [0.0, 0.0]));
    }
    // The soft variant absorbs it: it stays put with s_k = 2.3² − 2.0² at every stage.
    let mut p = MpcPlanner::new(MpcVariant::EdSoft, MpcConfig::default());
    let (u, stats) = p.plan(&sc, &lim);
    assert!(!stats.infeasible, "{stats:?}");
    assert!(u[0].abs() < 1e-3, "{u:?}");
    let problem = Problem::build(MpcVariant::EdSoft, &MpcConfig::default(), &lim, &sc);
    let sol = solve(&problem, &problem.braking_guess(), &MpcConfig::default().solver);
    assert!(sol.feasible);
    for k in 0..K {
        assert!((sol.z[2 * K + k] - 1.29).abs() < 1e-2, "s_{k} = {}", sol.z[2 * K + k]);
    }
}

#[test]
fn pedestrian_walking_into_the_av_makes_every_variant_brake() {
    let lim = Limits::default();
    let sc = scene(vec![ahead(1.5 + 1.3 - 1.3, -1.0)]);
    for v in [MpcVariant::EdHard, MpcVariant::EdSoft, MpcVariant::MdHard] {
        let mut p = MpcPlanner::new(v, MpcConfig::default());
        let (u, stats) = p.plan(&sc, &lim);
        assert!(stats.infeasible, "{}: {stats:?}", v.name());
        assert_eq!(u, [0.0, 0.0], "{}", v.name());
        // The reference profile passes the returned iterate through instead of braking.
        let mut p = MpcPlanner::new(v, MpcConfig { profile: Profile::Reference, ..MpcConfig::default() });
        let (_, stats) = p.plan(&sc, &lim);
        assert!(stats.infeasible && !stats.restarted, "{}: {stats:?}", v.name());
        assert_eq!(p.planned_path().len(), K + 1);
    }
}

/// Spec §9 test 12's scene generator: n pedestrians uniform in [−5, 25]×[−12, 12], at least 4 m
/// from the AV, constant velocity ≤ 1.5 m/s, Σ_k = (0.2 + 0.15k)²·I.
fn random_scene(rng: &mut ChaCha8Rng, n: usize) -> Scene {
    let mut peds = Vec::new();
    while peds.len() < n {
        let (x, y): (f64, f64) = (rng.random_range(-5.0..25.0), rng.random_range(-12.0..12.0));
        if (x * x + y * y).sqrt() < 4.0 {
            continue;
        }
        let (speed, dir): (f64, f64) = (rng.random_range(0.0..1.5), rng.random_range(-std::f64::consts::PI..std::f64::consts::PI));
        let mut p = ahead(0.0, 0.0);
        p.current = [x, y];
        for k in 0..K {
            let t = 0.5 * (k + 1) as f64;
            p.mean[k] = [x + speed * dir.cos() * t, y + speed * dir.sin() * t];
            let s = 0.2 + 0.15 * (k + 1) as f64;
            p.cov[k] = [s * s, 0.0, 0.0, s * s];
        }
        peds.push(p);
    }
    let mut sc = scene(peds);
    sc.previous_control = [2.0, 0.0];
    sc
}

/// The filter drops only pairs no plan in the box can reach, so the optimum is unchanged. SLSQP's
/// path is not: the extra (inactive) rows of its least-squares subproblem perturb the iterates at
/// roundoff level, which on flat optima ends at a different point of (nearly) the same cost.
#[test]
fn prefilter_does_not_change_the_optimum() {
    let lim = Limits::default();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (mut dropped, mut same_point, mut both_feasible, mut close, mut worst) = (0, 0, 0, 0, 0.0f64);
    for i in 0..50 {
        let sc = random_scene(&mut rng, 10 + i % 3 * 10);
        for v in [MpcVariant::EdHard, MpcVariant::EdSoft, MpcVariant::MdHard] {
            let on = MpcConfig::default();
            let off = MpcConfig { prefilter: false, ..MpcConfig::default() };
            let (p_on, p_off) = (Problem::build(v, &on, &lim, &sc), Problem::build(v, &off, &lim, &sc));
            dropped += p_off.m() - p_on.m();
            let guess = vec![0.0; p_on.n()];
            let (a, b) = (solve(&p_on, &guess, &on.solver), solve(&p_off, &guess, &off.solver));
            // The filtered solution satisfies every constraint, the dropped ones with room to spare.
            if a.feasible {
                assert!(p_off.max_violation(&a.z) <= on.solver.feasibility_tol, "scene {i} {}", v.name());
            }
            if a.feasible && b.feasible {
                both_feasible += 1;
                let rel = (a.cost - b.cost).abs() / b.cost.abs();
                // A non-convex NLP: a perturbed path may end in another local optimum.
                close += (rel < 1e-3) as usize;
                worst = worst.max(rel);
                let dz = a.z.iter().zip(&b.z).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
                same_point += (dz < 1e-6) as usize;
            }
        }
    }
    assert!(dropped > 1000, "the filter must actually drop pairs ({dropped})");
    assert!(both_feasible >= 120, "{both_feasible}");
    eprintln!("both feasible {both_feasible}, same point {same_point}, cost within 1e-3 {close}, worst {worst:.2e}");
    assert!(same_point * 2 >= both_feasible, "same point in {same_point} of {both_feasible}");
    assert!(close * 20 >= both_feasible * 19, "cost within 1e-3 in {close} of {both_feasible}");
    assert!(worst < 1e-2, "worst relative cost gap {worst}");
}

/// Spec §9 test 12's scenes at 60 pedestrians, cold: every variant returns a bounded plan.
#[test]
fn cold_solves_with_sixty_pedestrians_stay_in_the_box() {
    let lim = Limits::default();
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    for _ in 0..10 {
        let sc = random_scene(&mut rng, 60);
        for v in MpcVariant::ALL {
            let mut p = MpcPlanner::new(v, MpcConfig::default());
            let (u, stats) = p.plan(&sc, &lim);
            assert!(u[0] >= lim.v_min && u[0] <= lim.v_max && u[1].abs() <= lim.omega_max + 1e-12, "{u:?}");
            assert_eq!(stats.visible_pedestrians, 60);
            assert!(stats.evaluations <= 2 * MpcConfig::default().solver.max_eval);
        }
    }
}
