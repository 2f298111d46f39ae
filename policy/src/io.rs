//! Weight bytes for publication (learner → actors) and checkpoints: burn's burnpack record of
//! the module, f32 verbatim, so a round trip is bit-exact.

use std::path::Path;

use anyhow::Context;
use burn::module::Module;
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device};

use crate::config::PolicyConfig;
use crate::net::PolicyNet;

/// The network's parameters as burnpack bytes.
pub fn to_bytes(model: &PolicyNet) -> anyhow::Result<Vec<u8>> {
    let bytes = model.clone().into_record().into_bytes().map_err(|e| anyhow::anyhow!("encoding weights: {e}"))?;
    Ok(bytes.to_vec())
}

/// A network of shape `config` on `device` with the parameters in `bytes`; fails if the bytes
/// are malformed or do not match the shapes (every parameter must be present, none extra).
pub fn from_bytes(config: &PolicyConfig, bytes: &[u8], device: &Device) -> anyhow::Result<PolicyNet> {
    let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(bytes.to_vec())).map_err(|e| anyhow::anyhow!("decoding weights: {e}"))?;
    config.init_zeros(device).try_load_record(record).map_err(|e| anyhow::anyhow!("loading weights: {e}"))
}

/// Writes the weights to `path` atomically (temporary file, then rename).
pub fn save_file(model: &PolicyNet, path: &Path) -> anyhow::Result<()> {
    let bytes = to_bytes(model)?;
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, &bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))
}

pub fn load_file(config: &PolicyConfig, path: &Path, device: &Device) -> anyhow::Result<PolicyNet> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    from_bytes(config, &bytes, device).with_context(|| format!("in {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What the network delivers to an actor may be anything: a cut, a flipped byte or junk is an
    /// error, never a panic (a panic in the weights callback would take the actor down).
    #[test]
    fn damaged_weight_bytes_are_an_error_not_a_panic() {
        let cfg = PolicyConfig::fast(2);
        let device = Device::flex();
        let good = to_bytes(&cfg.init(1, &device)).unwrap();
        assert!(from_bytes(&cfg, &good, &device).is_ok());
        let mut damaged: Vec<Vec<u8>> = vec![Vec::new(), vec![0; 64], vec![0xff; 4096]];
        for cut in [1, 4, 8, 16, 64, 256, good.len() / 2, good.len() - 1] {
            damaged.push(good[..cut].to_vec());
        }
        // Flips spread over the header (the first KiB, where the lengths and names are) and the data.
        let mut state = 0x2545_f491_4f6c_dd1du64;
        for i in 0..600 {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let at = if i < 400 { (state as usize) % 1024.min(good.len()) } else { (state as usize) % good.len() };
            let mut d = good.clone();
            d[at] ^= 1 << ((state >> 60) % 8);
            damaged.push(d);
        }
        for (i, d) in damaged.iter().enumerate() {
            let got = std::panic::catch_unwind(|| from_bytes(&cfg, d, &device).map(drop));
            assert!(got.is_ok(), "case {i} ({} bytes) panicked", d.len());
        }
        let wrong_shape = PolicyConfig::fast(42);
        assert!(from_bytes(&wrong_shape, &good, &device).is_err(), "a record of other widths must not load");
    }
}
