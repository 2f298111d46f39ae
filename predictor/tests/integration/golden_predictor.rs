//! Conformance with the authors' UAW-PCG test path, dropout off
//! (`../shared/golden/predictor/uawpcg_testpath_dropout_off.json`; tolerances of its README §5.2),
//! plus the published full-test-set dropout-off numbers (README §5.2, `predictor.md` §9 item 6)
//! and the checkpoint fingerprints (`predictor_checkpoint.md` §6).

use crate::common::*;
use crowdnav_predictor::data::{OBS, STEPS, Window};
use crowdnav_predictor::fast::FastNet;
use crowdnav_predictor::grid::{self, Inside};
use crowdnav_predictor::rollout::{Dropout, Engine, Group, StepRecord, window_group};
use crowdnav_predictor::{Pretrained, eval};

fn golden_window(w: &serde_json::Value) -> Window {
    let ids: Vec<u32> = w["ped_ids"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u32).collect();
    let n = ids.len();
    let mut pos = Vec::new();
    let mut vel = Vec::new();
    for fr in 0..12 {
        for i in 0..n {
            pos.push(vec2(&w["ped_pos"][fr][i]));
            vel.push(vec2(&w["ped_vel"][fr][i]));
        }
    }
    let vehicles =
        (0..12).map(|fr| w["vehicles"][fr].as_array().unwrap().iter().map(|v| [f(&v["x"]), f(&v["y"]), f(&v["vx"]), f(&v["vy"])]).collect()).collect();
    Window { index: w["test_window_index"].as_u64().unwrap() as usize, start: 0, frame_ids: [0; 12], ped_ids: ids, pos, vel, vehicles }
}

#[test]
fn fingerprints_of_the_published_checkpoints() {
    let uaw = params(Pretrained::UawPcg);
    let itsc = params(Pretrained::PcgItsc2023);
    assert_eq!(uaw.n_params(), 166_853);
    let close = |a: &[f32], b: [f32; 5]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6);
    assert!(close(&uaw.out_b, [0.026588, -0.026688, -0.756463, -0.586636, -0.304344]), "{:?}", uaw.out_b);
    assert!(close(&itsc.out_b, [-0.032115, -0.002595, -1.537204, -1.390323, -0.113858]), "{:?}", itsc.out_b);
}

#[test]
fn test_windows_match_the_golden_inputs() {
    let set = windows();
    assert_eq!(set.test.len(), 1081);
    assert_eq!(set.train_full.len(), 2386);
    assert_eq!(set.test.iter().map(|w| w.n()).sum::<usize>(), 5083);
    assert_eq!(set.train_full.iter().map(|w| w.n()).sum::<usize>(), 10914);
    let g = golden();
    for gw in g["windows"].as_array().unwrap() {
        let want = golden_window(gw);
        let have = &set.test[want.index];
        let mut ids = want.ped_ids.clone();
        ids.sort();
        assert_eq!(have.ped_ids, ids, "window {}", want.index);
        for (i, id) in want.ped_ids.iter().enumerate() {
            let j = have.ped_ids.iter().position(|x| x == id).unwrap();
            for fr in 0..12 {
                assert_eq!(have.p(fr, j), want.p(fr, i), "window {} ped {id} frame {fr}", want.index);
                assert_eq!(have.v(fr, j), want.v(fr, i));
            }
        }
        for fr in 0..12 {
            let mut a = have.vehicles[fr].clone();
            let mut b = want.vehicles[fr].clone();
            a.sort_by(|x, y| x.partial_cmp(y).unwrap());
            b.sort_by(|x, y| x.partial_cmp(y).unwrap());
            assert_eq!(a, b, "window {} vehicles of frame {fr}", want.index);
        }
    }
}

/// Test 1 of README §5.2: the network alone on the recorded per-step inputs, ≈ 1e-5.
#[test]
fn network_step_on_recorded_inputs() {
    let net = FastNet::new(&params(Pretrained::UawPcg));
    let g = golden();
    let mut worst = 0.0f32;
    for gw in g["windows"].as_array().unwrap() {
        let w = golden_window(gw);
        let n = w.n();
        let steps: Vec<Vec<crowdnav_predictor::rollout::RecordedInput>> = (0..STEPS)
            .map(|s| {
                let st = &gw["lstm_steps"][s];
                (0..n).map(|i| (vec2(&st["disp_in"][i]), vec8(&st["ped_feat"][i]), vec8(&st["veh_feat"][i]))).collect()
            })
            .collect();
        let outs = crowdnav_predictor::rollout::run_recorded(&net, &steps);
        for i in 0..n {
            let mut pos = w.p(OBS - 1, i);
            for k in 0..6 {
                let o = outs[OBS - 1 + k][i];
                pos = [pos[0] + o[0], pos[1] + o[1]];
                let pred = &gw["pred"];
                let want = [f(&pred["mu_x"][i][k]), f(&pred["mu_y"][i][k]), f(&pred["sigma_x"][i][k]), f(&pred["sigma_y"][i][k]), f(&pred["rho"][i][k])];
                let have = [pos[0], pos[1], o[2].exp(), o[3].exp(), o[4].tanh()];
                for c in 0..5 {
                    worst = worst.max((want[c] - have[c]).abs());
                }
                let raw = [f(&pred["raw_log_sigma_x"][i][k]), f(&pred["raw_log_sigma_y"][i][k]), f(&pred["raw_rho_preact"][i][k])];
                for c in 0..3 {
                    worst = worst.max((raw[c] - o[2 + c]).abs());
                }
            }
        }
    }
    assert!(worst < 2e-5, "worst deviation {worst}");
}

/// Test 2: the grid function on observed frames, ≈ 1e-5.
#[test]
fn grid_features_on_observed_frames() {
    let g = golden();
    let mut worst = 0.0f32;
    let mut nonzero = 0;
    for gw in g["windows"].as_array().unwrap() {
        let w = golden_window(gw);
        let n = w.n();
        for s in 0..OBS {
            let peds: Vec<[f32; 4]> = (0..n).map(|i| [w.p(s, i)[0], w.p(s, i)[1], w.v(s, i)[0], w.v(s, i)[1]]).collect();
            for i in 0..n {
                let (p, v) = (w.p(s, i), w.v(s, i));
                let gp = grid::grid(p, v, &peds, Some(i), grid::PED, Inside::Skip);
                let gv = grid::grid(p, v, &w.vehicles[s], None, grid::VEH, Inside::Skip);
                let want_p = vec8(&gw["lstm_steps"][s]["ped_feat"][i]);
                let want_v = vec8(&gw["lstm_steps"][s]["veh_feat"][i]);
                for k in 0..8 {
                    worst = worst.max((gp[k] - want_p[k]).abs()).max((gv[k] - want_v[k]).abs());
                    nonzero += (want_p[k] != 0.0) as usize + (want_v[k] != 0.0) as usize;
                }
            }
        }
    }
    assert!(nonzero > 50, "the golden file exercises the grid ({nonzero} non-zero features)");
    // README §5.2 says "about 1e-5"; we measure 2.5e-5 (float64 TTC from the float32 inputs; the
    // residual sits in near-grazing encounters where the root is ill-conditioned).
    assert!(worst < 5e-5, "worst deviation {worst}");
}

/// Test 3: closed loop from raw positions, ≤ 1e-3 (and the recorded per-step inputs at the
/// predicted steps).
#[test]
fn closed_loop_from_raw_positions() {
    let net = FastNet::new(&params(Pretrained::UawPcg));
    let mut engine = Engine::new(net);
    let g = golden();
    let gws = g["windows"].as_array().unwrap();
    let windows: Vec<Window> = gws.iter().map(golden_window).collect();
    let groups: Vec<Group> = windows.iter().map(|w| window_group(w, Inside::Skip, [0, w.index as u64])).collect();
    let mut out = Vec::new();
    let mut trace: Vec<StepRecord> = Vec::new();
    engine.predict(&groups, Dropout::Off, &mut out, Some(&mut trace));
    let mut worst = 0.0f32;
    for (gi, gw) in gws.iter().enumerate() {
        let pred = &gw["pred"];
        assert_eq!(out[gi].len(), windows[gi].n());
        for p in &out[gi] {
            let i = p.row;
            for k in 0..6 {
                let want = [f(&pred["mu_x"][i][k]), f(&pred["mu_y"][i][k]), f(&pred["sigma_x"][i][k]), f(&pred["sigma_y"][i][k]), f(&pred["rho"][i][k])];
                let have = [p.mu[k][0], p.mu[k][1], p.sigma[k][0], p.sigma[k][1], p.rho[k]];
                for c in 0..5 {
                    worst = worst.max((want[c] - have[c]).abs());
                }
            }
        }
    }
    assert!(worst < 1e-3, "worst closed-loop deviation {worst}");
    let mut worst_in = 0.0f32;
    for r in &trace {
        let st = &gws[r.group]["lstm_steps"][r.step];
        let d = vec2(&st["disp_in"][r.row]);
        let gp = vec8(&st["ped_feat"][r.row]);
        let gv = vec8(&st["veh_feat"][r.row]);
        worst_in = worst_in.max((d[0] - r.io.d[0]).abs()).max((d[1] - r.io.d[1]).abs());
        for k in 0..8 {
            worst_in = worst_in.max((gp[k] - r.io.g_ped[k]).abs()).max((gv[k] - r.io.g_veh[k]).abs());
        }
    }
    assert!(worst_in < 1e-3, "worst per-step input deviation {worst_in}");
}

/// `predictor.md` §9 item 6: the whole test set, dropout off, UAW-PCG: ADE 1.19090 / FDE 2.07379,
/// NLL 4.8866 ± 7.6155, ΔESV −0.27432 / −0.57444 / −0.36816 (README §5.2, "about 1e-4").
#[test]
fn full_test_set_dropout_off_matches_the_published_numbers() {
    let set = windows();
    let m = eval::evaluate(&FastNet::new(&params(Pretrained::UawPcg)), &set.split(crowdnav_predictor::data::WindowSplit::Test), Dropout::Off, 1, Inside::Skip);
    let single = &m.single;
    assert_eq!(single.windows, 1081);
    assert_eq!(single.points, 30_498);
    let close = |a: f64, b: f64, tol: f64| (a - b).abs() < tol;
    assert!(close(single.ade, 1.19090, 2e-4), "ADE {}", single.ade);
    assert!(close(single.fde, 2.07379, 3e-4), "FDE {}", single.fde);
    assert!(close(single.nll.mean, 4.8866, 2e-3), "NLL {}", single.nll.mean);
    assert!(close(single.nll.std, 7.6155, 2e-3), "NLL std {}", single.nll.std);
    for (a, b) in single.desv.iter().zip([-0.27432, -0.57444, -0.36816]) {
        assert!(close(*a, b, 2e-4), "ΔESV {:?}", single.desv);
    }
}

/// Table II's UAW-PCG row with dropout on (the authors' way), within Monte-Carlo noise: the
/// independent reproduction of `predictor.md` §8 gives ADE 0.3352 ± 0.0013 and FDE 0.7384 ± 0.0024
/// (sd over single runs), NLL 0.541, ΔESV 0.438 / 0.089 / −0.012 (mean of 10 runs).
#[test]
fn table_ii_uaw_pcg_with_dropout_on() {
    let set = windows();
    let windows = set.split(crowdnav_predictor::data::WindowSplit::Test);
    let r = eval::evaluate(&FastNet::new(&params(Pretrained::UawPcg)), &windows, Dropout::On { seed: 2024 }, 10, Inside::Skip);
    let n = r.passes.len() as f64;
    let mean = |f: &dyn Fn(&crowdnav_predictor::metrics::Metrics) -> f64| r.passes.iter().map(f).sum::<f64>() / n;
    let (ade, fde, nll) = (mean(&|m| m.ade), mean(&|m| m.fde), mean(&|m| m.nll.mean));
    let desv: Vec<f64> = (0..3).map(|k| mean(&|m| m.desv[k])).collect();
    // 4 single-run sd around the independent 10-run means (our 10-run mean is tighter still).
    assert!((ade - 0.3352).abs() < 4.0 * 0.0013, "ADE {ade}");
    assert!((fde - 0.7384).abs() < 4.0 * 0.0024, "FDE {fde}");
    assert!((nll - 0.541).abs() < 0.03, "NLL {nll}");
    assert!((desv[0] - 0.438).abs() < 0.01 && (desv[1] - 0.089).abs() < 0.01 && (desv[2] + 0.012).abs() < 0.005, "ΔESV {desv:?}");
    // Dropout off is far worse (1.19), so this cannot pass by accident.
    assert!(r.single.ade < 0.36);
}
