//! `crowdnav`: the one command-line tool of the project. Each subcommand lives in its own module;
//! this file only parses arguments and dispatches.

mod bench;
mod chart;
mod config;
mod data;
mod eval;
mod experiment;
mod font;
mod output;
mod palette;
mod plot;
mod predictor;
mod pretrained;
mod remote;
mod render;
mod router;
mod scenarios;
mod stats;
mod train;
mod validate;

use std::path::PathBuf;

use clap::{Parser, Subcommand};

/// Uncertainty-aware DRL crowd navigation on the HBS shared-space dataset.
///
/// Reproduces Golchoubian et al., "Uncertainty-Aware DRL for Autonomous Vehicle Crowd Navigation in
/// Shared Space" (IEEE T-IV 2024): a simulator replaying the real HBS pedestrians around a unicycle
/// AV, the paper's reward and metrics, and its baselines.
///
/// The dataset is found through --data, then CROWDNAV_DATA_DIR, then the user cache
/// (~/.cache/crowdnav, filled by `crowdnav data fetch`). Logs go to stderr; set CROWDNAV_LOG
/// (e.g. `debug`, `crowdnav_env=trace`) to see more.
#[derive(Parser, Debug)]
#[command(name = "crowdnav", version, propagate_version = true, max_term_width = 100)]
struct Cli {
    /// Directory holding hbs.csv (default: $CROWDNAV_DATA_DIR, then the user cache).
    #[arg(long, global = true, value_name = "DIR")]
    data: Option<PathBuf>,

    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// List the scenarios (one per car of the recording) with their split, length and time limit.
    Scenarios(scenarios::Args),
    /// Evaluate a planner on a split and print the paper's Table III metrics.
    Eval(eval::Args),
    /// Draw a scenario as in the paper's figures: a PNG snapshot or a GIF of the whole episode.
    Render(render::Args),
    /// Measure throughput (prints JSON with --format json).
    #[command(subcommand)]
    Bench(bench::Command),
    /// Get or locate the HBS dataset.
    #[command(subcommand)]
    Data(data::Command),
    /// Train, evaluate and draw the PCG / UAW-PCG pedestrian predictor.
    #[command(subcommand)]
    Predictor(PredictorCommand),
    /// Train a policy: the learner in this process plus [run].actors actor processes over zenoh
    /// on loopback (deploy/local.toml is the 2-core default). Ctrl-C stops with a checkpoint.
    Train(train::TrainArgs),
    /// Run only the learner (for multi-machine deployments).
    Learner(train::LearnerArgs),
    /// Run one actor process that connects to a learner or zenoh router.
    Actor(train::ActorArgs),
    /// Run the rollout store on its own: admit the actors' chunks (the learner's checks) and
    /// forward them to a learner with `[learner] rollouts_from = "replay"`, which then reads one
    /// stream instead of one per actor. Runs until Ctrl-C / SIGTERM.
    Replay(train::ReplayArgs),
    /// Run a zenoh router that the learner and actors of a multi-machine run connect to.
    Router(router::Args),
    /// Learning curves of a run directory as a PNG.
    Plot(plot::Args),
    /// List the trained policies that ship with crowdnav: the model, the seed chosen on
    /// validation, and the rows it scored.
    ///
    /// Example: crowdnav eval --planner policy --pretrained drl-uaw-pcg --split test
    Policies(pretrained::Args),
    /// Evaluate each checkpoint of a run on the validation split (deterministic policy) and
    /// append the rates to RUN_DIR/validation.jsonl, which `crowdnav plot` draws.
    ///
    /// Example: crowdnav validate runs/local --follow   (alongside a running `crowdnav train`)
    Validate(validate::Args),
    /// Reproduce a table: train every run of an experiment file over its seeds, select one
    /// checkpoint per seed on the validation split, test it once, and report.
    ///
    /// `run` is resumable: a seed with a result is skipped, a stopped one resumes from its
    /// checkpoints. `report` writes results/<experiment>/{table.md, table.json, curves.png}.
    #[command(subcommand)]
    Experiment(experiment::Command),
    /// Serve a run's checkpoints over gRPC until Ctrl-C.
    ///
    /// Other machines then list and pull them (`crowdnav checkpoint list|pull --server URL`) or
    /// evaluate one directly (`crowdnav eval --planner policy --checkpoint grpc://HOST:PORT`). A
    /// learner with `[learner] grpc_listen` serves its own checkpoints already.
    ///
    /// Example: crowdnav checkpoints --dir runs/local --listen 0.0.0.0:7449 --token-file token
    Checkpoints(remote::ServeArgs),
    /// List or download the checkpoints of a gRPC server (a learner or `crowdnav checkpoints`).
    ///
    /// Examples: crowdnav checkpoint list --server http://10.0.0.5:7448;
    /// crowdnav checkpoint pull --server http://10.0.0.5:7448 --version 120 --out ckpts
    #[command(subcommand)]
    Checkpoint(remote::CheckpointCommand),
    /// Show what a running learner is doing (needs `[learner] grpc_listen`).
    ///
    /// Its policy version, env steps per second, the replay queue, and each actor's version lag,
    /// accepted and rejected chunks (by reason).
    ///
    /// Example: crowdnav status --server http://127.0.0.1:7448
    Status(remote::StatusArgs),
}

#[derive(Subcommand, Debug)]
enum PredictorCommand {
    #[command(flatten)]
    Model(predictor::PredictorCommand),
    /// Draw two predictors on one test window (the paper's PCG vs UAW-PCG figure): observed and
    /// true paths, predicted means and 1σ ellipses, on axes in metres.
    ///
    /// Example: crowdnav predictor render --window 412 --out pcg_vs_uaw.png
    Render(predictor::figure::Args),
}

/// Commands that only compute and print. They die quietly on a closed pipe (`crowdnav scenarios |
/// head`) like other Unix tools; every other command talks to peers, and there a peer that closes
/// its socket while we write must cost that link, not the process, so SIGPIPE stays ignored
/// (Rust's default) and the write fails with EPIPE instead.
fn prints_only(command: &Command) -> bool {
    matches!(
        command,
        Command::Scenarios(_) | Command::Eval(_) | Command::Render(_) | Command::Plot(_) | Command::Policies(_) | Command::Validate(_) | Command::Predictor(_)
    )
}

/// Keeps freed heap memory for reuse instead of handing it back to the kernel. The tensor library
/// allocates and frees buffers of the same few sizes thousands of times per PPO update; with glibc's
/// defaults (blocks over 128 KiB mmapped, free memory over 128 KiB trimmed) each one comes back as
/// fresh zero pages and page faults. A value set through glibc's own `MALLOC_*_` variables wins.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn keep_freed_memory() {
    let tunables = [
        ("MALLOC_MMAP_THRESHOLD_", libc::M_MMAP_THRESHOLD, 64 << 20),
        ("MALLOC_TRIM_THRESHOLD_", libc::M_TRIM_THRESHOLD, 256 << 20),
        ("MALLOC_TOP_PAD_", libc::M_TOP_PAD, 16 << 20),
    ];
    for (variable, parameter, bytes) in tunables {
        if std::env::var_os(variable).is_none() {
            // SAFETY: mallopt only sets allocator tunables, and no other thread runs yet.
            unsafe {
                libc::mallopt(parameter, bytes);
            }
        }
    }
}

/// The log filter when CROWDNAV_LOG is unset. zenoh's peer routing warns "Gossip is disabled"
/// in every session that turns gossip off, which ours do on purpose (peers connect to the
/// endpoints they are given): that module's one warning says nothing to a user.
const DEFAULT_LOG: &str = "info,zenoh::net::routing::hat::peer=error";

fn main() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    keep_freed_memory();
    let cli = Cli::parse();
    #[cfg(unix)]
    if prints_only(&cli.command) {
        // SAFETY: called before any thread starts; restores the default disposition of one signal.
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
    }
    let filter = tracing_subscriber::EnvFilter::try_from_env("CROWDNAV_LOG").unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(DEFAULT_LOG));
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_target(false).init();
    let data = cli.data.as_deref();
    let result = match cli.command {
        Command::Scenarios(a) => scenarios::run(a, data),
        Command::Eval(a) => eval::run(a, data),
        Command::Render(a) => render::run(a, data),
        Command::Bench(c) => bench::run(c, data),
        Command::Data(c) => data::run(c, data),
        Command::Train(a) => train::train(a, data),
        Command::Learner(a) => train::learner(a),
        Command::Actor(a) => train::actor(a, data),
        Command::Replay(a) => train::replay(a),
        Command::Router(a) => router::run(a),
        Command::Plot(a) => plot::run(a),
        Command::Policies(a) => pretrained::run(a),
        Command::Validate(a) => validate::run(a, data),
        Command::Experiment(c) => experiment::run(c, data),
        Command::Checkpoints(a) => remote::serve(a),
        Command::Checkpoint(c) => remote::checkpoint(c),
        Command::Status(a) => remote::status(a),
        Command::Predictor(PredictorCommand::Model(c)) => predictor::run(c.with_data_dir(data)),
        Command::Predictor(PredictorCommand::Render(a)) => predictor::figure::run(a, data),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
