//! `crowdnav predictor render`: the paper's predictor figure — PCG against UAW-PCG on one test
//! window: each pedestrian's observed 3 s, its true next 3 s, and each model's predicted means
//! with their 1σ ellipses, on metric axes with ticks, labels and a legend.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::ValueEnum;
use crowdnav_predictor::DropoutMode;
use crowdnav_predictor::data::{OBS, PRED, WindowSet, WindowSplit};
use crowdnav_predictor::eval::WINDOW_KEY;
use crowdnav_predictor::fast::FastNet;
use crowdnav_predictor::grid::Inside;
use crowdnav_predictor::rollout::{Engine, PedPrediction, window_group};
use crowdnav_predictor::{PredictorSpec, Pretrained};
use tiny_skia::Pixmap;

use crate::render::{Canvas, Ellipse, GRID, INK, PRED as ORANGE, Rgb, SIGMA, write_atomic};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Index of the window in the test split (`crowdnav predictor eval` counts 1,081) [default:
    /// the one with the most pedestrians among the first 200].
    #[arg(long, value_name = "N")]
    window: Option<usize>,
    /// The two models drawn: first in blue, second in orange (names or safetensors files).
    #[arg(long, num_args = 2, value_names = ["A", "B"], default_values = ["pcg-itsc2023", "uaw-pcg"])]
    models: Vec<String>,
    /// The models' dropout: `off` (deterministic, Table II's row), or `seeded`/`on`, one draw of
    /// the masks as the RL env runs the authors' models.
    #[arg(long, value_enum, default_value = "off")]
    dropout: DropoutMode,
    #[arg(long, value_name = "FILE", default_value = "predictor_window.png")]
    out: PathBuf,
    /// Pixels along the longer side of the plot area.
    #[arg(long, default_value_t = 800, value_parser = clap::value_parser!(u32).range(300..=4096))]
    size: u32,
}

const HISTORY: Rgb = Rgb(120, 120, 120);
const COLOURS: [Rgb; 2] = [SIGMA, ORANGE];

pub fn run(args: Args, data: Option<&Path>) -> anyhow::Result<()> {
    let hbs = crate::config::dataset_path(data)?;
    let set = WindowSet::load(&hbs)?;
    let test = set.split(WindowSplit::Test);
    let index = match args.window {
        Some(i) => i,
        None => (0..test.len().min(200)).max_by_key(|&i| (test[i].n(), std::cmp::Reverse(i))).context("no test windows")?,
    };
    let w = *test.get(index).with_context(|| format!("--window {index}: the test split has windows 0..{}", test.len()))?;
    let mut predictions: Vec<(String, Vec<PedPrediction>)> = Vec::new();
    for name in &args.models {
        let params = PredictorSpec::parse(name)?.params(data)?;
        let mut out = Vec::new();
        let dropout = args.dropout.with_seed(1);
        Engine::new(FastNet::new(&params)).run(&[window_group(w, Inside::Skip, [WINDOW_KEY, w.start as u64])], dropout, &mut out, None);
        let label = Pretrained::parse(name).map_or(name.clone(), |p| p.name().to_string());
        predictions.push((label, out.pop().unwrap_or_default()));
    }
    let dropout = args.dropout.to_possible_value().map_or_else(String::new, |v| v.get_name().to_string());
    let png = draw(w, &predictions, &dropout, args.size)?;
    write_atomic(&args.out, |f| Ok(f.write_all(&png)?))?;
    println!("wrote {} (test window {index}, {} pedestrians, frames {:?})", args.out.display(), w.n(), [w.frame_ids[0], w.frame_ids[OBS + PRED - 1]]);
    Ok(())
}

fn draw(w: &crowdnav_predictor::data::Window, predictions: &[(String, Vec<PedPrediction>)], dropout: &str, size: u32) -> anyhow::Result<Vec<u8>> {
    // The plot area: every position and every mean, with a margin.
    let mut pts: Vec<[f32; 2]> = (0..w.n()).flat_map(|i| (0..OBS + PRED).map(move |f| (f, i))).map(|(f, i)| w.p(f, i)).collect();
    pts.extend(predictions.iter().flat_map(|(_, ps)| ps.iter().flat_map(|p| p.mu)));
    let (lo, hi) =
        pts.iter().fold(([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]), |(lo, hi), p| ([lo[0].min(p[0]), lo[1].min(p[1])], [hi[0].max(p[0]), hi[1].max(p[1])]));
    let (lo, hi) = ([lo[0] - 1.5, lo[1] - 1.5], [hi[0] + 1.5, hi[1] + 1.5]);
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]);
    let scale = size as f32 / span;
    let (left, top, bottom) = (70.0f32, 40.0f32, 110.0f32);
    let (pw, ph) = (((hi[0] - lo[0]) * scale).ceil(), ((hi[1] - lo[1]) * scale).ceil());
    let mut cv = Canvas { pm: Pixmap::new((left + pw + 20.0) as u32, (top + ph + bottom) as u32).context("figure too large")?, k: size as f32 / 800.0 };
    cv.pm.fill(tiny_skia::Color::WHITE);
    let px = |p: [f32; 2]| (left + (p[0] - lo[0]) * scale, top + (hi[1] - p[1]) * scale);
    // Axes: a tick every 1, 2 or 5 m, labelled in metres.
    let step = [1.0f32, 2.0, 5.0, 10.0].into_iter().find(|s| span / s <= 12.0).unwrap_or(10.0);
    for axis in 0..2 {
        let mut t = (lo[axis] / step).ceil() * step;
        while t <= hi[axis] {
            if axis == 0 {
                let x = px([t, lo[1]]).0;
                cv.fill_rect(x, top, 1.0, ph, GRID);
                cv.text(x as i32 - 8, (top + ph) as i32 + 6, &format!("{t:.0}"), 1, INK);
            } else {
                let y = px([lo[0], t]).1;
                cv.fill_rect(left, y, pw, 1.0, GRID);
                cv.text(8, y as i32 - 4, &format!("{t:.0}"), 1, INK);
            }
            t += step;
        }
    }
    cv.polyline(&[(left, top), (left, top + ph), (left + pw, top + ph)], INK, 1.0, 1.5, None);
    cv.text((left + pw / 2.0) as i32 - 20, (top + ph) as i32 + 22, "x (m)", 1, INK);
    cv.text(8, top as i32 - 18, "y (m)", 1, INK);
    cv.text(left as i32, 8, &format!("HBS test window: {} pedestrians, observed 3 s, predicted 3 s (dropout {dropout})", w.n()), 1, INK);
    for i in 0..w.n() {
        let hist: Vec<_> = (0..OBS).map(|f| px(w.p(f, i))).collect();
        cv.polyline(&hist, HISTORY, 1.0, 2.0, None);
        let truth: Vec<_> = (OBS - 1..OBS + PRED).map(|f| px(w.p(f, i))).collect();
        cv.polyline(&truth, INK, 1.0, 2.0, Some([5.0, 4.0]));
        cv.fill_circle(px(w.p(OBS - 1, i)), 3.5 * cv.k, INK, 1.0);
    }
    for ((_, preds), &c) in predictions.iter().zip(&COLOURS) {
        for p in preds {
            let mut line = vec![px(w.p(OBS - 1, p.row))];
            line.extend(p.mu.iter().map(|&m| px(m)));
            cv.polyline(&line, c, 0.9, 2.0, None);
            for k in 0..PRED {
                let (sx, sy, r) = (p.sigma[k][0], p.sigma[k][1], p.rho[k]);
                let e = Ellipse::of_cov([[sx * sx, r * sx * sy], [r * sx * sy, sy * sy]]);
                cv.stroke_ellipse(px(p.mu[k]), e.major * scale, e.minor * scale, e.angle, c, 1.0);
            }
        }
    }
    // Legend, under the axes.
    let y0 = (top + ph) as i32 + 44;
    let mut entries: Vec<(Rgb, String, Option<[f32; 2]>)> = vec![(HISTORY, "observed (3 s)".into(), None), (INK, "true future (3 s)".into(), Some([5.0, 4.0]))];
    entries.extend(predictions.iter().zip(&COLOURS).map(|((name, _), &c)| (c, format!("{name}: predicted mean, 1 sigma"), None)));
    for (j, (c, label, dash)) in entries.iter().enumerate() {
        let (x, y) = (left as i32 + (j as i32 % 2) * 420, y0 + (j as i32 / 2) * 22);
        cv.polyline(&[(x as f32, y as f32 + 4.0), (x as f32 + 28.0, y as f32 + 4.0)], *c, 1.0, 2.0, *dash);
        cv.text(x + 36, y, label, 1, INK);
    }
    cv.pm.encode_png().context("PNG encoding failed")
}
