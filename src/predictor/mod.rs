//! `crowdnav predictor train|eval|render` and `crowdnav bench predictor`: the command line of
//! `crowdnav-predictor` ([`PredictorCommand`] with [`run`], [`BenchArgs`] with [`run_bench`]) and
//! its pictures ([`figure`]: the predictor figure; the loss curve through [`crate::chart`]).

mod bench;
pub mod figure;

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use crowdnav_predictor::data::{WindowSet, WindowSplit};
use crowdnav_predictor::eval::{EvalResult, evaluate};
use crowdnav_predictor::fast::FastNet;
use crowdnav_predictor::grid::Inside;
use crowdnav_predictor::metrics::Metrics;
use crowdnav_predictor::rollout::DropoutMode;
use crowdnav_predictor::train::{LossKind, LrSchedule, OptimizerKind, TrainConfig};
use crowdnav_predictor::weights::{Params, Pretrained};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;

use crate::chart::{LegendAt, Line, Panel, panels_png};
use crate::output::Format;
use crate::palette::{ALERT, SIGMA};

#[derive(Debug, Subcommand)]
pub enum PredictorCommand {
    /// Train PCG (`--loss nll`) or UAW-PCG (`--loss uaw`) on the HBS train windows.
    Train(TrainArgs),
    /// Table II metrics (ADE, FDE, NLL, ΔESV) of a model on a window split.
    Eval(EvalArgs),
}

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// `nll` (PCG) or `uaw` (UAW-PCG: NLL + 10·Mahalanobis).
    #[arg(long, value_enum)]
    pub loss: LossKind,
    #[arg(long, default_value_t = 200)]
    pub epochs: usize,
    /// Where the best-on-validation weights go (safetensors); the loss curve goes next to it
    /// (`.loss.csv`, `.loss.png`) and the resumable checkpoint to `<out>.ckpt/`.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue the run whose checkpoint is in `<out>.ckpt/`.
    #[arg(long)]
    pub resume: bool,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    #[arg(long, value_enum, default_value_t = OptimizerKind::Rmsprop)]
    pub optimizer: OptimizerKind,
    /// `constant` is the authors'; `cosine` anneals from `--lr` to `--lr-min` over the epochs.
    #[arg(long, value_enum, default_value_t = LrSchedule::Constant)]
    pub lr_schedule: LrSchedule,
    #[arg(long, default_value_t = 1e-5)]
    pub lr_min: f64,
    /// Fine-tune: start from these weights (safetensors) instead of a fresh initialisation.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Ours: train without the authors' three dropout layers (p = 0.5). The network is then
    /// deterministic: every `--dropout` mode gives the same prediction, which is always cacheable.
    #[arg(long)]
    pub no_dropout: bool,
    /// W of the UAW-PCG loss NLL + W·Mahalanobis (the paper's 10). A larger W widens the
    /// predicted covariances (more points inside 1σ and 2σ than a Gaussian would put there).
    #[arg(long, default_value_t = crowdnav_predictor::train::MD_WEIGHT)]
    pub md_weight: f64,
    /// Data directory holding hbs.csv: not a flag of its own, the front end's global `--data`
    /// (see [`PredictorCommand::with_data_dir`]); None uses the usual lookup.
    #[arg(skip)]
    pub data: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// A weights file (PyTorch-named safetensors).
    #[arg(long, conflicts_with = "pretrained", required_unless_present = "pretrained")]
    pub weights: Option<PathBuf>,
    /// A published or committed model.
    #[arg(long, value_enum)]
    pub pretrained: Option<Pretrained>,
    /// Dropout at inference: `on` is how the authors' numbers were made.
    #[arg(long, value_enum, default_value_t = DropoutMode::On)]
    pub dropout: DropoutMode,
    /// Stochastic passes; with more than one, the MC-dropout ensemble is reported too.
    #[arg(long, default_value_t = 1)]
    pub samples: usize,
    #[arg(long, value_enum, default_value_t = WindowSplit::Test)]
    pub split: WindowSplit,
    /// Grid convention for pairs inside D_min: `skip` (training/test code) or `max` (RL env code).
    #[arg(long, value_enum, default_value_t = InsideArg::Skip)]
    pub inside: InsideArg,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, value_enum, default_value_t = Format::Table)]
    pub format: Format,
    /// The front end's global `--data` (see [`PredictorCommand::with_data_dir`]).
    #[arg(skip)]
    pub data: Option<PathBuf>,
}

impl PredictorCommand {
    /// Hands the front end's global `--data` to the subcommand (an explicit value already set wins).
    pub fn with_data_dir(mut self, data: Option<&Path>) -> PredictorCommand {
        let slot = match &mut self {
            PredictorCommand::Train(a) => &mut a.data,
            PredictorCommand::Eval(a) => &mut a.data,
        };
        if slot.is_none() {
            *slot = data.map(Path::to_path_buf);
        }
        self
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum InsideArg {
    Skip,
    Max,
}

impl From<InsideArg> for Inside {
    fn from(a: InsideArg) -> Inside {
        match a {
            InsideArg::Skip => Inside::Skip,
            InsideArg::Max => Inside::Max,
        }
    }
}

#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Model for the benchmark.
    #[arg(long, value_enum, default_value_t = Pretrained::UawPcg)]
    pub predictor: Pretrained,
    /// Envs of the amortised (training-rollout) measurement.
    #[arg(long, default_value_t = 16)]
    pub envs: usize,
    /// Vector steps of the amortised measurement.
    #[arg(long, default_value_t = 500)]
    pub steps: usize,
    #[arg(long, value_enum, default_value_t = Format::Table)]
    pub format: Format,
    /// The front end's global `--data` (see [`BenchArgs::with_data_dir`]).
    #[arg(skip)]
    pub data: Option<PathBuf>,
}

impl BenchArgs {
    /// Hands the front end's global `--data` to the benchmark (an explicit value already set wins).
    pub fn with_data_dir(mut self, data: Option<&Path>) -> BenchArgs {
        if self.data.is_none() {
            self.data = data.map(Path::to_path_buf);
        }
        self
    }
}

fn data_dir(explicit: Option<&Path>) -> anyhow::Result<PathBuf> {
    crowdnav_env::data_dir::locate(explicit).map_err(anyhow::Error::msg)
}

/// Runs `crowdnav predictor …`.
pub fn run(cmd: PredictorCommand) -> anyhow::Result<()> {
    match cmd {
        PredictorCommand::Train(a) => run_train(a),
        PredictorCommand::Eval(a) => run_eval(a),
    }
}

fn run_train(a: TrainArgs) -> anyhow::Result<()> {
    let dir = data_dir(a.data.as_deref())?;
    let set = WindowSet::load(&dir.join(crowdnav_env::data_dir::HBS_FILE))?;
    tracing::info!("train windows: {} (validation {}, the authors' full train split {})", set.train.len(), set.validation.len(), set.train_full.len());
    let cfg = TrainConfig {
        loss: a.loss,
        epochs: a.epochs,
        batch: 10,
        lr: a.lr,
        lr_schedule: a.lr_schedule,
        lr_min: a.lr_min,
        optimizer: a.optimizer,
        init: a.init,
        dropout: !a.no_dropout,
        md_weight: a.md_weight,
        seed: a.seed,
        out: a.out,
        resume: a.resume,
    };
    let n_batches = set.train.len() / cfg.batch;
    let bar = ProgressBar::new((cfg.epochs * n_batches) as u64);
    bar.set_style(ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {pos}/{len} batches  epoch {msg}").unwrap().progress_chars("=> "));
    let history = crowdnav_predictor::train::train(
        &set,
        &cfg,
        |epoch, b, n, loss| {
            bar.set_position((epoch * n + b + 1) as u64);
            if b % 20 == 0 {
                bar.set_message(format!("{epoch} loss {loss:.4}"));
            }
        },
        |rec, best| {
            bar.println(format!(
                "epoch {:3}  train loss {:8.4}  val ADE {:.4}  FDE {:.4}  NLL {:.3}  {:.1}s{}",
                rec.epoch,
                rec.train_loss,
                rec.val_ade,
                rec.val_fde,
                rec.val_nll,
                rec.seconds,
                if best { "  (best)" } else { "" }
            ));
            if let Err(e) = loss_png(&cfg.curve_csv(), &curve_png(&cfg)) {
                tracing::warn!("loss curve not drawn: {e:#}");
            }
        },
    )?;
    bar.finish_and_clear();
    if let Some(best) = history.iter().min_by(|a, b| a.val_ade.total_cmp(&b.val_ade)) {
        println!("best epoch {} (validation ADE {:.4}) written to {}", best.epoch, best.val_ade, cfg.out.display());
    }
    println!("loss curve: {} and {}", cfg.curve_csv().display(), curve_png(&cfg).display());
    Ok(())
}

fn curve_png(cfg: &TrainConfig) -> PathBuf {
    cfg.out.with_extension("loss.png")
}

/// The loss curve of a training run from its CSV: training loss and validation ADE per epoch.
fn loss_png(csv: &Path, png: &Path) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(csv).with_context(|| format!("cannot read {}", csv.display()))?;
    let (mut epoch, mut loss, mut ade) = (vec![], vec![], vec![]);
    for (i, line) in text.lines().enumerate().skip(1) {
        let cells: Vec<f64> =
            line.split(',').take(3).map(str::parse).collect::<Result<_, _>>().with_context(|| format!("{}:{}: not a number", csv.display(), i + 1))?;
        anyhow::ensure!(cells.len() == 3, "{}:{}: expected epoch,train_loss,val_ade,…", csv.display(), i + 1);
        epoch.push(cells[0]);
        loss.push(cells[1]);
        ade.push(cells[2]);
    }
    let panel = |title, y_label, ys, colour| Panel {
        title,
        x_label: "epoch",
        y_label,
        lines: vec![Line { name: "", xs: &epoch, ys, colour }],
        bands: vec![],
        y_range: None,
        legend: LegendAt::UpperRight,
    };
    let bytes = panels_png((1200, 460), 2, &[panel("training loss", "loss", &loss, ALERT), panel("validation ADE", "ADE (m)", &ade, SIGMA)])?;
    crate::output::write_atomic(png, |f| Ok(f.write_all(&bytes)?))
}

fn metrics_json(m: &Metrics) -> serde_json::Value {
    json!({
        "ade": m.ade, "ade_std": m.ade_std, "fde": m.fde, "fde_std": m.fde_std,
        "nll": {"mean": m.nll.mean, "std": m.nll.std}, "desv": m.desv, "windows": m.windows, "points": m.points,
    })
}

/// The mean over passes of the single-pass metrics (equal to pass 1 for one pass), with the
/// standard deviation over passes of ADE and FDE.
fn pass_mean(r: &EvalResult) -> (Metrics, f64, f64) {
    let n = r.passes.len() as f64;
    let mean = |f: &dyn Fn(&Metrics) -> f64| r.passes.iter().map(f).sum::<f64>() / n;
    let sd = |f: &dyn Fn(&Metrics) -> f64| {
        let m = mean(f);
        (r.passes.iter().map(|p| (f(p) - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt()
    };
    let mut m = r.single.clone();
    m.ade = mean(&|p| p.ade);
    m.ade_std = mean(&|p| p.ade_std);
    m.fde = mean(&|p| p.fde);
    m.fde_std = mean(&|p| p.fde_std);
    m.nll.mean = mean(&|p| p.nll.mean);
    m.nll.std = mean(&|p| p.nll.std);
    for k in 0..3 {
        m.desv[k] = mean(&|p| p.desv[k]);
    }
    (m, sd(&|p| p.ade), sd(&|p| p.fde))
}

fn run_eval(a: EvalArgs) -> anyhow::Result<()> {
    let dir = data_dir(a.data.as_deref())?;
    let (label, params) = match (&a.weights, a.pretrained) {
        (Some(p), _) => (p.display().to_string(), Params::load(p)?),
        (None, Some(p)) => (p.name().to_string(), p.load(&dir)?),
        (None, None) => anyhow::bail!("give --weights PATH or --pretrained NAME"),
    };
    let set = WindowSet::load(&dir.join(crowdnav_env::data_dir::HBS_FILE))?;
    let windows = set.split(a.split);
    let net = FastNet::new(&params);
    if !params.trained_with_dropout && a.dropout != DropoutMode::Off {
        tracing::info!("{label} was trained without dropout: `--dropout {:?}` gives its one deterministic prediction", a.dropout);
    }
    let t0 = std::time::Instant::now();
    let r = evaluate(&net, &windows, a.dropout.with_seed(a.seed), a.samples, a.inside.into());
    let secs = t0.elapsed().as_secs_f64();
    let (m, ade_sd, fde_sd) = pass_mean(&r);
    match a.format {
        Format::Json => {
            let mut v = metrics_json(&m);
            let o = v.as_object_mut().unwrap();
            o.insert("model".into(), json!(label));
            o.insert("dropout".into(), json!(a.dropout));
            o.insert("trained_with_dropout".into(), json!(params.trained_with_dropout));
            o.insert("split".into(), json!(a.split));
            o.insert("samples".into(), json!(a.samples.max(1)));
            o.insert("seconds".into(), json!(secs));
            if a.samples > 1 {
                o.insert("passes_sd".into(), json!({"ade": ade_sd, "fde": fde_sd}));
                o.insert("ensemble".into(), r.ensemble.as_ref().map(metrics_json).unwrap_or(serde_json::Value::Null));
            }
            println!("{}", serde_json::to_string_pretty(&v)?);
        }
        Format::Table => {
            println!(
                "model {label}, dropout {:?}, split {:?}, {} windows, {} points, {} pass(es), {secs:.1}s",
                a.dropout,
                a.split,
                m.windows,
                m.points,
                a.samples.max(1)
            );
            println!("{:<22} {:>14} {:>14} {:>16} {:>8} {:>8} {:>8}", "", "ADE", "FDE", "NLL", "ΔESV1", "ΔESV2", "ΔESV3");
            let row = |name: &str, m: &Metrics| {
                println!(
                    "{:<22} {:>6.3}±{:<7.2} {:>6.3}±{:<7.2} {:>7.3}±{:<8.2} {:>8.3} {:>8.3} {:>8.3}",
                    name, m.ade, m.ade_std, m.fde, m.fde_std, m.nll.mean, m.nll.std, m.desv[0], m.desv[1], m.desv[2]
                );
            };
            row(if a.samples > 1 { "mean of single passes" } else { "single pass" }, &m);
            if let Some(e) = &r.ensemble {
                row(&format!("ensemble of {}", a.samples), e);
                println!("sd over passes: ADE {ade_sd:.4}, FDE {fde_sd:.4}");
            }
        }
    }
    Ok(())
}

/// Runs `crowdnav bench predictor`.
pub fn run_bench(a: BenchArgs) -> anyhow::Result<()> {
    let dir = data_dir(a.data.as_deref())?;
    let r = bench::measure(&dir, a.predictor, a.envs, a.steps)?;
    match a.format {
        Format::Json => println!("{}", serde_json::to_string_pretty(&r)?),
        Format::Table => {
            for (k, v) in serde_json::to_value(&r)?.as_object().unwrap() {
                println!("{k:<34} {v}");
            }
        }
    }
    Ok(())
}
