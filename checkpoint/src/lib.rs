//! Checkpoints: `RUN_DIR/checkpoints/<version>/` holding the model, the optimizer state and a
//! `manifest.json` (sha256 of every file, config, counters), plus `checkpoints/latest` naming the
//! newest complete one. A checkpoint is written into a temporary directory and renamed into place,
//! and `latest` is replaced by rename too, so a crash at any point leaves either the previous
//! checkpoint or the new one — never a partial one that `latest` points at.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::{Context, bail};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

pub const MODEL_FILE: &str = "model.bpk";
pub const OPTIMIZER_FILE: &str = "optimizer.bpk";
pub const MANIFEST_FILE: &str = "manifest.json";
/// 2: the manifest carries the policy's spec (`policy`); 1 (still read): it did not.
pub const FORMAT: u32 = 2;
/// The directory of a run that holds its checkpoints.
pub const DIR: &str = "checkpoints";
/// The file in a checkpoints root naming the newest complete checkpoint.
pub const LATEST_FILE: &str = "latest";

/// Counters a resumed run continues from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counters {
    /// Policy version = PPO updates done.
    pub version: u64,
    pub env_steps: u64,
    pub episodes: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: u32,
    pub counters: Counters,
    /// `paper` or `fast`, and the observation width D: what the model file needs to load.
    pub network: String,
    pub spatial_width: usize,
    /// The full run configuration (TOML) the checkpoint was trained with: provenance for people.
    pub config_toml: String,
    /// What the model is (`crowdnav_policy::PolicySpec`, versioned on its own): all that loading
    /// and running it needs. Absent in format 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy: Option<serde_json::Value>,
    /// sha256 (hex) of each file of the checkpoint.
    pub files: Vec<(String, String)>,
    pub created_unix_s: u64,
}

/// A verified checkpoint in memory.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub model: Vec<u8>,
    pub optimizer: Vec<u8>,
}

/// The sha256 of `bytes` in lowercase hex, as the manifest stores it.
pub fn hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

fn write_synced(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let mut f = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    f.write_all(bytes)?;
    f.sync_all()?;
    Ok(())
}

fn sync_dir(dir: &Path) {
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}

/// Writes a checkpoint under `run_dir/checkpoints/` and points `latest` at it; returns its dir.
pub fn write(run_dir: &Path, manifest_base: Manifest, model: &[u8], optimizer: &[u8]) -> anyhow::Result<PathBuf> {
    let root = run_dir.join(DIR);
    let name = dir_name(manifest_base.counters.version);
    let tmp = begin(&root, &name)?;
    write_synced(&tmp.join(MODEL_FILE), model)?;
    write_synced(&tmp.join(OPTIMIZER_FILE), optimizer)?;
    let manifest = Manifest { files: vec![(MODEL_FILE.into(), hex(model)), (OPTIMIZER_FILE.into(), hex(optimizer))], format: FORMAT, ..manifest_base };
    write_synced(&tmp.join(MANIFEST_FILE), serde_json::to_string_pretty(&manifest)?.as_bytes())?;
    commit(&root, &tmp, &name)
}

/// The directory name of a version: zero-padded, so that names sort like versions.
pub fn dir_name(version: u64) -> String {
    format!("{version:08}")
}

/// The checkpoints root (the directory holding the version directories and `latest`) of `path`:
/// `path/checkpoints` when `path` is a run directory, else `path` itself.
pub fn root_of(path: &Path) -> PathBuf {
    let nested = path.join(DIR);
    if nested.is_dir() { nested } else { path.to_path_buf() }
}

/// Creates a fresh temporary directory under `root` in which checkpoint `name` is assembled. Its
/// name starts with `.tmp-`, so [`list`] and [`resolve`] never take it for a checkpoint; the
/// counter keeps two writers in one process apart.
pub fn begin(root: &Path, name: &str) -> anyhow::Result<PathBuf> {
    static SERIAL: AtomicU64 = AtomicU64::new(0);
    std::fs::create_dir_all(root).with_context(|| format!("cannot create {}", root.display()))?;
    let tmp = root.join(format!(".tmp-{name}-{}-{}", std::process::id(), SERIAL.fetch_add(1, Ordering::Relaxed)));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)?;
    }
    std::fs::create_dir(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    Ok(tmp)
}

/// Renames the complete temporary directory `tmp` (from [`begin`], files synced) to `root/name`,
/// replacing an older copy, then points `root/latest` at it by rename; returns the new directory.
/// (While an older copy of the same version is being replaced, `latest` may name a directory
/// that is briefly missing: [`resolve`] then falls back to the newest complete checkpoint.)
pub fn commit(root: &Path, tmp: &Path, name: &str) -> anyhow::Result<PathBuf> {
    sync_dir(tmp);
    failpoint("checkpoint-commit");
    let dest = root.join(name);
    if dest.exists() {
        std::fs::remove_dir_all(&dest)?;
    }
    std::fs::rename(tmp, &dest).with_context(|| format!("cannot rename {} to {}", tmp.display(), dest.display()))?;
    sync_dir(root);
    let latest_tmp = root.join(format!(".latest-{}", std::process::id()));
    write_synced(&latest_tmp, format!("{name}\n").as_bytes())?;
    std::fs::rename(&latest_tmp, root.join(LATEST_FILE))?;
    sync_dir(root);
    Ok(dest)
}

/// Crash injection for the fault tests: with `CROWDNAV_FAILPOINT=<name>:<n>` the process aborts,
/// as if killed, the n-th time it reaches failpoint `<name>` (`checkpoint-commit`: a checkpoint's
/// files are written and synced, nothing is renamed yet). Unset, it costs one env lookup.
fn failpoint(name: &str) {
    static HITS: AtomicU64 = AtomicU64::new(0);
    let Ok(spec) = std::env::var("CROWDNAV_FAILPOINT") else { return };
    let Some((point, n)) = spec.split_once(':') else { return };
    if point == name && n.parse::<u64>().is_ok_and(|n| HITS.fetch_add(1, Ordering::SeqCst) + 1 == n) {
        eprintln!("CROWDNAV_FAILPOINT={spec}: aborting at {name}");
        std::process::abort();
    }
}

/// Deletes what interrupted writers left under a checkpoints root (`.tmp-*` directories,
/// `.latest-*` files); only the run's single writer may call it, before it writes.
pub fn remove_partial(root: &Path) -> anyhow::Result<usize> {
    let Ok(entries) = std::fs::read_dir(root) else { return Ok(0) };
    let mut removed = 0;
    for entry in entries.flatten() {
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with(".tmp-") || name.starts_with(".latest-") {
            if path.is_dir() { std::fs::remove_dir_all(&path) } else { std::fs::remove_file(&path) }
                .with_context(|| format!("cannot remove {}", path.display()))?;
            removed += 1;
        }
    }
    Ok(removed)
}

/// The complete checkpoints under a checkpoints root, oldest version first. Temporary
/// directories and directories without a readable manifest of this format are not checkpoints
/// (yet) and are skipped; a missing root is an empty list.
pub fn list(root: &Path) -> anyhow::Result<Vec<(PathBuf, Manifest)>> {
    let entries = match std::fs::read_dir(root) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(vec![]),
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", root.display())),
    };
    let mut out = Vec::new();
    for entry in entries {
        let path = entry?.path();
        let is_version = path.file_name().and_then(|n| n.to_str()).is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()));
        if is_version
            && path.is_dir()
            && let Ok((dir, manifest)) = read_manifest(&path)
        {
            out.push((dir, manifest));
        }
    }
    out.sort_by_key(|(_, m)| m.counters.version);
    Ok(out)
}

/// The version `root/latest` names, if it names one.
pub fn latest_version(root: &Path) -> Option<u64> {
    std::fs::read_to_string(root.join(LATEST_FILE)).ok()?.trim().parse().ok()
}

/// One moment's view of a checkpoints root, from [`published`].
pub struct Published {
    /// The checkpoints `latest` has reached, oldest first.
    pub checkpoints: Vec<(PathBuf, Manifest)>,
    /// What `latest` names: the newest of them.
    pub latest: Option<u64>,
}

/// The published checkpoints. `latest` is read first, so a version whose directory is in place
/// but whose `latest` has not moved yet ([`write`] in progress) is left out. Nothing counts
/// before a first `latest`.
pub fn published(root: &Path) -> anyhow::Result<Published> {
    let Some(latest) = latest_version(root) else { return Ok(Published { checkpoints: vec![], latest: None }) };
    let mut checkpoints = list(root)?;
    checkpoints.retain(|(_, m)| m.counters.version <= latest);
    Ok(Published { checkpoints, latest: Some(latest) })
}

/// Resolves `path` — a run directory, its `checkpoints/` directory, a `latest` file, or one
/// checkpoint directory — to a checkpoint directory.
pub fn resolve(path: &Path) -> anyhow::Result<PathBuf> {
    if path.join(MANIFEST_FILE).is_file() {
        return Ok(path.to_path_buf());
    }
    let latest = if path.is_file() {
        path.to_path_buf()
    } else if path.join("latest").is_file() {
        path.join("latest")
    } else if path.join("checkpoints/latest").is_file() {
        path.join("checkpoints/latest")
    } else {
        bail!("{}: no checkpoint there (neither a manifest.json nor a `latest` file)", path.display());
    };
    let name = std::fs::read_to_string(&latest).with_context(|| format!("cannot read {}", latest.display()))?;
    let name = name.trim();
    anyhow::ensure!(!name.is_empty() && !name.contains(['/', '\\']) && name != "..", "{}: bad content `{name}`", latest.display());
    let root = latest.parent().expect("a file has a parent");
    let dir = root.join(name);
    if !dir.join(MANIFEST_FILE).is_file() {
        // Only while a same-version rewrite is between its two renames (see `commit`).
        if let Some((newest, _)) = list(root)?.pop() {
            tracing::warn!("{} names {name}, which is incomplete; using {}", latest.display(), newest.display());
            return Ok(newest);
        }
    }
    Ok(dir)
}

/// Reads a checkpoint's manifest only (no model bytes): what callers need to pick a config.
pub fn read_manifest(path: &Path) -> anyhow::Result<(PathBuf, Manifest)> {
    let dir = resolve(path)?;
    let text = std::fs::read_to_string(dir.join(MANIFEST_FILE)).with_context(|| format!("cannot read {}/{MANIFEST_FILE}", dir.display()))?;
    let manifest: Manifest = serde_json::from_str(&text).with_context(|| format!("{}/{MANIFEST_FILE} is not a crowdnav manifest", dir.display()))?;
    anyhow::ensure!((1..=FORMAT).contains(&manifest.format), "{}: checkpoint format {} (this build reads 1 to {FORMAT})", dir.display(), manifest.format);
    Ok((dir, manifest))
}

/// Loads and verifies a checkpoint (every file against its manifest hash).
pub fn load(path: &Path) -> anyhow::Result<Checkpoint> {
    let (dir, manifest) = read_manifest(path)?;
    let model = verified(&dir, &manifest, MODEL_FILE)?;
    let optimizer = verified(&dir, &manifest, OPTIMIZER_FILE)?;
    Ok(Checkpoint { dir, manifest, model, optimizer })
}

/// [`load`] of a run's `latest`, or, when that one is damaged (a file missing or not matching
/// its hash), of the newest older checkpoint that is intact; the warning names both. What
/// `--resume` uses: one bad disk block must not cost the whole run.
pub fn load_newest_intact(run_dir: &Path) -> anyhow::Result<Checkpoint> {
    let first = match load(run_dir) {
        Ok(c) => return Ok(c),
        Err(e) => e,
    };
    let root = root_of(run_dir);
    let named = latest_version(&root);
    for (dir, m) in list(&root)?.into_iter().rev().filter(|(_, m)| Some(m.counters.version) != named) {
        match load(&dir) {
            Ok(c) => {
                tracing::warn!("the latest checkpoint is unusable ({first:#}); using {} (version {}) instead", dir.display(), m.counters.version);
                return Ok(c);
            }
            Err(e) => tracing::warn!("{} is unusable too: {e:#}", dir.display()),
        }
    }
    Err(first.context(format!("no intact checkpoint under {}", root.display())))
}

/// Loads and verifies the model of a checkpoint only: what evaluation needs, and all that a
/// shipped policy (a manifest and `model.bpk`, no optimizer state) holds.
pub fn load_model(path: &Path) -> anyhow::Result<(PathBuf, Manifest, Vec<u8>)> {
    let (dir, manifest) = read_manifest(path)?;
    let model = verified(&dir, &manifest, MODEL_FILE)?;
    Ok((dir, manifest, model))
}

/// One file of a checkpoint, checked against the sha256 its manifest records.
fn verified(dir: &Path, manifest: &Manifest, name: &str) -> anyhow::Result<Vec<u8>> {
    let bytes = std::fs::read(dir.join(name)).with_context(|| format!("cannot read {}/{name}", dir.display()))?;
    anyhow::ensure!(matches(manifest, name, &bytes), "{}/{name}: sha256 does not match the manifest", dir.display());
    Ok(bytes)
}

/// Whether `bytes` are the manifest's file `name`: its sha256 is the recorded one.
pub fn matches(manifest: &Manifest, name: &str, bytes: &[u8]) -> bool {
    manifest.files.iter().any(|(n, h)| n == name && *h == hex(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn manifest(version: u64) -> Manifest {
        Manifest {
            format: FORMAT,
            counters: Counters { version, env_steps: version * 480, episodes: 3 },
            network: "fast".into(),
            spatial_width: 2,
            config_toml: "[run]\n".into(),
            policy: None,
            files: vec![],
            created_unix_s: 0,
        }
    }

    fn temp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("crowdnav-ckpt-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn write_load_and_resolve() {
        let run = temp("rt");
        write(&run, manifest(3), b"model-3", b"optim-3").unwrap();
        let dir = write(&run, manifest(7), b"model-7", b"optim-7").unwrap();
        for p in [run.clone(), run.join("checkpoints"), run.join("checkpoints/latest"), dir.clone()] {
            let c = load(&p).unwrap();
            assert_eq!(c.manifest.counters.version, 7, "{}", p.display());
            assert_eq!(c.model, b"model-7");
        }
        assert_eq!(load(&run.join("checkpoints/00000003")).unwrap().optimizer, b"optim-3");
        std::fs::remove_dir_all(run).ok();
    }

    #[test]
    fn a_model_without_its_optimizer_state_loads_for_evaluation_only() {
        let run = temp("model-only");
        let dir = write(&run, manifest(4), b"model-4", b"optim-4").unwrap();
        std::fs::remove_file(dir.join(OPTIMIZER_FILE)).unwrap();
        assert!(load(&dir).unwrap_err().to_string().contains(OPTIMIZER_FILE));
        let (_, m, model) = load_model(&dir).unwrap();
        assert_eq!((m.counters.version, model.as_slice()), (4, b"model-4".as_slice()));
        std::fs::write(dir.join(MODEL_FILE), b"tampered").unwrap();
        assert!(load_model(&dir).unwrap_err().to_string().contains("sha256"));
        std::fs::remove_dir_all(run).ok();
    }

    #[test]
    fn corruption_and_partial_writes_are_detected() {
        let run = temp("bad");
        let dir = write(&run, manifest(1), b"model", b"optim").unwrap();
        std::fs::write(dir.join(MODEL_FILE), b"tampered").unwrap();
        assert!(load(&dir).unwrap_err().to_string().contains("sha256"));
        // A leftover temporary directory from a crash is not a checkpoint, and `latest` still
        // names the last complete one.
        write(&run, manifest(2), b"m2", b"o2").unwrap();
        std::fs::create_dir_all(run.join("checkpoints/.tmp-00000003-1")).unwrap();
        std::fs::write(run.join("checkpoints/.tmp-00000003-1/model.bpk"), b"half").unwrap();
        assert_eq!(load(&run).unwrap().manifest.counters.version, 2);
        assert!(load(&run.join("nothing")).is_err());
        std::fs::remove_dir_all(run).ok();
    }

    #[test]
    fn resuming_falls_back_from_a_damaged_latest_to_the_newest_intact_checkpoint() {
        let run = temp("fallback");
        write(&run, manifest(2), b"m2", b"o2").unwrap();
        let v4 = write(&run, manifest(4), b"m4", b"o4").unwrap();
        let v6 = write(&run, manifest(6), b"m6", b"o6").unwrap();
        assert_eq!(load_newest_intact(&run).unwrap().manifest.counters.version, 6);
        std::fs::write(v6.join(OPTIMIZER_FILE), b"bit rot").unwrap();
        assert!(load(&run).is_err());
        std::fs::remove_file(v4.join(MODEL_FILE)).unwrap();
        let c = load_newest_intact(&run).unwrap();
        assert_eq!((c.manifest.counters.version, c.model.as_slice()), (2, &b"m2"[..]));
        std::fs::write(root_of(&run).join("00000002").join(MODEL_FILE), b"x").unwrap();
        let err = format!("{:#}", load_newest_intact(&run).unwrap_err());
        assert!(err.contains("no intact checkpoint") && err.contains("sha256"), "{err}");
    }

    #[test]
    fn list_skips_temporary_and_incomplete_directories() {
        let run = temp("list");
        assert!(list(&run.join(DIR)).unwrap().is_empty(), "a missing root lists nothing");
        write(&run, manifest(5), b"m5", b"o5").unwrap();
        write(&run, manifest(12), b"m12", b"o12").unwrap();
        let root = root_of(&run);
        assert_eq!(root, run.join(DIR));
        assert_eq!(root_of(&root), root);
        std::fs::create_dir_all(root.join("00000020")).unwrap(); // no manifest yet
        std::fs::create_dir_all(root.join(".tmp-00000021-1-0")).unwrap();
        let versions: Vec<u64> = list(&root).unwrap().iter().map(|(_, m)| m.counters.version).collect();
        assert_eq!(versions, [5, 12]);
        assert_eq!(latest_version(&root), Some(12));
        std::fs::remove_dir_all(run).ok();
    }

    #[test]
    fn published_leaves_out_a_version_whose_latest_has_not_moved_yet() {
        let run = temp("published");
        let root = run.join(DIR);
        assert!(published(&root).unwrap().checkpoints.is_empty(), "nothing before a first `latest`");
        write(&run, manifest(2), b"m2", b"o2").unwrap();
        write(&run, manifest(4), b"m4", b"o4").unwrap();
        // Version 4's directory is in place, `latest` still names 2: `write` between its renames.
        std::fs::write(root.join(LATEST_FILE), "00000002\n").unwrap();
        let p = published(&root).unwrap();
        assert_eq!((p.checkpoints.iter().map(|(_, m)| m.counters.version).collect::<Vec<_>>(), p.latest), (vec![2], Some(2)));
        assert_eq!(list(&root).unwrap().len(), 2);
        std::fs::remove_dir_all(run).ok();
    }

    #[test]
    fn a_latest_naming_a_missing_directory_falls_back_and_leftovers_are_removed() {
        let run = temp("fallback");
        write(&run, manifest(4), b"m4", b"o4").unwrap();
        write(&run, manifest(6), b"m6", b"o6").unwrap();
        let root = root_of(&run);
        // A crash in a same-version rewrite, between removing the old copy and renaming the new.
        std::fs::remove_dir_all(root.join("00000006")).unwrap();
        std::fs::create_dir_all(root.join(".tmp-00000006-9-0")).unwrap();
        std::fs::write(root.join(".latest-9"), b"00000006\n").unwrap();
        assert_eq!(load(&run).unwrap().manifest.counters.version, 4);
        assert_eq!(remove_partial(&root).unwrap(), 2);
        assert_eq!(remove_partial(&root).unwrap(), 0);
        assert_eq!(list(&root).unwrap().len(), 1);
        std::fs::remove_dir_all(run).ok();
    }
}
