//! `crowdnav router`: a zenoh router for multi-machine runs (`deploy/cluster/`).
//!
//! With several machines the learner and the actors cannot all listen for each other; instead each
//! connects, as a zenoh client or peer, to one router that forwards rollouts, weights and commands.
//! `zenohd` (the zenoh project's router) does the same job; this subcommand saves installing it
//! and uses the same `[zenoh]` section as the other processes. It runs until SIGINT or SIGTERM and
//! logs every session that opens or closes (sampled every 0.1 s), so an operator sees actors come
//! and go.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use crowdnav_transport::{RemoteSession, Router};

use crate::config::Config;

/// Where a router listens when neither the command line nor the config says.
const DEFAULT_LISTEN: &str = "tcp/0.0.0.0:7447";
/// How often the session list is compared with the last one: a session shorter than this may go
/// unlogged (at 1 s a 4-update learner of the netns TLS test was missed, a flaky test).
const POLL: Duration = Duration::from_millis(100);

#[derive(clap::Args, Debug)]
pub struct Args {
    /// TOML file whose `[zenoh]` section configures the router (listen, connect,
    /// multicast_scouting, config_file for TLS and access control); its mode is always `router`.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Endpoint to listen on, repeatable (overrides [zenoh].listen; default tcp/0.0.0.0:7447).
    #[arg(long, value_name = "ENDPOINT")]
    listen: Vec<String>,
    /// Another router to connect to, repeatable (overrides [zenoh].connect), for a router mesh.
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
}

/// Set by SIGINT / SIGTERM.
static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let mut zenoh = Config::load(args.config.as_deref())?.zenoh;
    zenoh.mode = "router".into();
    if !args.listen.is_empty() {
        zenoh.listen = args.listen;
    }
    if zenoh.listen.is_empty() && zenoh.config_file.is_none() {
        zenoh.listen = vec![DEFAULT_LISTEN.into()];
    }
    if !args.connect.is_empty() {
        zenoh.connect = args.connect;
    }
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
    let router = Router::open(&zenoh)?;
    let status = router.status()?;
    tracing::info!("router {} listening on {}", router.zid(), status.locators.join(", "));
    for r in &zenoh.connect {
        tracing::info!("router {} connecting to {r}", router.zid());
    }
    let mut known = BTreeMap::new();
    while !STOP.load(Ordering::SeqCst) {
        match router.status() {
            Ok(status) => known = log_changes(&known, status.sessions.into_iter().map(|s| (s.zid.clone(), s)).collect()),
            Err(e) => tracing::warn!("cannot read the router's sessions: {e:#}"),
        }
        std::thread::sleep(POLL);
    }
    tracing::info!("router {} stopping ({} sessions open)", router.zid(), known.len());
    router.close()
}

/// Logs the sessions (by zenoh id) that appeared or went away since `before`; returns `now`.
fn log_changes(before: &BTreeMap<String, RemoteSession>, now: BTreeMap<String, RemoteSession>) -> BTreeMap<String, RemoteSession> {
    for (zid, s) in &now {
        if !before.contains_key(zid) {
            tracing::info!("session opened: {} {zid} from {} ({} open)", s.whatami, s.remote.join(", "), now.len());
        }
    }
    for (zid, s) in before {
        if !now.contains_key(zid) {
            tracing::info!("session closed: {} {zid} ({} open)", s.whatami, now.len());
        }
    }
    now
}
