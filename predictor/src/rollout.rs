//! The 11-step closed-loop rollout (spec `predictor.md` §4, and §7 for the RL env) for a batch
//! of groups, all stepped together: every LSTM step runs once for the stepped pedestrians of all
//! groups (test windows, or the requests of all envs of a vector step).
//!
//! A group holds up to 6 observed frames of pedestrians (with presence, for the RL env), the
//! vehicles of frames 0..=10 (true states; the AV, in the RL env, is just one more entry) and the
//! grid convention. The pedestrians present in frame 5 are predicted: observed steps 0..=5 step
//! them in the frames where they are present, steps 6..=10 feed back their mean displacement,
//! with grids from predicted positions and finite-difference velocities (including the frame-6
//! quirk of §4.3). The authors also step the pedestrians that left before frame 5, but nothing
//! uses those outputs, so here they only count as neighbours (at their observed positions).
//!
//! [`Engine::run_reusing`] reuses a recorded rollout (the exact cache, [`crate::cache`]).

use rand::Rng;

use crate::data::{DT, OBS, STEPS};
use crate::fast::{FastNet, K, Scratch};
use crate::grid::{self, Inside, SECTORS};
use crate::weights::{EMB, HID, OUT};

/// Dropout at inference (spec §0.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dropout {
    /// Eval mode (deterministic; the golden file).
    Off,
    /// Fresh Bernoulli(0.5) masks at every step for every pedestrian, as the authors run it.
    /// Drawn from a ChaCha stream seeded with `seed` (give every call a new seed).
    On { seed: u64 },
    /// Masks from a counter-based hash of `(seed, group key, pedestrian id, step, layer)`: still
    /// stochastic across inputs, but a pure function of them (cacheable, reproducible).
    Seeded { seed: u64 },
}

/// `dropout off|on|seeded` on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DropoutMode {
    Off,
    On,
    Seeded,
}

impl DropoutMode {
    pub fn with_seed(self, seed: u64) -> Dropout {
        match self {
            DropoutMode::Off => Dropout::Off,
            DropoutMode::On => Dropout::On { seed },
            DropoutMode::Seeded => Dropout::Seeded { seed },
        }
    }
}

#[inline]
pub fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The seeded-mode mask bits of one embedding layer.
#[inline]
pub fn seeded_mask(seed: u64, key: [u64; 2], ped: u32, step: usize, layer: usize) -> u64 {
    let mut h = splitmix(seed);
    h = splitmix(h ^ key[0]);
    h = splitmix(h ^ key[1]);
    h = splitmix(h ^ ped as u64);
    splitmix(h ^ (step * 3 + layer) as u64)
}

/// One group (window or env request).
#[derive(Debug, Clone, Default)]
pub struct Group {
    /// Pedestrian ids (dropout keys); rows are in this order.
    pub ids: Vec<u32>,
    /// Observed frames, frame-major `[f * n + i]`, f = 0..6.
    pub pos: Vec<[f32; 2]>,
    pub vel: Vec<[f32; 2]>,
    pub present: Vec<bool>,
    /// Vehicles `[x, y, vx, vy]` of frames 0..=10.
    pub vehicles: Vec<Vec<[f32; 4]>>,
    pub inside: Option<Inside>,
    /// Dropout key of the group (seeded mode): e.g. (scenario, frame) or (domain, window).
    pub key: [u64; 2],
}

impl Group {
    pub fn n(&self) -> usize {
        self.ids.len()
    }
    #[inline]
    fn at(&self, f: usize, i: usize) -> usize {
        f * self.ids.len() + i
    }
}

/// The prediction of one pedestrian (a row present in frame 5).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PedPrediction {
    pub row: usize,
    /// Absolute means of frames 6..=11.
    pub mu: [[f32; 2]; 6],
    /// Mean displacements of steps 5..=10.
    pub disp: [[f32; 2]; 6],
    pub sigma: [[f32; 2]; 6],
    pub rho: [f32; 6],
    /// Raw outputs `(μx, μy, s_x, s_y, r)` of steps 5..=10.
    pub raw: [[f32; OUT]; 6],
}

/// A row's inputs and output at one step: what [`Engine::run`] records and
/// [`Engine::run_reusing`] reuses.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RowStep {
    /// Position and velocity `[x, y, vx, vy]` of the row at this step's frame (what the grids used).
    pub cur: [f32; 4],
    pub d: [f32; 2],
    pub g_ped: [f32; SECTORS],
    pub g_veh: [f32; SECTORS],
    pub out: [f32; OUT],
}

/// What the network received and returned at one step for one row (conformance tests, cache fills).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepRecord {
    pub group: usize,
    pub row: usize,
    pub step: usize,
    pub io: RowStep,
}

/// Whether row `i` takes part in step `s` (as a neighbour, and stepped if predicted): at observed
/// steps the rows present in their frame, at predicted steps those present in frame 5.
#[inline]
fn active_at(g: &Group, s: usize, i: usize) -> bool {
    g.present[g.at(s.min(OBS - 1), i)]
}

/// Per-group rollout state.
#[derive(Debug, Clone, Default)]
struct GState {
    /// First row of the group in the engine's `h` / `c`.
    base: usize,
    first: Vec<usize>,
    /// Current position and velocity of each row at the current step's frame.
    cur: Vec<[f32; 4]>,
    mu_prev: Vec<[f32; 2]>,
    mu4: Vec<[f32; 2]>,
    stepped4: Vec<bool>,
    active: Vec<usize>,
    /// Predicted rows run through the LSTM: all of them, or with a record only those whose inputs
    /// left it.
    computed: Vec<bool>,
    /// Index of each predicted row in the group's prediction list.
    pred: Vec<usize>,
}

/// One row of an LSTM batch.
#[derive(Debug, Clone, Copy)]
struct BatchRow {
    /// Row in the engine's `h` / `c`.
    state: usize,
    d: [f32; 2],
    g_ped: [f32; SECTORS],
    g_veh: [f32; SECTORS],
    masks: Option<[u64; 3]>,
}

/// A row stepped at the current step: its inputs and output, and whether both come from a record.
#[derive(Debug, Clone, Copy)]
struct Stepped {
    group: usize,
    row: usize,
    io: RowStep,
    reused: bool,
}

/// The network with the hidden and cell states of all rows of a rollout.
#[derive(Debug, Clone)]
struct Lstm {
    net: FastNet,
    scratch: Scratch,
    h: Vec<f32>,
    c: Vec<f32>,
    hb: Vec<f32>,
    cb: Vec<f32>,
    ob: Vec<[f32; OUT]>,
}

impl Lstm {
    /// One LSTM step of `rows`, updating their states; the outputs go to `self.ob[..rows.len()]`.
    fn step(&mut self, rows: &[BatchRow]) {
        let m = rows.len();
        self.scratch.x.resize(m * K, 0.0);
        self.cb.resize(m * HID, 0.0);
        self.hb.resize(m * HID, 0.0);
        self.ob.resize(m, [0.0; OUT]);
        for (r, b) in rows.iter().enumerate() {
            let xr = &mut self.scratch.x[r * K..(r + 1) * K];
            self.net.embed(b.d, &b.g_ped, &b.g_veh, b.masks, &mut xr[..3 * EMB]);
            let st = b.state * HID..(b.state + 1) * HID;
            xr[3 * EMB..].copy_from_slice(&self.h[st.clone()]);
            self.cb[r * HID..(r + 1) * HID].copy_from_slice(&self.c[st]);
        }
        self.net.step(m, &mut self.scratch, &mut self.cb, &mut self.hb, &mut self.ob);
        for (r, b) in rows.iter().enumerate() {
            let st = b.state * HID..(b.state + 1) * HID;
            self.h[st.clone()].copy_from_slice(&self.hb[r * HID..(r + 1) * HID]);
            self.c[st].copy_from_slice(&self.cb[r * HID..(r + 1) * HID]);
        }
    }
}

/// Reusable rollout engine.
#[derive(Debug, Clone)]
pub struct Engine {
    lstm: Lstm,
    stepped: Vec<Stepped>,
    batch: Vec<BatchRow>,
    /// Rows that left their record at the current step: `(group, row)`.
    fresh: Vec<(usize, usize)>,
    neigh: Vec<[f32; 4]>,
}

impl Engine {
    pub fn new(net: FastNet) -> Engine {
        Engine {
            lstm: Lstm { net, scratch: Scratch::default(), h: Vec::new(), c: Vec::new(), hb: Vec::new(), cb: Vec::new(), ob: Vec::new() },
            stepped: Vec::new(),
            batch: Vec::new(),
            fresh: Vec::new(),
            neigh: Vec::new(),
        }
    }

    /// Predicts every group of `groups`; `out[g]` gets one prediction per row present in frame 5,
    /// in row order. `trace`, if given, receives every step's inputs and outputs.
    pub fn predict(&mut self, groups: &[Group], dropout: Dropout, out: &mut Vec<Vec<PedPrediction>>, trace: Option<&mut Vec<StepRecord>>) {
        self.rollout(groups, None, dropout, out, trace);
    }

    /// [`Engine::run`] reusing recorded rollouts: `records[g][step * n + row]` is the trace of
    /// group `g` *without the last vehicle of every step* (the AV), `None` where a row is not
    /// stepped. A row's step is reused as long as its inputs equal the record's: its LSTM state
    /// and dropout masks are then those of the record too, and the fast path computes a row the
    /// same whatever it is batched with, so the result is bit for bit that of [`Engine::run`].
    /// The pedestrian grid can only differ once some neighbour has moved off its recorded state,
    /// and the vehicle grid (a max-pool, so order does not matter) only by the last vehicle. A row
    /// whose inputs differ replays its recorded steps to rebuild its LSTM state, then is computed
    /// from there on. Not for dropout `on`. Returns, per group, how many predicted rows were
    /// computed.
    pub fn run_reusing(&mut self, groups: &[Group], records: &[&[Option<RowStep>]], dropout: Dropout, out: &mut Vec<Vec<PedPrediction>>) -> Vec<usize> {
        assert!(!matches!(dropout, Dropout::On { .. }), "fresh dropout masks cannot be reused");
        assert_eq!(groups.len(), records.len());
        self.rollout(groups, Some(records), dropout, out, None)
    }

    fn rollout(
        &mut self,
        groups: &[Group],
        records: Option<&[&[Option<RowStep>]]>,
        dropout: Dropout,
        out: &mut Vec<Vec<PedPrediction>>,
        mut trace: Option<&mut Vec<StepRecord>>,
    ) -> Vec<usize> {
        let total: usize = groups.iter().map(|g| g.n()).sum();
        self.lstm.h.clear();
        self.lstm.h.resize(total * HID, 0.0);
        self.lstm.c.clear();
        self.lstm.c.resize(total * HID, 0.0);
        let mut rng = match dropout {
            Dropout::On { seed } => Some(<rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(seed)),
            _ => None,
        };
        let mut masks = |g: &Group, i: usize, s: usize| match dropout {
            Dropout::Off => None,
            Dropout::On { .. } => {
                let rng = rng.as_mut().unwrap();
                Some([rng.next_u64(), rng.next_u64(), rng.next_u64()])
            }
            Dropout::Seeded { seed } => Some([0, 1, 2].map(|l| seeded_mask(seed, g.key, g.ids[i], s, l))),
        };
        let mut st: Vec<GState> = Vec::with_capacity(groups.len());
        let mut base = 0;
        out.clear();
        for g in groups {
            let n = g.n();
            let predicted: Vec<usize> = (0..n).filter(|&i| g.present[g.at(OBS - 1, i)]).collect();
            let mut pred = vec![usize::MAX; n];
            for (k, &i) in predicted.iter().enumerate() {
                pred[i] = k;
            }
            st.push(GState {
                base,
                first: (0..n).map(|i| (0..OBS).find(|&f| g.present[g.at(f, i)]).unwrap_or(OBS)).collect(),
                cur: vec![[0.0; 4]; n],
                mu_prev: vec![[0.0; 2]; n],
                mu4: vec![[0.0; 2]; n],
                stepped4: vec![false; n],
                active: Vec::with_capacity(n),
                computed: vec![records.is_none(); n],
                pred,
            });
            base += n;
            out.push(
                predicted
                    .into_iter()
                    .map(|row| PedPrediction { row, mu: [[0.0; 2]; 6], disp: [[0.0; 2]; 6], sigma: [[0.0; 2]; 6], rho: [0.0; 6], raw: [[0.0; OUT]; 6] })
                    .collect(),
            );
        }

        for s in 0..STEPS {
            self.stepped.clear();
            self.fresh.clear();
            for (gi, g) in groups.iter().enumerate() {
                let gs = &mut st[gi];
                let n = g.n();
                let rec = records.map(|r| r[gi]);
                gs.active.clear();
                for i in 0..n {
                    if active_at(g, s, i) {
                        gs.active.push(i);
                        if s < OBS {
                            let (p, v) = (g.pos[g.at(s, i)], g.vel[g.at(s, i)]);
                            gs.cur[i] = [p[0], p[1], v[0], v[1]];
                        }
                    }
                }
                let inside = g.inside.unwrap_or(Inside::Skip);
                self.neigh.clear();
                self.neigh.extend(gs.active.iter().map(|&i| gs.cur[i]));
                // Only the predicted rows go through the network: the outputs of the others feed
                // nothing (they count only as neighbours, at their observed positions).
                let predicted = |i: usize| gs.pred[i] != usize::MAX;
                let recorded = |r: &[Option<RowStep>], i: usize| r[s * n + i].expect("stepped rows are recorded");
                let moved = rec.is_some_and(|r| gs.active.iter().any(|&i| predicted(i) && gs.cur[i] != recorded(r, i).cur));
                let vehicles = &g.vehicles[s];
                for (a, &i) in gs.active.iter().enumerate() {
                    if !predicted(i) {
                        continue;
                    }
                    let me = gs.cur[i];
                    let (p, v) = ([me[0], me[1]], [me[2], me[3]]);
                    let io = match rec {
                        Some(r) if !gs.computed[i] => {
                            let r = recorded(r, i);
                            let mut io = r;
                            if moved {
                                io.g_ped = grid::grid(p, v, &self.neigh, Some(a), grid::PED, inside);
                            }
                            if let Some(av) = vehicles.last() {
                                grid::pool(&mut io.g_veh, p, v, [av[0], av[1]], [av[2], av[3]], grid::VEH, inside);
                            }
                            if io.g_ped == r.g_ped && io.g_veh == r.g_veh {
                                self.stepped.push(Stepped { group: gi, row: i, io, reused: true });
                                continue;
                            }
                            gs.computed[i] = true;
                            self.fresh.push((gi, i));
                            io
                        }
                        _ => {
                            let d = if s < OBS {
                                if gs.first[i] == s {
                                    [0.0, 0.0]
                                } else {
                                    // Plain frame difference; an absent previous frame reads as zeros (§7).
                                    let p = g.pos[g.at(s, i)];
                                    let q = if g.present[g.at(s - 1, i)] { g.pos[g.at(s - 1, i)] } else { [0.0, 0.0] };
                                    [p[0] - q[0], p[1] - q[1]]
                                }
                            } else {
                                gs.mu_prev[i]
                            };
                            let g_ped = grid::grid(p, v, &self.neigh, Some(a), grid::PED, inside);
                            let g_veh = grid::grid(p, v, vehicles, None, grid::VEH, inside);
                            RowStep { cur: me, d, g_ped, g_veh, out: [0.0; OUT] }
                        }
                    };
                    self.stepped.push(Stepped { group: gi, row: i, io, reused: false });
                }
            }
            // Rows that left their record rebuild their LSTM state from the recorded steps.
            for t in 0..s {
                self.batch.clear();
                for &(gi, i) in &self.fresh {
                    let g = &groups[gi];
                    if active_at(g, t, i) {
                        let r = records.expect("fresh rows have records")[gi][t * g.n() + i].expect("stepped rows are recorded");
                        self.batch.push(BatchRow { state: st[gi].base + i, d: r.d, g_ped: r.g_ped, g_veh: r.g_veh, masks: masks(g, i, t) });
                    }
                }
                if !self.batch.is_empty() {
                    self.lstm.step(&self.batch);
                }
            }
            self.batch.clear();
            for x in self.stepped.iter().filter(|x| !x.reused) {
                let io = &x.io;
                let m = masks(&groups[x.group], x.row, s);
                self.batch.push(BatchRow { state: st[x.group].base + x.row, d: io.d, g_ped: io.g_ped, g_veh: io.g_veh, masks: m });
            }
            if !self.batch.is_empty() {
                self.lstm.step(&self.batch);
            }
            let mut outputs = self.lstm.ob.iter();
            // Advance the rollout.
            for x in self.stepped.iter_mut() {
                if !x.reused {
                    x.io.out = *outputs.next().expect("one output per computed row");
                }
                let (gi, i, o) = (x.group, x.row, x.io.out);
                let gs = &mut st[gi];
                let mu = [o[0], o[1]];
                if let Some(t) = trace.as_deref_mut() {
                    t.push(StepRecord { group: gi, row: i, step: s, io: x.io });
                }
                let g = &groups[gi];
                if s == OBS - 2 {
                    gs.mu4[i] = mu;
                    gs.stepped4[i] = true;
                }
                if s >= OBS - 1 {
                    let k = s - (OBS - 1);
                    let (prev, prev_for_vel) = if s == OBS - 1 {
                        let p5 = g.pos[g.at(OBS - 1, i)];
                        // A5 (§4.3): the model's own one-step prediction of frame 5.
                        let a5 = if gs.first[i] == OBS - 1 {
                            p5
                        } else {
                            let (p4, m4) = if gs.stepped4[i] { (g.pos[g.at(OBS - 2, i)], gs.mu4[i]) } else { ([0.0; 2], [0.0; 2]) };
                            [m4[0] + p4[0], m4[1] + p4[1]]
                        };
                        (p5, a5)
                    } else {
                        let p = [gs.cur[i][0], gs.cur[i][1]];
                        (p, p)
                    };
                    let next = [mu[0] + prev[0], mu[1] + prev[1]];
                    let vel = [(next[0] - prev_for_vel[0]) / DT, (next[1] - prev_for_vel[1]) / DT];
                    // This becomes the state of frame s + 1 for the next step's grids.
                    gs.cur[i] = [next[0], next[1], vel[0], vel[1]];
                    let pred = &mut out[gi][gs.pred[i]];
                    pred.mu[k] = next;
                    pred.disp[k] = mu;
                    pred.sigma[k] = [o[2].exp(), o[3].exp()];
                    pred.rho[k] = o[4].tanh();
                    pred.raw[k] = o;
                }
                gs.mu_prev[i] = mu;
            }
        }
        st.iter().zip(out.iter()).map(|(gs, preds)| preds.iter().filter(|p| gs.computed[p.row]).count()).collect()
    }
}

/// The group of a test/train window (training/test grid convention unless `inside` says
/// otherwise); `key` is the seeded-dropout key.
pub fn window_group(w: &crate::data::Window, inside: Inside, key: [u64; 2]) -> Group {
    let n = w.n();
    Group {
        ids: w.ped_ids.clone(),
        pos: w.pos[..OBS * n].to_vec(),
        vel: w.vel[..OBS * n].to_vec(),
        present: vec![true; OBS * n],
        vehicles: w.vehicles[..STEPS].to_vec(),
        inside: Some(inside),
        key,
    }
}

/// One row's network input at one step: displacement `d`, pedestrian grid, vehicle grid.
pub type RecordedInput = ([f32; 2], [f32; SECTORS], [f32; SECTORS]);

/// Runs the network alone on recorded per-step inputs `steps[s][row] = (d, g_ped, g_veh)` (every
/// row stepped at every step, dropout off); returns the raw outputs `[s][row]`.
pub fn run_recorded(net: &FastNet, steps: &[Vec<RecordedInput>]) -> Vec<Vec<[f32; OUT]>> {
    run_recorded_masked(net, steps, None)
}

/// [`run_recorded`] with dropout masks `masks(step, row)` (bits per embedding, order e_pos, e_ped, e_veh).
pub fn run_recorded_masked(net: &FastNet, steps: &[Vec<RecordedInput>], masks: Option<&dyn Fn(usize, usize) -> [u64; 3]>) -> Vec<Vec<[f32; OUT]>> {
    let n = steps.first().map_or(0, |s| s.len());
    let mut scratch = Scratch::default();
    let mut h = vec![0.0f32; n * HID];
    let mut c = vec![0.0f32; n * HID];
    let mut hb = vec![0.0f32; n * HID];
    let mut o = vec![[0.0f32; OUT]; n];
    let mut all = Vec::new();
    for (s, st) in steps.iter().enumerate() {
        scratch.x.resize(n * K, 0.0);
        for (r, (d, gp, gv)) in st.iter().enumerate() {
            let xr = &mut scratch.x[r * K..(r + 1) * K];
            net.embed(*d, gp, gv, masks.map(|m| m(s, r)), &mut xr[..3 * EMB]);
            xr[3 * EMB..].copy_from_slice(&h[r * HID..(r + 1) * HID]);
        }
        net.step(n, &mut scratch, &mut c, &mut hb, &mut o);
        h.copy_from_slice(&hb);
        all.push(o.clone());
    }
    all
}
