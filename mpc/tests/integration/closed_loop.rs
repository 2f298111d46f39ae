//! Closed-loop scenarios of spec §9 (7–10): the env steps the AV, the MPC plans against a
//! constant-velocity predictor with Σ_k = (0.2 + 0.15k)²·I.

use crate::common::*;
use crowdnav_mpc::{MpcConfig, MpcVariant};

fn edc() -> MpcConfig {
    MpcConfig::default()
}

#[test]
fn crossing_stream_hard_constraint_stops_then_reaches_the_goal() {
    let r = drive(MpcVariant::EdHard, edc(), env(stream(), 1.0));
    assert_eq!(r.outcome, "Reaching goal", "{r:?}");
    assert!(r.min_clearance >= 1.0 - 1e-3, "personal space kept against the truth: {r:?}");
    assert!(r.stopped >= 10, "it must wait for the stream: {r:?}");
    assert_eq!(r.infeasible_steps, 0, "{r:?}");
    // Without the constraint the cost alone lets the AV cut much closer: the constraint is what stops it.
    let free = drive(MpcVariant::EdCost, edc(), env(stream(), 1.0));
    assert!(free.min_clearance < 0.5, "{free:?}");
}

#[test]
fn standing_wall_stop_and_resume() {
    for v in [MpcVariant::EdHard, MpcVariant::EdSoft, MpcVariant::MdHard] {
        let r = drive(v, edc(), env(wall(), 1.0));
        assert!(r.min_clearance >= 0.0, "{} collided: {r:?}", v.name());
        assert_eq!(r.outcome, "Reaching goal", "{}: {r:?}", v.name());
    }
    let r = drive(MpcVariant::EdHard, edc(), env(wall(), 1.0));
    assert!(r.stopped >= 5 && r.min_clearance >= 1.0 - 1e-3, "{r:?}");
    let free = drive(MpcVariant::EdCost, edc(), env(wall(), 1.0));
    assert!(free.min_clearance < 1.0, "without constraints the AV intrudes: {free:?}");
}

#[test]
fn single_crossing_pedestrian_is_passed_without_stopping() {
    for v in [MpcVariant::EdHard, MpcVariant::EdSoft] {
        let r = drive(v, edc(), env(single(), 1.0));
        assert_eq!(r.outcome, "Reaching goal", "{r:?}");
        assert_eq!(r.stopped, 0, "{r:?}");
        assert!(r.min_clearance >= 1.0, "{r:?}");
        assert!(r.steps <= 21, "{r:?}");
    }
}

#[test]
fn collision_probability_constraint_keeps_more_clearance_under_more_uncertainty() {
    // σ × 2 (Σ × 4): the MD ellipses grow, so in the stream and the wall the AV keeps farther away.
    for (name, world) in [("stream", stream as fn() -> Vec<Track>), ("wall", wall)] {
        let low = drive(MpcVariant::MdHard, edc(), env(world(), 1.0));
        let high = drive(MpcVariant::MdHard, edc(), env(world(), 2.0));
        assert!(high.min_clearance > low.min_clearance + 0.5, "{name}: {low:?} vs {high:?}");
        assert!(high.min_clearance >= 0.0 && high.outcome == "Reaching goal", "{name}: {high:?}");
        assert_eq!(high.infeasible_steps, high.infeasible_flags);
    }
    // The dense stream under high uncertainty has no feasible plan for a while: counted brakes.
    let high = drive(MpcVariant::MdHard, edc(), env(stream(), 2.0));
    assert!(high.infeasible_steps > 0, "{high:?}");
    // The single pedestrian: with σ × 2 the constraint becomes active and the AV slows and passes
    // behind it; the closest approach is then bounded by the step-1 ellipse rather than larger
    // than the σ × 1 pass (where only the 1/d² cost acts). The one-step bound, edge distance:
    let sigma1 = 2.0 * 0.35f64;
    let tau = crowdnav_mpc::problem::md_threshold([sigma1 * sigma1, 0.0, 0.0, sigma1 * sigma1], 0.1, 2.3, Default::default()).unwrap();
    let high = drive(MpcVariant::MdHard, edc(), env(single(), 2.0));
    assert!(high.min_clearance as f64 >= sigma1 * tau.sqrt() - 1.3 - 1e-3, "{high:?}");
    assert_eq!((high.outcome, high.stopped), ("Reaching goal", 0), "{high:?}");
}
