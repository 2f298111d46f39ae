//! `crowdnav eval`: one planner over one split, the authors' evaluation protocol (one env, no
//! auto-reset, scenarios in ascending order), printed as a Table III row or JSON.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::ValueEnum;
use crowdnav_env::{CrowdEnv, EnvConfig, EpisodeRecord, GoalSeek, HumanDriver, MetricOptions, Planner, PredictionMode, Summary};

use crate::config::{Config, load_scenarios};
use crate::output::{Format, print_table, progress};
use crate::scenarios::SplitArg;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PlannerArg {
    /// Replay the logged driver of the ego car (the paper's Human-Driver row).
    HumanDriver,
    /// Head straight for the goal at --speed-fraction of v_max, ignoring pedestrians.
    GoalSeek,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PredictionArg {
    /// No prediction (2 features per pedestrian).
    None,
    /// Ground-truth future positions from the data (14 features, prediction reward).
    Truth,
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
    /// Source of the pedestrians' predicted future (overrides the config's env.prediction).
    #[arg(long, value_enum)]
    pub prediction: Option<PredictionArg>,
    /// TOML config file (its [env] section); missing fields take the paper's defaults.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
}

impl PlannerArgs {
    /// The env config this planner runs under: the file's, with the CLI overrides.
    pub fn env_config(&self) -> anyhow::Result<EnvConfig> {
        let mut env = Config::load(self.config.as_deref())?.env;
        if let Some(p) = self.prediction {
            env.prediction = match p {
                PredictionArg::None => PredictionMode::None,
                PredictionArg::Truth => PredictionMode::Truth,
            };
        }
        env.human_driver = self.planner == PlannerArg::HumanDriver;
        if env.human_driver && env.prediction != PredictionMode::None {
            anyhow::bail!("--planner human-driver replays the log in the no-prediction env; drop --prediction");
        }
        if !(-1.0..=1.0).contains(&self.speed_fraction) {
            anyhow::bail!("--speed-fraction {}: must lie in [-1, 1]", self.speed_fraction);
        }
        env.validate()?;
        Ok(env)
    }

    pub fn planner(&self) -> Box<dyn Planner> {
        match self.planner {
            PlannerArg::HumanDriver => Box::new(HumanDriver),
            PlannerArg::GoalSeek => Box::new(GoalSeek { speed_fraction: self.speed_fraction }),
        }
    }

    /// The env over `split`'s scenarios and the planner, ready to run.
    pub fn build(&self, data: Option<&Path>, split: SplitArg) -> anyhow::Result<(CrowdEnv, Box<dyn Planner>)> {
        let cfg = self.env_config()?;
        let set = load_scenarios(data, &cfg)?;
        let list = crowdnav_env::scenario_list(&set, split.split());
        let env = CrowdEnv::new(cfg, list, None)?;
        Ok((env, self.planner()))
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

pub fn run(args: Args, data: Option<&Path>) -> anyhow::Result<()> {
    let (mut env, mut planner) = args.planner.build(data, args.split)?;
    let bar = progress(env.scenarios().len() as u64, "episodes");
    let records = crowdnav_env::evaluate(&mut env, planner.as_mut(), |_| bar.inc(1));
    bar.finish_and_clear();
    let opts = MetricOptions { nav_time_full_steps: args.nav_time_full_steps, per_episode_intrusion: args.per_episode_intrusion };
    let name = match args.planner.planner {
        PlannerArg::HumanDriver => "human-driver",
        PlannerArg::GoalSeek => "goal-seek",
    };
    let summary = Summary::new(name, args.split.name(), &records, env.config().time_step, opts);
    if let Some(path) = &args.episodes_csv {
        write_episodes_csv(path, &records, env.config().time_step, opts)?;
    }
    match args.format {
        Format::Json => println!("{}", serde_json::to_string_pretty(&summary)?),
        Format::Table => print_summary(&summary),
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
    print_table(
        &["planner", "success", "collision", "timeout", "nav time s", "path m", "intrusion %", "min dist m", "speed m/s", "step ms"],
        &rows,
    );
    println!("{} episodes on the {} split", s.episodes, s.split);
    if !s.collision_cases.is_empty() {
        println!("collisions: {:?}", s.collision_cases);
    }
    if !s.timeout_cases.is_empty() {
        println!("timeouts: {:?}", s.timeout_cases);
    }
}

fn write_episodes_csv(path: &Path, records: &[EpisodeRecord], dt: f64, opts: MetricOptions) -> anyhow::Result<()> {
    let mut out = String::from(
        "scenario,outcome,steps,nav_time_s,path_length_m,intrusion_steps,intrusion_ratio_pct,min_intrusion_dist_m,speed_at_min_intrusion_mps,episode_reward\n",
    );
    for r in records {
        let min = r.min_intrusion();
        let opt = |v: Option<f64>| v.map(|x| format!("{x:.6}")).unwrap_or_default();
        out += &format!(
            "{},{},{},{:.6},{:.6},{},{:.6},{},{},{:.6}\n",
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
        );
    }
    let mut f = std::fs::File::create(path).with_context(|| format!("cannot write {}", path.display()))?;
    f.write_all(out.as_bytes())?;
    Ok(())
}

