//! Mostly-valid rollout chunks built with `arbitrary`: shapes at or next to the valid ones,
//! values that include NaN, infinities and out-of-range counts, a few actors with random
//! incarnations, sequences and policy versions, signed or not. Each chunk is encoded, sometimes
//! damaged, and admitted; admission must agree with an independent statement of its rules
//! (`crowdnav_fuzz::expect_admit`), and whatever is batched must hold the store's invariants.
#![no_main]

use std::collections::HashMap;
use std::sync::OnceLock;

use arbitrary::{Result, Unstructured};
use crowdnav_fuzz::{D, H, MAX_ENVS, MAX_SLOTS, SenderModel, T, check_rollout, config, expect_admit, key, take_and_check};
use crowdnav_proto::{ChunkKey, EpisodeStats, Integrity, Message, RolloutChunk, Tensor};
use crowdnav_replay::ReplayStore;
use libfuzzer_sys::fuzz_target;

/// A value of the field's kind: mostly valid, sometimes one of the usual suspects.
#[derive(Clone, Copy)]
enum Kind {
    Real,
    /// A GRU state, in [−1, 1].
    Hidden,
    Count,
    Binary,
}

fn value(u: &mut Unstructured, kind: Kind, slots: usize) -> Result<f32> {
    // Low choices are the valid ones: an exhausted input (all zeros from here on) stays valid.
    Ok(match u.int_in_range(0u8..=15)? {
        15 => f32::NAN,
        14 => f32::INFINITY,
        13 => f32::NEG_INFINITY,
        12 => f32::from_bits(u.arbitrary()?),
        11 => -0.0,
        10 => 0.5,
        9 => slots as f32 + 1.0,
        8 => f32::MIN_POSITIVE / 2.0,
        // Finite, but beyond what the env or the policy produces.
        7 => *u.choose(&[3e38, -3e38, 1e5, 1.0 + f32::EPSILON])?,
        _ => match kind {
            Kind::Real => f32::from(u.arbitrary::<i8>()?) / 8.0,
            Kind::Hidden => f32::from(u.arbitrary::<i8>()?) / 128.0,
            Kind::Count => u.int_in_range(1..=slots.max(1) as u32)? as f32,
            Kind::Binary => f32::from(u8::from(u.arbitrary::<bool>()?)),
        },
    })
}

/// A tensor of `shape`: usually exact, sometimes missing, misshapen or with the wrong byte count.
fn tensor(u: &mut Unstructured, shape: &[usize], kind: Kind, slots: usize) -> Result<Option<Tensor>> {
    let mut dims: Vec<u32> = shape.iter().map(|&d| d as u32).collect();
    let mut byte_delta = 0i64;
    match u.int_in_range(0u8..=19)? {
        19 => return Ok(None),
        18 if !dims.is_empty() => {
            let i = u.choose_index(dims.len())?;
            dims[i] = u.int_in_range(0..=dims[i].saturating_add(2))?;
        }
        17 => dims.push(1),
        16 if !dims.is_empty() => {
            dims.pop();
        }
        15 => byte_delta = *u.choose(&[-4, -1, 1, 3, 4])?,
        14 => dims = vec![u.arbitrary()?, u.arbitrary()?, u.arbitrary()?],
        _ => {}
    }
    let n = dims.iter().fold(1usize, |a, &d| a.saturating_mul(d as usize)).min(4096);
    let mut data = Vec::with_capacity(n * 4);
    // A run of one value is the common case (and cheap); otherwise each value on its own.
    let uniform = u.ratio(1, 2)?;
    let mut v = value(u, kind, slots)?;
    for _ in 0..n {
        if !uniform && !u.is_empty() {
            v = value(u, kind, slots)?;
        }
        data.extend_from_slice(&v.to_le_bytes());
    }
    let len = (data.len() as i64 + byte_delta).max(0) as usize;
    data.resize(len, 0);
    Ok(Some(Tensor { shape: dims, data: data.into() }))
}

/// True one time in `n`, and false once the input is exhausted (unlike `Unstructured::ratio`).
fn one_in(u: &mut Unstructured, n: u8) -> Result<bool> {
    Ok(u.int_in_range(1..=n)? == n)
}

fn chunk(u: &mut Unstructured) -> Result<RolloutChunk> {
    // Mostly in lo..=hi (valid), else just outside it or anything.
    let near = |u: &mut Unstructured, lo: usize, hi: usize| -> Result<u32> {
        Ok(match u.int_in_range(0u8..=15)? {
            15 => u.arbitrary()?,
            14 => lo as u32 - 1,
            13 => hi as u32 + 1,
            _ => u.int_in_range(lo..=hi)? as u32,
        })
    };
    let actor_id = match u.int_in_range(0u8..=9)? {
        9 => String::new(),
        8 => "x".repeat(u.int_in_range(127..=130)?),
        7 => u.arbitrary()?,
        0..=3 => "actor-a".into(),
        _ => "actor-b".into(),
    };
    let steps = near(u, T, T)?;
    let envs = near(u, 1, MAX_ENVS)?;
    let slots = near(u, 1, MAX_SLOTS)? as usize;
    let (t, b, s) = (steps as usize, (envs as usize).min(64), slots.min(64));
    let mut c = RolloutChunk {
        actor_id,
        incarnation: u.int_in_range(0..=3)?,
        sequence: u.int_in_range(0..=6)?,
        policy_version: u.int_in_range(0..=4)?,
        steps,
        envs,
        robot: tensor(u, &[t, b, 9], Kind::Real, s)?,
        spatial: tensor(u, &[t, b, s, D], Kind::Real, s)?,
        visible: tensor(u, &[t, b], Kind::Count, s)?,
        actions: tensor(u, &[t, b, 2], Kind::Real, s)?,
        log_probs: tensor(u, &[t, b], Kind::Real, s)?,
        values: tensor(u, &[t, b], Kind::Real, s)?,
        rewards: tensor(u, &[t, b], Kind::Real, s)?,
        masks: tensor(u, &[t + 1, b], Kind::Binary, s)?,
        timeouts: tensor(u, &[t, b], Kind::Binary, s)?,
        next_values: tensor(u, &[b], Kind::Real, s)?,
        hidden: tensor(u, &[b, H], Kind::Hidden, s)?,
        episodes: Vec::new(),
        mac: Default::default(),
        bootstrap_robot: None,
        bootstrap_spatial: None,
        bootstrap_visible: None,
    };
    // x_T: absent, present, or (rarely) present in part.
    match u.int_in_range(0u8..=5)? {
        4 | 5 => {}
        3 => {
            c.bootstrap_robot = tensor(u, &[b, 9], Kind::Real, s)?;
            c.bootstrap_visible = tensor(u, &[b], Kind::Count, s)?;
        }
        _ => {
            c.bootstrap_robot = tensor(u, &[b, 9], Kind::Real, s)?;
            c.bootstrap_spatial = tensor(u, &[b, s, D], Kind::Real, s)?;
            c.bootstrap_visible = tensor(u, &[b], Kind::Count, s)?;
        }
    }
    for _ in 0..u.int_in_range(0..=3)? {
        let mut e = EpisodeStats {
            scenario: u.arbitrary()?,
            outcome: (*u.choose(&["success", "collision", "vehicle_collision", "timeout"])?).into(),
            steps: if one_in(u, 8)? { u.arbitrary()? } else { u.int_in_range(1..=200)? },
            episode_return: value(u, Kind::Real, 1)? * 20.0,
            path_length_m: if one_in(u, 8)? { u.arbitrary()? } else { f32::from(u.arbitrary::<u8>()?) },
            intrusion_steps: if one_in(u, 8)? { u.arbitrary()? } else { u.int_in_range(0..=200)? },
        };
        if one_in(u, 8)? {
            // A long outcome string pushes the chunk over the size limit.
            e.outcome = "x".repeat(u.int_in_range(0..=9000)?);
        }
        c.episodes.push(e);
    }
    Ok(c)
}

fn run(u: &mut Unstructured) -> Result<()> {
    let signed = u.arbitrary()?;
    let mut version: u64 = u.int_in_range(0..=3)?;
    let mut store = ReplayStore::new(config(signed));
    store.set_version(version);
    let mut senders: HashMap<String, SenderModel> = HashMap::new();
    for _ in 0..u.int_in_range(1..=6)? {
        if one_in(u, 5)? {
            version += u.int_in_range(0..=2)?;
            store.set_version(version);
        }
        let mut c = chunk(u)?;
        if signed {
            match u.int_in_range(0u8..=9)? {
                9 => {}                                                  // unsigned
                8 => crowdnav_proto::sign_chunk(&mut c, &ChunkKey::new(Integrity::Sha256, b"another key")), // wrong key
                7 => {
                    // Signed, then changed.
                    crowdnav_proto::sign_chunk(&mut c, &key());
                    c.sequence = c.sequence.wrapping_add(1);
                }
                _ => crowdnav_proto::sign_chunk(&mut c, &key()),
            }
        }
        let mut bytes = c.encode_to_vec();
        if one_in(u, 10)? && !bytes.is_empty() {
            // Damage on the wire: a flipped byte or a cut.
            let i = u.choose_index(bytes.len())?;
            if u.arbitrary()? {
                bytes[i] ^= u.int_in_range(1..=255)?;
            } else {
                bytes.truncate(i);
            }
        }
        let got = store.admit_bytes("fuzz", &bytes);
        if verbose() {
            eprintln!("{} (v{}, inc {}, seq {}) at version {version}, signed {signed}: {got:?}", c.actor_id, c.policy_version, c.incarnation, c.sequence);
        }
        // Judge what the store actually received (damage may still decode).
        if let Ok(received) = RolloutChunk::decode(bytes.as_slice()) {
            let want = expect_admit(&received, &bytes, signed, version, &mut senders);
            assert_eq!(got.is_ok(), want, "admission disagrees with the rules: {got:?}");
        } else {
            assert!(got.is_err(), "admitted undecodable bytes");
        }
        if one_in(u, 4)? {
            let min_envs = u.int_in_range(0..=2 * MAX_ENVS)?;
            take_and_check(&mut store, min_envs);
        }
    }
    // Everything left: one actor's chunks are all of its latest incarnation, in sequence order.
    let all = store.envs_waiting();
    if let Some(rest) = store.take_batch(all) {
        assert!(store.is_empty(), "take_batch(all waiting) left chunks behind");
        let mut last: HashMap<&str, u64> = HashMap::new();
        for r in &rest {
            check_rollout(r, version);
            let k = senders.get(&r.actor_id).expect("a stored chunk from an actor never admitted");
            assert_eq!(r.incarnation, k.incarnation, "a restarted actor's old chunks are still queued");
            if let Some(&prev) = last.get(r.actor_id.as_str()) {
                assert!(r.sequence > prev, "sequences of one actor out of order in the store");
            }
            last.insert(&r.actor_id, r.sequence);
        }
    }
    Ok(())
}

/// `CROWDNAV_FUZZ_VERBOSE=1`: print each verdict (to read a corpus or a reproducer).
fn verbose() -> bool {
    static V: OnceLock<bool> = OnceLock::new();
    *V.get_or_init(|| std::env::var_os("CROWDNAV_FUZZ_VERBOSE").is_some())
}

fuzz_target!(|data: &[u8]| {
    let _ = run(&mut Unstructured::new(data));
});
