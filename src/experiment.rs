//! `crowdnav experiment run|report FILE.toml`: the paper's tables as runs a reader can rerun.
//!
//! An experiment file lists training runs (a base config, TOML overrides, seeds, a step budget)
//! and baselines (planners that are not trained). `run` trains every seed that has no result yet
//! (resuming a stopped one), validates all of its checkpoints, picks one by
//! [`validate::SELECTION_RULE`] and evaluates that one, once, on the test split. The results
//! directory (meant to be committed) holds everything the report needs, so a lost machine loses
//! at most the seed in progress: a seed whose `test.json` exists is finished and skipped.
//!
//! ```text
//! results/<experiment>/<run>/seed-<s>/{test.json, test_episodes.csv, metrics.jsonl,
//!                                      validation.jsonl, config.toml, policy/{manifest.json, model.bpk}}
//! results/<experiment>/<baseline>/{test.json, test_episodes.csv}
//! results/<experiment>/{table.md, table.json, curves.png, path_length.png}   (report)
//! ```

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, ensure};
use clap::ValueEnum;
use serde::{Deserialize, Serialize};

use crate::chart::{Band, Interval, LegendAt, Line, Panel, intervals_png, panels_png};
use crate::eval::{Built, PlannerArg, PlannerArgs, PredictionArg};
use crate::output::Format;
use crate::output::write_atomic;
use crate::palette::{ALERT, GOAL, INK, PLAN, Rgb, SIGMA, WARN};
use crate::scenarios::SplitArg;
use crate::validate;

/// A seed's (or a baseline's) test-split record; its presence marks the seed finished.
const TEST_FILE: &str = "test.json";
const EPISODES_FILE: &str = "test_episodes.csv";

#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// Train, validate, select and test every run and seed that has no result yet.
    ///
    /// Example: crowdnav experiment run experiments/table3.toml --only drl-uaw-pcg --commit
    Run(RunArgs),
    /// Gather the results into table.md, table.json, curves.png and path_length.png: mean ± std
    /// over seeds, per-seed rows, and the seed `ship`'s rule picks from each group of three.
    ///
    /// Example: crowdnav experiment report experiments/table3.toml
    Report(ReportArgs),
    /// Ship one policy per run: of its finished seeds, the one whose chosen checkpoint has the
    /// best validation success, into policies/<run>/ (compiled into the next build; see
    /// `crowdnav policies`).
    ///
    /// Example: crowdnav experiment ship experiments/table3.toml --only drl-uaw-pcg
    Ship(ShipArgs),
}

#[derive(clap::Args, Debug)]
pub struct ShipArgs {
    /// The experiment file.
    file: PathBuf,
    /// Only these runs (by name; repeat the flag for more).
    #[arg(long, value_name = "NAME")]
    only: Vec<String>,
    /// Where the shipped policies go (the directory build.rs compiles in).
    #[arg(long, value_name = "DIR", default_value = "policies")]
    to: PathBuf,
}

#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// The experiment file.
    file: PathBuf,
    /// Only these runs or baselines (by name; repeat the flag for more).
    #[arg(long, value_name = "NAME")]
    only: Vec<String>,
    /// Only these seeds of the selected runs.
    #[arg(long, value_name = "SEED")]
    seed: Vec<u64>,
    /// `git commit` each finished seed's results directory as soon as it is written, so that a
    /// lost machine loses at most the seed in progress.
    #[arg(long)]
    commit: bool,
    /// Seeds to train at once. In sync mode one training leaves part of the machine idle (its
    /// actors wait out each update, its learner each rollout), so several at once finish sooner;
    /// each seed's results are the ones it gets alone (sync training is reproducible), only its
    /// timings (`step (ms)`) are taken on a busier machine. With more than one, each training's
    /// console goes to `<run dir>/logs/learner.log`.
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..))]
    jobs: u16,
}

#[derive(clap::Args, Debug)]
pub struct ReportArgs {
    /// The experiment file.
    file: PathBuf,
}

/// An experiment file.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Experiment {
    pub experiment: Header,
    #[serde(default, rename = "run")]
    pub runs: Vec<RunSpec>,
    #[serde(default, rename = "baseline")]
    pub baselines: Vec<BaselineSpec>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Header {
    /// Names the results (`results/<name>`) and run directories (`runs/<name>`).
    pub name: String,
    /// The seeds of every run that does not list its own.
    pub seeds: Vec<u64>,
    /// The step budget of every run that does not set its own.
    pub total_env_steps: u64,
    /// What a reader should know about the experiment (printed above the table).
    #[serde(default)]
    pub description: String,
    #[serde(default)]
    pub results_dir: Option<PathBuf>,
    #[serde(default)]
    pub runs_dir: Option<PathBuf>,
}

/// One trained model: a row of the table, trained once per seed.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSpec {
    pub name: String,
    /// The row's label (default: the name).
    pub label: Option<String>,
    /// The base training config (a path from the working directory).
    pub config: PathBuf,
    /// Merged into the base config, table by table.
    #[serde(default)]
    pub overrides: toml::Table,
    pub seeds: Option<Vec<u64>>,
    pub total_env_steps: Option<u64>,
    pub paper: Option<PaperRow>,
}

/// A planner evaluated as it is (the human driver, MPC).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaselineSpec {
    pub name: String,
    pub label: Option<String>,
    /// As `eval --planner`.
    pub planner: String,
    /// As `eval --prediction`, `--predictor`, `--dropout`, `--config`.
    pub prediction: Option<String>,
    pub predictor: Option<String>,
    pub dropout: Option<String>,
    pub config: Option<PathBuf>,
    pub paper: Option<PaperRow>,
}

/// The paper's numbers for a row (Table III), shown beside ours.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperRow {
    pub success: f64,
    pub collision: f64,
    pub timeout: f64,
    pub nav_time_s: Option<f64>,
    pub path_length_m: Option<f64>,
    pub intrusion_pct: Option<f64>,
}

impl Experiment {
    /// Reads and checks the file and every run's merged config, before anything runs.
    pub fn load(path: &Path) -> anyhow::Result<Experiment> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read experiment {}", path.display()))?;
        let e: Experiment = toml::from_str(&text).map_err(|err| anyhow::anyhow!("{}: {err}", path.display()))?;
        let at = |what: String| format!("{}: {what}", path.display());
        check_name(&e.experiment.name).with_context(|| at("field `experiment.name`".into()))?;
        ensure!(!e.experiment.seeds.is_empty(), at("field `experiment.seeds`: list at least one seed".into()));
        ensure!(e.experiment.total_env_steps > 0, at("field `experiment.total_env_steps`: must be at least 1".into()));
        let mut names = std::collections::HashSet::new();
        for name in e.runs.iter().map(|r| &r.name).chain(e.baselines.iter().map(|b| &b.name)) {
            check_name(name).with_context(|| at(format!("run or baseline `{name}`")))?;
            ensure!(names.insert(name.clone()), at(format!("the name `{name}` is used twice")));
        }
        for r in &e.runs {
            ensure!(r.seeds.as_ref().is_none_or(|s| !s.is_empty()), at(format!("run `{}`: field `seeds` is empty", r.name)));
            ensure!(r.total_env_steps != Some(0), at(format!("run `{}`: field `total_env_steps` must be at least 1", r.name)));
            let seed = e.seeds(r)[0];
            e.config_text(r, seed).with_context(|| at(format!("run `{}`", r.name)))?;
        }
        for b in &e.baselines {
            b.planner_args().with_context(|| at(format!("baseline `{}`", b.name)))?;
        }
        Ok(e)
    }

    fn results_dir(&self) -> PathBuf {
        self.experiment.results_dir.clone().unwrap_or_else(|| Path::new("results").join(&self.experiment.name))
    }

    fn runs_dir(&self) -> PathBuf {
        self.experiment.runs_dir.clone().unwrap_or_else(|| Path::new("runs").join(&self.experiment.name))
    }

    fn seeds<'a>(&'a self, r: &'a RunSpec) -> &'a [u64] {
        r.seeds.as_deref().unwrap_or(&self.experiment.seeds)
    }

    /// Where a seed's results go (committed): `results/<experiment>/<run>/seed-<s>`.
    fn seed_results(&self, r: &RunSpec, seed: u64) -> PathBuf {
        self.results_dir().join(&r.name).join(format!("seed-{seed}"))
    }

    /// Where a seed trains (not committed): `runs/<experiment>/<run>/seed-<s>`.
    fn seed_run_dir(&self, r: &RunSpec, seed: u64) -> PathBuf {
        self.runs_dir().join(&r.name).join(format!("seed-{seed}"))
    }

    fn steps(&self, r: &RunSpec) -> u64 {
        r.total_env_steps.unwrap_or(self.experiment.total_env_steps)
    }

    /// The training config of one seed: the base file, the overrides, then the run's name, seed
    /// and budget; checked as `crowdnav train` checks it.
    fn config_text(&self, r: &RunSpec, seed: u64) -> anyhow::Result<String> {
        let base = std::fs::read_to_string(&r.config).with_context(|| format!("cannot read config {}", r.config.display()))?;
        let mut table: toml::Table = toml::from_str(&base).map_err(|err| anyhow::anyhow!("{}: {err}", r.config.display()))?;
        merge(&mut table, &r.overrides);
        let run = table.entry("run").or_insert_with(|| toml::Value::Table(toml::Table::new()));
        let run = run.as_table_mut().ok_or_else(|| anyhow::anyhow!("{}: `run` is not a table", r.config.display()))?;
        run.insert("name".into(), format!("{}-{}-s{seed}", self.experiment.name, r.name).into());
        run.insert("seed".into(), toml::Value::Integer(i64::try_from(seed).context("seed above i64::MAX")?));
        run.insert("total_env_steps".into(), toml::Value::Integer(i64::try_from(self.steps(r)).context("total_env_steps above i64::MAX")?));
        let text = toml::to_string(&table)?;
        crate::config::Config::parse(&text, &format!("{} with the overrides", r.config.display()))?;
        Ok(text)
    }
}

impl BaselineSpec {
    fn planner_args(&self) -> anyhow::Result<PlannerArgs> {
        let value = |field: &str, v: &str, allowed: Vec<String>| anyhow::anyhow!("field `{field}` = {v:?}: allowed values are {}", allowed.join(", "));
        let names = |vs: &[PlannerArg]| vs.iter().map(|v| v.name().to_string()).collect::<Vec<_>>();
        let planner = PlannerArg::from_str(&self.planner, false).map_err(|_| value("planner", &self.planner, names(PlannerArg::value_variants())))?;
        ensure!(planner != PlannerArg::Policy, "field `planner`: a trained policy is a [[run]], not a baseline");
        let prediction = self
            .prediction
            .as_deref()
            .map(|p| PredictionArg::from_str(p, false).map_err(|_| value("prediction", p, vec!["none".into(), "truth".into(), "inferred".into()])))
            .transpose()?;
        let dropout = self
            .dropout
            .as_deref()
            .map(|d| crowdnav_predictor::DropoutMode::from_str(d, false).map_err(|_| value("dropout", d, vec!["on".into(), "off".into(), "seeded".into()])))
            .transpose()?;
        let args = PlannerArgs {
            planner,
            speed_fraction: 0.8,
            prediction,
            predictor: self.predictor.clone(),
            dropout,
            config: self.config.clone(),
            checkpoint: None,
            pretrained: None,
            fused_linear_pairs: false,
            settings: Vec::new(),
            loaded: Default::default(),
        };
        args.env_config()?;
        Ok(args)
    }
}

/// Experiment, run and baseline names become directory names and zenoh key chunks.
fn check_name(name: &str) -> anyhow::Result<()> {
    let ok = !name.is_empty() && name.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'_');
    ensure!(ok, "`{name}`: use lower-case letters, digits, `-` and `_`");
    Ok(())
}

/// `over` into `base`: tables merge key by key, anything else replaces.
fn merge(base: &mut toml::Table, over: &toml::Table) {
    for (k, v) in over {
        match (base.get_mut(k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            _ => {
                base.insert(k.clone(), v.clone());
            }
        }
    }
}

pub fn run(cmd: Command, data: Option<&Path>) -> anyhow::Result<()> {
    match cmd {
        Command::Run(a) => run_all(&a, data),
        Command::Report(a) => report(&Experiment::load(&a.file)?),
        Command::Ship(a) => ship(&a),
    }
}

/// How `ship` picks a run's seed, in words (recorded in every `shipped.json`).
const SHIP_RULE: &str = "of the finished seeds, the highest validation success of the chosen checkpoint; ties: the higher \
     window mean, then the lower validation collision rate, then the lower seed";

fn ship(args: &ShipArgs) -> anyhow::Result<()> {
    let e = Experiment::load(&args.file)?;
    for o in &args.only {
        ensure!(e.runs.iter().any(|r| &r.name == o), "--only {o}: no run of that name in {}", args.file.display());
    }
    for r in e.runs.iter().filter(|r| args.only.is_empty() || args.only.contains(&r.name)) {
        let mut done = Vec::new();
        for &seed in e.seeds(r) {
            let p = e.seed_results(r, seed).join(TEST_FILE);
            if p.is_file() {
                done.push((seed, read_json(&p)?));
            }
        }
        let Some((seed, record)) = pick_by_validation(&done) else {
            tracing::warn!("{}: no finished seed, nothing shipped", r.name);
            continue;
        };
        let from = e.seed_results(r, *seed).join("policy");
        let policy = crowdnav_policy::TrainedPolicy::load(&from)?;
        let (_, mut manifest) = crowdnav_checkpoint::read_manifest(&from)?;
        // The spec written out (format 2); the optimizer state stays behind.
        manifest.format = crowdnav_checkpoint::FORMAT;
        manifest.policy = Some(serde_json::to_value(&policy.spec)?);
        manifest.files.retain(|(n, _)| n == crowdnav_checkpoint::MODEL_FILE);
        let rates = |v: &serde_json::Value| -> anyhow::Result<crate::pretrained::Rates> {
            Ok(crate::pretrained::Rates {
                episodes: v["episodes"].as_u64().context("episodes")? as usize,
                success_rate: v["success_rate"].as_f64().context("success_rate")?,
                collision_rate: v["collision_rate"].as_f64().context("collision_rate")?,
                timeout_rate: v["timeout_rate"].as_f64().context("timeout_rate")?,
            })
        };
        let shipped = crate::pretrained::Record {
            experiment: e.experiment.name.clone(),
            run: r.name.clone(),
            label: r.label.clone().unwrap_or_else(|| r.name.clone()),
            seed: *seed,
            seeds: done.iter().map(|(s, _)| *s).collect(),
            version: manifest.counters.version,
            chosen_by: SHIP_RULE.into(),
            validation: rates(&record["selection"]["validation"]).context("test.json: selection.validation")?,
            test: rates(&record["summary"]).context("test.json: summary")?,
        };
        let to = args.to.join(&r.name);
        std::fs::create_dir_all(&to).with_context(|| format!("cannot create {}", to.display()))?;
        std::fs::copy(from.join(crowdnav_checkpoint::MODEL_FILE), to.join(crowdnav_checkpoint::MODEL_FILE))?;
        write_json(&to.join(crowdnav_checkpoint::MANIFEST_FILE), &manifest)?;
        write_json(&to.join("shipped.json"), &shipped)?;
        println!(
            "{}: seed {seed} of {:?} (v{}, validation success {:.3}, test {:.3}) -> {}",
            r.name,
            shipped.seeds,
            shipped.version,
            shipped.validation.success_rate,
            shipped.test.success_rate,
            to.display()
        );
    }
    println!("rebuild crowdnav to compile them in (`crowdnav policies` lists what a build ships)");
    Ok(())
}

/// The seed [`SHIP_RULE`] takes of finished seeds given as (seed, `test.json` record): only the
/// records' `selection`, chosen on the validation split, decides.
fn pick_by_validation(seeds: &[(u64, serde_json::Value)]) -> Option<&(u64, serde_json::Value)> {
    let key = |v: &serde_json::Value| {
        let f = |p: &str, missing: f64| v.pointer(p).and_then(|x| x.as_f64()).unwrap_or(missing);
        [
            f("/selection/validation/success_rate", f64::NEG_INFINITY),
            f("/selection/window_mean_success", f64::NEG_INFINITY),
            -f("/selection/validation/collision_rate", f64::INFINITY),
        ]
    };
    seeds.iter().max_by(|a, b| {
        let (ka, kb) = (key(&a.1), key(&b.1));
        let by_rates = ka.iter().zip(&kb).map(|(x, y)| x.partial_cmp(y).unwrap_or(std::cmp::Ordering::Equal)).find(|o| o.is_ne());
        by_rates.unwrap_or(std::cmp::Ordering::Equal).then(b.0.cmp(&a.0))
    })
}

/// The report's "one seed in three": the listed seeds in consecutive groups of three, each
/// group's [`pick_by_validation`]; a group with an unfinished seed is left out.
fn picks_per_three(listed: &[u64], finished: &[(u64, serde_json::Value)]) -> Vec<PickOfThree> {
    listed
        .chunks_exact(3)
        .filter_map(|group| {
            let done: Vec<(u64, serde_json::Value)> = finished.iter().filter(|(s, _)| group.contains(s)).cloned().collect();
            if done.len() < group.len() {
                return None;
            }
            let (seed, record) = pick_by_validation(&done)?;
            let f = |k: &str| metric(&record["summary"], k, 1.0);
            Some(PickOfThree {
                seeds: group.to_vec(),
                picked: *seed,
                success: f("/success_rate"),
                collision: f("/collision_rate"),
                timeout: f("/timeout_rate"),
            })
        })
        .collect()
}

/// One group of three seeds and the test row of the seed validation picks from it.
#[derive(Debug, Serialize)]
struct PickOfThree {
    seeds: Vec<u64>,
    picked: u64,
    success: f64,
    collision: f64,
    timeout: f64,
}

fn run_all(args: &RunArgs, data: Option<&Path>) -> anyhow::Result<()> {
    let e = Experiment::load(&args.file)?;
    let wanted = |name: &str| args.only.is_empty() || args.only.iter().any(|o| o == name);
    for o in &args.only {
        ensure!(
            e.runs.iter().any(|r| &r.name == o) || e.baselines.iter().any(|b| &b.name == o),
            "--only {o}: no run or baseline of that name in {}",
            args.file.display()
        );
    }
    let results = e.results_dir();
    for b in e.baselines.iter().filter(|b| wanted(&b.name)) {
        let out = results.join(&b.name);
        if out.join(TEST_FILE).is_file() {
            tracing::info!("baseline {}: finished, skipped", b.name);
            continue;
        }
        tracing::info!("baseline {}: evaluating on the test split", b.name);
        let summary = test_eval(&b.planner_args()?, &out, data, Console::Inherit)?;
        write_json(&out.join(TEST_FILE), &serde_json::json!({ "baseline": b.name, "summary": summary }))?;
        finished(args.commit, &out, &format!("experiment {}: baseline {} (test success {:.3})", e.experiment.name, b.name, summary.success_rate))?;
    }
    let mut pending = Vec::new();
    for r in e.runs.iter().filter(|r| wanted(&r.name)) {
        for &seed in e.seeds(r).iter().filter(|s| args.seed.is_empty() || args.seed.contains(s)) {
            if e.seed_results(r, seed).join(TEST_FILE).is_file() {
                tracing::info!("{} seed {seed}: finished, skipped", r.name);
            } else {
                pending.push((r, seed));
            }
        }
    }
    run_seeds(&e, &pending, args, data)
}

/// Runs the pending seeds, `--jobs` at a time, in the file's order. A failed seed stops the
/// start of further ones; the seeds already running finish (and commit) first.
fn run_seeds(e: &Experiment, pending: &[(&RunSpec, u64)], args: &RunArgs, data: Option<&Path>) -> anyhow::Result<()> {
    use std::sync::Mutex;
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let errors = Mutex::new(Vec::new());
    // Two commits at once would race for git's index lock.
    let git = Mutex::new(());
    let console = if args.jobs > 1 { Console::LearnerLog } else { Console::Inherit };
    std::thread::scope(|s| {
        for _ in 0..usize::from(args.jobs).min(pending.len()) {
            s.spawn(|| {
                while !failed.load(Ordering::SeqCst) {
                    let Some(&(r, seed)) = pending.get(next.fetch_add(1, Ordering::SeqCst)) else { break };
                    let out = e.seed_results(r, seed);
                    let result = run_seed(e, r, seed, &out, data, console).with_context(|| format!("run `{}` seed {seed}", r.name)).and_then(|success| {
                        let _one = git.lock().unwrap_or_else(|p| p.into_inner());
                        finished(args.commit, &out, &format!("experiment {}: {} seed {seed} (test success {success:.3})", e.experiment.name, r.name))
                    });
                    if let Err(err) = result {
                        tracing::error!("{err:#}");
                        failed.store(true, Ordering::SeqCst);
                        errors.lock().unwrap_or_else(|p| p.into_inner()).push(err);
                    }
                }
            });
        }
    });
    let mut errors = errors.into_inner().unwrap_or_else(|p| p.into_inner());
    match errors.len() {
        0 => Ok(()),
        1 => Err(errors.remove(0)),
        n => anyhow::bail!("{n} seeds failed: {}", errors.iter().map(|e| format!("{e:#}")).collect::<Vec<_>>().join("; ")),
    }
}

/// Where a seed's training writes its console and whether its validation rows and test progress
/// bar show: on the terminal when seeds run one at a time; when several share it, the console goes
/// to the run directory's `logs/learner.log` (beside the actors' logs) and the rest stays hidden.
#[derive(Debug, Clone, Copy)]
enum Console {
    Inherit,
    LearnerLog,
}

/// Trains (or resumes), validates, selects and tests one seed; returns its test success rate.
fn run_seed(e: &Experiment, r: &RunSpec, seed: u64, out: &Path, data: Option<&Path>, console: Console) -> anyhow::Result<f64> {
    let dir = e.seed_run_dir(r, seed);
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let cfg_path = dir.join("experiment.toml");
    std::fs::write(&cfg_path, e.config_text(r, seed)?).with_context(|| format!("cannot write {}", cfg_path.display()))?;
    let steps = e.steps(r);
    let trained = |dir: &Path| crowdnav_checkpoint::list(&dir.join(crowdnav_checkpoint::DIR)).map(|l| l.last().map_or(0, |(_, m)| m.counters.env_steps));
    let before = trained(&dir)?;
    if before < steps {
        tracing::info!(
            "{} seed {seed}: training to {steps} env steps in {}{}",
            r.name,
            dir.display(),
            if before > 0 { format!(" (resuming at {before})") } else { String::new() }
        );
        let mut cmd = std::process::Command::new(std::env::current_exe()?);
        if let Some(d) = data {
            cmd.arg("--data").arg(d);
        }
        cmd.arg("train").arg("--config").arg(&cfg_path).arg("--run-dir").arg(&dir);
        if before > 0 {
            cmd.arg("--resume");
        }
        if let Console::LearnerLog = console {
            let logs = dir.join("logs");
            std::fs::create_dir_all(&logs).with_context(|| format!("cannot create {}", logs.display()))?;
            let path = logs.join("learner.log");
            let log = std::fs::OpenOptions::new().create(true).append(true).open(&path).with_context(|| format!("cannot open {}", path.display()))?;
            cmd.stdout(log.try_clone()?).stderr(log);
        }
        let status = cmd.status().context("cannot start `crowdnav train`")?;
        ensure!(status.success(), "`crowdnav train` failed ({status}); its logs are in {}", dir.join("logs").display());
        let after = trained(&dir)?;
        ensure!(after >= steps, "training stopped at {after} of {steps} env steps; run the experiment again to resume it");
    }
    tracing::info!("{} seed {seed}: validating every checkpoint", r.name);
    // Several seeds at once would interleave their validation tables: each logs its choice below.
    let rows_to = match console {
        Console::Inherit => Some(Format::Table),
        Console::LearnerLog => None,
    };
    validate::validate_run(&dir, SplitArg::Validation, |_, _| true, rows_to, data)?;
    let rows = validate::read_rows(&dir)?;
    let (chosen, smoothed) =
        validate::select(&rows, SplitArg::Validation.name()).ok_or_else(|| anyhow::anyhow!("{}: no validated checkpoint", dir.display()))?;
    let ckpt = crowdnav_checkpoint::root_of(&dir).join(crowdnav_checkpoint::dir_name(chosen.version));
    tracing::info!(
        "{} seed {seed}: chose v{} (validation success {:.3}, window mean {smoothed:.3}); evaluating it on the test split",
        r.name,
        chosen.version,
        chosen.success_rate
    );
    let summary = test_eval(&PlannerArgs::policy(&ckpt), out, data, console)?;
    // The small artefacts; the chosen model without its optimizer state.
    let policy = out.join("policy");
    std::fs::create_dir_all(&policy)?;
    for name in [crowdnav_checkpoint::MANIFEST_FILE, crowdnav_checkpoint::MODEL_FILE] {
        std::fs::copy(ckpt.join(name), policy.join(name)).with_context(|| format!("cannot copy {}/{name}", ckpt.display()))?;
    }
    for (from, to) in [("metrics.jsonl", "metrics.jsonl"), (validate::FILE, validate::FILE), ("config.toml", "config.toml")] {
        std::fs::copy(dir.join(from), out.join(to)).with_context(|| format!("cannot copy {}/{from}", dir.display()))?;
    }
    let record = serde_json::json!({
        "run": r.name,
        "seed": seed,
        "version": chosen.version,
        "env_steps": chosen.env_steps,
        "selection": { "rule": validate::SELECTION_RULE, "validation": chosen, "window_mean_success": smoothed },
        "summary": summary,
    });
    write_json(&out.join(TEST_FILE), &record)?;
    Ok(summary.success_rate)
}

/// The one test-split evaluation of a planner: `test_episodes.csv` into `out`, the summary back.
fn test_eval(args: &PlannerArgs, out: &Path, data: Option<&Path>, console: Console) -> anyhow::Result<crowdnav_env::Summary> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let Built { mut env, mut planner, .. } = args.build(data, SplitArg::Test)?;
    let bar = crate::output::progress(env.scenarios().len() as u64, "test");
    if let Console::LearnerLog = console {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let records = crowdnav_env::evaluate(&mut env, planner.as_mut(), |_| bar.inc(1));
    bar.finish_and_clear();
    let opts = crowdnav_env::MetricOptions::default();
    let dt = env.config().time_step;
    crate::eval::write_episodes_csv(&out.join(EPISODES_FILE), &records, dt, opts)?;
    Ok(crowdnav_env::Summary::new(args.planner.name(), SplitArg::Test.name(), &records, dt, opts))
}

fn write_json(path: &Path, v: &impl Serialize) -> anyhow::Result<()> {
    let text = serde_json::to_string_pretty(v)?;
    write_atomic(path, |f| Ok(f.write_all(text.as_bytes())?))
}

/// Logs a finished result and, with `--commit`, commits its directory alone.
fn finished(commit: bool, out: &Path, message: &str) -> anyhow::Result<()> {
    tracing::info!("{message}: {}", out.display());
    if !commit {
        return Ok(());
    }
    let git = |args: &[&std::ffi::OsStr]| -> anyhow::Result<()> {
        let status = std::process::Command::new("git").args(args).status().context("cannot run git")?;
        ensure!(status.success(), "git {:?} failed ({status})", args);
        Ok(())
    };
    git(&["add".as_ref(), "--".as_ref(), out.as_os_str()])?;
    git(&["commit".as_ref(), "--quiet".as_ref(), "-m".as_ref(), message.as_ref(), "--".as_ref(), out.as_os_str()])
}

/// The metrics a table row reports: name, `Summary` JSON path, unit factor.
const METRICS: [(&str, &str, f64); 8] = [
    ("success", "/success_rate", 1.0),
    ("collision", "/collision_rate", 1.0),
    ("timeout", "/timeout_rate", 1.0),
    ("nav_time_s", "/nav_time_s/mean", 1.0),
    ("path_length_m", "/path_length_m/mean", 1.0),
    ("intrusion_pct", "/intrusion_ratio_pct/mean", 1.0),
    ("min_intrusion_dist_m", "/intrusion_min_dist_m/mean", 1.0),
    ("step_ms", "/step_compute_time_s/mean", 1e3),
];

/// One row of the report: a run over its seeds, or a baseline.
#[derive(Debug, Serialize)]
struct TableRow {
    name: String,
    label: String,
    /// Seeds with a result, and the seeds listed.
    seeds_done: usize,
    seeds_listed: usize,
    mean: Vec<(String, f64)>,
    /// Sample standard deviation over seeds (n − 1); none with fewer than two.
    std: Vec<(String, Option<f64>)>,
    per_seed: Vec<serde_json::Value>,
    paper: Option<PaperRow>,
}

fn metric(summary: &serde_json::Value, pointer: &str, scale: f64) -> f64 {
    summary.pointer(pointer).and_then(|v| v.as_f64()).map_or(f64::NAN, |v| v * scale)
}

fn read_json(path: &Path) -> anyhow::Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))
}

fn row(name: &str, label: &str, listed: usize, records: Vec<serde_json::Value>, paper: Option<PaperRow>) -> TableRow {
    let values = |p: &str, scale: f64| records.iter().map(|r| metric(&r["summary"], p, scale)).collect::<Vec<f64>>();
    let mean = METRICS.iter().map(|&(k, p, f)| (k.to_string(), mean_of(&values(p, f)))).collect();
    let std = METRICS.iter().map(|&(k, p, f)| (k.to_string(), sample_std(&values(p, f)))).collect();
    let per_seed = records
        .iter()
        .map(|r| {
            let mut m = serde_json::Map::new();
            for key in ["seed", "version", "env_steps"] {
                m.insert(key.into(), r[key].clone());
            }
            m.insert("validation_success".into(), r.pointer("/selection/validation/success_rate").cloned().unwrap_or_default());
            for (k, p, f) in METRICS {
                m.insert(k.into(), serde_json::json!(metric(&r["summary"], p, f)));
            }
            serde_json::Value::Object(m)
        })
        .collect();
    TableRow { name: name.into(), label: label.into(), seeds_done: records.len(), seeds_listed: listed, mean, std, per_seed, paper }
}

fn mean_of(v: &[f64]) -> f64 {
    if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 }
}

fn sample_std(v: &[f64]) -> Option<f64> {
    (v.len() >= 2).then(|| {
        let m = mean_of(v);
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
    })
}

fn report(e: &Experiment) -> anyhow::Result<()> {
    let results = e.results_dir();
    let mut rows = Vec::new();
    let mut picks = Vec::new();
    for r in &e.runs {
        let seeds = e.seeds(r);
        let mut finished = Vec::new();
        for &s in seeds {
            let p = e.seed_results(r, s).join(TEST_FILE);
            if p.is_file() {
                finished.push((s, read_json(&p)?));
            }
        }
        let label = r.label.as_deref().unwrap_or(&r.name);
        picks.push((label.to_string(), picks_per_three(seeds, &finished)));
        rows.push(row(&r.name, label, seeds.len(), finished.into_iter().map(|(_, v)| v).collect(), r.paper.clone()));
    }
    picks.retain(|(_, p)| !p.is_empty());
    for b in &e.baselines {
        let p = results.join(&b.name).join(TEST_FILE);
        let records = if p.is_file() { vec![read_json(&p)?] } else { vec![] };
        rows.push(row(&b.name, b.label.as_deref().unwrap_or(&b.name), 1, records, b.paper.clone()));
    }
    ensure!(rows.iter().any(|r| r.seeds_done > 0), "{}: no results yet; run `crowdnav experiment run` first", results.display());
    std::fs::create_dir_all(&results)?;
    let paths = path_lengths(e, &results)?;
    let mut md = table_md(e, &rows);
    md += &picks_md(&picks);
    md += &path_length_md(&paths);
    write_atomic(&results.join("table.md"), |f| Ok(f.write_all(md.as_bytes())?))?;
    write_json(
        &results.join("table.json"),
        &serde_json::json!({ "experiment": e.experiment.name, "selection_rule": validate::SELECTION_RULE, "rows": rows,
            "pick_rule": SHIP_RULE, "picks_per_three": picks.iter().map(|(l, p)| serde_json::json!({ "label": l, "groups": p })).collect::<Vec<_>>(),
            "path_length": paths }),
    )?;
    let curves = curves(e, &results)?;
    let figure = path_length_png(&paths, &results)?;
    print!("{md}");
    println!("wrote {}, {}, {} and {}", results.join("table.md").display(), results.join("table.json").display(), curves.display(), figure.display());
    Ok(())
}

/// Path length over a model's successful test episodes (all finished seeds pooled), with the
/// 95 % confidence interval of the mean and Welch's t-test against the human driver, as the
/// paper's path-length figure and its MPC-vs-human test.
#[derive(Debug, Serialize)]
struct PathLength {
    label: String,
    episodes: usize,
    mean_m: f64,
    ci95_m: f64,
    /// Against the human driver's episodes (none for the driver itself or below 2 episodes).
    welch_vs_human: Option<crate::stats::Welch>,
    human_driver: bool,
}

/// `path_length_m` of the successful episodes of one `test_episodes.csv`.
fn successful_paths(csv: &Path) -> anyhow::Result<Vec<f64>> {
    let text = std::fs::read_to_string(csv).with_context(|| format!("cannot read {}", csv.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).ok_or_else(|| anyhow::anyhow!("{}: no column `{name}`", csv.display()));
    let (outcome, path) = (col("outcome")?, col("path_length_m")?);
    let mut out = Vec::new();
    for (i, line) in lines.enumerate() {
        let cells: Vec<&str> = line.split(',').collect();
        let cell = |k: usize| cells.get(k).copied().ok_or_else(|| anyhow::anyhow!("{}:{}: too few columns", csv.display(), i + 2));
        if cell(outcome)? == "success" {
            out.push(cell(path)?.parse::<f64>().with_context(|| format!("{}:{}: path_length_m", csv.display(), i + 2))?);
        }
    }
    Ok(out)
}

fn path_lengths(e: &Experiment, results: &Path) -> anyhow::Result<Vec<PathLength>> {
    let mut groups: Vec<(String, Vec<f64>, bool)> = Vec::new();
    for r in &e.runs {
        let mut v = Vec::new();
        for s in e.seeds(r) {
            let dir = e.seed_results(r, *s);
            if dir.join(TEST_FILE).is_file() {
                v.extend(successful_paths(&dir.join(EPISODES_FILE))?);
            }
        }
        groups.push((r.label.clone().unwrap_or_else(|| r.name.clone()), v, false));
    }
    for b in &e.baselines {
        let dir = results.join(&b.name);
        let v = if dir.join(TEST_FILE).is_file() { successful_paths(&dir.join(EPISODES_FILE))? } else { vec![] };
        groups.push((b.label.clone().unwrap_or_else(|| b.name.clone()), v, b.planner == PlannerArg::HumanDriver.name()));
    }
    let human: Option<Vec<f64>> = groups.iter().find(|g| g.2).map(|g| g.1.clone()).filter(|v| v.len() >= 2);
    Ok(groups
        .into_iter()
        .filter(|(_, v, _)| v.len() >= 2)
        .map(|(label, v, is_human)| {
            let (mean, sd, n) = crate::stats::describe(&v);
            let welch = human.as_ref().filter(|_| !is_human).map(|h| crate::stats::welch(&v, h));
            let ci95_m = crate::stats::t_975(n as f64 - 1.0) * sd / (n as f64).sqrt();
            PathLength { label, episodes: n, mean_m: mean, ci95_m, welch_vs_human: welch, human_driver: is_human }
        })
        .collect())
}

fn path_length_md(paths: &[PathLength]) -> String {
    let mut s = String::from(
        "\n## Path length (successful test episodes, seeds pooled)\n\nMean with its 95 % confidence interval; Welch's t-test of each model against the human driver (the paper: MPC min. collision prob. vs human, t = −4.121, p < 0.001).\n\n| model | episodes | path (m) | 95 % CI | t vs human | dof | p |\n|---|---|---|---|---|---|---|\n",
    );
    for p in paths {
        let (t, dof, pv) = match &p.welch_vs_human {
            Some(w) => (format!("{:.3}", w.t), format!("{:.1}", w.dof), format!("{:.2e}", w.p)),
            None => ("–".into(), "–".into(), "–".into()),
        };
        s += &format!("| {} | {} | {:.2} | ± {:.2} | {t} | {dof} | {pv} |\n", p.label, p.episodes, p.mean_m, p.ci95_m);
    }
    s
}

/// The path-length figure: one row per model, the mean and its 95 % CI, the human driver's mean
/// as a reference line.
fn path_length_png(paths: &[PathLength], results: &Path) -> anyhow::Result<PathBuf> {
    let rows: Vec<Interval> = paths.iter().map(|p| Interval { label: &p.label, mean: p.mean_m, half_width: p.ci95_m }).collect();
    let human = paths.iter().find(|p| p.human_driver).map(|p| ("human driver's mean", p.mean_m));
    let png = intervals_png("path length of successful test episodes (seeds pooled)", "path length (m)", &rows, human)?;
    let out = results.join("path_length.png");
    write_atomic(&out, |f| Ok(f.write_all(&png)?))?;
    Ok(out)
}

fn table_md(e: &Experiment, rows: &[TableRow]) -> String {
    let cell = |r: &TableRow, k: usize| -> String {
        let m = r.mean[k].1;
        if !m.is_finite() {
            return "–".into();
        }
        let digits = if k < 3 { 3 } else { 2 };
        match r.std[k].1 {
            Some(s) => format!("{m:.digits$} ± {s:.digits$}"),
            None => format!("{m:.digits$}"),
        }
    };
    let paper = |r: &TableRow| match &r.paper {
        Some(p) => format!("{:.2} / {:.2} / {:.2}", p.success, p.collision, p.timeout),
        None => "–".into(),
    };
    let mut s = format!("# Experiment `{}`\n\n", e.experiment.name);
    if !e.experiment.description.is_empty() {
        s += &format!("{}\n\n", e.experiment.description.trim());
    }
    s += &format!(
        "Test split, 58 episodes per seed; mean ± sample std over seeds. Checkpoint selection, on the validation split only: {}.\n\n",
        validate::SELECTION_RULE
    );
    s += "| model | seeds | success | collision | time-out | nav time (s) | path (m) | intrusion (%) | step (ms) | paper s / c / t |\n";
    s += "|---|---|---|---|---|---|---|---|---|---|\n";
    for r in rows {
        let seeds = if r.seeds_listed > 1 || r.seeds_done != 1 { format!("{}/{}", r.seeds_done, r.seeds_listed) } else { "–".into() };
        let cells: Vec<String> = [0, 1, 2, 3, 4, 5, 7].iter().map(|&k| cell(r, k)).collect();
        s += &format!("| {} | {seeds} | {} | {} |\n", r.label, cells.join(" | "), paper(r));
    }
    s += "\n## Per seed\n\n| model | seed | chosen version | env steps | validation success | test success | collision | time-out |\n|---|---|---|---|---|---|---|---|\n";
    for r in rows.iter().filter(|r| r.per_seed.iter().any(|p| !p["seed"].is_null())) {
        for p in &r.per_seed {
            let f = |k: &str| p[k].as_f64().map_or("–".into(), |v| format!("{v:.3}"));
            s += &format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
                r.label,
                p["seed"],
                p["version"],
                p["env_steps"],
                f("validation_success"),
                f("success"),
                f("collision"),
                f("timeout")
            );
        }
    }
    s
}

fn picks_md(picks: &[(String, Vec<PickOfThree>)]) -> String {
    if picks.is_empty() {
        return String::new();
    }
    let mut s = format!(
        "\n## One seed in three, picked by validation\n\nWhat a user gets who trains three seeds and keeps one the way `crowdnav experiment ship` does ({SHIP_RULE}): the listed seeds in consecutive groups of three, groups with an unfinished seed left out, each pick's test row the one it already has (the test split is not evaluated again). Mean ± sample std over groups.\n\n| model | groups | picked seeds | success | collision | time-out |\n|---|---|---|---|---|---|\n"
    );
    for (label, groups) in picks {
        let cell = |f: fn(&PickOfThree) -> f64| {
            let v: Vec<f64> = groups.iter().map(f).collect();
            match sample_std(&v) {
                Some(sd) => format!("{:.3} ± {sd:.3}", mean_of(&v)),
                None => format!("{:.3}", mean_of(&v)),
            }
        };
        let picked: Vec<String> = groups.iter().map(|g| format!("{} of {:?}", g.picked, g.seeds)).collect();
        s += &format!(
            "| {label} | {} | {} | {} | {} | {} |\n",
            groups.len(),
            picked.join(", "),
            cell(|g| g.success),
            cell(|g| g.collision),
            cell(|g| g.timeout)
        );
    }
    s
}

/// Mean over seeds at each x and the min–max band, for series that share their x points.
/// x, then the mean, min and max over seeds at each x.
type Curve = (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>);

fn over_seeds(series: &[Vec<(f64, f64)>]) -> Curve {
    let mut xs: Vec<f64> = series.iter().flat_map(|s| s.iter().map(|p| p.0)).collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    let (mut mean, mut lo, mut hi) = (vec![], vec![], vec![]);
    for &x in &xs {
        let ys: Vec<f64> = series.iter().filter_map(|s| s.iter().find(|p| p.0 == x).map(|p| p.1)).filter(|y| y.is_finite()).collect();
        mean.push(mean_of(&ys));
        lo.push(ys.iter().copied().fold(f64::INFINITY, f64::min));
        hi.push(ys.iter().copied().fold(f64::NEG_INFINITY, f64::max));
    }
    (xs, mean, lo, hi)
}

/// Each run's colour, by its place in the experiment file.
const RUN_COLOURS: [Rgb; 7] = [INK, SIGMA, GOAL, ALERT, PLAN, WARN, Rgb(0, 150, 160)];

/// Success rates of runs `(index, name, curve)`: the mean over seeds with the min–max band.
fn seed_band_panel<'a>(title: &'a str, curves: &[(usize, &'a str, &'a Curve)]) -> Panel<'a> {
    let colour = |i: usize| RUN_COLOURS[i % RUN_COLOURS.len()];
    Panel {
        title,
        x_label: "env steps",
        y_label: "success rate",
        lines: curves.iter().map(|&(i, name, c)| Line { name, xs: &c.0, ys: &c.1, colour: colour(i) }).collect(),
        bands: curves.iter().map(|&(i, _, c)| Band { xs: &c.0, lo: &c.2, hi: &c.3, colour: colour(i) }).collect(),
        y_range: Some((0.0, 1.0)),
        legend: LegendAt::LowerRight,
    }
}

/// Validation success and training success per run, mean over seeds with the min–max band.
fn curves(e: &Experiment, results: &Path) -> anyhow::Result<PathBuf> {
    // Runs without a finished seed are left out; each run keeps its colour by its place in the file.
    let mut val = Vec::new();
    let mut train = Vec::new();
    for (k, r) in e.runs.iter().enumerate() {
        let (mut v, mut t) = (vec![], vec![]);
        for s in e.seeds(r) {
            let dir = e.seed_results(r, *s);
            if !dir.join(TEST_FILE).is_file() {
                continue;
            }
            v.push(
                validate::read_rows(&dir)?
                    .iter()
                    .filter(|row| row.split == "validation")
                    .map(|row| (row.env_steps as f64, row.success_rate))
                    .collect::<Vec<_>>(),
            );
            let text = std::fs::read_to_string(dir.join("metrics.jsonl"))?;
            let pts = text
                .lines()
                .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
                .map(|m| (m["env_steps"].as_f64().unwrap_or(f64::NAN), m["success_rate"].as_f64().unwrap_or(f64::NAN)))
                .collect();
            t.push(pts);
        }
        if v.is_empty() {
            continue;
        }
        val.push((k, r.label.clone().unwrap_or_else(|| r.name.clone()), over_seeds(&v)));
        train.push((k, over_seeds(&t)));
    }
    let val: Vec<(usize, &str, &Curve)> = val.iter().map(|(i, name, c)| (*i, name.as_str(), c)).collect();
    let train: Vec<(usize, &str, &Curve)> = train.iter().map(|(i, c)| (*i, "", c)).collect();
    let png = panels_png(
        (1400, 620),
        2,
        &[
            seed_band_panel("validation success (deterministic policy), mean and seed range", &val),
            seed_band_panel("training success (last 100 episodes), mean and seed range", &train),
        ],
    )?;
    let out = results.join("curves.png");
    write_atomic(&out, |f| Ok(f.write_all(&png)?))?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_merge_table_by_table() {
        let mut base: toml::Table = toml::from_str("[run]\nseed = 1\nnetwork = \"fast\"\n[env]\nprediction = \"none\"\n").unwrap();
        let over: toml::Table = toml::from_str("[run]\nseed = 7\n[env.reward]\ndanger_penalty = \"speed-dependent\"\n").unwrap();
        merge(&mut base, &over);
        assert_eq!(base["run"]["seed"].as_integer(), Some(7));
        assert_eq!(base["run"]["network"].as_str(), Some("fast"));
        assert_eq!(base["env"]["prediction"].as_str(), Some("none"));
        assert_eq!(base["env"]["reward"]["danger_penalty"].as_str(), Some("speed-dependent"));
    }

    fn temp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("crowdnav-exp-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_seed_config_carries_the_run_name_seed_and_budget_and_bad_files_name_the_field() {
        let dir = temp("load");
        std::fs::write(dir.join("base.toml"), "[run]\nnetwork = \"fast\"\n[ppo]\nlr = 3e-4\n").unwrap();
        let file = dir.join("e.toml");
        let text = format!(
            "[experiment]\nname = \"t3\"\nseeds = [1, 2]\ntotal_env_steps = 5000\n\n[[run]]\nname = \"no-pred\"\nconfig = \"{}\"\n[run.overrides.env]\nprediction = \"none\"\n\n[[baseline]]\nname = \"human\"\nplanner = \"human-driver\"\n",
            dir.join("base.toml").display()
        );
        std::fs::write(&file, &text).unwrap();
        let e = Experiment::load(&file).unwrap();
        let cfg: crate::config::Config = toml::from_str(&e.config_text(&e.runs[0], 2).unwrap()).unwrap();
        assert_eq!((cfg.run.name.as_str(), cfg.run.seed, cfg.run.total_env_steps), ("t3-no-pred-s2", 2, 5000));
        assert_eq!(cfg.ppo.lr, 3e-4);
        let bad = |t: String, want: &str| {
            std::fs::write(&file, t).unwrap();
            let err = format!("{:#}", Experiment::load(&file).unwrap_err());
            assert!(err.contains(want), "{err}");
        };
        bad(text.replace("prediction = \"none\"", "prediction = \"psychic\""), "psychic");
        bad(text.replace("human-driver", "autopilot"), "allowed values are human-driver");
        bad(text.replace("name = \"human\"", "name = \"no-pred\""), "used twice");
        bad(text.replace("name = \"t3\"", "name = \"T 3\""), "experiment.name");
        bad(text.replace("seeds = [1, 2]", "seeds = []"), "experiment.seeds");
        std::fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn the_committed_experiments_and_run_configs_load() {
        let files = |dir: &str| {
            let mut v: Vec<PathBuf> =
                std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).filter(|p| p.extension().is_some_and(|x| x == "toml")).collect();
            v.sort();
            v
        };
        let experiments = files("experiments");
        assert!(!experiments.is_empty());
        for f in experiments {
            Experiment::load(&f).unwrap_or_else(|e| panic!("{}: {e:#}", f.display()));
        }
        for f in files("deploy/configs").into_iter().chain([PathBuf::from("deploy/local.toml")]) {
            crate::config::Config::load(Some(&f)).unwrap_or_else(|e| panic!("{}: {e:#}", f.display()));
        }
    }

    #[test]
    fn the_report_row_is_the_mean_and_sample_std_over_seeds() {
        let rec = |seed: u64, s: f64| serde_json::json!({"seed": seed, "version": 900, "env_steps": 864000, "summary": {"success_rate": s, "collision_rate": 1.0 - s, "timeout_rate": 0.0, "step_compute_time_s": {"mean": 0.0005}}});
        let r = row("m", "M", 3, vec![rec(1, 0.9), rec(2, 0.95), rec(3, 1.0)], None);
        assert!((r.mean[0].1 - 0.95).abs() < 1e-12);
        assert!((r.std[0].1.unwrap() - 0.05).abs() < 1e-12);
        assert!((r.mean[7].1 - 0.5).abs() < 1e-12, "step time in ms");
        assert!(r.mean[3].1.is_nan(), "a metric a record lacks is missing, not zero");
        assert_eq!(row("m", "M", 3, vec![rec(1, 0.9)], None).std[0].1, None);
    }

    #[test]
    fn validation_picks_one_seed_per_group_of_three_and_never_looks_at_test() {
        let rec = |seed: u64, val: f64, window: f64, val_coll: f64, test: f64| {
            (
                seed,
                serde_json::json!({"seed": seed, "selection": {"validation": {"success_rate": val, "collision_rate": val_coll}, "window_mean_success": window},
                    "summary": {"success_rate": test, "collision_rate": 1.0 - test, "timeout_rate": 0.0}}),
            )
        };
        let finished = vec![
            // Group 1: the highest validation wins, whatever its test.
            rec(1, 0.958, 1.0, 0.0, 1.0),
            rec(2, 1.0, 0.9, 0.0, 0.7),
            rec(3, 0.979, 1.0, 0.0, 0.95),
            // Group 2: tied validation, then the window mean, then fewer validation collisions.
            rec(4, 1.0, 0.98, 0.0, 0.9),
            rec(5, 1.0, 0.99, 0.02, 0.8),
            rec(6, 1.0, 0.99, 0.0, 0.85),
            // Group 3: all tied: the lowest seed.
            rec(7, 1.0, 1.0, 0.0, 0.6),
            rec(8, 1.0, 1.0, 0.0, 0.99),
            rec(9, 1.0, 1.0, 0.0, 0.98),
            // Group 4 lacks seed 12.
            rec(10, 1.0, 1.0, 0.0, 1.0),
            rec(11, 1.0, 1.0, 0.0, 1.0),
        ];
        let listed: Vec<u64> = (1..=13).collect();
        let picks = picks_per_three(&listed, &finished);
        assert_eq!(picks.iter().map(|p| p.picked).collect::<Vec<_>>(), vec![2, 6, 7]);
        assert_eq!(picks[0].seeds, vec![1, 2, 3]);
        assert_eq!((picks[0].success, picks[1].success, picks[2].success), (0.7, 0.85, 0.6));
        // The order seeds are listed in does not matter, nor does a missing selection win.
        let mut shuffled = finished[..3].to_vec();
        shuffled.reverse();
        shuffled.push((13, serde_json::json!({"seed": 13, "summary": {"success_rate": 1.0}})));
        assert_eq!(pick_by_validation(&shuffled).map(|p| p.0), Some(2));
        let md = picks_md(&[("M".into(), picks)]);
        assert!(md.contains("| M | 3 | 2 of [1, 2, 3], 6 of [4, 5, 6], 7 of [7, 8, 9] | 0.717 ± 0.126 |"), "{md}");
    }

    #[test]
    fn seeds_average_where_they_share_an_x() {
        let (xs, mean, lo, hi) = over_seeds(&[vec![(1.0, 0.2), (2.0, 0.4)], vec![(1.0, 0.6), (2.0, 0.8), (3.0, 1.0)]]);
        assert_eq!(xs, vec![1.0, 2.0, 3.0]);
        assert!((mean[0] - 0.4).abs() < 1e-12 && (mean[2] - 1.0).abs() < 1e-12);
        assert_eq!((lo[1], hi[1]), (0.4, 0.8));
    }
}
