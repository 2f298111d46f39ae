//! The `crowdnav` binary as a user runs it: JSON contracts other tools rely on, the published
//! Human-Driver row, and clear errors for bad input.

use std::os::unix::process::ExitStatusExt;
use std::path::PathBuf;
use std::process::{Command, Output, Stdio};
use std::time::Duration;

fn data_dir() -> PathBuf {
    std::env::var_os("CROWDNAV_DATA_DIR").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"))
}

fn crowdnav(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_crowdnav")).args(args).env("CROWDNAV_DATA_DIR", data_dir()).env("CROWDNAV_LOG", "warn").output().expect("the binary runs")
}

fn ok_json(args: &[&str]) -> serde_json::Value {
    let out = crowdnav(args);
    assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{args:?}: not JSON ({e})"))
}

fn fails_with(args: &[&str], needle: &str) {
    let out = crowdnav(args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{args:?} should fail");
    assert!(err.contains(needle), "{args:?}: stderr does not mention `{needle}`:\n{err}");
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("crowdnav-cli-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn scenarios_json_lists_the_authors_splits_and_exclusions() {
    let all = ok_json(&["scenarios", "--format", "json"]);
    let all = all.as_array().unwrap();
    assert_eq!(all.len(), 301);
    let count = |s: &str| all.iter().filter(|e| e["split"] == s).count();
    assert_eq!((count("validation"), count("train"), count("test")), (48, 195, 58));
    let first_test = all.iter().find(|e| e["split"] == "test").unwrap();
    assert_eq!(first_test["id"], 248);
    assert_eq!(first_test["vehicle_id"], 1364);
    assert_eq!(first_test["length_frames"], 34);
    assert_eq!(first_test["time_limit_s"], (34.0 + 25.0) * 0.5);
    let excluded = ok_json(&["scenarios", "--excluded", "--format", "json"]);
    let excluded = excluded.as_array().unwrap();
    assert_eq!(excluded.len(), 30);
    assert!(excluded.iter().all(|e| e["reason"].as_str().is_some_and(|r| !r.is_empty())));
    let test = ok_json(&["scenarios", "--split", "test", "--format", "json"]);
    assert_eq!(test.as_array().unwrap().len(), 58);
}

#[test]
fn eval_human_driver_prints_the_published_row_and_the_episodes_csv() {
    let dir = temp_dir("eval");
    let csv = dir.join("episodes.csv");
    let s = ok_json(&["eval", "--planner", "human-driver", "--split", "test", "--format", "json", "--episodes-csv", csv.to_str().unwrap()]);
    assert_eq!(s["planner"], "human-driver");
    assert_eq!(s["split"], "test");
    assert_eq!(s["episodes"], 58);
    assert_eq!(s["success_rate"], 1.0);
    assert_eq!(s["collision_rate"], 0.0);
    assert_eq!(s["timeout_rate"], 0.0);
    let two = |k: &str| format!("{:.2}±{:.2}", s[k]["mean"].as_f64().unwrap(), s[k]["std"].as_f64().unwrap());
    assert_eq!(two("nav_time_s"), "16.10±5.57");
    assert_eq!(two("path_length_m"), "45.83±6.59");
    assert_eq!(two("intrusion_ratio_pct"), "2.54±3.93");
    assert_eq!(two("intrusion_min_dist_m"), "0.62±0.29");
    assert_eq!(two("intrusion_speed_mps"), "2.07±1.66");
    assert!(s["step_compute_time_s"]["mean"].as_f64().unwrap() > 0.0);
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        "scenario,outcome,steps,nav_time_s,path_length_m,intrusion_steps,intrusion_ratio_pct,min_intrusion_dist_m,speed_at_min_intrusion_mps,episode_reward,start_speed_mps"
    );
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 58);
    assert_eq!(rows[0][0], "248");
    assert_eq!(rows[0][1], "success");
    assert_eq!(rows[0][2], "28");
    // Scenario 248 has one intrusion step in 28: 3.57 %.
    assert_eq!(rows[0][5], "1");
    assert!(rows[0][6].starts_with("3.57"));
    // The last column's mean is the summary's start speed: the driver's first 5 s.
    let start: Vec<f64> = rows.iter().map(|r| r[10].parse().unwrap()).collect();
    let mean = start.iter().sum::<f64>() / 58.0;
    assert!((mean - s["start_speed_mps"]["mean"].as_f64().unwrap()).abs() < 1e-5, "{mean} against {}", s["start_speed_mps"]);
    assert!(start.iter().all(|&v| v > 0.0 && v < 10.0), "{start:?}");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn eval_table_and_goal_seek_work() {
    let out = crowdnav(&["eval", "--planner", "goal-seek", "--speed-fraction", "0.8", "--split", "test"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("goal-seek") && text.contains("0.55") && text.contains("13.81±3.96"), "{text}");
    let s = ok_json(&["eval", "--planner", "goal-seek", "--prediction", "truth", "--split", "validation", "--format", "json"]);
    assert_eq!(s["episodes"], 48);
}

#[test]
fn bad_config_names_the_field_and_the_allowed_values() {
    let dir = temp_dir("config");
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "[env]\nprediction = \"oracle\"\n").unwrap();
    fails_with(&["eval", "--planner", "goal-seek", "--config", bad.to_str().unwrap()], "unknown variant `oracle`");
    std::fs::write(&bad, "[env.robot]\nv_max = 3.0\n").unwrap();
    fails_with(&["eval", "--planner", "goal-seek", "--config", bad.to_str().unwrap()], "v_max");
    std::fs::write(&bad, "[env]\ntime_step = 0.25\n").unwrap();
    fails_with(&["eval", "--planner", "goal-seek", "--config", bad.to_str().unwrap()], "env.time_step");
    std::fs::write(&bad, "[run]\nintegrity = \"md5\"\n").unwrap();
    fails_with(&["eval", "--planner", "goal-seek", "--config", bad.to_str().unwrap()], "unknown variant `md5`, expected `sha256` or `blake3`");
    fails_with(&["bench", "ingest", "--integrity", "md5"], "allowed values: sha256, blake3");
    std::fs::write(&bad, "[learner]\nmax_chunk_bytes = 100000000\n").unwrap();
    fails_with(
        &["eval", "--planner", "goal-seek", "--config", bad.to_str().unwrap()],
        "`zenoh.max_message_bytes` (68157440) must exceed `learner.max_chunk_bytes`",
    );
    std::fs::write(&bad, "[learner]\nstall_warn_s = 0\n").unwrap();
    fails_with(&["eval", "--planner", "goal-seek", "--config", bad.to_str().unwrap()], "learner.stall_warn_s");
    fails_with(&["eval", "--planner", "goal-seek", "--speed-fraction", "3"], "--speed-fraction");
    fails_with(&["eval", "--planner", "teleport"], "invalid value 'teleport'");
    fails_with(&["eval", "--planner", "goal-seek", "--fused-linear-pairs"], "--fused-linear-pairs changes how `--planner policy` computes");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn malformed_dataset_is_reported_with_file_and_line() {
    let dir = temp_dir("csv");
    std::fs::write(
        dir.join("hbs.csv"),
        "frame_id,agent_id,pos_x,pos_y,label,scene_id,timestamp,vel_x,vel_y\n0,1,1.0,2.0,ped,0,0.0,0,0\n1,1,oops,2.0,ped,0,0.5,0,0\n",
    )
    .unwrap();
    let d = dir.to_str().unwrap();
    fails_with(&["--data", d, "scenarios"], "hbs.csv:3: column `pos_x`: `oops` is not a finite number");
    fails_with(&["--data", "/nonexistent/dir", "scenarios"], "--data /nonexistent/dir: no hbs.csv there");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn data_path_verifies_the_checksum() {
    let out = crowdnav(&["data", "path"]);
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).trim().ends_with("hbs.csv"));
    assert!(String::from_utf8_lossy(&out.stderr).contains("sha256 ok"));
}

#[test]
fn bench_env_prints_json() {
    let b = ok_json(&["bench", "env", "--steps", "3000", "--envs", "8", "--threads", "2", "--format", "json"]);
    assert_eq!(b["threads"], 2);
    assert_eq!(b["observation_width"], 2);
    assert!(b["steps_per_s"].as_f64().unwrap() > 0.0);
    assert!(b["single_env"]["steps_per_s"].as_f64().unwrap() > 0.0);
}

#[test]
fn bench_policy_times_both_ways_of_acting_and_they_drive_alike() {
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/deploy/configs/quick_uaw_pcg_pred_ego_fast.toml");
    let b = ok_json(&["bench", "policy", "--config", config, "--network", "fast", "--episodes", "2", "--format", "json"]);
    let r = &b[0];
    assert_eq!((r["network"].as_str(), r["observation_width"].as_u64(), r["episodes"].as_u64()), (Some("fast"), Some(42), Some(2)));
    assert_eq!(r["predictor"], "crowdnav-uaw-pcg");
    let t = r["timings"].as_array().unwrap();
    assert_eq!(t.iter().map(|t| t["fused_linear_pairs"].as_bool().unwrap()).collect::<Vec<_>>(), [false, true]);
    assert!(t.iter().all(|t| t["decisions"].as_u64().unwrap() > 0 && t["mean_ms"].as_f64().unwrap() > 0.0));
    assert_eq!(r["same_outcomes"], true);
}

#[test]
fn every_command_has_help() {
    for args in [
        vec!["--help"],
        vec!["scenarios", "--help"],
        vec!["eval", "--help"],
        vec!["render", "--help"],
        vec!["bench", "env", "--help"],
        vec!["data", "fetch", "--help"],
        vec!["checkpoints", "--help"],
        vec!["checkpoint", "list", "--help"],
        vec!["checkpoint", "pull", "--help"],
        vec!["status", "--help"],
        vec!["replay", "--help"],
        vec!["router", "--help"],
        vec!["bench", "ingest", "--help"],
        vec!["bench", "policy", "--help"],
        vec!["policies", "--help"],
        vec!["experiment", "ship", "--help"],
    ] {
        let out = crowdnav(&args);
        assert!(out.status.success(), "{args:?}");
        assert!(String::from_utf8_lossy(&out.stdout).contains("Usage"), "{args:?}");
    }
}

#[test]
fn eval_goal_seek_with_the_inferred_uaw_pcg_predictor() {
    // Goal-seek ignores pedestrians: the trajectories (and so the Table III row) are those of the
    // no-prediction env (spec §13: success 0.55); only the rewards see the predictor. Naming a
    // predictor is enough to have it used.
    let s = ok_json(&["eval", "--planner", "goal-seek", "--predictor", "uaw-pcg", "--dropout", "seeded", "--split", "test", "--format", "json"]);
    assert_eq!(s["episodes"], 58);
    assert_eq!(format!("{:.2}", s["success_rate"].as_f64().unwrap()), "0.55");
    assert_eq!(s["prediction"], "inferred");
    assert_eq!(s["predictor"], "uaw-pcg");
    assert_eq!(s["uncertainty_aware"], true);
    assert_eq!(s["dropout"], "seeded");
}

#[test]
fn predictor_eval_reproduces_the_dropout_off_table_ii_row() {
    let m = ok_json(&["predictor", "eval", "--pretrained", "uaw-pcg", "--dropout", "off", "--format", "json"]);
    assert_eq!(m["windows"], 1081);
    let ade = m["ade"].as_f64().unwrap();
    let fde = m["fde"].as_f64().unwrap();
    assert!((ade - 1.1909).abs() < 1e-3, "ADE {ade}");
    assert!((fde - 2.0738).abs() < 1e-3, "FDE {fde}");
}

#[test]
fn bad_predictor_choices_are_refused_clearly() {
    fails_with(
        &["eval", "--planner", "goal-seek", "--prediction", "inferred", "--predictor", "nope"],
        "uaw-pcg, pcg-itsc2023 (alias pcg), crowdnav-uaw-pcg, crowdnav-pcg",
    );
    fails_with(&["eval", "--planner", "goal-seek", "--prediction", "truth", "--predictor", "uaw-pcg"], "--prediction inferred");
    fails_with(&["eval", "--planner", "policy", "--pretrained", "nope"], "no such policy; this build ships");
    fails_with(&["eval", "--planner", "goal-seek", "--pretrained", "drl-uaw-pcg"], "not of `--planner goal-seek`");
    fails_with(&["eval", "--planner", "policy"], "--pretrained NAME");
    fails_with(&["eval", "--planner", "human-driver", "--prediction", "inferred"], "drop --prediction");
    fails_with(&["eval", "--planner", "goal-seek", "--prediction", "inferred", "--dropout", "sometimes"], "invalid value 'sometimes'");
}

#[test]
fn predictor_commands_have_help() {
    for args in [vec!["predictor", "--help"], vec!["predictor", "train", "--help"], vec!["predictor", "eval", "--help"], vec!["bench", "predictor", "--help"]] {
        let out = crowdnav(&args);
        assert!(out.status.success(), "{args:?}");
        assert!(String::from_utf8_lossy(&out.stdout).contains("Usage"), "{args:?}");
    }
}

/// Where memory locking is limited (no `CAP_IPC_LOCK`, `ulimit -l` of 8 MiB) zenoh shared memory is
/// off, with one line that says why, and the weights still reach every receiver, over TCP.
#[test]
fn shared_memory_is_off_where_memory_locking_is_limited_and_weights_still_arrive() {
    let bin = env!("CARGO_BIN_EXE_crowdnav");
    let bench = ["bench", "ingest", "--integrity", "blake3", "--actors", "1", "--seconds", "0.2", "--receivers", "2", "--rounds", "1", "--format", "json"];
    // Root keeps CAP_IPC_LOCK across exec unless it leaves the bounding set.
    // SAFETY: geteuid has no preconditions.
    let mut argv: Vec<&str> = if unsafe { libc::geteuid() } == 0 { vec!["setpriv", "--bounding-set=-ipc_lock", "--"] } else { vec![] };
    argv.extend(["prlimit", "--memlock=8388608:8388608", "--", bin]);
    argv.extend(bench);
    let out = Command::new(argv[0])
        .args(&argv[1..])
        .env("CROWDNAV_DATA_DIR", data_dir())
        .env("CROWDNAV_LOG", "info")
        .output()
        .expect("setpriv and prlimit (util-linux) run");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{argv:?}: {err}");
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["weights"]["pieces"], 39, "the paper network in 256 KiB pieces");
    assert_eq!(r["weights"]["shared_pieces"], 0, "no piece in shared memory");
    assert_eq!(err.matches("zenoh shared memory off").count(), 1, "said once:\n{err}");
    assert!(err.contains("CAP_IPC_LOCK"), "{err}");
}

/// Width and height from a PNG's IHDR.
fn png_size(path: &std::path::Path) -> (u32, u32) {
    let b = std::fs::read(path).unwrap();
    assert_eq!(&b[1..4], b"PNG", "{}", path.display());
    (u32::from_be_bytes(b[16..20].try_into().unwrap()), u32::from_be_bytes(b[20..24].try_into().unwrap()))
}

#[test]
fn render_draws_a_shipped_policy_as_a_frame_strip() {
    let dir = temp_dir("strip");
    let (one, strip) = (dir.join("one.png"), dir.join("strip.png"));
    let base = ["render", "--scenario", "295", "--planner", "policy", "--pretrained", "drl-uaw-pcg-ours", "--size", "200", "--out"];
    let ok = |extra: &[&str]| {
        let out = crowdnav(&[&base[..], extra].concat());
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    ok(&[one.to_str().unwrap()]);
    let said = ok(&[strip.to_str().unwrap(), "--strip", "4"]);
    let ((w, h), (sw, sh)) = (png_size(&one), png_size(&strip));
    assert_eq!((sw, sh), (4 * w, h), "{said}");
    assert!(said.contains("steps [0, "), "{said}");
    fails_with(&[&base[..], &[dir.join("s.gif").to_str().unwrap(), "--strip", "4"]].concat(), "--strip draw a .png");
}

#[test]
fn policies_lists_every_shipped_policy_with_its_provenance() {
    let v = ok_json(&["policies", "--format", "json"]);
    let p = &v["drl-uaw-pcg-ours"];
    assert_eq!(p["experiment"], "table3");
    assert!(p["seeds"].as_array().unwrap().contains(&p["seed"]), "{p}");
    assert_eq!(p["validation"]["episodes"], 48);
    assert_eq!(p["test"]["episodes"], 58);
}

#[test]
fn train_and_eval_settings_reach_the_config_and_are_checked_by_field() {
    let run = temp_dir("settings").join("run");
    let train = ["train", "--config", "deploy/local.toml", "--steps", "1", "--run-dir", run.to_str().unwrap(), "--set"];
    fails_with(&[&train[..], &["run.actors=0"]].concat(), "[run].actors must be at least 1");
    fails_with(&[&train[..], &["env.random_start_heading=5"]].concat(), "`env.random_start_heading`: 5, but it is a probability");
    fails_with(&[&train[..], &["ppo.no_such_field=1"]].concat(), "unknown field `no_such_field`");
    fails_with(&[&train[..], &["seed"]].concat(), "expected KEY=VALUE");
    assert!(!run.exists(), "a refused setting started the run");
    let eval = ["eval", "--planner", "goal-seek", "--split", "validation", "--set", "env.reward.success_reward=fast"];
    fails_with(&eval, "success_reward");
}

#[test]
fn a_short_or_empty_shared_key_is_refused_before_anything_starts() {
    for key in ["", "0123456789"] {
        let out = Command::new(env!("CARGO_BIN_EXE_crowdnav"))
            .args(["train", "--config", "deploy/local.toml", "--steps", "1", "--run-dir"])
            .arg(temp_dir("short-key").join("run"))
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .env("CROWDNAV_DATA_DIR", data_dir())
            .env("CROWDNAV_HMAC_KEY", key)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(&format!("CROWDNAV_HMAC_KEY holds {} bytes", key.len())), "{err}");
    }
}

#[test]
fn a_truncated_recording_is_refused_unless_a_different_file_is_asked_for() {
    // Cut at a line boundary it still parses: only the checksum tells.
    let dir = temp_dir("truncated");
    let text = std::fs::read_to_string(data_dir().join("hbs.csv")).unwrap();
    let cut: String = text.split_inclusive('\n').take(42_000).collect();
    std::fs::write(dir.join("hbs.csv"), cut).unwrap();
    let d = dir.to_str().unwrap();
    fails_with(&["--data", d, "scenarios"], "is not the published recording's");
    let out =
        Command::new(env!("CARGO_BIN_EXE_crowdnav")).args(["--data", d, "scenarios", "--format", "json"]).env("CROWDNAV_OTHER_DATA", "1").output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("loaded without its checksum") && err.contains("(the published recording gives 301)"), "{err}");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn predictor_render_draws_two_models_on_a_test_window() {
    let dir = temp_dir("predictor-render");
    let out = dir.join("w.png");
    let o = crowdnav(&["predictor", "render", "--window", "8", "--dropout", "seeded", "--size", "400", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("test window 8, 8 pedestrians"));
    let (w, h) = png_size(&out);
    assert!(w > 400 && h > 400, "{w}×{h}");
    fails_with(&["predictor", "render", "--window", "99999", "--out", out.to_str().unwrap()], "the test split has windows 0..1081");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn a_router_survives_sigpipe_and_a_printing_command_dies_of_it_quietly() {
    // A peer that closes its socket while the process writes to it raises SIGPIPE: a serving
    // process must lose that link, not its life.
    let mut router = Command::new(env!("CARGO_BIN_EXE_crowdnav"))
        .args(["router", "--listen", "tcp/127.0.0.1:0"])
        .env("CROWDNAV_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let pid = router.id() as libc::pid_t;
    let signal = |sig: libc::c_int| {
        // SAFETY: kill(2) on a child we spawned and have not reaped.
        unsafe { libc::kill(pid, sig) };
    };
    signal(libc::SIGPIPE);
    std::thread::sleep(Duration::from_millis(500));
    let exited = router.try_wait().unwrap();
    signal(libc::SIGTERM);
    let _ = router.wait();
    assert!(exited.is_none(), "the router exited after SIGPIPE: {exited:?}");

    // `crowdnav scenarios | head`: the reader goes away, the printer ends by SIGPIPE, no panic.
    let mut printer = Command::new(env!("CARGO_BIN_EXE_crowdnav"))
        .args(["scenarios"])
        .env("CROWDNAV_DATA_DIR", data_dir())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(printer.stdout.take());
    let out = printer.wait_with_output().unwrap();
    assert_eq!(out.status.signal(), Some(libc::SIGPIPE), "{:?}: {}", out.status, String::from_utf8_lossy(&out.stderr));
    assert!(!String::from_utf8_lossy(&out.stderr).contains("panicked"));
}
