//! Forward / backward timings of `paper` vs `fast` on the CPU backend (not a test).
//!
//! `cargo run --release -p crowdnav-policy --example policy_bench [-- D [visible]]`

use std::time::Instant;

use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use crowdnav_policy::init::InitRng;
use crowdnav_policy::*;

/// B envs with `n` visible pedestrians each (slot count 60, padding 30).
fn batch(b: usize, n: usize, width: usize, rng: &mut InitRng) -> ObsBatch {
    let mut robot = Vec::new();
    let mut spatial = Vec::new();
    for _ in 0..b {
        robot.extend([1.0, 0.5, 50.0, 30.0, 1.0, 70.0, 40.0, 4.1667, 0.3].map(|x: f64| (x + rng.uniform(-0.5, 0.5)) as f32));
        for j in 0..60 {
            for _ in 0..width {
                spatial.push(if j < n { rng.uniform(-15.0, 15.0) as f32 } else { 30.0 });
            }
        }
    }
    ObsBatch::new(robot, spatial, vec![n; b], 60, width).packed()
}

fn time<R>(reps: usize, mut f: impl FnMut() -> R) -> f64 {
    f(); // warm-up
    let t = Instant::now();
    for _ in 0..reps {
        std::hint::black_box(f());
    }
    t.elapsed().as_secs_f64() / reps as f64
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let width: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(42);
    let n: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(4);
    let mut rng = InitRng::new(1);
    let dev = Device::flex();
    let ad = Device::flex().autodiff();
    println!("D = {width}, {n} visible pedestrians per env, flex CPU backend");
    for (name, cfg) in [("paper", PolicyConfig::paper(width)), ("fast", PolicyConfig::fast(width))] {
        // Acting: B = 16 envs, one step, no autodiff.
        let net = cfg.init(0, &dev);
        let obs = batch(16, n, width, &mut rng);
        let h = vec![0.0f32; 16 * cfg.hidden];
        let m = vec![1.0f32; 16];
        let act = time(50, || net.act(&obs, &h, &m, &dev));
        let gflop = cfg.flops_per_step(&[n; 16]) as f64 / 1e9;
        // The authors' way: all 60 slots through every layer.
        let full = ObsBatch::new(
            obs.robot.clone(),
            {
                let mut s = Vec::new();
                for b in 0..16 {
                    s.extend_from_slice(&obs.spatial[b * obs.slots * width..(b + 1) * obs.slots * width]);
                    s.resize(s.len() + (60 - obs.slots) * width, PAD);
                }
                s
            },
            obs.detected.clone(),
            60,
            width,
        );
        let ht = Tensor::<2>::zeros([16, cfg.hidden], &dev);
        let mt = Tensor::<1>::ones([16], &dev);
        let dense = time(5, || net.forward_dense(&full, ht.clone(), mt.clone()).value.into_data());
        let dense_gflop = cfg.flops_per_step_dense(16) as f64 / 1e9;

        // PPO minibatch: 8 envs × 30 steps, forward + backward.
        let net_ad = cfg.init(0, &ad);
        let steps: Vec<ObsBatch> = (0..30).map(|_| batch(8, n, width, &mut rng)).collect();
        let seq = ObsBatch::concat(&steps);
        let actions = Tensor::<2>::from_data(TensorData::new(vec![0.1f32; 240 * 2], [240, 2]), &ad);
        let masks = Tensor::<1>::from_data(TensorData::new(vec![1.0f32; 240], [240]), &ad);
        let fwd_only = time(3, || {
            let out = net_ad.forward_sequence(&seq, Tensor::zeros([8, cfg.hidden], &ad), masks.clone());
            out.value.into_data()
        });
        let train = time(3, || {
            let out = net_ad.forward_sequence(&seq, Tensor::zeros([8, cfg.hidden], &ad), masks.clone());
            let lp = log_prob(actions.clone(), out.mean, net_ad.log_std());
            let loss = out.value.square().mean() - lp.mean();
            let mut grads = GradientsParams::from_grads(loss.backward(), &net_ad);
            global_grad_norm_clip(&net_ad, &mut grads, 0.5)
        });
        println!(
            "{name:>5}: {:>9} params | act B=16: {:7.3} ms ({gflop:.4} GFLOP, {:.1} GFLOP/s); all-60-slot {:7.1} ms ({dense_gflop:.3} GFLOP) | PPO minibatch 8x30: forward {:7.1} ms, forward+backward+clip {:7.1} ms",
            cfg.num_params(),
            act * 1e3,
            gflop / act,
            dense * 1e3,
            fwd_only * 1e3,
            train * 1e3
        );
    }
}
