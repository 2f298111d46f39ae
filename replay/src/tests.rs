use crowdnav_proto::{Message, RolloutChunk, Tensor};

use crowdnav_env::EnvConfig;

use super::*;

const T: usize = 3;
const D: usize = 2;
const H: usize = 4;

fn cfg() -> AdmissionConfig {
    AdmissionConfig {
        steps: T,
        spatial_width: D,
        max_slots: 60,
        hidden: H,
        max_chunk_bytes: 1 << 20,
        max_policy_lag: 0,
        max_envs: 16,
        capacity: 4,
        chunk_key: None,
        bounds: ValueBounds::of(&EnvConfig::default()),
    }
}

fn chunk(actor: &str, incarnation: u64, sequence: u64, version: u64, b: usize) -> RolloutChunk {
    chunk_of_width(actor, incarnation, sequence, version, b, D)
}

/// A chunk whose pedestrian rows are `d` wide.
fn chunk_of_width(actor: &str, incarnation: u64, sequence: u64, version: u64, b: usize, d: usize) -> RolloutChunk {
    let s = 2;
    let f = |shape: &[usize], v: f32| Tensor::from_f32(shape, &vec![v; shape.iter().product()]);
    RolloutChunk {
        actor_id: actor.into(),
        incarnation,
        sequence,
        policy_version: version,
        steps: T as u32,
        envs: b as u32,
        robot: Some(f(&[T, b, 9], 0.5)),
        spatial: Some(f(&[T, b, s, d], 1.0)),
        visible: Some(f(&[T, b], 2.0)),
        actions: Some(f(&[T, b, 2], 0.1)),
        log_probs: Some(f(&[T, b], -1.0)),
        values: Some(f(&[T, b], 0.0)),
        rewards: Some(f(&[T, b], 1.0)),
        masks: Some(f(&[T + 1, b], 1.0)),
        timeouts: Some(f(&[T, b], 0.0)),
        next_values: Some(f(&[b], 0.0)),
        hidden: Some(f(&[b, H], 0.0)),
        episodes: vec![],
        mac: Default::default(),
        bootstrap_robot: Some(f(&[b, 9], 0.5)),
        bootstrap_spatial: Some(f(&[b, s, d], 1.0)),
        bootstrap_visible: Some(f(&[b], 1.0)),
    }
}

fn admit(store: &mut ReplayStore, c: &RolloutChunk) -> Result<(), Reject> {
    store.admit_bytes("test", &c.encode_to_vec())
}

#[test]
fn a_good_chunk_is_admitted_decoded_and_batched() {
    let mut s = ReplayStore::new(cfg());
    admit(&mut s, &chunk("a", 1, 0, 0, 2)).unwrap();
    admit(&mut s, &chunk("b", 1, 0, 0, 3)).unwrap();
    assert_eq!(s.envs_waiting(), 5);
    assert!(s.take_batch(6).is_none());
    let batch = s.take_batch(5).unwrap();
    assert_eq!(batch.len(), 2);
    assert_eq!(batch[0].slots, 2);
    assert_eq!(batch[1].spatial.len(), T * 3 * 2 * D);
    assert_eq!(batch[1].bootstrap.as_ref().map(|o| o.spatial.len()), Some(3 * 2 * D));
    let mut without = chunk("c", 1, 0, 0, 1);
    (without.bootstrap_robot, without.bootstrap_spatial, without.bootstrap_visible) = (None, None, None);
    admit(&mut s, &without).unwrap();
    assert_eq!(s.take_batch(1).unwrap()[0].bootstrap, None, "x_T is optional");
    assert_eq!(s.stats().accepted_env_steps, (T * 6) as u64);
    assert!(s.is_empty());
}

#[test]
fn every_kind_of_bad_chunk_is_rejected_and_counted() {
    let mut s = ReplayStore::new(cfg());
    s.set_version(2);
    let good = chunk("a", 1, 0, 2, 2);
    let mut cases: Vec<(RolloutChunk, &str)> = Vec::new();
    let mut c = good.clone();
    c.rewards.as_mut().unwrap().data = Tensor::from_f32(&[T, 2], &[1.0, f32::NAN, 0.0, 0.0, 0.0, 0.0]).data;
    cases.push((c, "non_finite"));
    let mut c = good.clone();
    c.actions = Some(Tensor::from_f32(&[T, 2, 3], &[0.0; T * 6]));
    cases.push((c, "malformed"));
    let mut c = good.clone();
    c.values.as_mut().unwrap().data = vec![0u8; 5].into();
    cases.push((c, "malformed"));
    let mut c = good.clone();
    c.steps = 4;
    cases.push((c, "malformed"));
    let mut c = good.clone();
    c.visible = Some(Tensor::from_f32(&[T, 2], &[3.0; T * 2]));
    cases.push((c, "malformed"));
    let mut c = good.clone();
    c.masks = Some(Tensor::from_f32(&[T + 1, 2], &[0.5; (T + 1) * 2]));
    cases.push((c, "malformed"));
    let mut c = good.clone();
    c.hidden = None;
    cases.push((c, "malformed"));
    let mut c = good.clone();
    c.bootstrap_spatial = None;
    cases.push((c, "malformed"));
    let mut c = good.clone();
    c.bootstrap_robot = Some(Tensor::from_f32(&[3, 9], &[0.0; 27]));
    cases.push((c, "malformed"));
    let mut c = good.clone();
    c.bootstrap_visible = Some(Tensor::from_f32(&[2], &[1.0, 7.0]));
    cases.push((c, "malformed"));
    let mut c = good.clone();
    c.bootstrap_robot = Some(Tensor::from_f32(&[2, 9], &[f32::INFINITY; 18]));
    cases.push((c, "non_finite"));
    // Finite but beyond what the env or the policy produces: the 3e38-reward poisoning.
    let mut c = good.clone();
    c.rewards = Some(Tensor::from_f32(&[T, 2], &[1.0, 3e38, 0.0, 0.0, 0.0, 0.0]));
    cases.push((c, "out_of_range"));
    let mut c = good.clone();
    c.hidden = Some(Tensor::from_f32(&[2, H], &[1.5; 2 * H]));
    cases.push((c, "out_of_range"));
    let mut c = good.clone();
    c.bootstrap_spatial = Some(Tensor::from_f32(&[2, 2, D], &[2e4; 2 * 2 * D]));
    cases.push((c, "out_of_range"));
    let episode = EpisodeStats { scenario: 3, outcome: "success".into(), steps: 40, episode_return: 12.0, path_length_m: 60.0, intrusion_steps: 2 };
    for (bad, kind) in [
        (EpisodeStats { episode_return: 1e9, ..episode.clone() }, "out_of_range"),
        (EpisodeStats { steps: 5000, ..episode.clone() }, "out_of_range"),
        (EpisodeStats { path_length_m: 1e4, ..episode.clone() }, "out_of_range"),
        (EpisodeStats { intrusion_steps: 41, ..episode.clone() }, "out_of_range"),
        (EpisodeStats { outcome: "won".into(), ..episode.clone() }, "malformed"),
    ] {
        let mut c = good.clone();
        c.episodes = vec![episode.clone(), bad];
        cases.push((c, kind));
    }
    cases.push((chunk("a", 1, 0, 1, 2), "stale"));
    cases.push((chunk("a", 1, 0, 3, 2), "future_version"));
    for (c, kind) in &cases {
        let e = admit(&mut s, c).unwrap_err();
        assert_eq!(e.kind(), *kind, "{e}");
    }
    let e = s.admit_bytes("x", &[0xff; 16]).unwrap_err();
    assert_eq!(e.kind(), "malformed");
    let mut small = cfg();
    small.max_chunk_bytes = 100;
    let e = ReplayStore::new(small).admit_bytes("x", &good.encode_to_vec()).unwrap_err();
    assert_eq!(e.kind(), "oversized");
    assert!(s.is_empty(), "nothing bad was stored");
    assert_eq!(s.stats().rejected["malformed"], 11);
    assert_eq!(s.stats().rejected["out_of_range"], 7);
    assert_eq!(s.stats().rejected["non_finite"], 2);
    assert_eq!(s.stats().rejected["stale"], 1);
    let mut good = good;
    good.episodes = vec![episode];
    admit(&mut s, &good).unwrap();
}

#[test]
fn unsigned_or_badly_signed_chunks_are_refused_when_a_key_is_set() {
    use crowdnav_proto::{ChunkKey, Integrity};
    for integrity in Integrity::ALL {
        let key = ChunkKey::new(integrity, b"run key");
        let mut s = ReplayStore::new(AdmissionConfig { chunk_key: Some(key.clone()), ..cfg() });
        let c = chunk("a", 1, 0, 0, 1);
        assert_eq!(admit(&mut s, &c).unwrap_err().kind(), "unauthenticated");
        let mut forged = c.clone();
        crowdnav_proto::sign_chunk(&mut forged, &ChunkKey::new(integrity, b"guessed key"));
        assert_eq!(admit(&mut s, &forged).unwrap_err().kind(), "unauthenticated");
        // The right secret under the other algorithm (an actor with another `integrity`).
        let other = Integrity::ALL.into_iter().find(|&i| i != integrity).unwrap();
        let wrong_algorithm = crowdnav_proto::encode_signed(c.clone(), &ChunkKey::new(other, b"run key"));
        assert_eq!(s.admit_bytes("a", &wrong_algorithm).unwrap_err().kind(), "unauthenticated");
        // Bytes added to a signed chunk, even an unknown field a decoder drops, void the MAC
        // (found by the `rollout_admission` fuzz target: the MAC covers the bytes as sent).
        let mut padded = vec![0xc0, 0x01, 0x05];
        padded.extend(crowdnav_proto::encode_signed(c.clone(), &key));
        assert_eq!(RolloutChunk::decode(padded.as_slice()).unwrap().sequence, c.sequence, "still decodes");
        assert_eq!(s.admit_bytes("a", &padded).unwrap_err().kind(), "unauthenticated");
        // Signed as actors do (tag appended) and as a decoded message re-encoded (tag in place).
        s.admit_bytes("a", &crowdnav_proto::encode_signed(c.clone(), &key)).unwrap();
        let mut signed = chunk("a", 1, 1, 0, 1);
        crowdnav_proto::sign_chunk(&mut signed, &key);
        admit(&mut s, &signed).unwrap();
        assert_eq!(s.stats().rejected["unauthenticated"], 4);
    }
}

#[test]
fn sequences_and_incarnations() {
    let mut s = ReplayStore::new(AdmissionConfig { max_policy_lag: 5, ..cfg() });
    s.set_version(1);
    admit(&mut s, &chunk("a", 7, 0, 1, 1)).unwrap();
    admit(&mut s, &chunk("a", 7, 1, 1, 1)).unwrap();
    assert_eq!(admit(&mut s, &chunk("a", 7, 1, 1, 1)).unwrap_err().kind(), "duplicate");
    // The actor restarts: its queued chunks of the old incarnation go.
    admit(&mut s, &chunk("a", 8, 0, 1, 1)).unwrap();
    assert_eq!(s.len(), 1);
    assert_eq!(admit(&mut s, &chunk("a", 7, 2, 1, 1)).unwrap_err().kind(), "old_incarnation");
    // Other actors are unaffected.
    admit(&mut s, &chunk("b", 1, 0, 1, 1)).unwrap();
    assert_eq!(s.len(), 2);
}

#[test]
fn a_forged_future_incarnation_is_refused_and_cannot_lock_the_real_actor_out() {
    let mut s = ReplayStore::new(AdmissionConfig { max_policy_lag: 5, ..cfg() });
    s.set_version(1);
    let real = crowdnav_proto::new_incarnation();
    admit(&mut s, &chunk("actor-0", real, 0, 1, 1)).unwrap();
    for forged in [u64::MAX, real + 3_600_000_000_000] {
        assert_eq!(admit(&mut s, &chunk("actor-0", forged, 0, 1, 1)).unwrap_err().kind(), "future_incarnation");
    }
    admit(&mut s, &chunk("actor-0", real, 1, 1, 1)).unwrap();
    // A restart of the real actor still replaces it.
    admit(&mut s, &chunk("actor-0", crowdnav_proto::new_incarnation(), 0, 1, 1)).unwrap();
    assert_eq!(s.stats().rejected["future_incarnation"], 2);
}

#[test]
fn advancing_the_version_drops_what_is_now_too_old() {
    let mut s = ReplayStore::new(AdmissionConfig { max_policy_lag: 1, ..cfg() });
    s.set_version(3);
    admit(&mut s, &chunk("a", 1, 0, 2, 1)).unwrap();
    admit(&mut s, &chunk("b", 1, 0, 3, 1)).unwrap();
    s.set_version(4);
    assert_eq!(s.len(), 1);
    assert_eq!(s.stats().dropped_stale, 1);
    for i in 0..3 {
        admit(&mut s, &chunk("c", 1, i, 4, 1)).unwrap();
    }
    assert!(s.is_full());
}

#[test]
fn batches_take_the_newest_version_first() {
    let mut s = ReplayStore::new(AdmissionConfig { max_policy_lag: 2, capacity: 8, ..cfg() });
    s.set_version(2);
    admit(&mut s, &chunk("a", 1, 0, 0, 1)).unwrap();
    admit(&mut s, &chunk("b", 1, 0, 2, 1)).unwrap();
    admit(&mut s, &chunk("c", 1, 0, 1, 1)).unwrap();
    admit(&mut s, &chunk("d", 1, 0, 2, 1)).unwrap();
    let batch = s.take_batch(3).unwrap();
    let ids: Vec<&str> = batch.iter().map(|r| r.actor_id.as_str()).collect();
    assert_eq!(ids, ["b", "c", "d"], "both of version 2, then one of version 1; handed out in arrival order");
    assert_eq!(s.len(), 1);
    s.set_version(3);
    assert!(s.is_empty(), "the version-0 chunk aged out");
}

#[test]
fn a_flood_from_ever_new_senders_is_counted_but_neither_logged_nor_remembered_without_bound() {
    let mut s = ReplayStore::new(AdmissionConfig { max_policy_lag: 5, ..cfg() });
    s.set_version(1);
    for i in 0..3 * MAX_LOGGED {
        assert!(s.admit_bytes(&format!("crowdnav/run/rollouts/x{i}"), b"junk").is_err());
    }
    assert_eq!(s.stats().rejected["malformed"], 3 * MAX_LOGGED as u64);
    assert_eq!(s.logged.len(), MAX_LOGGED);
    for i in 0..MAX_SENDERS + 5 {
        let _ = admit(&mut s, &chunk(&format!("a{i}"), 1, 0, 1, 1));
    }
    assert_eq!(s.senders.len(), MAX_SENDERS);
    assert_eq!(s.stats().rejected["too_many_senders"], 5);
}

/// The authors' UAW-PCG with dropout on predicted a variance of 1.08e4 m² in a training run: such
/// a chunk is the env's own and is admitted, while an offset that large, or a covariance beyond
/// any forecast, is not. (Refusing it stalled that sync-mode run: the actor sent it again and again.)
#[test]
fn a_large_predicted_covariance_is_admitted_and_a_large_offset_is_not() {
    let layout = ObsLayout::UncertaintyAware;
    let d = layout.width();
    let mut s = ReplayStore::new(AdmissionConfig { spatial_width: d, ..cfg() });
    s.set_version(1);
    let with = |seq: u64, column: usize, value: f32, bootstrap: bool| {
        let mut c = chunk_of_width("a", 1, seq, 1, 2, d);
        let t = if bootstrap { c.bootstrap_spatial.as_mut() } else { c.spatial.as_mut() }.unwrap();
        let mut v = t.to_f32("spatial").unwrap();
        v[d + column] = value;
        *t = Tensor::from_f32(&t.dims(), &v);
        c
    };
    let variance = layout.cov(2) + 3;
    let covariance = layout.cov(4) + 1;
    admit(&mut s, &with(0, variance, 1.08e4, false)).unwrap();
    admit(&mut s, &with(1, covariance, -5e11, true)).unwrap();
    for (column, value, bootstrap) in [(0, 1.08e4, false), (layout.mean(3) + 1, -2e4, true), (variance, 2e12, false), (covariance, -2e12, true)] {
        let e = admit(&mut s, &with(2, column, value, bootstrap)).unwrap_err();
        assert_eq!(e.kind(), "out_of_range", "column {column}, {value}: {e}");
        let bound = if layout.covariances().iter().any(|&c| (c..c + 4).contains(&column)) { COVARIANCE_BOUND } else { OBSERVATION_BOUND };
        assert!(e.to_string().contains(&format!("{value}")) && e.to_string().contains(&format!("{bound}")), "{e}");
    }
    assert_eq!(s.len(), 2);
}
