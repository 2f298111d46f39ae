//! A small PNG of the loss curve (train loss and validation ADE, each scaled to its own range).

use std::path::Path;

use tiny_skia::{Color, Paint, PathBuilder, Pixmap, Stroke, Transform};

use crate::train::EpochRecord;

pub fn loss_png(history: &[EpochRecord], path: &Path) -> anyhow::Result<()> {
    let (w, h) = (640u32, 360u32);
    let mut pm = Pixmap::new(w, h).ok_or_else(|| anyhow::anyhow!("pixmap"))?;
    pm.fill(Color::WHITE);
    let (x0, y0, x1, y1) = (40.0f32, 20.0f32, w as f32 - 20.0, h as f32 - 30.0);
    let mut axis = PathBuilder::new();
    axis.move_to(x0, y0);
    axis.line_to(x0, y1);
    axis.line_to(x1, y1);
    let mut paint = Paint::default();
    paint.set_color_rgba8(0, 0, 0, 255);
    if let Some(p) = axis.finish() {
        pm.stroke_path(&p, &paint, &Stroke { width: 1.0, ..Stroke::default() }, Transform::identity(), None);
    }
    if history.len() >= 2 {
        let series: [(Vec<f64>, [u8; 3]); 2] =
            [(history.iter().map(|r| r.train_loss).collect(), [200, 40, 40]), (history.iter().map(|r| r.val_ade).collect(), [40, 80, 200])];
        for (values, rgb) in series {
            let finite: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
            let (lo, hi) = finite.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
            let span = if hi > lo { hi - lo } else { 1.0 };
            let mut pb = PathBuilder::new();
            for (k, v) in values.iter().enumerate() {
                let v = if v.is_finite() { *v } else { hi };
                let x = x0 + (x1 - x0) * k as f32 / (values.len() - 1) as f32;
                let y = y1 - (y1 - y0) * ((v - lo) / span) as f32;
                if k == 0 { pb.move_to(x, y) } else { pb.line_to(x, y) }
            }
            paint.set_color_rgba8(rgb[0], rgb[1], rgb[2], 255);
            if let Some(p) = pb.finish() {
                pm.stroke_path(&p, &paint, &Stroke { width: 2.0, ..Stroke::default() }, Transform::identity(), None);
            }
        }
    }
    pm.save_png(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}
