//! A synthetic actor chunk for tests and benchmarks: what an actor sends, without an env.

use burn::tensor::Device;
use crowdnav_env::ROBOT_WIDTH;
use crowdnav_policy::{ObsBatch, PolicyConfig, PolicyNet, log_prob_slice};
use crowdnav_replay::Rollout;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::ppo::PpoConfig;

/// A chunk of `envs` envs and `PpoConfig::default().steps` steps that `model` really collected
/// on random observations (1 to `slots` visible pedestrians), with two episode ends, a time-out
/// and the bootstrap observation: what an actor sends, without an env.
pub fn recorded_chunk(model: &PolicyNet, pc: &PolicyConfig, version: u64, seed: u64, envs: usize, slots: usize) -> Rollout {
    let (t_len, b, d) = (PpoConfig::default().steps, envs, pc.spatial_width);
    let dev = Device::flex();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let log_std = model.log_std().into_data().try_into_vec::<f32>().expect("f32");
    let mut r = Rollout {
        actor_id: "test".into(),
        incarnation: 1,
        sequence: seed,
        policy_version: version,
        steps: t_len,
        envs: b,
        slots,
        hidden: vec![0.0; b * pc.hidden],
        ..Default::default()
    };
    let mut h = r.hidden.clone();
    let mut m = vec![1.0f32; b];
    for t in 0..=t_len {
        let robot: Vec<f32> = (0..b * ROBOT_WIDTH).map(|_| rng.random_range(-3.0..3.0)).collect();
        let spatial: Vec<f32> = (0..b * slots * d).map(|_| rng.random_range(-3.0..3.0)).collect();
        let visible: Vec<f32> = (0..b).map(|_| rng.random_range(1..=slots) as f32).collect();
        let obs = ObsBatch::new(robot.clone(), spatial.clone(), visible.iter().map(|&n| n as usize).collect(), slots, d);
        let out = model.act(&obs, &h, &m, &dev);
        r.masks.extend_from_slice(&m);
        if t == t_len {
            r.next_values = out.value;
            r.bootstrap = Some(crowdnav_replay::BootstrapObs { robot, spatial, visible });
            break;
        }
        let a = crowdnav_policy::sample(&out.mean, &log_std, &mut rng);
        r.log_probs.extend(log_prob_slice(&a, &out.mean, &log_std));
        r.actions.extend_from_slice(&a);
        r.values.extend_from_slice(&out.value);
        r.robot.extend(robot);
        r.spatial.extend(spatial);
        r.visible.extend(visible);
        r.rewards.extend((0..b).map(|_| rng.random_range(-1.0f32..1.0)));
        let ends = t == 11 || t == 23;
        r.timeouts.extend((0..b).map(|e| if ends && e == 1 { 1.0 } else { 0.0 }));
        m = (0..b).map(|e| if ends && e != 2 { 0.0 } else { 1.0 }).collect();
        h = out.hidden;
    }
    r
}
