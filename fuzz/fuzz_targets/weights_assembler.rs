//! Arbitrary sequences of `WeightsChunk` pushes into a `WeightsAssembler`: clean deliveries of a
//! split blob (any order, duplicates), damaged pieces, pieces of several learners and versions
//! interleaved, and chunks with every field arbitrary. `push` must never panic; a blob it returns
//! must match the digest and size its chunks announced; within one learner incarnation the
//! completed versions only go up; and a clean delivery from a new learner always completes.
#![no_main]

use arbitrary::{Result, Unstructured};
use crowdnav_proto::{Integrity, Message, WeightsAssembler, WeightsChunk, split_weights};
use libfuzzer_sys::fuzz_target;

const MAX_BYTES: u64 = 1024;

/// A chunk `count`: arbitrary (the regression input claims 2³² − 1 pieces).
fn count(u: &mut Unstructured) -> Result<u32> {
    u.arbitrary()
}

fn integrity(u: &mut Unstructured) -> Result<Integrity> {
    Ok(if u.arbitrary()? { Integrity::Blake3 } else { Integrity::Sha256 })
}

struct Harness {
    a: WeightsAssembler,
    /// The learner incarnation the assembler is on, and the newest version it completed for it.
    learner: u64,
    completed: Option<u64>,
    /// Incarnations for clean deliveries, never used by the other ops.
    fresh: u64,
    /// Every other chunk goes in encoded (`push_encoded`), the rest decoded (`push`).
    pushes: u64,
}

impl Harness {
    fn push(&mut self, c: WeightsChunk) -> Option<(u64, Vec<u8>)> {
        let (version, total, digest, learner) = (c.version, c.total_bytes, c.digest.to_vec(), c.learner_incarnation);
        let integrity = if c.digest_algorithm == 1 { Integrity::Blake3 } else { Integrity::Sha256 };
        self.pushes += 1;
        let got = if self.pushes % 2 == 0 { self.a.push_encoded(&c.encode_to_vec()) } else { self.a.push(c) };
        if self.a.learner() != self.learner {
            self.learner = self.a.learner();
            self.completed = None;
        }
        let (v, blob) = got.ok()??;
        assert_eq!(v, version, "completed a version other than the last chunk's");
        assert_eq!(self.a.learner(), learner, "completed under another learner incarnation");
        assert_eq!(blob.len() as u64, total, "blob size differs from total_bytes");
        assert!(blob.len() as u64 <= MAX_BYTES, "blob over max_bytes");
        assert_eq!(integrity.digest(&blob), digest, "completed blob fails its digest");
        assert!(self.completed.is_none_or(|done| v > done), "version {v} completed after {:?}", self.completed);
        self.completed = Some(v);
        Some((v, blob))
    }
}

fn blob(u: &mut Unstructured) -> Result<Vec<u8>> {
    let n = u.int_in_range(0..=300)?;
    Ok((0..n).map(|_| u.arbitrary::<u8>().unwrap_or(0)).collect())
}

/// Indices 0..n in an order `u` picks, with some repeated.
fn order(u: &mut Unstructured, n: usize) -> Result<Vec<usize>> {
    let mut idx: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        idx.swap(i, u.int_in_range(0..=i)?);
    }
    for _ in 0..u.int_in_range(0..=3)? {
        if n > 0 {
            let i = u.choose_index(n)?;
            let at = u.int_in_range(0..=idx.len())?;
            idx.insert(at, i);
        }
    }
    Ok(idx)
}

fn op(h: &mut Harness, u: &mut Unstructured) -> Result<()> {
    match u.int_in_range(0u8..=3)? {
        // A clean delivery from a new learner: completes exactly when the last missing piece lands.
        0 => {
            let b = blob(u)?;
            let version = if u.arbitrary()? { u.int_in_range(0..=5)? } else { u.arbitrary()? };
            h.fresh += 1;
            let mut pieces = split_weights(version, &b, u.int_in_range(1..=64)?, integrity(u)?);
            pieces.iter_mut().for_each(|p| p.learner_incarnation = h.fresh);
            let mut seen = vec![false; pieces.len()];
            let mut done = false;
            for i in order(u, pieces.len())? {
                let got = h.push(pieces[i].clone());
                seen[i] = true;
                if !done && seen.iter().all(|&s| s) {
                    assert_eq!(got, Some((version, b.clone())), "a clean delivery did not complete");
                    done = true;
                } else {
                    assert_eq!(got, None, "completed before all pieces arrived, or twice");
                }
            }
        }
        // Pieces of a split, of a few learners and versions, some damaged, some left out.
        1 | 2 => {
            let b = blob(u)?;
            let mut pieces = split_weights(u.int_in_range(0..=5)?, &b, u.int_in_range(1..=64)?, integrity(u)?);
            let learner = u.int_in_range(0..=2)?;
            for i in order(u, pieces.len())? {
                if u.ratio(1, 6)? {
                    continue;
                }
                let mut c = pieces[i].clone();
                c.learner_incarnation = learner;
                match u.int_in_range(0u8..=11)? {
                    0 if !c.data.is_empty() => {
                        let mut d = c.data.to_vec();
                        let j = u.choose_index(d.len())?;
                        d[j] ^= u.int_in_range(1..=255)?;
                        c.data = d.into();
                    }
                    1 => c.data = blob(u)?.into(),
                    2 => c.digest = blob(u)?.into(),
                    3 => c.total_bytes = u.int_in_range(0..=MAX_BYTES + 1)?,
                    4 => c.count = count(u)?,
                    5 => c.index = u.arbitrary()?,
                    6 => c.version = u.arbitrary()?,
                    _ => {}
                }
                pieces[i] = c.clone();
                h.push(c);
            }
        }
        // Every field arbitrary.
        _ => {
            let c = WeightsChunk {
                version: u.int_in_range(0..=6)?,
                index: u.int_in_range(0..=8)?,
                count: count(u)?,
                total_bytes: if u.ratio(3, 4)? { u.int_in_range(0..=MAX_BYTES + 1)? } else { u.arbitrary()? },
                digest: if u.arbitrary()? { Integrity::Sha256.digest(&[]).into() } else { blob(u)?.into() },
                data: blob(u)?.into(),
                learner_incarnation: u.int_in_range(0..=2)?,
                digest_algorithm: u.int_in_range(0..=2)?,
            };
            h.push(c);
        }
    }
    Ok(())
}

fuzz_target!(|data: &[u8]| {
    let mut u = Unstructured::new(data);
    let mut h = Harness { a: WeightsAssembler::new(MAX_BYTES), learner: 0, completed: None, fresh: 1 << 32, pushes: 0 };
    while !u.is_empty() {
        if op(&mut h, &mut u).is_err() {
            break;
        }
    }
});
