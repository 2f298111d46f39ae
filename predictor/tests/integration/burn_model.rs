//! The burn model: import of the published weights with burn-store, agreement of the hand-tuned
//! fast path with it (dropout off and with masks), and the training losses against hand-computed
//! values.

use crate::common::*;
use burn::tensor::{Device, Tensor, TensorData};
use crowdnav_predictor::Pretrained;
use crowdnav_predictor::data::STEPS;
use crowdnav_predictor::fast::FastNet;
use crowdnav_predictor::model::{PcgModel, loss_terms};
use crowdnav_predictor::rollout::{run_recorded_masked, seeded_mask};

fn t2(v: Vec<f32>, r: usize, c: usize, dev: &Device) -> Tensor<2> {
    Tensor::<2>::from_data(TensorData::new(v, [r, c]), dev)
}

#[test]
fn burn_store_import_equals_the_raw_tensors() {
    let dev = Device::default();
    for p in [Pretrained::UawPcg, Pretrained::PcgItsc2023] {
        let path = p.path(&data_dir());
        let model = PcgModel::load_safetensors(&path, &dev).expect("burn-store loads the published safetensors");
        let want = params(p);
        assert_eq!(model.to_params(), want, "{}", p.name());
    }
}

/// The fast path against the burn model on the golden file's recorded inputs, dropout off and
/// with seeded masks.
#[test]
fn fast_path_matches_the_burn_model() {
    let dev = Device::default();
    let p = params(Pretrained::UawPcg);
    let model = PcgModel::from_params(&p, &dev);
    let g = golden();
    let mut worst = [0.0f32; 2];
    for (wi, gw) in g["windows"].as_array().unwrap().iter().enumerate().step_by(3) {
        let n = gw["ped_ids"].as_array().unwrap().len();
        let steps: Vec<Vec<crowdnav_predictor::rollout::RecordedInput>> = (0..STEPS)
            .map(|s| {
                let st = &gw["lstm_steps"][s];
                (0..n).map(|i| (vec2(&st["disp_in"][i]), vec8(&st["ped_feat"][i]), vec8(&st["veh_feat"][i]))).collect()
            })
            .collect();
        let maskfn = |s: usize, r: usize| [0, 1, 2].map(|l| seeded_mask(42, [7, wi as u64], r as u32, s, l));
        for (mode, masked) in [false, true].into_iter().enumerate() {
            let mut net = FastNet::new(&p);
            if wi % 2 == 1 {
                net.set_portable();
            }
            let fast = run_recorded_masked(&net, &steps, if masked { Some(&maskfn) } else { None });
            let mut h = Tensor::<2>::zeros([n, 128], &dev);
            let mut c = Tensor::<2>::zeros([n, 128], &dev);
            for s in 0..STEPS {
                let d: Vec<f32> = steps[s].iter().flat_map(|x| x.0).collect();
                let gp: Vec<f32> = steps[s].iter().flat_map(|x| x.1).collect();
                let gv: Vec<f32> = steps[s].iter().flat_map(|x| x.2).collect();
                let masks = masked.then(|| {
                    [0, 1, 2].map(|l| {
                        let v: Vec<f32> = (0..n)
                            .flat_map(|r| {
                                let bits = maskfn(s, r)[l];
                                (0..64).map(move |j| if (bits >> j) & 1 == 1 { 2.0 } else { 0.0 })
                            })
                            .collect();
                        t2(v, n, 64, &dev)
                    })
                });
                let (o, h2, c2) = model.step(t2(d, n, 2, &dev), t2(gp, n, 8, &dev), t2(gv, n, 8, &dev), h, c, masks);
                h = h2;
                c = c2;
                let o = o.into_data().try_into_vec::<f32>().unwrap();
                for r in 0..n {
                    for k in 0..5 {
                        worst[mode] = worst[mode].max((o[r * 5 + k] - fast[s][r][k]).abs());
                    }
                }
            }
        }
    }
    assert!(worst[0] < 1e-5 && worst[1] < 1e-5, "fast vs burn: dropout off {} / masked {}", worst[0], worst[1]);
}

/// NLL and Mahalanobis terms of the loss against values computed by hand (in f64).
#[test]
fn loss_terms_by_hand() {
    let dev = Device::default();
    // (μx, μy, s_x, s_y, r) and targets.
    let rows: [([f32; 5], [f32; 2]); 3] = [
        ([0.0, 0.0, 0.0, 0.0, 0.0], [1.0, 0.0]),
        ([0.1, -0.2, (0.5f32).ln(), (2.0f32).ln(), 0.5], [0.3, 0.4]),
        ([0.0, 0.0, (0.01f32).ln(), (0.01f32).ln(), 0.0], [5.0, 5.0]),
    ];
    let o: Vec<f32> = rows.iter().flat_map(|r| r.0).collect();
    let y: Vec<f32> = rows.iter().flat_map(|r| r.1).collect();
    let (nll, md) = loss_terms(t2(o, 3, 5, &dev), t2(y, 3, 2, &dev));
    let nll = nll.into_data().try_into_vec::<f32>().unwrap();
    let md = md.into_data().try_into_vec::<f32>().unwrap();
    for (k, (o, y)) in rows.iter().enumerate() {
        let (sx, sy, rho) = ((o[2] as f64).exp(), (o[3] as f64).exp(), (o[4] as f64).tanh());
        let (dx, dy) = (y[0] as f64 - o[0] as f64, y[1] as f64 - o[1] as f64);
        let z = (dx / sx).powi(2) + (dy / sy).powi(2) - 2.0 * rho * dx * dy / (sx * sy);
        let pdf = (-z / (2.0 * (1.0 - rho * rho))).exp() / (2.0 * std::f64::consts::PI * sx * sy * (1.0 - rho * rho).sqrt());
        let want_nll = -pdf.max(1e-20).ln();
        let want_md = (z / (1.0 - rho * rho)).sqrt();
        assert!((nll[k] as f64 - want_nll).abs() < 1e-4 * want_nll.abs().max(1.0), "row {k}: nll {} vs {want_nll}", nll[k]);
        assert!((md[k] as f64 - want_md).abs() < 1e-4 * want_md.max(1.0), "row {k}: md {} vs {want_md}", md[k]);
    }
    // Row 0 exactly: unit Gaussian, 1 m off: NLL = ½ + ln 2π, MD = 1.
    assert!((nll[0] - (0.5 + (2.0 * std::f32::consts::PI).ln())).abs() < 1e-5);
    assert!((md[0] - 1.0).abs() < 1e-6);
    // Row 2: the pdf underflows and is capped at 1e-20: NLL = 46.0517.
    assert!((nll[2] - 46.0517).abs() < 1e-3, "{}", nll[2]);
    // UAW loss = NLL + 10·MD, PCG loss = NLL: checked through the values above.
    let uaw0 = nll[0] + 10.0 * md[0];
    assert!((uaw0 - (0.5 + (2.0 * std::f32::consts::PI).ln() + 10.0)).abs() < 1e-4);
}
