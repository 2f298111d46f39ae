//! `crowdnav eval`: one planner over one split, the authors' evaluation protocol (one env, no
//! auto-reset, scenarios in ascending order), printed as a Table III row or JSON.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;
use clap::ValueEnum;
use crowdnav_env::{CrowdEnv, EnvConfig, EpisodeRecord, GoalSeek, HumanDriver, MetricOptions, Planner, PredictionMode, Scenario, Summary, TrajectoryPredictor};
use crowdnav_mpc::{MpcHandle, MpcVariant};
use crowdnav_policy::TrainedPolicy;
use crowdnav_predictor::{DropoutMode, PredictorOptions, PredictorSpec, Pretrained};

use crate::config::{Config, Setting, load_scenarios};
use crate::output::{Format, print_table, progress};
use crate::scenarios::SplitArg;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PlannerArg {
    /// Replay the logged driver of the ego car (the paper's Human-Driver row).
    HumanDriver,
    /// Head straight for the goal at --speed-fraction of v_max, ignoring pedestrians.
    GoalSeek,
    /// MPC, minimum-distance hard constraint (ED-MPC-EDC).
    MpcEdHard,
    /// MPC, minimum-distance soft constraint with bounded slack (ED-MPC-AEDC).
    MpcEdSoft,
    /// MPC, collision-probability (Mahalanobis) hard constraint (ED-MPC-MDC).
    MpcMdHard,
    /// MPC with the distance term in the cost only (no constraint): an ablation.
    MpcEdCost,
    /// A trained DRL policy (--checkpoint), deterministic: the Gaussian mean.
    Policy,
}

impl PlannerArg {
    pub fn name(self) -> &'static str {
        match self {
            PlannerArg::HumanDriver => "human-driver",
            PlannerArg::GoalSeek => "goal-seek",
            PlannerArg::MpcEdHard => "mpc-ed-hard",
            PlannerArg::MpcEdSoft => "mpc-ed-soft",
            PlannerArg::MpcMdHard => "mpc-md-hard",
            PlannerArg::MpcEdCost => "mpc-ed-cost",
            PlannerArg::Policy => "policy",
        }
    }

    /// The MPC variant, for the MPC planners.
    pub fn mpc(self) -> Option<MpcVariant> {
        match self {
            PlannerArg::MpcEdHard => Some(MpcVariant::EdHard),
            PlannerArg::MpcEdSoft => Some(MpcVariant::EdSoft),
            PlannerArg::MpcMdHard => Some(MpcVariant::MdHard),
            PlannerArg::MpcEdCost => Some(MpcVariant::EdCost),
            _ => None,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PredictionArg {
    /// No prediction (2 features per pedestrian).
    None,
    /// Ground-truth future positions from the data (14 features, prediction reward).
    Truth,
    /// A trained predictor, see --predictor (14 features, or 42 with UAW-PCG's covariances).
    Inferred,
}

impl PredictionArg {
    fn mode(self) -> PredictionMode {
        match self {
            PredictionArg::None => PredictionMode::None,
            PredictionArg::Truth => PredictionMode::Truth,
            PredictionArg::Inferred => PredictionMode::Inferred,
        }
    }
}

/// How to build the env and the planner: shared by `eval` and `render`.
#[derive(clap::Args, Debug, Clone)]
pub struct PlannerArgs {
    /// Who drives the AV.
    #[arg(long, value_enum)]
    pub planner: PlannerArg,
    /// goal-seek: speed as a fraction of v_max (raw action a0, clipped to [-1, 1] by the env).
    #[arg(long, default_value_t = 0.8, value_name = "F")]
    pub speed_fraction: f32,
    /// Source of the pedestrians' predicted future (overrides the config's env.prediction; MPC
    /// planners default to `truth`, and naming a --predictor means `inferred`).
    #[arg(long, value_enum)]
    pub prediction: Option<PredictionArg>,
    /// The trained predictor of `--prediction inferred`: uaw-pcg (the authors' UAW-PCG, with
    /// covariances), pcg-itsc2023, crowdnav-uaw-pcg, crowdnav-pcg, or a safetensors weights file
    /// [default: a policy's training predictor, else uaw-pcg].
    #[arg(long, value_name = "NAME|PATH")]
    pub predictor: Option<String>,
    /// The predictor's dropout at inference: `on` as the authors ran it, `off`, or `seeded`
    /// (reproducible masks, cached predictions) [default: a policy's training setting, else on].
    #[arg(long, value_enum)]
    pub dropout: Option<DropoutMode>,
    /// TOML config file (its [env] section); missing fields take the paper's defaults. For
    /// `--planner policy` the default is the configuration the checkpoint was trained with.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// `--planner policy`: a run directory, its checkpoints/, a `latest` file or a version dir;
    /// or a gRPC server, grpc://HOST:PORT[/VERSION] (its latest without VERSION), pulled into the
    /// user cache first (token from $CROWDNAV_GRPC_TOKEN; grpcs:// with $CROWDNAV_GRPC_CA for TLS).
    #[arg(long, value_name = "PATH|URL", conflicts_with = "pretrained")]
    pub checkpoint: Option<PathBuf>,
    /// `--planner policy`: a policy that ships with crowdnav, by name (`crowdnav policies` lists
    /// them with the rows they scored).
    #[arg(long, value_name = "NAME")]
    pub pretrained: Option<String>,
    /// `--planner policy`: act with each pair of adjacent linears folded into one matrix once
    /// when the policy loads (as `[actor] fused_linear_pairs`): fewer multiply-adds per decision,
    /// actions equal up to rounding (ours; off: the authors' computation).
    #[arg(long)]
    pub fused_linear_pairs: bool,
    /// Sets one config field over the config (or the policy's own), repeatable:
    /// `--set env.fixes.at_rest_heading_from_path=true`, `--set mpc.md_covariance=accumulated`. Unknown fields and
    /// invalid values are refused with the field's name.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub settings: Vec<Setting>,
    /// The policy, once read: env, predictor, dropout and planner all come from it.
    #[arg(skip)]
    pub loaded: std::sync::OnceLock<Box<TrainedPolicy>>,
}

/// An env with its planner; `mpc` gives the MPC planners' per-step statistics.
pub struct Built {
    pub env: CrowdEnv,
    pub planner: Box<dyn Planner>,
    pub mpc: Option<MpcHandle>,
}

impl PlannerArgs {
    /// A trained policy under the settings it was trained with (its config, predictor, dropout).
    pub fn policy(checkpoint: &Path) -> PlannerArgs {
        PlannerArgs {
            planner: PlannerArg::Policy,
            speed_fraction: 0.8,
            prediction: None,
            predictor: None,
            dropout: None,
            config: None,
            checkpoint: Some(checkpoint.to_path_buf()),
            pretrained: None,
            fused_linear_pairs: false,
            settings: Vec::new(),
            loaded: Default::default(),
        }
    }

    /// Replaces a `grpc://` `--checkpoint` by the local copy pulled from the server, so that the
    /// rest only ever sees a path.
    pub fn fetch_remote_checkpoint(&mut self) -> anyhow::Result<()> {
        if let Some(spec) = self.checkpoint.as_deref().filter(|c| crate::remote::is_remote(c)) {
            self.checkpoint = Some(crate::remote::fetch_checkpoint(spec)?);
        }
        Ok(())
    }

    /// The env config this planner runs under: the file's (a policy's training env without
    /// one), with the CLI overrides.
    pub fn env_config(&self) -> anyhow::Result<EnvConfig> {
        let trained = self.trained_policy()?;
        let mut env = self.config(trained)?.env;
        match (self.prediction, &self.predictor) {
            (Some(p), _) => env.prediction = p.mode(),
            // A user who names a predictor wants it used.
            (None, Some(_)) => env.prediction = PredictionMode::Inferred,
            // An MPC needs forecasts; without a trained predictor the data's own future is used.
            (None, None) if self.planner.mpc().is_some() && env.prediction == PredictionMode::None => env.prediction = PredictionMode::Truth,
            (None, None) => {}
        }
        env.human_driver = self.planner == PlannerArg::HumanDriver;
        if env.human_driver && env.prediction != PredictionMode::None {
            anyhow::bail!("--planner human-driver replays the log in the no-prediction env; drop --prediction");
        }
        if env.prediction == PredictionMode::Inferred {
            self.predictor_spec(trained)?.configure(&mut env)?;
        } else if let Some(p) = &self.predictor {
            anyhow::bail!("--predictor {p} is the model of `--prediction inferred`, but the prediction is `{}`", env.prediction.name());
        }
        if !(-1.0..=1.0).contains(&self.speed_fraction) {
            anyhow::bail!("--speed-fraction {}: must lie in [-1, 1]", self.speed_fraction);
        }
        env.validate()?;
        Ok(env)
    }

    /// `--config` (a policy's training env without one), then the `--set` fields.
    fn config(&self, trained: Option<&TrainedPolicy>) -> anyhow::Result<Config> {
        let cfg = match (&self.config, trained) {
            (None, Some(policy)) => Config { env: policy.spec.env.clone(), ..Config::default() },
            _ => Config::load(self.config.as_deref())?,
        };
        cfg.with_settings(&self.settings)
    }

    /// The policy of `--planner policy` (its spec and weights), from --checkpoint or --pretrained;
    /// read (and verified) once.
    fn trained_policy(&self) -> anyhow::Result<Option<&TrainedPolicy>> {
        if self.planner != PlannerArg::Policy {
            anyhow::ensure!(
                self.checkpoint.is_none() && self.pretrained.is_none(),
                "--checkpoint and --pretrained choose the policy of `--planner policy`, not of `--planner {}`",
                self.planner.name()
            );
            anyhow::ensure!(!self.fused_linear_pairs, "--fused-linear-pairs changes how `--planner policy` computes, not `--planner {}`", self.planner.name());
            return Ok(None);
        }
        if let Some(p) = self.loaded.get() {
            return Ok(Some(p));
        }
        let policy = match (&self.checkpoint, &self.pretrained) {
            (Some(path), _) => TrainedPolicy::load(path)?,
            (None, Some(name)) => crate::pretrained::find(name)?.policy()?,
            (None, None) => anyhow::bail!(
                "--planner policy needs --checkpoint PATH (a run dir, its checkpoints/, latest, or a version dir) or --pretrained NAME (one of: {})",
                crate::pretrained::names()
            ),
        };
        Ok(Some(self.loaded.get_or_init(|| Box::new(policy))))
    }

    /// The `--predictor` model; a policy defaults to its training one, anything else to UAW-PCG.
    fn predictor_spec(&self, trained: Option<&TrainedPolicy>) -> anyhow::Result<PredictorSpec> {
        let name = match (&self.predictor, trained.and_then(|t| t.spec.predictor.as_ref())) {
            (Some(name), _) => name.as_str(),
            (None, Some(p)) => p.name.as_str(),
            (None, None) => return Ok(PredictorSpec::Pretrained(Pretrained::UawPcg)),
        };
        PredictorSpec::parse(name).context("--predictor")
    }

    /// The `--dropout` mode; a policy defaults to the one it was trained with (so that it sees
    /// the forecasts it learned from).
    pub fn dropout(&self) -> DropoutMode {
        self.dropout.or_else(|| self.trained_policy().ok().flatten().and_then(|t| t.spec.predictor.as_ref().map(|p| p.dropout))).unwrap_or(DropoutMode::On)
    }

    /// The trained predictor of `--prediction inferred` (None for the other modes).
    fn trained_predictor(&self, cfg: &EnvConfig, data: Option<&Path>) -> anyhow::Result<Option<Arc<dyn TrajectoryPredictor>>> {
        if cfg.prediction != PredictionMode::Inferred {
            return Ok(None);
        }
        let spec = self.predictor_spec(self.trained_policy()?)?;
        let opts = PredictorOptions { dropout: self.dropout(), ..PredictorOptions::default() };
        let p = spec.load(data, &opts).with_context(|| format!("--predictor {spec}"))?;
        tracing::debug!("predictor {} (uncertainty-aware: {}, dropout {:?})", p.name(), p.uncertainty_aware(), opts.dropout);
        Ok(Some(p))
    }

    fn planner(&self) -> anyhow::Result<(Box<dyn Planner>, Option<MpcHandle>)> {
        Ok(match self.planner {
            PlannerArg::HumanDriver => (Box::new(HumanDriver), None),
            PlannerArg::GoalSeek => (Box::new(GoalSeek { speed_fraction: self.speed_fraction }), None),
            PlannerArg::Policy => {
                let policy = self.trained_policy()?.expect("checked by env_config");
                (Box::new(policy.planner_with(self.fused_linear_pairs)?), None)
            }
            p => {
                let variant = p.mpc().expect("the other planners are MPC");
                let cfg = self.config(None)?.mpc;
                cfg.validate().map_err(|e| anyhow::anyhow!("config section [mpc]: {e}"))?;
                let (planner, handle) = crowdnav_mpc::planner(variant, cfg);
                (planner, Some(handle))
            }
        })
    }

    /// The env over `split`'s scenarios and the planner, ready to run.
    pub fn build(&self, data: Option<&Path>, split: SplitArg) -> anyhow::Result<Built> {
        let cfg = self.env_config()?;
        let set = load_scenarios(data, &cfg)?;
        self.build_list(data, crowdnav_env::scenario_list(&set, split.split()))
    }

    /// Like `build`, over a given scenario list (`data` locates the authors' predictor weights).
    pub fn build_list(&self, data: Option<&Path>, list: Arc<Vec<Arc<Scenario>>>) -> anyhow::Result<Built> {
        let cfg = self.env_config()?;
        let predictor = self.trained_predictor(&cfg, data)?;
        let env = CrowdEnv::new(cfg, list, predictor)?;
        let (planner, mpc) = self.planner()?;
        Ok(Built { env, planner, mpc })
    }
}

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    planner: PlannerArgs,
    /// Which scenarios to evaluate on (the paper reports the test split).
    #[arg(long, value_enum, default_value_t = SplitArg::Test)]
    split: SplitArg,
    /// Output format: a Table III row, or one JSON object.
    #[arg(long, value_enum, default_value_t)]
    format: Format,
    /// Also write one CSV row per episode to this file.
    #[arg(long, value_name = "PATH")]
    episodes_csv: Option<PathBuf>,
    /// Nav time as steps·dt instead of the authors' (steps−1)·dt.
    #[arg(long)]
    nav_time_full_steps: bool,
    /// Intrusion distance/speed as the mean of per-episode minima (the paper's wording) instead of
    /// the authors' pooling over all intrusion steps.
    #[arg(long)]
    per_episode_intrusion: bool,
}

pub fn run(mut args: Args, data: Option<&Path>) -> anyhow::Result<()> {
    args.planner.fetch_remote_checkpoint()?;
    let Built { mut env, mut planner, mpc } = args.planner.build(data, args.split)?;
    let bar = progress(env.scenarios().len() as u64, "episodes");
    let records = crowdnav_env::evaluate(&mut env, planner.as_mut(), |_| bar.inc(1));
    bar.finish_and_clear();
    let opts = MetricOptions { nav_time_full_steps: args.nav_time_full_steps, per_episode_intrusion: args.per_episode_intrusion };
    let name = args.planner.planner.name();
    let summary = Summary::new(name, args.split.name(), &records, env.config().time_step, opts);
    let mpc_report = mpc.map(|h| {
        let predictor = env.predictor().map_or("none".to_string(), |p| p.name().to_string());
        crowdnav_mpc::report(name, &predictor, &h.episodes(), &records)
    });
    if let Some(path) = &args.episodes_csv {
        write_episodes_csv(path, &records, env.config().time_step, opts)?;
    }
    match args.format {
        Format::Json => {
            let mut v = serde_json::to_value(&summary)?;
            if let Some(m) = &mpc_report {
                v["prediction"] = serde_json::json!(env.config().prediction.name());
                v["infeasible_steps"] = serde_json::json!(m.infeasible_steps);
                v["solve_time_ms"] = serde_json::json!({"mean": m.mean_ms, "std": m.std_ms, "median": m.median_ms, "p99": m.p99_ms});
            }
            if env.config().prediction == PredictionMode::Inferred {
                v["prediction"] = serde_json::json!("inferred");
                v["predictor"] = serde_json::json!(env.predictor().map(|p| p.name().to_string()));
                v["uncertainty_aware"] = serde_json::json!(env.config().uncertainty_aware);
                v["dropout"] = serde_json::json!(args.planner.dropout());
            }
            println!("{}", serde_json::to_string_pretty(&v)?)
        }
        Format::Table => {
            print_summary(&summary);
            if let Some(p) = env.predictor().filter(|_| env.config().prediction == PredictionMode::Inferred) {
                println!(
                    "predictor {} (dropout {}, {}uncertainty-aware)",
                    p.name(),
                    args.planner.dropout().to_possible_value().map_or_else(String::new, |v| v.get_name().to_string()),
                    if p.uncertainty_aware() { "" } else { "not " }
                );
            }
            if let Some(m) = &mpc_report {
                println!(
                    "MPC ({} predictions): {} infeasible steps; solve time median {:.2} ms, p99 {:.2} ms",
                    env.config().prediction.name(),
                    m.infeasible_steps,
                    m.median_ms,
                    m.p99_ms
                );
            }
        }
    }
    Ok(())
}

/// Prints a summary as a row of the paper's Table III.
pub fn print_summary(s: &Summary) {
    let rows = vec![vec![
        s.planner.clone(),
        format!("{:.2}", s.success_rate),
        format!("{:.2}", s.collision_rate),
        format!("{:.2}", s.timeout_rate),
        s.nav_time_s.paper(),
        s.path_length_m.paper(),
        s.intrusion_ratio_pct.paper(),
        s.intrusion_min_dist_m.paper(),
        s.intrusion_speed_mps.paper(),
        format!("{:.2}±{:.2}", s.step_compute_time_s.mean * 1e3, s.step_compute_time_s.std * 1e3),
    ]];
    print_table(&["planner", "success", "collision", "timeout", "nav time s", "path m", "intrusion %", "min dist m", "speed m/s", "step ms"], &rows);
    println!("{} episodes on the {} split", s.episodes, s.split);
    if !s.collision_cases.is_empty() {
        println!("collisions: {:?}", s.collision_cases);
    }
    if !s.timeout_cases.is_empty() {
        println!("timeouts: {:?}", s.timeout_cases);
    }
}

pub(crate) fn write_episodes_csv(path: &Path, records: &[EpisodeRecord], dt: f64, opts: MetricOptions) -> anyhow::Result<()> {
    let mut out = String::from(
        "scenario,outcome,steps,nav_time_s,path_length_m,intrusion_steps,intrusion_ratio_pct,min_intrusion_dist_m,speed_at_min_intrusion_mps,episode_reward,start_speed_mps\n",
    );
    for r in records {
        let min = r.min_intrusion();
        let opt = |v: Option<f64>| v.map(|x| format!("{x:.6}")).unwrap_or_default();
        out += &format!(
            "{},{},{},{:.6},{:.6},{},{:.6},{},{},{:.6},{:.6}\n",
            r.scenario,
            r.outcome.name(),
            r.steps,
            r.nav_time_s(dt, opts.nav_time_full_steps),
            r.path_length_m,
            r.intrusions.len(),
            r.intrusion_ratio_pct(),
            opt(min.map(|m| m.dmin)),
            opt(min.map(|m| m.speed)),
            r.episode_reward,
            r.start_speed_mps(dt),
        );
    }
    let mut f = std::fs::File::create(path).with_context(|| format!("cannot write {}", path.display()))?;
    f.write_all(out.as_bytes())?;
    Ok(())
}
