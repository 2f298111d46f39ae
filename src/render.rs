//! `crowdnav render`: one scenario drawn top-down as in the paper's figures (Figs. 7–8): the AV
//! (black disc with its heading), pedestrians (red when within sensor range, grey otherwise) with
//! their personal-space rings and past 6 frames, other cars, the goal ring, the dashed sensor range,
//! the predicted mean paths and, for uncertainty-aware predictors, their 1σ ellipses. A `.png` is one
//! step; a `.gif` is the whole episode, one frame per env step.
//!
//! The episode runs once and every step is snapshotted through [`run_episode`]'s callback; drawing
//! only reads the snapshots, with one world-to-pixel mapping for the whole episode (y up).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};
use crowdnav_env::{CrowdEnv, HISTORY, Planner, StepInfo, run_episode};
use tiny_skia::{Color, FillRule, LineCap, Paint, PathBuilder, Pixmap, Stroke, StrokeDash, Transform};

use crate::config::load_scenarios;
use crate::eval::{Built, PlannerArgs};
use crate::output::progress;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Scenario id, as `crowdnav scenarios` lists it.
    #[arg(long, value_name = "ID")]
    scenario: usize,
    #[command(flatten)]
    planner: PlannerArgs,
    /// Output file: `.png` draws one step, `.gif` the whole episode [default: scenario_<ID>.png].
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
    /// PNG only: the step to draw, 0 being the reset state [default: the episode's last step].
    #[arg(long, value_name = "N", conflicts_with = "strip")]
    step: Option<usize>,
    /// PNG only: a strip of K frames side by side, evenly spaced from the reset to the last step
    /// (the paper's qualitative figures).
    #[arg(long, value_name = "K", value_parser = clap::value_parser!(u32).range(2..=12))]
    strip: Option<u32>,
    /// GIF only: frames per second (the data is 2 Hz, so 4 plays at twice real time).
    #[arg(long, default_value_t = 4.0, value_name = "FPS")]
    fps: f64,
    /// Pixels along the longer side of the map (legend and header come on top).
    #[arg(long, default_value_t = 800, value_name = "PX", value_parser = clap::value_parser!(u32).range(128..=4096))]
    size: u32,
}

pub fn run(mut args: Args, data: Option<&Path>) -> anyhow::Result<()> {
    args.planner.fetch_remote_checkpoint()?;
    let out = args.out.clone().unwrap_or_else(|| PathBuf::from(format!("scenario_{}.png", args.scenario)));
    let kind = OutKind::of(&out)?;
    if kind == OutKind::Gif && (args.step.is_some() || args.strip.is_some()) {
        bail!("--step and --strip draw a .png; a .gif shows every step");
    }
    if kind == OutKind::Gif && !(args.fps > 0.0 && args.fps <= 50.0) {
        bail!("--fps {}: must lie in (0, 50]", args.fps);
    }
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty())
        && !dir.is_dir()
    {
        bail!("--out {}: no directory {}", out.display(), dir.display());
    }
    let cfg = args.planner.env_config()?;
    let set = load_scenarios(data, &cfg)?;
    let Some(scenario) = set.scenarios.iter().find(|s| s.id == args.scenario) else {
        if let Some(e) = set.excluded.iter().find(|e| e.id == args.scenario) {
            bail!("scenario {} is excluded ({}); `crowdnav scenarios --excluded` lists the excluded ones", e.id, e.reason);
        }
        let (lo, hi) = (set.scenarios.first().map_or(0, |s| s.id), set.scenarios.last().map_or(0, |s| s.id));
        bail!("no scenario {}: usable ids run from {lo} to {hi} (see `crowdnav scenarios`)", args.scenario);
    };
    // A one-scenario list: the same episode as at its index in the full list, without copying all.
    let list = Arc::new(vec![Arc::new(scenario.clone())]);
    let Built { mut env, mut planner, mpc } = args.planner.build_list(data, list)?;
    let t0 = std::time::Instant::now();
    let plan = || mpc.as_ref().map(|h| h.planned_path()).unwrap_or_default();
    let episode = collect(&mut env, planner.as_mut(), 0, &plan);
    tracing::debug!("episode of {} steps in {:.0} ms", episode.last_step(), t0.elapsed().as_secs_f64() * 1e3);
    let layout = Layout::new(&episode, args.size);
    match kind {
        OutKind::Png if args.strip.is_some() => {
            let k = args.strip.expect("matched") as usize;
            let last = episode.last_step();
            let steps: Vec<usize> = (0..k).map(|i| (i * last + (k - 1) / 2) / (k - 1)).collect();
            let mut strip = Pixmap::new(layout.width * k as u32, layout.height).context("strip too large")?;
            for (i, &step) in steps.iter().enumerate() {
                let frame = render(&episode, &layout, step);
                strip.draw_pixmap((i as u32 * layout.width) as i32, 0, frame.as_ref(), &tiny_skia::PixmapPaint::default(), Transform::identity(), None);
            }
            let png = strip.encode_png().context("PNG encoding failed")?;
            write_atomic(&out, |f| Ok(f.write_all(&png)?))?;
            println!("wrote {} (steps {steps:?} of {last}, {}×{} px, {})", out.display(), strip.width(), strip.height(), episode.outcome);
        }
        OutKind::Png => {
            let step = args.step.unwrap_or(episode.last_step());
            if step > episode.last_step() {
                bail!("--step {step}: the episode has steps 0..={}", episode.last_step());
            }
            let png = render(&episode, &layout, step).encode_png().context("PNG encoding failed")?;
            write_atomic(&out, |f| Ok(f.write_all(&png)?))?;
            println!("wrote {} (step {step} of {}, {}×{} px, {})", out.display(), episode.last_step(), layout.width, layout.height, episode.outcome);
        }
        OutKind::Gif => {
            let t0 = std::time::Instant::now();
            let bar = progress(episode.frames.len() as u64, "frames");
            let n = write_atomic(&out, |f| write_gif(f, &episode, &layout, args.fps, || bar.inc(1)))?;
            bar.finish_and_clear();
            println!("wrote {} ({n} frames, {}×{} px, {}) in {:.2} s", out.display(), layout.width, layout.height, episode.outcome, t0.elapsed().as_secs_f64());
        }
    }
    Ok(())
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum OutKind {
    Png,
    Gif,
}

impl OutKind {
    fn of(path: &Path) -> anyhow::Result<OutKind> {
        match path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() {
            Some("png") => Ok(OutKind::Png),
            Some("gif") => Ok(OutKind::Gif),
            _ => bail!("--out {}: the file name must end in .png (one step) or .gif (the episode)", path.display()),
        }
    }
}

/// Writes through a temporary file in the target's directory, renamed over it once complete.
pub(crate) fn write_atomic<T>(path: &Path, write: impl FnOnce(&mut std::io::BufWriter<std::fs::File>) -> anyhow::Result<T>) -> anyhow::Result<T> {
    let name = path.file_name().with_context(|| format!("--out {}: not a file name", path.display()))?;
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let tmp = dir.join(format!(".{}.{}.tmp", name.to_string_lossy(), std::process::id()));
    let result = (|| {
        let file = std::fs::File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
        let mut w = std::io::BufWriter::new(file);
        let value = write(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))?;
        Ok(value)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

// ---------------------------------------------------------------------------------------------
// Snapshots of the episode
// ---------------------------------------------------------------------------------------------

/// Pedestrian frames of past trajectory drawn behind each pedestrian (the paper's 6 frames, 3 s).
const TRAIL_FRAMES: usize = HISTORY;
/// Below this speed a replayed car's logged heading is meaningless.
const STOPPED_MPS: f32 = 0.05;

/// Sizes of the drawn things, metres (from the env config).
#[derive(Debug, Clone, Copy)]
struct Radii {
    robot: f32,
    pedestrian: f32,
    /// Pedestrian radius + discomfort distance: the personal-space ring.
    personal: f32,
    /// Sensor range (surface to surface) + AV radius, around the AV centre.
    sensor: f32,
    goal: f32,
    vehicle: f32,
}

impl Default for Radii {
    fn default() -> Self {
        Radii { robot: 1.0, pedestrian: 0.3, personal: 1.3, sensor: 16.0, goal: 2.0, vehicle: 0.7 }
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Pose {
    x: f32,
    y: f32,
    theta: f32,
    speed: f32,
}

/// One predicted future step of a pedestrian.
#[derive(Debug, Clone, Copy)]
struct ForecastStep {
    mean: [f32; 2],
    /// The 1σ ellipse, drawn only for uncertainty-aware predictors.
    ellipse: Option<Ellipse>,
}

#[derive(Debug, Clone, Default)]
struct PedSnap {
    pos: [f32; 2],
    /// Within the AV's sensor range (in the observation).
    visible: bool,
    /// Up to the last `TRAIL_FRAMES` positions, oldest first, ending at `pos`.
    trail: Vec<[f32; 2]>,
    /// Predicted means k = 1..K (only the available ones), for visible pedestrians.
    forecast: Vec<ForecastStep>,
}

#[derive(Debug, Clone, Default)]
struct VehicleSnap {
    pos: [f32; 2],
    trail: Vec<[f32; 2]>,
}

/// The world after reset (step 0) or after one step.
#[derive(Debug, Clone, Default)]
struct Snapshot {
    step: usize,
    robot: Pose,
    /// The step's info name (None at reset).
    info: Option<&'static str>,
    /// Intrusion steps so far.
    intrusions: usize,
    peds: Vec<PedSnap>,
    vehicles: Vec<VehicleSnap>,
    /// The planner's own plan from this step (MPC: positions p0..pK), drawn as a path.
    planned: Vec<[f32; 2]>,
}

/// A whole episode, ready to draw.
#[derive(Debug, Clone)]
struct Episode {
    id: usize,
    split: &'static str,
    planner: String,
    prediction: &'static str,
    start: [f32; 2],
    goal: [f32; 2],
    dt: f64,
    radii: Radii,
    /// Whether forecasts exist (draws the prediction legend).
    forecasts: bool,
    /// Whether 1σ ellipses are drawn (uncertainty-aware predictor).
    ellipses: bool,
    /// The final outcome ("success", ...).
    outcome: &'static str,
    frames: Vec<Snapshot>,
}

impl Episode {
    fn last_step(&self) -> usize {
        self.frames.len() - 1
    }
}

/// Runs the episode of the scenario at `index` and snapshots every step.
/// Runs the episode and snapshots every step; `plan` reads the planner's current plan (if any).
fn collect(env: &mut CrowdEnv, planner: &mut dyn Planner, index: usize, plan: &dyn Fn() -> Vec<[f32; 2]>) -> Episode {
    let mut frames = Vec::new();
    let mut intrusions = 0;
    let mut ellipses = false;
    let record = run_episode(env, planner, index, |env| {
        if env.last_transition().is_some_and(|t| matches!(t.info, StepInfo::Danger { .. })) {
            intrusions += 1;
        }
        ellipses = env.predictor().is_some_and(|p| p.uncertainty_aware());
        let mut snap = snapshot(env, intrusions, ellipses);
        snap.planned = plan();
        frames.push(snap);
    });
    let cfg = env.config();
    if cfg.human_driver {
        // The replayed log gives the heading as atan2(vy, vx), 0 while the car stands still: draw
        // the last heading it moved with instead.
        for n in 1..frames.len() {
            if frames[n].robot.speed < STOPPED_MPS {
                frames[n].robot.theta = frames[n - 1].robot.theta;
            }
        }
    }
    let sc = env.scenario();
    Episode {
        id: sc.id,
        split: sc.split.name(),
        planner: planner.name(),
        prediction: cfg.prediction.name(),
        start: sc.start(),
        goal: sc.goal,
        dt: cfg.time_step,
        radii: Radii {
            robot: cfg.robot.radius as f32,
            pedestrian: cfg.pedestrian_radius as f32,
            personal: (cfg.pedestrian_radius + cfg.reward.discomfort_dist) as f32,
            sensor: (cfg.robot.sensor_range + cfg.robot.radius) as f32,
            goal: cfg.robot.goal_radius as f32,
            vehicle: cfg.vehicle_radius as f32,
        },
        forecasts: env.predictor().is_some(),
        ellipses,
        outcome: record.outcome.name(),
        frames,
    }
}

/// Which present pedestrians the observation holds: the env's rule (spec §8: centre distance ≤
/// sensor range + both radii, inside the FOV, not exactly at the AV centre), capped like the
/// observation to its `visible` nearest.
fn visible_flags(env: &CrowdEnv) -> Vec<bool> {
    let cfg = env.config();
    let r = env.robot();
    let half_fov = cfg.robot.fov / 2.0;
    let (hx, hy) = (r.theta.cos() as f64, r.theta.sin() as f64);
    let reach = (cfg.robot.sensor_range + cfg.pedestrian_radius + cfg.robot.radius) as f32;
    let peds = &env.scenario().pedestrians;
    let mut dist: Vec<(f32, usize)> = Vec::new();
    for (n, &i) in env.present_pedestrians().iter().enumerate() {
        let Some(s) = peds.get(env.frame(), i) else { continue };
        let (dx, dy) = (s[0] - r.px, s[1] - r.py);
        let d = (dx * dx + dy * dy).sqrt();
        let in_fov = d > 0.0 && ((hx * dx as f64 + hy * dy as f64) / d as f64).clamp(-1.0, 1.0).acos() <= half_fov;
        if in_fov && d <= reach {
            dist.push((d, n));
        }
    }
    dist.sort_by(|a, b| a.0.total_cmp(&b.0));
    dist.truncate(env.observation().visible);
    let mut flags = vec![false; env.present_pedestrians().len()];
    for (_, n) in dist {
        flags[n] = true;
    }
    flags
}

fn snapshot(env: &CrowdEnv, intrusions: usize, ellipses: bool) -> Snapshot {
    let frame = env.frame();
    let sc = env.scenario();
    let r = env.robot();
    let visible = visible_flags(env);
    let trail = |arr: &crowdnav_env::scenario::AgentArrays, i: usize| -> Vec<[f32; 2]> {
        (frame.saturating_sub(TRAIL_FRAMES)..=frame).filter_map(|f| arr.get(f, i)).map(|s| [s[0], s[1]]).collect()
    };
    let peds = env
        .present_pedestrians()
        .iter()
        .zip(&visible)
        .map(|(&i, &visible)| {
            let s = sc.pedestrians.get(frame, i).expect("present pedestrians have a state");
            let forecast = match env.forecasts().iter().find(|f| f.pedestrian == i) {
                Some(f) if visible => (0..f.mean.len())
                    .filter(|&k| f.available[k])
                    .map(|k| {
                        let c = &f.cov[k];
                        ForecastStep {
                            mean: [f.mean[k].x, f.mean[k].y],
                            ellipse: ellipses.then(|| Ellipse::of_cov([[c[(0, 0)], c[(0, 1)]], [c[(1, 0)], c[(1, 1)]]])),
                        }
                    })
                    .collect(),
                _ => Vec::new(),
            };
            PedSnap { pos: [s[0], s[1]], visible, trail: trail(&sc.pedestrians, i), forecast }
        })
        .collect();
    let vehicles =
        (0..sc.vehicles.len()).filter_map(|j| sc.vehicles.get(frame, j).map(|s| VehicleSnap { pos: [s[0], s[1]], trail: trail(&sc.vehicles, j) })).collect();
    Snapshot {
        step: env.steps(),
        robot: Pose { x: r.px, y: r.py, theta: r.theta, speed: r.speed() },
        info: env.last_transition().map(|t| t.info.name()),
        intrusions,
        peds,
        vehicles,
        planned: Vec::new(),
    }
}

// ---------------------------------------------------------------------------------------------
// Geometry
// ---------------------------------------------------------------------------------------------

/// The 1σ ellipse of a 2×2 covariance: semi-axes (square roots of the eigenvalues) and the angle
/// of the major axis from +x, counter-clockwise, in (−π/2, π/2].
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Ellipse {
    pub(crate) major: f32,
    pub(crate) minor: f32,
    pub(crate) angle: f32,
}

impl Ellipse {
    /// Eigen-decomposition of the symmetric part of `c` (negative eigenvalues, from numerical noise
    /// or a broken predictor, are clamped to 0).
    pub(crate) fn of_cov(c: [[f32; 2]; 2]) -> Ellipse {
        let (a, b, d) = (c[0][0] as f64, 0.5 * (c[0][1] as f64 + c[1][0] as f64), c[1][1] as f64);
        let mid = 0.5 * (a + d);
        let rad = (0.25 * (a - d) * (a - d) + b * b).sqrt();
        let (l1, l2) = (mid + rad, mid - rad);
        let angle = if rad == 0.0 { 0.0 } else { 0.5 * (2.0 * b).atan2(a - d) };
        Ellipse { major: l1.max(0.0).sqrt() as f32, minor: l2.max(0.0).sqrt() as f32, angle: angle as f32 }
    }

    /// `n` points around the ellipse centred at `centre` (world coordinates), closed.
    pub(crate) fn outline(&self, centre: [f32; 2], n: usize) -> Vec<(f64, f64)> {
        let (s, c) = (self.angle as f64).sin_cos();
        (0..=n)
            .map(|k| {
                let t = std::f64::consts::TAU * k as f64 / n as f64;
                let (u, v) = (self.major as f64 * t.cos(), self.minor as f64 * t.sin());
                (centre[0] as f64 + c * u - s * v, centre[1] as f64 + s * u + c * v)
            })
            .collect()
    }
}

/// The fixed world-to-pixel mapping of an episode: equal x/y scale, y up, the map starting at
/// pixel row `top`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct View {
    /// World x at the left edge and y at the top edge, metres.
    x0: f64,
    y1: f64,
    /// Pixels per metre.
    scale: f64,
    width: u32,
    height: u32,
    top: u32,
}

impl View {
    /// Frames `points` with `margin` metres around, the longer side `size` pixels; the shorter
    /// side is widened to at least 3/5 of the longer so that text and legend fit.
    fn fit(points: &[[f32; 2]], margin: f64, size: u32, top: u32) -> View {
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for p in points {
            for a in 0..2 {
                lo[a] = lo[a].min(p[a] as f64);
                hi[a] = hi[a].max(p[a] as f64);
            }
        }
        if !lo[0].is_finite() {
            (lo, hi) = ([0.0; 2], [0.0; 2]);
        }
        let mut ext = [hi[0] - lo[0] + 2.0 * margin, hi[1] - lo[1] + 2.0 * margin];
        let centre = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])];
        let longest = ext[0].max(ext[1]).max(1.0);
        for e in &mut ext {
            *e = e.max(0.6 * longest);
        }
        let scale = size as f64 / longest;
        let width = (ext[0] * scale).round().max(1.0) as u32;
        let height = (ext[1] * scale).round().max(1.0) as u32;
        View { x0: centre[0] - 0.5 * width as f64 / scale, y1: centre[1] + 0.5 * height as f64 / scale, scale, width, height, top }
    }

    fn px(&self, p: [f32; 2]) -> (f32, f32) {
        (((p[0] as f64 - self.x0) * self.scale) as f32, (self.top as f64 + (self.y1 - p[1] as f64) * self.scale) as f32)
    }

    fn world(&self, x: f32, y: f32) -> [f64; 2] {
        [self.x0 + x as f64 / self.scale, self.y1 - (y as f64 - self.top as f64) / self.scale]
    }

    fn len(&self, metres: f32) -> f32 {
        (metres as f64 * self.scale) as f32
    }
}

// ---------------------------------------------------------------------------------------------
// Drawing
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Rgb(pub u8, pub u8, pub u8);

pub(crate) const WHITE: Rgb = Rgb(255, 255, 255);
pub(crate) const INK: Rgb = Rgb(20, 20, 20);
pub(crate) const GRID: Rgb = Rgb(232, 232, 232);
pub(crate) const PANEL: Rgb = Rgb(244, 244, 244);
pub(crate) const AV: Rgb = Rgb(0, 0, 0);
pub(crate) const PED: Rgb = Rgb(215, 25, 28);
const PED_FAR: Rgb = Rgb(150, 150, 150);
const PERSONAL: Rgb = Rgb(230, 170, 0);
pub(crate) const GOAL: Rgb = Rgb(0, 140, 60);
pub(crate) const CAR: Rgb = Rgb(90, 90, 110);
pub(crate) const PRED: Rgb = Rgb(255, 120, 0);
pub(crate) const SIGMA: Rgb = Rgb(30, 90, 220);
pub(crate) const PLAN: Rgb = Rgb(120, 40, 200);
pub(crate) const ALERT: Rgb = Rgb(230, 0, 0);
pub(crate) const WARN: Rgb = Rgb(255, 150, 0);
const ALERT_TEXT: Rgb = Rgb(170, 0, 0);

/// The named colours, for the GIF palette.
const NAMED: [Rgb; 16] = [WHITE, INK, GRID, PANEL, AV, PED, PED_FAR, PERSONAL, GOAL, CAR, PRED, SIGMA, PLAN, ALERT, WARN, ALERT_TEXT];

fn paint(c: Rgb, alpha: f32) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color(Color::from_rgba8(c.0, c.1, c.2, (alpha.clamp(0.0, 1.0) * 255.0).round() as u8));
    p.anti_alias = true;
    p
}

fn stroke(width: f32, dash: Option<[f32; 2]>) -> Stroke {
    Stroke {
        width,
        line_cap: if dash.is_some() { LineCap::Butt } else { LineCap::Round },
        line_join: tiny_skia::LineJoin::Round,
        dash: dash.and_then(|[on, off]| StrokeDash::new(vec![on, off], 0.0)),
        ..Stroke::default()
    }
}

pub(crate) struct Canvas {
    pub(crate) pm: Pixmap,
    /// Line-width unit: 1 at 800 px.
    pub(crate) k: f32,
}

impl Canvas {
    pub(crate) fn fill_circle(&mut self, (x, y): (f32, f32), r: f32, c: Rgb, alpha: f32) {
        if let Some(path) = PathBuilder::from_circle(x, y, r.max(0.5)) {
            self.pm.fill_path(&path, &paint(c, alpha), FillRule::Winding, Transform::identity(), None);
        }
    }

    pub(crate) fn stroke_circle(&mut self, (x, y): (f32, f32), r: f32, c: Rgb, alpha: f32, width: f32, dash: Option<[f32; 2]>) {
        if let Some(path) = PathBuilder::from_circle(x, y, r.max(0.5)) {
            self.pm.stroke_path(&path, &paint(c, alpha), &stroke(width * self.k, dash.map(|d| d.map(|v| v * self.k))), Transform::identity(), None);
        }
    }

    pub(crate) fn polyline(&mut self, pts: &[(f32, f32)], c: Rgb, alpha: f32, width: f32, dash: Option<[f32; 2]>) {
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

    pub(crate) fn fill_polygon(&mut self, pts: &[(f32, f32)], c: Rgb, alpha: f32) {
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
    pub(crate) fn stroke_ellipse(&mut self, (x, y): (f32, f32), a: f32, b: f32, angle: f32, c: Rgb, width: f32) {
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

    pub(crate) fn fill_rect(&mut self, x: f32, y: f32, w: f32, h: f32, c: Rgb) {
        if let Some(r) = tiny_skia::Rect::from_xywh(x, y, w, h) {
            self.pm.fill_rect(r, &paint(c, 1.0), Transform::identity(), None);
        }
    }

    /// `s` at `px` pixels per em, top-left at (x, y), in the embedded vector font.
    pub(crate) fn text(&mut self, x: f32, y: f32, s: &str, px: f32, c: Rgb) {
        crate::font::draw_text(&mut self.pm, x, y, s, px, c);
    }
}

/// Legend entries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Symbol {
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
    fn label(self) -> &'static str {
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
            Symbol::Sigma => "1 sigma",
            Symbol::Grid => "grid 10 m",
        }
    }
}

/// Image layout of an episode: header text, map, legend.
#[derive(Debug, Clone)]
struct Layout {
    view: View,
    width: u32,
    height: u32,
    text_scale: u32,
    k: f32,
    header: u32,
    /// Legend entries with their top-left pixel.
    legend: Vec<(Symbol, i32, i32)>,
}

const HEADER_LINES: u32 = 3;
/// Text size and line height per text-scale unit (the unit is 8 px of cap-to-baseline room).
const LINE_PER_SCALE: u32 = 12;
fn text_px(scale: u32) -> f32 {
    10.0 * scale as f32
}
/// Characters the header and legend are sized for.
const TEXT_COLUMNS: u32 = 48;
/// Metres of map around the AV path, start and goal.
const MARGIN_M: f64 = 8.0;
const GRID_M: f64 = 10.0;

impl Layout {
    fn new(ep: &Episode, size: u32) -> Layout {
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

fn star(c: (f32, f32), r_out: f32) -> Vec<(f32, f32)> {
    (0..10)
        .map(|i| {
            let r = if i % 2 == 0 { r_out } else { 0.45 * r_out };
            let a = std::f32::consts::FRAC_PI_2 + i as f32 * std::f32::consts::PI / 5.0;
            (c.0 + r * a.cos(), c.1 - r * a.sin())
        })
        .collect()
}

/// Draws step `step` of the episode: the AV trail from the start up to it.
fn render(ep: &Episode, layout: &Layout, step: usize) -> Pixmap {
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

// ---------------------------------------------------------------------------------------------
// GIF
// ---------------------------------------------------------------------------------------------

/// A fixed palette (the drawing's colours, their tints over white, a colour cube and a grey ramp)
/// with a lazily filled 18-bit lookup table: stable colours across frames, no per-frame quantiser.
struct Quantizer {
    palette: Vec<Rgb>,
    lut: Vec<u16>,
}

const UNSET: u16 = u16::MAX;

impl Quantizer {
    fn new() -> Quantizer {
        let mut palette: Vec<Rgb> = Vec::with_capacity(256);
        // Entries at least 8 apart in some channel: a drawing colour then stays the nearest entry
        // to the centre of its lookup bin, so it maps to itself.
        let add = |c: Rgb, palette: &mut Vec<Rgb>| {
            let near = |p: &Rgb| p.0.abs_diff(c.0).max(p.1.abs_diff(c.1)).max(p.2.abs_diff(c.2)) < 8;
            if palette.len() < 256 && !palette.iter().any(near) {
                palette.push(c);
            }
        };
        for c in NAMED {
            add(c, &mut palette);
        }
        for c in NAMED {
            for t in [0.25f32, 0.5, 0.75, 0.9] {
                let m = |v: u8| (v as f32 + (255.0 - v as f32) * t).round() as u8;
                add(Rgb(m(c.0), m(c.1), m(c.2)), &mut palette);
            }
        }
        for g in (0..=255u32).step_by(8) {
            add(Rgb(g as u8, g as u8, g as u8), &mut palette);
        }
        let levels = [0u8, 64, 128, 192, 255];
        for r in levels {
            for g in levels {
                for b in levels {
                    add(Rgb(r, g, b), &mut palette);
                }
            }
        }
        Quantizer { palette, lut: vec![UNSET; 1 << 18] }
    }

    fn index(&mut self, r: u8, g: u8, b: u8) -> u8 {
        let key = ((r as usize >> 2) << 12) | ((g as usize >> 2) << 6) | (b as usize >> 2);
        if self.lut[key] == UNSET {
            let (r, g, b) = ((r & 0xfc | 2) as i32, (g & 0xfc | 2) as i32, (b & 0xfc | 2) as i32);
            let best = self
                .palette
                .iter()
                .enumerate()
                .min_by_key(|(_, c)| {
                    let (dr, dg, db) = (c.0 as i32 - r, c.1 as i32 - g, c.2 as i32 - b);
                    2 * dr * dr + 4 * dg * dg + 3 * db * db
                })
                .map_or(0, |(i, _)| i);
            self.lut[key] = best as u16;
        }
        self.lut[key] as u8
    }

    /// Palette indices of an opaque pixmap (premultiplied = straight when opaque).
    fn indices(&mut self, pm: &Pixmap) -> Vec<u8> {
        pm.pixels().iter().map(|p| self.index(p.red(), p.green(), p.blue())).collect()
    }

    fn palette_bytes(&self) -> Vec<u8> {
        self.palette.iter().flat_map(|c| [c.0, c.1, c.2]).collect()
    }
}

/// Writes every step as a GIF frame (`fps`; the last frame held 2 s). Returns the frame count.
fn write_gif<W: Write>(w: W, ep: &Episode, layout: &Layout, fps: f64, mut tick: impl FnMut()) -> anyhow::Result<usize> {
    let (width, height) = (u16::try_from(layout.width).context("image too wide for a GIF")?, u16::try_from(layout.height).context("image too tall for a GIF")?);
    let mut q = Quantizer::new();
    let mut enc = gif::Encoder::new(w, width, height, &q.palette_bytes())?;
    enc.set_repeat(gif::Repeat::Infinite)?;
    let delay = ((100.0 / fps).round() as u16).max(2);
    for step in 0..ep.frames.len() {
        let pm = render(ep, layout, step);
        let mut frame = gif::Frame::from_indexed_pixels(width, height, q.indices(&pm), None);
        frame.delay = if step == ep.last_step() { delay.max(200) } else { delay };
        enc.write_frame(&frame)?;
        tick();
    }
    enc.into_inner()?;
    Ok(ep.frames.len())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::{PlannerArg, PredictionArg};

    fn close(a: f32, b: f32, tol: f32) -> bool {
        (a - b).abs() <= tol
    }

    /// Angles of an axis are equal modulo π.
    fn same_axis(a: f32, b: f32) -> bool {
        let d = (a - b).rem_euclid(std::f32::consts::PI);
        d < 1e-4 || std::f32::consts::PI - d < 1e-4
    }

    #[test]
    fn ellipse_of_diagonal_covariances() {
        let e = Ellipse::of_cov([[4.0, 0.0], [0.0, 1.0]]);
        assert!(close(e.major, 2.0, 1e-6) && close(e.minor, 1.0, 1e-6), "{e:?}");
        assert!(same_axis(e.angle, 0.0), "{e:?}");
        let e = Ellipse::of_cov([[1.0, 0.0], [0.0, 4.0]]);
        assert!(close(e.major, 2.0, 1e-6) && close(e.minor, 1.0, 1e-6), "{e:?}");
        assert!(same_axis(e.angle, std::f32::consts::FRAC_PI_2), "{e:?}");
        let e = Ellipse::of_cov([[1.0, 0.0], [0.0, 1.0]]);
        assert!(close(e.major, 1.0, 1e-6) && close(e.minor, 1.0, 1e-6), "{e:?}");
        let e = Ellipse::of_cov([[0.0, 0.0], [0.0, -1e-9]]);
        assert_eq!((e.major, e.minor), (0.0, 0.0));
    }

    #[test]
    fn ellipse_of_rotated_covariance() {
        // R(θ) diag(9, 1) R(θ)ᵀ: semi-axes 3 and 1, major axis at θ.
        for theta in [std::f32::consts::FRAC_PI_6, -1.0, 2.0] {
            let (s, c) = theta.sin_cos();
            let (l1, l2) = (9.0, 1.0);
            let cov = [[c * c * l1 + s * s * l2, c * s * (l1 - l2)], [c * s * (l1 - l2), s * s * l1 + c * c * l2]];
            let e = Ellipse::of_cov(cov);
            assert!(close(e.major, 3.0, 1e-5) && close(e.minor, 1.0, 1e-5), "θ={theta}: {e:?}");
            assert!(same_axis(e.angle, theta), "θ={theta}: {e:?}");
            // The major axis is an eigenvector: C·u = λ₁·u.
            let u = [e.angle.cos(), e.angle.sin()];
            let cu = [cov[0][0] * u[0] + cov[0][1] * u[1], cov[1][0] * u[0] + cov[1][1] * u[1]];
            assert!(close(cu[0], 9.0 * u[0], 1e-4) && close(cu[1], 9.0 * u[1], 1e-4), "θ={theta}: {cu:?}");
        }
    }

    #[test]
    fn view_round_trip_and_y_up() {
        let v = View::fit(&[[10.0, -5.0], [50.0, 15.0]], 8.0, 800, 30);
        // Longer side (x: 40 + 16 m) is 800 px; equal scale.
        assert_eq!(v.width, 800);
        assert!(close(v.scale as f32, 800.0 / 56.0, 1e-4));
        assert_eq!(v.height, (36.0 * v.scale).round() as u32);
        for p in [[10.0f32, -5.0], [50.0, 15.0], [31.3, 2.7]] {
            let (x, y) = v.px(p);
            assert!(x >= 0.0 && x <= v.width as f32 && y >= 30.0 && y <= (30 + v.height) as f32, "{p:?} -> {x},{y}");
            let w = v.world(x, y);
            assert!(close(w[0] as f32, p[0], 1e-3) && close(w[1] as f32, p[1], 1e-3), "{p:?} -> {w:?}");
        }
        // y up, x right.
        let (ax, ay) = v.px([20.0, 0.0]);
        let (bx, by) = v.px([20.0, 10.0]);
        let (cx, _) = v.px([30.0, 0.0]);
        assert!(by < ay && close(ax, bx, 1e-4) && cx > ax);
        assert!(close(ay - by, v.len(10.0), 1e-3));
        // A tall narrow path is widened to 3/5 of its height.
        let v = View::fit(&[[0.0, 0.0], [0.0, 84.0]], 8.0, 800, 0);
        assert_eq!((v.width, v.height), (480, 800));
        let (x, _) = v.px([0.0, 0.0]);
        assert!(close(x, 240.0, 0.5));
    }

    fn synthetic() -> Episode {
        let ped = |pos: [f32; 2], visible| PedSnap { pos, visible, trail: vec![[pos[0] - 1.0, pos[1]], pos], forecast: Vec::new() };
        let frame = Snapshot {
            step: 0,
            robot: Pose { x: 0.0, y: 0.0, theta: 0.0, speed: 2.0 },
            info: None,
            intrusions: 0,
            peds: vec![ped([5.0, 8.0], true), ped([-20.0, -10.0], false)],
            vehicles: Vec::new(),
            planned: Vec::new(),
        };
        let mut second = frame.clone();
        second.step = 1;
        second.robot.x = 1.0;
        second.info = Some("Nothing");
        Episode {
            id: 7,
            split: "test",
            planner: "synthetic".into(),
            prediction: "none",
            start: [0.0, 0.0],
            goal: [30.0, 0.0],
            dt: 0.5,
            radii: Radii::default(),
            forecasts: false,
            ellipses: false,
            outcome: "success",
            frames: vec![frame, second],
        }
    }

    fn pixel(pm: &Pixmap, (x, y): (f32, f32)) -> Rgb {
        let p = pm.pixel(x.round() as u32, y.round() as u32).expect("inside");
        Rgb(p.red(), p.green(), p.blue())
    }

    #[test]
    fn snapshot_draws_av_and_pedestrians_where_they_are() {
        let mut ep = synthetic();
        // The view fits the AV path, start and goal; put the far pedestrian inside the map.
        ep.frames[0].peds[1].pos = [25.0, -6.0];
        let layout = Layout::new(&ep, 400);
        let pm = render(&ep, &layout, 0);
        assert_eq!((pm.width(), pm.height()), (layout.width, layout.height));
        let v = &layout.view;
        // The AV disc is black; a point on the far side of the heading line is too.
        let (ax, ay) = v.px([0.0, 0.0]);
        assert_eq!(pixel(&pm, (ax - 0.5 * v.len(1.0), ay)), AV);
        assert_eq!(pixel(&pm, (ax, ay + 0.5 * v.len(1.0))), AV);
        // The visible pedestrian is red, the out-of-range one grey, empty ground is light.
        assert_eq!(pixel(&pm, v.px([5.0, 8.0])), PED);
        let far = pixel(&pm, v.px([25.0, -6.0]));
        assert!(far.0 == far.1 && far.1 == far.2 && far.0 < 200 && far.0 > 100, "{far:?}");
        let ground = pixel(&pm, v.px([12.0, -9.0]));
        assert!(ground.0 > 200 && ground.1 > 200 && ground.2 > 200, "{ground:?}");
        // y up: the pedestrian at y = 8 is drawn above the AV.
        assert!(v.px([5.0, 8.0]).1 < ay);
        // The AV moves in step 1.
        let pm1 = render(&ep, &layout, 1);
        assert_eq!(pixel(&pm1, v.px([0.5, 0.0])), AV);
        assert_eq!(pixel(&pm1, v.px([1.0, -0.5])), AV);
        assert_ne!(pixel(&pm1, v.px([-0.8, 0.0])), AV);
    }

    #[test]
    fn ellipses_are_drawn_around_the_means() {
        let mut ep = synthetic();
        ep.forecasts = true;
        ep.ellipses = true;
        let e = Ellipse::of_cov([[16.0, 0.0], [0.0, 1.0]]);
        ep.frames[0].peds[0].forecast = vec![ForecastStep { mean: [12.0, -4.0], ellipse: Some(e) }];
        let layout = Layout::new(&ep, 600);
        let pm = render(&ep, &layout, 0);
        let v = &layout.view;
        let blueish = |c: Rgb| c.2 as i32 > c.0 as i32 + 60 && c.2 as i32 > c.1 as i32 + 30;
        let near = |p: [f32; 2]| {
            let (x, y) = v.px(p);
            (-1..=1).any(|dx| (-1..=1).any(|dy| blueish(pixel(&pm, (x + dx as f32, y + dy as f32)))))
        };
        // The major axis (4 m) lies along x, the minor (1 m) along y.
        assert!(near([16.0, -4.0]) && near([8.0, -4.0]));
        assert!(near([12.0, -3.0]) && near([12.0, -5.0]));
        assert!(!near([12.0, -1.5]) && !near([12.0, -6.5]) && !near([14.0, -4.0]));
        // Rotated by +45° (counter-clockwise, y up): the major axis points up-right in the world.
        let (sn, cs) = std::f32::consts::FRAC_PI_4.sin_cos();
        let rot = Ellipse::of_cov([[8.5, 7.5], [7.5, 8.5]]);
        assert!(close(rot.major, 4.0, 1e-5) && close(rot.minor, 1.0, 1e-5) && close(rot.angle, std::f32::consts::FRAC_PI_4, 1e-5));
        ep.frames[0].peds[0].forecast = vec![ForecastStep { mean: [12.0, -4.0], ellipse: Some(rot) }];
        let pm = render(&ep, &layout, 0);
        let near = |p: [f32; 2]| {
            let (x, y) = v.px(p);
            (-1..=1).any(|dx| (-1..=1).any(|dy| blueish(pixel(&pm, (x + dx as f32, y + dy as f32)))))
        };
        assert!(near([12.0 + 4.0 * cs, -4.0 + 4.0 * sn]) && near([12.0 - 4.0 * cs, -4.0 - 4.0 * sn]));
        assert!(!near([12.0 + 3.0 * cs, -4.0 - 3.0 * sn]) && !near([16.0, -4.0]));
    }

    #[test]
    fn quantizer_keeps_the_drawing_colours() {
        let mut q = Quantizer::new();
        assert!(q.palette.len() <= 256);
        for c in NAMED {
            let i = q.index(c.0, c.1, c.2) as usize;
            assert_eq!(q.palette[i], c);
        }
        let i = q.index(100, 200, 50) as usize;
        let p = q.palette[i];
        assert!((p.0 as i32 - 100).abs() < 40 && (p.1 as i32 - 200).abs() < 40 && (p.2 as i32 - 50).abs() < 40, "{p:?}");
    }

    #[test]
    fn out_kind_by_extension() {
        assert_eq!(OutKind::of(Path::new("a/b.png")).unwrap(), OutKind::Png);
        assert_eq!(OutKind::of(Path::new("b.GIF")).unwrap(), OutKind::Gif);
        assert!(OutKind::of(Path::new("b.jpg")).is_err());
        assert!(OutKind::of(Path::new("b")).is_err());
    }

    fn data_dir() -> PathBuf {
        crowdnav_env::data_dir::locate(None)
            .map(|d| if d.is_absolute() { d } else { Path::new(env!("CARGO_MANIFEST_DIR")).join(d) })
            .unwrap_or_else(|_| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data")))
    }

    #[test]
    fn gif_of_a_real_episode_decodes() {
        let pa = PlannerArgs {
            planner: PlannerArg::GoalSeek,
            speed_fraction: 0.8,
            prediction: Some(PredictionArg::Truth),
            predictor: None,
            dropout: Some(crowdnav_predictor::DropoutMode::On),
            config: None,
            checkpoint: None,
            pretrained: None,
            loaded: Default::default(),
        };
        let cfg = pa.env_config().unwrap();
        let set = load_scenarios(Some(&data_dir()), &cfg).expect("the HBS dataset (set CROWDNAV_DATA_DIR)");
        let sc = set.scenarios.iter().min_by_key(|s| s.length).unwrap().clone();
        let Built { mut env, mut planner, .. } = pa.build_list(None, Arc::new(vec![Arc::new(sc)])).unwrap();
        let ep = collect(&mut env, planner.as_mut(), 0, &Vec::new);
        assert!(ep.frames.len() >= 2);
        assert!(ep.forecasts && !ep.ellipses);
        assert!(ep.frames.iter().enumerate().all(|(i, f)| f.step == i));
        assert!(ep.frames.iter().any(|f| f.peds.iter().any(|p| p.visible && !p.forecast.is_empty())));
        let layout = Layout::new(&ep, 200);
        let dir = std::env::temp_dir().join(format!("crowdnav-render-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("episode.gif");
        let mut ticks = 0;
        let n = write_atomic(&path, |f| write_gif(f, &ep, &layout, 4.0, || ticks += 1)).unwrap();
        assert_eq!((n, ticks), (ep.frames.len(), ep.frames.len()));
        let mut opts = gif::DecodeOptions::new();
        opts.set_color_output(gif::ColorOutput::Indexed);
        let mut dec = opts.read_info(std::fs::File::open(&path).unwrap()).unwrap();
        assert_eq!((dec.width() as u32, dec.height() as u32), (layout.width, layout.height));
        let mut frames = 0;
        while let Some(f) = dec.read_next_frame().unwrap() {
            assert_eq!((f.width as u32, f.height as u32), (layout.width, layout.height));
            assert_eq!(f.delay, if frames == ep.last_step() { 200 } else { 25 });
            frames += 1;
        }
        assert_eq!(frames, ep.frames.len());
        // No temporary file is left behind.
        let left: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(left, vec![std::ffi::OsString::from("episode.gif")]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn inferred_uaw_pcg_draws_forecasts_and_ellipses() {
        let pa = PlannerArgs {
            planner: PlannerArg::GoalSeek,
            speed_fraction: 0.8,
            prediction: Some(PredictionArg::Inferred),
            predictor: Some("uaw-pcg".into()),
            dropout: Some(crowdnav_predictor::DropoutMode::Seeded),
            config: None,
            checkpoint: None,
            pretrained: None,
            loaded: Default::default(),
        };
        let cfg = pa.env_config().unwrap();
        assert!(cfg.uncertainty_aware && cfg.features_per_pedestrian() == 42);
        let data = data_dir();
        let set = load_scenarios(Some(&data), &cfg).expect("the HBS dataset (set CROWDNAV_DATA_DIR)");
        let sc = set.scenarios.iter().min_by_key(|s| s.length).unwrap().clone();
        let Built { mut env, mut planner, .. } = pa.build_list(Some(&data), Arc::new(vec![Arc::new(sc)])).unwrap();
        assert_eq!(env.predictor().map(|p| p.name().to_string()).as_deref(), Some("uaw-pcg"));
        let ep = collect(&mut env, planner.as_mut(), 0, &Vec::new);
        assert!(ep.forecasts && ep.ellipses);
        assert!(ep.frames.iter().any(|f| f.peds.iter().any(|p| p.visible && !p.forecast.is_empty())));
        let png = render(&ep, &Layout::new(&ep, 200), ep.last_step()).encode_png().unwrap();
        assert!(png.len() > 1000);
    }
}
