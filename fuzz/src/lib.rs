//! Shared pieces of the fuzz targets: the admission config they run against, the invariants every
//! admitted rollout must satisfy, and an independent model of what admission should accept.

use std::collections::HashMap;

use crowdnav_proto::{ChunkKey, Integrity, RolloutChunk, Tensor};
use crowdnav_replay::{AdmissionConfig, ReplayStore, Rollout, ValueBounds};

/// Rollout length T: small, so that valid chunks are within the fuzzer's reach.
pub const T: usize = 3;
/// Features per pedestrian row D.
pub const D: usize = 3;
/// Upper bound on the pedestrian slots S.
pub const MAX_SLOTS: usize = 4;
/// GRU width H.
pub const H: usize = 4;
/// Most envs B per chunk.
pub const MAX_ENVS: usize = 4;
/// Largest chunk admitted: a full valid chunk of the sizes above is ~3 KB, so big episode lists
/// and padding reach the limit.
pub const MAX_CHUNK_BYTES: usize = 8192;
/// The async-mode lag the targets run with (sync mode is lag 0, a special case).
pub const MAX_POLICY_LAG: u64 = 1;
/// The run key in the signed half of the inputs.
pub fn key() -> ChunkKey {
    ChunkKey::new(Integrity::Sha256, b"crowdnav fuzz run key")
}

/// The learner's admission config (learner/src/run.rs) with small shapes.
pub fn config(signed: bool) -> AdmissionConfig {
    AdmissionConfig {
        steps: T,
        spatial_width: D,
        max_slots: MAX_SLOTS,
        hidden: H,
        max_chunk_bytes: MAX_CHUNK_BYTES,
        max_policy_lag: MAX_POLICY_LAG,
        max_envs: MAX_ENVS,
        capacity: 8,
        chunk_key: signed.then(key),
        bounds: bounds(),
    }
}

/// The bounds of the default env (the learner's, for the paper's reward constants).
pub fn bounds() -> ValueBounds {
    ValueBounds::of(&crowdnav_env::EnvConfig::default())
}

fn all_finite(name: &str, v: &[f32], bound: f32) {
    assert!(v.iter().all(|x| x.is_finite()), "admitted a non-finite value in `{name}`");
    assert!(v.iter().all(|x| x.abs() <= bound), "admitted a value of `{name}` beyond ±{bound}");
}

/// Everything a stored rollout must satisfy, whatever the bytes were.
pub fn check_rollout(r: &Rollout, learner_version: u64) {
    let (t, b, s) = (r.steps, r.envs, r.slots);
    assert_eq!(t, T, "steps");
    assert!((1..=MAX_ENVS).contains(&b), "envs {b}");
    assert!((1..=MAX_SLOTS).contains(&s), "slots {s}");
    assert!((1..=128).contains(&r.actor_id.len()), "actor id of {} bytes", r.actor_id.len());
    assert!(r.policy_version <= learner_version, "a chunk from the future is stored");
    assert!(learner_version - r.policy_version <= MAX_POLICY_LAG, "a stale chunk is stored");
    let bd = bounds();
    let shapes: [(&str, &[f32], usize, f32); 11] = [
        ("robot", &r.robot, t * b * 9, bd.observation),
        ("spatial", &r.spatial, t * b * s * D, bd.observation),
        ("visible", &r.visible, t * b, f32::MAX),
        ("actions", &r.actions, t * b * 2, bd.policy_output),
        ("log_probs", &r.log_probs, t * b, bd.policy_output),
        ("values", &r.values, t * b, bd.value),
        ("rewards", &r.rewards, t * b, bd.reward),
        ("masks", &r.masks, (t + 1) * b, f32::MAX),
        ("timeouts", &r.timeouts, t * b, f32::MAX),
        ("next_values", &r.next_values, b, bd.value),
        ("hidden", &r.hidden, b * H, bd.hidden),
    ];
    for (name, v, n, bound) in shapes {
        assert_eq!(v.len(), n, "`{name}` has {} values, shape says {n}", v.len());
        all_finite(name, v, bound);
    }
    let counts_ok = |v: &[f32]| v.iter().all(|&n| n >= 1.0 && n <= s as f32 && n.fract() == 0.0);
    assert!(counts_ok(&r.visible), "visible counts outside 1..={s}");
    assert!(r.masks.iter().chain(&r.timeouts).all(|&m| m == 0.0 || m == 1.0), "masks/timeouts not 0/1");
    if let Some(o) = &r.bootstrap {
        assert_eq!(o.robot.len(), b * 9, "bootstrap_robot");
        assert_eq!(o.spatial.len(), b * s * D, "bootstrap_spatial");
        assert_eq!(o.visible.len(), b, "bootstrap_visible");
        all_finite("bootstrap_robot", &o.robot, bd.observation);
        all_finite("bootstrap_spatial", &o.spatial, bd.observation);
        all_finite("bootstrap_visible", &o.visible, f32::MAX);
        assert!(counts_ok(&o.visible), "bootstrap visible counts outside 1..={s}");
    }
}

/// Takes a batch of `min_envs` and checks it (and that the store's answer is consistent).
pub fn take_and_check(store: &mut ReplayStore, min_envs: usize) {
    let waiting = store.envs_waiting();
    let before = store.len();
    match store.take_batch(min_envs) {
        None => {
            assert!(waiting < min_envs, "no batch with {waiting} envs waiting for {min_envs}");
            assert_eq!(store.len(), before, "a refused batch took chunks");
        }
        Some(batch) => {
            assert!(waiting >= min_envs, "a batch of {min_envs} from {waiting} envs");
            let envs: usize = batch.iter().map(|r| r.envs).sum();
            assert!(envs >= min_envs, "batch holds {envs} envs, asked for {min_envs}");
            assert_eq!(store.len() + batch.len(), before, "chunks lost or duplicated by take_batch");
            for r in &batch {
                check_rollout(r, store.version());
            }
        }
    }
}

/// What the store knows of an actor (a model of `ReplayStore`'s private bookkeeping).
#[derive(Debug, Clone, Copy)]
pub struct SenderModel {
    pub incarnation: u64,
    pub last_sequence: u64,
}

/// An independent statement of the admission rules (replay/src/lib.rs docs): whether `c`, sent as
/// `encoded`, must be admitted by a store at `version` with `senders`. Updates `senders` on accept.
/// The MAC covers the bytes as sent (its own field cut out), not a re-encoding of `c`: a
/// non-canonical encoding of a signed chunk is not signed.
pub fn expect_admit(c: &RolloutChunk, encoded: &[u8], signed: bool, version: u64, senders: &mut HashMap<String, SenderModel>) -> bool {
    if encoded.len() > MAX_CHUNK_BYTES {
        return false;
    }
    if signed && !crowdnav_proto::verify_encoded(encoded, &key()) {
        return false;
    }
    let (t, b) = (c.steps as usize, c.envs as usize);
    if t != T || b == 0 || b > MAX_ENVS || c.actor_id.is_empty() || c.actor_id.len() > 128 {
        return false;
    }
    let Some(s) = c.spatial.as_ref().and_then(|sp| match sp.shape.as_slice() {
        &[tt, bb, s, d] if tt as usize == t && bb as usize == b && d as usize == D && (1..=MAX_SLOTS).contains(&(s as usize)) => Some(s as usize),
        _ => None,
    }) else {
        return false;
    };
    // Exact shape, data of exactly that many f32, all finite.
    let values = |x: &Option<Tensor>, shape: &[usize]| -> Option<Vec<f32>> {
        let x = x.as_ref()?;
        let dims: Vec<usize> = x.shape.iter().map(|&d| d as usize).collect();
        if dims != shape || x.data.len() != 4 * shape.iter().product::<usize>() {
            return None;
        }
        let v: Vec<f32> = x.data.chunks_exact(4).map(|q| f32::from_le_bytes([q[0], q[1], q[2], q[3]])).collect();
        v.iter().all(|f| f.is_finite()).then_some(v)
    };
    let bd = bounds();
    let plain: [(&Option<Tensor>, Vec<usize>, f32); 8] = [
        (&c.robot, vec![t, b, 9], bd.observation),
        (&c.spatial, vec![t, b, s, D], bd.observation),
        (&c.actions, vec![t, b, 2], bd.policy_output),
        (&c.log_probs, vec![t, b], bd.policy_output),
        (&c.values, vec![t, b], bd.value),
        (&c.rewards, vec![t, b], bd.reward),
        (&c.next_values, vec![b], bd.value),
        (&c.hidden, vec![b, H], bd.hidden),
    ];
    let within = |v: Vec<f32>, bound: f32| v.iter().all(|x| x.abs() <= bound);
    if plain.iter().any(|(x, shape, bound)| !values(x, shape).is_some_and(|v| within(v, *bound))) {
        return false;
    }
    let count_ok = |n: f32| n >= 1.0 && n <= s as f32 && n.fract() == 0.0;
    let binary = |m: f32| m == 0.0 || m == 1.0;
    let Some(visible) = values(&c.visible, &[t, b]) else { return false };
    let Some(masks) = values(&c.masks, &[t + 1, b]) else { return false };
    let Some(timeouts) = values(&c.timeouts, &[t, b]) else { return false };
    if !visible.into_iter().all(count_ok) || !masks.into_iter().chain(timeouts).all(binary) {
        return false;
    }
    match (&c.bootstrap_robot, &c.bootstrap_spatial, &c.bootstrap_visible) {
        (None, None, None) => {}
        (robot, spatial, visible) => {
            let obs = |x, shape: &[usize]| values(x, shape).is_some_and(|v| within(v, bd.observation));
            if !obs(robot, &[b, 9]) || !obs(spatial, &[b, s, D]) {
                return false;
            }
            match values(visible, &[b]) {
                Some(v) if v.iter().all(|&n| count_ok(n)) => {}
                _ => return false,
            }
        }
    }
    let outcomes = ["success", "collision", "vehicle_collision", "timeout"];
    let episode_ok = |e: &crowdnav_proto::EpisodeStats| {
        let n = e.steps as f32;
        outcomes.contains(&e.outcome.as_str())
            && (1..=crowdnav_env::MAX_EPISODE_FRAMES as u32).contains(&e.steps)
            && e.episode_return.abs() <= bd.reward * n
            && (0.0..=bd.stride * n * 1.001).contains(&e.path_length_m)
            && e.intrusion_steps <= e.steps
    };
    if !c.episodes.iter().all(episode_ok) {
        return false;
    }
    if c.policy_version > version || version - c.policy_version > MAX_POLICY_LAG {
        return false;
    }
    let accept = match senders.get(&c.actor_id) {
        None => true,
        Some(k) => c.incarnation > k.incarnation || (c.incarnation == k.incarnation && c.sequence > k.last_sequence),
    };
    if accept {
        senders.insert(c.actor_id.clone(), SenderModel { incarnation: c.incarnation, last_sequence: c.sequence });
    }
    accept
}
