//! Drawing one step of an episode: the tiny-skia [`Canvas`], the legend's symbols, the image
//! layout (header, map, legend) and [`render`].

use tiny_skia::{Color, FillRule, LineCap, Paint, PathBuilder, Pixmap, Stroke, StrokeDash, Transform};

use super::episode::Episode;
use super::view::View;
use crate::palette::*;

pub(super) fn paint(c: Rgb, alpha: f32) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color(Color::from_rgba8(c.0, c.1, c.2, (alpha.clamp(0.0, 1.0) * 255.0).round() as u8));
    p.anti_alias = true;
    p
}

pub(super) fn stroke(width: f32, dash: Option<[f32; 2]>) -> Stroke {
    Stroke {
        width,
        line_cap: if dash.is_some() { LineCap::Butt } else { LineCap::Round },
        line_join: tiny_skia::LineJoin::Round,
        dash: dash.and_then(|[on, off]| StrokeDash::new(vec![on, off], 0.0)),
        ..Stroke::default()
    }
}

pub(super) struct Canvas {
    pub(super) pm: Pixmap,
    /// Line-width unit: 1 at 800 px.
    pub(super) k: f32,
}

impl Canvas {
    pub(super) fn fill_circle(&mut self, (x, y): (f32, f32), r: f32, c: Rgb, alpha: f32) {
        if let Some(path) = PathBuilder::from_circle(x, y, r.max(0.5)) {
            self.pm.fill_path(&path, &paint(c, alpha), FillRule::Winding, Transform::identity(), None);
        }
    }

    pub(super) fn stroke_circle(&mut self, (x, y): (f32, f32), r: f32, c: Rgb, alpha: f32, width: f32, dash: Option<[f32; 2]>) {
        if let Some(path) = PathBuilder::from_circle(x, y, r.max(0.5)) {
            self.pm.stroke_path(&path, &paint(c, alpha), &stroke(width * self.k, dash.map(|d| d.map(|v| v * self.k))), Transform::identity(), None);
        }
    }

    pub(super) fn polyline(&mut self, pts: &[(f32, f32)], c: Rgb, alpha: f32, width: f32, dash: Option<[f32; 2]>) {
        if pts.len() < 2 {
            return;
        }
        let mut pb = PathBuilder::new();
        pb.move_to(pts[0].0, pts[0].1);
        for p in &pts[1..] {
            pb.line_to(p.0, p.1);
        }
        if let Some(path) = pb.finish() {
            self.pm.stroke_path(&path, &paint(c, alpha), &stroke(width * self.k, dash.map(|d| d.map(|v| v * self.k))), Transform::identity(), None);
        }
    }

    pub(super) fn fill_polygon(&mut self, pts: &[(f32, f32)], c: Rgb, alpha: f32) {
        let mut pb = PathBuilder::new();
        pb.move_to(pts[0].0, pts[0].1);
        for p in &pts[1..] {
            pb.line_to(p.0, p.1);
        }
        pb.close();
        if let Some(path) = pb.finish() {
            self.pm.fill_path(&path, &paint(c, alpha), FillRule::Winding, Transform::identity(), None);
        }
    }

    /// An ellipse in pixel space: centre, semi-axes (px), angle counter-clockwise on screen.
    pub(super) fn stroke_ellipse(&mut self, (x, y): (f32, f32), a: f32, b: f32, angle: f32, c: Rgb, width: f32) {
        let Some(rect) = tiny_skia::Rect::from_ltrb(-a.max(0.5), -b.max(0.5), a.max(0.5), b.max(0.5)) else { return };
        let mut pb = PathBuilder::new();
        pb.push_oval(rect);
        let (s, co) = angle.sin_cos();
        // Rotate counter-clockwise as seen on screen (y down: the world angle negated).
        let ts = Transform::from_row(co, -s, s, co, x, y);
        if let Some(path) = pb.finish().and_then(|p| p.transform(ts)) {
            self.pm.stroke_path(&path, &paint(c, 0.9), &stroke(width * self.k, None), Transform::identity(), None);
        }
    }

    pub(super) fn fill_rect(&mut self, x: f32, y: f32, w: f32, h: f32, c: Rgb) {
        if let Some(r) = tiny_skia::Rect::from_xywh(x, y, w, h) {
            self.pm.fill_rect(r, &paint(c, 1.0), Transform::identity(), None);
        }
    }

    /// `s` at `px` pixels per em, top-left at (x, y), in the embedded vector font.
    pub(super) fn text(&mut self, x: f32, y: f32, s: &str, px: f32, c: Rgb) {
        crate::font::draw_text(&mut self.pm, x, y, s, px, c);
    }
}

/// Legend entries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Symbol {
    Av,
    Ped,
    PedFar,
    Personal,
    Trail,
    Sensor,
    Goal,
    Car,
    Prediction,
    Sigma,
    Grid,
}

impl Symbol {
    pub(super) fn label(self) -> &'static str {
        match self {
            Symbol::Av => "AV",
            Symbol::Ped => "pedestrian in range",
            Symbol::PedFar => "out of range",
            Symbol::Personal => "personal space",
            Symbol::Trail => "past 3 s",
            Symbol::Sensor => "sensor range",
            Symbol::Goal => "goal",
            Symbol::Car => "other car",
            Symbol::Prediction => "predicted mean",
            Symbol::Sigma => "1σ",
            Symbol::Grid => "grid 10 m",
        }
    }
}

/// Image layout of an episode: header text, map, legend.
#[derive(Debug, Clone)]
pub(super) struct Layout {
    pub(super) view: View,
    pub(super) width: u32,
    pub(super) height: u32,
    pub(super) text_scale: u32,
    pub(super) k: f32,
    pub(super) header: u32,
    /// Legend entries with their top-left pixel.
    pub(super) legend: Vec<(Symbol, i32, i32)>,
}

pub(super) const HEADER_LINES: u32 = 3;
/// Text size and line height per text-scale unit (the unit is 8 px of cap-to-baseline room).
pub(super) const LINE_PER_SCALE: u32 = 12;
pub(super) fn text_px(scale: u32) -> f32 {
    10.0 * scale as f32
}
/// Characters the header and legend are sized for.
pub(super) const TEXT_COLUMNS: u32 = 48;
/// Metres of map around the AV path, start and goal.
pub(super) const MARGIN_M: f64 = 8.0;
pub(super) const GRID_M: f64 = 10.0;

impl Layout {
    pub(super) fn new(ep: &Episode, size: u32) -> Layout {
        let k = (size as f32 / 800.0).max(0.5);
        let mut points: Vec<[f32; 2]> = ep.frames.iter().map(|f| [f.robot.x, f.robot.y]).collect();
        points.push(ep.start);
        let g = ep.radii.goal;
        points.extend([[ep.goal[0] - g, ep.goal[1] - g], [ep.goal[0] + g, ep.goal[1] + g]]);
        let mut view = View::fit(&points, MARGIN_M, size, 0);
        let width = view.width;
        // 2× glyphs at 800 px, smaller when the map is narrow.
        let text_scale = ((size as f32 / 400.0).round() as u32).min(width / (8 * TEXT_COLUMNS)).max(1);
        let line = LINE_PER_SCALE * text_scale;
        let header = HEADER_LINES * line + 6 * text_scale;
        view.top = header;
        // Legend: flowing entries under the map.
        let mut symbols = vec![Symbol::Av, Symbol::Ped, Symbol::PedFar, Symbol::Personal, Symbol::Trail, Symbol::Sensor, Symbol::Goal];
        if ep.frames.iter().any(|f| !f.vehicles.is_empty()) {
            symbols.push(Symbol::Car);
        }
        if ep.forecasts {
            symbols.push(Symbol::Prediction);
        }
        if ep.ellipses {
            symbols.push(Symbol::Sigma);
        }
        symbols.push(Symbol::Grid);
        let pad = 6 * text_scale as i32;
        let sym_w = 20 * text_scale as i32;
        let (mut x, mut y) = (pad, (header + view.height) as i32 + pad);
        let mut legend = Vec::new();
        for s in symbols {
            let w = sym_w + 4 * text_scale as i32 + crate::font::text_width(s.label(), text_px(text_scale)).ceil() as i32;
            if x > pad && x + w > width as i32 - pad {
                x = pad;
                y += line as i32 + 2 * text_scale as i32;
            }
            legend.push((s, x, y));
            x += w + 3 * pad;
        }
        let height = (y + line as i32 + pad) as u32;
        Layout { view, width, height, text_scale, k, header, legend }
    }
}

pub(super) fn star(c: (f32, f32), r_out: f32) -> Vec<(f32, f32)> {
    (0..10)
        .map(|i| {
            let r = if i % 2 == 0 { r_out } else { 0.45 * r_out };
            let a = std::f32::consts::FRAC_PI_2 + i as f32 * std::f32::consts::PI / 5.0;
            (c.0 + r * a.cos(), c.1 - r * a.sin())
        })
        .collect()
}

/// Draws step `step` of the episode: the AV trail from the start up to it.
pub(super) fn render(ep: &Episode, layout: &Layout, step: usize) -> Pixmap {
    let v = &layout.view;
    let f = &ep.frames[step];
    let r = &ep.radii;
    let mut cv = Canvas { pm: Pixmap::new(layout.width, layout.height).expect("non-zero size"), k: layout.k };
    cv.pm.fill(Color::WHITE);
    let k = layout.k;

    // Grid.
    let [wx0, wy0] = v.world(0.0, (v.top + v.height) as f32);
    let [wx1, wy1] = v.world(v.width as f32, v.top as f32);
    let mut gx = (wx0 / GRID_M).ceil() * GRID_M;
    while gx <= wx1 {
        let (x, _) = v.px([gx as f32, 0.0]);
        cv.fill_rect(x.floor(), v.top as f32, 1.0, v.height as f32, GRID);
        gx += GRID_M;
    }
    let mut gy = (wy0 / GRID_M).ceil() * GRID_M;
    while gy <= wy1 {
        let (_, y) = v.px([0.0, gy as f32]);
        cv.fill_rect(0.0, y.floor(), v.width as f32, 1.0, GRID);
        gy += GRID_M;
    }

    let av = v.px([f.robot.x, f.robot.y]);
    // Sensor range: faint disc, dashed circle.
    cv.fill_circle(av, v.len(r.sensor), AV, 0.035);
    cv.stroke_circle(av, v.len(r.sensor), AV, 0.7, 1.3, Some([8.0, 6.0]));

    // Goal: ring of the goal radius and a star.
    let goal = v.px(ep.goal);
    cv.fill_circle(goal, v.len(r.goal), GOAL, 0.12);
    cv.stroke_circle(goal, v.len(r.goal), GOAL, 1.0, 1.5, None);
    cv.fill_polygon(&star(goal, (v.len(0.9)).max(6.0 * k)), GOAL, 1.0);

    // Other cars.
    for c in &f.vehicles {
        let pts: Vec<_> = c.trail.iter().map(|&p| v.px(p)).collect();
        cv.polyline(&pts, CAR, 0.5, 1.5, None);
        cv.fill_circle(v.px(c.pos), v.len(r.vehicle).max(3.0 * k), CAR, 1.0);
    }

    // Pedestrians: out-of-range ones first, so that the ones the AV sees are on top.
    let ped_r = v.len(r.pedestrian).max(3.0 * k);
    for pass in [false, true] {
        for p in f.peds.iter().filter(|p| p.visible == pass) {
            let (col, alpha) = if p.visible { (PED, 1.0) } else { (PED_FAR, 0.9) };
            let pos = v.px(p.pos);
            cv.stroke_circle(pos, v.len(r.personal), PERSONAL, if p.visible { 0.95 } else { 0.45 }, 1.2, Some([3.0, 2.5]));
            let trail: Vec<_> = p.trail.iter().map(|&q| v.px(q)).collect();
            cv.polyline(&trail, col, 0.55 * alpha, 1.3, None);
            for &q in &trail[..trail.len().saturating_sub(1)] {
                cv.fill_circle(q, 1.6 * k, col, 0.6 * alpha);
            }
            cv.fill_circle(pos, ped_r, col, alpha);
        }
    }
    // Predictions of the visible pedestrians: 1σ ellipses, then the dotted mean path.
    for p in f.peds.iter().filter(|p| !p.forecast.is_empty()) {
        for s in &p.forecast {
            if let Some(e) = s.ellipse {
                cv.stroke_ellipse(v.px(s.mean), v.len(e.major), v.len(e.minor), e.angle, SIGMA, 1.0);
            }
        }
        let mut pts = vec![v.px(p.pos)];
        pts.extend(p.forecast.iter().map(|s| v.px(s.mean)));
        cv.polyline(&pts, PRED, 0.9, 1.4, Some([2.0, 3.0]));
        for &q in &pts[1..] {
            cv.fill_circle(q, 1.8 * k, PRED, 1.0);
        }
    }

    // The planner's plan (MPC), from the AV's position.
    if f.planned.len() > 1 {
        let pts: Vec<_> = f.planned.iter().map(|&p| v.px(p)).collect();
        cv.polyline(&pts, PLAN, 0.9, 2.0, None);
        for &q in &pts[1..] {
            cv.fill_circle(q, 2.2 * k, PLAN, 1.0);
        }
    }

    // The AV: trail since reset, start marker, disc with heading.
    let trail: Vec<_> = ep.frames[..=step].iter().map(|s| v.px([s.robot.x, s.robot.y])).collect();
    cv.polyline(&trail, AV, 0.8, 2.0, None);
    for &q in &trail[..trail.len() - 1] {
        cv.fill_circle(q, 1.8 * k, AV, 0.8);
    }
    let st = v.px(ep.start);
    let h = 4.0 * k;
    cv.polyline(&[(st.0 - h, st.1 - h), (st.0 + h, st.1 - h), (st.0 + h, st.1 + h), (st.0 - h, st.1 + h), (st.0 - h, st.1 - h)], AV, 1.0, 1.5, None);
    let rad = v.len(r.robot).max(4.0 * k);
    let dir = (f.robot.theta.cos(), -f.robot.theta.sin());
    cv.polyline(&[av, (av.0 + dir.0 * rad * 2.0, av.1 + dir.1 * rad * 2.0)], AV, 1.0, 2.0, None);
    cv.fill_circle(av, rad, AV, 1.0);
    cv.polyline(&[av, (av.0 + dir.0 * rad * 0.8, av.1 + dir.1 * rad * 0.8)], WHITE, 1.0, 2.0, None);
    match f.info {
        Some("Collision") | Some("Collision_Vehicle") => cv.stroke_circle(av, rad + 3.0 * k, ALERT, 1.0, 2.5, None),
        Some("Intrusion") => cv.stroke_circle(av, rad + 3.0 * k, WARN, 1.0, 2.0, None),
        _ => {}
    }

    // Header.
    let ts = layout.text_scale;
    let line = (LINE_PER_SCALE * ts) as i32;
    cv.fill_rect(0.0, 0.0, layout.width as f32, layout.header as f32, PANEL);
    let info = match f.info {
        None => "reset".to_string(),
        Some(name) if f.step == ep.last_step() => format!("{name} [end: {}]", ep.outcome),
        Some(name) => name.to_string(),
    };
    let lines = [
        format!("scenario {} ({})  {}  pred {}", ep.id, ep.split, ep.planner, ep.prediction),
        format!("step {}/{}  t {:.1} s  v {:.1} m/s", f.step, ep.last_step(), f.step as f64 * ep.dt, f.robot.speed),
        format!("{info}  (intrusion steps {})", f.intrusions),
    ];
    let pad = 3 * ts as i32;
    for (n, l) in lines.iter().enumerate() {
        let colour = match f.info {
            Some("Reaching goal") if n == 2 => GOAL,
            Some(i) if n == 2 && i != "Nothing" => ALERT_TEXT,
            _ => INK,
        };
        cv.text(pad as f32, (pad + n as i32 * line) as f32, l, text_px(ts), colour);
    }

    // Legend.
    let legend_top = (layout.header + v.height) as f32;
    cv.fill_rect(0.0, legend_top, layout.width as f32, layout.height as f32 - legend_top, PANEL);
    let sym_w = 20.0 * ts as f32;
    for &(s, x, y) in &layout.legend {
        let c = (x as f32 + sym_w / 2.0, y as f32 + 4.0 * ts as f32);
        let (x0, x1) = (x as f32 + 1.0, x as f32 + sym_w - 1.0);
        match s {
            Symbol::Av => {
                cv.polyline(&[c, (c.0 + 10.0 * k, c.1)], AV, 1.0, 2.0, None);
                cv.fill_circle(c, 6.0 * k, AV, 1.0);
                cv.polyline(&[c, (c.0 + 5.0 * k, c.1)], WHITE, 1.0, 2.0, None);
            }
            Symbol::Ped => cv.fill_circle(c, 3.5 * k, PED, 1.0),
            Symbol::PedFar => cv.fill_circle(c, 3.5 * k, PED_FAR, 1.0),
            Symbol::Personal => cv.stroke_circle(c, 7.0 * k, PERSONAL, 1.0, 1.2, Some([3.0, 2.5])),
            Symbol::Trail => {
                cv.polyline(&[(x0, c.1), (x1, c.1)], PED, 0.55, 1.3, None);
                cv.fill_circle((x0 + 3.0 * k, c.1), 1.6 * k, PED, 0.6);
                cv.fill_circle(((x0 + x1) / 2.0, c.1), 1.6 * k, PED, 0.6);
            }
            Symbol::Sensor => cv.polyline(&[(x0, c.1), (x1, c.1)], AV, 0.7, 1.3, Some([8.0, 6.0])),
            Symbol::Goal => cv.fill_polygon(&star(c, 6.0 * k), GOAL, 1.0),
            Symbol::Car => cv.fill_circle(c, 4.0 * k, CAR, 1.0),
            Symbol::Prediction => {
                cv.polyline(&[(x0, c.1), (x1, c.1)], PRED, 0.9, 1.4, Some([2.0, 3.0]));
                cv.fill_circle((x1 - 2.0 * k, c.1), 1.8 * k, PRED, 1.0);
            }
            Symbol::Sigma => cv.stroke_ellipse(c, 8.0 * k, 4.0 * k, 0.4, SIGMA, 1.0),
            Symbol::Grid => cv.fill_rect(x0, c.1 - 0.5, x1 - x0, 1.0, Rgb(190, 190, 190)),
        }
        cv.text(x as f32 + sym_w + 4.0 * ts as f32, y as f32 - 2.0 * ts as f32, s.label(), text_px(ts), INK);
    }
    cv.pm
}
