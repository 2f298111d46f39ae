//! What the end-to-end tests share: the data directory, scratch directories, run configs, and
//! `crowdnav` child processes that are killed when a test fails.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub fn data_dir() -> PathBuf {
    std::env::var_os("CROWDNAV_DATA_DIR").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"))
}

pub fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("crowdnav-e2e-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A tiny run: `actors` × 2 envs × 8 steps per update, `fast` network, signed chunks, with
/// `learner` as the body of the `[learner]` section.
pub fn config(dir: &Path, name: &str, actors: usize, learner: &str) -> PathBuf {
    let path = dir.join("run.toml");
    // Chunks are signed with a shared key: the learner's `rejected == 0` shows every signature held.
    let key = dir.join("hmac.key");
    std::fs::write(&key, "an e2e test key, 32 bytes long!\n").unwrap();
    std::fs::write(
        &path,
        format!(
            "[run]\nname = \"{name}-{pid}\"\nseed = 7\ntotal_env_steps = 1000000\nnetwork = \"fast\"\nactors = {actors}\nhmac_key_file = {key:?}\n\n\
             [actor]\nenvs = 2\nconnect_timeout_s = 60\n\n[learner]\n{learner}\n\n[ppo]\nsteps = 8\nepochs = 2\n\n\
             [zenoh]\nlisten = [\"tcp/127.0.0.1:0\"]\n",
            pid = std::process::id()
        ),
    )
    .unwrap();
    path
}

/// The lines of a run's `metrics.jsonl` (none yet: empty).
pub fn metrics(run_dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap_or_default().lines().filter_map(|l| serde_json::from_str(l).ok()).collect()
}

/// A free loopback port for a learner to listen on.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind(("127.0.0.1", 0)).unwrap().local_addr().unwrap().port()
}

/// A `crowdnav` child process with its output in `log`; killed (SIGKILL) when dropped.
pub struct Proc {
    pub child: Option<Child>,
    pub log: PathBuf,
}

impl Proc {
    pub fn start(args: &[&str], log: PathBuf) -> Proc {
        Self::start_with_env(args, log, &[])
    }

    pub fn start_with_env(args: &[&str], log: PathBuf, env: &[(&str, &str)]) -> Proc {
        let out = File::create(&log).unwrap();
        let child = Command::new(env!("CARGO_BIN_EXE_crowdnav"))
            .args(args)
            .env("CROWDNAV_DATA_DIR", data_dir())
            .env("CROWDNAV_LOG", "info")
            .envs(env.iter().copied())
            .stdin(Stdio::null())
            .stdout(out.try_clone().unwrap())
            .stderr(out)
            .spawn()
            .unwrap();
        Proc { child: Some(child), log }
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// kill -9.
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// SIGTERM, then waits up to `grace` for a clean exit; true if it exited successfully.
    pub fn terminate(&mut self, grace: Duration) -> bool {
        let Some(mut c) = self.child.take() else { return false };
        // SAFETY: kill(2) on a child we spawned and have not reaped.
        unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
        let t0 = Instant::now();
        while t0.elapsed() < grace {
            if let Ok(Some(status)) = c.try_wait() {
                return status.success();
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = c.kill();
        let _ = c.wait();
        false
    }

    /// Waits up to `limit` for the process to exit by itself; its exit status if it did.
    pub fn wait(&mut self, limit: Duration) -> Option<std::process::ExitStatus> {
        let c = self.child.as_mut()?;
        let t0 = Instant::now();
        while t0.elapsed() < limit {
            if let Ok(Some(status)) = c.try_wait() {
                self.child = None;
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        None
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill();
    }
}

/// Polls `f` every 100 ms until it is true; panics with `what` and `context()` after `limit`.
pub fn wait_until(limit: Duration, what: &str, mut f: impl FnMut() -> bool, context: impl Fn() -> String) {
    let t0 = Instant::now();
    while !f() {
        assert!(t0.elapsed() < limit, "timed out after {limit:?} waiting for {what}\n{}", context());
        std::thread::sleep(Duration::from_millis(100));
    }
}
