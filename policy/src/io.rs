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
