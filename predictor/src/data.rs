//! HBS prediction windows (spec `predictor.md` §1): the frame list, 12-frame windows with stride 1,
//! the time split (first 31 % test), the all-12-frames pedestrian filter, and our validation split.
//!
//! **Validation split (ours, not the authors').** The authors have none and in effect chose their
//! epoch on the test set (§5.3). We carve a contiguous block at the *end* of the train windows
//! (the last [`VALIDATION_FRACTION`] of them, in time order) as validation, and drop the train
//! windows that share a frame with that block (windows overlap by up to 11 frames), so no frame is
//! in both. Training uses the rest; checkpoint selection uses validation ADE; the test split is
//! only evaluated at the end.

use std::collections::BTreeMap;
use std::path::Path;

use crowdnav_env::dataset::{Dataset, Label};

pub const SEQ: usize = 12;
pub const OBS: usize = 6;
pub const PRED: usize = 6;
/// LSTM steps per window.
pub const STEPS: usize = SEQ - 1;
pub const DT: f32 = 0.5;
/// Fraction of the test split in the window list (`floor(0.31 · n)`).
pub const TEST_FRACTION: f64 = 0.31;
/// Fraction of the (filtered) train windows held out at the end for validation.
pub const VALIDATION_FRACTION: f64 = 0.1;

/// One agent in one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgentRec {
    pub id: u32,
    pub x: f32,
    pub y: f32,
    pub vx: f32,
    pub vy: f32,
}

/// One entry of the frame list: the pedestrians and cars present (bikes dropped).
#[derive(Debug, Clone)]
pub struct FrameRec {
    pub frame_id: u32,
    pub peds: Vec<AgentRec>,
    pub cars: Vec<AgentRec>,
}

/// A filtered window: `n` pedestrians present in all 12 frames, plus the cars of each frame.
#[derive(Debug, Clone)]
pub struct Window {
    /// Index within its split's filtered list (the golden file's `test_window_index` for test).
    pub index: usize,
    /// Index of the first frame in the frame list (= the unfiltered window number).
    pub start: usize,
    pub frame_ids: [u32; SEQ],
    pub ped_ids: Vec<u32>,
    /// `[frame][ped]`, frame-major: `pos[f * n + i]`.
    pub pos: Vec<[f32; 2]>,
    pub vel: Vec<[f32; 2]>,
    /// Cars per frame, `[x, y, vx, vy]`.
    pub vehicles: Vec<Vec<[f32; 4]>>,
}

impl Window {
    pub fn n(&self) -> usize {
        self.ped_ids.len()
    }
    #[inline]
    pub fn p(&self, f: usize, i: usize) -> [f32; 2] {
        self.pos[f * self.n() + i]
    }
    #[inline]
    pub fn v(&self, f: usize, i: usize) -> [f32; 2] {
        self.vel[f * self.n() + i]
    }
}

/// Which windows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum WindowSplit {
    /// The authors' test split (first 31 % of the recording).
    Test,
    /// The authors' full train split (what their checkpoints trained on).
    TrainFull,
    /// Our train split: train minus the validation block and its overlap.
    Train,
    /// Our validation block (end of the authors' train split).
    Validation,
}

/// All windows of the recording, split.
#[derive(Debug, Clone)]
pub struct WindowSet {
    pub frames: Vec<FrameRec>,
    pub test: Vec<Window>,
    /// The authors' full train split.
    pub train_full: Vec<Window>,
    /// Indices into `train_full`.
    pub train: Vec<usize>,
    pub validation: Vec<usize>,
}

impl WindowSet {
    pub fn load(hbs: &Path) -> anyhow::Result<WindowSet> {
        let data = Dataset::load(hbs)?;
        Ok(WindowSet::from_dataset(&data))
    }

    pub fn from_dataset(data: &Dataset) -> WindowSet {
        let frames = frame_list(data);
        let n_windows = frames.len().saturating_sub(SEQ);
        let n_test = (TEST_FRACTION * n_windows as f64) as usize;
        let mut test = Vec::new();
        let mut train_full = Vec::new();
        for s in 0..n_windows {
            let list = if s < n_test { &mut test } else { &mut train_full };
            if let Some(mut w) = build_window(&frames, s) {
                w.index = list.len();
                list.push(w);
            }
        }
        let n_val = (VALIDATION_FRACTION * train_full.len() as f64).round() as usize;
        let first_val = train_full.len() - n_val;
        let val_start = train_full.get(first_val).map_or(usize::MAX, |w| w.start);
        let validation: Vec<usize> = (first_val..train_full.len()).collect();
        let train: Vec<usize> = (0..first_val).filter(|&k| train_full[k].start + SEQ <= val_start).collect();
        WindowSet { frames, test, train_full, train, validation }
    }

    /// The windows of `split`.
    pub fn split(&self, split: WindowSplit) -> Vec<&Window> {
        match split {
            WindowSplit::Test => self.test.iter().collect(),
            WindowSplit::TrainFull => self.train_full.iter().collect(),
            WindowSplit::Train => self.train.iter().map(|&k| &self.train_full[k]).collect(),
            WindowSplit::Validation => self.validation.iter().map(|&k| &self.train_full[k]).collect(),
        }
    }
}

/// The frame list of §1.2: frames `< max(frame_id)` with at least one pedestrian, sorted; bikes dropped.
pub fn frame_list(data: &Dataset) -> Vec<FrameRec> {
    let max_frame = data.rows.iter().map(|r| r.frame_id).max().unwrap_or(0);
    let mut by_frame: BTreeMap<u32, FrameRec> = BTreeMap::new();
    for r in &data.rows {
        if r.frame_id >= max_frame || r.label == Label::Bike {
            continue;
        }
        let e = by_frame.entry(r.frame_id).or_insert_with(|| FrameRec { frame_id: r.frame_id, peds: Vec::new(), cars: Vec::new() });
        let a = AgentRec { id: r.agent_id, x: r.x, y: r.y, vx: r.vx, vy: r.vy };
        match r.label {
            Label::Pedestrian => e.peds.push(a),
            Label::Car => e.cars.push(a),
            Label::Bike => {}
        }
    }
    let mut out: Vec<FrameRec> = by_frame.into_values().filter(|f| !f.peds.is_empty()).collect();
    for f in &mut out {
        f.peds.sort_by_key(|a| a.id);
        f.cars.sort_by_key(|a| a.id);
    }
    out
}

fn build_window(frames: &[FrameRec], s: usize) -> Option<Window> {
    let fr = &frames[s..s + SEQ];
    let ped_ids: Vec<u32> = fr[0].peds.iter().map(|a| a.id).filter(|id| fr[1..].iter().all(|f| f.peds.binary_search_by_key(id, |a| a.id).is_ok())).collect();
    if ped_ids.is_empty() {
        return None;
    }
    let n = ped_ids.len();
    let mut pos = Vec::with_capacity(SEQ * n);
    let mut vel = Vec::with_capacity(SEQ * n);
    for f in fr {
        for id in &ped_ids {
            let a = &f.peds[f.peds.binary_search_by_key(id, |a| a.id).unwrap()];
            pos.push([a.x, a.y]);
            vel.push([a.vx, a.vy]);
        }
    }
    let vehicles = fr.iter().map(|f| f.cars.iter().map(|a| [a.x, a.y, a.vx, a.vy]).collect()).collect();
    let mut frame_ids = [0u32; SEQ];
    for (k, f) in fr.iter().enumerate() {
        frame_ids[k] = f.frame_id;
    }
    Some(Window { index: 0, start: s, frame_ids, ped_ids, pos, vel, vehicles })
}
