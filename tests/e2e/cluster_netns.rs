//! The multi-machine deployment in miniature: one network namespace per "host" (a router, a
//! learner, two actors), joined by a bridge that lives in a namespace of its own, so every address
//! (10.77.N.0/24) exists only inside them and the host's interfaces are never touched. The real
//! `crowdnav router`, `learner` and `actor` processes run in them through `ip netns exec`, talking
//! zenoh over TCP through the router exactly as on separate machines.
//!
//! Needs root and iproute2 (`ip netns`); without them the tests fail, saying so, rather than pass
//! without having run.

use std::fs::File;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The tests share the machine's cores; one cluster at a time keeps their timings meaningful.
static ONE_CLUSTER: Mutex<()> = Mutex::new(());

const HOSTS: [&str; 4] = ["router", "learner", "actor0", "actor1"];

fn data_dir() -> PathBuf {
    std::env::var_os("CROWDNAV_DATA_DIR").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"))
}

fn ip(args: &[&str]) {
    let out = Command::new("ip").args(args).output().unwrap_or_else(|e| panic!("cannot run `ip` (iproute2 is needed): {e}"));
    assert!(out.status.success(), "`ip {}` failed: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim());
}

/// The namespaces and the processes in them; dropping it (also on a failed assertion) kills the
/// processes and deletes the namespaces, which removes their interfaces with them.
struct Cluster {
    dir: PathBuf,
    subnet: u8,
    prefix: String,
    namespaces: Vec<String>,
    processes: Vec<Child>,
    /// Mutual TLS on every link (see [`Cluster::enable_tls`]).
    tls: bool,
}

impl Cluster {
    /// A switch namespace holding bridge `br0`, and one namespace per host with `eth0` at
    /// 10.77.`subnet`.(i+1) on a veth whose other end is a bridge port.
    fn new(tag: &str, subnet: u8) -> Cluster {
        let dir = std::env::temp_dir().join(format!("crowdnav-cluster-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("logs")).unwrap();
        let mut c = Cluster { dir, subnet, prefix: format!("cn{}{tag}", std::process::id()), namespaces: vec![], processes: vec![], tls: false };
        let switch = c.add_namespace("sw");
        ip(&["-n", &switch, "link", "add", "br0", "type", "bridge", "forward_delay", "0"]);
        ip(&["-n", &switch, "link", "set", "br0", "up"]);
        for (i, host) in HOSTS.iter().enumerate() {
            let ns = c.add_namespace(host);
            let port = format!("p{i}");
            ip(&["-n", &switch, "link", "add", &port, "type", "veth", "peer", "name", "eth0", "netns", &ns]);
            ip(&["-n", &switch, "link", "set", &port, "master", "br0", "up"]);
            ip(&["-n", &ns, "addr", "add", &format!("{}/24", c.addr(host)), "dev", "eth0"]);
            ip(&["-n", &ns, "link", "set", "eth0", "up"]);
            ip(&["-n", &ns, "link", "set", "lo", "up"]);
        }
        c
    }

    fn add_namespace(&mut self, host: &str) -> String {
        let ns = format!("{}-{host}", self.prefix);
        let out = Command::new("ip").args(["netns", "add", &ns]).output().expect("cannot run `ip` (iproute2 is needed)");
        assert!(
            out.status.success(),
            "`ip netns add {ns}` failed ({}): this test needs root (CAP_SYS_ADMIN) to build its network namespaces",
            String::from_utf8_lossy(&out.stderr).trim()
        );
        self.namespaces.push(ns.clone());
        ns
    }

    fn addr(&self, host: &str) -> String {
        let i = HOSTS.iter().position(|h| *h == host).expect("a host of the cluster");
        format!("10.77.{}.{}", self.subnet, i + 1)
    }

    fn router_endpoint(&self) -> String {
        format!("{}/{}:7447", if self.tls { "tls" } else { "tcp" }, self.addr("router"))
    }

    /// Certificates from the shipped `make-certs.sh` (the router's names its address) and the
    /// shipped zenoh files in `DIR/zenoh/`, their `/etc/crowdnav/tls/` paths pointed at them, plus
    /// `no-client-cert.json5`: the CA only, as a client outside the cluster would have.
    fn enable_tls(&mut self) {
        let deploy = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("deploy/cluster");
        let certs = self.dir.join("tls");
        let out = Command::new("sh").arg(deploy.join("make-certs.sh")).arg(&certs).arg(self.addr("router")).output().expect("cannot run sh");
        assert!(out.status.success(), "make-certs.sh failed (it needs openssl): {}", String::from_utf8_lossy(&out.stderr));
        let zenoh = self.dir.join("zenoh");
        std::fs::create_dir_all(&zenoh).unwrap();
        let certs = format!("{}/", certs.display());
        for name in ["router-acl.json5", "learner-tls.json5", "actor-tls.json5"] {
            let text = std::fs::read_to_string(deploy.join("zenoh").join(name)).unwrap();
            std::fs::write(zenoh.join(name), text.replace("/etc/crowdnav/tls/", &certs)).unwrap();
        }
        let ca_only = format!("{{ transport: {{ link: {{ tls: {{ root_ca_certificate: \"{certs}ca.pem\" }} }} }} }}");
        std::fs::write(zenoh.join("no-client-cert.json5"), ca_only).unwrap();
        self.tls = true;
    }

    /// The zenoh file a process presents with TLS on: the learner's certificate for `learner`,
    /// none for `intruder`, an actor's for everyone else.
    fn zenoh_file(&self, name: &str) -> PathBuf {
        let file = match name {
            "learner" => "learner-tls.json5",
            "intruder" => "no-client-cert.json5",
            _ => "actor-tls.json5",
        };
        self.dir.join("zenoh").join(file)
    }

    fn log(&self, name: &str) -> PathBuf {
        self.dir.join("logs").join(format!("{name}.log"))
    }

    /// Starts `crowdnav ARGS` on `host`; stderr goes to logs/`name`.log, stdout to
    /// logs/`name`.out. Returns its index in `processes`.
    fn start(&mut self, host: &str, name: &str, args: &[&str]) -> usize {
        let ns = format!("{}-{host}", self.prefix);
        let child = Command::new("ip")
            .args(["netns", "exec", &ns, env!("CARGO_BIN_EXE_crowdnav")])
            .args(args)
            .env("CROWDNAV_DATA_DIR", data_dir())
            .env("CROWDNAV_LOG", "info")
            .stdin(Stdio::null())
            .stdout(File::create(self.dir.join("logs").join(format!("{name}.out"))).unwrap())
            .stderr(File::create(self.log(name)).unwrap())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
        self.processes.push(child);
        self.processes.len() - 1
    }

    /// `ip netns exec` execs the program, so the child's pid is crowdnav's own.
    fn signal(&self, process: usize, signal: libc::c_int) {
        // SAFETY: kill(2) on a pid we spawned and have not reaped.
        unsafe { libc::kill(self.processes[process].id() as libc::pid_t, signal) };
    }

    /// Waits for a process to exit and asserts it succeeded.
    fn wait_ok(&mut self, process: usize, name: &str, limit: Duration) {
        let t0 = Instant::now();
        loop {
            if let Some(status) = self.processes[process].try_wait().unwrap() {
                assert!(status.success(), "{name} exited with {status}\n{}", self.all_logs());
                return;
            }
            assert!(t0.elapsed() < limit, "{name} still running after {limit:?}\n{}", self.all_logs());
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn all_logs(&self) -> String {
        let mut names: Vec<PathBuf> = std::fs::read_dir(self.dir.join("logs")).unwrap().flatten().map(|e| e.path()).collect();
        names.sort();
        names.iter().map(|p| format!("==> {} <==\n{}\n", p.display(), std::fs::read_to_string(p).unwrap_or_default())).collect()
    }

    /// The run's config; every process reads the same one but for its `[zenoh]` section (with TLS
    /// on, the certificate of [`Cluster::zenoh_file`]). The namespaces share `/dev/shm`, which
    /// separate hosts would not: shared memory is off, so weights cross the veth links.
    fn config(&self, name: &str, mode: &str, extra_learner: &str) -> PathBuf {
        let key = self.dir.join("hmac.key");
        // Written once: rewriting it would truncate the file under a process that is reading it.
        if !key.exists() {
            std::fs::write(&key, "a cluster test key, 32 bytes!!!\n").unwrap();
        }
        let path = self.dir.join(format!("{name}.toml"));
        std::fs::write(
            &path,
            format!(
                "[run]\nname = \"{prefix}\"\nseed = 7\ntotal_env_steps = 1000000\nnetwork = \"fast\"\nactors = 2\nhmac_key_file = {key:?}\n\n\
                 [actor]\nenvs = {ENVS}\nconnect_timeout_s = 120\n\n[learner]\ncheckpoint_every = 2\n{extra_learner}\n\n\
                 [ppo]\nsteps = {STEPS}\nepochs = 2\n\n[zenoh]\nmode = \"{mode}\"\nconnect = [\"{router}\"]\nshared_memory = false\n{tls}",
                prefix = self.prefix,
                router = self.router_endpoint(),
                tls = if self.tls { format!("config_file = {:?}\n", self.zenoh_file(name)) } else { String::new() },
            ),
        )
        .unwrap();
        path
    }

    /// The learner (a client) and two actors, the first a client and the second a peer, all
    /// connected to the router only.
    fn start_run(&mut self, steps: u64, extra_learner: &str) -> usize {
        let run = self.dir.join("run");
        let learner_cfg = self.config("learner", "client", extra_learner);
        let learner = self.start(
            "learner",
            "learner",
            &["learner", "--config", learner_cfg.to_str().unwrap(), "--run-dir", run.to_str().unwrap(), "--steps", &steps.to_string()],
        );
        let router = self.router_endpoint();
        for (i, mode) in ["client", "peer"].iter().enumerate() {
            let cfg = self.config(&format!("actor{i}"), mode, extra_learner);
            let id = format!("actor-{i}");
            self.start(
                &format!("actor{i}"),
                &id,
                &["actor", "--config", cfg.to_str().unwrap(), "--connect", &router, "--actor-id", &id, "--index", &i.to_string()],
            );
        }
        learner
    }

    /// Waits for the learner of [`Cluster::start_run`] to exit after `updates` updates and for its
    /// `stop` to end both actors (it reaches them through the router); every update made one
    /// version of PER_UPDATE steps and every chunk was admitted. Returns the metrics lines.
    fn finish_run(&mut self, learner: usize, updates: u64) -> Vec<serde_json::Value> {
        self.wait_ok(learner, "learner", Duration::from_secs(600));
        for i in 1..=2 {
            self.wait_ok(learner + i, &format!("actor-{}", i - 1), Duration::from_secs(30));
        }
        let m = self.metrics();
        assert_eq!(m.len(), updates as usize, "{}", self.all_logs());
        for (i, line) in m.iter().enumerate() {
            assert_eq!(line["version"], i as u64 + 1);
            assert_eq!(line["env_steps"], PER_UPDATE * (i as u64 + 1));
            assert_eq!(line["rejected"], 0, "a chunk did not cross the router intact, signed and current\n{}", self.all_logs());
        }
        m
    }

    fn metrics(&self) -> Vec<serde_json::Value> {
        std::fs::read_to_string(self.dir.join("run/metrics.jsonl")).unwrap_or_default().lines().filter_map(|l| serde_json::from_str(l).ok()).collect()
    }

    fn wait_for_updates(&self, n: usize, limit: Duration) {
        let t0 = Instant::now();
        while self.metrics().len() < n {
            assert!(t0.elapsed() < limit, "fewer than {n} updates after {limit:?}\n{}", self.all_logs());
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    /// Sessions the router logged as opened, by kind.
    fn router_sessions(&self, log: &str, kind: &str) -> usize {
        std::fs::read_to_string(self.log(log)).unwrap_or_default().matches(&format!("session opened: {kind} ")).count()
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        for p in &mut self.processes {
            let _ = p.kill();
            let _ = p.wait();
        }
        for ns in self.namespaces.iter().rev() {
            let _ = Command::new("ip").args(["netns", "del", ns]).status();
        }
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// Env steps per update: 2 actors × ENVS envs × STEPS steps.
const ENVS: usize = 4;
const STEPS: usize = 16;
const PER_UPDATE: u64 = (2 * ENVS * STEPS) as u64;

#[test]
fn learner_and_actors_on_separate_hosts_train_through_a_router() {
    let _one = ONE_CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    let mut c = Cluster::new("t", 1);
    // The shipped router config as it is: listening on all of the router host's addresses.
    let router_toml = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("deploy/cluster/router.toml");
    let router = c.start("router", "router", &["router", "--config", router_toml.to_str().unwrap()]);
    let updates = 6;
    let t0 = Instant::now();
    let learner = c.start_run(updates * PER_UPDATE, "");
    let m = c.finish_run(learner, updates);
    let wall = t0.elapsed().as_secs_f64();
    assert!(m.iter().all(|line| line["policy_loss"].as_f64().unwrap().is_finite()));
    let run = c.dir.join("run");
    assert_eq!(std::fs::read_to_string(run.join("checkpoints/latest")).unwrap().trim(), format!("{updates:08}"));
    assert!(run.join(format!("checkpoints/{updates:08}/model.bpk")).is_file());

    // Steady state: from the first update's end to the last's, so process start-up and the
    // dataset loading do not count.
    let (first, last) = (&m[0], &m[m.len() - 1]);
    let steps = last["env_steps"].as_u64().unwrap() - first["env_steps"].as_u64().unwrap();
    let secs = last["wall_s"].as_f64().unwrap() - first["wall_s"].as_f64().unwrap();
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(c.dir.join("logs/learner.out")).unwrap()).unwrap();
    eprintln!(
        "cluster_netns: {} env steps/s steady state ({steps} steps in {secs:.2} s, updates 2..{updates}); \
         learner summary {:.1} env steps/s; {:.1} s from learner start to the run's end",
        (steps as f64 / secs).round(),
        summary["env_steps_per_s"].as_f64().unwrap(),
        wall
    );

    c.signal(router, libc::SIGTERM);
    c.wait_ok(router, "router", Duration::from_secs(10));
    assert_eq!(c.router_sessions("router", "client"), 2, "router log:\n{}", c.all_logs());
    assert_eq!(c.router_sessions("router", "peer"), 1, "router log:\n{}", c.all_logs());
}

/// A router that dies mid-run is replaced on the same address; the learner and the actors redial
/// it by themselves and training goes on. Sync mode, the harder case: its actors wait for exactly
/// the next version, so a weights broadcast or a chunk lost in the outage must be recovered (the
/// actor re-queries `weights/latest` and re-sends its last chunk).
#[test]
fn training_survives_a_router_restart() {
    let _one = ONE_CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    let mut c = Cluster::new("r", 2);
    let listen = format!("tcp/{}:7447", c.addr("router"));
    let first_router = c.start("router", "router-1", &["router", "--listen", &listen]);
    let learner = c.start_run(1_000 * PER_UPDATE, "max_policy_lag = 0");
    c.wait_for_updates(2, Duration::from_secs(300));
    c.signal(first_router, libc::SIGKILL);
    // Nothing can be trained while no router is there (but the update in progress).
    std::thread::sleep(Duration::from_secs(3));
    let before = c.metrics().len();
    c.start("router", "router-2", &["router", "--listen", &listen]);
    // All three redial the new router (backoff: at most 4 s between tries) and training goes on.
    let t0 = Instant::now();
    while c.router_sessions("router-2", "client") < 2 || c.router_sessions("router-2", "peer") < 1 {
        assert!(t0.elapsed() < Duration::from_secs(60), "not all reconnected to the new router\n{}", c.all_logs());
        std::thread::sleep(Duration::from_millis(200));
    }
    c.wait_for_updates(before + 3, Duration::from_secs(120));
    c.signal(learner, libc::SIGTERM);
    c.wait_ok(learner, "learner", Duration::from_secs(60));
    for i in 1..=2 {
        c.wait_ok(learner + i, &format!("actor-{}", i - 1), Duration::from_secs(30));
    }
    let m = c.metrics();
    assert!(m.windows(2).all(|w| w[1]["version"].as_u64() > w[0]["version"].as_u64()));
}

/// Mutual TLS and the router's access control with the shipped files (`make-certs.sh`,
/// `zenoh/router-acl.json5`, `learner-tls.json5`, `actor-tls.json5`): training runs over TLS; a
/// learner process holding only an actor's certificate (started first, so its weights and
/// `weights/latest` answers would be there for the actors) reaches no actor and gets no rollout;
/// a client without a certificate of the cluster's CA gets no session at all.
#[test]
fn tls_links_and_access_control_keep_a_rogue_learner_out() {
    let _one = ONE_CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    let mut c = Cluster::new("s", 3);
    c.enable_tls();
    let router_toml = c.dir.join("router.toml");
    let acl = c.dir.join("zenoh/router-acl.json5");
    std::fs::write(&router_toml, format!("[zenoh]\nlisten = [\"{}\"]\nconfig_file = {acl:?}\n", c.router_endpoint())).unwrap();
    let router = c.start("router", "router", &["router", "--config", router_toml.to_str().unwrap()]);

    let rogue_cfg = c.config("rogue", "client", "");
    let rogue_run = c.dir.join("rogue-run");
    let rogue = c.start("actor0", "rogue", &["learner", "--config", rogue_cfg.to_str().unwrap(), "--run-dir", rogue_run.to_str().unwrap()]);
    let t0 = Instant::now();
    while c.router_sessions("router", "client") < 1 {
        assert!(t0.elapsed() < Duration::from_secs(60), "the rogue learner never reached the router\n{}", c.all_logs());
        std::thread::sleep(Duration::from_millis(200));
    }
    std::thread::sleep(Duration::from_secs(2)); // its version 0 is published
    let intruder_cfg = c.config("intruder", "client", "");
    let router_endpoint = c.router_endpoint();
    let intruder = c.start(
        "actor1",
        "intruder",
        &["actor", "--config", intruder_cfg.to_str().unwrap(), "--connect", &router_endpoint, "--actor-id", "intruder", "--index", "2"],
    );

    let updates = 4;
    let learner = c.start_run(updates * PER_UPDATE, "");
    // A chunk made under the rogue's weights would be rejected as stale.
    c.finish_run(learner, updates);
    let rogue_metrics = std::fs::read_to_string(rogue_run.join("metrics.jsonl")).unwrap_or_default();
    assert!(rogue_metrics.is_empty(), "rollouts reached the rogue learner:\n{rogue_metrics}");
    assert!(c.processes[rogue].try_wait().unwrap().is_none(), "the rogue learner should still be waiting\n{}", c.all_logs());
    match c.processes[intruder].try_wait().unwrap() {
        None => {}
        Some(status) => assert!(!status.success(), "the intruder ran to success\n{}", c.all_logs()),
    }
    // The learner, the rogue and actor-0 as clients, actor-1 as a peer; never the intruder.
    assert_eq!(c.router_sessions("router", "client"), 3, "{}", c.all_logs());
    assert_eq!(c.router_sessions("router", "peer"), 1, "{}", c.all_logs());
    c.signal(router, libc::SIGTERM);
    c.wait_ok(router, "router", Duration::from_secs(10));
}

/// The deployment files a cluster is set up from agree with each other (no namespaces needed).
#[test]
fn deploy_cluster_files_agree() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("deploy/cluster");
    let read = |name: &str| std::fs::read_to_string(dir.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
    let run_part = |name: &str| {
        let mut t: toml::Table = toml::from_str(&read(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert!(t.remove("zenoh").is_some(), "{name} has no [zenoh] section");
        t
    };
    assert_eq!(run_part("learner.toml"), run_part("actor.toml"), "learner.toml and actor.toml differ outside [zenoh]");
    let configmap = read("k8s/configmap.yaml");
    for name in ["router.toml", "learner.toml", "actor.toml"] {
        let block: String = read(name).lines().map(|l| if l.is_empty() { "\n".to_string() } else { format!("    {l}\n") }).collect();
        assert!(configmap.contains(&format!("  {name}: |\n{block}")), "k8s/configmap.yaml does not hold {name} verbatim");
    }
}
