//! `crowdnav plot RUN_DIR`: learning curves from `metrics.jsonl` as one PNG (episode outcome
//! rates, mean return, policy and value losses against env steps), with the validation success
//! rate of `crowdnav validate` (`validation.jsonl`) when there is one.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use tiny_skia::{Color, Pixmap};

use crate::render::{ALERT, Canvas, GOAL, GRID, INK, PLAN, Rgb, SIGMA, WARN, write_atomic};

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

const W: u32 = 1000;
const H: u32 = 720;

/// One curve: name, x (env steps), y, colour.
pub(crate) type Series<'a> = (&'a str, &'a [f64], &'a [f64], Rgb);

/// A shaded range under a curve (the spread over seeds): x, low, high, colour.
pub(crate) type Band<'a> = (&'a [f64], &'a [f64], &'a [f64], Rgb);

/// Draws one panel with its bands and series into the rectangle `(x, y, w, h)`.
pub(crate) fn panel(cv: &mut Canvas, rect: (f32, f32, f32, f32), title: &str, series: &[Series], bands: &[Band]) {
    let (x0, y0, w, h) = rect;
    let finite = |v: &&f64| v.is_finite();
    let band_ys = bands.iter().flat_map(|(_, lo, hi, _)| lo.iter().chain(hi.iter()).filter(finite).copied());
    let ys: Vec<f64> = series.iter().flat_map(|(_, _, s, _)| s.iter().filter(finite).copied()).chain(band_ys).collect();
    let (mut lo, mut hi) = ys.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    if !lo.is_finite() {
        (lo, hi) = (0.0, 1.0);
    }
    if hi - lo < 1e-9 {
        hi = lo + 1.0;
    }
    let all_x = series.iter().flat_map(|(_, xs, _, _)| xs.iter().copied());
    let (xl, xh) = all_x.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| (a.min(x), b.max(x)));
    let (xl, xh) = if xl.is_finite() { (xl, xh.max(xl + 1.0)) } else { (0.0, 1.0) };
    let (px0, py0, pw, ph) = (x0 + 70.0, y0 + 30.0, w - 90.0, h - 60.0);
    cv.fill_rect(px0, py0, pw, 1.0, GRID);
    cv.fill_rect(px0, py0 + ph, pw, 1.0, INK);
    cv.fill_rect(px0, py0, 1.0, ph, INK);
    cv.text(x0 as i32 + 8, y0 as i32 + 6, title, 2, INK);
    cv.text(x0 as i32 + 4, py0 as i32 - 4, &format!("{hi:.3}"), 1, INK);
    cv.text(x0 as i32 + 4, (py0 + ph) as i32 - 8, &format!("{lo:.3}"), 1, INK);
    cv.text(px0 as i32, (py0 + ph) as i32 + 8, &format!("{xl:.0}"), 1, INK);
    let right = format!("{xh:.0} env steps");
    cv.text((px0 + pw) as i32 - 8 * right.len() as i32, (py0 + ph) as i32 + 8, &right, 1, INK);
    let to_px = |x: f64, y: f64| (px0 + pw * ((x - xl) / (xh - xl)) as f32, py0 + ph * (1.0 - ((y - lo) / (hi - lo)) as f32));
    for (xs, low, high, c) in bands {
        let ok: Vec<usize> = (0..xs.len()).filter(|&i| low[i].is_finite() && high[i].is_finite()).collect();
        if ok.len() >= 2 {
            let mut pts: Vec<(f32, f32)> = ok.iter().map(|&i| to_px(xs[i], high[i])).collect();
            pts.extend(ok.iter().rev().map(|&i| to_px(xs[i], low[i])));
            cv.fill_polygon(&pts, *c, 0.2);
        }
    }
    let mut lx = px0 as i32 + 10;
    for (name, xs, s, c) in series {
        let pts: Vec<(f32, f32)> = xs.iter().zip(s.iter()).filter(|(_, y)| y.is_finite()).map(|(&x, &y)| to_px(x, y)).collect();
        cv.polyline(&pts, *c, 1.0, 2.0, None);
        if pts.len() == 1 {
            cv.fill_circle(pts[0], 3.0, *c, 1.0);
        }
        cv.text(lx, py0 as i32 + 6, name, 1, *c);
        lx += 8 * name.len() as i32 + 16;
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let c = read(&args.run_dir.join("metrics.jsonl"))?;
    let val = crate::validate::read_rows(&args.run_dir)?;
    let val_x: Vec<f64> = val.iter().map(|r| r.env_steps as f64).collect();
    let val_success: Vec<f64> = val.iter().map(|r| r.success_rate).collect();
    let mut cv = Canvas { pm: Pixmap::new(W, H).expect("non-zero size"), k: 1.0 };
    cv.pm.fill(Color::WHITE);
    let (hw, hh) = (W as f32 / 2.0, H as f32 / 2.0);
    let mut outcomes: Vec<Series> =
        vec![("success", &c.steps, &c.success, GOAL), ("collision", &c.steps, &c.collision, ALERT), ("timeout", &c.steps, &c.timeout, WARN)];
    if !val.is_empty() {
        outcomes.push(("validation success", &val_x, &val_success, INK));
    }
    panel(&mut cv, (0.0, 0.0, hw, hh), "episode outcomes (last 100)", &outcomes, &[]);
    panel(&mut cv, (hw, 0.0, hw, hh), "mean episode return", &[("return", &c.steps, &c.ret, SIGMA)], &[]);
    panel(&mut cv, (0.0, hh, hw, hh), "policy loss", &[("L_pi", &c.steps, &c.policy_loss, PLAN)], &[]);
    panel(&mut cv, (hw, hh, hw, hh), "value loss", &[("L_V", &c.steps, &c.value_loss, INK)], &[]);
    let out = args.out.unwrap_or_else(|| args.run_dir.join("learning_curves.png"));
    let png = cv.pm.encode_png().context("PNG encoding failed")?;
    write_atomic(&out, |f| Ok(f.write_all(&png)?))?;
    println!("wrote {} ({} updates, {} env steps)", out.display(), c.steps.len(), c.steps.last().copied().unwrap_or(0.0));
    Ok(())
}
