//! `crowdnav train`, `crowdnav learner`, `crowdnav actor`: the actor-learner system as processes.
//!
//! `train` runs the learner in this process and starts `[run].actors` actor processes of this
//! same binary (`crowdnav actor …`), all talking over zenoh on loopback; `learner` and `actor`
//! run one side each, for multi-machine deployments (`deploy/cluster/`).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use crowdnav_actor::{LinkConfig, Transport};
use crowdnav_env::{EnvConfig, PredictionMode, TrajectoryPredictor};
use crowdnav_policy::{InputFrame, Network, PolicyConfig, PolicySpec, PredictorRef};
use crowdnav_predictor::{PredictorSpec, Pretrained};
use serde::{Deserialize, Serialize};

use crate::config::{Config, Setting, load_scenarios};

/// The `[run]` section: what one training run is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunSettings {
    /// Run name: the zenoh key prefix `crowdnav/<name>/` and the default run directory.
    pub name: String,
    pub seed: u64,
    /// Env steps to train for (the paper: 4e7).
    pub total_env_steps: u64,
    pub network: Network,
    /// Actor processes `crowdnav train` starts.
    pub actors: usize,
    /// Predictor for `env.prediction = "inferred"`: uaw-pcg, pcg-itsc2023, crowdnav-uaw-pcg,
    /// crowdnav-pcg, or a weights path.
    pub predictor: Option<String>,
    /// Dropout of the predictor at inference: on (the authors'), seeded, off.
    pub predictor_dropout: crowdnav_predictor::DropoutMode,
    /// A file holding the run's shared key: actors sign rollout chunks and the learner rejects
    /// unsigned ones. `CROWDNAV_HMAC_KEY` overrides it.
    pub hmac_key_file: Option<PathBuf>,
    /// What signs rollout chunks and checks weights: `sha256` (HMAC-SHA256 and SHA-256, the
    /// default) or `blake3` (ours: keyed BLAKE3 and BLAKE3, ≈ 10× faster on CPUs without SHA
    /// extensions). Learner and actors must agree: a mismatch shows as `unauthenticated`.
    pub integrity: crowdnav_proto::Integrity,
    /// The policy's input frame: `world` (the authors'), `goal-relative` or `ego` (ours).
    pub robot_input: InputFrame,
    /// What training episodes are drawn from: `recorded` (the authors': the 195 training
    /// scenarios) or `recorded-and-mirrored` (ours: each also reflected across its start–goal
    /// line, 390 scenes).
    pub training_scenarios: crowdnav_env::TrainingScenarios,
}

impl RunSettings {
    /// The policy network of this run for `spatial_width` features per pedestrian.
    pub fn policy_config(&self, spatial_width: usize) -> PolicyConfig {
        self.network.config(spatial_width).with_input_frame(self.robot_input)
    }

    /// The predictor of an `inferred` env (the paper's UAW-PCG unless `predictor` names one).
    pub fn predictor_spec(&self) -> anyhow::Result<PredictorSpec> {
        self.predictor.as_deref().map_or(Ok(PredictorSpec::Pretrained(Pretrained::UawPcg)), PredictorSpec::parse)
    }

    /// What this run's policy is, in `env` (resolved by [`resolve_predictor`]).
    pub fn policy_spec(&self, env: &EnvConfig) -> anyhow::Result<PolicySpec> {
        let predictor = match env.prediction {
            PredictionMode::Inferred => Some(PredictorRef { name: self.predictor_spec()?.name(), dropout: self.predictor_dropout }),
            PredictionMode::None | PredictionMode::Truth => None,
        };
        PolicySpec::new(self.policy_config(env.features_per_pedestrian()), env.clone(), predictor)
    }
}

impl Default for RunSettings {
    fn default() -> Self {
        RunSettings {
            name: "local".into(),
            seed: 425,
            total_env_steps: 40_000_000,
            network: Network::Fast,
            actors: 2,
            predictor: None,
            predictor_dropout: crowdnav_predictor::DropoutMode::On,
            hmac_key_file: None,
            integrity: crowdnav_proto::Integrity::Sha256,
            robot_input: InputFrame::World,
            training_scenarios: crowdnav_env::TrainingScenarios::Recorded,
        }
    }
}

/// The run's shared rollout key: `CROWDNAV_HMAC_KEY`, else `[run].hmac_key_file`, else none;
/// for `[run].integrity`'s MAC.
fn chunk_key(run: &RunSettings) -> anyhow::Result<Option<crowdnav_proto::ChunkKey>> {
    Ok(shared_secret(run)?.map(|s| crowdnav_proto::ChunkKey::new(run.integrity, &s)))
}

fn shared_secret(run: &RunSettings) -> anyhow::Result<Option<Vec<u8>>> {
    if let Some(k) = std::env::var_os("CROWDNAV_HMAC_KEY") {
        // Set but short (an empty `CROWDNAV_HMAC_KEY=` included) is a mistake, never "no key".
        let key = k.into_encoded_bytes();
        anyhow::ensure!(key.len() >= MIN_KEY_BYTES, "CROWDNAV_HMAC_KEY holds {} bytes; use at least {MIN_KEY_BYTES} (or unset it)", key.len());
        return Ok(Some(key));
    }
    let Some(path) = &run.hmac_key_file else { return Ok(None) };
    let key = std::fs::read(path).with_context(|| format!("config field `run.hmac_key_file`: cannot read {}", path.display()))?;
    let key = key.trim_ascii().to_vec();
    anyhow::ensure!(key.len() >= MIN_KEY_BYTES, "config field `run.hmac_key_file`: {} holds {} bytes; use at least {MIN_KEY_BYTES}", path.display(), key.len());
    Ok(Some(key))
}

/// The shortest shared key accepted, from either source.
const MIN_KEY_BYTES: usize = 16;

/// SIGINT / SIGTERM set this; the learner finishes its update, checkpoints and stops the actors.
static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

fn install_stop_handler() -> Arc<AtomicBool> {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
    let flag = Arc::new(AtomicBool::new(false));
    let f = flag.clone();
    std::thread::spawn(move || {
        while !STOP.load(Ordering::SeqCst) {
            std::thread::sleep(Duration::from_millis(100));
        }
        tracing::warn!("stop requested: finishing the current update, then a final checkpoint");
        f.store(true, Ordering::SeqCst);
    });
    flag
}

/// Fixes what an `inferred` env's predictor implies (observation layout, reward) from the
/// model's metadata, without loading it; None for the other modes.
pub fn resolve_predictor(env: &mut EnvConfig, run: &RunSettings) -> anyhow::Result<Option<PredictorSpec>> {
    if env.prediction != PredictionMode::Inferred {
        return Ok(None);
    }
    let spec = run.predictor_spec().context("config field `run.predictor`")?;
    spec.configure(env)?;
    Ok(Some(spec))
}

/// The run's predictor, loaded (None without inferred prediction): what actors step with.
pub fn load_predictor(env: &mut EnvConfig, run: &RunSettings, data: Option<&Path>) -> anyhow::Result<Option<Arc<dyn TrajectoryPredictor>>> {
    let Some(spec) = resolve_predictor(env, run)? else { return Ok(None) };
    let opts = crowdnav_predictor::PredictorOptions { dropout: run.predictor_dropout, seed: run.seed, ..Default::default() };
    Ok(Some(spec.load(data, &opts).with_context(|| format!("predictor {spec}"))? as Arc<dyn TrajectoryPredictor>))
}

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// TOML run configuration ([run], [env], [ppo], [actor], [learner], [zenoh]).
    #[arg(long, value_name = "FILE", default_value = "deploy/local.toml")]
    config: PathBuf,
    /// Total env steps (overrides [run].total_env_steps).
    #[arg(long)]
    steps: Option<u64>,
    /// Where checkpoints, metrics and logs go (default: runs/<run name>).
    #[arg(long, value_name = "DIR")]
    run_dir: Option<PathBuf>,
    /// Continue from the run directory's latest checkpoint (counters and optimizer state).
    #[arg(long)]
    resume: bool,
    /// Actor processes (overrides [run].actors).
    #[arg(long)]
    actors: Option<usize>,
    /// Hide the progress bar.
    #[arg(long)]
    quiet: bool,
    /// Sets one config field over the file, repeatable: `--set run.seed=2`, `--set
    /// env.random_start_heading=0.2`. The actors and every checkpoint get the result.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    settings: Vec<Setting>,
}

#[derive(clap::Args, Debug)]
pub struct LearnerArgs {
    #[arg(long, value_name = "FILE")]
    config: PathBuf,
    #[arg(long, value_name = "DIR")]
    run_dir: Option<PathBuf>,
    #[arg(long)]
    steps: Option<u64>,
    #[arg(long)]
    resume: bool,
    /// Env sequences per update (default: [run].actors × [actor].envs).
    #[arg(long)]
    batch_envs: Option<usize>,
    /// Endpoint to listen on (overrides [zenoh].listen), e.g. tcp/0.0.0.0:7447.
    #[arg(long)]
    listen: Option<String>,
}

#[derive(clap::Args, Debug)]
pub struct ActorArgs {
    #[arg(long, value_name = "FILE")]
    config: PathBuf,
    /// The learner's (or a zenoh router's) endpoint, e.g. tcp/127.0.0.1:7447.
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
    /// Reach the learner over gRPC instead of zenoh, at its `[learner] grpc_listen` address,
    /// e.g. http://10.0.0.5:7448 (sets [actor] transport = "grpc" and learner_url; the token
    /// comes from [actor] grpc_token_file or $CROWDNAV_GRPC_TOKEN).
    #[arg(long, value_name = "URL", conflicts_with = "connect")]
    learner_url: Option<String>,
    /// Unique name of this actor in the run.
    #[arg(long, default_value = "actor-0")]
    actor_id: String,
    /// Actor index: seeds its envs and action noise ([run].seed + 1000·(index + 1)).
    #[arg(long, default_value_t = 0)]
    index: u64,
}

fn load(path: &Path) -> anyhow::Result<(Config, String)> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read config {}", path.display()))?;
    let cfg = Config::load(Some(path))?;
    Ok((cfg, text))
}

/// Makes the child get SIGTERM when this process dies, however it dies (SIGKILL included), so
/// that no actor lives on as an orphan redialling a dead learner. Linux only (`PR_SET_PDEATHSIG`;
/// the main thread spawns the actors and lives as long as the process).
fn die_with_parent(cmd: &mut Command) {
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::process::CommandExt;
        // SAFETY: getpid has no preconditions.
        let parent = unsafe { libc::getpid() };
        // SAFETY: the closure runs in the forked child before exec and calls only prctl and
        // getppid, which are async-signal-safe.
        unsafe {
            cmd.pre_exec(move || {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                // The parent may have died before the prctl: then no signal would ever come.
                if libc::getppid() != parent {
                    return Err(std::io::Error::other("the parent exited while the actor was starting"));
                }
                Ok(())
            });
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = cmd;
}

/// Picks a free loopback port for a `tcp/127.0.0.1:0` listen endpoint.
fn resolve_listen(endpoints: &mut [String]) -> anyhow::Result<()> {
    for e in endpoints.iter_mut() {
        if let Some(host) = e.strip_prefix("tcp/").and_then(|r| r.strip_suffix(":0")) {
            let port = std::net::TcpListener::bind((host, 0)).with_context(|| format!("cannot bind {host}:0"))?.local_addr()?.port();
            *e = format!("tcp/{host}:{port}");
        }
    }
    Ok(())
}

/// How this invocation runs the configured learner.
struct Launch {
    run_dir: PathBuf,
    /// `--steps`, in place of `[run] total_env_steps`.
    steps: Option<u64>,
    resume: bool,
    batch_envs: usize,
    progress: bool,
    stop: Arc<AtomicBool>,
}

fn learner_run(cfg: &Config, toml_text: String, launch: Launch) -> anyhow::Result<crowdnav_learner::RunSummary> {
    let Launch { run_dir, steps, resume, batch_envs, progress, stop } = launch;
    let spec = cfg.run.policy_spec(&cfg.env)?;
    crowdnav_learner::train(crowdnav_learner::LearnerRun {
        run: cfg.run.name.clone(),
        run_dir,
        seed: cfg.run.seed,
        total_env_steps: steps.unwrap_or(cfg.run.total_env_steps),
        batch_envs,
        ppo: cfg.ppo.clone(),
        spec,
        network: cfg.run.network.name().into(),
        zenoh: cfg.zenoh.clone(),
        settings: cfg.learner.clone(),
        config_toml: toml_text,
        resume,
        stop,
        progress,
        chunk_key: chunk_key(&cfg.run)?,
        integrity: cfg.run.integrity,
    })
}

pub fn learner(args: LearnerArgs) -> anyhow::Result<()> {
    let (mut cfg, text) = load(&args.config)?;
    size_kernel_pool(cfg.learner.threads, "learner.threads");
    resolve_predictor(&mut cfg.env, &cfg.run)?;
    if let Some(l) = args.listen {
        cfg.zenoh.listen = vec![l];
    }
    let run_dir = args.run_dir.unwrap_or_else(|| PathBuf::from("runs").join(&cfg.run.name));
    let batch = args.batch_envs.unwrap_or(cfg.run.actors * cfg.actor.envs);
    let launch = Launch { run_dir, steps: args.steps, resume: args.resume, batch_envs: batch, progress: true, stop: install_stop_handler() };
    let summary = learner_run(&cfg, text, launch)?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}

#[derive(clap::Args, Debug)]
pub struct ReplayArgs {
    /// The run's configuration (the learner's: [run], [env] for the observation width, [ppo].steps,
    /// [learner] limits, [zenoh]).
    #[arg(long, value_name = "FILE")]
    config: PathBuf,
    /// The learner's (or a zenoh router's) endpoint, e.g. tcp/127.0.0.1:7447.
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
    /// Endpoint to listen on for actors that connect here directly (zenoh peers do not relay for
    /// each other: without a router, actors list this endpoint next to the learner's).
    #[arg(long, value_name = "ENDPOINT")]
    listen: Vec<String>,
}

pub fn replay(args: ReplayArgs) -> anyhow::Result<()> {
    let (mut cfg, _) = load(&args.config)?;
    if !args.connect.is_empty() {
        cfg.zenoh.connect = args.connect;
        cfg.zenoh.listen = args.listen;
    } else if !args.listen.is_empty() {
        cfg.zenoh.listen = args.listen;
    }
    resolve_predictor(&mut cfg.env, &cfg.run)?;
    let policy = cfg.run.policy_config(cfg.env.features_per_pedestrian());
    let stats = crowdnav_dataplane::replay_service::serve(crowdnav_dataplane::replay_service::ReplayRun {
        run: cfg.run.name.clone(),
        admission: crowdnav_learner::run::admission(&cfg.learner, cfg.ppo.steps, &policy, &cfg.env, chunk_key(&cfg.run)?),
        zenoh: cfg.zenoh.clone(),
        stop: install_stop_handler(),
    })?;
    println!("{}", serde_json::to_string_pretty(&stats)?);
    Ok(())
}

pub fn actor(args: ActorArgs, data: Option<&Path>) -> anyhow::Result<()> {
    let (mut cfg, _) = load(&args.config)?;
    size_kernel_pool(cfg.actor.threads.max(1), "actor.threads");
    if !args.connect.is_empty() {
        cfg.zenoh.connect = args.connect.clone();
        cfg.zenoh.listen.clear();
    }
    if let Some(url) = args.learner_url {
        (cfg.actor.transport, cfg.actor.learner_url) = (Transport::Grpc, Some(url));
        cfg.actor.validate().context("--learner-url")?;
    }
    let link = match cfg.actor.transport {
        Transport::Zenoh => LinkConfig::Zenoh(cfg.zenoh.clone()),
        Transport::Grpc => {
            let token = crate::remote::token(cfg.actor.grpc_token_file.as_deref()).context("config field `actor.grpc_token_file`")?;
            let url = cfg.actor.learner_url.clone().expect("validated: grpc has a learner_url");
            LinkConfig::Grpc { url, opts: crowdnav_rpc::ClientOptions { token, ca_pem: cfg.actor.grpc_ca.clone(), tls_domain: None } }
        }
    };
    let predictor = load_predictor(&mut cfg.env, &cfg.run, data)?;
    let set = load_scenarios(data, &cfg.env)?;
    let scenarios = crowdnav_env::training_list(&set, cfg.run.training_scenarios);
    let policy = cfg.run.policy_config(cfg.env.features_per_pedestrian());
    crowdnav_actor::collect(crowdnav_actor::ActorRun {
        actor_id: args.actor_id,
        run: cfg.run.name.clone(),
        seed: cfg.run.seed.wrapping_add(1000 * (args.index + 1)),
        env: cfg.env.clone(),
        scenarios,
        predictor,
        policy,
        steps: cfg.ppo.steps,
        link,
        settings: cfg.actor.clone(),
        sync: cfg.learner.max_policy_lag == 0,
        stop: install_stop_handler(),
        chunk_key: chunk_key(&cfg.run)?,
    })
}

/// Sizes this process's rayon pool, where burn's kernels run (0: one thread per core). Called
/// before anything runs a kernel: rayon fixes its global pool on first use.
fn size_kernel_pool(threads: usize, field: &str) {
    match rayon::ThreadPoolBuilder::new().num_threads(threads).thread_name(|i| format!("kernel-{i}")).build_global() {
        Ok(()) => tracing::debug!("burn kernels on {} threads (`{field}` = {threads})", rayon::current_num_threads()),
        Err(e) => tracing::warn!("config field `{field}` = {threads} not applied: {e}"),
    }
}

/// An actor process of `crowdnav train` and its restarts.
struct Supervised {
    /// None once it has exited for good (cleanly, or out of restarts).
    child: Option<Child>,
    restarts: u32,
    /// When a restart is due (it died; back-off running).
    due: Option<Instant>,
    /// It died with no restarts left.
    gave_up: bool,
}

impl Supervised {
    /// Reaps the actor if it has exited, schedules its restart if it died (1 s, 2 s, 4 s … at
    /// most 30 s, up to `limit` times) and restarts it when due. A clean exit (the learner said
    /// stop) is final.
    fn watch(&mut self, index: usize, limit: u32, spawn: impl FnOnce(u32) -> anyhow::Result<Child>) -> anyhow::Result<()> {
        if let Some(child) = &mut self.child
            && let Some(status) = child.try_wait()?
        {
            self.child = None;
            if status.success() {
                return Ok(());
            }
            if self.restarts >= limit {
                tracing::error!("actor-{index} exited with {status}; not restarted ({} restarts, `actor.restart_limit` = {limit})", self.restarts);
                self.gave_up = true;
                return Ok(());
            }
            let wait = Duration::from_secs(1u64 << self.restarts.min(5)).min(Duration::from_secs(30));
            tracing::warn!("actor-{index} exited with {status}; restarting it in {wait:?} ({} of {limit})", self.restarts + 1);
            self.due = Some(Instant::now() + wait);
        }
        if self.due.is_some_and(|t| Instant::now() >= t) {
            self.due = None;
            self.restarts += 1;
            self.child = Some(spawn(self.restarts)?);
        }
        Ok(())
    }
}

/// Kills a child that does not exit by itself within `grace`.
fn reap(mut child: Child, name: &str, grace: Duration) {
    let t0 = Instant::now();
    loop {
        match child.try_wait() {
            Ok(Some(status)) => {
                if !status.success() {
                    tracing::warn!("{name} exited with {status}");
                }
                return;
            }
            Ok(None) if t0.elapsed() < grace => std::thread::sleep(Duration::from_millis(50)),
            _ => {
                tracing::warn!("{name} did not stop in {grace:?}; killing it");
                let _ = child.kill();
                let _ = child.wait();
                return;
            }
        }
    }
}

pub fn train(args: TrainArgs, data: Option<&Path>) -> anyhow::Result<()> {
    let mut cfg = load(&args.config)?.0.with_settings(&args.settings)?;
    size_kernel_pool(cfg.learner.threads, "learner.threads");
    if let Some(n) = args.actors {
        cfg.run.actors = n;
    }
    anyhow::ensure!(cfg.run.actors >= 1, "[run].actors must be at least 1");
    if cfg.zenoh.listen.is_empty() {
        cfg.zenoh.listen = vec!["tcp/127.0.0.1:0".into()];
    }
    resolve_listen(&mut cfg.zenoh.listen)?;
    let run_dir = args.run_dir.unwrap_or_else(|| PathBuf::from("runs").join(&cfg.run.name));
    std::fs::create_dir_all(run_dir.join("logs")).with_context(|| format!("cannot create {}", run_dir.display()))?;
    // Fail fast on a bad key, predictor or dataset before starting processes; the predictor
    // also fixes the observation width (UAW-PCG: 42).
    chunk_key(&cfg.run)?;
    load_predictor(&mut cfg.env, &cfg.run, data)?;
    load_scenarios(data, &cfg.env)?;
    // The resolved config is what the actors read and what every checkpoint records.
    let resolved = toml::to_string(&cfg)?;
    let resolved_path = run_dir.join("config.toml");
    std::fs::write(&resolved_path, &resolved)?;

    // gRPC actors find the learner at [actor] learner_url, which must be where it listens.
    let grpc_actors = cfg.actor.transport == Transport::Grpc;
    anyhow::ensure!(
        !grpc_actors || cfg.learner.grpc_listen.is_some(),
        "config field `learner.grpc_listen`: `actor.transport = \"grpc\"` needs the learner's gRPC server, at the address `actor.learner_url` names"
    );
    let stop = install_stop_handler();
    let exe = std::env::current_exe()?;
    let connect = cfg.zenoh.listen[0].replace("0.0.0.0", "127.0.0.1");
    let spawn = |i: usize, restart: u32| -> anyhow::Result<Child> {
        let id = format!("actor-{i}");
        let name = if restart == 0 { format!("{id}.log") } else { format!("{id}.restart-{restart}.log") };
        let log = std::fs::File::create(run_dir.join("logs").join(name))?;
        let mut cmd = Command::new(&exe);
        if let Some(d) = data {
            cmd.arg("--data").arg(d);
        }
        cmd.args(["actor", "--config"]).arg(&resolved_path).args(["--actor-id", &id, "--index", &i.to_string()]);
        if !grpc_actors {
            cmd.args(["--connect", &connect]);
        }
        cmd.stdin(Stdio::null()).stdout(log.try_clone()?).stderr(log);
        die_with_parent(&mut cmd);
        let child = cmd.spawn().with_context(|| format!("cannot start {id}"))?;
        tracing::info!("started {id} (pid {})", child.id());
        Ok(child)
    };
    let mut actors = (0..cfg.run.actors)
        .map(|i| Ok(Supervised { child: Some(spawn(i, 0)?), restarts: 0, due: None, gave_up: false }))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mut abandoned = false;
    let batch = cfg.run.actors * cfg.actor.envs;
    let launch = Launch { run_dir: run_dir.clone(), steps: args.steps, resume: args.resume, batch_envs: batch, progress: !args.quiet, stop: stop.clone() };
    // The learner runs on its own thread; this one (the actors' parent: `die_with_parent` binds
    // them to it) watches them and restarts one that dies.
    let result = std::thread::scope(|scope| {
        let cfg = &cfg;
        let learner = scope.spawn(move || learner_run(cfg, resolved, launch));
        while !learner.is_finished() {
            std::thread::sleep(Duration::from_millis(200));
            if stop.load(Ordering::Relaxed) {
                continue;
            }
            for (i, a) in actors.iter_mut().enumerate() {
                if let Err(e) = a.watch(i, cfg.actor.restart_limit, |restart| spawn(i, restart)) {
                    tracing::error!("actor-{i}: {e:#}");
                }
            }
            // With every actor of ours gone for good the learner would wait for rollouts forever.
            if actors.iter().all(|a| a.gave_up) {
                tracing::error!("every actor died with no restarts left: stopping the learner");
                abandoned = true;
                stop.store(true, Ordering::Relaxed);
            }
        }
        learner.join().expect("the learner thread does not panic")
    });
    for (i, a) in actors.into_iter().enumerate() {
        let Some(child) = a.child else { continue };
        // zenoh actors have been told to stop by the learner; gRPC has no such message.
        if grpc_actors {
            // SAFETY: signals a child of ours that has not been reaped yet.
            unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
        }
        reap(child, &format!("actor-{i}"), Duration::from_secs(10));
    }
    let summary = result?;
    anyhow::ensure!(
        !abandoned,
        "every actor died with no restarts left (`actor.restart_limit` = {}): the training stopped at {} env steps; why is in {}; `--resume` continues it",
        cfg.actor.restart_limit,
        summary.counters.env_steps,
        run_dir.join("logs").join("actor-*.log").display()
    );
    println!("{}", serde_json::to_string_pretty(&summary)?);
    println!("metrics: {}; plot them with `crowdnav plot {}`", run_dir.join("metrics.jsonl").display(), run_dir.display());
    Ok(())
}
