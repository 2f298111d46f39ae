//! Arbitrary bytes into `ReplayStore::admit_bytes`: no panic, and nothing that breaks the
//! admission invariants reaches a batch. Byte 0 picks the setup: bit 0 a run key (HMAC required),
//! bits 1-2 the learner's version; the rest is the encoded chunk.
#![no_main]

use std::collections::HashMap;
use std::sync::OnceLock;

use crowdnav_fuzz::{config, expect_admit, key, take_and_check};
use crowdnav_proto::{Message, RolloutChunk};
use crowdnav_replay::{Reject, ReplayStore};
use libfuzzer_sys::fuzz_target;

/// `CROWDNAV_FUZZ_VERBOSE=1`: print each verdict (to check a seed or a reproducer).
fn verbose() -> bool {
    static V: OnceLock<bool> = OnceLock::new();
    *V.get_or_init(|| std::env::var_os("CROWDNAV_FUZZ_VERBOSE").is_some())
}

fuzz_target!(|data: &[u8]| {
    let Some((&setup, bytes)) = data.split_first() else { return };
    let signed = setup & 1 == 1;
    let version = u64::from((setup >> 1) & 3);
    let mut store = ReplayStore::new(config(signed));
    store.set_version(version);

    let first = store.admit_bytes("fuzz", bytes);
    if verbose() {
        eprintln!("signed {signed}, version {version}: {first:?}");
    }
    let decoded = RolloutChunk::decode(bytes);
    if let Ok(c) = &decoded {
        let want = expect_admit(c, bytes, signed, version, &mut HashMap::new());
        assert_eq!(first.is_ok(), want, "admission disagrees with the rules: {first:?}");
    }
    if first.is_ok() {
        assert!(decoded.is_ok(), "an admitted chunk decodes");
        assert!(!signed || crowdnav_proto::verify_encoded(bytes, &key()), "admitted an unsigned chunk");
        // The very same bytes again are a replay.
        assert!(matches!(store.admit_bytes("fuzz", bytes), Err(Reject::Duplicate { .. })), "a replayed chunk was admitted");
    }
    // With a key, also sign what decoded and offer that: the signed path must hold the same rules.
    if signed && let Ok(mut c) = decoded {
        let mut other = ReplayStore::new(config(true));
        other.set_version(version);
        crowdnav_proto::sign_chunk(&mut c, &key());
        let encoded = c.encode_to_vec();
        let got = other.admit_bytes("fuzz", &encoded);
        assert_eq!(got.is_ok(), expect_admit(&c, &encoded, true, version, &mut HashMap::new()), "signed: {got:?}");
        take_and_check(&mut other, 1);
    }
    let stats = store.stats();
    let rejected: u64 = stats.rejected.values().sum();
    assert_eq!(stats.accepted + rejected, if first.is_ok() { 2 } else { 1 }, "every offer is counted once");
    take_and_check(&mut store, 1);
});
