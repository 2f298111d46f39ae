//! The gRPC side of the CLI: `crowdnav checkpoints` (serve a run's checkpoints), `crowdnav
//! checkpoint list|pull`, `crowdnav status`, and `grpc://` checkpoints for `eval` and `render`.
//! The services themselves are in `crowdnav-rpc`; this module only turns flags into its calls
//! and its answers into tables.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::Context;
use crowdnav_rpc::{ClientOptions, ServerConfig, ServerTls, Services, StatusSnapshot};

use crate::output::{Format, print_table};

/// The environment variable a client's bearer token may come from (when no token file is given).
pub const TOKEN_ENV: &str = "CROWDNAV_GRPC_TOKEN";

/// A client's bearer token: `token_file`'s content, else `$CROWDNAV_GRPC_TOKEN`, else none.
pub fn token(token_file: Option<&Path>) -> anyhow::Result<Option<String>> {
    if let Some(path) = token_file {
        return crowdnav_rpc::read_token_file(path).map(Some);
    }
    Ok(std::env::var(TOKEN_ENV).ok().map(|t| t.trim().to_string()).filter(|t| !t.is_empty()))
}

/// Adds what to do about it to an error the server answered with UNAUTHENTICATED or
/// UNIMPLEMENTED.
fn explain(e: anyhow::Error, opts: &ClientOptions) -> anyhow::Error {
    let code = e.chain().find_map(|c| c.downcast_ref::<tonic::Status>()).map(tonic::Status::code);
    match (code, opts.token.is_some()) {
        (Some(tonic::Code::Unauthenticated), false) => e.context(format!("the server requires a bearer token: pass --token-file FILE or set {TOKEN_ENV}")),
        (Some(tonic::Code::Unauthenticated), true) => {
            e.context(format!("the server refused the bearer token: check --token-file / ${TOKEN_ENV} against the server's"))
        }
        (Some(tonic::Code::Unimplemented), _) => {
            e.context("the server does not offer this service (`crowdnav checkpoints` serves checkpoints only; a learner's `grpc_listen` serves them all)")
        }
        _ => e,
    }
}

/// One tokio runtime per command: the CLI is synchronous everywhere else.
fn block_on<T>(f: impl std::future::Future<Output = anyhow::Result<T>>) -> anyhow::Result<T> {
    tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?.block_on(f)
}

/// How to reach a crowdnav gRPC server (a learner's `[learner] grpc_listen`, or `crowdnav
/// checkpoints`).
#[derive(clap::Args, Debug, Clone)]
pub struct ClientArgs {
    /// The server: http://HOST:PORT, or https://HOST:PORT with --ca.
    #[arg(long, value_name = "URL")]
    server: String,
    /// File holding the server's bearer token [default: $CROWDNAV_GRPC_TOKEN].
    #[arg(long, value_name = "FILE")]
    token_file: Option<PathBuf>,
    /// PEM file of the CA that signed an https:// server's certificate.
    #[arg(long, value_name = "FILE")]
    ca: Option<PathBuf>,
}

impl ClientArgs {
    fn options(&self) -> anyhow::Result<ClientOptions> {
        Ok(ClientOptions { token: token(self.token_file.as_deref()).context("--token-file")?, ca_pem: self.ca.clone(), tls_domain: None })
    }
}

#[derive(clap::Args, Debug)]
pub struct ServeArgs {
    /// A run directory or a checkpoints directory (the one holding `latest` and the versions).
    #[arg(long, value_name = "DIR")]
    dir: PathBuf,
    /// Address to listen on, e.g. 127.0.0.1:7449, or 0.0.0.0:7449 for every interface.
    #[arg(long, value_name = "ADDR")]
    listen: SocketAddr,
    /// File holding the bearer token clients must send (strongly advised off loopback).
    #[arg(long, value_name = "FILE")]
    token_file: Option<PathBuf>,
    /// PEM certificate chain: serve TLS (https://); needs --tls-key.
    #[arg(long, value_name = "FILE", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, value_name = "FILE", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
}

/// `crowdnav checkpoints`: serves `--dir`'s checkpoints until Ctrl-C (or SIGTERM).
pub fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let root = crowdnav_learner::checkpoint::root_of(&args.dir);
    anyhow::ensure!(root.is_dir(), "--dir {}: no such directory", args.dir.display());
    let mut config = ServerConfig::new(args.listen);
    config.token = args.token_file.as_deref().map(crowdnav_rpc::read_token_file).transpose().context("--token-file")?;
    if config.token.is_none() && !args.listen.ip().is_loopback() {
        tracing::warn!("serving {} to anyone who can reach {}: pass --token-file", root.display(), args.listen);
    }
    if let (Some(cert_pem), Some(key_pem)) = (args.tls_cert, args.tls_key) {
        config.tls = Some(ServerTls { cert_pem, key_pem });
    }
    block_on(async {
        let server = crowdnav_rpc::spawn(Services { checkpoints: Some(root.clone()), ..Default::default() }, config).await?;
        println!("serving the checkpoints in {} at {} (Ctrl-C stops)", root.display(), server.url());
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        tokio::select! {
            r = tokio::signal::ctrl_c() => r?,
            _ = term.recv() => {}
        }
        server.shutdown().await
    })
}

#[derive(clap::Subcommand, Debug)]
pub enum CheckpointCommand {
    /// List the checkpoints a server offers (newest last; `*` marks the one `latest` names).
    List {
        #[command(flatten)]
        client: ClientArgs,
        /// A table, or one JSON document with every file's sha256.
        #[arg(long, value_enum, default_value_t)]
        format: Format,
    },
    /// Download one checkpoint (every file's sha256 checked) and print its directory, which
    /// `crowdnav eval --planner policy --checkpoint DIR` takes.
    #[command(disable_version_flag = true)]
    Pull {
        #[command(flatten)]
        client: ClientArgs,
        /// The version to pull [default: the server's latest].
        #[arg(long, value_name = "V")]
        version: Option<u64>,
        /// The checkpoints directory to put it in, as OUT/<version>/ with OUT/latest naming it.
        #[arg(long, value_name = "DIR", default_value = "checkpoints")]
        out: PathBuf,
    },
}

pub fn checkpoint(command: CheckpointCommand) -> anyhow::Result<()> {
    match command {
        CheckpointCommand::List { client, format } => {
            let opts = client.options()?;
            let list = block_on(async { crowdnav_rpc::list(&client.server, &opts).await }).map_err(|e| explain(e, &opts))?;
            match format {
                Format::Json => {
                    let checkpoints: Vec<_> = list
                        .checkpoints
                        .iter()
                        .map(|c| {
                            serde_json::json!({
                                "version": c.version,
                                "env_steps": c.env_steps,
                                "episodes": c.episodes,
                                "network": c.network,
                                "spatial_width": c.spatial_width,
                                "created_unix_s": c.created_unix_s,
                                "files": c.files.iter().map(|f| serde_json::json!({"name": f.name, "sha256": f.sha256, "size": f.size})).collect::<Vec<_>>(),
                            })
                        })
                        .collect();
                    println!("{}", serde_json::to_string_pretty(&serde_json::json!({"latest": list.latest, "checkpoints": checkpoints}))?);
                }
                Format::Table => {
                    let rows: Vec<Vec<String>> = list
                        .checkpoints
                        .iter()
                        .map(|c| {
                            let mark = if list.latest == Some(c.version) { "*" } else { "" };
                            let size: u64 = c.files.iter().map(|f| f.size).sum();
                            vec![
                                format!("{}{mark}", c.version),
                                c.env_steps.to_string(),
                                c.episodes.to_string(),
                                format!("{} (width {})", c.network, c.spatial_width),
                                format!("{:.1} MB", size as f64 / 1e6),
                                ago(c.created_unix_s * 1000),
                            ]
                        })
                        .collect();
                    print_table(&["version", "env steps", "episodes", "network", "size", "created"], &rows);
                    if rows.is_empty() {
                        println!("no checkpoints yet");
                    }
                }
            }
            Ok(())
        }
        CheckpointCommand::Pull { client, version, out } => {
            let opts = client.options()?;
            let dir = block_on(async { crowdnav_rpc::pull(&client.server, version, &out, &opts).await }).map_err(|e| explain(e, &opts))?;
            println!("{}", dir.display());
            Ok(())
        }
    }
}

#[derive(clap::Args, Debug)]
pub struct StatusArgs {
    #[command(flatten)]
    client: ClientArgs,
    /// A table, or the learner's whole status snapshot as JSON.
    #[arg(long, value_enum, default_value_t)]
    format: Format,
}

/// `crowdnav status`: what a learner is doing.
pub fn status(args: StatusArgs) -> anyhow::Result<()> {
    let opts = args.client.options()?;
    let s = block_on(async { crowdnav_rpc::fetch_status(&args.client.server, &opts).await }).map_err(|e| explain(e, &opts))?;
    match args.format {
        Format::Json => println!("{}", serde_json::to_string_pretty(&s)?),
        Format::Table => print_status(&s),
    }
    Ok(())
}

fn print_status(s: &StatusSnapshot) {
    println!(
        "run {}: policy version {}, {} env steps ({:.1}/s), {} episodes (updated {})",
        s.run,
        s.version,
        s.env_steps,
        s.env_steps_per_s,
        s.episodes,
        ago(s.updated_unix_ms)
    );
    println!(
        "replay: {} chunks queued, {} accepted, {} rejected{}, {} dropped as stale",
        s.queue_depth,
        s.accepted,
        s.rejected.values().sum::<u64>(),
        by_reason(&s.rejected),
        s.dropped_stale
    );
    if s.rpc_unauthenticated + s.rpc_oversized > 0 {
        println!("gRPC refusals: {} without the right token, {} oversized uploads", s.rpc_unauthenticated, s.rpc_oversized);
    }
    let rows: Vec<Vec<String>> = s
        .actors
        .iter()
        .map(|a| {
            vec![
                a.actor_id.clone(),
                a.policy_version.to_string(),
                a.version_lag.to_string(),
                a.accepted.to_string(),
                format!("{}{}", a.rejected.values().sum::<u64>(), by_reason(&a.rejected)),
                ago(a.last_seen_unix_ms),
            ]
        })
        .collect();
    println!();
    print_table(&["actor", "policy version", "lag", "accepted", "rejected", "last chunk"], &rows);
    if rows.is_empty() {
        println!("no actor has sent a chunk yet");
    }
}

/// ` (stale 2, duplicate 1)`, or nothing when there are none.
fn by_reason(counts: &std::collections::HashMap<String, u64>) -> String {
    let mut counts: Vec<_> = counts.iter().filter(|(_, n)| **n > 0).collect();
    counts.sort();
    if counts.is_empty() {
        return String::new();
    }
    format!(" ({})", counts.iter().map(|(k, n)| format!("{k} {n}")).collect::<Vec<_>>().join(", "))
}

/// How long ago a Unix time in ms was, e.g. `3 s ago`.
fn ago(unix_ms: u64) -> String {
    if unix_ms == 0 {
        return "never".into();
    }
    let now = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64);
    let s = now.saturating_sub(unix_ms) / 1000;
    match s {
        0..120 => format!("{s} s ago"),
        120..7200 => format!("{} min ago", s / 60),
        _ => format!("{} h ago", s / 3600),
    }
}

/// Whether a `--checkpoint` names a server rather than a path: `grpc://` (plaintext) or
/// `grpcs://` (TLS, CA from `$CROWDNAV_GRPC_CA`).
pub fn is_remote(checkpoint: &Path) -> bool {
    checkpoint.to_str().is_some_and(|s| s.starts_with("grpc://") || s.starts_with("grpcs://"))
}

/// Pulls `grpc[s]://HOST:PORT[/VERSION]` (VERSION absent: the server's latest) into the user
/// cache (`~/.cache/crowdnav/checkpoints/HOST_PORT/`, else a temp dir) and returns its directory.
/// A version already there is used as is (loading verifies it anyway); the token comes from
/// `$CROWDNAV_GRPC_TOKEN`.
pub fn fetch_checkpoint(spec: &Path) -> anyhow::Result<PathBuf> {
    let text = spec.to_str().context("--checkpoint: not UTF-8")?;
    let (tls, rest) = match text.strip_prefix("grpcs://") {
        Some(rest) => (true, rest),
        None => (false, text.strip_prefix("grpc://").context("--checkpoint: not a grpc:// URL")?),
    };
    let (host, version) = match rest.split_once('/') {
        Some((host, "")) => (host, None),
        Some((host, v)) => (host, Some(v.parse::<u64>().with_context(|| format!("--checkpoint {text}: `{v}` is not a version number"))?)),
        None => (rest, None),
    };
    anyhow::ensure!(!host.is_empty(), "--checkpoint {text}: give the server as grpc://HOST:PORT[/VERSION]");
    let url = format!("{}://{host}", if tls { "https" } else { "http" });
    let ca_pem = tls.then(|| std::env::var_os("CROWDNAV_GRPC_CA").map(PathBuf::from)).flatten();
    anyhow::ensure!(!tls || ca_pem.is_some(), "--checkpoint {text}: set CROWDNAV_GRPC_CA to the PEM file of the CA that signed the server's certificate");
    let opts = ClientOptions { token: token(None)?, ca_pem, tls_domain: None };
    let base = crowdnav_env::data_dir::cache_dir().unwrap_or_else(std::env::temp_dir);
    let root = base.join("checkpoints").join(host.replace([':', '[', ']'], "_"));
    if let Some(v) = version {
        let cached = root.join(crowdnav_learner::checkpoint::dir_name(v));
        if cached.join(crowdnav_learner::checkpoint::MANIFEST_FILE).is_file() {
            tracing::info!("checkpoint {v} of {url}: using the cached copy {}", cached.display());
            return Ok(cached);
        }
    }
    let dir = block_on(async { crowdnav_rpc::pull(&url, version, &root, &opts).await }).map_err(|e| explain(e, &opts))?;
    tracing::info!("pulled checkpoint {} from {url}", dir.display());
    Ok(dir)
}
