//! `crowdnav data`: download the HBS recording into the user cache (sha256-checked), or show
//! which copy the other commands would use.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use crowdnav_env::data_dir::{self, HBS_FILE, HBS_SHA256};
use sha2::{Digest, Sha256};

/// The public address of the authors' copy of `hbs.csv` (MIT-licensed repository, branch main).
pub const HBS_URL: &str = "https://raw.githubusercontent.com/Golchoubian/UncertaintyAware_DRL_CrowdNav/main/ped_pred/Data/HBS/hbs.csv";
/// Larger than the real file (4.2 MB) with room to spare; a bigger answer is not the dataset.
const MAX_BYTES: u64 = 64 << 20;

#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// Download hbs.csv into the user cache (~/.cache/crowdnav) and verify its sha256.
    Fetch {
        /// Where to put it instead of the user cache.
        #[arg(long, value_name = "DIR")]
        dir: Option<PathBuf>,
        /// Download address (the authors' repository by default).
        #[arg(long, default_value = HBS_URL)]
        url: String,
        /// Download again even if a verified copy is there.
        #[arg(long)]
        force: bool,
    },
    /// Print the data directory the other commands would use, and verify its hbs.csv.
    Path,
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

pub fn run(cmd: Command, data: Option<&Path>) -> anyhow::Result<()> {
    match cmd {
        Command::Path => {
            let dir = data_dir::locate(data).map_err(anyhow::Error::msg)?;
            let file = dir.join(HBS_FILE);
            let bytes = std::fs::read(&file).with_context(|| format!("cannot read {}", file.display()))?;
            let sum = sha256_hex(&bytes);
            println!("{}", file.display());
            if sum == HBS_SHA256 {
                eprintln!("sha256 ok ({} bytes)", bytes.len());
            } else {
                eprintln!("warning: sha256 {sum} differs from the published {HBS_SHA256}");
            }
            Ok(())
        }
        Command::Fetch { dir, url, force } => {
            let dir = match dir.or_else(data_dir::cache_dir) {
                Some(d) => d,
                None => bail!("no user cache directory (HOME is not set); pass --dir"),
            };
            let target = dir.join(HBS_FILE);
            if !force && target.is_file() && sha256_hex(&std::fs::read(&target)?) == HBS_SHA256 {
                println!("{} (already there, sha256 ok)", target.display());
                return Ok(());
            }
            std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
            tracing::info!("downloading {url}");
            let bytes = download(&url)?;
            let sum = sha256_hex(&bytes);
            if sum != HBS_SHA256 {
                bail!("downloaded {} bytes from {url} with sha256 {sum}, expected {HBS_SHA256}; nothing was written", bytes.len());
            }
            // Write beside the target and rename: a half-written file never has the final name.
            let tmp = dir.join(format!(".{HBS_FILE}.part"));
            let mut f = std::fs::File::create(&tmp).with_context(|| format!("cannot write {}", tmp.display()))?;
            f.write_all(&bytes)?;
            f.sync_all()?;
            std::fs::rename(&tmp, &target)?;
            println!("{} ({} bytes, sha256 ok)", target.display(), bytes.len());
            Ok(())
        }
    }
}

fn download(url: &str) -> anyhow::Result<Vec<u8>> {
    // ureq is built without a bundled crypto provider; use ring's (no post-quantum key exchange,
    // which does not matter for a public file verified by its sha256).
    #[allow(deprecated)]
    let _ = rustls::crypto::ring::default_provider().install_default();
    let response = ureq::get(url).call().with_context(|| format!("cannot download {url}"))?;
    let mut bytes = Vec::new();
    response.into_body().into_reader().take(MAX_BYTES + 1).read_to_end(&mut bytes)?;
    if bytes.len() as u64 > MAX_BYTES {
        bail!("{url} sent more than {MAX_BYTES} bytes: not the dataset");
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sha256_matches_a_known_vector() {
        assert_eq!(sha256_hex(b"abc"), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
    }
}
