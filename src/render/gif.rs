//! The whole episode as an animated GIF: one frame per env step on one shared palette.

use std::io::Write;

use anyhow::Context;
use tiny_skia::Pixmap;

use super::draw::{Layout, render};
use super::episode::Episode;
use crate::palette::{NAMED, Rgb};

/// A fixed palette (the drawing's colours, their tints over white, a colour cube and a grey ramp)
/// with a lazily filled 18-bit lookup table: stable colours across frames, no per-frame quantiser.
pub(super) struct Quantizer {
    pub(super) palette: Vec<Rgb>,
    pub(super) lut: Vec<u16>,
}

pub(super) const UNSET: u16 = u16::MAX;

impl Quantizer {
    pub(super) fn new() -> Quantizer {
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

    pub(super) fn index(&mut self, r: u8, g: u8, b: u8) -> u8 {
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
    pub(super) fn indices(&mut self, pm: &Pixmap) -> Vec<u8> {
        pm.pixels().iter().map(|p| self.index(p.red(), p.green(), p.blue())).collect()
    }

    pub(super) fn palette_bytes(&self) -> Vec<u8> {
        self.palette.iter().flat_map(|c| [c.0, c.1, c.2]).collect()
    }
}

/// Writes every step as a GIF frame (`fps`; the last frame held 2 s). Returns the frame count.
pub(super) fn write_gif<W: Write>(w: W, ep: &Episode, layout: &Layout, fps: f64, mut tick: impl FnMut()) -> anyhow::Result<usize> {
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
