//! Training PCG (NLL) and UAW-PCG (NLL + W·MD, W = 10) with burn (spec `predictor.md` §5):
//! closed-loop rollout with gradients through the fed-back means and the LSTM state (grids from
//! detached values, vehicles at world positions — the clean variant of §5.4), loss over all 11
//! steps, batches of 10 windows (one optimiser step each, the 10 windows stepped together as
//! independent rows, which equals the authors' per-window gradient accumulation), RMSprop
//! lr 1e-3, α 0.99, ε 1e-8, no momentum, no clipping, no schedule. Ours, behind options:
//! a cosine-annealed rate (`--lr-schedule cosine`), fine-tuning from given weights (`--init`),
//! training without the dropout layers (`--no-dropout`) and another W (`--md-weight`).
//!
//! Unlike the authors, the checkpoint is selected on our validation split (see [`crate::data`]):
//! after every epoch the fast path evaluates validation ADE (dropout on, fixed seed, the way the
//! model is used), and the best epoch is written to `--out`. The test split is never touched here.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, RmsPropConfig};
use burn::tensor::{Device, Tensor, TensorData};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::data::{DT, OBS, STEPS, Window, WindowSet, WindowSplit};
use crate::eval::evaluate;
use crate::fast::FastNet;
use crate::grid::{self, Inside};
use crate::model::{PcgConfig, PcgModel, loss_terms};
use crate::rollout::Dropout;
use crate::weights::{EMB, HID, Params};

/// Weight of the Mahalanobis term in UAW-PCG (hard-coded by the authors, §10.9).
pub const MD_WEIGHT: f64 = 10.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LossKind {
    /// PCG: NLL only.
    Nll,
    /// UAW-PCG: NLL + 10·Mahalanobis distance.
    Uaw,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OptimizerKind {
    /// The authors' optimiser (spec §5.2).
    Rmsprop,
    Adam,
}

/// Learning rate over the epochs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    /// The authors' constant rate (spec §5.2).
    Constant,
    /// Cosine annealing from `lr` at epoch 0 to `lr_min` at the last epoch (ours: a constant
    /// RMSprop rate of 1e-3 keeps the weights wandering, so the last epochs are no better than
    /// the middle ones).
    Cosine,
}

impl LrSchedule {
    /// The rate for `epoch` of a run of `epochs`.
    pub fn lr(self, lr: f64, lr_min: f64, epoch: usize, epochs: usize) -> f64 {
        match self {
            LrSchedule::Constant => lr,
            LrSchedule::Cosine => {
                let progress = if epochs <= 1 { 1.0 } else { epoch as f64 / (epochs - 1) as f64 };
                lr_min + 0.5 * (lr - lr_min) * (1.0 + (std::f64::consts::PI * progress).cos())
            }
        }
    }
}

#[derive(Debug, Clone)]
pub struct TrainConfig {
    pub loss: LossKind,
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub lr_schedule: LrSchedule,
    /// The final rate of the cosine schedule.
    pub lr_min: f64,
    pub optimizer: OptimizerKind,
    /// Start from these weights instead of a fresh initialisation (fine-tuning); ignored on resume.
    pub init: Option<PathBuf>,
    /// The authors' three dropout layers (p = 0.5) during training. Ours: `false` trains a
    /// deterministic network (no MC noise at inference, so its predictions can always be cached).
    pub dropout: bool,
    /// W of the UAW-PCG loss NLL + W·MD (the paper's 10, [`MD_WEIGHT`]).
    pub md_weight: f64,
    pub seed: u64,
    /// Best-on-validation weights (PyTorch-named safetensors).
    pub out: PathBuf,
    /// Resume from the checkpoint directory of an earlier run with the same `out`.
    pub resume: bool,
}

impl TrainConfig {
    pub fn checkpoint_dir(&self) -> PathBuf {
        let mut s = self.out.clone().into_os_string();
        s.push(".ckpt");
        PathBuf::from(s)
    }
    pub fn curve_csv(&self) -> PathBuf {
        self.out.with_extension("loss.csv")
    }
}

/// One epoch's record (also a row of the loss-curve CSV).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpochRecord {
    pub epoch: usize,
    pub train_loss: f64,
    pub val_ade: f64,
    pub val_fde: f64,
    pub val_nll: f64,
    pub seconds: f64,
    /// The learning rate of this epoch.
    #[serde(default)]
    pub lr: f64,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct State {
    next_epoch: usize,
    best_epoch: Option<usize>,
    best_val_ade: Option<f64>,
    history: Vec<EpochRecord>,
}

/// Per-window training data computed once: observed grids and true displacements.
pub struct Prepared {
    n: usize,
    obs_grid: Vec<([f32; 8], [f32; 8])>, // [s * n + i], s = 0..6
    d_true: Vec<[f32; 2]>,               // [s * n + i], s = 0..11
    target: Vec<[f32; 2]>,               // [s * n + i], s = 0..11
}

pub fn prepare(w: &Window) -> Prepared {
    let n = w.n();
    let mut obs_grid = Vec::with_capacity(OBS * n);
    for s in 0..OBS {
        let peds: Vec<[f32; 4]> = (0..n).map(|i| [w.p(s, i)[0], w.p(s, i)[1], w.v(s, i)[0], w.v(s, i)[1]]).collect();
        for i in 0..n {
            let (p, v) = (w.p(s, i), w.v(s, i));
            obs_grid.push((grid::grid(p, v, &peds, Some(i), grid::PED, Inside::Skip), grid::grid(p, v, &w.vehicles[s], None, grid::VEH, Inside::Skip)));
        }
    }
    let mut d_true = Vec::with_capacity(STEPS * n);
    let mut target = Vec::with_capacity(STEPS * n);
    for s in 0..STEPS {
        for i in 0..n {
            let d = if s == 0 { [0.0, 0.0] } else { [w.p(s, i)[0] - w.p(s - 1, i)[0], w.p(s, i)[1] - w.p(s - 1, i)[1]] };
            d_true.push(d);
            target.push([w.p(s + 1, i)[0] - w.p(s, i)[0], w.p(s + 1, i)[1] - w.p(s, i)[1]]);
        }
    }
    Prepared { n, obs_grid, d_true, target }
}

fn t2(v: Vec<f32>, rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    Tensor::<2>::from_data(TensorData::new(v, [rows, cols]), device)
}

/// The loss of one batch of windows (the authors' per-window mean over 11·N entries, divided by
/// the batch size, summed), as a scalar tensor with gradients.
pub fn batch_loss(model: &PcgModel, windows: &[&Window], prepared: &[&Prepared], cfg: &TrainConfig, rng: &mut ChaCha8Rng, device: &Device) -> Tensor<1> {
    let batch_size = cfg.batch;
    let rows: usize = prepared.iter().map(|p| p.n).sum();
    let mut h = Tensor::<2>::zeros([rows, HID], device);
    let mut c = Tensor::<2>::zeros([rows, HID], device);
    // Per-row entry weight: 1 / (11 · N_w · batch).
    let mut wrow = Vec::with_capacity(rows);
    for p in prepared {
        wrow.extend(std::iter::repeat_n(1.0 / (STEPS * p.n * batch_size) as f32, p.n));
    }
    let wrow = Tensor::<1>::from_data(TensorData::new(wrow, [rows]), device);
    let mut total: Option<Tensor<1>> = None;
    let mut mu_prev: Option<Tensor<2>> = None;
    // CPU copies of the rollout state for the predicted-frame grids.
    let mut cur: Vec<[f32; 4]> = vec![[0.0; 4]; rows];
    let mut mu4: Vec<[f32; 2]> = vec![[0.0; 2]; rows];
    for s in 0..STEPS {
        let mut gp = Vec::with_capacity(rows * 8);
        let mut gv = Vec::with_capacity(rows * 8);
        let mut dvec = Vec::with_capacity(rows * 2);
        let mut yv = Vec::with_capacity(rows * 2);
        let mut base = 0;
        for (w, p) in windows.iter().zip(prepared) {
            let n = p.n;
            for i in 0..n {
                let (a, b) = if s < OBS {
                    p.obs_grid[s * n + i]
                } else {
                    let me = cur[base + i];
                    let peds = &cur[base..base + n];
                    (
                        grid::grid([me[0], me[1]], [me[2], me[3]], peds, Some(i), grid::PED, Inside::Skip),
                        grid::grid([me[0], me[1]], [me[2], me[3]], &w.vehicles[s], None, grid::VEH, Inside::Skip),
                    )
                };
                gp.extend_from_slice(&a);
                gv.extend_from_slice(&b);
                dvec.extend_from_slice(&p.d_true[s * n + i]);
                yv.extend_from_slice(&p.target[s * n + i]);
            }
            base += n;
        }
        let d = if s < OBS { t2(dvec, rows, 2, device) } else { mu_prev.clone().expect("step ≥ 6 follows step 5") };
        let masks = cfg.dropout.then(|| {
            [0, 1, 2].map(|_| {
                let mut m = Vec::with_capacity(rows * EMB);
                for _ in 0..rows {
                    let bits = rng.next_u64();
                    m.extend((0..EMB).map(|j| if (bits >> j) & 1 == 1 { 2.0f32 } else { 0.0 }));
                }
                t2(m, rows, EMB, device)
            })
        });
        let (o, h2, c2) = model.step(d, t2(gp, rows, 8, device), t2(gv, rows, 8, device), h, c, masks);
        h = h2;
        c = c2;
        let (nll, md) = loss_terms(o.clone(), t2(yv, rows, 2, device));
        let entry = match cfg.loss {
            LossKind::Nll => nll,
            LossKind::Uaw => nll + md.mul_scalar(cfg.md_weight),
        };
        let step_loss = (entry * wrow.clone()).sum();
        total = Some(match total {
            Some(t) => t + step_loss,
            None => step_loss,
        });
        let mu = o.narrow(1, 0, 2);
        if s >= OBS - 2 {
            let mv = mu.clone().detach().into_data().try_into_vec::<f32>().expect("f32");
            let mut base = 0;
            for (w, p) in windows.iter().zip(prepared) {
                for i in 0..p.n {
                    let m = [mv[2 * (base + i)], mv[2 * (base + i) + 1]];
                    let r = base + i;
                    if s == OBS - 2 {
                        mu4[r] = m;
                    } else {
                        let (prev, prev_v) = if s == OBS - 1 {
                            let p4 = w.p(OBS - 2, i);
                            (w.p(OBS - 1, i), [p4[0] + mu4[r][0], p4[1] + mu4[r][1]])
                        } else {
                            ([cur[r][0], cur[r][1]], [cur[r][0], cur[r][1]])
                        };
                        let next = [m[0] + prev[0], m[1] + prev[1]];
                        cur[r] = [next[0], next[1], (next[0] - prev_v[0]) / DT, (next[1] - prev_v[1]) / DT];
                    }
                }
                base += p.n;
            }
        }
        mu_prev = Some(mu);
    }
    total.expect("11 steps")
}

/// Trains; `on_batch(epoch, batch, n_batches, loss)` reports progress. Returns the epoch history.
pub fn train(
    set: &WindowSet,
    cfg: &TrainConfig,
    mut on_batch: impl FnMut(usize, usize, usize, f64),
    mut on_epoch: impl FnMut(&EpochRecord, bool),
) -> anyhow::Result<Vec<EpochRecord>> {
    anyhow::ensure!(cfg.md_weight.is_finite() && cfg.md_weight >= 0.0, "--md-weight {}: must be a non-negative number", cfg.md_weight);
    let device = Device::default().autodiff();
    let train_windows = set.split(WindowSplit::Train);
    let val_windows = set.split(WindowSplit::Validation);
    let prepared: Vec<Prepared> = train_windows.iter().map(|w| prepare(w)).collect();
    let ckpt = cfg.checkpoint_dir();
    std::fs::create_dir_all(&ckpt)?;
    let mut state = State::default();
    let mut model;
    let mut optim = match cfg.optimizer {
        OptimizerKind::Rmsprop => RmsPropConfig::new().with_alpha(0.99).with_momentum(0.0).with_epsilon(1e-8).init(),
        OptimizerKind::Adam => AdamConfig::new().init(),
    };
    if cfg.resume && ckpt.join("state.json").is_file() {
        state = serde_json::from_str(&std::fs::read_to_string(ckpt.join("state.json"))?)?;
        model = load_model_checkpoint(&ckpt.join("model.bpk"), &device)?;
        match optim.clone().load(ckpt.join("optimizer")) {
            Ok(o) => optim = o,
            Err(e) => tracing::warn!("optimizer state not restored ({e}); continuing with a fresh one"),
        }
        tracing::info!("resumed at epoch {} (best so far: {:?} at {:?})", state.next_epoch, state.best_val_ade, state.best_epoch);
    } else {
        device.seed(cfg.seed);
        model = match &cfg.init {
            Some(path) => PcgModel::load_safetensors(path, &device)?,
            None => PcgConfig::new().init(&device),
        };
    }
    let n_batches = train_windows.len() / cfg.batch;
    for epoch in state.next_epoch..cfg.epochs {
        let t0 = Instant::now();
        let lr = cfg.lr_schedule.lr(cfg.lr, cfg.lr_min, epoch, cfg.epochs);
        let mut rng = ChaCha8Rng::seed_from_u64(crate::rollout::splitmix(cfg.seed ^ (epoch as u64).wrapping_mul(0x1000_0001)));
        let mut order: Vec<usize> = (0..train_windows.len()).collect();
        order.shuffle(&mut rng);
        let mut sum = 0.0;
        for b in 0..n_batches {
            let idx = &order[b * cfg.batch..(b + 1) * cfg.batch];
            let ws: Vec<&Window> = idx.iter().map(|&k| train_windows[k]).collect();
            let ps: Vec<&Prepared> = idx.iter().map(|&k| &prepared[k]).collect();
            let loss = batch_loss(&model, &ws, &ps, cfg, &mut rng, &device);
            let value = loss.clone().into_data().try_into_vec::<f32>().expect("f32")[0] as f64;
            let grads = GradientsParams::from_grads(loss.backward(), &model);
            model = optim.step(lr, model, grads);
            sum += value;
            on_batch(epoch, b, n_batches, value);
        }
        let params = Params { trained_with_dropout: cfg.dropout, ..model.valid().to_params() };
        let net = FastNet::new(&params);
        let m = evaluate(&net, &val_windows, Dropout::On { seed: 0x7A1 }, 1, Inside::Skip).single;
        let rec = EpochRecord {
            epoch,
            train_loss: sum / n_batches as f64,
            val_ade: m.ade,
            val_fde: m.fde,
            val_nll: m.nll.mean,
            seconds: t0.elapsed().as_secs_f64(),
            lr,
        };
        let best = state.best_val_ade.is_none_or(|b| m.ade < b);
        if best {
            state.best_val_ade = Some(m.ade);
            state.best_epoch = Some(epoch);
            let mut meta = std::collections::HashMap::new();
            meta.insert("uncertainty_aware".to_string(), (cfg.loss == LossKind::Uaw).to_string());
            meta.insert("epoch".to_string(), epoch.to_string());
            meta.insert("val_ade".to_string(), format!("{:.5}", m.ade));
            meta.insert("loss".to_string(), format!("{:?}", cfg.loss).to_lowercase());
            if cfg.loss == LossKind::Uaw {
                meta.insert("md_weight".to_string(), cfg.md_weight.to_string());
            }
            params.save(&cfg.out, Some(meta))?;
        }
        state.history.push(rec.clone());
        state.next_epoch = epoch + 1;
        save_model_checkpoint(&model, &ckpt.join("model.bpk"))?;
        if let Err(e) = optim.save(ckpt.join("optimizer")) {
            tracing::warn!("optimizer state not saved: {e}");
        }
        std::fs::write(ckpt.join("state.json"), serde_json::to_string_pretty(&state)?)?;
        write_curve(&state.history, &cfg.curve_csv())?;
        on_epoch(&rec, best);
    }
    Ok(state.history)
}

fn save_model_checkpoint(model: &PcgModel, path: &Path) -> anyhow::Result<()> {
    use burn::store::{BurnpackStore, ModuleSnapshot};
    let mut store = BurnpackStore::from_file(path).overwrite(true);
    model.save_into(&mut store).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

fn load_model_checkpoint(path: &Path, device: &Device) -> anyhow::Result<PcgModel> {
    use burn::store::{BurnpackStore, ModuleSnapshot};
    let mut model = PcgConfig::new().init(device);
    let mut store = BurnpackStore::from_file(path);
    model.load_from(&mut store).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(model)
}

/// The loss curve as CSV (`crowdnav predictor train` draws it after every epoch).
pub fn write_curve(history: &[EpochRecord], csv: &Path) -> anyhow::Result<()> {
    let mut f = std::fs::File::create(csv)?;
    writeln!(f, "epoch,train_loss,val_ade,val_fde,val_nll,seconds,lr")?;
    for r in history {
        writeln!(f, "{},{:.6},{:.6},{:.6},{:.6},{:.2},{:e}", r.epoch, r.train_loss, r.val_ade, r.val_fde, r.val_nll, r.seconds, r.lr)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::LrSchedule;

    #[test]
    fn cosine_schedule_runs_from_lr_to_lr_min() {
        let s = LrSchedule::Cosine;
        assert_eq!(s.lr(1e-3, 1e-5, 0, 40), 1e-3);
        assert!((s.lr(1e-3, 1e-5, 39, 40) - 1e-5).abs() < 1e-12);
        let mid = s.lr(1e-3, 1e-5, 20, 41);
        assert!((mid - (1e-3 + 1e-5) / 2.0).abs() < 1e-12, "{mid}");
        assert!((1..40).all(|e| s.lr(1e-3, 1e-5, e, 40) < s.lr(1e-3, 1e-5, e - 1, 40)));
        assert_eq!(LrSchedule::Constant.lr(1e-3, 1e-5, 39, 40), 1e-3);
    }
}
