//! `crowdnav bench`: throughput measurements printed as tables or JSON.

mod ingest;
mod policy;
mod ppo;

use std::path::Path;
use std::time::Instant;

use crowdnav_env::{CrowdEnv, EnvConfig, GoalSeek, Planner, Split, VecEnv, scenario_list};
use serde::Serialize;

use crate::config::{Config, load_scenarios};
use crate::output::{Format, print_table};

#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// Env steps per second without a predictor: one env on one thread, then a VecEnv on N threads.
    /// A goal-seek driver (0.8 v_max) supplies the actions; episodes auto-reset over the train split.
    Env(EnvArgs),
    /// MPC solve time per step over a split (median and p99 in ms), with the given predictions.
    Mpc(MpcArgs),
    /// Env steps per second of the whole local system (actors + predictor + learning) over a short
    /// `crowdnav train` run, against the arithmetic floor at this machine's matmul rate measured
    /// at the update's widest shape (as `bench ppo` measures it).
    Train(TrainBenchArgs),
    /// PCG / UAW-PCG inference time per env step: faithful (one env, every pedestrian every
    /// step), worst case (60 pedestrians) and amortised over a batched training rollout.
    Predictor(crate::predictor::BenchArgs),
    /// The learner's ingest over real zenoh sessions on loopback: synthetic actors publish signed
    /// `uaw_pcg_pred`-sized rollout chunks flat out, the learner decodes, verifies, admits and
    /// batches them; then the `paper` network's weights are broadcast to N actor sessions.
    Ingest(IngestArgs),
    /// The PPO update alone on a training-shaped batch (2 × 16 env sequences × 30 steps), for
    /// each network: seconds per update, GFLOP per update, achieved GFLOP/s, and the machine's
    /// matmul rate at the update's widest shape, so the distance to the floor is one ratio.
    Ppo(PpoArgs),
    /// Table IV's decision time (the policy's action plus the env step with its predictor, as
    /// `eval` times it) of an untrained network of the given widths driving a split, with and
    /// without `--fused-linear-pairs`: the `paper` widths timed without a trained `paper` policy.
    Policy(PolicyArgs),
}

#[derive(clap::Args, Debug)]
pub struct PolicyArgs {
    /// TOML config: its [env] and [run] (predictor, its dropout, input frame, seed of the
    /// untrained weights), e.g. deploy/configs/quick_uaw_pcg_pred_ego_fast.toml.
    #[arg(long, value_name = "FILE")]
    config: std::path::PathBuf,
    /// The networks to time (repeat the flag): paper, fast [default: both].
    #[arg(long, value_parser = crowdnav_policy::Network::parse)]
    network: Vec<crowdnav_policy::Network>,
    #[command(flatten)]
    drive: DriveArgs,
}

#[derive(clap::Args, Debug)]
pub struct PpoArgs {
    /// The networks to time (repeat the flag): paper, fast [default: both].
    #[arg(long, value_parser = crowdnav_policy::Network::parse)]
    network: Vec<crowdnav_policy::Network>,
    /// Features per pedestrian row: 2 (No pred), 14 (PCG, GT) or 42 (UAW-PCG).
    #[arg(long, default_value_t = 42)]
    width: usize,
    /// Visible pedestrians per step are drawn from 1..=SLOTS (HBS averages about 4).
    #[arg(long, default_value_t = 8)]
    slots: usize,
    /// Timed updates (after one warm-up).
    #[arg(long, default_value_t = 5)]
    updates: usize,
    /// TOML config whose [ppo] section is used (epochs, minibatches, ...) [default: the defaults].
    #[arg(long, value_name = "FILE")]
    config: Option<std::path::PathBuf>,
    /// Threads of burn's kernels (the update's rayon pool), as `[learner] threads`; 0: one per
    /// core. Compare 1 with 0 to see what the second core gives.
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Groups of sequences per minibatch whose gradients run in parallel, as `[ppo] shards`
    /// (1: one pass, the authors') [default: the config's].
    #[arg(long)]
    shards: Option<usize>,
    /// Multiply each pair of adjacent linears as one matrix, as `[ppo] fused_linear_pairs = true`.
    #[arg(long)]
    fused_linear_pairs: bool,
    #[arg(long, value_enum, default_value_t)]
    format: Format,
}

/// Which episodes a planner benchmark drives, and how it prints.
#[derive(clap::Args, Debug)]
pub struct DriveArgs {
    /// Which scenarios to drive.
    #[arg(long, value_enum, default_value_t = crate::scenarios::SplitArg::Test)]
    split: crate::scenarios::SplitArg,
    /// Stop after this many episodes.
    #[arg(long)]
    episodes: Option<usize>,
    #[arg(long, value_enum, default_value_t)]
    format: Format,
}

/// The first `episodes` (all by default) of `env`'s scenarios driven by `planner`, with a
/// progress bar.
fn drive(env: &mut CrowdEnv, planner: &mut dyn Planner, episodes: Option<usize>, what: &'static str) -> Vec<crowdnav_env::EpisodeRecord> {
    let n = env.scenarios().len().min(episodes.unwrap_or(usize::MAX));
    let bar = crate::output::progress(n as u64, what);
    let records = (0..n)
        .map(|i| {
            let r = crowdnav_env::run_episode(env, planner, i, |_| {});
            bar.inc(1);
            r
        })
        .collect();
    bar.finish_and_clear();
    records
}

#[derive(clap::Args, Debug)]
pub struct IngestArgs {
    /// Synthetic actor sessions publishing rollouts.
    #[arg(long, default_value_t = 4)]
    actors: usize,
    /// Envs per rollout chunk.
    #[arg(long, default_value_t = 16)]
    envs: usize,
    /// Steps per rollout chunk.
    #[arg(long, default_value_t = 30)]
    steps: usize,
    /// Pedestrian slots per observation (the chunk carries the max visible; HBS scenes: 1–60).
    #[arg(long, default_value_t = 20)]
    slots: usize,
    /// Features per pedestrian slot (42: UAW-PCG prediction; 14: PCG/GT; 2: no prediction).
    #[arg(long, default_value_t = 42)]
    width: usize,
    /// Seconds of ingest to time.
    #[arg(long, default_value_t = 5.0)]
    seconds: f64,
    /// Actor sessions receiving each weights broadcast.
    #[arg(long, default_value_t = 8)]
    receivers: usize,
    /// Weight broadcasts to time.
    #[arg(long, default_value_t = 5)]
    rounds: usize,
    /// The chunk MAC and weights digest, as `[run] integrity`: sha256 (HMAC-SHA256 / SHA-256, the
    /// default) or blake3 (keyed BLAKE3 / BLAKE3).
    #[arg(long, default_value = "sha256")]
    integrity: crowdnav_proto::Integrity,
    /// Send the weights over loopback TCP even where zenoh shared memory could carry them (as
    /// `[zenoh] shared_memory = false`), to compare the two.
    #[arg(long)]
    no_shared_memory: bool,
    #[arg(long, value_enum, default_value_t)]
    format: Format,
}

#[derive(clap::Args, Debug)]
pub struct MpcArgs {
    #[command(flatten)]
    planner: crate::eval::PlannerArgs,
    #[command(flatten)]
    drive: DriveArgs,
}

#[derive(clap::Args, Debug)]
pub struct EnvArgs {
    /// Worker threads of the VecEnv (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Environments in the VecEnv.
    #[arg(long, default_value_t = 64)]
    envs: usize,
    /// Env steps to time in each measurement.
    #[arg(long, default_value_t = 400_000)]
    steps: usize,
    /// TOML config (its [env] section; e.g. prediction = "truth" for the 14-wide observation).
    #[arg(long, value_name = "FILE")]
    config: Option<std::path::PathBuf>,
    #[arg(long, value_enum, default_value_t)]
    format: Format,
}

#[derive(Serialize)]
struct Measurement {
    steps: usize,
    seconds: f64,
    steps_per_s: f64,
    threads: usize,
    envs: usize,
}

#[derive(Serialize)]
struct EnvReport {
    benchmark: &'static str,
    prediction: &'static str,
    observation_width: usize,
    /// The VecEnv figure (all threads).
    steps_per_s: f64,
    threads: usize,
    single_env: Measurement,
    vec_env: Measurement,
    /// vec_env / single_env steps per second.
    speedup: f64,
}

pub fn run(cmd: Command, data: Option<&Path>) -> anyhow::Result<()> {
    match cmd {
        Command::Env(args) => bench_env(args, data),
        Command::Mpc(args) => bench_mpc(args, data),
        Command::Train(args) => bench_train(args, data),
        Command::Predictor(args) => crate::predictor::run_bench(args.with_data_dir(data)),
        Command::Ingest(args) => bench_ingest(args),
        Command::Ppo(args) => bench_ppo(args),
        Command::Policy(args) => bench_policy(args, data),
    }
}

fn bench_policy(a: PolicyArgs, data: Option<&Path>) -> anyhow::Result<()> {
    let networks = if a.network.is_empty() { vec![crowdnav_policy::Network::Fast, crowdnav_policy::Network::Paper] } else { a.network };
    let reports = networks
        .into_iter()
        .map(|network| policy::measure(&policy::PolicyBench { config: &a.config, network, split: a.drive.split, episodes: a.drive.episodes, data }))
        .collect::<anyhow::Result<Vec<_>>>()?;
    match a.drive.format {
        Format::Json => println!("{}", serde_json::to_string_pretty(&reports)?),
        Format::Table => {
            let rows: Vec<Vec<String>> = reports
                .iter()
                .flat_map(|r| {
                    r.timings.iter().map(|t| {
                        vec![
                            r.network.clone(),
                            r.predictor.clone(),
                            if t.fused_linear_pairs { "folded" } else { "apart" }.into(),
                            t.decisions.to_string(),
                            format!("{:.3}", t.mean_ms),
                            format!("{:.3}", t.median_ms),
                            format!("{:.3}", t.p99_ms),
                            r.same_outcomes.to_string(),
                        ]
                    })
                })
                .collect();
            print_table(&["network", "predictor", "linear pairs", "decisions", "mean ms", "median ms", "p99 ms", "same outcomes"], &rows);
        }
    }
    Ok(())
}

fn bench_ppo(a: PpoArgs) -> anyhow::Result<()> {
    anyhow::ensure!(crowdnav_env::ObsLayout::of_width(a.width).is_some(), "--width {}: allowed values are 2, 14, 42", a.width);
    anyhow::ensure!(a.slots >= 1 && a.updates >= 1, "--slots and --updates must be at least 1");
    let mut ppo = Config::load(a.config.as_deref())?.ppo;
    if let Some(n) = a.shards {
        anyhow::ensure!(n >= 1, "--shards {n}: must be at least 1");
        ppo.shards = n;
    }
    ppo.fused_linear_pairs |= a.fused_linear_pairs;
    let networks = if a.network.is_empty() { vec![crowdnav_policy::Network::Fast, crowdnav_policy::Network::Paper] } else { a.network };
    let pool = rayon::ThreadPoolBuilder::new().num_threads(a.threads).build()?;
    let mut reports = Vec::new();
    for n in networks {
        let bench =
            ppo::PpoBench { name: n.name().into(), network: n.config(a.width), ppo: ppo.clone(), chunks: 2, envs: 16, slots: a.slots, updates: a.updates };
        reports.push(pool.install(|| ppo::measure(&bench))?);
    }
    match a.format {
        Format::Json => println!("{}", serde_json::to_string_pretty(&reports)?),
        Format::Table => {
            let rows: Vec<Vec<String>> = reports
                .iter()
                .map(|r| {
                    vec![
                        r.network.clone(),
                        r.samples_per_update.to_string(),
                        format!("{:.3}", r.update_s_median),
                        format!("{:.1}", r.gflop_per_update),
                        format!("{:.1}", r.achieved_gflops),
                        format!("{:?}", r.matmul_shape),
                        format!("{:.1}", r.matmul_gflops),
                        format!("{:.0} %", 100.0 * r.fraction_of_matmul_rate),
                        format!("{:.6e}", r.first_update.value_loss),
                    ]
                })
                .collect();
            print_table(&["network", "samples", "update s", "GFLOP", "GFLOP/s", "matmul shape", "matmul GFLOP/s", "of matmul", "1st value loss"], &rows);
            let features = if reports[0].burn_features.is_empty() { "none".to_string() } else { reports[0].burn_features.join(", ") };
            println!(
                "burn features: {features}; kernel threads: {}; shards: {}; fused linear pairs: {}",
                reports[0].kernel_threads, reports[0].shards, reports[0].fused_linear_pairs
            );
        }
    }
    Ok(())
}

fn bench_ingest(a: IngestArgs) -> anyhow::Result<()> {
    let r = ingest::measure(&ingest::IngestBench {
        actors: a.actors,
        envs: a.envs,
        steps: a.steps,
        slots: a.slots,
        width: a.width,
        seconds: a.seconds,
        weight_receivers: a.receivers,
        weight_rounds: a.rounds,
        integrity: a.integrity,
        shared_memory: !a.no_shared_memory,
    })?;
    match a.format {
        Format::Json => println!("{}", serde_json::to_string_pretty(&r)?),
        Format::Table => {
            print_table(
                &["measure", "value"],
                &[
                    vec!["ingest env steps/s".into(), format!("{:.0}", r.env_steps_per_s)],
                    vec!["ingest MB/s".into(), format!("{:.0}", r.megabytes_per_s)],
                    vec!["chunk".into(), format!("{} env steps, {} bytes", r.chunk_env_steps, r.chunk_bytes)],
                    vec!["chunks accepted / rejected".into(), format!("{} / {}", r.chunks_accepted, r.rejected)],
                    vec![
                        format!("weights broadcast to {} ({} MB)", r.weights.receivers, r.weights.bytes / 1_000_000),
                        format!("median {:.1} ms, max {:.1} ms", r.weights.median_ms, r.weights.max_ms),
                    ],
                    vec!["weights pieces in shared memory".into(), format!("{} of {} per version", r.weights.shared_pieces, r.weights.pieces)],
                    vec![
                        format!("{} of the blob / hashing floor", r.integrity.name()),
                        format!("{:.1} ms / {:.1} ms", r.weights.digest_ms, r.weights.hash_floor_ms),
                    ],
                ],
            );
        }
    }
    Ok(())
}

fn bench_mpc(args: MpcArgs, data: Option<&Path>) -> anyhow::Result<()> {
    anyhow::ensure!(args.planner.planner.mpc().is_some(), "bench mpc needs an MPC planner (--planner mpc-ed-hard|mpc-ed-soft|mpc-md-hard|mpc-ed-cost)");
    let crate::eval::Built { mut env, mut planner, mpc } = args.planner.build(data, args.drive.split)?;
    let handle = mpc.expect("MPC planners have a handle");
    handle.clear();
    let records = drive(&mut env, planner.as_mut(), args.drive.episodes, "episodes");
    let predictor = env.predictor().map_or("none".to_string(), |p| p.name().to_string());
    let report = crowdnav_mpc::report(args.planner.planner.name(), &predictor, &handle.episodes(), &records);
    match args.drive.format {
        Format::Json => println!("{}", serde_json::to_string_pretty(&report)?),
        Format::Table => {
            print_table(
                &["planner", "predictor", "steps", "median ms", "p99 ms", "max ms", "infeasible"],
                &[vec![
                    report.planner.clone(),
                    report.predictor.clone(),
                    report.count.to_string(),
                    format!("{:.3}", report.median_ms),
                    format!("{:.3}", report.p99_ms),
                    format!("{:.3}", report.max_ms),
                    report.infeasible_steps.to_string(),
                ]],
            );
        }
    }
    Ok(())
}

fn bench_env(args: EnvArgs, data: Option<&Path>) -> anyhow::Result<()> {
    let cfg: EnvConfig = Config::load(args.config.as_deref())?.env;
    anyhow::ensure!(
        cfg.prediction != crowdnav_env::PredictionMode::Inferred,
        "bench env measures the simulator alone; use a config without an inferred predictor"
    );
    let set = load_scenarios(data, &cfg)?;
    let list = scenario_list(&set, Some(Split::Train));
    let threads = args.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let mut driver = GoalSeek { speed_fraction: 0.8 };

    let mut env = CrowdEnv::new(cfg.clone(), list.clone(), None)?;
    let mut next = 0usize;
    env.reset(next);
    let t0 = Instant::now();
    for _ in 0..args.steps {
        let a = driver.act(&env);
        if env.step(a).done {
            next = (next + 1) % list.len();
            env.reset(next);
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    let single = Measurement { steps: args.steps, seconds: secs, steps_per_s: args.steps as f64 / secs, threads: 1, envs: 1 };

    let mut venv = VecEnv::new(&cfg, list, None, args.envs, threads, 1)?;
    let rounds = args.steps.div_ceil(args.envs);
    let mut actions = vec![[0.0f32; 2]; args.envs];
    let t0 = Instant::now();
    for _ in 0..rounds {
        for (a, e) in actions.iter_mut().zip(venv.envs()) {
            *a = driver.act(e);
        }
        venv.step(&actions);
    }
    let secs = t0.elapsed().as_secs_f64();
    let n = rounds * args.envs;
    let vec = Measurement { steps: n, seconds: secs, steps_per_s: n as f64 / secs, threads, envs: args.envs };
    let report = EnvReport {
        benchmark: "env",
        prediction: cfg.prediction.name(),
        observation_width: cfg.features_per_pedestrian(),
        steps_per_s: vec.steps_per_s,
        threads,
        speedup: vec.steps_per_s / single.steps_per_s,
        single_env: single,
        vec_env: vec,
    };
    match args.format {
        Format::Json => println!("{}", serde_json::to_string_pretty(&report)?),
        Format::Table => {
            let row = |name: &str, m: &Measurement| {
                vec![name.to_string(), m.threads.to_string(), m.envs.to_string(), m.steps.to_string(), format!("{:.0}", m.steps_per_s)]
            };
            print_table(&["measurement", "threads", "envs", "steps", "steps/s"], &[row("single env", &report.single_env), row("vec env", &report.vec_env)]);
            println!("speed-up {:.2}x on {} threads, observation width {}", report.speedup, threads, report.observation_width);
        }
    }
    Ok(())
}

#[derive(clap::Args, Debug)]
pub struct TrainBenchArgs {
    /// The run configuration to measure (e.g. deploy/configs/no_pred.toml).
    #[arg(long, value_name = "FILE", default_value = "deploy/local.toml")]
    config: std::path::PathBuf,
    /// PPO updates to time (the first one, with process start-up, is not counted).
    #[arg(long, default_value_t = 6)]
    updates: u64,
    /// Override the config's network: paper or fast.
    #[arg(long, value_parser = crowdnav_policy::Network::parse)]
    network: Option<crowdnav_policy::Network>,
    #[arg(long, value_enum, default_value_t)]
    format: Format,
}

#[derive(Serialize)]
struct TrainReport {
    benchmark: &'static str,
    config: String,
    network: &'static str,
    prediction: &'static str,
    actors: usize,
    envs_per_update: usize,
    updates_timed: usize,
    /// Whole system, after the first update.
    env_steps_per_s: f64,
    update_s_mean: f64,
    /// The update's widest matmul, `[rows, w] × [w, w]` as `[rows, w, w]`.
    matmul_shape: [usize; 3],
    /// This machine's f32 matmul rate (burn flex) at `matmul_shape`, GFLOP/s.
    matmul_gflops: f64,
    /// FLOPs per env step: acting (policy forward), prediction (11 LSTM steps per present
    /// pedestrian, if any), PPO (epochs × ≈3 forward passes per sample).
    flops_acting: f64,
    flops_prediction: f64,
    flops_ppo: f64,
    /// env steps/s if every FLOP, unfused, ran at `matmul_gflops`: a rough bound, since the
    /// actors' FLOPs run beside the update and fused linear pairs skip some of `flops_ppo`.
    floor_env_steps_per_s: f64,
    /// measured / floor.
    fraction_of_floor: f64,
}

fn bench_train(args: TrainBenchArgs, data: Option<&Path>) -> anyhow::Result<()> {
    let mut cfg = Config::load(Some(&args.config))?;
    if let Some(n) = args.network {
        cfg.run.network = n;
    }
    let dir = std::env::temp_dir().join(format!("crowdnav-bench-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    cfg.run.name = format!("bench-{}", std::process::id());
    cfg.zenoh.listen = vec!["tcp/127.0.0.1:0".into()];
    cfg.learner.checkpoint_every = 0;
    let batch = cfg.run.actors * cfg.actor.envs;
    let cfg_path = dir.join("bench.toml");
    std::fs::write(&cfg_path, toml::to_string(&cfg)?)?;
    let steps = (args.updates + 1) * (batch * cfg.ppo.steps) as u64;
    let exe = std::env::current_exe()?;
    let mut cmd = std::process::Command::new(exe);
    if let Some(d) = data {
        cmd.arg("--data").arg(d);
    }
    let out = cmd.args(["train", "--quiet", "--config"]).arg(&cfg_path).arg("--run-dir").arg(dir.join("run")).args(["--steps", &steps.to_string()]).output()?;
    anyhow::ensure!(out.status.success(), "the benchmark run failed: {}", String::from_utf8_lossy(&out.stderr));
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(dir.join("run/metrics.jsonl"))?.lines().map(serde_json::from_str).collect::<Result<_, _>>()?;
    let _ = std::fs::remove_dir_all(&dir);
    anyhow::ensure!(lines.len() >= 2, "the run made {} updates; need at least 2", lines.len());
    let f = |l: &serde_json::Value, k: &str| l[k].as_f64().unwrap_or(f64::NAN);
    let (first, last) = (&lines[0], &lines[lines.len() - 1]);
    let env_steps_per_s = (f(last, "env_steps") - f(first, "env_steps")) / (f(last, "wall_s") - f(first, "wall_s"));
    let timed = &lines[1..];
    let update_s_mean = timed.iter().map(|l| f(l, "update_s")).sum::<f64>() / timed.len() as f64;

    let mut env = cfg.env.clone();
    crate::train::resolve_predictor(&mut env, &cfg.run)?;
    let policy = cfg.run.policy_config(env.features_per_pedestrian());
    // HBS averages (design doc): 7.6 present, 4.1 visible pedestrians per step.
    let flops_acting = policy.flops_per_step(&[4]) as f64;
    let flops_prediction = if env.prediction == crowdnav_env::PredictionMode::Inferred { 11.0 * 0.33e6 * 7.6 } else { 0.0 };
    let flops_ppo = cfg.ppo.epochs as f64 * 3.0 * flops_acting;
    let shape = ppo::update_matmul_shape(batch * cfg.ppo.steps, cfg.ppo.minibatches, &policy);
    // Timed from a thread of a pool like the learner's, as `bench ppo` does: from outside a
    // pool each small matmul pays rayon's hand-over to the global pool's threads (≈ 3× slower).
    let pool = rayon::ThreadPoolBuilder::new().num_threads(cfg.learner.threads).build()?;
    let gflops = pool.install(|| ppo::matmul_gflops(shape[0], shape[1]));
    let floor = gflops * 1e9 / (flops_acting + flops_prediction + flops_ppo);
    let report = TrainReport {
        benchmark: "train",
        config: args.config.display().to_string(),
        network: cfg.run.network.name(),
        prediction: env.prediction.name(),
        actors: cfg.run.actors,
        envs_per_update: batch,
        updates_timed: timed.len(),
        env_steps_per_s,
        update_s_mean,
        matmul_shape: shape,
        matmul_gflops: gflops,
        flops_acting,
        flops_prediction,
        flops_ppo,
        floor_env_steps_per_s: floor,
        fraction_of_floor: env_steps_per_s / floor,
    };
    match args.format {
        Format::Json => println!("{}", serde_json::to_string_pretty(&report)?),
        Format::Table => {
            print_table(
                &["network", "prediction", "env steps/s", "update s", "floor steps/s", "of floor"],
                &[vec![
                    report.network.to_string(),
                    report.prediction.to_string(),
                    format!("{:.0}", report.env_steps_per_s),
                    format!("{:.3}", report.update_s_mean),
                    format!("{:.0}", report.floor_env_steps_per_s),
                    format!("{:.1} %", 100.0 * report.fraction_of_floor),
                ]],
            );
        }
    }
    Ok(())
}
