//! Test support (feature `test-support`): hand-built scenarios — a CSV in the HBS format written
//! from a few tracks, run through the real loader and extraction so tests exercise the same path
//! as the dataset — and the lookup of the shared dataset and golden files.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::dataset::Dataset;
use crate::scenario::{Scenario, ScenarioSet, SplitConfig};

/// The data directory: `CROWDNAV_DATA_DIR` (as CI sets it), else the repository's
/// `../shared/data`.
pub fn data_dir() -> PathBuf {
    let shared = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data");
    crate::data_dir::locate(None)
        .ok()
        .or_else(|| Some(shared).filter(|d| d.join(crate::data_dir::HBS_FILE).is_file()))
        .expect("hbs.csv not found: set CROWDNAV_DATA_DIR (CI sets it to ../shared/data)")
}

/// The golden files: `CROWDNAV_GOLDEN_DIR`, else beside the data directory.
pub fn golden_dir() -> PathBuf {
    let d = std::env::var_os("CROWDNAV_GOLDEN_DIR").map(PathBuf::from).unwrap_or_else(|| data_dir().join("../golden"));
    assert!(d.join("README.md").is_file(), "golden files not found at {}", d.display());
    d
}

/// One track: label, id, and `(frame, x, y, vx, vy)` rows.
pub struct Track {
    pub label: &'static str,
    pub id: u32,
    pub rows: Vec<(u32, f32, f32, f32, f32)>,
}

/// A track standing still at `(x, y)` during `frames`.
pub fn standing(label: &'static str, id: u32, frames: std::ops::Range<u32>, x: f32, y: f32) -> Track {
    Track { label, id, rows: frames.map(|f| (f, x, y, 0.0, 0.0)).collect() }
}

/// A track moving at constant velocity from `(x, y)` at its first frame.
pub fn walking(label: &'static str, id: u32, frames: std::ops::Range<u32>, x: f32, y: f32, vx: f32, vy: f32) -> Track {
    let f0 = frames.start;
    Track { label, id, rows: frames.map(|f| (f, x + vx * 0.5 * (f - f0) as f32, y + vy * 0.5 * (f - f0) as f32, vx, vy)).collect() }
}

/// Extracts the scenarios of `tracks` (every car is an ego; nothing dropped or excluded).
pub fn scenarios(tracks: &[Track]) -> Arc<Vec<Arc<Scenario>>> {
    let mut rows: Vec<(u32, u32, f32, f32, &str, f32, f32)> = Vec::new();
    for t in tracks {
        for &(f, x, y, vx, vy) in &t.rows {
            rows.push((t.id, f, x, y, t.label, vx, vy));
        }
    }
    rows.sort_by_key(|r| (r.0, r.1));
    let mut text = String::from("frame_id,agent_id,pos_x,pos_y,label,scene_id,timestamp,vel_x,vel_y\n");
    let last_frame = rows.iter().map(|r| r.1).max().unwrap_or(0);
    for (id, f, x, y, label, vx, vy) in rows {
        text += &format!("{f},{id},{x},{y},{label},0,{},{vx},{vy}\n", f as f32 * 0.5);
    }
    // The extraction drops the recording's last frame: add one far-away pedestrian row there.
    text += &format!("{},999999,0,0,ped,0,0,0,0\n", last_frame + 1);
    let data = Dataset::parse(Path::new("synthetic.csv"), &text).expect("synthetic CSV parses");
    let cfg = SplitConfig { dropped_tail: 0, excluded: vec![], ..SplitConfig::default() };
    let set = ScenarioSet::extract(&data, &cfg).expect("synthetic scenarios extract");
    Arc::new(set.scenarios.into_iter().map(Arc::new).collect())
}
