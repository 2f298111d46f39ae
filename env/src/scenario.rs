//! Scenario extraction and splits, exactly as the authors' `DataLoader` rebuilds its pickles
//! (spec `environment.md` §2–§3): one scenario per car of the recording, that car being the ego.

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use crate::dataset::{DataError, Dataset, Label};

/// Data frames in a per-agent array row: `[x, y, vx, vy, timestamp]` (column 4 is 0.5 in the
/// constant-velocity extension, as in the authors' `extend_traj`).
pub type AgentState = [f32; 5];

/// Which part of the dataset a scenario belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, PartialOrd, Ord)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Validation,
    Train,
    Test,
}

impl Split {
    pub fn name(self) -> &'static str {
        match self {
            Split::Validation => "validation",
            Split::Train => "train",
            Split::Test => "test",
        }
    }
}

/// How the scenario list is cut; every number is the authors' (spec §2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SplitConfig {
    /// Vehicles at the end of the recording dropped before splitting (the code drops 20, its comment says 30).
    pub dropped_tail: usize,
    /// Fraction of scenarios before the test split (`int(n·0.8)`).
    pub train_total_fraction: f64,
    /// Fraction of that part used for validation, taken from its front (`int(n_train_total·0.2)`).
    pub validation_fraction: f64,
    /// Scenario indices removed from every split ("overlapping agents" in the authors' code).
    pub excluded: Vec<usize>,
    /// Array caps: observation padding sizes (`sim.max_human_num`, `sim.max_vehicle_num`).
    pub max_pedestrians: usize,
    pub max_vehicles: usize,
    /// Constant-velocity extension length: `extended_time_out + pred_len + 1` frames.
    pub extension_frames: usize,
}

pub const AUTHORS_EXCLUDED: [usize; 10] = [23, 145, 193, 194, 220, 250, 251, 272, 273, 309];

impl Default for SplitConfig {
    fn default() -> Self {
        SplitConfig {
            dropped_tail: 20,
            train_total_fraction: 0.8,
            validation_fraction: 0.2,
            excluded: AUTHORS_EXCLUDED.to_vec(),
            max_pedestrians: 60,
            max_vehicles: 15,
            extension_frames: 37,
        }
    }
}

/// Dense per-frame arrays of one class of agents (spec §3): `state[frame][agent]`, with a
/// presence mask. Columns are agents in order of first appearance.
#[derive(Debug, Clone)]
pub struct AgentArrays {
    pub ids: Vec<u32>,
    pub n_frames: usize,
    pub state: Vec<AgentState>,
    pub mask: Vec<bool>,
}

impl AgentArrays {
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// The state of agent `i` at `frame`, if present (frames past the array end are absent).
    #[inline]
    pub fn get(&self, frame: usize, i: usize) -> Option<&AgentState> {
        if frame >= self.n_frames {
            return None;
        }
        let k = frame * self.ids.len() + i;
        if self.mask[k] { Some(&self.state[k]) } else { None }
    }

    #[inline]
    pub fn present(&self, frame: usize, i: usize) -> bool {
        frame < self.n_frames && self.mask[frame * self.ids.len() + i]
    }

    /// The authors' `extend_traj`: agents present in the last data frame keep walking at that
    /// frame's velocity for `ext` more frames, in float32.
    fn extend(&mut self, data_len: usize, ext: usize) {
        let n = self.ids.len();
        let last = data_len - 1;
        self.state.resize((data_len + ext) * n, [0.0; 5]);
        self.mask.resize((data_len + ext) * n, false);
        for i in 0..n {
            if !self.mask[last * n + i] {
                continue;
            }
            let v = [self.state[last * n + i][2], self.state[last * n + i][3]];
            for t in 1..=ext {
                let prev = self.state[(last + t - 1) * n + i];
                self.state[(last + t) * n + i] = [prev[0] + 0.5 * v[0], prev[1] + 0.5 * v[1], v[0], v[1], 0.5];
                self.mask[(last + t) * n + i] = true;
            }
        }
        self.n_frames = data_len + ext;
    }
}

/// One usable scenario: the ego car's life in the recording plus everyone around it.
#[derive(Debug, Clone)]
pub struct Scenario {
    /// Global scenario index = ego vehicle id − first car id (1116).
    pub id: usize,
    pub split: Split,
    pub vehicle_id: u32,
    /// L: the number of data frames in which the ego exists.
    pub length: usize,
    /// Dataset `frame_id` of each data frame (extension frames have none).
    pub dataset_frames: Vec<u32>,
    /// The ego's own track, extended: `ego[frame]`.
    pub ego: Vec<AgentState>,
    pub pedestrians: AgentArrays,
    /// Other cars (the ego excluded).
    pub vehicles: AgentArrays,
    /// The ego position in the last data frame L−1, float32.
    pub goal: [f32; 2],
    /// A mirror image of the recorded scenario ([`Scenario::mirrored`]), not the recording itself.
    pub mirrored: bool,
}

impl Scenario {
    /// The ego position at the last observed history frame (`H−1 = 5`), where episodes start.
    pub fn start(&self) -> [f32; 2] {
        [self.ego[crate::HISTORY - 1][0], self.ego[crate::HISTORY - 1][1]]
    }

    /// The scenario reflected across the line through its start and goal: every track
    /// (positions and velocities) mirrored, start, goal, timing and presence kept. The same trip
    /// with the crowd on the other side: a new scene the simulator treats exactly as a recorded
    /// one (its dynamics, reward and ego-frame inputs have no handedness). A scenario whose goal is
    /// its start mirrors across the x axis through it.
    pub fn mirrored(&self) -> Scenario {
        let [sx, sy] = self.start().map(f64::from);
        let (dx, dy) = (f64::from(self.goal[0]) - sx, f64::from(self.goal[1]) - sy);
        let n = dx.hypot(dy);
        let (ux, uy) = if n > 1e-6 { (dx / n, dy / n) } else { (1.0, 0.0) };
        // The reflection 2uuᵀ − I, symmetric: [[a, b], [b, c]].
        let (a, b, c) = (2.0 * ux * ux - 1.0, 2.0 * ux * uy, 2.0 * uy * uy - 1.0);
        let reflect = |s: &AgentState| {
            let (px, py) = (f64::from(s[0]) - sx, f64::from(s[1]) - sy);
            let (vx, vy) = (f64::from(s[2]), f64::from(s[3]));
            [(sx + a * px + b * py) as f32, (sy + b * px + c * py) as f32, (a * vx + b * vy) as f32, (b * vx + c * vy) as f32, s[4]]
        };
        let arrays = |g: &AgentArrays| AgentArrays {
            ids: g.ids.clone(),
            n_frames: g.n_frames,
            state: g.state.iter().zip(&g.mask).map(|(s, &present)| if present { reflect(s) } else { *s }).collect(),
            mask: g.mask.clone(),
        };
        // Every field named: a field added later must say whether it mirrors.
        Scenario {
            id: self.id,
            split: self.split,
            vehicle_id: self.vehicle_id,
            length: self.length,
            dataset_frames: self.dataset_frames.clone(),
            ego: self.ego.iter().map(reflect).collect(),
            pedestrians: arrays(&self.pedestrians),
            vehicles: arrays(&self.vehicles),
            goal: self.goal,
            mirrored: !self.mirrored,
        }
    }
}

/// Which scenarios training episodes are drawn from (`[run] training_scenarios`); validation
/// and test always use the recorded ones.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrainingScenarios {
    /// The split's recorded scenarios (the authors').
    #[default]
    Recorded,
    /// Each recorded scenario and its mirror image across its start–goal line (ours): twice
    /// the scenes to learn from (measured on the best recipe: no gain on test; docs/results.md).
    RecordedAndMirrored,
}

/// Why a scenario index is not used.
#[derive(Debug, Clone, Serialize)]
pub struct Excluded {
    pub id: usize,
    pub vehicle_id: u32,
    pub reason: &'static str,
}

/// All usable scenarios of the dataset, ascending by id, plus the excluded ones with reasons.
#[derive(Debug, Clone)]
pub struct ScenarioSet {
    pub scenarios: Vec<Scenario>,
    pub excluded: Vec<Excluded>,
}

impl ScenarioSet {
    /// Extracts every scenario of `data` (spec §2).
    pub fn extract(data: &Dataset, cfg: &SplitConfig) -> Result<ScenarioSet, DataError> {
        let fail = |message: String| DataError { file: data.path.clone(), line: None, message };
        // The preprocessing keeps frames min..max−1: the very last frame is dropped.
        let max_frame = data.rows.iter().map(|r| r.frame_id).max().unwrap_or(0);
        let mut by_frame: HashMap<u32, Vec<usize>> = HashMap::new();
        let mut car_order: Vec<u32> = Vec::new();
        let mut car_frames: HashMap<u32, Vec<usize>> = HashMap::new();
        for (k, row) in data.rows.iter().enumerate() {
            if row.frame_id == max_frame || row.label == Label::Bike {
                continue;
            }
            by_frame.entry(row.frame_id).or_default().push(k);
            if row.label == Label::Car {
                car_frames
                    .entry(row.agent_id)
                    .or_insert_with(|| {
                        car_order.push(row.agent_id);
                        Vec::new()
                    })
                    .push(k);
            }
        }
        // The authors walk rows in file order (sorted by agent, then frame); a frame's agents
        // therefore come in ascending id order. Sort defensively for files in another order.
        for rows in by_frame.values_mut() {
            rows.sort_by_key(|&k| data.rows[k].agent_id);
        }
        let n_total = car_order
            .len()
            .checked_sub(cfg.dropped_tail)
            .ok_or_else(|| fail(format!("the dataset has {} cars, fewer than the {} dropped at its end", car_order.len(), cfg.dropped_tail)))?;
        let n_train_total = (n_total as f64 * cfg.train_total_fraction) as usize;
        let n_val = (n_train_total as f64 * cfg.validation_fraction) as usize;

        let mut scenarios = Vec::new();
        let mut excluded = Vec::new();
        for (id, &vehicle_id) in car_order.iter().enumerate() {
            if id >= n_total {
                excluded.push(Excluded { id, vehicle_id, reason: "dropped: one of the last vehicles of the recording (incomplete trajectories)" });
                continue;
            }
            if cfg.excluded.contains(&id) {
                excluded.push(Excluded { id, vehicle_id, reason: "excluded by the authors: overlapping agents" });
                continue;
            }
            let split = if id < n_val {
                Split::Validation
            } else if id < n_train_total {
                Split::Train
            } else {
                Split::Test
            };
            let mut ego_rows = car_frames[&vehicle_id].clone();
            ego_rows.sort_by_key(|&k| data.rows[k].frame_id);
            let scenario = build_scenario(data, cfg, id, split, vehicle_id, &ego_rows, &by_frame).map_err(fail)?;
            scenarios.push(scenario);
        }
        Ok(ScenarioSet { scenarios, excluded })
    }

    pub fn split(&self, split: Split) -> impl Iterator<Item = &Scenario> {
        self.scenarios.iter().filter(move |s| s.split == split)
    }

    pub fn by_id(&self, id: usize) -> Option<&Scenario> {
        self.scenarios.iter().find(|s| s.id == id)
    }
}

fn build_scenario(
    data: &Dataset,
    cfg: &SplitConfig,
    id: usize,
    split: Split,
    vehicle_id: u32,
    ego_rows: &[usize],
    by_frame: &HashMap<u32, Vec<usize>>,
) -> Result<Scenario, String> {
    let length = ego_rows.len();
    if length < crate::HISTORY + 1 {
        return Err(format!("scenario {id} (vehicle {vehicle_id}) has only {length} frames"));
    }
    let dataset_frames: Vec<u32> = ego_rows.iter().map(|&k| data.rows[k].frame_id).collect();
    let state = |k: usize| {
        let r = &data.rows[k];
        [r.x, r.y, r.vx, r.vy, r.timestamp]
    };
    let mut ego: Vec<AgentState> = ego_rows.iter().map(|&k| state(k)).collect();

    let arrays = |label: Label, cap: usize, what: &str| -> Result<AgentArrays, String> {
        let mut ids: Vec<u32> = Vec::new();
        let mut column: HashMap<u32, usize> = HashMap::new();
        let mut entries: Vec<(usize, usize, AgentState)> = Vec::new();
        for (f, frame) in dataset_frames.iter().enumerate() {
            for &k in by_frame.get(frame).map(Vec::as_slice).unwrap_or(&[]) {
                let r = &data.rows[k];
                if r.label != label || r.agent_id == vehicle_id {
                    continue;
                }
                let i = *column.entry(r.agent_id).or_insert_with(|| {
                    ids.push(r.agent_id);
                    ids.len() - 1
                });
                entries.push((f, i, state(k)));
            }
        }
        if ids.len() > cap {
            return Err(format!("scenario {id} has {} {what}, more than the cap of {cap}", ids.len()));
        }
        let n = ids.len();
        let mut a = AgentArrays { ids, n_frames: length, state: vec![[0.0; 5]; length * n], mask: vec![false; length * n] };
        for (f, i, s) in entries {
            a.state[f * n + i] = s;
            a.mask[f * n + i] = true;
        }
        a.extend(length, cfg.extension_frames);
        Ok(a)
    };
    let pedestrians = arrays(Label::Pedestrian, cfg.max_pedestrians, "pedestrians")?;
    let vehicles = arrays(Label::Car, cfg.max_vehicles, "other vehicles")?;

    let goal = [ego[length - 1][0], ego[length - 1][1]];
    let v = [ego[length - 1][2], ego[length - 1][3]];
    for _ in 0..cfg.extension_frames {
        let p = *ego.last().unwrap();
        ego.push([p[0] + 0.5 * v[0], p[1] + 0.5 * v[1], v[0], v[1], 0.5]);
    }
    Ok(Scenario { id, split, vehicle_id, length, dataset_frames, ego, pedestrians, vehicles, goal, mirrored: false })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testkit::{Track, scenarios, standing, walking};

    #[test]
    fn columns_follow_first_appearance_and_the_extension_walks_on() {
        let list = scenarios(&[
            walking("car", 1116, 10..30, 0.0, 0.0, 2.0, 0.0),
            standing("car", 1117, 0..12, 50.0, 50.0),
            standing("ped", 7, 15..30, 3.0, 3.0),
            walking("ped", 9, 5..29, 1.0, 1.0, 0.0, 1.0),
            standing("bike", 5, 10..30, 2.0, 2.0),
        ]);
        let s = &list[0];
        assert_eq!((s.id, s.vehicle_id, s.length), (0, 1116, 20));
        // Pedestrian 9 appears first (frame 10 of the data = env frame 0), then 7; bikes are ignored.
        assert_eq!(s.pedestrians.ids, vec![9, 7]);
        assert_eq!(s.vehicles.ids, vec![1117]);
        assert!(s.vehicles.present(1, 0) && !s.vehicles.present(2, 0));
        assert!(!s.pedestrians.present(4, 1) && s.pedestrians.present(5, 1));
        // Goal = last data position; the ego extension continues at the last velocity.
        assert_eq!(s.goal, [19.0, 0.0]);
        assert_eq!(s.ego.len(), 20 + 37);
        assert_eq!(s.ego[20 + 36], [19.0 + 37.0, 0.0, 2.0, 0.0, 0.5]);
        // Pedestrian 9 leaves before the last data frame: not extended. Pedestrian 7 stands on.
        assert_eq!(s.pedestrians.get(19, 0), None);
        assert_eq!(s.pedestrians.get(56, 1), Some(&[3.0, 3.0, 0.0, 0.0, 0.5]));
        assert_eq!(s.pedestrians.get(57, 1), None);
        assert_eq!(s.start(), [5.0, 0.0]);
        // The other car is an ego of its own scenario.
        assert_eq!(list[1].vehicles.ids, vec![1116]);
    }

    #[test]
    fn a_mirror_image_keeps_start_goal_and_timing_and_swaps_the_sides_of_the_path() {
        // The ego drives from (0, 0) to (7, 7), diagonally; a pedestrian walks across its path.
        let list = scenarios(&[walking("car", 1116, 0..20, -2.5, -2.5, 1.0, 1.0), walking("ped", 7, 3..20, 2.0, 0.0, -0.5, 0.5)]);
        let s = &list[0];
        let m = s.mirrored();
        assert!(m.mirrored && !s.mirrored);
        assert_eq!((m.id, m.split, m.length, m.goal), (s.id, s.split, s.length, s.goal));
        assert_eq!(m.start(), s.start());
        let side = |p: &AgentState| {
            let (start, goal) = (s.start(), s.goal);
            (goal[0] - start[0]) * (p[1] - start[1]) - (goal[1] - start[1]) * (p[0] - start[0])
        };
        for f in 0..s.pedestrians.n_frames {
            assert_eq!(m.pedestrians.present(f, 0), s.pedestrians.present(f, 0), "frame {f}");
            let (Some(p), Some(q)) = (s.pedestrians.get(f, 0), m.pedestrians.get(f, 0)) else { continue };
            // Mirrored across y = x here: (x, y) -> (y, x), velocities alike, time unchanged.
            for (got, want) in q.iter().zip([p[1], p[0], p[3], p[2], p[4]]) {
                assert!((got - want).abs() < 1e-5, "frame {f}: {q:?} against {p:?}");
            }
            assert!((side(q) + side(p)).abs() < 1e-4);
        }
        // The ego's own track lies on the line: it is its own mirror image.
        for (a, b) in s.ego.iter().zip(&m.ego) {
            assert!(a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5), "{a:?} against {b:?}");
        }
        // Twice is the identity, up to rounding, and no longer marked.
        let back = m.mirrored();
        assert!(!back.mirrored);
        assert!(back.pedestrians.state.iter().zip(&s.pedestrians.state).all(|(a, b)| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5)));
    }

    #[test]
    fn authors_split_sizes_and_exclusions() {
        // 331 cars, each alone in its own 8 frames.
        let cars: Vec<Track> = (0..331).map(|k| standing("car", 1116 + k, 8 * k..8 * k + 8, k as f32, 0.0)).collect();
        let mut rows = String::from("frame_id,agent_id,pos_x,pos_y,label,scene_id,timestamp,vel_x,vel_y\n");
        for t in &cars {
            for &(f, x, y, _, _) in &t.rows {
                rows += &format!("{f},{},{x},{y},car,0,{},0,0\n", t.id, f as f32 * 0.5);
            }
        }
        rows += &format!("{},1,0,0,ped,0,0,0,0\n", 8 * 331);
        let data = crate::Dataset::parse(std::path::Path::new("s.csv"), &rows).unwrap();
        let set = ScenarioSet::extract(&data, &SplitConfig::default()).unwrap();
        let count = |sp| set.split(sp).count();
        assert_eq!((count(Split::Validation), count(Split::Train), count(Split::Test)), (48, 195, 58));
        assert_eq!(set.excluded.len(), 30);
        assert!(set.by_id(48).is_some_and(|s| s.split == Split::Validation));
        assert!(set.by_id(49).is_some_and(|s| s.split == Split::Train));
        assert!(set.by_id(248).is_some_and(|s| s.split == Split::Test));
        assert!(set.by_id(23).is_none() && set.by_id(311).is_none());
        let reason = |id| set.excluded.iter().find(|e| e.id == id).unwrap().reason;
        assert!(reason(23).contains("overlapping"));
        assert!(reason(330).contains("last vehicles"));
    }

    #[test]
    fn too_many_pedestrians_is_an_error_not_a_truncation() {
        let mut tracks = vec![standing("car", 1116, 0..10, 0.0, 0.0)];
        tracks.extend((0..61).map(|i| standing("ped", i + 1, 0..10, i as f32, 5.0)));
        let mut text = String::from("frame_id,agent_id,pos_x,pos_y,label,scene_id,timestamp,vel_x,vel_y\n");
        for t in &tracks {
            for &(f, x, y, _, _) in &t.rows {
                text += &format!("{f},{},{x},{y},{},0,0,0,0\n", t.id, t.label);
            }
        }
        text += "10,999,0,0,ped,0,0,0,0\n";
        let data = crate::Dataset::parse(std::path::Path::new("s.csv"), &text).unwrap();
        let cfg = SplitConfig { dropped_tail: 0, excluded: vec![], ..SplitConfig::default() };
        let e = ScenarioSet::extract(&data, &cfg).unwrap_err();
        assert!(e.message.contains("61 pedestrians, more than the cap of 60"), "{e}");
    }
}
