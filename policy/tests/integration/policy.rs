//! Port checks of spec §15 for the network, distribution, clipping and weight bytes.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use crowdnav_env::Observation;
use crowdnav_policy::init::InitRng;
use crowdnav_policy::*;
use rand::SeedableRng;

fn dev() -> Device {
    Device::flex()
}

fn vec1(t: Tensor<1>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

fn vec2(t: Tensor<2>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

fn t1(v: Vec<f32>, d: &Device) -> Tensor<1> {
    let n = v.len();
    Tensor::<1>::from_data(TensorData::new(v, [n]), d)
}

fn t2(v: Vec<f32>, shape: [usize; 2], d: &Device) -> Tensor<2> {
    Tensor::<2>::from_data(TensorData::new(v, shape), d)
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

/// A random 60-slot observation batch shaped like the env's: `detected[b]` visible rows of
/// plausible offsets (and, for D = 42, covariances), padding rows all 30.0. `detected = 1` with
/// `visible = 0` gives the all-30 dummy slot.
fn padded_batch(detected: &[usize], width: usize, seed: u64) -> ObsBatch {
    let mut rng = InitRng::new(seed);
    let slots = 60;
    let mut robot = Vec::new();
    let mut spatial = Vec::new();
    for (b, &n) in detected.iter().enumerate() {
        robot.extend([rng.uniform(-4.0, 4.0), rng.uniform(-4.0, 4.0), rng.uniform(15.0, 95.0), rng.uniform(5.0, 60.0), 1.0]);
        robot.extend([rng.uniform(15.0, 95.0), rng.uniform(5.0, 60.0), 4.1667, rng.uniform(0.0, std::f64::consts::TAU)]);
        let dummy = b == 0 && n == 1; // first env: nobody visible
        for j in 0..slots {
            for k in 0..width {
                let v = if j >= n || dummy {
                    30.0
                } else if width == 42 && (18..42).contains(&k) {
                    rng.uniform(0.0, 2.0)
                } else {
                    rng.uniform(-15.0, 15.0)
                };
                spatial.push(v);
            }
        }
    }
    let robot = robot.into_iter().map(|x| x as f32).collect();
    let spatial = spatial.into_iter().map(|x| x as f32).collect();
    ObsBatch::new(robot, spatial, detected.to_vec(), slots, width)
}

fn random_h(b: usize, hidden: usize, seed: u64, d: &Device) -> Tensor<2> {
    let mut rng = InitRng::new(seed);
    t2((0..b * hidden).map(|_| rng.uniform(-1.0, 1.0) as f32).collect(), [b, hidden], d)
}

fn outputs(o: PolicyOutput) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    (vec1(o.value), vec2(o.mean), vec2(o.hidden))
}

#[test]
fn parameter_counts_match_spec() {
    let d = dev();
    for (width, state_dict, trained) in [(42, 2_506_375, 2_505_861), (14, 2_502_791, 2_502_277), (2, 2_501_255, 2_500_741)] {
        let cfg = PolicyConfig::paper(width);
        let net = cfg.init_zeros(&d);
        assert_eq!(net.num_params(), trained, "D = {width}");
        assert_eq!(cfg.num_params(), trained, "formula, D = {width}");
        assert_eq!(trained + DEAD_LAYER_PARAMS, state_dict, "D = {width}");
        let fast = PolicyConfig::fast(width);
        assert_eq!(fast.init_zeros(&d).num_params(), fast.num_params());
        assert!(fast.num_params() * 5 < trained, "fast has {} parameters", fast.num_params());
    }
}

#[test]
fn fast_config_is_ten_times_cheaper() {
    let detected = [4usize; 16];
    for width in [2, 14, 42] {
        let (p, f) = (PolicyConfig::paper(width), PolicyConfig::fast(width));
        let ratio = p.flops_per_step(&detected) as f64 / f.flops_per_step(&detected) as f64;
        assert!(ratio >= 10.0, "D = {width}: ratio {ratio}");
        // The authors' all-60-slot cost (spec §12: ≈ 0.255 GFLOP per env).
        let dense = p.flops_per_step_dense(1) as f64;
        assert!((dense / 0.255e9 - 1.0).abs() < 0.02, "dense {dense}");
    }
}

#[test]
fn packed_computation_equals_padded_one() {
    let d = dev();
    let detected = [1usize, 3, 7, 2, 5, 1];
    for (cfg, width) in [(PolicyConfig::paper(42), 42), (PolicyConfig::fast(14), 14), (PolicyConfig::paper(2), 2)] {
        let net = cfg.init(11, &d);
        let full = padded_batch(&detected, width, 3);
        let packed = full.packed();
        assert_eq!(packed.slots, 7);
        let h = random_h(detected.len(), 128, 4, &d);
        let m = t1(vec![1.0, 0.0, 1.0, 1.0, 0.0, 1.0], &d);
        let reference = outputs(net.forward_dense(&full, h.clone(), m.clone()));
        let fast = outputs(net.forward(&packed, h, m));
        for (a, b) in [(&reference.0, &fast.0), (&reference.1, &fast.1), (&reference.2, &fast.2)] {
            assert!(a.iter().all(|x| x.is_finite()));
            let diff = max_abs_diff(a, b);
            assert!(diff < 1e-5, "D = {width}: packed vs padded differ by {diff}");
        }
    }
}

#[test]
fn fused_linear_pairs_give_the_same_outputs_and_gradients() {
    let ad = dev().autodiff();
    let detected = [1usize, 3, 7, 2, 5, 1];
    for (cfg, width) in [(PolicyConfig::paper(42), 42), (PolicyConfig::fast(14), 14)] {
        let net = cfg.init(11, &ad);
        let obs = padded_batch(&detected, width, 3).packed();
        let h = random_h(detected.len(), 128, 4, &ad);
        let m = t1(vec![1.0, 0.0, 1.0, 1.0, 0.0, 1.0], &ad);
        // Each pass on its own fork, so that the two backward passes walk separate graphs.
        let run = |fused: bool| {
            let net = net.clone().fork(&ad);
            let o = if fused { net.forward_sequence_fused(&obs, h.clone(), m.clone()) } else { net.forward_sequence(&obs, h.clone(), m.clone()) };
            let out = (vec1(o.value.clone()), vec2(o.mean.clone()), vec2(o.hidden.clone()));
            let loss = o.value.sum() + o.mean.sum() + o.hidden.sum();
            let grads = GradientsParams::from_grads(loss.backward(), &net);
            let mha = &net.multihead_attn;
            let g = [&net.q_linear.weight, &mha.query.weight, &mha.value.weight, &mha.output.weight, &net.spatial_linear.weight, &net.spatial_embed_0.weight];
            let mut weights: Vec<Vec<f32>> = g.iter().map(|p| vec2(grads.get::<2>(p.id).expect("a gradient"))).collect();
            // Not the key biases: softmax ignores a shift shared by all keys, so their gradient is 0.
            let b = [&net.q_linear.bias, &mha.value.bias, &mha.output.bias];
            weights.extend(b.iter().map(|p| vec1(grads.get::<1>(p.as_ref().unwrap().id).expect("a gradient"))));
            (out, weights)
        };
        let ((a, ga), (b, gb)) = (run(false), run(true));
        for (x, y) in [(&a.0, &b.0), (&a.1, &b.1), (&a.2, &b.2)] {
            let diff = max_abs_diff(x, y);
            assert!(diff < 1e-5, "D = {width}: fused outputs differ by {diff}");
        }
        for (k, (x, y)) in ga.iter().zip(&gb).enumerate() {
            let scale = x.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let diff = max_abs_diff(x, y);
            assert!(scale > 0.0 && diff <= 1e-4 * scale, "D = {width}, gradient {k}: differs by {diff} (largest entry {scale})");
        }
    }
}

#[test]
fn an_acting_policy_with_folded_pairs_acts_as_its_network_does() {
    let d = dev();
    let detected = [1usize, 3, 7, 2, 5, 1];
    for (cfg, width) in [(PolicyConfig::paper(42), 42), (PolicyConfig::fast(14), 14)] {
        let net = cfg.init(11, &d);
        let obs = padded_batch(&detected, width, 3).packed();
        let h = vec2(random_h(detected.len(), 128, 4, &d));
        let m = [1.0, 0.0, 1.0, 1.0, 0.0, 1.0];
        let plain = net.act(&obs, &h, &m, &d);
        assert_eq!(ActingPolicy::new(net.clone(), false).act(&obs, &h, &m, &d), plain, "D = {width}: unfolded acting is the network's own");
        let folded = ActingPolicy::new(net, true).act(&obs, &h, &m, &d);
        for (what, x, y) in [("values", &plain.value, &folded.value), ("means", &plain.mean, &folded.mean), ("states", &plain.hidden, &folded.hidden)] {
            let diff = max_abs_diff(x, y);
            assert!(diff < 1e-5, "D = {width}: folded {what} differ by {diff}");
            assert!(x.iter().any(|v| v.abs() > 1e-3), "D = {width}: {what} are all near 0, so the comparison says nothing");
        }
    }
}

#[test]
fn score_scale_is_fixed_by_config_not_tensor_size() {
    let d = dev();
    assert_eq!(PolicyConfig::paper(42).rh_score_scale(), 7.5);
    assert_eq!(PolicyConfig::fast(42).rh_score_scale(), 7.5);
    let net = PolicyConfig::paper(14).init(5, &d);
    assert_eq!(net.rh_score_scale, 7.5);
    let detected = [4usize, 2, 6];
    let full = padded_batch(&detected, 14, 8);
    let h = random_h(3, 128, 9, &d);
    let m = t1(vec![1.0; 3], &d);
    // Dense over 60 slots vs dense over 6 slots: the same, because the scale stays 60/√64.
    let a = outputs(net.forward_dense(&full, h.clone(), m.clone()));
    let b = outputs(net.forward_dense(&full.packed(), h.clone(), m.clone()));
    assert!(max_abs_diff(&a.1, &b.1) < 1e-5 && max_abs_diff(&a.0, &b.0) < 1e-5);
    // A different constant changes the result, so the test above can fail.
    let mut scaled = net.clone();
    scaled.rh_score_scale = 6.0 / 8.0;
    let c = outputs(scaled.forward(&full.packed(), h, m));
    let diff = max_abs_diff(&a.2, &c.2);
    assert!(diff > 1e-4, "score scale has no effect on the GRU state ({diff})");
}

#[test]
fn gru_cell_matches_hand_computation() {
    let d = dev();
    // Gate rows r, z, n (H = 2, input 3); expected values worked out with the PyTorch formulas.
    let w_ih = vec![0.1, -0.2, 0.3, 0.0, 0.5, -0.1, 0.2, 0.2, 0.2, -0.3, 0.1, 0.4, 0.6, -0.5, 0.0, 0.1, 0.3, -0.2];
    let w_hh = vec![0.2, -0.1, 0.0, 0.3, -0.4, 0.1, 0.5, 0.2, 0.3, -0.6, 0.1, 0.1];
    let cell = GruCell {
        weight_ih: Param::from_tensor(t2(w_ih, [6, 3], &d)),
        weight_hh: Param::from_tensor(t2(w_hh, [6, 2], &d)),
        bias_ih: Param::from_tensor(t1(vec![0.01, -0.02, 0.03, 0.04, -0.05, 0.06], &d)),
        bias_hh: Param::from_tensor(t1(vec![0.1, 0.0, -0.1, 0.2, 0.05, -0.3], &d)),
    };
    let h = vec2(cell.forward(t2(vec![1.0, -2.0, 0.5], [1, 3], &d), t2(vec![0.3, -0.7], [1, 2], &d)));
    let expected = [0.688_815_97, -0.621_543_6];
    assert!(max_abs_diff(&h, &expected) < 1e-6, "{h:?}");
}

#[test]
fn mask_zero_resets_the_state() {
    let d = dev();
    let net = PolicyConfig::fast(42).init(1, &d);
    let obs = padded_batch(&[3, 1], 42, 2).packed();
    let h = random_h(2, 128, 3, &d);
    let reset = outputs(net.forward(&obs, h.clone(), t1(vec![0.0, 0.0], &d)));
    let zero = outputs(net.forward(&obs, Tensor::zeros([2, 128], &d), t1(vec![1.0, 1.0], &d)));
    let kept = outputs(net.forward(&obs, h, t1(vec![1.0, 1.0], &d)));
    assert_eq!(reset, zero);
    assert!(max_abs_diff(&reset.2, &kept.2) > 1e-3);
}

#[test]
fn forward_sequence_equals_single_steps() {
    let d = dev();
    let net = PolicyConfig::fast(14).init(2, &d);
    let (t_len, b) = (4, 3);
    let steps: Vec<ObsBatch> = (0..t_len).map(|t| padded_batch(&[1 + t, 3, 2 + 2 * t], 14, 10 + t as u64).packed()).collect();
    let masks = [1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0];
    let h0 = random_h(b, 128, 5, &d);
    let seq = net.forward_sequence(&ObsBatch::concat(&steps), h0.clone(), t1(masks.to_vec(), &d));
    let (values, means, h_last) = outputs(seq);
    let mut h = h0;
    for t in 0..t_len {
        let out = net.forward(&steps[t], h, t1(masks[t * b..(t + 1) * b].to_vec(), &d));
        let (v, m, _) = outputs(out.clone());
        assert!(max_abs_diff(&v, &values[t * b..(t + 1) * b]) < 1e-5);
        assert!(max_abs_diff(&m, &means[t * b * 2..(t + 1) * b * 2]) < 1e-5);
        h = out.hidden;
    }
    assert!(max_abs_diff(&vec2(h), &h_last) < 1e-5);
}

#[test]
fn log_prob_and_entropy_match_hand_values() {
    let d = dev();
    let ent = vec1(entropy(t1(vec![0.0, 0.0], &d)))[0];
    assert!((ent - 1.418_938_5).abs() < 1e-6, "{ent}");
    let ent = vec1(entropy(t1(vec![0.5, -0.3], &d)))[0];
    assert!((ent - 1.518_938_5).abs() < 1e-6, "{ent}");
    let net = PolicyConfig::fast(2).init(0, &d);
    assert_eq!(vec1(net.log_std()), vec![0.0, 0.0]);

    let lp = vec1(log_prob(t2(vec![0.5, -1.0, 0.1, 0.2], [2, 2], &d), t2(vec![0.1, 0.2, 0.1, 0.2], [2, 2], &d), t1(vec![0.0, 0.0], &d)));
    assert!((lp[0] - (-2.637_877)).abs() < 1e-5 && (lp[1] - (-1.837_877)).abs() < 1e-5, "{lp:?}");
    let lp = vec1(log_prob(t2(vec![0.5, -1.0], [1, 2], &d), t2(vec![0.1, 0.2], [1, 2], &d), t1(vec![0.5, -0.3], &d)));
    assert!((lp[0] - (-3.379_233)).abs() < 1e-5, "{lp:?}");
    let lps = log_prob_slice(&[0.5, -1.0], &[0.1, 0.2], &[0.5, -0.3]);
    assert!((lps[0] - lp[0]).abs() < 1e-5);
}

#[test]
fn sampling_has_the_right_moments() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let n = 20_000;
    let mean: Vec<f32> = (0..n).flat_map(|_| [0.3f32, -0.5]).collect();
    let a = sample(&mean, &[0.0, (0.5f32).ln()], &mut rng);
    for (k, (mu, sigma)) in [(0.3f64, 1.0f64), (-0.5, 0.5)].into_iter().enumerate() {
        let xs: Vec<f64> = a.iter().skip(k).step_by(2).map(|&x| x as f64).collect();
        let m = xs.iter().sum::<f64>() / n as f64;
        let s = (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt();
        assert!((m - mu).abs() < 0.03 && (s / sigma - 1.0).abs() < 0.03, "dim {k}: mean {m}, std {s}");
    }
}

/// Two parameters with gradients set by the loss Σ w₁c₁ + Σ w₂c₂ (so ∇ = c).
#[derive(Module, Debug)]
struct TwoParams {
    w1: Param<Tensor<1>>,
    w2: Param<Tensor<2>>,
}

fn two_param_grads(c1: Vec<f32>, c2: Vec<f32>) -> (TwoParams, GradientsParams) {
    let d = dev().autodiff();
    let m = TwoParams { w1: Param::from_tensor(t1(vec![0.0; 3], &d)), w2: Param::from_tensor(t2(vec![0.0; 4], [2, 2], &d)) };
    let loss = (m.w1.val() * t1(c1, &d)).sum() + (m.w2.val() * t2(c2, [2, 2], &d)).sum();
    let grads = GradientsParams::from_grads(loss.backward(), &m);
    (m, grads)
}

#[test]
fn global_grad_clip_follows_pytorch() {
    // ‖(1,2,2)‖² + ‖(0,0,4,0)‖² = 25: global norm 5, per-tensor norms 3 and 4.
    let (m, mut grads) = two_param_grads(vec![1.0, 2.0, 2.0], vec![0.0, 0.0, 4.0, 0.0]);
    let total = global_grad_norm_clip(&m, &mut grads, 0.5);
    assert!((total - 5.0).abs() < 1e-6);
    let s = 0.5 / (5.0 + 1e-6);
    let g1 = vec1(grads.get::<1>(m.w1.id).unwrap());
    let g2 = vec2(grads.get::<2>(m.w2.id).unwrap());
    assert!(max_abs_diff(&g1, &[s, 2.0 * s, 2.0 * s]) < 1e-7, "{g1:?}");
    assert!(max_abs_diff(&g2, &[0.0, 0.0, 4.0 * s, 0.0]) < 1e-7, "{g2:?}");
    assert!((global_grad_norm(&m, &grads) - 0.5).abs() < 1e-6);
    // Below the threshold nothing changes.
    let (m, mut grads) = two_param_grads(vec![1.0, 2.0, 2.0], vec![0.0, 0.0, 4.0, 0.0]);
    global_grad_norm_clip(&m, &mut grads, 10.0);
    assert_eq!(vec1(grads.get::<1>(m.w1.id).unwrap()), vec![1.0, 2.0, 2.0]);
}

#[test]
fn learner_backward_reaches_every_parameter() {
    let d = dev().autodiff();
    let net = PolicyConfig::fast(42).init(3, &d);
    let obs = ObsBatch::concat(&[padded_batch(&[2, 1], 42, 1).packed(), padded_batch(&[4, 3], 42, 2).packed()]);
    let out = net.forward_sequence(&obs, Tensor::zeros([2, 128], &d), t1(vec![1.0, 1.0, 0.0, 1.0], &d));
    let actions = t2(vec![0.3, -0.2, 1.5, 0.0, -0.7, 0.4, 0.1, 0.9], [4, 2], &d);
    let lp = log_prob(actions, out.mean, net.log_std());
    let loss = out.value.square().mean() - lp.mean();
    let mut grads = GradientsParams::from_grads(loss.backward(), &net);
    struct Count(usize);
    impl ModuleVisitor for Count {
        fn visit_float<const D: usize>(&mut self, _: &Param<Tensor<D>>) {
            self.0 += 1;
        }
    }
    let mut count = Count(0);
    net.visit(&mut count);
    assert_eq!(grads.len(), count.0, "some parameters get no gradient");
    let total = global_grad_norm_clip(&net, &mut grads, 1e-3);
    assert!(total > 1e-3);
    assert!((global_grad_norm(&net, &grads) - 1e-3).abs() < 1e-6);
}

/// Every float parameter's values, in visit order.
fn param_values(net: &PolicyNet) -> Vec<Vec<f32>> {
    struct Collect(Vec<Vec<f32>>);
    impl ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            self.0.push(p.val().into_data().try_into_vec::<f32>().unwrap());
        }
    }
    let mut c = Collect(Vec::new());
    net.visit(&mut c);
    c.0
}

#[test]
fn weight_bytes_round_trip_bit_exact() {
    let d = dev();
    let cfg = PolicyConfig::fast(42);
    let net = cfg.init(21, &d);
    let bytes = to_bytes(&net).unwrap();
    let back = from_bytes(&cfg, &bytes, &d).unwrap();
    let (a, b) = (param_values(&net), param_values(&back));
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert!(x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits()));
    }
    let obs = padded_batch(&[2, 5], 42, 4).packed();
    let h = random_h(2, 128, 1, &d);
    let m = t1(vec![1.0, 1.0], &d);
    assert_eq!(outputs(net.forward(&obs, h.clone(), m.clone())), outputs(back.forward(&obs, h, m)));

    let path = std::env::temp_dir().join(format!("crowdnav-policy-{}.bpk", std::process::id()));
    save_file(&net, &path).unwrap();
    let from_file = load_file(&cfg, &path, &d).unwrap();
    std::fs::remove_file(&path).ok();
    assert_eq!(param_values(&from_file), a);

    // Parameter ids survive (the learner's Adam state is keyed by them), and the weights load
    // onto an autodiff device as trainable parameters.
    assert_eq!(back.log_std.id, net.log_std.id);
    let ad = d.clone().autodiff();
    let trainable = from_bytes(&cfg, &bytes, &ad).unwrap();
    let out = trainable.forward(&obs, Tensor::zeros([2, 128], &ad), t1(vec![1.0, 1.0], &ad));
    let grads = GradientsParams::from_grads(out.value.sum().backward(), &trainable);
    assert!(grads.get::<2>(trainable.critic_linear.weight.id).is_some());

    assert!(from_bytes(&cfg, &bytes[..bytes.len() / 2], &d).is_err(), "truncated bytes accepted");
    assert!(from_bytes(&PolicyConfig::fast(14), &bytes, &d).is_err(), "wrong shapes accepted");
}

#[test]
fn initialisation_is_seeded_and_orthogonal() {
    let d = dev();
    let cfg = PolicyConfig::fast(14);
    assert_eq!(param_values(&cfg.init(4, &d)), param_values(&cfg.init(4, &d)));
    assert_ne!(param_values(&cfg.init(4, &d)), param_values(&cfg.init(5, &d)));
    let net = PolicyConfig::paper(14).init(4, &d);
    // R1: PyTorch [256, 9] with orthonormal columns × √2 ⇔ burn's [9, 256] has W Wᵀ = 2 I.
    let w = net.robot_linear.weight.val();
    let gram = vec2(w.clone().matmul(w.transpose()));
    let eye2: Vec<f32> = (0..81).map(|i| if i % 10 == 0 { 2.0 } else { 0.0 }).collect();
    assert!(max_abs_diff(&gram, &eye2) < 1e-4);
    // GRU weight_ih [384, 128]: orthonormal columns on the stacked matrix.
    let w = net.gru.weight_ih.val();
    let gram = vec2(w.clone().transpose().matmul(w));
    let eye: Vec<f32> = (0..128 * 128).map(|i| if i % 129 == 0 { 1.0 } else { 0.0 }).collect();
    assert!(max_abs_diff(&gram, &eye) < 1e-4);
    // Default-initialised S1 stays inside U(±1/√D); M1 bias and the MHA in-projection bias are 0.
    let bound = 1.0 / (14f32).sqrt();
    assert!(vec2(net.spatial_embed_0.weight.val()).iter().all(|x| x.abs() <= bound));
    assert!(vec1(net.fc_mean.bias.as_ref().unwrap().val()).iter().all(|&x| x == 0.0));
    assert!(vec1(net.multihead_attn.query.bias.as_ref().unwrap().val()).iter().all(|&x| x == 0.0));
}

#[test]
fn observations_batch_packed() {
    let width = 2;
    let mk = |visible: usize, first: f32| {
        let mut spatial = vec![30.0f32; 60 * width];
        for j in 0..visible {
            spatial[j * width] = first + j as f32;
            spatial[j * width + 1] = -1.0;
        }
        Observation {
            robot_node: [1.0, 2.0, 1.0, 3.0, 4.0, 4.1667, 0.5],
            temporal_edges: [0.1, 0.2],
            width,
            spatial_edges: spatial,
            visible_mask: (0..60).map(|j| j < visible).collect(),
            visible,
            vehicle_edges: Vec::new(),
            visible_vehicles: 0,
        }
    };
    let (a, b) = (mk(0, 0.0), mk(3, 5.0));
    let batch = ObsBatch::from_observations(&[&a, &b]);
    assert_eq!((batch.batch, batch.slots, batch.detected.clone()), (2, 3, vec![1, 3]));
    assert_eq!(&batch.robot[..9], &[0.1, 0.2, 1.0, 2.0, 1.0, 3.0, 4.0, 4.1667, 0.5]);
    assert_eq!(&batch.spatial[..6], &[30.0; 6]);
    assert_eq!(&batch.spatial[6..], &[5.0, -1.0, 6.0, -1.0, 7.0, -1.0]);
}

#[test]
fn goal_relative_robot_input_sees_only_the_goal_offset() {
    // [vx, vy, px, py, r, gx, gy, v_pref, θ]
    let row = [1.0f32, -0.5, 40.0, 20.0, 1.0, 43.0, 24.0, 4.1667, std::f32::consts::FRAC_PI_2];
    let enc = goal_relative(&row);
    let want = [1.0, -0.5, 3.0, 4.0, 1.0, 0.0, 1.0, 4.1667, 0.5];
    assert!(enc.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-6), "{enc:?}");

    // Moving AV and goal together changes nothing for the goal-relative network, and something
    // for the authors' absolute input (pedestrian rows are relative in both).
    let obs = |shift: f32| {
        let mut r = row;
        for k in [2, 3, 5, 6] {
            r[k] += shift;
        }
        ObsBatch::new(r.to_vec(), vec![2.0, 1.0, 30.0, 30.0], vec![1], 2, 2)
    };
    let hidden = vec![0.0; 128];
    for (relative, invariant) in [(true, true), (false, false)] {
        let net = PolicyConfig::fast(2).with_input_frame(if relative { InputFrame::GoalRelative } else { InputFrame::World }).init(5, &dev());
        let (a, b) = (net.act(&obs(0.0), &hidden, &[1.0], &dev()), net.act(&obs(25.0), &hidden, &[1.0], &dev()));
        assert_eq!(a.mean == b.mean && a.value == b.value, invariant, "goal-relative input = {relative}");
    }
}

/// A 42-wide (UAW) row for a pedestrian at offset `(dx, dy)` with every covariance `cov` (row-major).
fn uaw_row(dx: f32, dy: f32, cov: [f32; 4]) -> Vec<f32> {
    let mut row = vec![dx, dy, 1.0, 0.0, 0.0, 1.0];
    (1..=6).for_each(|k| row.extend([dx + 0.3 * k as f32, dy - 0.1 * k as f32]));
    (0..6).for_each(|_| row.extend(cov));
    row
}

#[test]
fn ego_frame_rotates_offsets_and_covariances_and_keeps_padding() {
    // AV at (40, 20) heading +y (θ = π/2), goal 5 m ahead, driving 2 m/s forward.
    let theta = std::f32::consts::FRAC_PI_2;
    let robot = vec![0.0, 2.0, 40.0, 20.0, 1.0, 40.0, 25.0, 4.1667, theta];
    // A pedestrian 3 m ahead whose uncertainty is long along world x (= the AV's left–right).
    let mut spatial = uaw_row(0.0, 3.0, [4.0, 0.5, 0.5, 1.0]);
    spatial.extend(vec![PAD; 42]);
    let ego = ego_frame(&ObsBatch::new(robot, spatial, vec![1], 2, 42));
    let near = |a: &[f32], b: &[f32]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
    assert!(near(&ego.robot, &[2.0, 0.0, 5.0, 0.0, 1.0, 1.0, 0.0, 4.1667, 0.5]), "{:?}", ego.robot);
    let row = &ego.spatial[..42];
    assert!(near(&row[..6], &[3.0, 0.0, 1.0, 0.0, 0.0, 1.0]), "{row:?}");
    // Step 1 was (0.3, 2.9) in world axes: 2.9 ahead, 0.3 to the right (negative lateral).
    assert!(near(&row[6..8], &[2.9, -0.3]), "{row:?}");
    // x ↦ (y, −x): the variance moves to the lateral axis, the covariance changes sign.
    assert!(near(&row[18..22], &[1.0, -0.5, -0.5, 4.0]), "{row:?}");
    assert_eq!(&ego.spatial[42..], &[PAD; 42][..], "padding rows stay padding");
}

#[test]
fn ego_frame_network_is_invariant_to_rotating_the_world() {
    // The same scene turned about the origin by φ: positions, velocity, heading, pedestrian offsets
    // and covariances all rotate. An ego-frame policy sees one input; the authors' world axes do not.
    let scene = |phi: f32| {
        let (c, s) = (phi.cos(), phi.sin());
        let r = |x: f32, y: f32| [c * x - s * y, s * x + c * y];
        let cov = |[a, b, _, d]: [f32; 4]| {
            let xx = c * c * a - 2.0 * c * s * b + s * s * d;
            let yy = s * s * a + 2.0 * c * s * b + c * c * d;
            let xy = (c * c - s * s) * b + c * s * (a - d);
            [xx, xy, xy, yy]
        };
        let ([vx, vy], [px, py], [gx, gy]) = (r(1.5, 0.5), r(40.0, 20.0), r(48.0, 23.0));
        let robot = vec![vx, vy, px, py, 1.0, gx, gy, 4.1667, 0.3 + phi];
        let mut spatial = Vec::new();
        for (dx, dy) in [(2.0f32, 1.0f32), (-4.0, 6.0)] {
            let mut row = uaw_row(dx, dy, [0.8, 0.2, 0.2, 0.3]);
            for k in [0].into_iter().chain((6..18).step_by(2)) {
                [row[k], row[k + 1]] = r(row[k], row[k + 1]);
            }
            for k in (18..42).step_by(4) {
                let turned = cov([row[k], row[k + 1], row[k + 2], row[k + 3]]);
                row[k..k + 4].copy_from_slice(&turned);
            }
            spatial.extend(row);
        }
        spatial.extend(vec![PAD; 42]);
        ObsBatch::new(robot, spatial, vec![2], 3, 42)
    };
    let hidden = vec![0.0; 128];
    let diff =
        |a: &ActOutput, b: &ActOutput| a.mean.iter().chain(&a.value).zip(b.mean.iter().chain(&b.value)).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    for (ego, invariant) in [(true, true), (false, false)] {
        let net = PolicyConfig::fast(42).with_input_frame(if ego { InputFrame::Ego } else { InputFrame::World }).init(5, &dev());
        let base = net.act(&scene(0.0), &hidden, &[1.0], &dev());
        for phi in [0.7f32, 2.5, -1.9] {
            let d = diff(&base, &net.act(&scene(phi), &hidden, &[1.0], &dev()));
            assert_eq!(d < 1e-4, invariant, "ego input = {ego}, φ = {phi}: max output change {d}");
        }
    }
}
