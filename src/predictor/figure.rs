//! `crowdnav predictor render`: the paper's predictor figure — PCG against UAW-PCG on one test
//! window: each pedestrian's observed 3 s, its true next 3 s, and each model's predicted means
//! with their 1σ ellipses, on metric axes with ticks, labels and a legend.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::output::write_atomic;
use crate::palette::{INK, PRED as ORANGE, Rgb, SIGMA};
use crate::render::Ellipse;
use anyhow::Context;
use clap::ValueEnum;
use crowdnav_predictor::DropoutMode;
use crowdnav_predictor::data::{OBS, PRED, WindowSet, WindowSplit};
use crowdnav_predictor::eval::WINDOW_KEY;
use crowdnav_predictor::fast::FastNet;
use crowdnav_predictor::grid::Inside;
use crowdnav_predictor::rollout::{Engine, PedPrediction, window_group};
use crowdnav_predictor::{PredictorSpec, Pretrained};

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
        Engine::new(FastNet::new(&params)).predict(&[window_group(w, Inside::Skip, [WINDOW_KEY, w.start as u64])], dropout, &mut out, None);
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
    // The plot area: every position and every mean, with a margin, at one scale on both axes.
    let mut pts: Vec<[f32; 2]> = (0..w.n()).flat_map(|i| (0..OBS + PRED).map(move |f| (f, i))).map(|(f, i)| w.p(f, i)).collect();
    pts.extend(predictions.iter().flat_map(|(_, ps)| ps.iter().flat_map(|p| p.mu)));
    let (lo, hi) =
        pts.iter().fold(([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]), |(lo, hi), p| ([lo[0].min(p[0]), lo[1].min(p[1])], [hi[0].max(p[0]), hi[1].max(p[1])]));
    let (lo, hi) = ([lo[0] as f64 - 1.5, lo[1] as f64 - 1.5], [hi[0] as f64 + 1.5, hi[1] as f64 + 1.5]);
    let scale = size as f64 / (hi[0] - lo[0]).max(hi[1] - lo[1]);
    let (pw, ph) = (((hi[0] - lo[0]) * scale).ceil() as u32, ((hi[1] - lo[1]) * scale).ceil() as u32);
    let (left, bottom, top, margin) = (60u32, 50u32, 40u32, 12u32);
    let image = (pw + left + 2 * margin, ph + bottom + top + 2 * margin);
    let title = format!("HBS test window: {} pedestrians, observed 3 s, predicted 3 s (dropout {dropout})", w.n());
    let at = |p: [f32; 2]| (p[0] as f64, p[1] as f64);
    crate::chart::map_png(image, &title, (lo[0]..hi[0], lo[1]..hi[1]), (left, bottom), |chart| {
        use plotters::prelude::*;
        let c = |r: Rgb| RGBColor(r.0, r.1, r.2);
        for i in 0..w.n() {
            let hist = LineSeries::new((0..OBS).map(|f| at(w.p(f, i))), c(HISTORY).stroke_width(2));
            let s = chart.draw_series(hist)?;
            if i == 0 {
                s.label("observed (3 s)").legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], c(HISTORY).stroke_width(2)));
            }
            let truth = DashedLineSeries::new((OBS - 1..OBS + PRED).map(|f| at(w.p(f, i))), 6, 4, c(INK).stroke_width(2));
            let s = chart.draw_series(truth)?;
            if i == 0 {
                s.label("true future (3 s)").legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 8, y)], c(INK).stroke_width(2)));
            }
        }
        for ((name, preds), &colour) in predictions.iter().zip(&COLOURS) {
            let col = c(colour);
            for (j, p) in preds.iter().enumerate() {
                let mean = std::iter::once(at(w.p(OBS - 1, p.row))).chain(p.mu.iter().map(|&m| at(m)));
                let s = chart.draw_series(LineSeries::new(mean, col.stroke_width(2)).point_size(2))?;
                if j == 0 {
                    s.label(format!("{name}: predicted mean, 1σ")).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], col.stroke_width(2)));
                }
                for k in 0..PRED {
                    let (sx, sy, r) = (p.sigma[k][0], p.sigma[k][1], p.rho[k]);
                    let e = Ellipse::of_cov([[sx * sx, r * sx * sy], [r * sx * sy, sy * sy]]);
                    chart.draw_series(std::iter::once(PathElement::new(e.outline(p.mu[k], 48), col.mix(0.85).stroke_width(1))))?;
                }
            }
        }
        // The pedestrians' positions now, on top of everything.
        chart.draw_series((0..w.n()).map(|i| Circle::new(at(w.p(OBS - 1, i)), 4, c(INK).filled())))?;
        Ok(())
    })
}
