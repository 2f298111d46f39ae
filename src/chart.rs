//! Charts with real axes (ticks, grid, axis labels, legend), drawn with plotters in the embedded
//! font and encoded as PNG: the learning curves, the predictor's loss curve, the experiment's
//! seed-band curves and its interval figure, and maps in metres (the predictor figure). Every
//! chart is a pure function of its data to PNG bytes; callers write the file.

use plotters::coord::Shift;
use plotters::element::ErrorBar;
use plotters::prelude::*;

use crate::palette::Rgb;

/// Any family name: every text is set in the embedded font (see [`ChartBackend`]).
const FAMILY: &str = "sans-serif";

/// One curve. An empty name leaves it out of the legend.
pub(crate) struct Line<'a> {
    pub name: &'a str,
    pub xs: &'a [f64],
    pub ys: &'a [f64],
    pub colour: Rgb,
}

/// A shaded range (the spread over seeds), drawn under the curves.
pub(crate) struct Band<'a> {
    pub xs: &'a [f64],
    pub lo: &'a [f64],
    pub hi: &'a [f64],
    pub colour: Rgb,
}

/// Where a panel's legend sits.
pub(crate) use plotters::chart::SeriesLabelPosition as LegendAt;

/// Curves with more points than this are drawn raw and faint under their moving average (a
/// centred window of `5·(n / DENSE) + 1` points); bands that dense are drawn averaged. A dense,
/// noisy curve drawn thick hides its trend, and plotters' thick polylines spike at sharp turns.
pub(crate) const DENSE: usize = 200;

/// The centred moving average of `window` points (fewer at the ends).
fn moving_average(pts: &[(f64, f64)], window: usize) -> Vec<(f64, f64)> {
    let half = window / 2;
    (0..pts.len())
        .map(|i| {
            let span = &pts[i.saturating_sub(half)..(i + half + 1).min(pts.len())];
            (pts[i].0, span.iter().map(|p| p.1).sum::<f64>() / span.len() as f64)
        })
        .collect()
}

/// One set of axes.
pub(crate) struct Panel<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    pub lines: Vec<Line<'a>>,
    pub bands: Vec<Band<'a>>,
    /// Fixed y limits (rates: 0..1); `None` fits the data.
    pub y_range: Option<(f64, f64)>,
    pub legend: LegendAt,
}

/// One row of an interval figure: a mean with its confidence half-width.
pub(crate) struct Interval<'a> {
    pub label: &'a str,
    pub mean: f64,
    pub half_width: f64,
}

const TITLE_PX: u32 = 19;
const LABEL_PX: u32 = 14;
const TICK_PX: u32 = 13;

fn colour(c: Rgb) -> RGBColor {
    RGBColor(c.0, c.1, c.2)
}

pub(crate) use backend::ChartBackend;

/// The backend lives apart so that its trait imports do not clash with plotters' prelude.
mod backend {
    use plotters::prelude::{BitMapBackend, DrawingBackend};
    use plotters_backend::text_anchor::{HPos, VPos};
    use plotters_backend::{BackendColor, BackendCoord, BackendStyle as Style, BackendTextStyle as TextStyle, DrawingErrorKind};

    /// plotters' bitmap backend with the text set by [`crate::font`]: kerned, anti-aliased, and the
    /// same typeface as the scenario renders.
    pub(crate) struct ChartBackend<'a>(pub(super) BitMapBackend<'a>);

    type Fail<'a> = DrawingErrorKind<<BitMapBackend<'a> as DrawingBackend>::ErrorType>;

    impl<'a> DrawingBackend for ChartBackend<'a> {
        type ErrorType = <BitMapBackend<'a> as DrawingBackend>::ErrorType;

        fn get_size(&self) -> (u32, u32) {
            self.0.get_size()
        }
        fn ensure_prepared(&mut self) -> Result<(), Fail<'a>> {
            self.0.ensure_prepared()
        }
        fn present(&mut self) -> Result<(), Fail<'a>> {
            self.0.present()
        }
        fn draw_pixel(&mut self, point: BackendCoord, color: BackendColor) -> Result<(), Fail<'a>> {
            self.0.draw_pixel(point, color)
        }
        fn draw_line<S: Style>(&mut self, from: BackendCoord, to: BackendCoord, style: &S) -> Result<(), Fail<'a>> {
            self.0.draw_line(from, to, style)
        }
        fn draw_rect<S: Style>(&mut self, upper_left: BackendCoord, bottom_right: BackendCoord, style: &S, fill: bool) -> Result<(), Fail<'a>> {
            self.0.draw_rect(upper_left, bottom_right, style, fill)
        }
        fn draw_path<S: Style, I: IntoIterator<Item = BackendCoord>>(&mut self, path: I, style: &S) -> Result<(), Fail<'a>> {
            self.0.draw_path(path, style)
        }
        fn draw_circle<S: Style>(&mut self, center: BackendCoord, radius: u32, style: &S, fill: bool) -> Result<(), Fail<'a>> {
            self.0.draw_circle(center, radius, style, fill)
        }
        fn fill_polygon<S: Style, I: IntoIterator<Item = BackendCoord>>(&mut self, vert: I, style: &S) -> Result<(), Fail<'a>> {
            self.0.fill_polygon(vert, style)
        }
        fn blit_bitmap(&mut self, pos: BackendCoord, size: (u32, u32), src: &[u8]) -> Result<(), Fail<'a>> {
            self.0.blit_bitmap(pos, size, src)
        }

        fn draw_text<T: TextStyle>(&mut self, text: &str, style: &T, pos: BackendCoord) -> Result<(), Fail<'a>> {
            let colour = style.color();
            let px = style.size() as f32;
            let (w, h) = (crate::font::text_width(text, px).ceil() as i32, crate::font::line_height(px).ceil() as i32);
            let dx = match style.anchor().h_pos {
                HPos::Left => 0,
                HPos::Right => -w,
                HPos::Center => -w / 2,
            };
            let dy = match style.anchor().v_pos {
                VPos::Top => 0,
                VPos::Center => -h / 2,
                VPos::Bottom => -h,
            };
            let (turn, (width, height)) = (style.transform(), self.get_size());
            let mut result = Ok(());
            crate::font::rasterize(text, px, |x, y, coverage| {
                let (x, y) = turn.transform(x + dx, y + dy);
                let (x, y) = (pos.0 + x, pos.1 + y);
                if result.is_ok() && x >= 0 && y >= 0 && x < width as i32 && y < height as i32 {
                    result = self.0.draw_pixel((x, y), BackendColor { alpha: colour.alpha * coverage as f64, rgb: colour.rgb });
                }
            });
            result
        }

        fn estimate_text_size<T: TextStyle>(&self, text: &str, style: &T) -> Result<(u32, u32), Fail<'a>> {
            let px = style.size() as f32;
            Ok((crate::font::text_width(text, px).ceil() as u32, crate::font::line_height(px).ceil() as u32))
        }
    }
}

/// Draws into an RGB buffer of `size` and encodes it as PNG.
fn png(size: (u32, u32), draw: impl FnOnce(&DrawingArea<ChartBackend, Shift>) -> anyhow::Result<()>) -> anyhow::Result<Vec<u8>> {
    let (w, h) = size;
    let mut rgb = vec![255u8; (w * h * 3) as usize];
    {
        let root = ChartBackend(BitMapBackend::with_buffer(&mut rgb, size)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_error)?;
        draw(&root)?;
        root.present().map_err(plot_error)?;
    }
    let mut pm = tiny_skia::Pixmap::new(w, h).ok_or_else(|| anyhow::anyhow!("a {w}×{h} chart"))?;
    for (px, c) in pm.data_mut().chunks_exact_mut(4).zip(rgb.chunks_exact(3)) {
        px.copy_from_slice(&[c[0], c[1], c[2], 255]);
    }
    pm.encode_png().map_err(|e| anyhow::anyhow!("PNG encoding failed: {e}"))
}

fn plot_error(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("drawing the chart failed: {e}")
}

/// Finite (min, max) of the values, padded by 5 % (or by 1 when they are all equal).
fn extent(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let (lo, hi) = values.filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    if !lo.is_finite() {
        return None;
    }
    let pad = if hi > lo { 0.05 * (hi - lo) } else { 1.0 };
    Some((lo - pad, hi + pad))
}

/// Tick text: 1.2M, 350k, or as many decimals as the axis span asks for.
fn tick_text(v: f64, span: f64) -> String {
    let a = v.abs();
    if a >= 1e6 && span >= 1e5 {
        format!("{:.1}M", v / 1e6)
    } else if a >= 1e3 && span >= 1e3 {
        format!("{:.0}k", v / 1e3)
    } else {
        let decimals = (1.0 - span.log10().floor()).clamp(0.0, 4.0) as usize;
        format!("{v:.decimals$}")
    }
}

/// A grid of panels, `cols` wide, filling `size`.
pub(crate) fn panels_png(size: (u32, u32), cols: usize, panels: &[Panel]) -> anyhow::Result<Vec<u8>> {
    png(size, |root| {
        let rows = panels.len().div_ceil(cols.max(1));
        for (area, p) in root.split_evenly((rows, cols.max(1))).iter().zip(panels) {
            draw_panel(area, p)?;
        }
        Ok(())
    })
}

fn draw_panel(area: &DrawingArea<ChartBackend, Shift>, p: &Panel) -> anyhow::Result<()> {
    let band_x = p.bands.iter().flat_map(|b| b.xs.iter().copied());
    let (x0, x1) = extent(p.lines.iter().flat_map(|l| l.xs.iter().copied()).chain(band_x)).unwrap_or((0.0, 1.0));
    // Steps and epochs start at 0: the axis too, not 5 % before it.
    let x0 = x0.max(0.0).min(x1 - 1e-9);
    let band_y = p.bands.iter().flat_map(|b| b.lo.iter().chain(b.hi.iter()).copied());
    let (y0, y1) = p.y_range.or_else(|| extent(p.lines.iter().flat_map(|l| l.ys.iter().copied()).chain(band_y))).unwrap_or((0.0, 1.0));
    let mut chart = ChartBuilder::on(area)
        .caption(p.title, (FAMILY, TITLE_PX))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(64)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(plot_error)?;
    let (xs, ys) = (x1 - x0, y1 - y0);
    chart
        .configure_mesh()
        .x_desc(p.x_label)
        .y_desc(p.y_label)
        .axis_desc_style((FAMILY, LABEL_PX))
        .label_style((FAMILY, TICK_PX))
        .x_labels(6)
        .y_labels(6)
        .x_label_formatter(&|v| tick_text(*v, xs))
        .y_label_formatter(&|v| tick_text(*v, ys))
        .bold_line_style(RGBColor(218, 218, 218))
        .light_line_style(RGBColor(242, 242, 242))
        .draw()
        .map_err(plot_error)?;
    for b in &p.bands {
        let ok: Vec<usize> = (0..b.xs.len()).filter(|&i| b.xs[i].is_finite() && b.lo[i].is_finite() && b.hi[i].is_finite()).collect();
        if ok.len() < 2 {
            continue;
        }
        let edge = |ys: &[f64]| -> Vec<(f64, f64)> {
            let pts: Vec<(f64, f64)> = ok.iter().map(|&i| (b.xs[i], ys[i])).collect();
            if pts.len() > DENSE { moving_average(&pts, pts.len() / DENSE * 5 + 1) } else { pts }
        };
        let mut outline = edge(b.hi);
        outline.extend(edge(b.lo).into_iter().rev());
        chart.draw_series(std::iter::once(Polygon::new(outline, colour(b.colour).mix(0.18).filled()))).map_err(plot_error)?;
    }
    let mut named = false;
    for l in &p.lines {
        let c = colour(l.colour);
        // Non-finite values break the curve into runs; the legend entry goes with the first run.
        let runs = l.xs.iter().zip(l.ys).map(|(&x, &y)| (x, y)).collect::<Vec<_>>();
        let mut labelled = l.name.is_empty();
        for run in runs.split(|&(x, y)| !(x.is_finite() && y.is_finite())).filter(|r| !r.is_empty()) {
            // A dense, noisy curve: the raw values faint and thin, its moving average on top.
            let run = if run.len() > DENSE {
                chart.draw_series(LineSeries::new(run.iter().copied(), c.mix(0.3).stroke_width(1))).map_err(plot_error)?;
                moving_average(run, run.len() / DENSE * 5 + 1)
            } else {
                run.to_vec()
            };
            let series = chart
                .draw_series(LineSeries::new(run.iter().copied(), c.stroke_width(2)).point_size(if run.len() == 1 { 3 } else { 0 }))
                .map_err(plot_error)?;
            if !labelled {
                series.label(l.name).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], c.stroke_width(3)));
                labelled = true;
                named = true;
            }
        }
    }
    if named {
        draw_legend(&mut chart, p.legend.clone())?;
    }
    Ok(())
}

/// The legend of what a chart labelled, on a translucent white box.
fn draw_legend<'a, 'b: 'a, CT: plotters::coord::CoordTranslate>(chart: &mut ChartContext<'a, ChartBackend<'b>, CT>, at: LegendAt) -> anyhow::Result<()> {
    chart
        .configure_series_labels()
        .position(at)
        .label_font((FAMILY, TICK_PX))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(190, 190, 190))
        .draw()
        .map_err(plot_error)
}

/// One row per interval, top to bottom: the mean as a dot, the interval as a bar with caps, and
/// an optional dashed reference value across all rows.
pub(crate) fn intervals_png(title: &str, x_label: &str, rows: &[Interval], reference: Option<(&str, f64)>) -> anyhow::Result<Vec<u8>> {
    let n = rows.len().max(1);
    let label_w = rows.iter().map(|r| crate::font::text_width(r.label, TICK_PX as f32)).fold(0.0, f32::max).ceil() as u32 + 24;
    let size = (label_w + 620, 110 + 30 * n as u32);
    let ends = rows.iter().flat_map(|r| [r.mean - r.half_width, r.mean + r.half_width]).chain(reference.map(|r| r.1));
    let (x0, x1) = extent(ends).unwrap_or((0.0, 1.0));
    png(size, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FAMILY, TITLE_PX))
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(label_w)
            .build_cartesian_2d(x0..x1, (0..n).into_segmented())
            .map_err(plot_error)?;
        let label = |v: &SegmentValue<usize>| match v {
            SegmentValue::CenterOf(i) if *i < n => rows.get(n - 1 - i).map_or(String::new(), |r| r.label.to_string()),
            _ => String::new(),
        };
        chart
            .configure_mesh()
            .x_desc(x_label)
            .axis_desc_style((FAMILY, LABEL_PX))
            .label_style((FAMILY, TICK_PX))
            .y_labels(n)
            .y_label_formatter(&label)
            .x_label_formatter(&|v| tick_text(*v, x1 - x0))
            .disable_y_mesh()
            .bold_line_style(RGBColor(218, 218, 218))
            .light_line_style(RGBColor(242, 242, 242))
            .draw()
            .map_err(plot_error)?;
        let ink = RGBColor(20, 20, 20);
        let bar = RGBColor(30, 90, 220);
        if let Some((name, v)) = reference {
            let line = DashedLineSeries::new([(v, SegmentValue::Exact(0)), (v, SegmentValue::Exact(n))], 6, 5, RGBColor(0, 140, 60).stroke_width(2));
            chart
                .draw_series(line)
                .map_err(plot_error)?
                .label(name)
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], RGBColor(0, 140, 60).stroke_width(2)));
        }
        let at = |i: usize| SegmentValue::CenterOf(n - 1 - i);
        chart
            .draw_series(
                rows.iter()
                    .enumerate()
                    .map(|(i, r)| ErrorBar::new_horizontal(at(i), r.mean - r.half_width, r.mean, r.mean + r.half_width, bar.stroke_width(2), 10)),
            )
            .map_err(plot_error)?
            .label("95 % confidence interval")
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], bar.stroke_width(2)));
        chart
            .draw_series(rows.iter().enumerate().map(|(i, r)| Circle::new((r.mean, at(i)), 5, ink.filled())))
            .map_err(plot_error)?
            .label("mean")
            .legend(move |(x, y)| Circle::new((x + 11, y), 5, ink.filled()));
        draw_legend(&mut chart, LegendAt::UpperRight)?;
        Ok(())
    })
}

/// The chart context of [`map_png`]: metres on both axes.
pub(crate) type MapChart<'a, 'b> =
    ChartContext<'a, ChartBackend<'b>, Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>>;

/// A map in metres: `image` pixels, axes over `range` with x and y labelled in metres, the
/// caller's `draw` adding the data, and a legend of what it labelled. The caller sizes `image` so
/// that both axes have the same scale; `label_area` is (left, bottom) in pixels.
pub(crate) fn map_png(
    image: (u32, u32),
    title: &str,
    range: (std::ops::Range<f64>, std::ops::Range<f64>),
    label_area: (u32, u32),
    draw: impl FnOnce(&mut MapChart) -> Result<(), Box<dyn std::error::Error>>,
) -> anyhow::Result<Vec<u8>> {
    let (xs, ys) = (range.0.end - range.0.start, range.1.end - range.1.start);
    png(image, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FAMILY, LABEL_PX + 1))
            .margin(12)
            .y_label_area_size(label_area.0)
            .x_label_area_size(label_area.1)
            .build_cartesian_2d(range.0, range.1)
            .map_err(plot_error)?;
        chart
            .configure_mesh()
            .x_desc("x (m)")
            .y_desc("y (m)")
            .x_label_formatter(&|v| tick_text(*v, xs))
            .y_label_formatter(&|v| tick_text(*v, ys))
            .axis_desc_style((FAMILY, LABEL_PX))
            .label_style((FAMILY, TICK_PX))
            .bold_line_style(RGBColor(218, 218, 218))
            .light_line_style(RGBColor(246, 246, 246))
            .draw()
            .map_err(plot_error)?;
        draw(&mut chart).map_err(plot_error)?;
        draw_legend(&mut chart, LegendAt::UpperLeft)?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode(png: &[u8]) -> tiny_skia::Pixmap {
        tiny_skia::Pixmap::decode_png(png).expect("a PNG")
    }

    fn count(pm: &tiny_skia::Pixmap, c: Rgb) -> usize {
        pm.pixels().iter().filter(|p| (p.red(), p.green(), p.blue()) == (c.0, c.1, c.2)).count()
    }

    #[test]
    fn a_panel_draws_its_curves_band_axes_and_text() {
        let xs: Vec<f64> = (0..50).map(|i| i as f64 * 2e4).collect();
        let ys: Vec<f64> = xs.iter().map(|x| (x / 1e6).sqrt()).collect();
        let lo: Vec<f64> = ys.iter().map(|y| y - 0.1).collect();
        let hi: Vec<f64> = ys.iter().map(|y| y + 0.1).collect();
        let red = Rgb(230, 0, 0);
        let panel = |lines, bands| Panel {
            title: "success",
            x_label: "env steps",
            y_label: "rate",
            lines,
            bands,
            y_range: Some((0.0, 1.0)),
            legend: LegendAt::LowerRight,
        };
        let with = decode(
            &panels_png(
                (600, 400),
                1,
                &[panel(vec![Line { name: "seed 1", xs: &xs, ys: &ys, colour: red }], vec![Band { xs: &xs, lo: &lo, hi: &hi, colour: red }])],
            )
            .unwrap(),
        );
        let empty = decode(&panels_png((600, 400), 1, &[panel(vec![], vec![])]).unwrap());
        assert_eq!((with.width(), with.height()), (600, 400));
        // The curve is drawn in its colour, the band as a light tint of it.
        assert!(count(&with, red) > 300, "{}", count(&with, red));
        let tinted =
            |pm: &tiny_skia::Pixmap| pm.pixels().iter().filter(|p| p.red() > 230 && p.green() > 180 && p.green() < 230 && p.blue() == p.green()).count();
        assert!(tinted(&with) > 2000 && tinted(&empty) == 0, "{} {}", tinted(&with), tinted(&empty));
        // Axes, ticks and labels: dark anti-aliased text and lines even without data.
        let dark = |pm: &tiny_skia::Pixmap| pm.pixels().iter().filter(|p| p.red() < 100 && p.green() < 100 && p.blue() < 100).count();
        assert!(dark(&empty) > 500, "{}", dark(&empty));
    }

    #[test]
    fn the_moving_average_is_centred_and_shrinks_at_the_ends() {
        let pts: Vec<(f64, f64)> = (0..5).map(|i| (i as f64, [0.0, 3.0, 0.0, 3.0, 0.0][i])).collect();
        assert_eq!(moving_average(&pts, 3), vec![(0.0, 1.5), (1.0, 1.0), (2.0, 2.0), (3.0, 1.0), (4.0, 1.5)]);
        assert_eq!(moving_average(&pts, 1), pts);
    }

    #[test]
    fn ticks_read_as_people_write_them() {
        assert_eq!(tick_text(1_000_000.0, 1e6), "1.0M");
        assert_eq!(tick_text(400_000.0, 1e6), "400k");
        assert_eq!(tick_text(0.25, 0.5), "0.25");
        assert_eq!(tick_text(0.6, 1.0), "0.6");
        assert_eq!(tick_text(46.0, 8.0), "46.0");
        assert_eq!(tick_text(-3.5, 120.0), "-4");
    }

    #[test]
    fn an_interval_figure_has_a_row_per_model() {
        let rows = [Interval { label: "DRL - No pred", mean: 47.6, half_width: 1.5 }, Interval { label: "Human driver", mean: 45.8, half_width: 1.1 }];
        let one = decode(&intervals_png("path length", "m", &rows[..1], None).unwrap());
        let two = decode(&intervals_png("path length", "m", &rows, Some(("human", 45.8))).unwrap());
        assert!(two.height() > one.height());
        assert!(count(&two, Rgb(30, 90, 220)) > count(&one, Rgb(30, 90, 220)));
        assert!(count(&two, Rgb(0, 140, 60)) > 50);
    }
}
