//! Bytes into the actor's weights decode (`crowdnav_policy::from_bytes`, what `WeightsCheck` runs
//! on every completed blob): byte 0 picks how the input is used, the rest is the blob. Half the
//! inputs are a valid record of the `fast` network with the fuzzer's bytes patched in, so the
//! parser's deeper paths are in reach. No panic; a blob that loads encodes back to the same record
//! for a network of the same shape.
#![no_main]

use std::sync::OnceLock;

use burn::tensor::Device;
use crowdnav_policy::{PolicyConfig, from_bytes, to_bytes};
use libfuzzer_sys::fuzz_target;

fn valid() -> &'static [u8] {
    static V: OnceLock<Vec<u8>> = OnceLock::new();
    V.get_or_init(|| to_bytes(&PolicyConfig::fast(2).init(1, &Device::flex())).expect("encode"))
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else { return };
    let blob = if mode & 1 == 0 {
        rest.to_vec()
    } else {
        // Patch `rest` into the valid record at an offset the next two bytes pick (the header
        // when small), or cut the record there when bit 1 is set.
        let mut b = valid().to_vec();
        let at = rest.get(..2).map_or(0, |o| u16::from_le_bytes([o[0], o[1]]) as usize) % b.len();
        let patch = rest.get(2..).unwrap_or_default();
        if mode & 2 == 0 {
            for (i, &x) in patch.iter().enumerate() {
                if let Some(slot) = b.get_mut(at + i) {
                    *slot = x;
                }
            }
        } else {
            b.truncate(at);
        }
        b
    };
    let cfg = PolicyConfig::fast(2);
    if let Ok(model) = from_bytes(&cfg, &blob, &Device::flex()) {
        let again = to_bytes(&model).expect("a loaded model encodes");
        let reloaded = from_bytes(&cfg, &again, &Device::flex()).expect("its own encoding loads");
        assert_eq!(to_bytes(&reloaded).expect("encode"), again, "the round trip changed the record");
    }
});
