//! Where the dataset lives: `--data DIR`, then `CROWDNAV_DATA_DIR`, then the user cache
//! (where `crowdnav data fetch` puts it).

use std::path::{Path, PathBuf};

/// File name of the HBS recording inside a data directory.
pub const HBS_FILE: &str = "hbs.csv";
/// sha256 of the authors' `hbs.csv`, as downloaded (CRLF line ends).
pub const HBS_SHA256: &str = "eccd747886abe3562d4bf4bdb31a3ef098d01c9bc9bd54d61c2bcb1a2222352c";
/// The environment variable naming the data directory.
pub const DATA_DIR_ENV: &str = "CROWDNAV_DATA_DIR";

/// The per-user cache directory for crowdnav's data (`~/.cache/crowdnav` on Linux).
pub fn cache_dir() -> Option<PathBuf> {
    std::env::var_os("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .filter(|p| p.is_absolute())
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
        .map(|p| p.join("crowdnav"))
}

/// The candidate directories, in lookup order, each with where it came from.
pub fn candidates(explicit: Option<&Path>) -> Vec<(PathBuf, &'static str)> {
    let mut out = Vec::new();
    if let Some(p) = explicit {
        out.push((p.to_path_buf(), "--data"));
    }
    if let Some(p) = std::env::var_os(DATA_DIR_ENV) {
        out.push((PathBuf::from(p), DATA_DIR_ENV));
    }
    if let Some(p) = cache_dir() {
        out.push((p, "user cache"));
    }
    out
}

/// Finds the data directory holding `hbs.csv`. An explicit `--data` that lacks it is an error
/// rather than a silent fall-through, so a typo never picks up another copy.
pub fn locate(explicit: Option<&Path>) -> Result<PathBuf, String> {
    let cands = candidates(explicit);
    for (i, (dir, source)) in cands.iter().enumerate() {
        if dir.join(HBS_FILE).is_file() {
            return Ok(dir.clone());
        }
        if i == 0 && *source == "--data" {
            return Err(format!("--data {}: no {HBS_FILE} there", dir.display()));
        }
    }
    let tried: Vec<String> = cands.iter().map(|(d, s)| format!("{} ({s})", d.display())).collect();
    Err(format!(
        "cannot find {HBS_FILE}; looked in: {}. Pass --data DIR, set {DATA_DIR_ENV}, or run `crowdnav data fetch`",
        if tried.is_empty() { "nowhere".to_string() } else { tried.join(", ") }
    ))
}
