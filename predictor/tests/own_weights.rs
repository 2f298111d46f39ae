//! The committed weights (`predictor/weights/`, trained with this crate) load as their names say
//! and keep the test-split metrics the README states for them, so a worse or broken file cannot
//! replace them unnoticed.

mod common;

use common::*;
use crowdnav_predictor::data::WindowSplit;
use crowdnav_predictor::fast::FastNet;
use crowdnav_predictor::grid::Inside;
use crowdnav_predictor::rollout::Dropout;
use crowdnav_predictor::weights::metadata_flag;
use crowdnav_predictor::{Pretrained, eval};

#[test]
fn crowdnav_uaw_pcg_keeps_its_table_ii_numbers() {
    let path = Pretrained::CrowdnavUawPcg.path(&data_dir());
    assert_eq!(metadata_flag(&path, "uncertainty_aware"), Some(true));
    let set = windows();
    let r = eval::evaluate(&FastNet::new(&params(Pretrained::CrowdnavUawPcg)), &set.split(WindowSplit::Test), Dropout::On { seed: 7 }, 5, Inside::Skip);
    let n = r.passes.len() as f64;
    let ade = r.passes.iter().map(|m| m.ade).sum::<f64>() / n;
    // README: one pass ADE 0.354, FDE 0.776; the 5-pass ensemble ADE 0.337, NLL 0.463.
    assert!(ade < 0.36, "single-pass ADE {ade}");
    let e = r.ensemble.expect("5 passes give an ensemble");
    assert!(e.ade < 0.34, "ensemble ADE {}", e.ade);
    assert!(e.nll.mean < 0.537, "ensemble NLL {} (the paper's 0.537)", e.nll.mean);
    assert!(e.desv[1].abs() <= 0.09 && e.desv[2].abs() <= 0.09, "ΔESV {:?}", e.desv);
}

#[test]
fn crowdnav_pcg_is_the_uncertainty_unaware_model() {
    let path = Pretrained::CrowdnavPcg.path(&data_dir());
    assert_eq!(metadata_flag(&path, "uncertainty_aware"), Some(false));
    let set = windows();
    let r = eval::evaluate(&FastNet::new(&params(Pretrained::CrowdnavPcg)), &set.split(WindowSplit::Test), Dropout::On { seed: 7 }, 2, Inside::Skip);
    let ade = r.passes.iter().map(|m| m.ade).sum::<f64>() / 2.0;
    // README: one pass ADE 0.463; NLL-only training leaves it overconfident (negative ΔESV).
    assert!(ade < 0.48, "single-pass ADE {ade}");
    assert!(r.single.desv.iter().all(|&d| d < 0.0), "ΔESV {:?}", r.single.desv);
}
