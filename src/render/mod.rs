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
use tiny_skia::{Pixmap, PixmapPaint, Transform};

use crate::config::load_scenarios;
use crate::eval::{Built, PlannerArgs};
use crate::output::{progress, write_atomic};

mod draw;
mod episode;
mod gif;
mod view;

use draw::{Layout, render};
use episode::collect;
use gif::write_gif;
pub(crate) use view::Ellipse;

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
                strip.draw_pixmap((i as u32 * layout.width) as i32, 0, frame.as_ref(), &PixmapPaint::default(), Transform::identity(), None);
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

#[cfg(test)]
mod tests {
    use super::draw::*;
    use super::episode::*;
    use super::gif::*;
    use super::view::*;
    use super::*;
    use crate::eval::{PlannerArg, PredictionArg};
    use crate::palette::*;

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
            fused_linear_pairs: false,
            settings: Vec::new(),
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
        let mut opts = ::gif::DecodeOptions::new();
        opts.set_color_output(::gif::ColorOutput::Indexed);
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
            fused_linear_pairs: false,
            settings: Vec::new(),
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
