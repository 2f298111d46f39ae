// TEMPORARY (not to be committed): quick predictor bench without the crowdnav binary.
use std::path::Path;
use std::time::Instant;
use crowdnav_env::prediction::{PredictionRequest, TrajectoryPredictor};
use crowdnav_predictor::{bench, load_predictor, DropoutMode, PredictorOptions, Pretrained};

fn main() {
    let mode = std::env::args().nth(1).unwrap_or("all".into());
    let data = Path::new("/work/shared/data");
    if mode == "all" {
        let r = bench::run(data, Pretrained::UawPcg, 16, 500).unwrap();
        println!("{}", serde_json::to_string_pretty(&r).unwrap());
        return;
    }
    if mode == "amort" {
        use std::sync::{Arc, Mutex};
        use crowdnav_env::{EnvConfig, GoalSeek, Planner, PredictionMode, Split, VecEnv};
        let mut cfg = EnvConfig::default();
        cfg.prediction = PredictionMode::Inferred;
        cfg.uncertainty_aware = true;
        let set = crowdnav_env::load_scenarios(&data.join("hbs.csv"), &cfg).unwrap();
        let opts_c = PredictorOptions { dropout: DropoutMode::Seeded, seed: 1, uncertainty_aware: None, cache: true };
        let cached = load_predictor("uaw-pcg", Some(data), &opts_c).unwrap();
        let timed_c = Arc::new(bench::Timed { inner: cached.clone(), time: Mutex::new(Default::default()) });
        let train = crowdnav_env::scenario_list(&set, Some(Split::Train));
        println!("train scenarios {}", train.len());
        let mut venv = VecEnv::new(&cfg, train, Some(timed_c.clone() as Arc<dyn TrajectoryPredictor>), 16, 1, 7).unwrap();
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(3);
        let mut gs = GoalSeek { speed_fraction: 0.8 };
        for _ in 0..500 {
            let actions: Vec<[f32; 2]> = (0..venv.len())
                .map(|i| {
                    let a = gs.act(venv.env(i));
                    let noise = (rand::Rng::next_u32(&mut rng) as f32 / u32::MAX as f32) * 2.0 - 1.0;
                    [a[0], (a[1] + 0.5 * noise).clamp(-1.0, 1.0)]
                })
                .collect();
            venv.step(&actions);
        }
        let (tc, n_c, peds) = *timed_c.time.lock().unwrap();
        println!("amortised {:.4} ms/env step over {n_c} (peds/step {:.2}); {:?}", tc.as_secs_f64() * 1e3 / n_c as f64, peds as f64 / n_c as f64, cached.cache().unwrap().stats());
        return;
    }
    if mode == "nnz" {
        let params = crowdnav_predictor::Params::load(&Pretrained::UawPcg.path(data)).unwrap();
        let net = crowdnav_predictor::fast::FastNet::new(&params);
        let sc = bench::synthetic_scenario(60, 8);
        let cols: Vec<usize> = (0..60).collect();
        let hist = std::array::from_fn(|k| [20.0 + 2.0 * k as f32, 30.0, 4.0, 0.0, 0.5]);
        let plan = std::array::from_fn(|k| [30.0 + 2.0 * k as f32, 30.0, 4.0, 0.0, 0.5]);
        let req = PredictionRequest { scenario: &sc, frame: 10, robot_history: hist, robot_plan: plan, pedestrians: &cols };
        let g = crowdnav_predictor::env_predictor::request_group(&req);
        let mut e = crowdnav_predictor::rollout::Engine::new(net.clone());
        let mut out = Vec::new();
        let mut tr = Vec::new();
        e.run(&[g], crowdnav_predictor::Dropout::Off, &mut out, Some(&mut tr));
        let mut x = vec![0.0f32; 192];
        let (mut nz, mut nzm, mut tot) = ([0usize; 3], [0usize; 3], 0);
        for (q, t) in tr.iter().enumerate() {
            net.embed(t.io.d, &t.io.g_ped, &t.io.g_veh, None, &mut x);
            for l in 0..3 { nz[l] += x[l*64..(l+1)*64].iter().filter(|v| **v != 0.0).count(); }
            let m = [0u64, 1, 2].map(|l| crowdnav_predictor::rollout::splitmix(q as u64 * 3 + l));
            net.embed(t.io.d, &t.io.g_ped, &t.io.g_veh, Some(m), &mut x);
            for l in 0..3 { nzm[l] += x[l*64..(l+1)*64].iter().filter(|v| **v != 0.0).count(); }
            tot += 1;
        }
        println!("row-steps {tot}: nonzeros per layer (of 64) no mask {:?} masked {:?}", nz.map(|v| v as f64 / tot as f64), nzm.map(|v| v as f64 / tot as f64));
        return;
    }
    if mode == "gemm" {
        let n: usize = std::env::args().nth(2).map(|s| s.parse().unwrap()).unwrap_or(60);
        let params = crowdnav_predictor::Params::load(&Pretrained::UawPcg.path(data)).unwrap();
        let net = crowdnav_predictor::fast::FastNet::new(&params);
        let mut sc = crowdnav_predictor::fast::Scratch::default();
        sc.x = (0..n * 320).map(|i| ((i * 7919) % 1000) as f32 * 1e-3).collect();
        let mut c = vec![0.0f32; n * 128];
        let mut h = vec![0.0f32; n * 128];
        let mut o = vec![[0.0f32; 5]; n];
        let reps = 2000;
        let t0 = Instant::now();
        for _ in 0..reps {
            net.step(n, &mut sc, &mut c, &mut h, &mut o);
        }
        let dt = t0.elapsed().as_secs_f64() / reps as f64;
        println!("step n={n}: {:.1} us, {:.1} GFLOP/s (gemm flops only)", dt * 1e6, (n * 320 * 512 * 2) as f64 / dt * 1e-9);
        return;
    }
    let n: usize = std::env::args().nth(2).map(|s| s.parse().unwrap()).unwrap_or(60);
    let reps: usize = std::env::args().nth(3).map(|s| s.parse().unwrap()).unwrap_or(200);
    let opts = PredictorOptions { dropout: DropoutMode::On, seed: 1, uncertainty_aware: None, cache: false };
    let p = load_predictor("uaw-pcg", Some(data), &opts).unwrap();
    let sc = bench::synthetic_scenario(n, 8);
    let cols: Vec<usize> = (0..n).collect();
    let hist = std::array::from_fn(|k| [20.0 + 2.0 * k as f32, 30.0, 4.0, 0.0, 0.5]);
    let plan = std::array::from_fn(|k| [30.0 + 2.0 * k as f32, 30.0, 4.0, 0.0, 0.5]);
    let req = PredictionRequest { scenario: &sc, frame: 10, robot_history: hist, robot_plan: plan, pedestrians: &cols };
    let mut out = vec![Vec::new()];
    let t0 = Instant::now();
    for _ in 0..reps {
        p.predict(std::slice::from_ref(&req), &mut out);
    }
    println!("{n} peds: {:.3} ms", t0.elapsed().as_secs_f64() * 1e3 / reps as f64);
}
