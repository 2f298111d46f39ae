//! `crowdnav plot RUN_DIR`: learning curves from `metrics.jsonl` as one PNG (episode outcome
//! rates, mean return, policy and value losses against env steps), with the validation success
//! rate of `crowdnav validate` (`validation.jsonl`) when there is one.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;

use crate::chart::{LegendAt, Line, Panel, panels_png};
use crate::output::write_atomic;
use crate::palette::{ALERT, GOAL, INK, PLAN, SIGMA, WARN};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// A run directory (holding metrics.jsonl).
    run_dir: PathBuf,
    /// Output PNG (default: RUN_DIR/learning_curves.png).
    #[arg(long, value_name = "FILE.png")]
    out: Option<PathBuf>,
}

/// The series of one metrics file.
#[derive(Debug, Default)]
struct Curves {
    steps: Vec<f64>,
    success: Vec<f64>,
    collision: Vec<f64>,
    timeout: Vec<f64>,
    ret: Vec<f64>,
    policy_loss: Vec<f64>,
    value_loss: Vec<f64>,
}

fn read(path: &Path) -> anyhow::Result<Curves> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut c = Curves::default();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let v: serde_json::Value = serde_json::from_str(line).with_context(|| format!("{}:{}: not JSON", path.display(), i + 1))?;
        let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
        c.steps.push(f("env_steps"));
        c.success.push(f("success_rate"));
        c.collision.push(f("collision_rate"));
        c.timeout.push(f("timeout_rate"));
        c.ret.push(f("mean_return"));
        c.policy_loss.push(f("policy_loss"));
        c.value_loss.push(f("value_loss"));
    }
    anyhow::ensure!(!c.steps.is_empty(), "{}: no metrics yet", path.display());
    Ok(c)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let c = read(&args.run_dir.join("metrics.jsonl"))?;
    let val = crate::validate::read_rows(&args.run_dir)?;
    let val_x: Vec<f64> = val.iter().map(|r| r.env_steps as f64).collect();
    let val_success: Vec<f64> = val.iter().map(|r| r.success_rate).collect();
    let line = |name, xs, ys, colour| Line { name, xs, ys, colour };
    let mut outcomes =
        vec![line("success", &c.steps, &c.success, GOAL), line("collision", &c.steps, &c.collision, ALERT), line("time-out", &c.steps, &c.timeout, WARN)];
    if !val.is_empty() {
        outcomes.push(line("validation success", &val_x, &val_success, INK));
    }
    let panel = |title, y_label, lines, y_range, legend| Panel { title, x_label: "env steps", y_label, lines, bands: vec![], y_range, legend };
    let png = panels_png(
        (1200, 860),
        2,
        &[
            panel("episode outcomes (last 100 training episodes)", "rate", outcomes, Some((0.0, 1.0)), LegendAt::MiddleRight),
            panel("mean episode return", "return", vec![line("", &c.steps, &c.ret, SIGMA)], None, LegendAt::LowerRight),
            panel("policy loss", "L_π", vec![line("", &c.steps, &c.policy_loss, PLAN)], None, LegendAt::UpperRight),
            panel("value loss", "L_V", vec![line("", &c.steps, &c.value_loss, INK)], None, LegendAt::UpperRight),
        ],
    )?;
    let out = args.out.unwrap_or_else(|| args.run_dir.join("learning_curves.png"));
    write_atomic(&out, |f| Ok(f.write_all(&png)?))?;
    println!("wrote {} ({} updates, {} env steps)", out.display(), c.steps.len(), c.steps.last().copied().unwrap_or(0.0));
    Ok(())
}
