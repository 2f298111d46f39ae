//! The committed weights (`predictor/weights/`, trained with this crate) load as their names say
//! and keep the test-split metrics the README states for them, so a worse or broken file cannot
//! replace them unnoticed.

use crate::common::*;
use crowdnav_predictor::data::WindowSplit;
use crowdnav_predictor::fast::FastNet;
use crowdnav_predictor::grid::Inside;
use crowdnav_predictor::rollout::Dropout;
use crowdnav_predictor::weights::metadata_flag;
use crowdnav_predictor::{Params, Pretrained, eval};

/// The compiled-in copy is the committed file, and the model has no dropout: `on` gives the same
/// prediction as `off`.
fn deterministic(p: Pretrained) -> Params {
    let params = params(p);
    assert_eq!(params, Params::load(&p.path(&data_dir())).unwrap(), "compiled-in {} = predictor/weights/", p.name());
    assert!(!params.trained_with_dropout);
    params
}

#[test]
fn crowdnav_uaw_pcg_meets_the_papers_table_ii_row() {
    let path = Pretrained::CrowdnavUawPcg.path(&data_dir());
    assert_eq!(metadata_flag(&path, "uncertainty_aware"), Some(true));
    let net = FastNet::new(&deterministic(Pretrained::CrowdnavUawPcg));
    let set = windows();
    let test = set.split(WindowSplit::Test);
    let off = eval::evaluate(&net, &test, Dropout::Off, 1, Inside::Skip).single;
    let on = eval::evaluate(&net, &test, Dropout::On { seed: 7 }, 1, Inside::Skip).single;
    assert_eq!((on.ade, on.fde, on.nll.mean), (off.ade, off.fde, off.nll.mean));
    // README: ADE 0.236, FDE 0.572, NLL −1.134, ΔESV 0.344, 0.079, −0.007 (paper 0.333, 0.732, 0.537).
    assert!(off.ade <= 0.333, "ADE {}", off.ade);
    assert!(off.fde <= 0.732, "FDE {}", off.fde);
    assert!(off.nll.mean <= 0.537, "NLL {}", off.nll.mean);
    assert!(off.desv[1].abs() <= 0.09 && off.desv[2].abs() <= 0.09, "ΔESV {:?}", off.desv);
}

#[test]
fn crowdnav_pcg_is_the_uncertainty_unaware_model() {
    let path = Pretrained::CrowdnavPcg.path(&data_dir());
    assert_eq!(metadata_flag(&path, "uncertainty_aware"), Some(false));
    let net = FastNet::new(&deterministic(Pretrained::CrowdnavPcg));
    let set = windows();
    let m = eval::evaluate(&net, &set.split(WindowSplit::Test), Dropout::Off, 1, Inside::Skip).single;
    // README: ADE 0.239 (paper PCG 0.343); NLL-only training leaves it overconfident (negative ΔESV).
    assert!(m.ade < 0.25, "ADE {}", m.ade);
    assert!(m.desv.iter().all(|&d| d < 0.0), "ΔESV {:?}", m.desv);
}

#[test]
fn the_simulator_runs_a_dropout_free_model_as_off_and_caches_it() {
    use crowdnav_predictor::{DropoutMode, PredictorOptions, load_predictor};
    let opts = PredictorOptions { dropout: DropoutMode::On, ..PredictorOptions::default() };
    let ours = load_predictor("crowdnav-uaw-pcg", None, &opts).unwrap();
    assert_eq!(ours.dropout(), DropoutMode::Off);
    assert!(ours.cache().is_some());
    let authors = load_predictor("uaw-pcg", Some(&data_dir()), &opts).unwrap();
    assert_eq!(authors.dropout(), DropoutMode::On);
    assert!(authors.cache().is_none());
}
