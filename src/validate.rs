//! `crowdnav validate RUN_DIR`: the deterministic policy of every checkpoint of a run on a
//! held-out split, one JSON line per checkpoint in `RUN_DIR/validation.jsonl` (what `crowdnav plot`
//! draws next to the training outcomes). Training episodes use the stochastic policy on the train
//! scenarios; this is the number to select a checkpoint by.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;
use crowdnav_env::{MetricOptions, Summary};

use crate::eval::{Built, PlannerArgs};
use crate::output::Format;
use crate::scenarios::SplitArg;

/// The file the rows go to, inside the run directory.
pub const FILE: &str = "validation.jsonl";

#[derive(clap::Args, Debug)]
pub struct Args {
    /// A run directory (holding checkpoints/).
    run_dir: PathBuf,
    /// The split to evaluate on (not the test split: that is for the final report).
    #[arg(long, value_enum, default_value_t = SplitArg::Validation)]
    split: SplitArg,
    /// Evaluate only every K-th checkpoint (by version order), plus the newest (not with --follow).
    #[arg(long, default_value_t = 1, value_name = "K")]
    every: usize,
    /// Keep watching for new checkpoints (every 15 s) until Ctrl-C.
    #[arg(long)]
    follow: bool,
    /// Also print each row: a table line, or the JSON object.
    #[arg(long, value_enum, default_value_t)]
    format: Format,
}

/// One row of `validation.jsonl`.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
pub struct Row {
    pub version: u64,
    pub env_steps: u64,
    pub split: String,
    pub episodes: usize,
    pub success_rate: f64,
    pub collision_rate: f64,
    pub timeout_rate: f64,
    /// Mean over successful episodes: none without one.
    pub nav_time_s: Option<f64>,
    pub intrusion_ratio_pct: Option<f64>,
    /// Mean over all episodes of [`crowdnav_env::EpisodeRecord::start_speed_mps`], m/s: near
    /// v_max (4.17) in a run that rushes (docs/results.md, "How the runs fail"). None in rows written
    /// before it.
    #[serde(default)]
    pub start_speed_mps: Option<f64>,
}

/// How `select` picks one checkpoint of a run, in words (the README and every selection record
/// say it).
pub const SELECTION_RULE: &str = "highest validation success averaged over the checkpoint and its neighbours by version \
(window 3, fewer at the ends); ties: higher own validation success, then lower own validation collision rate, then the later version";

/// The checkpoint to report for a run, chosen on `split` rows only (never the test split).
///
/// 48 validation episodes move the rate in steps of 0.021 and saturate at 1.00, so the raw
/// maximum picks among ties or a lucky spike; the window prefers a checkpoint whose
/// neighbours are good too, and the later version wins what is left (lower learning rate).
pub fn select<'a>(rows: &'a [Row], split: &str) -> Option<(&'a Row, f64)> {
    let mut rows: Vec<&Row> = rows.iter().filter(|r| r.split == split).collect();
    rows.sort_by_key(|r| r.version);
    rows.dedup_by_key(|r| r.version);
    let smoothed = |i: usize| {
        let w = &rows[i.saturating_sub(1)..(i + 2).min(rows.len())];
        w.iter().map(|r| r.success_rate).sum::<f64>() / w.len() as f64
    };
    let key = |i: usize| (smoothed(i), rows[i].success_rate, -rows[i].collision_rate, rows[i].version);
    (0..rows.len()).max_by(|&a, &b| key(a).partial_cmp(&key(b)).unwrap_or(std::cmp::Ordering::Equal)).map(|i| (rows[i], smoothed(i)))
}

/// The rows already in `RUN_DIR/validation.jsonl` (none if it does not exist).
pub fn read_rows(run_dir: &Path) -> anyhow::Result<Vec<Row>> {
    let path = run_dir.join(FILE);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(vec![]),
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
    };
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| serde_json::from_str(l).with_context(|| format!("{}:{}: not a validation row", path.display(), i + 1)))
        .collect()
}

fn evaluate(dir: &Path, split: SplitArg, data: Option<&Path>) -> anyhow::Result<Summary> {
    let Built { mut env, mut planner, .. } = PlannerArgs::policy(dir).build(data, split)?;
    let records = crowdnav_env::evaluate(&mut env, planner.as_mut(), |_| {});
    Ok(Summary::new("policy", split.name(), &records, env.config().time_step, MetricOptions::default()))
}

/// Evaluates the checkpoints not yet in the file; returns how many it added.
fn pass(args: &Args, data: Option<&Path>) -> anyhow::Result<usize> {
    let every = args.every.max(1);
    // The newest joins only in a one-off pass: when following, every checkpoint is the newest
    // once, and `--every` would mean nothing.
    let pick = |k: usize, n: usize| k.is_multiple_of(every) || (k + 1 == n && !args.follow);
    validate_run(&args.run_dir, args.split, pick, Some(args.format), data)
}

/// Appends a row for every checkpoint of `run_dir` that `pick(index, count)` takes and the file
/// does not hold yet, printing each as `print` says (`None`: not at all); returns how many it added.
pub fn validate_run(run_dir: &Path, split: SplitArg, pick: impl Fn(usize, usize) -> bool, print: Option<Format>, data: Option<&Path>) -> anyhow::Result<usize> {
    let done: std::collections::HashSet<(u64, String)> = read_rows(run_dir)?.into_iter().map(|r| (r.version, r.split)).collect();
    let all = crowdnav_checkpoint::list(&run_dir.join("checkpoints"))?;
    let n = all.len();
    let mut added = 0;
    for (k, (dir, manifest)) in all.into_iter().enumerate() {
        let version = manifest.counters.version;
        if !pick(k, n) || done.contains(&(version, split.name().to_string())) {
            continue;
        }
        let s = evaluate(&dir, split, data).with_context(|| format!("evaluating {}", dir.display()))?;
        let row = Row {
            version,
            env_steps: manifest.counters.env_steps,
            split: s.split.clone(),
            episodes: s.episodes,
            success_rate: s.success_rate,
            collision_rate: s.collision_rate,
            timeout_rate: s.timeout_rate,
            nav_time_s: Some(s.nav_time_s.mean).filter(|v| v.is_finite()),
            intrusion_ratio_pct: Some(s.intrusion_ratio_pct.mean).filter(|v| v.is_finite()),
            start_speed_mps: Some(s.start_speed_mps.mean).filter(|v| v.is_finite()),
        };
        let line = serde_json::to_string(&row)?;
        let path = run_dir.join(FILE);
        let mut f = std::fs::OpenOptions::new().create(true).append(true).open(&path).with_context(|| format!("cannot open {}", path.display()))?;
        writeln!(f, "{line}")?;
        match print {
            None => {}
            Some(Format::Json) => println!("{line}"),
            Some(Format::Table) => println!(
                "version {:>6}  env steps {:>9}  {} success {:.2} collision {:.2} timeout {:.2}",
                row.version, row.env_steps, row.split, row.success_rate, row.collision_rate, row.timeout_rate
            ),
        }
        added += 1;
    }
    Ok(added)
}

pub fn run(args: Args, data: Option<&Path>) -> anyhow::Result<()> {
    anyhow::ensure!(args.run_dir.is_dir(), "{}: not a run directory", args.run_dir.display());
    loop {
        let added = pass(&args, data)?;
        if !args.follow {
            if added == 0 {
                eprintln!("nothing new to evaluate in {}", args.run_dir.display());
            }
            if let Some((row, window)) = select(&read_rows(&args.run_dir)?, args.split.name()) {
                tracing::info!(
                    "the selection rule chooses version {} ({} success {:.3}, window mean {window:.3}): {}",
                    row.version,
                    row.split,
                    row.success_rate,
                    SELECTION_RULE
                );
            }
            return Ok(());
        }
        std::thread::sleep(Duration::from_secs(15));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(version: u64, success: f64, collision: f64) -> Row {
        Row {
            version,
            env_steps: version * 960,
            split: "validation".into(),
            episodes: 48,
            success_rate: success,
            collision_rate: collision,
            timeout_rate: 1.0 - success - collision,
            nav_time_s: None,
            intrusion_ratio_pct: None,
            start_speed_mps: None,
        }
    }

    #[test]
    fn a_lone_spike_loses_to_a_good_neighbourhood() {
        let rows = [row(50, 0.6, 0.4), row(100, 1.0, 0.0), row(150, 0.6, 0.4), row(200, 0.9, 0.1), row(250, 0.94, 0.06), row(300, 0.8, 0.2)];
        let (chosen, smoothed) = select(&rows, "validation").unwrap();
        assert_eq!(chosen.version, 250);
        assert!((smoothed - 2.64 / 3.0).abs() < 1e-12);
        // An end has one neighbour: its window is two checkpoints.
        let rows = [row(50, 0.5, 0.5), row(100, 0.9, 0.1), row(150, 0.96, 0.04)];
        let (chosen, smoothed) = select(&rows, "validation").unwrap();
        assert_eq!(chosen.version, 150);
        assert!((smoothed - 0.93).abs() < 1e-12);
    }

    #[test]
    fn ties_go_to_fewer_collisions_then_to_the_later_version() {
        // Saturated: every window averages 1.0 but the ends (two rows each).
        let rows = [row(50, 1.0, 0.0), row(100, 1.0, 0.0), row(150, 1.0, 0.0), row(200, 1.0, 0.0)];
        assert_eq!(select(&rows, "validation").unwrap().0.version, 200);
        // Same smoothed and own success: the one with fewer collisions (the rest time out).
        let rows = [row(50, 0.9, 0.1), row(100, 0.9, 0.0), row(150, 0.9, 0.1)];
        assert_eq!(select(&rows, "validation").unwrap().0.version, 100);
    }

    #[test]
    fn only_rows_of_the_named_split_count() {
        let mut test = row(100, 1.0, 0.0);
        test.split = "test".into();
        let rows = [row(50, 0.5, 0.5), test];
        assert_eq!(select(&rows, "validation").unwrap().0.version, 50);
        assert!(select(&rows, "train").is_none());
    }
}
